"""Hidden-effect data: what a press with one more effect than its model would log.

A user's plant (the model) is taken as given; the *truth* is the same plant
with one effect switched on at one unit with random physical parameters (or,
for ``"none"``, with its uncertain parameters mismatched by up to 2 %).  The
truth is simulated with an operating record a production run would have
(coloured infeed-tension fluctuation, register-control corrections of the
compensators), then measured as the sensors would: coloured load-cell noise,
register marks sampled once per repeat with white and coloured noise,
resolution and dropouts, and only the measured columns are written
(``t, v, T_*, e_*, dl_*, u_*``).  What was hidden is returned separately
(:attr:`SyntheticData.truth`) and written beside the CSV as
``<stem>.truth.json``, which the diagnosis never reads.

Everything is seeded: the same seed gives the same file.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .diagnose.candidates import inert_reason, slip_onset
from .diagnose.channels import slip_resolved
from .errors import OutputExistsError, RegctlError
from .fileio import atomic_write_many
from .model import crank_frequency
from .plant import EFFECT_IDS, Plant
from .scenarios import Scenario, coloured_noise
from .simulate import Simulator

#: Effects :func:`make_hidden_effect_data` can hide, plus ``"none"``.
HIDDEN_CHOICES = (*EFFECT_IDS, "none")

#: Effects acting on the registration of colour k (units 2..N only).
_COLOUR_EFFECTS = ("compensator_span_change", "differential_strain")


class SyntheticError(RegctlError, ValueError):
    """An effect cannot be hidden in this plant (e.g. it is already on)."""


@dataclass(frozen=True)
class Operation:
    """The operating record of the synthetic production run.

    Attributes
    ----------
    duration : float
        Record length [s].
    speed : float or None
        Constant line speed [m/s]; None: the plant's nominal speed.
    tension_rms : float
        Relative RMS of the coloured infeed-tension fluctuation.
    tension_corner : float
        Its corner frequency [Hz].
    compensator_step : float
        Register-control corrections: each compensator command jumps to a new
        value uniform in +-compensator_step [m] ...
    compensator_interval : float
        ... at exponentially distributed intervals of this mean [s].
    output_dt : float
        Sample period of the log [s].
    """

    duration: float = 480.0
    speed: float | None = None
    tension_rms: float = 0.01
    tension_corner: float = 0.2
    compensator_step: float = 1e-4
    compensator_interval: float = 10.0
    output_dt: float = 0.01

    def __post_init__(self) -> None:
        for key in ("duration", "compensator_interval", "output_dt", "tension_corner"):
            if not getattr(self, key) > 0:
                raise ValueError(f"Operation.{key} = {getattr(self, key)!r}: expected > 0")
        for key in ("tension_rms", "compensator_step"):
            if not getattr(self, key) >= 0:
                raise ValueError(f"Operation.{key} = {getattr(self, key)!r}: expected >= 0")


@dataclass(frozen=True)
class SensorNoise:
    """Measurement noise added to the simulated truth.

    Attributes
    ----------
    tension_rms : float or None
        Load-cell noise RMS [N] (None: the plant's ``sensor.tension_noise``),
        first-order coloured with corner ``tension_corner`` [Hz].
    mark_white : float or None
        White register-mark noise RMS [m] (None: ``sensor.mark_noise``).
    mark_coloured : float
        Coloured mark noise RMS [m] (AR(1) over successive marks, coefficient
        ``mark_correlation``): web flutter and sensor drift.
    speed_rms, position_rms : float
        White noise of the speed encoder [m/s] and compensator encoders [m].
    mark_dropout : float
        Fraction of register marks the sensor misses.
    """

    tension_rms: float | None = None
    tension_corner: float = 2.0
    mark_white: float | None = None
    mark_coloured: float = 3e-6
    mark_correlation: float = 0.7
    speed_rms: float = 1e-4
    position_rms: float = 1e-6
    mark_dropout: float = 0.0


@dataclass(frozen=True)
class HiddenEffect:
    """What the truth has that the model lacks.

    Attributes
    ----------
    effect : str
        Effect id or ``"none"``.
    unit : int or None
        Unit it acts at (None: press-wide).
    effect_params : dict
        New values of the ``[effects.<id>]`` parameters.
    unit_params : dict
        New values of parameters of ``unit`` (e.g. ``crank_phase``).
    scale : dict
        For ``shaft_compliance``: ``{"stiffness": s}`` multiplies every unit's
        shaft and gearbox stiffness; for ``none``: relative parameter changes.
    """

    effect: str
    unit: int | None
    effect_params: dict[str, float] = field(default_factory=dict)
    unit_params: dict[str, float] = field(default_factory=dict)
    scale: dict[str, float] = field(default_factory=dict)


@dataclass
class SyntheticData:
    """A hidden-effect record.

    Attributes
    ----------
    columns : dict[str, numpy.ndarray]
        The measured columns only (file schema, SI units, NaN between marks).
    truth : dict
        JSON-able description of what was hidden: effect, unit, parameters,
        line frequency [Hz] and amplitude where they apply, injected noise RMS
        and signal RMS per channel, seed.
    truth_plant : Plant
        The plant that produced the data.
    mark_noise : dict[str, numpy.ndarray]
        Per register channel ``e_k``, the noise added to each mark the file
        holds, in the file's order (the reference of a residual's noise floor).
    """

    columns: dict[str, np.ndarray]
    truth: dict[str, Any]
    truth_plant: Plant
    mark_noise: dict[str, np.ndarray] = field(default_factory=dict)

    def to_csv(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write the measured columns to ``path`` and the truth to
        ``<stem>.truth.json``, atomically (both or neither).  An existing file
        is refused (:class:`~regctl.errors.OutputExistsError`) unless
        ``overwrite``."""
        path = Path(path)
        side = path.with_suffix(".truth.json")
        for p in (path, side):
            if p.exists() and not overwrite:
                raise OutputExistsError(f"{p}: exists; refusing to overwrite it "
                                        "(choose another name or remove it)")
        cols = list(self.columns)
        data = np.column_stack([self.columns[c] for c in cols])

        def write_csv(f) -> None:
            w = csv.writer(f)
            w.writerow(cols)
            for row in data:
                w.writerow(["" if not math.isfinite(v) else f"{v:.10g}" for v in row])

        atomic_write_many({path: write_csv,
                           side: lambda f: f.write(json.dumps(self.truth, indent=2) + "\n")})
        return path


# --------------------------------------------------------------------------
# What to hide
# --------------------------------------------------------------------------
def units_where_off(plant: Plant, effect: str) -> list[int]:
    """Units at which ``effect`` could be switched on (it is off there)."""
    n = plant.n_units
    eff = plant.effect(effect)
    if effect == "shaft_compliance":
        return [] if eff.enabled else [0]
    first = 2 if effect in _COLOUR_EFFECTS else 1
    return [k for k in range(first, n + 1) if not eff.at(k)]


def sample_hidden_effect(plant: Plant, effect: str, rng: np.random.Generator, *,
                         unit: int | None = None, mismatch: float = 0.02,
                         slip_onset: Callable[[int], float] | None = None,
                         static_hold: float | None = None,
                         crank_ratio_error: float = 0.0) -> HiddenEffect:
    """Random physical parameters of ``effect`` at a random unit where it is off.

    Ranges (documented choices, chosen so that the effect is a discrepancy
    of signal-to-noise about 1 to 5 in its most affected channel at the
    default noise):

    * ``doctor_blade``: load_gradient U(5, 15) /m, blade_load x U(0.8, 1.2),
      crank phase U(0, 2 pi); with ``crank_ratio_error`` e the crank drive
      ratio is x (1 + U(-e, e)) (a plant file whose gearing is wrong: the
      truth's crank frequency is then not the model's);
    * ``cylinder_eccentricity``: runout U(12, 40) um, phase U(0, 2 pi);
    * ``web_slip``: a nip force too low for the tension transients of the
      record: the net normal force over the wrap load T (sin b_1 + sin b_2)
      is U(0.2, 0.5) times the force ``slip_onset(unit)`` at which the nip
      would start to slip in that record (default: U(20, 100) N), and at
      least ``static_hold``, the force that holds the web at rest (the
      simulator refuses a press whose nip slips before it runs).  Under
      exact material tracking a slip episode leaves no lasting register
      step (the cylinders' angles and the span's transit return), only the
      strain transient, so the range sits closer to slip than U(0.3, 0.7),
      which gave 3 of 10 press2 records above 2.2 x the noise;
    * ``shaft_compliance``: every shaft and gearbox stiffness x U(0.5, 1.2);
    * ``compensator_span_change``, ``differential_strain``: a colour k in
      2..N (``unit=0`` for every unit);
    * ``none``: every uncertain (non-kinematic) parameter x (1 + U(-m, m)).
    """
    if effect not in HIDDEN_CHOICES:
        raise SyntheticError(f"unknown effect {effect!r}; choose one of "
                             f"{', '.join(HIDDEN_CHOICES)}")
    if effect == "none":
        return HiddenEffect("none", None, scale={"mismatch": float(mismatch),
                                                 "seed": int(rng.integers(2**31))})
    why = inert_reason(plant, effect)
    if why is not None:
        raise SyntheticError(f"effect {effect} cannot be hidden in {plant.name} "
                             f"({plant.source}): {why}, so it would leave no trace in the data")
    free = units_where_off(plant, effect)
    if not free:
        raise SyntheticError(
            f"effect {effect} is already on at every unit of {plant.name}: hide it in a "
            "plant where it is off (set enabled = false, or drop units from its list)")
    if effect == "shaft_compliance":
        return HiddenEffect(effect, None, scale={"stiffness": float(rng.uniform(0.5, 1.2))})
    if unit is None:
        unit = int(rng.choice(free))
    elif unit == 0 and effect in _COLOUR_EFFECTS:
        return HiddenEffect(effect, 0)
    elif unit not in free:
        raise SyntheticError(f"effect {effect} cannot be hidden at unit {unit} of "
                             f"{plant.name}: it is already on there or the unit does not "
                             f"exist (free units: {free})")
    eff = plant.effect(effect)
    shared_free = not any(eff.at(k) for k in range(1, plant.n_units + 1))
    u = plant.unit(unit)
    if effect == "doctor_blade":
        ep = {}
        if shared_free:
            r = eff.params.crank_radius
            ep = {"load_gradient": float(min(rng.uniform(5.0, 15.0), 0.9 / r)),
                  "blade_load": float(eff.params.blade_load * rng.uniform(0.8, 1.2))}
        up = {"crank_phase": float(rng.uniform(0, 2 * math.pi))}
        if crank_ratio_error:
            up["crank_gear_ratio"] = float(u.crank_gear_ratio
                                           * (1 + rng.uniform(-crank_ratio_error,
                                                              crank_ratio_error)))
        return HiddenEffect(effect, unit, ep, up)
    if effect == "cylinder_eccentricity":
        ep = ({"runout": float(rng.uniform(12e-6, 40e-6)),
               "phase": float(rng.uniform(0, 2 * math.pi))} if shared_free else {})
        return HiddenEffect(effect, unit, ep)
    if effect == "web_slip":
        load = plant.line.infeed_tension * (math.sin(u.wrap_in) + math.sin(u.wrap_out))
        f_n = (rng.uniform(0.2, 0.5) * slip_onset(unit) if slip_onset is not None
               else rng.uniform(20, 100))
        f_n = max(f_n, static_hold or 0.0)  # the nip must at least hold at rest
        return HiddenEffect(effect, unit, {}, {"nip_force": float(load + f_n)})
    return HiddenEffect(effect, unit)


#: Parameters treated as uncertain for the ``none`` mismatch (kinematics --
#: radii, gear ratios, span repeats, compensator places -- are known from the
#: drawings and are not perturbed).
_UNCERTAIN_UNIT = ("station_inertia", "station_damping", "shaft_stiffness",
                   "gearbox_stiffness", "cylinder_inertia", "cylinder_damping",
                   "impression_inertia", "impression_damping", "compensator_bandwidth")
_UNCERTAIN_DOCTOR = ("mass", "crank_inertia", "crank_gearbox_stiffness", "slide_damping",
                     "blade_load", "blade_friction", "blade_viscous", "load_gradient")


def apply_hidden_effect(plant: Plant, hidden: HiddenEffect) -> Plant:
    """The truth: ``plant`` with ``hidden`` switched on (or mismatched)."""
    if hidden.effect == "none":
        m = hidden.scale.get("mismatch", 0.02)
        rng = np.random.default_rng(int(hidden.scale.get("seed", 0)))

        def f() -> float:
            return float(1 + rng.uniform(-m, m))

        web = replace(plant.web, modulus=plant.web.modulus * f())
        motor = replace(plant.motor, inertia=plant.motor.inertia * f(),
                        damping=plant.motor.damping * f())
        pull = replace(plant.pull_rolls,
                       drive_time_constant=plant.pull_rolls.drive_time_constant * f(),
                       tension_bandwidth=plant.pull_rolls.tension_bandwidth * f())
        units = tuple(replace(u, **{k: getattr(u, k) * f() for k in _UNCERTAIN_UNIT})
                      for u in plant.units)
        out = replace(plant, web=web, motor=motor, pull_rolls=pull, units=units)
        db = out.effect("doctor_blade").params
        return out.with_effect("doctor_blade", **{k: getattr(db, k) * f()
                                                  for k in _UNCERTAIN_DOCTOR})
    if hidden.effect == "shaft_compliance":
        s = hidden.scale["stiffness"]
        units = tuple(replace(u, shaft_stiffness=u.shaft_stiffness * s,
                              gearbox_stiffness=u.gearbox_stiffness * s) for u in plant.units)
        return replace(plant, units=units).with_effect("shaft_compliance", enabled=True)
    eff = plant.effect(hidden.effect)
    on = {k for k in range(1, plant.n_units + 1) if eff.at(k)}
    if hidden.unit == 0:
        new_units = set(range(2, plant.n_units + 1))
    else:
        new_units = {hidden.unit}
    out = plant.with_effect(hidden.effect, enabled=True, units=tuple(sorted(on | new_units)),
                            **hidden.effect_params)
    if hidden.unit_params:
        units = list(out.units)
        units[hidden.unit - 1] = replace(units[hidden.unit - 1], **hidden.unit_params)
        out = replace(out, units=tuple(units))
    return out


# --------------------------------------------------------------------------
# The record
# --------------------------------------------------------------------------
def compensator_commands(plant: Plant, op: Operation, rng: np.random.Generator):
    """Piecewise-constant register-control corrections u_2..u_N(t) [m]."""
    n = plant.n_units
    steps = []
    for _ in range(2, n + 1):
        times, t = [0.0], 0.0
        while t < op.duration:
            t += float(rng.exponential(op.compensator_interval))
            times.append(t)
        values = rng.uniform(-op.compensator_step, op.compensator_step, len(times))
        values[0] = 0.0
        steps.append((np.array(times), values))

    def commands(tm: np.ndarray) -> np.ndarray:
        out = np.empty((n - 1, len(tm)))
        for i, (times, values) in enumerate(steps):
            out[i] = values[np.searchsorted(times, tm, side="right") - 1]
        return out

    return commands


def _quiet_sensor(plant: Plant) -> Plant:
    return replace(plant, sensor=replace(plant.sensor, mark_noise=0.0, mark_resolution=0.0))


def simulate_operation(plant: Plant, op: Operation, seed: int):
    """Simulate ``plant`` over the operating record of ``seed`` (noise-free sensors)."""
    rng = np.random.default_rng([seed, 1])
    speed = plant.line.nominal_speed if op.speed is None else op.speed
    sc = Scenario("synthetic", "hidden-effect record", op.duration,
                  speed=speed / plant.line.max_speed, tension_noise_rms=op.tension_rms,
                  tension_noise_corner=op.tension_corner)
    cmd = compensator_commands(plant, op, rng)
    # a plant whose nips can slip is integrated at a step that resolves the
    # stick-slip events (regctl.diagnose.channels.slip_resolved)
    sim = Simulator(_quiet_sensor(slip_resolved(plant)))
    return sim.run(sc, duration=op.duration, seed=seed, commands=cmd, output_dt=op.output_dt)


def make_hidden_effect_data(plant: Plant, effect: str, *, seed: int, unit: int | None = None,
                            hidden: HiddenEffect | None = None,
                            operation: Operation | None = None,
                            noise: SensorNoise | None = None, mismatch: float = 0.02,
                            crank_ratio_error: float = 0.0,
                            signal_rms: bool = True) -> SyntheticData:
    """Simulate ``plant`` plus a hidden effect and measure it as the sensors would.

    Parameters
    ----------
    plant : Plant
        The user's model, in which ``effect`` is off where it will be hidden.
    effect : str
        One of :data:`HIDDEN_CHOICES`.
    seed : int
        Seeds the effect's parameters, the operating record and the noise.
    unit : int, optional
        Where to hide it (default: random among the units where it is off;
        0 for every colour of ``compensator_span_change``/``differential_strain``).
    hidden : HiddenEffect, optional
        Exactly what to hide (overrides ``effect``, ``unit`` and the sampling).
    operation : Operation, optional
        Operating record (default :class:`Operation`).
    noise : SensorNoise, optional
        Measurement noise (default :class:`SensorNoise`).
    mismatch : float
        Relative parameter mismatch for ``effect = "none"``.
    crank_ratio_error : float
        Relative error of the plant's doctor-blade drive ratio in the truth
        (``doctor_blade`` only).
    signal_rms : bool
        Also simulate the plant without the effect (same record) and report
        the RMS of the difference per channel (signal-to-noise).

    Returns
    -------
    SyntheticData
    """
    op = operation or Operation()
    nz = noise or SensorNoise()
    rng = np.random.default_rng([seed, 0])
    base = None
    if signal_rms or (hidden is None and effect == "web_slip"):
        base = simulate_operation(plant, op, seed)
    if hidden is None:
        def onset(k: int) -> float:
            return slip_onset(plant, base.history, k, min(30.0, 0.2 * op.duration),
                              op.duration)
        static = None
        if base is not None and effect == "web_slip":
            t0 = float(base.history.t[0])
            static = 1.3 * max(slip_onset(plant, base.history, k, t0, t0 + 0.05)
                               for k in range(1, plant.n_units + 1))
        hidden = sample_hidden_effect(plant, effect, rng, unit=unit, mismatch=mismatch,
                                      slip_onset=onset if base is not None else None,
                                      static_hold=static, crank_ratio_error=crank_ratio_error)
    truth_plant = apply_hidden_effect(plant, hidden)
    res = simulate_operation(truth_plant, op, seed)
    n = plant.n_units
    sig = res.signals
    t = res.t
    nrng = np.random.default_rng([seed, 2])
    sT = plant.sensor.tension_noise if nz.tension_rms is None else nz.tension_rms
    mw = plant.sensor.mark_noise if nz.mark_white is None else nz.mark_white
    cols: dict[str, np.ndarray] = {"t": t.copy()}
    cols["v"] = sig["v"] + nz.speed_rms * nrng.standard_normal(len(t))
    noise_rms: dict[str, float] = {}
    mark_noise: dict[str, np.ndarray] = {}
    for j in range(n + 1):
        e = coloured_noise(t, sT, nz.tension_corner, nrng) if sT > 0 else np.zeros(len(t))
        cols[f"T_{j}"] = sig[f"T_{j}"] + e
        noise_rms[f"T_{j}"] = float(np.sqrt(np.mean(e**2)))
    dt = op.output_dt
    res_m = plant.sensor.mark_resolution
    for k in range(2, n + 1):
        tk, ek = res.marks[k]
        m = len(tk)
        white = mw * nrng.standard_normal(m)
        rho = nz.mark_correlation
        col = np.zeros(m)
        if nz.mark_coloured > 0 and m:
            xi = nrng.standard_normal(m)
            col[0] = xi[0]
            for i in range(1, m):
                col[i] = rho * col[i - 1] + math.sqrt(1 - rho * rho) * xi[i]
            col *= nz.mark_coloured
        meas = ek + white + col
        if res_m > 0:
            meas = np.round(meas / res_m) * res_m
        keep = nrng.random(m) >= nz.mark_dropout
        out = np.full(len(t), np.nan)
        rows = np.clip(np.ceil(tk[keep] / dt - 1e-9).astype(int), 0, len(t) - 1)
        out[rows] = meas[keep]
        cols[f"e_{k}"] = out
        # (two kept marks on one output row: the later one is what the file holds)
        kept_noise = (meas - ek)[keep]
        last = np.r_[rows[1:] != rows[:-1], True] if len(rows) else np.zeros(0, bool)
        mark_noise[f"e_{k}"] = kept_noise[last]
        noise_rms[f"e_{k}"] = float(np.sqrt(np.mean((meas - ek) ** 2))) if m else 0.0
    for k in range(2, n + 1):
        cols[f"dl_{k}"] = sig[f"dl_{k}"] + nz.position_rms * nrng.standard_normal(len(t))
    for k in range(2, n + 1):
        cols[f"u_{k}"] = sig[f"u_{k}"].copy()
    truth = _describe(plant, truth_plant, hidden, op, seed, noise_rms)
    if signal_rms:
        burn = t >= 30.0
        srms = {}
        for j in range(1, n + 1):
            d = sig[f"T_{j}"] - base.signals[f"T_{j}"]
            srms[f"T_{j}"] = float(np.std(d[burn]))
        for k in range(2, n + 1):  # at the register marks, as the sensor sees it
            tk, ek = res.marks[k]
            tb, eb = base.marks[k]
            j = np.clip(np.searchsorted(tb, tk), 0, max(len(tb) - 1, 0))
            ok = (tk >= 30.0) & (np.abs(tb[j] - tk) < 0.5) if len(tb) else tk < 0
            srms[f"e_{k}"] = float(np.std(ek[ok] - eb[j[ok]])) if ok.sum() > 1 else 0.0
        truth["signal_rms"] = srms
        truth["snr"] = max(srms[c] / max(noise_rms[c], 1e-30) for c in srms)
    return SyntheticData(columns=cols, truth=truth, truth_plant=truth_plant,
                         mark_noise=mark_noise)


def _describe(plant: Plant, truth_plant: Plant, hidden: HiddenEffect, op: Operation,
              seed: int, noise_rms: dict[str, float]) -> dict[str, Any]:
    speed = plant.line.nominal_speed if op.speed is None else op.speed
    d: dict[str, Any] = {
        "effect": hidden.effect,
        "unit": None if hidden.unit in (None, 0) else int(hidden.unit),
        "effect_params": hidden.effect_params,
        "unit_params": hidden.unit_params,
        "scale": hidden.scale,
        "seed": seed,
        "speed": speed,
        "duration": op.duration,
        "noise_rms": noise_rms,
        "frequency": None,
        "amplitude": None,
    }
    k = hidden.unit
    if hidden.effect == "doctor_blade":
        db = truth_plant.effect("doctor_blade").params
        d["frequency"] = crank_frequency(truth_plant, k, speed)
        d["amplitude"] = db.blade_load * db.load_gradient * db.crank_radius
        d["amplitude_name"] = "blade-load variation over the traverse F_D kappa r [N]"
    elif hidden.effect == "cylinder_eccentricity":
        d["frequency"] = speed / truth_plant.unit(k).circumference
        d["amplitude"] = truth_plant.effect("cylinder_eccentricity").params.runout
        d["amplitude_name"] = "runout [m]"
    elif hidden.effect == "shaft_compliance":
        d["amplitude"] = 1.0 / hidden.scale["stiffness"]
        d["amplitude_name"] = "compliance relative to the plant file's stiffnesses"
    elif hidden.effect == "web_slip":
        u = truth_plant.unit(k)
        d["amplitude"] = u.nip_force - plant.line.infeed_tension * (
            math.sin(u.wrap_in) + math.sin(u.wrap_out))
        d["amplitude_name"] = "net nip normal force at the set-point tension [N]"
    elif hidden.effect in _COLOUR_EFFECTS:
        d["amplitude"] = 1.0
        d["amplitude_name"] = "signature gain (1 = the model's own effect)"
    return d
