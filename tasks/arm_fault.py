"""Fault scenario of the 2-DOF arm (Pezzato's thesis, Table 3.1): encoder freeze and camera bias under the
u-AIC with fault detection, isolation and recovery, with and without recovery."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from aiflow.continuous import FaultMonitor
from physics.arm2dof import ArmSensors, SensorFault, TwoLinkArm
from tasks import _bounds
from tasks._arm import fault_tolerant_uaic, fit_camera, initial_state
from tasks._bounds import MAX_TIME_S, at_most, bounded

NAME = "arm-fault"
DESCRIPTION = "2-DOF arm, u-AIC: encoder freeze and camera bias detected, isolated and recovered (or not)"

GOALS = ((-0.2, 0.5), (-0.6, 0.2))


@dataclass
class Config:
    """Settings of the fault scenario (``aiflow run arm-fault key=value``)."""

    seed: int = 0
    trials: int = 4
    out: str | None = None
    #: goals mu_d1 on [0, segment), mu_d2 on [segment, 2 segment), then mu_d1 for ``final_segment`` s; the fault
    #: starts at 2 * segment (8 s), with the goal switch that makes the arm move
    segment: float = bounded(4.0, gt=0, le=MAX_TIME_S)
    final_segment: float = bounded(8.0, gt=0, le=MAX_TIME_S)
    dt: float = bounded(1e-3, gt=0, le=1)
    alpha: float = bounded(0.2, gt=0, lt=1)
    residual_filter: float = bounded(0.05, gt=0, le=1)
    camera_points: int = bounded(120, ge=3, le=100_000)
    camera_bias: float = bounded(0.04, ge=-10, le=10)

    rules = (at_most("dt", "segment"),)


def _goal(time: float, segment: float) -> torch.Tensor:
    return torch.tensor(GOALS[min(int(time // segment), 2) % 2], dtype=torch.float64)


def _faults(config: Config) -> dict[str, SensorFault]:
    start = 2 * config.segment
    return {
        "encoder_freeze": SensorFault("q", "freeze", start, channels=(0,)),
        "camera_bias": SensorFault("camera", "bias", start, value=config.camera_bias),
    }


def simulate(
    config: Config,
    camera,
    faults: SensorFault | list[SensorFault] | None,
    recover: bool | torch.Tensor,
    calibration=None,
    seed: int = 0,
    arms: int | None = None,
):
    """Run the scenario for ``arms`` arms (default ``config.trials``) in one batch: every fault (its ``worlds`` mask
    picks its arms) and ``recover`` (a bool, or ``(arms,)`` bool per arm) side by side. Without ``calibration`` (a
    healthy run) the monitor's filtered residuals are collected; with it (``{key: (N, m)}``) the monitor detects,
    isolates and (maybe) recovers. Returns the logged time series ``{name: (T, arms, ...)}``."""
    arms = config.trials if arms is None else arms
    faults = [] if faults is None else [faults] if isinstance(faults, SensorFault) else list(faults)
    generator = torch.Generator().manual_seed(seed)
    arm = TwoLinkArm(arms, dt=config.dt)
    sensors = ArmSensors(faults=faults, generator=generator)
    controller, proprioceptive, visual = fault_tolerant_uaic(camera, config.dt)
    monitor = FaultMonitor(
        controller, proprioceptive, visual, alpha=config.alpha, residual_filter=config.residual_filter, recover=recover
    )
    if calibration is not None:
        monitor.calibrate(calibration)
    state = initial_state(arms)
    for estimator in (controller, proprioceptive, visual):
        estimator.reset(state.q.clone())
    monitor.reset_monitor(arms)
    steps = int(round((2 * config.segment + config.final_segment) / config.dt))
    log: dict[str, list] = {k: [] for k in ("q", "belief", "goal", "distance", "proprioceptive", "visual", "alarm")}
    residuals: dict[str, list] = {key: [] for key in monitor.detectors}
    with torch.no_grad():
        for k in range(steps):
            time = k * config.dt
            goal = _goal(time, config.segment)
            readings = sensors.read(arm, state, time)
            torque = controller.step(readings, goal)
            if calibration is None:
                monitor.update_estimators(readings, torque)
                for key, value in monitor.residuals(readings).items():
                    residuals[key].append(value)
            else:
                report = monitor.step(readings, torque)
                for key in ("distance", "proprioceptive", "visual", "alarm"):
                    log[key].append(report[key])
                log.setdefault("isolated", []).append(report["isolated"])
            state = arm.integrate(state, torque)
            log["q"].append(state.q)
            log["belief"].append(controller.belief[:, 0].clone())
            log["goal"].append(goal.expand(arms, 2))
    out = {key: torch.stack(value) for key, value in log.items() if value}
    out["time"] = torch.arange(steps, dtype=torch.float64) * config.dt
    if calibration is None:
        out["calibration"] = {key: torch.cat(value) for key, value in residuals.items()}
    return out


def select_arms(log: dict, arms) -> dict:
    """The logged series of some arms of a batched :func:`simulate` run: ``arms`` a ``(B,)`` bool mask or a slice of
    the arm axis (axis 1 of every series); ``time`` ``(T,)`` is shared."""
    return {key: value if key == "time" else value[:, arms] for key, value in log.items()}


def _metrics(run: dict, config: Config) -> dict:
    time, q, goal, belief = run["time"], run["q"], run["goal"], run["belief"]
    fault_time = 2 * config.segment
    tail = time >= time[-1] - 1.0
    e_ss = (goal[tail] - q[tail]).mean(0).mean(0)  # signed, averaged over the last second and the arms
    rmse = (belief - q).square().mean(0).mean(0).sqrt()
    alarm = run["alarm"]  # (T, B)
    onsets = alarm & ~torch.cat((torch.zeros_like(alarm[:1]), alarm[:-1]))
    before = time < fault_time
    false_alarms = int(onsets[before].sum())
    after = alarm & (time >= fault_time)[:, None]
    detected = after.any(0)
    first = torch.where(after, time[:, None], torch.inf).amin(0)
    delay = (first - fault_time)[detected]
    isolated = run["isolated"][-1]
    return {
        "e_ss": e_ss.tolist(),
        "rmse": rmse.tolist(),
        "detection_delay_s": float(delay.mean()) if len(delay) else None,
        "detected_fraction": float(detected.double().mean()),
        "false_alarms": false_alarms,
        "isolated_sensor": [int(i) for i in isolated],
    }


def _figures(runs: dict, config: Config, out: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 6))
    axes = fig.subplots(2, len(runs) // 2, sharex=True, squeeze=False)
    for column, (name, run) in enumerate(runs.items()):
        ax = axes[column % 2][column // 2]
        t = run["time"].numpy()
        for joint in range(2):
            ax.plot(t, run["q"][:, 0, joint].numpy(), label=f"q{joint + 1}")
            ax.plot(t, run["goal"][:, 0, joint].numpy(), "k--", lw=0.8)
        ax.axvline(2 * config.segment, color="r", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("rad")
    axes[0][0].legend()
    fig.supxlabel("time [s]")
    fig.tight_layout()
    fig.savefig(out / "joint_response.png", dpi=100)
    fig = Figure(figsize=(12, 3.5))
    axes = fig.subplots(1, len(runs) // 2, squeeze=False)
    for column, (name, run) in enumerate(runs.items()):
        if not name.endswith("/recovery"):
            continue
        ax = axes[0][column // 2]
        t = run["time"].numpy()
        for key in ("distance", "proprioceptive", "visual"):
            ax.semilogy(t, run[key][:, 0].clamp(1e-4, 1e4).numpy(), label=key)
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.axvline(2 * config.segment, color="r", lw=0.8)
        ax.set_title(f"{name}: d_M / threshold", fontsize=9)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(out / "normalised_distance.png", dpi=100)


def run(config: Config) -> dict:
    """Metrics per fault type and mode: ``e_ss`` and ``rmse`` per joint, ``detection_delay_s``, ``false_alarms``."""
    _bounds.check(config)
    generator = torch.Generator().manual_seed(config.seed)
    arm = TwoLinkArm(1, dt=config.dt)
    camera = fit_camera(arm, ArmSensors(), config.camera_points, generator)
    healthy = simulate(config, camera, [], recover=False, seed=config.seed + 1)
    # the four runs (each fault with and without recovery) as one batch of 4 x trials arms; fresh faults
    faults = _faults(config)
    cases = [(name, mode) for name in faults for mode in ("recovery", "no_recovery")]
    case = torch.arange(len(cases)).repeat_interleave(config.trials)
    names = [cases[c][0] for c in case.tolist()]
    for name, fault in faults.items():
        fault.worlds = torch.tensor([arm == name for arm in names])
    recover = torch.tensor([cases[c][1] == "recovery" for c in case.tolist()])
    batch = simulate(
        config, camera, list(faults.values()), recover, healthy["calibration"], seed=config.seed + 2, arms=len(case)
    )
    metrics, runs = {name: {} for name in faults}, {}
    for index, (fault_name, mode) in enumerate(cases):
        run_log = select_arms(batch, case == index)
        metrics[fault_name][mode] = _metrics(run_log, config)
        runs[f"{fault_name}/{mode}"] = run_log
    metrics["sensor_names"] = ["q", "qd", "camera"]
    if config.out:
        out = Path(config.out)
        out.mkdir(parents=True, exist_ok=True)
        _figures(runs, config, out)
    return metrics
