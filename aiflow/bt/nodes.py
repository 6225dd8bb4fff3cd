"""Behaviour-tree leaves on top of py_trees: the prior node, and conditions / actions bound to callables."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import py_trees

from .adaptive import AdaptiveActionSelector, Selection

Status = py_trees.common.Status


class PriorNode(py_trees.behaviour.Behaviour):
    """Leaf that states a desired logical state instead of how to reach it.

    When ticked it sets the preference ``C`` of its factors (value 1 for the desired value) and runs adaptive
    action selection (Algorithm 2, :meth:`AdaptiveActionSelector.select`): SUCCESS when the state holds, RUNNING
    while an action is being executed (``execute(action_name)`` is called every tick it runs), FAILURE when no
    action can help.
    """

    def __init__(
        self,
        name: str,
        selector: AdaptiveActionSelector,
        goal: Mapping[str, bool],
        execute: Callable[[str], None],
    ) -> None:
        super().__init__(name)
        unknown = set(goal) - set(selector.symbolic.factor_index)
        if unknown:
            raise ValueError(f"goal: unknown factors {sorted(unknown)}; known: {selector.symbolic.factors}")
        self.selector = selector
        self.goal = dict(goal)
        self.execute = execute
        self.last: Selection | None = None

    def update(self) -> Status:
        self.last = self.selector.select(self.goal)
        if self.last.action is not None:
            self.execute(self.last.action)
        self.feedback_message = self.last.action or ""
        return self.last.status


class Condition(py_trees.behaviour.Behaviour):
    """Leaf returning SUCCESS when ``predicate()`` is true, else FAILURE."""

    def __init__(self, name: str, predicate: Callable[[], bool]) -> None:
        super().__init__(name)
        self.predicate = predicate

    def update(self) -> Status:
        return Status.SUCCESS if self.predicate() else Status.FAILURE


class Action(py_trees.behaviour.Behaviour):
    """Leaf that runs ``command()`` each tick and returns the status it reports (RUNNING while in progress)."""

    def __init__(self, name: str, command: Callable[[], Status]) -> None:
        super().__init__(name)
        self.command = command

    def update(self) -> Status:
        return self.command()
