"""Planar contact geometry and penalty contact forces, as Warp functions shared by every planar simulator.

Shapes are exact: discs (centre, radius) and oriented boxes (centre, yaw, half extents ``(h_x, h_y)``). A
contact is described by a penetration ``depth`` (positive when the shapes overlap) and a unit ``normal`` that
points from the other shape towards the body the force acts on.

Penalty contact with Coulomb friction (force on body A at one contact, ``n`` the normal, ``t = perp(n)``):

    k_eff = min(k, m_n / (2 h^2)),  c_eff = min(c, m_n / (4 h))           (m_n = 1 / w_n)
    f_n   = max(k_eff * depth - c_eff * (v_rel . n), 0)   if depth > 0, else 0
    f_t   = clamp(-(v_rel . t) / (2 w_t h), -mu f_n, mu f_n)
    F     = f_n n + f_t t

``v_rel`` is the velocity of A's contact point minus B's, ``k`` the stiffness, ``c`` the damping, ``mu`` the
friction coefficient, ``h`` the integration sub-step and ``w_d = 1/m_A + (r_A x d)^2 / I_A + (same for B)``
the inverse effective mass of the contact along direction ``d`` (``n`` or ``t``). Explicit (semi-implicit
Euler) integration is stable only while ``k h^2 / m_n`` and ``c h / m_n`` stay small, which a light body hit
at a corner (large ``(r x n)^2 / I``) can violate; the caps keep every contact stable (they soften the
contacts of light bodies, e.g. a 1 kg box at h = 10 ms: k_eff ~ 2000 N/m per corner). The friction force
is the Coulomb force, capped by the force that removes half of the tangential slip in one sub-step, so
sticking contacts (several on one body included) do not oscillate.

Static obstacles come as two arrays shared by all worlds: circles ``(N_c, 3)`` rows ``[x, y, r]`` and boxes
``(N_b, 5)`` rows ``[x, y, yaw, h_x, h_y]`` (walls are long thin boxes); the kernels see boxes as
:func:`box_table` rows ``[x, y, cos yaw, sin yaw, h_x, h_y, R]`` so no trigonometry is repeated per contact
and far boxes are skipped by a bounding-circle test.
"""

from __future__ import annotations

import torch
import warp as wp

# Explicit-integration stability caps, relative to a contact's effective mass m_n = 1 / w_n (see the module
# docstring): stiffness k <= SPRING_CAP m_n / h^2 (omega h <= 0.7), damping c <= DAMPING_CAP m_n / h, and
# the friction that stops a sticking contact removes STICK_GAIN of the slip per sub-step (several simultaneous
# contacts on one body then cannot overshoot and reverse the slip). Chosen so that a light box squeezed
# between the robot and an obstacle (three stiff contacts at once) stays stable at h = 10 ms.
SPRING_CAP = wp.constant(0.5)
DAMPING_CAP = wp.constant(0.25)
STICK_GAIN = wp.constant(0.5)

# Smallest squared distance used under a square root: keeps sqrt and its adjoint finite at coincident points.
_TINY = 1.0e-18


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
def penalty_force(
    depth: float,
    normal: wp.vec2,
    v_rel: wp.vec2,
    inv_mass_normal: float,
    inv_mass_tangent: float,
    stiffness: float,
    damping: float,
    friction: float,
    h: float,
) -> wp.vec2:
    """Penalty contact force on body A (module docstring): spring-damper normal force and capped Coulomb
    friction, with the stiffness and damping capped by the contact's effective mass for explicit stability.

    Zero when ``depth <= 0``.
    """
    k = wp.min(stiffness, SPRING_CAP / (inv_mass_normal * h * h))
    c = wp.min(damping, DAMPING_CAP / (inv_mass_normal * h))
    vn = wp.dot(v_rel, normal)
    fn = wp.where(depth > 0.0, wp.max(k * depth - c * vn, 0.0), 0.0)
    tangent = wp.vec2(-normal[1], normal[0])
    vt = wp.dot(v_rel, tangent)
    limit = friction * fn
    ft = wp.clamp(-STICK_GAIN * vt / (inv_mass_tangent * h), -limit, limit)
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
    inv_mass_normal = inverse_mass_along(normal, arm_a, inv_mass_a, inv_inertia_a) + inverse_mass_along(
        normal, arm_b, inv_mass_b, inv_inertia_b
    )
    inv_mass_tangent = inverse_mass_along(tangent, arm_a, inv_mass_a, inv_inertia_a) + inverse_mass_along(
        tangent, arm_b, inv_mass_b, inv_inertia_b
    )
    f = penalty_force(depth, normal, v_a - v_b, inv_mass_normal, inv_mass_tangent, stiffness, damping, friction, h)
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
def perp(v: wp.vec2) -> wp.vec2:
    """``v`` turned by +90 degrees: ``(-v_y, v_x)``."""
    return wp.vec2(-v[1], v[0])


@wp.func
def box_overlap(axis: wp.vec2, d: wp.vec2, rot_a: wp.vec2, half_a: wp.vec2, rot_b: wp.vec2, half_b: wp.vec2):
    """Separating-axis overlap of two oriented boxes along ``axis`` (``d`` joins their centres):
    ``sum over boxes of (h_x |u_x . axis| + h_y |u_y . axis|) - |d . axis|`` (positive: overlapping)."""
    ra = half_a[0] * wp.abs(wp.dot(rot_a, axis)) + half_a[1] * wp.abs(wp.dot(perp(rot_a), axis))
    rb = half_b[0] * wp.abs(wp.dot(rot_b, axis)) + half_b[1] * wp.abs(wp.dot(perp(rot_b), axis))
    return ra + rb - wp.abs(wp.dot(d, axis))


@wp.func
def box_manifold(
    ref_pos: wp.vec2,
    ref_rot: wp.vec2,
    ref_half: wp.vec2,
    ref_axis: int,
    inc_pos: wp.vec2,
    inc_rot: wp.vec2,
    inc_half: wp.vec2,
):
    """Contact manifold of a reference box face against the incident box (Sutherland-Hodgman clipping).

    The reference face is the face of the reference box along its axis ``ref_axis`` (0: x, 1: y) that faces
    the incident box, with outward normal ``n``; the incident face is the incident box's face most
    anti-parallel to ``n``. Its edge is clipped to the reference face's lateral extent; each clipped end
    ``v`` with separation ``s = (v - p_ref) . n - h_ref < 0`` is a contact of depth ``-s`` at ``v``.
    Returns ``(n, depth_1, point_1, depth_2, point_2)`` (a depth ``<= 0`` means no contact there).
    """
    u = ref_rot
    hn = ref_half[0]
    ht = ref_half[1]
    if ref_axis == 1:
        u = perp(ref_rot)
        hn = ref_half[1]
        ht = ref_half[0]
    sign = wp.where(wp.dot(inc_pos - ref_pos, u) >= 0.0, 1.0, -1.0)
    n = u * sign
    t = perp(n)
    i0 = inc_rot
    i1 = perp(inc_rot)
    d0 = wp.dot(i0, n)
    d1 = wp.dot(i1, n)
    face = i1 * wp.where(d1 >= 0.0, -1.0, 1.0)
    edge = i0 * inc_half[0]
    centre = inc_pos + face * inc_half[1]
    if wp.abs(d0) > wp.abs(d1):
        face = i0 * wp.where(d0 >= 0.0, -1.0, 1.0)
        edge = i1 * inc_half[1]
        centre = inc_pos + face * inc_half[0]
    v1 = centre + edge
    v2 = centre - edge
    s1 = wp.dot(v1 - ref_pos, t)
    s2 = wp.dot(v2 - ref_pos, t)
    ds = s2 - s1
    lo = float(0.0)  # noqa: UP018 (a Warp dynamic variable, not a constant)
    hi = float(1.0)  # noqa: UP018
    if wp.abs(ds) > 1.0e-9:
        la = (-ht - s1) / ds
        lb = (ht - s1) / ds
        lo = wp.max(0.0, wp.min(la, lb))
        hi = wp.min(1.0, wp.max(la, lb))
    elif wp.abs(s1) > ht:
        hi = -1.0
    p1 = v1 + (v2 - v1) * lo
    p2 = v1 + (v2 - v1) * hi
    depth1 = hn - wp.dot(p1 - ref_pos, n)
    depth2 = hn - wp.dot(p2 - ref_pos, n)
    if lo > hi:
        depth1 = -1.0
        depth2 = -1.0
    return n, depth1, p1, depth2, p2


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
    """Wrench and force magnitude on a moving box (pose ``q``, ``rot``, ``half``) from a static box.

    Separating axes: the four face normals of the two boxes (:func:`box_overlap`); no contact if any overlap
    is ``<= 0``. Otherwise the axis of least overlap gives the contact normal and the reference face (the
    static box's axis is preferred unless the moving box's overlap is clearly smaller, 0.95 x - 0.5 mm, so the
    normal does not flicker between parallel faces), and :func:`box_manifold` gives up to two contact points
    sharing that normal. An exact test of the moving box's bounding circle against the static box first skips
    boxes far apart (long walls pass the ``may_touch`` broad phase).
    """
    wrench = wp.vec3(0.0, 0.0, 0.0)
    magnitude = float(0.0)  # noqa: UP018 (a Warp dynamic variable, not a constant)
    p = wp.vec2(q[0], q[1])
    bound_depth, bound_normal = disc_box_contact(p, wp.length(half), box_pos, box_rot, box_half)
    if bound_depth <= 0.0:  # the moving box's bounding circle misses the static box: no contact
        return wrench, magnitude
    d = p - box_pos
    overlap_a0 = box_overlap(rot, d, rot, half, box_rot, box_half)
    overlap_a1 = box_overlap(perp(rot), d, rot, half, box_rot, box_half)
    overlap_b0 = box_overlap(box_rot, d, rot, half, box_rot, box_half)
    overlap_b1 = box_overlap(perp(box_rot), d, rot, half, box_rot, box_half)
    if wp.min(wp.min(overlap_a0, overlap_a1), wp.min(overlap_b0, overlap_b1)) > 0.0:
        overlap_a = wp.min(overlap_a0, overlap_a1)
        overlap_b = wp.min(overlap_b0, overlap_b1)
        if overlap_a < 0.95 * overlap_b - 0.0005:
            axis = wp.where(overlap_a0 <= overlap_a1, 0, 1)
            n, depth1, p1, depth2, p2 = box_manifold(p, rot, half, axis, box_pos, box_rot, box_half)
            w1, m1 = static_contact(depth1, -n, p1, q, qd, inv_mass, inv_inertia, stiffness, damping, friction, h)
            w2, m2 = static_contact(depth2, -n, p2, q, qd, inv_mass, inv_inertia, stiffness, damping, friction, h)
            wrench = w1 + w2
            magnitude = m1 + m2
        else:
            axis = wp.where(overlap_b0 <= overlap_b1, 0, 1)
            n, depth1, p1, depth2, p2 = box_manifold(box_pos, box_rot, box_half, axis, p, rot, half)
            w1, m1 = static_contact(depth1, n, p1, q, qd, inv_mass, inv_inertia, stiffness, damping, friction, h)
            w2, m2 = static_contact(depth2, n, p2, q, qd, inv_mass, inv_inertia, stiffness, damping, friction, h)
            wrench = w1 + w2
            magnitude = m1 + m2
    return wrench, magnitude


def box_table(boxes: torch.Tensor) -> torch.Tensor:
    """``(N_b, 5)`` rows ``[x, y, yaw, h_x, h_y]`` -> ``(N_b, 7)`` rows ``[x, y, cos, sin, h_x, h_y, R]`` with
    ``R = ||(h_x, h_y)||`` the bounding-circle radius (used by ``may_touch`` to skip far boxes)."""
    yaw = boxes[:, 2:3]
    bound = torch.linalg.vector_norm(boxes[:, 3:5], dim=1, keepdim=True)
    return torch.cat([boxes[:, :2], torch.cos(yaw), torch.sin(yaw), boxes[:, 3:5], bound], dim=1).contiguous()


@wp.func
def may_touch(p: wp.vec2, radius: float, box_row: int, boxes: wp.array2d(dtype=float)) -> bool:
    """Broad phase: can a disc of ``radius`` at ``p`` touch the :func:`box_table` row ``box_row``? True when
    ``p`` lies in the box inflated by ``radius`` (``|q_x| < h_x + r`` and ``|q_y| < h_y + r`` in the box
    frame); tighter than a bounding circle for long walls."""
    q = unrotate_by(p - wp.vec2(boxes[box_row, 0], boxes[box_row, 1]), wp.vec2(boxes[box_row, 2], boxes[box_row, 3]))
    return wp.abs(q[0]) < boxes[box_row, 4] + radius and wp.abs(q[1]) < boxes[box_row, 5] + radius


@wp.func
def circle_may_touch(p: wp.vec2, radius: float, circle: wp.vec3) -> bool:
    """Broad phase: ``||p - c||^2 < (r + r_c)^2`` for a disc (or bounding circle) of ``radius`` at ``p``."""
    d = p - wp.vec2(circle[0], circle[1])
    reach = radius + circle[2]
    return wp.dot(d, d) < reach * reach
