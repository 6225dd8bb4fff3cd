"""The non-browser parts of the live view: sliders, run control, saved configs, task adapters."""

import math

import pytest
import torch

from tasks import _push_pull, cli, omni_push, push_pull
from tasks._view import adapters
from tasks._view.control import Pacer, Parameter, ViewControl, format_value, weight_parameter, write_config_file

SMALL_OMNI = dict(trials=1, num_samples=16, horizon=4, cases="box_A")
SMALL_PUSH_PULL = dict(trials=1, samples_per_mode=16, horizon=4, skills="multimodal", configurations="middle-corner")


def test_a_weight_slider_spans_four_times_the_tuned_weight_on_a_round_number():
    parameter = weight_parameter("w_Op", 6.0)
    assert (parameter.minimum, parameter.maximum, parameter.value) == (0.0, 50.0, 6.0)
    assert weight_parameter("w_t", 0.2).maximum == 1.0


def test_a_slider_value_outside_its_range_is_rejected_naming_the_slider():
    parameter = Parameter("noise_scale", "exploration", 1.0, 0.1, 3.0, 0.01)
    with pytest.raises(ValueError, match="noise_scale"):
        parameter.check(5.0)
    with pytest.raises(ValueError, match="noise_scale"):
        parameter.check(math.nan)
    assert parameter.check(2) == 2.0


def test_running_steps_and_pausing_waits():
    control = ViewControl()
    assert [control.next_action() for _ in range(3)] == ["step"] * 3
    control.pause()
    assert control.next_action() == "wait"


def test_a_step_request_allows_exactly_one_step_and_stays_paused():
    control = ViewControl()
    control.request_step()
    assert control.paused
    assert [control.next_action() for _ in range(3)] == ["step", "wait", "wait"]
    control.resume()
    assert control.next_action() == "step"


def test_a_reset_request_wins_once():
    control = ViewControl(paused=True)
    control.request_reset()
    assert control.next_action() == "reset"
    assert control.next_action() == "wait"


def test_pending_slider_values_are_taken_once_with_the_last_value_winning():
    control = ViewControl()
    control.set_parameter("w_t", 1.0)
    control.set_parameter("w_t", 2.0)
    assert control.take_pending() == {"w_t": 2.0}
    assert control.take_pending() == {}


def test_a_bad_speed_is_rejected_naming_it():
    with pytest.raises(ValueError, match="speed"):
        ViewControl(speed=0)


def test_the_pacer_holds_real_time():
    pacer = Pacer(0.01)
    for _ in range(5):
        pacer.wait(1.0)
    assert pacer.steps == 5
    with pytest.raises(ValueError, match="dt"):
        Pacer(0.0)


def test_config_values_are_written_as_the_cli_parses_them(tmp_path):
    assert format_value((0.4, 0.5)) == "0.4,0.5" and format_value(True) == "true"
    path = write_config_file(
        tmp_path / "sub" / "view.conf",
        "omni-push",
        {"weights": (0.2, 7.5, 2.0, 0.6, 10.0), "noise_sigma": (0.8, 0.8, 1.6), "cases": "box_B"},
    )
    overrides = cli.read_config_file(path)
    config = cli.build_config(omni_push, None, None, tmp_path, overrides)
    assert config.weights == (0.2, 7.5, 2.0, 0.6, 10.0) and config.cases == "box_B"
    assert config.noise_sigma == (0.8, 0.8, 1.6)


def test_a_config_file_line_that_is_not_key_value_is_rejected_naming_the_line(tmp_path):
    path = tmp_path / "bad.conf"
    path.write_text("# comment\nweights\n")
    with pytest.raises(cli.ConfigError, match="line 2"):
        cli.read_config_file(path)


def test_rollout_samples_are_the_heaviest_and_a_stride():
    weights = torch.tensor([[0.0, 0.1, 0.7, 0.2, 0.0, 0.0, 0.0, 0.0]])
    index = adapters.select_samples(weights, 4)
    assert index.shape == (1, 4) and int(index[0, 0]) == 2
    assert adapters.select_samples(weights, 100).shape == (1, 8)


def test_the_plan_is_integrated_as_world_velocities():
    path = adapters.integrate_plan(torch.tensor([1.0, 0.0]).numpy(), torch.tensor([[1.0, 0.0, 0.0]] * 2).numpy(), 0.5)
    assert path.tolist() == [[1.0, 0.0], [1.5, 0.0], [2.0, 0.0]]


def test_an_omni_push_weight_slider_sets_the_controller_weight():
    view = adapters.for_task(omni_push, omni_push.Config(**SMALL_OMNI))
    view.apply({"w_Op": 7.5, "w_Or": 0.0})
    weights = view.controller.model.cost.weights
    assert float(weights["object_to_goal"].detach()) == pytest.approx(7.5)
    assert float(weights["object_orientation"].detach()) == pytest.approx(1e-6)  # push_cost floors a zero weight
    with pytest.raises(ValueError, match="w_Op"):
        view.apply({"w_Op": -1.0})
    with pytest.raises(ValueError, match="w_unknown"):
        view.apply({"w_unknown": 1.0})


def test_noise_and_eta_sliders_change_the_sampler_and_the_bounds():
    view = adapters.for_task(omni_push, omni_push.Config(**SMALL_OMNI))
    before = view.controller.sampler.scale_tril.clone()
    view.apply({"noise_scale": 2.0, "eta_min_fraction": 0.25, "eta_max_fraction": 0.5})
    assert torch.allclose(view.controller.sampler.scale_tril, 2 * before)
    assert view.controller.eta_bounds == (4.0, 8.0)


def test_a_snapshot_draws_rollouts_with_weights_in_unit_range():
    view = adapters.for_task(omni_push, omni_push.Config(**SMALL_OMNI))
    assert view.snapshot(8).rollouts.shape[0] == 0  # nothing sampled yet
    view.step()
    frame = view.snapshot(8)
    assert frame.rollouts.shape == (8, 5, 2) and frame.plan.shape == (5, 2)
    assert 0 <= frame.rollout_weights.min() and frame.rollout_weights.max() == pytest.approx(1.0)
    assert {"eta", "beta", "cost/object_to_goal"} <= set(frame.scalars)


def test_reset_starts_the_trial_again_with_the_slider_values():
    view = adapters.for_task(omni_push, omni_push.Config(**SMALL_OMNI))
    view.apply({"w_Op": 3.0})
    view.step()
    view.reset()
    assert view.steps == 0
    assert float(view.controller.model.cost.weights["object_to_goal"].detach()) == pytest.approx(3.0)


def test_saved_omni_push_weights_run_through_aiflow_run(tmp_path):
    view = adapters.for_task(omni_push, omni_push.Config(**SMALL_OMNI))
    view.apply({"w_Op": 7.5, "noise_scale": 0.5})
    path = write_config_file(tmp_path / "view.conf", "omni-push", view.config_values())
    config = cli.build_config(omni_push, None, None, tmp_path, cli.read_config_file(path))
    assert config.weights[1] == 7.5 and config.noise_sigma == (0.2, 0.2, 0.4) and config.num_samples == 16
    assert omni_push.configured_cases(config)["box_A"].weights["w_Op"] == 7.5


def test_a_push_pull_weight_slider_reaches_the_stacked_m3p2i_cost():
    from aiflow.mppi.costs.push_pull import TERMS, StackedPushPullCost

    view = adapters.for_task(push_pull, push_pull.Config(**SMALL_PUSH_PULL))
    view.step()  # the planner's first tick makes push and pull M3P2I modes
    view.apply({"pull.object_to_goal": 9.0})
    column = TERMS.index("object_to_goal")
    stacked = [m for m in view.controller.model.cost.costs if isinstance(m, StackedPushPullCost)]
    assert stacked and float(stacked[0].weights[-1, column]) == 9.0  # the pull rows come last
    assert float(view.episodes.loop.registry.mode("pull").cost.weight_row[0, column]) == 9.0
    frame = view.snapshot(4)
    assert frame.modes == ["push", "pull"] and {"share/push", "share/pull", "belief/isAt(goal)"} <= set(frame.scalars)
    assert frame.rollouts.shape[0] == 8 and set(frame.rollout_modes.tolist()) == {0, 1}


def test_saved_push_pull_weights_run_through_aiflow_run(tmp_path):
    view = adapters.for_task(push_pull, push_pull.Config(**SMALL_PUSH_PULL))
    view.apply({"push.collision": 20.0})
    path = write_config_file(tmp_path / "view.conf", "push-pull", view.config_values())
    config = cli.build_config(push_pull, None, None, tmp_path, cli.read_config_file(path))
    weights = _push_pull.configured_weights(config)
    assert weights["push"]["collision"] == 20.0 and weights["pull"]["collision"] == 10.0
    assert config.skills == "multimodal" and config.configurations == "middle-corner"


def test_the_turn_sliders_reach_every_skills_cost_to_go_and_are_saved(tmp_path):
    view = adapters.for_task(push_pull, push_pull.Config(**SMALL_PUSH_PULL))
    view.step()
    view.apply({"turn_rate": 0.6, "turn_distance": 2.0})
    for skill in ("push", "place"):  # every skill that counts the turn; pull beside place does not
        to_go = view.episodes.loop.registry.mode(skill).cost.cost_to_go
        assert (to_go.turn_rate, to_go.turn_distance) == (0.6, 2.0)
    assert view.episodes.loop.registry.mode("pull").cost.cost_to_go.turn_rate == 0.0
    with pytest.raises(ValueError, match="turn_distance"):
        view.apply({"turn_distance": 0.1})  # within the position tolerance
    path = write_config_file(tmp_path / "view.conf", "push-pull", view.config_values())
    config = cli.build_config(push_pull, None, None, tmp_path, cli.read_config_file(path))
    assert (config.turn_rate, config.turn_distance) == (0.6, 2.0)


def test_the_pull_reach_slider_reaches_the_pulls_cost_to_go_and_is_saved(tmp_path):
    view = adapters.for_task(push_pull, push_pull.Config(**SMALL_PUSH_PULL))
    view.step()
    view.apply({"pull_reach_weight": 300.0})
    to_go = view.episodes.loop.registry.mode("pull").cost.cost_to_go
    assert to_go.reach_weight == 300.0 and to_go.reach_side == -1.0  # on place's contact point
    assert view.episodes.loop.registry.mode("push").cost.cost_to_go.reach_weight == 1000.0  # push keeps its own
    path = write_config_file(tmp_path / "view.conf", "push-pull", view.config_values())
    config = cli.build_config(push_pull, None, None, tmp_path, cli.read_config_file(path))
    assert config.pull_reach_weight == 300.0
    push_only = adapters.for_task(push_pull, push_pull.Config(**(SMALL_PUSH_PULL | {"skills": "push"})))
    assert "pull_reach_weight" not in push_only.config_values()


def test_the_pull_sets_view_has_place_sliders_and_keeps_pull_without_the_turn_term(tmp_path):
    view = adapters.for_task(push_pull, push_pull.Config(**(SMALL_PUSH_PULL | {"skills": "pull"})))
    view.step()
    view.apply({"place.collision": 20.0, "turn_rate": 0.6})
    registry = view.episodes.loop.registry
    assert registry.mode("place").cost.weights["collision"] == 20.0
    assert registry.mode("place").cost.cost_to_go.turn_rate == 0.6
    assert registry.mode("pull").cost.cost_to_go.turn_rate == 0.0  # pull beside place counts no turn
    path = write_config_file(tmp_path / "view.conf", "push-pull", view.config_values())
    config = cli.build_config(push_pull, None, None, tmp_path, cli.read_config_file(path))
    assert _push_pull.configured_weights(config)["place"]["collision"] == 20.0 and config.skills == "pull"


def test_saved_stacking_weights_are_a_dict_the_cli_parses(tmp_path):
    from tasks import stacking

    values = {"case": "shelf", "weights": {"w_d": 20.0, "w_p": 5.0}, "eta_bounds": (12.0, 24.0)}
    path = write_config_file(tmp_path / "view.conf", "stacking", values)
    config = cli.build_config(stacking, None, None, tmp_path, cli.read_config_file(path))
    assert config.weights == {"w_d": 20.0, "w_p": 5.0} and config.case == "shelf"
    assert tuple(config.eta_bounds) == (12.0, 24.0)
    with pytest.raises(cli.ConfigError, match="name:number pairs"):
        cli.build_config(stacking, None, None, tmp_path, ["weights=w_d"])


def test_the_view_supports_only_its_tasks():
    from tasks import diffdrive_push

    with pytest.raises(ValueError, match="supports omni-push, push-pull"):
        adapters.for_task(diffdrive_push, None)


def test_aiflow_view_rejects_a_task_it_does_not_support_before_any_work(capsys):
    assert cli.main(["view", "diffdrive-push"]) == 2
    assert "supports omni-push, push-pull" in capsys.readouterr().err


def test_aiflow_view_rejects_a_bad_port(capsys):
    assert cli.main(["view", "omni-push", "--port", "0"]) == 2
    assert "--port" in capsys.readouterr().err


def test_aiflow_run_reports_a_missing_config_file(tmp_path, capsys):
    assert cli.main(["run", "omni-push", "--config", str(tmp_path / "none.conf"), "--out", str(tmp_path)]) == 2
    assert "--config" in capsys.readouterr().err


def test_the_plotted_push_pull_cost_terms_add_up_to_the_skill_cost():
    view = adapters.for_task(push_pull, push_pull.Config(**SMALL_PUSH_PULL))
    for _ in range(3):
        view.step()
    rollout = view.controller.model.last_rollout
    one = type(rollout)(rollout.states[:1, 2:3], rollout.contact_forces[:1, 2:3])
    controls = view.controls[:1, 2:3]
    terms = view._term_costs("push", one, controls)
    total = float(view.episodes.loop.registry.mode("push").cost(one, controls).sum())
    assert set(terms) == set(view.episodes.loop.registry.mode("push").cost.weights)
    assert sum(terms.values()) == pytest.approx(total, rel=1e-5)


def test_an_arm_push_weight_slider_sets_a_thesis_weight_and_keeps_the_task_terms_weights():
    from tasks import arm_push

    view = adapters.for_task(arm_push, arm_push.Config(num_samples=8, horizon=2, rollout_threads=1))
    view.apply({"w_Op": 7.5})
    weights = view.controller.model.cost.weights
    assert float(weights["object_to_goal"].detach()) == pytest.approx(7.5)
    assert float(weights["tip_reach"].detach()) == pytest.approx(arm_push.Config.reach_weight)
    assert float(weights["object_height"].detach()) == pytest.approx(arm_push.Config.object_height_weight)
