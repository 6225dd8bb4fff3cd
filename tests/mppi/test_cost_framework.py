"""The generic cost framework: goals set one way on every term, the per-problem cost stack."""

import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.mppi.costs import (
    ContactForce,
    ControlEffort,
    CostStack,
    OrientationToGoal,
    PositionToGoal,
    WeightedCost,
    push_cost,
)
from physics.protocol import Rollout


def _random_rollout(batch, samples=16, horizon=4, seed=0):
    generator = torch.Generator().manual_seed(seed)
    states = TensorDict(
        {
            "robot_pos": torch.randn(batch, samples, horizon, 2, generator=generator),
            "object_pos": torch.randn(batch, samples, horizon, 2, generator=generator),
            "object_yaw": torch.randn(batch, samples, horizon, 1, generator=generator),
        },
        batch_size=(batch, samples, horizon),
    )
    return Rollout(states, torch.rand(batch, samples, horizon, 2, generator=generator))


@pytest.mark.parametrize(
    "term, bad",
    [
        (PositionToGoal("robot_pos", torch.zeros(2)), torch.zeros(3)),
        (PositionToGoal("robot_pos", torch.zeros(2)), torch.zeros(2, 2, 2)),
        (OrientationToGoal(0.0), torch.zeros(2, 1)),
    ],
)
def test_a_goal_of_the_wrong_shape_is_rejected(term, bad):
    with pytest.raises(ValueError, match="goal: expected shape"):
        term.set_goal(bad)


def test_a_non_finite_goal_is_rejected():
    term = PositionToGoal("robot_pos", torch.zeros(2))
    with pytest.raises(ValueError, match="goal: contains NaN"):
        term.set_goal(torch.tensor([math.nan, 0.0]))
    with pytest.raises(ValueError, match="goal: contains NaN"):
        term.goal = torch.tensor([math.inf, 0.0])


def test_every_goal_change_bumps_the_version_and_the_caller_keeps_its_tensor():
    caller = torch.tensor([1.0, 2.0])
    term = PositionToGoal("robot_pos", caller)
    caller.fill_(5.0)
    assert torch.equal(term.goal, torch.tensor([1.0, 2.0]))
    version = term.goal_version
    term.set_goal(torch.zeros(2))
    term.goal = torch.ones(3, 2)  # one row per problem
    assert term.goal_version == version + 2 and term.per_problem


def test_per_problem_goals_score_each_problem_against_its_own_goal():
    rollout = _random_rollout(3)
    goals = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, -2.0]])
    per_problem = PositionToGoal("robot_pos", goals)(rollout, None)
    for b in range(3):
        alone = PositionToGoal("robot_pos", goals[b])(rollout, None)[b]
        assert torch.allclose(per_problem[b], alone)


def test_the_fused_push_kernel_follows_a_goal_assigned_to_a_term():
    fused, reference = push_cost([1.0, 0.0], 0.0, 1, 2, 3, 4, 5, symmetry=4), None
    reference = push_cost([1.0, 0.0], 0.0, 1, 2, 3, 4, 5, symmetry=4, fused=False)
    rollout = _random_rollout(1)
    with torch.no_grad():
        fused(rollout, None)  # builds the kernel's model
        for cost in (fused, reference):
            cost.terms["object_to_goal"].goal = torch.tensor([-1.0, 0.5])
            cost.terms["push_alignment"].goal = torch.tensor([-1.0, 0.5])
            cost.terms["object_orientation"].set_goal(0.3)
        assert torch.allclose(fused(rollout, None), reference(rollout, None), rtol=1e-5, atol=1e-4)
        for cost in (fused, reference):  # and per-problem goals after shared ones
            cost.terms["object_to_goal"].goal = torch.tensor([[2.0, 0.5]])
        assert torch.allclose(fused(rollout, None), reference(rollout, None), rtol=1e-5, atol=1e-4)


def _two_costs():
    reach = WeightedCost({"goal": PositionToGoal("robot_pos", torch.tensor([1.0, 1.0]))}, {"goal": 2.0})
    effort = WeightedCost(
        {"goal": PositionToGoal("object_pos", torch.zeros(2)), "effort": ControlEffort(), "hit": ContactForce()},
        {"goal": 1.0, "effort": 0.5, "hit": 3.0},
        terminal_weight=4.0,
    )
    return reach, effort


def test_a_cost_stack_scores_each_row_with_its_own_module():
    reach, effort = _two_costs()
    stack = CostStack([reach, effort, effort])
    rollout = _random_rollout(3)
    controls = torch.randn(3, 16, 4, 2)
    costs = stack(rollout, controls)
    assert costs.shape == (3, 16, 4)
    assert torch.allclose(costs[0], reach(rollout, controls)[0])
    assert torch.allclose(costs[1:], effort(rollout, controls)[1:])
    terminal = stack.terminal(rollout)
    assert torch.equal(terminal[0], torch.zeros(16)) and torch.allclose(terminal[1:], effort.terminal(rollout)[1:])


def test_a_cost_stack_of_one_module_gives_that_modules_terminal_costs():
    _, effort = _two_costs()
    rollout = _random_rollout(3)
    assert torch.equal(CostStack([effort] * 3).terminal(rollout), effort.terminal(rollout))
    reach = CostStack([_two_costs()[0]] * 3)  # a module without terminal costs: zeros
    assert torch.equal(reach.terminal(rollout), torch.zeros(3, 16))


def test_a_cost_stack_can_change_its_modules_and_checks_the_rows():
    reach, effort = _two_costs()
    stack = CostStack([reach, effort])
    stack.set_costs([effort])
    assert len(stack) == 1
    with pytest.raises(ValueError, match="expected B=1 problems"):
        stack(_random_rollout(2), torch.zeros(2, 16, 4, 2))
    with pytest.raises(ValueError, match="costs: expected a non-empty"):
        CostStack([])


def test_gradients_reach_the_log_weights_of_every_stacked_cost():
    reach, effort = _two_costs()
    stack = CostStack([reach, effort])
    stack(_random_rollout(2), torch.randn(2, 16, 4, 2)).sum().backward()
    assert reach.log_weights.grad is not None and effort.log_weights.grad is not None
