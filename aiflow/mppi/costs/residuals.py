"""Costs as residuals (as in MuJoCo MPC): named quantities of a simulated rollout, each with a norm and a weight.

A residual ``r_i`` is a vector of a quantity minus its target: a body's position (some axes) or orientation, a
joint's position (optionally wrapped to ``[-pi, pi)``) or velocity, a contact group's force, an input. With norms
``n_i`` and weights ``w_i`` (running) and ``w^T_i`` (terminal), for a rollout of states ``x_1 .. x_T`` under
inputs ``u_0 .. u_{T-1}``:

    c_t = sum_i w_i n_i(r_i(x_{t+1}, u_t))        (B, K, T)
    c_T = sum_i w^T_i n_i(r_i(x_T))               (B, K)     (input residuals are zero at the end)

Norms of ``r`` ``(..., d)``: ``"quadratic"`` ``||r||^2 / 2``, ``"l2"`` ``||r||``, ``"smooth"``
``sqrt(||r||^2 + p^2) - p`` (quadratic near zero, linear far away; ``p = scale``), ``"l1"`` ``sum_j |r_j|``.

Weights are parameters stored as logs (``log_weights`` ``(I,)`` or ``(B, I)``, ``log_terminal_weights`` ``(I,)``;
a zero weight is floored at 1e-6), so a gradient of any loss of the costs reaches them (``aiflow.learn``'s
tuners, the live view's sliders); :class:`ResidualCost` has the interface of
:class:`aiflow.mppi.costs.WeightedCost` (``names``, ``weights``, ``set_weights``, ``term_values``) and works with
:class:`aiflow.mppi.MPPI` and :class:`aiflow.mppi.M3P2I` (one module per mode in a
:class:`~aiflow.mppi.costs.CostStack`).

Names are resolved once, against the simulator (a :class:`physics.newton.model.ModelWorlds` or any simulator
with ``body_index``, ``coordinates``, ``velocities``, ``contact_groups`` and ``control_spec``); a name that does not
exist raises ``ValueError`` with the names that do.

Quick start::

    cost = ResidualCost(sim, [
        joint_position("cart_to_pole1", 0.0, weight=10.0, wrap=True, terminal_weight=50.0),
        joint_velocity("slider_to_cart", weight=0.1),
        control(weight=1e-3),
    ])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from aiflow.mppi.costs.terms import wrap_angle
from physics.protocol import Rollout

__all__ = [
    "NORMS",
    "QUANTITIES",
    "Residual",
    "ResidualCost",
    "body_orientation",
    "body_position",
    "contact_force",
    "control",
    "joint_position",
    "joint_velocity",
]

QUANTITIES = ("body_pos", "body_quat", "joint_pos", "joint_vel", "contact", "control")
NORMS = ("quadratic", "l2", "smooth", "l1")
_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Residual:
    """One residual: ``quantity`` (one of ``QUANTITIES``) of the body, joint, contact group or input named
    ``of`` (``None`` for ``control``: every input), minus ``target``; ``axes`` keeps some components of a body
    position (``"xz"``); ``wrap`` wraps a joint angle's difference to ``[-pi, pi)``; ``norm`` (one of
    ``NORMS``, ``scale`` for ``"smooth"``); running ``weight`` and ``terminal_weight`` (>= 0); ``name``
    (default ``quantity:of``)."""

    quantity: str
    of: str | None = None
    target: float | tuple[float, ...] = 0.0
    norm: str = "quadratic"
    weight: float = 1.0
    terminal_weight: float = 0.0
    axes: str = "xyz"
    wrap: bool = False
    scale: float = 0.1
    name: str | None = None

    def __post_init__(self) -> None:
        if self.quantity not in QUANTITIES:
            raise ValueError(f"residual quantity: expected one of {QUANTITIES}, got {self.quantity!r}")
        if self.norm not in NORMS:
            raise ValueError(f"residual {self.label!r}: norm expected one of {NORMS}, got {self.norm!r}")
        for key in ("weight", "terminal_weight"):
            value = getattr(self, key)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"residual {self.label!r}: {key} expected a finite number >= 0, got {value!r}")
        if not self.scale > 0:
            raise ValueError(f"residual {self.label!r}: scale expected > 0, got {self.scale!r}")
        if not self.axes or any(axis not in _AXES for axis in self.axes):
            raise ValueError(f"residual {self.label!r}: axes expected letters of 'xyz', got {self.axes!r}")
        if self.quantity != "control" and self.of is None:
            raise ValueError(f"residual {self.quantity!r}: expected the name of its body, joint or group in of=")

    @property
    def label(self) -> str:
        """``name``, or ``quantity:of``."""
        return self.name or (self.quantity if self.of is None else f"{self.quantity}:{self.of}")


def body_position(body: str, target, axes: str = "xyz", **options) -> Residual:
    """``p_body[axes] - target`` [m] (the body frame's origin)."""
    return Residual("body_pos", body, tuple(float(v) for v in torch.as_tensor(target).reshape(-1)), axes=axes,
                    **options)  # fmt: skip


def body_orientation(body: str, target=(0.0, 0.0, 0.0, 1.0), **options) -> Residual:
    """The vector part of ``q_target^-1 q_body`` (sign fixed by its scalar part), ``sin(theta / 2)`` times the
    rotation axis of the body's error rotation ``theta``: zero at the target, 1 at a half turn."""
    return Residual("body_quat", body, tuple(float(v) for v in target), **options)


def joint_position(joint: str, target=0.0, wrap: bool = False, **options) -> Residual:
    """``q_joint - target`` (wrapped to ``[-pi, pi)`` with ``wrap``: an angle of a continuous joint)."""
    return Residual("joint_pos", joint, target, wrap=wrap, **options)


def joint_velocity(joint: str, target=0.0, **options) -> Residual:
    """``qd_joint - target``."""
    return Residual("joint_vel", joint, target, **options)


def contact_force(group: str, **options) -> Residual:
    """The contact group's force [N] (target 0)."""
    return Residual("contact", group, 0.0, **options)


def control(of: str | None = None, target=0.0, **options) -> Residual:
    """``u - target`` of the input ``of`` (default every input)."""
    return Residual("control", of, target, **options)


def _quaternion_error(quat: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Vector part of ``conj(target) * quat`` ``(..., 3)`` (x, y, z, w), with the sign of its scalar part."""
    target_xyz, target_w = -target[:3], target[3]
    xyz, w = quat[..., :3], quat[..., 3:]
    vector = target_w * xyz + w * target_xyz + torch.linalg.cross(target_xyz.expand_as(xyz), xyz)
    scalar = target_w * w - (target_xyz * xyz).sum(-1, keepdim=True)
    return torch.where(scalar < 0, -vector, vector)


def _norm(residual: torch.Tensor, norm: str, scale: float) -> torch.Tensor:
    """``n(r)`` of ``r`` ``(..., d)`` -> ``(...)`` (module docstring)."""
    if norm == "l1":
        return residual.abs().sum(-1)
    square = residual.square().sum(-1)
    if norm == "quadratic":
        return 0.5 * square
    if norm == "l2":
        return square.clamp_min(1e-12).sqrt()
    return (square + scale * scale).sqrt() - scale


class ResidualCost(nn.Module):
    """The residual cost of ``residuals`` over rollouts of ``simulator`` (module docstring): step costs
    ``(B, K, T)`` and ``terminal`` ``(B, K)``.

    Parameters
    ----------
    simulator : resolves the names (bodies, joints, contact groups, inputs) once; not kept.
    residuals : the :class:`Residual` terms (distinct labels).
    """

    def __init__(self, simulator, residuals: Sequence[Residual]):
        super().__init__()
        residuals = list(residuals)
        if not residuals or any(not isinstance(r, Residual) for r in residuals):
            raise ValueError("residuals: expected a non-empty sequence of Residual terms")
        labels = [r.label for r in residuals]
        if len(set(labels)) != len(labels):
            raise ValueError(f"residuals: expected distinct names, got {labels}")
        self.residuals, self.names = residuals, labels
        self._index = [self._resolve(simulator, r) for r in residuals]
        self._targets = [torch.as_tensor(r.target, dtype=torch.float32).reshape(-1) for r in residuals]
        for r, target, index in zip(residuals, self._targets, self._index, strict=True):
            width = 4 if r.quantity == "body_quat" else len(index[1]) if isinstance(index, tuple) else None
            if width is not None and target.numel() not in (1, width):
                raise ValueError(f"residual {r.label!r}: target expected 1 or {width} values, got {target.numel()}")
        self.log_weights = nn.Parameter(torch.tensor([max(r.weight, 1e-6) for r in residuals]).log())
        self.log_terminal_weights = nn.Parameter(torch.tensor([max(r.terminal_weight, 1e-6) for r in residuals]).log())
        self.register_buffer("_terminal_active", torch.tensor([r.terminal_weight > 0 for r in residuals]))

    @staticmethod
    def _resolve(simulator, residual: Residual):
        """The columns a residual reads: ``(body row, axes)``, a slice of ``q`` / ``qd`` / the inputs, or a contact
        group's column; unknown names raise with the known ones."""
        quantity, name = residual.quantity, residual.of
        try:
            if quantity == "body_pos":
                return simulator.body_index(name), [_AXES[a] for a in residual.axes]
            if quantity == "body_quat":
                return simulator.body_index(name)
            if quantity == "joint_pos":
                return simulator.coordinates(name)
            if quantity == "joint_vel":
                return simulator.velocities(name)
            if quantity == "contact":
                return simulator.contact_group_indices([name])[0]
        except AttributeError as error:
            raise ValueError(f"residual {residual.label!r}: the simulator names no {quantity} ({error})") from error
        except ValueError as error:
            raise ValueError(f"residual {residual.label!r}: {error}") from error
        names = list(simulator.control_spec.names)
        if name is None:
            return slice(0, len(names))
        if name not in names:
            raise ValueError(f"residual {residual.label!r}: input {name!r} unknown; inputs are {names}")
        return slice(names.index(name), names.index(name) + 1)

    # ------------------------------------------------------------------ weights (WeightedCost's interface)
    @property
    def weights(self) -> dict[str, torch.Tensor]:
        """Current running weights by name (scalars or ``(B,)``)."""
        w = self.log_weights.exp()
        return {name: w[..., i] for i, name in enumerate(self.names)}

    @property
    def terminal_weights(self) -> dict[str, torch.Tensor]:
        """Current terminal weights by name (0 where the residual has no terminal term)."""
        w = self.log_terminal_weights.exp() * self._terminal_active
        return {name: w[i] for i, name in enumerate(self.names)}

    def set_weights(self, log_weights: torch.Tensor) -> None:
        """Replace the running log-weights by ``(I,)`` or ``(B, I)`` values (e.g. B candidates of a tuner)."""
        log_weights = torch.as_tensor(log_weights, dtype=self.log_weights.dtype)
        if log_weights.shape[-1:] != (len(self.names),) or log_weights.ndim > 2:
            raise ValueError(f"log_weights: expected (I,) or (B, I) with I={len(self.names)}")
        if not bool(torch.isfinite(log_weights).all()):
            raise ValueError("log_weights: contains NaN or inf")
        self.log_weights = nn.Parameter(log_weights.clone())

    def set_terminal_weights(self, weights: Sequence[float] | torch.Tensor) -> None:
        """Replace the terminal weights by ``(I,)`` values >= 0 (a zero switches a residual's terminal term off,
        a positive one on), e.g. from a live slider."""
        weights = torch.as_tensor(weights, dtype=self.log_terminal_weights.dtype)
        if weights.shape != (len(self.names),) or not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
            raise ValueError(f"weights: expected {len(self.names)} finite terminal weights >= 0, got {weights}")
        with torch.no_grad():
            self.log_terminal_weights.copy_(weights.clamp_min(1e-6).log())
        self._terminal_active.copy_(weights > 0)

    # ------------------------------------------------------------------ evaluation
    def _residual(self, i: int, rollout: Rollout, controls: torch.Tensor | None) -> torch.Tensor:
        """``r_i`` ``(B, K, T, d)`` (``controls`` None: the end of the rollout, input residuals zero)."""
        r, index = self.residuals[i], self._index[i]
        states = rollout.states
        target = self._targets[i].to(rollout.contact_forces.device)
        if r.quantity == "body_pos":
            body, axes = index
            return states["body_pos"][..., body, axes] - target
        if r.quantity == "body_quat":
            return _quaternion_error(states["body_quat"][..., index, :], target)
        if r.quantity == "joint_pos":
            difference = states["q"][..., index] - target
            return wrap_angle(difference) if r.wrap else difference
        if r.quantity == "joint_vel":
            return states["qd"][..., index] - target
        if r.quantity == "contact":
            return rollout.contact_forces[..., index : index + 1]
        if controls is None:
            return torch.zeros(*rollout.contact_forces.shape[:-1], 1, device=rollout.contact_forces.device)
        return controls[..., index] - target

    def term_values(self, rollout: Rollout, controls: torch.Tensor | None) -> torch.Tensor:
        """Unweighted terms ``n_i(r_i)`` stacked ``(B, K, T, I)``."""
        return torch.stack(
            [_norm(self._residual(i, rollout, controls), r.norm, r.scale) for i, r in enumerate(self.residuals)],
            dim=-1,
        )

    def forward(self, rollout: Rollout, controls: torch.Tensor) -> torch.Tensor:
        """Step costs ``c_t = sum_i w_i n_i(r_i(x_{t+1}, u_t))`` ``(B, K, T)``."""
        terms = self.term_values(rollout, controls)
        weights = self.log_weights.exp()
        if weights.ndim == 2:  # one row per problem
            return (terms * weights[:, None, None, :]).sum(-1)
        return terms @ weights

    def terminal(self, rollout: Rollout) -> torch.Tensor:
        """``c_T = sum_i w^T_i n_i(r_i(x_T))`` ``(B, K)`` (zero if no residual has a terminal weight)."""
        batch, samples = rollout.contact_forces.shape[:2]
        if not bool(self._terminal_active.any()):
            return torch.zeros(batch, samples, device=rollout.contact_forces.device)
        last = Rollout(states=rollout.states[..., -1:], contact_forces=rollout.contact_forces[..., -1:, :])
        weights = self.log_terminal_weights.exp() * self._terminal_active
        return (self.term_values(last, None) @ weights)[..., 0]
