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
  and 256 workers, extrapolated from the measured mean task time (of the
  scenarios measured, not all six: said in the output), the measured
  2-worker efficiency and the dispatch-rate floor.

Usage::

    python benchmarks/bench_sweep.py [--plant press8] [--designs lqr,pid]
        [--scenarios tension-step] [--samples 6] [--duration S] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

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


def measure(planned, n_workers: int, plant) -> dict:
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=40) as cluster, \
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
    return {"workers": n_workers, "tasks": stats.computed, "wall_s": wall,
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
    t_task = (one["task_time_s_mean"] + two["task_time_s_mean"]) / 2
    rate = two["dispatch_tasks_per_s"]
    big = 10_000 * 5 * 6
    extrap = {}
    for w in (1, 16, 256):
        compute = big * t_task / (w * (1.0 if w == 1 else eff))
        floor = big / rate
        extrap[str(w)] = {"hours": max(compute, floor) / 3600.0,
                          "limited_by": "scheduler" if floor > compute else "compute"}
    workers_at_limit = rate * t_task
    out = {"setup": {"plant": spec.plant.name, "designs": keep, "scenarios": spec.scenarios,
                     "samples": a.samples, "duration_s": a.duration, "tasks": len(planned),
                     "cores": os.cpu_count()},
           "one_worker": one, "two_workers": two, "scaling_efficiency": eff,
           "mean_task_s": t_task, "extrapolated_300k_tasks": extrap,
           "workers_where_scheduler_limits": workers_at_limit,
           "note": "extrapolation: every task costs the mean measured task time (of the "
                   "scenarios above, not all six), workers beyond 2 scale with the measured "
                   "2-worker efficiency, and the scheduler dispatches at the measured no-op "
                   "rate"}
    print(f"runs per minute: {one['runs_per_minute']:.1f} (1 worker), "
          f"{two['runs_per_minute']:.1f} (2 workers); scaling efficiency {100 * eff:.0f} %")
    print(f"overhead: {100 * one['overhead_fraction']:.1f} % (1 worker), "
          f"{100 * two['overhead_fraction']:.1f} % (2 workers) of the workers' time; "
          f"mean task {t_task:.2f} s")
    print(f"scheduler: {rate:.0f} no-op tasks/s; it limits beyond ~{workers_at_limit:.0f} "
          "workers at this task time")
    for w, e in extrap.items():
        print(f"10,000 samples x 5 strategies x 6 scenarios on {w} worker(s): "
              f"{e['hours']:.2f} h ({e['limited_by']})")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
