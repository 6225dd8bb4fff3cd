"""The fused update (stages 3 and 4 in one Warp launch) against the torch stages it replaces."""

import math

import pytest
import torch
from test_m3p2i import double_integrator, to_target  # the double integrator and target costs of the M3P2I tests

from aiflow.mppi import MPPI, stages
from aiflow.mppi.m3p2i import M3P2I, Mode
from aiflow.mppi.temperature import importance_weights
from aiflow.mppi.weighting import fused_update

B, K, T, M = 3, 200, 6, 2


def torch_stages(costs, controls, log_beta, bounds, fallback, previous_best):
    beta = stages.adapt_temperature(costs, log_beta.exp(), bounds, "bisection")
    weights, eta, feasible = importance_weights(costs, beta)
    optimal = stages.weighted_plan(controls, weights, feasible, fallback)
    best = stages.best_sample(controls, stages.finite_costs(costs), feasible, previous_best)
    rho = stages.finite_costs(costs).amin(dim=1)
    return {"optimal": optimal, "weights": weights, "eta": eta, "rho": rho, "feasible": feasible,
            "best": best, "beta": beta}  # fmt: skip


def fused(costs, controls, log_beta, bounds, fallback, previous_best):
    log_beta, best = log_beta.clone(), previous_best.clone()
    optimal, weights, eta, rho, feasible = fused_update(costs, controls, log_beta, best, fallback, bounds)
    return {"optimal": optimal, "weights": weights, "eta": eta, "rho": rho, "feasible": feasible,
            "best": best, "beta": log_beta.exp()}  # fmt: skip


def degenerate_costs(case: str, generator: torch.Generator) -> torch.Tensor:
    costs = torch.rand(B, K, generator=generator) * 30
    if case == "ties":  # more samples tied at the minimum than eta_max: eta cannot reach the bounds
        costs[0, :40] = costs[0].min()
    elif case == "inf_nan":
        costs[1, ::3] = math.inf
        costs[2, ::2] = math.nan
    elif case == "infeasible":
        costs[0] = math.inf
        costs[1] = math.nan
    elif case == "one_finite":
        costs[2, 1:] = math.inf
    elif case == "spread":  # costs over many orders of magnitude
        costs = costs.pow(4)
    return costs


@pytest.mark.parametrize("case", ["plain", "ties", "inf_nan", "infeasible", "one_finite", "spread"])
@pytest.mark.parametrize("bounds", ["scalar", "per_problem", "none"])
def test_fused_update_equals_the_torch_stages(case, bounds):
    generator = torch.Generator().manual_seed(len(case) * 31 + len(bounds))
    per_problem = (torch.tensor([2.0, 10.0, 1.0]), torch.tensor([4.0, 20.0, 1.5]))
    eta_bounds = {"scalar": (10.0, 20.0), "per_problem": per_problem, "none": None}[bounds]
    for _ in range(5):
        costs = degenerate_costs(case, generator)
        controls = torch.randn(B, K, T, M, generator=generator)
        log_beta = torch.randn(B, generator=generator) * 2
        fallback, previous = torch.randn(B, T, M, generator=generator), torch.randn(B, T, M, generator=generator)
        expected = torch_stages(costs, controls, log_beta, eta_bounds, fallback, previous)
        got = fused(costs, controls, log_beta, eta_bounds, fallback, previous)
        assert torch.equal(got["feasible"], expected["feasible"])
        assert torch.allclose(got["beta"], expected["beta"], rtol=1e-4)
        for key in ("optimal", "weights", "eta", "best"):
            assert torch.allclose(got[key], expected[key].float(), rtol=1e-4, atol=1e-6), key
        assert torch.equal(got["rho"], expected["rho"])
        if case == "infeasible":
            assert torch.equal(got["optimal"][:2], fallback[:2]) and torch.equal(got["best"][:2], previous[:2])
            assert torch.equal(got["weights"][:2], torch.zeros(2, K))
            assert torch.equal(got["beta"][:2], log_beta[:2].exp())
        assert all(bool(torch.isfinite(got[key]).all()) for key in ("optimal", "weights", "eta", "beta", "best"))


def test_fused_update_rejects_what_it_cannot_update():
    costs, controls = torch.zeros(1, 4), torch.zeros(1, 4, 3, 1)
    plan, log_beta = torch.zeros(1, 3, 1), torch.zeros(1)
    with pytest.raises(ValueError, match="costs"):
        fused_update(costs.double(), controls, log_beta, plan.clone(), plan, None)
    with pytest.raises(ValueError, match="best"):
        fused_update(costs, controls, log_beta, torch.zeros(1, 2, 1), plan, None)
    with pytest.raises(ValueError, match="contiguous"):
        fused_update(costs, controls, log_beta, torch.zeros(1, 3, 2)[:, :, :1], plan, None)
    with pytest.raises(ValueError, match="controls"):
        fused_update(costs, torch.zeros(1, 5, 3, 1), log_beta, plan.clone(), plan, None)


COMMON = dict(control_dim=1, num_samples=64, horizon=10, noise_sigma=1.0, u_min=-2, u_max=2, sampler="halton",
              adaptation="bisection", eta_bounds=(3.0, 6.0), seed=3)  # fmt: skip


def test_fused_mppi_commands_equal_the_torch_stages_to_rounding():
    plain, quick = MPPI(double_integrator, to_target(1.0), **COMMON), MPPI(double_integrator, to_target(1.0),
                                                                            fused=True, **COMMON)  # fmt: skip
    x = torch.tensor([0.0, 0.0])
    for _ in range(5):  # same state every call: only rounding separates the two
        u_plain, u_quick = plain.command(x), quick.command(x)
        assert torch.allclose(u_plain, u_quick, atol=1e-5)
        assert torch.allclose(plain.plan, quick.plan, atol=1e-5)
        assert torch.allclose(plain.log_beta, quick.log_beta, atol=1e-4)
        for key in ("eta", "min_cost", "weights"):
            assert torch.allclose(plain.info[key], quick.info[key], rtol=1e-4, atol=1e-6), key
    assert len(quick.history) == 5


def test_fused_mppi_reaches_the_target():
    ctrl = MPPI(double_integrator, to_target(1.0), fused=True, **COMMON)
    x = torch.tensor([0.0, 0.0])
    for _ in range(40):
        x = double_integrator(x[None], ctrl.command(x)[None])[0]
    assert abs(float(x[0]) - 1.0) < 0.1


def test_gradients_take_the_torch_stages():
    ctrl = MPPI(double_integrator, to_target(1.0), fused=True, **COMMON)
    costs = torch.rand(1, 64, requires_grad=True)
    controls = torch.rand(1, 64, 10, 1)
    assert not ctrl._fusable(costs, controls)  # a gradient would flow: the differentiable torch stages
    with torch.no_grad():
        assert ctrl._fusable(costs, controls)
    assert not ctrl._fusable(costs.detach().double(), controls)


def test_fused_needs_the_bisection_search():
    with pytest.raises(ValueError, match="fused"):
        MPPI(double_integrator, to_target(1.0), **dict(COMMON, adaptation="multiplicative"), fused=True)
    with pytest.raises(ValueError, match="fused"):
        MPPI(double_integrator, to_target(1.0), **COMMON, fused=1)
    MPPI(double_integrator, to_target(1.0), **dict(COMMON, adaptation="multiplicative", eta_bounds=None), fused=True)


def test_fused_one_mode_m3p2i_equals_fused_mppi():
    plain = MPPI(double_integrator, to_target(1.0), fused=True, **COMMON)
    multi = M3P2I(double_integrator, [Mode("only", to_target(1.0))], alpha_u=1.0, fused=True, **COMMON)
    x = torch.tensor([0.0, 0.0])
    for _ in range(6):
        u_plain, u_multi = plain.command(x), multi.command(x)
        assert torch.equal(u_plain, u_multi)
        assert torch.equal(plain.log_beta, multi.log_global_beta)
        x = double_integrator(x[None], u_plain[None])[0]
    assert torch.allclose(multi.mode_share, torch.ones(1, 1))


def test_fused_m3p2i_equals_the_torch_stages_to_rounding():
    modes = [Mode("down", to_target(-1.0, 5.0)), Mode("up", to_target(1.0))]
    plain = M3P2I(double_integrator, modes, episodes=2, **COMMON)
    quick = M3P2I(double_integrator, modes, episodes=2, fused=True, **COMMON)
    x = torch.tensor([[0.0, 0.0], [0.5, -0.2]])
    for _ in range(4):
        assert torch.allclose(plain.command(x), quick.command(x), atol=1e-5)
        assert torch.allclose(plain.mode_share, quick.mode_share, atol=1e-5)
        assert torch.allclose(plain.log_global_beta, quick.log_global_beta, atol=1e-4)
        assert torch.allclose(plain.blend, quick.blend, atol=1e-5)


@pytest.mark.parametrize("bounds", ["scalar", "per_problem", "none"])
def test_the_bound_fused_update_is_the_fused_update(bounds):
    from aiflow.mppi.weighting import BoundFusedUpdate

    generator = torch.Generator().manual_seed(7)
    per_problem = (torch.tensor([2.0, 10.0, 1.0]), torch.tensor([4.0, 20.0, 1.5]))
    eta_bounds = {"scalar": (10.0, 20.0), "per_problem": per_problem, "none": None}[bounds]
    log_beta, best, plan = torch.randn(B, generator=generator), torch.randn(B, T, M), torch.randn(B, T, M)
    reference_log_beta, reference_best = log_beta.clone(), best.clone()
    bound = BoundFusedUpdate(K, log_beta, best, plan, eta_bounds)
    for case in ("plain", "inf_nan", "infeasible", "spread"):
        costs = degenerate_costs(case, generator)
        controls = torch.randn(B, K, T, M, generator=generator)
        expected = fused_update(costs, controls, reference_log_beta, reference_best, plan, eta_bounds)
        got = bound(costs, controls)
        for value, reference in zip(got, expected, strict=True):
            assert torch.equal(value, reference)
        assert torch.equal(log_beta, reference_log_beta) and torch.equal(best, reference_best)
    if bounds == "per_problem":  # bounds edited in place are read by the next call
        per_problem[1].mul_(2)
        costs, controls = degenerate_costs("plain", generator), torch.randn(B, K, T, M, generator=generator)
        expected = fused_update(costs, controls, reference_log_beta, reference_best, plan, eta_bounds)
        assert torch.equal(bound(costs, controls)[2], expected[2])
    assert bound.matches(K, log_beta, best, plan, eta_bounds)
    assert not bound.matches(K, log_beta.clone(), best, plan, eta_bounds)
    with pytest.raises(ValueError, match="costs and controls"):
        bound(torch.zeros(B, K + 1), torch.zeros(B, K + 1, T, M))


def test_the_bound_fused_update_reads_a_persistent_controls_buffer_anew_and_a_copy_of_strided_controls():
    from aiflow.mppi.weighting import BoundFusedUpdate

    generator = torch.Generator().manual_seed(11)
    log_beta, best, plan = torch.randn(B, generator=generator), torch.randn(B, T, M), torch.randn(B, T, M)
    reference_log_beta, reference_best = log_beta.clone(), best.clone()
    bound = BoundFusedUpdate(K, log_beta, best, plan, (10.0, 20.0))
    persistent = torch.empty(B, K, T, M)
    for call in range(4):  # the same buffer refilled (its descriptor set once), then strided controls (a copy)
        costs = degenerate_costs("plain", generator)
        if call < 3:
            controls = persistent.copy_(torch.randn(B, K, T, M, generator=generator))
        else:
            controls = torch.randn(B, K, M, T, generator=generator).transpose(-1, -2)
        expected = fused_update(costs, controls, reference_log_beta, reference_best, plan, (10.0, 20.0))
        expected = [value.clone() for value in expected]  # the bound launch overwrites its own output only
        got = bound(costs, controls)
        for value, reference in zip(got, expected, strict=True):
            assert torch.equal(value, reference), call


def test_the_bound_fused_update_warm_starts_the_plan_it_falls_back_to():
    from aiflow.mppi.weighting import BoundFusedUpdate

    generator = torch.Generator().manual_seed(13)
    log_beta, best, plan = torch.randn(B, generator=generator), torch.randn(B, T, M), torch.randn(B, T, M)
    bound = BoundFusedUpdate(K, log_beta, best, plan, (10.0, 20.0), shift_into=plan)
    for case in ("plain", "infeasible", "inf_nan"):  # infeasible rows: U* is the previous plan, shifted in place
        costs, controls = degenerate_costs(case, generator), torch.randn(B, K, T, M, generator=generator)
        previous = plan.clone()
        expected = fused_update(costs, controls, log_beta.clone(), best.clone(), previous, (10.0, 20.0))[0].clone()
        optimal = bound(costs, controls)[0]
        assert torch.equal(optimal, expected)
        assert torch.equal(plan, stages.shift_plan(expected))
    eta_bounds = bound.bound[3]
    assert not bound.matches(K, log_beta, best, plan, eta_bounds)  # bound with a shift: no shift is another launch
    assert bound.matches(K, log_beta, best, plan, eta_bounds, plan)


def test_a_fused_controllers_history_keeps_every_iteration_not_views_of_the_last():
    ctrl = MPPI(double_integrator, to_target(1.0), fused=True, **COMMON)
    x = torch.tensor([0.0, 0.0])
    for _ in range(3):
        ctrl.command(x)
        x = x + 0.3
    assert len(ctrl.history) == 3
    etas = [entry["eta"] for entry in ctrl.history]
    assert len({entry.data_ptr() for entry in etas}) == 3  # copies, not one overwritten buffer
    assert torch.equal(ctrl.history[-1]["eta"], ctrl.info["eta"])


def test_a_fused_controller_with_bound_launches_can_still_be_deep_copied():
    import copy

    for ctrl in (MPPI(double_integrator, to_target(1.0), fused=True, **COMMON),
                 M3P2I(double_integrator, [Mode("a", to_target(1.0)), Mode("b", to_target(-1.0))], fused=True,
                       **COMMON)):  # fmt: skip
        x = torch.tensor([0.0, 0.0])
        ctrl.command(x)  # binds its launches
        twin = copy.deepcopy(ctrl)
        assert torch.equal(twin.command(x), ctrl.command(x))  # the copy rebinds to its own tensors
        assert torch.equal(twin.plan, ctrl.plan) and twin.plan.data_ptr() != ctrl.plan.data_ptr()
