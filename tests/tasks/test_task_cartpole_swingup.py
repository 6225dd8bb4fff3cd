"""The cart-pole swing-up task: a short closed loop through the public loader and residual cost, the success
rule, the metrics and figures, and its Config bounds."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest
import torch

from tasks import _bounds, cartpole_swingup
from tasks.cartpole_swingup import Config, summarise, trial, upright

SHORT = dict(num_samples=16, horizon=4, dt=0.04, duration=0.2, hold=0.1, trials=1)


def test_a_short_closed_loop_moves_the_cart_and_records_the_path():
    record = trial(Config(**SHORT), 0)
    path = record["path"]
    assert path.shape == (6, 3)  # the start and five control steps of 0.04 s
    assert abs(path[0, 1] - math.pi) <= 0.3 and float(abs(path[-1, 0] - path[0, 0])) > 0.0
    assert record["success_time"] is None and record["rate"] > 0


def test_upright_needs_both_poles_within_the_tolerance():
    assert upright(torch.tensor([0.0, 0.1, -0.25]), 0.2)  # pole 2 at -0.15 absolute
    assert not upright(torch.tensor([0.0, 0.1, 0.15]), 0.2)  # pole 2 at 0.25
    assert upright(torch.tensor([0.0, 2 * math.pi - 0.1, 0.0]), 0.2)  # angles wrap


def test_summary_counts_successes_and_writes_the_figures(tmp_path):
    path = torch.zeros(5, 3).numpy()
    records = [{"success_time": 3.0, "path": path, "rate": 4.0}, {"success_time": None, "path": path, "rate": 2.0}]
    metrics = summarise(Config(out=str(tmp_path)), records)
    assert metrics["success_rate"] == 0.5 and metrics["time_to_success_s"] == 3.0
    assert metrics["controller_rate_hz"] == 3.0
    assert (tmp_path / "swingup.gif").stat().st_size > 0 and (tmp_path / "swingup.png").exists()


def test_the_task_uses_no_private_module_of_physics():
    tree = ast.parse(Path(cartpole_swingup.__file__).read_text())
    imported = [node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
    imported += [alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names]
    physics = [name for name in imported if name and name.startswith("physics")]
    assert physics == ["physics"]


def test_a_hold_longer_than_the_run_is_refused():
    with pytest.raises(ValueError, match="hold: expected hold <= duration"):
        _bounds.check(Config(hold=6.0, duration=5.0))
