"""A mobile base (a disc) pushing a box or a sphere among walls and obstacles: planar rigid-body contact with
Coulomb friction, as Warp kernels (fused rollout: the whole time loop in one launch, one thread per world).

Bodies: the robot, a disc of radius ``r_R``, mass ``m_R``, inertia ``m_R r_R^2 / 2``, and the object, a box of
half extents ``(s_x, s_y)`` (inertia ``m_O (s_x^2 + s_y^2) / 3``) or a sphere of radius ``s_x`` seen from
above as a disc (inertia ``2 m_O s_x^2 / 5``). Static obstacles: circles and oriented boxes (walls are long
boxes).

Drive (``control_dim`` 3 for the omnidirectional base, 2 for the differential drive of
:mod:`physics.diffdrive`):

* ``frame="world"`` (default): ``u = (v_x, v_y, omega)``, commanded velocity in the world frame;
* ``frame="body"``: ``u = (v_forward, v_left, omega)`` in the robot frame, ``v_cmd = R(psi_R) u_xy``;
* differential drive: ``u = (v, omega)``, ``v_cmd = R(psi_R) (v, 0)``; the wheels hold the lateral velocity to
  zero with the time constant ``lateral_time_constant``.

Each control step of ``dt`` is integrated in ``substeps`` semi-implicit Euler sub-steps of ``h``:

    a_R     = clip((v_cmd - v_R) / tau, a_max),  alpha_R = clip((omega_cmd - omega_R) / tau, alpha_max)
    qd_R'   = qd_R + h (a_R + F_R / m_R, alpha_R + tau_R / I_R)
    qd_O*   = qd_O + h (F_O / m_O, tau_O / I_O)
    qd_O'   = ground friction applied to qd_O* (below)
    q'      = q + h qd'                                              (both bodies)

``(F, tau)`` are the summed penalty contact wrenches (:mod:`physics.contact`): robot-object (friction
``robot_object_friction``), robot-obstacle and object-obstacle (friction ``obstacle_friction``).

Suction (the pulling mode of M3P2I, Zhang et al. RA-L 2024), a per-world behaviour switched on by
``set_behaviour("suction", s)`` with ``s_k >= 0`` (0 = off, the default; then every result is unchanged): with
the signed surface gap ``g = -depth`` of the robot-object pair and the normal ``n`` from the object to the robot,

    F_suction = s_k F_s n  on the object, -F_s s_k n on the robot,   if  g < d_s  and  v_R . (p_R - p_O) > 0

(``F_s = suction_force``, ``d_s = suction_distance``; applied at the object's centre, so it adds no torque): the
robot draws the object along when it is close and moves away from it, never when it drives towards it. Ground
friction on the object is Coulomb friction with an ellipsoidal limit surface: with the radius of gyration
``rho = sqrt(I_O / m_O)`` and ``w = (v_x, v_y, rho omega)``, one sub-step removes ``min(mu_g g h, ||w||)``
from ``||w||`` along ``w`` (the friction impulse can stop, never reverse, the sliding). For the sphere
``mu_g`` is a rolling-resistance coefficient (the ball is modelled as a disc sliding with that small
coefficient).

State (TensorDict keys): ``robot_pos`` (2), ``robot_yaw`` (1), ``robot_vel`` (3: v_x, v_y, omega, world
frame), ``object_pos`` (2), ``object_yaw`` (1), ``object_vel`` (3). Contact forces ``(K, T, 2)``: ``[obstacle
force on the robot, obstacle force on the object]`` (sums of ``|F|`` over contacts, averaged over sub-steps);
robot-object contact is not included, so a cost can penalise obstacle contact and still allow pushing.

Per-world parameters: ``robot_mass``, ``robot_radius``, ``object_mass``, ``object_size_x``, ``object_size_y``
(half extents; the sphere's radius is ``object_size_x``), ``ground_friction``, ``robot_object_friction``,
``obstacle_friction``; :data:`DEFAULT_RANDOMISATION` is the default (+-30 % object mass and frictions, 2 mm
Gaussian noise on the object size).

A rollout can also score its own steps: :func:`costed_rollout_kernel` builds, from a step cost's ``wp.func``
and its parameter struct, the fused kernel that writes each step's cost ``(K, T)`` beside the states and contact
forces (:meth:`PlanarPush.costed_rollout_launch`, :meth:`~physics.simulator.WarpSimulator.rollout_costed_into`);
the cost's code lives with the cost, physics fixes only the signature.

Quick start::

    walls = [[0.0, 1.0, 0.0, 2.0, 0.05], [0.0, -1.0, 0.0, 2.0, 0.05]]
    sim = PlanarPush(500, object_shape="box", boxes=walls, randomisation=DEFAULT_RANDOMISATION)
    sim.reset(TensorDict({"robot_pos": torch.tensor([-0.6, 0.0]), "robot_yaw": torch.zeros(1),
                          "object_pos": torch.zeros(2), "object_yaw": torch.zeros(1)}, batch_size=()))
    out = sim.rollout(torch.randn(500, 8, 3))    # out.contact_forces: (500, 8, 2)
    real = sim.clone()                            # nominal one-world "real world": reset, then step
    real.reset(observed_state); state, contact = real.step(torch.tensor([0.3, 0.0, 0.0]))
"""

from __future__ import annotations

import functools

import torch
import warp as wp

from physics.contact import (
    box_table,
    box_vs_box,
    box_vs_circle,
    circle_may_touch,
    clip_norm,
    disc_box_contact,
    disc_circle_contact,
    disc_vs_box,
    disc_vs_circle,
    may_touch,
    pair_contact,
    rotate_by,
    unrotate_by,
)
from physics.point_robot import obstacle_arrays
from physics.protocol import ControlSpec, Randomisation
from physics.simulator import WarpSimulator, check_positive

ROBOT_MASS = wp.constant(0)
ROBOT_RADIUS = wp.constant(1)
OBJECT_MASS = wp.constant(2)
OBJECT_SIZE_X = wp.constant(3)
OBJECT_SIZE_Y = wp.constant(4)
GROUND_FRICTION = wp.constant(5)
ROBOT_OBJECT_FRICTION = wp.constant(6)
OBSTACLE_FRICTION = wp.constant(7)

DRIVE_WORLD = wp.constant(0)
DRIVE_BODY = wp.constant(1)
DRIVE_DIFFERENTIAL = wp.constant(2)
SHAPE_BOX = wp.constant(0)
SHAPE_SPHERE = wp.constant(1)


#: Spec randomisation: +-30 % object mass and frictions, 2 mm Gaussian noise on the object size.
DEFAULT_RANDOMISATION = Randomisation(
    relative_uniform={
        "object_mass": 0.3,
        "ground_friction": 0.3,
        "robot_object_friction": 0.3,
        "obstacle_friction": 0.3,
    },
    additive_gaussian={"object_size_x": 0.002, "object_size_y": 0.002},
)


@wp.struct
class PushConstants:
    """Constants shared by all worlds: sub-step, drive and object shape codes, limits, gains, contact."""

    h: float
    substeps: int
    drive: int
    object_shape: int
    max_speed: float
    max_yaw_rate: float
    max_accel: float
    max_yaw_accel: float
    time_constant: float
    lateral_time_constant: float
    stiffness: float
    damping: float
    gravity: float
    suction_force: float
    suction_distance: float


@wp.struct
class Body:
    """Per-world body constants read once per thread: inverse masses and inertias, sizes, frictions."""

    inv_mass_robot: float
    inv_inertia_robot: float
    robot_radius: float
    inv_mass_object: float
    inv_inertia_object: float
    object_half: wp.vec2
    object_bound: float
    gyration_radius: float
    ground_friction: float
    robot_object_friction: float
    obstacle_friction: float


@wp.func
def body_constants(params: wp.array2d(dtype=float), w: int, c: PushConstants) -> Body:
    """Derived per-world constants (inertias from masses and sizes, module docstring)."""
    b = Body()
    m_r = params[w, ROBOT_MASS]
    r_r = params[w, ROBOT_RADIUS]
    m_o = params[w, OBJECT_MASS]
    sx = params[w, OBJECT_SIZE_X]
    sy = params[w, OBJECT_SIZE_Y]
    inertia_o = 0.4 * m_o * sx * sx
    if c.object_shape == SHAPE_BOX:
        inertia_o = m_o * (sx * sx + sy * sy) / 3.0
    b.inv_mass_robot = 1.0 / m_r
    b.inv_inertia_robot = 2.0 / (m_r * r_r * r_r)
    b.robot_radius = r_r
    b.inv_mass_object = 1.0 / m_o
    b.inv_inertia_object = 1.0 / inertia_o
    b.object_half = wp.vec2(sx, sy)
    b.object_bound = sx
    if c.object_shape == SHAPE_BOX:
        b.object_bound = wp.sqrt(sx * sx + sy * sy)
    b.gyration_radius = wp.sqrt(inertia_o / m_o)
    b.ground_friction = params[w, GROUND_FRICTION]
    b.robot_object_friction = params[w, ROBOT_OBJECT_FRICTION]
    b.obstacle_friction = params[w, OBSTACLE_FRICTION]
    return b


@wp.func
def read_control(controls: wp.array3d(dtype=float), w: int, t: int, c: PushConstants) -> wp.vec3:
    """Control as ``(v_1, v_2, omega)``; the differential drive's ``(v, omega)`` becomes ``(v, 0, omega)``."""
    if c.drive == DRIVE_DIFFERENTIAL:
        return wp.vec3(controls[w, t, 0], 0.0, controls[w, t, 1])
    return wp.vec3(controls[w, t, 0], controls[w, t, 1], controls[w, t, 2])


@wp.func
def robot_acceleration(u: wp.vec3, q: wp.vec3, qd: wp.vec3, c: PushConstants) -> wp.vec3:
    """Commanded robot acceleration ``(a_x, a_y, alpha)`` of the velocity tracking law (module docstring)."""
    v = wp.vec2(qd[0], qd[1])
    v_cmd = clip_norm(wp.vec2(u[0], u[1]), c.max_speed)
    accel = wp.vec2(0.0, 0.0)
    if c.drive == DRIVE_WORLD:
        accel = clip_norm((v_cmd - v) / c.time_constant, c.max_accel)
    else:
        rot = wp.vec2(wp.cos(q[2]), wp.sin(q[2]))
        v_cmd = rotate_by(v_cmd, rot)
        accel = clip_norm((v_cmd - v) / c.time_constant, c.max_accel)
        if c.drive == DRIVE_DIFFERENTIAL:
            error = unrotate_by(v_cmd - v, rot)
            forward = wp.clamp(error[0] / c.time_constant, -c.max_accel, c.max_accel)
            accel = rotate_by(wp.vec2(forward, error[1] / c.lateral_time_constant), rot)
    omega_cmd = wp.clamp(u[2], -c.max_yaw_rate, c.max_yaw_rate)
    alpha = wp.clamp((omega_cmd - qd[2]) / c.time_constant, -c.max_yaw_accel, c.max_yaw_accel)
    return wp.vec3(accel[0], accel[1], alpha)


@wp.func
def robot_object_contact(
    rq: wp.vec3, rqd: wp.vec3, oq: wp.vec3, orot: wp.vec2, oqd: wp.vec3, b: Body, c: PushConstants, suction: float
):
    """Robot-object contact, plus the suction force where ``suction > 0`` (module docstring): ``(wrench on
    robot, wrench on object)``."""
    p = wp.vec2(rq[0], rq[1])
    o = wp.vec2(oq[0], oq[1])
    depth = float(0.0)  # noqa: UP018 (a Warp dynamic variable)
    normal = wp.vec2(0.0, 0.0)
    if c.object_shape == SHAPE_BOX:
        depth, normal = disc_box_contact(p, b.robot_radius, o, orot, b.object_half)
    else:
        depth, normal = disc_circle_contact(p, b.robot_radius, o, b.object_half[0])
    wrench_r = wp.vec3(0.0, 0.0, 0.0)
    wrench_o = wp.vec3(0.0, 0.0, 0.0)
    if depth > 0.0:
        wrench_r, wrench_o, magnitude = pair_contact(
            depth,
            normal,
            p - normal * b.robot_radius,
            rq,
            rqd,
            b.inv_mass_robot,
            b.inv_inertia_robot,
            oq,
            oqd,
            b.inv_mass_object,
            b.inv_inertia_object,
            c.stiffness,
            c.damping,
            b.robot_object_friction,
            c.h,
        )
    if suction > 0.0:
        # suction: drawn together while the surfaces are within suction_distance and the robot moves away
        away = wp.dot(wp.vec2(rqd[0], rqd[1]), p - o) > 0.0
        if away and -depth < c.suction_distance:
            pull = normal * (suction * c.suction_force)  # normal points from the object to the robot
            wrench_o += wp.vec3(pull[0], pull[1], 0.0)
            wrench_r -= wp.vec3(pull[0], pull[1], 0.0)
    return wrench_r, wrench_o


@wp.func
def robot_obstacle_contact(
    i: int,
    rq: wp.vec3,
    rqd: wp.vec3,
    b: Body,
    circles: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=float),
    c: PushConstants,
):
    """Obstacle ``i`` (circles first, then ``box_table`` rows) on the robot: (wrench, |F|)."""
    n_circles = circles.shape[0]
    if i < n_circles:
        if not circle_may_touch(wp.vec2(rq[0], rq[1]), b.robot_radius, circles[i]):
            return wp.vec3(0.0, 0.0, 0.0), 0.0
        return disc_vs_circle(
            rq, rqd, b.robot_radius, b.inv_mass_robot, b.inv_inertia_robot, circles[i],
            c.stiffness, c.damping, b.obstacle_friction, c.h,
        )  # fmt: skip
    k = i - n_circles
    if not may_touch(wp.vec2(rq[0], rq[1]), b.robot_radius, k, boxes):
        return wp.vec3(0.0, 0.0, 0.0), 0.0
    return disc_vs_box(
        rq, rqd, b.robot_radius, b.inv_mass_robot, b.inv_inertia_robot, wp.vec2(boxes[k, 0], boxes[k, 1]),
        wp.vec2(boxes[k, 2], boxes[k, 3]), wp.vec2(boxes[k, 4], boxes[k, 5]),
        c.stiffness, c.damping, b.obstacle_friction, c.h,
    )  # fmt: skip


@wp.func
def object_obstacle_contact(
    i: int,
    oq: wp.vec3,
    orot: wp.vec2,
    oqd: wp.vec3,
    b: Body,
    circles: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=float),
    c: PushConstants,
):
    """Obstacle ``i`` on the object (box or sphere): (wrench, |F|)."""
    n_circles = circles.shape[0]
    if i < n_circles:
        if not circle_may_touch(wp.vec2(oq[0], oq[1]), b.object_bound, circles[i]):
            return wp.vec3(0.0, 0.0, 0.0), 0.0
        if c.object_shape == SHAPE_BOX:
            return box_vs_circle(
                oq, orot, oqd, b.object_half, b.inv_mass_object, b.inv_inertia_object, circles[i],
                c.stiffness, c.damping, b.obstacle_friction, c.h,
            )  # fmt: skip
        return disc_vs_circle(
            oq, oqd, b.object_half[0], b.inv_mass_object, b.inv_inertia_object, circles[i],
            c.stiffness, c.damping, b.obstacle_friction, c.h,
        )  # fmt: skip
    k = i - n_circles
    if not may_touch(wp.vec2(oq[0], oq[1]), b.object_bound, k, boxes):
        return wp.vec3(0.0, 0.0, 0.0), 0.0
    box_pos = wp.vec2(boxes[k, 0], boxes[k, 1])
    box_rot = wp.vec2(boxes[k, 2], boxes[k, 3])
    box_half = wp.vec2(boxes[k, 4], boxes[k, 5])
    if c.object_shape == SHAPE_BOX:
        return box_vs_box(
            oq, orot, oqd, b.object_half, b.inv_mass_object, b.inv_inertia_object, box_pos, box_rot, box_half,
            c.stiffness, c.damping, b.obstacle_friction, c.h,
        )  # fmt: skip
    return disc_vs_box(
        oq, oqd, b.object_half[0], b.inv_mass_object, b.inv_inertia_object, box_pos, box_rot, box_half,
        c.stiffness, c.damping, b.obstacle_friction, c.h,
    )  # fmt: skip


@wp.func
def integrate(
    rq: wp.vec3,
    rqd: wp.vec3,
    oq: wp.vec3,
    oqd: wp.vec3,
    accel: wp.vec3,
    wrench_r: wp.vec3,
    wrench_o: wp.vec3,
    b: Body,
    c: PushConstants,
):
    """One semi-implicit Euler sub-step with ground friction on the object. Returns ``(rq, rqd, oq, oqd)``."""
    rqd_next = rqd + c.h * (
        accel + wp.vec3(wrench_r[0] * b.inv_mass_robot, wrench_r[1] * b.inv_mass_robot,
                        wrench_r[2] * b.inv_inertia_robot)
    )  # fmt: skip
    o_free = oqd + c.h * wp.vec3(
        wrench_o[0] * b.inv_mass_object, wrench_o[1] * b.inv_mass_object, wrench_o[2] * b.inv_inertia_object
    )
    slip = wp.vec3(o_free[0], o_free[1], b.gyration_radius * o_free[2])
    speed = wp.sqrt(wp.dot(slip, slip) + 1.0e-18)
    scale = 1.0 - wp.min(b.ground_friction * c.gravity * c.h, speed) / speed
    oqd_next = o_free * scale
    return rq + c.h * rqd_next, rqd_next, oq + c.h * oqd_next, oqd_next


@wp.func
def load_state(rows: wp.array2d(dtype=float), w: int):
    """``(rq, rqd, oq, oqd)`` from a state row laid out as ``PlanarPush.state_layout``."""
    return (
        wp.vec3(rows[w, 0], rows[w, 1], rows[w, 2]),
        wp.vec3(rows[w, 3], rows[w, 4], rows[w, 5]),
        wp.vec3(rows[w, 6], rows[w, 7], rows[w, 8]),
        wp.vec3(rows[w, 9], rows[w, 10], rows[w, 11]),
    )


@wp.func
def control_step(
    rq: wp.vec3,
    rqd: wp.vec3,
    oq: wp.vec3,
    oqd: wp.vec3,
    u: wp.vec3,
    b: Body,
    c: PushConstants,
    suction: float,
    circles: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=float),
):
    """One control step of ``c.substeps`` sub-steps with the input ``u`` (``read_control``): ``(rq, rqd, oq,
    oqd, contact)``, the state after it and its contact forces ``(2,)`` (obstacle force on the robot, on the object,
    averaged over the sub-steps)."""
    n_obstacles = circles.shape[0] + boxes.shape[0]
    force_on_robot = float(0.0)  # noqa: UP018 (a Warp dynamic variable)
    force_on_object = float(0.0)  # noqa: UP018 (a Warp dynamic variable)
    for _s in range(c.substeps):
        orot = wp.vec2(wp.cos(oq[2]), wp.sin(oq[2]))
        wrench_r, wrench_o = robot_object_contact(rq, rqd, oq, orot, oqd, b, c, suction)
        for i in range(n_obstacles):
            wr, mr = robot_obstacle_contact(i, rq, rqd, b, circles, boxes, c)
            wo, mo = object_obstacle_contact(i, oq, orot, oqd, b, circles, boxes, c)
            wrench_r += wr
            wrench_o += wo
            force_on_robot += mr
            force_on_object += mo
        accel = robot_acceleration(u, rq, rqd, c)
        rq, rqd, oq, oqd = integrate(rq, rqd, oq, oqd, accel, wrench_r, wrench_o, b, c)
    contact = wp.vec2(force_on_robot / float(c.substeps), force_on_object / float(c.substeps))
    return rq, rqd, oq, oqd, contact


@wp.func
def store_step(
    states: wp.array3d(dtype=float),
    contacts: wp.array3d(dtype=float),
    w: int,
    t: int,
    rq: wp.vec3,
    rqd: wp.vec3,
    oq: wp.vec3,
    oqd: wp.vec3,
    contact: wp.vec2,
):
    """Row ``(w, t)`` of the rollout's states (laid out as ``PlanarPush.state_layout``) and contact forces."""
    for d in range(3):
        states[w, t, d] = rq[d]
        states[w, t, 3 + d] = rqd[d]
        states[w, t, 6 + d] = oq[d]
        states[w, t, 9 + d] = oqd[d]
    contacts[w, t, 0] = contact[0]
    contacts[w, t, 1] = contact[1]


@wp.kernel(enable_backward=False)
def planar_push_rollout_kernel(
    controls: wp.array3d(dtype=float),
    params: wp.array2d(dtype=float),
    initial: wp.array2d(dtype=float),
    circles: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=float),
    c: PushConstants,
    suction: wp.array(dtype=float),
    horizon: int,
    states: wp.array3d(dtype=float),
    contacts: wp.array3d(dtype=float),
):
    """Fused rollout, one thread per world, the whole ``horizon x substeps`` loop inside the launch."""
    w = wp.tid()
    b = body_constants(params, w, c)
    suction_w = suction[w]
    rq, rqd, oq, oqd = load_state(initial, w)
    for t in range(horizon):
        u = read_control(controls, w, t, c)
        rq, rqd, oq, oqd, contact = control_step(rq, rqd, oq, oqd, u, b, c, suction_w, circles, boxes)
        store_step(states, contacts, w, t, rq, rqd, oq, oqd, contact)


@functools.cache
def costed_rollout_kernel(step_cost: wp.Function, parameters: type) -> wp.Kernel:
    """The fused rollout kernel that also writes each control step's cost: thread i rolls out world ``w =
    first_world + i`` (a launch of n threads covers the worlds ``first_world .. first_world + n - 1`` of the whole
    arrays: a chunk moves with two scalars) and after its step t (the states and contact forces stored as
    ``planar_push_rollout_kernel`` stores them) writes

        costs[w, t] = step_cost(p, w, t, q_R, qd_R, q_O, qd_O, F, u)

    with ``p`` the cost's parameters (a value of the Warp struct ``parameters``), the robot and object poses ``(x,
    y, yaw)`` and velocities ``(v_x, v_y, omega)`` after the step, its contact forces ``F`` ``(2,)`` and the
    step's input ``u = (v_1, v_2, omega)`` (``read_control``). ``step_cost`` is a ``wp.func`` of that
    signature returning a float (the cost's own code: physics knows only the signature). One kernel per pair, in
    a Warp module of its own."""

    def costed_rollout(
        controls: wp.array3d(dtype=float),
        params: wp.array2d(dtype=float),
        initial: wp.array2d(dtype=float),
        circles: wp.array(dtype=wp.vec3),
        boxes: wp.array2d(dtype=float),
        c: PushConstants,
        suction: wp.array(dtype=float),
        horizon: int,
        first_world: int,
        cost_parameters: None,  # the struct type, set below (an annotation alone makes no closure variable)
        states: wp.array3d(dtype=float),
        contacts: wp.array3d(dtype=float),
        costs: wp.array2d(dtype=float),
    ):
        w = first_world + wp.tid()
        b = body_constants(params, w, c)
        suction_w = suction[w]
        rq, rqd, oq, oqd = load_state(initial, w)
        for t in range(horizon):
            u = read_control(controls, w, t, c)
            rq, rqd, oq, oqd, contact = control_step(rq, rqd, oq, oqd, u, b, c, suction_w, circles, boxes)
            store_step(states, contacts, w, t, rq, rqd, oq, oqd, contact)
            costs[w, t] = step_cost(cost_parameters, w, t, rq, rqd, oq, oqd, contact, u)

    costed_rollout.__annotations__["cost_parameters"] = parameters
    return wp.kernel(costed_rollout, enable_backward=False, module="unique")


@wp.kernel
def planar_push_contact_kernel(
    substates: wp.array3d(dtype=float),
    params: wp.array2d(dtype=float),
    circles: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=float),
    c: PushConstants,
    suction: wp.array(dtype=float),
    j: int,
    robot_wrenches: wp.array2d(dtype=wp.vec3),
    object_wrenches: wp.array2d(dtype=wp.vec3),
    subcontacts: wp.array3d(dtype=float),
):
    """Differentiable sub-step, part 1: thread ``(world, i)`` adds obstacle ``i`` (``i = N``: the robot-object
    pair) to the wrenches of sub-step ``j``."""
    w, i = wp.tid()
    b = body_constants(params, w, c)
    rq, rqd, oq, oqd = load_state(substates[j], w)
    orot = wp.vec2(wp.cos(oq[2]), wp.sin(oq[2]))
    if i == circles.shape[0] + boxes.shape[0]:
        wrench_r, wrench_o = robot_object_contact(rq, rqd, oq, orot, oqd, b, c, suction[w])
        wp.atomic_add(robot_wrenches, j, w, wrench_r)
        wp.atomic_add(object_wrenches, j, w, wrench_o)
    else:
        wr, mr = robot_obstacle_contact(i, rq, rqd, b, circles, boxes, c)
        wo, mo = object_obstacle_contact(i, oq, orot, oqd, b, circles, boxes, c)
        wp.atomic_add(robot_wrenches, j, w, wr)
        wp.atomic_add(object_wrenches, j, w, wo)
        wp.atomic_add(subcontacts, j, w, 0, mr)
        wp.atomic_add(subcontacts, j, w, 1, mo)


@wp.kernel
def planar_push_integrate_kernel(
    substates: wp.array3d(dtype=float),
    controls: wp.array3d(dtype=float),
    params: wp.array2d(dtype=float),
    robot_wrenches: wp.array2d(dtype=wp.vec3),
    object_wrenches: wp.array2d(dtype=wp.vec3),
    c: PushConstants,
    j: int,
    t: int,
):
    """Differentiable sub-step, part 2: integrate ``substates[j] -> substates[j + 1]``."""
    w = wp.tid()
    b = body_constants(params, w, c)
    rq, rqd, oq, oqd = load_state(substates[j], w)
    accel = robot_acceleration(read_control(controls, w, t, c), rq, rqd, c)
    rq1, rqd1, oq1, oqd1 = integrate(rq, rqd, oq, oqd, accel, robot_wrenches[j, w], object_wrenches[j, w], b, c)
    for d in range(3):
        substates[j + 1, w, d] = rq1[d]
        substates[j + 1, w, 3 + d] = rqd1[d]
        substates[j + 1, w, 6 + d] = oq1[d]
        substates[j + 1, w, 9 + d] = oqd1[d]


class PlanarPush(WarpSimulator):
    """Batched omnidirectional base pushing a box or a sphere (equations in the module docstring).

    Parameters
    ----------
    num_worlds : int
        K worlds.
    object_shape : str
        ``"box"`` or ``"sphere"``.
    circles, boxes : array-like or None
        static obstacles ``(N_c, 3)`` ``[x, y, r]`` and ``(N_b, 5)`` ``[x, y, yaw, h_x, h_y]`` (walls: boxes).
    frame : str
        ``"world"`` or ``"body"``: the frame of the commanded ``(v_1, v_2)``.
    dt, substeps : float, int
        control period (s) and sub-steps per control step.
    robot_radius, robot_mass : float
        nominal robot disc radius (m) and mass (kg).
    object_mass : float
        nominal object mass (kg).
    object_size : tuple[float, float] | float
        box half extents ``(s_x, s_y)`` (m) or the sphere radius.
    ground_friction : float | None
        object-ground coefficient (default 0.3 for the box, rolling resistance 0.05 for the sphere).
    robot_object_friction, obstacle_friction : float
        Coulomb coefficients of robot-object and obstacle contacts.
    max_speed, max_yaw_rate, max_accel, max_yaw_accel, time_constant : float
        robot limits (m/s, rad/s, m/s^2, rad/s^2) and velocity tracking time constant ``tau`` (s).
    stiffness, damping : float
        penalty contact ``k`` (N/m) and ``c`` (N s/m).
    randomisation : Randomisation | None
        per-world noise (e.g. :data:`DEFAULT_RANDOMISATION`); ``None`` = nominal.
    device : str
        Warp device.
    seed : int
        seed of :meth:`resample`.
    """

    state_layout = (
        ("robot_pos", 2),
        ("robot_yaw", 1),
        ("robot_vel", 3),
        ("object_pos", 2),
        ("object_yaw", 1),
        ("object_vel", 3),
    )
    param_names = (
        "robot_mass",
        "robot_radius",
        "object_mass",
        "object_size_x",
        "object_size_y",
        "ground_friction",
        "robot_object_friction",
        "obstacle_friction",
    )
    contact_groups = ("robot_obstacle", "object_obstacle")
    behaviours = ("suction",)
    _drives = {"world": 0, "body": 1}
    _control_names = {
        "world": ("v_x", "v_y", "omega"),
        "body": ("v_forward", "v_left", "omega"),
        "differential": ("v", "omega"),
    }

    def __init__(
        self,
        num_worlds: int = 1,
        object_shape: str = "box",
        circles=None,
        boxes=None,
        *,
        frame: str = "world",
        dt: float = 0.04,
        substeps: int = 4,
        robot_radius: float = 0.25,
        robot_mass: float = 20.0,
        object_mass: float = 1.0,
        object_size: tuple[float, float] | float = (0.2, 0.2),
        ground_friction: float | None = None,
        robot_object_friction: float = 0.5,
        obstacle_friction: float = 0.3,
        max_speed: float = 1.0,
        max_yaw_rate: float = 2.0,
        max_accel: float = 3.0,
        max_yaw_accel: float = 6.0,
        time_constant: float = 0.1,
        lateral_time_constant: float = 0.02,
        stiffness: float = 4000.0,
        damping: float = 40.0,
        suction_force: float = 15.0,
        suction_distance: float = 0.1,
        randomisation: Randomisation | None = None,
        device: str = "cpu",
        seed: int = 0,
    ) -> None:
        if object_shape not in ("box", "sphere"):
            raise ValueError(f"object_shape must be 'box' or 'sphere', got {object_shape!r}")
        drive = self._drive_code(frame)
        size = (float(object_size),) * 2 if isinstance(object_size, int | float) else tuple(object_size)
        if len(size) != 2:
            raise ValueError(f"object_size must be a float or (s_x, s_y), got {object_size!r}")
        if ground_friction is None:
            ground_friction = 0.3 if object_shape == "box" else 0.05
        positive = dict(robot_radius=robot_radius, robot_mass=robot_mass, object_mass=object_mass,
                        object_size_x=size[0], object_size_y=size[1], max_speed=max_speed,
                        max_yaw_rate=max_yaw_rate, max_accel=max_accel, max_yaw_accel=max_yaw_accel,
                        time_constant=time_constant, lateral_time_constant=lateral_time_constant,
                        stiffness=stiffness, dt=dt)  # fmt: skip
        for name, value in positive.items():
            check_positive(name, value)
        for name, value in (
            ("time_constant", time_constant),
            ("lateral_time_constant", lateral_time_constant),
        ):
            if (
                isinstance(substeps, int) and substeps >= 1 and value < dt / substeps
            ):  # explicit velocity tracking overshoots (and can diverge) below h
                raise ValueError(f"{name} must be at least the sub-step dt / substeps = {dt / substeps}, got {value}")
        for name, value in (("ground_friction", ground_friction), ("damping", damping),
                            ("robot_object_friction", robot_object_friction),
                            ("obstacle_friction", obstacle_friction)):  # fmt: skip
            if not value >= 0.0:
                raise ValueError(f"{name} must be non-negative, got {value!r}")
        self.object_shape = object_shape
        self.frame = frame
        self._config = dict(
            object_shape=object_shape, circles=circles, boxes=boxes, dt=dt, substeps=substeps,
            robot_radius=robot_radius, robot_mass=robot_mass, object_mass=object_mass, object_size=size,
            ground_friction=ground_friction, robot_object_friction=robot_object_friction,
            obstacle_friction=obstacle_friction, max_speed=max_speed, max_yaw_rate=max_yaw_rate,
            max_accel=max_accel, max_yaw_accel=max_yaw_accel, time_constant=time_constant,
            lateral_time_constant=lateral_time_constant, stiffness=stiffness, damping=damping,
            suction_force=suction_force, suction_distance=suction_distance, device=device,
        )  # fmt: skip
        names = self._control_names[frame]
        limits = (max_speed,) * (len(names) - 1) + (max_yaw_rate,)
        self.control_spec = ControlSpec(names, tuple(-v for v in limits), limits)
        nominal = dict(
            robot_mass=robot_mass, robot_radius=robot_radius, object_mass=object_mass,
            object_size_x=size[0], object_size_y=size[1], ground_friction=ground_friction,
            robot_object_friction=robot_object_friction, obstacle_friction=obstacle_friction,
        )  # fmt: skip
        super().__init__(num_worlds, nominal, randomisation, dt, substeps, device, seed)
        self.circles, self.boxes = obstacle_arrays(circles, boxes, self.torch_device)
        self._circles_wp = wp.from_torch(self.circles, dtype=wp.vec3)
        self._box_table = box_table(self.boxes)
        self._boxes_wp = wp.from_torch(self._box_table)
        self._params_wp = wp.from_torch(self.world_params)
        c = PushConstants()
        c.h = self.dt / substeps
        c.substeps = substeps
        c.drive = drive
        c.object_shape = 0 if object_shape == "box" else 1
        c.max_speed = max_speed
        c.max_yaw_rate = max_yaw_rate
        c.max_accel = max_accel
        c.max_yaw_accel = max_yaw_accel
        c.time_constant = time_constant
        c.lateral_time_constant = lateral_time_constant
        c.stiffness = stiffness
        c.damping = damping
        c.gravity = 9.81
        if not (suction_force >= 0.0 and suction_distance >= 0.0):
            raise ValueError(
                f"suction_force, suction_distance must be non-negative, got {suction_force}, {suction_distance}"
            )
        c.suction_force = suction_force
        c.suction_distance = suction_distance
        self.constants = c
        self.suction = torch.zeros(num_worlds, dtype=torch.float32, device=self.torch_device)
        self._suction_wp = wp.from_torch(self.suction)

    def set_behaviour(self, name: str, values) -> None:
        """Switch a behaviour per world: ``"suction"`` with ``values`` (scalar or ``(K,)``, >= 0; 0 = off) scaling
        ``suction_force`` in each world (a mode flag: 1 in the worlds of a pulling mode, 0 elsewhere)."""
        if name not in self.behaviours:
            raise ValueError(f"name: expected one of {self.behaviours}, got {name!r}")
        values = torch.as_tensor(values, dtype=torch.float32, device=self.torch_device)
        if values.ndim > 1 or (values.ndim == 1 and values.shape[0] != self.num_worlds):
            raise ValueError(f"values: expected a scalar or ({self.num_worlds},), got {tuple(values.shape)}")
        if not bool(torch.all(torch.isfinite(values) & (values >= 0))):
            raise ValueError("values: expected finite values >= 0")
        self.suction.copy_(values.expand(self.num_worlds))

    def _drive_code(self, frame: str) -> int:
        if frame not in self._drives:
            raise ValueError(f"frame must be one of {sorted(self._drives)}, got {frame!r}")
        return self._drives[frame]

    def clone(self, num_worlds: int = 1, randomisation: Randomisation | None = None, seed: int = 0):
        """A new simulator with the same scene and constants (default: one nominal "real world")."""
        return type(self)(num_worlds, randomisation=randomisation, seed=seed, frame=self.frame, **self._config)

    def _per_world_inputs(self) -> tuple:
        return (*super()._per_world_inputs(), self._suction_wp)  # suction is a per-world behaviour

    def _rollout_inputs(self, controls, states, contacts, horizon):
        inputs = [controls, self._params_wp, self._initial_wp, self._circles_wp, self._boxes_wp,
                  self.constants, self._suction_wp, horizon, states, contacts]  # fmt: skip
        return planar_push_rollout_kernel, inputs

    def costed_rollout_launch(
        self, step_cost: wp.Function, parameters, controls: torch.Tensor, states: torch.Tensor, contacts: torch.Tensor,
        costs: torch.Tensor, worlds: slice | None = None,
    ) -> tuple[wp.Kernel, int, list]:  # fmt: skip
        """:meth:`physics.simulator.WarpSimulator.costed_rollout_launch` with :func:`costed_rollout_kernel`'s
        signature for ``step_cost``."""
        worlds = slice(0, self.num_worlds) if worlds is None else worlds
        struct = getattr(type(parameters), "_cls", None)  # the wp.struct of a struct value
        if struct is None:
            raise ValueError(f"parameters: expected a value of a Warp struct, got {type(parameters).__name__}")
        kernel = costed_rollout_kernel(step_cost, struct)
        inputs = [wp.from_torch(controls), self._params_wp, self._initial_wp, self._circles_wp, self._boxes_wp,
                  self.constants, self._suction_wp, controls.shape[1], worlds.start, parameters, wp.from_torch(states),
                  wp.from_torch(contacts), wp.from_torch(costs)]  # fmt: skip
        return kernel, worlds.stop - worlds.start, inputs

    def _record_substep(self, j, controls, params, substates, subcontacts) -> None:
        if j == 0:
            shape = (subcontacts.shape[0], self.num_worlds)
            self._tape_wrenches = (
                wp.zeros(shape, dtype=wp.vec3, device=self.device, requires_grad=True),
                wp.zeros(shape, dtype=wp.vec3, device=self.device, requires_grad=True),
            )
        robot_wrenches, object_wrenches = self._tape_wrenches
        n_obstacles = self.circles.shape[0] + self.boxes.shape[0]
        wp.launch(
            planar_push_contact_kernel,
            dim=(self.num_worlds, n_obstacles + 1),
            inputs=[substates, params, self._circles_wp, self._boxes_wp, self.constants, self._suction_wp, j],
            outputs=[robot_wrenches, object_wrenches, subcontacts],
            device=self.device,
        )
        wp.launch(
            planar_push_integrate_kernel,
            dim=self.num_worlds,
            inputs=[substates, controls, params, robot_wrenches, object_wrenches, self.constants, j,
                    j // self.substeps],
            device=self.device,
        )  # fmt: skip
