"""The closed-form gradients agree with autograd of F to 1e-6."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from aiflow.continuous import AIC, UAIC, ControlCostPrior, GPCameraModel, JointObservation, SmoothingPrior

floats = st.floats(-2.0, 2.0, allow_nan=False)


def _random(seed, *shape):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), order=st.integers(1, 4))
def test_aic_closed_form_gradient_matches_autograd(seed, order):
    controller = AIC(num_joints=3, order=order, sensor_precision=_random(seed, 2, 3).exp(), tau=0.7)
    controller.reset(_random(seed + 1, 5, 3))
    controller.belief = _random(seed + 2, 5, order + 1, 3)
    position, velocity, goal = _random(seed + 3, 5, 3), _random(seed + 4, 5, 3), _random(seed + 5, 5, 3)
    with torch.no_grad():
        closed = controller.gradients(position, velocity, goal, "closed_form")
    auto = controller.gradients(position, velocity, goal, "autograd")
    for a, b in zip(closed, auto, strict=True):
        assert torch.allclose(a, b.detach(), atol=1e-6, rtol=0)


def _camera(seed):
    inputs = _random(seed, 12, 2)
    return GPCameraModel(
        inputs,
        _random(seed + 1, 12, 2),
        _random(seed + 2, 2),
        _random(seed + 3, 2, 2).exp(),
        _random(seed + 4, 2).exp(),
    )


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_uaic_closed_form_belief_and_action_gradients_match_autograd(seed):
    sensors = {"q": JointObservation(2, 0), "qd": JointObservation(2, 1), "camera": _camera(seed)}
    controller = UAIC(
        sensors=sensors,
        sensor_precision={"q": _random(seed, 2).exp(), "camera": 3.0},
        action_priors=[ControlCostPrior(2, 0.01), SmoothingPrior(2, 0.5)],
    )
    controller.reset(_random(seed + 1, 4, 2))
    controller.belief = _random(seed + 2, 4, 2, 2)
    controller.predicted = _random(seed + 3, 4, 2, 2)
    controller.action = _random(seed + 4, 4, 2)
    controller.disable_sensor("qd", torch.tensor([True, False, False, True]))
    readings = {"q": _random(seed + 5, 4, 2), "qd": _random(seed + 6, 4, 2), "camera": _random(seed + 7, 4, 2)}
    goal = _random(seed + 8, 4, 2)
    with torch.no_grad():
        closed = controller.belief_gradient(readings, controller.belief, "closed_form")
        targets = controller._targets(controller.belief, goal, None)
        closed_action = controller.action_gradient(targets, "closed_form")
    auto = controller.belief_gradient(readings, controller.belief, "autograd")
    auto_action = controller.action_gradient([t.detach() for t in targets], "autograd")
    assert torch.allclose(closed, auto.detach(), atol=1e-6, rtol=0)
    assert torch.allclose(closed_action, auto_action.detach(), atol=1e-6, rtol=0)


def test_uaic_action_step_lands_on_the_precision_weighted_mix_of_its_priors():
    smoothing = SmoothingPrior(2, 4.0)
    controller = UAIC(action_priors=[smoothing])
    start = torch.tensor([[-math.pi / 2, 0.0]], dtype=torch.float64)
    controller.reset(start, action=torch.tensor([[10.0, -10.0]], dtype=torch.float64))
    goal = torch.tensor([[-0.2, 0.3]], dtype=torch.float64)
    with torch.no_grad():
        torque = controller.step({"q": start, "qd": torch.zeros_like(start)}, goal)
    f_star = torch.tensor([342.7676, 75.015], dtype=torch.float64)
    expected = (1.0 * f_star + 4.0 * torch.tensor([10.0, -10.0], dtype=torch.float64)) / 5.0
    assert torch.allclose(torque[0], expected, atol=1e-4)


def test_uaic_belief_has_no_goal_bias():
    # 1-D fixed point mu_x = (s_x y + s_y x_hat) / (s_x + s_y), whatever the goal
    controller = UAIC(num_joints=1, sensor_precision={"q": 4.0, "qd": 1.0}, state_precision=1.0)
    controller.reset(torch.tensor([[0.0]], dtype=torch.float64))
    y = torch.tensor([[1.0]], dtype=torch.float64)
    with torch.no_grad():
        controller.step({"q": y, "qd": torch.zeros_like(y)}, torch.tensor([[-5.0]], dtype=torch.float64))
    # x_hat = 0, s_y = 1/4, s_x = 1: mu = (1 * 1 + 0.25 * 0) / 1.25 = 0.8
    assert float(controller.belief[0, 0, 0]) == pytest.approx(0.8, abs=1e-12)


def test_fused_default_update_equals_the_general_update():
    fused, general = UAIC(sensor_precision={"q": 3.0, "qd": 0.5}), UAIC(sensor_precision={"q": 3.0, "qd": 0.5})
    general._fast = False
    assert fused._fast
    start = _random(0, 3, 2)
    for controller in (fused, general):
        controller.reset(start)
        controller.disable_sensor("qd", torch.tensor([False, True, False]))
    goal = _random(1, 3, 2)
    with torch.no_grad():
        for k in range(50):
            readings = {"q": start + 0.01 * _random(10 + k, 3, 2), "qd": 0.1 * _random(100 + k, 3, 2)}
            a, b = fused.step(readings, goal), general.step(readings, goal)
            assert torch.allclose(a, b, atol=1e-10, rtol=0)
    assert torch.allclose(fused.belief, general.belief, atol=1e-12, rtol=0)
