"""Lowering of the coupled strategies: the LQG
(:class:`regctl.design.coupled.CoupledController`) and the MPC
(:class:`regctl.design.mpc_runtime.MPCController`), statement for statement.

What the runtime computes once, from the gains file, when it is built or at
a schedule switch is computed here, at export, and written as constant data:
the Kalman filter's innovation covariance ``S = Cm P Cm' + Rn`` and ``Cm P``
over all measurement rows (a missing mark drops its row and column, and the
update solves the remaining ``S`` by a Cholesky factorisation, as
``numpy.linalg.solve`` does on the rows the runtime keeps), the steady
response to the line-speed deviation and the equilibrium of a command shift
used when the schedule switches (``CoupledController._switch``).  For the
MPC, the condensed QP of every grid speed is the runtime's own
:class:`regctl.design.mpc.MPCProblem`, handed to OSQP's code generator
(:mod:`regctl.export.osqp_c`).
"""

from __future__ import annotations

import numpy as np

from ..design.coupled import CoupledController
from ..design.lqg import U_SCALE
from ..plant import Plant
from .common import (
    CALL_PERIOD,
    dedupe,
    interface,
    limit_consts,
    limit_temps,
    limiter,
    nearest,
    nearest_temps,
)
from .ir import (
    AND,
    BOOL,
    FOR,
    IF,
    INT,
    NOT,
    OR,
    REAL,
    Assign,
    Comment,
    Const,
    Extern,
    Names,
    Program,
    Var,
    block,
    clip,
    fabs,
    isfinite,
    py_max,
    py_min,
    select,
    sqrt,
    to_real,
)
from .lower_siso import UnsupportedGains

n = Names()

#: OSQP's infinity: the Python interface clamps every bound to +-OSQP_INFTY
OSQP_INFTY = 1e30


def _pad(arrs: list[np.ndarray], shape: tuple[int, ...], dtype=float) -> np.ndarray:
    out = np.zeros((len(arrs), *shape), dtype=dtype)
    for j, a in enumerate(arrs):
        a = np.asarray(a, dtype=dtype)
        out[(j, *tuple(slice(0, s) for s in a.shape))] = a
    return out


def _data(doc: dict, plant: Plant) -> dict:
    """The constant data of a coupled document, padded to common sizes."""
    ctrl = CoupledController(doc, plant)  # the runtime's own reading of the document
    ds = ctrl.designs
    ns = len(ds)
    m, ne, nT = ds[0].n_u, ds[0].n_e, ds[0].n_T
    for d in ds:
        if (d.n_u, d.n_e, d.n_T, d.known.size) != (m, ne, nT, ds[0].known.size) or \
                d.A.shape[0] - d.n_plant != ds[0].A.shape[0] - ds[0].n_plant:
            raise UnsupportedGains("coupled gains: the grid designs differ in their command, "
                                   "error, tension or disturbance states; the runtime carries "
                                   "them across speeds, so they must agree")
    if m != ne:
        raise UnsupportedGains(f"coupled gains: {m} commands for {ne} errors")
    na = [d.A.shape[0] for d in ds]
    npl = [d.n_plant for d in ds]
    NA, NP, NY = max(na), max(npl), ne + nT
    NEST = max(d.est.size for d in ds)
    NK = ds[0].known.size
    nfull = ctrl.proj[0][0].shape[0]
    if any(T.shape[0] != nfull for T, _ in ctrl.proj):
        raise UnsupportedGains("coupled gains: the balanced reductions start from plants of "
                               "different orders")
    cp, sf, gss, xu, mj = [], [], [], [], []
    for d in ds:
        C = d.Cm[:, d.est]
        CP = C @ d.P_kf
        cp.append(CP)
        sf.append(CP @ C.T + d.Rn)
        nP = d.n_plant
        I_A = np.eye(nP) - d.A[:nP, :nP]
        if NK:
            gss.append(np.linalg.solve(I_A, d.A[:nP, int(d.known[0])]))
        X_u = np.linalg.solve(I_A, d.A[:nP, nP:nP + m])
        xu.append(X_u)
        mj.append(-np.linalg.inv(d.Cm[:ne, :nP] @ X_u))
    return {
        "ctrl": ctrl, "ns": ns, "m": m, "ne": ne, "nT": nT, "NA": NA, "NP": NP, "NY": NY,
        "NEST": NEST, "NK": NK, "NFULL": nfull, "NR": NA - NP,
        "consts": [
            Const("SPEEDS", REAL, ctrl.speeds, "grid speeds [m/s]"),
            Const("NPL", INT, np.array(npl), "plant states of each grid design"),
            Const("NAJ", INT, np.array(na), "augmented states xa = [x, u, q, xd] of each"),
            Const("NESTJ", INT, np.array([d.est.size for d in ds]), "estimated states"),
            Const("RAMPJ", INT, np.array([int(d.ramp) for d in ds]),
                  "1: commands ramp from knot to knot over a repeat, 0: held"),
            Const("AA", REAL, _pad([d.A for d in ds], (NA, NA)), "design model A (one step "
                  "per repeat, SI states)"),
            Const("BB", REAL, _pad([d.B for d in ds], (NA, m)), "design model B [per m of "
                  "command increment]"),
            Const("CM", REAL, _pad([d.Cm for d in ds], (NY, NA)), "measured outputs: marks "
                  "[m], then load-cell tension deviations [N]"),
            Const("KK", REAL, _pad([d.K for d in ds], (m, NA)), "LQR gain: du = -K xa [m]"),
            Const("EST", INT, _pad([d.est for d in ds], (NEST,), int), "estimated states"),
            Const("CP", REAL, _pad(cp, (NY, NEST)), "Cm P of the steady Kalman filter"),
            Const("SF", REAL, _pad(sf, (NY, NY)), "innovation covariance Cm P Cm' + Rn"),
            Const("T0", REAL, np.array(ctrl.T0)[:, :max(nT, 1)] if nT else
                  np.zeros((ns, 1)), "load-cell tensions of each design's operating point [N]"),
            Const("TR", REAL, _pad([T for T, _ in ctrl.proj], (nfull, NP)),
                  "balanced realisation: x_full ~= TR xr"),
            Const("TI", REAL, _pad([Ti for _, Ti in ctrl.proj], (NP, nfull)), "xr = TI x_full"),
            Const("XU", REAL, _pad(xu, (NP, m)), "steady plant state per unit command shift"),
            Const("MJ", REAL, _pad(mj, (m, ne)), "command shift per register jump [m/m]"),
            *([Const("KNOWN", INT, _pad([d.known for d in ds], (NK,), int),
                     "known states: line-speed deviation, then the coming accelerations"),
               Const("GSS", REAL, _pad(gss, (NP,)), "steady plant state per m/s of line-"
                     "speed deviation")] if NK else []),
        ],
    }


def _vars(D: dict, N: int, actuator: str = "compensator") -> list[Var]:
    M, NA, NP, NY, NK = D["m"], D["NA"], D["NP"], D["NY"], D["NK"]
    ne = D["ne"]
    st = [
        Var("jd", INT, (), "state", "grid design in use"),
        Var("x", REAL, (NA,), "state", "estimate of xa = [x, u, q, xd] (SI)"),
        Var("cmd", REAL, (M,), "state", "commands of the last call [m]"),
        Var("target", REAL, (M,), "state", "knot the commands head for [m]"),
        Var("u_off", REAL, (M,), "state", "command of the steady point regulated about [m]"),
        Var("pend", REAL, (M,), "state", "marks of the repeat under way [m]"),
        Var("pend_has", BOOL, (M,), "state"),
        Var("clk_last", REAL, (), "state", "time of the last repeat update [s]"),
        Var("clk_has_last", BOOL, (), "state"),
        Var("t_call", REAL, (), "state"), Var("has_t_call", BOOL, (), "state"),
        Var("ramp_from", REAL, (M,), "state"), Var("ramp_t0", REAL, (), "state"),
        Var("has_ramp_t0", BOOL, (), "state"), Var("ramp_period", REAL, (), "state"),
        Var("n_fallbacks", INT, (), "state", "QP solves that failed (never reset, as the "
            "runtime's count)"),
        Var("fallbacks", INT, (), "output", "QP solves that failed (safe command used)"),
        Var("repeat_update", BOOL, (), "output", "this call ran the repeat's update"),
    ]
    if NK:
        st += [Var("vr_n", INT, (), "state", "calls since the last repeat"),
               Var("vr_sum", REAL, (), "state"), Var("vr_t0", REAL, (), "state"),
               Var("vr_v0", REAL, (), "state"), Var("vr_t1", REAL, (), "state"),
               Var("vr_v1", REAL, (), "state"),
               Var("w_assumed", REAL, (2,), "state", "speed [m/s] and rate [m/s^2] the "
                   "last prediction assumed"),
               Var("has_w", BOOL, (), "state")]
    tmp = [Var(nm, REAL, (), "temp") for nm in (
        "dt_call", "drive_v", "period", "acc", "dvv", "wt0", "wt1", "s_sgn", "tau", "rate_e",
        "s_ramp")]
    tmp += [Var(nm, INT, (), "temp") for nm in (
        "jn", "r", "k", "a", "b", "q", "n_ok", "nr", "jj")]
    tmp += [Var(nm, BOOL, (), "temp") for nm in ("fire", "any_ok", "chol_ok")]
    tmp += [Var("ev", REAL, (M,), "temp"), Var("e_ok", BOOL, (M,), "temp"),
            Var("yv", REAL, (NY,), "temp"), Var("y_ok", BOOL, (NY,), "temp"),
            Var("okr", INT, (NY,), "temp"), Var("innov", REAL, (NY,), "temp"),
            Var("Lc", REAL, (NY, NY), "temp"), Var("zc", REAL, (NY,), "temp"),
            Var("wc", REAL, (NY,), "temp"), Var("xn", REAL, (NA,), "temp"),
            Var("xp", REAL, (NP,), "temp"), Var("xfull", REAL, (D["NFULL"],), "temp"),
            Var("rest", REAL, (max(D["NR"], 1),), "temp"), Var("e_before", REAL, (ne,), "temp"),
            Var("jump", REAL, (ne,), "temp"), Var("du_s", REAL, (M,), "temp"),
            Var("du", REAL, (M,), "temp"), Var("tgt", REAL, (M,), "temp"),
            Var("goal", REAL, (M,), "temp"), Var("e_est", REAL, (ne,), "temp")]
    return [*interface(N, actuator), *st, *tmp, *limit_temps(), *nearest_temps()]


def _reset(D: dict, extra=()) -> tuple:
    M, NA, NK = D["m"], D["NA"], D["NK"]
    return IF(OR(n.reset, NOT(n.initialised)), [
        nearest("jd", D["ctrl"].speeds, select(n.reset, n.reset_speed, n.line_speed)),
        FOR("k", 0, NA - 1, Assign(n.x[n.k], 0.0)),
        FOR("i", 0, M - 1, Assign(n.cmd[n.i], 0.0), Assign(n.target[n.i], 0.0),
            Assign(n.u_off[n.i], 0.0), Assign(n.pend[n.i], 0.0),
            Assign(n.pend_has[n.i], False), Assign(n.ramp_from[n.i], 0.0)),
        Assign(n.clk_last, 0.0), Assign(n.clk_has_last, False),
        Assign(n.t_call, 0.0), Assign(n.has_t_call, False),
        Assign(n.ramp_t0, 0.0), Assign(n.has_ramp_t0, False), Assign(n.ramp_period, 1.0),
        [Assign(n.vr_n, 0), Assign(n.vr_sum, 0.0), Assign(n.has_w, False)] if NK else [],
        extra,
        Assign(n.initialised, True)])


def _dot(target, row, length, k: str = "k") -> tuple:
    """``target = sum_k row(k)`` over k < length, accumulated in order."""
    return (Assign(n.acc, 0.0), FOR(k, 0, length - 1, Assign(n.acc, n.acc + row(getattr(n, k)))),
            Assign(target, n.acc))


def _switch(D: dict, on_switch=()) -> tuple:
    """CoupledController._switch at the measured line speed."""
    M, NK, ne = D["m"], D["NK"], D["ne"]
    j, jn, r, q = n.jd, n.jn, n.r, n.q
    return (
        nearest("jn", D["ctrl"].speeds, n.line_speed),
        IF(jn.ne(j), [
            Comment("carry the estimate over to the new grid design"),
            FOR("r", 0, n.NPL[j] - 1, Assign(n.xp[r], n.x[r])),
            Assign(n.nr, n.NAJ[j] - n.NPL[j]),
            FOR("r", 0, n.nr - 1, Assign(n.rest[r], n.x[n.NPL[j] + r])),
            [Assign(n.dvv, n.x[n.KNOWN[j, 0]]),
             FOR("r", 0, n.NPL[j] - 1, Assign(n.xp[r], n.xp[r] - n.GSS[j, r] * n.dvv))]
            if NK else [],
            FOR("r", 0, D["NFULL"] - 1,
                _dot(n.xfull[r], lambda k: n.TR[j, r, k] * n.xp[k], n.NPL[j])),
            FOR("r", 0, n.NPL[jn] - 1,
                _dot(n.xp[r], lambda k: n.TI[jn, r, k] * n.xfull[k], D["NFULL"])),
            [Assign(n.dvv, n.dvv + (n.SPEEDS[j] - n.SPEEDS[jn])),
             Assign(n.rest[n.KNOWN[jn, 0] - n.NPL[jn]], n.dvv),
             FOR("r", 0, n.NPL[jn] - 1, Assign(n.xp[r], n.xp[r] + n.GSS[jn, r] * n.dvv))]
            if NK else [],
            FOR("r", 0, ne - 1, _dot(n.e_before[r], lambda k: n.CM[j, r, k] * n.x[k], n.NAJ[j])),
            Assign(j, jn),
            FOR("r", 0, D["NA"] - 1, Assign(n.x[r], 0.0)),
            FOR("r", 0, n.NPL[j] - 1, Assign(n.x[r], n.xp[r])),
            FOR("r", 0, n.nr - 1, Assign(n.x[n.NPL[j] + r], n.rest[r])),
            Comment("absorb the register jump of the re-referred estimate into the steady "
                    "point regulated about"),
            FOR("r", 0, ne - 1, _dot(n.jump[r], lambda k: n.CM[j, r, k] * n.x[k], n.NAJ[j]),
                Assign(n.jump[r], n.e_before[r] - n.jump[r])),
            FOR("r", 0, M - 1, _dot(n.du_s[r], lambda k: n.MJ[j, r, k] * n.jump[k], ne)),
            FOR("r", 0, n.NPL[j] - 1,
                _dot(n.xn[r], lambda k: n.XU[j, r, k] * n.du_s[k], M),
                Assign(n.x[r], n.x[r] - n.xn[r])),
            FOR("q", 0, M - 1, Assign(n.x[n.NPL[j] + q], n.x[n.NPL[j] + q] - n.du_s[q]),
                Assign(n.u_off[q], n.u_off[q] + n.du_s[q])),
            on_switch])
    )


def _kalman_update(D: dict) -> tuple:
    """LQGFilter.update on the rows with a finite measurement."""
    NY = D["NY"]
    j, a, b, k = n.jd, n.a, n.b, n.k
    return (
        Assign(n.n_ok, 0),
        FOR("r", 0, NY - 1, IF(n.y_ok[n.r], [Assign(n.okr[n.n_ok], n.r),
                                            Assign(n.n_ok, n.n_ok + 1)])),
        IF(n.n_ok.gt(0), [
            FOR("a", 0, n.n_ok - 1,
                _dot(n.innov[a], lambda k: n.CM[j, n.okr[a], k] * n.x[k], n.NAJ[j]),
                Assign(n.innov[a], n.yv[n.okr[a]] - n.innov[a])),
            Comment("Cholesky factor of S on the kept rows"),
            Assign(n.chol_ok, True),
            FOR("a", 0, n.n_ok - 1, FOR("b", 0, a,
                Assign(n.acc, n.SF[j, n.okr[a], n.okr[b]]),
                FOR("k", 0, b - 1, Assign(n.acc, n.acc - n.Lc[a, k] * n.Lc[b, k])),
                IF(a.eq(b),
                   IF(n.acc.gt(0.0), Assign(n.Lc[a, a], sqrt(n.acc)),
                      [Assign(n.chol_ok, False), Assign(n.Lc[a, a], 1.0)]),
                   Assign(n.Lc[a, b], n.acc / n.Lc[b, b])))),
            IF(n.chol_ok, [
                FOR("a", 0, n.n_ok - 1, Assign(n.acc, n.innov[a]),
                    FOR("k", 0, a - 1, Assign(n.acc, n.acc - n.Lc[a, k] * n.zc[k])),
                    Assign(n.zc[a], n.acc / n.Lc[a, a])),
                FOR("jj", 0, n.n_ok - 1, Assign(a, n.n_ok - 1 - n.jj), Assign(n.acc, n.zc[a]),
                    FOR("k", a + 1, n.n_ok - 1, Assign(n.acc, n.acc - n.Lc[k, a] * n.wc[k])),
                    Assign(n.wc[a], n.acc / n.Lc[a, a])),
                Comment("x[est] += (Cm P)' S^-1 innov"),
                FOR("b", 0, n.NESTJ[j] - 1,
                    _dot(n.acc, lambda k: n.CP[j, n.okr[k], b] * n.wc[k], n.n_ok),
                    Assign(n.x[n.EST[j, b]], n.x[n.EST[j, b]] + n.acc))])]),
    )


def _predict(D: dict) -> tuple:
    """LQGFilter.predict(tgt - u_off, e): time update with the command applied."""
    M, ne = D["m"], D["ne"]
    j, r = n.jd, n.r
    return (
        FOR("r", 0, ne - 1, _dot(n.e_est[r], lambda k: n.CM[j, r, k] * n.x[k], n.NAJ[j])),
        FOR("r", 0, M - 1, Assign(n.du[r], (n.tgt[r] - n.u_off[r]) - n.x[n.NPL[j] + r])),
        FOR("r", 0, n.NAJ[j] - 1,
            Assign(n.acc, 0.0),
            FOR("k", 0, n.NAJ[j] - 1, Assign(n.acc, n.acc + n.AA[j, r, n.k] * n.x[n.k])),
            Assign(n.wt0, 0.0),
            FOR("k", 0, M - 1, Assign(n.wt0, n.wt0 + n.BB[j, r, n.k] * n.du[n.k])),
            Assign(n.xn[r], n.acc + n.wt0)),
        Comment("the integrators add the measured error where a mark arrived"),
        FOR("r", 0, ne - 1, Assign(n.xn[n.NPL[j] + M + r],
                                   n.x[n.NPL[j] + M + r]
                                   + select(n.e_ok[r], n.ev[r], n.e_est[r]))),
        FOR("r", 0, n.NAJ[j] - 1, Assign(n.x[r], n.xn[r])),
    )


def _preview(D: dict) -> tuple:
    """CoupledController._preview written into the known states."""
    j = n.jd
    n_p = D["NK"] - 1
    return (
        Assign(n.s_sgn, 0.0), Assign(n.tau, 0.0), Assign(n.rate_e, n.speed_rate),
        IF(AND(n.speed_ramp_valid, isfinite(n.speed_target), isfinite(n.speed_rate),
               n.speed_rate.gt(0.0)),
           [Assign(n.s_sgn, select((n.speed_target - n.drive_v).lt(0.0), -1.0, 1.0)),
            Assign(n.tau, fabs(n.speed_target - n.drive_v) / n.speed_rate)],
           Assign(n.rate_e, 0.0)),
        FOR("jj", 0, n_p - 1, Assign(
            n.x[n.KNOWN[j, n.jj + 1]],
            n.s_sgn * n.rate_e * clip((n.tau - to_real(n.jj) * n.period) / n.period, 0.0, 1.0))),
        Assign(n.x[n.KNOWN[j, 0]], n.drive_v + n.s_sgn * n.rate_e
               * py_min(n.tau, 0.5 * n.period) - n.SPEEDS[j]),
    )


def _correct_past_speed() -> tuple:
    j = n.jd
    return IF(AND(n.has_w, n.vr_n.ge(2), NOT(n.vr_t1.le(n.vr_t0))), [
        Assign(n.wt0, n.vr_sum / to_real(n.vr_n)),
        Assign(n.wt1, (n.vr_v1 - n.vr_v0) / (n.vr_t1 - n.vr_t0)),
        Assign(n.wt0, n.wt0 - n.w_assumed[0]), Assign(n.wt1, n.wt1 - n.w_assumed[1]),
        FOR("r", 0, n.NPL[j] - 1, Assign(
            n.x[n.r], n.x[n.r] + (n.AA[j, n.r, n.KNOWN[j, 0]] * n.wt0
                                  + n.AA[j, n.r, n.KNOWN[j, 1]] * n.wt1)))])


def coupled_body(D: dict, c: float, new_target: tuple, reset_extra=(), on_switch=(),
                 finish=()) -> tuple:
    """CoupledController.step; ``new_target`` fills ``tgt`` (before the limiter)
    from ``target``, the estimate ``x`` and ``period``."""
    M, NK, ne, nT = D["m"], D["NK"], D["ne"], D["nT"]
    j, i = n.jd, n.i
    push_v = [IF(n.vr_n.eq(0), [Assign(n.vr_t0, n.t_now), Assign(n.vr_v0, n.drive_v)]),
              Assign(n.vr_t1, n.t_now), Assign(n.vr_v1, n.drive_v),
              Assign(n.vr_sum, n.vr_sum + n.drive_v), Assign(n.vr_n, n.vr_n + 1)] if NK else []
    first_v = [Assign(n.vr_n, 1), Assign(n.vr_sum, n.drive_v), Assign(n.vr_t0, n.t_now),
               Assign(n.vr_v0, n.drive_v), Assign(n.vr_t1, n.t_now),
               Assign(n.vr_v1, n.drive_v)] if NK else []
    return block(
        _reset(D, reset_extra),
        Assign(n.repeat_update, False),
        Assign(n.dt_call, select(n.has_t_call, py_max(n.t_now - n.t_call, 1e-9), CALL_PERIOD)),
        Assign(n.t_call, n.t_now), Assign(n.has_t_call, True),
        Comment("the line speed as the linearisation's v_line means it: the drive's "
                "reference, else the measured speed"),
        Assign(n.drive_v, select(AND(n.speed_reference_valid, isfinite(n.speed_reference)),
                                 n.speed_reference, n.line_speed)) if NK else [],
        push_v,
        Comment("repeat clock: an update at the first call >= 0.6 repeats after the last "
                "one at which a new mark has arrived"),
        FOR("i", 0, M - 1, IF(n.mark_valid[i], [Assign(n.pend[i], n.mark_error[i]),
                                                Assign(n.pend_has[i], True)])),
        Assign(n.period, c / py_max(n.line_speed, 1e-3)),
        Assign(n.any_ok, False),
        FOR("i", 0, M - 1, IF(AND(n.pend_has[i], isfinite(n.pend[i])),
                              Assign(n.any_ok, True))),
        Assign(n.fire, AND(n.any_ok, OR(
            AND(NOT(n.clk_has_last), (0.6 * n.period).eq(0.6 * n.period)),
            AND(n.clk_has_last, (n.t_now - n.clk_last).ge(0.6 * n.period))))),
        IF(n.fire, [
            Assign(n.repeat_update, True),
            FOR("i", 0, M - 1, Assign(n.ev[i], n.pend[i]),
                Assign(n.e_ok[i], AND(n.pend_has[i], isfinite(n.pend[i]))),
                Assign(n.pend[i], 0.0), Assign(n.pend_has[i], False)),
            Assign(n.clk_last, n.t_now), Assign(n.clk_has_last, True),
            _correct_past_speed() if NK else [],
            _switch(D, on_switch),
            Comment("measurements: the marks (a missing one skipped), the load cells "
                    "less the design's operating point"),
            FOR("i", 0, ne - 1, Assign(n.yv[i], n.ev[i]), Assign(n.y_ok[i], n.e_ok[i])),
            FOR("i", 0, nT - 1, Assign(n.yv[ne + i], n.tension[i] - n.T0[j, i]),
                Assign(n.y_ok[ne + i], isfinite(n.yv[ne + i]))) if nT else [],
            [_preview(D),
             Assign(n.w_assumed[0], n.x[n.KNOWN[j, 0]] + n.SPEEDS[j]),
             Assign(n.w_assumed[1], n.x[n.KNOWN[j, 1]] + 0.0), Assign(n.has_w, True),
             first_v] if NK else [],
            _kalman_update(D),
            new_target,
            Comment("the command a repeat from now: within stroke and reachable at the "
                    "rate limit"),
            limiter("tgt", "target", lambda ix: n.tgt[ix], n.period, M),
            _predict(D),
            FOR("i", 0, M - 1, Assign(n.ramp_from[i], n.cmd[i])),
            Assign(n.ramp_t0, n.t_now), Assign(n.has_ramp_t0, True),
            Assign(n.ramp_period, n.period),
            FOR("i", 0, M - 1, Assign(n.target[i], n.tgt[i]))]),
        FOR("i", 0, M - 1, Assign(n.goal[i], n.target[i])),
        IF(AND(n.RAMPJ[j].eq(1), n.has_ramp_t0), [
            Comment("each command is held for one call: aim at the ramp's value in the "
                    "middle of that call"),
            Assign(n.s_ramp, py_min((n.t_now - n.ramp_t0 + 0.5 * CALL_PERIOD) / n.ramp_period,
                                    1.0)),
            FOR("i", 0, M - 1, Assign(n.goal[i], n.ramp_from[i]
                                      + n.s_ramp * (n.target[i] - n.ramp_from[i])))]),
        limiter("cmd", "cmd", lambda ix: n.goal[ix], n.dt_call, M),
        FOR("i", 0, M - 1, Assign(n.u[i], n.cmd[i])),
        Assign(n.fallbacks, n.n_fallbacks),
        finish,
    )


def _circumference(plant: Plant) -> float:
    return float(plant.unit(1).circumference)


def lower_lqr(doc: dict, plant: Plant, name: str, header: list[str]) -> Program:
    """CoupledController of an ``lqr`` gains document (without a ramp plan)."""
    D = _data(doc, plant)
    M = D["m"]
    lqg = FOR("i", 0, M - 1,
              _dot(n.du[n.i], lambda k: n.KK[n.jd, n.i, k] * n.x[k], n.NAJ[n.jd]),
              Assign(n.tgt[n.i], n.target[n.i] + (-n.du[n.i])))
    body = coupled_body(D, _circumference(plant), (Comment("LQR: du = -K xa"), lqg))
    return Program(name, "lqr", header, dedupe(_vars(D, plant.n_units, plant.drive.actuator)),
                   [*D["consts"], *limit_consts(plant)], body, CALL_PERIOD, M)


def lower_mpc(doc: dict, plant: Plant, name: str, header: list[str],
              settings: dict | None = None) -> Program:
    """MPCController of an ``mpc`` gains document (without a ramp plan): the
    filter and switching as :func:`lower_lqr`, the QP of each grid speed
    solved by OSQP's generated C (``Extern('osqp_solve')``).

    ``settings`` override the OSQP settings of every grid QP (testing: a
    forced failure with ``max_iter = 1``)."""
    from ..design.mpc import MPCProblem
    from ..design.mpc_runtime import MPCController

    D = _data(doc, plant)
    M, ne = D["m"], D["ne"]
    rt = MPCController(doc, plant)
    probs = [MPCProblem(d, horizon=h, stroke=rt.limit.stroke, weights=rt.w, settings=settings)
             for d, h in zip(rt.designs, rt.horizons, strict=True)]
    H = [p.H for p in probs]
    HM, nz, nc = max(H), [p.nz for p in probs], [p.Acon.shape[0] for p in probs]
    NZ, NC = max(nz), max(nc)
    NA = D["NA"]
    consts = [
        Const("HJ", INT, np.array(H), "MPC horizon of each grid design [repeats]"),
        Const("NZJ", INT, np.array(nz), "QP variables: H (N-1) commands [um], N-1 slacks"),
        Const("NCJ", INT, np.array(nc), "QP constraint rows"),
        Const("QF", REAL, _pad([p.F for p in probs], (HM * M, NA)), "linear cost: q = 2 F z0"),
        Const("QEE", REAL, _pad([p.Ee for p in probs], (HM * ne, NA)),
              "free response of the predicted errors [um per SI state]"),
        Const("ETOL", REAL, _pad([np.where(np.isfinite(p._e_tol), p._e_tol, 0.0)
                                  for p in probs], (HM * ne,)),
              "soft register tolerance of each predicted error [um]"),
        Const("ETOL_FREE", INT, _pad([(~np.isfinite(p._e_tol)).astype(int) for p in probs],
                                     (HM * ne,), int),
              "1: no soft row (before the colour's window)"),
    ]
    vars_ = [Var("has_plan", BOOL, (), "state", "the last QP's plan is good"),
             Var("plan", REAL, (HM, M), "state", "the last good plan of commands [m]"),
             Var("n_solves", INT, (), "state"),
             Var("qp_status", INT, (), "output", "OSQP status of the last solve (1 solved)"),
             Var("qp_iterations", INT, (), "output", "OSQP iterations of the last solve"),
             Var("last_status", INT, (), "state"), Var("last_iterations", INT, (), "state"),
             Var("qp_q", REAL, (NZ,), "temp"), Var("qp_l", REAL, (NC,), "temp"),
             Var("qp_u", REAL, (NC,), "temp"), Var("qp_x", REAL, (NZ,), "temp"),
             Var("qp_ok", BOOL, (), "temp"), Var("rstep", REAL, (M,), "temp"),
             Var("row", INT, (), "temp"), Var("hh", INT, (), "temp")]
    j, i, k, hh, row = n.jd, n.i, n.k, n.hh, n.row
    inf = OSQP_INFTY

    def bound(target, value) -> tuple:  # OSQP's Python interface: clamp to +-OSQP_INFTY
        return (Assign(target, value),
                Assign(target, select(target.lt(-inf), -inf, select(target.gt(inf), inf,
                                                                    target))))

    uprev = n.x[n.NPL[j] + i] * U_SCALE
    solve = block(
        Comment("MPC: the condensed QP of this grid speed (regctl.design.mpc.MPCProblem)"),
        FOR("i", 0, M - 1, Assign(n.rstep[i], n.RATE[i] * n.period)),
        Assign(n.n_solves, n.n_solves + 1),
        FOR("k", 0, n.HJ[j] * M - 1,
            _dot(n.qp_q[k], lambda c: n.QF[j, k, c] * n.x[c], n.NAJ[j], "q"),
            Assign(n.qp_q[k], 2.0 * n.qp_q[k])),
        FOR("k", n.HJ[j] * M, n.NZJ[j] - 1, Assign(n.qp_q[k], 0.0)),
        Comment("stroke rows, then rate rows (the first against the previous command)"),
        FOR("hh", 0, n.HJ[j] - 1, FOR("i", 0, M - 1,
            Assign(row, hh * M + i),
            bound(n.qp_l[row], -(n.STROKE[i] * U_SCALE)),
            bound(n.qp_u[row], n.STROKE[i] * U_SCALE),
            Assign(row, n.HJ[j] * M + hh * M + i),
            IF(hh.eq(0), [bound(n.qp_l[row], -(n.rstep[i] * U_SCALE) + uprev),
                          bound(n.qp_u[row], n.rstep[i] * U_SCALE + uprev)],
               [bound(n.qp_l[row], -(n.rstep[i] * U_SCALE)),
                bound(n.qp_u[row], n.rstep[i] * U_SCALE)]))),
        Comment("soft register rows e - s <= e_max and e + s >= -e_max, then s >= 0"),
        FOR("k", 0, n.HJ[j] * ne - 1,
            _dot(n.acc, lambda c: n.QEE[j, k, c] * n.x[c], n.NAJ[j], "q"),
            Assign(row, 2 * n.HJ[j] * M + k),
            Assign(n.qp_l[row], -inf),
            IF(n.ETOL_FREE[j, k].eq(1), bound(n.qp_u[row], inf + 0.0 * n.acc),
               bound(n.qp_u[row], n.ETOL[j, k] - n.acc)),
            Assign(row, 2 * n.HJ[j] * M + n.HJ[j] * ne + k),
            IF(n.ETOL_FREE[j, k].eq(1), bound(n.qp_l[row], -inf - 0.0 * n.acc),
               bound(n.qp_l[row], -n.ETOL[j, k] - n.acc)),
            Assign(n.qp_u[row], inf)),
        FOR("i", 0, ne - 1, Assign(row, 2 * n.HJ[j] * M + 2 * n.HJ[j] * ne + i),
            Assign(n.qp_l[row], 0.0), Assign(n.qp_u[row], inf)),
        Extern("osqp_solve", ("jd", "qp_q", "qp_l", "qp_u", "qp_x", "last_status",
                              "last_iterations", "NZJ")),
        Assign(n.qp_ok, n.last_status.eq(1)),
        FOR("k", 0, n.NZJ[j] - 1, IF(NOT(isfinite(n.qp_x[k])), Assign(n.qp_ok, False))),
        IF(n.qp_ok, [
            Comment("the QP's commands are about the design's steady point"),
            FOR("hh", 0, n.HJ[j] - 1, FOR("i", 0, M - 1, Assign(
                n.plan[hh, i], n.qp_x[hh * M + i] / U_SCALE + n.u_off[i]))),
            FOR("i", 0, M - 1, Assign(n.tgt[i], n.qp_x[i] / U_SCALE + n.u_off[i])),
            Assign(n.has_plan, True)],
           [Comment("fallback: the second move of the last good plan, else hold; within "
                    "the rate and stroke limits"),
            Assign(n.n_fallbacks, n.n_fallbacks + 1),
            FOR("i", 0, M - 1,
                Assign(n.tgt[i], select(AND(n.has_plan, n.HJ[j].ge(2)), n.plan[1, i],
                                        n.target[i])),
                Assign(n.tgt[i], select(isfinite(n.tgt[i]), n.tgt[i], n.target[i])),
                Assign(n.tgt[i], clip(n.tgt[i] - n.target[i], -n.rstep[i], n.rstep[i])),
                Assign(n.tgt[i], clip(n.target[i] + n.tgt[i], -n.STROKE[i], n.STROKE[i]))),
            Assign(n.has_plan, False)]),
    )
    # the runtime's reset keeps the last plan, the solve count and the
    # fallback count (MPCController sets them once, at construction)
    body = coupled_body(D, _circumference(plant), solve,
                        on_switch=Assign(n.has_plan, False),
                        finish=(Assign(n.qp_status, n.last_status),
                                Assign(n.qp_iterations, n.last_iterations)))
    prog = Program(name, "mpc", header,
                   dedupe([*_vars(D, plant.n_units, plant.drive.actuator), *vars_]),
                   [*D["consts"], *consts, *limit_consts(plant)], body, CALL_PERIOD, M,
                   extern={"osqp": {"problems": probs}})
    return prog
