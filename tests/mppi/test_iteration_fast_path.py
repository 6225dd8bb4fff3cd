"""The control-rate shortcuts of the MPPI iteration give the results of the plain computation: the finiteness test
of a rollout over its state buffer, and Halton-spline noise drawn in banks."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.mppi import HaltonSplineSampler
from aiflow.mppi.models import _covering_blocks, non_finite_worlds
from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush
from physics.protocol import Rollout


def _rollout(worlds: int = 6, horizon: int = 4) -> Rollout:
    planner = PlanarPush(worlds, randomisation=DEFAULT_RANDOMISATION, seed=0)
    planner.reset(TensorDict({"robot_pos": torch.tensor([-0.5, 0.0]), "robot_yaw": torch.zeros(1),
                              "object_pos": torch.zeros(2), "object_yaw": torch.zeros(1)}, batch_size=()))  # fmt: skip
    return planner.rollout(0.3 * torch.randn(worlds, horizon, 3, generator=torch.Generator().manual_seed(0)))


def test_a_simulators_state_entries_are_checked_as_their_one_buffer():
    rollout = _rollout()
    leaves = list(rollout.states.values()) + [rollout.contact_forces]
    blocks = _covering_blocks(leaves)
    assert len(blocks) == 2  # the (K, T, D) state rows and the contact forces
    assert blocks[0].shape == (6, 4, 12) and blocks[1] is rollout.contact_forces


@pytest.mark.parametrize("key", ["robot_pos", "robot_yaw", "object_vel"])
def test_a_non_finite_state_entry_still_marks_its_world(key):
    rollout = _rollout()
    assert non_finite_worlds(rollout) is None
    rollout.states[key][2, -1] = math.nan
    assert non_finite_worlds(rollout).tolist() == [False, False, True, False, False, False]


def test_entries_that_do_not_tile_their_buffer_are_checked_one_by_one():
    rows = torch.zeros(5, 3, 4)
    rows[1, 0, 3] = math.inf  # a column no entry exposes must not mark a world
    states = TensorDict({"a": rows[..., 0:2], "b": rows[..., 2:3]}, batch_size=(5, 3))
    rollout = Rollout(states, torch.zeros(5, 3, 1))
    assert len(_covering_blocks(list(states.values()))) == 2
    assert non_finite_worlds(rollout) is None


def test_halton_noise_drawn_in_banks_is_the_noise_drawn_call_by_call():
    banked = HaltonSplineSampler(3, torch.tensor([0.4, 0.4, 0.8]), horizon=8, num_knots=4, bank=5)
    single = HaltonSplineSampler(3, torch.tensor([0.4, 0.4, 0.8]), horizon=8, num_knots=4, bank=1)
    first, second = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    for _ in range(12):  # across two refills and a partial bank
        assert torch.allclose(banked(2, 250, 8, generator=first), single(2, 250, 8, generator=second), atol=1e-6)


def test_halton_noise_drawn_in_banks_keeps_zero_mean_and_the_covariance_at_every_step():
    sigma = torch.tensor([[0.25, 0.1], [0.1, 0.5]])
    sampler = HaltonSplineSampler(2, sigma, horizon=8, num_knots=4, bank=8)
    generator = torch.Generator().manual_seed(0)
    noise = torch.cat([sampler(1, 2000, 8, generator=generator) for _ in range(8)], dim=1)[0]  # (16000, T, m)
    assert float(noise.mean(dim=0).abs().max()) < 0.02
    for t in range(8):
        covariance = torch.cov(noise[:, t].T.double())
        assert torch.allclose(covariance, sigma.double(), atol=0.02), t


def test_a_new_noise_sigma_or_shape_is_used_by_the_next_draw_despite_the_bank():
    sampler = HaltonSplineSampler(1, 1.0, horizon=6, num_knots=3, bank=16)
    generator = torch.Generator().manual_seed(0)
    before = sampler(1, 4000, 6, generator=generator)
    sampler.set_noise_sigma(0.1)
    after = sampler(1, 4000, 6, generator=generator)
    assert 0.08 < float(after.std()) < 0.12 < 0.8 < float(before.std())
    assert sampler(2, 300, 6, generator=generator).shape == (2, 300, 6, 1)


def test_a_sampler_moved_to_another_dtype_draws_anew_in_that_dtype():
    sampler = HaltonSplineSampler(2, 0.5, horizon=6, num_knots=3, bank=16)
    assert sampler(1, 10, 6).dtype == torch.float32
    assert sampler.double()(1, 10, 6).dtype == torch.float64
