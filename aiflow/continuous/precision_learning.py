"""Online learning of sensor variances (precisions) by the stationarity condition of the free energy.

For a Gaussian sensory factor ``F_y = 1/2 (eps^2 / s_y + ln s_y)`` (per channel), ``dF/ds_y = 0`` gives
``s_y = eps^2``; averaged over time (and over arms, whose sensors share one model)

    s_y,k = s_y,k-1 + rate_k (mean_b eps_k^2 - s_y,k-1),   rate_k = 1 / k (running mean) or a constant (forgetting),

with ``eps = y - g(mu)`` the sensory error at the current belief. The learned precision ``1 / s_y`` is written
back into the controller's log-precision parameters, so it acts online on perception (and, for the AIC, on action).
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence

import torch
from torch import nn


def variance_update(variance: torch.Tensor, error: torch.Tensor, rate: float) -> torch.Tensor:
    """One step of ``s <- s + rate (mean_b eps^2 - s)``: variance ``(m,)``, error ``(B, m)``; returns ``(m,)``."""
    if isinstance(rate, bool) or not isinstance(rate, numbers.Real) or not 0 < rate <= 1:
        raise ValueError(f"rate: expected a value in (0, 1], got {rate!r}")
    return variance + rate * (error.square().mean(0) - variance)


class OnlineVarianceLearner:
    """Learns the variances of ``sensors`` of an :class:`~aiflow.continuous.AIC` or a
    :class:`~aiflow.continuous.StateEstimator` / :class:`~aiflow.continuous.UAIC` while it controls.

    Call :meth:`update` after every control step with that step's readings.

    Parameters
    ----------
    controller : the AIC or u-AIC.
    sensors : names of the learned sensors (AIC: ``'q'``, ``'qd'``).
    rate : constant learning rate in (0, 1], or None for the running mean ``1 / k``.
    minimum_variance : floor that keeps the precision finite if an error is exactly zero.
    """

    def __init__(
        self,
        controller: nn.Module,
        sensors: Sequence[str] = ("q",),
        rate: float | None = None,
        minimum_variance: float = 1e-12,
    ) -> None:
        if rate is not None and (isinstance(rate, bool) or not isinstance(rate, numbers.Real) or not 0 < rate <= 1):
            raise ValueError(f"rate: expected None or a value in (0, 1], got {rate!r}")
        if not isinstance(getattr(controller, "sensor_names", None), Sequence):
            raise TypeError(f"controller: expected an AIC, UAIC or StateEstimator, got {type(controller).__name__}")
        if isinstance(sensors, str) or not sensors or not all(isinstance(s, str) for s in sensors):
            raise ValueError(f"sensors: expected a non-empty list of sensor names, got {sensors!r}")
        if not minimum_variance > 0:
            raise ValueError(f"minimum_variance: expected > 0, got {minimum_variance}")
        names = controller.sensor_names
        unknown = [s for s in sensors if s not in names]
        if unknown:
            raise ValueError(f"sensors: {unknown} are not sensors of the controller ({list(names)})")
        self.controller, self.sensors, self.rate, self.minimum = controller, tuple(sensors), rate, minimum_variance
        self.steps = 0
        self.variance = {name: torch.exp(-self._log_precision(name).detach()).clone() for name in self.sensors}

    def _log_precision(self, name: str) -> torch.Tensor:
        log_precision = self.controller.log_sensor_precision
        if isinstance(log_precision, nn.ParameterDict):
            return log_precision[name]
        return log_precision[self.controller.sensor_names.index(name)]

    def errors(self, readings: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Sensory errors ``y - g(mu)`` ``(B, m)`` at the controller's current belief."""
        return {name: value for name, value in self.controller.sensory_errors(readings).items() if name in self.sensors}

    def update(self, readings: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Advance the variance estimates and write ``log P = -log s`` into the controller; returns the variances.
        Non-finite errors (faulty readings) are skipped."""
        self.steps += 1
        rate = 1.0 / self.steps if self.rate is None else self.rate
        with torch.no_grad():
            for name, error in self.errors(readings).items():
                if not torch.isfinite(error).all():
                    continue
                variance = variance_update(self.variance[name], error.detach(), rate).clamp_min(self.minimum)
                self.variance[name] = variance
                self._log_precision(name).copy_(-variance.log())
        return dict(self.variance)
