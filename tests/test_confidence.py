"""Confidence intervals of the headline figures (issue 20): the Student-t
interval against textbook values and against its coverage on samples whose
mean is known; the comparison's figures and paired reductions by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from regctl.closedloop import BASELINE, figures, paired_reduction, targets
from regctl.confidence import Estimate, format_estimate, seeds_needed, t_interval


def test_interval_matches_the_t_table():
    # n = 2: mean 1, s = sqrt(2), sem = 1, t(0.975, 1) = 12.706 (table value)
    e = t_interval([0.0, 2.0])
    assert e.mean == 1.0 and e.n == 2
    assert e.half_width == pytest.approx(12.706, abs=1e-3)
    # n = 5: t(0.975, 4) = 2.776
    x = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert t_interval(x).half_width == pytest.approx(2.776 * math.sqrt(2.5 / 5), abs=1e-3)


def test_coverage_is_95_percent_on_normal_samples():
    rng = np.random.default_rng(1)
    hits = sum(t_interval(rng.normal(3.0, 2.0, size=4)).excludes(3.0) is False
               for _ in range(4000))
    # binomial(4000, 0.95): sd 13.8; +-4 sd
    assert abs(hits - 3800) < 56, hits


def test_one_replicate_has_no_interval_and_bad_values_are_refused():
    e = t_interval([2e-5])
    assert math.isnan(e.half_width) and not e.excludes(0.0)
    assert "no interval" in format_estimate(e, 1e6, "µm")
    with pytest.raises(ValueError, match="non-finite"):
        t_interval([1.0, float("nan")])
    with pytest.raises(ValueError, match="no values"):
        t_interval([])


def test_round_trip_and_display():
    e = Estimate(12.34e-6, 1.4e-6, 3)
    assert Estimate.from_dict(e.to_dict()) == e
    assert format_estimate(e, 1e6, "µm") == "12.3 ± 1.4 µm (n = 3)"


def test_seeds_needed_follows_the_square_root_law():
    e = t_interval([0.9, 1.1, 1.0, 0.95, 1.05, 1.0])
    n = seeds_needed(e, 0.01)
    sd = float(np.std([0.9, 1.1, 1.0, 0.95, 1.05, 1.0], ddof=1))
    # large-n limit: 1.96 sd / sqrt(n) = 0.01 -> n = (196 sd)^2
    assert n == pytest.approx((196 * sd) ** 2, rel=0.05)
    assert seeds_needed(t_interval([1.0]), 0.05) is None


def _rows():
    # two seeds, two colours; open loop 60/64 um, lqr 28/36 then 30/34, pid 40/44 each
    rows = []
    data = {"open-loop": {0: (60, 64), 1: (60, 64)}, "lqr": {0: (28, 36), 1: (30, 34)},
            "pid": {0: (40, 44), 1: (41, 45)}}
    for s, by_seed in data.items():
        for sd, vals in by_seed.items():
            for k, v in zip((2, 3), vals, strict=True):
                rows.append({"strategy": s, "scenario": "tension-step", "unit": k, "seed": sd,
                             "peak_error": v * 1e-6, "violations": 0})
    return rows


def test_figures_and_paired_reduction_by_hand():
    rows = _rows()
    f = figures(rows, "lqr", "tension-step")
    assert f["mean"]["mean"] == pytest.approx(32e-6) and f["mean"]["n"] == 2
    assert f["mean"]["half_width"] == pytest.approx(0.0, abs=1e-12)  # 32 and 32
    assert f["worst_colour"] == 3 and f["worst"]["mean"] == pytest.approx(35e-6)
    # per seed 1 - 32/62 both seeds
    r = paired_reduction(rows, "lqr", "open-loop", "tension-step")
    assert r["mean"] == pytest.approx(1 - 32 / 62)
    t = targets(rows)["peak_reduction"]["tension-step"]
    assert t["best_coupled"] == "lqr" and t["beats_pid"] and t["beats_pid_separated"]
    assert targets(rows)["baseline"] == BASELINE


def test_a_single_seed_is_never_called_separated():
    rows = [r for r in _rows() if r["seed"] == 0]
    t = targets(rows)["peak_reduction"]["tension-step"]
    assert t["beats_pid"] and not t["beats_pid_separated"]
    assert t["figures"]["lqr"]["mean"]["n"] == 1


def _run(sc, v, rms):
    return {"scenario": sc, "speed": v, "harris": False,
            "colours": [{"rms_error": x * 1e-6} for x in rms]}


def test_report_recommendation_says_when_the_top_two_are_not_separated():
    from regctl.report.summary import paired_run_difference, recommend

    a = [_run("steady", 1.0, (10, 12)), _run("tension-step", 1.0, (20, 22)),
         _run("splice", 1.0, (30, 30))]
    close = [_run("steady", 1.0, (12, 11)), _run("tension-step", 1.0, (20, 21)),
             _run("splice", 1.0, (29, 30))]  # differences +0.5, -0.5, -0.5 um
    far = [_run("steady", 1.0, (15, 17)), _run("tension-step", 1.0, (26, 27)),
           _run("splice", 1.0, (36, 35))]  # +5, +5.5, +5.5 um
    d = paired_run_difference(far, a)
    assert d.n == 3 and d.mean == pytest.approx(16e-6 / 3)
    for other, separated in ((close, False), (far, True)):
        strategies = [{"name": "a", "score": 20.0e-6, "eligible": True, "reasons": [],
                       "runs": a},
                      {"name": "b", "score": 21.0e-6, "eligible": True, "reasons": [],
                       "runs": other}]
        _, rec = recommend(strategies, 40e-6)
        assert rec["name"] == "a" and rec["separated"] is separated
        assert rec["margin_interval"]["n"] == 3


def test_harris_index_interval_over_seeds():
    from regctl.closedloop import HARRIS_SUFFIX, harris_intervals
    from regctl.plant import load_plant

    plant = load_plant("press2")  # two units: one colour (2)
    mv = {2: {"mv_variance": 1e-12, "classical_variance": 1e-12,
              "open_loop_variance": 5e-12, "delay_samples": 1}}
    rows = [{"strategy": "lqr", "scenario": "tension-noise" + HARRIS_SUFFIX, "unit": 2,
             "seed": sd, "variance": v * 1e-12} for sd, v in ((0, 1.2), (1, 1.4), (2, 1.3))]
    h = harris_intervals(rows, plant, 1.0, mv)["lqr"]
    assert h["mean"] == pytest.approx(1.3) and h["n"] == 3
    # s = 0.1, t(0.975, 2) = 4.303
    assert h["half_width"] == pytest.approx(4.303 * 0.1 / math.sqrt(3), abs=1e-3)
    assert h["seeds_for_precision"] > 3
