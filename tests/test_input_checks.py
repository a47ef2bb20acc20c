"""Issue 22, sections 3 and 4: no silent nonsense, no traceback, clear messages.

Every refusal is checked through the command line in-process
(:func:`regctl.cli.main`): a non-zero exit, one line on stderr that names the
file or option, the field, what was expected and what was found, and no
traceback.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import edit, embedded_text

from regctl.cli import main
from regctl.diagnose import read_measured
from regctl.plant import load_plant
from regctl.plausible import PLAUSIBLE
from regctl.scenarios import get_scenario
from regctl.simulate import Simulator
from regctl.validated import rules_of

#: the schema checker of the issues (tests/test_cli.py uses it the same way)
CHECKER = Path("/work/shared/tools/check_outputs.py")


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def refused(capsys, *argv: str) -> str:
    """Run a command that must be refused; return its one-line message."""
    code, out, err = run(capsys, *argv)
    assert code != 0, out
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"regctl {argv[0]}: error: "), err
    return lines[0]


def csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ============================================================ 3. silent nonsense
# ---------------------------------------------------------- marks are events
@pytest.mark.parametrize("output_dt, duration", [("2.0", "20"), ("10", "5"), ("0.01", "5")])
def test_every_mark_reaches_the_csv_at_its_own_instant(tmp_path, capsys, output_dt, duration):
    out = tmp_path / "s.csv"
    code, stdout, err = run(capsys, "simulate", "press2", "--output-dt", output_dt,
                            "--duration", duration, "--out", str(out))
    assert code == 0, err
    # the oracle: the same run's marks, from the simulator itself
    plant = load_plant("press2")
    res = Simulator(plant).run(get_scenario("steady"), duration=float(duration), seed=0,
                               output_dt=float(output_dt))
    tk, ek = res.marks[2]
    counted = int(stdout.splitlines()[3].split()[-1])  # the summary's "marks" column
    assert counted == len(tk) >= 4
    rows = csv_rows(out)
    t = np.array([float(r["t"]) for r in rows])
    marked = [(float(r["t"]), float(r["e_2"])) for r in rows if r["e_2"]]
    assert len(marked) == len(tk)
    for (t_row, e_row), t_mark, e_mark in zip(marked, tk, ek, strict=True):
        assert t_row == pytest.approx(t_mark, rel=1e-11, abs=1e-12)
        assert e_row == pytest.approx(e_mark, rel=1e-9, abs=1e-15)
    # the grid is still there, complete, and time increases
    dt = float(output_dt)
    on_grid = np.abs(t / dt - np.rint(t / dt)) < 1e-9
    assert on_grid.sum() == math.floor(float(duration) / dt + 1e-9) + 1
    assert np.all(np.diff(t) > 0)


def test_marks_written_between_grid_rows_are_read_back_by_diagnose(tmp_path, capsys):
    out = tmp_path / "m.csv"
    code, _, err = run(capsys, "simulate", "press2", "--output-dt", "0.05", "--duration", "70",
                       "--out", str(out))
    assert code == 0, err
    plant = load_plant("press2")
    res = Simulator(plant).run(get_scenario("steady"), duration=70.0, seed=0, output_dt=0.05)
    data = read_measured(out, plant)
    assert data.dt == pytest.approx(0.05, rel=1e-9)
    assert not any("not uniform" in n for n in data.notes), data.notes
    assert len(data.t) == 1401
    tk, ek = data.marks[2]
    assert np.allclose(tk + data.t0, res.marks[2][0], rtol=0, atol=1e-9)
    assert np.allclose(ek, res.marks[2][1], rtol=1e-9, atol=0)
    # continuous signals on the sample grid are the file's grid rows
    grid = [r for r in csv_rows(out) if not r["e_2"]]
    assert data.speed[1] == pytest.approx(float(grid[1]["v"]), rel=1e-9)


@pytest.mark.skipif(not CHECKER.is_file(), reason="the issues' schema checker is not here")
def test_simulate_output_with_mark_rows_passes_the_schema_checker(tmp_path, capsys):
    import subprocess
    import sys

    out = tmp_path / "k.csv"
    assert run(capsys, "simulate", "press2", "--output-dt", "2", "--duration", "10",
               "--out", str(out))[0] == 0
    check = subprocess.run([sys.executable, str(CHECKER), "simulate", str(out), "2"],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stdout


# ---------------------------------------------------------- implausible for the unit
PLANT_MISTAKES = [
    ("nominal_speed = 1.0", "nominal_speed = 60.0", "line.nominal_speed", "m/min"),
    ("max_speed = 1.5", "max_speed = 90.0", "line.max_speed", "m/min"),
    ("thickness = 0.5e-3", "thickness = 0.5", "web.thickness", "looks like mm"),
    ("thickness = 0.5e-3", "thickness = 500.0", "web.thickness", "looks like um"),
    ("width = 2.0               # m", "width = 2000.0 # m", "web.width", "looks like mm"),
    ("modulus = 1.5e9", "modulus = 1500.0", "web.modulus", "looks like MPa"),
    ("infeed_tension = 600.0", "infeed_tension = 0.6", "line.infeed_tension", "looks like kN"),
    ("infeed_span_length = 3.0", "infeed_span_length = 3000.0",
     "pull_rolls.infeed_span_length", "looks like mm"),
    ("cylinder_radius = 0.15 ", "cylinder_radius = 150.0 ", "unit_defaults.cylinder_radius",
     "looks like mm"),
    ("impression_radius = 0.10", "impression_radius = 100.0",
     "unit_defaults.impression_radius", "looks like mm"),
    ("span_repeats = 5 ", "span_repeats = 5000 ", "unit_defaults.span_repeats",
     "a span length of"),
]


@pytest.mark.parametrize("old, new, key, mistake", PLANT_MISTAKES,
                         ids=[m[1].split("=")[0].strip() + "=" + m[1].split("=")[1].split()[0]
                              for m in PLANT_MISTAKES])
def test_plant_values_implausible_for_their_unit_are_refused(tmp_path, capsys, old, new, key,
                                                             mistake):
    path = tmp_path / "p.toml"
    path.write_text(edit(embedded_text("press2"), (old, new)))
    msg = refused(capsys, "simulate", str(path), "--out", str(tmp_path / "x.csv"))
    value = new.split("=")[1].split()[0]
    assert f"{path}: key '{key}'" in msg and f"= {float(value)!r}" in msg or value in msg
    assert "expected" in msg and "found" in msg and mistake in msg
    assert not (tmp_path / "x.csv").exists()


DESIGN = ('[design]\nname = "p"\nstrategy = "pid"\nspeeds = [0.6, 1.2]\n'
          "[robustness]\nms_max = 1.6\npm_min = 45.0\n")


@pytest.mark.parametrize("old, new, key, mistake", [
    ("speeds = [0.6, 1.2]", "speeds = [36.0, 72.0]", "design.speeds", "m/min"),
    ("pm_min = 45.0", "pm_min = 0.785", "robustness.pm_min", "looks like rad"),
])
def test_design_values_implausible_for_their_unit_are_refused(tmp_path, capsys, old, new, key,
                                                              mistake):
    path = tmp_path / "d.toml"
    path.write_text(edit(DESIGN, (old, new)))
    msg = refused(capsys, "design", str(path), "--plant", "press2",
                  "--out", str(tmp_path / "g.json"))
    assert f"{path}: key '{key}'" in msg and "expected" in msg and mistake in msg


def test_every_plausibility_rule_names_a_range_of_the_one_table():
    from regctl import plant as plant_module

    used = set()
    for cls in (plant_module.LineParams, plant_module.WebParams, plant_module.PullRollParams,
                plant_module.UnitParams):
        used |= {r.plausible for r in rules_of(cls).values() if r.plausible}
    assert used <= set(PLAUSIBLE) and len(used) >= 7
    for pl in ("press2", "press8"):  # the shipped presses are plausible, value by value
        p = load_plant(pl)
        assert PLAUSIBLE["line_speed"].problem(p.line.max_speed) is None
        assert PLAUSIBLE["web_thickness"].problem(p.web.thickness) is None
        assert all(PLAUSIBLE["cylinder_radius"].problem(u.cylinder_radius) is None
                   for u in p.units)
    # the edges of a range are inside it; just beyond is not
    rng = PLAUSIBLE["web_thickness"]
    assert rng.problem(rng.hi) is None and rng.problem(rng.hi * 1.01) is not None
    assert PLAUSIBLE["phase_margin"].problem(0.0) is None  # 0: no target


# ---------------------------------------------------------- trim names the suspects
def test_a_singular_trim_names_the_parameters_most_likely_responsible(tmp_path, capsys):
    path = tmp_path / "geared.toml"
    path.write_text(edit(embedded_text("press2"), ("gear_ratio = 2.0 ", "gear_ratio = 1e20 ")))
    msg = refused(capsys, "simulate", str(path), "--duration", "1",
                  "--out", str(tmp_path / "x.csv"))
    assert "singular Jacobian" in msg
    assert "gear_ratio of units 1, 2 = 1e+20" in msg and "press8: 2" in msg


# ============================================================ 4. tracebacks and messages
@pytest.mark.parametrize("option, value", [("--output-dt", "1e-9"), ("--duration", "1e12"),
                                           ("--warmup", "1e9")])
def test_runs_too_large_for_memory_are_refused_with_the_figure(tmp_path, capsys, option, value):
    msg = refused(capsys, "simulate", "press2", option, value, "--out", str(tmp_path / "x.csv"))
    assert "of memory" in msg and "of CSV" in msg and "this machine's limit is" in msg
    assert any(u in msg for u in (" TB ", " PB ", " EB "))
    assert not (tmp_path / "x.csv").exists()


@pytest.fixture(scope="module")
def record(tmp_path_factory) -> Path:
    """A valid 70 s record of press2 (the diagnosis needs 60 s)."""
    out = tmp_path_factory.mktemp("record") / "r.csv"
    assert main(["simulate", "press2", "--duration", "70", "--output-dt", "0.05",
                 "--out", str(out)]) == 0
    return out


def test_a_csv_padded_with_nul_bytes_is_named(tmp_path, capsys, record):
    bad = tmp_path / "padded.csv"
    text = record.read_bytes()
    bad.write_bytes(text + b"\0" * 300_000)  # beyond the csv module's field limit
    msg = refused(capsys, "diagnose", str(bad), "--plant", "press2",
                  "--out", str(tmp_path / "d"))
    assert f"{bad}: line " in msg and f"NUL bytes (the first at byte {len(text)})" in msg
    assert "expected a text CSV" in msg


def test_an_output_folder_that_is_a_file_is_named_before_computing(tmp_path, capsys):
    blocker = tmp_path / "notes.txt"
    blocker.write_text("mine\n")
    msg = refused(capsys, "simulate", "press2", "--out", str(blocker / "x.csv"))
    assert f"{blocker} is a file, not a folder" in msg
    assert blocker.read_text() == "mine\n"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs a folder nobody can write")
@pytest.mark.parametrize("argv", [
    ("simulate", "press2", "--out", "/proc/regctl-out/x.csv"),
    ("linearize", "press2", "--speeds", "1.0", "--out", "/proc/regctl-out/l.json"),
    ("diagnose", "m.csv", "--out", "/proc/regctl-out"),
    ("synth", "--effect", "none", "--out", "/proc/regctl-out/s.csv"),
    ("compare", "--designs", "designs/pid.toml", "--out", "/proc/regctl-out"),
    ("export", "g.json", "--format", "c", "--out", "/proc/regctl-out"),
])
def test_an_unwritable_output_folder_is_named_before_computing(capsys, argv):
    msg = refused(capsys, *argv)
    assert "cannot write into the folder /proc" in msg and "nothing was computed" in msg


def test_diagnose_bootstrap_zero_says_what_is_expected(tmp_path, capsys, record):
    msg = refused(capsys, "diagnose", str(record), "--plant", "press2", "--bootstrap", "0",
                  "--out", str(tmp_path / "d"))
    assert "--bootstrap 0: expected an integer >= 20" in msg
    assert not (tmp_path / "d").exists()


def test_a_utf8_bom_in_the_csv_header_is_accepted(tmp_path, record):
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + record.read_bytes())
    plant = load_plant("press2")
    a, b = read_measured(record, plant), read_measured(bom, plant)
    assert np.array_equal(a.t, b.t) and np.array_equal(a.speed, b.speed)
    assert all(np.array_equal(a.marks[k][0], b.marks[k][0]) for k in a.marks)


def test_a_utf8_bom_in_a_plant_file_is_accepted(tmp_path, capsys):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + embedded_text("press2").encode())
    with_bom, plain = load_plant(path), load_plant("press2")
    assert (with_bom.line, with_bom.web, with_bom.units) == (plain.line, plain.web, plain.units)
    code, out, err = run(capsys, "simulate", str(path), "--duration", "0.5",
                         "--out", str(tmp_path / "x.csv"))
    assert code == 0, err


def test_time_in_milliseconds_is_named(tmp_path, capsys, record):
    rows = csv_rows(record)
    ms = tmp_path / "ms.csv"
    with open(ms, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({**r, "t": f"{1e3 * float(r['t']):.12g}"})
    msg = refused(capsys, "diagnose", str(ms), "--plant", "press2",
                  "--out", str(tmp_path / "d"))
    assert f"{ms}: column 't'" in msg and "looks like milliseconds" in msg
    assert "divide t by 1000" in msg


def test_a_design_file_without_its_design_table_says_so(tmp_path, capsys):
    path = tmp_path / "flat.toml"
    path.write_text('name = "p"\nstrategy = "pid"\ndescription = "x"\nspeeds = [1.0]\n')
    msg = refused(capsys, "design", str(path), "--plant", "press2",
                  "--out", str(tmp_path / "g.json"))
    assert f"{path}: missing table [design]" in msg
    assert "found description, name, speeds, strategy at the top level" in msg
    assert "'.description'" not in msg


@pytest.mark.parametrize("option, value, expected", [
    ("--mismatch", "-3", "--mismatch -3: expected a relative parameter mismatch in [0, 1)"),
    ("--mismatch", "1.5", "--mismatch 1.5: expected a relative parameter mismatch in [0, 1)"),
    ("--duration", "0", "--duration = 0: expected a positive number of seconds"),
    ("--duration", "nan", "--duration = nan: expected a positive number of seconds"),
])
def test_synth_arguments_say_what_is_expected(tmp_path, capsys, option, value, expected):
    msg = refused(capsys, "synth", "--plant", "press2", "--effect", "none", option, value,
                  "--out", str(tmp_path / "s.csv"))
    assert expected in msg
    assert not (tmp_path / "s.csv").exists()
