"""Property: a damaged input file is run or refused, never a traceback.

Hypothesis draws damage to valid plant, scenario, design and gains files
(removed and renamed keys, wrong types, NaN and infinities, out-of-range
values, values in swapped units: x1000, /1000, x60, x1e6) and each command
that reads the file either succeeds or exits non-zero with one line on
stderr that names the file and holds no traceback.  Anything else escaping
:func:`regctl.cli.main` (a ``KeyError``, a ``TypeError``) fails the test.

CI-cheap: the commands run in-process on press2 with 0.2 s simulations; a
design file that loads is not designed (the design itself takes seconds),
only parsed by :func:`regctl.design.spec.load_design`.  Derandomized with a
bounded number of examples, so every run draws the same files.
"""

from __future__ import annotations

import copy
import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from conftest import embedded_text
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

from regctl.cli import main
from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.engine import _jsonable, design
from regctl.design.spec import load_design, parse_design
from regctl.errors import RegctlError
from regctl.plant import load_plant

REPO = Path(__file__).resolve().parents[1]

def cheap(examples: int) -> settings:
    """Derandomized (the same files every run), no deadline, ``examples`` at most."""
    return settings(max_examples=examples, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])

#: A user's scenario file using every key (short: a 0.2 s run is enough to
#: reach every check that the run itself makes).
SCENARIO = {"scenario": {"fast-ramp": {
    "description": "a ramp with everything on", "duration": 2.0, "speed": 0.5,
    "ramp": {"start": 0.5, "duration": 1.0, "to": 0.9, "notice": 0.2},
    "tension_step": {"time": 0.5, "size": 0.05},
    "tension_noise": {"rms": 0.01, "corner": 0.2},
    "splice": {"time": 0.5, "depth": 0.1},
    "mark_dropout": 0.1, "start": "registered"}}}


# ------------------------------------------------------------------- writing
def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def _aot(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def to_toml(doc: dict, prefix: tuple[str, ...] = ()) -> str:
    """TOML text of ``doc`` (tables as [headers], lists of tables as [[headers]])."""
    out = [f"{_key(k)} = {_value(v)}" for k, v in doc.items()
           if not isinstance(v, dict) and not _aot(v)]
    for k, v in doc.items():
        name = ".".join(_key(p) for p in (*prefix, k))
        if isinstance(v, dict):
            out.append(f"\n[{name}]")
            out.append(to_toml(v, (*prefix, k)))
        elif _aot(v):
            for item in v:
                out.append(f"\n[[{name}]]")
                out.append(to_toml(item, (*prefix, k)))
    return "\n".join(x for x in out if x)


# ------------------------------------------------------------------- damaging
def _paths(doc: Any, here: tuple = ()) -> list[tuple]:
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc)
    for k, v in items:
        out.append((*here, k))
        if isinstance(v, (dict, list)):
            out += _paths(v, (*here, k))
    return out


def _parent(doc: Any, path: tuple) -> Any:
    for k in path[:-1]:
        doc = doc[k]
    return doc


#: the kinds of damage and the factors of the numeric ones
WRONG_TYPES = ["text", [1.0, "a"], {"x": 1.0}, True, 3]
NONFINITE = [math.nan, math.inf, -math.inf]
OUT_OF_RANGE = [-1.0, 0.0, 1e6, 1e-6, -1e9]
SWAPPED_UNITS = [1000.0, 0.001, 60.0, 1e6, 1.0 / 60.0]


@st.composite
def damaged(draw, valid: dict, *, json_only: bool = False) -> tuple[dict, list[str]]:
    """``valid`` with 1-3 damages; also what was done, for the failure report."""
    doc = copy.deepcopy(valid)
    done = []
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, key = _parent(doc, path), path[-1]
        old = parent[key]
        numeric = isinstance(old, (int, float)) and not isinstance(old, bool)
        kinds = ["remove", "wrong type"] + (["rename"] if isinstance(parent, dict) else [])
        if numeric:
            kinds += ["non-finite", "out of range", "swapped units"]
        kind = draw(st.sampled_from(kinds))
        if kind == "remove":
            del parent[key]
        elif kind == "rename":
            new = draw(st.sampled_from([key + "s", key.upper(), key[:-1] or "x"]))
            parent[new] = parent.pop(key)
        elif kind == "wrong type":
            choices = [w for w in WRONG_TYPES if type(w) is not type(old)]
            if json_only:
                choices.append(None)
            parent[key] = copy.deepcopy(draw(st.sampled_from(choices)))
        elif kind == "non-finite":
            parent[key] = draw(st.sampled_from(NONFINITE))
        elif kind == "out of range":
            parent[key] = old * draw(st.sampled_from(OUT_OF_RANGE))
        else:
            parent[key] = old * draw(st.sampled_from(SWAPPED_UNITS))
        done.append(f"{kind} at {'.'.join(map(str, path))}")
    return doc, done


# ------------------------------------------------------------------- judging
def answered(capsys, path: Path, *argv: str, why: list[str]) -> int:
    """Run ``regctl argv``: success, or a one-line refusal naming ``path``."""
    code = main(list(argv))
    cap = capsys.readouterr()
    if code != 0:
        err = cap.err.strip()
        assert "Traceback" not in cap.err + cap.out, (why, cap.err)
        assert len(err.splitlines()) == 1, (why, cap.err)
        assert str(path) in err, (why, err)
    if currently_in_test_context():  # the split, in --hypothesis-show-statistics
        event("refused" if code else "ran")
    return code


def _fresh(tmp_path: Path, name: str) -> Path:
    """A path in a new folder per example (hypothesis reuses tmp_path)."""
    n = len(list(tmp_path.iterdir()))
    d = tmp_path / f"ex{n}"
    d.mkdir()
    return d / name


# ---------------------------------------------------------------------- plants
PLANT = tomllib.loads(embedded_text("press2"))


@cheap(60)
@given(case=damaged(PLANT))
def test_a_damaged_plant_file_is_run_or_refused(tmp_path, capsys, case):
    doc, why = case
    path = _fresh(tmp_path, "plant.toml")
    path.write_text(to_toml(doc))
    answered(capsys, path, "simulate", str(path), "--duration", "0.2", "--out",
             str(path.with_name("run.csv")), why=why)


# -------------------------------------------------------------------- scenarios
@cheap(60)
@given(case=damaged(SCENARIO))
def test_a_damaged_scenario_file_is_run_or_refused(tmp_path, capsys, case):
    doc, why = case
    path = _fresh(tmp_path, "scenarios.toml")
    path.write_text(to_toml(doc))
    names = list(doc.get("scenario", {})) if isinstance(doc.get("scenario"), dict) else []
    answered(capsys, path, "simulate", "press2", "--scenario-file", str(path), "--scenario",
             names[0] if names else "fast-ramp", "--duration", "0.2", "--out",
             str(path.with_name("run.csv")), why=why)


# ---------------------------------------------------------------------- designs
DESIGNS = {p.stem: tomllib.loads(p.read_text()) for p in sorted((REPO / "designs")
                                                                .glob("*.toml"))}


@cheap(60)
@given(name=st.sampled_from(sorted(DESIGNS)), data=st.data())
def test_a_damaged_design_file_is_parsed_or_refused(tmp_path, capsys, name, data):
    doc, why = data.draw(damaged(DESIGNS[name]))
    path = _fresh(tmp_path, f"{name}.toml")
    path.write_text(to_toml(doc))
    try:
        load_design(path)
        event("parsed")
    except (RegctlError, ValueError) as err:
        assert str(path) in str(err), (why, str(err))
        # and the command says the same in one line, before any design work
        code = answered(capsys, path, "design", str(path), "--plant", "press2", "--out",
                        str(path.with_name("gains.json")), why=why)
        assert code != 0


# ------------------------------------------------------------------------ gains
@pytest.fixture(scope="module")
def gains_doc() -> dict:
    spec = parse_design({"design": {"name": "pid", "strategy": "pid", "speeds": [0.6, 1.2]}},
                        "<damaged-files pid>")
    return json.loads(json.dumps(_jsonable(design(spec, load_plant("press2")))))


def test_the_undamaged_gains_file_runs(tmp_path, capsys, gains_doc):
    path = tmp_path / "gains.json"
    path.write_text(json.dumps(gains_doc))
    assert answered(capsys, path, "simulate", "press2", "--controller", str(path),
                    "--duration", "0.2", "--out", str(tmp_path / "run.csv"), why=[]) == 0


@cheap(60)
@given(data=st.data())
def test_a_damaged_gains_file_is_run_or_refused(tmp_path, capsys, gains_doc, data):
    doc, why = data.draw(damaged(gains_doc, json_only=True))
    path = _fresh(tmp_path, "gains.json")
    path.write_text(json.dumps(doc))
    answered(capsys, path, "simulate", "press2", "--controller", str(path), "--duration",
             "0.2", "--out", str(path.with_name("run.csv")), why=why)
