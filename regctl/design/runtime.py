"""Run-time controllers: what a drive or PLC would execute.

Every controller follows :class:`regctl.controller.Controller`: it is called
every ``sample_time`` seconds with the register marks that arrived since the
last call, the load-cell tensions and the line speed, and returns the
compensator position commands u_2..u_N [m].  Gains are scheduled over line
speed by linear interpolation between the design speeds (clamped at the
ends).  Commands are always finite, inside the stroke, and change by at most
the compensator rate limit times the time since the last change.
"""

from __future__ import annotations

import numpy as np

from ..controller import Observation


def interpolate_schedule(speeds: np.ndarray, values: np.ndarray, v: float) -> np.ndarray:
    """Linear interpolation of ``values`` (n_speeds, ...) at speed ``v`` (clamped)."""
    speeds = np.asarray(speeds, dtype=float)
    values = np.asarray(values)
    values = values if np.iscomplexobj(values) else values.astype(float)
    if len(speeds) == 1:
        return values[0]
    v = float(np.clip(v, speeds[0], speeds[-1]))
    i = int(np.clip(np.searchsorted(speeds, v) - 1, 0, len(speeds) - 2))
    f = (v - speeds[i]) / (speeds[i + 1] - speeds[i])
    return (1 - f) * values[i] + f * values[i + 1]


class Limiter:
    """Stroke and rate limits of the compensator commands."""

    def __init__(self, stroke: np.ndarray, rate: np.ndarray):
        self.stroke = np.asarray(stroke, dtype=float)
        self.rate = np.asarray(rate, dtype=float)

    def __call__(self, u_prev: np.ndarray, u_new: np.ndarray, dt: float) -> np.ndarray:
        u_new = np.where(np.isfinite(u_new), u_new, u_prev)  # never NaN to an actuator
        step = np.clip(u_new - u_prev, -self.rate * dt, self.rate * dt)
        return np.clip(u_prev + step, -self.stroke, self.stroke)


class ScheduledPID:
    """Per-unit discrete PI(D) in velocity form, one update per register mark.

    u_k += -[k_p (e - e_1) + k_i T e + k_d (e - 2 e_1 + e_2) / T], T the time
    since the previous mark of that colour (a dropped mark simply makes it
    longer).  The velocity form keeps the integral state in u itself, so
    clamping u at the stroke is the anti-windup and a change of gains between
    speeds is bumpless.

    Parameters
    ----------
    speeds : array (n_speeds,)
        Design speeds [m/s].
    kp, ki, kd : array (n_speeds, N - 1)
        Gains per speed and colour 2..N (signs included).
    stroke, rate : array (N - 1,)
        Compensator limits [m], [m/s].
    """

    def __init__(self, speeds, kp, ki, kd, stroke, rate, sample_time: float = 0.05):
        self.speeds = np.asarray(speeds, dtype=float)
        self.kp, self.ki, self.kd = (np.atleast_2d(np.asarray(a, dtype=float))
                                     for a in (kp, ki, kd))
        self.limit = Limiter(stroke, rate)
        self.sample_time = sample_time
        self.n = self.kp.shape[1] + 1

    def reset(self, n_units: int, speed: float) -> None:
        if n_units != self.n:
            raise ValueError(f"controller designed for {self.n} units, press has {n_units}")
        m = n_units - 1
        self.u = np.zeros(m)
        self.target = np.zeros(m)
        self.e1 = np.full(m, np.nan)
        self.e2 = np.full(m, np.nan)
        self.t_last = np.full(m, np.nan)
        self.t_call = None

    def step(self, obs: Observation) -> np.ndarray:
        kp = interpolate_schedule(self.speeds, self.kp, obs.line_speed)
        ki = interpolate_schedule(self.speeds, self.ki, obs.line_speed)
        kd = interpolate_schedule(self.speeds, self.kd, obs.line_speed)
        for unit, tm, e in zip(obs.mark_unit, obs.mark_time, obs.mark_error, strict=True):
            i = int(unit) - 2
            if not np.isfinite(e):
                continue
            if np.isnan(self.e1[i]):
                self.e1[i], self.t_last[i] = e, tm
                continue
            T = max(tm - self.t_last[i], 1e-6)
            d2 = 0.0 if np.isnan(self.e2[i]) else (e - 2 * self.e1[i] + self.e2[i]) / T
            du = -(kp[i] * (e - self.e1[i]) + ki[i] * T * e + kd[i] * d2)
            # anti-windup: the integral lives in the target, clamped at the stroke
            self.target[i] = float(np.clip(self.target[i] + du, -self.limit.stroke[i],
                                           self.limit.stroke[i]))
            self.e2[i], self.e1[i], self.t_last[i] = self.e1[i], e, tm
        dt = self.sample_time if self.t_call is None else max(obs.t - self.t_call, 1e-9)
        self.t_call = obs.t
        self.u = self.limit(self.u, self.target, dt)
        return self.u.copy()
