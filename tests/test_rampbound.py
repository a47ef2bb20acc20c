"""The speed ramp's lower bound (regctl.rampbound, `regctl ramp-bound`,
`compare --ramp-bound`).

Oracles: the LP against problems whose optimum is known in closed form; the
bound against the open loop (zero commands are feasible) and against random
feasible command schedules replayed on the nonlinear press (no schedule in
the bound's class may beat it); the achieved/bound ratio against the rows
by hand.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from regctl.cli import main
from regctl.closedloop import ramp_bound_targets
from regctl.plant import load_plant
from regctl.rampbound import (
    RampBoundError,
    Schedule,
    errors,
    load_bound,
    ramp_bound,
    rate_rows,
    solve_lp,
)
from regctl.scenarios import Scenario
from regctl.simulate import Simulator

SHORT = Scenario("short-ramp", "40 % to 70 % of max speed in 4 s from t = 1 s", 9.0,
                 speed=0.4, ramp_start=1.0, ramp_duration=4.0, ramp_to=0.7)


def test_lp_optimum_of_a_line_is_half_its_span():
    # e0(t) = t on [0, 1], one command acting with gain 1: min max |t + c| = 0.5 at c = -0.5
    t = np.linspace(0.0, 1.0, 401)
    e0 = t[None, :] * 1e-6
    S = np.ones((1, 1, t.size))
    c, p, upper, _ = solve_lp(e0, S, np.ones(t.size, bool), stroke=1.0)
    assert c[0] == pytest.approx(-0.5e-6, abs=1e-12)
    assert p[0] == pytest.approx(0.5e-6, abs=1e-12)
    assert upper == pytest.approx(0.5e-6, abs=1e-12)


def test_lp_respects_stroke_and_rate():
    t = np.linspace(0.0, 1.0, 401)
    e0 = t[None, :] * 1e-6
    S = np.ones((1, 1, t.size))
    # stroke 0.2 um: c = -0.2 um, peak 0.8 um
    c, p, _, _ = solve_lp(e0, S, np.ones(t.size, bool), stroke=0.2e-6)
    assert p[0] == pytest.approx(0.8e-6, abs=1e-12)
    # two commands, each acting alone over one half of the record, the rate
    # limit 0.1 um per slot between them (and from zero to the first)
    S2 = np.zeros((2, 1, t.size))
    S2[0, 0, t <= 0.5] = 1.0
    S2[1, 0, t > 0.5] = 1.0
    G, h = rate_rows([[0, 1]], [np.array([1.0, 1.0])], 0.1e-6, 2)
    c, p, _, _ = solve_lp(e0, S2, np.ones(t.size, bool), stroke=1.0, rates=(G, h))
    # first half: |t + c0| <= p with |c0| <= 0.1 -> p >= 0.4 (at t = 0.5, c0 = -0.1)
    # second half: t in (0.5, 1], |c1 - c0| <= 0.1 -> c1 >= -0.2 ... p >= 0.8 at t = 1
    assert abs(c[0]) <= 0.1e-6 + 1e-12 and abs(c[1] - c[0]) <= 0.1e-6 + 1e-12
    assert p[0] == pytest.approx(0.8e-6, abs=1e-11)


@pytest.fixture(scope="module")
def short_bound():
    plant = load_plant("press2")
    return plant, ramp_bound(plant, SHORT, trust=1e-3, workers=1)


def test_bound_below_open_loop_and_replay_close(short_bound):
    plant, b = short_bound
    assert b.compensators == 1 and b.slots > 5
    assert 0.0 < b.mean < np.mean(b.open_loop)
    # zero commands are feasible: the bound is below the open loop; the
    # linearisation holds: its commands replayed on the nonlinear press
    assert np.mean(b.replayed) == pytest.approx(np.mean(b.upper), rel=0.05)
    assert np.mean(b.upper) >= b.mean - 1e-9


def test_no_feasible_schedule_beats_the_bound(short_bound):
    """Random schedules inside the bound's class (within the stroke and the
    rate limit, zero before the onset), replayed on the nonlinear press:
    none reaches below the bound."""
    plant, b = short_bound
    from regctl.linear_sim import repeat_instants
    from regctl.rampbound import CALL, condition_plant

    cond = condition_plant(plant, "off")
    rep = repeat_instants(cond, SHORT, SHORT.duration, start=SHORT.ramp_start)
    edges = np.unique(np.r_[(np.round(rep / CALL) * CALL)[rep < SHORT.duration - 1e-9],
                            SHORT.duration])
    assert len(edges) - 1 == b.slots
    sim = Simulator(cond)
    rng = np.random.default_rng(3)
    rate = plant.unit(1).compensator_rate
    for _ in range(3):
        steps = rng.uniform(-1, 1, b.slots) * rate * np.diff(edges)
        u = np.clip(np.cumsum(steps), -b.trust, b.trust)[:, None]
        t, e = errors(sim, SHORT, Schedule(edges, u, ramp=True))
        peak = np.max(np.abs(e[:, t >= SHORT.ramp_start]), axis=1)
        assert np.mean(peak) >= b.mean * 0.99


def test_cache_gives_the_same_bound(short_bound):
    plant, b = short_bound
    again = ramp_bound(plant, SHORT, trust=1e-3, workers=1)
    assert again.cached and again.responses_time == 0.0
    assert again.bound == pytest.approx(b.bound, rel=1e-9)


def test_write_and_load_round_trip(short_bound, tmp_path):
    _, b = short_bound
    f = b.write(tmp_path / "bound.json")
    again = load_bound(f)
    assert again.bound == b.bound and again.conditions == b.conditions
    doc = json.loads(f.read_text())
    doc["bound"] = doc["bound"] + [1e-6]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(RampBoundError, match=r"bad.json: bound = .*expected 1 finite peaks"):
        load_bound(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text(json.dumps({"kind": "gains"}))
    with pytest.raises(RampBoundError, match="other.json: kind = 'gains'"):
        load_bound(tmp_path / "other.json")
    del doc["blades"]
    doc["bound"] = b.bound
    (tmp_path / "missing.json").write_text(json.dumps(doc))
    with pytest.raises(RampBoundError, match="missing field 'blades'"):
        load_bound(tmp_path / "missing.json")


def test_not_a_ramp_is_refused():
    with pytest.raises(RampBoundError, match="no speed ramp"):
        ramp_bound(load_plant("press2"), Scenario("flat", "no ramp", 5.0))


def test_ratio_by_hand(short_bound):
    _, b = short_bound
    name = f"{b.scenario} (blades off)"
    rows = []
    for sd, peak in ((0, 1.2 * b.mean), (1, 1.4 * b.mean)):
        rows.append({"strategy": "mpc", "scenario": name, "unit": 2, "seed": sd,
                     "peak_error": peak})
        rows.append({"strategy": "open-loop", "scenario": name, "unit": 2, "seed": sd,
                     "peak_error": 3.0 * b.mean})
    e = ramp_bound_targets(rows, [b])[0]
    assert e["best"] == "mpc"
    assert e["best_ratio"] == pytest.approx(1.3)
    assert e["within_target"] is False
    # ratios 1.2 and 1.4: standard error 0.1, t(0.975, 1 dof) = 12.706
    assert e["strategies"]["mpc"]["ratio"]["half_width"] == pytest.approx(12.706 * 0.1,
                                                                          rel=1e-3)


def test_compare_refuses_a_bound_of_another_plant(short_bound, tmp_path, capsys):
    _, b = short_bound
    f = b.write(tmp_path / "bound.json")
    code = main(["compare", "press8", "--designs", "designs/pid.toml", "--ramp-bound", str(f),
                 "--out", str(tmp_path / "cmp")])
    err = capsys.readouterr().err
    assert code != 0
    assert "bound.json: computed on plant 'press2'" in err and "Traceback" not in err
    assert not (tmp_path / "cmp" / "comparison.csv").exists()


def test_report_checks_ramp_bound_and_other_model():
    """The report's extra checks: each design on the bound's ramp (blades
    off) scored against the bound, and the other registration model's peaks
    beside this one's; the open loop's figures checked against runs made here
    directly on the simulator."""
    from dataclasses import replace

    from regctl.closedloop import other_registration_model, warmup_time
    from regctl.design import strategies  # noqa: F401 - registers the strategies
    from regctl.design.engine import design
    from regctl.design.spec import load_design
    from regctl.rampbound import RampBound, condition_plant
    from regctl.report import ReportSettings, ScenarioRun
    from regctl.report import html as report_html
    from regctl.report.pipeline import _model_checks
    from regctl.scenarios import get_scenario

    plant = load_plant("press2")
    doc = design(replace(load_design("designs/pid.toml"), speeds=(1.0,)), plant)
    fake = RampBound(
        plant=plant.name, plant_fingerprint=plant.fingerprint(), scenario="speed-ramp",
        scenario_parameters={}, blades="off", hold="ramp", notice=0.0, onset=5.0,
        trust=1e-3, split=1, slots=74, compensators=1, rounds=1, bound=[10e-6],
        upper=[10e-6], replayed=[10e-6], open_loop=[19e-6], largest_command=1e-4,
        runtime=1.0, responses_time=1.0, cached=False)
    step = ScenarioRun("tension-step", 20.0)
    settings = ReportSettings(scenarios=(step,), workers=1, ramp_bounds=(fake,),
                              cross_model=True)
    result = {"docs": {"pid": doc}, "runs": {}, "scenarios": (step,)}
    checks = _model_checks(plant, result, settings, 1, None)
    e = checks["ramp_bound"][0]
    sc = get_scenario("speed-ramp")
    cond = condition_plant(plant, "off")
    res = Simulator(cond).run(sc, seed=0, warmup=warmup_time(cond, sc, None))
    ol = np.max(np.abs(res.signals["etrue_2"][res.t >= sc.ramp_start]))
    assert e["strategies"]["open-loop"]["mean_peak"]["mean"] == pytest.approx(ol, rel=1e-9)
    assert e["strategies"]["open-loop"]["ratio"]["mean"] == pytest.approx(ol / 10e-6, rel=1e-9)
    assert e["best"] == "pid"
    x = checks["cross_model"]
    assert (x["press_model"], x["other_model"]) == ("eq19", "material")
    other = other_registration_model(plant)
    sc = replace(get_scenario("tension-step"), duration=20.0)
    res = Simulator(other).run(sc, seed=0, warmup=warmup_time(other, sc, None))
    ol = np.max(np.abs(res.signals["etrue_2"][res.t >= sc.tension_step_time]))
    per = x["scenarios"]["tension-step"]["mean_peak_error_m"]
    assert per["open-loop"]["other_model"] == pytest.approx(ol, rel=1e-9)
    # rendered from the summary's numbers
    summary = {"comparison": checks}
    page = report_html._Page(summary)
    text = report_html._ramp_bound(page) + report_html._cross_model(page)
    assert "achieved / bound" in text and "On the other registration model" in text
    assert f"{ol * 1e6:.3g}" in text
