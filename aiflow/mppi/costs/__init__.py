"""Costs by domain for MPPI over simulated rollouts.

* :mod:`aiflow.mppi.costs.base` the generic framework: :class:`CostTerm`, :class:`GoalTerm` (one way to set a
  goal on every term that has one), :class:`WeightedCost` (``c = sum_i exp(log_w_i) phi_i``, log-weights per
  problem) and :class:`CostStack` (one cost module per problem row, so the B problems of one rollout may carry
  different term sets and goals);
* :mod:`aiflow.mppi.costs.terms` generic terms (goal distance and orientation, distance between entries,
  circle clearance, contact force, effort);
* :mod:`aiflow.mppi.costs.residuals` costs as residuals of named quantities (bodies, joints, contacts, inputs),
  each with a norm and a weight, running and terminal (:class:`ResidualCost`);
* :mod:`aiflow.mppi.costs.push` the planar pushing terms and :func:`push_cost`, with their fused Warp kernel
  beside them (:mod:`aiflow.mppi.costs.push_kernel`).
"""

from aiflow.mppi.costs.base import CostStack, CostTerm, GoalTerm, WeightedCost, rollout_rows
from aiflow.mppi.costs.push import FusedPushTerms, PushAlignment, RobotToObject, push_cost
from aiflow.mppi.costs.residuals import (
    Residual,
    ResidualCost,
    body_orientation,
    body_position,
    contact_force,
    control,
    joint_position,
    joint_velocity,
)
from aiflow.mppi.costs.terms import (
    CircleClearance,
    ContactForce,
    ControlEffort,
    Distance,
    OrientationToGoal,
    PositionToGoal,
    euclidean_distance,
    euclidean_norm,
    wrap_angle,
)

__all__ = [
    "CostTerm",
    "GoalTerm",
    "WeightedCost",
    "CostStack",
    "rollout_rows",
    "PositionToGoal",
    "OrientationToGoal",
    "Distance",
    "CircleClearance",
    "ContactForce",
    "ControlEffort",
    "euclidean_norm",
    "euclidean_distance",
    "wrap_angle",
    "RobotToObject",
    "PushAlignment",
    "FusedPushTerms",
    "push_cost",
    "Residual",
    "ResidualCost",
    "body_position",
    "body_orientation",
    "joint_position",
    "joint_velocity",
    "contact_force",
    "control",
]
