import json

import pytest

from aiflow import cli


def test_list_prints_every_registered_task(capsys):
    import tasks

    assert cli.main(["list"]) == 0
    printed = capsys.readouterr().out
    for name in tasks.available():
        assert name in printed


def test_unknown_task_is_rejected_with_the_known_names(capsys):
    assert cli.main(["run", "no-such-task"]) == 2
    assert "known tasks" in capsys.readouterr().err


def test_unknown_override_key_fails_loudly(tmp_path):
    import tasks

    name = next(iter(tasks.available()))
    with pytest.raises(SystemExit, match="unknown key"):
        cli.main(["run", name, "--out", str(tmp_path), "not_a_field=1"])


def test_summary_table_flattens_nested_metrics():
    table = cli.summary_table({"a": {"b": 1.5, "c": [1, 2]}, "d": "x"})
    assert "a.b" in table and "a.c" in table and "d" in table
    json.dumps({"ok": True})
