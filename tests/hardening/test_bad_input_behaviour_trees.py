"""Bad templates, settings and leaves thrown at aiflow.bt (found by an adversarial probe): each fails at the
boundary naming the argument, where a truthy string was read as True, a string of factor names was split into
characters, or an AttributeError / KeyError came from deep inside."""

from __future__ import annotations

import pytest

from aiflow.bt import (
    Action,
    ActionTemplate,
    AdaptiveActionSelector,
    CallableSkill,
    Condition,
    PriorNode,
    SkillNode,
    SymbolicModel,
    set_state_transition,
)

FACTORS = ["isHolding(cube)", "isAt(goal)"]
PICK = ActionTemplate("pick(cube)", {}, {"isHolding(cube)": True})


def _selector() -> AdaptiveActionSelector:
    return AdaptiveActionSelector(SymbolicModel(FACTORS, [PICK]))


@pytest.mark.parametrize(
    ("build", "error", "match"),
    [
        # "yes" is truthy: the precondition was silently read as True
        (lambda: SymbolicModel(FACTORS, [ActionTemplate("a", {"isAt(goal)": "yes"}, {})]), ValueError,
         r"action 'a': preconditions\['isAt\(goal\)'\]: expected a factor name mapped to True or False"),
        (lambda: SymbolicModel(FACTORS, [ActionTemplate("a", {}, None)]), ValueError, "postconditions: expected a"),
        (lambda: SymbolicModel(FACTORS, [ActionTemplate(None, {}, {})]), ValueError, "str names"),
        # a string was iterated into one factor per character
        (lambda: SymbolicModel("ab", []), ValueError, "factors: expected a non-empty list of factor names"),
        (lambda: SymbolicModel(None, []), ValueError, "factors: expected a non-empty list"),
        (lambda: SymbolicModel(FACTORS, [], initial_states={"x": [0.5, 0.5]}), ValueError,
         "initial_states: unknown factor 'x'"),  # a KeyError before
        (lambda: SymbolicModel(FACTORS, [], observation_error=None), ValueError, "observation_error: expected a"),
        (lambda: AdaptiveActionSelector(None), TypeError, "symbolic: expected a SymbolicModel"),
        (lambda: AdaptiveActionSelector(SymbolicModel(FACTORS, []), confidence=None), ValueError, "confidence"),
        (lambda: set_state_transition("yes"), ValueError, "value: expected True or False"),
        (lambda: set_state_transition(True, success=None), ValueError, "success, keep: expected probabilities"),
    ],
)  # fmt: skip
def test_bad_models_and_selectors_are_named(build, error, match):
    with pytest.raises(error, match=match):
        build()


@pytest.mark.parametrize(
    ("build", "error", "match"),
    [
        (lambda s: PriorNode("n", None, {"isAt(goal)": True}, execute=print), TypeError, "selector: expected"),
        (lambda s: PriorNode("n", s, {"isAt(goal)": "yes"}, execute=print), ValueError, r"goal\['isAt\(goal\)'\]"),
        (lambda s: PriorNode("n", s, {"isAt(goal)": True}, execute=3), TypeError, "execute: expected a callable"),
        (lambda s: SkillNode(None), TypeError, "skill: expected a Skill"),
        (lambda s: CallableSkill("s", None), TypeError, "execute: expected a callable"),
        (lambda s: Condition("c", None), TypeError, "predicate: expected a callable"),
        (lambda s: Action("a", None), TypeError, "command: expected a callable"),
        (lambda s: s.observe(None), ValueError, "observed: expected a mapping"),
    ],
)
def test_bad_leaves_and_observations_are_named(build, error, match):
    with pytest.raises(error, match=match):
        build(_selector())
