"""The planner-controller loop of reactive TAMP (thesis Algorithm 4).

At every planner tick (every ``planner_period`` control steps, e.g. 1 Hz against a 25 Hz controller), for each
of E episodes: the skills' observers turn the continuous state into observations, the Active Inference planner
updates its beliefs, and a behaviour-tree leaf with the desired logical state asks it for every alternative
action towards that state (Algorithm 5, :meth:`aiflow.bt.AdaptiveActionSelector.alternatives`). The union of the
alternatives, in registry order, becomes M3P2I's modes (:meth:`aiflow.mppi.M3P2I.set_modes`; an alternative an
episode does not have is inactive there). Modes that persist keep their means and temperatures, so the plan
changes while the robot moves; between planner ticks the controller runs alone. The mode with the largest share
of the global weight dominates; its behaviours (suction) are the ones the real world should apply.
"""

from __future__ import annotations

from collections.abc import Mapping

import py_trees
import torch
from tensordict import TensorDict

from aiflow.bt import AdaptiveActionSelector
from aiflow.bt.templates import logical_conditions
from aiflow.mppi.m3p2i import M3P2I
from aiflow.tamp.skills import SkillRegistry

Status = py_trees.common.Status


class AlternativesNode(py_trees.behaviour.Behaviour):
    """BT leaf stating a desired logical state: SUCCESS when it holds, RUNNING with the planner's alternative
    actions towards it in :attr:`alternatives` (best first), FAILURE when no action can help."""

    def __init__(self, name: str, selector: AdaptiveActionSelector, goal: Mapping[str, bool]):
        super().__init__(name)
        if not isinstance(selector, AdaptiveActionSelector):
            raise TypeError(f"selector: expected an AdaptiveActionSelector, got {type(selector).__name__}")
        goal = logical_conditions(goal, "goal")
        unknown = set(goal) - set(selector.symbolic.factor_index)
        if unknown:
            raise ValueError(f"goal: unknown factors {sorted(unknown)}; known: {selector.symbolic.factors}")
        self.selector, self.goal = selector, dict(goal)
        self.alternatives: list[str] = []

    def update(self) -> Status:
        logical = self.selector.logical_state
        if all(logical[name] == value for name, value in self.goal.items()):
            self.alternatives = []
            return Status.SUCCESS
        self.alternatives = self.selector.alternatives(self.goal)
        self.feedback_message = ",".join(self.alternatives)
        return Status.RUNNING if self.alternatives else Status.FAILURE


class PlannerControllerLoop:
    """BT -> Active Inference planner -> one M3P2I mode per alternative -> command, for E episodes.

    Parameters
    ----------
    registry : the skills (action name -> cost, observer, behaviours).
    controller : an :class:`~aiflow.mppi.M3P2I` with ``episodes = E``; its modes are replaced at the first tick.
    goal : the desired logical state of the BT, e.g. ``{"isAt(goal)": True}``.
    planner_period : control steps per planner tick (25 at 25 Hz: 1 Hz).
    observation_error : the planner's assumed observation error (:class:`aiflow.bt.SymbolicModel`).
    idle_drift : the planner's assumed probability per tick that a factor flips on its own (an external agent
        moves the cube); with ``observation_error > 0`` it keeps beliefs off 0 and 1, so one reading that
        contradicts a long run of others flips the logical state at once.
    """

    def __init__(
        self,
        registry: SkillRegistry,
        controller: M3P2I,
        goal: Mapping[str, bool],
        planner_period: int = 25,
        observation_error: float = 0.0,
        idle_drift: float = 0.0,
    ):
        if isinstance(planner_period, bool) or not isinstance(planner_period, int) or planner_period < 1:
            raise ValueError(f"planner_period: expected an int >= 1, got {planner_period!r}")
        if not isinstance(registry, SkillRegistry):
            raise TypeError(f"registry: expected a SkillRegistry, got {type(registry).__name__}")
        if not isinstance(controller, M3P2I):
            raise TypeError(f"controller: expected an M3P2I, got {type(controller).__name__}")
        self.registry, self.controller, self.goal = registry, controller, dict(goal)
        self.planner_period, self.episodes = planner_period, controller.episodes
        self.selectors = [
            AdaptiveActionSelector(registry.symbolic_model(observation_error, idle_drift)) for _ in range(self.episodes)
        ]
        self.nodes = [AlternativesNode("goal", selector, goal) for selector in self.selectors]
        self.trees = [py_trees.trees.BehaviourTree(node) for node in self.nodes]
        self.alternatives: list[list[str]] = [[] for _ in range(self.episodes)]
        self.statuses: list[Status] = [Status.INVALID] * self.episodes
        self.steps = 0
        self.ticks = 0

    def tick_planners(self, state: TensorDict) -> list[list[str]]:
        """Every episode's planner from ``state`` (batch ``(E,)``): the observers' logical state into its beliefs,
        one BT tick, its alternatives (the last non-empty ones are kept while the goal holds)."""
        observed = self.registry.observe(state)
        for e, (selector, tree, node) in enumerate(zip(self.selectors, self.trees, self.nodes, strict=True)):
            selector.observe({name: bool(values[e]) for name, values in observed.items()})
            tree.tick()
            self.statuses[e] = node.status
            if node.alternatives or not self.alternatives[e]:
                self.alternatives[e] = list(node.alternatives)
        return self.alternatives

    def plan(self, state: TensorDict) -> list[list[str]]:
        """One planner tick from ``state`` (batch ``(E,)``): beliefs, alternatives, M3P2I's modes."""
        self.tick_planners(state)
        names = [name for name in self.registry.names if any(name in alts for alts in self.alternatives)]
        if names:
            active = torch.tensor([[name in alts or not alts for name in names] for alts in self.alternatives])
            current = self.controller.mode_names
            if names != current or not torch.equal(active, self.controller.active.T.cpu()):
                self.controller.set_modes(self.registry.modes(names), active)
        self.ticks += 1
        return self.alternatives

    def step(self, state: TensorDict) -> torch.Tensor:
        """Plan if a planner tick is due, then one M3P2I command ``(E, m)`` from ``state``."""
        if self.steps % self.planner_period == 0:
            self.plan(state)
        self.steps += 1
        action = self.controller.command(state)
        return action.reshape(self.episodes, -1)

    def dominant_modes(self) -> list[str]:
        """Per episode, the mode holding the largest share of the global weight in the last command."""
        names = self.controller.mode_names
        return [names[int(i)] for i in self.controller.mode_share.argmax(-1)]

    def behaviours(self, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
        """Per behaviour in ``names``, the value ``(E,)`` of the dominant mode of each episode (0 where it has
        none): what the real world should apply."""
        modes = {mode.name: mode for mode in self.controller.modes}
        dominant = self.dominant_modes()
        return {name: torch.tensor([float(modes[m].behaviours.get(name, 0.0)) for m in dominant]) for name in names}
