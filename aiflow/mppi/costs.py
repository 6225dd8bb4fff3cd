"""Cost modules of named terms whose weights are (log-parameterised) tunable parameters.

A :class:`WeightedCost` computes ``c_t = sum_i w_i phi_i(x_t, v_t)`` over named terms ``phi_i``, each a small
``nn.Module`` mapping a rollout (states TensorDict ``(B, K, T)``, contact forces ``(B, K, T, C)``) and the
inputs
``(B, K, T, m)`` to an unweighted term ``(B, K, T)``. Weights are stored as ``log_weights`` ``(B, I)`` (one
row
per problem, so a tuner can evaluate B candidate weight sets in one batched rollout) or ``(I,)`` shared.

Terms of the thesis push task (spec mppi.md section 3):
``C_dist = w_t ||p_R - p_O|| + w_Op ||p_G - p_O|| + w_Or |psi_O - psi_G|``,
``C_push_align = w_a (cos alpha + 1)``, ``cos alpha = (p_R - p_O).(p_G - p_O) / (||.|| ||.||)``,
``C_coll = w_c sum |F_obstacle|``.

:func:`push_cost` also attaches a :class:`FusedPushTerms` (all five terms in one Warp launch,
:mod:`physics.push_terms`) that :class:`WeightedCost` uses wherever no gradient must flow into the rollout
(the control path of MPPI); the torch terms stay the reference and the autograd path.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from physics.protocol import Rollout

_EPS = 1e-9


def euclidean_norm(vector: torch.Tensor) -> torch.Tensor:
    """``||v||`` over the last dimension (``torch.hypot`` for planar vectors: much cheaper than ``norm`` on a
    last dimension of 2)."""
    if vector.shape[-1] == 2:
        return torch.hypot(vector[..., 0], vector[..., 1])
    return torch.linalg.vector_norm(vector, dim=-1)


def euclidean_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``||a - b||`` over the last dimension, broadcasting ``a`` and ``b``; for planar points coordinate by
    coordinate (no ``(..., 2)`` difference of strided state views)."""
    if a.shape[-1] == 2 and b.shape[-1] == 2:
        return torch.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1])
    return euclidean_norm(a - b)


def wrap_angle(angle: torch.Tensor, symmetry: int = 1) -> torch.Tensor:
    """``angle`` wrapped to ``[-pi/n, pi/n)`` for an object with n-fold rotational symmetry (n = 1: no
    symmetry)."""
    period = 2 * math.pi / symmetry
    return torch.remainder(angle + period / 2, period) - period / 2


class CostTerm(nn.Module):
    """An unweighted cost term ``phi(rollout, controls) -> (B, K, T)``."""

    def forward(
        self, rollout: Rollout, controls: torch.Tensor
    ) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError


class _GoalTerm(CostTerm):
    def __init__(self, goal: torch.Tensor):
        super().__init__()
        self.register_buffer("goal", torch.as_tensor(goal, dtype=torch.float32))

    def set_goal(self, goal: torch.Tensor) -> None:
        """Replace the goal (shape ``(d,)`` or ``(B, d)``)."""
        self.goal = torch.as_tensor(goal, dtype=self.goal.dtype, device=self.goal.device)

    def _goal(self, like: torch.Tensor) -> torch.Tensor:
        goal = self.goal
        if goal.ndim == 2:  # one goal per problem
            return goal[:, None, None]
        return goal


class PositionToGoal(_GoalTerm):
    """``||p - p_G||`` for the state entry ``key`` (e.g. the robot in motion planning, the object in
    pushing)."""

    def __init__(self, key: str, goal: torch.Tensor):
        super().__init__(goal)
        self.key = key

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        position = rollout.states[self.key]
        return euclidean_distance(position, self._goal(position))


class OrientationToGoal(_GoalTerm):
    """``|wrap(psi_O - psi_G)|`` with the object's n-fold symmetry."""

    def __init__(self, goal_yaw: float, key: str = "object_yaw", symmetry: int = 1):
        super().__init__(torch.tensor(goal_yaw))
        self.key, self.symmetry = key, symmetry

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        yaw = rollout.states[self.key]
        if yaw.shape[-1:] == (1,):
            yaw = yaw[..., 0]
        goal = self.goal[:, None, None] if self.goal.ndim == 1 else self.goal
        return wrap_angle(yaw - goal, self.symmetry).abs()


class RobotToObject(CostTerm):
    """``||p_R - p_O||``."""

    def __init__(self, robot_key: str = "robot_pos", object_key: str = "object_pos"):
        super().__init__()
        self.robot_key, self.object_key = robot_key, object_key

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        return euclidean_distance(rollout.states[self.robot_key], rollout.states[self.object_key])


class PushAlignment(_GoalTerm):
    """``cos(alpha) + 1``, ``cos alpha = (p_R - p_O).(p_G - p_O) / (||p_R - p_O|| ||p_G - p_O||)``: zero
    when the
    robot is right behind the object as seen from the goal."""

    def __init__(self, goal: torch.Tensor, robot_key: str = "robot_pos", object_key: str = "object_pos"):
        super().__init__(goal)
        self.robot_key, self.object_key = robot_key, object_key

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        robot, obj = rollout.states[self.robot_key], rollout.states[self.object_key]
        to_robot, to_goal = robot - obj, self._goal(obj) - obj
        cosine = (to_robot * to_goal).sum(-1) / (euclidean_norm(to_robot) * euclidean_norm(to_goal) + _EPS)
        return cosine + 1


class ContactForce(CostTerm):
    """``sum_c |F_c|`` over the selected contact groups (default all) of ``rollout.contact_forces``."""

    def __init__(self, groups: tuple[int, ...] | None = None):
        super().__init__()
        self.groups = groups
        # consecutive groups are a slice (a view), not a gather
        consecutive = bool(groups) and list(groups) == list(range(groups[0], groups[0] + len(groups)))
        self._slice = slice(groups[0], groups[0] + len(groups)) if consecutive else None

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        forces = rollout.contact_forces
        if self.groups is not None and len(self.groups) < forces.shape[-1]:
            forces = forces[..., self._slice] if self._slice is not None else forces[..., list(self.groups)]
        return forces.abs().sum(-1)


class CircleClearance(CostTerm):
    """Obstacle penalty from exact clearances ``d_j = ||p - c_j|| - r_j - r`` to circles ``[x, y, r_j]``:
    ``sum_j relu(margin - d_j) / margin + 1[d_j < 0]`` (a graded margin plus a step for actual collisions).

    Works on positions only, so the same term scores a Warp rollout and a torch-dynamics rollout.
    """

    def __init__(
        self, circles: torch.Tensor, robot_radius: float, margin: float = 0.1, key: str = "robot_pos"
    ):
        super().__init__()
        if margin <= 0 or robot_radius < 0:
            raise ValueError("margin must be > 0 and robot_radius >= 0")
        self.register_buffer("circles", torch.as_tensor(circles, dtype=torch.float32).reshape(-1, 3))
        self.robot_radius, self.margin, self.key = robot_radius, margin, key

    def clearance(self, position: torch.Tensor) -> torch.Tensor:
        """``d`` ``(..., J)`` for positions ``(..., 2)``."""
        # per coordinate: a broadcast (..., J, 2) difference of a strided state view is several times slower
        dx = position[..., 0, None] - self.circles[:, 0]
        dy = position[..., 1, None] - self.circles[:, 1]
        return torch.hypot(dx, dy) - (self.circles[:, 2] + self.robot_radius)

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        d = self.clearance(rollout.states[self.key])
        graded = (self.margin - d).clamp_(min=0.0).mul_(1.0 / self.margin)
        return graded.add_(d < 0).sum(-1)


class ControlEffort(CostTerm):
    """``||v_t||^2``."""

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        return (controls**2).sum(-1)


class FusedPushTerms(nn.Module):
    """The five push terms of :func:`push_cost` in one Warp launch: ``phi`` ``(B, K, T, 5)`` in the order
    ``[||p_R - p_O||, ||p_G - p_O||, |wrap_n(psi_O - psi_G)|, cos(alpha) + 1, sum_groups |F|]``
    (equations in :mod:`physics.push_terms`), equal to the torch terms to float32 rounding; forward only.

    Built from the five torch term modules (in that order: :class:`RobotToObject`, :class:`PositionToGoal`
    of the object, :class:`OrientationToGoal`, :class:`PushAlignment`, :class:`ContactForce`) and reads
    their state keys, goals (``(d,)`` shared or ``(B, d)`` per problem), symmetry and contact groups on
    every call, so ``set_goal`` on a term (or an in-place change of its goal) is seen here too.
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
        self.names = list(terms)
        self.robot_key, self.object_key, self.yaw_key = reach.robot_key, reach.object_key, orientation.key
        self._sources = tuple(modules)  # a tuple: read, not registered twice as submodules
        self._model = None
        self._model_key = None

    def _terms_model(self, contact_groups: int):
        from physics.push_terms import PushTermsModel

        _, goal, orientation, alignment, contact = self._sources
        groups = tuple(range(contact_groups)) if contact.groups is None else tuple(contact.groups)
        # the goal tensors themselves are part of the key (compared by identity; the model reads them as views,
        # so in-place changes need no rebuild, a replaced goal does)
        key = (goal.goal, orientation.goal, alignment.goal, groups, orientation.symmetry)
        cached = self._model_key
        if cached is None or any(a is not b for a, b in zip(key[:3], cached[:3], strict=True)) or key[3:] != cached[3:]:
            self._model = PushTermsModel(
                goal.goal, orientation.goal, orientation.symmetry, groups, alignment.goal, device=str(goal.goal.device)
            )
            self._model_key = key
        return self._model

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """``phi`` ``(B, K, T, 5)`` of a rollout ``(B, K, T)`` (``controls`` unused)."""
        from physics.push_terms import push_terms

        states = rollout.states
        model = self._terms_model(rollout.contact_forces.shape[-1])
        return push_terms(
            model, states[self.robot_key], states[self.object_key], states[self.yaw_key], rollout.contact_forces
        )


def _rollout_requires_grad(rollout: Rollout, controls: torch.Tensor | None) -> bool:
    if not torch.is_grad_enabled():
        return False
    if (controls is not None and controls.requires_grad) or rollout.contact_forces.requires_grad:
        return True
    return any(value.requires_grad for value in rollout.states.values(include_nested=True, leaves_only=True))


class WeightedCost(nn.Module):
    """``c_t = sum_i exp(log_w_i) phi_i``; weights are parameters stored as logs (a zero weight is floored
    at 1e-6
    so that its log stays finite and a tuner can switch the term back on).

    Parameters
    ----------
    terms : dict name -> CostTerm.
    weights : dict name -> initial weight (>= 0).
    terminal_weight : the terminal cost is ``terminal_weight * c`` evaluated at the last step (0: none).
    fused : optional module ``(rollout, controls) -> (B, K, T, I)`` that computes all terms at once (the
        columns in the order of ``terms``, e.g. :class:`FusedPushTerms`), used in place of the term modules
        whenever no gradient must flow into the rollout or the controls; the step cost is then one product
        ``c = phi @ exp(log_w)`` (per problem for ``(B, I)`` weights). Gradients with respect to the
        log-weights flow on both paths.
    """

    def __init__(
        self,
        terms: dict[str, CostTerm],
        weights: dict[str, float],
        terminal_weight: float = 0.0,
        fused: nn.Module | None = None,
    ):
        super().__init__()
        if set(terms) != set(weights):
            raise ValueError(f"weights: expected one weight per term {sorted(terms)}, got {sorted(weights)}")
        if fused is not None and list(getattr(fused, "names", terms)) != list(terms):
            raise ValueError(f"fused: its columns {fused.names} must be the terms {list(terms)} in order")
        if any(not math.isfinite(w) or w < 0 for w in weights.values()):
            raise ValueError("weights: expected finite non-negative weights")
        self.names = list(terms)
        self.terms = nn.ModuleDict(terms)
        self.log_weights = nn.Parameter(torch.log(torch.tensor([max(weights[n], 1e-6) for n in self.names])))
        self.terminal_weight = terminal_weight
        self.fused = fused

    @property
    def weights(self) -> dict[str, torch.Tensor]:
        """Current weights by name (scalars or ``(B,)``)."""
        w = self.log_weights.exp()
        return {name: w[..., i] for i, name in enumerate(self.names)}

    def set_weights(self, log_weights: torch.Tensor) -> None:
        """Replace the log-weights by ``(I,)`` or ``(B, I)`` values (e.g. B candidates of a tuner)."""
        log_weights = torch.as_tensor(log_weights, dtype=self.log_weights.dtype)
        if log_weights.shape[-1] != len(self.names) or log_weights.ndim > 2:
            raise ValueError(f"log_weights: expected (I,) or (B, I) with I={len(self.names)}")
        if not torch.all(torch.isfinite(log_weights)):
            raise ValueError("log_weights: contains NaN or inf")
        self.log_weights = nn.Parameter(log_weights.clone())

    def _use_fused(self, rollout: Rollout, controls: torch.Tensor) -> bool:
        # the fused kernel reads float32 rollouts (Warp simulators); others (e.g. float64 torch dynamics) and
        # rollouts that need gradients take the torch terms
        return (
            self.fused is not None
            and rollout.contact_forces.dtype == torch.float32
            and not _rollout_requires_grad(rollout, controls)
        )

    def term_values(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """Unweighted terms stacked ``(B, K, T, I)`` (from ``fused`` where no gradient flows into the rollout)."""
        if self._use_fused(rollout, controls):
            return self.fused(rollout, controls)
        return torch.stack([self.terms[name](rollout, controls) for name in self.names], dim=-1)

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """Step costs ``c = sum_i w_i phi_i`` ``(B, K, T)``: with ``fused`` one product ``phi @ w``
        (``(B, K T, I) @ (B or 1, I, 1)``), otherwise accumulated term by term (no stacked intermediate)."""
        weights = self.log_weights.exp()
        if self._use_fused(rollout, controls):
            terms = self.fused(rollout, controls)
            batch, samples, horizon, count = terms.shape
            product = terms.view(batch, samples * horizon, count) @ weights.view(-1, count, 1)
            return product.view(batch, samples, horizon)
        total = None
        for i, name in enumerate(self.names):
            weight = weights[:, i, None, None] if weights.ndim == 2 else weights[i]
            term = self.terms[name](rollout, controls) * weight
            total = term if total is None else total.add_(term)
        return total

    def terminal(self, rollout: Rollout) -> torch.Tensor:
        """``terminal_weight * c_{T-1}`` ``(B, K)`` (the last step's cost again, weighted)."""
        batch, samples = rollout.contact_forces.shape[:2]
        if self.terminal_weight == 0:
            return torch.zeros(batch, samples, device=rollout.contact_forces.device)
        last = Rollout(states=rollout.states[..., -1:], contact_forces=rollout.contact_forces[..., -1:, :])
        zeros = torch.zeros(batch, samples, 1, 0, device=rollout.contact_forces.device)
        return self.terminal_weight * self.forward(last, zeros)[..., 0]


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
    """Thesis push cost ``C_dist + C_push_align + C_coll`` (spec mppi.md section 3) as a
    :class:`WeightedCost`.

    ``obstacle_groups`` selects the contact-force groups that count as collisions (planar push: obstacle force
    on the robot and on the object). ``fused`` attaches :class:`FusedPushTerms` (one Warp launch for the five
    terms on the no-grad control path; the torch terms remain the autograd path).
    """
    goal = torch.as_tensor(goal_pos, dtype=torch.float32)
    terms = {
        "robot_to_object": RobotToObject(),
        "object_to_goal": PositionToGoal("object_pos", goal),
        "object_orientation": OrientationToGoal(goal_yaw, symmetry=symmetry),
        "push_alignment": PushAlignment(goal),
        "collision": ContactForce(obstacle_groups),
    }
    fused = FusedPushTerms(terms) if fused else None
    weights = {
        "robot_to_object": w_t,
        "object_to_goal": w_Op,
        "object_orientation": w_Or,
        "push_alignment": w_a,
        "collision": w_c,
    }
    return WeightedCost(terms, weights, fused=fused)
