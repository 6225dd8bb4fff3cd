"""The description of one Newton arm world (the robot, the table, static obstacles, the free object, the physics
settings and the shape-kind pairs collision detection tests), shared by :mod:`physics.newton.worlds` and
:mod:`physics.newton.gripper`; and the per-world shape pair list built from it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ASSETS = Path(__file__).resolve().parent.parent / "assets"
PANDA_STICK_URDF = ASSETS / "panda_stick.urdf"
#: Franka's "ready" pose
READY = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
KIND_TABLE, KIND_ROBOT, KIND_OBJECT, KIND_OBSTACLE = 0, 1, 2, 3
KIND_NAMES = {"table": KIND_TABLE, "robot": KIND_ROBOT, "object": KIND_OBJECT, "obstacles": KIND_OBSTACLE}
#: the shape-kind pairs collision detection can test (static-static pairs never touch)
CONTACT_PAIRS = ("object-table", "object-robot", "object-obstacles", "robot-obstacles", "robot-table")
#: contact group -> the pairs of shape kinds it counts
GROUP_PAIRS = {
    "robot": ((KIND_ROBOT, KIND_OBJECT), (KIND_ROBOT, KIND_OBSTACLE), (KIND_ROBOT, KIND_TABLE)),
    "object": ((KIND_OBJECT, KIND_ROBOT), (KIND_OBJECT, KIND_OBSTACLE)),
    "obstacles": ((KIND_OBSTACLE, KIND_ROBOT), (KIND_OBSTACLE, KIND_OBJECT)),
}
RANDOMISED = ("object_mass", "object_friction", "table_friction", "object_size")


@dataclass(frozen=True)
class Robot:
    """The robot: ``urdf`` (fixed to the world at ``base`` [x, y, z]), the links that carry collision shapes in
    the contact scene, the end-effector link and point ``end_effector_offset`` in that link's frame [m] (default:
    the tip of the push stick of ``panda_stick.urdf``; the stick is merged into ``panda_link7``), the friction
    of its shapes."""

    urdf: str | Path = PANDA_STICK_URDF
    base: tuple[float, float, float] = (0.0, 0.0, 0.0)
    colliding_links: tuple[str, ...] = ("panda_link7",)
    end_effector: str = "panda_link7"
    end_effector_offset: tuple[float, float, float] = (0.0, 0.0, 0.107 + 0.2)
    friction: float = 0.3


@dataclass(frozen=True)
class Box:
    """A static box: centre [m], half extents [m], yaw [rad], friction coefficient."""

    position: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    yaw: float = 0.0
    friction: float = 0.5


@dataclass(frozen=True)
class Sphere:
    """A static sphere: centre [m], radius [m]."""

    position: tuple[float, float, float]
    radius: float
    friction: float = 0.5


@dataclass(frozen=True)
class FreeObject:
    """The free rigid object: ``shape`` ``"box"`` (``size`` = half extents), ``"cylinder"`` (``size`` =
    (radius, half height)) or ``"sphere"`` (``size`` = (radius,)); mass [kg], friction coefficient."""

    shape: str = "box"
    size: tuple[float, ...] = (0.05, 0.05, 0.05)
    mass: float = 0.5
    friction: float = 0.4

    def __post_init__(self) -> None:
        expected = {"box": 3, "cylinder": 2, "sphere": 1}
        if self.shape not in expected or len(self.size) != expected[self.shape]:
            raise ValueError(f"object: expected shape in {list(expected)} with its sizes, got {self.shape} {self.size}")
        if not self.mass > 0 or any(not s > 0 for s in self.size):
            raise ValueError("object: expected a positive mass and sizes")

    @property
    def half_height(self) -> float:
        return {"box": self.size[-1], "cylinder": self.size[-1], "sphere": self.size[0]}[self.shape]


@dataclass(frozen=True)
class Scene:
    """One world: robot, table (static box, or None), obstacles (static boxes and spheres), the free object (or
    None); gravity [m/s^2]; control period ``dt`` [s], ``substeps`` XPBD steps per period with ``iterations``
    constraint iterations; the penalty stiffness [N/m] of contacts the solver does not resolve.

    ``contact_pairs`` names the shape-kind pairs collision detection tests (some of :data:`CONTACT_PAIRS`): a
    task keeps only those it can use, since every kept pair costs narrow-phase and solver work in every world and
    sub-step (e.g. no ``"object-robot"`` for a grasped object carried by an attachment rule, no ``"robot-table"``
    where no cost reads the robot's contact with the table). ``contact_gap`` [m] is the distance below which a
    pair produces contacts (Newton's rigid contact gap, 0.1 m by default there; contacts with positive distance
    do no work in XPBD but cost it: ``benchmarks/newton_accuracy.py`` measured the same object poses with 0.1
    and 0.02 m, and 2 cm is what a link moving at 1 m/s travels in a 20 ms sub-step).

    ``collide_each_substep = False`` detects contacts once per control period and solves the same contacts
    (points held in the bodies' frames) in every sub-step: cheaper, and as close to the fine-step reference of
    ``benchmarks/newton_accuracy.py`` as detection in every sub-step when the table is a plane (with the table box
    it threw the cube off).
    ``table_as_plane`` (default) makes the table's top face, a finite plane of the table's extent, its collision
    shape (an analytic plane contact instead of GJK/MPR for box on box; the same cube poses at the fine-step limit
    in ``benchmarks/newton_accuracy.py``); off, the whole box collides.
    ``body_joints = True`` gives the object and the link bodies a free joint each, as Newton's ``add_body`` does
    (XPBD then iterates joint constraints that constrain nothing; the reference of ``benchmarks/newton_rate.py``).
    """

    robot: Robot = field(default_factory=Robot)
    table: Box | None = None
    obstacles: tuple[Box | Sphere, ...] = ()
    obj: FreeObject | None = None
    gravity: float = 9.81
    dt: float = 0.04
    substeps: int = 2
    iterations: int = 6
    contact_stiffness: float = 1.0e4
    contact_pairs: tuple[str, ...] = CONTACT_PAIRS
    contact_gap: float = 0.02
    collide_each_substep: bool = True
    table_as_plane: bool = True
    body_joints: bool = False

    def __post_init__(self) -> None:
        if not self.dt > 0 or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"dt, substeps: expected dt > 0 and an int >= 1, got {self.dt}, {self.substeps}")
        if not isinstance(self.iterations, int) or self.iterations < 1:
            raise ValueError(f"iterations: expected an int >= 1, got {self.iterations!r}")
        unknown = [pair for pair in self.contact_pairs if pair not in CONTACT_PAIRS]
        if unknown or isinstance(self.contact_pairs, str):
            raise ValueError(f"contact_pairs: expected some of {CONTACT_PAIRS}, got {self.contact_pairs!r}")
        if not self.contact_gap >= 0:
            raise ValueError(f"contact_gap: expected a distance >= 0 [m], got {self.contact_gap!r}")
        if not Path(self.robot.urdf).is_file():
            raise ValueError(f"robot.urdf: expected an existing file, got {self.robot.urdf!r}")


def shape_pairs(shape_kind: list[int], kept: tuple[str, ...], worlds: int) -> np.ndarray:
    """The shape pairs ``(P, 2)`` (global indices, ``worlds`` replicas of one world's shapes of kinds
    ``shape_kind``) whose kinds form one of the ``kept`` pairs (``"object-table"``, ...; either order)."""
    wanted = set()
    for pair in kept:
        a, b = (KIND_NAMES[name] for name in pair.split("-"))
        wanted |= {(a, b), (b, a)}
    local = [(i, j) for i in range(len(shape_kind)) for j in range(i + 1, len(shape_kind))
             if (shape_kind[i], shape_kind[j]) in wanted]  # fmt: skip
    local = np.asarray(local, dtype=np.int32).reshape(-1, 2)
    offsets = (np.arange(worlds, dtype=np.int32) * len(shape_kind))[:, None, None]
    return (local[None] + offsets).reshape(-1, 2)


def contact_capacity(pairs: np.ndarray, model) -> int:
    """Room for every kept pair's largest manifold: one contact for a pair with a sphere, eight otherwise (box
    and cylinder manifolds); at least one."""
    import newton

    types = model.shape_type.numpy()[pairs] if len(pairs) else np.zeros((0, 2), dtype=np.int32)
    sphere = (types == int(newton.GeoType.SPHERE)).any(axis=1)
    return max(1, int(np.where(sphere, 1, 8).sum()))
