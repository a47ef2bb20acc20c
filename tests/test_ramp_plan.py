"""The feed-forward plan over a drive ramp (regctl.design.ramp_plan, issue 4):
its model against the nonlinear press, its programme's limits, the two
degrees of freedom in closed loop, and what happens without it."""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from regctl.closedloop import warmup_time
from regctl.controller import Observation
from regctl.design import ramp_plan, strategies  # noqa: F401 - registers the strategies
from regctl.design.engine import GainsFileError, controller_from_gains, design
from regctl.design.ramp_plan import (
    PlannedRampController,
    RampPlanner,
    RampPlanOptions,
    SpeedRamp,
)
from regctl.design.spec import DesignFileError, parse_design
from regctl.linear_sim import run_linear
from regctl.linearize import per_repeat_plant
from regctl.plant import load_plant
from regctl.scenarios import get_scenario
from regctl.simulate import Simulator


def _design(plant, plan: bool, strategy: str = "lqr"):
    data = {"design": {"name": "x", "strategy": strategy, "speeds": [0.6, 0.9, 1.2, 1.5]},
            "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7},
            strategy: {"ramp_plan": plan}}
    doc = design(parse_design(data, "<test ramp plan>"), plant)
    assert doc["spec_met"]
    return doc


@pytest.fixture(scope="module")
def press8_docs():
    plant = load_plant("press8")
    return plant, {p: _design(plant, p) for p in (False, True)}


def _standard_ramp(plant) -> SpeedRamp:
    """speed-ramp's ramp, in the scenario's time (no warm-up)."""
    sc = get_scenario("speed-ramp")
    v = plant.line.max_speed
    return SpeedRamp(sc.ramp_start, sc.speed * v, sc.ramp_to * v,
                     (sc.ramp_to - sc.speed) * v / sc.ramp_duration)


def _replayed(plant, plan):
    """speed-ramp open loop and with ``plan``'s commands replayed on the
    nonlinear press, and at the plan's samples after the ramp's start the
    RMS of (press - plan) and of the open loop's register [m]."""
    sc = get_scenario("speed-ramp")
    sim = Simulator(plant)
    free = sim.run(sc, seed=0)
    res = sim.run(sc, seed=0, commands=lambda t: np.array([plan.command(x) for x in t]).T)
    ts = plan.times[(plan.times > plan.ramp.t_start) & (plan.times < sc.duration)]
    at = lambda r: np.array([np.interp(ts, r.t, r.signals[f"etrue_{k}"])  # noqa: E731
                             for k in range(2, plant.n_units + 1)])
    want = np.array([[plan.register_at(k, t) for t in ts] for k in range(2, plant.n_units + 1)])
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    return free, res, rms(at(res) - want), rms(at(free))


def test_the_plan_predicts_the_nonlinear_press():
    """The plan's commands replayed open loop on the nonlinear press (blades
    off: nothing but the ramp) give, at the knots, the registers the plan
    predicted, and cut the ramp's mean peak.  Measured (kinematic
    compensator): open loop 35.5, replayed 22.7 um; from the first knot on
    planned 10.0, replayed 18.6 um.  The ramp's start rings the line shaft
    between the knots (28 um on colour 2 50 ms in, open loop and planned
    alike: no command made at the start reaches it), and one transit later
    eq 1's delayed cylinder term brings it back, again between the knots the
    per-repeat plant samples; at the knots the plan misses by 2.5 um RMS of
    the ramp's 16.8 (eq 1 as printed: the same).  The plan's knot-only
    objective cannot see these transients (docs/findings.md)."""
    plant = load_plant("press8").with_effect("doctor_blade", enabled=False)
    ramp = _standard_ramp(plant)
    plan = RampPlanner(plant).plan(ramp)
    assert plan.status == "optimal"
    free, res, miss, size = _replayed(plant, plan)
    # the model's error at the knots is a small part of what the ramp does
    assert miss < 0.2 * size, (miss, size)
    N = plant.n_units
    # and the replay's peaks are well below the open loop's
    peak = lambda r: np.mean([np.abs(r.signals[f"etrue_{k}"][r.t >= ramp.t_start]).max()  # noqa: E731
                              for k in range(2, N + 1)])
    assert peak(res) < 0.8 * peak(free), (peak(res), peak(free))


def test_the_plan_keeps_its_limits():
    """Knot to knot within rate_fraction of each compensator's rate limit,
    inside half the stroke, zero until the ramp's start plus the latency,
    held after its last knot."""
    plant = load_plant("press8")
    ramp = _standard_ramp(plant)
    opts = RampPlanOptions(rate_fraction=0.3, travel_weight=0.0, latency=0.3)
    plan = RampPlanner(plant, opts).plan(ramp)
    assert plan.status == "optimal"
    rate = np.array([plant.unit(k - 1).compensator_rate for k in range(2, plant.n_units + 1)])
    stroke = np.array([plant.unit(k - 1).compensator_stroke
                       for k in range(2, plant.n_units + 1)])
    steps = np.abs(np.diff(plan.commands, axis=1))
    spans = np.diff(plan.knots)
    assert np.all(steps <= opts.rate_fraction * rate[:, None] * spans[None, :] + 1e-12)
    assert np.all(np.abs(plan.commands) <= 0.5 * stroke[:, None] + 1e-12)
    t0 = ramp.t_start + opts.latency
    assert plan.knots[0] == t0 and np.all(plan.commands[:, 0] == 0.0)
    assert np.allclose(plan.command(t0 - 1.0), 0.0)
    assert np.allclose(plan.command(plan.knots[-1] + 100.0), plan.commands[:, -1])
    assert plan.planned_peak.mean() < 0.8 * plan.free_peak.mean()
    assert np.all(np.isfinite(plan.register)) and np.all(np.isfinite(plan.tensions))
    # the same ramp again is the same plan, made once
    assert RampPlanner(plant, opts).plan(ramp) is plan


def test_a_failed_programme_plans_nothing_and_says_so(monkeypatch):
    """If HiGHS fails, the plan's commands are zero (the feedback design
    alone), its prediction is the free response, and its status says why."""
    plant = load_plant("press8")
    ramp = _standard_ramp(plant)
    monkeypatch.setattr(ramp_plan, "_PLANS", {})  # not a plan made before
    monkeypatch.setattr(ramp_plan, "linprog", lambda *a, **k: SimpleNamespace(
        status=4, x=None, message="numerical difficulties (forced)"))
    plan = RampPlanner(plant).plan(ramp)
    assert plan.status.startswith("LP failed") and "forced" in plan.status
    assert np.all(plan.commands == 0.0)
    assert np.allclose(plan.planned_peak, plan.free_peak)
    assert np.all(np.isfinite(plan.register))


def test_the_plan_cuts_the_press8_ramp_peak(press8_docs):
    """Two degrees of freedom on press8's speed-ramp (blades running): the
    LQG alone 23.5 um mean peak, with the plan 17.1 um (measured, kinematic
    compensator, seed 0).  The linear prediction of the same loop agrees
    within 15 % once the ramp's first repeat has passed (its start rings the
    line shaft between the marks, which the per-repeat plant cannot see)."""
    plant, docs = press8_docs
    sc = get_scenario("speed-ramp")
    w = warmup_time(plant, sc, None)
    peaks = {}
    for p, doc in docs.items():
        ctrl = controller_from_gains(doc, plant)
        assert isinstance(ctrl, PlannedRampController) == p
        res = Simulator(plant).run(sc, controller=ctrl, seed=0, warmup=w)
        keep = res.t >= sc.ramp_start
        u = np.array([res.signals[f"u_{k}"] for k in range(2, plant.n_units + 1)])
        assert np.all(np.isfinite(u))
        peaks[p] = np.mean([np.abs(res.signals[f"etrue_{k}"][keep]).max()
                            for k in range(2, plant.n_units + 1)])
        if p:
            (plan, _), = ctrl.plans
            assert plan.status == "optimal"
            res_plan = res
    assert peaks[True] < 0.85 * peaks[False], peaks
    lin = run_linear(per_repeat_plant(plant, plant.line.nominal_speed), plant, sc,
                     controller_from_gains(docs[True], plant), seed=0, warmup=w)
    after = sc.ramp_start + plant.unit(1).circumference / sc.initial_speed(plant)
    keep = lin["t"] >= after
    lin_peak = np.abs(lin["e"][:, keep]).max(axis=1).mean()
    nl_peak = np.mean([np.abs(res_plan.signals[f"etrue_{k}"][res_plan.t >= after]).max()
                       for k in range(2, plant.n_units + 1)])
    assert abs(lin_peak - nl_peak) < 0.15 * nl_peak, (lin_peak, nl_peak)


def _obs(t, ref=math.nan, target=math.nan, rate=math.nan, n=8, marks=(), start=math.nan):
    units = np.array([k for k, _ in marks], int)
    return Observation(t=t, mark_unit=units, mark_time=np.full(len(units), t),
                       mark_error=np.array([e for _, e in marks], float),
                       tensions=np.full(n + 1, 500.0), line_speed=0.6 if math.isnan(ref) else ref,
                       speed_reference=ref, speed_target=target, speed_rate=rate,
                       speed_ramp_start=start)


def test_without_the_drive_the_feedback_runs_alone(press8_docs):
    """No drive information (NaN), no plan: the commands are the feedback
    design's, call for call."""
    plant, docs = press8_docs
    a = controller_from_gains(docs[True], plant)
    b = controller_from_gains(docs[False], plant)
    a.reset(plant.n_units, 0.6)
    b.reset(plant.n_units, 0.6)
    rng = np.random.default_rng(3)
    for i in range(400):
        t = 0.05 * i
        marks = [(k, 1e-5 * rng.standard_normal()) for k in range(2, 9)] if i % 31 == 0 else []
        o = _obs(t, marks=marks)
        assert np.array_equal(a.step(o), b.step(o))
    assert a.plans == []


class _Stub:
    """A feedback controller that holds still and records what it is shown."""

    sample_time = 0.05

    def reset(self, n_units, speed):
        self.seen = []

    def step(self, obs):
        self.seen.append(obs)
        return np.zeros(7)


def test_a_new_request_ends_the_running_plan():
    """The operator changes the set-point mid-ramp: the running plan is held
    where it is and the new ramp is planned from the present speed; the
    feedback never sees the drive's information."""
    plant = load_plant("press8")
    opts = RampPlanOptions(settle_repeats=2, tail_repeats=2)
    ctrl = PlannedRampController(_Stub(), RampPlanner(plant, opts))
    ctrl.reset(plant.n_units, 0.6)
    rate = 0.03
    ctrl.step(_obs(10.0, 0.6, 0.6, rate))
    t, v = 10.05, 0.6015
    u_first = ctrl.step(_obs(t, v, 0.9, rate))  # the ramp 0.6 -> 0.9 started at 10 s
    (p1, end1), = ctrl.plans
    assert end1 == math.inf and p1.ramp.t_start == pytest.approx(10.0)
    assert p1.ramp.v0 == 0.6 and p1.ramp.v1 == 0.9
    assert np.all(np.isfinite(u_first))
    u_before = ctrl.step(_obs(13.0, 0.69, 0.9, rate))
    u_after = ctrl.step(_obs(13.05, 0.6915, 1.2, rate))  # a new set-point
    (q1, e1), (p2, e2) = ctrl.plans
    assert q1 is p1 and e1 == 13.05 and e2 == math.inf
    assert p2.ramp.t_start == 13.05 and p2.ramp.v0 == pytest.approx(0.6915)
    assert np.allclose(ctrl._plan_u(40.0) - p2.command(40.0), p1.command(13.05))
    assert np.all(np.abs(u_after - u_before) < 1e-3)
    assert all(math.isnan(o.speed_target) and math.isnan(o.speed_reference)
               for o in ctrl.inner.seen)


def test_plan_and_preview_together_is_a_clear_error():
    with pytest.raises(DesignFileError, match="f.toml: 'mpc.ramp_plan' and 'mpc.line_preview'"):
        parse_design({"design": {"name": "x", "strategy": "mpc", "speeds": [1.0]},
                      "mpc": {"ramp_plan": True, "line_preview": True}}, "f.toml")


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("ramp_plan", 1, "true or false"),
    ("ramp_plan_points", 5, "an integer from 1 to 4"),
    ("ramp_plan_points", 0, "an integer"),
    ("ramp_plan_points", 1.5, "an integer"),
    ("ramp_plan_travel", -0.1, "a number >= 0.0"),
    ("ramp_plan_travel", "high", "a number"),
])
def test_bad_plan_options_are_named(key, value, expected):
    with pytest.raises(DesignFileError, match=f"f.toml: key 'lqr.{key}'.*{expected}"):
        parse_design({"design": {"name": "x", "strategy": "lqr", "speeds": [1.0]},
                      "lqr": {key: value}}, "f.toml")


@pytest.mark.parametrize(("entry", "expected"), [
    ({"travel_weight": 0.03, "tempo": 1}, "unknown option"),
    ({"rate_fraction": 1.5}, r"rate_fraction: expected a number in \(0, 1\]"),
    ({"settle_repeats": 0}, "settle_repeats: expected an integer >= 1"),
    ({"points": 8}, "points: expected an integer from 1 to 4"),
    ("yes", "expected a table"),
])
def test_a_bad_plan_in_a_gains_file_is_named(press8_docs, entry, expected):
    plant, docs = press8_docs
    doc = dict(docs[True], ramp_plan=entry)
    with pytest.raises(GainsFileError, match=f"ramp_plan.*{expected}"):
        controller_from_gains(doc, plant)


def test_the_feedback_alone_is_unchanged_by_the_option(press8_docs):
    """The plan is feed-forward: the feedback design (gains, filter, margins)
    with ``ramp_plan`` is the design without it."""
    _, docs = press8_docs
    a, b = docs[False]["schedule"], docs[True]["schedule"]
    for ea, eb in zip(a, b, strict=True):
        assert np.array_equal(np.asarray(ea["K"]), np.asarray(eb["K"]))
        assert ea["margins"] == eb["margins"]
    assert docs[False]["ramp_plan"] is None
    assert RampPlanOptions.from_dict(docs[True]["ramp_plan"]) == RampPlanOptions()


def test_a_steep_ramp_starts_from_the_speed_before_it():
    """0.45 -> 1.2 m/s in 10 s: the first slot's mid speed is nearer the
    next plant of the grid, and the state must start settled at 0.45 m/s
    (re-referred into that plant), not at the next plant's own operating
    point (that was a spurious -0.05 m/s speed step: 123 um at the first knot
    of colour 2 against 66 on the nonlinear press).  Commands held still
    (a prohibitive travel weight), blades off."""
    plant = load_plant("press8").with_effect("doctor_blade", enabled=False)
    ramp = SpeedRamp(5.0, 0.45, 1.2, 0.075)
    plan = RampPlanner(plant, RampPlanOptions(travel_weight=1e6)).plan(ramp)
    assert np.abs(plan.commands).max() < 1e-9
    v = plant.line.max_speed
    sc = replace(get_scenario("speed-ramp"), speed=0.45 / v, ramp_to=1.2 / v,
                 ramp_duration=10.0, duration=25.0)
    res = Simulator(plant).run(sc, seed=0)
    knots = plan.times[1:8]
    got = np.array([np.interp(knots, res.t, res.signals[f"etrue_{k}"]) for k in range(2, 9)])
    want = np.array([[plan.register_at(k, t) for t in knots] for k in range(2, 9)])
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    assert rms(got - want) < 0.12 * rms(got), (rms(got - want), rms(got))


def test_a_ramp_that_cannot_be_planned_leaves_the_feedback_alone():
    """A set-point beyond the plant's speed range has no linearisation to
    plan on: no plan, the reason recorded, the commands finite (the
    feedback's; here held still)."""
    plant = load_plant("press8")
    ctrl = PlannedRampController(_Stub(), RampPlanner(plant))
    ctrl.reset(plant.n_units, 1.4)
    ctrl.step(_obs(1.0, 1.4, 1.4, 0.03))
    u = ctrl.step(_obs(1.05, 1.4015, 1.8, 0.03))
    assert ctrl.plans == []
    (why,) = ctrl.unplanned
    assert "1.4 -> 1.8 m/s: not planned" in why and "outside the operating range" in why
    assert np.all(u == 0.0)


def test_an_announced_ramp_is_planned_from_the_announcement():
    """A drive that announces its ramp 3 s ahead (speed_ramp_start in the
    future): the ramp is planned at the announcement, with knots a repeat
    apart at the initial speed before the ramp, commands from the
    announcement plus the latency (zero before), and the register bounded
    from then on; the ramp's start itself makes no second plan."""
    plant = load_plant("press8")
    opts = RampPlanOptions(settle_repeats=2, tail_repeats=2, latency=0.5)
    ctrl = PlannedRampController(_Stub(), RampPlanner(plant, opts))
    ctrl.reset(plant.n_units, 0.6)
    ctrl.step(_obs(9.95, 0.6, 0.6, 0.0))
    ctrl.step(_obs(10.0, 0.6, 0.9, 0.03, start=13.0))
    (plan, end), = ctrl.plans
    assert end == math.inf
    assert plan.ramp == SpeedRamp(13.0, 0.6, 0.9, 0.03, notice=3.0)
    c = plant.unit(1).circumference
    pre = plan.times[plan.times < 13.0]
    assert len(pre) == 2 and np.allclose(np.diff(np.r_[pre, 13.0]), c / 0.6)
    assert pre[0] <= 10.5 < pre[1]
    assert plan.knots[0] == pytest.approx(10.5) and np.all(plan.commands[:, 0] == 0.0)
    assert np.allclose(plan.command(10.4), 0.0)
    assert np.abs(plan.command(12.9)).max() > 0  # the plan acts before the ramp
    before = (plan.times > 10.5) & (plan.times < 13.0)
    assert np.all(np.abs(plan.register[:, before]) <= plan.planned_peak[:, None] + 1e-12)
    ctrl.step(_obs(13.05, 0.6015, 0.9, 0.03, start=13.0))
    assert len(ctrl.plans) == 1
    # the same request without the start time: the ramp is taken to start now
    ctrl2 = PlannedRampController(_Stub(), RampPlanner(plant, opts))
    ctrl2.reset(plant.n_units, 0.6)
    ctrl2.step(_obs(10.0, 0.6, 0.9, 0.03))
    assert ctrl2.plans[0][0].ramp == SpeedRamp(10.0, 0.6, 0.9, 0.03)


def test_a_notice_lets_the_plan_cut_press8_ramp_further(press8_docs):
    """speed-ramp announced 5 s ahead, the plan's commands starting 2 s after
    the announcement (its computing time): the mean peak, scored from the
    announcement, falls (measured 31.1 -> 28.5 um; open loop 60.0), and
    further when the plan bounds the register half-way between its knots
    too (24.3 um: the ramp's register jumps then fall between knots no
    more)."""
    plant, docs = press8_docs
    doc = dict(docs[True], ramp_plan={**docs[True]["ramp_plan"], "latency": 2.0})
    peaks = {}
    two = dict(doc, ramp_plan={**doc["ramp_plan"], "points": 2})
    runs = (("none", 0.0, docs[True]), ("5 s", 5.0, doc), ("5 s, 2 points", 5.0, two))
    for key, notice, d in runs:
        sc = replace(get_scenario("speed-ramp"), ramp_notice=notice)
        ctrl = controller_from_gains(d, plant)
        res = Simulator(plant).run(sc, controller=ctrl, seed=0,
                                   warmup=warmup_time(plant, sc, None))
        keep = res.t >= sc.ramp_start - notice
        peaks[key] = np.mean([np.abs(res.signals[f"etrue_{k}"][keep]).max()
                              for k in range(2, plant.n_units + 1)])
        (plan, _), = ctrl.plans
        assert plan.ramp.notice == pytest.approx(notice, abs=0.06)
    assert peaks["5 s"] < 0.95 * peaks["none"], peaks
    assert peaks["5 s, 2 points"] < 0.95 * peaks["5 s"], peaks


def test_two_points_per_repeat_bound_the_register_between_the_knots():
    """ramp_plan points = 2: the chain steps twice per slot on plants
    sampled twice per repeat; the programme bounds the mid-slot registers as
    well, and its prediction at every sample holds on the nonlinear press
    replaying its commands open loop (blades off)."""
    plant = load_plant("press8").with_effect("doctor_blade", enabled=False)
    ramp = _standard_ramp(plant)
    one = RampPlanner(plant).plan(ramp)
    two = RampPlanner(plant, RampPlanOptions(points=2)).plan(ramp)
    assert two.status == "optimal"
    assert np.all(np.diff(two.times) > 0)
    # a knot a repeat (the ramp's last interval may be shorter: one knot more)
    assert np.all(np.isin(two.knots, two.times))
    assert len(one.knots) <= len(two.knots) <= len(one.knots) + 1
    # transport delay = length over speed: the web at unit 1 when the ramp
    # starts reaches unit 2 one span later; the samples carry that front
    # within 0.25 % of the span's delay (one point per repeat: 1.3 %)
    span = plant.span_length(1)
    tf = np.linspace(ramp.t_start, ramp.t_end, 20001)
    s = np.r_[0.0, np.cumsum(0.5 * (ramp.speed(tf[1:]) + ramp.speed(tf[:-1])) * np.diff(tf))]
    front = float(np.interp(span, s, tf))
    delay = front - ramp.t_start
    assert np.min(np.abs(two.times - front)) < 0.0035 * delay
    assert np.min(np.abs(one.times - front)) > 0.01 * delay
    mid = two.times > ramp.t_start
    assert np.all(np.abs(two.register[:, mid]) <= two.planned_peak[:, None] + 1e-12)
    _, _, miss, size = _replayed(plant, two)
    assert miss < 0.15 * size, (miss, size)




@pytest.mark.parametrize("points", [1, 2, 3, 4])
@pytest.mark.parametrize("v0, v1, rate, notice", [
    (0.6, 1.5, 0.03, 0.0), (1.5, 0.75, 0.0375, 3.0), (0.45, 1.2, 0.075, 0.0),
    (1.0, 1.02, 0.01, 0.0), (1.2, 0.9, 0.03, 5.0)])
def test_the_sample_grid_fits_every_ramp(points, v0, v1, rate, notice):
    """Whatever the ramp and the points per repeat: increasing samples, the
    knots among them, the ramp's start and end both knots, the knots at most
    a repeat of web apart and the samples 1/points of one (to the stretch),
    and the web length between samples equal over the ramp."""
    plant = load_plant("press8")
    ramp = SpeedRamp(10.0, v0, v1, rate, notice)
    planner = RampPlanner(plant, RampPlanOptions(points=points, latency=0.5))
    times, knots, n_ramp = planner.sample_times(ramp)
    assert np.all(np.diff(times) > 0) and np.all(np.diff(knots) > 0)
    assert knots[0] == 0 and knots[-1] < len(times)
    kt = times[knots]
    assert ramp.t_start in kt and kt[n_ramp] == pytest.approx(ramp.t_end)
    c = plant.unit(1).circumference
    tf = np.linspace(times[0], times[-1], 200001)
    vf = ramp.speed(tf)
    s = np.r_[0.0, np.cumsum(0.5 * (vf[1:] + vf[:-1]) * np.diff(tf))]
    web = np.interp(times, tf, s)
    step = np.diff(web)
    assert np.all(step < c / points * 1.5 + 1e-9) and np.all(step > 0)
    assert np.all(np.diff(np.interp(kt, tf, s)) < c * 1.5 + 1e-9)
    during = (times[:-1] >= ramp.t_start - 1e-9) & (times[1:] <= ramp.t_end + 1e-9)
    assert np.ptp(step[during]) < 1e-3 * c
    # the commands start at the announcement plus the latency, or the ramp
    assert kt[0] <= planner.commands_from(ramp) or kt[0] == ramp.t_start


def test_finished_plans_are_folded_and_the_next_ramp_is_a_new_request():
    """Two announced ramps, 0.6 -> 0.9 m/s and back: the first plan, once it
    stopped changing, is folded into constants without a jump in the
    commands, and the second ramp is planned from its own announcement (not
    as a set-point change within the first)."""
    plant = load_plant("press8")
    opts = RampPlanOptions(settle_repeats=2, tail_repeats=2, latency=0.5)
    ctrl = PlannedRampController(_Stub(), RampPlanner(plant, opts))
    ctrl.reset(plant.n_units, 0.6)
    drive = lambda t: (  # noqa: E731  (reference, target, ramp start) of the two ramps
        (0.6, 0.6, math.nan) if t < 10.0 else
        (0.6 + 0.03 * min(max(t - 13.0, 0.0), 10.0), 0.9, 13.0) if t < 50.0 else
        (0.9 - 0.03 * min(max(t - 53.0, 0.0), 10.0), 0.6, 53.0))
    u, folded_at = [], None
    for i in range(1800):
        t = 0.05 * i
        ref, tgt, start = drive(t)
        u.append(ctrl.step(_obs(t, ref, tgt, 0.03 if tgt != ref else 0.0, start=start)))
        if folded_at is None and ctrl.plans and not ctrl._live:
            folded_at = i
    u = np.array(u)
    (p1, e1), (p2, e2) = ctrl.plans
    assert e1 == math.inf and e2 == math.inf  # the first was not ended by the second
    assert p1.ramp == SpeedRamp(13.0, 0.6, 0.9, 0.03, notice=3.0)
    assert p2.ramp == SpeedRamp(53.0, 0.9, 0.6, 0.03, notice=3.0)
    assert folded_at is not None and 0.05 * folded_at < 50.0  # folded before the second
    assert np.abs(u[folded_at] - u[folded_at - 1]).max() < 1e-12
    assert np.allclose(u[-1], p1.command(1e9) + p2.command(1e9))
    assert ctrl._live == []  # both folded once they stopped changing


def test_a_ramp_announced_while_the_last_plan_settles():
    """The second ramp is announced after the first ramp's speed change but
    while its plan still runs (settling): that plan is ended there and the
    new ramp planned from its own announced start and the speed reached."""
    plant = load_plant("press8")
    opts = RampPlanOptions(settle_repeats=2, tail_repeats=2, latency=0.5)
    ctrl = PlannedRampController(_Stub(), RampPlanner(plant, opts))
    ctrl.reset(plant.n_units, 0.6)
    drive = lambda t: (  # noqa: E731
        (0.6, 0.6, math.nan) if t < 10.0 else
        (0.6 + 0.03 * min(max(t - 13.0, 0.0), 10.0), 0.9, 13.0) if t < 24.0 else
        (0.9 - 0.03 * min(max(t - 27.0, 0.0), 10.0), 0.6, 27.0))
    for i in range(700):
        t = 0.05 * i
        ref, tgt, start = drive(t)
        ctrl.step(_obs(t, ref, tgt, 0.03 if tgt != ref else 0.0, start=start))
    (p1, e1), (p2, e2) = ctrl.plans
    assert p1.t_last > 24.0 and e1 == pytest.approx(24.0)
    assert p2.ramp == SpeedRamp(27.0, 0.9, 0.6, 0.03, notice=3.0) and e2 == math.inf
