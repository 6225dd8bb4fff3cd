"""pytorch_mppi's documented call patterns through aiflow.compat.pytorch_mppi: float64 controllers, dynamics that
return another dtype than the controller's, bounds given as floats, lists or tensors, and the ``1 x 1`` noise
covariance of a one-input system (the pendulum of pytorch_mppi's README)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aiflow.compat import pytorch_mppi as mppi


def pendulum(state, action):
    """pytorch_mppi's README pendulum (g = 10, m = l = 1, dt = 0.05), ``(K, 2), (K, 1) -> (K, 2)``."""
    theta, speed = state[:, :1], state[:, 1:]
    torque = torch.clamp(action, -2.0, 2.0)
    speed = speed + (-15.0 * torch.sin(theta + math.pi) + 3.0 * torque) * 0.05
    return torch.cat((theta + speed * 0.05, torch.clamp(speed, -8, 8)), dim=1)


def pendulum_cost(state, action):
    return state[:, 0] ** 2 + 0.1 * state[:, 1] ** 2 + 0.001 * action[:, 0] ** 2


def _run(controller, state, steps=3):
    commands = [controller.command(state) for _ in range(steps)]
    return torch.stack(commands)


@pytest.mark.parametrize(
    ("u_min", "u_max"),
    [
        (-2.0, 2.0),
        ([-2.0], [2.0]),
        ((-2,), (2,)),
        (np.array([-2.0]), np.array([2.0])),
        (torch.tensor(-2.0, dtype=torch.double), torch.tensor(2.0, dtype=torch.double)),
        (None, 2.0),
        (None, [2.0]),
    ],
)
def test_float64_pendulum_with_bounds_as_floats_lists_or_tensors(u_min, u_max):
    torch.manual_seed(0)
    controller = mppi.MPPI(pendulum, pendulum_cost, 2, torch.tensor([[1.0]], dtype=torch.double), num_samples=64,
                           horizon=10, u_min=u_min, u_max=u_max)  # fmt: skip
    commands = _run(controller, np.array([math.pi, 0.0]))
    assert commands.dtype == torch.double and commands.shape == (3, 1)
    assert bool(torch.isfinite(commands).all()) and bool((commands.abs() <= 2.0).all())
    assert controller.u_min.dtype == controller.u_max.dtype == torch.double


@pytest.mark.parametrize(
    "noise_sigma", [torch.tensor([[0.5]]), torch.tensor([0.5]), torch.tensor(0.5), 0.5, [[0.5]], np.array([[0.5]])]
)
def test_one_input_takes_a_1x1_covariance_in_any_of_its_spellings(noise_sigma):
    torch.manual_seed(0)
    controller = mppi.MPPI(pendulum, pendulum_cost, 2, noise_sigma, num_samples=32, horizon=5, u_max=2.0)
    assert controller.noise_sigma.shape == (1, 1) and controller.noise_sigma.item() == pytest.approx(0.5)
    assert _run(controller, torch.tensor([1.0, 0.0])).shape == (3, 1)


@pytest.mark.parametrize(
    ("sigma_dtype", "model_dtype"),
    [(torch.double, torch.float), (torch.float, torch.double), (torch.double, torch.half)],
)
def test_dynamics_returning_another_dtype_keep_the_controllers_dtype(sigma_dtype, model_dtype):
    torch.manual_seed(0)
    sigma = torch.eye(1, dtype=sigma_dtype)
    controller = mppi.MPPI(lambda x, u: pendulum(x, u).to(model_dtype), pendulum_cost, 2, sigma, num_samples=32,
                           horizon=5, u_min=-2.0, u_max=2.0)  # fmt: skip
    commands = _run(controller, torch.tensor([1.0, 0.0]))
    assert commands.dtype == controller.U.dtype == sigma_dtype
    assert bool(torch.isfinite(commands).all()) and bool((commands.abs() <= 2.0).all())


def test_dynamics_that_fail_on_the_controllers_dtype_say_which_dtype_to_pass():
    constant = torch.eye(2, dtype=torch.double)  # float64 constants in a float32 controller

    def dynamics(state, action):
        return state @ constant + torch.cat((action, action), dim=1)

    controller = mppi.MPPI(dynamics, pendulum_cost, 2, torch.eye(1), num_samples=16, horizon=4)
    with pytest.raises(TypeError, match=r"controller's torch.float32 .* give noise_sigma the dtype"):
        controller.command(torch.zeros(2))


@pytest.mark.parametrize("cls", [mppi.SMPPI, mppi.KMPPI])
def test_the_variants_take_float64_and_float_or_list_bounds(cls):
    torch.manual_seed(0)
    controller = cls(pendulum, pendulum_cost, 2, torch.eye(1, dtype=torch.double), num_samples=32, horizon=6,
                     u_min=[-1.0], u_max=1.0)  # fmt: skip
    commands = _run(controller, torch.tensor([1.0, 0.0]))
    assert commands.dtype == torch.double and bool(torch.isfinite(commands).all())


def test_batched_float64_with_list_bounds():
    torch.manual_seed(0)
    controller = mppi.MPPI_Batched(pendulum, pendulum_cost, 2, torch.eye(1, dtype=torch.double), 3, num_samples=16,
                                   horizon=5, u_min=[-2.0], u_max=[2.0])  # fmt: skip
    commands = controller.command(torch.zeros(3, 2))
    assert commands.shape == (3, 1) and commands.dtype == torch.double and bool((commands.abs() <= 2.0).all())
