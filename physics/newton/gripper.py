"""K batched Newton worlds of the Panda with the Franka Hand (two prismatic fingers) and a grasp model: the MPPI
model of the reactive cube stacking of C. Pezzato's thesis (ch. 7, Table 7.3; Zhang, Pezzato, Trevisan, Salmi
et al., "Multi-Modal MPPI and Active Inference for Reactive Task and Motion Planning", RA-L 2024).

Everything of :mod:`physics.newton.worlds` holds (kinematic joint-velocity arm, XPBD free object, static table and
obstacles, one captured Warp CPU graph per horizon); this module adds the hand and the grasp.

Robot (``physics/assets/panda_gripper.urdf``): 7 arm joints and the two finger joints ``q_8, q_9`` in
``[0, 0.04]`` m, so the finger distance is ``d = q_8 + q_9`` in ``[0, 0.08]`` m. Control (``m = 8``): the 7 joint
velocities and the finger **opening rate** ``u_8`` [m/s], bounded by ``+-2 qd_max,finger`` (0.1 m/s); each finger
moves at ``u_8 / 2``, so ``d <- clip(d + h u_8)``. The end-effector point is the fingertip centre ``p_EE``
(Franka's TCP, 0.1034 m below the flange); the fingers carry no collision shapes and the hand's box (the robot's
only one) collides with the table and the obstacles but not with the cube (``Scene.contact_pairs`` without
``"object-robot"``): a kinematic hand brushing the cube it is about to grasp would shove it with infinite inertia.

Grasp model (XPBD is not asked to hold a cube squeezed between two kinematic fingers; equations per world, after
every sub-step, inside the captured graph). With the hand pose ``H`` (link 7), the object pose ``X_O`` and centre
``p_O``, the object width ``w`` (:attr:`GripperScene.object_width`), the finger distance before and after the
sub-step ``d^-``, ``d``:

* between the fingers: ``b = ||p_O - p_EE|| < r_c`` (capture radius);
* the fingers stop on the object: if ``(held or b)`` and ``d^- >= w - eps`` and ``d < w``, then
  ``q_8 = q_9 = w / 2``, ``qd_8 = qd_9 = 0`` (closed fingers moved onto an object do not grasp it);
* attach: not held, ``b`` and ``|d - w| <= eps`` (the fingers rest on it): ``held = 1``,
  ``X_rel = (r_TCP, R_H^T R_O)``: the orientation it has in the hand, its centre moved to the fingertip centre
  ``r_TCP`` (the fingers centre it; a jump of at most ``r_c``);
* release: held and ``d > d_release`` (the top of the "holding" range, 0.065 m): ``held = 0``, twist zeroed;
* while held: ``X_O = H X_rel`` and the object's twist is zero (it falls from rest when released).

Gripper behaviour (a skill's discrete hand command, as suction is for pulling in :mod:`physics.planar_push`):
``set_behaviour("gripper", g)`` per world, ``g = 1`` opens and ``g = -1`` closes the hand at the full rate
(``u_8 = g * 0.1`` m/s, the input ignored), ``g = 0`` (default) follows the input ``u_8``.

So closing the hand on a 0.06 m cube leaves ``d = 0.06``, inside the holding range ``(0.058, 0.065)`` of the
task's observer, and opening it past 0.065 m lets the cube go. The cube keeps the orientation relative to the hand
it had at the grasp instant (no slip, no re-alignment of its faces with the fingers).

State (float32): ``q`` ``(9,)``, ``qd`` ``(9,)`` (optional), ``object_pos`` ``(3,)``, ``object_quat`` ``(4,)``,
``object_vel`` ``(6,)`` (optional), ``grasp`` ``(8,)`` = ``[held, p_rel (3), q_rel (4, x y z w)]`` (optional,
default not held); reported also ``ee_pos``, ``ee_quat`` (link 7's orientation; the finger axis is its
``R_z(-pi/4) e_y``).

Quick start::

    from physics.newton.gripper import GripperScene, GripperWorlds
    sim = GripperWorlds(64, GripperScene(table=Box((0.5, 0, -0.02), (0.5, 0.5, 0.02))))
    sim.reset(state)                      # TensorDict q (9,), object_pos (3,), object_quat (4,)
    out = sim.rollout(controls)           # controls (64, T, 8): joint velocities [rad/s], opening rate [m/s]
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import warp as wp
from tensordict import TensorDict

from physics.newton.worlds import ASSETS, READY, FreeObject, NewtonWorlds, Robot, Scene
from physics.protocol import ControlSpec, Randomisation, StateSpec, Step

PANDA_GRIPPER_URDF = ASSETS / "panda_gripper.urdf"
#: the fingertip centre (Franka's TCP) in panda_link7's frame [m]
TCP_OFFSET = (0.0, 0.0, 0.107 + 0.1034)
GRIPPER_ROBOT = Robot(
    urdf=PANDA_GRIPPER_URDF, colliding_links=("panda_link7",), end_effector="panda_link7",
    end_effector_offset=TCP_OFFSET,
)  # fmt: skip
#: READY with the fingers open (0.04 m each)
READY_OPEN = (*READY, 0.04, 0.04)
GRASP_WIDTH = 8


@dataclass(frozen=True)
class GripperScene(Scene):
    """A :class:`~physics.newton.worlds.Scene` with the Franka Hand robot, a free cube of ``object_width`` (default
    0.06 m edge, 0.2 kg) that the hand does not collide with, and the grasp model's capture radius
    ``capture_radius`` [m], release distance ``release_width`` [m] and contact tolerance ``width_tolerance`` [m]
    (module docstring)."""

    robot: Robot = field(default_factory=lambda: GRIPPER_ROBOT)
    obj: FreeObject | None = field(default_factory=lambda: FreeObject("box", (0.03, 0.03, 0.03), 0.2, 0.6))
    capture_radius: float = 0.02
    contact_pairs: tuple[str, ...] = ("object-table", "object-obstacles", "robot-obstacles", "robot-table")
    release_width: float = 0.065
    width_tolerance: float = 1e-3

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.obj is None or self.obj.shape != "box":
            raise ValueError("obj: the grasp model needs a free box (the cube to pick)")
        if not 0 < self.capture_radius < 0.1:
            raise ValueError(f"capture_radius: expected in (0, 0.1) m, got {self.capture_radius}")
        if not self.object_width + self.width_tolerance < self.release_width <= 0.08:
            raise ValueError(
                f"release_width: expected in (object width {self.object_width:.3f} m + tolerance, 0.08], "
                f"got {self.release_width}"
            )

    @property
    def object_width(self) -> float:
        """The width the fingers close to: the box's edge along x [m]."""
        return 2.0 * self.obj.size[0]


@wp.kernel(enable_backward=False)
def begin_grasp(grasp0: wp.array2d(dtype=wp.float32), grasp: wp.array2d(dtype=wp.float32)):
    """Copy the observed grasp state of world ``w`` into the working one."""
    w = wp.tid()
    for i in range(8):
        grasp[w, i] = grasp0[w, i]


@wp.kernel(enable_backward=False)
def grasp_step(
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    link_q: wp.array(dtype=wp.transform),
    joints_per_world: int,
    finger: int,
    hand_body: int,
    links_per_world: int,
    tcp_offset: wp.vec3,
    object_body: int,
    bodies_per_world: int,
    width: float,
    tolerance: float,
    capture_radius: float,
    release_width: float,
    h: float,
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    grasp: wp.array2d(dtype=wp.float32),
):
    """The grasp model of world ``w`` after one sub-step (module docstring): fingers stop on the object, attach,
    release, carry."""
    w = wp.tid()
    left = w * joints_per_world + finger
    right = left + 1
    distance = joint_q[left] + joint_q[right]
    before = distance - h * (joint_qd[left] + joint_qd[right])
    hand = link_q[w * links_per_world + hand_body]
    tcp = wp.transform_point(hand, tcp_offset)
    body = w * bodies_per_world + object_body
    pose = body_q[body]
    between = wp.length(wp.transform_get_translation(pose) - tcp) < capture_radius
    held = grasp[w, 0] > 0.5
    if (held or between) and before >= width - tolerance and distance < width:
        joint_q[left] = 0.5 * width
        joint_q[right] = 0.5 * width
        joint_qd[left] = 0.0
        joint_qd[right] = 0.0
        distance = width
    if held and distance > release_width:
        held = False
        grasp[w, 0] = 0.0
        body_qd[body] = wp.spatial_vector()
    elif (not held) and between and wp.abs(distance - width) <= tolerance:
        held = True
        relative = wp.transform_multiply(wp.transform_inverse(hand), pose)
        p = tcp_offset  # the fingers centre the object at the fingertip centre
        r = wp.transform_get_rotation(relative)
        grasp[w, 0] = 1.0
        for k in range(3):
            grasp[w, 1 + k] = p[k]
        for k in range(4):
            grasp[w, 4 + k] = r[k]
    if held:
        relative = wp.transform(
            wp.vec3(grasp[w, 1], grasp[w, 2], grasp[w, 3]), wp.quat(grasp[w, 4], grasp[w, 5], grasp[w, 6], grasp[w, 7])
        )
        body_q[body] = wp.transform_multiply(hand, relative)
        body_qd[body] = wp.spatial_vector()


@wp.kernel(enable_backward=False)
def record_grasp(step: int, column: int, grasp: wp.array2d(dtype=wp.float32), record: wp.array3d(dtype=wp.float32)):
    """Write the grasp state of world ``w`` after control step ``step`` into ``record[w, step, column:]``."""
    w = wp.tid()
    for i in range(8):
        record[w, step, column + i] = grasp[w, i]


class GripperWorlds(NewtonWorlds):
    """``num_worlds`` copies of a :class:`GripperScene` (model and grasp in the module docstring; contract of
    :mod:`physics.protocol`)."""

    def __init__(
        self,
        num_worlds: int,
        scene: GripperScene,
        randomisation: Randomisation | None = None,
        seed: int = 0,
        device: str = "cpu",
        capture: bool = True,
        *,
        part: tuple[int, int] | None = None,
    ) -> None:
        if not isinstance(scene, GripperScene):
            raise ValueError(f"scene: expected a physics.newton.gripper.GripperScene, got {type(scene).__name__}")
        super().__init__(num_worlds, scene, randomisation, seed, device, capture, part=part)
        if self.joint_count != 9:
            raise ValueError(f"scene.robot.urdf: expected 7 arm and 2 finger joints, got {self.joint_count} DOFs")
        k = num_worlds
        limits = self.velocity_limit
        arm = tuple(limits[:7].tolist())
        opening = 2.0 * float(limits[7])
        self.control_spec = ControlSpec(
            (*(f"qd_{i}" for i in range(1, 8)), "finger_opening_rate"), (*(-v for v in arm), -opening),
            (*arm, opening),
        )  # fmt: skip
        entries = (*self.state_spec.entries, ("grasp", (GRASP_WIDTH,)))
        self.state_spec = StateSpec(entries, optional=self.state_spec.optional | {"grasp"}, dtype=torch.float32)
        self._grasp_column = self.record_width
        self._layout = [*self._layout, ("grasp", GRASP_WIDTH)]
        self.record_width += GRASP_WIDTH
        self._grasp0 = torch.zeros(k, GRASP_WIDTH)
        self._grasp0_wp = wp.from_torch(self._grasp0)
        self._grasp = wp.zeros((k, GRASP_WIDTH), dtype=wp.float32, device=device)
        self._gripper = torch.zeros(k)
        self._q0.copy_(torch.tensor(READY_OPEN))

    # ------------------------------------------------------------------ hooks of the captured rollout
    def _begin_extra(self) -> None:
        wp.launch(begin_grasp, dim=self.num_worlds, inputs=[self._grasp0_wp, self._grasp], device=self.device)

    def _after_substep(self, step: int, h: float) -> None:
        scene = self.scene
        wp.launch(
            grasp_step, dim=self.num_worlds,
            inputs=[
                self.kinematic_state.joint_q, self.kinematic_state.joint_qd, self.kinematic_state.body_q,
                self.joint_count, 7, self.end_effector_link, self.links_per_world,
                wp.vec3(*scene.robot.end_effector_offset),
                self.object_body, self.bodies_per_world, scene.object_width, scene.width_tolerance,
                scene.capture_radius, scene.release_width, h, self.states[0].body_q, self.states[0].body_qd,
                self._grasp,
            ],
            device=self.device,
        )  # fmt: skip

    def _record_extra(self, step: int, record) -> None:
        wp.launch(record_grasp, dim=self.num_worlds, inputs=[step, self._grasp_column, self._grasp, record],
                  device=self.device)  # fmt: skip

    # ------------------------------------------------------------------ contract
    behaviours = ("gripper",)

    def set_behaviour(self, name: str, values) -> None:
        """Drive the hand per world: ``"gripper"`` with ``values`` (scalar or ``(K,)``) in ``{-1, 0, 1}``: 1 opens and
        -1 closes it at the full rate whatever the opening-rate input says, 0 (the default) follows the input."""
        if name not in self.behaviours:
            raise ValueError(f"name: expected one of {self.behaviours}, got {name!r}")
        values = torch.as_tensor(values, dtype=torch.float32)
        if values.ndim > 1 or (values.ndim == 1 and values.shape[0] != self.num_worlds):
            raise ValueError(f"values: expected a scalar or ({self.num_worlds},), got {tuple(values.shape)}")
        values = values.expand(self.num_worlds)
        if not bool(((values == -1) | (values == 0) | (values == 1)).all()):
            raise ValueError("values: expected -1 (close), 0 (follow the input) or 1 (open)")
        self._gripper.copy_(values)

    def _run(self, controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map the 8 inputs ``(K, T, 8)`` to the 9 joint velocities (each finger at half the opening rate, or at
        the full rate where the gripper behaviour drives the hand)."""
        drive = self._gripper.view(-1, 1, 1)
        rate = torch.where(drive != 0, drive * self.control_spec.upper[7], controls[..., 7:8])
        finger = 0.5 * rate
        return super()._run(torch.cat([controls[..., :7], finger, finger], dim=-1))

    def _load(self, entries: dict[str, torch.Tensor]) -> None:
        """The arm, fingers and cube as in :class:`~physics.newton.worlds.NewtonWorlds`, and the grasp (the
        optional ``grasp`` key, default not held)."""
        super()._load(entries)
        self._grasp0.copy_(entries["grasp"])

    @property
    def state(self) -> TensorDict:
        state = super().state
        grasp = self._grasp0.clone()
        if self.num_worlds == 1:
            state["grasp"] = grasp[0]
        else:
            state["grasp"] = grasp
        return state

    def step(self, control: torch.Tensor) -> Step:
        """One control period with ``control`` ``(8,)`` or ``(K, 8)``; the result becomes the observed state."""
        result = super().step(control)
        self._grasp0.copy_(result.state["grasp"].reshape(self.num_worlds, GRASP_WIDTH))
        return result

    def clone(self, num_worlds: int = 1, randomisation: Randomisation | None = None, seed: int = 0) -> GripperWorlds:
        """A new set of worlds of the same scene (nominal parameters unless ``randomisation``)."""
        return GripperWorlds(num_worlds, self.scene, randomisation, seed, self.device, self.capture)
