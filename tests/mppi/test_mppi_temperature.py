import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from aiflow.mppi import (
    adapt_temperature_bisection,
    adapt_temperature_multiplicative,
    effective_sample_size,
    importance_weights,
)

finite_costs = st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=50)
any_costs = st.lists(st.one_of(st.floats(-1e6, 1e6), st.just(math.inf), st.just(math.nan)), min_size=1, max_size=50)


@settings(max_examples=200, deadline=None)
@given(costs=finite_costs, beta=st.floats(1e-4, 1e4))
def test_weights_are_non_negative_and_sum_to_one(costs, beta):
    weights, eta, feasible = importance_weights(
        torch.tensor([costs], dtype=torch.float64), torch.tensor([beta], dtype=torch.float64)
    )
    assert feasible.item()
    assert torch.all(weights >= 0)
    assert math.isclose(weights.sum().item(), 1.0, rel_tol=1e-9)
    assert 1 - 1e-9 <= eta.item() <= len(costs) + 1e-9


@settings(max_examples=200, deadline=None)
@given(costs=any_costs, beta=st.floats(1e-4, 1e4))
def test_non_finite_costs_get_zero_weight_and_never_produce_nan(costs, beta):
    tensor = torch.tensor([costs], dtype=torch.float64)
    weights, eta, feasible = importance_weights(tensor, torch.tensor([beta], dtype=torch.float64))
    assert not torch.isnan(weights).any() and not torch.isnan(eta).any()
    assert torch.all(weights[~torch.isfinite(tensor)] == 0)
    if feasible.item():
        assert math.isclose(weights.sum().item(), 1.0, rel_tol=1e-9)
    else:
        assert weights.sum().item() == 0 and eta.item() == 0


def test_the_minimum_cost_sample_has_the_largest_weight():
    weights, _, _ = importance_weights(torch.tensor([[3.0, 1.0, 2.0]]), torch.tensor([1.0]))
    assert weights.argmax().item() == 1
    expected = torch.softmax(-torch.tensor([3.0, 1.0, 2.0]), 0)
    assert torch.allclose(weights[0], expected)


ADVERSARIAL = {
    "all_tied": torch.zeros(1, 100),
    "many_tied_at_minimum": torch.cat([torch.zeros(1, 40), torch.arange(60.0)[None] + 1], 1),
    "one_finite": torch.cat([torch.tensor([[2.0]]), torch.full((1, 99), math.inf)], 1),
    "inf_and_nan": torch.tensor([[math.inf, math.nan, 1.0, 5.0, math.nan, -math.inf]]),
    "huge_spread": torch.tensor([[0.0, 1e30, 1e-30, 1e15]]),
    "all_infeasible": torch.full((1, 10), math.nan),
}


def test_multiplicative_adaptation_terminates_and_keeps_beta_positive_on_adversarial_costs():
    for name, costs in ADVERSARIAL.items():
        beta = adapt_temperature_multiplicative(costs, torch.tensor([1.0]), 5.0, 10.0, max_iterations=50)
        assert torch.isfinite(beta).all() and (beta > 0).all(), name


def test_bisection_terminates_and_keeps_beta_positive_on_adversarial_costs():
    for name, costs in ADVERSARIAL.items():
        beta = adapt_temperature_bisection(costs.double(), torch.tensor([1.0], dtype=torch.float64), 5.0, 10.0)
        assert torch.isfinite(beta).all() and (beta > 0).all(), name


def test_bisection_brings_eta_into_bounds_for_spread_costs():
    costs = torch.linspace(0, 100, 500, dtype=torch.float64)[None]
    beta = adapt_temperature_bisection(costs, torch.tensor([1000.0], dtype=torch.float64), 25.0, 50.0)
    eta = effective_sample_size(costs, beta).item()
    assert 25 <= eta <= 50


def test_multiplicative_rule_moves_beta_by_the_thesis_factors():
    costs = torch.linspace(0, 100, 500)[None]
    wide = adapt_temperature_multiplicative(costs, torch.tensor([1000.0]), 5.0, 10.0, max_iterations=1)
    narrow = adapt_temperature_multiplicative(costs, torch.tensor([1e-3]), 5.0, 10.0, max_iterations=1)
    assert math.isclose(wide.item(), 900.0, rel_tol=1e-6)
    assert math.isclose(narrow.item(), 1.2e-3, rel_tol=1e-6)


def test_adaptation_is_independent_per_problem():
    costs = torch.stack([torch.linspace(0, 1, 200), torch.linspace(0, 1000, 200)]).double()
    beta = adapt_temperature_bisection(costs, torch.ones(2, dtype=torch.float64), 10.0, 20.0)
    eta = effective_sample_size(costs, beta)
    assert torch.all((eta >= 10) & (eta <= 20))
    assert beta[1] > 100 * beta[0]


def test_bisection_accepts_one_pair_of_eta_bounds_per_problem():
    costs = torch.linspace(0, 100, 400, dtype=torch.float64).expand(2, 400)
    eta_min, eta_max = torch.tensor([5.0, 100.0], dtype=torch.float64), torch.tensor([10.0, 200.0])
    beta = adapt_temperature_bisection(costs, torch.ones(2, dtype=torch.float64), eta_min, eta_max.double())
    eta = effective_sample_size(costs, beta)
    assert torch.all((eta >= eta_min) & (eta <= eta_max))


def test_sixteen_point_search_lands_in_the_same_cell_as_twelve_bisection_steps():
    costs = torch.rand(6, 300, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * torch.tensor(
        [[0.01], [1.0], [10.0], [100.0], [1e3], [1e5]], dtype=torch.float64
    )
    beta = torch.ones(6, dtype=torch.float64)
    fast = adapt_temperature_bisection(costs, beta, 10.0, 20.0)
    plain = adapt_temperature_bisection(costs, beta, 10.0, 20.0, iterations=12, points=2)
    assert torch.allclose(fast.log(), plain.log(), atol=1e-9)


def _reference_search(costs, beta, eta_min, eta_max, iterations=3, points=16, bracket=8.0):
    """The 16-point search with the exact log-sum-exp eta (no exponent floor), in float64."""
    costs, log_beta = costs.double(), beta.double().log()
    shifted = costs - costs.amin(-1, keepdim=True)
    low, width = log_beta - bracket, torch.full_like(log_beta, 2 * bracket)
    target = math.log(math.sqrt(eta_min * eta_max))
    for _ in range(iterations):
        grid = low[:, None] + width[:, None] * torch.arange(1, points, dtype=torch.float64) / points
        log_eta = torch.logsumexp(-shifted[:, None, :] / grid.exp()[..., None], dim=-1)
        width = width / points
        low = low + width * (log_eta <= target).sum(-1)
    return (low + 0.5 * width).exp()


def test_floored_exponents_choose_the_same_cell_as_the_exact_search():
    """Exponents below -87 are floored before exp (CPU exp is slow on underflow); eta >= 1 cannot see it."""
    scales = torch.tensor([[1.0], [50.0], [1e3], [1e5]])
    costs = torch.rand(4, 500, generator=torch.Generator().manual_seed(1)) * scales
    beta = torch.tensor([1e-3, 0.5, 1.0, 1e3])  # all out of the eta bounds, brackets inside [1e-8, 1e8]
    fast = adapt_temperature_bisection(costs, beta, 25.0, 50.0)
    reference = _reference_search(costs, beta, 25.0, 50.0)
    assert torch.allclose(fast.double().log(), reference.log(), atol=1e-4)
