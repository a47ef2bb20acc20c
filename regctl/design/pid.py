"""PI(D) tuning for load-disturbance rejection under robustness constraints.

The tuner maximises the integral gain k_i (the load-disturbance rejection
measure of Åström and Hägglund's MIGO: for a step load the integrated error
is 1/k_i) subject to

* maximum sensitivity Ms <= ``ms_max``,
* phase margin >= ``pm_min`` and gain margin >= ``gm_min``,
* closed-loop stability,

evaluated on the plant's frequency response, which may contain exact
transport delays.  For each proportional gain on a grid the largest feasible
k_i is found by bisection; the best k_p is then refined by golden-section
search.  Derivative action, when asked for, is searched on a grid of
k_d = c k_p^2 / (4 k_i) ratios (c = 0 is PI).

The controller is discrete (velocity form, so anti-windup and bumpless gain
changes come for free):

    C(z) = k_p + k_i T_s z / (z - 1) + k_d (z - 1) / (T_s z),

or continuous ``k_p + k_i / s + k_d s`` when ``dt`` is None.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..robustness import Margins, loop_margins


@dataclass(frozen=True)
class PIDGains:
    """Gains of one PID loop (SI: m of compensator per m of register error)."""

    kp: float  #: m/m
    ki: float  #: m/(m s)
    kd: float  #: m s/m
    dt: float | None  #: sample period [s]; None = continuous

    def response(self, w: np.ndarray) -> np.ndarray:
        """C at z = e^{jw dt} (or s = jw)."""
        w = np.asarray(w, dtype=float)
        if self.dt is None:
            s = 1j * w
            return self.kp + self.ki / s + self.kd * s
        z = np.exp(1j * w * self.dt)
        return self.kp + self.ki * self.dt * z / (z - 1) + self.kd * (z - 1) / (self.dt * z)

    @property
    def ti(self) -> float:
        """Integral time k_p / k_i [s]."""
        return self.kp / self.ki if self.ki else math.inf


@dataclass(frozen=True)
class TuningResult:
    gains: PIDGains
    margins: Margins
    feasible: bool
    #: spec name -> (met, achieved, target)
    checks: dict


def nyquist_stable(L: np.ndarray, w: np.ndarray, *, integrators: int = 1,
                   open_loop_unstable: int = 0) -> bool:
    """Closed-loop stability of a continuous loop from its frequency response.

    For a loop with ``integrators`` poles at s = 0 and
    ``open_loop_unstable`` poles in the right half plane, the closed loop is
    stable iff the phase of 1 + L(jw) grows by pi (P + integrators / 2)
    from w = 0+ to w = inf (the contour indented to the right of s = 0).
    ``w`` must reach where |L| << 1.
    """
    ph = np.unwrap(np.angle(1.0 + np.asarray(L)))
    change = ph[-1] - ph[0]
    expected = math.pi * (open_loop_unstable + integrators / 2.0)
    return abs(change - expected) < 0.5


def tune_pid(
    plant_response: Callable[[np.ndarray], np.ndarray],
    w: np.ndarray,
    *,
    dt: float | None,
    ms_max: float = 1.6,
    pm_min: float = 45.0,
    gm_min: float = 2.0,
    derivative: bool = False,
    stable: Callable[[PIDGains], bool] | None = None,
    kp_max: float | None = None,
    loop: Callable[[np.ndarray], Callable[[np.ndarray], np.ndarray]] | None = None,
    lines: tuple[np.ndarray, float] | None = None,
) -> TuningResult:
    """Tune a PI(D) for maximum integral gain under robustness constraints.

    Parameters
    ----------
    plant_response : callable
        ``w -> P`` at the frequencies ``w`` (exact delays allowed); the sign
        of the plant's static gain is taken care of (gains carry the sign).
    w : array
        Frequency grid [rad/s]; for discrete loops up to pi/dt.
    dt : float or None
        Sample period of the controller [s] (None: continuous).
    ms_max, pm_min, gm_min : float
        Robustness targets (Ms, degrees, factor).
    derivative : bool
        Search derivative action too (else PI).
    stable : callable, optional
        Exact closed-loop stability test ``gains -> bool`` (e.g. from a
        state-space model); default: the Nyquist criterion for a stable
        plant (continuous) or |1 + L| winding (discrete).
    kp_max : float, optional
        Upper bound of the proportional-gain search.
    loop : callable, optional
        ``w -> (C(jw) -> L(jw))`` when the loop is not simply C P (a Smith
        predictor: the robustness targets and ``lines`` apply to the loop at
        the plant, stability to 1 + C P of the ``plant_response`` given);
        called once per frequency grid.
    lines : (array, float), optional
        Frequencies [rad/s] of known periodic disturbances and the largest
        |S| allowed at them (e.g. the doctor blade's lines: a loop whose
        sensitivity peak sits on them amplifies them).

    Returns
    -------
    TuningResult
        ``feasible`` is False when no gain meets the targets; ``checks`` then
        says which target failed and by how much (with ``lines``, also
        ``line_sensitivity``: the largest |S| on them against the bound).
    """
    P = np.asarray(plant_response(w), dtype=complex)
    # a low-frequency extension so that the Nyquist test starts where the
    # integral action dominates (|L| >> 1)
    w_low = np.geomspace(w[0] * 1e-9, w[0], 60, endpoint=False)
    P_low = np.asarray(plant_response(w_low), dtype=complex)
    w_all = np.concatenate([w_low, w])
    sign = 1.0 if np.real(P[0]) >= 0 else -1.0
    Pn = sign * P
    p0 = abs(P[0])
    if kp_max is None:
        kp_max = 2.0 / max(p0, 1e-12)

    w_lines = np.zeros(0) if lines is None else np.asarray(lines[0], dtype=float)
    s_lines = math.inf if lines is None else float(lines[1])
    if loop is None:
        def loop(wx: np.ndarray):
            Px = np.asarray(plant_response(wx), dtype=complex) if len(wx) \
                else np.zeros(0, complex)
            return lambda c: c * Px
    loop_w, loop_lines = loop(w), loop(w_lines)

    def lines_ok(g: PIDGains) -> bool:
        L = loop_lines(sign * g.response(w_lines))
        return bool(np.all(np.abs(1.0 / (1.0 + L)) <= s_lines))

    def loop_of(g: PIDGains) -> np.ndarray:
        return loop_w(sign * g.response(w))

    def ok(g: PIDGains) -> bool:
        L = loop_of(g)
        m = loop_margins(L, w)
        if m.ms > ms_max or m.phase_margin < pm_min or m.gain_margin < gm_min:
            return False
        if not lines_ok(g):
            return False
        if stable is not None:
            return stable(PIDGains(sign * g.kp, sign * g.ki, sign * g.kd, g.dt))
        L_all = np.concatenate([g.response(w_low) * sign * P_low, g.response(w) * Pn])
        if g.dt is None:
            return nyquist_stable(L_all, w_all)
        return _discrete_stable(L_all, w_all)

    def best_ki(kp: float, c: float) -> float:
        lo, hi = 0.0, None
        ki = max(kp, 1e-9) / max(1.0 / w[0], 1e-9) if kp > 0 else 1e-6 / max(p0, 1e-12)
        ki = max(ki, 1e-9)
        # bracket
        for _ in range(80):
            kd = c * kp * kp / (4 * ki) if ki > 0 else 0.0
            if ok(PIDGains(kp, ki, kd, dt)):
                lo = ki
                ki *= 2.0
            else:
                hi = ki
                break
        if hi is None:
            return lo
        if lo == 0.0:
            # shrink until feasible
            k = hi
            for _ in range(60):
                k /= 2.0
                kd = c * kp * kp / (4 * k)
                if ok(PIDGains(kp, k, kd, dt)):
                    lo = k
                    break
            else:
                return 0.0
            hi = 2 * lo
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            kd = c * kp * kp / (4 * mid)
            if ok(PIDGains(kp, mid, kd, dt)):
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-4 * hi:
                break
        return lo

    ratios = (0.0, 0.25, 0.5, 1.0) if derivative else (0.0,)
    best = (0.0, 0.0, 0.0)
    for c in ratios:
        grid = np.concatenate([[0.0], np.geomspace(kp_max * 1e-3, kp_max, 24)])
        kis = [best_ki(kp, c) for kp in grid]
        i = int(np.argmax(kis))
        # golden-section refinement around the best grid point
        a = grid[max(i - 1, 0)]
        b = grid[min(i + 1, len(grid) - 1)]
        g = (math.sqrt(5) - 1) / 2
        x1, x2 = b - g * (b - a), a + g * (b - a)
        f1, f2 = best_ki(x1, c), best_ki(x2, c)
        for _ in range(16):
            if f1 > f2:
                b, x2, f2 = x2, x1, f1
                x1 = b - g * (b - a)
                f1 = best_ki(x1, c)
            else:
                a, x1, f1 = x1, x2, f2
                x2 = a + g * (b - a)
                f2 = best_ki(x2, c)
        cands = [(kis[i], grid[i]), (f1, x1), (f2, x2)]
        ki_b, kp_b = max(cands)
        if ki_b > best[1]:
            best = (kp_b, ki_b, c * kp_b * kp_b / (4 * ki_b) if ki_b > 0 else 0.0)
    kp, ki, kd = best
    feasible = ki > 0
    if not feasible:
        # report how far the least-aggressive loop is from the targets
        kp, ki, kd = 0.0, 1e-6 / max(p0, 1e-12), 0.0
    gains = PIDGains(sign * kp, sign * ki, sign * kd, dt)
    m = loop_margins(loop_w(gains.response(w)), w)
    checks = m.meets(ms_max=ms_max, pm_min=pm_min, gm_min=gm_min)
    if len(w_lines):
        s_at = float(np.max(np.abs(1.0 / (1.0 + loop_lines(gains.response(w_lines))))))
        checks["line_sensitivity"] = (s_at <= s_lines * (1 + 1e-9), s_at, s_lines)
    return TuningResult(gains, m, feasible, checks)


def _discrete_stable(L: np.ndarray, w: np.ndarray) -> bool:
    # Discrete loop with one integrator at z = 1, stable plant: the closed
    # loop is stable iff the phase of 1 + L grows by pi/2 from w = 0+ to the
    # Nyquist frequency (half the unit circle, indented outside z = 1).
    ph = np.unwrap(np.angle(1.0 + L))
    return abs((ph[-1] - ph[0]) - math.pi / 2) < 0.5
