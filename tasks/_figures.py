"""Figures shared by the planar MPPI tasks: a trajectory PNG and an animated GIF (matplotlib + pillow)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import animation
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon


def _box_corners(x: float, y: float, yaw: float, hx: float, hy: float) -> np.ndarray:
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return local @ rotation.T + np.array([x, y])


def draw_scene(ax, circles: np.ndarray, boxes: np.ndarray, limits: tuple[float, float, float, float]) -> None:
    """Obstacles: ``circles`` rows ``[x, y, r]``, ``boxes`` rows ``[x, y, yaw, h_x, h_y]``; axis limits."""
    for x, y, r in np.asarray(circles).reshape(-1, 3):
        ax.add_patch(Circle((x, y), r, color="0.4"))
    for x, y, yaw, hx, hy in np.asarray(boxes).reshape(-1, 5):
        ax.add_patch(Polygon(_box_corners(x, y, yaw, hx, hy), color="0.4"))
    ax.set_xlim(limits[0], limits[1])
    ax.set_ylim(limits[2], limits[3])
    ax.set_aspect("equal")


def _object_patch(shape: str, size: tuple[float, ...], pose: np.ndarray, **style):
    if shape == "sphere":
        return Circle((pose[0], pose[1]), size[0], **style)
    return Polygon(_box_corners(pose[0], pose[1], pose[2], size[0], size[1]), **style)


def _draw_goal(ax, goal: np.ndarray, pushing: bool, shape: str, size: tuple[float, ...], label: str | None = None):
    """The goal: the object's outline at the goal pose ``[x, y(, yaw)]`` when ``pushing``, else a star at it."""
    if pushing:
        pose = np.array([goal[0], goal[1], goal[2] if len(goal) > 2 else 0.0])
        ax.add_patch(_object_patch(shape, size, pose, fill=False, color="g", ls="--"))
    else:
        ax.plot(goal[0], goal[1], "g*", ms=14, label=label)


def trajectory_figure(
    path: Path,
    robot: np.ndarray,
    robot_radius: float,
    circles: np.ndarray,
    boxes: np.ndarray,
    limits,
    goal: np.ndarray,
    title: str,
    obj: np.ndarray | None = None,
    object_shape: str = "box",
    object_size: tuple[float, ...] = (0.0,),
) -> None:
    """PNG of one run: robot path ``(N, 2)``, optional object poses ``(N, 3)`` [x, y, yaw] and the goal."""
    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    draw_scene(ax, circles, boxes, limits)
    ax.plot(robot[:, 0], robot[:, 1], "b-", lw=1.5, label="robot")
    ax.add_patch(Circle(robot[-1, :2], robot_radius, fill=False, color="b"))
    if obj is not None:
        ax.plot(obj[:, 0], obj[:, 1], "r-", lw=1.5, label="object")
        for pose in obj[:: max(1, len(obj) // 6)]:
            ax.add_patch(_object_patch(object_shape, object_size, pose, fill=False, color="r", alpha=0.4))
        ax.add_patch(_object_patch(object_shape, object_size, obj[-1], fill=False, color="r"))
    _draw_goal(ax, goal, obj is not None, object_shape, object_size, label="goal")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def trajectory_gif(
    path: Path,
    robot: np.ndarray,
    robot_radius: float,
    circles: np.ndarray,
    boxes: np.ndarray,
    limits,
    goal: np.ndarray,
    obj: np.ndarray | None = None,
    object_shape: str = "box",
    object_size: tuple[float, ...] = (0.0,),
    max_frames: int = 60,
    fps: int = 10,
) -> None:
    """Animated GIF of one run (every n-th step, at most ``max_frames`` frames)."""
    fig = Figure(figsize=(4, 4))
    ax = fig.subplots()
    draw_scene(ax, circles, boxes, limits)
    frames = np.unique(np.linspace(0, len(robot) - 1, min(max_frames, len(robot))).astype(int))
    _draw_goal(ax, goal, obj is not None, object_shape, object_size)
    (line,) = ax.plot([], [], "b-", lw=1)
    robot_patch = ax.add_patch(Circle(robot[0, :2], robot_radius, color="b", alpha=0.7))
    object_patches = []

    def update(i):
        line.set_data(robot[: i + 1, 0], robot[: i + 1, 1])
        robot_patch.center = (robot[i, 0], robot[i, 1])
        for patch in object_patches:
            patch.remove()
        object_patches.clear()
        if obj is not None:
            object_patches.append(ax.add_patch(_object_patch(object_shape, object_size, obj[i], color="r", alpha=0.6)))
        return [line, robot_patch, *object_patches]

    movie = animation.FuncAnimation(fig, update, frames=frames, blit=False)
    movie.save(path, writer=animation.PillowWriter(fps=fps))
