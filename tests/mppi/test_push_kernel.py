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


def test_a_cost_bound_to_its_rollout_is_its_forward_and_follows_new_goals_weights_and_contents():
    rollout = _rollout(2)
    cost = push_cost([1.0, 0.0], 0.3, 1.0, 2.0, 0.5, 0.3, 0.1, symmetry=4)
    bound = cost.bind(rollout)
    with torch.no_grad():
        assert torch.equal(bound.step_costs(None), cost(rollout, None))
        assert bound.terminal() is None  # no terminal weight: nothing to add
        cost.terms["object_to_goal"].set_goal([0.0, 1.0])  # a new goal of one term
        cost.terms["push_alignment"].set_goal([0.0, 1.0])
        cost.set_weights(torch.log(torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0], [2.0, 0.5, 0.1, 3.0, 1.0]])))
        rollout.states["object_pos"].add_(0.1)  # the buffers' contents change between calls
        assert torch.equal(bound.step_costs(None), cost(rollout, None))
        cost.terminal_weight = 2.0
        assert torch.equal(bound.terminal(), cost.terminal(rollout))
    costs = bound.step_costs(None)  # a gradient asked for the log-weights: the differentiable forward
    assert costs.requires_grad
    costs.sum().backward()
    assert cost.log_weights.grad is not None


def test_a_bound_cost_follows_log_weights_edited_in_place_and_weights_refilled_in_their_tensor():
    from aiflow.mppi.costs.push_kernel import BoundPushCost

    rollout = _rollout(2)
    cost = push_cost([1.0, 0.0], 0.3, 1.0, 2.0, 0.5, 0.3, 0.1, symmetry=4)
    bound = cost.bind(rollout)
    with torch.no_grad():
        first = bound.step_costs(None)
        cost.log_weights.add_(0.5)  # an optimiser's in-place step: exp(log_w) is taken again
        assert torch.equal(bound.step_costs(None), cost(rollout, None))
        assert not torch.equal(bound.step_costs(None), first)
    states = rollout.states
    launch = BoundPushCost(states["robot_pos"], states["object_pos"], states["object_yaw"], rollout.contact_forces)
    model = PushTermsModel(torch.tensor([1.0, 0.0]), 0.3, symmetry=4)
    weights = torch.ones(5)
    ones = launch(model, weights)
    weights.fill_(2.0)  # the same tensor (its descriptor is not set again) read anew
    assert torch.equal(launch(model, weights), launch(model, torch.full((5,), 2.0)))
    assert torch.allclose(launch(model, weights), 2 * ones)


def test_a_bound_cost_rejects_weights_of_the_wrong_shape():
    from aiflow.mppi.costs.push_kernel import BoundPushCost

    rollout = _rollout(2)
    states = rollout.states
    bound = BoundPushCost(states["robot_pos"], states["object_pos"], states["object_yaw"], rollout.contact_forces)
    model = PushTermsModel(torch.tensor([1.0, 0.0]), 0.3, symmetry=4)
    assert bound(model, torch.ones(5)).shape == (2, 64, 8)
    with pytest.raises(ValueError, match="weights"):
        bound(model, torch.ones(3, 5))
    with pytest.raises(ValueError, match="goals"):
        bound(PushTermsModel(torch.zeros(3, 2), torch.zeros(3)), torch.ones(5))


def test_a_bound_cost_stack_follows_new_modules():
    from aiflow.mppi.costs import CostStack

    rollout = _rollout(2)
    first = push_cost([1.0, 0.0], 0.3, 1.0, 2.0, 0.5, 0.3, 0.1, symmetry=4)
    second = push_cost([0.0, 1.0], 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, symmetry=4)
    stack = CostStack([first, first])
    bound = stack.bind(rollout)
    controls = torch.zeros(2, 64, 8, 3)
    with torch.no_grad():
        assert torch.equal(bound.step_costs(controls), first(rollout, controls))
        stack.set_costs([second, second])
        assert torch.equal(bound.step_costs(controls), second(rollout, controls))
        assert torch.equal(bound.terminal(), stack.terminal(rollout))
    assert CostStack([first, second]).bind(rollout) is None  # two modules: the stack is called as usual
