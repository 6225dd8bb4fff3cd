"""Boundary checks shared by the continuous controllers (messages name the argument and what was expected)."""

from __future__ import annotations

from collections.abc import Sequence

import torch


def positive_tensor(value, shape: tuple[int, ...], name: str) -> torch.Tensor:
    """``value`` (scalar or ``shape``) as a float64 tensor of ``shape``; raises ValueError unless finite and > 0."""
    tensor = torch.as_tensor(value, dtype=torch.float64)
    if tensor.ndim == 0:
        tensor = tensor.expand(shape)
    elif tensor.ndim < len(shape) and tuple(tensor.shape) == shape[-tensor.ndim :]:
        tensor = tensor.expand(shape)
    if tuple(tensor.shape) != shape:
        raise ValueError(f"{name}: expected a scalar or shape {shape}, got {tuple(tensor.shape)}")
    if not torch.isfinite(tensor).all() or (tensor <= 0).any():
        raise ValueError(f"{name}: expected finite positive values, got {tensor.tolist()}")
    return tensor.clone()


def positive_float(value: float, name: str) -> float:
    if not (isinstance(value, (int, float)) and value > 0 and value < float("inf")):
        raise ValueError(f"{name}: expected a finite positive number, got {value!r}")
    return float(value)


def batch_tensor(value: torch.Tensor, width: int, name: str, batch: int | None = None) -> torch.Tensor:
    """Check a finite ``(B, width)`` tensor (``(width,)`` is broadcast to one arm)."""
    if not isinstance(value, torch.Tensor):
        value = torch.as_tensor(value, dtype=torch.float64)
    if value.ndim == 1:
        value = value[None]
    if value.ndim != 2 or value.shape[1] != width or (batch is not None and value.shape[0] not in (1, batch)):
        expected = f"({batch if batch is not None else 'B'}, {width})"
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(value.shape)}")
    if not torch.isfinite(value).all():
        raise ValueError(f"{name}: expected finite values (NaN or inf found)")
    return value


def torque_limit(value: float | Sequence[float] | None, n: int) -> torch.Tensor | None:
    if value is None:
        return None
    return positive_tensor(value, (n,), "torque_limit")
