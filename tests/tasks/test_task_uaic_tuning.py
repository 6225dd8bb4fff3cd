"""uaic-tuning at reduced size: metrics layout, tuned beats default on held-out goals, figure written."""

import json

import pytest

from tasks import uaic_tuning


@pytest.fixture(scope="module")
def metrics(tmp_path_factory):
    out = tmp_path_factory.mktemp("uaic_tuning")
    config = uaic_tuning.Config(trials=8, train_goals=8, batch_size=8, epochs=4, duration=0.4, out=str(out))
    result = uaic_tuning.run(config)
    result["_out"] = out
    return result


def test_metrics_report_the_loss_terms_of_both_controllers(metrics):
    for key in ("default", "tuned"):
        assert set(metrics[key]) == {"tracking_rmse", "overshoot", "loss", "final_error", "peak_torque"}
    assert metrics["train_steps"] == 4 and len(metrics["train_loss"]) == 4
    assert metrics["train_time_s"] > 0
    assert set(metrics["parameters"]["tuned"]) >= {"proportional_gain", "integral_gain", "derivative_gain"}
    json.dumps({k: v for k, v in metrics.items() if k != "_out"})  # serialisable as metrics.json
    assert (metrics["_out"] / "uaic_tuning.png").exists()


def test_tuned_controller_beats_the_default_on_held_out_goals(metrics):
    assert metrics["tuned"]["loss"] < metrics["default"]["loss"]
    assert metrics["loss_reduction"] > 0.1


def test_default_controller_is_the_collision_study_uaic():
    controller = uaic_tuning.default_controller(uaic_tuning.Config())
    assert float(controller.controller.proportional_gain[0, 0].detach()) == 250.0
    assert controller.controller.integral_limit.tolist() == [300.0, 100.0]
