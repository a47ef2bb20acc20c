"""Controller synthesis (issue 4): every strategy through one contract, the
Smith identity, MPC limits and fallback, unmet specs, bad design files."""

from __future__ import annotations

import subprocess
import sys

import control
import numpy as np
import pytest
from conftest import embedded_text, with_units

from regctl.closedloop import load_controller, minimum_variance_bound
from regctl.controller import Observation
from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.engine import REGISTRY, controller_from_gains, design, write_gains
from regctl.design.mpc_runtime import MPCController
from regctl.design.pid import PIDGains
from regctl.design.pidsmith import (
    closed_loop_stable,
    discrete_grid,
    siso_response,
    smith_loop,
    smith_split,
)
from regctl.design.spec import DesignFileError, load_design, parse_design
from regctl.metrics import unit_metrics
from regctl.plant import PlantFileError, load_plant
from regctl.scenarios import Scenario, get_scenario
from regctl.simulate import Simulator

SPEEDS = [0.6, 1.2]


def spec_for(strategy: str, **rob):
    data = {"design": {"name": strategy, "strategy": strategy, "speeds": SPEEDS},
            "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7, **rob}}
    return parse_design(data, f"<test {strategy}>")


@pytest.fixture(scope="module")
def press2():
    return load_plant("press2")


@pytest.fixture(scope="module")
def docs(press2):
    return {s: design(spec_for(s), press2) for s in REGISTRY}


def test_every_strategy_is_registered():
    assert set(REGISTRY) == {"pid", "smith", "lqr", "mpc"}


@pytest.mark.parametrize("strategy", ["pid", "smith", "lqr", "mpc"])
def test_contract(strategy, docs, press2):
    """Same contract for all: targets met at every speed, stable closed loop,
    finite commands within stroke and rate whatever the marks say."""
    doc = docs[strategy]
    assert doc["spec_met"], doc["unmet"]
    assert [e["speed"] for e in doc["schedule"]] == SPEEDS
    ctrl = controller_from_gains(doc, press2)
    ctrl.reset(2, 1.0)
    stroke = press2.unit(1).compensator_stroke
    rate = press2.unit(1).compensator_rate
    u_prev = np.zeros(1)
    t = 0.0
    rng = np.random.default_rng(0)
    for i in range(400):
        t += ctrl.sample_time
        marks = i % 19 == 0
        err = np.array([rng.choice([np.nan, 1.0, -1.0, 5e-5])]) if marks else np.zeros(0)
        obs = Observation(t=t, mark_unit=np.array([2] * len(err)), mark_time=np.full(len(err), t),
                          mark_error=err, tensions=np.full(3, 600.0), line_speed=1.0)
        u = ctrl.step(obs)
        assert u.shape == (1,) and np.all(np.isfinite(u))
        assert abs(u[0]) <= stroke + 1e-12
        assert abs(u[0] - u_prev[0]) <= rate * ctrl.sample_time * (1 + 1e-9)
        u_prev = u


def test_closed_loop_eigenvalues_inside_unit_circle(docs, press2):
    from regctl.linearize import linearize

    for v in SPEEDS:
        lp = linearize(press2, v, per_repeat=True)
        ss = lp.siso(2)
        for name in ("pid", "smith"):
            entry = next(e for e in docs[name]["schedule"] if e["speed"] == v)
            g = entry["loops"]["2"]
            gains = PIDGains(g["kp"], g["ki"], g["kd"], ss.dt)
            if name == "pid":
                assert closed_loop_stable(ss, gains)
            else:
                # perfect model: the characteristic polynomial is 1 + C P0
                A, B, C0 = smith_split(ss, g["delay_samples"])
                p0 = control.ss(A, B, C0, np.zeros((1, 1)), ss.dt)
                assert closed_loop_stable(p0, gains)
        for name in ("lqr", "mpc"):
            entry = next(e for e in docs[name]["schedule"] if e["speed"] == v)
            assert entry["margins"]["closed_loop_spectral_radius"] < 1.0


def test_smith_with_perfect_model_is_delay_free_loop_followed_by_delay():
    Ts, d = 1.0, 4
    P0 = control.tf([0.3], [1, -0.7], Ts)
    P = P0 * control.tf([1], [1] + [0] * d, Ts)
    ss = control.ss(P)
    A, B, C0 = smith_split(ss, d)
    p0 = control.ss(A, B, C0, np.zeros((1, 1)), Ts)
    w = discrete_grid(Ts, 300)
    assert np.allclose(siso_response(p0, w), siso_response(control.ss(P0), w), atol=1e-10)
    g = PIDGains(0.8, 0.4, 0.0, Ts)
    C = g.response(w)
    Pw, P0w = siso_response(ss, w), siso_response(p0, w)
    L = smith_loop(C, Pw, Pw, P0w)
    T = L / (1 + L)
    T0 = C * P0w / (1 + C * P0w)
    assert np.allclose(T, T0 * np.exp(-1j * w * Ts * d), atol=1e-9)


def test_unmet_spec_says_which_and_by_how_much(press2, tmp_path):
    doc = design(spec_for("pid", ms_max=1.0, pm_min=80.0), press2)
    assert not doc["spec_met"]
    assert any("ms" in line or "phase_margin" in line or "feasible" in line
               for line in doc["unmet"])
    assert all("target" in line for line in doc["unmet"])
    # and the CLI exits non-zero while still writing the gains for inspection
    spec = tmp_path / "bad.toml"
    spec.write_text('[design]\nname = "x"\nstrategy = "pid"\nspeeds = [1.0]\n'
                    "[robustness]\nms_max = 1.0\npm_min = 80.0\n")
    out = tmp_path / "g.json"
    r = subprocess.run([sys.executable, "-m", "regctl.cli", "design", str(spec), "--plant",
                        "press2", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 3, r.stderr
    assert "not met" in r.stdout and out.exists()


@pytest.mark.parametrize("text,key", [
    ('[design]\nname = "p"\nstrategy = "pid"\nspeeds = [1.0]\nspeds = 2\n', "design.speds"),
    ('[design]\nname = "p"\nstrategy = "pdi"\nspeeds = [1.0]\n', "design.strategy"),
    ('[design]\nname = "p"\nstrategy = "pid"\nspeeds = [1.2, 1.0]\n', "design.speeds"),
    ('[design]\nname = "p"\nstrategy = "pid"\nspeeds = [1.0]\n[robustness]\nms_max = -1\n',
     "robustness.ms_max"),
    ('[design]\nname = "p"\nstrategy = "pid"\nspeeds = [1.0]\n[mpc]\nhorizon = 3\n', "[mpc]"),
    ('[design]\nname = "p"\nstrategy = "lqr"\nspeeds = [1.0]\n[lqr]\nr_rate = "a"\n',
     "lqr.r_rate"),
])
def test_bad_design_files(tmp_path, text, key):
    p = tmp_path / "d.toml"
    p.write_text(text)
    with pytest.raises(DesignFileError) as err:
        load_design(p)
    assert str(p) in str(err.value) and key in str(err.value)


def test_design_speed_outside_plant_range(press2):
    with pytest.raises(PlantFileError, match="outside the operating range"):
        design(parse_design({"design": {"strategy": "pid", "speeds": [3.0]}}, "<t>"), press2)


def test_mpc_never_violates_hard_limits_on_the_nonlinear_press(docs, press2):
    # tight limits so that they bind: 20 um stroke, 10 um/s
    plant = press2.with_units(compensator_stroke=20e-6, compensator_rate=10e-6)
    ctrl = controller_from_gains(docs["mpc"], plant)
    res = Simulator(plant).run(get_scenario("tension-step"), controller=ctrl, duration=40.0)
    m = unit_metrics(res, 2)
    assert m.violations == 0
    dl = res.signals["dl_2"]
    assert np.max(np.abs(dl)) <= 20e-6 * (1 + 1e-9)
    assert np.max(np.abs(dl)) > 0.9 * 20e-6  # the stroke limit was active
    assert np.max(np.abs(np.diff(dl)) / 0.01) <= 10e-6 * 1.02


def test_mpc_fallback_engages_on_forced_solver_failure(docs, press2):
    ctrl = MPCController(docs["mpc"], press2, fail_every=2)
    res = Simulator(press2).run(get_scenario("tension-step"), controller=ctrl, duration=30.0)
    assert ctrl.fallbacks > 5
    assert ctrl.statuses.get("forced failure (test)", 0) == ctrl.fallbacks
    assert np.all(np.isfinite(res.signals["u_2"]))
    assert unit_metrics(res, 2).violations == 0


def test_gains_file_round_trip_and_cli_simulate(docs, press2, tmp_path):
    path = write_gains(docs["pid"], tmp_path / "pid.json")
    ctrl = load_controller(path, press2)
    res = Simulator(press2).run(get_scenario("steady"), controller=ctrl, duration=10.0)
    assert res.info["controller_calls"] > 100
    with pytest.raises(ValueError, match="designed for 2 units"):
        load_controller(path, load_plant("press8"))


@pytest.fixture(scope="module")
def press3(tmp_path_factory):
    text = with_units(embedded_text("press2"), {1: 0, 2: 1, 3: 2})
    text = text.replace('name = "press2"', 'name = "press3"')
    path = tmp_path_factory.mktemp("p3") / "press3.toml"
    path.write_text(text)
    return load_plant(path)


def test_coupled_lqg_beats_independent_loops(press3):
    """Compensator 2 upsets colour 3 later through strain transport; with the
    infeed-tension step hitting every span in turn, the coupled LQG, which
    models that, beats independent per-unit PI loops on every colour."""
    data = {"speeds": [1.0]}
    pid = design(parse_design({"design": {"strategy": "pid", **data}}, "<pid>"), press3)
    lqr = design(parse_design({"design": {"strategy": "lqr", **data}}, "<lqr>"), press3)
    sc = Scenario("coupled", "infeed step", 60.0, tension_step_time=10.0,
                  tension_step_size=0.05)
    out = {}
    for name, doc in (("pid", pid), ("lqr", lqr)):
        r = Simulator(press3).run(sc, controller=controller_from_gains(doc, press3))
        out[name] = [unit_metrics(r, k, onset=10.0).rms_error for k in (2, 3)]
    assert all(a < b for a, b in zip(out["lqr"], out["pid"], strict=True)), out


def test_minimum_variance_bound_is_below_open_loop(press2):
    mv = minimum_variance_bound(press2, 1.0)
    assert mv[2]["delay_samples"] >= mv[2]["first_response_samples"] >= 1
    assert 0 < mv[2]["mv_variance"] < mv[2]["open_loop_variance"]


def test_same_controller_runs_on_the_linear_plant(docs, press2):
    """One contract for both plants: the linear closed loop predicts the
    nonlinear one (doctor blade off so that only the step acts)."""
    from regctl.linear_sim import linear_metrics, run_linear
    from regctl.linearize import linearize

    plant = press2.with_effect("doctor_blade", enabled=False)
    lp = linearize(plant, 1.0, per_repeat=True)
    sc = get_scenario("tension-step")
    for name in ("pid", "lqr"):
        lin = run_linear(lp, plant, sc, controller_from_gains(docs[name], plant), seed=1)
        assert np.all(np.isfinite(lin["e"]))
        nl = Simulator(plant).run(sc, controller=controller_from_gains(docs[name], plant),
                                  seed=1)
        lm = linear_metrics(lin, 2, 10.0)
        nm = unit_metrics(nl, 2, onset=10.0)
        assert lm["peak_error"] == pytest.approx(nm.peak_error, rel=0.35), name


def test_pid_gain_scheduling_is_bumpless():
    """Velocity form: a change of gains between speeds changes the next
    increment, never the command already reached."""
    from regctl.design.runtime import ScheduledPID

    c = ScheduledPID([0.6, 1.5], [[-0.3], [-0.6]], [[-0.1], [-0.4]], [[0.0], [0.0]],
                     [0.05], [1.0])
    c.reset(2, 0.6)
    u, t = [], 0.0
    for i in range(40):
        t += 0.05
        v = 0.6 if i < 22 else 1.5  # the line speeds up between two calls
        mark = i % 5 == 0
        obs = Observation(t=t, mark_unit=np.array([2] if mark else [], dtype=int),
                          mark_time=np.array([t] if mark else []),
                          mark_error=np.array([1e-5] if mark else []),
                          tensions=np.zeros(3), line_speed=v)
        u.append(c.step(obs)[0])
    du = np.abs(np.diff(u))
    assert du[21] == 0.0  # the gains changed, no mark came: the command does not move
    # with a constant error only the integral acts: ki T e, at most 0.4 * 0.25 s * 1e-5
    assert du.max() <= 0.4 * 0.25 * 1e-5 * (1 + 1e-9)
    assert du[24] == pytest.approx(0.4 * 0.25 * 1e-5)  # the new gain from the next mark on


def test_mpc_is_deterministic(docs, press2):
    runs = []
    for _ in range(2):
        ctrl = controller_from_gains(docs["mpc"], press2)
        res = Simulator(press2).run(get_scenario("tension-noise"), controller=ctrl,
                                    duration=20.0, seed=5)
        runs.append(res.signals["u_2"])
    assert np.array_equal(runs[0], runs[1])
