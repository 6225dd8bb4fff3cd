"""whole-body-pick: the 12-DOF mobile Panda asset in the Newton worlds, the carried-cube prediction of the cost, and
the task end to end through the CLI on a tiny configuration."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from physics.protocol import Rollout
from tasks import whole_body_pick as task


def test_the_mobile_panda_has_base_arm_and_finger_joints_and_the_base_carries_the_arm():
    from physics.newton import NewtonWorlds, Scene

    sim = NewtonWorlds(1, Scene(robot=task.ROBOT, dt=0.04, substeps=1))
    assert sim.joint_count == 12
    assert sim.control_spec.upper[:3] == (1.0, 1.0, 1.5) and sim.control_spec.upper[10:] == pytest.approx((0.05,) * 2)
    sim.reset(task.start_state().exclude("object_pos", "object_quat"))
    before = sim.state["ee_pos"]
    controls = torch.zeros(1, 5, 12)
    controls[..., 0] = 1.0  # base x at 1 m/s for 0.2 s
    after = sim.rollout(controls).states["ee_pos"][0, -1]
    torch.testing.assert_close(after - before, torch.tensor([0.2, 0.0, 0.0]), atol=1e-4, rtol=0)


def test_the_carried_cube_is_predicted_from_the_hand_pose():
    grasp = task.Grasp()
    quarter = [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]  # hand yawed by 90 degrees
    states = TensorDict(
        {
            "ee_pos": torch.tensor([1.0, 0.0, 0.5]).view(1, 1, 1, 3),
            "ee_quat": torch.tensor(quarter).view(1, 1, 1, 4),
            "object_pos": torch.tensor([0.0, 0.0, -20.0]).view(1, 1, 1, 3),
        },
        (1, 1, 1),
    )
    rollout = Rollout(states, torch.zeros(1, 1, 1, 2))
    torch.testing.assert_close(grasp.object_position(rollout)[0, 0, 0], torch.tensor([0.0, 0.0, -20.0]))
    grasp.offset.copy_(torch.tensor([0.1, 0.0, 0.0]))
    grasp.carried.fill_(True)
    torch.testing.assert_close(grasp.object_position(rollout)[0, 0, 0], torch.tensor([1.0, 0.1, 0.5]))
    cost = task.pick_cost(torch.tensor([1.0, 0.1, 0.5]), grasp, 0, task.Config())
    values = dict(zip(cost.names, cost.term_values(rollout, torch.zeros(1, 1, 1, 12))[0, 0, 0].tolist(), strict=True))
    assert values["object_to_goal"] == pytest.approx(0.0, abs=1e-6)
    assert values["grasp_point_to_object"] == pytest.approx(0.1, abs=1e-6)


def test_whole_body_pick_cli_writes_metrics_a_figure_and_a_gif(tmp_path):
    from tasks.cli import main

    args = [
        "run",
        "whole-body-pick",
        "--out",
        str(tmp_path),
        "--trials",
        "1",
        "num_samples=8",
        "horizon=3",
        "max_time_s=0.2",
    ]
    assert main(args) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    assert metrics["runs"] == 1 and metrics["thesis_time_to_deliver"] == 8.2
    assert 0 <= metrics["success_rate"] <= 1 and metrics["solver_time_ms"] > 0
    assert math.isfinite(metrics["final_distance"][0])
    assert (tmp_path / "trajectory.png").stat().st_size > 0
    assert (tmp_path / "run.gif").stat().st_size > 0


def test_the_cube_attaches_only_inside_the_capture_sphere_with_the_tool_down_and_keeps_its_pose_in_the_hand():
    down = torch.tensor([1.0, 0.0, 0.0, 0.0])  # rotation by pi about x: the tool axis points down
    yawed = torch.tensor([0.0, 0.0, math.sin(0.2), math.cos(0.2)])  # cube yawed by 0.4 rad

    def observed(ee, quat=down):
        return TensorDict(
            {
                "ee_pos": torch.tensor(ee),
                "ee_quat": quat,
                "object_pos": torch.tensor([1.0, 0.0, 0.4]),
                "object_quat": yawed,
            },
            (),
        )

    tilted = torch.tensor([math.cos(0.3), 0.0, math.sin(0.3), 0.0])  # tool 0.6 rad from straight down
    assert not task.Grasp().try_attach(observed([1.0, 0.0, 0.43]), 0.02, 0.3)
    assert not task.Grasp().try_attach(observed([1.0, 0.0, 0.41], tilted), 0.02, 0.3)
    grasp = task.Grasp()
    assert grasp.try_attach(observed([1.0, 0.0, 0.41]), 0.02, 0.3)
    moved = observed([0.5, 0.5, 0.7])  # the hand moved without turning: the cube 1 cm below the grasp point
    position, quat = grasp.carried_pose(moved)
    torch.testing.assert_close(position, torch.tensor([0.5, 0.5, 0.69]), atol=1e-6, rtol=0)
    torch.testing.assert_close(quat.abs(), yawed.abs(), atol=1e-6, rtol=0)


def _small_pick(**overrides) -> task.Pick:
    from physics.newton import NewtonWorlds

    config = task.Config(num_samples=8, horizon=3, max_time_s=0.2, rollout_threads=1, **overrides)
    planner = NewtonWorlds(config.num_samples, task.scene(config), task.PLANNER_RANDOMISATION, seed=0)
    return task.Pick(planner, NewtonWorlds(1, task.scene(config)), config, seed=0)


def test_the_research_command_bounds_reach_the_controller_and_keep_its_commands_in_bounds():
    pick = _small_pick()
    upper = torch.tensor([0.4, 0.4, 0.4, *(0.5,) * 7, 0.05, 0.05])
    torch.testing.assert_close(pick.controller.u_max, upper)
    torch.testing.assert_close(pick.controller.u_min, -upper)
    command = pick.controller.command(pick.state.clone())
    assert bool((command.abs() <= upper + 1e-6).all())
    slower = _small_pick(max_base_speed=0.2, max_yaw_rate=0.3, max_arm_speed=0.25)
    torch.testing.assert_close(slower.controller.u_max[:10], torch.tensor([0.2, 0.2, 0.3, *(0.25,) * 7]))


def test_a_command_bound_above_the_robots_velocity_limit_is_refused():
    from tasks import _bounds

    with pytest.raises(ValueError, match="max_base_speed"):
        _bounds.check(task.Config(max_base_speed=1.5))  # the URDF's base limit is 1 m/s


def test_the_base_and_arm_noise_reach_the_sampler_and_the_fingers_are_not_planned():
    pick = _small_pick(noise_sigma_base=0.3, noise_sigma_arm=0.6)
    sigma = pick.controller.sampler.scale_tril.diagonal()
    torch.testing.assert_close(sigma, torch.tensor([0.3] * 3 + [0.6] * 7 + [1e-3] * 2))
