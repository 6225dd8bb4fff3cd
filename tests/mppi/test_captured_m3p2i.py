"""M3P2I on the push-pull costs (and push-pull MPPI) as captured Warp CPU graphs
(:mod:`aiflow.mppi.captured_iteration`) gives the commands of the recorded launches run one by one
(``capture=False``) to the bit, in closed loop: across a noise bank's refill, with several episodes and moving
obstacles, after the modes, the active mask, the goal or the weights change, with a world whose state turns NaN; a
setting the graphs do not cover runs the recorded launches."""

from __future__ import annotations

import math

import pytest
import torch

from aiflow.mppi import MPPI
from aiflow.mppi.costs.push_pull import PULL_WEIGHTS, PUSH_WEIGHTS, PushPullCost
from aiflow.mppi.m3p2i import M3P2I, Mode

SAMPLES, HORIZON, DT = 40, 6, 0.04
GOAL = (0.9, 0.9, 0.0)


def _modes(to_go, names=("push", "pull")):
    weights = {"push": PUSH_WEIGHTS, "pull": PULL_WEIGHTS}
    return [Mode(name, PushPullCost(GOAL, weights[name], DT, cost_to_go=to_go[name]),
                 behaviours={"suction": 1.0} if name == "pull" else {}) for name in names]  # fmt: skip


def _common(capture: bool, sampler: str = "halton") -> dict:
    limits = torch.tensor([0.5, 0.5, 1.0])
    return dict(control_dim=3, horizon=HORIZON, noise_sigma=torch.tensor([0.4, 0.4, 0.8]), sampler=sampler,
                num_knots=4, adaptation="bisection", u_min=-limits, u_max=limits, seed=0, record=False, fused=True,
                capture=capture)  # fmt: skip


def _m3p2i(capture: bool, episodes: int = 1, alpha_u: float = 0.98, sampler_name: str = "halton", **kwargs):
    """Push-pull M3P2I (push and pull, the task's costs-to-go) over ``episodes`` middle-corner starts and their
    nominal real worlds."""
    from tasks import _push_pull, push_pull

    to_go = _push_pull.configured_cost_to_go(push_pull.Config())
    planner, real = _push_pull.simulators(episodes, 2, SAMPLES, DT, 0)
    controller = M3P2I(planner, _modes(to_go), num_samples=SAMPLES, eta_bounds=(2.0, 4.0), alpha_u=alpha_u,
                       episodes=episodes, **_common(capture, sampler_name), **kwargs)  # fmt: skip
    configuration = _push_pull.CONFIGURATIONS["middle-corner"]
    start = _push_pull.start_states(configuration, episodes, torch.Generator().manual_seed(0))
    real.reset(start[0] if episodes == 1 else start)
    controller.to_go = to_go
    return controller, real


def _push_pull_mppi(capture: bool):
    from tasks import _push_pull, push_pull

    to_go = _push_pull.configured_cost_to_go(push_pull.Config())
    planner, real = _push_pull.simulators(1, 1, SAMPLES, DT, 0)
    controller = MPPI(planner, PushPullCost(GOAL, PUSH_WEIGHTS, DT, cost_to_go=to_go["push"]), num_samples=SAMPLES,
                      eta_bounds=(2.0, 4.0), **_common(capture))  # fmt: skip
    configuration = _push_pull.CONFIGURATIONS["middle-corner"]
    real.reset(_push_pull.start_states(configuration, 1, torch.Generator().manual_seed(0))[0])
    return controller, real


def _state(real, episodes: int):
    """The real worlds' state: batch ``()`` for one world, ``(E,)`` for several."""
    return real.state if episodes == 1 else real.state.reshape(episodes)


def _bit_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal values, NaN where the other is NaN (no cost is NaN since a broken world's terminal cost-to-go is set
    to +inf with its step costs, but the comparison stays safe for the plans and weights as well)."""
    return a.shape == b.shape and a.dtype == b.dtype and bool(((a == b) | (a.isnan() & b.isnan())).all())


def _step_both(pair, steps: int, episodes: int = 1, captures: bool = True, before=None):
    """Run both controllers in their closed loops for ``steps`` commands and assert bitwise-equal results."""
    (captured, real_a), (plain, real_b) = pair
    for step in range(steps):
        if before is not None:
            before(step)
        command_a = captured.command(_state(real_a, episodes))
        command_b = plain.command(_state(real_b, episodes))
        if captures:
            graphs = captured._captured  # the graphs of the current simulator ran
            assert graphs is not None and graphs.recorded.simulator is captured.model.simulator
            assert graphs._key is not None and graphs._update_key is not None
        else:
            assert captured._captured is None
        assert plain._captured is None
        assert torch.equal(command_a, command_b), (command_a, command_b)
        names = ["plan", "best_sample", "log_beta"]
        if isinstance(captured, M3P2I):
            names += ["blend", "log_global_beta"]
        for name in names:
            assert torch.equal(getattr(captured, name), getattr(plain, name)), name
        keys = ["costs", "weights", "eta", "min_cost", "feasible"]
        if isinstance(captured, M3P2I):
            keys += ["global_eta", "global_feasible", "mode_share"]
        for key in keys:
            assert _bit_equal(captured.info[key], plain.info[key]), key
        real_a.step(command_a)
        real_b.step(command_b)


@pytest.mark.parametrize("alpha_u", [0.98, 1.0])
def test_captured_m3p2i_gives_the_recorded_launches_commands_to_the_bit_across_a_bank_refill(alpha_u):
    pair = (_m3p2i(True, alpha_u=alpha_u), _m3p2i(False, alpha_u=alpha_u))
    _step_both(pair, 20)  # banks of 16 calls: one refill inside
    assert pair[0][0].sampler._drawn is pair[0][0]._captured._bank


def test_several_episodes_with_moving_obstacles_and_a_changing_active_mask_give_the_same_commands():
    episodes = 3
    pair = (_m3p2i(True, episodes), _m3p2i(False, episodes))
    obstacle = torch.tensor([[0.3, 0.2], [-0.4, 0.5], [0.0, -0.6]])

    def before(step):
        for controller, _ in pair:  # new obstacle rows every step, as the task sets them
            for mode in controller.modes:
                mode.cost.set_obstacle(obstacle + 0.01 * step, torch.full((episodes, 2), 0.1))
        if step == 3:
            for controller, _ in pair:  # pull off in episode 1
                controller.set_modes(controller.modes, torch.tensor([[True, True], [True, False], [True, True]]))
        if step == 6:
            for controller, _ in pair:
                controller.active[0, 2] = False  # edited in place: push off in episode 2

    _step_both(pair, 9, episodes, before=before)


def test_new_modes_a_new_goal_and_new_weights_are_seen_by_the_captured_iteration():
    pair = (_m3p2i(True), _m3p2i(False))
    _step_both(pair, 3)
    graph = pair[0][0]._captured._graph
    for controller, _ in pair:
        for mode in controller.modes:
            mode.cost.set_goal((0.7, 0.8, 0.3))
        controller.modes[1].cost.set_weights({**PULL_WEIGHTS, "orientation": 5.0})
    _step_both(pair, 3)
    assert pair[0][0]._captured._graph is graph  # the new goal and weights were copied into the bound tables
    for controller, _ in pair:  # the pull mode dropped (one mode: another simulator), then back with a new name
        controller.set_modes(_modes(controller.to_go, ("push",)))
    _step_both(pair, 3)
    for controller, _ in pair:
        controller.set_modes(_modes(controller.to_go, ("push", "pull")) + [])
    _step_both(pair, 3)


def test_a_world_whose_state_turns_nan_gets_no_weight_and_the_command_stays_finite():
    pair = (_m3p2i(True), _m3p2i(False))
    for controller, _ in pair:
        controller.model.simulator.world_params[5, 2] = math.nan  # world 5's object mass: its rollout turns NaN
    _step_both(pair, 4)
    controller = pair[0][0]
    costs = controller.info["costs"]
    assert float(costs[0, 5]) == math.inf and bool(torch.isfinite(costs[0, 6:]).all())  # +inf, not NaN
    assert controller.info["weights"][0, 5] == 0 and bool(torch.isfinite(controller.plan).all())


def test_push_pull_mppi_gives_the_same_commands():
    _step_both((_push_pull_mppi(True), _push_pull_mppi(False)), 18)


def test_a_global_search_that_is_not_fused_runs_the_recorded_launches():
    kwargs = dict(global_eta_bounds=(4.0, 8.0))
    pair = (_m3p2i(True, **kwargs), _m3p2i(False, **kwargs))
    for controller, _ in pair:
        controller.adaptation = "multiplicative"  # the global search by the torch stages
        controller.eta_bounds = None  # (the per-mode temperatures fixed, so the recorded evaluation applies)
    _step_both(pair, 3, captures=False)


def test_a_hooked_cost_runs_the_recorded_launches():
    pair = (_m3p2i(True), _m3p2i(False))
    for controller, _ in pair:
        controller.model.cost.register_forward_hook(lambda module, args, out: None)
    _step_both(pair, 3, captures=False)


def test_two_rollout_threads_give_the_same_commands_and_a_new_thread_count_recaptures():
    pair = (_m3p2i(True), _m3p2i(False))
    for controller, _ in pair:
        controller.model.simulator.set_threads(2)
    _step_both(pair, 5)
    captured = pair[0][0]._captured  # the sampling graph, then the scored rollout's launch per thread
    assert len(captured._graph[0]) == 1 and captured._scored_round is not None
    graph = captured._graph
    for controller, _ in pair:
        controller.model.simulator.set_threads(1)
    _step_both(pair, 3)
    assert captured._graph is not graph and captured._scored_round is None  # one graph: sampling, scored rollout


@pytest.mark.parametrize("sampler", ["halton", "gaussian"])
def test_a_discount_with_the_terminal_cost_to_go_gives_the_same_commands(sampler):
    pair = (_m3p2i(True, gamma=0.9, sampler_name=sampler), _m3p2i(False, gamma=0.9, sampler_name=sampler))
    _step_both(pair, 6)


def test_costs_whose_float32_sum_overflows_take_the_float64_sum_and_the_torch_stages():
    pair = (_m3p2i(True), _m3p2i(False))
    for controller, _ in pair:
        for mode in controller.modes:  # about 1e38 per step: finite; the sum over the horizon overflows float32
            mode.cost.set_weights({**PUSH_WEIGHTS, "object_to_goal": 1e38})
    (captured, real_a), (plain, real_b) = pair
    for _ in range(3):
        command_a, command_b = captured.command(real_a.state), plain.command(real_b.state)
        assert captured._captured is not None and captured.info["costs"].dtype == torch.float64
        assert bool(torch.isfinite(captured.info["costs"]).all())
        assert torch.equal(command_a, command_b) and torch.equal(captured.blend, plain.blend)
        assert torch.equal(captured.plan, plain.plan) and torch.equal(captured.log_global_beta, plain.log_global_beta)
        real_a.step(command_a)
        real_b.step(command_b)


def test_modes_scored_by_different_cost_classes_run_the_recorded_launches():
    from aiflow.mppi import push_cost

    def mixed(capture):
        controller, real = _m3p2i(capture)
        weighted = push_cost(torch.tensor(GOAL[:2]), GOAL[2], 1.0, 5.0, 0.5, 1.0, 0.1, symmetry=4)
        controller.set_modes([controller.modes[0], Mode("weighted", weighted)])  # two runs in the cost stack
        return controller, real

    _step_both((mixed(True), mixed(False)), 3, captures=False)


@pytest.mark.parametrize("fuse", [True, False])
def test_more_rollout_threads_than_samples_per_problem_give_the_same_commands(fuse, monkeypatch):
    from aiflow.mppi.captured_iteration import CapturedIteration
    from tasks import _push_pull, push_pull

    monkeypatch.setattr(CapturedIteration, "fuse_step_costs", fuse)

    def small(capture):
        planner, real = _push_pull.simulators(1, 2, 3, DT, 0)
        to_go = _push_pull.configured_cost_to_go(push_pull.Config())
        controller = M3P2I(planner, _modes(to_go), num_samples=3, eta_bounds=(1.0, 2.0), **_common(capture))
        planner.set_threads(4)  # 6 worlds, 3 samples per problem: the fourth thread has none to score
        configuration = _push_pull.CONFIGURATIONS["middle-corner"]
        real.reset(_push_pull.start_states(configuration, 1, torch.Generator().manual_seed(0))[0])
        return controller, real

    pair = (small(True), small(False))
    _step_both(pair, 4)
    # the sampling graph (the scored rollout's launch per thread after it), or with three cost graphs (3 samples per
    # problem: the fourth thread has none)
    assert len(pair[0][0]._captured._graph[0]) == (1 if fuse else 4)
