"""arm-push: the thesis cost terms on hand-made rollouts, and the task end to end on a tiny configuration."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from physics.protocol import Rollout
from tasks import _bounds, arm_push
from tasks._newton_arm import (
    ObjectHeight,
    TipAlignment,
    TipReach,
    TipTurn,
    arm_push_cost,
    final_cost,
    quaternion_yaw,
    tool_axis,
)

DOWN = [1.0, 0.0, 0.0, 0.0]  # rotation by pi about x: the tool z axis points down


def rollout_of(tip, quat, obj, obj_quat=(0.0, 0.0, 0.0, 1.0)) -> Rollout:
    states = TensorDict(
        {
            "ee_pos": torch.tensor(tip).view(1, 1, 1, 3),
            "ee_quat": torch.tensor(quat).view(1, 1, 1, 4),
            "object_pos": torch.tensor(obj).view(1, 1, 1, 3),
            "object_quat": torch.tensor(obj_quat).view(1, 1, 1, 4),
        },
        (1, 1, 1),
    )
    return Rollout(states, torch.zeros(1, 1, 1, 2))


def test_cost_terms_vanish_with_the_object_at_the_goal_and_the_tip_at_push_height_pointing_down():
    cost = arm_push_cost(torch.tensor([0.6, 0.0, 0.0]), push_height=0.04)
    at_goal = rollout_of([0.6 - 0.07, 0.0, 0.04], DOWN, [0.6, 0.0, 0.05])
    terms = cost.term_values(at_goal, torch.zeros(1, 1, 1, 7))[0, 0, 0]
    values = dict(zip(cost.names, terms.tolist(), strict=True))
    assert values["tip_to_object"] == pytest.approx(0.07, abs=1e-6)
    for name in ("object_to_goal", "object_orientation", "tool_tilt", "tip_height"):
        assert values[name] == pytest.approx(0.0, abs=1e-5), name


@torch.no_grad()
def test_cost_grows_with_tilt_height_misalignment_and_goal_distance():
    cost = arm_push_cost(torch.tensor([0.8, 0.0, 0.0]), push_height=0.04)
    zero = torch.zeros(1, 1, 1, 7)
    base = float(cost(rollout_of([0.53, 0.0, 0.04], DOWN, [0.6, 0.0, 0.05]), zero))
    tilted = [math.cos(0.15), 0.0, math.sin(0.15), 0.0]  # 0.3 rad about y after pointing down
    assert float(cost(rollout_of([0.53, 0.0, 0.04], tilted, [0.6, 0.0, 0.05]), zero)) > base + 0.1
    assert float(cost(rollout_of([0.53, 0.0, 0.10], DOWN, [0.6, 0.0, 0.05]), zero)) == pytest.approx(
        base + 8 * 0.06, abs=1e-4
    )
    assert float(cost(rollout_of([0.67, 0.0, 0.04], DOWN, [0.6, 0.0, 0.05]), zero)) == pytest.approx(
        base + 0.8 * 2, abs=1e-4
    )
    assert float(cost(rollout_of([0.43, 0.0, 0.04], DOWN, [0.5, 0.0, 0.05]), zero)) == pytest.approx(
        base + 16 * 0.1, abs=1e-4
    )


def test_the_alignment_fades_out_inside_the_fade_band_and_is_the_thesis_term_beyond_it():
    goal = torch.tensor([0.6, 0.0, 0.0])
    zero = torch.zeros(1, 1, 1, 7)
    plain, faded = TipAlignment(goal), TipAlignment(goal, fade=(0.01, 0.02))
    # tip in front of the object (between it and the goal): cos alpha + 1 = 2 whatever the distance to the goal
    for distance, factor in ((0.05, 1.0), (0.02, 1.0), (0.015, 0.5), (0.008, 0.0), (0.004, 0.0)):
        rollout = rollout_of([0.6 - distance + 0.07, 0.0, 0.04], DOWN, [0.6 - distance, 0.0, 0.05])
        assert float(plain(rollout, zero)) == pytest.approx(2.0, abs=1e-5)
        assert float(faded(rollout, zero)) == pytest.approx(2.0 * factor, abs=1e-4), distance
    # inside the band the gradient along the object-to-goal distance is the term over the band's width
    obj = torch.tensor([0.585, 0.0, 0.05], requires_grad=True)
    rollout = rollout_of([0.655, 0.0, 0.04], DOWN, [0.0, 0.0, 0.0])
    rollout.states["object_pos"] = obj.view(1, 1, 1, 3)
    faded(rollout, zero).sum().backward()
    # d/dx_O of (2 (d - r_0) / (r_1 - r_0)) with d = 0.6 - x_O (cos alpha is constant on the line): -2 / 0.01
    assert float(obj.grad[0]) == pytest.approx(-200.0, rel=1e-3)
    with pytest.raises(ValueError, match="fade"):
        TipAlignment(goal, fade=(0.02, 0.01))


def test_the_reach_term_is_zero_within_its_radius_and_the_distance_beyond_it_with_a_unit_gradient():
    term, zero = TipReach(0.1), torch.zeros(1, 1, 1, 7)
    assert float(term(rollout_of([0.5 + 0.08, 0.0, 0.04], DOWN, [0.5, 0.0, 0.05]), zero)) == 0.0
    tip = torch.tensor([0.5 + 0.09, 0.12, 0.04], requires_grad=True)
    rollout = rollout_of([0.0, 0.0, 0.0], DOWN, [0.5, 0.0, 0.05])
    rollout.states["ee_pos"] = tip.view(1, 1, 1, 3)
    value = term(rollout, zero)
    assert float(value.detach()) == pytest.approx(0.15 - 0.1, abs=1e-6)
    value.sum().backward()
    torch.testing.assert_close(tip.grad, torch.tensor([0.6, 0.8, 0.0]))  # the unit vector from the object
    with pytest.raises(ValueError, match="radius"):
        TipReach(-0.01)


def test_the_object_height_term_is_the_distance_off_the_rest_height_with_its_sign_as_gradient():
    term, zero = ObjectHeight(0.05), torch.zeros(1, 1, 1, 7)
    assert float(term(rollout_of([0.4, 0.0, 0.04], DOWN, [0.5, 0.0, 0.05]), zero)) == pytest.approx(0.0, abs=1e-7)
    for z, expected, slope in ((0.0707, 0.0207, 1.0), (-0.3, 0.35, -1.0)):  # tipped onto an edge; off the table
        obj = torch.tensor([0.5, 0.0, z], requires_grad=True)
        rollout = rollout_of([0.4, 0.0, 0.04], DOWN, [0.0, 0.0, 0.0])
        rollout.states["object_pos"] = obj.view(1, 1, 1, 3)
        value = term(rollout, zero)
        assert float(value.detach()) == pytest.approx(expected, abs=1e-6)
        value.sum().backward()
        torch.testing.assert_close(obj.grad, torch.tensor([0.0, 0.0, slope]))


def test_the_object_height_dead_band_ignores_the_table_contacts_sink_and_counts_beyond_it():
    term, zero = ObjectHeight(0.05, margin=0.01), torch.zeros(1, 1, 1, 7)
    for z, expected in ((0.0445, 0.0), (0.0545, 0.0), (0.0707, 0.0107), (-0.3, 0.34)):  # sunk, lifted, tipped, off
        assert float(term(rollout_of([0.4, 0.0, 0.04], DOWN, [0.5, 0.0, z]), zero)) == pytest.approx(expected, abs=1e-6)
    with pytest.raises(ValueError, match="margin"):
        ObjectHeight(0.05, margin=-0.01)


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def test_the_turn_term_is_the_tips_distance_from_the_face_point_whose_push_turns_the_box_to_its_goal_yaw():
    goal = torch.tensor([0.6, 0.0, 0.0])

    def turn(goal, **kwargs):
        return TipTurn(goal, contact=0.065, offset=0.03, angles=(0.05, 0.1), goal_radius=0.01, **kwargs)

    term, zero = turn(goal), torch.zeros(1, 1, 1, 7)
    # the box at the goal turned -0.3 rad: it must turn counter-clockwise, so behind its -x face (in the box
    # frame; normal m = -x, t = e_z x m = -y) the push goes in at +b t = -0.03 along y of the box frame (a push
    # along +x there has the torque (r x F)_z = -r_y = +0.03: counter-clockwise)
    yaw = -0.3
    c, s = math.cos(yaw), math.sin(yaw)
    local = torch.tensor([-0.065, -0.03])
    target = [0.6 + c * local[0] - s * local[1], s * local[0] + c * local[1]]
    at_target = rollout_of([float(target[0]), float(target[1]), 0.04], DOWN, [0.6, 0.0, 0.05], yaw_quat(yaw))
    assert float(term(at_target, zero)) == pytest.approx(0.0, abs=1e-6)
    behind = rollout_of([0.6 - 0.08 * c, -0.08 * s, 0.04], DOWN, [0.6, 0.0, 0.05], yaw_quat(yaw))  # centre line
    assert float(term(behind, zero)) == pytest.approx(math.hypot(0.015, 0.03), abs=1e-5)
    # the other sign of the error (the goal yaw beyond the box's): the mirror points; the nearest is the -y face's
    # at (-0.03, -0.065) in the box frame (the -x face's is 6 cm away)
    clockwise = turn(torch.tensor([0.6, 0.0, -0.6]))
    assert float(clockwise(at_target, zero)) == pytest.approx(math.hypot(0.035, 0.035), abs=1e-5)
    # faded out from 0.1 rad of error to 0.05 (half at 0.075), zero below
    near_yaw = turn(torch.tensor([0.6, 0.0, yaw + 0.075]))
    assert float(near_yaw(behind, zero)) == pytest.approx(0.5 * float(term(behind, zero)), rel=1e-3)
    assert float(turn(torch.tensor([0.6, 0.0, yaw + 0.04]))(behind, zero)) == 0.0
    # 1 cm short of the goal along +y (d = r_g): the face behind it (normal -y) costs no detour, the -x face's
    # point k = 0.1 (its push is across the goal direction), the nearer of those counts
    ccw = turn(torch.tensor([0.6, 0.0, 0.3]))
    short = (0.6, -0.01, 0.05)
    assert float(ccw(rollout_of([0.63, -0.01 - 0.065, 0.04], DOWN, short), zero)) == pytest.approx(0.0, abs=1e-6)
    assert float(ccw(rollout_of([0.6 - 0.065, -0.01 - 0.03, 0.04], DOWN, short), zero)) == pytest.approx(0.1, abs=1e-5)
    with pytest.raises(ValueError, match="offset"):
        TipTurn(goal, 0.065, 0.0, (0.05, 0.1), 0.01)
    with pytest.raises(ValueError, match="angles"):
        TipTurn(goal, 0.065, 0.03, (0.1, 0.05), 0.01)
    with pytest.raises(ValueError, match="detour"):
        TipTurn(goal, 0.065, 0.03, (0.05, 0.1), 0.01, detour=-1.0)


def test_the_task_cost_adds_reach_and_object_height_to_the_thesis_terms_only_when_asked():
    goal = torch.tensor([0.6, 0.0, 0.0])
    assert len(arm_push_cost(goal, 0.04).names) == len(arm_push.WEIGHT_NAMES)  # the thesis's six by default
    cost = arm_push_cost(goal, 0.04, alignment_fade=(0.01, 0.02), reach=(8.0, 0.1), object_height=(50.0, 0.05))
    assert cost.names[-2:] == ["tip_reach", "object_height"]
    weights = cost.weights
    assert float(weights["tip_reach"]) == pytest.approx(8.0) and float(weights["object_height"]) == pytest.approx(50.0)
    obj, _ = arm_push.OBJECTS["long_box"]
    assert arm_push.footprint_radius(obj) == pytest.approx(math.hypot(0.08, 0.04))
    assert arm_push.rest_height(obj) == pytest.approx(0.04)


def test_quaternion_helpers_and_the_thesis_final_cost():
    yaw = torch.tensor([0.3])
    quat = torch.stack([torch.zeros(1), torch.zeros(1), torch.sin(yaw / 2), torch.cos(yaw / 2)], -1)
    assert float(quaternion_yaw(quat)) == pytest.approx(0.3, abs=1e-6)
    torch.testing.assert_close(tool_axis(torch.tensor(DOWN)), torch.tensor([0.0, 0.0, -1.0]))
    goal = torch.tensor([[0.6, 0.1, 0.0]])
    value = final_cost(torch.tensor([[0.61, 0.08, 0.05]]), torch.tensor([0.2]), goal)
    assert float(value) == pytest.approx(1.5 * 0.03 + 0.01 * 0.2, abs=1e-6)


def test_the_effective_sample_bounds_are_counts_independent_of_the_sample_budget_and_clamped_to_it():
    # a share of K (the former 5-10 %) averaged 25-50 samples at K = 500 and the push stalled short of the goal
    for samples in (100, 500, 2000):
        assert arm_push.effective_sample_bounds((5, 10), samples) == (5.0, 10.0)
    assert arm_push.effective_sample_bounds((5, 10), 8) == (5.0, 8.0)
    assert arm_push.effective_sample_bounds((6, 9), 4) == (4, 4)


def test_an_effective_sample_range_whose_minimum_exceeds_its_maximum_is_refused_naming_both():
    with pytest.raises(ValueError, match="eta_min.*eta_max"):
        _bounds.check(arm_push.Config(eta_min=12.0, eta_max=10.0))


@pytest.mark.slow
def test_arm_push_runs_end_to_end_and_writes_metrics_figures_and_a_gif(tmp_path):
    from tasks.cli import main

    args = [
        "run",
        "arm-push",
        "--out",
        str(tmp_path),
        "--trials",
        "1",
        "cases=single",
        "num_samples=8",
        "horizon=3",
        "max_time_s=0.8",  # the approach (0.6 s), then MPPI
    ]
    assert main(args) == 0
    record = json.loads((tmp_path / "metrics.json").read_text())
    metrics = record["metrics"]
    for case in ("single_rot0", "single_rot90"):
        assert metrics[case]["episodes"] == 1
        assert math.isfinite(metrics[case]["final_cost"]) and metrics[case]["final_cost"] > 0
        assert metrics[case]["thesis_final_cost"] in (0.029, 0.03)
    assert (tmp_path / "trajectory_single_rot0.png").stat().st_size > 0
    assert (tmp_path / "run_single_rot0.gif").stat().st_size > 0


@pytest.mark.slow
def test_the_five_objects_case_runs_with_and_without_the_approach(tmp_path):
    from tasks.cli import main

    small = ["cases=objects", "objects=cube", "num_samples=8", "horizon=3", "rollout_threads=1"]
    for approach, seconds in (("False", "0.12"), ("True", "1.0")):
        out = tmp_path / approach
        args = ["run", "arm-push", "--out", str(out), "--trials", "1", *small]
        assert main([*args, f"objects_approach={approach}", f"objects_max_time_s={seconds}"]) == 0
        metrics = json.loads((out / "metrics.json").read_text())["metrics"]["object_cube"]
        assert metrics["episodes"] == 3 and math.isfinite(metrics["final_cost"])
        assert math.isfinite(metrics["solver_ms_median"])  # MPPI ran after the approach
