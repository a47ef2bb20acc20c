"""MPC solve time on the 8-unit coupled problem, against python-control.

Prints, in one run: the per-step OSQP solve time of regctl's rate-
constrained MPC (condensed QP, warm-started, fixed adaptive_rho_interval)
over a closed-loop ``tension-step`` run on press8 (median and 99th
percentile, bounds and linear cost included), and ``control.optimal``
solving the same problem from the first states of that run (same augmented
prediction model, horizon, stage cost, terminal cost, stroke and rate
limits; the rate rows through the state that holds the previous command),
the difference of the first moves, and the ratio of the times.  The soft
output constraint is inactive in these instances (checked and printed: the
predicted |e| stays inside the tolerance), so both solve the same problem.
Goal: median <= 1 ms, p99 <= 5 ms.

Usage: python benchmarks/bench_mpc.py [--reference-solves N]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from regctl.design import strategies  # noqa: E402,F401
from regctl.design.engine import design  # noqa: E402
from regctl.design.lqg import U_SCALE  # noqa: E402
from regctl.design.mpc import MPCProblem  # noqa: E402
from regctl.design.mpc_runtime import MPCController  # noqa: E402
from regctl.design.spec import parse_design  # noqa: E402
from regctl.plant import load_plant  # noqa: E402
from regctl.scenarios import get_scenario  # noqa: E402
from regctl.simulate import Simulator  # noqa: E402

#: stroke [m] and rate [m/s] of the run with limits that bind
BINDING = (20e-6, 10e-6)


class Recording(MPCController):
    """Records the QP instances (augmented state, rate bound) it solves and
    the size of each move."""

    def _new_target(self, period):
        self.instances = getattr(self, "instances", [])
        z0 = self.filter.x.copy()
        cmd = super()._new_target(period)
        self.instances.append((z0, self.limit.rate * period,
                               float(np.max(np.abs(cmd - self.target)))))
        return cmd


def reference_solve(prob: MPCProblem, z0: np.ndarray, rate_step: np.ndarray):
    """The same problem with control.optimal (scipy SLSQP), commands in µm.

    Returns (wall time [s], success, first move [m]).
    """
    import control
    import control.optimal as opt
    from scipy.optimize import LinearConstraint

    d, H, m = prob.design, prob.H, prob.m
    S = U_SCALE
    sel = np.zeros((m, prob.na))
    sel[:, prob.iu] = np.eye(m)
    # z+ = (Aa - Ba S) z + Ba u: the command itself as input, in µm
    sys_ = control.ss(d.A - d.B @ sel, d.B / S, np.eye(prob.na), 0, dt=1)
    Q, P, Rs = prob.Q, prob.P, prob.R / S**2
    Su = sel * S  # u_{k-1} in µm out of z_k

    def stage(z, u):
        du = u - Su @ z
        return float(z @ Q @ z + du @ Rs @ du)

    def terminal(z, u):
        return float(z @ P @ z)

    rate = rate_step * S
    cons = [opt.input_range_constraint(sys_, -prob.stroke, prob.stroke),
            LinearConstraint(np.hstack([-Su, np.eye(m)]), -rate, rate)]
    guess = np.tile((z0[prob.iu] * S)[:, None], (1, H + 1))  # the command held
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = opt.solve_ocp(sys_, np.arange(H + 1), z0, stage, cons, terminal_cost=terminal,
                            initial_guess=guess, print_summary=False)
    return time.perf_counter() - t0, bool(res.success), np.asarray(res.inputs)[:, 0] / S


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference-solves", type=int, default=3)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    plant = load_plant("press8")
    spec = parse_design({"design": {"strategy": "mpc", "speeds": [1.0]},
                         "robustness": {"ms_max": 2.0, "pm_min": 30.0, "gm_min": 1.7}},
                        "<bench>")
    doc = design(spec, plant)
    ctrl = Recording(doc, plant)
    Simulator(plant).run(get_scenario("tension-step"), controller=ctrl)
    t = np.array(ctrl.solve_times)
    its = np.array(ctrl.iterations)
    prob = ctrl.problems[0]
    print(f"regctl MPC on press8: condensed QP, {prob.na} prediction states (augmented "
          f"design model), {prob.m} compensators, horizon {prob.H} repeats, "
          f"{prob.n_variables} QP variables ({prob.H * prob.m} commands + {prob.ne} slacks), "
          f"{prob.Acon.shape[0]} constraint rows, terminal cost = LQG cost to go")
    print(f"  OSQP, warm start, {len(t)} solves in closed loop: "
          f"median {1e3 * np.median(t):.2f} ms, p99 {1e3 * np.percentile(t, 99):.2f} ms, "
          f"max {1e3 * t.max():.2f} ms; iterations median {np.median(its):.0f}, max "
          f"{its.max()}; fallbacks {ctrl.fallbacks}, statuses {ctrl.statuses}")
    ref_t, diffs, e_peak = [], [], 0.0
    # the instances with the largest moves (the tension-step transient)
    order = sorted(range(len(ctrl.instances)), key=lambda i: -ctrl.instances[i][2])
    for i in sorted(order[:args.reference_solves]):
        z0, rate_step, _ = ctrl.instances[i]
        dt, ok, u_ref = reference_solve(prob, z0, rate_step)
        sol = prob.solve(z0, rate_step)
        ref_t.append(dt)
        if ok and sol.command is not None:
            diffs.append(float(np.max(np.abs(u_ref - sol.command))))
            e = prob.Ee @ z0 + prob.Eu @ (sol.plan.ravel() * U_SCALE)
            e_peak = max(e_peak, float(np.max(np.abs(e))))
    med_ref = float(np.median(ref_t))
    soft = "inactive" if e_peak < prob.e_max else "ACTIVE: not the same problem"
    print(f"  control.optimal (SLSQP) on the same problem, {len(ref_t)} instances "
          f"({len(diffs)} converged): median {1e3 * med_ref:.0f} ms; first-move "
          f"difference to OSQP {1e6 * max(diffs) if diffs else float('nan'):.3f} µm "
          f"(moves up to {1e6 * max(ctrl.instances[i][2] for i in order[:1]):.1f} µm); "
          f"predicted |e| <= {e_peak:.1f} µm (soft tolerance {prob.e_max:.0f} µm: {soft})")
    print(f"  ratio control.optimal / regctl (median): {med_ref / np.median(t):.0f}x")
    print(f"  goal median <= 1 ms: {'met' if np.median(t) <= 1e-3 else 'not met'}; "
          f"p99 <= 5 ms: {'met' if np.percentile(t, 99) <= 5e-3 else 'not met'}")
    # the same run with limits that bind (press8's own never do in tension-step)
    tight = plant.with_units(compensator_stroke=BINDING[0], compensator_rate=BINDING[1])
    ctrl = MPCController(doc, tight)
    res = Simulator(tight).run(get_scenario("tension-step"), controller=ctrl)
    t, its = np.array(ctrl.solve_times), np.array(ctrl.iterations)
    at_stroke = max(float(np.max(np.abs(res.signals[f"dl_{k}"]))) for k in range(2, 9))
    print(f"  with binding limits ({1e6 * BINDING[0]:.0f} µm stroke, {1e6 * BINDING[1]:.0f} µm/s; "
          f"largest |dl| {1e6 * at_stroke:.1f} µm): median {1e3 * np.median(t):.2f} ms, p99 "
          f"{1e3 * np.percentile(t, 99):.2f} ms; iterations median {np.median(its):.0f}, max "
          f"{its.max()}; fallbacks {ctrl.fallbacks}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
