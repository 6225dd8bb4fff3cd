"""Boundary checks for categorical tensors: fail early with a message naming the matrix, factor and column."""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch

STOCHASTIC_TOLERANCE = 1e-4

#: the largest policy or action precision: in float32 ``gamma G`` overflows to inf (and the plan posterior to NaN)
#: once ``gamma |G|`` passes 3.4e38, while at 1e10 a free-energy difference of 1e-8 already weighs ``exp(-100)``,
#: a hard choice of the best plan
PRECISION_LIMIT = 1e10

#: the largest log-preference magnitude (nats; pymdp's C): at +-3e38 (finite in float32) ``log_softmax(C)`` is -inf
#: and the plan posterior NaN; 1e6 nats is a preference ratio far beyond any float, and keeps ``gamma G`` finite
#: for every precision up to :data:`PRECISION_LIMIT`
LOG_PREFERENCE_LIMIT = 1e6


def as_tensor(value, name: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Convert ``value`` to a floating tensor, rejecting non-numeric and complex input (whose imaginary part a cast
    would drop) with the argument's name."""
    if isinstance(value, torch.Tensor):
        if value.is_meta:
            raise ValueError(f"{name}: a tensor on the meta device holds no values; expected one on a real device")
        complex_values = value.is_complex()
    else:
        try:
            complex_values = isinstance(value, complex | np.ndarray | list | tuple) and np.iscomplexobj(value)
        except (TypeError, ValueError, RuntimeError):  # e.g. a list of tensors that need a gradient: torch decides
            complex_values = False
    if complex_values:
        raise ValueError(f"{name}: expected real numbers, got complex values")
    try:
        tensor = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{name}: expected a numeric array, got {type(value).__name__}") from error
    return tensor


def _is_complex(value) -> bool:
    """Whether an array-like ``value`` (numpy, jax or torch) holds complex numbers."""
    dtype = getattr(value, "dtype", None)
    if isinstance(dtype, torch.dtype):
        return dtype.is_complex
    try:
        return np.dtype(dtype).kind == "c"
    except TypeError:
        return False


def precision(value, name: str) -> float:
    """A precision (inverse temperature) as a float in ``(0, PRECISION_LIMIT]`` (a Python or numpy number, or a
    zero-dimensional numpy / jax / torch array)."""
    array_number = getattr(value, "ndim", None) == 0 and "bool" not in str(getattr(value, "dtype", "bool"))
    if not isinstance(value, numbers.Real) and array_number and not _is_complex(value):
        try:
            value = float(value)
        except (TypeError, ValueError, RuntimeError):
            pass
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 < value <= PRECISION_LIMIT:
        detail = " (and <= 1e10: larger ones overflow gamma G in float32)" if isinstance(value, numbers.Real) else ""
        raise ValueError(f"{name}: expected a finite number > 0{detail}, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


def check_finite_nonnegative(tensor: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``tensor`` has NaN, infinite or negative entries."""
    if torch.isnan(tensor).any():
        index = tuple(int(i) for i in torch.nonzero(torch.isnan(tensor))[0])
        raise ValueError(f"{name}: contains NaN at index {index}")
    if torch.isinf(tensor).any():
        index = tuple(int(i) for i in torch.nonzero(torch.isinf(tensor))[0])
        raise ValueError(f"{name}: contains an infinite value at index {index}")
    if (tensor < 0).any():
        index = tuple(int(i) for i in torch.nonzero(tensor < 0)[0])
        raise ValueError(f"{name}: negative probability {float(tensor[index]):.4g} at index {index}")


def check_columns_stochastic(matrix: torch.Tensor, name: str, axis: int = 0) -> None:
    """Raise ``ValueError`` unless every column (slice along ``axis``) is a categorical distribution.

    ``axis`` is the axis that must sum to one (the outcome / next-state axis). The message names the first
    offending column by its index over the remaining axes.
    """
    check_finite_nonnegative(matrix, name)
    sums = matrix.sum(dim=axis)
    bad = (sums - 1.0).abs() > STOCHASTIC_TOLERANCE
    if bad.any():
        index = tuple(int(i) for i in torch.nonzero(bad)[0])
        column = index[0] if len(index) == 1 else index
        raise ValueError(
            f"{name}: column {column} sums to {float(sums[index]):.6g}; every column must be a categorical "
            f"distribution (non-negative, summing to 1)"
        )


def check_shape(tensor: torch.Tensor, expected: tuple[int, ...], name: str) -> None:
    """Raise ``ValueError`` unless ``tensor.shape == expected``."""
    if tuple(tensor.shape) != tuple(expected):
        raise ValueError(f"{name}: expected shape {tuple(expected)}, got {tuple(tensor.shape)}")
