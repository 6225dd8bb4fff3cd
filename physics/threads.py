"""Contiguous chunks of the K worlds run on several CPU threads, with the chunk sizes balanced from measurement.

A Warp CPU kernel runs on the thread that launches it and releases the GIL while it runs, so n chunks launched
from n threads run on n cores. :class:`ThreadTeam` keeps n - 1 persistent worker threads (a pair of locks each:
cheaper to wake than a thread pool's queue and futures) and runs chunk 0 on the caller's thread.

Equal chunks do not finish together: a woken worker starts tens of microseconds after the caller (on a virtual
machine the wake-up costs 25-50 us), and the caller then waits as long again to be woken in turn. Chunk i starts
``s_i`` after the call and takes ``p_i`` seconds per world, so it ends at ``s_i + p_i n_i``; the sizes that end
all chunks together at ``F`` are

    n_i = (F - s_i) / p_i,   F = (K + sum_i s_i / p_i) / sum_i 1 / p_i      (sum_i n_i = K)

(:func:`balanced_sizes`). :class:`Balance` keeps running means of ``s_i`` and ``p_i`` and proposes new sizes
when they have moved by more than a dead band. Which thread steps a world never changes its result: every world
is one Warp thread either way.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["Balance", "ThreadTeam", "balanced_sizes"]


def balanced_sizes(total: int, starts: Sequence[float], per_item: Sequence[float]) -> list[int]:
    """Integer chunk sizes ``n_i >= 1`` summing to ``total`` that end all chunks at the same time.

    ``n_i = (F - s_i) / p_i`` with ``F = (total + sum s_i / p_i) / sum 1 / p_i``, for chunk start offsets ``s_i``
    (s) and times per item ``p_i`` (s, > 0); negative sizes (a chunk that starts after the others would end) are
    raised to one item and the rest re-solved; rounded by largest remainder.
    """
    starts, per_item = np.asarray(starts, dtype=float), np.asarray(per_item, dtype=float)
    n = len(starts)
    if total < n:
        raise ValueError(f"total: expected at least one item per chunk ({n}), got {total}")
    if per_item.shape != (n,) or not np.all(per_item > 0) or not np.all(np.isfinite(starts)):
        raise ValueError("per_item: expected finite times > 0, one per chunk, and finite starts")
    active = np.ones(n, dtype=bool)
    sizes = np.ones(n)
    for _ in range(n):
        rates = 1.0 / per_item[active]
        finish = (total - (~active).sum() + (starts[active] * rates).sum()) / rates.sum()
        sizes[active] = (finish - starts[active]) * rates
        if np.all(sizes[active] >= 1):
            break
        active &= sizes >= 1
        sizes[~active] = 1
    whole = np.floor(sizes).astype(int)
    order = np.argsort(-(sizes - whole), kind="stable")
    whole[order[: total - whole.sum()]] += 1
    return whole.tolist()


class Balance:
    """Running means of each chunk's start offset and time per item, and the chunk sizes they call for.

    ``observe(sizes, starts, ends)`` after every call (plain floats: it runs on the hot path); ``propose(sizes)``
    returns new sizes (by :func:`balanced_sizes`) every ``period`` calls when some chunk would change by more than
    ``dead_band`` of its size, else ``None``. The means are exponential with weight ``rate``. Durations are per
    item as measured, so a caller whose work per item changes (another horizon) re-balances over a few periods.
    """

    def __init__(self, chunks: int, rate: float = 0.1, dead_band: float = 0.02, period: int = 16):
        self.rate, self.dead_band, self.period = rate, dead_band, period
        self.starts = [0.0] * chunks
        self.per_item = [0.0] * chunks
        self.calls = 0

    def observe(self, sizes: Sequence[int], starts: Sequence[float], ends: Sequence[float]) -> None:
        """Fold one call's measured chunk start and end times (s after the call began) into the means."""
        first, rate = self.calls == 0, self.rate
        for i, (size, start, end) in enumerate(zip(sizes, starts, ends, strict=True)):
            per_item = max(end - start, 1e-9) / size
            if first:
                self.starts[i], self.per_item[i] = start, per_item
            else:
                self.starts[i] += rate * (start - self.starts[i])
                self.per_item[i] += rate * (per_item - self.per_item[i])
        self.calls += 1

    def propose(self, sizes: Sequence[int]) -> list[int] | None:
        """New sizes every ``period`` calls if the means call for a change beyond the dead band, else None."""
        if self.calls % self.period:
            return None
        proposal = balanced_sizes(int(sum(sizes)), self.starts, self.per_item)
        if all(abs(a - b) <= max(1.0, self.dead_band * b) for a, b in zip(proposal, sizes, strict=True)):
            return None
        return proposal


class _Worker:
    """One persistent thread: ``go`` released -> wake its children -> run ``task`` -> record start/end ->
    release ``done``."""

    def __init__(self, name: str):
        self.go, self.done = threading.Lock(), threading.Lock()
        self.go.acquire()
        self.done.acquire()
        self.task: Callable[[], None] | None = None
        self.children: list[_Worker] = []
        self.origin = 0.0
        self.start = self.end = 0.0
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while True:
            self.go.acquire()
            for child in self.children:  # a wake-up tree: no thread wakes more than two others
                child.go.release()
            task = self.task
            if task is None:  # closed
                self.done.release()
                return
            self.start = time.perf_counter() - self.origin
            try:
                task()
            except BaseException as error:  # handed to the caller's thread
                self.error = error
            self.end = time.perf_counter() - self.origin
            self.done.release()


class ThreadTeam:
    """``threads`` threads that run one callable each per call: the caller's thread and ``threads - 1``
    persistent workers.

    ``run(tasks)`` starts ``tasks[1:]`` on the workers, runs ``tasks[0]`` itself, waits for all, re-raises the
    first worker error, and returns ``(starts, ends)``: each task's start and end in seconds after the call began.
    The threads wake each other as a binary tree (thread i wakes 2 i + 1 and 2 i + 2; the caller is thread 0), so
    waking n threads takes about log2(n) wake-ups on the longest path instead of n - 1 on the caller's.
    """

    def __init__(self, threads: int, name: str = "aiflow-worker"):
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads: expected an int >= 1, got {threads!r}")
        self.threads, self._name = threads, name
        self._lock = threading.Lock()  # one run at a time
        self._spawn()

    def _spawn(self) -> None:
        """Start the workers and link the wake-up tree (again in a forked child, which inherits no threads)."""
        self._pid = os.getpid()
        self._workers = [_Worker(f"{self._name}-{i}") for i in range(1, self.threads)]
        threads_ = [None, *self._workers]  # thread i of the tree; 0 is the caller
        for i, worker in enumerate(threads_[1:], start=1):
            worker.children = [threads_[j] for j in (2 * i + 1, 2 * i + 2) if j < self.threads]
        self._roots = [threads_[j] for j in (1, 2) if j < self.threads]

    def run(self, tasks: Sequence[Callable[[], None]]) -> tuple[list[float], list[float]]:
        """Run ``tasks[i]`` on thread i (0: this one); ``(starts, ends)`` in seconds after the call began."""
        if len(tasks) != self.threads:
            raise ValueError(f"tasks: expected {self.threads} callables, got {len(tasks)}")
        if self._pid != os.getpid():  # a forked child: its copies of the workers have no threads behind them
            self._lock = threading.Lock()
            self._spawn()
        with self._lock:
            origin = time.perf_counter()
            for worker, task in zip(self._workers, tasks[1:], strict=True):
                worker.task, worker.origin, worker.error = task, origin, None
            for worker in self._roots:
                worker.go.release()
            error = None
            start = time.perf_counter() - origin
            try:
                tasks[0]()
            except BaseException as caught:  # wait for the workers before raising: they write shared arrays
                error = caught
            end = time.perf_counter() - origin
            for worker in self._workers:
                worker.done.acquire()
            error = error or next((w.error for w in self._workers if w.error is not None), None)
            if error is not None:
                raise error
            return [start] + [w.start for w in self._workers], [end] + [w.end for w in self._workers]

    def close(self) -> None:
        """Stop the workers (idempotent); the team then runs its one task on the caller's thread."""
        if self._pid != os.getpid():  # a forked child's copies have no threads to stop
            self._workers, self._roots, self.threads = [], [], 1
            return
        with self._lock:
            for worker in self._workers:
                worker.task = None
            for worker in self._roots:
                worker.go.release()  # the tree passes the stop on
            for worker in self._workers:
                worker.done.acquire()
            self._workers, self._roots = [], []
            self.threads = 1
