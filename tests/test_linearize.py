"""Linearisation (issue 3): linear vs nonlinear, exact delays, Padé, physics.

NRMSE = RMS(linear - nonlinear) / range(nonlinear).  Tolerance 2 % (the
issue's acceptance level): with 0.1 % steps the second-order terms the linear
plant neglects are ~0.1 % of the response, and the simulator's own errors
(RK4 at the stiffness-limited step, the 10 ms history and the linear
interpolation of the material-coordinate delay search) are far below that, so
2 % leaves margin for neither and still fails on any wrong coefficient or a
delay misplaced by one 0.1 s sample (checked below).  Measured: ~1e-5.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import tomllib

import control
import numpy as np
import pytest
from conftest import edit, embedded_text

from regctl.cli import main
from regctl.delays import DelayChannel, DelaySystem, discretize, knot_system
from regctl.errors import PlantFileError
from regctl.linearization_set import linearize_speeds, load_linearization
from regctl.linearize import LinearizeError, Linearizer, linearize, per_repeat_plant
from regctl.model import crank_frequency
from regctl.plant import load_plant, parse_plant
from regctl.registration import registration_error
from regctl.scenarios import Scenario
from regctl.simulate import Simulator
from regctl.trim import TrimError

TS = 0.1  # s, sample period of the plants compared with the simulator
T_STEP = 1.0  # s, on the simulator's record grid and on the sample grid
RECORD_FINE = 1e-3  # s, simulator record grid of the line-speed ramp comparison
RISE = 1e-4  # relative line-speed rise of the ramp comparison


def nrmse(y: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((y - ref) ** 2)) / np.ptp(ref))


@pytest.fixture(scope="module")
def press2_quiet():
    """press2 without doctor blades: a clean steady state."""
    return load_plant("press2").with_effect("doctor_blade", enabled=False)


@pytest.fixture(scope="module")
def lin2(press2_quiet):
    return Linearizer(press2_quiet)


@pytest.fixture(scope="module")
def sim2(press2_quiet):
    return Simulator(press2_quiet)


def _linear_step(lp, name: str, size: float, t: np.ndarray) -> np.ndarray:
    U = np.zeros((len(lp.inputs), len(t)))
    U[lp.inputs.index(name), t >= T_STEP - 1e-9] = size
    return control.forced_response(lp.ss, T=t, U=U).outputs


def _grid(duration: float) -> np.ndarray:
    return np.arange(int(round(duration / TS)) + 1) * TS


# --------------------------------------------------------------------------
# Linear against nonlinear
# --------------------------------------------------------------------------
@pytest.mark.parametrize("speed", [0.3, 1.0, 1.5])
@pytest.mark.parametrize("channel", ["u_2", "T_infeed"])
def test_linear_matches_nonlinear_step(press2_quiet, lin2, sim2, speed, channel):
    pl = press2_quiet
    duration = T_STEP + 3 * pl.unit(1).span_length / speed + 5.0
    t = _grid(duration)
    duration = float(t[-1])
    lp = lin2.linearize(speed, ts=TS)
    scen = dict(speed=speed / pl.line.max_speed)
    if channel == "u_2":
        size = 1e-3 * pl.unit(1).compensator_stroke  # 0.1 % of the stroke: 50 um
        res = sim2.run(Scenario("step", "", duration, **scen), duration=duration,
                       commands=lambda tt: np.where(tt >= T_STEP, size, 0.0)[None, :])
        outputs = ("e_2", "T_1", "dl_2")
    else:
        size = 1e-3 * pl.line.infeed_tension  # 0.1 %: 0.6 N
        res = sim2.run(Scenario("step", "", duration, tension_step_time=T_STEP,
                                tension_step_size=1e-3, **scen), duration=duration)
        outputs = ("e_2", "T_0", "T_1")
    Y = _linear_step(lp, channel, size, t)
    for out in outputs:
        sig = "etrue_2" if out == "e_2" else out
        ref = np.interp(t, res.t, res.signals[sig] - res.signals[sig][0])
        y = Y[lp.outputs.index(out)]
        assert nrmse(y, ref) < 0.02, (out, nrmse(y, ref))
    if channel == "u_2":  # the test can fail: a one-sample error in the delays is seen
        e_ref = np.interp(t, res.t, res.signals["etrue_2"] - res.signals["etrue_2"][0])
        assert nrmse(np.roll(Y[0], 1), e_ref) > 0.02


@pytest.mark.parametrize("channel", ["v_line", "T_exit"])
def test_line_speed_and_exit_tension_channels_match_nonlinear(press2_quiet, lin2, sim2,
                                                              channel):
    pl = press2_quiet
    t = _grid(25.0)
    lp = lin2.linearize(1.0, ts=TS)
    if channel == "v_line":
        size = 1e-3 * pl.line.nominal_speed
        inputs = {"v_ref": lambda tt: 1.0 + np.where(tt >= T_STEP, size, 0.0)}
    else:
        size = 1e-3 * pl.line.exit_tension
        inputs = {"TN_ref": lambda tt: pl.line.exit_tension + np.where(tt >= T_STEP, size, 0.0)}
    res = sim2.run(Scenario("step", "", float(t[-1])), duration=float(t[-1]), inputs=inputs)
    Y = _linear_step(lp, channel, size, t)
    for out in ("T_1", "T_2"):
        ref = np.interp(t, res.t, res.signals[out] - res.signals[out][0])
        assert nrmse(Y[lp.outputs.index(out)], ref) < 0.02, out


@pytest.fixture(scope="module")
def press8_quiet():
    return load_plant("press8").with_effect("doctor_blade", enabled=False)


@pytest.fixture(scope="module")
def lin8(press8_quiet):
    return Linearizer(press8_quiet)


def _ramp_responses(press8_quiet, lp, speed: float, rise: float, *, exact=None):
    """Linear (per-repeat plant ``lp``) and nonlinear responses of every e_k
    and of T_0, T_4 to a line-speed ramp of ``rise`` [m/s] over ~5 s.

    The ramp starts one repeat in and lasts whole repeats, so the samples of
    v_line (mid-sample value) and a_line (slope) describe it exactly.  With
    ``exact`` (a DelaySystem) the linear response is that of its realisation
    at lp.dt instead.
    """
    Ts = lp.dt
    n_ramp = max(1, round(5.0 / Ts))
    t0, t1 = Ts, Ts + n_ramp * Ts
    acc = rise / (t1 - t0)
    tau1 = max(d.tau1 for d in lp.delays)
    n = int(math.ceil((t1 + tau1 + 5.0) / Ts))
    t = np.arange(n + 1) * Ts
    # a 1 ms record grid: the simulator holds its inputs per record, and the
    # a_ref steps at the sample instants t0, t1 ring the shaft torsion modes
    pl = dataclasses.replace(press8_quiet, simulation=dataclasses.replace(
        press8_quiet.simulation, record_step=RECORD_FINE))
    sim = Simulator(pl)
    res = sim.run(
        Scenario("ramp", "", float(t[-1]), speed=speed / pl.line.max_speed),
        duration=float(t[-1]),
        inputs={"v_ref": lambda tt: speed + acc * np.clip(tt - t0, 0.0, t1 - t0),
                "a_ref": lambda tt: np.where((tt >= t0) & (tt < t1), acc, 0.0)})
    e_true = registration_error(res.history, sim.model, t)
    U = np.zeros((len(lp.inputs), len(t)))
    v_line, a_line = lp.speed_inputs(speed + acc * np.clip(np.r_[t, t[-1] + Ts] - t0, 0.0,
                                                           t1 - t0))
    tm = t + 0.5 * Ts  # mid-sample value and slope of the ramp: the same samples
    assert np.allclose(v_line, acc * np.clip(tm - t0, 0.0, t1 - t0), rtol=0, atol=1e-15)
    assert np.allclose(a_line, np.where((tm >= t0) & (tm < t1), acc, 0.0), rtol=0,
                       atol=1e-9 * acc)
    U[lp.inputs.index("v_line")], U[lp.inputs.index("a_line")] = v_line, a_line
    if exact is None:
        S = lp.ss
    else:
        R = discretize(exact, Ts)
        S = control.StateSpace(R.A.toarray(), R.B.toarray(), R.C.toarray(), R.D.toarray(), Ts)
    # (a plant without the commands' rate partners udot_k, appended last)
    Y = control.forced_response(S, T=t, U=U[:S.ninputs]).outputs
    out = {f"e_{k}": (Y[lp.outputs.index(f"e_{k}")], e - e[0]) for k, e in e_true.items()}
    for j in (0, 4):
        T = np.interp(t, res.history.t, res.history[f"T{j}"])
        out[f"T_{j}"] = (Y[lp.outputs.index(f"T_{j}")], T - T[0])
    return out


@pytest.mark.parametrize("speed", [0.6, 1.0, 1.5])
def test_line_speed_ramp_matches_nonlinear(press8_quiet, lin8, speed):
    """v_line with a_line (the speed reference and its feed-forward rate) on
    the per-repeat plant against the nonlinear press: a 0.01 % ramp over ~5 s.

    The sampled plant ramps v_line at a_line over each sample (its mid-sample
    value is the sample's v_line).  Holding both instead turns the ramp into
    a staircase whose steps (no feed-forward) upset the tension and motor
    loops, which are far faster than a repeat: checked below (NRMSE 0.08-3.5).
    Measured: NRMSE <= 3.2e-3.  What is left is second order: the a_ref steps
    excite the shaft modes, and tau_1 in material coordinates shortens with
    the speed, so that transient reaches cylinder k a little early
    (d tau_1 ~ rise x d/dt of the transient).  It grows with the square of
    the ramp (0.1 %: NRMSE up to 0.10 at 0.6 m/s), not a wrong coefficient.
    """
    ex = lin8.exact_plant(speed)
    lp = lin8.realize(ex, per_repeat=True)
    resp = _ramp_responses(press8_quiet, lp, speed, RISE * speed)
    for out, (y, ref) in resp.items():
        assert np.ptp(ref) > 0  # every output responds
        assert nrmse(y, ref) < 0.02, (out, nrmse(y, ref))
    if speed == 1.0:  # ... and the test can fail: inputs held over the sample
        held = dataclasses.replace(ex.system, ramps=())
        resp = _ramp_responses(press8_quiet, lp, speed, RISE * speed, exact=held)
        assert max(nrmse(y, ref) for y, ref in resp.values()) > 0.1


def test_scheduled_linear_prediction_of_the_speed_ramp(press8_quiet):
    """The linear prediction of ``speed-ramp`` (0.6 -> 1.5 m/s in 30 s), each
    repeat on the plant linearised nearest its speed, against the nonlinear
    press at the repeat instants, compensators still.

    Measured: NRMSE 0.04-0.08 per colour (what is left is where a corner falls
    inside a repeat), peaks within 11 %, and the register at 1.5 m/s within
    0.15 um.  That last figure fails without keeping the register part of the
    operating-point change at a switch (each trim is phased to zero register
    at its own speed; the press keeps the phasing it had at 0.6 m/s): the
    linear register then returns to 0 instead of the press's -21 um (colour 4).
    """
    from regctl.linear_sim import run_linear
    from regctl.linearize import per_repeat_plant
    from regctl.scenarios import get_scenario

    sc = get_scenario("speed-ramp")
    res = Simulator(press8_quiet).run(sc, seed=0)
    lin = run_linear(per_repeat_plant(press8_quiet, 1.0), press8_quiet, sc, None, seed=0)
    t = lin["t"]
    assert t[-1] <= sc.duration and t[-1] > sc.duration - 1.0
    for k in range(2, press8_quiet.n_units + 1):
        e_nl = res.signals[f"etrue_{k}"]
        ref, y = np.interp(t, res.t, e_nl), lin["e"][k - 2]
        assert nrmse(y, ref) < 0.1, (k, nrmse(y, ref))
        peak = np.max(np.abs(e_nl))
        assert abs(np.max(np.abs(y)) - peak) < 0.15 * peak, k
        end = t > 50.0
        assert abs(np.mean(y[end]) - np.mean(ref[end])) < 0.5e-6, k


@pytest.mark.parametrize(("speed", "tol"), [(1.5, 0.03), (0.6, 0.1)])
def test_linear_prediction_of_the_splice(press8_quiet, speed, tol):
    """The splice (web modulus -10 % from 5 s) through the linear plants'
    compliance inputs, against the nonlinear press, compensators still.

    Measured (NRMSE over the register's range / peak error): 1.5 m/s
    0.007-0.013 / within 2.5 %; 0.6 m/s 0.031-0.070 / within 6 %.  Fed as
    a modulus change (first order in the depth) the peaks came out ~9 %
    short, which the peak tolerance at 1.5 m/s fails."""
    from regctl.closedloop import at_speed
    from regctl.linear_sim import run_linear
    from regctl.scenarios import get_scenario

    sc = at_speed(get_scenario("splice"), press8_quiet, speed)
    res = Simulator(press8_quiet).run(sc, seed=0)
    lin = run_linear(per_repeat_plant(press8_quiet, speed), press8_quiet, sc, None, seed=0)
    t = lin["t"]
    for k in range(2, press8_quiet.n_units + 1):
        e_nl = res.signals[f"etrue_{k}"]
        ref, y = np.interp(t, res.t, e_nl), lin["e"][k - 2]
        assert nrmse(y, ref) < tol, (k, nrmse(y, ref))
        peak = np.max(np.abs(e_nl))
        assert abs(np.max(np.abs(y)) - peak) < 2 * tol * peak, k


def test_a_compliant_web_stretches_at_the_held_tensions(press2_quiet):
    """Model input dC_j (relative compliance 1/E of span j, the linear
    plants' ``compliance_j``): T = E A eps / (1 + dC).  +10 % on every span
    from t = 0: the tension loops bring the tensions back to their
    set-points, so every strain ends 10 % higher."""
    N = press2_quiet.n_units
    inputs = {f"dC{j}": (lambda t: np.full(len(t), 0.1)) for j in range(N + 1)}
    res = Simulator(press2_quiet).run(Scenario("steady", "", 60.0), duration=60.0,
                                      inputs=inputs)
    for j in range(N + 1):
        eps = res.signals[f"eps_{j}"]
        assert eps[-1] / eps[0] == pytest.approx(1.1, abs=1e-5), j
    assert res.signals["T_0"][-1] == pytest.approx(press2_quiet.line.infeed_tension, rel=1e-6)


def test_splice_fills_the_spans_in_order():
    from regctl.model import PressModel, splice_fill

    starts, lengths = PressModel(load_plant("press2")).span_path(numeric=True)
    assert starts[0] == -lengths[0] and starts[1] == 0.0  # span 1 starts at nip 1
    pos = np.linspace(-10.0, sum(lengths) + 10.0, 2001)
    fill = np.array(splice_fill(pos, starts, lengths))
    assert np.all(np.diff(fill, axis=1) >= 0) and np.all((fill >= 0) & (fill <= 1))
    for j, (a, length) in enumerate(zip(starts, lengths, strict=True)):
        assert np.interp(a + 0.5 * length, pos, fill[j]) == pytest.approx(0.5, abs=1e-3)
        assert np.all(fill[j + 1:, pos <= a + length] == 0)  # downstream spans wait


@pytest.mark.parametrize("variant", ["rigid line", "eq 20", "no span change"])
def test_other_model_structures_match_nonlinear(press2_quiet, variant):
    pl = {"rigid line": press2_quiet.with_effect("shaft_compliance", enabled=False),
          "eq 20": press2_quiet.with_effect("differential_strain", enabled=False),
          "no span change": press2_quiet.with_effect("compensator_span_change",
                                                     enabled=False)}[variant]
    t = _grid(20.0)
    lp = linearize(pl, 1.0, ts=TS)
    size = 5e-5
    res = Simulator(pl).run(Scenario("step", "", float(t[-1])), duration=float(t[-1]),
                            commands=lambda tt: np.where(tt >= T_STEP, size, 0.0)[None, :])
    ref = np.interp(t, res.t, res.signals["etrue_2"] - res.signals["etrue_2"][0])
    assert nrmse(_linear_step(lp, "u_2", size, t)[0], ref) < 0.02


def test_mixed_strain_models_on_one_press():
    """Material tracking at colour 3 only, the default model at the others:
    each colour gets its own registration form (the material count only
    where it belongs, the compensator's strain state elsewhere), and colour
    3's linear response to its compensator is the simulator's."""
    pl = load_plant("press8").with_effect("differential_strain", units=(2, 4, 5, 6, 7, 8))
    pl = pl.with_effect("doctor_blade", enabled=False)
    model = Linearizer(pl, crank_phases=1).model
    assert [s for s in model.layout.states if s.startswith("Mt")] == ["Mt3"]
    assert [s for s in model.layout.states if s.startswith("epsC")] == [
        f"epsC{k}" for k in (2, 4, 5, 6, 7, 8)]
    t = _grid(15.0)
    lp = linearize(pl, 1.0, ts=TS)
    size = 5e-5
    res = Simulator(pl).run(Scenario("step", "", float(t[-1])), duration=float(t[-1]),
                            commands=lambda tt: np.outer(np.arange(2, 9) == 3,
                                                         np.where(tt >= T_STEP, size, 0.0)))
    ref = np.interp(t, res.t, res.signals["etrue_3"] - res.signals["etrue_3"][0])
    assert nrmse(_linear_step(lp, "u_3", size, t)[1], ref) < 0.02


def test_averaged_model_predicts_increments_with_blades_running():
    """With the doctor blades on there is no equilibrium; the crank-angle
    averaged plant must still predict the *increment* a step causes."""
    pl = load_plant("press2")
    sim = Simulator(pl)
    t = _grid(30.0)
    lp = Linearizer(pl).linearize(1.0, ts=TS)
    size = 5e-5
    base = sim.run(Scenario("base", "", float(t[-1])), duration=float(t[-1]))
    step = sim.run(Scenario("step", "", float(t[-1])), duration=float(t[-1]),
                   commands=lambda tt: np.where(tt >= T_STEP, size, 0.0)[None, :])
    Y = _linear_step(lp, "u_2", size, t)
    for out, sig in (("e_2", "etrue_2"), ("T_1", "T_1")):
        ref = np.interp(t, step.t, step.signals[sig] - base.signals[sig])
        assert nrmse(Y[lp.outputs.index(out)], ref) < 0.02, out


def test_blade_disturbance_model_reproduces_the_periodic_registration_error():
    """Input tau_blade_k driven by BladeDisturbance.torque reproduces what the
    nonlinear press does with its doctor blades on (minus blades off)."""
    pl = load_plant("press2")
    duration = 120.0
    t = _grid(duration)
    lp = Linearizer(pl).linearize(1.0, ts=TS)
    assert np.allclose(lp.blade.frequency, [crank_frequency(pl, k, 1.0) for k in (1, 2)],
                       rtol=1e-6)
    on = Simulator(pl).run(Scenario("on", "", duration), duration=duration)
    off = Simulator(pl.with_effect("doctor_blade", enabled=False)).run(
        Scenario("off", "", duration), duration=duration)
    U = np.zeros((len(lp.inputs), len(t)))
    U[[lp.inputs.index("tau_blade_1"), lp.inputs.index("tau_blade_2")]] = lp.blade.torque(t)
    S = lp.ss
    # the simulator starts at the quasi-static state of the t = 0 crank angle
    x0 = np.linalg.solve(np.eye(S.nstates) - S.A, S.B @ U[:, 0])
    Y = control.forced_response(S, T=t, U=U, X0=x0).outputs
    Y = Y - Y[:, :1]
    for out, sig in (("e_2", "etrue_2"), ("T_1", "T_1")):
        ref = np.interp(t, on.t, (on.signals[sig] - on.signals[sig][0])
                        - (off.signals[sig] - off.signals[sig][0]))
        assert np.ptp(ref) > 10 * np.ptp(off.signals[sig])  # a real, visible line
        assert nrmse(Y[lp.outputs.index(out)], ref) < 0.02, out


def test_crank_angle_barely_changes_the_linearisation():
    """Why averaging over crank angle is enough: the frozen linearisations at
    eight crank angles differ from their mean by < 0.1 % in every channel up
    to the per-repeat Nyquist frequency (the crank angle enters the Jacobian
    only through the crank's own fast mode)."""
    pl = load_plant("press2")
    w = np.linspace(0.01, np.pi / (pl.unit(1).circumference / 1.0), 30)
    Ha = Linearizer(pl, crank_phases=8).exact_plant(1.0)[0].frequency_response(w)
    scale = np.max(np.abs(Ha), axis=2, keepdims=True)
    scale[scale == 0] = 1.0
    for i in range(8):
        phi = 2 * np.pi * i / 8
        units = tuple(dataclasses.replace(u, crank_phase=u.crank_phase + phi) for u in pl.units)
        frozen = Linearizer(dataclasses.replace(pl, units=units), crank_phases=1)
        Hi = frozen.exact_plant(1.0)[0].frequency_response(w)
        assert np.max(np.abs(Hi - Ha) / scale) < 1e-3


# --------------------------------------------------------------------------
# Discrete augmentation and Padé against exact delays
# --------------------------------------------------------------------------
def _sampled_exact(system: DelaySystem, w: float, ts: float, n_alias: int = 1000
                   ) -> np.ndarray:
    """Exact response of the continuous delay plant behind a zero-order hold,
    sampled every ts: sum_k H(j(w + k ws)) (1 - e^{-j w ts}) / (j (w + k ws) ts)."""
    nu = w + np.arange(-n_alias, n_alias + 1) * 2 * np.pi / ts
    H = system.frequency_response(np.abs(nu))
    H = np.where(nu[None, None, :] < 0, np.conj(H), H)
    zoh = (1 - np.exp(-1j * w * ts)) / (1j * nu * ts)
    return np.sum(H * zoh, axis=2)


def _max_rel_error(Hd: np.ndarray, Hx: np.ndarray, pairs) -> float:
    return max(float(np.max(np.abs(Hd[o, i] - Hx[o, i])) / np.max(np.abs(Hx[o, i])))
               for o, i in pairs)


@pytest.mark.parametrize("sampling", [{"per_repeat": True}, {"ts": 0.37}])
def test_discrete_response_equals_exact_delay_response(lin2, sampling):
    ex = lin2.exact_plant(1.0)
    lp = lin2.realize(ex, **sampling)
    system = lp.exact
    w = np.linspace(0.02, 0.5 * np.pi / lp.dt, 6)  # up to half the Nyquist frequency
    Hd = lp.frequency_response(w)
    Hx = np.stack([_sampled_exact(system, wi, lp.dt) for wi in w], axis=2)
    o, i = lp.outputs.index, lp.inputs.index
    pairs = [(o("e_2"), i("u_2")), (o("e_2"), i("T_infeed")), (o("T_1"), i("u_2")),
             (o("e_2"), i("tau_blade_1"))]
    assert _max_rel_error(Hd, Hx, pairs) < 0.01
    # ... and the test can fail: tau_1 half a sample off is seen
    chans = tuple(DelayChannel(c.name, c.kind, c.tau + 0.5 * lp.dt if c.name == "tau1"
                               else c.tau, c.output, c.c, c.d)
                  for c in system.channels)
    rounded = DelaySystem(system.A, system.B, system.C, system.D, chans, system.states,
                          system.inputs, system.outputs)
    real = discretize(rounded, lp.dt)
    from regctl.delays import realization_frequency_response
    assert _max_rel_error(realization_frequency_response(real, w), Hx, pairs[:1]) > 0.01


@pytest.mark.parametrize("tau", [0.74, 0.8])  # fractional and whole samples of 0.2 s
def test_discrete_ramp_input_is_exact(tau):
    """DelaySystem.ramps: with v sampled mid-sample and a its slope, the
    sampled plant is exact for a ramp through the core, point delays and
    windows (of states and of inputs)."""
    ts, a0 = 0.2, 0.7
    A, B = np.zeros((1, 1)), np.array([[1.0, 0.0]])  # z' = v; inputs (v, a)
    C, D = np.zeros((5, 1)), np.zeros((5, 2))
    C[0, 0] = 1.0

    def ch(kind, out, c, d):
        return DelayChannel("tau", kind, tau, out, np.array([c]), np.array(d, float))

    chans = (ch("point", 1, 1.0, [0, 0]), ch("window", 2, 0.0, [1, 0]),
             ch("point", 3, 0.0, [1, 0]), ch("window", 4, 1.0, [0, 0]))
    system = DelaySystem(A, B, C, D, chans, ("z",), ("v", "a"), tuple("01234"),
                         ramps=((0, 1),))
    R = discretize(system, ts)
    n = 20
    t = np.arange(n) * ts
    x = np.zeros(R.A.shape[0])
    Y = []
    for i in range(n):
        w = np.array([a0 * (i + 0.5) * ts, a0])
        Y.append(R.C @ x + R.D @ w)
        x = R.A @ x + R.B @ w
    Y = np.array(Y).T
    td = np.maximum(t - tau, 0.0)
    exact = [a0 * t**2 / 2, a0 * td**2 / 2, a0 * (t**2 - td**2) / 2, a0 * td,
             a0 * (t**3 - td**3) / 6]
    assert np.allclose(Y, exact, rtol=0, atol=1e-12)
    held = discretize(dataclasses.replace(system, ramps=()), ts)  # a staircase instead
    assert not np.allclose(held.B.toarray(), R.B.toarray())
    with pytest.raises(ValueError, match="rate input cannot be a level"):
        dataclasses.replace(system, ramps=((0, 1), (1, 0)))


def test_knot_system_of_an_integrator_is_the_trapezoid():
    """A command ramped from knot to knot through an integrator with a
    fractional output delay: z[n+1] = z[n] + ts (v[n-1] + v[n]) / 2 and the
    delayed output is the integral of the piecewise-linear command."""
    ts, tau = 0.5, 0.3
    sysd = DelaySystem(np.zeros((1, 1)), np.array([[1.0, 0.0]]), np.array([[1.0], [0.0]]),
                       np.zeros((2, 2)),
                       (DelayChannel("tau", "point", tau, 1, np.array([1.0]), np.zeros(2)),),
                       ("z",), ("u", "udot"), ("z", "zd"), ramps=((0, 1),))
    R = discretize(sysd, ts)
    A, B, C, D = knot_system(R.A.toarray(), R.B.toarray(), R.C.toarray(), R.D.toarray(),
                             [0], [1], ts)
    v = np.array([0.0, 1.0, 3.0, 2.0, -1.0, 0.5, 0.5])  # knots at t = ts, 2 ts, ...
    x = np.zeros(A.shape[0])
    Y = []
    for vn in v:
        Y.append(C @ x + D @ [vn])
        x = A @ x + B @ [vn]
    Y = np.array(Y)
    knots_t, knots_v = np.r_[0.0, (np.arange(len(v)) + 1) * ts], np.r_[0.0, v]

    def integral(t):  # of the piecewise-linear command from 0 to t
        tt = np.linspace(0.0, max(t, 0.0), 20001)
        return np.trapezoid(np.interp(tt, knots_t, knots_v), tt)

    t = np.arange(len(v)) * ts
    assert np.allclose(Y[:, 0], [integral(ti) for ti in t], atol=1e-7)
    assert np.allclose(Y[:, 1], [integral(ti - tau) for ti in t], atol=1e-7)
    # ... and the test can fail: the same knots held instead of ramped
    assert not np.allclose(Y[:, 0], np.r_[0.0, np.cumsum(v[:-1]) * ts], atol=1e-3)


def test_commands_ramp_at_their_rate_partners_exactly(lin8):
    """udot_k (with_command_rates): one repeat of u_2 ramping 0 -> 1 um, then
    held, on the per-repeat plant against the same command on a plant
    sampled 100 times finer (held per fine step): the registers agree."""
    nf = 100
    lp = lin8.linearize(1.0, per_repeat=True)
    fine = lin8.linearize(1.0, ts=lp.dt / nf)
    iu, ir, jf = lp.inputs.index("u_2"), lp.inputs.index("udot_2"), fine.inputs.index("u_2")
    oe = [lp.outputs.index(f"e_{k}") for k in (2, 3)]
    of = [fine.outputs.index(f"e_{k}") for k in (2, 3)]
    R, Rf = lp.realization, fine.realization  # sparse
    A, B, C = R.A, R.B, R.C
    Af, Bf, Cf = Rf.A, Rf.B, Rf.C
    x, xf = np.zeros(lp.n_states), np.zeros(fine.n_states)
    w = np.zeros(len(lp.inputs))
    w[iu], w[ir] = 0.5e-6, 1e-6 / lp.dt
    x = A @ x + B @ w
    w[ir] = 0.0
    x_held = A @ np.zeros(lp.n_states) + B @ w  # the mid value held, for contrast
    wf = np.zeros(len(fine.inputs))
    for j in range(nf):
        wf[jf] = 1e-6 * (j + 0.5) / nf
        xf = Af @ xf + Bf @ wf
    w[:], w[iu] = 0.0, 1e-6
    wf[jf] = 1e-6
    worst = held = 0.0
    for _ in range(6):
        x, x_held = A @ x + B @ w, A @ x_held + B @ w
        for _ in range(nf):
            xf = Af @ xf + Bf @ wf
        ref = (Cf @ xf)[of]
        worst = max(worst, np.abs((C @ x)[oe] - ref).max() / np.abs(ref).max())
        held = max(held, np.abs((C @ x_held)[oe] - ref).max() / np.abs(ref).max())
    # measured: 2.9e-4 (the fine plant's staircase); the mid value held: 0.38
    assert worst < 1e-3 < held, (worst, held)


def test_pade_converges_with_order(lin2):
    ex = lin2.exact_plant(1.0)
    lp0 = lin2.realize(ex, pade=1)
    w = np.linspace(1e-3, 0.5 * np.pi / (lp0.delay(2).tau1 / 5), 200)  # per-repeat half Nyquist
    Hx = lp0.frequency_response(w, exact=True)
    pairs = [(0, 0), (0, 1)]
    errors = []
    for order in (2, 4, 6, 8):
        lp = lin2.realize(ex, pade=order)
        groups = {(c.name, c.output) for c in ex[0].channels}
        assert lp.dt == 0 and lp.n_states == len(ex[0].states) + len(groups) * order
        errors.append(_max_rel_error(lp.frequency_response(w), Hx, pairs))
    assert all(b < 0.3 * a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < 1e-3
    assert np.max(np.linalg.eigvals(lp.A).real) < 0  # Padé keeps the plant stable


# --------------------------------------------------------------------------
# Delays, coupling, analytic Jacobians
# --------------------------------------------------------------------------
def test_delays_scale_as_one_over_speed_and_are_fixed_in_repeats(lin2, press2_quiet):
    pl = press2_quiet
    l = pl.unit(1).span_length
    f = pl.unit(1).compensator_fraction
    sizes = set()
    for v in (0.3, 0.75, 1.5):
        lp = lin2.linearize(v, per_repeat=True)
        d = lp.delay(2)
        assert d.tau1 * v == pytest.approx(l, rel=1e-12)
        assert d.tau2 * v == pytest.approx((1 - f) * l, rel=1e-12)
        assert lp.dt * v == pytest.approx(pl.unit(1).circumference, rel=1e-12)
        assert d.tau1_samples == pytest.approx(pl.unit(1).span_repeats, abs=1e-9)
        assert d.tau2_samples == pytest.approx((1 - f) * pl.unit(1).span_repeats, abs=1e-9)
        sizes.add(lp.n_states)
        fixed = lin2.linearize(v, ts=0.25)
        assert fixed.delay(2).tau1_samples == pytest.approx(l / v / 0.25, rel=1e-12)
    assert len(sizes) == 1  # the same registers at every speed


def _coupling_reference(s: np.ndarray) -> np.ndarray:
    """e_{k+1} after a unit step of compensator k, from eq 3 and eq 19
    linearised with rigid cylinders and equal spans (s = t / tau_1):
    span k-1 strain (dl/L) e^{-s}, span k strain (dl/L) s e^{-s}, and
    e_{k+1} = V integral_{t-tau1}^t (eps_k - eps_{k-1})."""
    return np.where(s <= 1, -s * np.exp(-s), np.exp(-s) * ((s - 1) * np.e - s))


@pytest.fixture(scope="module")
def press8_rigid_plants():
    pl = load_plant("press8").with_effect("shaft_compliance", enabled=False)
    lin = Linearizer(pl, crank_phases=1)
    return {v: lin.linearize(v, ts=0.05) for v in (0.5, 1.5)}


@pytest.mark.parametrize("speed", [0.5, 1.5])
def test_compensator_upsets_the_next_unit_one_transport_delay_later(press8_rigid_plants, speed):
    lp = press8_rigid_plants[speed]
    tau = lp.delay(4).tau1
    t = np.arange(int(round(5 * tau / lp.dt)) + 1) * lp.dt
    k = 4
    S = lp.subsystem([f"u_{k}"], [f"e_{k - 1}", f"e_{k}", f"e_{k + 1}"])
    Y = control.forced_response(S, T=t, U=np.ones((1, len(t)))).outputs
    up, coupled = Y[0], Y[2]
    i = int(np.argmin(coupled))
    assert coupled[i] == pytest.approx(-1 / math.e, rel=0.02)  # sign and size
    assert t[i] == pytest.approx(tau, rel=0.03)  # one tau_1 after the move
    crossing = t[np.flatnonzero((coupled[:-1] < 0) & (coupled[1:] >= 0))[0]]
    assert crossing == pytest.approx(math.e / (math.e - 1) * tau, rel=0.03)
    assert nrmse(coupled, _coupling_reference(t / tau)) < 0.03
    assert np.max(np.abs(up)) < 1e-3  # strain travels downstream only


def test_coupled_press8_signs_and_dc_gains():
    lp = Linearizer(load_plant("press8"), crank_phases=1).linearize(1.0, per_repeat=True)
    mimo = lp.mimo()
    assert mimo.ninputs == 7 and mimo.noutputs == 7
    H0 = lp.frequency_response([0.0], exact=True)[:, :, 0].real
    e = [lp.outputs.index(f"e_{k}") for k in range(2, 9)]
    u = [lp.inputs.index(f"u_{k}") for k in range(2, 9)]
    G = H0[np.ix_(e, u)]
    # a parked compensator shifts its own register by -dl and no other one
    assert np.allclose(np.diag(G), -1.0, atol=1e-9)
    assert np.allclose(G - np.diag(np.diag(G)), 0.0, atol=1e-9)
    # the discrete plant has the same DC gains
    Hd = lp.frequency_response([0.0])[:, :, 0].real
    assert np.allclose(Hd[np.ix_(e, u)], G, atol=1e-9)
    # on the compliant shaft the coupling still peaks one tau_1 later, negative
    tau = lp.delay(3).tau1
    t = np.arange(int(round(3 * tau / lp.dt)) + 1) * lp.dt
    y = control.forced_response(lp.subsystem(["u_3"], ["e_4"]), T=t,
                                U=np.ones((1, len(t)))).outputs
    assert y[np.argmin(y)] < -0.3 and t[np.argmin(y)] == pytest.approx(tau, abs=lp.dt)


@pytest.mark.parametrize("offset", [0.0, 0.02, -0.03])
def test_span_pole_is_minus_speed_over_span_length(offset):
    pl = load_plant("press2")
    system, op, delays, _ = Linearizer(pl, crank_phases=1).exact_plant(
        0.7, compensator_positions=[offset])
    i = system.states.index("eps1")
    L = pl.unit(1).span_length + offset
    assert system.A[i, i] == pytest.approx(-op.outputs["V_2"] / L, rel=1e-12)  # eq 3
    assert delays[0].tau1 == pytest.approx(L / op.outputs["V_1"], rel=1e-12)
    assert op.outputs["e_2"] == pytest.approx(-offset, abs=1e-12)


def test_blade_input_is_a_torque_on_the_cylinder(lin2, press2_quiet):
    system = lin2.exact_plant(1.0)[0]
    for k in (1, 2):
        u = press2_quiet.unit(k)
        J = u.cylinder_inertia + u.impression_inertia * (u.cylinder_radius
                                                         / u.impression_radius) ** 2
        b = system.B[system.states.index(f"om_p{k}"), system.inputs.index(f"tau_blade_{k}")]
        assert b == pytest.approx(1 / J, rel=1e-12)  # eq 17a with the stuck roll


def test_frame_keeps_every_mode_and_drops_only_integrators(lin2):
    """The reduced plant has the full Jacobian's eigenvalues except the zero
    ones of the dropped integrators (angles, web travel, eq 1 integrals,
    stuck mode, stuck roll)."""
    import casadi as ca

    from regctl.trim import trim

    m = lin2.model
    op = trim(m, 1.0)
    A = np.asarray(ca.Function("J", [m.x, m.w, m.p], [ca.jacobian(m.rhs, m.x)])(
        op.x, op.w, m.P.numeric))
    full = np.linalg.eigvals(A)
    system = lin2.exact_plant(1.0)[0]
    red = np.linalg.eigvals(system.A)
    assert np.max(red.real) < 0  # open-loop stable
    nonzero = full[np.abs(full) > 1e-6]
    assert len(nonzero) == len(red)
    for lam in red:
        assert np.min(np.abs(nonzero - lam)) < 1e-6 * max(1.0, abs(lam))
    assert not {"th_m", "th_i1", "Ic2", "stuck1", "om_i1"} & set(system.states)


# --------------------------------------------------------------------------
# Signals, files, CLI
# --------------------------------------------------------------------------
def test_state_space_objects_have_named_signals(lin2):
    lp = lin2.linearize(1.0, per_repeat=True)
    ss = lp.ss
    assert ss.input_labels == ["u_2", "T_infeed", "T_exit", "v_line", "a_line",
                               "compliance_0", "compliance_1", "compliance_2",
                               "tau_blade_1", "tau_blade_2", "udot_2"]
    assert ss.output_labels == ["e_2", "T_0", "T_1", "T_2", "dl_2"]
    assert ss.dt == pytest.approx(lp.dt)
    siso = lp.siso(2)
    w = np.array([0.1, 1.0])
    assert np.allclose(siso.frequency_response(w).complex.ravel(),
                       ss.frequency_response(w).complex[0, 0].ravel(), rtol=1e-9)
    assert lp.frd(w).ninputs == 11


def test_bad_inputs_give_clear_errors(lin2, press2_quiet):
    with pytest.raises(PlantFileError, match=r"2 m/s is outside the operating range \[0.3, 1.5\]"):
        lin2.linearize(2.0, per_repeat=True)
    with pytest.raises(LinearizeError, match="expected a positive number of seconds"):
        lin2.linearize(1.0, ts=0.0)
    with pytest.raises(LinearizeError, match="expected a positive number of seconds"):
        lin2.linearize(1.0, ts=-0.1)
    with pytest.raises(LinearizeError, match=r"ts = 5 s is longer than .* choose ts <= 3 s"):
        lin2.linearize(1.0, ts=5.0)
    with pytest.raises(LinearizeError, match="exactly one of"):
        lin2.linearize(1.0)
    with pytest.raises(LinearizeError, match="exactly one of"):
        lin2.linearize(1.0, ts=0.1, pade=4)
    with pytest.raises(LinearizeError, match="Padé order 0"):
        lin2.linearize(1.0, pade=0)
    with pytest.raises(LinearizeError, match="outside the stroke"):
        lin2.exact_plant(1.0, compensator_positions=[1.0])
    with pytest.raises(LinearizeError, match="crank_phases"):
        Linearizer(press2_quiet, crank_phases=0)


def _edited(*edits: tuple[str, str]):
    return parse_plant(tomllib.loads(edit(embedded_text("press2"), *edits)), "edited.toml")


def test_trim_failure_names_the_limit_and_the_fix():
    pl = _edited(("torque_limit = 3000.0", "torque_limit = 5.0"))
    with pytest.raises(TrimError, match=r"needs 6\d\.\d+ N m .* torque_limit = 5 N m; raise"):
        linearize(pl, 1.0, per_repeat=True)


def test_slipping_nip_is_refused():
    pl = _edited(("nip_force = 8000.0", "nip_force = 10.0"))
    # the trim itself refuses it now (the simulator would start slipping too)
    with pytest.raises(TrimError, match="nip 1 cannot hold the web.*raise units nip_force"):
        linearize(pl, 1.0, per_repeat=True)


def test_per_repeat_needs_one_repeat_length():
    pl = _edited(('number = 2\nlabel = "b"',
                  'number = 2\nlabel = "b"\ncylinder_radius = 0.18\ngear_ratio = 2.4'))
    lin = Linearizer(pl, crank_phases=1)
    with pytest.raises(LinearizeError, match="per-repeat sampling needs one repeat length"):
        lin.linearize(1.0, per_repeat=True)
    assert lin.linearize(1.0, ts=0.2).dt == 0.2  # a fixed period is fine


def test_cli_writes_atomically_and_loads_back_the_same_objects(tmp_path, capsys):
    out = tmp_path / "plants.json"
    rc = main(["linearize", "press2", "--speeds", "0.6,1.2", "--per-repeat", "--pade", "4",
               "--out", str(out)])
    assert rc == 0
    assert "tau1 [samples]" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plants.json"]  # no temp file left
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~mask
    loaded = load_linearization(out)
    ref = linearize_speeds(load_plant("press2"), [0.6, 1.2], per_repeat=True, pade=4)
    assert loaded.speeds == (0.6, 1.2)
    for a, b in zip(loaded.discrete + loaded.pade, ref.discrete + ref.pade, strict=True):
        assert (a.method, a.dt, a.per_repeat, a.pade_order) == (b.method, b.dt, b.per_repeat,
                                                                 b.pade_order)
        for M in "ABCD":
            assert np.array_equal(getattr(a, M), getattr(b, M))
        assert a.states == b.states and a.inputs == b.inputs and a.outputs == b.outputs
        assert a.delays == b.delays
        assert a.operating_point == b.operating_point
        assert np.array_equal(a.exact.A, b.exact.A)
        assert a.exact.ramps == b.exact.ramps == ((a.inputs.index("v_line"),
                                                    a.inputs.index("a_line")),
                                                   (a.inputs.index("u_2"),
                                                    a.inputs.index("udot_2")))
        assert np.array_equal(a.blade.cos, b.blade.cos)
        assert a.ss.input_labels == b.ss.input_labels
    assert loaded.at(1.1).speed == 1.2


@pytest.mark.parametrize("args, message", [
    (["--speeds", "2.0", "--per-repeat"], "outside the operating range"),
    (["--speeds", "1,fast"], "'fast' is not a number"),
    (["--speeds", "1", "--ts", "0"], "--ts = 0: expected a positive sample period"),
    (["--speeds", "1", "--ts", "9"], "longer than the shortest span time constant"),
    (["--speeds", "1", "--pade", "99"], "expected an integer 1..16"),
])
def test_cli_bad_input_is_one_line(tmp_path, capsys, args, message):
    out = tmp_path / "x.json"
    assert main(["linearize", "press2", *args, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_loading_a_wrong_file_says_so(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    with pytest.raises(LinearizeError, match="not a regctl linearisation file"):
        load_linearization(bad)
    with pytest.raises(LinearizeError, match="no such linearisation file"):
        load_linearization(tmp_path / "missing.json")


def test_plants_sampled_twice_per_repeat_agree_with_the_per_repeat_plant():
    """per_repeat_plant(samples=2): the same delay system sampled at half a
    repeat (the span delay 2 x 5 samples, tau_2 5 samples: fractional parts
    exact).  For inputs held over each repeat, every second sample of its
    step responses is the per-repeat plant's, to rounding."""
    p = load_plant("press2")
    a, b = per_repeat_plant(p, 0.9), per_repeat_plant(p, 0.9, 2)
    assert b.dt == pytest.approx(a.dt / 2)
    ins, outs = ["u_2", "T_infeed", "v_line"], ["e_2", "T_1"]
    sa, sb = a.subsystem(ins, outs, reduce=False), b.subsystem(ins, outs, reduce=False)

    def step(ss, n, j):
        A, B, C, D = (np.asarray(M) for M in (ss.A, ss.B, ss.C, ss.D))
        x, y = np.zeros(A.shape[0]), []
        for _ in range(n):
            y.append(C @ x + D[:, j])
            x = A @ x + B[:, j]
        return np.array(y)

    for j in range(len(ins)):
        ya, yb = step(sa, 20, j), step(sb, 40, j)
        scale = np.abs(ya).max(axis=0)
        assert np.all(scale > 0)
        assert np.all(np.abs(ya - yb[::2]).max(axis=0) <= 1e-9 * scale), ins[j]
    assert per_repeat_plant(p, 0.9, 2) is b  # kept per process
