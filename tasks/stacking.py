"""Reactive cube stacking on the Panda with the Franka Hand: a behaviour tree asks for a placed cube, the Active
Inference planner sequences reach -> pick -> pre-place -> place from symbolic observations of the continuous state,
M3P2I executes each step on batched Newton worlds (C. Pezzato's thesis, ch. 7, Table 7.3; Zhang, Pezzato,
Trevisan, Salmi et al., "Multi-Modal MPPI and Active Inference for Reactive Task and Motion Planning", RA-L 2024).

Cases (``case=``): ``vanilla``; ``disturbed`` (cube A moved once at a random time before the grasp, and taken out
of the hand once after it); ``shelf`` (a plate above cube A: top and side reach sampled in parallel as two M3P2I
modes); ``shelf-top`` (the ablation: the single top grasp with the multimodal set's total number of samples);
``all`` runs the four. Skills, observers, costs and the grasp model: :mod:`tasks._stacking`,
:mod:`aiflow.mppi.costs.stacking`, :mod:`physics.newton.gripper`.

Metrics per case: ``success_rate``, ``position_error`` (placed cube vs its target, mean over successes, m),
``time_s`` (mean over successes), ``replans`` (mean per trial: planner switches to an earlier action of the
reach -> place chain), ``trials``, ``wall_s``, and for ``shelf`` the ``mode_share`` of top and side (fraction of the
reach steps in which each mode held most of the global weight).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from tasks import _bounds
from tasks._bounds import MAX_HORIZON, MAX_SAMPLES, MAX_TIME_S, at_most, bounded
from tasks._stacking import CASES, THESIS, run_episodes, summarise

NAME = "stacking"
DESCRIPTION = "reactive cube stacking: Active Inference planner + M3P2I, Panda with gripper on Newton (Table 7.3)"


@dataclass
class Config:
    """``case``: a case name, a comma-separated list or ``all``; ``samples_per_mode`` K per M3P2I mode (the
    single-grasp ablation ``shelf-top`` uses ``single_mode_factor`` times as many, the multimodal case's total:
    ``tasks._stacking.case_samples``); noise std of the joint velocities [rad/s] and of the (here
    overridden) opening rate [m/s]; per-mode and, with several modes, global bounds of the effective sample count
    eta of the MPPI weights, counts clamped to the samples they weigh
    (:func:`tasks._newton_arm.effective_sample_bounds`: a share of K would blend more samples, and so flatten the
    command, as K grows); ``weights`` overrides of
    :data:`aiflow.mppi.costs.stacking.STACKING_WEIGHTS`."""

    seed: int = 0
    trials: int = 50
    out: str | None = None
    case: str = bounded("vanilla", subset_of=(*CASES, "all"))
    samples_per_mode: int = bounded(192, ge=4, le=MAX_SAMPLES)
    single_mode_factor: int = bounded(2, ge=1, le=100)
    horizon: int = bounded(6, ge=1, le=MAX_HORIZON)
    dt: float = bounded(0.04, gt=0, le=1)
    planner_hz: float = bounded(5.0, gt=0, le=1000)
    joint_sigma: float = bounded(0.25, gt=0, le=100)
    finger_sigma: float = bounded(0.1, gt=0, le=100)
    eta_bounds: tuple[float, float] = bounded((10.0, 20.0), length=2, ge=1, le=MAX_SAMPLES, ordered=True)
    global_eta_bounds: tuple[float, float] = bounded((4.0, 10.0), length=2, ge=1, le=MAX_SAMPLES, ordered=True)
    alpha_u: float = bounded(0.98, gt=0, le=1)
    max_time_s: float = bounded(20.0, gt=0, le=MAX_TIME_S)
    collision_force: float = bounded(5.0, gt=0, le=1e6)
    rollout_threads: int = bounded(2, ge=1, le=1024)
    #: XPBD sub-steps per control period of the real worlds (the planner worlds: 2; tasks._stacking docstring)
    real_substeps: int = bounded(4, ge=1, le=100)
    weights: dict = field(default_factory=dict)
    gif: bool = True

    rules = (at_most("dt", "max_time_s"), at_most("rollout_threads", "samples_per_mode"))


def run(config: Config) -> dict:
    """Run the cases of ``config`` (``config.trials`` episodes each, batched) and return ``{case: metrics}``;
    figures and the GIF go to ``config.out``."""
    torch.set_num_threads(1)
    _bounds.check(config)
    names = [name for name in config.case.split(",") if name]
    names = list(CASES) if "all" in names else list(dict.fromkeys(names))
    metrics, results = {}, {}
    for name in names:
        clock = time.perf_counter()
        result = run_episodes(config, CASES[name], config.trials)
        metrics[name] = {**summarise(result, CASES[name].multimodal), "wall_s": time.perf_counter() - clock}
        if name in THESIS:
            metrics[name]["thesis_position_error"] = THESIS[name]["position_error"]
        results[name] = result
    if config.out:
        out = Path(config.out)
        out.mkdir(parents=True, exist_ok=True)
        figures(out, results, config)
    return metrics


def figures(out: Path, results: dict, config: Config) -> None:
    """Per case: the 3-D trajectory of the fingertip centre and cube A (trial 0), the planner's action over time
    (trial 0, and the fraction of running trials per action); a GIF of trial 0 of ``disturbed`` (else the first
    case)."""
    from matplotlib.figure import Figure

    from tasks._stacking import CUBE_B, HALF, SHELF, TARGET

    order = ["reach(A)", "reachSide(A)", "pick(A)", "prePlace(A)", "place(A)"]
    for name, result in results.items():
        rows = result["trajectory"][:, 0]
        fig = Figure(figsize=(5, 4.5))
        ax = fig.add_subplot(projection="3d")
        ax.plot(rows[:, 0], rows[:, 1], rows[:, 2], "b-", lw=1, label="fingertip centre")
        ax.plot(rows[:, 3], rows[:, 4], rows[:, 5], "r-", lw=1.5, label="cube A")
        ax.scatter(*CUBE_B, marker="s", s=60, color="0.4", label="cube B")
        ax.scatter(*TARGET[:3], marker="*", s=100, color="tab:green", label="target")
        if CASES[name].shelf:
            ax.scatter(*SHELF.position, marker="_", s=400, color="k", label="shelf")
        ax.set_xlim(0.2, 0.8)
        ax.set_ylim(-0.3, 0.3)
        ax.set_zlim(0.0, 0.5)
        ok = bool(result["success"][0])
        ax.set_title(f"{name}: {'placed' if ok else 'not placed'} in {float(result['time_s'][0]):.1f} s", fontsize=9)
        ax.legend(fontsize=7, loc="upper left")
        fig.tight_layout()
        fig.savefig(out / f"trajectory_{name}.png", dpi=90)

        actions = np.array(result["actions"])  # (steps, E)
        time_axis = np.arange(len(actions)) * config.dt
        fig = Figure(figsize=(6, 4))
        (top, bottom) = fig.subplots(2, 1, sharex=True)
        level = np.array([order.index(a) if a in order else np.nan for a in actions[:, 0]], dtype=float)
        top.step(time_axis, level, where="post")
        top.set_yticks(range(len(order)), order, fontsize=7)
        top.set_title(f"{name}: planner action (trial 0)", fontsize=9)
        for action in order:
            fraction = (actions == action).mean(1)
            if fraction.any():
                bottom.plot(time_axis, fraction, label=action)
        bottom.set_xlabel("time (s)")
        bottom.set_ylabel("fraction of trials")
        bottom.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"actions_{name}.png", dpi=90)
    if config.gif and results:
        name = "disturbed" if "disturbed" in results else next(iter(results))
        _gif(out / f"stacking_{name}.gif", results[name], name, HALF, config.dt)


def _gif(path: Path, result: dict, name: str, half: float, dt: float, max_frames: int = 60) -> None:
    """3-D GIF of trial 0: the fingertip centre's path so far, cube A (box outline) and cube B."""
    from matplotlib import animation
    from matplotlib.figure import Figure

    from tasks._newton_arm import _box_edges
    from tasks._stacking import CUBE_B

    rows = result["trajectory"][:, 0]
    end = int(np.argmax(np.array(result["actions"])[:, 0] == "")) or len(rows)
    rows = rows[:end]
    fig = Figure(figsize=(4.5, 4.5))
    ax = fig.add_subplot(projection="3d")
    for edge in _box_edges(CUBE_B, 0.0, (half, half, half)):
        ax.plot(edge[:, 0], edge[:, 1], edge[:, 2], color="0.4")
    ax.set_xlim(0.2, 0.8)
    ax.set_ylim(-0.3, 0.3)
    ax.set_zlim(0.0, 0.5)
    artists = []
    frames = np.unique(np.linspace(0, len(rows) - 1, min(max_frames, len(rows))).astype(int))

    def update(i):
        for artist in artists:
            artist.remove()
        artists.clear()
        artists.extend(ax.plot(rows[: i + 1, 0], rows[: i + 1, 1], rows[: i + 1, 2], "b-", lw=1))
        artists.extend(ax.plot([rows[i, 0]], [rows[i, 1]], [rows[i, 2]], "bo", ms=4))
        colour = "tab:orange" if rows[i, 7] > 0.5 else "tab:red"
        for edge in _box_edges(rows[i, 3:6], 0.0, (half, half, half)):
            artists.extend(ax.plot(edge[:, 0], edge[:, 1], edge[:, 2], color=colour))
        ax.set_title(f"{name}: t = {i * dt:.2f} s, {result['actions'][i][0]}", fontsize=9)
        return artists

    movie = animation.FuncAnimation(fig, update, frames=frames, blit=False)
    movie.save(path, writer=animation.PillowWriter(fps=10))
