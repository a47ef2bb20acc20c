"""Time to plan a ramp (regctl.design.ramp_plan), against its time budget.

A planner on the press would run when the operator asks for a new speed;
its commands start at once and reach their first knot a print repeat later,
so the plan should be ready well within a repeat.  Printed, in one run, for
press8's ``speed-ramp`` (0.6 -> 1.5 m/s in 30 s), the same ramp announced
5 s ahead with the commands from 2 s after the announcement (knots before
the ramp too; and with the register bounded twice per repeat,
``points = 2``), and a steep ramp (0.45 -> 1.2 m/s in 10 s):

* the first plan of the process (linearising the plant along the ramp,
  ~20 per-repeat plants, then the programme), and a second one (plants
  cached, as on a press that has planned a ramp before);
* the linear programme alone with HiGHS's interior-point method (what
  regctl uses) and with its dual simplex (the reference), and their ratio;
* the budget: the time from the request (the ramp's start, or its
  announcement) to the plan's first knot.

Usage: python benchmarks/bench_ramp_plan.py [PLANT]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from regctl.design.ramp_plan import RampPlanner, RampPlanOptions, SpeedRamp  # noqa: E402
from regctl.plant import load_plant  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("plant", nargs="?", default="press8")
    args = ap.parse_args()
    plant = load_plant(args.plant)
    ramps = {"0.6 -> 1.5 m/s in 30 s": (SpeedRamp(5.0, 0.6, 1.5, 0.03), 0.0),
             "the same, announced 5 s ahead, latency 2 s":
                 (SpeedRamp(5.0, 0.6, 1.5, 0.03, notice=5.0), 2.0),
             "the same, announced, 2 points per repeat":
                 (SpeedRamp(5.0, 0.6, 1.5, 0.03, notice=5.0), (2.0, 2)),
             "0.45 -> 1.2 m/s in 10 s": (SpeedRamp(5.0, 0.45, 1.2, 0.075), 0.0)}
    print(f"{args.plant}: ramp plan timings on this machine (one core)")
    for name, (ramp, opt) in ramps.items():
        latency, points = opt if isinstance(opt, tuple) else (opt, 1)
        planner = RampPlanner(plant, RampPlanOptions(latency=latency, points=points))
        # _plan: not the per-process store of plans, which would answer at once
        t0 = time.perf_counter()
        plan = planner._plan(ramp)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        plan = planner._plan(ramp)
        warm = time.perf_counter() - t0
        ipm = plan.info["solve_seconds"]
        # the same programme with the dual simplex (reference)
        solve = planner._solve
        planner._solve = lambda E, span, _s=solve: _s(E, span, method="highs-ds")
        ref = planner._plan(ramp)
        planner._solve = solve
        ds = ref.info["solve_seconds"]
        budget = plan.knots[1] - (ramp.t_start - ramp.notice)
        print(f"  {name}: {plan.info['variables']} variables, {plan.info['rows']} rows; "
              f"planned mean peak {1e6 * plan.planned_peak.mean():.1f} um "
              f"(dual simplex {1e6 * ref.planned_peak.mean():.1f})")
        print(f"    first plan {cold:.2f} s, again {warm:.2f} s; LP interior point {ipm:.2f} s, "
              f"dual simplex {ds:.2f} s (ratio {ds / ipm:.1f}x); "
              f"budget to the first knot {budget:.2f} s ({warm / budget:.2f} of it)")
        assert np.all(np.isfinite(plan.commands))


if __name__ == "__main__":
    main()
