"""Decoupling filters from the upstream compensator (regctl.design.decouple).

Oracles by hand: FIR channels whose exact decoupler is known, and the
coupling energy of a two-loop chain counted sample by sample.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from regctl.controller import HoldController, Observation
from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.decouple import Decoupled, cross_energy, fit_fir
from regctl.design.engine import design
from regctl.design.gainsfile import check_gains
from regctl.design.spec import DesignFileError, load_design
from regctl.errors import GainsFileError, RegctlError
from regctl.plant import load_plant


def test_fit_recovers_an_exact_decoupler():
    n = 60
    g_own = np.zeros(n)
    g_own[1], g_own[2] = -0.7, -0.3  # a register moved by its own compensator, one-for-one
    h_true = np.array([-0.5, 0.2, 0.1])
    g_cross = -np.convolve(g_own, h_true)[:n]  # the channel the exact filter cancels
    h, left = fit_fir(g_own, g_cross, 3)
    assert h == pytest.approx(h_true, abs=1e-9)
    assert left < 1e-12


def test_fit_keeps_the_channel_without_lasting_effect():
    # a channel with no static gain gets a filter with none (sum h = 0)
    n = 80
    g_own = np.zeros(n)
    g_own[1] = -1.0
    g_cross = np.zeros(n)
    g_cross[1], g_cross[5] = -0.4, 0.4
    h, _ = fit_fir(g_own, g_cross, 3)  # 3 taps cannot reach the +0.4 at lag 4
    assert h.sum() == pytest.approx(0.0, abs=1e-12)


def test_cross_energy_by_hand():
    n, a = 30, 0.36
    G = np.zeros((n, 2, 2))
    G[1, 0, 0] = G[1, 1, 1] = -1.0  # each compensator moves its own colour a repeat later
    G[1, 1, 0] = a  # and compensator 2 moves colour 3 by a
    # independent loops: a unit step of compensator 2 leaves a on colour 3 from t = 1
    assert cross_energy(G, None) == pytest.approx((n - 1) * a**2)
    # the exact filter d_3 = a u_2 cancels it sample for sample
    assert cross_energy(G, np.array([[a]])) == pytest.approx(0.0, abs=1e-20)
    # a filter of twice the gain leaves the same energy of the opposite sign
    assert cross_energy(G, np.array([[2 * a]])) == pytest.approx((n - 1) * a**2)


def _obs(t: float, units) -> Observation:
    units = np.array(units, int)
    return Observation(t=t, mark_unit=units, mark_time=np.full(len(units), t),
                       mark_error=np.zeros(len(units)), tensions=np.zeros(4), line_speed=1.0)


class _Steps(HoldController):
    """Loop commands given by hand: compensator 2 steps to 1 at t >= 1."""

    def step(self, obs):
        return np.array([1.0 if obs.t >= 1 else 0.0, 0.0])


def test_filter_acts_at_the_next_colours_marks():
    doc = {"taps": 2, "schedule": [{"speed": 1.0, "fir": [[0.5, 0.25]]}]}
    c = Decoupled(_Steps(), doc)
    c.reset(3, 1.0)
    out = [c.step(_obs(0.0, [2, 3]))]
    out.append(c.step(_obs(1.0, [2])))  # colour 3's mark not yet in: d held at 0
    out.append(c.step(_obs(1.5, [3])))  # d = 0.5 u_2 = 0.5
    out.append(c.step(_obs(2.5, [2, 3])))  # d = 0.5 u_2 + 0.25 u_2[n - 1] = 0.75
    assert [o[1] for o in out] == [0.0, 0.0, 0.5, 0.75]
    assert [o[0] for o in out] == [0.0, 1.0, 1.0, 1.0]  # compensator 2 untouched


@pytest.fixture(scope="module")
def design_file(tmp_path_factory):
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "designs" / "pid_variance.toml").read_text()
    text = text.replace("speeds = [0.6, 0.9, 1.2, 1.5]", "speeds = [1.2]")
    f = tmp_path_factory.mktemp("d") / "pid_dec.toml"
    f.write_text(text + "decouple = true\ndecouple_taps = 4\n")
    return f


def test_gains_file_with_decoupling_is_checked(design_file):
    plant = load_plant("press8")
    doc = design(load_design(design_file), plant)
    e = doc["decoupling"]["schedule"][0]
    assert np.shape(e["fir"]) == (plant.n_units - 2, 4)
    assert e["cross_energy_ratio"] > 0
    check_gains(doc, plant, "g.json")
    bad = copy.deepcopy(doc)
    bad["decoupling"]["schedule"][0]["fir"] = [[0.1, 0.2]]
    with pytest.raises(GainsFileError, match=r"g\.json: key 'decoupling\.schedule\[0\]\.fir'"):
        check_gains(bad, plant, "g.json")


def test_decoupling_needs_an_upstream_compensator(design_file):
    with pytest.raises(RegctlError, match="no loop has a compensator upstream"):
        design(load_design(design_file), load_plant("press2"))


def test_taps_are_validated(design_file, tmp_path):
    bad = tmp_path / "d.toml"
    bad.write_text(design_file.read_text().replace("decouple_taps = 4", "decouple_taps = 12"))
    with pytest.raises(DesignFileError, match=r"d\.toml: key 'pid\.decouple_taps' = 12"):
        load_design(bad)
