"""Stages 3 and 4 of the MPPI iteration (temperature, weights, weighted plan, best sample) in one Warp launch.

For each of B problems with K sample costs ``S`` and controls ``V`` ``(K, T, m)``:

1. ``rho = min_k S_k`` over the finite costs (the problem is infeasible if there is none);
2. the temperature search of :func:`aiflow.mppi.temperature.adapt_temperature_bisection`, run the same way:
   if ``eta(beta) = sum_k exp(-(S_k - rho) / beta)`` is outside ``[eta_min, eta_max]``, ``ln beta`` is searched
   on ``[ln beta - bracket, ln beta + bracket]`` for ``eta = sqrt(eta_min eta_max)`` by ``iterations`` rounds of a
   ``points``-ary search (the cell in which eta crosses the target; here each round finds that cell by a binary
   search over its ``points - 1`` interior points, ``log2(points)`` sums over K instead of ``points - 1``);
3. ``w_k = exp(-(S_k - rho) / beta) / eta`` (zero for non-finite costs), ``eta`` at the new beta;
4. ``U* = sum_k w_k V_k``, and the lowest-cost sample shifted by one step ``[V_1, ..., V_{T-1}, V_{T-1}]``.

An infeasible problem keeps its beta, gets zero weights and eta, and returns ``fallback`` as ``U*`` and
``previous_best`` as the best sample, as the torch stages do. The torch stages
(:func:`aiflow.mppi.stages.adapt_temperature`, :func:`aiflow.mppi.temperature.importance_weights`,
:func:`aiflow.mppi.stages.weighted_plan`, :func:`aiflow.mppi.stages.best_sample`) remain the reference and the
differentiable path; this launch computes the same quantities in float32 with another summation order, so the
results agree to float32 rounding (and the searched cell, hence beta, is the same unless an eta lies within
rounding of the target). On the CPU it replaces some twenty small torch operations per stage by one kernel.
"""

from __future__ import annotations

import functools
import math

import torch
import warp as wp

from physics.replay import RecordedLaunch, array_descriptor, cached_descriptor

__all__ = ["BoundFusedUpdate", "fused_update", "weighting_kernel"]

# exp(-87) = 1.6e-38 is still a normal float32 (see aiflow.mppi.temperature): sums floor their exponents there
_EXP_FLOOR = -87.0


@wp.func
def _eta(shifted: wp.array2d(dtype=wp.float32), b: int, samples: int, inverse_beta: float) -> float:
    """``sum_k exp(max((rho - S_k) / beta, -87))`` from the shifted costs ``rho - S_k`` of row ``b`` (``-inf``
    where not finite: those add ``exp(-87)``, below float32 resolution of an eta >= 1)."""
    total = wp.float32(0.0)
    for k in range(samples):
        total += wp.exp(wp.max(shifted[b, k] * inverse_beta, _EXP_FLOOR))
    return total


@wp.func
def _shift_into(
    out: wp.array2d(dtype=wp.float32),
    b: int,
    plan_at: int,
    width_tm: int,
    control_dim: int,
    shifted_plan: wp.array2d(dtype=wp.float32),
):
    """Row b of ``shifted_plan`` ``(B, T m)``: ``U*`` of ``out`` shifted by one step, the last step repeated."""
    last = width_tm - control_dim
    for d in range(width_tm):
        shifted_plan[b, d] = out[b, plan_at + wp.min(d + control_dim, last + d % control_dim)]


@wp.kernel
def weighting_kernel(
    costs: wp.array2d(dtype=wp.float32),
    controls: wp.array3d(dtype=wp.float32),
    fallback: wp.array2d(dtype=wp.float32),
    best: wp.array2d(dtype=wp.float32),
    log_beta: wp.array(dtype=wp.float32),
    eta_min: wp.array(dtype=wp.float32),
    eta_max: wp.array(dtype=wp.float32),
    adapt: int,
    points: int,
    iterations: int,
    bracket: float,
    log_beta_min: float,
    log_beta_max: float,
    control_dim: int,
    shift: int,
    out: wp.array2d(dtype=wp.float32),
    shifted_plan: wp.array2d(dtype=wp.float32),
    feasible: wp.array(dtype=wp.bool),
):
    """One thread per problem b: costs ``(B, K)``, controls ``(B, K, T m)``, fallback ``(B, T m)``, eta bounds
    ``(B,)``. Updates ``best`` ``(B, T m)`` (the shifted best sample) and ``log_beta`` ``(B,)`` in place where the
    problem is feasible, and writes row b of ``out`` ``(B, K + T m + 2)``: the weights ``[0, K)``, ``U*``
    ``[K, K + T m)``, then eta and rho (module docstring), and the feasibility as the bool ``feasible[b]``; with
    ``shift`` also the warm start ``[U*_1, ..., U*_{T-1}, U*_{T-1}]`` into ``shifted_plan`` ``(B, T m)`` (which may
    be ``fallback``: it is read before)."""
    b = wp.tid()
    samples = costs.shape[1]
    width_tm = controls.shape[2]
    plan_at = samples
    stats_at = samples + width_tm
    rho = float(wp.inf)
    argmin = wp.int32(-1)
    for k in range(samples):
        cost = costs[b, k]
        if wp.isfinite(cost) and cost < rho:
            rho = cost
            argmin = k
    beta = wp.exp(log_beta[b])
    if argmin < 0:  # no finite cost: keep beta and the previous plan, zero weights
        for k in range(samples):
            out[b, k] = 0.0
        for d in range(width_tm):
            out[b, plan_at + d] = fallback[b, d]
        out[b, stats_at] = 0.0
        out[b, stats_at + 1] = rho
        feasible[b] = False
        if shift != 0:
            _shift_into(out, b, plan_at, width_tm, control_dim, shifted_plan)
        return
    # the shifted costs rho - S_k (-inf where not finite) as scratch in the weights' slots
    for k in range(samples):
        cost = costs[b, k]
        shifted = -float(wp.inf)
        if wp.isfinite(cost):
            shifted = rho - cost
        out[b, k] = shifted
    if adapt != 0:
        eta_now = _eta(out, b, samples, 1.0 / beta)
        low_bound = eta_min[b]
        high_bound = eta_max[b]
        if eta_now < low_bound * (1.0 - 1e-6) or eta_now > high_bound * (1.0 + 1e-6):
            target = wp.sqrt(low_bound * high_bound)
            log_now = wp.log(beta)
            low = wp.clamp(log_now - bracket, log_beta_min, log_beta_max)
            width = wp.clamp(log_now + bracket, log_beta_min, log_beta_max) - low
            step = 1.0 / float(points)
            for _ in range(iterations):
                # below = #{j in 1 .. points - 1 : eta(low + width j / points) <= target}; eta increases with j
                lo = wp.int32(0)
                hi = points - 1
                while lo < hi:
                    mid = (lo + hi + 1) // 2
                    if _eta(out, b, samples, wp.exp(-(low + width * (float(mid) * step)))) <= target:
                        lo = mid
                    else:
                        hi = mid - 1
                width = width / float(points)
                low = low + width * float(lo)
            beta = wp.exp(low + 0.5 * width)
    inverse_beta = 1.0 / beta
    eta = wp.float32(0.0)
    for k in range(samples):
        w = wp.exp(wp.max(out[b, k] * inverse_beta, _EXP_FLOOR))
        if not wp.isfinite(costs[b, k]):
            w = 0.0
        out[b, k] = w
        eta += w
    for d in range(width_tm):
        out[b, plan_at + d] = 0.0
    inverse_eta = 1.0 / eta
    for k in range(samples):
        w = out[b, k] * inverse_eta
        out[b, k] = w
        if w > 0.0:
            for d in range(width_tm):
                out[b, plan_at + d] += w * controls[b, k, d]
    last = width_tm - control_dim
    for d in range(width_tm):
        best[b, d] = controls[b, argmin, wp.min(d + control_dim, last + d % control_dim)]
    log_beta[b] = wp.log(beta)
    out[b, stats_at] = eta
    out[b, stats_at + 1] = rho
    feasible[b] = True
    if shift != 0:
        _shift_into(out, b, plan_at, width_tm, control_dim, shifted_plan)


#: one recorded launch per torch device, replayed with every argument set per call
_RECORDED: dict[torch.device, RecordedLaunch] = {}


@functools.lru_cache(maxsize=64)
def _constant(value: float, batch: int, device: torch.device) -> torch.Tensor:
    """A read-only ``(batch,)`` float32 tensor filled with ``value`` (cached: same tensor, same descriptor)."""
    return torch.full((batch,), float(value), dtype=torch.float32, device=device)


@functools.lru_cache(maxsize=16)
def _log(value: float) -> float:
    return math.log(value)


def _bound(value, batch: int, device: torch.device) -> torch.Tensor:
    if isinstance(value, int | float):
        return _constant(float(value), batch, device)
    return torch.as_tensor(value, dtype=torch.float32, device=device).expand(batch).contiguous()


def _search_scalars(adapt: bool, points, iterations, bracket, beta_min, beta_max, m: int) -> tuple:
    """The kernel's scalar arguments of the temperature search (checked) and the control width ``m``."""
    if points < 2 or iterations < 1:
        raise ValueError(f"points and iterations: expected >= 2 and >= 1, got {points} and {iterations}")
    return (int(adapt), int(points), int(iterations), float(bracket), _log(beta_min), _log(beta_max), m)


def _split(out: torch.Tensor, feasible: torch.Tensor, samples: int, horizon: int, m: int):
    """The kernel's output rows ``(B, K + T m + 2)`` and its feasibility ``(B,)`` bool as ``(U* (B, T, m), weights,
    eta, rho, feasible)``, views of them."""
    weights, optimal, stats = out.split((samples, horizon * m, 2), dim=1)  # one op for the views
    eta, rho = stats.unbind(1)
    return optimal.view(out.shape[0], horizon, m), weights, eta, rho, feasible


def fused_update(
    costs: torch.Tensor,
    controls: torch.Tensor,
    log_beta: torch.Tensor,
    best: torch.Tensor | None,
    fallback: torch.Tensor,
    eta_bounds: tuple[float | torch.Tensor, float | torch.Tensor] | None,
    *,
    points: int = 16,
    iterations: int = 3,
    bracket: float = 8.0,
    beta_min: float = 1e-8,
    beta_max: float = 1e8,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Temperature, weights, weighted plan and best sample of B problems in one launch (module docstring).

    Parameters
    ----------
    costs : ``(B, K)`` float32 trajectory costs (inf / NaN: infeasible samples).
    controls : ``(B, K, T, m)`` float32 samples.
    log_beta : ``(B,)`` float32 ln of the temperature, **updated in place** (the search starts from it; kept
        where eta is in bounds or the problem is infeasible).
    best : ``(B, T, m)`` float32 contiguous, **updated in place** to the lowest-cost sample shifted by one step
        (kept where the problem is infeasible); None where the caller keeps no best sample (e.g. M3P2I's global
        blend).
    fallback : ``(B, T, m)`` float32, the ``U*`` of infeasible problems (e.g. the previous plan).
    eta_bounds : ``(eta_min, eta_max)`` floats or ``(B,)`` tensors, or None to keep beta.
    points, iterations, bracket, beta_min, beta_max : the search of
        :func:`aiflow.mppi.temperature.adapt_temperature_bisection`.

    Returns
    -------
    ``(U* (B, T, m), weights (B, K), eta (B,), rho (B,) (inf if infeasible), feasible (B,) bool)``, views of the
    launch's two output buffers; no gradient flows (use the torch stages for that).
    """
    if costs.ndim != 2 or controls.ndim != 4 or controls.shape[:2] != costs.shape:
        raise ValueError(f"costs (B, K) and controls (B, K, T, m): got {tuple(costs.shape)}, {tuple(controls.shape)}")
    batch, samples, horizon, m = controls.shape
    adapt = eta_bounds is not None
    scalars = _search_scalars(adapt, points, iterations, bracket, beta_min, beta_max, m)
    width = horizon * m
    device = costs.device
    if best is None:  # written by the kernel, read by nobody
        best = torch.empty(batch, horizon, m, dtype=torch.float32, device=device)
    float32 = torch.float32
    if not (costs.dtype == controls.dtype == log_beta.dtype == best.dtype == fallback.dtype == float32
            and costs.device == controls.device == log_beta.device == best.device == fallback.device
            and log_beta.shape == (batch,) and best.shape == fallback.shape == (batch, horizon, m)):  # fmt: skip
        # one comparison chain on the control-rate path; the message names the first argument that differs
        checks = (("costs", costs, None), ("controls", controls, None), ("log_beta", log_beta, (batch,)),
                  ("best", best, (batch, horizon, m)), ("fallback", fallback, (batch, horizon, m)))  # fmt: skip
        for name, value, shape in checks:
            if value.dtype != float32 or value.device != device or (shape is not None and value.shape != shape):
                raise ValueError(f"{name}: expected a float32 tensor on {device} of shape "
                                 f"{shape or tuple(value.shape)}, got {value.dtype} on {value.device} of shape "
                                 f"{tuple(value.shape)}")  # fmt: skip
    if not (best.is_contiguous() and log_beta.is_contiguous()):
        raise ValueError("best and log_beta: expected contiguous tensors (they are updated in place)")
    eta_min, eta_max = (_bound(v, batch, device) for v in (eta_bounds if adapt else (1.0, 1.0)))
    out = torch.empty(batch, samples + width + 2, dtype=torch.float32, device=device)
    feasible = torch.empty(batch, dtype=torch.bool, device=device)
    # descriptors hold no autograd state: the tensors need no detach (no gradient flows out of this launch)
    arrays = (costs, controls.reshape(batch, samples, width), fallback.reshape(batch, width), best.view(batch, width),
              log_beta, eta_min, eta_max)  # fmt: skip
    launch = _RECORDED.get(device)
    if launch is None:
        wp.init()  # no-op once Warp is initialised
        wp_device = str(wp.device_from_torch(device))
        inputs = [wp.from_torch(x.detach()) for x in arrays] + [*scalars, 0]
        # no shift: the plan argument is never written
        outputs = [wp.from_torch(out), wp.from_torch(arrays[2]), wp.from_torch(feasible)]
        launch = _RECORDED[device] = RecordedLaunch(weighting_kernel, batch, inputs, outputs, wp_device)
    launch.set_dim(batch)
    launch.set_arrays(0, [cached_descriptor(value) for value in arrays])
    launch.set_scalars(len(arrays), scalars)
    launch.set_arrays(len(arrays) + len(scalars) + 1, [array_descriptor(out), cached_descriptor(arrays[2]),
                                                       array_descriptor(feasible)])  # fmt: skip
    launch.run(device)
    return _split(out, feasible, samples, horizon, m)


class BoundFusedUpdate:
    """:func:`fused_update` bound to one controller's persistent tensors, for the control-rate loop: the launch is
    recorded once with ``log_beta``, ``best``, ``fallback``, the eta bounds and its output bound, so that a call
    sets only the costs and the controls, and only where their tensors moved (a persistent controls buffer, as the
    recorded evaluation's, is set once; no argument checks beyond one shape and dtype comparison). The outputs are
    views of one buffer made with the launch, overwritten by the next call (a caller that keeps them clones them).
    The same kernel and arguments as :func:`fused_update`, hence the same results.

    Parameters
    ----------
    samples : K.
    log_beta : ``(B,)`` float32 contiguous, updated in place by every call.
    best : ``(B, T, m)`` float32 contiguous, updated in place, or None (no best sample kept).
    fallback : ``(B, T, m)`` float32 contiguous, read by every call (e.g. the controller's plan).
    eta_bounds : as for :func:`fused_update`; tensor bounds are read again by every call (in-place edits count).
    shift_into : ``(B, T, m)`` float32 contiguous that every call sets to the warm start
        ``[U*_1, ..., U*_{T-1}, U*_{T-1}]`` (:func:`aiflow.mppi.stages.shift_plan` of ``U*``; it may be
        ``fallback``, e.g. the controller's plan, which the launch reads first), or None.
    points, iterations, bracket, beta_min, beta_max : the search of :func:`fused_update`.
    """

    def __init__(
        self,
        samples: int,
        log_beta: torch.Tensor,
        best: torch.Tensor | None,
        fallback: torch.Tensor,
        eta_bounds: tuple[float | torch.Tensor, float | torch.Tensor] | None,
        *,
        shift_into: torch.Tensor | None = None,
        points: int = 16,
        iterations: int = 3,
        bracket: float = 8.0,
        beta_min: float = 1e-8,
        beta_max: float = 1e8,
    ):
        batch, horizon, m = fallback.shape
        device = fallback.device
        if best is None:
            best = torch.empty(batch, horizon, m, dtype=torch.float32, device=device)
        for name, value, shape in (("log_beta", log_beta, (batch,)), ("best", best, fallback.shape),
                                   ("fallback", fallback, fallback.shape),
                                   ("shift_into", fallback if shift_into is None else shift_into,
                                    fallback.shape)):  # fmt: skip
            if (
                value.dtype != torch.float32
                or value.device != device
                or value.shape != shape
                or not (value.is_contiguous())
            ):
                raise ValueError(f"{name}: expected a contiguous float32 tensor {tuple(shape)} on {device}, got "
                                 f"{value.dtype} {tuple(value.shape)} on {value.device}")  # fmt: skip
        adapt = eta_bounds is not None
        scalars = _search_scalars(adapt, points, iterations, bracket, beta_min, beta_max, m)
        self.shape, self.device = (batch, samples, horizon, m), device
        self.bound = (log_beta, best, fallback, eta_bounds)
        self.shift_into = shift_into
        self._width = horizon * m
        self._tensor_bounds = adapt and not all(isinstance(v, int | float) for v in eta_bounds)
        if self._tensor_bounds:  # copied in every call, so that in-place edits of the caller's bounds count
            self._eta = torch.empty(2, batch, dtype=torch.float32, device=device)
        else:
            values = eta_bounds if adapt else (1.0, 1.0)
            self._eta = torch.tensor([[float(v)] * batch for v in values], dtype=torch.float32, device=device)
        costs = torch.zeros(batch, samples, dtype=torch.float32, device=device)
        controls = torch.zeros(batch, samples, self._width, dtype=torch.float32, device=device)
        out = torch.empty(batch, samples + self._width + 2, dtype=torch.float32, device=device)
        feasible = torch.empty(batch, dtype=torch.bool, device=device)
        bound = (fallback.view(batch, self._width), best.view(batch, self._width), log_beta, self._eta[0],
                 self._eta[1])  # fmt: skip
        wp.init()
        shifted = bound[0] if shift_into is None else shift_into.view(batch, self._width)
        inputs = [wp.from_torch(x) for x in (costs, controls, *bound)] + [*scalars, int(shift_into is not None)]
        outputs = [wp.from_torch(out), wp.from_torch(shifted), wp.from_torch(feasible)]
        self._launch = RecordedLaunch(weighting_kernel, batch, inputs, outputs, str(wp.device_from_torch(device)))
        self._keep = (*bound, shifted)  # the bound views stay alive with the launch
        self._scalars = (*scalars, int(shift_into is not None))
        self._out, self._feasible = out, feasible
        self._views = _split(out, feasible, samples, horizon, m)
        self._set = (None, None)  # (address, strides) of the costs and the controls the launch reads

    @classmethod
    def reuse(cls, bound: BoundFusedUpdate | None, samples: int, log_beta, best, fallback, eta_bounds,
              shift_into: torch.Tensor | None = None) -> BoundFusedUpdate:  # fmt: skip
        """``bound`` where it serves these tensors (:meth:`matches`), else a new launch bound to them."""
        if bound is not None and bound.matches(samples, log_beta, best, fallback, eta_bounds, shift_into):
            return bound
        return cls(samples, log_beta, best, fallback, eta_bounds, shift_into=shift_into)

    def matches(self, samples: int, log_beta, best, fallback, eta_bounds, shift_into=None) -> bool:
        """Whether this launch serves these tensors (the same objects, unmoved) and eta bounds."""
        bound_log_beta, bound_best, bound_fallback, bound_eta = self.bound
        return (
            self.shape[1] == samples
            and log_beta is bound_log_beta
            and fallback is bound_fallback
            and (best is None or best is bound_best)
            and eta_bounds is bound_eta
            and shift_into is self.shift_into
            and log_beta.data_ptr() == self._keep[2].data_ptr()
            and fallback.data_ptr() == self._keep[0].data_ptr()
            and bound_best.data_ptr() == self._keep[1].data_ptr()
            and (shift_into is None or shift_into.data_ptr() == self._keep[5].data_ptr())
        )

    def launch_into_capture(self, costs: torch.Tensor, controls: torch.Tensor) -> None:
        """Issue this launch with persistent contiguous float32 ``costs`` ``(B, K)`` and ``controls``
        ``(B, K, T, m)`` as a plain ``wp.launch`` (inside a CPU graph capture: recorded, replayed by the graph with
        the bound tensors, which the caller keeps alive). The outputs are this object's views (:meth:`outputs`)."""
        batch, samples, _, _ = self.shape
        if not (costs.is_contiguous() and controls.is_contiguous() and costs.shape == (batch, samples)
                and controls.shape == self.shape):  # fmt: skip
            raise ValueError(f"costs and controls: expected contiguous {(batch, samples)} and {self.shape}")
        fallback, best, log_beta, eta_min, eta_max, shifted = self._keep
        arrays = (costs, controls.view(batch, samples, self._width), fallback, best, log_beta, eta_min, eta_max)
        wp.launch(weighting_kernel, dim=batch, inputs=[wp.from_torch(x) for x in arrays] + list(self._scalars),
                  outputs=[wp.from_torch(self._out), wp.from_torch(shifted), wp.from_torch(self._feasible)],
                  device=str(wp.device_from_torch(self.device)))  # fmt: skip

    def copy_bounds(self) -> None:
        """Copy tensor eta bounds into the launch's bound rows (in-place edits of the caller's bounds count); a
        no-op for float bounds."""
        if self._tensor_bounds:
            batch = self.shape[0]
            for row, value in zip(self._eta, self.bound[3], strict=True):
                row.copy_(torch.as_tensor(value, dtype=torch.float32, device=self.device).expand(batch))

    def outputs(self):
        """The views of the last launch's output: ``(U* (B, T, m), weights (B, K), eta (B,), rho (B,), feasible (B,)
        bool)``, all overwritten by the next call."""
        return self._views

    def __call__(self, costs: torch.Tensor, controls: torch.Tensor):
        """:func:`fused_update` of float32 ``costs`` ``(B, K)`` and ``controls`` ``(B, K, T, m)`` (any strides)
        with the bound tensors: ``(U* (B, T, m), weights (B, K), eta (B,), rho (B,), feasible (B,) bool)``, views
        of the bound output (the next call overwrites them)."""
        batch, samples, horizon, m = self.shape
        if not (costs.shape == (batch, samples) and controls.shape == self.shape
                and costs.dtype == controls.dtype == torch.float32):  # fmt: skip
            raise ValueError(f"costs and controls: expected float32 {(batch, samples)} and {self.shape}, got "
                             f"{costs.dtype} {tuple(costs.shape)} and {controls.dtype} "
                             f"{tuple(controls.shape)}")  # fmt: skip
        self.copy_bounds()
        launch = self._launch
        rows = controls.reshape(batch, samples, self._width)  # a copy where the strides do not allow a view
        set_to = []
        for index, (value, shaped) in enumerate(((costs, costs), (controls, rows))):
            where = (value.data_ptr(), value.stride()) if shaped.data_ptr() == value.data_ptr() else None
            if where is None or where != self._set[index]:  # only an argument whose tensor moved
                launch.set_arrays(index, (array_descriptor(shaped),))
            set_to.append(where)
        self._set = tuple(set_to)
        launch.run(self.device)
        return self.outputs()
