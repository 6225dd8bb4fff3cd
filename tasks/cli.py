"""Command line of the task layer: ``aiflow list``, ``aiflow run TASK [--seed N] [--trials N] [--out DIR] ...`` and
``aiflow view TASK [key=value ...]`` (the live view in the browser, :mod:`tasks._view`; needs ``aiflow[view]``).

It lives with the tasks (the console script ``aiflow`` is ``tasks.cli:main``) so that the library ``aiflow`` never
imports the task layer.

A run checks everything before any work, so a bad call costs nothing and leaves nothing behind: the flags
(``--seed`` in ``[0, 2^31)``, ``--trials`` and ``--threads`` >= 1), every ``key=value`` override against the
task's ``Config`` (known key, type, finite numbers, the item count of fixed-length tuples; ``--config FILE`` adds
the ``key=value`` lines of FILE before the command line's, e.g. weights saved by ``aiflow view``), then the bounds
and rules the ``Config`` declares (:mod:`tasks._bounds`, for every task), then the task's own ``validate(config)``
hook when the module defines one (for what cannot be declared; it raises ``ValueError`` naming the field), then
``--out`` (a writable folder that no other run is writing to). Errors print one ``aiflow: error:`` line and
return exit status 2, without a traceback.

Output: the task writes its figures into a private staging folder ``DIR/.aiflow-partial-<pid>``; when it has
finished, the files of the previous run (listed in the old ``metrics.json``) are removed, the new ones moved in,
and ``metrics.json`` is replaced atomically (temporary file + rename), last. An interrupted run therefore leaves
``DIR`` as the previous run left it (plus the hidden staging folder, removed by the next run), or, if it is
interrupted while moving files in, the marker ``DIR/.aiflow-incomplete``. A second run into the same ``DIR`` while
one is running fails at once (an exclusive lock ``DIR/.aiflow.lock``, removed by its holder when the run ends,
however it ends); a later run replaces the previous one and says so. ``metrics.json`` is strict JSON: a value
that is not defined (NaN) or not finite (inf) is ``null``.

``--workers W`` / ``--cluster ADDRESS`` run the trials of a task that follows the trial protocol
(``tasks._trials``) on Ray worker processes (``tasks._workers``, needs ``aiflow[cluster]``): the same
metrics as the serial run, plus ``workers`` in ``metrics.json``; a trial that cannot finish ends the run with
exit status 1 and the folder as an interrupted run leaves it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import numbers
import os
import shutil
import sys
import tempfile
import time
import types
import typing
from pathlib import Path
from typing import Any

import tasks
from tasks import _workers
from tasks._bounds import SEED_LIMIT
from tasks._bounds import check as check_bounds

LOCK_NAME, INCOMPLETE_NAME, PARTIAL_PREFIX = ".aiflow.lock", ".aiflow-incomplete", ".aiflow-partial-"


class ConfigError(ValueError):
    """A command line, config or output folder that cannot be run; the message names the culprit."""


# ---------------------------------------------------------------------------------------------------- config
def _resolve(annotation: Any) -> Any:
    """The annotation without ``None`` (``str | None`` -> ``str``); postponed (string) annotations of builtins."""
    if isinstance(annotation, str):
        names = [part.strip() for part in annotation.split("|") if part.strip() != "None"]
        return {"int": int, "float": float, "bool": bool, "str": str}.get(names[0] if names else "str", str)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        options = [arg for arg in typing.get_args(annotation) if arg is not type(None)]
        return options[0] if len(options) == 1 else str
    return annotation


def _coerce(value: str, annotation: Any, name: str) -> Any:
    """Convert the text of a ``key=value`` override to the type of the config field (raises ConfigError)."""
    annotation = _resolve(annotation)
    origin = typing.get_origin(annotation)
    if annotation is dict or origin is dict:  # name:number pairs, e.g. weights=w_d:10,w_p:5
        pairs = [item.split(":", 1) for item in value.split(",") if item.strip()]
        if not pairs or any(len(pair) != 2 or not pair[0].strip() for pair in pairs):
            raise ConfigError(f"override {name}={value!r}: expected comma-separated name:number pairs")
        return {key.strip(): _coerce(number, float, name) for key, number in pairs}
    if origin in (tuple, list):
        args = typing.get_args(annotation)
        items = [item for item in value.split(",") if item.strip()]
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(items) != len(args):
                raise ConfigError(f"override {name}={value!r}: expected {len(args)} comma-separated values")
            return tuple(_coerce(item, arg, name) for item, arg in zip(items, args, strict=True))
        if not items:
            raise ConfigError(f"override {name}={value!r}: expected at least one comma-separated value")
        inner = args[0] if args else float
        return origin(_coerce(item, inner, name) for item in items)
    if annotation is bool:
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"override {name}={value!r}: expected a boolean (true/false)")
    if annotation is int:
        try:
            return int(value)
        except ValueError as error:
            raise ConfigError(f"override {name}={value!r}: expected an integer") from error
    if annotation is float:
        try:
            number = float(value)
        except ValueError as error:
            raise ConfigError(f"override {name}={value!r}: expected a number") from error
        if not math.isfinite(number):
            raise ConfigError(f"override {name}={value!r}: expected a finite number")
        return number
    if annotation is str:
        return value
    raise ConfigError(f"override {name}={value!r}: fields of type {annotation!r} cannot be set from the command line")


def read_config_file(path: Path) -> list[str]:
    """The ``key=value`` overrides of a config file: one per line; blank lines and lines starting with ``#`` are
    skipped. Raises :class:`ConfigError` naming the file and line of anything else."""
    try:
        text = Path(path).read_text()
    except OSError as error:
        raise ConfigError(f"--config {path}: cannot be read ({error.strerror or error})") from error
    overrides = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "=" not in line:
            raise ConfigError(f"--config {path}, line {number}: expected key=value, got {line!r}")
        overrides.append(line)
    return overrides


def build_config(module: Any, seed: int | None, trials: int | None, out: Path, overrides: list[str]) -> Any:
    """Instantiate ``module.Config`` from CLI flags and ``key=value`` overrides and check it (the declared bounds
    and rules, :func:`tasks._bounds.check`, then ``module.validate(config)`` if the task defines it). Raises
    :class:`ConfigError` naming the culprit."""
    fields = {field.name: field for field in dataclasses.fields(module.Config)}
    hints = typing.get_type_hints(module.Config)
    values: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value")
        key, value = item.split("=", 1)
        if key not in fields:
            raise ConfigError(f"override {key!r}: unknown key for task {module.NAME}; known: {', '.join(fields)}")
        if key == "out":
            raise ConfigError("override 'out': use --out DIR")
        values[key] = _coerce(value, hints.get(key, str), key)
    if seed is not None:
        values["seed"] = seed
    if trials is not None:
        values["trials"] = trials
    if "out" in fields:
        values["out"] = str(out)
    try:
        config = module.Config(**values)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"config of task {module.NAME}: {error}") from error
    try:
        check_bounds(config)
        getattr(module, "validate", lambda config: None)(config)
    except ValueError as error:
        raise ConfigError(f"config of task {module.NAME}: {error}") from error
    return config


# ---------------------------------------------------------------------------------------------------- output
def strict_json(value: Any) -> Any:
    """``value`` with every float that is not finite (NaN: not defined; +-inf) replaced by ``None`` (JSON
    ``null``), tuples as lists, numpy / torch scalars and arrays as Python numbers and lists, keys as strings."""
    if isinstance(value, dict):
        return {str(key): strict_json(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(item) for item in value]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value) if math.isfinite(value) else None
    if hasattr(value, "tolist"):  # numpy and torch arrays and scalars
        return strict_json(value.tolist())
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"metrics: a value of type {type(value).__name__} is not JSON ({value!r})")


def write_json_atomically(path: Path, record: Any) -> None:
    """Write ``record`` as strict JSON to ``path`` through a temporary file in the same folder and a rename, so a
    reader (or a crash) sees either the old file or the whole new one, never a truncated one."""
    text = json.dumps(strict_json(record), indent=2, allow_nan=False)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)  # as an ordinary new file (mkstemp makes it private)
        with os.fdopen(handle, "w") as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


class OutputFolder:
    """``--out DIR`` of one run: the exclusive lock, the staging folder the task writes into, and the commit that
    moves the results in (see the module docstring). :meth:`open` before any work, then use it as a context
    manager around the run (it releases the lock and removes the staging folder however the run ends)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.created = False
        self.lock = None
        self.locked = False
        self.staging: Path | None = None

    def open(self) -> OutputFolder:
        """Create the folder if needed, take the lock, make the staging folder; raises :class:`ConfigError` (and
        leaves nothing behind) when the folder is not writable or another run holds it."""
        path = self.path
        if path.exists() and not path.is_dir():
            raise ConfigError(f"--out {path}: exists and is not a folder")
        try:
            try:
                path.mkdir(parents=True)
                self.created = True  # only then may a failed first run remove it
            except FileExistsError:
                pass
            # the staging folder is the write probe: nothing else is created in a folder we cannot write to
            self.staging = Path(tempfile.mkdtemp(prefix=f"{PARTIAL_PREFIX}{os.getpid()}-", dir=path))
            locked = self._lock()
        except OSError as error:
            self._abandon()
            raise ConfigError(f"--out {path}: not writable ({error.strerror or error})") from error
        if not locked:
            holder = self._lock_holder()
            self._abandon()
            raise ConfigError(f"--out {path}: another aiflow run{holder} is writing into it; use another --out")
        self.lock.seek(0)
        self.lock.truncate()
        self.lock.write(f"{os.getpid()}\n")
        self.lock.flush()
        for stale in path.glob(f"{PARTIAL_PREFIX}*"):  # left by interrupted runs (we hold the lock)
            if stale != self.staging:
                shutil.rmtree(stale, ignore_errors=True)
        return self

    def __enter__(self) -> OutputFolder:
        return self

    def __exit__(self, kind, error, trace) -> None:
        if self.staging is not None and self.staging.exists():
            shutil.rmtree(self.staging, ignore_errors=True)
        self._unlock()
        if error is not None and self.created:
            shutil.rmtree(self.path, ignore_errors=True)  # nothing of a failed first run is left behind

    def _lock(self) -> bool:
        """Open and take ``DIR/.aiflow.lock``; False when another run holds it. The holder removes the file when it
        ends (:meth:`_unlock`), so a lock taken on a file that was removed meanwhile is retried on the new one."""
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock (concurrent runs into one folder are the user's to avoid)
            fcntl = None
        for _ in range(100):
            self.lock = open(self.path / LOCK_NAME, "a+")  # held for the whole run
            if fcntl is None:
                return True
            try:
                fcntl.flock(self.lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return False  # the holder's file; it is not ours to remove (see _abandon)
            try:
                current = os.stat(self.path / LOCK_NAME).st_ino
            except FileNotFoundError:
                current = None
            if current == os.fstat(self.lock.fileno()).st_ino:
                self.locked = True
                return True
            self.lock.close()  # the previous holder removed this file after we opened it: lock the new one
        return False

    def _unlock(self) -> None:
        """Remove the lock file (while still holding it, so no other run can have taken it) and release it."""
        if self.lock is None:
            return
        if self.locked:
            (self.path / LOCK_NAME).unlink(missing_ok=True)
            self.locked = False
        self.lock.close()
        self.lock = None

    def _lock_holder(self) -> str:
        try:
            pid = (self.path / LOCK_NAME).read_text().strip()
        except OSError:
            return ""
        return f" (pid {pid})" if pid else ""

    def _abandon(self) -> None:
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None
        self._unlock()
        if self.created:
            shutil.rmtree(self.path, ignore_errors=True)

    def previous_run(self) -> dict | None:
        """The record of the run whose results are in the folder now, if any."""
        try:
            return json.loads((self.path / "metrics.json").read_text())
        except (OSError, ValueError):
            return None

    def commit(self, record: dict) -> list[str]:
        """Replace the previous run's files by the staged ones and write ``metrics.json`` (atomically, last);
        returns the names of the files moved in."""
        path, staging = self.path, self.staging
        produced = sorted(entry.name for entry in staging.iterdir())
        record = {**record, "files": produced}
        previous = self.previous_run()
        marker = path / INCOMPLETE_NAME
        marker.write_text(f"run of {record.get('task')} by pid {os.getpid()} interrupted while moving its files in\n")
        for name in (previous or {}).get("files", []):
            name = str(name)
            if name in (".", "..", LOCK_NAME, INCOMPLETE_NAME, "metrics.json") or "/" in name or os.sep in name:
                continue  # only plain names of files a run wrote
            old = path / name
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink(missing_ok=True)
        for name in produced:
            target = path / name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            os.replace(staging / name, target)
        write_json_atomically(path / "metrics.json", record)
        marker.unlink()
        return produced


# ---------------------------------------------------------------------------------------------------- report
def _flatten(metrics: Any, prefix: str = "") -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = []
    if isinstance(metrics, dict):
        for key, value in metrics.items():
            rows.extend(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    else:
        rows.append((prefix, metrics))
    return rows


def _format(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    if isinstance(value, list) and len(value) <= 8:
        return "[" + ", ".join(_format(v) for v in value) + "]"
    if isinstance(value, list):
        return f"[{len(value)} values]"
    return str(value)


def summary_table(metrics: dict) -> str:
    """Two-column text table of the flattened metrics."""
    rows = [(key, _format(value)) for key, value in _flatten(metrics)]
    width = max((len(key) for key, _ in rows), default=6)
    lines = [f"{'metric':<{width}}  value", f"{'-' * width}  {'-' * 5}"]
    lines += [f"{key:<{width}}  {value}" for key, value in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------- main
@functools.lru_cache(maxsize=1)  # built once per process
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aiflow", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the tasks with a one-line description")
    run = sub.add_parser("run", help="run a task and write DIR/metrics.json, a table and figures")
    run.add_argument("task")
    run.add_argument("--seed", type=int, default=None, help=f"random seed in [0, {SEED_LIMIT})")
    run.add_argument("--trials", type=int, default=None, help="number of trials (>= 1)")
    run.add_argument("--out", type=Path, default=None, help="output folder (default runs/TASK)")
    run.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: control loops on small tensors lose to threading overhead)",
    )
    run.add_argument(
        "--config",
        type=Path,
        default=None,
        help="file of key=value lines (e.g. saved by aiflow view), read before the overrides",
    )
    run.add_argument(
        "--workers",
        type=int,
        default=None,
        help="run the trials on W Ray worker processes (needs aiflow[cluster]; docs: cluster)",
    )
    run.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run the trials on the running Ray cluster at ADDRESS (HOST:PORT or auto)",
    )
    run.add_argument("overrides", nargs="*", help="key=value overrides of the task's Config")
    view = sub.add_parser("view", help="run one trial of a task live in the browser (needs aiflow[view])")
    view.add_argument("task")
    view.add_argument("--seed", type=int, default=None, help=f"random seed in [0, {SEED_LIMIT})")
    view.add_argument("--config", type=Path, default=None, help="file of key=value lines, read before the overrides")
    view.add_argument("--host", default="127.0.0.1", help="address to serve the page on (default 127.0.0.1)")
    view.add_argument("--port", type=int, default=8080, help="port of the page (default 8080)")
    view.add_argument("--speed", type=float, default=1.0, help="simulated seconds per second (default 1: real time)")
    view.add_argument("--paused", action="store_true", help="start paused (step with the page's Step button)")
    view.add_argument("--rollouts", type=int, default=32, help="sampled rollouts drawn per mode (default 32)")
    view.add_argument("--update-hz", type=float, default=10.0, help="page updates per second (default 10)")
    view.add_argument(
        "--save", type=Path, default=None, help="where the Save button writes the config (default runs/TASK/view.conf)"
    )
    view.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    view.add_argument("overrides", nargs="*", help="key=value overrides of the task's Config")
    return parser


def main(argv: list[str] | None = None) -> int:
    """``aiflow list`` | ``aiflow run TASK [--seed N] [--trials N] [--out DIR] [--threads N] [--config FILE]
    [key=value ...]`` | ``aiflow view TASK [--port N] ... [key=value ...]``;
    returns the exit status (0 on success, 2 for a call that cannot run: unknown task, bad flag, config or
    ``--out``, ``--workers`` without Ray; nothing has run and nothing is written then; 1 when the trials could not
    finish on the workers: no new ``metrics.json``)."""
    parser = _parser()
    # overrides may come before or after the flags: collect the leftovers of a first pass
    args, extra = parser.parse_known_args(argv)
    if extra:
        if args.command not in ("run", "view") or any(item.startswith("-") for item in extra):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.overrides = [*args.overrides, *extra]

    if args.command == "list":
        entries = tasks.available()
        width = max(len(name) for name in entries)
        for name, description in entries.items():
            print(f"{name:<{width}}  {description}")
        return 0

    try:
        module = tasks.get(args.task)
    except KeyError as error:
        print(f"aiflow: error: {error.args[0]}", file=sys.stderr)
        return 2
    if args.command == "view":
        return _view(args, module)
    try:
        out = args.out or Path("runs") / args.task
        config = build_config(module, args.seed, args.trials, out, _overrides(args))
        pool = _workers.check(module, args.workers, args.cluster, args.threads)
        folder = OutputFolder(out).open()
    except (ConfigError, _workers.WorkersError) as error:
        print(f"aiflow: error: {error}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(args.threads)
    writes_files = "out" in {field.name for field in dataclasses.fields(config)}
    try:
        with folder:
            start = time.perf_counter()
            staged = dataclasses.replace(config, out=str(folder.staging)) if writes_files else config
            if pool is None:
                metrics, used = module.run(staged), None
            else:
                print(f"aiflow run {module.NAME}: trials on {pool.describe()}", file=sys.stderr)
                metrics, used = _workers.run(module, staged, pool)
            wall = time.perf_counter() - start
            previous = folder.previous_run()
            record = {"task": module.NAME, "config": dataclasses.asdict(config), "wall_time_s": wall}
            record.update({"metrics": metrics} if used is None else {"workers": used, "metrics": metrics})
            folder.commit(record)
    except _workers.RunFailed as error:
        print(f"aiflow: error: {error}; no new metrics.json: {out} is left as it was", file=sys.stderr)
        return 1
    print(summary_table(metrics))
    if used is not None:
        print("\n" + _workers.throughput_table(used))
    if previous is not None:
        print(f"\nreplaced the previous run in {out} (task {previous.get('task')})")
    print(f"\nwrote {out / 'metrics.json'} ({wall:.1f} s)")
    return 0


def _overrides(args: argparse.Namespace) -> list[str]:
    """``run`` and ``view``: check ``--threads``, then the overrides, ``--config FILE``'s lines before the command
    line's (raises :class:`ConfigError`)."""
    if args.threads < 1:
        raise ConfigError(f"--threads: expected an integer >= 1, got {args.threads}")
    return [*(read_config_file(args.config) if args.config else []), *args.overrides]


def _view(args: argparse.Namespace, module: Any) -> int:
    """``aiflow view``: check everything, then serve the live view until interrupted (Ctrl-C)."""
    try:
        if not 0 < args.port < 65536:
            raise ConfigError(f"--port: expected a port in [1, 65535], got {args.port}")
        if not args.rollouts >= 1:
            raise ConfigError(f"--rollouts: expected an integer >= 1, got {args.rollouts}")
        if not (math.isfinite(args.update_hz) and args.update_hz > 0):
            raise ConfigError(f"--update-hz: expected a number > 0, got {args.update_hz}")
        if not args.speed > 0:
            raise ConfigError(f"--speed: expected a number > 0 (inf: as fast as possible), got {args.speed}")
        config = build_config(module, args.seed, 1, Path("runs") / args.task, _overrides(args))
        from tasks._view import adapters

        adapter = adapters.for_task(module, config)
    except (ConfigError, ValueError) as error:
        print(f"aiflow: error: {error}", file=sys.stderr)
        return 2
    try:
        from tasks._view.server import LiveView
    except ImportError as error:
        print(f"aiflow: error: the live view needs its extra: pip install 'aiflow[view]' ({error})", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(args.threads)
    save = args.save or Path("runs") / args.task / "view.conf"
    try:  # Ctrl-C while the page is being built ends as cleanly as Ctrl-C later (LiveView stops its own server)
        view = LiveView(adapter, host=args.host, port=args.port, speed=args.speed, paused=args.paused,
                        rollouts=args.rollouts, update_hz=args.update_hz, save_path=save)  # fmt: skip
    except KeyboardInterrupt:
        print(f"aiflow view {module.NAME}: stopped before the page was ready")
        return 0
    print(f"aiflow view {module.NAME}: open {view.url} (Ctrl-C to stop)", flush=True)
    try:
        view.run()
    except KeyboardInterrupt:
        pass
    finally:
        view.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
