"""Per-unit loops on the coupled press (regctl.design.decentral).

The oracle builds the coupled closed loop with python-control from the
linear plant's matrices and the gains numbers (tests/oracles.py): its poles
and the multivariable sensitivity S = (I + G C)^-1 on a grid four times
finer than the design's.
"""

from __future__ import annotations

from dataclasses import replace

import control
import numpy as np
import oracles
import pytest

from regctl.design import strategies  # noqa: F401 - registers the strategies
from regctl.design.decentral import coupled_check
from regctl.design.engine import design
from regctl.design.pid import PIDGains
from regctl.design.spec import load_design
from regctl.linearize import per_repeat_plant
from regctl.plant import load_plant

SPEED = 1.0


@pytest.fixture(scope="module")
def press8_pid():
    plant = load_plant("press8")
    spec = replace(load_design("designs/pid.toml"), speeds=(SPEED,))
    return plant, design(spec, plant), per_repeat_plant(plant, SPEED)


def _oracle(lp, entry, n_units, gain=1.0):
    """(peak sigma_max(S), spectral radius) of the coupled loop by python-control."""
    ks = list(range(2, n_units + 1))
    ts = entry["sample_time_s"]
    u, e = [f"u_{k}" for k in ks], [f"e_{k}" for k in ks]
    P = control.ss(*oracles.plant_matrices(lp, u, e), ts)
    Cs = [control.ss(oracles.pid_tf(gain * entry["loops"][str(k)]["kp"],
                                    gain * entry["loops"][str(k)]["ki"],
                                    gain * entry["loops"][str(k)]["kd"], ts)) for k in ks]
    K = Cs[0]
    for c in Cs[1:]:
        K = control.append(K, c)
    cl = control.feedback(P, K, sign=-1)
    rho = float(np.max(np.abs(np.linalg.eigvals(cl.A))))
    w = np.geomspace(1e-4 * np.pi / ts, np.pi / ts * (1 - 1e-9), 6000)
    z = np.exp(1j * w * ts)
    G = oracles.dense_response(*oracles.plant_matrices(lp, u, e), z)
    Cw = np.stack([oracles.pid_response(gain * entry["loops"][str(k)]["kp"],
                                        gain * entry["loops"][str(k)]["ki"],
                                        gain * entry["loops"][str(k)]["kd"], ts, w)
                   for k in ks], axis=1)
    S = np.linalg.inv(np.eye(len(ks))[None] + G * Cw[:, None, :])
    return float(np.linalg.svd(S, compute_uv=False)[:, 0].max()), rho


def test_delivered_pid_gains_meet_ms_on_the_coupled_press8(press8_pid):
    plant, doc, lp = press8_pid
    entry = doc["schedule"][0]
    m = entry["margins"]
    ms, rho = _oracle(lp, entry, plant.n_units)
    assert rho < 1.0
    assert ms <= 1.6 * 1.002, ms  # designs/pid.toml: ms_max = 1.6
    assert ms == pytest.approx(m["coupled_ms"], rel=2e-3)
    assert m["coupled_spectral_radius"] == pytest.approx(rho, abs=1e-9)
    assert doc["spec_met"], doc["unmet"]
    # the loops as tuned one by one amplify down the line: sigma_max(S) >> Ms
    alpha = m["coupling_detune"]
    assert 0.0 < alpha < 1.0
    ms_tuned, _ = _oracle(lp, entry, plant.n_units, gain=1.0 / alpha)
    assert ms_tuned > 5.0, ms_tuned
    assert m["coupled_ms_tuned"] == pytest.approx(ms_tuned, rel=0.05)
    # every per-loop margin stated is that of the delivered gains
    for k in range(2, plant.n_units + 1):
        g = entry["loops"][str(k)]
        w = oracles.grid(entry["sample_time_s"])
        L = oracles.pid_response(g["kp"], g["ki"], g["kd"], entry["sample_time_s"], w) \
            * oracles.siso_plant(lp, k, w)
        ind = oracles.margins(L, w)
        assert g["margins"]["ms"] == pytest.approx(ind["ms"], rel=5e-3)


def test_coupled_check_of_one_loop_is_the_loops_own():
    plant = load_plant("press2")
    lp = per_repeat_plant(plant, 1.0)
    g = PIDGains(kp=-0.5, ki=-0.4, kd=0.0, dt=lp.dt)
    c = coupled_check(lp, [g])
    w = oracles.grid(lp.dt)
    L = oracles.pid_response(-0.5, -0.4, 0.0, lp.dt, w) * oracles.siso_plant(lp, 2, w)
    assert c.ms == pytest.approx(oracles.margins(L, w)["ms"], rel=5e-3)
    assert c.stable
