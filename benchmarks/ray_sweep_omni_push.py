"""A CMA-ES sweep of omni-push's weights (box, pose A) with every candidate evaluated on Ray workers: from the
deliberately poor weights of ``autotune_omni_push.py``, :func:`~aiflow.learn.autotune.tune_cmaes` asks each
generation's candidates and :func:`~aiflow.learn.autotune.ray_objective` runs them as Ray tasks (one candidate, its
``--episodes`` episodes, per task). Prints the objective of the poor weights and of the best candidate per
generation, then the success rate and time of the poor and the tuned weights on held-out episodes (seed 100).

Usage: ``python benchmarks/ray_sweep_omni_push.py [--workers 2] [--cluster ADDRESS] [--generations 4]
[--population 6] [--storage URL | --storage journal:FILE] [--study NAME]``. ``--storage`` keeps the study: an
RDB URL (``sqlite:///sweep.db`` on one machine, ``postgresql://user:password@host/db`` shared by several) or an
Optuna journal file (``journal:sweep.log``, one machine or a shared disk); several sweep processes given the same
storage and ``--study`` share one study, with :func:`tune_cmaes`'s cold-start safety.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autotune_omni_push import BOUNDS, POOR, evaluate  # noqa: E402

from aiflow.learn.autotune import Parameter, ray_objective, tune_cmaes  # noqa: E402
from tasks import _workers, omni_push  # noqa: E402


def storage_of(text: str | None):
    """``--storage``: ``None``, ``journal:FILE`` (an Optuna journal file) or an RDB URL (passed on as it is)."""
    if text is None or not text.startswith("journal:"):
        return text
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    return JournalStorage(JournalFileBackend(text.removeprefix("journal:")))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cluster", default=None, help="join the Ray cluster at ADDRESS instead of a local Ray")
    parser.add_argument("--generations", type=int, default=4)
    parser.add_argument("--population", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per candidate per generation")
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--max-time", type=float, default=12.0)
    parser.add_argument("--eval-episodes", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--storage", default=None)
    parser.add_argument("--study", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    import ray

    workers = _workers.Workers(args.workers, args.cluster)
    print(f"omni-push box_A sweep on {workers.describe()}; load average {os.getloadavg()[0]:.2f}")
    _workers.connect(workers)
    try:
        score = functools.partial(
            omni_push.candidate_score,
            episodes=args.episodes,
            num_samples=args.samples,
            max_time_s=args.max_time,
            seed=args.seed,
        )
        parameters = [Parameter(name, POOR[name], *BOUNDS[name]) for name in omni_push.TUNED]
        on_workers, values = ray_objective(score), []

        def objective(theta: torch.Tensor) -> torch.Tensor:
            values.append(on_workers(theta))  # the first call is the poor weights' (the study's initial point)
            return values[-1]

        began = time.perf_counter()
        result = tune_cmaes(
            objective,
            parameters,
            generations=args.generations,
            population=args.population,
            seed=args.seed,
            storage=storage_of(args.storage),
            study_name=args.study,
        )
        wall = time.perf_counter() - began
    finally:
        ray.shutdown()
    print(
        f"CMA-ES {args.generations} generations x {args.population} candidates x {args.episodes} episodes "
        f"(K={args.samples}, limit {args.max_time} s): {result.evaluations} evaluations in {wall:.1f} s"
    )
    if values and len(values[0]) == 1:  # this process created the study: it evaluated the initial point
        print(f"objective of the poor weights (initial point): {float(values[0][0]):.2f}")
    print(f"best objective per generation: {[round(value, 2) for value in result.history]}")
    print(f"best objective: {result.best_value:.2f}")
    held_out = dict(episodes=args.eval_episodes, num_samples=args.samples, max_time_s=args.max_time, seed=100)
    for name, params in (("poor", POOR), ("tuned", result.best)):
        metrics = evaluate(params, **held_out)
        shown = ", ".join(f"{key}={value:.3g}" for key, value in params.items())
        print(
            f"{name:>5}: success {metrics['success_rate']:.2f}, time {metrics['time_s']:.2f} s, "
            f"final position error {metrics['final_pos_error']:.3f} m over {args.eval_episodes} held-out episodes"
            f" | {shown}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
