"""arm-fault at reduced size (shorter goal segments, one arm): the shapes the thesis reports (Table 3.1)."""

import pytest

from tasks import arm_fault


@pytest.fixture(scope="module")
def metrics(tmp_path_factory):
    out = tmp_path_factory.mktemp("arm_fault")
    config = arm_fault.Config(trials=1, segment=1.0, final_segment=3.0, out=str(out))  # fault at 2 s
    return arm_fault.run(config), out, config


@pytest.mark.slow
def test_metrics_have_the_required_keys_per_fault_and_mode(metrics):
    result, out, _ = metrics
    for fault in ("encoder_freeze", "camera_bias"):
        for mode in ("recovery", "no_recovery"):
            entry = result[fault][mode]
            assert {"e_ss", "rmse", "detection_delay_s", "false_alarms"} <= set(entry)
            assert len(entry["e_ss"]) == 2 and len(entry["rmse"]) == 2
    assert (out / "joint_response.png").exists() and (out / "normalised_distance.png").exists()


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["encoder_freeze", "camera_bias"])
def test_fault_is_detected_within_half_a_second_without_false_alarms(metrics, fault):
    result, _, _ = metrics
    for mode in ("recovery", "no_recovery"):
        assert result[fault][mode]["detection_delay_s"] is not None
        assert 0 <= result[fault][mode]["detection_delay_s"] <= 0.5
        assert result[fault][mode]["false_alarms"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("fault, sensor", [("encoder_freeze", 0), ("camera_bias", 2)])
def test_faulty_sensor_is_isolated(metrics, fault, sensor):
    result, _, _ = metrics
    assert result[fault]["recovery"]["isolated_sensor"] == [sensor]


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["encoder_freeze", "camera_bias"])
def test_recovery_reaches_a_10x_smaller_steady_state_error(metrics, fault):
    result, _, _ = metrics
    recovered = max(abs(e) for e in result[fault]["recovery"]["e_ss"])
    not_recovered = max(abs(e) for e in result[fault]["no_recovery"]["e_ss"])
    assert 10 * recovered <= not_recovered
