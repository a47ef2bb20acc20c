"""Throughput of ``regctl sweep`` on this machine, and what it says about large sweeps.

Measures, on a LocalCluster of single-threaded worker processes:

* runs per minute with 1 and 2 workers (the same tasks each time, into a
  fresh folder; workers warmed first: the compiled simulator loaded), and
  the scaling efficiency throughput(2) / (2 throughput(1));
* the task overhead fraction: 1 - (sum of the tasks' own run times) /
  (wall time x workers), i.e. scheduling, serialisation, result writing and
  the idle tail, as a fraction of the workers' time;
* the scheduler's dispatch rate: no-op tasks per second through the same
  cluster (the rate beyond which more workers do not help);
* the wall time of a 10,000-sample x 5-strategy x 6-scenario sweep on 1, 16
  and 256 workers, extrapolated from the measured mean task CPU time (scaled
  from the scenarios measured to the six standard ones by simulated time),
  a core per worker, and the dispatch-rate floor.

Each task's CPU time and its share of a core (CPU / wall) are printed with
the load average: on a shared machine the wall-time figures (runs per
minute, scaling efficiency) measure the other load as much as the sweep.

Usage::

    python benchmarks/bench_sweep.py [--plant press8] [--designs lqr,pid]
        [--scenarios tension-step] [--samples 6] [--duration S] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from regctl.closedloop import STANDARD_SCENARIOS  # noqa: E402
from regctl.sweep.execute import design_nominal, execute, plan  # noqa: E402
from regctl.sweep.spec import DesignEntry, draw_samples, load_sweep  # noqa: E402


def _noop(i: int) -> int:
    return i


def _warm(plant) -> int:
    """Load the compiled simulator in this worker (a 1 s open-loop run)."""
    from regctl.scenarios import get_scenario
    from regctl.simulate import Simulator

    Simulator(plant).run(get_scenario("steady"), duration=1.0, warmup=0.0)
    return os.getpid()


def _simulated(spec, scenarios) -> float:
    """Mean simulated time per run [s] (scored time and warm-up) over ``scenarios``."""
    from regctl.closedloop import at_speed, warmup_time
    from regctl.scenarios import get_scenario

    plant, v = spec.plant, spec.plant.line.nominal_speed
    total = 0.0
    for name in scenarios:
        sc = at_speed(get_scenario(name), plant, v)
        run = spec.duration if spec.duration is not None else sc.duration
        total += run + warmup_time(plant, sc, spec.warmup)
    return total / len(scenarios)


def measure(planned, n_workers: int, plant) -> dict:
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.CRITICAL) as cluster, \
            Client(cluster) as client:
        client.run(_warm, plant)
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            stats = execute(planned, Path(d), scheduler=cluster.scheduler_address,
                            progress=False)
            wall = time.perf_counter() - t0
        n = 4000
        t0 = time.perf_counter()
        futs = client.map(_noop, range(n), pure=False)
        client.gather(futs)
        dispatch = n / (time.perf_counter() - t0)
    busy = sum(stats.task_s)
    cpu = sum(stats.task_cpu_s)
    return {"workers": n_workers, "tasks": stats.computed, "wall_s": wall,
            "task_cpu_s_mean": cpu / stats.computed,
            "cpu_share": cpu / busy,  # of its wall time a task had a core: < 1 on a shared box
            "load_average_1min_after": os.getloadavg()[0],
            "task_time_s_sum": busy, "task_time_s_mean": busy / stats.computed,
            "runs_per_minute": 60.0 * stats.computed / wall,
            "overhead_fraction": 1.0 - busy / (wall * n_workers),
            "overhead_s_per_task": (wall * n_workers - busy) / stats.computed,
            "dispatch_tasks_per_s": dispatch}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sweep", default=str(ROOT / "sweeps" / "press8_default.toml"))
    ap.add_argument("--designs", default="lqr,pid", help="comma-separated design names of "
                                                         "the sweep file")
    ap.add_argument("--scenarios", default="tension-step")
    ap.add_argument("--samples", type=int, default=6)
    ap.add_argument("--duration", type=float, default=None, help="s per run (default: the "
                                                                  "scenario's)")
    ap.add_argument("--json", help="write the figures here too")
    ap.add_argument("--gains-from", help="a sweep folder whose gains/ to reuse (designs on "
                                         "the nominal plant are otherwise made here)")
    a = ap.parse_args(argv)
    spec = load_sweep(a.sweep)
    keep = a.designs.split(",")
    designs: tuple[DesignEntry, ...] = tuple(d for d in spec.designs if d.name in keep)
    spec = replace(spec, designs=designs, scenarios=tuple(a.scenarios.split(",")),
                   samples=a.samples, duration=a.duration)
    samples = draw_samples(spec)
    docs = design_nominal(spec, Path(a.gains_from) if a.gains_from else None)
    planned = plan(spec, samples, docs)
    print(f"{len(planned)} tasks: {spec.plant.name}, {', '.join(keep)} x "
          f"{', '.join(spec.scenarios)} x {a.samples} samples", flush=True)
    one = measure(planned, 1, spec.plant)
    print(json.dumps(one), flush=True)
    two = measure(planned, 2, spec.plant)
    print(json.dumps(two), flush=True)
    eff = two["runs_per_minute"] / (2 * one["runs_per_minute"])
    # the cost of a task where it has a core to itself: its CPU time (1 worker's run),
    # scaled from the scenarios measured to the six standard ones by simulated time
    t_meas = one["task_cpu_s_mean"]
    ratio = _simulated(spec, STANDARD_SCENARIOS) / _simulated(spec, spec.scenarios)
    t_task = t_meas * ratio
    rate = two["dispatch_tasks_per_s"]
    big = 10_000 * 5 * 6
    extrap = {}
    for w in (1, 16, 256):
        compute = big * t_task / w  # a core per worker, tasks independent
        floor = big / rate  # the scheduler hands out at most `rate` tasks per second
        extrap[str(w)] = {"hours": max(compute, floor) / 3600.0,
                          "compute_hours": compute / 3600.0,
                          "scheduler_floor_hours": floor / 3600.0,
                          "limited_by": "scheduler" if floor > compute else "compute"}
    workers_at_limit = rate * t_task
    out = {"setup": {"plant": spec.plant.name, "designs": keep, "scenarios": spec.scenarios,
                     "samples": a.samples, "duration_s": a.duration, "tasks": len(planned),
                     "cores": os.cpu_count()},
           "one_worker": one, "two_workers": two, "scaling_efficiency": eff,
           "mean_task_cpu_s_measured": t_meas, "six_scenario_time_ratio": ratio,
           "mean_task_s_six_scenarios": t_task, "extrapolated_300k_tasks": extrap,
           "workers_where_scheduler_limits": workers_at_limit,
           "note": "extrapolation: a task costs the measured mean task CPU time (1 worker) "
                   "times the ratio of simulated time (run + warm-up) of the six standard "
                   "scenarios to that of the scenarios measured; every worker has a core of "
                   "its own; the scheduler dispatches at the measured no-op rate"}
    print(f"task CPU time {one['task_cpu_s_mean']:.2f} s (1 worker), "
          f"{two['task_cpu_s_mean']:.2f} s (2 workers); share of a core a task had "
          f"{one['cpu_share']:.2f} / {two['cpu_share']:.2f}; load average "
          f"{one['load_average_1min_after']:.1f} / {two['load_average_1min_after']:.1f}")
    print(f"runs per minute: {one['runs_per_minute']:.1f} (1 worker), "
          f"{two['runs_per_minute']:.1f} (2 workers); scaling efficiency {100 * eff:.0f} %")
    print(f"overhead: {100 * one['overhead_fraction']:.1f} % (1 worker), "
          f"{100 * two['overhead_fraction']:.1f} % (2 workers) of the workers' time")
    print(f"task CPU time {t_meas:.2f} s measured; x {ratio:.2f} for the six standard "
          f"scenarios' simulated time: {t_task:.2f} s")
    print(f"scheduler: {rate:.0f} no-op tasks/s; it limits beyond ~{workers_at_limit:.0f} "
          "workers at this task time")
    for w, e in extrap.items():
        print(f"10,000 samples x 5 strategies x 6 scenarios on {w} worker(s): "
              f"{e['hours']:.2f} h (compute {e['compute_hours']:.2f} h, scheduler floor "
              f"{e['scheduler_floor_hours']:.2f} h: limited by {e['limited_by']})")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
