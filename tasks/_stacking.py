"""Scene, skills, observers and batched closed loop of the ``stacking`` task (C. Pezzato's thesis, ch. 7, Table
7.3; Zhang, Pezzato, Trevisan, Salmi et al., RA-L 2024).

The Panda with the Franka Hand (:mod:`physics.newton.gripper`) stacks cube A (free, 0.06 m edge, XPBD) on cube B
(static, 0.06 m edge) on a table. Skills (symbolic action, cost of :mod:`aiflow.mppi.costs.stacking`, observer):

=================  ====================  =================  =======================================================
action             preconditions         postconditions     cost
=================  ====================  =================  =======================================================
``reach(A)``       --                    isReachable(A)     ``C_reach``, ``psi = 1`` (top grasp)
``reachSide(A)``   --                    isReachable(A)     ``C_reach``, ``psi = 0`` (side grasp; shelf case only)
``pick(A)``        isReachable(A)        isHolding(A)       ``C_pick``
``prePlace(A)``    isHolding(A)          atPreplace(A)      ``C_preplace`` to ``P`` (0.02 m above the stacked pose)
``place(A)``       atPreplace(A)         isPlaced(A)        ``C_place``
=================  ====================  =================  =======================================================

Observers (per episode, from the real world's state): ``isReachable <=> ||p_EE - p_A|| <= 0.012`` with the hand
in a grasp pose a reach skill of the plan asks for (the tool within 15 degrees of the cube's vertical axis for
the top grasp, of the horizontal plane for the side grasp: :func:`grasp_angle_error`; an extension of the research's
distance), then true up to 0.02 m, the grasp's capture radius (hysteresis, :class:`Observer`), and
``q_8 + q_9 >= 0.058`` (a hand closed past the cube cannot grasp it);
``isHolding <=> 0.058 < q_8 + q_9 < 0.065`` with the fingers at rest (``qd_8 + qd_9 = 0``: a hand
passing through that range while it opens or closes holds nothing);
``atPreplace <=> ||p_A - p_P|| < 0.01 and phi(R_A, R_P) < 0.01``; ``isPlaced <=>`` the same to ``T`` (on top of
B) with the cube released. The behaviour tree's goal is ``isPlaced(A) = True``.

Hand: each skill drives the gripper as a discrete command (the ``gripper`` behaviour of
:mod:`physics.newton.gripper`: reach and place open it, pick and pre-place close it, at the full 0.1 m/s), in the
planner worlds of its slot and, for the slot holding most of the global weight, in the real world; M3P2I samples
the 7 joint velocities (the opening-rate input is overridden), so the opening terms of ``C_reach``, ``C_preplace``
and ``C_place`` rank no samples here and are kept for the equations' sake; ``C_pick`` scores the grasp model's held
flag, which the samples' hand motion decides.

Real world (the plant): the same scene with ``config.real_substeps`` XPBD steps per control period (4, against the
planner worlds' 2). A cube released 2 cm above cube B (the place skill's drop) and tilted by 0.03 rad lands on an
edge; with 2 sub-steps (h = 20 ms) it sank 2.4 mm into B, XPBD pushed it out with a pop and it still moved at
0.6 m/s 0.6 s later; with 4 it lies still (0.1 mm/s) within 1 mm of the stacked pose (tests/physics/test_gripper.py).
In the task's step traces (shelf, seed 1) released cubes bounced back up by up to 2 cm and landed off B. The
planner worlds keep 2: the place skill only opens the hand, so their cube's landing ranks no samples.

Modes: each episode's alternatives (at most two: top and side reach) fill M3P2I's mode *slots*, best first;
the cost of a slot is :class:`SkillSwitchCost`, which scores each episode's rows with that episode's current skill
(one batched evaluation of every skill cost, then a per-row selection), so the number of modes is the number of
alternatives of one episode, not the union over the E episodes. A slot an episode does not use is inactive there;
a slot whose skill changes starts from a zero plan (and slot 0 resets the blended plan), so a new skill starts
from rest instead of carrying on the previous skill's motion.

All trials of a case run as one batch: ``N * E * K`` planner worlds (cube mass and friction +-30 %) in one rollout
call per control step and ``E`` nominal real worlds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from aiflow.bt import ActionTemplate
from aiflow.mppi.costs.stacking import (
    pick_cost,
    place_cost,
    preplace_cost,
    quaternion_matrix,
    reach_cost,
    symmetric_orientation_error,
    vertical_axis,
)
from aiflow.mppi.m3p2i import M3P2I, Mode
from aiflow.tamp import PlannerControllerLoop, Skill, SkillRegistry
from physics.newton import Box
from physics.newton.gripper import READY_OPEN, GripperScene, GripperWorlds
from physics.protocol import Randomisation
from tasks._newton_arm import effective_sample_bounds

EDGE = 0.06
HALF = EDGE / 2
TABLE = Box((0.5, 0.0, -0.02), (0.4, 0.5, 0.02), friction=0.5)
CUBE_A = (0.5, 0.15, HALF)
CUBE_B = (0.5, -0.15, HALF)
#: the stacked pose of A (on top of B) and the pre-place pose 0.02 m above it, [x, y, z, qx, qy, qz, qw]
TARGET = (CUBE_B[0], CUBE_B[1], CUBE_B[2] + EDGE, 0.0, 0.0, 0.0, 1.0)
PREPLACE = (TARGET[0], TARGET[1], TARGET[2] + 0.02, 0.0, 0.0, 0.0, 1.0)
#: a plate above cube A in the shelf case: its underside 0.07 m above A's top, lower than the hand in a top grasp
SHELF = Box((CUBE_A[0], CUBE_A[1], EDGE + 0.05), (0.07, 0.07, 0.01))
#: the shelf cases' start: the hand low in front of the shelf, tool axis along +x, fingers horizontal (fingertip
#: centre at (0.33, 0.15, 0.06); damped least squares on physics/assets/panda_gripper.urdf), fingers open
SIDE_START = (-0.4093, -1.6927, 2.2904, -2.738, -1.4886, 2.9616, 1.4114, 0.04, 0.04)
PLANNER_RANDOMISATION = Randomisation({"object_mass": 0.3, "object_friction": 0.3})

REACHABLE, HOLDING, AT_PREPLACE, PLACED = "isReachable(A)", "isHolding(A)", "atPreplace(A)", "isPlaced(A)"
GOAL = {PLACED: True}
#: plan order of the actions; a switch to an earlier one is a re-plan
ORDER = {"reach(A)": 0, "reachSide(A)": 0, "pick(A)": 1, "prePlace(A)": 2, "place(A)": 3}
REACH_RADIUS, REACH_RELEASE, HOLD_RANGE, POSE_TOLERANCE = 0.012, 0.02, (0.058, 0.065), 0.01
#: each reach skill's grasp: psi = 1 top grasp (tool along the cube's vertical axis), 0 side grasp (tool across it)
GRASP_PSI = {"reach(A)": 1.0, "reachSide(A)": 0.0}
#: the largest angle [rad] between the tool axis and the grasp pose a reach skill asks for (top: the cube's
#: vertical axis, side: the horizontal plane) with which reach is observed (15 degrees)
GRASP_ANGLE_TOLERANCE = math.radians(15.0)
#: each skill's hand command (gripper behaviour of physics.newton.gripper): 1 open, -1 close at the full rate
GRIPPER = {"reach(A)": 1.0, "reachSide(A)": 1.0, "pick(A)": -1.0, "prePlace(A)": -1.0, "place(A)": 1.0}
#: the planner's observation error and idle drift: beliefs stay off 0 and 1, one contradicting reading flips them
OBSERVATION_ERROR, IDLE_DRIFT = 0.01, 0.05
#: the disturbed case takes the cube out of the hand this long after it is first held [s]
TAKE_AFTER_S = 0.48
THESIS = {"vanilla": {"position_error": 0.0075}, "disturbed": {"position_error": 0.0117}, "trials": 50}


def pose_cost(state: TensorDict, pose: torch.Tensor) -> torch.Tensor:
    """``||p_A - p|| + phi(R_A, R)`` ``(E,)`` to a pose ``(7,)``."""
    position = (state["object_pos"] - pose[:3]).norm(dim=-1)
    return position + symmetric_orientation_error(state["object_quat"], pose[3:])


def at_pose(state: TensorDict, pose: torch.Tensor) -> torch.Tensor:
    """``||p_A - p|| < 0.01 and phi(R_A, R) < 0.01`` ``(E,)`` for a pose ``(7,)``."""
    position = (state["object_pos"] - pose[:3]).norm(dim=-1)
    orientation = symmetric_orientation_error(state["object_quat"], pose[3:])
    return (position < POSE_TOLERANCE) & (orientation < POSE_TOLERANCE)


def grasp_angle_error(state: TensorDict, psi: float) -> torch.Tensor:
    """The angle ``(E,)`` [rad] between the hand's pose and the grasp ``psi`` asks for,
    ``theta_psi = | arccos |z_EE . z_A| - (1 - psi) pi / 2 |``: ``theta = arccos |z_EE . z_A|`` in ``[0, pi / 2]``
    is the tool axis's angle to the cube's vertical axis (``z_A``, the axis closest to the world vertical), 0 in a
    top grasp (``psi = 1``) and ``pi / 2`` in a side grasp (``psi = 0``); the angle form of the reach cost's tilt
    term ``| |z_EE . z_A| - psi |``."""
    tool = quaternion_matrix(state["ee_quat"])[..., 2]
    cosine = (tool * vertical_axis(state["object_quat"])).sum(-1).abs().clamp(max=1.0)
    return (torch.arccos(cosine) - (1.0 - psi) * math.pi / 2).abs()


def observe(state: TensorDict, reached: torch.Tensor | None = None,
            grasps: tuple[float, ...] = (1.0,)) -> dict[str, torch.Tensor]:  # fmt: skip
    """The logical state ``{factor: (E,) bool}`` of the module docstring from the continuous ``state`` (E,);
    ``reached`` ``(E,)`` the previous reading of isReachable(A) (hysteresis, :class:`Observer`); ``grasps`` the
    ``psi`` of the plan's reach skills (``(1,)`` top grasp only, ``(1, 0)`` top or side grasp).

    isReachable(A) is first observed when the hand is within ``REACH_RADIUS`` of the cube *and* in one of the
    grasp poses the reach skills ask for, ``min_psi theta_psi <= GRASP_ANGLE_TOLERANCE``
    (:func:`grasp_angle_error`): a pick does not start from a tilted pose halfway between a top and a side grasp,
    or from a side pose when only the top grasp is planned. Once reached, the distance alone keeps it (up to
    ``REACH_RELEASE``), with the hand open at least to the cube's width."""
    distance = state["q"][..., -2] + state["q"][..., -1]
    resting = (state["qd"][..., -2] + state["qd"][..., -1]).abs() < 1e-4
    released = state["grasp"][..., 0] < 0.5
    hand = (state["ee_pos"] - state["object_pos"]).norm(dim=-1)
    posed = torch.stack([grasp_angle_error(state, psi) for psi in grasps]).amin(0) <= GRASP_ANGLE_TOLERANCE
    reachable = (hand <= REACH_RADIUS) & posed
    if reached is not None:
        reachable |= reached & (hand <= REACH_RELEASE)
    # a hand closed past the cube's width cannot grasp it (closed fingers moved onto it do not): not reachable,
    # so a missed or emptied grasp goes back to reach (which opens the hand) instead of closing on nothing
    reachable &= distance >= HOLD_RANGE[0]
    return {
        REACHABLE: reachable,
        HOLDING: (distance > HOLD_RANGE[0]) & (distance < HOLD_RANGE[1]) & resting,
        AT_PREPLACE: at_pose(state, torch.tensor(PREPLACE)),
        PLACED: at_pose(state, torch.tensor(TARGET)) & released,
    }


class Observer:
    """:func:`observe` with isReachable(A)'s hysteresis: once within 0.012 m (in a grasp pose of ``grasps``) it
    stays true up to ``REACH_RELEASE`` (the grasp's capture radius, 0.02 m), so the hand's jitter of a few mm while
    the fingers close does not flip the plan back to reach. Keeps the last reading ``(E,)``; :meth:`reset` forgets
    it. ``grasps``: the ``psi`` of the plan's reach skills (:func:`observe`)."""

    def __init__(self, grasps: tuple[float, ...] = (1.0,)) -> None:
        self.reached: torch.Tensor | None = None
        self.grasps = tuple(grasps)

    def reset(self) -> None:
        self.reached = None

    def __call__(self, state: TensorDict) -> dict[str, torch.Tensor]:
        observed = observe(state, self.reached, self.grasps)
        self.reached = observed[REACHABLE].clone()
        return observed


def templates(multimodal: bool) -> list[ActionTemplate]:
    """The action templates (with ``reachSide(A)`` when ``multimodal``)."""
    actions = [ActionTemplate("reach(A)", postconditions={REACHABLE: True})]
    if multimodal:
        actions.append(ActionTemplate("reachSide(A)", postconditions={REACHABLE: True}))
    return actions + [
        ActionTemplate("pick(A)", {REACHABLE: True}, {HOLDING: True}),
        ActionTemplate("prePlace(A)", {HOLDING: True}, {AT_PREPLACE: True}),
        ActionTemplate("place(A)", {AT_PREPLACE: True}, {PLACED: True}),
    ]


def skill_costs(robot_column: int, object_column: int, weights: dict | None = None) -> dict[str, nn.Module]:
    """Action name -> cost module (``robot_column``, ``object_column``: the contact-force columns)."""
    return {
        "reach(A)": reach_cost(GRASP_PSI["reach(A)"], (robot_column,), weights),
        "reachSide(A)": reach_cost(GRASP_PSI["reachSide(A)"], (robot_column,), weights),
        "pick(A)": pick_cost(weights),
        "prePlace(A)": preplace_cost(PREPLACE, (robot_column, object_column), weights),
        "place(A)": place_cost(weights),
    }


class SkillSwitchCost(nn.Module):
    """The cost of one M3P2I slot: row ``e`` of a rollout ``(E, K, T)`` is scored by the cost of skill
    ``skill[e]``, ``c[e] = C_{skill[e]}(rollout[e])``; each skill some episode runs is evaluated once on the whole
    batch and its rows selected (a loop over the at most S skills in use, none over episodes).

    ``costs``: the S skill cost modules, in a fixed order; :meth:`set_skills` takes ``(E,)`` indices into it.
    """

    def __init__(self, costs: list[nn.Module], episodes: int):
        super().__init__()
        if not costs or episodes < 1:
            raise ValueError("costs, episodes: expected at least one cost module and episodes >= 1")
        self.costs = nn.ModuleList(costs)
        self.register_buffer("skill", torch.zeros(episodes, dtype=torch.long))

    def set_skills(self, skill: torch.Tensor) -> None:
        """Per-episode skill indices ``(E,)`` in ``[0, S)``."""
        skill = torch.as_tensor(skill, dtype=torch.long)
        if skill.shape != self.skill.shape or bool((skill < 0).any() | (skill >= len(self.costs)).any()):
            raise ValueError(f"skill: expected {tuple(self.skill.shape)} indices in [0, {len(self.costs)})")
        self.skill.copy_(skill)

    def forward(self, rollout, controls):
        used = torch.unique(self.skill).tolist()  # evaluate only the skills some episode runs (at most S)
        out = None
        for index in used:
            cost = self.costs[index](rollout, controls)
            mask = (self.skill == index).view(-1, 1, 1)
            out = torch.where(mask, cost, out if out is not None else cost)
        return out


class SlotLoop(PlannerControllerLoop):
    """:class:`~aiflow.tamp.PlannerControllerLoop` whose M3P2I modes are fixed slots filled per episode (module
    docstring): slot ``j`` of episode ``e`` runs that episode's ``j``-th alternative in registry order, inactive
    where the episode has fewer alternatives.

    Global blend: with several slots, an episode whose alternatives compete (two active slots) blends its
    ``N K`` samples with the sharper global eta bounds the controller was built with (the real robot follows the
    winning mode); an episode with one active slot (pick, pre-place, place) blends with the per-mode bounds
    ``eta_bounds``, as M3P2I with one mode does, so its command is the same weighted mean of K samples as in the
    single-mode cases (per-episode bounds ``eta_min, eta_max`` ``(E,)``)."""

    def __init__(self, registry: SkillRegistry, controller: M3P2I, slots: list[SkillSwitchCost], names: list[str],
                 planner_period: int):  # fmt: skip
        super().__init__(registry, controller, GOAL, planner_period, OBSERVATION_ERROR, IDLE_DRIFT)
        self.slots, self.skill_names = slots, names
        self.chosen: list[list[str]] = [[] for _ in range(self.episodes)]  # each episode's sequence of first actions
        self.replans = torch.zeros(self.episodes, dtype=torch.long)
        self.gripper_drive = torch.tensor([GRIPPER[name] for name in names])
        # the sharper global blend of competing alternatives (make_loop's global eta bounds), None with one slot
        self.competing_bounds = controller.global_eta_bounds if len(slots) > 1 else None

    def plan(self, state: TensorDict) -> list[list[str]]:
        self.tick_planners(state)
        slots = len(self.slots)
        skills = torch.zeros(slots, self.episodes, dtype=torch.long)
        active = torch.zeros(self.episodes, slots, dtype=torch.bool)
        for e in range(self.episodes):
            ordered = self.alternatives[e][:slots]  # best first
            for j, name in enumerate(ordered):
                skills[j, e] = self.skill_names.index(name)
                active[e, j] = True
            if ordered:
                first = ordered[0]
                history = self.chosen[e]
                if history and ORDER[first] < ORDER[history[-1]]:
                    self.replans[e] += 1
                if not history or history[-1] != first:
                    history.append(first)
        active[:, 0] |= ~active.any(1)  # an episode that is done keeps slot 0 (its last skill) active
        controller = self.controller
        plans = controller.plan.view(slots, self.episodes, *controller.plan.shape[1:])
        for j, slot in enumerate(self.slots):
            new = torch.where(~active[:, j], slot.skill, skills[j])
            changed = new != slot.skill
            # a new skill starts from rest: the previous skill's motion (e.g. the approach) is not carried on
            plans[j, changed] = 0.0
            if j == 0:
                controller.blend[changed] = 0.0
            slot.set_skills(new)
        self.controller.set_modes(self.controller.modes, active)
        if self.competing_bounds is not None:
            several = active.sum(1) > 1
            bounds = zip(self.competing_bounds, self.controller.eta_bounds, strict=True)
            self.controller.global_eta_bounds = tuple(torch.where(several, float(a), float(b)) for a, b in bounds)
        drive = self.gripper_drive[torch.stack([slot.skill for slot in self.slots])]  # (N, E)
        self.controller.model.simulator.set_behaviour("gripper", drive.repeat_interleave(self.controller.num_samples))
        self.ticks += 1
        return self.alternatives

    def dominant_skills(self) -> torch.Tensor:
        """Per episode, the skill index ``(E,)`` of the slot holding most of the global weight in the last
        command."""
        skills = torch.stack([slot.skill for slot in self.slots], 1)  # (E, N)
        return torch.gather(skills, 1, self.controller.mode_share.argmax(-1, keepdim=True))[:, 0]


def registry(multimodal: bool) -> SkillRegistry:
    """The skills' templates and observer (their costs live in the slots)."""

    def no_cost() -> nn.Module:  # pragma: no cover - the slots carry the costs
        raise RuntimeError("stacking skills are scored through SkillSwitchCost slots")

    observer = Observer(tuple(GRASP_PSI[t.name] for t in templates(multimodal) if t.name in GRASP_PSI))
    return SkillRegistry([Skill(template, no_cost, observer) for template in templates(multimodal)])


@dataclass(frozen=True)
class Case:
    """A case: the multi-modal grasp (reach top and side in parallel), the shelf, the disturbances."""

    name: str
    multimodal: bool = False
    shelf: bool = False
    disturbed: bool = False

    @property
    def start_q(self) -> tuple[float, ...]:
        """READY with the hand open; in the shelf cases :data:`SIDE_START`."""
        return SIDE_START if self.shelf else READY_OPEN


CASES = {
    "vanilla": Case("vanilla"),
    "disturbed": Case("disturbed", disturbed=True),
    "shelf": Case("shelf", multimodal=True, shelf=True),
    "shelf-top": Case("shelf-top", shelf=True),
}


def scene(case: Case, dt: float) -> GripperScene:
    """The table, cube B (static) and, in the shelf cases, the plate above cube A."""
    cube_b = Box(CUBE_B, (HALF, HALF, HALF), friction=0.6)
    obstacles = (cube_b, SHELF) if case.shelf else (cube_b,)
    return GripperScene(table=TABLE, obstacles=obstacles, dt=dt)


def start_states(trials: int, generator: torch.Generator, q: tuple[float, ...] = READY_OPEN) -> TensorDict:
    """Start states ``(E,)``: the arm at ``q`` (9,), cube A at its place with +-0.02 m, +-0.2 rad jitter."""
    u = 2 * torch.rand(trials, 3, generator=generator) - 1
    position = torch.tensor(CUBE_A).repeat(trials, 1)
    position[:, :2] += 0.02 * u[:, :2]
    yaw = 0.2 * u[:, 2]
    quat = torch.stack([torch.zeros(trials), torch.zeros(trials), (yaw / 2).sin(), (yaw / 2).cos()], -1)
    return TensorDict(
        {"q": torch.tensor(q).repeat(trials, 1), "object_pos": position, "object_quat": quat},
        batch_size=(trials,),
    )


def case_samples(config, case: Case) -> int:
    """K per M3P2I mode of ``case``: ``config.samples_per_mode`` in every case but the single-grasp ablation
    (``shelf-top``: shelf without the side grasp), which gets ``config.single_mode_factor`` times as many, the
    multimodal case's total ``N K`` in its one mode.

    The multimodal case keeps K per mode, not ``K_total / N``: its pick, pre-place and place are single
    alternatives that run in one slot of K samples, as the single-mode cases' skills do."""
    if case.shelf and not case.multimodal:
        return config.samples_per_mode * config.single_mode_factor
    return config.samples_per_mode


def make_loop(config, case: Case, trials: int):
    """The slot loop, the M3P2I controller and the real worlds of one case."""
    names = [t.name for t in templates(case.multimodal)]
    slots_count = 2 if case.multimodal else 1
    samples = case_samples(config, case)
    world = scene(case, config.dt)
    planner = GripperWorlds.threaded(slots_count * trials * samples, world, PLANNER_RANDOMISATION, seed=config.seed,
                                     threads=config.rollout_threads)  # fmt: skip
    real = GripperWorlds(trials, replace(world, substeps=config.real_substeps))
    robot_column, object_column = planner.contact_group_indices(("robot", "object"))
    slots = []
    for j in range(slots_count):
        costs = skill_costs(robot_column, object_column, config.weights)
        slot = SkillSwitchCost([costs[name] for name in names], trials)
        slot.set_skills(torch.full((trials,), j, dtype=torch.long))
        slots.append(slot)
    modes = [Mode(f"slot{j}", slot) for j, slot in enumerate(slots)]
    lower, upper = planner.control_spec.bounds()
    sigma = torch.tensor([config.joint_sigma] * 7 + [config.finger_sigma])
    eta_bounds = effective_sample_bounds(config.eta_bounds, samples)
    # several modes: a sharper global blend, so the real robot follows the winning mode rather than an average
    # of a top and a side approach (one mode: the global blend is the mode's own, M3P2I's default bounds)
    global_eta = None
    if slots_count > 1:
        global_eta = effective_sample_bounds(config.global_eta_bounds, slots_count * samples)
    controller = M3P2I(
        planner, modes, control_dim=8, num_samples=samples, horizon=config.horizon, noise_sigma=sigma,
        sampler="halton", num_knots=min(4, config.horizon), eta_bounds=eta_bounds, adaptation="bisection",
        u_min=lower, u_max=upper, alpha_u=config.alpha_u, global_eta_bounds=global_eta, episodes=trials,
        seed=config.seed, record=False,
    )  # fmt: skip
    period = max(1, round(1.0 / (config.planner_hz * config.dt)))
    loop = SlotLoop(registry(case.multimodal), controller, slots, names, period)
    return loop, real


class Episodes:
    """All ``trials`` episodes of one case in one batch, stepped one control step at a time (:func:`run_episodes`
    and the live view step it); the results by :meth:`result` (the rules in :func:`run_episodes`)."""

    def __init__(self, config, case: Case, trials: int):
        generator = torch.Generator().manual_seed(config.seed)
        self.config, self.case, self.trials = config, case, trials
        self.start = start = start_states(trials, generator, case.start_q)
        self.loop, self.real = make_loop(config, case, trials)
        self.real.reset(start)
        self.dt, self.max_steps, self.steps = config.dt, int(round(config.max_time_s / config.dt)), 0
        self.target = target = torch.tensor(TARGET)
        self.done_at = torch.full((trials,), -1)
        self.error = pose_cost(start, target)
        self.position_error = (start["object_pos"] - target[:3]).norm(dim=-1)
        self.hit = torch.zeros(trials, dtype=torch.bool)
        self.move_at = (torch.rand(trials, generator=generator) * 1.5 + 0.5) / self.dt if case.disturbed else None
        self.moved = torch.zeros(trials, dtype=torch.bool)
        self.held_at = torch.full((trials,), -1)
        self.taken = torch.zeros(trials, dtype=torch.bool)
        angle = 2 * math.pi * torch.rand(trials, generator=generator)
        self.shift = 0.10 * torch.stack([angle.cos(), angle.sin()], -1)
        self.drop = torch.tensor(CUBE_A[:2]) + 0.04 * (2 * torch.rand(trials, 2, generator=generator) - 1)
        self.trajectory, self.actions, self.dominant = [], [], []
        self.obstacle_column = self.real.contact_group_indices(("obstacles",))[0] if case.shelf else None

    @property
    def state(self) -> TensorDict:
        """The real worlds' state ``(E,)``."""
        return self.real.state if self.trials > 1 else self.real.state.unsqueeze(0)

    @property
    def finished(self) -> bool:
        """Every episode has placed its cube, or the time is up."""
        return self.steps >= self.max_steps or not bool((self.done_at < 0).any())

    def step(self) -> bool:
        """One control step of every running episode (none once finished); False once all have ended."""
        if self.finished:
            return False
        config, case, trials, loop, real = self.config, self.case, self.trials, self.loop, self.real
        step, running = self.steps, self.done_at < 0
        command = loop.step(self.state)
        command = torch.where(running[:, None], command, torch.zeros_like(command))
        skill = loop.dominant_skills()
        real.set_behaviour("gripper", loop.gripper_drive[skill] * running)
        new_state, forces = real.step(command)
        new_state = new_state if trials > 1 else new_state.unsqueeze(0)
        forces = forces.reshape(trials, -1)
        if self.obstacle_column is not None:
            # the shelf's contact with the robot (cube B is an obstacle too but only the cube touches it)
            shelf_contact = forces[:, self.obstacle_column] > config.collision_force
            self.hit |= shelf_contact & running & (new_state["ee_pos"][:, 1] > 0)
        if case.disturbed:
            new_state = _disturb(real, new_state, step, self.move_at, self.moved, self.held_at, self.taken,
                                 self.shift, self.drop, running, round(TAKE_AFTER_S / self.dt))  # fmt: skip
        observed = observe(new_state)
        placed = observed[PLACED] & running
        self.done_at = torch.where(placed, torch.full_like(self.done_at, step + 1), self.done_at)
        self.error = torch.where(running, pose_cost(new_state, self.target), self.error)
        distance = (new_state["object_pos"] - self.target[:3]).norm(dim=-1)
        self.position_error = torch.where(running, distance, self.position_error)
        self.trajectory.append(torch.cat([new_state["ee_pos"], new_state["object_pos"], new_state["q"][:, -2:].sum(
            -1, keepdim=True), new_state["grasp"][:, :1]], -1).numpy())  # fmt: skip
        self.actions.append([alts[0] if alts and running[e] else "" for e, alts in enumerate(loop.alternatives)])
        self.dominant.append(skill.masked_fill(~running, -1))
        self.steps += 1
        return not self.finished

    def result(self) -> dict:
        """The per-episode results of :func:`run_episodes`."""
        done_at, trials, loop = self.done_at, self.trials, self.loop
        success = (done_at >= 0) & ~self.hit
        time_s = torch.where(done_at >= 0, done_at.float() * self.dt, torch.full((trials,), self.config.max_time_s))
        return {
            "success": success,
            "time_s": time_s,
            "position_error": self.position_error,
            "pose_cost": self.error,
            "hit": self.hit,
            "replans": loop.replans.clone(),
            "plans": [list(sequence) for sequence in loop.chosen],
            "trajectory": np.stack(self.trajectory),  # (steps, E, 8): ee (3), cube (3), finger distance, held
            "actions": self.actions,  # (steps, E) first alternative
            "dominant": torch.stack(self.dominant),  # (steps, E) skill index of the mode holding most global weight
            "skill_names": list(loop.skill_names),
            "start": self.start,
            "moved": self.moved.clone(),
            "taken": self.taken.clone(),
        }


def run_episodes(config, case: Case, trials: int) -> dict:
    """All ``trials`` episodes of one case in one batch.

    An episode succeeds when its cube A is observed placed (released on B within the pose tolerance) before
    ``config.max_time_s`` without the hand having hit the shelf (real-world contact force of the obstacles group
    above ``config.collision_force`` N while the hand is on the shelf's side of the table, y > 0: the group counts
    cube B, on the other side, too); the position error is ``||p_A - p_T||`` at that instant (at
    the time-out otherwise). Disturbances (``case.disturbed``): cube A is moved once, 0.10 m in a random
    direction on the table, at a random time in ``[0.5, 2.0]`` s while it is not held; and taken out of the hand
    once, ``TAKE_AFTER_S`` (0.48 s) after it is first held: put back on the table at a random place near its
    start, the grasp cleared and the fingers closed to 0.04 m (a force-controlled hand closing on nothing).
    """
    episodes = Episodes(config, case, trials)
    while episodes.step():
        pass
    return episodes.result()


def _disturb(real, state, step, move_at, moved, held_at, taken, shift, drop, running, take_after) -> TensorDict:
    """Apply the due disturbances to the real worlds (in place on the masks; the cube is taken ``take_after``
    control steps after the grasp); returns the new state."""
    held = state["grasp"][:, 0] > 0.5
    first_held = held & (held_at < 0)
    held_at[first_held] = step
    move = running & ~moved & ~held & (step >= move_at)
    take = running & ~taken & held & (held_at >= 0) & (step - held_at >= take_after)
    if not bool((move | take).any()):
        return state
    state = state.clone()
    position = state["object_pos"]
    position[:, :2] = torch.where(move[:, None], position[:, :2] + shift, position[:, :2])
    position[:, :2] = torch.where(take[:, None], drop, position[:, :2])
    position[:, 2] = torch.where(take, torch.full_like(position[:, 2], HALF), position[:, 2])
    state["object_quat"] = torch.where(take[:, None], torch.tensor([0.0, 0.0, 0.0, 1.0]), state["object_quat"])
    state["object_vel"] = torch.where((move | take)[:, None], 0.0, state["object_vel"])
    state["grasp"] = torch.where(take[:, None], 0.0, state["grasp"])
    state["q"][:, -2:] = torch.where(take[:, None], 0.02, state["q"][:, -2:])
    real.reset(state)
    moved |= move
    taken |= take
    new = real.state
    return new if new.batch_size else new.unsqueeze(0)


def summarise(result: dict, multimodal: bool) -> dict:
    """``success_rate``, ``position_error`` (mean over successes, m; ``position_error_all`` over all trials),
    ``time_s`` (mean over successes), ``replans`` (mean per trial), ``shelf_hits``, ``trials``, with disturbances
    ``cube_moved`` and ``cube_taken`` (trials in which they happened); with
    ``multimodal`` the ``mode_share`` ``{top, side}``: of the running steps in which a reach mode held most of the
    global weight, the fraction for the top and for the side reach."""
    success = result["success"]
    metrics = {
        "success_rate": float(success.float().mean()),
        "position_error": float(result["position_error"][success].mean()) if bool(success.any()) else math.nan,
        "position_error_all": float(result["position_error"].mean()),
        "time_s": float(result["time_s"][success].mean()) if bool(success.any()) else math.nan,
        "replans": float(result["replans"].float().mean()),
        "shelf_hits": int(result["hit"].sum()),
        "trials": int(success.numel()),
    }
    if bool(result["moved"].any() | result["taken"].any()):
        metrics["cube_moved"] = int(result["moved"].sum())
        metrics["cube_taken"] = int(result["taken"].sum())
    if multimodal:
        names, dominant = result["skill_names"], result["dominant"]
        top, side = dominant == names.index("reach(A)"), dominant == names.index("reachSide(A)")
        counted = max(int((top | side).sum()), 1)
        metrics["mode_share"] = {"top": float(top.sum()) / counted, "side": float(side.sum()) / counted}
    return metrics
