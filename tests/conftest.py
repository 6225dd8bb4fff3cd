import contextlib
import os
import signal
from pathlib import Path

import pytest
import torch

# Small-tensor code runs fastest single-threaded, and CI machines are shared: avoid OpenMP oversubscription.
torch.set_num_threads(1)
# ... in the processes the tests start too (README blocks, notebook kernels, the CLI, the docs build): ``make test``
# runs two workers on two cores, and a child with torch's default of one OpenMP thread per core spins on the core
# the other worker uses (README block 3, 8000 control steps: 102 s of CPU with the default, 13 s with one thread,
# on the loaded 2-core machine).
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


def _serialise_warp_builds() -> None:
    """Under pytest-xdist, let one worker at a time build a given Warp module (``-n 2``: ``make test``).

    Warp's kernel cache is safe to share between processes: each build runs in its own ``<module>_p<pid>_t<tid>``
    folder and is renamed into the cache in one step, and a process that finds the module there loads it. What
    sharing costs is work: two workers that need the same module before it is cached both compile it (tens of
    seconds for a Newton module, on the same two cores). A file lock per module version (its cache identifier,
    which includes the hash) makes the second worker wait for the first and then load the cached binary; modules
    already loaded in a process take no lock. Without Warp's private ``Module.load`` (another Warp release) the
    workers simply share the cache unlocked, which is still correct."""
    try:
        import warp as wp
        from filelock import FileLock
        from warp._src import context
    except ImportError:
        return
    load = context.Module.load
    if getattr(load, "_aiflow_locked", False):
        return

    def locked_load(self, device, block_dim=None, *args, **kwargs):
        try:
            active = block_dim if block_dim is not None else self.options["block_dim"]
            if (context.runtime.get_device(device).context, active) in self.execs:
                return load(self, device, block_dim, *args, **kwargs)  # loaded in this process: no lock
            cache = Path(wp.config.kernel_cache_dir or os.environ.get("WARP_CACHE_PATH") or ".")
            name = self.get_module_identifier(active)
        except Exception:  # another Warp release: fall back to the unlocked load
            return load(self, device, block_dim, *args, **kwargs)
        (cache / "locks").mkdir(parents=True, exist_ok=True)
        with FileLock(cache / "locks" / f"{name}.lock"):
            return load(self, device, block_dim, *args, **kwargs)

    locked_load._aiflow_locked = True
    context.Module.load = locked_load


if os.environ.get("PYTEST_XDIST_WORKER"):
    with contextlib.suppress(Exception):
        _serialise_warp_builds()


#: tests and modules that take more than about 10 s each on the 2-core CI machine (a whole closed-loop task, a
#: Lightning training, the CLI as a subprocess): ``make test`` runs them, ``make test-fast`` (``-m "not slow"``) leaves
#: them out. Listed here, next to the ones marked in their files, so that the edit loop stays under 2 minutes
#: (``pytest --durations=150`` finds the next ones).
SLOW_MODULES = {
    "tests/continuous/test_task_arm_collision.py",
    "tests/continuous/test_task_precision_learning.py",
    "tests/learn/test_uaic_tuning.py",
    "tests/physics/test_panda.py",
    "tests/tasks/test_task_motion_planning.py",
    "tests/tasks/test_task_panda_tracking.py",
    "tests/tasks/test_task_uaic_tuning.py",
}
SLOW_TESTS = {
    "tests/hardening/test_bad_input.py::test_a_monitor_that_loses_every_sensor_says_so_and_the_arm_holds_instead_of_drifting",
    "tests/learn/test_autotune.py::test_two_workers_started_together_on_a_fresh_storage_share_one_sweep",
    "tests/tasks/test_view_cli.py::test_aiflow_view_serves_its_page_until_interrupted",
    "tests/test_cli.py::test_the_cli_runs_as_a_module",
}


#: the files that take longest in ``make test`` (its ``--durations`` list), longest first. Under ``--dist loadfile``
#: a file is one work unit; ``make test`` keeps the collection order (``--no-loadscope-reorder``: xdist's default
#: orders files by their number of tests, which put these few-test, long files last) and this list moves them to
#: the front, so the short files fill the gaps and no worker is left with a long file while the other idles.
LONGEST_FIRST = (
    "tests/physics/test_contract.py",
    "tests/notebooks/test_notebooks.py",
    "tests/test_docs.py",
    "tests/test_readme.py",
    "tests/tasks/test_workers.py",
    "tests/continuous/test_task_arm_fault.py",
    "tests/discrete/test_dense_lean_step.py",
    "tests/continuous/test_task_arm_collision.py",
    "tests/tasks/test_view_browser.py",
)


def pytest_collection_modifyitems(config, items):
    """Mark the tests of :data:`SLOW_MODULES` and :data:`SLOW_TESTS` slow; put the files of :data:`LONGEST_FIRST`
    first, in its order (a stable sort: the order inside a file and of the other files is kept)."""
    for item in items:
        if item.nodeid.split("::")[0] in SLOW_MODULES or item.nodeid.split("[")[0] in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


def _sigint_default() -> None:
    """In the child, before it starts: SIGINT back to its default action. A test run started with SIGINT ignored
    (a background job of a non-interactive shell, as a CI runner may start it) passes that on to every process it
    starts, and Python installs no KeyboardInterrupt handler for an ignored SIGINT: the test's Ctrl-C would then
    reach a process that ignores it (a notebook kernel's start resets it in its worker, so it failed by file order)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture
def takes_ctrl_c():
    """``preexec_fn`` for a child process a test interrupts with SIGINT (:func:`_sigint_default`)."""
    return _sigint_default
