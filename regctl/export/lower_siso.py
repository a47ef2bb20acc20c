"""Lowering of the per-unit strategies: the scheduled PI(D)
(:class:`regctl.design.runtime.ScheduledPID`) and the Smith predictor
(:class:`regctl.design.strategies.SmithPredictor`), statement for statement.

Where the runtime marks "nothing yet" with NaN (the previous error, the
time of the previous call) the exported code keeps a flag beside the value:
Structured Text has no NaN literal, and the flag is the same test.
"""

from __future__ import annotations

import numpy as np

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
    schedule_point,
    schedule_temps,
    scheduled,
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
    Names,
    Program,
    Var,
    block,
    clip,
    isfinite,
    py_max,
    select,
)

n = Names()


class UnsupportedGains(ValueError):
    """The gains document has a shape the exporter cannot lower."""


def _gain_table(doc: dict, N: int, key: str) -> np.ndarray:
    return np.array([[float(e["loops"][str(k)][key]) for k in range(2, N + 1)]
                     for e in doc["schedule"]])


def _call_clock() -> tuple:
    """dt since the previous call (the call period at the first), as the runtimes."""
    return (Assign(n.dt_call, select(n.has_t_call, py_max(n.t_now - n.t_call, 1e-9), CALL_PERIOD)),
            Assign(n.t_call, n.t_now), Assign(n.has_t_call, True))


def _common_state(M: int) -> list[Var]:
    return [Var("cmd", REAL, (M,), "state", "commands of the last call [m]"),
            Var("target", REAL, (M,), "state", "commands the loops ask for [m] (the "
                "integral state: clamped at the stroke, the anti-windup)"),
            Var("t_last", REAL, (M,), "state", "time of the last mark of each colour [s]"),
            Var("t_call", REAL, (), "state", "time of the last call [s]"),
            Var("has_t_call", BOOL, (), "state"),
            Var("dt_call", REAL, (), "temp"), Var("Tm", REAL, (), "temp"),
            Var("du", REAL, (), "temp")]


def lower_pid(doc: dict, plant: Plant, name: str, header: list[str]) -> Program:
    """:class:`~regctl.design.runtime.ScheduledPID` of a ``pid`` gains document."""
    N = plant.n_units
    M = N - 1
    speeds = np.array([float(e["speed"]) for e in doc["schedule"]])
    consts = [Const("SPEEDS", REAL, speeds, "grid speeds [m/s]"),
              Const("KP", REAL, _gain_table(doc, N, "kp"), "proportional gains [m/m] per "
                    "grid speed and colour (signs included)"),
              Const("KI", REAL, _gain_table(doc, N, "ki"), "integral gains [m/(m s)]"),
              Const("KD", REAL, _gain_table(doc, N, "kd"), "derivative gains [m s/m]"),
              *limit_consts(plant)]
    vars_ = [*interface(N, plant.drive.actuator), *_common_state(M),
             Var("e1", REAL, (M,), "state", "previous error of each colour [m]"),
             Var("e2", REAL, (M,), "state", "the one before [m]"),
             Var("has_e1", BOOL, (M,), "state"), Var("has_e2", BOOL, (M,), "state"),
             Var("d2", REAL, (), "temp"),
             *schedule_temps(), *limit_temps()]
    i = n.i
    e, tm = n.mark_error[i], n.mark_time[i]
    kp, ki, kd = (scheduled(speeds, T, i) for T in ("KP", "KI", "KD"))
    body = block(
        IF(OR(n.reset, NOT(n.initialised)), [
            FOR("i", 0, M - 1, Assign(n.cmd[i], 0.0), Assign(n.target[i], 0.0),
                Assign(n.e1[i], 0.0), Assign(n.e2[i], 0.0), Assign(n.t_last[i], 0.0),
                Assign(n.has_e1[i], False), Assign(n.has_e2[i], False)),
            Assign(n.t_call, 0.0), Assign(n.has_t_call, False),
            Assign(n.initialised, True)]),
        Comment("gains at the measured line speed (linear between grid speeds, clamped)"),
        schedule_point(speeds, n.line_speed),
        Comment("velocity form, one update per register mark; a missing mark is skipped "
                "(the next one's T is longer)"),
        FOR("i", 0, M - 1, IF(AND(n.mark_valid[i], isfinite(e)), [
            IF(NOT(n.has_e1[i]), [Assign(n.e1[i], e), Assign(n.t_last[i], tm),
                                  Assign(n.has_e1[i], True)],
               [Assign(n.Tm, py_max(tm - n.t_last[i], 1e-6)),
                Assign(n.d2, select(n.has_e2[i], (e - 2.0 * n.e1[i] + n.e2[i]) / n.Tm, 0.0)),
                Assign(n.du, -(kp * (e - n.e1[i]) + ki * n.Tm * e + kd * n.d2)),
                Comment("anti-windup: the integral lives in the target, clamped at the stroke"),
                Assign(n.target[i], clip(n.target[i] + n.du, -n.STROKE[i], n.STROKE[i])),
                Assign(n.e2[i], n.e1[i]), Assign(n.has_e2[i], True),
                Assign(n.e1[i], e), Assign(n.t_last[i], tm)])])),
        _call_clock(),
        limiter("cmd", "cmd", lambda ix: n.target[ix], n.dt_call, M),
        FOR("i", 0, M - 1, Assign(n.u[i], n.cmd[i])),
    )
    return Program(name, "pid", header, dedupe(vars_), consts, body, CALL_PERIOD, M)


def lower_smith(doc: dict, plant: Plant, name: str, header: list[str]) -> Program:
    """:class:`~regctl.design.strategies.SmithPredictor` of a ``smith`` gains document."""
    from ..design.strategies import SmithPredictor

    SmithPredictor(doc, plant)  # the runtime's own checks of the document (its form)
    N = plant.n_units
    M = N - 1
    sch = doc["schedule"]
    ns = len(sch)
    speeds = np.array([float(e["speed"]) for e in sch])
    models = [[{k2: np.atleast_2d(np.asarray(e["loops"][str(k)]["internal_model"][k2], float))
                for k2 in ("A", "B", "C0")} for k in range(2, N + 1)] for e in sch]
    nx = [models[0][c]["A"].shape[0] for c in range(M)]
    for j in range(ns):
        for c in range(M):
            if models[j][c]["A"].shape != (nx[c], nx[c]):
                raise UnsupportedGains(
                    f"smith: the internal model of colour {c + 2} has {models[j][c]['A'].shape[0]}"
                    f" states at {speeds[j]:g} m/s and {nx[c]} at {speeds[0]:g} m/s; the "
                    "runtime carries the state across speeds, so they must agree")
    d = np.array([[int(e["loops"][str(k)]["delay_samples"]) for k in range(2, N + 1)]
                  for e in sch])
    lh = np.array([max(int(d[:, c].max()), 1) for c in range(M)])
    NX, LH = max(nx), int(lh.max())
    SA = np.zeros((ns, M, NX, NX))
    SB = np.zeros((ns, M, NX))
    SC = np.zeros((ns, M, NX))
    for j in range(ns):
        for c in range(M):
            m_ = models[j][c]
            SA[j, c, :nx[c], :nx[c]] = m_["A"]
            SB[j, c, :nx[c]] = m_["B"][:, 0]
            SC[j, c, :nx[c]] = m_["C0"][0]
    consts = [Const("SPEEDS", REAL, speeds, "grid speeds [m/s]"),
              Const("KP", REAL, _gain_table(doc, N, "kp"), "primary PI proportional gains "
                    "[m/m] per grid speed and colour"),
              Const("KI", REAL, _gain_table(doc, N, "ki"), "primary PI integral gains "
                    "[m/(m s)]"),
              Const("SA", REAL, SA, "internal model A per grid speed and colour "
                    "(one step per mark)"),
              Const("SB", REAL, SB, "internal model B [state per m of command]"),
              Const("SC0", REAL, SC, "delay-free model output row C0 [m of register per state]"),
              Const("SD", INT, d, "model delay d [marks] per grid speed and colour"),
              Const("NXC", INT, np.array(nx), "internal model states per colour"),
              Const("LHC", INT, lh, "length of each colour's history of y0"),
              *limit_consts(plant)]
    vars_ = [*interface(N, plant.drive.actuator), *_common_state(M),
             Var("x", REAL, (M, NX), "state", "internal model states"),
             Var("hist", REAL, (M, LH), "state", "y0 at the last marks, newest last [m]"),
             Var("c1", REAL, (M,), "state", "previous Smith-corrected error [m]"),
             Var("has_c1", BOOL, (M,), "state"),
             Var("j", INT, (), "temp"), Var("y0", REAL, (), "temp"), Var("dd", INT, (), "temp"),
             Var("c", REAL, (), "temp"), Var("xn", REAL, (NX,), "temp"),
             Var("k", INT, (), "temp"), Var("r", INT, (), "temp"), Var("acc", REAL, (), "temp"),
             *schedule_temps(), *nearest_temps(), *limit_temps()]
    i, j, k, r = n.i, n.j, n.k, n.r
    e, tm = n.mark_error[i], n.mark_time[i]
    kp, ki = (scheduled(speeds, T, i) for T in ("KP", "KI"))
    body = block(
        IF(OR(n.reset, NOT(n.initialised)), [
            FOR("i", 0, M - 1, Assign(n.cmd[i], 0.0), Assign(n.target[i], 0.0),
                Assign(n.c1[i], 0.0), Assign(n.has_c1[i], False), Assign(n.t_last[i], 0.0),
                FOR("k", 0, NX - 1, Assign(n.x[i, k], 0.0)),
                FOR("k", 0, LH - 1, Assign(n.hist[i, k], 0.0))),
            Assign(n.t_call, 0.0), Assign(n.has_t_call, False),
            Assign(n.initialised, True)]),
        Comment("internal models of the nearest grid speed; PI gains interpolated"),
        nearest("j", speeds, n.line_speed),
        schedule_point(speeds, n.line_speed),
        FOR("i", 0, M - 1, IF(AND(n.mark_valid[i], isfinite(e)), [
            Assign(n.y0, 0.0),
            FOR("k", 0, n.NXC[i] - 1, Assign(n.y0, n.y0 + n.SC0[j, i, k] * n.x[i, k])),
            Assign(n.dd, n.SD[j, i]),
            Comment("Smith-corrected error e + y0 - y0(d marks ago)"),
            IF(n.dd.gt(0), Assign(n.c, e + n.y0 - n.hist[i, n.LHC[i] - n.dd]),
               Assign(n.c, e + n.y0 - n.y0)),
            FOR("k", 0, n.LHC[i] - 2, Assign(n.hist[i, k], n.hist[i, k + 1])),
            Assign(n.hist[i, n.LHC[i] - 1], n.y0),
            IF(AND(n.has_c1[i], isfinite(n.c1[i])), [
                Assign(n.Tm, py_max(tm - n.t_last[i], 1e-6)),
                Assign(n.du, -(kp * (n.c - n.c1[i]) + ki * n.Tm * n.c)),
                Assign(n.target[i], clip(n.target[i] + n.du, -n.STROKE[i], n.STROKE[i]))]),
            Assign(n.c1[i], n.c), Assign(n.has_c1[i], True), Assign(n.t_last[i], tm),
            Comment("advance the internal model with the command now applied"),
            FOR("r", 0, n.NXC[i] - 1,
                Assign(n.acc, 0.0),
                FOR("k", 0, n.NXC[i] - 1, Assign(n.acc, n.acc + n.SA[j, i, r, k] * n.x[i, k])),
                Assign(n.xn[r], n.acc + n.SB[j, i, r] * n.target[i])),
            FOR("r", 0, n.NXC[i] - 1, Assign(n.x[i, r], n.xn[r]))])),
        _call_clock(),
        limiter("cmd", "cmd", lambda ix: n.target[ix], n.dt_call, M),
        FOR("i", 0, M - 1, Assign(n.u[i], n.cmd[i])),
    )
    return Program(name, "smith", header, dedupe(vars_), consts, body, CALL_PERIOD, M)
