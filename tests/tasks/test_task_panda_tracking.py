"""panda-tracking on a small, fast configuration: metric shapes and the AIC / u-AIC contrast of spec section 6."""

import dataclasses

import pytest

pytest.importorskip("newton")

from tasks import panda_tracking  # noqa: E402

SMALL = panda_tracking.Config(
    trials=2, duration=2.5, transient=0.5, push_start=0.2, push_duration=0.3, release=1.0, seed=3
)
KEYS = (
    "tracking_rmse",
    "velocity_rmse",
    "belief_rmse",
    "overshoot_after_release",
    "settling_time_after_release",
    "steady_state_error",
    "torque_growth_while_held",
)


@pytest.fixture(scope="module")
def metrics(tmp_path_factory):
    out = tmp_path_factory.mktemp("panda")
    result = panda_tracking.run(dataclasses.replace(SMALL, out=str(out)))
    return result, out


def test_metrics_have_per_joint_and_mean_entries_for_both_controllers(metrics):
    result, _ = metrics
    assert set(result) == {"aic", "uaic"}
    for controller in result.values():
        assert set(controller) == set(KEYS)
        for value in controller.values():
            assert len(value["per_joint"]) == 7
            assert value["mean"] == pytest.approx(sum(value["per_joint"]) / 7)


def test_uaic_tracks_the_sinusoid_and_the_aic_lags(metrics):
    result, _ = metrics
    assert result["uaic"]["tracking_rmse"]["mean"] < 0.01
    assert result["aic"]["tracking_rmse"]["mean"] > 10 * result["uaic"]["tracking_rmse"]["mean"]
    assert result["aic"]["velocity_rmse"]["mean"] > 10 * result["uaic"]["velocity_rmse"]["mean"]


def test_aic_overshoots_after_release_far_more_than_the_uaic(metrics):
    result, _ = metrics
    assert result["aic"]["overshoot_after_release"]["mean"] > 3 * result["uaic"]["overshoot_after_release"]["mean"]
    # the AIC's action integrates the error while held (wind-up), the u-AIC's does not grow
    assert result["aic"]["torque_growth_while_held"]["mean"] > 10 * abs(
        result["uaic"]["torque_growth_while_held"]["mean"]
    )


def test_figures_are_written(metrics):
    _, out = metrics
    assert (out / "tracking.png").stat().st_size > 0
    assert (out / "release.png").stat().st_size > 0


def test_inconsistent_timing_raises_value_error():
    with pytest.raises(ValueError, match="release"):
        panda_tracking.run(dataclasses.replace(SMALL, release=0.3))
