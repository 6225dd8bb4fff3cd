"""Information-theoretic MPPI (Williams et al. 2017; thesis ch. 2.2 and 6) as an ``nn.Module``.

One iteration for each of B independent problems (B = 1 for plain use):

1. sample ``V_k = clip(U + E_k, u_min, u_max)``, k = 1..K (``E`` Gaussian or Halton-spline noise), with the
   zero-noise sample ``V = U``, the previous plan's best sample shifted by one step, and optionally the null
   (braking) input ``V = 0`` kept in the batch;
2. roll out all ``B * K`` sequences in one batched call and score ``S_k = sum_t gamma^t c_t + gamma^T c_T``
   (+ the control-cost term ``beta/2 sum_t gamma^t (U_t^T Sigma^-1 U_t + 2 eps_t^T Sigma^-1 U_t)`` if asked);
3. adapt beta so that ``eta_min <= eta <= eta_max``, weights ``w_k = exp(-(S_k - rho) / beta) / eta``;
4. ``U* = sum_k w_k V_k``; apply ``U*_0``; warm start ``U <- shift(U*)`` (last input repeated).

If no sample has a finite cost, ``U*`` is the previous (shifted) plan instead of NaN.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torch import nn

from aiflow.mppi.models import CallableModel, SimulatorModel
from aiflow.mppi.samplers import GaussianSampler, HaltonSplineSampler
from aiflow.mppi.temperature import (
    adapt_temperature_bisection,
    adapt_temperature_multiplicative,
    all_finite,
    importance_weights,
)
from physics.protocol import BatchedSimulator


def shift_plan(plan: torch.Tensor) -> torch.Tensor:
    """Warm start ``[U_1, ..., U_{T-1}, U_{T-1}]`` from ``plan`` ``(B, T, m)``."""
    return torch.cat([plan[:, 1:], plan[:, -1:]], dim=1)


def discounted_costs(step_costs: torch.Tensor, terminal: torch.Tensor | None, gamma: float) -> torch.Tensor:
    """``S = sum_t gamma^t c_t + gamma^T c_T`` from ``step_costs`` ``(B, K, T)`` and ``terminal`` ``(B,
    K)``."""
    if terminal is None:
        terminal = torch.zeros((), dtype=step_costs.dtype, device=step_costs.device)
    if gamma == 1.0:
        return step_costs.sum(-1) + terminal
    horizon = step_costs.shape[-1]
    discount = gamma ** torch.arange(horizon + 1, dtype=step_costs.dtype, device=step_costs.device)
    return (step_costs * discount[:horizon]).sum(-1) + discount[horizon] * terminal


def control_cost(
    plan: torch.Tensor, noise: torch.Tensor, precision: torch.Tensor, beta: torch.Tensor
) -> torch.Tensor:
    """``beta/2 (U_t^T Sigma^-1 U_t + 2 eps_t^T Sigma^-1 U_t)`` ``(B, K, T)``.

    ``plan`` ``(B, T, m)``, ``noise`` eps ``(B, K, T, m)``, ``precision`` Sigma^-1 ``(m, m)``, ``beta``
    ``(B,)``.
    """
    projected = plan @ precision  # (B, T, m)
    quadratic = (projected * plan).sum(-1)[:, None, :]
    cross = 2 * (noise * projected[:, None]).sum(-1)
    return 0.5 * beta[:, None, None] * (quadratic + cross)


class MPPI(nn.Module):
    """MPPI controller over a torch-callable model or a batched physics simulator.

    Three lines, as with pytorch_mppi::

        ctrl = MPPI(dynamics, running_cost, control_dim=2, noise_sigma=0.5, num_samples=500, horizon=20)
        u = ctrl.command(x)          # x (n,) -> u (m,)

    Parameters
    ----------
    dynamics : callable ``(x (N, n), u (N, m)) -> (N, n)`` or a ``physics.protocol.BatchedSimulator`` with
        ``num_worlds == batch * num_samples``.
    cost : with callables ``(x (N, n), u (N, m)) -> (N,)``, evaluated on the state after the step;
        with a simulator an ``nn.Module`` ``(Rollout (B, K, T), controls (B, K, T, m)) -> (B, K, T)``.
    control_dim : m.
    num_samples, horizon : K, T.
    noise_sigma : scalar std, ``(m,)`` stds or ``(m, m)`` covariance Sigma.
    sampler : ``"gaussian"``, ``"halton"`` (Halton splines with ``num_knots`` knots) or a sampler module.
    gamma : discount.
    beta : initial inverse temperature (> 0; pytorch_mppi's ``lambda_``), stored as ``log_beta`` between
    calls.
    eta_bounds : ``(eta_min, eta_max)`` to adapt beta every call, or None to keep it fixed.
    adaptation : ``"multiplicative"`` (0.9 / 1.2 rule until in bounds, capped) or ``"bisection"`` (log space).
    use_control_cost : add the control-cost term of the theory.
    u_min, u_max : input bounds ``(m,)`` or scalars.
    zero_noise_sample, previous_plan_sample, null_sample : special samples kept in the batch.
    batch : B independent problems (their states are given as ``(B, n)`` or a TensorDict of batch_size
    ``(B,)``).
    terminal_cost : with callables, ``(x (N, n)) -> (N,)``.
    seed : seeds the noise generator.
    """

    def __init__(
        self,
        dynamics: Callable | BatchedSimulator,
        cost: Callable | nn.Module,
        control_dim: int,
        num_samples: int = 500,
        horizon: int = 8,
        noise_sigma: torch.Tensor | float = 1.0,
        *,
        sampler: str | nn.Module = "gaussian",
        num_knots: int = 4,
        gamma: float = 1.0,
        beta: float = 1.0,
        eta_bounds: tuple[float, float] | None = None,
        adaptation: str = "multiplicative",
        use_control_cost: bool = False,
        u_min: torch.Tensor | float | None = None,
        u_max: torch.Tensor | float | None = None,
        u_init: torch.Tensor | None = None,
        zero_noise_sample: bool = True,
        previous_plan_sample: bool = True,
        null_sample: bool = False,
        batch: int = 1,
        terminal_cost: Callable | None = None,
        max_adaptation_iterations: int = 20,
        record: bool = True,
        device: str = "cpu",
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ):
        super().__init__()
        special = int(zero_noise_sample) + int(previous_plan_sample) + int(null_sample)
        if num_samples <= special:
            raise ValueError(
                f"num_samples: expected more than the {special} special samples, got {num_samples}"
            )
        if horizon < 1 or control_dim < 1 or batch < 1:
            raise ValueError("horizon, control_dim and batch must be >= 1")
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma: expected 0 < gamma <= 1, got {gamma}")
        if not (beta > 0 and math.isfinite(beta)):
            raise ValueError(f"beta: expected a finite inverse temperature > 0, got {beta}")
        if eta_bounds is not None:
            eta_min, eta_max = (torch.as_tensor(v, dtype=torch.float64) for v in eta_bounds)
            if not bool(torch.all((1 <= eta_min) & (eta_min <= eta_max))):
                raise ValueError(f"eta_bounds: expected 1 <= eta_min <= eta_max, got {eta_bounds}")
        if adaptation not in ("multiplicative", "bisection"):
            raise ValueError(f"adaptation: expected 'multiplicative' or 'bisection', got {adaptation!r}")
        self.control_dim, self.num_samples, self.horizon, self.batch = (
            control_dim,
            num_samples,
            horizon,
            batch,
        )
        self.gamma, self.eta_bounds, self.adaptation = gamma, eta_bounds, adaptation
        self.use_control_cost, self.max_adaptation_iterations, self.record = (
            use_control_cost,
            max_adaptation_iterations,
            record,
        )
        self.zero_noise_sample, self.previous_plan_sample, self.null_sample = (
            zero_noise_sample,
            previous_plan_sample,
            null_sample,
        )
        self.device, self.dtype = device, dtype

        if isinstance(dynamics, BatchedSimulator):
            if dynamics.control_dim != control_dim:
                raise ValueError(
                    f"control_dim={control_dim} differs from the simulator's {dynamics.control_dim}"
                )
            self.model: nn.Module = SimulatorModel(dynamics, cost)
        else:
            self.model = CallableModel(dynamics, cost, terminal_cost)

        if isinstance(sampler, nn.Module):
            self.sampler = sampler
        elif sampler == "gaussian":
            self.sampler = GaussianSampler(control_dim, noise_sigma, dtype=dtype, device=device)
        elif sampler == "halton":
            self.sampler = HaltonSplineSampler(
                control_dim, noise_sigma, horizon, num_knots, dtype=dtype, device=device, seed=seed or 0
            )
        else:
            raise ValueError(f"sampler: expected 'gaussian', 'halton' or an nn.Module, got {sampler!r}")

        def bound(value, name):
            if value is None:
                return None
            tensor = torch.as_tensor(value, dtype=dtype, device=device).expand(control_dim).clone()
            if not torch.all(torch.isfinite(tensor)):
                raise ValueError(f"{name}: expected finite bounds")
            return tensor

        self.u_min, self.u_max = bound(u_min, "u_min"), bound(u_max, "u_max")
        if self.u_min is not None and self.u_max is not None and torch.any(self.u_min > self.u_max):
            raise ValueError("u_min must be <= u_max")
        if u_init is None:
            u_init = torch.zeros(control_dim)
        self.register_buffer(
            "u_init", torch.as_tensor(u_init, dtype=dtype, device=device).expand(control_dim).clone()
        )
        self.register_buffer("plan", self.u_init.expand(batch, horizon, control_dim).clone())
        self.register_buffer("best_sample", self.plan.clone())
        self.register_buffer("noise_scale", torch.ones(batch, dtype=dtype, device=device))
        self._scaled_noise = False
        self.register_buffer("log_beta", torch.full((batch,), math.log(beta), dtype=dtype, device=device))
        self.generator = torch.Generator(device=device)
        if seed is not None:
            self.generator.manual_seed(seed)
        self.info: dict[str, torch.Tensor] = {}
        self.history: list[dict[str, torch.Tensor]] = []

    def set_exploration(
        self,
        noise_scale: torch.Tensor | float | None = None,
        eta_bounds: tuple[torch.Tensor | float, torch.Tensor | float] | None = None,
    ) -> None:
        """Per-problem exploration: noise ``E_b <- s_b E_b`` (``noise_scale`` ``(B,)`` or scalar, > 0) and eta
        bounds (floats or ``(B,)`` tensors), e.g. one setting per candidate of a tuner."""
        if noise_scale is not None:
            scale = torch.as_tensor(noise_scale, dtype=self.dtype, device=self.device).expand(self.batch)
            if not bool(torch.all(torch.isfinite(scale) & (scale > 0))):
                raise ValueError("noise_scale: expected finite values > 0")
            self.noise_scale.copy_(scale)
            self._scaled_noise = not bool(torch.all(scale == 1))
        if eta_bounds is not None:
            eta_min, eta_max = (torch.as_tensor(v, dtype=self.dtype, device=self.device) for v in eta_bounds)
            if not bool(torch.all((1 <= eta_min) & (eta_min <= eta_max))):
                raise ValueError(f"eta_bounds: expected 1 <= eta_min <= eta_max, got {eta_bounds}")
            self.eta_bounds = (eta_min, eta_max)

    @property
    def beta(self) -> torch.Tensor:
        """Inverse temperature ``(B,)``."""
        return self.log_beta.exp()

    def reset(self) -> None:
        """Forget the plan (back to ``u_init``) and the history; keep beta."""
        self.plan.copy_(self.u_init.expand_as(self.plan))
        self.best_sample.copy_(self.plan)
        self.history.clear()

    def _clip(self, controls: torch.Tensor) -> torch.Tensor:
        if self.u_min is not None or self.u_max is not None:
            controls = controls.clamp(self.u_min, self.u_max)
        return controls

    def sample_controls(self) -> torch.Tensor:
        """Draw ``V`` ``(B, K, T, m)``: special samples first, then ``clip(U + s_b E)``."""
        controls = self.sampler(self.batch, self.num_samples, self.horizon, generator=self.generator)
        if self._scaled_noise:
            controls.mul_(self.noise_scale[:, None, None, None])
        controls.add_(self.plan[:, None])
        index = 0
        if self.zero_noise_sample:
            controls[:, index] = self.plan
            index += 1
        if self.previous_plan_sample:
            controls[:, index] = self.best_sample
            index += 1
        if self.null_sample:
            controls[:, index] = 0
        if self.u_min is not None or self.u_max is not None:
            controls.clamp_(self.u_min, self.u_max)
        return controls

    def _adapt(self, costs: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
        if self.eta_bounds is None:
            return beta
        eta_min, eta_max = self.eta_bounds
        if self.adaptation == "bisection":
            return adapt_temperature_bisection(costs, beta, eta_min, eta_max)
        return adapt_temperature_multiplicative(costs, beta, eta_min, eta_max, self.max_adaptation_iterations)

    def optimise(self, state: torch.Tensor | TensorDict) -> torch.Tensor:
        """One MPPI iteration from ``state``; returns ``U*`` ``(B, T, m)`` (does not shift the plan)."""
        controls = self.sample_controls()
        step_costs, terminal = self.model(state, controls)
        beta = self.beta
        if self.use_control_cost:
            precision = torch.cholesky_inverse(self.sampler.scale_tril) / self.noise_scale[:, None, None] ** 2
            step_costs = step_costs + control_cost(self.plan, controls - self.plan[:, None], precision, beta)
        costs = discounted_costs(step_costs, terminal, self.gamma)
        all_finite_costs = all_finite(costs)
        beta = self._adapt(costs.detach(), beta.detach())
        weights, eta, feasible = importance_weights(costs, beta)
        batch, samples, horizon, m = controls.shape
        optimal = torch.bmm(weights[:, None, :], controls.reshape(batch, samples, horizon * m))
        optimal = optimal.view(batch, horizon, m)
        all_feasible = bool(feasible.all())
        if not all_feasible:
            optimal = torch.where(feasible[:, None, None], optimal, self.plan)
        with torch.no_grad():
            self.log_beta.copy_(beta.log())
            finite = costs if all_finite_costs else costs.masked_fill(~torch.isfinite(costs), math.inf)
            best = finite.argmin(dim=1)
            picked = shift_plan(controls[torch.arange(batch, device=controls.device), best])
            if not all_feasible:
                picked = torch.where(feasible[:, None, None], picked, self.best_sample)
            self.best_sample.copy_(picked)
        self.info = {
            "eta": eta.detach(),
            "beta": beta.detach(),
            "feasible": feasible,
            "min_cost": finite.amin(dim=1),
            "costs": costs.detach(),
            "weights": weights.detach(),
        }
        if self.record:
            self.history.append({key: self.info[key] for key in ("eta", "beta", "min_cost", "feasible")})
        return optimal

    def _check_state(self, state):
        if isinstance(state, TensorDict):
            leaves = [
                (key, value)
                for key, value in state.items(include_nested=True, leaves_only=True)
                if torch.is_floating_point(value)
            ]
            # one reduction over all leaves on the hot path; name the offending key only when it fails
            if leaves and not all_finite(torch.cat([value.reshape(-1) for _, value in leaves])):
                key = next(key for key, value in leaves if not bool(torch.isfinite(value).all()))
                raise ValueError(f"state[{key!r}]: contains NaN or inf")
            return state
        state = torch.as_tensor(state, dtype=self.dtype, device=self.device)
        if state.ndim == 1:
            state = state[None]
        if state.ndim != 2 or state.shape[0] != self.batch:
            raise ValueError(f"state: expected (n,) or ({self.batch}, n), got {tuple(state.shape)}")
        if not torch.all(torch.isfinite(state)):
            raise ValueError("state: contains NaN or inf")
        return state

    def command(self, state: torch.Tensor | TensorDict) -> torch.Tensor:
        """Optimise from the observed ``state`` and return the first input ``u*_0``: ``(m,)`` if B = 1 else
        ``(B, m)``; the plan is warm-started by shifting."""
        state = self._check_state(state)
        with torch.no_grad():
            optimal = self.optimise(state)
            self.plan.copy_(shift_plan(optimal))
        action = optimal[:, 0]
        return action[0] if self.batch == 1 else action
