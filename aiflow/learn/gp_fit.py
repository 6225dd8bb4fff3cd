"""The GP camera model fitted under a Lightning Trainer (same objective and model as
:func:`aiflow.continuous.fit_gp_camera`, which is the plain-loop version of this fit).

The hyper-parameters ``theta`` (constant means, ARD length scales, signal and noise variances of one exact GP per
camera coordinate) maximise the exact marginal likelihood

    log p(Y | Q, theta) = sum_c log N(y_c; m_c 1, K_c(Q, Q) + sigma_c^2 I),

computed by gpytorch's ``ExactMarginalLogLikelihood`` inside
:class:`aiflow.continuous.CameraGPRegression` (one implementation of the model, objective and freezing).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import lightning as L
import torch
from torch.utils.data import DataLoader, TensorDataset

from aiflow.continuous import CameraGPRegression, GPCameraModel
from physics.arm2dof import ArmModel, ArmSensors, TwoLinkArm

#: joint box of the reaching experiments (the arm hangs at (-pi/2, 0) and reaches up to (0, 0.9))
WORKSPACE = ((-math.pi / 2 - 0.3, -0.3), (0.3, 1.0))


def camera_readings(
    count: int,
    sensors: ArmSensors | None = None,
    arm_model: ArmModel | None = None,
    box: tuple[Sequence[float], Sequence[float]] = WORKSPACE,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``count`` joint configurations ``q`` uniform in ``box`` and the readings of the distorted camera of
    ``physics.arm2dof``, ``y_v = camera(q) + N(0, sigma_v^2)``. Returns ``q``, ``y_v`` and the noise-free
    ``camera(q)``, each ``(count, 2)`` float64."""
    if not isinstance(count, int) or count < 1:
        raise ValueError(f"count: expected a positive int, got {count!r}")
    sensors = sensors or ArmSensors()
    low, high = (torch.as_tensor(bound, dtype=torch.float64) for bound in box)
    if low.shape != (2,) or high.shape != (2,) or (high < low).any():
        raise ValueError(f"box: expected two (2,) bounds with low <= high, got {box}")
    q = low + (high - low) * torch.rand(count, 2, dtype=torch.float64, generator=generator)
    clean = sensors.camera(TwoLinkArm(count, model=arm_model), q)
    noise = torch.randn(count, 2, dtype=torch.float64, generator=generator)
    return q, clean + sensors.noise["camera"] * noise, clean


class GPCameraFit(L.LightningModule):
    """Lightning module maximising the exact marginal likelihood of the GP camera model (full-batch Adam).

    ``training_step`` returns ``-(1/N) log p(Y | Q, theta)`` (:meth:`CameraGPRegression.negative_log_likelihood`);
    with ``Trainer(max_steps=k)`` the result equals ``fit_gp_camera(positions, readings, k, learning_rate)``.
    :meth:`camera` freezes the predictive mean into the :class:`GPCameraModel` used by the estimators.

    Parameters
    ----------
    positions : ``(N, n)`` joint configurations
    readings : ``(N, m)`` camera readings.
    learning_rate : Adam step.
    """

    def __init__(self, positions: torch.Tensor, readings: torch.Tensor, learning_rate: float = 0.1) -> None:
        super().__init__()
        if not learning_rate > 0:
            raise ValueError(f"learning_rate: expected > 0, got {learning_rate!r}")
        self.regression = CameraGPRegression(positions, readings)
        self.learning_rate = float(learning_rate)
        self.history: list[float] = []

    def train_dataloader(self) -> DataLoader:
        """One full batch ``(Q (N, n), Y (N, m))`` per step: the exact GP objective needs all points."""
        data = TensorDataset(self.regression.positions, self.regression.targets.T)
        return DataLoader(data, batch_size=len(data))

    def training_step(self, batch: tuple[torch.Tensor, torch.Tensor], batch_idx: int) -> torch.Tensor:
        """``-(1/N) log p(Y | Q, theta)`` on the full batch."""
        loss = self.regression.negative_log_likelihood()
        self.history.append(float(loss.detach()))
        self.log("train_negative_log_likelihood", loss.detach(), batch_size=batch[0].shape[0])
        return loss

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """Adam on the GP hyper-parameters ``theta``."""
        return torch.optim.Adam(self.regression.parameters(), lr=self.learning_rate)

    def log_marginal_likelihood(self) -> float:
        """``log p(Y | Q, theta)`` at the current hyper-parameters."""
        return self.regression.log_marginal_likelihood()

    def camera(self) -> GPCameraModel:
        """The fitted predictive mean as a :class:`GPCameraModel`."""
        return self.regression.freeze()
