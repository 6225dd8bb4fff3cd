"""Trials on Ray worker processes (not a task): ``aiflow run TASK --workers W`` and ``--cluster ADDRESS``.

A task that follows the trial protocol (``tasks._trials``) has each trial run as one Ray task
(``trial(config, index)`` on a worker process) and the records summarised here, in trial order, by the same
``summarise(config, records)`` as the serial run: since a trial's randomness comes from ``(seed, index)`` only, the
metrics are identical to the serial run's (timings aside). Ray does the scheduling and the retries: a worker
process that dies (killed, out of memory, its machine lost) has its unfinished trial rerun on another, up to
:data:`RETRIES` times; each trial's record is taken once, from the object its task returned, so none is lost or
counted twice. A trial that raises is not retried (it would raise again): the run stops with
:class:`RunFailed` naming the trial, and the runner writes no ``metrics.json``.

Without ``--cluster`` a local Ray is started for the run, ``W`` CPUs, no dashboard, the workers' output not
forwarded (Warp's module-load lines would fill the terminal; Ray keeps them under ``/tmp/ray/session_*/logs``),
and shut down at the end. With ``--cluster ADDRESS`` (``ray start --head`` on one machine, ``ray start --address
HEAD:6379`` on the others) the trials run on the cluster's CPUs, at most ``W`` at a time when ``--workers`` is given.
Worker processes are long-lived: Ray reuses them from trial to trial, so a task's modules are imported and its Warp
kernels loaded once per worker (the workers inherit ``WARP_CACHE_PATH`` from the process that started Ray: the
runner locally, ``ray start`` on a cluster machine).
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import socket
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from tqdm import tqdm

from tasks._trials import has_trials, trial_count

INSTALL = "pip install 'aiflow[cluster]'"
#: reruns of a trial whose worker process died (Ray's ``max_retries``)
RETRIES = 3


class WorkersError(ValueError):
    """``--workers`` / ``--cluster`` cannot be used for this run (no Ray, a task without trials, a bad count)."""


class RunFailed(RuntimeError):
    """The trials could not finish on the workers: a trial raised, its worker died more often than Ray retries, or
    Ray could not be started or joined."""


@dataclass(frozen=True)
class Workers:
    """Where the trials run: ``count`` worker processes (``None``: all CPUs of the cluster), on a local Ray
    (``address is None``) or the running cluster at ``address``; ``threads`` torch threads per worker."""

    count: int | None
    address: str | None = None
    threads: int = 1

    def describe(self) -> str:
        """``'2 workers (local Ray)'`` and the like."""
        count = "all cluster CPUs" if self.count is None else f"{self.count} worker{'s' * (self.count != 1)}"
        return f"{count} ({'local Ray' if self.address is None else f'Ray cluster {self.address}'})"


def check(module: ModuleType, count: int | None, address: str | None, threads: int = 1) -> Workers | None:
    """The :class:`Workers` of ``--workers COUNT`` / ``--cluster ADDRESS`` (``None`` for a serial run: neither
    given). Raises :class:`WorkersError` before any work when Ray is not installed (the message gives the install
    line), the task does not follow the trial protocol, or ``count`` is not >= 1."""
    if count is None and address is None:
        return None
    if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
        raise WorkersError(f"--workers: expected an integer >= 1, got {count!r}")
    if address is not None and not str(address).strip():
        raise WorkersError("--cluster: expected a Ray address (HOST:PORT, or 'auto'), got an empty one")
    try:
        import ray  # noqa: F401
    except ImportError as error:
        raise WorkersError(f"--workers and --cluster need Ray, an optional extra: {INSTALL} ({error})") from error
    if not has_trials(module):
        raise WorkersError(
            f"task {module.NAME} does not run on workers: it has no trial(config, index) and "
            "summarise(config, records) (see tasks._trials); run it without --workers / --cluster"
        )
    return Workers(count, address, threads)


def _trial(module_name: str, config: Any, index: int, threads: int) -> tuple[Any, str, float]:
    """On a worker: trial ``index`` of the task module ``module_name``; returns ``(record, worker, seconds)``."""
    import torch

    torch.set_num_threads(threads)
    began = time.perf_counter()
    record = importlib.import_module(module_name).trial(config, index)
    return record, f"{socket.gethostname()}:{os.getpid()}", time.perf_counter() - began


def connect(workers: Workers) -> None:
    """Start the local Ray of ``workers`` (``count`` CPUs, quiet) or join its cluster; :func:`run` does it for a
    run, a sweep (``benchmarks/ray_sweep_omni_push.py``) does it once for all its candidates."""
    import ray

    quiet = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    try:
        if workers.address is None:
            # "local": a new Ray for this run, even where RAY_ADDRESS names a running one
            ray.init(address="local", num_cpus=workers.count, **quiet)
        else:
            ray.init(address=workers.address, **quiet)
    except (ConnectionError, RuntimeError) as error:
        where = "start a local Ray" if workers.address is None else f"join the Ray cluster at {workers.address}"
        raise RunFailed(f"could not {where}: {error}") from error


def run(module: ModuleType, config: Any, workers: Workers, progress: bool = True) -> tuple[dict, dict]:
    """Run every trial of ``config`` on ``workers`` and summarise the records (``module.summarise``, in this
    process). Returns ``(metrics, used)``: ``used`` records the workers (``count``, ``address``; ``wall_s``, of
    which ``start_s`` to start or join Ray and ``trials_s`` from the first trial submitted to the last record back;
    ``per_worker``: trials and busy seconds of each worker process, ``host:pid``). Raises :class:`RunFailed`
    when a trial cannot finish; on any exit the unfinished trials are cancelled and Ray is shut down (a local Ray
    stops its workers). Where Ray is already initialised in this process (a sweep that evaluates its candidates on
    the same workers, a test), its workers are used (at most ``workers.count`` trials at a time) and it is left
    running."""
    import ray

    count = trial_count(module, config)
    began = time.perf_counter()
    owned = not ray.is_initialized()
    if owned:
        connect(workers)
    started = time.perf_counter()
    pending: dict = {}
    try:
        remote = ray.remote(num_cpus=1, max_retries=RETRIES)(_trial)
        shared = ray.put(config)  # sent to the object store once, not with every trial
        limit = workers.count or count
        indices = iter(range(count))

        def submit() -> None:
            index = next(indices, None)
            if index is not None:
                pending[remote.remote(module.__name__, shared, index, workers.threads)] = index

        for _ in range(min(limit, count)):
            submit()
        records: list[Any] = [None] * count
        per_worker: dict[str, dict] = {}
        with tqdm(total=count, desc=f"{module.NAME} trials", unit="trial", leave=False, disable=not progress) as bar:
            while pending:
                (ready,), _ = ray.wait(list(pending), num_returns=1)
                index = pending.pop(ready)
                try:
                    record, worker, seconds = ray.get(ready)
                except ray.exceptions.RayError as error:
                    raise RunFailed(f"trial {index} of {module.NAME} did not finish: {error}") from error
                records[index] = record
                entry = per_worker.setdefault(worker, {"trials": 0, "busy_s": 0.0})
                entry["trials"] += 1
                entry["busy_s"] += seconds
                bar.update()
                submit()
        finished = time.perf_counter()
        cluster_cpus = int(ray.cluster_resources().get("CPU", 0))
        ray_address = ray.get_runtime_context().gcs_address
    finally:
        for ref in pending:
            with contextlib.suppress(Exception):  # already finished, or the cluster is gone
                ray.cancel(ref, force=True)
        if owned:
            ray.shutdown()
    used = {
        "count": workers.count or cluster_cpus,
        "address": (workers.address or "local") if owned else ray_address,
        "wall_s": time.perf_counter() - began,
        "start_s": started - began,
        "trials_s": finished - started,
        "per_worker": per_worker,
    }
    return module.summarise(config, records), used


def throughput_table(used: dict) -> str:
    """Text table of each worker's trials, busy time and trials per busy second (from :func:`run`'s ``used``)."""
    rows = [
        (worker, entry["trials"], entry["busy_s"], entry["trials"] / entry["busy_s"] if entry["busy_s"] else 0.0)
        for worker, entry in sorted(used["per_worker"].items())
    ]
    width = max([len("worker"), *(len(row[0]) for row in rows)])
    lines = [f"{'worker':<{width}}  trials  busy (s)  trials/s", f"{'-' * width}  ------  --------  --------"]
    lines += [f"{worker:<{width}}  {n:>6}  {busy:>8.1f}  {rate:>8.3f}" for worker, n, busy, rate in rows]
    total = sum(row[1] for row in rows)
    lines.append(f"{total} trials on {len(rows)} worker processes in {used['wall_s']:.1f} s ({used['address']})")
    return "\n".join(lines)
