"""Planar pushing costs (Pezzato's thesis, the MPPI push experiments with a randomised simulator as the model):

``C_dist = w_t ||p_R - p_O|| + w_Op ||p_G - p_O|| + w_Or |wrap_n(psi_O - psi_G)|``,
``C_push_align = w_a (cos alpha + 1)``, ``cos alpha = (p_R - p_O).(p_G - p_O) / (||.|| ||.||)``,
``C_coll = w_c sum |F_obstacle|``.

:func:`push_cost` builds them as a :class:`~aiflow.mppi.costs.WeightedCost` and attaches a
:class:`FusedPushTerms` (all five terms in one Warp launch, :mod:`aiflow.mppi.costs.push_kernel`) that the
weighted cost uses wherever no gradient must flow into the rollout (the control path of MPPI); the torch terms
stay the reference and the autograd path.
"""

from __future__ import annotations

import torch
from torch import nn

from aiflow.mppi.costs.base import CostTerm, GoalTerm, WeightedCost
from aiflow.mppi.costs.terms import ContactForce, Distance, OrientationToGoal, PositionToGoal, euclidean_norm
from physics.protocol import Rollout

ALIGNMENT_EPS = 1e-9


class RobotToObject(Distance):
    """``||p_R - p_O||`` (the robot's reach term)."""

    def __init__(self, robot_key: str = "robot_pos", object_key: str = "object_pos"):
        super().__init__(robot_key, object_key)
        self.robot_key, self.object_key = robot_key, object_key


class PushAlignment(GoalTerm):
    """``cos(alpha) + 1``, ``cos alpha = (p_R - p_O).(p_G - p_O) / (||p_R - p_O|| ||p_G - p_O||)``: zero when the
    robot is right behind the object as seen from the goal ``p_G`` ``(2,)`` or ``(B, 2)``."""

    def __init__(self, goal, robot_key: str = "robot_pos", object_key: str = "object_pos"):
        super().__init__(goal, (2,))
        self.robot_key, self.object_key = robot_key, object_key

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        robot, obj = rollout.states[self.robot_key], rollout.states[self.object_key]
        to_robot, to_goal = robot - obj, self.broadcast_goal() - obj
        norms = euclidean_norm(to_robot) * euclidean_norm(to_goal) + ALIGNMENT_EPS
        return (to_robot * to_goal).sum(-1) / norms + 1


class FusedPushTerms(nn.Module):
    """The five push terms of :func:`push_cost` in one Warp launch: ``phi`` ``(B, K, T, 5)`` in the order
    ``[||p_R - p_O||, ||p_G - p_O||, |wrap_n(psi_O - psi_G)|, cos(alpha) + 1, sum_groups |F|]``
    (equations in :mod:`aiflow.mppi.costs.push_kernel`), equal to the torch terms to float32 rounding; forward only.

    Built from the five torch term modules (in that order: :class:`RobotToObject`, :class:`PositionToGoal` of the
    object, :class:`OrientationToGoal`, :class:`PushAlignment`, :class:`ContactForce`). It reads their goals on
    every call: a goal set on a term (``set_goal``, a new ``goal_version``) is copied into the kernel's model, and
    in-place edits of a goal are seen because the model reads the goals as views.
    """

    def __init__(self, terms: dict[str, CostTerm]):
        super().__init__()
        kinds = (RobotToObject, PositionToGoal, OrientationToGoal, PushAlignment, ContactForce)
        modules = list(terms.values())
        if len(modules) != len(kinds) or any(not isinstance(m, k) for m, k in zip(modules, kinds, strict=True)):
            raise ValueError(
                "terms: expected RobotToObject, PositionToGoal, OrientationToGoal, PushAlignment, ContactForce "
                f"in this order, got {[type(m).__name__ for m in modules]}"
            )
        reach, goal, orientation, alignment, _ = modules
        if (alignment.robot_key, alignment.object_key) != (reach.robot_key, reach.object_key) or (
            goal.key != reach.object_key
        ):
            raise ValueError("terms: robot and object keys of the five terms must agree")
        if goal.goal_shape != (2,):
            raise ValueError(f"terms: the object goal must be a planar point (2,), got {goal.goal_shape}")
        self.names = list(terms)
        self.robot_key, self.object_key, self.yaw_key = reach.robot_key, reach.object_key, orientation.key
        self._sources = tuple(modules)  # a tuple: read, not registered twice as submodules
        self._model = None
        self._model_key = None

    def _terms_model(self, contact_groups: int):
        from aiflow.mppi.costs.push_kernel import PushTermsModel

        _, goal, orientation, alignment, contact = self._sources
        groups = tuple(range(contact_groups)) if contact.groups is None else tuple(contact.groups)
        static = (groups, orientation.symmetry, str(goal.goal.device))
        versions = (id(goal), goal.goal_version, id(orientation), orientation.goal_version)
        versions += (id(alignment), alignment.goal_version)
        if self._model is None or self._model_key[0] != static:
            self._model = PushTermsModel(
                goal.goal, orientation.goal, orientation.symmetry, groups, alignment.goal, device=static[2]
            )
        elif self._model_key[1] != versions:
            self._model.set_goal(goal.goal, orientation.goal, alignment.goal)
        self._model_key = (static, versions)
        return self._model

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """``phi`` ``(B, K, T, 5)`` of a rollout ``(B, K, T)`` (``controls`` unused)."""
        return self.weighted(rollout, controls, None)

    def weighted(self, rollout: Rollout, controls: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
        """The step costs ``sum_i w_i phi_i`` ``(B, K, T)`` for ``weights`` ``(5,)`` or ``(B, 5)`` in the same launch
        (the terms are never stored); ``phi`` ``(B, K, T, 5)`` for None."""
        from aiflow.mppi.costs.push_kernel import push_terms

        states = rollout.states
        model = self._terms_model(rollout.contact_forces.shape[-1])
        return push_terms(
            model, states[self.robot_key], states[self.object_key], states[self.yaw_key], rollout.contact_forces,
            weights,
        )  # fmt: skip

    def bind(self, rollout: Rollout):
        """The weighted step costs of ``rollout`` ``(B, K, T)`` (whose buffers persist between calls, e.g. the
        recorded evaluation's) as a callable ``weights (5,) or (B, 5) -> (B, K, T)``: the launch of
        :meth:`weighted` bound once to the rollout's arrays (:class:`~aiflow.mppi.costs.push_kernel.BoundPushCost`),
        the goals read on every call as there. Forward only."""
        from aiflow.mppi.costs.push_kernel import BoundPushCost

        states = rollout.states
        contacts = rollout.contact_forces
        launch = BoundPushCost(states[self.robot_key], states[self.object_key], states[self.yaw_key], contacts)
        groups = contacts.shape[-1]

        def weighted(weights: torch.Tensor) -> torch.Tensor:
            return launch(self._terms_model(groups), weights)

        return weighted


def push_cost(
    goal_pos,
    goal_yaw: float,
    w_t: float,
    w_Op: float,
    w_Or: float,
    w_a: float,
    w_c: float,
    symmetry: int = 1,
    obstacle_groups: tuple[int, ...] = (0, 1),
    fused: bool = True,
) -> WeightedCost:
    """The thesis push cost ``C_dist + C_push_align + C_coll`` (module docstring) as a :class:`WeightedCost`.

    ``obstacle_groups`` selects the contact-force groups that count as collisions (planar push: obstacle force on
    the robot and on the object). ``fused`` attaches :class:`FusedPushTerms` (one Warp launch for the five terms on
    the no-grad control path; the torch terms remain the autograd path).
    """
    goal = torch.as_tensor(goal_pos, dtype=torch.float32)
    terms = {
        "robot_to_object": RobotToObject(),
        "object_to_goal": PositionToGoal("object_pos", goal),
        "object_orientation": OrientationToGoal(goal_yaw, symmetry=symmetry),
        "push_alignment": PushAlignment(goal),
        "collision": ContactForce(obstacle_groups),
    }
    weights = {
        "robot_to_object": w_t,
        "object_to_goal": w_Op,
        "object_orientation": w_Or,
        "push_alignment": w_a,
        "collision": w_c,
    }
    return WeightedCost(terms, weights, fused=FusedPushTerms(terms) if fused else None)
