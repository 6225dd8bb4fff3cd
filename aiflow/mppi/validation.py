"""Boundary checks of the MPPI controllers (:class:`aiflow.mppi.MPPI`, :mod:`aiflow.compat.pytorch_mppi`): each
raises ``ValueError`` (a bad value) or ``TypeError`` (a wrong type) naming the argument and what was expected, so
a bad setting fails at construction instead of deep in torch or as a NaN command later."""

from __future__ import annotations

import math
import numbers

import torch


def torch_device(device, name: str = "device") -> torch.device:
    """``device`` as a ``torch.device`` that this machine has (``"cpu"``, ``"cuda:0"`` where CUDA is available)."""
    if isinstance(device, bool) or not isinstance(device, str | torch.device | int):
        raise TypeError(f"{name}: expected a device string such as 'cpu' or 'cuda:0', got {device!r}")
    try:
        resolved = torch.device(device)
        torch.empty(0, device=resolved)
    except (RuntimeError, AssertionError) as error:  # an unknown name, or CUDA missing ("not compiled with CUDA")
        raise ValueError(f"{name}: {device!r} is not a device available here ({error})") from error
    if resolved.type == "meta":
        raise ValueError(f"{name}: the meta device holds no values to control with; expected e.g. 'cpu'")
    return resolved


def seed_value(seed, name: str = "seed") -> int | None:
    """``seed`` as an int (or None for an unseeded generator)."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"{name}: expected an int or None, got {seed!r}")
    if not -(2**63) <= int(seed) < 2**64:
        raise ValueError(f"{name}: expected an int that fits in 64 bits, got {seed!r}")
    return int(seed)


def representable_positive(value, name: str, dtype: torch.dtype) -> float:
    """``value`` as a float that is finite and > 0 **in** ``dtype`` (at least its smallest normal number, at most
    its largest): a temperature of 1e-300 is 0 in float32 and ``exp(-S / 0)`` is NaN, one of 1e300 is inf."""
    try:
        number = float(value)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}") from error
    if isinstance(value, bool) or not math.isfinite(number) or number <= 0:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    info = torch.finfo(dtype)
    if not info.tiny <= number <= info.max:
        raise ValueError(f"{name}: expected a value between {info.tiny:.3g} and {info.max:.3g}, representable in "
                         f"{dtype}, got {value!r}")  # fmt: skip
    return number


def real_tensor(value, name: str, dtype: torch.dtype, device) -> torch.Tensor:
    """``value`` (a number, list, array or tensor of real numbers) as a tensor of ``dtype`` on ``device``; complex
    values (whose imaginary part a cast would drop) and non-numeric input raise a ``TypeError`` naming ``name``."""
    if value is None or isinstance(value, str):
        raise TypeError(f"{name}: expected real numbers (a number, list or tensor), got {value!r}")
    try:
        tensor = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as error:
        kind = type(value).__name__
        raise TypeError(f"{name}: expected real numbers (a number, list or tensor), got {kind}") from error
    if tensor.is_complex():
        raise TypeError(f"{name}: expected real numbers, got dtype {tensor.dtype}")
    if tensor.is_meta:
        raise ValueError(f"{name}: a tensor on the meta device holds no values; expected one on a real device")
    return tensor.to(dtype=dtype, device=device)


def finite_tensor(value, name: str, dtype: torch.dtype, device) -> torch.Tensor:
    """:func:`real_tensor` whose values are all finite (no NaN, no inf)."""
    tensor = real_tensor(value, name, dtype, device)
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return tensor


def eta_bounds_pair(eta_bounds, name: str = "eta_bounds") -> tuple[torch.Tensor, torch.Tensor]:
    """``(eta_min, eta_max)`` (floats or ``(B,)`` tensors) as float64 tensors with ``1 <= eta_min <= eta_max`` and
    ``eta_min`` finite (``eta_max = inf``: no upper bound)."""
    try:
        eta_min, eta_max = (real_tensor(v, name, torch.float64, "cpu") for v in eta_bounds)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: expected a pair (eta_min, eta_max) of numbers, got {eta_bounds!r}") from error
    if not bool(torch.all((1 <= eta_min) & (eta_min <= eta_max) & torch.isfinite(eta_min))):
        raise ValueError(f"{name}: expected 1 <= eta_min <= eta_max with eta_min finite, got {eta_bounds}")
    return eta_min, eta_max


def roll_out(model, state, controls: torch.Tensor, dtype: torch.dtype, what: str, fix: str):
    """``model(state, controls)`` (a rollout's step and terminal costs), where a model failing on the controller's
    dtype (float64 dynamics fed float32 inputs, or the reverse) raises a ``TypeError`` naming ``what`` failed and
    how to fix it (``fix``), instead of torch's message from inside the user's code."""
    try:
        return model(state, controls)
    except RuntimeError as error:
        if "dtype" not in str(error) and "scalar type" not in str(error):
            raise
        raise TypeError(f"{what}: failed on the controller's {dtype} states and inputs ({error}); {fix}") from error
