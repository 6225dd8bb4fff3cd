import logging
import math

import lightning as L
import pytest
import torch

from aiflow.continuous import UAIC, PIDPrior
from aiflow.learn import DifferentiablePIDPrior, ReachingGoals, SignedLogGain, UAICTuner, reaching_loss, saturate

logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)


def _trainer(epochs):
    return L.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )


def _default_uaic():
    # the u-AIC of tasks/arm_collision.py (authors' Kp, Kd; randomised-study integral)
    return UAIC(controller=PIDPrior(2, integral_gain=0.15, integral_limit=(300.0, 100.0)))


@pytest.fixture(scope="module")
def trained():
    """One short training run shared by the tests below (0.5 s reaches, 16 training goals, 6 Adam steps)."""
    torch.manual_seed(0)
    data = ReachingGoals(train_size=16, held_out_size=16, batch_size=8, seed=0)
    tuner = UAICTuner(_default_uaic(), duration=0.5, learning_rate=0.1)
    before = {
        "train": tuner.evaluate(*data.train, seed=11)[0],
        "held_out": tuner.evaluate(*data.held_out, seed=12)[0],
        "parameters": tuner.parameter_values(),
    }
    _trainer(3).fit(tuner, data)
    after = {"train": tuner.evaluate(*data.train, seed=11)[0], "held_out": tuner.evaluate(*data.held_out, seed=12)[0]}
    return tuner, before, after


def test_reparametrised_controller_reproduces_the_spec_first_command():
    tuner = UAICTuner(UAIC(), torque_limit=None)
    start = torch.tensor([[-math.pi / 2, 0.0]], dtype=torch.float64)
    tuner.controller.reset(start)
    action = tuner.controller.step({"q": start, "qd": torch.zeros_like(start)}, torch.tensor([-0.2, 0.3]))
    assert torch.allclose(action, torch.tensor([[342.7676, 75.015]], dtype=torch.float64), atol=1e-4)


def test_gradients_reach_every_tuned_parameter():
    data = ReachingGoals(train_size=4, held_out_size=1, batch_size=4, seed=3)
    tuner = UAICTuner(_default_uaic(), duration=0.3)
    terms, _ = tuner.episode(*data.train, generator=torch.Generator().manual_seed(0))
    terms["loss"].backward()
    tuned = tuner.tuned_parameters()
    assert set(tuned) == {
        "log_proportional_gain",
        "log_integral_gain",
        "log_derivative_gain",
        "log_sensor_precision.q",
        "log_sensor_precision.qd",
        "log_state_precision",
    }
    pid = tuner.controller.controller
    for name, parameter in tuned.items():
        assert parameter.grad is not None, name
        grad = parameter.grad
        if name.startswith("log_") and name[4:] in pid.parametrizations:
            grad = grad[pid.parametrizations[name[4:]][0].sign != 0]  # entries on the gain's support
        assert torch.isfinite(grad).all() and (grad != 0).all(), (name, grad)


def test_frozen_groups_receive_no_gradient():
    tuner = UAICTuner(_default_uaic(), duration=0.05, tune_precisions=False)
    assert all(not name.startswith("log_s") for name in tuner.tuned_parameters())
    assert not tuner.controller.log_state_precision.requires_grad


def test_short_training_run_lowers_the_training_loss(trained):
    tuner, before, after = trained
    assert len(tuner.history) == 6
    assert after["train"]["loss"] < 0.9 * before["train"]["loss"]


def test_tuned_beats_default_on_held_out_goals(trained):
    _, before, after = trained
    assert after["held_out"]["loss"] < 0.9 * before["held_out"]["loss"]
    assert after["held_out"]["tracking_rmse"] < before["held_out"]["tracking_rmse"]


def test_tuned_parameters_stay_positive_with_the_reference_structure(trained):
    tuner, before, _ = trained
    values = tuner.parameter_values()
    for name in ("proportional_gain", "integral_gain", "derivative_gain"):
        tuned, reference = torch.tensor(values[name]), torch.tensor(before["parameters"][name])
        assert torch.isfinite(tuned).all()
        assert torch.equal(torch.sign(tuned), torch.sign(reference)), name  # same support, same signs
        assert not torch.equal(tuned, reference), name
    for name in ("sensor_precision.q", "sensor_precision.qd", "state_precision"):
        assert (torch.tensor(values[name]) > 0).all()


def test_signed_log_gain_keeps_the_sign_for_any_log_magnitude():
    reference = torch.tensor([[100.0, 0.0], [-20.0, 0.0]], dtype=torch.float64)
    parametrisation = SignedLogGain(reference)
    theta = parametrisation.right_inverse(reference)
    assert torch.allclose(parametrisation(theta), reference)
    extreme = parametrisation(torch.full((2, 2), -50.0, dtype=torch.float64))
    assert torch.equal(torch.sign(extreme), torch.sign(reference))


def test_differentiable_integral_keeps_the_graph_and_the_anti_windup_clamp():
    prior = DifferentiablePIDPrior.from_prior(PIDPrior(2, integral_limit=(0.5, 100.0)))
    prior.reset(1, torch.float64, "cpu")
    belief = torch.zeros(1, 2, 2, dtype=torch.float64, requires_grad=True)
    goal = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    for _ in range(3):
        prior.integrate(belief, goal)
    assert torch.allclose(prior.integral, torch.tensor([[0.5, 3.0]], dtype=torch.float64))
    (grad,) = torch.autograd.grad(prior.integral.sum(), belief)
    # saturated joint 1: no dependence on the past errors; joint 2: d I / d mu = -3 (three steps)
    assert torch.allclose(grad[0, 0], torch.tensor([0.0, -3.0], dtype=torch.float64))


def test_reaching_loss_terms_on_a_hand_computed_trajectory():
    start = torch.zeros(1, 1, dtype=torch.float64)
    goal = torch.ones(1, 1, dtype=torch.float64)
    position = torch.tensor([0.5, 1.2, 1.0], dtype=torch.float64).reshape(3, 1, 1)
    terms = reaching_loss(position, goal, start, overshoot_weight=10.0)
    tracking = (0.25 + 0.04 + 0.0) / 3
    assert math.isclose(float(terms["tracking_rmse"]), math.sqrt(tracking), rel_tol=1e-12)
    assert math.isclose(float(terms["overshoot"]), 0.2, rel_tol=1e-12)
    assert math.isclose(float(terms["loss"]), tracking + 10.0 * 0.04, rel_tol=1e-12)


def test_saturation_is_bounded_and_smooth():
    action = torch.linspace(-2000, 2000, 101, dtype=torch.float64, requires_grad=True)
    torque = saturate(action, torch.tensor(400.0, dtype=torch.float64))
    (slope,) = torch.autograd.grad(torque.sum(), action)
    assert torque.abs().max() < 400.0 and (slope > 0).all()
    assert saturate(action, None) is action


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"controller": UAIC(torque_limit=100.0)}, "torque_limit"),
        ({"duration": 0.0}, "duration"),
        ({"overshoot_weight": -1.0}, "overshoot_weight"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"torque_limit": -5.0}, "torque_limit"),
        ({"tune_gains": False, "tune_precisions": False}, "tune_gains"),
    ],
)
def test_bad_tuner_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        UAICTuner(**kwargs)


def test_bad_episode_inputs_raise():
    tuner = UAICTuner(duration=0.01)
    with pytest.raises(ValueError, match="start/goal"):
        tuner.episode(torch.zeros(3, 2), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="start/goal"):
        tuner.episode(torch.zeros(3, 2), torch.full((3, 2), math.nan))
    with pytest.raises(ValueError, match="position/goal/start"):
        reaching_loss(torch.zeros(5, 3, 2), torch.zeros(3, 1), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="train_size"):
        ReachingGoals(train_size=0)
    with pytest.raises(ValueError, match="reference"):
        SignedLogGain(torch.zeros(2, 2))


def test_backprop_through_the_episode_matches_finite_differences():
    data = ReachingGoals(train_size=2, held_out_size=1, batch_size=2, seed=5)
    tuner = UAICTuner(_default_uaic(), duration=0.15, noise_position=0.0, noise_velocity=0.0)
    tuned = list(tuner.tuned_parameters().values())
    terms, _ = tuner.episode(*data.train)
    gradients = torch.autograd.grad(terms["loss"], tuned)
    generator = torch.Generator().manual_seed(0)
    directions = [torch.randn(p.shape, dtype=p.dtype, generator=generator) for p in tuned]
    analytic = sum((g * d).sum() for g, d in zip(gradients, directions, strict=True))
    step, values = 1e-5, []
    with torch.no_grad():
        for sign in (1.0, -1.0):
            for parameter, direction in zip(tuned, directions, strict=True):
                parameter.add_(sign * step * direction)
            values.append(float(tuner.episode(*data.train)[0]["loss"]))
            for parameter, direction in zip(tuned, directions, strict=True):
                parameter.sub_(sign * step * direction)
    numeric = (values[0] - values[1]) / (2 * step)
    assert math.isclose(float(analytic), numeric, rel_tol=1e-5)
