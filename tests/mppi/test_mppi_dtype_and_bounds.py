"""The native MPPI's precision (float64 dynamics) and one-sided input bounds."""

import pytest
import torch

from aiflow.mppi import MPPI

COUPLING = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)  # float64 constants in the model
GOAL = torch.tensor([2.0, 2.0], dtype=torch.float64)


def float64_dynamics(x, u):
    return x + u @ COUPLING.T


def float64_cost(x, u):
    return ((GOAL - x) ** 2).sum(-1)


def test_float64_dynamics_in_a_float32_controller_fail_with_a_message_naming_the_dtype():
    ctrl = MPPI(float64_dynamics, float64_cost, control_dim=2, num_samples=50, horizon=5, seed=0)
    with pytest.raises(TypeError, match=r"torch\.float32.*dtype=torch\.float64"):
        ctrl.command(torch.zeros(2, dtype=torch.float64))


def test_a_float64_controller_runs_float64_dynamics_and_commands_in_float64():
    ctrl = MPPI(float64_dynamics, float64_cost, control_dim=2, num_samples=200, horizon=10, u_min=-1, u_max=1,
                dtype=torch.float64, seed=0)  # fmt: skip
    x = torch.tensor([-3.0, -2.0], dtype=torch.float64)
    for _ in range(20):
        u = ctrl.command(x)
        x = float64_dynamics(x[None], u[None])[0]
    assert u.dtype == torch.float64 and ctrl.plan.dtype == torch.float64
    assert (x - GOAL).norm() < 0.5


def test_errors_of_the_model_that_are_not_about_dtypes_pass_through_unchanged():
    def broken(x, u):
        raise RuntimeError("the simulator lost its connection")

    ctrl = MPPI(broken, float64_cost, control_dim=2, num_samples=10, horizon=3, seed=0)
    with pytest.raises(RuntimeError, match="lost its connection"):
        ctrl.command(torch.zeros(2))


def integrator(x, u):
    return x + u


def effort(x, u):
    return (x**2).sum(-1)


def test_u_max_alone_is_an_upper_bound_only():
    ctrl = MPPI(integrator, effort, control_dim=1, num_samples=2000, horizon=5, noise_sigma=2.0, u_max=0.5, seed=0)
    assert ctrl.u_min is None
    samples = ctrl.sample_controls()
    assert samples.max() == 0.5 and samples.min() < -3.0  # clipped above only
    assert ctrl.command(torch.tensor([-10.0])) <= 0.5


def test_u_min_alone_keeps_the_inputs_non_negative():
    ctrl = MPPI(integrator, effort, control_dim=1, num_samples=2000, horizon=5, noise_sigma=2.0, u_min=0.0, seed=0)
    assert ctrl.u_max is None
    samples = ctrl.sample_controls()
    assert samples.min() == 0.0 and samples.max() > 3.0
    assert ctrl.command(torch.tensor([10.0])) >= 0.0  # the best input would be negative: held at the bound
