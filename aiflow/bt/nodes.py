"""Behaviour-tree leaves on top of py_trees: the prior node, skill leaves, conditions / actions bound to callables."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import py_trees

from .adaptive import AdaptiveActionSelector, Selection
from .skills import Skill, SkillRunner, SkillSource, skill_factory
from .templates import logical_conditions

Status = py_trees.common.Status


class PriorNode(py_trees.behaviour.Behaviour):
    """Leaf that states a desired logical state instead of how to reach it.

    When ticked it sets the preference ``C`` of its factors (value 1 for the desired value) and runs adaptive
    action selection (Algorithm 2, :meth:`AdaptiveActionSelector.select`): SUCCESS when the state holds, RUNNING
    while an action is being executed, FAILURE when no action can help.

    The selected action runs as a :class:`~aiflow.bt.skills.Skill`: started when it is first selected, updated
    every tick it stays selected, stopped when another action is selected, when the goal holds, or when the node
    is halted (``terminate``: a higher-priority branch preempts it).

    Parameters
    ----------
    execute : ``execute(action_name)`` called every tick the action runs (wrapped as a
        :class:`~aiflow.bt.skills.CallableSkill`).
    skills : instead of ``execute``, a mapping or factory ``action name -> Skill``.
    """

    def __init__(
        self,
        name: str,
        selector: AdaptiveActionSelector,
        goal: Mapping[str, bool],
        execute: Callable[[str], object] | None = None,
        skills: SkillSource | None = None,
    ) -> None:
        super().__init__(name)
        if not isinstance(selector, AdaptiveActionSelector):
            raise TypeError(f"selector: expected an AdaptiveActionSelector, got {type(selector).__name__}")
        goal = logical_conditions(goal, "goal")
        unknown = set(goal) - set(selector.symbolic.factor_index)
        if unknown:
            raise ValueError(f"goal: unknown factors {sorted(unknown)}; known: {selector.symbolic.factors}")
        self.selector = selector
        self.goal = dict(goal)
        self.runner = SkillRunner(skill_factory(skills, execute))
        self.last: Selection | None = None

    def update(self) -> Status:
        self.last = self.selector.select(self.goal)
        if self.last.action is None:
            self.runner.halt()
        else:
            self.runner.run(self.last.action)  # a finished skill is stopped; the beliefs decide what comes next
        self.feedback_message = self.last.action or self._reason(self.last)
        return self.last.status

    def _reason(self, selection: Selection) -> str:
        """Why there is no action: the goal holds, is awaited, or no action can reach it (and what was tried)."""
        if selection.status == Status.SUCCESS:
            return "goal holds"
        if selection.status == Status.RUNNING:
            return "goal believed; waiting for observed evidence"
        tried = f"; rejected for missing preconditions: {selection.rejected}" if selection.rejected else ""
        return f"no action can reach {self.goal}{tried}"

    def terminate(self, new_status: Status) -> None:
        self.runner.halt()


class SkillNode(py_trees.behaviour.Behaviour):
    """Leaf running one :class:`~aiflow.bt.skills.Skill`: ``start`` on entry, ``update`` per tick, ``stop`` on exit."""

    def __init__(self, skill: Skill) -> None:
        if not all(callable(getattr(skill, method, None)) for method in ("start", "update", "stop")):
            raise TypeError(f"skill: expected a Skill (name, start, update, stop), got {type(skill).__name__}")
        super().__init__(skill.name)
        self.runner = SkillRunner(lambda _: skill)
        self.skill = skill

    def update(self) -> Status:
        return self.runner.run(self.skill.name)

    def terminate(self, new_status: Status) -> None:
        self.runner.halt()


class Condition(py_trees.behaviour.Behaviour):
    """Leaf returning SUCCESS when ``predicate()`` is true, else FAILURE."""

    def __init__(self, name: str, predicate: Callable[[], bool]) -> None:
        if not callable(predicate):
            raise TypeError(f"predicate: expected a callable () -> bool, got {predicate!r}")
        super().__init__(name)
        self.predicate = predicate

    def update(self) -> Status:
        return Status.SUCCESS if self.predicate() else Status.FAILURE


class Action(py_trees.behaviour.Behaviour):
    """Leaf that runs ``command()`` each tick and returns the status it reports (RUNNING while in progress)."""

    def __init__(self, name: str, command: Callable[[], Status]) -> None:
        if not callable(command):
            raise TypeError(f"command: expected a callable () -> Status, got {command!r}")
        super().__init__(name)
        self.command = command

    def update(self) -> Status:
        return self.command()
