"""Generic cost terms (any simulator whose state has the named entries): distances, goals, clearances,
contact forces and effort. Each maps a rollout ``(B, K, T)`` and the inputs ``(B, K, T, m)`` to ``(B, K, T)``.
"""

from __future__ import annotations

import math
import numbers

import torch

from aiflow.mppi.costs.base import CostTerm, GoalTerm
from aiflow.mppi.validation import real_tensor
from physics.protocol import Rollout


def euclidean_norm(vector: torch.Tensor) -> torch.Tensor:
    """``||v||`` over the last dimension (``torch.hypot`` for planar vectors: much cheaper than ``norm`` on a last
    dimension of 2)."""
    if vector.shape[-1] == 2:
        return torch.hypot(vector[..., 0], vector[..., 1])
    return torch.linalg.vector_norm(vector, dim=-1)


def euclidean_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``||a - b||`` over the last dimension, broadcasting ``a`` and ``b``; for planar points coordinate by
    coordinate (no ``(..., 2)`` difference of strided state views)."""
    if a.shape[-1] == 2 and b.shape[-1] == 2:
        return torch.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1])
    return euclidean_norm(a - b)


def wrap_angle(angle: torch.Tensor, symmetry: int = 1) -> torch.Tensor:
    """``angle`` wrapped to ``[-pi/n, pi/n)`` for an object with n-fold rotational symmetry (n = 1: none):
    ``wrap_n(a) = ((a + pi/n) mod 2pi/n) - pi/n``."""
    if isinstance(symmetry, bool) or not isinstance(symmetry, numbers.Integral) or symmetry < 1:
        raise ValueError(f"symmetry: expected an int >= 1, got {symmetry!r}")
    period = 2 * math.pi / symmetry
    return torch.remainder(angle + period / 2, period) - period / 2


class PositionToGoal(GoalTerm):
    """``||p - p_G||`` for the state entry ``key`` ``(..., d)`` (the robot in motion planning, the object in
    pushing); goal ``(d,)`` or ``(B, d)``."""

    def __init__(self, key: str, goal):
        goal = real_tensor(goal, "goal", torch.float32, "cpu")
        super().__init__(goal, tuple(goal.shape[-1:]))
        self.key = key

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        return euclidean_distance(rollout.states[self.key], self.broadcast_goal())


class OrientationToGoal(GoalTerm):
    """``|wrap_n(psi - psi_G)|`` for the yaw entry ``key`` with the object's n-fold ``symmetry``; goal ``()``
    or ``(B,)`` (rad)."""

    def __init__(self, goal_yaw, key: str = "object_yaw", symmetry: int = 1):
        if not isinstance(symmetry, int) or symmetry < 1:
            raise ValueError(f"symmetry: expected an int >= 1, got {symmetry!r}")
        super().__init__(goal_yaw, ())
        self.key, self.symmetry = key, symmetry

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        yaw = rollout.states[self.key]
        if yaw.shape[-1:] == (1,):
            yaw = yaw[..., 0]
        return wrap_angle(yaw - self.broadcast_goal(), self.symmetry).abs()


class Distance(CostTerm):
    """``||p_a - p_b||`` between two state entries ``key_a``, ``key_b`` (e.g. robot and object)."""

    def __init__(self, key_a: str, key_b: str):
        super().__init__()
        self.key_a, self.key_b = key_a, key_b

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        return euclidean_distance(rollout.states[self.key_a], rollout.states[self.key_b])


class ContactForce(CostTerm):
    """``sum_c |F_c|`` over the selected contact groups (column indices, default all) of
    ``rollout.contact_forces``; with a simulator, ``sim.contact_group_indices(names)`` gives the indices of
    named groups."""

    def __init__(self, groups: tuple[int, ...] | None = None):
        super().__init__()
        if groups is not None and any(not isinstance(g, int) or g < 0 for g in groups):
            raise ValueError(f"groups: expected non-negative column indices, got {groups!r}")
        self.groups = None if groups is None else tuple(groups)
        # consecutive groups are a slice (a view), not a gather
        consecutive = bool(groups) and list(groups) == list(range(groups[0], groups[0] + len(groups)))
        self._slice = slice(groups[0], groups[0] + len(groups)) if consecutive else None

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        forces = rollout.contact_forces
        if self.groups is not None and len(self.groups) < forces.shape[-1]:
            forces = forces[..., self._slice] if self._slice is not None else forces[..., list(self.groups)]
        return forces.abs().sum(-1)


class CircleClearance(CostTerm):
    """Obstacle penalty from exact clearances ``d_j = ||p - c_j|| - r_j - r`` to circles ``[x, y, r_j]``:
    ``sum_j relu(margin - d_j) / margin + 1[d_j < 0]`` (a graded margin plus a step for actual collisions).

    Works on positions only, so the same term scores a Warp rollout and a torch-dynamics rollout.
    """

    def __init__(self, circles: torch.Tensor, robot_radius: float, margin: float = 0.1, key: str = "robot_pos"):
        super().__init__()
        if not (0 < margin < math.inf and 0 <= robot_radius < math.inf):  # NaN fails both
            raise ValueError(f"margin must be finite and > 0 and robot_radius finite and >= 0, got {margin!r} and "
                             f"{robot_radius!r}")  # fmt: skip
        circles = real_tensor(circles, "circles", torch.float32, "cpu")
        if circles.numel() % 3 or (circles.ndim == 2 and circles.shape[1] != 3) or circles.ndim > 2:
            raise ValueError(f"circles: expected (J, 3) rows [x, y, r], got shape {tuple(circles.shape)}")
        circles = circles.reshape(-1, 3)
        if not bool(torch.isfinite(circles).all()) or bool((circles[:, 2] < 0).any()):
            raise ValueError("circles: expected finite rows [x, y, r] with r >= 0")
        self.register_buffer("circles", circles)
        self.robot_radius, self.margin, self.key = robot_radius, margin, key

    def clearance(self, position: torch.Tensor) -> torch.Tensor:
        """``d`` ``(..., J)`` for positions ``(..., 2)``."""
        # per coordinate: a broadcast (..., J, 2) difference of a strided state view is several times slower
        dx = position[..., 0, None] - self.circles[:, 0]
        dy = position[..., 1, None] - self.circles[:, 1]
        return torch.hypot(dx, dy) - (self.circles[:, 2] + self.robot_radius)

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        d = self.clearance(rollout.states[self.key])
        graded = (self.margin - d).clamp_(min=0.0).mul_(1.0 / self.margin)
        return graded.add_(d < 0).sum(-1)


class ControlEffort(CostTerm):
    """``||v_t||^2``."""

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        return (controls**2).sum(-1)
