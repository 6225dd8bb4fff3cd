"""The live view's 3-D scenes: world 0 of a Newton model drawn from the model's own shapes.

:func:`model_shapes` reads the visible shapes of world 0 (and the shapes every world shares) of a
``newton.Model``: their kind (box, sphere, capsule, cylinder, plane, mesh), size (Newton's ``shape_scale``: half
extents; radius; radius and half height; the plane's width and length), the body that carries each (its row in
the world's bodies, -1 for a static shape), the pose in that body's frame (``shape_transform``) and the colour
(``shape_color``). A :class:`WorldScene` is those shapes plus the camera; a frame of the page then only needs
the bodies' world poses ``(B, 7)`` rows ``[x, y, z, qx, qy, qz, qw]`` (Newton's transform layout), which
:func:`tasks._view.adapters.Snapshot` carries as ``bodies``. The page places one frame per body and hangs the
body's shapes on it, so a shape never moves relative to its body and a frame costs B pose updates.

The sampled paths of a 3-D task are the world positions of one point of one body (a tool tip, a pole's end) in
the rollouts, :func:`body_point`: ``p + R(q) offset`` of the rollout's ``body_pos`` and ``body_quat``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

#: Newton's ``GeoType`` values -> the kinds the page draws (others, e.g. height fields, are left out)
KINDS = {1: "plane", 3: "sphere", 4: "capsule", 5: "sphere", 6: "cylinder", 7: "box", 8: "mesh", 10: "mesh"}
VISIBLE = 1  # newton.ShapeFlags.VISIBLE


@dataclass(frozen=True)
class Shape:
    """One shape of the page: ``kind`` (a value of :data:`KINDS`), ``size`` ``(3,)`` (Newton's scale of that
    kind), ``body`` (the world's body row carrying it, -1 static), ``position`` and ``wxyz`` in that body's frame
    (the world frame for a static shape), ``colour`` RGB 0-255, ``opacity``; a mesh's ``vertices`` ``(V, 3)``
    (scaled) and ``faces`` ``(F, 3)``."""

    kind: str
    size: tuple[float, float, float]
    body: int = -1
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    colour: tuple[int, int, int] = (150, 150, 150)
    opacity: float | None = None
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None


@dataclass(frozen=True)
class WorldScene:
    """What the page draws of a 3-D task: ``shapes`` (bodies and static shapes, :func:`model_shapes`), ``bodies``
    the number of body rows a frame's poses have, ``markers`` static extra shapes (goals, drawn translucent),
    the camera's ``look_at`` and ``camera`` positions, and ``path`` what the sampled paths trace (for the
    legend)."""

    shapes: tuple[Shape, ...]
    bodies: int
    look_at: tuple[float, float, float]
    camera: tuple[float, float, float]
    markers: tuple[Shape, ...] = ()
    path: str = ""


def model_shapes(model, body_offset: int = 0, skip_bodies: tuple[int, ...] = ()) -> list[Shape]:
    """The visible shapes of world 0 of ``model`` (a ``newton.Model``) and of the shapes shared by every world.

    Bodies are numbered from ``body_offset`` (to join several models' bodies in one scene); shapes on the bodies
    of ``skip_bodies`` (model rows) are left out."""
    kinds = model.shape_type.numpy()
    bodies = model.shape_body.numpy()
    worlds = model.shape_world.numpy()
    flags = model.shape_flags.numpy()
    scales = model.shape_scale.numpy()
    transforms = model.shape_transform.numpy()
    colours = model.shape_color.numpy() if getattr(model, "shape_color", None) is not None else None
    shapes = []
    for s in range(model.shape_count):
        kind = KINDS.get(int(kinds[s]))
        if kind is None or worlds[s] not in (0, -1) or not int(flags[s]) & VISIBLE or int(bodies[s]) in skip_bodies:
            continue
        body = int(bodies[s])
        x, y, z, qx, qy, qz, qw = (float(v) for v in transforms[s])
        colour = (150, 150, 150) if colours is None else tuple(int(round(255 * float(c))) for c in colours[s][:3])
        vertices = faces = None
        if kind == "mesh":
            source = model.shape_source[s]
            if source is None:
                continue
            vertices = np.asarray(source.vertices, np.float32).reshape(-1, 3) * scales[s]
            faces = np.asarray(source.indices, np.int32).reshape(-1, 3)
        shapes.append(Shape(kind, tuple(float(v) for v in scales[s]), body + body_offset if body >= 0 else -1,
                            (x, y, z), (qw, qx, qy, qz), colour, None, vertices, faces))  # fmt: skip
    return shapes


def arm_world_shapes(worlds) -> tuple[list[Shape], int]:
    """Shapes and body count of world 0 of a :class:`physics.newton.NewtonWorlds` (or a subclass): every link of
    its kinematic model (rows ``0 .. L-1``, the arm as the URDF draws it, not only its colliding links), then the
    contact world's bodies (rows ``L ..``) without its robot links (the same links again)."""
    links = worlds.links_per_world
    robot = tuple(b for b, label in enumerate(worlds.model.body_label) if label.split("/")[-1].startswith("robot_"))
    shapes = model_shapes(worlds.kinematic_model) + model_shapes(worlds.model, body_offset=links, skip_bodies=robot)
    return shapes, links + worlds.bodies_per_world


def arm_world_poses(worlds) -> np.ndarray:
    """Body poses ``(L + B, 7)`` of world 0 of ``worlds`` at its observed state, in the rows of
    :func:`arm_world_shapes`: the links by the kinematic model's forward kinematics, the object from the state
    (the robot rows of the contact world repeat the last link; their shapes are not drawn)."""
    worlds.end_effector_pose()  # forward kinematics of the observed joints into kinematic_state
    import warp as wp

    links = wp.to_torch(worlds.kinematic_state.body_q)[: worlds.links_per_world].double()
    rows = links[-1:].expand(worlds.bodies_per_world, 7).clone()
    if worlds.object_body >= 0:
        rows[worlds.object_body, :3] = worlds._object_q0[0, :3].double()
        rows[worlds.object_body, 3:] = worlds._object_q0[0, 3:].double()
    return torch.cat([links, rows]).numpy()


def rotate(quat: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    """``R(q) v`` for unit quaternions ``quat`` ``(..., 4)`` (x, y, z, w) and vectors ``(..., 3)`` (broadcast):
    ``v + 2 w (u x v) + 2 u x (u x v)`` with ``u`` the vector part."""
    u, w = quat[..., :3], quat[..., 3:]
    vector = vector.expand_as(u)
    twice = 2 * torch.linalg.cross(u, vector)
    return vector + w * twice + torch.linalg.cross(u, twice)


def body_point(body_pos: torch.Tensor, body_quat: torch.Tensor, body: int, offset=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """World position ``(..., 3)`` of the point ``offset`` (in body ``body``'s frame) from poses ``body_pos``
    ``(..., B, 3)`` and ``body_quat`` ``(..., B, 4)`` (x, y, z, w)."""
    local = torch.as_tensor(offset, dtype=body_pos.dtype)
    return body_pos[..., body, :] + rotate(body_quat[..., body, :], local)


def poses(body_pos: torch.Tensor, body_quat: torch.Tensor) -> np.ndarray:
    """Rows ``[x, y, z, qx, qy, qz, qw]`` ``(B, 7)`` of one world's ``body_pos`` ``(B, 3)`` and ``body_quat``
    ``(B, 4)``."""
    return torch.cat([body_pos.reshape(-1, 3), body_quat.reshape(-1, 4)], dim=-1).numpy().astype(np.float64)


__all__ = ["KINDS", "Shape", "WorldScene", "arm_world_poses", "arm_world_shapes", "body_point", "model_shapes",
           "poses", "rotate"]  # fmt: skip
