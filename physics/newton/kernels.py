"""Warp kernels of the batched Newton worlds (:mod:`physics.newton.worlds`): one thread per world (or per world
and joint), launched inside the captured rollout graph.

Layout of one recorded row ``record[w, t, :]`` (float32, n joints): ``q (n) | qd (n) | object position (3) |
object quaternion xyzw (4) | object twist (v, omega) (6) | end-effector position (3) | end-effector quaternion
(4)``; the object block is absent (and its offset unused) in a scene without a free object.
"""

from __future__ import annotations

import warp as wp


@wp.kernel(enable_backward=False)
def begin_rollout(
    q0: wp.array2d(dtype=wp.float32),
    qd0: wp.array2d(dtype=wp.float32),
    object_q0: wp.array(dtype=wp.transform),
    object_qd0: wp.array(dtype=wp.spatial_vector),
    has_object: int,
    object_body: int,
    bodies_per_world: int,
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    contact_sum: wp.array2d(dtype=wp.float32),
):
    """Copy the observed (reset) state of world ``w`` into the working state: joints of the kinematic model,
    pose and twist of the free object; zero the contact accumulator."""
    w = wp.tid()
    n = q0.shape[1]
    for i in range(n):
        joint_q[w * n + i] = q0[w, i]
        joint_qd[w * n + i] = qd0[w, i]
    if has_object != 0:
        body = w * bodies_per_world + object_body
        body_q[body] = object_q0[w]
        body_qd[body] = object_qd0[w]
    for g in range(contact_sum.shape[1]):
        contact_sum[w, g] = 0.0


@wp.kernel(enable_backward=False)
def integrate_joints(
    controls: wp.array3d(dtype=wp.float32),
    step: int,
    lower: wp.array(dtype=wp.float32),
    upper: wp.array(dtype=wp.float32),
    velocity_limit: wp.array(dtype=wp.float32),
    h: float,
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
):
    """Commanded joint velocity, tracked exactly: ``qd = clip(u_t, +-qd_max)``, ``q <- clip(q + h qd, q_min,
    q_max)`` (the velocity is zeroed where a position limit stops the joint)."""
    w, i = wp.tid()
    n = controls.shape[2]
    index = w * n + i
    velocity = wp.clamp(controls[w, step, i], -velocity_limit[i], velocity_limit[i])
    position = joint_q[index] + h * velocity
    if position < lower[i] or position > upper[i]:
        velocity = 0.0
        position = wp.clamp(position, lower[i], upper[i])
    joint_q[index] = position
    joint_qd[index] = velocity


@wp.kernel(enable_backward=False)
def place_links(
    link_q: wp.array(dtype=wp.transform),
    link_qd: wp.array(dtype=wp.spatial_vector),
    source: wp.array(dtype=wp.int32),
    target: wp.array(dtype=wp.int32),
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
):
    """Place the kinematic collision bodies of the contact scene at the link poses (and twists) of forward
    kinematics."""
    tid = wp.tid()
    body_q[target[tid]] = link_q[source[tid]]
    body_qd[target[tid]] = link_qd[source[tid]]


@wp.func
def contact_separation(
    c: int,
    body_a: int,
    body_b: int,
    body_q: wp.array(dtype=wp.transform),
    point0: wp.array(dtype=wp.vec3),
    point1: wp.array(dtype=wp.vec3),
    offset0: wp.array(dtype=wp.vec3),
    offset1: wp.array(dtype=wp.vec3),
    margin0: wp.array(dtype=wp.float32),
    margin1: wp.array(dtype=wp.float32),
    normal: wp.array(dtype=wp.vec3),
):
    """Signed separation ``d_c = n_c . (p_1 - p_0) - (m_0 + m_1)`` of the two surfaces of contact ``c``: its points in
    world coordinates from the bodies' poses (a body index < 0 is the static world), minus both margins."""
    pose_a = wp.transform_identity()
    pose_b = wp.transform_identity()
    if body_a >= 0:
        pose_a = body_q[body_a]
    if body_b >= 0:
        pose_b = body_q[body_b]
    p0 = wp.transform_point(pose_a, point0[c] + offset0[c])
    p1 = wp.transform_point(pose_b, point1[c] + offset1[c])
    return wp.dot(normal[c], p1 - p0) - (margin0[c] + margin1[c])


@wp.kernel(enable_backward=False)
def accumulate_contact_groups(
    contact_count: wp.array(dtype=wp.int32),
    shape0: wp.array(dtype=wp.int32),
    shape1: wp.array(dtype=wp.int32),
    point0: wp.array(dtype=wp.vec3),
    point1: wp.array(dtype=wp.vec3),
    offset0: wp.array(dtype=wp.vec3),
    offset1: wp.array(dtype=wp.vec3),
    margin0: wp.array(dtype=wp.float32),
    margin1: wp.array(dtype=wp.float32),
    normal: wp.array(dtype=wp.vec3),
    contact_force: wp.array(dtype=wp.spatial_vector),
    shape_body: wp.array(dtype=wp.int32),
    shape_world: wp.array(dtype=wp.int32),
    body_inv_mass: wp.array(dtype=wp.float32),
    body_q: wp.array(dtype=wp.transform),
    shape_kind: wp.array(dtype=wp.int32),
    group_pairs: wp.array3d(dtype=wp.int32),
    stiffness: float,
    weight: float,
    contact_sum: wp.array2d(dtype=wp.float32),
):
    """Add ``weight * |F_c|`` of every contact c to each group g that counts the pair of shape kinds
    (``group_pairs[g, kind_a, kind_b] == 1``; kinds 0 table, 1 robot, 2 object, 3 obstacle), in the world of the
    shapes.

    ``F_c`` is the solver's contact-force observable; a contact between two shapes that the solver does not move
    (kinematic robot links and static obstacles) has none, and gets the force of a penalty contact instead,
    ``|F_c| = stiffness * max(0, -d_c)`` with ``d_c`` the signed separation of the two surfaces."""
    c = wp.tid()
    if c >= contact_count[0]:
        return
    a = shape0[c]
    b = shape1[c]
    if a < 0 or b < 0:
        return
    body_a = shape_body[a]
    body_b = shape_body[b]
    dynamic_a = body_a >= 0 and body_inv_mass[body_a] > 0.0
    dynamic_b = body_b >= 0 and body_inv_mass[body_b] > 0.0
    magnitude = wp.length(wp.spatial_top(contact_force[c]))
    if not dynamic_a and not dynamic_b:
        separation = contact_separation(
            c, body_a, body_b, body_q, point0, point1, offset0, offset1, margin0, margin1, normal
        )
        magnitude = stiffness * wp.max(0.0, -separation)
    if magnitude <= 0.0:
        return
    world = shape_world[a]
    if world < 0:
        world = shape_world[b]
    kind_a = shape_kind[a]
    kind_b = shape_kind[b]
    for g in range(contact_sum.shape[1]):
        if group_pairs[g, kind_a, kind_b] != 0:
            wp.atomic_add(contact_sum, world, g, weight * magnitude)


@wp.kernel(enable_backward=False)
def record_step(
    step: int,
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    link_q: wp.array(dtype=wp.transform),
    has_object: int,
    object_body: int,
    bodies_per_world: int,
    end_effector_body: int,
    links_per_world: int,
    end_effector_offset: wp.vec3,
    contact_sum: wp.array2d(dtype=wp.float32),
    record: wp.array3d(dtype=wp.float32),
    forces: wp.array3d(dtype=wp.float32),
):
    """Write the state of world ``w`` after control step ``step`` into ``record[w, step]`` (layout in the
    module docstring) and the period's mean contact-group forces into ``forces[w, step]``; zero the
    accumulator."""
    w = wp.tid()
    n = joint_q.shape[0] // record.shape[0]
    for i in range(n):
        record[w, step, i] = joint_q[w * n + i]
        record[w, step, n + i] = joint_qd[w * n + i]
    column = 2 * n
    if has_object != 0:
        pose = body_q[w * bodies_per_world + object_body]
        twist = body_qd[w * bodies_per_world + object_body]
        p = wp.transform_get_translation(pose)
        r = wp.transform_get_rotation(pose)
        for k in range(3):
            record[w, step, column + k] = p[k]
        for k in range(4):
            record[w, step, column + 3 + k] = r[k]
        for k in range(6):
            record[w, step, column + 7 + k] = twist[k]
        column = column + 13
    hand = link_q[w * links_per_world + end_effector_body]
    tip = wp.transform_point(hand, end_effector_offset)
    rotation = wp.transform_get_rotation(hand)
    for k in range(3):
        record[w, step, column + k] = tip[k]
    for k in range(4):
        record[w, step, column + 3 + k] = rotation[k]
    for g in range(contact_sum.shape[1]):
        forces[w, step, g] = contact_sum[w, g]
        contact_sum[w, g] = 0.0
