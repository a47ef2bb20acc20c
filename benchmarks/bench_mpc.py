"""MPC solve time on the 8-unit coupled problem, against python-control.

Prints, in one run: the per-step OSQP solve time of regctl's rate-
constrained MPC (warm-started, fixed adaptive_rho_interval) over a
closed-loop ``tension-step`` run on press8 (median and 99th percentile), and
``control.optimal`` solving the same QP (same prediction model, horizon,
weights, stroke and rate limits; the rate rows expressed through a state that
holds the previous command) from the first states of that run, and the ratio.
The soft output constraint is inactive in these instances (|e| well inside
100 µm), so both solve the same problem.  Goal: median <= 1 ms, p99 <= 5 ms.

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
from regctl.design.mpc_runtime import MPCController  # noqa: E402
from regctl.design.spec import parse_design  # noqa: E402
from regctl.plant import load_plant  # noqa: E402
from regctl.scenarios import get_scenario  # noqa: E402
from regctl.simulate import Simulator  # noqa: E402


class Recording(MPCController):
    """Records the QP instances (x0, u_prev) it solves."""

    def _new_target(self, period):
        d = self.designs[self.j]
        self.instances = getattr(self, "instances", [])
        self.instances.append((self.filter.x[self._pred_index(d)].copy(), self.target.copy(),
                               period))
        return super()._new_target(period)


def reference_solve(prob, x0, u_prev, horizon):
    """The same QP with control.optimal (scipy SLSQP), scaled variables."""
    import control
    import control.optimal as opt
    from scipy.optimize import LinearConstraint

    A, B, C = prob.A, prob.B, prob.C  # scaled: u in µm, xs = x / tx
    n, m = B.shape
    # augmented state [xs, u_prev]: the rate rows become per-step constraints
    Aa = np.block([[A, np.zeros((n, m))], [np.zeros((m, n)), np.zeros((m, m))]])
    Ba = np.vstack([B, np.eye(m)])
    sys_ = control.ss(Aa, Ba, np.eye(n + m), 0, dt=1)
    Ce = C * prob.e_scale  # e in µm
    w = prob.weights
    Q = np.zeros((n + m, n + m))
    Q[:n, :n] = w.q_error * Ce.T @ Ce
    if prob.Cextra is not None:
        Q[:n, :n] += prob.q_extra * (prob.Cextra * prob.e_scale).T @ (prob.Cextra * prob.e_scale)
    R = (w.r_input + w.r_rate) * np.eye(m)
    # du^2 = (u - u_prev)^2: cross term through the augmented state
    S = np.zeros((n + m, m))
    S[n:, :] = -w.r_rate * np.eye(m)
    Qx = Q.copy()
    Qx[n:, n:] += w.r_rate * np.eye(m)

    def cost(x, u):
        return float(x @ Qx @ x + u @ R @ u + 2 * x @ S @ u)

    stroke = prob.stroke
    rate = prob.rate_step
    lin = np.hstack([np.zeros((m, n)), -np.eye(m), np.eye(m)])  # u - u_prev
    cons = [opt.input_range_constraint(sys_, -stroke, stroke),
            LinearConstraint(lin, -rate, rate)]
    x0a = np.r_[x0 / prob.tx, u_prev * prob.u_scale]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = opt.solve_ocp(sys_, np.arange(horizon), x0a, cost, cons,
                            initial_guess=np.zeros((m, horizon)))
    return time.perf_counter() - t0, res.success, np.asarray(res.inputs)[:, 0] / prob.u_scale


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
    prob = next(iter(ctrl.problems.values()))
    print(f"regctl MPC on press8: {prob.n} prediction states, {prob.m} compensators, horizon "
          f"{prob.H}, {prob.nz} QP variables, {prob.Acon.shape[0]} constraint rows")
    print(f"  OSQP, warm start, {len(t)} solves in closed loop: "
          f"median {1e3 * np.median(t):.2f} ms, "
          f"p99 {1e3 * np.percentile(t, 99):.2f} ms, fallbacks {ctrl.fallbacks}, "
          f"statuses {ctrl.statuses}")
    ref_t = []
    diffs = []
    for x0, u_prev, _period in ctrl.instances[1:1 + args.reference_solves]:
        dt, ok, u_ref = reference_solve(prob, x0, u_prev, prob.H)
        u_ours, _, _ = prob.solve(x0, u_prev, np.zeros(1))
        ref_t.append(dt)
        if ok and u_ours is not None:
            diffs.append(float(np.max(np.abs(u_ref - u_ours))))
    med_ref = float(np.median(ref_t))
    print(f"  control.optimal (SLSQP) on the same QP, {len(ref_t)} instances: median "
          f"{1e3 * med_ref:.0f} ms; first-move difference to OSQP "
          f"{1e6 * max(diffs) if diffs else float('nan'):.3f} µm")
    print(f"  ratio control.optimal / regctl (median): {med_ref / np.median(t):.0f}x")
    print(f"  goal median <= 1 ms: {'met' if np.median(t) <= 1e-3 else 'not met'}; "
          f"p99 <= 5 ms: {'met' if np.percentile(t, 99) <= 5e-3 else 'not met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
