"""Retail-store scenarios: the behaviour tree with a prior node (adaptive, Active Inference) against a classical BT
with all fallbacks, on the same randomised episodes, plus an observation-noise sweep.

Metrics per scenario and tree: ``success_rate``, ``mean_ticks`` (successful episodes), ``nodes`` (and their kinds),
``wrong_transitions`` (skills commanded although an observable precondition was false: perception errors),
``false_success_rate`` (tree reported the goal reached while it was not), ``charged`` (fraction of episodes in
which the safety sub-tree took over).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aiflow.bt import count_nodes, node_kinds, render_png, render_text, to_dot
from tasks import _bounds
from tasks._bounds import MAX_TRIALS, bounded
from tasks._trials import run_serial

from .retail_world import SCENARIOS, ClassicalAgent, PriorNodeAgent, RetailWorld, WorldConfig, run_episode

NAME = "retail-bt"
DESCRIPTION = "retail-store scenarios 1 and 2: prior-node BT (adaptive) vs classical BT, with a noise sweep"
TREES = ("prior_node_bt", "classical_bt")
KINDS = {"prior_node_bt": "prior", "classical_bt": "classical"}


@dataclass
class Config:
    seed: int = 0
    trials: int = 100
    out: str | None = None
    error_rate: float = bounded(0.05, ge=0, lt=0.5)
    event_rate: float = bounded(0.03, ge=0, le=1)
    max_ticks: int = bounded(200, ge=1, le=1_000_000)
    noise_levels: tuple[float, ...] = bounded((0.0, 0.05, 0.1, 0.2, 0.3), ge=0, lt=0.5)
    sweep_trials: int = bounded(100, ge=0, le=MAX_TRIALS)
    scenarios: tuple[str, ...] = bounded(("scenario1", "scenario2"), min_length=1, choices=tuple(SCENARIOS))


def _sweeps(config: Config) -> bool:
    return config.sweep_trials > 0 and bool(config.noise_levels)


def trial_count(config: Config) -> int:
    """``trials`` episodes per scenario and tree, then ``sweep_trials`` per scenario, tree and noise level: one
    trial of the protocol (``tasks._trials``) is one seed, run in every scenario and tree (and level)."""
    return config.trials + (config.sweep_trials if _sweeps(config) else 0)


def _outcome(episode) -> dict:
    return {key: getattr(episode, key) for key in ("success", "ticks", "wrong_transitions", "false_success", "charged")}


def trial(config: Config, index: int) -> dict:
    """Trial ``index``: for ``index < trials`` the episode of seed ``seed * 1_000_003 + index`` in each scenario
    and tree (``{scenario: {tree: outcome}}``), else sweep episode ``j = index - trials`` (seed ``seed * 1_000_003
    + 500_000 + j``) in each scenario, tree and noise level (``{scenario: {tree: [outcome per level]}}``)."""
    world_config = WorldConfig(error_rate=config.error_rate, event_rate=config.event_rate)
    if index < config.trials:
        seed = config.seed * 1_000_003 + index
        return {
            name: {tree: _outcome(run_episode(KINDS[tree], SCENARIOS[name], world_config, seed, config.max_ticks))
                   for tree in TREES}
            for name in config.scenarios
        }  # fmt: skip
    seed = config.seed * 1_000_003 + 500_000 + index - config.trials
    levels = [WorldConfig(error_rate=level, event_rate=config.event_rate) for level in config.noise_levels]
    return {
        name: {tree: [_outcome(run_episode(KINDS[tree], SCENARIOS[name], level, seed, config.max_ticks))
                      for level in levels] for tree in TREES}
        for name in config.scenarios
    }  # fmt: skip


def _summary(outcomes: list[dict]) -> dict:
    successes = [e for e in outcomes if e["success"]]
    return {
        "success_rate": float(np.mean([e["success"] for e in outcomes])),
        "mean_ticks": float(np.mean([e["ticks"] for e in successes])) if successes else float("nan"),
        "wrong_transitions": float(np.mean([e["wrong_transitions"] for e in outcomes])),
        "false_success_rate": float(np.mean([e["false_success"] for e in outcomes])),
        "charged": float(np.mean([e["charged"] for e in outcomes])),
    }


def summarise(config: Config, records: list[dict]) -> dict:
    """The metrics from the trials' records (in trial order); the trees, the sweep plot and an example belief
    trace into ``config.out``."""
    out = Path(config.out) if config.out else None
    main, sweep = records[: config.trials], records[config.trials :]
    metrics: dict = {}
    for name in config.scenarios:
        reference = RetailWorld(SCENARIOS[name], WorldConfig(error_rate=config.error_rate,
                                                             event_rate=config.event_rate), 0)  # fmt: skip
        trees = {"prior_node_bt": PriorNodeAgent(reference, 0.05, 0.02).tree,
                 "classical_bt": ClassicalAgent(reference).tree}  # fmt: skip
        metrics[name] = {}
        for tree_name, tree in trees.items():
            metrics[name][tree_name] = {
                **_summary([record[name][tree_name] for record in main]),
                "nodes": count_nodes(tree), "node_kinds": node_kinds(tree),
            }  # fmt: skip
            if out is not None:
                render_png(tree, out / f"{name}_{tree_name}.png", f"{name}: {tree_name} ({count_nodes(tree)} nodes)")
                (out / f"{name}_{tree_name}.txt").write_text(render_text(tree) + "\n")
                (out / f"{name}_{tree_name}.dot").write_text(to_dot(tree))
    if sweep:
        metrics["noise_sweep"] = {"error_rate": list(config.noise_levels)}
        for name in config.scenarios:
            metrics["noise_sweep"][name] = {}
            for tree_name in TREES:
                rows = [_summary([record[name][tree_name][level] for record in sweep])
                        for level in range(len(config.noise_levels))]  # fmt: skip
                metrics["noise_sweep"][name][tree_name] = {key: [row[key] for row in rows] for key in rows[0]}
        if out is not None:
            _plot_sweep(metrics["noise_sweep"], config.scenarios, out / "noise_sweep.png")
    if out is not None:
        example = run_episode("prior", SCENARIOS[config.scenarios[0]],
                              WorldConfig(error_rate=config.error_rate, event_rate=config.event_rate),
                              config.seed * 1_000_003, config.max_ticks, record=True)  # fmt: skip
        _plot_trace(example, SCENARIOS[config.scenarios[0]], out / "belief_trace.png")
    return metrics


def run(config: Config) -> dict:
    """Every trial in this process, one after the other (``tasks._trials.run_serial``)."""
    _bounds.check(config)
    return run_serial(sys.modules[__name__], config)


def _plot_sweep(sweep: dict, scenarios, path: Path) -> None:
    from matplotlib.figure import Figure

    levels = sweep["error_rate"]
    fig = Figure(figsize=(13, 3.6))
    axes = fig.subplots(1, 3)
    for name, style in zip(scenarios, ("-", "--"), strict=False):
        for tree_name, colour in zip(TREES, ("tab:green", "tab:red"), strict=True):
            row = sweep[name][tree_name]
            label = f"{name} {tree_name.replace('_', ' ')}"
            axes[0].plot(levels, row["success_rate"], style, color=colour, marker="o", label=label)
            axes[1].plot(levels, row["wrong_transitions"], style, color=colour, marker="o", label=label)
            axes[2].plot(levels, row["mean_ticks"], style, color=colour, marker="o", label=label)
    for ax, title in zip(axes, ("success rate", "wrong transitions per episode", "ticks to success"), strict=True):
        ax.set_xlabel("observation error rate")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _plot_trace(episode, scenario, path: Path) -> None:
    from matplotlib.figure import Figure

    world = RetailWorld(scenario, WorldConfig(), 0)
    names = list(world.factors.values())
    ticks = [row["tick"] for row in episode.trace]
    beliefs = np.array([row["belief_true"] for row in episode.trace])
    truth = np.array([row["truth"] for row in episode.trace], dtype=float)
    fig = Figure(figsize=(8, 1.4 * len(names)))
    axes = fig.subplots(len(names), 1, sharex=True)
    for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
        ax.step(ticks, truth[:, i], where="post", color="black", lw=1, label="true")
        ax.plot(ticks, beliefs[:, i], "o-", color="tab:green", ms=3, label="belief q(true)")
        ax.set_ylim(-0.1, 1.1)
        ax.set_ylabel(name, rotation=0, ha="right", fontsize=8)
    for row in episode.trace:
        if row["command"]:
            axes[0].annotate(row["command"], (row["tick"], 1.05), fontsize=6, rotation=30)
    axes[0].legend(fontsize=7, loc="lower right")
    axes[-1].set_xlabel("tick")
    fig.suptitle(f"{scenario.name}: beliefs of the prior-node BT over one episode", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
