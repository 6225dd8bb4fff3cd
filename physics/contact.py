"""Planar contact geometry and penalty contact forces, as Warp functions shared by every planar simulator.

Shapes are exact: discs (centre, radius) and oriented boxes (centre, yaw, half extents ``(h_x, h_y)``). A
contact is described by a penetration ``depth`` (positive when the shapes overlap) and a unit ``normal`` that
points from the other shape towards the body the force acts on.

Penalty contact with Coulomb friction (force on body A at one contact, ``n`` the normal, ``t = perp(n)``):

    f_n = max(k * depth - c * (v_rel . n), 0)              if depth > 0, else 0
    f_t = clamp(-(v_rel . t) / (w_t * h), -mu f_n, mu f_n)
    F   = f_n n + f_t t

``v_rel`` is the velocity of A's contact point minus B's, ``k`` the stiffness, ``c`` the damping, ``mu`` the
friction coefficient, ``h`` the integration sub-step and ``w_t = 1/m_A + (r_A x t)^2 / I_A + (same for B)``
the inverse effective mass along ``t``. The friction force is the Coulomb force, capped by the force that
would stop the tangential slip within one sub-step (so sticking contacts do not oscillate under explicit
integration).

Static obstacles come as two arrays shared by all worlds: circles ``(N_c, 3)`` rows ``[x, y, r]`` and boxes
``(N_b, 5)`` rows ``[x, y, yaw, h_x, h_y]`` (walls are long thin boxes); the kernels see boxes as
:func:`box_table` rows ``[x, y, cos yaw, sin yaw, h_x, h_y, R]`` so no trigonometry is repeated per contact
and far boxes are skipped by a bounding-circle test.
"""

from __future__ import annotations

import torch
import warp as wp

# Smallest squared distance used under a square root: keeps sqrt and its adjoint finite at coincident points.
_TINY = 1.0e-18


@wp.func
def rotate(v: wp.vec2, yaw: float) -> wp.vec2:
    """Rotate ``v`` by ``yaw``: ``R(yaw) v``."""
    c = wp.cos(yaw)
    s = wp.sin(yaw)
    return wp.vec2(c * v[0] - s * v[1], s * v[0] + c * v[1])


@wp.func
def rotate_by(v: wp.vec2, rot: wp.vec2) -> wp.vec2:
    """Rotate ``v`` by the rotation ``rot = (cos yaw, sin yaw)``."""
    return wp.vec2(rot[0] * v[0] - rot[1] * v[1], rot[1] * v[0] + rot[0] * v[1])


@wp.func
def unrotate_by(v: wp.vec2, rot: wp.vec2) -> wp.vec2:
    """Rotate ``v`` by the inverse of ``rot = (cos yaw, sin yaw)``: ``R(yaw)^T v``."""
    return wp.vec2(rot[0] * v[0] + rot[1] * v[1], -rot[1] * v[0] + rot[0] * v[1])


@wp.func
def cross2(a: wp.vec2, b: wp.vec2) -> float:
    """Planar cross product ``a_x b_y - a_y b_x`` (the torque of force ``b`` at arm ``a``)."""
    return a[0] * b[1] - a[1] * b[0]


@wp.func
def spin_velocity(omega: float, arm: wp.vec2) -> wp.vec2:
    """Velocity ``omega x arm = omega (-arm_y, arm_x)`` of a point at ``arm`` on a body turning at
    ``omega``."""
    return wp.vec2(-omega * arm[1], omega * arm[0])


@wp.func
def clip_norm(v: wp.vec2, limit: float) -> wp.vec2:
    """``v * min(1, limit / ||v||)``: scale ``v`` down to length at most ``limit``."""
    n = wp.sqrt(wp.dot(v, v) + _TINY)
    return v * wp.min(1.0, limit / n)


@wp.func
def disc_circle_contact(p: wp.vec2, radius: float, centre: wp.vec2, centre_radius: float):
    """Disc at ``p`` (``radius``) against a disc at ``centre``: ``depth = r + r_c - ||p - c||``, normal c ->
    p.

    Returns ``(depth, normal)``.
    """
    d = p - centre
    dist = wp.sqrt(wp.dot(d, d) + _TINY)
    return radius + centre_radius - dist, d / dist


@wp.func
def disc_box_contact(p: wp.vec2, radius: float, box_pos: wp.vec2, box_rot: wp.vec2, half: wp.vec2):
    """Disc at ``p`` (``radius``) against an oriented box: exact penetration and outward box normal.

    ``box_rot = (cos yaw, sin yaw)``. In the box frame ``q = R(yaw)^T (p - box_pos)``; outside the box ``depth
    = r - ||q - clamp(q, -h, h)||`` with the normal along ``q - clamp(q)``; with the centre inside, ``depth =
    r + (distance to the nearest face)`` and the normal is that face's outward normal. Returns ``(depth,
    normal)`` in the world frame (box -> disc)."""
    q = unrotate_by(p - box_pos, box_rot)
    closest = wp.vec2(wp.clamp(q[0], -half[0], half[0]), wp.clamp(q[1], -half[1], half[1]))
    d = q - closest
    dist2 = wp.dot(d, d)
    dist = wp.sqrt(wp.max(dist2, _TINY))
    depth = radius - dist
    normal = d / dist
    if dist2 <= 0.0:
        gap_x = half[0] - wp.abs(q[0])
        gap_y = half[1] - wp.abs(q[1])
        if gap_x < gap_y:
            depth = radius + gap_x
            normal = wp.vec2(wp.where(q[0] >= 0.0, 1.0, -1.0), 0.0)
        else:
            depth = radius + gap_y
            normal = wp.vec2(0.0, wp.where(q[1] >= 0.0, 1.0, -1.0))
    return depth, rotate_by(normal, box_rot)


@wp.func
def point_box_contact(v: wp.vec2, box_pos: wp.vec2, box_rot: wp.vec2, half: wp.vec2):
    """A point (a box vertex) against an oriented box: depth to the nearest face and its outward normal.

    ``depth = min(h_x - |q_x|, h_y - |q_y|)`` with ``q`` the point in the box frame; ``depth <= 0`` when
    outside. Returns ``(depth, normal)`` in the world frame (box -> point)."""
    q = unrotate_by(v - box_pos, box_rot)
    gap_x = half[0] - wp.abs(q[0])
    gap_y = half[1] - wp.abs(q[1])
    depth = wp.min(gap_x, gap_y)
    normal = wp.vec2(0.0, wp.where(q[1] >= 0.0, 1.0, -1.0))
    if gap_x < gap_y:
        normal = wp.vec2(wp.where(q[0] >= 0.0, 1.0, -1.0), 0.0)
    return depth, rotate_by(normal, box_rot)


@wp.func
def box_vertex(box_pos: wp.vec2, box_rot: wp.vec2, half: wp.vec2, sx: float, sy: float) -> wp.vec2:
    """Vertex ``box_pos + R(yaw) (s_x h_x, s_y h_y)`` of an oriented box, ``s_x, s_y`` in ``{-1, 1}``."""
    return box_pos + rotate_by(wp.vec2(sx * half[0], sy * half[1]), box_rot)


@wp.func
def penalty_force(
    depth: float,
    normal: wp.vec2,
    v_rel: wp.vec2,
    inv_mass_tangent: float,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
) -> wp.vec2:
    """Penalty contact force on body A (module docstring): spring-damper normal force and capped Coulomb
    friction.

    Zero when ``depth <= 0``.
    """
    vn = wp.dot(v_rel, normal)
    fn = wp.where(depth > 0.0, wp.max(stiffness * depth - damping * vn, 0.0), 0.0)
    tangent = wp.vec2(-normal[1], normal[0])
    vt = wp.dot(v_rel, tangent)
    limit = friction * fn
    ft = wp.clamp(-vt / (inv_mass_tangent * h), -limit, limit)
    return normal * fn + tangent * ft


@wp.func
def inverse_mass_along(direction: wp.vec2, arm: wp.vec2, inv_mass: float, inv_inertia: float) -> float:
    """Inverse effective mass ``1/m + (arm x d)^2 / I`` of a rigid body pushed at ``arm`` along
    ``direction``."""
    r = cross2(arm, direction)
    return inv_mass + r * r * inv_inertia


@wp.func
def pair_contact(
    depth: float,
    normal: wp.vec2,
    point: wp.vec2,
    q_a: wp.vec3,
    qd_a: wp.vec3,
    inv_mass_a: float,
    inv_inertia_a: float,
    q_b: wp.vec3,
    qd_b: wp.vec3,
    inv_mass_b: float,
    inv_inertia_b: float,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
):
    """Contact between rigid bodies A and B at ``point``; ``normal`` points from B to A.

    Bodies are planar poses ``q = (x, y, yaw)`` and twists ``qd = (v_x, v_y, omega)``; a static obstacle is a
    body with zero inverse mass and inertia. Returns ``(wrench_a, wrench_b, |F|)`` with wrenches ``(F_x, F_y,
    tau)``, ``tau = (point - p) x F`` and ``wrench_b`` the reaction (Newton's third law)."""
    arm_a = point - wp.vec2(q_a[0], q_a[1])
    arm_b = point - wp.vec2(q_b[0], q_b[1])
    v_a = wp.vec2(qd_a[0], qd_a[1]) + spin_velocity(qd_a[2], arm_a)
    v_b = wp.vec2(qd_b[0], qd_b[1]) + spin_velocity(qd_b[2], arm_b)
    tangent = wp.vec2(-normal[1], normal[0])
    inv_mass_tangent = inverse_mass_along(tangent, arm_a, inv_mass_a, inv_inertia_a) + inverse_mass_along(
        tangent, arm_b, inv_mass_b, inv_inertia_b
    )
    f = penalty_force(depth, normal, v_a - v_b, inv_mass_tangent, stiffness, damping, friction, h)
    wrench_a = wp.vec3(f[0], f[1], cross2(arm_a, f))
    wrench_b = wp.vec3(-f[0], -f[1], -cross2(arm_b, f))
    return wrench_a, wrench_b, wp.length(f)


@wp.func
def static_contact(
    depth: float,
    normal: wp.vec2,
    point: wp.vec2,
    q: wp.vec3,
    qd: wp.vec3,
    inv_mass: float,
    inv_inertia: float,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
):
    """:func:`pair_contact` against a static obstacle. Returns ``(wrench, |F|)`` on the moving body (zero, and
    not evaluated, when ``depth <= 0``)."""
    wrench = wp.vec3(0.0, 0.0, 0.0)
    magnitude = float(0.0)  # noqa: UP018 (a Warp dynamic variable, not a constant)
    if depth > 0.0:
        zero = wp.vec3(0.0, 0.0, 0.0)
        wrench, reaction, magnitude = pair_contact(
            depth,
            normal,
            point,
            q,
            qd,
            inv_mass,
            inv_inertia,
            zero,
            zero,
            0.0,
            0.0,
            stiffness,
            damping,
            friction,
            h,
        )
    return wrench, magnitude


@wp.func
def disc_vs_circle(
    q: wp.vec3,
    qd: wp.vec3,
    radius: float,
    inv_mass: float,
    inv_inertia: float,
    circle: wp.vec3,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
):
    """Wrench and force magnitude on a disc body (pose ``q``, twist ``qd``) from a static circle."""
    p = wp.vec2(q[0], q[1])
    depth, normal = disc_circle_contact(p, radius, wp.vec2(circle[0], circle[1]), circle[2])
    return static_contact(
        depth, normal, p - normal * radius, q, qd, inv_mass, inv_inertia, stiffness, damping, friction, h
    )


@wp.func
def disc_vs_box(
    q: wp.vec3,
    qd: wp.vec3,
    radius: float,
    inv_mass: float,
    inv_inertia: float,
    box_pos: wp.vec2,
    box_rot: wp.vec2,
    box_half: wp.vec2,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
):
    """Wrench and force magnitude on a disc body from a static oriented box (``box_rot = (cos, sin)``)."""
    p = wp.vec2(q[0], q[1])
    depth, normal = disc_box_contact(p, radius, box_pos, box_rot, box_half)
    return static_contact(
        depth, normal, p - normal * radius, q, qd, inv_mass, inv_inertia, stiffness, damping, friction, h
    )


@wp.func
def box_vs_circle(
    q: wp.vec3,
    rot: wp.vec2,
    qd: wp.vec3,
    half: wp.vec2,
    inv_mass: float,
    inv_inertia: float,
    circle: wp.vec3,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
):
    """Wrench and force magnitude on a box body (pose ``q``, ``rot = (cos q_yaw, sin q_yaw)``, half extents
    ``half``) from a static circle ``[x, y, r]``.

    The contact point is the circle's deepest point ``c - n r_c``; the force on the box acts along ``-n``.
    """
    centre = wp.vec2(circle[0], circle[1])
    depth, normal = disc_box_contact(centre, circle[2], wp.vec2(q[0], q[1]), rot, half)
    return static_contact(
        depth,
        -normal,
        centre - normal * circle[2],
        q,
        qd,
        inv_mass,
        inv_inertia,
        stiffness,
        damping,
        friction,
        h,
    )


@wp.func
def box_vertex_in_box(
    q: wp.vec3,
    rot: wp.vec2,
    qd: wp.vec3,
    half: wp.vec2,
    inv_mass: float,
    inv_inertia: float,
    box_pos: wp.vec2,
    box_rot: wp.vec2,
    box_half: wp.vec2,
    sx: float,
    sy: float,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
):
    """Contact of the moving box's vertex ``(s_x, s_y)`` with a static box: (wrench, |F|) on the mover."""
    vertex = box_vertex(wp.vec2(q[0], q[1]), rot, half, sx, sy)
    depth, normal = point_box_contact(vertex, box_pos, box_rot, box_half)
    return static_contact(
        depth, normal, vertex, q, qd, inv_mass, inv_inertia, stiffness, damping, friction, h
    )


@wp.func
def static_vertex_in_box(
    q: wp.vec3,
    rot: wp.vec2,
    qd: wp.vec3,
    half: wp.vec2,
    inv_mass: float,
    inv_inertia: float,
    box_pos: wp.vec2,
    box_rot: wp.vec2,
    box_half: wp.vec2,
    sx: float,
    sy: float,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
):
    """Contact of the static box's vertex ``(s_x, s_y)`` with the moving box: (wrench, |F|) on the mover."""
    vertex = box_vertex(box_pos, box_rot, box_half, sx, sy)
    depth, normal = point_box_contact(vertex, wp.vec2(q[0], q[1]), rot, half)
    return static_contact(
        depth, -normal, vertex, q, qd, inv_mass, inv_inertia, stiffness, damping, friction, h
    )


@wp.func
def box_vs_box(
    q: wp.vec3,
    rot: wp.vec2,
    qd: wp.vec3,
    half: wp.vec2,
    inv_mass: float,
    inv_inertia: float,
    box_pos: wp.vec2,
    box_rot: wp.vec2,
    box_half: wp.vec2,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
):
    """Wrench and force magnitude on a moving box from a static box: vertex-in-box penalty contacts both ways.

    Each of the 8 vertices (4 of each box) that lies inside the other box is a contact with the depth and
    outward normal of the nearest face (:func:`point_box_contact`). This is exact for the shallow penetrations
    a stiff penalty keeps; two boxes crossing with no vertex inside (deep penetration) are not detected. A
    bounding-circle test skips the vertex tests for boxes far apart."""
    wrench = wp.vec3(0.0, 0.0, 0.0)
    magnitude = float(0.0)  # noqa: UP018 (a Warp dynamic variable, not a constant)
    bound_depth, bound_normal = disc_box_contact(
        wp.vec2(q[0], q[1]), wp.length(half), box_pos, box_rot, box_half
    )
    if bound_depth > 0.0:
        w0, m0 = box_vertex_in_box(
            q,
            rot,
            qd,
            half,
            inv_mass,
            inv_inertia,
            box_pos,
            box_rot,
            box_half,
            1.0,
            1.0,
            stiffness,
            damping,
            friction,
            h,
        )
        w1, m1 = box_vertex_in_box(
            q,
            rot,
            qd,
            half,
            inv_mass,
            inv_inertia,
            box_pos,
            box_rot,
            box_half,
            -1.0,
            1.0,
            stiffness,
            damping,
            friction,
            h,
        )
        w2, m2 = box_vertex_in_box(
            q,
            rot,
            qd,
            half,
            inv_mass,
            inv_inertia,
            box_pos,
            box_rot,
            box_half,
            -1.0,
            -1.0,
            stiffness,
            damping,
            friction,
            h,
        )
        w3, m3 = box_vertex_in_box(
            q,
            rot,
            qd,
            half,
            inv_mass,
            inv_inertia,
            box_pos,
            box_rot,
            box_half,
            1.0,
            -1.0,
            stiffness,
            damping,
            friction,
            h,
        )
        w4, m4 = static_vertex_in_box(
            q,
            rot,
            qd,
            half,
            inv_mass,
            inv_inertia,
            box_pos,
            box_rot,
            box_half,
            1.0,
            1.0,
            stiffness,
            damping,
            friction,
            h,
        )
        w5, m5 = static_vertex_in_box(
            q,
            rot,
            qd,
            half,
            inv_mass,
            inv_inertia,
            box_pos,
            box_rot,
            box_half,
            -1.0,
            1.0,
            stiffness,
            damping,
            friction,
            h,
        )
        w6, m6 = static_vertex_in_box(
            q,
            rot,
            qd,
            half,
            inv_mass,
            inv_inertia,
            box_pos,
            box_rot,
            box_half,
            -1.0,
            -1.0,
            stiffness,
            damping,
            friction,
            h,
        )
        w7, m7 = static_vertex_in_box(
            q,
            rot,
            qd,
            half,
            inv_mass,
            inv_inertia,
            box_pos,
            box_rot,
            box_half,
            1.0,
            -1.0,
            stiffness,
            damping,
            friction,
            h,
        )
        wrench = w0 + w1 + w2 + w3 + w4 + w5 + w6 + w7
        magnitude = m0 + m1 + m2 + m3 + m4 + m5 + m6 + m7
    return wrench, magnitude


def box_table(boxes: torch.Tensor) -> torch.Tensor:
    """``(N_b, 5)`` rows ``[x, y, yaw, h_x, h_y]`` -> ``(N_b, 7)`` rows ``[x, y, cos, sin, h_x, h_y, R]`` with
    ``R = ||(h_x, h_y)||`` the bounding-circle radius (used by :func:`may_touch` to skip far boxes)."""
    yaw = boxes[:, 2:3]
    bound = torch.linalg.vector_norm(boxes[:, 3:5], dim=1, keepdim=True)
    return torch.cat([boxes[:, :2], torch.cos(yaw), torch.sin(yaw), boxes[:, 3:5], bound], dim=1).contiguous()


@wp.func
def may_touch(p: wp.vec2, radius: float, box_row: int, boxes: wp.array2d(dtype=float)) -> bool:
    """Broad phase: can a disc of ``radius`` at ``p`` touch the bounding circle of :func:`box_table` row
    ``box_row``? ``||p - c||^2 < (r + R)^2``."""
    d = p - wp.vec2(boxes[box_row, 0], boxes[box_row, 1])
    reach = radius + boxes[box_row, 6]
    return wp.dot(d, d) < reach * reach
