"""The model-discrepancy workflow (issue 6): hidden effects named, gaps shrunk,
bad inputs refused, outputs written.

Statistical tests run on the 2-unit press (press2) with 480 s records at
nominal speed: long enough for the doctor-blade crank (8.5 periods of
0.0315 Hz in the estimation part), short enough for CI.  Every dataset is
made and diagnosed once per session (:func:`case`) and shared by the tests
that look at it.  Each effect is hidden in a model where it is off, with
random physical parameters, a random unit, a random phase and coloured
noise, on fixed seeds 0..9.
"""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from regctl.cli import diagnose as cli_diagnose
from regctl.diagnose import DiagnosisConfig, diagnose, read_measured, write_outputs
from regctl.diagnose import statistics as st
from regctl.diagnose.data import measured_from_columns
from regctl.diagnose.plantfile import apply_edits, plant_to_toml, updated_plant_text
from regctl.diagnose.workflow import CandidateScore, name_effect
from regctl.errors import DataFileError, OutputExistsError
from regctl.plant import load_plant, parse_plant
from regctl.synthetic import (
    HiddenEffect,
    Operation,
    SyntheticError,
    apply_hidden_effect,
    make_hidden_effect_data,
)

SEEDS = range(10)
#: Effects hidden in the blade-free model (press2 without doctor blades, web
#: slip, compensator span change and differential strain).
IN_A = ("doctor_blade", "cylinder_eccentricity", "web_slip", "compensator_span_change",
        "differential_strain")
EFFECTS = (*IN_A, "shaft_compliance")
LINE_EFFECTS = ("doctor_blade", "cylinder_eccentricity")


def plant_a():
    """press2 with every effect that can be hidden in it switched off."""
    p = load_plant("press2")
    return (p.with_effect("doctor_blade", enabled=False).with_effect("web_slip", enabled=False)
            .with_effect("compensator_span_change", enabled=False)
            .with_effect("differential_strain", enabled=False))


def plant_b():
    """press2 with doctor blades (so the shaft carries their torque) on a rigid shaft."""
    return (load_plant("press2").with_effect("shaft_compliance", enabled=False)
            .with_effect("web_slip", enabled=False))


def user_plant(effect: str, seed: int):
    if effect == "shaft_compliance" or (effect == "none" and seed % 2):
        return plant_b()
    return plant_a()


_CASES: dict = {}


def operation(effect: str) -> Operation:
    """The synthetic production record of ``effect``'s datasets.

    The default (1 % RMS infeed tension) except for ``differential_strain``:
    eq 19 and material tracking differ only in the register that strain
    carried in from upstream makes (the compensator's is the same in both),
    so the record needs tension transients, as the paper's production data
    had.  On press2 at 1 % the signature is 1.06-1.25 x the noise (seeds
    0-3, gain misestimated by up to 25 %), at 5 % 2.0-3.0 x (seeds 0-9,
    within 10 %): 5 % RMS, what an out-of-round unwind roll gives.
    """
    return Operation(tension_rms=0.05) if effect == "differential_strain" else Operation()


def case(effect: str, seed: int):
    """(synthetic data, diagnosis) of one hidden-effect dataset, made once."""
    key = (effect, seed)
    if key not in _CASES:
        user = user_plant(effect, seed)
        # (the signal RMS costs one more simulation: only for the failure tables)
        syn = make_hidden_effect_data(user, effect, seed=seed, signal_rms=False,
                                      operation=operation(effect))
        data = measured_from_columns(syn.columns, user, source=f"<{effect} seed {seed}>")
        res = diagnose(data, user, config=DiagnosisConfig(diagnostics=False))
        _CASES[key] = (syn, res)
    return _CASES[key]


def _named(syn, res) -> bool:
    t = syn.truth
    if t["effect"] == "none":
        return res.effect == "none"
    return res.effect == t["effect"] and res.unit == t["unit"]


def _table(effect: str) -> str:
    rows = []
    for s in SEEDS:
        syn, res = case(effect, s)
        best = min(res.candidates, key=lambda c: c.delta_bic)
        rows.append(f"seed {s}: truth {syn.truth['effect']}@{syn.truth['unit']} "
                    f"-> {res.effect}@{res.unit} "
                    f"(best {best.label} {best.delta_bic:.0f}, thr {best.threshold:.0f})")
    return "\n".join(rows)


# --------------------------------------------------------------------------
# Naming the effect
# --------------------------------------------------------------------------
@pytest.mark.parametrize("effect", EFFECTS)
def test_hidden_effect_and_unit_are_named_in_9_of_10(effect):
    hits = sum(_named(*case(effect, s)) for s in SEEDS)
    assert hits >= 9, f"{effect}: named in {hits}/10\n{_table(effect)}"


def test_no_effect_data_gives_none_in_9_of_10():
    # parameters mismatched by up to 2 % (every non-kinematic one), coloured noise
    hits = sum(_named(*case("none", s)) for s in SEEDS)
    assert hits >= 9, f"none in {hits}/10\n{_table('none')}"


# --------------------------------------------------------------------------
# Gap and parameters
# --------------------------------------------------------------------------
def _worst_channel(syn, step) -> str:
    gb = step.gap_before["residual_rms"]
    return max(gb, key=lambda c: gb[c] / syn.truth["noise_rms"][c])


@pytest.mark.parametrize("effect", EFFECTS)
def test_gap_shrinks_to_the_noise_and_parameters_are_recovered(effect):
    checked, problems = 0, []
    for s in SEEDS:
        syn, res = case(effect, s)
        if not _named(syn, res):
            continue
        step = res.added[0]
        t = syn.truth
        ch = _worst_channel(syn, step)
        before, after = step.gap_before["residual_rms"][ch], step.gap_after["residual_rms"][ch]
        noise = t["noise_rms"][ch]
        assert step.validated, f"seed {s}: did not validate"
        if before >= 2.2 * noise:  # halving is possible only above that
            checked += 1
            if after > 0.5 * before:
                problems.append(f"seed {s} {ch}: after {after:.3g} > 0.5 x before {before:.3g}")
        # (web slip: 1.2 x on the prediction residual, see the next test)
        if effect != "web_slip" and after > 1.2 * noise:
            problems.append(f"seed {s} {ch}: after {after:.3g} > 1.2 x noise {noise:.3g}")
        if t["amplitude"] is not None:
            err = abs(step.estimate.amplitude - t["amplitude"]) / abs(t["amplitude"])
            if err > 0.15:
                problems.append(f"seed {s}: amplitude {step.estimate.amplitude:.4g} vs "
                                f"{t['amplitude']:.4g} ({100 * err:.0f} %)")
        if t["frequency"] is not None:
            ferr = abs(step.estimate.frequency - t["frequency"]) / t["frequency"]
            if ferr > 0.01:
                problems.append(f"seed {s}: frequency off by {100 * ferr:.2f} %")
        if effect in LINE_EFFECTS and step.lines_left["significant"]:
            problems.append(f"seed {s}: line left, F = {step.lines_left['max_F']:.3g} > "
                            f"{step.lines_left['threshold']:.3g}")
    assert checked >= 5, f"{effect}: only {checked} datasets strong enough to test halving"
    # web slip: the model is driven by the low-passed measured T_0, so an
    # episode near its break-loose limit can happen in one and not the other
    # (its gap is judged on the prediction residual too: the next test);
    # measured on these seeds: one record halves to 0.53, one nip force is 16 %
    # off
    allowed = 2 if effect == "web_slip" else 1
    assert len(problems) <= allowed, f"{effect}:\n" + "\n".join(problems)


def _prediction_noise(syn, res, name: str) -> float:
    """RMS of the prediction-residual construction applied to the noise
    that was added to channel ``name``'s marks (its floor)."""
    from regctl.diagnose.workflow import prediction_residual

    P = res.plots
    j = P["names"].index(name)
    t, nz = P["times"][j], syn.mark_noise[name]
    assert len(t) == len(nz)
    idx = np.flatnonzero((t >= P["t_split"]) & np.isfinite(P["after"][j]))
    k = res.added[0].gap_before["prediction_marks"]
    return float(np.sqrt(np.mean(prediction_residual(nz, idx, k) ** 2)))


def test_threshold_effect_gap_on_the_prediction_and_simulation_residuals():
    # Web slip switches on at a threshold, so its gap is judged on the
    # state-corrected prediction residual (register re-anchored at the
    # measured mark every 10 marks) as well as on the simulation residual.
    # Measured on these seeds, worst register channel, over each residual's
    # noise floor: prediction after 0.98-1.09 on 8 records, 1.24 (seed 9) and
    # 1.78 (seed 6: a unit-1 episode that happens in one and not the other,
    # whose shape the re-anchoring does not remove).
    checked = within = 0
    problems = []
    named = 0
    for s in SEEDS:
        syn, res = case("web_slip", s)
        if not _named(syn, res):
            continue
        named += 1
        step = res.added[0]
        assert step.gap_criterion == "prediction and simulation"
        marks = [c for c in step.gap_before["prediction_rms"]
                 if step.gap_before["prediction_rms"][c] is not None]
        floor = {c: _prediction_noise(syn, res, c) for c in marks}
        ch = max(marks, key=lambda c: step.gap_before["prediction_rms"][c] / floor[c])
        pb, pa = step.gap_before["prediction_rms"][ch], step.gap_after["prediction_rms"][ch]
        within += pa <= 1.2 * floor[ch]
        if pb >= 2.2 * floor[ch]:
            checked += 1
            if pa > 0.5 * pb:
                problems.append(f"seed {s} {ch}: prediction {pa:.3g} > 0.5 x {pb:.3g}")
        sb, sa = step.gap_before["residual_rms"][ch], step.gap_after["residual_rms"][ch]
        if sb >= 2.2 * syn.truth["noise_rms"][ch] and sa > 0.5 * sb:
            problems.append(f"seed {s} {ch}: simulation {sa:.3g} > 0.5 x {sb:.3g}")
    assert named >= 9
    assert within >= named - 2, f"prediction residual at the noise in {within}/{named}"
    assert checked >= 3, checked
    assert len(problems) <= 2, problems


def test_prediction_residual_re_anchors_a_lasting_step():
    from regctl.diagnose.workflow import prediction_residual

    rng = np.random.default_rng(3)
    n = rng.standard_normal(400) * 1e-6
    step = np.where(np.arange(400) >= 123, 20e-6, 0.0)  # a lasting register step
    idx = np.arange(400)
    sim = float(np.sqrt(np.mean((n + step) ** 2)))
    pred = prediction_residual(n + step, idx, 10)
    # only the window holding the step keeps it (9 of 360 values)
    assert np.sum(np.abs(pred) > 10e-6) <= 9
    assert sim > 10 * 1e-6
    # white noise: sqrt(2) x its RMS
    assert float(np.sqrt(np.mean(prediction_residual(n, idx, 10) ** 2))) == pytest.approx(
        math.sqrt(2) * float(np.std(n)), rel=0.12)
    with pytest.raises(ValueError, match="k = 1"):
        prediction_residual(n, idx, 1)


def test_the_slip_resolving_step_travels_with_the_updated_plant():
    # plant_updated.toml must simulate slip with the step it was fitted with
    from regctl.diagnose.channels import SLIP_MAX_STEP
    from regctl.diagnose.plantfile import source_text

    syn, res = case("web_slip", SEEDS[0])
    assert _named(syn, res)
    assert res.plant.simulation.max_step <= SLIP_MAX_STEP
    assert ("simulation", "max_step", SLIP_MAX_STEP) in res.added[0].estimate.edits
    text = source_text(load_plant("press2"))
    edited = apply_edits(text, [("simulation", "max_step", 5e-4)], load_plant("press2"))
    assert parse_plant(tomllib.loads(edited), "<t>").simulation.max_step == 5e-4


def test_slip_records_are_converged_in_the_integrator_step():
    # At the 2 ms step a chattering slip episode ends after a number of
    # stick-slip cycles that jumps with the inputs (a 1e-6 relative change of
    # the infeed fluctuation moved this record's register by a whole noise
    # level).  At the slip-resolving step it must be a continuous function.
    from regctl.diagnose.channels import SLIP_MAX_STEP, slip_resolved
    from regctl.synthetic import simulate_operation

    user = plant_a()
    assert slip_resolved(user) is user  # no slip anywhere: the plant's own step
    syn = make_hidden_effect_data(user, "web_slip", seed=3, signal_rms=False)
    assert slip_resolved(syn.truth_plant).simulation.max_step == SLIP_MAX_STEP
    marks = [simulate_operation(syn.truth_plant, Operation(tension_rms=0.01 * (1 + eps)),
                                3).marks[2] for eps in (0.0, 1e-6)]
    n = min(len(marks[0][1]), len(marks[1][1]))
    t, d = marks[0][0][:n], marks[1][1][:n] - marks[0][1][:n]
    # (measured: 0.11 noise levels RMS here, 0.65 at the 2 ms step)
    assert np.sqrt(np.mean(d[t > 30.0] ** 2)) < 0.3 * syn.truth["noise_rms"]["e_2"]


def test_wrong_crank_gearing_is_found_within_1_percent():
    # the plant file's crank drive ratio off by up to 1.5 %: the fitted crank
    # frequency recovers the truth's
    user = plant_a()
    syn = make_hidden_effect_data(user, "doctor_blade", seed=21, crank_ratio_error=0.015,
                                  hidden=None, signal_rms=False)
    data = measured_from_columns(syn.columns, user)
    res = diagnose(data, user, config=DiagnosisConfig(diagnostics=False))
    assert res.effect == "doctor_blade" and res.unit == syn.truth["unit"]
    f = res.parameters["crank_frequency"].value
    assert abs(f - syn.truth["frequency"]) / syn.truth["frequency"] < 0.01
    # and it is a fit, not the model's kinematic value
    kin = float(res.parameters["crank_frequency"].note.split()[2])
    assert abs(f - syn.truth["frequency"]) < abs(kin - syn.truth["frequency"]) or \
        abs(kin - syn.truth["frequency"]) / syn.truth["frequency"] < 0.002


def test_two_hidden_effects_are_added_in_two_steps():
    user = plant_a()
    h1 = HiddenEffect("doctor_blade", 2, {"load_gradient": 9.0}, {"crank_phase": 1.3})
    h2 = HiddenEffect("cylinder_eccentricity", 1, {"runout": 25e-6, "phase": 2.0})
    syn = make_hidden_effect_data(apply_hidden_effect(user, h1), "cylinder_eccentricity",
                                  seed=11, hidden=h2, signal_rms=False)
    res = diagnose(measured_from_columns(syn.columns, user), user,
                   config=DiagnosisConfig(diagnostics=False))
    assert {(s.effect, s.unit) for s in res.added} == {("doctor_blade", 2),
                                                       ("cylinder_eccentricity", 1)}
    assert res.steps[-1].decision == "none"  # and then it stopped
    assert res.plant.effect("doctor_blade").at(2)
    assert res.plant.effect("cylinder_eccentricity").at(1)
    step = {s.effect: s for s in res.added}
    assert step["doctor_blade"].estimate.parameters["load_gradient"].value == pytest.approx(
        9.0, rel=0.05)
    assert step["cylinder_eccentricity"].estimate.parameters["runout"].value == \
        pytest.approx(25e-6, rel=0.1)
    for ch in ("T_1", "T_2"):
        assert res.gap_after["residual_rms"][ch] < 0.5 * res.gap_before["residual_rms"][ch]


def _score(label: str, d: float, detected: bool) -> CandidateScore:
    effect, _, unit = label.partition("@")
    return CandidateScore(effect, int(unit) if unit else None, label, d, -10.0, detected, 0.01,
                          2, "linear")


def test_naming_rule_needs_a_margin_over_every_other_candidate():
    a, b, c = (_score("doctor_blade@1", -300.0, True), _score("doctor_blade@2", -296.0, True),
               _score("web_slip@1", 40.0, False))
    decision, best, runner, tied = name_effect([a, b, c], 6.0)
    assert decision == "ambiguous" and tied == ["doctor_blade@1", "doctor_blade@2"]
    decision, best, runner, tied = name_effect([a, _score("doctor_blade@2", -290.0, True), c],
                                               6.0)
    assert decision == "named" and best.label == "doctor_blade@1"
    # a runner-up that is not detected still blocks a name when it is as good
    decision, *_ = name_effect([a, _score("web_slip@2", -297.0, False)], 6.0)
    assert decision == "ambiguous"
    assert name_effect([_score("web_slip@1", -5.0, False)], 6.0)[0] == "none"


# --------------------------------------------------------------------------
# The paper's own case: truth eq 19, model eq 20
# --------------------------------------------------------------------------
def four_unit_press(tmp_path: Path):
    """press8's units on a 4-unit line shaft (motor between units 2 and 3)."""
    from importlib import resources

    text = resources.files("regctl.data").joinpath("press8.toml").read_text()
    head, rest = text.split("\n[[units]]\nnumber = 1", 1)
    tail = rest[rest.index("[effects.doctor_blade]"):]
    parents = {1: 2, 2: 0, 3: 0, 4: 3}
    units = "".join(f'[[units]]\nnumber = {k}\nlabel = "u{k}"\nparent = {p}\n'
                    f"crank_phase = {0.9 * k:.1f}\n" for k, p in parents.items())
    body = head + "\n" + units + "\n" + tail
    body = body.replace('name = "press8"', 'name = "press4"', 1).replace("units = [3]",
                                                                         "units = [2]")
    path = tmp_path / "press4.toml"
    path.write_text(body)
    return load_plant(path)


def test_paper_case_eq19_data_with_eq20_model_names_differential_strain(tmp_path):
    p4 = four_unit_press(tmp_path)
    user = p4.with_effect("differential_strain", enabled=False)
    # (tension transients, as in the paper's data: see operation())
    syn = make_hidden_effect_data(user, "differential_strain", seed=5, unit=0,
                                  operation=Operation(duration=240.0, tension_rms=0.05),
                                  signal_rms=False)
    data = measured_from_columns(syn.columns, user)
    res = diagnose(data, user, config=DiagnosisConfig(diagnostics=False))
    assert res.effect == "differential_strain", [(c.label, c.delta_bic) for c in res.candidates]
    assert res.unit is None  # every colour: the press-wide candidate wins
    g = res.parameters["signature_gain"]
    assert abs(g.value - 1.0) < 0.15
    gb, ga = res.gap_before["residual_rms"], res.gap_after["residual_rms"]
    for k in (2, 3, 4):
        assert ga[f"e_{k}"] < 0.5 * gb[f"e_{k}"]


# --------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------
def test_fit_percent_and_nrmse_are_exact():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert st.nrmse(y, y) == 0.0
    assert st.fit_percent(y, np.full(4, 2.5)) == pytest.approx(0.0)
    assert st.nrmse(y, y + 1.0) == pytest.approx(2.0 / math.sqrt(5.0))
    assert st.nrmse(np.ones(3), np.zeros(3)) is None


def test_ar_fit_recovers_an_ar2_and_whitens_it():
    rng = np.random.default_rng(1)
    ar = st.ARModel(np.array([1.2, -0.5]), 0.7)
    x = st.ar_simulate(ar, rng.standard_normal(20000))
    fit = st.fit_ar(x, 6)
    assert fit.order == 2
    assert fit.coef == pytest.approx([1.2, -0.5], abs=0.03)
    assert fit.sigma == pytest.approx(0.7, rel=0.03)
    e = st.ar_whiten(x, fit)
    assert st.ljung_box(e)[1] > 0.01


def test_ljung_box_tells_coloured_from_white():
    rng = np.random.default_rng(2)
    white = rng.standard_normal(2000)
    col = st.ar_simulate(st.ARModel(np.array([0.5]), 1.0), rng.standard_normal(2000))
    assert st.ljung_box(white)[1] > 0.01
    assert st.ljung_box(col)[1] < 1e-6


def test_coherence_threshold_is_the_beta_quantile():
    assert st.coherence_threshold(8) == pytest.approx(0.48, abs=0.005)
    assert st.coherence_threshold(16) == pytest.approx(0.26, abs=0.005)
    rng = np.random.default_rng(3)
    u = rng.standard_normal(4096)
    f, C, L = st.coherence(u + 0.3 * rng.standard_normal(4096), u, fs=1.0)
    assert L == 8 and np.median(C) > 0.8
    f, C, L = st.coherence(rng.standard_normal(4096), u, fs=1.0)
    assert np.mean(C > st.coherence_threshold(L)) < 0.05


def test_cross_correlation_band_and_a_lagged_response():
    rng = np.random.default_rng(4)
    u = rng.standard_normal(5000)
    e = rng.standard_normal(5000)
    _, r, band = st.cross_correlation(e, u, 20)
    assert band == pytest.approx(2.58 / math.sqrt(5000), rel=0.1)
    e2 = e + 0.3 * np.concatenate([np.zeros(7), u[:-7]])  # responds to u(t - 7)
    _, r2, band2 = st.cross_correlation(e2, u, 20)
    assert int(np.argmax(np.abs(r2))) == 7 and abs(r2[7]) > 3 * band2
    # a coloured input widens the band (Bartlett: P = sum R_e R_u)
    uc = st.ar_simulate(st.ARModel(np.array([0.9]), 1.0), rng.standard_normal(5000))
    ec = st.ar_simulate(st.ARModel(np.array([0.9]), 1.0), rng.standard_normal(5000))
    # two AR(1) of coefficient 0.9: P = (1 + 0.81) / (1 - 0.81)
    assert st.cross_correlation(ec, uc, 20)[2] == pytest.approx(
        band * math.sqrt(1.81 / 0.19), rel=0.2)


def test_multitaper_ftest_finds_a_line_in_coloured_noise():
    rng = np.random.default_rng(5)
    fs, n = 5.0, 3000
    t = np.arange(n) / fs
    bg = st.ar_simulate(st.ARModel(np.array([0.95]), 1.0), rng.standard_normal(n))
    x = bg + 0.8 * np.cos(2 * np.pi * 0.31 * t + 1.0)
    sp = st.multitaper_ftest(x, fs)
    i = int(np.argmax(sp.F * (sp.f > 0.05)))
    assert sp.f[i] == pytest.approx(0.31, abs=sp.bandwidth / 4)
    assert sp.amplitude[i] == pytest.approx(0.8, rel=0.15)
    assert sp.pvalue()[i] < 1e-4  # F(2, 8): K = 5 tapers
    f, se = st.line_frequency(x, t, 0.30, rel_window=0.1)
    assert abs(f - 0.31) < 3 * se + 1e-4


def test_harmonic_families_group_integer_ratios():
    fams = st.group_harmonics(np.array([0.0315, 0.063, 0.0946, 1.06]), resolution=0.002)
    assert len(fams) == 2
    assert fams[0].f0 == pytest.approx(0.0315, rel=0.01)
    assert [m for m, _ in fams[0].members] == [1, 2, 3]
    rng = np.random.default_rng(6)
    t = np.arange(3000) / 5.0
    x = rng.standard_normal(3000) + 0.2 * np.cos(2 * np.pi * 0.0315 * t) \
        + 0.15 * np.sin(2 * np.pi * 0.063 * t)
    F, p, amps = st.harmonic_family_test(x, t, 0.0315, 2)
    assert p < 1e-6 and amps[0] == pytest.approx(0.2, rel=0.3)


# --------------------------------------------------------------------------
# Bad inputs
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_record(tmp_path_factory):
    """A 200 s no-effect record of press2 (the blade-free model) as a CSV."""
    user = plant_a()
    syn = make_hidden_effect_data(user, "none", seed=3, operation=Operation(duration=200.0),
                                  signal_rms=False)
    path = tmp_path_factory.mktemp("rec") / "rec.csv"
    syn.to_csv(path)
    return user, syn, path


def _write(tmp_path: Path, cols: dict, name: str = "bad.csv") -> Path:
    import csv

    path = tmp_path / name
    keys = list(cols)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for row in zip(*[cols[k] for k in keys], strict=True):
            w.writerow(["" if (isinstance(v, float) and not math.isfinite(v)) else f"{v:.10g}"
                        for v in row])
    return path


def test_reading_a_valid_record(small_record):
    user, syn, path = small_record
    data = read_measured(path, user)
    assert data.n_units == 2 and data.notes == ()
    assert len(data.marks[2][0]) > 150  # ~1.06 marks per second
    # extra columns are ignored, the truth sidecar is never read
    assert not any("truth" in n for n in data.notes)


def test_without_commands_the_servo_is_inverted_from_the_positions(small_record, tmp_path):
    # u_k is optional: the model is then driven by commands that make its
    # compensator servo reproduce the measured positions dl_k
    user, syn, _ = small_record
    cols = {k: v for k, v in syn.columns.items() if not k.startswith("u_")}
    data = read_measured(_write(tmp_path, cols), user)
    assert data.commands is None
    res = diagnose(data, user, config=DiagnosisConfig(diagnostics=False, bootstrap=50))
    assert res.effect == "none"
    noise = syn.truth["noise_rms"]["e_2"]
    assert res.gap_before["residual_rms"]["e_2"] < 1.3 * noise


def test_missing_column_is_named(small_record, tmp_path):
    user, syn, _ = small_record
    cols = {k: v for k, v in syn.columns.items() if k != "T_1"}
    with pytest.raises(DataFileError, match=r"bad\.csv.*missing column 'T_1'.*T_0, T_1"):
        read_measured(_write(tmp_path, cols), user)


def test_time_not_increasing_is_refused(small_record, tmp_path):
    user, syn, _ = small_record
    cols = dict(syn.columns)
    t = cols["t"].copy()
    t[500] = t[498]
    cols["t"] = t
    with pytest.raises(DataFileError, match=r"bad\.csv.*column 't' is not increasing.*row 501"):
        read_measured(_write(tmp_path, cols), user)


def test_micrometres_in_a_metres_column_are_refused(small_record, tmp_path):
    user, syn, _ = small_record
    cols = dict(syn.columns)
    cols["e_2"] = cols["e_2"] * 1e6
    with pytest.raises(DataFileError, match=r"column 'e_2'.*expected metres.*um"):
        read_measured(_write(tmp_path, cols), user)


@pytest.mark.parametrize("column, factor, hint", [
    ("T_2", 1e-3, "kN"), ("v", 60.0, "m/min"), ("dl_2", 1e6, "um or mm")])
def test_implausible_units_are_refused(small_record, tmp_path, column, factor, hint):
    user, syn, _ = small_record
    cols = dict(syn.columns)
    cols[column] = cols[column] * factor
    with pytest.raises(DataFileError, match=rf"column '{column}'.*{hint}"):
        read_measured(_write(tmp_path, cols), user)


def test_short_gaps_are_repaired_and_reported_long_ones_refused(small_record, tmp_path):
    user, syn, _ = small_record
    cols = dict(syn.columns)
    T1 = cols["T_1"].copy()
    T1[1000:1050] = np.nan  # 0.5 s of empty cells
    cols["T_1"] = T1
    keep = np.ones(len(cols["t"]), bool)
    keep[5000:5080] = False  # a 0.8 s gap in time
    short = {k: v[keep] for k, v in cols.items()}
    data = read_measured(_write(tmp_path, short, "short.csv"), user)
    assert any("T_1" in n and "50 empty cells" in n for n in data.notes)
    assert any("resampled" in n for n in data.notes)
    assert np.all(np.isfinite(data.tensions))
    T1 = cols["T_1"].copy()
    T1[2000:2500] = np.nan  # 5 s
    with pytest.raises(DataFileError, match=r"column 'T_1': 5.01 s of empty cells"):
        read_measured(_write(tmp_path, {**cols, "T_1": T1}), user)
    keep = np.ones(len(cols["t"]), bool)
    keep[5000:5500] = False
    with pytest.raises(DataFileError, match=r"column 't': a gap of 5.01 s"):
        read_measured(_write(tmp_path, {k: v[keep] for k, v in cols.items()}), user)


def test_record_too_short_is_an_error(small_record, tmp_path):
    user, syn, _ = small_record
    cols = {k: v[:4000] for k, v in syn.columns.items()}  # 40 s
    with pytest.raises(DataFileError, match=r"column 't' spans 39.99 s.*at least 60 s"):
        read_measured(_write(tmp_path, cols), user)


def test_too_short_for_the_crank_is_a_stated_limitation(small_record):
    # 200 s: the estimation part holds ~3.6 crank periods, not the 8 a line at
    # a known frequency needs; the doctor blade is not tested, and says so
    user, syn, path = small_record
    res = diagnose(read_measured(path, user), user, config=DiagnosisConfig(diagnostics=False))
    assert not any(c.effect == "doctor_blade" for c in res.candidates)
    lim = [x for x in res.limitations if x.startswith("doctor_blade@")]
    assert len(lim) == 2 and "crank periods" in lim[0] and "at least 8" in lim[0]
    assert res.effect == "none"
    assert "limitations" in res.to_json() and res.to_json()["limitations"]


def test_data_for_another_press_is_refused(small_record):
    _, syn, path = small_record
    with pytest.raises(DataFileError, match="missing column 'T_3'"):
        read_measured(path, load_plant("press8"))


# --------------------------------------------------------------------------
# Plant file, outputs, command line
# --------------------------------------------------------------------------
def test_plant_edits_keep_comments_and_load_back():
    p2 = load_plant("press2")
    new = p2.with_effect("cylinder_eccentricity", enabled=True, units=(1,), runout=1.5e-5,
                         phase=0.25)
    edits = [("effects.cylinder_eccentricity", "enabled", True),
             ("effects.cylinder_eccentricity", "units", [1]),
             ("effects.cylinder_eccentricity", "runout", 1.5e-5),
             ("effects.cylinder_eccentricity", "phase", 0.25)]
    text, how = updated_plant_text(p2, new, edits, ["step: eccentricity at unit 1"])
    assert how == "edited"
    assert "# m: 20 um runout, a worn bearing or shell [regctl diagnose]" in text
    assert "# press2: a 2-unit press with press8's parameters" in text
    back = parse_plant(tomllib.loads(text), "x")
    assert back.effect("cylinder_eccentricity").at(1)
    assert back.effect("cylinder_eccentricity").params.runout == 1.5e-5
    # a key that was absent is added to its table
    t2 = apply_edits(text, [("unit 2", "nip_force", 450.0)], new)
    assert parse_plant(tomllib.loads(t2), "x").unit(2).nip_force == 450.0


def test_a_plant_without_source_text_is_serialised_completely():
    p = plant_b()
    text = plant_to_toml(p)
    back = parse_plant(tomllib.loads(text), p.source)
    assert back == p


def _cli(*argv: str) -> int:
    ap = argparse.ArgumentParser(prog="regctl")
    sub = ap.add_subparsers(dest="command")
    cli_diagnose.register(sub)
    args = ap.parse_args(list(argv))
    return args.func(args)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """regctl synth + regctl diagnose through the command-line module."""
    from importlib import resources

    d = tmp_path_factory.mktemp("cli")
    text = resources.files("regctl.data").joinpath("press2.toml").read_text()
    user = plant_a()
    edits = [(f"effects.{e}", "enabled", False)
             for e in ("doctor_blade", "web_slip", "compensator_span_change",
                       "differential_strain")]
    text = apply_edits(text, edits, user).replace('name = "press2"', 'name = "press<2>&"')
    (d / "user.toml").write_text(text)
    assert _cli("synth", "--plant", str(d / "user.toml"), "--effect",
                "cylinder_eccentricity", "--seed", "2", "--duration", "240",
                "--out", str(d / "m.csv")) == 0
    assert _cli("diagnose", str(d / "m.csv"), "--plant", str(d / "user.toml"),
                "--out", str(d / "out")) == 0
    return d


def test_cli_writes_the_three_outputs(cli_run):
    out = cli_run / "out"
    doc = json.loads((out / "diagnosis.json").read_text())
    for key in ("effect", "unit", "parameters", "candidates", "gap_before", "gap_after",
                "steps"):
        assert key in doc
    truth = json.loads((cli_run / "m.truth.json").read_text())
    assert doc["effect"] == "cylinder_eccentricity" and doc["unit"] == truth["unit"]
    assert len(doc["steps"]) == 1
    assert {"runout", "phase"} <= set(doc["parameters"])
    assert all("score" in c and "unit" in c for c in doc["candidates"])
    p = load_plant(out / "plant_updated.toml")
    assert p.effect("cylinder_eccentricity").at(truth["unit"])
    assert "[regctl diagnose]" in (out / "plant_updated.toml").read_text()
    html = (out / "index.html").read_text()
    assert "press&lt;2&gt;&amp;" in html and "press<2>&" not in html
    assert html.count("data:image/png;base64,") == 3
    checker = Path("/work/shared/tools/check_outputs.py")
    if checker.is_file():
        import importlib.util

        spec = importlib.util.spec_from_file_location("check_outputs", checker)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        assert mod.diagnose(str(out)) == []


def test_cli_never_overwrites(cli_run, tmp_path):
    with pytest.raises(OutputExistsError, match="refusing to overwrite"):
        _cli("diagnose", str(cli_run / "m.csv"), "--plant", str(cli_run / "user.toml"),
             "--out", str(cli_run / "out"))
    with pytest.raises(OutputExistsError, match="refusing to overwrite"):
        _cli("synth", "--plant", str(cli_run / "user.toml"), "--effect", "none",
             "--out", str(cli_run / "m.csv"))
    syn = make_hidden_effect_data(plant_a(), "none", seed=0, signal_rms=False,
                                  operation=Operation(duration=70.0))
    with pytest.raises(OutputExistsError, match="refusing to overwrite"):
        syn.to_csv(cli_run / "m.csv")
    assert issubclass(OutputExistsError, FileExistsError)
    # overwrite replaces the CSV and its truth file together, leaving no temporary file
    syn.to_csv(tmp_path / "m.csv")
    syn.to_csv(tmp_path / "m.csv", overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.csv", "m.truth.json"]


def test_write_outputs_is_atomic_and_refuses_a_full_folder(small_record, tmp_path):
    user, syn, path = small_record
    res = diagnose(read_measured(path, user), user,
                   config=DiagnosisConfig(diagnostics=False, bootstrap=50))
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("user data")
    with pytest.raises(FileExistsError):
        write_outputs(res, tmp_path / "full", report=False)
    assert (tmp_path / "full" / "mine.txt").read_text() == "user data"
    write_outputs(res, tmp_path / "new", report=False)
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == [
        "diagnosis.json", "plant_updated.toml"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_synthetic_data_are_seeded_and_hold_only_measured_columns():
    user = plant_a()
    op = Operation(duration=90.0)
    a = make_hidden_effect_data(user, "cylinder_eccentricity", seed=4, operation=op,
                                signal_rms=False)
    b = make_hidden_effect_data(user, "cylinder_eccentricity", seed=4, operation=op,
                                signal_rms=False)
    assert set(a.columns) == {"t", "v", "T_0", "T_1", "T_2", "e_2", "dl_2", "u_2"}
    for k in a.columns:
        assert np.array_equal(a.columns[k], b.columns[k], equal_nan=True)
    assert a.truth == b.truth
    with pytest.raises(SyntheticError, match="already on"):
        make_hidden_effect_data(load_plant("press2"), "doctor_blade", seed=0)
    h = HiddenEffect("doctor_blade", 1, {"load_gradient": 5.0}, {"crank_phase": 1.0})
    c = make_hidden_effect_data(user, "doctor_blade", seed=4, hidden=h, operation=op,
                                signal_rms=False)
    assert c.truth_plant.effect("doctor_blade").at(1)
    assert c.truth_plant.unit(1).crank_phase == 1.0


def test_report_diagnostics_are_calibrated_and_reported(small_record):
    user, syn, path = small_record
    res = diagnose(read_measured(path, user), user,
                   config=DiagnosisConfig(diagnostic_replicates=20))
    d = res.diagnostics_before["T_1"]
    assert set(d["thresholds"]) == {"ljung_box", "xcorr_ratio", "coherence"}
    assert d["values"]["coherence_beta_threshold"] == pytest.approx(0.48, abs=0.01)
    # no effect: the validation residual passes its calibrated whiteness test
    assert not any(v["flags"]["ljung_box"] for v in res.diagnostics_after.values())


# --------------------------------------------------------------------------
# The line-left test's null level
# --------------------------------------------------------------------------
def _fitted_line_residuals(rng, amp_left: float):
    """A line fitted on the first 60 % of a white record, left on the rest."""
    from regctl.diagnose.statistics import fit_ar

    t = np.arange(0.0, 450.0, 0.25)
    f0 = 0.0315
    y = 1.0 * np.sin(2 * np.pi * f0 * t + 0.3) + rng.standard_normal(t.size)
    est = t < 270.0
    X = np.column_stack([np.ones_like(t), np.cos(2 * np.pi * f0 * t), np.sin(2 * np.pi * f0 * t)])
    beta, *_ = np.linalg.lstsq(X[est], y[est], rcond=None)
    beta[1] *= 1.0 - amp_left  # a fit that leaves amp_left of the line
    beta[2] *= 1.0 - amp_left
    r = y - X @ beta
    ar = fit_ar(r[est] - np.mean(r[est]), 4)
    return [r[~est]], [t[~est]], [ar], (f0,)


def test_a_correctly_fitted_line_is_left_at_the_stated_rate_and_a_missed_one_is_found():
    # Null: the line's amplitude and phase estimated on the estimation part,
    # tested on the validation part: flagged at about the stated 1 %, not at
    # the 3 % the fit's own estimation error gives without the inflation.
    from regctl.diagnose.diagnostics import lines_left

    rng = np.random.default_rng(0)
    flagged = flagged_raw = 0
    for _ in range(300):
        rv, tv, ars, fr = _fitted_line_residuals(rng, 0.0)
        flagged += lines_left(rv, tv, ars, fr, fit_duration=270.0)["significant"]
        flagged_raw += lines_left(rv, tv, ars, fr)["significant"]
    assert flagged <= 9, flagged  # 1 % of 300 = 3; binomial 99.9 % bound 9
    assert flagged_raw > 9, flagged_raw  # measured 14: the uncorrected level is not 1 %
    # a fit that leaves 40 % of a line of amplitude 1 (in unit white noise) is found
    found = sum(lines_left(*_fitted_line_residuals(rng, 0.4), fit_duration=270.0)["significant"]
                for _ in range(20))
    assert found >= 18, found
