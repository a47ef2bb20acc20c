"""A gains file is a safety-relevant input (issue 22, section 2).

Real gains files are designed once per module on press2 with the design API
and then damaged the ways the issue lists; every damaged file must be refused
through the command line (``regctl simulate --controller`` and ``regctl
export``) with exit code 1, one line naming the file and the key, and no
traceback.  ``--allow-other-plant`` lets a file designed on another plant run
and is recorded.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, edit, embedded_text

from regctl.cli import main
from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.engine import design, write_gains
from regctl.design.spec import load_design, parse_design
from regctl.plant import load_plant
from regctl.registration import COMPENSATOR_CHANNEL_SIGN


@pytest.fixture(scope="module")
def press2():
    return load_plant("press2")


def _small_spec(strategy: str):
    return parse_design({"design": {"name": strategy, "strategy": strategy,
                                    "speeds": [0.6, 1.2]}},
                        f"<test {strategy}>")


@pytest.fixture(scope="module")
def docs(press2) -> dict[str, dict]:
    """Gains documents of press2 (two grid speeds: cheap), by strategy."""
    return {s: json.loads(json.dumps(_as_json(design(_small_spec(s), press2))))
            for s in ("pid", "smith", "lqr")}


def _as_json(doc: dict) -> dict:
    from regctl.design.engine import _jsonable

    return _jsonable(doc)


def _write(tmp_path: Path, doc: dict, name: str = "gains.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(doc, indent=1))
    return path


def _simulate(capsys, tmp_path: Path, gains: Path, *extra: str, plant: str = "press2"):
    code = main(["simulate", plant, "--controller", str(gains), "--duration", "0.5",
                 "--out", str(tmp_path / "run.csv"), *extra])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _refused(capsys, tmp_path: Path, doc: dict, *needles: str) -> str:
    """The damaged ``doc`` is refused by simulate and by export, naming the file."""
    path = _write(tmp_path, doc, "damaged.json")
    code, _, err = _simulate(capsys, tmp_path, path)
    assert code == 1, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert f"{path}:" in err, err
    for n in needles:
        assert n in err, err
    assert not (tmp_path / "run.csv").exists()
    code = main(["export", str(path), "--format", "c", "--plant", "press2",
                 "--out", str(tmp_path / "exported")])
    err_export = capsys.readouterr().err
    assert code == 1 and err_export.count("\n") == 1 and f"{path}:" in err_export
    assert not (tmp_path / "exported").exists()
    return err


def _loops(doc: dict):
    for entry in doc["schedule"]:
        yield from entry["loops"].values()


# ------------------------------------------------------------ the channel sign
def test_the_channel_sign_is_the_linearisations(press2):
    """Oracle independent of the constant: the static gain of the
    linearised u_2 -> e_2 channel (the DC gain of the per-repeat plant)."""
    from regctl.linearize import Linearizer

    lp = Linearizer(press2).linearize(0.9, per_repeat=True)
    ss = lp.siso(2)
    A, B, C, D = (np.asarray(m, float) for m in (ss.A, ss.B, ss.C, ss.D))
    dc = float((C @ np.linalg.solve(np.eye(A.shape[0]) - A, B) + D)[0, 0])
    assert math.copysign(1.0, dc) == COMPENSATOR_CHANNEL_SIGN
    assert dc == pytest.approx(COMPENSATOR_CHANNEL_SIGN, rel=0.05)  # a move dl shifts by -dl


def test_designed_gains_carry_the_channel_sign(docs):
    for loop in _loops(docs["pid"]):
        assert loop["kp"] * COMPENSATOR_CHANNEL_SIGN >= 0
        assert loop["ki"] * COMPENSATOR_CHANNEL_SIGN > 0


# ------------------------------------------------------------ the examples
def test_valid_file_runs_and_is_recorded(docs, tmp_path, capsys):
    path = _write(tmp_path, docs["pid"])
    code, _, err = _simulate(capsys, tmp_path, path)
    assert code == 0, err
    assert "warning" not in err
    rec = json.loads((tmp_path / "run.json").read_text())["gains_file"]
    assert rec["path"] == str(path)
    assert rec["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert rec["other_plant"] is False and rec["designed_for_plant"] == "press2"


def test_nan_kp_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    for loop in _loops(doc):
        loop["kp"] = float("nan")  # json.dumps writes NaN, which JSON readers accept
    _refused(capsys, tmp_path, doc, "schedule[0].loops.2.kp", "non-finite")


def test_nan_as_the_string_regctl_writes_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["schedule"][1]["loops"]["2"]["ki"] = "nan"
    _refused(capsys, tmp_path, doc, "schedule[1].loops.2.ki", "non-finite")


def test_null_ki_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    for loop in _loops(doc):
        loop["ki"] = None
    _refused(capsys, tmp_path, doc, "schedule[0].loops.2.ki", "found null")


def test_gains_as_strings_are_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    for loop in _loops(doc):
        loop["kp"] = str(loop["kp"])
    _refused(capsys, tmp_path, doc, "schedule[0].loops.2.kp", "found a string",
             "expected a finite number")


@pytest.mark.parametrize("key", ["kp", "ki"])
def test_a_flipped_sign_is_refused(docs, tmp_path, capsys, key):
    doc = copy.deepcopy(docs["pid"])
    loop = doc["schedule"][0]["loops"]["2"]
    loop[key] = -loop[key]
    _refused(capsys, tmp_path, doc, f"schedule[0].loops.2.{key}", "opposite sign",
             "positive feedback")


def test_a_flipped_sign_in_a_smith_predictor_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["smith"])
    loop = doc["schedule"][1]["loops"]["2"]
    loop["kp"] = -loop["kp"]
    _refused(capsys, tmp_path, doc, "schedule[1].loops.2.kp", "opposite sign")


def test_zero_integral_gain_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["schedule"][0]["loops"]["2"]["ki"] = 0.0
    _refused(capsys, tmp_path, doc, "schedule[0].loops.2.ki", "no integral action")


def test_an_integer_beyond_any_float_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["schedule"][0]["loops"]["2"]["kp"] = -(10 ** 400)  # an integer literal in the JSON
    _refused(capsys, tmp_path, doc, "schedule[0].loops.2.kp", "too large for any float")


def test_an_implausible_magnitude_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["schedule"][0]["loops"]["2"]["kp"] = -1e6
    _refused(capsys, tmp_path, doc, "schedule[0].loops.2.kp", "-1000000.0", "<= 10 m/m")


def test_speeds_times_100_are_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    for entry in doc["schedule"]:
        entry["speed"] *= 100
    doc["speeds_m_per_s"] = [100 * v for v in doc["speeds_m_per_s"]]
    _refused(capsys, tmp_path, doc, "schedule[0].speed", "operating range [0.3, 1.5] m/s")


def test_speed_grid_disagreeing_with_its_list_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["speeds_m_per_s"][1] = 1.0
    _refused(capsys, tmp_path, doc, "speeds_m_per_s[1]")


def test_a_renamed_plant_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["plant"] = "press9"
    _refused(capsys, tmp_path, doc, "'press9'", "--allow-other-plant")


def test_a_zeroed_fingerprint_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["provenance"]["plant_fingerprint"] = "0" * 16
    _refused(capsys, tmp_path, doc, "fingerprint '0000000000000000'", "--allow-other-plant")


def test_gains_of_another_plant_with_as_many_units_are_refused(tmp_path, capsys):
    """Designed on a press2 whose first span is longer (same name, same
    number of units): only the fingerprint tells them apart."""
    text = edit(embedded_text("press2"), ("span_repeats = 5 ", "span_repeats = 6 "))
    other = tmp_path / "other.toml"
    other.write_text(text)
    other_plant = load_plant(other)
    assert other_plant.name == "press2" and other_plant.n_units == 2
    gains = write_gains(design(_small_spec("lqr"), other_plant), tmp_path / "other.json")
    code, _, err = _simulate(capsys, tmp_path, gains)
    assert code == 1 and err.count("\n") == 1 and "Traceback" not in err
    assert "fingerprint" in err and "--allow-other-plant" in err and str(gains) in err
    # the same file on its own plant, even from a copy elsewhere, runs
    copy_dir = tmp_path / "elsewhere"
    copy_dir.mkdir()
    (copy_dir / "same.toml").write_text(text)
    code, _, err = _simulate(capsys, tmp_path, gains, plant=str(copy_dir / "same.toml"))
    assert code == 0, err


def test_a_missing_schedule_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    del doc["schedule"]
    _refused(capsys, tmp_path, doc, "missing key 'schedule'")


def test_a_renamed_loop_key_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    loops = doc["schedule"][0]["loops"]
    loops["3"] = loops.pop("2")
    _refused(capsys, tmp_path, doc, "missing key 'schedule[0].loops.2'", "'3'")


def test_a_renamed_gain_key_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    loop = doc["schedule"][0]["loops"]["2"]
    loop["k_p"] = loop.pop("kp")
    _refused(capsys, tmp_path, doc, "missing key 'schedule[0].loops.2.kp'", "'k_p'")


def test_another_format_version_is_refused(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["format"] = "regctl-gains-2"
    _refused(capsys, tmp_path, doc, "'regctl-gains-2'", "'regctl-gains-1'")


@pytest.mark.parametrize(("damage", "needle"), [
    (lambda e: e["K"][0].__setitem__(3, "0.1"), "schedule[0].K[0][3]"),
    (lambda e: e["K"][0].pop(), "schedule[0].K[0]"),
    (lambda e: e["A"][2].__setitem__(2, float("inf")), "schedule[0].A[2][2]"),
    (lambda e: e.pop("P_kf"), "missing key 'schedule[0].P_kf'"),
    (lambda e: e["dims"].__setitem__("u", 3), "schedule[0].dims.u"),
    (lambda e: e["tension_operating_point_N"].__setitem__(0, -5.0),
     "schedule[0].tension_operating_point_N[0]"),
])
def test_damaged_coupled_designs_are_refused(docs, tmp_path, capsys, damage, needle):
    doc = copy.deepcopy(docs["lqr"])
    damage(doc["schedule"][0])
    _refused(capsys, tmp_path, doc, needle)


# ------------------------------------------------------------ --allow-other-plant
def test_allow_other_plant_runs_and_is_recorded(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["provenance"]["plant_fingerprint"] = "0" * 16
    doc["plant"] = "press9"
    path = _write(tmp_path, doc)
    code, _, err = _simulate(capsys, tmp_path, path, "--allow-other-plant")
    assert code == 0, err
    assert "warning" in err and "press9" in err and "--allow-other-plant" in err
    rec = json.loads((tmp_path / "run.json").read_text())["gains_file"]
    assert rec["other_plant"] is True and "press9" in rec["other_plant_note"]
    assert rec["designed_for_fingerprint"] == "0" * 16
    assert rec["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_allow_other_plant_does_not_excuse_damage(docs, tmp_path, capsys):
    doc = copy.deepcopy(docs["pid"])
    doc["provenance"]["plant_fingerprint"] = "0" * 16
    doc["schedule"][0]["loops"]["2"]["kp"] = float("nan")
    code, _, err = _simulate(capsys, tmp_path, _write(tmp_path, doc), "--allow-other-plant")
    assert code == 1 and "non-finite" in err


def test_allow_other_plant_does_not_excuse_another_number_of_units(docs, tmp_path, capsys):
    path = _write(tmp_path, docs["pid"])
    code, _, err = _simulate(capsys, tmp_path, path, "--allow-other-plant", plant="press8")
    assert code == 1 and "designed for 2 units" in err


def test_export_records_the_gains_file_and_another_plant(docs, tmp_path, capsys):
    path = _write(tmp_path, docs["pid"])
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert main(["export", str(path), "--format", "c", "--plant", "press2",
                 "--out", str(tmp_path / "a")]) == 0
    c = (tmp_path / "a" / "regctl_pid.c").read_text()
    assert f"gains sha256: {digest}" in c and f"gains file: {path}" in c
    assert "WARNING" not in c
    doc = copy.deepcopy(docs["pid"])
    doc["provenance"]["plant_fingerprint"] = "0" * 16
    other = _write(tmp_path, doc, "other.json")
    assert main(["export", str(other), "--format", "st", "--plant", "press2",
                 "--out", str(tmp_path / "b")]) == 1
    capsys.readouterr()
    assert main(["export", str(other), "--format", "st", "--plant", "press2",
                 "--out", str(tmp_path / "b"), "--allow-other-plant"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "fingerprint" in err
    st = (tmp_path / "b" / "regctl_pid.st").read_text()
    assert "WARNING: exported with --allow-other-plant" in st


def test_shipped_design_files_pass_on_their_press(press2, tmp_path, capsys):
    """The repository's pid design (four grid speeds) on press2 passes."""
    path = write_gains(design(load_design(REPO / "designs" / "pid.toml"), press2),
                       tmp_path / "pid.json")
    code, _, err = _simulate(capsys, tmp_path, path)
    assert code == 0, err
