"""The bad inputs of the hardening issue, one test each: a clear ``ValueError`` naming the argument, or a finite
command within the bounds with a status that says what happened."""

from __future__ import annotations

import math

import pytest
import torch

from aiflow.continuous import AIC, UAIC, FaultMonitor, JointObservation, PIDPrior, StateEstimator
from physics.arm2dof import ArmSensors, ArmState, SensorFault, TwoLinkArm

START = torch.tensor([[-math.pi / 2, 0.0]], dtype=torch.float64)
ZERO = torch.zeros(1, 2, dtype=torch.float64)
CONTROLLERS = {"aic": AIC, "uaic": UAIC}


@pytest.mark.parametrize("kind", CONTROLLERS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_goal_is_a_value_error_not_a_nan_torque(kind, bad):
    controller = CONTROLLERS[kind](torque_limit=100.0)
    controller.reset(START)
    with pytest.raises(ValueError, match="goal: expected finite values"):
        controller.step({"q": START, "qd": ZERO}, torch.tensor([bad, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("kind", CONTROLLERS)
def test_a_goal_of_the_wrong_shape_is_a_value_error(kind):
    controller = CONTROLLERS[kind]()
    controller.reset(START)
    with pytest.raises(ValueError, match=r"goal: expected shape \(2,\) or \(1, 2\), got \(3,\)"):
        controller.step({"q": START, "qd": ZERO}, torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="goal"):
        controller.step({"q": START, "qd": ZERO}, "up")


@pytest.mark.parametrize("kind", CONTROLLERS)
def test_a_goal_of_1e6_rad_is_refused_without_a_torque_limit(kind):
    controller = CONTROLLERS[kind]()
    controller.reset(START)
    with pytest.raises(ValueError, match=r"goal: expected \|values\| <= 100000"):
        controller.step({"q": START, "qd": ZERO}, torch.tensor([1e6, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("kind", CONTROLLERS)
def test_one_reading_of_1e300_is_a_flagged_fault_not_a_1e300_torque(kind):
    controller = CONTROLLERS[kind]()
    controller.reset(START)
    reading = START.clone()
    reading[0, 0] = 1e300
    with torch.no_grad():
        for _ in range(3):
            torque = controller.step({"q": reading, "qd": ZERO}, START[0])
            assert bool(torch.isfinite(torque).all()) and float(torque.abs().max()) < 1e3
    info = controller.info
    assert info["invalid_readings"].tolist() == [[True, False]] and info["status_names"][int(info["status"][0])] == (
        "reading_invalid"
    )


@pytest.mark.parametrize("kind", CONTROLLERS)
def test_a_command_that_overflows_holds_the_previous_one_and_says_so(kind):
    controller = CONTROLLERS[kind](torque_limit=50.0)
    controller.reset(START)
    with torch.no_grad():
        first = controller.step({"q": START + 0.1, "qd": ZERO}, START[0])
        if kind == "aic":  # the next integration step overflows: dt k_a P (y - mu) = 1e-3 * 1e308 * 1e4
            controller.action_rate = 1e308
            held = controller.step({"q": START + 1e4, "qd": ZERO}, START[0])
        else:  # f* = K_p (mu_g - mu) + ... = 1e308 * 2
            controller.controller.proportional_gain.data.fill_(1e308)
            held = controller.step({"q": START, "qd": ZERO}, START[0] + 2.0)
    assert torch.equal(held, first) and bool((held.abs() <= 50.0).all())
    assert controller.info["status_names"][int(controller.info["status"][0])] == "no_valid_command"


def test_the_torque_limit_clamps_a_finite_command_and_never_passes_nan():
    controller = UAIC(torque_limit=(80.0, 20.0))
    controller.reset(START)
    with torch.no_grad():
        torque = controller.step({"q": START, "qd": ZERO}, torch.tensor([-0.2, 0.3], dtype=torch.float64))
    assert torque.tolist() == [[80.0, 20.0]]  # 342.8 and 75.0 N m unclamped


def test_a_float32_state_makes_a_float32_controller_and_float64_goals_follow_it():
    controller = UAIC()
    controller.reset(START.float())
    with torch.no_grad():
        torque = controller.step({"q": START, "qd": ZERO}, torch.tensor([-0.2, 0.3], dtype=torch.float64))
    assert torque.dtype == torch.float32 and torque[0].tolist() == pytest.approx([342.7676, 75.015], rel=1e-5)


def test_two_link_arm_rejects_a_nan_torque_in_step_and_integrate():
    arm = TwoLinkArm(1)
    with pytest.raises(ValueError, match="control"):
        arm.step(torch.tensor([math.nan, 0.0], dtype=torch.float64))
    state = ArmState(START.clone(), ZERO.clone())
    with pytest.raises(ValueError, match="torque: contains NaN"):
        arm.integrate(state, torch.tensor([[math.nan, 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="torque: expected a floating"):
        arm.integrate(state, torch.zeros(1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="blocked"):
        arm.integrate(state, ZERO, torch.zeros(1))


def test_two_link_arm_raises_instead_of_returning_a_nan_state_for_an_absurd_torque():
    arm = TwoLinkArm(1)
    state = arm.integrate(ArmState(START.clone(), ZERO.clone()), torch.tensor([[1e300, 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="diverged"):
        for _ in range(3):
            state = arm.integrate(state, ZERO)


# ---------------------------------------------------------------------------------------------------- all sensors lost
def _monitored_arm():
    """A u-AIC on encoders and velocity sensors (the gains of the fault study), its isolation estimators and
    monitor, calibrated on 1 s of healthy reaching, then 3 s towards ``GOAL``: returns the loop's pieces."""
    pid = PIDPrior(2, proportional_gain=1000.0, integral_gain=2.0, integral_limit=(60.0, 25.0))
    controller = UAIC(sensor_precision={"q": 1e6, "qd": 1e6}, state_precision=1e7, controller=pid)
    proprioceptive = StateEstimator(
        sensors={"q": JointObservation(2, 0), "qd": JointObservation(2, 1)},
        sensor_precision={"q": 1e6, "qd": 1e6},
        state_precision=1e8,
    )
    visual = StateEstimator(sensors={"qd": JointObservation(2, 1)}, sensor_precision={"qd": 1e6})
    monitor = FaultMonitor(controller, proprioceptive, visual, visual_sensors=("qd",), alpha=0.2, residual_filter=0.05)
    return controller, proprioceptive, visual, monitor


GOAL = torch.tensor([-1.0, 0.5], dtype=torch.float64)


def _run(controller, monitor, estimators, sensors, seconds, start_time, state, arm, record=None):
    with torch.no_grad():
        for k in range(int(round(seconds / 1e-3))):
            time = start_time + k * 1e-3
            readings = sensors.read(arm, state, time)
            torque = controller.step(readings, GOAL)
            if record is None:
                monitor.update_estimators(readings, torque)
                for key, value in monitor.residuals(readings).items():
                    estimators[key].append(value)
            else:
                record.append((monitor.step(readings, torque), torque))
            state = arm.integrate(state, torque)
    return state


def test_a_monitor_that_loses_every_sensor_says_so_and_the_arm_holds_instead_of_drifting():
    arm = TwoLinkArm(1)
    controller, proprioceptive, visual, monitor = _monitored_arm()
    state = ArmState(START.clone(), ZERO.clone())
    for estimator in (controller, proprioceptive, visual):
        estimator.reset(START)
    samples = {key: [] for key in monitor.detectors}
    healthy = ArmSensors(generator=torch.Generator().manual_seed(0))
    state = _run(controller, monitor, samples, healthy, 1.0, 0.0, state, arm)
    monitor.calibrate({key: torch.cat(value) for key, value in samples.items()})
    monitor.reset_monitor(1)
    faults = [SensorFault(name, "nan", 1.5) for name in ("q", "qd", "camera")]
    sensors = ArmSensors(faults=faults, generator=torch.Generator().manual_seed(1))
    record = []
    state = _run(controller, monitor, samples, sensors, 0.5, 1.0, state, arm, record)  # still reaching
    lost_at = state.q.clone()
    state = _run(controller, monitor, samples, sensors, 2.0, 1.5, state, arm, record)  # every reading NaN for 2 s
    report, torque = record[-1]
    assert bool(report["all_sensors_lost"][0]) and int(report["isolated"][0]) == -1  # nothing to isolate against
    assert controller.info["status_names"][int(controller.info["status"][0])] == "all_sensors_lost"
    assert bool(torch.isfinite(torque).all())
    # held (measured 0.03 rad); dead reckoning on the last velocity belief drifted 1.0 rad in the same 2 s
    assert float((state.q - lost_at).abs().max()) < 0.1
    assert float((controller.belief[0, 0] - state.q[0]).abs().max()) < 0.1
    assert float(controller.belief[0, 1].abs().max()) == 0.0  # the held belief is at rest
