import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.mppi import (
    CircleClearance,
    ContactForce,
    PushAlignment,
    WeightedCost,
    push_cost,
    wrap_angle,
)
from aiflow.mppi.costs import OrientationToGoal, PositionToGoal
from physics.protocol import Rollout


def _rollout(robot, obj, yaw=0.0, forces=(0.0, 0.0)):
    """One problem, one sample, one step."""
    states = TensorDict(
        {
            "robot_pos": torch.tensor(robot).view(1, 1, 1, 2),
            "object_pos": torch.tensor(obj).view(1, 1, 1, 2),
            "object_yaw": torch.tensor([yaw]).view(1, 1, 1, 1),
        },
        batch_size=(1, 1, 1),
    )
    return Rollout(states, torch.tensor(forces).view(1, 1, 1, -1))


def test_push_alignment_is_zero_behind_the_object_and_two_in_front():
    goal = torch.tensor([1.0, 0.0])
    behind = PushAlignment(goal)(_rollout([-0.5, 0.0], [0.0, 0.0]), None)
    in_front = PushAlignment(goal)(_rollout([0.5, 0.0], [0.0, 0.0]), None)
    assert math.isclose(behind.item(), 0.0, abs_tol=1e-6)
    assert math.isclose(in_front.item(), 2.0, abs_tol=1e-6)


def test_orientation_term_respects_the_symmetry():
    term = OrientationToGoal(0.0, symmetry=4)
    assert math.isclose(term(_rollout([0, 0], [0, 0], yaw=math.pi / 2 + 0.1), None).item(), 0.1, abs_tol=1e-5)
    assert torch.allclose(wrap_angle(torch.tensor([3 * math.pi / 2])), torch.tensor([-math.pi / 2]))


def test_contact_force_term_sums_the_selected_groups():
    rollout = _rollout([0, 0], [0, 0], forces=(2.0, 3.0))
    assert ContactForce((1,))(rollout, None).item() == 3.0
    assert ContactForce()(rollout, None).item() == 5.0


def test_push_cost_is_the_weighted_sum_of_the_thesis_terms():
    cost = push_cost([1.0, 0.0], 0.0, w_t=0.2, w_Op=2.0, w_Or=3.0, w_a=0.6, w_c=10.0)
    rollout = _rollout([-0.5, 0.0], [0.0, 0.0], yaw=0.1, forces=(0.5, 0.0))
    expected = 0.2 * 0.5 + 2.0 * 1.0 + 3.0 * 0.1 + 0.6 * 0.0 + 10.0 * 0.5
    assert math.isclose(cost(rollout, None).item(), expected, rel_tol=1e-5)


def test_batched_log_weights_give_one_cost_per_problem():
    goal = torch.tensor([1.0, 0.0])
    cost = WeightedCost({"goal": PositionToGoal("robot_pos", goal)}, {"goal": 1.0})
    cost.set_weights(torch.log(torch.tensor([[1.0], [3.0]])))
    states = TensorDict({"robot_pos": torch.zeros(2, 4, 5, 2)}, batch_size=(2, 4, 5))
    values = cost(Rollout(states, torch.zeros(2, 4, 5, 1)), None)
    assert values.shape == (2, 4, 5)
    assert torch.allclose(values[1], 3 * values[0])


def test_weights_are_stored_as_logs_and_gradients_reach_them():
    goal = torch.tensor([1.0, 0.0])
    cost = WeightedCost({"goal": PositionToGoal("robot_pos", goal)}, {"goal": 2.0})
    assert math.isclose(cost.log_weights.item(), math.log(2.0), rel_tol=1e-6)
    states = TensorDict({"robot_pos": torch.zeros(1, 1, 1, 2)}, batch_size=(1, 1, 1))
    cost(Rollout(states, torch.zeros(1, 1, 1, 1)), None).sum().backward()
    assert math.isclose(cost.log_weights.grad.item(), 2.0, rel_tol=1e-6)  # d(e^l * 1)/dl


def test_invalid_weights_are_rejected():
    goal = torch.tensor([1.0, 0.0])
    with pytest.raises(ValueError, match="weights"):
        WeightedCost({"goal": PositionToGoal("robot_pos", goal)}, {"goal": -1.0})
    with pytest.raises(ValueError, match="weights"):
        WeightedCost({"goal": PositionToGoal("robot_pos", goal)}, {"other": 1.0})


def test_circle_clearance_penalises_the_margin_and_collisions():
    term = CircleClearance(torch.tensor([[0.0, 0.0, 0.5]]), robot_radius=0.2, margin=0.1)
    states = TensorDict({"robot_pos": torch.tensor([[[[2.0, 0.0], [0.75, 0.0], [0.6, 0.0]]]])}, batch_size=(1, 1, 3))
    values = term(Rollout(states, torch.zeros(1, 1, 3, 1)), None)[0, 0]
    assert torch.allclose(values, torch.tensor([0.0, 0.5, 3.0]), atol=1e-5)


def test_euclidean_distance_equals_the_norm_of_the_difference():
    from aiflow.mppi.costs import euclidean_distance

    generator = torch.Generator().manual_seed(0)
    for dim in (2, 3):
        a, b = torch.randn(4, 5, dim, generator=generator), torch.randn(5, dim, generator=generator)
        assert torch.allclose(euclidean_distance(a, b), (a - b).norm(dim=-1), atol=1e-6)


def test_contact_force_groups_as_slice_or_gather_sum_the_same_columns():
    forces = torch.rand(2, 5, 4, 3)
    rollout = Rollout(states=TensorDict({}, batch_size=(2, 5, 4)), contact_forces=forces)
    assert torch.equal(ContactForce((0, 1))(rollout, None), forces[..., :2].abs().sum(-1))
    assert torch.equal(ContactForce((1, 2))(rollout, None), forces[..., 1:].abs().sum(-1))
    assert torch.allclose(ContactForce((0, 2))(rollout, None), forces[..., [0, 2]].abs().sum(-1))
    assert torch.equal(ContactForce(())(rollout, None), torch.zeros(2, 5, 4))


def _random_rollout(batch, samples=32, horizon=6, seed=0):
    generator = torch.Generator().manual_seed(seed)
    rows = torch.randn(batch * samples, horizon, 12, generator=generator)
    flat = {"robot_pos": rows[..., 0:2], "object_pos": rows[..., 6:8], "object_yaw": 5 * rows[..., 8:9]}
    states = TensorDict(
        {key: value.view(batch, samples, horizon, -1) for key, value in flat.items()},
        batch_size=(batch, samples, horizon),
    )
    return Rollout(states, torch.rand(batch, samples, horizon, 2, generator=generator))


def _pair(**kwargs):
    """The same push cost with and without the fused terms."""
    args = ([1.0, 0.0], 0.2, 0.2, 6.0, 2.0, 0.6, 10.0)
    return push_cost(*args, **kwargs), push_cost(*args, fused=False, **kwargs)


@pytest.mark.parametrize("symmetry", [4, 1])
def test_fused_push_cost_equals_the_torch_weighted_cost_with_per_problem_weights_and_goals(symmetry):
    fused, reference = _pair(symmetry=symmetry)
    batch = 3
    rollout = _random_rollout(batch)
    log_weights = torch.randn(batch, 5, generator=torch.Generator().manual_seed(2))
    goals = torch.randn(batch, 2, generator=torch.Generator().manual_seed(3))
    for cost in (fused, reference):
        cost.set_weights(log_weights)
        cost.terms["object_to_goal"].set_goal(goals)
        cost.terms["push_alignment"].set_goal(goals)
        cost.terms["object_orientation"].set_goal(torch.tensor([0.0, 1.0, -2.0]))
    with torch.no_grad():
        assert torch.allclose(fused.term_values(rollout, None), reference.term_values(rollout, None), atol=2e-5)
        assert torch.allclose(fused(rollout, None), reference(rollout, None), rtol=1e-5, atol=1e-4)
    shared = _pair(symmetry=symmetry)
    assert torch.allclose(shared[0](rollout, None), shared[1](rollout, None), rtol=1e-5, atol=1e-4)


def test_fused_push_terms_follow_a_new_goal():
    fused, reference = _pair(symmetry=4)
    rollout = _random_rollout(1)
    fused(rollout, None)
    for cost in (fused, reference):
        cost.terms["object_to_goal"].set_goal(torch.tensor([-1.0, 0.5]))
        cost.terms["push_alignment"].set_goal(torch.tensor([-1.0, 0.5]))
        cost.terms["object_orientation"].goal.fill_(0.7)  # in place
    assert torch.allclose(fused(rollout, None), reference(rollout, None), rtol=1e-5, atol=1e-4)


def test_log_weight_gradients_are_the_same_on_the_fused_and_the_torch_path():
    fused, reference = _pair(symmetry=4)
    rollout = _random_rollout(1)
    for cost in (fused, reference):
        cost(rollout, None).sum().backward()
    assert torch.allclose(fused.log_weights.grad, reference.log_weights.grad, rtol=1e-4)


def test_a_rollout_that_requires_grad_takes_the_torch_terms():
    fused, _ = _pair(symmetry=4)
    rollout = _random_rollout(1)
    position = rollout.states["object_pos"].clone().requires_grad_(True)
    rollout.states.set("object_pos", position)
    fused(rollout, None).sum().backward()
    assert position.grad is not None and torch.isfinite(position.grad).all()


def test_fused_push_terms_reject_other_terms():
    from aiflow.mppi.costs import FusedPushTerms

    with pytest.raises(ValueError, match="terms"):
        FusedPushTerms({"goal": PositionToGoal("robot_pos", torch.zeros(2))})


def test_a_float64_rollout_takes_the_torch_terms():
    fused, reference = _pair(symmetry=4)
    rollout = _random_rollout(1)
    double = Rollout(rollout.states.apply(lambda x: x.double()), rollout.contact_forces.double())
    assert fused(double, None).dtype == torch.float64
    assert torch.allclose(fused(double, None), reference(double, None))
