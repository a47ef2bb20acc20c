"""PID tuner against published references."""

from __future__ import annotations

import control
import numpy as np
import pytest

from regctl.design.pid import PIDGains, tune_pid
from regctl.robustness import frequency_grid, loop_margins


def matlab_plant(w):
    # MATLAB "Control of Processes with Long Dead Time": 5.6/(40.2 s + 1) e^{-93.9 s}
    return 5.6 / (40.2j * w + 1) * np.exp(-93.9j * w)


W = frequency_grid(1e-5, 1.0, 6000)


def test_reproduces_pidtune_pi_of_the_long_dead_time_example():
    """MATLAB's pidtune PI for this plant, Kp = 0.0501, Ti = 47.3 s, has a 60 deg
    phase margin and a 2.79 gain margin; maximising k_i under those two
    targets (and nothing else) must find it again."""
    r = tune_pid(matlab_plant, W, dt=None, ms_max=3.0, pm_min=60.0, gm_min=2.788)
    assert r.feasible
    assert r.gains.kp == pytest.approx(0.0501, rel=0.01)
    assert r.gains.ti == pytest.approx(47.3, rel=0.01)


def test_result_is_on_the_constraint_boundary_and_maximal():
    r = tune_pid(matlab_plant, W, dt=None, ms_max=1.4, pm_min=45.0, gm_min=2.0)
    assert r.margins.ms == pytest.approx(1.4, rel=1e-3)
    # more integral action at the same kp violates the Ms target
    more = PIDGains(r.gains.kp, 1.02 * r.gains.ki, 0.0, None)
    assert loop_margins(more.response(W) * matlab_plant(W), W).ms > 1.4



def test_simc_is_matched_at_its_own_robustness():
    """SIMC (Skogestad 2003, tau_c = theta): at SIMC's own margins the tuner's
    integral gain is at least SIMC's."""
    k, T, theta = 5.6, 40.2, 93.9
    kc = T / (k * 2 * theta)
    ti = min(T, 4 * 2 * theta)
    simc = PIDGains(kc, kc / ti, 0.0, None)
    m = loop_margins(simc.response(W) * matlab_plant(W), W)
    r = tune_pid(matlab_plant, W, dt=None, ms_max=m.ms, pm_min=m.phase_margin,
                 gm_min=m.gain_margin)
    assert r.gains.ki >= 0.999 * simc.ki


def test_negative_plant_gain_gives_negative_gains():
    r = tune_pid(lambda w: -matlab_plant(w), W, dt=None, ms_max=1.4, pm_min=45.0)
    assert r.gains.kp < 0 and r.gains.ki < 0
    assert r.margins.ms == pytest.approx(1.4, rel=1e-3)


def test_discrete_tuning_is_stable_and_meets_targets():
    Ts = 1.0
    P = control.tf([0.1], [1, -0.9], Ts) * control.tf([1], [1, 0, 0, 0], Ts)
    w = np.linspace(1e-4, np.pi / Ts, 4000)

    def resp(x):
        return np.asarray(control.frequency_response(P, x).complex).ravel()

    r = tune_pid(resp, w, dt=Ts, ms_max=1.6, pm_min=45.0, gm_min=2.0)
    g = r.gains
    C = control.tf([g.kp + g.ki * Ts, -g.kp], [1, -1], Ts)
    cl = control.feedback(C * P, 1)
    assert np.all(np.abs(control.poles(cl)) < 1)
    assert all(met for met, _, _ in r.checks.values())


def test_infeasible_target_is_reported():
    r = tune_pid(matlab_plant, W, dt=None, ms_max=0.99, pm_min=45.0, gm_min=2.0)
    assert not r.feasible
    failing = [k for k, (met, _, _) in r.checks.items() if not met]
    assert failing


def test_a_bound_on_the_sensitivity_at_a_disturbance_line_is_kept():
    """Without the bound the tuner puts the sensitivity peak where it likes;
    a line there is amplified.  With ``lines`` |S| at the line stays within
    the bound, at the cost of integral gain."""
    free = tune_pid(matlab_plant, W, dt=None, ms_max=1.6, pm_min=45.0, gm_min=2.0)
    L = free.gains.response(W) * matlab_plant(W)
    w_line = W[np.argmax(np.abs(1 / (1 + L)))]  # the line on the sensitivity peak
    assert free.margins.ms > 1.5
    r = tune_pid(matlab_plant, W, dt=None, ms_max=1.6, pm_min=45.0, gm_min=2.0,
                 lines=(np.array([w_line]), 1.2))
    s_line = abs(1 / (1 + r.gains.response(np.array([w_line])) * matlab_plant(w_line)))[0]
    assert r.feasible and s_line <= 1.2 + 1e-9
    assert r.gains.ki < free.gains.ki


def test_lines_bound_the_custom_loop():
    """With a custom loop (a Smith predictor's), the bound on the lines
    applies to that loop, not to C P: here L = C P / 2, tuned so that its
    |S| at the line is within the bound while C P's is not."""
    free = tune_pid(matlab_plant, W, dt=None, ms_max=1.6, pm_min=45.0, gm_min=2.0)
    L = free.gains.response(W) * matlab_plant(W)
    w_line = np.array([W[np.argmax(np.abs(1 / (1 + L)))]])

    def half(wx):
        P = matlab_plant(wx)
        return lambda c: 0.5 * c * P

    r = tune_pid(matlab_plant, W, dt=None, ms_max=1.6, pm_min=45.0, gm_min=2.0,
                 loop=half, lines=(w_line, 1.2))
    c = r.gains.response(w_line)
    assert r.feasible
    assert abs(1 / (1 + 0.5 * c * matlab_plant(w_line)))[0] <= 1.2 + 1e-9
    assert abs(1 / (1 + c * matlab_plant(w_line)))[0] > 1.2
