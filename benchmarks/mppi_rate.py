"""Control rate of ``omni-push`` (box, pose A) at K = 500, T = 8 on one CPU core, and where the iteration goes.

Runs the closed loop (MPPI on the batched Warp planar-push worlds, nominal real world stepped with each input)
for a number of control steps after a warm-up and reports the median iteration time, the control rate and the
fraction of the iteration spent inside the simulator's fused rollout (reset excluded) versus the MPPI machinery
and the cost in torch. With ``--phases`` the noise sampler (``sampler.forward``), the push cost
(``model.cost.forward``) and the temperature adaptation (``adapt_temperature_bisection``) are timed too; "rest" is
the median iteration minus the medians of the phases (sample bookkeeping, reset, importance weights, weighted
mean, warm start, Python and TensorDict overhead).

With ``--fused`` the controller runs stages 3 and 4 (temperature search, weights, weighted plan, best sample) as
one Warp launch (``MPPI(fused=True)``, :mod:`aiflow.mppi.weighting`), timed as the "fused update" phase; with
``--compare`` the torch stages and the fused update are run in interleaved rounds and a table of both is
printed.

With ``--threads 1,2`` the closed loop is run once per thread count (the K planning worlds split over that many
threads, :meth:`physics.simulator.WarpSimulator.set_threads`, chunk sizes balanced from the measured times; torch
stays on one thread), interleaved over ``--repeats`` rounds in one process, and a scaling table of the iteration
and of the rollout alone is printed, with a projection (said as one) for 16 cores: the serial part and the
splitting overhead measured at the largest count, plus the one-thread rollout divided by 16.

Both the wall-clock median and the median CPU time of the working thread (``time.thread_time``, which other
processes on a shared machine do not inflate) are printed.

Usage: ``python benchmarks/mppi_rate.py [--samples 500] [--horizon 8] [--steps 200] [--phases] [--fused]
[--compare] [--threads 1,2]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import NamedTuple

import torch

import aiflow.mppi.mppi as mppi_module
import aiflow.mppi.stages as stages_module
from tasks import omni_push
from tasks._push import initial_state, make_controller


def _timed(function, times: list[float]):
    def wrapper(*args, **kwargs):
        began = time.perf_counter()
        out = function(*args, **kwargs)
        times.append(time.perf_counter() - began)
        return out

    return wrapper


class LoopTimes(NamedTuple):
    wall: float  # median seconds per iteration
    cpu: float  # median CPU seconds of the working thread per iteration
    chunk_sizes: tuple[int, ...]  # worlds per rollout thread at the end


def closed_loop(args, threads: int, phases: dict[str, list[float]] | None = None, fused: bool = False) -> LoopTimes:
    """Median wall and CPU seconds per MPPI iteration of the omni-push box_A closed loop with ``threads`` rollout
    threads (``fused``: the one-launch update), and the final chunk sizes."""
    config = omni_push.Config(trials=1, num_samples=args.samples, horizon=args.horizon, rollout_threads=threads)
    case = omni_push.cases()["box_A"]
    planner, real = omni_push.simulators(case, 1, config)
    controller = make_controller(
        case, planner, 1, args.samples, args.horizon, config.noise_sigma,
        (config.eta_min_fraction, config.eta_max_fraction), 0, "cpu", fused=fused,
    )  # fmt: skip
    controller.record = False
    if phases is not None:
        planner.rollout = _timed(planner.rollout, phases["rollout"])
        if "sampler" in phases:
            sampler, cost = controller.sampler, controller.model.cost
            sampler.forward = _timed(sampler.forward, phases["sampler"])
            cost.forward = _timed(cost.forward, phases["cost"])
            if fused:
                mppi_module.fused_update = _timed(mppi_module.fused_update, phases["fused update"])
            else:
                stages_module.adapt_temperature_bisection = _timed(
                    stages_module.adapt_temperature_bisection, phases["temperature"]
                )
    real.reset(initial_state(case, 1, 0.0, torch.Generator())[0])
    iteration_times, cpu_times = [], []
    for step in range(args.steps + 10):
        state = real.state
        began, began_cpu = time.perf_counter(), time.thread_time()
        action = controller.command(state)
        elapsed, elapsed_cpu = time.perf_counter() - began, time.thread_time() - began_cpu
        real.step(action)
        if step >= 10:
            iteration_times.append(elapsed)
            cpu_times.append(elapsed_cpu)
    return LoopTimes(statistics.median(iteration_times), statistics.median(cpu_times), planner.chunk_sizes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--phases", action="store_true", help="also time the sampler, the cost and the temperature")
    parser.add_argument("--threads", default=None, help="comma-separated rollout thread counts for a scaling table")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds of the scaling table")
    parser.add_argument("--fused", action="store_true", help="the one-launch update (MPPI(fused=True))")
    parser.add_argument("--compare", action="store_true", help="torch stages vs fused update, interleaved rounds")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.compare:
        rows = {"torch stages": False, "fused update": True}
        wall: dict[str, list[float]] = {name: [] for name in rows}
        cpu: dict[str, list[float]] = {name: [] for name in rows}
        for _ in range(args.repeats):
            for name, fused in rows.items():
                loop = closed_loop(args, 1, fused=fused)
                wall[name].append(loop.wall)
                cpu[name].append(loop.cpu)
        base = statistics.median(cpu["torch stages"])
        print(f"omni-push box_A, K={args.samples}, T={args.horizon}, one CPU thread, {args.steps} steps x "
              f"{args.repeats} rounds (median of the rounds' medians, range)")  # fmt: skip
        print("| update | CPU ms per iteration | Hz (CPU) | wall ms | speed-up (CPU) |")
        print("|---|---|---|---|---|")
        for name in rows:
            median = statistics.median(cpu[name])
            spread = f"{1e3 * min(cpu[name]):.3f}-{1e3 * max(cpu[name]):.3f}"
            print(f"| {name} | {1e3 * median:.3f} ({spread}) | {1 / median:.0f} | "
                  f"{1e3 * statistics.median(wall[name]):.3f} | {base / median:.2f}x |")  # fmt: skip
        return
    if args.threads:
        counts = [int(n) for n in args.threads.split(",")]
        times: dict[int, list[float]] = {n: [] for n in counts}
        rollouts: dict[int, list[float]] = {n: [] for n in counts}
        sizes: dict[int, tuple[int, ...]] = {}
        for _ in range(args.repeats):
            for n in counts:
                phases = {"rollout": []}
                loop = closed_loop(args, n, phases, fused=args.fused)
                times[n].append(loop.wall)
                rollouts[n].append(statistics.median(phases["rollout"][10:]))
                sizes[n] = loop.chunk_sizes  # at the end of the last round
        base, base_rollout = statistics.median(times[counts[0]]), statistics.median(rollouts[counts[0]])
        update = "fused update" if args.fused else "torch stages"
        print(f"omni-push box_A, K={args.samples}, T={args.horizon}, {update}, {args.steps} steps x {args.repeats} "
              "rounds (medians of the rounds' medians, range)")  # fmt: skip
        print("| rollout threads | ms per iteration | Hz | speed-up | rollout ms | rollout speed-up | chunk sizes |")
        print("|---|---|---|---|---|---|---|")
        for n in counts:
            median, rollout = statistics.median(times[n]), statistics.median(rollouts[n])
            spread = f"{1e3 * min(times[n]):.3f}-{1e3 * max(times[n]):.3f}"
            print(f"| {n} | {1e3 * median:.3f} ({spread}) | {1 / median:.0f} | {base / median:.2f}x | "
                  f"{1e3 * rollout:.3f} | {base_rollout / rollout:.2f}x | {sizes[n]} |")  # fmt: skip
        if counts[0] == 1 and len(counts) > 1:
            # Amdahl, said as a projection: the serial part as measured with n threads (it includes reading the
            # other cores' results), the one-thread rollout divided by the cores, the splitting overhead measured at
            # n threads (more threads wake in a tree: a lower bound)
            n = counts[-1]
            rollout_n = statistics.median(rollouts[n])
            serial, overhead = statistics.median(times[n]) - rollout_n, rollout_n - base_rollout / n
            projected = serial + base_rollout / 16 + overhead
            print(f"projection for 16 cores (not a measurement): serial {1e3 * serial:.3f} ms + rollout "
                  f"{1e3 * base_rollout:.3f} / 16 + split overhead {1e3 * overhead:.3f} ms (both at {n} threads) = "
                  f"{1e3 * projected:.3f} ms, {1 / projected:.0f} Hz")  # fmt: skip
        return
    phases: dict[str, list[float]] = {"rollout": []}
    if args.phases:
        phases.update({"sampler": [], "cost": [], "fused update" if args.fused else "temperature": []})
    loop = closed_loop(args, 1, phases, fused=args.fused)
    iteration = loop.wall
    medians = {name: statistics.median(times[10:]) if len(times) > 10 else 0.0 for name, times in phases.items()}
    rollout = medians["rollout"]
    update = "fused update" if args.fused else "torch stages"
    print(f"omni-push box_A, K={args.samples}, T={args.horizon}, one CPU thread, {update}, {args.steps} control steps")
    print(f"{'median iteration':>22}: {1e3 * iteration:.3f} ms  ->  {1 / iteration:.0f} Hz")
    cpu = loop.cpu  # the working thread's CPU time: robust to other processes on a shared machine
    print(f"{'median CPU time':>22}: {1e3 * cpu:.3f} ms  ->  {1 / cpu:.0f} Hz")
    share = 100 * rollout / iteration
    print(f"{'median Warp rollout':>22}: {1e3 * rollout:.3f} ms  ({share:.0f} % of the iteration)")
    print(f"{'MPPI + cost':>22}: {1e3 * (iteration - rollout):.3f} ms")
    if args.phases:
        for name in [name for name in phases if name != "rollout"]:
            print(f"{'median ' + name:>22}: {1e3 * medians[name]:.3f} ms")
        print(f"{'rest':>22}: {1e3 * (iteration - sum(medians.values())):.3f} ms")


if __name__ == "__main__":
    main()
