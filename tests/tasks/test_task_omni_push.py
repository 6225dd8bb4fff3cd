import json
import math

import pytest

pytest.importorskip("physics.planar_push", reason="needs the Warp planar push simulator of the physics branch")

import torch  # noqa: E402

from tasks import _bounds, _push, cli, omni_push  # noqa: E402

KEYS = {"success_rate", "time_s", "final_pos_error", "final_ori_error", "contact_rate"}


def test_pose_errors_use_the_box_symmetry():
    case = omni_push.cases()["box_A"]
    start = _push.initial_state(case, 2, 0.0, torch.Generator().manual_seed(0))
    start["object_pos"] = torch.tensor([[1.0, 0.0], [1.0, 0.03]])
    start["object_yaw"] = torch.tensor([[math.pi / 2], [0.1]])
    position, orientation = _push.pose_errors(start, case)
    assert torch.allclose(position, torch.tensor([0.0, 0.03]), atol=1e-6)
    assert torch.allclose(orientation, torch.tensor([0.0, 0.1]), atol=1e-6)


def test_an_episode_that_starts_at_the_goal_succeeds_at_once():
    case = omni_push.cases()["box_A"]
    config = omni_push.Config(trials=2, num_samples=16, horizon=4)
    planner, real = omni_push.simulators(case, 2, config)
    controller = _push.make_controller(case, planner, 2, 16, 4, (0.4, 0.4, 0.8), (0.05, 0.1), 0, "cpu")
    start = _push.initial_state(case, 2, 0.0, torch.Generator().manual_seed(0))
    start["object_pos"] = torch.tensor([1.0, 0.0]).expand(2, 2).clone()
    start["robot_pos"] = torch.tensor([0.4, 0.0]).expand(2, 2).clone()
    result = _push.run_episodes(case, controller, real, start, max_time_s=0.2)
    assert result["success"].all()
    assert torch.allclose(result["time_s"], torch.full((2,), config.dt))


@pytest.mark.slow
def test_omni_push_cli_writes_sane_metrics_and_figures(tmp_path):
    code = cli.main(
        [
            "run",
            "omni-push",
            "num_samples=32",
            "max_time_s=1.0",
            "cases=box_A,sphere_A",
            "--trials",
            "2",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    assert set(metrics) == {"box_A", "sphere_A"}
    for values in metrics.values():
        assert set(values) == KEYS
        assert 0 <= values["success_rate"] <= 1 and 0 <= values["contact_rate"] <= 1
        assert 0 <= values["final_pos_error"] < 3
    assert metrics["sphere_A"]["final_ori_error"] is None  # not defined for a sphere: null in strict JSON
    assert metrics["box_A"]["final_pos_error"] < 1.5 + 0.1  # it started 1.5 m away and cannot be pushed back
    for name in ("box_A", "sphere_A"):
        assert (tmp_path / f"trajectory_{name}.png").stat().st_size > 0
        assert (tmp_path / f"run_{name}.gif").stat().st_size > 0


def test_each_control_step_rolls_out_all_worlds_in_one_warp_launch(monkeypatch):
    import warp as wp

    case = omni_push.cases()["box_A"]
    config = omni_push.Config(trials=2, num_samples=16, horizon=8)
    planner, _ = omni_push.simulators(case, 2, config)
    controller = _push.make_controller(case, planner, 2, 16, 8, (0.4, 0.4, 0.8), (0.05, 0.1), 0, "cpu")
    state = _push.initial_state(case, 2, 0.0, torch.Generator().manual_seed(0))
    controller.command(state)  # records the launch
    launches, replays = [], []
    monkeypatch.setattr(wp, "launch", lambda *args, **kwargs: launches.append(args))
    (recorded, *_), _ = planner._launches[0]  # ((RecordedLaunch, argument positions), rows) of the one chunk
    replay = recorded.run
    monkeypatch.setattr(recorded, "run", lambda *args: (replays.append(args), replay(*args)))
    for _ in range(3):
        controller.command(state)
    assert replays and len(replays) == 3 and not launches  # T = 8 steps of 32 worlds: one launch per step


def test_splitting_the_planning_worlds_over_threads_changes_no_result():
    case = omni_push.cases()["box_A"]
    results = []
    for threads in (1, 2):
        config = omni_push.Config(trials=2, num_samples=32, max_time_s=1.0, rollout_threads=threads)
        results.append(omni_push.run_case(case, config))
    for key in ("success", "time_s", "final_pos_error", "final_ori_error", "contact"):
        assert torch.equal(results[0][key], results[1][key]), key
    assert (results[0]["trajectory"] == results[1]["trajectory"]).all()


@pytest.mark.slow
def test_the_fused_update_keeps_the_closed_loop_success():
    """Box A with the default 300 samples, four episodes, torch stages and fused update: every episode succeeds
    with either, in about the same time (the two differ by float32 rounding only, which the closed loop
    amplifies into slightly different paths)."""
    case = omni_push.cases()["box_A"]
    results = [omni_push.run_case(case, omni_push.Config(trials=4, max_time_s=15.0, fused=fused))
               for fused in (False, True)]  # fmt: skip
    for result in results:
        assert bool(result["success"].all())
    times = [float(result["time_s"].mean()) for result in results]
    assert abs(times[0] - times[1]) < 1.0, times


@pytest.mark.parametrize(
    "override, match",
    [
        ({"cases": "box_A,box_Z"}, "cases: unknown"),
        ({"rollout_threads": 0}, "rollout_threads"),
        ({"noise_sigma": (0.4,)}, "noise_sigma"),
        ({"eta_min_fraction": 0.5, "eta_max_fraction": 0.1}, "eta_min_fraction"),
        ({"trials": 0}, "trials"),
    ],
)
def test_a_config_that_cannot_run_is_rejected_before_any_work(override, match):
    with pytest.raises(ValueError, match=match):
        _bounds.check(omni_push.Config(**override))
