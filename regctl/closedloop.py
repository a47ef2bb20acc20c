"""Closed-loop validation: every design x scenario x speed on the nonlinear press.

:func:`compare` runs each strategy (and ``open-loop``: compensators held
still) through the standard scenarios at low, nominal and maximum speed and
tabulates, per colour, peak and RMS registration error, settling time,
compensator travel and rate used, and limit violations.  Independent runs go
to a process pool (one worker per core).
"""

from __future__ import annotations

import csv
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .design.engine import controller_from_gains, load_gains  # noqa: F401
from .fileio import atomic_write_many
from .metrics import scenario_onset, unit_metrics
from .plant import Plant
from .progress import Progress
from .scenarios import Scenario, get_scenario
from .simulate import Simulator

STANDARD_SCENARIOS = ("steady", "speed-ramp", "tension-step", "tension-noise", "splice",
                      "mark-dropout")

HARRIS_SUFFIX = " (blade off)"

COLUMNS = ("strategy", "scenario", "speed", "unit", "peak_error", "rms_error", "settling_time",
           "travel", "max_rate", "violations", "variance", "fallbacks", "linear_peak_error",
           "linear_rms_error")

_LINEAR_CACHE: dict = {}


def _linear_plant(plant: Plant, speed: float):
    from .linearize import linearize

    key = (plant.fingerprint(), speed)
    if key not in _LINEAR_CACHE:
        _LINEAR_CACHE[key] = linearize(plant, speed, per_repeat=True)
    return _LINEAR_CACHE[key]


def load_controller(path, plant: Plant):
    """``regctl simulate --controller GAINS.json``."""
    from .design import strategies  # noqa: F401 - registers the strategies
    from .design.engine import load_controller as _load

    return _load(path, plant)


def default_speeds(plant: Plant) -> tuple[float, float, float]:
    """Low (40 % of max, where the speed ramp starts), nominal and maximum."""
    lo = max(plant.line.min_speed, 0.4 * plant.line.max_speed)
    return (lo, plant.line.nominal_speed, plant.line.max_speed)


def at_speed(scenario: Scenario, plant: Plant, speed: float) -> Scenario:
    """The scenario run at ``speed`` (the ramp always spans its own range)."""
    if scenario.ramp_to is not None:
        return scenario
    return replace(scenario, speed=speed / plant.line.max_speed)


@dataclass(frozen=True)
class Job:
    strategy: str
    doc: dict | None
    scenario: str
    speed: float
    seed: int
    duration: float | None
    harris: bool = False  #: tension-noise with the doctor blade off (Harris index)


def run_rows(plant: Plant, job: Job, res, ctrl, sc: Scenario, lp=None) -> list[dict]:
    """Table rows of one finished run: metrics per colour, the linear
    prediction of the same loop (when the scenario is linear) and, for the
    Harris run, the variance at the mark instants.

    ``plant`` is the plant the run used; ``lp`` the linear plant at the
    job's speed (default: linearised and cached here).
    """
    from .linear_sim import linear_metrics, representable, run_linear

    onset = scenario_onset(sc)
    fallbacks = int(getattr(ctrl, "fallbacks", 0)) if ctrl is not None else 0
    lin = None
    if representable(sc) and not job.harris:
        ctrl_lin = None if job.doc is None else controller_from_gains(job.doc, plant)
        lp = _linear_plant(plant, job.speed) if lp is None else lp
        lin = run_linear(lp, plant, sc, ctrl_lin, seed=job.seed, duration=job.duration)
    rows = []
    name = job.scenario + (HARRIS_SUFFIX if job.harris else "")
    for k in range(2, plant.n_units + 1):
        m = unit_metrics(res, k, onset=onset)
        row = {"strategy": job.strategy, "scenario": name,
               "speed": job.speed if sc.ramp_to is None else float("nan"), **m.to_dict(),
               "fallbacks": fallbacks}
        if lin is not None:
            lm = linear_metrics(lin, k, onset)
            row["linear_peak_error"] = lm["peak_error"]
            row["linear_rms_error"] = lm["rms_error"]
        else:
            row["linear_peak_error"] = row["linear_rms_error"] = float("nan")
        if job.harris:
            # variance of the true error at the register-mark instants after
            # the first 20 s (the sampled process the bound is about)
            tk = res.marks[k][0]
            tk = tk[tk > 20.0]
            ek = np.interp(tk, res.t, res.signals[f"etrue_{k}"])
            row["variance"] = float(np.var(ek)) if len(ek) > 2 else float("nan")
        rows.append(row)
    return rows


def job_setup(plant: Plant, job: Job):
    """(plant, scenario, controller) of a job (the Harris run has the blade off)."""
    from .design import strategies  # noqa: F401

    if job.harris:
        plant = plant.with_effect("doctor_blade", enabled=False)
    sc = at_speed(get_scenario(job.scenario), plant, job.speed)
    ctrl = None if job.doc is None else controller_from_gains(job.doc, plant)
    return plant, sc, ctrl


def _run(args) -> list[dict]:
    plant, job = args
    plant, sc, ctrl = job_setup(plant, job)
    res = Simulator(plant).run(sc, controller=ctrl, seed=job.seed, duration=job.duration)
    return run_rows(plant, job, res, ctrl, sc)


def compare(plant: Plant, docs: dict[str, dict], *, scenarios=STANDARD_SCENARIOS,
            speeds=None, seed: int = 0, duration: float | None = None, workers: int | None = None,
            progress: bool = False) -> list[dict]:
    """Rows of the comparison table (one per strategy x scenario x speed x unit)."""
    speeds = tuple(default_speeds(plant) if speeds is None else speeds)
    jobs = []
    for name, doc in [("open-loop", None), *docs.items()]:
        for sc in scenarios:
            sc_speeds = (plant.line.nominal_speed,) if get_scenario(sc).ramp_to is not None \
                else speeds
            for v in sc_speeds:
                jobs.append(Job(name, doc, sc, v, seed, duration))
        if "tension-noise" in scenarios:
            jobs.append(Job(name, doc, "tension-noise", plant.line.nominal_speed, seed, None,
                            harris=True))
    workers = workers or min(os.cpu_count() or 1, 2)
    bar = Progress(len(jobs), "closed-loop runs", enabled=progress)
    rows: list[dict] = []
    if workers <= 1:
        for i, j in enumerate(jobs):
            rows += _run((plant, j))
            bar.update(i + 1)
    else:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for i, r in enumerate(ex.map(_run, [(plant, j) for j in jobs])):
                rows += r
                bar.update(i + 1)
    bar.close()
    return rows


def write_comparison(rows: list[dict], folder: str | Path, extra: dict | None = None) -> None:
    """DIR/comparison.csv and DIR/comparison.json (SI units), written together."""
    folder = Path(folder)
    cols = list(COLUMNS)

    def w_csv(f):
        wr = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        wr.writeheader()
        for r in rows:
            wr.writerow({c: _fmt(r.get(c)) for c in cols})

    units = {"speed": "m/s", "peak_error": "m", "rms_error": "m", "settling_time": "s",
             "travel": "m", "max_rate": "m/s", "violations": "count", "variance": "m^2",
             "fallbacks": "count", "linear_peak_error": "m", "linear_rms_error": "m"}
    payload = {"columns": cols, "units": units, "rows": [_clean(r) for r in rows],
               **(extra or {})}
    atomic_write_many({folder / "comparison.csv": w_csv,
                       folder / "comparison.json":
                           lambda f: f.write(json.dumps(payload, indent=1) + "\n")})


def _fmt(v):
    if isinstance(v, float):
        return "" if not np.isfinite(v) and np.isnan(v) else f"{v:.6g}"
    return v


def _clean(r: dict) -> dict:
    out = {}
    for k, v in r.items():
        if isinstance(v, (float, np.floating)):
            v = float(v)
            out[k] = v if np.isfinite(v) else (None if np.isnan(v) else str(v))
        elif isinstance(v, np.integer):
            out[k] = int(v)
        else:
            out[k] = v
    return out


# --------------------------------------------------------------------------
# Minimum-variance bound and Harris index (tension-noise scenario)
# --------------------------------------------------------------------------
def minimum_variance_bound(plant: Plant, speed: float, *, rms_rel: float = 0.01,
                           corner_hz: float = 0.2, lp=None) -> dict[int, dict]:
    """Harris (1989) minimum-variance bound of every colour under the
    ``tension-noise`` disturbance, from the delay-augmented plant.

    The infeed-tension set-point noise of the scenario (AR(1), corner
    ``corner_hz``, stationary RMS ``rms_rel`` of the set-point) is written as
    white noise w of unit variance through the AR(1) filter and the plant's
    T_infeed -> e_k channel, sampled once per repeat: e_k = psi(q) w.  With
    d the delay of the compensator channel u_k -> e_k, no controller
    achieves a variance below sum_{i<d} psi_i^2.

    Which d: the compensator's first Markov parameter is non-zero (eq 3 makes
    the span strain react at once, eq 1 turns that into an immediate,
    *wrong-way* register change), so the plant is non-minimum-phase and the
    d = 1 bound (zero) is not attainable by any stable controller.  The
    delay used is that of the compensator's lasting, right-signed effect: the
    web that passed the compensator reaches cylinder k after tau_2, so
    d = ceil(tau_2 / Ts).  Both delays are reported.
    """
    from .linearize import linearize

    if lp is None:
        lp = linearize(plant, speed, per_repeat=True)
    Ts = lp.dt
    a = float(np.exp(-2 * np.pi * corner_hz * Ts))
    sigma = rms_rel * plant.line.infeed_tension
    out = {}
    n_imp = 400
    for k in range(2, plant.n_units + 1):
        g = lp.subsystem(["T_infeed"], [f"e_{k}"])
        u = lp.subsystem([f"u_{k}"], [f"e_{k}"])
        # Markov parameters of u_k -> e_k (delay d)
        A, B, C = (np.asarray(M) for M in (u.A, u.B, u.C))
        mk, x = [], B[:, 0].copy()
        for _ in range(50):
            mk.append(float(C[0] @ x))
            x = A @ x
        mk = np.abs(np.array(mk))
        d_first = int(np.argmax(mk > 1e-6 * mk.max())) + 1  # strictly proper: first at z^-1
        d = max(d_first, int(np.ceil(lp.delay(k).tau2_samples - 1e-9)))
        # psi: impulse response of AR(1) -> plant
        A, B, C = (np.asarray(M) for M in (g.A, g.B, g.C))
        x = np.zeros(A.shape[0])
        dist = 0.0
        psi = []
        b = np.sqrt(1 - a * a) * sigma
        for i in range(n_imp):
            dist = a * dist + (b if i == 0 else 0.0)
            psi.append(float(C[0] @ x))
            x = A @ x + B[:, 0] * dist
        psi = np.array(psi)
        out[k] = {"delay_samples": d, "first_response_samples": d_first,
                  "mv_variance": float(np.sum(psi[:d] ** 2)),
                  "open_loop_variance": float(np.sum(psi**2)), "sample_time_s": Ts}
    return out


def harris_table(rows: list[dict], plant: Plant, speed: float, mv: dict[int, dict]
                 ) -> list[dict]:
    """Harris index per strategy and colour at ``speed``: the variance of the
    register error at the mark instants on ``tension-noise`` with the doctor
    blade off (so that only the stochastic disturbance the bound is about,
    plus sensor noise fed back by the controller, remains) over the
    minimum-variance bound.  Open loop it should match the linear plant's
    own open-loop variance (reported beside it)."""
    out = []
    by = {(r["strategy"], r["scenario"], r["unit"]): r for r in rows}
    strategies = sorted({r["strategy"] for r in rows})
    for s in strategies:
        for k in range(2, plant.n_units + 1):
            tn = by.get((s, "tension-noise" + HARRIS_SUFFIX, k))
            if tn is None:
                continue
            var = tn["variance"]
            bound = mv[k]["mv_variance"]
            out.append({"strategy": s, "unit": k, "speed": speed, "variance": var,
                        "mv_bound": bound, "linear_open_loop_variance":
                            mv[k]["open_loop_variance"],
                        "harris_index": var / bound if bound > 0 else float("inf"),
                        "delay_samples": mv[k]["delay_samples"]})
    return out


def targets(rows: list[dict]) -> dict:
    """The issue's targets, computed from the table: mean peak error over
    colours per strategy on ``tension-step`` and ``speed-ramp`` (at every
    speed run), the reduction of the best coupled design against open loop,
    whether it beats PID, and limit violations per strategy."""
    out: dict = {"peak_reduction": {}, "violations": {}}
    strategies = sorted({r["strategy"] for r in rows})
    for sc in ("tension-step", "speed-ramp"):
        means = {}
        for s in strategies:
            vals = [r["peak_error"] for r in rows if r["strategy"] == s and r["scenario"] == sc]
            if vals:
                means[s] = float(np.mean(vals))
        if "open-loop" not in means:
            continue
        coupled = {s: v for s, v in means.items() if s.startswith(("lqr", "mpc"))}
        entry = {"mean_peak_error_m": means}
        if coupled:
            best = min(coupled, key=coupled.get)
            entry["best_coupled"] = best
            entry["reduction_vs_open_loop"] = 1.0 - coupled[best] / means["open-loop"]
            entry["meets_50_percent"] = entry["reduction_vs_open_loop"] >= 0.5
            if "pid" in means:
                entry["beats_pid"] = coupled[best] < means["pid"]
        out["peak_reduction"][sc] = entry
    for s in strategies:
        out["violations"][s] = int(sum(r["violations"] for r in rows if r["strategy"] == s))
    return out
