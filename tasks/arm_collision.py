"""Randomised reaching with blocking collisions (Pezzato's thesis, Table 4.1): AIC vs u-AIC, batched."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from aiflow.continuous import AIC, UAIC, PIDPrior
from physics.arm2dof import ArmSensors, BlockingCollision, TwoLinkArm
from tasks import _bounds
from tasks._arm import initial_state, step_response_metrics
from tasks._bounds import MAX_TIME_S, at_most, bounded

NAME = "arm-collision"
DESCRIPTION = "2-DOF arm: 100 random reaches per controller, with and without a 1-3 s blocking collision"


@dataclass
class Config:
    """Settings of the randomised collision study (``aiflow run arm-collision key=value``)."""

    seed: int = 0
    trials: int = 100
    out: str | None = None
    duration: float = bounded(20.0, gt=0, le=MAX_TIME_S)
    dt: float = bounded(1e-3, gt=0, le=1)
    collision_start_max: float = bounded(3.0, ge=0, le=MAX_TIME_S)
    collision_duration: tuple[float, float] = bounded((1.0, 3.0), length=2, ge=0, le=MAX_TIME_S, ordered=True)
    #: u-AIC integral: 0.1 K_i with K_i = 1.5 (randomised study); limits cover the largest gravity torques
    #: (34 N m, 11 N m) with margin: 0.15 * (300, 100) = (45, 15) N m
    integral_gain: float = bounded(0.15, ge=0, le=1e3)
    integral_limit: tuple[float, float] = bounded((300.0, 100.0), length=2, ge=0, le=1e6)
    #: precision of the u-AIC's Euler prediction relative to the (unit) sensor precisions. With 1 (all precisions I)
    #: the belief is a 50/50 blend of prediction and reading and its RMSE is 0.58 sigma_q = 6.0e-4 rad; trusting the
    #: 1 kHz kinematic prediction 4x gives 3.7e-4 rad (thesis: 4.4e-4), without changing the control law.
    uaic_state_precision: float = bounded(4.0, gt=0, le=1e9)

    rules = (at_most("dt", "duration"),)


def make_controllers(config: Config) -> dict[str, torch.nn.Module]:
    """The AIC with the authors' settings (precisions I, k_mu = 200, k_a = 500) and the u-AIC (Kp = 250,
    Kd = [[100, 0], [20, 0]], clamped integral, Euler prediction with precision ``uaic_state_precision``)."""
    pid = PIDPrior(2, integral_gain=config.integral_gain, integral_limit=config.integral_limit)
    uaic = UAIC(dt=config.dt, controller=pid, state_precision=config.uaic_state_precision)
    return {"aic": AIC(dt=config.dt), "uaic": uaic}


def scenario(config: Config, generator: torch.Generator) -> tuple[torch.Tensor, BlockingCollision]:
    """Random goals ``(2B, 2)`` (the first B without, the last B with a collision) and the collision windows."""
    low = torch.tensor([-1.2, 0.3], dtype=torch.float64)
    high = torch.tensor([-0.2, 1.0], dtype=torch.float64)
    goals = low + (high - low) * torch.rand(config.trials, 2, dtype=torch.float64, generator=generator)
    start = config.collision_start_max * torch.rand(config.trials, dtype=torch.float64, generator=generator)
    low_d, high_d = config.collision_duration
    duration = low_d + (high_d - low_d) * torch.rand(config.trials, dtype=torch.float64, generator=generator)
    never = torch.full_like(start, torch.inf)
    collision = BlockingCollision(torch.cat((never, start)), torch.cat((torch.zeros_like(start), duration)))
    return torch.cat((goals, goals)), collision


def simulate(config: Config, controller: torch.nn.Module, goals: torch.Tensor, collision: BlockingCollision, seed: int):
    """Closed loop of 2B arms; returns ``time (T,)``, ``q``, ``belief``, ``torque`` ``(T, 2B, 2)``, ``blocked``."""
    batch = goals.shape[0]
    arm = TwoLinkArm(batch, dt=config.dt)
    sensors = ArmSensors(generator=torch.Generator().manual_seed(seed))
    state = initial_state(batch)
    controller.reset(state.q.clone())
    log = {"q": [], "belief": [], "torque": [], "blocked": [], "integral": []}
    with torch.no_grad():
        for k in range(int(round(config.duration / config.dt))):
            time = k * config.dt
            blocked = collision.blocked(time)
            readings = sensors.read(arm, state, time)
            torque = controller.step({"q": readings["q"], "qd": readings["qd"]}, goals)
            state = arm.integrate(state, torque, blocked)
            log["q"].append(state.q)
            log["belief"].append(controller.belief[:, 0].clone())
            log["torque"].append(torque)
            log["blocked"].append(blocked)
            if isinstance(controller, UAIC):
                log["integral"].append(controller.controller.integral.clone())
    out = {key: torch.stack(value) for key, value in log.items() if value}
    out["time"] = torch.arange(len(out["q"]), dtype=torch.float64) * config.dt
    return out


def summarise(run: dict, goals: torch.Tensor, reference_time: torch.Tensor, rows: slice) -> dict:
    """``e_ss``, ``t_s`` [s], ``os`` [%] (after ``reference_time``, relative to the reaching step from the start)
    and belief ``rmse`` per joint, averaged over the arms in ``rows``."""
    time, q = run["time"], run["q"][:, rows]
    goal = goals[rows]
    step = step_response_metrics(time, q, goal, reference_time[rows])
    start = q.new_tensor((-torch.pi / 2, 0.0))
    size = (goal - start).abs()
    direction = torch.sign(goal - start)
    after = time[:, None] >= reference_time[rows][None]
    beyond = torch.where(after[..., None], (q - goal[None]) * direction[None], torch.zeros_like(q)).amax(0)
    overshoot = 100 * beyond.clamp_min(0) / size
    rmse = (run["belief"][:, rows] - q).square().mean(0).sqrt()
    return {
        "e_ss": step["e_ss"].mean(0).tolist(),
        "t_s": step["t_s"].mean(0).tolist(),
        "os": overshoot.mean(0).tolist(),
        "rmse": rmse.mean(0).tolist(),
    }


def run(config: Config) -> dict:
    """``aic``, ``uaic``, ``aic_collision``, ``uaic_collision``: each ``e_ss``, ``t_s``, ``os``, ``rmse`` per joint."""
    _bounds.check(config)
    generator = torch.Generator().manual_seed(config.seed)
    goals, collision = scenario(config, generator)
    release = torch.where(torch.isfinite(collision.start), collision.start + collision.duration, 0.0)
    metrics, runs = {}, {}
    free, blocked = slice(0, config.trials), slice(config.trials, 2 * config.trials)
    for name, controller in make_controllers(config).items():
        result = simulate(config, controller, goals, collision, seed=config.seed + 1)
        runs[name] = result
        metrics[name] = summarise(result, goals, release, free)
        metrics[f"{name}_collision"] = summarise(result, goals, release, blocked)
    if config.out:
        _figure(runs, goals, collision, config, Path(config.out))
    return metrics


def _figure(runs: dict, goals: torch.Tensor, collision: BlockingCollision, config: Config, out: Path) -> None:
    from matplotlib.figure import Figure

    out.mkdir(parents=True, exist_ok=True)
    arm = config.trials  # first arm with a collision
    fig = Figure(figsize=(8, 6))
    axes = fig.subplots(2, 1, sharex=True)
    for name, result in runs.items():
        t = result["time"].numpy()
        axes[0].plot(t, result["q"][:, arm, 0].numpy(), label=f"{name} q1")
        axes[1].plot(t, result["torque"][:, arm, 0].numpy(), label=f"{name} u1")
    axes[0].axhline(float(goals[arm, 0]), color="k", ls="--", lw=0.8)
    for ax in axes:
        ax.axvspan(float(collision.start[arm]), float(collision.start[arm] + collision.duration[arm]), alpha=0.2)
        ax.legend()
    axes[0].set_ylabel("joint 1 [rad]")
    axes[1].set_ylabel("torque 1 [N m]")
    axes[1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(out / "collision_response.png", dpi=100)
