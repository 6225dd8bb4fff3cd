"""The control-rate shortcuts of the MPPI iteration give the results of the plain computation: the finiteness test
of a rollout over its state buffer, Halton-spline noise drawn in banks, and the fused controllers' stages 1 and 2
on persistent buffers (:mod:`aiflow.mppi.recorded_evaluation`) against the general stages, in closed loop."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI, HaltonSplineSampler
from aiflow.mppi.models import _covering_blocks, non_finite_worlds
from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush
from physics.protocol import Rollout


def _rollout(worlds: int = 6, horizon: int = 4) -> Rollout:
    planner = PlanarPush(worlds, randomisation=DEFAULT_RANDOMISATION, seed=0)
    planner.reset(TensorDict({"robot_pos": torch.tensor([-0.5, 0.0]), "robot_yaw": torch.zeros(1),
                              "object_pos": torch.zeros(2), "object_yaw": torch.zeros(1)}, batch_size=()))  # fmt: skip
    return planner.rollout(0.3 * torch.randn(worlds, horizon, 3, generator=torch.Generator().manual_seed(0)))


def test_a_simulators_state_entries_are_checked_as_their_one_buffer():
    rollout = _rollout()
    leaves = list(rollout.states.values()) + [rollout.contact_forces]
    blocks = _covering_blocks(leaves)
    assert len(blocks) == 2  # the (K, T, D) state rows and the contact forces
    assert blocks[0].shape == (6, 4, 12) and blocks[1] is rollout.contact_forces


@pytest.mark.parametrize("key", ["robot_pos", "robot_yaw", "object_vel"])
def test_a_non_finite_state_entry_still_marks_its_world(key):
    rollout = _rollout()
    assert non_finite_worlds(rollout) is None
    rollout.states[key][2, -1] = math.nan
    assert non_finite_worlds(rollout).tolist() == [False, False, True, False, False, False]


def test_entries_that_do_not_tile_their_buffer_are_checked_one_by_one():
    rows = torch.zeros(5, 3, 4)
    rows[1, 0, 3] = math.inf  # a column no entry exposes must not mark a world
    states = TensorDict({"a": rows[..., 0:2], "b": rows[..., 2:3]}, batch_size=(5, 3))
    rollout = Rollout(states, torch.zeros(5, 3, 1))
    assert len(_covering_blocks(list(states.values()))) == 2
    assert non_finite_worlds(rollout) is None


def test_halton_noise_drawn_in_banks_is_the_noise_drawn_call_by_call():
    banked = HaltonSplineSampler(3, torch.tensor([0.4, 0.4, 0.8]), horizon=8, num_knots=4, bank=5)
    single = HaltonSplineSampler(3, torch.tensor([0.4, 0.4, 0.8]), horizon=8, num_knots=4, bank=1)
    first, second = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    for _ in range(12):  # across two refills and a partial bank
        assert torch.allclose(banked(2, 250, 8, generator=first), single(2, 250, 8, generator=second), atol=1e-6)


def test_halton_noise_drawn_in_banks_keeps_zero_mean_and_the_covariance_at_every_step():
    sigma = torch.tensor([[0.25, 0.1], [0.1, 0.5]])
    sampler = HaltonSplineSampler(2, sigma, horizon=8, num_knots=4, bank=8)
    generator = torch.Generator().manual_seed(0)
    noise = torch.cat([sampler(1, 2000, 8, generator=generator) for _ in range(8)], dim=1)[0]  # (16000, T, m)
    assert float(noise.mean(dim=0).abs().max()) < 0.02
    for t in range(8):
        covariance = torch.cov(noise[:, t].T.double())
        assert torch.allclose(covariance, sigma.double(), atol=0.02), t


def test_a_new_noise_sigma_or_shape_is_used_by_the_next_draw_despite_the_bank():
    sampler = HaltonSplineSampler(1, 1.0, horizon=6, num_knots=3, bank=16)
    generator = torch.Generator().manual_seed(0)
    before = sampler(1, 4000, 6, generator=generator)
    sampler.set_noise_sigma(0.1)
    after = sampler(1, 4000, 6, generator=generator)
    assert 0.08 < float(after.std()) < 0.12 < 0.8 < float(before.std())
    assert sampler(2, 300, 6, generator=generator).shape == (2, 300, 6, 1)


def test_a_sampler_moved_to_another_dtype_draws_anew_in_that_dtype():
    sampler = HaltonSplineSampler(2, 0.5, horizon=6, num_knots=3, bank=16)
    assert sampler(1, 10, 6).dtype == torch.float32
    assert sampler.double()(1, 10, 6).dtype == torch.float64


# ---------------------------------------------------------------- the recorded evaluation (MPPI.command, fused)

SAMPLES, HORIZON = 48, 6


def _omni_push(rollout_threads: int = 1, episodes: int = 1):
    """An omni-push MPPI (box A, fused) over ``episodes`` problems with their nominal real worlds and start
    states."""
    from tasks import omni_push
    from tasks._push import initial_state, make_controller

    config = omni_push.Config(trials=1, num_samples=SAMPLES, horizon=HORIZON)
    case = omni_push.cases()["box_A"]
    planner, real = omni_push.simulators(case, episodes, config)
    planner.set_threads(rollout_threads)
    controller = make_controller(case, planner, episodes, SAMPLES, HORIZON, config.noise_sigma,
                                 (config.eta_min_fraction, config.eta_max_fraction), 0, "cpu", fused=True)  # fmt: skip
    start = initial_state(case, episodes, 0.0, torch.Generator().manual_seed(0))
    real.reset(start[0] if episodes == 1 else start)
    return controller, real


def _push_pull_m3p2i(episodes: int = 1):
    """The push-pull task's two modes (push; pull with suction) as a fused M3P2I over ``episodes`` episodes, with
    their real worlds."""
    from aiflow.mppi import M3P2I, Mode
    from aiflow.mppi.costs.push_pull import PULL_WEIGHTS, PUSH_WEIGHTS, PushPullCost
    from tasks import _push_pull, push_pull

    configuration = _push_pull.CONFIGURATIONS["middle-corner"]
    to_go = _push_pull.configured_cost_to_go(push_pull.Config())
    planner, real = _push_pull.simulators(episodes, 2, SAMPLES, 0.04, 0)
    goal = configuration.goal
    modes = [Mode("push", PushPullCost(goal, PUSH_WEIGHTS, 0.04, cost_to_go=to_go["push"])),
             Mode("pull", PushPullCost(goal, PULL_WEIGHTS, 0.04, cost_to_go=to_go["pull"]),
                  behaviours={"suction": 1.0})]  # fmt: skip
    limits = torch.tensor([0.5, 0.5, 1.0])
    controller = M3P2I(planner, modes, control_dim=3, num_samples=SAMPLES, horizon=HORIZON,
                       noise_sigma=torch.tensor([0.4, 0.4, 0.8]), sampler="halton", num_knots=4,
                       eta_bounds=(0.05 * SAMPLES, 0.1 * SAMPLES), adaptation="bisection", u_min=-limits,
                       u_max=limits, seed=0, fused=True, episodes=episodes)  # fmt: skip
    start = _push_pull.start_states(configuration, episodes, torch.Generator().manual_seed(0))
    real.reset(start[0] if episodes == 1 else start)
    return controller, real


def _general(controller):
    """The same controller forced onto the general stages (the reference)."""
    controller.recorded_evaluation = lambda state: None
    return controller


@pytest.mark.parametrize("episodes", [1, 3])
@pytest.mark.parametrize("build", [_omni_push, _push_pull_m3p2i], ids=["omni-push MPPI", "push-pull M3P2I"])
def test_the_recorded_evaluation_gives_the_general_stages_commands_in_closed_loop(build, episodes):
    (recorded, real_a), (general, real_b) = build(episodes=episodes), build(episodes=episodes)
    _general(general)
    stop = torch.zeros(3) if episodes == 1 else torch.zeros(episodes, 3)
    real_a.step(stop)  # a state with every entry (velocities included), as the loop observes it
    real_b.step(stop)
    for _ in range(12):
        state_a, state_b = real_a.state, real_b.state
        stacked = recorded._stack_state(state_a) if hasattr(recorded, "_stack_state") else state_a  # M3P2I: per mode
        assert recorded.recorded_evaluation(stacked) is not None
        command_a, command_b = recorded.command(state_a), general.command(state_b)
        assert torch.allclose(command_a, command_b, atol=1e-6), (command_a, command_b)
        assert torch.allclose(recorded.info["costs"], general.info["costs"], rtol=1e-6, atol=1e-5)
        assert torch.allclose(recorded.plan, general.plan, atol=1e-6)
        assert torch.allclose(recorded.log_beta, general.log_beta, atol=1e-6)
        real_a.step(command_a)
        real_b.step(command_b)
    rollout = recorded.model.last_rollout
    assert rollout.states["robot_pos"].shape == (recorded.batch, SAMPLES, HORIZON, 2)


def test_the_recorded_evaluation_with_two_rollout_threads_gives_the_same_commands():
    (one, real_a), (two, real_b) = _omni_push(1), _omni_push(2)
    real_a.step(torch.zeros(3))
    real_b.step(torch.zeros(3))
    for _ in range(6):
        command_a, command_b = one.command(real_a.state), two.command(real_b.state)
        assert torch.equal(command_a, command_b)
        real_a.step(command_a)
        real_b.step(command_b)


def _break_worlds(planner):
    """Make world 1's state NaN and world 3's contact force infinite in every rollout (into the caller's
    buffers or not)."""
    rollout_into, rollout = planner.rollout_into, planner.rollout

    def broken_into(controls, states, contacts):
        rollout_into(controls, states, contacts)
        states[1, -1, 6] = math.nan
        contacts[3, 2, 0] = math.inf

    def broken(controls):
        out = rollout(controls)
        out.states["object_pos"][1, -1, 0] = math.nan
        out.contact_forces[3, 2, 0] = math.inf
        return out

    planner.rollout_into, planner.rollout = broken_into, broken


def test_a_world_that_blows_up_gets_an_infinite_cost_and_the_command_stays_finite_and_bounded():
    (recorded, real_a), (general, real_b) = _omni_push(), _omni_push()
    _general(general)
    for controller in (recorded, general):
        _break_worlds(controller.model.simulator)
    real_a.step(torch.zeros(3))
    real_b.step(torch.zeros(3))
    for _ in range(3):
        command_a, command_b = recorded.command(real_a.state), general.command(real_b.state)
        for controller, command in ((recorded, command_a), (general, command_b)):
            costs = controller.info["costs"][0]
            assert costs[1] == math.inf and costs[3] == math.inf
            assert bool(torch.isfinite(costs[4:]).all()) and bool(controller.info["feasible"].all())
            assert bool(torch.isfinite(command).all()) and bool((command.abs() <= controller.u_max + 1e-6).all())
        assert torch.allclose(command_a, command_b, atol=1e-6)
        real_a.step(command_a)
        real_b.step(command_b)


def test_a_non_finite_observed_state_is_rejected_naming_its_entry_on_the_recorded_path():
    controller, real = _omni_push()
    real.step(torch.zeros(3))
    state = real.state
    state["object_vel"][1] = math.nan
    assert controller.recorded_evaluation(state) is not None
    with pytest.raises(ValueError, match="object_vel"):
        controller.command(state)


def test_the_general_stages_run_where_the_recorded_evaluation_does_not_apply():
    controller, real = _omni_push()
    real.step(torch.zeros(3))
    state = real.state
    assert controller.recorded_evaluation(state) is not None
    partial = state.exclude("robot_vel", "object_vel")  # velocities left out: the general validation fills them
    assert controller.recorded_evaluation(partial) is None
    assert controller.recorded_evaluation(state.expand(2)) is None  # a batch of states, not one per problem
    controller.fused = False
    assert controller.recorded_evaluation(state) is None
    controller.fused = True
    controller.sample_controls = controller.sample_controls  # tapped on the instance (the live view does)
    assert controller.recorded_evaluation(state) is None


def test_step_costs_whose_float32_sum_overflows_take_the_float64_sum_on_the_recorded_path():
    from torch import nn

    class Huge(nn.Module):
        def forward(self, rollout, controls):
            distance = rollout.states["robot_pos"].norm(dim=-1)
            return 1e38 * (1.0 + distance)  # finite per step, the sum over the horizon exceeds float32

    planner = PlanarPush(SAMPLES, randomisation=DEFAULT_RANDOMISATION, seed=0)
    controller = MPPI(planner, Huge(), control_dim=3, num_samples=SAMPLES, horizon=HORIZON, noise_sigma=0.3,
                      u_min=-0.5, u_max=0.5, fused=True, seed=0)  # fmt: skip
    planner.reset(TensorDict({"robot_pos": torch.tensor([-0.5, 0.0]), "robot_yaw": torch.zeros(1),
                              "object_pos": torch.zeros(2), "object_yaw": torch.zeros(1)}, batch_size=()))  # fmt: skip
    state = planner.state[0]
    assert controller.recorded_evaluation(state) is not None
    command = controller.command(state)
    assert controller.info["costs"].dtype == torch.float64 and bool(torch.isfinite(controller.info["costs"]).all())
    assert bool(torch.isfinite(command).all()) and bool((command.abs() <= 0.5).all())


def test_a_rollout_into_the_callers_buffers_is_the_rollout():
    planner = PlanarPush(6, randomisation=DEFAULT_RANDOMISATION, seed=0)
    planner.reset(TensorDict({"robot_pos": torch.tensor([-0.5, 0.0]), "robot_yaw": torch.zeros(1),
                              "object_pos": torch.zeros(2), "object_yaw": torch.zeros(1)}, batch_size=()))  # fmt: skip
    controls = 0.3 * torch.randn(6, 4, 3, generator=torch.Generator().manual_seed(0))
    rollout = planner.rollout(controls)
    states, contacts = torch.empty(6, 4, planner.state_dim), torch.empty(6, 4, 2)
    planner.rollout_into(controls, states, contacts)
    for key, value in planner.state_entries(states).items():
        assert torch.equal(value, rollout.states[key]), key
    assert torch.equal(contacts, rollout.contact_forces)
    with pytest.raises(ValueError, match="states"):
        planner.rollout_into(controls, torch.empty(6, 4, planner.state_dim + 1), contacts)


def test_the_reset_of_one_full_state_is_the_general_reset():
    planner = PlanarPush(3)
    state = TensorDict({"robot_pos": torch.tensor([-0.5, 0.1]), "robot_yaw": torch.tensor([0.2]),
                        "robot_vel": torch.tensor([0.1, 0.0, 0.3]), "object_pos": torch.tensor([0.0, 0.2]),
                        "object_yaw": torch.tensor([0.4]), "object_vel": torch.tensor([0.0, 0.1, 0.0])},
                       batch_size=())  # fmt: skip
    planner.reset(state)
    fast = planner.state
    planner.reset(state.apply(lambda value: value.double()))  # float64 entries: the general validation
    general = planner.state
    for key in fast.keys():
        assert torch.equal(fast[key], general[key]), key
    state["robot_yaw"][0] = math.inf
    with pytest.raises(ValueError, match="state"):
        planner.reset(state)


def test_a_reset_from_rows_in_groups_is_the_reset_of_every_world():
    planner = PlanarPush(6)
    rows = torch.randn(3, planner.state_dim, generator=torch.Generator().manual_seed(0))
    planner.reset_rows(rows)
    grouped = planner.state
    planner.reset(TensorDict(planner.state_entries(rows.repeat_interleave(2, dim=0)), batch_size=(6,)))
    for key in grouped.keys():
        assert torch.equal(grouped[key], planner.state[key]), key
    with pytest.raises(ValueError, match="rows"):
        planner.reset_rows(torch.zeros(4, planner.state_dim))  # 4 does not divide 6
    with pytest.raises(ValueError, match="NaN"):
        planner.reset_rows(torch.full((1, planner.state_dim), math.nan))


def test_push_pull_costs_bound_to_their_rollout_are_their_forward_and_terminal():
    from aiflow.mppi.costs.push_pull import PULL_WEIGHTS, PUSH_WEIGHTS, PushPullCost
    from tasks import _push_pull, push_pull

    to_go = _push_pull.configured_cost_to_go(push_pull.Config())
    goal = _push_pull.CONFIGURATIONS["middle-corner"].goal
    push = PushPullCost(goal, PUSH_WEIGHTS, 0.04, cost_to_go=to_go["push"])
    pull = PushPullCost(goal, PULL_WEIGHTS, 0.04, cost_to_go=to_go["pull"])
    generator = torch.Generator().manual_seed(0)
    rows = torch.randn(4 * SAMPLES, HORIZON, 12, generator=generator)
    states = TensorDict({key: rows[..., a:b].view(4, SAMPLES, HORIZON, b - a)
                         for key, (a, b) in {"robot_pos": (0, 2), "object_pos": (6, 8), "object_yaw": (8, 9)}.items()},
                        batch_size=(4, SAMPLES, HORIZON))  # fmt: skip
    rollout = Rollout(states, torch.rand(4, SAMPLES, HORIZON, 2, generator=generator))
    controls = torch.randn(4, SAMPLES, HORIZON, 3, generator=generator)
    for cost in (push, PushPullCost.stack([push, pull], 2)):
        bound = cost.bind(rollout)
        with torch.no_grad():
            assert torch.equal(bound.step_costs(controls), cost(rollout, controls))
            assert torch.equal(bound.terminal(), cost.terminal(rollout))
            push.set_weights({**PUSH_WEIGHTS, "robot_to_object": 3.0})  # seen by the next call
            push.set_obstacle(torch.tensor([0.1, 0.2]), torch.tensor([0.5, 0.0]))
            rows.mul_(0.9)  # new contents of the same buffers
            assert torch.equal(bound.step_costs(controls), cost(rollout, controls))
            assert torch.equal(bound.terminal(), cost.terminal(rollout))
    assert PushPullCost(goal, PUSH_WEIGHTS).bind(rollout).terminal() is None  # no cost-to-go: nothing to add


def test_a_cost_with_a_forward_hook_is_called_as_a_module_on_the_recorded_path():
    controller, real = _omni_push()
    real.step(torch.zeros(3))
    calls = []
    controller.model.cost.register_forward_hook(lambda module, args, out: calls.append(out.shape))
    assert controller.recorded_evaluation(real.state) is not None
    controller.command(real.state)
    assert calls == [(1, SAMPLES, HORIZON)]
