"""Fault detection, isolation and recovery for the u-AIC (Baioumy, Pezzato et al., ECC 2021; Pezzato's thesis, ch. 3).

Detection
    Residuals ``r_k = y_k - g(mu_k)`` of the controller (optionally low-pass filtered,
    ``r_f <- (1 - beta) r_f + beta r``) are compared with their statistics ``r_bar``, ``C_r`` from a healthy run
    through the Mahalanobis distance ``d_M = sqrt((r - r_bar)^T C_r^-1 (r - r_bar))``; an alarm is raised when
    ``d_M > n / alpha`` (``n`` residual dimension, ``alpha`` tolerated false-alarm probability; by the multivariate
    Chebyshev inequality ``Pr[d_M^2 >= n / alpha] <= alpha``, so the paper's threshold on ``d_M`` itself is a
    conservative one). Distances are reported normalised, ``d_M / (n / alpha)`` (alarm above 1).
Isolation
    Two extra estimators, proprioceptive (``F_p``: encoders, velocity sensors, own prediction) and visual
    (``F_v``: camera, own prediction), not used for control, each with its own calibrated residual distance. When
    the controller's alarm has lasted ``confirm_steps`` control steps, the estimator with the larger normalised
    distance (accumulated over those steps) is the faulty one -- the other "stays healthy" -- and within it the
    sensor with the largest per-sensor normalised distance is isolated. An invalid reading (NaN, infinite or beyond
    the controller's ``value_limit``) isolates its sensor at once.
Recovery
    The isolated sensor's precision is set to zero in the controller (``P_fs = 0``; ``disable_sensor``).
All sensors lost
    When no sensor of an arm gives a valid reading (all invalid, or the remaining ones invalid after recovery), no
    estimator can tell which sensor is at fault and there is nothing left to recover with: the monitor reports
    ``all_sensors_lost`` for that arm, isolates nothing new, and the controller's safe behaviour applies (the u-AIC
    holds its last position belief at rest and its last valid command, see :class:`~aiflow.continuous.UAIC`), until a
    sensor returns.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence

import torch
from torch import nn

from aiflow.continuous._validation import positive_int
from aiflow.continuous.estimator import StateEstimator


def mahalanobis(residual: torch.Tensor, mean: torch.Tensor, inverse_covariance: torch.Tensor) -> torch.Tensor:
    """``d_M = sqrt((r - r_bar)^T C^-1 (r - r_bar))``: residual ``(B, m)``, mean ``(m,)``, ``C^-1`` ``(m, m)`` or
    ``(B, m, m)``; returns ``(B,)``."""
    deviation = residual - mean
    if inverse_covariance.ndim == 2:
        quadratic = ((deviation @ inverse_covariance) * deviation).sum(-1)
    else:
        quadratic = (torch.bmm(deviation[:, None], inverse_covariance)[:, 0] * deviation).sum(-1)
    return quadratic.clamp_min(0).sqrt()


def chebyshev_threshold(dimension: int, alpha: float) -> float:
    """Alarm threshold ``n / alpha`` on ``d_M`` (the multivariate Chebyshev bound ``Pr[d_M >= n/alpha] <= alpha``)."""
    dimension = positive_int(dimension, "dimension")
    if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real) or not 0 < alpha < 1:
        raise ValueError(f"alpha: expected a false-alarm probability in (0, 1), got {alpha!r}")
    return dimension / alpha


class ResidualDetector(nn.Module):
    """Calibrated Mahalanobis detector for the residuals of one estimator over its sensors ``(name, width)``.

    After :meth:`calibrate`, :meth:`distance` returns ``d_M / threshold`` ``(B,)`` for the whole residual (over the
    sensors still in use, per arm) and per sensor ``(B, S)``.
    """

    def __init__(self, sensors: Sequence[tuple[str, int]], alpha: float = 0.05, ridge: float = 1e-9) -> None:
        super().__init__()
        if isinstance(sensors, str) or not sensors:
            raise ValueError(f"sensors: expected at least one (name, width) pair, got {sensors!r}")
        for pair in sensors:
            if not (isinstance(pair, tuple | list) and len(pair) == 2 and isinstance(pair[0], str)):
                raise ValueError(f"sensors: expected (name, width) pairs, got {pair!r}")
            positive_int(pair[1], f"sensors[{pair[0]!r}] width")
        chebyshev_threshold(1, alpha)
        if isinstance(ridge, bool) or not isinstance(ridge, numbers.Real) or not 0 <= ridge < math.inf:
            raise ValueError(f"ridge: expected a finite number >= 0, got {ridge!r}")
        self.sensors = tuple(sensors)
        self.alpha, self.ridge = float(alpha), float(ridge)
        widths = [w for _, w in self.sensors]
        self.slices = []
        start = 0
        for w in widths:
            self.slices.append(slice(start, start + w))
            start += w
        self.dimension = start
        self.calibrated = False

    def flatten(self, residuals: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Concatenate per-sensor residuals into ``(B, m)``."""
        return torch.cat([residuals[name] for name, _ in self.sensors], -1)

    def calibrate(self, samples: torch.Tensor) -> None:
        """Estimate ``r_bar`` and ``C_r`` from healthy residual samples ``(N, m)`` (time x arms flattened)."""
        if samples.ndim != 2 or samples.shape[1] != self.dimension or samples.shape[0] < self.dimension + 1:
            raise ValueError(f"samples: expected (N > {self.dimension}, {self.dimension}), got {tuple(samples.shape)}")
        if not torch.isfinite(samples).all():
            raise ValueError("samples: expected finite residuals from a healthy run")
        mean = samples.mean(0)
        deviation = samples - mean
        covariance = deviation.T @ deviation / (samples.shape[0] - 1)
        covariance = (
            covariance + self.ridge * torch.eye(self.dimension, dtype=samples.dtype) * covariance.diagonal().mean()
        )
        if bool((covariance.diagonal() <= 0).any()):  # the ridge scales with the mean variance: no help at 0
            component = int(torch.nonzero(covariance.diagonal() <= 0)[0])
            raise ValueError(f"samples: residual component {component} does not vary over the {samples.shape[0]} "
                             "samples (and the ridge cannot regularise it); calibrate on a run with sensor "
                             "noise")  # fmt: skip
        self.register_buffer("mean", mean)
        self.register_buffer("covariance", covariance)
        # inverse of the marginal covariance with each single sensor left out (index S = none left out)
        inverses = []
        for left_out in [*range(len(self.sensors)), None]:
            keep = torch.ones(self.dimension, dtype=torch.bool)
            if left_out is not None:
                keep[self.slices[left_out]] = False
            inverse = torch.zeros_like(covariance)
            index = keep.nonzero()[:, 0]
            inverse[index[:, None], index[None, :]] = torch.linalg.inv(covariance[index][:, index])
            inverses.append(inverse)
        self.register_buffer("inverses", torch.stack(inverses))
        self._sensor_inverses = [torch.linalg.inv(covariance[s, s]) for s in self.slices]
        self.calibrated = True

    def distance(
        self, residual: torch.Tensor, left_out: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised distances: whole residual ``(B,)`` (sensor ``left_out`` ``(B,)`` long, -1 = none, excluded)
        and per sensor ``(B, S)``. Non-finite residual entries give ``inf``."""
        if not self.calibrated:
            raise RuntimeError("calibrate the detector on a healthy run before use")
        finite = torch.isfinite(residual)
        clean = torch.where(finite, residual, self.mean)
        if left_out is None:
            total = mahalanobis(clean, self.mean, self.inverses[-1])
            n_active = torch.full_like(total, float(self.dimension))
        else:
            index = torch.where(left_out < 0, len(self.sensors), left_out)
            total = mahalanobis(clean, self.mean, self.inverses[index])
            widths = torch.tensor([w for _, w in self.sensors] + [0], dtype=total.dtype, device=total.device)
            n_active = self.dimension - widths[index]
        total = total / (n_active / self.alpha)
        per_sensor = []
        for (_, width), part, inverse in zip(self.sensors, self.slices, self._sensor_inverses, strict=True):
            d = mahalanobis(clean[:, part], self.mean[part], inverse) / chebyshev_threshold(width, self.alpha)
            per_sensor.append(torch.where(finite[:, part].all(-1), d, torch.inf))
        per_sensor = torch.stack(per_sensor, -1)
        if left_out is not None:
            excluded = torch.arange(len(self.sensors))[None] == left_out[:, None]
            nonfinite_used = (~torch.isfinite(per_sensor) & ~excluded).any(-1)
        else:
            nonfinite_used = ~torch.isfinite(per_sensor).all(-1)
        total = torch.where(nonfinite_used, torch.inf, total)
        return total, per_sensor


class FaultMonitor(nn.Module):
    """Detection, isolation and recovery around a u-AIC (see the module docstring).

    Parameters
    ----------
    controller : the u-AIC (any :class:`StateEstimator` with the sensors named below).
    proprioceptive, visual : the isolation estimators (their own free energies; not used for control).
    proprioceptive_sensors, visual_sensors : sensor names of each group.
    alpha : tolerated false-alarm probability.
    residual_filter : ``beta`` of the residual low-pass (1 = none).
    confirm_steps : alarm steps before isolation.
    recover : apply ``P_fs = 0`` to the isolated sensor: ``True``/``False`` for every arm, or a ``(B,)`` bool tensor
        per arm (arms with and without recovery side by side in one batch).
    """

    def __init__(
        self,
        controller: StateEstimator,
        proprioceptive: StateEstimator,
        visual: StateEstimator,
        proprioceptive_sensors: Sequence[str] = ("q", "qd"),
        visual_sensors: Sequence[str] = ("camera",),
        alpha: float = 0.05,
        residual_filter: float = 1.0,
        confirm_steps: int = 20,
        recover: bool | torch.Tensor = True,
    ) -> None:
        super().__init__()
        for name, estimator in (("controller", controller), ("proprioceptive", proprioceptive), ("visual", visual)):
            if not isinstance(estimator, StateEstimator):
                raise ValueError(f"{name}: expected a StateEstimator (a UAIC for the controller), got {estimator!r}")
        if isinstance(residual_filter, bool) or not isinstance(residual_filter, numbers.Real):
            raise ValueError(f"residual_filter: expected beta in (0, 1], got {residual_filter!r}")
        if not 0 < residual_filter <= 1:
            raise ValueError(f"residual_filter: expected beta in (0, 1], got {residual_filter}")
        confirm_steps = positive_int(confirm_steps, "confirm_steps")
        if isinstance(recover, torch.Tensor):
            if recover.dtype != torch.bool or recover.dim() != 1:
                raise ValueError(
                    f"recover: expected a bool or a (B,) bool tensor, got {recover.dtype} {tuple(recover.shape)}"
                )
        elif not isinstance(recover, bool):
            raise ValueError(f"recover: expected a bool or a (B,) bool tensor, got {recover!r}")
        if not proprioceptive_sensors or not visual_sensors:
            raise ValueError("proprioceptive_sensors, visual_sensors: expected at least one sensor in each group")
        for group, estimator, label in (
            (proprioceptive_sensors, proprioceptive, "proprioceptive"),
            (visual_sensors, visual, "visual"),
        ):
            missing = [s for s in group if s not in controller.sensor_names or s not in estimator.sensor_names]
            if missing:
                raise ValueError(
                    f"{label}_sensors: {missing} not sensors of both the controller and the {label} estimator"
                )
        self.controller, self.proprioceptive, self.visual = controller, proprioceptive, visual
        self.groups = (tuple(proprioceptive_sensors), tuple(visual_sensors))
        widths = {name: model.reading_dim for name, model in controller.sensors.items()}
        self.detectors = nn.ModuleDict(
            {
                "controller": ResidualDetector([(s, widths[s]) for s in controller.sensor_names], alpha),
                "proprioceptive": ResidualDetector([(s, widths[s]) for s in self.groups[0]], alpha),
                "visual": ResidualDetector([(s, widths[s]) for s in self.groups[1]], alpha),
            }
        )
        self.alpha, self.beta, self.confirm_steps, self.recover = (
            float(alpha),
            float(residual_filter),
            confirm_steps,
            recover.clone() if isinstance(recover, torch.Tensor) else recover,
        )
        self.reset_monitor(1)

    def reset_monitor(self, batch: int) -> None:
        """Clear alarms, isolation and filtered residuals for ``batch`` arms."""
        self.filtered: dict[str, torch.Tensor | None] = {"controller": None, "proprioceptive": None, "visual": None}
        self.alarm_steps = torch.zeros(batch, dtype=torch.long)
        self.evidence = torch.zeros(batch, 2, dtype=torch.float64)
        self.isolated = torch.full((batch,), -1, dtype=torch.long)  # index into controller.sensor_names, -1 = none

    def residuals(self, readings: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Filtered residual vectors ``(B, m)`` of the controller and of both isolation estimators."""
        raw = {
            "controller": self.controller.residuals(readings),
            "proprioceptive": self.proprioceptive.residuals(readings),
            "visual": self.visual.residuals(readings),
        }
        out = {}
        for key, detector in self.detectors.items():
            residual = detector.flatten(raw[key])
            previous = self.filtered[key]
            finite = torch.isfinite(residual)
            if previous is None:  # the filter starts from zero residual (a healthy start), not from one sample
                previous = torch.zeros_like(residual)
                filtered = torch.where(finite, self.beta * residual, residual)
            else:
                filtered = torch.where(finite, (1 - self.beta) * previous + self.beta * residual, residual)
            self.filtered[key] = torch.where(finite, filtered, previous)
            out[key] = filtered
        return out

    def update_estimators(self, readings: Mapping[str, torch.Tensor], action: torch.Tensor | None = None) -> None:
        """Advance the two isolation estimators with this step's readings."""
        self.proprioceptive.update(readings, action)
        self.visual.update(readings, action)

    def calibrate(self, samples: Mapping[str, torch.Tensor]) -> None:
        """Calibrate the three detectors on healthy filtered residuals ``{key: (N, m)}`` (from :meth:`residuals`)."""
        missing = [key for key in self.detectors if key not in samples]
        if missing:
            raise ValueError(f"samples: missing {missing}; expected residual samples for {list(self.detectors)}")
        for key, detector in self.detectors.items():
            detector.calibrate(torch.as_tensor(samples[key]))

    def step(self, readings: Mapping[str, torch.Tensor], action: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Monitor one control step (call after ``controller.step`` with the same readings). Returns ``distance``
        (controller, normalised, ``(B,)``), ``proprioceptive`` / ``visual`` ``(B,)``, ``alarm`` ``(B,)`` bool,
        ``isolated`` ``(B,)`` long (index into ``controller.sensor_names``, -1 none) and ``all_sensors_lost``
        ``(B,)`` bool (no valid reading left: see the module docstring)."""
        batch = self.controller.belief.shape[0]
        if self.alarm_steps.shape[0] != batch:
            monitored = self.alarm_steps.shape[0]
            raise ValueError(f"reset_monitor: expected {batch} arms (the controller's batch), got {monitored}")
        if isinstance(self.recover, torch.Tensor) and self.recover.shape[0] != batch:
            raise ValueError(f"recover: expected {batch} flags (the controller's batch), got {self.recover.shape[0]}")
        self.update_estimators(readings, action)
        residuals = self.residuals(readings)
        distance, _ = self.detectors["controller"].distance(residuals["controller"], self.isolated)
        proprioceptive, proprioceptive_sensors = self.detectors["proprioceptive"].distance(residuals["proprioceptive"])
        visual, visual_sensors = self.detectors["visual"].distance(residuals["visual"])
        alarm = distance > 1
        self.alarm_steps = torch.where(alarm, self.alarm_steps + 1, torch.zeros_like(self.alarm_steps))
        evidence = torch.stack((proprioceptive, visual), -1).nan_to_num(posinf=1e12)
        self.evidence = torch.where(alarm[:, None], self.evidence + evidence, torch.zeros_like(self.evidence))
        names = self.controller.sensor_names
        # invalid readings (as the controller saw them this step) isolate their sensor at once
        invalid = self.controller.status.invalid_readings
        lost = self.controller.status.all_sensors_lost
        first_nonfinite = torch.where(invalid.any(-1), invalid.float().argmax(-1), -1)
        decide = (self.alarm_steps >= self.confirm_steps) & (self.isolated < 0)
        group = self.evidence.argmax(-1)  # 0 proprioceptive, 1 visual
        proprio_choice = torch.tensor([names.index(s) for s in self.groups[0]])[
            proprioceptive_sensors.nan_to_num(posinf=1e12).argmax(-1)
        ]
        visual_choice = torch.tensor([names.index(s) for s in self.groups[1]])[
            visual_sensors.nan_to_num(posinf=1e12).argmax(-1)
        ]
        choice = torch.where(group == 0, proprio_choice, visual_choice)
        newly = torch.where(decide, choice, -1)
        newly = torch.where((self.isolated < 0) & (first_nonfinite >= 0), first_nonfinite, newly)
        newly = torch.where(lost, -1, newly)  # nothing to isolate against when no sensor is left
        if (newly >= 0).any():
            self.isolated = torch.where(newly >= 0, newly, self.isolated)
            if self.recover is not False:
                for index, name in enumerate(names):
                    arms = newly == index
                    if self.recover is not True:
                        arms = arms & self.recover
                    if arms.any():
                        self.controller.disable_sensor(name, arms)
        return {
            "distance": distance,
            "proprioceptive": proprioceptive,
            "visual": visual,
            "alarm": alarm,
            "isolated": self.isolated.clone(),
            "all_sensors_lost": lost.clone(),
        }
