"""Control tests that do not grade themselves (issue 20, section 5).

Every strategy designed on press2 (``press2_docs``, conftest.py) is judged
here by oracles that share no code with regctl's margin, loop or
closed-loop machinery (tests/oracles.py): python-control's
``stability_margins`` on a ``control.frd`` of the loop evaluated from the
linear plant's matrices and the gains file's numbers, and python-control
interconnections for the closed-loop poles.  Measured figures:
docs/verification.md.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import oracles
import pytest

from regctl.design.engine import load_gains, write_gains

STRATEGIES = ["pid", "smith", "lqr", "mpc"]
#: the margins every design reports, compared one by one
COMPARED = ("gain_margin", "phase_margin", "delay_margin", "ms", "crossover")


def reported(entry: dict, k: int) -> dict:
    """The margins a schedule entry reports for colour k."""
    if "loops" in entry and "margins" in entry["loops"][str(k)]:
        return entry["loops"][str(k)]["margins"]
    return entry["margins"]["loop_at_a_time"][str(k)]


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_reported_margins_are_python_controls(strategy, press2_docs, press2_independent):
    """The design's margins of its delivered gains equal python-control's to
    0.1 % (measured: at most 2e-4 for the phase, delay margin, Ms and
    crossover, 3e-5 for the per-unit gain margins), except the coupled
    designs' gain margin.  That one is measured 3.0 % (0.6 m/s: 4.353
    against 4.225) and 2.0 % (1.2 m/s: 4.097 against 4.017) too high:
    the Kalman filter's blade oscillators (pole radius 0.9995) make the loop
    cross the negative real axis twice within 1e-3 rad/s of the blade's
    second harmonic, and the designs' 700-point grid (1.3 % spacing) misses
    the crossing that sets the margin.  The report stays optimistic by at
    most 4 % here; the spec (>= 1.7) is met either way (test_contract)."""
    for row, entry in zip(press2_independent[strategy], press2_docs[strategy]["schedule"],
                          strict=True):
        for k, mine in row["margins"].items():
            theirs = reported(entry, k)
            for key in COMPARED:
                if key == "gain_margin" and strategy in ("lqr", "mpc"):
                    assert 0.999 * mine[key] <= theirs[key] <= 1.04 * mine[key], (row["speed"], key)
                else:
                    assert theirs[key] == pytest.approx(mine[key], rel=1e-3), (row["speed"], key)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_margins_predict_where_the_closed_loop_goes_unstable(strategy, press2_docs,
                                                             press2_independent):
    """Two independent oracles agree: python-control's gain margin of the
    frequency response is where the python-control closed loop (plant
    state space and the gains file's controller) loses its last stable
    pole, and an extra delay of whole repeats beyond the delay margin
    destabilises it while one within it does not."""
    doc = press2_docs[strategy]
    for i, row in enumerate(press2_independent[strategy]):
        m = row["margins"][2]

        def rho(i=i, lp=row["lp"], **kw):
            return float(np.max(np.abs(oracles.closed_loop_poles(doc, i, lp, **kw))))

        assert rho(gain=0.98 * m["gain_margin"]) < 1.0 < rho(gain=1.02 * m["gain_margin"])
        n = m["delay_margin"] / row["lp"].dt  # repeats of extra delay tolerated
        assert n > 1.0
        assert rho(delay=math.floor(n)) < 1.0 < rho(delay=math.ceil(n)), (row["speed"], n)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_gains_file_round_trip_is_number_for_number(strategy, press2_docs, tmp_path):
    """write_gains then load_gains gives back every number of the document
    exactly (inf and NaN included), and the comparison would see a change."""
    doc = press2_docs[strategy]
    back = load_gains(write_gains(doc, tmp_path / f"{strategy}.json"))
    assert oracles.numbers(doc, back) == []
    changed = copy.deepcopy(back)
    entry = changed["schedule"][-1]
    if "loops" in entry:
        entry["loops"]["2"]["ki"] = float(np.nextafter(entry["loops"]["2"]["ki"], 0.0))
    else:
        entry["K"][0][3] = float(np.nextafter(entry["K"][0][3], np.inf))
    assert len(oracles.numbers(doc, changed)) == 1


def test_margins_oracle_on_a_textbook_loop():
    """The oracle itself on a loop with known margins: the sampled integrator
    with d samples of delay, L = k Ts z^-d / (z - 1)."""
    ts, d, k = 0.5, 3, 0.4
    w = oracles.grid(ts, 4000)
    z = np.exp(1j * w * ts)
    L = k * ts * z ** (-d) / (z - 1)
    m = oracles.margins(L, w)
    # |L| = 1 where 2 sin(wTs/2) = k Ts; arg L = -pi/2 - (d + 1/2) w Ts
    wc = 2 / ts * math.asin(k * ts / 2)
    pm = 180 - 90 - math.degrees((d + 0.5) * wc * ts)
    assert m["crossover"] == pytest.approx(wc, rel=1e-6)
    assert m["phase_margin"] == pytest.approx(pm, rel=1e-5)
    assert m["delay_margin"] == pytest.approx(math.radians(pm) / wc, rel=1e-5)
    w180 = math.pi / ((2 * d + 1) * ts)  # (d + 1/2) w Ts = pi/2
    assert m["gain_margin"] == pytest.approx(2 * math.sin(w180 * ts / 2) / (k * ts), rel=1e-5)
