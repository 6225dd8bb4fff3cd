import math

import pytest
import torch
from tensordict import TensorDict

from aiflow.mppi.costs import rollout_rows
from aiflow.mppi.costs.push_pull import PULL_WEIGHTS, PUSH_WEIGHTS, CostToGo, PushPullCost
from physics.protocol import Rollout

GOAL = (1.0, 0.0, 0.0)


def rollout(robot, obj, yaw=0.0, forces=(0.0, 0.0)):
    """One problem, one sample, one step."""
    states = TensorDict(
        {"robot_pos": torch.tensor(robot).view(1, 1, 1, 2), "object_pos": torch.tensor(obj).view(1, 1, 1, 2),
         "object_yaw": torch.tensor([yaw]).view(1, 1, 1, 1)},
        batch_size=(1, 1, 1),
    )  # fmt: skip
    return Rollout(states, torch.tensor(forces).view(1, 1, 1, 2))


def single(term, weight=1.0, **kwargs):
    return PushPullCost(GOAL, {term: weight}, **kwargs)


def value(cost, r, controls=(0.0, 0.0, 0.0)):
    return float(cost(r, torch.tensor(controls).view(1, 1, 1, 3)))


def test_distances_follow_the_spec():
    r = rollout((-1.0, 0.0), (0.0, 0.0))
    assert value(single("robot_to_object", 2.0), r) == pytest.approx(2.0)
    assert value(single("object_to_goal", 3.0), r) == pytest.approx(3.0)


@pytest.mark.parametrize("yaw, expected", [(0.0, 0.0), (math.pi / 2, 0.0), (math.pi / 4, 2 - math.sqrt(2)),
                                           (0.3, 2 - 2 * math.cos(0.3))])  # fmt: skip
def test_orientation_is_symmetric_for_the_square(yaw, expected):
    assert value(single("orientation"), rollout((-1.0, 0.0), (0.0, 0.0), yaw)) == pytest.approx(expected, abs=1e-6)


def test_push_alignment_is_zero_behind_the_object_and_pull_alignment_between_object_and_goal():
    behind, between = rollout((-0.5, 0.0), (0.0, 0.0)), rollout((0.5, 0.0), (0.0, 0.0))
    push, pull = single("push_alignment"), single("pull_alignment")
    assert value(push, behind) == pytest.approx(0.0, abs=1e-6) and value(push, between) == pytest.approx(2.0)
    assert value(pull, between) == pytest.approx(0.0, abs=1e-6) and value(pull, behind) == pytest.approx(2.0)
    source = single("push_alignment", margin=0.0)  # the research code's max(cos theta, 0)
    assert value(source, rollout((0.0, 0.5), (0.0, 0.0))) == pytest.approx(0.0, abs=1e-6)


def test_pull_actuation_penalises_only_inputs_towards_the_object():
    cost, r = single("pull_actuation"), rollout((0.45, 0.0), (0.0, 0.0))
    assert value(cost, r, (-0.3, 0.0, 0.0)) == pytest.approx(1.0)  # straight at the object
    assert value(cost, rollout((0.7, 0.0), (0.0, 0.0)), (-0.3, 0.0, 0.0)) == 0.0  # not yet near it: free
    assert value(cost, r, (0.3, 0.0, 0.0)) == pytest.approx(0.0)  # away from it
    assert value(cost, r, (0.0, 0.3, 0.0)) == pytest.approx(0.0, abs=1e-6)  # sideways


def test_dynamic_obstacle_uses_the_constant_velocity_prediction():
    cost = single("dynamic_obstacle", dt=0.5)
    cost.set_obstacle(torch.tensor([0.0, 1.0]), torch.tensor([0.0, -2.0]))  # at the robot after one step
    assert value(cost, rollout((0.0, 0.0), (3.0, 0.0))) == pytest.approx(1.0)


def test_collision_sums_obstacle_forces_of_robot_and_object():
    cost = single("collision", 10.0)
    assert value(cost, rollout((0.0, 0.0), (1.0, 0.0), forces=(0.5, 1.5))) == pytest.approx(20.0)


def test_unknown_terms_and_bad_weights_are_rejected():
    with pytest.raises(ValueError, match="unknown"):
        PushPullCost(GOAL, {"speed": 1.0})
    with pytest.raises(ValueError, match="weights"):
        PushPullCost(GOAL, {"collision": -1.0})
    with pytest.raises(ValueError, match="goal"):
        PushPullCost((1.0, 0.0), {"collision": 1.0})


def random_rollout(batch, samples, horizon, seed=0):
    g = torch.Generator().manual_seed(seed)
    states = TensorDict(
        {"robot_pos": torch.randn(batch, samples, horizon, 2, generator=g),
         "object_pos": torch.randn(batch, samples, horizon, 2, generator=g),
         "object_yaw": torch.randn(batch, samples, horizon, 1, generator=g)},
        batch_size=(batch, samples, horizon),
    )  # fmt: skip
    forces = torch.rand(batch, samples, horizon, 2, generator=g)
    return Rollout(states, forces), 0.5 * torch.randn(batch, samples, horizon, 3, generator=g)


@pytest.mark.parametrize("weights", [PUSH_WEIGHTS, PULL_WEIGHTS])
@pytest.mark.parametrize("speed_limit", [None, CostToGo(speed_weight=20.0, max_speed=0.3, speed_distance=1.5),
                                         CostToGo(speed_weight=5.0, max_speed=0.2)])  # fmt: skip
def test_fused_kernel_equals_the_torch_terms(weights, speed_limit):
    cost = PushPullCost((0.8, -0.3, 0.4), weights, actuation_distance=2.0, cost_to_go=speed_limit)
    cost.set_obstacle(torch.tensor([[0.1, 0.2], [-0.5, 0.3]]), torch.tensor([[0.3, 0.0], [0.0, -0.2]]))
    rollout, controls = random_rollout(2, 32, 6)
    torch.testing.assert_close(cost(rollout, controls), cost.reference(rollout, controls), atol=1e-4, rtol=1e-4)


def test_stacked_modes_are_scored_in_one_call_as_each_mode_alone():
    push, pull = PushPullCost(GOAL, PUSH_WEIGHTS), PushPullCost(GOAL, PULL_WEIGHTS)
    push.set_obstacle(torch.tensor([0.2, 0.1]), torch.tensor([0.0, 0.3]))
    pull.set_obstacle(torch.tensor([-0.4, 0.5]), torch.tensor([0.1, 0.0]))
    stacked = PushPullCost.stack([push, pull], rows=2)
    rollout, controls = random_rollout(4, 16, 5, seed=1)
    expected = torch.cat([push.reference(rollout_rows(rollout, slice(0, 2)), controls[:2]),
                          pull.reference(rollout_rows(rollout, slice(2, 4)), controls[2:])])  # fmt: skip
    torch.testing.assert_close(stacked(rollout, controls), expected, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="share"):
        PushPullCost.stack([push, PushPullCost((0.0, 0.0, 0.0), PULL_WEIGHTS)], rows=2)


def test_new_weights_of_a_member_reach_the_stacked_cost_and_are_validated():
    push, pull = PushPullCost(GOAL, PUSH_WEIGHTS), PushPullCost(GOAL, PULL_WEIGHTS)
    stacked = PushPullCost.stack([push, pull], rows=2)
    rollout, controls = random_rollout(4, 16, 5, seed=2)
    stacked(rollout, controls)
    pull.set_weights({**PULL_WEIGHTS, "object_to_goal": 9.0})
    assert pull.weights["object_to_goal"] == 9.0
    expected = torch.cat([push.reference(rollout_rows(rollout, slice(0, 2)), controls[:2]),
                          pull.reference(rollout_rows(rollout, slice(2, 4)), controls[2:])])  # fmt: skip
    torch.testing.assert_close(stacked(rollout, controls), expected, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="unknown"):
        pull.set_weights({"speed": 1.0})


def test_cost_to_go_is_the_time_to_drive_round_to_the_contact_point_and_carry_the_object():
    push = CostToGo(side=-1.0, time_weight=2.0, robot_speed=0.5, transport_speed=0.25, contact=0.45)
    pull = CostToGo(side=1.0, time_weight=2.0, robot_speed=0.5, transport_speed=0.25, contact=0.45)
    goal = torch.tensor(GOAL)
    behind = rollout((-0.45, 0.0), (0.0, 0.0))  # at push's contact point, 1 m from the goal
    assert float(push.terminal(behind, goal)) == pytest.approx(2.0 * 1.0 / 0.25, rel=1e-5)
    # pull: half way round the object first (R pi at 0.5 m/s), then the same carry
    assert float(pull.terminal(behind, goal)) == pytest.approx(2.0 * (0.45 * math.pi / 0.5 + 4.0), rel=1e-5)
    far = rollout((-1.0, 0.0), (0.0, 0.0))  # radial part |rho - R|
    assert float(push.terminal(far, goal)) == pytest.approx(2.0 * (0.55 / 0.5 + 4.0), rel=1e-5)
    assert float(CostToGo().terminal(far, goal)) == 0.0  # all weights 0: no terminal cost
    faded = CostToGo(side=1.0, time_weight=2.0, robot_speed=0.5, transport_speed=0.25, tolerance=0.5, fade=0.25)
    # 1 m from the goal, 0.5 m beyond the tolerance: the whole approach; 0.6 m: 0.1 / 0.25 of it
    assert float(faded.terminal(behind, goal)) == pytest.approx(float(pull.terminal(behind, goal)), rel=1e-5)
    near = rollout((0.0, 0.0), (0.4, 0.0))
    expected = 2.0 * (0.4 * (0.05 + 0.45 * math.pi) / 0.5 + 0.6 / 0.25)
    assert float(faded.terminal(near, goal)) == pytest.approx(expected, rel=1e-4)


def test_reach_penalises_a_contact_point_outside_the_free_space_and_speed_is_limited_near_the_object():
    goal = torch.tensor(GOAL)
    reach = CostToGo(side=-1.0, reach_weight=10.0, contact=0.45, bound=0.3)
    assert float(reach.terminal(rollout((0.0, 0.5), (0.0, 0.0)), goal)) == pytest.approx(10.0 * 0.15, rel=1e-5)
    assert float(reach.terminal(rollout((0.0, 0.5), (0.5, 0.0)), goal)) == pytest.approx(0.0, abs=1e-6)
    limit = CostToGo(speed_weight=4.0, max_speed=0.3, speed_distance=0.5)
    controls = torch.tensor([0.4, 0.3, 0.0]).view(1, 1, 1, 3)  # 0.5 m/s
    assert float(limit.running(rollout((0.45, 0.0), (0.0, 0.0)), controls)) == pytest.approx(4.0 * 0.2, rel=1e-5)
    assert float(limit.running(rollout((0.8, 0.0), (0.0, 0.0)), controls)) == 0.0  # not carrying: free
    assert CostToGo().running(rollout((0.45, 0.0), (0.0, 0.0)), controls) is None


def test_the_reach_term_fades_out_near_the_goal_with_the_approach():
    """0.3 m from the goal, 0.15 m beyond the tolerance of a 0.6 m fade: a quarter of the reach penalty (the contact
    point swings with every small move of the object there; unfaded it held a box beside a wall 0.2 m short)."""
    goal = torch.tensor(GOAL)
    near = rollout((0.0, 0.0), (1.0, 0.3))  # contact point (1.0, 0.75): 0.5 + 0.25 outside the bound 0.5
    unfaded = CostToGo(side=-1.0, reach_weight=10.0, contact=0.45, bound=0.5)
    faded = CostToGo(side=-1.0, reach_weight=10.0, contact=0.45, bound=0.5, fade=0.6, tolerance=0.15)
    assert float(unfaded.terminal(near, goal)) == pytest.approx(10.0 * 0.75, rel=1e-5)
    assert float(faded.terminal(near, goal)) == pytest.approx(10.0 * 0.75 * 0.25, rel=1e-5)


def test_the_stacked_cost_applies_each_members_cost_to_go():
    ctg = {"push": CostToGo(side=-1.0, time_weight=1.0, speed_weight=2.0, max_speed=0.1),
           "pull": CostToGo(side=1.0, time_weight=3.0, transport_speed=0.3)}  # fmt: skip
    push = PushPullCost(GOAL, PUSH_WEIGHTS, cost_to_go=ctg["push"])
    pull = PushPullCost(GOAL, PULL_WEIGHTS, cost_to_go=ctg["pull"])
    stacked = PushPullCost.stack([push, pull], rows=1)
    generator = torch.Generator().manual_seed(0)
    states = TensorDict(
        {"robot_pos": torch.rand(2, 3, 4, 2, generator=generator),
         "object_pos": torch.rand(2, 3, 4, 2, generator=generator),
         "object_yaw": torch.rand(2, 3, 4, 1, generator=generator)},
        batch_size=(2, 3, 4),
    )  # fmt: skip
    r = Rollout(states, torch.zeros(2, 3, 4, 2))
    controls = torch.rand(2, 3, 4, 3, generator=generator)
    rows = [rollout_rows(r, slice(i, i + 1)) for i in range(2)]
    expected = torch.cat([push(rows[0], controls[:1]), pull(rows[1], controls[1:])])
    assert torch.allclose(stacked(r, controls), expected, atol=1e-5)
    expected_terminal = torch.cat([push.terminal(rows[0]), pull.terminal(rows[1])])
    assert torch.allclose(stacked.terminal(r), expected_terminal, atol=1e-5)
    assert torch.allclose(push.reference(rows[0], controls[:1]), push(rows[0], controls[:1]), atol=1e-5)


@pytest.mark.parametrize("rows", [1, 37])
def test_the_stacked_terminal_is_each_members_terminal_exactly(rows):
    """One pass with per-row parameters gives each member's own terminal cost bit for bit (fade on and off, reach
    with and without a finite bound, a member without terminal cost)."""
    to_go = [CostToGo(side=-1.0, time_weight=30.0, reach_weight=1000.0, bound=0.9, fade=0.6, tolerance=0.15),
             CostToGo(side=1.0, time_weight=30.0, transport_speed=0.3, speed_weight=20.0, max_speed=0.3),
             CostToGo(side=1.0, reach_weight=5.0),  # reach without a finite bound: no terminal cost
             CostToGo(),
             CostToGo(side=-1.0, time_weight=30.0, tolerance=0.15, turn_rate=0.3, turn_distance=1.2),
             CostToGo(side=1.0, time_weight=30.0, turn_rate=0.5),
             CostToGo(side=-1.0, time_weight=30.0, wall_bound=1.25, reach_weight=1000.0, bound=1.05),
             CostToGo(side=1.0, time_weight=30.0, wall_bound=1.25, reach_weight=1000.0, bound=1.05,
                      reach_side=-1.0),
             CostToGo(side=-1.0, time_weight=30.0, tolerance=0.15, turn_rate=0.3, turn_distance=1.2,
                      concurrent_turn=True)]  # fmt: skip
    members = [PushPullCost(GOAL, PUSH_WEIGHTS if i % 2 == 0 else PULL_WEIGHTS, cost_to_go=c)
               for i, c in enumerate(to_go)]  # fmt: skip
    stacked = PushPullCost.stack(members, rows=rows)
    generator = torch.Generator().manual_seed(rows)
    n = len(members) * rows
    states = TensorDict(
        {"robot_pos": 3 * torch.rand(n, 9, 5, 2, generator=generator) - 1.5,
         "object_pos": 3 * torch.rand(n, 9, 5, 2, generator=generator) - 1.5,
         "object_yaw": torch.rand(n, 9, 5, 1, generator=generator)},
        batch_size=(n, 9, 5),
    )  # fmt: skip
    r = Rollout(states, torch.zeros(n, 9, 5, 2))
    expected = torch.cat([m.terminal(rollout_rows(r, slice(i * rows, (i + 1) * rows))) for i, m in enumerate(members)])
    assert torch.equal(stacked.terminal(r), expected)
    members[3].cost_to_go = CostToGo(time_weight=2.0)  # a member's new cost-to-go is seen
    expected = torch.cat([m.terminal(rollout_rows(r, slice(i * rows, (i + 1) * rows))) for i, m in enumerate(members)])
    assert torch.equal(stacked.terminal(r), expected)


def test_the_cost_to_go_counts_the_time_to_turn_the_yaw_home_near_the_goal():
    goal = torch.tensor(GOAL)
    turn = CostToGo(side=-1.0, time_weight=2.0, tolerance=0.1, turn_rate=0.5, turn_distance=0.6)
    base = CostToGo(side=-1.0, time_weight=2.0, tolerance=0.1)
    at_goal = rollout((0.5, 0.0), (0.95, 0.0), yaw=0.2)  # within the tolerance: the whole turn counts
    extra = float(turn.terminal(at_goal, goal)) - float(base.terminal(at_goal, goal))
    assert extra == pytest.approx(2.0 * 0.2 / 0.5, rel=1e-5)
    symmetric = rollout((0.5, 0.0), (0.95, 0.0), yaw=math.pi / 2 - 0.2)  # the square turned the other way
    assert float(turn.terminal(symmetric, goal)) == pytest.approx(float(turn.terminal(at_goal, goal)), rel=1e-5)
    half_way = rollout((0.0, 0.0), (0.65, 0.0), yaw=0.2)  # 0.35 m from the goal: half of the ramp 0.6 -> 0.1
    extra = float(turn.terminal(half_way, goal)) - float(base.terminal(half_way, goal))
    assert extra == pytest.approx(0.5 * 2.0 * 0.2 / 0.5, rel=1e-4)
    far = rollout((-0.5, 0.0), (0.0, 0.0), yaw=0.2)  # beyond turn_distance: no turn term
    assert float(turn.terminal(far, goal)) == pytest.approx(float(base.terminal(far, goal)), rel=1e-6)
    everywhere = CostToGo(side=-1.0, time_weight=2.0, turn_rate=0.5)  # infinite turn distance
    extra = float(everywhere.terminal(far, goal)) - float(CostToGo(side=-1.0, time_weight=2.0).terminal(far, goal))
    assert extra == pytest.approx(2.0 * 0.2 / 0.5, rel=1e-5)
    with pytest.raises(ValueError, match="turn_distance"):
        CostToGo(turn_rate=0.5, tolerance=0.2, turn_distance=0.1)
    with pytest.raises(ValueError, match="turn_rate"):
        CostToGo(turn_rate=-1.0)


def test_the_turn_terms_gradient_is_the_time_weight_over_the_turn_rate():
    """d C_T / d psi_O = w_time n sign(d) / omega_s (the rest of the cost-to-go does not depend on the yaw)."""
    turn = CostToGo(side=-1.0, time_weight=3.0, tolerance=0.1, turn_rate=0.25, turn_distance=0.6)
    for yaw, near, sign in ((0.2, 1.0, 1.0), (-0.3, 1.0, -1.0)):
        r = rollout((0.5, 0.0), (0.95, 0.0), yaw=yaw)
        r.states["object_yaw"].requires_grad_(True)
        turn.terminal(r, torch.tensor(GOAL)).sum().backward()
        assert float(r.states["object_yaw"].grad) == pytest.approx(3.0 * near * sign / 0.25, rel=1e-5)
    r = rollout((0.0, 0.0), (0.65, 0.0), yaw=0.2)  # half way along the ramp
    r.states["object_yaw"].requires_grad_(True)
    turn.terminal(r, torch.tensor(GOAL)).sum().backward()
    assert float(r.states["object_yaw"].grad) == pytest.approx(3.0 * 0.5 / 0.25, rel=1e-4)


def test_the_concurrent_turn_counts_the_hypot_of_carry_and_turn_time():
    """With ``concurrent_turn`` the carry and the turn take time together: ``C_T = w_time (tau_a + sqrt(tau_c^2 +
    tau_turn^2))`` (robot at the contact point: ``tau_a = 0``); without a yaw error it is the serial cost."""
    goal = torch.tensor(GOAL)
    kwargs = dict(side=-1.0, time_weight=2.0, tolerance=0.1, turn_rate=0.5, turn_distance=0.6, transport_speed=0.5)
    serial, concurrent = CostToGo(**kwargs), CostToGo(**kwargs, concurrent_turn=True)
    r = rollout((0.2, 0.0), (0.65, 0.0), yaw=0.2)  # 0.35 m out: carry 0.7 s, ramp 0.5, turn 0.5 * 0.2 / 0.5 = 0.2 s
    assert float(serial.terminal(r, goal)) == pytest.approx(2.0 * (0.7 + 0.2), rel=1e-5)
    assert float(concurrent.terminal(r, goal)) == pytest.approx(2.0 * math.hypot(0.7, 0.2), rel=1e-5)
    square = rollout((0.2, 0.0), (0.65, 0.0), yaw=0.0)
    assert float(concurrent.terminal(square, goal)) == pytest.approx(float(serial.terminal(square, goal)), rel=1e-5)
    symmetric = rollout((0.2, 0.0), (0.65, 0.0), yaw=-math.pi / 2 + 0.2)
    assert float(concurrent.terminal(symmetric, goal)) == pytest.approx(float(concurrent.terminal(r, goal)), rel=1e-5)


def test_the_concurrent_turns_yaw_gradient_is_scaled_by_the_turns_share_of_the_time():
    """d C_T / d psi_O = w_time (tau_turn / sqrt(tau_c^2 + tau_turn^2)) n sign(d) / omega_s: a yaw error costs
    little while the carry is long, almost the serial slope once the turn dominates."""
    concurrent = CostToGo(side=-1.0, time_weight=2.0, tolerance=0.1, turn_rate=0.5, turn_distance=0.6,
                          transport_speed=0.5, concurrent_turn=True)  # fmt: skip
    for yaw, sign in ((0.2, 1.0), (-0.3, -1.0)):
        r = rollout((0.2, 0.0), (0.65, 0.0), yaw=yaw)
        r.states["object_yaw"].requires_grad_(True)
        concurrent.terminal(r, torch.tensor(GOAL)).sum().backward()
        turn = 0.5 * abs(yaw) / 0.5
        expected = 2.0 * turn / math.hypot(0.7, turn) * 0.5 * sign / 0.5
        assert float(r.states["object_yaw"].grad) == pytest.approx(expected, rel=1e-4)


def test_the_drive_round_takes_the_far_side_where_a_wall_blocks_the_near_one():
    """Box 0.2 m below a wall (the circle of R = 0.45 about it crosses the free-space bound 1.0 above it), robot
    on its goal side at angle 0, push's contact point at 141 deg (itself a little beyond the bound, y = 1.08): the
    shorter arc (ccw, 141 deg) passes the wall, so the drive round is the longer one (cw, 219 deg); without a
    wall, or away from it, the shorter one."""
    goal = torch.tensor(GOAL)
    free = CostToGo(side=-1.0, time_weight=2.0, robot_speed=0.5, transport_speed=0.25, contact=0.45)
    walled = CostToGo(side=-1.0, time_weight=2.0, robot_speed=0.5, transport_speed=0.25, contact=0.45, wall_bound=1.0)
    box = (0.0, 0.8)
    short = math.pi - math.atan2(0.8, 1.0)
    carry = math.hypot(1.0, 0.8) / 0.25
    beside = rollout((0.45, 0.8), box)
    assert float(free.terminal(beside, goal)) == pytest.approx(2.0 * (0.45 * short / 0.5 + carry), rel=1e-5)
    assert float(walled.terminal(beside, goal)) == pytest.approx(2.0 * (0.45 * (2 * math.pi - short) / 0.5 + carry),
                                                                 rel=1e-5)  # fmt: skip
    clear = rollout((0.45, 0.0), (0.0, 0.0))  # the circle stays 0.55 m inside every wall
    assert float(walled.terminal(clear, goal)) == pytest.approx(float(free.terminal(clear, goal)), rel=1e-6)
    # in a corner both arcs pass a wall: the shorter one (the reach term says the contact point is out of reach)
    corner = rollout((-0.8 + 0.45 / math.sqrt(2), -0.8 + 0.45 / math.sqrt(2)), (-0.8, -0.8))
    assert float(walled.terminal(corner, goal)) == pytest.approx(float(free.terminal(corner, goal)), rel=1e-6)
    with pytest.raises(ValueError, match="wall_bound"):
        CostToGo(wall_bound=0.0)


def test_the_gradient_of_the_drive_round_points_the_robot_the_open_way():
    """At the contact radius the approach changes by w_time / v_R per metre along the circle: with the wall above,
    the cost falls as the robot moves down (round the far side), without it as the robot moves up."""
    goal = torch.tensor(GOAL)
    slopes = {}
    for wall in (math.inf, 1.0):
        to_go = CostToGo(side=-1.0, time_weight=2.0, robot_speed=0.5, contact=0.45, wall_bound=wall)
        r = rollout((0.45, 0.8), (0.0, 0.8))
        r.states["robot_pos"].requires_grad_(True)
        to_go.terminal(r, goal).sum().backward()
        slopes[wall] = float(r.states["robot_pos"].grad[0, 0, 0, 1])
    assert slopes[math.inf] == pytest.approx(-2.0 / 0.5, rel=1e-4)
    assert slopes[1.0] == pytest.approx(2.0 / 0.5, rel=1e-4)


def test_the_reach_term_can_check_a_successors_contact_point():
    """A pull that hands over to a push (reach_side = -1) is charged for the push's contact point behind the
    object, not its own between object and goal."""
    goal = torch.tensor(GOAL)
    own = CostToGo(side=1.0, reach_weight=10.0, contact=0.45, bound=0.3)
    successor = CostToGo(side=1.0, reach_weight=10.0, contact=0.45, bound=0.3, reach_side=-1.0)
    ahead = rollout((0.0, 0.5), (0.2, 0.0))  # pull's point (0.65, 0) 0.35 out, push's (-0.25, 0) inside
    behind = rollout((0.0, 0.5), (-0.2, 0.0))  # pull's point (0.25, 0) inside, push's (-0.65, 0) 0.35 out
    assert float(own.terminal(ahead, goal)) == pytest.approx(3.5, rel=1e-5)
    assert float(successor.terminal(ahead, goal)) == pytest.approx(0.0, abs=1e-6)
    assert float(own.terminal(behind, goal)) == pytest.approx(0.0, abs=1e-6)
    assert float(successor.terminal(behind, goal)) == pytest.approx(3.5, rel=1e-5)
    with pytest.raises(ValueError, match="reach_side"):
        CostToGo(reach_side=0.5)


@pytest.mark.parametrize("rows", [1, 5])
def test_the_fused_cost_to_go_equals_the_torch_reference(rows):
    """The one-launch terminal cost (no gradient, float32) against the torch evaluation, on every kind of member
    (fade, reach with and without a bound, turn with a finite and an infinite distance, walls, a successor's contact
    point, the concurrent turn), at random final states across the free space and beyond it."""
    from aiflow.mppi.costs.push_pull import _cost_to_go_rows, _stacked_cost_to_go, _stacked_cost_to_go_reference

    to_go = (CostToGo(side=-1.0, time_weight=30.0, reach_weight=1000.0, bound=0.9, fade=0.6, tolerance=0.15),
             CostToGo(side=1.0, time_weight=30.0, transport_speed=0.3, speed_weight=20.0, max_speed=0.3),
             CostToGo(side=-1.0, time_weight=30.0, tolerance=0.15, turn_rate=0.3, turn_distance=1.2),
             CostToGo(side=1.0, time_weight=30.0, turn_rate=0.5),
             CostToGo(side=-1.0, time_weight=30.0, wall_bound=1.25, reach_weight=1000.0, bound=1.05),
             CostToGo(side=1.0, time_weight=30.0, wall_bound=1.0, reach_weight=1000.0, bound=1.05,
                      reach_side=-1.0),
             CostToGo(side=-1.0, time_weight=30.0, tolerance=0.15, turn_rate=0.3, turn_distance=1.2,
                      concurrent_turn=True))  # fmt: skip
    table = _cost_to_go_rows(to_go, rows, torch.device("cpu"))
    generator = torch.Generator().manual_seed(rows)
    n = len(to_go) * rows
    states = TensorDict(
        {"robot_pos": 3 * torch.rand(n, 400, 3, 2, generator=generator) - 1.5,
         "object_pos": 3 * torch.rand(n, 400, 3, 2, generator=generator) - 1.5,
         "object_yaw": 6 * torch.rand(n, 400, 3, 1, generator=generator) - 3},
        batch_size=(n, 400, 3),
    )  # fmt: skip
    r = Rollout(states, torch.zeros(n, 400, 3, 2))
    goal = torch.tensor([0.6, -0.4, 0.3])
    fused = _stacked_cost_to_go(table, r, goal)
    reference = _stacked_cost_to_go_reference(table, r, goal)
    close = torch.isclose(fused, reference, rtol=1e-5, atol=1e-3)
    # where a final state lies within rounding of an arc's wall crossing the two may pick different arcs
    assert float(close.float().mean()) > 0.9995, int((~close).sum())
    torch.testing.assert_close(fused[close], reference[close], rtol=1e-5, atol=1e-3)
    r.states["robot_pos"].requires_grad_(True)  # a gradient asked for: the torch evaluation
    assert torch.equal(_stacked_cost_to_go(table, r, goal).detach(), reference)
