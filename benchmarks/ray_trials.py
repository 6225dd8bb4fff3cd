"""Trials on Ray workers: one task's trials with 1 and then 2 worker processes (``aiflow run --workers``), each on
a fresh local Ray, in one run; prints the wall times, the speed-up and whether the metrics are identical (timings
aside), and exits 1 when they are not. The default is motion-planning's own config (with its pytorch_mppi
baseline, about 4-10 s a trial).

Usage: ``python benchmarks/ray_trials.py [--task motion-planning] [--trials 20] [--workers 1,2] [--serial]
[key=value ...]`` (the overrides of the task's config). The wall time of each run is what a user waits for: Ray's
start, the workers' imports and Warp module loads, the trials, the summary and Ray's shutdown. ``--serial`` adds
the in-process run (no Ray) for reference. The load average is printed before and after: on a shared machine the
speed-up is depressed by the other processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

import tasks
from tasks import _trials, _workers
from tasks.cli import build_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="motion-planning")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    parser.add_argument("--serial", action="store_true", help="also run the trials in this process, without Ray")
    parser.add_argument("overrides", nargs="*", help="key=value overrides of the task's Config")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    module = tasks.get(args.task)
    with tempfile.TemporaryDirectory() as folder:
        config = build_config(module, args.seed, args.trials, Path(folder), args.overrides)
    config = dataclasses.replace(config, out=None) if hasattr(config, "out") else config  # no figures
    counts = [int(item) for item in args.workers.split(",")]
    timings = _trials.timing_keys(module)
    print(f"{args.task}: {_trials.trial_count(module, config)} trials, overrides {args.overrides or 'none'}")
    print(f"load average before: {' '.join(f'{value:.2f}' for value in os.getloadavg())} ({os.cpu_count()} CPUs)")
    rows, reference = [], None
    if args.serial:
        began = time.perf_counter()
        metrics = _trials.run_serial(module, config)
        rows.append(("serial", time.perf_counter() - began, None))
        reference = _trials.without_timings(metrics, timings)
    identical = True
    for count in counts:
        began = time.perf_counter()
        metrics, used = _workers.run(module, config, _workers.Workers(count))
        wall = time.perf_counter() - began
        rows.append((f"{count} worker{'s' * (count != 1)}", wall, used))
        compared = _trials.without_timings(metrics, timings)
        if reference is None:
            reference = compared
        identical &= compared == reference
    print(f"load average after:  {' '.join(f'{value:.2f}' for value in os.getloadavg())}")
    base = next(wall for name, wall, used in rows if used is not None)
    base_trials = next(used["trials_s"] for name, wall, used in rows if used is not None)
    print(
        f"\n{'run':<10}  {'wall (s)':>8}  {'speed-up':>8}  {'Ray start (s)':>13}  {'trials (s)':>10}  {'speed-up':>8}"
        "  busy per worker (s)"
    )
    for name, wall, used in rows:
        if used is None:
            print(f"{name:<10}  {wall:>8.1f}")
            continue
        busy = ", ".join(f"{entry['busy_s']:.1f}" for entry in used["per_worker"].values())
        print(
            f"{name:<10}  {wall:>8.1f}  {base / wall:>7.2f}x  {used['start_s']:>13.1f}  {used['trials_s']:>10.1f}"
            f"  {base_trials / used['trials_s']:>7.2f}x  {busy}"
        )
    print("speed-up: against the first Ray run; trials (s): from the first trial submitted to the last record back")
    print(f"\nmetrics identical across the runs (timings {list(timings)} aside): {identical}")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
