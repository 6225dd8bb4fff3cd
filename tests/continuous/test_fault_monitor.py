import math

import pytest
import torch

from aiflow.continuous import UAIC, ResidualDetector, StateEstimator, chebyshev_threshold, mahalanobis
from aiflow.continuous.fault import FaultMonitor


def test_mahalanobis_distance_matches_its_definition():
    covariance = torch.tensor([[2.0, 0.3], [0.3, 0.5]], dtype=torch.float64)
    residual = torch.tensor([[1.0, -1.0]], dtype=torch.float64)
    mean = torch.tensor([0.2, 0.1], dtype=torch.float64)
    deviation = residual[0] - mean
    expected = math.sqrt(float(deviation @ torch.linalg.inv(covariance) @ deviation))
    assert float(mahalanobis(residual, mean, torch.linalg.inv(covariance))[0]) == pytest.approx(expected)


def test_chebyshev_threshold_is_dimension_over_alpha_and_checks_alpha():
    assert chebyshev_threshold(6, 0.05) == pytest.approx(120.0)
    with pytest.raises(ValueError, match="alpha"):
        chebyshev_threshold(6, 1.5)


def test_calibrated_detector_accepts_healthy_and_flags_shifted_residuals():
    generator = torch.Generator().manual_seed(0)
    detector = ResidualDetector([("a", 2), ("b", 1)], alpha=0.05)
    healthy = torch.randn(5000, 3, dtype=torch.float64, generator=generator) * torch.tensor([1e-3, 2e-3, 1e-2])
    detector.calibrate(healthy)
    distance, _ = detector.distance(healthy[:1000])
    assert (distance < 1).all()
    shifted = healthy[:10] + torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64)
    distance, per_sensor = detector.distance(shifted)
    assert (distance > 1).all() and (per_sensor[:, 0] > per_sensor[:, 1]).all()


def test_nan_residual_gives_infinite_distance():
    detector = ResidualDetector([("a", 1)], alpha=0.1)
    detector.calibrate(torch.randn(100, 1, dtype=torch.float64))
    distance, _ = detector.distance(torch.tensor([[math.nan]], dtype=torch.float64))
    assert math.isinf(float(distance[0]))


def _monitored_uaic(batch: int = 1, recover: bool | torch.Tensor = True):
    """A u-AIC with its monitor, calibrated on 200 healthy steps and reset for ``batch`` arms at rest."""
    controller = UAIC(sensor_precision={"q": 1e6, "qd": 1e6})
    proprioceptive = StateEstimator(sensors={"q": controller.sensors["q"], "qd": controller.sensors["qd"]})
    visual = StateEstimator(sensors={"qd": controller.sensors["qd"]})
    monitor = FaultMonitor(controller, proprioceptive, visual, visual_sensors=("qd",), confirm_steps=1, recover=recover)
    start = torch.tensor([[-math.pi / 2, 0.0]], dtype=torch.float64).expand(batch, 2).clone()
    for estimator in (controller, monitor.proprioceptive, monitor.visual):
        estimator.reset(start)
    generator = torch.Generator().manual_seed(1)
    samples = {"controller": [], "proprioceptive": [], "visual": []}
    with torch.no_grad():
        for _ in range(200):
            readings = {
                "q": start + 1e-3 * torch.randn(batch, 2, generator=generator, dtype=torch.float64),
                "qd": 1e-3 * torch.randn(batch, 2, generator=generator, dtype=torch.float64),
            }
            torque = controller.step(readings, start)
            monitor.update_estimators(readings, torque)
            for key, value in monitor.residuals(readings).items():
                samples[key].append(value)
        monitor.calibrate({key: torch.cat(value) for key, value in samples.items()})
        monitor.reset_monitor(batch)
    return controller, monitor, start


def test_nan_reading_is_a_flagged_fault_not_a_nan_torque():
    controller, monitor, start = _monitored_uaic()
    with torch.no_grad():
        bad = {"q": torch.tensor([[math.nan, 0.0]], dtype=torch.float64), "qd": torch.zeros(1, 2, dtype=torch.float64)}
        torque = controller.step(bad, start)
        report = monitor.step(bad, torque)
    assert torch.isfinite(torque).all()
    assert bool(controller.info["invalid_readings"][0, 0])
    assert bool(report["alarm"][0]) and int(report["isolated"][0]) == 0
    assert float(controller.sensor_mask[0, 0]) == 0.0  # recovery: P_q = 0


def test_recovery_can_be_chosen_per_arm_in_one_batch():
    """``recover`` as a ``(B,)`` mask: both arms isolate the faulty encoder, only the first stops trusting it."""
    controller, monitor, start = _monitored_uaic(batch=2, recover=torch.tensor([True, False]))
    with torch.no_grad():
        bad = {"q": torch.full((2, 2), math.nan, dtype=torch.float64), "qd": torch.zeros(2, 2, dtype=torch.float64)}
        bad["q"][:, 1] = 0.0
        report = monitor.step(bad, controller.step(bad, start))
    assert report["isolated"].tolist() == [0, 0]
    assert controller.sensor_mask[:, 0].tolist() == [0.0, 1.0]


@pytest.mark.parametrize("recover", ["yes", torch.tensor([1, 0]), torch.ones(2, 1, dtype=torch.bool)])
def test_recover_must_be_a_bool_or_a_bool_mask(recover):
    controller = UAIC(sensor_precision={"q": 1e6, "qd": 1e6})
    estimator = StateEstimator(sensors={"q": controller.sensors["q"], "qd": controller.sensors["qd"]})
    with pytest.raises(ValueError, match="recover"):
        FaultMonitor(controller, estimator, estimator, visual_sensors=("qd",), recover=recover)


def test_a_recover_mask_of_the_wrong_batch_fails_at_the_first_step():
    controller, monitor, start = _monitored_uaic(batch=2, recover=torch.tensor([True, False, True]))
    readings = {"q": start.clone(), "qd": torch.zeros(2, 2, dtype=torch.float64)}
    with torch.no_grad(), pytest.raises(ValueError, match="recover: expected 2 flags"):
        monitor.step(readings, controller.step(readings, start))
