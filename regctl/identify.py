"""``regctl identify``: plant parameters from measured records, with uncertainties.

The model is the simulator's own (:class:`regctl.simulate.Simulator`), driven by
the measured inputs exactly as ``regctl diagnose`` drives it
(:class:`regctl.diagnose.channels.ModelDriver`: measured line speed, infeed
tension imposed on span 0, logged compensator commands), and compared with the
measured span tensions T_1..T_N (low-passed and decimated) and register marks
e_2..e_N (mark by mark).  One source of truth: a parameter changed here is the
parameter every other command simulates.

Estimation
    :func:`scipy.optimize.least_squares` (trust-region reflective) on
    z_i = log(theta_i / prior_i), bounded to the prior bounds (default a factor
    :data:`BOUND_FACTOR` either side of the prior file's value).  The Jacobian
    is by forward finite differences of the simulation (relative step
    :data:`DIFF_STEP`); the compiled simulator exposes no derivatives through a
    10^5-step integration, so CasADi derivatives are not used.  Two passes:
    the first weights each channel by the prior file's sensor noise, the second
    prewhitens each channel's residual with an AR model fitted to the first
    pass's residual (generalised least squares, the same AR machinery as
    ``diagnose``), so that coloured sensor noise does not make the intervals
    falsely narrow.

Uncertainty
    cov(z) = s^2 (J^T J)^+ with the whitened Jacobian J and the residual
    variance s^2 = |r|^2 / (m - p); 95 % intervals theta exp(+-1.96 sd(z)).
    An interval that reaches beyond the bounds is reported as not identified.

Identifiability
    SVD of the scaled Jacobian J = U S V^T: the direction v_k is determined to
    sd = s / S_k in log units.  A direction whose 95 % half-width exceeds
    :data:`UNIDENTIFIED_HALF_WIDTH` is named as the product
    prod theta_i^{v_ik} of its dominant parameters, with the experiment
    (:attr:`regctl.identparams.ParamSpec.separated_by`) that separates them.
    Pairwise correlations above :data:`CORRELATION_WARN` are listed.

Validation
    The last :data:`VALIDATION_FRACTION` of every record is not fitted: per
    channel, fit %, RMS and the Ljung-Box test after AR(2) prewhitening (as
    ``diagnose`` reports them), before (prior) and after (identified).
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from . import __version__
from .diagnose.channels import Channels, ModelDriver, ModelRun, build_channels
from .diagnose.data import MeasuredData
from .diagnose.statistics import ARModel, ar_whiten, fit_ar, fit_percent, ljung_box, rms
from .errors import DataFileError, PlantFileError, SimulationDiverged
from .identparams import PARAMETERS, apply
from .plant import Plant
from .trim import TrimError

#: Default bounds: prior / BOUND_FACTOR .. prior x BOUND_FACTOR.
BOUND_FACTOR = 3.0
#: Fraction at the end of each record held out for validation.
VALIDATION_FRACTION = 0.3
#: Relative finite-difference step of the Jacobian (in log(theta)).
DIFF_STEP = 1e-3
#: 95 % half-width in log units above which a direction counts as not identified
#: (0.5: the combination is not known to within a factor ~1.65).
UNIDENTIFIED_HALF_WIDTH = 0.5
#: Relative cost change that ends a pass (1e-4 of a chi-square of ~n is far
#: below the 1.92 that moves a 95 % interval end).
FTOL = 1e-4
#: (The first pass, which only sets the whitening filters, stops at 10 x FTOL.)
#: Evaluations allowed per pass (not counting the Jacobian's).
MAX_NFEV = 40
#: Correlations above this are reported.
CORRELATION_WARN = 0.9
#: Record length needed, in multiples of the slowest time constant.
MIN_TIME_CONSTANTS = 12.0
#: Burn-in, in slowest time constants (the start transient is not fitted).
BURN_TIME_CONSTANTS = 2.0
Z95 = 1.959963984540054


def slowest_time_constant(plant: Plant, speed: float) -> tuple[float, str]:
    """The slowest time constant the fit must see settle [s], and its name."""
    cands = [(plant.span_length(j) / speed, f"span {j} transport time l_{j}/V")
             for j in range(plant.n_units + 1)]
    cands.append((1.0 / plant.pull_rolls.tension_bandwidth, "pull-roll tension loop "
                  "1/tension_bandwidth"))
    cands.append((1.0 / plant.motor.speed_bandwidth, "line-speed loop 1/speed_bandwidth"))
    cands += [(1.0 / u.compensator_bandwidth, f"compensator servo of unit {u.number}")
              for u in plant.units]
    return max(cands)


class CommandDriver(ModelDriver):
    """:class:`~regctl.diagnose.channels.ModelDriver` with the logged commands
    interpolated linearly, not held.

    The simulate schema logs u_k at each output instant as the linear
    interpolation of the values the simulator held over each record step
    (taken at the record middles).  Held again over [t_i, t_i+1), as the
    diagnosis does for its step corrections, a smooth excitation arrives half
    a record step late (5 ms on the shipped presses); on a multisine record
    of press2 that delay biased the fitted compensator bandwidth by 8 % (the
    servo's extra lag 1/12.7 - 1/13.7 rad/s = 5.7 ms).  Interpolated, the
    value at the record middle is the record's own value to second order.

    The infeed tension imposed on span 0 is the measured T_0 itself, not the
    diagnosis's low-passed one (0.64 Hz on the shipped presses): under
    compensator excitation T_0 answers the excitation (about 2e4 N/m from
    0.1 to 2 Hz on press2), and a low-passed T_0 leaves the model without
    that part, which biased E A and the servo bandwidth by 1-2 % (several
    interval half-widths).  Its load-cell noise then enters T_1 as additive
    noise, independent of the commands, which the AR prewhitening absorbs --
    for E A and the servo bandwidth.  It is still an input with noise (errors
    in variables): over 10 hidden-truth seeds on press2 the fit lengthened
    the exit span by 3-9 % (a longer span filters the imposed noise on its
    way to T_2) and its 95 % interval held the truth in 4 of 10, which is why
    ``exit_span_length`` is not in the default set.  Letting the model's own
    infeed loop run on a constant set-point instead (no imposed T_0) was
    worse: E A and the servo bandwidth then missed by 2-9 % on two seeds.
    """

    def __init__(self, data: MeasuredData, plant: Plant, channels: Channels):
        super().__init__(data, plant, channels)
        self.inputs["T0_ref"] = np.asarray(data.tensions[0], float).copy()

    def _input_functions(self) -> dict:
        t = self.data.t
        return {name: (lambda tm, y=y: np.interp(tm, t, y)) for name, y in self.inputs.items()}


@dataclass
class _Record:
    data: MeasuredData
    channels: Channels
    driver: ModelDriver
    est: list[np.ndarray]  # per channel: boolean mask of fitted samples
    val: list[np.ndarray]
    t_split: float


def _prepare(records: Sequence[MeasuredData], prior: Plant) -> list[_Record]:
    out = []
    for data in records:
        speed = float(np.median(data.speed))
        tau, what = slowest_time_constant(prior, speed)
        need = MIN_TIME_CONSTANTS * tau
        if data.duration < need:
            raise DataFileError(
                f"{data.source}: record of {data.duration:.1f} s is too short: identification "
                f"needs at least {MIN_TIME_CONSTANTS:g} x the slowest time constant of "
                f"{prior.name} at {speed:.3g} m/s ({what} = {tau:.3g} s), i.e. "
                f"{need:.1f} s (burn-in, estimation and held-out validation parts)")
        ch = build_channels(data, prior)
        drv = CommandDriver(data, prior, ch)
        burn = BURN_TIME_CONSTANTS * tau
        t_split = burn + (1.0 - VALIDATION_FRACTION) * (data.duration - burn)
        est = [(t >= burn) & (t < t_split) for t in ch.times]
        val = [t >= t_split for t in ch.times]
        for name, m in zip(ch.names, est, strict=True):
            if m.sum() < 10:
                raise DataFileError(f"{data.source}: channel {name} has {int(m.sum())} samples "
                                    "in the estimation part: expected at least 10 (marks "
                                    "missing?)")
        out.append(_Record(data, ch, drv, est, val, t_split))
    return out


@dataclass
class ParameterEstimate:
    """One estimated parameter."""

    name: str
    unit: str
    prior: float
    value: float
    low: float
    high: float
    bounds: tuple[float, float]
    log_sd: float
    identified: bool
    at_bound: bool

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        def fin(x):
            return (float(x) if math.isfinite(x) else None)
        return {"unit": self.unit, "prior": self.prior, "value": self.value,
                "ci95": [fin(self.low), fin(self.high)], "bounds": list(self.bounds),
                "log_sd": fin(self.log_sd), "identified": self.identified,
                "at_bound": self.at_bound,
                "relative_half_width": fin(0.5 * (self.high - self.low) / self.value)}


@dataclass
class IdentificationResult:
    """Everything ``regctl identify`` reports (see module docstring)."""

    prior: Plant
    plant: Plant
    sources: list[str]
    estimates: list[ParameterEstimate]
    noise: dict[str, dict[str, Any]]
    identifiability: dict[str, Any]
    validation: dict[str, dict[str, Any]]
    model_evaluations: int
    wall_time_s: float
    derivatives: str
    residual_sd: float
    n_residuals: int
    runs_before: list[ModelRun] = field(default_factory=list)
    runs_after: list[ModelRun] = field(default_factory=list)
    records: list[Any] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The identification.json document."""
        return {
            "kind": "regctl identification", "regctl": __version__,
            "prior_plant": self.prior.source, "data": self.sources,
            "method": {"optimiser": "scipy.optimize.least_squares (trf, bounded, log "
                                    "parameters)",
                       "derivatives": self.derivatives,
                       "weighting": "per-channel AR prewhitening (GLS) after a first pass "
                                    "weighted by the prior sensor noise",
                       "validation_fraction": VALIDATION_FRACTION,
                       "bound_factor": BOUND_FACTOR},
            "parameters": {e.name: e.to_json() for e in self.estimates},
            "noise": self.noise,
            "identifiability": self.identifiability,
            "validation": self.validation,
            "model_evaluations": self.model_evaluations,
            "wall_time_s": self.wall_time_s,
            "residual_sd_whitened": self.residual_sd,
            "n_residuals": self.n_residuals,
            "notes": self.notes,
        }


def _prior_sigma(plant: Plant, kind: str, q: int) -> float:
    if kind == "mark":
        return max(plant.sensor.mark_noise, 1e-7)
    return max(plant.sensor.tension_noise, 0.1)


def identify(records: Sequence[MeasuredData], prior: Plant, names: Sequence[str], *,
             bounds: dict[str, tuple[float, float]] | None = None,
             log: Callable[[str], None] | None = None) -> IdentificationResult:
    """Estimate ``names`` of ``prior`` from ``records`` (see module docstring).

    Parameters
    ----------
    records : sequence of MeasuredData
    prior : Plant
        Prior values (the starting point) and the model's structure.
    names : sequence of str
        Keys of :data:`regctl.identparams.PARAMETERS`.
    bounds : dict, optional
        name -> (low, high) [SI]; default prior / 3 .. prior x 3.
    log : callable, optional
        Progress messages.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    DataFileError
        A record too short, or a channel without samples to fit.
    ValueError
        An unknown parameter name.
    """
    say = log or (lambda _m: None)
    names = list(names)
    for n in names:
        if n not in PARAMETERS:
            raise ValueError(f"unknown parameter '{n}'; known: {', '.join(PARAMETERS)}")
    wall0 = time.perf_counter()
    recs = _prepare(records, prior)
    theta0 = np.array([PARAMETERS[n].get(prior) for n in names])
    bounds = dict(bounds or {})
    lo = np.array([bounds.get(n, (t / BOUND_FACTOR, t * BOUND_FACTOR))[0]
                   for n, t in zip(names, theta0, strict=True)])
    hi = np.array([bounds.get(n, (t / BOUND_FACTOR, t * BOUND_FACTOR))[1]
                   for n, t in zip(names, theta0, strict=True)])
    zlo, zhi = np.log(lo / theta0), np.log(hi / theta0)
    n_eval = [0]
    cache: dict[bytes, list[ModelRun]] = {}

    def plant_at(z: np.ndarray) -> Plant:
        return apply(prior, dict(zip(names, theta0 * np.exp(z), strict=True)))

    def runs(z: np.ndarray) -> list[ModelRun]:
        key = np.asarray(z, float).tobytes()
        if key not in cache:
            pl = plant_at(z)
            n_eval[0] += 1
            cache.clear()
            cache[key] = [r.driver.run(pl) for r in recs]
        return cache[key]

    def raw_residuals(rs: list[ModelRun], which: str = "est") -> list[list[np.ndarray]]:
        out = []
        for rec, run in zip(recs, rs, strict=True):
            per = []
            for c in range(len(rec.channels)):
                m = rec.est[c] if which == "est" else rec.val[c]
                r = rec.channels.measured[c][m] - run.values[c][m]
                per.append(np.where(np.isfinite(r), r, 0.0))
            out.append(per)
        return out

    whiten: list[list[ARModel]] = [
        [ARModel(np.zeros(0), _prior_sigma(prior, k, rec.channels.q))
         for k in rec.channels.kinds] for rec in recs]

    def residual(z: np.ndarray) -> np.ndarray:
        try:
            rs = runs(z)
        except (SimulationDiverged, TrimError):
            return np.full(n_res, 1e3)
        parts = []
        for i, per in enumerate(raw_residuals(rs)):
            for c, r in enumerate(per):
                parts.append(ar_whiten(r, whiten[i][c]))
        return np.concatenate(parts)

    n_res = 0
    n_res = len(residual(np.zeros(len(names))))
    runs_before = runs(np.zeros(len(names)))
    say(f"identify: {len(names)} parameters, {n_res} residuals, "
        f"{sum(len(r.channels) for r in recs)} channels in {len(recs)} record(s)")
    z = np.zeros(len(names))
    sol = None
    for pass_ in (1, 2):
        sol = least_squares(residual, z, bounds=(zlo, zhi), method="trf", x_scale=1.0,
                            diff_step=DIFF_STEP, xtol=1e-10,
                            ftol=FTOL if pass_ == 2 else 10 * FTOL, gtol=1e-10,
                            max_nfev=MAX_NFEV)
        z = sol.x
        say(f"identify: pass {pass_}: cost {sol.cost:.6g} after {sol.nfev} evaluations")
        if pass_ == 1:  # fit the channels' noise colour to this pass's residual
            per = raw_residuals(runs(z))
            whiten = [[fit_ar(r, 4) for r in rec] for rec in per]
            n_res = len(residual(z))
    assert sol is not None
    J = sol.jac
    r = sol.fun
    m, p = J.shape
    s2 = float(r @ r) / max(m - p, 1)
    s = math.sqrt(s2)
    JtJ = J.T @ J
    cov = s2 * np.linalg.pinv(JtJ, rcond=1e-12)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    theta = theta0 * np.exp(z)
    estimates = []
    for i, n in enumerate(names):
        low = theta[i] * math.exp(-Z95 * sd[i])
        high = theta[i] * math.exp(Z95 * sd[i])
        at_b = bool(z[i] <= zlo[i] + 1e-6 or z[i] >= zhi[i] - 1e-6)
        ident = bool(Z95 * sd[i] <= UNIDENTIFIED_HALF_WIDTH and not at_b)
        if not ident:  # never a falsely narrow interval: at least the bounds
            low, high = min(low, lo[i]), max(high, hi[i])
        estimates.append(ParameterEstimate(n, PARAMETERS[n].unit, float(theta0[i]),
                                           float(theta[i]), float(low), float(high),
                                           (float(lo[i]), float(hi[i])), float(sd[i]),
                                           ident, at_b))
    ident = identifiability(J, s, names)
    plant = plant_at(z)
    runs_after = runs(z)
    noise = _noise(recs, runs_after, prior)
    plant = _with_noise(plant, noise)
    validation = _validation(recs, runs_before, runs_after)
    wall = time.perf_counter() - wall0
    notes = []
    if any(e.at_bound for e in estimates):
        notes.append("estimate at a bound: " + ", ".join(e.name for e in estimates
                                                         if e.at_bound)
                     + " (widen the prior bounds or check the prior plant)")
    return IdentificationResult(
        prior=prior, plant=plant, sources=[r.data.source for r in recs], estimates=estimates,
        noise=noise, identifiability=ident, validation=validation,
        model_evaluations=n_eval[0], wall_time_s=wall,
        derivatives=f"forward finite differences of the simulation (relative step "
                    f"{DIFF_STEP:g} in log parameter); no CasADi derivatives through the "
                    "compiled integration",
        residual_sd=s, n_residuals=m, runs_before=runs_before, runs_after=runs_after,
        records=recs, notes=notes)


def identifiability(J: np.ndarray, s: float, names: Sequence[str]) -> dict[str, Any]:
    """SVD and correlation analysis of the scaled (log-parameter) Jacobian.

    Parameters
    ----------
    J : numpy.ndarray
        Whitened residual Jacobian, columns d r / d log theta_i.
    s : float
        Residual standard deviation.
    names : sequence of str

    Returns
    -------
    dict
        ``singular_values``, ``directions`` (each with its 95 % half-width in
        log units, the named combination and whether it is identified),
        ``unidentified`` (the combinations that are not, with what separates
        them) and ``correlations`` above :data:`CORRELATION_WARN`.
    """
    names = list(names)
    _, S, Vt = np.linalg.svd(J, full_matrices=False)
    dirs = []
    unident = []
    for k in range(len(S)):
        v = Vt[k] / np.max(np.abs(Vt[k]))
        half = Z95 * s / S[k] if S[k] > 0 else math.inf
        main = [i for i in np.argsort(-np.abs(v)) if abs(v[i]) >= 0.2]
        combo = " * ".join(f"{names[i]}^{v[i]:+.2f}" for i in main)
        d = {"combination": combo, "weights": {names[i]: float(v[i]) for i in main},
             "half_width_log95": float(half) if math.isfinite(half) else None,
             "identified": bool(half <= UNIDENTIFIED_HALF_WIDTH)}
        dirs.append(d)
        if not d["identified"]:
            sep = sorted({PARAMETERS[names[i]].separated_by for i in main})
            unident.append({"combination": combo, "weights": d["weights"],
                            "parameters": [names[i] for i in main],
                            "half_width_log95": d["half_width_log95"],
                            "separated_by": sep})
    JtJ = J.T @ J
    cov = np.linalg.pinv(JtJ, rcond=1e-12)
    dsd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(dsd, dsd)
    pairs = [{"pair": [names[i], names[j]], "correlation": float(corr[i, j])}
             for i in range(len(names)) for j in range(i + 1, len(names))
             if abs(corr[i, j]) > CORRELATION_WARN]
    return {"singular_values": [float(x) for x in S],
            "condition_number": float(S[0] / S[-1]) if S[-1] > 0 else None,
            "directions": dirs, "unidentified": unident, "correlations": pairs,
            "correlation_matrix": corr.tolist()}


def _noise(recs: list[_Record], runs: list[ModelRun], prior: Plant) -> dict[str, dict]:
    """Sensor-noise levels from the identified model's validation residual."""
    t_res, m_res = [], []
    for rec, run in zip(recs, runs, strict=True):
        d = rec.data
        hist = run.history
        sel = d.t >= rec.t_split
        for j in range(1, d.n_units + 1):
            model = np.interp(d.t[sel], hist.t, hist[f"T{j}"])
            t_res.append(d.tensions[j][sel] - model)
        for c, kind in enumerate(rec.channels.kinds):
            if kind == "mark":
                r = rec.channels.measured[c][rec.val[c]] - run.values[c][rec.val[c]]
                m_res.append(r[np.isfinite(r)])
    tr = np.concatenate(t_res)
    mr = np.concatenate(m_res) if m_res else np.zeros(0)
    note = ("RMS of the identified model's validation residual: an upper estimate (it "
            "includes what the model does not explain)")
    return {"tension_noise": {"value": rms(tr - np.mean(tr)), "unit": "N",
                              "prior": prior.sensor.tension_noise, "samples": len(tr),
                              "note": note},
            "mark_noise": {"value": rms(mr - np.mean(mr)) if len(mr) else None, "unit": "m",
                           "prior": prior.sensor.mark_noise, "samples": len(mr),
                           "note": note}}


def _with_noise(plant: Plant, noise: dict[str, dict]) -> Plant:
    from dataclasses import replace

    kw = {}
    for k in ("tension_noise", "mark_noise"):
        v = noise[k]["value"]
        if v is not None and v > 0:
            kw[k] = float(v)
    return replace(plant, sensor=replace(plant.sensor, **kw)) if kw else plant


def _validation(recs: list[_Record], before: list[ModelRun], after: list[ModelRun]
                ) -> dict[str, dict[str, Any]]:
    """Per channel on the held-out parts: fit %, RMS, Ljung-Box (AR(2)-whitened)."""
    out: dict[str, dict[str, Any]] = {}
    for i, rec in enumerate(recs):
        for c, name in enumerate(rec.channels.names):
            key = name if len(recs) == 1 else f"{name} (record {i + 1})"
            row: dict[str, Any] = {"unit": rec.channels.units[c]}
            for tag, run in (("before", before[i]), ("after", after[i])):
                m = rec.val[c]
                y, yh = rec.channels.measured[c][m], run.values[c][m]
                ok = np.isfinite(yh)
                y, yh = y[ok], yh[ok]
                res = y - yh
                e = ar_whiten(res - np.mean(res), fit_ar(res, 2)) if len(res) > 20 else res
                q, pval, lags = ljung_box(e) if len(e) > 10 else (math.nan, math.nan, 0)
                row[tag] = {"fit_percent": fit_percent(y, yh), "rms": rms(res),
                            "ljung_box": q, "ljung_box_p": pval, "lags": lags,
                            "white_at_1pct": bool(pval > 0.01) if math.isfinite(pval)
                            else None}
            out[key] = row
    return out


def file_digest(path: str | Path) -> str:
    """sha256 of a file (provenance)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def plant_text(result: IdentificationResult, digests: dict[str, str] | None = None) -> str:
    """TOML text of the identified plant: the prior file with the estimated keys
    edited (each with its 95 % interval as a comment), provenance in the header.

    Raises
    ------
    PlantFileError
        The text does not load back to the identified plant (a bug).
    """
    import dataclasses
    import tomllib

    from .diagnose.plantfile import apply_edits, plant_to_toml, source_text
    from .plant import parse_plant

    header = [f"Identified by regctl {__version__} identify from "
              + ", ".join(result.sources),
              f"  prior plant: {result.prior.source}",
              f"  {result.model_evaluations} model evaluations, "
              f"{result.wall_time_s:.1f} s; derivatives: finite differences"]
    for src, dig in (digests or {}).items():
        header.append(f"  data {src}: sha256 {dig}")
    notes: dict[str, str] = {}
    edits: list[tuple[str, str, Any, str]] = []
    for e in result.estimates:
        tag = (f"regctl identify: {e.name} = {e.value:.6g} {e.unit}, 95 % CI "
               f"[{e.low:.4g}, {e.high:.4g}]" + ("" if e.identified else " NOT IDENTIFIED")
               + f", prior {e.prior:.6g}")
        notes[e.name] = tag
        header.append("  " + tag.removeprefix("regctl identify: "))
        for sec, key, val in PARAMETERS[e.name].edits(result.plant, e.value):
            edits.append((sec, key, val, tag))
    for k, d in result.noise.items():
        if d["value"] is not None and d["value"] > 0:
            tag = f"regctl identify: {d['note'].split(':')[0]}"
            edits.append(("sensor", k, float(d["value"]), tag))
            header.append(f"  {k} = {d['value']:.4g} {d['unit']} ({d['note']})")
    base = source_text(result.prior)
    text = None
    if base is not None:
        try:
            for sec, key, val, tag in edits:
                base = apply_edits(base, [(sec, key, val)], result.prior, note=tag)
            text = base
        except PlantFileError:
            text = None

    def same(t: str) -> bool:
        back = parse_plant(tomllib.loads(t), result.prior.source)
        return dataclasses.replace(back, source=result.plant.source) == result.plant

    if text is None or not same(text):
        text = plant_to_toml(result.plant)
    text = "".join(f"# {h}\n" for h in header) + text
    if not same(text):
        raise PlantFileError("plant_identified.toml does not load back to the identified "
                             "plant (a bug in regctl.identify)")
    return text


def write_outputs(result: IdentificationResult, out_dir: str | Path, *,
                  digests: dict[str, str] | None = None, report: bool = True) -> Path:
    """Write DIR/plant_identified.toml, DIR/identification.json, DIR/index.html,
    all or nothing (a temporary folder renamed into place)."""
    import json
    import os
    import shutil
    import tempfile

    from .errors import OutputExistsError
    from .plant import load_plant

    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutputExistsError(f"{out}: exists and is not an empty folder; refusing to "
                                "overwrite it (choose a new --out)")
    out.parent.mkdir(parents=True, exist_ok=True)
    text = plant_text(result, digests)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        doc = result.to_json()
        doc["data_sha256"] = digests or {}
        doc["plant_identified"] = "plant_identified.toml"
        (tmp / "identification.json").write_text(json.dumps(_finite(doc), indent=1) + "\n",
                                                 encoding="utf-8")
        (tmp / "plant_identified.toml").write_text(text, encoding="utf-8")
        load_plant(tmp / "plant_identified.toml")  # loadable by every other command
        if report:
            from .identify_report import write_report

            write_report(result, tmp / "index.html")
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, np.generic):
        return _finite(o.item())
    return o
