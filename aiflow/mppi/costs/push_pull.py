"""Push and pull costs of the multi-modal planar task (Pezzato's thesis, ch. 7; Zhang et al., RA-L 2024).

With robot, object and goal positions ``p_R``, ``p_O``, ``p_G``, the object yaw ``psi_O``, the goal yaw
``psi_G``, the commanded planar velocity ``u = (v_x, v_y)`` and ``cos theta = (p_R - p_O).(p_G - p_O) /
(||p_R - p_O|| ||p_G - p_O||)``, one step costs::

    C = w_ro ||p_R - p_O|| + w_og ||p_G - p_O|| + w_ori phi(psi_O, psi_G)              distances, orientation
        + w_push h(cos theta + m) + w_pull h(m - cos theta)                              alignment
        + w_act h((p_O - p_R).u / (||p_O - p_R|| ||u||)) [||p_R - p_O|| < d_act]         pull actuation
        + w_dyn exp(-||p_R - p_D(t)||) + w_coll sum |F_obstacle|                          dynamic obstacle, contact

with ``h(c) = max(c, 0)``. ``phi`` is the symmetric orientation error of a square: with the object axes
``u_1, u_2`` and the goal axes ``v_1, v_2``, ``phi = min over axis pairings (2 - |u_i.v_i| - |u_j.v_j|) =
2 - 2 max(|cos d|, |sin d|)``, ``d = psi_O - psi_G``. The push cost wants the robot behind the object
(``cos theta <= 0``), the pull cost between object and goal (``cos theta >= 0``) and inputs that move away
from the object once it is near it (``w_act``, gated at ``d_act`` = 0.5 m centre distance as in the research
code, else the robot could never approach; 0.5 m is inside the suction range of a face contact, 0.6 m was not
and stopped the robot short of the box when it came straight at it). The pulling worlds add suction
(:mod:`physics.planar_push`). The alignment margin ``m = 0`` is the research's ``h(cos theta)``; the default
``m = 1`` (zero only straight behind / in front) was needed here: with ``m = 0`` the push-only robot pushed
from the side, where the term is already zero, and 0 of 4 middle-corner trials reached the goal in 20 s (4 of
4 with ``m = 1``; measured while building the task, seed 0). ``p_D(t) = p_D + (t + 1) dt v_D`` is the
constant-velocity prediction of a dynamic obstacle (one per problem row, set by
:meth:`PushPullCost.set_obstacle`). The contact term sums the obstacle contact forces of every group (robot and
object), in every mode.

Optionally (:class:`CostToGo`, off by default) each skill adds a terminal cost-to-go, its estimated remaining
time to carry the object to the goal (drive round to the skill's contact point, carry at the skill's speed),
plus a reachability term for the contact point and a soft speed limit while carrying: with equal time weights
the global blend of M3P2I then compares the skills on the time they still need, beyond the short horizon.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import torch
import warp as wp
from torch import nn

from aiflow.mppi.costs.base import BoundCost
from aiflow.mppi.costs.push_kernel import float_array
from physics.protocol import Rollout
from physics.replay import RecordedLaunch, cached_descriptor

__all__ = ["PUSH_WEIGHTS", "PULL_WEIGHTS", "TERMS", "CostToGo", "PushPullCost", "StackedPushPullCost",
           "push_pull_kernel"]  # fmt: skip

TERMS = ("robot_to_object", "object_to_goal", "orientation", "push_alignment", "pull_alignment",
         "pull_actuation", "dynamic_obstacle", "collision")  # fmt: skip
PUSH_WEIGHTS = {"robot_to_object": 1.0, "object_to_goal": 6.0, "orientation": 3.0, "push_alignment": 2.0,
                "dynamic_obstacle": 1.0, "collision": 10.0}  # fmt: skip
PULL_WEIGHTS = {"robot_to_object": 2.0, "object_to_goal": 6.0, "orientation": 3.0, "pull_alignment": 2.0,
                "pull_actuation": 1.0, "dynamic_obstacle": 1.0, "collision": 10.0}  # fmt: skip
_EPS = 1e-9


@dataclass(frozen=True)
class CostToGo:
    """Terminal cost-to-go of one skill and its speed limit (both optional, all weights 0 by default).

    With the final state of a rollout, ``g = (p_G - p_O) / ||p_G - p_O||``, the contact point of the skill
    ``p_c = p_O + s R g`` (``s = -1`` push: behind the object; ``s = +1`` pull: between object and goal; ``R`` the
    robot-object centre distance at contact), ``rho = ||p_R - p_O||`` and ``phi`` the angle between ``p_R - p_O``
    and ``s g``, the estimated time still needed is::

        tau = f (|rho - R| + R phi) / v_R + ||p_G - p_O|| / v_s,    f = min(max(||p_G - p_O|| - d_tol, 0) / d_f, 1)

    (drive round the object to the contact point at the robot speed ``v_R``, then carry the object to the goal at
    the skill's transport speed ``v_s``; ``f`` fades the approach out over the last ``d_f`` before the goal
    tolerance ``d_tol``, where the contact point swings with every small move of the object and a pull into a goal
    near a wall must leave the straight line; ``d_f = 0``: ``f = 1``). The drive round takes the shorter arc ``phi``
    unless that one passes a wall too close to the object to drive between them (the circle of radius ``R`` about
    ``p_O`` leaves the robot centre's free space ``[-a, a]^2`` where it crosses that wall's normal, ``a`` =
    ``wall_bound``) and the other arc does not: then ``phi`` is the longer arc ``2 pi - phi``. Counting the shorter
    arc there held a robot in the gap between a box and the top wall, its cost rising either way round (multimodal
    disturbance, corner-corner: the placing push after the pull along the top wall). The goal is a pose: turning the
    object's yaw home takes time too, ``tau_turn = n |d| / omega_s`` with the symmetric yaw error ``d = wrap(psi_O -
    psi_G)`` of the square (in ``[-pi/4, pi/4]``), the rate ``omega_s`` at which the skill turns the object
    (``turn_rate``; 0: no turn term) and ``n = min(max(D - ||p_G - p_O||, 0) / (D - d_tol), 1)``, which lets the
    turn count in only within ``D`` (``turn_distance``; infinite: everywhere) of the goal and fully at the
    tolerance: far from the goal a yaw error can still be removed on the way, and counting it there stalled the
    transport (a pull out of a corner that turns the box). The terminal cost is::

        C_T = w_time (tau + tau_turn) + w_reach f sum_i max(|p_c,i| - b, 0)

    or, with ``concurrent_turn``, ``w_time (tau_a + sqrt(tau_c^2 + tau_turn^2)) + ...`` (``tau_a`` the approach,
    ``tau_c = ||p_G - p_O|| / v_s`` the carry): the turn is made while the object is carried (an off-centre push
    turns it as it moves it), so far from the goal, where the carry takes longer than the turn, a yaw error costs
    little time (``d/d tau_turn = tau_turn / sqrt(...)``) and near it the turn dominates. Counted in series, a push
    that turned the object further (a diagonal push turns a square towards 45 deg) cost more turn time than the
    carry it saved: the robot stopped behind the object's corner 0.84 m from the goal for the rest of the episode
    (push-only, middle-corner, seed 1).

    where ``b`` bounds the robot centre's free space ``[-b, b]^2`` (a contact point outside it, e.g. behind a box in
    a corner, cannot be reached) and ``p_c`` is the contact point of the side ``reach_side`` (default: the skill's
    own ``s``; a pull that hands the object over to a placing push counts the push's contact point,
    ``reach_side = -1``: it must leave the object where the push can take it; the pull along the top wall of the
    disturbed corner-corner run left the box 0.1-0.2 m above the goal's line, and no push could bring it down); the
    fade ``f`` applies here too: near the goal the contact point swings with every small move of the object, and
    unfaded the term held a box pushed along the top wall 0.15-0.25 m short of a goal below it (its contact point
    above the bound; multimodal disturbance, corner-corner). The running cost gains
    ``w_speed max(||u_xy|| - v_max, 0) [||p_R - p_O|| < d_speed]``, a soft speed limit of the skill while it carries
    the object (e.g. the slower pull of a suction grip; the approach is not limited).
    """

    side: float = -1.0
    time_weight: float = 0.0
    robot_speed: float = 0.5
    transport_speed: float = 0.5
    contact: float = 0.45
    tolerance: float = 0.0
    fade: float = 0.0
    reach_weight: float = 0.0
    bound: float = math.inf
    speed_weight: float = 0.0
    max_speed: float = math.inf
    speed_distance: float = math.inf
    turn_rate: float = 0.0
    turn_distance: float = math.inf
    wall_bound: float = math.inf
    reach_side: float = math.nan
    concurrent_turn: bool = False

    def __post_init__(self) -> None:
        if self.turn_rate < 0 or not math.isfinite(self.turn_rate):
            raise ValueError(f"turn_rate: expected a finite rate >= 0 (0: no turn term), got {self.turn_rate!r}")
        if self.turn_rate > 0 and not self.turn_distance > self.tolerance:
            raise ValueError(f"turn_distance: expected more than the tolerance {self.tolerance!r}, "
                             f"got {self.turn_distance!r}")  # fmt: skip
        if not self.wall_bound > 0:
            raise ValueError(f"wall_bound: expected > 0 (inf: no walls), got {self.wall_bound!r}")
        if not (math.isnan(self.reach_side) or self.reach_side in (-1.0, 1.0)):
            raise ValueError(f"reach_side: expected -1, +1 or nan (the skill's own side), got {self.reach_side!r}")

    def __hash__(self) -> int:
        """The hash of the fields, computed once (the instance is frozen): the kernels' tables are cached by these
        objects and looked up at every control step."""
        cached = self.__dict__.get("_hash")
        if cached is None:
            cached = hash(tuple(getattr(self, f.name) for f in fields(self)))
            object.__setattr__(self, "_hash", cached)
        return cached

    def terminal(self, rollout: Rollout, goal: torch.Tensor) -> torch.Tensor:
        """``C_T`` ``(B, K)`` of a rollout ``(B, K, T)`` (the per-row evaluation of a stack, with one row of
        parameters broadcast to every problem)."""
        return _stacked_cost_to_go(_cost_to_go_rows((self,), 1, rollout.contact_forces.device), rollout, goal)

    def running(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor | None:
        """``w_speed max(||u_xy|| - v_max, 0) [||p_R - p_O|| < d_speed]`` ``(B, K, T)``, None when the weight is
        0."""
        if self.speed_weight <= 0 or not math.isfinite(self.max_speed):
            return None
        cost = self.speed_weight * (controls[..., :2].norm(dim=-1) - self.max_speed).clamp_min(0)
        if math.isfinite(self.speed_distance):
            states = rollout.states
            near = (states["robot_pos"] - states["object_pos"]).norm(dim=-1) < self.speed_distance
            cost = cost * near
        return cost


_TO_GO_FIELDS = ("side", "time_weight", "robot_speed", "transport_speed", "contact", "tolerance", "fade",
                 "reach_weight", "bound", "turn_rate", "turn_distance", "wall_bound", "reach_side",
                 "concurrent_turn")  # fmt: skip


@functools.lru_cache(maxsize=64)
def _cost_to_go_rows(to_go: tuple[CostToGo, ...], rows: int, device: torch.device) -> dict[str, torch.Tensor] | None:
    """Per-row ``(N rows, 1)`` parameters of the members' cost-to-go (row block n from ``to_go[n]``; a fade of 0
    becomes a factor of 1 through ``fade_on``; the reach weight is 0 without a finite bound; the turn rate becomes
    ``turn_time`` ``1 / omega_s`` (0: no turn term) and an infinite turn distance a factor of 1 through
    ``turn_near_on``; ``concurrent_turn`` is 0 without a turn term), or None when no member has a terminal cost.
    Cached (read-only tensors): ``CostToGo`` is frozen, so equal members give equal tables."""
    if all(c.time_weight <= 0 and c.reach_weight <= 0 for c in to_go):
        return None
    table = {}
    for name in _TO_GO_FIELDS:
        values = [float(getattr(c, name)) for c in to_go]
        if name == "reach_side":  # the skill's own contact point unless a successor's is named
            values = [float(c.side) if math.isnan(v) else v for v, c in zip(values, to_go, strict=True)]
        if name == "reach_weight":  # no reach term without a finite bound
            values = [w if math.isfinite(c.bound) else 0.0 for w, c in zip(values, to_go, strict=True)]
        if name == "fade":
            table["fade_on"] = torch.tensor([float(v > 0) for v in values]).repeat_interleave(rows)[:, None]
            values = [v if v > 0 else 1.0 for v in values]
        if name == "concurrent_turn":  # without a turn term the serial sum is the exact carry
            values = [float(v > 0 and c.turn_rate > 0) for v, c in zip(values, to_go, strict=True)]
        if name == "turn_rate":
            name, values = "turn_time", [1.0 / v if v > 0 else 0.0 for v in values]
        if name == "turn_distance":  # the ramp's span D - d_tol (1 where the turn counts everywhere)
            finite = [math.isfinite(v) for v in values]
            table["turn_near_on"] = torch.tensor([float(f) for f in finite]).repeat_interleave(rows)[:, None]
            values = [v if f else 1.0 for v, f in zip(values, finite, strict=True)]
        table[name] = torch.tensor(values).repeat_interleave(rows)[:, None]
    table = {key: value.to(device=device, dtype=torch.float32) for key, value in table.items()}
    table["packed"] = torch.cat([table[name] for name in _KERNEL_FIELDS], dim=1).contiguous()  # the kernel's rows
    return table


#: the columns of the per-row parameters ``(R, 16)`` that :func:`cost_to_go_kernel` reads
_KERNEL_FIELDS = ("side", "time_weight", "robot_speed", "transport_speed", "contact", "tolerance", "fade",
                  "fade_on", "reach_weight", "bound", "turn_time", "turn_distance", "turn_near_on", "wall_bound",
                  "reach_side", "concurrent_turn")  # fmt: skip


@wp.func
def _remainder(value: float, period: float) -> float:
    """``value mod period`` with the sign of the (positive) divisor, as ``torch.remainder`` (fmod, then shifted)."""
    r = wp.mod(value, period)
    if r < 0.0:
        r += period
    return r


@wp.func
def _arc_blocked_at(start: float, span: float, ox: float, oy: float, radius: float, bound: float) -> bool:
    """``_arc_blocked`` of one sample."""
    blocked = False
    for k in range(4):
        clearance = bound - ox
        if k == 1:
            clearance = bound - oy
        elif k == 2:
            clearance = bound + ox
        elif k == 3:
            clearance = bound + oy
        if _remainder(float(k) * (0.5 * wp.pi) - start, 2.0 * wp.pi) < span and clearance < radius:
            blocked = True
    return blocked


@wp.func
def cost_to_go_of(
    robot_x: float,
    robot_y: float,
    ox: float,
    oy: float,
    object_yaw: float,
    table: wp.array2d(dtype=float),
    r: int,
    goal: wp.array(dtype=float),
) -> float:
    """``C_T`` of :class:`CostToGo` (the equations of ``_stacked_cost_to_go``) from the final robot and object
    positions and object yaw, with the parameters of row r of ``table`` (``_KERNEL_FIELDS``)."""
    side = table[r, 0]
    contact = table[r, 4]
    tolerance = table[r, 5]
    gx = goal[0] - ox
    gy = goal[1] - oy
    distance = wp.sqrt(gx * gx + gy * gy)
    dx = side * gx / (distance + 1.0e-9)
    dy = side * gy / (distance + 1.0e-9)
    rx = robot_x - ox
    ry = robot_y - oy
    rho = wp.sqrt(rx * rx + ry * ry)
    phi = wp.acos(wp.clamp((rx * dx + ry * dy) / (rho + 1.0e-9), -1.0, 1.0))
    # drive round by the longer arc where only the shorter one passes a wall (_round_the_walls)
    robot_angle = wp.atan2(ry, rx)
    contact_angle = wp.atan2(dy, dx)
    ccw = _remainder(contact_angle - robot_angle, 2.0 * wp.pi)
    wall_bound = table[r, 13]
    ccw_blocked = _arc_blocked_at(robot_angle, ccw, ox, oy, contact, wall_bound)
    cw_blocked = _arc_blocked_at(contact_angle, 2.0 * wp.pi - ccw, ox, oy, contact, wall_bound)
    short_blocked = cw_blocked
    long_blocked = ccw_blocked
    if ccw <= wp.pi:
        short_blocked = ccw_blocked
        long_blocked = cw_blocked
    if short_blocked and not long_blocked:
        phi = 2.0 * wp.pi - phi
    approach = (wp.abs(rho - contact) + contact * phi) / table[r, 2]
    fade = wp.min(wp.max(distance - tolerance, 0.0) / table[r, 6], 1.0)
    fade_on = table[r, 7] > 0.0
    if fade_on:
        approach = approach * fade
    carry = distance / table[r, 3]
    yaw = _remainder(object_yaw - goal[2] + wp.pi / 4.0, wp.pi / 2.0) - wp.pi / 4.0
    turn_distance = table[r, 11]
    near = float(1.0)  # noqa: UP018 (a Warp dynamic variable)
    if table[r, 12] > 0.0:
        near = wp.min(wp.max(turn_distance - distance, 0.0) / (turn_distance - tolerance), 1.0)
    turn = near * wp.abs(yaw) * table[r, 10]
    tau = approach + carry + turn
    if table[r, 15] > 0.0:
        tau = approach + wp.sqrt(carry * carry + turn * turn + 1.0e-12)
    cost = table[r, 1] * tau
    reach_weight = table[r, 8]
    if reach_weight > 0.0:
        scale = contact * table[r, 14] / (distance + 1.0e-9)
        bound = table[r, 9]
        reach = wp.max(wp.abs(ox + scale * gx) - bound, 0.0) + wp.max(wp.abs(oy + scale * gy) - bound, 0.0)
        if fade_on:
            reach = reach * fade
        cost = cost + reach_weight * reach
    return cost


@wp.kernel(enable_backward=False)
def cost_to_go_kernel(
    robot_pos: wp.array4d(dtype=float),
    object_pos: wp.array4d(dtype=float),
    object_yaw: wp.array4d(dtype=float),
    table: wp.array2d(dtype=float),
    goal: wp.array(dtype=float),
    out: wp.array2d(dtype=float),
):
    """Thread ``(b, k)``: ``C_T`` (``cost_to_go_of``) from the final step of sample k of problem b, with the
    parameters of row ``min(b, rows - 1)`` of ``table``."""
    b, k = wp.tid()
    t = robot_pos.shape[2] - 1
    out[b, k] = cost_to_go_of(robot_pos[b, k, t, 0], robot_pos[b, k, t, 1], object_pos[b, k, t, 0],
                              object_pos[b, k, t, 1], object_yaw[b, k, t, 0], table, wp.min(b, table.shape[0] - 1),
                              goal)  # fmt: skip


#: one recorded launch of :func:`cost_to_go_kernel` per Warp device
_RECORDED_TO_GO: dict[str, RecordedLaunch] = {}


def _fused_cost_to_go(packed: torch.Tensor, rollout: Rollout, goal: torch.Tensor) -> torch.Tensor:
    """:func:`cost_to_go_kernel` over a float32 rollout ``(R, K, T)``: ``C_T`` ``(R, K)``, forward only."""
    wp.init()  # no-op once Warp is initialised (a cost may run before any simulator was built)
    states = rollout.states
    robot = states["robot_pos"]
    batch, samples = robot.shape[:2]
    out = torch.empty(batch, samples, dtype=torch.float32, device=robot.device)
    arrays = [robot, states["object_pos"], states["object_yaw"], packed, goal]
    device = str(wp.device_from_torch(robot.device))
    launch = _RECORDED_TO_GO.get(device)
    if launch is None:
        inputs = [wp.from_torch(x.detach()) for x in arrays]
        launch = RecordedLaunch(cost_to_go_kernel, (batch, samples), inputs, [wp.from_torch(out)], device)
        _RECORDED_TO_GO[device] = launch
    launch.set_dim((batch, samples))
    launch.set_arrays(0, [*(float_array(value) for value in arrays[:3]), *(cached_descriptor(v) for v in arrays[3:])])
    launch.set_arrays(len(arrays), [float_array(out)])
    launch.run(robot.device)
    return out


def _stacked_cost_to_go(table: dict[str, torch.Tensor] | None, rollout: Rollout, goal: torch.Tensor) -> torch.Tensor:
    """``C_T`` of ``CostToGo`` for every row of a rollout ``(R, K, T)`` with the per-row parameters ``table``
    (``_cost_to_go_rows``', ``(R, 1)`` or one row ``(1, 1)`` broadcast) in one pass."""
    if table is None:
        return torch.zeros(rollout.contact_forces.shape[:2], device=rollout.contact_forces.device)
    states = rollout.states
    leaves = (states["robot_pos"], states["object_pos"], states["object_yaw"], goal)
    if all(x.dtype == torch.float32 for x in leaves) and not (
        torch.is_grad_enabled() and any(x.requires_grad for x in leaves)
    ):  # the control path: one launch (the torch below stays the reference and the autograd path)
        return _fused_cost_to_go(table["packed"], rollout, goal)
    return _stacked_cost_to_go_reference(table, rollout, goal)


def _stacked_cost_to_go_reference(table: dict[str, torch.Tensor], rollout: Rollout, goal: torch.Tensor) -> torch.Tensor:
    """The torch evaluation of :func:`_stacked_cost_to_go` (differentiable)."""
    states = rollout.states
    robot, obj = states["robot_pos"][:, :, -1], states["object_pos"][:, :, -1]
    to_goal = goal[:2] - obj
    distance = to_goal.norm(dim=-1)
    direction = table["side"][..., None] * to_goal / (distance[..., None] + _EPS)
    relative = robot - obj
    rho = relative.norm(dim=-1)
    cos_phi = (relative * direction).sum(-1) / (rho + _EPS)
    phi = torch.acos(cos_phi.clamp(-1.0, 1.0))
    contact = table["contact"]
    phi = _round_the_walls(phi, relative, direction, obj, contact, table["wall_bound"])
    approach = ((rho - contact).abs() + contact * phi) / table["robot_speed"]
    fade = ((distance - table["tolerance"]).clamp_min(0) / table["fade"]).clamp(max=1.0)
    approach = torch.where(table["fade_on"] > 0, approach * fade, approach)
    carry = distance / table["transport_speed"]
    yaw = states["object_yaw"][:, :, -1, 0] - goal[2]
    yaw = torch.remainder(yaw + math.pi / 4, math.pi / 2) - math.pi / 4
    near = (table["turn_distance"] - distance).clamp_min(0) / (table["turn_distance"] - table["tolerance"])
    near = torch.where(table["turn_near_on"] > 0, near.clamp(max=1.0), torch.ones_like(near))
    turn = near * yaw.abs() * table["turn_time"]
    concurrent = (carry.square() + turn.square() + 1e-12).sqrt()
    tau = torch.where(table["concurrent_turn"] > 0, approach + concurrent, approach + carry + turn)
    cost = table["time_weight"] * tau
    point = obj + (contact * table["reach_side"])[..., None] * to_goal / (distance[..., None] + _EPS)
    reach = (point.abs() - table["bound"][..., None]).clamp_min(0).sum(-1)
    reach = torch.where(table["fade_on"] > 0, reach * fade, reach)
    return torch.where(table["reach_weight"] > 0, cost + table["reach_weight"] * reach, cost)


def _arc_blocked(
    start: torch.Tensor, span: torch.Tensor, obj: torch.Tensor, radius: torch.Tensor, bound: torch.Tensor
) -> torch.Tensor:
    """Whether the counter-clockwise arc from the angle ``start`` over ``span`` (rad, ``(R, K)``) of the circle of
    ``radius`` about ``obj`` ``(R, K, 2)`` passes a wall too close to the object to drive between them: it holds
    the angle ``beta`` (0, pi / 2, pi, 3 pi / 2) of a wall's outward normal where the circle leaves the square
    ``[-bound, bound]^2`` (``n.p_O + radius > bound``). Only the crossing counts: an end of the arc just beyond
    the bound (a contact point a little outside the free space) can still be neared from its own side."""
    blocked = torch.zeros_like(span, dtype=torch.bool)
    for k, clearance in enumerate((bound - obj[..., 0], bound - obj[..., 1], bound + obj[..., 0], bound + obj[..., 1])):
        crosses = torch.remainder(k * math.pi / 2 - start, 2 * math.pi) < span
        blocked |= crosses & (clearance < radius)
    return blocked


def _round_the_walls(
    phi: torch.Tensor,
    relative: torch.Tensor,
    direction: torch.Tensor,
    obj: torch.Tensor,
    radius: torch.Tensor,
    bound: torch.Tensor,
) -> torch.Tensor:
    """The angle ``(R, K)`` the robot drives round the object: the shorter arc ``phi`` from the robot's angle to the
    contact point's, or the longer ``2 pi - phi`` where only the shorter one leaves the robot centre's free space
    ``[-bound, bound]^2`` (a wall too close to the object to pass between them; ``bound`` infinite: never)."""
    robot_angle = torch.atan2(relative[..., 1], relative[..., 0])
    contact_angle = torch.atan2(direction[..., 1], direction[..., 0])
    ccw = torch.remainder(contact_angle - robot_angle, 2 * math.pi)
    ccw_blocked = _arc_blocked(robot_angle, ccw, obj, radius, bound)
    cw_blocked = _arc_blocked(contact_angle, 2 * math.pi - ccw, obj, radius, bound)
    short_is_ccw = ccw <= math.pi
    short_blocked = torch.where(short_is_ccw, ccw_blocked, cw_blocked)
    long_blocked = torch.where(short_is_ccw, cw_blocked, ccw_blocked)
    return torch.where(short_blocked & ~long_blocked, 2 * math.pi - phi, phi)


@wp.func
def push_pull_step_cost_of(
    rx: float,
    ry: float,
    ox: float,
    oy: float,
    object_yaw: float,
    force: float,
    ux: float,
    uy: float,
    t: int,
    weights: wp.array2d(dtype=float),
    r: int,
    goal: wp.array(dtype=float),
    obstacle: wp.array2d(dtype=float),
    o: int,
    speed_limit: wp.array2d(dtype=float),
    s: int,
    dt: float,
    margin: float,
    actuation_distance: float,
) -> float:
    """The step cost of the module docstring of step t from the robot and object positions, the object yaw, the
    summed contact force and the commanded velocity ``(u_x, u_y)``, with row r of the weights, row o of the
    obstacles and row s of the speed limits (``push_pull_kernel``)."""
    dx = rx - ox
    dy = ry - oy
    robot_object = wp.sqrt(dx * dx + dy * dy)
    gox = goal[0] - ox
    goy = goal[1] - oy
    object_goal = wp.sqrt(gox * gox + goy * goy)
    d = object_yaw - goal[2]
    orientation = 2.0 - 2.0 * wp.max(wp.abs(wp.cos(d)), wp.abs(wp.sin(d)))
    cos_theta = (dx * gox + dy * goy) / (robot_object * object_goal + 1.0e-9)
    towards = -(dx * ux + dy * uy) / (robot_object * wp.sqrt(ux * ux + uy * uy) + 1.0e-9)
    actuation = float(0.0)  # noqa: UP018 (a Warp dynamic variable)
    if robot_object < actuation_distance:
        actuation = wp.max(towards, 0.0)
    time = float(t + 1) * dt
    px = obstacle[o, 0] + obstacle[o, 2] * time - rx
    py = obstacle[o, 1] + obstacle[o, 3] * time - ry
    cost = (
        weights[r, 0] * robot_object
        + weights[r, 1] * object_goal
        + weights[r, 2] * orientation
        + weights[r, 3] * wp.max(cos_theta + margin, 0.0)
        + weights[r, 4] * wp.max(margin - cos_theta, 0.0)
        + weights[r, 5] * actuation
        + weights[r, 6] * wp.exp(-wp.sqrt(px * px + py * py))
        + weights[r, 7] * force
    )
    speed_weight = speed_limit[s, 0]
    if speed_weight > 0.0 and robot_object < speed_limit[s, 2]:
        cost += speed_weight * wp.max(wp.sqrt(ux * ux + uy * uy) - speed_limit[s, 1], 0.0)
    return cost


@wp.kernel(enable_backward=False)
def push_pull_kernel(
    robot_pos: wp.array4d(dtype=float),
    object_pos: wp.array4d(dtype=float),
    object_yaw: wp.array4d(dtype=float),
    contact_forces: wp.array4d(dtype=float),
    controls: wp.array4d(dtype=float),
    weights: wp.array2d(dtype=float),
    goal: wp.array(dtype=float),
    obstacle: wp.array2d(dtype=float),
    speed_limit: wp.array2d(dtype=float),
    dt: float,
    margin: float,
    actuation_distance: float,
    out: wp.array3d(dtype=float),
):
    """Thread ``(b, k)``: the step cost of the module docstring (``push_pull_step_cost_of``) for every step t,
    weights of row ``min(b, rows - 1)`` (one row shared or one per problem), obstacle ``[x, y, v_x, v_y]`` likewise,
    plus the soft speed limit of :meth:`CostToGo.running` with the row ``[w_speed, v_max, d_speed]`` of
    ``speed_limit`` (likewise; ``w_speed = 0``: none)."""
    b, k = wp.tid()
    r = wp.min(b, weights.shape[0] - 1)
    o = wp.min(b, obstacle.shape[0] - 1)
    s = wp.min(b, speed_limit.shape[0] - 1)
    for t in range(robot_pos.shape[2]):
        force = float(0.0)  # noqa: UP018 (a Warp dynamic variable)
        for c in range(contact_forces.shape[3]):
            force += contact_forces[b, k, t, c]
        out[b, k, t] = push_pull_step_cost_of(
            robot_pos[b, k, t, 0], robot_pos[b, k, t, 1], object_pos[b, k, t, 0], object_pos[b, k, t, 1],
            object_yaw[b, k, t, 0], force, controls[b, k, t, 0], controls[b, k, t, 1], t, weights, r, goal, obstacle,
            o, speed_limit, s, dt, margin, actuation_distance,
        )  # fmt: skip


@wp.struct
class PushPullStepCostParameters:
    """What ``push_pull_rollout_step_cost`` reads: the tables and scalars of ``push_pull_kernel``, the
    cost-to-go table (``_KERNEL_FIELDS`` rows) and its output ``(B, K)`` where ``terminal`` is 1, the last step
    ``T - 1`` and K, the samples per problem (world w is sample ``w mod K`` of problem ``w // K``)."""

    weights: wp.array2d(dtype=float)
    goal: wp.array(dtype=float)
    obstacle: wp.array2d(dtype=float)
    speed_limit: wp.array2d(dtype=float)
    dt: float
    margin: float
    actuation_distance: float
    table: wp.array2d(dtype=float)
    cost_to_go: wp.array2d(dtype=float)
    terminal: int
    last_step: int
    samples: int


@wp.func
def push_pull_rollout_step_cost(
    p: PushPullStepCostParameters,
    world: int,
    t: int,
    robot: wp.vec3,
    robot_vel: wp.vec3,
    obj: wp.vec3,
    object_vel: wp.vec3,
    contact: wp.vec2,
    control: wp.vec3,
) -> float:
    """The step cost of ``push_pull_kernel`` inside a planar-push rollout
    (:func:`physics.planar_push.costed_rollout_kernel`'s signature; an omnidirectional base, whose input is the
    kernel's ``(u_x, u_y)``), and after the last step the cost-to-go of ``cost_to_go_kernel`` into
    ``p.cost_to_go`` (a function of the final state only): the same terms and arithmetic, hence the same values."""
    b = world // p.samples
    force = float(0.0)  # noqa: UP018 (a Warp dynamic variable)
    for c in range(2):
        force += contact[c]
    if p.terminal != 0 and t == p.last_step:
        p.cost_to_go[b, world - b * p.samples] = cost_to_go_of(robot[0], robot[1], obj[0], obj[1], obj[2], p.table,
                                                               wp.min(b, p.table.shape[0] - 1), p.goal)  # fmt: skip
    return push_pull_step_cost_of(
        robot[0], robot[1], obj[0], obj[1], obj[2], force, control[0], control[1], t, p.weights,
        wp.min(b, p.weights.shape[0] - 1), p.goal, p.obstacle, wp.min(b, p.obstacle.shape[0] - 1), p.speed_limit,
        wp.min(b, p.speed_limit.shape[0] - 1), p.dt, p.margin, p.actuation_distance,
    )  # fmt: skip


#: one recorded launch of :func:`push_pull_kernel` per Warp device, replayed with every argument set per call
_RECORDED: dict[str, RecordedLaunch] = {}


@functools.lru_cache(maxsize=64)
def _speed_limit_rows(to_go: tuple[CostToGo, ...], rows: int, device: torch.device) -> torch.Tensor:
    """``[w_speed, v_max, d_speed]`` ``(N rows, 3)`` of the members' speed limits (row block n from ``to_go[n]``;
    ``w_speed = 0`` where :meth:`CostToGo.running` adds nothing), read-only (cached: ``CostToGo`` is frozen)."""
    values = [[c.speed_weight if c.speed_weight > 0 and math.isfinite(c.max_speed) else 0.0, c.max_speed,
               c.speed_distance] for c in to_go]  # fmt: skip
    table = torch.tensor(values, dtype=torch.float32).repeat_interleave(rows, dim=0)
    return table.to(device).contiguous()


def _fused(
    rollout: Rollout, controls: torch.Tensor, weights, goal, obstacle, speed_limit, dt, margin, gate
) -> torch.Tensor:
    """The kernel over a rollout ``(B, K, T)``. The launch is recorded once per device and replayed with all its
    arguments swapped in as ctypes (array descriptors of the possibly strided state views), which removes most of
    Warp's per-launch Python cost (a dozen ``wp.from_torch`` calls) from the control-rate path."""
    wp.init()  # no-op once Warp is initialised (a cost may run before any simulator was built)
    states = rollout.states
    robot = states["robot_pos"]
    batch, samples, horizon = robot.shape[:3]
    out = torch.empty(batch, samples, horizon, dtype=torch.float32, device=robot.device)
    arrays = [x.float() for x in (robot, states["object_pos"], states["object_yaw"], rollout.contact_forces,
                                  controls, weights, goal, obstacle, speed_limit)]  # fmt: skip
    device = str(wp.device_from_torch(robot.device))
    launch = _RECORDED.get(device)
    if launch is None:
        inputs = [wp.from_torch(x.detach()) for x in arrays]
        launch = RecordedLaunch(push_pull_kernel, (batch, samples), [*inputs, dt, margin, gate],
                                [wp.from_torch(out)], device)  # fmt: skip
        _RECORDED[device] = launch
    launch.set_dim((batch, samples))
    # the rollout's views change every call; weights, goal, obstacle and speed limits are persistent buffers
    launch.set_arrays(0, [*(float_array(value) for value in arrays[:5]), *(cached_descriptor(v) for v in arrays[5:])])
    launch.set_scalars(len(arrays), [float(value) for value in (dt, margin, gate)])
    launch.set_arrays(len(arrays) + 3, [float_array(out)])
    launch.run(robot.device)
    return out


class _BoundLaunches:
    """The step-cost and cost-to-go launches bound to one float32 rollout ``(B, K, T)`` whose buffers persist between
    calls (the recorded evaluation's): the rollout's four arrays are bound once, a call sets the controls, the
    persistent parameter tables (cached descriptors), the scalars and a fresh output. The same kernels and
    arguments as :func:`_fused` and :func:`_fused_cost_to_go`, hence the same values."""

    def __init__(self, rollout: Rollout) -> None:
        wp.init()
        states = rollout.states
        self.arrays = (states["robot_pos"], states["object_pos"], states["object_yaw"], rollout.contact_forces)
        self.shape = tuple(self.arrays[0].shape[:3])
        self.torch_device = self.arrays[0].device
        self.device = str(wp.device_from_torch(self.torch_device))
        self._step: RecordedLaunch | None = None
        self._to_go: RecordedLaunch | None = None

    def step_costs(self, controls: torch.Tensor, *parameters) -> torch.Tensor:
        """:func:`_fused` of the bound rollout: step costs ``(B, K, T)``; ``parameters`` the cost's
        ``_kernel_arguments`` (weights, goal, obstacle, speed limits, dt, margin, gate)."""
        out = torch.empty(self.shape, dtype=torch.float32, device=self.torch_device)
        *tables, dt, margin, gate = parameters
        launch = self._step
        if launch is None:
            inputs = [wp.from_torch(x.detach()) for x in (*self.arrays, controls, *tables)]
            launch = self._step = RecordedLaunch(push_pull_kernel, self.shape[:2], [*inputs, dt, margin, gate],
                                                 [wp.from_torch(out)], self.device)  # fmt: skip
            launch.set_arrays(0, [float_array(value) for value in self.arrays])
        launch.set_arrays(4, [float_array(controls), *(cached_descriptor(value) for value in tables)])
        launch.set_scalars(9, (float(dt), float(margin), float(gate)))
        launch.set_arrays(12, (float_array(out),))
        launch.run(self.torch_device)
        return out

    def cost_to_go(self, packed: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """:func:`_fused_cost_to_go` of the bound rollout: ``C_T`` ``(B, K)``."""
        out = torch.empty(self.shape[:2], dtype=torch.float32, device=self.torch_device)
        launch = self._to_go
        if launch is None:
            inputs = [wp.from_torch(x.detach()) for x in (*self.arrays[:3], packed, goal)]
            launch = self._to_go = RecordedLaunch(cost_to_go_kernel, self.shape[:2], inputs, [wp.from_torch(out)],
                                                  self.device)  # fmt: skip
            launch.set_arrays(0, [float_array(value) for value in self.arrays[:3]])
        launch.set_arrays(3, (cached_descriptor(packed), cached_descriptor(goal), float_array(out)))
        launch.run(self.torch_device)
        return out


def _bind(cost: nn.Module, rollout: Rollout, to_go: tuple[CostToGo, ...], rows: int) -> BoundCost | None:
    """``cost.bind(rollout)`` of the push-pull costs: their step costs (``cost._kernel_arguments``) and cost-to-go
    (members ``to_go``, ``rows`` rows each) through :class:`_BoundLaunches`; the cost's ``forward`` where a
    gradient must flow; the terminal cost None where no member has one (its zeros add nothing)."""
    states = rollout.states
    leaves = (states["robot_pos"], states["object_pos"], states["object_yaw"], rollout.contact_forces)
    if any(x.dtype != torch.float32 for x in leaves) or _needs_grad(rollout, leaves[0]):
        return None
    launches = _BoundLaunches(rollout)
    shape = launches.shape

    def step_costs(controls: torch.Tensor) -> torch.Tensor:
        if controls.dtype != torch.float32 or controls.shape[:3] != shape or _needs_grad(rollout, controls):
            return cost(rollout, controls)
        return launches.step_costs(controls, *cost._kernel_arguments(controls.device))

    def terminal() -> torch.Tensor | None:
        table = _cost_to_go_rows(to_go, rows, launches.torch_device)
        return None if table is None else launches.cost_to_go(table["packed"], cost._goal)

    return BoundCost(step_costs, terminal)


def _needs_grad(rollout: Rollout, controls: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and (
        controls.requires_grad
        or rollout.contact_forces.requires_grad
        or any(value.requires_grad for value in rollout.states.values())
    )


class PushPullCost(nn.Module):
    """The step cost of the module docstring for a rollout ``(B, K, T)``; ``forward -> (B, K, T)``.

    Parameters
    ----------
    goal : ``(x, y, yaw)`` of the object's goal.
    weights : ``{term: weight}`` over ``TERMS`` (missing terms weigh 0 and are not computed), e.g.
        ``PUSH_WEIGHTS`` or ``PULL_WEIGHTS``.
    dt : control period of the rollout (s), for the obstacle prediction.
    margin, actuation_distance : ``m`` and ``d_act`` of the module docstring.
    cost_to_go : the skill's terminal cost-to-go and speed limit (``CostToGo``; default: none).
    """

    def __init__(
        self,
        goal,
        weights: Mapping[str, float],
        dt: float = 0.04,
        margin: float = 1.0,
        actuation_distance: float = 0.5,
        cost_to_go: CostToGo | None = None,
    ):
        super().__init__()
        self.cost_to_go = cost_to_go or CostToGo()
        goal = torch.as_tensor(goal, dtype=torch.float32)
        if goal.shape != (3,) or not bool(torch.isfinite(goal).all()):
            raise ValueError(f"goal: expected a finite (x, y, yaw), got {tuple(goal.shape)}")
        self.register_buffer("goal", goal)
        self.register_buffer("weight_row", torch.zeros(1, len(TERMS)))
        self.weights_version = 0
        self.set_weights(weights)
        self.dt, self.margin, self.actuation_distance = dt, margin, actuation_distance
        self.register_buffer("obstacle_pos", torch.full((1, 2), 1e3))  # far away until set
        self.register_buffer("obstacle_vel", torch.zeros(1, 2))
        self._obstacle_rows, self.obstacle_version = None, 0

    def set_weights(self, weights: Mapping[str, float]) -> None:
        """Replace the weights ``{term: weight}`` (as in the constructor: terms of ``TERMS``, finite, >= 0;
        missing terms weigh 0); a :class:`StackedPushPullCost` holding this cost sees the change at its next call."""
        unknown = set(weights) - set(TERMS)
        if unknown:
            raise ValueError(f"weights: unknown terms {sorted(unknown)}; known {TERMS}")
        if any(not (math.isfinite(w) and w >= 0) for w in weights.values()):
            raise ValueError("weights: expected finite values >= 0")
        self.weights = {name: float(w) for name, w in weights.items() if w > 0}
        self.weight_row.copy_(torch.tensor([[self.weights.get(name, 0.0) for name in TERMS]]))
        self.weights_version += 1

    def set_goal(self, goal) -> None:
        """Replace the goal ``(x, y, yaw)``."""
        self.goal = torch.as_tensor(goal, dtype=torch.float32).reshape(3)

    def set_obstacle(self, position: torch.Tensor, velocity: torch.Tensor) -> None:
        """Dynamic obstacle position and velocity, ``(2,)`` shared or ``(B, 2)`` per problem row."""
        self.obstacle_pos = torch.as_tensor(position, dtype=torch.float32).reshape(-1, 2)
        self.obstacle_vel = torch.as_tensor(velocity, dtype=torch.float32).reshape(-1, 2)
        self._obstacle_rows = None
        self.obstacle_version += 1

    def obstacle_rows(self) -> torch.Tensor:
        """``[x, y, v_x, v_y]`` of the obstacle, ``(1 | B, 4)``."""
        if self._obstacle_rows is None:  # rebuilt only after set_obstacle
            pos, vel = torch.broadcast_tensors(self.obstacle_pos, self.obstacle_vel)
            self._obstacle_rows = torch.cat([pos, vel], -1).contiguous()
        return self._obstacle_rows

    @classmethod
    def stack(cls, costs, rows: int) -> StackedPushPullCost:
        """One module scoring the stacked rows of several push-pull costs (``rows`` consecutive rows each, e.g. the
        modes of :class:`aiflow.mppi.M3P2I`) in one launch; hook of ``M3P2I``."""
        return StackedPushPullCost(costs, rows)

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """Step costs ``(B, K, T)``: the fused Warp kernel, or the torch terms below where a gradient must flow."""
        if _needs_grad(rollout, controls):
            return self.reference(rollout, controls)
        return _fused(rollout, controls, *self._kernel_arguments(controls.device))

    def _kernel_arguments(self, device: torch.device) -> tuple:
        """The kernel's parameters after the rollout and the controls: weights, goal, obstacle, speed limits, dt,
        margin, gate."""
        speed_limit = _speed_limit_rows((self.cost_to_go,), 1, device)
        return (self.weight_row, self.goal, self.obstacle_rows(), speed_limit, self.dt, self.margin,
                self.actuation_distance)  # fmt: skip

    @property
    def _goal(self) -> torch.Tensor:
        return self.goal

    def bind(self, rollout: Rollout) -> BoundCost | None:
        """This cost bound to ``rollout`` ``(B, K, T)``, whose buffers persist between calls (the recorded
        evaluation's): the same step costs and terminal cost-to-go (None where there is none) from launches bound
        once to the rollout (:class:`aiflow.mppi.costs.base.BoundCost`); None for a rollout that is not float32."""
        return _bind(self, rollout, (self.cost_to_go,), 1)

    def terminal(self, rollout: Rollout) -> torch.Tensor:
        """Terminal cost-to-go ``(B, K)`` (``CostToGo``)."""
        return self.cost_to_go.terminal(rollout, self.goal)

    def reference(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """The torch terms (the reference of the fused kernel and the autograd path)."""
        states, w = rollout.states, self.weights
        robot, obj = states["robot_pos"], states["object_pos"]
        rx, ry, ox, oy = robot[..., 0], robot[..., 1], obj[..., 0], obj[..., 1]
        gx, gy, gyaw = self.goal[0], self.goal[1], self.goal[2]
        dx, dy = rx - ox, ry - oy
        robot_object = torch.hypot(dx, dy)
        gox, goy = gx - ox, gy - oy
        object_goal = torch.hypot(gox, goy)
        cost = w.get("robot_to_object", 0.0) * robot_object + w.get("object_to_goal", 0.0) * object_goal
        if "orientation" in w:
            d = states["object_yaw"][..., 0] - gyaw
            cost = cost + w["orientation"] * (2 - 2 * torch.maximum(d.cos().abs(), d.sin().abs()))
        if "push_alignment" in w or "pull_alignment" in w:
            cos_theta = (dx * gox + dy * goy) / (robot_object * object_goal + _EPS)
            if "push_alignment" in w:
                cost = cost + w["push_alignment"] * (cos_theta + self.margin).clamp_min(0)
            if "pull_alignment" in w:
                cost = cost + w["pull_alignment"] * (self.margin - cos_theta).clamp_min(0)
        if "pull_actuation" in w:
            ux, uy = controls[..., 0], controls[..., 1]
            towards = -(dx * ux + dy * uy) / (robot_object * torch.hypot(ux, uy) + _EPS)
            near = robot_object < self.actuation_distance  # only near the object: the robot must reach it first
            cost = cost + w["pull_actuation"] * towards.clamp_min(0) * near
        if "dynamic_obstacle" in w:
            horizon = robot.shape[-2]
            steps = torch.arange(1, horizon + 1, dtype=robot.dtype, device=robot.device) * self.dt
            pos, vel = self.obstacle_pos, self.obstacle_vel  # (1 | B, 2)
            px = pos[:, 0, None, None] + vel[:, 0, None, None] * steps  # (1 | B, 1, T)
            py = pos[:, 1, None, None] + vel[:, 1, None, None] * steps
            cost = cost + w["dynamic_obstacle"] * torch.exp(-torch.hypot(rx - px, ry - py))
        if "collision" in w:
            cost = cost + w["collision"] * rollout.contact_forces.sum(-1)
        extra = self.cost_to_go.running(rollout, controls)
        return cost if extra is None else cost + extra


class StackedPushPullCost(nn.Module):
    """Rows ``[n rows, (n + 1) rows)`` of a rollout scored by ``costs[n]`` (all :class:`PushPullCost` with one
    goal, ``dt``, margin and actuation gate), in one launch of the fused kernel with per-row weights; the
    weights and obstacles are read from the member costs whenever they changed (so ``set_weights`` and
    ``set_obstacle`` on them are seen)."""

    def __init__(self, costs, rows: int):
        super().__init__()
        first = costs[0]
        for cost in costs[1:]:
            same = (torch.equal(cost.goal, first.goal) and cost.dt == first.dt and cost.margin == first.margin
                    and cost.actuation_distance == first.actuation_distance)  # fmt: skip
            if not same:
                raise ValueError("costs: stacked push-pull costs must share goal, dt, margin and actuation gate")
        self.members, self.rows = list(costs), rows
        self.register_buffer("weight_rows", torch.cat([c.weight_row.expand(rows, -1) for c in costs]).contiguous())
        self._weight_versions = tuple(c.weights_version for c in costs)
        self._versions, self._obstacle = None, None

    @property
    def weights(self) -> torch.Tensor:
        """Per-row weights ``(N rows, I)``, rebuilt from the members' rows when a member's weights changed."""
        versions = tuple(c.weights_version for c in self.members)
        if versions != self._weight_versions:
            self.weight_rows.copy_(torch.cat([c.weight_row.expand(self.rows, -1) for c in self.members]))
            self._weight_versions = versions
        return self.weight_rows

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        if _needs_grad(rollout, controls):
            n = self.rows
            return torch.cat([
                cost.reference(Rollout(rollout.states[i * n:(i + 1) * n], rollout.contact_forces[i * n:(i + 1) * n]),
                               controls[i * n:(i + 1) * n])
                for i, cost in enumerate(self.members)
            ])  # fmt: skip
        return _fused(rollout, controls, *self._kernel_arguments(controls.device))

    def _kernel_arguments(self, device: torch.device) -> tuple:
        """The kernel's parameters after the rollout and the controls: per-row weights, goal, per-row obstacles and
        speed limits, dt, margin, gate."""
        first = self.members[0]
        versions = tuple(c.obstacle_version for c in self.members)
        if versions != self._versions:  # the members' obstacles changed: rebuild the per-row table
            self._obstacle = torch.cat([c.obstacle_rows().expand(self.rows, 4) for c in self.members]).contiguous()
            self._versions = versions
        speed_limit = _speed_limit_rows(tuple(c.cost_to_go for c in self.members), self.rows, device)
        return (self.weights, first.goal, self._obstacle, speed_limit, first.dt, first.margin,
                first.actuation_distance)  # fmt: skip

    @property
    def _goal(self) -> torch.Tensor:
        return self.members[0].goal

    def bind(self, rollout: Rollout) -> BoundCost | None:
        """As :meth:`PushPullCost.bind`, for the stacked rows (per-row weights, obstacles and cost-to-go)."""
        return _bind(self, rollout, tuple(cost.cost_to_go for cost in self.members), self.rows)

    def terminal(self, rollout: Rollout) -> torch.Tensor:
        """Terminal costs ``(N rows, K)``: rows of member n from its ``CostToGo`` (``CostToGo.terminal``'s
        equation), all members in one pass with per-row parameters."""
        to_go = tuple(cost.cost_to_go for cost in self.members)
        table = _cost_to_go_rows(to_go, self.rows, rollout.contact_forces.device)
        return _stacked_cost_to_go(table, rollout, self.members[0].goal)
