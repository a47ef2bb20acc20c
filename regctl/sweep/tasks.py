"""The sweep's task: one closed-loop run on one plant sample, and its content hash.

A task is a pure function of its inputs (the sampled plant, the gains or,
with ``redesign``, the design to run on that plant, the scenario, the speed,
the seed, the duration and warm-up): :func:`run_task` returns the same rows
wherever and however often it runs.  :attr:`Task.key` hashes exactly those
inputs, so a result stored under it is the result of any task with that key.
The simulation is :class:`regctl.simulate.Simulator`'s, the controller
:func:`regctl.design.engine.controller_from_gains`'s and the figures
:func:`regctl.metrics.unit_metrics`' (what ``regctl compare`` uses): there is
no second simulator here.  The compiled step functions are a process cache
(:func:`regctl.simulate.compiled_for`, keyed by the plant's structure, which
sampling parameters does not change), so a worker compiles or loads them
once and every later task on it reuses them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from typing import Any

from ..plant import Plant

#: Version of the task hash and row layout: results stored under another
#: are not this code's.
TASK_FORMAT = "regctl sweep task 1"

#: The figures of each row (per run and colour), SI units.
METRICS = ("peak_error", "rms_error", "travel", "max_rate", "violations")


def _canonical(o: Any) -> Any:
    """JSON-able and deterministic (floats by repr, dicts by key order)."""
    if isinstance(o, dict):
        return {str(k): _canonical(v) for k, v in sorted(o.items(), key=lambda kv: str(kv[0]))}
    if isinstance(o, (list, tuple)):
        return [_canonical(v) for v in o]
    if hasattr(o, "tolist"):
        return _canonical(o.tolist())
    if isinstance(o, float):
        return repr(o)
    if isinstance(o, (bool, int, str)) or o is None:
        return o
    return repr(o)


def gains_hash(doc: dict | None) -> str:
    """Hash of a gains document's contents (its provenance left out: when
    and by which command it was designed does not change what it does)."""
    if doc is None:
        return "open-loop"
    body = {k: v for k, v in doc.items() if k != "provenance"}
    return hashlib.sha256(json.dumps(_canonical(body)).encode()).hexdigest()


@dataclass(frozen=True)
class Task:
    """One closed-loop run of a sweep."""

    strategy: str
    scenario: str  #: a built-in scenario name
    speed: float  #: m/s
    seed: int
    plant: Plant  #: the sampled plant
    doc: dict | None = None  #: gains (None: open loop, or ``design`` given)
    design: Any = None  #: a DesignSpec designed on ``plant`` in the task (redesign)
    duration: float | None = None  #: s scored (None: the scenario's)
    warmup: float | None = None  #: s (None: regctl's default warm-up)

    @property
    def key(self) -> str:
        """Content hash of every input that determines the rows."""
        if self.design is not None:
            spec = self.design
            ctrl = {"redesign": spec.sha256 or repr(spec)}
        else:
            ctrl = {"gains": gains_hash(self.doc)}
        payload = {"format": TASK_FORMAT, "plant": self.plant.fingerprint(),
                   "strategy": self.strategy, **ctrl, "scenario": self.scenario,
                   "speed": self.speed, "seed": self.seed, "duration": self.duration,
                   "warmup": self.warmup}
        return hashlib.sha256(json.dumps(_canonical(payload)).encode()).hexdigest()[:32]


def _failed_rows(task: Task, status: str, diverged: bool) -> list[dict]:
    nan = float("nan")
    return [{"unit": k, "peak_error": nan, "rms_error": nan, "travel": nan, "max_rate": nan,
             "violations": 0, "fallbacks": 0, "diverged": diverged, "status": status}
            for k in range(2, task.plant.n_units + 1)]


def run_task(task: Task) -> dict:
    """Run one task: its rows (one per colour 2..N) and how long it took.

    A run that diverges (:class:`~regctl.errors.SimulationDiverged`), a
    design that cannot be made on the sample, or a controller that raises is
    a result (``status`` says which, figures NaN), not a lost task.

    Returns
    -------
    dict
        ``key``, ``rows`` (``unit``, :data:`METRICS`, ``fallbacks``,
        ``diverged``, ``status``), ``elapsed_s``, ``cpu_s`` (this process's CPU
        time: on a shared machine the wall time also holds other work) and
        ``worker`` (the pid).
    """
    from ..closedloop import at_speed, warmup_time
    from ..design import strategies  # noqa: F401 - registers the strategies
    from ..design.engine import controller_from_gains
    from ..errors import SimulationDiverged
    from ..metrics import scenario_onset, unit_metrics
    from ..scenarios import get_scenario
    from ..simulate import Simulator

    t0, c0 = time.perf_counter(), time.process_time()
    plant = task.plant
    try:
        doc = task.doc
        if task.design is not None:
            from ..design.engine import design

            doc = design(task.design, plant)
        sc = at_speed(get_scenario(task.scenario), plant, task.speed)
        ctrl = None if doc is None else controller_from_gains(doc, plant)
        res = Simulator(plant).run(sc, controller=ctrl, seed=task.seed, duration=task.duration,
                                   warmup=warmup_time(plant, sc, task.warmup))
        onset = scenario_onset(sc)
        fallbacks = int(getattr(ctrl, "fallbacks", 0)) if ctrl is not None else 0
        rows = []
        for k in range(2, plant.n_units + 1):
            m = unit_metrics(res, k, onset=onset)
            finite = all(math.isfinite(getattr(m, f)) for f in METRICS)
            rows.append({"unit": k, **{f: getattr(m, f) for f in METRICS},
                         "fallbacks": fallbacks, "diverged": not finite,
                         "status": "ok" if finite else "diverged"})
    except SimulationDiverged as err:
        rows = _failed_rows(task, f"diverged at t = {err.time:.4g} s", True)
    except Exception as err:  # noqa: BLE001 - a failed controller or design is a result
        rows = _failed_rows(task, f"failed: {type(err).__name__}: {err}"[:300], False)
    return {"key": task.key, "rows": rows, "elapsed_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0, "worker": os.getpid()}
