"""Shared by the Newton arm tasks: the arm-push cost terms of C. Pezzato's thesis (ch. 6) over Newton rollouts,
and the figures (top view PNG, 3-D GIF of the arm drawn from its link frames with matplotlib, offscreen).

Push cost (per step, end-effector point ``p_R`` = the stick tip, object ``p_O``, goal ``(p_G, psi_G)``, planar
distances in x-y):
``w_t ||p_R - p_O|| + w_Op ||p_G - p_O|| + w_Or |psi_O - psi_G| + w_a (cos alpha + 1)
+ w_ee_r ||[roll, pitch]|| + w_ee_h |p_R,z - d_h|``, ``cos alpha = (p_R - p_O).(p_G - p_O) / (||.|| ||.||)``;
roll and pitch are those of the tool axis away from pointing straight down.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from aiflow.mppi.costs import CostTerm, GoalTerm, WeightedCost, wrap_angle

_EPS = 1e-9


def effective_sample_bounds(bounds: tuple[float, float], samples: int) -> tuple[float, float]:
    """``(eta_min, eta_max)`` of the MPPI temperature search over ``samples`` weighted samples: the counts
    ``bounds``, each clamped to ``samples``. Counts, not shares of K: bounds of 5-10 % of K keep 25-50 samples in the
    weighted mean at K = 500, which made the arm push worse with more samples (docs/experiments/arm-push.md); the
    stacking blend of 10-20 samples that worked at K = 96 stays as sharp at K = 192."""
    if samples < 1:
        raise ValueError(f"samples: expected a positive count, got {samples}")
    return tuple(min(float(bound), float(samples)) for bound in bounds)


def quaternion_yaw(quat: torch.Tensor) -> torch.Tensor:
    """Yaw ``(...)`` [rad] of quaternions ``(..., 4)`` (x, y, z, w)."""
    x, y, z, w = quat.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def tool_axis(quat: torch.Tensor) -> torch.Tensor:
    """The link's z axis in the world ``(..., 3)`` for quaternions ``(..., 4)`` (x, y, z, w)."""
    x, y, z, w = quat.unbind(-1)
    return torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], dim=-1)


class PlanarGoalDistance(GoalTerm):
    """``||p_G - p_O||`` in x-y; goal ``[x, y, yaw]`` (shared or per problem)."""

    def __init__(self, goal):
        super().__init__(goal, (3,))

    def forward(self, rollout, controls):
        obj, goal = rollout.states["object_pos"], self.broadcast_goal()
        return torch.hypot(obj[..., 0] - goal[..., 0], obj[..., 1] - goal[..., 1])


class GoalYaw(GoalTerm):
    """``|wrap(psi_O - psi_G, n)|`` with the object's n-fold symmetry."""

    def __init__(self, goal, symmetry: int = 1):
        super().__init__(goal, (3,))
        self.symmetry = symmetry

    def forward(self, rollout, controls):
        yaw = quaternion_yaw(rollout.states["object_quat"])
        return wrap_angle(yaw - self.broadcast_goal()[..., 2], self.symmetry).abs()


class TipToObject(CostTerm):
    """``||p_R - p_O||`` in x-y."""

    def forward(self, rollout, controls):
        tip, obj = rollout.states["ee_pos"], rollout.states["object_pos"]
        return torch.hypot(tip[..., 0] - obj[..., 0], tip[..., 1] - obj[..., 1])


class TipAlignment(GoalTerm):
    """``cos alpha + 1`` in x-y: zero with the tip right behind the object as seen from the goal.

    ``fade`` ``(r_0, r_1)`` [m], optional: the term times ``clamp((d - r_0) / (r_1 - r_0), 0, 1)`` with ``d =
    ||p_G - p_O||``, so it vanishes within ``r_0`` of the goal. There the box-to-goal direction is a millimetre
    residual's: it parks the tip on whichever side that residual points to, not where a rotation needs it, and
    the orientation term is left to decide where the tip goes (docs/experiments/arm-push.md)."""

    def __init__(self, goal, fade: tuple[float, float] | None = None):
        super().__init__(goal, (3,))
        if fade is not None and not (len(fade) == 2 and 0 <= fade[0] < fade[1] and math.isfinite(fade[1])):
            raise ValueError(f"fade: expected (r_0, r_1) with 0 <= r_0 < r_1 finite, got {fade}")
        self.fade = None if fade is None else (float(fade[0]), float(fade[1]))

    def forward(self, rollout, controls):
        tip, obj, goal = rollout.states["ee_pos"], rollout.states["object_pos"], self.broadcast_goal()
        rx, ry = tip[..., 0] - obj[..., 0], tip[..., 1] - obj[..., 1]
        gx, gy = goal[..., 0] - obj[..., 0], goal[..., 1] - obj[..., 1]
        distance = torch.hypot(gx, gy)
        value = (rx * gx + ry * gy) / (torch.hypot(rx, ry) * distance + _EPS) + 1
        if self.fade is None:
            return value
        inner, outer = self.fade
        return value * ((distance - inner) / (outer - inner)).clamp(0.0, 1.0)


class TipReach(CostTerm):
    """``max(0, ||p_R - p_O|| - r)`` in x-y: the tip's distance beyond ``radius`` [m] from the object. With
    ``r`` a few centimetres beyond the object's footprint it is zero while the tip pushes or goes round the
    object, and pulls a tip that has lost the object back (``w_t ||p_R - p_O||`` alone, at the thesis's weight,
    left it standing 6-19 cm off the box for seconds)."""

    def __init__(self, radius: float):
        super().__init__()
        if not (math.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius: expected a finite distance >= 0 [m], got {radius}")
        self.radius = float(radius)

    def forward(self, rollout, controls):
        tip, obj = rollout.states["ee_pos"], rollout.states["object_pos"]
        return (torch.hypot(tip[..., 0] - obj[..., 0], tip[..., 1] - obj[..., 1]) - self.radius).clamp_min(0.0)


class ObjectHeight(CostTerm):
    """``max(0, |p_O,z - h_0| - m)``: the object's height off its resting height ``h_0`` [m] beyond a dead band
    ``m`` (default 0). Zero while the object slides on the table; it grows when the object tips over (its centre
    rises over an edge), is lifted on the stick or falls off the table. The band: XPBD's table contact lets a
    resting 10 cm box sink 2.7 mm and a pushed one 4-7 mm, which without it cost a push 0.1-0.2 a state at weight
    50, more than the last centimetre or tenth of a radian it would gain (docs/experiments/arm-push.md)."""

    def __init__(self, rest_height: float, margin: float = 0.0):
        super().__init__()
        if not math.isfinite(rest_height):
            raise ValueError(f"rest_height: expected a finite height [m], got {rest_height}")
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin: expected a finite distance >= 0 [m], got {margin}")
        self.rest_height, self.margin = float(rest_height), float(margin)

    def forward(self, rollout, controls):
        offset = (rollout.states["object_pos"][..., 2] - self.rest_height).abs()
        return offset if self.margin == 0 else (offset - self.margin).clamp_min(0.0)


class TipTurn(GoalTerm):
    """``min_m [||p_R - p_T(m)|| + detour(m)] clamp((|e| - e_0) / (e_1 - e_0), 0, 1)`` in x-y: the tip's distance
    from the contact point of a face whose push turns the object toward its goal yaw and moves it toward its goal
    position.

    At the goal position a push through a face's centre only moves the object; turning it needs a push off the
    centre line, on the side that gives the torque's sign, a few centimetres along the face: farther than a
    horizon's samples reach while no state on the way costs less, so the tip stood beside a face with the box at
    rest at the goal, 0.17-0.63 rad off, for seconds (docs/experiments/arm-push.md). With the orientation error
    ``e = wrap(psi_O - psi_G)``, a face of the object (a square prism of half-width ``half_width``) with outward
    normal ``m`` and ``t = e_z x m``, the face's turning point is ``p_T(m) = p_O + (half_width + r_s) m - sign(e)
    b t`` (``r_s`` the stick's radius; a push on ``-m`` at ``+b t`` turns the object counter-clockwise). A face
    that pushes the object away from the goal direction ``g`` (a unit vector) costs a detour ``k (1 + m.g) min(1,
    d / r_g)``, ``d = ||p_G - p_O||`` (``k`` = ``detour``: zero for the face behind the object, ``2 k`` for the one
    ahead; weighted out within ``r_g`` of the goal, where its direction is a millimetre residual's). The minimum
    over the four faces does not jump where the best face changes. The term fades out from an error of ``e_1`` to
    ``e_0`` (``angles``), and is zero below: proportional to ``|e|`` down to zero, it made every small turn of a
    push cost (a 0.01 rad turn 0.07 with the tip 3.5 cm from a turning point, at weight 10), and the box at its
    goal yaw was not pushed at all. It does not fade in with the object's distance to the goal: a term that
    grows as the object nears its goal is a barrier in front of it (one faded in from 2 cm stopped boxes 2.3-2.8
    cm short, one from 4 cm at 3.6-4.1 cm)."""

    def __init__(self, goal, contact: float, offset: float, angles: tuple[float, float], goal_radius: float,
                 symmetry: int = 1, detour: float = 0.1):  # fmt: skip
        super().__init__(goal, (3,))
        if not (len(angles) == 2 and 0 <= angles[0] < angles[1] and math.isfinite(angles[1])):
            raise ValueError(f"angles: expected (e_0, e_1) with 0 <= e_0 < e_1 finite, got {angles}")
        for name, value in (("contact", contact), ("offset", offset), ("goal_radius", goal_radius)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive distance or angle, got {value}")
        if not (math.isfinite(detour) and detour >= 0):
            raise ValueError(f"detour: expected a finite distance >= 0 [m], got {detour}")
        self.contact, self.offset, self.goal_radius = float(contact), float(offset), float(goal_radius)
        self.angles = (float(angles[0]), float(angles[1]))
        self.symmetry, self.detour = symmetry, float(detour)

    def forward(self, rollout, controls):
        tip, obj, goal = rollout.states["ee_pos"], rollout.states["object_pos"], self.broadcast_goal()
        yaw = quaternion_yaw(rollout.states["object_quat"])
        error = wrap_angle(yaw - goal[..., 2], self.symmetry)
        c, s = yaw.cos(), yaw.sin()
        rx, ry = tip[..., 0] - obj[..., 0], tip[..., 1] - obj[..., 1]
        gx, gy = goal[..., 0] - obj[..., 0], goal[..., 1] - obj[..., 1]
        goal_distance = torch.hypot(gx, gy)
        local_x, local_y = c * rx + s * ry, -s * rx + c * ry  # the tip in the object's frame
        reach = (goal_distance / self.goal_radius).clamp(max=1.0)
        weight = reach / (goal_distance + _EPS)  # the goal's direction in the object's frame, times reach
        toward_x, toward_y = (c * gx + s * gy) * weight, (-s * gx + c * gy) * weight
        side = -torch.sign(error) * self.offset  # along t = e_z x m = (-m_y, m_x)
        distance = None
        for normal_x, normal_y in ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)):
            target_x, target_y = self.contact * normal_x - side * normal_y, self.contact * normal_y + side * normal_x
            detour = self.detour * (reach + normal_x * toward_x + normal_y * toward_y)  # 0 behind, 2 k ahead
            face = torch.hypot(local_x - target_x, local_y - target_y) + detour
            distance = face if distance is None else torch.minimum(distance, face)
        low, high = self.angles
        return distance * ((error.abs() - low) / (high - low)).clamp(0.0, 1.0)


class ToolTilt(CostTerm):
    """``||[roll, pitch]||`` of the tool axis ``a`` from straight down: ``(atan2(a_y, -a_z), atan2(a_x, -a_z))``."""

    def forward(self, rollout, controls):
        axis = tool_axis(rollout.states["ee_quat"])
        return torch.hypot(torch.atan2(axis[..., 1], -axis[..., 2]), torch.atan2(axis[..., 0], -axis[..., 2]))


class TipHeight(CostTerm):
    """``|p_R,z - d_h|``."""

    def __init__(self, height: float):
        super().__init__()
        self.height = height

    def forward(self, rollout, controls):
        return (rollout.states["ee_pos"][..., 2] - self.height).abs()


#: thesis tuning of the arm push (ch. 6)
THESIS_PUSH_WEIGHTS = {"w_t": 1.0, "w_Op": 16.0, "w_Or": 2.0, "w_a": 0.8, "w_ee_r": 0.5, "w_ee_h": 8.0}


def arm_push_cost(
    goal,
    push_height: float,
    weights: dict | None = None,
    symmetry: int = 1,
    alignment_fade: tuple[float, float] | None = None,
    reach: tuple[float, float] | None = None,
    object_height: tuple[float, ...] | None = None,
    turn: tuple[float, float, float, tuple[float, float], float] | None = None,
) -> WeightedCost:
    """The thesis arm-push cost as a :class:`~aiflow.mppi.costs.WeightedCost`; ``goal`` ``(3,)`` or ``(B, 3)``
    rows ``[x, y, yaw]``.

    Opt-in additions (none by default, so the cost is the thesis's): ``alignment_fade`` ``(r_0, r_1)`` fades the
    alignment term near the goal (:class:`TipAlignment`); ``reach`` ``(weight, radius)`` adds
    :class:`TipReach` as ``tip_reach``; ``object_height`` ``(weight, rest height[, margin])`` adds
    :class:`ObjectHeight` as ``object_height``; ``turn`` ``(weight, contact, offset, angles, goal radius)``
    adds :class:`TipTurn` as ``tip_turn``."""
    w = {**THESIS_PUSH_WEIGHTS, **(weights or {})}
    terms = {
        "tip_to_object": TipToObject(),
        "object_to_goal": PlanarGoalDistance(goal),
        "object_orientation": GoalYaw(goal, symmetry),
        "push_alignment": TipAlignment(goal, alignment_fade),
        "tool_tilt": ToolTilt(),
        "tip_height": TipHeight(push_height),
    }
    names = dict(
        tip_to_object="w_t",
        object_to_goal="w_Op",
        object_orientation="w_Or",
        push_alignment="w_a",
        tool_tilt="w_ee_r",
        tip_height="w_ee_h",
    )
    term_weights = {term: w[key] for term, key in names.items()}
    if reach is not None:
        terms["tip_reach"], term_weights["tip_reach"] = TipReach(reach[1]), float(reach[0])
    if object_height is not None:
        terms["object_height"] = ObjectHeight(*object_height[1:])
        term_weights["object_height"] = float(object_height[0])
    if turn is not None:
        weight, contact, offset, angles, goal_radius = turn
        terms["tip_turn"] = TipTurn(goal, contact, offset, angles, goal_radius, symmetry)
        term_weights["tip_turn"] = float(weight)
    return WeightedCost(terms, term_weights)


def final_cost(position: torch.Tensor, yaw: torch.Tensor, goal: torch.Tensor, symmetry: int = 1) -> torch.Tensor:
    """The thesis's final cost ``1.5 (|dx| + |dy|) + 0.01 |dpsi|`` ``(B,)`` for object positions ``(B, 2+)``,
    yaws ``(B,)`` and goals ``(B, 3)``."""
    d = (position[:, :2] - goal[:, :2]).abs().sum(-1)
    return 1.5 * d + 0.01 * wrap_angle(yaw - goal[:, 2], symmetry).abs()


# ------------------------------------------------------------------------------------------------ figures
def link_points(kinematics, q: np.ndarray) -> np.ndarray:
    """Points along the arm ``(N, L, 3)``: the base, every link origin, the end-effector point."""
    q = torch.as_tensor(q, dtype=torch.float64)
    frames = kinematics.chain.forward_kinematics(q, end_only=False)
    names = [name for name in frames if name != kinematics.chain._root.name]  # link order of the chain
    base = kinematics.base
    points = [base.expand(q.shape[0], 3)]
    points += [base + frames[name].get_matrix()[:, :3, 3] for name in names]
    tip, _ = kinematics.pose(q)
    points.append(tip)
    return torch.stack(points, dim=1).numpy()


def _box_edges(position, yaw, half):
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * np.asarray(half)
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    world = corners @ rotation.T + np.asarray(position)
    pairs = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    return [world[[i, j]] for i, j in pairs]


def arm_gif(
    path,
    arm_points: np.ndarray,
    object_poses: np.ndarray | None,
    half_extents,
    goal,
    limits,
    obstacles=(),
    max_frames: int = 50,
    fps: int = 10,
    title: str = "",
    goal_point=None,
) -> None:
    """3-D GIF: the arm as a polyline through its link origins ``(N, L, 3)``, the object box (poses ``(N, 4)``
    [x, y, z, yaw]) and the goal (box outline, or a star for a point goal), spheres of ``obstacles`` rows
    ``[x, y, z, r]``; ``goal_point`` [x, y, z] adds a star (an object's point goal)."""
    from matplotlib import animation
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.5, 4.5))
    ax = fig.add_subplot(projection="3d")
    frames = np.unique(np.linspace(0, len(arm_points) - 1, min(max_frames, len(arm_points))).astype(int))
    artists = []

    def update(i):
        for artist in artists:
            artist.remove()
        artists.clear()
        p = arm_points[i]
        artists.extend(ax.plot(p[:, 0], p[:, 1], p[:, 2], "o-", color="tab:blue", lw=3, ms=3))
        if object_poses is not None:
            for edge in _box_edges(object_poses[i, :3], object_poses[i, 3], half_extents):
                artists.extend(ax.plot(edge[:, 0], edge[:, 1], edge[:, 2], color="tab:red"))
        return artists

    if object_poses is not None and goal is not None:
        z = object_poses[0, 2]
        for edge in _box_edges((goal[0], goal[1], z), goal[2], half_extents):
            ax.plot(edge[:, 0], edge[:, 1], edge[:, 2], "--", color="tab:green")
    elif goal is not None:
        ax.scatter([goal[0]], [goal[1]], [goal[2]], marker="*", s=120, color="tab:green")
    if goal_point is not None:
        ax.scatter([goal_point[0]], [goal_point[1]], [goal_point[2]], marker="*", s=120, color="tab:green")
    u, v = np.mgrid[0 : 2 * np.pi : 12j, 0 : np.pi : 8j]
    for x, y, z, r in np.asarray(obstacles, dtype=float).reshape(-1, 4):
        ax.plot_wireframe(
            x + r * np.cos(u) * np.sin(v), y + r * np.sin(u) * np.sin(v), z + r * np.cos(v), color="0.5", lw=0.5
        )
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_zlim(*limits[2])
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title, fontsize=9)
    movie = animation.FuncAnimation(fig, update, frames=frames, blit=False)
    movie.save(path, writer=animation.PillowWriter(fps=fps))
