"""Skills and their registry: the plan interface between the Active Inference planner and M3P2I.

A skill ties one symbolic action (an :class:`aiflow.bt.ActionTemplate` with pre- and postconditions) to the cost
function that realises it in the motion planner, an observer that turns the continuous state into the logical
state the planner reasons about, and optional simulator behaviours switched on in the worlds of its mode (e.g.
suction when pulling). The registry maps the planner's action names to M3P2I modes (thesis Algorithm 4: "the
plan interface maps the first action of each plan to its cost function").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from torch import nn

from aiflow.bt import ActionTemplate, SymbolicModel
from aiflow.mppi.m3p2i import Mode

Observer = Callable[[TensorDict], Mapping[str, torch.Tensor]]


@dataclass(frozen=True)
class Skill:
    """``template``: the symbolic action; ``cost``: a factory ``() -> nn.Module`` of the mode's cost (called once,
    the module is kept while the skill is registered); ``observer``: ``state (E,) -> {factor: (E,) bool}``;
    ``behaviours``: simulator behaviours of the mode's worlds (and of the real world while the mode dominates)."""

    template: ActionTemplate
    cost: Callable[[], nn.Module]
    observer: Observer
    behaviours: Mapping[str, float] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.template.name


class SkillRegistry:
    """Action name -> :class:`Skill`; builds the symbolic model, the observations and the M3P2I modes."""

    def __init__(self, skills: Sequence[Skill]):
        if skills is None or isinstance(skills, str | Skill):
            raise ValueError(f"skills: expected a list of Skill, got {skills!r}")
        skills = list(skills)
        if not skills:
            raise ValueError("skills: expected at least one Skill")
        for i, skill in enumerate(skills):
            if not isinstance(skill, Skill) or not isinstance(skill.template, ActionTemplate):
                raise ValueError(f"skills[{i}]: expected a Skill of an ActionTemplate, got {skill!r}")
            if not callable(skill.cost) or not callable(skill.observer):
                raise ValueError(f"skills[{i}] ({skill.name!r}): cost and observer must be callables")
        names = [skill.name for skill in skills]
        if len(set(names)) != len(names):
            raise ValueError(f"skills: action names must be unique, got {names}")
        self.skills = {skill.name: skill for skill in skills}
        self._modes: dict[str, Mode] = {}
        factors: list[str] = []
        for skill in skills:
            for name in (*skill.template.preconditions, *skill.template.postconditions):
                if name not in factors:
                    factors.append(name)
        self.factors = factors

    @property
    def names(self) -> list[str]:
        return list(self.skills)

    def __getitem__(self, name: str) -> Skill:
        if name not in self.skills:
            raise KeyError(f"no skill {name!r}; registered: {self.names}")
        return self.skills[name]

    def symbolic_model(self, observation_error: float = 0.0, idle_drift: float = 0.0) -> SymbolicModel:
        """The planner's model over the skills' factors and action templates (``observation_error``,
        ``idle_drift``: :class:`aiflow.bt.SymbolicModel`)."""
        templates = [skill.template for skill in self.skills.values()]
        return SymbolicModel(self.factors, templates, observation_error, idle_drift)

    def observe(self, state: TensorDict) -> dict[str, torch.Tensor]:
        """Logical observations ``{factor: (E,) bool}`` from the continuous ``state`` (every distinct observer
        once)."""
        observed: dict[str, torch.Tensor] = {}
        seen = []
        for skill in self.skills.values():
            if any(skill.observer is other for other in seen):
                continue
            seen.append(skill.observer)
            observed.update(skill.observer(state))
        return observed

    def mode(self, name: str) -> Mode:
        """The M3P2I mode of skill ``name`` (its cost module is built once and reused)."""
        if name not in self._modes:
            skill = self[name]
            self._modes[name] = Mode(name, skill.cost(), dict(skill.behaviours))
        return self._modes[name]

    def modes(self, names: Sequence[str]) -> list[Mode]:
        return [self.mode(name) for name in names]

    def costs(self) -> list[nn.Module]:
        """The cost modules built so far (e.g. to update a moving obstacle's prediction)."""
        return [mode.cost for mode in self._modes.values()]
