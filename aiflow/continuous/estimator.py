"""Perception half of the unbiased AIC: a free-energy state estimator with an explicit prediction model.

Beliefs ``mu_x = [mu, mu']`` ``(B, 2, n)``; sensors ``s`` with observation models ``g_s`` and diagonal
precisions ``P_s``; a prediction ``x_hat`` of the state from the previous belief (default :class:`EulerPrediction`).
The perceptual free energy is

    F_x = 1/2 (sum_s eps_s^T P_s eps_s + eps_x^T P_x eps_x - ln|P_x prod_s P_s|),
    eps_s = y_s - g_s(mu_x),  eps_x = mu_x - x_hat.

It is used for control (inside :class:`~aiflow.continuous.uaic.UAIC`) and, with a subset of the sensors, as the
proprioceptive and visual estimators that isolate faults (:class:`~aiflow.continuous.fault.FaultMonitor`).

Bad input: a state of the wrong shape, non-finite or beyond ``value_limit`` raises ``ValueError`` (as does a
missing or misshaped reading); a reading that is NaN, infinite or beyond ``value_limit`` is a sensor fault: it is
replaced by its prediction ``g_s(x_hat)`` (zero error, as ``P_s = 0``) and flagged in ``info``. An arm that has lost
every sensor (all readings invalid, or all sensors disabled by recovery) has no information to extrapolate
from, so it does not dead-reckon (a constant-velocity prediction without measurements drifts without bound): it
holds its last position belief with the velocity belief set to zero, ``mu_x = [mu_prev, 0]``, until a sensor
returns (``info['status']`` reports ``all_sensors_lost``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from aiflow.continuous._validation import (
    VALUE_LIMIT,
    batch_tensor,
    bounded,
    choice,
    positive_float,
    positive_int,
    positive_tensor,
)
from aiflow.continuous.free_energy import Factor, gaussian_free_energy
from aiflow.continuous.observation import JointObservation, ObservationModel
from aiflow.continuous.priors import EulerPrediction
from aiflow.continuous.status import ControllerStatus, clean_readings


class StateEstimator(nn.Module):
    """Belief update ``d mu_x / dt = -k_mu dF_x / d mu_x`` (``iterations`` Euler steps per control period).

    Parameters
    ----------
    sensors : name -> observation model; default ``{'q': encoders, 'qd': velocity sensors}``.
    sensor_precision : name -> precision (scalar or ``(m_s,)``); default 1 for every sensor.
    state_precision : scalar, ``(n,)`` or ``(2, n)`` precision ``P_x`` of the prediction.
    prediction : module ``(belief (B, 2, n), action (B, n), readings) -> x_hat (B, 2, n)``; default EulerPrediction(dt).
    belief_rate : k_mu.
    iterations : inner gradient steps per control period.
    belief_step : ``"gradient"`` (``mu_x -= dt k_mu dF/dmu_x``) or ``"newton"`` (the same gradient divided by the
        diagonal Gauss-Newton curvature ``P_x + sum_s diag(J_s^T P_s J_s)``, with step ``k_mu dt`` capped at 1;
        it is the exact minimiser for identity sensors and makes the step independent of the precision scale).
    gradient : ``"closed_form"`` (Jacobian-vector products of the observation models) or ``"autograd"``.
    value_limit : largest ``|reading|`` (and ``|state|``) accepted (default 1e5).
    """

    def __init__(
        self,
        num_joints: int = 2,
        dt: float = 1e-3,
        sensors: Mapping[str, ObservationModel] | None = None,
        sensor_precision: Mapping[str, float | Sequence[float] | torch.Tensor] | None = None,
        state_precision: float | Sequence | torch.Tensor = 1.0,
        prediction: nn.Module | None = None,
        belief_rate: float = 1000.0,
        iterations: int = 1,
        belief_step: str = "newton",
        gradient: str = "closed_form",
        value_limit: float = VALUE_LIMIT,
    ) -> None:
        super().__init__()
        self.num_joints = positive_int(num_joints, "num_joints")
        self.dt = positive_float(dt, "dt")
        self.belief_rate = positive_float(belief_rate, "belief_rate")
        self.value_limit = positive_float(value_limit, "value_limit")
        self.iterations = positive_int(iterations, "iterations")
        self.belief_step = choice(belief_step, ("gradient", "newton"), "belief_step")
        self.gradient_mode = choice(gradient, ("closed_form", "autograd"), "gradient")
        if sensors is None:
            sensors = {"q": JointObservation(num_joints, 0), "qd": JointObservation(num_joints, 1)}
        if len(sensors) == 0:
            raise ValueError("sensors: expected at least one sensor")
        self.sensors = nn.ModuleDict(dict(sensors))
        self.sensor_names = tuple(self.sensors.keys())
        sensor_precision = dict(sensor_precision or {})
        unknown = set(sensor_precision) - set(self.sensor_names)
        if unknown:
            raise ValueError(f"sensor_precision: unknown sensors {sorted(unknown)}; known {list(self.sensor_names)}")
        self.log_sensor_precision = nn.ParameterDict(
            {
                name: nn.Parameter(
                    positive_tensor(
                        sensor_precision.get(name, 1.0), (model.reading_dim,), f"sensor_precision[{name!r}]"
                    ).log()
                )
                for name, model in self.sensors.items()
            }
        )
        self.log_state_precision = nn.Parameter(
            positive_tensor(state_precision, (2, num_joints), "state_precision").log()
        )
        self.prediction = prediction if prediction is not None else EulerPrediction(dt)
        self.register_buffer("belief", torch.zeros(1, 2, num_joints, dtype=torch.float64))
        self.register_buffer("predicted", torch.zeros(1, 2, num_joints, dtype=torch.float64))
        self.register_buffer("sensor_mask", torch.ones(1, len(self.sensor_names), dtype=torch.float64))
        self.status = ControllerStatus(1, len(self.sensor_names))
        self._disabled: torch.Tensor | None = None  # (B, S) bool, sensors taken out by recovery; None = none
        self.to(torch.float64)
        self._fast = self._fast_path_applies()

    # ------------------------------------------------------------------ state
    def reset(self, position: torch.Tensor, velocity: torch.Tensor | None = None) -> None:
        """Start every arm with ``mu = position`` ``(B, n)`` and ``mu' = velocity`` (default 0); the estimator then
        computes in ``position``'s floating dtype, on its device."""
        position = batch_tensor(position, self.num_joints, "position", limit=self.value_limit)
        batch, sensors = position.shape[0], len(self.sensor_names)
        belief = torch.zeros(batch, 2, self.num_joints, dtype=position.dtype, device=position.device)
        belief[:, 0] = position
        if velocity is not None:
            belief[:, 1] = batch_tensor(velocity, self.num_joints, "velocity", batch, position, self.value_limit)
        self.to(dtype=position.dtype, device=position.device)
        self.belief = belief
        self.predicted = belief.clone()
        self.sensor_mask = torch.ones(batch, sensors, dtype=position.dtype, device=position.device)
        self.status = ControllerStatus(batch, sensors, position.device)
        self._disabled = None
        self._fast = self._fast_path_applies()

    @property
    def info(self) -> dict[str, torch.Tensor | tuple[str, ...]]:
        """The last step's ``status`` ``(B,)`` (index into ``status_names``), ``invalid_readings`` ``(B, S)``,
        ``all_sensors_lost`` and ``command_held`` ``(B,)`` (see :class:`~aiflow.continuous.status.ControllerStatus`)."""
        return self.status.info()

    def disable_sensor(self, name: str, arms: torch.Tensor | None = None) -> None:
        """Recovery: set the precision of sensor ``name`` to zero (``P_fs = 0``) for ``arms`` ``(B,)`` bool."""
        if name not in self.sensor_names:
            raise ValueError(f"name: expected one of the sensors {list(self.sensor_names)}, got {name!r}")
        index = self.sensor_names.index(name)
        batch = self.sensor_mask.shape[0]
        if arms is not None:
            arms = torch.as_tensor(arms, device=self.sensor_mask.device)
            if arms.dtype != torch.bool or tuple(arms.shape) != (batch,):
                raise ValueError(f"arms: expected a ({batch},) bool tensor, got {arms.dtype} {tuple(arms.shape)}")
        mask = self.sensor_mask.clone()
        mask[:, index] = 0.0 if arms is None else torch.where(arms, 0.0, mask[:, index])
        self.sensor_mask = mask
        self._disabled = mask == 0
        # an arm with every sensor disabled needs the general update (it holds its belief)
        self._fast = self._fast_path_applies() and not bool(self._disabled.all(-1).any())

    # ------------------------------------------------------------------ maths
    def sensory_errors(
        self, readings: Mapping[str, torch.Tensor], belief: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """``{s: y_s - g_s(mu_x)}`` ``(B, m_s)`` at ``belief`` (default: the current one)."""
        belief = self.belief if belief is None else belief
        return {name: readings[name] - model(belief) for name, model in self.sensors.items()}

    def perception_energy(
        self,
        readings: Mapping[str, torch.Tensor],
        belief: torch.Tensor | None = None,
        predicted: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``F_x`` ``(B,)`` (sensory and state-prior factors) at ``belief`` given the prediction ``x_hat``."""
        return gaussian_free_energy(self.perception_factors(readings, belief, predicted))

    def perception_factors(
        self,
        readings: Mapping[str, torch.Tensor],
        belief: torch.Tensor | None = None,
        predicted: torch.Tensor | None = None,
    ) -> list[Factor]:
        """The factors of ``F_x``: ``(mu_x - x_hat, ln P_x)`` and ``(y_s - g_s(mu_x), ln P_s, mask_s)`` per sensor."""
        belief = self.belief if belief is None else belief
        predicted = self.predicted if predicted is None else predicted
        factors: list[Factor] = [(belief - predicted, self.log_state_precision, None)]
        for index, (name, error) in enumerate(self.sensory_errors(readings, belief).items()):
            factors.append((error, self.log_sensor_precision[name], self.sensor_mask[:, index]))
        return factors

    def belief_gradient(
        self, readings: Mapping[str, torch.Tensor], belief: torch.Tensor, mode: str | None = None
    ) -> torch.Tensor:
        """``dF_x / d mu_x`` ``(B, 2, n)``: ``P_x eps_x - sum_s J_s^T P_s eps_s`` (closed form) or by autograd."""
        mode = mode or self.gradient_mode
        if mode == "autograd":
            create_graph = torch.is_grad_enabled()
            with torch.enable_grad():
                belief = belief.detach().requires_grad_(True) if not belief.requires_grad else belief
                energy = self.perception_energy(readings, belief).sum()
                (grad,) = torch.autograd.grad(energy, belief, create_graph=create_graph)
            return grad
        grad = torch.exp(self.log_state_precision) * (belief - self.predicted)
        for index, (name, model) in enumerate(self.sensors.items()):
            weighted = torch.exp(self.log_sensor_precision[name]) * (readings[name] - model(belief))
            grad = grad - model.vjp(belief, weighted * self.sensor_mask[:, index : index + 1])
        return grad

    def curvature(self, belief: torch.Tensor) -> torch.Tensor:
        """Diagonal Gauss-Newton curvature ``P_x + sum_s diag(J_s^T P_s J_s)`` ``(B, 2, n)``."""
        curvature = torch.exp(self.log_state_precision).expand_as(belief)
        for index, (name, model) in enumerate(self.sensors.items()):
            precision = torch.exp(self.log_sensor_precision[name]) * self.sensor_mask[:, index : index + 1]
            if isinstance(model, JointObservation):
                curvature = curvature.clone()
                curvature[:, model.order] = curvature[:, model.order] + precision
            else:
                jacobian = model.jacobian(belief[:, 0], belief)  # (B, m, n)
                curvature = curvature.clone()
                curvature[:, 0] = curvature[:, 0] + (precision[..., None] * jacobian.square()).sum(1)
        return curvature

    # ------------------------------------------------------------------ update
    def _clean(self, readings: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Check shapes and dtypes; replace invalid readings (NaN, inf, beyond ``value_limit``) by the prediction
        ``g_s(x_hat)`` (zero error) and flag them in :attr:`status`."""
        expected = {
            name: (model.reading_dim, lambda model=model: model(self.predicted)) for name, model in self.sensors.items()
        }
        clean, invalid = clean_readings(readings, expected, self.belief[:, 0], self.value_limit)
        self.status.update_readings(invalid, self._disabled)
        return clean

    def _fast_path_applies(self) -> bool:
        """The default model (encoders on order 0, velocity sensors on order 1, Euler prediction, closed-form
        Newton step) has a fused update with a handful of tensor operations."""
        models = list(self.sensors.values())
        return (
            self.gradient_mode == "closed_form"
            and self.belief_step == "newton"
            and isinstance(self.prediction, EulerPrediction)
            and len(models) == 2
            and all(isinstance(m, JointObservation) and m.order == i for i, m in enumerate(models))
        )

    def _fast_update(self, readings: Mapping[str, torch.Tensor]) -> torch.Tensor | None:
        """Fused closed-form update for the default model; None when a reading is non-finite or misshaped (the
        general path then handles it). Same maths as the general path (tested to 1e-10).

        With ``P = P_x + P_y`` (mask applied) the Newton step is ``mu <- mu - s (P mu - P_x x_hat - P_y y) / P =
        lerp(mu, m, s)`` towards the fixed point ``m = (P_x x_hat + P_y y) / P``; ``k`` iterations are one ``lerp``
        with weight ``1 - (1 - s)^k``."""
        names = self.sensor_names
        first, second = readings[names[0]], readings[names[1]]
        belief = self.belief
        shape = (belief.shape[0], belief.shape[2])
        if not isinstance(first, torch.Tensor) or not isinstance(second, torch.Tensor):
            return None
        if first.shape != shape or second.shape != shape or first.dtype != belief.dtype or second.dtype != belief.dtype:
            return None
        reading = torch.stack((first, second), 1)  # (B, 2, n): [y_q, y_qd] aligned with [mu, mu']
        if not bounded(reading, self.value_limit):
            return None
        predicted = self.prediction(belief)
        sensor_precision = (
            torch.stack([self.log_sensor_precision[name] for name in names]).exp() * self.sensor_mask[:, :, None]
        )
        state_precision = self.log_state_precision.exp()
        fixed_point = (state_precision * predicted + sensor_precision * reading) / (state_precision + sensor_precision)
        weight = 1.0 - (1.0 - min(self.belief_rate * self.dt, 1.0)) ** self.iterations
        belief = fixed_point if weight == 1.0 else torch.lerp(belief, fixed_point, weight)
        self.status.update_readings(None, self._disabled)
        # straight into the buffer table: nn.Module.__setattr__ costs more than the maths at batch 1
        self._buffers["predicted"], self._buffers["belief"] = predicted, belief
        self.__dict__["clean_readings"] = readings
        return belief

    def update(self, readings: Mapping[str, torch.Tensor], action: torch.Tensor | None = None) -> torch.Tensor:
        """Predict ``x_hat`` from the previous belief (and ``action``), then descend ``F_x``; returns the belief."""
        if self._fast and all(name in readings for name in self.sensor_names):
            belief = self._fast_update(readings)
            if belief is not None:
                return belief
        if action is not None:
            action = batch_tensor(action, self.num_joints, "action", self.belief.shape[0], self.belief[:, 0], None)
        self.predicted = self.prediction(self.belief, action, readings)
        readings = self._clean(readings)
        belief = self.belief
        for _ in range(self.iterations):
            grad = self.belief_gradient(readings, belief)
            if self.belief_step == "newton":
                belief = belief - min(self.belief_rate * self.dt, 1.0) * grad / self.curvature(belief)
            else:
                belief = belief - self.dt * self.belief_rate * grad
        lost = self.status.all_sensors_lost
        if bool(lost.any()):  # no information: hold the position belief, no dead reckoning
            held = torch.stack((self.belief[:, 0], torch.zeros_like(self.belief[:, 1])), 1)
            belief = torch.where(lost[:, None, None], held, belief)
            self.predicted = torch.where(lost[:, None, None], held, self.predicted)
        self.belief = belief
        self.clean_readings = readings
        return belief

    def residuals(self, readings: Mapping[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Residuals ``r_s = y_s - g_s(mu_x)`` ``(B, m_s)`` after the last update (non-finite readings are NaN)."""
        if readings is None:
            readings = self.clean_readings
        return self.sensory_errors(readings)
