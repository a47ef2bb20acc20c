"""Validated parameter records: one declaration per field, checked everywhere.

A parameter dataclass declares each field with :func:`param` (type,
physical unit, admissible range, the physical reason); :class:`Validated`
checks every such field, and the class's cross-field rules, in
``__post_init__``, so a file reader and a programmatic
``dataclasses.replace`` apply the same rule.  :class:`Rule` also words what
a valid value looks like, for error messages that name the expectation.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

from .errors import PlantFileError


class NoDefault:
    """The default of a required parameter (absent from a file: an error)."""

    def __repr__(self) -> str:
        return "<required>"


REQUIRED: Any = NoDefault()


def _fmt(x: float) -> str:
    if x == math.pi / 2:
        return "pi/2"
    return f"{x:g}"


def toml_type(value: Any) -> str:
    """The TOML name of a value's type, for 'found ...' messages."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, numbers.Integral):
        return "an integer"
    if isinstance(value, numbers.Real):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "a table"
    return f"a {type(value).__name__}"


def show(value: Any) -> str:
    """``repr`` of a value, shortened for one-line messages."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


@dataclass(frozen=True)
class Rule:
    """Type, physical unit and admissible range of one parameter."""

    kind: type
    unit: str = "-"
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    why: str = ""  #: the physical reason, shown after the expectation
    default: Any = REQUIRED  #: value when the key is absent from the file
    choices: tuple[str, ...] = ()  #: the admissible strings of a ``str`` parameter (any if empty)
    #: key of :data:`regctl.plausible.PLAUSIBLE`: the file readers also refuse a value
    #: outside that range (a unit mistake); programmatic values are not checked
    plausible: str = ""

    def expected(self) -> str:
        """What a valid value looks like, in words."""
        if self.kind is bool:
            return "true or false"
        if self.kind is str:
            if self.choices:
                return "one of " + ", ".join(repr(c) for c in self.choices) + (
                    f" ({self.why})" if self.why else "")
            return "a string"
        noun = "an integer" if self.kind is int else "a number"
        lo = (f"> {_fmt(self.gt)}" if self.gt is not None
              else f">= {_fmt(self.ge)}" if self.ge is not None else "")
        hi = (f"< {_fmt(self.lt)}" if self.lt is not None
              else f"<= {_fmt(self.le)}" if self.le is not None else "")
        if lo and hi:
            left = "(" if self.gt is not None else "["
            right = ")" if self.lt is not None else "]"
            text = f"{noun} in {left}{lo[2:].strip()}, {hi[2:].strip()}{right}"
        elif lo or hi:
            text = f"{noun} {lo or hi}"
        else:
            text = "a finite number" if self.kind is float else noun
        if self.unit != "-":
            text += f" [{self.unit}]"
        if self.why:
            text += f" ({self.why})"
        return text

    def problem(self, value: Any) -> str | None:
        """``None`` if ``value`` is admissible, else what is wrong with it
        (``"found a string"`` for a wrong type, ``""`` when out of range)."""
        if self.kind is bool or self.kind is str:
            if not isinstance(value, self.kind):
                return f"found {toml_type(value)}"
            if self.choices and value not in self.choices:
                return ""
            return None
        if isinstance(value, bool):
            return "found a boolean"
        if self.kind is int:
            if not isinstance(value, numbers.Integral):
                return f"found {toml_type(value)}"
        elif not isinstance(value, numbers.Real):
            return f"found {toml_type(value)}"
        x = float(value)
        if not math.isfinite(x):
            return "found a non-finite number"
        if ((self.gt is not None and not x > self.gt)
                or (self.ge is not None and not x >= self.ge)
                or (self.lt is not None and not x < self.lt)
                or (self.le is not None and not x <= self.le)):
            return ""
        return None

    def convert(self, value: Any) -> Any:
        """The value in its Python type (TOML integers become floats)."""
        if self.kind is float:
            return float(value)
        if self.kind is int:
            return int(value)
        return value


def param(kind: type = float, unit: str = "-", **rule: Any) -> Any:
    """A dataclass field carrying its :class:`Rule` (and no default)."""
    return field(metadata={"rule": Rule(kind, unit, **rule)})


def rules_of(cls: type) -> dict[str, Rule]:
    return {f.name: f.metadata["rule"] for f in dataclasses.fields(cls) if "rule" in f.metadata}


class Validated:
    """Mixin: check every ruled field, then the cross-field rules, on construction."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        values = {}
        for key, rule in rules_of(type(self)).items():
            value = getattr(self, key)
            found = rule.problem(value)
            if found is not None:
                raise PlantFileError(
                    f"{name}.{key} = {show(value)}: expected {rule.expected()}"
                    + (f", {found}" if found else ""))
            value = rule.convert(value)
            object.__setattr__(self, key, value)
            values[key] = value
        bad = self._cross_check(values)
        if bad is not None:
            key, expected = bad
            raise PlantFileError(f"{name}.{key} = {show(values[key])}: expected {expected}")

    @staticmethod
    def _cross_check(values: dict[str, Any]) -> tuple[str, str] | None:
        """Rules between fields: ``(offending key, expectation)`` or ``None``."""
        return None
