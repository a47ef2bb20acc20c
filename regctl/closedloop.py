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
from .metrics import scenario_onset, unit_metrics
from .plant import Plant
from .progress import Progress
from .scenarios import Scenario, get_scenario
from .simulate import Simulator, atomic_write_many

STANDARD_SCENARIOS = ("steady", "speed-ramp", "tension-step", "tension-noise", "splice",
                      "mark-dropout")

COLUMNS = ("strategy", "scenario", "speed", "unit", "peak_error", "rms_error", "settling_time",
           "travel", "max_rate", "violations", "variance", "fallbacks")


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


def _run(args) -> list[dict]:
    plant, job = args
    from .design import strategies  # noqa: F401

    sc = at_speed(get_scenario(job.scenario), plant, job.speed)
    ctrl = None if job.doc is None else controller_from_gains(job.doc, plant)
    res = Simulator(plant).run(sc, controller=ctrl, seed=job.seed, duration=job.duration)
    onset = scenario_onset(sc)
    rows = []
    fallbacks = int(getattr(ctrl, "fallbacks", 0)) if ctrl is not None else 0
    for k in range(2, plant.n_units + 1):
        m = unit_metrics(res, k, onset=onset)
        row = {"strategy": job.strategy, "scenario": job.scenario,
               "speed": job.speed if sc.ramp_to is None else float("nan"), **m.to_dict(),
               "fallbacks": fallbacks}
        rows.append(row)
    return rows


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
             "fallbacks": "count"}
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
