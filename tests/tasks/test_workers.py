"""Trials on Ray workers (``aiflow run --workers``): the same metrics as the serial run, faults, the missing extra."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tasks import _trials, _workers, cli, motion_planning, retail_bt

# an MPPI task and a discrete (behaviour-tree) task, small: a trial takes about a second
MOTION = ["num_samples=32", "horizon=8", "max_time_s=1.5", "baseline=false"]
RETAIL = ["sweep_trials=3", "noise_levels=0,0.2", "max_ticks=120"]
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ray_pool():
    """One local two-worker Ray for the module's runs (the runner uses a Ray that is already initialised)."""
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    yield ray
    ray.shutdown()


def _metrics(path: Path) -> dict:
    return json.loads((path / "metrics.json").read_text())


def _run(task: str, trials: int, out: Path, overrides: list[str], *flags: str) -> int:
    return cli.main(["run", task, "--trials", str(trials), "--seed", "3", "--out", str(out), *overrides, *flags])


@pytest.fixture(scope="module")
def motion_serial(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("motion-serial")
    assert _run("motion-planning", 4, out, MOTION) == 0
    return _metrics(out)


def _ray_descendants(root: int, title: str) -> list[int]:
    """Processes below ``root`` whose command line starts with ``title`` (Ray names a worker ``ray::FUNCTION``
    while it runs a task)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    found = []
    for pid in parents:
        ancestor = parents.get(pid)
        while ancestor not in (None, 0, 1, root):
            ancestor = parents.get(ancestor)
        if ancestor == root:
            try:
                command = (Path("/proc") / str(pid) / "cmdline").read_bytes().split(b"\0")[0].decode()
            except OSError:
                continue
            if command.startswith(title):
                found.append(pid)
    return found


def _kill_one_running_trial(killed: list[int], stop: threading.Event) -> None:
    """Kill (SIGKILL) the first worker process found running a trial; its pid goes to ``killed``."""
    while not stop.is_set():
        running = _ray_descendants(os.getpid(), "ray::_trial")
        if running:
            os.kill(running[0], signal.SIGKILL)
            killed.append(running[0])
            return
        time.sleep(0.05)


def test_two_workers_give_the_serial_metrics_of_an_mppi_task(ray_pool, motion_serial, tmp_path):
    assert _run("motion-planning", 4, tmp_path, MOTION, "--workers", "2") == 0
    record = _metrics(tmp_path)
    timings = _trials.timing_keys(motion_planning)
    assert timings == ("solver_time_ms",)
    assert _trials.without_timings(record["metrics"], timings) == _trials.without_timings(
        motion_serial["metrics"], timings
    )
    assert record["workers"]["count"] == 2
    assert sum(entry["trials"] for entry in record["workers"]["per_worker"].values()) == 4
    assert record["files"] == motion_serial["files"]


def test_two_workers_give_the_serial_metrics_of_a_behaviour_tree_task(ray_pool, tmp_path):
    assert _run("retail-bt", 6, tmp_path / "serial", RETAIL) == 0
    assert _run("retail-bt", 6, tmp_path / "workers", RETAIL, "--workers", "2") == 0
    serial, workers = _metrics(tmp_path / "serial"), _metrics(tmp_path / "workers")
    assert workers["metrics"] == serial["metrics"]
    assert len(workers["metrics"]["noise_sweep"]["error_rate"]) == 2
    assert sum(entry["trials"] for entry in workers["workers"]["per_worker"].values()) == 6 + 3


def _run_killing_one_worker(tmp_path) -> tuple[int, list]:
    """4 motion-planning trials on 2 workers while a thread kills the first worker seen running a trial; the exit
    status and the killed pids."""
    killed, stop = [], threading.Event()
    killer = threading.Thread(target=_kill_one_running_trial, args=(killed, stop))
    killer.start()
    try:
        code = _run("motion-planning", 4, tmp_path, MOTION, "--workers", "2")
    finally:
        stop.set()
        killer.join()
    return code, killed


def test_a_killed_worker_has_its_trial_rerun_and_no_trial_is_lost_or_counted_twice(ray_pool, motion_serial, tmp_path):
    code, killed = _run_killing_one_worker(tmp_path)
    assert killed, "no worker was found running a trial"
    assert code == 0
    record = _metrics(tmp_path)
    timings = _trials.timing_keys(motion_planning)
    assert _trials.without_timings(record["metrics"], timings) == _trials.without_timings(
        motion_serial["metrics"], timings
    )
    per_worker = record["workers"]["per_worker"]
    assert sum(entry["trials"] for entry in per_worker.values()) == 4
    assert not Path(f"/proc/{killed[0]}").exists()


def test_a_trial_that_cannot_finish_ends_the_run_without_metrics(ray_pool, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(_workers, "RETRIES", 0)  # the killed worker's trial is not rerun
    previous = '{"task": "motion-planning", "files": [], "metrics": {}}'
    (tmp_path / "metrics.json").write_text(previous)
    code, killed = _run_killing_one_worker(tmp_path)
    assert killed and code == 1
    assert "did not finish" in capsys.readouterr().err
    assert (tmp_path / "metrics.json").read_text() == previous  # the previous run's, untouched
    assert not list(tmp_path.glob(".aiflow-partial-*")) and not (tmp_path / cli.INCOMPLETE_NAME).exists()


def test_workers_without_the_extra_fail_at_once_with_the_install_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    out = tmp_path / "out"
    assert _run("retail-bt", 2, out, RETAIL, "--workers", "2") == 2
    assert "pip install 'aiflow[cluster]'" in capsys.readouterr().err
    assert not out.exists()


def test_a_task_without_trials_fails_workers_at_once(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "out"
    assert cli.main(["run", "omni-push", "--workers", "2", "--out", str(out)]) == 2
    assert "does not run on workers" in capsys.readouterr().err
    assert not out.exists()


def test_serial_run_is_the_trial_functions(tmp_path):
    config = retail_bt.Config(trials=3, sweep_trials=2, noise_levels=(0.1,), scenarios=("scenario1",))
    records = [retail_bt.trial(config, index) for index in range(_trials.trial_count(retail_bt, config))]
    assert len(records) == 5
    assert retail_bt.run(config) == retail_bt.summarise(config, records)


@pytest.mark.slow
def test_ctrl_c_stops_the_workers_and_leaves_no_metrics(tmp_path, takes_ctrl_c):
    pytest.importorskip("ray")
    command = [sys.executable, "-m", "tasks.cli", "run", "motion-planning", "--trials", "8", "--out", str(tmp_path),
               "--workers", "2", *MOTION]  # fmt: skip
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               preexec_fn=takes_ctrl_c)  # fmt: skip
    try:
        deadline, workers = time.monotonic() + 120, []
        while not workers and time.monotonic() < deadline and process.poll() is None:
            workers = _ray_descendants(process.pid, "ray::_trial")
            time.sleep(0.1)
        assert workers, "no worker started a trial"
        process.send_signal(signal.SIGINT)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode != 0
    assert not (tmp_path / "metrics.json").exists()
    assert not list(tmp_path.glob(".aiflow-partial-*"))
    deadline = time.monotonic() + 30
    while any(Path(f"/proc/{pid}").exists() for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(Path(f"/proc/{pid}").exists() for pid in workers), "a worker outlived the interrupted run"


def test_sweep_candidates_on_the_workers_score_as_in_this_process(ray_pool):
    import functools

    import torch

    from aiflow.learn.autotune import ray_objective
    from tasks import omni_push

    score = functools.partial(omni_push.candidate_score, episodes=1, num_samples=8, max_time_s=0.4, seed=5)
    theta = torch.tensor([[0.2, 6.0, 2.0, 0.6, 10.0, 1.0, 0.05], [2.0, 0.3, 3.0, 0.05, 10.0, 1.5, 0.1]])
    objective = ray_objective(score)
    first, second = objective(theta), objective(theta)  # generations 0 and 1: new episodes
    assert first.shape == (2,) and first.dtype == torch.float64
    assert first.tolist() == [score(row, 0) for row in theta]
    assert second.tolist() == [score(row, 1) for row in theta]
