"""The speed ramp's lower bound: how small can any compensator make its peaks?

A lower bound on the mean over colours of the peak true register error of a
speed-ramp scenario, for every controller that

* learns of the ramp when the drive announces it (``ramp_notice`` before its
  start; 0 for the built-in ``speed-ramp``: when it starts), its commands
  before that being those of a settled press (zero);
* changes its commands once per slot (a repeat of web counted from the
  announcement, as the ramp plan's slots are, or ``split`` slots per
  repeat), holding them over the slot (``hold = "step"``) or ramping them
  from knot to knot (``"ramp"``, the coupled designs' default), the
  compensators following at their servo bandwidth and within their stroke
  and rate limits;
* keeps its commands within ``trust`` [m], the range over which the
  finite-difference linearisation holds (the replay on the nonlinear press,
  printed beside the bound, checks it),

and knows everything else, including the whole ramp once announced.  The
conditions are those of the ramp alone: doctor blades off (or, ``blades =
"drag"``, running without their wave: their mean drag, which grows with the
speed), no sensor noise.  :func:`regctl.closedloop.compare` scores every
design under the same conditions (``Job.blades``) for the achieved/bound
ratio.

Method.  The press is linearised *along the ramp* by finite differences of
the nonlinear simulator itself (a 10 um command hat per compensator and
slot), so the bound is that of the model every other command uses; the
optimal commands are found by a linear programme (scipy's HiGHS) minimising
the mean over colours of max |e_k(t)| after the onset, with constraints added
where the full 10 ms record exceeds the bound (constraint generation: the LP
on a subset of the samples is a relaxation, so its optimum is a lower bound,
and what its commands give on the full record an upper one; rounds continue
until the two agree within ``tol`` or ``rounds`` are used).  The responses,
most of the cost, are cached under ``$REGCTL_CACHE/ramp-bound`` by a hash of
the plant's fingerprint, the scenario and the slots.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linprog

from . import __version__
from .errors import RegctlError
from .fileio import atomic_write_text
from .linear_sim import repeat_instants
from .metrics import scenario_onset
from .plant import Plant
from .scenarios import Scenario

DELTA = 10e-6  #: m, command hat of the finite differences
CALL = 0.01  #: s, call period of the schedule controller (slot edges to 10 ms)
BLADES = ("off", "drag")
HOLDS = ("step", "ramp")
#: The target: the best design's mean peak within this factor of the bound.
TARGET_RATIO = 1.10
KIND = "regctl ramp bound"


class RampBoundError(RegctlError, ValueError):
    """A ramp bound cannot be computed or read as asked."""


class Schedule:
    """A controller that plays commands u[slot] [m]: held from slot edge to
    slot edge (zero outside), or with ``ramp`` knots: over slot i the command
    ramps from u[i-1] (0 for the first) to u[i]."""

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


def errors(sim, sc: Scenario, ctrl) -> tuple[np.ndarray, np.ndarray]:
    """Times and true register errors e_2..e_n [m] of one run (seed 0)."""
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
        raise RampBoundError(f"the ramp bound's linear programme failed: {r.message}")
    return r.x[:nv] / scale, r.x[nv:] / scale


def solve_lp(e0: np.ndarray, S: np.ndarray, keep: np.ndarray, stroke: float,
             tol: float = 0.1e-6, rounds: int = 20, rates=None,
             log: Callable[[str], None] | None = None, stall: int = 5
             ) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Commands c (n_var) and per-colour peaks p minimising mean(p) subject to
    |e0 + S c| <= p on the samples ``keep``, by constraint generation: the LP
    on a subset of the samples is a relaxation, so its optimum mean(p) is a
    lower bound of the full problem's; the full record's peaks under its
    commands are an upper one (the least over the rounds is kept, with its
    commands).  Samples where those exceed p are added until
    they do by less than ``tol`` [m], ``rounds`` LPs are solved, or the lower
    bound has not risen by ``tol`` in ``stall`` rounds (the LP is degenerate:
    its commands can wander among optima while the bound stands; the gap to
    the upper bound is then reported, not hidden).  ``rates``: (G, h) of
    :func:`rate_rows`.  Returns (c, p, upper bound, rounds used): the
    commands of the least upper bound, the last LP's peaks (their mean the
    lower bound), that upper bound and the rounds.

    The LPs are solved by HiGHS's dual simplex through highspy, which keeps
    its basis when rows are added, so each round starts from the last
    optimum (scipy's ``linprog`` re-solves from scratch: press8's ~12 000 x
    525 rows took 325 s a round against 33-170 s warm-started).
    """
    import highspy

    ne, _ = e0.shape
    nv = S.shape[0]
    scale = 1e6  # work in um
    rows = np.flatnonzero(keep)
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("solver", "simplex")
    inf = highspy.kHighsInf
    n = nv + ne
    h.addVars(n, np.r_[np.full(nv, -stroke * scale), np.zeros(ne)],
              np.r_[np.full(nv, stroke * scale), np.full(ne, inf)])
    h.changeColsCost(n, np.arange(n, dtype=np.int32), np.r_[np.zeros(nv), np.ones(ne) / ne])

    def add(A: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        nz = A != 0
        starts = np.r_[0, np.cumsum(nz.sum(axis=1))[:-1]].astype(np.int32)
        h.addRows(A.shape[0], lower.astype(float), upper.astype(float), int(nz.sum()), starts,
                  np.nonzero(nz)[1].astype(np.int32), A[nz].astype(float))

    if rates is not None:
        G, hh = rates
        add(np.hstack([G, np.zeros((G.shape[0], ne))]), -hh * scale, hh * scale)
    active: list[set] = [set() for _ in range(ne)]

    def add_samples(k: int, ts) -> None:
        ts = np.array(sorted(set(ts) - active[k]), dtype=int)
        if not len(ts):
            return
        Sk = S[:, k, ts].T.astype(float)
        P = np.zeros((len(ts), ne))
        P[:, k] = -1.0
        add(np.vstack([np.hstack([Sk, P]), np.hstack([-Sk, P])]), np.full(2 * len(ts), -inf),
            np.r_[-e0[k, ts] * scale, e0[k, ts] * scale])
        active[k] |= set(ts.tolist())

    big = np.max(np.abs(e0[:, rows]), axis=0)
    start = set(rows[::40]) | set(rows[big >= np.quantile(big, 0.98)])
    for k in range(ne):
        add_samples(k, start)
    best, since = -np.inf, 0
    upper, c_best = np.inf, None
    for it in range(rounds):
        h.run()
        status = h.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal:
            raise RampBoundError("the ramp bound's linear programme failed: HiGHS status "
                                 f"{h.modelStatusToString(status)}")
        x = np.array(h.getSolution().col_value)
        c, p = x[:nv] / scale, x[nv:] / scale
        e = e0 + np.einsum("v,vkt->kt", c, S)
        full = np.max(np.abs(e[:, rows]), axis=1)
        if np.mean(full) < upper:  # any commands bound the optimum from above: keep the best
            upper, c_best = float(np.mean(full)), c
        if log:
            log(f"  LP round {it + 1}: {sum(map(len, active))} samples, bound "
                f"{np.mean(p) * 1e6:.2f} um, its commands give {np.mean(full) * 1e6:.2f} um")
        over = np.abs(e[:, rows]) - p[:, None]
        if over.max() <= tol:
            break
        since = 0 if np.mean(p) > best + tol else since + 1
        best = max(best, float(np.mean(p)))
        if since >= stall:
            break
        for k in range(ne):
            order = np.argsort(-over[k])[:100]
            add_samples(k, rows[order[over[k][order] > tol]])
    return c_best, p, upper, it + 1


@dataclass(frozen=True)
class RampBound:
    """A computed ramp bound and what it rests on (SI units).

    Attributes
    ----------
    plant, plant_fingerprint : str
        The press (its name and :meth:`~regctl.plant.Plant.fingerprint`).
    scenario : str
        The ramp scenario's name; ``scenario_parameters`` its fields.
    blades, hold : str
        The blades' condition (:data:`BLADES`) and the commands' hold.
    notice : float
        s the drive announces the ramp ahead of its start.
    onset : float
        s from which peaks are scored (the announcement).
    trust, split : float, int
        Largest command [m]; slots per repeat.
    slots, compensators, rounds : int
        Command slots, compensators and LP rounds used.
    bound, upper, replayed, open_loop : list of float
        Per colour (2..n) [m]: the LP's peaks (the lower bound), its
        commands' peaks on the linearisation (an upper bound of the LP's
        problem), the same commands replayed on the nonlinear press, and the
        open loop's peaks.
    largest_command : float
        m, the largest optimal command.
    runtime, responses_time : float
        s in all and for the responses (0 when they came from the cache).
    cached : bool
        Whether the responses came from the cache.
    """

    plant: str
    plant_fingerprint: str
    scenario: str
    scenario_parameters: dict
    blades: str
    hold: str
    notice: float
    onset: float
    trust: float
    split: int
    slots: int
    compensators: int
    rounds: int
    bound: list
    upper: list
    replayed: list
    open_loop: list
    largest_command: float
    runtime: float
    responses_time: float
    cached: bool
    regctl_version: str = __version__
    kind: str = KIND
    units: dict = field(default_factory=lambda: {
        "bound": "m", "upper": "m", "replayed": "m", "open_loop": "m", "trust": "m",
        "largest_command": "m", "notice": "s", "onset": "s", "runtime": "s",
        "responses_time": "s"})

    @property
    def mean(self) -> float:
        """The bound: the mean over colours of the LP's peaks [m]."""
        return float(np.mean(self.bound))

    @property
    def conditions(self) -> str:
        """The conditions of the bound, in words."""
        blades = ("doctor blades off" if self.blades == "off"
                  else "doctor blades' drag without their wave")
        notice = (f"announced {self.notice:g} s ahead" if self.notice > 0
                  else "learnt of when it starts")
        return (f"{self.scenario}, {blades}, no sensor noise, ramp {notice}; commands "
                f"{'ramped' if self.hold == 'ramp' else 'held'} over {self.slots} slots "
                f"({self.split} per repeat) within {self.trust * 1e3:g} mm")

    def to_dict(self) -> dict:
        return {**asdict(self), "mean": self.mean, "conditions": self.conditions}

    def write(self, path: str | Path) -> Path:
        """Write the bound as JSON, atomically."""
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")


def load_bound(path: str | Path) -> RampBound:
    """Read a bound written by :meth:`RampBound.write`, with a clear error
    naming the file and the field for anything else."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise RampBoundError(f"{path}: no such file; expected a ramp bound written by "
                             "`regctl ramp-bound`") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RampBoundError(f"{path}: not JSON ({err}); expected a ramp bound written by "
                             "`regctl ramp-bound`") from None
    if not isinstance(doc, dict) or doc.get("kind") != KIND:
        found = doc.get("kind") if isinstance(doc, dict) else type(doc).__name__
        raise RampBoundError(f"{path}: kind = {found!r}: expected {KIND!r} (a file written by "
                             "`regctl ramp-bound`)")
    names = [f for f in RampBound.__dataclass_fields__]
    missing = [f for f in names if f not in doc]
    if missing:
        raise RampBoundError(f"{path}: missing field {missing[0]!r}")
    n = int(doc["compensators"]) if isinstance(doc["compensators"], int) else -1
    for key in ("bound", "upper", "replayed", "open_loop"):
        v = doc[key]
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and math.isfinite(x) and x >= 0
                           for x in v)):
            raise RampBoundError(f"{path}: {key} = {v!r}: expected {n} finite peaks >= 0 [m], "
                                 "one per compensated colour")
    if doc["blades"] not in BLADES:
        raise RampBoundError(f"{path}: blades = {doc['blades']!r}: expected one of {BLADES}")
    return RampBound(**{f: doc[f] for f in names})


# ----------------------------------------------------------------------
# Responses (the cost), in worker processes when asked
# ----------------------------------------------------------------------
_WORKER: dict = {}


def _init_worker(plant: Plant, sc: Scenario, edges: np.ndarray, m: int, ramp: bool) -> None:
    from .simulate import Simulator

    sim = Simulator(plant)
    _WORKER.update(sim=sim, sc=sc, edges=edges, m=m, ramp=ramp, e0=errors(sim, sc, None)[1])


def _response(ij: tuple[int, int]) -> np.ndarray:
    """(e(hat) - e0) / DELTA of compensator j's command in slot i, float32."""
    i, j = ij
    w = _WORKER
    u = np.zeros((len(w["edges"]) - 1, w["m"]))
    u[i, j] = DELTA
    e = errors(w["sim"], w["sc"], Schedule(w["edges"], u, w["ramp"]))[1]
    return ((e - w["e0"]) / DELTA).astype(np.float32)


def condition_plant(plant: Plant, blades: str) -> Plant:
    """The press under the bound's conditions: blades off, or their drag only."""
    if blades not in BLADES:
        raise RampBoundError(f"blades = {blades!r}: expected one of {BLADES}")
    if blades == "off":
        return plant.with_effect("doctor_blade", enabled=False)
    return plant.with_effect("doctor_blade", load_gradient=0.0)


def cache_path(key: dict) -> Path:
    from .integrator import cache_dir

    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()
    return cache_dir() / "ramp-bound" / f"{digest[:24]}.npy"


def _save_atomic(path: Path, array: np.ndarray) -> None:
    """np.save to a temporary file beside ``path``, then rename (a cache
    another process may be reading)."""
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, array)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def ramp_bound(plant: Plant, scenario: Scenario, *, blades: str = "off", hold: str = "ramp",
               trust: float = 1e-3, split: int = 1, rounds: int = 20, tol: float = 0.1e-6,
               workers: int = 1, cache: bool = True,
               log: Callable[[str], None] | None = None) -> RampBound:
    """Compute the ramp's lower bound (see the module docstring).

    Parameters
    ----------
    plant : Plant
        The press (its blades are set to ``blades`` here).
    scenario : Scenario
        A ramp scenario (``ramp_to`` set); its ``ramp_notice`` is the notice.
    blades : {"off", "drag"}
    hold : {"step", "ramp"}
    trust : float
        m, the largest command (also bounded by the strokes).
    split : int
        Command slots per repeat of web.
    rounds : int
        Most constraint-generation rounds; ``tol`` [m] ends them earlier.
    workers : int
        Processes computing the responses.
    cache : bool
        Reuse and keep the responses under ``$REGCTL_CACHE/ramp-bound``.
    log : callable, optional
        Receives progress lines.
    """
    if scenario.ramp_to is None:
        raise RampBoundError(f"scenario {scenario.name}: no speed ramp (ramp.to is not set); "
                             "expected a ramp scenario such as speed-ramp")
    if hold not in HOLDS:
        raise RampBoundError(f"hold = {hold!r}: expected one of {HOLDS}")
    if not (isinstance(trust, (int, float)) and math.isfinite(trust) and trust > 0):
        raise RampBoundError(f"trust = {trust!r}: expected a command size > 0 m")
    if not (isinstance(split, int) and split >= 1):
        raise RampBoundError(f"split = {split!r}: expected an integer >= 1 slots per repeat")
    if not (isinstance(rounds, int) and rounds >= 1):
        raise RampBoundError(f"rounds = {rounds!r}: expected an integer >= 1")
    from .simulate import Simulator

    t0 = time.perf_counter()
    ramp = hold == "ramp"
    cond = condition_plant(plant, blades)
    sc = scenario
    m = plant.n_units - 1
    onset = scenario_onset(sc)
    # slots: whole repeats of web counted from the announcement (as the ramp plan's)
    rep = repeat_instants(cond, sc, sc.duration, start=onset)
    if split > 1:
        sub = rep[:-1, None] + np.diff(rep)[:, None] * np.arange(split)[None] / split
        rep = np.r_[sub.ravel(), rep[-1]]
    edges = np.round(rep[rep >= onset - 1e-9] / CALL) * CALL
    edges = np.unique(np.r_[edges[edges < sc.duration - 1e-9], sc.duration])
    n_slot = len(edges) - 1
    sim = Simulator(cond)
    t, e0 = errors(sim, sc, None)
    keep = t >= onset
    key = {"plant": cond.fingerprint(), "scenario": sc.parameters(), "edges": edges.tolist(),
           "hold": hold, "delta": DELTA, "version": __version__}
    path = cache_path(key)
    cached = cache and path.is_file()
    t_resp = time.perf_counter()
    if cached:
        S = np.load(path)
        if S.shape != (m * n_slot, m, len(t)):
            cached = False
    if not cached:
        jobs = [(i, j) for j in range(m) for i in range(n_slot)]
        if log:
            log(f"  {len(jobs)} responses ({m} compensators x {n_slot} slots), "
                f"{workers} worker(s)")
        if workers > 1:
            from multiprocessing import get_context

            with get_context("fork").Pool(workers, initializer=_init_worker,
                                          initargs=(cond, sc, edges, m, ramp)) as pool:
                out = pool.map(_response, jobs, chunksize=max(1, len(jobs) // (8 * workers)))
        else:
            _init_worker(cond, sc, edges, m, ramp)
            out = [_response(jb) for jb in jobs]
            _WORKER.clear()
        S = np.array(out, dtype=np.float32)
        if cache:
            _save_atomic(path, S)
    responses_time = 0.0 if cached else time.perf_counter() - t_resp
    if log:
        log(f"  responses: {'from the cache' if cached else f'{responses_time:.0f} s'}")
    stroke = min([trust] + [plant.unit(k - 1).compensator_stroke for k in range(2, m + 2)])
    rate = min(plant.unit(k - 1).compensator_rate for k in range(2, m + 2))
    rates = rate_rows([list(range(j * n_slot, (j + 1) * n_slot)) for j in range(m)],
                      [np.diff(edges)] * m, rate, m * n_slot)
    c, p, upper_mean, used = solve_lp(e0, S, keep, stroke, tol=tol, rounds=rounds,
                                      rates=rates, log=log)
    u_opt = c.reshape(m, n_slot).T
    e_lin = e0 + np.einsum("v,vkt->kt", c, S)
    _, e_rep = errors(sim, sc, Schedule(edges, u_opt, ramp))

    def peaks(e: np.ndarray) -> list[float]:
        return [float(x) for x in np.max(np.abs(e[:, keep]), axis=1)]

    return RampBound(
        plant=plant.name, plant_fingerprint=plant.fingerprint(), scenario=sc.name,
        scenario_parameters=sc.parameters(), blades=blades, hold=hold,
        notice=float(sc.ramp_notice), onset=float(onset), trust=float(stroke), split=split,
        slots=n_slot, compensators=m, rounds=used, bound=[float(x) for x in p],
        upper=peaks(e_lin), replayed=peaks(e_rep), open_loop=peaks(e0),
        largest_command=float(np.max(np.abs(u_opt))), runtime=time.perf_counter() - t0,
        responses_time=responses_time, cached=bool(cached))
