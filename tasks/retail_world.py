"""Symbolic retail-store world of the research's Scenarios 1 and 2, and the two behaviour trees that solve them.

A mobile manipulator must bring an object from its source (a crate; a storage rack) to a target (a table; a shelf).
The world is simulated symbolically: every tick the robot executes at most one skill, whose outcome is stochastic;
the target's state is observable only at the target; external agents help or hinder at random times (occupy or
free the target, move the object away from the source, take it off the robot's plate); observations are flipped
with a configurable error rate; a battery drains and must be recharged (the safety sub-tree).

This is a helper module shared by the ``retail-bt`` task and its tests (no ``NAME``: not a task itself).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import py_trees

from aiflow.bt import Action, ActionTemplate, AdaptiveActionSelector, Condition, PriorNode, SymbolicModel

Status = py_trees.common.Status


@dataclass(frozen=True)
class Scenario:
    """Names of the object and places, and the scenario's odds; the behaviour trees are the same for every scenario.

    ``reachable_probability``: the robot starts next to the object; ``occupied_probability``: the target is
    occupied at the start (the table of Scenario 1 with probability 0.5; a shelf slot blocked by a misplaced item).
    """

    name: str
    object: str
    source: str
    target: str
    reachable_probability: float
    occupied_probability: float
    seed_offset: int


SCENARIOS = {
    "scenario1": Scenario("scenario1", "cube", "crate", "table", 0.5, 0.5, 0),
    "scenario2": Scenario("scenario2", "product", "storage", "shelf", 0.2, 0.3, 7_919),
}


@dataclass
class WorldConfig:
    """Randomness of the world. Probabilities are per tick unless stated."""

    error_rate: float = 0.0  # probability that an observed logical state is flipped
    event_rate: float = 0.03  # probability of each external event per tick
    battery_range: tuple[float, float] = (0.25, 1.0)
    battery_threshold: float = 0.2
    drain_skill: float = 0.02
    drain_idle: float = 0.005
    charge_rate: float = 0.25
    move_success: float = 0.95
    pick_success: float = 0.9
    place_success: float = 0.95
    push_success: float = 0.9


class RetailWorld:
    """The true world state, its noisy symbolic observers and the skills' stochastic outcomes."""

    def __init__(self, scenario: Scenario, config: WorldConfig, seed: int) -> None:
        if not 0.0 <= config.error_rate < 0.5:
            raise ValueError(f"error_rate: expected a probability in [0, 0.5), got {config.error_rate}")
        # separate streams, so that two agents facing the same seed get the same start, events and noise draws
        streams = np.random.SeedSequence([seed, scenario.seed_offset]).spawn(4)
        start, outcomes, events, noise = (np.random.default_rng(s) for s in streams)
        self.scenario, self.config = scenario, config
        self.rng, self.event_rng, self.noise_rng = outcomes, events, noise
        rng = start
        s = scenario
        self.factors = {
            "reachable": f"isReachable({s.object})",
            "holding": f"isHolding({s.object})",
            "free": f"isLocationFree({s.target})",
            "placed": f"isPlacedAt({s.object},{s.target})",
        }
        self.robot_at = s.source if rng.random() < s.reachable_probability else "start"
        self.object_at = s.source
        self.occupied = bool(rng.random() < s.occupied_probability)
        self.battery = float(rng.uniform(*config.battery_range))
        self.battery_low = self.battery < config.battery_threshold
        self.command: str | None = None
        self.completed = True  # whether the skill of the last tick ran to its end (success or not)
        self.ticks = 0
        self.wrong_transitions = 0
        self.events: list[tuple[int, str]] = []
        self.dead = False

    # ------------------------------------------------------------------ truth
    def truth(self) -> dict[str, bool]:
        """The true logical state, keyed by factor name."""
        f, s = self.factors, self.scenario
        return {
            f["reachable"]: self.object_at in ("plate", "gripper") or self.robot_at == self.object_at,
            f["holding"]: self.object_at == "gripper",
            f["free"]: not self.occupied,
            f["placed"]: self.object_at == s.target,
        }

    def goal_achieved(self) -> bool:
        return self.object_at == self.scenario.target

    def observe(self) -> dict[str, bool | None]:
        """Noisy observation of every factor; the target's factors are missing (None) away from the target."""
        observed: dict[str, bool | None] = {}
        at_target = self.robot_at == self.scenario.target
        for name, value in self.truth().items():
            if name in (self.factors["free"], self.factors["placed"]) and not at_target:
                observed[name] = None
            else:
                observed[name] = (not value) if self.noise_rng.random() < self.config.error_rate else value
        return observed

    # ------------------------------------------------------------------ skills
    def skills(self) -> list[ActionTemplate]:
        """The symbolic action templates of the research (Pezzato et al., IEEE T-RO 2023), for this scenario.

        ``place`` and ``push`` act at the target and drive there first when the robot is elsewhere, so their
        preconditions are only logical (free target and holding; an empty hand).
        """
        f, s = self.factors, self.scenario
        return [
            ActionTemplate(f"moveTo({s.object})", {}, {f["reachable"]: True}),
            ActionTemplate(f"pick({s.object})", {f["reachable"]: True, f["holding"]: False}, {f["holding"]: True}),
            ActionTemplate(
                f"place({s.object},{s.target})",
                {f["holding"]: True, f["free"]: True},
                {f["placed"]: True, f["holding"]: False},
            ),
            ActionTemplate(f"push({s.target})", {f["holding"]: False}, {f["free"]: True}),
            ActionTemplate("placeOnPlate()", {}, {f["holding"]: False}),
        ]

    def request(self, skill: str) -> None:
        """Command ``skill`` for this tick (the last request of a tick wins)."""
        self.command = skill

    def _observably_wrong(self, skill: str) -> bool:
        """True if a precondition of ``skill`` is false *and* observable right now: a wrong transition that only a
        perception error can explain (an unobservable target state is a guess, not an error)."""
        truth = self.truth()
        hidden = () if self.robot_at == self.scenario.target else (self.factors["free"], self.factors["placed"])
        for template in self.skills():
            if template.name == skill:
                return any(truth[n] != v and n not in hidden for n, v in template.preconditions.items())
        return False  # charge has no logical preconditions

    def step(self) -> None:
        """Advance one tick: execute the commanded skill, then battery and external events."""
        c = self.config
        skill, self.command = self.command, None
        self.ticks += 1
        self.completed = True
        if skill is not None and self._observably_wrong(skill):
            self.wrong_transitions += 1
        if skill is None:
            self.battery -= c.drain_idle
        elif skill == "charge":
            if self.robot_at != "charger":
                self.robot_at = "charger"
                self.battery -= c.drain_skill
            else:
                self.battery = min(1.0, self.battery + c.charge_rate)
        else:
            self.battery -= c.drain_skill
            self._execute(skill)
        if self.battery < c.battery_threshold:
            self.battery_low = True
        if self.battery >= 0.95:
            self.battery_low = False
        if self.battery <= 0.0:
            self.dead = True
        self._external_events()

    def _execute(self, skill: str) -> None:
        c, s, rng = self.config, self.scenario, self.rng
        if skill == f"moveTo({s.object})":
            if self.object_at not in ("plate", "gripper") and rng.random() < c.move_success:
                self.robot_at = self.object_at
        elif skill == f"pick({s.object})":
            reachable = self.object_at == "plate" or self.robot_at == self.object_at
            if reachable and self.object_at != "gripper" and rng.random() < c.pick_success:
                self.object_at = "gripper"
        elif skill in (f"place({s.object},{s.target})", f"push({s.target})") and self.robot_at != s.target:
            self.completed = False  # drive to the target first; the skill acts in a later tick
            if rng.random() < c.move_success:
                self.robot_at = s.target
        elif skill == f"place({s.object},{s.target})":
            if self.object_at == "gripper" and not self.occupied and rng.random() < c.place_success:
                self.object_at = s.target
        elif skill == f"push({s.target})":
            if self.object_at != "gripper" and rng.random() < c.push_success:
                self.occupied = False
        elif skill == "placeOnPlate()":
            if self.object_at == "gripper":
                self.object_at = "plate"
        else:
            raise ValueError(f"skill: unknown skill {skill!r}")

    def _external_events(self) -> None:
        c, s, rng = self.config, self.scenario, self.event_rng
        if not self.occupied and self.object_at != s.target and rng.random() < c.event_rate:
            self.occupied = True
            self.events.append((self.ticks, "occupy target"))
        elif self.occupied and rng.random() < c.event_rate:
            self.occupied = False
            self.events.append((self.ticks, "free target"))
        if self.object_at == s.source and rng.random() < c.event_rate:
            self.object_at = "elsewhere"
            self.events.append((self.ticks, "move object"))
        if self.object_at == "plate" and rng.random() < c.event_rate:
            self.object_at = s.source
            self.events.append((self.ticks, "take object off the plate"))


# ---------------------------------------------------------------------- agents (a behaviour tree + its perception)
class Agent:
    """A behaviour tree with the perception that feeds its conditions."""

    tree: py_trees.behaviour.Behaviour

    def perceive(self, observed: dict[str, bool | None], completed: bool) -> None:
        raise NotImplementedError


def _charge_command(world: RetailWorld) -> Callable[[], Status]:
    def command() -> Status:
        if not world.battery_low:
            return Status.SUCCESS
        world.request("charge")
        return Status.RUNNING

    return command


def _safety(world: RetailWorld) -> py_trees.behaviour.Behaviour:
    """Left-most safety sub-tree: battery above the threshold (latched until full), else go and charge."""
    return py_trees.composites.Selector(
        "safety",
        memory=False,
        children=[
            Condition("battery_ok", lambda: not world.battery_low),
            Action("charge", _charge_command(world)),
        ],
    )


class PriorNodeAgent(Agent):
    """The BT with a prior node: ``ReactiveSequence(safety, PriorNode(isPlacedAt(object, target)))``."""

    def __init__(self, world: RetailWorld, observation_error: float, idle_drift: float) -> None:
        # the object is known to start at its source; whether the target is free is unknown
        initial = {world.factors["placed"]: [0.1, 0.9], world.factors["holding"]: [0.1, 0.9]}
        symbolic = SymbolicModel(list(world.factors.values()), world.skills(), observation_error, idle_drift, initial)
        self.selector = AdaptiveActionSelector(symbolic)
        goal = {world.factors["placed"]: True}
        prior = PriorNode(f"prior: {world.factors['placed']}", self.selector, goal, world.request)
        self.tree = py_trees.composites.Sequence("root", memory=False, children=[_safety(world), prior])

    def perceive(self, observed: dict[str, bool | None], completed: bool) -> None:
        self.selector.observe(observed, completed)


class ClassicalAgent(Agent):
    """A classical BT covering the same contingencies with explicit fallbacks (backchained conditions).

    Conditions read the latest observation of their logical state; a state that is not observable now (the target
    away from it) keeps its last observed value. Without beliefs, a single wrong observation flips a condition.
    """

    def __init__(self, world: RetailWorld) -> None:
        f, s = world.factors, world.scenario
        self.memory = {f["reachable"]: False, f["holding"]: False, f["free"]: True, f["placed"]: False}

        def holds(name: str, value: bool = True) -> Callable[[], bool]:
            return lambda: self.memory[name] == value

        def skill(name: str) -> Action:
            def command() -> Status:
                world.request(name)
                return Status.RUNNING

            return Action(name, command)

        def fallback(name: str, *children) -> py_trees.composites.Selector:
            return py_trees.composites.Selector(name, memory=False, children=list(children))

        def sequence(name: str, *children) -> py_trees.composites.Sequence:
            return py_trees.composites.Sequence(name, memory=False, children=list(children))

        free_target = fallback(
            "target free?",
            Condition(f["free"], holds(f["free"])),
            sequence(
                "make free",
                fallback(
                    "hand empty?", Condition(f"not {f['holding']}", holds(f["holding"], False)), skill("placeOnPlate()")
                ),
                skill(f"push({s.target})"),
            ),
        )
        holding = fallback(
            "holding?",
            Condition(f["holding"], holds(f["holding"])),
            sequence(
                "get object",
                fallback("reachable?", Condition(f["reachable"], holds(f["reachable"])), skill(f"moveTo({s.object})")),
                skill(f"pick({s.object})"),
            ),
        )
        task = fallback(
            "placed?",
            Condition(f["placed"], holds(f["placed"])),
            sequence("place object", free_target, holding, skill(f"place({s.object},{s.target})")),
        )
        self.tree = sequence("root", _safety(world), task)

    def perceive(self, observed: dict[str, bool | None], completed: bool) -> None:
        for name, value in observed.items():
            if value is not None:
                self.memory[name] = value


@dataclass
class Episode:
    """Outcome of one episode."""

    success: bool
    ticks: int
    wrong_transitions: int
    false_success: bool
    charged: bool
    skills: list[str]
    trace: list[dict] = field(default_factory=list)


def run_episode(
    agent_kind: str,
    scenario: Scenario,
    config: WorldConfig,
    seed: int,
    max_ticks: int = 200,
    observation_error: float | None = None,
    idle_drift: float = 0.02,
    confirm_ticks: int = 3,
    record: bool = False,
) -> Episode:
    """Tick the chosen tree (``"prior"`` or ``"classical"``) in a fresh world until it reports the goal reached.

    The episode ends once the root has returned SUCCESS on ``confirm_ticks`` consecutive ticks (the robot idles and
    keeps observing meanwhile, so a belief or condition built on a wrong observation can still be corrected); it is
    a success if the object is then really at the target. The agent's assumed observation error defaults to
    ``max(error_rate, 0.01)``.
    """
    world = RetailWorld(scenario, config, seed)
    if agent_kind == "prior":
        error = max(config.error_rate, 0.01) if observation_error is None else observation_error
        agent: Agent = PriorNodeAgent(world, error, idle_drift)
    elif agent_kind == "classical":
        agent = ClassicalAgent(world)
    else:
        raise ValueError(f"agent_kind: expected 'prior' or 'classical', got {agent_kind!r}")
    skills: list[str] = []
    charged = False
    successes = 0
    trace: list[dict] = []
    for _ in range(max_ticks):
        agent.perceive(world.observe(), world.completed)
        agent.tree.tick_once()
        if record:
            belief = agent.selector.belief[:, 0].tolist() if isinstance(agent, PriorNodeAgent) else None
            trace.append(
                {
                    "tick": world.ticks,
                    "command": world.command,
                    "truth": list(world.truth().values()),
                    "belief_true": belief,
                    "status": agent.tree.status.name,
                }
            )
        successes = successes + 1 if agent.tree.status == Status.SUCCESS else 0
        if successes >= confirm_ticks:
            achieved = world.goal_achieved()
            return Episode(achieved, world.ticks, world.wrong_transitions, not achieved, charged, skills, trace)
        if world.command is not None:
            skills.append(world.command)
            charged |= world.command == "charge"
        world.step()
        if world.dead:
            break
    return Episode(False, world.ticks, world.wrong_transitions, False, charged, skills, trace)
