"""What a continuous controller reports about its last step, and the check of its readings.

Every controller (:class:`~aiflow.continuous.AIC`, :class:`~aiflow.continuous.StateEstimator` and so
:class:`~aiflow.continuous.UAIC`) keeps a :class:`ControllerStatus` and exposes it as ``info``: per arm one of

* ``ok``: every reading valid, the command computed from them;
* ``reading_invalid``: at least one reading NaN, infinite or beyond the controller's ``value_limit``; that sensor
  left this step (zero prediction error, as a zero precision would) and the others were used;
* ``all_sensors_lost``: no sensor of the arm gave a valid reading (invalid or taken out by the fault monitor);
  the controller's safe behaviour applies (the u-AIC holds its last position belief, the AIC its last command);
* ``no_valid_command``: the computed command was not finite (an overflow); the previous command was held.

The most severe one wins. ``info`` also gives the flags themselves: ``invalid_readings`` ``(B, S)``,
``all_sensors_lost`` and ``command_held`` ``(B,)``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch

from aiflow.continuous._validation import bounded

#: the status codes of ``info['status']``, by index
STATUS_NAMES = ("ok", "reading_invalid", "all_sensors_lost", "no_valid_command")


class ControllerStatus:
    """Per-arm flags of the last step of a controller with ``sensors`` sensors, for ``batch`` arms."""

    def __init__(self, batch: int, sensors: int, device: torch.device | str = "cpu") -> None:
        self.invalid_readings = torch.zeros(batch, sensors, dtype=torch.bool, device=device)
        self.all_sensors_lost = torch.zeros(batch, dtype=torch.bool, device=device)
        self.command_held = torch.zeros(batch, dtype=torch.bool, device=device)
        self._clear = True

    def update_readings(self, invalid: torch.Tensor | None, disabled: torch.Tensor | None) -> None:
        """Record this step's ``invalid`` readings ``(B, S)`` (None: all valid) given the sensors ``disabled``
        ``(B, S)`` by recovery (None: none); an arm with every sensor invalid or disabled has lost them all."""
        if invalid is None and disabled is None:
            if not self._clear:
                self.invalid_readings = torch.zeros_like(self.invalid_readings)
                self.all_sensors_lost = torch.zeros_like(self.all_sensors_lost)
                self._clear = not bool(self.command_held.any())
            return
        lost = disabled if invalid is None else (invalid if disabled is None else invalid | disabled)
        self.invalid_readings = torch.zeros_like(self.invalid_readings) if invalid is None else invalid
        self.all_sensors_lost = lost.all(-1)
        self._clear = False

    def update_command(self, held: torch.Tensor | None) -> None:
        """Record the arms ``(B,)`` whose command was not finite and was held (None: none)."""
        if held is None:
            if not self._clear:
                self.command_held = torch.zeros_like(self.command_held)
                self._clear = not bool(self.invalid_readings.any() or self.all_sensors_lost.any())
            return
        self.command_held = held
        self._clear = False

    def info(self) -> dict[str, torch.Tensor | tuple[str, ...]]:
        """``status`` ``(B,)`` long (index into ``status_names``), the flags, and ``status_names``."""
        status = torch.zeros_like(self.command_held, dtype=torch.long)
        status = torch.where(self.invalid_readings.any(-1), 1, status)
        status = torch.where(self.all_sensors_lost, 2, status)
        status = torch.where(self.command_held, 3, status)
        return {
            "status": status,
            "status_names": STATUS_NAMES,
            "invalid_readings": self.invalid_readings.clone(),
            "all_sensors_lost": self.all_sensors_lost.clone(),
            "command_held": self.command_held.clone(),
        }


def clean_readings(
    readings,
    expected: Mapping[str, tuple[int, torch.Tensor | Callable[[], torch.Tensor]]],
    like: torch.Tensor,
    limit: float,
) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
    """Check ``readings`` (a mapping or TensorDict) against ``expected`` (name -> reading width ``m_s`` and the
    fallback ``(B, m_s)`` used where a reading is invalid, or a function that makes it) in ``like``'s dtype and
    device. A missing entry or a wrong shape raises ValueError; a row with a NaN, an infinite value or one beyond
    ``limit`` is invalid and replaced by the fallback. Returns the clean readings and ``(B, S)`` invalid flags (None
    when all are valid: one reduction per sensor on that path)."""
    batch = like.shape[0]
    clean: dict[str, torch.Tensor] = {}
    flags: dict[str, torch.Tensor] = {}
    for name, (width, fallback) in expected.items():
        try:
            value = readings[name]
        except (KeyError, TypeError, IndexError) as error:
            raise ValueError(f"readings: expected an entry {name!r} of shape ({batch}, {width})") from error
        if not isinstance(value, torch.Tensor):
            try:
                value = torch.as_tensor(value, dtype=like.dtype)
            except (TypeError, ValueError, RuntimeError) as error:
                raise ValueError(f"readings[{name!r}]: expected a ({batch}, {width}) tensor of numbers") from error
        if tuple(value.shape) != (batch, width):
            raise ValueError(f"readings[{name!r}]: expected shape ({batch}, {width}), got {tuple(value.shape)}")
        if value.dtype == torch.bool or value.is_complex() or value.is_meta:
            got = "a meta tensor (no values)" if value.is_meta else f"dtype {value.dtype}"
            raise ValueError(f"readings[{name!r}]: expected real numbers, got {got}")
        if value.dtype != like.dtype or value.device != like.device:
            value = value.to(dtype=like.dtype, device=like.device)
        if not bounded(value, limit):
            bad = ~(value.abs() <= limit).all(-1)
            substitute = fallback() if callable(fallback) else fallback
            value = torch.where(bad[:, None], substitute.detach().to(value), value)
            flags[name] = bad
        clean[name] = value
    if not flags:
        return clean, None
    no_flag = torch.zeros(batch, dtype=torch.bool, device=like.device)
    return clean, torch.stack([flags.get(name, no_flag) for name in expected], -1)
