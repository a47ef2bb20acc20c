"""``diagnose`` names only what the data show, and says what it cannot explain.

On the noise-free output of ``regctl simulate`` itself (the plant's own
model) a candidate may still clear its threshold on the model-to-simulator
mismatch; it is not named when its fitted contribution is below what the
plant's sensors resolve, or when it does not shrink the held-out gap.  And a
line in the data that no candidate models is reported at the top of the
diagnosis, not hidden behind "none".  The commands run in-process on press2
(a 120 s record, bootstrap B = 50).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from regctl.cli import main

#: The line injected into the register column: odd to every kinematic
#: frequency of press2 at 1 m/s (cylinder revolution 1.06 Hz, crank 0.0315 Hz).
LINE_HZ, LINE_M = 0.23, 10e-6


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "press2.csv"
    assert main(["simulate", "press2", "--out", str(out)]) == 0
    return out


def _diagnose(capsys, csv_path: Path, out: Path) -> tuple[dict, str, str]:
    code = main(["diagnose", str(csv_path), "--plant", "press2", "--out", str(out),
                 "--bootstrap", "50"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    return (json.loads((out / "diagnosis.json").read_text()), cap.out,
            (out / "index.html").read_text(encoding="utf-8"))


def test_noise_free_simulate_output_names_no_effect(simulated, tmp_path, capsys):
    doc, text, html = _diagnose(capsys, simulated, tmp_path / "d")
    assert doc["effect"] == "none", doc["verdict"]
    assert doc["steps"] == []  # nothing was added to the plant
    assert doc["unexplained"] == [], doc["unexplained"]
    # the gap is the user's plant's: nothing made a validation channel worse
    assert doc["gap_after"]["residual_rms"] == doc["gap_before"]["residual_rms"]
    stop = doc["stopping_decision"]
    if stop["decision"] == "rejected":  # detected on the estimation part, then refused
        assert stop["rejected_because"], stop
        # the resolution used is stated with where it comes from
        assert any("[sensor]" in r for r in stop["rejected_because"]) or not stop["validated"]
        assert text.startswith(f"diagnosis: none ({stop['effect']}"), text
        assert "was detected but is not named" in text.splitlines()[0]
    assert "Unexplained" not in html and "unexplained" not in text
    # the updated plant is the user's, with only the header comment added
    plant = (tmp_path / "d" / "plant_updated.toml").read_text()
    press2 = (Path(__file__).parents[1] / "plants" / "press2.toml").read_text()
    body = [ln for ln in plant.splitlines() if not ln.startswith("#")]
    assert body == [ln for ln in press2.splitlines() if not ln.startswith("#")]


def test_sensor_resolution_is_stated_per_channel(simulated, tmp_path, capsys):
    doc, _, _ = _diagnose(capsys, simulated, tmp_path / "d")
    res = doc["sensor_resolution"]
    assert set(res) == {"T_1", "T_2", "e_2"}
    # press2: 2 N RMS load cells, 5 um RMS mark noise, 1 um mark quantisation
    for name, r in res.items():
        assert "[sensor]" in r["source"], r
        if name.startswith("T_"):
            assert "tension_noise" in r["source"] and r["unit"] == "N"
            assert 0 < r["resolution"] < 2.0
        else:
            assert r["unit"] == "m" and r["resolution"] >= 1e-6  # never below the step


def _with_line(src: Path, dst: Path, column: str, hz: float, amplitude: float) -> None:
    """Copy of the simulated CSV with a sinusoid added to ``column`` wherever it
    has a value (the register column: at the mark rows)."""
    with open(src, newline="") as f:
        rows = list(csv.reader(f))
    it, ic = rows[0].index("t"), rows[0].index(column)
    for r in rows[1:]:
        if r[ic] != "":
            t = float(r[it])
            r[ic] = repr(float(r[ic]) + amplitude * math.sin(2 * math.pi * hz * t))
    with open(dst, "w", newline="") as f:
        csv.writer(f).writerows(rows)


def test_a_line_no_candidate_models_is_reported_at_the_top(simulated, tmp_path, capsys):
    data = tmp_path / "line.csv"
    _with_line(simulated, data, "e_2", LINE_HZ, LINE_M)
    doc, text, html = _diagnose(capsys, data, tmp_path / "d")
    assert doc["effect"] == "none"
    lines = [f for f in doc["unexplained"] if f["channel"] == "e_2"
             and f["frequency_hz"] is not None and abs(f["frequency_hz"] - LINE_HZ) < 0.01]
    assert lines, doc["unexplained"]
    f = lines[0]
    assert abs(f["amplitude"] - LINE_M) < 0.2 * LINE_M, f
    assert f["unit"] == "m" and f["test"] == "multitaper line F-test"
    assert f["statistic"] > f["threshold"]
    assert "none of the known effects explains this" in doc["verdict"]
    assert "e_2" in doc["verdict"] and "0.23 Hz" in doc["verdict"]
    assert "none of the known effects explains this" in text
    assert "unexplained: e_2 line at 0.23 Hz" in text, text
    assert "Unexplained by every known effect" in html and "0.23" in html
    # nothing else is claimed: the tensions are untouched
    assert {x["channel"] for x in doc["unexplained"]} == {"e_2"}
