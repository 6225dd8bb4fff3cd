"""Multi-Modal MPPI (M3P2I; Zhang, Pezzato, Trevisan, Salmi et al., "Multi-Modal MPPI and Active Inference for
Reactive Task and Motion Planning", RA-L 2024; Pezzato's thesis, ch. 7, Algorithms 6 and 7).

N modes (one per alternative plan of the task planner), each with its own cost ``C_i``, mean ``mu_i``,
temperature ``beta_i``, eta bounds and best sample, sampled in parallel and blended into one command. With E
independent episodes (E = 1 for plain use) there are ``N * E`` problems of K samples, ``N * E * K`` rollouts in
one batched call. One call of :meth:`M3P2I.command`:

1. sample ``V_{i,k} = clip(mu_i + E_{i,k})`` for every mode (the stages of :mod:`aiflow.mppi.stages`: zero-noise
   and previous-best samples per mode);
2. roll out all ``N K`` sequences, score mode i's samples with its own cost,
   ``S_i(V_k) = sum_t gamma^t C_i(x_{t,k}, v_{t,k}) (+ terminal)``;
3. per mode: adapt ``beta_i`` so that ``eta_i`` lies in ``eta_bounds`` (the bounded, tie-safe search of
   :mod:`aiflow.mppi.temperature`, from the stored ``beta_i``), ``w_i(V_k) = exp(-(S_i - rho_i) / beta_i) /
   eta_i``, ``mu_i <- sum_k w_i(V_k) V_k``;
4. globally: concatenate the ``N K`` costs ``S~``, adapt the global temperature ``beta`` the same way (bounds
   ``global_eta_bounds``, default ``global_eta_factor`` times the per-mode bounds, N times where no factor is
   given), ``w~_k = exp(-(S~_k - rho) / beta) / eta`` and blend

       U_t <- (1 - alpha_u) U_t + alpha_u sum_{k=1}^{N K} w~_k V_{t,k},      t = 0 .. T-1,

   where ``U`` on the right is the blended sequence of the previous call, back-shifted by one step. This is the
   reading of the source's ``u_t = (1 - alpha_u) u_{t-1} + alpha_u sum_k w~_k v_{t,k}`` that its code implements
   (``mean_action = (1 - step_size_mean) mean_action + step_size_mean sum_k w_k V_k``): ``u_{t-1}`` is the
   previous *iteration's* input for the same time step, an exponential smoothing across calls, not a filter
   along the horizon. The source's default ``alpha_u = 0.98``; ``alpha_u = 1`` applies the blend as it is;
5. apply ``U_0``; back-shift ``U`` and every ``mu_i`` (last input repeated).

The share of the global weight held by each mode, ``sum_{k in mode i} w~_k`` ``(E, N)``, tells which strategy is
winning (:attr:`M3P2I.mode_share`); a task uses it to switch mode-specific behaviour on in its real world.

Unlike the public research code (two modes as a hard-coded split of one sample set, temperatures reset on every
call and adapted by an uncapped loop), here any N >= 1 modes come from the caller (:meth:`M3P2I.set_modes`, e.g.
the task planner's alternatives); modes that persist across a change keep their means, temperatures and best
samples; every temperature is kept between calls. With N = 1 and ``alpha_u = 1`` M3P2I is :class:`MPPI`.

Mode-specific physics: a :class:`Mode` may switch simulator behaviours on in its own worlds only
(``behaviours={"suction": 1.0}``); the simulator must offer ``set_behaviour(name, values (num_worlds,))``
(:class:`physics.planar_push.PlanarPush` does).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from torch import nn

from aiflow.mppi import stages
from aiflow.mppi.costs import CostStack
from aiflow.mppi.models import SimulatorModel
from aiflow.mppi.mppi import MPPI
from aiflow.mppi.temperature import importance_weights
from aiflow.mppi.validation import eta_bounds_pair
from aiflow.mppi.weighting import BoundFusedUpdate
from physics.protocol import Simulator

__all__ = ["M3P2I", "Mode", "mode_major"]


@dataclass(frozen=True)
class Mode:
    """One mode of M3P2I.

    ``name`` identifies the mode across :meth:`M3P2I.set_modes` calls (e.g. the planner's action name).
    ``cost``: with a simulator an ``nn.Module`` ``(Rollout (E, K, T), controls (E, K, T, m)) -> (E, K, T)``
    (optionally with ``terminal(rollout) -> (E, K)``); with callables ``(x (E K, n), u (E K, m)) -> (E K,)``.
    ``behaviours``: simulator behaviours set in this mode's worlds (``{name: value}``; other modes get 0).
    """

    name: str
    cost: Callable | nn.Module
    behaviours: Mapping[str, float] = field(default_factory=dict)


def mode_major(values: torch.Tensor, modes: int, episodes: int) -> torch.Tensor:
    """Problem-major rows ``(N E, ...)`` (row ``n E + e`` = mode n of episode e) viewed as ``(E, N, ...)``."""
    return values.view(modes, episodes, *values.shape[1:]).transpose(0, 1)


class _ModeRunningCosts:
    """Callable-model running cost over ``N E K`` flat rows: mode n scores rows ``[n E K, (n + 1) E K)``."""

    def __init__(self, costs: Sequence[Callable], rows: int):
        self.costs, self.rows = list(costs), rows

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        r = self.rows
        return torch.cat([cost(x[n * r : (n + 1) * r], u[n * r : (n + 1) * r]) for n, cost in enumerate(self.costs)])


class M3P2I(MPPI):
    """Multi-Modal MPPI over N modes (equations in the module docstring), an :class:`MPPI` over ``N E``
    problems plus the global blend.

    Parameters
    ----------
    dynamics : a ``physics.protocol.Simulator`` with ``num_worlds == N * episodes * num_samples`` (it is
        cloned with the same randomisation when the number of modes changes), or a callable
        ``(x (R, n), u (R, m)) -> (R, n)``.
    modes : the initial modes (N >= 1, unique names).
    control_dim, num_samples, horizon, noise_sigma : m, K (per mode), T, noise as in :class:`MPPI`.
    alpha_u : blending step in (0, 1] (source default 0.98).
    global_eta_bounds : eta bounds of the global blend over ``N K`` samples (default: ``global_eta_factor``
        times ``eta_bounds``).
    global_eta_factor : the global blend's eta bounds as a multiple of one mode's (None, the default: N, the
        number of modes, so the blend averages the same fraction of the ``N K`` samples as a mode does of its
        K). 1: the blend averages as many samples as one mode's update, wherever they come from; where one mode
        carries the global weight (the others' samples cost more), N times would average N times the fraction
        of that mode's samples, a smoother and slower command than the mode's own.
    episodes : E independent episodes (states ``(E, n)`` / TensorDict batch ``(E,)``; commands ``(E, m)``).
    **kwargs : every other :class:`MPPI` option (sampler, gamma, beta, eta_bounds, adaptation, u_min, u_max,
        special samples, seed, ...), applied per mode.
    """

    def __init__(
        self,
        dynamics: Callable | Simulator,
        modes: Sequence[Mode],
        control_dim: int,
        num_samples: int = 250,
        horizon: int = 8,
        noise_sigma: torch.Tensor | float = 1.0,
        *,
        alpha_u: float = 0.98,
        global_eta_bounds: tuple[float, float] | None = None,
        global_eta_factor: float | None = None,
        episodes: int = 1,
        **kwargs,
    ):
        modes = self._check_modes(modes)
        if not (isinstance(alpha_u, int | float) and not isinstance(alpha_u, bool) and 0.0 < alpha_u <= 1.0):
            raise ValueError(f"alpha_u: expected 0 < alpha_u <= 1, got {alpha_u!r}")
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"episodes: expected an int >= 1, got {episodes!r}")
        if global_eta_factor is not None and not (
            isinstance(global_eta_factor, int | float) and 0 < global_eta_factor < math.inf
        ):
            raise ValueError(f"global_eta_factor: expected a finite number > 0 or None, got {global_eta_factor!r}")
        if global_eta_bounds is not None:
            eta_bounds_pair(global_eta_bounds, "global_eta_bounds")
        if "batch" in kwargs or "cost" in kwargs:
            raise ValueError("M3P2I sets batch (modes x episodes) and the costs (modes) itself")
        self.episodes, self.alpha_u = episodes, alpha_u
        self.modes: list[Mode] = list(modes)
        simulator = dynamics if isinstance(dynamics, Simulator) else None
        if simulator is not None:
            cost = self._cost_stack(modes, episodes)
        else:
            if any(mode.behaviours for mode in modes):
                raise ValueError("modes: behaviours need a simulator with set_behaviour")
            cost = _ModeRunningCosts([mode.cost for mode in modes], episodes * num_samples)
        super().__init__(
            dynamics, cost, control_dim, num_samples, horizon, noise_sigma, batch=len(modes) * episodes, **kwargs
        )
        self.initial_log_beta = float(self.log_beta[0])
        self._global_bounds_given = global_eta_bounds
        self.global_eta_factor = global_eta_factor
        self.global_eta_bounds = self._global_bounds(len(modes))
        self.register_buffer("log_global_beta", torch.full((episodes,), self.initial_log_beta, dtype=self.dtype))
        self.register_buffer("blend", self.u_init.expand(episodes, horizon, control_dim).clone())
        self._bound_blend: BoundFusedUpdate | None = None  # the global blend's launch, bound to blend and beta
        self._global_inputs: tuple[torch.Tensor, torch.Tensor] | None = None  # the blend's rows in the graph (E > 1)
        self._active_cache = None  # (active, its version, all active): _all_active()
        self.register_buffer("active", torch.ones(len(modes), episodes, dtype=torch.bool))
        self._simulators: dict[int, Simulator] = {}
        if simulator is not None:
            self._simulators[len(modes)] = simulator
            self._apply_behaviours()

    # ------------------------------------------------------------------ modes
    @staticmethod
    def _check_modes(modes: Sequence[Mode]) -> list[Mode]:
        if modes is None or isinstance(modes, str | Mode):
            raise ValueError(f"modes: expected a list of Mode instances, got {modes!r}")
        modes = list(modes)
        if not modes:
            raise ValueError("modes: expected at least one Mode")
        if not all(isinstance(mode, Mode) for mode in modes):
            raise ValueError("modes: expected Mode instances")
        for i, mode in enumerate(modes):
            if not callable(mode.cost):
                raise ValueError(f"modes[{i}].cost: expected a callable cost (or an nn.Module), got {mode.cost!r}")
        names = [mode.name for mode in modes]
        if len(set(names)) != len(names):
            raise ValueError(f"modes: names must be unique, got {names}")
        return modes

    @staticmethod
    def _cost_stack(modes: Sequence[Mode], episodes: int) -> CostStack:
        """Mode n scores problem rows ``n E .. n E + E - 1`` (one call per mode). If every mode's cost is of one
        class with a ``stack(costs, rows)`` classmethod (e.g. per-row weights of one kernel), that single module
        scores all rows in one call."""
        costs = [mode.cost for mode in modes]
        stack = getattr(type(costs[0]), "stack", None)
        if len(modes) > 1 and stack is not None and all(type(cost) is type(costs[0]) for cost in costs):
            return CostStack([stack(costs, episodes)] * (len(modes) * episodes))
        return CostStack([cost for cost in costs for _ in range(episodes)])

    _launch_caches = (*MPPI._launch_caches, "_bound_blend", "_global_inputs", "_global_views")
    _bound_buffers = (*MPPI._bound_buffers, "log_global_beta", "blend")

    def _global_bounds(self, num_modes: int):
        if self._global_bounds_given is not None:
            return self._global_bounds_given
        if self.eta_bounds is None:
            return None
        factor = num_modes if self.global_eta_factor is None else self.global_eta_factor
        return tuple(factor * bound for bound in self.eta_bounds)

    @property
    def mode_names(self) -> list[str]:
        return [mode.name for mode in self.modes]

    @property
    def num_modes(self) -> int:
        return len(self.modes)

    @property
    def global_beta(self) -> torch.Tensor:
        """Temperature of the global blend ``(E,)``."""
        return self.log_global_beta.exp()

    def mode_view(self, values: torch.Tensor) -> torch.Tensor:
        """Per-problem ``(N E, ...)`` values (plans, temperatures) as ``(E, N, ...)``."""
        return mode_major(values, self.num_modes, self.episodes)

    def set_modes(self, modes: Sequence[Mode], active: torch.Tensor | None = None) -> None:
        """Change the set of modes (the planner dropped or added an alternative).

        Modes whose name persists keep their mean, temperature, best sample and noise scale (their cost and
        behaviours are taken from the new ``Mode``); new modes start from the current blended plan with the
        initial temperature. ``active`` ``(E, N)`` bool (default all) excludes a mode from an episode: its
        samples are still rolled out but get no weight, locally or in the blend.
        """
        modes = self._check_modes(modes)
        old = {name: n for n, name in enumerate(self.mode_names)}
        episodes, new_count = self.episodes, len(modes)
        if active is None:
            active = torch.ones(episodes, new_count, dtype=torch.bool)
        active = torch.as_tensor(active, dtype=torch.bool, device=self.device)
        if active.shape != (episodes, new_count):
            raise ValueError(f"active: expected ({episodes}, {new_count}), got {tuple(active.shape)}")
        same = [mode.name for mode in modes] == self.mode_names
        if not same:
            plans, betas, bests, scales = [], [], [], []
            keys = ("plan", "log_beta", "best_sample", "noise_scale")
            view = {key: self.mode_view(getattr(self, key)) for key in keys}
            for mode in modes:
                if mode.name in old:
                    n = old[mode.name]
                    plans.append(view["plan"][:, n])
                    betas.append(view["log_beta"][:, n])
                    bests.append(view["best_sample"][:, n])
                    scales.append(view["noise_scale"][:, n])
                else:
                    plans.append(self.blend.clone())
                    betas.append(torch.full((episodes,), self.initial_log_beta, dtype=self.dtype, device=self.device))
                    bests.append(self.blend.clone())
                    scales.append(torch.ones(episodes, dtype=self.dtype, device=self.device))
            self.plan = torch.cat(plans)
            self.log_beta = torch.cat(betas)
            self.best_sample = torch.cat(bests)
            self.noise_scale = torch.cat(scales)
            self.batch = new_count * episodes
        self.modes = modes
        self.active = active.T.contiguous()
        if isinstance(self.model, SimulatorModel):
            if new_count not in self._simulators:
                base = next(iter(self._simulators.values()))
                self._simulators[new_count] = base.clone(
                    new_count * episodes * self.num_samples, randomisation=base.randomisation, seed=new_count
                )
            self.model.simulator = self._simulators[new_count]
            self.model.cost.set_costs(self._cost_stack(modes, episodes).costs)
            self._apply_behaviours()
        else:
            if any(mode.behaviours for mode in modes):
                raise ValueError("modes: behaviours need a simulator with set_behaviour")
            self.model.running_cost = _ModeRunningCosts([mode.cost for mode in modes], episodes * self.num_samples)
        self.global_eta_bounds = self._global_bounds(new_count)

    def _apply_behaviours(self) -> None:
        names = sorted({name for mode in self.modes for name in mode.behaviours})
        simulator = self.model.simulator
        known = getattr(simulator, "behaviours", ())
        for name in sorted(set(known) | set(names)):
            if name not in known or not hasattr(simulator, "set_behaviour"):
                raise ValueError(f"modes: the simulator has no behaviour {name!r} (known: {tuple(known)})")
            per_mode = torch.tensor([float(mode.behaviours.get(name, 0.0)) for mode in self.modes])
            simulator.set_behaviour(name, per_mode.repeat_interleave(self.episodes * self.num_samples))

    # ------------------------------------------------------------------ iteration
    def reset(self) -> None:
        """Forget every mode's plan and the blended plan (back to ``u_init``) and the history; keep the
        temperatures."""
        super().reset()
        self.blend.copy_(self.u_init.expand_as(self.blend))

    @property
    def mode_share(self) -> torch.Tensor:
        """Share of the global weight of every mode in the last call ``(E, N)`` (rows sum to 1 where a sample
        was feasible)."""
        return self.info["mode_share"]

    def _all_active(self) -> bool:
        """Whether every mode is active in every episode (tested again only when ``active`` was replaced or edited
        in place)."""
        active = self.active
        cached = self._active_cache
        if cached is None or cached[0] is not active or cached[1] != active._version:
            cached = self._active_cache = (active, active._version, bool(active.all()))
        return cached[2]

    def _stack_state(self, state):
        """The observed state of every episode, repeated for every mode (problem-major rows)."""
        modes, episodes = self.num_modes, self.episodes
        if isinstance(state, TensorDict):
            if state.batch_size == torch.Size([]) or (episodes == 1 and state.batch_size == torch.Size([1])):
                return state if state.batch_size == torch.Size([]) else state[0]
            if state.batch_size != torch.Size([episodes]):
                raise ValueError(f"state: expected batch_size () or ({episodes},), got {tuple(state.batch_size)}")
            return torch.cat([state] * modes)
        state = torch.as_tensor(state, dtype=self.dtype, device=self.device)
        if state.ndim == 1:
            state = state[None]
        if state.ndim != 2 or state.shape[0] != episodes:
            raise ValueError(f"state: expected (n,) or ({episodes}, n), got {tuple(state.shape)}")
        return state.repeat(modes, 1)

    def command(self, state: torch.Tensor | TensorDict) -> torch.Tensor:
        """One M3P2I iteration from the observed ``state`` (``(n,)`` / ``(E, n)`` or a TensorDict of batch ``()`` /
        ``(E,)``) and the applied input ``U_0``: ``(m,)`` if E = 1 else ``(E, m)``. Per-mode means and the
        blended plan are back-shifted; ``info`` holds per-mode ``eta``, ``beta`` ``(N E,)`` and the global
        ``global_beta``, ``global_eta``, ``mode_share`` ``(E, N)``."""
        state = self._stack_state(state)
        trusted = self._trusted_iteration(state)  # the control-rate path (MPPI.command)
        if trusted is None:
            self.__dict__["_trusted"] = None
            recorded = self.recorded_evaluation(state)
            if recorded is None:  # the recorded path tests the state in the simulator's reset
                state = self._check_state(state)
        else:
            recorded, captured = trusted
        modes, episodes, samples = self.num_modes, self.episodes, self.num_samples
        with torch.no_grad():
            if trusted is None:
                captured = None if recorded is None else self._captured_iteration(recorded)
            if recorded is None:
                controls = self.sample_controls()  # (N E, K, T, m)
                costs = self.evaluate(state, controls)  # (N E, K)
            elif captured is not None:  # the same stages as the evaluation graph (a float32 overflow: float64 sums)
                evaluated = self._captured_evaluation(captured, recorded, state, trusted is not None)
                if evaluated is None:  # the cost no longer fits the graphs: every check again
                    self.__dict__["_trusted"] = None
                    return self.command(state)
                controls, costs = evaluated
            else:  # the same stages as recorded launches (fused, one observed state)
                controls, costs = self._evaluate_recorded(recorded, state)
            if not self._all_active():  # in place on the graph's costs, which its update reads
                inactive = ~self.active.reshape(-1, 1)
                costs = costs.masked_fill_(inactive, math.inf) if captured is not None else costs.masked_fill(
                    inactive, math.inf)  # fmt: skip
            fused = self._fusable(costs, controls)
            if captured is not None and fused:  # both fused updates as one graph (the global search is fused)
                blended, weights, eta, feasible = self._captured_updates(captured, costs, controls, trusted is not None)
                global_beta, warm = self.log_global_beta.exp(), self.alpha_u >= 1.0
            else:
                blended, weights, eta, feasible, global_beta, warm = self._updates(controls, costs, fused)
            if self.alpha_u < 1.0:
                blended = torch.lerp(self.blend, blended, self.alpha_u)
            if not warm:
                self.blend.copy_(stages.shift_plan(blended))
            share = weights.view(episodes, modes, samples).sum(-1)
        self.info.update(global_beta=global_beta, global_eta=eta, global_feasible=feasible, mode_share=share)
        if self.record:
            self.history[-1].update(mode_share=share, global_eta=eta.clone(), global_beta=global_beta)
        if captured is not None and trusted is None:
            self._trust(recorded, captured, state)
        return blended[0, 0] if episodes == 1 else blended[:, 0]

    def _updates(self, controls: torch.Tensor, costs: torch.Tensor, fused: bool) -> tuple:
        """The per-mode updates (the plans warm-started) and the global blend over all N K samples of each episode,
        by the fused launches where ``fused`` (the blend where its search is fused too), else by the torch stages:
        ``(blended (E, T, m), global weights (E, N K), global eta (E,), global feasible (E,), global beta (E,), warm
        (whether the blend is warm-started already))``."""
        modes, episodes, samples = self.num_modes, self.episodes, self.num_samples
        horizon, m = controls.shape[2:]
        if fused:  # the launch also warm-starts the per-mode plans
            self.fused_step(controls, costs, warm_start=True)
        else:
            self.plan.copy_(stages.shift_plan(self.update(controls, costs, *self.weigh(costs))))
        global_costs = mode_major(costs, modes, episodes).reshape(episodes, modes * samples)
        global_controls = mode_major(controls, modes, episodes).reshape(episodes, modes * samples, horizon, m)
        if fused and self._fused_search(self.global_eta_bounds):  # the same search and blend in one launch
            warm = self.alpha_u >= 1.0  # no smoothing after the blend: the launch warm-starts it
            blended, weights, eta, _, feasible = self._global_update()(global_costs, global_controls)
            return blended, weights, eta, feasible, self.log_global_beta.exp(), warm
        global_beta = stages.adapt_temperature(
            global_costs, self.global_beta, self.global_eta_bounds, self.adaptation, self.max_adaptation_iterations
        )
        weights, eta, feasible = importance_weights(global_costs, global_beta)
        blended = stages.weighted_plan(global_controls, weights, feasible, self.blend)
        self.log_global_beta.copy_(global_beta.log())
        return blended, weights, eta, feasible, global_beta, False

    def _global_update(self) -> BoundFusedUpdate:
        """The global blend's fused launch, bound to ``log_global_beta`` and ``blend`` (warm-started by the launch
        where ``alpha_u = 1``)."""
        warm = self.alpha_u >= 1.0
        bound = BoundFusedUpdate.reuse(
            self._bound_blend, self.num_modes * self.num_samples, self.log_global_beta, None, self.blend,
            self.global_eta_bounds, self.blend if warm else None,
        )  # fmt: skip
        if bound is not self._bound_blend:  # nn.Module attribute sets cost ~10 us: only on change
            self._bound_blend = bound
        return bound

    def _captured_iteration(self, recorded):
        """:meth:`MPPI._captured_iteration` where the global blend's search is fused as well (the bisection search
        or no global eta bounds), else None."""
        if not self._fused_search(self.global_eta_bounds):
            return None
        return super()._captured_iteration(recorded)

    def _captured_evaluation(self, captured, recorded, state, trusted: bool = False):
        """Reset to ``state`` and run the evaluation graph: ``(controls (N E, K, T, m), costs (N E, K))``, views of
        the recorded evaluation's and the graph's buffers (float64 costs where a float32 sum overflowed: the torch
        stages follow); None where the cost no longer fits a ``trusted`` call (the control-rate path)."""
        self._reset_recorded(recorded, state)
        costs = captured.evaluate(self, trusted)
        if costs is False:
            return None
        if self.model.last_rollout is not recorded.rollout:
            self.model.last_rollout = recorded.rollout
        return recorded.controls, captured.float64_costs() if costs is None else costs

    def _captured_updates(self, captured, costs: torch.Tensor, controls: torch.Tensor, trusted: bool = False):
        """The per-mode fused update (warm-starting the per-mode plans) and the global blend's as one graph
        (:meth:`aiflow.mppi.captured_iteration.CapturedIteration.update`) on the graph's ``costs`` ``(N E, K)`` and
        the recorded ``controls`` ``(N E, K, T, m)``: ``(blended (E, T, m), global weights (E, N K), global eta
        (E,), global feasible (E,))``, the per-mode ``info`` recorded as :meth:`fused_step` does. With E > 1 the
        mode-major rows of the blend are copied into persistent buffers first (with E = 1 they are views).
        ``trusted``: the control-rate path, the updates bound at the last call."""
        modes, episodes, samples = self.num_modes, self.episodes, self.num_samples
        horizon, m = controls.shape[2:]
        mode_update = self._bound_update if trusted else self._plan_update(samples, warm_start=True)
        if episodes == 1:  # views of the graphs' persistent buffers, made once
            views = self.__dict__.get("_global_views")
            if views is None or views[0] is not costs or views[1] is not controls:
                views = self.__dict__["_global_views"] = (costs, controls, costs.view(1, modes * samples),
                                                          controls.view(1, modes * samples, horizon, m))  # fmt: skip
            global_costs, global_controls = views[2], views[3]
        else:
            buffers = self._global_inputs
            if buffers is None or buffers[1].shape != (episodes, modes * samples, horizon, m):
                buffers = self._global_inputs = (
                    costs.new_empty(episodes, modes * samples),
                    controls.new_empty(episodes, modes * samples, horizon, m),
                )
            global_costs, global_controls = buffers
            global_costs.view(episodes, modes, samples).copy_(mode_major(costs, modes, episodes))
            global_controls.view(episodes, modes, samples, horizon, m).copy_(mode_major(controls, modes, episodes))
        blend_update = self._bound_blend if trusted else self._global_update()
        captured.update(((mode_update, costs, controls), (blend_update, global_costs, global_controls)), trusted)
        _, weights, eta, rho, feasible = mode_update.outputs()
        self._record_info(eta, self.log_beta.exp(), feasible, rho, costs, weights)
        blended, global_weights, global_eta, _, global_feasible = blend_update.outputs()
        return blended, global_weights, global_eta, global_feasible

    def _check_state(self, state):
        if isinstance(state, TensorDict):
            return super()._check_state(state)
        if not torch.all(torch.isfinite(state)):
            raise ValueError("state: contains NaN or inf")
        return state
