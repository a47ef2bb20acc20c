"""The iterate-add-shrink loop of the discrepancy workflow.

1. Drive the model with the measured inputs (speed, infeed tension,
   compensators) and form residuals per channel; the first ``burn_in``
   seconds (model start-up from its trim) are dropped, the rest is split
   into an estimation part (first ``est_fraction``) and a held-out
   validation part.
2. Simulate every candidate's signature (:mod:`regctl.diagnose.candidates`)
   and score it by delta-BIC on the prewhitened estimation part
   (:mod:`regctl.diagnose.scoring`).
3. Calibrate: the null distribution of every candidate's score is obtained
   from B parametric-bootstrap replicates of no-effect residuals; a
   candidate is *detected* when its score is below both the Kass-Raftery
   "very strong" level (delta-BIC < -10) and the Bonferroni level
   alpha / M of its null distribution (M candidates; a normal or scaled
   chi-square tail fitted to the replicates gives levels below 1/B).
4. Name an effect only if the best detected candidate beats every other by
   ``margin`` BIC units; otherwise ``ambiguous`` (with the tied candidates)
   or ``none``.
5. Fit the named effect's parameters (least_squares, surrogate then the
   nonlinear model), add it to the plant, re-simulate the whole record and
   report the gap on the validation part before and after.  The effect is
   named only if it shrinks the gap on the validation part and its fitted
   contribution to the model's output reaches what the sensors resolve in
   at least one channel (:func:`regctl.diagnose.diagnostics.sensor_resolution`);
   otherwise the step is ``rejected`` with the reason and the plant is left as
   it was.  Repeat while an effect is detected, at most ``max_effects`` times.
6. When the answer is ``none`` (or after the last effect), residual lines and
   whiteness failures that stay significant at a family-wise level and above
   the sensors' resolution are reported at the top of the result
   (``unexplained``): none of the known effects explains them.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import DataFileError, OutputExistsError, SimulationDiverged
from ..model import crank_frequency
from ..plant import Plant
from ..trim import TrimError
from .candidates import Candidate, Estimate, Parameter
from .channels import Channels, ModelDriver, ModelRun, build_channels
from .data import MeasuredData, driving_inputs
from .diagnostics import (
    calibrate,
    channel_diagnostics,
    lines_left,
    sensor_resolution,
    unexplained_findings,
)
from .library import build_library
from .plantfile import updated_plant_text
from .scoring import Analysis, analyse, bootstrap_null, nuisance_basis
from .statistics import chi2_tail_threshold, fit_ar, line_frequency, normal_tail_threshold, nrmse


@dataclass(frozen=True)
class DiagnosisConfig:
    """Settings of the workflow (defaults are the calibrated design).

    Attributes
    ----------
    burn_in : float
        Seconds dropped at the start (model start-up transient) [s].
    est_fraction : float
        Fraction of the rest used for estimation; the remainder validates.
    alpha : float
        Family-wise false-alarm level over the library (Bonferroni).
    min_delta_bic : float
        A candidate must also reach this delta-BIC (Kass-Raftery: < -10 is
        very strong evidence).
    margin : float
        The named effect must beat every other candidate by this many BIC units.
    bootstrap : int
        Replicates of the null calibration (B >= 200 recommended).
    diagnostic_replicates : int
        Replicates calibrating the report's residual diagnostics.
    max_effects : int
        Effects added at most.
    min_periods : float
        Periods of a line's fundamental the estimation part must hold.
    max_ar_order : int
        Largest AR order of the noise models.
    infeed_iterations : int
        Fixed-point corrections of the infeed-tension set-point so that the
        base model's T_0 follows the measured one (0: the stiff infeed loop of
        :func:`regctl.diagnose.channels.pin_infeed` suffices; measured to add
        noise rather than remove lag).
    seed : int
        Seed of the bootstrap.
    diagnostics : bool
        Compute the report's residual diagnostics.
    prediction_marks : int
        Marks per window of the state-corrected prediction residual
        (:func:`prediction_residual`; the register re-anchored at the
        measured mark every ``prediction_marks`` repeats), >= 2.
    """

    burn_in: float = 30.0
    est_fraction: float = 0.6
    alpha: float = 0.01
    min_delta_bic: float = -10.0
    margin: float = 6.0
    bootstrap: int = 200
    diagnostic_replicates: int = 40
    max_effects: int = 3
    min_periods: float = 8.0
    max_ar_order: int = 6
    infeed_iterations: int = 0
    seed: int = 0
    diagnostics: bool = True
    prediction_marks: int = 10

    def __post_init__(self) -> None:
        checks = {"burn_in": (self.burn_in >= 0, "a time >= 0 s"),
                  "est_fraction": (0.2 <= self.est_fraction <= 0.9, "a fraction in [0.2, 0.9]"),
                  "alpha": (0 < self.alpha < 1, "a level in (0, 1)"),
                  "min_delta_bic": (self.min_delta_bic <= 0, "a number <= 0"),
                  "margin": (self.margin >= 0, "a number of BIC units >= 0"),
                  "bootstrap": (self.bootstrap >= 20, "an integer >= 20 (200 recommended)"),
                  "diagnostic_replicates": (self.diagnostic_replicates >= 0, "an integer >= 0"),
                  "max_effects": (1 <= self.max_effects <= 3, "1, 2 or 3"),
                  "min_periods": (self.min_periods > 0, "a number of periods > 0"),
                  "max_ar_order": (self.max_ar_order >= 0, "an integer >= 0"),
                  "infeed_iterations": (self.infeed_iterations >= 0, "an integer >= 0"),
                  "prediction_marks": (self.prediction_marks >= 2, "an integer >= 2")}
        for key, (ok, expected) in checks.items():
            if not ok:
                raise ValueError(f"DiagnosisConfig.{key} = {getattr(self, key)!r}: expected "
                                 f"{expected}")


@dataclass
class FitContext:
    """What a candidate needs to simulate and fit (internal)."""

    driver: ModelDriver
    channels: Channels
    plant: Plant
    base: ModelRun
    residual: list[np.ndarray]
    t_burn: float
    t_split: float
    fit_idx: list[np.ndarray]
    whitener: Any = None

    def line_frequency(self, f_kin: float, cand: Candidate) -> tuple[float, float | None]:
        """Frequency of the line near ``f_kin`` in the channel where the
        candidate's signature is largest (whole record after the burn-in)."""
        energy = [float(np.nansum(c[i] ** 2)) / max(np.nanvar(self.residual[j][i]), 1e-300)
                  for j, (c, i) in enumerate(zip(cand.columns, self.fit_idx, strict=True))]
        j = int(np.argmax(energy))
        t = self.channels.times[j]
        keep = (t >= self.t_burn) & np.isfinite(self.residual[j])
        try:
            f, se = line_frequency(self.residual[j][keep], t[keep], f_kin, rel_window=0.03)
        except (ValueError, np.linalg.LinAlgError):
            return f_kin, None
        return f, (se if math.isfinite(se) else None)


@dataclass
class CandidateScore:
    """A candidate's score at one step."""

    effect: str
    unit: int | None
    label: str
    delta_bic: float
    threshold: float
    detected: bool
    p_bootstrap: float
    n_params: int
    kind: str
    notes: list[str] = field(default_factory=list)
    threshold_bootstrap: float | None = None  #: the Bonferroni level of the null alone
    null_median: float | None = None  #: median of the bootstrap null distribution

    def to_json(self) -> dict[str, Any]:
        return {"id": self.effect, "effect": self.effect, "unit": self.unit,
                "label": self.label, "score": self.delta_bic, "delta_bic": self.delta_bic,
                "threshold": self.threshold, "threshold_bootstrap": self.threshold_bootstrap,
                "null_median": self.null_median, "detected": self.detected,
                "p_bootstrap": self.p_bootstrap, "n_params": self.n_params, "kind": self.kind,
                "notes": self.notes}


@dataclass
class Step:
    """One effect added (or the final decision that stopped the loop)."""

    decision: str  #: "added", "rejected", "none" or "ambiguous"
    effect: str
    unit: int | None
    candidates: list[CandidateScore]
    tied: list[str] = field(default_factory=list)
    estimate: Estimate | None = None
    delta_bic: float | None = None
    runner_up: tuple[str, float] | None = None
    gap_before: dict[str, Any] | None = None
    gap_after: dict[str, Any] | None = None
    validated: bool | None = None
    lines_left: dict[str, Any] | None = None
    wall_time: float = 0.0
    #: which residual the gap criterion judges: "simulation" (output error)
    #: or, for a threshold effect (:data:`THRESHOLD_EFFECTS`), "prediction
    #: and simulation" (prediction residual halved and at the noise,
    #: simulation residual halved)
    gap_criterion: str | None = None
    #: per channel, the fitted effect's contribution to the model output on the
    #: validation part (amplitude sqrt(2) x RMS) against what the sensors resolve
    contribution: dict[str, Any] | None = None
    #: why a detected effect was not named (decision "rejected")
    rejected_because: list[str] | None = None

    def label_text(self) -> str:
        """The effect and where, for people."""
        return self.effect + (f" at unit {self.unit}" if self.unit is not None else "")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"decision": self.decision, "effect": self.effect,
                               "unit": self.unit, "tied": self.tied,
                               "delta_bic": self.delta_bic,
                               "runner_up": (None if self.runner_up is None else
                                             {"label": self.runner_up[0],
                                              "delta_bic": self.runner_up[1]}),
                               "candidates": [c.to_json() for c in self.candidates],
                               "wall_time_s": self.wall_time}
        if self.estimate is not None:
            out["parameters"] = {k: p.to_json() for k, p in self.estimate.parameters.items()}
            out["frequency"] = self.estimate.frequency
            out["amplitude"] = self.estimate.amplitude
            out["notes"] = self.estimate.notes
            out["plant_edits"] = [[s, k, v] for s, k, v in self.estimate.edits]
        for key in ("gap_before", "gap_after", "validated", "lines_left", "gap_criterion",
                    "contribution", "rejected_because"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out


@dataclass
class DiagnosisResult:
    """Outcome of :func:`diagnose`.

    Attributes
    ----------
    effect : str
        The effect named at the first step, ``"none"`` or ``"ambiguous"``.
    unit : int or None
    parameters : dict[str, Parameter]
        Fitted parameters of that effect.
    tied : list of str
        Tied candidates when ``effect == "ambiguous"``.
    candidates : list of CandidateScore
        First-step scores of the whole library.
    steps : list of Step
        One per effect added (plus the final stopping decision).
    gap_before, gap_after : dict
        Validation-part NRMSE, fit % and residual RMS per channel with the
        user's plant and with the final plant.
    plant : Plant
        The final (augmented) plant.
    limitations : list of str
        Candidates that could not be tested and other stated limitations.
    notes : list of str
        Data repairs and other remarks.
    """

    effect: str
    unit: int | None
    parameters: dict[str, Parameter]
    tied: list[str]
    candidates: list[CandidateScore]
    steps: list[Step]
    gap_before: dict[str, Any]
    gap_after: dict[str, Any]
    plant: Plant
    original_plant: Plant
    limitations: list[str]
    notes: list[str]
    config: DiagnosisConfig
    source: str
    timing: dict[str, float]
    diagnostics_before: dict[str, Any] = field(default_factory=dict)
    diagnostics_after: dict[str, Any] = field(default_factory=dict)
    plots: dict[str, Any] = field(default_factory=dict)
    #: significant residual lines and whiteness failures left unexplained
    #: (:func:`regctl.diagnose.diagnostics.unexplained_findings`)
    unexplained: list[dict[str, Any]] = field(default_factory=list)
    #: per channel, what the sensors resolve and where that comes from
    resolution: dict[str, Any] = field(default_factory=dict)

    @property
    def rejected(self) -> list[Step]:
        """Steps whose effect was detected but not named."""
        return [s for s in self.steps if s.decision == "rejected"]

    def verdict(self) -> str:
        """One sentence: the answer, and what it leaves unexplained."""
        if self.effect == "ambiguous":
            head = "ambiguous between " + ", ".join(self.tied)
        elif self.effect == "none" and self.rejected:
            head = f"none ({self.rejected[0].label_text()} was detected but is not named)"
        elif self.effect == "none":
            head = "none (no candidate clears its calibrated threshold)"
        else:
            head = self.effect + (f" at unit {self.unit}" if self.unit is not None else "")
        if not self.unexplained:
            return head
        what = "; ".join(_finding_text(f) for f in self.unexplained[:3])
        more = (f" and {len(self.unexplained) - 3} more" if len(self.unexplained) > 3 else "")
        return (f"{head}; but the residual is not clean, and none of the known effects "
                f"explains this: {what}{more}")

    @property
    def added(self) -> list[Step]:
        """The steps that added an effect."""
        return [s for s in self.steps if s.decision == "added"]

    def to_json(self) -> dict[str, Any]:
        """The content of diagnosis.json."""
        return _finite({
            "regctl_version": __version__,
            "measured": self.source,
            "plant": self.original_plant.name,
            "plant_source": self.original_plant.source,
            "effect": self.effect,
            "unit": self.unit,
            "verdict": self.verdict(),
            "unexplained": self.unexplained,
            "parameters": {k: p.to_json() for k, p in self.parameters.items()},
            "tied": self.tied,
            "candidates": [c.to_json() for c in self.candidates],
            "gap_before": self.gap_before,
            "gap_after": self.gap_after,
            "steps": [s.to_json() for s in self.added],
            "stopping_decision": (self.steps[-1].to_json() if self.steps and
                                  self.steps[-1].decision != "added" else None),
            "limitations": self.limitations,
            "notes": self.notes,
            "diagnostics_before": self.diagnostics_before,
            "diagnostics_after": self.diagnostics_after,
            "sensor_resolution": self.resolution,
            "config": {k: getattr(self.config, k) for k in self.config.__dataclass_fields__},
            "timing_s": self.timing,
        })


def _finding_text(f: dict[str, Any]) -> str:
    """One finding for people (um for display only)."""
    scale, unit = (1e6, "um") if f["unit"] == "m" else (1.0, f["unit"])
    at = f" at {f['frequency_hz']:.4g} Hz" if f.get("frequency_hz") is not None else ""
    what = "line" if f.get("frequency_hz") is not None else "non-white residual"
    size = "amplitude" if f.get("frequency_hz") is not None else "RMS"
    return (f"{f['channel']} {what}{at}, {size} {scale * f['amplitude']:.3g} {unit} "
            f"({f['test']}: {f['statistic']:.3g} > {f['threshold']:.3g} at family-wise "
            f"{f['alpha_familywise']:.2g})")


def _finite(o: Any) -> Any:
    """Replace non-finite floats by None (JSON has no NaN) and numpy scalars."""
    if isinstance(o, dict):
        return {str(k): _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o) if math.isfinite(float(o)) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


# --------------------------------------------------------------------------
#: Effects whose signature switches on at a threshold (stick-slip): judged
#: on the prediction residual as well as the simulation one.
THRESHOLD_EFFECTS = ("web_slip",)


def prediction_residual(r: np.ndarray, idx: np.ndarray, k: int) -> np.ndarray:
    """State-corrected k-step-ahead prediction residual of a register channel.

    The validation marks ``idx`` (consecutive indices into ``r``, the
    output-error residual at the mark instants) are cut into windows of
    ``k`` marks; in each, the model's register is re-anchored at the
    window's first measured mark (the register is the integrating state: a
    lasting step, such as a slip episode's, is corrected there) and the
    residual of the next ``k - 1`` marks is what is left.  The anchor's own
    mark noise is in every value, so white mark noise of RMS s gives
    sqrt(2) s.
    """
    if k < 2:
        raise ValueError(f"prediction_residual: k = {k}: expected >= 2 marks per window")
    out = []
    for i0 in range(0, len(idx) - 1, k):
        w = idx[i0:i0 + k]
        if len(w) > 1:
            out.append(r[w[1:]] - r[w[0]])
    return np.concatenate(out) if out else np.zeros(0)


def _gap(ch: Channels, residual: list[np.ndarray], fit_idx: list[np.ndarray],
         val_idx: list[np.ndarray], k_pred: int) -> dict[str, Any]:
    out: dict[str, Any] = {"nrmse": {}, "fit_percent": {}, "residual_rms": {}, "units": {},
                           "prediction_rms": {}, "prediction_marks": k_pred}
    for name, kind, unit, y, r, fi, vi in zip(ch.names, ch.kinds, ch.units, ch.measured,
                                              residual, fit_idx, val_idx, strict=True):
        if kind == "mark" and len(vi) > 1:
            pr = prediction_residual(r, vi, k_pred)
            out["prediction_rms"][name] = float(np.sqrt(np.mean(pr**2))) if len(pr) else None
        else:  # tensions have no integrating state to re-anchor
            out["prediction_rms"][name] = None
        off = float(np.mean(r[fi])) if len(fi) else 0.0
        rv = r[vi] - off
        yv = y[vi]
        e = nrmse(yv, yv - rv) if len(vi) else None
        out["nrmse"][name] = e
        out["fit_percent"][name] = None if e is None else 100.0 * (1.0 - e)
        out["residual_rms"][name] = float(np.sqrt(np.mean(rv**2))) if len(vi) else None
        out["units"][name] = unit
    return out


def _indices(ch: Channels, residual: list[np.ndarray], lo: float, hi: float
             ) -> list[np.ndarray]:
    return [np.flatnonzero((t >= lo) & (t < hi) & np.isfinite(r))
            for t, r in zip(ch.times, residual, strict=True)]


def _line_nuisance(ch: Channels, run: ModelRun, plant: Plant, data: MeasuredData,
                   fit_idx: list[np.ndarray]) -> list[np.ndarray]:
    """Per channel (on the estimation samples), sin/cos of the harmonics of
    every distinct kinematic angle: crank angles (3 harmonics) and cylinder
    angles (2); regressed out before the noise model is fitted."""
    angles, seen = [], []
    for k in range(1, plant.n_units + 1):
        u = plant.unit(k)
        for ratio, harm in ((u.gear_ratio / u.crank_gear_ratio, 3), (1.0, 2)):
            if any(abs(ratio - r) <= 1e-9 * r for r in seen):
                continue
            seen.append(ratio)
            angles.append((run.cylinder_angle[k - 1] * ratio, harm))
    out = []
    for t, i in zip(ch.times, fit_idx, strict=True):
        cols = []
        for ang, harm in angles:
            a = np.interp(t[i], data.t, ang)
            for m in range(1, harm + 1):
                cols += [np.cos(m * a), np.sin(m * a)]
        H = np.column_stack(cols) if cols else np.zeros((len(i), 0))
        H = H - H.mean(axis=0)
        out.append(H[:, np.std(H, axis=0) > 0.1])
    return out


def _kinematic(plant: Plant, speed: float) -> dict[str, float]:
    out = {}
    for k in range(1, plant.n_units + 1):
        out[f"crank {k}"] = crank_frequency(plant, k, speed)
        out[f"cylinder {k} revolution"] = speed / plant.unit(k).circumference
    return out


def diagnose(data: MeasuredData, plant: Plant, *, config: DiagnosisConfig | None = None,
             log=None) -> DiagnosisResult:
    """Find, name and add the effect the model lacks.

    Parameters
    ----------
    data : MeasuredData
        A validated record (:func:`regctl.diagnose.read_measured`).
    plant : Plant
        The current model of the press.
    config : DiagnosisConfig, optional
    log : callable, optional
        Called with progress messages (str).

    Returns
    -------
    DiagnosisResult

    Raises
    ------
    DataFileError
        The record is too short for an estimation and a validation part.
    """
    cfg = config or DiagnosisConfig()
    say = log or (lambda msg: None)
    wall0 = time.perf_counter()
    if data.n_units != plant.n_units:
        raise DataFileError(f"{data.source}: the record has {data.n_units} units, the plant "
                            f"{plant.name} {plant.n_units}")
    T = data.duration
    t_burn = min(cfg.burn_in, 0.2 * T)
    t_split = t_burn + cfg.est_fraction * (T - t_burn)
    if t_split - t_burn < 30.0 or T - t_split < 20.0:
        raise DataFileError(
            f"{data.source}: column 't' spans {T:.4g} s: after a {t_burn:g} s burn-in the "
            f"estimation part ({t_split - t_burn:.3g} s) must be >= 30 s and the validation "
            f"part ({T - t_split:.3g} s) >= 20 s")
    ch = build_channels(data, plant)
    driver = ModelDriver(data, plant, ch)
    notes = list(data.notes)
    # the pull-roll loop makes T_0 follow its set-point: correct the set-point
    # until the model's T_0 follows the measured one (low-passed)
    for _ in range(cfg.infeed_iterations):
        run = driver.run(plant)
        t0m = np.interp(data.t, run.history.t, run.history["T0"])
        target = driving_inputs(data, plant)["T0_ref"]
        driver.inputs["T0_ref"] = driver.inputs["T0_ref"] + (target - t0m)
    base = driver.run(plant)
    residual = [m - v for m, v in zip(ch.measured, base.values, strict=True)]
    fit_idx = _indices(ch, residual, t_burn, t_split)
    val_idx = _indices(ch, residual, t_split, T + 1.0)
    speed = float(np.median(data.speed))
    lib, limitations = build_library(plant, est_duration=t_split - t_burn, speed=speed,
                                     channel_fs=ch.fs[0], min_periods=cfg.min_periods)
    ctx = FitContext(driver, ch, plant, base, residual, t_burn, t_split, fit_idx)
    say(f"{len(lib)} candidates; simulating their signatures")
    t_sig = time.perf_counter()
    ready = []
    for c in lib:
        try:
            c.prepare(ctx)
        except (TrimError, SimulationDiverged) as err:
            limitations.append(f"{c.label} not tested: its model cannot be run on this "
                               f"record ({err})")
            continue
        c.columns = [np.nan_to_num(col) for col in c.columns]
        ready.append(c)
    lib = ready
    t_sig = time.perf_counter() - t_sig
    gap0 = _gap(ch, residual, fit_idx, val_idx, cfg.prediction_marks)
    lines = _line_nuisance(ch, base, plant, data, fit_idx)
    rng = np.random.default_rng(cfg.seed)
    steps: list[Step] = []
    current, cur_run, cur_res = plant, base, residual
    added: set[str] = set()
    first_analysis: Analysis | None = None
    t_boot = 0.0
    for _step in range(cfg.max_effects):
        t_step = time.perf_counter()
        active = [c for c in lib if c.label not in added]
        if not active:
            break
        ctx = FitContext(driver, ch, current, cur_run, cur_res, t_burn, t_split, fit_idx)
        raw = [r[i] for r, i in zip(cur_res, fit_idx, strict=True)]
        cols = {c.label: [col[i] for col, i in zip(c.columns, fit_idx, strict=True)]
                for c in active}
        kinds = {c.label: c.kind for c in active}
        npar = {c.label: c.n_params for c in active}
        nuis = nuisance_basis(raw, cols, lines)
        an = analyse(raw, fit_idx, cols, kinds, npar, cfg.max_ar_order, nuis)
        first_analysis = first_analysis or an
        tb = time.perf_counter()
        null = bootstrap_null(an, cols, kinds, npar, cfg.bootstrap, rng)
        t_boot += time.perf_counter() - tb
        scores = _decide(active, an, null, cfg)
        decision, best, runner, tied = name_effect(scores, cfg.margin)
        if decision == "none":
            steps.append(Step("none", "none", None, scores, wall_time=time.perf_counter()
                              - t_step))
            break
        if decision == "ambiguous":
            steps.append(Step("ambiguous", "ambiguous", None, scores, tied=tied,
                              delta_bic=best.delta_bic,
                              runner_up=(runner.label, runner.delta_bic),
                              wall_time=time.perf_counter() - t_step))
            break
        cand = next(c for c in active if c.label == best.label)
        say(f"step {len(steps) + 1}: {cand.label} (delta-BIC {best.delta_bic:.1f}); fitting")
        ctx.whitener = an.whitener
        est = cand.estimate(ctx)
        new_run = driver.run(est.plant)
        new_res = [m - v for m, v in zip(ch.measured, new_run.values, strict=True)]
        g_before = _gap(ch, cur_res, fit_idx, val_idx, cfg.prediction_marks)
        g_after = _gap(ch, new_res, fit_idx, val_idx, cfg.prediction_marks)
        scale = [max(float(np.std(nz)), 1e-300) for nz in an.noise]
        ss_b = sum(float(np.sum((r[v] - np.mean(r[f])) ** 2)) / s**2
                   for r, f, v, s in zip(cur_res, fit_idx, val_idx, scale, strict=True))
        ss_a = sum(float(np.sum((r[v] - np.mean(r[f])) ** 2)) / s**2
                   for r, f, v, s in zip(new_res, fit_idx, val_idx, scale, strict=True))
        left = None
        if cand.frequencies:
            freqs = (est.frequency,) if est.frequency else cand.frequencies
            if cand.effect == "doctor_blade" and est.frequency:
                freqs = tuple(m * est.frequency for m in (1, 2, 3))
            rv = [r[v] - np.mean(r[f]) for r, f, v in zip(new_res, fit_idx, val_idx,
                                                         strict=True)]
            tv = [t[v] for t, v in zip(ch.times, val_idx, strict=True)]
            ars = [fit_ar(r[f] - np.mean(r[f]), cfg.max_ar_order)
                   for r, f in zip(new_res, fit_idx, strict=True)]
            left = lines_left(rv, tv, ars, freqs, fit_duration=t_split - t_burn)
        contrib = _contributions(ch, cur_run, new_run, fit_idx, val_idx, plant)
        step = Step("added", cand.effect, cand.unit, scores, estimate=est,
                    delta_bic=best.delta_bic,
                    runner_up=None if runner is None else (runner.label, runner.delta_bic),
                    gap_before=g_before, gap_after=g_after, validated=bool(ss_a < ss_b),
                    lines_left=left, wall_time=time.perf_counter() - t_step,
                    gap_criterion=("prediction and simulation"
                                   if cand.effect in THRESHOLD_EFFECTS else "simulation"),
                    contribution=contrib)
        steps.append(step)
        why = _rejection(step)
        if why:
            # detected is not enough: an effect that does not shrink the held-out
            # gap, or that the sensors cannot see, is not named, and the plant
            # is left without it
            step.decision, step.rejected_because = "rejected", why
            limitations.append(f"{cand.label} was detected on the estimation part but is not "
                               f"named: {'; '.join(why)}; the loop stopped")
            break
        added.add(cand.label)
        if cand.effect in ("doctor_blade", "cylinder_eccentricity") and cand.kind == "linear":
            shared = [c.label for c in lib if c.effect == cand.effect and c.label not in added]
            if shared:
                added.update(shared)
                limitations.append(
                    f"{cand.effect} at other units not tested after step {len(steps)}: its "
                    "parameters are shared by every unit in the model (per-unit parameters "
                    "are needed to add it at a second unit)")
        current, cur_run, cur_res = est.plant, new_run, new_res
    named = [s for s in steps if s.decision == "added"]
    if named:
        first = named[0]
    elif steps and steps[0].decision == "ambiguous":
        first = steps[0]
    else:  # nothing detected, or the detected effect was rejected
        first = Step("none", "none", None, steps[0].candidates if steps else [])
    effect, unit = first.effect, first.unit
    params = first.estimate.parameters if first.estimate is not None else {}
    gap1 = _gap(ch, cur_res, fit_idx, val_idx, cfg.prediction_marks)
    res = DiagnosisResult(
        effect=effect, unit=unit, parameters=params, tied=first.tied,
        candidates=steps[0].candidates if steps else [], steps=steps, gap_before=gap0,
        gap_after=gap1, plant=current, original_plant=plant, limitations=limitations,
        notes=notes, config=cfg, source=data.source, timing={})
    res.resolution = _resolutions(ch, cur_res, fit_idx, val_idx, t_burn, plant)
    t_diag = time.perf_counter()
    if cfg.diagnostics and first_analysis is not None:
        _diagnostics(res, data, ch, residual, cur_res, fit_idx, val_idx, t_burn,
                     first_analysis, plant, speed, cfg, rng)
        res.unexplained = unexplained_findings(res.diagnostics_after, res.resolution)
    res.plots = {"times": ch.times, "names": ch.names, "units": ch.units,
                 "before": residual, "after": cur_res, "t_burn": t_burn, "t_split": t_split,
                 "fs": ch.fs, "speed": speed}
    res.timing = {"total": time.perf_counter() - wall0, "signatures": t_sig,
                  "bootstrap": t_boot, "diagnostics": time.perf_counter() - t_diag,
                  "simulations": float(driver.n_sims), "simulation_wall": driver.sim_time}
    return res


def _contributions(ch: Channels, before: ModelRun, after: ModelRun,
                   fit_idx: list[np.ndarray], val_idx: list[np.ndarray], plant: Plant
                   ) -> dict[str, Any]:
    """Per channel, the change an added effect makes to the model's output on
    the validation part, about its mean on the estimation part as the gap
    takes it (amplitude: sqrt(2) x that RMS, a sinusoid's), and what the
    plant's sensors resolve there."""
    out = {}
    for j, name in enumerate(ch.names):
        diff = after.values[j] - before.values[j]
        d = diff[val_idx[j]]
        d = d[np.isfinite(d)]
        if len(d) < 2:
            continue
        df = diff[fit_idx[j]]
        df = df[np.isfinite(df)]
        off = float(np.mean(df)) if len(df) else float(np.mean(d))
        res, source = sensor_resolution(ch.kinds[j], len(d), plant.sensor)
        amp = math.sqrt(2.0) * float(np.sqrt(np.mean((d - off) ** 2)))
        out[name] = {"amplitude": amp, "resolution": res, "unit": ch.units[j],
                     "resolved": bool(amp >= res), "resolution_source": source}
    return out


def _rejection(step: Step) -> list[str]:
    """Why a detected, fitted effect is not named (empty: it is)."""
    why = []
    if not step.validated:
        why.append("adding it does not reduce the residual on the validation part")
    c = step.contribution or {}
    if c and not any(v["resolved"] for v in c.values()):
        name = max(c, key=lambda k: c[k]["amplitude"] / max(c[k]["resolution"], 1e-300))
        v = c[name]
        scale, unit = (1e6, "um") if v["unit"] == "m" else (1.0, v["unit"])
        why.append(f"its fitted contribution is below what the sensors resolve in every "
                   f"channel (largest relative to it: {name}, {scale * v['amplitude']:.3g} "
                   f"{unit} against {scale * v['resolution']:.3g} {unit}, from "
                   f"{v['resolution_source']})")
    return why


def _resolutions(ch: Channels, residual: list[np.ndarray], fit_idx: list[np.ndarray],
                 val_idx: list[np.ndarray], t_burn: float, plant: Plant) -> dict[str, Any]:
    """What the sensors resolve per channel, on the validation part and on the
    whole record after the burn-in, with the final residual's RMS there."""
    out = {}
    for j, name in enumerate(ch.names):
        r = residual[j]
        vi = val_idx[j][np.isfinite(r[val_idx[j]])]
        n_all = int(np.sum((ch.times[j] >= t_burn) & np.isfinite(r)))
        if len(vi) < 2:
            continue
        res, source = sensor_resolution(ch.kinds[j], len(vi), plant.sensor)
        off = float(np.mean(r[fit_idx[j]])) if len(fit_idx[j]) else 0.0
        out[name] = {"resolution": res, "source": source, "unit": ch.units[j],
                     "resolution_record": sensor_resolution(ch.kinds[j], n_all,
                                                            plant.sensor)[0],
                     "residual_rms": float(np.sqrt(np.mean((r[vi] - off) ** 2)))}
    return out


def name_effect(scores: list[CandidateScore], margin: float
                ) -> tuple[str, CandidateScore | None, CandidateScore | None, list[str]]:
    """The naming rule: the best *detected* candidate, if every other candidate
    (detected or not) is at least ``margin`` BIC units worse.

    Returns
    -------
    (decision, best, runner_up, tied)
        decision is ``"named"``, ``"ambiguous"`` (``tied`` lists the candidates
        within ``margin`` of the best) or ``"none"`` (nothing detected).
    """
    det = [s for s in scores if s.detected]
    if not det:
        return "none", None, None, []
    best = min(det, key=lambda s: s.delta_bic)
    others = [s for s in scores if s.label != best.label]
    runner = min(others, key=lambda s: s.delta_bic) if others else None
    if runner is not None and runner.delta_bic - best.delta_bic < margin:
        tied = [s.label for s in sorted(scores, key=lambda s: s.delta_bic)
                if s.delta_bic - best.delta_bic < margin]
        return "ambiguous", best, runner, tied
    return "named", best, runner, []


def _decide(active: list[Candidate], an: Analysis, null: dict[str, np.ndarray],
            cfg: DiagnosisConfig) -> list[CandidateScore]:
    M = len(active)
    a = cfg.alpha / max(M, 1)
    out = []
    for c in active:
        s = an.scores[c.label]
        d = s.delta_bic
        nb = null[c.label]
        if c.kind in ("linear", "linear_pos"):
            pen = c.n_params * math.log(s.n)
            boot = pen - chi2_tail_threshold(pen - nb, a)
        else:
            boot = normal_tail_threshold(nb, a)
        thr = min(boot, cfg.min_delta_bic)
        p = float((1 + np.sum(nb <= d)) / (len(nb) + 1))
        out.append(CandidateScore(c.effect, c.unit, c.label, d, thr, bool(d < thr), p,
                                  c.n_params, c.kind, list(c.notes), threshold_bootstrap=boot,
                                  null_median=float(np.median(nb))))
    return out


def _diagnostics(res: DiagnosisResult, data: MeasuredData, ch: Channels,
                 before: list[np.ndarray], after: list[np.ndarray], fit_idx, val_idx,
                 t_burn: float, an: Analysis, plant: Plant, speed: float,
                 cfg: DiagnosisConfig, rng: np.random.Generator) -> None:
    kin = _kinematic(plant, speed)
    out_b, out_a = {}, {}
    n = data.n_units
    for j, name in enumerate(ch.names):
        t = ch.times[j]
        vi = val_idx[j]
        all_i = np.flatnonzero((t >= t_burn) & np.isfinite(before[j]) & np.isfinite(after[j]))
        if len(vi) < 40 or len(all_i) < 80:
            continue
        inputs = {"T_0": np.interp(t, data.t, data.tensions[0])}
        k = j + 1 if ch.kinds[j] == "tension" else j - n + 2
        for kk in (k, k + 1):
            if 2 <= kk <= n:
                inputs[f"dl_{kk}"] = np.interp(t, data.t, data.compensators[kk - 2])
        in_val = {key: u[vi] for key, u in inputs.items()}
        ar = an.whitener.ars[j]
        cal = calibrate(ar, len(vi), len(all_i), in_val, ch.fs[j], cfg.diagnostic_replicates,
                        rng, family=len(ch.names)) if cfg.diagnostic_replicates else None
        if cal is None:
            continue
        for tgt, series in ((out_b, before), (out_a, after)):
            r = series[j]
            off = float(np.mean(r[fit_idx[j]]))
            tgt[name] = channel_diagnostics(name, r[vi] - off, r[all_i] - off, t[all_i],
                                            in_val, ch.fs[j], cal, kin).to_json()
    res.diagnostics_before, res.diagnostics_after = out_b, out_a


# --------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------
def write_outputs(result: DiagnosisResult, out_dir: str | Path, *,
                  plant_text: str | None = None, report: bool = True) -> Path:
    """Write DIR/diagnosis.json, DIR/plant_updated.toml and DIR/index.html.

    Everything is written into a temporary folder beside ``out_dir`` and
    renamed into place at the end, so a failure leaves nothing half-written.
    An existing non-empty ``out_dir`` is refused: a user's files are never
    overwritten.

    Returns
    -------
    Path
        ``out_dir``.
    """
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutputExistsError(f"{out}: exists and is not an empty folder; refusing to "
                                "overwrite it (choose a new --out)")
    out.parent.mkdir(parents=True, exist_ok=True)
    header = [f"Augmented by regctl {__version__} diagnose from {result.source}:"]
    edits: list = []
    for s in result.added:
        header.append(f"  step: {s.effect}" + (f" at unit {s.unit}" if s.unit else "")
                      + ", " + ", ".join(f"{k} = {p.value:.6g}" for k, p
                                         in s.estimate.parameters.items()))
        edits += s.estimate.edits
    if not result.added:
        header.append(f"  no effect added (diagnosis: {result.effect})")
    text, how = updated_plant_text(result.original_plant, result.plant, edits, header,
                                   text=plant_text)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        doc = result.to_json()
        doc["plant_updated"] = {"file": "plant_updated.toml", "written_as": how}
        (tmp / "diagnosis.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        (tmp / "plant_updated.toml").write_text(text, encoding="utf-8")
        from ..plant import load_plant

        load_plant(tmp / "plant_updated.toml")  # loadable by every other command
        if report:
            from .report import write_report

            write_report(result, tmp / "index.html")
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
