"""The pre-push approach skill of the arm-push task: before the push controller starts, the stick's tip is brought
to a pose behind the object, at the push height and clear of it, by a fixed path tracked in joint velocities.

The skill a behaviour tree or a TAMP layer would put before "push": "approach", then "push". It exists because
MPPI, started with the tip 6 cm above the push height and 13 cm behind the object, moved the tip across faster
than down and met a 10 cm box 7.6 cm up, above its centre, and tipped it (docs/experiments/arm-push.md).

Approach pose (:func:`approach_pose`), per episode with the object's centre ``p_O``, the goal's ``p_G`` (x-y) and
the standoff ``d``::

    n = (p_G - p_O) / ||p_G - p_O||          (the push direction; with the goal on the object: p_O - p_R)
    p_A = (p_O - d n, h)                      (behind the object, at the push height h)

with ``d`` the object's contact radius (its footprint radius plus the stick's) plus a margin, so that the tip
there touches the object whatever its yaw.

Path (:func:`approach_path`): straight down at the tip's x-y to ``h``, then round the object in polar
coordinates about its centre, the radius and the angle interpolated linearly (the angle the short way round)::

    r(s) = (1 - s) r_0 + s d,   theta(s) = theta_0 + s wrap(theta_A - theta_0),   s in [0, 1]

The radius stays at or above ``min(r_0, d)``, so a tip that starts outside the contact radius never enters it:
the object is not touched on the way. The path is sampled at a constant tip speed (:func:`path_targets`); the arm
(kinematic, joint-velocity commanded) tracks it closed-loop, ``u = clip((q*_k - q) / dt, +-qd_max)`` with ``q*_k``
the inverse kinematics of the k-th target with the tool pointing down.

Shapes: ``B`` episodes; positions ``(B, 3)`` [m], x-y ``(B, 2)``.
"""

from __future__ import annotations

import math

import torch

from aiflow.mppi.costs import wrap_angle


def approach_pose(
    object_pos: torch.Tensor, goal: torch.Tensor, standoff: float, height: float, tip: torch.Tensor | None = None
) -> torch.Tensor:
    """The approach pose ``(B, 3)``: ``standoff`` [m] behind the object's centre ``object_pos`` ``(B, 2+)`` along
    the push direction to ``goal`` ``(B, 2+)`` (x-y used), at ``height`` [m].

    A goal on the object's centre (within 1 mm; a rotation in place) has no push direction: the tip's
    ``(B, 2+)`` direction to the object is used instead, and without ``tip`` such a goal is refused."""
    if standoff <= 0:
        raise ValueError(f"standoff: expected a positive distance [m], got {standoff}")
    object_xy, goal_xy = object_pos[..., :2], goal[..., :2]
    if object_xy.shape != goal_xy.shape or object_xy.dim() != 2:
        raise ValueError(f"object_pos, goal: expected (B, 2+) each, got {tuple(object_pos.shape)}, {tuple(goal.shape)}")
    direction = goal_xy - object_xy
    length = direction.norm(dim=-1, keepdim=True)
    on_object = length[:, 0] < 1e-3
    if bool(on_object.any()):
        if tip is None:
            raise ValueError("goal: on the object's centre (no push direction); pass tip to approach from its side")
        from_tip = object_xy - tip[..., :2]
        direction = torch.where(on_object[:, None], from_tip, direction)
        length = direction.norm(dim=-1, keepdim=True)
    xy = object_xy - standoff * direction / length
    return torch.cat([xy, torch.full_like(xy[:, :1], height)], dim=-1)


def approach_path(tip: torch.Tensor, object_pos: torch.Tensor, target: torch.Tensor, points: int = 64) -> torch.Tensor:
    """The path ``(B, 1 + 2 points, 3)`` from the tip ``(B, 3)`` to ``target`` ``(B, 3)`` round the object's
    centre ``object_pos`` ``(B, 2+)``: down (or up) at the tip's x-y to the target's height, then the polar
    interpolation of the module docstring at that height."""
    fractions = torch.linspace(0, 1, points + 1, dtype=tip.dtype)[1:]
    descent = tip[:, None, :].repeat(1, points + 1, 1)
    descent[:, 1:, 2] = tip[:, None, 2] + fractions * (target[:, None, 2] - tip[:, None, 2])
    start, end = tip[:, :2] - object_pos[:, :2], target[:, :2] - object_pos[:, :2]
    radius0, radius1 = start.norm(dim=-1, keepdim=True), end.norm(dim=-1, keepdim=True)
    angle0 = torch.atan2(start[:, 1:2], start[:, 0:1])
    turn = wrap_angle(torch.atan2(end[:, 1:2], end[:, 0:1]) - angle0)  # the short way round
    radius, angle = radius0 + fractions * (radius1 - radius0), angle0 + fractions * turn
    xy = object_pos[:, None, :2] + radius[..., None] * torch.stack([angle.cos(), angle.sin()], dim=-1)
    travel = torch.cat([xy, target[:, None, 2:3].expand(-1, points, 1)], dim=-1)
    return torch.cat([descent, travel], dim=1)


def path_targets(path: torch.Tensor, step_length: float) -> torch.Tensor:
    """Points ``(B, S, 3)`` along ``path`` ``(B, N, 3)`` every ``step_length`` [m] of its length (the tip's
    speed times the control period), the last one the path's end; ``S`` is the longest path's count, a shorter
    path's end repeated."""
    if step_length <= 0:
        raise ValueError(f"step_length: expected a positive length [m], got {step_length}")
    arc = torch.cat([torch.zeros_like(path[:, :1, 0]), (path[:, 1:] - path[:, :-1]).norm(dim=-1).cumsum(1)], 1)
    steps = max(1, math.ceil(float(arc[:, -1].max()) / step_length))
    wanted = torch.minimum(step_length * torch.arange(1, steps + 1, dtype=path.dtype), arc[:, -1:])  # (B, S)
    upper = torch.searchsorted(arc.contiguous(), wanted.contiguous()).clamp(1, path.shape[1] - 1)
    lower = upper - 1
    arc_low, arc_high = arc.gather(1, lower), arc.gather(1, upper)
    weight = ((wanted - arc_low) / (arc_high - arc_low).clamp_min(1e-12)).clamp(0, 1)[..., None]
    index = lambda i: path.gather(1, i[..., None].expand(-1, -1, 3))  # noqa: E731
    return index(lower) + weight * (index(upper) - index(lower))


class Approach:
    """The approach skill for a batch of ``B`` episodes: the path of the module docstring from the tip's pose to
    :func:`approach_pose`, sampled every ``speed * dt`` and solved for the joints once (``(B, S, n)``), then
    tracked by :meth:`command` one control period at a time until every arm holds the path's end.

    ``kinematics`` an :class:`physics.newton.kinematics.ArmKinematics`; ``q`` ``(B, n)`` and ``tip`` ``(B, 3)``
    the arm's joints and tip now; ``object_pos`` ``(B, 2+)``, ``goal`` ``(B, 2+)``; ``standoff``, ``height`` [m]
    as in :func:`approach_pose`; ``speed`` the tip's speed along the path [m/s]; ``max_joint_speed`` [rad/s];
    ``max_hold`` control periods allowed past the path's end for the arm to catch up."""

    def __init__(self, kinematics, q: torch.Tensor, tip: torch.Tensor, object_pos: torch.Tensor, goal: torch.Tensor,
                 standoff: float, height: float, speed: float, dt: float, max_joint_speed: float,
                 max_hold: int = 25):  # fmt: skip
        if speed <= 0 or dt <= 0 or max_joint_speed <= 0:
            raise ValueError(f"speed, dt, max_joint_speed: expected positive, got {speed}, {dt}, {max_joint_speed}")
        tip, object_pos = tip.double(), object_pos.double()
        self.pose = approach_pose(object_pos, goal.double(), standoff, height, tip)
        self.targets = path_targets(approach_path(tip, object_pos, self.pose), speed * dt)  # (B, S, 3)
        batch, steps = self.targets.shape[:2]
        seeds = q.double().repeat_interleave(steps, 0)
        self.joints = kinematics.solve(self.targets.reshape(-1, 3), q_init=seeds).reshape(batch, steps, -1)
        self.dt, self.max_joint_speed, self.limit = dt, max_joint_speed, steps + max_hold
        self.steps = 0

    @property
    def length(self) -> int:
        """The path's control periods ``S`` (the longest episode's)."""
        return self.targets.shape[1]

    def command(self, q: torch.Tensor) -> torch.Tensor | None:
        """Joint velocities ``(B, n)`` toward the next path point from the joints ``q`` ``(B, n)`` now, or None
        once every arm is within 1 mrad of the path's end (or ``max_hold`` periods past it)."""
        index = min(self.steps, self.length - 1)
        error = self.joints[:, index] - q.double()
        if self.steps >= self.length and (float(error.abs().max()) < 1e-3 or self.steps >= self.limit):
            return None
        self.steps += 1
        return (error / self.dt).clamp(-self.max_joint_speed, self.max_joint_speed).to(q.dtype)
