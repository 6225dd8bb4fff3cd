"""What the live view changes, without any GUI library: tunable parameters, run control, saved config files.

A :class:`Parameter` is one slider: a cost weight, the noise scale or an eta-bound fraction, with its range; its
:meth:`Parameter.check` validates a value coming from the page. :class:`ViewControl` is the only state the page's
thread and the control loop share (under a lock): the page sets pause / step / reset / speed and slider values,
the control loop asks :meth:`ViewControl.next_action` before every control step and applies the pending values
between steps, so the controller is only ever touched by the loop's thread.

Step semantics: while running, every call of :meth:`ViewControl.next_action` returns ``"step"``; while paused it
returns ``"wait"``, except once per :meth:`ViewControl.request_step` (``"step"``: exactly one control step, then
paused again). A requested reset wins over both (``"reset"``, once).

Saved config: :func:`write_config_file` writes ``key=value`` lines (with a comment naming the command) that
``aiflow run TASK --config FILE`` reads (:func:`tasks.cli.read_config_file`) as if they were given on the command
line, before the command line's own overrides.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Parameter:
    """One slider of the page.

    ``name`` is the slider's label and the key of :meth:`tasks._view.adapters.TaskView.apply` (e.g. ``"w_Op"``,
    ``"pull.object_to_goal"``, ``"noise_scale"``); ``group`` the folder it is shown in (``"weights"`` or
    ``"exploration"``); ``value`` its initial value; ``minimum``, ``maximum``, ``step`` its range.
    """

    name: str
    group: str
    value: float
    minimum: float
    maximum: float
    step: float

    def __post_init__(self) -> None:
        numbers = (self.value, self.minimum, self.maximum, self.step)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers):
            raise ValueError(f"{self.name}: expected finite value, minimum, maximum and step, got {numbers}")
        if not self.minimum <= self.value <= self.maximum or self.step <= 0:
            raise ValueError(f"{self.name}: expected minimum <= value <= maximum and step > 0, got {numbers}")

    def check(self, value: Any) -> float:
        """``value`` as a float if it is a finite number in ``[minimum, maximum]``; raises ``ValueError`` naming
        the parameter otherwise."""
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{self.name}: expected a finite number, got {value!r}")
        if not self.minimum <= value <= self.maximum:
            raise ValueError(f"{self.name}: expected a value in [{self.minimum:g}, {self.maximum:g}], got {value!r}")
        return float(value)


def weight_parameter(name: str, value: float, group: str = "weights") -> Parameter:
    """The slider of a cost weight ``value`` >= 0: range ``[0, max(1, 4 value)]`` rounded up to a 1-2-5 number,
    200 steps, so the tuned value sits in the lower quarter and can be raised fourfold."""
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name}: expected a finite weight >= 0, got {value!r}")
    maximum = _nice_ceiling(max(1.0, 4.0 * value))
    return Parameter(name, group, float(value), 0.0, maximum, maximum / 200)


def _nice_ceiling(value: float) -> float:
    """The smallest ``{1, 2, 5} * 10^n`` >= ``value`` (> 0)."""
    exponent = math.floor(math.log10(value))
    for mantissa in (1.0, 2.0, 5.0, 10.0):
        candidate = mantissa * 10.0**exponent
        if candidate >= value * (1 - 1e-12):
            return candidate
    return 10.0 ** (exponent + 1)  # pragma: no cover - the loop always returns


class ViewControl:
    """Pause / step / reset / speed and pending slider values, shared by the page's thread and the control loop
    (semantics in the module docstring). ``speed`` is the ratio of simulated to wall-clock time (1: real time;
    ``math.inf``: as fast as the controller runs)."""

    def __init__(self, paused: bool = False, speed: float = 1.0):
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self.paused = bool(paused)
        self.speed = self._checked_speed(speed)
        self._steps_requested = 0
        self._reset_requested = False
        self._pending: dict[str, float] = {}
        self.stopped = False

    @staticmethod
    def _checked_speed(speed: float) -> float:
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not speed > 0 or math.isnan(speed):
            raise ValueError(f"speed: expected a number > 0 (math.inf: as fast as possible), got {speed!r}")
        return float(speed)

    def pause(self) -> None:
        """Stop after the current control step."""
        with self._lock:
            self.paused = True

    def resume(self) -> None:
        """Run again (forgets step requests)."""
        with self._lock:
            self.paused, self._steps_requested = False, 0
        self._wake.set()

    def request_step(self) -> None:
        """Pause, and allow exactly one more control step."""
        with self._lock:
            self.paused = True
            self._steps_requested += 1
        self._wake.set()

    def request_reset(self) -> None:
        """Rebuild the episode before the next control step (slider values are kept)."""
        with self._lock:
            self._reset_requested = True
        self._wake.set()

    @property
    def reset_requested(self) -> bool:
        """Whether a reset is queued (not consumed by reading it)."""
        return self._reset_requested

    def set_speed(self, speed: float) -> None:
        """Simulated seconds per wall-clock second (> 0; ``math.inf``: no pacing)."""
        speed = self._checked_speed(speed)
        with self._lock:
            self.speed = speed
        self._wake.set()

    def set_parameter(self, name: str, value: float) -> None:
        """Queue a slider value; the loop applies it before its next control step (the last value wins)."""
        with self._lock:
            self._pending[name] = value
        self._wake.set()

    def take_pending(self) -> dict[str, float]:
        """The slider values queued since the last call (and forget them)."""
        with self._lock:
            pending, self._pending = self._pending, {}
        return pending

    def stop(self) -> None:
        """Ask the loop to end."""
        self.stopped = True
        self._wake.set()

    def next_action(self) -> str:
        """``"reset"``, ``"step"`` or ``"wait"`` for the control loop (consumes a reset or a step request)."""
        with self._lock:
            if self._reset_requested:
                self._reset_requested = False
                return "reset"
            if not self.paused:
                return "step"
            if self._steps_requested > 0:
                self._steps_requested -= 1
                return "step"
            return "wait"

    def wait(self, timeout: float) -> None:
        """Sleep up to ``timeout`` seconds, or until the page asks for something."""
        self._wake.wait(timeout)
        self._wake.clear()


class Pacer:
    """Real-time pacing of the control loop: :meth:`wait` sleeps until simulated time ``steps * dt / speed``
    has passed on the wall clock since the last :meth:`restart` (a slow controller simply runs behind)."""

    def __init__(self, dt: float):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a control period > 0, got {dt!r}")
        self.dt = dt
        self.restart()

    def restart(self) -> None:
        """Start counting from now (after a pause, a reset or a change of speed)."""
        self.origin, self.steps = time.perf_counter(), 0

    def wait(self, speed: float, control: ViewControl | None = None) -> None:
        """Count one step, then sleep until it is due at ``speed`` (none for ``math.inf``)."""
        self.steps += 1
        if math.isinf(speed):
            return
        delay = self.origin + self.steps * self.dt / speed - time.perf_counter()
        if delay > 0:
            if control is not None:
                control.wait(delay)
            else:
                time.sleep(delay)
        elif delay < -1.0:  # more than a second behind: do not race to catch up
            self.restart()


# ---------------------------------------------------------------------------------------------------- config file
def format_value(value: Any) -> str:
    """The ``key=value`` text of a config value that :func:`tasks.cli.build_config` parses back to it: tuples as
    comma lists, dicts as ``name:number`` comma lists, booleans as ``true`` / ``false``, floats with ``repr``
    precision."""
    if isinstance(value, dict):
        if not value:
            raise ValueError("value: an empty dict cannot be written (leave the key out)")
        return ",".join(f"{key}:{format_value(float(item))}" for key, item in value.items())
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        if not value:
            raise ValueError("value: an empty tuple cannot be written (leave the key out)")
        return ",".join(format_value(item) for item in value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"value: expected a finite number, got {value!r}")
        return repr(value)
    text = str(value)
    if "\n" in text:
        raise ValueError(f"value: a config value cannot span lines, got {text!r}")
    return text


def write_config_file(path: str | Path, task: str, values: Mapping[str, Any]) -> Path:
    """Write ``values`` as ``key=value`` lines to ``path`` (parent folders created), with a comment naming the
    command that reads it: ``aiflow run TASK --config PATH``. Returns the path."""
    path = Path(path)
    lines = [f"# aiflow run {task} --config {path}", "# written by aiflow view; one key=value per line"]
    for key, value in values.items():
        if not key.isidentifier():
            raise ValueError(f"values: expected config field names, got {key!r}")
        lines.append(f"{key}={format_value(value)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
