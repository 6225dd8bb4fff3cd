"""arm-push's tip-plane control law: its kinematics against the general chain's, the projection's constraint rows
and speed limit, and the law inside Newton worlds (the tip held in its plane with the tool down, a rollout equal
to the steps the real worlds take, and the planning worlds of an arm-push episode under it)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from physics.newton.kinematics import ArmKinematics
from tasks import arm_push
from tasks._newton_arm import tool_axis
from tasks._tip_plane import TipPlaneLaw

HEIGHT = 0.04


@pytest.fixture(scope="module")
def kinematics() -> ArmKinematics:
    return ArmKinematics()


@pytest.fixture(scope="module")
def push_joints(kinematics) -> torch.Tensor:
    """Joints ``(6, 7)`` with the tip at push height, tool down, at six points of the single push's workspace."""
    targets = torch.tensor([[0.37, -0.07, HEIGHT], [0.45, 0.05, HEIGHT], [0.55, 0.10, HEIGHT],
                            [0.60, 0.20, HEIGHT], [0.50, -0.15, HEIGHT], [0.65, 0.0, HEIGHT]])  # fmt: skip
    return kinematics.solve(targets).float()


def test_the_laws_kinematics_are_the_general_chains_pose_and_jacobian(kinematics):
    law = TipPlaneLaw(kinematics, HEIGHT, 0.04, 1.0)
    generator = torch.Generator().manual_seed(0)
    q = kinematics.lower + (kinematics.upper - kinematics.lower) * torch.rand(64, 7, generator=generator).double()
    tip, axis, _, _ = law.frames(q)
    position, rotation = kinematics.pose(q)
    torch.testing.assert_close(tip.double(), position, atol=1e-5, rtol=0)
    torch.testing.assert_close(axis.double(), rotation[:, :, 2], atol=1e-5, rtol=0)
    torch.testing.assert_close(law.jacobian(q).double(), kinematics.jacobian(q), atol=1e-5, rtol=0)


def test_the_projected_command_keeps_the_tip_in_its_plane_and_the_tool_down_to_first_order(kinematics, push_joints):
    law = TipPlaneLaw(kinematics, HEIGHT, 0.04, 1.0, gain=0.0)
    generator = torch.Generator().manual_seed(1)
    u = 0.3 * torch.randn(6, 7, generator=generator)
    projected = law.project(push_joints, u)
    twist = law.jacobian(push_joints) @ projected[..., None]  # (6, 6, 1): [v; w] of the tip
    assert float(twist[:, [2, 3, 4]].abs().max()) < 1e-4  # no vertical velocity, no roll or pitch rate
    assert float(twist[:, [0, 1]].abs().max()) > 1e-2  # the tip still moves in its plane
    assert float(projected.abs().max()) <= 1.0 + 1e-6


def test_the_projected_command_is_scaled_as_a_whole_into_the_joint_speed_limit(kinematics, push_joints):
    law = TipPlaneLaw(kinematics, HEIGHT, 0.04, 0.5, gain=0.0)
    u = torch.full((6, 7), 5.0)
    projected = law.project(push_joints, u)
    torch.testing.assert_close(projected.abs().amax(-1), torch.full((6,), 0.5))
    twist = law.jacobian(push_joints) @ projected[..., None]
    assert float(twist[:, [2, 3, 4]].abs().max()) < 1e-4  # scaled, not clipped joint by joint: still in the plane


def test_the_feedback_brings_a_raised_tilted_tip_back_to_its_plane_and_pointing_down(kinematics):
    q = kinematics.solve(torch.tensor([[0.5, 0.0, 0.09]])).float()
    q[:, 5] += 0.2  # a joint-6 turn tilts the tool
    law = TipPlaneLaw(kinematics, HEIGHT, 0.04, 1.0)
    commands = law(q, torch.zeros(1, 50, 7))
    for t in range(50):
        q = q + 0.04 * commands[:, t]
    tip, axis, _, _ = law.frames(q)
    assert abs(float(tip[0, 2]) - HEIGHT) < 1e-3
    assert float(axis[0, 2]) < -0.9999  # within 0.8 deg of straight down


def test_bad_shapes_and_settings_are_refused_naming_the_argument(kinematics):
    law = TipPlaneLaw(kinematics, HEIGHT, 0.04, 1.0)
    with pytest.raises(ValueError, match="q, controls"):
        law(torch.zeros(3, 7), torch.zeros(2, 4, 7))
    with pytest.raises(ValueError, match="dt, max_joint_speed"):
        TipPlaneLaw(kinematics, HEIGHT, 0.0, 1.0)
    with pytest.raises(ValueError, match="gain, damping"):
        TipPlaneLaw(kinematics, HEIGHT, 0.04, 1.0, gain=-1.0)


def _worlds(count: int):
    from physics.newton import NewtonWorlds

    obj, _ = arm_push.OBJECTS["cube"]
    scene = replace(arm_push.PLANNER_SCENE, obj=obj, dt=0.04, substeps=2)
    return NewtonWorlds(count, scene), obj


@pytest.mark.slow
def test_newton_worlds_under_the_law_hold_the_tip_and_a_rollout_is_what_the_steps_do(kinematics):
    worlds, obj = _worlds(6)
    q = kinematics.solve(torch.tensor([[0.37, -0.066, HEIGHT]]))[0]
    worlds.reset(arm_push.start_state(obj, 6, q))
    law = TipPlaneLaw(kinematics, HEIGHT, 0.04, 1.0)
    worlds.set_control_law(law)
    generator = torch.Generator().manual_seed(2)
    controls = (0.6 * torch.randn(6, 20, 7, generator=generator)).clamp(-1, 1)
    rollout = worlds.rollout(controls)
    tip = rollout.states["ee_pos"]
    assert float((tip[..., 2] - HEIGHT).abs().max()) < 1e-3
    assert float((tip[:, -1, :2] - tip[:, 0, :2]).norm(dim=-1).min()) > 0.01  # it moved in the plane
    assert float(tool_axis(rollout.states["ee_quat"])[..., 2].max()) < -0.999
    for t in range(20):
        state = worlds.step(controls[:, t]).state
    torch.testing.assert_close(state["q"], rollout.states["q"][:, -1], atol=1e-5, rtol=0)
    assert worlds.clone(2).control_law is law  # a clone (e.g. the real world) keeps the law
    worlds.set_control_law(None)  # off: the commands as given, the tip leaves the plane
    free = worlds.rollout(controls).states["ee_pos"]
    assert float((free[..., 2] - HEIGHT).abs().max()) > 5e-3
    with pytest.raises(ValueError, match="law"):
        worlds.set_control_law(3)


@pytest.mark.slow
def test_an_episode_under_the_law_keeps_the_tip_at_push_height_from_mppis_first_command():
    config = arm_push.Config(seed=11, num_samples=16, rollout_threads=2)
    obj, _ = arm_push.OBJECTS["cube"]
    goals = torch.tensor(arm_push.SINGLE_GOALS).float()
    pushes = arm_push.Pushes(obj, 1, goals, config, (0.02, 0.1), 15.0, config.seed)
    assert all(part.control_law is pushes.law for part in pushes.controller.model.simulator.parts)
    assert all(part.control_law is pushes.law for part in pushes.controller.model.simulator.clone(2).parts)
    assert pushes.real.control_law is None  # the approach tracks its own path
    while pushes.approach is not None:
        pushes.step()
    heights = []
    for _ in range(15):
        pushes.step()
        heights.append(pushes.state["ee_pos"][:, 2])
    assert pushes.real.control_law is pushes.law
    assert float((torch.stack(heights) - config.push_height).abs().max()) < 3e-3
