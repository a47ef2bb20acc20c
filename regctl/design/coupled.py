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
* optionally (``line_preview``), the line speed as a *known* input: its
  mid-repeat deviation from the grid speed and the mean acceleration over
  each of the next ``preview_repeats`` repeats, entering through the
  linearisation's ``v_line`` and ``a_line`` inputs as a shift register that
  the controller writes at every repeat (the Kalman filter neither estimates
  nor measures it).  Speed and accelerations come from the drive's ramp
  generator (:attr:`regctl.controller.Observation.speed_reference`,
  ``speed_target`` and ``speed_rate``); without them the measured speed is
  used and taken to stay.  The LQR's gains on the shift register are then
  optimal preview gains, and the MPC predicts with it.  At each repeat the
  plant estimate is corrected for the speed the past repeat actually had (the
  mean and mean rate of the drive's reference over it, else of the measured
  speed) in place of the one the prediction assumed: a ramp asked for within
  a repeat is otherwise a speed step to the model (press8 ``speed-ramp``
  without the correction: 40.2 um mean peak; with it 33.5).
  Measured on press8's ``speed-ramp`` (mean peak over the colours, blades
  running): 39.3 um without, 33.5 um with the preview (the drive's ramp
  known), 35.3 um with the measured speed only.  A longer preview is worse
  (1: 35.6, 2: 33.4, 3: 35.6, 4: 39.1, 6: 39.4, 12: 41.9 um; 0.1 m/s grid):
  the LQR's quadratic cost then trades the start of the ramp, where a
  compensator's move first shifts its register the wrong way for ~3
  repeats, against the long run, and the peaks are at the start.  On press2
  the preview is neutral (26.2 -> 26.9 um) and the measured speed alone
  worse (31.0 um), so it is off by default (``designs/mpc_preview.toml``
  has it on).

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
#: ``line_preview``: pole radius of the speed deviation in the model (a
#: speed change lasts; < 1 for the LQR's Riccati equation; the controller
#: rewrites it at every repeat) and the repeats of acceleration previewed by
#: default (the best mean peak on press8's ramp, module docstring)
LINE_SPEED_POLE = 0.9995
PREVIEW_REPEATS = 2


def mimo_model(lp, plant: Plant, *, blade_model: bool = True,
               blade_damping: float = BLADE_DAMPING, command_hold: str = "ramp",
               line_preview: int = 0):
    """(A, Bu, Br, Ce, Ct, blocks, projection) of the design model at one speed.

    ``command_hold = "ramp"``: the commands ramp from knot to knot over each
    repeat, and ``Br`` is the effect of a unit ramp over the repeat (the
    plant's ``udot_k`` columns over its sample period); ``"step"``: held,
    ``Br`` None.

    ``blade_model=False`` leaves the doctor-blade harmonics out of the
    Kalman filter: no notch at the crank lines, so the blade's periodic error
    is left to the integrators, but none of the blade oscillators' noise
    sensitivity and margin cost either (a press whose blades are set well;
    the minimum-variance design, ``designs/lqr_mv.toml``).

    ``line_preview = n > 0``: the line speed's deviation and the next ``n``
    repeats' accelerations of the drive's ramp generator are known states
    (a shift register, written by the controller at every repeat) entering
    through ``v_line`` and ``a_line``: the LQR's gains on them are optimal
    preview gains, and the MPC predicts with them."""
    N = plant.n_units
    u = [f"u_{k}" for k in range(2, N + 1)]
    blade = [f"tau_blade_{k}" for k in range(1, N + 1)
             if blade_model and f"tau_blade_{k}" in lp.inputs]
    e = [f"e_{k}" for k in range(2, N + 1)]
    T = [f"T_{j}" for j in range(N + 1)]
    line = ["v_line", "a_line"] if line_preview else []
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
    if line_preview:
        # [dv, a_0 .. a_{n-1}]: dv (mid-repeat) and the rate over each coming
        # repeat; dv+ = rho_v dv + Ts (a_0 + a_1) / 2 (the mid-repeat speeds
        # of a piecewise-linear ramp), a_j+ = a_{j+1}, a_{n-1}+ = 0
        n_p = int(line_preview)
        Ad = np.zeros((n_p + 1, n_p + 1))
        Ad[0, 0] = LINE_SPEED_POLE
        Ad[0, 1:3] = Ts / 2 if n_p > 1 else Ts
        Ad[1:n_p, 2:] = np.eye(n_p - 1)
        Gd = np.zeros((A.shape[0], n_p + 1))
        Gd[:, :2] = Bl
        blocks.append(DisturbanceBlock("line_preview", Ad, Gd, np.zeros((n_p + 1, n_p + 1)),
                                       known=True))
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
        command_hold=hold,
        line_preview=int(opts.get("preview_repeats", PREVIEW_REPEATS))
        if opts.get("line_preview", False) else 0)
    d = design_lqg(A, Bu, Ce, Ct, blocks, _weights(opts, plant),
                   use_tensions=bool(opts.get("use_tensions", True)), Br=Br)
    N = plant.n_units
    T0 = np.array([lp.operating_point.outputs[f"T_{j}"] for j in range(N + 1)])
    entry = {
        "speed": lp.speed, "sample_time_s": lp.dt, "command_hold": hold,
        "A": d.A, "B": d.B, "Cm": d.Cm, "K": d.K, "P_kf": d.P_kf, "Rn": d.Rn,
        "est": d.est, "known": d.known,
        "dims": {"plant": d.n_plant, "u": d.n_u, "e": d.n_e, "T": d.n_T},
        # balanced coordinates: x_full ~= T xr, xr = Ti x_full (for speed switching)
        "reduction_T": Tr, "reduction_Ti": Tri,
        "blocks": list(d.blocks), "tension_operating_point_N": T0,
        "regulator_poles_max_abs": float(np.max(np.abs(d.closed_loop_poles))),
        **({"known_note": "the states at the indices 'known' are written by the controller "
                          "at every repeat, not estimated: the mid-repeat line speed less "
                          "'speed' [m/s], then the drive's mean acceleration over each of "
                          "the next repeats [m/s^2]"} if d.known.size else {}),
        "estimator_poles_max_abs": float(np.max(np.abs(d.estimator_poles))),
    }
    return d, entry


def design_from_entry(e: dict) -> LQGDesign:
    dims = e["dims"]
    if int(dims.get("m", 0)):
        from .engine import GainsFileError

        raise GainsFileError(
            "this gains file was designed with 'line_feedforward' (the line speed as a "
            "measured disturbance), which regctl no longer has: 'line_preview' replaces it "
            "(designs/mpc_preview.toml); re-run `regctl design`")
    return LQGDesign(np.asarray(e["A"], float), np.asarray(e["B"], float),
                     np.asarray(e["Cm"], float), np.asarray(e["K"], float), dims["plant"],
                     dims["u"], dims["e"], dims["T"], np.asarray(e["Rn"], float),
                     np.asarray(e["P_kf"], float), np.asarray(e["est"], int), tuple(e["blocks"]),
                     e.get("command_hold", "step") == "ramp",
                     np.asarray(e.get("known", []), int))


def _drive_speed(obs: Observation) -> float:
    """The line speed as the linearisation's ``v_line`` means it: the
    drive's reference (the measured web speed also wobbles with the blades'
    torque, which the blade model already explains), else the measured one."""
    ref = float(obs.speed_reference)
    return ref if math.isfinite(ref) else float(obs.line_speed)


def _dv_index(d: LQGDesign) -> int | None:
    """Index of the line-speed deviation state of a design (None: none)."""
    return int(d.known[0]) if d.known.size else None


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
        #: line_preview: (t, v) of the calls since the last repeat, and the
        #: speed the last prediction assumed over it
        self.v_repeat: list[tuple[float, float]] = []
        self.w_assumed: np.ndarray | None = None
        #: command ramp (command_hold = "ramp"): start [m], start time [s], length [s]
        self.ramp_from, self.ramp_t0, self.ramp_period = self.u.copy(), None, 1.0

    def _switch(self, speed: float) -> None:
        j = int(np.argmin(np.abs(self.speeds - speed)))
        if j != self.j:
            # carry the estimate over: the plant part through the full
            # coordinates of the two balanced realisations, the command,
            # integrator and disturbance states as they are.  With the line
            # speed as a known input (line_preview) the plant part holds the
            # steady response to the speed's deviation from the grid speed,
            # which differs between the two designs: that part is swapped for
            # the new design's, and the deviation re-referred to the new grid
            # speed.
            old, new = self.designs[self.j], self.designs[j]
            x = self.filter.x
            xp = x[:old.n_plant].copy()
            rest = x[old.n_plant:].copy()
            dv = None
            io, inew = _dv_index(old), _dv_index(new)
            if io is not None and inew is not None:
                dv = float(x[io])
                xp -= self._speed_response(old, dv)
            xp = self.proj[j][1] @ (self.proj[self.j][0] @ xp)
            if dv is not None:
                dv += float(self.speeds[self.j] - self.speeds[j])
                rest[inew - new.n_plant] = dv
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
        deviation ``dv``."""
        n = d.n_plant
        g = d.A[:n, _dv_index(d)]
        return np.linalg.solve(np.eye(n) - d.A[:n, :n], g * dv)

    def _on_switch(self) -> None:
        pass

    def _correct_past_speed(self) -> None:
        """Replace, in the predicted plant state, the speed the last
        prediction assumed over the past repeat by the one measured over it
        (its mean and mean rate): exact for the linear model, and it matters
        when a ramp is asked for within a repeat, which the preview could
        not know."""
        h = np.array(self.v_repeat)
        if self.w_assumed is None or len(h) < 2 or h[-1, 0] <= h[0, 0]:
            return
        d = self.designs[self.j]
        w_true = np.r_[h[:, 1].mean(), (h[-1, 1] - h[0, 1]) / (h[-1, 0] - h[0, 0])]
        n = d.n_plant
        self.filter.x[:n] += d.A[:n, d.known[:2]] @ (w_true - self.w_assumed)

    def _preview(self, obs: Observation, n: int) -> np.ndarray:
        """Known states of a ``line_preview`` design: [dv, a_0 .. a_{n-1}],
        the mid-repeat speed's deviation from the grid speed [m/s] and the
        mean rate over each of the next n repeats [m/s^2], from the measured
        speed and the drive's ramp generator (heading for
        ``speed_target`` at ``speed_rate``).  Without them (NaN) the speed is
        taken to stay."""
        v = _drive_speed(obs)
        period = self.plant.unit(1).circumference / max(float(obs.line_speed), 1e-3)
        tgt, rate = float(obs.speed_target), float(obs.speed_rate)
        s, tau = 0.0, 0.0
        if math.isfinite(tgt) and math.isfinite(rate) and rate > 0:
            s, tau = math.copysign(1.0, tgt - v), abs(tgt - v) / rate
        else:
            rate = 0.0
        j = np.arange(n)
        a = s * rate * np.clip((tau - j * period) / period, 0.0, 1.0)
        dv = v + s * rate * min(tau, 0.5 * period) - self.speeds[self.j]
        return np.r_[dv, a]

    def _new_target(self, period: float) -> np.ndarray:
        return self.target + self.filter.control()

    def step(self, obs: Observation) -> np.ndarray:
        dt = self.sample_time if self.t_call is None else max(obs.t - self.t_call, 1e-9)
        self.t_call = obs.t
        if self.designs[self.j].known.size:
            self.v_repeat.append((obs.t, _drive_speed(obs)))
        e = self.clock.feed(obs)
        if e is not None:
            if self.designs[self.j].known.size:
                self._correct_past_speed()
            self._switch(obs.line_speed)
            d = self.designs[self.j]
            T = obs.tensions - self.T0[self.j]
            y = np.r_[e, T[:d.n_T]] if d.n_T else e
            if d.known.size:
                self.filter.x[d.known] = self._preview(obs, d.known.size - 1)
                # what the coming prediction assumes of the speed [abs m/s, m/s^2]
                self.w_assumed = self.filter.x[d.known[:2]] + np.r_[self.speeds[self.j], 0.0]
                self.v_repeat = [(obs.t, _drive_speed(obs))]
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
