"""A differential-drive robot pushes the box to a goal pose among obstacles (thesis ch. 6, 18.3 s).

Same scene, cost terms, success rule and metrics as ``omni-push`` (:mod:`tasks._push`), with the Warp
:class:`~physics.diffdrive.DiffDrivePush` (inputs ``(v, omega)``, no sideways motion) as the model and real world.
Thesis tuning w_t 0.1, w_Op 2, w_Or 3, w_a 0.6, w_c 100, T 12, K 400; the goal term is strengthened as for the
omni base (see ``WEIGHTS``).

Metrics for the case ``box_A``: ``success_rate``, ``time_s``, ``final_pos_error``, ``final_ori_error``,
``contact_rate``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from tasks import _bounds, omni_push
from tasks._bounds import DEVICE, MAX_HORIZON, MAX_SAMPLES, MAX_TIME_S, at_most, bounded
from tasks._push import PushCase, push_figures, summarise
from tasks.omni_push import ROLLOUT_THREADS

NAME = "diffdrive-push"
DESCRIPTION = "differential-drive robot pushes a box to a goal pose (MPPI on Warp worlds)"

THESIS_WEIGHTS = {"w_t": 0.1, "w_Op": 2.0, "w_Or": 3.0, "w_a": 0.6, "w_c": 100.0}
WEIGHTS = {"w_t": 0.1, "w_Op": 6.0, "w_Or": 2.0, "w_a": 0.6, "w_c": 100.0}


def cases(weights: dict | None = None) -> dict[str, PushCase]:
    """The box scene of ``omni-push`` pose A, pushed by the differential drive."""
    box = omni_push.cases()["box_A"]
    return {"box_A": PushCase(**{**box.__dict__, "weights": weights or WEIGHTS})}


@dataclass
class Config:
    seed: int = 0
    trials: int = 10
    out: str | None = None
    num_samples: int = bounded(400, ge=4, le=MAX_SAMPLES)
    horizon: int = bounded(12, ge=1, le=MAX_HORIZON)
    dt: float = bounded(0.04, gt=0, le=1)
    noise_sigma: tuple[float, ...] = bounded((0.4, 0.8), length=2, ge=0, le=100)
    eta_min_fraction: float = bounded(0.05, gt=0, le=1)
    eta_max_fraction: float = bounded(0.10, gt=0, le=1)
    max_speed: float = bounded(0.35, gt=0, le=100)
    max_time_s: float = bounded(40.0, gt=0, le=MAX_TIME_S)
    jitter: float = bounded(0.02, ge=0, le=1)
    device: str = "cpu"
    rollout_threads: int = bounded(1, ge=1, le=1024)

    rules = (at_most("dt", "max_time_s"), at_most("eta_min_fraction", "eta_max_fraction"), DEVICE, ROLLOUT_THREADS)


def run(config: Config) -> dict:
    _bounds.check(config)
    torch.set_num_threads(1)
    metrics = {}
    for name, case in cases().items():
        result = omni_push.run_case(case, config, drive="diffdrive")
        metrics[name] = summarise(result, case)
        if config.out:
            out = Path(config.out)
            out.mkdir(parents=True, exist_ok=True)
            push_figures(out, case, result, f"differential drive push {name}")
    return metrics
