"""The quadruped stand-up task: a short closed loop through the public loader and residual cost, the success rule,
the lying start, a planning world that blows up, the metrics and figures, and its Config bounds."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest
import torch

from tasks import _bounds, quadruped_standup
from tasks.quadruped_standup import Config, make_controller, standing, start_quaternion, summarise, tilt, trial

SHORT = dict(num_samples=8, horizon=3, settle=0.08, duration=0.12, hold=0.08, trials=1)


def test_a_short_closed_loop_records_every_bodys_pose_from_a_lying_start():
    record = trial(Config(**SHORT), 0)
    path = record["path"]
    assert path.shape == (4, 13, 7)  # the start and three control steps of 0.04 s; 13 bodies, position + quaternion
    assert path[0, 0, 2] < 0.2 and float(tilt(torch.as_tensor(path[0, 0, 3:]))) > 1.0  # lying on a side or back
    assert record["success_time"] is None and not record["diverged"] and record["rate"] > 0


def test_standing_needs_the_height_and_the_tilt():
    q = torch.zeros(19)
    q[2], q[6] = 0.4, 1.0
    assert standing(q, Config())
    q[2] = 0.2
    assert not standing(q, Config())  # too low
    q[2], q[3:7] = 0.4, start_quaternion(0.0, 0.3)
    assert not standing(q, Config(tolerance=0.2))  # rolled 0.3 rad
    q[3:7] = start_quaternion(2.0, 0.1)
    assert standing(q, Config(tolerance=0.2))  # the heading is free


def test_the_tilt_of_a_roll_is_the_roll_whatever_the_heading():
    for yaw in (0.0, 1.0, -2.5):
        assert float(tilt(start_quaternion(yaw, math.pi / 2))) == pytest.approx(math.pi / 2, abs=1e-5)


def test_a_planning_world_that_blows_up_gets_an_infinite_cost(monkeypatch):
    controller = make_controller(Config(num_samples=6, horizon=3), seed=0)
    planner = controller.model.simulator
    rollout = planner.rollout

    def broken(controls):
        result = rollout(controls)
        result.states["q"][2, -1, 0] = math.nan  # world 2 diverged at the last step
        return result

    monkeypatch.setattr(planner, "rollout", broken)
    state = planner.clone().state.select("q", "qd")
    costs = controller.evaluate(state, torch.zeros(1, 6, 3, 12) + torch.tensor(quadruped_standup.STAND)).detach()
    assert math.isinf(float(costs[0, 2])) and bool(torch.isfinite(costs[0, [0, 1, 3, 4, 5]]).all())


def test_summary_counts_successes_and_divergences_and_writes_the_figures(tmp_path):
    path = torch.zeros(5, 13, 7)
    path[..., 6] = 1.0
    records = [{"success_time": 3.0, "diverged": False, "path": path.numpy(), "rate": 4.0},
               {"success_time": None, "diverged": True, "path": path.numpy(), "rate": 2.0}]  # fmt: skip
    metrics = summarise(Config(out=str(tmp_path)), records)
    assert metrics["success_rate"] == 0.5 and metrics["time_to_success_s"] == 3.0 and metrics["diverged"] == 1
    assert metrics["controller_rate_hz"] == 3.0
    assert (tmp_path / "standup.gif").stat().st_size > 0 and (tmp_path / "standup.png").exists()


def test_the_task_uses_no_private_module_of_physics():
    tree = ast.parse(Path(quadruped_standup.__file__).read_text())
    imported = [node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
    imported += [alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names]
    assert [name for name in imported if name and name.startswith("physics")] == ["physics"]


def test_a_hold_longer_than_the_run_is_refused():
    with pytest.raises(ValueError, match="hold: expected hold <= duration"):
        _bounds.check(Config(hold=6.0, duration=5.0))
