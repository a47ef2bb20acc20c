"""The ``regctl`` command line: help, ``simulate`` outputs, error paths, atomic writes."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from regctl import __version__
from regctl.cli import main

#: the schema checker of the issues: beside the repository, or the workplace's
CHECKER = next((c for c in (REPO.parent / "shared" / "tools" / "check_outputs.py",
                            Path("/work/shared/tools/check_outputs.py")) if c.is_file()),
               REPO.parent / "shared" / "tools" / "check_outputs.py")
SCRIPT = Path(sys.executable).parent / "regctl"


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ----------------------------------------------------------- help
def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: regctl" in out and "simulate" in out


def test_simulate_help_lists_its_options(capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for option in ("--scenario", "--scenario-file", "--duration", "--seed", "--output-dt",
                   "--out", "PLANT".lower()):
        assert option in out


def test_no_command_prints_help(capsys):
    code, out, _ = run(capsys)
    assert code == 2 and "usage: regctl" in out


@pytest.mark.skipif(not SCRIPT.exists(), reason="console script not installed beside python")
def test_installed_console_script():
    help_run = subprocess.run([SCRIPT, "simulate", "--help"], capture_output=True, text=True)
    assert help_run.returncode == 0 and "--scenario-file" in help_run.stdout
    bad = subprocess.run([SCRIPT, "simulate", "press2", "--duration", "-5"],
                         capture_output=True, text=True)
    assert bad.returncode == 1
    assert bad.stderr.strip() == ("regctl simulate: error: --duration = -5: expected a "
                                  "positive number of seconds")


# ----------------------------------------------------------- a simulation
@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """``regctl simulate press2 --duration 5 --out <tmp>/x.csv`` (run once)."""
    out = tmp_path_factory.mktemp("simulate") / "x.csv"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["simulate", "press2", "--duration", "5", "--out", str(out)])
    assert code == 0
    return out, stdout.getvalue()


def test_simulate_output_passes_the_schema_checker(simulated):
    if not CHECKER.exists():
        pytest.skip(f"schema checker {CHECKER} not found beside the repository")
    out, _ = simulated
    check = subprocess.run([sys.executable, str(CHECKER), "simulate", str(out), "2"],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stdout
    assert check.stdout.strip() == "ok"


def test_simulate_csv_content(simulated):
    out, stdout = simulated
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["t"]) for r in rows])
    # the 0.01 s grid, and a row at each register mark read between two of its instants
    grid = np.abs(t / 0.01 - np.rint(t / 0.01)) < 1e-6
    assert grid.sum() == 501 and np.allclose(np.diff(t[grid]), 0.01)
    assert t[-1] == pytest.approx(5.0) and np.all(np.diff(t) > 0)
    assert all(r["e_2"] != "" for r, g in zip(rows, grid, strict=True) if not g)
    v = np.array([float(r["v"]) for r in rows])
    assert np.allclose(v, 1.0, atol=1e-3)  # press2's nominal speed [m/s]
    marks = [r["e_2"] for r in rows if r["e_2"] != ""]
    # one mark per repeat: 5 s at 1 m/s over a 0.9425 m circumference
    assert 4 <= len(marks) <= 6
    assert all(r["etrue_2"] != "" for r in rows)
    assert f"wrote {out}" in stdout and "press2" in stdout


def test_simulate_sidecar_json(simulated):
    out, _ = simulated
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["plant"] == "press2" and meta["scenario"] == "steady"
    assert meta["seed"] == 0 and meta["regctl_version"] == __version__
    assert meta["units"]["t"] == "s" and meta["units"]["T_0"] == "N"
    assert meta["duration_s"] == pytest.approx(5.0)


def test_simulate_leaves_no_temporary_files(simulated):
    out, _ = simulated
    assert sorted(os.listdir(out.parent)) == ["x.csv", "x.json"]


def test_simulate_user_scenario_and_seed(tmp_path, capsys):
    scen = tmp_path / "mine.toml"
    scen.write_text('[scenario.short]\ndescription = "2 s at 80 % of max"\nduration = 2.0\n'
                    "speed = 0.8\n")
    out = tmp_path / "short.csv"
    code, stdout, err = run(capsys, "simulate", "press2", "--scenario-file", str(scen),
                            "--scenario", "short", "--seed", "3", "--output-dt", "0.05",
                            "--out", str(out))
    assert code == 0, err
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["scenario"] == "short" and meta["seed"] == 3
    # the sidecar records what ran, not only the name
    params = meta["scenario_parameters"]
    assert params["duration"] == 2.0 and params["speed"] == 0.8 and params["ramp_to"] is None
    assert "name" not in params and "description" not in params
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    # 41 grid rows and one row per register mark read between them
    assert len(rows) == 41 + meta["mark_rows"] and meta["mark_rows"] >= 2
    assert float(rows[-1]["v"]) == pytest.approx(0.8 * 1.5, rel=1e-3)


# ----------------------------------------------------------- error paths
def _bad_scenario_file(tmp: Path) -> str:
    path = tmp / "bad_scenarios.toml"
    path.write_text("[scenario.x]\nduration = 5.0\nramp = { strat = 1.0, duration = 2.0 }\n")
    return str(path)


def _bad_plant_file(tmp: Path, plant_text: str) -> str:
    path = tmp / "bad_press.toml"
    path.write_text(plant_text.replace("modulus = 1.5e9", "modulus = 0.0"))
    return str(path)


def _fast_scenario_file(tmp: Path, speed: float) -> str:
    path = tmp / "fast.toml"
    path.write_text(f"[scenario.fast]\nduration = 1.0\nspeed = {speed}\n")
    return str(path)


@pytest.mark.parametrize(("make_args", "message"), [
    (lambda tmp, text: [str(tmp / "nope.toml")], "nope.toml: no such plant file"),
    (lambda tmp, text: ["press2", "--scenario", "warp-speed"], "unknown scenario 'warp-speed'"),
    (lambda tmp, text: ["press2", "--scenario", "stedy"], "did you mean 'steady'"),
    (lambda tmp, text: ["press2", "--scenario-file", _bad_scenario_file(tmp), "--scenario",
                        "x"], "unknown key 'scenario.x.ramp.strat' = 1.0"),
    (lambda tmp, text: ["press2", "--scenario-file", str(tmp / "none.toml")],
     "none.toml: no such scenario file"),
    (lambda tmp, text: ["press2", "--duration", "-5"],
     "--duration = -5: expected a positive number of seconds"),
    (lambda tmp, text: ["press2", "--duration", "nan"], "--duration = nan"),
    (lambda tmp, text: ["press2", "--output-dt", "0"], "--output-dt = 0"),
    (lambda tmp, text: ["press2", "--seed", "-1"], "--seed = -1: expected an integer >= 0"),
    (lambda tmp, text: [_bad_plant_file(tmp, text)], "key 'web.modulus' = 0.0"),
    (lambda tmp, text: ["press2", "--scenario-file", _fast_scenario_file(tmp, 2.0),
                        "--scenario", "fast"], "outside the operating range"),
])
def test_simulate_error_exits_1_with_one_line(tmp_path, capsys, plant_text, make_args,
                                              message):
    out = tmp_path / "precious.csv"
    out.write_text("written by the user\n")
    code, stdout, err = run(capsys, "simulate", *make_args(tmp_path, plant_text),
                            "--out", str(out))
    assert code == 1
    assert err.startswith("regctl simulate: error: ") and err.endswith("\n")
    assert err.count("\n") == 1 and "Traceback" not in err
    assert message in err
    assert out.read_text() == "written by the user\n"  # nothing overwritten
    assert not out.with_suffix(".json").exists()


@pytest.mark.parametrize("target", ["plant", "sidecar_is_the_gains", "json", "directory"])
def test_simulate_refuses_to_overwrite_inputs(tmp_path, capsys, plant_text, target):
    plant = tmp_path / "mine.toml"
    plant.write_text(plant_text)
    gains = tmp_path / "gains.json"  # e.g. written by a later 'regctl design'
    gains.write_text("{}\n")
    out = {"plant": plant, "sidecar_is_the_gains": tmp_path / "gains.csv",
           "json": tmp_path / "x.json", "directory": tmp_path}[target]
    code, _, err = run(capsys, "simulate", str(plant), "--duration", "1", "--controller",
                       str(gains), "--out", str(out))
    assert code == 1 and err.count("\n") == 1 and f"--out {out}" in err
    assert plant.read_text() == plant_text and gains.read_text() == "{}\n"
    assert sorted(os.listdir(tmp_path)) == ["gains.json", "mine.toml"]


def test_simulate_with_a_designed_controller(tmp_path, capsys):
    gains = tmp_path / "gains.json"
    code, _, err = run(capsys, "design", str(REPO / "designs" / "pid.toml"), "--plant", "press2",
                       "--out", str(gains))
    assert code == 0, err
    code, out, err = run(capsys, "simulate", "press2", "--scenario", "tension-step",
                         "--duration", "20", "--controller", str(gains),
                         "--out", str(tmp_path / "cl.csv"))
    assert code == 0, err
    import csv

    with open(tmp_path / "cl.csv", newline="") as f:
        u = [float(r["u_2"]) for r in csv.DictReader(f)]
    assert max(abs(v) for v in u) > 0  # the compensator moved
    # with a warm-up the record starts on the scenario's clock, the
    # controller already running (its command is not zero at t = 0)
    code, out, err = run(capsys, "simulate", "press2", "--scenario", "tension-step",
                         "--duration", "12", "--warmup", "15", "--controller", str(gains),
                         "--out", str(tmp_path / "w.csv"))
    assert code == 0, err
    assert "after 15.0 s of warm-up" in out
    with open(tmp_path / "w.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert float(rows[0]["t"]) == 0.0 and float(rows[-1]["t"]) == pytest.approx(12.0)
    assert json.loads((tmp_path / "w.json").read_text())["info"]["warmup_s"] == 15.0


def test_simulate_rejects_a_file_that_is_not_a_gains_file(tmp_path, capsys):
    gains = tmp_path / "gains.json"
    gains.write_text("{}")
    code, _, err = run(capsys, "simulate", "press2", "--controller", str(gains),
                       "--out", str(tmp_path / "x.csv"))
    assert code == 1 and err.count("\n") == 1 and "not a regctl gains file" in err


# ----------------------------------------------------------- atomic output
def test_simulate_replaces_an_existing_output_only_on_success(tmp_path, capsys, monkeypatch):
    import regctl.simulate

    out = tmp_path / "x.csv"
    # an earlier output of regctl (only such a pair is ever replaced)
    code, _, err = run(capsys, "simulate", "press2", "--duration", "0.5", "--out", str(out))
    assert code == 0, err
    old_csv, old_json = out.read_text(), out.with_suffix(".json").read_text()

    def disk_full(f, cols, rows):
        f.write(",".join(cols) + "\n")  # half a file, then the disk is full
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(regctl.simulate, "_write_csv", disk_full)
        code, _, err = run(capsys, "simulate", "press2", "--duration", "1", "--out", str(out))
    assert code == 1 and err.count("\n") == 1 and "No space left on device" in err
    assert out.read_text() == old_csv
    assert out.with_suffix(".json").read_text() == old_json
    assert sorted(os.listdir(tmp_path)) == ["x.csv", "x.json"]  # no temporary file left

    code, _, err = run(capsys, "simulate", "press2", "--duration", "1", "--out", str(out))
    assert code == 0, err
    assert out.read_text().startswith("t,v,")
    assert json.loads(out.with_suffix(".json").read_text())["plant"] == "press2"
    assert sorted(os.listdir(tmp_path)) == ["x.csv", "x.json"]


def test_compare_runs_a_user_scenario(tmp_path, capsys):
    """``compare --scenario-file``: a user's scenario (here an announced
    ramp) is run beside the named built-in ones and written like them; a
    user scenario named like a built-in one is refused (the targets are the
    built-ins')."""
    scen = tmp_path / "mine.toml"
    scen.write_text('[scenario.announced]\nduration = 12.0\nspeed = 0.4\n'
                    "ramp = { start = 4.0, duration = 6.0, to = 0.6, notice = 3.0 }\n")
    out = tmp_path / "cmp"
    design_file = REPO / "designs" / "pid.toml"
    code, stdout, err = run(capsys, "compare", "press2", "--designs", str(design_file),
                            "--scenario-file", str(scen), "--scenarios", "announced",
                            "--warmup", "2", "--out", str(out))
    assert code == 0, err
    rows = json.loads((out / "comparison.json").read_text())["rows"]
    assert {r["scenario"] for r in rows} == {"announced"}
    assert {r["strategy"] for r in rows} == {"open-loop", "pid"}
    if CHECKER.is_file():
        done = subprocess.run([sys.executable, str(CHECKER), "compare", str(out)],
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr
    scen.write_text('[scenario.speed-ramp]\nduration = 12.0\nspeed = 0.4\n'
                    "ramp = { start = 4.0, duration = 6.0, to = 0.6, notice = 3.0 }\n")
    code, _, err = run(capsys, "compare", "press2", "--designs", str(design_file),
                       "--scenario-file", str(scen), "--out", str(tmp_path / "cmp2"))
    assert code == 1 and "has the name of a built-in one" in err
    assert len(err.strip().splitlines()) == 1


def test_compare_validates_every_design_on_the_other_registration_model(tmp_path, capsys):
    """``compare --cross-model``: the same gains also run on the press under
    the other registration model; rows say which, the targets of each are
    kept apart, and the printout gives both with their intervals."""
    from regctl.closedloop import other_registration_model, registration_label
    from regctl.plant import load_plant

    p2 = load_plant("press2")
    assert registration_label(p2) == "eq19"
    other = other_registration_model(p2)
    assert registration_label(other) == "material"
    assert registration_label(other_registration_model(other)) == "eq19"

    out = tmp_path / "cmp"
    code, stdout, err = run(capsys, "compare", "press2", "--designs",
                            str(REPO / "designs" / "pid.toml"), "--scenarios", "tension-step",
                            "--speeds", "1.0", "--seeds", "0,1", "--warmup", "2",
                            "--cross-model", "--out", str(out))
    assert code == 0, err
    doc = json.loads((out / "comparison.json").read_text())
    models = {(r["strategy"], r["press_model"], r["seed"]) for r in doc["rows"]}
    assert models == {(s, m, sd) for s in ("open-loop", "pid") for m in ("eq19", "material")
                      for sd in (0, 1)}
    assert doc["press_model"] == "eq19" and doc["cross_model"]["press_model"] == "material"
    a = doc["targets"]["peak_reduction"]["tension-step"]["figures"]["pid"]["mean"]
    b = doc["cross_model"]["targets"]["peak_reduction"]["tension-step"]["figures"]["pid"]["mean"]
    assert a["n"] == b["n"] == 2 and a["mean"] != b["mean"]
    assert "on eq19" in stdout and "on material" in stdout and "(n = 2)" in stdout
    assert "registered open loop" in stdout
