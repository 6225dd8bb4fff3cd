"""The runner's promise for every registered task, fuzzed: every ``Config`` field declares its bounds, and a value
outside them, given as ``aiflow run TASK key=value`` (or ``aiflow view``), exits with status 2 and one ``aiflow:
error:`` line naming the key, without a traceback and without touching the output folder; a value inside them
starts the task (its ``run`` is replaced by a recorder: nothing is simulated, no world is built).

The expected verdict of a value comes from the declared bounds read here independently (:func:`_accepts`), and
the declared rules. A task added without bounds fails :func:`test_every_field_of_every_task_declares_its_bounds`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import tempfile
import typing
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import tasks
from tasks import _bounds, cli
from tasks._bounds import Bounds, bounded
from tasks._view import adapters

TASKS = sorted(tasks.available())
MODULES = {task: tasks.get(task) for task in TASKS}
FUZZ = settings(max_examples=int(os.environ.get("AIFLOW_FUZZ_EXAMPLES", "40")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])  # fmt: skip


class Started(Exception):
    """Raised by the recorder that replaces a task's ``run``: the runner started the task with ``config``."""

    def __init__(self, config: Any):
        super().__init__("started")
        self.config = config


def _fields(task: str) -> list[tuple[str, str, Bounds | None]]:
    """``(name, kind, bounds)`` of every field the command line can set (``out`` is ``--out``)."""
    config = MODULES[task].Config
    hints, declared = typing.get_type_hints(config), _bounds.bounds_of(config)
    return [(field.name, _bounds._kind(hints[field.name]), declared.get(field.name))
            for field in dataclasses.fields(config) if field.name != "out"]  # fmt: skip


FIELDS = [(task, name) for task in TASKS for name, _, _ in _fields(task)]


def _listing(folder: Path) -> dict[str, str]:
    return {str(path.relative_to(folder)): path.read_text() if path.is_file() else "/"
            for path in sorted(folder.rglob("*"))}  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def _output_folder():
    """One ``--out`` folder holding the file of an earlier run, for every call of the module (each call must leave
    it exactly as it was, which :func:`_call` checks)."""
    with tempfile.TemporaryDirectory() as temporary:
        OUT.append(Path(temporary) / "out")
        OUT[0].mkdir()
        (OUT[0] / "metrics.json").write_text('{"task": "earlier", "files": []}')
        yield
        OUT.clear()


OUT: list[Path] = []  # the folder of the module's calls (set by the fixture)


def _call(command: str, task: str, key: str, text: str) -> tuple[str, Any]:
    """Run ``aiflow COMMAND TASK key=text`` in-process into a folder holding one file of an earlier run; returns
    ``("started", config)`` or ``("refused", error line)`` after checking the folder guarantees."""
    module = MODULES[task]

    def recorder(config):
        raise Started(config)

    out = OUT[0]
    before = _listing(out)
    argv = [command, task, f"{key}={text}"] + (["--out", str(out)] if command == "run" else [])
    err, real_run, real_adapter = io.StringIO(), module.run, adapters.for_task
    module.run, adapters.for_task = recorder, lambda module, config: recorder(config)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            status = cli.main(argv)
    except Started as started:
        assert _listing(out) == before, "a started run left something behind when it failed"
        return "started", started.config
    finally:
        module.run, adapters.for_task = real_run, real_adapter
    lines = err.getvalue().splitlines()
    assert status == 2, (argv, status, lines)
    assert len(lines) == 1 and lines[0].startswith("aiflow: error:"), (argv, lines)
    assert "Traceback" not in err.getvalue() and key in lines[0], (argv, lines)
    assert _listing(out) == before, (argv, "the output folder was changed by a refused call")
    return "refused", lines[0]


# ---------------------------------------------------------------------------------------------------- oracle
def _in_range(bounds: Bounds, number: float) -> bool:
    return (
        math.isfinite(number)
        and (bounds.ge is None or number >= bounds.ge)
        and (bounds.gt is None or number > bounds.gt)
        and (bounds.le is None or number <= bounds.le)
        and (bounds.lt is None or number < bounds.lt)
    )


def _accepts(task: str, key: str, kind: str, bounds: Bounds | None, text: str) -> bool:
    """Whether ``key=text`` must be accepted: it parses as the field's type, lies within the declared bounds, and
    keeps every declared rule (and a task's own ``validate``) with the other fields at their defaults."""
    module = MODULES[task]
    try:
        value = cli._coerce(text, typing.get_type_hints(module.Config)[key], key)
    except cli.ConfigError:
        return False
    if bounds is not None:
        if kind in ("int", "float") and not _in_range(bounds, value):
            return False
        if kind == "numbers":
            lengths = (bounds.length,) if isinstance(bounds.length, int) else bounds.length
            if lengths and len(value) not in lengths or not all(_in_range(bounds, item) for item in value):
                return False
            if bounds.ordered and list(value) != sorted(value):
                return False
        names = [part for part in value.split(",") if part] if kind == "str" and bounds.subset_of else [value]
        if kind == "str" and (not names or not all(n in (bounds.subset_of or bounds.choices) for n in names)):
            return False
        if kind == "names" and not all(name in bounds.choices for name in value):
            return False
    config = dataclasses.replace(module.Config(), **{key: value})
    for rule in getattr(module.Config, "rules", ()):
        if not rule.predicate(*(getattr(config, name) for name in rule.names)):
            return False
    try:
        getattr(module, "validate", lambda config: None)(config)
    except ValueError:
        return False
    return True


def _text(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return ",".join(_text(item) for item in value)
    if isinstance(value, bool):
        return str(value).lower()
    return repr(value) if isinstance(value, float) else str(value)


def _edges(kind: str, bounds: Bounds | None, default: Any) -> list[str]:
    """The values at and just beyond every declared bound, and the values no number field may take."""
    values = [] if default in ((), None) or isinstance(default, dict) else [_text(default)]
    if kind in ("int", "float", "numbers"):
        numbers: list[float] = [-1, 0, 10**12]
        for bound, side in ((bounds.ge, -1), (bounds.gt, -1), (bounds.le, 1), (bounds.lt, 1)):
            if bound is not None:
                numbers += [bound, math.nextafter(bound, side * math.inf), math.nextafter(bound, -side * math.inf)]
        if kind == "int":
            numbers = sorted({int(math.floor(n)) for n in numbers} | {int(math.ceil(n)) for n in numbers})
            values += [str(n) for n in numbers] + ["1.5", "abc", "nan"]
        elif kind == "float":
            values += [repr(float(n)) for n in numbers] + ["nan", "inf", "-inf", "1e400", "abc", "true"]
        else:
            count = len(default) if default else next(length for length in bounds.length if length)
            items = [repr(float(n)) for n in numbers] + ["nan", "inf", "abc"]
            values += [",".join([item] * count) for item in items]
            values += [",".join(["1.0"] * (count + 1)), ",".join(["1.0"] * max(count - 1, 1)), ""]
            if bounds.ordered:
                values.append(_text(tuple(reversed(default))))
    elif kind == "bool":
        values += ["true", "false", "maybe", "2"]
    else:  # names, lists of names, a device, a dict
        values += ["nonsense", "", ","]
        if bounds is not None and (bounds.choices or bounds.subset_of):
            values += list(bounds.choices or bounds.subset_of)
    return values


# ---------------------------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("task", TASKS)
def test_every_field_of_every_task_declares_its_bounds(task):
    assert _bounds.unbounded_fields(MODULES[task].Config) == []


def test_a_config_field_without_bounds_is_found():
    @dataclasses.dataclass
    class NewTask:
        seed: int = 0
        trials: int = 1
        out: str | None = None
        samples: int = 10
        gain: float = 1.0
        sigma: tuple[float, ...] = (1.0,)
        case: str = "a"
        known: float = bounded(1.0, gt=0)

    assert _bounds.unbounded_fields(NewTask) == ["samples", "gain", "sigma", "case"]


@pytest.mark.parametrize("task, key", FIELDS)
def test_edge_values_of_every_field_are_refused_or_start_the_task(task, key):
    (kind, bounds, default), *_ = [(k, b, getattr(MODULES[task].Config(), name)) for name, k, b in _fields(task)
                                   if name == key]  # fmt: skip
    verdicts = {}
    for text in _edges(kind, bounds, default):
        outcome, result = _call("run", task, key, text)
        verdicts[text] = outcome
        assert (outcome == "started") == _accepts(task, key, kind, bounds, text), (task, key, text, result)
        if outcome == "started" and kind != "other":
            expected = cli._coerce(text, typing.get_type_hints(MODULES[task].Config)[key], key)
            assert getattr(result, key) == expected
    if default not in ((), None) and not isinstance(default, dict):
        assert verdicts[_text(default)] == "started", (task, key, "the default is refused")
    assert "refused" in verdicts.values(), (task, key, "no value of the field is refused")


def _number_texts(kind: str, bounds: Bounds | None) -> st.SearchStrategy[str]:
    low = min(b for b in (bounds.ge, bounds.gt, -1.0) if b is not None) - 2
    high = max(b for b in (bounds.le, bounds.lt, 10.0) if b is not None) + 2
    if kind == "int":
        return st.integers(int(low) - 10, int(min(high, 2**62)) + 10).map(str)
    return st.one_of(st.floats(low, high), st.floats(allow_nan=True, allow_infinity=True)).map(repr)


@pytest.mark.parametrize("task", TASKS)
@FUZZ
@given(data=st.data())
def test_random_values_of_every_field_are_refused_or_start_the_task(task, data):
    name, kind, bounds = data.draw(st.sampled_from(_fields(task)), label="field")
    if kind in ("int", "float"):
        text = data.draw(_number_texts(kind, bounds), label="value")
    elif kind == "numbers":
        count = data.draw(st.integers(0, 7), label="items")
        text = ",".join(data.draw(st.lists(_number_texts("float", bounds), min_size=count, max_size=count)))
    else:
        choices = list((bounds.choices or bounds.subset_of or ()) if bounds else ())
        text = data.draw(st.one_of(st.text(max_size=6), st.sampled_from([*choices, "cpu", "true", "nonsense"])))
    outcome, result = _call("run", task, name, text)
    assert (outcome == "started") == _accepts(task, name, kind, bounds, text), (task, name, text, result)


@pytest.mark.parametrize("task", TASKS)
def test_a_refused_config_creates_no_output_folder(task, tmp_path, capsys):
    name, kind, bounds = next(field for field in _fields(task) if field[1] in ("int", "float"))
    out = tmp_path / "new"
    assert cli.main(["run", task, "--out", str(out), f"{name}=nan"]) == 2
    assert len(capsys.readouterr().err.splitlines()) == 1 and not out.exists()


@pytest.mark.parametrize("task", TASKS)
def test_aiflow_view_refuses_out_of_bounds_values_and_starts_with_accepted_ones(task):
    name, kind, bounds = next(field for field in _fields(task) if field[1] == "float" and field[2] is not None)
    for text in _edges(kind, bounds, getattr(MODULES[task].Config(), name)):
        outcome, result = _call("view", task, name, text)
        assert (outcome == "started") == _accepts(task, name, kind, bounds, text), (task, name, text, result)


@pytest.mark.parametrize(
    "flag, value", [("--port", "0"), ("--port", "70000"), ("--rollouts", "0"), ("--update-hz", "nan"),
                    ("--update-hz", "0"), ("--speed", "-1"), ("--speed", "nan"), ("--threads", "0")],
)  # fmt: skip
def test_aiflow_view_refuses_bad_flags_before_any_work(flag, value, capsys):
    assert cli.main(["view", "omni-push", flag, value]) == 2
    error = capsys.readouterr().err.splitlines()
    assert len(error) == 1 and flag in error[0]


# ---------------------------------------------------------------------------------------------------- tuners
def _objective(theta):
    return (theta - 1.0).square().sum(1)


_TUNER_VALUES = st.one_of(st.integers(-3, 3), st.floats(allow_nan=True, allow_infinity=True), st.none(),
                         st.booleans(), st.text(max_size=3))  # fmt: skip


@FUZZ
@given(
    argument=st.sampled_from(["generations", "population", "sigma0", "seed"]),
    value=st.one_of(_TUNER_VALUES, st.integers(2**32 - 2, 2**40)),
)
def test_the_cma_es_tuner_refuses_bad_arguments_with_a_value_error_naming_them(argument, value):
    from aiflow.learn.autotune import Parameter, tune_cmaes

    integer = isinstance(value, int) and not isinstance(value, bool)
    accepted = {
        "generations": integer and value >= 1,
        "population": integer and value >= 2,
        "sigma0": value is None or (integer or isinstance(value, float)) and math.isfinite(value) and value > 0,
        "seed": integer and 0 <= value < 2**32,
    }[argument]
    arguments = {"generations": 1, "population": 2, argument: value}
    if accepted and argument in ("generations", "population") and value > 3:
        arguments[argument] = 3  # a long search is not what is tested here
    if accepted:
        result = tune_cmaes(_objective, [Parameter("x", 0.5, 0.1, 2.0)], **arguments)
        assert result.evaluations >= 1
    else:
        with pytest.raises(ValueError, match=argument):
            tune_cmaes(_objective, [Parameter("x", 0.5, 0.1, 2.0)], **arguments)


@pytest.mark.parametrize(
    "parameters, objective, match",
    [([], _objective, "parameters"), ([None], _objective, "parameters"), (None, _objective, "parameters"),
     ("x", _objective, "parameters"), ("ok", "not callable", "objective")],
)  # fmt: skip
def test_the_cma_es_tuner_refuses_bad_parameters_and_objectives(parameters, objective, match):
    from aiflow.learn.autotune import Parameter, tune_cmaes

    parameters = [Parameter("x", 0.5, 0.1, 2.0)] if parameters == "ok" else parameters
    with pytest.raises(ValueError, match=match):
        tune_cmaes(objective, parameters, generations=1, population=2)


@FUZZ
@given(values=st.tuples(*[st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 3))] * 3),
       log=st.booleans())  # fmt: skip
def test_a_tuned_parameter_needs_finite_ordered_bounds(values, log):
    from aiflow.learn.autotune import Parameter

    initial, low, high = values
    valid = all(math.isfinite(v) for v in values) and low < high and low <= initial <= high and (not log or low > 0)
    if valid:
        assert Parameter("w", initial, low, high, log=log).high == high
    else:
        with pytest.raises(ValueError, match="parameter w"):
            Parameter("w", initial, low, high, log=log)
