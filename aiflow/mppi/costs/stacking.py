"""Cost terms of reactive cube stacking with a parallel-jaw gripper (C. Pezzato's thesis, ch. 7, Table 7.3;
Zhang, Pezzato, Trevisan, Salmi et al., "Multi-Modal MPPI and Active Inference for Reactive Task and Motion
Planning", RA-L 2024), over rollouts with the state keys of :mod:`physics.newton.gripper`: ``ee_pos`` ``(B, K,
T, 3)`` (fingertip centre), ``ee_quat`` ``(B, K, T, 4)`` (x, y, z, w), ``object_pos``, ``object_quat``, ``q``
``(B, K, T, 9)`` (fingers last), ``grasp`` ``(B, K, T, 8)`` (held flag first).

With the gripper opening ``o = (q_8 + q_9) / d_max`` in ``[0, 1]`` (``d_max = 0.08`` m), the tool axis ``z_EE`` and
the cube's axes ``a_i`` (columns of ``R_O``), the skills' step costs are

* reach: ``C_reach = w_d ||p_EE - p_O|| + w_tilt | |z_EE . z_O| - psi | + w_g (1 - o) + w_c F_robot +
  w_v ||u_arm||^2``, ``psi = 1`` for a top grasp (tool axis along the cube's vertical axis), ``psi = 0`` for a
  side grasp; the opening term opens the hand on the way (a closed hand cannot grasp), the contact term keeps the
  hand off the shelf, the small effort term damps the jitter of the weighted mean near the cube;
* pick: ``C_pick = w_close (1 - h) + w_d ||p_EE,t - p_O,0|| + w_u ||u_arm||^2`` with ``h`` the grasp model's
  held flag (hold the cube, while staying at the cube where it is at the first step of the horizon). Not
  ``w_close o``: with the hand closing at the full rate in every sample, the opening ranks only whether the
  fingers stop on the cube (``o = 0.75``) or close on nothing (``o -> 0``), so it paid the samples that moved the
  hand out of the capture radius just before the fingers reached the cube (step traces of the ``shelf`` side
  picks: the hand drifted away in the last two control steps of the closing);
* pre-place: ``C_preplace = w_p ||p_O - p_P|| + w_o phi(R_O, R_P) + w_g o + w_c (F_robot + F_object) +
  w_v ||u_arm||^2``, the
  symmetric orientation error ``phi = sum_j (1 - max_i |a_i . t_j|)`` (zero iff the cube's axes are a signed
  permutation of the target's ``t_j``: a cube looks the same after any of its 24 rotations);
* place: ``C_place = w_close (1 - o) + w_u ||u_arm||^2`` (open, and hold the arm still while the cube drops).

``z_O`` is the cube axis closest to the world vertical (``argmax_i |a_i . e_z|``), so a cube that tumbled onto
another face still has a "top".
"""

from __future__ import annotations

import torch

from aiflow.mppi.costs.base import CostTerm, GoalTerm, WeightedCost
from aiflow.mppi.costs.terms import ContactForce

#: Franka Hand stroke: the finger distance at full opening [m]
MAX_FINGER_DISTANCE = 0.08


def quaternion_matrix(quat: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` (columns = the body's axes in the world) of unit quaternions ``(..., 4)``
    (x, y, z, w)."""
    x, y, z, w = quat.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*quat.shape[:-1], 3, 3)


def vertical_axis(quat: torch.Tensor) -> torch.Tensor:
    """The cube's axis ``(..., 3)`` closest to the world vertical, ``a_i*`` with ``i* = argmax_i |a_i . e_z|``, for
    quaternions ``(..., 4)``."""
    axes = quaternion_matrix(quat)
    index = axes[..., 2, :].abs().argmax(dim=-1)  # row 2 holds a_i . e_z
    return torch.gather(axes, -1, index[..., None, None].expand(*axes.shape[:-1], 1))[..., 0]


def symmetric_orientation_error(quat: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``phi = sum_j (1 - max_i |a_i . t_j|)`` ``(...)`` between cube orientations ``quat`` ``(..., 4)`` and target
    orientations ``target`` (broadcastable ``(..., 4)``): zero iff the axes are a signed permutation, at most
    ``3 (1 - 1/sqrt(3))``."""
    axes, targets = quaternion_matrix(quat), quaternion_matrix(target)
    cosines = (axes.transpose(-1, -2) @ targets).abs()  # [i, j] = |a_i . t_j|
    return (1 - cosines.max(dim=-2).values).sum(-1)


def gripper_opening(q: torch.Tensor) -> torch.Tensor:
    """``o = (q_8 + q_9) / d_max`` ``(...)`` from joints ``q`` ``(..., 9)`` (fingers last)."""
    return (q[..., -2] + q[..., -1]) / MAX_FINGER_DISTANCE


class HandToObject(CostTerm):
    """``||p_EE - p_O||`` ``(B, K, T)``."""

    def forward(self, rollout, controls):
        return (rollout.states["ee_pos"] - rollout.states["object_pos"]).norm(dim=-1)


class HandToInitialObject(CostTerm):
    """``||p_EE,t - p_O,0||`` ``(B, K, T)``: the hand to where the object is at the first step of the horizon, so
    that a grasp predicted inside the horizon (the object then moves with the hand) does not make drifting away
    from it free while the fingers close."""

    def forward(self, rollout, controls):
        return (rollout.states["ee_pos"] - rollout.states["object_pos"][..., :1, :]).norm(dim=-1)


class GraspTilt(CostTerm):
    """``| |z_EE . z_O| - psi |`` ``(B, K, T)``: ``psi = 1`` top grasp (tool along the cube's vertical axis),
    ``psi = 0`` side grasp (tool horizontal to it)."""

    def __init__(self, psi: float):
        super().__init__()
        if not 0.0 <= psi <= 1.0:
            raise ValueError(f"psi: expected in [0, 1] (1 top grasp, 0 side grasp), got {psi}")
        self.psi = float(psi)

    def forward(self, rollout, controls):
        tool = quaternion_matrix(rollout.states["ee_quat"])[..., 2]
        up = vertical_axis(rollout.states["object_quat"])
        return ((tool * up).sum(-1).abs() - self.psi).abs()


class GripperOpening(CostTerm):
    """``o`` ``(B, K, T)``, the cost of being open, or with ``penalise_closed`` ``1 - o``, the cost of being
    closed."""

    def __init__(self, penalise_closed: bool = False):
        super().__init__()
        self.penalise_closed = penalise_closed

    def forward(self, rollout, controls):
        opening = gripper_opening(rollout.states["q"])
        return 1 - opening if self.penalise_closed else opening


class NotHolding(CostTerm):
    """``1 - h`` ``(B, K, T)``: 1 while the grasp model holds nothing (``grasp[..., 0]``, the held flag of
    :mod:`physics.newton.gripper`), 0 while it holds the object."""

    def forward(self, rollout, controls):
        return 1.0 - rollout.states["grasp"][..., 0]


class ObjectToPose(GoalTerm):
    """``||p_O - p_P||`` ``(B, K, T)`` to a target pose ``[x, y, z, qx, qy, qz, qw]`` (shared or per problem)."""

    def __init__(self, pose):
        super().__init__(pose, (7,))

    def forward(self, rollout, controls):
        return (rollout.states["object_pos"] - self.broadcast_goal()[..., :3]).norm(dim=-1)


class ObjectOrientation(GoalTerm):
    """``phi(R_O, R_P)`` ``(B, K, T)`` (:func:`symmetric_orientation_error`) to a target pose ``(7,)``."""

    def __init__(self, pose):
        super().__init__(pose, (7,))

    def forward(self, rollout, controls):
        return symmetric_orientation_error(rollout.states["object_quat"], self.broadcast_goal()[..., 3:])


class ArmEffort(CostTerm):
    """``||u_arm||^2`` ``(B, K, T)``: the squared joint velocities of the arm (all inputs but the last)."""

    def forward(self, rollout, controls):
        return controls[..., :-1].square().sum(-1)


#: default weights (mine: the thesis does not publish its stacking weights)
STACKING_WEIGHTS = {
    "w_d": 10.0, "w_tilt": 2.0, "w_g": 1.0, "w_close": 10.0, "w_c": 0.05, "w_p": 10.0, "w_o": 10.0, "w_u": 1.0,
    "w_v": 0.1,
}  # fmt: skip


def _weights(weights: dict | None) -> dict:
    merged = {**STACKING_WEIGHTS, **(weights or {})}
    unknown = set(merged) - set(STACKING_WEIGHTS)
    if unknown:
        raise ValueError(f"weights: unknown names {sorted(unknown)}; expected some of {sorted(STACKING_WEIGHTS)}")
    return merged


def reach_cost(psi: float, contact_groups: tuple[int, ...], weights: dict | None = None) -> WeightedCost:
    """``C_reach`` (module docstring) with ``psi`` (1 top, 0 side grasp); ``contact_groups`` the column of the
    robot's contact force in the rollout."""
    w = _weights(weights)
    terms = {"distance": HandToObject(), "tilt": GraspTilt(psi), "open": GripperOpening(penalise_closed=True),
             "contact": ContactForce(contact_groups), "effort": ArmEffort()}  # fmt: skip
    weights = {"distance": w["w_d"], "tilt": w["w_tilt"], "open": w["w_g"], "contact": w["w_c"], "effort": w["w_v"]}
    return WeightedCost(terms, weights)


def pick_cost(weights: dict | None = None) -> WeightedCost:
    """``C_pick = w_close (1 - h) + w_d ||p_EE,t - p_O,0|| + w_u ||u_arm||^2`` (``h`` the held flag)."""
    w = _weights(weights)
    terms = {"hold": NotHolding(), "distance": HandToInitialObject(), "still": ArmEffort()}
    return WeightedCost(terms, {"hold": w["w_close"], "distance": w["w_d"], "still": w["w_u"]})


def preplace_cost(pose, contact_groups: tuple[int, ...], weights: dict | None = None) -> WeightedCost:
    """``C_preplace`` to the pre-place pose ``pose`` ``(7,)`` ``[x, y, z, qx, qy, qz, qw]``; ``contact_groups``
    the columns of the robot's and the object's contact forces."""
    w = _weights(weights)
    terms = {"position": ObjectToPose(pose), "orientation": ObjectOrientation(pose), "close": GripperOpening(),
             "contact": ContactForce(contact_groups), "effort": ArmEffort()}  # fmt: skip
    weights = {"position": w["w_p"], "orientation": w["w_o"], "close": w["w_g"], "contact": w["w_c"],
               "effort": w["w_v"]}  # fmt: skip
    return WeightedCost(terms, weights)


def place_cost(weights: dict | None = None) -> WeightedCost:
    """``C_place = w_close (1 - o) + w_u ||u_arm||^2``."""
    w = _weights(weights)
    return WeightedCost({"open": GripperOpening(penalise_closed=True), "still": ArmEffort()},
                        {"open": w["w_close"], "still": w["w_u"]})  # fmt: skip
