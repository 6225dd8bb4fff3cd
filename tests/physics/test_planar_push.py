import numpy as np
import physics_reference as ref
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from physics.diffdrive import DiffDrivePush
from physics.planar_push import DEFAULT_RANDOMISATION, PlanarPush

WALLS = [[0.0, 0.75, 0.0, 2.5, 0.05], [0.0, -0.75, 0.0, 2.5, 0.05]]
OBSTACLES = [[1.1, 0.0, 0.3, 0.15, 0.25]]
CIRCLES = [[0.3, -0.55, 0.12]]
CONSTANTS = dict(dt=0.04, substeps=4, max_speed=1.0, max_yaw_rate=2.0, max_accel=3.0, max_yaw_accel=6.0,
                 time_constant=0.1, lateral_time_constant=0.02, stiffness=4000.0, damping=40.0)  # fmt: skip


def start(robot=(-0.5, 0.0), robot_yaw=0.0, obj=(0.0, 0.0), obj_yaw=0.0, obj_vel=(0.0, 0.0, 0.0)):
    return TensorDict(
        {"robot_pos": torch.tensor(robot), "robot_yaw": torch.tensor([robot_yaw]),
         "object_pos": torch.tensor(obj), "object_yaw": torch.tensor([obj_yaw]),
         "object_vel": torch.tensor(obj_vel)},
        batch_size=(),
    )  # fmt: skip


def fan_controls(k, horizon, dim=3, speed=0.8):
    """World i drives at an angle in [-57, 57] deg with a small yaw rate (to the object, walls, obstacles)."""
    angle = torch.linspace(-1.0, 1.0, k)
    if dim == 2:
        u = torch.stack([torch.full((k,), speed), angle], -1)
    else:
        u = torch.stack([torch.cos(angle) * speed, torch.sin(angle) * speed, 0.5 * angle], -1)
    return u[:, None, :].expand(k, horizon, dim).contiguous()


def stacked(states):
    return torch.cat([states[name] for name, _ in PlanarPush.state_layout], -1).numpy()


POSE_COLUMNS = [0, 1, 2, 6, 7, 8]
VELOCITY_COLUMNS = [3, 4, 5, 9, 10, 11]


def compare(sim, controls, shape, drive, atol=5e-4, velocity_atol=5e-4):
    out = sim.rollout(controls)
    expected, contacts = ref.planar_push(
        sim._initial.numpy(), controls.numpy(), sim.world_params.numpy(), sim.circles.numpy(),
        sim.boxes.numpy(), shape=shape, drive=drive, **CONSTANTS,
    )  # fmt: skip
    got = stacked(out.states)
    np.testing.assert_allclose(got[..., POSE_COLUMNS], expected[..., POSE_COLUMNS], atol=atol)
    velocity, expected_velocity = got[..., VELOCITY_COLUMNS], expected[..., VELOCITY_COLUMNS]
    np.testing.assert_allclose(velocity, expected_velocity, atol=velocity_atol)
    np.testing.assert_allclose(out.contact_forces.numpy(), contacts, atol=0.05, rtol=1e-3)
    return out, contacts


def test_free_motion_matches_reference():
    sim = PlanarPush(8, "box", **CONSTANTS)
    sim.reset(start(robot=(-1.5, 0.0), obj_vel=(0.6, -0.3, 2.0)))  # object slides and spins to rest
    out, contacts = compare(sim, fan_controls(8, 20) * torch.tensor([-1.0, 1.0, 1.0]), "box", "world")
    assert np.all(contacts == 0)
    assert out.states["object_vel"][:, -1].abs().max() < 1e-6  # ground friction stopped it


@pytest.mark.parametrize("shape", ["box", "sphere"])
def test_pushing_matches_reference_with_obstacle_contact(shape):
    sim = PlanarPush(24, shape, CIRCLES, WALLS + OBSTACLES, randomisation=DEFAULT_RANDOMISATION, seed=2,
                     **CONSTANTS)  # fmt: skip
    sim.reset(start(robot=(0.1, 0.3), obj=(0.55, 0.35), obj_yaw=0.2))
    # Through many stick/slip and box-box contacts the velocities are sensitive: perturbing the float64
    # reference's initial state by 1e-6 moves them by up to 1e-2, so float32 rounding is allowed as much.
    out, contacts = compare(sim, fan_controls(24, 25), shape, "world", atol=1e-3, velocity_atol=2e-2)
    assert (contacts[..., 1] > 1.0).any(axis=1).sum() >= 10  # objects hit walls or obstacles
    assert (contacts[..., 0] > 1.0).any(axis=1).sum() >= 10  # and so do robots


def test_body_frame_command_matches_reference():
    sim = PlanarPush(12, "box", CIRCLES, WALLS, frame="body", **CONSTANTS)
    sim.reset(start(robot_yaw=0.4))
    compare(sim, fan_controls(12, 20), "box", "body")


def test_differential_drive_matches_reference():
    sim = DiffDrivePush(12, "box", CIRCLES, WALLS + OBSTACLES, randomisation=DEFAULT_RANDOMISATION,
                        **CONSTANTS)  # fmt: skip
    sim.reset(start(robot_yaw=0.1))
    compare(sim, fan_controls(12, 25, dim=2), "box", "differential")


def test_differential_drive_does_not_slide_sideways():
    sim = DiffDrivePush(4, "box", **CONSTANTS)
    sim.reset(start(robot=(-2.0, 0.0), robot_yaw=0.7))
    out = sim.rollout(fan_controls(4, 30, dim=2))
    yaw = out.states["robot_yaw"][..., 0]
    vel = out.states["robot_vel"]
    lateral = -torch.sin(yaw) * vel[..., 0] + torch.cos(yaw) * vel[..., 1]
    assert lateral.abs().max() < 0.05 * vel[..., :2].norm(dim=-1).max()


def test_robot_object_contact_is_not_reported_as_obstacle_force():
    sim = PlanarPush(1, "box", **CONSTANTS)
    sim.reset(start(robot=(-0.45, 0.0)))
    out = sim.rollout(torch.tensor([[[0.5, 0.0, 0.0]]]).expand(1, 30, 3))
    assert out.states["object_pos"][0, -1, 0] > 0.2  # the box was pushed
    assert torch.all(out.contact_forces == 0)


def test_object_pushed_into_wall_reports_obstacle_force_on_object():
    sim = PlanarPush(1, "box", boxes=[[0.5, 0.0, 0.0, 0.05, 1.0]], **CONSTANTS)
    sim.reset(start(robot=(-0.45, 0.0)))
    out = sim.rollout(torch.tensor([[[0.5, 0.0, 0.0]]]).expand(1, 40, 3))
    assert out.contact_forces[0, -1, 1] > 1.0 and out.contact_forces[0, -1, 0] == 0
    # held by the wall: the robot squeezes the 1 kg box with up to m_R a_max = 60 N against two corner
    # contacts softened to ~2000 N/m each by the stability caps, so about 1.5 cm of penetration
    assert out.states["object_pos"][0, -1, 0] < 0.25 + 0.025


def test_robot_driving_into_obstacle_reports_obstacle_force_on_robot():
    sim = PlanarPush(1, "sphere", circles=[[0.0, 1.0, 0.2]], **CONSTANTS)
    sim.reset(start(robot=(0.0, 0.4), obj=(2.0, 0.0)))
    out = sim.rollout(torch.tensor([[[0.0, 0.5, 0.0]]]).expand(1, 40, 3))
    assert out.contact_forces[0, -1, 0] > 1.0 and out.contact_forces[0, -1, 1] == 0


def test_reset_broadcasts_one_state_to_every_world():
    sim = PlanarPush(6, "box", CIRCLES, WALLS)
    sim.reset(start(obj_yaw=0.3))
    assert torch.equal(sim.state["object_yaw"], torch.full((6, 1), 0.3))
    out = sim.rollout(fan_controls(1, 10).expand(6, 10, 3))
    assert torch.equal(out.states["object_pos"], out.states["object_pos"][:1].expand(6, 10, 2))


def test_rollout_rejects_nan_controls():
    controls = torch.zeros(3, 4, 3)
    controls[2, 0, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        PlanarPush(3).rollout(controls)


def test_diffdrive_rejects_three_dimensional_controls():
    with pytest.raises(ValueError, match="m=2"):
        DiffDrivePush(2).rollout(torch.zeros(2, 4, 3))


def test_unknown_object_shape_is_rejected():
    with pytest.raises(ValueError, match="object_shape"):
        PlanarPush(1, "cylinder")


def test_differentiable_rollout_matches_fused_rollout():
    sim = PlanarPush(8, "box", CIRCLES, WALLS + OBSTACLES, randomisation=DEFAULT_RANDOMISATION, **CONSTANTS)
    sim.reset(start())
    controls = fan_controls(8, 15)
    fused, taped = sim.rollout(controls), sim.rollout_differentiable(controls)
    np.testing.assert_allclose(stacked(taped.states), stacked(fused.states), atol=1e-4)
    torch.testing.assert_close(taped.contact_forces, fused.contact_forces, atol=1e-2, rtol=1e-3)


def test_tape_gradient_of_push_cost_matches_finite_differences():
    # The robot starts 5 mm deep in the box and keeps pushing, so the gradient flows through contact; eps is
    # small enough not to straddle the contact on/off switch.
    sim = PlanarPush(1, "box", ground_friction=0.4, **CONSTANTS)
    sim.reset(start(robot=(-0.445, 0.05), obj_vel=(0.3, 0.0, 0.0)))
    controls = torch.tensor([[[0.55, 0.05, 0.1], [0.6, 0.1, 0.2], [0.65, 0.0, 0.1]]], dtype=torch.float64)
    params = sim.world_params.clone().double()

    def cost(u, theta):
        out = sim.rollout_differentiable(u.float(), theta.float())
        goal = torch.tensor([0.3, 0.2])
        return ((out.states["object_pos"] - goal) ** 2).sum() + (out.states["object_yaw"] ** 2).sum()

    u, theta = controls.clone().requires_grad_(True), params.clone().requires_grad_(True)
    cost(u, theta).backward()
    eps = 1e-4
    for tensor, grad, columns in ((controls, u.grad, range(9)), (params, theta.grad, (2, 3, 4, 5, 6))):
        for i in columns:
            plus, minus = tensor.clone(), tensor.clone()
            plus.view(-1)[i] += eps
            minus.view(-1)[i] -= eps
            args = ((plus, params), (minus, params)) if tensor is controls else ((controls, plus), (controls, minus))
            numeric = (cost(*args[0]) - cost(*args[1])) / (2 * eps)
            assert abs(grad.view(-1)[i] - numeric) <= 2e-3 + 5e-2 * abs(numeric), (
                i,
                grad.view(-1)[i],
                numeric,
            )


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shape=st.sampled_from(["box", "sphere"]))
def test_random_controls_keep_the_state_finite_and_penetration_shallow(seed, shape):
    sim = PlanarPush(16, shape, CIRCLES, WALLS + OBSTACLES, randomisation=DEFAULT_RANDOMISATION, seed=seed)
    sim.reset(start())
    controls = torch.randn(16, 40, 3, generator=torch.Generator().manual_seed(seed)) * 1.5
    out = sim.rollout(controls)
    assert all(torch.isfinite(out.states[name]).all() for name, _ in PlanarPush.state_layout)
    # the walls at |y| = 0.75 - 0.05 keep the object centre inside the corridor (penetration < 2 cm)
    size = sim.params["object_size_x"][:, None] if shape == "sphere" else 0.0
    assert (out.states["object_pos"][..., 1].abs() - size).max() < 0.7 + 0.02


def test_time_constant_shorter_than_the_substep_is_rejected():
    with pytest.raises(ValueError, match="lateral_time_constant"):
        DiffDrivePush(1, dt=0.04, substeps=2, lateral_time_constant=0.01)


@pytest.mark.parametrize("shape", ["box", "sphere"])
def test_sliding_object_stops_where_coulomb_friction_says(shape):
    # v0 = 0.8 m/s, mu = 0.3: stops after v0 / (mu g) = 0.272 s having slid v0^2 / (2 mu g) = 0.1087 m
    sim = PlanarPush(1, shape, ground_friction=0.3, **CONSTANTS)
    sim.reset(start(robot=(-3.0, 0.0), obj_vel=(0.8, 0.0, 0.0)))
    out = sim.rollout(torch.zeros(1, 20, 3))
    mu_g = 0.3 * 9.81
    assert abs(out.states["object_pos"][0, -1, 0].item() - 0.8**2 / (2 * mu_g)) < 0.8 * 0.01  # one sub-step
    speed = out.states["object_vel"][0, :, 0]
    stop_step = int(torch.nonzero(speed == 0)[0])  # first control step (of 40 ms) at rest
    assert abs((stop_step + 1) * 0.04 - 0.8 / mu_g) <= 0.04


def test_spinning_box_stops_where_torsional_friction_says():
    # omega0 = 3 rad/s, radius of gyration rho = sqrt((0.2^2 + 0.2^2) / 3): stops after omega0 rho / (mu g)
    sim = PlanarPush(1, "box", ground_friction=0.3, **CONSTANTS)
    sim.reset(start(robot=(-3.0, 0.0), obj_vel=(0.0, 0.0, 3.0)))
    out = sim.rollout(torch.zeros(1, 20, 3))
    rho = (0.08 / 3) ** 0.5
    expected_angle = 3.0**2 * rho / (2 * 0.3 * 9.81)
    assert abs(out.states["object_yaw"][0, -1, 0].item() - expected_angle) < 3.0 * 0.01
    assert torch.all(out.states["object_pos"][0, -1] == 0)


@pytest.mark.parametrize("threads", [2, 3, 7])
def test_a_rollout_split_over_threads_equals_one_launch(threads):
    single = PlanarPush(7, "box", [[1.0, 0.6, 0.2]], [[0.0, -1.0, 0.0, 2.0, 0.05]])
    split = single.clone(num_worlds=7)
    split.set_threads(threads)
    controls = fan_controls(7, 6)
    for sim in (single, split):
        sim.reset(start())
    a, b = single.rollout(controls), split.rollout(controls)
    assert torch.equal(a.states["object_pos"], b.states["object_pos"])
    assert torch.equal(a.contact_forces, b.contact_forces)
    assert torch.equal(split.step(controls[:, 0])[0]["robot_pos"], single.step(controls[:, 0])[0]["robot_pos"])


def test_a_split_rollout_gives_every_chunk_its_own_worlds_behaviours():
    # per-world suction: the second chunk must read its own worlds' values, not the first chunk's
    single = PlanarPush(6, "box", [[1.0, 0.6, 0.2]], [[0.0, -1.0, 0.0, 2.0, 0.05]])
    split = single.clone(num_worlds=6)
    split.set_threads(2)
    suction = torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    controls = -fan_controls(6, 8)  # drive away from the box: suction pulls it along where it is on
    for sim in (single, split):
        sim.set_behaviour("suction", suction)
        sim.reset(start(robot=(-0.3, 0.0)))
    a, b = single.rollout(controls), split.rollout(controls)
    assert not torch.equal(a.states["object_pos"][:3], a.states["object_pos"][3:])  # suction matters here
    assert torch.equal(a.states["object_pos"], b.states["object_pos"])
    assert torch.equal(a.contact_forces, b.contact_forces)


def test_moving_the_chunk_bounds_changes_no_result():
    single = PlanarPush(7, "box", [[1.0, 0.6, 0.2]], [[0.0, -1.0, 0.0, 2.0, 0.05]])
    split = single.clone(num_worlds=7)
    split.set_threads(2)
    assert split.chunk_sizes == (4, 3)
    controls = fan_controls(7, 6)
    for sim in (single, split):
        sim.reset(start())
    reference = single.rollout(controls)
    proposals = iter([[1, 6], None, [6, 1]])
    split._balance.propose = lambda sizes: next(proposals, None)  # as if the measured times asked for it
    seen = []
    for _ in range(4):
        out = split.rollout(controls)
        seen.append(split.chunk_sizes)
        assert torch.equal(out.states["object_pos"], reference.states["object_pos"])
        assert torch.equal(out.contact_forces, reference.contact_forces)
    assert seen == [(1, 6), (1, 6), (6, 1), (6, 1)]
    out = split.rollout(controls[:, :3])  # another horizon: new descriptors, same launches
    assert torch.equal(out.states["robot_pos"], reference.states["robot_pos"][:, :3])


def test_bad_thread_counts_are_rejected():
    with pytest.raises(ValueError, match="threads"):
        PlanarPush(2).set_threads(3)
