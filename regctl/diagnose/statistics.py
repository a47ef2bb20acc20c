"""Statistics of model residuals (../shared/DISCREPANCY.md).

Free functions, one test each:

* :func:`nrmse`, :func:`fit_percent`: simulation (output-error) fit,
  Fit % = 100 (1 - NRMSE), NRMSE = ||y - yhat|| / ||y - mean(y)||;
* :func:`fit_ar`, :func:`ar_whiten`, :func:`ar_simulate`: low-order AR noise
  models (least squares, order by BIC) used to prewhiten residuals and to
  draw parametric-bootstrap replicates;
* :func:`ljung_box`: Q = N (N + 2) sum_k r_k^2 / (N - k) on prewhitened
  residuals;
* :func:`cross_correlation`: residual-input cross-correlation with the band
  for a coloured input, z sqrt(P / N), P = sum_k R_e(k) R_u(k) / (R_e(0) R_u(0));
* :func:`coherence`, :func:`coherence_threshold`: Welch coherence with L
  non-overlapping segments, null distribution Beta(1, L - 1), threshold
  1 - alpha^(1/(L - 1));
* :func:`multitaper_ftest`: Thomson's harmonic F-test with DPSS tapers,
  F ~ F(2, 2K - 2) under a locally smooth background, and the line power
  over an AR(1) background;
* :func:`group_harmonics`, :func:`harmonic_family_test`: lines whose
  frequency ratios are integers within the resolution form a family, tested
  as a whole by one regression on sin/cos(k f0 t);
* :func:`line_frequency`: least-squares frequency of a sinusoid near a guess;
* :func:`chi2_tail_threshold`, :func:`normal_tail_threshold`: tails fitted to
  bootstrap samples, for Bonferroni levels below 1/B.

Thresholds used by the workflow are calibrated on simulated no-effect data
(:mod:`regctl.diagnose.workflow`); the asymptotic p-values returned here are
for reference only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import stats
from scipy.optimize import least_squares
from scipy.signal import lfilter
from scipy.signal.windows import dpss


# --------------------------------------------------------------------------
# Fit
# --------------------------------------------------------------------------
def nrmse(y: np.ndarray, yhat: np.ndarray) -> float | None:
    """Normalised RMS error ||y - yhat|| / ||y - mean(y)|| (None if y is constant)."""
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    den = float(np.linalg.norm(y - np.mean(y)))
    if den == 0.0 or len(y) == 0:
        return None
    return float(np.linalg.norm(y - yhat)) / den


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float | None:
    """Fit % = 100 (1 - NRMSE) (None if y is constant)."""
    e = nrmse(y, yhat)
    return None if e is None else 100.0 * (1.0 - e)


def rms(x: np.ndarray) -> float:
    """Root mean square."""
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x * x))) if len(x) else 0.0


# --------------------------------------------------------------------------
# AR noise models
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class ARModel:
    """x_t = sum_i a_i x_{t-i} + sigma eta_t, eta white with unit variance.

    Attributes
    ----------
    coef : numpy.ndarray
        a_1..a_p.
    sigma : float
        Innovation standard deviation (units of x).
    """

    coef: np.ndarray
    sigma: float

    @property
    def order(self) -> int:
        """p."""
        return len(self.coef)

    def psd(self, f: np.ndarray, fs: float) -> np.ndarray:
        """One-sided power spectral density [x^2/Hz] at frequencies ``f``."""
        z = np.exp(-2j * np.pi * np.outer(np.asarray(f, float) / fs,
                                          np.arange(1, self.order + 1)))
        den = np.abs(1 - z @ self.coef) ** 2 if self.order else np.ones(len(f))
        return 2 * self.sigma**2 / fs / den


def fit_ar(x: np.ndarray, max_order: int = 6) -> ARModel:
    """Least-squares AR model of ``x`` (mean removed), order 0..max_order by BIC.

    The covariance-method normal equations are formed once for the largest
    order; every order is solved from their leading block (all orders are
    compared on the same samples, so their BICs compare).

    Parameters
    ----------
    x : array
        Series (uniformly sampled).
    max_order : int
        Largest order tried.

    Returns
    -------
    ARModel
        A stable model (roots inside the unit circle; an unstable fit falls
        back to the next best order).
    """
    x = np.asarray(x, float) - np.mean(x)
    n = len(x)
    P = int(min(max_order, max(0, n // 10)))
    m = n - P
    if m <= 1:
        return ARModel(np.zeros(0), float(np.std(x)) or 1e-300)
    # columns: x_t, x_{t-1}, ..., x_{t-P} for t = P..n-1
    L = np.column_stack([x[P - i:n - i] for i in range(P + 1)])
    G = np.einsum("ij,ik->jk", L, L)  # no BLAS threads on a shared machine
    fits = []
    for p in range(P + 1):
        if p:
            try:
                a = np.linalg.solve(G[1:p + 1, 1:p + 1], G[1:p + 1, 0])
            except np.linalg.LinAlgError:
                continue
            rss = float(G[0, 0] - a @ G[1:p + 1, 0])
        else:
            a, rss = np.zeros(0), float(G[0, 0])
        s2 = max(rss / m, 1e-300)
        fits.append((m * math.log(s2) + p * math.log(m), a, s2))
    for _, a, s2 in sorted(fits, key=lambda f: f[0]):
        if len(a) == 0 or np.all(np.abs(np.roots(np.concatenate([[1.0], -a]))) < 0.999):
            return ARModel(np.asarray(a), math.sqrt(s2))
    return ARModel(np.zeros(0), float(np.std(x)) or 1e-300)  # pragma: no cover


def ar_whiten(x: np.ndarray, ar: ARModel, *, axis: int = 0) -> np.ndarray:
    """Innovations (x_t - sum a_i x_{t-i}) / sigma, first p samples dropped.

    Works on a matrix of columns (``axis=0``): the same linear filter is
    applied to the residual and to every regressor (generalised least squares).
    """
    x = np.moveaxis(np.asarray(x, float), axis, 0)
    p = ar.order
    n = x.shape[0]
    y = x[p:].copy()
    for i, a in enumerate(ar.coef, start=1):
        y -= a * x[p - i:n - i]
    y /= ar.sigma
    return np.moveaxis(y, 0, axis)


def ar_simulate(ar: ARModel, innovations: np.ndarray, burn: int = 200) -> np.ndarray:
    """An AR series driven by ``innovations`` (unit variance), after a burn-in
    that starts it from (close to) its stationary distribution."""
    e = np.asarray(innovations, float)
    pre = np.resize(e, burn) if burn else np.zeros(0)
    y = lfilter([ar.sigma], np.concatenate([[1.0], -ar.coef]), np.concatenate([pre, e]))
    return y[burn:]


# --------------------------------------------------------------------------
# Whiteness and input-residual independence
# --------------------------------------------------------------------------
def acf(x: np.ndarray, nlags: int) -> np.ndarray:
    """Sample autocorrelation r_0..r_nlags (biased estimator)."""
    x = np.asarray(x, float) - np.mean(x)
    n = len(x)
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    f = np.fft.rfft(x, nfft)
    r = np.fft.irfft(f * np.conj(f), nfft)[: nlags + 1]
    return r / r[0] if r[0] > 0 else np.zeros(nlags + 1)


def ljung_box(x: np.ndarray, lags: int | None = None, ddof: int = 0
              ) -> tuple[float, float, int]:
    """Ljung-Box Q = N (N + 2) sum_{k=1}^m r_k^2 / (N - k).

    Returns
    -------
    (Q, asymptotic p-value against chi2(m - ddof), m)
    """
    n = len(x)
    m = int(lags if lags is not None else max(1, min(20, n // 5)))
    r = acf(x, m)[1:]
    q = float(n * (n + 2) * np.sum(r**2 / (n - np.arange(1, m + 1))))
    return q, float(stats.chi2.sf(q, max(1, m - ddof))), m


def cross_correlation(res: np.ndarray, inp: np.ndarray, max_lag: int, *,
                      z: float = 2.58, band_lags: int | None = None
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """Residual-input cross-correlation r(k) = corr(e_t, u_{t-k}), k = 0..max_lag.

    The band for an input and a residual that are both coloured is
    z sqrt(P / N), P = sum_{|k| < K} R_e(k) R_u(k) / (R_e(0) R_u(0)) (Bartlett).

    Returns
    -------
    (lags, r, band)
    """
    e = np.asarray(res, float) - np.mean(res)
    u = np.asarray(inp, float) - np.mean(inp)
    n = len(e)
    den = math.sqrt(float(np.dot(e, e) * np.dot(u, u))) or 1.0
    lags = np.arange(max_lag + 1)
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    cc = np.fft.irfft(np.fft.rfft(e, nfft) * np.conj(np.fft.rfft(u, nfft)), nfft)
    r = cc[: max_lag + 1] / den  # sum_t e_t u_{t-k}
    K = int(band_lags if band_lags is not None else min(n // 4, 200))
    re, ru = acf(e, K), acf(u, K)
    P = float(re[0] * ru[0] + 2 * np.sum(re[1:] * ru[1:]))
    return lags, r, z * math.sqrt(max(P, 1e-12) / n)


def coherence(res: np.ndarray, inp: np.ndarray, fs: float, segments: int = 8
              ) -> tuple[np.ndarray, np.ndarray, int]:
    """Magnitude-squared coherence |S_xy|^2 / (S_xx S_yy) averaged over
    ``segments`` non-overlapping Hann-windowed segments (each detrended to its
    mean), so that the segments are independent and the Beta(1, L - 1) null
    holds.

    Returns
    -------
    (f, C, L) with L the number of segments actually used.
    """
    x = np.asarray(res, float)
    y = np.asarray(inp, float)
    n = min(len(x), len(y))
    nper = max(8, n // segments)
    L = n // nper
    X = x[: L * nper].reshape(L, nper)
    Y = y[: L * nper].reshape(L, nper)
    w = np.hanning(nper)
    FX = np.fft.rfft((X - X.mean(axis=1, keepdims=True)) * w, axis=1)
    FY = np.fft.rfft((Y - Y.mean(axis=1, keepdims=True)) * w, axis=1)
    sxy = np.mean(FX * np.conj(FY), axis=0)
    sxx = np.mean(np.abs(FX) ** 2, axis=0)
    syy = np.mean(np.abs(FY) ** 2, axis=0)
    C = np.abs(sxy) ** 2 / np.maximum(sxx * syy, 1e-300)
    return np.fft.rfftfreq(nper, 1.0 / fs), C, L


def coherence_threshold(L: int, alpha: float = 0.01) -> float:
    """1 - alpha^(1/(L-1)): the (1 - alpha) quantile of Beta(1, L - 1)."""
    return 1.0 - alpha ** (1.0 / max(L - 1, 1))


# --------------------------------------------------------------------------
# Spectral lines
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class LineSpectrum:
    """Multitaper estimates on a frequency grid.

    Attributes
    ----------
    f : numpy.ndarray
        Frequencies [Hz].
    F : numpy.ndarray
        Thomson's harmonic F statistic, F(2, 2K - 2) under the null.
    amplitude : numpy.ndarray
        Estimated sinusoid amplitude A at f (x ~ A cos(2 pi f t + phi)).
    psd : numpy.ndarray
        Multitaper PSD (adaptive-free average of the eigenspectra) [x^2/Hz].
    background_ratio : numpy.ndarray
        Line power A^2/2 over an AR(1) background PSD times the resolution 1/T.
    K : int
        Number of tapers.
    bandwidth : float
        Half-bandwidth W = NW / T [Hz]: lines closer than 2W are not resolved.
    """

    f: np.ndarray
    F: np.ndarray
    amplitude: np.ndarray
    psd: np.ndarray
    background_ratio: np.ndarray
    K: int
    bandwidth: float

    def pvalue(self) -> np.ndarray:
        """Asymptotic p-values of F under F(2, 2K - 2)."""
        return stats.f.sf(self.F, 2, 2 * self.K - 2)


@lru_cache(maxsize=32)
def _tapers(n: int, nw: float, k: int) -> np.ndarray:
    """DPSS tapers (cached: the eigenproblem is the costly part of a scan)."""
    t = dpss(n, nw, k)
    t.setflags(write=False)
    return t


def multitaper_ftest(x: np.ndarray, fs: float, freqs: np.ndarray | None = None, *,
                     nw: float = 3.0, n_tapers: int | None = None,
                     oversample: int = 4) -> LineSpectrum:
    """Thomson's multitaper harmonic F-test.

    Parameters
    ----------
    x : array
        Uniformly sampled series (the mean is removed).
    fs : float
        Sample rate [Hz].
    freqs : array, optional
        Frequencies to test; default a grid oversampled ``oversample`` times
        over (0, fs/2).
    nw : float
        Time-bandwidth product.
    n_tapers : int, optional
        K (default 2 NW - 1).

    Returns
    -------
    LineSpectrum
    """
    x = np.asarray(x, float) - np.mean(x)
    n = len(x)
    K = int(n_tapers if n_tapers is not None else max(2, int(2 * nw) - 1))
    tapers = _tapers(n, float(nw), K)  # (K, n), unit energy
    U0 = tapers.sum(axis=1)  # U_k(0)
    if freqs is None:
        nfft = 1 << int(math.ceil(math.log2(oversample * n)))
        J = np.fft.rfft(tapers * x, nfft, axis=1)  # (K, nf)
        f = np.fft.rfftfreq(nfft, 1 / fs)
    else:
        f = np.asarray(freqs, float)
        E = np.exp(-2j * np.pi * np.outer(np.arange(n), f / fs))
        J = (tapers * x) @ E
    s0 = float(np.sum(U0**2))
    mu = (U0 @ J) / s0  # complex amplitude (A/2) e^{i phi}
    resid = J - np.outer(U0, mu)
    den = np.sum(np.abs(resid) ** 2, axis=0)
    F = (K - 1) * np.abs(mu) ** 2 * s0 / np.maximum(den, 1e-300)
    psd = 2.0 * np.mean(np.abs(J) ** 2, axis=0) / fs
    amp = 2.0 * np.abs(mu)
    ar1 = fit_ar(x, max_order=1)
    ratio = (amp**2 / 2.0) / (ar1.psd(f, fs) / (n / fs))
    return LineSpectrum(f=f, F=F, amplitude=amp, psd=psd, background_ratio=ratio, K=K,
                        bandwidth=nw * fs / n)


def local_maxima(y: np.ndarray) -> np.ndarray:
    """Indices of strict interior local maxima."""
    y = np.asarray(y)
    if len(y) < 3:
        return np.zeros(0, dtype=int)
    return np.flatnonzero((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:])) + 1


@dataclass(frozen=True)
class HarmonicFamily:
    """Lines whose frequencies are integer multiples of f0 within the resolution.

    Attributes
    ----------
    f0 : float
        Fundamental [Hz] (the lowest line of the family, refined as the
        least-squares fit to all members).
    members : tuple of (int, float)
        (harmonic number, measured frequency [Hz]) of each line.
    """

    f0: float
    members: tuple[tuple[int, float], ...]


def group_harmonics(freqs: np.ndarray, resolution: float, max_harmonic: int = 12
                    ) -> list[HarmonicFamily]:
    """Group lines into harmonic families.

    Starting from the lowest unassigned line as a candidate fundamental, a
    line joins its family when |f - m f0| <= resolution for an integer
    m <= max_harmonic.  The fundamental is then refitted by least squares
    over the members (sum m f_m / sum m^2).
    """
    left = sorted(float(f) for f in freqs if f > 0)
    fams = []
    while left:
        f0 = left[0]
        members, rest = [], []
        for f in left:
            m = int(round(f / f0))
            if 1 <= m <= max_harmonic and abs(f - m * f0) <= resolution:
                members.append((m, f))
            else:
                rest.append(f)
        ms = np.array([m for m, _ in members], float)
        fs_ = np.array([f for _, f in members])
        f0_fit = float(np.sum(ms * fs_) / np.sum(ms * ms))
        fams.append(HarmonicFamily(f0=f0_fit, members=tuple(members)))
        left = rest
    return fams


def harmonic_family_test(x: np.ndarray, t: np.ndarray, f0: float, n_harmonics: int,
                         ar: ARModel | None = None) -> tuple[float, float, np.ndarray]:
    """Joint F-test of harmonics 1..n of f0 by regression on sin/cos(2 pi k f0 t).

    Regressors and series are prewhitened with ``ar`` (GLS), so that a
    coloured background does not inflate the test.

    Returns
    -------
    (F, asymptotic p-value against F(2n, N - 2n - 1), amplitudes of the harmonics)
    """
    x = np.asarray(x, float)
    t = np.asarray(t, float)
    cols = [np.ones_like(t)]
    for k in range(1, n_harmonics + 1):
        cols += [np.cos(2 * np.pi * k * f0 * t), np.sin(2 * np.pi * k * f0 * t)]
    X = np.column_stack(cols)
    if ar is not None:
        xw, Xw = ar_whiten(x, ar), ar_whiten(X, ar)
    else:
        xw, Xw = x, X
    beta0 = np.linalg.lstsq(Xw[:, :1], xw, rcond=None)[0]
    rss0 = float(np.sum((xw - Xw[:, :1] @ beta0) ** 2))
    beta, *_ = np.linalg.lstsq(Xw, xw, rcond=None)
    rss1 = float(np.sum((xw - Xw @ beta) ** 2))
    q, dof = 2 * n_harmonics, len(xw) - X.shape[1]
    F = ((rss0 - rss1) / q) / max(rss1 / max(dof, 1), 1e-300)
    amps = np.hypot(beta[1::2], beta[2::2])
    return float(F), float(stats.f.sf(F, q, max(dof, 1))), amps


def line_frequency(x: np.ndarray, t: np.ndarray, f_guess: float, *, rel_window: float = 0.05
                   ) -> tuple[float, float]:
    """Frequency of the sinusoid in ``x`` near ``f_guess`` by nonlinear least squares.

    A coarse scan of the periodogram in [f (1 - w), f (1 + w)] starts
    :func:`scipy.optimize.least_squares` over (f, a, b, c) in
    x ~ a cos(2 pi f t) + b sin(2 pi f t) + c.

    Returns
    -------
    (f_hat [Hz], standard error [Hz])
    """
    x = np.asarray(x, float)
    t = np.asarray(t, float)
    tc = t - np.mean(t)
    grid = np.linspace(f_guess * (1 - rel_window), f_guess * (1 + rel_window), 81)
    pw = [abs(np.sum((x - x.mean()) * np.exp(-2j * np.pi * f * tc))) for f in grid]
    f1 = float(grid[int(np.argmax(pw))])

    def lin(f: float) -> np.ndarray:
        X = np.column_stack([np.cos(2 * np.pi * f * tc), np.sin(2 * np.pi * f * tc),
                             np.ones_like(tc)])
        return np.linalg.lstsq(X, x, rcond=None)[0]

    a, b, c = lin(f1)

    def fun(p: np.ndarray) -> np.ndarray:
        f, a, b, c = p
        return a * np.cos(2 * np.pi * f * tc) + b * np.sin(2 * np.pi * f * tc) + c - x

    sol = least_squares(fun, [f1, a, b, c], x_scale=[f_guess * 1e-3, 1, 1, 1])
    J = sol.jac
    dof = max(len(x) - 4, 1)
    s2 = float(np.sum(sol.fun**2)) / dof
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
        se = float(math.sqrt(max(cov[0, 0], 0.0)))
    except np.linalg.LinAlgError:
        se = math.inf
    return float(sol.x[0]), se


# --------------------------------------------------------------------------
# Tails of bootstrap distributions
# --------------------------------------------------------------------------
def chi2_tail_threshold(samples: np.ndarray, alpha: float) -> float:
    """Upper alpha-quantile of a scaled chi-square a chi2(nu) matched to the
    mean and variance of non-negative bootstrap samples (Satterthwaite).

    Used for likelihood-ratio statistics when alpha (after Bonferroni) is
    below 1/B and the empirical quantile cannot be read off directly.
    """
    s = np.maximum(np.asarray(samples, float), 0.0)
    m, v = float(np.mean(s)), float(np.var(s, ddof=1)) if len(s) > 1 else 0.0
    emp = float(np.quantile(s, 1 - alpha)) if len(s) else 0.0
    if m <= 0 or v <= 0:
        return emp
    a, nu = v / (2 * m), 2 * m * m / v
    return max(float(a * stats.chi2.isf(alpha, nu)), emp)


def normal_tail_threshold(samples: np.ndarray, alpha: float) -> float:
    """Lower alpha-quantile of a normal matched to bootstrap samples (never
    above the empirical quantile)."""
    s = np.asarray(samples, float)
    if len(s) < 2:
        return float(s[0]) if len(s) else -math.inf
    m, sd = float(np.mean(s)), float(np.std(s, ddof=1))
    return min(m + sd * float(stats.norm.ppf(alpha)), float(np.quantile(s, alpha)))
