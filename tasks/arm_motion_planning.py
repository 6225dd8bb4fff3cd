"""Arm motion planning (C. Pezzato's thesis ch. 6; Pezzato et al., "Sampling-Based MPC Leveraging Parallelizable
Physics Simulations", RA-L 2025): the Franka Panda moves its end effector (the flange) to a random goal among 5
random spheres, MPPI on batched Newton worlds, collisions seen as contact forces.

Model: :class:`physics.newton.NewtonWorlds` with the repo's ``panda.urdf`` (no stick), kinematic and commanded by
joint velocities, links 3-7 carrying their collision shapes (links 1-2 stay within 0.35 m of the base axis below
the shoulder, where no obstacle is drawn), ``K`` planning worlds and one real world. Per trial the spheres are
moved into both models in place (:meth:`~physics.newton.NewtonWorlds.place_obstacles`), no rebuild; the planning
worlds see every sphere grown by ``safety_margin`` (the contact force is zero until penetration, so the margin is
what keeps the real arm clear).

Cost per step: ``w_goal ||p_EE - p_G|| + w_collision F_obstacles`` (``F_obstacles`` the mean contact force of the
``obstacles`` group over the step: the penalty ``k d`` of a link ``d`` deep in a sphere).

MPPI: K = 500 (the thesis's budget) on 2 rollout threads, T = 8, Halton splines with 4 knots, joint-velocity
noise sigma 0.5 rad/s and a temperature searched so that the weights have an effective sample count ``eta`` of 5
to 10 samples, a count whatever K is. Both were measured (docs/experiments/arm-motion-planning.md): bounds of
5-10 % of K (13-26 samples at K = 256) averaged the plan over more samples and reached the goals slower, and with
the count at K = 256 the arm lost some goals it had nearly reached (drifting back from 4 to 15 cm, the same
with the collision weight 5x smaller), which K = 500 reached.

World: start in Franka's ready pose (end effector at (0.31, 0, 0.59)); goal uniform in a box in front of the arm,
at least ``min_goal_distance`` away and reachable with the tool down (inverse kinematics); sphere centres drawn
around the straight start-goal segment (radius 4-7 cm), each rejected if the arm at the start or at the goal's
inverse-kinematics solution comes within ``clearance_check`` of it, or the end effector's start or goal within
8 cm of its surface.

Metrics (as the planar ``motion-planning`` task): ``success_rate`` (end effector within ``goal_tolerance`` before
``max_time_s`` and no real-world contact with an obstacle), ``time_to_goal`` (s, mean over successes),
``path_length`` (m, end-effector path, mean over successes), ``solver_time_ms`` (mean per control step after the
first), ``contact_steps`` (real-world steps with an obstacle contact, mean per run; this task does not compute
a geometric clearance), ``collisions`` (runs with a contact). Thesis: time to goal 0.8 s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI, ContactForce, PositionToGoal, WeightedCost
from physics.newton import NewtonWorlds, Robot, Scene, Sphere
from physics.newton.worlds import ASSETS, READY
from tasks import _bounds
from tasks._bounds import MAX_HORIZON, MAX_SAMPLES, MAX_TIME_S, MAX_WEIGHT, at_most, bounded
from tasks._newton_arm import effective_sample_bounds
from tasks.motion_planning import summarise_runs

NAME = "arm-motion-planning"
DESCRIPTION = "Panda end effector to a random goal among 5 random spheres (MPPI on batched Newton worlds)"

ROBOT = Robot(
    urdf=ASSETS / "panda.urdf",
    colliding_links=tuple(f"panda_link{i}" for i in range(3, 8)),
    end_effector="panda_link7",
    end_effector_offset=(0.0, 0.0, 0.107),
)
GOAL_BOX = ((0.3, 0.7), (-0.45, 0.45), (0.15, 0.65))
NUM_OBSTACLES = 5
THESIS_TIME_TO_GOAL_S = 0.8


@dataclass
class Config:
    seed: int = 0
    trials: int = 10
    out: str | None = None
    num_samples: int = bounded(500, ge=4, le=MAX_SAMPLES)
    horizon: int = bounded(8, ge=1, le=MAX_HORIZON)
    dt: float = bounded(0.04, gt=0, le=1)
    noise_sigma: float = bounded(0.5, gt=0, le=100)
    num_knots: int = bounded(4, ge=2, le=MAX_HORIZON)
    max_joint_speed: float = bounded(2.0, gt=0, le=100)
    max_time_s: float = bounded(6.0, gt=0, le=MAX_TIME_S)
    goal_tolerance: float = bounded(0.03, gt=0, le=1)
    min_goal_distance: float = bounded(0.3, ge=0, le=0.4)
    safety_margin: float = bounded(0.02, ge=0, le=0.5)
    clearance_check: float = bounded(0.03, ge=0, le=0.1)
    w_goal: float = bounded(1.0, ge=0, le=MAX_WEIGHT)
    w_collision: float = bounded(0.05, ge=0, le=MAX_WEIGHT)
    #: bounds of the effective sample count eta of the MPPI weights (clamped to num_samples): a count, not a
    #: share of K
    eta_min: float = bounded(5.0, ge=1, le=MAX_SAMPLES)
    eta_max: float = bounded(10.0, ge=1, le=MAX_SAMPLES)
    rollout_threads: int = bounded(2, ge=1, le=1024)

    rules = (at_most("dt", "max_time_s"), at_most("rollout_threads", "num_samples"), at_most("eta_min", "eta_max"))


def _obstacle_scene(config: Config) -> Scene:
    parked = tuple(Sphere((0.0, 0.0, -10.0 - i), 0.05) for i in range(NUM_OBSTACLES))
    # no free object: the links against the spheres are the only contacts (penalty forces, no XPBD step)
    return Scene(robot=ROBOT, obstacles=parked, dt=config.dt, substeps=1, contact_pairs=("robot-obstacles",))


def _touches(sim: NewtonWorlds, q: torch.Tensor, group: int) -> bool:
    """Whether the arm at joints ``q`` ``(7,)`` touches an obstacle of ``sim`` (one world)."""
    sim.reset(TensorDict({"q": q.float()}, ()))
    return bool(sim.rollout(torch.zeros(1, 1, 7)).contact_forces[0, 0, group] > 0)


def random_world(generator: torch.Generator, check: NewtonWorlds, kinematics, config: Config):
    """Goal ``(3,)``, sphere centres ``(5, 3)`` and radii ``(5,)`` by rejection (see the module docstring);
    ``check`` is a one-world simulator used for the arm's clearance (its obstacles are overwritten)."""
    start_q = torch.tensor(READY)
    start, _ = kinematics.pose(start_q[None].double())
    start = start[0].float()
    low, high = torch.tensor([b[0] for b in GOAL_BOX]), torch.tensor([b[1] for b in GOAL_BOX])
    while True:
        candidates = low + (high - low) * torch.rand(16, 3, generator=generator)
        candidates = candidates[(candidates - start).norm(dim=1) > config.min_goal_distance]
        if len(candidates) == 0:
            continue
        q, reached = kinematics.solve_reachable(candidates)
        if bool(reached.any()):
            index = int(reached.nonzero()[0])
            goal, goal_q = candidates[index], q[index]
            break
    (group,) = check.contact_group_indices(["obstacles"])
    centres, radii = [], []
    parked = torch.tensor([[0.0, 0.0, -10.0 - i] for i in range(NUM_OBSTACLES)])
    attempts = 0
    while len(centres) < NUM_OBSTACLES:
        attempts += 1
        along = float(0.15 + 0.7 * torch.rand((), generator=generator))
        spread = 0.1 if attempts < 200 else 0.25
        centre = start + along * (goal - start) + spread * torch.randn(3, generator=generator)
        radius = float(0.04 + 0.03 * torch.rand((), generator=generator))
        if any((centre - p).norm() < radius + 0.08 for p in (start, goal)) or centre[2] < 0.05:
            continue
        if torch.hypot(centre[0], centre[1]) < 0.35 and centre[2] < 0.45:  # links 1-2 do not collide
            continue
        trial = parked.clone()
        trial[: len(centres)] = torch.stack(centres) if centres else trial[:0]
        trial[len(centres)] = centre
        grown = torch.full((NUM_OBSTACLES,), 0.05)
        grown[: len(radii)] = torch.tensor(radii) + config.clearance_check if radii else grown[:0]
        grown[len(radii)] = radius + config.clearance_check
        check.place_obstacles(trial, grown)
        if _touches(check, start_q, group) or _touches(check, goal_q.float(), group):
            continue
        centres.append(centre)
        radii.append(radius)
    return goal, torch.stack(centres), torch.tensor(radii)


def motion_cost(goal: torch.Tensor, obstacle_group: int, config: Config) -> WeightedCost:
    """``w_goal ||p_EE - p_G|| + w_collision F_obstacles``."""
    terms = {"goal": PositionToGoal("ee_pos", goal), "collision": ContactForce((obstacle_group,))}
    return WeightedCost(terms, {"goal": config.w_goal, "collision": config.w_collision})


def _episode(planner: NewtonWorlds, real: NewtonWorlds, goal, centres, radii, config: Config, seed: int) -> dict:
    (group,) = real.contact_group_indices(["obstacles"])
    planner.place_obstacles(centres, radii + config.safety_margin)
    real.place_obstacles(centres, radii)
    samples, speed = config.num_samples, config.max_joint_speed
    controller = MPPI(
        planner,
        motion_cost(goal, group, config),
        control_dim=7,
        num_samples=samples,
        horizon=config.horizon,
        noise_sigma=torch.full((7,), config.noise_sigma),
        sampler="halton",
        num_knots=min(config.num_knots, config.horizon),
        eta_bounds=effective_sample_bounds((config.eta_min, config.eta_max), config.num_samples),
        adaptation="bisection",
        u_min=-speed,
        u_max=speed,
        seed=seed,
        record=False,
    )
    real.reset(TensorDict({"q": torch.tensor(READY)}, ()))
    state = real.state
    joints, tips, solver_times, contact_steps = [state["q"].clone()], [state["ee_pos"].clone()], [], 0
    reached_at = None
    for step in range(int(round(config.max_time_s / config.dt))):
        began = time.perf_counter()
        action = controller.command(state)
        solver_times.append(time.perf_counter() - began)
        state, forces = real.step(action)
        joints.append(state["q"].clone())
        tips.append(state["ee_pos"].clone())
        contact_steps += int(forces[group] > 0)
        if (state["ee_pos"] - goal).norm() < config.goal_tolerance:
            reached_at = step + 1
            break
    path = torch.stack(tips)
    return {
        "success": reached_at is not None and contact_steps == 0,
        "time": None if reached_at is None else reached_at * config.dt,
        "path_length": float((path[1:] - path[:-1]).norm(dim=-1).sum()),
        # the first call builds the MPPI buffers: excluded as warm-up
        "solver_time_ms": 1e3 * float(np.mean(solver_times[1:] if len(solver_times) > 1 else solver_times)),
        "contact_steps": contact_steps,
        "collided": contact_steps > 0,
        "joints": torch.stack(joints).numpy(),
        "path": path.numpy(),
    }


def _summary(records: list[dict]) -> dict:
    summary = summarise_runs(records, per_run=("contact_steps",))
    return {**summary, "trials": len(records), "thesis_time_to_goal": THESIS_TIME_TO_GOAL_S}


def run(config: Config) -> dict:
    """``config.trials`` random worlds, one after the other (each timed on its own); returns the metrics."""
    import warp as wp

    from physics.newton.kinematics import ArmKinematics

    _bounds.check(config)
    wp.config.quiet = True
    torch.set_num_threads(1)
    scene = _obstacle_scene(config)
    planner = NewtonWorlds.threaded(config.num_samples, scene, seed=config.seed, threads=config.rollout_threads)
    real = NewtonWorlds(1, scene)
    check = NewtonWorlds(1, scene)
    kinematics = ArmKinematics(ROBOT)
    generator = torch.Generator().manual_seed(config.seed)
    records, worlds = [], []
    for trial in range(config.trials):
        goal, centres, radii = random_world(generator, check, kinematics, config)
        worlds.append((goal, centres, radii))
        records.append(_episode(planner, real, goal, centres, radii, config, config.seed * 1000 + trial))
    metrics = _summary(records)
    if config.out:
        figures(Path(config.out), worlds[0], records[0], kinematics)
    return metrics


def figures(out: Path, world, record: dict, kinematics) -> None:
    """3-D PNG of run 1 (arm every few steps, end-effector path, spheres, goal) and its GIF."""
    from matplotlib.figure import Figure

    from tasks._newton_arm import arm_gif, link_points

    out.mkdir(parents=True, exist_ok=True)
    goal, centres, radii = (value.numpy() for value in world)
    points = link_points(kinematics, record["joints"])
    spheres = np.concatenate([centres, radii[:, None]], axis=1)
    limits = ((-0.1, 0.8), (-0.5, 0.5), (0.0, 0.9))
    fig = Figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")
    for i in np.unique(np.linspace(0, len(points) - 1, 5).astype(int)):
        shade = 0.3 + 0.7 * i / max(1, len(points) - 1)
        ax.plot(*points[i].T, "o-", color=(0.1, 0.3, shade), lw=2, ms=2)
    path = record["path"]
    ax.plot(*path.T, "-", color="tab:orange", lw=1.5, label="end effector")
    ax.scatter(*goal, marker="*", s=120, color="tab:green", label="goal")
    u, v = np.mgrid[0 : 2 * np.pi : 12j, 0 : np.pi : 8j]
    for x, y, z, r in spheres:
        ax.plot_wireframe(
            x + r * np.cos(u) * np.sin(v), y + r * np.sin(u) * np.sin(v), z + r * np.cos(v), color="0.5", lw=0.5
        )
    for axis, (low, high) in zip("xyz", limits, strict=True):
        getattr(ax, f"set_{axis}lim")(low, high)
    outcome = f"reached in {record['time']:.2f} s" if record["time"] is not None else "not reached"
    ax.set_title(f"arm motion planning, run 1: {outcome}, {record['contact_steps']} contact steps", fontsize=9)
    ax.legend(fontsize=8)
    fig.savefig(out / "trajectory.png", dpi=100)
    arm_gif(out / "run.gif", points, None, None, goal, limits, obstacles=spheres, title="arm motion planning, run 1")
