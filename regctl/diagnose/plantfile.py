"""Write the augmented plant as TOML text, keeping the user's file as it was.

The diagnosis changes a few keys (``[effects.<id>] enabled/units/params``,
per-unit parameters in the ``[[units]]`` entry of that unit, stiffnesses).
They are edited in the original text line by line, so comments, ordering
and layout survive; a key that was absent is added at the end of its table.
The result is validated by parsing it back with
:func:`regctl.plant.parse_plant` and comparing it with the plant the
diagnosis built.  A plant without a source text is serialised completely
(:func:`plant_to_toml`).
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import PlantFileError
from ..plant import MECHANICAL_DRIVE, Plant, parse_plant

#: Plain (non-array) tables :func:`apply_edits` edits by name.
_PLAIN_TABLES = ("simulation", "web", "unit_defaults", "pull_rolls", "sensor", "line", "motor")

_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-]+)\s*\]\]?\s*(#.*)?$")


def toml_value(value: Any) -> str:
    """A Python value as TOML (floats round-trip exactly)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        text = repr(float(value))
        return text if any(c in text for c in ".eEn") else text + ".0"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def source_text(plant: Plant) -> str | None:
    """The text the plant was loaded from, if it can still be read."""
    src = plant.source
    m = re.fullmatch(r"<embedded (\w+)>", src)
    if m:
        try:
            return resources.files("regctl.data").joinpath(f"{m.group(1)}.toml").read_text(
                "utf-8")
        except (FileNotFoundError, OSError):
            return None
    p = Path(src)
    if p.is_file():
        try:
            return p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            return None
    return None


def _split_comment(rest: str) -> tuple[str, str]:
    """Split 'value   # comment' outside of strings."""
    quote = None
    for i, ch in enumerate(rest):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return rest[:i].rstrip(), rest[i:]
    return rest.rstrip(), ""


class TomlText:
    """A TOML document as lines, with its tables located."""

    def __init__(self, text: str):
        self.lines = text.splitlines()

    def tables(self) -> list[tuple[str, bool, int, int]]:
        """(name, is_array_entry, first line, end line exclusive) of every table."""
        heads = []
        for i, line in enumerate(self.lines):
            m = _HEADER.match(line)
            if m:
                heads.append((m.group(2), m.group(1) == "[[", i))
        out = []
        for j, (name, arr, i) in enumerate(heads):
            end = heads[j + 1][2] if j + 1 < len(heads) else len(self.lines)
            out.append((name, arr, i, end))
        return out

    def _find_key(self, start: int, end: int, key: str) -> int | None:
        pat = re.compile(rf"^\s*{re.escape(key)}\s*=")
        for i in range(start + 1, end):
            if pat.match(self.lines[i]):
                return i
        return None

    def get(self, start: int, end: int, key: str) -> str | None:
        i = self._find_key(start, end, key)
        if i is None:
            return None
        value, _ = _split_comment(self.lines[i].split("=", 1)[1])
        return value.strip()

    def set(self, start: int, end: int, key: str, value: Any, note: str) -> None:
        """Set ``key`` in the table spanning [start, end)."""
        i = self._find_key(start, end, key)
        if i is not None:
            line = self.lines[i]
            head, rest = line.split("=", 1)
            _, comment = _split_comment(rest)
            new = f"{head.rstrip()} = {toml_value(value)}"
            if comment:
                column = len(line) - len(comment)  # keep the comment where it was
                new = (new.ljust(column) if len(new) < column else new + "  ") + comment \
                    + f" [{note}]"
            else:
                new += f"  # {note}"
            self.lines[i] = new
            return
        j = end
        while j - 1 > start and not self.lines[j - 1].strip():
            j -= 1
        self.lines.insert(j, f"{key} = {toml_value(value)}  # {note}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def apply_edits(text: str, edits: list[tuple[str, str, Any]], plant: Plant,
                note: str = "regctl diagnose") -> str:
    """Apply ``(section, key, value)`` edits to the TOML ``text``.

    ``section`` is ``"effects.<id>"``, ``"unit <k>"`` (the ``[[units]]`` entry
    with ``number = k``), a plain table (``"simulation"``, ``"web"``,
    ``"unit_defaults"``, ``"pull_rolls"``, ``"sensor"``, ``"line"``, ``"motor"``) or
    ``"stiffness scale"`` (multiply every ``shaft_stiffness``/``gearbox_stiffness``
    by ``value``).
    """
    doc = TomlText(text)
    n = plant.n_units
    for section, key, value in edits:
        tables = doc.tables()
        if section.startswith("effects."):
            hit = [t for t in tables if t[0] == section and not t[1]]
            if not hit:
                raise PlantFileError(f"{plant.source}: no table [{section}] to edit")
            _, _, s, e = hit[0]
            if key == "units":
                value = "all" if list(value) == list(range(1, n + 1)) else [int(v) for v in value]
            doc.set(s, e, key, value, note)
        elif section.startswith("unit "):
            k = int(section.split()[1])
            hit = [t for t in tables if t[0] == "units" and t[1]
                   and doc.get(t[2], t[3], "number") == str(k)]
            if not hit:
                raise PlantFileError(f"{plant.source}: no [[units]] entry with number = {k}")
            _, _, s, e = hit[0]
            doc.set(s, e, key, value, note)
        elif section in _PLAIN_TABLES:  # required tables of every plant file
            hit = [t for t in tables if t[0] == section and not t[1]]
            if not hit:
                raise PlantFileError(f"{plant.source}: no table [{section}] to edit")
            _, _, s, e = hit[0]
            doc.set(s, e, key, value, note)
        elif section == "stiffness scale":
            for name, _arr, s, e in tables:
                if name in ("effects.shaft_compliance", "unit_defaults", "units"):
                    for k2 in ("shaft_stiffness", "gearbox_stiffness"):
                        old = doc.get(s, e, k2)
                        if old is not None:
                            doc.set(s, e, k2, float(tomllib.loads(f"x = {old}")["x"]) * value,
                                    note)
        else:
            raise ValueError(f"unknown edit section {section!r}")
    return doc.text()


def _equal_plants(a: Plant, b: Plant) -> bool:
    return dataclasses.replace(a, source=b.source) == b


def plant_to_toml(plant: Plant) -> str:
    """A complete TOML file for ``plant`` (used when no source text exists)."""
    out = [f"# {plant.name}: written by regctl diagnose", ""]
    out.append(f"name = {toml_value(plant.name)}")
    out.append(f"description = {toml_value(plant.description)}")

    def table(title: str, obj: Any, skip: tuple[str, ...] = ()) -> None:
        out.append("")
        out.append(f"[{title}]")
        for f in dataclasses.fields(obj):
            if f.name in skip or "rule" not in f.metadata:
                continue
            out.append(f"{f.name} = {toml_value(getattr(obj, f.name))}")

    table("line", plant.line)
    table("web", plant.web)
    table("motor", plant.motor)
    table("pull_rolls", plant.pull_rolls)
    for u in plant.units:
        out.append("")
        out.append("[[units]]")
        for f in dataclasses.fields(u):
            if "rule" in f.metadata:
                out.append(f"{f.name} = {toml_value(getattr(u, f.name))}")
    for eid, eff in plant.effects.items():
        out.append("")
        out.append(f"[effects.{eid}]")
        out.append(f"enabled = {toml_value(eff.enabled)}")
        units = list(eff.units)
        out.append("units = " + ('"all"' if units == list(range(1, plant.n_units + 1))
                                 else toml_value(units)))
        if eff.params is not None:
            for f in dataclasses.fields(eff.params):
                if "rule" in f.metadata:
                    out.append(f"{f.name} = {toml_value(getattr(eff.params, f.name))}")
        if eid == "shaft_compliance":
            u1 = plant.unit(1)
            out.append(f"shaft_stiffness = {toml_value(u1.shaft_stiffness)}")
            out.append(f"gearbox_stiffness = {toml_value(u1.gearbox_stiffness)}")
    table("sensor", plant.sensor)
    table("simulation", plant.simulation)
    table("registration", plant.registration)
    if plant.electronic or plant.drive != MECHANICAL_DRIVE:
        table("drive", plant.drive)
        if plant.servo is not None:  # the servo keys live in [drive] too
            out.extend(f"{f.name} = {toml_value(getattr(plant.servo, f.name))}"
                       for f in dataclasses.fields(plant.servo) if "rule" in f.metadata)
    if plant.cooling is not None:
        out += ["", "[cooling]", "enabled = true",
                f"spans = {toml_value(list(plant.cooling.spans))}"]
        out.extend(f"{f.name} = {toml_value(getattr(plant.cooling.params, f.name))}"
                   for f in dataclasses.fields(plant.cooling.params) if "rule" in f.metadata)
    return "\n".join(out) + "\n"


def updated_plant_text(original: Plant, updated: Plant, edits: list[tuple[str, str, Any]],
                       header: list[str], text: str | None = None) -> tuple[str, str]:
    """TOML text of ``updated``, by editing the user's text where possible.

    Returns
    -------
    (text, how)
        ``how`` is ``"edited"`` (the user's file with the keys changed) or
        ``"serialised"`` (no usable source text: a complete new file).

    Raises
    ------
    PlantFileError
        The written text does not load back to ``updated``.
    """
    base = text if text is not None else source_text(original)
    how = "edited"
    if base is not None:
        try:
            same = _equal_plants(parse_plant(tomllib.loads(base), original.source), original)
        except (PlantFileError, tomllib.TOMLDecodeError):
            same = False
        if not same:
            base = None
    if base is None:
        new = plant_to_toml(updated)
        how = "serialised"
    else:
        new = apply_edits(base, edits, original)
    new = "".join(f"# {h}\n" for h in header) + new
    back = parse_plant(tomllib.loads(new), "<plant_updated.toml>")
    if not _equal_plants(back, updated):
        if how == "edited":  # e.g. a per-unit override hid a default: write it all out
            new = "".join(f"# {h}\n" for h in header) + plant_to_toml(updated)
            back = parse_plant(tomllib.loads(new), "<plant_updated.toml>")
            how = "serialised"
        if not _equal_plants(back, updated):
            raise PlantFileError("plant_updated.toml does not load back to the diagnosed "
                                 "plant (a bug in regctl.diagnose.plantfile)")
    return new, how
