"""The unbiased Active Inference Controller (u-AIC): explicit action belief, no goal in the state prior."""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence

import torch
from torch import nn

from aiflow.continuous._validation import batch_tensor, bounded_command, goal_tensor
from aiflow.continuous._validation import torque_limit as _torque_limit
from aiflow.continuous.estimator import StateEstimator
from aiflow.continuous.free_energy import Factor, gaussian_energy, gaussian_free_energy
from aiflow.continuous.priors import ActionPrior, PIDPrior


class UAIC(StateEstimator):
    """u-AIC with generative model ``p(u | x) p(y | x) p(x)`` (times optional action priors ``p(u)``):

        F = 1/2 (eps_y^T P_y eps_y + eps_x^T P_x eps_x + sum_j eps_u,j^T P_u,j eps_u,j - ln|P_y P_x prod_j P_u,j|),
        eps_y = y - g(mu_x),  eps_x = mu_x - x_hat,  eps_u,0 = mu_u - f*(mu_x, mu_g),  eps_u,j = mu_u - target_j.

    One control period: (1) predict ``x_hat`` from the previous belief and descend ``F`` in ``mu_x``
    (:class:`StateEstimator`; the goal never enters this step, hence no goal bias), (2) advance the clamped
    integral of ``f*`` with the new belief, (3) descend ``F`` in ``mu_u``: as ``F`` is quadratic in ``mu_u`` the
    step ``mu_u -= dF/dmu_u / sum_j P_u,j`` (``action_step = 1``) lands on the minimiser
    ``mu_u = sum_j P_u,j target_j / sum_j P_u,j`` (with f* alone: ``mu_u = f*``); ``action_step < 1`` is the
    plain gradient flow ``d mu_u/dt = -k_u dF/dmu_u`` with ``k_u dt = action_step / sum_j P_u,j``. The applied
    torque is ``mu_u`` clamped to ``torque_limit``.

    Bad input (see also :class:`StateEstimator`): a goal or velocity reference of the wrong shape, non-finite or
    beyond ``value_limit`` raises ``ValueError``. An arm that has lost every sensor holds: its belief keeps the last
    position with zero velocity, the integral of f* stops (f* sees the held position as its goal) and the last
    valid command is held (a zero-order hold: at a set point it is the gravity load the controller had found, so the
    arm stays where it was; a push towards a goal it can no longer see would be blind). A command that is not
    finite (an overflow) is replaced by the previous one as well: the torque is always finite and within
    ``torque_limit``; ``info`` reports ``all_sensors_lost`` / ``no_valid_command`` per arm.

    With the default f* (``PIDPrior`` with the authors' gains), ``q = mu = (-pi/2, 0)`` and goal ``(-0.2, 0.3)``, the
    first command is ``u = (342.7676, 75.015)``.

    Parameters
    ----------
    controller : the f* prior (default :class:`PIDPrior`).
    action_priors : extra :class:`ActionPrior` factors (feed-forward, control cost, smoothing).
    action_step : see above.
    torque_limit : scalar or ``(n,)``.
    action_informs_belief : if True the f* factor also enters the belief gradient (off by default: it would pull
        the belief towards configurations that explain the current action).
    **estimator_options : the parameters of :class:`StateEstimator`.
    """

    def __init__(
        self,
        num_joints: int = 2,
        dt: float = 1e-3,
        controller: ActionPrior | None = None,
        action_priors: Sequence[ActionPrior] = (),
        action_step: float = 1.0,
        torque_limit: float | Sequence[float] | None = None,
        action_informs_belief: bool = False,
        **estimator_options,
    ) -> None:
        super().__init__(num_joints=num_joints, dt=dt, **estimator_options)
        if isinstance(action_step, bool) or not isinstance(action_step, numbers.Real) or not 0 < action_step <= 1:
            raise ValueError(f"action_step: expected a value in (0, 1], got {action_step!r}")
        self.controller = controller if controller is not None else PIDPrior(num_joints)
        self.action_priors = nn.ModuleList(list(action_priors))
        for name, prior in (("controller", self.controller), *(("action_priors", p) for p in self.action_priors)):
            if not isinstance(prior, ActionPrior) or tuple(prior.log_precision.shape) != (num_joints,):
                raise ValueError(f"{name}: expected ActionPrior factors over {num_joints} joints, got {prior!r}")
        self.action_step = float(action_step)
        self.action_informs_belief = bool(action_informs_belief)
        self.register_buffer("torque_limit", _torque_limit(torque_limit, num_joints))
        self.register_buffer("action", torch.zeros(1, num_joints, dtype=torch.float64))
        self.to(torch.float64)

    def reset(
        self, position: torch.Tensor, velocity: torch.Tensor | None = None, action: torch.Tensor | None = None
    ) -> None:
        """Start every arm at ``mu = position`` ``(B, n)``, ``mu' = velocity`` (default 0), ``mu_u = action``
        (default 0), and clear the action priors' integrators."""
        super().reset(position, velocity)
        batch, like = self.belief.shape[0], self.belief[:, 0]
        self.action = (
            torch.zeros_like(like)
            if action is None
            else batch_tensor(action, self.num_joints, "action", batch, like, None).expand(batch, -1).clone()
        )
        for prior in self.factors():
            prior.reset(batch, self.belief.dtype, self.belief.device)

    def factors(self) -> list[ActionPrior]:
        """The action factors: ``[f*, *action_priors]``."""
        return [self.controller, *self.action_priors]

    def _targets(
        self, belief: torch.Tensor, goal: torch.Tensor, velocity_goal: torch.Tensor | None
    ) -> list[torch.Tensor]:
        targets = [self.controller.target(belief, goal, self.action, velocity_goal)]
        targets += [prior.target(belief, goal, self.action) for prior in self.action_priors]
        return targets

    def action_factors(self, action: torch.Tensor, targets: Sequence[torch.Tensor]) -> list[Factor]:
        """The action factors of ``F``: ``(mu_u - target_j, ln P_u,j)`` per action prior."""
        priors = self.factors()
        return [(action - target, prior.log_precision, None) for prior, target in zip(priors, targets, strict=True)]

    def action_energy(self, action: torch.Tensor, targets: Sequence[torch.Tensor]) -> torch.Tensor:
        """``1/2 sum_j (eps_u,j^T P_u,j eps_u,j - ln|P_u,j|)`` ``(B,)``."""
        return gaussian_free_energy(self.action_factors(action, targets))

    def free_energy(
        self,
        readings: Mapping[str, torch.Tensor],
        goal: torch.Tensor,
        belief: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
        velocity_goal: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Full ``F`` ``(B,)`` at ``belief``, ``action`` (defaults: the current ones)."""
        belief = self.belief if belief is None else belief
        action = self.action if action is None else action
        goal = goal.expand_as(belief[:, 0])
        targets = self._targets(belief, goal, velocity_goal)
        return gaussian_free_energy(self.perception_factors(readings, belief) + self.action_factors(action, targets))

    def action_gradient(self, targets: Sequence[torch.Tensor], mode: str | None = None) -> torch.Tensor:
        """``dF / d mu_u`` ``(B, n)``: ``sum_j P_u,j (mu_u - target_j)`` (closed form) or by autograd."""
        mode = mode or self.gradient_mode
        if mode == "autograd":
            create_graph = torch.is_grad_enabled()
            with torch.enable_grad():
                action = self.action.detach().requires_grad_(True)
                (grad,) = torch.autograd.grad(
                    self.action_energy(action, targets).sum(), action, create_graph=create_graph
                )
            return grad
        grad = torch.zeros_like(self.action)
        for prior, target in zip(self.factors(), targets, strict=True):
            grad = grad + torch.exp(prior.log_precision) * (self.action - target)
        return grad

    def belief_gradient(self, readings, belief, mode=None):
        """``dF_x/dmu_x`` ``(B, 2, n)``, plus ``d/dmu_x 1/2 P_u |mu_u - f*(mu_x)|^2`` when ``action_informs_belief``."""
        grad = super().belief_gradient(readings, belief, mode)
        if not self.action_informs_belief:
            return grad
        with torch.enable_grad():
            belief_ = belief.detach().requires_grad_(True)
            target = self.controller.target(belief_, self._goal, self.action, self._velocity_goal)
            energy = gaussian_energy(self.action - target, self.controller.log_precision).sum()
            (extra,) = torch.autograd.grad(energy, belief_)
        return grad + extra

    def step(
        self, readings: Mapping[str, torch.Tensor], goal: torch.Tensor, velocity_goal: torch.Tensor | None = None
    ) -> torch.Tensor:
        """One control period from ``readings`` (name -> ``(B, m_s)``) towards ``goal`` ``(B, n)`` or ``(n,)``
        (optional velocity reference, same shapes). Returns the torque ``mu_u`` ``(B, n)``, finite and within
        ``torque_limit``."""
        like = self.belief[:, 0]
        goal = goal_tensor(goal, like, "goal", self.value_limit)
        if velocity_goal is not None:
            velocity_goal = goal_tensor(velocity_goal, like, "velocity_goal", self.value_limit)
        belief = self.update(readings, self.action)
        lost = None
        if not self.status._clear and bool(self.status.all_sensors_lost.any()):
            lost = self.status.all_sensors_lost[:, None]  # hold: the integral stops (e = mu_g - mu = 0)
            goal = torch.where(lost, belief[:, 0], goal)
            velocity_goal = None if velocity_goal is None else torch.where(lost, 0.0, velocity_goal)
        self.__dict__["_goal"], self.__dict__["_velocity_goal"] = goal, velocity_goal  # plain attributes, fast
        self.controller.integrate(belief, goal)
        targets = self._targets(belief, goal, velocity_goal)
        if not self.action_priors and self.action_step == 1.0 and self.gradient_mode == "closed_form":
            action = targets[0]  # the Newton step on the single factor lands exactly on f*
        else:
            total_precision = sum(torch.exp(prior.log_precision) for prior in self.factors())
            action = self.action - self.action_step * self.action_gradient(targets) / total_precision
        if lost is not None:
            action = torch.where(lost, self.action, action)  # zero-order hold of the last command
        action, held = bounded_command(action, self.action, self.torque_limit)
        self.status.update_command(held)
        self._buffers["action"] = action  # the buffer, without nn.Module.__setattr__ (hot 1 kHz path)
        return action
