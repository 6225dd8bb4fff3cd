"""Boundary checks that every sub-package's constructors share (the sub-packages' own checks live beside them:
:mod:`aiflow.discrete.validation`, :mod:`aiflow.mppi.validation`, ``aiflow.continuous._validation``)."""

from __future__ import annotations

import numbers

import torch


def positive_int(value, name: str, minimum: int = 1) -> int:
    """``value`` as an int ``>= minimum``; raises ValueError otherwise (bools are not ints here)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return int(value)


def floating_dtype(dtype, name: str = "dtype") -> torch.dtype:
    """``dtype`` if it is a real floating ``torch.dtype`` (float16 / bfloat16 / float32 / float64); a ``TypeError``
    naming ``name`` otherwise."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"{name}: expected a floating torch.dtype (e.g. torch.float32), got {dtype!r}")
    return dtype
