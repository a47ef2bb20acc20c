"""Simulator speed: regctl's compiled RK4 against scipy's LSODA on the same RHS.

Prints, in one run on one core:
* simulated seconds per wall-clock second for the default 8-unit press, all
  paper effects on, ``steady`` scenario;
* a reference integration of the *same* right-hand side (same generated C
  code) with ``scipy.integrate.solve_ivp(method="LSODA")`` and the exact
  CasADi Jacobian, at tolerances that reproduce regctl's registration-error
  trajectory within 1 µm RMS, and the ratio;
* the cost for 2, 8 and 32 units.

Usage: python benchmarks/bench_simulate.py [--duration S]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).parent))
from presses import line_press  # noqa: E402

from regctl.integrator import _compile, _compiler  # noqa: E402
from regctl.plant import load_plant  # noqa: E402
from regctl.registration import History, registration_error  # noqa: E402
from regctl.scenarios import get_scenario  # noqa: E402
from regctl.simulate import Simulator  # noqa: E402


def one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def regctl_run(plant, duration: float, repeat: int = 3):
    sim = Simulator(plant)
    sim.run(get_scenario("steady"), duration=5.0)  # compile + warm cache
    best = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = sim.run(get_scenario("steady"), duration=duration)
        wall = time.perf_counter() - t0
        best = wall if best is None else min(best, wall)
    return res, best


def lsoda_run(plant, duration: float, rtol: float, atol: float, reference=None):
    sim = Simulator(plant)
    model = sim.model
    from regctl.trim import trim

    op = trim(model, plant.line.nominal_speed)
    p = model.P.numeric
    w = op.w.copy()
    w[model.layout.input_index["splice_at"]] = 1e30
    jac = ca.Function("bench_jac", [model.x, model.w, model.p],
                      [ca.densify(ca.jacobian(model.rhs, model.x))])
    names = sim_names(sim)
    out = ca.Function("bench_out", [model.x, model.w, model.p],
                      [ca.vertcat(*[model.alg[n] for n in names])])
    lib = Path(tempfile.mkdtemp()) / "bench_rhs.so"
    _compile([model.rhs_function, jac, out], lib, _compiler(), False)
    f = ca.external("press_rhs", str(lib))
    J = ca.external("bench_jac", str(lib))
    Y = ca.external("bench_out", str(lib))

    def rhs(_t, x):
        return np.asarray(f(x, w, p)).ravel()

    def jacobian(_t, x):
        return np.asarray(J(x, w, p))

    t_rec = np.arange(0, duration + 1e-9, plant.simulation.record_step)
    t0 = time.perf_counter()
    sol = solve_ivp(rhs, (0, duration), op.x, method="LSODA", t_eval=t_rec, rtol=rtol,
                    atol=atol, jac=jacobian)
    wall = time.perf_counter() - t0
    ys = np.column_stack([np.asarray(Y(sol.y[:, i], w, p)).ravel() for i in range(sol.y.shape[1])])
    # the same registered start as regctl's run (its register reference subtracted)
    hist = History(sol.t, {n: ys[i] for i, n in enumerate(names)}, reference=dict(reference or {}))
    return hist, wall, sim.model


def sim_names(sim: Simulator) -> list[str]:
    from regctl.integrator import _record_names

    return _record_names(sim.model)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--ref-duration", type=float, default=30.0)
    args = ap.parse_args()
    one_core()
    plant = load_plant("press8")
    print(f"regctl simulator benchmark, default press8 ({plant.n_units} units), steady, one core")
    res, wall = regctl_run(plant, args.duration)
    rate = args.duration / wall
    print(f"  regctl RK4 (compiled C): {args.duration:.0f} s simulated in {wall:.3f} s "
          f"= {rate:.0f}x real time (step {1e3 * res.info['step_s']:.2f} ms)")

    # LSODA reference on the same RHS, tightened until within 1 um RMS
    short, _ = regctl_run(plant, args.ref_duration, repeat=1)
    t_short = short.history.t
    e_ours = registration_error(short.history, Simulator(plant).model, t_short)
    for rtol in (1e-6, 1e-7, 1e-8, 1e-9):
        hist, wall_ref, model = lsoda_run(plant, args.ref_duration, rtol, rtol * 1e-3,
                                          reference=short.history.reference)
        e_ref = registration_error(hist, model, t_short)
        rms = max(np.sqrt(np.mean((e_ref[k] - e_ours[k]) ** 2)) for k in e_ref)
        print(f"  LSODA rtol {rtol:.0e}: registration RMS difference {1e6 * rms:.3f} µm, "
              f"{args.ref_duration / wall_ref:.1f}x real time")
        if rms < 1e-6:
            break
    ref_rate = args.ref_duration / wall_ref
    print(f"  reference solve_ivp LSODA (same C RHS, exact Jacobian): {ref_rate:.1f}x real time")
    print(f"  ratio regctl / LSODA: {rate / ref_rate:.1f}x")
    print(f"  goals: >= 100x real time (must), 500x real time and 50x the reference (goal): "
          f"{'met' if rate >= 500 and rate / ref_rate >= 50 else 'not all met'}")

    print("scaling with the number of units (steady, 60 s simulated):")
    base = None
    for n in (2, 8, 32):
        pl = load_plant("press2") if n == 2 else (plant if n == 8 else line_press(n))
        r, w_n = regctl_run(pl, 60.0, repeat=2)
        per_unit = w_n / 60.0 / n * 1e6
        base = base or per_unit
        print(f"  {n:3d} units: {60.0 / w_n:7.0f}x real time, {1e3 * w_n / 60:.3f} ms wall per "
              f"simulated s, {per_unit:.1f} µs per unit per simulated s "
              f"({per_unit / base:.2f} of the 2-unit cost per unit)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
