"""Adaptive action selection with preconditions and conflicts through dynamic priors (Algorithm 2), and the
search for alternative plans (Algorithm 5)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import py_trees
import torch

from .templates import IDLE, TRUE, SymbolicModel

GOAL_PREFERENCE = 1.0
PUSHED_PREFERENCE = 2.0


@dataclass
class Selection:
    """Outcome of one call of Algorithm 2: the BT status, the action to execute (or None) and what happened."""

    status: py_trees.common.Status
    action: str | None
    pushed: dict[str, bool] = field(default_factory=dict)
    rejected: list[str] = field(default_factory=list)


class AdaptiveActionSelector:
    """Beliefs over the logical state and Algorithm 2 on top of a :class:`SymbolicModel`.

    Per BT tick call :meth:`observe` once (belief update ``q(s) = σ(ln(B_a q_prev) + ln(A^T o))`` with the action
    executed in the previous tick), then let prior nodes call :meth:`select`. Pushed preconditions (value 2 in
    ``C``) persist across ticks until their logical state holds.

    ``require_evidence``: a goal counts as reached only when the observations since an action last set the goal's
    factors favour it and the belief reaches ``confidence``. The belief's argmax alone would let the action model's
    predicted success (e.g. 0.9 after ``place``) outweigh a few noisy readings, a false success.
    """

    def __init__(self, symbolic: SymbolicModel, require_evidence: bool = True, confidence: float = 0.9) -> None:
        if not isinstance(symbolic, SymbolicModel):
            raise TypeError(f"symbolic: expected a SymbolicModel, got {type(symbolic).__name__}")
        number = isinstance(confidence, int | float) and not isinstance(confidence, bool)
        if not (number and 0.5 <= confidence < 1.0):
            raise ValueError(f"confidence: expected a probability in [0.5, 1), got {confidence!r}")
        self.symbolic = symbolic
        self.require_evidence = require_evidence
        self.confidence = confidence
        model = symbolic.model
        self.belief = model.initial_state.detach().clone()  # (F, 2)
        # log-odds ln P(o | true) - ln P(o | false) summed over the readings since an action last set the factor
        self.evidence = torch.zeros(model.num_factors)
        self.seen = torch.zeros(model.num_factors, dtype=torch.bool)  # observed in the last update
        self.pushed: dict[str, dict[bool, float]] = {}
        self.executed: str = IDLE
        self.history: list[str] = []
        self._logical = self.belief[:, TRUE] >= self.belief[:, 1 - TRUE]

    # ------------------------------------------------------------------ beliefs
    def observe(self, observed: Mapping[str, bool | None], completed: bool = True) -> torch.Tensor:
        """Predict with the last executed action, then update with the observation; returns ``q(s)`` ``(F, 2)``.

        ``completed = False`` says the action selected in the last tick is still under way (a skill that takes
        several ticks): its transition model is applied only once it has completed, the idle model meanwhile.
        """
        model = self.symbolic.model
        action = self.symbolic.action_index[self.executed if completed else IDLE]
        controls = model.plans[action, 0]
        factor = torch.arange(model.num_factors)
        observation = self.symbolic.observation(observed)
        with torch.no_grad():
            prior = torch.einsum("fij,fj->fi", model.transition[factor, controls], self.belief)
            self.belief = model.infer_states(observation, prior.unsqueeze(0))[0]
            log_likelihood = model.state_log_likelihood(observation)[0]  # (F, 2)
        for name in self.symbolic.actions[action].postconditions:  # the action's prediction is not evidence
            self.evidence[self.symbolic.factor_index[name]] = 0.0
        self.evidence += log_likelihood[:, TRUE] - log_likelihood[:, 1 - TRUE]
        self.seen = observation[0].sum(-1) > 0
        # l = one-hot argmax q(s); an exact tie keeps the previous logical value (no flip without evidence)
        margin = self.belief[:, TRUE] - self.belief[:, 1 - TRUE]
        self._logical = torch.where(margin.abs() < 1e-6, self._logical, margin > 0)
        self.executed = IDLE
        return self.belief

    def observed(self, name: str, value: bool) -> bool:
        """Whether factor ``name`` is confirmed at ``value``: the readings since an action last set it favour
        ``value`` (net log-odds > 0) and the belief in it reaches ``confidence``."""
        f = self.symbolic.factor_index[name]
        evidence = float(self.evidence[f])
        belief = float(self.belief[f, TRUE if value else 1 - TRUE])
        return (evidence > 1e-6 if value else evidence < -1e-6) and belief >= self.confidence

    @property
    def logical_state(self) -> dict[str, bool]:
        """``l = one-hot argmax q(s)`` as ``{factor: bool}``; a tie keeps the last value (initially true)."""
        return {name: bool(self._logical[f]) for f, name in enumerate(self.symbolic.factors)}

    # ------------------------------------------------------------------ action selection
    def expected_free_energy(self, preferences: Mapping[str, Mapping[bool, float]]) -> torch.Tensor:
        """``G(a)`` of every action ``(num_actions,)`` under raw preferences, from the current belief."""
        C = self.symbolic.preference_vector(preferences)
        with torch.no_grad():  # actions are scored by the factors the tree prefers (Algorithm 2), not by curiosity
            _, G = self.symbolic.model.infer_policies(self.belief.unsqueeze(0), C, modalities=C.sum(-1) > 0)
        return G[0]

    def _best_action(self, preferences, candidates: list[str]) -> str:
        G = self.expected_free_energy(preferences)
        allowed = torch.tensor([a.name in candidates for a in self.symbolic.actions])
        G = G.masked_fill(~allowed, float("inf"))
        return self.symbolic.actions[int(G.argmin())].name  # ties -> lowest index (idle first)

    def _preferences(self, goal: Mapping[str, bool]) -> dict[str, dict[bool, float]]:
        preferences = {name: dict(values) for name, values in self.pushed.items()}
        for name, value in goal.items():
            preferences.setdefault(name, {})
            preferences[name][value] = max(preferences[name].get(value, 0.0), GOAL_PREFERENCE)
        return preferences

    def _push(self, name: str, value: bool) -> None:
        entry = self.pushed.setdefault(name, {})
        for other, weight in entry.items():
            if other != value and weight >= PUSHED_PREFERENCE:  # conflict: the older wish is kept, demoted
                entry[other] = GOAL_PREFERENCE
        entry[value] = PUSHED_PREFERENCE

    def select(self, goal: Mapping[str, bool]) -> Selection:
        """Algorithm 2 for the desired logical state ``goal`` ``{factor: value}`` of a prior node.

        1. ``C`` <- goal preferences (value 1) plus pushed preconditions (value 2).
        2. (beliefs were updated by :meth:`observe`), ``l = argmax q(s)``.
        3. Remove every pushed preference whose logical state now holds.
        4. If the goal holds: SUCCESS, provided (``require_evidence``) the readings since an action last set each
           goal factor favour it (:meth:`observed`). Believed but not confirmed: RUNNING with no action while the
           factor is observable (keep observing), else go on as below (acting towards the goal brings the robot
           where it can be seen). ``a`` <- argmin_a G(a) over the candidates.
        5. While ``a != idle``: if the preconditions of ``a`` hold in ``l``: execute ``a``, RUNNING; else push the
           missing preconditions into ``C`` with value 2, remove ``a`` from the candidates, select again.
           Idle selected: FAILURE (no action can help).
        """
        unknown = set(goal) - set(self.symbolic.factor_index)
        if unknown:
            raise ValueError(f"goal: unknown factors {sorted(unknown)}")
        logical = self.logical_state
        for name in list(self.pushed):
            if any(logical[name] == value for value, w in self.pushed[name].items() if w >= PUSHED_PREFERENCE):
                del self.pushed[name]
        if all(logical[name] == value for name, value in goal.items()):
            unconfirmed = [name for name, value in goal.items() if not self.observed(name, value)]
            if not self.require_evidence or not unconfirmed:
                self.pushed.clear()
                return Selection(py_trees.common.Status.SUCCESS, None)
            if all(self.seen[self.symbolic.factor_index[name]] for name in unconfirmed):
                # believed, observable, but the readings do not favour it yet: the action model's predicted success
                # is no evidence; keep observing
                return Selection(py_trees.common.Status.RUNNING, None)
            # believed but not observable here: act towards it (which brings the robot where it can be seen)
        candidates = [a.name for a in self.symbolic.actions]
        selection = Selection(py_trees.common.Status.FAILURE, None)
        while True:
            action = self._best_action(self._preferences(goal), candidates)
            if action == IDLE:
                return selection
            template = self.symbolic.actions[self.symbolic.action_index[action]]
            missing = template.missing_preconditions(logical)
            if not missing:
                self.executed = action
                self.history.append(action)
                selection.status, selection.action = py_trees.common.Status.RUNNING, action
                return selection
            for name, value in missing.items():
                self._push(name, value)
                selection.pushed[name] = value
            selection.rejected.append(action)
            candidates.remove(action)

    def alternatives(self, goal: Mapping[str, bool]) -> list[str]:
        """Algorithm 5: every alternative action towards ``goal``, best first.

        After a valid action is found, remove it from the action set and search again, until none is found.
        Pushed preferences made during the search are kept (they describe what each alternative needs).
        """
        saved = {name: dict(values) for name, values in self.pushed.items()}
        found: list[str] = []
        candidates = [a.name for a in self.symbolic.actions]
        logical = self.logical_state
        if all(logical[name] == value for name, value in goal.items()):
            return found
        while True:
            action = self._best_action(self._preferences(goal), candidates)
            if action == IDLE:
                break
            candidates.remove(action)
            template = self.symbolic.actions[self.symbolic.action_index[action]]
            missing = template.missing_preconditions(logical)
            if missing:
                for name, value in missing.items():
                    self._push(name, value)
                continue
            found.append(action)
        self.pushed = saved
        return found
