"""Issue 26: every command works on the electronic-line-shaft and cooled presses.

Small (press2-sized) variants are built in ``tmp_path`` from the embedded
press2 text plus press8_els's ``[drive]`` and press8_cooled's ``[cooling]``
sections.  Oracles share no code with what they test: the model's own net
nip force ``FN{k}`` for the diagnosis's nip tensions, a hidden nip-force
change whose unit is known, the plant file's own values for the serialised
plant, and the files a report must hold.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, embedded_text

from regctl.cli import main as cli_main
from regctl.diagnose import DiagnosisConfig, diagnose
from regctl.diagnose.candidates import nip_tension_names
from regctl.diagnose.channels import quiet
from regctl.diagnose.data import measured_from_columns
from regctl.diagnose.library import build_library
from regctl.diagnose.plantfile import plant_to_toml
from regctl.linearize import linearize
from regctl.plant import load_plant, parse_plant
from regctl.scenarios import get_scenario
from regctl.simulate import Simulator
from regctl.synthetic import Operation, SyntheticError, make_hidden_effect_data
from regctl.trim import TrimError


def _section(text: str, header: str) -> str:
    """The body of table ``header`` of a plant file (up to the next table)."""
    body = text.split(f"\n{header}\n", 1)[1]
    return body.split("\n[", 1)[0] + "\n"


def _variant(name: str, *, els: bool, cooled: bool) -> str:
    """press2 text on an electronic line shaft and/or with cooling rollers."""
    text = embedded_text("press2").replace('name = "press2"', f'name = "{name}"')
    if els:
        for eid in ("shaft_compliance", "compensator_span_change"):
            old = f"[effects.{eid}]\nenabled = true"
            assert text.count(old) == 1
            text = text.replace(old, f"[effects.{eid}]\nenabled = false")
        text += "\n[drive]\n" + _section(embedded_text("press8_els"), "[drive]")
    if cooled:
        text += "\n[cooling]\n" + _section(embedded_text("press8_cooled"), "[cooling]")
    return text


@pytest.fixture(scope="module")
def presses(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("presses")
    out = {}
    for name, els, cooled in (("press2_els", True, False), ("press2_cooled", False, True),
                              ("press2_els_cooled", True, True)):
        path = d / f"{name}.toml"
        path.write_text(_variant(name, els=els, cooled=cooled), encoding="utf-8")
        out[name] = path
    return out


def _blade_free(plant):
    """The plant with the effects a nip-force diagnosis should not compete with off."""
    for eid in ("doctor_blade", "web_slip", "compensator_span_change", "differential_strain"):
        plant = plant.with_effect(eid, enabled=False)
    return plant


# ------------------------------------------------------------------ the variants
def test_the_variants_load_with_their_sections(presses):
    els, cooled, both = (load_plant(presses[n]) for n in
                         ("press2_els", "press2_cooled", "press2_els_cooled"))
    assert els.electronic and els.drive.actuator == "phase" and els.cooling is None
    assert not cooled.electronic and cooled.cooling.spans == (1,)
    assert both.electronic and both.cooling.spans == (1,)


@pytest.mark.parametrize("name", ["press8_els", "press8_cooled", "press2_els_cooled"])
def test_a_serialised_plant_keeps_its_drive_and_cooling(name, presses):
    """diagnose/identify write plant_to_toml when the source text cannot be
    edited: it must not turn the press into a mechanical, uncooled one."""
    pl = load_plant(presses.get(name, name))
    back = parse_plant(tomllib.loads(plant_to_toml(pl)), "<round trip>")
    assert back.drive == pl.drive and back.servo == pl.servo
    assert back.cooling == pl.cooling
    assert dataclasses.replace(back, source=pl.source, text_hash=pl.text_hash) == pl


# ------------------------------------------------------------- nip tensions
def test_nip_tensions_are_the_ones_the_model_puts_on_each_nip(presses):
    """The wrap load T_up sin b1 + T_dn sin b2 read from the history with the
    diagnosis's names equals nip_force - FN{k}, the model's own net normal
    force; on the cooled span the web entering nip 2 is the sub-span after
    the roller (Td1), which differs from the load cell's T1 in a transient."""
    pl = load_plant(presses["press2_cooled"])
    res = Simulator(pl).run(get_scenario("tension-step"), duration=20.0, seed=0)
    h = res.history
    assert np.ptp(h["Td1"] - h["T1"]) > 5.0  # the test can tell the two apart
    for k in (1, 2):
        u = pl.unit(k)
        up, dn = nip_tension_names(pl, k)
        load = h[up] * math.sin(u.wrap_in) + h[dn] * math.sin(u.wrap_out)
        np.testing.assert_allclose(load, u.nip_force - h[f"FN{k}"], atol=1e-6, rtol=0)
    assert nip_tension_names(pl, 2) == ("Td1", "T2")


def test_a_nip_force_change_next_to_a_roller_is_found_at_that_unit(presses):
    """A web-slip record (net nip force lowered) at unit 2, whose entering web
    comes off the cooling roller, is named web_slip at unit 2."""
    user = _blade_free(load_plant(presses["press2_cooled"]))
    syn = make_hidden_effect_data(user, "web_slip", seed=1, unit=2, signal_rms=False,
                                  operation=Operation(duration=200.0))
    assert syn.truth["effect"] == "web_slip" and syn.truth["unit"] == 2
    data = measured_from_columns(syn.columns, user, source="<cooled web_slip@2>")
    res = diagnose(data, user, config=DiagnosisConfig(diagnostics=False))
    assert (res.effect, res.unit) == ("web_slip", 2), [
        (c.label, round(c.delta_bic)) for c in res.candidates]


# ---------------------------------------------------------------- ELS specifics
def test_trim_failure_names_the_servo_on_an_electronic_line_shaft(presses):
    pl = load_plant(presses["press2_els"])
    weak = dataclasses.replace(pl, servo=dataclasses.replace(pl.servo, torque_limit=5.0))
    with pytest.raises(TrimError, match=r"servo of print cylinder \d needs \d+\.?\d* N m "
                                        r"there but \[drive\] torque_limit = 5 N m"):
        linearize(weak, 1.0, per_repeat=True)


def test_trim_failure_names_the_cooling_roller(presses):
    pl = load_plant(presses["press2_cooled"])
    c = pl.cooling
    weak = dataclasses.replace(pl, cooling=dataclasses.replace(
        c, params=dataclasses.replace(c.params, torque_limit=0.5)))
    with pytest.raises(TrimError, match=r"cooling roller of print span 1 needs [\d.]+ N m "
                                        r"there but \[cooling\] torque_limit = 0.5 N m"):
        linearize(weak, 1.0, per_repeat=True)


def test_effects_an_els_cannot_have_are_neither_offered_nor_hidden(presses):
    pl = _blade_free(load_plant(presses["press2_els"]))
    cands, lim = build_library(pl, est_duration=300.0, speed=1.0, channel_fs=10.0)
    labels = {c.label for c in cands}
    assert not any(lab.startswith(("shaft_compliance", "compensator_span_change"))
                   for lab in labels)
    assert any(lab.startswith("web_slip") for lab in labels)
    assert any("shaft_compliance not tested" in s and "electronic" in s for s in lim)
    assert any("compensator_span_change not tested" in s and "phase" in s for s in lim)
    with pytest.raises(SyntheticError, match=r"shaft_compliance cannot be hidden in press2_els"
                                             r".*no line shaft"):
        make_hidden_effect_data(pl, "shaft_compliance", seed=0)


def test_the_diagnosis_model_predicts_without_the_servo_noise():
    pl = load_plant("press8_els")
    assert pl.servo.master_jitter > 0 and pl.servo.encoder_resolution > 0
    q = quiet(pl)
    assert q.servo.master_jitter == 0.0 and q.servo.encoder_resolution == 0.0
    assert q.servo.position_bandwidth == pl.servo.position_bandwidth


# -------------------------------------------------------------------- report
@pytest.mark.parametrize("name", ["press2_els", "press2_cooled"])
def test_report_on_the_new_architectures_writes_its_files(name, presses, tmp_path, capsys):
    out = tmp_path / "report"
    rc = cli_main(["report", str(presses[name]), "--designs", str(REPO / "designs/pid.toml"),
                   "--scenarios", "tension-noise:20", "--workers", "1", "--out", str(out)])
    assert rc == 0
    assert "recommended" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["plant"]["name"] == name
    assert [s["name"] for s in summary["strategies"]] == ["pid"]
    pid = json.loads((out / "gains" / "pid.json").read_text(encoding="utf-8"))
    assert pid["plant"] == name
    pngs = sorted((out / "figures").glob("*.png"))
    assert {"comparison.png", "pid_runs.png", "open-loop_runs.png"} <= {p.name for p in pngs}
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    html = (out / "index.html").read_text(encoding="utf-8")
    sections = {s["name"]: s for s in summary["plant"]["sections"]}
    # the report's gains file exports for this press, its output named for the actuator
    assert cli_main(["export", str(out / "gains" / "pid.json"), "--format", "st", "--plant",
                     str(presses[name]), "--out", str(tmp_path / "st")]) == 0
    st = "".join(p.read_text(encoding="utf-8") for p in (tmp_path / "st").glob("*.st"))
    output = next(ln for ln in st.splitlines() if ln.strip().startswith("u : ARRAY"))
    if name == "press2_els":
        assert "phase offset commands of print cylinders 2..N" in output
    else:
        assert "compensator position commands" in output
    if name == "press2_els":
        keys = {p["key"]: p["value"] for p in sections["drive"]["parameters"]}
        assert keys["kind"] == "electronic" and keys["position_bandwidth"] == 60.0
        assert "master's angle jitter" in summary["comparison"]["harris"]["note"]
        assert "cylinder phases held on the master" in html
        assert "cooling" not in sections and "Drive (electronic line shaft)" in html
    else:
        keys = {p["key"]: p["value"] for p in sections["cooling"]["parameters"]}
        assert keys["spans"] == "1" and keys["torque_limit"] == 200.0
        assert "note" not in summary["comparison"]["harris"]
        assert "drive" not in sections and "compensators held still" in html
        assert "Cooling rollers (print spans 1)" in html


def test_a_per_unit_design_detuned_to_nothing_says_so():
    from regctl.design.strategies import WEAK_DETUNE, coupling_warning

    def doc(*alphas):
        return {"schedule": [{"speed": 0.6 + 0.3 * i, "margins": {"coupling_detune": a}}
                             for i, a in enumerate(alphas)]}

    assert coupling_warning(doc(1.0, 0.11)) is None  # press8's pid: detuned, still acting
    text = coupling_warning(doc(0.2, 3.4e-4, 0.5))
    assert "by 0.00034 at 0.9 m/s" in text and "barely acting" in text
    assert coupling_warning(doc(WEAK_DETUNE)) is None
    assert coupling_warning({"schedule": [{"speed": 1.0, "margins": {}}]}) is None


def test_a_sweep_can_vary_the_servos_and_rollers_and_not_the_unused_motor(presses):
    from regctl.sweep.spec import parameter_rules, with_values

    els, cooled = load_plant(presses["press2_els"]), load_plant(presses["press2_cooled"])
    r_els, r_cool = parameter_rules(els), parameter_rules(cooled)
    assert "drive.position_bandwidth" in r_els and "drive.master_jitter" in r_els
    assert "motor.inertia" not in r_els and "motor.speed_bandwidth" in r_els
    assert "motor.inertia" in r_cool and not any(k.startswith("drive.") for k in r_cool)
    assert "cooling.inertia" in r_cool and "cooling.position" not in r_cool
    assert with_values(els, {"drive.position_bandwidth": [40.0]}).servo.position_bandwidth \
        == 40.0
    moved = with_values(cooled, {"cooling.inertia": [15.0], "web.modulus": [1.6e9]})
    assert moved.cooling.params.inertia == 15.0 and moved.web.modulus == 1.6e9
    assert moved.cooling.spans == cooled.cooling.spans


def test_resonant_loops_checked_together_as_the_pid_check_does(tmp_path):
    """pid_resonant's coupled check (its own closed-loop assembly and
    frequency response) equals regctl.design.decentral's for PI loops (no
    resonators) on a 3-unit ELS press, whose colours are coupled."""
    from conftest import with_units

    from regctl.design.decentral import coupled_check
    from regctl.design.pidsmith import design_pid_unit
    from regctl.design.resonant import coupled_radius, coupled_sensitivity
    from regctl.design.spec import parse_design

    path = tmp_path / "press3_els.toml"
    path.write_text(with_units(_variant("press3_els", els=True, cooled=False),
                               {1: 0, 2: 1, 3: 2}), encoding="utf-8")
    pl = load_plant(path)
    lp = linearize(pl, 1.0, per_repeat=True)
    spec = parse_design({"design": {"strategy": "pid", "speeds": [1.0]}}, "<pid>")
    gains = [design_pid_unit(lp.siso(k), spec, ())[0] for k in (2, 3)]
    ref = coupled_check(lp, gains)
    loops = [(g, []) for g in gains]
    assert coupled_radius(lp, loops, 1.0) == pytest.approx(ref.spectral_radius, rel=1e-9)
    ms, f = coupled_sensitivity(lp, loops, 1.0)
    assert ms == pytest.approx(ref.ms, rel=1e-9) and f == pytest.approx(ref.frequency_hz)
    assert ref.ms > 1.6  # loops tuned alone do not meet Ms together here (what is checked)
