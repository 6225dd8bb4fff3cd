"""Stand Newton's own quadruped (``newton/examples/assets/quadruped.urdf``, as it ships) up from lying on its side
or back and hold it standing, with MPPI over K loaded planning worlds and a residual cost: a short file a user can copy.

Model: :class:`~physics.newton.model.ModelWorlds` of the URDF on a free base over a ground plane, its twelve
hinges driven by position actuators (``tau = kp (u - q) - kv qd``, clipped to the file's 80 N m effort; the input
``u`` is the joint's target angle), the four shanks a contact group. The file's legs are light (1e-3 kg m^2
links), so each joint and body gets 0.01 kg m^2 of armature, as Newton's own URDF example does (a limp fall from
0.7 m without it went non-finite after 1.5 s; held by the actuators at the standing pose, 3 s of 5 ms
Featherstone steps stayed finite with or without it, without it sliding 0.6 m, and 10 ms steps with it). The
control period is 0.04 s of four 10 ms steps.

Why this task: standing up is the legged skill a position-controlled robot needs before any gait, its success is
a state that can be checked (the base's height and tilt), and from a side or the back it is not won by a fixed
posture: commanding the standing pose at once (:func:`stand_in_place`, no planner) stood none of the starts
(docs/your-robot.md), where from the belly with the legs splayed (``start=belly``) it stood 9 of 10, so that start
is kept only as an option.

Cost: the base's height (target ``height``), its orientation (upright at the yaw it started at: the heading is
free), the base's twist (running and terminal), and the targets' distance from the standing pose (running). The
noise is Halton splines of 3 knots over the horizon (smooth target paths): with i.i.d. noise per step the robot
got up as fast but its base wobbled past the tilt tolerance while standing.

A trial starts lying (``start="side"``): the base dropped from 0.13 m rolled by +-pi/2 (the side drawn) +-0.2 rad
at a random yaw (``U(-pi, pi)``), the joints at the standing pose perturbed by ``U(-0.3, 0.3)`` rad, then let
settle for ``settle`` s with those targets (it ends on a side or, rolling on, on its back); the robot that is
controlled is one world drawn with its own masses and frictions (``Randomisation({"mass": mass_spread,
"friction": friction_spread})``), the planning worlds are nominal. Success: the base at least ``min_height`` m
high and tilted at most ``tolerance`` rad from upright (0.3 m, 0.3 rad: lying is below 0.12 m, kneeling on a side
0.22-0.26 m at about 0.5 rad) for ``hold`` s without a break, within ``duration``. Metrics: ``success_rate``,
``successes``, ``time_to_success_s`` (mean over successes), ``diverged`` (trials whose robot state became
non-finite; a planning world that does gets an infinite cost), ``controller_rate_hz`` (MPPI iterations per
wall-clock second).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import newton.examples
import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI
from aiflow.mppi.costs.residuals import ResidualCost, body_orientation, body_position, control, joint_velocity
from physics import Actuator, ModelWorlds, Randomisation
from tasks._bounds import MAX_SAMPLES, MAX_TIME_S, MAX_WEIGHT, at_most, bounded
from tasks._trials import run_serial

NAME = "quadruped-standup"
DESCRIPTION = "stand Newton's quadruped URDF up from lying and hold it (MPPI on loaded Newton worlds, residual cost)"
TIMINGS = ("controller_rate_hz",)
JOINTS = tuple(f"{leg}_{joint}" for leg in ("LF", "RF", "LH", "RH") for joint in ("HAA", "HFE", "KFE"))
FEET = ("LF_SHANK", "RF_SHANK", "LH_SHANK", "RH_SHANK")
#: joint angles of the standing pose (Newton's URDF example) and of lying with the legs splayed out sideways
STAND = (0.2, 0.4, -0.6, -0.2, -0.4, 0.6, -0.2, 0.4, -0.6, 0.2, -0.4, 0.6)
LYING = (1.4, 0.0, 0.0, -1.4, 0.0, 0.0, -1.4, 0.0, 0.0, 1.4, 0.0, 0.0)


@dataclass
class Config:
    """Settings of the stand-up (``aiflow run quadruped-standup key=value``)."""

    seed: int = 0
    trials: int = 10
    out: str | None = None
    num_samples: int = bounded(64, ge=4, le=MAX_SAMPLES)
    horizon: int = bounded(10, ge=2, le=400)
    dt: float = bounded(0.04, gt=0, le=0.2)
    substeps: int = bounded(4, ge=1, le=50)
    #: noise of the target angles [rad] (docs/your-robot.md: what was tried)
    noise_sigma: float = bounded(0.3, gt=0, le=10)
    #: the noise of the samples: Halton splines of ``num_knots`` knots over the horizon ("halton": smooth targets,
    #: they held the stance where i.i.d. noise per step, "gaussian", let the base wobble past the tolerance)
    sampler: str = bounded("halton", choices=("gaussian", "halton"))
    num_knots: int = bounded(3, ge=2, le=3)  # Halton points of at most 46 dimensions: 3 knots x 12 joints
    #: eta bounds of the temperature search as fractions of K: (eta_fraction K, 2 eta_fraction K)
    eta_fraction: float = bounded(0.05, gt=0, le=0.5)
    kp: float = bounded(100.0, gt=0, le=1e5)
    kv: float = bounded(2.0, ge=0, le=1e3)
    armature: float = bounded(0.01, ge=0, le=10)
    height: float = bounded(0.45, gt=0, le=2)
    height_weight: float = bounded(50.0, ge=0, le=MAX_WEIGHT)
    upright_weight: float = bounded(20.0, ge=0, le=MAX_WEIGHT)
    twist_weight: float = bounded(0.05, ge=0, le=MAX_WEIGHT)
    pose_weight: float = bounded(0.5, ge=0, le=MAX_WEIGHT)
    #: terminal weights are this times the running ones
    terminal_factor: float = bounded(2.0, ge=0, le=1e3)
    mass_spread: float = bounded(0.2, ge=0, lt=1)
    friction_spread: float = bounded(0.3, ge=0, lt=1)
    #: "side": lying on its left or right side (drawn), legs near the standing pose; "belly": on its belly with
    #: the legs splayed out sideways (commanding the standing pose stood 9 of 10 such starts up without a planner)
    start: str = bounded("side", choices=("side", "belly"))
    settle: float = bounded(0.6, ge=0, le=MAX_TIME_S)
    duration: float = bounded(5.0, gt=0, le=MAX_TIME_S)
    hold: float = bounded(2.0, gt=0, le=MAX_TIME_S)
    #: standing: the base at least this high [m] (lying: <= 0.12 m; kneeling on a side: 0.22-0.26 m; the
    #: standing pose holds it at 0.37-0.43 m) and tilted at most ``tolerance`` [rad] (kneeling: about 0.5)
    min_height: float = bounded(0.3, gt=0, le=2)
    tolerance: float = bounded(0.3, gt=0, le=math.pi)

    rules = (at_most("hold", "duration"), at_most("dt", "duration"))


def quadruped(config: Config, num_worlds: int, randomisation: Randomisation | None = None, seed: int = 0):
    """``num_worlds`` quadrupeds on the ground with position-driven joints (module docstring)."""
    actuators = [Actuator(j, "position", kp=config.kp, kv=config.kv, lower=-math.pi, upper=math.pi, force_limit=80.0)
                 for j in JOINTS]  # fmt: skip
    return ModelWorlds(newton.examples.get_asset("quadruped.urdf"), num_worlds, actuators=actuators,
                       contact_groups={"feet": FEET}, floating=True, ground=True, dt=config.dt,
                       substeps=config.substeps, armature=config.armature, body_armature=config.armature,
                       tile_gemm=True, randomisation=randomisation, seed=seed)  # fmt: skip


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """The rotation by ``yaw`` about z as ``(x, y, z, w)``."""
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def residuals(config: Config, yaw: float = 0.0) -> list:
    """The cost's residuals and weights (module docstring); upright at ``yaw``."""
    factor = config.terminal_factor
    weights = lambda w: dict(weight=w, terminal_weight=factor * w)  # noqa: E731
    return [
        body_position("base", (config.height,), axes="z", **weights(config.height_weight)),
        body_orientation("base", yaw_quaternion(yaw), **weights(config.upright_weight)),
        joint_velocity("floating_base", **weights(config.twist_weight)),
        control(target=STAND, weight=config.pose_weight),
    ]


def make_controller(config: Config, seed: int, yaw: float = 0.0) -> MPPI:
    """MPPI over ``num_samples`` nominal planning worlds, its mean plan starting at the standing pose."""
    planner = quadruped(config, config.num_samples)
    k, eta = config.num_samples, config.eta_fraction
    return MPPI(planner, ResidualCost(planner, residuals(config, yaw)), control_dim=len(JOINTS), num_samples=k,
                horizon=config.horizon, noise_sigma=config.noise_sigma, u_init=torch.tensor(STAND),
                sampler=config.sampler, num_knots=min(config.num_knots, config.horizon),
                eta_bounds=(max(1.0, eta * k), max(1.0, 2 * eta * k)), adaptation="bisection",
                u_min=-math.pi, u_max=math.pi, seed=seed)  # fmt: skip


def tilt(quat: torch.Tensor) -> torch.Tensor:
    """Angle [rad] between the base's z axis and the world's, of ``quat`` ``(..., 4)`` (x, y, z, w)."""
    cosine = 1 - 2 * (quat[..., 0].square() + quat[..., 1].square())
    return torch.arccos(cosine.clamp(-1.0, 1.0))


def yaw_of(quat: torch.Tensor) -> float:
    """The heading [rad] of ``quat`` (x, y, z, w)."""
    x, y, z, w = (float(v) for v in quat)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def standing(q: torch.Tensor, config: Config) -> bool:
    """The base at least ``min_height`` high and within ``tolerance`` of upright (``q`` the robot's coordinates)."""
    return bool(q[2] >= config.min_height) and bool(tilt(q[3:7]) <= config.tolerance)


def start_quaternion(yaw: float, roll: float) -> torch.Tensor:
    """``(x, y, z, w)`` of the base rolled by ``roll`` about its long axis, then turned by ``yaw`` about z."""
    cy, sy, cr, sr = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(roll / 2), math.sin(roll / 2)
    return torch.tensor([cy * sr, sy * sr, sy * cr, cy * cr])


def lying_start(config: Config, index: int) -> tuple[ModelWorlds, torch.Tensor]:
    """Trial ``index``'s robot (its own masses and frictions) lying at rest, and the targets it settled with."""
    generator = torch.Generator().manual_seed(config.seed * 1000 + index)
    yaw, side, lean = (2 * torch.rand(3, generator=generator) - 1).tolist()
    posture = torch.tensor(LYING if config.start == "belly" else STAND)
    targets = posture + 0.3 * (2 * torch.rand(len(JOINTS), generator=generator) - 1)
    roll = 0.0 if config.start == "belly" else math.copysign(math.pi / 2, side) + 0.2 * lean
    spread = Randomisation({"mass": config.mass_spread, "friction": config.friction_spread})
    robot = quadruped(config, 1, spread, seed=config.seed * 1000 + index)
    q = torch.cat([torch.tensor([0.0, 0.0, 0.13]), start_quaternion(math.pi * yaw, roll), targets])
    robot.reset(TensorDict({"q": q}, ()))
    for _ in range(round(config.settle / config.dt)):
        robot.step(targets)
    return robot, targets


class Standup:
    """One trial as a stepping loop from :func:`lying_start` ``(config, index)`` (:func:`trial` and the live view
    step it): ``step()`` takes one control step, ``finished`` once the robot has stood for ``hold`` s, its state
    became non-finite, or the ``duration`` is up."""

    def __init__(self, config: Config, index: int):
        self.config = config
        self.real, _ = lying_start(config, index)
        state = self.real.state
        self.controller = make_controller(config, config.seed * 1000 + index, yaw_of(state["q"][3:7]))
        self.steps, self.held, self.success_time, self.diverged = 0, 0, None, False
        self.path = [torch.cat([state["body_pos"], state["body_quat"]], -1)]

    @property
    def finished(self) -> bool:
        """Stood (``success_time`` set), diverged or out of time."""
        out_of_time = self.steps >= round(self.config.duration / self.config.dt)
        return self.success_time is not None or self.diverged or out_of_time

    def step(self) -> bool:
        """One control step (none once finished); False once the trial has ended."""
        if self.finished:
            return False
        state, _ = self.real.step(self.controller.command(self.real.state.select("q", "qd")))
        self.steps += 1
        if not bool(torch.isfinite(state["q"]).all()):
            self.diverged = True
            return False
        self.path.append(torch.cat([state["body_pos"], state["body_quat"]], -1))
        self.held = self.held + 1 if standing(state["q"], self.config) else 0
        if self.held >= round(self.config.hold / self.config.dt):
            self.success_time = self.steps * self.config.dt
        return not self.finished


def stand_in_place(config: Config, index: int) -> float | None:
    """The baseline without a planner: trial ``index``'s lying robot commanded to the standing pose at once;
    the time it has stood for ``hold`` s, or None."""
    robot, _ = lying_start(config, index)
    held = 0
    for step in range(round(config.duration / config.dt)):
        state, _ = robot.step(torch.tensor(STAND))
        held = held + 1 if standing(state["q"], config) else 0
        if held >= round(config.hold / config.dt):
            return (step + 1) * config.dt
    return None


def trial(config: Config, index: int) -> dict:
    """One stand-up from a random lying start (seeded by ``(seed, index)``); stops once it has stood."""
    episode, clock = Standup(config, index), time.perf_counter()
    while episode.step():
        pass
    rate = episode.steps / (time.perf_counter() - clock)
    path = torch.stack(episode.path).numpy()
    return {"success_time": episode.success_time, "diverged": episode.diverged, "path": path, "rate": rate}


def summarise(config: Config, records: list[dict]) -> dict:
    """The metrics of the module docstring (and the figures of trial 0, into ``out``)."""
    times = [r["success_time"] for r in records if r["success_time"] is not None]
    if config.out:
        figures(Path(config.out), records[0]["path"], config)
    return {
        "success_rate": len(times) / len(records),
        "successes": len(times),
        "trials": len(records),
        "time_to_success_s": sum(times) / len(times) if times else None,
        "diverged": sum(bool(r["diverged"]) for r in records),
        "controller_rate_hz": sum(r["rate"] for r in records) / len(records),
    }


def run(config: Config) -> dict:
    """Every trial, then :func:`summarise`."""
    import sys

    return run_serial(sys.modules[__name__], config)


def figures(out: Path, path, config: Config) -> None:
    """``standup.png`` (the base's height and tilt) and ``standup.gif`` (the robot seen from the side, its legs
    as lines from hip to knee to foot); ``path`` ``(T + 1, 13, 7)`` the bodies' positions and quaternions."""
    import numpy as np
    from matplotlib import animation
    from matplotlib.figure import Figure

    out.mkdir(parents=True, exist_ok=True)
    path = np.asarray(path)
    time_s = np.arange(len(path)) * config.dt
    quat = torch.as_tensor(path[:, 0, 3:])
    fig = Figure(figsize=(6, 3))
    ax = fig.subplots()
    ax.plot(time_s, path[:, 0, 2], label="base height [m]")
    ax.plot(time_s, tilt(quat).numpy(), label="tilt [rad]")
    ax.axhline(config.min_height, color="0.6", lw=1, ls="--")
    ax.set(xlabel="time [s]")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "standup.png", dpi=100)

    def foot(shank):  # the shank's tip, 0.25 m along its -z axis
        x, y, z, w = (torch.as_tensor(shank[..., k]) for k in range(3, 7))
        down = torch.stack([-(2 * (x * z + w * y)), -(2 * (y * z - w * x)), -(1 - 2 * (x * x + y * y))], -1)
        return shank[..., :3] + 0.25 * down.numpy()

    fig = Figure(figsize=(5, 3))
    ax = fig.subplots()
    ax.set(xlim=(-0.8, 0.8), ylim=(-0.05, 0.8), aspect="equal", xlabel="along the heading [m]", ylabel="z [m]")
    ax.axhline(0.0, color="0.6", lw=1)
    (body,) = ax.plot([], [], lw=6)
    legs = [ax.plot([], [], "o-", lw=2)[0] for _ in range(4)]

    heading = yaw_of(torch.as_tensor(path[-1, 0, 3:]))
    along = lambda frame, p: (p[0] - frame[0, 0]) * math.cos(heading) + (p[1] - frame[0, 1]) * math.sin(heading)  # noqa: E731

    def update(i):  # seen from the side of the final heading, centred on the base
        frame = path[i]
        body.set_data([along(frame, frame[2]), along(frame, frame[8])], [frame[2, 2], frame[8, 2]])
        for leg, (thigh, shank) in zip(legs, ((2, 3), (5, 6), (8, 9), (11, 12)), strict=True):
            tip = foot(frame[shank])
            leg.set_data([along(frame, p) for p in (frame[thigh], frame[shank], tip)],
                         [frame[thigh, 2], frame[shank, 2], tip[2]])  # fmt: skip
        return [body, *legs]

    frames = range(0, len(path), max(1, len(path) // 60))
    animation.FuncAnimation(fig, update, frames=frames).save(out / "standup.gif", writer=animation.PillowWriter(fps=12))
