"""pytorch_mppi's pendulum example (``tests/pendulum.py`` of UM-ARM-Lab/pytorch_mppi) with pytorch_mppi and with
:mod:`aiflow.compat.pytorch_mppi`, the same script with the other module in place of ``pytorch_mppi.mppi``.

The example, as written there: Pendulum-v1 from the downward start ``[pi, 1]``, K = 100 samples, T = 15 steps,
``noise_sigma = 10`` (a variance), ``lambda_ = 1``, bounds ``[-2, 2]``, float64, ``run_mppi`` for 1000 steps.
gym is not a dependency here: :class:`PendulumEnv` steps Gym's Pendulum-v1 equations (g = 10, m = l = 1,
dt = 0.05, |u| <= 2, |thdot| <= 8) and rewards ``-(angle(th)^2 + 0.1 thdot^2 + 0.001 u^2)`` of the state
before the step, as Gym does. For each seed (``torch.manual_seed(seed)`` before the controller is built) both
libraries run the episode; the table gives the total cost (the negated total reward), the share of the last 100
steps with ``|angle(th)| < 0.1`` (upright), the CPU time per ``command`` (thread time, median over the
episode) and, per seed, the largest difference between the two commands at the same step.

Usage: ``PYTHONPATH=. python benchmarks/pendulum_compat.py [--seeds 10] [--steps 1000] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np
import torch

TIMESTEPS = 15  # T
N_SAMPLES = 100  # K
ACTION_LOW, ACTION_HIGH = -2.0, 2.0


def angle_normalize(x):
    """The angle in ``[-pi, pi)``."""
    return ((x + math.pi) % (2 * math.pi)) - math.pi


def dynamics(state, perturbed_action):
    """The example's model: Pendulum-v1's equations on ``(K, 2)`` states ``[th, thdot]``."""
    th, thdot = state[:, 0].view(-1, 1), state[:, 1].view(-1, 1)
    g, m, length, dt = 10, 1, 1, 0.05
    u = torch.clamp(perturbed_action, -2, 2)
    newthdot = thdot + (3 * g / (2 * length) * torch.sin(th) + 3.0 / (m * length**2) * u) * dt
    newthdot = torch.clamp(newthdot, -8, 8)
    return torch.cat((th + newthdot * dt, newthdot), dim=1)


def running_cost(state, action):
    """The example's cost ``angle(th)^2 + 0.1 thdot^2`` ``(K,)``."""
    return angle_normalize(state[:, 0]) ** 2 + 0.1 * state[:, 1] ** 2


class PendulumEnv:
    """Gym's Pendulum-v1 step and reward (module docstring), with the attributes ``run_mppi`` reads."""

    max_speed, max_torque, dt, g, m, length = 8.0, 2.0, 0.05, 10.0, 1.0, 1.0

    def __init__(self, state=(math.pi, 1.0)):
        self.state = np.array(state, dtype=np.float64)
        self.history: list[tuple[float, float, float]] = []

    @property
    def unwrapped(self) -> PendulumEnv:
        return self

    def step(self, action):
        th, thdot = self.state
        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -self.max_torque, self.max_torque))
        cost = angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
        newthdot = thdot + (3 * self.g / (2 * self.length) * np.sin(th) + 3.0 / (self.m * self.length**2) * u) * self.dt
        newthdot = float(np.clip(newthdot, -self.max_speed, self.max_speed))
        self.state = np.array([th + newthdot * self.dt, newthdot])
        self.history.append((th, thdot, u))
        observation = np.array([np.cos(self.state[0]), np.sin(self.state[0]), newthdot])
        return observation, -cost, False, False, {}

    def render(self) -> None:
        """No window here."""


class TimedCommands:
    """Wraps a controller so that every ``command`` is timed in CPU time of the calling thread (robust to other
    processes on a shared machine); the rest passes through."""

    def __init__(self, controller):
        self.controller, self.seconds = controller, []

    def command(self, state):
        start = time.thread_time()
        action = self.controller.command(state)
        self.seconds.append(time.thread_time() - start)
        return action

    def __getattr__(self, name):
        return getattr(self.controller, name)


def pendulum_example(mppi, seed: int, steps: int = 1000) -> dict:
    """The example's calls with ``mppi`` (``pytorch_mppi.mppi`` or ``aiflow.compat.pytorch_mppi``) from
    ``torch.manual_seed(seed)``; returns the total reward, the commands ``(steps,)``, the upright share of the last
    100 steps and the command times."""
    torch.manual_seed(seed)
    d, dtype = "cpu", torch.double
    noise_sigma = torch.tensor(10, device=d, dtype=dtype)
    lambda_ = 1.0
    env = PendulumEnv()
    nx = 2
    mppi_gym = mppi.MPPI(dynamics, running_cost, nx, noise_sigma, num_samples=N_SAMPLES, horizon=TIMESTEPS,
                         lambda_=lambda_, u_min=torch.tensor(ACTION_LOW, device=d),
                         u_max=torch.tensor(ACTION_HIGH, device=d), device=d)  # fmt: skip
    timed = TimedCommands(mppi_gym)
    total_reward, _ = mppi.run_mppi(timed, env, lambda data: None, iter=steps, render=False)
    angles = np.array([angle_normalize(th) for th, _, _ in env.history[-100:]])
    return {
        "total_reward": float(total_reward),
        "actions": np.array([u for _, _, u in env.history]),
        "upright": float(np.mean(np.abs(angles) < 0.1)),
        "ms_per_command": 1e3 * statistics.median(timed.seconds),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    import pytorch_mppi
    from pytorch_mppi import mppi as reference

    from aiflow.compat import pytorch_mppi as compat

    rows = {"pytorch_mppi": [], "aiflow.compat": []}
    differences = []
    for seed in range(args.seeds):
        results = {name: pendulum_example(module, seed, args.steps)
                   for name, module in (("pytorch_mppi", reference), ("aiflow.compat", compat))}  # fmt: skip
        for name, result in results.items():
            rows[name].append(result)
        gap = np.abs(results["pytorch_mppi"]["actions"] - results["aiflow.compat"]["actions"])
        differences.append(float(gap.max()))
        first = int(np.argmax(gap > 1e-6)) if bool((gap > 1e-6).any()) else None
        print(f"seed {seed}: total cost {-results['pytorch_mppi']['total_reward']:.1f} vs "
              f"{-results['aiflow.compat']['total_reward']:.1f}, max |du| {differences[-1]:.2e}, "
              f"first step with |du| > 1e-6: {first}")  # fmt: skip
    version = getattr(pytorch_mppi, "__version__", None)
    if version is None:
        from importlib.metadata import version as package_version

        version = package_version("pytorch_mppi")
    print(f"\npendulum example, {args.seeds} seeds x {args.steps} steps, torch {torch.__version__}, "
          f"pytorch_mppi {version}, 1 CPU thread\n")  # fmt: skip
    print("| controller | total cost (mean +- std over seeds) | upright share of the last 100 steps | "
          "CPU ms per command (median of seed medians) |")  # fmt: skip
    print("|---|---|---|---|")
    summary = {}
    for name, results in rows.items():
        costs = [-r["total_reward"] for r in results]
        upright = [r["upright"] for r in results]
        ms = statistics.median(r["ms_per_command"] for r in results)
        spread = statistics.stdev(costs) if len(costs) > 1 else 0.0
        print(f"| {name} | {statistics.mean(costs):.1f} +- {spread:.1f} | {statistics.mean(upright):.2f} | {ms:.2f} |")
        summary[name] = {"total_costs": costs, "upright": upright, "ms_per_command": ms}
    print(f"\nlargest |u_pytorch_mppi - u_aiflow| at the same step, per seed: {max(differences):.2e} (max)")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"summary": summary, "max_command_difference": differences, "torch": torch.__version__,
                       "pytorch_mppi": version, "steps": args.steps}, handle, indent=2)  # fmt: skip


if __name__ == "__main__":
    main()
