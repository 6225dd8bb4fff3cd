"""Bad settings thrown at the fault detector, the variance learner and the reaching-goal sampler (found by an
adversarial probe): each fails at the boundary naming the argument, where a zero-variance calibration crashed in
``linalg.inv``, a NaN learning rate gave NaN variances and a NaN goal box NaN goals."""

from __future__ import annotations

import math

import pytest
import torch

from aiflow.continuous import UAIC, OnlineVarianceLearner, ResidualDetector, chebyshev_threshold, variance_update
from aiflow.learn.uaic_tuning import ReachingGoals


@pytest.mark.parametrize(
    ("build", "error", "match"),
    [
        (lambda: chebyshev_threshold(0, 0.05), ValueError, "dimension: expected an int >= 1"),  # a 0 threshold
        (lambda: chebyshev_threshold(2.5, 0.05), ValueError, "dimension: expected an int >= 1"),
        (lambda: ResidualDetector([("q", 0)]), ValueError, r"sensors\['q'\] width: expected an int >= 1"),
        (lambda: ResidualDetector("q"), ValueError, r"sensors: expected at least one \(name, width\) pair"),
        (lambda: ResidualDetector([("q", 2)], ridge=math.nan), ValueError, "ridge: expected a finite number >= 0"),
        (lambda: ResidualDetector([("q", 2)], ridge=-1.0), ValueError, "ridge: expected a finite number >= 0"),
        (lambda: variance_update(torch.ones(2), torch.ones(3, 2), math.nan), ValueError, r"rate: expected .* \(0, 1\]"),
        (lambda: variance_update(torch.ones(2), torch.ones(3, 2), 1.5), ValueError, r"rate: expected .* \(0, 1\]"),
        (lambda: OnlineVarianceLearner(None), TypeError, "controller: expected an AIC, UAIC or StateEstimator"),
        (lambda: OnlineVarianceLearner(UAIC(), sensors=()), ValueError, "sensors: expected a non-empty list"),
        (lambda: ReachingGoals(goal_box=((math.nan, 0.0), (1.0, 1.0))), ValueError, "expected two finite"),
    ],
)
def test_bad_settings_are_named(build, error, match):
    with pytest.raises(error, match=match):
        build()


def test_calibrating_on_residuals_without_spread_is_named_instead_of_a_singular_inverse():
    samples = torch.full((50, 2), 0.3, dtype=torch.float64)  # noise-free: the ridge, scaled by the mean variance, is 0
    with pytest.raises(ValueError, match="samples: residual component 0 does not vary over the 50 samples"):
        ResidualDetector([("q", 2)]).calibrate(samples)
    with pytest.raises(ValueError, match="residual component 1 does not vary"):  # no ridge: one flat component
        samples[:, 0] = torch.randn(50, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        ResidualDetector([("q", 2)], ridge=0.0).calibrate(samples)
    detector = ResidualDetector([("q", 2)])
    detector.calibrate(samples)  # one flat component, the default ridge: regularised, as before
    assert detector.calibrated and bool(torch.isfinite(detector.inverses).all())
