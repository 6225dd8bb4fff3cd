"""End-to-end tuning of the u-AIC by gradient descent through simulated reaching episodes (backprop through time).

The tuned quantities are the gains of the action prior ``f*`` (a :class:`~aiflow.continuous.PIDPrior`) and the
log-precisions of the perception half (sensors ``P_s`` and state prediction ``P_x``). Gains are stored as logs of
their magnitudes on the sign pattern of the initial gain,

    K = sign(K_0) * exp(log|K|)   on the entries where K_0 != 0 (the others stay 0),

so they stay positive (never change sign) and the structure of the reference controller (the authors'
``K_d = [[100, 0], [20, 0]]``) is kept. Precisions are already stored as logs by the estimator.

One training step simulates a batch of ``B`` reaching episodes at once (randomised starts and goals, fresh sensor
noise), closed loop ``y -> u-AIC -> saturated torque -> TwoLinkArm``, differentiably in torch, and descends

    L = E_track + lambda * E_os,
    E_track = mean_{t, b, j} (q_t,b,j - q_g,b,j)^2                                   (tracking_rmse = sqrt(E_track)),
    E_os    = mean_{b, j} (max_t relu(s_b,j (q_t,b,j - q_g,b,j)))^2,  s = sign(q_g - q_0)   (overshoot = sqrt(E_os)),

i.e. the mean squared joint error to the goal over the episode plus ``lambda`` times the mean square of the peak
excursion beyond the goal in the direction of motion (per arm and joint). The gradient is the exact one of the
simulated episode (full backprop through time over the ``T`` control steps).

Non-smooth parts of the loop:

* Torque saturation is an actuator model, smooth: ``u = u_max tanh(mu_u / u_max)`` (used in training *and*
  evaluation, so default and tuned gains are compared on the same plant); a hard clamp would have a zero gradient
  whenever it binds, which is most of the start of a reach.
* The anti-windup clamp of the PID integral ``I_k = clip(I_{k-1} + e_k, -I_max, I_max)`` is kept exact: its
  derivative (1 inside, 0 when saturated) is the true derivative of the controller (a saturated integral does not
  depend on the past errors), so no straight-through surrogate is needed; ``K_i`` still receives the gradient
  ``dL/dK_i = sum_k dL/du_k I_k^T``. The integral is kept in the autograd graph
  (:class:`DifferentiablePIDPrior`), unlike the inference-time :class:`~aiflow.continuous.PIDPrior`.
* ``max_t`` in ``E_os`` has the sub-gradient at the peak.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import lightning as L
import torch
from torch import nn
from torch.nn.utils import parametrize
from torch.utils.data import DataLoader, TensorDataset

from aiflow.continuous import UAIC, PIDPrior
from physics.arm2dof import ArmModel, ArmState, TwoLinkArm

#: the PID gains that are tuned (attributes of :class:`~aiflow.continuous.PIDPrior`)
GAIN_NAMES = ("proportional_gain", "integral_gain", "derivative_gain")


class SignedLogGain(nn.Module):
    """Parametrisation ``K = sign(K_0) * exp(theta)`` on the support of ``K_0`` (0 elsewhere).

    ``forward(theta (n, n)) -> K (n, n)``; ``right_inverse(K (n, n)) -> theta = log|K|`` (0 off the support).
    Registered with :func:`torch.nn.utils.parametrize.register_parametrization`, the stored parameter is
    ``theta`` and every gain on the support stays non-zero with the sign of the reference gain ``K_0``.
    """

    def __init__(self, reference: torch.Tensor) -> None:
        super().__init__()
        if not torch.isfinite(reference).all():
            raise ValueError("reference: expected a finite gain matrix")
        if not (reference != 0).any():
            raise ValueError("reference: expected at least one non-zero gain (an all-zero gain cannot be tuned)")
        self.register_buffer("sign", torch.sign(reference.detach()).clone())

    def forward(self, log_magnitude: torch.Tensor) -> torch.Tensor:
        """``K = sign(K_0) exp(theta)`` ``(n, n)``."""
        return self.sign * torch.exp(log_magnitude)

    def right_inverse(self, gain: torch.Tensor) -> torch.Tensor:
        """``theta = log|K|`` on the support of ``K_0`` (0 elsewhere); raises ValueError off the sign pattern."""
        if ((gain != 0) != (self.sign != 0)).any() or (torch.sign(gain) != self.sign).any():
            raise ValueError("gain: expected the sign pattern of the reference gain")
        return torch.where(self.sign != 0, gain.abs().clamp_min(1e-300).log(), torch.zeros_like(gain))


class DifferentiablePIDPrior(PIDPrior):
    """:class:`~aiflow.continuous.PIDPrior` whose integral state stays in the autograd graph:

        I_k = clip(I_{k-1} + (mu_g - mu_k), -I_max, I_max),   integral (B, n),

    so that backprop through an episode reaches the past beliefs through the integral (the inference-time prior
    detaches it). Build one from an existing prior with :meth:`from_prior`.
    """

    @classmethod
    def from_prior(cls, prior: PIDPrior) -> DifferentiablePIDPrior:
        """A copy of ``prior`` (same gains, limits, precision) with the differentiable integral."""
        if not isinstance(prior, PIDPrior):
            raise ValueError(f"prior: expected a PIDPrior, got {type(prior).__name__}")
        n = prior.integral_limit.shape[0]
        new = cls(
            n,
            proportional_gain=prior.proportional_gain.detach(),
            integral_gain=prior.integral_gain.detach(),
            derivative_gain=prior.derivative_gain.detach(),
            integral_limit=prior.integral_limit,
            precision=prior.log_precision.detach().exp(),
        )
        return new.to(dtype=prior.integral_limit.dtype, device=prior.integral_limit.device)

    def integrate(self, belief: torch.Tensor, goal: torch.Tensor) -> None:
        """``I_k = clip(I_{k-1} + (mu_g - mu_k), -I_max, I_max)``, kept in the autograd graph."""
        total = self.integral + (goal - belief[:, 0])
        self.integral = torch.clamp(total, -self.integral_limit, self.integral_limit)


def saturate(action: torch.Tensor, torque_limit: torch.Tensor | None) -> torch.Tensor:
    """Smooth actuator saturation ``u = u_max tanh(mu_u / u_max)`` ``(B, n)``; identity when ``torque_limit`` is
    None."""
    if torque_limit is None:
        return action
    return torque_limit * torch.tanh(action / torque_limit)


def simulate_reaching(
    controller: UAIC,
    arm: TwoLinkArm,
    start: torch.Tensor,
    goal: torch.Tensor,
    steps: int,
    noise: torch.Tensor,
    torque_limit: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Closed-loop reaching of ``B`` arms from rest at ``start`` ``(B, n)`` towards ``goal`` ``(B, n)``:

        y_k = [q_k, qd_k] + noise_k,  mu_u,k = uAIC(y_k, q_g),  u_k = saturate(mu_u,k),  x_{k+1} = arm(x_k, u_k).

    ``noise`` ``(T, 2, B, n)`` is the sensor noise (position, velocity) per step (pre-sampled so that several
    controllers can be compared on the same noise). Differentiable in the controller's parameters when grad is
    enabled. Returns ``q``, ``belief``, ``torque`` ``(T, B, n)`` (the state after each step).
    """
    batch, n = start.shape
    if tuple(goal.shape) != (batch, n):
        raise ValueError(f"goal: expected shape {(batch, n)} like start, got {tuple(goal.shape)}")
    if tuple(noise.shape) != (steps, 2, batch, n):
        raise ValueError(f"noise: expected shape {(steps, 2, batch, n)}, got {tuple(noise.shape)}")
    state = ArmState(start, torch.zeros_like(start))
    controller.reset(start)
    positions, beliefs, torques = [], [], []
    for k in range(steps):
        readings = {"q": state.q + noise[k, 0], "qd": state.qd + noise[k, 1]}
        torque = saturate(controller.step(readings, goal), torque_limit)
        state = arm.integrate(state, torque)
        positions.append(state.q)
        beliefs.append(controller.belief[:, 0])
        torques.append(torque)
    return {"q": torch.stack(positions), "belief": torch.stack(beliefs), "torque": torch.stack(torques)}


def reaching_loss(
    position: torch.Tensor, goal: torch.Tensor, start: torch.Tensor, overshoot_weight: float = 10.0
) -> dict[str, torch.Tensor]:
    """Loss terms of a batch of reaches, ``position`` ``(T, B, n)``, ``goal`` and ``start`` ``(B, n)``:

        tracking_rmse = sqrt(mean_{t,b,j} (q - q_g)^2),
        overshoot     = sqrt(mean_{b,j} (max_t relu(sign(q_g - q_0) (q - q_g)))^2)   [rad],
        loss          = tracking_rmse^2 + overshoot_weight * overshoot^2.

    Returns 0-d tensors ``tracking_rmse``, ``overshoot``, ``loss``.
    """
    if position.ndim != 3 or tuple(position.shape[1:]) != tuple(goal.shape) or goal.shape != start.shape:
        raise ValueError(
            f"position/goal/start: expected (T, B, n)/(B, n)/(B, n), got "
            f"{tuple(position.shape)}/{tuple(goal.shape)}/{tuple(start.shape)}"
        )
    error = position - goal
    tracking = error.square().mean()
    peak = torch.relu(torch.sign(goal - start) * error).amax(0)  # (B, n)
    overshoot = peak.square().mean()
    return {
        "tracking_rmse": _safe_sqrt(tracking),
        "overshoot": _safe_sqrt(overshoot),
        "loss": tracking + overshoot_weight * overshoot,
    }


def _safe_sqrt(value: torch.Tensor) -> torch.Tensor:
    """``sqrt`` with value and gradient 0 at 0 (``sqrt'(0)`` is infinite: no overshoot at all is common)."""
    positive = value > 0
    return torch.where(positive, torch.where(positive, value, torch.ones_like(value)).sqrt(), torch.zeros_like(value))


def uniform_box(count: int, low: Sequence[float], high: Sequence[float], generator: torch.Generator) -> torch.Tensor:
    """``count`` points ``(count, n)`` uniform in the box ``[low, high]`` (float64)."""
    low_t, high_t = torch.as_tensor(low, dtype=torch.float64), torch.as_tensor(high, dtype=torch.float64)
    finite = bool(torch.isfinite(low_t).all() and torch.isfinite(high_t).all())
    if low_t.shape != high_t.shape or low_t.ndim != 1 or not finite or (high_t < low_t).any():
        raise ValueError(f"low/high: expected two finite (n,) bounds with low <= high, got {list(low)}/{list(high)}")
    return low_t + (high_t - low_t) * torch.rand(count, low_t.shape[0], dtype=torch.float64, generator=generator)


class ReachingGoals(L.LightningDataModule):
    """Randomised reaching tasks ``(start, goal)``, each ``(N, n)``: a training set (``seed``) and a held-out set
    (``seed + 1``, different draws), starts uniform in ``start_box`` and goals uniform in ``goal_box`` (each a pair
    ``(low, high)`` of ``(n,)`` bounds). Defaults: the arm starts near ``(-pi/2, 0)`` (hanging) and reaches goals of
    the collision study, ``q_g`` in ``[-1.2, -0.2] x [0.3, 1.0]``.
    """

    def __init__(
        self,
        train_size: int = 64,
        held_out_size: int = 64,
        batch_size: int = 16,
        seed: int = 0,
        start_box: tuple[Sequence[float], Sequence[float]] = ((-math.pi / 2 - 0.1, -0.1), (-math.pi / 2 + 0.1, 0.1)),
        goal_box: tuple[Sequence[float], Sequence[float]] = ((-1.2, 0.3), (-0.2, 1.0)),
    ) -> None:
        super().__init__()
        for name, value in (("train_size", train_size), ("held_out_size", held_out_size), ("batch_size", batch_size)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        self.batch_size, self.seed = batch_size, seed
        self.train = self._draw(train_size, start_box, goal_box, seed)
        self.held_out = self._draw(held_out_size, start_box, goal_box, seed + 1)

    @staticmethod
    def _draw(count, start_box, goal_box, seed) -> tuple[torch.Tensor, torch.Tensor]:
        generator = torch.Generator().manual_seed(seed)
        start = uniform_box(count, *start_box, generator=generator)
        goal = uniform_box(count, *goal_box, generator=generator)
        if start.shape != goal.shape:
            raise ValueError(f"start_box/goal_box: expected bounds of one dimension, got {start.shape}/{goal.shape}")
        return start, goal

    def train_dataloader(self) -> DataLoader:
        """Shuffled batches ``(start (B, n), goal (B, n))``; each batch is simulated as one batched rollout."""
        generator = torch.Generator().manual_seed(self.seed)
        return DataLoader(TensorDataset(*self.train), batch_size=self.batch_size, shuffle=True, generator=generator)


class UAICTuner(L.LightningModule):
    """Lightning module tuning a u-AIC (log-gains of its PID prior, log-precisions of its estimator) on batched
    reaching episodes of the 2-DOF arm; see the module docstring for the loss ``L = E_track + lambda E_os``.

    Parameters
    ----------
    controller : the u-AIC to start from (copied; default ``UAIC()``); its ``controller`` must be a PIDPrior.
        Its own torque clamp must be off (the actuator saturation ``torque_limit`` replaces it).
    duration : episode length [s]; ``T = round(duration / dt)`` control steps at the controller's ``dt``.
    torque_limit : actuator saturation ``u_max`` [N m], scalar or ``(n,)``; None = no saturation.
    overshoot_weight : lambda.
    learning_rate : Adam step on the logs.
    tune_gains / tune_precisions : which groups are tuned (the others are frozen).
    noise_position / noise_velocity : sensor noise standard deviations (the authors' simulation: 1e-3).
    arm_model : plant parameters (authors' by default); the controller never sees them.
    seed : training noise.
    """

    def __init__(
        self,
        controller: UAIC | None = None,
        duration: float = 2.0,
        torque_limit: float | Sequence[float] | None = 400.0,
        overshoot_weight: float = 10.0,
        learning_rate: float = 0.05,
        tune_gains: bool = True,
        tune_precisions: bool = True,
        noise_position: float = 1e-3,
        noise_velocity: float = 1e-3,
        arm_model: ArmModel | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__()
        controller = UAIC() if controller is None else controller
        if not isinstance(controller, UAIC) or not isinstance(controller.controller, PIDPrior):
            raise ValueError("controller: expected a UAIC whose action prior f* is a PIDPrior")
        if controller.torque_limit is not None:
            raise ValueError("controller: expected torque_limit=None (the tuner saturates the torque smoothly)")
        if not (duration > 0 and math.isfinite(duration)):
            raise ValueError(f"duration: expected a finite positive episode length [s], got {duration!r}")
        if not (overshoot_weight >= 0 and math.isfinite(overshoot_weight)):
            raise ValueError(f"overshoot_weight: expected a finite non-negative weight, got {overshoot_weight!r}")
        if not learning_rate > 0:
            raise ValueError(f"learning_rate: expected > 0, got {learning_rate!r}")
        if not (tune_gains or tune_precisions):
            raise ValueError("tune_gains/tune_precisions: expected at least one group to tune")
        if min(noise_position, noise_velocity) < 0:
            raise ValueError("noise_position/noise_velocity: expected non-negative standard deviations")
        self.controller = copy.deepcopy(controller)
        self.controller.controller = DifferentiablePIDPrior.from_prior(controller.controller)
        pid = self.controller.controller
        for name in GAIN_NAMES:
            parametrize.register_parametrization(pid, name, SignedLogGain(getattr(pid, name)))
        n = self.controller.num_joints
        if torque_limit is None:
            self.torque_limit = None
        else:
            limit = torch.as_tensor(torque_limit, dtype=torch.float64).expand(n).clone()
            if not torch.isfinite(limit).all() or (limit <= 0).any():
                raise ValueError(f"torque_limit: expected finite positive values, got {limit.tolist()}")
            self.register_buffer("torque_limit", limit)
        self.steps = max(1, round(duration / self.controller.dt))
        self.duration, self.overshoot_weight, self.learning_rate = float(duration), overshoot_weight, learning_rate
        self.noise_std = (float(noise_position), float(noise_velocity))
        self.arm_model, self.seed = arm_model, int(seed)
        self.tune_gains, self.tune_precisions = bool(tune_gains), bool(tune_precisions)
        for parameter in self.controller.parameters():
            parameter.requires_grad_(False)
        for parameter in self.tuned_parameters().values():
            parameter.requires_grad_(True)
        self.history: list[dict[str, float]] = []

    # ------------------------------------------------------------------ parameters
    def tuned_parameters(self) -> dict[str, nn.Parameter]:
        """The optimised tensors by name: ``log_<gain>`` ``(n, n)`` (logs of the gain magnitudes, used on the
        support of the reference gain), ``log_sensor_precision.<s>`` ``(m_s,)``, ``log_state_precision`` ``(2, n)``."""
        tuned: dict[str, nn.Parameter] = {}
        if self.tune_gains:
            pid = self.controller.controller
            for name in GAIN_NAMES:
                tuned[f"log_{name}"] = pid.parametrizations[name].original
        if self.tune_precisions:
            for name, parameter in self.controller.log_sensor_precision.items():
                tuned[f"log_sensor_precision.{name}"] = parameter
            tuned["log_state_precision"] = self.controller.log_state_precision
        return tuned

    def parameter_values(self) -> dict[str, list]:
        """The controller's current gains ``K`` ``(n, n)`` and precisions ``P = exp(log P)`` as nested lists."""
        pid = self.controller.controller
        with torch.no_grad():
            values = {name: getattr(pid, name).tolist() for name in GAIN_NAMES}
            for name, log_precision in self.controller.log_sensor_precision.items():
                values[f"sensor_precision.{name}"] = log_precision.exp().tolist()
            values["state_precision"] = self.controller.log_state_precision.exp().tolist()
        return values

    # ------------------------------------------------------------------ episodes
    def episode(
        self, start: torch.Tensor, goal: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Simulate reaches from ``start`` to ``goal`` ``(B, n)`` with sensor noise from ``generator``; returns
        the loss terms (0-d tensors, see :func:`reaching_loss`) and the trajectories ``(T, B, n)``."""
        n = self.controller.num_joints
        if start.ndim != 2 or start.shape[1] != n or start.shape != goal.shape:
            raise ValueError(f"start/goal: expected two (B, {n}) tensors, got {tuple(start.shape)}/{tuple(goal.shape)}")
        if not (torch.isfinite(start).all() and torch.isfinite(goal).all()):
            raise ValueError("start/goal: expected finite joint positions")
        start, goal = start.to(torch.float64), goal.to(torch.float64)
        batch = start.shape[0]
        noise = torch.randn(self.steps, 2, batch, n, dtype=torch.float64, generator=generator)
        noise = noise * torch.tensor(self.noise_std, dtype=torch.float64)[None, :, None, None]
        arm = TwoLinkArm(batch, dt=self.controller.dt, model=self.arm_model)
        with parametrize.cached():  # the gains are computed once per episode, not once per step
            trajectory = simulate_reaching(self.controller, arm, start, goal, self.steps, noise, self.torque_limit)
        return reaching_loss(trajectory["q"], goal, start, self.overshoot_weight), trajectory

    @torch.no_grad()
    def evaluate(self, start: torch.Tensor, goal: torch.Tensor, seed: int = 0) -> tuple[dict[str, float], dict]:
        """Loss terms (floats) and trajectories on ``(start, goal)`` ``(B, n)`` with the sensor noise of ``seed``
        (the same seed gives the same noise, so two controllers are compared on identical episodes)."""
        terms, trajectory = self.episode(start, goal, torch.Generator().manual_seed(seed))
        return {key: float(value) for key, value in terms.items()}, trajectory

    # ------------------------------------------------------------------ lightning
    def training_step(self, batch: tuple[torch.Tensor, torch.Tensor], batch_idx: int) -> torch.Tensor:
        """``L = E_track + lambda E_os`` of one batch of reaches ``(start, goal)`` ``(B, n)`` with fresh noise."""
        start, goal = batch
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.global_step)
        terms, _ = self.episode(start, goal, generator)
        self.history.append({key: float(value.detach()) for key, value in terms.items()})
        self.log_dict({f"train_{key}": value.detach() for key, value in terms.items()}, batch_size=start.shape[0])
        return terms["loss"]

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """Adam on the tuned logs (:meth:`tuned_parameters`)."""
        return torch.optim.Adam(list(self.tuned_parameters().values()), lr=self.learning_rate)
