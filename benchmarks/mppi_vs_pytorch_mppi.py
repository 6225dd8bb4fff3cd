"""aiflow MPPI vs pytorch_mppi on the motion-planning point robot: ms per control iteration, in one run.

Two comparisons at K in {500, 5000} and T in {8, 20}, all on one CPU thread (``torch.set_num_threads(1)``;
Warp
CPU kernels are single-threaded):

* **end to end**: aiflow with the batched Warp point-robot simulator as its model (contacts, randomised
worlds)
  against pytorch_mppi with the same robot equations as torch dynamics (no contacts); both use the same cost.
* **core**: both controllers given the very same torch dynamics callable and running cost, so the difference
is
  the MPPI machinery alone (sampling, weighting, bookkeeping).

Usage: ``python benchmarks/mppi_vs_pytorch_mppi.py [--iterations N] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict

from aiflow.mppi import MPPI
from tasks.motion_planning import Config, motion_cost, random_world, state_cost_callable, torch_point_robot


def _time(steps: dict, iterations: int) -> dict[str, float]:
    """Median ms per call of each callable in ``steps``, interleaved call by call (so load from other
    processes
    hits all of them alike), after two warm-up calls each."""
    for step in steps.values():
        step()
        step()
    samples: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(iterations):
        for name, step in steps.items():
            began = time.perf_counter()
            step()
            samples[name].append(1e3 * (time.perf_counter() - began))
    return {name: statistics.median(values) for name, values in samples.items()}


def _pytorch_mppi(samples, horizon, cost, config):
    import pytorch_mppi

    return pytorch_mppi.MPPI(
        torch_point_robot(config.dt),
        state_cost_callable(cost),
        nx=4,
        noise_sigma=torch.eye(2),
        num_samples=samples,
        horizon=horizon,
        lambda_=config.beta,
        u_min=torch.full((2,), -1.5),
        u_max=torch.full((2,), 1.5),
    )


def main() -> None:
    from physics.point_robot import DEFAULT_RANDOMISATION, PointRobot

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = Config()
    start, goal, circles = random_world(torch.Generator().manual_seed(0), config.robot_radius)
    cost = motion_cost(goal, circles, config)
    state_td = TensorDict({"robot_pos": start, "robot_vel": torch.zeros(2)}, batch_size=())
    state_x = torch.cat([start, torch.zeros(2)])
    rows = []
    for samples in (500, 5000):
        for horizon in (8, 20):
            sim = PointRobot(samples, circles=circles, dt=config.dt, randomisation=DEFAULT_RANDOMISATION)
            common = dict(
                control_dim=2,
                num_samples=samples,
                horizon=horizon,
                noise_sigma=1.0,
                beta=config.beta,
                u_min=-1.5,
                u_max=1.5,
                record=False,
                seed=0,
            )
            warp_mppi = MPPI(sim, cost, **common)
            torch_mppi = MPPI(torch_point_robot(config.dt), state_cost_callable(cost), **common)
            baseline = _pytorch_mppi(samples, horizon, cost, config)
            rollout_sim = PointRobot(
                samples, circles=circles, dt=config.dt, randomisation=DEFAULT_RANDOMISATION
            )
            rollout_sim.reset(state_td)
            controls = torch.zeros(samples, horizon, 2)
            with torch.no_grad():
                times = _time(
                    {
                        "aiflow": lambda m=warp_mppi: m.command(state_td),
                        "core": lambda m=torch_mppi: m.command(state_x),
                        "baseline": lambda m=baseline: m.command(state_x),
                        "rollout": lambda s=rollout_sim, c=controls: s.rollout(c),
                    },
                    args.iterations,
                )
            aiflow_ms, core_ms, baseline_ms, rollout_ms = (
                times["aiflow"],
                times["core"],
                times["baseline"],
                times["rollout"],
            )
            rows.append(
                {
                    "K": samples,
                    "T": horizon,
                    "aiflow_warp_ms": aiflow_ms,
                    "warp_rollout_ms": rollout_ms,
                    "aiflow_torch_core_ms": core_ms,
                    "pytorch_mppi_ms": baseline_ms,
                    "end_to_end_speedup": baseline_ms / aiflow_ms,
                    "core_speedup": baseline_ms / core_ms,
                }
            )
    header = (
        "K",
        "T",
        "aiflow+Warp ms",
        "(Warp rollout)",
        "aiflow core ms",
        "pytorch_mppi ms",
        "speed-up e2e",
        "speed-up core",
    )
    print(" | ".join(f"{h:>14}" for h in header))
    for r in rows:
        values = (
            r["K"],
            r["T"],
            r["aiflow_warp_ms"],
            r["warp_rollout_ms"],
            r["aiflow_torch_core_ms"],
            r["pytorch_mppi_ms"],
            r["end_to_end_speedup"],
            r["core_speedup"],
        )
        print(" | ".join(f"{v:>14.2f}" if isinstance(v, float) else f"{v:>14}" for v in values))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(rows, handle, indent=2)


if __name__ == "__main__":
    main()
