"""The minimum-variance benchmark of the Harris index (regctl.harris)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.coupled import design_from_entry
from regctl.design.engine import design
from regctl.design.spec import parse_design
from regctl.harris import design_variances, h2_variances, minimum_variance_bound
from regctl.linearize import linearize
from regctl.plant import load_plant


def _delay_loop(d: int, phi: float, sigma: float, meas: float):
    """y = u delayed d samples + n,  n = sigma sqrt(1-phi^2)/(1 - phi q^-1) w."""
    n = d + 1  # shift register of u (d states) and the noise state
    A = np.zeros((n, n))
    A[1:d, 0:d - 1] = np.eye(d - 1)
    A[d, d] = phi
    Bu = np.zeros((n, 1))
    Bu[0, 0] = 1.0
    Gw = np.zeros((n, 1))
    Gw[d, 0] = 1.0
    C = np.zeros((1, n))
    C[0, d - 1] = 1.0
    C[0, d] = 1.0
    return A, Bu, Gw, C, np.array([[(1 - phi**2) * sigma**2]]), np.array([[meas**2]])


@pytest.mark.parametrize(("d", "phi"), [(1, 0.5), (3, 0.8), (6, 0.95)])
def test_h2_benchmark_is_harris_for_a_dead_time_loop(d, phi):
    # Harris (1989): var_min = sum_{i<d} psi_i^2, psi_i = b phi^i (plus the
    # stationary part carried by the noise state before the first input acts)
    sigma = 3.0
    A, Bu, Gw, C, Qw, Rn = _delay_loop(d, phi, sigma, 1e-6)
    b2 = (1 - phi**2) * sigma**2
    # the output at time t holds n(t); u reaches it after d steps, so the part
    # of n(t) predictable from n(t-d) is removable: var = sigma^2 (1 - phi^(2d))
    want = sigma**2 * (1 - phi ** (2 * d))
    assert want == pytest.approx(b2 * sum(phi ** (2 * i) for i in range(d)))
    got = h2_variances(A, Bu, Gw, C, C, Qw, Rn, scale=1.0)[0]
    assert got == pytest.approx(want, rel=1e-3)


def test_h2_benchmark_grows_with_the_sensor_noise():
    A, Bu, Gw, C, Qw, _ = _delay_loop(3, 0.9, 1.0, 0.0)
    v = [h2_variances(A, Bu, Gw, C, C, Qw, np.array([[s**2]]), scale=1.0)[0]
         for s in (1e-3, 0.3, 1.0)]
    assert v[0] < v[1] < v[2] < 1.0  # never above the open-loop variance


@pytest.fixture(scope="module")
def press2_lqg():
    plant = load_plant("press2").with_effect("doctor_blade", enabled=False)
    spec = parse_design({"design": {"name": "lqr", "strategy": "lqr", "speeds": [1.0]},
                         "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7}},
                        "<test>")
    doc = design(spec, plant)
    return plant, doc


def test_no_design_beats_the_benchmark(press2_lqg):
    # the benchmark is a lower bound of the sum over colours: the shipped LQG,
    # in closed loop with the same linear plant and noise, stays above it
    plant, doc = press2_lqg
    lp = linearize(plant, 1.0, per_repeat=True)
    mv = minimum_variance_bound(plant, 1.0, lp=lp)
    bound = sum(b["mv_variance"] for b in mv.values())
    d = design_from_entry(doc["schedule"][0])
    var = design_variances(d, plant, lp)
    assert np.all(np.isfinite(var))
    assert var.sum() >= bound * (1 - 1e-6)
    op = sum(b["open_loop_variance"] for b in mv.values())
    assert bound < op
    for b in mv.values():
        assert 0 < b["mv_variance"] < b["open_loop_variance"]


def test_without_the_blade_model_the_lqg_comes_closer_to_the_benchmark(press2_lqg):
    # the blade oscillators of the Kalman filter feed mark noise back; the
    # minimum-variance design (designs/lqr_mv.toml) leaves them out
    plant, doc = press2_lqg
    lp = linearize(plant, 1.0, per_repeat=True)
    mv = minimum_variance_bound(plant, 1.0, lp=lp)
    bound = sum(b["mv_variance"] for b in mv.values())
    spec = parse_design({"design": {"name": "lqr-mv", "strategy": "lqr", "speeds": [1.0]},
                         "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7},
                         "lqr": {"blade_model": False, "q_integral": 2e-4, "r_rate": 3e-3}},
                        "<test>")
    mvdoc = design(spec, load_plant("press2"))
    assert mvdoc["spec_met"]
    entry = mvdoc["schedule"][0]
    assert not any(b.startswith("blade") for b in entry["blocks"])
    assert any(b.startswith("blade") for b in
               design(parse_design({"design": {"name": "lqr", "strategy": "lqr",
                                               "speeds": [1.0]}}, "<t>"),
                      load_plant("press2"))["schedule"][0]["blocks"])
    v_mv = design_variances(design_from_entry(entry), plant, lp).sum()
    v_lqr = design_variances(design_from_entry(doc["schedule"][0]), plant, lp).sum()
    assert bound <= v_mv < v_lqr


@pytest.mark.parametrize("strategy", ["lqr", "mpc"])
@pytest.mark.parametrize(("value", "expected"), [(1.0, "a pole radius in \\[0, 1\\)"),
                                                  ("x", "a number")])
def test_bad_blade_damping_is_named(strategy, value, expected):
    from regctl.design.spec import DesignFileError

    with pytest.raises(DesignFileError, match=f"{strategy}.blade_damping.*{expected}"):
        parse_design({"design": {"name": "l", "strategy": strategy, "speeds": [1.0]},
                      strategy: {"blade_damping": value}}, "f.toml")


def test_mpc_takes_the_kalman_filter_options_of_the_lqr():
    """The MPC's estimator is the LQG's (regctl.design.coupled.design_entry):
    its spec takes the same keys, and the design honours them."""
    plant = load_plant("press2")
    spec = parse_design({"design": {"name": "m", "strategy": "mpc", "speeds": [1.0]},
                         "mpc": {"blade_model": False, "use_tensions": False}}, "<t>")
    entry = design(spec, plant)["schedule"][0]
    assert not any(b.startswith("blade") for b in entry["blocks"])
    assert entry["dims"]["T"] == 0


def test_harris_target_picks_the_best_all_colour_index():
    from regctl.harris import harris_target

    rows = [{"strategy": "open-loop", "unit": 0, "harris_index": 4.0},
            {"strategy": "a", "unit": 2, "harris_index": 1.2},
            {"strategy": "a", "unit": 3, "harris_index": 3.0},
            {"strategy": "a", "unit": 0, "harris_index": 1.25},
            {"strategy": "b", "unit": 2, "harris_index": 2.0},
            {"strategy": "b", "unit": 0, "harris_index": 2.0}]
    t = harris_target(rows)
    assert t["best_strategy"] == "a" and t["meets_target"]
    assert t["worst_colour"] == 3 and t["worst_colour_index"] == 3.0


def test_a_failed_benchmark_is_reported_not_raised(monkeypatch):
    # the report says why the Harris index is missing instead of failing
    import regctl.report.summary as summary
    from regctl.report import html

    def fail(*a, **k):
        raise ArithmeticError("H2 benchmark loop not stable (spectral radius 1.000001)")

    monkeypatch.setattr(summary, "minimum_variance_bound", fail)
    plant = load_plant("press2")
    rows = [{"strategy": "open-loop", "scenario": "tension-noise (blade off)", "unit": 2,
             "variance": 1e-12}]
    h = summary._harris(plant, {}, rows)
    assert "spectral radius" in h["error"]
    page = html._harris(html._Page({"comparison": {"harris": h}}))
    assert "Not computed" in page and "spectral radius" in page


def test_harris_table_averages_the_seeds():
    from regctl.harris import harris_table

    plant = load_plant("press2")
    rows = [{"strategy": "a", "scenario": "tension-noise (blade off)", "unit": 2,
             "seed": s, "variance": v} for s, v in ((0, 1e-12), (1, 3e-12))]
    mv = {2: {"mv_variance": 1e-12, "classical_variance": 1e-12,
              "open_loop_variance": 5e-12, "delay_samples": 3}}
    t = harris_table(rows, plant, 1.0, mv)
    assert [r["harris_index"] for r in t] == pytest.approx([2.0, 2.0])


def test_targets_average_over_seeds_and_give_each_seed():
    from regctl.closedloop import targets

    def row(s, seed, peak, sc="speed-ramp"):
        return {"strategy": s, "scenario": sc, "seed": seed, "peak_error": peak,
                "violations": 0, "unit": 2}

    rows = [row("open-loop", 0, 60.0), row("open-loop", 1, 60.0),
            row("mpc_plan", 0, 28.0), row("mpc_plan", 1, 32.0),
            row("lqr", 0, 40.0), row("lqr", 1, 40.0), row("pid", 0, 50.0), row("pid", 1, 52.0)]
    e = targets(rows)["peak_reduction"]["speed-ramp"]
    assert e["best_coupled"] == "mpc_plan" and e["seeds"] == [0, 1]
    assert e["reduction_vs_open_loop"] == pytest.approx(0.5)
    assert e["reduction_per_seed"] == pytest.approx({"0": 1 - 28 / 60, "1": 1 - 32 / 60})
    assert e["meets_50_percent"] and e["beats_pid"]
    one = targets([r for r in rows if r["seed"] == 1])["peak_reduction"]["speed-ramp"]
    assert not one["meets_50_percent"] and "reduction_per_seed" not in one


def test_compare_runs_every_seed_on_the_same_noise_for_every_strategy():
    """Two seeds: a row per seed; open loop's true error does not read the
    marks (the same at both seeds), the closed loop's does."""
    from regctl.closedloop import compare

    plant = load_plant("press2")
    spec = parse_design({"design": {"name": "p", "strategy": "pid", "speeds": [1.0]}}, "<t>")
    rows = compare(plant, {"pid": design(spec, plant)}, scenarios=("steady",), speeds=(1.0,),
                   seed=(0, 1), duration=10.0, workers=1, warmup=0.0)
    by = {(r["strategy"], r["seed"]): r for r in rows}
    assert sorted(by) == [("open-loop", 0), ("open-loop", 1), ("pid", 0), ("pid", 1)]
    assert by["open-loop", 0]["peak_error"] == by["open-loop", 1]["peak_error"]
    assert by["pid", 0]["peak_error"] != by["pid", 1]["peak_error"]


@pytest.mark.parametrize(("text", "seeds"), [("0", (0,)), ("0-2,5,1", (0, 1, 2, 5)),
                                             (" 3 , 4-4", (3, 4))])
def test_seeds_option(text, seeds):
    from regctl.cli.compare import parse_seeds

    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["x", "-1", "3-1", "0,,1", "1.5"])
def test_bad_seeds_option(text):
    from regctl.cli.compare import parse_seeds

    with pytest.raises(ValueError, match="--seeds"):
        parse_seeds(text)


# --------------------------------------------------------------------------
# The disturbance lifted exactly to the repeat rate (issue 20, section 1)
# --------------------------------------------------------------------------
TS = 0.9  # s, a repeat
SIGMA, CORNER = 2.0, 0.2  # N, Hz


def _toy(channels, d_e: float):
    """No core dynamics: output e_2 = d_e T_infeed(t) + the delay
    ``channels`` (DelayChannel rows over the inputs [u_2, T_infeed]), output
    T_0 = T_infeed(t) (a load cell on the disturbance itself)."""
    from regctl.delays import DelaySystem

    return DelaySystem(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((2, 0)),
                       np.array([[0.0, d_e], [0.0, 1.0]]), tuple(channels), (),
                       ("u_2", "T_infeed"), ("e_2", "T_0"))


def _u_delay(tau: float):
    from regctl.delays import DelayChannel

    return DelayChannel("u", "point", tau, 0, np.zeros(0), np.array([1.0, 0.0]))


def _bound(sys, meas: float = 1e-6):
    from regctl.harris import lift
    from regctl.scenarios import FirstOrderNoise

    L = lift(sys, TS, FirstOrderNoise(SIGMA, CORNER), commands=["u_2"],
             outputs=["e_2", "T_0"])
    Rn = np.diag([(meas * SIGMA) ** 2] * 2)
    return h2_variances(L.A, L.Bu, L.G, L.C[:1], L.C, L.Q, Rn, scale=1.0)[0]


@pytest.mark.parametrize("d", [1, 2, 4])
def test_bound_on_a_pure_delay_loop_is_the_sampled_process_minimum_variance(d):
    # e[n] = z(nT) + u[n - d], z the continuous first-order process: from
    # z((n-d)T) the best prediction of z(nT) is e^{-lambda d T} z((n-d)T)
    # (Markov), so the minimum variance is sigma^2 (1 - e^{-2 lambda d T})
    lam = 2 * np.pi * CORNER
    want = SIGMA**2 * (1 - np.exp(-2 * lam * d * TS))
    assert _bound(_toy([_u_delay(d * TS)], 1.0)) == pytest.approx(want, rel=1e-3)


@pytest.mark.parametrize(("beta", "d"), [(1.0, 2), (0.6, 1), (1.7, 2), (1.7, 3)])
def test_bound_of_a_windowed_disturbance_is_the_analytic_minimum_variance(beta, d):
    # e[n] = integral of z over [nT - beta T, nT] + u[n - d]: the register
    # responds to the process between the samples (whole and fractional
    # windows).  Given z((n-d)T), E[integral] = z((n-d)T) e^{-lam (d - beta) T}
    # (1 - e^{-lam beta T}) / lam, and the integral's variance is
    # 2 sigma^2 (lam beta T - 1 + e^{-lam beta T}) / lam^2.
    from regctl.delays import DelayChannel

    lam = 2 * np.pi * CORNER
    w = DelayChannel("w", "window", beta * TS, 0, np.zeros(0), np.array([0.0, 1.0]))
    var_int = 2 * SIGMA**2 * (lam * beta * TS - 1 + np.exp(-lam * beta * TS)) / lam**2
    gain = np.exp(-lam * (d - beta) * TS) * (1 - np.exp(-lam * beta * TS)) / lam
    want = var_int - gain**2 * SIGMA**2
    assert _bound(_toy([w, _u_delay(d * TS)], 0.0)) == pytest.approx(want, rel=1e-3)
    # the old model (the process held over each repeat, AR(1) at the repeat
    # rate) is far off here: its integral over a repeat has variance T^2 sigma^2
    if beta == 1.0:
        assert abs(var_int / (TS**2 * SIGMA**2) - 1) > 0.2


def test_harris_figure_counts_d_terms_from_the_first_nonzero_one():
    # e[n] = z(nT - 1.5 T) + u(nT - 2.3 T): the held command acts after d = 3
    # samples; the noise of sample n - 1 cannot reach e[n] (psi_0 = psi_1 =
    # 0), that of n - 2 can (r = 2).  Harris: the noise of the d samples from
    # r on, here over [(n - 4) T, (n - 1.5) T]: sigma^2 (1 - e^{-2 lam 2.5 T}).
    from regctl.delays import DelayChannel
    from regctl.harris import classical_harris, lift
    from regctl.scenarios import FirstOrderNoise

    lam = 2 * np.pi * CORNER
    z = DelayChannel("z", "point", 1.5 * TS, 0, np.zeros(0), np.array([0.0, 1.0]))
    L = lift(_toy([z, _u_delay(2.3 * TS)], 0.0), TS, FirstOrderNoise(SIGMA, CORNER),
             commands=["u_2"], outputs=["e_2"])
    h = classical_harris(L, "e_2", "u_2")
    assert h["delay_samples"] == 3
    assert h["disturbance_first_samples"] == 2
    assert h["classical_variance"] == pytest.approx(SIGMA**2 * (1 - np.exp(-5 * lam * TS)),
                                                    rel=1e-9)
    # counting d terms from psi_0 would keep only the noise over [(n-2)T, (n-1.5)T]
    from_psi0 = SIGMA**2 * (1 - np.exp(-2 * lam * 0.5 * TS))
    assert h["classical_variance"] > 1.4 * from_psi0
    assert h["open_loop_variance"] == pytest.approx(SIGMA**2, rel=1e-9)


@pytest.fixture(scope="module")
def press2_harris():
    plant = load_plant("press2").with_effect("doctor_blade", enabled=False)
    lp = linearize(plant, 1.0, per_repeat=True)
    return plant, lp, minimum_variance_bound(plant, 1.0, lp=lp)


def test_press_harris_delay_is_the_compensators_one_sample(press2_harris):
    # the default (kinematic) compensator moves the register within the
    # sample after the command: d = 1, not ceil(tau2 / Ts) = 3
    plant, lp, mv = press2_harris
    ss = lp.siso(2)
    A, B, C, D = (np.asarray(M) for M in (ss.A, ss.B, ss.C, ss.D))
    assert D[0, 0] == 0 and abs((C @ B)[0, 0]) > 0.01  # [m/m] within one repeat
    assert lp.delay(2).onset == 0.0 and np.ceil(lp.delay(2).tau2_samples) == 3
    assert mv[2]["delay_samples"] == 1 and mv[2]["disturbance_first_samples"] == 1
    assert 0 < mv[2]["classical_variance"] < mv[2]["open_loop_variance"]


def test_lifted_open_loop_variance_is_the_spectral_integral(press2_harris):
    # the press's disturbance channel with its exact delays in the frequency
    # domain: var e = (1/pi) int_0^inf |H(jw)|^2 2 lam s^2 / (w^2 + lam^2) dw,
    # no sampling involved; the lifted model's stationary variance must agree
    plant, lp, mv = press2_harris
    lam = 2 * np.pi * 0.2  # the built-in tension-noise: 1 % RMS, 0.2 Hz
    s2 = (0.01 * plant.line.infeed_tension) ** 2
    w = np.r_[0.0, np.logspace(-4, 3, 20001)]
    H = lp.exact.frequency_response(w)[lp.exact.outputs.index("e_2"),
                                       lp.exact.inputs.index("T_infeed")]
    want = np.trapezoid(np.abs(H) ** 2 * 2 * lam * s2 / (w**2 + lam**2), w) / np.pi
    assert mv[2]["open_loop_variance"] == pytest.approx(want, rel=1e-4)


def test_lifted_disturbance_is_the_simulators_noise_at_the_repeat_rate():
    """The simulator's own generator (Scenario.infeed_tension on its record
    grid, held over each record) sampled at the repeat instants and
    integrated over each repeat, against the lifted model of the same
    scenario.  Tolerance: 4 standard errors, from 20 batch means of the
    record itself (24 000 s, 25 000 repeats: about 1 % for the variances,
    2.5 % for the lag-one covariance)."""
    from regctl.delays import DelayChannel
    from regctl.harris import lift, tension_noise
    from regctl.scenarios import get_scenario

    plant = load_plant("press2")
    sc = get_scenario("tension-noise")
    Ts = plant.unit(1).circumference / plant.line.nominal_speed  # the repeat
    dt = plant.simulation.record_step
    n_rec = int(24000.0 / dt)
    t_mid = (np.arange(n_rec) + 0.5) * dt  # the simulator samples mid-record
    x = sc.infeed_tension(plant, t_mid, np.random.default_rng(20)) - plant.line.infeed_tension
    edges = np.arange(n_rec + 1) * dt
    cum = np.r_[0.0, np.cumsum(x) * dt]  # exact integral of the held record
    tn = np.arange(1, int(edges[-1] / Ts)) * Ts
    point = x[np.floor(tn / dt).astype(int)]
    integral = np.diff(np.interp(tn, edges, cum))
    point = point[1:]
    # the lifted model: output 0 the process at the sample, 1 its repeat integral
    w = DelayChannel("w", "window", Ts, 1, np.zeros(0), np.array([0.0, 1.0]))
    sys = _toy([w], 1.0)
    sys = type(sys)(sys.A, sys.B, sys.C, np.array([[0.0, 1.0], [0.0, 0.0]]), sys.channels,
                    (), sys.inputs, sys.outputs)
    L = lift(sys, Ts, tension_noise(plant, sc), commands=["u_2"], outputs=["e_2", "T_0"])
    X = sla.solve_discrete_lyapunov(L.A, L.G @ L.Q @ L.G.T)
    var_model = np.diag(L.C @ X @ L.C.T)
    lag1_model = (L.C[0] @ L.A @ X @ L.C[0])
    for est, model, se_max in ((point**2, var_model[0], 0.02),
                               (integral**2, var_model[1], 0.02),
                               (point[1:] * point[:-1], lag1_model, 0.04)):
        batches = np.array([b.mean() for b in np.array_split(est, 20)])
        se = batches.std(ddof=1) / np.sqrt(len(batches))
        assert se < se_max * abs(model)
        assert abs(est.mean() - model) < 4 * se, (est.mean(), model, se)
    # and it is the scenario's process: 1 % RMS of the set-point, 0.2 Hz
    lam = 2 * np.pi * 0.2
    s2 = (0.01 * plant.line.infeed_tension) ** 2
    assert var_model[0] == pytest.approx(s2, rel=1e-9)
    assert var_model[1] == pytest.approx(2 * s2 * (lam * Ts - 1 + np.exp(-lam * Ts)) / lam**2,
                                         rel=1e-9)
