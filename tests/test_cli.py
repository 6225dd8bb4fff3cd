import ast
import dataclasses
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from tasks import cli

ROOT = Path(__file__).resolve().parents[1]


def test_list_prints_every_registered_task(capsys):
    import tasks

    assert cli.main(["list"]) == 0
    printed = capsys.readouterr().out
    for name in tasks.available():
        assert name in printed


def test_unknown_task_is_rejected_with_the_known_names(capsys):
    assert cli.main(["run", "no-such-task"]) == 2
    assert "known tasks" in capsys.readouterr().err


def test_summary_table_flattens_nested_metrics():
    table = cli.summary_table({"a": {"b": 1.5, "c": [1, 2]}, "d": "x"})
    assert "a.b" in table and "a.c" in table and "d" in table


def _imported_modules(path: Path) -> set[str]:
    """Every module named by an ``import`` / ``from ... import`` statement of ``path``, at any depth (a function-level
    import counts: the CLI's ``import tasks`` inside ``main`` was one)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module":
            names.update(arg.value for arg in node.args[:1] if isinstance(arg, ast.Constant))
    return names


def test_the_library_never_imports_the_task_layer():
    library = ROOT / "aiflow"
    offenders = {}
    for path in sorted(library.rglob("*.py")):
        names = sorted(name for name in _imported_modules(path) if name.split(".")[0] == "tasks")
        if names:
            offenders[str(path.relative_to(library.parent))] = names
    assert offenders == {}


def test_the_console_script_points_at_the_task_layer():
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'aiflow = "tasks.cli:main"' in pyproject.split("[project.scripts]")[1].split("[")[0]


def test_the_cli_runs_as_a_module():
    result = subprocess.run(
        [sys.executable, "-m", "tasks.cli", "list"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0 and "arm-fault" in result.stdout


# ---------------------------------------------------------------------------------------------------- a fake task
@dataclasses.dataclass
class FakeConfig:
    seed: int = 0
    trials: int = 2
    out: str | None = None
    cases: str = "a,b"
    pair: tuple[float, float] = (1.0, 2.0)
    levels: tuple[float, ...] = (0.0, 0.5)
    figures: str = "figure.png"


def _fake_task(monkeypatch, run=None):
    """Register a task ``fake`` whose ``run`` records its calls and writes ``config.figures`` into ``config.out``."""
    calls = []

    def default_run(config):
        calls.append(config)
        for name in config.figures.split(","):
            (Path(config.out) / name).write_text(f"seed {config.seed}")
        return {"value": 1.5, "undefined": float("nan"), "unbounded": [float("inf"), -float("inf"), 2]}

    def validate(config):
        unknown = set(config.cases.split(",")) - {"a", "b"}
        if unknown:
            raise ValueError(f"cases: unknown {sorted(unknown)}; known a, b")

    module = types.SimpleNamespace(NAME="fake", DESCRIPTION="a fake task", Config=FakeConfig, validate=validate)
    module.run = run or default_run
    import tasks

    real_get = tasks.get
    monkeypatch.setattr(tasks, "get", lambda name: module if name == "fake" else real_get(name))
    return module, calls


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["cases=a,z"], "cases: unknown"),  # the task's validate hook, before any case ran
        (["pair=3"], "expected 2 comma-separated values"),  # a tuple field given a scalar
        (["--trials", "0"], "trials: expected an integer in [1, "),
        (["--trials", "-1"], "trials: expected an integer in [1, "),
        (["--seed", "-1"], "seed: expected an integer in"),
        (["seed=-1"], "seed: expected an integer in"),
        (["trials=1.5"], "expected an integer"),
        (["levels=nan"], "expected a finite number"),
        (["not_a_field=1"], "unknown key"),
        (["--threads", "0"], "--threads"),
    ],
)
def test_a_bad_call_fails_with_a_message_before_any_work_and_leaves_no_folder(
    monkeypatch, tmp_path, capsys, arguments, message
):
    _, calls = _fake_task(monkeypatch)
    out = tmp_path / "out"
    assert cli.main(["run", "fake", "--out", str(out), *arguments]) == 2
    error = capsys.readouterr().err
    assert message in error and "Traceback" not in error
    assert calls == [] and not out.exists()


def test_a_real_task_checks_its_config_before_running(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["run", "arm-collision", "--out", str(out), "collision_duration=2"]) == 2
    assert cli.main(["run", "arm-fault", "--out", str(out), "alpha=1.5"]) == 2
    assert cli.main(["run", "panda-tracking", "--out", str(out), "release=10"]) == 2
    assert "alpha" in capsys.readouterr().err and not out.exists()


def test_an_unwritable_out_fails_before_any_work(monkeypatch, tmp_path, capsys):
    _, calls = _fake_task(monkeypatch)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert cli.main(["run", "fake", "--out", str(blocker / "out")]) == 2  # its parent is a file
    assert cli.main(["run", "fake", "--out", str(blocker)]) == 2
    read_only = tmp_path / "read_only"
    read_only.mkdir()
    read_only.chmod(0o555)
    if os.access(read_only, os.W_OK):  # root ignores permission bits: refuse the staging folder instead

        def refuse(*args, **kwargs):
            raise PermissionError(13, "Permission denied")

        monkeypatch.setattr(cli.tempfile, "mkdtemp", refuse)
    assert cli.main(["run", "fake", "--out", str(read_only)]) == 2
    assert "not writable" in capsys.readouterr().err
    assert calls == [] and list(read_only.iterdir()) == []


def _strict_loads(text: str):
    def reject(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=reject)


def test_metrics_json_is_strict_json_with_null_for_undefined_values(monkeypatch, tmp_path):
    _fake_task(monkeypatch)
    assert cli.main(["run", "fake", "--out", str(tmp_path)]) == 0
    record = _strict_loads((tmp_path / "metrics.json").read_text())
    assert record["metrics"] == {"value": 1.5, "undefined": None, "unbounded": [None, None, 2]}
    assert record["config"]["out"] == str(tmp_path) and record["files"] == ["figure.png"]
    assert (tmp_path / "figure.png").read_text() == "seed 0"


def test_a_failed_write_leaves_the_previous_metrics_intact(monkeypatch, tmp_path):
    path = tmp_path / "metrics.json"
    cli.write_json_atomically(path, {"run": 1})

    def fail(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cli.os, "replace", fail)
    with pytest.raises(OSError):
        cli.write_json_atomically(path, {"run": 2, "big": list(range(1000))})
    assert json.loads(path.read_text()) == {"run": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]  # no temporary file left


def test_a_rerun_replaces_the_previous_files_and_says_so(monkeypatch, tmp_path, capsys):
    _fake_task(monkeypatch)
    (tmp_path / "notes.txt").write_text("mine")  # not written by a run: kept
    assert cli.main(["run", "fake", "--out", str(tmp_path), "figures=a.png,b.png"]) == 0
    assert cli.main(["run", "fake", "--out", str(tmp_path), "--seed", "3", "figures=a.png"]) == 0
    assert "replaced the previous run" in capsys.readouterr().out
    names = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert names == ["a.png", "metrics.json", "notes.txt"]  # b.png of the first run is gone, nothing mixed
    assert (tmp_path / "a.png").read_text() == "seed 3"


def test_an_interrupted_run_leaves_the_previous_results_unmixed(monkeypatch, tmp_path):
    _, calls = _fake_task(monkeypatch)
    assert cli.main(["run", "fake", "--out", str(tmp_path), "figures=a.png,b.png"]) == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def interrupted(config):
        (Path(config.out) / "a.png").write_text("half of the second run")
        raise KeyboardInterrupt

    _fake_task(monkeypatch, run=interrupted)
    with pytest.raises(KeyboardInterrupt):
        cli.main(["run", "fake", "--out", str(tmp_path), "--seed", "5"])
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_a_killed_run_leaves_only_its_hidden_staging_folder_which_the_next_run_removes(tmp_path):
    script = (
        "import dataclasses, os, sys, types\n"
        "from pathlib import Path\n"
        "import tasks\nfrom tasks import cli\n"
        "@dataclasses.dataclass\nclass Config:\n    seed: int = 0\n    trials: int = 1\n    out: str = None\n"
        "def run(config):\n"
        "    Path(config.out, 'figure.png').write_text('partial')\n"
        "    os._exit(9)\n"
        "module = types.SimpleNamespace(NAME='fake', DESCRIPTION='', Config=Config, run=run)\n"
        "tasks.get = lambda name: module\n"
        "cli.main(['run', 'fake', '--out', sys.argv[1]])\n"
    )
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-c", script, str(out)], cwd=ROOT, capture_output=True, timeout=120)
    assert result.returncode == 9
    visible = [p.name for p in out.iterdir() if not p.name.startswith(".")]
    partial = [p.name for p in out.iterdir() if p.name.startswith(cli.PARTIAL_PREFIX)]
    assert visible == [] and len(partial) == 1
    monkeypatch = pytest.MonkeyPatch()
    try:
        _fake_task(monkeypatch)
        assert cli.main(["run", "fake", "--out", str(out)]) == 0
    finally:
        monkeypatch.undo()
    assert not [p for p in out.iterdir() if p.name.startswith(cli.PARTIAL_PREFIX)]


def test_a_second_run_into_a_busy_out_fails_at_once(monkeypatch, tmp_path, capsys):
    second = []

    def run(config):
        second.append(cli.main(["run", "fake", "--out", str(tmp_path)]))  # while this run holds the folder
        return {"value": 1.0}

    _fake_task(monkeypatch, run=run)
    assert cli.main(["run", "fake", "--out", str(tmp_path)]) == 0
    assert second == [2] and "another aiflow run" in capsys.readouterr().err
    assert json.loads((tmp_path / "metrics.json").read_text())["metrics"] == {"value": 1.0}


def test_the_lock_is_removed_however_the_run_ends_and_a_busy_folder_keeps_its_holders_lock(monkeypatch, tmp_path):
    (tmp_path / "metrics.json").write_text('{"task": "earlier", "files": []}')
    seen = []

    def fail(config):
        seen.append((tmp_path / cli.LOCK_NAME).exists())  # held while the task runs
        assert cli.main(["run", "fake", "--out", str(tmp_path)]) == 2  # refused: the holder's lock stays
        seen.append((tmp_path / cli.LOCK_NAME).exists())
        raise RuntimeError("the task failed")

    _fake_task(monkeypatch, run=fail)
    with pytest.raises(RuntimeError):
        cli.main(["run", "fake", "--out", str(tmp_path)])
    assert seen == [True, True]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]  # no lock, no staging folder
    _fake_task(monkeypatch)
    assert cli.main(["run", "fake", "--out", str(tmp_path)]) == 0
    assert not (tmp_path / cli.LOCK_NAME).exists()


def test_after_a_holder_removed_its_lock_file_the_next_run_locks_the_file_on_disk(tmp_path):
    first = cli.OutputFolder(tmp_path).open()
    stale = open(tmp_path / cli.LOCK_NAME, "a+")  # opened by a second run just before the first one ends
    with first:
        pass
    second = cli.OutputFolder(tmp_path).open()  # a third run takes a fresh lock file
    import fcntl

    with pytest.raises(OSError):  # the file the second run holds is the one on disk, and it is locked
        fcntl.flock(open(tmp_path / cli.LOCK_NAME, "a+").fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    stale.close()
    with second:
        pass
    assert not (tmp_path / cli.LOCK_NAME).exists()
