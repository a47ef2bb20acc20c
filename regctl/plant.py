"""Press definitions: load, validate and hold the parameters of a press.

A press is described by a TOML file (``plants/*.toml``).  Loading checks every
field: unknown keys, missing keys, wrong types and non-physical values raise
:class:`~regctl.errors.PlantFileError` naming the file, the key, the value
found and what was expected.  The result is a frozen :class:`Plant`.

All values are SI (m, s, N, kg, rad).  Numbering follows the issues: print
units 1..N in the direction of web travel; span k runs from print cylinder k
to k+1, span 0 is the infeed (pull roll 3 to cylinder 1) and span N the exit
(cylinder N to pull roll 4).  The compensator correcting colour k sits in
span k-1.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from .errors import PlantFileError

#: Effect identifiers, in the order the model knows them.
EFFECT_IDS = (
    "doctor_blade",
    "web_slip",
    "shaft_compliance",
    "compensator_span_change",
    "differential_strain",
    "cylinder_eccentricity",
)

DEFAULT_PLANT = "press8"


# --------------------------------------------------------------------------
# A small validating reader: every access names file and key in its errors.
# --------------------------------------------------------------------------
class _Table:
    def __init__(self, data: Any, file: str, where: str):
        if not isinstance(data, dict):
            raise PlantFileError(
                f"{file}: [{where}] must be a table, found {type(data).__name__} {data!r}"
            )
        self.data = data
        self.file = file
        self.where = where
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, value: Any, expected: str) -> PlantFileError:
        return PlantFileError(
            f"{self.file}: key '{self._key(key)}' = {value!r}: expected {expected}"
        )

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise PlantFileError(
                    f"{self.file}: missing key '{self._key(key)}' in [{self.where or 'top level'}]"
                )
            return default
        return self.data[key]

    def float(
        self,
        key: str,
        unit: str,
        *,
        default: Any = ...,
        positive: bool = False,
        nonneg: bool = False,
        lo: float | None = None,
        hi: float | None = None,
    ) -> float:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, value, f"a number [{unit}]")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(key, value, f"a finite number [{unit}]")
        if positive and value <= 0:
            raise self.fail(key, value, f"a positive number [{unit}]")
        if nonneg and value < 0:
            raise self.fail(key, value, f"a number >= 0 [{unit}]")
        if lo is not None and value < lo:
            raise self.fail(key, value, f"a number >= {lo} [{unit}]")
        if hi is not None and value > hi:
            raise self.fail(key, value, f"a number <= {hi} [{unit}]")
        return value

    def int(self, key: str, *, default: Any = ..., lo: int | None = None) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, value, "an integer")
        if lo is not None and value < lo:
            raise self.fail(key, value, f"an integer >= {lo}")
        return value

    def bool(self, key: str, *, default: Any = ...) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.fail(key, value, "true or false")
        return value

    def str(self, key: str, *, default: Any = ...) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise self.fail(key, value, "a string")
        return value

    def table(self, key: str, *, default: Any = ...) -> _Table:
        value = self.raw(key, default)
        return _Table(value, self.file, self._key(key))

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            known = ", ".join(sorted(self.used)) or "none"
            raise PlantFileError(
                f"{self.file}: unknown key '{self._key(unknown[0])}' in "
                f"[{self.where or 'top level'}] (known keys here: {known}); check the spelling"
            )


# --------------------------------------------------------------------------
# Parameter objects
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class LineParams:
    """Operating range and tension set-points (``[line]``)."""

    nominal_speed: float  #: m/s
    max_speed: float  #: m/s
    min_speed: float  #: m/s
    infeed_tension: float  #: N, set-point of pull roll 3 (span 0)
    exit_tension: float  #: N, set-point of pull roll 4 (span N)
    upstream_tension: float  #: N, web tension arriving at pull roll 3


@dataclass(frozen=True)
class WebParams:
    """Web material (``[web]``)."""

    modulus: float  #: Pa, E
    width: float  #: m
    thickness: float  #: m

    @property
    def area(self) -> float:
        """Cross-section A [m^2]."""
        return self.width * self.thickness

    @property
    def stiffness(self) -> float:
        """EA [N]."""
        return self.modulus * self.area


@dataclass(frozen=True)
class MotorParams:
    """Print-section motor and its speed loop (``[motor]``, eq 10)."""

    inertia: float  #: kg m^2, J_m
    damping: float  #: N m s/rad, b_m
    speed_bandwidth: float  #: rad/s, closed speed-loop bandwidth
    torque_limit: float  #: N m


@dataclass(frozen=True)
class PullRollParams:
    """Pull rolls 3 and 4 that regulate infeed and exit tension."""

    infeed_span_length: float  #: m, span 0
    exit_span_length: float  #: m, span N
    drive_time_constant: float  #: s, speed-loop lag of the pull-roll drives
    tension_bandwidth: float  #: rad/s, tension-loop bandwidth


@dataclass(frozen=True)
class UnitParams:
    """One print unit: shaft station, gearbox, print cylinder, impression roll,
    the span downstream of it and the compensator of that span."""

    number: int
    label: str
    parent: int  #: shaft station this one hangs from; 0 is the motor
    station_inertia: float  #: kg m^2, J_q
    station_damping: float  #: N m s/rad, b_q
    shaft_stiffness: float  #: N m/rad, K of the segment to the parent
    gear_ratio: float  #: n_pr, shaft turns per cylinder turn
    gearbox_stiffness: float  #: N m/rad, K_gr (cylinder side)
    cylinder_radius: float  #: m, r_pr
    cylinder_inertia: float  #: kg m^2, J_pr
    cylinder_damping: float  #: N m s/rad, b_pr
    impression_radius: float  #: m, r_Im
    impression_inertia: float  #: kg m^2, J_Im
    impression_damping: float  #: N m s/rad, b_Im
    nip_force: float  #: N, F_ni
    wrap_in: float  #: rad, beta_1
    wrap_out: float  #: rad, beta_2
    span_repeats: int  #: span downstream length in cylinder circumferences
    compensator_fraction: float  #: path fraction from cylinder to compensator
    compensator_stroke: float  #: m, +- limit of dl
    compensator_rate: float  #: m/s, rate limit of dl
    compensator_bandwidth: float  #: rad/s, position-servo bandwidth
    crank_gear_ratio: float  #: n_dr, shaft turns per crank turn
    crank_phase: float  #: rad, crank angle at t = 0

    @property
    def circumference(self) -> float:
        """Print repeat length 2 pi r_pr [m]."""
        return 2.0 * math.pi * self.cylinder_radius

    @property
    def span_length(self) -> float:
        """Nominal length l of the span downstream of this cylinder [m]."""
        return self.span_repeats * self.circumference


@dataclass(frozen=True)
class DoctorBladeParams:
    """Slider-crank doctor-blade assembly (eq 7, 12-15)."""

    crank_radius: float  #: m, r_dr
    rod_length: float  #: m, l_dr
    mass: float  #: kg, M_dr
    crank_inertia: float  #: kg m^2, J_dr
    crank_gearbox_stiffness: float  #: N m/rad, K_gr on the crank side
    slide_damping: float  #: N s/m, b_dr
    blade_load: float  #: N, F_D
    contact_angle: float  #: rad, gamma_1
    blade_friction: float  #: -, mu_pr
    blade_viscous: float  #: N s/m, F_v
    load_gradient: float  #: 1/m, relative change of F_D per m of traverse


@dataclass(frozen=True)
class WebSlipParams:
    """Web/impression-roll friction against the print cylinder (eq 16-17)."""

    static_friction: float  #: mu_sw
    dynamic_friction: float  #: mu_dw
    viscous_friction: float  #: N s/m, F_vw
    stick_velocity: float  #: m/s, slip speed below which sticking is re-tested


@dataclass(frozen=True)
class EccentricityParams:
    """Once-per-revolution runout of print cylinders (beyond the paper)."""

    runout: float  #: m, amplitude of the radius variation
    phase: float  #: rad


@dataclass(frozen=True)
class Effect:
    """An ``[effects.<id>]`` section: switch, units it acts at, parameters."""

    id: str
    enabled: bool
    units: tuple[int, ...]  #: units where it acts (all of them by default)
    params: Any = None

    def at(self, unit: int) -> bool:
        """Is the effect on at ``unit``?"""
        return self.enabled and unit in self.units


@dataclass(frozen=True)
class SensorParams:
    """Register-mark sensor and load cells (``[sensor]``)."""

    mark_noise: float  #: m RMS
    mark_resolution: float  #: m, quantisation step (0: none)
    tension_noise: float  #: N RMS of the load cells


@dataclass(frozen=True)
class SimulationParams:
    """Numerical settings (``[simulation]``)."""

    max_step: float  #: s, upper bound of the integrator step
    record_step: float  #: s, history grid for the registration integrals


@dataclass(frozen=True)
class Plant:
    """A validated press definition."""

    name: str
    description: str
    source: str  #: file it came from ("<embedded press8>" for package data)
    line: LineParams
    web: WebParams
    motor: MotorParams
    pull_rolls: PullRollParams
    units: tuple[UnitParams, ...]
    effects: dict[str, Effect]
    sensor: SensorParams
    simulation: SimulationParams
    text_hash: str = field(default="", compare=False)

    @property
    def n_units(self) -> int:
        """Number of print units N."""
        return len(self.units)

    def unit(self, k: int) -> UnitParams:
        """Print unit ``k`` (1-based)."""
        return self.units[k - 1]

    def effect(self, effect_id: str) -> Effect:
        """The ``[effects.<id>]`` section."""
        return self.effects[effect_id]

    def span_length(self, span: int) -> float:
        """Nominal length of span ``span`` (0 = infeed, N = exit) [m]."""
        if span == 0:
            return self.pull_rolls.infeed_span_length
        if span == self.n_units:
            return self.pull_rolls.exit_span_length
        return self.unit(span).span_length

    def check_speed(self, speed: float, what: str = "speed") -> None:
        """Raise if ``speed`` lies outside the plant's operating range."""
        lo, hi = self.line.min_speed, self.line.max_speed
        if not (lo <= speed <= hi * (1 + 1e-12)):
            raise PlantFileError(
                f"{self.source}: {what} {speed:g} m/s is outside the operating range "
                f"[{lo:g}, {hi:g}] m/s given by [line] min_speed/max_speed; choose a speed "
                "in that range or widen the range in the plant file"
            )

    def with_effect(self, effect_id: str, *, enabled: bool | None = None,
                    units: tuple[int, ...] | None = None, **params: Any) -> Plant:
        """A copy with one effect switched, moved or re-parametrised."""
        eff = self.effects[effect_id]
        new_params = eff.params
        if params:
            if new_params is None:
                raise TypeError(f"effect {effect_id} has no parameters; got {sorted(params)}")
            new_params = replace(new_params, **params)
        new = replace(
            eff,
            enabled=eff.enabled if enabled is None else enabled,
            units=eff.units if units is None else tuple(units),
            params=new_params,
        )
        effects = dict(self.effects)
        effects[effect_id] = new
        return replace(self, effects=effects)

    def with_units(self, **changes: Any) -> Plant:
        """A copy with the same change applied to every print unit."""
        return replace(self, units=tuple(replace(u, **changes) for u in self.units))

    def fingerprint(self) -> str:
        """A hash of every parameter value (for provenance and caches)."""
        return hashlib.sha256(repr(dataclasses.astuple(self)).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------
_UNIT_KEYS = {
    # key: (unit string, positive, nonneg)
    "station_inertia": ("kg m^2", True, False),
    "station_damping": ("N m s/rad", False, True),
    "gear_ratio": ("-", True, False),
    "cylinder_radius": ("m", True, False),
    "cylinder_inertia": ("kg m^2", True, False),
    "cylinder_damping": ("N m s/rad", False, True),
    "impression_radius": ("m", True, False),
    "impression_inertia": ("kg m^2", True, False),
    "impression_damping": ("N m s/rad", False, True),
    "nip_force": ("N", False, True),
    "wrap_in": ("rad", False, True),
    "wrap_out": ("rad", False, True),
    "compensator_fraction": ("-", True, False),
    "compensator_stroke": ("m", True, False),
    "compensator_rate": ("m/s", True, False),
    "compensator_bandwidth": ("rad/s", True, False),
    "crank_gear_ratio": ("-", True, False),
    "crank_phase": ("rad", False, False),
}


def _read_unit(tab: _Table, defaults: dict[str, Any], shaft_k: float, gear_k: float) -> UnitParams:
    number = tab.int("number", lo=1)
    merged = _Table({**defaults, **tab.data}, tab.file, tab.where)
    merged.used = {"number"}
    vals: dict[str, Any] = {}
    for key, (unit, pos, nonneg) in _UNIT_KEYS.items():
        vals[key] = merged.float(key, unit, positive=pos, nonneg=nonneg)
    vals["span_repeats"] = merged.int("span_repeats", lo=1)
    vals["label"] = merged.str("label", default=f"u{number}")
    vals["parent"] = merged.int("parent", lo=0)
    vals["shaft_stiffness"] = merged.float(
        "shaft_stiffness", "N m/rad", default=shaft_k, positive=True
    )
    vals["gearbox_stiffness"] = merged.float(
        "gearbox_stiffness", "N m/rad", default=gear_k, positive=True
    )
    if vals["compensator_fraction"] >= 1.0:
        raise merged.fail("compensator_fraction", vals["compensator_fraction"],
                          "a fraction in (0, 1) of the span path")
    for key in ("wrap_in", "wrap_out"):
        if vals[key] > math.pi / 2:
            raise merged.fail(key, vals[key], "a wrap angle in [0, pi/2] rad")
    merged.finish()
    return UnitParams(number=number, **vals)


def _unit_list(tab: _Table, key: str, n: int) -> tuple[int, ...]:
    value = tab.raw(key, "all")
    if value == "all":
        return tuple(range(1, n + 1))
    if not isinstance(value, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in value
    ):
        raise tab.fail(key, value, f'"all" or a list of unit numbers 1..{n}')
    bad = [v for v in value if not 1 <= v <= n]
    if bad:
        raise tab.fail(key, value, f"unit numbers in 1..{n}")
    return tuple(sorted(set(value)))


def _read_effects(tab: _Table, n: int) -> dict[str, Effect]:
    effects: dict[str, Effect] = {}
    for eid in EFFECT_IDS:
        sec = tab.table(eid)
        enabled = sec.bool("enabled")
        units = _unit_list(sec, "units", n)
        params: Any = None
        if eid == "doctor_blade":
            params = DoctorBladeParams(
                crank_radius=sec.float("crank_radius", "m", positive=True),
                rod_length=sec.float("rod_length", "m", positive=True),
                mass=sec.float("mass", "kg", positive=True),
                crank_inertia=sec.float("crank_inertia", "kg m^2", positive=True),
                crank_gearbox_stiffness=sec.float(
                    "crank_gearbox_stiffness", "N m/rad", positive=True),
                slide_damping=sec.float("slide_damping", "N s/m", nonneg=True),
                blade_load=sec.float("blade_load", "N", nonneg=True),
                contact_angle=sec.float("contact_angle", "rad", nonneg=True, hi=math.pi / 2),
                blade_friction=sec.float("blade_friction", "-", nonneg=True),
                blade_viscous=sec.float("blade_viscous", "N s/m", nonneg=True),
                load_gradient=sec.float("load_gradient", "1/m", default=0.0),
            )
            if params.crank_radius >= params.rod_length:
                raise sec.fail("crank_radius", params.crank_radius,
                               f"a crank radius smaller than rod_length = {params.rod_length} m "
                               "(the slider-crank of eq 7 locks otherwise)")
        elif eid == "web_slip":
            params = WebSlipParams(
                static_friction=sec.float("static_friction", "-", positive=True),
                dynamic_friction=sec.float("dynamic_friction", "-", positive=True),
                viscous_friction=sec.float("viscous_friction", "N s/m", nonneg=True),
                stick_velocity=sec.float("stick_velocity", "m/s", positive=True),
            )
            if params.dynamic_friction > params.static_friction:
                raise sec.fail("dynamic_friction", params.dynamic_friction,
                               f"a value <= static_friction = {params.static_friction}")
        elif eid == "cylinder_eccentricity":
            params = EccentricityParams(
                runout=sec.float("runout", "m", nonneg=True),
                phase=sec.float("phase", "rad", default=0.0),
            )
        sec.finish()
        effects[eid] = Effect(id=eid, enabled=enabled, units=units, params=params)
    tab.finish()
    return effects


def _check_tree(units: tuple[UnitParams, ...], file: str) -> None:
    numbers = [u.number for u in units]
    n = len(units)
    if sorted(numbers) != list(range(1, n + 1)):
        raise PlantFileError(
            f"{file}: [[units]] numbers {numbers}: expected each of 1..{n} exactly once"
        )
    parents = {u.number: u.parent for u in units}
    for u in units:
        if u.parent not in parents and u.parent != 0:
            raise PlantFileError(
                f"{file}: key 'units.parent' = {u.parent} of unit {u.number}: expected 0 "
                f"(the motor) or a unit number 1..{n}"
            )
        seen, k = set(), u.number
        while k != 0:
            if k in seen:
                raise PlantFileError(
                    f"{file}: the shaft topology has a loop through unit {u.number} "
                    "('parent' keys); the line shaft must be a tree rooted at the motor (0)"
                )
            seen.add(k)
            k = parents[k]


def parse_plant(data: dict[str, Any], source: str, text_hash: str = "") -> Plant:
    """Validate a parsed TOML document and build a :class:`Plant`."""
    top = _Table(data, source, "")
    name = top.str("name")
    description = top.str("description", default="")

    t = top.table("line")
    line = LineParams(
        nominal_speed=t.float("nominal_speed", "m/s", positive=True),
        max_speed=t.float("max_speed", "m/s", positive=True),
        min_speed=t.float("min_speed", "m/s", positive=True),
        infeed_tension=t.float("infeed_tension", "N", positive=True),
        exit_tension=t.float("exit_tension", "N", positive=True),
        upstream_tension=t.float("upstream_tension", "N", positive=True),
    )
    if not line.min_speed <= line.nominal_speed <= line.max_speed:
        raise t.fail("nominal_speed", line.nominal_speed,
                     f"min_speed ({line.min_speed}) <= nominal_speed <= "
                     f"max_speed ({line.max_speed})")
    t.finish()

    t = top.table("web")
    web = WebParams(
        modulus=t.float("modulus", "Pa", positive=True),
        width=t.float("width", "m", positive=True),
        thickness=t.float("thickness", "m", positive=True),
    )
    t.finish()
    for key, tension in (("infeed_tension", line.infeed_tension),
                         ("exit_tension", line.exit_tension),
                         ("upstream_tension", line.upstream_tension)):
        strain = tension / web.stiffness
        if strain >= 0.2:
            raise PlantFileError(
                f"{source}: key 'line.{key}' = {tension}: gives strain {strain:.3g} with "
                f"EA = {web.stiffness:.4g} N; expected a strain well below 0.2 (elastic web); "
                "check the web modulus and section"
            )

    t = top.table("motor")
    motor = MotorParams(
        inertia=t.float("inertia", "kg m^2", positive=True),
        damping=t.float("damping", "N m s/rad", nonneg=True),
        speed_bandwidth=t.float("speed_bandwidth", "rad/s", positive=True),
        torque_limit=t.float("torque_limit", "N m", positive=True),
    )
    t.finish()

    t = top.table("pull_rolls")
    pull = PullRollParams(
        infeed_span_length=t.float("infeed_span_length", "m", positive=True),
        exit_span_length=t.float("exit_span_length", "m", positive=True),
        drive_time_constant=t.float("drive_time_constant", "s", positive=True),
        tension_bandwidth=t.float("tension_bandwidth", "rad/s", positive=True),
    )
    t.finish()

    effects_tab = top.table("effects")
    shaft_sec = _Table(effects_tab.data.get("shaft_compliance", {}), source,
                       "effects.shaft_compliance")
    shaft_k = shaft_sec.float("shaft_stiffness", "N m/rad", positive=True)
    gear_k = shaft_sec.float("gearbox_stiffness", "N m/rad", positive=True)

    defaults_tab = top.table("unit_defaults")
    unit_items = top.raw("units")
    if not isinstance(unit_items, list) or len(unit_items) < 2:
        raise top.fail("units", unit_items, "an array of at least two [[units]] tables")
    units = tuple(
        sorted(
            (_read_unit(_Table(u, source, f"units[{i}]"), defaults_tab.data, shaft_k, gear_k)
             for i, u in enumerate(unit_items)),
            key=lambda u: u.number,
        )
    )
    known = set(_UNIT_KEYS) | {"span_repeats", "label", "parent", "shaft_stiffness",
                               "gearbox_stiffness"}
    for key in defaults_tab.data:
        if key not in known:
            raise PlantFileError(
                f"{source}: unknown key 'unit_defaults.{key}' (known keys: "
                f"{', '.join(sorted(known))}); check the spelling"
            )
    _check_tree(units, source)
    n = len(units)

    # Effects (shaft stiffnesses were read above; mark them used).
    effects = _read_effects_with_shaft(effects_tab, n)

    t = top.table("sensor")
    sensor = SensorParams(
        mark_noise=t.float("mark_noise", "m", nonneg=True),
        mark_resolution=t.float("mark_resolution", "m", nonneg=True),
        tension_noise=t.float("tension_noise", "N", nonneg=True),
    )
    t.finish()
    if sensor.mark_noise > 1e-3 or sensor.mark_resolution > 1e-3:
        raise PlantFileError(
            f"{source}: [sensor] mark_noise/mark_resolution = {sensor.mark_noise}/"
            f"{sensor.mark_resolution}: expected metres (register sensors resolve "
            "micrometres, i.e. values like 5e-6); a value above 1 mm looks like µm or mm "
            "written in a metres field"
        )

    t = top.table("simulation")
    sim = SimulationParams(
        max_step=t.float("max_step", "s", positive=True, hi=0.05),
        record_step=t.float("record_step", "s", positive=True, hi=0.05),
    )
    t.finish()
    top.finish()
    return Plant(name=name, description=description, source=source, line=line, web=web,
                 motor=motor, pull_rolls=pull, units=units, effects=effects,
                 sensor=sensor, simulation=sim, text_hash=text_hash)


def _read_effects_with_shaft(tab: _Table, n: int) -> dict[str, Effect]:
    # shaft_compliance carries the stiffnesses; they are consumed per unit.
    data = dict(tab.data)
    shaft = dict(data.get("shaft_compliance", {}))
    shaft.pop("shaft_stiffness", None)
    shaft.pop("gearbox_stiffness", None)
    data["shaft_compliance"] = shaft
    missing = [e for e in EFFECT_IDS if e not in data]
    if missing:
        raise PlantFileError(
            f"{tab.file}: missing section [effects.{missing[0]}]; every effect "
            f"({', '.join(EFFECT_IDS)}) needs its section with 'enabled = true|false'"
        )
    return _read_effects(_Table(data, tab.file, "effects"), n)


def load_plant(path: str | Path | None = None) -> Plant:
    """Load and validate a press definition.

    Parameters
    ----------
    path : str or Path, optional
        A TOML file, or the name of an embedded press (``"press8"``,
        ``"press2"``).  ``None`` gives the embedded default 8-unit press.

    Returns
    -------
    Plant

    Raises
    ------
    PlantFileError
        The file is missing, is not TOML, or a field is wrong.
    """
    if path is None:
        path = DEFAULT_PLANT
    p = Path(path)
    if not p.exists() and p.suffix == "" and str(path) in embedded_plants():
        text = resources.files("regctl.data").joinpath(f"{path}.toml").read_text()
        source = f"<embedded {path}>"
    else:
        if not p.is_file():
            raise PlantFileError(
                f"{path}: no such plant file (embedded presses: "
                f"{', '.join(embedded_plants())})"
            )
        text = p.read_text()
        source = str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise PlantFileError(f"{source}: not valid TOML: {err}") from err
    digest = hashlib.sha256(text.encode()).hexdigest()
    return parse_plant(data, source, digest)


def embedded_plants() -> list[str]:
    """Names of the presses shipped inside the package."""
    files = resources.files("regctl.data")
    return sorted(f.name[:-5] for f in files.iterdir() if f.name.endswith(".toml"))
