"""How small can any compensator make the speed-ramp's register peaks?

A lower bound on the mean over colours of the peak true register error on
``speed-ramp`` (doctor blades off, no sensor noise), for every controller
that

* learns of the ramp when it starts (its commands before the ramp are those
  of a settled press: zero),
* changes its commands once per slot (a print repeat of cylinder 1, or
  ``--split`` slots per repeat), holding them over the slot or (``--hold
  ramp``, the coupled designs' default) ramping them from knot to knot, the
  compensators following at their servo bandwidth and rate limit (the LP's
  commands keep within the rate limit and within ``--trust``, 5 mm, where
  the finite differences hold: unbounded, the ramped LP moved 30 mm, 0.6 %
  of web strain, and its replay was 10x off),

and knows everything else, including the whole ramp once it has started.
The press is linearised *along the ramp* by finite differences of the
nonlinear simulator itself (a 10 um command pulse, or hat, per compensator and slot),
so the bound is that of the model every other command uses; the optimal
commands are then found by a linear programme (scipy's HiGHS) minimising the
mean over colours of max |e_k(t)|, with the constraints added where the
full-resolution record (10 ms) exceeds the bound (constraint generation; the
LP on a subset of the samples is a relaxation, so its optimum is a lower
bound, and what its commands give on the full record an upper one).  Finally
the commands are replayed on the nonlinear press, which checks the
linearisation (the realised peaks are printed beside the LP's).

Printed per colour: open loop, the LP's peaks, the replay, and the closed
loop of every ``--gains`` file on the same scenario; the bound is the mean of
the LP's peaks.  Runs ~15 minutes on press8 (11 of them for the responses,
which ``--cache`` keeps).  Latest, press8: held 25.6 um (replayed 27.7),
ramped 25.7 um (replayed 26.4); open loop 35.5 um, the ramped-command LQG
30.3 um.  ``ramp_bound_blades.py`` asks the same with the blades running.

``--blades drag`` runs the blades without their wave (``load_gradient`` = 0:
the blades' mean drag, which grows with the speed and moves the registers by
up to 18 um over the ramp; open loop 49.4 um), so the press before the ramp is
settled at zero register and the bound is that of a controller that holds it
there and has removed the wave entirely.  ``--clock ramp`` counts the slots in
repeats of web from the ramp's start, as the ramp plan does, instead of the
first repeat of cylinder 1 after it (1.24 s later on press8's ramp, whose
commands then sit still for most of a repeat).  Latest, press8, blades' drag:
repeat clock, held 33.0 um (replayed 34.3), ramped 33.1 um (33.4); ramp
clock, ramped, 29.1 um (its commands 29.4 um on the linearisation, replayed
29.7 um), the same with ``--trust`` 0.2 mm (the trust region does not bind
the optimum: 0.2 mm of span change is at most 4e-5 of strain on a 4.7 m
span, 11 % of the 600 N tension, where 5 mm would slacken the web); with
two knots per repeat (``--split 2 --clock ramp --trust 0.2e-3``, two rounds)
28.6 um, replayed 29.4 um.

The answer is written in docs/findings.md ("Why the speed ramp falls short of
the target": the blades-off bound and the bound for controllers that regulate
to zero).

Usage: python studies/ramp_bound.py [PLANT] [--gains GAINS.json ...] [--split N]
[--hold step|ramp] [--blades off|drag] [--clock repeat|ramp] [--trust M]
[--cache FILE.npy]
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
    """Commands u[slot] [m] held from slot edge to slot edge (zero outside),
    or with ``ramp`` knots: over slot i the command ramps from u[i-1] (0 for
    the first) to u[i], as the coupled designs' ``command_hold = "ramp"``."""

    sample_time = CALL

    def __init__(self, edges: np.ndarray, u: np.ndarray, ramp: bool = False):
        self.edges, self.u, self.ramp = edges, u, ramp

    def reset(self, n_units: int, speed: float) -> None:
        pass

    def step(self, obs) -> np.ndarray:
        i = int(np.searchsorted(self.edges, obs.t + 1e-9, side="right")) - 1
        if not 0 <= i < len(self.u):
            return np.zeros(self.u.shape[1])
        if not self.ramp:
            return self.u[i].copy()
        # each command is held for a call: the ramp's value mid-call
        s = (obs.t + 0.5 * CALL - self.edges[i]) / (self.edges[i + 1] - self.edges[i])
        prev = self.u[i - 1] if i else np.zeros(self.u.shape[1])
        return prev + min(max(s, 0.0), 1.0) * (self.u[i] - prev)


def errors(sim: Simulator, sc, ctrl) -> tuple[np.ndarray, np.ndarray]:
    res = sim.run(sc, controller=ctrl, seed=0)
    n = res.plant.n_units
    return res.t, np.array([res.signals[f"etrue_{k}"] for k in range(2, n + 1)])


def rate_rows(seqs: list[list[int]], lengths: list[np.ndarray], rate: float, nv: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """(G, h) with |G c| <= h: the compensators' rate limit on command
    sequences.  ``seqs`` lists variable indices in time order (a command
    before the first is 0); ``lengths`` the slots' durations [s].  A held
    command must reach its value within its slot, a ramped one ramps from the
    previous knot over it: either way |c_i - c_{i-1}| <= rate x slot."""
    rows, h = [], []
    for seq, dur in zip(seqs, lengths, strict=True):
        for n, v in enumerate(seq):
            g = np.zeros(nv)
            g[v] = 1.0
            if n:
                g[seq[n - 1]] = -1.0
            rows.append(g)
            h.append(rate * dur[n])
    return np.array(rows), np.array(h)


def peak_lp(blocks: list, b: list, nv: int, ne: int, stroke: float, scale: float,
            rates=None) -> tuple[np.ndarray, np.ndarray]:
    """Solve one round's LP: variables [c (nv), p (ne)] in units of 1/scale,
    min mean(p) s.t. the rows ``blocks`` x <= ``b``, |c| <= stroke and the
    rate rows ``rates`` (:func:`rate_rows`).  Returns (c, p) in SI."""
    if rates is not None:
        G, h = rates
        Z = np.zeros((G.shape[0], ne))
        blocks = blocks + [np.hstack([G, Z]), np.hstack([-G, Z])]
        b = b + [h * scale, h * scale]
    r = linprog(np.r_[np.zeros(nv), np.ones(ne) / ne], A_ub=np.vstack(blocks),
                b_ub=np.concatenate(b),
                bounds=[(-stroke * scale, stroke * scale)] * nv + [(0, None)] * ne,
                method="highs-ipm")
    if r.status != 0:
        raise RuntimeError(f"LP failed: {r.message}")
    return r.x[:nv] / scale, r.x[nv:] / scale


def solve_lp(e0: np.ndarray, S: np.ndarray, keep: np.ndarray, stroke: float,
             tol: float = 0.1e-6, rounds: int = 2, rates=None
             ) -> tuple[np.ndarray, np.ndarray, float]:
    """Commands c (n_var) and per-colour peaks p minimising mean(p) subject to
    |e0 + S c| <= p on the samples ``keep``, by constraint generation: the LP
    on a subset of the samples is a relaxation, so its optimum mean(p) is a
    lower bound of the full problem's; the full record's peaks under its
    commands are an upper one.  Samples where those exceed p are added until
    they do by less than ``tol`` [m].  ``rates``: (G, h) of :func:`rate_rows`.
    Returns (c, p, upper bound)."""
    ne, nt = e0.shape
    nv = S.shape[0]
    scale = 1e6  # work in um
    rows = np.flatnonzero(keep)
    big = np.max(np.abs(e0[:, rows]), axis=0)
    active = set(rows[::5]) | set(rows[big >= np.quantile(big, 0.98)])
    for it in range(rounds):
        idx = np.array(sorted(active))
        blocks, b = [], []
        for k in range(ne):
            Sk = S[:, k, idx].T
            P = np.zeros((len(idx), ne))
            P[:, k] = -1.0
            blocks += [np.hstack([Sk, P]), np.hstack([-Sk, P])]
            b += [-e0[k, idx] * scale, e0[k, idx] * scale]
        c, p = peak_lp(blocks, b, nv, ne, stroke, scale, rates)
        e = e0 + np.einsum("v,vkt->kt", c, S)
        full = np.max(np.abs(e[:, rows]), axis=1)
        print(f"  LP round {it + 1}: {len(idx)} samples, bound {np.mean(p) * 1e6:.2f} um, "
              f"its commands give {np.mean(full) * 1e6:.2f} um", flush=True)
        over = np.abs(e[:, rows]) - p[:, None]
        if over.max() <= tol:
            break
        for k in range(ne):
            order = np.argsort(-over[k])[:100]
            active |= set(rows[order[over[k][order] > tol]])
    return c, p, float(np.mean(full))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("plant", nargs="?", default="press8")
    ap.add_argument("--gains", nargs="*", default=[])
    ap.add_argument("--trust", type=float, default=5e-3,
                    help="m: largest command the LP may use (the linearisation's range; "
                         "30 mm moves strain the web 0.6 %% and replay 10x off)")
    ap.add_argument("--split", type=int, default=1, help="command slots per repeat")
    ap.add_argument("--hold", choices=("step", "ramp"), default="step",
                    help="commands held over a slot, or ramped from knot to knot")
    ap.add_argument("--blades", choices=("off", "drag"), default="off",
                    help="doctor blades off, or running without their wave (load_gradient "
                         "= 0: the blades' mean drag, which grows with the speed)")
    ap.add_argument("--clock", choices=("repeat", "ramp"), default="repeat",
                    help="slot edges on cylinder 1's repeat clock (the first after the ramp "
                         "starts), or repeats of web counted from the ramp's start (as the "
                         "ramp plan's slots are)")
    ap.add_argument("--cache", help="a .npy file for the responses (reused if it exists)")
    ap.add_argument("--save", help="a .npz file for the optimal commands (edges [s], u [m], "
                                   "hold)")
    ap.add_argument("--rounds", type=int, default=2,
                    help="constraint-generation rounds (each ~2 min on press8; the bound "
                         "rises little after the second)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    ramp = a.hold == "ramp"
    plant = load_plant(a.plant)
    if a.blades == "off":
        plant = plant.with_effect("doctor_blade", enabled=False)
    else:
        plant = plant.with_effect("doctor_blade", load_gradient=0.0)
    sc = get_scenario("speed-ramp")
    sim = Simulator(plant)
    m = plant.n_units - 1
    # whole repeats of web from t = 0, or from the ramp's start
    rep = repeat_instants(plant, sc, sc.duration,
                          start=sc.ramp_start if a.clock == "ramp" else 0.0)
    if a.split > 1:
        sub = rep[:-1, None] + np.diff(rep)[:, None] * np.arange(a.split)[None] / a.split
        rep = np.r_[sub.ravel(), rep[-1]]
    edges = np.round(rep[rep >= sc.ramp_start - 1e-9] / CALL) * CALL
    edges = np.unique(np.r_[edges, sc.duration])
    n_slot = len(edges) - 1
    t, e0 = errors(sim, sc, None)
    after = t >= 0.0
    cache = a.cache and os.path.isfile(a.cache)
    if cache:
        S = np.load(a.cache)
    else:
        S = np.zeros((m * n_slot, m, len(t)))
        for j in range(m):
            for i in range(n_slot):
                u = np.zeros((n_slot, m))
                u[i, j] = DELTA
                S[j * n_slot + i] = (errors(sim, sc, Schedule(edges, u, ramp))[1] - e0) / DELTA
            print(f"  responses of compensator {j + 2}: {time.perf_counter() - t0:.0f} s",
                  flush=True)
        if a.cache:
            np.save(a.cache, S)
    # within the stroke, and within the range where the finite differences
    # hold (--trust; the replay on the nonlinear press checks it)
    stroke = min([a.trust] + [plant.unit(k - 1).compensator_stroke
                              for k in range(2, plant.n_units + 1)])
    rate = min(plant.unit(k - 1).compensator_rate for k in range(2, plant.n_units + 1))
    rates = rate_rows([list(range(j * n_slot, (j + 1) * n_slot)) for j in range(m)],
                      [np.diff(edges)] * m, rate, m * n_slot)
    t_lp = time.perf_counter()
    c, p, upper = solve_lp(e0, S, after, stroke, rounds=a.rounds, rates=rates)
    print(f"  LP: {time.perf_counter() - t_lp:.0f} s", flush=True)
    u_opt = c.reshape(m, n_slot).T
    if a.save:
        np.savez(a.save, edges=edges, u=u_opt, ramp=ramp)
    _, e_rep = errors(sim, sc, Schedule(edges, u_opt, ramp))
    um = 1e6
    blades = "blades off" if a.blades == "off" else "blades' drag without their wave"
    print(f"\n{a.plant} speed-ramp, {blades}, no sensor noise: {n_slot} slots "
          f"({a.split} per repeat, commands {'ramped' if ramp else 'held'}) x {m} compensators, "
          f"{time.perf_counter() - t0:.0f} s; "
          f"the bound is the LP's (a relaxation: a lower bound), its commands reach "
          f"{upper * 1e6:.1f} um on the linearisation")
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
