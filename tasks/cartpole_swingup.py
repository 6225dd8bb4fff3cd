"""Swing up and balance Newton's own double cart-pole (``newton/examples/assets/cartpole.urdf``, as it ships),
with MPPI over K loaded planning worlds and a residual cost: a short file a user can copy for their robot.

Model: :class:`~physics.newton.model.ModelWorlds` of the URDF, the cart's slider driven by a force (the other
joints' effort limits make them actuated in the file; ``actuators=["slider_to_cart"]`` keeps only the cart), no
collision detection (the shapes never touch). Cost: both poles' orientation residuals (with the quadratic
``upright_norm``, ``(1 - cos theta) / 4`` each: the poles' heights), the cart's distance from the centre and
its speed (running and terminal), the poles' speeds (terminal: a plan must end at rest) and the force. The
control period is 0.02 s: at 0.04 s the controller did not hold the poles from near upright (noise 25 N or 5 N,
one run each), at 0.02 s (5 N) it held them for 2 s. The ``"smooth"`` upright norm (``sqrt(|r|^2 + 0.01) - 0.1``,
steeper near upright) swung up and held 7 of seed 1's 10 starts where the quadratic one held 1. Every failure
traced with Halton-spline noise (``sampler=halton``) ran the cart into the end of its rail (+-4 m) after the
poles were up; a running cart weight of 2 (``cart_weight=2``) kept the cart within 2.6 m but the poles fell on
other starts. The terminal residual on the cart's speed (weight 2: the plan ends with the cart at rest, not
drifting on beyond the horizon) held the four starts of seeds 0 and 1 lost without it; with it 9 / 10 at seed 0
and 10 / 10 at seed 1 (docs/your-robot.md). Noise: i.i.d. Gaussian per step (Halton splines held fewer of the
starts measured).

A trial starts hanging, ``q = (x, pi + a, b)`` with ``x ~ U(-0.5, 0.5)`` m and ``a, b ~ U(-0.3, 0.3)`` rad, and
runs ``duration`` s. Success: both poles (absolute angles ``q1`` and ``q1 + q2``) within ``tolerance`` of upright
for ``hold`` s without a break, finished within ``duration``. Metrics: ``success_rate``, ``successes``,
``time_to_success_s`` (mean over successes), ``controller_rate_hz`` (MPPI iterations per wall-clock second).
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
from aiflow.mppi.costs.residuals import (
    NORMS,
    ResidualCost,
    body_orientation,
    control,
    joint_position,
    joint_velocity,
)
from physics import ModelWorlds
from tasks._bounds import MAX_SAMPLES, MAX_TIME_S, MAX_WEIGHT, at_most, bounded
from tasks._trials import run_serial

NAME = "cartpole-swingup"
DESCRIPTION = "swing up and balance Newton's double cart-pole URDF (MPPI on loaded Newton worlds, residual cost)"
TIMINGS = ("controller_rate_hz",)
CART_TERMINAL, CART_SPEED = 5.0, 0.1


@dataclass
class Config:
    """Settings of the swing-up (``aiflow run cartpole-swingup key=value``)."""

    seed: int = 0
    trials: int = 10
    out: str | None = None
    num_samples: int = bounded(256, ge=4, le=MAX_SAMPLES)
    horizon: int = bounded(60, ge=2, le=400)
    dt: float = bounded(0.02, gt=0, le=0.2)
    substeps: int = bounded(1, ge=1, le=50)
    noise_sigma: float = bounded(10.0, gt=0, le=1000)
    #: the noise of the samples: i.i.d. per step ("gaussian") or Halton splines of ``num_knots`` knots over the
    #: horizon ("halton": held 1 of seed 0's starts 0-2 where "gaussian" held all three)
    sampler: str = bounded("gaussian", choices=("gaussian", "halton"))
    num_knots: int = bounded(8, ge=2, le=40)
    #: eta bounds of the temperature search as fractions of K: (eta_fraction K, 2 eta_fraction K)
    eta_fraction: float = bounded(0.02, gt=0, le=0.5)
    force_limit: float = bounded(100.0, gt=0, le=1000)
    upright_weight: float = bounded(10.0, ge=0, le=MAX_WEIGHT)
    upright_norm: str = bounded("smooth", choices=NORMS)
    #: running weight of the cart's distance from the centre (2 kept the cart off the rail's ends but held 3 of
    #: the 5 starts measured, as 0.5 did, other ones: docs/your-robot.md)
    cart_weight: float = bounded(0.5, ge=0, le=MAX_WEIGHT)
    cart_terminal_weight: float = bounded(CART_TERMINAL, ge=0, le=MAX_WEIGHT)
    cart_speed_weight: float = bounded(CART_SPEED, ge=0, le=MAX_WEIGHT)
    #: terminal weight of the cart's speed: a plan must end with the cart at rest, not drifting beyond the horizon
    #: (2 held the four starts of seeds 0 and 1 that 0 lost: docs/your-robot.md)
    cart_speed_terminal_weight: float = bounded(2.0, ge=0, le=MAX_WEIGHT)
    #: terminal weight of both poles' joint speeds (a plan must end at rest, not swinging through upright)
    speed_terminal_weight: float = bounded(0.5, ge=0, le=MAX_WEIGHT)
    duration: float = bounded(5.0, gt=0, le=MAX_TIME_S)
    hold: float = bounded(2.0, gt=0, le=MAX_TIME_S)
    tolerance: float = bounded(0.2, gt=0, le=math.pi)

    rules = (at_most("hold", "duration"), at_most("dt", "duration"))


def residuals(config: Config) -> list:
    """The cost's residuals and weights (module docstring)."""
    up = dict(weight=config.upright_weight, terminal_weight=5 * config.upright_weight, norm=config.upright_norm)
    return [
        body_orientation("pole1", **up),
        body_orientation("pole2", **up),
        joint_position("slider_to_cart", 0.0, weight=config.cart_weight, terminal_weight=config.cart_terminal_weight),
        joint_velocity(
            "slider_to_cart", weight=config.cart_speed_weight, terminal_weight=config.cart_speed_terminal_weight
        ),
        joint_velocity("cart_to_pole1", weight=0.01, terminal_weight=config.speed_terminal_weight),
        joint_velocity("pole1_to_pole2", weight=0.01, terminal_weight=config.speed_terminal_weight),
        control(weight=1e-5),
    ]


def make_controller(config: Config, seed: int) -> tuple[MPPI, ModelWorlds]:
    """MPPI over ``num_samples`` loaded worlds and the nominal world it controls."""
    planner = ModelWorlds(newton.examples.get_asset("cartpole.urdf"), config.num_samples, dt=config.dt,
                          substeps=config.substeps, actuators=["slider_to_cart"], collide=False)  # fmt: skip
    cost = ResidualCost(planner, residuals(config))
    k = config.num_samples
    limit, eta = config.force_limit, config.eta_fraction
    controller = MPPI(planner, cost, control_dim=1, num_samples=k, horizon=config.horizon,
                      noise_sigma=config.noise_sigma, sampler=config.sampler, num_knots=config.num_knots,
                      eta_bounds=(max(1.0, eta * k), max(1.0, 2 * eta * k)), adaptation="bisection",
                      u_min=-limit, u_max=limit, seed=seed)  # fmt: skip
    return controller, planner.clone()


def start_state(config: Config, index: int) -> torch.Tensor:
    """Trial ``index``'s hanging start ``q = (x, pi + a, b)`` (module docstring), seeded by ``(seed, index)``."""
    generator = torch.Generator().manual_seed(config.seed * 1000 + index)
    return torch.tensor([0.0, math.pi, 0.0]) + torch.tensor([0.5, 0.3, 0.3]) * (
        2 * torch.rand(3, generator=generator) - 1
    )


def upright(q: torch.Tensor, tolerance: float) -> bool:
    """Both poles' absolute angles ``q1``, ``q1 + q2`` within ``tolerance`` of upright."""
    angles = torch.stack([q[1], q[1] + q[2]])
    return bool((torch.atan2(angles.sin(), angles.cos()).abs() <= tolerance).all())


class Swingup:
    """One trial as a stepping loop from :func:`start_state` ``(config, index)`` (:func:`trial` and the live view
    step it): ``step()`` takes one control step, ``finished`` once both poles have held for ``hold`` s or the
    ``duration`` is up."""

    def __init__(self, config: Config, index: int):
        self.config, self.start = config, start_state(config, index)
        self.controller, self.real = make_controller(config, seed=config.seed * 1000 + index)
        self.real.reset(TensorDict({"q": self.start}, ()))
        self.steps, self.held, self.success_time, self.path = 0, 0, None, [self.start.clone()]

    @property
    def finished(self) -> bool:
        """Held (``success_time`` set) or out of time."""
        return self.success_time is not None or self.steps >= round(self.config.duration / self.config.dt)

    def step(self) -> bool:
        """One control step (none once finished); False once the trial has ended."""
        if self.finished:
            return False
        state, _ = self.real.step(self.controller.command(self.real.state.select("q", "qd")))
        self.steps += 1
        self.path.append(state["q"].clone())
        self.held = self.held + 1 if upright(state["q"], self.config.tolerance) else 0
        if self.held >= round(self.config.hold / self.config.dt):
            self.success_time = self.steps * self.config.dt
        return not self.finished


def trial(config: Config, index: int) -> dict:
    """One swing-up from a random hanging start (seeded by ``(seed, index)``); stops once it has held."""
    episode, clock = Swingup(config, index), time.perf_counter()
    while episode.step():
        pass
    return {"success_time": episode.success_time, "path": torch.stack(episode.path).numpy(),
            "rate": episode.steps / (time.perf_counter() - clock)}  # fmt: skip


def summarise(config: Config, records: list[dict]) -> dict:
    """The metrics of the module docstring (and the figures of trial 0, into ``out``)."""
    times = [r["success_time"] for r in records if r["success_time"] is not None]
    if config.out:
        figures(Path(config.out), records[0]["path"], config.dt)
    return {
        "success_rate": len(times) / len(records),
        "successes": len(times),
        "trials": len(records),
        "time_to_success_s": sum(times) / len(times) if times else None,
        "controller_rate_hz": sum(r["rate"] for r in records) / len(records),
    }


def run(config: Config) -> dict:
    """Every trial, then :func:`summarise`."""
    import sys

    return run_serial(sys.modules[__name__], config)


def figures(out: Path, path, dt: float) -> None:
    """``swingup.png`` (the poles' absolute angles) and ``swingup.gif`` (the cart-pole seen along its pivot)."""
    import numpy as np
    from matplotlib import animation
    from matplotlib.figure import Figure

    out.mkdir(parents=True, exist_ok=True)
    time_s = np.arange(len(path)) * dt
    wrap = lambda a: np.arctan2(np.sin(a), np.cos(a))  # noqa: E731
    fig = Figure(figsize=(6, 3))
    ax = fig.subplots()
    ax.plot(time_s, wrap(path[:, 1]), label="pole 1")
    ax.plot(time_s, wrap(path[:, 1] + path[:, 2]), label="pole 2")
    ax.set(xlabel="time [s]", ylabel="angle from upright [rad]")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "swingup.png", dpi=100)
    fig = Figure(figsize=(5, 3))
    ax = fig.subplots()
    ax.set(xlim=(-4, 4), ylim=(-2.2, 2.2), aspect="equal")
    ax.axhline(0.0, color="0.6", lw=1)
    (line,) = ax.plot([], [], "o-", lw=3)

    def update(i):
        x, a, b = path[i]
        elbow = (x - math.sin(a), math.cos(a))  # y = -sin(q1): the pole turns about +x
        tip = (elbow[0] - math.sin(a + b), elbow[1] + math.cos(a + b))
        line.set_data([x, elbow[0], tip[0]], [0.0, elbow[1], tip[1]])
        return [line]

    frames = range(0, len(path), max(1, len(path) // 60))
    animation.FuncAnimation(fig, update, frames=frames).save(out / "swingup.gif", writer=animation.PillowWriter(fps=12))
