"""Task adapters of the live view: one trial of a task as a stepping loop, its sliders, and what the page shows.

An adapter (:class:`TaskView`) builds the task's stepping loop for a single trial (``omni-push``:
:class:`tasks._push.PushEpisodes` of the first case in ``config.cases``; ``push-pull``:
:class:`tasks._push_pull.PushPullEpisodes` of the first configuration, multimodal where listed; the 3-D tasks
``cartpole-swingup``, ``quadruped-standup``, ``arm-push``, ``stacking``, ``whole-body-pick``: the task's own
stepping class, ``Swingup``, ``Standup``, ``Pushes``, ``Episodes``, ``Pick``, their scenes a
:class:`tasks._view.world.WorldScene`), applies slider
values to the running controller (:meth:`TaskView.apply`, between control steps) and takes a :class:`Snapshot` of
it (:meth:`TaskView.snapshot`) that the page draws. Nothing here imports a GUI library.

Slider -> controller mapping:

* a cost weight ``w`` -> the cost module's weight (``omni-push``: ``log_weights = log max(w, 1e-6)`` of the
  :class:`~aiflow.mppi.costs.WeightedCost`, as ``push_cost`` floors a zero weight; ``push-pull``: the weight row of
  the skill's :class:`~aiflow.mppi.costs.push_pull.PushPullCost` and of the stacked M3P2I cost built from it);
* ``push-pull``'s ``turn_rate`` / ``turn_distance`` -> those fields of every skill's
  :class:`~aiflow.mppi.costs.push_pull.CostToGo` (the time to turn the box's yaw home; the stacked cost reads the
  members' cost-to-go at every call);
* ``noise_scale`` s -> the sampler's noise ``Sigma^(1/2) <- s Sigma_0^(1/2)``, the same as running with
  ``noise_sigma = s * config.noise_sigma`` (saved that way);
* ``eta_min_fraction`` / ``eta_max_fraction`` f -> eta bounds ``max(1, f K)`` (per mode; M3P2I's global bounds
  follow as N times those), as the tasks build them; the two are saved sorted so that ``aiflow run`` accepts them.

A snapshot reads the last MPPI iteration: the rollouts of the planner worlds (``SimulatorModel.last_rollout``,
``(B, K, T)``), the weights ``w (B, K)`` and costs of ``MPPI.info``, the sampled inputs (kept by a tap on
``sample_controls``), and draws ``R`` of the K samples per mode: the ``R // 4`` heaviest and an even stride of
the others (one gather, no loop over samples). The plan is the warm-started mean ``U`` (MPPI's ``plan``, M3P2I's
``blend``) integrated as world-frame velocities from the robot's position, ``p_t = p_0 + dt sum_{s<t} u_s``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from tasks._view.control import Parameter, weight_parameter

EXPLORATION = ("noise_scale", "eta_min_fraction", "eta_max_fraction")
TURN = ("turn_rate", "turn_distance")
PULL_REACH = "pull_reach_weight"


@dataclass
class Scene:
    """What does not move: ``limits`` ``(x_min, x_max, y_min, y_max)``, obstacle ``circles`` ``(N, 3)`` rows
    ``[x, y, r]`` and ``boxes`` ``(M, 5)`` rows ``[x, y, yaw, h_x, h_y]``, the ``goal`` ``[x, y, yaw]``, the
    robot's radius, the object's shape (``"box"`` / ``"sphere"``) and half extents."""

    limits: tuple[float, float, float, float]
    circles: np.ndarray
    boxes: np.ndarray
    goal: np.ndarray
    robot_radius: float
    object_shape: str
    object_size: tuple[float, float]
    obstacle_radius: float = 0.0


@dataclass
class Snapshot:
    """One frame of the page, numpy only (taken on the control loop's thread, drawn on another).

    ``robot``, ``object`` ``[x, y, yaw]``; ``rollouts`` ``(S, T + 1, 2)`` robot paths of the drawn samples (from
    the current position), ``rollout_weights`` ``(S,)`` normalised to the heaviest of their mode (in [0, 1]),
    ``rollout_modes`` ``(S,)`` the mode index of each; ``best_object`` ``(T + 1, 2)`` the object's path in the
    heaviest sample; ``plan`` ``(T + 1, 2)`` the robot path of the plan; ``scalars`` named values for the plots
    (cost terms ``cost/<term>``, ``eta``, ``beta``, per mode ``eta/<mode>``, ``beta/<mode>``, ``share/<mode>``,
    ``belief/<factor>``, ``posterior/<action>``); ``obstacle`` ``[x, y]`` of the dynamic obstacle (or None).

    A 3-D task (its adapter's ``scene`` a :class:`tasks._view.world.WorldScene`) sets ``robot`` and ``object``
    to None and ``bodies`` to the world's body poses ``(B, 7)`` rows ``[x, y, z, qx, qy, qz, qw]``; its paths
    (``rollouts`` ``(S, T + 1, 3)``, ``plan``, ``best_object`` ``(T + 1, 3)``) are 3-D points.
    """

    step: int
    time_s: float
    robot: np.ndarray | None
    object: np.ndarray | None
    rollouts: np.ndarray
    rollout_weights: np.ndarray
    rollout_modes: np.ndarray
    best_object: np.ndarray
    plan: np.ndarray
    scalars: dict[str, float] = field(default_factory=dict)
    modes: list[str] = field(default_factory=list)
    obstacle: np.ndarray | None = None
    status: str = ""
    bodies: np.ndarray | None = None


def select_samples(weights: torch.Tensor, count: int) -> torch.Tensor:
    """Indices ``(B, S)`` of the samples to draw from ``weights`` ``(B, K)``: the ``count // 4`` heaviest (at least
    one) and an even stride over all K for the rest (``S = min(count, K)``; indices may repeat when they meet)."""
    if count < 1:
        raise ValueError(f"count: expected >= 1 samples to draw, got {count}")
    batch, samples = weights.shape
    count = min(count, samples)
    heaviest = max(1, count // 4)
    top = weights.topk(heaviest, dim=1).indices
    stride = torch.linspace(0, samples - 1, count - heaviest).round().long() if count > heaviest else top[:0, :0]
    return torch.cat([top, stride.expand(batch, -1)], dim=1) if stride.numel() else top


def integrate_plan(position: np.ndarray, plan: np.ndarray, dt: float) -> np.ndarray:
    """Robot path ``(T + 1, 2)`` of world-frame velocity inputs ``plan`` ``(T, m >= 2)`` from ``position`` ``(2,)``:
    ``p_t = p_0 + dt sum_{s < t} u_s``."""
    steps = np.cumsum(np.asarray(plan)[:, :2] * dt, axis=0)
    return np.concatenate([np.asarray(position)[None, :2], np.asarray(position)[None, :2] + steps])


class TaskView:
    """One trial of a task for the live view (base class; mapping and snapshot in the module docstring).

    Subclasses set :attr:`name`, ``scene``, the parameters and implement ``_build``, ``_apply``,
    ``_snapshot`` and :meth:`config_values`.
    """

    name = ""

    def __init__(self, config: Any, parameters: list[Parameter]):
        self.config = config
        self.parameters = {parameter.name: parameter for parameter in parameters}
        self.values = {parameter.name: parameter.value for parameter in parameters}
        self.episodes = None
        self.controls: torch.Tensor | None = None
        self.reset()

    # ---------------------------------------------------------------- loop
    @property
    def controller(self):
        """The running MPPI / M3P2I controller."""
        raise NotImplementedError

    def reset(self) -> None:
        """Build the trial anew (start state, controller, worlds) and apply the current slider values."""
        self.episodes, self.controls = self._build(), None
        controller = self.controller
        sample_controls = controller.sample_controls

        def tapped() -> torch.Tensor:  # keep the sampled inputs of the last iteration for the snapshot
            self.controls = sample_controls()
            return self.controls

        controller.sample_controls = tapped
        self._apply(set(self.values))

    def step(self) -> bool:
        """One control step of the trial; False once it has ended."""
        return self.episodes.step()

    @property
    def steps(self) -> int:
        """Control steps taken since the last reset."""
        return self.episodes.steps

    @property
    def finished(self) -> bool:
        """Whether the trial has ended (goal reached, or the time limit)."""
        return self.episodes.finished

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return float(self.config.dt)

    # ---------------------------------------------------------------- sliders
    def apply(self, changes: Mapping[str, float]) -> None:
        """Set slider values ``{name: value}`` on the running controller (all are validated first: an unknown name
        or a value outside its slider's range raises ``ValueError`` naming it, and nothing changes)."""
        checked = {}
        for name, value in changes.items():
            if name not in self.parameters:
                raise ValueError(f"{name}: not a parameter of {self.name}; known: {', '.join(self.parameters)}")
            checked[name] = self.parameters[name].check(value)
        self.values.update(checked)
        self._apply(set(checked))

    def _apply_exploration(self, names: set[str]) -> None:
        if not names & set(EXPLORATION):
            return
        controller = self.controller
        scale = self.values["noise_scale"]
        # the sampler rebuilt with noise_sigma * s (the saved value; s = 1 is bit for bit the task's own noise);
        # MPPI.set_exploration's per-problem scale would not reach modes that M3P2I adds later
        controller.sampler.set_noise_sigma(torch.tensor(self.config.noise_sigma) * scale)
        low, high = self.eta_fractions()
        samples = controller.num_samples
        controller.eta_bounds = (max(1.0, low * samples), max(1.0, high * samples))
        if hasattr(controller, "global_eta_bounds") and controller._global_bounds_given is None:
            controller.global_eta_bounds = controller._global_bounds(controller.num_modes)

    def eta_fractions(self) -> tuple[float, float]:
        """The eta-bound fractions in order ``(low, high)`` (the sliders may cross)."""
        a, b = self.values["eta_min_fraction"], self.values["eta_max_fraction"]
        return min(a, b), max(a, b)

    def _exploration_values(self) -> dict[str, Any]:
        low, high = self.eta_fractions()
        scale = self.values["noise_scale"]
        return {
            "noise_sigma": tuple(float(s) * scale for s in self.config.noise_sigma),
            "eta_min_fraction": low,
            "eta_max_fraction": high,
        }

    def config_values(self) -> dict[str, Any]:
        """The ``key=value`` fields of a config that ``aiflow run`` runs with the current slider values (the
        config's fields that differ from the task's defaults, except ``out`` and ``trials``, plus the tuned
        ones)."""
        defaults = type(self.config)()
        values = {
            f.name: getattr(self.config, f.name)
            for f in dataclasses.fields(self.config)
            if f.name not in ("out", "trials") and getattr(self.config, f.name) != getattr(defaults, f.name)
        }
        values = {key: value for key, value in values.items() if value not in ((), None)}
        values.update(self._exploration_values())
        values.update(self._weight_values())
        return values

    # ---------------------------------------------------------------- snapshot
    def snapshot(self, rollouts: int = 32) -> Snapshot:
        """The current frame (see :class:`Snapshot`) with ``rollouts`` drawn samples per mode; before the first
        control step only the poses (no rollouts yet)."""
        if isinstance(rollouts, bool) or not isinstance(rollouts, int) or rollouts < 1:
            raise ValueError(f"rollouts: expected an integer >= 1, got {rollouts!r}")
        with torch.no_grad():
            return self._snapshot(rollouts)

    def _rollout_frame(self, rollouts: int, rows: slice, state) -> dict[str, np.ndarray]:
        """Drawn samples of the problem ``rows`` of the last iteration (robot paths, weights, mode index)."""
        controller = self.controller
        rollout = controller.model.last_rollout
        weights = controller.info["weights"][rows].float().nan_to_num(0.0)  # (N, K); an inactive mode weighs 0
        index = select_samples(weights, rollouts)  # (N, S)
        robot = rollout.states["robot_pos"][rows]  # (N, K, T, 2)
        picked = torch.gather(robot, 1, index[:, :, None, None].expand(-1, -1, *robot.shape[2:]))
        start = state["robot_pos"].reshape(1, 1, 1, 2).expand(picked.shape[0], picked.shape[1], 1, 2)
        paths = torch.cat([start, picked], dim=2)
        heaviest = weights.max(dim=1, keepdim=True).values.clamp_min(1e-30)
        drawn = torch.gather(weights, 1, index) / heaviest
        best = int(weights.max(dim=1).values.argmax())
        best_sample = int(weights[best].argmax())
        obj = rollout.states["object_pos"][rows][best, best_sample]
        best_object = torch.cat([state["object_pos"].reshape(1, 2), obj])
        modes = torch.arange(paths.shape[0])[:, None].expand_as(index)
        return {
            "rollouts": paths.reshape(-1, *paths.shape[2:]).numpy(),
            "rollout_weights": drawn.reshape(-1).numpy(),
            "rollout_modes": modes.reshape(-1).numpy(),
            "best_object": best_object.numpy(),
        }

    def _empty_frame(self, state) -> dict[str, np.ndarray]:
        here = state["robot_pos"].reshape(1, 1, 2).numpy()
        return {"rollouts": np.zeros((0, 1, 2)), "rollout_weights": np.zeros(0), "rollout_modes": np.zeros(0, int),
                "best_object": state["object_pos"].reshape(1, 2).numpy(), "plan": here[0]}  # fmt: skip

    @staticmethod
    def _pose(state, prefix: str) -> np.ndarray:
        return torch.cat([state[f"{prefix}_pos"].reshape(2), state[f"{prefix}_yaw"].reshape(1)]).numpy()


# ---------------------------------------------------------------------------------------------------- omni-push
class OmniPushView(TaskView):
    """``omni-push``: the first case of ``config.cases`` (one trial), sliders ``w_t, w_Op, w_Or, w_a, w_c`` and the
    exploration ones."""

    name = "omni-push"

    def __init__(self, config: Any):
        from tasks import omni_push

        self.module = omni_push
        self.case = omni_push.configured_cases(config)[config.cases.split(",")[0]]
        weights = [weight_parameter(name, self.case.weights[name]) for name in omni_push.WEIGHT_NAMES]
        super().__init__(config, [*weights, *exploration_parameters(config)])
        case = self.case
        size = tuple(case.object_size)
        self.scene = Scene(case.limits, np.asarray(case.circles, float).reshape(-1, 3),
                           np.asarray(case.boxes, float).reshape(-1, 5), np.asarray(case.goal, float), 0.25,
                           case.object_shape, (size[0], size[-1]))  # fmt: skip

    @property
    def controller(self):
        """The trial's :class:`~aiflow.mppi.MPPI`."""
        return self.episodes.controller

    def _build(self):
        from tasks import _push

        config = dataclasses.replace(self.config, trials=1)
        planner, real = self.module.simulators(self.case, 1, config)
        controller = _push.make_controller(
            self.case, planner, 1, config.num_samples, config.horizon, tuple(config.noise_sigma),
            (config.eta_min_fraction, config.eta_max_fraction), config.seed, config.device, max_speed=config.max_speed,
        )  # fmt: skip
        controller.record = False  # the page keeps its own history
        start = _push.initial_state(self.case, 1, config.jitter, torch.Generator().manual_seed(config.seed))
        return _push.PushEpisodes(self.case, controller, real, start, config.max_time_s)

    def _apply(self, names: set[str]) -> None:
        weights = [self.values[name] for name in self.module.WEIGHT_NAMES]
        if names & set(self.module.WEIGHT_NAMES):
            self.controller.model.cost.set_weights(torch.tensor(weights).clamp_min(1e-6).log())
        self._apply_exploration(names)

    def _weight_values(self) -> dict[str, Any]:
        return {"cases": self.case.name, "weights": tuple(self.values[name] for name in self.module.WEIGHT_NAMES)}

    def _snapshot(self, rollouts: int) -> Snapshot:
        episodes, controller = self.episodes, self.controller
        state = episodes.state[0] if episodes.state.batch_size else episodes.state
        scalars: dict[str, float] = {}
        if controller.info and self.controls is not None:
            frame = self._rollout_frame(rollouts, slice(0, 1), state)
            frame["plan"] = integrate_plan(state["robot_pos"].numpy(), controller.plan[0].numpy(), self.dt)
            info = controller.info
            scalars["eta"], scalars["beta"] = float(info["eta"][0]), float(info["beta"][0])
            best = int(info["costs"][0].argmin())
            cost = controller.model.cost
            rollout = controller.model.last_rollout
            one = type(rollout)(rollout.states[:1, best : best + 1], rollout.contact_forces[:1, best : best + 1])
            terms = cost.term_values(one, self.controls[:1, best : best + 1]).sum(2)[0, 0]  # (I,) over the horizon
            weighted = terms * cost.log_weights.exp().reshape(-1)
            for name, value in zip(cost.names, weighted.tolist(), strict=True):
                scalars[f"cost/{name}"] = value
        else:
            frame = self._empty_frame(state)
        status = "goal reached" if bool(episodes.success[0]) else ("time is up" if episodes.finished else "running")
        return Snapshot(episodes.steps, episodes.steps * self.dt, self._pose(state, "robot"),
                        self._pose(state, "object"), scalars=scalars, modes=["mppi"], status=status,
                        **frame)  # fmt: skip


# ---------------------------------------------------------------------------------------------------- push-pull
class PushPullView(TaskView):
    """``push-pull``: the first configuration of the config and its multimodal skill set if listed (else the first;
    ``disturbance=true``: multimodal), one trial; sliders per skill and term
    (``push.<term>``, ``pull.<term>``, ``place.<term>`` for the pull set), the cost-to-go's turn term
    (``turn_rate``, ``turn_distance``, shared by the skills that count it), pull's reach weight on place's contact
    point (``pull_reach_weight``, where the set has pull), the exploration ones; snapshots add
    per-mode temperatures and shares, the dynamic obstacle, the planner's belief ``q(isAt(goal) = true)`` and its
    plan posterior ``q(a)``."""

    name = "push-pull"

    def __init__(self, config: Any):
        from tasks import _push_pull

        self.module = _push_pull
        self.configuration = _push_pull.CONFIGURATIONS[config.configurations.split(",")[0]]
        skill_sets = config.skills.split(",")
        self.skill_set = "multimodal" if config.disturbance or "multimodal" in skill_sets else skill_sets[0]
        self.skills = _push_pull.SKILL_SETS[self.skill_set]
        defaults = _push_pull.configured_weights(config)
        weights = [weight_parameter(f"{skill}.{term}", defaults[skill].get(term, 0.0))
                   for skill in self.skills for term in _push_pull.TERMS]  # fmt: skip
        reach = [weight_parameter(PULL_REACH, float(config.pull_reach_weight))] if "pull" in self.skills else []
        super().__init__(config, [*weights, *turn_parameters(config), *reach, *exploration_parameters(config)])
        half = _push_pull.HALF
        self.scene = Scene((-half - 0.1, half + 0.1, -half - 0.1, half + 0.1), np.asarray(_push_pull.CIRCLES, float),
                           np.asarray(_push_pull.WALLS, float), np.asarray(self.configuration.goal, float),
                           _push_pull.ROBOT_RADIUS, "box", (_push_pull.OBJECT_HALF, _push_pull.OBJECT_HALF),
                           _push_pull.OBSTACLE_RADIUS)  # fmt: skip
        self._unit_costs = None

    @property
    def controller(self):
        """The trial's :class:`~aiflow.mppi.M3P2I` (inside the planner-controller loop)."""
        return self.episodes.loop.controller

    def reset(self) -> None:
        """Build the trial anew (see :meth:`TaskView.reset`) and forget the planner's cached scalars."""
        self._planner_cache = None
        super().reset()

    def _build(self):
        config = dataclasses.replace(self.config, trials=1)
        return self.module.PushPullEpisodes(config, self.configuration, self.skill_set, 1, config.disturbance)

    def _skill_weights(self, skill: str) -> dict[str, float]:
        return {term: self.values[f"{skill}.{term}"] for term in self.module.TERMS}

    def _apply(self, names: set[str]) -> None:
        registry = self.episodes.loop.registry
        for skill in {name.split(".")[0] for name in names if "." in name}:
            # the skill's cost is built once and kept (the change persists); M3P2I's stacked cost follows it
            registry.mode(skill).cost.set_weights(self._skill_weights(skill))
        if names & set(TURN):
            turn = {name: self.values[name] for name in TURN}
            for skill in self.skills:
                if self.module.counts_the_turn(skill, self.skills):
                    cost = registry.mode(skill).cost
                    cost.cost_to_go = dataclasses.replace(cost.cost_to_go, **turn)
        if PULL_REACH in names and "pull" in self.skills:
            cost = registry.mode("pull").cost
            cost.cost_to_go = dataclasses.replace(cost.cost_to_go, reach_weight=self.values[PULL_REACH])
        self._apply_exploration(names)

    def _weight_values(self) -> dict[str, Any]:
        values: dict[str, Any] = {"configurations": self.configuration.name, "skills": self.skill_set}
        values.update({name: self.values[name] for name in TURN})
        if "pull" in self.skills:
            values[PULL_REACH] = self.values[PULL_REACH]
        for skill in self.skills:
            weights = self._skill_weights(skill)
            values[f"{skill}_weights"] = tuple(weights[term] for term in self.module.TERMS)
        return values

    def _term_costs(self, skill: str, rollout, controls: torch.Tensor) -> dict[str, float]:
        """Weighted cost of every term of ``skill`` summed over the horizon, for a rollout ``(1, 1, T)``: the skill
        cost's kernel once over the rollout repeated for each of the I terms, row i weighted by the one-hot row i
        (one launch, no loop over terms)."""
        from aiflow.mppi.costs.push_pull import PushPullCost

        cost = self.episodes.loop.registry.mode(skill).cost
        terms = self.module.TERMS
        if self._unit_costs is None:
            self._unit_costs = PushPullCost(cost.goal, dict.fromkeys(terms, 1.0), cost.dt, cost.margin,
                                            cost.actuation_distance)  # fmt: skip
            self._unit_costs.weight_row = torch.eye(len(terms))
        unit = self._unit_costs
        unit.set_obstacle(cost.obstacle_pos, cost.obstacle_vel)
        count = len(terms)
        repeated = type(rollout)(rollout.states.expand(count, *rollout.states.batch_size[1:]).contiguous(),
                                 rollout.contact_forces.expand(count, -1, -1, -1).contiguous())  # fmt: skip
        values = unit(repeated, controls.expand(count, -1, -1, -1).contiguous()).sum(-1)[:, 0]  # (I,)
        weights = cost.weight_row[0]
        return {term: float(w * v) for term, w, v in zip(terms, weights.tolist(), values.tolist(), strict=True)
                if w > 0}  # fmt: skip

    def _planner_scalars(self, preference: float, true: int) -> dict[str, float]:
        """Belief ``q(factor = true)`` and plan posterior ``q(a)`` of trial 0's planner under the BT goal's
        preferences; recomputed only after a planner tick (they change at ticks only)."""
        loop = self.episodes.loop
        if self._planner_cache is not None and self._planner_cache[0] == (id(loop), loop.ticks):
            return self._planner_cache[1]
        selector = loop.selectors[0]
        scalars = {f"belief/{factor}": float(selector.belief[f, true]) for f, factor in
                   enumerate(selector.symbolic.factors)}  # fmt: skip
        preferences = {name: {value: preference} for name, value in loop.goal.items()}
        C = selector.symbolic.preference_vector(preferences)
        posterior, _ = selector.symbolic.model.infer_policies(selector.belief.unsqueeze(0), C, modalities=C.sum(-1) > 0)
        for action, probability in zip(selector.symbolic.actions, posterior[0].tolist(), strict=False):
            scalars[f"posterior/{action.name}"] = probability
        self._planner_cache = ((id(loop), loop.ticks), scalars)
        return scalars

    def _snapshot(self, rollouts: int) -> Snapshot:
        from aiflow.bt.adaptive import GOAL_PREFERENCE
        from aiflow.bt.templates import TRUE

        episodes, controller, loop = self.episodes, self.controller, self.episodes.loop
        state = episodes.state[0]
        scalars: dict[str, float] = {}
        modes = list(controller.mode_names)
        if controller.info and self.controls is not None and "mode_share" in controller.info:
            frame = self._rollout_frame(rollouts, slice(0, controller.batch), state)
            frame["plan"] = integrate_plan(state["robot_pos"].numpy(), controller.blend[0].numpy(), self.dt)
            info = controller.info
            share = info["mode_share"][0]
            for n, mode in enumerate(modes):
                scalars[f"eta/{mode}"], scalars[f"beta/{mode}"] = float(info["eta"][n]), float(info["beta"][n])
                scalars[f"share/{mode}"] = float(share[n])
            scalars["eta"], scalars["beta"] = float(info["global_eta"][0]), float(info["global_beta"][0])
            dominant = int(share.argmax())
            best = int(info["costs"][dominant].argmin())
            rollout = controller.model.last_rollout
            one = type(rollout)(rollout.states[dominant : dominant + 1, best : best + 1],
                                rollout.contact_forces[dominant : dominant + 1, best : best + 1])  # fmt: skip
            controls = self.controls[dominant : dominant + 1, best : best + 1]
            for term, value in self._term_costs(modes[dominant], one, controls).items():
                scalars[f"cost/{term}"] = value
        else:
            frame = self._empty_frame(state)
        scalars.update(self._planner_scalars(GOAL_PREFERENCE, TRUE))
        status = loop.statuses[0].name.lower()
        if episodes.finished:
            status = "goal reached" if bool(episodes.reached_at[0] >= 0) else "time is up"
        return Snapshot(episodes.steps, episodes.steps * self.dt, self._pose(state, "robot"),
                        self._pose(state, "object"), scalars=scalars, modes=modes,
                        obstacle=episodes.obstacle_pos[0].numpy().copy(), status=status, **frame)  # fmt: skip


# ---------------------------------------------------------------------------------------------------- 3-D tasks
def world_frame(controller, controls, rollouts: int, points: torch.Tensor, start: torch.Tensor, rows: slice):
    """Drawn samples of the problems ``rows`` of a 3-D task's last iteration: ``points`` ``(B, K, T, 3)`` the
    traced point in every rollout, ``start`` ``(3,)`` where it is now. Returns the frame fields of
    :class:`Snapshot` with 3-D paths (``rollouts`` ``(S, T + 1, 3)``, weights, modes) and ``plan`` ``(T + 1, 3)``,
    the zero-noise sample's path (the warm-started plan ``U`` the iteration refined) of the heaviest problem."""
    weights = controller.info["weights"][rows].float().nan_to_num(0.0)  # (N, K)
    index = select_samples(weights, rollouts)  # (N, S)
    points = points[rows]
    picked = torch.gather(points, 1, index[:, :, None, None].expand(-1, -1, *points.shape[2:]))
    first = start.reshape(1, 1, 1, 3).expand(picked.shape[0], picked.shape[1], 1, 3)
    paths = torch.cat([first, picked], dim=2)
    heaviest = weights.max(dim=1, keepdim=True).values.clamp_min(1e-30)
    drawn = torch.gather(weights, 1, index) / heaviest
    best = int(weights.max(dim=1).values.argmax())
    plan = torch.cat([start.reshape(1, 3), points[best, 0]]) if controller.zero_noise_sample else paths[best, 0]
    modes = torch.arange(paths.shape[0])[:, None].expand_as(index)
    return {"rollouts": paths.reshape(-1, *paths.shape[2:]).numpy(), "rollout_weights": drawn.reshape(-1).numpy(),
            "rollout_modes": modes.reshape(-1).numpy(), "plan": plan.numpy(),
            "best_object": plan[:1].numpy()}  # fmt: skip


def empty_world_frame(start: torch.Tensor) -> dict[str, np.ndarray]:
    """The frame fields before the first control step (no rollouts, the plan a point)."""
    here = start.reshape(1, 3).numpy()
    return {"rollouts": np.zeros((0, 1, 3)), "rollout_weights": np.zeros(0), "rollout_modes": np.zeros(0, int),
            "best_object": here, "plan": here}  # fmt: skip


def best_terms(controller, controls: torch.Tensor, row: int = 0) -> dict[str, float]:
    """``cost/<term>``: the weighted running cost terms of problem ``row``'s cheapest sample, summed over the
    horizon (a cost with the ``term_values`` / ``log_weights`` interface of
    :class:`~aiflow.mppi.costs.WeightedCost`)."""
    info, cost = controller.info, controller.model.cost
    best = int(info["costs"][row].argmin())
    rollout = controller.model.last_rollout
    one = type(rollout)(rollout.states[row : row + 1, best : best + 1],
                        rollout.contact_forces[row : row + 1, best : best + 1])  # fmt: skip
    terms = cost.term_values(one, controls[row : row + 1, best : best + 1]).sum(2)[0, 0]  # (I,)
    weights = cost.log_weights.exp()
    weighted = terms * (weights[row] if weights.ndim == 2 else weights)
    return {f"cost/{name}": value for name, value in zip(cost.names, weighted.tolist(), strict=True)}


def mppi_world_frame(controller, controls, rollouts: int, points, start: torch.Tensor) -> tuple[dict, dict[str, float]]:
    """The 3-D frame and the scalars of an MPPI controller's last iteration (problem 0): ``points(states)`` maps the
    last rollout's states to the drawn points ``(1, K, T, 3)``, ``start`` ``(3,)`` is where the paths begin; before
    the first iteration (or without recorded controls) an empty frame at ``start`` and no scalars."""
    if not controller.info or controls is None:
        return empty_world_frame(start), {}
    drawn = points(controller.model.last_rollout.states)
    frame = world_frame(controller, controls, rollouts, drawn, start, slice(0, 1))
    info = controller.info
    scalars = {"eta": float(info["eta"][0]), "beta": float(info["beta"][0]), **best_terms(controller, controls)}
    return frame, scalars


class CartPoleView(TaskView):
    """``cartpole-swingup``: trial ``index=0`` of the config's seed, the Newton world of the loaded
    ``cartpole.urdf`` drawn from its model's shapes; sliders for the config's cost weights (:data:`WEIGHTS`, the
    residuals rebuilt by the task's ``residuals(config)``: running and terminal weights), ``noise_scale`` and
    ``eta_fraction`` (eta bounds ``(f K, 2 f K)`` as the task builds them); the sampled paths are those of the
    tip of pole 2."""

    name = "cartpole-swingup"
    WEIGHTS = ("upright_weight", "cart_weight", "cart_terminal_weight", "cart_speed_weight",
               "cart_speed_terminal_weight", "speed_terminal_weight")  # fmt: skip
    TIP = ("pole2", (0.0, 0.0, 1.0))

    def __init__(self, config: Any):
        from tasks import cartpole_swingup
        from tasks._view.world import WorldScene, model_shapes

        self.module = cartpole_swingup
        fraction = float(config.eta_fraction)
        parameters = [weight_parameter(name, float(getattr(config, name))) for name in self.WEIGHTS]
        parameters += [Parameter("noise_scale", "exploration", 1.0, 0.1, 3.0, 0.01),
                       Parameter("eta_fraction", "exploration", fraction, min(0.005, fraction), max(0.5, fraction),
                                 0.005)]  # fmt: skip
        super().__init__(config, parameters)
        real = self.episodes.real
        self.tip = real.body_index(self.TIP[0])
        self.scene = WorldScene(tuple(model_shapes(real.model)), len(real.body_names), look_at=(0.0, 0.0, 0.6),
                                camera=(7.5, 0.0, 1.8), path="tip of pole 2")  # fmt: skip

    @property
    def controller(self):
        """The trial's :class:`~aiflow.mppi.MPPI`."""
        return self.episodes.controller

    def _build(self):
        episode = self.module.Swingup(self.config, 0)
        episode.controller.record = False
        return episode

    def _apply(self, names: set[str]) -> None:
        if names & set(self.WEIGHTS):
            config = dataclasses.replace(self.config, **{name: self.values[name] for name in self.WEIGHTS})
            residuals = self.module.residuals(config)
            cost = self.controller.model.cost
            cost.set_weights(torch.tensor([max(r.weight, 1e-6) for r in residuals]).log())
            cost.set_terminal_weights([r.terminal_weight for r in residuals])
        if names & {"noise_scale", "eta_fraction"}:
            controller = self.controller
            controller.sampler.set_noise_sigma(
                torch.tensor(float(self.config.noise_sigma)) * self.values["noise_scale"]
            )
            k, fraction = controller.num_samples, self.values["eta_fraction"]
            controller.eta_bounds = (max(1.0, fraction * k), max(1.0, 2 * fraction * k))

    def _exploration_values(self) -> dict[str, Any]:
        return {"noise_sigma": float(self.config.noise_sigma) * self.values["noise_scale"],
                "eta_fraction": self.values["eta_fraction"]}  # fmt: skip

    def _weight_values(self) -> dict[str, Any]:
        return {name: self.values[name] for name in self.WEIGHTS}

    def _snapshot(self, rollouts: int) -> Snapshot:
        from tasks._view.world import body_point, poses

        episode, controller = self.episodes, self.controller
        state = episode.real.state
        body, offset = self.tip, self.TIP[1]
        tip = body_point(state["body_pos"], state["body_quat"], body, offset)

        def tips(r):
            return body_point(r["body_pos"], r["body_quat"], body, offset)  # (1, K, T, 3)

        frame, scalars = mppi_world_frame(controller, self.controls, rollouts, tips, tip)
        held = f"upright for {episode.held * self.dt:.2f} s"
        status = "held: success" if episode.success_time is not None else ("time is up" if episode.finished else held)
        return Snapshot(episode.steps, episode.steps * self.dt, None, None, scalars=scalars, modes=["mppi"],
                        status=status, bodies=poses(state["body_pos"], state["body_quat"]), **frame)  # fmt: skip


class QuadrupedView(CartPoleView):
    """``quadruped-standup``: trial ``index=0`` of the config's seed, the Newton world of the loaded
    ``quadruped.urdf`` (and its ground) drawn from its model's shapes; sliders for the config's cost weights
    (:data:`WEIGHTS`, the residuals rebuilt by the task's ``residuals(config)``), ``noise_scale`` and
    ``eta_fraction``; the sampled paths are those of the base."""

    name = "quadruped-standup"
    WEIGHTS = ("height_weight", "upright_weight", "twist_weight", "pose_weight")

    def __init__(self, config: Any):
        from tasks import quadruped_standup
        from tasks._view.world import WorldScene, model_shapes

        self.module = quadruped_standup
        fraction = float(config.eta_fraction)
        parameters = [weight_parameter(name, float(getattr(config, name))) for name in self.WEIGHTS]
        parameters += [Parameter("noise_scale", "exploration", 1.0, 0.1, 3.0, 0.01),
                       Parameter("eta_fraction", "exploration", fraction, min(0.005, fraction), max(0.5, fraction),
                                 0.005)]  # fmt: skip
        TaskView.__init__(self, config, parameters)
        real = self.episodes.real
        self.tip = real.body_index("base")
        self.scene = WorldScene(tuple(model_shapes(real.model)), len(real.body_names), look_at=(0.0, 0.0, 0.2),
                                camera=(2.0, -2.0, 1.2), path="base")  # fmt: skip

    def _build(self):
        episode = self.module.Standup(self.config, 0)
        episode.controller.record = False
        return episode

    def _snapshot(self, rollouts: int) -> Snapshot:
        from tasks._view.world import body_point, poses

        episode, controller = self.episodes, self.controller
        state = episode.real.state
        base = body_point(state["body_pos"], state["body_quat"], self.tip)

        def bases(r):
            return body_point(r["body_pos"], r["body_quat"], self.tip)  # (1, K, T, 3)

        frame, scalars = mppi_world_frame(controller, self.controls, rollouts, bases, base)
        if episode.success_time is not None:
            status = "stood: success"
        elif episode.diverged:
            status = "the robot's state became non-finite"
        else:
            status = "time is up" if episode.finished else f"standing for {episode.held * self.dt:.2f} s"
        return Snapshot(episode.steps, episode.steps * self.dt, None, None, scalars=scalars, modes=["mppi"],
                        status=status, bodies=poses(state["body_pos"], state["body_quat"]), **frame)  # fmt: skip


class ArmPushView(TaskView):
    """``arm-push``: one push of the square box to the first goal of the ``single`` case (``SINGLE_GOALS[0]``),
    the Newton worlds drawn from their models' shapes (the Panda's links, the box, the table) with the goal as a
    translucent box; sliders for the six thesis weights (``w_t`` .. ``w_ee_h``, saved as ``weights=``), the noise
    scale and the eta bounds (``eta_min``, ``eta_max``: counts, as the task has them); the sampled paths are
    those of the stick's tip (``ee_pos``)."""

    name = "arm-push"

    def __init__(self, config: Any):
        from tasks import arm_push
        from tasks._newton_arm import THESIS_PUSH_WEIGHTS
        from tasks._view.world import Shape, WorldScene, arm_world_shapes

        self.module = arm_push
        given = dict(zip(arm_push.WEIGHT_NAMES, config.weights, strict=True)) if config.weights else {}
        weights = {**THESIS_PUSH_WEIGHTS, **given}
        parameters = [weight_parameter(name, float(weights[name])) for name in arm_push.WEIGHT_NAMES]
        top = max(50.0, float(config.eta_max))
        parameters += [Parameter("noise_scale", "exploration", 1.0, 0.1, 3.0, 0.01),
                       Parameter("eta_min", "exploration", float(config.eta_min), 1.0, top, 0.5),
                       Parameter("eta_max", "exploration", float(config.eta_max), 1.0, top, 0.5)]  # fmt: skip
        super().__init__(config, parameters)
        shapes, bodies = arm_world_shapes(self.episodes.real)
        obj = self.episodes.obj
        half = arm_push._half_extents(obj)
        gx, gy, gyaw = (float(v) for v in arm_push.SINGLE_GOALS[0])
        top_z = arm_push.TABLE.position[2] + arm_push.TABLE.half_extents[2]
        goal = Shape("box", half, -1, (gx, gy, top_z + half[2]), (math.cos(gyaw / 2), 0.0, 0.0, math.sin(gyaw / 2)),
                     (40, 190, 70), 0.4)  # fmt: skip
        self.scene = WorldScene(tuple(shapes), bodies, look_at=(0.45, 0.0, 0.1), camera=(1.6, -1.1, 1.0),
                                markers=(goal,), path="stick tip")  # fmt: skip

    @property
    def controller(self):
        """The push's :class:`~aiflow.mppi.MPPI`."""
        return self.episodes.controller

    def _build(self):
        module, config = self.module, self.config
        obj, _ = module.OBJECTS["cube"]
        goals = torch.tensor(module.SINGLE_GOALS[:1]).float()
        tolerances = (config.position_tolerance, config.orientation_tolerance)
        return module.Pushes(obj, 1, goals, config, tolerances, config.max_time_s, config.seed)

    def _apply(self, names: set[str]) -> None:
        if names & set(self.module.WEIGHT_NAMES):
            weights = [self.values[name] for name in self.module.WEIGHT_NAMES]
            cost = self.controller.model.cost
            log_weights = cost.log_weights.detach().clone()  # the thesis terms first, then the task's own
            log_weights[..., : len(weights)] = torch.tensor(weights).clamp_min(1e-6).log()
            cost.set_weights(log_weights)
        if names & {"noise_scale", "eta_min", "eta_max"}:
            controller = self.controller
            controller.sampler.set_noise_sigma(torch.full((7,), float(self.config.noise_sigma)) *
                                               self.values["noise_scale"])  # fmt: skip
            low, high = sorted((self.values["eta_min"], self.values["eta_max"]))
            samples = controller.num_samples
            controller.eta_bounds = (min(low, samples), min(high, samples))

    def _exploration_values(self) -> dict[str, Any]:
        low, high = sorted((self.values["eta_min"], self.values["eta_max"]))
        return {"noise_sigma": float(self.config.noise_sigma) * self.values["noise_scale"], "eta_min": low,
                "eta_max": high}  # fmt: skip

    def _weight_values(self) -> dict[str, Any]:
        return {"cases": "single", "weights": tuple(self.values[name] for name in self.module.WEIGHT_NAMES)}

    def _snapshot(self, rollouts: int) -> Snapshot:
        from tasks._view.world import arm_world_poses

        episode, controller = self.episodes, self.controller
        tip = episode.state["ee_pos"].reshape(-1, 3)[0]  # batch () before the first step, (1,) after
        frame, scalars = mppi_world_frame(controller, self.controls, rollouts, lambda r: r["ee_pos"], tip)
        status = "goal reached" if bool(episode.done[0]) else ("time is up" if episode.finished else "running")
        return Snapshot(episode.steps, episode.steps * self.dt, None, None, scalars=scalars, modes=["mppi"],
                        status=status, bodies=arm_world_poses(episode.real), **frame)  # fmt: skip


class StackingView(TaskView):
    """``stacking``: one episode of the first case of ``config.case`` (``case=shelf``: the multimodal grasp, two
    M3P2I slots), the Panda with its gripper, cube A, cube B, the table (and the shelf) drawn from their Newton
    models with the target pose as a translucent cube; sliders for the weights of
    :data:`aiflow.mppi.costs.stacking.STACKING_WEIGHTS` (every skill's cost rebuilt with them, saved as
    ``weights=``), the noise scale (of ``joint_sigma`` and ``finger_sigma``) and the per-mode eta bounds (counts of
    samples, ``eta_bounds``);
    the status line names the planner's current action (and its alternatives), the plots add the mode shares
    (each slot labelled by the skill it runs); the sampled paths are the hand's (``ee_pos``) per slot."""

    name = "stacking"

    def __init__(self, config: Any):
        from aiflow.mppi.costs.stacking import STACKING_WEIGHTS
        from tasks import _stacking
        from tasks._view.world import Shape, WorldScene, arm_world_shapes

        self.module = _stacking
        self.case = _stacking.CASES[next(iter(_stacking.CASES)) if config.case == "all" else config.case.split(",")[0]]
        weights = {**STACKING_WEIGHTS, **config.weights}
        self.weight_names = tuple(STACKING_WEIGHTS)
        low, high = (float(v) for v in config.eta_bounds)
        parameters = [weight_parameter(name, float(weights[name])) for name in self.weight_names]
        parameters += [
            Parameter("noise_scale", "exploration", 1.0, 0.1, 3.0, 0.01),
            Parameter("eta_min", "exploration", low, 1.0, max(100.0, high), 1.0),
            Parameter("eta_max", "exploration", high, 1.0, max(100.0, high), 1.0),
        ]
        if self.case.multimodal:
            self.skills = tuple(t.name for t in _stacking.templates(True))  # the page plots the mode shares
        super().__init__(config, parameters)
        shapes, bodies = arm_world_shapes(self.episodes.real)
        half = _stacking.HALF
        x, y, z, qx, qy, qz, qw = _stacking.TARGET
        target = Shape("box", (half, half, half), -1, (x, y, z), (qw, qx, qy, qz), (40, 190, 70), 0.35)
        self.scene = WorldScene(tuple(shapes), bodies, look_at=(0.5, 0.0, 0.15), camera=(1.6, -1.2, 1.0),
                                markers=(target,), path="hand")  # fmt: skip

    @property
    def controller(self):
        """The episode's :class:`~aiflow.mppi.M3P2I` (inside the slot loop)."""
        return self.episodes.loop.controller

    def _build(self):
        config = dataclasses.replace(self.config, trials=1)
        episodes = self.module.Episodes(config, self.case, 1)
        self.columns = episodes.real.contact_group_indices(("robot", "object"))
        return episodes

    def _apply(self, names: set[str]) -> None:
        if names & set(self.weight_names):
            weights = {name: self.values[name] for name in self.weight_names}
            fresh = self.module.skill_costs(*self.columns, weights)
            for slot in self.episodes.loop.slots:
                for cost, skill in zip(slot.costs, self.episodes.loop.skill_names, strict=True):
                    cost.set_weights(fresh[skill].log_weights.detach())
        if names & {"noise_scale", "eta_min", "eta_max"}:
            from tasks._newton_arm import effective_sample_bounds

            controller, scale = self.controller, self.values["noise_scale"]
            sigma = torch.tensor([self.config.joint_sigma] * 7 + [self.config.finger_sigma]) * scale
            controller.sampler.set_noise_sigma(sigma)
            controller.eta_bounds = effective_sample_bounds(self.eta_counts(), controller.num_samples)

    def eta_counts(self) -> tuple[float, float]:
        """The per-mode eta bounds ``(low, high)``, counts of samples (the sliders may cross)."""
        a, b = self.values["eta_min"], self.values["eta_max"]
        return min(a, b), max(a, b)

    def _exploration_values(self) -> dict[str, Any]:
        scale = self.values["noise_scale"]
        return {
            "joint_sigma": float(self.config.joint_sigma) * scale,
            "finger_sigma": float(self.config.finger_sigma) * scale,
            "eta_bounds": self.eta_counts(),
        }

    def _weight_values(self) -> dict[str, Any]:
        return {"case": self.case.name, "weights": {name: self.values[name] for name in self.weight_names}}

    def _snapshot(self, rollouts: int) -> Snapshot:
        from tasks._view.world import arm_world_poses

        episodes, controller, loop = self.episodes, self.controller, self.episodes.loop
        hand = episodes.state["ee_pos"][0]
        scalars: dict[str, float] = {}
        alternatives = list(loop.alternatives[0]) if loop.alternatives else []
        slots = len(loop.slots)
        modes = [alternatives[j] if j < len(alternatives) else f"slot{j}" for j in range(slots)]
        if controller.info and self.controls is not None and "mode_share" in controller.info:
            points = controller.model.last_rollout.states["ee_pos"]  # (N, K, T, 3)
            frame = world_frame(controller, self.controls, rollouts, points, hand, slice(0, controller.batch))
            info = controller.info
            share = info["mode_share"][0]
            for n, mode in enumerate(modes[: share.numel()]):
                scalars[f"eta/{mode}"], scalars[f"beta/{mode}"] = float(info["eta"][n]), float(info["beta"][n])
                scalars[f"share/{mode}"] = float(share[n])
            scalars["eta"], scalars["beta"] = float(info["global_eta"][0]), float(info["global_beta"][0])
            dominant = int(share.argmax())
            slot = loop.slots[dominant]
            skill = slot.costs[int(slot.skill[0])]
            best = int(info["costs"][dominant].argmin())
            rollout = controller.model.last_rollout
            one = type(rollout)(rollout.states[dominant : dominant + 1, best : best + 1],
                                rollout.contact_forces[dominant : dominant + 1, best : best + 1])  # fmt: skip
            terms = skill.term_values(one, self.controls[dominant : dominant + 1, best : best + 1]).sum(2)[0, 0]
            for name, value in zip(skill.names, (terms * skill.log_weights.exp()).tolist(), strict=True):
                scalars[f"cost/{name}"] = value
        else:
            frame = empty_world_frame(hand)
        action = alternatives[0] if alternatives else "none"
        status = f"action {action}" + (f" (alternatives: {', '.join(alternatives)})" if len(alternatives) > 1 else "")
        if episodes.finished:
            status = "cube placed" if bool(episodes.done_at[0] >= 0) else "time is up"
        return Snapshot(episodes.steps, episodes.steps * self.dt, None, None, scalars=scalars, modes=modes,
                        status=status, bodies=arm_world_poses(episodes.real), **frame)  # fmt: skip


class WholeBodyPickView(TaskView):
    """``whole-body-pick``: run 0 of the config's seed, the mobile Panda, the table and the cube drawn from their
    Newton models with the goal as a translucent sphere; sliders for the four thesis weights (``w_t``, ``w_Op``,
    ``w_ee``, ``w_c``, the config's fields) and the noise scale (of the ten base and arm velocities; the fingers
    follow the grasp rule); the sampled paths are the hand's (``ee_pos``)."""

    name = "whole-body-pick"
    WEIGHTS = ("w_t", "w_Op", "w_ee", "w_c")

    def __init__(self, config: Any):
        from tasks import whole_body_pick
        from tasks._view.world import Shape, WorldScene, arm_world_shapes

        self.module = whole_body_pick
        parameters = [weight_parameter(name, float(getattr(config, name))) for name in self.WEIGHTS]
        parameters.append(Parameter("noise_scale", "exploration", 1.0, 0.1, 3.0, 0.01))
        super().__init__(config, parameters)
        shapes, bodies = arm_world_shapes(self.episodes.real)
        radius = float(config.goal_tolerance)
        goal = Shape("sphere", (radius, radius, radius), -1, tuple(float(v) for v in whole_body_pick.GOAL),
                     colour=(40, 190, 70), opacity=0.4)  # fmt: skip
        self.scene = WorldScene(tuple(shapes), bodies, look_at=(0.0, -1.1, 0.3), camera=(2.6, -0.6, 1.9),
                                markers=(goal,), path="hand")  # fmt: skip

    @property
    def controller(self):
        """The run's :class:`~aiflow.mppi.MPPI`."""
        return self.episodes.controller

    def _build(self):
        from physics.newton import NewtonWorlds

        module, config = self.module, self.config
        planner = NewtonWorlds.threaded(config.num_samples, module.scene(config), module.PLANNER_RANDOMISATION,
                                        seed=config.seed, threads=config.rollout_threads)  # fmt: skip
        return module.Pick(planner, NewtonWorlds(1, module.scene(config)), config, config.seed * 1000)

    def _apply(self, names: set[str]) -> None:
        if names & set(self.WEIGHTS):  # the cost's terms in pick_cost's order: w_t, w_Op, w_ee, w_c
            weights = torch.tensor([self.values[name] for name in self.WEIGHTS])
            self.controller.model.cost.set_weights(weights.clamp_min(1e-6).log())
        if "noise_scale" in names:
            sigma = self.module.noise_sigma(self.config)
            sigma[:10] *= self.values["noise_scale"]  # as the task: the fingers are not planned
            self.controller.sampler.set_noise_sigma(sigma)

    def _exploration_values(self) -> dict[str, Any]:
        scale, config = self.values["noise_scale"], self.config
        return {"noise_sigma_base": float(config.noise_sigma_base) * scale,
                "noise_sigma_arm": float(config.noise_sigma_arm) * scale}  # fmt: skip

    def _weight_values(self) -> dict[str, Any]:
        return {name: self.values[name] for name in self.WEIGHTS}

    def _snapshot(self, rollouts: int) -> Snapshot:
        from tasks._view.world import arm_world_poses

        episode, controller = self.episodes, self.controller
        hand = episode.state["ee_pos"].reshape(-1, 3)[0]
        frame, scalars = mppi_world_frame(controller, self.controls, rollouts, lambda r: r["ee_pos"], hand)
        if episode.delivered_at is not None:
            status = "cube delivered"
        elif episode.finished:
            status = "time is up"
        else:
            status = "carrying the cube" if episode.grasped_at is not None else "reaching for the cube"
        return Snapshot(episode.steps, episode.steps * self.dt, None, None, scalars=scalars, modes=["mppi"],
                        status=status, bodies=arm_world_poses(episode.real), **frame)  # fmt: skip


def turn_parameters(config: Any) -> list[Parameter]:
    """``push-pull``'s sliders ``turn_rate`` (rad/s, in [0, max(2, 4 x the config's)], 0: no turn term) and
    ``turn_distance`` (m, from just above the position tolerance to max(4, 2 x the config's))."""
    rate, distance, tolerance = float(config.turn_rate), float(config.turn_distance), float(config.tolerance)
    top = max(2.0, 4 * rate)
    low, high = min(tolerance + 0.05, distance), max(4.0, 2 * distance)
    return [Parameter("turn_rate", "weights", rate, 0.0, top, top / 200),
            Parameter("turn_distance", "weights", distance, low, high, 0.05)]  # fmt: skip


def exploration_parameters(config: Any) -> list[Parameter]:
    """Sliders ``noise_scale`` (x ``config.noise_sigma``, in [0.1, 3]) and ``eta_min_fraction`` /
    ``eta_max_fraction`` (in [0.005, 0.5], at least the config's values)."""
    fractions = [float(config.eta_min_fraction), float(config.eta_max_fraction)]
    top = max(0.5, *fractions)
    return [
        Parameter("noise_scale", "exploration", 1.0, 0.1, 3.0, 0.01),
        Parameter("eta_min_fraction", "exploration", fractions[0], min(0.005, fractions[0]), top, 0.005),
        Parameter("eta_max_fraction", "exploration", fractions[1], min(0.005, fractions[1]), top, 0.005),
    ]


VIEWS = {
    "omni-push": OmniPushView,
    "push-pull": PushPullView,
    "cartpole-swingup": CartPoleView,
    "quadruped-standup": QuadrupedView,
    "arm-push": ArmPushView,
    "stacking": StackingView,
    "whole-body-pick": WholeBodyPickView,
}


def for_task(module: Any, config: Any) -> TaskView:
    """The adapter of task ``module`` (by its ``NAME``) for ``config``; raises ``ValueError`` naming the tasks the
    view supports."""
    name = getattr(module, "NAME", module)
    if name not in VIEWS:
        raise ValueError(f"task: the live view supports {', '.join(VIEWS)}, not {name!r}")
    return VIEWS[name](config)


__all__ = ["Scene", "Snapshot", "TaskView", "OmniPushView", "PushPullView", "CartPoleView", "ArmPushView",
           "StackingView", "for_task", "select_samples", "world_frame", "empty_world_frame", "best_terms",
           "integrate_plan", "exploration_parameters", "turn_parameters"]  # fmt: skip
