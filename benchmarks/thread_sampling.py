"""Two rollout threads with and without their own sampling, timed call by call in one run: the captured MPPI
iteration (omni-push box A, K = 500) and the captured push-pull M3P2I (2 x 250), T = 8, on this machine's CPU.

Per controller three copies run side by side, each in its own closed loop from the task's start (the rows of
:mod:`mppi_iteration`, fused and captured): one on one rollout thread, two on two rollout threads, one of them with
:attr:`aiflow.mppi.captured_iteration.CapturedIteration.sample_on_threads` (each thread samples the inputs of its
own chunk of worlds before rolling them out, the default) and one without (the sampling as a graph on the calling
thread first). The three commands of a step are timed in wall-clock time one after the other, in an order that
rotates every step, so that load from other processes falls on all three alike; the copies compute the same
commands to the bit (``tests/mppi/test_fused_step_costs.py``), so their loops stay identical.

Printed per controller: the median wall time per command of each copy, the speed-up of each two-thread copy over
the one-thread copy (ratio of medians) and the median of the per-step ratios "sampling on the calling thread /
on the rollout threads". The load average at the start and at the end is printed.

Usage: ``PYTHONPATH=. python benchmarks/thread_sampling.py [--steps 150] [--rounds 3]``.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mppi_iteration import FUSED_ROWS, side_by_side_arguments  # noqa: E402

from aiflow.mppi.captured_iteration import CapturedIteration  # noqa: E402


def _copies(build) -> list:
    """Three rows from ``build()``: one rollout thread, two threads sampling on the threads, two threads sampling
    on the calling thread."""
    rows = [build() for _ in range(3)]
    for row, threads in zip(rows, (1, 2, 2), strict=True):
        row.planner.set_threads(threads)
        row.controller.capture = True
    return rows


def _command(row, sample_on_threads: bool):
    previous = CapturedIteration.sample_on_threads
    CapturedIteration.sample_on_threads = sample_on_threads
    try:
        began = time.perf_counter()
        action = row.controller.command(row.real.state)
        elapsed = time.perf_counter() - began
    finally:
        CapturedIteration.sample_on_threads = previous
    row.real.step(action)
    return elapsed


def main() -> None:
    args = side_by_side_arguments(__doc__.splitlines()[0])
    builders = {name: FUSED_ROWS[name] for name in ("omni-push MPPI K=500", "push-pull M3P2I 2x250")}
    print(f"\n{args.rounds} rounds x {args.steps} steps, T=8, wall-clock ms per command (median)")
    print(
        "| controller | 1 thread | 2 threads, own sampling | 2 threads, sampling on the caller | speed-up, own "
        "sampling | speed-up, sampling on the caller | caller / own (per step) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, build in builders.items():
        rows = _copies(build)
        flags = (True, True, False)
        times: list[list[float]] = [[], [], []]
        ratios: list[float] = []
        for _ in range(args.rounds):
            for row in rows:
                row.controller.reset()
                row.real.reset(row.start)
            for step in range(args.steps + 10):
                order = [(step + shift) % 3 for shift in range(3)]
                step_times = [0.0, 0.0, 0.0]
                for index in order:
                    step_times[index] = _command(rows[index], flags[index])
                if step >= 10:
                    for index in range(3):
                        times[index].append(step_times[index])
                    ratios.append(step_times[2] / step_times[1])
        one, own, caller = (1e3 * statistics.median(values) for values in times)
        print(
            f"| {name} | {one:.3f} | {own:.3f} | {caller:.3f} | {one / own:.2f}x | {one / caller:.2f}x | "
            f"{statistics.median(ratios):.3f} |"
        )
    print(f"\nload average at the end {os.getloadavg()}")


if __name__ == "__main__":
    main()
