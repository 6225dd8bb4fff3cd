"""Experiments of the research, one module each.

A task module defines ``NAME`` (the CLI name), ``DESCRIPTION`` (one line), a dataclass ``Config`` (fields with
defaults; ``seed``, ``trials`` and ``out`` are set by the CLI; every number and name field declares its bounds,
:mod:`tasks._bounds`) and ``run(config) -> dict`` returning the metrics that are written to ``out/metrics.json``.
Modules are discovered automatically: adding a file registers a task.
A task whose trials are independent also defines ``trial(config, index)`` and ``summarise(config, records)`` (the
trial protocol of ``tasks._trials``; its ``run`` is then the serial loop over them), so that ``aiflow run TASK
--workers W`` can spread its trials over Ray workers with the same metrics.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType


def _task_modules() -> dict[str, ModuleType]:
    modules: dict[str, ModuleType] = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        name = getattr(module, "NAME", None)
        if name is None:
            continue  # a helper module shared by tasks, not a task
        if name in modules:
            raise RuntimeError(f"task name {name!r} is registered twice ({modules[name].__name__}, {module.__name__})")
        modules[name] = module
    return modules


def available() -> dict[str, str]:
    """Map every registered task name to its one-line description."""
    return {name: module.DESCRIPTION for name, module in sorted(_task_modules().items())}


def get(name: str) -> ModuleType:
    """Return the module of task ``name``; raises ``KeyError`` naming the known tasks."""
    modules = _task_modules()
    if name not in modules:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(sorted(modules))}")
    return modules[name]
