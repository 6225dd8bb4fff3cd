import numpy as np
import physics_reference as ref
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from physics.point_robot import DEFAULT_RANDOMISATION, PointRobot

CIRCLES = [[1.0, 0.0, 0.3], [-0.6, 0.8, 0.25]]
BOXES = [[0.0, -1.0, 0.4, 0.5, 0.2], [-1.2, -0.3, -0.3, 0.2, 0.4]]
CONSTANTS = dict(dt=0.05, substeps=4, max_speed=1.5, max_accel=5.0, time_constant=0.1, stiffness=1000.0, damping=20.0)


def origin(pos=(0.0, 0.0), vel=(0.0, 0.0)):
    return TensorDict({"robot_pos": torch.tensor(pos), "robot_vel": torch.tensor(vel)}, batch_size=())


def spoke_controls(k, horizon, speed=1.2):
    """World i commands a constant velocity at angle 2 pi i / k (so some worlds hit obstacles)."""
    angle = torch.arange(k) * 2 * torch.pi / k
    u = torch.stack([torch.cos(angle), torch.sin(angle)], -1) * speed
    return u[:, None, :].expand(k, horizon, 2).contiguous()


def run_reference(sim, controls):
    return ref.point_robot(
        sim._initial.numpy(),
        controls.numpy(),
        sim.world_params.numpy().astype(np.float64),
        sim.circles.numpy(),
        sim.boxes.numpy(),
        **CONSTANTS,
    )


def test_rollout_matches_reference_in_free_space():
    sim = PointRobot(16, **CONSTANTS)
    sim.reset(origin(vel=(0.3, -0.2)))
    controls = torch.randn(16, 12, 2, generator=torch.Generator().manual_seed(1)) * 2.0
    out = sim.rollout(controls)
    states, contacts = run_reference(sim, controls)
    got = torch.cat([out.states["robot_pos"], out.states["robot_vel"]], -1).numpy()
    np.testing.assert_allclose(got, states, atol=2e-5)
    assert np.all(contacts == 0) and torch.all(out.contact_forces == 0)


def test_rollout_matches_reference_with_contact():
    sim = PointRobot(32, CIRCLES, BOXES, randomisation=DEFAULT_RANDOMISATION, seed=3, **CONSTANTS)
    sim.reset(origin())
    controls = spoke_controls(32, 30)
    out = sim.rollout(controls)
    states, contacts = run_reference(sim, controls)
    assert (contacts > 1.0).any(axis=(1, 2)).sum() >= 6  # several worlds really are in contact
    got = torch.cat([out.states["robot_pos"], out.states["robot_vel"]], -1).numpy()
    np.testing.assert_allclose(got, states, atol=2e-4)
    np.testing.assert_allclose(out.contact_forces.numpy(), contacts, atol=2e-2, rtol=1e-3)


def test_reset_broadcasts_one_state_to_every_world():
    sim = PointRobot(8, CIRCLES, BOXES)
    sim.reset(origin((0.5, 0.4), (0.1, 0.2)))
    assert torch.equal(sim.state["robot_pos"], torch.tensor([[0.5, 0.4]]).expand(8, 2))
    out = sim.rollout(torch.ones(1, 5, 2).expand(8, 5, 2))
    assert torch.equal(out.states["robot_pos"], out.states["robot_pos"][:1].expand(8, 5, 2))


def test_reset_rejects_missing_position():
    with pytest.raises(ValueError, match="robot_pos"):
        PointRobot(2).reset(TensorDict({"robot_vel": torch.zeros(2)}, batch_size=()))


def test_contact_forces_are_zero_in_free_space():
    sim = PointRobot(8, CIRCLES, BOXES)
    sim.reset(origin((3.0, 3.0)))
    out = sim.rollout(spoke_controls(8, 10, speed=0.5))
    assert torch.all(out.contact_forces == 0)


def test_contact_forces_are_positive_on_contact():
    sim = PointRobot(1, circles=[[1.0, 0.0, 0.3]])
    sim.reset(origin((0.45, 0.0)))  # 5 cm from the surface, driving into it
    out = sim.rollout(torch.tensor([[[1.0, 0.0]]]).expand(1, 20, 2))
    assert out.contact_forces[0, -1, 0] > 1.0
    assert out.states["robot_pos"][0, -1, 0] < 0.5 + 0.02  # penetration stays small


def test_rollout_rejects_nan_controls():
    sim = PointRobot(2)
    controls = torch.zeros(2, 4, 2)
    controls[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        sim.rollout(controls)


def test_rollout_rejects_wrong_control_shape():
    with pytest.raises(ValueError, match="controls: expected shape"):
        PointRobot(2).rollout(torch.zeros(3, 4, 2))


def test_obstacles_with_wrong_shape_are_rejected():
    with pytest.raises(ValueError, match="circles"):
        PointRobot(1, circles=[[0.0, 0.0]])


def test_step_advances_the_nominal_real_world():
    planner = PointRobot(16, CIRCLES, BOXES, randomisation=DEFAULT_RANDOMISATION)
    real = planner.clone()
    assert real.num_worlds == 1 and torch.equal(real.world_params, real.nominal[None])
    real.reset(origin())
    first, _ = real.step(torch.tensor([1.0, 0.0]))
    second, _ = real.step(torch.tensor([1.0, 0.0]))
    assert first.batch_size == torch.Size([]) and second["robot_pos"][0] > first["robot_pos"][0] > 0
    rolled = PointRobot(1, CIRCLES, BOXES)
    rolled.reset(origin())
    expected = rolled.rollout(torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])).states["robot_pos"][0, 1]
    torch.testing.assert_close(second["robot_pos"], expected)


def test_differentiable_rollout_matches_fused_rollout():
    sim = PointRobot(16, CIRCLES, BOXES, randomisation=DEFAULT_RANDOMISATION)
    sim.reset(origin())
    controls = spoke_controls(16, 12)
    fused = sim.rollout(controls)
    taped = sim.rollout_differentiable(controls)
    torch.testing.assert_close(taped.states["robot_pos"], fused.states["robot_pos"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(taped.contact_forces, fused.contact_forces, atol=1e-3, rtol=1e-4)


def test_tape_gradient_matches_finite_differences():
    # One robot sliding along a circle with friction: contact all along, away from stick/slip and
    # acceleration-limit switches (FD must not straddle a kink).
    sim = PointRobot(1, circles=[[0.0, 0.0, 0.3]], obstacle_friction=0.3, stiffness=500.0)
    sim.reset(origin((0.49, 0.0), (0.0, 0.3)))
    controls = torch.tensor([[[-0.4, 0.8], [-0.5, 0.7], [-0.6, 0.6]]], dtype=torch.float64)
    params = sim.world_params.clone().double()

    def cost(u, theta):
        out = sim.rollout_differentiable(u.float(), theta.float())
        return (out.states["robot_pos"] ** 2).sum() + 0.01 * out.contact_forces.sum()

    u = controls.clone().requires_grad_(True)
    theta = params.clone().requires_grad_(True)
    cost(u, theta).backward()
    assert sim.rollout(controls.float()).contact_forces.min() > 0.5
    eps = 1e-3
    for tensor, grad in ((controls, u.grad), (params, theta.grad)):
        numeric = torch.zeros_like(tensor)
        for i in range(tensor.numel()):
            plus, minus = tensor.clone(), tensor.clone()
            plus.view(-1)[i] += eps
            minus.view(-1)[i] -= eps
            if tensor is controls:
                numeric.view(-1)[i] = (cost(plus, params) - cost(minus, params)) / (2 * eps)
            else:
                numeric.view(-1)[i] = (cost(controls, plus) - cost(controls, minus)) / (2 * eps)
        torch.testing.assert_close(grad, numeric, atol=2e-3, rtol=3e-2)


def test_simulators_are_importable_from_the_package():
    import physics

    assert physics.PointRobot is PointRobot and physics.PlanarPush.__name__ == "PlanarPush"


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_random_controls_never_push_the_robot_deeper_than_its_impact_energy_allows(seed):
    sim = PointRobot(32, CIRCLES, BOXES, randomisation=DEFAULT_RANDOMISATION, seed=seed, **CONSTANTS)
    sim.reset(origin())
    controls = torch.randn(32, 40, 2, generator=torch.Generator().manual_seed(seed)) * 3.0
    p = sim.rollout(controls).states["robot_pos"].numpy().reshape(-1, 2).astype(np.float64)
    radius = np.repeat(sim.params["robot_radius"].numpy(), 40)
    # Spring energy k d^2 / 2 cannot exceed the impact energy m v_max^2 / 2, plus the static push m a_max / k.
    mass = 1.3 * 1.0
    bound = CONSTANTS["max_speed"] * np.sqrt(mass / CONSTANTS["stiffness"])
    bound += mass * CONSTANTS["max_accel"] / CONSTANTS["stiffness"]
    for c in CIRCLES:
        depth, _ = ref.circle_contact(p, radius, np.array(c[:2]), c[2])
        assert depth.max() < bound
    for b in BOXES:
        depth, _ = ref.box_contact(p, radius, np.array(b[:2]), b[2], np.array(b[3:5]))
        assert depth.max() < bound


def test_replayed_launch_takes_each_call_its_own_controls_and_horizon():
    sim = PointRobot(4, CIRCLES, BOXES)
    sim.reset(origin())
    first = spoke_controls(4, 7)
    second = -spoke_controls(4, 3)
    sim.rollout(first)
    replayed = sim.rollout(second)
    fresh = PointRobot(4, CIRCLES, BOXES)
    fresh.reset(origin())
    expected = fresh.rollout(second)
    assert replayed.states.batch_size == torch.Size([4, 3])
    assert torch.equal(replayed.states["robot_pos"], expected.states["robot_pos"])
    assert torch.equal(replayed.contact_forces, expected.contact_forces)
