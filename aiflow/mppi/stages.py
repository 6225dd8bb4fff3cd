"""The stages of one MPPI iteration as pure, batched functions; :class:`aiflow.mppi.MPPI` composes them, and so
do the gradient tuner (:mod:`aiflow.learn.autotune`) and the multi-modal controller (:class:`aiflow.mppi.M3P2I`).

For B independent problems (tuner candidates, M3P2I modes), K samples, horizon T and m inputs:

1. **sample** ``V_k = clip(U + s E_k, u_min, u_max)`` ``(B, K, T, m)`` with the special samples first
   (:func:`sample_controls`);
2. **evaluate** the rollout model: step costs ``c`` ``(B, K, T)`` and terminal costs, discounted to
   ``S_k = sum_t gamma^t c_t + gamma^T c_T`` ``(B, K)`` (:func:`discounted_costs`; optionally plus the
   control-cost term of the theory, :func:`control_cost`);
3. **temperature and weights**: adapt the temperature beta so that the effective sample size eta lies in
   ``[eta_min, eta_max]`` (:func:`adapt_temperature`), then ``w_k = exp(-(S_k - rho) / beta) / eta``
   (:func:`aiflow.mppi.temperature.importance_weights`);
4. **plan update** ``U* = sum_k w_k V_k`` where a feasible sample exists, else the previous plan
   (:func:`weighted_plan`); the best sample, shifted by one step, is kept as the next special sample
   (:func:`best_sample`); the applied plan is warm-started by :func:`shift_plan`.

beta is a *temperature* (pytorch_mppi's ``lambda``): the larger it is, the flatter the weights.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from aiflow.mppi.temperature import (
    adapt_temperature_bisection,
    adapt_temperature_multiplicative,
    all_finite,
)


def shift_plan(plan: torch.Tensor) -> torch.Tensor:
    """Warm start ``[U_1, ..., U_{T-1}, U_{T-1}]`` from ``plan`` ``(B, T, m)``."""
    return torch.cat([plan[:, 1:], plan[:, -1:]], dim=1)


def sample_controls(
    sampler: nn.Module,
    plan: torch.Tensor,
    num_samples: int,
    generator: torch.Generator | None = None,
    *,
    noise_scale: torch.Tensor | None = None,
    best: torch.Tensor | None = None,
    zero_noise_sample: bool = True,
    null_sample: bool = False,
    u_min: torch.Tensor | None = None,
    u_max: torch.Tensor | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``V = clip(U + s_b E, u_min, u_max)`` ``(B, K, T, m)`` around ``plan`` U ``(B, T, m)``.

    ``sampler(B, K, T, generator=...)`` draws the noise E ``(B, K, T, m)``; ``noise_scale`` s ``(B,)`` scales it
    per problem (None: 1). The special samples come first, in this order: the zero-noise sample ``V = U``
    (``zero_noise_sample``), the previous plan's best sample ``best`` ``(B, T, m)`` (if given), the null input
    ``V = 0`` (``null_sample``). ``u_min``, ``u_max``: bounds that broadcast against ``(B, K, T, m)``, e.g. ``(m,)``
    or per step ``(T, m)`` (:meth:`aiflow.mppi.MPPI.step_bounds`: the faster clip on this path). ``out``: a
    ``(B, K, T, m)`` tensor that receives ``V`` (a caller's persistent buffer; None, or noise of another shape:
    the noise tensor is reused).
    """
    batch, horizon, _ = plan.shape
    controls = sampler(batch, num_samples, horizon, generator=generator)
    if noise_scale is not None:
        controls.mul_(noise_scale[:, None, None, None])
    if out is None or out.shape != controls.shape:
        controls.add_(plan[:, None])
    else:
        controls = torch.add(controls, plan[:, None], out=out)
    index = 0
    if zero_noise_sample:
        controls[:, index] = plan
        index += 1
    if best is not None:
        controls[:, index] = best
        index += 1
    if null_sample:
        controls[:, index] = 0
    if u_min is not None or u_max is not None:
        m = controls.shape[-1]
        if controls.is_contiguous() and all(u is None or (isinstance(u, torch.Tensor) and u.shape == (horizon, m))
                                            for u in (u_min, u_max)):  # fmt: skip
            # per-step bounds (T, m) clip the (B K, T m) rows: the same values, ~4x faster than a broadcast over
            # the last axis of m = 2-3 inputs (4.5 against 17 us at K = 500, T = 8, m = 3)
            controls.view(-1, horizon * m).clamp_(*(None if u is None else u.reshape(-1) for u in (u_min, u_max)))
        else:
            controls.clamp_(u_min, u_max)
    return controls


def discounted_costs(step_costs: torch.Tensor, terminal: torch.Tensor | None, gamma: float) -> torch.Tensor:
    """``S = sum_t gamma^t c_t + gamma^T c_T`` ``(B, K)`` from ``step_costs`` ``(B, K, T)`` and ``terminal``
    ``(B, K)`` (None: no terminal cost)."""
    if gamma == 1.0:
        return step_costs.sum(-1) if terminal is None else step_costs.sum(-1) + terminal
    if terminal is None:
        terminal = torch.zeros((), dtype=step_costs.dtype, device=step_costs.device)
    horizon = step_costs.shape[-1]
    discount = gamma ** torch.arange(horizon + 1, dtype=step_costs.dtype, device=step_costs.device)
    return (step_costs * discount[:horizon]).sum(-1) + discount[horizon] * terminal


def control_cost(plan: torch.Tensor, noise: torch.Tensor, precision: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """The control-cost term of information-theoretic MPPI (Williams et al. 2017),
    ``beta/2 (U_t^T Sigma^-1 U_t + 2 eps_t^T Sigma^-1 U_t)`` ``(B, K, T)``.

    ``plan`` U ``(B, T, m)``, ``noise`` eps ``(B, K, T, m)``, ``precision`` Sigma^-1 ``(m, m)`` or
    ``(B, m, m)``, ``beta`` ``(B,)``.
    """
    projected = plan @ precision  # (B, T, m)
    quadratic = (projected * plan).sum(-1)[:, None, :]
    cross = 2 * (noise * projected[:, None]).sum(-1)
    return 0.5 * beta[:, None, None] * (quadratic + cross)


def adapt_temperature(
    costs: torch.Tensor,
    beta: torch.Tensor,
    eta_bounds: tuple[float | torch.Tensor, float | torch.Tensor] | None,
    method: str = "bisection",
    max_iterations: int = 20,
) -> torch.Tensor:
    """The temperature beta ``(B,)`` for which ``eta = sum_k exp(-(S_k - rho) / beta)`` lies in ``eta_bounds``
    (None: ``beta`` unchanged), by the bounded, tie-safe searches of :mod:`aiflow.mppi.temperature`:
    ``"bisection"`` (log-space search) or ``"multiplicative"`` (the thesis's 0.9 / 1.2 rule, at most
    ``max_iterations`` rounds). ``costs`` ``(B, K)`` (read without gradient)."""
    if eta_bounds is None:
        return beta
    eta_min, eta_max = eta_bounds
    costs, beta = costs.detach(), beta.detach()
    if method == "bisection":
        return adapt_temperature_bisection(costs, beta, eta_min, eta_max)
    if method == "multiplicative":
        return adapt_temperature_multiplicative(costs, beta, eta_min, eta_max, max_iterations)
    raise ValueError(f"method: expected 'multiplicative' or 'bisection', got {method!r}")


def weighted_plan(
    controls: torch.Tensor, weights: torch.Tensor, feasible: torch.Tensor, fallback: torch.Tensor
) -> torch.Tensor:
    """``U* = sum_k w_k V_k`` ``(B, T, m)`` from ``controls`` ``(B, K, T, m)`` and ``weights`` ``(B, K)``;
    problems that are not ``feasible`` ``(B,)`` (no finite cost) keep ``fallback`` ``(B, T, m)``."""
    batch, samples, horizon, m = controls.shape
    if weights.dtype != controls.dtype:  # e.g. float64 costs of a float32 controller
        weights = weights.to(controls.dtype)
    optimal = torch.bmm(weights[:, None, :], controls.reshape(batch, samples, horizon * m))
    optimal = optimal.view(batch, horizon, m)
    if not bool(feasible.all()):
        optimal = torch.where(feasible[:, None, None], optimal, fallback)
    return optimal


def finite_costs(costs: torch.Tensor) -> torch.Tensor:
    """``costs`` with every non-finite entry replaced by ``+inf`` (so NaN never wins a minimum)."""
    return costs if all_finite(costs) else costs.masked_fill(~torch.isfinite(costs), math.inf)


def best_sample(
    controls: torch.Tensor, costs: torch.Tensor, feasible: torch.Tensor, previous: torch.Tensor
) -> torch.Tensor:
    """The lowest-cost sample of each problem, shifted by one step (:func:`shift_plan`), ``(B, T, m)``;
    infeasible problems keep ``previous``. ``costs`` ``(B, K)`` finite or ``+inf`` (:func:`finite_costs`)."""
    batch = controls.shape[0]
    picked = shift_plan(controls[torch.arange(batch, device=controls.device), costs.argmin(dim=1)])
    if not bool(feasible.all()):
        picked = torch.where(feasible[:, None, None], picked, previous)
    return picked
