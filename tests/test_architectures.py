"""``regctl architectures`` (issue 26): the plant files, the command end to end,
and the mechanisms behind its answers on the linear plants.

Oracles: the plant files against press8's own web path and the house rule
on comments; the output files against the schema the command documents and
against t intervals computed here from the rows with numpy and scipy alone;
on the linear plants, the kinematics of a phase offset (r dphi moves the
register one for one) and the span's strain content (a span of length l
holds at most l x the strain difference to its incoming web: |e| <= l / EA
per newton of infeed tension, zero at constant tension).
"""

from __future__ import annotations

import csv
import json
import math
import re
import tomllib

import numpy as np
import pytest
from conftest import REPO, edit, embedded_text
from scipy import stats

from regctl.cli import main
from regctl.linearize import Linearizer
from regctl.plant import load_plant, parse_plant

ARCH = {  # plant -> (drive kind, actuator, cooled)
    "press8": ("mechanical", "compensator", False),
    "press8_els": ("electronic", "phase", False),
    "press8_els_comp": ("electronic", "compensator", False),
    "press8_cooled": ("mechanical", "compensator", True),
    "press8_els_cooled": ("electronic", "phase", True),
    "press8_els_comp_cooled": ("electronic", "compensator", True),
}
EA = 1.5e9 * 2.0 * 0.5e-3  # press2/press8's web: E * width * thickness [N]


# ---------------------------------------------------------------- plant files
@pytest.mark.parametrize("name", sorted(ARCH))
def test_architecture_plant_files_share_press8s_web_path(name):
    pl, ref = load_plant(name), load_plant("press8")
    kind, actuator, cooled = ARCH[name]
    assert (pl.drive.kind, pl.drive.actuator, pl.cooling is not None) == (kind, actuator, cooled)
    assert pl.units == ref.units and pl.web == ref.web and pl.line == ref.line
    assert pl.pull_rolls == ref.pull_rolls and pl.n_units == 8
    assert (REPO / "plants" / f"{name}.toml").read_text() == embedded_text(name)
    assert load_plant(REPO / "plants" / f"{name}.toml").fingerprint() == pl.fingerprint()
    # compensator rolls change the span exactly when they are the actuator
    assert pl.effect("compensator_span_change").enabled == (actuator == "compensator")
    assert pl.effect("shaft_compliance").enabled == (kind == "mechanical")
    if cooled:
        assert pl.cooling.params == load_plant("press8_cooled").cooling.params


@pytest.mark.parametrize("name", sorted(ARCH))
def test_every_numeric_line_of_the_architecture_files_has_a_comment(name):
    bare = []
    for i, line in enumerate(embedded_text(name).splitlines(), 1):
        m = re.match(r"\s*([A-Za-z_]+)\s*=\s*([-+]?[0-9.][^#]*)(#.*)?$", line)
        if m and m.group(1) not in {"number", "parent"} and not (m.group(3) or "").strip("# "):
            bare.append(f"{i}: {line.strip()}")
    assert not bare, "\n".join(bare)


# ------------------------------------------------------------ linear mechanisms
def _press2(kind: str, actuator: str = "compensator", bandwidth: float = 2000.0):
    """press2 without strain variation of its own (no blade, no slip; rigid),
    on a mechanical shaft or an ELS with near-perfect phase tracking."""
    data = tomllib.loads(embedded_text("press2"))
    for eid in ("doctor_blade", "web_slip", "shaft_compliance"):
        data["effects"][eid]["enabled"] = False
    if actuator == "phase":
        data["effects"]["compensator_span_change"]["enabled"] = False
    if kind == "electronic":
        data["drive"] = {"kind": "electronic", "actuator": actuator,
                         "position_bandwidth": bandwidth, "torque_limit": 400.0,
                         "encoder_resolution": 0.0, "master_jitter": 0.0}
    return parse_plant(data, f"<test press2 {kind} {actuator}>")


def _response(plant, inp: str, out: str, w: np.ndarray) -> np.ndarray:
    lp = Linearizer(plant).linearize(1.0, per_repeat=True)
    H = lp.exact.frequency_response(w)
    return H[list(lp.outputs).index(out), list(lp.inputs).index(inp)]


W = np.logspace(-3, 1.5, 400)  # rad/s


@pytest.mark.parametrize("kind, actuator", [("electronic", "phase"),
                                            ("electronic", "compensator"),
                                            ("mechanical", "compensator")])
def test_register_actuator_moves_its_colour_one_for_one(kind, actuator):
    g = _response(_press2(kind, actuator), "u_2", "e_2", W)
    assert g[0].real == pytest.approx(-1.0, abs=0.01)  # a lasting dl shifts e by -dl


def test_an_els_alone_leaves_the_strain_caused_register_error():
    """Constant tension: the strain terms of eq 1 vanish (zero DC gain from
    the infeed tension). Varying tension: with near-perfect phase tracking the
    ELS press still misregisters by a sizeable fraction of the span's bound
    l / EA per newton, as the mechanical shaft does."""
    span = 5 * 2 * np.pi * 0.15  # press2's print span [m]
    peaks = {}
    for kind, act in (("electronic", "phase"), ("mechanical", "compensator")):
        g = np.abs(_response(_press2(kind, act), "T_infeed", "e_2", W))
        assert g[0] < 0.01 * span / EA  # 1e-3 rad/s: constant tension
        assert g.max() <= span / EA
        peaks[kind] = g.max()
    assert peaks["electronic"] > 0.5 * span / EA
    assert peaks["electronic"] > 0.8 * peaks["mechanical"]


def test_with_perfect_tracking_a_cylinder_torque_barely_moves_the_register():
    """The speed-caused part the ELS does remove: a torque on cylinder 2 is
    rejected by its servo, e = r th, th / tau = s / (J (s + w_b)^3) for the
    triple-pole loop; the peak over w of r |th / tau| is r 0.385 / (J w_b^2)
    (at w = w_b / sqrt 2) with J >= the cylinder's own inertia."""
    pl = _press2("electronic", "phase", bandwidth=2000.0)
    u = pl.unit(2)
    bound = u.cylinder_radius * 0.385 / (u.cylinder_inertia * 2000.0 ** 2)
    g = np.abs(_response(pl, "tau_blade_2", "e_2", np.logspace(-2, 4, 400)))
    mech = np.abs(_response(_press2("mechanical"), "tau_blade_2", "e_2",
                            np.logspace(-2, 4, 400)))
    assert g.max() <= 1.05 * bound
    assert g.max() < 1e-2 * mech.max()


# ------------------------------------------------------------------ end to end
def _press2_variant(tmp_path, name: str, *, els: bool, cooled: bool):
    text = edit(embedded_text("press2"), ('name = "press2"', f'name = "{name}"'))
    if els:
        text = edit(text, ("[effects.shaft_compliance]\nenabled = true",
                           "[effects.shaft_compliance]\nenabled = false"),
                    ("[effects.compensator_span_change]\nenabled = true",
                     "[effects.compensator_span_change]\nenabled = false"))
        text += ('\n[drive]\nkind = "electronic"\nactuator = "phase"\n'
                 "position_bandwidth = 60.0\ntorque_limit = 400.0\n"
                 "encoder_resolution = 6.0e-6\nmaster_jitter = 2.0e-6\n")
    if cooled:
        text += ('\n[cooling]\nenabled = true\nspans = "all"\nposition = 0.3\nradius = 0.2\n'
                 "inertia = 12.0\ndamping = 0.5\ntorque_limit = 200.0\n"
                 "speed_bandwidth = 60.0\ntension_bandwidth = 5.0\n")
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("arch")
    plants = [_press2_variant(tmp, "p2", els=False, cooled=False),
              _press2_variant(tmp, "p2_els", els=True, cooled=False),
              _press2_variant(tmp, "p2_cooled", els=False, cooled=True)]
    design = tmp / "pid1.toml"
    design.write_text(edit((REPO / "designs" / "pid.toml").read_text(),
                           ("speeds = [0.6, 0.9, 1.2, 1.5]", "speeds = [1.0]")))
    out = tmp / "out"
    rc = main(["architectures", "--plants", *map(str, plants), "--designs", str(design),
               "--scenarios", "steady,tension-step", "--speeds", "1.0", "--seeds", "0-1",
               "--duration", "16", "--out", str(out)])
    assert rc == 0
    return out, json.loads((out / "architectures.json").read_text())


def test_the_command_writes_every_file_with_its_schema(small_run):
    out, doc = small_run
    assert set(doc["files"]) == {"architectures.csv", "architectures.png", "index.html"}
    assert (out / "architectures.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Answers" in (out / "index.html").read_text()
    assert [a["plant"] for a in doc["architectures"]] == ["p2", "p2_els", "p2_cooled"]
    assert doc["architectures"][1]["label"] == "ELS, phase correction"
    assert doc["seeds"] == [0, 1] and doc["errors"] == []
    assert "open loop of the same press" in doc["baseline"]
    with open(out / "architectures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == tuple(doc["csv_columns"])
    # 3 plants x (open loop, pid) x 2 scenarios x (all + colour 2)
    assert len(rows) == 3 * 2 * 2 * 2
    assert {r["colour"] for r in rows} == {"all", "2"}
    cooled = [r for r in rows if r["plant"] == "p2_cooled"]
    assert all(r["tension_std_behind"] for r in cooled)
    assert not any(r["tension_std_behind"] for r in rows if r["plant"] == "p2")
    for r in doc["rows"]:
        assert {"stroke_peak", "tension_std", "tension_std_behind", "plant"} <= set(r)


def test_intervals_are_t_intervals_of_the_seeds(small_run):
    _, doc = small_run
    for e in doc["summary"]:
        rs = [r for r in doc["rows"] if r["plant"] == e["plant"]
              and r["strategy"] == e["strategy"] and r["scenario"] == e["scenario"]]
        per_seed = [np.mean([r["rms_error"] for r in rs if r["seed"] == s]) for s in (0, 1)]
        hw = stats.t.ppf(0.975, 1) * np.std(per_seed, ddof=1) / math.sqrt(2)
        assert e["rms_error"]["mean"] == pytest.approx(np.mean(per_seed), rel=1e-12)
        assert e["rms_error"]["half_width"] == pytest.approx(hw, rel=1e-9, abs=1e-15)
        assert e["rms_error"]["n"] == 2
        rate = [max(r["max_rate"] for r in rs if r["seed"] == s) for s in (0, 1)]
        assert e["max_rate"]["mean"] == pytest.approx(np.mean(rate), rel=1e-12)
        if e["strategy"] == "open-loop":
            assert e["vs_open_loop"] is None and e["stroke_peak"]["mean"] == 0.0
        else:
            base = next(b for b in doc["summary"] if b["plant"] == e["plant"]
                        and b["strategy"] == "open-loop" and b["scenario"] == e["scenario"])
            assert base["rms_error"]["n"] == 2
            assert e["vs_open_loop"]["rms_error"]["n"] == 2
            assert e["stroke_peak"]["mean"] > 0


def test_the_answers_come_from_the_numbers(small_run):
    _, doc = small_run
    a = doc["answers"]
    assert any("ELS alone" in s for s in a["sentences"])
    assert any("Cooling-roller tension control" in s for s in a["sentences"])
    assert "regctl interaction" in a["interaction"]
    v = a["strain"]["verdicts"][0]
    part = a["strain"]["per_plant"]
    xm, xe = part["p2"]["tension-step"]["strain_part"], part["p2_els"]["tension-step"][
        "strain_part"]
    assert v["removed"] == (xm["mean"] > 0 and xe["high"] < 0.1 * xm["mean"])
    pairs = a["cooling"]["pairs"]
    assert {(p["base"], p["cooled"]) for p in pairs} == {("p2", "p2_cooled")}


@pytest.mark.parametrize("args, words", [
    (["--plants", "press9"], ["no such plant file", "press9"]),
    (["--seeds", "2-1"], ["--seeds 2-1", "ranges low-high"]),
    (["--seeds", "x"], ["--seeds x", "expected integers"]),
    (["--designs", "nothere*.toml"], ["--designs nothere*.toml", "no such design file"]),
    (["--scenarios", "stedy"], ["stedy"]),
    (["--duration", "-3"], ["--duration", "positive"]),
])
def test_bad_input_gets_one_line_errors(tmp_path, capsys, args, words):
    rc = main(["architectures", *args, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    assert not (tmp_path / "o").exists()


def test_a_design_that_fails_on_a_plant_is_named(tmp_path, capsys):
    design = tmp_path / "fast.toml"
    # a grid speed press2 cannot run: the design fails on that plant
    design.write_text(edit((REPO / "designs" / "pid.toml").read_text(),
                           ("speeds = [0.6, 0.9, 1.2, 1.5]", "speeds = [1.0, 9.0]")))
    rc = main(["architectures", "--plants", "press2", "--designs", str(design),
               "--scenarios", "steady", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1, err
    assert "press2" in err and "fast.toml" in err
