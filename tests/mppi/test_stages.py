"""The MPPI stages as pure functions, and MPPI.optimise as their composition."""

import math

import torch

from aiflow.mppi import MPPI, GaussianSampler, best_sample, finite_costs, sample_controls, weighted_plan


def test_special_samples_come_first_and_everything_is_clipped():
    plan = torch.full((2, 5, 1), 0.5)
    best = torch.full((2, 5, 1), -0.25)
    sampler = GaussianSampler(1, 10.0)
    controls = sample_controls(
        sampler, plan, 8, torch.Generator().manual_seed(0), best=best, null_sample=True, u_min=-1.0, u_max=1.0
    )
    assert controls.shape == (2, 8, 5, 1)
    assert torch.equal(controls[:, 0], plan) and torch.equal(controls[:, 1], best)
    assert torch.equal(controls[:, 2], torch.zeros(2, 5, 1))
    assert controls.abs().max() <= 1.0


def test_weighted_plan_keeps_the_fallback_where_nothing_is_feasible():
    controls = torch.randn(2, 4, 3, 1)
    weights = torch.tensor([[0.25] * 4, [0.0] * 4])
    fallback = torch.full((2, 3, 1), 7.0)
    optimal = weighted_plan(controls, weights, torch.tensor([True, False]), fallback)
    assert torch.allclose(optimal[0], controls[0].mean(0)) and torch.equal(optimal[1], fallback[1])


def test_best_sample_ignores_nan_and_is_shifted():
    controls = torch.arange(2 * 3 * 4, dtype=torch.float32).view(2, 3, 4, 1)
    costs = finite_costs(torch.tensor([[math.nan, 2.0, 1.0], [math.nan, math.nan, math.nan]]))
    previous = torch.full((2, 4, 1), -1.0)
    best = best_sample(controls, costs, torch.tensor([True, False]), previous)
    assert torch.equal(best[0, :, 0], torch.tensor([9.0, 10.0, 11.0, 11.0])) and torch.equal(best[1], previous[1])


def _controller(seed):
    return MPPI(
        lambda x, u: x + 0.1 * u,
        lambda x, u: (x**2).sum(-1) + 0.01 * (u**2).sum(-1),
        control_dim=1,
        num_samples=64,
        horizon=6,
        noise_sigma=1.0,
        eta_bounds=(3.0, 10.0),
        adaptation="bisection",
        u_min=-2.0,
        u_max=2.0,
        seed=seed,
    )


def test_optimise_is_the_composition_of_the_stages():
    state = torch.tensor([[1.5]])
    by_optimise, by_stages = _controller(3), _controller(3)
    expected = by_optimise.optimise(state)
    controls = by_stages.sample_controls()
    costs = by_stages.evaluate(state, controls)
    got = by_stages.update(controls, costs, *by_stages.weigh(costs))
    assert torch.equal(got, expected)
    assert torch.equal(by_stages.log_beta, by_optimise.log_beta)
    assert torch.equal(by_stages.best_sample, by_optimise.best_sample)


def test_per_step_bounds_clip_as_the_input_bounds():
    sampler = GaussianSampler(3, 2.0)
    plan = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(0))
    u_min, u_max = torch.tensor([-0.5, -1.0, 0.0]), torch.tensor([0.5, 1.0, 2.0])
    draws = []
    for low, high in ((u_min, u_max), (u_min.expand(5, 3).contiguous(), u_max.expand(5, 3).contiguous())):
        draws.append(sample_controls(sampler, plan, 40, torch.Generator().manual_seed(1), u_min=low, u_max=high))
    assert torch.equal(draws[0], draws[1])
    one_sided = sample_controls(sampler, plan, 40, torch.Generator().manual_seed(1), u_max=u_max.expand(5, 3))
    assert bool((one_sided <= u_max).all()) and bool((one_sided < u_min).any())


def test_the_controllers_step_bounds_follow_edited_and_replaced_bounds():
    ctrl = MPPI(lambda x, u: x + u, lambda x, u: (x**2).sum(-1), control_dim=2, num_samples=8, horizon=4,
                u_min=-1.0, u_max=1.0)  # fmt: skip
    low, high = ctrl.step_bounds()
    assert low.shape == high.shape == (4, 2) and bool((high == 1).all())
    ctrl.u_max.fill_(0.5)  # edited in place
    assert bool((ctrl.step_bounds()[1] == 0.5).all())
    ctrl.u_max = torch.tensor([2.0, 3.0])  # replaced
    assert torch.equal(ctrl.step_bounds()[1], torch.tensor([[2.0, 3.0]] * 4))
    ctrl.u_min = None
    assert ctrl.step_bounds()[0] is None


def test_sampled_controls_written_into_a_buffer_are_the_sampled_controls():
    sampler = GaussianSampler(2, torch.tensor([0.5, 1.5]))
    plan, best, scale = torch.randn(3, 5, 2), torch.randn(3, 5, 2), torch.tensor([0.5, 1.0, 2.0])
    options = dict(noise_scale=scale, best=best, null_sample=True, u_min=torch.full((5, 2), -1.0),
                   u_max=torch.full((5, 2), 0.8))  # fmt: skip
    expected = sample_controls(sampler, plan, 40, torch.Generator().manual_seed(4), **options)
    buffer = torch.empty(3, 40, 5, 2)
    got = sample_controls(sampler, plan, 40, torch.Generator().manual_seed(4), out=buffer, **options)
    assert got is buffer and torch.equal(got, expected)
