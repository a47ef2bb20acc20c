"""The four strategies, registered with :mod:`regctl.design.engine`."""

from __future__ import annotations

import numpy as np

from ..controller import Observation
from ..plant import Plant
from .engine import register
from .pid import PIDGains
from .pidsmith import (
    design_pid_unit,
    design_smith_unit,
    discrete_grid,
    siso_response,
    smith_delay_samples,
    smith_free_response,
    smith_loop,
)
from .runtime import Limiter, ScheduledPID, interpolate_schedule
from .spec import DesignSpec


def _limits(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    N = plant.n_units
    stroke = np.array([plant.unit(k - 1).compensator_stroke for k in range(2, N + 1)])
    rate = np.array([plant.unit(k - 1).compensator_rate for k in range(2, N + 1)])
    return stroke, rate


def _units_note() -> dict:
    return {"kp": "m of compensator command per m of registration error",
            "ki": "m per (m s)", "kd": "m s per m",
            "sign": "u = -C(z) e: gains are negative because a longer span lowers e"}


# ---------------------------------------------------------------------- PID
def design_pid(spec: DesignSpec, plant: Plant, lps) -> dict:
    schedule = []
    for v, lp in lps.items():
        loops, checks = {}, {}
        blade_hz = blade_lines(plant, v)
        tuned = {}
        for k in range(2, plant.n_units + 1):
            g, m, c = design_pid_unit(lp.siso(k), spec, blade_hz)
            tuned[k] = g
            loops[str(k)] = {"kp": g.kp, "ki": g.ki, "kd": g.kd, "margins": m}
            checks[str(k)] = c
        entry = {"speed": v, "sample_time_s": lp.dt, "loops": loops, "checks": checks}
        _disturbance_tuning(entry, lp, plant, spec, tuned, blade_hz)
        _couple(entry, lp, spec, tuned, blade_hz)
        schedule.append(entry)
    return {"gain_units": _units_note(), "schedule": schedule,
            "coupling_note": COUPLING_NOTE}


def _disturbance_tuning(entry: dict, lp, plant: Plant, spec: DesignSpec, tuned: dict,
                        blade_hz) -> None:
    """With ``objective = "variance"`` or ``"peak"``, replace the MIGO gains
    ``tuned`` (in place) by those of least predicted register error under the
    press's disturbance model (:mod:`regctl.design.variance`), with their
    margins, and record the prediction in ``entry``."""
    kind = str(spec.options.get("objective", "migo"))
    if kind == "migo":
        return
    from .variance import tune_for_disturbance

    gains, record = tune_for_disturbance(lp, plant, spec, dict(tuned), kind)
    for k, g in gains.items():
        tuned[k] = g
        _deliver(entry, lp.siso(k), k, g, spec, blade_hz)
    entry["disturbance_tuning"] = record


#: what the gains file says about the coupled check (regctl.design.decentral)
COUPLING_NOTE = ("loops tuned one by one on u_k -> e_k, then checked together on the coupled "
                 "plant (every compensator to every register): margins.coupled_ms is the "
                 "peak of the largest singular value of S = (I + G C)^-1; with more than one "
                 "loop every loop's gains at a speed are scaled by margins.coupling_detune "
                 "(<= 1), the largest factor for which the coupled loop is stable with "
                 "coupled_ms <= ms_max; the per-loop margins are those of the delivered gains")


#: Coupling detune below which the delivered per-unit loops are said to do little
#: (press8: 0.11-0.12, press8_cooled: 0.14-0.19, press8_els: 3.4e-4 on the
#: default pid grid).
WEAK_DETUNE = 0.01


def coupling_warning(doc: dict) -> str | None:
    """A plain warning when the coupled check of a per-unit design (pid,
    smith) scaled its loops far down (``margins.coupling_detune`` below
    :data:`WEAK_DETUNE` at some speed), or None.

    The delivered gains then meet every target only by barely acting: on an
    electronic line shaft with the phase actuator, for instance, turning
    cylinder k moves colour k by -dl and colour k+1 by +dl for good (colour
    k+1's register is read against colour k), a coupling the loop-at-a-time
    tuning does not see.
    """
    margins = [(e["margins"], float(e["speed"])) for e in doc.get("schedule", ())
               if isinstance(e.get("margins"), dict)]
    rows = [(float(m["coupling_detune"]), v) for m, v in margins if "coupling_detune" in m]
    ms_max = (doc.get("robustness_targets") or {}).get("ms_max")
    loose = [(float(m["coupled_ms"]), v, float(m.get("coupled_ms_frequency_hz", float("nan"))))
             for m, v in margins if "coupled_ms" in m and "coupling_detune" not in m]
    if loose and ms_max is not None and max(loose)[0] > float(ms_max):
        ms, v, f = max(loose)
        return (f"the loops, designed one at a time and not detuned, have a multivariable "
                f"Ms of {ms:.3g} together on the coupled plant at {v:g} m/s (at {f:.3g} Hz), "
                f"above the one-loop target {float(ms_max):g}: the colours amplify each "
                "other's disturbances there; compare the closed-loop runs with open loop, "
                "or use a coupled design (lqr, mpc)")
    if not rows:
        return None
    alpha, v = min(rows)
    if not alpha < WEAK_DETUNE:
        return None
    return (f"the coupled check scaled every loop's gains by {alpha:.2g} at {v:g} m/s (below "
            f"{WEAK_DETUNE:g}): the loops tuned one at a time destabilise each other through "
            "the coupling between colours, and the delivered loops meet the targets by "
            "barely acting; compare the closed-loop runs with open loop, or use a coupled "
            "design (lqr, mpc)")


def _couple(entry: dict, lp, spec: DesignSpec, tuned: dict, blade_hz) -> None:
    """Check the loops of one speed together on the coupled plant and, with
    more than one loop (and the spec's ``coupled_detune``, default true),
    scale them to meet the spec's Ms there (:mod:`regctl.design.decentral`)."""
    from .decentral import coupled_check, detune_for_coupling

    ks = sorted(tuned)
    gains = [tuned[k] for k in ks]
    ms_max = spec.robustness.ms_max
    if len(ks) > 1 and bool(spec.options.get("coupled_detune", True)):
        alpha, gains, before, after = detune_for_coupling(lp, gains, ms_max)
    else:
        alpha, before = 1.0, coupled_check(lp, gains)
        after = before
    if alpha < 1.0:
        for k, g in zip(ks, gains, strict=True):
            _deliver(entry, lp.siso(k), k, g, spec, blade_hz)
    entry["margins"] = {"coupled_ms": after.ms, "coupled_ms_frequency_hz": after.frequency_hz,
                        "coupled_spectral_radius": after.spectral_radius,
                        "coupling_detune": alpha, "coupled_ms_tuned": before.ms}
    if len(ks) > 1:  # (one loop: the coupled check is the loop's own Ms check)
        entry["checks"]["coupled"] = {
            "coupled_ms": [bool(after.stable and after.ms <= ms_max), float(after.ms), ms_max]}


def _deliver(entry: dict, ss, k: int, g: PIDGains, spec: DesignSpec, blade_hz) -> None:
    """Put loop ``k``'s delivered gains in ``entry`` with their margins and
    checks recomputed for them."""
    from ..robustness import loop_margins
    from .pidsmith import loop_response

    rob = spec.robustness
    w = discrete_grid(ss.dt)
    mm = loop_margins(loop_response(ss, g, w), w)
    loop = entry["loops"][str(k)]
    loop.update(kp=g.kp, ki=g.ki, kd=g.kd, margins=mm.to_dict())
    per = entry["checks"][str(k)]
    per.update({name: [bool(a), float(b), float(c)] for name, (a, b, c) in mm.meets(
        ms_max=rob.ms_max, pm_min=rob.pm_min, gm_min=rob.gm_min, dm_min=rob.dm_min).items()})
    lines = _blade_check(ss, spec, blade_hz, g)
    if lines is not None and "blade_sensitivity" in per:
        per["blade_sensitivity"] = lines


def _blade_check(ss, spec: DesignSpec, blade_hz, g) -> list | None:
    """[met, max |S| at the blade lines, bound] of the delivered gains (None
    without a bound)."""
    from .pidsmith import _lines, siso_response

    lines = _lines(ss, spec, blade_hz)
    if lines is None:
        return None
    w_l, s_max = lines
    S = 1.0 / np.abs(1.0 + g.response(w_l) * siso_response(ss, w_l))
    return [bool(S.max() <= s_max), float(S.max()), float(s_max)]


def blade_lines(plant: Plant, speed: float) -> tuple[float, ...]:
    """The doctor blades' crank fundamentals at ``speed`` [Hz], one per
    distinct crank (none when the blades are off)."""
    from ..model import crank_frequency

    eff = plant.effect("doctor_blade")
    if not eff.enabled:
        return ()
    return tuple(sorted({round(crank_frequency(plant, k, speed), 12) for k in eff.units}))


def pid_controller(doc: dict, plant: Plant) -> ScheduledPID:
    sch = doc["schedule"]
    speeds = [e["speed"] for e in sch]
    ks = [str(k) for k in range(2, plant.n_units + 1)]
    kp = [[e["loops"][k]["kp"] for k in ks] for e in sch]
    ki = [[e["loops"][k]["ki"] for k in ks] for e in sch]
    kd = [[e["loops"][k]["kd"] for k in ks] for e in sch]
    stroke, rate = _limits(plant)
    return ScheduledPID(speeds, kp, ki, kd, stroke, rate)


# -------------------------------------------------------------------- Smith
def design_smith(spec: DesignSpec, plant: Plant, lps) -> dict:
    mismatch = float(spec.options.get("delay_mismatch", 0.1))
    schedule = []
    speeds = list(lps)
    for i, (v, lp) in enumerate(lps.items()):
        loops, checks = {}, {}
        blade_hz = blade_lines(plant, v)
        tuned, parts = {}, {}
        for k in range(2, plant.n_units + 1):
            ss = lp.siso(k)
            d = smith_delay_samples(lp, k)
            g, m, c, p0 = design_smith_unit(ss, d, spec, blade_hz)
            tuned[k], parts[k] = g, (ss, p0, d)
            loops[str(k)] = {
                "kp": g.kp, "ki": g.ki, "kd": 0.0, "delay_samples": d,
                "delay_s": d * lp.dt, "margins": m,
                "internal_model": {"A": np.asarray(ss.A), "B": np.asarray(ss.B),
                                   "C": np.asarray(ss.C), "C0": np.asarray(p0.C)},
            }
            checks[str(k)] = c
        entry = {"speed": v, "sample_time_s": lp.dt, "loops": loops, "checks": checks}
        if all(d == 0 for _, _, d in parts.values()):
            # nothing to predict: every loop is its PI, tuned and checked together as
            # the PID's
            _disturbance_tuning(entry, lp, plant, spec, tuned, blade_hz)
            _couple(entry, lp, spec, tuned, blade_hz)
        else:
            entry["margins"] = {"coupling_detune": 1.0}  # (not checked together)
        for k, (ss, p0, d) in parts.items():
            lk = loops[str(k)]
            g = PIDGains(kp=lk["kp"], ki=lk["ki"], kd=0.0, dt=ss.dt)
            lk["speed_mismatch"] = _smith_mismatch(lps, speeds, i, k, g, ss, p0, d, mismatch,
                                                   plant)
        schedule.append(entry)
    return {"gain_units": _units_note(), "schedule": schedule,
            "smith_predictor": SMITH_FORM, "coupling_note": COUPLING_NOTE + (
                "; Smith loops with a delay to predict are not checked together"),
            "smith_note": "the internal model (A, B, C) is the plant's u_k -> e_k channel and "
                          "P0 = (A, B, C0) its response advanced by delay_samples d; the "
                          "primary PI acts on e + P0 u - z^-d P0 u and is tuned on the "
                          "delay-free model P + (1 - z^-d) P0"}


#: the predictor's form in the gains file; files without it predate the
#: correction (e + (P0 - P) u, whose static gain left a lasting register error)
SMITH_FORM = "e + (1 - z^-d) P0 u"


def _smith_mismatch(lps, speeds, i, k, g, ss, p0, d, mismatch, plant) -> dict:
    """Robustness when the line-speed estimate is off by +-mismatch: the true
    plant is the linearisation at v (1 -+ mismatch) while the controller's
    model is the one at v."""
    from ..linearize import per_repeat_plant
    from ..robustness import loop_margins

    v = speeds[i]
    out = {}
    w = discrete_grid(ss.dt)
    P_model = siso_response(ss, w)
    P_free = smith_free_response(P_model, siso_response(p0, w), w, d, ss.dt)
    for sgn, label in ((-1, "speed_low"), (1, "speed_high")):
        vt = float(np.clip(v * (1 + sgn * mismatch), plant.line.min_speed,
                           plant.line.max_speed))
        true = per_repeat_plant(plant, vt).siso(k)
        # the true plant sampled on the model's repeat grid: same circumference,
        # so its per-repeat response applies directly
        L = smith_loop(g.response(w), siso_response(true, w), P_model, P_free)
        m = loop_margins(L, w)
        out[label] = {"true_speed": vt, "ms": m.ms, "phase_margin": m.phase_margin,
                      "gain_margin": m.gain_margin, "disk_margin": m.disk_margin}
    return out


class SmithPredictor:
    """Per-unit Smith predictors with a velocity-form PI primary controller.

    At every mark of colour k the internal model advances one sample with the
    command applied, and the PI acts on  e + y0 - y0(d marks ago), y0 = C0 x
    the delay-free model's output: the measured error with the lasting
    effect of the commands still on the web predicted.
    """

    sample_time = 0.05

    def __init__(self, doc: dict, plant: Plant):
        if doc.get("smith_predictor") != SMITH_FORM:
            from .engine import GainsFileError

            raise GainsFileError(
                "gains file: a Smith predictor designed before its correction (it acted on "
                "e + (P0 - P) u, whose static gain left a lasting register error of up to "
                "1.5 times the disturbance); re-design it with `regctl design`")
        sch = doc["schedule"]
        self.speeds = np.array([e["speed"] for e in sch])
        self.ks = list(range(2, plant.n_units + 1))
        self.kp = np.array([[e["loops"][str(k)]["kp"] for k in self.ks] for e in sch])
        self.ki = np.array([[e["loops"][str(k)]["ki"] for k in self.ks] for e in sch])
        self.models = [[{n: np.asarray(e["loops"][str(k)]["internal_model"][n], float)
                         for n in ("A", "B", "C0")} for k in self.ks] for e in sch]
        self.d = [[int(e["loops"][str(k)]["delay_samples"]) for k in self.ks] for e in sch]
        stroke, rate = _limits(plant)
        self.limit = Limiter(stroke, rate)
        self.n = plant.n_units

    def reset(self, n_units: int, speed: float) -> None:
        m = n_units - 1
        self.u = np.zeros(m)
        self.target = np.zeros(m)
        nx = [self.models[0][i]["A"].shape[0] for i in range(m)]
        self.x = [np.zeros(n) for n in nx]
        # y0 at the last marks of each colour, newest last (zero: a settled model)
        self.y0 = [[0.0] * max(max(dj[i] for dj in self.d), 1) for i in range(m)]
        self.c1 = np.full(m, np.nan)
        self.t_last = np.full(m, np.nan)
        self.t_call = None

    def step(self, obs: Observation) -> np.ndarray:
        j = int(np.argmin(np.abs(self.speeds - obs.line_speed)))
        kp = interpolate_schedule(self.speeds, self.kp, obs.line_speed)
        ki = interpolate_schedule(self.speeds, self.ki, obs.line_speed)
        for unit, tm, e in zip(obs.mark_unit, obs.mark_time, obs.mark_error, strict=True):
            i = int(unit) - 2
            if not np.isfinite(e):
                continue
            M = self.models[j][i]
            x = self.x[i]
            y0 = float(M["C0"][0] @ x)
            d = self.d[j][i]
            hist = self.y0[i]
            c = e + y0 - (hist[-d] if d else y0)  # Smith-corrected error
            hist.append(y0)
            del hist[0]
            if np.isfinite(self.c1[i]):
                T = max(tm - self.t_last[i], 1e-6)
                du = -(kp[i] * (c - self.c1[i]) + ki[i] * T * c)
                self.target[i] = float(np.clip(self.target[i] + du, -self.limit.stroke[i],
                                               self.limit.stroke[i]))
            self.c1[i], self.t_last[i] = c, tm
            # advance the internal models with the command now applied
            self.x[i] = M["A"] @ x + M["B"][:, 0] * self.target[i]
        dt = self.sample_time if self.t_call is None else max(obs.t - self.t_call, 1e-9)
        self.t_call = obs.t
        self.u = self.limit(self.u, self.target, dt)
        return self.u.copy()


def smith_controller(doc: dict, plant: Plant) -> SmithPredictor:
    return SmithPredictor(doc, plant)


register("pid", design_pid, pid_controller)
register("smith", design_smith, smith_controller)

__all__ = ["PIDGains", "SmithPredictor"]


# ------------------------------------------------- coupled designs (LQG, MPC)
def _plan_doc(o: dict) -> dict:
    """The gains file's ``ramp_plan`` entry (None: no plan)."""
    if not o.get("ramp_plan", False):
        return {"ramp_plan": None}
    from .ramp_plan import RampPlanOptions

    plan = RampPlanOptions(travel_weight=float(o["ramp_plan_travel"]),
                           latency=float(o["ramp_plan_latency"]),
                           points=int(o["ramp_plan_points"]))
    return {"ramp_plan": plan.to_dict(),
            "ramp_plan_note": "on each ramp the drive announces, the compensator commands "
                              "over it are planned on the plant's linearisation along it and "
                              "added to the feedback's (regctl.design.ramp_plan); the "
                              "feedback sees the marks and load cells less the plan's "
                              "prediction"}


def _with_plan(doc: dict, plant: Plant, ctrl):
    """The feedback controller, with the ramp plan if the design has one."""
    opts = doc.get("ramp_plan")
    if opts is None:
        return ctrl
    from .engine import GainsFileError
    from .ramp_plan import PlannedRampController, RampPlanner, RampPlanOptions

    try:
        options = RampPlanOptions.from_dict(opts)
    except ValueError as err:
        raise GainsFileError(f"gains file: {err}") from err
    return PlannedRampController(ctrl, RampPlanner(plant, options))


# ---------------------------------------------------------------------- LQG
def design_lqr(spec: DesignSpec, plant: Plant, lps) -> dict:
    from .coupled import design_entry
    from .mimo_margins import lqg_margins

    schedule = []
    for _v, lp in lps.items():
        d, entry = design_entry(lp, plant, spec.options)
        m, checks = lqg_margins(d, lp, plant, spec)
        entry["margins"] = m
        entry["checks"] = checks
        schedule.append(entry)
    return {"schedule": schedule, **_plan_doc(spec.options),
            "matrix_note": "augmented state xa = [plant x, command u, error integral q, "
                           "disturbance states]; du = -K xa each repeat; the command ramps "
                           "from u to u + du over the repeat (command_hold 'ramp') or "
                           "u + du is held ('step'); Kalman update with "
                           "[marks e (m), load-cell tension deviations (N)] using P_kf",
            "gain_units": {"K": "m of command increment per unit of each state",
                           "e": "m", "T": "N", "u": "m"}}


def lqr_controller(doc: dict, plant: Plant):
    from .coupled import CoupledController

    return _with_plan(doc, plant, CoupledController(doc, plant))


def _coupled_loops(doc, index, lp, w):
    from .mimo_margins import coupled_loops

    return coupled_loops(doc, index, lp, w)


register("lqr", design_lqr, lqr_controller, _coupled_loops)


# ---------------------------------------------------------------------- MPC
def design_mpc(spec: DesignSpec, plant: Plant, lps) -> dict:
    from .coupled import design_entry
    from .mimo_margins import lqg_margins

    o = spec.options
    schedule = []
    for _v, lp in lps.items():
        d, entry = design_entry(lp, plant, o)
        horizon = int(o.get("horizon", 0))
        if horizon <= 0:
            # two span transits (10 repeats on press8): a move's effect on its
            # own register (after tau2) and on the next colour's (after tau1)
            # is inside the plan; the terminal cost (the LQG's cost to go)
            # covers what follows
            worst = max(lp.delay(k).tau1_samples for k in range(2, plant.n_units + 1))
            horizon = 2 * int(np.ceil(worst - 1e-9))
        entry["horizon"] = max(horizon, 1)
        # margins of the unconstrained MPC = those of the LQG with the same
        # weights and model: with the LQG's cost to go as terminal cost, the
        # MPC's first move is the LQG's wherever no constraint is active
        m, checks = lqg_margins(d, lp, plant, spec)
        entry["margins"] = m
        entry["checks"] = checks
        schedule.append(entry)
    return {"schedule": schedule, **_plan_doc(o),
            "mpc": {"q_error": o["q_error"], "q_integral": o["q_integral"],
                    "r_input": o["r_input"], "r_rate": o["r_rate"],
                    "soft_penalty": o["soft_penalty"], "e_max_m": o["e_max"]},
            "fallback": "on a failed or non-finite OSQP solve the command follows the second "
                        "move of the last good plan (or is held), within stroke and rate "
                        "limits; counted in 'fallbacks'",
            "gain_units": {"e": "m", "T": "N", "u": "m"}}


def mpc_controller(doc: dict, plant: Plant):
    from .mpc_runtime import MPCController

    return _with_plan(doc, plant, MPCController(doc, plant))


register("mpc", design_mpc, mpc_controller, _coupled_loops)


# ------------------------------------------------------- PI + resonant terms
def _register_resonant() -> None:
    from .resonant import design_pid_resonant, resonant_controller, resonant_loops

    register("pid_resonant", design_pid_resonant, resonant_controller, resonant_loops)


_register_resonant()
