"""End-to-end learning of the u-AIC: gains of the PID prior and log-precisions tuned by gradient descent through
batched, differentiable reaching episodes of the 2-DOF arm, then default vs tuned on held-out goals.

Default controller: the u-AIC of ``tasks/arm_collision.py`` (the authors' 2-DOF settings: K_p = 250,
K_d = [[100, 0], [20, 0]], 0.1 K_i = 0.15, integral limit (300, 100), all precisions 1). The plant adds a smooth
actuator saturation ``u_max tanh(mu_u / u_max)`` (both controllers run on it). Loss ``L = E_track + lambda E_os``
(:func:`aiflow.learn.uaic_tuning.reaching_loss`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import torch

from aiflow.learn.uaic_tuning import ReachingGoals, UAICTuner
from tasks import _bounds
from tasks._bounds import MAX_TIME_S, MAX_WEIGHT, at_most, bounded
from tasks.arm_collision import Config as CollisionConfig
from tasks.arm_collision import make_controllers

NAME = "uaic-tuning"
DESCRIPTION = "2-DOF arm: u-AIC gains and precisions learned by backprop through batched reaches; default vs tuned"


@dataclass
class Config:
    """Settings of the tuning run (``aiflow run uaic-tuning key=value``)."""

    seed: int = 0
    #: held-out reaching tasks (drawn with seed + 1, evaluated on sensor noise of seed + 2)
    trials: int = 64
    out: str | None = None
    train_goals: int = bounded(64, ge=1, le=100_000)
    batch_size: int = bounded(16, ge=1, le=100_000)
    epochs: int = bounded(4, ge=1, le=10_000)
    duration: float = bounded(2.0, gt=0, le=MAX_TIME_S)
    dt: float = bounded(1e-3, gt=0, le=1)
    learning_rate: float = bounded(0.1, gt=0, le=1e3)
    overshoot_weight: float = bounded(10.0, ge=0, le=MAX_WEIGHT)
    torque_limit: float = bounded(400.0, gt=0, le=1e6)

    rules = (at_most("dt", "duration"),)


def default_controller(config: Config) -> torch.nn.Module:
    """The u-AIC of the collision study (the authors' 2-DOF settings), at the control period ``config.dt``."""
    return make_controllers(CollisionConfig(dt=config.dt))["uaic"]


def run(config: Config) -> dict:
    """``default`` and ``tuned`` (held-out ``tracking_rmse`` [rad], ``overshoot`` [rad], ``loss``, plus
    ``final_error`` and ``peak_torque`` per joint), the relative
    ``loss_reduction``, ``train_time_s``, per-step ``train_loss``, and the ``parameters`` before and after."""
    _bounds.check(config)
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    data = ReachingGoals(
        train_size=config.train_goals, held_out_size=config.trials, batch_size=config.batch_size, seed=config.seed
    )
    tuner = UAICTuner(
        default_controller(config),
        duration=config.duration,
        torque_limit=config.torque_limit,
        overshoot_weight=config.overshoot_weight,
        learning_rate=config.learning_rate,
        seed=config.seed,
    )
    evaluation_seed = config.seed + 2
    default_terms, default_run = tuner.evaluate(*data.held_out, seed=evaluation_seed)
    default_terms.update(_response(default_run, data.held_out[1]))
    default_parameters = tuner.parameter_values()
    trainer = L.Trainer(
        max_epochs=config.epochs,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    began = time.perf_counter()
    trainer.fit(tuner, data)
    train_time = time.perf_counter() - began
    tuned_terms, tuned_run = tuner.evaluate(*data.held_out, seed=evaluation_seed)
    tuned_terms.update(_response(tuned_run, data.held_out[1]))
    metrics = {
        "default": default_terms,
        "tuned": tuned_terms,
        "loss_reduction": 1.0 - tuned_terms["loss"] / default_terms["loss"],
        "train_time_s": train_time,
        "train_steps": len(tuner.history),
        "train_loss": [step["loss"] for step in tuner.history],
        "parameters": {"default": default_parameters, "tuned": tuner.parameter_values()},
    }
    if config.out:
        _figure(tuner, data, default_run, tuned_run, metrics, Path(config.out))
    return metrics


def _response(run: dict, goal: torch.Tensor) -> dict:
    """Beyond the loss: ``final_error`` [rad] (|q_T - q_g| per joint) and ``peak_torque`` [N m] (max_t |u| per
    joint), each averaged over the arms."""
    return {
        "final_error": (run["q"][-1] - goal).abs().mean(0).tolist(),
        "peak_torque": run["torque"].abs().amax(0).mean(0).tolist(),
    }


def _figure(tuner: UAICTuner, data: ReachingGoals, default_run: dict, tuned_run: dict, metrics: dict, out: Path):
    from matplotlib.figure import Figure

    out.mkdir(parents=True, exist_ok=True)
    start, goal = data.held_out
    time_axis = torch.arange(1, tuner.steps + 1, dtype=torch.float64) * tuner.controller.dt
    arm = 0  # first held-out reach
    fig = Figure(figsize=(12, 4.5))
    axes = fig.subplots(1, 2)
    axes[0].plot(range(1, len(metrics["train_loss"]) + 1), metrics["train_loss"], "o-", label="training batch")
    axes[0].axhline(metrics["default"]["loss"], color="C3", ls="--", label="held-out, default")
    axes[0].axhline(metrics["tuned"]["loss"], color="C2", ls="--", label="held-out, tuned")
    axes[0].set_xlabel("training step")
    axes[0].set_ylabel("loss  E_track + lambda E_os")
    axes[0].legend()
    for joint, style in ((0, "-"), (1, ":")):
        axes[1].plot(time_axis, default_run["q"][:, arm, joint], "C3" + style, label=f"default q{joint + 1}")
        axes[1].plot(time_axis, tuned_run["q"][:, arm, joint], "C2" + style, label=f"tuned q{joint + 1}")
        axes[1].axhline(float(goal[arm, joint]), color="k", ls="--", lw=0.8)
    axes[1].set_xlabel("time [s]")
    axes[1].set_ylabel("joint position [rad]")
    axes[1].set_title("held-out reach (goal dashed)")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(out / "uaic_tuning.png", dpi=100)
