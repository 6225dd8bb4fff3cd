"""Online learning of the encoder variance with the AIC and the u-AIC from a start away from the goal (Baioumy,
Pezzato et al., IROS 2022): the u-AIC's estimate converges near the true sensor variance, the AIC's does not."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from aiflow.continuous import AIC, UAIC, OnlineVarianceLearner, PIDPrior
from physics.arm2dof import ArmSensors, TwoLinkArm
from tasks import _bounds
from tasks._arm import NOISE, initial_state
from tasks._bounds import MAX_TIME_S, at_most, bounded

NAME = "precision-learning"
DESCRIPTION = "2-DOF arm: encoder variance learned online by the AIC and the u-AIC vs the true variance"


@dataclass
class Config:
    """Settings of the precision-learning run (``aiflow run precision-learning key=value``)."""

    seed: int = 0
    trials: int = 8
    out: str | None = None
    duration: float = bounded(10.0, gt=0, le=MAX_TIME_S)
    dt: float = bounded(1e-3, gt=0, le=1)
    goal: tuple[float, float] = bounded((-0.2, 0.5), length=2, ge=-2 * math.pi, le=2 * math.pi)
    #: initial belief about the encoder variance (far from the true 1e-6)
    initial_variance: float = bounded(1.0, gt=0, le=1e6)

    rules = (at_most("dt", "duration"),)


def controllers(config: Config) -> dict[str, torch.nn.Module]:
    """AIC with the authors' settings; u-AIC whose prediction is trusted (position prior precision 1e8) and whose
    velocity sensor precision matches its noise, so that its belief is a smoothed, unbiased state estimate."""
    velocity_precision = 1.0 / NOISE["qd"] ** 2
    return {
        "aic": AIC(dt=config.dt, sensor_precision=((1 / config.initial_variance,) * 2, (1.0, 1.0))),
        "uaic": UAIC(
            dt=config.dt,
            sensor_precision={"q": 1 / config.initial_variance, "qd": velocity_precision},
            state_precision=((1e8, 1e8), (velocity_precision, velocity_precision)),
            # the randomised study's integral (0.1 K_i, K_i = 1.5) removes the gravity offset within the run
            controller=PIDPrior(2, integral_gain=0.15, integral_limit=(300.0, 100.0)),
        ),
    }


def simulate(config: Config, name: str, controller: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Run ``config.trials`` arms from the start towards the goal while learning; returns the variance history
    ``(T, 2)`` and the trajectories."""
    generator = torch.Generator().manual_seed(config.seed)
    arm = TwoLinkArm(config.trials, dt=config.dt)
    sensors = ArmSensors(generator=generator)
    state = initial_state(config.trials)
    controller.reset(state.q.clone())
    learner = OnlineVarianceLearner(controller, ("q",))
    goal = torch.tensor(config.goal, dtype=torch.float64)
    history, positions = [], []
    with torch.no_grad():
        for k in range(int(round(config.duration / config.dt))):
            readings = sensors.read(arm, state, k * config.dt)
            torque = controller.step(readings, goal)
            history.append(learner.update(readings)["q"].clone())
            state = arm.integrate(state, torque)
            positions.append(state.q)
    return {"variance": torch.stack(history), "q": torch.stack(positions)}


def run(config: Config) -> dict:
    """Per controller: learned encoder variance per joint, its ratio to the true variance, final position error."""
    _bounds.check(config)
    true_variance = NOISE["q"] ** 2
    metrics: dict = {"true_variance": true_variance}
    runs = {}
    for name, controller in controllers(config).items():
        result = simulate(config, name, controller)
        runs[name] = result
        learned = result["variance"][-1]
        goal = torch.tensor(config.goal, dtype=torch.float64)
        metrics[name] = {
            "learned_variance": learned.tolist(),
            "ratio_to_true": (learned / true_variance).tolist(),
            "final_position_error": (goal - result["q"][-1]).abs().mean(0).tolist(),
        }
    if config.out:
        from matplotlib.figure import Figure

        out = Path(config.out)
        out.mkdir(parents=True, exist_ok=True)
        fig = Figure(figsize=(7, 4))
        ax = fig.subplots()
        t = torch.arange(len(runs["aic"]["variance"])) * config.dt
        for name, result in runs.items():
            for joint in range(2):
                ax.loglog(t[1:].numpy(), result["variance"][1:, joint].numpy(), label=f"{name} joint {joint + 1}")
        ax.axhline(true_variance, color="k", ls="--", label="true variance")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("learned encoder variance s_y")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "learned_variance.png", dpi=100)
    return metrics
