"""Whole-body pick (C. Pezzato's thesis ch. 6; Pezzato et al., "Sampling-Based MPC Leveraging Parallelizable
Physics Simulations", RA-L 2025): a 12-DOF mobile Panda (planar base x, y, yaw + 7 arm joints + 2 fingers,
``physics/assets/panda_mobile.urdf``) drives to a cube on a table, grasps it and brings it to an [x, y, z] goal;
MPPI on batched Newton worlds.

Model: :class:`physics.newton.NewtonWorlds`, the whole robot kinematic and commanded by joint velocities, the
mobile base and links 3-7 with the hand carrying collision shapes (the fingers carry none), the cube an XPBD body on
a static table; ``K`` planning worlds with the cube's mass and friction randomised +-30 %, one nominal real world.
MPPI plans the 10 base and arm velocities; the fingers follow the grasp rule.

Settings from the research's code (tud-amr/mppi-isaac, examples/omni_panda_pick, the RA-L paper's repository, and
the MPPI it imports, tud-airlab/mppi_torch): the velocity commands bounded to +-0.4 m/s (base x, y), +-0.4 rad/s
(yaw) and +-0.5 rad/s (arm joints) (:func:`command_bounds`; the URDF's limits stay the robot's physical ones),
noise standard deviations sqrt(0.5) (base) and sqrt(0.8) (arm) (the research's ``noise_sigma`` is a covariance),
K 500, the temperature adapted to keep 5 to 10 effective samples, T 6, dt 0.04 with 2 sub-steps; the scene of
``TABLE``, ``CUBE`` and ``GOAL`` (robot 2 m from the table's centre, a 4 cm 0.1 kg cube, the goal 1 m
from it). Ours: the attachment rule below, the 5 cm delivery tolerance (the research's example stops at 0.2 m),
the start pose, the thesis cost terms and weights.

Grasp (attachment rule; XPBD is not asked to hold a cube squeezed between two kinematic fingers): the cube is
attached when the grasp point (the fingertip centre, 0.1034 m below the flange) is within ``capture_radius`` of
the cube's centre with the tool axis within ``capture_tilt`` of straight down. From then on the fingers close to
the cube's width and the cube moves rigidly with the hand, at the pose relative to the hand it had at that
instant (written into the real world after every step). While the cube is carried, the planning worlds do not
simulate it (it is parked out of the scene) and the cost predicts its position from the hand pose of each rollout
step, ``p_O = p_EE + R_EE r``: the mode switch belongs to the task, not to the planner.

Cost per step (thesis terms and weights): ``w_t ||p_EE - p_O|| + w_Op ||p_G - p_O|| + w_ee ||[roll, pitch]|| +
w_c F_robot`` (``F_robot`` the contact force on the robot's links: table, cube), w_t 8, w_Op 2, w_ee 1, w_c 0.1,
T 6, dt 0.04.

Metrics over ``trials`` runs (seeds): ``success_rate`` (cube within ``goal_tolerance`` of the goal before
``max_time_s``), ``time_to_deliver`` mean and std over successes (thesis 8.2 +- 1.5 s over 5 runs, K 500 on a
laptop GPU), ``time_to_grasp``, ``solver_time_ms``, per run ``final_distance`` and ``contact_steps``
(real-world steps with a contact force on the robot's links: table, or the cube before the grasp).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI, ContactForce, WeightedCost
from aiflow.mppi.costs import CostTerm, GoalTerm
from physics.newton import Box, FreeObject, NewtonWorlds, Robot, Scene
from physics.newton.worlds import ASSETS, READY
from physics.protocol import Randomisation
from tasks import _bounds
from tasks._bounds import MAX_HORIZON, MAX_SAMPLES, MAX_TIME_S, MAX_WEIGHT, at_most, bounded
from tasks._newton_arm import ToolTilt, tool_axis

NAME = "whole-body-pick"
DESCRIPTION = "12-DOF mobile Panda picks a cube from a table and brings it to an [x, y, z] goal (MPPI, Newton)"

ROBOT = Robot(
    urdf=ASSETS / "panda_mobile.urdf",
    colliding_links=("mobile_base", *(f"panda_link{i}" for i in range(3, 8))),
    end_effector="panda_link7",
    end_effector_offset=(0.0, 0.0, 0.107 + 0.1034),
)
# the research's scene (tud-amr/mppi-isaac, examples/omni_panda_pick) moved so that the robot starts at the origin
# and raised by 0.1 m, the height by which our arm's mount (0.35 m) is above theirs (0.25 m): a 1.0 x 0.5 x 0.4 m
# table centred 2 m from the robot (top 0.02 m above the arm's mount: 0.37 m), a 4 cm, 0.1 kg cube (friction 1)
# at the table's centre, the goal 1 m from the cube towards the robot, 0.25 m above the mount (0.5 m in theirs)
RAISE = 0.1
TABLE = Box((0.0, -2.0, 0.07 + RAISE), (0.5, 0.25, 0.2), friction=0.2)
CUBE = FreeObject("box", (0.02, 0.02, 0.02), mass=0.1, friction=1.0)
CUBE_START = (0.0, -2.0, 0.29 + RAISE)
GOAL = (0.0, -1.0, 0.5 + RAISE)
PARKED = (0.0, 0.0, -20.0)
PLANNER_RANDOMISATION = Randomisation({"object_mass": 0.3, "object_friction": 0.3})
FINGER_OPEN, FINGER_SPEED = 0.04, 0.05
THESIS = {"time_to_deliver": 8.2, "time_to_deliver_std": 1.5, "runs": 5}


@dataclass
class Config:
    seed: int = 0
    trials: int = 5
    out: str | None = None
    num_samples: int = bounded(500, ge=4, le=MAX_SAMPLES)
    horizon: int = bounded(6, ge=1, le=MAX_HORIZON)
    dt: float = bounded(0.04, gt=0, le=1)
    substeps: int = bounded(2, ge=1, le=100)
    noise_sigma_base: float = bounded(math.sqrt(0.5), gt=0, le=100)
    noise_sigma_arm: float = bounded(math.sqrt(0.8), gt=0, le=100)
    # the temperature is searched each step to keep between eta_min and eta_max effective samples (at most K)
    eta_min: float = bounded(5.0, ge=1, le=MAX_SAMPLES)
    eta_max: float = bounded(10.0, ge=1, le=MAX_SAMPLES)
    # the MPPI's command bounds (command_bounds), each at most the URDF's velocity limit
    max_base_speed: float = bounded(0.4, gt=0, le=1.0)
    max_yaw_rate: float = bounded(0.4, gt=0, le=1.5)
    max_arm_speed: float = bounded(0.5, gt=0, le=2.175)
    max_time_s: float = bounded(20.0, gt=0, le=MAX_TIME_S)
    goal_tolerance: float = bounded(0.05, gt=0, le=1)
    capture_radius: float = bounded(0.02, gt=0, le=1)
    capture_tilt: float = bounded(0.3, gt=0, le=math.pi)
    w_t: float = bounded(8.0, ge=0, le=MAX_WEIGHT)
    w_Op: float = bounded(2.0, ge=0, le=MAX_WEIGHT)
    w_ee: float = bounded(1.0, ge=0, le=MAX_WEIGHT)
    w_c: float = bounded(0.1, ge=0, le=MAX_WEIGHT)
    rollout_threads: int = bounded(2, ge=1, le=1024)

    rules = (at_most("dt", "max_time_s"), at_most("rollout_threads", "num_samples"), at_most("eta_min", "eta_max"))


def _rotate(quat: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    """Rotate ``vector`` ``(..., 3)`` by unit quaternions ``quat`` ``(..., 4)`` (x, y, z, w)."""
    xyz, w = quat[..., :3], quat[..., 3:]
    t = 2 * torch.linalg.cross(xyz, vector.expand_as(xyz))
    return vector + w * t + torch.linalg.cross(xyz, t)


def _conjugate(quat: torch.Tensor) -> torch.Tensor:
    return torch.cat([-quat[..., :3], quat[..., 3:]], dim=-1)


def _multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Quaternion product ``a b`` (x, y, z, w)."""
    av, aw, bv, bw = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    return torch.cat([aw * bv + bw * av + torch.linalg.cross(av, bv), aw * bw - (av * bv).sum(-1, keepdim=True)], -1)


class Grasp(torch.nn.Module):
    """The grasp mode shared by the cost terms: ``carried`` (a flag), the cube's offset ``r`` ``(3,)`` and
    orientation ``q_r`` ``(4,)`` in the hand frame; :meth:`object_position` is the simulated cube, or
    ``p_EE + R_EE r`` while carried."""

    def __init__(self):
        super().__init__()
        self.register_buffer("carried", torch.zeros((), dtype=torch.bool))
        self.register_buffer("offset", torch.zeros(3))
        self.register_buffer("relative_quat", torch.tensor([0.0, 0.0, 0.0, 1.0]))

    def try_attach(self, state: TensorDict, capture_radius: float, capture_tilt: float) -> bool:
        """The attachment rule on one observed ``state`` (``ee_pos``, ``ee_quat``, ``object_pos``,
        ``object_quat``): attach, keeping the cube's current pose relative to the hand, when the grasp point is
        within ``capture_radius`` [m] of the cube's centre and the tool axis within ``capture_tilt`` [rad] of
        straight down; returns whether the cube is carried."""
        if bool(self.carried):
            return True
        tilt = torch.arccos((-tool_axis(state["ee_quat"])[2]).clamp(-1, 1))
        if (state["ee_pos"] - state["object_pos"]).norm() < capture_radius and tilt < capture_tilt:
            inverse = _conjugate(state["ee_quat"])
            self.offset.copy_(_rotate(inverse, state["object_pos"] - state["ee_pos"]))
            self.relative_quat.copy_(_multiply(inverse, state["object_quat"]))
            self.carried.fill_(True)
        return bool(self.carried)

    def carried_pose(self, state: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        """The carried cube's position ``(3,)`` and quaternion ``(4,)`` at the hand pose of ``state``."""
        return state["ee_pos"] + _rotate(state["ee_quat"], self.offset), _multiply(state["ee_quat"], self.relative_quat)

    def object_position(self, rollout) -> torch.Tensor:
        states = rollout.states
        if bool(self.carried):
            return states["ee_pos"] + _rotate(states["ee_quat"], self.offset)
        return states["object_pos"]


class GraspPointToObject(CostTerm):
    """``||p_EE - p_O||``."""

    def __init__(self, grasp: Grasp):
        super().__init__()
        self.grasp = grasp

    def forward(self, rollout, controls):
        return (rollout.states["ee_pos"] - self.grasp.object_position(rollout)).norm(dim=-1)


class ObjectToGoal(GoalTerm):
    """``||p_G - p_O||`` in 3-D."""

    def __init__(self, goal, grasp: Grasp):
        super().__init__(goal, (3,))
        self.grasp = grasp

    def forward(self, rollout, controls):
        return (self.grasp.object_position(rollout) - self.broadcast_goal()).norm(dim=-1)


def pick_cost(goal, grasp: Grasp, robot_group: int, config: Config) -> WeightedCost:
    """The thesis whole-body pick cost (module docstring)."""
    terms = {
        "grasp_point_to_object": GraspPointToObject(grasp),
        "object_to_goal": ObjectToGoal(goal, grasp),
        "tool_tilt": ToolTilt(),
        "collision": ContactForce((robot_group,)),
    }
    weights = {
        "grasp_point_to_object": config.w_t,
        "object_to_goal": config.w_Op,
        "tool_tilt": config.w_ee,
        "collision": config.w_c,
    }
    return WeightedCost(terms, weights)


def command_bounds(config: Config) -> tuple[torch.Tensor, torch.Tensor]:
    """The MPPI's input bounds ``(u_min, u_max)``, ``(12,)`` each: base x, y within ``+-max_base_speed`` [m/s],
    yaw within ``+-max_yaw_rate`` [rad/s], the seven arm joints within ``+-max_arm_speed`` [rad/s] (the research's
    command bounds by default; the Config bounds each by the URDF's velocity limit, the robot's physical limit),
    the fingers at their URDF limit (they follow the grasp rule)."""
    upper = torch.full((12,), FINGER_SPEED)
    upper[:2], upper[2], upper[3:10] = config.max_base_speed, config.max_yaw_rate, config.max_arm_speed
    return -upper, upper


def noise_sigma(config: Config) -> torch.Tensor:
    """The sampling noise's standard deviations ``(12,)``: ``noise_sigma_base`` for base x, y and yaw,
    ``noise_sigma_arm`` for the seven arm joints (by default the square roots of the research's variances 0.5 and
    0.8: its ``noise_sigma`` is a covariance matrix), 1e-3 for the fingers (they follow the grasp rule, not the
    plan)."""
    sigma = torch.full((12,), config.noise_sigma_arm)
    sigma[:3], sigma[10:] = config.noise_sigma_base, 1e-3
    return sigma


def start_state() -> TensorDict:
    q = torch.zeros(12)
    q[3:10] = torch.tensor(READY)
    q[10:] = FINGER_OPEN
    return TensorDict(
        {"q": q, "object_pos": torch.tensor(CUBE_START), "object_quat": torch.tensor([0.0, 0.0, 0.0, 1.0])}, ()
    )


def scene(config: Config) -> Scene:
    """The task's scene: the mobile Panda, the table and the cube; the cost reads the links' contact with the table
    and the cube ("robot"); the cube rests on the table."""
    return Scene(robot=ROBOT, table=TABLE, obj=CUBE, dt=config.dt, substeps=config.substeps,
                 contact_pairs=("object-table", "object-robot", "robot-table"))  # fmt: skip


class Pick:
    """One run as a stepping loop (:func:`run` and the live view step it): MPPI over ``planner`` acting on
    ``real`` from :func:`start_state`; ``step()`` takes one control step (the grasp rule and the attachment
    included), ``finished`` once the cube is delivered or ``max_time_s`` is up."""

    def __init__(self, planner: NewtonWorlds, real: NewtonWorlds, config: Config, seed: int):
        self.planner, self.real, self.config = planner, real, config
        self.goal, self.grasp = torch.tensor(GOAL), Grasp()
        (self.robot_group,) = planner.contact_group_indices(["robot"])
        lower, upper = command_bounds(config)
        self.controller = MPPI(
            planner,
            pick_cost(self.goal, self.grasp, self.robot_group, config),
            control_dim=12,
            num_samples=config.num_samples,
            horizon=config.horizon,
            noise_sigma=noise_sigma(config),
            sampler="halton",
            num_knots=min(3, config.horizon),
            eta_bounds=(min(config.eta_min, config.num_samples), min(config.eta_max, config.num_samples)),
            adaptation="bisection",
            u_min=lower,
            u_max=upper,
            seed=seed,
            record=False,
        )
        real.reset(start_state())
        self.state = real.state
        self.rows, self.solver_times, self.contact_steps = [], [], 0
        self.steps, self.grasped_at, self.delivered_at = 0, None, None

    @property
    def finished(self) -> bool:
        """Delivered or out of time."""
        return self.delivered_at is not None or self.steps >= int(round(self.config.max_time_s / self.config.dt))

    def step(self) -> bool:
        """One control step (none once finished); False once the run has ended."""
        if self.finished:
            return False
        config, controller, real, grasp, state = self.config, self.controller, self.real, self.grasp, self.state
        observed = state.clone()
        if self.grasped_at is not None:  # the planning worlds leave the carried cube out of the scene
            observed["object_pos"] = torch.tensor(PARKED)
            observed["object_vel"] = torch.zeros(6)
        began = time.perf_counter()
        action = controller.command(observed).clone()
        self.solver_times.append(time.perf_counter() - began)
        closing = self.grasped_at is not None and bool((state["q"][10:] > CUBE.size[1]).any())
        action[10:] = -FINGER_SPEED if closing else (0.0 if self.grasped_at is not None else FINGER_SPEED)
        state, forces = real.step(action)
        self.steps += 1
        self.contact_steps += int(forces[self.robot_group] > 0)
        if self.grasped_at is not None:  # the attachment rule: the cube keeps its pose relative to the hand
            pose = state.clone()
            pose["object_pos"], pose["object_quat"] = grasp.carried_pose(state)
            pose["object_vel"] = torch.zeros(6)
            real.reset(pose)
            state = real.state
        elif grasp.try_attach(state, config.capture_radius, config.capture_tilt):
            self.grasped_at = self.steps
        self.state = state
        self.rows.append(
            (
                state["q"].numpy().copy(),
                state["object_pos"].numpy().copy(),
                float(2 * torch.atan2(state["object_quat"][2], state["object_quat"][3])),
                state["ee_pos"].numpy().copy(),
            )
        )
        if (state["object_pos"] - self.goal).norm() < config.goal_tolerance:
            self.delivered_at = self.steps
        return not self.finished

    def record(self) -> dict:
        """The run's record (the metrics of the module docstring, and the rows of the figures)."""
        dt, times = self.config.dt, self.solver_times
        return {
            "success": self.delivered_at is not None,
            "time_to_deliver": None if self.delivered_at is None else self.delivered_at * dt,
            "time_to_grasp": None if self.grasped_at is None else self.grasped_at * dt,
            "solver_time_ms": 1e3 * float(np.mean(times[1:] if len(times) > 1 else times)),
            "final_distance": float((self.state["object_pos"] - self.goal).norm()),
            "contact_steps": self.contact_steps,
            "rows": self.rows,
        }


def _episode(planner: NewtonWorlds, real: NewtonWorlds, config: Config, seed: int) -> dict:
    """One run of :class:`Pick` to its end; its record."""
    pick = Pick(planner, real, config, seed)
    while pick.step():
        pass
    return pick.record()


def _summary(records: list[dict]) -> dict:
    times = [r["time_to_deliver"] for r in records if r["success"]]
    grasps = [r["time_to_grasp"] for r in records if r["time_to_grasp"] is not None]
    return {
        "success_rate": len(times) / len(records),
        "time_to_deliver": float(np.mean(times)) if times else math.nan,
        "time_to_deliver_std": float(np.std(times)) if times else math.nan,
        "time_to_grasp": float(np.mean(grasps)) if grasps else math.nan,
        "solver_time_ms": float(np.mean([r["solver_time_ms"] for r in records])),
        "final_distance": [r["final_distance"] for r in records],
        "contact_steps": [r["contact_steps"] for r in records],
        "times_to_deliver": [r["time_to_deliver"] for r in records],
        "runs": len(records),
        "thesis_time_to_deliver": THESIS["time_to_deliver"],
        "thesis_time_to_deliver_std": THESIS["time_to_deliver_std"],
    }


def run(config: Config) -> dict:
    """``config.trials`` runs (planner seeds ``seed * 1000 + run``) of the same scene; returns the metrics."""
    import warp as wp

    _bounds.check(config)
    wp.config.quiet = True
    torch.set_num_threads(1)
    planner = NewtonWorlds.threaded(config.num_samples, scene(config), PLANNER_RANDOMISATION, seed=config.seed,
                                    threads=config.rollout_threads)  # fmt: skip
    real = NewtonWorlds(1, scene(config))
    records = [_episode(planner, real, config, config.seed * 1000 + trial) for trial in range(config.trials)]
    if config.out:
        figures(Path(config.out), records[0])
    return _summary(records)


def figures(out: Path, record: dict) -> None:
    """Top view PNG (base, grasp point and cube paths) and a 3-D GIF of run 1."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    from physics.newton.kinematics import ArmKinematics
    from tasks._newton_arm import arm_gif, link_points

    out.mkdir(parents=True, exist_ok=True)
    rows = record["rows"]
    q = np.stack([row[0] for row in rows])
    cube = np.stack([row[1] for row in rows])
    yaw = np.array([row[2] for row in rows])
    tip = np.stack([row[3] for row in rows])
    fig = Figure(figsize=(5, 4.5))
    ax = fig.subplots()
    x, y = TABLE.position[:2]
    hx, hy = TABLE.half_extents[:2]
    ax.add_patch(Rectangle((x - hx, y - hy), 2 * hx, 2 * hy, color="0.85", label="table"))
    ax.plot(q[:, 0], q[:, 1], "k-", label="base")
    ax.plot(tip[:, 0], tip[:, 1], "b-", lw=0.8, label="grasp point")
    ax.plot(cube[:, 0], cube[:, 1], "r-", label="cube")
    ax.plot([GOAL[0]], [GOAL[1]], "g*", ms=12, label=f"goal (z {GOAL[2]} m)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    outcome = f"delivered in {record['time_to_deliver']:.2f} s" if record["success"] else "not delivered"
    ax.set_title(f"whole-body pick, run 1: {outcome}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "trajectory.png", dpi=100)
    points = link_points(ArmKinematics(ROBOT), q[:, :10])[:, 3:]  # from the base link (not the x, y joint frames)
    poses = np.concatenate([cube, yaw[:, None]], axis=1)
    arm_gif(
        out / "run.gif",
        points,
        poses,
        CUBE.size,
        None,
        ((-1.1, 0.8), (-2.4, 0.3), (0.0, 1.4)),
        goal_point=GOAL,
        title="whole-body pick, run 1",
    )
