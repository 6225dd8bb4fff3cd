"""aiflow.compat.pytorch_mppi: pytorch_mppi's public unit-test behaviours and its pendulum example, run against
the compat class (same calls, same assertions), and the same seeds' commands side by side with pytorch_mppi
where it is installed (the bench extra)."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from aiflow.compat import pytorch_mppi as mppi
from aiflow.compat.pytorch_mppi import KMPPI, MPPI, SMPPI, MPPI_Batched, SpecificActionSampler
from benchmarks.pendulum_compat import PendulumEnv, angle_normalize, pendulum_example

DTYPE = torch.double
SEED = 42
B = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=DTYPE)  # x' = x + B u
GOAL = torch.tensor([2.0, 2.0], dtype=DTYPE)


def linear_dynamics(state, action):
    return state + action @ B.T


def quadratic_cost(state, action):
    return ((GOAL - state) ** 2).sum(dim=-1)


def terminal_cost(states, actions):
    return ((GOAL - states[..., -1, :]) ** 2).sum(dim=-1)


def make(library=mppi, **kwargs):
    """pytorch_mppi's test controller: K = 100, T = 10, Sigma = I, lambda = 1, float64."""
    settings = dict(dynamics=linear_dynamics, running_cost=quadratic_cost, nx=2, noise_sigma=torch.eye(2, dtype=DTYPE),
                    num_samples=100, horizon=10, device="cpu", lambda_=1.0)  # fmt: skip
    settings.update(kwargs)
    return library.MPPI(**settings)


def closed_loop(ctrl, state, steps):
    """Command, apply, repeat: the commands ``(steps, nu)``, the accumulated cost and the last state."""
    actions, total = [], 0.0
    for _ in range(steps):
        action = ctrl.command(state)
        actions.append(action.clone())
        total += quadratic_cost(state[None], action[None]).item()
        state = linear_dynamics(state[None], action[None])[0]
    return torch.stack(actions), total, state


START = torch.tensor([-3.0, -2.0], dtype=DTYPE)
ORIGIN = torch.zeros(2, dtype=DTYPE)


# pytorch_mppi's unit-test behaviours ----------------------------------------------------------------------------


def test_command_returns_one_input_of_the_noise_dtype():
    torch.manual_seed(SEED)
    action = make().command(START)
    assert action.shape == (2,) and action.dtype == DTYPE


def test_a_few_commands_lower_the_cost():
    torch.manual_seed(SEED)
    _, _, state = closed_loop(make(num_samples=500), START.clone(), 5)
    assert quadratic_cost(state[None], None).item() < quadratic_cost(START[None], None).item()


def test_the_same_global_seed_gives_the_same_command():
    torch.manual_seed(SEED)
    first = make().command(ORIGIN)
    torch.manual_seed(SEED)
    assert torch.allclose(first, make().command(ORIGIN))


def test_commands_stay_inside_the_bounds():
    torch.manual_seed(SEED)
    u_max = torch.tensor([0.5, 0.5], dtype=DTYPE)
    actions, _, _ = closed_loop(make(u_min=-u_max, u_max=u_max), START.clone(), 10)
    assert (actions <= u_max + 1e-6).all() and (actions >= -u_max - 1e-6).all()


def test_u_max_alone_sets_symmetric_bounds():
    u_max = torch.tensor([1.0, 1.0], dtype=DTYPE)
    assert torch.allclose(make(u_max=u_max).u_min, -u_max)


def test_u_min_alone_sets_symmetric_bounds():
    u_min = torch.tensor([-1.0, -1.0], dtype=DTYPE)
    assert torch.allclose(make(u_min=u_min).u_max, -u_min)


def test_a_lone_bound_that_mirrors_to_an_empty_box_is_rejected():
    with pytest.raises(ValueError, match="u_min <= u_max"):
        make(u_min=torch.tensor([1.0, 1.0], dtype=DTYPE))


def test_terminal_state_cost_is_called_with_the_stored_trajectories():
    torch.manual_seed(SEED)
    ctrl = make(terminal_state_cost=terminal_cost)
    assert ctrl.command(START).shape == (2,)
    assert ctrl.states.shape == (1, 100, 10, 2) and ctrl.actions.shape == (1, 100, 10, 2)


def test_without_terminal_cost_states_and_actions_are_not_stored():
    torch.manual_seed(SEED)
    ctrl = make()
    ctrl.command(ORIGIN)
    assert ctrl.states is None and ctrl.actions is None


def test_step_dependent_dynamics_receive_the_step_index():
    seen = []

    def dynamics(state, action, t):
        seen.append(t)
        return linear_dynamics(state, action)

    torch.manual_seed(SEED)
    ctrl = make(dynamics=dynamics, running_cost=lambda x, u, t: quadratic_cost(x, u), step_dependent_dynamics=True)
    assert ctrl.command(-torch.ones(2, dtype=DTYPE)).shape == (2,)
    assert seen == list(range(10))


@pytest.mark.parametrize("option", [{"noise_abs_cost": True}, {"sample_null_action": True}])
def test_noise_abs_cost_and_null_action_run(option):
    torch.manual_seed(SEED)
    assert make(**option).command(ORIGIN).shape == (2,)


def test_the_null_action_is_the_first_sample():
    torch.manual_seed(SEED)
    ctrl = make(sample_null_action=True)
    ctrl.command(ORIGIN)
    assert torch.equal(ctrl.perturbed_action[0], torch.zeros(10, 2, dtype=DTYPE))


def test_u_per_command_returns_that_many_inputs():
    torch.manual_seed(SEED)
    assert make(u_per_command=3).command(ORIGIN).shape == (3, 2)


def test_rollout_samples_with_a_variance_cost_run():
    torch.manual_seed(SEED)
    ctrl = make(rollout_samples=3, rollout_var_cost=0.1)
    assert ctrl.command(ORIGIN).shape == (2,)
    assert ctrl.states.shape == (3, 100, 10, 2)


def test_get_rollouts_returns_one_trajectory_per_rollout():
    torch.manual_seed(SEED)
    ctrl = make()
    ctrl.command(ORIGIN)
    assert ctrl.get_rollouts(ORIGIN, num_rollouts=5).shape == (5, ctrl.T, 2)


def test_get_rollouts_of_zero_inputs_stay_at_the_origin():
    torch.manual_seed(SEED)
    ctrl = make()
    ctrl.command(ORIGIN)
    rollouts = ctrl.get_rollouts(ORIGIN, num_rollouts=1, U=torch.zeros(ctrl.T, 2, dtype=DTYPE))
    assert torch.allclose(rollouts, torch.zeros_like(rollouts))


@pytest.mark.parametrize(("before", "after"), [(10, 5), (5, 10)])
def test_change_horizon_truncates_or_extends_the_plan(before, after):
    ctrl = make(horizon=before)
    ctrl.change_horizon(after)
    assert ctrl.T == after and ctrl.U.shape[0] == after


def test_change_horizon_extends_with_u_init_and_the_next_command_uses_it():
    torch.manual_seed(SEED)
    ctrl = make(horizon=5, u_init=torch.tensor([0.25, -0.25], dtype=DTYPE))
    ctrl.change_horizon(8)
    assert torch.equal(ctrl.U[5:], torch.tensor([[0.25, -0.25]] * 3, dtype=DTYPE))
    ctrl.command(ORIGIN)
    assert ctrl.perturbed_action.shape == (100, 8, 2)


def test_reset_draws_a_new_plan():
    torch.manual_seed(SEED)
    ctrl = make()
    ctrl.command(ORIGIN)
    before = ctrl.U.clone()
    ctrl.reset()
    assert not torch.allclose(ctrl.U, before)


def test_a_batch_of_start_states_one_per_sample_is_accepted():
    torch.manual_seed(SEED)
    states = torch.randn(100, 2, dtype=DTYPE)
    assert make(num_samples=100).command(states).shape == (2,)


def test_each_sample_starts_from_its_own_state():
    starts = []

    def dynamics(state, action):
        if not starts:
            starts.append(state.clone())
        return linear_dynamics(state, action)

    torch.manual_seed(SEED)
    states = torch.randn(100, 2, dtype=DTYPE)
    make(dynamics=dynamics).command(states)
    assert torch.equal(starts[0], states)


def test_cost_total_has_one_cost_per_sample_and_omega_sums_to_one():
    torch.manual_seed(SEED)
    ctrl = make()
    ctrl.command(ORIGIN)
    assert ctrl.cost_total.shape == (ctrl.K,)
    assert torch.allclose(ctrl.omega.sum(), torch.tensor(1.0, dtype=DTYPE), atol=1e-5)


def test_one_input_with_a_scalar_variance():
    torch.manual_seed(SEED)
    ctrl = MPPI(lambda x, u: x + u, lambda x, u: (x[:, 0] - 1.0) ** 2, nx=1,
                noise_sigma=torch.tensor(1.0, dtype=DTYPE), num_samples=50, horizon=5)  # fmt: skip
    assert ctrl.command(torch.tensor([0.0], dtype=DTYPE)).shape == (1,)


def test_shift_moves_the_plan_one_step_and_ends_with_u_init():
    torch.manual_seed(SEED)
    ctrl = make()
    ctrl.command(ORIGIN)
    before = ctrl.U.clone()
    ctrl.shift_nominal_trajectory()
    assert torch.allclose(ctrl.U[-1], ctrl.u_init) and torch.allclose(ctrl.U[0], before[1])


def test_command_without_shift_refines_the_plan_in_place():
    torch.manual_seed(SEED)
    ctrl = make()
    ctrl.command(ORIGIN)
    before = ctrl.U.clone()
    ctrl.command(ORIGIN, shift_nominal_trajectory=False)
    assert ctrl.U.shape == before.shape
    # the samples were drawn around the unshifted plan (pytorch_mppi: U + eps, eps = V - U)
    assert torch.allclose(ctrl.perturbed_action - ctrl.noise, before.expand(100, 10, 2))


def test_u_scale_scales_the_inputs_the_model_sees_and_stored_actions_are_unscaled():
    seen = []

    def dynamics(state, action):
        seen.append(action)
        return linear_dynamics(state, action)

    torch.manual_seed(SEED)
    ctrl = make(dynamics=dynamics, u_scale=2.0, terminal_state_cost=terminal_cost)
    ctrl.command(ORIGIN)
    assert torch.allclose(seen[0], 2.0 * ctrl.perturbed_action[:, 0])
    assert torch.allclose(ctrl.actions[0], ctrl.perturbed_action)


def test_get_params_names_k_and_t():
    params = make().get_params()
    assert "K=100" in params and "T=10" in params


def test_a_specific_action_sampler_fills_the_first_samples():
    class ZeroSequences(SpecificActionSampler):
        def sample_trajectories(self, state, info):
            return torch.zeros(2, 10, 2, dtype=DTYPE)

    torch.manual_seed(SEED)
    sampler = ZeroSequences()
    ctrl = make(specific_action_sampler=sampler)
    assert ctrl.command(ORIGIN).shape == (2,)
    assert (sampler.start_idx, sampler.end_idx) == (0, 2)
    assert torch.equal(ctrl.perturbed_action[:2], torch.zeros(2, 10, 2, dtype=DTYPE))


def test_a_numpy_state_is_accepted():
    torch.manual_seed(SEED)
    assert make(num_samples=50, horizon=5).command(np.array([0.0, 0.0])).shape == (2,)


def test_a_ten_dimensional_state_with_three_inputs():
    def dynamics(state, action):
        delta = torch.zeros_like(state)
        delta[..., :3] = action
        return state + delta

    torch.manual_seed(SEED)
    ctrl = MPPI(dynamics, lambda x, u: (x**2).sum(-1), 10, torch.eye(3, dtype=DTYPE), num_samples=50, horizon=5)
    assert ctrl.command(torch.randn(10, dtype=DTYPE)).shape == (3,)


@pytest.mark.parametrize(("samples", "horizon"), [(20, 50), (1, 5)])
def test_a_long_horizon_and_a_single_sample(samples, horizon):
    torch.manual_seed(SEED)
    assert make(num_samples=samples, horizon=horizon).command(ORIGIN).shape == (2,)


def test_float32_noise_makes_a_float32_controller():
    torch.manual_seed(SEED)
    ctrl = MPPI(lambda x, u: x + u @ B.float().T, lambda x, u: ((GOAL.float() - x) ** 2).sum(-1), 2,
                torch.eye(2), num_samples=50, horizon=5)  # fmt: skip
    assert ctrl.command(torch.zeros(2)).dtype == torch.float32


def test_compile_passes_its_arguments_to_torch_compile():
    torch.manual_seed(SEED)
    ctrl = make(num_samples=50, horizon=5)
    ctrl.compile(backend="eager")  # the wiring of pytorch_mppi's compile(), without a C++ toolchain
    state = ORIGIN.clone()
    for _ in range(5):
        action = ctrl.command(state)
        state = linear_dynamics(state[None], action[None])[0]
    assert torch.isfinite(state).all()


def test_several_commands_stay_finite():
    torch.manual_seed(SEED)
    actions, _, state = closed_loop(make(num_samples=200), torch.tensor([-2.0, -1.0], dtype=DTYPE), 15)
    assert torch.isfinite(actions).all() and torch.isfinite(state).all()


# pytorch_mppi's solution-quality tests ---------------------------------------------------------------------------


def test_mppi_reaches_the_goal_in_twenty_steps():
    torch.manual_seed(SEED)
    _, total, state = closed_loop(make(num_samples=500, horizon=15), START.clone(), 20)
    assert (state - GOAL).norm() < 2.0 and total < 200.0


def test_more_samples_do_not_make_it_worse():
    costs = []
    for samples in (50, 500):
        torch.manual_seed(SEED)
        costs.append(closed_loop(make(num_samples=samples, horizon=15), START.clone(), 20)[1])
    assert costs[1] < costs[0] * 1.5


@pytest.mark.parametrize("horizon", [5, 15])
def test_short_and_long_horizons_reach_a_reasonable_solution(horizon):
    torch.manual_seed(SEED)
    _, total, state = closed_loop(make(num_samples=500, horizon=horizon), START.clone(), 20)
    assert (state - GOAL).norm() < 5.0 and total < 300.0


def test_the_same_seed_gives_the_same_closed_loop():
    runs = []
    for _ in range(2):
        torch.manual_seed(SEED)
        runs.append(closed_loop(make(num_samples=200), START.clone(), 10))
    assert torch.allclose(runs[0][0], runs[1][0]) and abs(runs[0][1] - runs[1][1]) < 1e-6


def test_bounds_hold_over_a_closed_loop_with_u_max_alone():
    u_max = torch.tensor([0.3, 0.3], dtype=DTYPE)
    torch.manual_seed(SEED)
    actions, _, _ = closed_loop(make(num_samples=500, horizon=15, u_max=u_max), START.clone(), 20)
    assert (actions <= u_max + 1e-6).all() and (actions >= -u_max - 1e-6).all()


# the pendulum example ---------------------------------------------------------------------------------------------


def test_the_pendulum_example_swings_up_and_stays_up():
    result = pendulum_example(mppi, seed=0, steps=250)
    assert result["upright"] == 1.0  # |angle| < 0.1 rad over the last 100 of 250 steps
    assert np.abs(result["actions"]).max() <= 2.0


def test_run_mppi_fills_its_dataset_and_retrains_every_retrain_after_iter_steps():
    calls = []
    torch.manual_seed(0)
    ctrl = MPPI(lambda x, u: x + 0.05 * u, lambda x, u: (x**2).sum(-1), 2, torch.eye(1, dtype=DTYPE),
                num_samples=20, horizon=5)  # fmt: skip
    env = PendulumEnv()
    total, dataset = mppi.run_mppi(ctrl, env, lambda data: calls.append(data.clone()), retrain_after_iter=4, iter=9,
                                   render=False)  # fmt: skip
    assert len(calls) == 2 and dataset.shape == (4, 3)
    expected = -sum(angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2 for th, thdot, u in env.history)
    assert total == pytest.approx(expected)


# what aiflow does not have, and aiflow's own additions ------------------------------------------------------------


# SMPPI, KMPPI, MPPI_Batched and handle_batch_input ------------------------------------------------------------


def make_variant(cls, **kwargs):
    settings = dict(dynamics=linear_dynamics, running_cost=quadratic_cost, nx=2, noise_sigma=torch.eye(2, dtype=DTYPE),
                    num_samples=100, horizon=10, device="cpu", lambda_=1.0)  # fmt: skip
    settings.update(kwargs)
    return cls(**settings)


def test_smppi_samples_rates_and_commands_their_integral():
    torch.manual_seed(SEED)
    rate_max = torch.tensor([0.3, 0.3], dtype=DTYPE)
    ctrl = make_variant(SMPPI, u_max=rate_max, delta_t=0.5, w_action_seq_cost=2.0)
    before = ctrl.action_sequence.clone()
    action = ctrl.command(START)
    # the rates of every sample and of the plan stay inside their bounds; the sequence is A + dt U
    rates = (ctrl.perturbed_action - before) / 0.5
    assert (rates.abs() <= rate_max + 1e-12).all() and (ctrl.U.abs() <= rate_max + 1e-12).all()
    assert torch.allclose(ctrl.action_sequence, before + 0.5 * ctrl.U)
    assert torch.equal(action, ctrl.action_sequence[0]) and ctrl.get_action_sequence() is ctrl.action_sequence
    # S_k = rollout + lambda sum_t U_t^T Sigma^-1 eps_k,t + w sum_t ||A_k,t+1 - A_k,t||^2, with the plan before
    # the update (zero here: the first command starts from U = 0, so the perturbation term vanishes)
    x, rollout = START.expand(100, 2), torch.zeros(100, dtype=DTYPE)
    for t in range(10):
        x = linear_dynamics(x, ctrl.perturbed_action[:, t])
        rollout += quadratic_cost(x, None)
    smooth = ctrl.perturbed_action.diff(dim=1).square().sum(dim=(1, 2))
    assert torch.allclose(ctrl.cost_total, rollout + 2.0 * smooth)


def test_smppi_bounds_the_commanded_inputs_and_shifts_both_sequences():
    torch.manual_seed(SEED)
    ctrl = make_variant(SMPPI, action_max=torch.tensor([0.5, 0.5], dtype=DTYPE))
    assert torch.equal(ctrl.action_min, -ctrl.action_max)
    state = START.clone()
    for _ in range(6):
        action = ctrl.command(state)
        assert (action.abs() <= 0.5 + 1e-12).all() and (ctrl.perturbed_action.abs() <= 0.5 + 1e-12).all()
        state = linear_dynamics(state[None], action[None])[0]
    U, A = ctrl.U.clone(), ctrl.action_sequence.clone()
    ctrl.shift_nominal_trajectory()
    assert torch.equal(ctrl.U[:-1], U[1:]) and torch.equal(ctrl.U[-1], ctrl.u_init)
    assert torch.equal(ctrl.action_sequence[:-1], A[1:]) and torch.equal(ctrl.action_sequence[-1], A[-1])


def test_smppi_keeps_both_sequences_when_no_sample_is_finite():
    torch.manual_seed(SEED)
    ctrl = make_variant(SMPPI, running_cost=lambda x, u: torch.full((x.shape[0],), math.nan, dtype=DTYPE))
    ctrl.command(START)
    assert not ctrl.feasible
    assert torch.equal(ctrl.U, torch.zeros(10, 2, dtype=DTYPE))
    assert torch.equal(ctrl.action_sequence, torch.zeros(10, 2, dtype=DTYPE))


def test_rbf_kernel_is_the_squared_exponential():
    kernel = mppi.RBFKernel(sigma=2.0)
    t, tk = torch.tensor([[0.0], [1.0], [3.0]], dtype=DTYPE), torch.tensor([[0.0], [2.0]], dtype=DTYPE)
    expected = torch.exp(-((t - tk.T) ** 2) / (1e-8 + 8.0))
    assert torch.allclose(kernel(t, tk), expected) and kernel(t, tk).shape == (3, 2)
    assert torch.allclose(kernel(t[:, 0], tk[:, 0]), expected)  # times as vectors
    assert repr(kernel) == "RBFKernel(sigma=2.0)"
    with pytest.raises(ValueError, match="sigma"):
        mppi.RBFKernel(sigma=0.0)


def test_kmppi_interpolates_its_support_points():
    torch.manual_seed(SEED)
    ctrl = make_variant(KMPPI, num_support_pts=4, kernel=mppi.RBFKernel(sigma=2.0))
    theta = torch.randn(4, 2, dtype=DTYPE)
    tk = ctrl.Tk[0]
    through, _ = ctrl.do_kernel_interpolation(tk, tk, theta)  # the interpolant passes through its points
    assert torch.allclose(through, theta, atol=1e-8)
    U, gram = ctrl.deparameterize_to_trajectory_single(theta)
    expected, _ = ctrl.do_kernel_interpolation(ctrl.Hs[0], tk, theta)
    assert U.shape == (10, 2) and gram.shape == (10, 4) and torch.allclose(U, expected)
    batch, _ = ctrl.deparameterize_to_trajectory_batch(theta.expand(100, 4, 2))
    assert batch.shape == (100, 10, 2) and torch.allclose(batch[7], U)
    with pytest.raises(ValueError, match="theta"):
        ctrl.deparameterize_to_trajectory_single(torch.zeros(3, 2, dtype=DTYPE))


def test_kmppi_updates_the_support_points_and_shifts_them_in_time():
    torch.manual_seed(SEED)
    ctrl = make_variant(KMPPI, num_samples=300, u_max=torch.tensor([0.5, 0.5], dtype=DTYPE))
    assert ctrl.num_support_pts == 5  # T // 2
    ctrl.command(START)
    U, _ = ctrl.deparameterize_to_trajectory_single(ctrl.theta)
    assert torch.allclose(ctrl.U, U) and (ctrl.perturbed_action.abs() <= 0.5 + 1e-12).all()
    assert torch.allclose(ctrl.omega.sum(), torch.ones((), dtype=DTYPE))
    theta = ctrl.theta.clone()
    ctrl.shift_nominal_trajectory()
    shifted, _ = ctrl.do_kernel_interpolation(ctrl.Tk[0] + 1, ctrl.Tk[0], theta)
    assert torch.allclose(ctrl.theta, shifted)
    ctrl.change_horizon(6)
    assert ctrl.U.shape == (6, 2) and ctrl.Tk.shape == (300, 5) and ctrl.Hs.shape == (300, 6)
    assert ctrl.command(START).shape == (2,)
    ctrl.reset()
    assert torch.equal(ctrl.theta, torch.zeros(5, 2, dtype=DTYPE))


def test_batched_problems_are_weighed_each_on_its_own():
    torch.manual_seed(SEED)
    ctrl = make_variant(MPPI_Batched, num_envs=3, num_samples=200)
    states = torch.tensor([[-3.0, -2.0], [2.0, 2.0], [5.0, 5.0]], dtype=DTYPE)
    first = ctrl.U.clone()
    torch.manual_seed(7)
    actions = ctrl.command(states)
    assert actions.shape == (3, 2) and ctrl.U.shape == (3, 10, 2) and ctrl.cost_total.shape == (3, 200)
    assert torch.allclose(ctrl.omega.sum(dim=1), torch.ones(3, dtype=DTYPE))
    # each problem's plan is the weighted mean of its own samples: the same draw with the other problems
    # replaced by copies of the second gives the second the same plan
    single = make_variant(MPPI_Batched, num_envs=3, num_samples=200)
    single.U = first[[1, 1, 1]].clone()
    torch.manual_seed(7)
    single.command(states[[1, 1, 1]])
    assert torch.allclose(single.U[0], ctrl.U[1], atol=1e-12)
    with pytest.raises(ValueError, match="num_envs"):
        make_variant(MPPI_Batched, num_envs=0)
    with pytest.raises(ValueError, match="states"):
        ctrl.command(torch.zeros(2, 2, dtype=DTYPE))


def test_a_batched_problem_without_a_finite_cost_keeps_its_plan():
    torch.manual_seed(SEED)

    def cost(x, u):  # infeasible where the state's first coordinate is above 100 (the second problem)
        c = quadratic_cost(x, u)
        return torch.where(x[:, 0] > 100, torch.full_like(c, math.nan), c)

    ctrl = make_variant(MPPI_Batched, num_envs=2, running_cost=cost, u_max=torch.tensor([1.0, 1.0], dtype=DTYPE))
    ctrl.shift_nominal_trajectory()
    kept = ctrl.U[1].clone()
    ctrl.command(torch.tensor([[0.0, 0.0], [500.0, 0.0]], dtype=DTYPE), shift_nominal_trajectory=False)
    assert torch.equal(ctrl.U[1], kept) and not ctrl.feasible and torch.isfinite(ctrl.U).all()


@mppi.handle_batch_input(n=2)
def _add_rows(a, b):
    assert a.ndim == 2 and b.ndim == 2
    return a + b, (a * b).sum(-1)


def test_handle_batch_input_flattens_and_restores_batch_dimensions():
    a, b = torch.randn(4, 3, 5), torch.randn(4, 3, 5)
    total, dot = _add_rows(a, b)
    assert torch.allclose(total, a + b) and torch.allclose(dot, (a * b).sum(-1)) and dot.shape == (4, 3)
    total, dot = _add_rows(a[0, 0], b[0, 0])  # one row: a leading one for the call, removed after
    assert total.shape == (5,) and dot.shape == () and torch.allclose(dot, (a[0, 0] * b[0, 0]).sum())
    with pytest.raises(ValueError, match="n:"):
        mppi.handle_batch_input(n=0)


@pytest.mark.parametrize(
    ("cls", "option", "match"),
    [(SMPPI, {"w_action_seq_cost": -1.0}, "w_action_seq_cost"), (SMPPI, {"delta_t": 0.0}, "delta_t"),
     (SMPPI, {"action_min": torch.tensor([1.0, 1.0], dtype=DTYPE)}, "action_min"),
     (KMPPI, {"num_support_pts": 0}, "num_support_pts"), (KMPPI, {"kernel": "rbf"}, "kernel")],
)  # fmt: skip
def test_variant_settings_fail_with_their_names(cls, option, match):
    with pytest.raises(ValueError, match=match):
        make_variant(cls, **option)


def test_noise_sigma_is_a_covariance():
    torch.manual_seed(0)
    ctrl = make(noise_sigma=torch.diag(torch.tensor([4.0, 0.25], dtype=DTYPE)), num_samples=20000, horizon=2)
    ctrl.U.zero_()
    ctrl.command(ORIGIN, shift_nominal_trajectory=False)
    std = ctrl.noise.reshape(-1, 2).std(dim=0)
    assert torch.allclose(std, torch.tensor([2.0, 0.5], dtype=DTYPE), rtol=0.03)
    assert torch.allclose(ctrl.noise_sigma_inv, torch.diag(torch.tensor([0.25, 4.0], dtype=DTYPE)))


def test_assigning_noise_sigma_updates_the_sampler_and_its_inverse():
    torch.manual_seed(0)
    ctrl = make(num_samples=20000, horizon=2)
    ctrl.noise_sigma = torch.diag(torch.tensor([0.01, 9.0], dtype=DTYPE))
    ctrl.U.zero_()
    ctrl.command(ORIGIN, shift_nominal_trajectory=False)
    assert torch.allclose(ctrl.noise.reshape(-1, 2).std(dim=0), torch.tensor([0.1, 3.0], dtype=DTYPE), rtol=0.03)
    assert torch.allclose(ctrl.noise_sigma_inv, torch.diag(torch.tensor([100.0, 1 / 9], dtype=DTYPE)))
    with pytest.raises(ValueError, match="noise_sigma"):
        ctrl.noise_sigma = -torch.eye(2, dtype=DTYPE)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"noise_sigma": torch.ones(2, dtype=DTYPE)}, "covariance"),
        ({"noise_sigma": torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=DTYPE)}, "positive definite"),
        ({"lambda_": 0.0}, "lambda_"),
        ({"U_init": torch.zeros(3, 2, dtype=DTYPE)}, "U_init"),
        ({"u_max": torch.ones(3, dtype=DTYPE)}, "u_max"),
    ],
)
def test_bad_settings_fail_at_construction_naming_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(**kwargs)


def test_a_state_of_the_wrong_size_is_rejected():
    with pytest.raises(ValueError, match=r"\(nx,\)"):
        make().command(torch.zeros(3, dtype=DTYPE))


def test_without_any_finite_cost_the_plan_is_kept():
    torch.manual_seed(SEED)
    ctrl = make(running_cost=lambda x, u: torch.full((x.shape[0],), math.nan, dtype=DTYPE))
    ctrl.shift_nominal_trajectory()
    before = ctrl.U.clone()
    ctrl.command(ORIGIN, shift_nominal_trajectory=False)
    assert torch.equal(ctrl.U, before) and not ctrl.feasible


class GoalCost(torch.nn.Module):
    """aiflow's rollout cost: distance of the robot to (1, 0) at every step ``(1, K, T)``."""

    def forward(self, rollout, controls):
        return (rollout.states["robot_pos"] - torch.tensor([1.0, 0.0])).norm(dim=-1)


def test_a_warp_simulator_is_the_dynamics():
    from physics.point_robot import PointRobot

    torch.manual_seed(SEED)
    ctrl = MPPI(PointRobot(64), GoalCost(), 4, torch.eye(2) * 0.25, num_samples=64, horizon=10, u_max=1.0)
    state = TensorDict({"robot_pos": torch.zeros(2)}, batch_size=())
    action = ctrl.command(state)
    assert action.shape == (2,) and action[0] > 0.3 and action.abs().max() <= 1.0
    assert ctrl.get_rollouts(state, num_rollouts=3)["robot_pos"].shape == (3, 10, 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"u_scale": 2.0}, "u_scale"), ({"rollout_samples": 2}, "rollout_samples"),
     ({"noise_sigma": torch.eye(2, dtype=DTYPE)}, "float32"), ({"num_samples": 32}, "num_worlds")],
)  # fmt: skip
def test_options_without_meaning_for_a_simulator_are_rejected(kwargs, match):
    from physics.point_robot import PointRobot

    settings = dict(noise_sigma=torch.eye(2), num_samples=64, horizon=5) | kwargs
    with pytest.raises(ValueError, match=match):
        MPPI(PointRobot(64), GoalCost(), 4, **settings)


# side by side with pytorch_mppi ----------------------------------------------------------------------------------
#
# Both draw the first plan (T x nu) and then, every command, the noise (K x T x nu) from torch's global generator
# in the same order and scale it by the same sqrt(Sigma), so with the same seed the samples, their costs, the weights
# and the update are the same numbers computed in a different order (torch.sum over the horizon against
# pytorch_mppi's running sum, sum_k w_k V_k against U + sum_k w_k (V_k - U)). In float64 that moves a command by
# ~1e-13 over these closed loops (measured: at most 7e-13); the tolerance 1e-9 leaves three orders of margin and
# is still ~1e8 times smaller than any real difference of the algorithm (shift order, u_init at the end, clipping,
# the perturbation cost), which moves the commands by O(0.01-1) at noise scale 1.

COMMAND_TOLERANCE = 1e-9


def noisy_dynamics(state, action):
    """Stochastic dynamics: both libraries call them in the same order, so they draw the same process noise."""
    return linear_dynamics(state, action) + 0.1 * torch.randn(state.shape, dtype=state.dtype)


@pytest.mark.parametrize(
    "option",
    [{}, {"u_max": torch.tensor([0.5, 0.5], dtype=DTYPE)}, {"sample_null_action": True},
     {"noise_abs_cost": True, "lambda_": 0.3}, {"terminal_state_cost": terminal_cost},
     {"noise_sigma": torch.tensor([[1.0, 0.3], [0.3, 0.5]], dtype=DTYPE)},
     {"noise_mu": torch.tensor([0.1, -0.2], dtype=DTYPE), "u_init": torch.tensor([0.2, 0.0], dtype=DTYPE)},
     {"u_per_command": 1, "u_scale": 0.5},
     {"dynamics": noisy_dynamics, "rollout_samples": 3, "rollout_var_cost": 0.1, "terminal_state_cost": terminal_cost},
     {"dynamics": lambda x, u, t: linear_dynamics(x, (1 + 0.1 * t) * u),
      "running_cost": lambda x, u, t: quadratic_cost(x, u), "step_dependent_dynamics": True}],
    ids=["plain", "u_max alone", "null action", "abs noise cost", "terminal cost", "full covariance",
         "noise mean and u_init", "u_scale", "stochastic dynamics, 3 rollouts", "step-dependent dynamics"],
)  # fmt: skip
def test_same_seed_same_commands_as_pytorch_mppi(option):
    reference = pytest.importorskip("pytorch_mppi.mppi")
    runs = []
    for library in (reference, mppi):
        torch.manual_seed(SEED)
        ctrl = make(library, **option)
        actions, _, _ = closed_loop(ctrl, START.clone(), 20)
        runs.append((actions, ctrl.cost_total, ctrl.omega, ctrl.U))
    for ours, theirs in zip(runs[1], runs[0], strict=True):
        assert torch.allclose(ours, theirs, rtol=COMMAND_TOLERANCE, atol=COMMAND_TOLERANCE)


def test_same_seed_same_pendulum_episode_as_pytorch_mppi():
    reference = pytest.importorskip("pytorch_mppi.mppi")
    ours, theirs = (pendulum_example(library, seed=3, steps=150) for library in (mppi, reference))
    assert np.abs(ours["actions"] - theirs["actions"]).max() < COMMAND_TOLERANCE
    assert ours["total_reward"] == pytest.approx(theirs["total_reward"], rel=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_same_seed_same_first_float32_command_as_pytorch_mppi(seed):
    """In float32 the same draws give the same first command to rounding (measured: at most 2.4e-7; tolerance
    1e-5). Closed loops are not compared in float32: the float32 rounding of costs in the hundreds, amplified by
    ``exp(-S / lambda)`` and fed back through the states, separates the two by up to 9e-3 within 20 steps."""
    reference = pytest.importorskip("pytorch_mppi.mppi")
    runs = []
    for library in (reference, mppi):
        torch.manual_seed(seed)
        ctrl = library.MPPI(lambda x, u: x + u @ B.float().T, lambda x, u: ((GOAL.float() - x) ** 2).sum(-1), 2,
                            torch.eye(2), num_samples=100, horizon=10)  # fmt: skip
        runs.append((ctrl.command(START.float()), ctrl.omega))
    assert torch.allclose(runs[1][0], runs[0][0], rtol=0, atol=1e-5)
    assert torch.allclose(runs[1][1], runs[0][1], rtol=1e-4, atol=1e-6)


def _variant_loop(library, name, steps, **option):
    torch.manual_seed(SEED)
    kernel = option.pop("kernel_sigma", None)
    if kernel is not None:
        option["kernel"] = library.RBFKernel(sigma=kernel)
    ctrl = make_variant(getattr(library, name), **option)
    actions, _, _ = closed_loop(ctrl, START.clone(), steps)
    return actions, ctrl.cost_total, ctrl.omega, ctrl.get_action_sequence()


@pytest.mark.parametrize(
    ("name", "option"),
    [("SMPPI", {}), ("SMPPI", {"w_action_seq_cost": 5.0, "delta_t": 0.5, "action_max": torch.tensor([0.5, 0.5])}),
     ("KMPPI", {}), ("KMPPI", {"num_support_pts": 3, "kernel_sigma": 2.0}),
     ("KMPPI", {"u_max": torch.tensor([0.5, 0.5], dtype=DTYPE)})],
    ids=["smppi", "smppi weight, step and action bounds", "kmppi", "kmppi 3 points, sigma 2", "kmppi u_max"],
)  # fmt: skip
def test_same_seed_same_smooth_variant_commands_as_pytorch_mppi(name, option):
    reference = pytest.importorskip("pytorch_mppi.mppi")
    option = {k: v.to(DTYPE) if isinstance(v, torch.Tensor) else v for k, v in option.items()}
    theirs = _variant_loop(reference, name, 15, **dict(option))
    ours = _variant_loop(mppi, name, 15, **dict(option))
    for a, b in zip(ours, theirs, strict=True):
        assert torch.allclose(a, b, rtol=COMMAND_TOLERANCE, atol=COMMAND_TOLERANCE)


@pytest.mark.parametrize(
    "option",
    [{}, {"u_max": torch.tensor([0.5, 0.5], dtype=DTYPE)}, {"noise_abs_cost": True, "lambda_": 0.3}],
    ids=["plain", "u_max", "abs cost"],
)
def test_same_seed_same_batched_commands_as_pytorch_mppi(option):
    reference = pytest.importorskip("pytorch_mppi.mppi")
    runs = []
    for library in (reference, mppi):
        torch.manual_seed(SEED)
        ctrl = make_variant(library.MPPI_Batched, num_envs=3, **option)
        states, actions = torch.tensor([[-3.0, -2.0], [0.0, 0.0], [1.0, -1.0]], dtype=DTYPE), []
        for _ in range(10):
            actions.append(ctrl.command(states))
            states = linear_dynamics(states, actions[-1])
        runs.append((torch.stack(actions), ctrl.U))
    for ours, theirs in zip(runs[1], runs[0], strict=True):
        assert torch.allclose(ours, theirs, rtol=COMMAND_TOLERANCE, atol=COMMAND_TOLERANCE)
