"""Bad settings and states thrown at :class:`aiflow.mppi.MPPI` (found by an adversarial probe): each fails at the
boundary with a ``ValueError`` / ``TypeError`` naming the argument, instead of a NaN command or a crash in torch."""

from __future__ import annotations

import math

import pytest
import torch

from aiflow.mppi import M3P2I, MPPI, GaussianSampler, HaltonSplineSampler, Mode, halton, natural_cubic_spline_basis
from aiflow.mppi.costs import CircleClearance, PositionToGoal, wrap_angle


def _dynamics(x, u):
    return x + u


def _cost(x, u):
    return (x**2).sum(-1)


def _controller(**kwargs) -> MPPI:
    settings = {"control_dim": 1, "num_samples": 16, "horizon": 4, "seed": 0, **kwargs}
    return MPPI(_dynamics, _cost, **settings)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        # 1e-300 is 0 in float32: exp(-S / 0) made every weight NaN and the command NaN
        ({"beta": 1e-300}, ValueError, r"beta: expected a value between .* representable in torch.float32"),
        ({"beta": 1e300}, ValueError, "beta: expected a value between"),
        # an infinite covariance passed the Cholesky factorisation: inf noise, NaN command
        ({"noise_sigma": torch.tensor([[math.inf]])}, ValueError, "noise_sigma: covariance must be finite"),
        ({"noise_sigma": torch.tensor([1.0 + 1.0j])}, TypeError, "noise_sigma: expected real numbers"),
        ({"noise_sigma": None}, TypeError, "noise_sigma: expected real numbers"),
        ({"dtype": torch.int64}, TypeError, "dtype: expected a floating torch.dtype"),
        ({"dtype": torch.complex64}, TypeError, "dtype: expected a floating torch.dtype"),
        ({"dtype": None}, TypeError, "dtype: expected a floating torch.dtype"),
        ({"device": "cuda:7" if not torch.cuda.is_available() else "foo"}, ValueError, "device: .* not a device"),
        ({"device": "meta"}, ValueError, "device: the meta device"),
        ({"device": None}, TypeError, "device: expected a device string"),
        ({"seed": 1.5}, TypeError, "seed: expected an int or None"),
        ({"seed": True}, TypeError, "seed: expected an int or None"),
        ({"num_samples": None}, ValueError, "num_samples: expected an int >= 1"),
        ({"num_samples": "10"}, ValueError, "num_samples: expected an int >= 1"),
        ({"u_min": torch.tensor([-1.0, -2.0]), "u_max": 1.0}, ValueError, r"u_min: expected a scalar or \(1,\)"),
        ({"u_min": torch.tensor([-1.0 + 0j]), "u_max": 1.0}, TypeError, "u_min: expected real numbers"),
        ({"eta_bounds": (math.inf, math.inf)}, ValueError, "eta_bounds: expected .* eta_min finite"),
        ({"eta_bounds": (1,)}, ValueError, r"eta_bounds: expected a pair"),
    ],
)
def test_bad_settings_fail_at_construction_naming_the_argument(kwargs, error, match):
    with pytest.raises(error, match=match):
        _controller(**kwargs)


@pytest.mark.parametrize(
    ("state", "error", "match"),
    [
        (torch.empty(0), ValueError, r"state: expected \(n,\) or \(1, n\) with n >= 1, got \(0,\)"),  # was a command
        (torch.tensor([1.0 + 1.0j]), TypeError, "state: expected real numbers"),  # the imaginary part was dropped
        (None, TypeError, "state: expected real numbers"),
    ],
)
def test_bad_states_are_refused_by_command(state, error, match):
    with pytest.raises(error, match=match):
        _controller().command(state)


def test_a_batch_of_problems_names_the_one_state_per_problem_it_expects():
    with pytest.raises(ValueError, match=r"state: expected \(3, n\), one state per problem .* got \(1,\)"):
        _controller(batch=3).command(torch.ones(1))


def test_a_terminal_cost_of_the_wrong_shape_names_the_terminal_cost():
    controller = _controller(terminal_cost=lambda x: x.sum())
    with pytest.raises(ValueError, match=r"terminal_cost: expected \(16,\) costs"):
        controller.command(torch.ones(1))


def test_set_exploration_checks_the_shape_of_the_noise_scale():
    controller = _controller(batch=2)
    with pytest.raises(ValueError, match=r"noise_scale: expected a scalar or \(2,\), got shape \(3,\)"):
        controller.set_exploration(noise_scale=torch.ones(3))
    controller.set_exploration(noise_scale=torch.tensor([0.5, 2.0]), eta_bounds=(1.0, math.inf))
    assert controller.noise_scale.tolist() == [0.5, 2.0] and controller.eta_bounds[1].item() == math.inf


def test_the_smallest_float32_temperature_still_gives_a_finite_command():
    controller = _controller(beta=torch.finfo(torch.float32).tiny)
    assert bool(torch.isfinite(controller.command(torch.ones(1))).all())


def test_the_sampler_refuses_an_infinite_covariance_when_it_is_replaced():
    sampler = GaussianSampler(2, torch.eye(2))
    with pytest.raises(ValueError, match="noise_sigma: covariance must be finite"):
        sampler.set_noise_sigma(torch.tensor([[math.inf, 0.0], [0.0, 1.0]]))


def _mode_cost(x, u):
    return (x**2).sum(-1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"eta_bounds": (2.0, 5.0), "global_eta_bounds": (math.nan, 2.0)}, "global_eta_bounds: expected 1 <="),
        ({"eta_bounds": (2.0, 5.0), "global_eta_bounds": (3.0, 2.0)}, "global_eta_bounds: expected 1 <="),  # was kept
        ({"alpha_u": None}, "alpha_u: expected 0 < alpha_u <= 1"),
        ({"episodes": 1.5}, "episodes: expected an int >= 1"),  # was "batch: ... got 3.0"
        ({"episodes": True}, "episodes: expected an int >= 1"),
        ({"global_eta_factor": "x"}, "global_eta_factor: expected a finite number > 0"),
        ({"modes": None}, "modes: expected a list of Mode instances"),
        ({"modes": [Mode("a", None)]}, r"modes\[0\].cost: expected a callable"),
    ],
)
def test_m3p2i_checks_its_own_settings(kwargs, match):
    settings = {"modes": [Mode("a", _mode_cost), Mode("b", _mode_cost)], "control_dim": 1, "num_samples": 8,
                "horizon": 4, **kwargs}  # fmt: skip
    with pytest.raises(ValueError, match=match):
        M3P2I(_dynamics, **settings)


@pytest.mark.parametrize(
    ("build", "error", "match"),
    [
        (lambda: HaltonSplineSampler(1, 1.0, 4, 2, table_size=0), ValueError, "table_size: expected an int >= 1"),
        (lambda: HaltonSplineSampler(0, 1.0, 4), ValueError, "control_dim: expected an int >= 1"),  # was accepted
        (lambda: HaltonSplineSampler(1, 1.0, 4, dtype=torch.int64), TypeError, "dtype: expected a floating"),
        (lambda: GaussianSampler(1.5, 1.0), ValueError, "control_dim: expected an int >= 1"),
        (lambda: GaussianSampler(1, 1.0, dtype=torch.int64), TypeError, "dtype: expected a floating"),
        (lambda: halton(torch.tensor([-1]), 2), ValueError, "indices: expected .* non-negative"),
        (lambda: halton(torch.arange(3), 0), ValueError, r"dims: expected an int in \[1, 46\]"),
        # repeated or NaN knots gave a NaN basis (0 / 0 in the segment widths)
        (lambda: natural_cubic_spline_basis(torch.tensor([0.0, 0.0, 1.0]), torch.arange(4.0)), ValueError, "knot"),
        (lambda: natural_cubic_spline_basis(torch.tensor([0.0, math.nan]), torch.arange(4.0)), ValueError, "knot"),
    ],
)
def test_samplers_check_their_settings(build, error, match):
    with pytest.raises(error, match=match):
        build()


@pytest.mark.parametrize("state", [torch.zeros(4), {"robot_pos": torch.zeros(2), "robot_vel": torch.zeros(2)}])
def test_a_simulator_controller_names_the_tensordict_it_expects(state):
    pytest.importorskip("warp")
    from physics import PointRobot

    def cost(rollout, controls):
        return rollout.states["robot_pos"].square().sum(-1)

    controller = MPPI(PointRobot(8), cost, 2, 8, 3, seed=0)  # a plain tensor raised an AttributeError in the model
    with pytest.raises(TypeError, match=r"state: expected a TensorDict of the simulator's state entries \['robot_pos'"):
        controller.command(state)


@pytest.mark.parametrize(
    ("build", "error", "match"),
    [
        (lambda: wrap_angle(torch.ones(3), 0), ValueError, "symmetry: expected an int >= 1"),  # ZeroDivisionError
        (lambda: PositionToGoal("robot_pos", torch.tensor([1 + 1j, 0])), TypeError, "goal: expected real numbers"),
        (lambda: CircleClearance(torch.tensor([[math.nan, 0.0, 1.0]]), 0.2), ValueError, "circles: expected finite"),
        (lambda: CircleClearance(torch.tensor([[0.0, 0.0]]), 0.2), ValueError, r"circles: expected \(J, 3\)"),
        (lambda: CircleClearance(torch.tensor([[0.0, 0.0, 1.0]]), math.nan), ValueError, "robot_radius finite"),
        (lambda: CircleClearance(torch.tensor([[0.0, 0.0, 1.0]]), 0.2, math.nan), ValueError, "margin must be"),
    ],
)
def test_cost_terms_check_their_settings(build, error, match):
    with pytest.raises(error, match=match):
        build()
