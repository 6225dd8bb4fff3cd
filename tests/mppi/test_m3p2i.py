import math

import pytest
import torch

from aiflow.mppi import MPPI
from aiflow.mppi.m3p2i import M3P2I, Mode

DT = 0.1


def double_integrator(x, u):
    return torch.cat([x[:, :1] + DT * x[:, 1:], x[:, 1:] + DT * u], dim=1)


def to_target(target, offset=0.0):
    def cost(x, u):
        return 10 * (x[:, 0] - target) ** 2 + x[:, 1] ** 2 + offset

    return cost


COMMON = dict(control_dim=1, num_samples=64, horizon=10, noise_sigma=1.0, u_min=-2, u_max=2)


@pytest.mark.parametrize("sampler", ["gaussian", "halton"])
@pytest.mark.parametrize("adaptation", ["multiplicative", "bisection"])
def test_one_mode_equals_mppi_on_the_same_seed(sampler, adaptation):
    options = dict(COMMON, sampler=sampler, adaptation=adaptation, eta_bounds=(3.0, 6.0), seed=3)
    plain = MPPI(double_integrator, to_target(1.0), **options)
    multi = M3P2I(double_integrator, [Mode("only", to_target(1.0))], alpha_u=1.0, **options)
    x = torch.tensor([0.0, 0.0])
    for _ in range(8):
        u_plain, u_multi = plain.command(x), multi.command(x)
        assert torch.equal(u_plain, u_multi)
        assert torch.equal(plain.plan, multi.plan)
        assert torch.equal(plain.log_beta, multi.log_beta)
        assert torch.equal(plain.log_beta, multi.log_global_beta)
        x = double_integrator(x[None], u_plain[None])[0]
    assert torch.allclose(multi.mode_share, torch.ones(1, 1))


def test_mode_shares_sum_to_one_and_favour_the_cheaper_mode():
    modes = [Mode("expensive", to_target(1.0, offset=50.0)), Mode("cheap", to_target(1.0)), Mode("far", to_target(-3))]
    ctrl = M3P2I(double_integrator, modes, eta_bounds=(3.0, 6.0), seed=0, **COMMON)
    for _ in range(3):
        ctrl.command(torch.tensor([0.0, 0.0]))
    share = ctrl.mode_share
    assert share.shape == (1, 3)
    assert torch.allclose(share.sum(-1), torch.ones(1))
    assert int(share.argmax()) == 1 and float(share[0, 1]) > 0.9


def test_the_blend_moves_the_command_towards_the_winning_mode():
    ctrl = M3P2I(double_integrator, [Mode("down", to_target(-1.0, 5.0)), Mode("up", to_target(1.0))],
                 eta_bounds=(3.0, 6.0), alpha_u=1.0, seed=1, **COMMON)  # fmt: skip
    x = torch.tensor([0.0, 0.0])
    for _ in range(30):
        x = double_integrator(x[None], ctrl.command(x)[None])[0]
    assert x[0] > 0.8
    per_mode = ctrl.mode_view(ctrl.plan)  # (E, N, T, m): the losing mode keeps its own mean
    assert per_mode[0, 0, :, 0].mean() < per_mode[0, 1, :, 0].mean()


def test_the_global_eta_factor_sets_how_many_samples_the_blend_averages():
    modes = [Mode("cheap", to_target(1.0)), Mode("expensive", to_target(1.0, offset=1000.0))]
    default = M3P2I(double_integrator, modes, eta_bounds=(3.0, 6.0), seed=0, **COMMON)
    one = M3P2I(double_integrator, modes, eta_bounds=(3.0, 6.0), global_eta_factor=1.0, seed=0, **COMMON)
    assert default.global_eta_bounds == (6.0, 12.0)  # N = 2 times a mode's
    assert one.global_eta_bounds == (3.0, 6.0)
    x = torch.tensor([0.0, 0.0])
    for _ in range(3):
        default.command(x), one.command(x)
    # only the cheap mode's samples carry weight: factor 1 averages as many of them as the mode's own update
    assert 3.0 - 1e-6 <= float(one.info["global_eta"][0]) <= 6.0 + 1e-6
    assert 6.0 - 1e-6 <= float(default.info["global_eta"][0]) <= 12.0 + 1e-6
    one.set_modes(modes + [Mode("third", to_target(-1.0))])
    assert one.global_eta_bounds == (3.0, 6.0)  # the factor, not the number of modes
    with pytest.raises(ValueError, match="global_eta_factor"):
        M3P2I(double_integrator, modes, global_eta_factor=0.0, **COMMON)


def test_alpha_u_smooths_the_blended_plan_across_calls():
    modes = [Mode("a", to_target(1.0))]
    smooth = M3P2I(double_integrator, modes, alpha_u=0.5, seed=2, **COMMON)
    sharp = M3P2I(double_integrator, modes, alpha_u=1.0, seed=2, **COMMON)
    x = torch.tensor([0.0, 0.0])
    u_smooth, u_sharp = smooth.command(x), sharp.command(x)
    assert torch.allclose(u_smooth, 0.5 * u_sharp)  # previous blend: u_init = 0


def test_persisting_modes_keep_their_means_and_temperatures_when_the_set_changes():
    modes = [Mode("a", to_target(1.0)), Mode("b", to_target(-1.0)), Mode("c", to_target(0.5))]
    ctrl = M3P2I(double_integrator, modes, eta_bounds=(3.0, 6.0), seed=0, **COMMON)
    for _ in range(4):
        ctrl.command(torch.tensor([0.2, 0.0]))
    plans, betas = ctrl.mode_view(ctrl.plan).clone(), ctrl.mode_view(ctrl.log_beta).clone()
    best = ctrl.mode_view(ctrl.best_sample).clone()
    ctrl.set_modes([Mode("c", to_target(0.5)), Mode("new", to_target(2.0)), Mode("a", to_target(1.0))])
    assert ctrl.mode_names == ["c", "new", "a"]
    assert ctrl.plan.shape == (3, 10, 1)
    after, after_betas = ctrl.mode_view(ctrl.plan), ctrl.mode_view(ctrl.log_beta)
    assert torch.equal(after[:, 0], plans[:, 2]) and torch.equal(after[:, 2], plans[:, 0])
    assert torch.equal(after_betas[:, 0], betas[:, 2]) and torch.equal(after_betas[:, 2], betas[:, 0])
    assert torch.equal(ctrl.mode_view(ctrl.best_sample)[:, 2], best[:, 0])
    assert torch.equal(after[:, 1], ctrl.blend)  # a new mode starts from the blended plan
    assert float(after_betas[0, 1]) == pytest.approx(0.0)  # initial beta = 1
    ctrl.set_modes([Mode("a", to_target(1.0))])  # drop two
    assert torch.equal(ctrl.mode_view(ctrl.plan)[:, 0], plans[:, 0])
    u = ctrl.command(torch.tensor([0.2, 0.0]))
    assert u.shape == (1,) and ctrl.mode_share.shape == (1, 1)


def test_an_inactive_mode_gets_no_weight():
    modes = [Mode("a", to_target(1.0)), Mode("b", to_target(-1.0))]
    ctrl = M3P2I(double_integrator, modes, eta_bounds=(3.0, 6.0), seed=0, episodes=2, **COMMON)
    ctrl.set_modes(modes, active=torch.tensor([[True, False], [True, True]]))
    u = ctrl.command(torch.zeros(2, 2))
    assert u.shape == (2, 1)
    share = ctrl.mode_share
    assert float(share[0, 1]) == 0.0 and torch.allclose(share.sum(-1), torch.ones(2))


def test_a_mode_switched_off_in_place_gets_no_weight_from_the_next_call():
    modes = [Mode("a", to_target(1.0)), Mode("b", to_target(-1.0))]
    ctrl = M3P2I(double_integrator, modes, eta_bounds=(3.0, 6.0), seed=0, episodes=2, **COMMON)
    ctrl.command(torch.zeros(2, 2))
    assert bool((ctrl.mode_share > 0).all())
    ctrl.active[1, 0] = False  # (N, E): mode b of episode 0, edited in place
    ctrl.command(torch.zeros(2, 2))
    assert float(ctrl.mode_share[0, 1]) == 0.0 and float(ctrl.mode_share[1, 1]) > 0.0


def constant_cost(value):
    return lambda x, u: torch.full((x.shape[0],), value)


def only_first_sample(samples, horizon):
    """Finite cost for sample k = 0 of the (one) episode only: every other sample is infeasible."""

    def cost(x, u):
        rows = torch.arange(x.shape[0]) % samples
        return torch.where(rows == 0, 1.0, math.inf)

    return cost


@pytest.mark.parametrize(
    ("adaptation", "fused"), [("multiplicative", False), ("bisection", False), ("bisection", True)]
)
@pytest.mark.parametrize(
    "case",
    ["ties", "inf", "nan", "one_finite"],
)
def test_the_temperature_search_terminates_on_degenerate_costs(adaptation, fused, case):
    samples = COMMON["num_samples"]
    degenerate = {
        "ties": constant_cost(2.0),  # all K samples tied at the minimum: eta = K > eta_max for every beta
        "inf": constant_cost(math.inf),
        "nan": constant_cost(math.nan),
        "one_finite": only_first_sample(samples, COMMON["horizon"]),  # eta = 1 < eta_min for every beta
    }[case]
    modes = [Mode("degenerate", degenerate), Mode("good", to_target(1.0))]
    ctrl = M3P2I(double_integrator, modes, eta_bounds=(3.0, 6.0), adaptation=adaptation,
                 max_adaptation_iterations=50, seed=0, fused=fused, **COMMON)  # fmt: skip
    plan_before = ctrl.mode_view(ctrl.plan)[:, 0].clone()
    for _ in range(3):
        u = ctrl.command(torch.tensor([0.0, 0.0]))
    assert torch.isfinite(u).all()
    for beta in (ctrl.beta, ctrl.global_beta):
        assert torch.all(torch.isfinite(beta) & (beta > 0))
    share = ctrl.mode_share
    assert torch.allclose(share.sum(-1), torch.ones(1))
    if case in ("inf", "nan"):
        assert float(share[0, 0]) == 0.0
        assert torch.equal(ctrl.mode_view(ctrl.plan)[:, 0], plan_before)  # infeasible: previous plan kept
        assert not bool(ctrl.info["feasible"][0])
    if case == "one_finite":  # the only finite sample is the zero-noise one: the mean stays where it was
        assert torch.equal(ctrl.mode_view(ctrl.plan)[:, 0], plan_before)


def test_invalid_modes_are_rejected():
    with pytest.raises(ValueError, match="at least one"):
        M3P2I(double_integrator, [], **COMMON)
    with pytest.raises(ValueError, match="unique"):
        M3P2I(double_integrator, [Mode("a", to_target(1)), Mode("a", to_target(2))], **COMMON)
    with pytest.raises(ValueError, match="alpha_u"):
        M3P2I(double_integrator, [Mode("a", to_target(1))], alpha_u=0.0, **COMMON)
    with pytest.raises(ValueError, match="behaviours"):
        M3P2I(double_integrator, [Mode("a", to_target(1), behaviours={"suction": 1.0})], **COMMON)
    ctrl = M3P2I(double_integrator, [Mode("a", to_target(1))], episodes=2, **COMMON)
    with pytest.raises(ValueError, match="active"):
        ctrl.set_modes([Mode("a", to_target(1))], active=torch.ones(3, 1, dtype=torch.bool))
