"""The live view's adapters of whole-body-pick and quadruped-standup (no browser): the world drawn from the model's
shapes, the frames of a few control steps, and the sliders that reach the running controller and are saved."""

from __future__ import annotations

import pytest
import torch

from tasks import cli, quadruped_standup, whole_body_pick
from tasks._view import adapters
from tasks._view.control import write_config_file

SMALL_PICK = dict(num_samples=8, horizon=3, max_time_s=0.2, rollout_threads=1)
SMALL_STANDUP = dict(num_samples=8, horizon=3, settle=0.08, duration=0.2, hold=0.1)


@pytest.fixture(scope="module")
def pick_view():
    return adapters.for_task(whole_body_pick, whole_body_pick.Config(**SMALL_PICK))


def test_the_pick_view_draws_the_robot_the_table_the_cube_and_the_goal(pick_view):
    scene = pick_view.scene
    bodies = {shape.body for shape in scene.shapes}
    assert -1 in bodies and len(bodies) > 5  # the table (static) and the links of the mobile Panda
    cube = pick_view.episodes.real.object_body + pick_view.episodes.real.links_per_world
    assert any(shape.body == cube and shape.kind == "box" for shape in scene.shapes)
    (goal,) = scene.markers
    assert goal.kind == "sphere" and goal.position == pytest.approx(whole_body_pick.GOAL)


def test_the_pick_views_frames_have_every_body_and_the_sampled_hand_paths(pick_view):
    pick_view.reset()
    first = pick_view.snapshot(4)
    assert first.rollouts.shape[0] == 0 and first.bodies.shape == (pick_view.scene.bodies, 7)
    assert pick_view.step()
    frame = pick_view.snapshot(4)
    assert frame.rollouts.shape == (4, 4, 3) and frame.plan.shape == (4, 3)
    assert 0 <= frame.rollout_weights.min() and frame.rollout_weights.max() == pytest.approx(1.0)
    assert frame.status == "reaching for the cube" and "cost/grasp_point_to_object" in frame.scalars
    assert frame.bodies.shape == (pick_view.scene.bodies, 7)


def test_the_pick_sliders_set_the_thesis_weights_and_the_noise_and_are_saved(pick_view, tmp_path):
    pick_view.reset()
    before = pick_view.controller.sampler.scale_tril.diagonal().clone()
    pick_view.apply({"w_Op": 5.0, "noise_scale": 0.5})
    weights = pick_view.controller.model.cost.weights
    assert float(weights["object_to_goal"].detach()) == pytest.approx(5.0)
    assert float(weights["grasp_point_to_object"].detach()) == pytest.approx(8.0)
    after = pick_view.controller.sampler.scale_tril.diagonal()
    torch.testing.assert_close(after[:10], 0.5 * before[:10])
    torch.testing.assert_close(after[10:], before[10:])  # the fingers are not planned
    path = write_config_file(tmp_path / "view.conf", "whole-body-pick", pick_view.config_values())
    config = cli.build_config(whole_body_pick, None, None, tmp_path, cli.read_config_file(path))
    assert config.w_Op == 5.0 and config.num_samples == 8
    assert config.noise_sigma_base == pytest.approx(0.5 * whole_body_pick.Config().noise_sigma_base)
    assert config.noise_sigma_arm == pytest.approx(0.5 * whole_body_pick.Config().noise_sigma_arm)


def test_the_standup_view_draws_the_quadruped_and_its_ground_and_steps():
    view = adapters.for_task(quadruped_standup, quadruped_standup.Config(**SMALL_STANDUP))
    kinds = [(shape.kind, shape.body) for shape in view.scene.shapes]
    assert ("plane", -1) in kinds and ("cylinder", 0) in kinds  # the ground and the base
    assert view.step()
    frame = view.snapshot(4)
    assert frame.rollouts.shape == (4, 4, 3) and frame.bodies.shape == (13, 7)
    assert frame.status.startswith("standing for") and "cost/body_pos:base" in frame.scalars
    view.apply({"height_weight": 10.0})
    cost = view.controller.model.cost
    assert float(cost.weights["body_pos:base"].detach()) == pytest.approx(10.0)
    assert float(cost.terminal_weights["body_pos:base"].detach()) == pytest.approx(20.0)
