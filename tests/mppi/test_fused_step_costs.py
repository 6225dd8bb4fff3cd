"""The captured MPPI and M3P2I iteration with the step costs scored inside the rollout
(``CapturedIteration.fuse_step_costs``, :func:`physics.planar_push.costed_rollout_kernel`) gives the step costs,
cost-to-go, costs and commands of the rollout followed by the cost's launches to the bit: omni-push MPPI in closed
loop with one and three episodes, after new goals and weights, with a world whose state turns NaN and with two
rollout threads; push-pull M3P2I with its costs-to-go, moving obstacles, a NaN world, one and two threads."""

from __future__ import annotations

import math

import pytest
import torch

from aiflow.mppi import captured_iteration as captured_module
from aiflow.mppi.costs.push_kernel import push_terms

SAMPLES, HORIZON = 48, 6


def _omni_push(episodes: int = 1):
    """A captured, fused omni-push MPPI (box A) over ``episodes`` problems with their nominal real worlds."""
    from tasks import omni_push
    from tasks._push import initial_state, make_controller

    config = omni_push.Config(trials=1, num_samples=SAMPLES, horizon=HORIZON)
    case = omni_push.cases()["box_A"]
    planner, real = omni_push.simulators(case, episodes, config)
    controller = make_controller(case, planner, episodes, SAMPLES, HORIZON, config.noise_sigma,
                                 (config.eta_min_fraction, config.eta_max_fraction), 0, "cpu", fused=True)  # fmt: skip
    controller.capture = True
    start = initial_state(case, episodes, 0.0, torch.Generator().manual_seed(0))
    real.reset(start[0] if episodes == 1 else start)
    real.step(torch.zeros(3) if episodes == 1 else torch.zeros(episodes, 3))
    return controller, real


def _command(controller, state, fuse: bool, monkeypatch) -> torch.Tensor:
    with monkeypatch.context() as patch:
        patch.setattr(captured_module.CapturedIteration, "fuse_step_costs", fuse)
        command = controller.command(state)
    assert controller._captured._fused is fuse  # the path asked for ran
    return command


def _step_both(pair, steps: int, monkeypatch, check=None):
    """Both controllers (scored inside the rollout, then after it) in their closed loops for ``steps`` commands:
    bitwise-equal step costs, costs, plans and commands."""
    (fused, real_a), (unfused, real_b) = pair
    for _ in range(steps):
        command_a = _command(fused, real_a.state, True, monkeypatch)
        command_b = _command(unfused, real_b.state, False, monkeypatch)
        torch.testing.assert_close(fused._captured.step_costs, unfused._captured.step_costs, rtol=0, atol=0,
                                   equal_nan=True)  # fmt: skip
        assert torch.equal(command_a, command_b), (command_a, command_b)
        for name in ("plan", "best_sample", "log_beta"):
            assert torch.equal(getattr(fused, name), getattr(unfused, name)), name
        for key in ("costs", "weights", "eta"):
            assert torch.equal(fused.info[key], unfused.info[key]), key
        if check is not None:
            check(fused)
        real_a.step(command_a)
        real_b.step(command_b)


def test_the_rollouts_own_step_costs_are_the_push_kernels_on_its_states():
    controller, real = _omni_push()
    controller.command(real.state)
    captured = controller._captured
    assert captured._fused and len(captured._graph[0]) == 1  # one graph: sampling, then the scored rollout
    rollout, cost = captured.recorded.rollout, controller.model.cost
    push_model = cost.fused._terms_model(rollout.contact_forces.shape[-1])
    states = rollout.states
    expected = push_terms(push_model, states["robot_pos"], states["object_pos"], states["object_yaw"],
                          rollout.contact_forces, cost.detached_weights())  # fmt: skip
    assert torch.equal(captured.step_costs, expected)


def test_scored_inside_the_rollout_the_closed_loop_is_the_same_to_the_bit(monkeypatch):
    _step_both((_omni_push(), _omni_push()), 18, monkeypatch)  # a noise bank's refill inside


def test_three_episodes_new_goals_and_new_weights_give_the_same_closed_loop(monkeypatch):
    pair = (_omni_push(3), _omni_push(3))
    _step_both(pair, 3, monkeypatch)
    graphs = pair[0][0]._captured._graph
    for controller, _ in pair:
        terms = controller.model.cost.terms
        terms["object_to_goal"].set_goal(torch.tensor([[0.4, -0.2], [0.1, 0.3], [-0.2, 0.0]]))
        terms["push_alignment"].set_goal(torch.tensor([[0.4, -0.2], [0.1, 0.3], [-0.2, 0.0]]))
        controller.model.cost.set_weights(torch.log(torch.tensor([[1.0, 5.0, 0.5, 1.0, 0.1]])).expand(3, 5) + 0.1
                                          * torch.arange(3.0)[:, None])  # fmt: skip
    _step_both(pair, 3, monkeypatch)
    for controller, _ in pair:
        with torch.no_grad():
            controller.model.cost.log_weights.add_(0.3)  # edited in place
    _step_both(pair, 3, monkeypatch)
    assert pair[0][0]._captured._graph is not graphs  # the weight rows' new shape: recaptured


def test_a_world_whose_state_turns_nan_still_gets_an_infinite_cost(monkeypatch):
    pair = (_omni_push(), _omni_push())
    for controller, _ in pair:
        controller.model.simulator.world_params[5, 2] = math.nan  # world 5's object mass: its rollout turns NaN

    def check(controller):
        assert bool(torch.isnan(controller._captured.step_costs[0, 5]).any())  # the rollout's own cost of NaN rows
        costs = controller.info["costs"][0]
        assert costs[5] == math.inf and bool(torch.isfinite(costs[6:]).all())

    _step_both(pair, 3, monkeypatch, check)


def test_two_rollout_threads_score_their_chunks_and_give_the_same_closed_loop(monkeypatch):
    pair = (_omni_push(), _omni_push())
    for controller, _ in pair:
        controller.model.simulator.set_threads(2)
    _step_both(pair, 20, monkeypatch)  # past a balance period (16 calls): the chunks may move
    captured = pair[0][0]._captured
    # no graph on the calling thread: each rollout thread samples its chunk's inputs, then rolls and scores them
    assert captured._graph[0] == (None,) and captured._scored_round is not None
    other = pair[1][0]._captured  # the sampling, the simulator's threaded rollout, then a cost graph per thread
    assert other._scored_round is None and len(other._graph[0]) == 3


def test_rollout_threads_that_sample_their_own_chunks_give_the_samples_of_the_calling_threads_graph(monkeypatch):
    pair = (_omni_push(3), _omni_push(3))
    for controller, _ in pair:
        controller.model.simulator.set_threads(2)
    (own, real_a), (calling, real_b) = pair
    for step in range(20):  # past a balance period (16 calls): the chunks move, the samples must not
        command_a = own.command(real_a.state)
        with monkeypatch.context() as patch:
            patch.setattr(captured_module.CapturedIteration, "sample_on_threads", False)
            command_b = calling.command(real_b.state)
        assert torch.equal(own._captured.recorded.controls, calling._captured.recorded.controls), step
        assert torch.equal(command_a, command_b) and torch.equal(own.plan, calling.plan), step
        real_a.step(command_a)
        real_b.step(command_b)
    assert own._captured._graph[0] == (None,) and calling._captured._graph[0][0] is not None


def _m3p2i(episodes: int = 1):
    """A captured, fused push-pull M3P2I (push and pull with the task's costs-to-go) over ``episodes``
    middle-corner starts and their nominal real worlds."""
    from aiflow.mppi.costs.push_pull import PULL_WEIGHTS, PUSH_WEIGHTS, PushPullCost
    from aiflow.mppi.m3p2i import M3P2I, Mode
    from tasks import _push_pull, push_pull

    samples, dt, goal = 40, 0.04, (0.9, 0.9, 0.0)
    to_go = _push_pull.configured_cost_to_go(push_pull.Config())
    modes = [Mode("push", PushPullCost(goal, PUSH_WEIGHTS, dt, cost_to_go=to_go["push"])),
             Mode("pull", PushPullCost(goal, PULL_WEIGHTS, dt, cost_to_go=to_go["pull"]),
                  behaviours={"suction": 1.0})]  # fmt: skip
    planner, real = _push_pull.simulators(episodes, 2, samples, dt, 0)
    limits = torch.tensor([0.5, 0.5, 1.0])
    controller = M3P2I(planner, modes, num_samples=samples, eta_bounds=(2.0, 4.0), episodes=episodes, control_dim=3,
                       horizon=HORIZON, noise_sigma=torch.tensor([0.4, 0.4, 0.8]), num_knots=4,
                       adaptation="bisection", u_min=-limits, u_max=limits, seed=0, record=False, fused=True,
                       capture=True)  # fmt: skip
    start = _push_pull.start_states(_push_pull.CONFIGURATIONS["middle-corner"], episodes,
                                    torch.Generator().manual_seed(0))  # fmt: skip
    real.reset(start[0] if episodes == 1 else start)
    return controller, real


@pytest.mark.parametrize("threads", [1, 2])
def test_push_pull_step_costs_and_cost_to_go_in_the_rollout_give_m3p2i_to_the_bit(threads, monkeypatch):
    episodes = 2
    pair = (_m3p2i(episodes), _m3p2i(episodes))
    for controller, _ in pair:
        controller.model.simulator.set_threads(threads)
        controller.model.simulator.world_params[7, 2] = math.nan  # world 7's object mass: its rollout turns NaN
    obstacle = torch.tensor([[0.3, 0.2], [-0.4, 0.5]])
    for step in range(8):
        commands = []
        for (controller, real), fuse in zip(pair, (True, False), strict=True):
            for mode in controller.modes:  # new obstacle rows every step, as the task sets them
                mode.cost.set_obstacle(obstacle + 0.01 * step, torch.full((episodes, 2), 0.1))
            commands.append(_command(controller, real.state.reshape(episodes), fuse, monkeypatch))
            real.step(commands[-1])
        fused, unfused = (controller._captured for controller, _ in pair)
        assert fused._launches.has_terminal()
        for name in ("step_costs", "terminal"):
            torch.testing.assert_close(getattr(fused, name), getattr(unfused, name), rtol=0, atol=0, equal_nan=True)
        assert bool(torch.isnan(fused.terminal[0, 7]))  # the NaN world's own cost-to-go; its cost is +inf
        assert float(pair[0][0].info["costs"][0, 7]) == math.inf
        assert torch.equal(commands[0], commands[1]) and torch.equal(pair[0][0].plan, pair[1][0].plan)
