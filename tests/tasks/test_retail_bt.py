"""The retail-store task: worlds, trees, and the numbers the issue asks for."""

import json

import numpy as np
import pytest

from tasks import cli, retail_bt
from tasks.retail_world import SCENARIOS, ClassicalAgent, PriorNodeAgent, RetailWorld, WorldConfig, run_episode


def test_same_seed_gives_the_same_randomised_start_for_both_trees():
    a = RetailWorld(SCENARIOS["scenario1"], WorldConfig(), 42)
    b = RetailWorld(SCENARIOS["scenario1"], WorldConfig(), 42)
    assert (a.robot_at, a.occupied, a.battery) == (b.robot_at, b.occupied, b.battery)


def test_target_state_is_only_observable_at_the_target():
    world = RetailWorld(SCENARIOS["scenario1"], WorldConfig(), 1)
    world.robot_at = "start"
    observed = world.observe()
    assert observed[world.factors["free"]] is None and observed[world.factors["placed"]] is None
    world.robot_at = "table"
    assert world.observe()[world.factors["free"]] is not None


def test_prior_node_tree_is_much_smaller_than_the_classical_tree():
    world = RetailWorld(SCENARIOS["scenario1"], WorldConfig(), 0)
    from aiflow.bt import count_nodes

    assert count_nodes(PriorNodeAgent(world, 0.05, 0.02).tree) == 5
    assert count_nodes(ClassicalAgent(world).tree) == 22


def test_safety_subtree_overrides_the_adaptive_part_when_the_battery_is_low():
    world = RetailWorld(SCENARIOS["scenario1"], WorldConfig(), 3)
    agent = PriorNodeAgent(world, 0.05, 0.02)
    world.battery, world.battery_low = 0.1, True
    agent.perceive(world.observe(), True)
    agent.tree.tick_once()
    assert world.command == "charge"
    world.step()
    while world.battery_low:
        agent.perceive(world.observe(), True)
        agent.tree.tick_once()
        assert world.command == "charge"
        world.step()
    agent.perceive(world.observe(), True)
    agent.tree.tick_once()
    assert world.command != "charge"  # back to the task once charged


def test_episode_with_an_occupied_table_uses_push():
    scenario = SCENARIOS["scenario1"]
    for seed in range(50):
        if RetailWorld(scenario, WorldConfig(event_rate=0.0), seed).occupied:
            episode = run_episode("prior", scenario, WorldConfig(event_rate=0.0), seed)
            assert episode.success and "push(table)" in episode.skills
            return
    pytest.fail("no seed with an occupied table")


def test_unknown_scenario_is_rejected():
    with pytest.raises(ValueError, match="scenarios"):
        retail_bt.run(retail_bt.Config(trials=1, scenarios=("nope",)))


@pytest.mark.slow
def test_prior_node_bt_succeeds_in_95_percent_of_100_episodes_of_both_scenarios():
    metrics = retail_bt.run(retail_bt.Config(trials=100, sweep_trials=0))
    for name in ("scenario1", "scenario2"):
        assert metrics[name]["prior_node_bt"]["success_rate"] >= 0.95
        assert metrics[name]["prior_node_bt"]["nodes"] < metrics[name]["classical_bt"]["nodes"]


@pytest.mark.slow
def test_noise_sweep_classical_tree_takes_more_wrong_transitions_at_high_noise():
    metrics = retail_bt.run(
        retail_bt.Config(trials=1, sweep_trials=60, noise_levels=(0.0, 0.3), scenarios=("scenario1",))
    )
    sweep = metrics["noise_sweep"]["scenario1"]
    assert sweep["prior_node_bt"]["wrong_transitions"][0] == 0 and sweep["classical_bt"]["wrong_transitions"][0] == 0
    assert sweep["classical_bt"]["wrong_transitions"][1] > 1.5 * sweep["prior_node_bt"]["wrong_transitions"][1]


def test_cli_run_writes_metrics_and_figures(tmp_path, capsys):
    assert (
        cli.main(["run", "retail-bt", "--trials", "5", "--out", str(tmp_path), "sweep_trials=3", "noise_levels=0,0.2"])
        == 0
    )
    record = json.loads((tmp_path / "metrics.json").read_text())
    assert record["config"]["trials"] == 5
    row = record["metrics"]["scenario1"]["prior_node_bt"]
    assert set(row) >= {"success_rate", "mean_ticks", "nodes", "wrong_transitions"}
    assert np.isfinite(row["success_rate"])
    for name in ("noise_sweep.png", "belief_trace.png", "scenario1_prior_node_bt.png", "scenario1_classical_bt.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    assert "success_rate" in capsys.readouterr().out


@pytest.mark.slow
def test_noise_sweep_prior_node_tree_succeeds_at_least_as_often_with_fewer_false_successes():
    metrics = retail_bt.run(
        retail_bt.Config(trials=1, sweep_trials=100, noise_levels=(0.2, 0.3), scenarios=("scenario1",))
    )
    prior, classical = (metrics["noise_sweep"]["scenario1"][tree] for tree in ("prior_node_bt", "classical_bt"))
    for level in range(2):
        assert prior["success_rate"][level] >= classical["success_rate"][level]
        assert prior["false_success_rate"][level] <= classical["false_success_rate"][level]
        assert prior["wrong_transitions"][level] < classical["wrong_transitions"][level]
