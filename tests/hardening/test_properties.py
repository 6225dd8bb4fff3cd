"""Property-based hardening: random shapes, dtypes, NaN / inf patterns and extreme values thrown at every public entry
point of the continuous controllers, their priors and observation models, the arm plants and the CLI's config
parsing. Each call either raises ``ValueError`` (naming what it expected) or returns a finite result within bounds."""

from __future__ import annotations

import functools
import math

import pytest
import torch
from hardening_strategies import HARDENING, assert_command, batch_inputs, finite_values, tensors, values
from hypothesis import given
from hypothesis import strategies as st

from aiflow.continuous import AIC, UAIC, FaultMonitor, GPCameraModel, JointObservation, PIDPrior, StateEstimator
from aiflow.continuous.priors import ControlCostPrior, EulerPrediction, GoalPrior, OdometryPrediction, SmoothingPrior
from physics.arm2dof import ArmState, TwoLinkArm

START = torch.tensor([[-math.pi / 2, 0.0], [-1.0, 0.5], [-0.2, 0.1]], dtype=torch.float64)
controller_kinds = st.sampled_from(["aic", "uaic"])
limits = st.sampled_from([None, 50.0, (80.0, 20.0)])


def _controller(kind: str, limit):
    return AIC(torque_limit=limit) if kind == "aic" else UAIC(torque_limit=limit)


def _call(function, *args, **kwargs):
    """``function(*args, **kwargs)``, or None when it raised ``ValueError`` with a message (a clear error)."""
    try:
        return function(*args, **kwargs)
    except ValueError as error:
        assert str(error), "a ValueError must say what was expected"
        return None


# ---------------------------------------------------------------------------------------------------- controllers
@HARDENING
@given(
    kind=controller_kinds,
    limit=limits,
    goal=batch_inputs(3, 2),
    q=batch_inputs(3, 2),
    qd=batch_inputs(3, 2),
    steps=st.integers(1, 3),
)
def test_aic_and_uaic_give_a_finite_bounded_command_or_a_value_error(kind, limit, goal, q, qd, steps):
    controller = _controller(kind, limit)
    controller.reset(START)
    bound = controller.torque_limit
    for _ in range(steps):
        with torch.no_grad():
            command = _call(controller.step, {"q": q, "qd": qd}, goal)
        if command is None:
            return
        assert_command(command, 3, 2, bound)
        status = controller.info["status"]
        assert status.shape == (3,) and bool(((status >= 0) & (status <= 3)).all())


@HARDENING
@given(kind=controller_kinds, position=tensors(), velocity=st.none() | tensors(), action=st.none() | tensors())
def test_controller_reset_takes_a_valid_state_or_raises_a_value_error(kind, position, velocity, action):
    controller = _controller(kind, 100.0)
    try:
        controller.reset(position, velocity, action)
    except ValueError as error:
        assert str(error)
        return
    batch = controller.belief.shape[0]
    goal = torch.zeros(2, dtype=controller.belief.dtype)
    readings = {"q": controller.belief[:, 0].clone(), "qd": controller.belief[:, 1].clone()}
    with torch.no_grad():
        assert_command(controller.step(readings, goal), batch, 2, controller.torque_limit)


@HARDENING
@given(kind=controller_kinds, scale=st.sampled_from([1e3, 1e5, 1e30, 1e300]), seed=st.integers(0, 2**16))
def test_huge_or_overflowing_inputs_still_give_finite_commands(kind, scale, seed):
    """Readings of any magnitude (within and beyond the value limit) over several steps: a command never
    overflows into inf or NaN, even without a torque limit."""
    generator = torch.Generator().manual_seed(seed)
    controller = _controller(kind, None)
    controller.reset(START)
    with torch.no_grad():
        for _ in range(5):
            noise = [torch.randn(3, 2, generator=generator, dtype=torch.float64) for _ in range(2)]
            readings = {"q": scale * noise[0], "qd": scale * noise[1]}
            assert_command(controller.step(readings, START[0]), 3, 2, None)


@HARDENING
@given(dtype=st.sampled_from([torch.float32, torch.float64, torch.int64]), kind=controller_kinds)
def test_controllers_accept_goals_and_readings_of_other_number_dtypes(dtype, kind):
    controller = _controller(kind, 100.0)
    controller.reset(START)
    with torch.no_grad():
        command = controller.step({"q": START.to(dtype), "qd": torch.zeros(3, 2, dtype=dtype)}, START[0].to(dtype))
    assert command.dtype == torch.float64
    assert_command(command, 3, 2, controller.torque_limit)


# ---------------------------------------------------------------------------------------------------- fault monitor
@functools.lru_cache(maxsize=1)
def _calibration():
    """Healthy filtered residuals of the monitored u-AIC of :func:`_monitored` (computed once)."""
    controller, monitor = _monitored()
    generator = torch.Generator().manual_seed(0)
    samples = {key: [] for key in monitor.detectors}
    with torch.no_grad():
        for _ in range(100):
            readings = {
                "q": START + 1e-3 * torch.randn(3, 2, generator=generator, dtype=torch.float64),
                "qd": 1e-3 * torch.randn(3, 2, generator=generator, dtype=torch.float64),
            }
            torque = controller.step(readings, START)
            monitor.update_estimators(readings, torque)
            for key, value in monitor.residuals(readings).items():
                samples[key].append(value)
    return {key: torch.cat(value) for key, value in samples.items()}


def _monitored():
    controller = UAIC(sensor_precision={"q": 1e6, "qd": 1e6}, torque_limit=100.0)
    proprioceptive = StateEstimator(sensors={"q": controller.sensors["q"], "qd": controller.sensors["qd"]})
    visual = StateEstimator(sensors={"qd": controller.sensors["qd"]})
    monitor = FaultMonitor(controller, proprioceptive, visual, visual_sensors=("qd",), confirm_steps=2)
    for estimator in (controller, proprioceptive, visual):
        estimator.reset(START)
    monitor.reset_monitor(3)
    return controller, monitor


@HARDENING
@given(q=batch_inputs(3, 2), qd=batch_inputs(3, 2), steps=st.integers(1, 4))
def test_fault_monitor_reports_and_the_monitored_command_stays_finite(q, qd, steps):
    controller, monitor = _monitored()
    monitor.calibrate(_calibration())
    for _ in range(steps):
        with torch.no_grad():
            torque = _call(controller.step, {"q": q, "qd": qd}, START)
            if torque is None:
                return
            assert_command(torque, 3, 2, controller.torque_limit)
            report = monitor.step({"q": q, "qd": qd}, torque)
        for key in ("distance", "proprioceptive", "visual", "alarm", "isolated", "all_sensors_lost"):
            assert report[key].shape == (3,)
        assert bool(((report["isolated"] >= -1) & (report["isolated"] < 2)).all())


# ---------------------------------------------------------------------------------------------------- priors, models
@HARDENING
@given(
    proportional=st.one_of(values, tensors()),
    integral_limit=st.one_of(values, tensors()),
    precision=st.one_of(values, tensors()),
    joints=st.one_of(st.integers(-1, 4), st.sampled_from([True, 2.5])),
)
def test_pid_prior_is_built_from_valid_settings_or_raises_a_value_error(
    proportional, integral_limit, precision, joints
):
    prior = _call(PIDPrior, joints, proportional, 0.05, 100.0, integral_limit, precision)
    if prior is None:
        return
    n = prior.integral_limit.shape[0]
    belief, goal = torch.zeros(2, 2, n, dtype=torch.float64), torch.ones(2, n, dtype=torch.float64)
    prior.reset(2, torch.float64, "cpu")
    prior.integrate(belief, goal)
    assert bool(torch.isfinite(prior.target(belief, goal)).all())


@HARDENING
@given(value=st.one_of(values, st.sampled_from(["x", None, True, (1.0,)])))
def test_scalar_settings_of_priors_and_estimators_are_checked(value):
    for build in (
        lambda v: GoalPrior(v),
        lambda v: EulerPrediction(v),
        lambda v: OdometryPrediction(v),
        lambda v: ControlCostPrior(2, v),
        lambda v: SmoothingPrior(2, v),
        lambda v: StateEstimator(dt=v),
        lambda v: StateEstimator(belief_rate=v),
        lambda v: AIC(belief_rate=v),
        lambda v: UAIC(torque_limit=v),
        lambda v: UAIC(action_step=v),
    ):
        try:
            build(value)
        except ValueError as error:
            assert str(error)


@HARDENING
@given(
    joints=st.one_of(st.integers(-2, 4), st.sampled_from([True, 1.5])),
    order=st.one_of(st.integers(-1, 2), st.just(True)),
    belief=tensors(),
)
def test_joint_observation_checks_its_settings_and_beliefs(joints, order, belief):
    model = _call(JointObservation, joints, order)
    if model is None:
        return
    reading = _call(model, belief)
    if reading is not None:
        assert reading.shape == (belief.shape[0], joints)


@HARDENING
@given(
    inputs=st.one_of(tensors(shape=(6, 2), dtype=torch.float64, elements=finite_values), tensors()),
    weights=st.one_of(tensors(shape=(6, 2), dtype=torch.float64, elements=finite_values), tensors()),
    lengthscale=st.one_of(tensors(shape=(2, 2), dtype=torch.float64, elements=st.floats(0.1, 3.0)), tensors()),
    belief=st.one_of(tensors(shape=(3, 2, 2), dtype=torch.float64, elements=finite_values), tensors()),
)
def test_gp_camera_model_checks_its_tensors_and_gives_finite_readings(inputs, weights, lengthscale, belief):
    model = _call(
        GPCameraModel,
        inputs,
        weights,
        torch.zeros(2, dtype=torch.float64),
        lengthscale,
        torch.ones(2, dtype=torch.float64),
    )
    if model is None:
        return
    reading = _call(model, belief)
    if reading is not None and bool(torch.isfinite(belief).all()):
        assert reading.shape == (belief.shape[0], 2) and bool(torch.isfinite(reading).all())


# ---------------------------------------------------------------------------------------------------- plants
@HARDENING
@given(torque=st.one_of(tensors(shape=(3, 2)), tensors()), blocked=st.one_of(st.none(), tensors(shape=(3,)), tensors()))
def test_two_link_arm_integrates_to_a_finite_state_or_raises_a_value_error(torque, blocked):
    arm = TwoLinkArm(3)
    state = ArmState(START.clone(), torch.zeros(3, 2, dtype=torch.float64))
    new = _call(arm.integrate, state, torque, blocked)
    if new is not None:
        assert bool(torch.isfinite(new.q).all() and torch.isfinite(new.qd).all())


@HARDENING
@given(control=st.one_of(tensors(shape=(2,)), tensors(shape=(1, 2)), tensors()))
def test_two_link_arm_step_gives_a_finite_state_or_raises_a_value_error(control):
    arm = TwoLinkArm(1)
    step = _call(arm.step, control)
    if step is not None:
        assert bool(torch.isfinite(step.state["q"]).all() and torch.isfinite(step.state["qd"]).all())


@functools.lru_cache(maxsize=1)
def _panda():
    pytest.importorskip("newton")
    from physics.panda import PandaArm

    return PandaArm(2)


@HARDENING
@given(
    torque=st.one_of(tensors(shape=(2, 7)), tensors(shape=(2, 7), dtype=torch.float64), tensors()),
    external=st.one_of(st.none(), tensors(shape=(2, 7), dtype=torch.float64, elements=finite_values), tensors()),
)
def test_panda_step_gives_a_finite_state_or_raises_a_value_error(torque, external):
    from physics.panda import READY

    arm = _panda()
    arm.reset(torch.tensor(READY, dtype=torch.float64))
    step = _call(arm.step, torque, external)
    if step is not None:
        assert bool(torch.isfinite(step.state["q"]).all() and torch.isfinite(step.state["qd"]).all())
        applied = arm.applied_torque(torch.zeros(2, 7))
        assert bool((applied.abs() <= arm.torque_limit).all())


# ---------------------------------------------------------------------------------------------------- CLI
TASKS = ["arm-fault", "arm-collision", "precision-learning", "panda-tracking", "uaic-tuning"]
texts = st.one_of(
    st.sampled_from(["1", "0", "-1", "2.5", "nan", "inf", "-inf", "1e400", "1,2", "1,2,3", "", ",", "true", "x"]),
    st.text(max_size=8),
)


@HARDENING
@given(task=st.sampled_from(TASKS), data=st.data())
def test_cli_config_parsing_gives_a_valid_config_or_a_config_error(task, data):
    import dataclasses
    from pathlib import Path

    import tasks
    from tasks import _bounds, cli

    module = tasks.get(task)
    names = [field.name for field in dataclasses.fields(module.Config) if field.name != "out"]
    keys = data.draw(st.lists(st.one_of(st.sampled_from(names), st.text(max_size=5)), max_size=3))
    overrides = [f"{key}={data.draw(texts)}" for key in keys]
    seed = data.draw(st.one_of(st.none(), st.integers(-5, 2**40)))
    trials = data.draw(st.one_of(st.none(), st.integers(-2, 5)))
    try:
        config = cli.build_config(module, seed, trials, Path("unused"), overrides)
    except cli.ConfigError as error:
        assert str(error)
        return
    _bounds.check(config)  # what the CLI accepted, the task accepts
    getattr(module, "validate", lambda config: None)(config)
    assert 0 <= config.seed < cli.SEED_LIMIT and config.trials >= 1
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if isinstance(value, float):
            assert math.isfinite(value), field.name
