"""Residual costs (aiflow.mppi.costs.residuals): values of each quantity and norm against hand computation,
gradients reaching the weights, names resolved against a loaded model and bad names failing with the known ones,
and one MPPI step on the loaded cart-pole."""

from __future__ import annotations

import math

import newton.examples
import pytest
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI
from aiflow.mppi.costs import CostStack
from aiflow.mppi.costs.residuals import (
    Residual,
    ResidualCost,
    body_orientation,
    body_position,
    contact_force,
    control,
    joint_position,
    joint_velocity,
)
from physics.newton.model import ModelWorlds
from physics.protocol import Rollout

_sim: list[ModelWorlds] = []


def cartpole() -> ModelWorlds:
    if not _sim:
        _sim.append(ModelWorlds(newton.examples.get_asset("cartpole.urdf"), 4, actuators=["slider_to_cart"],
                                contact_groups=["cart"], collide=False))  # fmt: skip
    return _sim[0]


def rollout(q: torch.Tensor, qd: torch.Tensor | None = None) -> Rollout:
    """A (1, 1, T) rollout of the cart-pole with joint coordinates ``q`` ``(T, 3)`` (bodies by hand: the pole2
    frame at angle ``q1`` about x, 1 m from the pivot)."""
    horizon = q.shape[0]
    body_pos = torch.zeros(horizon, 3, 3)
    body_pos[:, 2, 1] = -torch.sin(q[:, 1])
    body_pos[:, 2, 2] = torch.cos(q[:, 1])
    angle = q[:, 1] + q[:, 2]
    quat = torch.zeros(horizon, 3, 4)
    quat[..., 3] = 1.0
    quat[:, 2, 0], quat[:, 2, 3] = torch.sin(angle / 2), torch.cos(angle / 2)
    states = TensorDict({"q": q, "qd": torch.zeros_like(q) if qd is None else qd, "body_pos": body_pos,
                         "body_quat": quat}, batch_size=(horizon,))  # fmt: skip
    return Rollout(states.expand(1, 1, horizon), torch.zeros(1, 1, horizon, 1))


def test_each_quantity_and_norm_gives_the_hand_computed_value():
    sim = cartpole()
    q = torch.tensor([[0.5, math.pi - 0.2, 0.1], [0.0, 0.3, 0.0]])
    qd = torch.tensor([[1.0, 2.0, -3.0], [0.0, 0.0, 0.0]])
    controls = torch.tensor([4.0, -2.0]).reshape(1, 1, 2, 1)
    cost = ResidualCost(sim, [
        joint_position("cart_to_pole1", math.pi, wrap=True, norm="l1"),
        joint_velocity("pole1_to_pole2", 1.0, norm="quadratic"),
        body_position("pole2", (0.0, 1.0), axes="yz", norm="l2"),
        body_orientation("pole2", norm="quadratic"),
        control(norm="smooth", scale=0.5),
        contact_force("cart"),
    ])  # fmt: skip
    terms = cost.term_values(rollout(q, qd), controls)[0, 0]
    torch.testing.assert_close(terms[:, 0], torch.tensor([0.2, math.pi - 0.3]))
    torch.testing.assert_close(terms[:, 1], torch.tensor([0.5 * 16.0, 0.5]))
    elbow = torch.stack([-torch.sin(q[:, 1]), torch.cos(q[:, 1]) - 1.0], dim=-1)
    torch.testing.assert_close(terms[:, 2], elbow.norm(dim=-1))
    # ||q_err||^2 / 2 = sin^2(theta / 2) / 2 = (1 - cos theta) / 4 for the pole's absolute angle theta
    torch.testing.assert_close(terms[:, 3], (1 - torch.cos(q[:, 1] + q[:, 2])) / 4)
    torch.testing.assert_close(terms[:, 4], torch.sqrt(torch.tensor([16.0, 4.0]) + 0.25) - 0.5)
    torch.testing.assert_close(terms[:, 5], torch.zeros(2))


def test_running_and_terminal_costs_are_the_weighted_sums():
    sim = cartpole()
    q = torch.tensor([[0.5, 1.0, 0.0], [0.2, 0.4, 0.1]])
    cost = ResidualCost(sim, [joint_position("slider_to_cart", weight=2.0, terminal_weight=10.0),
                              joint_position("cart_to_pole1", weight=3.0)])  # fmt: skip
    controls = torch.zeros(1, 1, 2, 1)
    step = cost(rollout(q), controls)[0, 0]
    torch.testing.assert_close(step, 2.0 * 0.5 * q[:, 0] ** 2 + 3.0 * 0.5 * q[:, 1] ** 2)
    torch.testing.assert_close(cost.terminal(rollout(q))[0, 0], torch.tensor(10.0 * 0.5 * 0.2**2))
    assert float(cost.terminal_weights["joint_pos:cart_to_pole1"].detach()) == 0.0


def test_set_terminal_weights_switches_a_terminal_term_on_and_off():
    sim = cartpole()
    q = torch.tensor([[0.5, 1.0, 0.0], [0.2, 0.4, 0.1]])
    cost = ResidualCost(sim, [joint_position("slider_to_cart", weight=2.0, terminal_weight=10.0),
                              joint_position("cart_to_pole1", weight=3.0)])  # fmt: skip
    cost.set_terminal_weights([0.0, 4.0])
    torch.testing.assert_close(cost.terminal(rollout(q))[0, 0], torch.tensor(4.0 * 0.5 * 0.4**2))
    assert float(cost.terminal_weights["joint_pos:slider_to_cart"].detach()) == 0.0
    with pytest.raises(ValueError, match="2 finite terminal weights >= 0"):
        cost.set_terminal_weights([1.0, -1.0])


def test_gradients_reach_the_running_and_terminal_weights():
    sim = cartpole()
    q = torch.tensor([[0.5, 1.0, 0.0], [0.2, 0.4, 0.1]])
    cost = ResidualCost(sim, [joint_position("slider_to_cart", weight=2.0, terminal_weight=1.0), control(weight=0.5)])
    controls = torch.full((1, 1, 2, 1), 3.0)
    total = cost(rollout(q), controls).sum() + cost.terminal(rollout(q)).sum()
    total.backward()
    # d/d log w of w * n = w * n
    expected_running = torch.tensor([2.0 * 0.5 * (0.25 + 0.04), 0.5 * 0.5 * 9.0 * 2])
    torch.testing.assert_close(cost.log_weights.grad, expected_running)
    torch.testing.assert_close(cost.log_terminal_weights.grad[0], torch.tensor(1.0 * 0.5 * 0.04))


def test_per_problem_weights_score_each_problem_with_its_row():
    sim = cartpole()
    q = torch.tensor([[0.5, 1.0, 0.0]])
    cost = ResidualCost(sim, [joint_position("slider_to_cart"), joint_position("cart_to_pole1")])
    cost.set_weights(torch.tensor([[0.0, -20.0], [-20.0, 0.0]]))
    two = rollout(q)
    two = Rollout(two.states.expand(2, 1, 1), two.contact_forces.expand(2, 1, 1, 1))
    step = cost(two, torch.zeros(2, 1, 1, 1))[:, 0, 0]
    torch.testing.assert_close(step, torch.tensor([0.125, 0.5]), atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    "residual, match",
    [
        (
            body_position("tip", (0.0, 0.0, 1.0)),
            r"body 'tip' not in cartpole.urdf; known: \['cart', 'pole1', 'pole2'\]",
        ),
        (joint_position("hinge"), r"joint 'hinge' not in cartpole.urdf; known: \['slider_to_cart'"),
        (joint_velocity("hinge"), r"known: \['slider_to_cart', 'cart_to_pole1', 'pole1_to_pole2'\]"),
        (contact_force("feet"), r"contact groups \['feet'\] unknown; this simulator has \['cart'\]"),
        (control("wheel"), r"input 'wheel' unknown; inputs are \['slider_to_cart'\]"),
        (body_position("pole2", (0.0, 1.0)), "target expected 1 or 3 values"),
    ],
)
def test_a_name_that_does_not_exist_fails_with_the_names_that_do(residual, match):
    with pytest.raises(ValueError, match=match):
        ResidualCost(cartpole(), [residual])


def test_bad_residual_settings_fail_at_construction():
    with pytest.raises(ValueError, match="norm expected one of"):
        Residual("joint_pos", "x", norm="huber")
    with pytest.raises(ValueError, match="weight expected a finite number >= 0"):
        Residual("joint_pos", "x", weight=-1.0)
    with pytest.raises(ValueError, match="quantity: expected one of"):
        Residual("tip_height", "x")
    with pytest.raises(ValueError, match="distinct names"):
        ResidualCost(cartpole(), [control(), control()])


def test_mppi_and_a_cost_stack_plan_with_residual_costs():
    sim = cartpole().clone(num_worlds=8)
    cost = ResidualCost(sim, [joint_position("slider_to_cart", 1.0, weight=10.0), control(weight=1e-3)])
    ctrl = MPPI(sim, CostStack([cost, cost]), control_dim=1, num_samples=4, horizon=5, noise_sigma=5.0, batch=2,
                seed=0)  # fmt: skip
    start = TensorDict({"q": torch.tensor([0.0, math.pi, 0.0])}, ())
    action = ctrl.command(start.expand(2))
    assert action.shape == (2, 1) and bool(torch.isfinite(action).all())


def test_m3p2i_blends_two_residual_cost_modes_towards_the_cheaper():
    from aiflow.mppi import M3P2I, Mode

    sim = cartpole().clone(num_worlds=16)
    left = ResidualCost(sim, [joint_position("slider_to_cart", -1.0, weight=10.0, terminal_weight=10.0)])
    right = ResidualCost(sim, [joint_position("slider_to_cart", 1.0, weight=10.0, terminal_weight=10.0)])
    # the right goal is the only one in reach of a cart pushed right: both modes sample, one wins the blend
    start = TensorDict({"q": torch.tensor([0.8, math.pi, 0.0]), "qd": torch.tensor([1.0, 0.0, 0.0])}, ())
    ctrl = M3P2I(sim, [Mode("left", left), Mode("right", right)], control_dim=1, num_samples=8, horizon=5,
                 noise_sigma=10.0, eta_bounds=(2.0, 4.0), alpha_u=1.0, seed=0)  # fmt: skip
    ctrl.command(start)
    share = ctrl.mode_share
    assert torch.allclose(share.sum(-1), torch.ones(1)) and float(share[0, 1]) > 0.9
