"""Benchmark: wall time of the default report (issue 5).

``regctl report`` with no arguments: the embedded press8, the six shipped
designs, every standard scenario at the nominal speed with the durations the
report chooses for the press, one worker per core.  Goal: < 60 s on the
2-core machine.  Prints the total and where the time goes (designs are the
critical path: each one is a single task), plus the compiled-simulator cache
state, which decides whether the first run compiles the model.

Run: ``python benchmarks/bench_report.py [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

GOAL_S = 60.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", help="write the report here instead of a temporary folder")
    ap.add_argument("--plant", default=None, help="plant (default: press8)")
    args = ap.parse_args()

    from regctl.integrator import cache_dir
    from regctl.plant import load_plant
    from regctl.report import ReportSettings, build_report, default_designs

    cached = sorted(cache_dir().glob("press_*.so")) if cache_dir().exists() else []
    print(f"compiled-simulator cache {cache_dir()}: {len(cached)} model(s)"
          f"{'' if cached else ' (cold: the first run compiles)'}")
    t0 = time.perf_counter()
    plant = load_plant(args.plant)
    specs = default_designs()
    with tempfile.TemporaryDirectory(prefix="regctl_bench_report_") as tmp:
        out = Path(args.keep) if args.keep else Path(tmp) / plant.name
        summary = build_report(plant, specs, out, settings=ReportSettings(),
                               command="benchmarks/bench_report.py")
        wall = time.perf_counter() - t0
    tm = summary["timing"]
    runs = sum(len(s["runs"]) for s in summary["strategies"]) + len(summary["open_loop"]["runs"])
    sim_s = sum(r["wall_time_s"] for s in summary["strategies"] for r in s["runs"]) + sum(
        r["wall_time_s"] for r in summary["open_loop"]["runs"])
    print(f"plant {plant.name}: {plant.n_units} units, {len(specs)} designs, {runs} nonlinear "
          f"runs, {tm['workers']} workers, {os.cpu_count()} cores")
    print(f"  {'default report, wall time':<44s} {wall:7.1f} s   (goal < {GOAL_S:g} s: "
          f"{'met' if wall < GOAL_S else 'NOT met'})")
    print(f"  {'compile check, linearisation (parent)':<44s} {tm['preparation_s']:7.1f} s")
    for name, t in tm["design_s"].items():
        print(f"  {'design ' + name + ' (one task)':<44s} {t:7.1f} s")
    print(f"  {'nonlinear runs, sum over tasks':<44s} {sim_s:7.1f} s")
    for s in summary["strategies"]:
        st = sum(r["wall_time_s"] for r in s["runs"])
        print(f"    {s['name']:<42s} {st:7.1f} s")
    for sc in summary["settings"]["scenarios"]:
        print(f"  scenario {sc['name']:<14s} {sc['duration']:6.0f} s: {sc['reason']}")
    rec = summary["comparison"]["recommendation"]
    print(f"recommendation: {rec['name']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
