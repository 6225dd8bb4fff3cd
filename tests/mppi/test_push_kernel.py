import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.mppi.costs import push_cost
from aiflow.mppi.costs.push_kernel import PushTermsModel, push_terms
from physics.protocol import Rollout


def _rollout(batch: int, samples: int = 64, horizon: int = 8, groups: int = 2, seed: int = 0) -> Rollout:
    """Random rollout laid out as the planar-push simulator's: strided views of ``(B K, T, 12)`` rows."""
    generator = torch.Generator().manual_seed(seed)
    rows = torch.randn(batch * samples, horizon, 12, generator=generator)
    rows[..., 8] *= 10  # yaw far outside [-pi, pi): exercises the wrap
    flat = {"robot_pos": rows[..., 0:2], "object_pos": rows[..., 6:8], "object_yaw": rows[..., 8:9]}
    states = TensorDict(
        {key: value.view(batch, samples, horizon, -1) for key, value in flat.items()},
        batch_size=(batch, samples, horizon),
    )
    forces = torch.randn(batch, samples, horizon, groups, generator=generator)
    return Rollout(states, forces)


def _torch_terms(cost, rollout):
    return torch.stack([cost.terms[name](rollout, None) for name in cost.names], dim=-1)


@pytest.mark.parametrize(
    ("symmetry", "groups", "batch"),
    [(4, (0, 1), 1), (4, (0, 1), 3), (1, (0,), 1), (1, (0,), 2)],  # box, sphere; shared and per-problem goals
)
def test_kernel_terms_equal_the_torch_terms(symmetry, groups, batch):
    rollout = _rollout(batch)
    cost = push_cost([1.0, 0.0], 0.3, 0.2, 6.0, 2.0, 0.6, 10.0, symmetry=symmetry, obstacle_groups=groups)
    if batch > 1:
        goals = torch.randn(batch, 2, generator=torch.Generator().manual_seed(1))
        cost.terms["object_to_goal"].set_goal(goals)
        cost.terms["push_alignment"].set_goal(goals)
        cost.terms["object_orientation"].set_goal(torch.linspace(-3.0, 3.0, batch))
    model = PushTermsModel(
        cost.terms["object_to_goal"].goal,
        cost.terms["object_orientation"].goal,
        symmetry,
        groups,
    )
    states = rollout.states
    fused = push_terms(model, states["robot_pos"], states["object_pos"], states["object_yaw"], rollout.contact_forces)
    assert fused.shape == (batch, 64, 8, 5)
    assert torch.allclose(fused, _torch_terms(cost, rollout), rtol=1e-5, atol=2e-5)


def test_orientation_term_wraps_with_the_symmetry():
    rollout = _rollout(1, samples=1, horizon=3)
    rollout.states["object_yaw"][0, 0, :, 0] = torch.tensor([math.pi / 2 + 0.1, -0.3, 2 * math.pi - 0.2])
    model = PushTermsModel([1.0, 0.0], 0.0, symmetry=4, contact_groups=(0, 1))
    states = rollout.states
    terms = push_terms(model, states["robot_pos"], states["object_pos"], states["object_yaw"], rollout.contact_forces)
    assert torch.allclose(terms[0, 0, :, 2], torch.tensor([0.1, 0.3, 0.2]), atol=1e-5)


def test_non_finite_rollout_entries_give_non_finite_terms():
    """As the torch terms: MPPI reads a non-finite cost as an infeasible sample, so no error here."""
    rollout = _rollout(1, samples=2, horizon=2)
    rollout.states["object_pos"][0, 1, 0, 0] = math.nan
    model = PushTermsModel([1.0, 0.0], 0.0, symmetry=4)
    states = rollout.states
    terms = push_terms(model, states["robot_pos"], states["object_pos"], states["object_yaw"], rollout.contact_forces)
    assert torch.isnan(terms[0, 1, 0, :2]).all() and torch.isfinite(terms[0, 0]).all()


def test_bad_inputs_raise_value_errors():
    rollout = _rollout(2, samples=4, horizon=3)
    robot, obj, yaw = (rollout.states[key] for key in ("robot_pos", "object_pos", "object_yaw"))
    forces = rollout.contact_forces
    model = PushTermsModel([1.0, 0.0], 0.0, symmetry=4)
    with pytest.raises(ValueError, match="object_pos"):
        push_terms(model, robot, obj[:, :, :2], yaw, forces)
    with pytest.raises(ValueError, match="robot_pos"):
        push_terms(model, robot[..., 0], obj, yaw, forces)
    with pytest.raises(ValueError, match="object_yaw"):
        push_terms(model, robot, obj, yaw.double(), forces)
    with pytest.raises(ValueError, match="contact_forces"):
        push_terms(model, robot, obj, yaw, forces[..., :1])
    with pytest.raises(ValueError, match="rows"):
        push_terms(PushTermsModel(torch.zeros(3, 2), 0.0), robot, obj, yaw, forces)
    with pytest.raises(ValueError, match="goal_pos"):
        PushTermsModel([math.nan, 0.0], 0.0)
    with pytest.raises(ValueError, match="goal_pos"):
        PushTermsModel([1.0, 0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="goal_yaw"):
        PushTermsModel([1.0, 0.0], math.inf)
    with pytest.raises(ValueError, match="symmetry"):
        PushTermsModel([1.0, 0.0], 0.0, symmetry=0)
    with pytest.raises(ValueError, match="contact_groups"):
        PushTermsModel([1.0, 0.0], 0.0, contact_groups=(-1,))


@pytest.mark.parametrize("rows", [1, 3])
def test_the_weighted_launch_gives_the_weighted_sum_of_the_terms(rows):
    rollout = _rollout(3)
    model = PushTermsModel(torch.tensor([1.0, 0.0]), 0.3, symmetry=4)
    states = rollout.states
    args = (model, states["robot_pos"], states["object_pos"], states["object_yaw"], rollout.contact_forces)
    weights = torch.rand(rows, 5, generator=torch.Generator().manual_seed(rows)) + 0.1
    expected = push_terms(*args) @ weights.T if rows == 1 else (push_terms(*args) * weights[:, None, None]).sum(-1)
    costs = push_terms(*args, weights[0] if rows == 1 else weights)
    assert costs.shape == (3, 64, 8)
    torch.testing.assert_close(costs, expected.reshape(3, 64, 8), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="weights"):
        push_terms(*args, torch.ones(2, 5))
