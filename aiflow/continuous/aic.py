"""The standard Active Inference Controller (AIC) in generalised coordinates, batched over arms."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from aiflow.continuous._validation import (
    VALUE_LIMIT,
    batch_tensor,
    bounded_command,
    choice,
    goal_tensor,
    positive_float,
    positive_int,
    positive_tensor,
)
from aiflow.continuous._validation import torque_limit as _torque_limit
from aiflow.continuous.free_energy import gaussian_free_energy
from aiflow.continuous.priors import GoalPrior
from aiflow.continuous.status import ControllerStatus, clean_readings


class AIC(nn.Module):
    """Active Inference Controller with generalised motions ``mu_tilde = [mu, mu', ..., mu^(n_d)]``.

    Generative model: encoders ``y_q ~ N(mu, P_q^-1)``, velocity sensors ``y_qd ~ N(mu', P_qd^-1)`` and a state
    prior ``mu^(i+1) ~ N(f^(i)(mu), P_x,i^-1)`` (default :class:`GoalPrior`, ``f = (mu_d - mu)/tau``), so

        F = 1/2 sum_i (eps_i^T P_i eps_i - ln|P_i|).

    One control step (period ``dt``) Euler-integrates, from the *same* current beliefs and readings,

        d mu_tilde / dt = D mu_tilde - k_mu dF/d mu_tilde              (D: shift operator),
        du / dt        = -k_a (dF/dy_q + dF/dy_qd) dy/du,  dy/du = I  (= -k_a (P_q eps_q + P_qd eps_qd)),

    then clamps ``u`` to the torque limits. Evaluating the action at the pre-update beliefs is the convention that
    reproduces the authors' one-step numbers (``u(t1) = 0``); see ``tests/continuous/test_reference_numbers.py``.

    Bad input: a goal or a state of the wrong shape, non-finite or beyond ``value_limit`` raises ``ValueError``; a
    reading that is NaN, infinite or beyond ``value_limit`` is a sensor fault (that sensor leaves this step, flagged
    in :attr:`info`). An arm with every reading invalid holds: its sensory errors are zero, so ``u`` is held (a
    zero-order hold of the last command), and its belief stays at the last position, at rest. A command that is
    not finite (overflow) is replaced by the previous one: the torque is always finite and within
    ``torque_limit``; :attr:`info` reports per arm ``ok``, ``reading_invalid``, ``all_sensors_lost`` or
    ``no_valid_command``.

    Parameters
    ----------
    num_joints : n.
    order : n_d (beliefs up to ``mu^(n_d)``; 2 by default).
    dt : control period [s].
    belief_rate : k_mu.
    action_rate : k_a, a scalar or one rate per joint ``(n,)``.
    sensor_precision : scalar, ``(n,)`` or ``(2, n)`` precisions of ``y_q`` (row 0) and ``y_qd`` (row 1).
    state_precision : scalar, ``(n,)`` or ``(n_d, n)`` precisions of the state-prior errors.
    state_prior : module ``(belief (B, n_d+1, n), goal (B, n)) -> eps_x (B, n_d, n)``; default GoalPrior(tau).
    gradient : ``"closed_form"`` (fast path, only for the default GoalPrior) or ``"autograd"``.
    value_limit : largest ``|goal|`` and ``|reading|`` accepted (default 1e5).
    """

    sensor_names = ("q", "qd")

    def __init__(
        self,
        num_joints: int = 2,
        order: int = 2,
        dt: float = 1e-3,
        belief_rate: float = 200.0,
        action_rate: float | Sequence[float] | torch.Tensor = 500.0,
        sensor_precision: float | Sequence | torch.Tensor = 1.0,
        state_precision: float | Sequence | torch.Tensor = 1.0,
        tau: float = 1.0,
        torque_limit: float | Sequence[float] | None = None,
        state_prior: nn.Module | None = None,
        gradient: str = "closed_form",
        value_limit: float = VALUE_LIMIT,
    ) -> None:
        super().__init__()
        self.num_joints, self.order = positive_int(num_joints, "num_joints"), positive_int(order, "order")
        choice(gradient, ("closed_form", "autograd"), "gradient")
        self.dt = positive_float(dt, "dt")
        self.belief_rate = positive_float(belief_rate, "belief_rate")
        self.value_limit = positive_float(value_limit, "value_limit")
        if isinstance(action_rate, (int, float)):
            self.action_rate = positive_float(action_rate, "action_rate")
        else:  # one rate per joint (arms whose joints differ by orders of magnitude in inertia)
            self.register_buffer("action_rate", positive_tensor(action_rate, (num_joints,), "action_rate"))
        self.state_prior = state_prior if state_prior is not None else GoalPrior(tau)
        if gradient == "closed_form" and not isinstance(self.state_prior, GoalPrior):
            raise ValueError("gradient: 'closed_form' needs the default GoalPrior; use 'autograd' for other priors")
        self.gradient_mode = gradient
        n = num_joints
        self.log_sensor_precision = nn.Parameter(positive_tensor(sensor_precision, (2, n), "sensor_precision").log())
        self.log_state_precision = nn.Parameter(positive_tensor(state_precision, (order, n), "state_precision").log())
        self.register_buffer("torque_limit", _torque_limit(torque_limit, n))
        self.register_buffer("belief", torch.zeros(1, order + 1, n, dtype=torch.float64))
        self.register_buffer("action", torch.zeros(1, n, dtype=torch.float64))
        self.register_buffer("sensor_mask", torch.ones(1, 2, dtype=torch.float64))
        self.status = ControllerStatus(1, 2)

    # ------------------------------------------------------------------ state
    def reset(
        self,
        position: torch.Tensor,
        velocity: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
    ) -> None:
        """Start every arm with ``mu = position`` ``(B, n)``, ``mu' = velocity`` (default 0), higher orders 0 and
        ``u = action`` (default 0). The controller then computes in ``position``'s floating dtype."""
        limit, n = self.value_limit, self.num_joints
        position = batch_tensor(position, n, "position", limit=limit)
        batch = position.shape[0]
        belief = torch.zeros(batch, self.order + 1, n, dtype=position.dtype, device=position.device)
        belief[:, 0] = position
        if velocity is not None:
            belief[:, 1] = batch_tensor(velocity, n, "velocity", batch, position, limit)
        self.belief = belief
        if action is None:
            self.action = torch.zeros_like(position)
        else:
            self.action = batch_tensor(action, n, "action", batch, position, limit=None).expand(batch, -1).clone()
        self.sensor_mask = torch.ones(batch, 2, dtype=position.dtype, device=position.device)
        self.status = ControllerStatus(batch, 2, position.device)
        self.to(position.dtype)

    # ------------------------------------------------------------------ maths
    def free_energy(
        self,
        position: torch.Tensor,
        velocity: torch.Tensor | None,
        goal: torch.Tensor,
        belief: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``F`` ``(B,)`` of ``belief`` (default: the current one) for readings ``(B, n)`` and ``goal`` ``(B, n)``."""
        belief = self.belief if belief is None else belief
        factors = [
            (self.state_prior(belief, goal.expand_as(position)), self.log_state_precision, None),
            (position - belief[:, 0], self.log_sensor_precision[0], self.sensor_mask[:, 0]),
        ]
        if velocity is not None:
            factors.append((velocity - belief[:, 1], self.log_sensor_precision[1], self.sensor_mask[:, 1]))
        return gaussian_free_energy(factors)

    def gradients(
        self, position: torch.Tensor, velocity: torch.Tensor | None, goal: torch.Tensor, mode: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(dF/d mu_tilde (B, n_d+1, n), dF/dy_q (B, n), dF/dy_qd (B, n))`` at the current belief.

        ``mode`` ``"closed_form"`` or ``"autograd"`` (default: the module's setting).
        """
        mode = mode or self.gradient_mode
        goal = goal.expand_as(position)
        if velocity is None:
            velocity = self.belief[:, 1]  # no velocity sensor: zero error, zero gradient
        if mode == "autograd":
            create_graph = torch.is_grad_enabled()
            with torch.enable_grad():
                belief = self.belief.detach().requires_grad_(True)
                position_ = position.detach().requires_grad_(True)
                velocity_ = velocity.detach().requires_grad_(True)
                energy = self.free_energy(position_, velocity_, goal, belief).sum()
                return torch.autograd.grad(energy, (belief, position_, velocity_), create_graph=create_graph)
        belief = self.belief
        precision_x = torch.exp(self.log_state_precision)
        precision_y = torch.exp(self.log_sensor_precision)
        tau = self.state_prior.tau
        weighted_state = precision_x * self.state_prior(belief, goal)  # (B, n_d, n)
        weighted_q = precision_y[0] * (position - belief[:, 0]) * self.sensor_mask[:, :1]
        weighted_qd = precision_y[1] * (velocity - belief[:, 1]) * self.sensor_mask[:, 1:]
        grad = torch.zeros_like(belief)
        grad[:, :-1] = weighted_state / tau
        grad[:, 1:] = grad[:, 1:] + weighted_state
        grad[:, 0] = grad[:, 0] - weighted_q
        grad[:, 1] = grad[:, 1] - weighted_qd
        return grad, weighted_q, weighted_qd

    # ------------------------------------------------------------------ control
    def _readings(self, readings: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Checked readings ``y_q``, ``y_qd`` (None without a velocity sensor) ``(B, n)``; an invalid one is replaced
        by its prediction (zero error: that sensor leaves this step) and flagged in :attr:`status`."""
        if not isinstance(readings, Mapping) or "q" not in readings:
            raise ValueError("readings: expected a mapping with an entry 'q' (B, n) of encoder positions")
        belief = self.belief
        present = {"q": (self.num_joints, belief[:, 0])}
        if "qd" in readings:
            present["qd"] = (self.num_joints, belief[:, 1])
        clean, invalid = clean_readings(readings, present, belief[:, 0], self.value_limit)
        if invalid is not None and len(present) == 1:
            invalid = torch.cat((invalid, torch.zeros_like(invalid)), -1)
        disabled = self.sensor_mask == 0
        if len(present) == 1:  # no velocity sensor: only the encoders can be lost
            disabled[:, 1] = True
        self.status.update_readings(invalid, disabled if bool(disabled.any()) else None)
        return clean["q"], clean.get("qd")

    @property
    def info(self) -> dict[str, torch.Tensor | tuple[str, ...]]:
        """The last step's ``status`` ``(B,)`` (index into ``status_names``), ``invalid_readings`` ``(B, 2)``,
        ``all_sensors_lost`` and ``command_held`` ``(B,)`` (see :class:`~aiflow.continuous.status.ControllerStatus`)."""
        return self.status.info()

    def step(self, readings: Mapping[str, torch.Tensor], goal: torch.Tensor) -> torch.Tensor:
        """One control period: update beliefs and torque from ``readings`` (``'q'``, optional ``'qd'``, each
        ``(B, n)``) and ``goal`` ``(B, n)`` or ``(n,)``. Returns the torque ``(B, n)``, finite and within
        ``torque_limit``."""
        goal = goal_tensor(goal, self.belief[:, 0], "goal", self.value_limit)
        position, velocity = self._readings(readings)
        errors = {"q": position - self.belief[:, 0]}
        if velocity is not None:
            errors["qd"] = velocity - self.belief[:, 1]
        self.last_errors = errors  # pre-update sensory errors (used by online precision learning)
        grad, weighted_q, weighted_qd = self.gradients(position, velocity, goal)
        shift = torch.zeros_like(self.belief)
        shift[:, :-1] = self.belief[:, 1:]
        belief = self.belief + self.dt * (shift - self.belief_rate * grad)
        if not self.status._clear and bool(self.status.all_sensors_lost.any()):
            # no information: the belief holds its position at rest (it would otherwise glide to the goal)
            held = torch.zeros_like(belief)
            held[:, 0] = self.belief[:, 0]
            belief = torch.where(self.status.all_sensors_lost[:, None, None], held, belief)
        self.belief = belief
        action = self.action - self.dt * self.action_rate * (weighted_q + weighted_qd)
        action, held = bounded_command(action, self.action, self.torque_limit)
        self.status.update_command(held)
        self.action = action
        return action

    def sensory_errors(self, readings: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``{'q': y_q - mu, 'qd': y_qd - mu'}`` ``(B, n)`` each, at the current belief."""
        errors = {"q": readings["q"] - self.belief[:, 0]}
        if "qd" in readings:
            errors["qd"] = readings["qd"] - self.belief[:, 1]
        return errors
