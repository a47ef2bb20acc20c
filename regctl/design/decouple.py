"""Decoupling of each per-unit loop from the compensator upstream of it.

Compensator k moves register k and, through span k's strain, register k+1
(``regctl interaction``: 36 % of its own effect on press8, none of it
lasting).  A per-unit loop k+1 sees that as a disturbance and corrects it a
mark late.  The linear plant knows the channel, so ``decouple = true`` (in
``[pid]``, ``[smith]`` or ``[pid_resonant]``) adds to loop k+1's command a
short FIR filter of compensator k's command,

    d_{k+1}[n] = sum_{i=0}^{L-1} h_i u_k[n - i]     (per repeat, L taps)

chosen at every grid speed so that the register of colour k+1 does not see
compensator k: least squares over the first :data:`HORIZON` repeats of the
per-repeat plant's impulse responses, min || g_{k+1,k+1} * h + g_{k+1,k} ||.
u_k is compensator k's whole command (its loop's and its own decoupling's),
so the chain cancels along the web.  The residual of the fit (the fraction
of the coupling's energy left) is in the gains file.  The filter acts once
per mark of colour k+1 (the repeat it was designed on) and is scheduled over
the measured line speed.
"""

from __future__ import annotations

import numpy as np

from ..controller import Observation
from .runtime import interpolate_schedule

#: Repeats of the impulse responses the filter is fitted on
HORIZON = 80


def impulse(lp, inp: str, out: str, n: int = HORIZON) -> np.ndarray:
    """Impulse response (n + 1 samples) of the per-repeat plant from input
    ``inp`` to output ``out`` (one repeat's command of unit size)."""
    A, B, C, D = lp.A, lp.B, lp.C, lp.D
    i, o = lp.inputs.index(inp), lp.outputs.index(out)
    x = B[:, i].copy()
    g = [D[o, i]]
    for _ in range(n):
        g.append(C[o] @ x)
        x = A @ x
    return np.array(g)


def fit_fir(g_own: np.ndarray, g_cross: np.ndarray, taps: int) -> tuple[np.ndarray, float]:
    """Taps h minimising || g_own * h + g_cross || over the samples given;
    returns (h, residual energy / energy of g_cross)."""
    n = len(g_cross)
    M = np.zeros((n, taps))
    for i in range(taps):
        M[i:, i] = g_own[:n - i]
    # the channel leaves no lasting register (its static gain is nil), so
    # neither may the filter: sum(h) g_own's static gain = -g_cross's, as an
    # equality (KKT system), else the fit trades a lasting offset for the
    # transient and the loops must remove it
    a = np.full(taps, g_own.sum())
    K = np.block([[M.T @ M, a[:, None]], [a[None, :], np.zeros((1, 1))]])
    rhs = np.r_[-M.T @ g_cross, -g_cross.sum()]
    h = np.linalg.lstsq(K, rhs, rcond=None)[0][:taps]
    r = M @ h + g_cross
    return h, float(r @ r / max(g_cross @ g_cross, 1e-300))


def cross_energy(G: np.ndarray, fir: np.ndarray | None) -> float:
    """Energy of every colour's register response to a unit step of every
    other compensator (its own colour excluded), through the chain of
    decoupling filters ``fir`` (N - 2, taps; None: independent loops), from
    the impulse responses ``G`` (n, N - 1, N - 1) [t, colour, compensator]."""
    n, m, _ = G.shape
    total = 0.0
    for j in range(m):
        U = np.zeros((n, m))
        U[:, j] = 1.0
        if fir is not None:
            L = fir.shape[1]
            for t in range(n):
                for i in range(j + 1, m):
                    past = U[max(0, t - L + 1):t + 1, i - 1][::-1]
                    U[t, i] = fir[i - 1, :len(past)] @ past
        E = np.einsum("sij,tsj->ti", G, np.stack([np.r_[np.zeros((s, m)), U[:n - s]]
                                                   for s in range(n)], axis=1))
        E[:, j] = 0.0
        total += float(np.sum(E**2))
    return total


def _impulses(lp, N: int, n: int = HORIZON) -> np.ndarray:
    """(n + 1, N - 1, N - 1) impulse responses compensators -> registers."""
    return np.stack([np.stack([impulse(lp, f"u_{j}", f"e_{k}", n) for j in range(2, N + 1)],
                              axis=1) for k in range(2, N + 1)], axis=1)


def design_decoupling(lps: dict, plant, *, taps: int) -> dict:
    """The gains file's ``decoupling`` entry for the per-repeat plants ``lps``."""
    N = plant.n_units
    sch = []
    for v, lp in lps.items():
        firs, left = [], []
        for k in range(2, N):
            h, res = fit_fir(impulse(lp, f"u_{k + 1}", f"e_{k + 1}"),
                             impulse(lp, f"u_{k}", f"e_{k + 1}"), taps)
            firs.append([float(x) for x in h])
            left.append(res)
        G = _impulses(lp, N)
        ratio = cross_energy(G, np.array(firs)) / max(cross_energy(G, None), 1e-300)
        sch.append({"speed": float(v), "fir": firs, "residual": left,
                    "cross_energy_ratio": ratio})
    return {"taps": int(taps), "schedule": sch,
            "note": "loop k+1 (k = 2..N-1) adds d = sum_i fir[k-2][i] u_k[n-i] to its command, "
                    "u_k compensator k's whole command sampled at colour k+1's marks; residual: "
                    "fraction of the channel u_k -> e_{k+1}'s impulse-response energy the "
                    "filter leaves; cross_energy_ratio: energy of every colour's response to "
                    "every other compensator's step with the filters against independent "
                    "loops (> 1: the filters pass more coupling down the web than they "
                    "remove) "
                    "(regctl.design.decouple)"}


class Decoupled:
    """A per-unit controller with :func:`design_decoupling`'s filters."""

    def __init__(self, base, doc: dict):
        self.base = base
        self.sample_time = base.sample_time
        sch = doc["schedule"]
        self.speeds = np.array([float(e["speed"]) for e in sch])
        self.fir = np.array([e["fir"] for e in sch], float)  # (speeds, N - 2, taps)
        self.taps = self.fir.shape[2]

    @property
    def fallbacks(self) -> int:
        return int(getattr(self.base, "fallbacks", 0))

    def reset(self, n_units: int, speed: float) -> None:
        self.base.reset(n_units, speed)
        m = n_units - 1
        self.hist = np.zeros((m, self.taps))  # u_k at colour k+1's marks, newest first
        self.d = np.zeros(m)

    def step(self, obs: Observation) -> np.ndarray:
        v = np.asarray(self.base.step(obs), dtype=float)
        h = interpolate_schedule(self.speeds, self.fir, obs.line_speed)
        marked = {int(k) for k in obs.mark_unit}
        u = v.copy()
        for i in range(1, len(v)):  # loop of colour i + 2, fed from compensator i + 1
            if i + 2 in marked:
                self.hist[i] = np.r_[u[i - 1], self.hist[i][:-1]]
                self.d[i] = float(h[i - 1] @ self.hist[i])
            u[i] = v[i] + self.d[i]
        return u if np.all(np.isfinite(u)) else v
