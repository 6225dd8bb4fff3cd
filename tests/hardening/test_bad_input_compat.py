"""Bad settings and states thrown at aiflow.compat.pytorch_mppi (found by an adversarial probe): each fails at the
boundary with a ``ValueError`` / ``TypeError`` naming the argument, where it used to give a NaN command or crash in
torch."""

from __future__ import annotations

import math

import pytest
import torch

from aiflow.compat import pytorch_mppi as mppi


def _dynamics(x, u):
    return x + u


def _cost(x, u):
    return (x**2).sum(-1)


def _controller(**kwargs) -> mppi.MPPI:
    settings = {"nx": 1, "noise_sigma": torch.eye(1), "num_samples": 16, "horizon": 4, **kwargs}
    return mppi.MPPI(_dynamics, _cost, **settings)


NAN_PLAN = torch.full((4, 1), math.nan)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        # these four gave a NaN command
        ({"noise_mu": torch.tensor([math.nan])}, ValueError, "noise_mu: expected finite values"),
        ({"U_init": NAN_PLAN}, ValueError, "U_init: expected finite values"),
        ({"noise_sigma": torch.tensor([[math.inf]])}, ValueError, "noise_sigma: covariance must be finite"),
        ({"lambda_": 1e-300}, ValueError, r"lambda_: expected a value between .* in torch.float32"),
        ({"lambda_": 1e300}, ValueError, "lambda_: expected a value between"),  # was an overflow RuntimeError
        ({"u_scale": 0}, ValueError, "u_scale: expected a finite number != 0"),  # stored actions V / 0
        ({"u_scale": math.nan}, ValueError, "u_scale: expected a finite number != 0"),
        ({"u_scale": None}, TypeError, "u_scale: expected a finite number"),
        ({"rollout_var_cost": math.nan}, ValueError, "rollout_var_cost: expected a finite number >= 0"),
        ({"rollout_var_discount": -1.0}, ValueError, "rollout_var_discount: expected a finite number >= 0"),
        ({"noise_sigma": None}, TypeError, "noise_sigma: expected real numbers"),
        ({"noise_sigma": torch.tensor([[1.0 + 1.0j]])}, TypeError, "noise_sigma: expected real numbers"),
        ({"u_min": torch.tensor([1.0 + 1.0j])}, TypeError, "u_min: expected real numbers"),
        ({"device": "cuda:7" if not torch.cuda.is_available() else "foo"}, ValueError, "device: .* not a device"),
    ],
)
def test_bad_settings_fail_at_construction_naming_the_argument(kwargs, error, match):
    with pytest.raises(error, match=match):
        _controller(**kwargs)


@pytest.mark.parametrize(
    ("state", "error", "match"),
    [(None, TypeError, "state: expected real numbers"), (torch.tensor([1.0 + 1j]), TypeError, "state: expected real")],
)
def test_bad_states_are_refused_by_command(state, error, match):
    with pytest.raises(error, match=match):
        _controller().command(state)


def test_a_terminal_cost_of_the_wrong_shape_names_the_terminal_cost():
    controller = _controller(terminal_state_cost=lambda states, actions: states.sum())
    with pytest.raises(ValueError, match=r"terminal_state_cost: expected \(1, 16\) or \(16,\) costs"):
        controller.command(torch.ones(1))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"state": torch.tensor([math.nan])}, "state: expected finite values"),  # was a NaN trajectory
        ({"state": torch.ones(1), "U": torch.ones(3)}, r"U: expected input sequences \(T, nu\)"),  # was an overflow
        ({"state": torch.ones(1), "num_rollouts": 0}, "num_rollouts: expected an int >= 1"),
    ],
)
def test_get_rollouts_checks_its_state_plan_and_count(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _controller().get_rollouts(**kwargs)


def test_smallest_float64_temperature_still_gives_a_finite_command():
    controller = _controller(noise_sigma=torch.eye(1, dtype=torch.double), lambda_=1e-300)
    assert bool(torch.isfinite(controller.command(torch.ones(1))).all())


def _no_finite_cost(x, u):
    return torch.full((x.shape[0],), math.nan, dtype=x.dtype)


VARIANTS = {
    "MPPI": lambda cost, sigma: mppi.MPPI(_dynamics, cost, 1, sigma, 16, 5, u_min=-0.7, u_max=0.7),
    "SMPPI": lambda cost, sigma: mppi.SMPPI(_dynamics, cost, 1, sigma, 16, 5, action_min=-0.7, action_max=0.7),
    "KMPPI": lambda cost, sigma: mppi.KMPPI(_dynamics, cost, 1, sigma, 16, 5, u_min=-0.7, u_max=0.7),
    "MPPI_Batched": lambda cost, sigma: mppi.MPPI_Batched(_dynamics, cost, 1, sigma, 2, 16, 5, u_min=-0.7, u_max=0.7),
}


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("cost", [_no_finite_cost, _cost], ids=["no_finite_cost", "quadratic"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_every_variants_command_is_finite_and_within_its_bounds(variant, cost, dtype):
    """Without a finite sample cost the plan is kept: MPPI's and MPPI_Batched's first plan is a draw of the noise
    (Sigma = 4 here), so its first input was returned outside the bounds (|u| = 4.36 for bounds of 0.7 with this
    seed before the clip)."""
    torch.manual_seed(0)
    controller = VARIANTS[variant](cost, 4 * torch.eye(1, dtype=dtype))
    state = torch.ones(2, 1) if variant == "MPPI_Batched" else torch.ones(1)
    for _ in range(4):
        command = controller.command(state)
        assert command.dtype == dtype and bool(torch.isfinite(command).all())
        assert bool((command.abs() <= 0.7).all()), command


def test_kmppi_clips_the_shifted_interpolant_of_in_bound_support_points():
    controller = mppi.KMPPI(_dynamics, _no_finite_cost, 1, torch.eye(1), 16, 5, u_min=-0.7, u_max=0.7,
                            num_support_pts=3)  # fmt: skip
    controller.theta = torch.tensor([[0.7], [0.7], [-0.7]])
    controller.U = controller._weights @ controller.theta
    command = controller.command(torch.ones(1))  # the shift's interpolant at t = 1 is 0.797 (commanded before)
    assert float(controller.theta[0, 0]) > 0.79 and command.tolist() == pytest.approx([0.7])


@pytest.mark.parametrize("variant", VARIANTS)
def test_learnable_dynamics_do_not_chain_the_commands_into_one_autograd_graph(variant):
    """A network being trained as the dynamics (pytorch_mppi's pendulum_approximate) used to put every
    iteration's rollout into the plan's graph: 8.8k graph nodes after 60 commands (K = 100, T = 15)."""
    weight = torch.ones(1, requires_grad=True)

    def dynamics(x, u):
        return x + weight * u

    controller = VARIANTS[variant](_cost, torch.eye(1))
    controller.model.dynamics = dynamics
    state = torch.ones(2, 1) if variant == "MPPI_Batched" else torch.ones(1)
    for _ in range(3):
        command = controller.command(state)
    assert not command.requires_grad and not controller.U.requires_grad
