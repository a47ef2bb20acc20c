"""Robustness margins of feedback loops from frequency responses.

Everything here works on the loop transfer L(jw) evaluated on a frequency
grid, so loops with *exact* transport delays e^{-jw tau} (which python-control
cannot represent) are handled without Pade approximation.  For a discrete
loop, evaluate L at z = e^{jwTs} and pass w up to the Nyquist frequency.

Definitions (negative feedback, S = 1/(1+L), T = L/(1+L)):

* gain margin: 1/|L| where the phase of L crosses -180 deg (smallest
  factor, above or below 1, that destabilises);
* phase margin: 180 deg + arg L at the gain crossovers |L| = 1 (smallest);
* delay margin: min over gain crossovers of PM / w_c [s];
* Ms = max |S|, Mt = max |T|;
* disk margin (balanced, skew 0; Seiler, Packard, Gahinet 2020):
  alpha = 1 / max |S - T| * 2, tolerating simultaneous gain variation in
  [(2 - alpha)/(2 + alpha), (2 + alpha)/(2 - alpha)] and phase
  +- 2 atan(alpha / 2).

Multivariable loops: loop-at-a-time margins break one loop with the others
closed; the multi-loop disk margin uses the structured-singular-value upper
bound of S - I/2 with optimised diagonal scaling.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import minimize


@dataclass(frozen=True)
class Margins:
    """Robustness margins of one loop.

    Attributes
    ----------
    gain_margin : float
        Factor (>1) by which the loop gain can grow before instability
        (``inf`` if the phase never crosses -180 deg).
    gain_margin_low : float
        Factor (<1) by which it can shrink (0 if none).
    phase_margin : float
        [deg] (``inf`` without gain crossover).
    delay_margin : float
        Extra delay the loop tolerates [s].
    ms, mt : float
        Peak sensitivity and complementary sensitivity.
    disk_margin : float
        Balanced disk margin alpha.
    disk_gain_margin : float
        Gain factor (2 + alpha)/(2 - alpha) guaranteed by the disk margin.
    disk_phase_margin : float
        [deg] 2 atan(alpha / 2).
    crossover : float
        Gain crossover frequency [rad/s] (the one setting the phase margin).
    """

    gain_margin: float
    gain_margin_low: float
    phase_margin: float
    delay_margin: float
    ms: float
    mt: float
    disk_margin: float
    disk_gain_margin: float
    disk_phase_margin: float
    crossover: float

    def to_dict(self) -> dict[str, float]:
        """Plain dict (``inf`` kept as a float) for JSON and tables."""
        return {k: float(v) for k, v in asdict(self).items()}

    def meets(self, *, ms_max: float | None = None, pm_min: float | None = None,
              gm_min: float | None = None, dm_min: float | None = None,
              disk_min: float | None = None) -> dict[str, tuple[bool, float, float]]:
        """Check targets: name -> (met, achieved, target)."""
        out: dict[str, tuple[bool, float, float]] = {}
        if ms_max is not None:
            out["ms"] = (self.ms <= ms_max, self.ms, ms_max)
        if pm_min is not None:
            out["phase_margin"] = (self.phase_margin >= pm_min, self.phase_margin, pm_min)
        if gm_min is not None:
            out["gain_margin"] = (self.gain_margin >= gm_min, self.gain_margin, gm_min)
        if dm_min is not None:
            out["delay_margin"] = (self.delay_margin >= dm_min, self.delay_margin, dm_min)
        if disk_min is not None:
            out["disk_margin"] = (self.disk_margin >= disk_min, self.disk_margin, disk_min)
        return out


def frequency_grid(w_min: float, w_max: float, n: int = 4000) -> np.ndarray:
    """Logarithmic grid [rad/s]."""
    if not 0 < w_min < w_max:
        raise ValueError(f"frequency grid needs 0 < w_min < w_max, got {w_min}, {w_max}")
    return np.logspace(math.log10(w_min), math.log10(w_max), n)


def _crossings(y: np.ndarray) -> np.ndarray:
    """Indices i with a sign change between y[i] and y[i+1]."""
    s = np.sign(y)
    return np.flatnonzero(s[:-1] * s[1:] < 0)


def loop_margins(L: np.ndarray, w: np.ndarray, *, refine: Callable[[float], complex] | None = None
                 ) -> Margins:
    """Margins of a SISO loop from its frequency response.

    Parameters
    ----------
    L : array of complex
        Loop transfer at the frequencies ``w``.
    w : array
        Increasing frequencies [rad/s] (for a discrete loop up to pi/Ts).
    refine : callable, optional
        ``w -> L(jw)``; when given, crossover frequencies are refined by
        bisection instead of linear interpolation.

    Returns
    -------
    Margins
    """
    L = np.asarray(L, dtype=complex)
    w = np.asarray(w, dtype=float)
    if L.shape != w.shape:
        raise ValueError(f"L and w must have the same shape, got {L.shape} and {w.shape}")
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L))

    def bisect(f, a, b, fa):
        for _ in range(60):
            m = 0.5 * (a + b)
            fm = f(m)
            if np.sign(fm) == np.sign(fa):
                a, fa = m, fm
            else:
                b = m
        return 0.5 * (a + b)

    # gain crossovers |L| = 1
    pm, dm, wc_best = math.inf, math.inf, math.nan
    for i in _crossings(mag - 1.0):
        if refine is not None:
            wc = bisect(lambda x: abs(refine(x)) - 1.0, w[i], w[i + 1], mag[i] - 1.0)
            ph = phase[i] + np.angle(refine(wc) / L[i])
        else:
            f = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
            wc = w[i] + f * (w[i + 1] - w[i])
            ph = phase[i] + f * (phase[i + 1] - phase[i])
        # phase lag that would put L on -1 (mod 360 deg); the phase margin is
        # the smallest phase change either way, the delay margin the lag /
        # crossover (a delay only adds lag)
        lag = (ph + math.pi) % (2 * math.pi)
        pm_i = math.degrees(min(lag, 2 * math.pi - lag))
        dm_i = lag / wc
        if pm_i < pm:
            pm, wc_best = pm_i, wc
        dm = min(dm, dm_i)
    # phase crossovers arg L = -180 (mod 360)
    gm_hi, gm_lo = math.inf, 0.0
    for i in _phase_cross(phase):
        f = _frac_phase(phase, i)
        m = mag[i] + f * (mag[i + 1] - mag[i])
        if refine is not None:
            wx = w[i] + f * (w[i + 1] - w[i])
            m = abs(refine(wx))
        if m < 1:
            gm_hi = min(gm_hi, 1.0 / m)
        elif m > 1:
            gm_lo = max(gm_lo, 1.0 / m)
    S = 1.0 / (1.0 + L)
    T = L * S
    ms = _peak(np.abs(S), w)
    mt = _peak(np.abs(T), w)
    peak = _peak(np.abs(S - T), w)
    alpha = 2.0 / peak if peak > 0 else math.inf
    return Margins(
        gain_margin=gm_hi, gain_margin_low=gm_lo, phase_margin=pm, delay_margin=dm,
        ms=ms, mt=mt, disk_margin=alpha,
        disk_gain_margin=(2 + alpha) / (2 - alpha) if alpha < 2 else math.inf,
        disk_phase_margin=math.degrees(2 * math.atan(alpha / 2)),
        crossover=wc_best,
    )


def _peak(y: np.ndarray, w: np.ndarray) -> float:
    """Largest value of a smooth magnitude sampled at ``w``: the grid's
    largest, refined by the parabola in log w through it and its two
    neighbours.  The grid's largest alone falls short of a peak between grid
    points (on the 700-point grid of the per-repeat designs the PID's Ms came
    out at 1.99999 where python-control's interpolation and a 200000-point
    grid give 2.00034, above the 2.0 target: issue 20).  Only a peak the
    grid resolves (both neighbours within 1 % of it) is refined: next to a
    feature narrower than the grid spacing (the coupled designs' blade
    notches) the parabola overshot, Ms 1.393 against the true 1.382."""
    i = int(np.argmax(y))
    top = float(y[i])
    if i == 0 or i == len(y) - 1 or not np.all(w[i - 1:i + 2] > 0):
        return top
    x = np.log(w[i - 1:i + 2])
    y3 = y[i - 1:i + 2]
    if min(y3[0], y3[2]) < 0.99 * top:
        return top
    # the parabola through the three points: its curvature and vertex
    d1 = (y3[1] - y3[0]) / (x[1] - x[0])
    d2 = (y3[2] - y3[1]) / (x[2] - x[1])
    a = (d2 - d1) / (x[2] - x[0])
    if not a < 0:
        return top
    xv = 0.5 * (x[0] + x[1]) - d1 / (2 * a)
    xv = min(max(xv, x[0]), x[2])
    vertex = float(y3[1] + d1 * (xv - x[1]) + a * (xv - x[0]) * (xv - x[1]))
    return max(top, vertex)


def _phase_cross(phase: np.ndarray) -> np.ndarray:
    """Indices where the unwrapped phase crosses -180 deg + k 360 deg."""
    k = np.floor((phase + math.pi) / (2 * math.pi))
    return np.flatnonzero(np.diff(k) != 0)


def _frac_phase(phase: np.ndarray, i: int) -> float:
    lo, hi = phase[i], phase[i + 1]
    k = math.floor((max(lo, hi) + math.pi) / (2 * math.pi))
    target = -math.pi + 2 * math.pi * k
    if hi == lo:
        return 0.0
    return float(np.clip((target - lo) / (hi - lo), 0.0, 1.0))


def loop_at_a_time(Lmimo: np.ndarray) -> list[np.ndarray]:
    """Loop-at-a-time loop transfers of a square MIMO loop L (n_w, n, n).

    Breaking loop i with the others closed: L_i = -1 + 1 / [(I + L)^{-1}]_ii,
    i.e. 1 + L_i = 1 / S_ii (S the output sensitivity).
    """
    Lmimo = np.asarray(Lmimo, dtype=complex)
    n = Lmimo.shape[1]
    S = np.linalg.inv(np.eye(n)[None] + Lmimo)
    return [1.0 / S[:, i, i] - 1.0 for i in range(n)]


def mimo_disk_margin(Lmimo: np.ndarray) -> tuple[float, float]:
    """Multi-loop balanced disk margin of a square loop L (n_w, n, n).

    Returns
    -------
    (alpha_lower, alpha_sv) : tuple of float
        ``alpha_lower`` from the D-scaled upper bound of mu(S - I/2)
        (tight for diagonal complex perturbations), and the cruder
        ``alpha_sv`` = 1 / max sigma_max(S - I/2).
    """
    Lmimo = np.asarray(Lmimo, dtype=complex)
    n = Lmimo.shape[1]
    I = np.eye(n)
    M = np.linalg.inv(I[None] + Lmimo) - 0.5 * I[None]
    sv = np.linalg.svd(M, compute_uv=False)[:, 0]
    alpha_sv = 1.0 / float(np.max(sv))
    # Perron scaling (Safonov): D from the Perron vectors of |M|, cheap and
    # close to optimal; Nelder-Mead refines it at the worst frequencies.
    perron = np.empty(len(M))
    for i, Mw in enumerate(M):
        perron[i] = _perron_bound(Mw)
    worst = np.argsort(perron)[-5:]
    refined = []
    for Mw in M[worst]:
        def scaled(logd, Mw=Mw):
            d = np.exp(np.concatenate([[0.0], logd]))
            return np.linalg.svd(d[:, None] * Mw / d[None, :], compute_uv=False)[0]
        if n == 1:
            val = abs(Mw[0, 0])
        else:
            r = minimize(scaled, np.zeros(n - 1), method="Nelder-Mead",
                         options={"xatol": 1e-4, "fatol": 1e-8, "maxiter": 400})
            val = float(min(r.fun, scaled(np.zeros(n - 1))))
        refined.append(min(val, _perron_bound(Mw)))
    mu_ub = max(float(np.max(np.delete(perron, worst))) if len(M) > len(worst) else 0.0,
                max(refined))
    return 1.0 / mu_ub, alpha_sv


def _perron_bound(Mw: np.ndarray) -> float:
    """sigma_max(D M D^-1) with D from the Perron vectors of |M|."""
    Ma = np.abs(Mw) + 1e-300
    lam, V = np.linalg.eig(Ma)
    lamT, W = np.linalg.eig(Ma.T)
    v = np.abs(V[:, np.argmax(lam.real)])
    wv = np.abs(W[:, np.argmax(lamT.real)])
    d = np.sqrt((wv + 1e-300) / (v + 1e-300))
    return float(np.linalg.svd(d[:, None] * Mw / d[None, :], compute_uv=False)[0])
