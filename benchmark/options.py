"""The one parser of settings given as text (`--set key=value`): protocol fields, dataset and
model options.

A model declares its options as {name: Option(kind, ...)} (types, ranges, enumerations);
`parse_options` turns the `--set MODEL.key=value` texts into typed values or raises one
BenchError naming the option, the value and what was expected. The runner calls it for every
model before any data is loaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from benchmark.errors import BenchError

TRUE, FALSE = ("1", "true", "yes"), ("0", "false", "no")


def parse_scalar(text: Any, kind: type) -> Any:
    """`text` as `kind` (bool, int, float or str); ValueError saying what was expected.

    Non-text values are checked, not converted (an int is accepted where a float is expected).
    """
    if not isinstance(text, str):
        if kind is float and isinstance(text, int | float) and not isinstance(text, bool):
            return float(text)
        if isinstance(text, kind) and not (kind is int and isinstance(text, bool)):
            return text
        raise ValueError(f"expected {_kind_name(kind)}")
    value = text.strip()
    if kind is bool:
        if value.lower() in TRUE:
            return True
        if value.lower() in FALSE:
            return False
        raise ValueError("expected true or false")
    if kind is int:
        try:
            return int(value)
        except ValueError:
            raise ValueError("expected an integer") from None
    if kind is float:
        try:
            number = float(value)
        except ValueError:
            raise ValueError("expected a number") from None
        if not math.isfinite(number):
            raise ValueError("expected a finite number")
        return number
    return value


def _kind_name(kind: type) -> str:
    return {bool: "true or false", int: "an integer", float: "a number", str: "a text"}.get(kind, kind.__name__)


@dataclass(frozen=True)
class Option:
    """One declared option: its type, an optional closed range [low, high] (open at `low` when
    `above` is set: value > low), an enumeration `choices`, and whether 'none' means None."""

    kind: type
    low: float | None = None
    high: float | None = None
    above: bool = False
    choices: tuple | None = None
    none: bool = False
    help: str = ""

    def parse(self, value: Any) -> Any:
        """The typed value of `value`; ValueError saying what was expected."""
        if self.none and (value is None or (isinstance(value, str) and value.strip().lower() == "none")):
            return None
        parsed = parse_scalar(value, self.kind)
        if self.choices is not None and parsed not in self.choices:
            raise ValueError(f"expected one of {', '.join(str(c) for c in self.choices)}")
        if self.kind in (int, float):
            if isinstance(parsed, float) and not math.isfinite(parsed):
                raise ValueError("expected a finite number")
            if self.low is not None and (parsed <= self.low if self.above else parsed < self.low):
                raise ValueError(f"expected {self.describe()}")
            if self.high is not None and parsed > self.high:
                raise ValueError(f"expected {self.describe()}")
        return parsed

    def describe(self) -> str:
        name = _kind_name(self.kind)
        if self.choices is not None:
            return f"one of {', '.join(str(c) for c in self.choices)}"
        def show(v):
            return str(int(v)) if self.kind is int else f"{v:g}"

        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.above else '>='} {show(self.low)}")
        if self.high is not None:
            parts.append(f"<= {show(self.high)}")
        text = f"{name} {' and '.join(parts)}" if parts else name
        return text + (" or none" if self.none else "")


def parse_options(owner: str, declared: dict[str, Option], given: dict) -> dict:
    """{key: typed value} of the `given` options; BenchError for an unknown key or a bad value."""
    out = {}
    for key, value in given.items():
        if key not in declared:
            valid = ", ".join(sorted(declared)) or "none (it takes no options)"
            raise BenchError(f"{owner}: unknown option '{key}'; valid options: {valid}")
        try:
            out[key] = declared[key].parse(value)
        except ValueError as exc:
            raise BenchError(f"{owner}: option {key}={value}: {exc}") from None
    return out


def option_for_default(default: Any) -> Option:
    """The Option of an undeclared key, typed by its default (None: a text that may be none)."""
    if default is None:
        return Option(str, none=True)
    for kind in (bool, int, float):
        if isinstance(default, kind):
            return Option(kind)
    return Option(str)
