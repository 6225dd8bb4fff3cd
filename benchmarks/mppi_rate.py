"""Control rate of ``omni-push`` (box, pose A) at K = 500, T = 8 on one CPU core, and the rollout's share.

Runs the closed loop (MPPI on the batched Warp planar-push worlds, nominal real world stepped with each input)
for a number of control steps after a warm-up and reports the median iteration time, the control rate and the
fraction of the iteration spent inside the simulator's fused rollout (kernel launch) versus the rest: the MPPI
machinery (sampling, temperature, weights) and the push cost (one fused Warp launch for the five terms).

Usage: ``python benchmarks/mppi_rate.py [--samples 500] [--horizon 8] [--steps 200]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from tasks import omni_push
from tasks._push import initial_state, make_controller


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = omni_push.Config(trials=1, num_samples=args.samples, horizon=args.horizon)
    case = omni_push.cases()["box_A"]
    planner, real = omni_push.simulators(case, 1, config)
    controller = make_controller(
        case,
        planner,
        1,
        args.samples,
        args.horizon,
        config.noise_sigma,
        (config.eta_min_fraction, config.eta_max_fraction),
        0,
        "cpu",
    )
    controller.record = False
    rollout_times: list[float] = []
    inner_rollout = planner.rollout

    def timed_rollout(controls):
        began = time.perf_counter()
        out = inner_rollout(controls)
        rollout_times.append(time.perf_counter() - began)
        return out

    planner.rollout = timed_rollout
    real.reset(initial_state(case, 1, 0.0, torch.Generator())[0])
    iteration_times = []
    for step in range(args.steps + 10):
        state = real.state
        began = time.perf_counter()
        action = controller.command(state)
        elapsed = time.perf_counter() - began
        real.step(action)
        if step >= 10:
            iteration_times.append(elapsed)
    rollout = statistics.median(rollout_times[10:])
    iteration = statistics.median(iteration_times)
    print(f"omni-push box_A, K={args.samples}, T={args.horizon}, one CPU thread, {args.steps} control steps")
    print(f"{'median iteration':>22}: {1e3 * iteration:.3f} ms  ->  {1 / iteration:.0f} Hz")
    share = 100 * rollout / iteration
    print(f"{'median Warp rollout':>22}: {1e3 * rollout:.3f} ms  ({share:.0f} % of the iteration)")
    print(f"{'MPPI + cost':>22}: {1e3 * (iteration - rollout):.3f} ms")


if __name__ == "__main__":
    main()
