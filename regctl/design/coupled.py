"""Coupled-unit strategies on the MIMO plant: LQG and rate-constrained MPC.

Both use the same design model and Kalman filter (:mod:`regctl.design.lqg`):
the MIMO plant from every compensator, the infeed tension and the
doctor-blade torques to every registration error and load-cell tension,
sampled once per print repeat, augmented with

* an AR(1) model of the infeed tension (corner 0.2 Hz, 1 % RMS of the
  set-point: the ``tension-noise`` scenario's statistics);
* two harmonics per unit of the doctor-blade torque at the crank frequency
  (lightly damped oscillators, amplitudes from the linearisation's Fourier
  model of the blade torque).  In the repeat domain the crank turns
  n_dr / n_pr repeats per turn at every speed, so these models do not change
  with speed;
* optionally (``line_feedforward``), the line speed as a *measured*
  disturbance: its deviation from the grid speed and its rate (speed
  encoder, the rate fitted over the last 0.5 s), with dv+ = dv + Ts a (a
  ramp) and a+ = rho_a a (``line_rate_pole``), entering through the
  linearisation's ``v_line`` and ``a_line`` inputs.  The Kalman filter then
  knows what a speed change does to the tensions and registers instead of
  mistaking it for tension and blade disturbances, and the LQR (and the MPC's
  prediction) anticipates it.  Measured on press8's ``speed-ramp``: mean RMS
  register error 16.9 -> 12.2 um, peak 39.3 -> 40.7 um (the corners' wind-up
  jumps, which no causal loop removes).  On press2 it doubles the ramp's
  error (27.7 -> 55.5 um peak): the acceleration's duration is unknown to
  the filter, and a compensator's immediate, wrong-way effect makes a wrong
  guess costly.  So it is off by default (``designs/mpc_ff.toml`` has it on).

The commands ramp from knot to knot over each repeat (``command_hold =
"ramp"``, the default; ``"step"`` holds them).  A compensator step moves the
register at once and the move then washes out as the web crosses the span
(eq 1, 3), so a correction that must last, against the blade or a ramp, is a
staircase of steps, each with its own spike: between the marks the error
saw-toothed by up to 20 um peak to peak (press8, colour 8, 1.5 m/s).  A
ramped command makes the same correction at a steady rate.  The design
model is exact for it: the per-repeat plant's ``udot_k`` inputs
(:func:`regctl.linearize.with_command_rates`) give the effect of the ramp
over the repeat, and the margins are computed on the plant from the knots
(:func:`regctl.delays.knot_system`).  Measured on press8 (mean over colours
and 0.6/1.0/1.5 m/s of the peak): steady 9.2 -> 7.1 um, tension-step
14.7 -> 13.1 um, tension-noise 11.5 -> 9.2 um, speed-ramp 39.8 -> 39.3 um.

The LQR therefore anticipates the periodic blade disturbance and the
transported strain change that compensator k and the infeed cause at unit
k+1, which independent per-unit loops cannot.
"""

from __future__ import annotations

import math

import numpy as np

from ..controller import Observation
from ..plant import Plant
from .lqg import DisturbanceBlock, LQGDesign, LQGFilter, LQGWeights, design_lqg
from .reduce import balanced_truncation
from .runtime import Limiter

#: Hankel singular values kept, relative to the largest (step responses of
#: the reduced press8 plant within 1e-4 of the full one)
REDUCTION_RTOL = 1e-4

HARMONICS = 2
BLADE_DAMPING = 0.9995  #: per-sample pole radius of the blade oscillators
TENSION_CORNER_HZ = 0.2
#: Line-speed block (``line_feedforward``): pole radius of the speed
#: deviation (a speed change lasts), default pole radius of its rate per
#: repeat (``line_rate_pole``: 0.7, an acceleration expected to last ~3
#: repeats, the best peak on press8's ramp among 0.5-0.98), the rate's
#: random-walk RMS per repeat and the measurement noise of both.
LINE_SPEED_POLE = 0.9995
LINE_RATE_POLE = 0.7
LINE_RATE_STEP = 0.01  #: m/s^2 per repeat
LINE_MEAS_NOISE = (1e-4, 1e-3)  #: m/s, m/s^2
LINE_RATE_WINDOW = 0.5  #: s of line-speed samples the rate is fitted over


def mimo_model(lp, plant: Plant, *, blade_model: bool = True,
               blade_damping: float = BLADE_DAMPING, line_feedforward: bool = False,
               line_rate_pole: float = LINE_RATE_POLE, command_hold: str = "ramp"):
    """(A, Bu, Br, Ce, Ct, blocks, projection) of the design model at one speed.

    ``command_hold = "ramp"``: the commands ramp from knot to knot over each
    repeat, and ``Br`` is the effect of a unit ramp over the repeat (the
    plant's ``udot_k`` columns over its sample period); ``"step"``: held,
    ``Br`` None.

    ``blade_model=False`` leaves the doctor-blade harmonics out of the
    Kalman filter: no notch at the crank lines, so the blade's periodic error
    is left to the integrators, but none of the blade oscillators' noise
    sensitivity and margin cost either (a press whose blades are set well;
    the minimum-variance design, ``designs/lqr_mv.toml``)."""
    N = plant.n_units
    u = [f"u_{k}" for k in range(2, N + 1)]
    blade = [f"tau_blade_{k}" for k in range(1, N + 1)
             if blade_model and f"tau_blade_{k}" in lp.inputs]
    e = [f"e_{k}" for k in range(2, N + 1)]
    T = [f"T_{j}" for j in range(N + 1)]
    line = ["v_line", "a_line"] if line_feedforward else []
    ramp = command_hold == "ramp"
    udot = [f"udot_{k}" for k in range(2, N + 1)] if ramp else []
    ins = u + udot + ["T_infeed"] + blade + line
    ss = lp.subsystem(ins, e + T)
    A, B, C = (np.asarray(M) for M in (ss.A, ss.B, ss.C))
    m = len(u)
    # balanced reduction in comparable units (µm, N, N m, 1 cm/s, 1 cm/s^2,
    # 1 µm per repeat); margins are always checked against the full plant
    # (mimo_margins)
    in_scale = np.r_[[1e-6] * m, [1e-6 / lp.dt] * len(udot),
                     [0.01 * plant.line.infeed_tension], [1.0] * len(blade), [0.01] * len(line)]
    out_scale = np.r_[[1e6] * len(e), [1.0] * len(T)]
    red = balanced_truncation(A, B, C, in_scale=in_scale, out_scale=out_scale,
                              rtol=REDUCTION_RTOL)
    A, B, C = red.A, red.B, red.C
    projection = (red.T, red.Ti)
    nb = len(blade)
    Bu, Br, B = B[:, :m], (B[:, m:2 * m] / lp.dt if ramp else None), B[:, m + len(udot):]
    Bt, Bb, Bl = B[:, :1], B[:, 1:1 + nb], B[:, 1 + nb:]
    Ce, Ct = C[:len(e)], C[len(e):]
    Ts = lp.dt
    blocks = []
    a = math.exp(-2 * math.pi * TENSION_CORNER_HZ * Ts)
    sigma = 0.01 * plant.line.infeed_tension
    blocks.append(DisturbanceBlock("infeed_tension", np.array([[a]]), Bt,
                                   np.array([[(1 - a * a) * sigma**2]])))
    bd = lp.blade
    if bd is not None and len(blade):
        for i, name in enumerate(blade):
            k = int(name.rsplit("_", 1)[1])
            f = float(bd.frequency[k - 1])
            for h in range(1, HARMONICS + 1):
                th = 2 * math.pi * h * f * Ts
                rho = blade_damping
                Ad = rho * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
                amp = math.hypot(float(bd.cos[k - 1, h - 1]), float(bd.sin[k - 1, h - 1])) \
                    if bd.cos.shape[1] >= h else 0.0
                amp = max(amp, 1e-3)
                Gd = np.zeros((A.shape[0], 2))
                Gd[:, 0] = Bb[:, i]
                Qd = (1 - rho * rho) * amp**2 * np.eye(2)
                blocks.append(DisturbanceBlock(f"blade_{k}_h{h}", Ad, Gd, Qd))
    if line:
        # [dv, a]: dv+ = rho_v dv + Ts a, a+ = rho_a a + w
        Ad = np.array([[LINE_SPEED_POLE, Ts], [0.0, line_rate_pole]])
        Qd = np.diag([1e-10, LINE_RATE_STEP**2])
        blocks.append(DisturbanceBlock("line_speed", Ad, Bl, Qd,
                                       measured=np.array(LINE_MEAS_NOISE)))
    return A, Bu, Br, Ce, Ct, blocks, projection


def _weights(spec_opts: dict, plant: Plant) -> LQGWeights:
    return LQGWeights(q_error=spec_opts.get("q_error", 1.0),
                      q_integral=spec_opts.get("q_integral", 0.02),
                      r_input=spec_opts.get("r_input", 1e-4),
                      r_rate=spec_opts.get("r_rate", 0.3),
                      mark_noise=max(plant.sensor.mark_noise, 1e-7),
                      tension_noise=max(plant.sensor.tension_noise, 1e-3))


def design_entry(lp, plant: Plant, opts: dict) -> tuple[LQGDesign, dict]:
    hold = str(opts.get("command_hold", "ramp"))
    A, Bu, Br, Ce, Ct, blocks, (Tr, Tri) = mimo_model(
        lp, plant, blade_model=bool(opts.get("blade_model", True)),
        blade_damping=float(opts.get("blade_damping", BLADE_DAMPING)),
        line_feedforward=bool(opts.get("line_feedforward", False)),
        line_rate_pole=float(opts.get("line_rate_pole", LINE_RATE_POLE)), command_hold=hold)
    d = design_lqg(A, Bu, Ce, Ct, blocks, _weights(opts, plant),
                   use_tensions=bool(opts.get("use_tensions", True)), Br=Br)
    N = plant.n_units
    T0 = np.array([lp.operating_point.outputs[f"T_{j}"] for j in range(N + 1)])
    entry = {
        "speed": lp.speed, "sample_time_s": lp.dt, "command_hold": hold,
        "A": d.A, "B": d.B, "Cm": d.Cm, "K": d.K, "P_kf": d.P_kf, "Rn": d.Rn,
        "est": d.est,
        "dims": {"plant": d.n_plant, "u": d.n_u, "e": d.n_e, "T": d.n_T, "m": d.n_m},
        # balanced coordinates: x_full ~= T xr, xr = Ti x_full (for speed switching)
        "reduction_T": Tr, "reduction_Ti": Tri,
        "blocks": list(d.blocks), "tension_operating_point_N": T0,
        "regulator_poles_max_abs": float(np.max(np.abs(d.closed_loop_poles))),
        "estimator_poles_max_abs": float(np.max(np.abs(d.estimator_poles))),
    }
    return d, entry


def design_from_entry(e: dict) -> LQGDesign:
    dims = e["dims"]
    return LQGDesign(np.asarray(e["A"], float), np.asarray(e["B"], float),
                     np.asarray(e["Cm"], float), np.asarray(e["K"], float), dims["plant"],
                     dims["u"], dims["e"], dims["T"], np.asarray(e["Rn"], float),
                     np.asarray(e["P_kf"], float), np.asarray(e["est"], int), tuple(e["blocks"]),
                     int(dims.get("m", 0)), e.get("command_hold", "step") == "ramp")


class RepeatClock:
    """Calls ``update`` once per print repeat, when the marks of a repeat are in.

    Marks of all colours arrive within a fraction of a repeat of each other
    (the cylinders are phased together); an update happens at the first call
    at least 0.6 repeats after the previous one at which some new mark has
    arrived, with the latest mark of each colour (NaN where none came: a
    dropped mark).
    """

    def __init__(self, n_e: int, circumference: float):
        self.n_e = n_e
        self.c = circumference
        self.pending = np.full(n_e, np.nan)
        self.last = -np.inf

    def feed(self, obs: Observation) -> np.ndarray | None:
        for unit, e in zip(obs.mark_unit, obs.mark_error, strict=True):
            self.pending[int(unit) - 2] = e
        period = self.c / max(obs.line_speed, 1e-3)
        if np.isfinite(self.pending).any() and obs.t - self.last >= 0.6 * period:
            e = self.pending.copy()
            self.pending[:] = np.nan
            self.last = obs.t
            return e
        return None


class CoupledController:
    """LQG (or the MPC subclass) scheduled over speed: the design of the
    nearest grid speed (all have the same state, in the repeat domain)."""

    sample_time = 0.05

    def __init__(self, doc: dict, plant: Plant):
        self.entries = doc["schedule"]
        self.speeds = np.array([e["speed"] for e in self.entries])
        self.designs = [design_from_entry(e) for e in self.entries]
        self.proj = [(np.asarray(e["reduction_T"], float), np.asarray(e["reduction_Ti"], float))
                     for e in self.entries]
        self.T0 = [np.asarray(e["tension_operating_point_N"], float) for e in self.entries]
        stroke = np.array([plant.unit(k - 1).compensator_stroke
                           for k in range(2, plant.n_units + 1)])
        rate = np.array([plant.unit(k - 1).compensator_rate for k in range(2, plant.n_units + 1)])
        self.limit = Limiter(stroke, rate)
        self.plant = plant
        self.fallbacks = 0

    def reset(self, n_units: int, speed: float) -> None:
        self.j = int(np.argmin(np.abs(self.speeds - speed)))
        self.filter = LQGFilter(self.designs[self.j])
        self.clock = RepeatClock(n_units - 1, self.plant.unit(1).circumference)
        self.u = np.zeros(n_units - 1)
        self.target = np.zeros(n_units - 1)
        self.t_call = None
        #: command of the steady point the current design regulates about [m]
        self.u_off = np.zeros(n_units - 1)
        self.v_hist: list[tuple[float, float]] = []  #: (t, v) of the recent calls
        #: command ramp (command_hold = "ramp"): start [m], start time [s], length [s]
        self.ramp_from, self.ramp_t0, self.ramp_period = self.u.copy(), None, 1.0

    def _switch(self, speed: float) -> None:
        j = int(np.argmin(np.abs(self.speeds - speed)))
        if j != self.j:
            # carry the estimate over: the plant part through the full
            # coordinates of the two balanced realisations, the command,
            # integrator and disturbance states as they are.  With a
            # measured line speed the plant part holds the steady response
            # to the speed's deviation from the grid speed, which differs
            # between the two designs: that part is swapped for the new
            # design's, and the deviation re-referred to the new grid speed.
            old, new = self.designs[self.j], self.designs[j]
            x = self.filter.x
            xp = x[:old.n_plant].copy()
            rest = x[old.n_plant:].copy()
            dv = None
            if old.n_m and new.n_m:
                dv = float(x[-2])
                xp -= self._speed_response(old, dv)
            xp = self.proj[j][1] @ (self.proj[self.j][0] @ xp)
            if dv is not None:
                dv += float(self.speeds[self.j] - self.speeds[j])
                rest[-2] = dv
                xp += self._speed_response(new, dv)
            e_before = old.Cm[:old.n_e] @ x
            self.j = j
            self.filter = LQGFilter(new)
            self.filter.x = np.r_[xp, rest]
            # The designs' operating points are trims phased to zero register
            # at their own speeds; the press keeps the phasing it has.  So the
            # register part of the re-referred steady response is no register
            # change (the linear prediction of a ramp, regctl.linear_sim, keeps
            # it as an offset).  It is absorbed here into the steady point the
            # new design regulates about: the command and state shift by the
            # model's equilibrium (dx, du) whose register equals the jump, so
            # that the estimated register is continuous and the LQR regulates
            # the true one.
            jump = e_before - new.Cm[:new.n_e] @ self.filter.x
            if np.any(jump != 0.0):
                n, iu = new.n_plant, slice(new.n_plant, new.n_plant + new.n_u)
                X_u = np.linalg.solve(np.eye(n) - new.A[:n, :n], new.A[:n, iu])
                du = -np.linalg.solve(new.Cm[:new.n_e, :n] @ X_u, jump)
                self.filter.x[:n] -= X_u @ du
                self.filter.x[iu] -= du
                self.u_off = self.u_off + du
            self._on_switch()

    @staticmethod
    def _speed_response(d: LQGDesign, dv: float) -> np.ndarray:
        """Steady plant state of design ``d`` at a constant line-speed
        deviation ``dv`` (its ``line_speed`` block is the last, [dv, a])."""
        n = d.n_plant
        g = d.A[:n, d.A.shape[0] - 2]
        return np.linalg.solve(np.eye(n) - d.A[:n, :n], g * dv)

    def _on_switch(self) -> None:
        pass

    def _line_measurement(self, obs: Observation) -> np.ndarray:
        """[speed - grid speed, rate] [m/s, m/s^2] in the plant's convention
        (``v_line`` is the mid-sample value of a speed ramping at ``a_line``,
        :meth:`regctl.linearize.LinearPlant.speed_inputs`): the rate is the
        least-squares slope of the speed over the last
        :data:`LINE_RATE_WINDOW` seconds of controller calls, the speed is
        extrapolated by it to the middle of the coming repeat."""
        v = float(obs.line_speed)
        h = np.array(self.v_hist)
        a = np.nan
        if len(h) >= 3 and h[-1, 0] - h[0, 0] > 0:
            a = float(np.polyfit(h[:, 0] - h[-1, 0], h[:, 1], 1)[0])
        dt = float(self.entries[self.j]["sample_time_s"])
        dv = v - self.speeds[self.j] + (0.5 * dt * a if np.isfinite(a) else 0.0)
        return np.array([dv, a])

    def _new_target(self, period: float) -> np.ndarray:
        return self.target + self.filter.control()

    def step(self, obs: Observation) -> np.ndarray:
        dt = self.sample_time if self.t_call is None else max(obs.t - self.t_call, 1e-9)
        self.t_call = obs.t
        if self.designs[self.j].n_m:  # the line-speed rate is fitted over a window
            self.v_hist.append((obs.t, float(obs.line_speed)))
            while obs.t - self.v_hist[0][0] > LINE_RATE_WINDOW:
                self.v_hist.pop(0)
        e = self.clock.feed(obs)
        if e is not None:
            self._switch(obs.line_speed)
            d = self.designs[self.j]
            T = obs.tensions - self.T0[self.j]
            y = np.r_[e, T[:d.n_T]] if d.n_T else e
            if d.n_m:
                y = np.r_[y, self._line_measurement(obs)]
            self.filter.update(y)
            period = self.plant.unit(1).circumference / max(obs.line_speed, 1e-3)
            tgt = self._new_target(period)
            # the command a repeat from now: within stroke and reachable at the rate limit
            tgt = self.limit(self.target, tgt, period)
            self.filter.predict(tgt - self.u_off, e)
            # a ramp starts where the command is (the last one may have been
            # cut short by an early repeat) and reaches the new knot a
            # predicted repeat from now
            self.ramp_from, self.ramp_t0, self.ramp_period = self.u.copy(), obs.t, period
            self.target = tgt
        goal = self.target
        if self.designs[self.j].ramp and self.ramp_t0 is not None:
            # each command is held for one call: aim at the ramp's value in
            # the middle of that call
            s = min((obs.t - self.ramp_t0 + 0.5 * self.sample_time) / self.ramp_period, 1.0)
            goal = self.ramp_from + s * (self.target - self.ramp_from)
        self.u = self.limit(self.u, goal, dt)
        return self.u.copy()
