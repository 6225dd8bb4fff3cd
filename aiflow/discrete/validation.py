"""Boundary checks for categorical tensors: fail early with a message naming the matrix, factor and column."""

from __future__ import annotations

import torch

STOCHASTIC_TOLERANCE = 1e-4


def as_tensor(value, name: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Convert ``value`` to a floating tensor, rejecting non-numeric input with the argument's name."""
    try:
        tensor = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{name}: expected a numeric array, got {type(value).__name__}") from error
    return tensor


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
