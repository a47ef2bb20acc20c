"""Pieces every lowered controller shares: the interface, the schedule
interpolation, the nearest grid speed and the stroke/rate limiter, each the
statement-for-statement image of its Python original in
:mod:`regctl.design.runtime` and :mod:`regctl.design.coupled`."""

from __future__ import annotations

import numpy as np

from ..plant import Plant
from .ir import (
    BOOL,
    FOR,
    IF,
    INT,
    REAL,
    Assign,
    Const,
    Names,
    Var,
    clip,
    fabs,
    isfinite,
    select,
)

n = Names()

#: The call period of every runtime controller [s] (``sample_time`` of
#: regctl.design.runtime.ScheduledPID, SmithPredictor, CoupledController)
CALL_PERIOD = 0.05


def limits(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """Stroke [m] and rate [m/s] of compensators 2..N."""
    N = plant.n_units
    stroke = np.array([plant.unit(k - 1).compensator_stroke for k in range(2, N + 1)])
    rate = np.array([plant.unit(k - 1).compensator_rate for k in range(2, N + 1)])
    return stroke, rate


#: What the command output drives, by register actuator (``[drive] actuator``).
OUTPUT_TEXT = {
    "compensator": "compensator position commands u_2..u_N [m]",
    "phase": ("phase offset commands of print cylinders 2..N on the master, as surface "
              "length u_2..u_N [m] (cylinder k turns by u_k / r_k rad; electronic line "
              "shaft, [drive] actuator = phase)"),
}


def interface(N: int, actuator: str = "compensator") -> list[Var]:
    """Inputs and the command output every exported controller has (the
    :class:`regctl.controller.Observation` as fixed-size arrays); ``actuator``
    names what the output drives (:data:`OUTPUT_TEXT`)."""
    M = N - 1
    return [
        Var("reset", BOOL, (), "input", "TRUE: re-initialise at reset_speed before this "
            "step (the first call must have it)"),
        Var("reset_speed", REAL, (), "input", "line speed the controller starts at [m/s]"),
        Var("t_now", REAL, (), "input", "time of this call [s] (a monotonic clock)"),
        Var("mark_valid", BOOL, (M,), "input",
            "a register mark of colour 2+i arrived since the last call"),
        Var("mark_time", REAL, (M,), "input",
            "time that mark was sampled [s], same clock as t_now"),
        Var("mark_error", REAL, (M,), "input", "measured registration error of that mark [m]"),
        Var("tension", REAL, (N + 1,), "input", "load-cell tensions T_0..T_N [N]"),
        Var("line_speed", REAL, (), "input", "measured web speed at print cylinder 1 [m/s]"),
        Var("speed_reference_valid", BOOL, (), "input",
            "the drive gives its ramp generator's output"),
        Var("speed_reference", REAL, (), "input", "drive's line-speed reference now [m/s]"),
        Var("speed_ramp_valid", BOOL, (), "input",
            "the drive gives the speed it is heading for and its rate"),
        Var("speed_target", REAL, (), "input", "speed the ramp generator heads for [m/s]"),
        Var("speed_rate", REAL, (), "input", "magnitude of the ramp generator's rate [m/s^2]"),
        Var("u", REAL, (M,), "output", OUTPUT_TEXT[actuator]),
        Var("initialised", BOOL, (), "state", "the reset has run"),
    ]


def limit_consts(plant: Plant) -> list[Const]:
    stroke, rate = limits(plant)
    what = "phase offset (the compensator's limits)" if plant.drive.actuator == "phase" \
        else "compensator"
    return [Const("STROKE", REAL, stroke, f"{what} stroke (+-) [m]"),
            Const("RATE", REAL, rate, f"{what} rate limit [m/s]")]


def limit_temps() -> list[Var]:
    return [Var("lim_new", REAL, (), "temp"), Var("lim_step", REAL, (), "temp"),
            Var("i", INT, (), "temp")]


def limiter(out: str, prev: str, new, dt, M: int, i: str = "i") -> tuple:
    """``out = Limiter(stroke, rate)(prev, new, dt)`` (regctl.design.runtime.Limiter),
    element by element; ``new(i)`` gives the new command's expression.
    ``out`` may be ``prev``."""
    ix = getattr(n, i)
    p = getattr(n, prev)[ix]
    return (FOR(i, 0, M - 1,
                Assign(n.lim_new, new(ix)),
                # never NaN to an actuator
                Assign(n.lim_new, select(isfinite(n.lim_new), n.lim_new, p)),
                Assign(n.lim_step, clip(n.lim_new - p, -n.RATE[ix] * dt, n.RATE[ix] * dt)),
                Assign(getattr(n, out)[ix], clip(p + n.lim_step, -n.STROKE[ix], n.STROKE[ix]))),)


def schedule_temps() -> list[Var]:
    return [Var("sch_v", REAL, (), "temp"), Var("sch_cnt", INT, (), "temp"),
            Var("sch_i", INT, (), "temp"), Var("sch_f", REAL, (), "temp"),
            Var("s", INT, (), "temp")]


def schedule_point(speeds: np.ndarray, v) -> tuple:
    """Segment ``sch_i`` and fraction ``sch_f`` of
    regctl.design.runtime.interpolate_schedule at speed ``v`` (grid in ``SPEEDS``):
    clamped to the grid, then ``searchsorted(speeds, v) - 1`` clipped to the
    segments."""
    ns = len(speeds)
    if ns == 1:
        return ()
    return (Assign(n.sch_v, clip(v, n.SPEEDS[0], n.SPEEDS[ns - 1])),
            Assign(n.sch_cnt, 0),
            FOR("s", 0, ns - 1, IF(n.SPEEDS[n.s].lt(n.sch_v),
                                   Assign(n.sch_cnt, n.sch_cnt + 1))),
            # np.clip(searchsorted - 1, 0, ns - 2) on integers
            Assign(n.sch_i, n.sch_cnt - 1),
            IF(n.sch_i.lt(0), Assign(n.sch_i, 0)),
            IF(n.sch_i.gt(ns - 2), Assign(n.sch_i, ns - 2)),
            Assign(n.sch_f, (n.sch_v - n.SPEEDS[n.sch_i])
                   / (n.SPEEDS[n.sch_i + 1] - n.SPEEDS[n.sch_i])))


def scheduled(speeds: np.ndarray, table: str, col):
    """``interpolate_schedule(speeds, TABLE, v)[col]`` after :func:`schedule_point`."""
    T = getattr(n, table)
    if len(speeds) == 1:
        return T[0, col]
    return (1.0 - n.sch_f) * T[n.sch_i, col] + n.sch_f * T[n.sch_i + 1, col]


def nearest_temps() -> list[Var]:
    return [Var("near_best", REAL, (), "temp"), Var("near_d", REAL, (), "temp"),
            Var("s", INT, (), "temp")]


def nearest(target: str, speeds: np.ndarray, v) -> tuple:
    """``target = argmin |SPEEDS - v|`` (the first of equal distances; 0 for a NaN
    speed, as numpy's argmin)."""
    return (Assign(getattr(n, target), 0),
            Assign(n.near_best, fabs(n.SPEEDS[0] - v)),
            FOR("s", 1, len(speeds) - 1,
                Assign(n.near_d, fabs(n.SPEEDS[n.s] - v)),
                IF(n.near_d.lt(n.near_best),
                   (Assign(getattr(n, target), n.s), Assign(n.near_best, n.near_d)))))


def dedupe(vars_: list[Var]) -> list[Var]:
    """Variables by name, the first of equal declarations kept; conflicting
    declarations are a lowering bug."""
    out: dict[str, Var] = {}
    for v in vars_:
        if v.name in out:
            o = out[v.name]
            if (o.type, o.shape, o.kind) != (v.type, v.shape, v.kind):
                raise ValueError(f"{v.name} declared twice differently")
            continue
        out[v.name] = v
    return list(out.values())
