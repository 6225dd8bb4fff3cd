"""arm-push's pre-push approach skill: the approach-pose rule, the path round the object, and one short episode
in which the tip reaches the pose at the push height without moving the object."""

from __future__ import annotations

import math

import pytest
import torch

from tasks import arm_push
from tasks._approach import approach_path, approach_pose, path_targets

BOX_HALF = 0.05  # the single push's box, half-width [m]
CONTACT_RADIUS = math.hypot(BOX_HALF, BOX_HALF) + arm_push.STICK_RADIUS  # 8.6 cm


def distance_to_box(point: torch.Tensor, centre: torch.Tensor, yaw: float, half: float) -> torch.Tensor:
    """x-y distance ``(B,)`` from ``point`` ``(B, 2)`` to a square of half-width ``half`` at ``centre``, turned
    by ``yaw`` (0 inside)."""
    c, s = math.cos(yaw), math.sin(yaw)
    relative = point - centre
    local = torch.stack([c * relative[:, 0] + s * relative[:, 1], -s * relative[:, 0] + c * relative[:, 1]], -1)
    return (local.abs() - half).clamp_min(0).norm(dim=-1)


def goals_round(centre: torch.Tensor, count: int, radius: float) -> torch.Tensor:
    angles = torch.linspace(0, 2 * math.pi, count + 1, dtype=torch.float64)[:-1]
    return centre + radius * torch.stack([angles.cos(), angles.sin()], -1)


def test_the_approach_pose_is_behind_the_object_along_the_push_at_push_height_outside_the_contact_radius():
    centre = torch.tensor([0.45, 0.0], dtype=torch.float64)
    goals = goals_round(centre, 12, 0.19)
    objects = centre.expand(12, 2)
    standoff = CONTACT_RADIUS + 0.02
    pose = approach_pose(objects, goals, standoff, 0.04)
    assert pose.shape == (12, 3)
    torch.testing.assert_close(pose[:, 2], torch.full((12,), 0.04, dtype=torch.float64))
    behind, push = pose[:, :2] - objects, goals - objects
    torch.testing.assert_close(behind.norm(dim=-1), torch.full((12,), standoff, dtype=torch.float64))
    # on the far side from the goal, on the object-goal line: the unit vectors are opposite
    torch.testing.assert_close(behind / behind.norm(dim=-1, keepdim=True), -push / push.norm(dim=-1, keepdim=True))
    # clear of the box whatever its yaw: the stick's axis more than its radius off the square
    for yaw in (0.0, 0.3, math.pi / 4, 1.2, math.pi / 2, -2.0):
        gap = distance_to_box(pose[:, :2], objects, yaw, BOX_HALF)
        assert bool((gap > arm_push.STICK_RADIUS + 0.01).all()), yaw


def test_the_single_push_goals_put_the_pose_behind_the_box_at_its_push_height():
    config = arm_push.Config()
    goals = torch.tensor(arm_push.SINGLE_GOALS, dtype=torch.float64)  # x-y (0.60, 0.12), yaw 0 and pi / 2
    objects = torch.tensor([arm_push.OBJECT_START] * 2, dtype=torch.float64)
    pose = approach_pose(objects, goals, CONTACT_RADIUS + config.approach_margin, config.push_height)
    direction = torch.tensor([0.15, 0.12], dtype=torch.float64) / math.hypot(0.15, 0.12)
    expected = objects[0] - (CONTACT_RADIUS + 0.02) * direction
    torch.testing.assert_close(pose[:, :2], expected.expand(2, 2))  # the goal's yaw does not move it
    assert float(pose[0, 2]) == pytest.approx(0.04)


def test_a_goal_on_the_object_is_approached_from_the_tips_side_and_refused_without_the_tip():
    objects = torch.tensor([[0.45, 0.0]], dtype=torch.float64)
    tip = torch.tensor([[0.45, -0.2, 0.1]], dtype=torch.float64)
    pose = approach_pose(objects, objects.clone(), 0.1, 0.04, tip)
    torch.testing.assert_close(pose, torch.tensor([[0.45, -0.1, 0.04]], dtype=torch.float64))
    with pytest.raises(ValueError, match="goal"):
        approach_pose(objects, objects.clone(), 0.1, 0.04)
    with pytest.raises(ValueError, match="standoff"):
        approach_pose(objects, objects + 0.1, 0.0, 0.04)


def test_the_path_goes_down_first_then_round_the_object_never_inside_the_smaller_of_its_end_radii():
    centre = torch.tensor([0.45, 0.0], dtype=torch.float64)
    goals = goals_round(centre, 8, 0.15)
    objects = centre.expand(8, 2)
    tip = torch.tensor([0.32, 0.0, 0.10], dtype=torch.float64).expand(8, 3)
    standoff = CONTACT_RADIUS + 0.02
    target = approach_pose(objects, goals, standoff, 0.04)
    path = approach_path(tip, objects, target)
    torch.testing.assert_close(path[:, 0], tip)
    torch.testing.assert_close(path[:, -1], target)
    radius = (path[..., :2] - objects[:, None]).norm(dim=-1)
    assert float(radius.min()) >= min(0.13, standoff) - 1e-9
    above = path[..., 2] > 0.04 + 1e-9
    torch.testing.assert_close(path[..., :2][above], tip[:, None, :2].expand_as(path[..., :2])[above])  # down first
    targets = path_targets(path, 0.01)
    steps = (targets[:, 1:] - targets[:, :-1]).norm(dim=-1)
    assert float(steps.max()) <= 0.01 + 1e-9
    torch.testing.assert_close(targets[:, -1], target)


@pytest.mark.slow
def test_the_approach_brings_the_tip_to_the_pose_at_push_height_without_moving_the_object():
    config = arm_push.Config(seed=11, num_samples=4, rollout_threads=1)
    obj, _ = arm_push.OBJECTS["cube"]
    goals = torch.tensor(arm_push.SINGLE_GOALS).float()
    pushes = arm_push.Pushes(obj, 1, goals, config, (0.02, 0.1), 15.0, config.seed)
    approach, start = pushes.approach, pushes.state
    closest = math.inf
    while pushes.approach is not None:
        state = pushes.state
        closest = min(closest, float((state["ee_pos"][:, :2] - state["object_pos"][:, :2]).norm(dim=-1).min()))
        command = approach.command(state["q"])
        if command is None:
            break
        pushes.state = pushes.real.step(command).state
        assert approach.steps <= approach.length + 25
    end = pushes.state
    assert (end["ee_pos"] - approach.pose.float()).norm(dim=-1).max() < 3e-3
    assert (end["ee_pos"][:, 2] - config.push_height).abs().max() < 3e-3
    assert closest > CONTACT_RADIUS
    # the object untouched: x-y and orientation as at the start; z within the table contact's few mm of settling
    torch.testing.assert_close(end["object_pos"][:, :2], start["object_pos"][:, :2], atol=1e-4, rtol=0)
    torch.testing.assert_close(end["object_quat"], start["object_quat"], atol=1e-4, rtol=0)
    assert (end["object_pos"][:, 2] - start["object_pos"][:, 2]).abs().max() < 5e-3
