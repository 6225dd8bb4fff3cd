"""Holonomic planar point robot (a disc of radius r) among static circle and box obstacles, as Warp kernels.

Control ``u`` ``(K, T, 2)``: commanded planar velocity (world frame, m/s). Each control step of length ``dt``
is integrated in ``substeps`` semi-implicit Euler sub-steps of ``h = dt / substeps``:

    v_cmd = clip(u, v_max)                        (norm clip)
    a     = clip((v_cmd - v) / tau, a_max)        (first-order velocity tracking, acceleration limit)
    F     = sum over obstacles of the penalty contact force (:mod:`physics.contact`, exact shapes)
    v'    = v + h (a + F / m)
    p'    = p + h v'

State (TensorDict keys): ``robot_pos`` (2), ``robot_vel`` (2). Contact forces ``(K, T, 1)``: sum over obstacle
contacts of ``|F|``, averaged over the sub-steps of the control step. Per-world parameters: ``robot_mass``,
``robot_radius``, ``obstacle_friction`` (see :data:`DEFAULT_RANDOMISATION`).

Quick start::

    sim = PointRobot(500, circles=torch.tensor([[1.0, 0.0, 0.3]]), randomisation=DEFAULT_RANDOMISATION)
    sim.reset(TensorDict({"robot_pos": torch.zeros(2)}, batch_size=()))
    out = sim.rollout(torch.randn(500, 20, 2))      # out.states["robot_pos"]: (500, 20, 2)
    real = sim.clone(num_worlds=1, randomisation=None)   # nominal "real world": reset it, then step it
    real.reset(TensorDict({"robot_pos": torch.zeros(2)}, batch_size=()))
    state, contact = real.step(torch.tensor([0.5, 0.0]))      # TensorDict batch (), forces (1,)
"""

from __future__ import annotations

import torch
import warp as wp

from physics.contact import box_table, circle_may_touch, clip_norm, disc_vs_box, disc_vs_circle, may_touch
from physics.protocol import ControlSpec, Randomisation
from physics.simulator import WarpSimulator, check_positive

MASS = wp.constant(0)
RADIUS = wp.constant(1)
FRICTION = wp.constant(2)


#: Spec randomisation: +-30 % mass and friction, 3 mm Gaussian noise on the robot radius.
DEFAULT_RANDOMISATION = Randomisation(
    relative_uniform={"robot_mass": 0.3, "obstacle_friction": 0.3},
    additive_gaussian={"robot_radius": 0.003},
)


@wp.struct
class PointRobotConstants:
    """Constants shared by all worlds: sub-step ``h``, ``substeps``, limits, gains and contact stiffness."""

    h: float
    substeps: int
    max_speed: float
    max_accel: float
    time_constant: float
    stiffness: float
    damping: float


@wp.func
def _obstacle_wrench(
    q: wp.vec3,
    qd: wp.vec3,
    radius: float,
    inv_mass: float,
    friction: float,
    circles: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=float),
    i: int,
    c: PointRobotConstants,
):
    """Wrench and ``|F|`` on the robot from obstacle ``i`` (circles first, then :func:`box_table` rows)."""
    n_circles = circles.shape[0]
    if i < n_circles:
        if not circle_may_touch(wp.vec2(q[0], q[1]), radius, circles[i]):
            return wp.vec3(0.0, 0.0, 0.0), 0.0
        return disc_vs_circle(q, qd, radius, inv_mass, 0.0, circles[i], c.stiffness, c.damping, friction, c.h)
    b = i - n_circles
    if not may_touch(wp.vec2(q[0], q[1]), radius, b, boxes):
        return wp.vec3(0.0, 0.0, 0.0), 0.0
    return disc_vs_box(
        q,
        qd,
        radius,
        inv_mass,
        0.0,
        wp.vec2(boxes[b, 0], boxes[b, 1]),
        wp.vec2(boxes[b, 2], boxes[b, 3]),
        wp.vec2(boxes[b, 4], boxes[b, 5]),
        c.stiffness,
        c.damping,
        friction,
        c.h,
    )


@wp.func
def _integrate(p: wp.vec2, v: wp.vec2, u: wp.vec2, force: wp.vec2, inv_mass: float, c: PointRobotConstants):
    """One semi-implicit Euler sub-step of the module equations. Returns ``(p', v')``."""
    accel = clip_norm((clip_norm(u, c.max_speed) - v) / c.time_constant, c.max_accel)
    v_next = v + (accel + force * inv_mass) * c.h
    return p + v_next * c.h, v_next


@wp.kernel(enable_backward=False)
def point_robot_rollout_kernel(
    controls: wp.array3d(dtype=float),
    params: wp.array2d(dtype=float),
    initial: wp.array2d(dtype=float),
    circles: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=float),
    c: PointRobotConstants,
    horizon: int,
    states: wp.array3d(dtype=float),
    contacts: wp.array3d(dtype=float),
):
    """Fused rollout, one thread per world, the whole ``horizon x substeps`` loop inside the launch."""
    w = wp.tid()
    inv_mass = 1.0 / params[w, MASS]
    radius = params[w, RADIUS]
    friction = params[w, FRICTION]
    n_obstacles = circles.shape[0] + boxes.shape[0]
    p = wp.vec2(initial[w, 0], initial[w, 1])
    v = wp.vec2(initial[w, 2], initial[w, 3])
    for t in range(horizon):
        u = wp.vec2(controls[w, t, 0], controls[w, t, 1])
        magnitude = float(0.0)  # noqa: UP018 (a Warp dynamic variable, not a constant)
        for _s in range(c.substeps):
            q = wp.vec3(p[0], p[1], 0.0)
            qd = wp.vec3(v[0], v[1], 0.0)
            force = wp.vec2(0.0, 0.0)
            for i in range(n_obstacles):
                wrench, m = _obstacle_wrench(q, qd, radius, inv_mass, friction, circles, boxes, i, c)
                force += wp.vec2(wrench[0], wrench[1])
                magnitude += m
            p, v = _integrate(p, v, u, force, inv_mass, c)
        states[w, t, 0] = p[0]
        states[w, t, 1] = p[1]
        states[w, t, 2] = v[0]
        states[w, t, 3] = v[1]
        contacts[w, t, 0] = magnitude / float(c.substeps)


@wp.kernel
def point_robot_contact_kernel(
    substates: wp.array3d(dtype=float),
    params: wp.array2d(dtype=float),
    circles: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=float),
    c: PointRobotConstants,
    j: int,
    forces: wp.array2d(dtype=wp.vec2),
    subcontacts: wp.array3d(dtype=float),
):
    """Differentiable sub-step, part 1: thread ``(world, obstacle)`` adds its contact force to ``forces[j]``."""
    w, i = wp.tid()
    q = wp.vec3(substates[j, w, 0], substates[j, w, 1], 0.0)
    qd = wp.vec3(substates[j, w, 2], substates[j, w, 3], 0.0)
    wrench, m = _obstacle_wrench(
        q, qd, params[w, RADIUS], 1.0 / params[w, MASS], params[w, FRICTION], circles, boxes, i, c
    )
    wp.atomic_add(forces, j, w, wp.vec2(wrench[0], wrench[1]))
    wp.atomic_add(subcontacts, j, w, 0, m)


@wp.kernel
def point_robot_integrate_kernel(
    substates: wp.array3d(dtype=float),
    controls: wp.array3d(dtype=float),
    params: wp.array2d(dtype=float),
    forces: wp.array2d(dtype=wp.vec2),
    c: PointRobotConstants,
    j: int,
    t: int,
):
    """Differentiable sub-step, part 2: integrate ``substates[j] -> substates[j + 1]`` with ``forces[j]``."""
    w = wp.tid()
    p = wp.vec2(substates[j, w, 0], substates[j, w, 1])
    v = wp.vec2(substates[j, w, 2], substates[j, w, 3])
    u = wp.vec2(controls[w, t, 0], controls[w, t, 1])
    p_next, v_next = _integrate(p, v, u, forces[j, w], 1.0 / params[w, MASS], c)
    substates[j + 1, w, 0] = p_next[0]
    substates[j + 1, w, 1] = p_next[1]
    substates[j + 1, w, 2] = v_next[0]
    substates[j + 1, w, 3] = v_next[1]


def _obstacle_array(value, columns: int, name: str, device: torch.device) -> torch.Tensor:
    tensor = torch.zeros(0, columns) if value is None else torch.as_tensor(value, dtype=torch.float32)
    if tensor.dim() != 2 or tensor.shape[1] != columns:
        raise ValueError(f"{name} must have shape (N, {columns}), got {tuple(tensor.shape)}")
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return tensor.to(device=device, dtype=torch.float32).contiguous()


def obstacle_arrays(circles, boxes, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate static obstacles: circles ``(N_c, 3)`` rows ``[x, y, r]`` (r > 0) and boxes ``(N_b, 5)`` rows
    ``[x, y, yaw, h_x, h_y]`` (h > 0). Returns float32 tensors on ``device``."""
    circles = _obstacle_array(circles, 3, "circles", device)
    boxes = _obstacle_array(boxes, 5, "boxes", device)
    if (circles[:, 2] <= 0).any():
        raise ValueError("circles radii (column 2) must be positive")
    if (boxes[:, 3:] <= 0).any():
        raise ValueError("boxes half extents (columns 3, 4) must be positive")
    return circles, boxes


class PointRobot(WarpSimulator):
    """Batched holonomic point robot among circles and boxes (equations in the module docstring).

    Parameters
    ----------
    num_worlds : int
        K worlds.
    circles, boxes : array-like or None
        static obstacles ``(N_c, 3)`` ``[x, y, r]`` and ``(N_b, 5)`` ``[x, y, yaw, h_x, h_y]``.
    dt, substeps : float, int
        control period and sub-steps per control step.
    robot_radius, robot_mass, obstacle_friction : float
        nominal per-world parameters (m, kg, Coulomb coefficient).
    max_speed, max_accel, time_constant : float
        ``v_max`` (m/s), ``a_max`` (m/s^2), velocity tracking time constant ``tau`` (s).
    stiffness, damping : float
        penalty contact ``k`` (N/m) and ``c`` (N s/m).
    randomisation : Randomisation | None
        per-world noise (e.g. :data:`DEFAULT_RANDOMISATION`); ``None`` = nominal.
    device : str
        Warp device.
    seed : int
        seed of :meth:`resample`.
    """

    state_layout = (("robot_pos", 2), ("robot_vel", 2))
    param_names = ("robot_mass", "robot_radius", "obstacle_friction")
    contact_groups = ("obstacle",)

    def __init__(
        self,
        num_worlds: int = 1,
        circles=None,
        boxes=None,
        *,
        dt: float = 0.05,
        substeps: int = 4,
        robot_radius: float = 0.2,
        robot_mass: float = 1.0,
        obstacle_friction: float = 0.2,
        max_speed: float = 1.5,
        max_accel: float = 5.0,
        time_constant: float = 0.1,
        stiffness: float = 1000.0,
        damping: float = 20.0,
        randomisation: Randomisation | None = None,
        device: str = "cpu",
        seed: int = 0,
    ) -> None:
        for name, value in (
            ("robot_radius", robot_radius),
            ("robot_mass", robot_mass),
            ("max_speed", max_speed),
            ("max_accel", max_accel),
            ("time_constant", time_constant),
            ("stiffness", stiffness),
            ("dt", dt),
        ):
            check_positive(name, value)
        if (
            isinstance(substeps, int) and substeps >= 1 and time_constant < dt / substeps
        ):  # explicit velocity tracking overshoots (and can diverge) below h
            raise ValueError(f"time_constant must be at least dt / substeps = {dt / substeps}, got {time_constant}")
        if not damping >= 0.0 or not obstacle_friction >= 0.0:
            raise ValueError("damping and obstacle_friction must be non-negative")
        self._config = dict(
            circles=circles,
            boxes=boxes,
            dt=dt,
            substeps=substeps,
            robot_radius=robot_radius,
            robot_mass=robot_mass,
            obstacle_friction=obstacle_friction,
            max_speed=max_speed,
            max_accel=max_accel,
            time_constant=time_constant,
            stiffness=stiffness,
            damping=damping,
            device=device,
        )
        self.control_spec = ControlSpec(("v_x", "v_y"), (-max_speed,) * 2, (max_speed,) * 2)
        nominal = {
            "robot_mass": robot_mass,
            "robot_radius": robot_radius,
            "obstacle_friction": obstacle_friction,
        }
        super().__init__(num_worlds, nominal, randomisation, dt, substeps, device, seed)
        self.circles, self.boxes = obstacle_arrays(circles, boxes, self.torch_device)
        self._circles_wp = wp.from_torch(self.circles, dtype=wp.vec3)
        self._box_table = box_table(self.boxes)
        self._boxes_wp = wp.from_torch(self._box_table)
        self._params_wp = wp.from_torch(self.world_params)
        c = PointRobotConstants()
        c.h = self.dt / substeps
        c.substeps = substeps
        c.max_speed = max_speed
        c.max_accel = max_accel
        c.time_constant = time_constant
        c.stiffness = stiffness
        c.damping = damping
        self.constants = c

    def clone(self, num_worlds: int = 1, randomisation: Randomisation | None = None, seed: int = 0) -> PointRobot:
        """A new simulator with the same obstacles and constants (default: one nominal "real world")."""
        return PointRobot(num_worlds, randomisation=randomisation, seed=seed, **self._config)

    def _rollout_inputs(self, controls, states, contacts, horizon):
        inputs = [controls, self._params_wp, self._initial_wp, self._circles_wp, self._boxes_wp,
                  self.constants, horizon, states, contacts]  # fmt: skip
        return point_robot_rollout_kernel, inputs

    def _record_substep(self, j, controls, params, substates, subcontacts) -> None:
        if j == 0:
            self._tape_forces = wp.zeros(
                (subcontacts.shape[0], self.num_worlds), dtype=wp.vec2, device=self.device, requires_grad=True
            )
        n_obstacles = self.circles.shape[0] + self.boxes.shape[0]
        if n_obstacles > 0:
            wp.launch(
                point_robot_contact_kernel,
                dim=(self.num_worlds, n_obstacles),
                inputs=[substates, params, self._circles_wp, self._boxes_wp, self.constants, j],
                outputs=[self._tape_forces, subcontacts],
                device=self.device,
            )
        wp.launch(
            point_robot_integrate_kernel,
            dim=self.num_worlds,
            inputs=[substates, controls, params, self._tape_forces, self.constants, j, j // self.substeps],
            device=self.device,
        )
