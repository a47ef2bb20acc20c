"""Crank-synchronous feed-forward (regctl.design.crankff).

Oracles that share no code with the module: a hand-written delay loop whose
line and path are known in closed form (the LMS stability condition and its
rate), harmonic regression of the simulated register at the crank frequency,
and the crank's exact kinematics.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from regctl.controller import HoldController, Observation
from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.crankff import CrankFeedforward
from regctl.design.engine import controller_from_gains, design
from regctl.design.gainsfile import check_gains
from regctl.design.spec import DesignFileError, load_design
from regctl.errors import GainsFileError, RegctlError
from regctl.model import crank_frequency
from regctl.plant import load_plant
from regctl.scenarios import get_scenario

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "designs" / "pid_crank_ff.toml"


def _toy_doc(path_estimate: complex, step: float, amax: float = 10.0) -> dict:
    return {"lines": [{"unit": 1, "harmonic": 1}], "step": step, "amplitude_max_m": amax,
            "schedule": [{"speed": 1.0, "weights": [[[0.0, 0.0]]],
                          "paths": [[[path_estimate.real, path_estimate.imag]]]}]}


def _toy_loop(phase_error_deg: float, step: float, marks: int, delay: int = 2,
              period: float = 25.0) -> np.ndarray:
    """e_n = 0.8 u_{n-delay} + cos(w n + 0.7) (one mark per second), the
    feed-forward starting from zero weights with the path estimate g
    exp(i phase_error); returns the line's amplitude fitted over each
    stretch of 50 marks."""
    w = 2 * np.pi / period
    g_true = 0.8 * np.exp(-1j * w * delay)  # the loop's own path, by hand
    g_est = g_true * np.exp(1j * math.radians(phase_error_deg))
    plant = load_plant("press2")
    ff = CrankFeedforward(HoldController(), _toy_doc(g_est, step), plant)
    ff.reset(2, 1.0)
    u = np.zeros(marks + 1)
    e = np.zeros(marks + 1)
    for n in range(marks + 1):
        e[n] = (0.8 * u[n - delay] if n >= delay else 0.0) + math.cos(w * n + 0.7)
        obs = Observation(t=float(n), mark_unit=np.array([2]), mark_time=np.array([float(n)]),
                          mark_error=np.array([e[n]]), tensions=np.zeros(3), line_speed=1.0,
                          crank_angles=np.array([w * n, w * n]))
        u[n] = ff.step(obs)[0]
    amps = []
    for a in range(0, marks + 1 - 50, 50):
        n = np.arange(a, a + 50)
        X = np.c_[np.cos(w * n), np.sin(w * n), np.ones(50)]
        c = np.linalg.lstsq(X, e[n], rcond=None)[0]
        amps.append(math.hypot(c[0], c[1]))
    return np.array(amps)


@pytest.mark.parametrize("phase_error", [0.0, 60.0, -75.0])
def test_lms_converges_while_the_path_phase_error_is_below_90_deg(phase_error):
    amps = _toy_loop(phase_error, step=0.05, marks=1200)
    assert amps[0] > 0.3  # the line is there at the start
    assert amps[-1] < 0.03, amps  # and gone at the end


@pytest.mark.parametrize("phase_error", [120.0, -120.0])
def test_lms_does_not_converge_beyond_90_deg(phase_error):
    # Re(g / g_est) < 0: the averaged map E <- (1 - mu g/g_est) E grows; the
    # projection holds the weights at |W| <= amplitude_max (here 10x the line)
    amps = _toy_loop(phase_error, step=0.05, marks=600)
    assert amps[-1] > 0.5, amps


def test_lms_rate_is_the_step_per_mark():
    # exact path, small step: the line's phasor decays as (1 - mu)^n per mark
    mu = 0.02
    amps = _toy_loop(0.0, step=mu, marks=500, delay=1)
    n_mid = np.arange(len(amps)) * 50 + 25
    expected = (1 - mu) ** n_mid
    assert np.allclose(amps[:6], expected[:6], rtol=0.25), (amps, expected)


def test_step_zero_keeps_the_weights():
    amps = _toy_loop(0.0, step=0.0, marks=300)
    assert np.allclose(amps, amps[0], rtol=0.05)


def test_observation_carries_the_crank_angle_of_the_shaft():
    from regctl.simulate import Simulator

    plant = load_plant("press2")
    seen = []

    class Recorder(HoldController):
        def step(self, obs):
            seen.append((obs.t, obs.crank_angles.copy(), obs.line_speed))
            return super().step(obs)

    sim = Simulator(plant)
    sim.run(get_scenario("steady"), controller=Recorder(), duration=20.0, seed=0)
    t = np.array([s[0] for s in seen])
    ang = np.array([s[1] for s in seen])
    v = np.mean([s[2] for s in seen])
    # steady press: the crank turns at f = n_pr V / (2 pi r n_dr) (gearing, by hand)
    u1 = plant.unit(1)
    f = v * u1.gear_ratio / (2 * math.pi * u1.cylinder_radius * u1.crank_gear_ratio)
    slope = np.polyfit(t, ang[:, 0], 1)[0]
    assert slope == pytest.approx(2 * math.pi * f, rel=2e-3)
    assert ang.shape[1] == plant.n_units


def _line_amplitude(t: np.ndarray, e: np.ndarray, hz: float) -> float:
    X = np.c_[np.cos(2 * np.pi * hz * t), np.sin(2 * np.pi * hz * t), np.ones_like(t)]
    c = np.linalg.lstsq(X, e, rcond=None)[0]
    return math.hypot(c[0], c[1])


@pytest.fixture(scope="module")
def press2_doc():
    plant = load_plant("press2")
    return plant, design(load_design(DESIGN), plant)


def test_model_weights_cancel_the_blade_line_on_the_linear_press(press2_doc):
    from regctl.linear_sim import run_linear
    from regctl.linearize import per_repeat_plant

    plant, doc = press2_doc
    v = plant.line.nominal_speed
    lp = per_repeat_plant(plant, v)
    sc = get_scenario("steady")
    hz = crank_frequency(plant, 1, v)
    model_only = copy.deepcopy(doc)
    model_only["crank_ff"]["step"] = 0.0
    base = {k: val for k, val in doc.items() if k != "crank_ff"}
    out = {}
    for name, d in (("ff", model_only), ("pi", base)):
        r = run_linear(lp, plant, sc, controller_from_gains(d, plant), seed=0, duration=200.0)
        keep = r["t"] > 60.0
        out[name] = _line_amplitude(r["t"][keep], r["e"][0][keep], hz)
    r0 = run_linear(lp, plant, sc, None, seed=0, duration=200.0)
    keep = r0["t"] > 60.0
    ol = _line_amplitude(r0["t"][keep], r0["e"][0][keep], hz)
    assert ol > 5e-6  # the line is there (press2: ~30 um)
    assert out["ff"] < 0.1 * ol, (out, ol)
    # and most of what the PI alone leaves (press2: 1.4 against 10.6 um)
    assert out["ff"] < 0.2 * out["pi"], out


def test_feedforward_halves_press2_steady_rms_on_the_nonlinear_press(press2_doc):
    # the target for the best per-unit design, against the registered
    # open loop (seed 0 here; the measured figures over seeds are in docs/)
    from regctl.closedloop import compare

    plant, doc = press2_doc
    rows = compare(plant, {"ff": doc}, scenarios=("steady",),
                   speeds=(plant.line.nominal_speed,), seed=0, workers=1)
    rms = {s: np.mean([r["rms_error"] for r in rows if r["strategy"] == s])
           for s in ("open-loop", "ff")}
    assert rms["ff"] <= 0.5 * rms["open-loop"], rms


def test_gains_file_with_feedforward_is_checked(press2_doc):
    plant, doc = press2_doc
    check_gains(doc, plant, "g.json")  # a delivered file passes
    bad = copy.deepcopy(doc)
    bad["crank_ff"]["step"] = 0.9
    with pytest.raises(GainsFileError, match=r"g\.json: key 'crank_ff\.step' = 0\.9"):
        check_gains(bad, plant, "g.json")
    bad = copy.deepcopy(doc)
    del bad["crank_ff"]["schedule"][0]["paths"]
    with pytest.raises(GainsFileError, match=r"missing key 'crank_ff\.schedule\[0\]\.paths'"):
        check_gains(bad, plant, "g.json")
    bad = copy.deepcopy(doc)
    bad["crank_ff"]["schedule"][0]["weights"] = [[[1.0, 2.0]]] * 5
    with pytest.raises(GainsFileError, match=r"crank_ff\.schedule\[0\]\.weights"):
        check_gains(bad, plant, "g.json")


def test_no_feedforward_without_crank_angle(press2_doc):
    # blades lifted (the simulators give no crank angle then): the feedback's
    # command alone, and the calls are counted
    plant, doc = press2_doc
    ctrl = controller_from_gains(doc, plant)
    base = controller_from_gains({k: v for k, v in doc.items() if k != "crank_ff"}, plant)
    for c in (ctrl, base):
        c.reset(plant.n_units, plant.line.nominal_speed)
    for i in range(5):
        obs = Observation(t=float(i), mark_unit=np.array([2]), mark_time=np.array([float(i)]),
                          mark_error=np.array([3e-6 * (i + 1)]),
                          tensions=np.zeros(plant.n_units + 1),
                          line_speed=plant.line.nominal_speed)
        assert np.array_equal(ctrl.step(obs), base.step(obs))
    assert ctrl.idle_calls == 5


def test_feedforward_refused_with_the_kalman_blade_model(tmp_path):
    text = (ROOT / "designs" / "lqr.toml").read_text()
    f = tmp_path / "lqr_ff.toml"
    f.write_text(text + "crank_ff = true\n")
    with pytest.raises(DesignFileError, match="set blade_model = false to use crank_ff"):
        load_design(f)


def test_design_options_are_validated(tmp_path):
    text = DESIGN.read_text()
    for line, match in (("crank_ff_step = 0.02", "crank_ff_step"),
                        ("crank_ff_harmonics = 2", "crank_ff_harmonics"),
                        ("crank_ff_max = 0.5e-3", "crank_ff_max")):
        value = {"crank_ff_step": "0.8", "crank_ff_harmonics": "7",
                 "crank_ff_max": "0.5"}[match]
        f = tmp_path / "d.toml"
        f.write_text(text.replace(line, f"{match} = {value}"))
        with pytest.raises(DesignFileError, match=rf"d\.toml: key 'pid\.{match}' = "):
            load_design(f)


def test_feedforward_needs_blades():
    import dataclasses

    plant = load_plant("press2")
    eff = dict(plant.effects)
    eff["doctor_blade"] = dataclasses.replace(eff["doctor_blade"], enabled=False)
    bladeless = dataclasses.replace(plant, effects=eff)
    with pytest.raises(RegctlError, match="no doctor blades"):
        design(load_design(DESIGN), bladeless)


def test_export_refuses_feedforward(press2_doc, tmp_path):
    from regctl.export import ExportError, lower

    plant, doc = press2_doc
    with pytest.raises(ExportError, match="crank_ff"):
        lower(doc, plant, fmt="c", source="g.json")
