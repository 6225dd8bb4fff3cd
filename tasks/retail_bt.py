"""Retail-store scenarios: the behaviour tree with a prior node (adaptive, Active Inference) against a classical BT
with all fallbacks, on the same randomised episodes, plus an observation-noise sweep.

Metrics per scenario and tree: ``success_rate``, ``mean_ticks`` (successful episodes), ``nodes`` (and their kinds),
``wrong_transitions`` (skills commanded although an observable precondition was false: perception errors),
``false_success_rate`` (tree reported the goal reached while it was not), ``charged`` (fraction of episodes in
which the safety sub-tree took over).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from aiflow.bt import count_nodes, node_kinds, render_png, render_text, to_dot
from tasks import _bounds
from tasks._bounds import MAX_TRIALS, bounded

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


def _summary(episodes) -> dict:
    successes = [e for e in episodes if e.success]
    return {
        "success_rate": float(np.mean([e.success for e in episodes])),
        "mean_ticks": float(np.mean([e.ticks for e in successes])) if successes else float("nan"),
        "wrong_transitions": float(np.mean([e.wrong_transitions for e in episodes])),
        "false_success_rate": float(np.mean([e.false_success for e in episodes])),
        "charged": float(np.mean([e.charged for e in episodes])),
    }


def _episodes(kind: str, scenario, config: WorldConfig, seeds, max_ticks: int, label: str):
    return [run_episode(kind, scenario, config, int(seed), max_ticks) for seed in tqdm(seeds, desc=label, leave=False)]


def run(config: Config) -> dict:
    _bounds.check(config)
    out = Path(config.out) if config.out else None
    seeds = config.seed * 1_000_003 + np.arange(config.trials)
    metrics: dict = {}
    for name in config.scenarios:
        scenario = SCENARIOS[name]
        world_config = WorldConfig(error_rate=config.error_rate, event_rate=config.event_rate)
        reference = RetailWorld(scenario, world_config, 0)
        trees = {"prior_node_bt": PriorNodeAgent(reference, 0.05, 0.02).tree,
                 "classical_bt": ClassicalAgent(reference).tree}
        metrics[name] = {}
        for tree_name, tree in trees.items():
            episodes = _episodes(KINDS[tree_name], scenario, world_config, seeds, config.max_ticks,
                                 f"{name} {tree_name}")
            metrics[name][tree_name] = {
                **_summary(episodes), "nodes": count_nodes(tree), "node_kinds": node_kinds(tree),
            }
            if out is not None:
                render_png(tree, out / f"{name}_{tree_name}.png", f"{name}: {tree_name} ({count_nodes(tree)} nodes)")
                (out / f"{name}_{tree_name}.txt").write_text(render_text(tree) + "\n")
                (out / f"{name}_{tree_name}.dot").write_text(to_dot(tree))

    if config.sweep_trials > 0 and config.noise_levels:
        sweep_seeds = config.seed * 1_000_003 + 500_000 + np.arange(config.sweep_trials)
        metrics["noise_sweep"] = {"error_rate": list(config.noise_levels)}
        for name in config.scenarios:
            metrics["noise_sweep"][name] = {}
            for tree_name in TREES:
                rows = [
                    _summary(_episodes(KINDS[tree_name], SCENARIOS[name],
                                       WorldConfig(error_rate=level, event_rate=config.event_rate), sweep_seeds,
                                       config.max_ticks, f"sweep {name} {tree_name} e={level}"))
                    for level in config.noise_levels
                ]
                metrics["noise_sweep"][name][tree_name] = {key: [row[key] for row in rows] for key in rows[0]}
        if out is not None:
            _plot_sweep(metrics["noise_sweep"], config.scenarios, out / "noise_sweep.png")
    if out is not None:
        example = run_episode("prior", SCENARIOS[config.scenarios[0]],
                              WorldConfig(error_rate=config.error_rate, event_rate=config.event_rate),
                              int(seeds[0]), config.max_ticks, record=True)
        _plot_trace(example, SCENARIOS[config.scenarios[0]], out / "belief_trace.png")
    return metrics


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
