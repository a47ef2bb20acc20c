"""The report's units of work, run in worker processes.

Each task is a module-level function of picklable arguments returning plain
data (numbers, lists, small arrays), so that :mod:`regctl.report.pipeline`
can run independent ones in parallel.  Figures are drawn by the task that
holds their data and written straight into the report's staging folder.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..closedloop import HARRIS_SUFFIX, Job, at_speed, job_setup, run_rows, warmup_time
from ..design.engine import controller_from_gains, design
from ..design.loops import strategy_loops
from ..design.spec import DesignSpec
from ..errors import SimulationDiverged
from ..linear_sim import linear_metrics, run_linear
from ..linearize import LinearPlant
from ..metrics import scenario_onset
from ..plant import Plant
from ..robustness import loop_margins
from ..scenarios import get_scenario
from ..simulate import Simulator

#: Relative closeness to a limit counted as "at the limit" in the activity figures.
AT_LIMIT = 0.95

_SIMULATORS: dict[str, Simulator] = {}


def init_worker() -> None:
    """Pool initializer: Ctrl-C is the parent's to handle (it terminates the
    pool), and the strategies are registered."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the parent blocked SIGINT while it started the pool (a spawned process
    # inherits the mask); ignored now, a pending one is discarded
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    from ..design import strategies  # noqa: F401 - registers the strategies


def _simulator(plant: Plant) -> Simulator:
    key = plant.fingerprint()
    if key not in _SIMULATORS:
        _SIMULATORS[key] = Simulator(plant)
    return _SIMULATORS[key]


# -------------------------------------------------------------------- design
def design_task(spec: DesignSpec, plant: Plant, command: str) -> dict:
    """The gains document of ``spec`` (:func:`regctl.design.engine.design`)."""
    from ..design import strategies  # noqa: F401

    t0 = time.perf_counter()
    doc = design(spec, plant, command=command)
    return {"doc": doc, "wall_time_s": time.perf_counter() - t0, "pid": os.getpid()}


# --------------------------------------------------------- closed-loop runs
def _activity(result, plant: Plant) -> list[dict]:
    """How hard each compensator worked: stroke and rate used (fractions of the
    limits) and the share of the run spent at either limit."""
    t = result.t
    out = []
    dt = np.diff(t)
    for k in range(2, plant.n_units + 1):
        u = plant.unit(k - 1)
        dl = result.signals[f"dl_{k}"]
        rate = np.abs(np.diff(dl)) / dt if dt.size else np.zeros(0)
        out.append({
            "unit": k,
            "stroke_use": float(np.max(np.abs(dl)) / u.compensator_stroke) if dl.size else 0.0,
            "rate_use": float(rate.max() / u.compensator_rate) if rate.size else 0.0,
            "time_at_stroke": float(np.mean(np.abs(dl) >= AT_LIMIT * u.compensator_stroke))
            if dl.size else 0.0,
            "time_at_rate_limit": float(np.mean(rate >= AT_LIMIT * u.compensator_rate))
            if rate.size else 0.0,
        })
    return out


def _controller_activity(ctrl) -> dict:
    """What a controller exposes about its own work (MPC: fallbacks, solver
    statuses, solve times); empty for controllers that expose nothing."""
    if ctrl is None:
        return {}
    out: dict = {}
    if hasattr(ctrl, "fallbacks"):
        out["fallbacks"] = int(ctrl.fallbacks)
    statuses = getattr(ctrl, "statuses", None)
    if isinstance(statuses, dict) and statuses:
        out["statuses"] = {str(k): int(v) for k, v in statuses.items()}
    times = getattr(ctrl, "solve_times", None)
    if times is not None and len(times):
        st = np.asarray(times, dtype=float)
        out["solves"] = int(st.size)
        out["solve_time_median_s"] = float(np.median(st))
        out["solve_time_p99_s"] = float(np.percentile(st, 99))
        out["solve_time_max_s"] = float(st.max())
    return out


def run_task(plant: Plant, strategy: str, doc: dict | None, scenario: str, speed: float,
             duration: float | None, seed: int, trace_dt: float, lp: LinearPlant | None,
             harris: bool = False, warmup: float | None = None) -> dict:
    """One closed-loop (or open-loop, ``doc=None``) run on the nonlinear press.

    The rows are those :func:`regctl.closedloop.compare` makes for the same
    job (same metrics and onset, the linear plant's prediction beside them,
    and for ``harris`` the ``tension-noise`` run with the doctor blade off
    whose variance is taken at the register-mark instants after 20 s).

    Returns
    -------
    dict
        ``rows``: one per colour, the columns of ``compare``; ``activity``:
        compensator limit use per colour; ``controller``: what the controller
        exposes; ``trace``: time series decimated to ``trace_dt`` [s] (SI);
        ``status``: ``"ok"`` or why the run stopped.
    """
    job = Job(strategy, doc, scenario, speed, seed, duration, harris, warmup)
    plant, sc, ctrl = job_setup(plant, job)
    name = scenario + (HARRIS_SUFFIX if harris else "")
    t0 = time.perf_counter()
    head = {"strategy": strategy, "scenario": name, "base_scenario": scenario, "harris": harris,
            "speed": speed if sc.ramp_to is None else float("nan"),
            "duration": sc.duration if duration is None else duration}
    try:
        res = _simulator(plant).run(sc, controller=ctrl, seed=seed, duration=duration,
                                    warmup=warmup_time(plant, sc, warmup))
    except SimulationDiverged as err:
        return {**head, "status": f"diverged: {err}", "rows": [], "activity": [],
                "controller": _controller_activity(ctrl), "trace": None,
                "wall_time_s": time.perf_counter() - t0}
    onset = scenario_onset(sc)
    # the same rows as `regctl compare` (one implementation: closedloop.run_rows)
    rows = run_rows(plant, job, res, ctrl, sc, lp=lp)
    step = max(1, int(round(trace_dt / float(res.t[1] - res.t[0])))) if len(res.t) > 1 else 1
    ks = range(2, plant.n_units + 1)
    trace = {"t": res.t[::step], "v": res.signals["v"][::step],
             "error": np.array([res.signals[f"etrue_{k}"][::step] for k in ks]),
             "position": np.array([res.signals[f"dl_{k}"][::step] for k in ks])}
    return {**head, "status": "ok", "onset": onset, "rows": rows,
            "activity": _activity(res, plant), "controller": _controller_activity(ctrl),
            "trace": trace, "wall_time_s": time.perf_counter() - t0}


# ---------------------------------------------------------- linear analysis
def _step_only(lp: LinearPlant, plant: Plant) -> tuple[LinearPlant, Plant]:
    """The linear plant and press with the doctor-blade torque and the sensor
    noise removed, so that a linear run shows the response to the scenario's
    own disturbance alone."""
    sensor = replace(plant.sensor, mark_noise=0.0, mark_resolution=0.0, tension_noise=0.0)
    if lp.blade is not None:
        lp = replace(lp, blade=replace(lp.blade, cos=np.zeros_like(lp.blade.cos),
                                       sin=np.zeros_like(lp.blade.sin)))
    return lp, replace(plant, sensor=sensor)


def linear_task(plant: Plant, name: str, doc: dict,
                items: list[tuple[int, LinearPlant, np.ndarray, dict[int, np.ndarray]]],
                duration: float, seed: int, figure_dir: str, stem: str,
                keep: bool = False) -> dict:
    """Loops, margins recomputed from them, linear disturbance responses and
    their figures for one strategy.

    Parameters
    ----------
    items : list of (index, lp, w, P)
        Per schedule entry: its index, the linear plant at its speed, the
        frequency grid [rad/s] and the plant channels u_k -> e_k on it.
    duration : float
        Length of the linear ``tension-step`` responses [s]
        (:func:`regctl.linear_sim.run_linear`, the run-time controller on the
        per-repeat plant, without blade torque and sensor noise: the
        response to the tension step alone).
    seed : int
        Seed of the sensor noise in the linear runs.
    figure_dir, stem : str
        Folder the PNGs go to and the file-name stem of this strategy.
    keep : bool
        Return the figures too (``pages``, for the PDF).
    """
    from ..design import strategies  # noqa: F401
    from . import figures

    targets = doc.get("robustness_targets", {})
    per_speed = []
    responses = []
    pages = []
    for index, lp, w, P in items:
        loops = strategy_loops(doc, index, lp, w, P)
        entry: dict = {"index": index, "speed": lp.speed, "loop_figure": None,
                       "recomputed": None}
        if loops:
            entry["recomputed"] = {str(k): loop_margins(L, w).to_dict() for k, L in loops.items()}
            file = f"{stem}_loop_{index + 1}.png"
            fig = figures.loop_figure(Path(figure_dir) / file, w, loops, lp.dt,
                                      title=f"{name}: loop transfer at "
                                            f"{60 * lp.speed:.0f} m/min",
                                      ms_max=targets.get("ms_max"))
            pages += [fig] if keep else []
            entry["loop_figure"] = file
        sc = at_speed(get_scenario("tension-step"), plant, lp.speed)
        quiet_lp, quiet = _step_only(lp, plant)
        closed = run_linear(quiet_lp, quiet, sc, controller_from_gains(doc, quiet), seed=seed,
                            duration=duration)
        open_ = run_linear(quiet_lp, quiet, sc, None, seed=seed, duration=duration)
        onset = scenario_onset(sc)
        responses.append({"speed": lp.speed, "onset": onset, "t": closed["t"],
                          "closed": closed["e"], "open": open_["e"]})
        entry["linear"] = []
        for k in range(2, plant.n_units + 1):
            c, o = linear_metrics(closed, k, onset), linear_metrics(open_, k, onset)
            entry["linear"].append({"unit": k, "peak_open": o["peak_error"],
                                    "peak_closed": c["peak_error"],
                                    "rms_open": o["rms_error"], "rms_closed": c["rms_error"]})
        per_speed.append(entry)
    file = f"{stem}_linear.png"
    fig = figures.linear_figure(Path(figure_dir) / file, responses,
                                title=f"{name}: linear response to the tension-step scenario")
    pages += [fig] if keep else []
    return {"name": name, "speeds": per_speed, "linear_figure": file, "pages": pages}


def runs_figure_task(path: str, name: str, runs: list[dict], n_units: int,
                     keep: bool = False, actuator: str = "compensator") -> dict:
    """The nonlinear time traces of one strategy, a row per scenario run
    (``actuator``: the press's register actuator, ``[drive] actuator``)."""
    from . import figures

    held = "phases held on the master" if actuator == "phase" else "compensators held still"
    title = (f"{name}: nonlinear closed-loop runs" if name != "open-loop" else
             f"open loop ({held}): nonlinear runs")
    fig = figures.runs_figure(Path(path), runs, n_units, title=title, actuator=actuator)
    return {"path": path, "pages": [fig] if keep else []}


def comparison_figure_task(path: str, table: dict, keep: bool = False) -> dict:
    """Bar chart of the comparison (RMS and peak error per scenario)."""
    from . import figures

    fig = figures.comparison_figure(Path(path), table)
    return {"path": path, "pages": [fig] if keep else []}
