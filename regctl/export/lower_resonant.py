"""Lowering of the PI + resonator strategy
(:class:`regctl.design.resonant.ScheduledResonantPI`), statement for statement.

Each resonator state X_h is complex in the runtime; here it is the pair
(XR, XI) and every complex product is written out:
e^{j theta} X = (cos theta XR - sin theta XI) + j (sin theta XR + cos theta XI),
Re(g dX) = g_r dXR - g_i dXI with g = k_r e^{j phi}.
"""

from __future__ import annotations

import math

import numpy as np

from ..plant import Plant
from .common import (
    CALL_PERIOD,
    dedupe,
    interface,
    limit_consts,
    limit_temps,
    limiter,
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
    cos,
    fabs,
    isfinite,
    py_max,
    select,
    sin,
)
from .lower_siso import _call_clock, _common_state, _gain_table

n = Names()


def _scheduled3(speeds: np.ndarray, table: str, i, h):
    """``interpolate_schedule(speeds, TABLE, v)[i, h]`` after ``schedule_point``."""
    T = getattr(n, table)
    if len(speeds) == 1:
        return T[0, i, h]
    return (1.0 - n.sch_f) * T[n.sch_i, i, h] + n.sch_f * T[n.sch_i + 1, i, h]


def lower_pid_resonant(doc: dict, plant: Plant, name: str, header: list[str]) -> Program:
    """:class:`~regctl.design.resonant.ScheduledResonantPI` of a ``pid_resonant``
    gains document."""
    from ..design.resonant import resonant_controller

    rt = resonant_controller(doc, plant)  # the runtime's own reading of the document
    N = plant.n_units
    M = N - 1
    speeds = np.asarray(rt.speeds, float)
    H = rt.kr.shape[2]
    consts = [Const("SPEEDS", REAL, speeds, "grid speeds [m/s]"),
              Const("KP", REAL, _gain_table(doc, N, "kp"), "PI proportional gains [m/m] per "
                    "grid speed and colour (signs included)"),
              Const("KI", REAL, _gain_table(doc, N, "ki"), "PI integral gains [m/(m s)]"),
              Const("KR", REAL, rt.kr, "resonator gains |g| [1/s] per grid speed, colour "
                    "and resonator"),
              Const("PH", REAL, np.unwrap(rt.phase, axis=0), "resonator phases [rad] "
                    "(unwrapped along the speeds: interpolated as angles)"),
              Const("HZ", REAL, rt.hz, "resonator frequency per unit line speed [Hz per m/s] "
                    "(the crank's; 0: unused)"),
              *limit_consts(plant)]
    vars_ = [*interface(N, plant.drive.actuator), *_common_state(M),
             Var("e1", REAL, (M,), "state", "previous error of each colour [m]"),
             Var("has_e1", BOOL, (M,), "state"),
             Var("XR", REAL, (M, H), "state", "resonator states, real part [m s]"),
             Var("XI", REAL, (M, H), "state", "resonator states, imaginary part [m s]"),
             Var("v", REAL, (), "temp"), Var("th", REAL, (), "temp"),
             Var("cs", REAL, (H,), "temp"), Var("sn", REAL, (H,), "temp"),
             Var("xrn", REAL, (H,), "temp"), Var("xin", REAL, (H,), "temp"),
             Var("g_abs", REAL, (), "temp"), Var("g_arg", REAL, (), "temp"),
             Var("dres", REAL, (), "temp"), Var("want", REAL, (), "temp"),
             Var("h", INT, (), "temp"),
             *schedule_temps(), *limit_temps()]
    i, h = n.i, n.h
    e, tm = n.mark_error[i], n.mark_time[i]
    kp, ki = (scheduled(speeds, T, i) for T in ("KP", "KI"))
    turn_r = n.cs[h] * n.XR[i, h] - n.sn[h] * n.XI[i, h]
    turn_i = n.sn[h] * n.XR[i, h] + n.cs[h] * n.XI[i, h]
    body = block(
        IF(OR(n.reset, NOT(n.initialised)), [
            FOR("i", 0, M - 1, Assign(n.cmd[i], 0.0), Assign(n.target[i], 0.0),
                Assign(n.e1[i], 0.0), Assign(n.t_last[i], 0.0), Assign(n.has_e1[i], False),
                FOR("h", 0, H - 1, Assign(n.XR[i, h], 0.0), Assign(n.XI[i, h], 0.0))),
            Assign(n.t_call, 0.0), Assign(n.has_t_call, False),
            Assign(n.initialised, True)]),
        Comment("the measured line speed (the first grid speed if it is not a number): "
                "gains interpolated at it (clamped), resonator frequencies proportional to it"),
        Assign(n.v, select(isfinite(n.line_speed), n.line_speed, float(speeds[0]))),
        schedule_point(speeds, n.v),
        FOR("i", 0, M - 1, IF(AND(n.mark_valid[i], isfinite(e)), [
            IF(NOT(n.has_e1[i]), [Assign(n.e1[i], e), Assign(n.t_last[i], tm),
                                  Assign(n.has_e1[i], True)],
               [Assign(n.Tm, py_max(tm - n.t_last[i], 1e-6)),
                Comment("each resonator turns by the crank's angle since the last mark and "
                        "integrates T e; its output's increment Re(g dX) joins the PI's"),
                Assign(n.dres, 0.0),
                FOR("h", 0, H - 1,
                    Assign(n.th, 2.0 * math.pi * n.HZ[i, h] * n.v * n.Tm),
                    Assign(n.cs[h], cos(n.th)), Assign(n.sn[h], sin(n.th)),
                    Assign(n.xrn[h], turn_r + n.Tm * e),
                    Assign(n.xin[h], turn_i),
                    Assign(n.g_abs, _scheduled3(speeds, "KR", i, h)),
                    Assign(n.g_arg, _scheduled3(speeds, "PH", i, h)),
                    Assign(n.dres, n.dres + n.g_abs * cos(n.g_arg) * (n.xrn[h] - n.XR[i, h])
                           - n.g_abs * sin(n.g_arg) * (n.xin[h] - n.XI[i, h]))),
                Assign(n.du, -(kp * (e - n.e1[i]) + ki * n.Tm * e + n.dres)),
                Assign(n.want, n.target[i] + n.du),
                IF(OR(fabs(n.want).gt(n.STROKE[i]), NOT(isfinite(n.want))), [
                    Comment("anti-windup: at the stroke the resonators turn but do not "
                            "integrate"),
                    FOR("h", 0, H - 1, Assign(n.xrn[h], turn_r), Assign(n.xin[h], turn_i)),
                    Assign(n.want, select(isfinite(n.want),
                                          clip(n.want, -n.STROKE[i], n.STROKE[i]),
                                          n.target[i]))]),
                FOR("h", 0, H - 1, Assign(n.XR[i, h], n.xrn[h]), Assign(n.XI[i, h], n.xin[h])),
                Assign(n.target[i], n.want),
                Assign(n.e1[i], e), Assign(n.t_last[i], tm)])])),
        _call_clock(),
        limiter("cmd", "cmd", lambda ix: n.target[ix], n.dt_call, M),
        FOR("i", 0, M - 1, Assign(n.u[i], n.cmd[i])),
    )
    return Program(name, "pid_resonant", header, dedupe(vars_), consts, body, CALL_PERIOD, M)
