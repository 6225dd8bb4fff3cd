"""Franka Panda with a push stick pushes objects on a table to goal poses, MPPI on batched Newton worlds (C.
Pezzato's thesis ch. 6; Pezzato, Salmi, Trevisan et al., RA-L 2023, where IsaacGym was the model).

Model: :class:`physics.newton.NewtonWorlds` (kinematic joint-velocity Panda with ``panda_stick.urdf``, XPBD
object on a static table), ``B * K`` planning worlds with mass and object friction randomised +-30 % and table
friction +-90 % (re-drawn per episode batch), and ``B`` real worlds that are randomised the same way per episode
(the real object's parameters are not the planner's). Inputs: the 7 joint velocities, Halton-spline noise.
Cost: the thesis arm-push cost and weights (:func:`tasks._newton_arm.arm_push_cost`) with three changes, each
from a step trace (docs/experiments/arm-push.md): the alignment term fades out inside the position tolerance
(with the object at the goal its direction is a millimetre residual's, and it parked the tip where no rotation
came from); the tip's distance beyond a few centimetres off the object's footprint is a cost (``reach_weight``;
a tip that had lost the box stood off it for seconds); and the object's height off its resting height is a cost
(``object_height_weight``: cylinders and long boxes tipped over, one cylinder was thrown off the table). The
five objects are pushed at 2 cm (``objects_push_height``), below the long box's centre. The single push starts
with an approach skill (:mod:`tasks._approach`, config ``approach``): the tip is brought down and round to a pose
behind the box at the push height before MPPI takes over (MPPI from the start pose met a box above its centre and
tipped it); its time counts in the episode's. From MPPI's first command the single push's commands pass through
the tip-plane law (:mod:`tasks._tip_plane`, config ``tip_plane``) in the planning and the real worlds alike: the
tip held at the push height and the tool pointing down as constraints of the action space (MPPI raised the tip
while it pushed and tipped the box, a stronger tip-height cost pushed worse); the plan is passed through it too.
Its cost adds a turn term (:class:`tasks._newton_arm.TipTurn`, ``turn_weight``: the box at rest at the goal,
its yaw 0.17-0.63 rad off, with the tip beside a face) and a 1 cm dead band on the object height
(``object_height_margin``: the table contact's 3-7 mm sink made every push cost more than it gained).

MPPI: K = 500 samples (the thesis's budget; 2 rollout threads), T = 8, joint-velocity noise sigma 0.25 rad/s and
a temperature searched so that the weights have an effective sample count ``eta`` of 5 to 10 samples, a count
whatever K is. Both were measured (docs/experiments/arm-push.md): with sigma 0.5 the tip hovered 1-4 cm behind
the box for seconds without pushing it the last 3-4 cm, and bounds of 5-10 % of K average 25-50 samples at
K = 500, where more samples made the push worse instead of better (the box at the goal but 0.2 rad off its
orientation).

Cases: ``single`` the square box (10 cm, 0.5 kg, orientation told apart, i.e. a 90 degree goal is a real
rotation) to a goal rotated 0 and 90 degrees (thesis final cost ``1.5 (|dx| + |dy|) + 0.01 |dpsi|`` 0.029 / 0.03
in 7.7 / 8.4 s); ``objects`` five objects of different shapes and masses to three goal poses each (thesis
success 100 / 93 / 97 / 100 / 67 % over 10 pushes). An episode ends when the object is within
``position_tolerance`` and ``orientation_tolerance`` (the object's symmetry respected) of the goal, resting (its
centre within ``settle_tolerance`` of its resting height); success = ended before ``max_time_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI
from physics.newton import Box, FreeObject, NewtonWorlds, Scene
from physics.protocol import Randomisation
from tasks import _bounds
from tasks._approach import Approach
from tasks._bounds import MAX_HORIZON, MAX_SAMPLES, MAX_TIME_S, MAX_WEIGHT, at_most, bounded
from tasks._newton_arm import THESIS_PUSH_WEIGHTS, arm_push_cost, effective_sample_bounds, final_cost, quaternion_yaw
from tasks._tip_plane import TipPlaneLaw

NAME = "arm-push"
DESCRIPTION = "Panda with a stick pushes objects to goal poses on a table (MPPI on batched Newton worlds)"

TABLE = Box((0.5, 0.0, -0.02), (0.5, 0.6, 0.02), friction=0.5)
#: the planning and real worlds' scene: collision detection only between the object and the table or the stick
#: (the cost reads no contact force; a kinematic link against the static table moves nothing); 2 sub-steps of 4
#: XPBD iterations with contacts detected once per control period: as close to a fine-step reference as the
#: previous 2 x 6 with detection in every sub-step (benchmarks/newton_accuracy.py), at a fraction of the cost
PLANNER_SCENE = Scene(
    table=TABLE,
    obj=FreeObject(),
    contact_pairs=("object-table", "object-robot"),
    iterations=4,
    collide_each_substep=False,
)
PLANNER_RANDOMISATION = Randomisation({"object_mass": 0.3, "object_friction": 0.3, "table_friction": 0.9})
WEIGHT_NAMES = tuple(THESIS_PUSH_WEIGHTS)  # the order of Config.weights
OBJECT_START = (0.45, 0.0)
STICK_RADIUS = 0.015  # the push stick of panda_stick.urdf [m]
TIP_START = (0.32, 0.0, 0.10)
#: name -> (object, rotational symmetry for the orientation error; 0: orientation ignored)
OBJECTS = {
    "cube": (FreeObject("box", (0.05, 0.05, 0.05), mass=0.5), 4),
    "long_box": (FreeObject("box", (0.08, 0.04, 0.04), mass=0.6), 2),
    "cylinder": (FreeObject("cylinder", (0.05, 0.05), mass=0.4), 0),
    "small_heavy_cube": (FreeObject("box", (0.035, 0.035, 0.035), mass=1.0), 4),
    "flat_box": (FreeObject("box", (0.06, 0.06, 0.025), mass=0.3), 4),
}
OBJECT_GOALS = ((0.60, 0.10, 0.0), (0.55, -0.15, 0.4), (0.65, 0.0, -0.4))
SINGLE_GOALS = ((0.60, 0.12, 0.0), (0.60, 0.12, math.pi / 2))
THESIS = {
    "single": {"final_cost": (0.029, 0.03), "time_s": (7.7, 8.4)},
    "objects_success": {"cube": 1.0, "long_box": 0.93, "cylinder": 0.97, "small_heavy_cube": 1.0, "flat_box": 0.67},
}


@dataclass
class Config:
    seed: int = 0
    trials: int = 1
    out: str | None = None
    cases: str = bounded("single,objects", subset_of=("single", "objects"))
    objects: str = bounded("cube,long_box,cylinder,small_heavy_cube,flat_box", subset_of=tuple(OBJECTS))
    num_samples: int = bounded(500, ge=4, le=MAX_SAMPLES)
    horizon: int = bounded(8, ge=1, le=MAX_HORIZON)
    dt: float = bounded(0.04, gt=0, le=1)
    substeps: int = bounded(2, ge=1, le=100)
    noise_sigma: float = bounded(0.25, gt=0, le=100)
    #: bounds of the effective sample count eta of the MPPI weights (the temperature is searched to keep it
    #: inside; clamped to num_samples): a count, not a share of K (see the module docstring)
    eta_min: float = bounded(5.0, ge=1, le=MAX_SAMPLES)
    eta_max: float = bounded(10.0, ge=1, le=MAX_SAMPLES)
    max_joint_speed: float = bounded(1.0, gt=0, le=100)
    max_time_s: float = bounded(15.0, gt=0, le=MAX_TIME_S)
    objects_max_time_s: float = bounded(8.0, gt=0, le=MAX_TIME_S)
    position_tolerance: float = bounded(0.02, gt=0, le=1)
    orientation_tolerance: float = bounded(0.1, gt=0, le=math.pi)
    objects_position_tolerance: float = bounded(0.05, gt=0, le=1)
    objects_orientation_tolerance: float = bounded(0.17, gt=0, le=math.pi)
    #: an episode counts as reached only with the object's centre within this of its resting height [m]: on
    #: the table and not part-way through tipping over (a long box rolling over the goal crossed it mid-roll)
    settle_tolerance: float = bounded(0.01, gt=0, le=1)
    push_height: float = bounded(0.04, ge=0, le=0.5)
    #: the five objects' push height [m] (the single push keeps ``push_height``)
    objects_push_height: float = bounded(0.02, ge=0, le=0.5)
    #: the alignment term fades out from the position tolerance in to this fraction of it (1: no fade)
    alignment_fade: float = bounded(0.5, ge=0, le=1)
    #: weight of the tip's distance beyond ``reach_margin`` off the object's footprint and the stick (0: off)
    reach_weight: float = bounded(8.0, ge=0, le=MAX_WEIGHT)
    reach_margin: float = bounded(0.02, ge=0, le=1)
    #: weight of the object's height off its resting height (tipping over, lifted, off the table; 0: off)
    object_height_weight: float = bounded(50.0, ge=0, le=MAX_WEIGHT)
    #: that term's dead band [m] in the single push (XPBD lets a pushed box sink 4-7 mm; the five objects keep 0)
    object_height_margin: float = bounded(0.01, ge=0, le=1)
    #: weight of the tip's distance from the contact point of a face whose push turns the object toward its goal
    #: yaw (tasks._newton_arm.TipTurn; 0: off); the single push only
    turn_weight: float = bounded(10.0, ge=0, le=MAX_WEIGHT)
    #: that contact point's offset from the face's centre line, a fraction of the object's half-width
    turn_offset: float = bounded(0.6, gt=0, le=1)
    #: the single push starts with the approach skill (tasks._approach): the tip brought behind the object at the
    #: push height, clear of it, before MPPI takes over (False: MPPI from the start pose, the previous behaviour)
    approach: bool = True
    #: the same for the five objects
    objects_approach: bool = False
    #: the approach pose's standoff beyond the object's contact radius (footprint plus stick) [m]
    approach_margin: float = bounded(0.02, gt=0, le=1)
    #: the tip's speed along the approach path [m/s]
    approach_speed: float = bounded(0.25, gt=0, le=10)
    #: the single push's commands pass through the tip-plane law (tasks._tip_plane) in the planning and the real
    #: worlds: the tip held at the push height and the tool pointing down, as constraints of the action space
    #: (False: the commands as sampled, the tip height and tilt left to the cost)
    tip_plane: bool = True
    #: the same for the five objects
    objects_tip_plane: bool = False
    #: the cost weights in the order of WEIGHT_NAMES (e.g. saved by ``aiflow view arm-push``); empty: the thesis's
    weights: tuple[float, ...] = bounded((), length=(0, len(THESIS_PUSH_WEIGHTS)), ge=0, le=MAX_WEIGHT)
    rollout_threads: int = bounded(2, ge=1, le=1024)

    rules = (
        at_most("dt", "max_time_s"),
        at_most("dt", "objects_max_time_s"),
        at_most("rollout_threads", "num_samples"),
        at_most("eta_min", "eta_max"),
    )


def rest_height(obj: FreeObject) -> float:
    """The height [m] of the object's centre resting upright on the table."""
    return obj.half_height + TABLE.position[2] + TABLE.half_extents[2]


def footprint_radius(obj: FreeObject) -> float:
    """The radius [m] of the object's footprint on the table: its farthest point from the centre in x-y."""
    return math.hypot(obj.size[0], obj.size[1]) if obj.shape == "box" else obj.size[0]


def start_state(obj: FreeObject, batch: int, q_start: torch.Tensor) -> TensorDict:
    z = rest_height(obj)
    return TensorDict(
        {
            "q": q_start.float().expand(batch, 7).clone(),
            "object_pos": torch.tensor([*OBJECT_START, z]).expand(batch, 3).clone(),
            "object_quat": torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(batch, 4).clone(),
        },
        batch_size=(batch,),
    )


class Pushes:
    """All episodes (one per goal row ``(B, 3)``) as one batch of MPPI problems, stepped one control step at a
    time (:func:`run_pushes` and the live view step it); per-episode results ``(B,)`` by :meth:`result`."""

    def __init__(self, obj: FreeObject, symmetry: int, goals: torch.Tensor, config: Config, tolerances,
                 max_time_s: float, seed: int, push_height: float | None = None,
                 approach: bool | None = None, tip_plane: bool | None = None, single: bool = False):  # fmt: skip
        from physics.newton.kinematics import ArmKinematics

        batch, samples = goals.shape[0], config.num_samples
        push_height = config.push_height if push_height is None else push_height
        approach = config.approach if approach is None else approach
        tip_plane = config.tip_plane if tip_plane is None else tip_plane
        scene = replace(PLANNER_SCENE, obj=obj, dt=config.dt, substeps=config.substeps)
        planner = NewtonWorlds.threaded(batch * samples, scene, PLANNER_RANDOMISATION, seed=seed,
                                        threads=config.rollout_threads)  # fmt: skip
        self.real = NewtonWorlds(batch, scene, randomisation=PLANNER_RANDOMISATION, seed=seed + 7919)
        weights = dict(zip(WEIGHT_NAMES, config.weights, strict=True)) if config.weights else None
        tolerance, fade = tolerances[0], config.alignment_fade
        height_margin = config.object_height_margin if single else 0.0
        cost = arm_push_cost(
            goals,
            push_height,
            weights,
            symmetry=max(symmetry, 1),
            alignment_fade=None if fade >= 1 else (fade * tolerance, tolerance),
            reach=(config.reach_weight, footprint_radius(obj) + STICK_RADIUS + config.reach_margin)
            if config.reach_weight > 0
            else None,
            object_height=(config.object_height_weight, rest_height(obj), height_margin)
            if config.object_height_weight > 0
            else None,
            turn=(
                config.turn_weight,
                obj.size[0] + STICK_RADIUS,
                config.turn_offset * obj.size[0],
                (0.5 * tolerances[1], tolerances[1]),
                tolerance,
            )
            if single and config.turn_weight > 0
            else None,
        )
        speed = config.max_joint_speed
        self.controller = MPPI(
            planner,
            cost,
            control_dim=7,
            num_samples=samples,
            horizon=config.horizon,
            noise_sigma=torch.full((7,), config.noise_sigma),
            sampler="halton",
            num_knots=min(4, config.horizon),
            eta_bounds=effective_sample_bounds((config.eta_min, config.eta_max), config.num_samples),
            adaptation="bisection",
            u_min=-speed,
            u_max=speed,
            batch=batch,
            seed=seed,
            record=False,
        )
        self.kinematics = ArmKinematics(scene.robot)
        # the law is the real arm's from MPPI's first command (the approach tracks its own path), the planner's always
        self.law = TipPlaneLaw(self.kinematics, push_height, config.dt, speed) if tip_plane else None
        planner.set_control_law(self.law)
        q_start = self.kinematics.solve(torch.tensor([TIP_START]))[0]
        self.real.reset(start_state(obj, batch, q_start))
        self.approach = None
        if approach:
            state = self.real.state.reshape(batch)
            self.approach = Approach(
                self.kinematics, state["q"], state["ee_pos"], state["object_pos"], goals,
                footprint_radius(obj) + STICK_RADIUS + config.approach_margin, push_height, config.approach_speed,
                config.dt, config.max_joint_speed,
            )  # fmt: skip
        self.obj, self.symmetry, self.goals, self.dt = obj, symmetry, goals, config.dt
        self.position_tolerance, self.orientation_tolerance = tolerances
        self.rest_height, self.settle_tolerance = rest_height(obj), config.settle_tolerance
        self.max_steps = int(round(max_time_s / config.dt))
        self.done = torch.zeros(batch, dtype=torch.bool)
        self.time_s = torch.full((batch,), max_time_s)
        self.final = torch.zeros(batch)
        self.errors = torch.zeros(batch, 2)
        self.trajectory, self.solver_ms, self.steps = [], [], 0
        self.state = self.real.state

    @property
    def finished(self) -> bool:
        """Every episode has reached its goal, or the time is up."""
        return bool(self.done.all()) or self.steps >= self.max_steps

    def step(self) -> bool:
        """One control step of every episode (none once finished); False once all have ended."""
        import time

        if self.finished:
            return False
        batch, goals, symmetry = self.goals.shape[0], self.goals, self.symmetry
        action = None if self.approach is None else self.approach.command(self.state["q"])
        if action is None:
            if self.approach is not None or self.steps == 0:
                self.real.set_control_law(self.law)
            self.approach = None
            start = time.perf_counter()
            action = self.controller.command(self.state).reshape(batch, 7)
            self.solver_ms.append(1e3 * (time.perf_counter() - start))
        state, _ = self.real.step(action)
        self.state = state = state.reshape(batch)
        self.steps += 1
        if self.law is not None and self.approach is None:
            # the plan the next samples are drawn around, as the law will track it from here: what the law drops
            # would cost nothing and drift to the bounds, where the clipped samples lose their spread
            plan = self.controller.plan
            plan.copy_(self.law(state["q"], plan))
        yaw = quaternion_yaw(state["object_quat"])
        position_error = (state["object_pos"][:, :2] - goals[:, :2]).norm(dim=-1)
        if symmetry == 0:
            orientation_error = torch.zeros(batch)
        else:
            from aiflow.mppi.costs import wrap_angle

            orientation_error = wrap_angle(yaw - goals[:, 2], symmetry).abs()
        running = ~self.done
        self.final = torch.where(running, final_cost(state["object_pos"], yaw, goals, max(symmetry, 1)), self.final)
        self.errors = torch.where(running[:, None], torch.stack([position_error, orientation_error], -1), self.errors)
        reached = (position_error < self.position_tolerance) & (orientation_error < self.orientation_tolerance)
        reached &= (state["object_pos"][:, 2] - self.rest_height).abs() < self.settle_tolerance
        reached &= running
        self.time_s = torch.where(reached, torch.full_like(self.time_s, self.steps * self.dt), self.time_s)
        if bool(running[0]):
            self.trajectory.append(
                (
                    state["q"][0].numpy().copy(),
                    state["object_pos"][0].numpy().copy(),
                    float(yaw[0]),
                    state["ee_pos"][0].numpy().copy(),
                )
            )
        self.done |= reached
        return not self.finished

    def result(self) -> dict:
        """Per-episode ``success``, ``time_s``, ``final_cost``, final errors, episode 0's trajectory."""
        return {
            "success": self.done,
            "time_s": self.time_s,
            "final_cost": self.final,
            "final_pos_error": self.errors[:, 0],
            "final_ori_error": self.errors[:, 1],
            "trajectory": self.trajectory,
            "kinematics": self.kinematics,
            "solver_ms": float(np.median(self.solver_ms)) if self.solver_ms else math.nan,  # none: all in approach
            "half_extents": _half_extents(self.obj),
        }


def run_pushes(
    obj: FreeObject,
    symmetry: int,
    goals: torch.Tensor,
    config: Config,
    tolerances,
    max_time_s: float,
    seed: int,
    push_height: float | None = None,
    approach: bool | None = None,
    tip_plane: bool | None = None,
    single: bool = False,
) -> dict:
    """All episodes (one per goal row ``(B, 3)``) as one batch of MPPI problems (:class:`Pushes`); per-episode
    results ``(B,)`` and the trajectory of episode 0."""
    pushes = Pushes(
        obj, symmetry, goals, config, tolerances, max_time_s, seed, push_height, approach, tip_plane, single
    )
    while pushes.step():
        pass
    return pushes.result()


def _half_extents(obj: FreeObject) -> tuple[float, float, float]:
    if obj.shape == "box":
        return tuple(obj.size)
    return (obj.size[0], obj.size[0], obj.half_height)


def _summary(result: dict) -> dict:
    success = result["success"]
    times = result["time_s"][success]
    return {
        "success_rate": float(success.float().mean()),
        "time_s": float(times.mean()) if len(times) else math.nan,
        "final_cost": float(result["final_cost"].mean()),
        "final_pos_error": float(result["final_pos_error"].mean()),
        "final_ori_error": float(result["final_ori_error"].mean()),
        "solver_ms_median": result["solver_ms"],
        "episodes": int(success.numel()),
    }


def figures(out: Path, name: str, result: dict, goal) -> None:
    """Top view PNG (object and tip paths) and a 3-D GIF of episode 0."""
    from matplotlib.figure import Figure

    from tasks._newton_arm import arm_gif, link_points

    rows = result["trajectory"]
    q = np.stack([row[0] for row in rows])
    obj = np.stack([row[1] for row in rows])
    yaw = np.array([row[2] for row in rows])
    tip = np.stack([row[3] for row in rows])
    fig = Figure(figsize=(5, 4))
    ax = fig.subplots()
    ax.plot(obj[:, 0], obj[:, 1], "r-", label="object")
    ax.plot(tip[:, 0], tip[:, 1], "b-", lw=0.8, label="stick tip")
    ax.plot([goal[0]], [goal[1]], "g*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"arm push {name}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"trajectory_{name}.png", dpi=100)
    points = link_points(result["kinematics"], q)
    poses = np.concatenate([obj, yaw[:, None]], axis=1)
    arm_gif(
        out / f"run_{name}.gif",
        points,
        poses,
        result["half_extents"],
        goal,
        ((0.0, 0.8), (-0.4, 0.4), (0.0, 0.8)),
        title=f"arm push {name}",
    )


def run(config: Config) -> dict:
    import warp as wp

    _bounds.check(config)
    wp.config.quiet = True
    torch.set_num_threads(1)
    metrics: dict = {}
    out = Path(config.out) if config.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    cases = config.cases.split(",")
    if "single" in cases:
        obj, symmetry = OBJECTS["cube"]
        goals = torch.tensor(SINGLE_GOALS).repeat_interleave(config.trials, 0).float()
        result = run_pushes(
            obj,
            1,
            goals,
            config,
            (config.position_tolerance, config.orientation_tolerance),
            config.max_time_s,
            config.seed,
            single=True,
        )
        for index, label in enumerate(("rot0", "rot90")):
            rows = slice(index * config.trials, (index + 1) * config.trials)
            part = {key: value[rows] for key, value in result.items() if isinstance(value, torch.Tensor)}
            metrics[f"single_{label}"] = {
                **_summary({**result, **part}),
                "thesis_final_cost": THESIS["single"]["final_cost"][index],
                "thesis_time_s": THESIS["single"]["time_s"][index],
            }
        if out:
            figures(out, "single_rot0", result, SINGLE_GOALS[0])
    if "objects" in cases:
        for name in config.objects.split(","):
            obj, symmetry = OBJECTS[name]
            goals = torch.tensor(OBJECT_GOALS).repeat_interleave(config.trials, 0).float()
            tolerances = (config.objects_position_tolerance, config.objects_orientation_tolerance)
            result = run_pushes(
                obj, symmetry, goals, config, tolerances, config.objects_max_time_s, config.seed,
                config.objects_push_height, config.objects_approach, config.objects_tip_plane,
            )  # fmt: skip
            metrics[f"object_{name}"] = {**_summary(result), "thesis_success_rate": THESIS["objects_success"][name]}
            if out:
                figures(out, f"object_{name}", result, OBJECT_GOALS[0])
    return metrics
