"""The stacking task: observers, cost equations, the skills' pre- and postconditions through the planner, a
disturbed run's plan sequence, the slot cost, and a short CLI run."""

import json
import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.bt import AdaptiveActionSelector
from aiflow.mppi.costs import stacking as costs
from physics.protocol import Rollout
from tasks import _stacking, cli, stacking
from tasks._newton_arm import effective_sample_bounds

GOAL = _stacking.GOAL


#: the hand pointing down (tool axis -z: pi about x), a top-grasp pose
DOWN = (1.0, 0.0, 0.0, 0.0)


def _state(ee, obj, fingers=0.04, quat=(0.0, 0.0, 0.0, 1.0), held=0.0, hand=DOWN) -> TensorDict:
    q = torch.zeros(1, 9)
    q[:, -2:] = fingers
    qd = torch.zeros(1, 9)
    grasp = torch.zeros(1, 8)
    grasp[:, 0] = held
    return TensorDict({"ee_pos": torch.tensor([ee]), "object_pos": torch.tensor([obj]), "q": q, "qd": qd,
                       "object_quat": torch.tensor([quat]), "grasp": grasp, "ee_quat": torch.tensor([hand])},
                      batch_size=(1,))  # fmt: skip


def _yaw_quat(yaw):
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def test_reach_is_observed_within_12_mm():
    near = _stacking.observe(_state((0.5, 0.15, 0.041), (0.5, 0.15, 0.03)))
    far = _stacking.observe(_state((0.5, 0.15, 0.043), (0.5, 0.15, 0.03)))
    assert bool(near[_stacking.REACHABLE]) and not bool(far[_stacking.REACHABLE])


def test_reach_stays_observed_up_to_the_capture_radius_once_reached():
    observer = _stacking.Observer()
    assert bool(observer(_state((0.5, 0.15, 0.04), (0.5, 0.15, 0.03)))[_stacking.REACHABLE])
    assert bool(observer(_state((0.5, 0.15, 0.048), (0.5, 0.15, 0.03)))[_stacking.REACHABLE])
    assert not bool(observer(_state((0.5, 0.15, 0.052), (0.5, 0.15, 0.03)))[_stacking.REACHABLE])
    assert not bool(observer(_state((0.5, 0.15, 0.048), (0.5, 0.15, 0.03)))[_stacking.REACHABLE])


def _tilted(angle):
    """The hand pointing down, then tilted by ``angle`` about the world x axis (tool axis ``-cos a e_z + ...``)."""
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))  # R_x(angle) R_x(pi): (x, y, z, w)


@pytest.mark.parametrize(("angle", "grasps", "reachable"), [
    (0.0, (1.0,), True), (math.radians(12), (1.0,), True), (math.radians(20), (1.0,), False),
    (math.radians(45), (1.0, 0.0), False), (math.radians(90), (1.0,), False), (math.radians(90), (1.0, 0.0), True),
    (math.radians(80), (1.0, 0.0), True), (math.radians(70), (1.0, 0.0), False),
])  # fmt: skip
def test_reach_needs_a_grasp_pose_the_plan_asks_for(angle, grasps, reachable):
    state = _state((0.5, 0.15, 0.035), (0.5, 0.15, 0.03), hand=_tilted(angle))
    error = min(float(_stacking.grasp_angle_error(state, psi)) for psi in grasps)
    assert error == pytest.approx(min(abs(angle - (1 - psi) * math.pi / 2) for psi in grasps), abs=1e-4)
    assert bool(_stacking.observe(state, grasps=grasps)[_stacking.REACHABLE]) is reachable


def test_the_shelf_observer_accepts_both_grasps_and_the_top_only_observer_the_top_one():
    assert _stacking.registry(True).skills["reach(A)"].observer.grasps == (1.0, 0.0)
    assert _stacking.registry(False).skills["reach(A)"].observer.grasps == (1.0,)


def test_a_hand_closed_past_the_cube_is_not_reachable():
    # fingers at 0.02 m each (0.04 m apart, the disturbed case's emptied hand): closing cannot grasp, reach again
    closed = _state((0.5, 0.15, 0.035), (0.5, 0.15, 0.03), fingers=0.02)
    assert not bool(_stacking.observe(closed)[_stacking.REACHABLE])
    holding = _state((0.5, 0.15, 0.035), (0.5, 0.15, 0.03), fingers=0.03)
    assert bool(_stacking.observe(holding)[_stacking.REACHABLE])


@pytest.mark.parametrize(("finger", "holding"), [(0.0295, True), (0.03, True), (0.0322, True), (0.0285, False),
                                                 (0.0330, False), (0.04, False)])  # fmt: skip
def test_hold_is_the_finger_distance_in_its_range(finger, holding):
    observed = _stacking.observe(_state((0.5, 0.15, 0.03), (0.5, 0.15, 0.03), fingers=finger))
    assert bool(observed[_stacking.HOLDING]) is holding


def test_fingers_passing_through_the_hold_range_hold_nothing():
    moving = _state((0.5, 0.15, 0.03), (0.5, 0.15, 0.03), fingers=0.03)
    moving["qd"][:, -2:] = -0.05
    assert not bool(_stacking.observe(moving)[_stacking.HOLDING])


def test_placed_needs_the_pose_within_tolerance_and_the_cube_released():
    target = _stacking.TARGET
    on_top = _state((0.5, -0.15, 0.2), target[:3], quat=_yaw_quat(math.pi / 2))
    assert bool(_stacking.observe(on_top)[_stacking.PLACED])  # a quarter turn looks the same
    still_held = _state((0.5, -0.15, 0.2), target[:3], held=1.0)
    assert not bool(_stacking.observe(still_held)[_stacking.PLACED])
    off = _state((0.5, -0.15, 0.2), (target[0] + 0.011, target[1], target[2]))
    assert not bool(_stacking.observe(off)[_stacking.PLACED])


def test_preplace_is_observed_above_cube_b():
    at = _state((0.5, -0.15, 0.2), _stacking.PREPLACE[:3], fingers=0.03, held=1.0)
    observed = _stacking.observe(at)
    assert bool(observed[_stacking.AT_PREPLACE]) and not bool(observed[_stacking.PLACED])


def _rollout(**states) -> Rollout:
    entries = {key: torch.as_tensor(value, dtype=torch.float32).reshape(1, 1, 1, -1) for key, value in states.items()}
    return Rollout(TensorDict(entries, batch_size=(1, 1, 1)), torch.zeros(1, 1, 1, 3))


def test_grasp_tilt_is_zero_for_the_grasp_psi_asks_for():
    down = (1.0, 0.0, 0.0, 0.0)  # 180 deg about x: the tool axis points down
    sideways = (0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4))  # tool axis along +x
    cube = (0.0, 0.0, 0.0, 1.0)
    for quat, top, side in ((down, 0.0, 1.0), (sideways, 1.0, 0.0)):
        rollout = _rollout(ee_quat=quat, object_quat=cube)
        assert float(costs.GraspTilt(1.0)(rollout, None)) == pytest.approx(top, abs=1e-6)
        assert float(costs.GraspTilt(0.0)(rollout, None)) == pytest.approx(side, abs=1e-6)


def test_symmetric_orientation_error_ignores_the_cubes_symmetry():
    target = torch.tensor([0.0, 0.0, 0.0, 1.0])
    quarter = torch.tensor(_yaw_quat(math.pi / 2))
    flipped = torch.tensor([1.0, 0.0, 0.0, 0.0])
    assert float(costs.symmetric_orientation_error(quarter, target)) == pytest.approx(0.0, abs=1e-6)
    assert float(costs.symmetric_orientation_error(flipped, target)) == pytest.approx(0.0, abs=1e-6)
    eighth = torch.tensor(_yaw_quat(math.pi / 4))
    expected = 2 * (1 - math.cos(math.pi / 4))  # x and y axes 45 deg off, z aligned
    assert float(costs.symmetric_orientation_error(eighth, target)) == pytest.approx(expected, abs=1e-5)


@torch.no_grad()
def test_skill_costs_follow_their_equations():
    w = costs.STACKING_WEIGHTS
    q = [0.0] * 7 + [0.02, 0.02]  # opening o = 0.5
    rollout = _rollout(ee_pos=(0.5, 0.15, 0.13), object_pos=(0.5, 0.15, 0.03), ee_quat=(1.0, 0.0, 0.0, 0.0),
                       object_quat=(0.0, 0.0, 0.0, 1.0), q=q)  # fmt: skip
    controls = torch.zeros(1, 1, 1, 8)
    controls[..., 0] = 0.5
    reach = costs.reach_cost(1.0, (0,))(rollout, controls)
    assert float(reach) == pytest.approx(w["w_d"] * 0.1 + w["w_g"] * 0.5 + w["w_v"] * 0.25, rel=1e-5)
    for held in (0.0, 1.0):
        grasped = _rollout(ee_pos=(0.5, 0.15, 0.13), object_pos=(0.5, 0.15, 0.03), q=q, grasp=[held] + [0.0] * 7)
        pick = costs.pick_cost()(grasped, controls)
        expected = w["w_close"] * (1 - held) + w["w_d"] * 0.1 + w["w_u"] * 0.25
        assert float(pick) == pytest.approx(expected, rel=1e-5)
    place = costs.place_cost()(rollout, controls)
    assert float(place) == pytest.approx(w["w_close"] * 0.5 + w["w_u"] * 0.25, rel=1e-5)
    pose = (0.5, 0.15, 0.0, 0.0, 0.0, 0.0, 1.0)
    preplace = costs.preplace_cost(pose, (0, 1))(rollout, controls)
    assert float(preplace) == pytest.approx(w["w_p"] * 0.03 + w["w_g"] * 0.5 + w["w_v"] * 0.25, rel=1e-5)


def test_bad_weights_and_psi_raise_named_errors():
    with pytest.raises(ValueError, match="weights"):
        costs.pick_cost({"w_unknown": 1.0})
    with pytest.raises(ValueError, match="psi"):
        costs.GraspTilt(2.0)


def _selector(multimodal: bool) -> AdaptiveActionSelector:
    """The planner of one episode, as the task's loop builds it."""
    model = _stacking.registry(multimodal).symbolic_model(_stacking.OBSERVATION_ERROR, _stacking.IDLE_DRIFT)
    return AdaptiveActionSelector(model)


def _first_action(selector, observed):
    selector.observe(observed)
    return selector.alternatives(GOAL)


def _observed(reach=False, hold=False, preplace=False, placed=False):
    return {_stacking.REACHABLE: reach, _stacking.HOLDING: hold, _stacking.AT_PREPLACE: preplace,
            _stacking.PLACED: placed}  # fmt: skip


def test_the_planner_chains_reach_pick_preplace_place_by_preconditions():
    selector = _selector(False)
    assert _first_action(selector, _observed()) == ["reach(A)"]
    assert _first_action(selector, _observed(reach=True)) == ["pick(A)"]
    assert _first_action(selector, _observed(reach=True, hold=True)) == ["prePlace(A)"]
    assert _first_action(selector, _observed(reach=True, hold=True, preplace=True)) == ["place(A)"]
    assert _first_action(selector, _observed(placed=True)) == []


def test_the_multimodal_planner_offers_top_and_side_reach():
    selector = _selector(True)
    assert sorted(_first_action(selector, _observed())) == ["reach(A)", "reachSide(A)"]
    assert _first_action(selector, _observed(reach=True)) == ["pick(A)"]


def test_a_disturbed_runs_plan_sequence_is_replayed():
    """Cube moved while reaching (reach again), then taken from the hand while pre-placing (reach, pick again)."""
    selector = _selector(False)
    observations = [_observed(), _observed(), _observed(reach=True), _observed(reach=True, hold=True),
                    _observed(), _observed(reach=True), _observed(reach=True, hold=True),
                    _observed(reach=True, hold=True, preplace=True), _observed(placed=True)]  # fmt: skip
    sequence = []
    for observed in observations:
        alternatives = _first_action(selector, observed)
        if alternatives and (not sequence or sequence[-1] != alternatives[0]):
            sequence.append(alternatives[0])
    assert sequence == ["reach(A)", "pick(A)", "prePlace(A)", "reach(A)", "pick(A)", "prePlace(A)", "place(A)"]


def test_the_slot_cost_scores_each_episode_with_its_skill():
    constant = [_Constant(1.0), _Constant(2.0), _Constant(3.0)]
    slot = _stacking.SkillSwitchCost(constant, episodes=3)
    slot.set_skills(torch.tensor([2, 0, 2]))
    rollout = Rollout(TensorDict({}, batch_size=(3, 4, 5)), torch.zeros(3, 4, 5, 1))
    out = slot(rollout, torch.zeros(3, 4, 5, 8))
    assert out.shape == (3, 4, 5)
    assert out[:, 0, 0].tolist() == [3.0, 1.0, 3.0]
    with pytest.raises(ValueError, match="skill"):
        slot.set_skills(torch.tensor([0, 3, 0]))


class _Constant(torch.nn.Module):
    def __init__(self, value):
        super().__init__()
        self.value = value

    def forward(self, rollout, controls):
        return torch.full(controls.shape[:3], self.value)


@pytest.mark.slow
def test_a_short_cli_run_writes_the_metrics(tmp_path):
    code = cli.main(["run", "stacking", "--trials", "2", "--out", str(tmp_path), "case=shelf", "samples_per_mode=4",
                     "horizon=2", "max_time_s=0.4", "gif=false"])  # fmt: skip
    assert code == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())["metrics"]["shelf"]
    assert {"success_rate", "position_error", "time_s", "replans", "mode_share", "trials"} <= set(metrics)
    assert metrics["trials"] == 2
    assert (tmp_path / "trajectory_shelf.png").exists() and (tmp_path / "actions_shelf.png").exists()


def test_the_ablation_gets_the_multimodal_total_and_the_other_cases_k_per_mode():
    config = stacking.Config()
    samples = {name: _stacking.case_samples(config, case) for name, case in _stacking.CASES.items()}
    k = config.samples_per_mode
    assert samples == {"vanilla": k, "disturbed": k, "shelf": k, "shelf-top": config.single_mode_factor * k}


def test_a_single_alternative_blends_with_the_per_mode_bounds_and_competing_ones_sharper():
    config = stacking.Config(samples_per_mode=8, horizon=2)
    loop, _ = _stacking.make_loop(config, _stacking.CASES["shelf"], trials=2)
    loop.tick_planners = lambda state: None
    loop.alternatives = [["reachSide(A)", "reach(A)"], ["pick(A)"]]
    loop.plan(None)
    controller = loop.controller
    lower, upper = controller.global_eta_bounds
    sharp = effective_sample_bounds(config.global_eta_bounds, 2 * 8)
    own = controller.eta_bounds
    assert lower.tolist() == pytest.approx([sharp[0], own[0]]) and upper.tolist() == pytest.approx([sharp[1], own[1]])
    assert controller.active.T.tolist() == [[True, True], [True, False]]
    assert [int(slot.skill[1]) for slot in loop.slots] == [loop.skill_names.index("pick(A)"), 1]


def test_the_effective_sample_bounds_are_counts_independent_of_k_and_clamped_to_the_samples():
    config = stacking.Config()
    for samples in (96, 192, 500):
        assert effective_sample_bounds(config.eta_bounds, samples) == (10.0, 20.0)
    assert effective_sample_bounds(config.eta_bounds, 16) == (10.0, 16.0)
    assert effective_sample_bounds((4.0, 10.0), 2 * 4) == (4.0, 8.0)
    with pytest.raises(ValueError, match="samples"):
        effective_sample_bounds(config.eta_bounds, 0)
