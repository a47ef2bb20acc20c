"""Closed loop on the linear plant: the same controllers, the same contract.

:func:`run_linear` drives per-repeat :class:`~regctl.linearize.LinearPlant`
models with a :class:`~regctl.controller.Controller` exactly as the
nonlinear simulator does: the controller is called every ``sample_time``
seconds, marks arrive once per repeat (with the sensor's noise and
resolution), load cells report the operating-point tension plus the linear
deviation.  The plant input over a repeat is the least-squares line through
the commands of its calls: mid-repeat value ``u_k`` and rate ``udot_k`` (the
per-repeat discretisation ramps u_k at udot_k over a sample), exact for a
command held over the repeat and for one ramped across it.

Scenario disturbances the linear plant represents: the infeed tension
set-point (step, noise) through input ``T_infeed``, the doctor-blade torque
through ``tau_blade_k`` (its Fourier model from the linearisation) and a
speed ramp through ``v_line``/``a_line``.  A ramp changes the operating
point, so the prediction is scheduled along it (linear parameter-varying):
each repeat is stepped with the plant linearised at the grid speed nearest
the ramp's speed over that repeat (grid step :data:`RAMP_SPEED_STEP`), with
``v_line`` its deviation from that speed and ``a_line`` the ramp's rate.  The
per-repeat plants of one press share their state coordinates (the delays are
whole repeats at every speed); at a switch of grid speed the state, a
deviation from the old operating point, is re-referred to the new one
through the plants' steady-state response to ``v_line``.  A splice enters
through ``compliance_j``, the relative change of span j's web compliance
1/E: ``1 / (1 - depth chi_j) - 1`` for the fraction chi_j of span j the new
web fills (:func:`regctl.model.splice_fill`, the simulator's own), averaged
over each repeat, the splice carried at the scenario's speed from its
arrival at nip 1.  The strain of a span at a held tension is linear in its
compliance, so the steady strain step is exact (in the modulus it would be
first order: press8's -10 % splice predicted ~9 % short).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .controller import Observation
from .model import crank_frequency
from .plant import Plant
from .scenarios import Scenario

#: Speed spacing of the linear plants a ramp's prediction is scheduled over
#: [m/s]: a repeat's duration then differs from its plant's sample by <= 4 %
#: on press8 (0.6-1.5 m/s).  Measured on press8's open-loop ramp: NRMSE per
#: colour within 0.003 of a 0.025 m/s grid's; 0.1 m/s moves the register at
#: 1.5 m/s by up to 0.3 um and the peaks by up to 9 %.
RAMP_SPEED_STEP = 0.05


@dataclass
class _Model:
    """One per-repeat plant in full (unreduced) coordinates."""

    lp: object
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    T_op: np.ndarray
    x_per_v: np.ndarray  #: steady state per m/s of v_line, (I - A)^-1 B_v


def step_models(lps, plant: Plant, ins, outs, *, full: bool) -> list[_Model]:
    """The plants a run steps on.  ``full``: kept in their full, shared
    coordinates, with their steady response to ``v_line`` for re-referring
    the state at a change of plant (a ramp, scheduled over several plants;
    also :mod:`regctl.design.ramp_plan`); else each is reduced to what
    ``ins`` reach and ``outs`` see."""
    out = []
    N = plant.n_units
    for lp in lps:
        ss = lp.subsystem(ins, outs, reduce=not full)
        A, B, C, D = (np.asarray(M) for M in (ss.A, ss.B, ss.C, ss.D))
        x_per_v = np.linalg.solve(np.eye(A.shape[0]) - A, B[:, ins.index("v_line")]) \
            if full else np.zeros(A.shape[0])
        T_op = np.array([lp.operating_point.outputs[f"T_{j}"] for j in range(N + 1)])
        out.append(_Model(lp, A, B, C, D, T_op, x_per_v))
    return out


def ramp_speed_grid(v_a: float, v_b: float) -> np.ndarray:
    """Speeds [m/s] of the plants a ramp between ``v_a`` and ``v_b`` is
    scheduled over (:data:`RAMP_SPEED_STEP` apart at most, ends included)."""
    lo, hi = sorted((v_a, v_b))
    return np.linspace(lo, hi, max(2, math.ceil((hi - lo) / RAMP_SPEED_STEP) + 1))


def rereferred(new: _Model, old: _Model, dv: float) -> np.ndarray:
    """Change of the state [full coordinates] when a run steps from plant
    ``old`` to plant ``new``, ``dv`` [m/s] = new speed - old speed: the
    deviation re-referred to the new operating point through the trapezoid
    of the two plants' steady responses to ``v_line``.  The state loses it
    and its register part is kept as an offset (the press keeps its phasing)."""
    return 0.5 * (new.x_per_v + old.x_per_v) * dv


def web_travel(plant: Plant, scenario: Scenario, tf: np.ndarray) -> np.ndarray:
    """Web length through nip 1 [m] from t = 0 at the instants ``tf`` (a
    fine grid from 0), the scenario's speed profile integrated by trapezoids."""
    v, _ = scenario.speed_profile(plant, tf)
    return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(tf))])


def repeat_instants(plant: Plant, scenario: Scenario, t_end: float, start: float = 0.0
                    ) -> np.ndarray:
    """Times [s] at which cylinder 1 starts a print repeat, from ``start``
    (a repeat starts there) to beyond ``t_end``, for the scenario's speed
    profile."""
    c = plant.unit(1).circumference
    v0 = scenario.initial_speed(plant)
    if scenario.ramp_to is None:
        n = int(np.floor((t_end - start) * v0 / c + 1e-9))
        return start + np.arange(n + 1) * (c / v0)
    tf = np.linspace(0.0, t_end + 2 * c / v0, int(np.ceil((t_end + 2 * c / v0) / 1e-3)) + 1)
    s = web_travel(plant, scenario, tf)
    s0 = np.interp(start, tf, s)
    n = int(np.floor((np.interp(t_end, tf, s) - s0) / c + 1e-9))
    return np.interp(s0 + np.arange(n + 1) * c, s, tf)


def run_linear(lp, plant: Plant, scenario: Scenario, controller=None, *, seed: int = 0,
               duration: float | None = None, warmup: float = 0.0) -> dict[str, np.ndarray]:
    """Simulate the linear closed loop; returns times and e_k, dl_k traces [m].

    ``lp`` is the per-repeat plant at the scenario's speed; a speed ramp is
    scheduled over plants linearised along it instead (see the module
    docstring).  ``warmup`` [s] runs the loop before the scenario's t = 0
    and cuts it off, as :meth:`regctl.simulate.Simulator.run` does."""
    if warmup > 0:
        tr = run_linear(lp, plant, scenario.delayed(warmup), controller, seed=seed,
                        duration=None if duration is None else duration + warmup)
        keep = tr["t"] >= warmup - 1e-9
        return {"t": tr["t"][keep] - warmup, "e": tr["e"][:, keep], "dl": tr["dl"][:, keep]}
    N = plant.n_units
    m = N - 1
    T_end = scenario.duration if duration is None else duration
    rng = np.random.default_rng(seed)
    blade = [f"tau_blade_{k}" for k in range(1, N + 1) if f"tau_blade_{k}" in lp.inputs]
    splice = [f"compliance_{j}" for j in range(N + 1)] \
        if scenario.splice_time is not None else []
    ins = [f"u_{k}" for k in range(2, N + 1)] + ["T_infeed", "v_line", "a_line"] + blade \
        + splice + [f"udot_{k}" for k in range(2, N + 1)]
    outs = [f"e_{k}" for k in range(2, N + 1)] + [f"T_{j}" for j in range(N + 1)] + \
        [f"dl_{k}" for k in range(2, N + 1)]
    if scenario.ramp_to is None:
        speeds = np.array([lp.speed])
    else:
        speeds = ramp_speed_grid(scenario.initial_speed(plant),
                                 scenario.ramp_to * plant.line.max_speed)
    if len(speeds) > 1:
        from .linearize import per_repeat_plant

        models = step_models([per_repeat_plant(plant, float(v)) for v in speeds], plant, ins,
                             outs, full=True)
    else:
        models = step_models([lp], plant, ins, outs, full=False)
    t = repeat_instants(plant, scenario, T_end)
    n = len(t) - 1
    dt = np.diff(t)
    v_ref, _ = scenario.speed_profile(plant, t)
    v_mid, _ = scenario.speed_profile(plant, t[:-1] + 0.5 * dt)
    a_rep = np.diff(v_ref) / dt  # the ramp's rate over each repeat
    c = plant.unit(1).circumference
    dist_mid = (np.arange(n) + 0.5) * c  # web length printed at mid-repeat [m]
    T0 = plant.line.infeed_tension
    dT = scenario.infeed_tension(plant, t[:-1] + 0.5 * dt, rng) - T0
    if splice:
        dC = _splice_compliance(plant, scenario, t)
        i_splice = ins.index(splice[0])
    jj = np.argmin(np.abs(speeds[None, :] - v_mid[:, None]), axis=1)
    x = np.zeros(models[0].A.shape[0])
    u = np.zeros(m)
    e_hist = np.zeros((m, n + 1))
    dl_hist = np.zeros((m, n + 1))
    if controller is not None:
        controller.reset(N, float(v_ref[0]))
    # crank angles less their phases: geared to the web printed (as the blade
    # torque below), 2 pi f_k / v rad per metre
    # (for engaged blades only, as the nonlinear simulator)
    crank_per_m = np.array([2 * np.pi * crank_frequency(plant, k, 1.0) for k in range(1, N + 1)
                            if plant.effect("doctor_blade").enabled])
    sens = plant.sensor
    j_prev = int(jj[0]) if n else 0
    w = np.zeros(len(ins))
    e_off = np.zeros(m)
    for i in range(n):
        j = int(jj[i])
        if j != j_prev:
            dx = rereferred(models[j], models[j_prev], speeds[j] - speeds[j_prev])
            e_off = e_off + models[j].C[:m] @ dx
            x = x - dx
            j_prev = j
        M = models[j]
        w[m] = dT[i]
        w[m + 1] = v_mid[i] - speeds[j]
        w[m + 2] = a_rep[i]
        if blade:
            # the crank is geared to the cylinders: its phase follows the web
            # length printed, at this plant's speed dist / speed seconds
            tm = dist_mid[i] / speeds[j]
            tau = M.lp.blade.torque(np.array([tm]))[:, 0] if M.lp.blade is not None \
                else np.zeros(N)
            w[m + 3:m + 3 + len(blade)] = tau[[int(b.rsplit("_", 1)[1]) - 1 for b in blade]]
        if splice:
            w[i_splice:i_splice + N + 1] = dC[:, i]
        w[:m] = u
        y = M.C @ x + M.D @ w
        e, T, dl = y[:m] + e_off, y[m:m + N + 1], y[m + N + 1:]
        e_hist[:, i], dl_hist[:, i] = e, dl
        if controller is not None:
            meas = e + sens.mark_noise * rng.standard_normal(m)
            if sens.mark_resolution > 0:
                meas = np.round(meas / sens.mark_resolution) * sens.mark_resolution
            keep = rng.random(m) >= scenario.mark_dropout
            units = np.arange(2, N + 1)[keep]
            calls = max(1, int(round(dt[i] / controller.sample_time)))
            cmds = np.zeros((calls, m))
            for cidx in range(calls):
                tc = t[i] + cidx * dt[i] / calls
                first = cidx == 0
                v_now = float(np.interp(tc, t, v_ref))
                ref, target, rate, start = scenario.speed_command(plant, tc)
                obs = Observation(
                    t=tc, mark_unit=units if first else np.zeros(0, int),
                    mark_time=np.full(len(units), tc) if first else np.zeros(0),
                    mark_error=meas[keep] if first else np.zeros(0),
                    tensions=M.T_op + T + sens.tension_noise * rng.standard_normal(N + 1),
                    line_speed=v_now, speed_reference=ref, speed_target=target,
                    speed_rate=rate, speed_ramp_start=start,
                    crank_angles=crank_per_m * (i + cidx / calls) * c)
                cmds[cidx] = controller.step(obs)
            # the commands, each held for a call, as the plant's input over the
            # repeat: their least-squares line (mid-repeat value u_k, rate
            # udot_k; a held command has rate 0, a ramped one its slope)
            u = cmds.mean(axis=0)
            s_c = (np.arange(calls) + 0.5) / calls - 0.5  # call centres, repeats
            urate = (s_c @ (cmds - u)) / (s_c @ s_c) / dt[i] if calls > 1 else np.zeros(m)
            w[-m:] = urate
        w[:m] = u
        x = M.A @ x + M.B @ w
    y = models[j_prev].C @ x
    e_hist[:, n], dl_hist[:, n] = y[:m] + e_off, y[m + N + 1:]
    return {"t": t, "e": e_hist, "dl": dl_hist}


def _splice_compliance(plant: Plant, scenario: Scenario, t: np.ndarray,
                       points: int = 17) -> np.ndarray:
    """Mean over each repeat [t_i, t_i+1] of the relative compliance change
    of spans 0..N, shape (N + 1, len(t) - 1): the splice's fill of each span
    on the web path from nip 1 carried at the scenario's speed, the splice
    at nip 1 at ``splice_time`` (the simulator's ``splice_at``)."""
    from .model import PressModel, splice_fill

    starts, lengths = PressModel(plant).span_path(numeric=True)
    s = (np.arange(points) + 0.5) / points
    tt = t[:-1, None] + s[None, :] * np.diff(t)[:, None]  # (repeats, points)
    tf = np.linspace(0.0, max(float(t[-1]), scenario.splice_time), 4001)
    travel = web_travel(plant, scenario, tf)
    pos = np.interp(tt, tf, travel) - np.interp(scenario.splice_time, tf, travel)
    d = scenario.splice_depth
    return np.array([(1.0 / (1.0 - d * f) - 1.0).mean(axis=1)
                     for f in splice_fill(pos, starts, lengths)])


def linear_metrics(trace: dict, k: int, onset: float) -> dict[str, float]:
    """Peak and RMS of colour k after ``onset`` from a :func:`run_linear` trace."""
    t = trace["t"]
    e = trace["e"][k - 2][t >= onset]
    return {"peak_error": float(np.max(np.abs(e))) if e.size else 0.0,
            "rms_error": float(np.sqrt(np.mean(e**2))) if e.size else 0.0}
