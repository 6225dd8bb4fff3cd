import math

import pytest
import torch

from aiflow.mppi import MPPI, GaussianSampler, HaltonSplineSampler, halton, natural_cubic_spline_basis

SIGMA = torch.tensor([[0.5, 0.2], [0.2, 0.3]])


def _per_step_moments(noise):
    flat = noise.reshape(-1, noise.shape[2], noise.shape[3])  # (N, T, m)
    mean = flat.mean(0)
    centred = flat - mean
    cov = torch.einsum("ntm,ntj->tmj", centred, centred) / (flat.shape[0] - 1)
    return mean, cov


def test_gaussian_noise_has_zero_mean_and_the_given_covariance():
    sampler = GaussianSampler(2, SIGMA)
    noise = sampler(2, 20000, 5, generator=torch.Generator().manual_seed(0))
    assert noise.shape == (2, 20000, 5, 2)
    mean, cov = _per_step_moments(noise)
    assert torch.allclose(mean, torch.zeros_like(mean), atol=0.02)
    assert torch.allclose(cov, SIGMA.expand_as(cov), atol=0.02)


def test_halton_spline_noise_has_zero_mean_and_the_given_covariance_at_every_step():
    sampler = HaltonSplineSampler(2, SIGMA, horizon=8, num_knots=4)
    noise = sampler(1, 20000, 8, generator=torch.Generator().manual_seed(0))
    mean, cov = _per_step_moments(noise)
    assert torch.allclose(mean, torch.zeros_like(mean), atol=0.02)
    assert torch.allclose(cov, SIGMA.expand_as(cov), atol=0.03)


def test_halton_spline_noise_is_smoother_than_gaussian_noise():
    halton_noise = HaltonSplineSampler(1, 1.0, horizon=20, num_knots=4)(1, 4000, 20)
    gaussian_noise = GaussianSampler(1, 1.0)(1, 4000, 20)

    def lag_one_correlation(noise):
        x = noise[0, :, :, 0]
        return torch.corrcoef(torch.stack([x[:, :-1].reshape(-1), x[:, 1:].reshape(-1)]))[0, 1]

    assert lag_one_correlation(halton_noise) > 0.8
    assert abs(lag_one_correlation(gaussian_noise)) < 0.05


def test_successive_halton_draws_differ():
    sampler = HaltonSplineSampler(2, 1.0, horizon=8, num_knots=3)
    assert not torch.allclose(sampler(1, 10, 8), sampler(1, 10, 8))


def test_halton_points_are_the_radical_inverse():
    points = halton(torch.arange(1, 5), 2)
    expected = torch.tensor([[0.5, 1 / 3], [0.25, 2 / 3], [0.75, 1 / 9], [0.125, 4 / 9]], dtype=torch.float64)
    assert torch.allclose(points, expected)


def test_spline_basis_interpolates_the_knots_and_reproduces_lines():
    knots = torch.tensor([0.0, 3.0, 6.0, 9.0])
    basis = natural_cubic_spline_basis(knots, torch.arange(10.0))
    values = torch.tensor([1.0, -2.0, 0.5, 3.0], dtype=torch.float64)
    assert torch.allclose((basis @ values)[[0, 3, 6, 9]], values)
    line = 2 * knots.double() + 1
    assert torch.allclose(basis @ line, 2 * torch.arange(10.0, dtype=torch.float64) + 1)


def test_samples_respect_the_input_bounds():
    ctrl = MPPI(
        lambda x, u: x,
        lambda x, u: x.sum(-1),
        control_dim=2,
        noise_sigma=5.0,
        num_samples=200,
        horizon=6,
        u_min=torch.tensor([-1.0, -0.5]),
        u_max=torch.tensor([1.0, 0.25]),
    )
    controls = ctrl.sample_controls()
    assert controls[..., 0].min() >= -1 and controls[..., 0].max() <= 1
    assert controls[..., 1].min() >= -0.5 and controls[..., 1].max() <= 0.25
    assert math.isclose(controls[..., 0].max().item(), 1.0)


def test_non_positive_definite_covariance_is_rejected():
    with pytest.raises(ValueError, match="noise_sigma"):
        GaussianSampler(2, torch.tensor([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="noise_sigma"):
        GaussianSampler(2, torch.tensor([1.0, 0.0]))


@pytest.mark.parametrize("kind", ["gaussian", "halton"])
def test_set_noise_sigma_draws_as_a_sampler_built_with_it(kind):
    def build(sigma):
        if kind == "gaussian":
            return GaussianSampler(2, sigma)
        return HaltonSplineSampler(2, sigma, horizon=6)

    changed, built = build(torch.tensor([0.5, 1.0])), build(torch.tensor([[2.0, 0.3], [0.3, 1.0]]))
    changed.set_noise_sigma(torch.tensor([[2.0, 0.3], [0.3, 1.0]]))
    torch.testing.assert_close(changed.covariance, built.covariance)
    a = changed(3, 4, 6, generator=torch.Generator().manual_seed(1))
    b = built(3, 4, 6, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="noise_sigma"):
        changed.set_noise_sigma(torch.tensor([1.0, -1.0]))


@pytest.mark.parametrize("sigma", [torch.tensor([0.4, 0.4, 0.8]), torch.tensor([[0.5, 0.2, 0.0], [0.2, 0.3, 0.1],
                                                                                [0.0, 0.1, 0.4]])])  # fmt: skip
def test_halton_noise_is_the_coloured_spline_of_the_normal_quantiles_of_the_shifted_points(sigma):
    """The bank's one product (spline, sqrt(2) and L folded together) against the definition, in float64."""
    sampler = HaltonSplineSampler(3, sigma, horizon=8, num_knots=4, bank=3)
    noise = sampler(2, 50, 8, generator=torch.Generator().manual_seed(5))  # the first call of a bank of 3
    shift = torch.rand(12, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    points = halton(torch.arange(1, 101), 12)  # the first call's 2 x 50 table points (index 0 skipped)
    u = (points.float() + shift.float()).double().remainder(1.0).clamp(1e-7, 1 - 1e-7)
    z = math.sqrt(2.0) * torch.erfinv(2 * u - 1)  # (100, 12): knot i of input d at d * 4 + i
    basis = natural_cubic_spline_basis(torch.linspace(0, 7, 4, dtype=torch.float64), torch.arange(8.0))
    basis = basis / basis.norm(dim=1, keepdim=True)
    smooth = torch.einsum("ti,ndi->ntd", basis, z.view(100, 3, 4))  # (100, T, m)
    factor = torch.diag(sigma.double()) if sigma.ndim == 1 else torch.linalg.cholesky(sigma.double())  # stds or Sigma
    expected = smooth @ factor.T
    torch.testing.assert_close(noise.reshape(100, 8, 3).double(), expected, atol=2e-6, rtol=1e-5)
