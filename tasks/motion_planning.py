"""Motion-planning benchmark (thesis ch. 6): a holonomic point robot reaches a random goal among 5 random circles.

Both controllers steer the same nominal "real world" (a one-world Warp :class:`~physics.point_robot.PointRobot`)
with the same cost ``c = w_goal ||p - p_G|| + w_obs sum_j (relu(m - d_j) / m + 1[d_j < 0])`` on the predicted
positions (d_j the exact clearance to obstacle j, m a margin):

* **aiflow**: :class:`aiflow.mppi.MPPI` whose model is a batched Warp point-robot simulator (K randomised worlds,
  contact included), reset to the observed state at every step;
* **pytorch_mppi**: ``pytorch_mppi.MPPI`` on the same robot equations written as torch dynamics (no contact model).

Both use K = 500, a 3 s horizon (T = 60, dt = 0.05) and noise std 1.5. aiflow samples Halton-spline noise
(4 knots), pytorch_mppi its own white Gaussian noise. With T = 20 and white noise of std 1 both reached the goal in
only 64-65 / 100 worlds (seed 0): the robot drives into a pocket between two obstacles whose inflated discs
touch and stays there; the long horizon with smooth noise samples the detour out of it.

Metrics per controller: ``success_rate`` (goal within tolerance, no collision, before the time limit),
``time_to_goal`` (s, mean over successes), ``path_length`` (m, mean over successes), ``solver_time_ms`` (mean
per control step after the first), ``min_clearance`` (m, mean over runs of each run's minimum),
``collisions`` (runs with a collision).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI, CircleClearance, PositionToGoal, WeightedCost
from physics.protocol import Rollout
from tasks import _bounds
from tasks._bounds import DEVICE, MAX_HORIZON, MAX_SAMPLES, MAX_TIME_S, MAX_WEIGHT, at_most, bounded
from tasks._trials import run_serial

NAME = "motion-planning"
DESCRIPTION = "point robot to a random goal among 5 random obstacles: aiflow MPPI (Warp) vs pytorch_mppi"

ARENA = (0.0, 5.0, 0.0, 5.0)


@dataclass
class Config:
    seed: int = 0
    trials: int = 100
    out: str | None = None
    num_samples: int = bounded(500, ge=4, le=MAX_SAMPLES)
    #: 3 s: long enough to back out of a pocket between two obstacles and go around
    horizon: int = bounded(60, ge=1, le=MAX_HORIZON)
    dt: float = bounded(0.05, gt=0, le=1)
    noise_sigma: float = bounded(1.5, gt=0, le=100)
    #: aiflow's noise; pytorch_mppi keeps its own Gaussian noise of the same sigma
    sampler: str = bounded("halton", choices=("halton", "gaussian"))
    num_knots: int = bounded(4, ge=2, le=MAX_HORIZON)
    beta: float = bounded(0.05, gt=0, le=1e6)
    max_time_s: float = bounded(12.0, gt=0, le=MAX_TIME_S)
    goal_tolerance: float = bounded(0.1, gt=0, le=10)
    robot_radius: float = bounded(0.2, gt=0, le=0.5)
    w_goal: float = bounded(1.0, ge=0, le=MAX_WEIGHT)
    w_obstacle: float = bounded(20.0, ge=0, le=MAX_WEIGHT)
    baseline: bool = True
    device: str = "cpu"

    rules = (at_most("dt", "max_time_s"), DEVICE)


def random_world(generator: torch.Generator, robot_radius: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Start ``(2,)`` on the left, goal ``(2,)`` on the right and 5 non-overlapping circles ``(5, 3)`` between,
    each at least 0.3 m clear of start and goal (rejection sampling, a few draws per obstacle)."""

    def uniform(low, high):
        low, high = torch.tensor(low), torch.tensor(high)
        return low + (high - low) * torch.rand(2, generator=generator)

    start, goal = uniform([0.4, 0.4], [1.0, 4.6]), uniform([4.0, 0.4], [4.6, 4.6])
    circles: list[torch.Tensor] = []
    while len(circles) < 5:
        centre = uniform([1.4, 0.4], [3.6, 4.6])
        radius = 0.2 + 0.3 * torch.rand((), generator=generator)
        clear_of_ends = all((centre - p).norm() > radius + robot_radius + 0.3 for p in (start, goal))
        clear_of_others = all((centre - c[:2]).norm() > radius + c[2] + 0.05 for c in circles)
        if clear_of_ends and clear_of_others:
            circles.append(torch.cat([centre, radius[None]]))
    return start, goal, torch.stack(circles)


def motion_cost(goal: torch.Tensor, circles: torch.Tensor, config: Config) -> WeightedCost:
    """The shared cost module (goal distance + clearance penalty) on ``robot_pos``."""
    terms = {
        "goal": PositionToGoal("robot_pos", goal),
        "obstacles": CircleClearance(circles, config.robot_radius),
    }
    return WeightedCost(terms, {"goal": config.w_goal, "obstacles": config.w_obstacle})


def torch_point_robot(
    dt: float, substeps: int = 4, max_speed: float = 1.5, max_accel: float = 5.0, time_constant: float = 0.1
):
    """The point-robot equations of :mod:`physics.point_robot` without contact, as a torch callable
    ``x (N, 4) = [p, v], u (N, 2) -> x'``: ``a = clip((clip(u, v_max) - v) / tau, a_max)``, ``v' = v + h a``,
    ``p' = p + h v'`` over ``substeps`` sub-steps ``h = dt / substeps``."""
    h = dt / substeps

    def clip_norm(v, limit):
        return v * torch.clamp(limit / (v.norm(dim=-1, keepdim=True) + 1e-9), max=1.0)

    def dynamics(x, u):
        p, v = x[:, :2], x[:, 2:]
        command = clip_norm(u, max_speed)
        for _ in range(substeps):
            v = v + h * clip_norm((command - v) / time_constant, max_accel)
            p = p + h * v
        return torch.cat([p, v], dim=1)

    return dynamics


def state_cost_callable(cost: WeightedCost):
    """Wrap the rollout cost module as pytorch_mppi's ``running_cost(x (N, 4), u (N, 2)) -> (N,)``."""

    def running_cost(x, u):
        states = TensorDict({"robot_pos": x[:, :2]}, batch_size=x.shape[:1])
        return cost(Rollout(states, torch.zeros(x.shape[0], 1)), u)

    return running_cost


def _episode(controller, real, start: torch.Tensor, goal: torch.Tensor, clearance, config: Config) -> dict:
    """Close the loop on the real world until the goal or the time limit; returns the run's record."""
    real.reset(TensorDict({"robot_pos": start, "robot_vel": torch.zeros(2)}, batch_size=()))
    positions, solver_times = [start.clone()], []
    steps = int(round(config.max_time_s / config.dt))
    reached_at = None
    for step in range(steps):
        state = real.state
        began = time.perf_counter()
        action = controller(state)
        solver_times.append(time.perf_counter() - began)
        state, _ = real.step(action.reshape(2).float())
        positions.append(state["robot_pos"].clone())
        if (state["robot_pos"] - goal).norm() < config.goal_tolerance:
            reached_at = step + 1
            break
    path = torch.stack(positions)
    min_clearance = clearance.clearance(path).min().item()
    collided = min_clearance < 0
    return {
        "success": reached_at is not None and not collided,
        "time": None if reached_at is None else reached_at * config.dt,
        "path_length": (path[1:] - path[:-1]).norm(dim=-1).sum().item(),
        # the first call loads the Warp module / builds pytorch_mppi's buffers: excluded as warm-up
        "solver_time_ms": 1e3 * float(np.mean(solver_times[1:] if len(solver_times) > 1 else solver_times)),
        "min_clearance": min_clearance,
        "collided": collided,
        "path": path.numpy(),
    }


def _aiflow_controller(circles, goal, config: Config, seed: int):
    from physics.point_robot import DEFAULT_RANDOMISATION, PointRobot

    planner_worlds = PointRobot(
        config.num_samples,
        circles=circles,
        dt=config.dt,
        robot_radius=config.robot_radius,
        randomisation=DEFAULT_RANDOMISATION,
        device=config.device,
        seed=seed,
    )
    mppi = MPPI(
        planner_worlds,
        motion_cost(goal, circles, config),
        control_dim=2,
        num_samples=config.num_samples,
        horizon=config.horizon,
        noise_sigma=config.noise_sigma,
        sampler=config.sampler,
        num_knots=config.num_knots,
        beta=config.beta,
        u_min=-1.5,
        u_max=1.5,
        device=config.device,
        seed=seed,
        record=False,
    )
    return lambda state: mppi.command(state)


def _pytorch_mppi_controller(circles, goal, config: Config, seed: int):
    import pytorch_mppi

    torch.manual_seed(seed)
    mppi = pytorch_mppi.MPPI(
        torch_point_robot(config.dt),
        state_cost_callable(motion_cost(goal, circles, config)),
        nx=4,
        noise_sigma=config.noise_sigma**2 * torch.eye(2),
        num_samples=config.num_samples,
        horizon=config.horizon,
        lambda_=config.beta,
        u_min=torch.full((2,), -1.5),
        u_max=torch.full((2,), 1.5),
        device=config.device,
    )

    def command(state):
        x = torch.cat([state["robot_pos"], state["robot_vel"]])
        with torch.no_grad():
            return mppi.command(x)

    return command


def summarise_runs(records: list[dict], per_run: tuple[str, ...] = ("min_clearance",)) -> dict:
    """The motion-planning metrics of a list of runs (each a dict with ``success``, ``time``, ``path_length``,
    ``solver_time_ms``, ``collided`` and the ``per_run`` keys): success rate, time to goal and path length (means
    over successes), solver time and the ``per_run`` quantities (means over all runs), runs with a collision."""
    successes = [r for r in records if r["success"]]

    def mean(values):
        return float(np.mean(values)) if values else math.nan

    summary = {
        "success_rate": len(successes) / len(records),
        "time_to_goal": mean([r["time"] for r in successes]),
        "path_length": mean([r["path_length"] for r in successes]),
        "solver_time_ms": mean([r["solver_time_ms"] for r in records]),
    }
    summary.update({key: mean([r[key] for r in records]) for key in per_run})
    summary["collisions"] = int(sum(r["collided"] for r in records))
    return summary


TIMINGS = ("solver_time_ms",)  # wall-clock per control step: the only metric that differs between runs


def world(config: Config, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Start, goal and circles of trial ``index``: the ``index``-th world drawn from the generator seeded with
    ``config.seed`` (the earlier worlds are drawn again, a few microseconds each), so a trial's world depends on
    ``(seed, index)`` only."""
    generator = torch.Generator().manual_seed(config.seed)
    for _ in range(index + 1):
        drawn = random_world(generator, config.robot_radius)
    return drawn


def trial(config: Config, index: int) -> dict:
    """Trial ``index``: its world (:func:`world`) steered by each controller (planner seed ``seed * 1000 +
    index``); returns ``{controller: record}`` (see ``_episode``)."""
    from physics.point_robot import PointRobot

    torch.set_num_threads(1)
    start, goal, circles = world(config, index)
    real = PointRobot(1, circles=circles, dt=config.dt, robot_radius=config.robot_radius, device=config.device)
    clearance = CircleClearance(circles, config.robot_radius)
    controllers = {"aiflow": _aiflow_controller}
    if config.baseline:
        controllers["pytorch_mppi"] = _pytorch_mppi_controller
    return {
        name: _episode(make(circles, goal, config, config.seed * 1000 + index), real, start, goal, clearance, config)
        for name, make in controllers.items()
    }


def summarise(config: Config, records: list[dict]) -> dict:
    """Per-controller metrics of the trials' records (:func:`summarise_runs`); the figures of trial 0."""
    metrics = {name: summarise_runs([record[name] for record in records]) for name in records[0]}
    if config.out:
        _figures(Path(config.out), world(config, 0), records[0], config)
    return metrics


def run(config: Config) -> dict:
    """Run ``config.trials`` random worlds with each controller, one after the other (each timed on its own);
    returns per-controller metrics."""
    _bounds.check(config)
    return run_serial(sys.modules[__name__], config)


def _figures(out: Path, world, first_runs: dict, config: Config) -> None:
    from tasks._figures import trajectory_figure, trajectory_gif

    out.mkdir(parents=True, exist_ok=True)
    start, goal, circles = world
    from matplotlib.figure import Figure

    from tasks._figures import draw_scene

    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    draw_scene(ax, circles.numpy(), np.zeros((0, 5)), ARENA)
    for (name, record), colour in zip(first_runs.items(), ("b", "m"), strict=False):
        ax.plot(record["path"][:, 0], record["path"][:, 1], colour + "-", label=name)
    ax.plot(goal[0], goal[1], "g*", ms=14, label="goal")
    ax.plot(start[0], start[1], "ko", label="start")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("motion planning: run 1")
    fig.savefig(out / "trajectory.png", dpi=100)
    aiflow_path = first_runs["aiflow"]["path"]
    trajectory_figure(
        out / "trajectory_aiflow.png",
        aiflow_path,
        config.robot_radius,
        circles.numpy(),
        np.zeros((0, 5)),
        ARENA,
        goal.numpy(),
        "aiflow MPPI (Warp model)",
    )
    trajectory_gif(
        out / "run.gif",
        aiflow_path,
        config.robot_radius,
        circles.numpy(),
        np.zeros((0, 5)),
        ARENA,
        goal.numpy(),
    )
