"""arm-motion-planning: the random worlds keep the start and goal clear, and the task runs end to end through the
CLI on a tiny configuration."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from tasks import _bounds
from tasks import arm_motion_planning as task
from tasks._newton_arm import effective_sample_bounds


def test_random_worlds_keep_the_arm_clear_at_start_and_goal_and_the_goal_far_enough():
    from physics.newton import NewtonWorlds
    from physics.newton.kinematics import ArmKinematics

    config = task.Config()
    check = NewtonWorlds(1, task._obstacle_scene(config))
    kinematics = ArmKinematics(task.ROBOT)
    generator = torch.Generator().manual_seed(1)
    start = kinematics.pose(torch.tensor([task.READY], dtype=torch.float64))[0][0].float()
    (group,) = check.contact_group_indices(["obstacles"])
    for _ in range(2):
        goal, centres, radii = task.random_world(generator, check, kinematics, config)
        assert centres.shape == (5, 3) and bool(((radii >= 0.04) & (radii <= 0.07)).all())
        assert float((goal - start).norm()) > config.min_goal_distance
        for point in (start, goal):
            assert bool(((centres - point).norm(dim=1) - radii > 0.08).all())
        check.place_obstacles(centres, radii)
        check.reset(TensorDict({"q": torch.tensor(task.READY)}, ()))
        assert float(check.rollout(torch.zeros(1, 1, 7)).contact_forces[0, 0, group]) == 0.0


def test_arm_motion_planning_cli_writes_metrics_a_figure_and_a_gif(tmp_path):
    from tasks.cli import main

    args = [
        "run",
        "arm-motion-planning",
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
    keys = {"success_rate", "time_to_goal", "path_length", "solver_time_ms", "contact_steps", "collisions"}
    assert keys <= set(metrics) and metrics["trials"] == 1 and metrics["thesis_time_to_goal"] == 0.8
    assert 0 <= metrics["success_rate"] <= 1 and metrics["solver_time_ms"] > 0
    assert metrics["collisions"] in (0, 1) and math.isfinite(metrics["contact_steps"])
    assert (tmp_path / "trajectory.png").stat().st_size > 0
    assert (tmp_path / "run.gif").stat().st_size > 0


def test_the_effective_sample_bounds_are_counts_whatever_the_sample_budget_and_clamped_to_it():
    # 5-10 % of K kept 13-26 samples in the weighted mean at K = 256 and the arm reached its goals slower
    for samples in (64, 256, 1024):
        assert effective_sample_bounds((5, 10), samples) == (5.0, 10.0)
    assert effective_sample_bounds((5, 10), 8) == (5.0, 8.0)


def test_an_effective_sample_range_whose_minimum_exceeds_its_maximum_is_refused():
    with pytest.raises(ValueError, match="eta_min.*eta_max"):
        _bounds.check(task.Config(eta_min=12.0, eta_max=10.0))
