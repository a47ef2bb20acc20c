"""How small can any compensator make the speed-ramp's register peaks?

A lower bound on the mean over colours of the peak true register error on
``speed-ramp`` (doctor blades off, no sensor noise), for every controller
that

* learns of the ramp when it starts (its commands before the ramp are those
  of a settled press: zero),
* changes its commands once per slot (a print repeat of cylinder 1, or
  ``--split`` slots per repeat), the compensators following at their servo
  bandwidth and rate limit,

and knows everything else, including the whole ramp once it has started.
The press is linearised *along the ramp* by finite differences of the
nonlinear simulator itself (a 10 um command pulse per compensator and slot),
so the bound is that of the model every other command uses; the optimal
commands are then found by a linear programme (scipy's HiGHS) minimising the
mean over colours of max |e_k(t)|, with the constraints added where the
full-resolution record (10 ms) exceeds the bound until none does.  Finally
the optimal commands are replayed on the nonlinear press, which checks the
linearisation (the realised peaks are printed beside the LP's).

Printed per colour: open loop, the bound, the replay, and the closed loop of
every ``--gains`` file on the same scenario.  Runs ~5 minutes on press8.

Usage: python benchmarks/ramp_bound.py [PLANT] [--gains GAINS.json ...] [--split N]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, before numpy loads

import numpy as np  # noqa: E402
from scipy.optimize import linprog  # noqa: E402

from regctl.linear_sim import repeat_instants  # noqa: E402
from regctl.plant import load_plant  # noqa: E402
from regctl.scenarios import get_scenario  # noqa: E402
from regctl.simulate import Simulator  # noqa: E402

DELTA = 10e-6  #: m, command pulse of the finite differences
CALL = 0.01  #: s, call period of the schedule controller (slot edges to 10 ms)


class Schedule:
    """Commands u[slot] [m] held from slot edge to slot edge (zero outside)."""

    sample_time = CALL

    def __init__(self, edges: np.ndarray, u: np.ndarray):
        self.edges, self.u = edges, u

    def reset(self, n_units: int, speed: float) -> None:
        pass

    def step(self, obs) -> np.ndarray:
        i = int(np.searchsorted(self.edges, obs.t + 1e-9, side="right")) - 1
        if 0 <= i < len(self.u):
            return self.u[i].copy()
        return np.zeros(self.u.shape[1])


def errors(sim: Simulator, sc, ctrl) -> tuple[np.ndarray, np.ndarray]:
    res = sim.run(sc, controller=ctrl, seed=0)
    n = res.plant.n_units
    return res.t, np.array([res.signals[f"etrue_{k}"] for k in range(2, n + 1)])


def solve_lp(e0: np.ndarray, S: np.ndarray, keep: np.ndarray, stroke: float,
             tol: float = 0.05e-6) -> tuple[np.ndarray, np.ndarray, int]:
    """Commands c (n_var) and per-colour peaks p minimising mean(p) subject to
    |e0 + S c| <= p on the samples ``keep`` (constraint generation over all)."""
    ne, nt = e0.shape
    nv = S.shape[0]
    scale = 1e6  # work in um
    rows = np.flatnonzero(keep)
    active = set(rows[::10]) | set(rows[np.argsort(-np.max(np.abs(e0[:, rows]), axis=0))[:400]])
    for it in range(30):
        idx = np.array(sorted(active))
        blocks, b = [], []
        for k in range(ne):
            Sk = S[:, k, idx].T
            P = np.zeros((len(idx), ne))
            P[:, k] = -1.0
            blocks += [np.hstack([Sk, P]), np.hstack([-Sk, P])]
            b += [-e0[k, idx] * scale, e0[k, idx] * scale]
        r = linprog(np.r_[np.zeros(nv), np.ones(ne) / ne], A_ub=np.vstack(blocks),
                    b_ub=np.concatenate(b),
                    bounds=[(-stroke * scale, stroke * scale)] * nv + [(0, None)] * ne,
                    method="highs")
        if r.status != 0:
            raise RuntimeError(f"LP failed: {r.message}")
        c, p = r.x[:nv] / scale, r.x[nv:] / scale
        e = e0 + np.einsum("v,vkt->kt", c, S)
        over = np.abs(e[:, rows]) - p[:, None]
        if over.max() <= tol:
            return c, p, it + 1
        for k in range(ne):
            worst = rows[np.argsort(-over[k])[:200]]
            active |= set(worst[over[k][np.argsort(-over[k])[:200]] > tol])
    raise RuntimeError("constraint generation did not converge")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("plant", nargs="?", default="press8")
    ap.add_argument("--gains", nargs="*", default=[])
    ap.add_argument("--split", type=int, default=1, help="command slots per repeat")
    a = ap.parse_args()
    t0 = time.perf_counter()
    plant = load_plant(a.plant).with_effect("doctor_blade", enabled=False)
    sc = get_scenario("speed-ramp")
    sim = Simulator(plant)
    m = plant.n_units - 1
    rep = repeat_instants(plant, sc, sc.duration)
    if a.split > 1:
        sub = rep[:-1, None] + np.diff(rep)[:, None] * np.arange(a.split)[None] / a.split
        rep = np.r_[sub.ravel(), rep[-1]]
    edges = np.round(rep[rep >= sc.ramp_start - 1e-9] / CALL) * CALL
    edges = np.unique(np.r_[edges, sc.duration])
    n_slot = len(edges) - 1
    t, e0 = errors(sim, sc, None)
    after = t >= 0.0
    S = np.zeros((m * n_slot, m, len(t)))
    for j in range(m):
        for i in range(n_slot):
            u = np.zeros((n_slot, m))
            u[i, j] = DELTA
            S[j * n_slot + i] = (errors(sim, sc, Schedule(edges, u))[1] - e0) / DELTA
        print(f"  responses of compensator {j + 2}: {time.perf_counter() - t0:.0f} s", flush=True)
    stroke = min(plant.unit(k - 1).compensator_stroke for k in range(2, plant.n_units + 1))
    c, p, iters = solve_lp(e0, S, after, stroke)
    u_opt = c.reshape(m, n_slot).T
    _, e_rep = errors(sim, sc, Schedule(edges, u_opt))
    um = 1e6
    print(f"\n{a.plant} speed-ramp, blades off, no sensor noise: {n_slot} slots "
          f"({a.split} per repeat) x {m} compensators, LP in {iters} rounds, "
          f"{time.perf_counter() - t0:.0f} s")
    print("colour           " + " ".join(f"{k:6d}" for k in range(2, m + 2)) + "   mean")
    rows = [("open loop", np.max(np.abs(e0[:, after]), axis=1)),
            ("bound (LP)", p),
            ("bound replayed", np.max(np.abs(e_rep[:, after]), axis=1))]
    if a.gains:
        import json

        from regctl.closedloop import warmup_time
        from regctl.design import strategies  # noqa: F401
        from regctl.design.engine import controller_from_gains

        for g in a.gains:
            doc = json.load(open(g))
            res = sim.run(sc, controller=controller_from_gains(doc, plant), seed=0,
                          warmup=warmup_time(plant, sc, None))
            keep = res.t >= 0.0
            rows.append((os.path.basename(g), np.array(
                [np.max(np.abs(res.signals[f"etrue_{k}"][keep])) for k in range(2, m + 2)])))
    for name, v in rows:
        print(f"{name:16s} " + " ".join(f"{x * um:6.1f}" for x in v) + f" {np.mean(v) * um:6.1f}")
    print(f"largest optimal command {np.max(np.abs(u_opt)) * um:.0f} um")


if __name__ == "__main__":
    main()
