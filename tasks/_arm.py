"""Shared pieces of the 2-DOF arm experiments (not a task): GP camera fitting, controller builders, metrics."""

from __future__ import annotations

import math

import torch

from aiflow.continuous import UAIC, GPCameraModel, JointObservation, PIDPrior, StateEstimator, fit_gp_camera
from aiflow.continuous.priors import OdometryPrediction
from physics.arm2dof import ArmSensors, ArmState, TwoLinkArm

START = (-math.pi / 2, 0.0)
#: sensor noise standard deviations of the authors' 2-DOF simulation
NOISE = {"q": 1e-3, "qd": 1e-3, "camera": 1e-2}


def fit_camera(arm: TwoLinkArm, sensors: ArmSensors, points: int, generator: torch.Generator) -> GPCameraModel:
    """Collect ``points`` camera readings in random configurations of the workspace and fit the GP model."""
    low = torch.tensor([-math.pi / 2 - 0.3, -0.3], dtype=torch.float64)
    high = torch.tensor([0.3, 1.0], dtype=torch.float64)
    q = low + (high - low) * torch.rand(points, 2, dtype=torch.float64, generator=generator)
    probe = TwoLinkArm(points, dt=arm.dt, model=arm.model)
    noise = torch.randn(points, 2, dtype=torch.float64, generator=generator)
    readings = sensors.camera(probe, q) + sensors.noise["camera"] * noise
    return fit_gp_camera(q, readings, iterations=80)


def sensor_precisions() -> dict[str, float]:
    """Precisions matched to the sensor noise, ``P_s = 1 / sigma_s^2``."""
    return {name: 1.0 / sigma**2 for name, sigma in NOISE.items()}


def fault_tolerant_uaic(camera: GPCameraModel, dt: float) -> tuple[UAIC, StateEstimator, StateEstimator]:
    """u-AIC fusing encoders, velocity sensors and camera, plus the proprioceptive and visual estimators."""
    sensors = {"q": JointObservation(2, 0), "qd": JointObservation(2, 1), "camera": camera}
    precisions = sensor_precisions()
    # the camera is trusted as much as the encoders (the authors use equal precisions), so a camera fault does
    # degrade control when it is not isolated; the prediction (odometry-accurate) is trusted 10x more
    control_precisions = {"q": precisions["q"], "qd": precisions["qd"], "camera": precisions["q"]}
    # PID prior: K_d of the authors, a stiffer K_p = 1000 and 0.1 K_i = 2 so that every goal segment settles in
    # ~2 s (with K_p = 250 the loop through the arm's friction D ~ 100 needs > 10 s); the integral is clamped to
    # (60, 25), i.e. at most (120, 50) N m, above the largest gravity torques (34, 11) N m (anti-windup)
    pid = PIDPrior(2, proportional_gain=1000.0, integral_gain=2.0, integral_limit=(60.0, 25.0))
    controller = UAIC(sensors=sensors, sensor_precision=control_precisions, state_precision=1e7, dt=dt, controller=pid)
    # proprioceptive: dead reckoning from the velocity sensors, slowly corrected by the encoders (time constant
    # ~ P_x / P_q steps), so that an encoder inconsistent with the measured motion shows in its residual
    proprioceptive = StateEstimator(
        dt=dt,
        sensors={"q": JointObservation(2, 0), "qd": JointObservation(2, 1)},
        sensor_precision={"q": precisions["q"], "qd": precisions["qd"]},
        state_precision=torch.tensor([[100.0 * precisions["q"]] * 2, [precisions["qd"]] * 2]),
    )
    # visual: camera factor with an odometry prior (measured velocities), slowly corrected by the camera, so a
    # camera jump or drift inconsistent with the measured motion shows in its residual
    visual = StateEstimator(
        dt=dt,
        sensors={"camera": camera},
        sensor_precision={"camera": precisions["camera"]},
        state_precision=torch.tensor([[200.0 * precisions["camera"]] * 2, [1e6] * 2]),
        prediction=OdometryPrediction(dt),
    )
    return controller, proprioceptive, visual


def initial_state(batch: int) -> ArmState:
    """``batch`` arms at rest at the start ``q = (-pi/2, 0)`` (hanging), ``qd = 0``."""
    q = torch.tensor(START, dtype=torch.float64).expand(batch, 2).clone()
    return ArmState(q, torch.zeros_like(q))


def step_response_metrics(
    time: torch.Tensor, position: torch.Tensor, goal: torch.Tensor, start_time: torch.Tensor, band: float = 0.02
) -> dict[str, torch.Tensor]:
    """Per-arm step metrics after ``start_time`` ``(B,)``: trajectories ``position`` ``(T, B, n)`` towards
    ``goal`` ``(B, n)``. ``e_ss`` (``|error|`` averaged over the last 5 % of the run), ``t_s`` (time after start until
    the error stays within ``band`` of the step size), ``os`` [%] (max excursion beyond the goal, relative to the step
    size). Returns tensors ``(B, n)``."""
    after = time[:, None] >= start_time[None, :]  # (T, B)
    first = after.float().argmax(0)  # (B,)
    start_position = position[first, torch.arange(position.shape[1])]  # (B, n)
    step = goal - start_position
    size = step.abs().clamp_min(1e-6)
    error = goal[None] - position  # (T, B, n)
    direction = torch.sign(step)[None]
    overshoot = torch.where(after[..., None], -error * direction, torch.zeros_like(error)).amax(0).clamp_min(0)
    tail = max(1, int(0.05 * len(time)))
    e_ss = error[-tail:].abs().mean(0)
    outside = (error.abs() > band * size[None]) & after[..., None]
    last_outside = torch.where(outside, time[:, None, None], start_time[None, :, None]).amax(0)
    t_s = last_outside - start_time[:, None]
    return {"e_ss": e_ss, "t_s": t_s, "os": 100 * overshoot / size}
