"""Algorithm 2 (adaptive action selection) and Algorithm 5 (alternatives): the thesis traces."""

import py_trees
import pytest

from aiflow.bt import ActionTemplate, AdaptiveActionSelector, PriorNode, SymbolicModel

Status = py_trees.common.Status
REACH, HOLD, FREE, PLACED = "isReachable(cube)", "isHolding(cube)", "isLocationFree(table)", "isPlacedAt(cube,table)"
SKILLS = [
    ActionTemplate("moveTo(cube)", {}, {REACH: True}),
    ActionTemplate("pick(cube)", {REACH: True, HOLD: False}, {HOLD: True}),
    ActionTemplate("place(cube,table)", {HOLD: True, FREE: True}, {PLACED: True, HOLD: False}),
    ActionTemplate("push(table)", {HOLD: False}, {FREE: True}),
    ActionTemplate("placeOnPlate()", {}, {HOLD: False}),
]


def selector() -> AdaptiveActionSelector:
    return AdaptiveActionSelector(SymbolicModel([REACH, HOLD, FREE, PLACED], SKILLS))


def test_example_10_move_to_then_pick():
    agent = selector()
    goal = {HOLD: True}
    agent.observe({REACH: False, HOLD: False, FREE: True, PLACED: False})
    first = agent.select(goal)
    assert (first.status, first.action) == (Status.RUNNING, "moveTo(cube)")
    assert first.rejected == ["pick(cube)"] and first.pushed == {REACH: True}
    assert agent.pushed == {REACH: {True: 2.0}}
    agent.observe({REACH: True, HOLD: False, FREE: True, PLACED: False})
    second = agent.select(goal)
    assert (second.status, second.action) == (Status.RUNNING, "pick(cube)")
    assert agent.pushed == {}  # the pushed precondition holds now and was removed
    agent.observe({REACH: True, HOLD: True, FREE: True, PLACED: False})
    assert agent.select(goal).status == Status.SUCCESS


def test_example_13_conflict_is_resolved_by_place_on_plate_push_pick_place():
    agent = selector()
    goal = {PLACED: True}
    world = {REACH: True, HOLD: True, FREE: False, PLACED: False}  # holding the cube, table occupied
    effects = {
        "placeOnPlate()": {HOLD: False},
        "push(table)": {FREE: True},
        "pick(cube)": {HOLD: True},
        "place(cube,table)": {PLACED: True, HOLD: False},
    }
    trace = []
    for _ in range(6):
        agent.observe(world)
        selection = agent.select(goal)
        if selection.status == Status.SUCCESS:
            break
        assert selection.status == Status.RUNNING
        if not trace:  # first tick: the conflict pushes C_free = [2, 0] and C_hold = [., 2]
            assert agent.pushed[FREE] == {True: 2.0}
            assert agent.pushed[HOLD][False] == 2.0
        trace.append(selection.action)
        world = {**world, **effects[selection.action]}
    assert trace == ["placeOnPlate()", "push(table)", "pick(cube)", "place(cube,table)"]
    assert selection.status == Status.SUCCESS


def test_failure_when_no_action_can_reach_the_goal():
    agent = AdaptiveActionSelector(SymbolicModel([REACH, HOLD], [ActionTemplate("moveTo(cube)", {}, {REACH: True})]))
    agent.observe({REACH: True, HOLD: False})
    assert agent.select({HOLD: True}).status == Status.FAILURE


def test_single_wrong_observation_does_not_flip_the_logical_state():
    """Example 12: with beliefs, one wrong observation does not trigger a wrong transition."""
    agent = AdaptiveActionSelector(
        SymbolicModel([REACH, HOLD, FREE, PLACED], SKILLS, observation_error=0.1, idle_drift=0.02)
    )
    steady = {REACH: True, HOLD: True, FREE: True, PLACED: False}
    for _ in range(5):
        agent.observe(steady)
    assert agent.logical_state[HOLD] is True
    agent.observe({**steady, HOLD: False})  # one wrong reading
    assert agent.logical_state[HOLD] is True
    assert agent.select({PLACED: True}).action == "place(cube,table)"
    # a purely reactive condition on the raw reading would have taken the pick branch instead


def test_alternative_plans_are_collected_until_none_is_left():
    at_goal = "isAt(goal)"
    model = SymbolicModel(
        [at_goal],
        [
            ActionTemplate("push(obj,goal)", {}, {at_goal: True}),
            ActionTemplate("pull(obj,goal)", {}, {at_goal: True}, success=0.8),
        ],
    )
    agent = AdaptiveActionSelector(model)
    agent.observe({at_goal: False})
    assert agent.alternatives({at_goal: True}) == ["push(obj,goal)", "pull(obj,goal)"]
    agent.observe({at_goal: True})
    assert agent.alternatives({at_goal: True}) == []


def test_prior_node_executes_the_selected_action_and_reports_running():
    agent = selector()
    executed = []
    node = PriorNode("prior", agent, {HOLD: True}, executed.append)
    agent.observe({REACH: False, HOLD: False, FREE: True, PLACED: False})
    node.tick_once()
    assert node.status == Status.RUNNING and executed == ["moveTo(cube)"]


def test_prior_node_rejects_unknown_factor():
    with pytest.raises(ValueError, match="unknown factors"):
        PriorNode("prior", selector(), {"isFlying": True}, print)


def test_unknown_factor_in_template_is_rejected():
    with pytest.raises(ValueError, match="unknown factor 'nope'"):
        SymbolicModel([REACH], [ActionTemplate("a", {"nope": True}, {})])


def _after_place(observation_error=0.2):
    model = SymbolicModel([REACH, HOLD, FREE, PLACED], SKILLS, observation_error=observation_error, idle_drift=0.02)
    agent = AdaptiveActionSelector(model)
    holding = {REACH: True, HOLD: True, FREE: True, PLACED: False}
    for _ in range(4):
        agent.observe(holding)
    assert agent.select({PLACED: True}).action == "place(cube,table)"
    return agent


def test_predicted_success_alone_does_not_reach_the_goal():
    """After place, the action model predicts success (0.9); a contradicting reading keeps the node observing."""
    agent = _after_place()
    agent.observe({REACH: True, HOLD: False, FREE: True, PLACED: False})  # place failed, read correctly
    selection = agent.select({PLACED: True})
    assert agent.logical_state[PLACED] is True  # the belief's argmax still says placed ...
    assert (selection.status, selection.action) == (Status.RUNNING, None)  # ... but the goal is not counted


def test_goal_is_reached_once_readings_confirm_it():
    agent = _after_place()
    agent.observe({REACH: True, HOLD: False, FREE: True, PLACED: True})
    assert agent.select({PLACED: True}).status == Status.SUCCESS


def test_goal_believed_but_unobservable_is_acted_towards():
    agent = AdaptiveActionSelector(
        SymbolicModel(
            [REACH, PLACED], [ActionTemplate("place", {}, {PLACED: True})], observation_error=0.1, idle_drift=0.02
        )
    )
    agent.observe({REACH: True, PLACED: True})
    for _ in range(10):  # away from the target: the placement drifts out of view
        agent.observe({REACH: True, PLACED: None})
    assert agent.logical_state[PLACED] is True
    assert agent.select({PLACED: True}).action == "place"


def test_without_the_evidence_requirement_the_belief_alone_decides():
    agent = _after_place()
    agent.require_evidence = False
    agent.observe({REACH: True, HOLD: False, FREE: True, PLACED: False})
    assert agent.select({PLACED: True}).status == Status.SUCCESS  # the false success the requirement prevents
