"""Closed-loop validation: every design x scenario x speed on the nonlinear press.

:func:`compare` runs each strategy (and ``open-loop``: compensators held
still) through the standard scenarios at low, nominal and maximum speed and
tabulates, per colour, peak and RMS registration error, settling time,
compensator travel and rate used, and limit violations.  Independent runs go
to a process pool (one worker per core).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import __version__
from .confidence import LEVEL, Estimate, seeds_needed, t_interval
from .design.engine import controller_from_gains, load_gains  # noqa: F401
from .fileio import atomic_write_many
from .harris import harris_table, minimum_variance_bound  # noqa: F401 - part of this API
from .metrics import scenario_onset, span_tension_metrics, unit_metrics
from .plant import Plant
from .progress import Progress
from .scenarios import Scenario, get_scenario
from .simulate import Simulator

STANDARD_SCENARIOS = ("steady", "speed-ramp", "tension-step", "tension-noise", "splice",
                      "mark-dropout")

HARRIS_SUFFIX = " (blade off)"


def bound_suffix(blades: str | None) -> str:
    """What a ramp-bound run adds to its scenario's name: the blades'
    condition (``" (blades off)"``, ``" (blades drag)"``), or nothing."""
    return "" if blades is None else f" (blades {blades})"

COLUMNS = ("strategy", "scenario", "speed", "unit", "seed", "peak_error", "rms_error",
           "settling_time", "travel", "max_rate", "violations", "variance", "fallbacks",
           "linear_peak_error", "linear_rms_error", "press_model", "stroke_peak",
           "tension_std", "tension_std_behind")

#: Print repeats every run is preceded by, at the scenario's initial
#: conditions with the controller running (cut off before scoring): a
#: register controller on a press runs continuously, so a disturbance meets
#: a loop whose estimator has settled (e.g. locked onto the doctor-blade
#: phase), not one just switched on.  60 repeats: the coupled designs'
#: Kalman filters settle in ~50 (measured on press8).
WARMUP_REPEATS = 60

def load_controller(path, plant: Plant, *, allow_other_plant: bool = False):
    """``regctl simulate --controller GAINS.json`` (checked in full:
    :mod:`regctl.design.gainsfile`)."""
    from .design import strategies  # noqa: F401 - registers the strategies
    from .design.engine import load_controller as _load

    return _load(path, plant, allow_other_plant=allow_other_plant)


def load_checked_controller(path, plant: Plant, *, allow_other_plant: bool = False):
    """``(controller, GainsFile)``: :func:`load_controller` with what was read."""
    from .design import strategies  # noqa: F401 - registers the strategies
    from .design.engine import load_checked_controller as _load

    return _load(path, plant, allow_other_plant=allow_other_plant)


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
    warmup: float | None = None  #: s before t = 0; None: WARMUP_REPEATS at the initial speed
    #: the scenario itself when it is a user's (a scenario file), else None: built-in
    user: Scenario | None = None
    #: the doctor blades' condition of a ramp-bound run ("off" or "drag",
    #: :func:`regctl.rampbound.condition_plant`); None: as the plant has them
    blades: str | None = None


def warmup_time(plant: Plant, sc: Scenario, warmup: float | None) -> float:
    """Warm-up of a run [s]: ``warmup`` or :data:`WARMUP_REPEATS` repeats of
    cylinder 1 at the scenario's initial speed."""
    if warmup is not None:
        return float(warmup)
    return WARMUP_REPEATS * plant.unit(1).circumference / sc.initial_speed(plant)


def run_rows(plant: Plant, job: Job, res, ctrl, sc: Scenario, lp=None) -> list[dict]:
    """Table rows of one finished run: metrics per colour, the linear
    prediction of the same loop (not for the Harris run) and, for the
    Harris run, the variance at the mark instants.

    ``plant`` is the plant the run used; ``lp`` the linear plant at the
    job's speed (default: linearised and cached here).
    """
    from .linear_sim import linear_metrics, run_linear

    onset = scenario_onset(sc)
    fallbacks = int(getattr(ctrl, "fallbacks", 0)) if ctrl is not None else 0
    lin = None
    if not job.harris:
        ctrl_lin = None if job.doc is None else controller_from_gains(job.doc, plant)
        if lp is None:
            from .linearize import per_repeat_plant

            lp = per_repeat_plant(plant, job.speed)
        lin = run_linear(lp, plant, sc, ctrl_lin, seed=job.seed, duration=job.duration,
                         warmup=warmup_time(plant, sc, job.warmup))
    rows = []
    name = job.scenario + (HARRIS_SUFFIX if job.harris else "") + bound_suffix(job.blades)
    for k in range(2, plant.n_units + 1):
        m = unit_metrics(res, k, onset=onset)
        row = {"strategy": job.strategy, "scenario": name,
               "speed": job.speed if sc.ramp_to is None else float("nan"), **m.to_dict(),
               "seed": job.seed, "fallbacks": fallbacks, **span_tension_metrics(res, k)}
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
    if job.blades is not None:
        from .rampbound import condition_plant

        plant = condition_plant(plant, job.blades)
    sc = at_speed(job.user or get_scenario(job.scenario), plant, job.speed)
    ctrl = None if job.doc is None else controller_from_gains(job.doc, plant)
    return plant, sc, ctrl


def _run(args) -> list[dict]:
    plant, job = args
    plant, sc, ctrl = job_setup(plant, job)
    res = Simulator(plant).run(sc, controller=ctrl, seed=job.seed, duration=job.duration,
                               warmup=warmup_time(plant, sc, job.warmup))
    return run_rows(plant, job, res, ctrl, sc)


def compare(plant: Plant, docs: dict[str, dict], *, scenarios=STANDARD_SCENARIOS,
            speeds=None, seed: int | Sequence[int] = 0, duration: float | None = None,
            workers: int | None = None, progress: bool = False, warmup: float | None = None,
            extra: dict[str, Scenario] | None = None, bounds: Sequence = (),
            open_loop: bool = True, harris: bool = True) -> list[dict]:
    """Rows of the comparison table (one per strategy x scenario x speed x
    unit x seed).

    ``seed``: one seed or several; every run is made at each (the same noise
    on the same marks for every strategy: :class:`~regctl.simulate.SensorDraws`),
    and :func:`targets` averages over them.

    ``warmup`` [s]: run time before each scenario's t = 0 (see
    :data:`WARMUP_REPEATS`, the default); 0 switches the controllers on at
    t = 0.  ``extra``: user scenarios (:func:`~regctl.scenarios.load_scenarios`)
    that ``scenarios`` may name besides the built-in ones.  ``bounds``:
    :class:`~regctl.rampbound.RampBound` results; each adds the runs of every
    strategy on its ramp under its conditions (scenario name with
    :func:`bound_suffix`), which :func:`ramp_bound_targets` scores.
    ``open_loop``: include the ``open-loop`` strategy (the baseline);
    ``harris``: with ``tension-noise``, add its blade-off run for the Harris
    index (``regctl architectures`` needs neither twice)."""
    speeds = tuple(default_speeds(plant) if speeds is None else speeds)
    seeds = (seed,) if isinstance(seed, (int, np.integer)) else tuple(seed)
    extra = extra or {}
    jobs = []
    for name, doc in [*([("open-loop", None)] if open_loop else []), *docs.items()]:
        for sd in seeds:
            for sc in scenarios:
                sc_speeds = (plant.line.nominal_speed,) \
                    if get_scenario(sc, extra).ramp_to is not None else speeds
                for v in sc_speeds:
                    jobs.append(Job(name, doc, sc, v, int(sd), duration, warmup=warmup,
                                    user=extra.get(sc)))
            if harris and "tension-noise" in scenarios:
                jobs.append(Job(name, doc, "tension-noise", plant.line.nominal_speed, int(sd),
                                None, harris=True, warmup=warmup))
            for b in {(b.scenario, b.blades): b for b in bounds}.values():
                jobs.append(Job(name, doc, b.scenario, plant.line.nominal_speed, int(sd),
                                None, warmup=warmup, user=extra.get(b.scenario),
                                blades=b.blades))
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
             "fallbacks": "count", "linear_peak_error": "m", "linear_rms_error": "m",
             "stroke_peak": "m", "tension_std": "N", "tension_std_behind": "N"}
    payload = {"regctl_version": __version__, "columns": cols, "units": units,
               "rows": [_clean(r) for r in rows], **(extra or {})}
    # comparison.json records comparison.csv's sha256: what marks the pair as regctl's
    atomic_write_many({folder / "comparison.csv": w_csv},
                      manifest=folder / "comparison.json", meta=payload, indent=1)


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


#: What every open-loop-relative figure is measured against.
BASELINE = ("the registered open loop: compensators held still, each colour trimmed at the "
            "start so that its open-loop register error has zero mean over one doctor-blade "
            "cycle at the starting speed (the press as an operator leaves it)")


def colour_mean(rows: list[dict], strategy: str, scenario: str, key: str = "peak_error",
                seed: int | None = None) -> float | None:
    """Mean of ``key`` over colours (and speeds) of one strategy and
    scenario, at one seed or over all."""
    vals = [r[key] for r in rows if r["strategy"] == strategy and r["scenario"] == scenario
            and (seed is None or int(r.get("seed", 0)) == seed)]
    return float(np.mean(vals)) if vals else None


def figures(rows: list[dict], strategy: str, scenario: str, key: str = "peak_error") -> dict:
    """The mean over colours with its 95 % interval over seeds (each seed's
    colour mean is one replicate: colours share a run's disturbance), and
    the worst colour (highest mean over seeds) with its interval."""
    seeds = sorted({int(r.get("seed", 0)) for r in rows
                    if r["strategy"] == strategy and r["scenario"] == scenario})
    per_seed = [colour_mean(rows, strategy, scenario, key, sd) for sd in seeds]
    units = sorted({int(r["unit"]) for r in rows
                    if r["strategy"] == strategy and r["scenario"] == scenario})

    def unit_seed(k: int, sd: int) -> float:
        return float(np.mean([r[key] for r in rows if r["strategy"] == strategy
                              and r["scenario"] == scenario and int(r["unit"]) == k
                              and int(r.get("seed", 0)) == sd]))

    by_unit = {k: t_interval([unit_seed(k, sd) for sd in seeds]) for k in units}
    worst = max(by_unit, key=lambda k: by_unit[k].mean)
    return {"mean": t_interval(per_seed).to_dict(), "worst_colour": worst,
            "worst": by_unit[worst].to_dict(), "seeds": seeds}


def paired_reduction(rows: list[dict], strategy: str, reference: str, scenario: str,
                     key: str = "peak_error") -> dict | None:
    """1 - strategy / reference of the colour means, per seed (the same
    noise on both: common random numbers), with its 95 % interval."""
    seeds = sorted({int(r.get("seed", 0)) for r in rows if r["scenario"] == scenario})
    vals = []
    for sd in seeds:
        a = colour_mean(rows, strategy, scenario, key, sd)
        b = colour_mean(rows, reference, scenario, key, sd)
        if a is not None and b:
            vals.append(1.0 - a / b)
    return t_interval(vals).to_dict() if vals else None


def registration_label(plant: Plant) -> str:
    """Which registration model the press runs: ``"eq19"`` (the differential
    strain of eq 1/19 for strain carried in, the default) where
    ``[effects.differential_strain]`` is on at any colour, else
    ``"material"`` (exact material tracking, the absolute-strain eq 20)."""
    eff = plant.effect("differential_strain")
    on = any(eff.at(k) for k in range(2, plant.n_units + 1))
    return "eq19" if on else "material"


def other_registration_model(plant: Plant) -> Plant:
    """The same press under the other registration model (eq 19 <-> material
    tracking): what a design is also validated on, so that no recommendation
    rests on one model's transient."""
    if registration_label(plant) == "eq19":
        return plant.with_effect("differential_strain", enabled=False)
    return plant.with_effect("differential_strain", enabled=True,
                             units=tuple(range(2, plant.n_units + 1)))


#: The relative half-width the Harris index's interval should reach.
HARRIS_PRECISION = 0.05


def harris_intervals(rows: list[dict], plant: Plant, speed: float, mv: dict[int, dict]) -> dict:
    """The all-colour Harris index per strategy as a mean over seeds with its
    95 % interval (each seed's index of the summed variance is a replicate),
    and the seeds that :data:`HARRIS_PRECISION` would need at the spread
    measured (None with one seed)."""
    seeds = sorted({int(r.get("seed", 0)) for r in rows if r["scenario"].endswith(HARRIS_SUFFIX)})
    per: dict[str, list[float]] = {}
    for sd in seeds:
        table = harris_table([r for r in rows if int(r.get("seed", 0)) == sd], plant, speed, mv)
        for h in table:
            if h["unit"] == 0:
                per.setdefault(h["strategy"], []).append(h["harris_index"])
    out = {}
    for s, vals in per.items():
        est = t_interval(vals)
        out[s] = {**est.to_dict(), "seeds": seeds,
                  "seeds_for_precision": seeds_needed(est, HARRIS_PRECISION),
                  "precision": HARRIS_PRECISION}
    return out


def targets(rows: list[dict]) -> dict:
    """The peak-error targets, computed from the table: mean peak error over
    colours per strategy on ``tension-step`` and ``speed-ramp`` (at every
    speed and seed run) with its 95 % interval over seeds and the worst
    colour, the reduction of the best coupled design against the registered
    open loop (:data:`BASELINE`; per seed and as an interval), whether it
    beats PID and whether the two are separated by their paired interval,
    and limit violations per strategy."""
    out: dict = {"baseline": BASELINE, "level": LEVEL, "peak_reduction": {}, "violations": {}}
    strategies = sorted({r["strategy"] for r in rows})
    seeds = sorted({int(r.get("seed", 0)) for r in rows})

    for sc in ("tension-step", "speed-ramp", "speed-ramp-announced"):
        means = {s: v for s in strategies if (v := colour_mean(rows, s, sc)) is not None}
        if "open-loop" not in means:
            continue
        coupled = {s: v for s, v in means.items() if s.startswith(("lqr", "mpc"))}
        entry = {"mean_peak_error_m": means, "seeds": seeds,
                 "figures": {s: figures(rows, s, sc) for s in means}}
        if coupled:
            best = min(coupled, key=coupled.get)
            entry["best_coupled"] = best
            entry["reduction_vs_open_loop"] = 1.0 - coupled[best] / means["open-loop"]
            entry["reduction_interval"] = paired_reduction(rows, best, "open-loop", sc)
            entry["meets_50_percent"] = entry["reduction_vs_open_loop"] >= 0.5
            if "pid" in means:
                entry["beats_pid"] = coupled[best] < means["pid"]
                vs = paired_reduction(rows, best, "pid", sc)
                entry["reduction_vs_pid_interval"] = vs
                # separated: the paired interval of the reduction excludes 0
                entry["beats_pid_separated"] = bool(
                    vs is not None and vs["n"] > 1 and vs["low"] > 0.0)
            if len(seeds) > 1:
                entry["reduction_per_seed"] = {
                    str(sd): 1.0 - colour_mean(rows, best, sc, seed=sd)
                    / colour_mean(rows, "open-loop", sc, seed=sd)
                    for sd in seeds}
        out["peak_reduction"][sc] = entry
    for s in strategies:
        out["violations"][s] = int(sum(r["violations"] for r in rows if r["strategy"] == s))
    return out


def ramp_bound_targets(rows: list[dict], bounds: Sequence) -> list[dict]:
    """Each design's mean peak on a bound's ramp, under the bound's
    conditions, against the bound: the achieved/bound ratio with its 95 %
    interval over seeds (the bound is one deterministic number, so the
    ratio's interval is the mean's divided by it), the best design (not the
    open loop) and whether it is within
    :data:`~regctl.rampbound.TARGET_RATIO` of the bound.  The runs carry
    sensor noise and the bound does not; a controller that changes its
    commands at other instants than the bound's slots is outside the bound's
    class (see :mod:`regctl.rampbound`)."""
    from .rampbound import TARGET_RATIO

    out = []
    for b in bounds:
        name = b.scenario + bound_suffix(b.blades)
        strategies = sorted({r["strategy"] for r in rows if r["scenario"] == name})
        entry = {"scenario": b.scenario, "rows_scenario": name, "conditions": b.conditions,
                 "bound_m": b.mean, "bound_per_colour_m": list(b.bound),
                 "replayed_m": float(np.mean(b.replayed)), "notice_s": b.notice,
                 "target_ratio": TARGET_RATIO, "strategies": {}}
        for s in strategies:
            fig = figures(rows, s, name)
            m = fig["mean"]
            ratio = Estimate.from_dict(m).scaled(1.0 / b.mean).to_dict()
            entry["strategies"][s] = {"mean_peak": m, "ratio": ratio}
        designs = {s: v for s, v in entry["strategies"].items() if s != "open-loop"}
        if designs:
            best = min(designs, key=lambda s: designs[s]["mean_peak"]["mean"])
            r = designs[best]["ratio"]["mean"]
            entry.update(best=best, best_ratio=r, within_target=bool(r <= TARGET_RATIO))
        out.append(entry)
    return out
