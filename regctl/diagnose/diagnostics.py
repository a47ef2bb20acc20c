"""Residual diagnostics for the report, each with a threshold calibrated on
simulated no-effect residuals.

Per channel, on the validation part: Ljung-Box after AR(2) prewhitening,
the largest residual-input cross-correlation at lags >= 1 relative to its
coloured-input band, the largest coherence with an input (with the Beta
threshold for reference), and on the whole record after the burn-in the
multitaper line scan with harmonic families matched to the machine's
kinematic frequencies.  The thresholds are 99 % levels of the same
statistics computed on replicates drawn from the channel's AR noise model
with the same inputs -- the maximum over the scanned lags and frequencies, so
that the scan is accounted for -- with a tail fitted to the replicates
(scaled chi-square for Ljung-Box and the squared cross-correlation ratio,
normal for the maxima) so that a few dozen replicates suffice.

The same replicates also give family-wise levels (alpha / M over the M
channels of the record, Bonferroni): what :func:`unexplained_findings` holds
a residual line or a whiteness failure against before it reports it as a
finding at the top of the diagnosis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .statistics import (
    ARModel,
    ar_simulate,
    ar_whiten,
    chi2_tail_threshold,
    coherence,
    coherence_threshold,
    cross_correlation,
    fit_ar,
    group_harmonics,
    harmonic_family_test,
    ljung_box,
    local_maxima,
    multitaper_ftest,
)

#: Lags of the residual-input cross-correlation (in samples).
MAX_LAG = 40


def _stats(res: np.ndarray, inputs: dict[str, np.ndarray], fs: float) -> dict[str, float]:
    e = ar_whiten(res - np.mean(res), fit_ar(res, 2))
    q, _, m = ljung_box(e)
    out = {"ljung_box": q, "ljung_box_lags": float(m)}
    xc, coh = 0.0, 0.0
    for _, u in inputs.items():
        if np.std(u) <= 1e-12 * max(1.0, abs(float(np.mean(u)))):
            continue
        uu = u[len(u) - len(e):]
        lag_max = min(MAX_LAG, len(e) // 4)
        _, r, band = cross_correlation(e, uu, lag_max)
        xc = max(xc, float(np.max(np.abs(r[1:])) / band) if len(r) > 1 else 0.0)
        _, C, L = coherence(e, uu, fs)
        coh = max(coh, float(np.max(C[1:])) if len(C) > 1 else 0.0)
        out["segments"] = float(L)
    out["xcorr_ratio"] = xc
    out["coherence"] = coh
    return out


@dataclass
class ChannelDiagnostics:
    """Statistics of one channel's residual with their calibrated thresholds."""

    name: str
    values: dict[str, float]
    thresholds: dict[str, float]
    lines: list[dict[str, Any]] = field(default_factory=list)
    families: list[dict[str, Any]] = field(default_factory=list)
    #: Ljung-Box and line-scan levels at the family-wise level (see Calibration)
    familywise: dict[str, float] = field(default_factory=dict)

    def flags(self) -> dict[str, bool]:
        """Which statistics exceed their threshold."""
        return {k: bool(self.values.get(k, 0.0) > self.thresholds[k]) for k in self.thresholds}

    def to_json(self) -> dict[str, Any]:
        return {"values": self.values, "thresholds": self.thresholds, "flags": self.flags(),
                "lines": self.lines, "families": self.families,
                "thresholds_familywise": self.familywise}


@dataclass
class Calibration:
    """Null thresholds of one channel."""

    thresholds: dict[str, float]
    line_F: float
    line_ratio: float
    #: ``ljung_box``, ``line_F`` and ``line_ratio`` at the level 0.01 / family
    familywise: dict[str, float] = field(default_factory=dict)


def calibrate(ar: ARModel, n_val: int, n_all: int, inputs_val: dict[str, np.ndarray],
              fs: float, n_rep: int, rng: np.random.Generator, *,
              family: int = 1) -> Calibration:
    """99 % quantiles of the diagnostics under the channel's AR noise model,
    and the Ljung-Box and line-scan levels at 0.01 / ``family`` (the
    channels of the record: a family-wise 1 % over all of them)."""
    vals: dict[str, list[float]] = {"ljung_box": [], "xcorr_ratio": [], "coherence": []}
    fmax, rmax = [], []
    for _ in range(n_rep):
        x = ar_simulate(ar, rng.standard_normal(n_val))
        s = _stats(x, inputs_val, fs)
        for k in vals:
            vals[k].append(s[k])
        y = ar_simulate(ar, rng.standard_normal(n_all))
        sp = multitaper_ftest(y, fs)
        band = (sp.f > 2 * sp.bandwidth) & (sp.f < 0.5 * fs - 2 * sp.bandwidth)
        fmax.append(float(np.max(sp.F[band])))
        rmax.append(float(np.max(sp.background_ratio[band])))
    q = {"ljung_box": chi2_tail_threshold(np.array(vals["ljung_box"]), 0.01),
         "xcorr_ratio": math.sqrt(chi2_tail_threshold(np.array(vals["xcorr_ratio"]) ** 2,
                                                      0.01)),
         "coherence": min(_upper(vals["coherence"]), 1.0)}
    a = 0.01 / max(int(family), 1)
    fw = {"alpha": a, "ljung_box": chi2_tail_threshold(np.array(vals["ljung_box"]), a),
          "line_F": _upper(fmax, a), "line_ratio": _upper(rmax, a)}
    return Calibration(q, _upper(fmax), _upper(rmax), fw)


def _upper(samples: list[float], alpha: float = 0.01) -> float:
    """Upper alpha-quantile of a few replicates: the larger of the empirical
    quantile and a normal tail fitted to them (conservative for small B)."""
    x = np.asarray(samples, float)
    if len(x) < 2:
        return float(x[0]) if len(x) else math.inf
    from scipy.stats import norm

    return max(float(np.quantile(x, 1 - alpha)),
               float(np.mean(x) + norm.isf(alpha) * np.std(x, ddof=1)))


def channel_diagnostics(name: str, res_val: np.ndarray, res_all: np.ndarray,
                        t_all: np.ndarray, inputs_val: dict[str, np.ndarray], fs: float,
                        cal: Calibration, kinematic: dict[str, float]) -> ChannelDiagnostics:
    """Diagnostics of one residual channel (validation part and whole record)."""
    values = _stats(res_val, inputs_val, fs)
    th = dict(cal.thresholds)
    if "segments" in values:
        values["coherence_beta_threshold"] = coherence_threshold(int(values["segments"]), 0.01)
    sp = multitaper_ftest(res_all, fs)
    band = (sp.f > 2 * sp.bandwidth) & (sp.f < 0.5 * fs - 2 * sp.bandwidth)
    peaks = [i for i in local_maxima(sp.F) if band[i] and sp.F[i] > cal.line_F
             and sp.background_ratio[i] > cal.line_ratio]
    lines = [{"frequency": float(sp.f[i]), "F": float(sp.F[i]),
              "amplitude": float(sp.amplitude[i]),
              "background_ratio": float(sp.background_ratio[i])} for i in peaks]
    fams = []
    if lines:
        ar = fit_ar(res_all, 6)
        for fam in group_harmonics(np.array([ln["frequency"] for ln in lines]),
                                   sp.bandwidth):
            nh = max(m for m, _ in fam.members)
            F, p, amps = harmonic_family_test(res_all, t_all, fam.f0, nh, ar)
            match = _match(fam.f0, kinematic, sp.bandwidth)
            fams.append({"f0": fam.f0, "harmonics": [m for m, _ in fam.members],
                         "F": F, "p_asymptotic": p, "amplitudes": [float(a) for a in amps],
                         "matches": match})
    return ChannelDiagnostics(name, values, th, lines, fams, dict(cal.familywise))


def _match(f0: float, kinematic: dict[str, float], resolution: float) -> list[str]:
    """Kinematic sources whose frequency (or a harmonic of it) is f0."""
    out = []
    for label, f in kinematic.items():
        if f <= 0:
            continue
        m = f0 / f
        if round(m) >= 1 and abs(f0 - round(m) * f) <= resolution:
            out.append(label if round(m) == 1 else f"{round(m)}x {label}")
    return out


def lines_left(res_val: list[np.ndarray], t_val: list[np.ndarray], ars: list[ARModel],
               frequencies: tuple[float, ...],
               fit_duration: float | None = None) -> dict[str, Any]:
    """Is a line left at the effect's frequencies?

    Harmonic-regression F-test at each fixed frequency (GLS: series and
    regressors [1, cos, sin] prewhitened with each channel's noise model
    ``ars``, fitted on the estimation part); the statistic is the maximum
    over channels and frequencies.  Its threshold is the larger of two 99 %
    null levels: (a) the level of that maximum when the whitened residual is
    white, where each F is exactly F(2, n - 3), so the level solves
    prod_i P(F_i <= x) = 0.99 (no sampling noise from a finite number of
    replicates); and (b) the 99 % quantile of the same maximum in the residual
    itself at frequencies shifted away from every harmonic by more than twice
    the resolution (the residual's own background, which catches a noise model
    that whitens imperfectly near the line).

    ``fit_duration`` [s]: the effect's line was fitted on an estimation part
    of this length, independent of the validation part tested here.  Even a
    correct model then leaves the estimation error of the fitted amplitude and
    phase in the validation residual; for a harmonic regression its variance
    is the validation projection's times T_val / T_fit, so under the null the
    line coefficient's variance is (1 + T_val / T_fit) times the noise's and F
    is scaled down by that factor before it meets the thresholds (the
    prediction-interval form of the test; ``inflation`` in the result).
    Without the factor a correct fit is flagged 2-3 times in 10 on press2
    (F = 6.9-7.0 against 6.91, 480 s records, T_val / T_fit = 0.67)."""
    from scipy.optimize import brentq
    from scipy.stats import f as f_dist

    if not frequencies:
        return {"frequencies": [], "max_F": None, "threshold": None, "significant": False}

    def stat(shift: float) -> tuple[float, list[int]]:
        best, dofs = 0.0, []
        for x, t, ar in zip(res_val, t_val, ars, strict=True):
            if len(x) < 20:
                continue
            dt = float(np.median(np.diff(t)))
            z = ar_whiten(np.asarray(x, float) - np.mean(x), ar)
            n = len(z)
            for f0 in frequencies:
                f = f0 * shift
                if f * (t[-1] - t[0]) < 1.0 or f >= 0.5 / max(dt, 1e-9):
                    continue
                X = np.column_stack([np.ones_like(t), np.cos(2 * np.pi * f * t),
                                     np.sin(2 * np.pi * f * t)])
                Q, _ = np.linalg.qr(ar_whiten(X, ar))
                full = float(np.sum((Q.T @ z) ** 2))
                const = float((Q[:, 0] @ z) ** 2)
                F = ((full - const) / 2) / max((float(z @ z) - full) / (n - 3), 1e-300)
                best = max(best, F)
                dofs.append(n - 3)
        return best, dofs

    obs, dofs = stat(1.0)
    T_val = max(float(t[-1] - t[0]) for t in t_val if len(t) > 1)
    inflation = 1.0 + (T_val / fit_duration if fit_duration else 0.0)
    obs = obs / inflation
    if dofs:
        def level(x: float) -> float:
            return float(np.prod([f_dist.cdf(x, 2, d) for d in dofs])) - 0.99

        thr_model = float(brentq(level, 1e-6, 1e3))
    else:
        thr_model = math.inf
    T = max(float(t[-1] - t[0]) for t in t_val if len(t) > 1)
    f1 = min(frequencies)
    shifts = [s for s in np.linspace(0.3, 3.0, 109)
              if min(abs(s * f - g) for f in frequencies for g in frequencies) > 2.0 / T
              and abs(s - 1.0) * f1 > 2.0 / T]
    local = [stat(s)[0] for s in shifts]
    thr_local = float(np.quantile(local, 0.99)) if len(local) >= 10 else 0.0
    thr = max(thr_model, thr_local)
    return {"frequencies": [float(f) for f in frequencies], "max_F": obs, "threshold": thr,
            "inflation": inflation,
            "threshold_noise_model": thr_model, "threshold_local": thr_local,
            "significant": bool(obs > thr)}


def sensor_resolution(kind: str, n: int, sensor) -> tuple[float, str]:
    """The smallest amplitude the sensors resolve in one channel of a record.

    Parameters
    ----------
    kind : str
        ``"mark"`` (register marks) or ``"tension"`` (load cells).
    n : int
        Readings of the channel in the part of the record judged.
    sensor : regctl.plant.SensorParams
        The plant's ``[sensor]`` section.

    Returns
    -------
    (resolution, source)
        In the channel's SI unit, and where it comes from.  A sinusoid fitted
        to ``n`` readings of a sensor whose noise is sigma RMS has an amplitude
        standard error of sigma * sqrt(2 / n): nothing smaller is resolved
        (``[sensor] mark_noise`` for marks, ``tension_noise`` for load cells),
        and for marks nothing below the quantisation step
        ``[sensor] mark_resolution`` either.  A sensor stated noise-free and
        unquantised resolves everything (0).
    """
    n = max(int(n), 1)
    if kind == "mark":
        stat = sensor.mark_noise * math.sqrt(2.0 / n)
        if sensor.mark_resolution >= stat:
            return float(sensor.mark_resolution), (
                f"[sensor] mark_resolution = {sensor.mark_resolution:.3g} m (the mark "
                "sensor's quantisation step)")
        return float(stat), (f"[sensor] mark_noise = {sensor.mark_noise:.3g} m RMS x "
                             f"sqrt(2 / {n} marks) (amplitude standard error of a sinusoid "
                             "fitted to the readings)")
    stat = sensor.tension_noise * math.sqrt(2.0 / n)
    return float(stat), (f"[sensor] tension_noise = {sensor.tension_noise:.3g} N RMS x "
                         f"sqrt(2 / {n} readings) (amplitude standard error of a sinusoid "
                         "fitted to the readings)")


def unexplained_findings(diagnostics: dict[str, dict[str, Any]],
                         resolution: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Residual lines and whiteness failures significant over the whole record.

    A finding is (a) a line of the multitaper scan whose F statistic and
    background ratio exceed the channel's family-wise levels
    (``thresholds_familywise``: 1 % over all channels, the scan over
    frequencies included) and whose amplitude is at least what the sensors
    resolve (:func:`sensor_resolution`), or (b) a Ljung-Box statistic above
    its family-wise level in a channel whose residual RMS is at least that
    resolution.  Below the resolution a statistic can only be significant
    because the record is quieter than the stated sensors (a noise-free
    simulation): not a finding about the press.

    Parameters
    ----------
    diagnostics : dict
        ``diagnostics_after`` of a diagnosis: channel -> ChannelDiagnostics JSON.
    resolution : dict
        Channel -> ``{"resolution", "unit", "source", "residual_rms"}`` on the
        validation part (whiteness), with ``resolution_record`` for the whole
        record after the burn-in (the line scan's part).
    """
    out = []
    for name, d in diagnostics.items():
        fw = d.get("thresholds_familywise") or {}
        r = resolution.get(name)
        if not fw or r is None:
            continue
        for ln in d.get("lines", []):
            if (ln["F"] > fw["line_F"] and ln["background_ratio"] > fw["line_ratio"]
                    and ln["amplitude"] >= r.get("resolution_record", r["resolution"])):
                out.append({"channel": name, "test": "multitaper line F-test",
                            "frequency_hz": ln["frequency"], "amplitude": ln["amplitude"],
                            "unit": r["unit"], "statistic": ln["F"],
                            "threshold": fw["line_F"], "alpha_familywise": fw["alpha"],
                            "resolution": r.get("resolution_record", r["resolution"])})
        lb = d["values"].get("ljung_box")
        rms = r.get("residual_rms")
        if (lb is not None and lb > fw["ljung_box"] and rms is not None
                and rms >= r["resolution"]):
            out.append({"channel": name, "test": "Ljung-Box whiteness",
                        "frequency_hz": None, "amplitude": rms, "unit": r["unit"],
                        "statistic": lb, "threshold": fw["ljung_box"],
                        "alpha_familywise": fw["alpha"], "resolution": r["resolution"]})
    return out
