"""How small can a compensator make the speed-ramp's peaks with the blades running?

``ramp_bound.py`` bounds the ramp's own peaks (doctor blades off).  The
-50 % target is against the open loop *with* the blades running, so the
question left is whether the blades' share can be cancelled during the
ramp.  A controller knows the blades' periodic torque (it is there before the
ramp), but not the ramp before it starts; without that causality the bound
would let the commands before the ramp prepare for it.  So the bound here is
over two worlds that share the commands before the ramp:

* the ramp world (``speed-ramp``, blades on): score = mean over colours of
  the peak of |e_k| after the ramp starts (what ``compare`` scores);
* the world where the speed stays (blades on): its |e_k| must stay within
  ``--steady-peak`` (default 7 um, the ramped-command LQG's own steady peak
  at 0.6 m/s) from ``--settle`` seconds on, with commands of its own after
  the ramp would have started.

Any causal controller that holds the steady press to that peak gives a
feasible point (its commands before the ramp are the same in both worlds),
so the LP's optimum is a lower bound on its ramp peak.  Everything else is
as in ``ramp_bound.py``: commands changed once per repeat (held or ramped),
the press linearised by finite differences of the nonlinear simulator along
each world, no sensor noise, the whole ramp known once it has started, and
the optimal commands replayed on the nonlinear press.  The ramp starts
later than in ``speed-ramp`` by ``compare``'s warm-up less whole crank
periods, so that the blades stand where ``compare`` has them when it starts
(the open loop printed is ``compare``'s); the commands are free from
``--free-before`` seconds before the ramp (zero earlier), and the flat
world's bound holds from ``--settle`` seconds after that.

The responses take ~23 minutes on press8 with 2 workers (``--cache`` keeps
them), the LP rounds ~25 minutes more (``--rounds 3``).  Latest, press8,
held commands, steady peak 7 um, 3 rounds: lower bound 24.6 um; the LP's
commands give 25.8 um, replayed on the nonlinear press 25.8 um, the steady
world within 1.05 x its bound; open loop 59.9 um.  So 50 % (30.0 um) is not
ruled out.

The answer is written in docs/findings.md ("Why the speed ramp falls short of
the target", the bound with the blades running).

Usage: python studies/ramp_bound_blades.py [PLANT] [--steady-peak UM ...]
[--hold step|ramp] [--workers N] [--rounds N] [--cache FILE.npz] [--gains GAINS.json ...]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, before numpy loads

import numpy as np  # noqa: E402

from regctl.linear_sim import repeat_instants  # noqa: E402
from regctl.plant import load_plant  # noqa: E402
from regctl.rampbound import CALL, DELTA, Schedule, errors, peak_lp, rate_rows  # noqa: E402
from regctl.scenarios import get_scenario  # noqa: E402
from regctl.simulate import Simulator  # noqa: E402

_SIM: dict = {}


def _response(args) -> np.ndarray:
    """(e(pulse) - e0) / DELTA of one slot and compensator, float32."""
    plant_name, world, edges, n_slot, m, i, j, ramp, lead = args
    key = (plant_name, world, lead)
    if key not in _SIM:
        plant = load_plant(plant_name)
        sc = _worlds(lead)[world]
        sim = Simulator(plant)
        _SIM[key] = (sim, sc, errors(sim, sc, None)[1])
    sim, sc, e0 = _SIM[key]
    u = np.zeros((n_slot, m))
    u[i, j] = DELTA
    return ((errors(sim, sc, Schedule(edges, u, ramp))[1] - e0) / DELTA).astype(np.float32)


def _worlds(lead: float) -> dict:
    ramp = get_scenario("speed-ramp").delayed(lead)
    return {"ramp": ramp, "flat": replace(ramp, ramp_to=None, name="flat")}


def compare_lead(plant, at_least: float) -> float:
    """A lead [s] >= ``at_least`` that puts the blades where ``compare`` has
    them when the ramp starts: its warm-up less whole crank periods at the
    initial speed (every crank turns at the same rate, so their phases repeat)."""
    from regctl.closedloop import warmup_time
    from regctl.model import crank_frequency

    sc = get_scenario("speed-ramp")
    w = warmup_time(plant, sc, None)
    periods = {round(1.0 / crank_frequency(plant, k, sc.initial_speed(plant)), 9)
               for k in range(1, plant.n_units + 1)}
    if len(periods) != 1:
        raise SystemExit("the cranks turn at different rates: no common lead")
    period = periods.pop()
    return w - np.floor((w - at_least) / period) * period


def _edges(plant, sc) -> np.ndarray:
    rep = repeat_instants(plant, sc, sc.duration)
    edges = np.round(rep / CALL) * CALL
    return np.unique(np.r_[edges[edges < sc.duration - 1e-9], sc.duration])


def solve(e_r, S_r, keep_r, e_f, S_f, keep_f, cap, stroke, tol=0.1e-6, rounds=2, rates=None):
    """min mean(p) s.t. |e_r + S_r c| <= p (ramp world, samples keep_r) and
    |e_f + S_f c| <= cap (flat world, samples keep_f), by constraint
    generation (each round's LP is a relaxation: its optimum a lower bound).
    S_r, S_f: (n_var, n_colour, n_t) over the same variables c."""
    scale = 1e6
    ne = e_r.shape[0]
    nv = S_r.shape[0]
    rows_r, rows_f = np.flatnonzero(keep_r), np.flatnonzero(keep_f)
    act_r = set(rows_r[::10]) | set(rows_r[np.max(np.abs(e_r[:, rows_r]), 0)
                                           >= np.quantile(np.max(np.abs(e_r[:, rows_r]), 0),
                                                          0.98)])
    act_f = set(rows_f[::10])
    for it in range(rounds):
        ir, jf = np.array(sorted(act_r)), np.array(sorted(act_f))
        A, b = [], []
        for k in range(ne):
            Sk = S_r[:, k, ir].T.astype(float)
            P = np.zeros((len(ir), ne))
            P[:, k] = -1.0
            A += [np.hstack([Sk, P]), np.hstack([-Sk, P])]
            b += [-e_r[k, ir] * scale, e_r[k, ir] * scale]
            Fk = S_f[:, k, jf].T.astype(float)
            Z = np.zeros((len(jf), ne))
            A += [np.hstack([Fk, Z]), np.hstack([-Fk, Z])]
            b += [(cap[k] - e_f[k, jf]) * scale, (cap[k] + e_f[k, jf]) * scale]
        c, p = peak_lp(A, b, nv, ne, stroke, scale, rates)
        er = e_r + np.einsum("v,vkt->kt", c, S_r)
        ef = e_f + np.einsum("v,vkt->kt", c, S_f)
        full_r = np.max(np.abs(er[:, rows_r]), axis=1)
        full_f = np.max(np.abs(ef[:, rows_f]), axis=1)
        print(f"  LP round {it + 1}: {len(ir)} + {len(jf)} samples, bound "
              f"{np.mean(p) * 1e6:.2f} um; its commands give {np.mean(full_r) * 1e6:.2f} um, "
              f"flat world worst {np.max(full_f / cap):.3f} x cap", flush=True)
        over_r = np.abs(er[:, rows_r]) - p[:, None]
        over_f = np.abs(ef[:, rows_f]) - cap[:, None]
        if over_r.max() <= tol and over_f.max() <= tol:
            break
        for k in range(ne):
            for over, rows, act in ((over_r, rows_r, act_r), (over_f, rows_f, act_f)):
                order = np.argsort(-over[k])[:100]
                act |= set(rows[order[over[k][order] > tol]])
    return c, p, full_r, full_f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("plant", nargs="?", default="press8")
    ap.add_argument("--steady-peak", type=float, nargs="*", default=[7.0],
                    help="um: the flat world's register bound (one LP per value)")
    ap.add_argument("--hold", choices=("step", "ramp"), default="step")
    ap.add_argument("--free-before", type=float, default=15.0,
                    help="s before the ramp from which the commands are free (zero before)")
    ap.add_argument("--settle", type=float, default=8.0,
                    help="s after the commands are free from which the flat world's bound "
                         "holds")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2,
                    help="constraint-generation rounds (press8: 24.2, 24.5, 24.6 um; "
                         "the third takes ~15 min)")
    ap.add_argument("--cache", help="a .npz file for the responses (reused if it exists)")
    ap.add_argument("--gains", nargs="*", default=[])
    ap.add_argument("--trust", type=float, default=5e-3,
                    help="m: largest command the LP may use (the linearisation's range; "
                         "30 mm moves strain the web 0.6 %% and replay 10x off)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    ramp = a.hold == "ramp"
    plant = load_plant(a.plant)
    m = plant.n_units - 1
    lead = compare_lead(plant, a.free_before + 1.0)
    worlds = _worlds(lead)
    sc_r, sc_f = worlds["ramp"], worlds["flat"]
    onset = sc_r.ramp_start
    ed_r, ed_f = _edges(plant, sc_r), _edges(plant, sc_f)
    # the slots from onset - free_before on are variables; earlier ones hold 0
    first = int(np.searchsorted(ed_r, onset - a.free_before - 1e-9))
    ed_r, ed_f = ed_r[first:], ed_f[first:]
    n_pre = int(np.sum(ed_r[:-1] < onset - 1e-9))
    # slots that start before the ramp are decided before it: shared
    assert np.allclose(ed_r[:n_pre], ed_f[:n_pre]), "the worlds' slots differ before the ramp"
    nr, nf = len(ed_r) - 1, len(ed_f) - 1
    # variables: [pre-ramp slots (shared), ramp world's later slots, flat world's later
    # slots] per compensator
    n_var = m * (n_pre + (nr - n_pre) + (nf - n_pre))
    sim = Simulator(plant)
    t, e_r = errors(sim, sc_r, None)
    t_f, e_f = errors(sim, sc_f, None)
    assert len(t) == len(t_f)
    if a.cache and os.path.isfile(a.cache):
        z = np.load(a.cache)
        R, F = z["R"], z["F"]
    else:
        jobs = [(a.plant, "ramp", ed_r, nr, m, i, j, ramp, lead)
                for j in range(m) for i in range(nr)]
        # a pulse before the ramp acts in both worlds, and differently after
        # the onset: the flat world needs its own response to every slot
        jobs += [(a.plant, "flat", ed_f, nf, m, i, j, ramp, lead)
                 for j in range(m) for i in range(nf)]
        if a.workers > 1:
            from multiprocessing import get_context

            with get_context("fork").Pool(a.workers) as pool:
                out = pool.map(_response, jobs, chunksize=4)
        else:
            out = [_response(jb) for jb in jobs]
        R = np.array(out[:m * nr]).reshape(m, nr, m, len(t))
        F = np.array(out[m * nr:]).reshape(m, nf, m, len(t))
        print(f"  {len(jobs)} responses: {time.perf_counter() - t0:.0f} s", flush=True)
        if a.cache:
            np.savez(a.cache, R=R, F=F)
    # S over the variables: the shared pre-ramp slots act in both worlds
    S_r = np.zeros((n_var, m, len(t)), np.float32)
    S_f = np.zeros((n_var, m, len(t)), np.float32)
    per = n_pre + (nr - n_pre) + (nf - n_pre)
    for j in range(m):
        base = j * per
        S_r[base:base + nr] = R[j]
        S_f[base:base + n_pre] = F[j, :n_pre]
        S_f[base + nr:base + per] = F[j, n_pre:]
    # within the stroke, and within the range where the finite differences
    # hold (--trust; the replay on the nonlinear press checks it)
    stroke = min([a.trust] + [plant.unit(k - 1).compensator_stroke
                              for k in range(2, plant.n_units + 1)])
    keep_r, keep_f = t >= onset, t >= onset - a.free_before + a.settle
    um = 1e6
    open_r = np.max(np.abs(e_r[:, keep_r]), axis=1)
    print(f"\n{a.plant} speed-ramp with the blades running, ramp at {onset:g} s; commands "
          f"{'ramped' if ramp else 'held'} once per repeat; no sensor noise; "
          f"{n_pre} shared slots before the ramp, {nr - n_pre} after it in the ramp world, "
          f"{nf - n_pre} in the flat world")
    print("colour              " + " ".join(f"{k:6d}" for k in range(2, m + 2)) + "   mean")
    print(f"{'open loop':19s} " + " ".join(f"{x * um:6.1f}" for x in open_r)
          + f" {np.mean(open_r) * um:6.1f}")
    rate = min(plant.unit(k - 1).compensator_rate for k in range(2, plant.n_units + 1))
    seqs, lens = [], []
    for j in range(m):  # the ramp world's commands, then the flat world's after the ramp
        base = j * per
        seqs.append(list(range(base, base + nr)))
        lens.append(np.diff(ed_r))
        seqs.append(list(range(base, base + n_pre)) + list(range(base + nr, base + per)))
        lens.append(np.diff(ed_f))
    rates = rate_rows(seqs, lens, rate, n_var)
    for cap_um in a.steady_peak:
        cap = np.full(m, cap_um * 1e-6)
        c, p, full_r, full_f = solve(e_r, S_r, keep_r, e_f, S_f, keep_f, cap, stroke,
                                     rates=rates, rounds=a.rounds)
        u = c.reshape(m, per)
        u_r = np.stack([u[j, :nr] for j in range(m)], axis=1)
        _, e_rep = errors(sim, sc_r, Schedule(ed_r, u_r, ramp))
        rep = np.max(np.abs(e_rep[:, keep_r]), axis=1)
        for name, v in ((f"bound, steady {cap_um:g}", p), ("its commands", full_r),
                        ("  replayed", rep)):
            print(f"{name:19s} " + " ".join(f"{x * um:6.1f}" for x in v)
                  + f" {np.mean(v) * um:6.1f}")
        print(f"  (50 % of the open loop: {0.5 * np.mean(open_r) * um:.1f} um; largest command "
              f"{np.max(np.abs(c)) * um:.0f} um; {time.perf_counter() - t0:.0f} s)", flush=True)
    if a.gains:
        import json

        from regctl.closedloop import warmup_time
        from regctl.design import strategies  # noqa: F401
        from regctl.design.engine import controller_from_gains

        for g in a.gains:
            doc = json.load(open(g))
            res = sim.run(sc_r, controller=controller_from_gains(doc, plant), seed=0,
                          warmup=warmup_time(plant, sc_r, None))
            keep = res.t >= onset
            v = np.array([np.max(np.abs(res.signals[f"etrue_{k}"][keep]))
                          for k in range(2, m + 2)])
            print(f"{os.path.basename(g):19s} " + " ".join(f"{x * um:6.1f}" for x in v)
                  + f" {np.mean(v) * um:6.1f}")


if __name__ == "__main__":
    main()
