"""Feed-forward plan of the compensator commands over a drive ramp.

A speed ramp is the one disturbance a press announces: the drive's ramp
generator knows, the moment the operator asks for a new speed, where it is
heading and how fast (:class:`~regctl.controller.Observation`'s
``speed_target`` and ``speed_rate``).  A two-degree-of-freedom controller
uses that.  When a ramp is asked for, :class:`RampPlanner` plans the
compensator commands over the whole ramp and the settling after it, and
:class:`PlannedRampController` adds them to the commands of a feedback
design (the coupled LQG or MPC), which sees only what the plan did not
predict.  The feedback loop, its gains and its margins are the design's; the
plan changes only what the loop is asked to correct.

Model.  The per-repeat linearisation of the plant along the ramp, scheduled
as the linear prediction of a ramp is (:mod:`regctl.linear_sim`): each slot
is stepped on the plant linearised nearest its mid speed (0.05 m/s grid),
with the speed's deviation from that plant's speed and the ramp's rate as
the inputs ``v_line`` and ``a_line``; at a change of plant the state is
re-referred through the plants' steady response to ``v_line`` and the
register part kept as an offset.  The state starts at zero: the press is
taken to be settled when the ramp starts, which the feedback loop keeps it.
The slots are print repeats of equal web length from the ramp's start to its
end, so that both corners of the speed profile fall on slot boundaries
(measured on press8's ramp: 31.2 um; 31.6 with only the start on a
boundary, 34.1 with the slots from the feedback loop's last repeat), then
repeats at the final speed.  The slots are stretched to fit the ramp, and so
are the transport delays the chain carries: press8's ramp is 33.4 repeats
of web, planned as 33 slots, so a span's delay is 1.3 % long there (the
strain front of the ramp's start reaches the next unit at 11.72 s, the
plan's knot 5 at 11.80 s).  With ``points`` > 1 the ramp is cut into the
nearest whole number of 1/points repeats (press8: 67 half-repeats, 0.25 %),
with a knot at every ``points``-th step and at the ramp's end.

Commands.  Zero until the ramp starts, then piecewise linear in time through
one knot per slot boundary, free over the ramp and ``settle_repeats`` after
it, then held; the registers are bounded at the knots over ``tail_repeats``
more.  A drive that announces its ramp ahead (``SpeedRamp.notice``, from
:attr:`~regctl.controller.Observation.speed_ramp_start`; a scenario's
``ramp.notice``) lets the commands start at the announcement plus
``latency``, through knots a repeat apart at the initial speed before the
ramp, with the registers bounded from then on.  That is the one way to act
on the ramp's first repeats: a compensator's move reaches the register of
its colour through eq 1's span-change term, ``-[dl(t - tau_2) - dl(t -
tau_1)]``, only ``tau_2`` after it (the path from the compensator to the
next cylinder: 2.5 repeats on press8), and its early effect through the
strain goes the wrong way; so without notice the first 2.5 repeats are
the free response's (press8's ramp, mean over colours of the peak over [5, 8.6] s: commands
frozen at the ramp's start 26.8 um, ``mpc_plan`` 30.0, announced 5 s ahead
with 2 s latency 26.1).  Measured on press8's ``speed-ramp`` (mean peak
from the announcement): 31.1 um without notice; 29.5 / 28.5 um announced
3 / 5 s ahead with 2 s latency (24.8 um at 5 s with no latency).

A linear programme (scipy's HiGHS) minimises the mean over colours of
the peak register error, plus ``error_weight`` times its mean magnitude and
``travel_weight`` times the mean command travel per colour (all in metres),
within ``rate_fraction`` of the compensators' rate limit (the rest is the
feedback loop's) and half their stroke.  Without the two weights the
optimum is not unique and chatters between the knots, where the nonlinear
press does not follow the linear model (press8: 77 um replayed open loop,
against 25.9 with them).

The register between the knots is not bounded: the plan puts peaks at the
knots and the press has humps between them (press8's ramp: up to 7 um).
Bounding it through half-repeat plants (their shape between two knots on the
per-repeat values) predicted the closed loop within 1 um, but its optimum was
no better (31.9 against 31.2 um) and the programme took 2.5x as long.
``points = 2`` bounds it half-way between the knots too, the chain stepped
twice per slot on plants sampled twice per repeat (4 points: the same
within 0.5 um, twice the time).  Without notice that is no better (better
on 6 of 10 ramps of press8 and press2, worse on 4; press8's speed-ramp
planned 30.2 um, realised 33.2 against 31.1): counted between the knots,
the best once-per-repeat plan on the linearisation is ~30 um, and the
closed loop adds 1-3 um to each: what the feedback leaves of the marks'
noise and the blades' wave during the ramp (the closed loop less the plan's
prediction at 4 points per repeat: up to 6-12 um per colour, 4-8 with the
blades off), which adds in full where the programme has flattened a
register at its bound for many repeats.  With
notice it is better (press8's ramp announced 5 s ahead, 2 s latency: 24.3
against 28.5 um; 15 of 20 announced runs better, docs/controllers.md): the
pre-positioned compensators leave the ramp's register jumps between the
knots, where one point per repeat does not see them.

Timing.  Planning press8's ramp takes 0.4 s on this machine once the
plants along it are linearised (the programme 0.4 s with HiGHS's
interior-point method; benchmarks/bench_ramp_plan.py), within the 1.5 s to
the first knot.  The simulation plans at the drive's request and starts the
commands at once, which on a press means that the drive starts its ramp when
the plan is in (a PLC holds the new set-point ~0.5 s).  ``latency`` instead
starts the commands that long after the request, the ramp not waiting:
0.5 s, 1 s and 2 s gave 32.6, 36.9 and 35.5 um on press8's ramp (31.1
without), so the first repeat's commands matter most.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import csr_matrix, hstack, identity, vstack

from ..controller import Observation
from ..errors import RegctlError
from ..linear_sim import ramp_speed_grid, rereferred, step_models
from ..plant import Plant
from .spec import MAX_PLAN_POINTS as MAX_POINTS

#: Share of each compensator's stroke the plan may use (the total command is
#: kept inside the stroke by the controller; press8's plans use < 0.5 %)
PLAN_STROKE = 0.5
#: HiGHS's interior-point method: press8's ramp programme in 0.4 s against
#: the dual simplex's 1.3 s, the same optimum (benchmarks/bench_ramp_plan.py)
LP_METHOD = "highs-ipm"
#: Points per slot at which the piecewise-linear command is sampled for its
#: mid-slot value and rate (the per-repeat plants' inputs u_k, udot_k)
_SLOT_POINTS = 17


@dataclass(frozen=True)
class RampPlanOptions:
    """Options of the ramp plan (the gains file's ``ramp_plan``)."""

    travel_weight: float = 0.03  #: weight on the mean command travel per colour
    error_weight: float = 0.1  #: weight on the mean |register error|
    rate_fraction: float = 0.8  #: of the compensator rate limit the plan may use
    settle_repeats: int = 8  #: free knots after the ramp's end
    tail_repeats: int = 20  #: repeats after the last free knot still constrained
    #: s from the drive's request (its announcement, if ahead of the ramp)
    #: until the plan's commands may start: the time to plan (0: the drive
    #: releases its ramp once the plan is in; benchmarks/bench_ramp_plan.py)
    latency: float = 0.0
    #: register samples per slot the programme bounds: 1, at the knots; 2,
    #: also half-way between them (plants sampled twice per repeat); at most
    #: MAX_POINTS
    points: int = 1

    def __post_init__(self):
        for name in ("travel_weight", "error_weight", "latency"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v >= 0):
                raise ValueError(f"ramp_plan.{name}: expected a finite number >= 0, got {v!r}")
        f = self.rate_fraction
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f <= 1:
            raise ValueError(f"ramp_plan.rate_fraction: expected a number in (0, 1], got {f!r}")
        for name, lo in (("settle_repeats", 1), ("tail_repeats", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"ramp_plan.{name}: expected an integer >= {lo}, got {v!r}")
        v = self.points
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_POINTS:
            raise ValueError(f"ramp_plan.points: expected an integer from 1 to {MAX_POINTS}, "
                             f"got {v!r}")

    def to_dict(self) -> dict:
        return {"travel_weight": self.travel_weight, "error_weight": self.error_weight,
                "rate_fraction": self.rate_fraction, "settle_repeats": self.settle_repeats,
                "tail_repeats": self.tail_repeats, "latency": self.latency,
                "points": self.points}

    @classmethod
    def from_dict(cls, d: dict) -> RampPlanOptions:
        """From :meth:`to_dict` (a gains file); ValueError names what is wrong."""
        if not isinstance(d, dict):
            raise ValueError(f"ramp_plan: expected a table of options, got {d!r}")
        unknown = set(d) - set(cls().to_dict())
        if unknown:
            raise ValueError(f"ramp_plan: unknown option(s) {', '.join(sorted(unknown))}")
        return cls(**d)


@dataclass(frozen=True)
class SpeedRamp:
    """The drive's ramp: from ``v0`` at ``t_start`` to ``v1`` at ``rate``."""

    t_start: float  #: s
    v0: float  #: m/s
    v1: float  #: m/s
    rate: float  #: m/s^2, > 0
    #: s: the drive announced the ramp this long before ``t_start`` (the plan
    #: may command from the announcement on, plus the options' latency)
    notice: float = 0.0

    @property
    def t_end(self) -> float:
        return self.t_start + abs(self.v1 - self.v0) / self.rate

    def speed(self, t):
        """Drive reference [m/s] at ``t`` (array or float)."""
        s = math.copysign(1.0, self.v1 - self.v0)
        return self.v0 + s * self.rate * np.clip(np.asarray(t, float) - self.t_start, 0.0,
                                                 self.t_end - self.t_start)


@dataclass(frozen=True)
class RampPlan:
    """A planned ramp: commands and the registers and tensions they predict.

    All deviations from the settled press before the ramp (SI).
    """

    ramp: SpeedRamp
    knots: np.ndarray  #: command nodes [s]: the ramp's start (+ latency), then the free knots
    commands: np.ndarray  #: (N-1, n_nodes) command deviation at the nodes [m]
    times: np.ndarray  #: prediction instants [s], increasing
    register: np.ndarray  #: (N-1, n_times) predicted register error [m]
    tensions: np.ndarray  #: (N+1, n_times) predicted tension change [N]
    planned_peak: np.ndarray  #: (N-1,) LP's peak per colour [m]
    free_peak: np.ndarray  #: (N-1,) the same ramp with the commands still [m]
    status: str  #: "optimal", or why the plan is empty (commands zero)
    info: dict = field(default_factory=dict)

    def command(self, t: float) -> np.ndarray:
        """Command deviation at time ``t`` [m]: zero before the plan,
        linear between its nodes, held after the last."""
        return np.array([np.interp(t, self.knots, r) for r in self.commands])

    def register_at(self, k: int, t: float) -> float:
        """Predicted register error of colour ``k`` at time ``t`` [m]."""
        return float(np.interp(t, self.times, self.register[k - 2]))

    def tensions_at(self, t: float) -> np.ndarray:
        """Predicted tension change T_0..T_N at time ``t`` [N]."""
        return np.array([np.interp(t, self.times, r) for r in self.tensions])

    @property
    def t_last(self) -> float:
        """From this time [s] on the plan's commands and predictions stay."""
        return float(max(self.times[-1], self.knots[-1]))


#: Plans kept per process, by plant, options and ramp
_PLANS: dict[tuple, RampPlan] = {}


class RampPlanner:
    """Plans the compensator commands over drive ramps of one plant."""

    def __init__(self, plant: Plant, options: RampPlanOptions | None = None):
        self.plant = plant
        self.options = options or RampPlanOptions()
        N = plant.n_units
        self.m = N - 1
        self.ins = ([f"u_{k}" for k in range(2, N + 1)] + ["v_line", "a_line"]
                    + [f"udot_{k}" for k in range(2, N + 1)])
        self.outs = [f"e_{k}" for k in range(2, N + 1)] + [f"T_{j}" for j in range(N + 1)]
        self.rate = np.array([plant.unit(k - 1).compensator_rate for k in range(2, N + 1)])
        self.stroke = np.array([plant.unit(k - 1).compensator_stroke
                                for k in range(2, N + 1)])
        self._models: dict[float, object] = {}

    # ------------------------------------------------------------ model
    def _model(self, speed: float):
        """Plant at a grid speed sampled ``options.points`` times per repeat,
        in full (shared) coordinates."""
        key = round(speed, 9)
        if key not in self._models:
            from ..linearize import per_repeat_plant

            lp = per_repeat_plant(self.plant, key, self.options.points)
            self._models[key] = step_models([lp], self.plant, self.ins, self.outs, full=True)[0]
        return self._models[key]

    def commands_from(self, ramp: SpeedRamp) -> float:
        """When the plan's commands may start [s]: the drive's announcement
        (``ramp.notice`` before the ramp's start) plus the options' latency."""
        return ramp.t_start - ramp.notice + self.options.latency

    def sample_times(self, ramp: SpeedRamp) -> tuple[np.ndarray, np.ndarray, int]:
        """The instants the chain steps through [s], ``options.points`` per
        repeat; the indices of the knots among them (one per repeat); and the
        number of knots after the first up to the ramp's end.

        Repeats at the initial speed before the ramp, back from its start to
        the first at or before :meth:`commands_from` (none if the commands
        start with the ramp or later); steps of equal web length over the
        ramp, as many as the nearest whole number of 1/points repeats, so
        that both corners of the speed profile are samples and knots (the
        last knot interval of the ramp may be shorter than a repeat); steps
        of 1/points repeat at the final speed after it.  The steps over the
        ramp are stretched to fit it, and so are the transport delays the
        chain carries (press8's ramp: 1.3 % with one point per repeat, 0.25 %
        with two)."""
        q, o = self.options.points, self.options
        c = self.plant.unit(1).circumference
        tf = np.linspace(ramp.t_start, ramp.t_end, 2001)
        vf = ramp.speed(tf)
        sf = np.concatenate([[0.0], np.cumsum(0.5 * (vf[1:] + vf[:-1]) * np.diff(tf))])
        n_sub = max(1, int(round(sf[-1] * q / c)))
        during = np.interp(np.linspace(0.0, sf[-1], n_sub + 1), sf, tf)
        k_ramp = list(range(0, n_sub + 1, q))
        if k_ramp[-1] != n_sub:
            k_ramp.append(n_sub)
        n_after = (o.settle_repeats + o.tail_repeats) * q
        after = ramp.t_end + np.arange(1, n_after + 1) * c / (q * ramp.v1)
        lead = ramp.t_start - self.commands_from(ramp)
        n_pre = int(math.ceil(lead * ramp.v0 / c - 1e-9)) if lead > 0 else 0
        before = ramp.t_start - np.arange(n_pre * q, 0, -1) * c / (q * ramp.v0)
        i0 = len(before) + n_sub + 1
        knots = np.r_[np.arange(n_pre) * q, len(before) + np.array(k_ramp, int),
                      i0 + np.arange(q - 1, n_after, q)].astype(int)
        return np.r_[before, during, after], knots, n_pre + len(k_ramp) - 1

    def _chain(self, ramp, grid, bounds, basis_at):
        """Register and tension samples at ``bounds`` (:meth:`sample_times`,
        ``options.points`` steps per repeat) as affine functions of the free
        knots: arrays (n_b, n_out, 1 + n_free m), column 0 the free response."""
        m = self.m
        ncol = basis_at(bounds[0]).shape[1]
        dt = np.diff(bounds)
        v_mid = ramp.speed(bounds[:-1] + 0.5 * dt)
        acc = np.diff(ramp.speed(bounds)) / dt
        jj = np.argmin(np.abs(grid[None, :] - v_mid[:, None]), axis=1)
        # the state starts at zero on the plant of the speed before the ramp
        # (the press is settled there); the first slot may already step on
        # the next plant (a steep ramp), through the re-referring below
        j0 = int(np.argmin(np.abs(grid - float(ramp.speed(bounds[0])))))
        models = {int(j): self._model(float(grid[j])) for j in {j0, *np.unique(jj)}}
        X = np.zeros((models[j0].A.shape[0], ncol))
        e_off = np.zeros(m)
        Y = np.zeros((len(bounds), len(self.outs), ncol))
        j_prev = j0
        iv = self.ins.index("v_line")
        for i in range(len(dt)):
            j = int(jj[i])
            if j != j_prev:
                # re-refer the deviation to the new operating point
                dx = rereferred(models[j], models[j_prev], grid[j] - grid[j_prev])
                e_off = e_off + models[j].C[:m] @ dx
                X[:, 0] -= dx
                j_prev = j
            M = models[j]
            # the command over the slot as its least-squares line: mid value, rate
            ts = np.linspace(bounds[i], bounds[i + 1], _SLOT_POINTS)
            Ub = np.stack([basis_at(t) for t in ts])  # (pts, m, ncol)
            mid = Ub.mean(axis=0)
            sc = (ts - ts.mean()) / dt[i]
            slope = np.tensordot(sc, Ub - mid, axes=(0, 0)) / (sc @ sc) / dt[i]
            W = np.zeros((len(self.ins), ncol))
            W[:m] = mid
            W[iv, 0] = v_mid[i] - grid[j]
            W[iv + 1, 0] = acc[i]
            W[iv + 2:] = slope
            Y[i] = M.C @ X + M.D @ W
            Y[i, :m, 0] += e_off
            Y[i, m:, 0] += M.T_op
            X = M.A @ X + M.B @ W
        Y[-1] = models[j_prev].C @ X
        Y[-1, :m, 0] += e_off
        Y[-1, m:, 0] += models[j_prev].T_op
        return Y

    # ------------------------------------------------------------- plan
    def plan(self, ramp: SpeedRamp) -> RampPlan:
        """Plan the commands for ``ramp``: zero until its start (plus
        ``options.latency``), then free.  A pure function of the plant, the
        options and the ramp, kept per process (the linear prediction of a
        run plans the same ramp again)."""
        key = (self.plant.fingerprint(), self.options, ramp)
        if key not in _PLANS:
            if len(_PLANS) >= 32:
                _PLANS.pop(next(iter(_PLANS)))
            _PLANS[key] = self._plan(ramp)
        return _PLANS[key]

    def _plan(self, ramp: SpeedRamp) -> RampPlan:
        o, m = self.options, self.m
        samples, at_knot, n_ramp = self.sample_times(ramp)
        knots = samples[at_knot]
        n_free = n_ramp + o.settle_repeats
        # the command: zero until the ramp's start (+ latency), then piecewise
        # linear through the free knots (those after it, up to n_free), held
        # after the last
        t_now = self.commands_from(ramp)
        free = np.flatnonzero(knots[:n_free + 1] > t_now)
        nodes = np.r_[t_now, knots[free]]
        nv = m * len(free)

        def basis_at(t: float) -> np.ndarray:
            """Command at t as an (m, 1 + nv) affine map of the free knots."""
            G = np.zeros((m, 1 + nv))
            if nv == 0 or t <= nodes[0]:
                return G
            if t >= nodes[-1]:
                G[:, 1 + nv - m:] = np.eye(m)
                return G
            i = int(np.searchsorted(nodes, t, side="right")) - 1
            w = (t - nodes[i]) / (nodes[i + 1] - nodes[i])
            if i >= 1:
                G[:, 1 + (i - 1) * m:1 + i * m] = (1.0 - w) * np.eye(m)
            G[:, 1 + i * m:1 + (i + 1) * m] = w * np.eye(m)
            return G

        # options.points steps per repeat: the register between the knots too
        Y = self._chain(ramp, ramp_speed_grid(ramp.v0, ramp.v1), samples, basis_at)
        E = Y[:, :m, :]
        after = samples > min(ramp.t_start, t_now)
        E_c = E[after]  # (n_s, m, 1 + nv): the registers the LP bounds
        free_peak = np.abs(E_c[:, :, 0]).max(axis=0)
        T_ref = Y[0, m:, 0].copy()
        if nv == 0:
            z, status, info = np.r_[1.0], "too late: the ramp has no knot left to plan", {}
        else:
            z, status, info = self._solve(E_c, np.diff(nodes))
        U = np.r_[np.zeros(m), z[1:]].reshape(-1, m).T  # (m, n_nodes)
        register = (E @ z).T
        planned = np.abs(E_c @ z).max(axis=0)
        tensions = (Y[:, m:, :] @ z).T - T_ref[:, None]
        return RampPlan(ramp, nodes, U, samples, register, tensions, planned, free_peak,
                        status, info)

    def _solve(self, E, span, method: str = LP_METHOD):
        """The LP over the free knots (``span``: time from the previous
        node to each); returns (z = [1, knots...], status, info)."""
        o, m = self.options, self.m
        n_s = E.shape[0]
        nv = m * len(span)
        G = E[:, :, 1:].reshape(n_s * m, nv)  # rows: sample-major, colour-minor
        f = E[:, :, 0].reshape(n_s * m)
        colour = np.tile(np.arange(m), n_s)
        # variables: [U (nv), t (m), d (nv) >= |dU|, s (n_e) >= |e|, e (n_e)]
        # with the registers e = f + G U as variables of their own (equality
        # rows), G enters once: its sign-flipped copies for |e| <= s and the
        # peak s <= t made the programme 4x as dense (t >= s >= |e| bounds
        # the peak as t >= |e| did)
        n_e = n_s * m
        Z = csr_matrix
        I_e = identity(n_e, format="csr")
        I_v = identity(nv, format="csr")
        Tm = csr_matrix((-np.ones(n_e), (np.arange(n_e), colour)), shape=(n_e, m))
        # knot differences D U (the first free knot against zero)
        D = identity(nv, format="lil")
        for i in range(1, len(span)):
            for c in range(m):
                D[i * m + c, (i - 1) * m + c] = -1.0
        D = csr_matrix(D)
        A_eq = hstack([csr_matrix(G), Z((n_e, m + nv + n_e)), -I_e]).tocsr()
        b_eq = -f
        lim = (o.rate_fraction * self.rate[None, :] * span[:, None]).ravel()
        A = vstack([
            hstack([Z((n_e, nv)), Tm, Z((n_e, nv)), I_e, Z((n_e, n_e))]),  # s <= t
            hstack([Z((n_e, nv + m + nv)), -I_e, I_e]),  # e <= s
            hstack([Z((n_e, nv + m + nv)), -I_e, -I_e]),  # -e <= s
            hstack([D, Z((nv, m)), -I_v, Z((nv, 2 * n_e))]),  # travel: |D U| <= d
            hstack([-D, Z((nv, m)), -I_v, Z((nv, 2 * n_e))]),
            hstack([D, Z((nv, m + nv + 2 * n_e))]),  # rate: |D U| <= lim
            hstack([-D, Z((nv, m + nv + 2 * n_e))]),
        ]).tocsr()
        b = np.r_[np.zeros(3 * n_e + 2 * nv), lim, lim]
        room = np.tile(PLAN_STROKE * self.stroke, len(span))
        bounds = (list(zip(-room, room, strict=True)) + [(0, None)] * (m + nv + n_e)
                  + [(None, None)] * n_e)
        cost = np.r_[np.zeros(nv), np.ones(m) / m, o.travel_weight * np.ones(nv) / m,
                     o.error_weight * np.ones(n_e) / n_e, np.zeros(n_e)]
        t0 = time.perf_counter()
        res = linprog(cost, A_ub=A, b_ub=b, A_eq=A_eq, b_eq=b_eq, bounds=bounds,
                      method=method)
        info = {"lp_status": int(res.status), "lp_message": str(res.message),
                "variables": int(len(cost)), "rows": int(A.shape[0] + A_eq.shape[0]),
                "solve_seconds": time.perf_counter() - t0}
        if res.status != 0 or res.x is None or not np.all(np.isfinite(res.x)):
            return np.r_[1.0, np.zeros(nv)], f"LP failed ({res.message}): commands zero", info
        return np.r_[1.0, res.x[:nv]], "optimal", info


def _ramp(t_start: float, v0: float, v1: float, rate: float, notice: float = 0.0
          ) -> SpeedRamp:
    """The ramp, rounded (1 us, 1 nm/s) so that the same ramp seen at other
    call instants (the linear prediction's) is the same plan."""
    return SpeedRamp(round(t_start, 6), round(v0, 9), round(v1, 9), round(rate, 9),
                     round(max(notice, 0.0), 6))


class PlannedRampController:
    """A feedback design plus the ramp plan (two degrees of freedom).

    When the drive asks for a new speed (``speed_target`` differs from the
    reference, ``speed_rate`` > 0), the ramp is planned from its start
    (``speed_ramp_start``, else the reference before the request and the
    rate give it; the request is seen at the first call after it, at most
    one call period later, and the commands that period owed the plan are
    then a small step).  A ramp announced ahead (``speed_ramp_start`` later
    than the call) is planned at once, its commands free from the call (plus
    ``options.latency``) on.  The feedback
    controller then sees the marks and load cells less what the plan
    predicts, and none of the drive's information (it must not act on the
    ramp a second time); the plan's commands are added to its own.  A new
    request while a plan runs ends that plan where it is (its commands and
    predictions are held) and plans the new ramp from the present speed (from
    its announced start, if the speed has stopped changing and the start is
    ahead).
    Without the drive's information (NaN) no plan is made: the feedback
    design alone; so is a ramp that cannot be planned (no linearisation
    along it, e.g. a set-point outside the plant's speed range), which
    ``unplanned`` records.  The plan's commands start at the ramp's start (or
    its announcement), or ``options.latency`` seconds after it.  Ended and
    finished plans stay as constants (their last commands and predictions),
    folded into one sum two repeats after they stop changing (so a second
    ramp is a new request, not one within the first).
    """

    def __init__(self, inner, planner: RampPlanner):
        self.inner = inner
        self.planner = planner
        self.sample_time = inner.sample_time

    @property
    def fallbacks(self) -> int:
        return int(getattr(self.inner, "fallbacks", 0))

    def reset(self, n_units: int, speed: float) -> None:
        self.inner.reset(n_units, speed)
        #: every plan made, with the time it was ended (inf: ran its course)
        self.plans: list[tuple[RampPlan, float]] = []
        #: indices into ``plans`` still changing; the others are folded into
        #: constants (their last commands and predictions), so that a press
        #: that ramps often does not sum ever more plans at every call
        self._live: list[int] = []
        self._held = (np.zeros(n_units - 1), np.zeros(n_units - 1), np.zeros(n_units + 1))
        self.v_settled = float(speed)
        self.target: float | None = None
        self.u = np.zeros(n_units - 1)
        #: ramps that could not be planned (the feedback alone ran them), and why
        self.unplanned: list[str] = []

    def _request(self, obs: Observation) -> SpeedRamp | None:
        """The ramp asked for at this call, if a new one."""
        ref, tgt, rate = (float(obs.speed_reference), float(obs.speed_target),
                          float(obs.speed_rate))
        if not (math.isfinite(ref) and math.isfinite(tgt) and math.isfinite(rate)):
            return None
        if abs(tgt - ref) <= 1e-9 or rate <= 0:
            self.v_settled = ref
            self.target = None
            return None
        if self.target is not None and abs(tgt - self.target) <= 1e-9:
            return None
        self.target = tgt
        start = float(obs.speed_ramp_start)
        if self._live and obs.t < self._until(self._live[-1]):
            # a new request while a plan runs: end it here; ramp from the
            # present speed, from the announced start if the speed is still
            # (the last ramp done, the new one ahead), else from now
            p, _ = self.plans[self._live[-1]]
            self.plans[self._live[-1]] = (p, obs.t)
            if math.isfinite(start) and start > obs.t and abs(ref - p.ramp.v1) <= 1e-9:
                return _ramp(start, ref, tgt, rate, notice=start - obs.t)
            return _ramp(obs.t, ref, tgt, rate)
        if math.isfinite(start) and start > obs.t:
            # announced ahead: the plan may command from now on
            return _ramp(start, ref, tgt, rate, notice=start - obs.t)
        if not math.isfinite(start):
            # the ramp started when the reference left the settled speed
            start = obs.t - abs(ref - self.v_settled) / rate
        return _ramp(start, self.v_settled, tgt, rate)

    def _until(self, i: int) -> float:
        """When plan ``i`` stops changing [s]: its end or its last sample."""
        p, end = self.plans[i]
        return min(end, p.t_last)

    def _fold(self, t: float, period: float) -> None:
        """Fold the plans that stopped changing two repeats before ``t`` (no
        mark sampled while they changed can still arrive) into constants."""
        u, e, T = self._held
        for i in list(self._live):
            c = self._until(i)
            if t > c + 2.0 * period:
                p = self.plans[i][0]
                u, T = u + p.command(c), T + p.tensions_at(c)
                e = e + np.array([p.register_at(k, c) for k in range(2, len(e) + 2)])
                self._live.remove(i)
        self._held = (u, e, T)

    def _live_sum(self, fn, t: float):
        """Sum over the live plans of ``fn(plan, time)``, each held from its end."""
        return sum((fn(p, min(t, end)) for p, end in (self.plans[i] for i in self._live)), 0.0)

    def _plan_u(self, t: float) -> np.ndarray:
        """The plans' commands at ``t`` [m]."""
        return self._held[0] + self._live_sum(RampPlan.command, t)

    def _plan_e(self, k: int, t: float) -> float:
        """The plans' predicted register of colour ``k`` at ``t`` [m]."""
        return float(self._held[1][k - 2]) + self._live_sum(
            lambda p, x: p.register_at(k, x), t)

    def _plan_T(self, t: float) -> np.ndarray:
        """The plans' predicted tension changes at ``t`` [N]."""
        return self._held[2] + self._live_sum(RampPlan.tensions_at, t)

    def step(self, obs: Observation) -> np.ndarray:
        period = self.planner.plant.unit(1).circumference / max(float(obs.line_speed), 1e-3)
        self._fold(obs.t, period)
        ramp = self._request(obs)
        if ramp is not None:
            try:
                self.plans.append((self.planner.plan(ramp), math.inf))
                self._live.append(len(self.plans) - 1)
            except RegctlError as err:
                # e.g. a set-point outside the plant's speed range: no
                # linearisation to plan on; the feedback design carries on
                self.unplanned.append(f"t = {obs.t:.3f} s, ramp {ramp.v0:g} -> {ramp.v1:g} "
                                      f"m/s: not planned ({err})")
        if self.plans:
            me = np.array([e - self._plan_e(int(k), tm)
                           for k, tm, e in zip(obs.mark_unit, obs.mark_time, obs.mark_error,
                                               strict=True)], float)
            T = obs.tensions - self._plan_T(obs.t)
            plan_u = self._plan_u(obs.t)
        else:
            me, T, plan_u = obs.mark_error, obs.tensions, 0.0
        nan = float("nan")
        inner_obs = Observation(t=obs.t, mark_unit=obs.mark_unit, mark_time=obs.mark_time,
                                mark_error=me, tensions=T, line_speed=obs.line_speed,
                                speed_reference=nan, speed_target=nan, speed_rate=nan,
                                extra=obs.extra)
        u = self.inner.step(inner_obs) + plan_u
        u = np.where(np.isfinite(u), u, self.u)
        self.u = np.clip(u, -self.planner.stroke, self.planner.stroke)
        return self.u.copy()
