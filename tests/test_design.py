"""Controller synthesis (issue 4): every strategy through one contract, the
Smith identity, MPC limits and fallback, unmet specs, bad design files."""

from __future__ import annotations

import copy
import dataclasses
import subprocess
import sys

import control
import numpy as np
import oracles
import pytest
from conftest import DESIGN_SPEEDS, embedded_text, spec_for, with_units

from regctl.closedloop import load_controller, minimum_variance_bound
from regctl.controller import Observation
from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.coupled import design_from_entry
from regctl.design.engine import (
    REGISTRY,
    controller_from_gains,
    design,
    load_gains,
    write_gains,
)
from regctl.design.mpc import MPCProblem, MPCWeights, lqr_cost, terminal_cost
from regctl.design.mpc_runtime import MPCController
from regctl.design.pid import PIDGains
from regctl.design.pidsmith import (
    closed_loop_stable,
    discrete_grid,
    siso_response,
    smith_free_model,
    smith_free_response,
    smith_loop,
    smith_split,
)
from regctl.design.spec import DesignFileError, load_design, parse_design
from regctl.linearize import per_repeat_plant
from regctl.metrics import unit_metrics
from regctl.plant import PlantFileError, load_plant
from regctl.scenarios import Scenario, get_scenario
from regctl.simulate import Simulator

SPEEDS = DESIGN_SPEEDS


@pytest.fixture(scope="module")
def press2(press2_plant):
    return press2_plant


@pytest.fixture(scope="module")
def docs(press2_docs):
    return press2_docs


def test_every_strategy_is_registered():
    assert set(REGISTRY) == {"pid", "smith", "lqr", "mpc", "pid_resonant"}


@pytest.mark.parametrize("strategy", ["pid", "smith", "lqr", "mpc", "pid_resonant"])
def test_contract(strategy, docs, press2, press2_independent):
    """Same contract for all: targets met at every speed, stable closed loop,
    finite commands within stroke and rate whatever the marks say.  The
    targets are judged on the delivered gains by python-control
    (tests/oracles.py), not by the design's own ``spec_met``; that verdict
    must agree."""
    doc = docs[strategy]
    rob = spec_for(strategy).robustness
    # (pid_resonant's margins are recomputed by python-control in tests/test_resonant.py)
    misses = [f"{row['speed']} m/s, loop {k}: {miss}"
              for row in press2_independent.get(strategy, []) for k, m in row["margins"].items()
              for miss in oracles.spec_misses(m, ms_max=rob.ms_max, pm_min=rob.pm_min,
                                              gm_min=rob.gm_min, dm_min=rob.dm_min)]
    assert misses == []
    assert all(np.max(np.abs(row["poles"])) < 1
               for row in press2_independent.get(strategy, []))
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


def test_closed_loop_eigenvalues_inside_unit_circle(docs, press2, press2_independent):
    """The closed loops built by python-control from the plant's matrices and
    the gains files' numbers (tests/oracles.py: the PID, the whole Smith
    predictor with its internal model on the true plant, the LQG's Kalman
    filter and regulator) have every pole inside the unit circle; the coupled
    designs' reported spectral radius is that of this loop.  The design's own
    checks (closed_loop_stable, on the Smith predictor's delay-free model
    only) must agree."""
    for name, rows in press2_independent.items():
        for row, entry in zip(rows, docs[name]["schedule"], strict=True):
            rho = float(np.max(np.abs(row["poles"])))
            assert rho < 1.0, (name, row["speed"], rho)
            if name in ("lqr", "mpc"):
                assert entry["margins"]["closed_loop_spectral_radius"] == pytest.approx(
                    rho, rel=1e-9)
    for v in SPEEDS:
        ss = per_repeat_plant(press2, v).siso(2)
        for name in ("pid", "smith"):
            entry = next(e for e in docs[name]["schedule"] if e["speed"] == v)
            g = entry["loops"]["2"]
            gains = PIDGains(g["kp"], g["ki"], g["kd"], ss.dt)
            model = ss if name == "pid" else smith_free_model(ss, g["delay_samples"])[0]
            assert closed_loop_stable(model, gains)
        # PI + resonator: the closed loop of the plant and the controller's
        # transfer function, python-control's poles
        entry = next(e for e in docs["pid_resonant"]["schedule"] if e["speed"] == v)
        g = entry["loops"]["2"]
        Ts = ss.dt
        z = control.tf([1, 0], [1], Ts)
        C = g["kp"] + g["ki"] * Ts * z / (z - 1)
        for t in g["resonant"]:
            th = t["turn_per_repeat_rad"]
            C = C + control.tf(Ts * t["gain"] * np.array(
                [np.cos(t["phase_rad"]), -np.cos(t["phase_rad"] - th), 0.0]),
                [1.0, -2 * np.cos(th), 1.0], Ts)
        cl = control.feedback(control.ss(C) * ss, 1)
        assert np.max(np.abs(control.poles(cl))) < 1.0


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


def test_smith_predictor_removes_a_lasting_disturbance(docs, press2):
    """The press's u_k -> e_k is not a pure delay: the compensator's strain
    effect is immediate (the head h_1..h_d) and its span change arrives tau2
    later.  The primary must see P + (1 - z^-d) P0, so that the corrected
    error's static gain is the plant's and the integral action removes a
    lasting register error.  With P0 alone (the textbook form, right only
    for a pure delay) |S(0)| = |head(1) / P0(1)|, and the tension step's
    lasting register error came out at -1.3 times open loop's."""
    from regctl.linear_sim import run_linear
    from regctl.linearize import per_repeat_plant

    for entry in docs["smith"]["schedule"]:
        lp = per_repeat_plant(press2, entry["speed"])
        w = discrete_grid(lp.dt)[:3]
        g = entry["loops"]["2"]
        P = siso_response(lp.siso(2), w)
        P0 = siso_response(control.ss(*smith_split(lp.siso(2), g["delay_samples"]),
                                      np.zeros((1, 1)), lp.dt), w)
        S = 1 / (1 + smith_loop(PIDGains(g["kp"], g["ki"], 0.0, lp.dt).response(w), P, P,
                                smith_free_response(P, P0, w, g["delay_samples"], lp.dt)))
        assert np.all(np.abs(S) < 1e-2)
    quiet = press2.with_effect("doctor_blade", enabled=False)
    quiet = dataclasses.replace(quiet, sensor=dataclasses.replace(
        quiet.sensor, mark_noise=0.0, mark_resolution=0.0, tension_noise=0.0))
    v = 1.2
    sc = dataclasses.replace(get_scenario("tension-step"), speed=v / quiet.line.max_speed,
                             duration=120.0)
    lp = per_repeat_plant(quiet, v)
    ol = run_linear(lp, quiet, sc, None)
    cl = run_linear(lp, quiet, sc, controller_from_gains(docs["smith"], quiet))
    late = ol["t"] > 90.0
    lasting = np.mean(ol["e"][0, late])
    assert abs(lasting) > 5e-6  # the step leaves a lasting register error open loop
    assert abs(np.mean(cl["e"][0, late])) < 0.05 * abs(lasting)


def test_unmet_spec_says_which_and_by_how_much(press2, tmp_path):
    """Ms <= 1 cannot be met: every unmet line names the target, and the miss
    it states equals the independently computed margin (python-control on the
    delivered gains, tests/oracles.py) less the target.  Measured: Ms
    1.0000088 at 0.6 m/s and 1.0000044 at 1.2 m/s against 1, which the
    4-digit lines used to print as "ms = 1, target 1"."""
    import re

    doc = design(spec_for("pid", ms_max=1.0, pm_min=80.0), press2)
    assert not doc["spec_met"]
    assert all("target" in line and "missed by" in line for line in doc["unmet"])
    pattern = re.compile(r"speed (\S+) m/s, loop (\d+): (\w+) = (\S+), target (\S+), "
                         r"missed by (\S+)$")
    lines = [pattern.match(line) for line in doc["unmet"]]
    assert all(lines), doc["unmet"]
    ms_lines = [m for m in lines if m[3] == "ms"]
    assert len(ms_lines) == len(SPEEDS)
    for m in ms_lines:
        v, k = float(m[1]), int(m[2])
        i = next(j for j, e in enumerate(doc["schedule"]) if e["speed"] == v)
        lp = per_repeat_plant(press2, v)
        w = oracles.grid(lp.dt)
        ms = oracles.margins(oracles.entry_loops(doc, i, lp, w)[k], w)["ms"]
        assert float(m[4]) == pytest.approx(ms, rel=1e-6)
        assert float(m[5]) == 1.0
        assert ms - 1.0 > 1e-6  # a real miss, not a rounding
        assert float(m[6]) == pytest.approx(ms - 1.0, rel=5e-3)  # printed to 3 digits
        met, got, target = doc["schedule"][i]["checks"][str(k)]["ms"]
        assert not met and got - target == pytest.approx(ms - 1.0, rel=1e-6)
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
    # the message names the design file and its key as well as the plant's range
    with pytest.raises(PlantFileError, match=r"d.toml: design.speeds: grid speed 3 m/s is "
                                             r"outside the operating range"):
        design(parse_design({"design": {"strategy": "pid", "speeds": [3.0]}}, "d.toml"), press2)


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


TIGHT = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 200000}


def mpc_case(doc: dict, *, speed_index: int = 0):
    """(design, weights) of one grid speed of an MPC design document."""
    o = doc["mpc"]
    w = MPCWeights(q_error=o["q_error"], q_integral=o["q_integral"], r_input=o["r_input"],
                   r_rate=o["r_rate"], soft_penalty=o["soft_penalty"], e_max=o["e_max_m"])
    return design_from_entry(doc["schedule"][speed_index]), w


def start_state(d, *, error_um: float, u_prev: float, seed: int = 0) -> np.ndarray:
    """An augmented state whose free response (command held, 30 repeats)
    peaks at ``error_um`` (µm)."""
    rng = np.random.default_rng(seed)
    z0 = np.zeros(d.A.shape[0])
    z0[:d.n_plant] = rng.normal(size=d.n_plant)
    z, peak = z0.copy(), 0.0
    for _ in range(30):
        z = d.A @ z
        peak = max(peak, float(np.max(np.abs(d.Cm[:d.n_e] @ z))))
    z0 *= error_um * 1e-6 / peak
    z0[d.n_plant:d.n_plant + d.n_u] = u_prev
    return z0


def reference_plan(d, w: MPCWeights, z0, *, horizon: int, stroke: float, rate_step: float,
                   soft_from):
    """The MPC's QP written out plainly, independent of the condensation: the
    LQG's model with du as input simulated step by step, the cost summed term
    by term (the LQG's stage cost, its cost to go at the end, the slack), the
    limits on the simulated commands and errors (colour c's soft rows from
    mark ``soft_from[c]`` on); scipy SLSQP over the commands [µm] and one
    slack per colour [µm]."""
    from scipy.optimize import minimize

    Q, R = lqr_cost(d, w)
    P = terminal_cost(d, Q, R)
    m, ne, H = d.n_u, d.n_e, horizon
    iu = slice(d.n_plant, d.n_plant + m)
    rho = w.soft_penalty * w.q_error
    e_max = w.e_max * 1e6
    rows = np.arange(H)[:, None] >= np.asarray(soft_from)[None, :]  # (k, c) constrained

    def run(v):
        U = v[:H * m].reshape(H, m) * 1e-6
        z, cost, errs = z0.copy(), 0.0, []
        for k in range(H):
            du = U[k] - z[iu]
            cost += du @ R @ du
            z = d.A @ z + d.B @ du
            cost += z @ (P if k == H - 1 else Q) @ z
            errs.append(d.Cm[:ne] @ z * 1e6)
        s = v[H * m:]
        return cost + rho * s @ s, np.array(errs), U

    def rate_rows(v):
        U = v[:H * m].reshape(H, m)
        du = np.diff(np.vstack([z0[iu] * 1e6, U]), axis=0).ravel()
        return np.r_[rate_step * 1e6 - du, rate_step * 1e6 + du]

    def soft_rows(v):
        _, e, _ = run(v)
        s = np.tile(v[H * m:], (H, 1))
        return np.r_[(e_max + s - e)[rows], (e_max + s + e)[rows]]

    def central(fun):
        # exact derivatives: central differences are exact for the quadratic
        # cost and the linear constraints (up to rounding)
        def jac(v):
            cols = [(np.asarray(fun(v + h)) - np.asarray(fun(v - h))) / 2.0
                    for h in np.eye(len(v))]
            return np.array(cols).T
        return jac

    bounds = [(-stroke * 1e6, stroke * 1e6)] * (H * m) + [(0.0, None)] * ne
    x0 = np.r_[np.tile(z0[iu] * 1e6, H), np.zeros(ne)]  # the command held
    scale = run(x0)[0]  # SLSQP's ftol is absolute: cost O(1)

    def cost(v):
        return run(v)[0] / scale

    res = minimize(cost, x0, jac=central(cost), method="SLSQP", bounds=bounds,
                   constraints=[{"type": "ineq", "fun": rate_rows, "jac": central(rate_rows)},
                                {"type": "ineq", "fun": soft_rows, "jac": central(soft_rows)}],
                   options={"ftol": 1e-12, "maxiter": 2000})
    assert res.success, res.message

    def plan_cost(U):
        """Cost of commands U [m] (H x m) with their best slack."""
        v = np.r_[np.ravel(U) * 1e6, np.zeros(ne)]
        v[H * m:] = np.maximum(np.where(rows, np.abs(run(v)[1]), 0.0).max(axis=0) - e_max, 0.0)
        return run(v)[0]

    return run(res.x)[2], res.x[H * m:], plan_cost


def test_mpc_terminal_cost_is_the_lqg_cost_to_go(docs):
    """The MPC's stage cost is the LQG's: the DARE of it gives the LQG's gain."""
    d, w = mpc_case(docs["mpc"])
    Q, R = lqr_cost(d, w)
    P = terminal_cost(d, Q, R)
    K = np.linalg.solve(R + d.B.T @ P @ d.B, d.B.T @ P @ d.A)
    np.testing.assert_allclose(K, d.K, rtol=1e-8, atol=1e-10 * np.abs(d.K).max())


@pytest.mark.parametrize("horizon", [1, 3, 12])
def test_condensed_mpc_without_active_constraints_is_the_lqg(docs, horizon):
    """With the LQG's cost to go as terminal cost, the unconstrained first move
    is u_prev - K z0 at any horizon; the production tolerances stay within
    0.05 µm of it."""
    d, w = mpc_case(docs["mpc"])
    # a state whose LQG move is a real one, not zero = zero (a random state
    # in the reduced model's basis can ask for almost none)
    for seed in range(10):
        z0 = start_state(d, error_um=30.0, u_prev=4e-6, seed=seed)
        u_lqg = z0[d.n_plant:d.n_plant + d.n_u] - d.K @ z0
        if np.abs(u_lqg).max() > 1e-6:
            break
    assert np.abs(u_lqg).max() > 1e-6
    tight = MPCProblem(d, horizon=horizon, stroke=1.0, weights=w, settings=TIGHT)
    sol = tight.solve(z0, 1.0)
    assert sol.status == "solved"
    np.testing.assert_allclose(sol.command, u_lqg, rtol=0, atol=1e-12)
    prod = MPCProblem(d, horizon=horizon, stroke=1.0, weights=w).solve(z0, 1.0)
    np.testing.assert_allclose(prod.command, u_lqg, rtol=0, atol=0.05e-6)


@pytest.mark.parametrize("case", ["inactive", "rate and stroke", "soft output",
                                  "soft output, negative"])
def test_condensed_mpc_equals_the_plainly_written_qp(docs, case):
    """Same plan as the QP written out step by step and solved by SLSQP, with
    every kind of constraint inactive and active."""
    d, w = mpc_case(docs["mpc"])
    H = 6
    stroke, rate, error = {"inactive": (1.0, 1.0, 30.0), "rate and stroke": (6e-6, 2e-6, 60.0),
                           "soft output": (1.0, 1.0, 60.0),
                           "soft output, negative": (1.0, 1.0, -60.0)}[case]
    if case.startswith("soft output"):
        w = MPCWeights(**{**w.__dict__, "e_max": 2e-6, "soft_penalty": 0.5})
    z0 = np.sign(error) * start_state(d, error_um=abs(error), u_prev=3e-6)
    prob = MPCProblem(d, horizon=H, stroke=stroke, weights=w, settings=TIGHT)
    sol = prob.solve(z0, rate)
    U_ref, s_ref, plan_cost = reference_plan(d, w, z0, horizon=H, stroke=stroke,
                                             rate_step=rate, soft_from=prob.soft_from)
    assert sol.status == "solved"
    # the same plan to 0.01 um (the soft rows leave a flat valley: measured
    # 0.005 um apart there, with OSQP's plan the cheaper by 5e-9 relative),
    # and OSQP's no costlier than SLSQP's
    np.testing.assert_allclose(sol.plan, U_ref, rtol=0, atol=0.01e-6)
    assert plan_cost(sol.plan) <= plan_cost(U_ref) * (1 + 1e-9)
    u_lqg = z0[d.n_plant:d.n_plant + d.n_u] - d.K @ z0
    du = np.diff(np.vstack([z0[d.n_plant:d.n_plant + d.n_u], U_ref]), axis=0)
    if case == "inactive":
        np.testing.assert_allclose(U_ref[0], u_lqg, rtol=0, atol=1e-3 * 1e-6)
        assert np.all(s_ref < 1e-6)
    elif case == "rate and stroke":
        assert np.abs(U_ref[0] - u_lqg).max() > 0.5e-6  # the limits changed the move
        assert np.isclose(np.abs(du), rate, rtol=0, atol=1e-9).any()
        assert np.isclose(np.abs(U_ref), stroke, rtol=0, atol=1e-9).any()
    else:
        assert s_ref.max() > 1.0  # µm beyond the tolerance: the slack is in use
        assert np.abs(U_ref[0] - u_lqg).max() > 0.5e-6


def test_mpc_soft_rows_wait_for_the_compensators_right_way_effect():
    """Under eq 1 as printed a compensator's move first shifts its own
    register the wrong way; soft rows on those marks made the loop chase
    that part into a growing oscillation.  press8 at 0.6 m/s, linear plant, tension-step with the
    tolerance at 30 um (it binds): measured mean peak 15.0 um against 14.9
    unconstrained; with soft rows from the first mark 61.4 um."""
    from regctl.closedloop import at_speed, warmup_time
    from regctl.linear_sim import linear_metrics, run_linear
    from regctl.linearize import per_repeat_plant
    from regctl.metrics import scenario_onset

    plant = load_plant("press8")  # eq 1 as printed: the compensator starts the wrong way
    plant = dataclasses.replace(plant, registration=dataclasses.replace(
        plant.registration, compensator="eq1"))
    data = {"design": {"name": "mpc", "strategy": "mpc", "speeds": [0.6]},
            "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7}}
    doc = design(parse_design(data, "<test mpc soft>"), plant)
    sc = at_speed(get_scenario("tension-step"), plant, 0.6)
    lp = per_repeat_plant(plant, 0.6)
    peaks = {}
    for e_max in (100e-6, 30e-6):
        d = copy.deepcopy(doc)
        d["mpc"]["e_max_m"] = e_max
        ctrl = controller_from_gains(d, plant)
        k0 = ctrl.problems[0].soft_from
        assert np.all(k0 >= 2), k0  # press8: 3 at every colour
        tr = run_linear(lp, plant, sc, ctrl, seed=0, warmup=warmup_time(plant, sc, None))
        peaks[e_max] = np.array([linear_metrics(tr, k, scenario_onset(sc))["peak_error"]
                                 for k in range(2, plant.n_units + 1)])
        assert ctrl.fallbacks == 0
    assert peaks[100e-6].max() > 40e-6  # colour 2 (48 um): the 30 um rows bind
    assert peaks[30e-6].mean() < 1.1 * peaks[100e-6].mean(), peaks


def test_mpc_closed_loop_is_the_lqg_where_no_limit_binds(docs, press2, monkeypatch):
    """Same weights, no limit active: the MPC moves the compensator as the
    LQG does, repeat after repeat, on the nonlinear press (Kalman estimate
    as x0, the held command as u_{-1}, the terminal cost all consistent).
    Solved to 1e-7 here: at the run-time tolerance (1e-3) the MPC's commands
    differ from the LQG's by up to 0.75 % on press2's tension step (0.3 um of
    40 um), the solver's accuracy compounded by the integral action."""
    import regctl.design.mpc as mpc_module

    for key, value in (("eps_abs", 1e-7), ("eps_rel", 1e-7), ("max_iter", 40000)):
        monkeypatch.setitem(mpc_module.OSQP_SETTINGS, key, value)
    u = {}
    for name in ("lqr", "mpc"):
        ctrl = controller_from_gains(docs[name], press2)
        res = Simulator(press2).run(get_scenario("tension-step"), controller=ctrl, duration=25.0)
        u[name] = res.signals["u_2"]
    assert ctrl.fallbacks == 0 and np.max(np.abs(u["mpc"])) > 5e-6  # the loop worked
    np.testing.assert_allclose(u["mpc"], u["lqr"], rtol=0, atol=1e-9)


def test_mpc_fallback_engages_on_forced_solver_failure(docs, press2):
    ctrl = MPCController(docs["mpc"], press2, fail_every=2)
    res = Simulator(press2).run(get_scenario("tension-step"), controller=ctrl, duration=30.0)
    assert ctrl.fallbacks > 5
    assert ctrl.statuses.get("forced failure (test)", 0) == ctrl.fallbacks
    assert np.all(np.isfinite(res.signals["u_2"]))
    assert unit_metrics(res, 2).violations == 0


def test_gains_file_round_trip_and_cli_simulate(docs, press2, tmp_path):
    path = write_gains(docs["pid"], tmp_path / "pid.json")
    # the reloaded document is the written one, number by number
    assert oracles.numbers(docs["pid"], load_gains(path)) == []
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


@pytest.mark.parametrize("jordan", [True, False])
def test_frequency_response_equals_dense_solves(jordan):
    # the per-repeat plants' delay shift registers are Jordan blocks at 0,
    # where the modal form fails and the Schur back substitution is used
    from regctl.design.pidsmith import z_response

    rng = np.random.default_rng(1)
    n = 40
    A = np.zeros((n, n))
    if jordan:
        A[:15, :15] = np.diag(np.ones(14), -1)
    else:
        A[:15, :15] = np.diag(rng.uniform(-0.5, 0.5, 15))
    M = rng.standard_normal((25, 25))
    A[15:, 15:] = 0.9 * M / np.max(np.abs(np.linalg.eigvals(M)))
    A[15:, 14] = rng.standard_normal(25)
    B, C, D = rng.standard_normal((n, 2)), rng.standard_normal((3, n)), rng.standard_normal((3, 2))
    z = np.exp(1j * np.geomspace(1e-3, 3.1, 50))
    ref = np.array([C @ np.linalg.solve(zi * np.eye(n) - A, B) + D for zi in z])
    got = z_response(A, B, C, D, z)
    assert np.max(np.abs(got - ref)) < 1e-10 * np.max(np.abs(ref))


# --------------------------------------------------------------------------
# Line-speed preview (lqr/mpc ``line_preview``)
# --------------------------------------------------------------------------
PREVIEW_GRID = [0.6, 0.75, 0.9, 1.05, 1.2, 1.35, 1.5]


@pytest.fixture(scope="module")
def press8_lqr_preview():
    """press8's LQG without the preview (designs/lqr.toml's grid) and with it
    (designs/mpc_preview.toml's grid and preview)."""
    plant = load_plant("press8")
    out = {}
    for pv in (False, True):
        data = {"design": {"name": "lqr", "strategy": "lqr",
                           "speeds": PREVIEW_GRID if pv else [0.6, 0.9, 1.2, 1.5]},
                "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7},
                "lqr": {"line_preview": pv}}
        out[pv] = design(parse_design(data, "<test lqr preview>"), plant)
        assert out[pv]["spec_met"]
    return plant, out


def _ramp_errors(plant, doc, sc):
    """Mean over colours of the peak and RMS register error on ``sc``, with
    noise-free marks and load cells: a design's effect on a ramp is a few µm,
    and one seed's noise moves a ramp's mean peak by as much (press8's
    preview: 35.2-38.3 µm over seeds 0-3)."""
    from regctl.closedloop import warmup_time

    plant = dataclasses.replace(plant, sensor=dataclasses.replace(
        plant.sensor, mark_noise=0.0, mark_resolution=0.0, tension_noise=0.0))
    ctrl = controller_from_gains(doc, plant)
    res = Simulator(plant).run(sc, controller=ctrl, seed=0,
                               warmup=warmup_time(plant, sc, None))
    keep = res.t >= 0
    e = np.array([res.signals[f"etrue_{k}"][keep] for k in range(2, plant.n_units + 1)])
    u = np.array([res.signals[f"u_{k}"] for k in range(2, plant.n_units + 1)])
    assert np.all(np.isfinite(u))
    return np.abs(e).max(axis=1).mean(), np.sqrt(np.mean(e**2, axis=1)).mean()


def test_line_preview_cuts_the_ramp_peak_on_press8(press8_lqr_preview):
    """The drive's ramp (its reference, target and rate) as known inputs of
    the LQR and the Kalman filter's prediction, and the past repeat's speed
    corrected to the measured one: on press8's speed-ramp (0.6 -> 1.5 m/s in
    30 s, blades running, noise-free sensors) the mean peak falls by 9 % and
    the mean RMS by 33 % (measured: 39.9 -> 36.4 um, RMS 16.5 -> 11.1 um)."""
    plant, docs_ = press8_lqr_preview
    sc = get_scenario("speed-ramp")
    peak0, rms0 = _ramp_errors(plant, docs_[False], sc)
    peak1, rms1 = _ramp_errors(plant, docs_[True], sc)
    assert peak1 < 0.95 * peak0, (peak0, peak1)
    assert rms1 < 0.8 * rms0, (rms0, rms1)


def test_line_preview_without_the_drive_uses_the_measured_speed(press8_lqr_preview,
                                                                monkeypatch):
    """A drive that gives nothing (NaN reference, target and rate): the speed
    is taken to stay, the past repeat's measured speed corrects the
    prediction, and the commands stay finite.  Measured (noise-free sensors,
    kinematic compensator): mean peak 30.0 um against 29.4 without the
    preview (on eq 1 as printed, whose compensator starts the wrong way, the
    measured speed alone helped: 37.3 against 39.9 um); the loop must not be
    upset by the missing drive information."""
    from regctl.scenarios import Scenario

    plant, docs_ = press8_lqr_preview
    sc = get_scenario("speed-ramp")
    peak0, rms0 = _ramp_errors(plant, docs_[False], sc)
    monkeypatch.setattr(Scenario, "speed_command", lambda self, plant, t: (np.nan,) * 4)
    peak1, rms1 = _ramp_errors(plant, docs_[True], sc)
    assert peak1 < 1.05 * peak0, (peak0, peak1)
    assert rms1 < 1.05 * rms0, (rms0, rms1)


def test_line_preview_crosses_grid_switches_without_a_kick(press8_lqr_preview):
    """A slow ramp (0.6 -> 0.9 m/s in 120 s, blades off) crosses two grid
    switches of the preview design (at 0.675 and 0.825 m/s).  Each design's
    operating point is a trim phased to zero register at its own speed, so
    re-referring the speed deviation at a switch must not count the phasing
    as a register change (it is absorbed into the steady point the new
    design regulates about).  Measured: 7.0 um mean peak against 6.5 um for
    designs/lqr.toml's grid without the preview; counting the phasing as a
    register change gave 7.5 um."""
    from dataclasses import replace

    plant, docs_ = press8_lqr_preview
    quiet = plant.with_effect("doctor_blade", enabled=False)
    sc = replace(get_scenario("speed-ramp"), ramp_duration=120.0, ramp_to=0.6, duration=160.0)
    peak0, _ = _ramp_errors(quiet, docs_[False], sc)
    peak1, _ = _ramp_errors(quiet, docs_[True], sc)
    assert peak1 < 1.1 * peak0, (peak0, peak1)


def test_line_preview_states_follow_the_drive(press8_lqr_preview):
    """The known states written at a repeat: the mid-repeat speed deviation
    and the mean acceleration over each coming repeat, ending where the ramp
    generator reaches its target."""
    from regctl.controller import Observation

    plant, docs_ = press8_lqr_preview
    ctrl = controller_from_gains(docs_[True], plant)
    ctrl.reset(plant.n_units, 1.475)
    d = ctrl.designs[ctrl.j]
    assert d.known.size == 3 and ctrl.speeds[ctrl.j] == 1.5
    # filter neither estimates nor measures them
    assert not set(d.known) & set(d.est) and np.all(d.Cm[:, d.known] == 0)
    obs = Observation(t=0.0, mark_unit=np.zeros(0, int), mark_time=np.zeros(0),
                      mark_error=np.zeros(0), tensions=np.zeros(plant.n_units + 1),
                      line_speed=1.474, speed_reference=1.475, speed_target=1.5,
                      speed_rate=0.03)
    got = ctrl._preview(obs, 2)
    period = plant.unit(1).circumference / 1.474  # 0.64 s
    tau = 0.025 / 0.03  # s to the target: within the second repeat
    assert period < tau < 2 * period
    np.testing.assert_allclose(got, [1.475 + 0.03 * 0.5 * period - 1.5, 0.03,
                                     0.03 * (tau - period) / period], rtol=1e-12)
    down = Observation(**{**obs.__dict__, "speed_target": 1.2})
    assert ctrl._preview(down, 2)[1] == -0.03
    none = Observation(**{**obs.__dict__, "speed_reference": np.nan, "speed_target": np.nan,
                          "speed_rate": np.nan})
    np.testing.assert_allclose(ctrl._preview(none, 2), [1.474 - 1.5, 0.0, 0.0])


def test_gains_with_the_removed_line_feedforward_get_a_clear_error(press8_lqr_preview):
    from regctl.design.engine import GainsFileError

    plant, docs_ = press8_lqr_preview
    doc = copy.deepcopy(docs_[False])
    doc["schedule"][0]["dims"]["m"] = 2
    with pytest.raises(GainsFileError, match="line_feedforward.*line_preview.*regctl design"):
        controller_from_gains(doc, plant)


def test_ramped_commands_cut_the_sawtooth_on_press8():
    """command_hold = "ramp" against "step" on press8's steady scenario at
    1.5 m/s, blades running: the LQG's staircase of command steps gives way
    to ramps.  Measured on the kinematic compensator: mean peak over the
    colours 7.30 -> 7.15 um (on eq 1 as printed, where each step's
    wrong-way start made a register spike between the marks, 10.0 -> 7.5 um,
    colour 8 18.5 -> 7.8 um)."""
    from regctl.closedloop import at_speed, warmup_time

    plant = load_plant("press8")
    sc = at_speed(get_scenario("steady"), plant, 1.5)
    peak = {}
    for hold in ("step", "ramp"):
        data = {"design": {"name": "lqr", "strategy": "lqr", "speeds": [1.5]},
                "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7},
                "lqr": {"command_hold": hold}}
        doc = design(parse_design(data, f"<test lqr {hold}>"), plant)
        assert doc["spec_met"], hold
        assert doc["schedule"][0]["command_hold"] == hold
        res = Simulator(plant).run(sc, controller=controller_from_gains(doc, plant), seed=0,
                                   warmup=warmup_time(plant, sc, None))
        peak[hold] = np.mean([unit_metrics(res, k).peak_error
                              for k in range(2, plant.n_units + 1)])
    assert peak["ramp"] < peak["step"], peak


@pytest.mark.parametrize(("section", "key", "value", "expected"), [
    ("lqr", "command_hold", "linear", "one of 'step', 'ramp'"),
    ("mpc", "command_hold", True, "one of 'step', 'ramp'"),
    ("mpc", "line_preview", "yes", "true or false"),
    ("lqr", "preview_repeats", 0, "an integer >= 1"),
    ("mpc", "preview_repeats", 2.5, "an integer >= 0"),
    ("lqr", "line_feedforward", True, "is no longer read; write line_preview = true"),
    ("mpc", "line_rate_pole", 0.7, "is no longer read; write line_preview = true"),
])
def test_bad_coupled_design_options_are_named(section, key, value, expected):
    with pytest.raises(DesignFileError, match=f"f.toml: key '{section}.{key}'.*{expected}"):
        parse_design({"design": {"name": "x", "strategy": section, "speeds": [1.0]},
                      section: {key: value}}, "f.toml")


@pytest.mark.parametrize("strategy", ["pid", "smith"])
def test_bound_on_the_blade_lines(strategy):
    """[pid] / [smith] blade_sensitivity_max: |S| at the doctor blades'
    fundamental and second harmonic within the bound at every speed and loop,
    checked in the gains file (a bound the tuner cannot meet, 0.5 on press2,
    is reported as unmet, not written silently); no blades, no check."""
    from regctl.design.strategies import blade_lines

    plant = load_plant("press2")

    def doc(bound, p=plant):
        spec = parse_design({"design": {"name": "p", "strategy": strategy,
                                        "speeds": [0.6, 1.2]},
                             strategy: {"blade_sensitivity_max": bound}}, "<t>")
        return design(spec, p)

    def independent_s(d):
        """Per schedule entry and colour: |S| = 1/|1 + C P| at the blade lines,
        recomputed from the gains and the plant (tests/oracles.py), and the
        tuner's own (met, achieved, target)."""
        out = []
        for i, e in enumerate(d["schedule"]):
            lp = per_repeat_plant(plant, e["speed"])
            w_lines = oracles.blade_line_frequencies(plant, e["speed"], lp.dt)
            # the plant file's gearing gives the linearisation's blade lines
            lin = 2 * np.pi * np.array(sorted({h * f for f in lp.blade.frequency
                                               for h in (1, 2)}))
            np.testing.assert_allclose(w_lines, lin[lin < np.pi / lp.dt], rtol=1e-9)
            assert len(w_lines) and blade_lines(plant, e["speed"])
            for key, c in e["checks"].items():
                S = oracles.sensitivity_at(
                    lambda w, i=i, key=key, lp=lp: oracles.entry_loops(d, i, lp, w)[int(key)],
                    w_lines)
                out.append((e["speed"], key, float(S.max()), c["blade_sensitivity"]))
        return out

    bounded = doc(1.2)
    assert bounded["spec_met"]
    for _v, _k, s_max, (met, achieved, target) in independent_s(bounded):
        assert s_max <= 1.2 * (1 + 1e-9) and met and target == 1.2
        assert achieved == pytest.approx(s_max, rel=1e-9)
    free = doc(0.0)
    assert all("blade_sensitivity" not in c for e in free["schedule"]
               for c in e["checks"].values())
    strict = doc(0.5)  # a PI cannot keep |S| <= 0.5 there: said, not written silently
    assert not strict["spec_met"] and strict["unmet"]
    misses = [(v, k, s_max) for v, k, s_max, _ in independent_s(strict) if s_max > 0.5]
    assert misses
    for v, k, s_max in misses:
        line = next(u for u in strict["unmet"] if u.startswith(f"speed {v:g} m/s, loop {k}: "
                                                               "blade_sensitivity"))
        assert float(line.rsplit("missed by ", 1)[1]) == pytest.approx(s_max - 0.5, rel=5e-3)
    quiet = plant.with_effect("doctor_blade", enabled=False)
    assert blade_lines(quiet, 1.0) == ()
    assert all("blade_sensitivity" not in c for e in doc(1.2, quiet)["schedule"]
               for c in e["checks"].values())
    with pytest.raises(DesignFileError, match="blade_sensitivity_max"):
        parse_design({"design": {"name": "p", "strategy": strategy, "speeds": [1.0]},
                      strategy: {"blade_sensitivity_max": -1}}, "<t>")
