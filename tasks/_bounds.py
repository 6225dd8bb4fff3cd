"""Declared bounds of the tasks' ``Config`` fields (not a task), checked by ``aiflow run`` and ``aiflow view`` for
every task before any work.

A field says once, in its dataclass metadata, what it accepts; :func:`check` reads the metadata and raises
``ValueError`` naming the field, the allowed range and the value given::

    num_samples: int = bounded(64, ge=4, le=MAX_SAMPLES)          # an integer in [4, 10^6]
    dt: float = bounded(0.04, gt=0, le=1)                          # a finite number in (0, 1]
    noise_sigma: tuple[float, ...] = bounded((0.4, 0.8), length=2, ge=0)
    weights: tuple[float, ...] = bounded((), length=(0, 5), ge=0)  # empty (the defaults) or 5 numbers
    cases: str = bounded("a,b", subset_of=("a", "b", "c"))         # comma-separated names, each known
    rules = (at_most("dt", "max_time_s"),)                          # between fields: a class attribute

Numbers are always finite (a bool is not a number); ``ge`` / ``gt`` / ``le`` / ``lt`` bound a number or every
item of a tuple; ``length`` is a tuple's item count (or the allowed counts), ``min_length`` its least count,
``ordered`` a non-decreasing tuple; ``choices`` the names a ``str`` field (or every item of a tuple of names) may
take, ``subset_of`` the names of a comma-separated ``str`` list. ``seed`` and ``trials`` get ``SHARED`` when
a Config does not declare them. A rule between fields is a :class:`Rule` in the class attribute ``Config.rules``
(not annotated, so not a field); a task's own ``validate(config)`` keeps only what cannot be declared.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

#: seeds are used by torch and numpy generators (numpy needs non-negative 32-bit values; tasks add small offsets)
SEED_LIMIT = 2**31
#: upper bounds of sizes and times: far above any run of the research, low enough that a typo (an extra few
#: zeros) is refused at once instead of exhausting memory or running for days
MAX_TRIALS, MAX_SAMPLES, MAX_HORIZON, MAX_TIME_S, MAX_WEIGHT = 10**6, 10**6, 10**4, 3600.0, 1e9


@dataclass(frozen=True)
class Bounds:
    """What one field accepts (see the module docstring); ``None`` leaves a side open."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    length: int | tuple[int, ...] | None = None
    min_length: int = 0
    ordered: bool = False
    choices: tuple[str, ...] | None = None
    subset_of: tuple[str, ...] | None = None

    def describe(self) -> str:
        """The numeric range as text: ``>= 1``, ``in (0, 1]``, ``> 0`` (empty when unbounded)."""
        low = (self.ge, "[") if self.ge is not None else (self.gt, "(") if self.gt is not None else None
        high = (self.le, "]") if self.le is not None else (self.lt, ")") if self.lt is not None else None
        if low and high:
            return f"in {low[1]}{_text(low[0])}, {_text(high[0])}{high[1]}"
        if low:
            return f"{'>=' if low[1] == '[' else '>'} {_text(low[0])}"
        if high:
            return f"{'<=' if high[1] == ']' else '<'} {_text(high[0])}"
        return ""

    def contains(self, number: float) -> bool:
        """Whether ``number`` is within ``ge`` / ``gt`` / ``le`` / ``lt``."""
        return not (
            (self.ge is not None and number < self.ge)
            or (self.gt is not None and number <= self.gt)
            or (self.le is not None and number > self.le)
            or (self.lt is not None and number >= self.lt)
        )

    @property
    def numeric(self) -> bool:
        """Whether any of ``ge`` / ``gt`` / ``le`` / ``lt`` is set."""
        return any(bound is not None for bound in (self.ge, self.gt, self.le, self.lt))


def _text(bound: float) -> str:
    """A bound as the user would type it: ``1``, ``2147483648``, ``0.5``, ``3.14159``."""
    return str(int(bound)) if float(bound).is_integer() and abs(bound) < 1e16 else f"{bound:g}"


SHARED = {"seed": Bounds(ge=0, lt=SEED_LIMIT), "trials": Bounds(ge=1, le=MAX_TRIALS)}


def bounded(default: Any, **bounds: Any) -> Any:
    """A dataclass field with ``default`` and :class:`Bounds` ``bounds`` in its metadata (a tuple default is
    kept as it is: tuples are immutable)."""
    return dataclasses.field(default=default, metadata={"bounds": Bounds(**bounds)})


@dataclass(frozen=True)
class Rule:
    """A rule between fields: ``predicate(*values of names)`` must hold; ``expected`` says it in words and the
    message names the first field, e.g. ``dt: expected dt <= max_time_s, got dt=0.5, max_time_s=0.2``."""

    names: tuple[str, ...]
    predicate: Callable[..., bool]
    expected: str


def at_most(name: str, bound: str) -> Rule:
    """``name <= bound`` (e.g. a control period within the run it divides)."""
    return Rule((name, bound), lambda value, limit: value <= limit, f"{name} <= {bound}")


def less(name: str, bound: str) -> Rule:
    """``name < bound``."""
    return Rule((name, bound), lambda value, limit: value < limit, f"{name} < {bound}")


#: the torch device of a task that can run on a GPU
DEVICE = Rule(("device",), lambda device: re.fullmatch(r"cpu|cuda(:[0-9]+)?", str(device)) is not None,
              "cpu, cuda or cuda:N")  # fmt: skip


def bounds_of(config_class: type) -> dict[str, Bounds]:
    """The declared bounds of every field of ``config_class`` (``seed`` / ``trials``: ``SHARED`` unless
    declared); fields without bounds are absent."""
    declared = {}
    for field in dataclasses.fields(config_class):
        bounds = field.metadata.get("bounds", SHARED.get(field.name))
        if bounds is not None:
            declared[field.name] = bounds
    return declared


def unbounded_fields(config_class: type) -> list[str]:
    """What a new task must still declare: the ``int`` / ``float`` / tuple-of-numbers fields of ``config_class``
    without numeric bounds and the ``str`` / tuple-of-``str`` fields without choices or a :class:`Rule` (``out``
    excepted; ``bool`` and fields the command line cannot set, such as a ``dict``, need none)."""
    hints = typing.get_type_hints(config_class)
    declared = bounds_of(config_class)
    ruled = {name for rule in getattr(config_class, "rules", ()) for name in rule.names}
    missing = []
    for field in dataclasses.fields(config_class):
        if field.name == "out" or (field.name in ruled and _kind(hints[field.name]) == "str"):
            continue
        kind, bounds = _kind(hints[field.name]), declared.get(field.name)
        if kind in ("int", "float", "numbers") and not (bounds and bounds.numeric):
            missing.append(field.name)
        elif kind in ("str", "names") and not (bounds and (bounds.choices or bounds.subset_of)):
            missing.append(field.name)
    return missing


def check(config: Any) -> None:
    """Raise ``ValueError`` naming the first field of ``config`` outside its declared bounds, then the first
    :class:`Rule` of ``type(config).rules`` that does not hold."""
    hints = typing.get_type_hints(type(config))
    for name, bounds in bounds_of(type(config)).items():
        _check_field(name, getattr(config, name), _kind(hints.get(name, Any)), bounds)
    for rule in getattr(type(config), "rules", ()):
        values = [getattr(config, name) for name in rule.names]
        if not rule.predicate(*values):
            given = ", ".join(f"{name}={value!r}" for name, value in zip(rule.names, values, strict=True))
            raise ValueError(f"{rule.names[0]}: expected {rule.expected}, got {given}")


def _kind(annotation: Any) -> str:
    """``int``, ``float``, ``bool``, ``str``, ``numbers`` (a tuple of numbers), ``names`` (a tuple of str) or
    ``other``; ``X | None`` is ``X``."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        options = [arg for arg in typing.get_args(annotation) if arg is not type(None)]
        annotation = options[0] if len(options) == 1 else Any
    if typing.get_origin(annotation) in (tuple, list):
        items = [arg for arg in typing.get_args(annotation) if arg is not Ellipsis]
        return "names" if items and all(item is str for item in items) else "numbers"
    return {int: "int", float: "float", bool: "bool", str: "str"}.get(annotation, "other")


def _is_number(value: Any, integer: bool) -> bool:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral if integer else numbers.Real):
        return False
    return integer or math.isfinite(value)


def _check_field(name: str, value: Any, kind: str, bounds: Bounds) -> None:
    if kind in ("int", "float"):
        what = "an integer" if kind == "int" else "a finite number"
        if not _is_number(value, kind == "int") or not bounds.contains(value):
            raise ValueError(f"{name}: expected {what} {bounds.describe()}".rstrip() + f", got {value!r}")
    elif kind == "str":
        _check_names(name, value, bounds)
    elif kind in ("numbers", "names"):
        lengths = (bounds.length,) if isinstance(bounds.length, int) else bounds.length
        count = " or ".join(str(length) for length in lengths) if lengths else "any number of"
        item = "finite numbers" if kind == "numbers" else "names"
        if not lengths and bounds.min_length:
            count = f"at least {bounds.min_length}"
        what = f"{count} {item} {bounds.describe()}".rstrip()
        if (
            not isinstance(value, (tuple, list))
            or (lengths and len(value) not in lengths)
            or len(value) < bounds.min_length
        ):
            raise ValueError(f"{name}: expected {what}, got {value!r}")
        for entry in value:
            if kind == "names":
                _check_names(name, entry, bounds)
            elif not _is_number(entry, False) or not bounds.contains(entry):
                raise ValueError(f"{name}: expected {what}, got {value!r}")
        if bounds.ordered and any(a > b for a, b in zip(value[:-1], value[1:], strict=True)):
            raise ValueError(f"{name}: expected (low, high) with low <= high, got {value!r}")


def _check_names(name: str, value: Any, bounds: Bounds) -> None:
    """A name of ``choices``, or a comma-separated list of names of ``subset_of``."""
    if not isinstance(value, str):
        raise ValueError(f"{name}: expected a name, got {value!r}")
    if bounds.choices is not None and value not in bounds.choices:
        raise ValueError(f"{name}: expected one of {', '.join(bounds.choices)}, got {value!r}")
    if bounds.subset_of is not None:
        names = [part for part in value.split(",") if part]
        unknown = [part for part in names if part not in bounds.subset_of]
        if not names or unknown:
            raise ValueError(
                f"{name}: unknown {unknown or names}; expected a comma-separated subset of {list(bounds.subset_of)}"
            )


__all__ = ["Bounds", "Rule", "SHARED", "SEED_LIMIT", "DEVICE", "bounded", "at_most", "less", "bounds_of", "check",
           "unbounded_fields"]  # fmt: skip
