"""Skills: what a behaviour-tree action does while it runs, with a start and a stop.

A skill is started when the tree begins executing its action, updated every tick it keeps running, and stopped
when it finishes or is preempted (a higher-priority branch takes over, the selected action changes, the tree is
halted). This is the hook a task-and-motion-planning layer needs: a skill that, on ``start()``, switches the
controller to its cost (e.g. an MPPI cost mode) and, on ``stop()``, releases it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol, runtime_checkable

import py_trees

Status = py_trees.common.Status


@runtime_checkable
class Skill(Protocol):
    """What a behaviour-tree node runs: ``start()`` once per activation, ``update()`` each tick, ``stop()`` once."""

    name: str

    def start(self) -> None:
        """Begin executing (select the controller's mode, send the first command)."""

    def update(self) -> Status:
        """Advance one tick; RUNNING while in progress, SUCCESS / FAILURE when the skill has finished."""

    def stop(self) -> None:
        """Finish or abort (release the controller's mode); called once after each ``start()``."""


class CallableSkill:
    """A skill from a plain callable ``execute(name)`` called every tick it runs (RUNNING until stopped).

    This is the ``execute=callable`` form of :class:`aiflow.bt.PriorNode` (e.g. ``world.request``); ``start`` and
    ``stop`` do nothing.
    """

    def __init__(self, name: str, execute: Callable[[str], object]) -> None:
        if not callable(execute):
            raise TypeError(f"execute: expected a callable execute(action_name), got {execute!r}")
        self.name = name
        self.execute = execute

    def start(self) -> None:
        pass

    def update(self) -> Status:
        self.execute(self.name)
        return Status.RUNNING

    def stop(self) -> None:
        pass


SkillSource = Mapping[str, Skill] | Callable[[str], Skill]


def skill_factory(
    skills: SkillSource | None = None, execute: Callable[[str], object] | None = None
) -> Callable[[str], Skill]:
    """``action name -> Skill`` from a mapping, a factory, or a per-tick callable (exactly one of them)."""
    if (skills is None) == (execute is None):
        raise ValueError("skills, execute: expected exactly one (a name -> Skill mapping or factory, or a callable)")
    if execute is not None:
        if not callable(execute):
            raise TypeError(f"execute: expected a callable execute(action_name), got {execute!r}")
        return lambda name: CallableSkill(name, execute)
    if isinstance(skills, Mapping):
        table = dict(skills)

        def lookup(name: str) -> Skill:
            if name not in table:
                raise ValueError(f"skills: no skill for action {name!r}; known: {sorted(table)}")
            return table[name]

        return lookup
    return skills


class SkillRunner:
    """Runs at most one skill at a time and keeps its lifecycle: start once, update per tick, stop once."""

    def __init__(self, factory: Callable[[str], Skill]) -> None:
        self.factory = factory
        self.active: Skill | None = None
        self.active_name: str | None = None

    def run(self, name: str) -> Status:
        """Tick the skill for action ``name``, starting it (and stopping another one) if it is not the active one.

        A skill that reports SUCCESS or FAILURE is stopped; asking for it again starts a new activation.
        """
        if self.active_name != name:
            self.halt()
            self.active, self.active_name = self.factory(name), name
            self.active.start()
        status = self.active.update()
        if status != Status.RUNNING:
            self.halt()
        return status

    def halt(self) -> None:
        """Stop the active skill, if any."""
        if self.active is not None:
            active, self.active, self.active_name = self.active, None, None
            active.stop()
