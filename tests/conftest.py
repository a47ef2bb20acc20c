"""Shared fixtures: the text of the small test press and writers of modified copies."""

from __future__ import annotations

import os

# single-threaded BLAS before numpy loads (see regctl/__init__.py)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from collections.abc import Callable  # noqa: E402
from importlib import resources  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

#: The repository root (tests/ sits in it).
REPO = Path(__file__).resolve().parents[1]


def embedded_text(name: str) -> str:
    """Text of an embedded press definition (``regctl/data/<name>.toml``)."""
    return resources.files("regctl.data").joinpath(f"{name}.toml").read_text("utf-8")


def edit(text: str, *edits: tuple[str, str]) -> str:
    """Apply ``(old, new)`` replacements, each of which must match exactly once,
    so that a test cannot silently test the unmodified file."""
    for old, new in edits:
        count = text.count(old)
        if count != 1:
            raise AssertionError(f"edit target {old!r} occurs {count} times, expected once")
        text = text.replace(old, new)
    return text


def drop_section(text: str, header: str) -> str:
    """Remove the table ``header`` (e.g. ``"[sensor]"``) up to the next table."""
    lines = text.splitlines(keepends=True)
    start = next(i for i, ln in enumerate(lines) if ln.strip() == header)
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("[")),
               len(lines))
    return "".join(lines[:start] + lines[end:])


def units_block(parents: dict[int, int]) -> str:
    """``[[units]]`` entries for units 1..N hanging from ``parents[k]``."""
    return "".join(f'[[units]]\nnumber = {k}\nlabel = "u{k}"\nparent = {p}\n'
                   f"crank_phase = {0.3 * k:.1f}\n" for k, p in sorted(parents.items()))


def with_units(text: str, parents: dict[int, int]) -> str:
    """press text with its [[units]] entries replaced by those of ``parents``."""
    start = text.index("\n[[units]]\n") + 1
    end = text.index("\n[effects.") + 1
    return text[:start] + units_block(parents) + "\n" + text[end:]


@pytest.fixture(scope="session")
def plant_text() -> str:
    """The text of press2.toml (2 units, fast to simulate)."""
    return embedded_text("press2")


@pytest.fixture
def write_plant(tmp_path: Path, plant_text: str) -> Callable[..., Path]:
    """Write a copy of press2.toml, changed by ``(old, new)`` edits or replaced
    by ``text``, into ``tmp_path``; returns its path."""

    def write(*edits: tuple[str, str], text: str | None = None,
              name: str = "press.toml") -> Path:
        path = tmp_path / name
        path.write_text(edit(plant_text if text is None else text, *edits), encoding="utf-8")
        return path

    return write


#: The grid speeds of the press2 designs the control tests share [m/s].
DESIGN_SPEEDS = [0.6, 1.2]


def spec_for(strategy: str, **rob):
    """A design spec of ``strategy`` on :data:`DESIGN_SPEEDS` (Ms <= 2,
    phase margin >= 30 deg, gain margin >= 1.7, plus ``rob``)."""
    from regctl.design.spec import parse_design

    data = {"design": {"name": strategy, "strategy": strategy, "speeds": DESIGN_SPEEDS},
            "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7, **rob}}
    return parse_design(data, f"<test {strategy}>")


@pytest.fixture(scope="session")
def press2_plant():
    """press2 (embedded), loaded once per session."""
    from regctl.plant import load_plant

    return load_plant("press2")


@pytest.fixture(scope="session")
def press2_docs(press2_plant) -> dict:
    """Every strategy designed on press2 with :func:`spec_for` (about 3 s in
    all), shared by the design tests and the independent checks.  Tests must
    not change them (deep-copy first)."""
    from regctl.design import strategies  # noqa: F401 - registers the strategies
    from regctl.design.engine import REGISTRY, design

    return {s: design(spec_for(s), press2_plant) for s in REGISTRY}


@pytest.fixture(scope="session")
def press2_independent(press2_plant, press2_docs) -> dict:
    """Per strategy, per grid speed of :func:`press2_docs`: the linear plant,
    the frequencies, the loop-at-a-time transfers, their python-control
    margins and the closed-loop poles, all from the oracles of
    ``tests/oracles.py`` (about 3 s in all)."""
    import oracles

    from regctl.linearize import per_repeat_plant

    out = {}
    for strategy, doc in press2_docs.items():
        if strategy not in ("pid", "smith", "lqr", "mpc"):  # what the oracles model
            continue
        rows = []
        for i, entry in enumerate(doc["schedule"]):
            lp = per_repeat_plant(press2_plant, entry["speed"])
            modes = (oracles.observer_matrices(entry)[0],) if "K" in entry else ()
            w = oracles.resolved_grid(lp.dt, lp.A, *modes)
            loops = oracles.entry_loops(doc, i, lp, w)
            rows.append({"speed": entry["speed"], "lp": lp, "w": w, "loops": loops,
                         "margins": {k: oracles.margins(L, w) for k, L in loops.items()},
                         "poles": oracles.closed_loop_poles(doc, i, lp)})
        out[strategy] = rows
    return out
