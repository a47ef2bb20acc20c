"""PI + resonant terms at the crank lines (issue 21, item 2): the runtime's
arithmetic against the resonator written as a filter and as a rotating sum,
the margins and the frequency-error robustness of the design recomputed with
python-control, the prediction never worse than the plain PI's."""

from __future__ import annotations

import dataclasses
import math

import control
import numpy as np
import pytest
from conftest import REPO

from regctl.controller import Observation
from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.engine import controller_from_gains, design
from regctl.design.resonant import ScheduledResonantPI
from regctl.design.spec import DesignFileError, load_design, parse_design
from regctl.linearize import per_repeat_plant
from regctl.model import crank_frequency
from regctl.plant import load_plant

SPEEDS = [0.6, 1.2]


def spec(**opts):
    data = {"design": {"name": "r", "strategy": "pid_resonant", "speeds": SPEEDS},
            "robustness": {"ms_max": 1.6, "pm_min": 45.0, "gm_min": 2.0, "dm_min": 0.3},
            "pid_resonant": {"blade_sensitivity_max": 1.2, **opts}}
    return parse_design(data, "<test pid_resonant>")


@pytest.fixture(scope="module")
def press2():
    return load_plant("press2")


@pytest.fixture(scope="module")
def doc(press2):
    return design(spec(), press2)


@pytest.fixture(scope="module")
def pid_doc(press2):
    data = {"design": {"name": "p", "strategy": "pid", "speeds": SPEEDS},
            "robustness": {"ms_max": 1.6, "pm_min": 45.0, "gm_min": 2.0, "dm_min": 0.3},
            "pid": {"blade_sensitivity_max": 1.2}}
    return design(parse_design(data, "<test pid>"), press2)


def obs(t, e, v, unit=2):
    marks = e is not None
    return Observation(t=t, mark_unit=np.array([unit] if marks else [], dtype=int),
                       mark_time=np.array([t] if marks else []),
                       mark_error=np.array([e] if marks else []), tensions=np.zeros(3),
                       line_speed=v)


def big_limits(kp, ki, kr, ph, hz, speeds=(1.0,)):
    n = len(speeds)
    return ScheduledResonantPI(list(speeds), [[kp]] * n, [[ki]] * n, [[[kr]]] * n,
                               [[[ph]]] * n, [[hz]], [1e3], [1e6], sample_time=0.5)


def test_runtime_is_the_pi_plus_the_resonator_filter():
    """At one mark per period T the command is -(PI + R) e with R(z) =
    T (k_r cos phi - k_r cos(phi - theta) z^-1) / (1 - 2 cos theta z^-1 + z^-2),
    here as scipy's lfilter of those coefficients (the first mark only
    initialises, as the PID's)."""
    from scipy.signal import lfilter

    kp, ki, kr, ph, hz, v, T = -0.4, -0.2, 0.5, 2.3, 0.03, 1.1, 0.9
    c = big_limits(kp, ki, kr, ph, hz)
    c.reset(2, v)
    rng = np.random.default_rng(3)
    e = rng.normal(size=60) * 1e-5
    u = [c.step(obs(T * (i + 1), e[i], v))[0] for i in range(len(e))]
    theta = 2 * math.pi * hz * v * T
    b = T * kr * np.array([math.cos(ph), -math.cos(ph - theta)])
    a = np.array([1.0, -2 * math.cos(theta), 1.0])
    e1 = e[1:]
    ref = -(kp * (e1 - e[0]) + ki * T * np.cumsum(e1) + lfilter(b, a, e1))
    np.testing.assert_allclose(u[1:], ref, rtol=1e-9, atol=1e-15)
    assert u[0] == 0.0


def test_resonator_state_is_the_rotating_sum_over_missing_marks_and_speed_changes():
    """X after a mark = sum_m T_m e_m exp(j 2 pi sum of f(v) dt from t_m on):
    a missing mark (NaN or absent) makes the next T longer and the state turns
    by the crank's angle over it; the frequency follows the speed given at
    each call (here: the speed changes between marks)."""
    hz = 0.03
    c = big_limits(-0.3, -0.1, 0.0, 0.0, hz)  # zero resonator gain: X still runs
    c.reset(2, 1.0)
    rng = np.random.default_rng(1)
    t, marks, angle_at = 0.0, [], []
    angle = 0.0  # crank angle accumulated by the runtime's own convention
    last = None
    for _ in range(40):
        t += 0.7 + 0.4 * rng.random()
        v = 0.8 + 0.5 * rng.random()
        kind = rng.choice(["mark", "nan", "none"], p=[0.7, 0.15, 0.15])
        e = rng.normal() * 1e-5
        c.step(obs(t, e if kind == "mark" else (np.nan if kind == "nan" else None), v))
        if kind != "mark":
            continue
        if last is None:  # the first mark only initialises
            last = t
            continue
        T = t - last
        angle += 2 * np.pi * hz * v * T  # the speed at the call of this mark
        last = t
        marks.append((T, e))
        angle_at.append(angle)
        X = sum(Tm * em * np.exp(1j * (angle - am)) for (Tm, em), am in
                zip(marks, angle_at, strict=True))
        assert c.X[0, 0] == pytest.approx(X, rel=1e-9, abs=1e-18)
    assert len(marks) > 15


def test_gain_changes_between_speeds_are_bumpless():
    """Velocity form: a speed change between two calls with no mark leaves the
    command where it was, and the next increment uses the new gains."""
    c = ScheduledResonantPI([0.6, 1.5], [[-0.3], [-0.6]], [[-0.1], [-0.4]],
                            [[[0.2]], [[0.9]]], [[[1.0]], [[2.5]]], [[0.03]], [0.05], [1.0])
    c.reset(2, 0.6)
    u, t = [], 0.0
    for i in range(40):
        t += 0.05
        v = 0.6 if i < 22 else 1.5
        u.append(c.step(obs(t, 1e-5 if i % 5 == 0 else None, v))[0])
    du = np.abs(np.diff(u))
    assert du[20] == 0.0 and du[21] == 0.0  # the gains changed, no mark: no move
    assert du[24] > 0.0


def test_anti_windup_keeps_the_state_bounded():
    """At the stroke the resonator turns without integrating: a huge error held
    for many marks leaves |X| where the first unclamped mark put it."""
    c = ScheduledResonantPI([1.0], [[-0.5]], [[-0.3]], [[[0.5]]], [[[0.7]]], [[0.03]],
                            [0.01], [1e3])
    c.reset(2, 1.0)
    for i in range(200):
        u = c.step(obs(0.9 * (i + 1), 1.0, 1.0))
    assert abs(u[0]) == pytest.approx(0.01)
    assert abs(c.X[0, 0]) == 0.0  # every update clamped: never integrated


# ------------------------------------------------------------------ design
def loop_tf(g: dict, ss, speed: float, scale: float = 1.0):
    """L = C P with C from the gains file, written as python-control transfer
    functions (``scale``: the resonators' frequency times this factor)."""
    Ts = ss.dt
    z = control.tf([1, 0], [1], Ts)
    C = g["kp"] + g["ki"] * Ts * z / (z - 1)
    for t in g["resonant"]:
        th = 2 * math.pi * t["hz_per_mps"] * scale * speed * Ts
        kr, ph = t["gain"], t["phase_rad"]
        C = C + control.tf(Ts * kr * np.array([math.cos(ph), -math.cos(ph - th), 0.0]),
                           [1.0, -2 * math.cos(th), 1.0], Ts)
    return control.ss(C) * ss


def margins_of(L, Ts):
    """(Ms, PM deg, GM, delay margin s, stable) of a discrete loop: poles of the
    closed loop from python-control, the rest from L evaluated on a dense linear
    grid (python-control's stability_margins finds crossovers that are not
    there on this 35th-order loop: its polynomial roots are ill-conditioned)."""
    cl = control.feedback(L, 1)
    stable = bool(np.all(np.abs(control.poles(cl)) < 1))
    w = np.linspace(1e-4, math.pi / Ts * (1 - 1e-9), 60000)
    Lw = np.asarray(control.frequency_response(L, w).complex).ravel()
    ms = float(np.max(np.abs(1 / (1 + Lw))))
    pm, dm = math.inf, math.inf
    for i in np.flatnonzero(np.diff(np.sign(np.abs(Lw) - 1))):
        lag = (np.angle(Lw[i]) + math.pi) % (2 * math.pi)
        pm = min(pm, math.degrees(min(lag, 2 * math.pi - lag)))
        dm = min(dm, lag / w[i])
    gm = math.inf
    for i in np.flatnonzero(np.diff(np.sign(Lw.imag))):
        if Lw.real[i] < 0 and abs(Lw[i]) < 1:
            gm = min(gm, 1 / abs(Lw[i]))
    return ms, pm, gm, dm, stable


def test_margins_met_with_the_resonators_at_every_grid_speed(doc, press2):
    assert doc["spec_met"], doc["unmet"]
    n_res = 0
    for e in doc["schedule"]:
        lp = per_repeat_plant(press2, e["speed"])
        g = e["loops"]["2"]
        n_res += len(g["resonant"])
        L = loop_tf(g, lp.siso(2), e["speed"])
        ms, pm, gm, dm, stable = margins_of(L, lp.dt)
        assert stable
        assert ms <= 1.6 * 1.01 and pm >= 45.0 * 0.99 and gm >= 2.0 * 0.99
        assert dm >= 0.3
        # the resonator's frequency is the crank's, from the blade gearing
        for t in g["resonant"]:
            assert t["hz_per_mps"] * e["speed"] == pytest.approx(
                t["harmonic"] * crank_frequency(press2, 2, e["speed"]), rel=1e-9)
        assert g["plc_numbers"] <= 10
    assert n_res == len(SPEEDS)  # a resonator at every speed on press2


def line_gain(L, f_hz):
    w = np.array([2 * math.pi * f_hz])
    Lw = np.asarray(control.frequency_response(L, w).complex).ravel()[0]
    return abs(1 / (1 + Lw))


@pytest.mark.parametrize("error", [-0.1, 0.1])
def test_a_ten_percent_frequency_error_keeps_half_the_benefit(doc, press2, error):
    """The line-speed estimate 10 % off: the resonator sits at (1 + error)
    times the crank frequency; |S| at the true line stays below 0.5 (at least
    half the open loop's line removed; nominally |S| = 0 there) and below the
    plain PI's, and the loop stays stable."""
    for e in doc["schedule"]:
        v = e["speed"]
        lp = per_repeat_plant(press2, v)
        g = e["loops"]["2"]
        f = crank_frequency(press2, 2, v)
        nominal = line_gain(loop_tf(g, lp.siso(2), v), f * (1 + 1e-7))
        assert nominal < 1e-3
        L = loop_tf(g, lp.siso(2), v, scale=1 + error)
        s_true = line_gain(L, f)
        assert 1 - s_true >= 0.5 * (1 - nominal)
        pi_only = loop_tf({"kp": g["pid_reference"]["kp"], "ki": g["pid_reference"]["ki"],
                           "resonant": []}, lp.siso(2), v)
        assert s_true < line_gain(pi_only, f)
        assert np.all(np.abs(control.poles(control.feedback(L, 1))) < 1)


def predicted_rms(L, Ts, lines, noise_var):
    """sqrt(sum |D|^2 / 2 |S(w_l)|^2 + sigma^2 mean |T|^2), from python-control."""
    var = sum(0.5 * a ** 2 * line_gain(L, f) ** 2 for f, a in lines)
    w = np.linspace(0, math.pi / Ts, 20001)[1:]
    Lw = np.asarray(control.frequency_response(L, w).complex).ravel()
    return math.sqrt(var + noise_var * np.mean(np.abs(Lw / (1 + Lw)) ** 2))


def test_never_predicted_worse_than_the_plain_pi(doc, pid_doc, press2):
    """The no-resonator candidate is the ``pid`` strategy's PI (same gains),
    and the design's predicted register error (blade lines and mark noise, the
    resonator nominal) is at most the plain PI's; on press2 well below it."""
    nv = press2.sensor.mark_noise ** 2 + press2.sensor.mark_resolution ** 2 / 12
    for e, ep in zip(doc["schedule"], pid_doc["schedule"], strict=True):
        v = e["speed"]
        g, gp = e["loops"]["2"], ep["loops"]["2"]
        assert g["pid_reference"]["kp"] == pytest.approx(gp["kp"], rel=1e-12)
        assert g["pid_reference"]["ki"] == pytest.approx(gp["ki"], rel=1e-12)
        lp = per_repeat_plant(press2, v)
        lines = [(ln["frequency_hz"] * (1 + 1e-7), ln["open_loop_amplitude_m"])
                 for ln in g["lines"]]
        r = predicted_rms(loop_tf(g, lp.siso(2), v), lp.dt, lines, nv)
        p = predicted_rms(loop_tf({**gp, "resonant": []}, lp.siso(2), v), lp.dt, lines, nv)
        assert r <= p
        assert r < 0.7 * p
        assert g["predicted"]["rms_m"] == pytest.approx(r, rel=0.02)


def test_no_blade_no_resonator_the_plain_pi(press2):
    """With the blades off there is no line: the design is the plain PI."""
    quiet = press2.with_effect("doctor_blade", enabled=False)
    d = design(spec(), quiet)
    pid = design(parse_design({"design": {"name": "p", "strategy": "pid", "speeds": SPEEDS},
                               "robustness": {"ms_max": 1.6, "pm_min": 45.0, "gm_min": 2.0,
                                              "dm_min": 0.3}}, "<p>"), quiet)
    for e, ep in zip(d["schedule"], pid["schedule"], strict=True):
        g = e["loops"]["2"]
        assert g["resonant"] == [] and g["lines"] == []
        assert g["kp"] == ep["loops"]["2"]["kp"] and g["ki"] == ep["loops"]["2"]["ki"]
    ctrl = controller_from_gains(d, quiet)
    ctrl.reset(2, 1.0)
    assert np.all(ctrl.step(obs(1.0, 1e-5, 1.0)) == 0.0)


def test_linear_closed_loop_cuts_the_blade_line(doc, pid_doc, press2):
    """On the linear press at 1.2 m/s (steady: the blade line and mark noise,
    warm-up cut off) the resonant loop's RMS register error is well below the
    PID's."""
    from regctl.linear_sim import run_linear
    from regctl.scenarios import get_scenario

    v = 1.2
    lp = per_repeat_plant(press2, v)
    sc = dataclasses.replace(get_scenario("steady"), speed=v / press2.line.max_speed,
                             duration=240.0)
    rms = {}
    for name, d in (("res", doc), ("pid", pid_doc)):
        out = run_linear(lp, press2, sc, controller_from_gains(d, press2), seed=0)
        late = out["t"] > 120.0
        rms[name] = float(np.sqrt(np.mean(out["e"][0, late] ** 2)))
    assert rms["res"] < 0.6 * rms["pid"], rms


@pytest.mark.parametrize("key,value,expected", [
    ("frequency_error", 0.6, "[0, 0.5)"), ("harmonic_fraction", 0.0, "> 0"),
    ("frequency_eror", 0.1, "did you mean 'frequency_error'"),
])
def test_bad_options_are_named(key, value, expected):
    with pytest.raises(DesignFileError, match=key) as err:
        parse_design({"design": {"name": "x", "strategy": "pid_resonant", "speeds": [1.0]},
                      "pid_resonant": {key: value}}, "f.toml")
    assert "f.toml" in str(err.value) and expected in str(err.value)


def test_design_file_loads():
    s = load_design(REPO / "designs" / "pid_resonant.toml")
    assert s.strategy == "pid_resonant" and s.options["frequency_error"] == 0.1


def test_export_lowers_both_formats_and_names_the_pairs(doc, press2, tmp_path):
    # (C equal to this runtime in closed loop, and the ST parsed by blark:
    # tests/test_export.py)
    from regctl.export import SUPPORTED, ExportError, lower

    for fmt in ("st", "c"):
        assert ("pid_resonant", fmt) in SUPPORTED
        assert lower(doc, press2, fmt=fmt).strategy == "pid_resonant"
    with pytest.raises(ExportError, match="pairs that exist are .*pid_resonant/st"):
        lower({**doc, "strategy": "pid_resonant_x"}, press2, fmt="st")


def test_report_loop_hook_is_the_designed_loop(doc, press2):
    """The registry's loop hook (what the report plots) is C P with the
    resonators, as python-control has it from the gains file's numbers."""
    from regctl.design.loops import exposes_loop, strategy_loops

    assert exposes_loop("pid_resonant")
    for i, e in enumerate(doc["schedule"]):
        lp = per_repeat_plant(press2, e["speed"])
        w = np.linspace(0.01, math.pi / lp.dt * 0.99, 300)
        L = strategy_loops(doc, i, lp, w, {})[2]
        ref = np.asarray(control.frequency_response(
            loop_tf(e["loops"]["2"], lp.siso(2), e["speed"]), w).complex).ravel()
        np.testing.assert_allclose(L, ref, rtol=1e-6)
