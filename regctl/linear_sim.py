"""Closed loop on the linear plant: the same controllers, the same contract.

:func:`run_linear` drives a per-repeat :class:`~regctl.linearize.LinearPlant`
with a :class:`~regctl.controller.Controller` exactly as the nonlinear
simulator does: the controller is called every ``sample_time`` seconds, marks
arrive once per repeat (with the sensor's noise and resolution), load cells
report the operating-point tension plus the linear deviation.  The command
held at each repeat is the plant input for that repeat (the per-repeat
discretisation holds inputs over a sample).

Scenario disturbances the linear plant can represent: the infeed tension
set-point (step, noise) through input ``T_infeed`` and the doctor-blade
torque through ``tau_blade_k`` (its Fourier model from the linearisation).
Speed ramps and splices change the operating point and are not linear
predictions; :func:`representable` says so.
"""

from __future__ import annotations

import numpy as np

from .controller import Observation
from .plant import Plant
from .scenarios import Scenario


def representable(scenario: Scenario) -> bool:
    """Can the linear plant at one speed predict this scenario?"""
    return scenario.ramp_to is None and scenario.splice_time is None


def run_linear(lp, plant: Plant, scenario: Scenario, controller=None, *, seed: int = 0,
               duration: float | None = None, warmup: float = 0.0) -> dict[str, np.ndarray]:
    """Simulate the linear closed loop; returns times and e_k, dl_k traces [m].

    ``warmup`` [s] runs the loop before the scenario's t = 0 and cuts it off,
    as :meth:`regctl.simulate.Simulator.run` does."""
    if warmup > 0:
        tr = run_linear(lp, plant, scenario.delayed(warmup), controller, seed=seed,
                        duration=None if duration is None else duration + warmup)
        keep = tr["t"] >= warmup - 1e-9
        return {"t": tr["t"][keep] - warmup, "e": tr["e"][:, keep], "dl": tr["dl"][:, keep]}
    N = plant.n_units
    T_end = scenario.duration if duration is None else duration
    Ts = lp.dt
    n = int(np.floor(T_end / Ts))
    rng = np.random.default_rng(seed)
    ins = [f"u_{k}" for k in range(2, N + 1)] + ["T_infeed"]
    blade = [f"tau_blade_{k}" for k in range(1, N + 1) if f"tau_blade_{k}" in lp.inputs]
    ins += blade
    outs = [f"e_{k}" for k in range(2, N + 1)] + [f"T_{j}" for j in range(N + 1)] + \
        [f"dl_{k}" for k in range(2, N + 1)]
    ss = lp.subsystem(ins, outs)
    A, B, C, D = (np.asarray(M) for M in (ss.A, ss.B, ss.C, ss.D))
    t = np.arange(n + 1) * Ts
    # disturbance inputs at the sample instants (held over the sample)
    tm = t[:-1] + 0.5 * Ts
    T0 = plant.line.infeed_tension
    dT = scenario.infeed_tension(plant, tm, rng) - T0
    if lp.blade is not None and blade:
        tau = lp.blade.torque(tm)[[int(b.rsplit("_", 1)[1]) - 1 for b in blade]]
    else:
        tau = np.zeros((len(blade), n))  # no periodic blade torque at this operating point
    T_op = np.array([lp.operating_point.outputs[f"T_{j}"] for j in range(N + 1)])
    m = N - 1
    x = np.zeros(A.shape[0])
    u = np.zeros(m)
    e_hist = np.zeros((m, n + 1))
    dl_hist = np.zeros((m, n + 1))
    if controller is not None:
        controller.reset(N, lp.speed)
    calls = max(1, int(round(Ts / controller.sample_time))) if controller is not None else 0
    sens = plant.sensor
    tc = 0.0
    for i in range(n):
        y = C @ x + D @ np.r_[u, dT[i], tau[:, i]] if len(blade) else \
            C @ x + D @ np.r_[u, dT[i]]
        e, T, dl = y[:m], y[m:m + N + 1], y[m + N + 1:]
        e_hist[:, i], dl_hist[:, i] = e, dl
        if controller is not None:
            meas = e + sens.mark_noise * rng.standard_normal(m)
            if sens.mark_resolution > 0:
                meas = np.round(meas / sens.mark_resolution) * sens.mark_resolution
            keep = rng.random(m) >= scenario.mark_dropout
            units = np.arange(2, N + 1)[keep]
            for c in range(calls):
                first = c == 0
                obs = Observation(
                    t=tc, mark_unit=units if first else np.zeros(0, int),
                    mark_time=np.full(len(units), tc) if first else np.zeros(0),
                    mark_error=meas[keep] if first else np.zeros(0),
                    tensions=T_op + T + sens.tension_noise * rng.standard_normal(N + 1),
                    line_speed=lp.speed)
                u = np.asarray(controller.step(obs), dtype=float)
                tc += Ts / calls
        w = np.r_[u, dT[i], tau[:, i]] if len(blade) else np.r_[u, dT[i]]
        x = A @ x + B @ w
    y = C @ x
    e_hist[:, n], dl_hist[:, n] = y[:m], y[m + N + 1:]
    return {"t": t, "e": e_hist, "dl": dl_hist}


def linear_metrics(trace: dict, k: int, onset: float) -> dict[str, float]:
    """Peak and RMS of colour k after ``onset`` from a :func:`run_linear` trace."""
    t = trace["t"]
    e = trace["e"][k - 2][t >= onset]
    return {"peak_error": float(np.max(np.abs(e))) if e.size else 0.0,
            "rms_error": float(np.sqrt(np.mean(e**2))) if e.size else 0.0}
