"""The MPPI iteration as captured Warp CPU graphs (:mod:`aiflow.mppi.captured_iteration`) gives the commands of the
recorded launches run one by one (``capture=False``) to the bit, in closed loop, across a noise bank's refill, after
the goal, the weights or the bounds change, with Gaussian noise and with a world whose state turns NaN."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI, push_cost
from aiflow.mppi import captured_iteration as captured_module
from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush

SAMPLES, HORIZON = 48, 6


def _omni_push(capture: bool, episodes: int = 1):
    """A fused omni-push MPPI (box A) over ``episodes`` problems with their nominal real worlds, stepped once (every
    state entry observed)."""
    from tasks import omni_push
    from tasks._push import initial_state, make_controller

    config = omni_push.Config(trials=1, num_samples=SAMPLES, horizon=HORIZON)
    case = omni_push.cases()["box_A"]
    planner, real = omni_push.simulators(case, episodes, config)
    controller = make_controller(case, planner, episodes, SAMPLES, HORIZON, config.noise_sigma,
                                 (config.eta_min_fraction, config.eta_max_fraction), 0, "cpu", fused=True)  # fmt: skip
    controller.capture = capture
    start = initial_state(case, episodes, 0.0, torch.Generator().manual_seed(0))
    real.reset(start[0] if episodes == 1 else start)
    real.step(torch.zeros(3) if episodes == 1 else torch.zeros(episodes, 3))
    return controller, real


def _pair(episodes: int = 1):
    return _omni_push(True, episodes), _omni_push(False, episodes)


def _step_both(pair, steps: int, check=None):
    """Run both controllers in their closed loops for ``steps`` commands and assert bitwise-equal results."""
    (captured, real_a), (plain, real_b) = pair
    for _ in range(steps):
        command_a, command_b = captured.command(real_a.state), plain.command(real_b.state)
        assert (
            captured._captured is not None
            and captured._captured._graph is not None
            and captured._captured._update is not None
        )  # the graphs ran
        assert plain._captured is None
        assert torch.equal(command_a, command_b), (command_a, command_b)
        for name in ("plan", "best_sample", "log_beta"):
            assert torch.equal(getattr(captured, name), getattr(plain, name)), name
        for key in ("costs", "weights", "eta", "min_cost", "feasible"):
            assert torch.equal(captured.info[key], plain.info[key]), key
        if check is not None:
            check(captured, command_a)
        real_a.step(command_a)
        real_b.step(command_b)


def test_the_captured_iteration_gives_the_recorded_launches_commands_to_the_bit_across_a_bank_refill():
    pair = _pair()
    sampler = pair[0][0].sampler
    _step_both(pair, 20)  # banks of 16 calls: one refill inside
    assert sampler._drawn is pair[0][0]._captured._bank  # the refilled bank is the buffer the graph reads


def test_several_episodes_with_per_problem_weights_give_the_same_commands():
    pair = _pair(episodes=3)
    _step_both(pair, 4)
    for controller, _ in pair:  # one weight row per problem (a tuner's candidates)
        controller.model.cost.set_weights(torch.log(torch.tensor([[1.0, 5.0, 0.5, 1.0, 0.1]])).expand(3, 5) + 0.1
                                          * torch.arange(3.0)[:, None])  # fmt: skip
    _step_both(pair, 4)


def test_a_new_goal_new_weights_and_new_bounds_are_seen_by_the_captured_iteration():
    pair = _pair()
    _step_both(pair, 3)
    graphs = pair[0][0]._captured._graph
    for controller, _ in pair:
        terms = controller.model.cost.terms
        terms["object_to_goal"].set_goal(torch.tensor([0.4, -0.2]))
        terms["push_alignment"].set_goal(torch.tensor([0.4, -0.2]))
    _step_both(pair, 3)
    assert pair[0][0]._captured._graph is graphs  # the new goal rows were copied into the bound ones
    for controller, _ in pair:
        with torch.no_grad():
            controller.model.cost.log_weights.add_(0.3)  # edited in place
    _step_both(pair, 3)
    for controller, _ in pair:
        controller.model.cost.set_weights(torch.zeros(5))  # a new parameter
        controller.u_max = torch.tensor([0.2, 0.3, 0.5])
    _step_both(pair, 3, check=lambda controller, command: None)
    assert bool((pair[0][0].plan <= torch.tensor([0.2, 0.3, 0.5]) + 1e-7).all())


def test_scaled_noise_gives_the_same_commands():
    pair = _pair()
    for controller, _ in pair:
        controller.set_exploration(noise_scale=0.6)
    _step_both(pair, 4)


def test_a_world_whose_state_turns_nan_gets_an_infinite_cost_and_the_command_stays_finite_and_bounded():
    pair = _pair()
    for controller, _ in pair:
        controller.model.simulator.world_params[5, 2] = math.nan  # world 5's object mass: its rollout turns NaN

    def check(controller, command):
        costs = controller.info["costs"][0]
        assert costs[5] == math.inf and bool(torch.isfinite(costs[6:]).all())
        assert bool(torch.isfinite(command).all()) and bool((command.abs() <= controller.u_max).all())

    _step_both(pair, 4, check)


def _gaussian(capture: bool, gamma: float = 1.0, weights=(1.0, 5.0, 0.5, 1.0, 0.1)):
    planner = PlanarPush(SAMPLES, randomisation=DEFAULT_RANDOMISATION, seed=0)
    cost = push_cost(torch.tensor([0.3, 0.1]), 0.0, *weights, symmetry=4)
    controller = MPPI(planner, cost, control_dim=3, num_samples=SAMPLES, horizon=HORIZON, sampler="gaussian",
                      noise_sigma=torch.tensor([0.3, 0.3, 0.6]), eta_bounds=(2.0, 8.0), adaptation="bisection",
                      u_min=-0.5, u_max=0.5, gamma=gamma, fused=True, capture=capture, seed=0)  # fmt: skip
    real = planner.clone()
    real.reset(TensorDict({"robot_pos": torch.tensor([-0.5, 0.0]), "robot_yaw": torch.zeros(1),
                           "object_pos": torch.zeros(2), "object_yaw": torch.zeros(1)}, batch_size=()))  # fmt: skip
    real.step(torch.zeros(3))
    return controller, real


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_gaussian_noise_drawn_into_the_graphs_bank_gives_the_same_commands(gamma):
    _step_both((_gaussian(True, gamma), _gaussian(False, gamma)), 6)


def test_step_costs_whose_float32_sum_overflows_take_the_float64_sum_and_the_torch_stages():
    huge = (0.0, 2e38, 0.0, 0.0, 0.0)  # about 6e37 per step: finite; their sum over 6 steps overflows float32
    pair = (_gaussian(True, weights=huge), _gaussian(False, weights=huge))
    (captured, real_a), (plain, real_b) = pair
    for _ in range(3):
        command_a, command_b = captured.command(real_a.state), plain.command(real_b.state)
        assert captured._captured is not None
        assert captured.info["costs"].dtype == torch.float64 and bool(torch.isfinite(captured.info["costs"]).all())
        assert torch.equal(command_a, command_b) and torch.equal(captured.plan, plain.plan)
        assert bool((command_a.abs() <= 0.5).all())
        real_a.step(command_a)
        real_b.step(command_b)


def test_without_cpu_capture_the_recorded_launches_run(monkeypatch):
    monkeypatch.setattr(captured_module, "capture_available", lambda: False)
    controller, real = _omni_push(True)
    command = controller.command(real.state)
    assert controller._captured is None and bool(torch.isfinite(command).all())


def test_the_graphs_are_left_out_of_a_controllers_copied_state():
    controller, real = _omni_push(True)
    controller.command(real.state)
    assert controller._captured is not None and controller.__getstate__()["_captured"] is None


def test_capture_must_be_a_bool():
    planner = PlanarPush(SAMPLES)
    with pytest.raises(ValueError, match="capture"):
        MPPI(planner, push_cost(torch.zeros(2), 0.0, 1, 1, 1, 1, 1), control_dim=3, num_samples=SAMPLES,
             horizon=HORIZON, fused=True, capture=1)  # fmt: skip


def test_two_rollout_threads_give_the_same_commands():
    pair = _pair()
    for controller, _ in pair:
        controller.model.simulator.set_threads(2)
    _step_both(pair, 5)
    captured = pair[0][0]._captured  # the sampling graph, then the scored rollout's launch per thread
    assert len(captured._graph[0]) == 1 and captured._scored_round is not None
