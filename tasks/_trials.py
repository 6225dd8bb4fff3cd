"""The trial protocol of the tasks (not a task): a task whose trials are independent experiments exposes

* ``trial(config, index) -> dict``: run trial ``index`` (``0 <= index < trial_count(config)``) and return its
  record (picklable: numbers, strings, lists, numpy arrays). Its randomness comes from ``(config.seed, index)``
  only, never from a generator shared with other trials, so a trial gives the same record wherever and in whatever
  order it runs;
* ``summarise(config, records) -> dict``: the metrics of the run from the records in trial order (and the
  figures, into ``config.out`` when set);
* optionally ``trial_count(config) -> int`` (default ``config.trials``) and ``TIMINGS``: the names of metrics that
  are wall-clock measurements (e.g. a solver time per step), the only metrics that differ between two runs of one
  config.

Its ``run(config)`` is then :func:`run_serial` (``summarise(config, [trial(config, i) for i in ...])``), and
``aiflow run TASK --workers W`` runs the same two functions with the trials spread over Ray worker processes
(``tasks._workers``): the metrics are identical either way, timings aside.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

from tqdm import tqdm


def has_trials(module: ModuleType) -> bool:
    """Whether the task module follows the trial protocol (defines ``trial`` and ``summarise``)."""
    return callable(getattr(module, "trial", None)) and callable(getattr(module, "summarise", None))


def trial_count(module: ModuleType, config: Any) -> int:
    """The number of trials of a run of ``config``: ``module.trial_count(config)`` or ``config.trials``."""
    count = getattr(module, "trial_count", None)
    return int(count(config)) if count is not None else int(config.trials)


def timing_keys(module: ModuleType) -> tuple[str, ...]:
    """The metric names that are wall-clock measurements (``module.TIMINGS``; none by default)."""
    return tuple(getattr(module, "TIMINGS", ()))


def without_timings(metrics: Any, timings: tuple[str, ...]) -> Any:
    """``metrics`` (nested dicts) without the entries named in ``timings``, at any depth: what must be identical
    between two runs of one config."""
    if isinstance(metrics, dict):
        return {key: without_timings(value, timings) for key, value in metrics.items() if key not in timings}
    return metrics


def run_serial(module: ModuleType, config: Any, progress: bool = True) -> dict:
    """Run every trial of ``config`` in this process, one after the other (one progress bar), and summarise."""
    count = trial_count(module, config)
    records = [
        module.trial(config, index)
        for index in tqdm(range(count), desc=f"{module.NAME} trials", leave=False, disable=not progress)
    ]
    return module.summarise(config, records)
