"""Boundary checks shared by the continuous controllers (messages name the argument and what was expected).

Constructors check their settings (:func:`positive_int`, :func:`positive_float`, :func:`choice`,
:func:`positive_tensor`); ``reset`` and ``step`` check their tensors (:func:`batch_tensor`, :func:`goal_tensor`) and
convert them to the controller's dtype and device (the dtype of the state given to ``reset``), so a float32 or
integer goal never crashes a float64 controller. :func:`bounded_command` is the last line of every ``step``: the
command is finite and inside the torque limits whatever happened before it.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch

from aiflow._validation import positive_int  # noqa: F401 (the controllers import it from here)

#: default largest magnitude accepted for a goal or a reading (rad, rad/s, m or px): 1e5 is beyond any joint angle,
#: joint speed or camera coordinate, and far below float64 overflow in the controllers' products (gains ~1e3,
#: precisions ~1e7)
VALUE_LIMIT = 1e5


def positive_float(value, name: str) -> float:
    """``value`` as a finite float ``> 0``; raises ValueError otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (0 < value < math.inf):
        raise ValueError(f"{name}: expected a finite positive number, got {value!r}")
    return float(value)


def choice(value, options: Sequence[str], name: str) -> str:
    """``value`` if it is one of ``options``; raises ValueError naming them otherwise."""
    if value not in options:
        raise ValueError(f"{name}: expected one of {', '.join(repr(o) for o in options)}, got {value!r}")
    return value


def positive_tensor(value, shape: tuple[int, ...], name: str) -> torch.Tensor:
    """``value`` (scalar, a trailing part of ``shape``, or ``shape``) as a float64 tensor of ``shape``; raises
    ValueError unless finite and > 0."""
    try:
        tensor = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{name}: expected a number or a tensor of shape {shape}, got {value!r}") from error
    if tensor.ndim == 0:
        tensor = tensor.expand(shape)
    elif tensor.ndim < len(shape) and tuple(tensor.shape) == shape[-tensor.ndim :]:
        tensor = tensor.expand(shape)
    if tuple(tensor.shape) != shape:
        raise ValueError(f"{name}: expected a scalar or shape {shape}, got {tuple(tensor.shape)}")
    if not torch.isfinite(tensor).all() or (tensor <= 0).any():
        raise ValueError(f"{name}: expected finite positive values, got {tensor.tolist()}")
    return tensor.clone()


def _as_float_tensor(value, name: str, like: torch.Tensor | None) -> torch.Tensor:
    """``value`` as a floating tensor (of ``like``'s dtype and device when given)."""
    if not isinstance(value, torch.Tensor):
        try:
            value = torch.as_tensor(value, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as error:
            raise ValueError(f"{name}: expected a tensor of numbers, got {type(value).__name__}") from error
    if value.dtype == torch.bool or value.is_complex():
        raise ValueError(f"{name}: expected real numbers, got dtype {value.dtype}")
    if value.is_meta:
        raise ValueError(f"{name}: a tensor on the meta device holds no values; expected one on a real device")
    if like is not None:
        return value.to(dtype=like.dtype, device=like.device)
    return value if value.is_floating_point() else value.to(torch.float64)


def batch_tensor(
    value,
    width: int,
    name: str,
    batch: int | None = None,
    like: torch.Tensor | None = None,
    limit: float = VALUE_LIMIT,
) -> torch.Tensor:
    """Check a ``(B, width)`` tensor (``(width,)`` is one arm, or every arm when ``batch`` is given): finite, every
    ``|value| <= limit``; returned in ``like``'s dtype and device (else as a floating tensor). Raises ValueError."""
    value = _as_float_tensor(value, name, like)
    shape = tuple(value.shape)
    if value.ndim == 1:
        value = value[None]
    if value.ndim != 2 or value.shape[1] != width or (batch is not None and value.shape[0] not in (1, batch)):
        expected = f"({width},) or ({batch if batch is not None else 'B'}, {width})"
        raise ValueError(f"{name}: expected shape {expected}, got {shape}")
    if value.shape[0] < 1:
        raise ValueError(f"{name}: expected at least one arm, got shape {shape}")
    if not torch.isfinite(value).all():
        raise ValueError(f"{name}: expected finite values (NaN or inf found)")
    if limit is not None and bool((value.abs() > limit).any()):
        raise ValueError(f"{name}: expected |values| <= {limit:g}, got {float(value.abs().max()):g}")
    return value


def bounded(value: torch.Tensor, limit: float = math.inf) -> bool:
    """Whether every entry of ``value`` is finite with ``|value| <= limit`` (NaN fails). The hot-path check: a
    small tensor is read once as a list (cheaper than reductions at batch 1), a large one costs one reduction."""
    if value.numel() <= 64:
        for entry in value.detach().reshape(-1).tolist():
            if not abs(entry) <= limit or abs(entry) == math.inf:  # NaN compares False
                return False
        return True
    extreme = float(value.detach().abs().amax())
    return extreme <= limit and extreme != math.inf


def goal_tensor(value, like: torch.Tensor, name: str = "goal", limit: float = VALUE_LIMIT) -> torch.Tensor:
    """A goal ``(n,)`` or ``(B, n)`` for the ``(B, n)`` tensor ``like`` (e.g. the position belief), checked and
    broadcast to ``(B, n)`` in its dtype; raises ValueError naming ``name``. The hot path costs one reduction."""
    if isinstance(value, torch.Tensor) and value.dtype == like.dtype and value.device == like.device:
        batch, width = like.shape
        if value.shape in ((width,), (1, width), (batch, width)) and bounded(value, limit):
            return value.expand(batch, width)
    return batch_tensor(value, like.shape[1], name, like.shape[0], like, limit).expand(like.shape)


def torque_limit(value: float | Sequence[float] | None, n: int) -> torch.Tensor | None:
    """``torque_limit`` (None, a scalar or ``(n,)``) as a positive ``(n,)`` tensor, or None (unbounded)."""
    if value is None:
        return None
    return positive_tensor(value, (n,), "torque_limit")


def bounded_command(
    action: torch.Tensor, previous: torch.Tensor, limit: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The command actually sent: ``clip(u, -u_max, u_max)`` where ``u`` ``(B, n)`` is finite, else the previous
    (finite) command ``previous`` ``(B, n)`` held. Returns the command and ``(B,)`` True where ``u`` was not finite
    (None when every arm was finite: the common case costs one read, see :func:`bounded`)."""
    held = None
    if not bounded(action):
        held = ~torch.isfinite(action).all(-1)
        action = torch.where(held[:, None], previous, action)
    if limit is not None:
        action = torch.maximum(torch.minimum(action, limit), -limit)
    return action, held
