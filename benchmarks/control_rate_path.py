"""The control-rate path of ``command`` on and off, timed call by call in one run: the captured MPPI iteration
(omni-push box A, K = 500; push-pull MPPI K = 500) and the captured push-pull M3P2I (2 x 250), T = 8, one rollout
thread, on this machine's CPU.

Per controller two copies run side by side, each in its own closed loop from the task's start (the fused rows of
:mod:`mppi_iteration`): one with :attr:`aiflow.mppi.MPPI.control_rate_path` (the default: once the captured graphs
ran, a call replays them without checking the controller's settings again while nothing was set on it), one
without (every call takes every check). The two copies compute the same commands to the bit
(``tests/mppi/test_control_rate_path.py``), so their loops stay identical. The two commands of a step are timed
in CPU time of the calling thread (``time.thread_time``) one after the other, in an order that alternates every
step, so that load from other processes falls on both alike.

Printed per controller: the median CPU time per command of each copy, the mean, and the median of the per-step
ratios "full checks / control-rate path". Engine versions and the load average at the start and at the end are
printed.

Usage: ``PYTHONPATH=. python benchmarks/control_rate_path.py [--steps 150] [--rounds 3]``.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mppi_iteration import FUSED_ROWS, side_by_side_arguments  # noqa: E402


def _command(row) -> float:
    began = time.thread_time()
    action = row.controller.command(row.real.state)
    elapsed = time.thread_time() - began
    row.real.step(action)
    return elapsed


def main() -> None:
    args = side_by_side_arguments(__doc__.splitlines()[0])
    print(f"\n{args.rounds} rounds x {args.steps} steps, T=8, one rollout thread, CPU ms per command")
    print("| controller | control-rate path (median / mean) | full checks (median / mean) | full / control-rate "
          "(per step, median) |")  # fmt: skip
    print("|---|---|---|---|")
    for name, build in FUSED_ROWS.items():
        rows = [build(), build()]
        rows[1].controller.control_rate_path = False
        times: list[list[float]] = [[], []]
        ratios: list[float] = []
        for _ in range(args.rounds):
            for row in rows:
                row.planner.set_threads(1)
                row.controller.reset()
                row.real.reset(row.start)
            for step in range(args.steps + 10):
                step_times = [0.0, 0.0]
                for index in (0, 1) if step % 2 else (1, 0):
                    step_times[index] = _command(rows[index])
                if step >= 10:
                    for index in range(2):
                        times[index].append(step_times[index])
                    ratios.append(step_times[1] / step_times[0])
        fast, full = ((1e3 * statistics.median(t), 1e3 * statistics.fmean(t)) for t in times)
        print(f"| {name} | {fast[0]:.3f} / {fast[1]:.3f} | {full[0]:.3f} / {full[1]:.3f} | "
              f"{statistics.median(ratios):.3f} |")  # fmt: skip
    print(f"\nload average at the end {os.getloadavg()}")


if __name__ == "__main__":
    main()
