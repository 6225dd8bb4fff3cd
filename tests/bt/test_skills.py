"""Skills run with the py_trees lifecycle: started once per activation, stopped once, stopped on preemption."""

import py_trees
import pytest

from aiflow.bt import ActionTemplate, AdaptiveActionSelector, CallableSkill, PriorNode, SkillNode, SymbolicModel

Status = py_trees.common.Status
REACH, HOLD = "isReachable(cube)", "isHolding(cube)"
SKILLS = [
    ActionTemplate("moveTo(cube)", {}, {REACH: True}),
    ActionTemplate("pick(cube)", {REACH: True, HOLD: False}, {HOLD: True}),
]


class RecordingSkill:
    def __init__(self, name, log, status=Status.RUNNING):
        self.name, self.log, self.status = name, log, status

    def start(self):
        self.log.append(("start", self.name))

    def update(self):
        self.log.append(("update", self.name))
        return self.status

    def stop(self):
        self.log.append(("stop", self.name))


def _prior_node(log):
    selector = AdaptiveActionSelector(SymbolicModel([REACH, HOLD], SKILLS))
    node = PriorNode("hold", selector, {HOLD: True}, skills=lambda name: RecordingSkill(name, log))
    return selector, node


def test_skill_is_started_once_and_stopped_once_when_the_selected_action_changes():
    log = []
    selector, node = _prior_node(log)
    for _ in range(3):
        selector.observe({REACH: False, HOLD: False})
        node.tick_once()
    selector.observe({REACH: True, HOLD: False})
    node.tick_once()
    assert log == [
        ("start", "moveTo(cube)"),
        ("update", "moveTo(cube)"),
        ("update", "moveTo(cube)"),
        ("update", "moveTo(cube)"),
        ("stop", "moveTo(cube)"),
        ("start", "pick(cube)"),
        ("update", "pick(cube)"),
    ]


def test_skill_is_stopped_when_the_goal_holds():
    log = []
    selector, node = _prior_node(log)
    selector.observe({REACH: True, HOLD: False})
    node.tick_once()
    selector.observe({REACH: True, HOLD: True})
    node.tick_once()
    assert node.status == Status.SUCCESS
    assert log[-1] == ("stop", "pick(cube)") and log.count(("stop", "pick(cube)")) == 1


def test_preemption_by_a_higher_priority_branch_stops_the_running_skill():
    log = []
    selector, node = _prior_node(log)
    emergency = {"on": False}
    safety = SkillNode(RecordingSkill("charge", log))
    safety_needed = py_trees.decorators.EternalGuard("battery low?", safety, condition=lambda: emergency["on"])
    root = py_trees.composites.Selector("root", memory=False, children=[safety_needed, node])
    selector.observe({REACH: False, HOLD: False})
    root.tick_once()
    assert log == [("start", "moveTo(cube)"), ("update", "moveTo(cube)")]
    emergency["on"] = True
    selector.observe({REACH: False, HOLD: False})
    before = len(log)
    root.tick_once()
    assert log[before:] == [("start", "charge"), ("update", "charge"), ("stop", "moveTo(cube)")]
    assert node.status == Status.INVALID
    emergency["on"] = False
    selector.observe({REACH: False, HOLD: False})
    root.tick_once()
    assert log[-3:] == [("stop", "charge"), ("start", "moveTo(cube)"), ("update", "moveTo(cube)")]


def test_a_finished_skill_is_stopped_and_restarted_on_the_next_activation():
    log = []
    node = SkillNode(RecordingSkill("wave", log, status=Status.SUCCESS))
    node.tick_once()
    node.tick_once()
    assert log == [("start", "wave"), ("update", "wave"), ("stop", "wave")] * 2


def test_execute_callable_is_called_every_tick_the_action_runs():
    calls = []
    selector = AdaptiveActionSelector(SymbolicModel([REACH, HOLD], SKILLS))
    node = PriorNode("hold", selector, {HOLD: True}, execute=calls.append)
    for _ in range(2):
        selector.observe({REACH: False, HOLD: False})
        node.tick_once()
    assert calls == ["moveTo(cube)", "moveTo(cube)"] and node.status == Status.RUNNING
    assert isinstance(node.runner.active, CallableSkill)


def test_prior_node_needs_exactly_one_of_execute_and_skills():
    selector = AdaptiveActionSelector(SymbolicModel([REACH, HOLD], SKILLS))
    with pytest.raises(ValueError, match="exactly one"):
        PriorNode("hold", selector, {HOLD: True})


def test_missing_skill_for_a_selected_action_is_named():
    selector = AdaptiveActionSelector(SymbolicModel([REACH, HOLD], SKILLS))
    node = PriorNode("hold", selector, {HOLD: True}, skills={"pick(cube)": RecordingSkill("pick(cube)", [])})
    selector.observe({REACH: False, HOLD: False})
    with pytest.raises(ValueError, match="no skill for action 'moveTo"):
        node.tick_once()
