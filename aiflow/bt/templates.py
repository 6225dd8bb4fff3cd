"""Symbolic skills with pre- and postconditions, compiled into a factorised categorical model.

Every logical state is a binary factor with states ``[true, false]`` (index 0 = true). An action template's
postconditions become per-factor transition matrices (an action that does not touch a factor leaves it unchanged
through the identity), its preconditions are checked by adaptive action selection (Algorithm 2).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from aiflow.discrete import CategoricalModel

TRUE, FALSE = 0, 1
IDLE = "idle"


def _probability(value, name: str, low: float, high: float, high_open: bool) -> float:
    """``value`` as a float in ``[low, high)`` (``high_open``) or ``(low, high]``; a ``ValueError`` naming it."""
    number = isinstance(value, int | float | np.floating) and not isinstance(value, bool)
    inside = number and ((low <= value < high) if high_open else (low < value <= high))
    if not inside:
        interval = f"[{low:g}, {high:g})" if high_open else f"({low:g}, {high:g}]"
        raise ValueError(f"{name}: expected a probability in {interval}, got {value!r}")
    return float(value)


def logical_conditions(value, name: str) -> dict[str, bool]:
    """``{factor name: True / False}``; a string value such as ``"no"`` (truthy) would be misread as True."""
    if not isinstance(value, Mapping):
        raise ValueError(f"{name}: expected a mapping {{factor name: True / False}}, got {value!r}")
    for factor, wanted in value.items():
        if not isinstance(factor, str) or not isinstance(wanted, bool | np.bool_):
            raise ValueError(f"{name}[{factor!r}]: expected a factor name mapped to True or False, got {wanted!r}")
    return {factor: bool(wanted) for factor, wanted in value.items()}


def set_state_transition(value: bool, success: float = 0.9, keep: float = 0.95) -> torch.Tensor:
    """``B`` of an action whose postcondition sets a binary factor to ``value``.

    Columns are the current state ``[true, false]``. For ``value = True`` this is the research's
    ``[[keep, success], [1 - keep, 1 - success]]``, e.g. moveTo ``[[.95, .9], [.05, .1]]``; mirrored for False.
    """
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"value: expected True or False, got {value!r}")
    for probability in (success, keep):
        number = isinstance(probability, int | float | np.floating) and not isinstance(probability, bool)
        if not (number and 0.0 < probability <= 1.0):
            raise ValueError(f"success, keep: expected probabilities in (0, 1], got {success!r}, {keep!r}")
    to_true = torch.tensor([[keep, success], [1.0 - keep, 1.0 - success]])
    return to_true if value else to_true.flip(0).flip(1)


@dataclass(frozen=True)
class ActionTemplate:
    """A symbolic skill: ``name``, ``preconditions`` and ``postconditions`` as ``{factor name: desired value}``.

    ``success`` is the probability that the postconditions are reached from the opposite state in one step,
    ``keep`` the probability that they stay true when they already hold (the research's moveTo: .9 and .95).
    """

    name: str
    preconditions: Mapping[str, bool] = field(default_factory=dict)
    postconditions: Mapping[str, bool] = field(default_factory=dict)
    success: float = 0.9
    keep: float = 0.95

    def missing_preconditions(self, logical_state: Mapping[str, bool]) -> dict[str, bool]:
        """The preconditions that do not hold in ``logical_state``."""
        return {f: v for f, v in self.preconditions.items() if logical_state[f] != v}


class SymbolicModel:
    """Binary logical-state factors and action templates, compiled to a :class:`CategoricalModel`.

    Plans are single actions (horizon 1, as in the research's BT planner); action index 0 is ``idle``, so ties in
    the expected free energy resolve towards doing nothing.

    Parameters
    ----------
    factors : names of the logical states, e.g. ``"isHolding(cube)"``.
    actions : the action templates (idle is added first).
    observation_error : the probability, assumed by the agent, that an observation of a factor is wrong:
        ``A = [[1 - e, e], [e, 1 - e]]`` (``e = 0``: ``A = I``).
    idle_drift : probability per step that a factor flips on its own (external agents): ``B_idle`` =
        ``[[1 - h, h], [h, 1 - h]]`` (``h = 0``: ``B_idle = I`` as in the research).
    """

    def __init__(
        self,
        factors: Sequence[str],
        actions: Sequence[ActionTemplate],
        observation_error: float = 0.0,
        idle_drift: float = 0.0,
        initial_states: Mapping[str, Sequence[float]] | None = None,
    ) -> None:
        if isinstance(factors, str) or not isinstance(factors, Sequence) or not factors:
            raise ValueError(f"factors: expected a non-empty list of factor names, got {factors!r}")
        if not all(isinstance(name, str) for name in factors):
            raise ValueError(f"factors: expected names (str), got {list(factors)}")
        if len(set(factors)) != len(factors):
            raise ValueError(f"factors: names must be unique, got {list(factors)}")
        observation_error = _probability(observation_error, "observation_error", 0.0, 0.5, high_open=True)
        idle_drift = _probability(idle_drift, "idle_drift", 0.0, 0.5, high_open=True)
        if isinstance(actions, str) or not isinstance(actions, Sequence):
            raise ValueError(f"actions: expected a list of ActionTemplate, got {actions!r}")
        for action in actions:
            if not isinstance(action, ActionTemplate) or not isinstance(action.name, str):
                raise ValueError(f"actions: expected ActionTemplate instances with str names, got {action!r}")
            logical_conditions(action.preconditions, f"action {action.name!r}: preconditions")
            logical_conditions(action.postconditions, f"action {action.name!r}: postconditions")
        names = [a.name for a in actions]
        if IDLE in names or len(set(names)) != len(names):
            raise ValueError(f"actions: names must be unique and not {IDLE!r}, got {names}")
        self.factors = list(factors)
        self.factor_index = {name: i for i, name in enumerate(self.factors)}
        self.actions = [ActionTemplate(IDLE), *actions]
        self.action_index = {a.name: i for i, a in enumerate(self.actions)}
        for action in self.actions:
            for name in (*action.preconditions, *action.postconditions):
                if name not in self.factor_index:
                    raise ValueError(f"action {action.name!r}: unknown factor {name!r}; known: {self.factors}")

        idle = torch.tensor([[1.0 - idle_drift, idle_drift], [idle_drift, 1.0 - idle_drift]])
        transitions, plans = [], torch.zeros(len(self.actions), 1, len(self.factors), dtype=torch.long)
        for f, name in enumerate(self.factors):
            controls = [idle]
            effects: dict[tuple, int] = {}
            for a, action in enumerate(self.actions):
                if name not in action.postconditions:
                    continue
                key = (action.postconditions[name], action.success, action.keep)
                if key not in effects:
                    effects[key] = len(controls)
                    controls.append(set_state_transition(*key))
                plans[a, 0, f] = effects[key]
            transitions.append(torch.stack(controls))
        error = observation_error
        likelihood = torch.tensor([[1.0 - error, error], [error, 1.0 - error]])
        initial = [torch.tensor([0.5, 0.5]) for _ in self.factors]
        for name, value in (initial_states or {}).items():
            if name not in self.factor_index:
                raise ValueError(f"initial_states: unknown factor {name!r}; known: {self.factors}")
            initial[self.factor_index[name]] = torch.as_tensor(value, dtype=torch.float32)
        likelihoods = [likelihood] * len(self.factors)
        self.model = CategoricalModel(likelihoods, transitions, initial_states=initial, plans=plans)

    def preference_vector(self, preferences: Mapping[str, Mapping[bool, float]]) -> torch.Tensor:
        """Raw ``C`` ``(F, 2)`` from ``{factor: {value: preference}}`` (unlisted entries are 0)."""
        C = torch.zeros(len(self.factors), 2)
        for name, values in preferences.items():
            for value, weight in values.items():
                C[self.factor_index[name], TRUE if value else FALSE] = weight
        return C

    def observation(self, observed: Mapping[str, bool | None]) -> torch.Tensor:
        """One-hot observation ``(1, F, 2)`` from ``{factor: True / False / None (missing)}``; unlisted = missing."""
        if not isinstance(observed, Mapping):
            raise ValueError(f"observed: expected a mapping {{factor name: True / False / None}}, got {observed!r}")
        unknown = set(observed) - set(self.factor_index)
        if unknown:
            raise ValueError(f"observed: unknown factors {sorted(unknown, key=repr)}")
        indices = torch.full((1, len(self.factors)), -1, dtype=torch.long)
        for name, value in observed.items():
            if value is not None and not isinstance(value, bool | np.bool_):
                # a string such as "no" is truthy: reading it as True would be a silent misreading
                raise ValueError(f"observed[{name!r}]: expected True, False or None (missing), got {value!r}")
            if value is not None:
                indices[0, self.factor_index[name]] = TRUE if value else FALSE
        return self.model.observation_from_indices(indices)
