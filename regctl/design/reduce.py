"""Balanced truncation of discrete plants (square-root method).

The per-repeat plant carries many states that the registration loop cannot
see (shaft torsion modes, which decay within a sample, delay registers of
channels that do not matter).  The coupled designs use a balanced reduction
of it; their margins and closed-loop eigenvalues are always evaluated
against the full plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla


@dataclass(frozen=True)
class Reduction:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    T: np.ndarray  #: x ~= T xr (right projection)
    Ti: np.ndarray  #: xr = Ti x (left projection)
    hsv: np.ndarray  #: Hankel singular values (scaled units), all of them
    order: int


def balanced_truncation(A, B, C, *, in_scale=None, out_scale=None, rtol: float = 1e-5,
                        max_order: int | None = None) -> Reduction:
    """Reduce (A, B, C) keeping Hankel singular values above ``rtol`` * the largest.

    ``in_scale``/``out_scale`` express inputs and outputs in comparable units
    first (e.g. metres to micrometres), so that the truncation is balanced
    in what matters.  The error bound is 2 * sum of the discarded HSVs (in the
    scaled units).
    """
    A, B, C = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B, C))
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1:
        raise ValueError("balanced truncation needs a stable plant (all |eig| < 1)")
    Bs = B * (1.0 if in_scale is None else np.asarray(in_scale)[None, :])
    Cs = C * (1.0 if out_scale is None else np.asarray(out_scale)[:, None])
    Wc = sla.solve_discrete_lyapunov(A, Bs @ Bs.T)
    Wo = sla.solve_discrete_lyapunov(A.T, Cs.T @ Cs)
    Lc = _psd_factor(Wc)
    Lo = _psd_factor(Wo)
    U, s, Vt = np.linalg.svd(Lo.T @ Lc)
    r = int(np.sum(s > rtol * s[0]))
    if max_order is not None:
        r = min(r, max_order)
    r = max(r, 1)
    S = np.diag(1.0 / np.sqrt(s[:r]))
    T = Lc @ Vt[:r].T @ S
    Ti = S @ U[:, :r].T @ Lo.T
    return Reduction(Ti @ A @ T, Ti @ B, C @ T, T, Ti, s, r)


def _psd_factor(W: np.ndarray) -> np.ndarray:
    """L with W = L L^T for a symmetric positive semidefinite W."""
    W = 0.5 * (W + W.T)
    lam, V = np.linalg.eigh(W)
    lam = np.clip(lam, 0.0, None)
    return V * np.sqrt(lam)[None, :]
