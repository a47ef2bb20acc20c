"""Margins of textbook loops: analytic values and python-control's."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from regctl.robustness import frequency_grid, loop_at_a_time, loop_margins, mimo_disk_margin


def fr(sys, w):
    return np.asarray(control.frequency_response(sys, w).complex).ravel()


def test_third_order_loop_analytic():
    # L = 4 / (s + 1)^3: phase -180 deg at w = sqrt(3), |L| = 1/2 -> GM = 2;
    # |L| = 1 at w = sqrt(4^(2/3) - 1)
    L = control.tf([4], [1, 3, 3, 1])
    w = frequency_grid(1e-3, 1e2, 20000)
    m = loop_margins(fr(L, w), w, refine=lambda x: complex(L(1j * x)))
    wc = math.sqrt(4 ** (2 / 3) - 1)
    pm = 180 - 3 * math.degrees(math.atan(wc))
    assert m.gain_margin == pytest.approx(2.0, rel=1e-6)
    assert m.phase_margin == pytest.approx(pm, abs=1e-6)
    assert m.crossover == pytest.approx(wc, rel=1e-9)
    assert m.delay_margin == pytest.approx(math.radians(pm) / wc, rel=1e-6)
    gm, pm_c, _, _, wc_c, _ = control.stability_margins(L)
    assert m.gain_margin == pytest.approx(gm, rel=1e-4)
    assert m.phase_margin == pytest.approx(pm_c, rel=1e-4)


@pytest.mark.parametrize("k,tau", [(0.5, 1.0), (1.0, 0.5), (2.0, 0.2)])
def test_integrator_with_exact_delay(k, tau):
    # L = k e^{-s tau} / s: w_c = k, PM = 90 deg - k tau (rad), delay margin
    # pi/(2k) - tau, GM = (pi / (2 tau)) / k
    w = frequency_grid(1e-3, 1e3, 40000)

    def L(x):
        return k * np.exp(-1j * x * tau) / (1j * x)

    m = loop_margins(L(w), w, refine=L)
    assert m.crossover == pytest.approx(k, rel=1e-9)
    assert m.phase_margin == pytest.approx(90 - math.degrees(k * tau), abs=1e-6)
    assert m.delay_margin == pytest.approx(math.pi / (2 * k) - tau, rel=1e-6)
    assert m.gain_margin == pytest.approx(math.pi / (2 * tau) / k, rel=1e-4)


def test_ms_mt_and_disk_margin_of_first_order_loop():
    # L = 1/s: S = s/(s+1), max|S| = 1, T = 1/(s+1), max|T| = 1; |S - T| peaks at 1
    # (w -> 0 and w -> inf), so alpha = 2: infinite disk gain margin, 90 deg.
    w = frequency_grid(1e-4, 1e4, 8000)
    m = loop_margins(1 / (1j * w), w)
    assert m.ms == pytest.approx(1.0, abs=1e-3)
    assert m.mt == pytest.approx(1.0, abs=1e-3)
    assert m.disk_margin == pytest.approx(2.0, rel=1e-3)
    assert m.disk_phase_margin == pytest.approx(90.0, abs=0.1)


def test_disk_margin_is_within_classical_margins():
    L = control.tf([4], [1, 3, 3, 1])
    w = frequency_grid(1e-3, 1e2, 20000)
    m = loop_margins(fr(L, w), w)
    assert m.disk_gain_margin <= m.gain_margin
    assert m.disk_phase_margin <= m.phase_margin + 1e-9
    # python-control's disk margin of the same loop (balanced)
    dm, dgm, dpm = control.disk_margins(L, w, skew=0.0)
    assert m.disk_margin == pytest.approx(float(np.min(dm)), rel=1e-3)


def test_discrete_loop_against_python_control():
    P = control.c2d(control.tf([1], [2, 1]), 0.1)
    C = control.tf([0.8, -0.6], [1, -1], 0.1)  # PI in velocity form
    L = C * P
    w = np.linspace(1e-3, math.pi / 0.1, 20000)
    resp = fr(L, w)
    m = loop_margins(resp, w)
    gm, pm, _, _, _, _ = control.stability_margins(L)
    assert m.gain_margin == pytest.approx(gm, rel=1e-3)
    assert m.phase_margin == pytest.approx(pm, rel=1e-3)


def test_loop_at_a_time_of_diagonal_loop_equals_siso():
    w = frequency_grid(1e-2, 1e2, 2000)
    l1 = 2 / (1j * w * (1j * w + 1))
    l2 = 0.5 / (1j * w)
    Lm = np.zeros((len(w), 2, 2), dtype=complex)
    Lm[:, 0, 0], Lm[:, 1, 1] = l1, l2
    a, b = loop_at_a_time(Lm)
    assert np.allclose(a, l1) and np.allclose(b, l2)
    alpha, alpha_sv = mimo_disk_margin(Lm)
    siso = min(loop_margins(l1, w).disk_margin, loop_margins(l2, w).disk_margin)
    assert alpha == pytest.approx(siso, rel=1e-3)
    assert alpha_sv <= alpha + 1e-9


def test_coupling_lowers_the_multiloop_disk_margin():
    w = frequency_grid(1e-2, 1e2, 1000)
    s = 1j * w
    Lm = np.zeros((len(w), 2, 2), dtype=complex)
    Lm[:, 0, 0] = Lm[:, 1, 1] = 1 / s
    alpha0, _ = mimo_disk_margin(Lm)
    Lm[:, 1, 0] = 3 / (s + 1)  # unit 1 upsets unit 2
    alpha1, _ = mimo_disk_margin(Lm)
    assert alpha1 < alpha0
