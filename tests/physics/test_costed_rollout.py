"""The planar-push rollout that scores its own steps (:func:`physics.planar_push.costed_rollout_kernel`) writes the
states and contact forces of the plain rollout to the bit, and the cost of every step from the signature's
arguments (world index, step, poses, velocities, contact forces, input), also when launched in chunks of worlds."""

from __future__ import annotations

import pytest
import torch
import warp as wp
from tensordict import TensorDict

from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush
from physics.point_robot import PointRobot

WORLDS, HORIZON = 24, 5


@wp.struct
class _Probe:
    scale: wp.array(dtype=float)
    offset: float


@wp.func
def _probe_cost(
    p: _Probe,
    world: int,
    t: int,
    robot: wp.vec3,
    robot_vel: wp.vec3,
    obj: wp.vec3,
    object_vel: wp.vec3,
    contact: wp.vec2,
    control: wp.vec3,
) -> float:
    """A cost that reads every argument: each enters with its own weight."""
    return (
        p.scale[0] * (robot[0] + 2.0 * robot[2] + 3.0 * robot_vel[1] + 5.0 * obj[1] + 7.0 * object_vel[2])
        + 11.0 * contact[1]
        + 13.0 * control[0]
        + 100.0 * float(world)
        + 1000.0 * float(t)
        + p.offset
    )


def _simulator() -> PlanarPush:
    walls = [[0.0, 0.24, 0.0, 2.0, 0.05], [0.0, -0.6, 0.0, 2.0, 0.05]]  # the object touches the first
    sim = PlanarPush(WORLDS, boxes=walls, circles=[[0.4, 0.3, 0.1]], randomisation=DEFAULT_RANDOMISATION, seed=1)
    sim.reset(TensorDict({"robot_pos": torch.tensor([-0.45, 0.0]), "robot_yaw": torch.zeros(1),
                          "object_pos": torch.zeros(2), "object_yaw": torch.zeros(1)}, batch_size=()))  # fmt: skip
    return sim


def _buffers(sim: PlanarPush):
    states = torch.empty(WORLDS, HORIZON, sim.state_dim)
    contacts = torch.empty(WORLDS, HORIZON, sim.num_contact_groups)
    return states, contacts, torch.empty(WORLDS, HORIZON)


def _controls() -> torch.Tensor:
    return torch.randn(WORLDS, HORIZON, 3, generator=torch.Generator().manual_seed(3)) * 1.5


def _probe(scale: torch.Tensor, offset: float) -> _Probe:
    probe = _Probe()
    probe.scale = wp.from_torch(scale)
    probe.offset = offset
    return probe


def _expected(states: torch.Tensor, contacts: torch.Tensor, controls: torch.Tensor, scale: float, offset: float):
    """The probe cost from the rollout's rows (float64, to compare within float32 rounding)."""
    s, f, u = states.double(), contacts.double(), controls.double()
    world = torch.arange(WORLDS, dtype=torch.float64)[:, None]
    step = torch.arange(HORIZON, dtype=torch.float64)[None]
    body = s[..., 0] + 2 * s[..., 2] + 3 * s[..., 4] + 5 * s[..., 7] + 7 * s[..., 11]
    return scale * body + 11 * f[..., 1] + 13 * u[..., 0] + 100 * world + 1000 * step + offset


def test_the_scored_rollout_writes_the_plain_rollouts_states_and_the_cost_of_every_step():
    sim = _simulator()
    controls = _controls()
    states, contacts, costs = _buffers(sim)
    plain_states, plain_contacts, _ = _buffers(sim)
    sim.rollout_into(controls, plain_states, plain_contacts)
    scale = torch.tensor([0.5])
    sim.rollout_costed_into(_probe_cost, _probe(scale, 0.25), controls, states, contacts, costs)
    assert torch.equal(states, plain_states) and torch.equal(contacts, plain_contacts)
    assert bool(contacts[..., 1].abs().sum() > 0)  # the object met a wall: the contact argument is exercised
    torch.testing.assert_close(costs.double(), _expected(states, contacts, controls, 0.5, 0.25), rtol=1e-6,
                               atol=1e-3)  # fmt: skip


def test_chunks_of_worlds_give_the_costs_of_one_launch_with_each_worlds_own_index():
    sim = _simulator()
    controls = _controls()
    states, contacts, costs = _buffers(sim)
    probe = _probe(torch.tensor([1.0]), 0.0)
    sim.rollout_costed_into(_probe_cost, probe, controls, states, contacts, costs)
    chunked = _buffers(sim)
    for worlds in (slice(0, 7), slice(7, WORLDS)):
        kernel, dim, inputs = sim.costed_rollout_launch(_probe_cost, probe, controls, *chunked, worlds)
        wp.launch(kernel, dim=dim, inputs=inputs, device=sim.device)
    for whole, parts in zip((states, contacts, costs), chunked, strict=True):
        assert torch.equal(whole, parts)


def test_a_parameter_array_edited_in_place_is_read_by_the_next_launch():
    sim = _simulator()
    controls = _controls()
    scale = torch.tensor([1.0])
    probe = _probe(scale, 0.0)
    first, second = _buffers(sim), _buffers(sim)
    sim.rollout_costed_into(_probe_cost, probe, controls, *first)
    scale.fill_(2.0)
    sim.rollout_costed_into(_probe_cost, probe, controls, *second)
    torch.testing.assert_close(second[2].double(), _expected(second[0], second[1], controls, 2.0, 0.0), rtol=1e-6,
                               atol=1e-3)  # fmt: skip
    assert not torch.equal(first[2], second[2])


def test_bad_buffers_and_a_simulator_without_the_kernel_are_refused():
    sim = _simulator()
    states, contacts, costs = _buffers(sim)
    with pytest.raises(ValueError, match="costs"):
        sim.rollout_costed_into(_probe_cost, _probe(torch.ones(1), 0.0), _controls(), states, contacts, costs[:, :2])
    with pytest.raises(ValueError, match="parameters"):
        sim.rollout_costed_into(_probe_cost, 1.0, _controls(), states, contacts, costs)
    point = PointRobot(WORLDS)
    point_states = torch.empty(WORLDS, HORIZON, point.state_dim)
    point_contacts = torch.empty(WORLDS, HORIZON, point.num_contact_groups)
    with pytest.raises(ValueError, match="offers no rollout with step costs"):
        point.rollout_costed_into(_probe_cost, _probe(torch.ones(1), 0.0), torch.zeros(WORLDS, HORIZON,
                                  point.control_dim), point_states, point_contacts, costs)  # fmt: skip


@wp.kernel(enable_backward=False)
def _fill_inputs(source: wp.array3d(dtype=float), gain: float, first_world: int, controls: wp.array3d(dtype=float)):
    """Thread i writes the inputs of world ``first_world + i`` (a prologue over one chunk of worlds)."""
    w = first_world + wp.tid()
    for t in range(controls.shape[1]):
        for d in range(controls.shape[2]):
            controls[w, t, d] = gain * source[w, t, d]


def test_a_threaded_round_runs_its_prologue_over_each_threads_chunk_before_that_chunks_rollout():
    sim = _simulator()
    sim.set_threads(2)
    try:
        source = _controls()
        controls = torch.full_like(source, float("nan"))  # what the prologue does not write stays NaN
        states, contacts, costs = _buffers(sim)
        probe = _probe(torch.tensor([1.0]), 0.0)
        prologue = (_fill_inputs, [wp.from_torch(source), 0.5, 0, wp.from_torch(controls)], 2)
        run, keep = sim.scored_rollout_round(_probe_cost, probe, controls, states, contacts, costs, prologue=prologue)
        one = _simulator()
        expected = _buffers(one)
        one.rollout_costed_into(_probe_cost, probe, 0.5 * source, *expected)
        for call in range(20):  # past a balance period (16 rounds): the chunks may move
            controls.fill_(float("nan"))
            states.zero_()
            run()
            assert torch.equal(controls, 0.5 * source), call
            for got, want in zip((states, contacts, costs), expected, strict=True):
                assert torch.equal(got, want), call
    finally:
        sim.set_threads(1)
