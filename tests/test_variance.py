"""Disturbance-aware tuning of the per-unit PI (regctl.design.variance).

Oracles: the predictor's frequency-domain variances against time-domain
simulations of the same sampled coupled loop written here (state recursion
of the plant's per-repeat realisation with a velocity-form PI and white
mark noise, or a sinusoidal output disturbance); the designs' predictions
against the open loop's (zero gains are a feasible limit, so a design is
never predicted worse); margins of the delivered gains recomputed by the
independent python-control check.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.engine import design
from regctl.design.pid import PIDGains
from regctl.design.spec import load_design
from regctl.design.variance import DisturbanceModel, Predictor
from regctl.errors import RegctlError
from regctl.linearize import per_repeat_plant
from regctl.plant import load_plant


def _loop_sim(lp, gains: list[PIDGains], steps: int, noise=None, disturbance=None):
    """Registers y (steps, m) of the sampled coupled loop: x+ = A x + B u,
    y = C x + d, u_t = u_{t-1} - kp (m_t - m_{t-1}) - ki Ts m_t with the
    measurement m = y + n."""
    sys = lp.mimo()
    A, B, C = (np.asarray(M, float) for M in (sys.A, sys.B, sys.C))
    ts = lp.dt
    m = B.shape[1]
    kp = np.array([g.kp for g in gains])
    ki = np.array([g.ki for g in gains])
    x = np.zeros(A.shape[0])
    u = np.zeros(m)
    prev = np.zeros(m)
    out = np.empty((steps, m))
    for t in range(steps):
        d = disturbance(t) if disturbance is not None else 0.0
        y = C @ x + d
        meas = y + (noise[t] if noise is not None else 0.0)
        u = u - kp * (meas - prev) - ki * ts * meas
        prev = meas
        out[t] = y
        x = A @ x + B @ u
    return out


@pytest.fixture(scope="module")
def press8_loop():
    plant = load_plant("press8")
    lp = per_repeat_plant(plant, 0.9)
    spec = replace(load_design("designs/pid.toml"), speeds=(0.9,))
    doc = design(spec, plant)  # MIGO gains, detuned for coupling
    e = doc["schedule"][0]
    gains = [PIDGains(e["loops"][str(k)]["kp"], e["loops"][str(k)]["ki"], 0.0, lp.dt)
             for k in range(2, plant.n_units + 1)]
    return plant, lp, gains


def test_mark_noise_variance_matches_time_domain(press8_loop):
    plant, lp, gains = press8_loop
    m = len(gains)
    w = np.linspace(0.0, np.pi / lp.dt, 401)[1:]
    model = DisturbanceModel([], w, np.zeros((len(w), m), complex), np.zeros(m), 1.0)
    pred = Predictor(lp, model).per_colour(gains)["random"]
    rng = np.random.default_rng(7)
    n = 60000
    y = _loop_sim(lp, gains, n, noise=rng.standard_normal((n, m)))
    var = np.var(y[2000:], axis=0)
    # 58000 correlated samples: about 2 % of sampling error
    assert np.allclose(var, pred, rtol=0.05), (var, pred)


def test_line_through_the_coupled_loop_matches_time_domain(press8_loop):
    plant, lp, gains = press8_loop
    m = len(gains)
    w_line = 0.3 * np.pi / lp.dt
    D = np.exp(1j * np.arange(m)) * np.linspace(1.0, 2.0, m) * 1e-5
    model = DisturbanceModel([(w_line, D)], np.array([0.5, 1.0]) * np.pi / lp.dt,
                             np.zeros((2, m), complex), np.zeros(m), 0.0)
    pred = Predictor(lp, model).per_colour(gains)["line_amplitude"]
    n = 4000
    y = _loop_sim(lp, gains, n, disturbance=lambda t: np.real(D * np.exp(1j * w_line * t
                                                                          * lp.dt)))
    tt = np.arange(n)[2000:] * lp.dt
    amp = np.abs(2 * np.mean(y[2000:] * np.exp(-1j * w_line * tt)[:, None], axis=0))
    assert np.allclose(amp, pred, rtol=2e-3), (amp, pred)


def test_open_loop_prediction_is_the_disturbance_itself(press8_loop):
    plant, lp, gains = press8_loop
    from regctl.design.variance import disturbance_model

    model = disturbance_model(lp, plant)
    zero = [replace(g, kp=0.0, ki=0.0) for g in gains]
    p = Predictor(lp, model).per_colour(zero)
    lines = sum(0.5 * np.abs(D) ** 2 for _, D in model.lines)
    assert np.allclose(p["lines"], lines, rtol=1e-12)
    # the tension noise's open-loop variance: the channel's spectrum integrated
    tension = np.sum(np.abs(model.tension) ** 2, axis=0) * (model.w_grid[1] - model.w_grid[0])
    assert np.allclose(p["random"], tension + model.tension_above, rtol=1e-9)


@pytest.mark.parametrize("name,speed", [("press2", 1.0), ("press8", 0.9)])
def test_design_never_predicted_worse_than_open_loop(name, speed):
    plant = load_plant(name)
    spec = replace(load_design("designs/pid_variance.toml"), speeds=(speed,))
    doc = design(spec, plant)
    assert doc["spec_met"], doc.get("unmet")
    r = doc["schedule"][0]["disturbance_tuning"]
    assert r["predicted"] <= r["predicted_open_loop"] * (1 + 1e-3)
    assert r["predicted"] <= r["predicted_migo"] * (1 + 1e-9)
    if name == "press8":
        # where the MIGO PI is predicted worse than the open loop, the design is not
        assert r["predicted_migo"] > r["predicted_open_loop"] > r["predicted"]
        assert doc["schedule"][0]["margins"]["coupled_ms"] <= spec.robustness.ms_max


def test_bad_objective_is_refused(tmp_path):
    from pathlib import Path

    text = Path("designs/pid_variance.toml").read_text().replace('objective = "variance"',
                                                            'objective = "varience"')
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(RegctlError, match=r"bad.toml.*pid.objective.*'varience'.*'variance'"):
        load_design(f)


def test_smith_with_no_delay_is_tuned_as_the_pi(tmp_path):
    """With the kinematic compensator the Smith predictor has no delay to
    predict; its primary PI then takes the disturbance-aware gains too."""
    from pathlib import Path

    text = Path("designs/smith.toml").read_text().replace(
        "blade_sensitivity_max = 1.2", 'blade_sensitivity_max = 0.0\nobjective = "variance"')
    f = tmp_path / "smith_variance.toml"
    f.write_text(text)
    plant = load_plant("press2")
    smith = design(replace(load_design(f), speeds=(1.0,)), plant)
    pid = design(replace(load_design("designs/pid_variance.toml"), speeds=(1.0,)), plant)
    a, b = smith["schedule"][0], pid["schedule"][0]
    assert a["loops"]["2"]["delay_samples"] == 0
    assert a["loops"]["2"]["kp"] == pytest.approx(b["loops"]["2"]["kp"], rel=1e-12)
    assert a["loops"]["2"]["ki"] == pytest.approx(b["loops"]["2"]["ki"], rel=1e-12)
    assert a["disturbance_tuning"]["predicted"] == pytest.approx(
        b["disturbance_tuning"]["predicted"], rel=1e-12)
