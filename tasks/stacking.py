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

from tasks._stacking import CASES, THESIS, run_episodes, summarise

NAME = "stacking"
DESCRIPTION = "reactive cube stacking: Active Inference planner + M3P2I, Panda with gripper on Newton (Table 7.3)"


@dataclass
class Config:
    seed: int = 0
    trials: int = 50
    out: str | None = None
    case: str = "vanilla"
    samples_per_mode: int = 24
    single_mode_factor: int = 2
    horizon: int = 6
    dt: float = 0.04
    planner_hz: float = 5.0
    joint_sigma: float = 0.25
    finger_sigma: float = 0.1
    alpha_u: float = 0.98
    max_time_s: float = 15.0
    collision_force: float = 5.0
    weights: dict = field(default_factory=dict)
    gif: bool = True


def run(config: Config) -> dict:
    torch.set_num_threads(1)
    names = list(CASES) if config.case == "all" else config.case.split(",")
    unknown = [name for name in names if name not in CASES]
    if unknown:
        raise ValueError(f"case: unknown {unknown}; expected one of {sorted(CASES)} or 'all'")
    if config.trials < 1:
        raise ValueError(f"trials: expected >= 1, got {config.trials}")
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
