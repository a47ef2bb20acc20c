"""The minimum-variance benchmark of the Harris index (regctl.harris)."""

from __future__ import annotations

import numpy as np
import pytest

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
