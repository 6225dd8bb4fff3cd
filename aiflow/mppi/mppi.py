"""Information-theoretic MPPI (Williams et al. 2017; Pezzato's thesis, ch. 2.2 and 6) as an ``nn.Module``.

One iteration for each of B independent problems (B = 1 for plain use), each stage a pure function of
:mod:`aiflow.mppi.stages` and a method here (:meth:`MPPI.sample_controls`, :meth:`MPPI.evaluate`,
:meth:`MPPI.weigh`, :meth:`MPPI.update`, composed by :meth:`MPPI.optimise`):

1. sample ``V_k = clip(U + E_k, u_min, u_max)``, k = 1..K (``E`` Gaussian or Halton-spline noise), with the
   zero-noise sample ``V = U``, the previous plan's best sample shifted by one step, and optionally the null
   (braking) input ``V = 0`` kept in the batch;
2. roll out all ``B * K`` sequences in one batched call and score ``S_k = sum_t gamma^t c_t + gamma^T c_T``
   (+ the control-cost term ``beta/2 sum_t gamma^t (U_t^T Sigma^-1 U_t + 2 eps_t^T Sigma^-1 U_t)`` if asked);
3. adapt the temperature beta so that ``eta_min <= eta <= eta_max``, weights
   ``w_k = exp(-(S_k - rho) / beta) / eta``;
4. ``U* = sum_k w_k V_k``; apply ``U*_0``; warm start ``U <- shift(U*)`` (last input repeated).

If no sample has a finite cost, ``U*`` is the previous (shifted) plan instead of NaN.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from tensordict import TensorDict
from torch import nn

from aiflow._validation import floating_dtype
from aiflow.mppi import stages
from aiflow.mppi.captured_iteration import CapturedIteration
from aiflow.mppi.models import CallableModel, SimulatorModel
from aiflow.mppi.recorded_evaluation import RecordedEvaluation
from aiflow.mppi.samplers import GaussianSampler, HaltonSplineSampler
from aiflow.mppi.stages import control_cost, discounted_costs, shift_plan
from aiflow.mppi.temperature import all_finite, importance_weights
from aiflow.mppi.validation import (
    eta_bounds_pair,
    real_tensor,
    representable_positive,
    roll_out,
    seed_value,
    torch_device,
)
from aiflow.mppi.weighting import BoundFusedUpdate
from physics.protocol import Simulator

__all__ = ["MPPI", "control_cost", "discounted_costs", "shift_plan"]


def _detached(value: torch.Tensor) -> torch.Tensor:
    """``value`` outside the autograd graph: itself where it needs no gradient (the no-gradient path's buffers;
    ``detach`` would make a new view of it every call), else ``value.detach()``."""
    return value.detach() if value.requires_grad else value


class _Trust(NamedTuple):
    """What the last full call of :meth:`MPPI.command` that ran the captured graphs checked (``MPPI._trust``):
    the controller's revision, the objects it held, its bound buffers ``(name, tensor, address)``, the state's
    entry count, and the recorded evaluation and graphs that serve the control-rate path."""

    revision: int | None
    model: nn.Module
    cost: nn.Module | None
    simulator: object
    sampler: nn.Module
    scale_tril: torch.Tensor
    buffers: tuple
    entries: int
    recorded: RecordedEvaluation
    captured: CapturedIteration


class MPPI(nn.Module):
    """MPPI controller over a torch-callable model or a batched physics simulator.

    Three lines, as with pytorch_mppi::

        ctrl = MPPI(dynamics, running_cost, control_dim=2, noise_sigma=0.5, num_samples=500, horizon=20)
        u = ctrl.command(x)          # x (n,) -> u (m,)

    Parameters
    ----------
    dynamics : callable ``(x (N, n), u (N, m)) -> (N, n)`` or a ``physics.protocol.Simulator`` with
        ``num_worlds == batch * num_samples``.
    cost : with callables ``(x (N, n), u (N, m)) -> (N,)``, evaluated on the state after the step;
        with a simulator an ``nn.Module`` ``(Rollout (B, K, T), controls (B, K, T, m)) -> (B, K, T)``.
    control_dim : m.
    num_samples, horizon : K, T.
    noise_sigma : scalar std, ``(m,)`` stds or ``(m, m)`` covariance Sigma.
    sampler : ``"gaussian"``, ``"halton"`` (Halton splines with ``num_knots`` knots) or a sampler module.
    gamma : discount.
    beta : initial temperature (> 0; pytorch_mppi's ``lambda_``: ``w ~ exp(-S / beta)``), stored as
        ``log_beta`` between calls.
    eta_bounds : ``(eta_min, eta_max)`` to adapt beta every call, or None to keep it fixed.
    adaptation : ``"multiplicative"`` (0.9 / 1.2 rule until in bounds, capped) or ``"bisection"`` (log space).
    fused : run stages 3 and 4 (temperature search, weights, weighted plan, best sample) in one Warp launch
        (:func:`aiflow.mppi.weighting.fused_update`: the same bisection search and formulas, equal to float32
        rounding) whenever no gradient flows into the costs and they are float32; needs ``adaptation="bisection"``
        (or no ``eta_bounds``). Over a Warp simulator and a TensorDict state, :meth:`command` then also runs stages
        1 and 2 on persistent buffers (:meth:`recorded_evaluation`: the same results without per-call TensorDicts;
        ``model.last_rollout`` is then a view of buffers that the next call overwrites). ``info``'s weights, eta
        and min_cost are views of the launch's output, overwritten by the next call (``history`` keeps copies).
        False: the torch stages, the reference.
    capture : with ``fused`` and the recorded evaluation, run :meth:`command`'s whole iteration as captured Warp
        CPU graphs where they apply (:mod:`aiflow.mppi.captured_iteration`: the weighted push cost or the push-pull
        costs over a CPU Warp simulator on any number of rollout threads, Halton or Gaussian noise; M3P2I's per-mode
        updates and blend too; the same commands to the bit); ``info``'s costs are then a view that the next call
        overwrites as well. False: the recorded launches one by one.
    use_control_cost : add the control-cost term of the theory.
    u_min, u_max : input bounds ``(m,)`` or scalars. Either may be given alone: a one-sided bound (``u_min=0``
        alone keeps the inputs non-negative and leaves them unbounded above). pytorch_mppi mirrors a lone bound
        (``u_max`` alone also sets ``u_min = -u_max``); :mod:`aiflow.compat.pytorch_mppi` keeps that convention.
    zero_noise_sample, previous_plan_sample, null_sample : special samples kept in the batch.
    batch : B independent problems (their states are given as ``(B, n)`` or a TensorDict of batch_size ``(B,)``).
    terminal_cost : with callables, ``(x (N, n)) -> (N,)``.
    seed : seeds the noise generator.
    device, dtype : where and in which precision the controller computes; states are converted to ``dtype``.
        Dynamics that compute in another precision (e.g. float64 constants in a float32 controller) fail with a
        ``TypeError`` naming both: pass ``dtype=torch.float64`` for float64 dynamics (the command is then float64).
    """

    def __init__(
        self,
        dynamics: Callable | Simulator,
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
        fused: bool = False,
        capture: bool = True,
        record: bool = True,
        device: str = "cpu",
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ):
        super().__init__()
        for name, value in (("num_samples", num_samples), ("horizon", horizon), ("control_dim", control_dim),
                            ("batch", batch), ("max_adaptation_iterations", max_adaptation_iterations)):  # fmt: skip
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        special = int(zero_noise_sample) + int(previous_plan_sample) + int(null_sample)
        if num_samples <= special:
            raise ValueError(f"num_samples: expected more than the {special} special samples, got {num_samples}")
        dtype = floating_dtype(dtype)
        torch_device(device)  # checked, kept as given
        seed = seed_value(seed)
        if not (isinstance(gamma, int | float) and 0 < gamma <= 1):
            raise ValueError(f"gamma: expected 0 < gamma <= 1, got {gamma}")
        if not isinstance(beta, int | float):
            raise ValueError(f"beta: expected a finite temperature > 0, got {beta}")
        beta = representable_positive(beta, "beta", dtype)  # stored as log beta, used as exp(log beta) in dtype
        if eta_bounds is not None:
            eta_min, eta_max = eta_bounds_pair(eta_bounds)
        if adaptation not in ("multiplicative", "bisection"):
            raise ValueError(f"adaptation: expected 'multiplicative' or 'bisection', got {adaptation!r}")
        if not isinstance(fused, bool):
            raise ValueError(f"fused: expected a bool, got {fused!r}")
        if not isinstance(capture, bool):
            raise ValueError(f"capture: expected a bool, got {capture!r}")
        if fused and eta_bounds is not None and adaptation != "bisection":
            raise ValueError("fused: the fused update searches the temperature by bisection; "
                             f"expected adaptation='bisection' (or eta_bounds=None), got {adaptation!r}")  # fmt: skip
        self.fused = fused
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

        if isinstance(dynamics, Simulator):
            if dynamics.control_dim != control_dim:
                raise ValueError(f"control_dim={control_dim} differs from the simulator's {dynamics.control_dim}")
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
            tensor = real_tensor(value, name, dtype, device)
            if tensor.numel() not in (1, control_dim) or tensor.ndim > 1:
                got = tuple(tensor.shape)
                raise ValueError(f"{name}: expected a scalar or ({control_dim},) bounds, got shape {got}")
            tensor = tensor.reshape(-1).expand(control_dim).clone()
            if not torch.all(torch.isfinite(tensor)):
                raise ValueError(f"{name}: expected finite bounds")
            return tensor

        self.u_min, self.u_max = bound(u_min, "u_min"), bound(u_max, "u_max")
        if self.u_min is not None and self.u_max is not None and torch.any(self.u_min > self.u_max):
            raise ValueError("u_min must be <= u_max")
        if u_init is None:
            u_init = torch.zeros(control_dim)
        u_init = real_tensor(u_init, "u_init", dtype, device)
        if u_init.shape not in ((), (control_dim,)) or not bool(torch.isfinite(u_init).all()):
            raise ValueError(f"u_init: expected finite values of shape ({control_dim},), got {tuple(u_init.shape)}")
        # the first plan and every fallback start from u_init, so it lies inside the bounds
        self.register_buffer("u_init", self._clip(u_init.expand(control_dim)).clone())
        self.register_buffer("plan", self.u_init.expand(batch, horizon, control_dim).clone())
        self.register_buffer("best_sample", self.plan.clone())
        self.register_buffer("noise_scale", torch.ones(batch, dtype=dtype, device=device))
        self._scaled_noise = False
        self.register_buffer("log_beta", torch.full((batch,), math.log(beta), dtype=dtype, device=device))
        self.generator = torch.Generator(device=device)
        if seed is not None:
            self.generator.manual_seed(seed)
        self.info: dict[str, torch.Tensor] = {}
        self._step_bounds = None  # ((u_min, u_max), their versions, both tiled over the horizon): step_bounds()
        self._bound_update: BoundFusedUpdate | None = None  # fused_step's launch, bound to plan, beta, best
        self._recorded: dict[int, RecordedEvaluation] = {}  # by simulator (M3P2I keeps one per mode count)
        self.capture = capture
        self._captured: CapturedIteration | None = None  # command's captured graphs (recorded path, no gradient)
        self.history: list[dict[str, torch.Tensor]] = []

    #: attributes holding recorded Warp launches (ctypes pointers): dropped from copies, rebuilt on their next call
    _launch_caches: tuple[str, ...] = ("_bound_update", "_captured", "_trusted")
    #: the buffers that the captured graphs bind, whose objects and addresses the control-rate path compares
    _bound_buffers: tuple[str, ...] = ("plan", "best_sample", "noise_scale", "log_beta")
    #: :meth:`command` replays the captured graphs without the full checks while nothing changed (the control-rate
    #: path, ``_trusted_iteration``); False: every call checks everything (the same commands; for timing and tests)
    control_rate_path: bool = True

    # ------------------------------------------------------------ the count of what was set (control-rate path)
    def _revise(self) -> None:
        self.__dict__["_revision"] = self.__dict__.get("_revision", 0) + 1

    def __setattr__(self, name: str, value) -> None:
        """nn.Module's attribute set, counted: :meth:`command`'s control-rate path trusts what its last full call
        checked only while nothing was set, deleted, registered or converted (``.to``, ``.double``) since."""
        super().__setattr__(name, value)
        self._revise()

    def __delattr__(self, name: str) -> None:
        super().__delattr__(name)
        self._revise()

    def register_buffer(self, name: str, tensor: torch.Tensor | None, persistent: bool = True) -> None:
        super().register_buffer(name, tensor, persistent)
        self._revise()

    def register_parameter(self, name: str, param: nn.Parameter | None) -> None:
        super().register_parameter(name, param)
        self._revise()

    def add_module(self, name: str, module: nn.Module | None) -> None:
        super().add_module(name, module)
        self._revise()

    def _apply(self, fn, recurse: bool = True):
        result = super()._apply(fn, recurse)
        self._revise()
        return result

    def __getstate__(self) -> dict:
        """The state that ``copy.deepcopy`` and pickling take: everything but the recorded launches
        (``_launch_caches``), which cannot be copied and are rebound by the copy's next call."""
        state = super().__getstate__()  # a copy of the instance dict (nn.Module's)
        for name in self._launch_caches:
            if name in state:
                state[name] = None
        return state

    def set_exploration(
        self,
        noise_scale: torch.Tensor | float | None = None,
        eta_bounds: tuple[torch.Tensor | float, torch.Tensor | float] | None = None,
    ) -> None:
        """Per-problem exploration: noise ``E_b <- s_b E_b`` (``noise_scale`` ``(B,)`` or scalar, > 0) and eta
        bounds (floats or ``(B,)`` tensors), e.g. one setting per candidate of a tuner."""
        if noise_scale is not None:
            scale = real_tensor(noise_scale, "noise_scale", self.dtype, self.device)
            if scale.ndim > 1 or scale.numel() not in (1, self.batch):
                raise ValueError(f"noise_scale: expected a scalar or ({self.batch},), got shape {tuple(scale.shape)}")
            scale = scale.reshape(-1).expand(self.batch)
            if not bool(torch.all(torch.isfinite(scale) & (scale > 0))):
                raise ValueError("noise_scale: expected finite values > 0")
            self.noise_scale.copy_(scale)
            self._scaled_noise = not bool(torch.all(scale == 1))
        if eta_bounds is not None:
            eta_min, eta_max = eta_bounds_pair(eta_bounds)
            self.eta_bounds = tuple(v.to(dtype=self.dtype, device=self.device) for v in (eta_min, eta_max))

    def step_bounds(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(u_min, u_max)`` tiled over the horizon, ``(T, m)`` each (None where unbounded): the bounds of the
        sampling stage (the same clip as the ``(m,)`` bounds, on a faster path of
        :func:`aiflow.mppi.stages.sample_controls`); rebuilt when a bound is replaced or edited in place."""
        bounds = (self.u_min, self.u_max)
        versions = (self.horizon, *(None if u is None else u._version for u in bounds))
        cached = self._step_bounds
        if cached is None or cached[0][0] is not bounds[0] or cached[0][1] is not bounds[1] or cached[1] != versions:
            tiled = tuple(None if u is None else u.expand(self.horizon, self.control_dim).contiguous()
                          for u in (self.u_min, self.u_max))  # fmt: skip
            cached = self._step_bounds = (bounds, versions, tiled)  # holds the bounds: no identity reused
        return cached[2]

    def _clip(self, controls: torch.Tensor) -> torch.Tensor:
        """``clip(controls, u_min, u_max)`` where bounds are set."""
        if self.u_min is None and self.u_max is None:
            return controls
        return controls.clamp(self.u_min, self.u_max)

    @property
    def beta(self) -> torch.Tensor:
        """Temperature ``(B,)`` (``w ~ exp(-S / beta)``)."""
        return self.log_beta.exp()

    def reset(self) -> None:
        """Forget the plan (back to ``u_init``) and the history; keep beta."""
        self.plan.copy_(self.u_init.expand_as(self.plan))
        self.best_sample.copy_(self.plan)
        self.history.clear()

    def sample_controls(self) -> torch.Tensor:
        """Stage 1: draw ``V`` ``(B, K, T, m)``: special samples first, then ``clip(U + s_b E)``
        (:func:`aiflow.mppi.stages.sample_controls`)."""
        step_bounds = self.step_bounds()
        return stages.sample_controls(
            self.sampler,
            self.plan,
            self.num_samples,
            self.generator,
            noise_scale=self.noise_scale if self._scaled_noise else None,
            best=self.best_sample if self.previous_plan_sample else None,
            zero_noise_sample=self.zero_noise_sample,
            null_sample=self.null_sample,
            u_min=step_bounds[0],
            u_max=step_bounds[1],
        )

    def evaluate(self, state: torch.Tensor | TensorDict, controls: torch.Tensor) -> torch.Tensor:
        """Stage 2: roll out ``controls`` ``(B, K, T, m)`` from ``state`` and return the discounted trajectory
        costs ``S`` ``(B, K)`` (with the control-cost term if ``use_control_cost``). Gradients flow from ``S``
        to the cost's parameters (e.g. the log-weights of a :class:`~aiflow.mppi.costs.WeightedCost`)."""
        step_costs, terminal = roll_out(
            self.model, state, controls, self.dtype, "dynamics / cost",
            f"MPPI computes in dtype={self.dtype}: pass the dtype the model computes in, e.g. "
            "MPPI(..., dtype=torch.float64) for float64 dynamics",
        )  # fmt: skip
        if self.use_control_cost:
            precision = torch.cholesky_inverse(self.sampler.scale_tril) / self.noise_scale[:, None, None] ** 2
            step_costs = step_costs + control_cost(self.plan, controls - self.plan[:, None], precision, self.beta)
        costs = discounted_costs(step_costs, terminal, self.gamma)
        if not all_finite(costs) and all_finite(step_costs) and (terminal is None or all_finite(terminal)):
            # finite step costs whose float32 sum overflowed (e.g. 1e37 per step): sum them in float64, so the
            # samples stay comparable instead of all becoming infeasible
            costs = discounted_costs(step_costs.double(), None if terminal is None else terminal.double(), self.gamma)
        return costs

    def weigh(self, costs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Stage 3: adapt the temperature to ``costs`` ``(B, K)`` (from the stored beta) and return
        ``(weights (B, K), beta (B,), eta (B,), feasible (B,))``; the weights keep the gradient of ``costs``."""
        beta = stages.adapt_temperature(
            costs, self.beta, self.eta_bounds, self.adaptation, self.max_adaptation_iterations
        )
        weights, eta, feasible = importance_weights(costs, beta)
        return weights, beta, eta, feasible

    def update(
        self,
        controls: torch.Tensor,
        costs: torch.Tensor,
        weights: torch.Tensor,
        beta: torch.Tensor,
        eta: torch.Tensor,
        feasible: torch.Tensor,
    ) -> torch.Tensor:
        """Stage 4: ``U* = sum_k w_k V_k`` (the previous plan where no sample is feasible), returned ``(B, T, m)``
        (differentiable in ``weights``); stores beta, the shifted best sample and ``info``. The caller
        warm-starts ``plan`` (as :meth:`command` does)."""
        optimal = stages.weighted_plan(controls, weights, feasible, self.plan)
        with torch.no_grad():
            self.log_beta.copy_(beta.log())
            finite = stages.finite_costs(costs)
            self.best_sample.copy_(stages.best_sample(controls, finite, feasible, self.best_sample))
        self._record_info(eta, beta, feasible, finite.amin(dim=1), costs, weights)
        return optimal

    def _record_info(self, eta, beta, feasible, min_cost, costs, weights) -> None:
        """``info`` of the last iteration (all ``(B,)`` but costs and weights ``(B, K)``), and its history."""
        # a plain dict attribute, set past nn.Module's __setattr__ (about 10 us of type checks per call)
        info = {"eta": _detached(eta), "beta": _detached(beta), "feasible": feasible, "min_cost": min_cost,
                "costs": _detached(costs), "weights": _detached(weights)}  # fmt: skip
        self.__dict__["info"] = info
        if self.record:  # copies: the fused update's outputs are views that its next call overwrites
            self.history.append({key: self.info[key].clone() for key in ("eta", "beta", "min_cost", "feasible")})

    def optimise(self, state: torch.Tensor | TensorDict) -> torch.Tensor:
        """One MPPI iteration from ``state`` (sample, evaluate, weigh, update); returns ``U*`` ``(B, T, m)``
        (does not shift the plan). With ``fused``, weigh and update run as one launch where they can
        (:meth:`fused_step`)."""
        controls = self.sample_controls()
        costs = self.evaluate(state, controls)
        if self._fusable(costs, controls):
            return self.fused_step(controls, costs)
        return self.update(controls, costs, *self.weigh(costs))

    def _fused_search(self, eta_bounds) -> bool:
        """Whether the fused update searches the temperature as the torch stages would for ``eta_bounds`` (it
        implements the bisection search only; no bounds: no search)."""
        return eta_bounds is None or self.adaptation == "bisection"

    def _fusable(self, costs: torch.Tensor, controls: torch.Tensor) -> bool:
        return (
            self.fused
            and self._fused_search(self.eta_bounds)
            and costs.dtype == torch.float32
            and controls.dtype == torch.float32
            and not (torch.is_grad_enabled() and (costs.requires_grad or controls.requires_grad))
        )

    def fused_step(self, controls: torch.Tensor, costs: torch.Tensor, warm_start: bool = False) -> torch.Tensor:
        """Stages 3 and 4 in one launch (:func:`aiflow.mppi.weighting.fused_update`): adapts and stores beta,
        stores the shifted best sample and ``info`` as :meth:`update` does, and returns ``U*`` ``(B, T, m)`` (the
        previous plan where no sample is feasible); with ``warm_start`` the launch also sets ``plan`` to
        ``shift_plan(U*)``, as :meth:`command` does after it. ``U*`` and ``info``'s weights, eta and min_cost are
        views of the bound launch's output, which the next call overwrites. Float32 ``controls`` ``(B, K, T, m)``
        and ``costs`` ``(B, K)``, no gradient."""
        optimal, weights, eta, rho, feasible = self._plan_update(costs.shape[1], warm_start)(costs, controls)
        self._record_info(eta, self.log_beta.exp(), feasible, rho, costs, weights)
        return optimal

    def _plan_update(self, samples: int, warm_start: bool) -> BoundFusedUpdate:
        """The fused update's launch over ``samples`` samples, bound to ``log_beta``, ``best_sample`` and ``plan``
        (warm-started by the launch with ``warm_start``); the bound launch is kept while it still fits."""
        bound = BoundFusedUpdate.reuse(
            self._bound_update, samples, self.log_beta, self.best_sample, self.plan, self.eta_bounds,
            self.plan if warm_start else None,
        )  # fmt: skip
        if bound is not self._bound_update:  # nn.Module attribute sets cost ~10 us: only on change
            self._bound_update = bound
        return bound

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
        if isinstance(self.model, SimulatorModel):
            raise TypeError(f"state: expected a TensorDict of the simulator's state entries "
                            f"{[name for name, _ in getattr(self.model.simulator, 'state_layout', ())]}, got "
                            f"{type(state).__name__}")  # fmt: skip
        state = real_tensor(state, "state", self.dtype, self.device)
        shape = tuple(state.shape)
        if state.ndim == 1 and self.batch == 1:
            state = state[None]
        if state.ndim != 2 or state.shape[0] != self.batch or state.shape[1] < 1:
            expected = "(n,) or (1, n)" if self.batch == 1 else f"({self.batch}, n), one state per problem"
            raise ValueError(f"state: expected {expected} with n >= 1, got {shape}")
        if not torch.all(torch.isfinite(state)):
            raise ValueError("state: contains NaN or inf")
        return state

    def recorded_evaluation(self, state: torch.Tensor | TensorDict) -> RecordedEvaluation | None:
        """The stages 1 and 2 on persistent buffers (:class:`aiflow.mppi.recorded_evaluation.RecordedEvaluation`:
        the same sampling, rollout and trajectory costs without per-call TensorDicts, the rollout's launch bound
        once) that :meth:`command` uses for ``state``, or None where the general stages run. It applies with
        ``fused``, float32, no control-cost term, a Warp simulator (``rollout_into``), the observed state a
        TensorDict of exactly the simulator's entries (the reset then tests all of them) of batch ``()`` (one state
        for all problems) or ``(B,)`` (one per problem, entries ``(B, size)``), the bisection search (or no eta
        bounds) and the stages of this class (none replaced on the class or the instance, as a view that taps
        ``sample_controls`` does). Built once per simulator, shape and discount."""
        simulator = getattr(self.model, "simulator", None)
        if not (self.fused and not self.use_control_cost and self.dtype == torch.float32
                and isinstance(state, TensorDict) and tuple(state.batch_size) in ((), (self.batch,))
                and hasattr(simulator, "rollout_into") and len(state.keys()) == len(simulator.state_layout)
                and self._fused_search(self.eta_bounds) and "sample_controls" not in self.__dict__
                and "evaluate" not in self.__dict__ and type(self).sample_controls is MPPI.sample_controls
                and type(self).evaluate is MPPI.evaluate):  # fmt: skip
            return None
        if state.batch_size:  # one state per problem: every entry in place, else the general validation names it
            for name, size in simulator.state_layout:
                value = state.get(name, None)
                if not isinstance(value, torch.Tensor) or value.shape != (self.batch, size):
                    return None
        shape = (self.batch, self.num_samples, self.horizon, self.control_dim)
        recorded = self._recorded.get(id(simulator))
        if recorded is None or not recorded.matches(simulator, *shape, self.gamma):
            recorded = self._recorded[id(simulator)] = RecordedEvaluation(simulator, *shape, self.gamma)
        return recorded

    def _reset_recorded(self, recorded: RecordedEvaluation, state: TensorDict) -> None:
        """Reset ``recorded``'s simulator to ``state`` (tested for finiteness there; the entry is named)."""
        simulator = recorded.simulator
        try:
            if state.batch_size:  # one state per problem, for its K samples
                values = [state[name] for name, _ in simulator.state_layout]
                simulator.reset_rows(torch.cat([v.to(device=simulator.torch_device, dtype=torch.float32)
                                                for v in values], dim=-1))  # fmt: skip
            else:
                simulator.reset(state)
        except ValueError:
            self._check_state(state)  # names the entry that is not finite
            raise

    def _evaluate_recorded(self, recorded: RecordedEvaluation, state: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        """Reset to ``state``, then stages 1 and 2 by ``recorded``: ``(controls (B, K, T, m), costs (B, K))``;
        ``model.last_rollout`` is its rollout of views of persistent buffers (valid until the next call)."""
        self._reset_recorded(recorded, state)
        controls, costs = recorded.evaluate(
            self.sampler, self.generator, self.plan, self.best_sample if self.previous_plan_sample else None,
            self.noise_scale if self._scaled_noise else None, *self.step_bounds(), self.zero_noise_sample,
            self.null_sample, self.model.cost,
        )  # fmt: skip
        if self.model.last_rollout is not recorded.rollout:  # the same object every call (nn.Module sets are slow)
            self.model.last_rollout = recorded.rollout
        return controls, costs

    def _captured_iteration(self, recorded: RecordedEvaluation) -> CapturedIteration | None:
        """The captured graphs of the iteration over ``recorded`` (:mod:`aiflow.mppi.captured_iteration`), or None
        where they do not apply (``capture`` off, or a setting the graphs do not cover)."""
        if not (self.capture and CapturedIteration.applies(self, recorded)):
            return None
        if self._captured is None or self._captured.recorded is not recorded:
            self._captured = CapturedIteration(recorded)
        return self._captured

    def _captured_step(self, captured: CapturedIteration, recorded: RecordedEvaluation, state: TensorDict,
                       trusted: bool = False):  # fmt: skip
        """Reset to ``state`` and run the captured iteration; returns ``U*`` ``(B, T, m)`` with the plan
        warm-started (the torch stages from float64 costs where the float32 sum overflowed). ``trusted``: the
        control-rate path (``_trusted_iteration``); None where the cost no longer fits the graphs (before
        anything but the reset ran: the caller takes the full path)."""
        self._reset_recorded(recorded, state)
        outputs = captured.run(self, trusted)
        if outputs is False:
            return None
        if self.model.last_rollout is not recorded.rollout:
            self.model.last_rollout = recorded.rollout
        if outputs is None:
            controls, costs = recorded.controls, captured.float64_costs()
            optimal = self.update(controls, costs, *self.weigh(costs))
            self.plan.copy_(shift_plan(optimal))
            return optimal
        optimal, weights, eta, rho, feasible = outputs
        self._record_info(eta, self.log_beta.exp(), feasible, rho, captured.costs, weights)
        return optimal

    def _trusted_iteration(self, state) -> tuple[RecordedEvaluation, CapturedIteration] | None:
        """The recorded evaluation and captured graphs of the last full call of :meth:`command` where they still
        serve ``state`` without checking the controller again (the control-rate path), else None: nothing was set
        on the controller since (``_revision``), its model, cost, simulator, sampler and noise factor are the same
        objects, its bound buffers the same objects at the same addresses, the simulator's rollout not replaced on
        the instance, and ``state`` a TensorDict of batch ``()`` with as many entries as the simulator's state
        layout. The cost's applicability and tables, the bounds, the noise bank and the rollout threads are still
        compared every call (:meth:`aiflow.mppi.captured_iteration.CapturedIteration.evaluate` with ``trusted``),
        and the simulator's reset tests every entry of the state."""
        trusted = self.__dict__.get("_trusted")
        if (trusted is None or self.__dict__.get("_revision") != trusted.revision or type(state) is not TensorDict
                or not self.control_rate_path):  # fmt: skip
            return None
        _, model, cost, simulator, sampler, scale_tril, buffers, entries, recorded, captured = trusted
        modules, own = self._modules, self._buffers
        if (modules["model"] is not model or model._modules.get("cost") is not cost
                or model.__dict__.get("simulator") is not simulator or "rollout_into" in simulator.__dict__
                or modules["sampler"] is not sampler or sampler._buffers.get("scale_tril") is not scale_tril
                or state.batch_size or len(state.keys()) != entries):  # fmt: skip
            return None
        for name, tensor, address in buffers:
            current = own[name]
            if current is not tensor or current.data_ptr() != address:
                return None
        return recorded, captured

    def _trust(self, recorded: RecordedEvaluation, captured: CapturedIteration, state) -> None:
        """Remember what the full call that just ran the captured graphs checked (``_trusted_iteration``)."""
        model, sampler = self.model, self.sampler
        simulator = model.__dict__.get("simulator")
        if (type(state) is not TensorDict or state.batch_size or simulator is not recorded.simulator
                or "scale_tril" not in sampler._buffers):  # fmt: skip
            return
        own = self._buffers
        buffers = tuple((name, own[name], own[name].data_ptr()) for name in self._bound_buffers)
        self.__dict__["_trusted"] = _Trust(self.__dict__.get("_revision"), model, model._modules.get("cost"), simulator,
                                           sampler, sampler._buffers["scale_tril"], buffers, len(state.keys()),
                                           recorded, captured)  # fmt: skip

    def command(self, state: torch.Tensor | TensorDict) -> torch.Tensor:
        """Optimise from the observed ``state`` and return the first input ``u*_0``: ``(m,)`` if B = 1 else
        ``(B, m)``; the plan is warm-started by shifting. With ``fused`` stages 1 and 2 run on persistent buffers
        where they can (:meth:`recorded_evaluation`), then stages 3 and 4 as one launch (:meth:`fused_step`).
        Where the iteration ran as captured graphs and nothing changed since (``_trusted_iteration``), the
        call replays them without checking the controller's settings again (the same commands)."""
        trusted = self._trusted_iteration(state)
        optimal = None
        if trusted is not None:
            with torch.no_grad():
                optimal = self._captured_step(trusted[1], trusted[0], state, trusted=True)
        if optimal is None:
            optimal = self._full_command(state)
        # a convex combination of clipped samples (or the previous plan): inside the bounds up to rounding
        return self._clip(optimal[0, 0] if self.batch == 1 else optimal[:, 0])

    def _full_command(self, state) -> torch.Tensor:
        """:meth:`command`'s iteration with every check: ``U*`` ``(B, T, m)``, the plan warm-started."""
        self.__dict__["_trusted"] = None
        recorded = self.recorded_evaluation(state)
        if recorded is None:  # the recorded path tests the state in the simulator's reset
            state = self._check_state(state)
        with torch.no_grad():
            if recorded is None:
                optimal = self.optimise(state)
                self.plan.copy_(shift_plan(optimal))
            elif (captured := self._captured_iteration(recorded)) is not None:
                optimal = self._captured_step(captured, recorded, state)
                self._trust(recorded, captured, state)
            else:
                controls, costs = self._evaluate_recorded(recorded, state)
                if self._fusable(costs, controls):  # the launch also warm-starts the plan
                    optimal = self.fused_step(controls, costs, warm_start=True)
                else:  # float64 costs (an overflowing float32 sum): the torch stages
                    optimal = self.update(controls, costs, *self.weigh(costs))
                    self.plan.copy_(shift_plan(optimal))
        return optimal
