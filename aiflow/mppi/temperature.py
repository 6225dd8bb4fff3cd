"""Importance weights, effective sample size and temperature adaptation of MPPI.

beta is a temperature (pytorch_mppi's ``lambda``): ``w_k ~ exp(-(S_k - rho) / beta)``, flatter as beta grows.
All functions are batched over a leading problem dimension B (tuner candidates, M3P2I modes): costs ``(B, K)``,
beta ``(B,)``. Non-finite costs (inf, NaN: infeasible rollouts) get weight zero; a problem with no finite cost
is reported as infeasible and gets all-zero weights (the caller keeps its previous plan).
"""

from __future__ import annotations

import functools
import math

import torch


def all_finite(values: torch.Tensor) -> bool:
    """Whether every entry of ``values`` is finite: one sum (NaN and inf propagate into it) and, only where the
    sum is not finite (a non-finite entry, or finite entries whose float sum overflows), the exact elementwise
    test. On the control-rate path this is one cheap reduction instead of ``isfinite(x).all()``'s four ops."""
    return math.isfinite(float(values.detach().sum())) or bool(torch.isfinite(values).all())


def _finite_costs(costs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Shifted costs ``S - rho`` (inf where not finite), ``rho = min_k S_k`` over finite costs, feasibility (B,)."""
    if all_finite(costs):  # the common case: no masking needed
        rho = costs.amin(dim=-1)
        return costs - rho[..., None], rho, torch.ones_like(rho, dtype=torch.bool)
    finite = torch.isfinite(costs)
    masked = torch.where(finite, costs, torch.full_like(costs, math.inf))
    rho = masked.min(dim=-1).values
    feasible = finite.any(dim=-1)
    shifted = masked - torch.where(feasible, rho, torch.zeros_like(rho))[..., None]
    return shifted, rho, feasible


def log_normaliser(costs: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """``ln eta = ln sum_k exp(-(S_k - rho) / beta)`` ``(B,)``; ``-inf`` for a problem without finite costs.

    eta lies in ``[n_min, n_finite]``: the number of samples tied at the minimum cost (beta -> 0) up to the
    number of finite samples (beta -> inf), and is increasing in beta.
    """
    shifted, _, _ = _finite_costs(costs)
    return torch.logsumexp(-shifted / beta[..., None], dim=-1)


def effective_sample_size(costs: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """``eta = sum_k exp(-(S_k - rho) / beta)`` ``(B,)``, the effective number of samples (0 if infeasible)."""
    return torch.exp(log_normaliser(costs, beta))


def importance_weights(costs: torch.Tensor, beta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """MPPI weights ``w_k = exp(-(S_k - rho) / beta) / eta``.

    Parameters
    ----------
    costs : Tensor ``(B, K)``
        trajectory costs S (may contain inf / NaN).
    beta : Tensor ``(B,)``
        temperature (> 0).

    Returns
    -------
    weights ``(B, K)`` (rows sum to 1 for feasible problems, all zeros otherwise), eta ``(B,)``, feasible ``(B,)`` bool.
    """
    if all_finite(costs):  # fast path; the minimum-cost sample has weight 1 / eta
        shifted = costs - costs.amin(dim=-1, keepdim=True)  # before dividing: keeps float32 precision
        weights = torch.softmax(shifted / -beta[..., None], dim=-1)
        return weights, weights.amax(dim=-1).reciprocal(), torch.ones_like(beta, dtype=torch.bool)
    finite = torch.isfinite(costs)
    masked = costs.masked_fill(~finite, math.inf)
    rho = masked.amin(dim=-1, keepdim=True)
    feasible = torch.isfinite(rho)
    logits = ((rho - masked) / beta[..., None]).masked_fill(~feasible, 0.0)  # -inf where not finite
    weights = torch.softmax(logits, dim=-1) * feasible
    eta = torch.logsumexp(logits, dim=-1).exp() * feasible[..., 0]
    feasible = feasible[..., 0]
    return weights, eta, feasible


def adapt_temperature_multiplicative(
    costs: torch.Tensor,
    beta: torch.Tensor,
    eta_min: float | torch.Tensor,
    eta_max: float | torch.Tensor,
    max_iterations: int = 20,
    decrease: float = 0.9,
    increase: float = 1.2,
    beta_min: float = 1e-8,
    beta_max: float = 1e8,
) -> torch.Tensor:
    """Thesis rule, repeated until eta is in bounds: ``beta <- 0.9 beta`` if ``eta > eta_max``, ``1.2 beta`` if
    ``eta < eta_min``.

    Terminates after at most ``max_iterations`` rounds whatever the costs (ties at the minimum, where eta cannot
    drop below the tie count; inf / NaN costs; a single finite sample, where eta is 1 for every beta), and keeps
    ``beta`` in ``[beta_min, beta_max]``; infeasible problems keep their beta. Returns the new beta ``(B,)``.
    """
    shifted, _, feasible = _finite_costs(costs)
    negative = -shifted
    beta = beta.clone()
    for _ in range(max_iterations):
        eta = torch.logsumexp(negative / beta[..., None], dim=-1).exp()
        too_wide, too_narrow = (eta > eta_max) & feasible, (eta < eta_min) & feasible
        if not bool((too_wide | too_narrow).any()):
            break
        factor = torch.where(too_wide, decrease, torch.where(too_narrow, increase, 1.0))
        beta = (beta * factor).clamp(beta_min, beta_max)
    return beta


def adapt_temperature_bisection(
    costs: torch.Tensor,
    beta: torch.Tensor,
    eta_min: float | torch.Tensor,
    eta_max: float | torch.Tensor,
    iterations: int = 3,
    bracket: float = 8.0,
    beta_min: float = 1e-8,
    beta_max: float = 1e8,
    points: int = 16,
) -> torch.Tensor:
    """Solve ``eta(beta) = sqrt(eta_min eta_max)`` for ln beta on ``[ln beta - bracket, ln beta + bracket]``
    (clipped to ``[ln beta_min, ln beta_max]``) by a ``points``-ary search, bisection generalised: every round
    evaluates eta at the ``points - 1`` interior points of the bracket at once (one batched exp-sum over
    ``(B, points - 1, K)``) and keeps the cell in which eta crosses the target. ``points = 2`` is plain
    bisection; the default (16 points, 3 rounds) narrows the bracket by 16^3 = 2^12 in three batched calls
    instead of twelve sequential ones.

    eta is increasing in beta, so a fixed number of rounds (no data-dependent loop) always terminates.
    Where the target lies outside the bracket, or is unreachable (ties above eta_max, fewer finite samples
    than eta_min), the result is the nearest end of the bracket; beta is stored between MPPI calls, so the next
    call continues from there (a factor e^8 per call). Problems whose eta is already in bounds, and infeasible
    ones, keep their beta. ``costs`` ``(B, K)``, ``beta`` ``(B,)``; returns the new beta ``(B,)``.
    """
    if points < 2 or iterations < 1:
        raise ValueError(f"points and iterations: expected >= 2 and >= 1, got {points} and {iterations}")
    shifted, _, feasible = _finite_costs(costs)
    # S - rho >= 0 with one zero per feasible row: eta = sum_k exp(-(S_k - rho) / beta) lies in [1, K] and
    # needs no log-sum-exp guard (non-finite costs are inf here and contribute exp(-inf) = 0).
    negative = -shifted
    eta_now = _exp_sum(negative / beta[..., None])
    if not (isinstance(eta_min, float | int) and isinstance(eta_max, float | int)):  # per-problem bounds (B,)
        eta_min = torch.as_tensor(eta_min, dtype=beta.dtype, device=beta.device)
        eta_max = torch.as_tensor(eta_max, dtype=beta.dtype, device=beta.device)
    in_bounds = (eta_now >= eta_min * (1 - 1e-6)) & (eta_now <= eta_max * (1 + 1e-6))
    if bool((in_bounds | ~feasible).all()):
        return beta
    if isinstance(eta_min, torch.Tensor):
        target = torch.sqrt(eta_min * eta_max).expand_as(beta)[..., None]
    else:
        target = math.sqrt(eta_min * eta_max)
    log_beta = beta.log()
    low = (log_beta - bracket).clamp(math.log(beta_min), math.log(beta_max))
    width = (log_beta + bracket).clamp(math.log(beta_min), math.log(beta_max)) - low
    fractions = _fractions(points, beta.dtype, beta.device)  # j / points, j = 1 .. points - 1
    negative = negative[..., None, :]
    for _ in range(iterations):
        # ln beta at the interior points low + width j / points, j = 1 .. points - 1: (B, points - 1)
        inverse_beta = torch.addcmul(low[..., None], width[..., None], fractions).neg_().exp_()
        eta = _exp_sum(negative * inverse_beta[..., None])
        below = (eta <= target).sum(-1, dtype=beta.dtype)  # eta increases with beta: a prefix is below
        width = width / points
        low = torch.addcmul(low, width, below)  # the cell [low + width below, low + width (below + 1)]
    solved = torch.exp(low + 0.5 * width)
    return torch.where(feasible & ~in_bounds, solved, beta)


# exp(-87) = 1.6e-38 is still a normal float32. Exponents below it are floored there before exp: CPU exp is
# tens of times slower on inputs whose result underflows, and every floored term adds at most 1.6e-38 to an
# eta >= 1, below float32 (and far below float64) resolution, so eta and the chosen cell do not change.
_EXP_FLOOR = -87.0


@functools.lru_cache(maxsize=8)
def _fractions(points: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``j / points`` for ``j = 1 .. points - 1`` ``(points - 1,)`` (read only, cached)."""
    return torch.arange(1, points, dtype=dtype, device=device) / points


def _exp_sum(exponents: torch.Tensor) -> torch.Tensor:
    """``sum_k exp(x_k)`` over the last dimension with ``x`` floored at ``_EXP_FLOOR`` (consumes ``x``)."""
    return exponents.clamp_(min=_EXP_FLOOR).exp_().sum(-1)
