"""``regctl experiment``: a compensator excitation a press can run, designed for
identification.

The plan is a periodic command u_2..u_N(t) [m] per compensator, a multisine
(seeded random phases, the lowest crest factor of :data:`PHASE_DRAWS` draws)
or a maximum-length PRBS, faded in over :data:`FADE_S`.  Every candidate is
reduced to its spectral lines (FFT of one period), and everything is computed
from the lines and the linearised press at the operating speed
(:func:`regctl.linearize.linearize`, exact delays):

* register excursion bound: sum over lines |G_{e_k,u}(f)| |c(f)| (the peak of
  a periodic signal is at most the sum of its line amplitudes), over every
  colour k; the plan is scaled so this bound equals the tolerance (times
  :data:`MARGIN`).  It is a worst-case bound on the steady periodic response
  of the linear model, not a probability;
* stroke: sum |c| (the command's peak) <= stroke x MARGIN; rate: sum 2 pi f
  |G_{dl,u}(f) c| <= rate x MARGIN (the servo's output rate);
* Fisher information of the chosen parameters: for an output o sampled at
  f_o with noise sd sigma_o over the duration T,
  F_ij = sum_o (f_o T / (2 sigma_o^2)) sum_lines Re(conj(dG_oi c) dG_oj c),
  with dG_i = d G / d log theta_i by finite differences of the linearisation.
  Outputs: the register marks (once per repeat, sensor mark noise) and the
  span tensions T_1..T_N (at the identification's ~5 Hz channel rate,
  load-cell noise as white).

D-optimal design: among the candidates (how the excursion budget is split
over three frequency bands, for a multisine; the clock period, for a PRBS) the
one with the largest log det F after scaling.  The sidecar reports every
candidate's D-efficiency (det F / det F_best)^(1/p), so the flat design's
distance from the optimum is stated.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .errors import DataFileError
from .identparams import DEFAULT_PARAMETERS, PARAMETERS, apply
from .plant import Plant

#: Fraction of each limit (tolerance, stroke, rate) the plan uses.
MARGIN = 0.8
#: Seconds over which the excitation fades in (raised cosine).
FADE_S = 5.0
#: Multisine phase draws (the lowest crest factor is kept).
PHASE_DRAWS = 20
#: Sample period of the plan [s].
PLAN_DT = 0.01
#: Frequency bands of the multisine candidates [Hz].
BANDS = ((0.02, 0.1), (0.1, 0.5), (0.5, 2.0))
#: Lines per band (log-spaced on the period's grid).
LINES_PER_BAND = 6
#: Relative step of the sensitivities.
SENS_STEP = 0.02
#: Highest frequency of the line sums [Hz] (the servo and spans attenuate beyond).
F_MAX = 20.0


@dataclass
class Plan:
    """A designed excitation.

    Attributes
    ----------
    t : numpy.ndarray
        Times [s] (step :data:`PLAN_DT`).
    u : numpy.ndarray
        Commands u_2..u_N [m], shape (N - 1, len(t)).
    info : dict
        The sidecar document.
    """

    t: np.ndarray
    u: np.ndarray
    info: dict[str, Any]

    def commands(self):
        """``u(t)`` for :meth:`regctl.simulate.Simulator.run` (linear interpolation)."""
        t, u = self.t, self.u

        def f(tm: np.ndarray) -> np.ndarray:
            return np.array([np.interp(tm, t, row, right=0.0) for row in u])

        return f

    def write(self, path: str | Path) -> tuple[Path, Path]:
        """Write PATH (CSV: t, u_2..u_N in SI units) and PATH.json, atomically."""
        from .fileio import atomic_write_many

        path = Path(path)
        side = path.with_suffix(".json")
        n = self.u.shape[0]

        def csv(f) -> None:
            f.write(",".join(["t"] + [f"u_{k}" for k in range(2, n + 2)]) + "\n")
            for i, ti in enumerate(self.t):
                f.write(f"{ti:.6f}," + ",".join(f"{x:.6e}" for x in self.u[:, i]) + "\n")

        atomic_write_many({path: csv,
                           side: lambda f: f.write(json.dumps(self.info, indent=1) + "\n")})
        return path, side


def read_plan(path: str | Path, plant: Plant) -> Plan:
    """Read a plan CSV (t, u_2..u_N [m]) for playback by ``regctl simulate --commands``.

    Raises
    ------
    DataFileError
        Missing columns, non-numeric cells, times not increasing, commands
        beyond the plant's stroke.
    """
    import csv

    p = Path(path)
    try:
        with open(p, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as err:
        raise DataFileError(f"{p}: cannot read the command plan: {err}") from err
    if not rows:
        raise DataFileError(f"{p}: empty file: expected a header t,u_2..u_N")
    head = [h.strip() for h in rows[0]]
    need = ["t"] + [f"u_{k}" for k in range(2, plant.n_units + 1)]
    missing = [c for c in need if c not in head]
    if missing:
        raise DataFileError(f"{p}: missing column '{missing[0]}': a command plan for the "
                            f"{plant.n_units}-unit press {plant.name} needs "
                            f"{', '.join(need)} (seconds, metres)")
    idx = [head.index(c) for c in need]
    vals = np.empty((len(rows) - 1, len(need)))
    for r, row in enumerate(rows[1:]):
        for j, i in enumerate(idx):
            try:
                vals[r, j] = float(row[i])
            except (ValueError, IndexError):
                raise DataFileError(f"{p}: data row {r + 1}, column '{need[j]}': expected a "
                                    f"number, found {row[i] if i < len(row) else 'nothing'!r}"
                                    ) from None
    if len(vals) < 2:
        raise DataFileError(f"{p}: expected at least 2 data rows, found {len(vals)}")
    if not np.all(np.isfinite(vals)):
        raise DataFileError(f"{p}: a non-finite value in the plan")
    if np.any(np.diff(vals[:, 0]) <= 0):
        raise DataFileError(f"{p}: column 't': expected increasing times")
    for j, k in enumerate(range(2, plant.n_units + 1)):
        stroke = plant.unit(k - 1).compensator_stroke
        peak = float(np.max(np.abs(vals[:, j + 1])))
        if peak > stroke:
            raise DataFileError(f"{p}: column 'u_{k}': peak command {peak:.4g} m exceeds the "
                                f"compensator stroke {stroke:.4g} m of {plant.name}")
    return Plan(vals[:, 0], vals[:, 1:].T, {})


# --------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------
def _mls(m: int) -> np.ndarray:
    """Maximum-length sequence of 2^m - 1 chips (+-1) from a Fibonacci LFSR."""
    taps = {5: (5, 3), 6: (6, 5), 7: (7, 6), 8: (8, 6, 5, 4), 9: (9, 5), 10: (10, 7),
            11: (11, 9), 12: (12, 11, 10, 4)}[m]
    state = [1] * m
    out = np.empty(2**m - 1)
    for i in range(len(out)):
        out[i] = 1.0 if state[-1] else -1.0
        fb = 0
        for t in taps:
            fb ^= state[t - 1]
        state = [fb] + state[:-1]
    return out


def _lines(u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One period's spectral lines: frequencies [Hz] and complex amplitudes per
    compensator (shape (n_comp, n_lines)), u = sum Re(c e^{j 2 pi f t})."""
    n = u.shape[1]
    X = np.fft.rfft(u, axis=1) / n
    f = np.fft.rfftfreq(n, dt)
    c = 2.0 * X
    keep = (f > 0) & (f <= F_MAX)
    c = c[:, keep]
    f = f[keep]
    strong = np.max(np.abs(c), axis=0) > 1e-9 * np.max(np.abs(c))
    return f[strong], c[:, strong]


def _multisine(weights: Sequence[float], n_comp: int, period: float,
               rng: np.random.Generator, bands: Sequence[tuple[float, float]] = BANDS
               ) -> np.ndarray:
    """Unit-scale multisine, one period sampled at PLAN_DT, per compensator."""
    n = int(round(period / PLAN_DT))
    t = np.arange(n) * PLAN_DT
    df = 1.0 / period
    freqs, amps = [], []
    for w, (lo, hi) in zip(weights, bands, strict=True):
        if w <= 0:
            continue
        k = np.unique(np.round(np.geomspace(max(lo, df), hi, LINES_PER_BAND * n_comp) / df))
        k = k[k >= 1].astype(int)
        freqs += list(k * df)
        amps += [w / len(k)] * len(k)
    freqs, amps = np.array(freqs), np.array(amps)
    best, crest = None, math.inf
    for _ in range(PHASE_DRAWS):
        ph = rng.uniform(0, 2 * math.pi, len(freqs))
        u = np.zeros((n_comp, n))
        for i, (f, a, p) in enumerate(zip(freqs, amps, ph, strict=True)):
            u[i % n_comp] += n_comp * a * np.cos(2 * math.pi * f * t + p)
        cf = float(np.max(np.abs(u)) / max(np.sqrt(np.mean(u**2)), 1e-300))
        if cf < crest:
            best, crest = u, cf
    assert best is not None
    return best


def _prbs(clock: float, n_comp: int, duration: float, rng: np.random.Generator
          ) -> tuple[np.ndarray, float]:
    """Unit PRBS per compensator (shifted copies of one MLS), one period."""
    m = 5
    while m < 12 and (2 ** (m + 1) - 1) * clock <= duration / 2:
        m += 1
    seq = _mls(m)
    chips = max(1, int(round(clock / PLAN_DT)))
    period = len(seq) * chips * PLAN_DT
    shift = int(rng.integers(0, len(seq)))
    u = np.array([np.repeat(np.roll(seq, shift + i * len(seq) // max(n_comp, 1)), chips)
                  for i in range(n_comp)])
    return u, period


# --------------------------------------------------------------------------
# Design
# --------------------------------------------------------------------------
class _Model:
    """Frequency responses of the linearised press and their sensitivities."""

    def __init__(self, plant: Plant, speed: float, names: Sequence[str]):
        from .linearize import linearize

        self.plant, self.speed, self.names = plant, speed, list(names)
        lp = linearize(plant, speed, pade=4)
        n = plant.n_units
        self.u_idx = [lp.inputs.index(f"u_{k}") for k in range(2, n + 1)]
        self.e_idx = [lp.outputs.index(f"e_{k}") for k in range(2, n + 1)]
        self.T_idx = [lp.outputs.index(f"T_{j}") for j in range(1, n + 1)]
        self.dl_idx = [lp.outputs.index(f"dl_{k}") for k in range(2, n + 1)]
        self.lp = lp
        self.perturbed = []
        for nm in self.names:
            v = PARAMETERS[nm].get(plant)
            self.perturbed.append(linearize(apply(plant, {nm: v * (1 + SENS_STEP)}), speed,
                                            pade=4))
        f_mark = speed / min(u.circumference for u in plant.units)
        f_rev = max(plant.line.max_speed / u.circumference for u in plant.units)
        self.f_tension = max(5.0, 4.0 * f_rev)
        self.f_mark = f_mark

    def responses(self, f: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        w = 2 * math.pi * f
        G = self.lp.exact.frequency_response(w)
        dG = [(p.exact.frequency_response(w) - G) / math.log1p(SENS_STEP)
              for p in self.perturbed]
        return G, dG


def _evaluate(model: _Model, f: np.ndarray, c: np.ndarray, tol: float, duration: float
              ) -> dict[str, Any]:
    """Scale for the limits and compute the Fisher information of lines (f, c)."""
    pl = model.plant
    G, dG = model.responses(f)
    n_comp = c.shape[0]
    exc = [sum(np.sum(np.abs(G[e, model.u_idx[i]] * c[i])) for i in range(n_comp))
           for e in model.e_idx]
    peak = [float(np.sum(np.abs(c[i]))) for i in range(n_comp)]
    rate = [float(np.sum(2 * math.pi * f * np.abs(G[model.dl_idx[i], model.u_idx[i]] * c[i])))
            for i in range(n_comp)]
    scales = [MARGIN * tol / max(max(exc), 1e-300)]
    what = ["register tolerance"]
    for i in range(n_comp):
        u = pl.unit(i + 1)
        scales += [MARGIN * u.compensator_stroke / max(peak[i], 1e-300),
                   MARGIN * u.compensator_rate / max(rate[i], 1e-300)]
        what += [f"stroke of compensator {i + 2}", f"rate of compensator {i + 2}"]
    j = int(np.argmin(scales))
    s = scales[j]
    p = len(model.names)
    F = np.zeros((p, p))
    outs = ([(o, model.f_mark, max(pl.sensor.mark_noise, 1e-7)) for o in model.e_idx]
            + [(o, model.f_tension, max(pl.sensor.tension_noise, 0.1)) for o in model.T_idx])
    for o, fs, sig in outs:
        w = fs * duration / (2 * sig**2)
        S = np.array([sum(dG[i][o, model.u_idx[k]] * c[k] * s for k in range(n_comp))
                      for i in range(p)])  # (p, n_lines)
        F += w * np.real(S.conj() @ S.T)
    sign, logdet = np.linalg.slogdet(F)
    return {"scale": s, "limited_by": what[j], "fisher": F,
            "logdet": float(logdet) if sign > 0 else -math.inf,
            "excursion_bound_m": [float(x * s) for x in exc],
            "command_peak_m": [x * s for x in peak],
            "servo_rate_bound_m_s": [x * s for x in rate]}


def design_experiment(plant: Plant, *, duration: float = 300.0, tolerance: float = 50e-6,
                      seed: int = 0, signal: str = "multisine",
                      parameters: Sequence[str] = DEFAULT_PARAMETERS,
                      speed: float | None = None, max_frequency: float | None = None) -> Plan:
    """D-optimal compensator excitation (see module docstring).

    Parameters
    ----------
    plant : Plant
    duration : float
        Plan length [s].
    tolerance : float
        Register excursion allowed [m] (SI; the CLI takes um).
    seed : int
        Seed of the phases (multisine) or the sequence shift (PRBS).
    signal : {"multisine", "prbs"}
    parameters : sequence of str
        Parameters the Fisher information is computed for.
    speed : float, optional
        Operating speed [m/s] (default: nominal).
    max_frequency : float, optional
        Highest excitation frequency [Hz] (multisine bands are cut there; a
        PRBS clock is at least 1 / max_frequency).  For a servo or PLC that
        cannot follow faster commands.

    Returns
    -------
    Plan
    """
    if signal not in ("multisine", "prbs"):
        raise ValueError(f"--signal {signal!r}: expected multisine or prbs")
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"--duration {duration!r}: expected a positive time in s")
    if not (tolerance > 0 and math.isfinite(tolerance)):
        raise ValueError(f"--tolerance {tolerance!r}: expected a positive register tolerance")
    for nm in parameters:
        if nm not in PARAMETERS:
            raise ValueError(f"unknown parameter '{nm}'; known: {', '.join(PARAMETERS)}")
    v = plant.line.nominal_speed if speed is None else float(speed)
    plant.check_speed(v, "operating speed")
    rng = np.random.default_rng(seed)
    model = _Model(plant, v, parameters)
    n_comp = plant.n_units - 1
    period = duration / max(1, int(duration // 120.0))  # 1/period: frequency resolution
    cands = []
    fmax = math.inf if max_frequency is None else float(max_frequency)
    if not fmax > 2.0 / period:
        raise ValueError(f"--max-frequency {max_frequency!r}: expected a frequency above "
                         f"{2.0 / period:.3g} Hz (two lines of the plan's {period:g} s period)")
    if signal == "multisine":
        bands = [(lo, min(hi, fmax)) for lo, hi in BANDS if lo < fmax]
        grid = [w for w in itertools.product(range(4), repeat=len(bands)) if sum(w) == 3]
        for w in grid:
            wt = tuple(x / 3 for x in w)
            u = _multisine(wt, n_comp, period, np.random.default_rng([seed, *w]), bands)
            cands.append(({"band_weights": dict(zip([f"{a:g}-{b:g} Hz" for a, b in bands],
                                                    wt, strict=True))}, u, period))
    else:
        f_c = max(u.compensator_bandwidth for u in plant.units) / (2 * math.pi)
        for clock in (0.25 / f_c, 1.0 / f_c, 4.0 / f_c, 16.0 / f_c):
            clock = max(PLAN_DT, round(clock / PLAN_DT) * PLAN_DT, 1.0 / fmax)
            u, per = _prbs(clock, n_comp, duration, rng)
            cands.append(({"clock_s": clock}, u, per))
    results = []
    for desc, u, per in cands:
        f, c = _lines(u, PLAN_DT)
        ev = _evaluate(model, f, c, tolerance, duration)
        results.append((desc, u, per, ev))
    best = max(range(len(results)), key=lambda i: results[i][3]["logdet"])
    p = len(parameters)
    ld_best = results[best][3]["logdet"]
    table = []
    for desc, _, per, ev in results:
        eff = math.exp((ev["logdet"] - ld_best) / p) if math.isfinite(ev["logdet"]) else 0.0
        table.append({**desc, "period_s": per, "d_efficiency": eff,
                      "limited_by": ev["limited_by"]})
    desc, u1, per, ev = results[best]
    n = int(round(duration / PLAN_DT)) + 1
    t = np.arange(n) * PLAN_DT
    reps = int(math.ceil(n / u1.shape[1]))
    u = np.tile(u1, reps)[:, :n] * ev["scale"]
    fade = np.clip(t / FADE_S, 0, 1)
    u = u * (0.5 - 0.5 * np.cos(math.pi * fade))
    u[:, -1] = 0.0
    F = ev["fisher"]
    with np.errstate(invalid="ignore"):
        cov = np.linalg.pinv(F)
    pred_sd = np.sqrt(np.maximum(np.diag(cov), 0))
    info = {
        "kind": "regctl experiment plan", "regctl": __version__, "plant": plant.source,
        "plant_name": plant.name, "fingerprint": plant.fingerprint(), "seed": seed,
        "signal": signal, "duration_s": duration, "period_s": per, "sample_period_s": PLAN_DT,
        "operating_speed_m_s": v, "columns": {"t": "s", **{f"u_{k}": "m" for k in
                                                            range(2, plant.n_units + 1)}},
        "identifies": list(parameters),
        "design": {"criterion": "D-optimal (log det of the Fisher information of the "
                                "linearised press at the operating speed, log parameters)",
                   "chosen": desc, "candidates": table, "margin": MARGIN},
        "predicted_log_sd": dict(zip(parameters, (float(x) for x in pred_sd), strict=True)),
        "tolerance_m": tolerance,
        "predicted_register_excursion_m": {f"e_{k}": x for k, x in
                                           zip(range(2, plant.n_units + 1),
                                               ev["excursion_bound_m"], strict=True)},
        "excursion_note": "worst-case bound (sum of line amplitudes x |G|) on the steady "
                          "periodic register response of the linear model, at the operating "
                          "speed; not a probability; disturbances (doctor blade, tension "
                          "noise) come on top",
        "limits": {f"u_{k}": {"stroke_m": plant.unit(k - 1).compensator_stroke,
                              "rate_m_s": plant.unit(k - 1).compensator_rate,
                              "command_peak_m": float(np.max(np.abs(u[k - 2]))),
                              "servo_rate_bound_m_s": ev["servo_rate_bound_m_s"][k - 2]}
                   for k in range(2, plant.n_units + 1)},
        "limited_by": ev["limited_by"],
        "max_frequency_hz": max_frequency,
        "playback": "regctl simulate --plant PLANT --commands PLAN.csv --duration "
                    f"{duration:g}; a PLC plays u_k at {PLAN_DT:g} s",
    }
    return Plan(t, u, info)
