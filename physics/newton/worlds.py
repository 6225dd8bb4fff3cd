"""K batched Newton 3-D worlds of a robot arm (kinematic, joint-velocity commanded) among primitive objects, behind
the simulator contract of :mod:`physics.protocol`: the MPPI model of the arm experiments of C. Pezzato's thesis
(ch. 6; Pezzato, Salmi, Trevisan et al., "Sampling-based model predictive control leveraging parallelizable
physics simulations", RA-L 2023), where IsaacGym played this role.

Model (one world; n robot joints, control period ``dt`` split into ``substeps`` steps of ``h = dt / substeps``)

* Robot: the URDF's chain, commanded as the real Panda's joint-velocity interface. The commanded velocity is
  tracked exactly, ``qd = clip(u, +-qd_max)``, ``q <- clip(q + h qd, q_min, q_max)`` (a stiff velocity servo
  and a robot much heavier than the objects it touches), and the links are placed by Newton's forward kinematics
  (:func:`newton.eval_fk` on an articulation of the URDF) as **kinematic** bodies carrying the URDF's collision
  shapes (only the links named in :attr:`Robot.colliding_links`). Kinematic links push objects with infinite
  inertia and no link dynamics are integrated (cheaper on the CPU than XPBD on 7 jointed dynamic links: about
  9 ms per 1 ms step at K = 200 for the dynamic Panda, a measurement not repeated in this repo's benchmark).
* Free object (optional): a rigid box, cylinder or sphere on the table, simulated by Newton's
  :class:`newton.solvers.SolverXPBD` (position-based rigid bodies with Coulomb friction, the friction
  coefficient of a contact the mean of its two shapes').
* Table and obstacles: static shapes; the table collides as its top face (a finite plane of its extent) unless
  :attr:`Scene.table_as_plane` is off.

Every control step ``t``: ``substeps`` times (integrate the joints, forward kinematics, place the links, detect
contacts with :class:`newton.CollisionPipeline`, one XPBD step with its contact-force observable, accumulate the
contact groups); then record the state. The whole rollout, from copying the observed state in to the last record,
is one Warp CPU graph (:class:`warp.ScopedCapture`), captured once per horizon T and replayed: on the CPU it
removes the Python cost of about 20 launches per sub-step (20x faster at K = 50).

Contact groups (``(K, T, C)`` mean force magnitude over the control period, N): ``"robot"`` (robot links against
anything), ``"object"`` (object against robot or obstacles, not the table), ``"obstacles"`` (obstacles against
robot or object); only those the scene has. The force of a contact is XPBD's contact-force observable; a
contact between two shapes the solver does not move (kinematic links against static obstacles or the table) gets
the force of a penalty contact of stiffness :attr:`Scene.contact_stiffness`, ``k max(0, -d)`` at penetration
``-d``, so a link entering an obstacle is seen as a force that grows with the penetration.

State (float32; n robot joints): ``q`` ``(n,)``, ``qd`` ``(n,)`` (optional), and with an object
``object_pos`` ``(3,)``, ``object_quat`` ``(4,)`` (x, y, z, w), ``object_vel`` ``(6,)`` (linear, angular; optional).
Rollouts and :attr:`NewtonWorlds.state` also report ``ee_pos`` ``(3,)`` and ``ee_quat`` ``(4,)``, the
end-effector point and the orientation of its link. A reset copies the observed values unchanged (exact).

Randomisation (:class:`physics.protocol.Randomisation`, per world): ``relative_uniform`` keys
``object_mass``, ``object_friction``, ``table_friction``; ``additive_gaussian`` key ``object_size`` (m, on each
half extent / radius, clamped to >= 5 mm). The thesis randomises mass and friction +-30 % (table friction +-90 %
in the arm push) and sizes by 1-5 mm.

Quick start::

    from physics.newton import NewtonWorlds, Scene, Robot, FreeObject, Box
    sim = NewtonWorlds(100, Scene(Robot(), table=Box((0.5, 0, -0.02), (0.5, 0.5, 0.02)), obj=FreeObject()))
    sim.reset(state)                      # TensorDict q (7,), object_pos (3,), object_quat (4,)
    out = sim.rollout(controls)           # controls (100, T, 7) joint velocities [rad/s]
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from physics.newton import kernels
from physics.newton.scene import (  # noqa: F401  (re-exported: the scene is described here for the users)
    ASSETS,
    CONTACT_PAIRS,
    GROUP_PAIRS,
    KIND_NAMES,
    KIND_OBJECT,
    KIND_OBSTACLE,
    KIND_ROBOT,
    KIND_TABLE,
    PANDA_STICK_URDF,
    RANDOMISED,
    READY,
    Box,
    FreeObject,
    Robot,
    Scene,
    Sphere,
    contact_capacity,
    shape_pairs,
)
from physics.protocol import ControlSpec, Randomisation, Rollout, Simulator, StateSpec, Step, check_finite
from physics.replay import scoped_capture


def _yaw_quat(yaw: float):
    import warp as wp

    return wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), float(yaw))


def _link_name(label: str) -> str:
    return label.split("/")[-1]


class NewtonWorlds(Simulator):
    """``num_worlds`` copies of ``scene`` in one Newton model (contract of :mod:`physics.protocol`; model in the
    module docstring). ``capture`` replays each horizon's rollout as a CPU graph; ``randomisation`` draws per-world
    parameters with ``seed``; ``part = (first, total)`` makes these the worlds ``first .. first + num_worlds - 1``
    of a set of ``total`` (their randomised parameters are that set's: one thread's chunk, :meth:`threaded`)."""

    @classmethod
    def threaded(
        cls, num_worlds: int, scene: Scene, randomisation: Randomisation | None = None, seed: int = 0,
        device: str = "cpu", capture: bool = True, threads: int = 1,
    ) -> Simulator:  # fmt: skip
        """The same ``num_worlds`` worlds as ``cls(num_worlds, scene, ...)``, stepped as ``threads`` contiguous
        chunks on as many CPU threads (:class:`physics.newton.split.SplitWorlds`; one model per chunk, each
        world's result bit-identical to the one-model run); ``threads = 1`` is the one model itself."""
        from physics.newton.split import split

        if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= num_worlds:
            raise ValueError(f"threads: expected an int in [1, num_worlds = {num_worlds}], got {threads!r}")
        if threads == 1:
            return cls(num_worlds, scene, randomisation, seed, device, capture)
        return split(cls, num_worlds, scene, randomisation, seed, device, capture, threads)

    def __init__(
        self,
        num_worlds: int,
        scene: Scene,
        randomisation: Randomisation | None = None,
        seed: int = 0,
        device: str = "cpu",
        capture: bool = True,
        *,
        part: tuple[int, int] | None = None,
    ) -> None:
        import newton
        import warp as wp

        from physics.newton.compile import compile_forward_only

        compile_forward_only()
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds: expected a positive int, got {num_worlds!r}")
        first, total = part if part is not None else (0, num_worlds)
        if not 0 <= first <= total - num_worlds:
            raise ValueError(f"part: expected (first, total) with first + num_worlds <= total, got {part!r}")
        self.part = (first, total)
        if not isinstance(scene, Scene):
            raise ValueError(f"scene: expected a physics.newton.Scene, got {type(scene).__name__}")
        self._wp, self._newton = wp, newton
        self.num_worlds, self.scene, self.device, self.dt = num_worlds, scene, device, scene.dt
        self.randomisation, self.seed, self.capture = randomisation, seed, capture
        self.control_law = None  # set_control_law
        k = num_worlds

        # kinematic model: the URDF's articulation, only for forward kinematics (no solver steps it)
        arm = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        arm.add_urdf(
            str(scene.robot.urdf),
            xform=wp.transform(scene.robot.base, wp.quat_identity()),
            floating=False,
            collapse_fixed_joints=True,
            enable_self_collisions=False,
        )
        self.joint_count = n = arm.joint_dof_count
        if arm.joint_coord_count != n:
            raise ValueError("robot.urdf: expected revolute / prismatic joints only (one coordinate per DOF)")
        labels = [_link_name(label) for label in arm.body_label]
        missing = [name for name in (*scene.robot.colliding_links, scene.robot.end_effector) if name not in labels]
        if missing:
            raise ValueError(f"robot: links {missing} not in the URDF's merged links {labels}")
        kinematic = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        kinematic.replicate(arm, k)
        self.kinematic_model = kinematic.finalize(device=device)
        self.kinematic_state = self.kinematic_model.state()

        # contact scene: kinematic link bodies + object + static table and obstacles, replicated K times
        world = newton.ModelBuilder(gravity=(0.0, 0.0, -scene.gravity))
        world.rigid_gap = scene.contact_gap
        # a body without a joint is still integrated by XPBD; a free joint only adds constraint work
        add_body = world.add_body if scene.body_joints else world.add_link
        shape_kind: list[int] = []
        link_pairs = []
        # positive groups collide only with themselves and negative groups: links (one group each) do not touch
        # each other or the static shapes' broad phase pairs among themselves
        for link in scene.robot.colliding_links:
            b = labels.index(link)
            body = add_body(com=arm.body_com[b], mass=0.0, is_kinematic=True, label=f"robot_{link}", lock_inertia=True)
            config = newton.ModelBuilder.ShapeConfig(collision_group=10 + b, mu=scene.robot.friction, density=0.0)
            for s in range(arm.shape_count):
                if arm.shape_body[s] == b:
                    world.add_shape(
                        body=body,
                        type=arm.shape_type[s],
                        xform=arm.shape_transform[s],
                        scale=arm.shape_scale[s],
                        cfg=config,
                    )
                    shape_kind.append(KIND_ROBOT)
            link_pairs.append((b, body))
        self.object_body = -1
        self.object_shape = -1
        if scene.obj is not None:
            obj = scene.obj
            z = obj.half_height + (scene.table.position[2] + scene.table.half_extents[2] if scene.table else 0.0)
            self.object_body = add_body(
                xform=wp.transform((0.5, 0.0, z), wp.quat_identity()), label="object", lock_inertia=False
            )
            config = newton.ModelBuilder.ShapeConfig(collision_group=-1, mu=obj.friction, density=1.0)
            if obj.shape == "box":
                self.object_shape = world.add_shape_box(
                    self.object_body, hx=obj.size[0], hy=obj.size[1], hz=obj.size[2], cfg=config
                )
            elif obj.shape == "cylinder":
                self.object_shape = world.add_shape_cylinder(
                    self.object_body, radius=obj.size[0], half_height=obj.size[1], cfg=config
                )
            else:
                self.object_shape = world.add_shape_sphere(self.object_body, radius=obj.size[0], cfg=config)
            shape_kind.append(KIND_OBJECT)
        self.table_shape = -1
        if scene.table is not None:
            table = scene.table
            config = newton.ModelBuilder.ShapeConfig(collision_group=-2, mu=table.friction)
            # by default the table collides as its top face, a finite plane of its extent: what objects rest on and
            # links reach from above; a plane-box contact is an analytic primitive where box-box needs GJK/MPR
            # (the same cube poses at the fine-step limit, benchmarks/newton_accuracy.py)
            top = (table.position[0], table.position[1], table.position[2] + table.half_extents[2])
            if scene.table_as_plane:
                self.table_shape = world.add_shape_plane(
                    xform=wp.transform(top, _yaw_quat(table.yaw)),
                    width=2 * table.half_extents[0],
                    length=2 * table.half_extents[1],
                    cfg=config,
                )
            else:
                self.table_shape = world.add_shape_box(
                    -1,
                    xform=wp.transform(table.position, _yaw_quat(table.yaw)),
                    hx=table.half_extents[0],
                    hy=table.half_extents[1],
                    hz=table.half_extents[2],
                    cfg=config,
                )
            shape_kind.append(KIND_TABLE)
        self.obstacle_shapes: list[int] = []
        for obstacle in scene.obstacles:
            config = newton.ModelBuilder.ShapeConfig(collision_group=-3, mu=obstacle.friction)
            if isinstance(obstacle, Box):
                shape = world.add_shape_box(
                    -1,
                    xform=wp.transform(obstacle.position, _yaw_quat(obstacle.yaw)),
                    hx=obstacle.half_extents[0],
                    hy=obstacle.half_extents[1],
                    hz=obstacle.half_extents[2],
                    cfg=config,
                )
            else:
                shape = world.add_shape_sphere(
                    -1, xform=wp.transform(obstacle.position, wp.quat_identity()), radius=obstacle.radius, cfg=config
                )
            self.obstacle_shapes.append(shape)
            shape_kind.append(KIND_OBSTACLE)
        self.bodies_per_world, self.shapes_per_world = world.body_count, world.shape_count
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, -scene.gravity))
        builder.replicate(world, k)
        self.model = builder.finalize(device=device)
        if scene.obj is not None:
            self._set_object_mass(torch.full((k,), scene.obj.mass))
        self.solver = newton.solvers.SolverXPBD(self.model, iterations=scene.iterations)
        self.states = [self.model.state(), self.model.state()]
        self._control = self.model.control()
        pairs = shape_pairs(shape_kind, scene.contact_pairs, k)
        self.shape_pairs = wp.array(pairs, dtype=wp.vec2i, device=device)
        self.pipeline = newton.CollisionPipeline(
            self.model,
            broad_phase="explicit",
            shape_pairs_filtered=self.shape_pairs,
            include_static_kinematic_pairs=True,
            rigid_contact_max=contact_capacity(pairs, self.model),
        )
        self.contacts = self.pipeline.contacts()
        self.observables = self.solver.observables(kinds={self.solver.ObservableKind.CONTACT_F}, contacts=self.contacts)

        groups = ["robot"] + (["object"] if scene.obj is not None else []) + (["obstacles"] if scene.obstacles else [])
        self.contact_groups = tuple(groups)
        pairs = np.zeros((len(groups), 4, 4), dtype=np.int32)
        for g, name in enumerate(groups):
            for a, b in GROUP_PAIRS[name]:
                pairs[g, a, b] = pairs[g, b, a] = 1
        self._group_pairs = wp.array(pairs, dtype=wp.int32, device=device)
        self._shape_kind = wp.array(np.tile(np.asarray(shape_kind, dtype=np.int32), k), dtype=wp.int32, device=device)
        links, bodies = arm.body_count, world.body_count
        source = np.array([[b + w * links for b, _ in link_pairs] for w in range(k)], dtype=np.int32).ravel()
        target = np.array([[body + w * bodies for _, body in link_pairs] for w in range(k)], dtype=np.int32).ravel()
        self._link_source = wp.array(source, dtype=wp.int32, device=device)
        self._link_target = wp.array(target, dtype=wp.int32, device=device)
        self.links_per_world = links
        self.end_effector_link = labels.index(scene.robot.end_effector)

        to_torch = wp.to_torch
        model = self.kinematic_model
        self.lower = to_torch(model.joint_limit_lower)[:n].clone()
        self.upper = to_torch(model.joint_limit_upper)[:n].clone()
        self.velocity_limit = to_torch(model.joint_velocity_limit)[:n].clone()
        self._lower = wp.array(self.lower.numpy(), dtype=wp.float32, device=device)
        self._upper = wp.array(self.upper.numpy(), dtype=wp.float32, device=device)
        self._velocity_limit = wp.array(self.velocity_limit.numpy(), dtype=wp.float32, device=device)
        limit = tuple(self.velocity_limit.tolist())
        self.control_spec = ControlSpec(tuple(f"qd_{i}" for i in range(1, n + 1)), tuple(-v for v in limit), limit)
        entries = [("q", (n,)), ("qd", (n,))]
        optional = {"qd"}
        if scene.obj is not None:
            entries += [("object_pos", (3,)), ("object_quat", (4,)), ("object_vel", (6,))]
            optional.add("object_vel")
        self.state_spec = StateSpec(tuple(entries), optional=frozenset(optional), dtype=torch.float32)
        self._layout = self._record_layout()
        self.record_width = sum(width for _, width in self._layout)

        # the observed state (reset target), kept apart from the working state: rollouts never write it
        self._q0 = torch.zeros(k, n)
        self._qd0 = torch.zeros(k, n)
        self._object_q0 = torch.zeros(k, 7)
        self._object_q0[:, 6] = 1.0
        self._object_qd0 = torch.zeros(k, 6)
        self._q0_wp, self._qd0_wp = wp.from_torch(self._q0), wp.from_torch(self._qd0)
        self._object_q0_wp = wp.from_torch(self._object_q0, dtype=wp.transform)
        self._object_qd0_wp = wp.from_torch(self._object_qd0, dtype=wp.spatial_vector)
        self._contact_sum = wp.zeros((k, len(groups)), dtype=wp.float32, device=device)
        self._buffers: dict[int, tuple] = {}  # horizon -> (controls, record, forces, graph)
        self.parameters = self._randomise(randomisation, seed)
        self._q0.copy_(torch.tensor(READY[:n] if n == 7 else [0.0] * n))
        if scene.obj is not None:
            self._object_q0[:, :3] = torch.tensor([0.5, 0.0, z])
        #: phase -> accumulated seconds, filled by uncaptured runs when set to a dict (benchmarks)
        self.profile: dict[str, float] | None = None

    # ------------------------------------------------------------------ parameters
    def _set_object_mass(self, mass: torch.Tensor) -> None:
        """Per-world object mass ``(K,)`` [kg] (inertia scaled with it, as for a uniform density)."""
        to_torch = self._wp.to_torch
        body = torch.arange(self.num_worlds) * self.bodies_per_world + self.object_body
        masses = to_torch(self.model.body_mass)
        inertia = to_torch(self.model.body_inertia).view(-1, 3, 3)
        scale = mass.float() / masses[body].clamp_min(1e-12)
        masses[body] = mass.float()
        inertia[body] = inertia[body] * scale[:, None, None]
        to_torch(self.model.body_inv_mass)[body] = 1.0 / mass.float()
        to_torch(self.model.body_inv_inertia).view(-1, 3, 3)[body] = torch.linalg.inv(inertia[body])

    def _randomise(self, randomisation: Randomisation | None, seed: int) -> dict[str, torch.Tensor]:
        """Draw and write the per-world parameters; returns them ``{name: (K,)}`` (nominal without
        randomisation)."""
        k, scene = self.num_worlds, self.scene
        generator = torch.Generator().manual_seed(seed)
        first, total = self.part
        nominal = {
            "object_mass": scene.obj.mass if scene.obj else 0.0,
            "object_friction": scene.obj.friction if scene.obj else 0.0,
            "table_friction": scene.table.friction if scene.table else 0.0,
            "object_size": 0.0,
        }
        values = {name: torch.full((k,), float(value)) for name, value in nominal.items()}
        if randomisation is None:
            return values
        unknown = set(randomisation.relative_uniform) | set(randomisation.additive_gaussian)
        unknown -= set(RANDOMISED)
        if unknown:
            raise ValueError(f"randomisation: unknown parameters {sorted(unknown)}; expected some of {RANDOMISED}")
        for name, spread in randomisation.relative_uniform.items():
            if not 0 <= spread < 1:
                raise ValueError(f"randomisation.relative_uniform[{name!r}]: expected 0 <= a < 1, got {spread}")
            draw = torch.rand(total, generator=generator)[first : first + k]
            values[name] = values[name] * (1 + spread * (2 * draw - 1))
        for name, std in randomisation.additive_gaussian.items():
            values[name] = values[name] + std * torch.randn(total, generator=generator)[first : first + k]
        to_torch = self._wp.to_torch
        mu = to_torch(self.model.shape_material_mu).view(k, self.shapes_per_world)
        if scene.obj is not None:
            self._set_object_mass(values["object_mass"])
            mu[:, self.object_shape] = values["object_friction"]
            if "object_size" in randomisation.additive_gaussian:
                scale = to_torch(self.model.shape_scale).view(k, self.shapes_per_world, 3)
                radius = to_torch(self.model.shape_collision_radius).view(k, self.shapes_per_world)
                base = torch.tensor(scene.obj.size + (0.0,) * (3 - len(scene.obj.size)))
                count = len(scene.obj.size)
                grown = (base[:count] + values["object_size"][:, None]).clamp_min(0.005)
                ratio = grown[:, 0] / base[0]
                scale[:, self.object_shape, :count] = grown
                radius[:, self.object_shape] = radius[:, self.object_shape] * ratio
        if scene.table is not None:
            mu[:, self.table_shape] = values["table_friction"]
        return values

    def place_obstacles(self, positions: torch.Tensor, radii: torch.Tensor | None = None) -> None:
        """Move the static obstacles of every world: centres ``positions`` ``(N, 3)`` (all worlds) or ``(K, N, 3)``
        [m] for the N obstacles of the scene in their order; ``radii`` ``(N,)`` or ``(K, N)`` [m] resize them (all
        must be spheres; boxes keep their half extents and yaw). The model's shape arrays are written in place,
        and collision detection recomputes the bounding boxes from them every step, so the captured rollouts see
        the new scene without a rebuild (a new random world per trial at the cost of a copy)."""
        k, count = self.num_worlds, len(self.obstacle_shapes)
        positions = torch.as_tensor(positions, dtype=torch.float32)
        if positions.shape not in ((count, 3), (k, count, 3)):
            raise ValueError(f"positions: expected ({count}, 3) or ({k}, {count}, 3), got {tuple(positions.shape)}")
        check_finite("positions", positions)
        to_torch = self._wp.to_torch
        shapes = torch.tensor(self.obstacle_shapes)
        transform = to_torch(self.model.shape_transform).view(k, self.shapes_per_world, 7)
        transform[:, shapes, :3] = positions.expand(k, count, 3)
        if radii is None:
            return
        radii = torch.as_tensor(radii, dtype=torch.float32)
        if radii.shape not in ((count,), (k, count)):
            raise ValueError(f"radii: expected ({count},) or ({k}, {count}), got {tuple(radii.shape)}")
        if not all(isinstance(obstacle, Sphere) for obstacle in self.scene.obstacles) or not bool((radii > 0).all()):
            raise ValueError("radii: expected positive radii of an all-sphere obstacle set")
        radii = radii.expand(k, count)
        to_torch(self.model.shape_scale).view(k, self.shapes_per_world, 3)[:, shapes, 0] = radii
        to_torch(self.model.shape_collision_radius).view(k, self.shapes_per_world)[:, shapes] = radii

    # ------------------------------------------------------------------ state
    def _record_layout(self) -> list[tuple[str, int]]:
        n = self.joint_count
        layout = [("q", n), ("qd", n)]
        if self.scene.obj is not None:
            layout += [("object_pos", 3), ("object_quat", 4), ("object_vel", 6)]
        return layout + [("ee_pos", 3), ("ee_quat", 4)]

    def _split(self, record: torch.Tensor, batch: tuple[int, ...]) -> TensorDict:
        """TensorDict of views into ``record`` ``(*batch, D)`` by the record layout."""
        entries, column = {}, 0
        for name, width in self._layout:
            entries[name] = record[..., column : column + width]
            column += width
        return TensorDict(entries, batch_size=batch)

    def reset(self, state: TensorDict) -> None:
        """Set every world to ``state`` (batch ``()`` or ``(K,)``; keys of ``state_spec``, extra keys such as
        ``ee_pos`` ignored)."""
        entries = self.state_spec.validate(state, self.num_worlds)
        for name, value in entries.items():
            check_finite(f"state[{name!r}]", value)
        self._load(entries)

    def _load(self, entries: dict[str, torch.Tensor]) -> None:
        """Copy the validated state ``entries`` (``(K, ...)`` per key of ``state_spec``) in as the observed state
        (a subclass with state keys of its own extends it)."""
        self._q0.copy_(entries["q"])
        self._qd0.copy_(entries["qd"])
        if self.scene.obj is not None:
            self._object_q0[:, :3] = entries["object_pos"]
            self._object_q0[:, 3:] = entries["object_quat"]
            self._object_qd0.copy_(entries["object_vel"])

    @property
    def state(self) -> TensorDict:
        """The observed state (copies; batch ``()`` for one world, ``(K,)`` otherwise), with the end-effector
        pose ``ee_pos``, ``ee_quat`` by forward kinematics."""
        entries = {"q": self._q0.clone(), "qd": self._qd0.clone()}
        if self.scene.obj is not None:
            entries.update(
                object_pos=self._object_q0[:, :3].clone(),
                object_quat=self._object_q0[:, 3:].clone(),
                object_vel=self._object_qd0.clone(),
            )
        state = TensorDict(entries, batch_size=(self.num_worlds,))
        state.update(self.end_effector_pose())
        return state[0] if self.num_worlds == 1 else state

    def end_effector_pose(self) -> TensorDict:
        """``ee_pos`` ``(K, 3)`` and ``ee_quat`` ``(K, 4)`` (x, y, z, w) at the observed joints (forward
        kinematics)."""
        newton, to_torch = self._newton, self._wp.to_torch
        state = self.kinematic_state
        to_torch(state.joint_q).view(self.num_worlds, -1).copy_(self._q0)
        newton.eval_fk(self.kinematic_model, state.joint_q, state.joint_qd, state)
        poses = to_torch(state.body_q).view(self.num_worlds, self.links_per_world, 7)[:, self.end_effector_link]
        offset = torch.tensor(self.scene.robot.end_effector_offset)
        rotation = poses[:, 3:]
        tip = poses[:, :3] + _rotate(rotation, offset.expand_as(poses[:, :3]))
        return TensorDict({"ee_pos": tip.clone(), "ee_quat": rotation.clone()}, batch_size=(self.num_worlds,))

    # ------------------------------------------------------------------ simulation
    def _tick(self, phase: str, since: float) -> float:
        import time

        now = time.perf_counter()
        if self.profile is not None:
            self.profile[phase] = self.profile.get(phase, 0.0) + now - since
        return now

    def _substep(self, controls, step: int, h: float, weight: float, collide: bool = True) -> None:
        import time

        wp, newton = self._wp, self._newton
        clock = time.perf_counter()
        kinematic, state = self.kinematic_model, self.kinematic_state
        k, n = self.num_worlds, self.joint_count
        wp.launch(
            kernels.integrate_joints,
            dim=(k, n),
            inputs=[controls, step, self._lower, self._upper, self._velocity_limit, h, state.joint_q, state.joint_qd],
            device=self.device,
        )
        newton.eval_fk(kinematic, state.joint_q, state.joint_qd, state)
        current, following = self.states
        wp.launch(
            kernels.place_links,
            dim=len(self._link_source),
            inputs=[state.body_q, state.body_qd, self._link_source, self._link_target, current.body_q, current.body_qd],
            device=self.device,
        )
        clock = self._tick("kinematics", clock)
        if collide:  # else the contacts of the previous sub-step, held in body frames, are solved again
            self.pipeline.collide(current, self.contacts)
        clock = self._tick("collision detection", clock)
        if self.scene.obj is None:  # kinematic links only: XPBD has no body to move, penalty forces need no step
            following = current
        else:
            self.solver.step(current, following, self._control, self.contacts, h, observables=self.observables)
        clock = self._tick("XPBD step", clock)
        contacts, model = self.contacts, self.model
        wp.launch(
            kernels.accumulate_contact_groups,
            dim=contacts.rigid_contact_max,
            inputs=[
                contacts.rigid_contact_count,
                contacts.rigid_contact_shape0,
                contacts.rigid_contact_shape1,
                contacts.rigid_contact_point0,
                contacts.rigid_contact_point1,
                contacts.rigid_contact_offset0,
                contacts.rigid_contact_offset1,
                contacts.rigid_contact_margin0,
                contacts.rigid_contact_margin1,
                contacts.rigid_contact_normal,
                self.observables.contact_f,
                model.shape_body,
                model.shape_world,
                model.body_inv_mass,
                following.body_q,
                self._shape_kind,
                self._group_pairs,
                float(self.scene.contact_stiffness),
                weight,
                self._contact_sum,
            ],
            device=self.device,
        )
        self._tick("contact sensing", clock)
        if following is not current:
            self.states = [following, current]
        self._after_substep(step, h)

    # hooks of a subclass that adds state of its own to the captured rollout (e.g. a grasp, physics.newton.gripper)
    def _begin_extra(self) -> None:
        """Launched at the start of every rollout, after the observed state is copied in."""

    def _after_substep(self, step: int, h: float) -> None:
        """Launched after every sub-step (``self.states[0]`` is the new state) of control step ``step``."""

    def _record_extra(self, step: int, record) -> None:
        """Launched after control step ``step`` is recorded, to write the subclass's columns of ``record``."""

    def _simulate(self, controls, record, forces, horizon: int) -> None:
        """Launch the whole rollout of ``horizon`` control steps (captured or not)."""
        wp = self._wp
        k = self.num_worlds
        has_object = int(self.scene.obj is not None)
        wp.launch(
            kernels.begin_rollout,
            dim=k,
            inputs=[
                self._q0_wp,
                self._qd0_wp,
                self._object_q0_wp,
                self._object_qd0_wp,
                has_object,
                self.object_body,
                self.bodies_per_world,
                self.kinematic_state.joint_q,
                self.kinematic_state.joint_qd,
                self.states[0].body_q,
                self.states[0].body_qd,
                self._contact_sum,
            ],
            device=self.device,
        )
        self._begin_extra()
        substeps = self.scene.substeps
        h = self.dt / substeps
        offset = wp.vec3(*self.scene.robot.end_effector_offset)
        for t in range(horizon):
            for substep in range(substeps):
                self._substep(controls, t, h, 1.0 / substeps, collide=substep == 0 or self.scene.collide_each_substep)
            wp.launch(
                kernels.record_step,
                dim=k,
                inputs=[
                    t,
                    self.kinematic_state.joint_q,
                    self.kinematic_state.joint_qd,
                    self.states[0].body_q,
                    self.states[0].body_qd,
                    self.kinematic_state.body_q,
                    has_object,
                    self.object_body,
                    self.bodies_per_world,
                    self.end_effector_link,
                    self.links_per_world,
                    offset,
                    self._contact_sum,
                    record,
                    forces,
                ],
                device=self.device,
            )
            self._record_extra(t, record)

    def _buffers_for(self, horizon: int):
        if horizon not in self._buffers:
            wp = self._wp
            k = self.num_worlds
            controls = wp.zeros((k, horizon, self.joint_count), dtype=wp.float32, device=self.device)
            record = wp.zeros((k, horizon, self.record_width), dtype=wp.float32, device=self.device)
            forces = wp.zeros((k, horizon, len(self.contact_groups)), dtype=wp.float32, device=self.device)
            graph = None
            if self.capture:
                # a first plain run loads every module (no compilation may happen inside a capture)
                self._simulate(controls, record, forces, horizon)
                with scoped_capture(self.device) as capture:
                    self._simulate(controls, record, forces, horizon)
                graph = capture.graph
            self._buffers[horizon] = (controls, record, forces, graph)
        return self._buffers[horizon]

    def set_control_law(self, law=None) -> None:
        """Pass every command through ``law`` ``(q (K, n), controls (K, T, n)) -> (K, T, n)`` before it is
        tracked: a map of a whole rollout's joint velocities from the observed joints (the arm is kinematic, so its
        joints over the rollout depend on the commands alone), e.g. the arm-push task's tip-plane law, which holds
        the stick's tip in a plane. The planning and the real worlds given the same law predict and do the
        same. ``None``: the commands as given."""
        if law is not None and not callable(law):
            raise ValueError(f"law: expected a callable (q, controls) -> controls or None, got {law!r}")
        self.control_law = law

    def _run(self, controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Simulate ``controls`` ``(K, T, m)`` (through the control law, if one is set) from the observed state;
        the graph's record and force buffers as torch views ``(K, T, D)``, ``(K, T, C)`` (overwritten by the next
        run)."""
        horizon = controls.shape[1]
        buffer, record, forces, graph = self._buffers_for(horizon)
        if self.control_law is not None:
            controls = self.control_law(self._q0, controls.detach())
        self._wp.to_torch(buffer).copy_(controls.detach())
        if graph is not None:
            self._wp.capture_launch(graph)
        else:
            self._simulate(buffer, record, forces, horizon)
        return self._wp.to_torch(record), self._wp.to_torch(forces)

    def rollout(self, controls: torch.Tensor) -> Rollout:
        """Joint velocities ``controls`` ``(K, T, m)`` [rad/s] from the observed state, which is left unchanged.
        States ``(K, T)`` (views of one copied ``(K, T, D)`` buffer), contact forces ``(K, T, C)``."""
        controls = self.check_controls(controls)
        record, forces = self._run(controls)
        return Rollout(self._split(record.clone(), tuple(record.shape[:2])), forces.clone())

    def step(self, control: torch.Tensor) -> Step:
        """One control period with joint velocities ``control`` ``(m,)`` (one world) or ``(K, m)``; the result
        becomes the observed state."""
        control = self.check_control(control)
        record, forces = self._run(control[:, None])
        state = self._split(record[:, 0].clone(), (self.num_worlds,))
        self._q0.copy_(state["q"])
        self._qd0.copy_(state["qd"])
        if self.scene.obj is not None:
            self._object_q0[:, :3] = state["object_pos"]
            self._object_q0[:, 3:] = state["object_quat"]
            self._object_qd0.copy_(state["object_vel"])
        forces = forces[:, 0].clone()
        if self.num_worlds == 1:
            return Step(state[0], forces[0])
        return Step(state, forces)

    def clone(self, num_worlds: int = 1, randomisation: Randomisation | None = None, seed: int = 0) -> NewtonWorlds:
        """A new set of worlds of the same scene (nominal parameters unless ``randomisation``) and the same control
        law (:meth:`set_control_law`), so that a clone made as the real world does what the planner predicts."""
        worlds = NewtonWorlds(num_worlds, self.scene, randomisation, seed, self.device, self.capture)
        worlds.set_control_law(self.control_law)
        return worlds


def _rotate(quat: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    """Rotate ``vector`` ``(..., 3)`` by unit quaternions ``quat`` ``(..., 4)`` (x, y, z, w)."""
    xyz, w = quat[..., :3], quat[..., 3:]
    t = 2 * torch.linalg.cross(xyz, vector)
    return vector + w * t + torch.linalg.cross(xyz, t)
