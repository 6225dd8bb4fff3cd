"""K planning worlds of any URDF or MJCF model in one Newton model, behind the simulator contract of
:mod:`physics.protocol`: a user's robot as an MPPI model in one call.

Model (one world; the file's articulation, ``nq`` joint coordinates, ``nd`` joint velocities, B bodies, m
actuators; control period ``dt`` split into ``substeps`` steps of ``h = dt / substeps``)

* Dynamics: :class:`newton.solvers.SolverFeatherstone` (reduced coordinates: joint limits, gravity, penalty
  contact with Coulomb friction against the file's static shapes, e.g. a floor). It was chosen by measurement on
  this CPU: the MuJoCo solver needs ``mujoco_warp``, absent here, and a reduced-coordinate solver keeps a chain's
  joints exact where XPBD or the semi-implicit solver hold them by stiff constraints.
* Actuators (:class:`Actuator`, from the file where it says): input ``u_j`` of actuator j on its joint's degree
  of freedom, held over the control period and clipped to ``[lower_j, upper_j]``; the generalised force
  ``tau_j`` (clipped to ``+-force_limit_j``) is

      torque:    tau = gear u
      position:  tau = kp (u - q) - kv qd
      velocity:  tau = kv (u - qd)

  MJCF: the ``<actuator>`` block (``motor`` and ``general``, read as a torque ``gear u``; ``position``,
  ``velocity``; ``gear``, ``ctrlrange``, ``kp``, ``kv``, ``forcerange``; tendon, site and body transmissions are
  left out). URDF: every prismatic or revolute joint with a positive ``effort`` limit, a
  torque (force) actuator bounded by that effort. ``actuators=`` picks or overrides them by joint name.
* Contact groups (``(K, T, C)`` mean over the control period of the summed contact force magnitude on the named
  bodies' shapes, N): ``contact_groups={"feet": ("foot_1", "foot_2")}``, or a sequence of body names (one
  group each). The force of a contact is the elastic part of the penalty contact, ``k_e max(0, -d)`` at
  penetration ``-d`` with the pair's mean stiffness ``k_e``.

State (float32): ``q`` ``(nq,)`` and ``qd`` ``(nd,)`` (optional, zero if left out), Newton's generalised
coordinates (a free joint is position and quaternion x, y, z, w, then its twist). Rollouts and
:attr:`ModelWorlds.state` also report every body's ``body_pos`` ``(B, 3)``, ``body_quat`` ``(B, 4)`` (x, y, z, w)
and ``body_vel`` ``(B, 6)`` (Newton's body twist), by forward kinematics; ``body_names``, ``joint_names``,
:meth:`ModelWorlds.coordinates` and :meth:`ModelWorlds.velocities` name their rows. A reset copies the observed
values unchanged (exact).

Randomisation (:class:`physics.protocol.Randomisation`, per world): ``relative_uniform`` keys ``mass`` (every
body's mass and inertia, each drawn on its own) and ``friction`` (every shape's friction coefficient).

The whole rollout (observed state in, T control steps, record) is one Warp CPU graph, captured once per horizon
and replayed (``capture=True``); it removes the Python cost of the launches of every sub-step.

Quick start::

    import newton.examples
    from physics.newton.model import ModelWorlds
    sim = ModelWorlds(newton.examples.get_asset("cartpole.urdf"), 256, actuators=["slider_to_cart"], collide=False)
    sim.reset(TensorDict({"q": torch.tensor([0.0, 3.1, 0.0])}, ()))
    out = sim.rollout(controls)            # (256, T, 1) cart force [N] -> out.states["q"] (256, T, 3)
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import warp as wp
from tensordict import TensorDict

from physics.newton.kernels import contact_separation
from physics.protocol import ControlSpec, Randomisation, Rollout, Simulator, StateSpec, Step, check_finite
from physics.replay import scoped_capture

__all__ = ["Actuator", "ModelWorlds", "RANDOMISED"]

#: the parameters a :class:`~physics.protocol.Randomisation` of loaded worlds may name
RANDOMISED = ("mass", "friction")
MODES = {"torque": 0, "position": 1, "velocity": 2}
SUFFIXES = {".urdf": "urdf", ".xml": "mjcf", ".mjcf": "mjcf"}


@dataclass(frozen=True)
class Actuator:
    """One input: ``joint`` (by name) driven in ``mode`` (``"torque"``, ``"position"`` or ``"velocity"``, the
    laws of the module docstring) with ``gear``, gains ``kp``, ``kv``, input bounds ``lower <= u <= upper`` and
    a force limit; ``name`` (default the joint's) names the input in the control spec."""

    joint: str
    mode: str = "torque"
    gear: float = 1.0
    kp: float = 0.0
    kv: float = 0.0
    lower: float = -math.inf
    upper: float = math.inf
    force_limit: float = math.inf
    name: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"actuator {self.joint!r}: mode expected one of {list(MODES)}, got {self.mode!r}")
        if not self.lower <= self.upper:
            raise ValueError(f"actuator {self.joint!r}: expected lower <= upper, got {self.lower}, {self.upper}")
        if not self.force_limit > 0:
            raise ValueError(f"actuator {self.joint!r}: expected a force limit > 0, got {self.force_limit}")

    @property
    def label(self) -> str:
        """The input's name: ``name`` or the joint's."""
        return self.name or self.joint


# ---------------------------------------------------------------------------------------------------- kernels
@wp.kernel(enable_backward=False)
def _begin(
    q0: wp.array2d(dtype=wp.float32),
    qd0: wp.array2d(dtype=wp.float32),
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    contact_sum: wp.array2d(dtype=wp.float32),
):
    """Copy the observed state of world ``w`` into the working state; zero its contact accumulator."""
    w = wp.tid()
    nq = q0.shape[1]
    nd = qd0.shape[1]
    for i in range(nq):
        joint_q[w * nq + i] = q0[w, i]
    for i in range(nd):
        joint_qd[w * nd + i] = qd0[w, i]
    for g in range(contact_sum.shape[1]):
        contact_sum[w, g] = 0.0


@wp.kernel(enable_backward=False)
def _actuate(
    controls: wp.array3d(dtype=wp.float32),
    step: int,
    coordinate: wp.array(dtype=wp.int32),
    dof: wp.array(dtype=wp.int32),
    mode: wp.array(dtype=wp.int32),
    gear: wp.array(dtype=wp.float32),
    kp: wp.array(dtype=wp.float32),
    kv: wp.array(dtype=wp.float32),
    lower: wp.array(dtype=wp.float32),
    upper: wp.array(dtype=wp.float32),
    force_limit: wp.array(dtype=wp.float32),
    coordinates_per_world: int,
    dofs_per_world: int,
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    joint_f: wp.array(dtype=wp.float32),
):
    """Generalised force of actuator ``j`` of world ``w`` from its clipped input (laws of the module docstring)."""
    w, j = wp.tid()
    u = wp.clamp(controls[w, step, j], lower[j], upper[j])
    q = joint_q[w * coordinates_per_world + coordinate[j]]
    qd = joint_qd[w * dofs_per_world + dof[j]]
    force = gear[j] * u
    if mode[j] == 1:
        force = kp[j] * (u - q) - kv[j] * qd
    elif mode[j] == 2:
        force = kv[j] * (u - qd)
    joint_f[w * dofs_per_world + dof[j]] = wp.clamp(force, -force_limit[j], force_limit[j])


@wp.kernel(enable_backward=False)
def _accumulate_contacts(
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
    shape_body: wp.array(dtype=wp.int32),
    shape_world: wp.array(dtype=wp.int32),
    shape_ke: wp.array(dtype=wp.float32),
    shape_groups: wp.array(dtype=wp.int32),
    body_q: wp.array(dtype=wp.transform),
    weight: float,
    contact_sum: wp.array2d(dtype=wp.float32),
):
    """Add ``weight k_e max(0, -d_c)`` of contact c to every group whose bit is set in either shape's group mask
    (``d_c`` the signed separation of the two surfaces, ``k_e`` the mean of the shapes' stiffnesses)."""
    c = wp.tid()
    if c >= contact_count[0]:
        return
    a = shape0[c]
    b = shape1[c]
    if a < 0 or b < 0:
        return
    groups = shape_groups[a] | shape_groups[b]
    if groups == 0:
        return
    separation = contact_separation(
        c, shape_body[a], shape_body[b], body_q, point0, point1, offset0, offset1, margin0, margin1, normal
    )
    magnitude = 0.5 * (shape_ke[a] + shape_ke[b]) * wp.max(0.0, -separation)
    if magnitude <= 0.0:
        return
    world = shape_world[a]
    if world < 0:
        world = shape_world[b]
    for g in range(contact_sum.shape[1]):
        if (groups >> g) & 1 != 0:
            wp.atomic_add(contact_sum, world, g, weight * magnitude)


@wp.kernel(enable_backward=False)
def _record(
    step: int,
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    coordinates_per_world: int,
    dofs_per_world: int,
    bodies_per_world: int,
    contact_sum: wp.array2d(dtype=wp.float32),
    record: wp.array3d(dtype=wp.float32),
    forces: wp.array3d(dtype=wp.float32),
):
    """``record[w, step] = q | qd | body positions (3 B) | body quaternions (4 B) | body twists (6 B)``, the
    period's contact-group forces into ``forces[w, step]``; zero the accumulator."""
    w = wp.tid()
    nq = coordinates_per_world
    nd = dofs_per_world
    nb = bodies_per_world
    for i in range(nq):
        record[w, step, i] = joint_q[w * nq + i]
    for i in range(nd):
        record[w, step, nq + i] = joint_qd[w * nd + i]
    column = nq + nd
    for b in range(nb):
        pose = body_q[w * nb + b]
        twist = body_qd[w * nb + b]
        p = wp.transform_get_translation(pose)
        r = wp.transform_get_rotation(pose)
        for k in range(3):
            record[w, step, column + 3 * b + k] = p[k]
        for k in range(4):
            record[w, step, column + 3 * nb + 4 * b + k] = r[k]
        for k in range(6):
            record[w, step, column + 7 * nb + 6 * b + k] = twist[k]
    for g in range(contact_sum.shape[1]):
        forces[w, step, g] = contact_sum[w, g]
        contact_sum[w, g] = 0.0


# ---------------------------------------------------------------------------------------------------- the file
def _checked_path(path: str | Path) -> tuple[Path, str]:
    """The model file and its format (``"urdf"`` or ``"mjcf"``), or a ``ValueError`` naming the path and why."""
    if not isinstance(path, str | Path):
        raise ValueError(f"path: expected a URDF or MJCF file path, got {type(path).__name__}")
    path = Path(path)
    if not path.exists():
        raise ValueError(f"model {path}: no such file")
    if not path.is_file():
        raise ValueError(f"model {path}: not a file")
    kind = SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise ValueError(f"model {path}: expected a URDF (.urdf) or MJCF (.xml, .mjcf) file, got {path.suffix!r}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"model {path}: cannot be read ({error})") from error
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as error:
        raise ValueError(f"model {path}: not valid XML ({error})") from error
    expected = {"urdf": "robot", "mjcf": "mujoco"}[kind]
    if root.tag != expected:
        raise ValueError(f"model {path}: expected a <{expected}> root element for {kind.upper()}, got <{root.tag}>")
    return path, kind


def _floats(text: str | None, count: int) -> tuple[float, ...] | None:
    if text is None:
        return None
    values = tuple(float(v) for v in text.split())
    return values if len(values) == count else None


def _file_actuators(path: Path, kind: str, movable: dict[str, tuple[float, float, float]]) -> list[Actuator]:
    """The actuators the file declares (module docstring); ``movable`` maps each one-DOF joint name to its
    ``(effort, lower, upper)`` as Newton parsed them."""
    root = ElementTree.parse(path).getroot()
    if kind == "urdf":
        actuators = []
        for joint in root.iter("joint"):
            name, limit = joint.get("name"), joint.find("limit")
            if name not in movable or limit is None or not float(limit.get("effort", 0.0)) > 0:
                continue
            effort = float(limit.get("effort"))
            actuators.append(Actuator(name, "torque", lower=-effort, upper=effort, force_limit=effort))
        return actuators
    actuators = []
    block = root.find("actuator")
    for element in [] if block is None else list(block):
        joint = element.get("joint")
        if joint is None or element.tag not in ("motor", "position", "velocity", "general"):
            continue  # tendon, site and body transmissions are not joint inputs
        ctrl = _floats(element.get("ctrlrange"), 2) if element.get("ctrllimited", "true") != "false" else None
        force = _floats(element.get("forcerange"), 2) if element.get("forcelimited", "true") != "false" else None
        gear = float(element.get("gear", "1").split()[0])
        mode, kp, kv = "torque", 0.0, 0.0
        if element.tag == "position":
            mode, kp, kv = "position", float(element.get("kp", 1.0)), float(element.get("kv", 0.0))
        elif element.tag == "velocity":
            mode, kv = "velocity", float(element.get("kv", 1.0))
        lower, upper = ctrl if ctrl is not None else (-math.inf, math.inf)
        limit = max(abs(force[0]), abs(force[1])) if force is not None else math.inf
        actuators.append(Actuator(joint, mode, gear, kp, kv, lower, upper, limit or math.inf, element.get("name")))
    return actuators


def _short(label: str) -> str:
    return label.split("/")[-1]


class ModelWorlds(Simulator):
    """``num_worlds`` copies of the model at ``path`` (URDF or MJCF) in one Newton model (contract of
    :mod:`physics.protocol`; model in the module docstring).

    Parameters
    ----------
    path : the model file; a missing, unreadable or unparsable file, or one without an actuated joint, raises
        ``ValueError`` naming the path and the reason.
    num_worlds : K.
    actuators : the inputs: ``None`` the file's (module docstring); else joint names (their file actuator, or a
        torque input bounded by the joint's effort) or :class:`Actuator` objects.
    contact_groups : ``{group: body names}`` or body names (a group each); unknown names raise with the known.
    dt, substeps : control period [s] and Featherstone steps per period.
    floating : the root joint of a URDF (``None``: the file's; MJCF keeps its own).
    ground : add a ground plane (z = 0) to every world.
    ignore : MJCF element names to leave out (e.g. a file's own ``"floor"`` where ``ground`` replaces it).
    collide : run collision detection (``False`` for a model whose shapes never touch, e.g. a cart-pole).
    armature, body_armature : added to every joint DOF's armature and to every body's rotational inertia
        (``+ a I``) [kg m^2]: they regularise light links (Newton's own URDF example adds 0.01 to the 1e-3 kg m^2
        legs of ``quadruped.urdf``, as ``quadruped-standup`` does).
    tile_gemm : Featherstone's mass matrix by Warp's tile matrix products (one kernel compiled per articulation
        size): at K = 128 quadrupeds (18 DOF each) a 5 ms step took 11 ms with it, 91 ms without (83 ms of them
        the naive dense product), on this CPU.
    randomisation, seed : per-world masses and frictions (``RANDOMISED``).
    device, capture : Warp device; replay each horizon as a CPU graph.
    """

    def __init__(
        self,
        path: str | Path,
        num_worlds: int = 1,
        *,
        actuators: Sequence[str | Actuator] | None = None,
        contact_groups: Mapping[str, Sequence[str]] | Sequence[str] = (),
        dt: float = 0.02,
        substeps: int = 4,
        floating: bool | None = None,
        ground: bool = False,
        ignore: Sequence[str] = (),
        collide: bool = True,
        armature: float = 0.0,
        body_armature: float = 0.0,
        tile_gemm: bool = False,
        randomisation: Randomisation | None = None,
        seed: int = 0,
        device: str = "cpu",
        capture: bool = True,
    ) -> None:
        import newton

        from physics.newton.compile import compile_forward_only

        compile_forward_only()
        path, kind = _checked_path(path)
        if isinstance(num_worlds, bool) or not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds: expected a positive int, got {num_worlds!r}")
        if not (isinstance(dt, int | float) and dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt: expected a control period > 0 [s], got {dt!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps: expected an int >= 1, got {substeps!r}")
        self._arguments = dict(
            actuators=actuators,
            contact_groups=contact_groups,
            dt=dt,
            substeps=substeps,
            floating=floating,
            ground=ground,
            ignore=tuple(ignore),
            collide=collide,
            armature=armature,
            body_armature=body_armature,
            tile_gemm=tile_gemm,
            device=device,
            capture=capture,
        )
        self.path, self.kind = path, kind
        self.num_worlds, self.dt, self.substeps = num_worlds, float(dt), substeps
        self.device, self.capture, self.randomisation, self.seed = device, capture, randomisation, seed
        k = num_worlds

        robot = newton.ModelBuilder()
        options = dict(enable_self_collisions=False, collapse_fixed_joints=True)
        try:
            if kind == "urdf":
                robot.add_urdf(str(path), floating=floating, **options)
            else:
                robot.add_mjcf(str(path), ignore_names=tuple(ignore), **options)
        except Exception as error:  # the importers raise many kinds; the user needs the file and the reason
            raise ValueError(f"model {path}: Newton could not load it ({type(error).__name__}: {error})") from error
        if robot.body_count == 0:
            raise ValueError(f"model {path}: no bodies")
        for name, value in (("armature", armature), ("body_armature", body_armature)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0 [kg m^2], got {value!r}")
        if armature > 0:
            robot.joint_armature = [a + float(armature) for a in robot.joint_armature]
        if body_armature > 0:
            extra = body_armature * np.eye(3, dtype=np.float32)
            robot.body_inertia = [wp.mat33(np.reshape(i, (3, 3)) + extra) for i in robot.body_inertia]
        if ground:
            robot.add_ground_plane()
        self.body_names = tuple(_short(label) for label in robot.body_label)
        self.joint_names = tuple(_short(label) for label in robot.joint_label)
        self.coordinates_per_world, self.dofs_per_world = robot.joint_coord_count, robot.joint_dof_count
        self.bodies_per_world, self.shapes_per_world = robot.body_count, robot.shape_count
        self._q_start = list(robot.joint_q_start) + [robot.joint_coord_count]
        self._qd_start = list(robot.joint_qd_start) + [robot.joint_dof_count]
        one_dof = {  # name -> (effort, lower, upper) of the joints with one coordinate and one velocity
            name: (robot.joint_effort_limit[self._qd_start[j]], robot.joint_limit_lower[self._qd_start[j]],
                   robot.joint_limit_upper[self._qd_start[j]])
            for j, name in enumerate(self.joint_names)
            if self._q_start[j + 1] - self._q_start[j] == 1 and self._qd_start[j + 1] - self._qd_start[j] == 1
        }  # fmt: skip
        self.actuators = self._resolve_actuators(actuators, _file_actuators(path, kind, one_dof), one_dof)
        self.contact_groups, masks = self._resolve_groups(contact_groups, robot)

        builder = newton.ModelBuilder()
        builder.replicate(robot, k)
        self.model = builder.finalize(device=device)
        self.parameters = self._randomise(randomisation, seed)
        self.solver = newton.solvers.SolverFeatherstone(self.model, use_tile_gemm=bool(tile_gemm))
        self.states = [self.model.state(), self.model.state()]
        self._observed_state = self.model.state()
        self._control = self.model.control()
        self.pipeline = self.contacts = None
        if collide and self.model.shape_count:
            self.pipeline = newton.CollisionPipeline(self.model)
            self.contacts = self.pipeline.contacts()
        self._shape_groups = wp.array(np.tile(masks, k), dtype=wp.int32, device=device)

        joints = [self.joint_names.index(a.joint) for a in self.actuators]
        array = lambda values, dtype=wp.float32: wp.array(np.asarray(values), dtype=dtype, device=device)  # noqa: E731
        self._coordinate = array([self._q_start[j] for j in joints], wp.int32)
        self._dof = array([self._qd_start[j] for j in joints], wp.int32)
        self._mode = array([MODES[a.mode] for a in self.actuators], wp.int32)
        self._gear, self._kp, self._kv = (array([getattr(a, n) for a in self.actuators]) for n in ("gear", "kp", "kv"))
        big = np.finfo(np.float32).max
        self._lower = array([max(a.lower, -big) for a in self.actuators])
        self._upper = array([min(a.upper, big) for a in self.actuators])
        self._force_limit = array([min(a.force_limit, big) for a in self.actuators])
        self.control_spec = ControlSpec(
            tuple(a.label for a in self.actuators),
            tuple(a.lower for a in self.actuators),
            tuple(a.upper for a in self.actuators),
        )
        nq, nd, nb = self.coordinates_per_world, self.dofs_per_world, self.bodies_per_world
        self.state_spec = StateSpec((("q", (nq,)), ("qd", (nd,))), optional=frozenset({"qd"}), dtype=torch.float32)
        self._layout = [("q", (nq,)), ("qd", (nd,)), ("body_pos", (nb, 3)), ("body_quat", (nb, 4)),
                        ("body_vel", (nb, 6))]  # fmt: skip
        self.record_width = nq + nd + 13 * nb

        # the observed state (reset target), apart from the working state: rollouts never write it
        self._q0 = torch.tensor(robot.joint_q, dtype=torch.float32).expand(k, nq).contiguous()
        self._qd0 = torch.zeros(k, nd)
        self._q0_wp, self._qd0_wp = wp.from_torch(self._q0), wp.from_torch(self._qd0)
        self._contact_sum = wp.zeros((k, max(1, len(self.contact_groups))), dtype=wp.float32, device=device)
        self._buffers: dict[int, tuple] = {}  # horizon -> (controls, record, forces, graph)

    # ------------------------------------------------------------------ names
    def _resolve_actuators(self, chosen, declared: list[Actuator], one_dof: dict) -> tuple[Actuator, ...]:
        if chosen is None:
            actuators = declared
        else:
            if isinstance(chosen, str) or not isinstance(chosen, Sequence):
                raise ValueError(f"actuators: expected joint names or Actuator objects, got {chosen!r}")
            by_joint = {a.joint: a for a in declared}
            actuators = []
            for item in chosen:
                if isinstance(item, Actuator):
                    actuators.append(item)
                elif isinstance(item, str):
                    effort = one_dof.get(item, (math.inf,))[0]
                    actuators.append(by_joint.get(item, Actuator(item, "torque", lower=-effort, upper=effort,
                                                                 force_limit=effort)))  # fmt: skip
                else:
                    raise ValueError(f"actuators: expected joint names or Actuator objects, got {item!r}")
        if not actuators:
            movable = sorted(one_dof) or "none"
            raise ValueError(f"model {self.path}: no actuated joint (no <actuator> on a joint, no joint with a "
                             f"positive effort limit; one-DOF joints: {movable}); name them in actuators=")  # fmt: skip
        unknown = [a.joint for a in actuators if a.joint not in one_dof]
        if unknown:
            raise ValueError(f"actuators: joints {unknown} are not one-DOF joints of {self.path.name}; "
                             f"known: {sorted(one_dof)}")  # fmt: skip
        labels = [a.label for a in actuators]
        if len(set(labels)) != len(labels):
            raise ValueError(f"actuators: expected distinct names, got {labels}")
        return tuple(replace(a) for a in actuators)

    def _resolve_groups(self, groups, robot) -> tuple[tuple[str, ...], np.ndarray]:
        if isinstance(groups, Mapping):
            table = {str(name): tuple(bodies) for name, bodies in groups.items()}
        elif isinstance(groups, Sequence) and not isinstance(groups, str):
            table = {str(body): (str(body),) for body in groups}
        else:
            raise ValueError(f"contact_groups: expected {{group: body names}} or body names, got {groups!r}")
        if len(table) > 31:
            raise ValueError(f"contact_groups: expected at most 31 groups, got {len(table)}")
        unknown = sorted({body for bodies in table.values() for body in bodies if body not in self.body_names})
        if unknown:
            raise ValueError(
                f"contact_groups: bodies {unknown} not in {self.path.name}; known: {list(self.body_names)}"
            )
        masks = np.zeros(robot.shape_count, dtype=np.int32)
        for g, bodies in enumerate(table.values()):
            indices = {self.body_names.index(body) for body in bodies}
            for s in range(robot.shape_count):
                if robot.shape_body[s] in indices:
                    masks[s] |= 1 << g
        return tuple(table), masks

    def body_index(self, name: str) -> int:
        """Row of body ``name`` in ``body_pos``, ``body_quat``, ``body_vel``; unknown names raise with the known."""
        if name not in self.body_names:
            raise ValueError(f"body {name!r} not in {self.path.name}; known: {list(self.body_names)}")
        return self.body_names.index(name)

    def _joint(self, name: str) -> int:
        if name not in self.joint_names:
            raise ValueError(f"joint {name!r} not in {self.path.name}; known: {list(self.joint_names)}")
        return self.joint_names.index(name)

    def coordinates(self, name: str) -> slice:
        """Columns of joint ``name`` in ``q`` (one for a hinge or slider, seven for a free joint)."""
        j = self._joint(name)
        return slice(self._q_start[j], self._q_start[j + 1])

    def velocities(self, name: str) -> slice:
        """Columns of joint ``name`` in ``qd``."""
        j = self._joint(name)
        return slice(self._qd_start[j], self._qd_start[j + 1])

    # ------------------------------------------------------------------ parameters
    def _randomise(self, randomisation: Randomisation | None, seed: int) -> dict[str, torch.Tensor]:
        """Draw and write per-world masses ``(K, B)`` [kg] and frictions ``(K, S)``; returns them."""
        k, to_torch = self.num_worlds, wp.to_torch
        mass = to_torch(self.model.body_mass).view(k, self.bodies_per_world)
        mu = to_torch(self.model.shape_material_mu).view(k, self.shapes_per_world)
        if randomisation is not None:
            unknown = sorted(set(randomisation.relative_uniform) - set(RANDOMISED))
            if unknown or randomisation.additive_gaussian:
                raise ValueError(f"randomisation: expected relative_uniform keys among {RANDOMISED} and no "
                                 f"additive_gaussian, got {sorted(randomisation.relative_uniform)} and "
                                 f"{sorted(randomisation.additive_gaussian)}")  # fmt: skip
            generator = torch.Generator().manual_seed(seed)
            for name, spread in randomisation.relative_uniform.items():
                if not 0 <= spread < 1:
                    raise ValueError(f"randomisation.relative_uniform[{name!r}]: expected 0 <= a < 1, got {spread}")
                target = mass if name == "mass" else mu
                factor = 1 + spread * (2 * torch.rand(target.shape, generator=generator) - 1)
                if name == "mass":
                    self._scale_masses(factor)
                else:
                    mu.mul_(factor)
        return {"mass": mass.clone(), "friction": mu.clone()}

    def _scale_masses(self, factor: torch.Tensor) -> None:
        """Multiply every body's mass and inertia by ``factor`` ``(K, B)`` (a uniform density change)."""
        to_torch, flat = wp.to_torch, factor.reshape(-1).float()
        mass, inverse = to_torch(self.model.body_mass), to_torch(self.model.body_inv_mass)
        inertia = to_torch(self.model.body_inertia).view(-1, 3, 3)
        inverse_inertia = to_torch(self.model.body_inv_inertia).view(-1, 3, 3)
        mass.mul_(flat)
        inverse.div_(flat)
        inertia.mul_(flat[:, None, None])
        inverse_inertia.div_(flat[:, None, None])

    # ------------------------------------------------------------------ state
    def _split(self, record: torch.Tensor, batch: tuple[int, ...]) -> TensorDict:
        entries, column = {}, 0
        for name, shape in self._layout:
            width = int(np.prod(shape))
            entries[name] = record[..., column : column + width].unflatten(-1, shape)
            column += width
        return TensorDict(entries, batch_size=batch)

    def reset(self, state: TensorDict) -> None:
        """Set every world to ``state`` (batch ``()`` or ``(K,)``; ``q``, optional ``qd``; extra keys ignored)."""
        entries = self.state_spec.validate(state, self.num_worlds)
        for name, value in entries.items():
            check_finite(f"state[{name!r}]", value)
        self._q0.copy_(entries["q"])
        self._qd0.copy_(entries["qd"])

    @property
    def state(self) -> TensorDict:
        """The observed state (copies; batch ``()`` for one world, ``(K,)`` otherwise) with the bodies' poses and
        twists by forward kinematics."""
        import newton

        observed, to_torch = self._observed_state, wp.to_torch
        to_torch(observed.joint_q).view(self.num_worlds, -1).copy_(self._q0)
        to_torch(observed.joint_qd).view(self.num_worlds, -1).copy_(self._qd0)
        newton.eval_fk(self.model, observed.joint_q, observed.joint_qd, observed)
        nb = self.bodies_per_world
        pose = to_torch(observed.body_q).view(self.num_worlds, nb, 7)
        state = TensorDict(
            {
                "q": self._q0.clone(),
                "qd": self._qd0.clone(),
                "body_pos": pose[..., :3].clone(),
                "body_quat": pose[..., 3:].clone(),
                "body_vel": to_torch(observed.body_qd).view(self.num_worlds, nb, 6).clone(),
            },
            batch_size=(self.num_worlds,),
        )
        return state[0] if self.num_worlds == 1 else state

    # ------------------------------------------------------------------ simulation
    def _simulate(self, controls, record, forces, horizon: int) -> None:
        """Launch the whole rollout of ``horizon`` control steps (captured or not)."""
        import newton

        k, m, device = self.num_worlds, len(self.actuators), self.device
        nq, nd = self.coordinates_per_world, self.dofs_per_world
        working = self.states[0]
        wp.launch(_begin, dim=k, inputs=[self._q0_wp, self._qd0_wp, working.joint_q, working.joint_qd,
                                         self._contact_sum], device=device)  # fmt: skip
        newton.eval_fk(self.model, working.joint_q, working.joint_qd, working)
        h, weight = self.dt / self.substeps, 1.0 / self.substeps
        for t in range(horizon):
            for _ in range(self.substeps):
                current, following = self.states
                wp.launch(
                    _actuate,
                    dim=(k, m),
                    inputs=[controls, t, self._coordinate, self._dof, self._mode, self._gear, self._kp, self._kv,
                            self._lower, self._upper, self._force_limit, nq, nd, current.joint_q, current.joint_qd,
                            self._control.joint_f],
                    device=device,
                )  # fmt: skip
                if self.pipeline is not None:
                    self.pipeline.collide(current, self.contacts)
                    contacts, model = self.contacts, self.model
                    wp.launch(
                        _accumulate_contacts,
                        dim=contacts.rigid_contact_max,
                        inputs=[contacts.rigid_contact_count, contacts.rigid_contact_shape0,
                                contacts.rigid_contact_shape1, contacts.rigid_contact_point0,
                                contacts.rigid_contact_point1, contacts.rigid_contact_offset0,
                                contacts.rigid_contact_offset1, contacts.rigid_contact_margin0,
                                contacts.rigid_contact_margin1, contacts.rigid_contact_normal, model.shape_body,
                                model.shape_world, model.shape_material_ke, self._shape_groups, current.body_q,
                                weight, self._contact_sum],
                        device=device,
                    )  # fmt: skip
                self.solver.step(current, following, self._control, self.contacts, h)
                self.states = [following, current]
            final = self.states[0]
            wp.launch(
                _record,
                dim=k,
                inputs=[t, final.joint_q, final.joint_qd, final.body_q, final.body_qd, nq, nd,
                        self.bodies_per_world, self._contact_sum, record, forces],
                device=device,
            )  # fmt: skip

    def _buffers_for(self, horizon: int):
        if horizon not in self._buffers:
            k = self.num_worlds
            controls = wp.zeros((k, horizon, len(self.actuators)), dtype=wp.float32, device=self.device)
            record = wp.zeros((k, horizon, self.record_width), dtype=wp.float32, device=self.device)
            forces = wp.zeros((k, horizon, self._contact_sum.shape[1]), dtype=wp.float32, device=self.device)
            graph = None
            if self.capture:
                self._simulate(controls, record, forces, horizon)  # loads every module (none may compile in a capture)
                with scoped_capture(self.device) as capture:
                    self._simulate(controls, record, forces, horizon)
                graph = capture.graph
            self._buffers[horizon] = (controls, record, forces, graph)
        return self._buffers[horizon]

    def _run(self, controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Simulate ``controls`` ``(K, T, m)`` from the observed state; the record ``(K, T, D)`` and contact forces
        ``(K, T, C)`` as torch views of the graph's buffers (overwritten by the next run)."""
        buffer, record, forces, graph = self._buffers_for(controls.shape[1])
        wp.to_torch(buffer).copy_(controls.detach())
        if graph is not None:
            wp.capture_launch(graph)
        else:
            self._simulate(buffer, record, forces, controls.shape[1])
        forces = wp.to_torch(forces)
        return wp.to_torch(record), forces[..., : len(self.contact_groups)]

    def rollout(self, controls: torch.Tensor) -> Rollout:
        """Inputs ``controls`` ``(K, T, m)`` from the observed state, which is left unchanged. States ``(K, T)``,
        contact forces ``(K, T, C)``."""
        record, forces = self._run(self.check_controls(controls))
        return Rollout(self._split(record.clone(), tuple(record.shape[:2])), forces.clone())

    def step(self, control: torch.Tensor) -> Step:
        """One control period with ``control`` ``(m,)`` (one world) or ``(K, m)``; the result becomes the
        observed state."""
        record, forces = self._run(self.check_control(control)[:, None])
        state = self._split(record[:, 0].clone(), (self.num_worlds,))
        self._q0.copy_(state["q"])
        self._qd0.copy_(state["qd"])
        forces = forces[:, 0].clone()
        return Step(state[0], forces[0]) if self.num_worlds == 1 else Step(state, forces)

    def clone(self, num_worlds: int = 1, randomisation: Randomisation | None = None, seed: int = 0) -> ModelWorlds:
        """New worlds of the same model and settings (nominal parameters unless ``randomisation``)."""
        return ModelWorlds(self.path, num_worlds, randomisation=randomisation, seed=seed, **self._arguments)
