"""``regctl export``: the exported C, compiled and driven through ctypes,
gives the Python runtime's commands on the nonlinear press; the Structured
Text parses with blark (an independent IEC 61131-3 parser); bad input is
refused.

The oracle is the Python run-time controller of the same gains file
(regctl.design.*), which shares no code with the exporter's description,
emitters or the compiled C: the C drives the simulator and the Python
controller is stepped on the very same observations beside it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, embedded_text, with_units

from regctl.cli import main
from regctl.closedloop import at_speed
from regctl.controller import Observation
from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.engine import GainsFileError, controller_from_gains, design, write_gains
from regctl.design.spec import load_design, parse_design
from regctl.export import SUPPORTED, ExportError, export
from regctl.export.native import CompiledController, compile_shared
from regctl.plant import load_plant
from regctl.scenarios import get_scenario
from regctl.simulate import Simulator

if shutil.which("gcc") is None and os.environ.get("REGCTL_REQUIRE_CC"):
    raise RuntimeError("REGCTL_REQUIRE_CC is set but there is no gcc: the export tests need it")
pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

#: designs/*.toml exported (mpc_preview: the line-speed preview's known states)
DESIGNS = ("pid", "smith", "lqr", "mpc", "mpc_preview", "pid_resonant")
TOL = 1e-9  #: m: the commands of the C and of the Python runtime


@pytest.fixture(scope="module")
def press2():
    return load_plant("press2")


@pytest.fixture(scope="module")
def gains(press2, tmp_path_factory) -> dict[str, Path]:
    """Gains files of the repository's designs on press2, designed once."""
    folder = tmp_path_factory.mktemp("gains")
    out = {}
    for name in DESIGNS:
        doc = design(load_design(REPO / "designs" / f"{name}.toml"), press2)
        out[name] = write_gains(doc, folder / f"{name}.json")
    return out


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """``build(gains_file, plant, **export_options)``: the exported C compiled
    once per file and options, loaded from a fresh copy of the library at
    every call (a fresh copy: fresh static storage, as a drive's power-up, for
    OSQP's workspaces)."""
    libs: dict = {}
    root = tmp_path_factory.mktemp("native")
    count = [0]

    def make(gains_file: Path, plant, **kw) -> CompiledController:
        key = (str(gains_file), json.dumps(kw, sort_keys=True))
        if key not in libs:
            folder = root / f"build{len(libs)}"
            res = export(gains_file, plant, "c", folder, **kw)
            lib = compile_shared(res.sources, folder / "lib.so", include=res.include,
                                 vendor=res.vendor_sources)
            libs[key] = (lib, res.program)
        lib, prog = libs[key]
        count[0] += 1
        fresh = root / f"copy{count[0]}.so"
        shutil.copy(lib, fresh)
        return CompiledController(fresh, prog)

    return make


class Shadow:
    """Drives with the compiled C; steps the Python runtime on the same
    observations and records the largest command difference."""

    def __init__(self, native: CompiledController, python):
        self.c, self.py = native, python
        self.sample_time = python.sample_time
        self.diff = 0.0
        self.umax = 0.0
        self.calls = 0
        self.plan_diff = 0.0
        self.designs_used: set[int] = set()

    def reset(self, n_units, speed):
        self.c.reset(n_units, speed)
        self.py.reset(n_units, speed)

    def step(self, obs):
        uc = self.c.step(obs)
        up = np.asarray(self.py.step(obs), float)
        assert np.all(np.isfinite(uc))
        self.diff = max(self.diff, float(np.max(np.abs(uc - up))))
        self.umax = max(self.umax, float(np.max(np.abs(up))))
        self.calls += 1
        if hasattr(self.py, "j"):
            self.designs_used.add(int(self.py.j))
            assert self.c.state.jd == self.py.j
        if getattr(self.py, "_plan", None) is not None and self.c.out.repeat_update:
            H, m = self.py._plan.shape
            plan_c = np.array([[self.c.state.plan[h][i] for i in range(m)] for h in range(H)])
            self.plan_diff = max(self.plan_diff, float(np.max(np.abs(plan_c - self.py._plan))))
        return uc


def _runs(plant):
    step = replace(get_scenario("tension-step"), tension_step_time=4.0)
    return [("tension-step 0.6 m/s", at_speed(step, plant, 0.6), 10.0),
            ("tension-step 1.2 m/s", at_speed(step, plant, 1.2), 10.0),
            # 0.6 -> 1.5 m/s from t = 5 s over 30 s: past 0.75 m/s at 10 s and
            # 1.05 m/s at 20 s, the switches of the 0.3 m/s grids
            ("speed-ramp", get_scenario("speed-ramp"), 22.0)]


@pytest.mark.parametrize("name", DESIGNS)
def test_c_equals_python_in_closed_loop(name, gains, press2, build):
    doc = json.loads(gains[name].read_text())
    switched = False
    for label, sc, duration in _runs(press2):
        native = build(gains[name], press2)
        sh = Shadow(native, controller_from_gains(doc, press2))
        Simulator(press2).run(sc, duration=duration, controller=sh)
        assert sh.calls >= duration / 0.05 - 1
        assert sh.umax > 5e-6, f"{name}, {label}: the loop did nothing to compare"
        assert sh.diff <= TOL, f"{name}, {label}: commands differ by {sh.diff:.3g} m"
        assert sh.plan_diff <= TOL, f"{name}, {label}: QP plans differ by {sh.plan_diff:.3g} m"
        print(f"{name:12s} {label:22s} max |u_C - u_Python| = {sh.diff:.3g} m "
              f"(|u| up to {sh.umax * 1e6:.1f} um), plans {sh.plan_diff:.3g} m")
        switched |= len(sh.designs_used) > 1
    if doc["strategy"] in ("lqr", "mpc"):
        assert switched, "no run crossed a schedule switch"


def test_mpc_fallback_engages_on_forced_failure(gains, press2, build):
    """Capped OSQP iterations: some solves fail; the C falls back exactly as
    the runtime (the second move of the last good plan, else hold)."""
    from regctl.design.mpc import MPCProblem

    settings = {"max_iter": 8}  # press2: 9 of 12 solves converge within 8 iterations
    doc = json.loads(gains["mpc"].read_text())
    native = build(gains["mpc"], press2, osqp_settings=settings)
    py = controller_from_gains(doc, press2)
    py.problems = [MPCProblem(d, horizon=h, stroke=py.limit.stroke, weights=py.w,
                              settings=settings) for d, h in zip(py.designs, py.horizons,
                                                                 strict=True)]
    sh = Shadow(native, py)
    sc = at_speed(replace(get_scenario("tension-step"), tension_step_time=2.0), press2, 0.9)
    Simulator(press2).run(sc, duration=12.0, controller=sh)
    solves = sum(py.statuses.values())
    assert 0 < py.fallbacks < solves, py.statuses
    assert native.out.fallbacks == py.fallbacks
    assert sh.diff <= TOL


def _observations(m: int, n_calls: int, rng) -> list[Observation]:
    """Calls every 0.05 s with a mark of every colour each ~0.8 s, with
    NaN marks, NaN tensions and a NaN line speed mixed in."""
    obs = []
    for c in range(n_calls):
        t = 0.05 * c
        units = [k for k in range(2, m + 2) if c % 16 == (k % 3)]
        err = rng.normal(0, 20e-6, len(units))
        if c in (40, 41, 42):
            err[:] = np.nan  # a mark that arrived but could not be read
        T = 200.0 + rng.normal(0, 2, m + 2)
        if c == 60:
            T[1] = np.nan
        v = np.nan if c == 90 else 1.0 + 0.002 * c
        obs.append(Observation(t=t, mark_unit=np.array(units, int),
                               mark_time=np.full(len(units), t - 0.01),
                               mark_error=err, tensions=T, line_speed=v))
    return obs


@pytest.mark.parametrize("name", ["pid", "smith", "lqr", "pid_resonant"])
def test_nan_inputs_never_reach_the_actuator(name, gains, press2, build):
    doc = json.loads(gains[name].read_text())
    native = build(gains[name], press2)
    py = controller_from_gains(doc, press2)
    native.reset(2, 1.0)
    py.reset(2, 1.0)
    for o in _observations(1, 120, np.random.default_rng(3)):
        uc, up = native.step(o), py.step(o)
        assert np.all(np.isfinite(uc))
        np.testing.assert_allclose(uc, up, rtol=0, atol=TOL)


@pytest.fixture(scope="module")
def press3(tmp_path_factory):
    """Three units (two colours): Kalman rows of missing marks skipped one
    colour at a time."""
    text = with_units(embedded_text("press2"), {1: 0, 2: 1, 3: 2})
    p = tmp_path_factory.mktemp("press3") / "press3.toml"
    p.write_text(text.replace('name = "press2"', 'name = "press3"'))
    return load_plant(p)


@pytest.mark.parametrize("strategy", ["lqr"])
def test_c_equals_python_with_dropped_marks_on_two_colours(strategy, press3, tmp_path, build):
    spec = parse_design({"design": {"name": f"{strategy}3", "strategy": strategy,
                                    "speeds": [0.8, 1.2]},
                         "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7}},
                        "<press3>")
    gains_file = write_gains(design(spec, press3), tmp_path / "g.json")
    native = build(gains_file, press3)
    sh = Shadow(native, controller_from_gains(json.loads(gains_file.read_text()), press3))
    sc = at_speed(replace(get_scenario("mark-dropout"), mark_dropout=0.3), press3, 1.0)
    Simulator(press3).run(sc, duration=15.0, controller=sh, seed=4)
    assert sh.umax > 1e-6
    assert sh.diff <= TOL, f"commands differ by {sh.diff:.3g} m"


# ------------------------------------------------------------ Structured Text
def _blark_parse(text: str):
    blark = pytest.importorskip("blark")
    return blark.parse_source_code(text, fn="export.st")


#: Elements kept of each constant array's initialiser for the parse: blark's
#: Earley parser takes time quadratic in a list's length (40 numbers: 10 s),
#: so the full lists (the LQG's run to 2,500) are checked element by element
#: against blark's own real-literal terminal instead
KEEP = 3


def _shorten(st: str) -> tuple[str, list[str]]:
    elements: list[str] = []

    def cut(mo):
        items = [x.strip() for x in mo.group(2).replace("\n", " ").split(",")]
        elements.extend(items)
        return mo.group(1) + ", ".join(items[:KEEP]) + mo.group(3)

    short = re.sub(r"(:= \[)([^\]]*)(\];)", cut, st)
    return short, elements


def _real_terminal() -> re.Pattern:
    blark = pytest.importorskip("blark")
    grammar = Path(blark.GRAMMAR_FILENAME).read_text()
    mo = re.search(r"^real_literal:.*?/(.+)/\s*$", grammar, re.M)
    return re.compile(mo.group(1))


@pytest.mark.parametrize("name", [
    "smith", "lqr", "pid_resonant",
    # the LQG with the line-speed preview's states (the MPC's filter): the
    # plain LQG's statements and a few more, 50 s of parsing; the PID's file
    # is parsed whole below
    pytest.param("mpc_preview_as_lqr", marks=pytest.mark.slow),
    pytest.param("pid", marks=pytest.mark.slow)])
def test_structured_text_parses_with_blark(name, gains, press2, tmp_path):
    if name == "mpc_preview_as_lqr":
        doc = json.loads(gains["mpc_preview"].read_text())
        doc["strategy"] = "lqr"
        src = tmp_path / "lqr_preview.json"
        src.write_text(json.dumps(doc))
    else:
        src = gains[name]
    res = export(src, press2, "st", tmp_path)
    (st_file,) = res.files
    text = st_file.read_text()
    assert text.count("FUNCTION_BLOCK ") == 1
    short, elements = _shorten(text)
    assert len(elements) > 10
    parsed = _blark_parse(short)
    assert parsed.exception is None, parsed.exception
    real = _real_terminal()
    bad = [x for x in elements if not (re.fullmatch(real, x) or re.fullmatch(r"-?\d+", x))]
    assert not bad, bad[:5]


def test_structured_text_in_full_for_the_pid(gains, press2, tmp_path):
    """The PID's file is small enough to parse as written."""
    (st_file,) = export(gains["pid"], press2, "st", tmp_path).files
    parsed = _blark_parse(st_file.read_text())
    assert parsed.exception is None, parsed.exception


# ------------------------------------------------------------------ bad input
def test_unsupported_pairs_say_which_exist(gains, press2, tmp_path):
    with pytest.raises(ExportError) as err:
        export(gains["mpc"], press2, "st", tmp_path)
    msg = str(err.value)
    for strategy, fmt in SUPPORTED:
        assert f"{strategy}/{fmt}" in msg
    assert not any(tmp_path.iterdir())


def test_ramp_plan_is_refused(press2, tmp_path, gains):
    doc = json.loads(gains["mpc"].read_text())
    doc["ramp_plan"] = {"travel_weight": 0.03, "latency": 0.0, "points": 1}
    f = tmp_path / "plan.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(ExportError, match="ramp plan.*pairs that exist"):
        export(f, press2, "c", tmp_path / "out")


def test_invalid_gains_are_refused_as_simulate_refuses_them(gains, press2, tmp_path, capsys):
    doc = json.loads(gains["pid"].read_text())
    doc["format"] = "something-else"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(GainsFileError, match="not a regctl gains file"):
        export(bad, press2, "c", tmp_path / "out")
    assert main(["export", str(bad), "--format", "c", "--plant", "press2",
                 "--out", str(tmp_path / "out")]) == 1
    assert "bad.json" in capsys.readouterr().err
    assert main(["simulate", "press2", "--controller", str(bad), "--duration", "0.1",
                 "--out", str(tmp_path / "s.csv")]) == 1
    assert not (tmp_path / "out").exists()


def test_gains_for_another_press_are_refused(gains, tmp_path, capsys):
    assert main(["export", str(gains["lqr"]), "--format", "c", "--out", str(tmp_path)]) == 1
    assert "units" in capsys.readouterr().err


def test_cli_writes_the_files(gains, tmp_path, capsys):
    assert main(["export", str(gains["pid"]), "--format", "c", "--plant", "press2",
                 "--out", str(tmp_path)]) == 0
    h = (tmp_path / "regctl_pid.h").read_text()
    assert "void regctl_pid_step(" in h and "0.05 s" in h
    assert "units: SI" in (tmp_path / "regctl_pid.c").read_text()
