"""Scores of candidates on prewhitened residuals, and their null calibration.

Residual channels are prewhitened by per-channel AR models (generalised
least squares: the same filter is applied to the residual and to every
signature), so that N ln(RSS) is a log-likelihood up to a constant and

    delta-BIC = N ln(RSS_c / RSS_0) + p_c ln N

compares a candidate with the current model (DISCREPANCY.md).  One noise model
serves every hypothesis: it is fitted to the residual with the machine's
kinematic lines and every candidate's signature projected out
(:func:`nuisance_basis`), so that a strong discrepancy does not masquerade as
noise colour and no candidate is favoured by the whitening.

The null distribution of every score is obtained by a parametric (sieve)
bootstrap: replicate residuals are drawn from the fitted AR noise models
with resampled innovations, and every candidate's fit, including scans over
phase or nip force, is repeated on each (:func:`bootstrap_null`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .statistics import ARModel, ar_whiten, fit_ar


class Whitener:
    """Per-channel AR prewhitening of values at fixed sample indices.

    Parameters
    ----------
    ars : list of ARModel
        Noise model of each channel.
    idx : list of numpy.ndarray
        Indices of the samples used in each channel (estimation part).
    """

    def __init__(self, ars: list[ARModel], idx: list[np.ndarray]):
        self.ars = ars
        self.idx = idx

    def apply(self, parts: list[np.ndarray]) -> np.ndarray:
        """Whiten arrays already restricted to ``idx`` (1-D, or 2-D by columns)
        after removing their mean, and stack the channels."""
        out = []
        for x, ar in zip(parts, self.ars, strict=True):
            x = np.asarray(x, float)
            x = x - x.mean(axis=0)
            out.append(ar_whiten(x, ar, axis=0))
        return np.concatenate(out, axis=0)

    def vector(self, full: list[np.ndarray]) -> np.ndarray:
        """Whitened stack of full-length channel arrays."""
        return self.apply([np.nan_to_num(x[i]) for x, i in zip(full, self.idx, strict=True)])

    def matrix(self, full: list[np.ndarray]) -> np.ndarray:
        """Whitened stack of full-length (n, m) channel arrays."""
        return self.apply([np.nan_to_num(x[i]) for x, i in zip(full, self.idx, strict=True)])


@dataclass(frozen=True)
class Score:
    """delta-BIC of one candidate and what it fitted.

    Attributes
    ----------
    delta_bic : float
    rss, rss0 : float
        Whitened RSS with and without the candidate.
    n : int
        Number of whitened samples N.
    coef : numpy.ndarray
        Coefficients of its columns (linear kinds; [1, c] for affine_pos) or a
        one-hot of the grid point chosen (grid) or [1] (fixed).
    """

    delta_bic: float
    rss: float
    rss0: float
    n: int
    coef: np.ndarray


def score(z: np.ndarray, X: np.ndarray, kind: str, n_params: int) -> Score:
    """delta-BIC of a candidate with whitened columns ``X`` against residual ``z``."""
    n = len(z)
    rss0 = float(z @ z)
    if X.shape[1] == 0 or not np.any(X):
        return Score(n_params * math.log(n), rss0, rss0, n, np.zeros(X.shape[1]))
    if kind == "linear":
        coef, *_ = np.linalg.lstsq(X, z, rcond=None)
        r = z - X @ coef
    elif kind == "linear_pos":
        x = X[:, 0]
        coef = np.array([max(float(x @ z) / max(float(x @ x), 1e-300), 0.0)])
        r = z - coef[0] * x
    elif kind == "fixed":
        coef = np.ones(1)
        r = z - X[:, 0]
    elif kind == "affine_pos":  # X[:, 0] fixed part, X[:, 1] scaled by c >= 0
        z1, x = z - X[:, 0], X[:, 1]
        c = max(float(x @ z1) / max(float(x @ x), 1e-300), 0.0)
        coef = np.array([1.0, c])
        r = z1 - c * x
    elif kind == "grid":
        rss = np.sum((z[:, None] - X) ** 2, axis=0)
        i = int(np.argmin(rss))
        coef = np.zeros(X.shape[1])
        coef[i] = 1.0
        r = z - X[:, i]
    else:  # pragma: no cover
        raise ValueError(f"unknown candidate kind {kind!r}")
    rss = max(float(r @ r), 1e-300)
    return Score(n * math.log(rss / rss0) + n_params * math.log(n), rss, rss0, n, coef)


@dataclass
class Analysis:
    """Outcome of :func:`analyse` on one residual."""

    scores: dict[str, Score]
    whitener: Whitener
    noise: list[np.ndarray]  #: raw residual minus the best candidate's fit, per channel
    innovations: list[np.ndarray]  #: standardised whitened noise, per channel
    best: str | None


def nuisance_basis(raw: list[np.ndarray], cols: dict[str, list[np.ndarray]],
                   lines: list[np.ndarray] | None = None, rel: float = 0.05
                   ) -> list[np.ndarray]:
    """Per channel, an orthonormal basis of what the noise model must not absorb.

    It spans the machine's kinematic lines (``lines``: sin/cos of the crank and
    cylinder angles) and every candidate column that is not negligible in
    that channel (RMS above ``rel`` times the residual's standard deviation).
    The noise models are fitted to the residual with this span projected
    out, so that the *same* noise model serves every hypothesis: whichever
    candidate is true, its signature is not taken for noise colour.
    """
    out = []
    for j, r in enumerate(raw):
        parts = [] if lines is None or lines[j] is None else [lines[j]]
        scale = float(np.std(r))
        for c in cols.values():
            X = c[j]
            X = X - X.mean(axis=0)
            keep = np.sqrt(np.mean(X * X, axis=0)) > rel * scale
            if keep.any():
                parts.append(X[:, keep])
        if not parts:
            out.append(np.zeros((len(r), 0)))
            continue
        H = np.concatenate(parts, axis=1)
        H = H / np.maximum(np.linalg.norm(H, axis=0), 1e-300)
        # orthonormal basis of span(H) from the eigen-decomposition of H^T H
        # (m x m, m small), dropping directions below 1e-8 of the largest
        lam, V = np.linalg.eigh(np.einsum("ij,ik->jk", H, H))
        order = np.argsort(lam)[::-1]
        lam, V = lam[order], V[:, order]
        rank = int(np.sum(lam > 1e-16 * max(lam[0], 1e-300))) if len(lam) else 0
        rank = min(rank, max(len(r) // 4, 0))  # never spend more than a quarter of the dof
        U = np.einsum("ij,jk->ik", H, V[:, :rank]) / np.sqrt(lam[:rank])
        out.append(U)
    return out


def analyse(raw: list[np.ndarray], idx: list[np.ndarray], cols: dict[str, list[np.ndarray]],
            kinds: dict[str, str], n_params: dict[str, int], max_order: int,
            nuisance: list[np.ndarray]) -> Analysis:
    """Prewhitened scores of every candidate under one common noise model.

    Parameters
    ----------
    raw : list of numpy.ndarray
        Residual of each channel restricted to ``idx``.
    idx : list of numpy.ndarray
        Sample indices (kept in the :class:`Whitener`).
    cols : dict
        Candidate label -> per channel (n_c, m) signature columns on ``idx``.
    kinds, n_params : dict
        Candidate label -> kind / number of parameters.
    max_order : int
        Largest AR order.
    nuisance : list of numpy.ndarray
        Per channel orthonormal basis (:func:`nuisance_basis`) projected out
        of the residual before the AR noise model is fitted.
    """
    noise = []
    for r, Q in zip(raw, nuisance, strict=True):
        r = np.asarray(r, float) - np.mean(r)
        noise.append(r - np.einsum("ij,j->i", Q, np.einsum("ij,i->j", Q, r))
                     if Q.shape[1] else r)
    ars = [fit_ar(r, max_order) for r in noise]
    scores, W = _score_all(raw, idx, cols, kinds, n_params, ars)
    best = min(scores, key=lambda c: scores[c].delta_bic) if scores else None
    innov = []
    for r, ar in zip(noise, ars, strict=True):
        e = ar_whiten(r, ar)
        sd = float(np.std(e))
        innov.append(e / sd if sd > 0 else e)
    return Analysis(scores, W, noise, innov, best)


def _score_all(raw, idx, cols, kinds, n_params, ars) -> tuple[dict[str, Score], Whitener]:
    W = Whitener(ars, idx)
    z = W.apply(raw)
    labels = list(cols)
    if not labels:
        return {}, W
    widths = [cols[c][0].shape[1] for c in labels]
    # whiten every candidate's columns in one pass per channel
    stacked = [np.concatenate([cols[c][j] for c in labels], axis=1) for j in range(len(raw))]
    Xall = W.apply(stacked)
    out = {}
    start = 0
    for label, w in zip(labels, widths, strict=True):
        out[label] = score(z, Xall[:, start:start + w], kinds[label], n_params[label])
        start += w
    return out, W


def bootstrap_null(analysis: Analysis, cols: dict[str, list[np.ndarray]],
                   kinds: dict[str, str], n_params: dict[str, int], n_boot: int,
                   rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Null distribution of every candidate's delta-BIC from B replicates.

    Each replicate is a no-effect residual drawn from the fitted noise
    models: in every channel the standardised innovations of the data are
    resampled with replacement (so their actual, possibly non-Gaussian,
    distribution is kept) and, seen through the channel's AR filter, that is
    the whitened replicate.  Every candidate is then fitted to every replicate
    exactly as to the data -- free coefficients, non-negativity, the best of a
    grid of phases or nip forces -- so the maximum over a scan (Davies'
    problem) is part of the calibration.  Vectorised over replicates.
    """
    W = analysis.whitener
    Z = np.concatenate([rng.choice(e if len(e) else np.zeros(1), size=(len(e), n_boot))
                        for e in analysis.innovations], axis=0)
    # einsum rather than BLAS for the thin products: single-threaded and
    # predictable on a shared machine (OpenBLAS threads stall under load)

    def proj(A: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ik->jk", A, Z)

    n = Z.shape[0]
    rss0 = np.einsum("ij,ij->j", Z, Z)
    out = {}
    for label, c in cols.items():
        X = W.apply(c)
        kind, p = kinds[label], n_params[label]
        if X.shape[1] == 0 or not np.any(X):
            rss = rss0
        elif kind == "linear":
            Q, _ = np.linalg.qr(X)
            rss = rss0 - np.sum(proj(Q) ** 2, axis=0)
        elif kind == "linear_pos":
            x = X[:, 0]
            xx = float(x @ x)
            c1 = np.maximum(proj(x[:, None])[0] / xx, 0.0)
            rss = rss0 - c1 * c1 * xx
        elif kind == "fixed":
            x = X[:, 0]
            rss = rss0 - 2 * proj(x[:, None])[0] + float(x @ x)
        elif kind == "affine_pos":
            b, a = X[:, 0], X[:, 1]
            pb, pa = proj(np.column_stack([b, a]))
            r0 = rss0 - 2 * pb + float(b @ b)
            aa = float(a @ a)
            az = pa - float(a @ b)
            c1 = np.maximum(az / aa, 0.0)
            rss = r0 - c1 * c1 * aa
        elif kind == "grid":
            rss = np.min(rss0[None, :] - 2 * proj(X) + np.sum(X * X, axis=0)[:, None],
                         axis=0)
        else:  # pragma: no cover
            raise ValueError(f"unknown candidate kind {kind!r}")
        out[label] = n * np.log(np.maximum(rss, 1e-300) / rss0) + p * math.log(n)
    return out
