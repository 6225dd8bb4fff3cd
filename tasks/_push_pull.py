"""Scene, skills and batched closed loop of the ``push-pull`` task (thesis ch. 7; Zhang et al., RA-L 2024).

An omnidirectional disc robot moves a square box to a goal in a walled arena with two static circular obstacles
and one dynamic obstacle (a disc crossing the arena at constant speed, bouncing off the walls; the costs predict
it with constant velocity over the horizon; it is not a physical body of the simulated worlds, its hits are
counted). Far from the goal the Active Inference planner returns ``push`` (postcondition ``isAt(goal)``) and
``pull`` (postcondition ``isNear(goal)``) as alternatives, near it ``push`` and ``place`` (a placing push that
needs ``isNear(goal)``): a pull that cannot finish at the goal pose is no alternative there (:func:`registry`).
``pull`` switches suction on in its worlds, and in the real world while it holds most of the global weight.

All trials of a case run as one batch: one M3P2I problem per (mode, trial), ``N * E * K`` randomised planner
worlds (mass and frictions +-30 %) in one rollout call per control step, and ``E`` nominal real worlds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from aiflow.bt import ActionTemplate
from aiflow.mppi.costs.push_pull import PULL_WEIGHTS, PUSH_WEIGHTS, TERMS, CostToGo, PushPullCost
from aiflow.mppi.m3p2i import M3P2I
from aiflow.tamp import PlannerControllerLoop, Skill, SkillRegistry

HALF = 1.5  # arena interior [-1.5, 1.5]^2
WALLS = [[0.0, HALF + 0.05, 0.0, HALF + 0.1, 0.05], [0.0, -HALF - 0.05, 0.0, HALF + 0.1, 0.05],
         [HALF + 0.05, 0.0, 0.0, 0.05, HALF + 0.1], [-HALF - 0.05, 0.0, 0.0, 0.05, HALF + 0.1]]  # fmt: skip
CIRCLES = [[-0.6, 0.75, 0.18], [0.65, -0.6, 0.18]]
ROBOT_RADIUS, OBJECT_HALF, OBSTACLE_RADIUS = 0.25, 0.2, 0.15
AT_GOAL = "isAt(goal)"
NEAR_GOAL = "isNear(goal)"
#: the skills of each skill set: the transport skills, and ``place`` wherever pull is one (a pull cannot finish at
#: the goal pose: alone it stalls near the goal, beside push a disturbed box pulled along the top wall stalled
#: 0.2-0.4 m short and its cost-to-go kept push out of the blend)
SKILL_SETS = {"push": ("push",), "pull": ("pull", "place"), "multimodal": ("push", "pull", "place")}
TRANSPORT = ("push", "pull")


@dataclass(frozen=True)
class Configuration:
    """Nominal object start ``[x, y, yaw]`` with uniform jitter, robot start region (centre and half width),
    goal pose."""

    name: str
    object_start: tuple[float, float, float]
    object_jitter: tuple[float, float, float]
    robot_centre: tuple[float, float]
    robot_jitter: float
    goal: tuple[float, float, float]
    disturbed_object: tuple[float, float, float]


CONFIGURATIONS = {
    "middle-corner": Configuration(
        "middle-corner", (0.0, 0.0, 0.0), (0.1, 0.1, 0.3), (-0.8, -0.3), 0.2, (1.0, 1.0, 0.0), (-0.3, 0.0, 0.3)
    ),
    "corner-corner": Configuration(
        "corner-corner",
        (-1.22, -1.22, 0.0),
        (0.03, 0.03, 0.2),
        (-0.4, -0.9),
        0.15,
        (1.0, 1.0, 0.0),
        (-1.22, 1.22, 0.0),
    ),  # fmt: skip
}


def start_states(configuration: Configuration, trials: int, generator: torch.Generator) -> TensorDict:
    """Randomised start states ``(E,)``: object pose jitter and robot position in its start region."""
    u = 2 * torch.rand(trials, 5, generator=generator) - 1
    obj = torch.tensor(configuration.object_start) + u[:, :3] * torch.tensor(configuration.object_jitter)
    robot = torch.tensor(configuration.robot_centre) + u[:, 3:] * configuration.robot_jitter
    return TensorDict(
        {"robot_pos": robot, "robot_yaw": torch.zeros(trials, 1), "object_pos": obj[:, :2],
         "object_yaw": obj[:, 2:]},
        batch_size=(trials,),
    )  # fmt: skip


def dynamic_obstacles(trials: int, generator: torch.Generator, speed: float = 0.2):
    """Start positions and velocities ``(E, 2)``: crossing the arena's middle band in a random direction."""
    u = torch.rand(trials, 3, generator=generator)
    position = torch.stack([2.4 * u[:, 0] - 1.2, 1.2 * u[:, 1] - 0.6], -1)
    angle = 2 * math.pi * u[:, 2]
    return position, speed * torch.stack([angle.cos(), angle.sin()], -1)


def advance_obstacles(position: torch.Tensor, velocity: torch.Tensor, dt: float):
    """Constant velocity with specular bounces off the arena walls."""
    position = position + dt * velocity
    limit = HALF - OBSTACLE_RADIUS
    outside = position.abs() > limit
    velocity = torch.where(outside, -velocity, velocity)
    position = position.clamp(-limit, limit)
    return position, velocity


def pose_errors(state: TensorDict, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position error ``||p_O - p_G||`` and the 4-fold symmetric orientation error ``|wrap(psi_O - psi_G)|`` (rad,
    in ``[0, pi / 4]``) ``(E,)``."""
    position = (state["object_pos"] - goal[:2]).norm(dim=-1)
    angle = state["object_yaw"][..., 0] - goal[2]
    orientation = torch.remainder(angle + math.pi / 4, math.pi / 2) - math.pi / 4
    return position, orientation.abs()


def at_pose(position: torch.Tensor, orientation: torch.Tensor, tolerance: float, ori_tolerance: float) -> torch.Tensor:
    """The goal-pose rule ``(E,) bool``: position error within ``tolerance`` (m) and orientation error within
    ``ori_tolerance`` (rad), both as :func:`pose_errors` gives them."""
    return (position <= tolerance) & (orientation <= ori_tolerance)


def symmetric_phi(orientation: torch.Tensor) -> torch.Tensor:
    """The cost's orientation error ``phi = 2 - 2 max(|cos d|, |sin d|)`` (thesis eq. 7.17 for the square box; about
    ``d^2`` for a small yaw error ``d``) of the symmetric yaw errors ``d`` ``(E,)``."""
    return 2 - 2 * torch.maximum(orientation.cos().abs(), orientation.sin().abs())


class NearGoal:
    """The observation ``isNear(goal)`` with hysteresis ``(E,) bool``: a box enters it within ``enter`` (m) of the
    goal position and leaves it only beyond ``leave`` >= ``enter``::

        near_t = d_t <= leave   if near_{t-1}   else   d_t <= enter

    (``d_t`` the position error of :func:`pose_errors` at planner tick t; the first call, and a call with another
    batch, has no previous value: ``d <= enter``). ``leave = enter`` is the memoryless rule. Memoryless, the
    pull-only set lost 3 of 20 middle-corner trials at seed 0: place pushed the box out beyond 0.5 m while it
    drove round the box, pull took it back in, and the hand-over went back and forth until the time-out."""

    def __init__(self, enter: float, leave: float):
        if not enter > 0:
            raise ValueError(f"enter: expected > 0 m, got {enter!r}")
        if not leave >= enter:
            raise ValueError(f"leave: expected at least enter {enter!r} m, got {leave!r}")
        self.enter, self.leave = float(enter), float(leave)
        self.near: torch.Tensor | None = None

    def __call__(self, position: torch.Tensor) -> torch.Tensor:
        """``isNear(goal)`` ``(E,) bool`` from the position errors ``(E,)`` (m); remembers it for the next call."""
        entered = position <= self.enter
        if self.near is None or self.near.shape != position.shape:
            near = entered
        else:
            near = torch.where(self.near, position <= self.leave, entered)
        self.near = near
        return near


def hands_over_to_place(skill: str, names) -> bool:
    """Whether ``skill`` in the skill set ``names`` carries the box only to where ``place`` takes it over: pull
    beside place (postcondition ``isNear(goal)``)."""
    return skill == "pull" and "place" in names


def counts_the_turn(skill: str, names) -> bool:
    """Whether ``skill``'s cost-to-go in the skill set ``names`` has the turn term: every skill whose postcondition
    is the goal pose; not a pull that hands over to place (:func:`hands_over_to_place`; counted there, the yaw
    stalled the pull 0.4-0.6 m from the goal, outside place's precondition)."""
    return not hands_over_to_place(skill, names)


def registry(goal: tuple[float, float, float], tolerance: float, dt: float, names=("push", "pull"),
             weights: dict | None = None, margin: float = 1.0, cost_to_go: dict | None = None,
             ori_tolerance: float = math.pi / 4, near_distance: float = 0.5,
             near_leave_distance: float | None = None) -> SkillRegistry:  # fmt: skip
    """Skills ``push`` / ``pull`` / ``place``: template, cost factory, observer and behaviours.

    ``push`` and ``pull`` have the postcondition ``isAt(goal) <=> ||p_G - p_O|| <= tolerance and |wrap(psi_O -
    psi_G)| <= ori_tolerance`` (:func:`at_pose`; the default ``ori_tolerance`` pi / 4 admits every yaw) and no
    preconditions; pull switches suction on. ``place`` is the final placing push of a skill set whose transport
    cannot finish (a pull into a goal near two walls: the robot between box and goal cannot get close enough;
    in the multimodal set a disturbed box pulled along the top wall stalled 0.2-0.4 m short of the goal): it
    has the postcondition ``isAt(goal)`` and the precondition ``isNear(goal)``: ``||p_G - p_O|| <= near_distance``
    to enter it, ``||p_G - p_O|| > near_leave_distance`` (default ``near_distance``) to leave it (:class:`NearGoal`;
    the registry's observer keeps its memory), and with it in ``names`` pull's postcondition is ``isNear(goal)``.
    The planner (Algorithm 5) then chains them: far from the goal place's missing precondition makes pull the
    alternative, near it place is. ``weights``:
    ``{skill: {term: w}}`` (default ``PUSH_WEIGHTS`` for push and place, ``PULL_WEIGHTS``); ``cost_to_go``:
    ``{skill: CostToGo}`` (default: none); a pull beside place counts no turn term (:func:`counts_the_turn`), and
    its reach term (if it has one) checks the push's contact point instead of its own (``CostToGo.reach_side``): it
    must leave the box where place can push it."""
    goal_tensor = torch.tensor(goal)
    weights = weights or {"push": PUSH_WEIGHTS, "pull": PULL_WEIGHTS, "place": PUSH_WEIGHTS}
    cost_to_go = cost_to_go or {}
    near_goal = NearGoal(near_distance, near_distance if near_leave_distance is None else near_leave_distance)

    def at_goal(state: TensorDict) -> dict[str, torch.Tensor]:
        position, orientation = pose_errors(state, goal_tensor)
        observed = {AT_GOAL: at_pose(position, orientation, tolerance, ori_tolerance)}
        if "place" in names:  # the factor exists only where a skill needs it
            observed[NEAR_GOAL] = near_goal(position)
        return observed

    def cost(skill: str) -> PushPullCost:
        to_go = cost_to_go.get(skill)
        if to_go is not None and hands_over_to_place(skill, names):
            # no turn term (counts_the_turn); place's reach term on the push's contact point: the box must be left
            # where place can push it (pulled along the top wall it was left too high for any push to bring down)
            to_go = dataclasses.replace(to_go, turn_rate=0.0, reach_side=-1.0)
        return PushPullCost(goal, weights[skill], dt, margin, cost_to_go=to_go)

    skills = {
        "push": Skill(ActionTemplate("push", postconditions={AT_GOAL: True}), lambda: cost("push"), at_goal),
        "pull": Skill(ActionTemplate("pull", postconditions={NEAR_GOAL if "place" in names else AT_GOAL: True}),
                      lambda: cost("pull"), at_goal, behaviours={"suction": 1.0}),
        "place": Skill(ActionTemplate("place", preconditions={NEAR_GOAL: True}, postconditions={AT_GOAL: True}),
                       lambda: cost("place"), at_goal),
    }  # fmt: skip
    return SkillRegistry([skills[name] for name in names])


def configured_weights(config) -> dict[str, dict[str, float]]:
    """The weights of the skills ``{"push": {term: w}, "pull": {term: w}, "place": {term: w}}``:
    ``config.push_weights`` / ``config.pull_weights`` / ``config.place_weights`` (one value per term of ``TERMS``)
    where given, else ``PUSH_WEIGHTS`` / ``PULL_WEIGHTS`` / ``PUSH_WEIGHTS`` (place is a push)."""
    weights = {"push": dict(PUSH_WEIGHTS), "pull": dict(PULL_WEIGHTS), "place": dict(PUSH_WEIGHTS)}
    for skill in weights:
        values = getattr(config, f"{skill}_weights", ())
        if values:
            weights[skill] = {name: float(w) for name, w in zip(TERMS, values, strict=True)}
    return weights


def configured_cost_to_go(config) -> dict[str, CostToGo]:
    """The skills' ``CostToGo``: time weight ``config.cost_to_go_weight`` (approach faded over
    ``config.cost_to_go_fade`` before ``config.tolerance``), push reach weight ``config.reach_weight``
    (free space of the robot centre ``[-(HALF - r_R), HALF - r_R]^2``), robot speed ``config.max_speed``,
    transport speeds ``config.push_speed`` / ``config.pull_speed``, the turn term ``config.turn_rate`` /
    ``config.turn_distance`` (made while carrying with ``config.concurrent_turn``), with ``config.wall_arc`` the
    drive round the box by the side the walls leave open (``wall_bound``: the robot centre's free space
    ``[-(HALF - r_R), HALF - r_R]^2``); pull has the reach weight
    ``config.pull_reach_weight`` (beside place, every skill set here, on place's contact point) and the soft speed
    limit ``config.pull_speed`` with weight ``config.pull_speed_weight`` within ``config.pull_speed_distance`` of
    the box. Place is a push: its ``CostToGo`` is push's."""
    contact = ROBOT_RADIUS + OBJECT_HALF
    common = dict(time_weight=config.cost_to_go_weight, turn_rate=config.turn_rate,
                  turn_distance=config.turn_distance, concurrent_turn=getattr(config, "concurrent_turn", True),
                  robot_speed=config.max_speed, contact=contact,
                  tolerance=config.tolerance, fade=config.cost_to_go_fade,
                  bound=HALF - ROBOT_RADIUS - config.reach_clearance,
                  wall_bound=HALF - ROBOT_RADIUS if config.wall_arc else math.inf)  # fmt: skip
    push = CostToGo(side=-1.0, transport_speed=config.push_speed, reach_weight=config.reach_weight, **common)
    return {
        "push": push,
        "place": push,
        "pull": CostToGo(side=1.0, transport_speed=config.pull_speed, speed_weight=config.pull_speed_weight,
                         reach_weight=config.pull_reach_weight,
                         max_speed=config.pull_speed, speed_distance=config.pull_speed_distance, **common),
    }  # fmt: skip


def simulators(trials: int, modes: int, samples: int, dt: float, seed: int):
    """Planner worlds (``modes * trials * samples``, randomised) and the nominal real worlds (``trials``)."""
    from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush

    scene = dict(object_shape="box", circles=CIRCLES, boxes=WALLS, object_size=(OBJECT_HALF, OBJECT_HALF),
                 robot_radius=ROBOT_RADIUS, dt=dt, frame="world")  # fmt: skip
    planner = PlanarPush(modes * trials * samples, randomisation=DEFAULT_RANDOMISATION, seed=seed, **scene)
    real = PlanarPush(trials, randomisation=None, **scene)
    return planner, real


def make_loop(config, configuration: Configuration, skill_set: str, trials: int) -> tuple:
    """The planner-controller loop of one case and its real worlds."""
    names = SKILL_SETS[skill_set]
    skills = registry(configuration.goal, config.tolerance, config.dt, names, weights=configured_weights(config),
                      margin=config.alignment_margin, cost_to_go=configured_cost_to_go(config),
                      ori_tolerance=config.ori_tolerance, near_distance=config.near_distance,
                      near_leave_distance=config.near_leave_distance)  # fmt: skip
    transport = [name for name in names if name in TRANSPORT]  # one transport skill: it gets the whole budget
    samples = config.samples_per_mode * (1 if len(transport) > 1 else config.single_mode_factor)
    planner, real = simulators(trials, len(names), samples, config.dt, config.seed)
    planner.set_threads(getattr(config, "rollout_threads", 1))
    limits = torch.tensor([config.max_speed, config.max_speed, config.max_yaw_rate])
    controller = M3P2I(
        planner, skills.modes(names), control_dim=3, num_samples=samples, horizon=config.horizon,
        noise_sigma=torch.tensor(config.noise_sigma), sampler="halton", num_knots=min(4, config.horizon),
        eta_bounds=(max(1.0, config.eta_min_fraction * samples), max(1.0, config.eta_max_fraction * samples)),
        adaptation="bisection", u_min=-limits, u_max=limits, alpha_u=config.alpha_u, episodes=trials,
        global_eta_factor=getattr(config, "global_eta_factor", None),
        seed=config.seed, record=False, fused=getattr(config, "fused", False),
    )  # fmt: skip
    planner_period = max(1, round(1.0 / (config.planner_hz * config.dt)))
    loop = PlannerControllerLoop(skills, controller, {AT_GOAL: True}, planner_period=planner_period)
    return loop, real


class PushPullEpisodes:
    """The closed loop of :func:`run_episodes` one control step at a time, so that a caller (the live view of
    ``aiflow view``) can drive it, pause it and look at the planner and the controller between steps.

    ``step()`` runs one planner-controller step for the E trials (a planner tick when one is due, one M3P2I
    command), steps the real worlds and the dynamic obstacles and updates the bookkeeping; it returns False (and
    does nothing) once no trial is running. ``state`` is the real worlds' state ``(E,)`` after the last step,
    ``obstacle_pos`` the dynamic obstacles ``(E, 2)``, ``loop`` the :class:`~aiflow.tamp.PlannerControllerLoop`;
    ``result()`` is :func:`run_episodes`'s return value for the steps taken so far.
    """

    def __init__(self, config, configuration: Configuration, skill_set: str, trials: int, disturbance: bool = False):
        self.config, self.configuration, self.trials, self.disturbance = config, configuration, trials, disturbance
        generator = torch.Generator().manual_seed(config.seed)
        self.start = start_states(configuration, trials, generator)
        self.obstacle_pos, self.obstacle_vel = dynamic_obstacles(trials, generator)
        self.loop, self.real = make_loop(config, configuration, skill_set, trials)
        self.real.reset(self.start)
        self.goal, self.dt = torch.tensor(configuration.goal), config.dt
        self.max_steps = int(round(config.max_time_s / self.dt))
        self.settle = int(round(config.settle_s / self.dt))
        self.reached_at = torch.full((trials,), -1)  # step of (re-)success
        self.first_at = torch.full((trials,), -1)
        self.disturbed_at = torch.full((trials,), -1)
        self.end_at = torch.full((trials,), self.max_steps)
        self.pos_error, self.ori_error = pose_errors(self.start, self.goal)
        self.hits = torch.zeros(trials, dtype=torch.bool)
        self.contact = torch.zeros(trials, dtype=torch.bool)
        self.dominant = []  # (E,) index into SKILL_SETS[skill_set] per step
        self.names = list(SKILL_SETS[skill_set])
        self.trajectory, self.obstacles, self.planner_status = [], [], []
        self.state = self.start
        self.steps = 0

    @property
    def finished(self) -> bool:
        """Whether no trial is running any more (every one reached its end: success and settling, or its time
        limit; a disturbed trial's limit counts from the disturbance)."""
        return not bool((self.steps < self.end_at).any())

    def step(self) -> bool:
        """One control step of all E trials; False (nothing done) once :attr:`finished`."""
        if self.finished:
            return False
        config, configuration, trials, loop, real = self.config, self.configuration, self.trials, self.loop, self.real
        step, dt, names = self.steps, self.dt, self.names
        state = _batched(real.state, trials)
        running = step < self.end_at
        for cost in loop.registry.costs():
            cost.set_obstacle(self.obstacle_pos, self.obstacle_vel)
        action = loop.step(state)
        action = torch.where(running[:, None], action, torch.zeros_like(action))
        real.set_behaviour("suction", loop.behaviours(("suction",))["suction"] * running)
        new_state, forces = real.step(action)
        new_state, forces = _batched(new_state, trials), forces.reshape(trials, -1)
        self.obstacle_pos, self.obstacle_vel = advance_obstacles(self.obstacle_pos, self.obstacle_vel, dt)
        share_names = loop.controller.mode_names
        winner = loop.controller.mode_share.argmax(-1)
        self.dominant.append(torch.tensor([names.index(share_names[int(i)]) for i in winner]).masked_fill(~running, -1))
        position, orientation = pose_errors(new_state, self.goal)
        clearance = (new_state["robot_pos"] - self.obstacle_pos).norm(dim=-1) - ROBOT_RADIUS - OBSTACLE_RADIUS
        self.hits |= (clearance < 0) & running
        self.contact |= (forces[:, 0] > 1e-3) & running
        reached_at, first_at, disturbed_at = self.reached_at, self.first_at, self.disturbed_at
        newly = at_pose(position, orientation, config.tolerance, config.ori_tolerance) & (reached_at < 0) & running
        reached_at = torch.where(newly, torch.full_like(reached_at, step + 1), reached_at)
        first_at = torch.where(newly & (first_at < 0), torch.full_like(first_at, step + 1), first_at)
        final = newly & (disturbed_at >= 0) if self.disturbance else newly  # a disturbed run ends after re-success
        self.end_at = torch.where(final, torch.full_like(self.end_at, step + 1 + self.settle), self.end_at)
        self.pos_error = torch.where(running, position, self.pos_error)
        self.ori_error = torch.where(running, orientation, self.ori_error)
        if self.disturbance:
            due = (first_at >= 0) & (disturbed_at < 0) & (step + 1 - first_at >= round(config.disturb_after_s / dt))
            if bool(due.any()):
                moved = new_state.clone()
                target = torch.tensor(configuration.disturbed_object)
                moved["object_pos"] = torch.where(due[:, None], target[:2], moved["object_pos"])
                moved["object_yaw"] = torch.where(due[:, None], target[2:], moved["object_yaw"])
                moved["object_vel"] = torch.where(due[:, None], 0.0, moved["object_vel"])
                real.reset(moved)
                new_state = moved
                disturbed_at = torch.where(due, torch.full_like(disturbed_at, step + 1), disturbed_at)
                # the recovery is a task of its own from the moved box: it gets the whole time limit again
                self.end_at = torch.where(due, torch.full_like(self.end_at, step + 1 + self.max_steps), self.end_at)
                reached_at = torch.where(due, torch.full_like(reached_at, -1), reached_at)
        self.reached_at, self.first_at, self.disturbed_at = reached_at, first_at, disturbed_at
        self.trajectory.append(_pose_rows(new_state))
        self.obstacles.append(self.obstacle_pos.numpy().copy())
        self.planner_status.append(loop.statuses[0].name)
        self.state = new_state
        self.steps += 1
        return True

    def result(self) -> dict:
        """The per-episode result of :func:`run_episodes` for the steps taken so far."""
        config, trials, disturbance = self.config, self.trials, self.disturbance
        reached_at, first_at, disturbed_at, dt = self.reached_at, self.first_at, self.disturbed_at, self.dt
        success = reached_at >= 0
        if disturbance:
            success &= disturbed_at >= 0
        time_s = torch.where(success, (reached_at if not disturbance else first_at).float() * dt,
                             torch.full((trials,), config.max_time_s))  # fmt: skip
        recovery_s = torch.where(success & (disturbed_at >= 0), (reached_at - disturbed_at).float() * dt,
                                 torch.full((trials,), math.nan))  # fmt: skip
        return {
            "success": success,
            "time_s": time_s,
            "recovery_s": recovery_s,
            "pos_error": self.pos_error,
            "ori_error": self.ori_error,
            "phi": symmetric_phi(self.ori_error),
            "dynamic_hits": self.hits,
            "contact": self.contact,
            "dominant": torch.stack(self.dominant) if self.dominant else torch.zeros(0, trials),
            "names": self.names,
            "trajectory": np.stack(self.trajectory),  # (steps, E, 6)
            "obstacles": np.stack(self.obstacles),  # (steps, E, 2)
            "start": _pose_rows(self.start),
            "planner_ticks": self.loop.ticks,
            "planner_status": self.planner_status,
            "disturbed_at": disturbed_at,
            "first_at": first_at,
        }


def run_episodes(config, configuration: Configuration, skill_set: str, trials: int, disturbance: bool = False):
    """All ``trials`` episodes of one case in one batch (:class:`PushPullEpisodes` stepped to the end).

    Success: the object at the goal pose (:func:`at_pose`) within the time limit ``config.max_time_s``; the final
    errors are measured ``config.settle_s`` after success (the controller keeps running) or at the time-out. With
    ``disturbance`` the box is moved to ``configuration.disturbed_object`` ``config.disturb_after_s`` after the
    first success; success then needs the goal pose to be reached again, the recovery time is measured from the
    disturbance, and the recovery has a time limit of its own (``config.max_time_s`` from the disturbance: it is a
    task from a new start, not the rest of the first one's time).
    """
    episodes = PushPullEpisodes(config, configuration, skill_set, trials, disturbance)
    while episodes.step():
        pass
    return episodes.result()


def _batched(state: TensorDict, trials: int) -> TensorDict:
    """The real worlds' state with batch ``(E,)`` (a single world reports batch ``()``)."""
    return state.unsqueeze(0) if state.batch_size == torch.Size([]) else state.reshape(trials)


def _pose_rows(state: TensorDict) -> np.ndarray:
    return torch.cat([state["robot_pos"], state["robot_yaw"], state["object_pos"], state["object_yaw"]], -1).numpy()


def mode_switches(dominant: torch.Tensor, first_at: torch.Tensor) -> torch.Tensor:
    """Per trial, how often the dominant mode changed mid-task ``(E,)``: changes of ``dominant`` ``(steps, E)``
    (index of the mode holding the largest share of the global weight, -1 once a trial ended) between consecutive
    steps before the first success ``first_at`` ``(E,)`` (its step; -1: never, the whole run counts)."""
    steps = dominant.shape[0]
    if steps < 2:
        return torch.zeros(dominant.shape[1:], dtype=torch.long)
    end = torch.where(first_at >= 0, first_at, torch.full_like(first_at, steps))
    index = torch.arange(1, steps)[:, None]
    changed = (dominant[1:] != dominant[:-1]) & (dominant[1:] >= 0) & (dominant[:-1] >= 0) & (index < end)
    return changed.sum(0)


def summarise(result: dict, disturbance: bool = False) -> dict:
    """Metrics of one case: ``success_rate``, ``pos_error``, ``ori_error`` (means over trials), ``time_s``
    (mean over successes), ``timeouts``, ``dynamic_obstacle_hits``; ``mode_share`` (fraction of running
    time each mode dominated) with several modes; ``recovery_s`` with a disturbance."""
    success = result["success"]
    times = result["time_s"][success]
    metrics = {
        "success_rate": float(success.float().mean()),
        "pos_error": float(result["pos_error"].mean()),
        "ori_error": float(result["ori_error"].mean()),
        "phi": float(result["phi"].mean()),
        "time_s": float(times.mean()) if len(times) else math.nan,
        "timeouts": int((~success).sum()),
        "dynamic_obstacle_hits": int(result["dynamic_hits"].sum()),
        "trials": int(success.numel()),
    }
    names = result["names"]
    if len(names) > 1:
        dominant = result["dominant"]
        counted = dominant >= 0
        metrics["mode_share"] = {
            name: float(((dominant == i) & counted).sum() / counted.sum().clamp_min(1)) for i, name in enumerate(names)
        }
        switches = mode_switches(dominant, result["first_at"])
        metrics["switched"] = int((switches > 0).sum())
        metrics["switches"] = float(switches.float().mean())
    if disturbance:
        recovered = result["recovery_s"][~torch.isnan(result["recovery_s"])]
        metrics["recovery_s"] = float(recovered.mean()) if len(recovered) else math.nan
        metrics["disturbed"] = int((result["disturbed_at"] >= 0).sum())
    return metrics
