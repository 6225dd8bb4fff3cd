"""Render behaviour trees as text, DOT source and PNG figures (matplotlib; no graphviz binary needed)."""

from __future__ import annotations

from pathlib import Path

import py_trees

from .nodes import PriorNode


def count_nodes(root: py_trees.behaviour.Behaviour) -> int:
    """Number of behaviours in the tree (control, condition, action and prior nodes)."""
    return sum(1 for _ in root.iterate())


def node_kinds(root: py_trees.behaviour.Behaviour) -> dict[str, int]:
    """Count the nodes by kind: ``control``, ``condition``, ``action``, ``prior``."""
    from .nodes import Condition

    kinds = {"control": 0, "condition": 0, "action": 0, "prior": 0}
    for node in root.iterate():
        if isinstance(node, py_trees.composites.Composite | py_trees.decorators.Decorator):
            kinds["control"] += 1
        elif isinstance(node, PriorNode):
            kinds["prior"] += 1
        elif isinstance(node, Condition):
            kinds["condition"] += 1
        else:
            kinds["action"] += 1
    return kinds


def render_text(root: py_trees.behaviour.Behaviour, show_status: bool = False) -> str:
    """Unicode drawing of the tree (py_trees' own)."""
    return py_trees.display.unicode_tree(root, show_status=show_status)


def to_dot(root: py_trees.behaviour.Behaviour) -> str:
    """DOT source of the tree (render with ``dot -Tpng`` where graphviz is installed)."""
    return py_trees.display.dot_tree(root).to_string()


def _symbol(node) -> tuple[str, str]:
    if isinstance(node, py_trees.composites.Sequence):
        return "→", "#dfe7fd"
    if isinstance(node, py_trees.composites.Selector):
        return "?", "#fde2cf"
    if isinstance(node, py_trees.composites.Parallel):
        return "⇉", "#e9e1f7"
    if isinstance(node, py_trees.decorators.Decorator):
        return "◇", "#eeeeee"
    if isinstance(node, PriorNode):
        return "prior", "#c9f2d0"
    from .nodes import Condition

    if isinstance(node, Condition):
        return "cond", "#fff6bf"
    return "act", "#e6e6e6"


def render_png(root: py_trees.behaviour.Behaviour, path: str | Path, title: str | None = None) -> Path:
    """Draw the tree top-down to a PNG file and return its path."""
    from matplotlib.figure import Figure

    positions: dict[int, tuple[float, float]] = {}
    next_leaf = [0.0]

    def place(node, depth: int) -> float:
        children = list(node.children) if isinstance(node, py_trees.composites.Composite) else []
        if isinstance(node, py_trees.decorators.Decorator):
            children = [node.decorated]
        if not children:
            x = next_leaf[0]
            next_leaf[0] += 1.0
        else:
            xs = [place(child, depth + 1) for child in children]
            x = sum(xs) / len(xs)
        positions[id(node)] = (x, -depth)
        return x

    place(root, 0)
    depth = 1 - min(y for _, y in positions.values())
    fig = Figure(figsize=(max(4.0, 1.6 * next_leaf[0]), 1.3 * depth + 0.6))
    ax = fig.subplots()
    for node in root.iterate():
        x, y = positions[id(node)]
        if node.parent is not None:
            px, py = positions[id(node.parent)]
            ax.plot([px, x], [py - 0.18, y + 0.18], color="#777777", lw=1, zorder=1)
        symbol, colour = _symbol(node)
        label = node.name if symbol in ("prior", "cond", "act") else f"{symbol} {node.name}"
        ax.text(
            x,
            y,
            label,
            ha="center",
            va="center",
            fontsize=7,
            zorder=2,
            bbox={"boxstyle": "round,pad=0.3", "fc": colour, "ec": "#555555"},
        )
    ax.set_xlim(-0.8, next_leaf[0] - 0.2)
    ax.set_ylim(-depth + 0.4, 0.6)
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=9)
    path = Path(path)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    return path
