"""Bad skills, goals and loop settings thrown at aiflow.tamp (found by an adversarial probe): each fails at the
boundary naming the argument, where an AttributeError came from inside or a goal of "yes" was read as True."""

from __future__ import annotations

import pytest
import torch

from aiflow.bt import ActionTemplate, AdaptiveActionSelector
from aiflow.tamp import AlternativesNode, PlannerControllerLoop, Skill, SkillRegistry

AT = "isAt(goal)"


def _observer(state):
    return {AT: torch.ones(1, dtype=torch.bool)}


def _registry() -> SkillRegistry:
    return SkillRegistry([Skill(ActionTemplate("push", postconditions={AT: True}), torch.nn.Identity, _observer)])


@pytest.mark.parametrize(
    ("build", "error", "match"),
    [
        (lambda: SkillRegistry(None), ValueError, "skills: expected a list of Skill"),
        (lambda: SkillRegistry(["push"]), ValueError, r"skills\[0\]: expected a Skill"),  # AttributeError before
        (lambda: SkillRegistry([Skill(ActionTemplate("push"), None, _observer)]), ValueError, "cost and observer"),
        (lambda: AlternativesNode("goal", None, {AT: True}), TypeError, "selector: expected an AdaptiveActionSelector"),
        (
            lambda: AlternativesNode("goal", AdaptiveActionSelector(_registry().symbolic_model()), {AT: "yes"}),
            ValueError,
            r"goal\['isAt\(goal\)'\]: expected a factor name mapped to True or False",
        ),
        (lambda: PlannerControllerLoop(_registry(), None, {AT: True}), TypeError, "controller: expected an M3P2I"),
        (lambda: PlannerControllerLoop(None, None, {AT: True}), TypeError, "registry: expected a SkillRegistry"),
        (lambda: PlannerControllerLoop(_registry(), None, {AT: True}, 2.5), ValueError, "planner_period: expected an"),
    ],
)
def test_bad_skills_goals_and_settings_are_named(build, error, match):
    with pytest.raises(error, match=match):
        build()
