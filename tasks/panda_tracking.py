"""7-DOF Panda (Pezzato's thesis, section 4.7.2): sinusoidal joint tracking and a push-hold-release interaction,
AIC vs u-AIC, on the Newton-simulated Panda with gravity compensation (as on the real robot).

Two episodes run in one batch of ``4 * trials`` Newton worlds and one time loop (one plant, kernels compiled once):
``[AIC tracking, AIC interaction, u-AIC tracking, u-AIC interaction]``, ``trials`` worlds each.

* Tracking: ``q_ref(t) = q_c + A sin(2 pi f t + phi)``, ``qd_ref = 2 pi f A cos(2 pi f t + phi)`` with random
  centres ``q_c``, amplitudes ``A`` and phases ``phi`` per trial and joint; the arm starts at rest at ``q_ref(0)``.
  The u-AIC gets both references (``f* = K_p (q_ref - mu) + K_i' I + K_d (qd_ref - mu')``), the AIC its goal
  ``mu_d = q_ref(t)`` (its generative model has no velocity reference).
* Interaction: the arm rests at a random set point; from ``push_start`` a hand moves every joint by a random
  displacement ``d`` (``push_duration``, smooth-step), holds it until ``release`` and lets go.

Both controllers command ``u`` on top of the plant's gravity compensation (the applied torque is
``clip(u + g(q), tau_max)``); the logged ``torque`` is ``u``.

Metrics per controller (``aic``, ``uaic``): ``tracking_rmse`` and ``velocity_rmse`` (``q - q_ref``, ``qd - qd_ref``
after ``transient``), ``belief_rmse`` (``mu - q``, tracking), ``overshoot_after_release`` [%] (largest excursion
past the set point after release, opposite to the push, relative to ``|d|``), ``settling_time_after_release``
[s] (last time outside 5 % of ``|d|``), ``steady_state_error`` [rad] (end of the run), ``torque_growth_while_held``
[N m] (``|u|`` at release minus ``|u|`` when the hold starts: integrator wind-up). Each is ``per_joint`` (means
over trials) and ``mean`` (over joints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from aiflow.continuous import AIC, UAIC, PIDPrior
from physics.panda import READY, PandaArm, PandaModel
from tasks import _bounds
from tasks._bounds import MAX_TIME_S, Rule, at_most, bounded, less

NAME = "panda-tracking"
DESCRIPTION = "7-DOF Panda (Newton): sinusoid tracking and push-hold-release, AIC vs u-AIC"

#: diagonal of the Panda's mass matrix at the ready pose, rounded [kg m^2] (model-based tuning of both controllers)
NOMINAL_INERTIA = (0.5, 1.5, 0.9, 0.8, 0.03, 0.03, 0.005)


#: the push lies inside the run and is released before its end
PUSH_TIMING = Rule(("push_start", "push_duration", "release", "duration"),
                   lambda start, duration, release, end: start + duration < release < end,
                   "push_start + push_duration < release < duration")  # fmt: skip


@dataclass
class Config:
    """Settings of the Panda experiments (``aiflow run panda-tracking key=value``)."""

    seed: int = 0
    trials: int = 8
    out: str | None = None
    duration: float = bounded(6.0, gt=0, le=MAX_TIME_S)
    dt: float = bounded(1e-3, gt=0, le=1)
    substeps: int = bounded(2, ge=1, le=100)
    noise: float = bounded(1e-3, ge=0, le=1)
    #: tracking: frequency [Hz], amplitude range [rad], centre offsets around the ready pose [rad]
    frequency: float = bounded(0.3, ge=0, le=100)
    amplitude: tuple[float, float] = bounded((0.1, 0.25), length=2, ge=0, le=math.pi, ordered=True)
    centre_spread: float = bounded(0.1, ge=0, le=1)
    transient: float = bounded(1.0, ge=0, le=MAX_TIME_S)
    #: interaction: set points around the ready pose, ``|push|`` range [rad], timing [s]
    set_point_spread: float = bounded(0.2, ge=0, le=1)
    push: tuple[float, float] = bounded((0.15, 0.3), length=2, ge=0, le=math.pi, ordered=True)
    push_start: float = bounded(0.5, ge=0, le=MAX_TIME_S)
    push_duration: float = bounded(0.5, gt=0, le=MAX_TIME_S)
    release: float = bounded(3.0, gt=0, le=MAX_TIME_S)
    #: u-AIC f*: closed-loop natural frequency [rad/s] and damping ratio of K_p = I w^2, K_d = 2 zeta I w on
    #: the nominal inertia; integral rate [1/s] (K_i' = K_p dt rate), the integral clamped so that its torque is at
    #: most that of a position error of ``integral_authority`` [rad] (anti-windup, K_i' I_max = K_p authority)
    bandwidth: float = bounded(20.0, gt=0, le=1e4)
    damping_ratio: float = bounded(1.0, gt=0, le=100)
    integral_rate: float = bounded(2.0, gt=0, le=1e4)
    integral_authority: float = bounded(0.02, gt=0, le=math.pi)
    #: AIC: k_mu and k_a = action_gain * I (per joint), all precisions 1
    belief_rate: float = bounded(20.0, gt=0, le=1e6)
    action_gain: float = bounded(400.0, gt=0, le=1e6)

    rules = (at_most("dt", "duration"), less("transient", "duration"), PUSH_TIMING)


def make_controllers(config: Config, torque_limit: torch.Tensor) -> dict[str, torch.nn.Module]:
    """AIC (precisions 1, ``k_mu``, per-joint ``k_a = action_gain I``) and u-AIC (PID prior ``K_p = I w^2``,
    ``K_d = 2 zeta I w``, clamped integral), both clamped to the torque limits ``(7,)``.

    The AIC's defaults (k_mu = 20, k_a = 400 I) give a set-point step of 0.2 rad on every joint without overshoot,
    settling in about 3 s (the belief's time constant tau = 1 s); a larger k_mu or a smaller k_a overshoots."""
    inertia = torch.tensor(NOMINAL_INERTIA, dtype=torch.float64)
    omega = config.bandwidth
    proportional = inertia * omega**2
    derivative = 2 * config.damping_ratio * inertia * omega
    integral_gain = proportional * config.dt * config.integral_rate
    integral_limit = config.integral_authority * proportional / integral_gain
    pid = PIDPrior(7, proportional, integral_gain, torch.diag(derivative), integral_limit)
    aic = AIC(
        7,
        dt=config.dt,
        belief_rate=config.belief_rate,
        action_rate=config.action_gain * inertia,
        torque_limit=torque_limit,
    )
    uaic = UAIC(7, dt=config.dt, controller=pid, torque_limit=torque_limit)
    return {"aic": aic, "uaic": uaic}


def scenario(config: Config, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Random references ``(trials, 7)`` each: ``centre``, ``amplitude``, ``phase`` (tracking), ``set_point``,
    ``displacement`` (interaction)."""
    shape = (config.trials, 7)
    ready = torch.tensor(READY, dtype=torch.float64)

    def uniform(low: float, high: float) -> torch.Tensor:
        return low + (high - low) * torch.rand(shape, dtype=torch.float64, generator=generator)

    sign = torch.where(torch.rand(shape, generator=generator) < 0.5, -1.0, 1.0).double()
    return {
        "centre": ready + uniform(-config.centre_spread, config.centre_spread),
        "amplitude": uniform(*config.amplitude),
        "phase": uniform(0.0, 2 * math.pi),
        "set_point": ready + uniform(-config.set_point_spread, config.set_point_spread),
        "displacement": sign * uniform(*config.push),
    }


def reference(scene: dict, frequency: float, time: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``q_ref(t)``, ``qd_ref(t)`` ``(trials, 7)``."""
    omega = 2 * math.pi * frequency
    angle = omega * time + scene["phase"]
    return scene["centre"] + scene["amplitude"] * torch.sin(angle), omega * scene["amplitude"] * torch.cos(angle)


def _smooth_step(x: float) -> tuple[float, float]:
    """``s(x) = 3 x^2 - 2 x^3`` on [0, 1] and its derivative ``6 x (1 - x)``."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3 - 2 * x), 6 * x * (1 - x)


def simulate(config: Config) -> dict[str, torch.Tensor]:
    """Closed loop of the ``4 trials`` worlds; returns time ``(T,)`` and logs ``(T, 4 trials, 7)``: ``q``, ``qd``,
    ``belief``, ``torque``, ``reference``, ``velocity_reference`` (plus the scenario)."""
    import warp as wp

    wp.config.quiet = True  # the experiment's output is its metrics, not Warp's banner and module-load lines
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    trials = config.trials
    generator = torch.Generator().manual_seed(config.seed)
    scene = scenario(config, generator)
    model = PandaModel(dt=config.dt, substeps=config.substeps, noise_position=config.noise, noise_velocity=config.noise)
    arm = PandaArm(4 * trials, model, generator=torch.Generator().manual_seed(config.seed + 1))
    controllers = make_controllers(config, arm.torque_limit)
    ref0, _ = reference(scene, config.frequency, 0.0)
    start = torch.cat((ref0, scene["set_point"])).repeat(2, 1)  # (4 trials, 7)
    arm.reset(start)
    for controller in controllers.values():
        controller.reset(start[: 2 * trials].clone())
    interaction = torch.zeros(4 * trials, dtype=torch.bool)
    interaction[trials : 2 * trials] = True
    interaction[3 * trials :] = True
    push_origin = None
    log = {key: [] for key in ("q", "qd", "belief", "torque", "reference", "velocity_reference")}
    steps = int(round(config.duration / config.dt))
    with torch.no_grad():
        for k in range(steps):
            time = k * config.dt
            q_ref, qd_ref = reference(scene, config.frequency, time)
            goal = torch.cat((q_ref, scene["set_point"]))
            velocity_goal = torch.cat((qd_ref, torch.zeros_like(qd_ref)))
            readings = arm.read()
            torque = torch.cat(
                (
                    controllers["aic"].step({name: value[: 2 * trials] for name, value in readings.items()}, goal),
                    controllers["uaic"].step(
                        {name: value[2 * trials :] for name, value in readings.items()}, goal, velocity_goal
                    ),
                )
            )
            next_time = time + config.dt
            hold = config.push_start <= next_time < config.release
            if hold and push_origin is None:
                push_origin = arm.state["q"].clone()
            if hold:
                progress, rate = _smooth_step((next_time - config.push_start) / config.push_duration)
                push = scene["displacement"].repeat(4, 1)
                state, _ = arm.step(
                    torque,
                    hold=interaction,
                    hold_position=push_origin + progress * push,
                    hold_velocity=rate / config.push_duration * push,
                )
            else:
                state, _ = arm.step(torque)
            log["q"].append(state["q"])
            log["qd"].append(state["qd"])
            log["belief"].append(torch.cat((controllers["aic"].belief[:, 0], controllers["uaic"].belief[:, 0])))
            log["torque"].append(torque)
            log["reference"].append(goal.repeat(2, 1))
            log["velocity_reference"].append(velocity_goal.repeat(2, 1))
    out = {key: torch.stack(value) for key, value in log.items()}
    out["time"] = (torch.arange(steps, dtype=torch.float64) + 1) * config.dt
    out.update(scene)
    return out


def _summary(values: torch.Tensor) -> dict:
    """``(trials, 7)`` -> per-joint means over trials and their mean."""
    per_joint = values.nanmean(0)
    return {"per_joint": per_joint.tolist(), "mean": float(per_joint.mean())}


def summarise(run: dict, config: Config, rows: slice, interaction_rows: slice) -> dict:
    """Metrics of one controller from its tracking ``rows`` and ``interaction_rows`` of the batch."""
    time = run["time"]
    after = time >= config.transient
    error = (run["q"][after][:, rows] - run["reference"][after][:, rows]).square().mean(0).sqrt()
    velocity_error = (run["qd"][after][:, rows] - run["velocity_reference"][after][:, rows]).square().mean(0).sqrt()
    belief = (run["belief"][:, rows] - run["q"][:, rows]).square().mean(0).sqrt()

    q = run["q"][:, interaction_rows]
    deviation = q - run["set_point"][None]
    displacement = run["displacement"]
    size = displacement.abs()
    released = time >= config.release
    beyond = (-deviation[released] * torch.sign(displacement)[None]).amax(0).clamp_min(0)
    outside = (deviation.abs() > 0.05 * size[None]) & released[:, None, None]
    last_outside = torch.where(outside, time[:, None, None], torch.full_like(outside, config.release, dtype=time.dtype))
    settling = last_outside.amax(0) - config.release
    tail = max(1, int(0.05 * len(time)))
    steady = deviation[-tail:].abs().mean(0)
    torque = run["torque"][:, interaction_rows].abs()
    hold_start = int(round((config.push_start + config.push_duration) / config.dt))
    at_release = int(round(config.release / config.dt)) - 1
    growth = torque[at_release] - torque[hold_start]
    return {
        "tracking_rmse": _summary(error),
        "velocity_rmse": _summary(velocity_error),
        "belief_rmse": _summary(belief),
        "overshoot_after_release": _summary(100 * beyond / size),
        "settling_time_after_release": _summary(settling),
        "steady_state_error": _summary(steady),
        "torque_growth_while_held": _summary(growth),
    }


def run(config: Config) -> dict:
    """``{'aic': metrics, 'uaic': metrics}`` (see the module docstring)."""
    _bounds.check(config)
    run_log = simulate(config)
    t = config.trials
    metrics = {
        "aic": summarise(run_log, config, slice(0, t), slice(t, 2 * t)),
        "uaic": summarise(run_log, config, slice(2 * t, 3 * t), slice(3 * t, 4 * t)),
    }
    if config.out:
        _figures(run_log, config, Path(config.out))
    return metrics


def _figures(run: dict, config: Config, out: Path) -> None:
    from matplotlib.figure import Figure

    out.mkdir(parents=True, exist_ok=True)
    t, trials = run["time"].numpy(), config.trials
    joints = (0, 1, 3)
    fig = Figure(figsize=(8, 7))
    axes = fig.subplots(len(joints), 1, sharex=True)
    for ax, j in zip(axes, joints, strict=True):
        ax.plot(t, run["reference"][:, 0, j].numpy(), "k--", lw=1.0, label="reference")
        ax.plot(t, run["q"][:, 0, j].numpy(), label="AIC")
        ax.plot(t, run["q"][:, 2 * trials, j].numpy(), label="u-AIC")
        ax.set_ylabel(f"q{j + 1} [rad]")
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle("Panda joint tracking of a sinusoid (trial 0)")
    fig.tight_layout()
    fig.savefig(out / "tracking.png", dpi=100)

    fig = Figure(figsize=(8, 6))
    axes = fig.subplots(2, 1, sharex=True)
    for name, row in (("AIC", trials), ("u-AIC", 3 * trials)):
        deviation = run["q"][:, row] - run["set_point"][0]
        axes[0].plot(t, deviation[:, 1].numpy(), label=f"{name} q2")
        axes[1].plot(t, run["torque"][:, row, 1].numpy(), label=f"{name} u2")
    for ax in axes:
        ax.axvspan(config.push_start, config.release, alpha=0.15, color="gray")
        ax.legend(loc="upper right")
    axes[0].axhline(0.0, color="k", lw=0.8)
    axes[0].set_ylabel("q2 - set point [rad]")
    axes[1].set_ylabel("torque u2 [N m]")
    axes[1].set_xlabel("time [s]")
    fig.suptitle("Pushed and held (grey), then released (trial 0)")
    fig.tight_layout()
    fig.savefig(out / "release.png", dpi=100)
