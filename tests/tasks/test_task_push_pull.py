import json
import math

import pytest
import torch

from tasks import _bounds, _push_pull, cli, push_pull

KEYS = {"success_rate", "pos_error", "ori_error", "phi", "time_s", "timeouts", "dynamic_obstacle_hits", "trials"}
MULTIMODAL_KEYS = KEYS | {"mode_share", "switched", "switches"}


def test_orientation_error_uses_the_square_symmetry():
    state = _push_pull.start_states(_push_pull.CONFIGURATIONS["middle-corner"], 2, torch.Generator().manual_seed(0))
    state["object_pos"] = torch.tensor([[1.0, 1.0], [1.0, 1.1]])
    state["object_yaw"] = torch.tensor([[math.pi / 2], [-0.1]])
    position, orientation = _push_pull.pose_errors(state, torch.tensor([1.0, 1.0, 0.0]))
    assert torch.allclose(position, torch.tensor([0.0, 0.1]), atol=1e-6)
    assert torch.allclose(orientation, torch.tensor([0.0, 0.1]), atol=1e-6)


def test_the_goal_is_a_pose_position_and_symmetric_yaw_within_their_tolerances():
    position = torch.tensor([0.1, 0.1, 0.1, 0.2])
    orientation = torch.tensor([0.02, 0.04, 0.0, 0.0])
    assert _push_pull.at_pose(position, orientation, 0.15, 0.03).tolist() == [True, False, True, False]
    skills = _push_pull.registry((1.0, 1.0, 0.0), 0.15, 0.04, ori_tolerance=0.03)
    state = _push_pull.start_states(_push_pull.CONFIGURATIONS["middle-corner"], 3, torch.Generator().manual_seed(0))
    state["object_pos"] = torch.tensor([[1.05, 1.0], [1.05, 1.0], [1.05, 1.0]])
    state["object_yaw"] = torch.tensor([[0.2], [math.pi / 2 + 0.01], [-0.02]])  # turned, square-symmetric, near
    assert skills.observe(state)[_push_pull.AT_GOAL].tolist() == [False, True, True]


def test_the_pull_set_chains_pull_to_near_the_goal_and_a_placing_push_from_there():
    from aiflow.bt import AdaptiveActionSelector

    skills = _push_pull.registry((1.0, 1.0, 0.0), 0.15, 0.04, _push_pull.SKILL_SETS["pull"], ori_tolerance=0.03,
                                 near_distance=0.5)  # fmt: skip
    assert skills["pull"].template.postconditions == {_push_pull.NEAR_GOAL: True}
    assert skills["place"].template.preconditions == {_push_pull.NEAR_GOAL: True}
    state = _push_pull.start_states(_push_pull.CONFIGURATIONS["middle-corner"], 3, torch.Generator().manual_seed(0))
    state["object_pos"] = torch.tensor([[0.0, 0.0], [0.7, 0.8], [1.05, 1.0]])  # far, near, at the position
    state["object_yaw"] = torch.tensor([[0.0], [0.0], [0.2]])  # the last one turned: not at the pose
    observed = skills.observe(state)
    assert observed[_push_pull.NEAR_GOAL].tolist() == [False, True, True]
    assert observed[_push_pull.AT_GOAL].tolist() == [False, False, False]
    for e, expected in enumerate((["pull"], ["place"], ["place"])):
        selector = AdaptiveActionSelector(skills.symbolic_model())
        selector.observe({name: bool(values[e]) for name, values in observed.items()})
        assert selector.alternatives({_push_pull.AT_GOAL: True}) == expected
    push = _push_pull.registry((1.0, 1.0, 0.0), 0.15, 0.04, _push_pull.SKILL_SETS["push"])
    assert set(push.observe(state)) == {_push_pull.AT_GOAL}  # no isNear factor where no skill needs it
    assert not _push_pull.counts_the_turn("pull", _push_pull.SKILL_SETS["pull"])
    assert _push_pull.counts_the_turn("place", _push_pull.SKILL_SETS["pull"])


def test_is_near_the_goal_has_hysteresis_entered_within_near_distance_and_left_beyond_the_leave_distance():
    near = _push_pull.NearGoal(enter=0.5, leave=0.7)
    assert near(torch.tensor([0.55, 0.45, 0.65])).tolist() == [False, True, False]  # no memory yet: enter rule
    assert near(torch.tensor([0.55, 0.55, 0.45])).tolist() == [False, True, True]  # the second stays near at 0.55
    assert near(torch.tensor([0.45, 0.69, 0.75])).tolist() == [True, True, False]  # the third left beyond 0.7
    assert near(torch.tensor([0.6, 0.6])).tolist() == [False, False]  # another batch: no memory
    memoryless = _push_pull.NearGoal(enter=0.5, leave=0.5)
    memoryless(torch.tensor([0.45]))
    assert memoryless(torch.tensor([0.55])).tolist() == [False]
    with pytest.raises(ValueError, match="leave"):
        _push_pull.NearGoal(enter=0.5, leave=0.4)


def test_the_pull_sets_placing_push_keeps_the_box_it_pushed_out_to_the_leave_distance():
    """Traced (seed 0, middle-corner, pull set): place pushed the box out to 0.51-0.57 m while it turned it, pull
    took it back; with the hysteresis the planner keeps offering place there."""
    from aiflow.bt import AdaptiveActionSelector

    skills = _push_pull.registry((1.0, 1.0, 0.0), 0.15, 0.04, _push_pull.SKILL_SETS["pull"], ori_tolerance=0.03,
                                 near_distance=0.5, near_leave_distance=0.7)  # fmt: skip
    state = _push_pull.start_states(_push_pull.CONFIGURATIONS["middle-corner"], 1, torch.Generator().manual_seed(0))
    selector = AdaptiveActionSelector(skills.symbolic_model())
    steps = ((0.8, ["pull"]), (0.45, ["place"]), (0.55, ["place"]), (0.75, ["pull"]), (0.55, ["pull"]))
    for distance, expected in steps:
        state["object_pos"] = torch.tensor([[1.0 - distance, 1.0]])
        selector.observe({name: bool(values[0]) for name, values in skills.observe(state).items()})
        assert selector.alternatives({_push_pull.AT_GOAL: True}) == expected, distance
    with pytest.raises(ValueError, match="near_leave_distance"):
        _bounds.check(push_pull.Config(near_distance=0.5, near_leave_distance=0.4))


def test_the_multimodal_set_offers_push_and_pull_far_from_the_goal_and_push_and_place_near_it():
    """The multimodal set chains like the pull set: near the goal a pull that cannot finish is no alternative."""
    from aiflow.bt import AdaptiveActionSelector

    skills = _push_pull.registry((1.0, 1.0, 0.0), 0.15, 0.04, _push_pull.SKILL_SETS["multimodal"], ori_tolerance=0.03,
                                 near_distance=0.5)  # fmt: skip
    state = _push_pull.start_states(_push_pull.CONFIGURATIONS["corner-corner"], 2, torch.Generator().manual_seed(0))
    state["object_pos"] = torch.tensor([[-1.22, 1.22], [0.7, 1.05]])  # the disturbed box; a stalled pull's box
    observed = skills.observe(state)
    for e, expected in enumerate((["pull", "push"], ["place", "push"])):
        selector = AdaptiveActionSelector(skills.symbolic_model())
        selector.observe({name: bool(values[e]) for name, values in observed.items()})
        assert sorted(selector.alternatives({_push_pull.AT_GOAL: True})) == expected
    assert not _push_pull.counts_the_turn("pull", _push_pull.SKILL_SETS["multimodal"])


def test_the_pull_sets_pull_has_no_turn_term_and_place_is_a_push():
    config = push_pull.Config(trials=1, samples_per_mode=16, horizon=4, max_time_s=0.08, gif=False)
    loop, _ = _push_pull.make_loop(config, _push_pull.CONFIGURATIONS["middle-corner"], "pull", 1)
    pull, place = (loop.registry.mode(name).cost for name in ("pull", "place"))
    assert pull.cost_to_go.turn_rate == 0.0 and place.cost_to_go.turn_rate == config.turn_rate
    # pull leaves the box where place can push it: its reach term is on the push's contact point
    assert pull.cost_to_go.reach_side == -1.0 and pull.cost_to_go.reach_weight == config.pull_reach_weight
    assert pull.cost_to_go.bound == place.cost_to_go.bound
    assert place.cost_to_go.side == -1.0 and place.weights == _push_pull.configured_weights(config)["push"]
    assert loop.controller.num_samples == config.samples_per_mode * config.single_mode_factor
    with pytest.raises(ValueError, match="near_distance"):
        _bounds.check(push_pull.Config(near_distance=0.1))


def test_phi_is_the_costs_orientation_error_about_the_squared_yaw_error():
    orientation = torch.tensor([0.0, 0.01, math.pi / 4])
    phi = _push_pull.symmetric_phi(orientation)
    assert torch.allclose(phi, torch.tensor([0.0, 2 - 2 * math.cos(0.01), 2 - math.sqrt(2)]), atol=1e-7)
    assert phi[1] == pytest.approx(0.01**2, rel=1e-3)


def test_mode_switches_count_changes_of_the_dominant_mode_before_success():
    dominant = torch.tensor([[1, 0, 0], [1, 0, 1], [0, 0, 0], [0, -1, 1], [1, -1, -1]])  # (steps, E)
    first_at = torch.tensor([-1, 2, 3])  # trial 2 succeeds at step 3: its later change does not count
    assert _push_pull.mode_switches(dominant, first_at).tolist() == [2, 0, 2]


def test_the_dynamic_obstacle_bounces_off_the_walls():
    position, velocity = torch.tensor([[1.3, 0.0]]), torch.tensor([[1.0, 0.5]])
    position, velocity = _push_pull.advance_obstacles(position, velocity, 0.1)
    assert position[0, 0] <= _push_pull.HALF - _push_pull.OBSTACLE_RADIUS and velocity[0, 0] < 0


def test_trials_start_at_different_randomised_poses():
    start = _push_pull.start_states(_push_pull.CONFIGURATIONS["corner-corner"], 5, torch.Generator().manual_seed(1))
    assert start["robot_pos"].unique(dim=0).shape[0] == 5
    assert (start["object_pos"] + 1.22).abs().max() <= 0.03 + 1e-6


def test_multimodal_runs_both_modes_and_reports_their_shares():
    config = push_pull.Config(trials=2, samples_per_mode=16, horizon=4, max_time_s=0.4, gif=False)
    result = _push_pull.run_episodes(config, _push_pull.CONFIGURATIONS["middle-corner"], "multimodal", 2)
    metrics = _push_pull.summarise(result)
    assert set(metrics) == MULTIMODAL_KEYS
    assert set(metrics["mode_share"]) == {"push", "pull", "place"}
    assert sum(metrics["mode_share"].values()) == pytest.approx(1.0)
    assert result["planner_ticks"] == 1  # 1 Hz planner, 0.4 s
    assert result["trajectory"].shape == (10, 2, 6)


def test_splitting_the_planner_worlds_over_threads_changes_no_result():
    results = []
    for threads in (1, 3):
        config = push_pull.Config(trials=2, samples_per_mode=16, horizon=4, max_time_s=0.8, gif=False,
                                  rollout_threads=threads)  # fmt: skip
        results.append(_push_pull.run_episodes(config, _push_pull.CONFIGURATIONS["corner-corner"], "multimodal", 2))
    assert (results[0]["trajectory"] == results[1]["trajectory"]).all()
    with pytest.raises(ValueError, match="rollout_threads"):
        _bounds.check(push_pull.Config(rollout_threads=0))


def test_the_fused_m3p2i_path_follows_the_torch_stages_with_the_turn_term():
    """The same short corner-corner episodes (the turn term on, the box starting turned) with M3P2I's fused Warp
    update and with its torch stages: equal trajectories to float32 rounding."""
    results = []
    for fused in (False, True):
        config = push_pull.Config(trials=2, samples_per_mode=16, horizon=4, max_time_s=0.4, gif=False, fused=fused,
                                  turn_distance=10.0)  # fmt: skip
        results.append(_push_pull.run_episodes(config, _push_pull.CONFIGURATIONS["corner-corner"], "multimodal", 2))
    assert abs(results[0]["start"][:, 5]).min() > 0
    assert abs(results[0]["trajectory"] - results[1]["trajectory"]).max() < 1e-3


def test_the_cost_to_go_is_configured_per_skill_and_switches_off():
    off = push_pull.Config(cost_to_go_weight=0.0, reach_weight=0.0, pull_reach_weight=0.0, pull_speed_weight=0.0)
    assert all(c.time_weight == 0 and c.reach_weight == 0 and c.speed_weight == 0
               for c in _push_pull.configured_cost_to_go(off).values())  # fmt: skip
    config = push_pull.Config()
    ctg = _push_pull.configured_cost_to_go(config)
    assert ctg["push"].side == -1.0 and ctg["pull"].side == 1.0
    assert ctg["push"].time_weight == ctg["pull"].time_weight == config.cost_to_go_weight > 0  # comparable
    assert ctg["push"].reach_weight == config.reach_weight > 0
    assert ctg["pull"].reach_weight == config.pull_reach_weight > 0 and ctg["pull"].bound == ctg["push"].bound
    assert ctg["push"].wall_bound == ctg["pull"].wall_bound == _push_pull.HALF - _push_pull.ROBOT_RADIUS
    shorter = _push_pull.configured_cost_to_go(push_pull.Config(wall_arc=False))
    assert all(c.wall_bound == math.inf for c in shorter.values())  # always the shorter arc
    assert ctg["pull"].speed_weight > 0 and ctg["pull"].max_speed == config.pull_speed < config.max_speed
    assert ctg["push"].bound == pytest.approx(_push_pull.HALF - _push_pull.ROBOT_RADIUS - config.reach_clearance)
    assert ctg["push"].tolerance == config.tolerance and ctg["push"].fade == config.cost_to_go_fade
    with pytest.raises(ValueError, match="pull_speed"):
        _bounds.check(push_pull.Config(pull_speed=0.0))
    with pytest.raises(ValueError, match="cost_to_go_weight"):
        _bounds.check(push_pull.Config(cost_to_go_weight=-1.0))
    assert ctg["push"].turn_rate == ctg["pull"].turn_rate == config.turn_rate > 0
    assert ctg["push"].turn_distance == config.turn_distance > config.tolerance
    assert ctg["push"].concurrent_turn and ctg["pull"].concurrent_turn  # the turn is made while carrying
    serial = _push_pull.configured_cost_to_go(push_pull.Config(concurrent_turn=False))
    assert not any(c.concurrent_turn for c in serial.values())
    with pytest.raises(ValueError, match="turn_distance"):
        _bounds.check(push_pull.Config(turn_distance=0.1))
    with pytest.raises(ValueError, match="turn_rate"):
        _bounds.check(push_pull.Config(turn_rate=-0.1))
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="ori_tolerance"):
            _bounds.check(push_pull.Config(ori_tolerance=bad))


def test_the_cost_to_go_variant_runs_both_modes():
    config = push_pull.Config(trials=2, samples_per_mode=16, horizon=4, max_time_s=0.4, gif=False)
    metrics = _push_pull.summarise(_push_pull.run_episodes(config, _push_pull.CONFIGURATIONS["corner-corner"],
                                                           "multimodal", 2))  # fmt: skip
    assert sum(metrics["mode_share"].values()) == pytest.approx(1.0)


def test_the_closed_loop_turns_the_box_home_within_the_orientation_tolerance():
    """One multimodal middle-corner episode: the box starts turned and the run ends at the goal pose, the yaw error
    below the orientation tolerance (a position-only success would not need it)."""
    config = push_pull.Config(trials=1, samples_per_mode=100, max_time_s=10.0, gif=False, seed=0)
    result = _push_pull.run_episodes(config, _push_pull.CONFIGURATIONS["middle-corner"], "multimodal", 1)
    assert float(result["start"][0, 5]) != 0.0  # a turned start
    assert bool(result["success"][0])
    assert float(result["ori_error"][0]) < config.ori_tolerance and float(result["pos_error"][0]) < config.tolerance


def test_the_recovery_after_a_disturbance_gets_the_whole_time_limit_again():
    config = push_pull.Config(trials=1, samples_per_mode=16, horizon=4, max_time_s=0.2, disturb_after_s=0.04,
                              gif=False)  # fmt: skip
    episodes = _push_pull.PushPullEpisodes(config, _push_pull.CONFIGURATIONS["middle-corner"], "multimodal", 1, True)
    episodes.step()
    episodes.first_at = torch.tensor([1])  # as if the goal pose had been reached at step 1
    while episodes.step():
        pass
    assert int(episodes.disturbed_at[0]) == 2 and episodes.max_steps == 5
    assert episodes.steps == 2 + episodes.max_steps  # the limit counts from the disturbance
    result = episodes.result()
    assert not bool(result["success"][0]) and float(result["time_s"][0]) == pytest.approx(config.max_time_s)


@pytest.mark.slow
def test_the_box_is_moved_after_success_and_the_loop_recovers(tmp_path):
    config = push_pull.Config(trials=2, samples_per_mode=100, max_time_s=20.0, disturbance=True, gif=False,
                              configurations="middle-corner")  # fmt: skip
    metrics = push_pull.run(config)["middle-corner/multimodal"]
    assert metrics["disturbed"] == 2  # both reached the goal once, then the box was moved
    assert metrics["success_rate"] == 1.0 and metrics["recovery_s"] > 0


@pytest.mark.slow
def test_push_pull_cli_writes_metrics_figures_and_the_gif(tmp_path):
    code = cli.main(["run", "push-pull", "samples_per_mode=16", "horizon=4", "max_time_s=0.8",
                     "--trials", "2", "--out", str(tmp_path)])  # fmt: skip
    assert code == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    assert set(metrics) == {f"{c}/{s}" for c in ("middle-corner", "corner-corner")
                            for s in ("push", "pull", "multimodal")}  # fmt: skip
    for name, values in metrics.items():
        assert KEYS <= set(values), name
    for figure in ("trajectories_corner-corner.png", "mode_share_middle-corner.png",
                   "push_pull_corner-corner_multimodal.gif"):  # fmt: skip
        assert (tmp_path / figure).stat().st_size > 0
