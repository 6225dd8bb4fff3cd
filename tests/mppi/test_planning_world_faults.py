"""A planning world whose state becomes NaN or explodes: its sample gets an infinite cost (weight zero), the next
rollout starts that world from the observed state again, and the command stays finite and within its bounds, so
the nominal world never takes a non-finite input."""

from __future__ import annotations

import math

import torch

from aiflow.mppi import MPPI
from physics.newton import NewtonWorlds
from tasks._newton_arm import arm_push_cost
from tasks.arm_push import PLANNER_SCENE, TIP_START, start_state

SAMPLES, HORIZON = 8, 4


def _planner_and_state():
    from physics.newton.kinematics import ArmKinematics

    planner = NewtonWorlds(SAMPLES, PLANNER_SCENE)
    q = ArmKinematics(PLANNER_SCENE.robot).solve(torch.tensor([TIP_START]))[0]
    return planner, start_state(PLANNER_SCENE.obj, 1, q)[0]


def _controller(planner: NewtonWorlds) -> MPPI:
    cost = arm_push_cost(torch.tensor([0.6, 0.1, 0.0]), 0.04)
    return MPPI(
        planner, cost, control_dim=7, num_samples=SAMPLES, horizon=HORIZON, noise_sigma=torch.full((7,), 0.5),
        u_min=-1.0, u_max=1.0, seed=0, record=False,
    )  # fmt: skip


def test_a_nan_in_the_working_state_is_gone_at_the_next_rollout():
    planner, state = _planner_and_state()
    planner.reset(state)
    controls = 0.3 * torch.randn(SAMPLES, HORIZON, 7, generator=torch.Generator().manual_seed(0))
    clean = planner.rollout(controls)
    import warp as wp

    for working in planner.states:  # an XPBD blow-up leaves NaN poses and velocities behind
        wp.to_torch(working.body_q)[2].fill_(math.nan)
        wp.to_torch(working.body_qd)[2].fill_(math.inf)
    again = planner.rollout(controls)
    for key in clean.states.keys():
        assert torch.equal(clean.states[key], again.states[key]), key
    assert torch.equal(clean.contact_forces, again.contact_forces)


def test_exploded_or_nan_samples_get_infinite_cost_and_the_command_stays_finite_and_bounded():
    planner, state = _planner_and_state()
    controller = _controller(planner)
    clean_rollout = planner.rollout
    broken = {"calls": 0}

    def rollout(controls):
        out = clean_rollout(controls)
        broken["calls"] += 1
        out.states["object_pos"][1, -1] = math.nan  # world 1 blew up
        out.states["object_pos"][3] = 1e30  # world 3 exploded (finite, absurd)
        out.states["q"][5, 2:] = math.inf
        return out

    planner.rollout = rollout
    for _ in range(3):
        command = controller.command(state)
        assert bool(torch.isfinite(command).all()) and float(command.abs().max()) <= 1.0
        costs = controller.info["costs"]
        assert not bool(torch.isfinite(costs[..., 1]).any()) and not bool(torch.isfinite(costs[..., 5]).any())
        assert float(controller.info["feasible"].float().min()) == 1.0  # the other samples carry the update
    assert broken["calls"] == 3
    planner.rollout = clean_rollout
    planner.reset(state)
    assert bool(torch.isfinite(planner.rollout(controller.plan[0].expand(SAMPLES, -1, -1).contiguous())
                               .states["object_pos"]).all())  # fmt: skip


def test_every_sample_non_finite_keeps_the_previous_plan():
    planner, state = _planner_and_state()
    controller = _controller(planner)
    controller.command(state)
    clean_rollout = planner.rollout

    def rollout(controls):
        out = clean_rollout(controls)
        out.states["object_pos"].fill_(math.nan)
        return out

    planner.rollout = rollout
    command = controller.command(state)
    assert bool(torch.isfinite(command).all()) and float(command.abs().max()) <= 1.0
    assert not bool(controller.info["feasible"].any())


class _WithCostToGo(torch.nn.Module):
    """The arm-push cost plus a terminal cost-to-go that reads the last state (NaN where the world broke)."""

    def __init__(self):
        super().__init__()
        self.inner = arm_push_cost(torch.tensor([0.6, 0.1, 0.0]), 0.04)

    def forward(self, rollout, controls):
        return self.inner(rollout, controls)

    def terminal(self, rollout):
        return rollout.states["object_pos"][..., -1, :].norm(dim=-1)


def test_a_broken_worlds_cost_with_a_terminal_cost_to_go_is_plus_infinity_not_nan():
    planner, state = _planner_and_state()
    controller = MPPI(
        planner, _WithCostToGo(), control_dim=7, num_samples=SAMPLES, horizon=HORIZON,
        noise_sigma=torch.full((7,), 0.5), u_min=-1.0, u_max=1.0, seed=0, record=False,
    )  # fmt: skip
    clean_rollout = planner.rollout

    def rollout(controls):
        out = clean_rollout(controls)
        out.states["object_pos"][1, -1] = math.nan  # world 1 blew up at the last step: its cost-to-go reads NaN
        return out

    planner.rollout = rollout
    command = controller.command(state)
    costs = controller.info["costs"]
    assert float(costs[..., 1].max()) == math.inf and float(costs[..., 1].min()) == math.inf  # not NaN
    assert bool(torch.isfinite(costs[..., [0, 2, 3]]).all()) and bool(torch.isfinite(command).all())
