"""Training and tuning.

* :mod:`aiflow.learn.autotune`: CMA-ES (batched candidates, optuna storage) and gradient tuning of MPPI cost
  weights, noise and temperature bounds.
* :mod:`aiflow.learn.uaic_tuning`: :class:`UAICTuner`, a Lightning module tuning the u-AIC's PID-prior log-gains
  and log-precisions by backprop through batched reaching episodes of the 2-DOF arm (:class:`ReachingGoals`).
* :mod:`aiflow.learn.gp_fit`: :class:`GPCameraFit`, the GP camera model's exact marginal likelihood maximised
  under a Lightning Trainer.

The Lightning-based classes are imported on first use (importing Lightning takes seconds).
"""

from __future__ import annotations

import importlib

_LAZY = {
    "GradientTuner": "aiflow.learn.autotune",
    "Parameter": "aiflow.learn.autotune",
    "TuningResult": "aiflow.learn.autotune",
    "tune_cmaes": "aiflow.learn.autotune",
    "UAICTuner": "aiflow.learn.uaic_tuning",
    "ReachingGoals": "aiflow.learn.uaic_tuning",
    "DifferentiablePIDPrior": "aiflow.learn.uaic_tuning",
    "SignedLogGain": "aiflow.learn.uaic_tuning",
    "reaching_loss": "aiflow.learn.uaic_tuning",
    "simulate_reaching": "aiflow.learn.uaic_tuning",
    "saturate": "aiflow.learn.uaic_tuning",
    "GPCameraFit": "aiflow.learn.gp_fit",
    "camera_readings": "aiflow.learn.gp_fit",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'aiflow.learn' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
