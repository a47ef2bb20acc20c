"""Press definitions: load, validate and hold the parameters of a press.

A press is described by a TOML file (``plants/*.toml``; the presses shipped
with regctl live in ``regctl/data`` as package data).  Loading checks every
field: unknown keys (with a spelling suggestion), missing keys and sections,
wrong types and non-physical values raise :class:`~regctl.errors.PlantFileError`
naming the file, the key, the value found and what was expected.  The result
is a frozen :class:`Plant`.

The type and range of every parameter is declared once, on the field of its
parameter dataclass (:func:`regctl.validated.param`).  The same rule is
applied by the file reader, which knows the file and the key, and by
``__post_init__``, so that a programmatic ``dataclasses.replace`` or
:meth:`Plant.with_units` cannot build a non-physical parameter set either.

All values are SI (m, s, N, kg, rad).  Numbering: print
units 1..N in the direction of web travel; span k runs from print cylinder k
to k+1, span 0 is the infeed (pull roll 3 to cylinder 1) and span N the exit
(cylinder N to pull roll 4).  The compensator correcting colour k sits in
span k-1.  The line shaft is a tree rooted at the motor (``parent = 0``);
any tree of two or more units loads.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from .errors import PlantFileError
from .plausible import PLAUSIBLE, plausibility_problem
from .validated import REQUIRED, Rule, Validated, param, rules_of, show, toml_type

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

#: Largest web strain T/EA the elastic web model (eq 3-4) is meant for.
MAX_STRAIN = 0.2


# --------------------------------------------------------------------------
# Parameter objects
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class LineParams(Validated):
    """Operating range and tension set-points (``[line]``)."""

    nominal_speed: float = param(unit="m/s", gt=0, plausible="line_speed")  #: m/s
    max_speed: float = param(unit="m/s", gt=0, plausible="line_speed")  #: m/s
    min_speed: float = param(unit="m/s", gt=0, plausible="line_speed")  #: m/s
    #: N, set-point of pull roll 3 (span 0)
    infeed_tension: float = param(unit="N", gt=0, why="a web carries no compression",
                                  plausible="web_tension")
    #: N, set-point of pull roll 4 (span N)
    exit_tension: float = param(unit="N", gt=0, why="a web carries no compression",
                                plausible="web_tension")
    #: N, web tension arriving at pull roll 3
    upstream_tension: float = param(unit="N", gt=0, why="a web carries no compression",
                                    plausible="web_tension")

    @staticmethod
    def _cross_check(values: dict[str, Any]) -> tuple[str, str] | None:
        lo, v, hi = values["min_speed"], values["nominal_speed"], values["max_speed"]
        if not lo <= v <= hi:
            return "nominal_speed", (f"min_speed ({lo:g}) <= nominal_speed <= "
                                     f"max_speed ({hi:g}) [m/s]")
        return None


@dataclass(frozen=True)
class WebParams(Validated):
    """Web material (``[web]``)."""

    modulus: float = param(unit="Pa", gt=0, plausible="web_modulus")  #: Pa, E
    width: float = param(unit="m", gt=0, plausible="web_width")  #: m
    thickness: float = param(unit="m", gt=0, plausible="web_thickness")  #: m

    @property
    def area(self) -> float:
        """Cross-section A [m^2]."""
        return self.width * self.thickness

    @property
    def stiffness(self) -> float:
        """EA [N]."""
        return self.modulus * self.area


@dataclass(frozen=True)
class MotorParams(Validated):
    """Print-section motor and its speed loop (``[motor]``, eq 10)."""

    inertia: float = param(unit="kg m^2", gt=0)  #: kg m^2, J_m
    damping: float = param(unit="N m s/rad", ge=0)  #: N m s/rad, b_m
    speed_bandwidth: float = param(unit="rad/s", gt=0)  #: rad/s, closed speed-loop bandwidth
    torque_limit: float = param(unit="N m", gt=0)  #: N m


@dataclass(frozen=True)
class PullRollParams(Validated):
    """Pull rolls 3 and 4 that regulate infeed and exit tension."""

    infeed_span_length: float = param(unit="m", gt=0, plausible="span_length")  #: m, span 0
    exit_span_length: float = param(unit="m", gt=0, plausible="span_length")  #: m, span N
    #: s, speed-loop lag of the pull-roll drives
    drive_time_constant: float = param(unit="s", gt=0)
    tension_bandwidth: float = param(unit="rad/s", gt=0)  #: rad/s, tension-loop bandwidth


_WRAP = {"unit": "rad", "ge": 0, "le": math.pi / 2, "why": "a wrap angle"}


@dataclass(frozen=True)
class UnitParams(Validated):
    """One print unit: shaft station, gearbox, print cylinder, impression roll,
    the span downstream of it and the compensator of that span."""

    number: int = param(int, ge=1)
    label: str = param(str)
    #: shaft station this one hangs from; 0 is the motor
    parent: int = param(int, ge=0, why="0 is the motor, k > 0 the shaft station of unit k")
    station_inertia: float = param(unit="kg m^2", gt=0)  #: kg m^2, J_q
    station_damping: float = param(unit="N m s/rad", ge=0)  #: N m s/rad, b_q
    #: N m/rad, K of the segment to the parent
    shaft_stiffness: float = param(unit="N m/rad", gt=0)
    #: n_pr, shaft turns per cylinder turn
    gear_ratio: float = param(gt=0, why="shaft turns per cylinder turn")
    gearbox_stiffness: float = param(unit="N m/rad", gt=0)  #: N m/rad, K_gr (cylinder side)
    cylinder_radius: float = param(unit="m", gt=0, plausible="cylinder_radius")  #: m, r_pr
    cylinder_inertia: float = param(unit="kg m^2", gt=0)  #: kg m^2, J_pr
    cylinder_damping: float = param(unit="N m s/rad", ge=0)  #: N m s/rad, b_pr
    impression_radius: float = param(unit="m", gt=0, plausible="roll_radius")  #: m, r_Im
    impression_inertia: float = param(unit="kg m^2", gt=0)  #: kg m^2, J_Im
    impression_damping: float = param(unit="N m s/rad", ge=0)  #: N m s/rad, b_Im
    nip_force: float = param(unit="N", ge=0)  #: N, F_ni
    wrap_in: float = param(**_WRAP)  #: rad, beta_1
    wrap_out: float = param(**_WRAP)  #: rad, beta_2
    #: span downstream length in cylinder circumferences
    span_repeats: int = param(int, ge=1, why="span length in cylinder circumferences")
    #: path fraction from cylinder to compensator
    compensator_fraction: float = param(gt=0, lt=1, why="fraction of the span path")
    compensator_stroke: float = param(unit="m", gt=0)  #: m, +- limit of dl
    compensator_rate: float = param(unit="m/s", gt=0)  #: m/s, rate limit of dl
    #: rad/s, position-servo bandwidth
    compensator_bandwidth: float = param(unit="rad/s", gt=0)
    #: n_dr, shaft turns per crank turn
    crank_gear_ratio: float = param(gt=0, why="shaft turns per doctor-blade crank turn")
    crank_phase: float = param(unit="rad")  #: rad, crank angle at t = 0

    @property
    def circumference(self) -> float:
        """Print repeat length 2 pi r_pr [m]."""
        return 2.0 * math.pi * self.cylinder_radius

    @property
    def span_length(self) -> float:
        """Nominal length l of the span downstream of this cylinder [m]."""
        return self.span_repeats * self.circumference

    @staticmethod
    def _cross_check(values: dict[str, Any]) -> tuple[str, str] | None:
        # The compensator roll moves by dl/2 and changes the span by dl; the
        # path pieces before and after it, f l + dl/2 and (1 - f) l + dl/2
        # (model.py, Ldown), must stay positive over the whole stroke.
        span = values["span_repeats"] * 2.0 * math.pi * values["cylinder_radius"]
        frac = values["compensator_fraction"]
        limit = 2.0 * min(frac, 1.0 - frac) * span
        if values["compensator_stroke"] >= limit:
            return "compensator_stroke", (
                f"a stroke below {limit:.4g} m, i.e. 2 min(f, 1 - f) l with span length "
                f"l = {span:.4g} m and compensator_fraction f = {frac:g} (the roll would "
                "otherwise travel past the rolls next to it)")
        return None


@dataclass(frozen=True)
class DoctorBladeParams(Validated):
    """Slider-crank doctor-blade assembly (eq 7, 12-15)."""

    crank_radius: float = param(unit="m", gt=0)  #: m, r_dr
    rod_length: float = param(unit="m", gt=0)  #: m, l_dr
    mass: float = param(unit="kg", gt=0)  #: kg, M_dr
    crank_inertia: float = param(unit="kg m^2", gt=0)  #: kg m^2, J_dr
    #: N m/rad, K_gr on the crank side
    crank_gearbox_stiffness: float = param(unit="N m/rad", gt=0)
    slide_damping: float = param(unit="N s/m", ge=0)  #: N s/m, b_dr
    blade_load: float = param(unit="N", ge=0)  #: N, F_D
    #: rad, gamma_1
    contact_angle: float = param(unit="rad", ge=0, le=math.pi / 2)
    blade_friction: float = param(ge=0, why="friction coefficient mu_pr")  #: -, mu_pr
    blade_viscous: float = param(unit="N s/m", ge=0)  #: N s/m, F_v
    #: 1/m, relative change of F_D per m of traverse
    load_gradient: float = param(unit="1/m", default=0.0)

    @staticmethod
    def _cross_check(values: dict[str, Any]) -> tuple[str, str] | None:
        r, rod = values["crank_radius"], values["rod_length"]
        if r >= rod:
            return "crank_radius", (f"a crank radius smaller than rod_length = {rod:g} m "
                                    "(the slider-crank of eq 7 locks otherwise)")
        # Blade load F_D (1 + kappa (x - l_dr)) with x - l_dr in [-r, r] (model.py).
        if abs(values["load_gradient"]) * r >= 1.0:
            return "load_gradient", (
                f"|load_gradient| < 1 / crank_radius = {1 / r:.4g} 1/m (the blade load "
                "F_D (1 + load_gradient x) would turn negative over the traverse)")
        return None


@dataclass(frozen=True)
class WebSlipParams(Validated):
    """Web/impression-roll friction against the print cylinder (eq 16-17)."""

    static_friction: float = param(gt=0, why="friction coefficient mu_sw")  #: mu_sw
    dynamic_friction: float = param(gt=0, why="friction coefficient mu_dw")  #: mu_dw
    viscous_friction: float = param(unit="N s/m", ge=0)  #: N s/m, F_vw
    #: m/s, slip speed below which sticking is re-tested
    stick_velocity: float = param(unit="m/s", gt=0)

    @staticmethod
    def _cross_check(values: dict[str, Any]) -> tuple[str, str] | None:
        if values["dynamic_friction"] > values["static_friction"]:
            return "dynamic_friction", (
                f"a value <= static_friction = {values['static_friction']:g} (Coulomb "
                "friction does not exceed stiction)")
        return None


@dataclass(frozen=True)
class EccentricityParams(Validated):
    """Once-per-revolution runout of print cylinders (beyond the paper)."""

    runout: float = param(unit="m", ge=0)  #: m, amplitude of the radius variation
    phase: float = param(unit="rad", default=0.0)  #: rad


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


#: Parameter class of each effect that has parameters.
_EFFECT_PARAMS: dict[str, type] = {
    "doctor_blade": DoctorBladeParams,
    "web_slip": WebSlipParams,
    "cylinder_eccentricity": EccentricityParams,
}


@dataclass(frozen=True)
class SensorParams(Validated):
    """Register-mark sensor and load cells (``[sensor]``)."""

    _METRES = ("metres: register sensors resolve micrometres, e.g. 5e-6; a larger value "
               "looks like um or mm written in a metres field")

    mark_noise: float = param(unit="m", ge=0, le=1e-3, why=_METRES)  #: m RMS
    #: m, quantisation step (0: none)
    mark_resolution: float = param(unit="m", ge=0, le=1e-3, why=_METRES)
    tension_noise: float = param(unit="N", ge=0)  #: N RMS of the load cells
    #: m of web path from the print nip to the register-mark sensor: a mark
    #: printed at nip k is read when the web has travelled this far (the
    #: paper's sensor sits "immediately downstream": 0)
    sensor_offset: float = param(unit="m", ge=0, le=20.0, default=0.0,
                                 why="web path from the print nip to the mark sensor")


#: How the compensator's motion enters the registration error
#: (``[registration] compensator``): see :class:`RegistrationParams`.
COMPENSATOR_MODELS = ("kinematic", "eq1")
#: Which legs of its span a compensator roll lengthens
#: (``[registration] compensator_geometry``).
COMPENSATOR_GEOMETRIES = ("upstream_leg", "both_legs")


@dataclass(frozen=True)
class RegistrationParams(Validated):
    """How the registration error is formed from the press's histories
    (``[registration]``; optional, the defaults below apply without it).

    ``compensator`` applies where ``[effects.differential_strain]`` is on
    (eq 1's strain-difference term):

    * ``"kinematic"`` (default): the compensator's own strain in its span and
      its change of the span's length enter as exact material tracking
      predicts (a lasting move dl shifts the register by -dl, reached
      monotonically as the web crosses the span, time constant l/V); eq 1's
      strain-difference integral acts on the rest of the strain (what
      tensions and speeds carried in).  docs/registration-model.md derives it.
    * ``"eq1"``: eq 1 as the paper prints it: the strain-difference integral
      sees the compensator's strain too (a transient of the wrong sign
      that grows until the span-change window arrives), and eq 1's last
      integral adds the span change between the web's entry and its passing
      of the compensator.

    Where ``differential_strain`` is off the register is exact material
    tracking (eq 20 to first order), which treats every strain alike.

    ``compensator_geometry`` says which legs of the span a move lengthens,
    used by eq 1's span-change term: ``"upstream_leg"`` (the paper: "the
    distance travelled by the web once it is past the compensator will
    always be the same") or ``"both_legs"`` (a dancer-type roll that
    lengthens both legs by dl/2).  Material tracking with uniform strain
    does not depend on it (the register follows the span's total length).
    """

    compensator: str = param(str, default="kinematic", choices=COMPENSATOR_MODELS,
                             why="how the compensator's motion enters the register")
    compensator_geometry: str = param(str, default="upstream_leg",
                                      choices=COMPENSATOR_GEOMETRIES,
                                      why="which legs of the span the roll lengthens")


#: Drive architectures (``[drive] kind``): one mechanical line shaft (the
#: paper's press) or an electronic line shaft (one servo per print cylinder).
DRIVE_KINDS = ("mechanical", "electronic")
#: Register actuators of an electronic line shaft (``[drive] actuator``).
DRIVE_ACTUATORS = ("compensator", "phase")


@dataclass(frozen=True)
class DriveParams(Validated):
    """Drive architecture (``[drive]``; optional: a mechanical line shaft without it).

    ``kind = "electronic"``: each print cylinder has its own servo motor whose
    position loop follows a virtual master axis (:class:`ServoParams`); there
    is no line shaft and no cylinder gearbox (``[effects.shaft_compliance]``
    must be off), the doctor-blade crank is driven from its own cylinder.
    ``actuator`` is the register actuator of colour k: ``"compensator"`` (the
    compensator roll of span k-1, as with the mechanical shaft) or
    ``"phase"`` (cylinder k's phase offset on the master, u_k / r_k; the
    compensator rolls are held still).  The mechanical shaft has compensators
    only.
    """

    kind: str = param(str, default="mechanical", choices=DRIVE_KINDS,
                      why="mechanical line shaft or electronic line shaft")
    actuator: str = param(str, default="compensator", choices=DRIVE_ACTUATORS,
                          why="the register actuator")

    @staticmethod
    def _cross_check(values: dict[str, Any]) -> tuple[str, str] | None:
        if values["kind"] == "mechanical" and values["actuator"] != "compensator":
            return "actuator", ("'compensator' with kind = 'mechanical' (a phase actuator "
                                "needs a servo per cylinder: kind = 'electronic')")
        return None


@dataclass(frozen=True)
class ServoParams(Validated):
    """Print-cylinder servos of an electronic line shaft (``[drive]`` with
    ``kind = "electronic"``; not in the paper).

    Every cylinder's position loop is tuned from its own inertia (cylinder
    plus impression roll reflected) to ``position_bandwidth``
    (:meth:`regctl.model.PressModel.servo_gains`).  The encoder's angle step
    and the master's jitter are exogenous noise inputs of the model, drawn
    (seeded) by the simulator only: the linear plants see neither.
    """

    #: rad/s, closed position-loop bandwidth (triple real pole)
    position_bandwidth: float = param(unit="rad/s", gt=0, le=2000.0,
                                      why="a position loop well below the current loop")
    torque_limit: float = param(unit="N m", gt=0)  #: N m, per servo motor
    #: rad, angle step of the cylinder encoder (0: ideal); simulated as uniform
    #: measurement noise of variance q^2 / 12 on the measured angle
    encoder_resolution: float = param(unit="rad", ge=0, le=0.01,
                                      why="an encoder step, e.g. 2 pi / 2^20 = 6e-6")
    #: rad RMS, angle noise of the virtual master as every cylinder sees it
    master_jitter: float = param(unit="rad", ge=0, le=0.01,
                                 why="RMS angle noise of the virtual master")


#: The drive of a press without a ``[drive]`` section.
MECHANICAL_DRIVE = DriveParams(kind="mechanical", actuator="compensator")


@dataclass(frozen=True)
class SimulationParams(Validated):
    """Numerical settings (``[simulation]``)."""

    #: s, upper bound of the integrator step
    max_step: float = param(unit="s", gt=0, le=0.05)
    #: s, history grid for the registration integrals
    record_step: float = param(unit="s", gt=0, le=0.05)


# --------------------------------------------------------------------------
# Driven cooling rollers in the print spans ([cooling]; issue 26)
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class CoolingParams(Validated):
    """A driven cooling roller in a print span and its tension loop (``[cooling]``).

    The roller sits ``position`` of the span path downstream of print
    cylinder j and splits print span j into two spans, each obeying eq 3.
    Its load cell is on the **upstream** sub-span (cylinder j to the roller):
    between two print cylinders that the line shaft turns at the same speed,
    steady mass flow fixes the strain of the downstream sub-span to the strain
    the web carries onto cylinder j, whatever the roller does; only the
    upstream sub-span's tension is set by the roller (by its draw against
    cylinder j).  A loop on the downstream sub-span would integrate without
    end after any change of the incoming tension (docs/cooling.md).
    """

    #: fraction of the span path from print cylinder j to the roller
    position: float = param(gt=0, lt=1, why="fraction of the span path")
    radius: float = param(unit="m", gt=0, plausible="roll_radius")  #: m, roller radius
    inertia: float = param(unit="kg m^2", gt=0)  #: kg m^2, roller and motor rotor
    damping: float = param(unit="N m s/rad", ge=0)  #: N m s/rad, bearings and seals
    torque_limit: float = param(unit="N m", gt=0)  #: N m, motor torque limit
    #: rad/s, closed speed loop of the roller drive (PI tuned on the inertia)
    speed_bandwidth: float = param(unit="rad/s", gt=0)
    #: rad/s, load-cell tension loop trimming the roller's speed reference
    tension_bandwidth: float = param(unit="rad/s", gt=0)

    @staticmethod
    def _cross_check(values: dict[str, Any]) -> tuple[str, str] | None:
        # an inner loop slower than the outer one would not be a cascade
        if values["tension_bandwidth"] >= values["speed_bandwidth"]:
            return "tension_bandwidth", (
                f"a tension-loop bandwidth below speed_bandwidth = "
                f"{values['speed_bandwidth']:g} rad/s (the tension loop trims the speed loop's "
                "reference)")
        return None


@dataclass(frozen=True)
class Cooling:
    """The driven cooling rollers of a press: the print spans that have one
    (span j lies between units j and j+1) and their common parameters."""

    spans: tuple[int, ...]
    params: CoolingParams

    def at(self, span: int) -> bool:
        """Has print span ``span`` a driven cooling roller?"""
        return span in self.spans

    def compensator_upstream(self, unit: UnitParams) -> bool:
        """Does the compensator of span ``unit.number`` sit upstream of the
        roller (in the sub-span from the cylinder to the roller)?"""
        return unit.compensator_fraction < self.params.position


_COOLING_KEYS = ("enabled", "spans", *rules_of(CoolingParams))


def _read_cooling(top: _Section, units: tuple[UnitParams, ...]) -> Cooling | None:
    """The optional ``[cooling]`` section (``None`` when absent or disabled)."""
    if "cooling" not in top.data:
        return None
    sec = top.section("cooling")
    sec.check_keys(_COOLING_KEYS)
    n = len(units)
    if not sec.get("enabled", Rule(bool)):
        return None
    value = sec.data.get("spans", "all")
    if value == "all":
        spans = tuple(range(1, n))
    else:
        if not isinstance(value, list) or not value or not all(
                isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise sec.fail("spans", value, f'"all" or a non-empty array of print-span numbers '
                           f"in 1..{n - 1} (span j lies between units j and j+1)")
        bad = [v for v in value if not 1 <= v <= n - 1]
        if bad:
            raise sec.fail("spans", value, f"print-span numbers in 1..{n - 1} (span j lies "
                           "between units j and j+1; infeed and exit spans have pull rolls)",
                           f"found {bad[0]}")
        spans = tuple(sorted(set(value)))
    sub = _Section({k: v for k, v in sec.data.items() if k not in ("enabled", "spans")},
                   sec.file, sec.path, sec.title)
    params = _read_params(CoolingParams, sub)
    for j in spans:
        u = units[j - 1]
        # the compensator roll moves by dl/2 and must not reach the cooling roller
        gap = 2.0 * abs(params.position - u.compensator_fraction) * u.span_length
        if u.compensator_stroke >= gap:
            raise sec.fail("position", params.position,
                           f"a roller position whose distance from the compensator of span {j} "
                           f"(compensator_fraction {u.compensator_fraction:g}, stroke "
                           f"{u.compensator_stroke:g} m, span {u.span_length:.4g} m) exceeds "
                           f"half the stroke: 2 |position - compensator_fraction| l > stroke",
                           f"found a gap 2 |f_c - f| l = {gap:.4g} m")
    return Cooling(spans=spans, params=params)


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
    registration: RegistrationParams = field(default_factory=lambda: RegistrationParams())
    text_hash: str = field(default="", compare=False)
    #: driven cooling rollers in the print spans (``[cooling]``); None: none
    cooling: Cooling | None = None
    #: drive architecture; ``servo`` holds the servo parameters of an
    #: electronic line shaft (``None`` for the mechanical one)
    drive: DriveParams = MECHANICAL_DRIVE
    servo: ServoParams | None = None

    @property
    def electronic(self) -> bool:
        """Is the press on an electronic line shaft (``[drive] kind``)?"""
        return self.drive.kind == "electronic"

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
        """Raise :class:`PlantFileError` if ``speed`` [m/s] lies outside the
        plant's operating range ``[line] min_speed .. max_speed``."""
        lo, hi = self.line.min_speed, self.line.max_speed
        if not (lo <= speed <= hi * (1 + 1e-12)):
            raise PlantFileError(
                f"{self.source}: {what} {speed:g} m/s is outside the operating range "
                f"[{lo:g}, {hi:g}] m/s given by [line] min_speed/max_speed; choose a speed "
                "in that range or widen the range in the plant file"
            )

    def with_effect(self, effect_id: str, *, enabled: bool | None = None,
                    units: tuple[int, ...] | None = None, **params: Any) -> Plant:
        """A copy with one effect switched, moved or re-parametrised.

        Parameters
        ----------
        effect_id : str
            One of :data:`EFFECT_IDS`.
        enabled : bool, optional
            New switch; unchanged if ``None``.
        units : tuple of int, optional
            New set of units the effect acts at; unchanged if ``None``.
        **params
            New values of the effect's parameters (validated like the file's).

        Returns
        -------
        Plant
            A copy in which only that effect differs.

        Raises
        ------
        KeyError
            ``effect_id`` is not an effect.
        TypeError
            A parameter the effect does not have.
        PlantFileError
            A parameter value out of its physical range.
        """
        if effect_id not in self.effects:
            raise KeyError(f"unknown effect {effect_id!r}; known: {', '.join(self.effects)}")
        eff = self.effects[effect_id]
        new_params = eff.params
        if params:
            if new_params is None:
                raise TypeError(f"effect {effect_id} has no parameters; got {sorted(params)}")
            known = {f.name for f in dataclasses.fields(new_params)}
            unknown = sorted(set(params) - known)
            if unknown:
                raise TypeError(f"effect {effect_id} has no parameter {unknown[0]!r}; "
                                f"known: {', '.join(sorted(known))}")
            new_params = replace(new_params, **params)
        if units is not None:
            units = tuple(sorted(set(units)))
            bad = [k for k in units if not 1 <= k <= self.n_units]
            if bad:
                raise ValueError(f"effect {effect_id}: units {bad} outside 1..{self.n_units}")
        new = replace(
            eff,
            enabled=eff.enabled if enabled is None else bool(enabled),
            units=eff.units if units is None else units,
            params=new_params,
        )
        effects = dict(self.effects)
        effects[effect_id] = new
        return replace(self, effects=effects)

    def with_units(self, **changes: Any) -> Plant:
        """A copy with the same change applied to every print unit (validated)."""
        return replace(self, units=tuple(replace(u, **changes) for u in self.units))

    def fingerprint(self) -> str:
        """A hash of every parameter value, the name and description included
        (for provenance, caches and the check that a gains file was designed
        on this plant).

        Where the plant came from (``source``) and how its file is written
        (``text_hash``: comments, order, spacing) are not parameters: a copy of
        the same press in another file has the same fingerprint.
        """
        values = dataclasses.astuple(replace(self, source="", text_hash=""))
        # a press without cooling rollers, or on a mechanical line shaft, hashes
        # as before those sections existed
        drop = set() if self.cooling is not None else {"cooling"}
        if not self.electronic:
            drop |= {"drive", "servo"}
        names = [f.name for f in dataclasses.fields(self)]
        values = tuple(v for n, v in zip(names, values, strict=True) if n not in drop)
        return hashlib.sha256(repr(values).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------
# A validating reader: every error names the file, the key and the value.
# --------------------------------------------------------------------------
class _Section:
    """One TOML table being read.

    ``path`` is the dotted key of the table (``"effects.web_slip"``,
    ``"units[1]"``; ``""`` at top level), ``title`` how a user finds it in the
    file (``"[line]"``), ``note`` an optional remark put after every key
    (``"(unit 2)"``).
    """

    def __init__(self, data: dict[str, Any], file: str, path: str, title: str,
                 note: str = ""):
        self.data = data
        self.file = file
        self.path = path
        self.title = title
        self.note = note

    def key(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, value: Any, expected: str, found: str = "",
             note: str | None = None) -> PlantFileError:
        note = self.note if note is None else note
        return PlantFileError(
            f"{self.file}: key '{self.key(key)}'{' ' + note if note else ''} = {show(value)}: "
            f"expected {expected}{', ' + found if found else ''}"
        )

    def missing(self, key: str, expected: str, hint: str = "") -> PlantFileError:
        where = f"{self.title} {self.note}" if self.note else self.title
        return PlantFileError(
            f"{self.file}: missing key '{self.key(key)}' in {where}: expected {expected}{hint}"
        )

    def check_keys(self, allowed: Iterable[str]) -> None:
        """Reject any key not in ``allowed``, suggesting the nearest one."""
        allowed = list(allowed)
        for key in self.data:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
                hint = f"did you mean '{close[0]}'? " if close else ""
                raise PlantFileError(
                    f"{self.file}: unknown key '{self.key(key)}' = {show(self.data[key])} "
                    f"in {self.title}: {hint}expected one of {', '.join(allowed)}"
                )

    def get(self, key: str, rule: Rule, hint: str = "") -> Any:
        """The validated value of ``key`` (or the rule's default)."""
        if key not in self.data:
            if rule.default is REQUIRED:
                raise self.missing(key, rule.expected(), hint)
            return rule.default
        value = self.data[key]
        found = rule.problem(value)
        if found is not None:
            raise self.fail(key, value, rule.expected(), found)
        if rule.plausible:  # a valid number, but for this unit? (one table: regctl.plausible)
            found = plausibility_problem(rule.plausible, value)
            if found is not None:
                raise self.fail(key, value, PLAUSIBLE[rule.plausible].expected(), found)
        return rule.convert(value)

    def section(self, key: str, *, required: bool = True) -> _Section:
        """The sub-table ``key`` (``[path.key]``)."""
        path = self.key(key)
        if key not in self.data:
            if required:
                raise PlantFileError(f"{self.file}: missing section [{path}]")
            return _Section({}, self.file, path, f"[{path}]")
        value = self.data[key]
        if not isinstance(value, dict):
            raise self.fail(key, value, f"a table [{path}]", f"found {toml_type(value)}")
        return _Section(value, self.file, path, f"[{path}]")


def _read_params(cls: type, sec: _Section, **fixed: Any) -> Any:
    """Read the ruled fields of ``cls`` from ``sec`` (all other keys are
    unknown), apply its cross-field rules and build it."""
    rules = rules_of(cls)
    sec.check_keys(rules)
    values = {key: sec.get(key, rule) for key, rule in rules.items() if key not in fixed}
    values.update(fixed)
    bad = cls._cross_check(values)
    if bad is not None:
        key, expected = bad
        raise sec.fail(key, values[key], expected)
    return cls(**values)


_UNIT_RULES = rules_of(UnitParams)
#: Keys a [unit_defaults] table may set (all but the identity of a unit).
_DEFAULTABLE = [k for k in _UNIT_RULES if k not in ("number", "label")]
#: Unit keys whose default comes from [effects.shaft_compliance].
_SHAFT_KEYS = ("shaft_stiffness", "gearbox_stiffness")

_TOP_KEYS = ("name", "description", "line", "web", "motor", "pull_rolls", "unit_defaults",
             "units", "effects", "sensor", "simulation", "registration", "cooling", "drive")


def _effect_keys(eid: str) -> list[str]:
    keys = ["enabled", "units"]
    if eid in _EFFECT_PARAMS:
        keys += list(rules_of(_EFFECT_PARAMS[eid]))
    if eid == "shaft_compliance":
        keys += list(_SHAFT_KEYS)
    return keys


def _read_unit(tab: _Section, defaults: _Section,
               shaft: dict[str, float]) -> UnitParams:
    """One [[units]] entry merged with [unit_defaults] (and the shaft
    stiffnesses of [effects.shaft_compliance])."""
    tab.check_keys(_UNIT_RULES)
    number = tab.get("number", _UNIT_RULES["number"])
    tab.note = f"(unit {number})"
    values: dict[str, Any] = {"number": number}
    origin: dict[str, _Section] = {}
    for key, rule in _UNIT_RULES.items():
        if key == "number":
            continue
        if key in tab.data:
            values[key], origin[key] = tab.get(key, rule), tab
        elif key in defaults.data:
            values[key], origin[key] = defaults.get(key, rule), defaults
        elif key in shaft:
            values[key] = shaft[key]
        elif key == "label":
            values[key] = f"u{number}"
        else:
            raise tab.missing(key, rule.expected(),
                              "; set it in this [[units]] entry or in [unit_defaults]")
    bad = UnitParams._cross_check(values)
    if bad is not None:
        key, expected = bad
        src = origin.get(key, tab)
        note = tab.note if src is tab else f"(default used by unit {number})"
        raise src.fail(key, values[key], expected, note=note)
    span = values["span_repeats"] * 2.0 * math.pi * values["cylinder_radius"]
    if plausibility_problem("span_length", span) is not None:
        src = origin.get("span_repeats", tab)
        note = tab.note if src is tab else f"(default used by unit {number})"
        raise src.fail("span_repeats", values["span_repeats"],
                       f"a span (span_repeats x 2 pi cylinder_radius = {span:.4g} m) that is "
                       + PLAUSIBLE["span_length"].expected(),
                       f"found {span:.4g} m: check span_repeats and cylinder_radius",
                       note=note)
    return UnitParams(**values)


def _read_units(top: _Section, defaults: _Section, shaft: dict[str, float]
                ) -> tuple[UnitParams, ...]:
    file = top.file
    items = top.data.get("units")
    if items is None:
        raise PlantFileError(
            f"{file}: missing [[units]]: expected an array of at least two [[units]] tables "
            "(one per print unit)")
    if not isinstance(items, list):
        raise top.fail("units", items, "an array of tables [[units]] (one per print unit)",
                       f"found {toml_type(items)}; write [[units]], not [units]")
    if len(items) < 2:
        raise PlantFileError(
            f"{file}: key 'units' has {len(items)} [[units]] "
            f"entr{'y' if len(items) == 1 else 'ies'}: expected at least 2 print units "
            "(registration is colour k against colour k-1)")
    units = []
    for i, item in enumerate(items):
        path = f"units[{i}]"
        if not isinstance(item, dict):
            raise top.fail(path, item, "a [[units]] table", f"found {toml_type(item)}")
        tab = _Section(item, file, path, f"[[units]] entry {path}")
        units.append(_read_unit(tab, defaults, shaft))
    _check_numbers_and_tree(units, file)
    return tuple(sorted(units, key=lambda u: u.number))


def _check_numbers_and_tree(units: list[UnitParams], file: str) -> None:
    """Unit numbers are 1..N exactly once; ``parent`` keys form a tree rooted
    at the motor (0); labels are unique."""
    n = len(units)
    first: dict[int, int] = {}
    for i, u in enumerate(units):
        if u.number > n:
            raise PlantFileError(
                f"{file}: key 'units[{i}].number' = {u.number}: expected a unit number in "
                f"1..{n} (the {n} [[units]] entries are numbered 1..{n} along the web)")
        if u.number in first:
            raise PlantFileError(
                f"{file}: key 'units[{i}].number' = {u.number}: duplicate unit number, "
                f"already used by units[{first[u.number]}]; expected each of 1..{n} once")
        first[u.number] = i
    labels: dict[str, int] = {}
    for i, u in enumerate(units):
        if u.label in labels:
            raise PlantFileError(
                f"{file}: key 'units[{i}].label' (unit {u.number}) = {u.label!r}: "
                f"duplicate label, already used by units[{labels[u.label]}]; "
                "expected a label no other unit has")
        labels[u.label] = i
    parent = {u.number: u.parent for u in units}
    for i, u in enumerate(units):
        if u.parent == u.number:
            raise PlantFileError(
                f"{file}: key 'units[{i}].parent' (unit {u.number}) = {u.parent}: a unit "
                f"cannot hang from itself; expected 0 (the motor) or another unit's number")
        if u.parent != 0 and u.parent not in parent:
            raise PlantFileError(
                f"{file}: key 'units[{i}].parent' (unit {u.number}) = {u.parent}: no such "
                f"unit; expected 0 (the motor) or a unit number in 1..{n}")
    for i, u in enumerate(units):
        path, k = [u.number], u.parent
        while k != 0:
            if k in path:
                cycle = " -> ".join(str(j) for j in path[path.index(k):] + [k])
                raise PlantFileError(
                    f"{file}: key 'units[{i}].parent' (unit {u.number}) = {u.parent}: the "
                    f"shaft topology has a cycle {cycle} that never reaches the motor; "
                    "expected a tree: every chain of 'parent' keys must end at 0 (the motor)")
            path.append(k)
            k = parent[k]


def _unit_list(sec: _Section, n: int) -> tuple[int, ...]:
    value = sec.data.get("units", "all")
    if value == "all":
        return tuple(range(1, n + 1))
    if not isinstance(value, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in value
    ):
        raise sec.fail("units", value, f'"all" or an array of unit numbers in 1..{n}')
    bad = [v for v in value if not 1 <= v <= n]
    if bad:
        raise sec.fail("units", value, f"unit numbers in 1..{n}", f"found {bad[0]}")
    return tuple(sorted(set(value)))


def _read_effect(sec: _Section, eid: str, n: int) -> Effect:
    enabled = sec.get("enabled", Rule(bool))
    units = _unit_list(sec, n)
    if eid == "shaft_compliance" and units != tuple(range(1, n + 1)):
        raise sec.fail("units", sec.data["units"],
                       '"all" (the compliant line shaft is one drive train; switch it off '
                       "with enabled = false for a rigid one)")
    params = None
    if eid in _EFFECT_PARAMS:
        sub = _Section({k: v for k, v in sec.data.items() if k not in ("enabled", "units")},
                       sec.file, sec.path, sec.title)
        params = _read_params(_EFFECT_PARAMS[eid], sub)
    return Effect(id=eid, enabled=enabled, units=units, params=params)


def _read_drive(sec: _Section, effects: dict[str, Effect], effect_secs: dict[str, _Section]
                ) -> tuple[DriveParams, ServoParams | None]:
    """The ``[drive]`` section: kind and actuator, and the servos of an
    electronic line shaft (all their keys required; none allowed otherwise)."""
    rules = rules_of(DriveParams)
    servo_rules = rules_of(ServoParams)
    sec.check_keys(list(rules) + list(servo_rules))
    kind = sec.get("kind", rules["kind"])
    if kind == "mechanical":
        for key in servo_rules:
            if key in sec.data:
                raise sec.fail(key, sec.data[key], "no servo parameter with kind = "
                               "'mechanical' (they describe an electronic line shaft: "
                               "set kind = 'electronic' or remove the key)")
        return _read_params(DriveParams, sec), None
    drive = _read_params(DriveParams, _Section(
        {k: v for k, v in sec.data.items() if k in rules}, sec.file, sec.path, sec.title))
    servo = _read_params(ServoParams, _Section(
        {k: v for k, v in sec.data.items() if k in servo_rules}, sec.file, sec.path,
        sec.title))
    if effects["shaft_compliance"].enabled:
        raise effect_secs["shaft_compliance"].fail(
            "enabled", True, "false with [drive] kind = 'electronic' (an electronic line "
            "shaft has no line shaft and no cylinder gearbox to wind up)")
    if drive.actuator == "phase" and effects["compensator_span_change"].enabled:
        raise effect_secs["compensator_span_change"].fail(
            "enabled", True, "false with [drive] actuator = 'phase' (the compensator rolls "
            "are held still; the phase of the cylinder corrects the register)")
    return drive, servo


def _check_strain(line: LineParams, web: WebParams, file: str) -> None:
    """Every tension set-point gives an elastic strain -1 < T/EA < MAX_STRAIN."""
    ea = web.stiffness
    for key in ("infeed_tension", "exit_tension", "upstream_tension"):
        tension = getattr(line, key)
        strain = tension / ea
        if not -1.0 < strain < MAX_STRAIN:
            raise PlantFileError(
                f"{file}: key 'line.{key}' = {show(tension)}: gives strain T/EA = "
                f"{strain:.3g} with EA = web.modulus * web.width * web.thickness = "
                f"{ea:.4g} N; expected a strain in (-1, {MAX_STRAIN:g}) (elastic web, "
                "eq 3-4): check the tension and the web modulus and section")


def parse_plant(data: dict[str, Any], source: str, text_hash: str = "") -> Plant:
    """Validate a parsed TOML document and build a :class:`Plant`.

    Parameters
    ----------
    data : dict
        The document as :func:`tomllib.loads` returns it.
    source : str
        Where it came from; every error message starts with it.
    text_hash : str
        SHA-256 of the file text (provenance).

    Returns
    -------
    Plant

    Raises
    ------
    PlantFileError
        A key is unknown or missing, a value has the wrong type or is
        non-physical, or the shaft topology is not a tree.
    """
    top = _Section(data, source, "", "the top level")
    top.check_keys(_TOP_KEYS)
    name = top.get("name", Rule(str))
    if not name.strip():
        raise top.fail("name", name, "a non-empty press name")
    description = top.get("description", Rule(str, default=""))

    line = _read_params(LineParams, top.section("line"))
    web = _read_params(WebParams, top.section("web"))
    _check_strain(line, web, source)
    motor = _read_params(MotorParams, top.section("motor"))
    pull = _read_params(PullRollParams, top.section("pull_rolls"))

    effects_tab = top.section("effects")
    effects_tab.check_keys(EFFECT_IDS)
    sections = {eid: effects_tab.section(eid) for eid in EFFECT_IDS}
    for eid, sec in sections.items():
        sec.check_keys(_effect_keys(eid))
    shaft_sec = sections["shaft_compliance"]
    shaft = {key: shaft_sec.get(key, _UNIT_RULES[key]) for key in _SHAFT_KEYS}

    defaults = top.section("unit_defaults", required=False)
    defaults.check_keys(_DEFAULTABLE)
    for key in defaults.data:
        defaults.get(key, _UNIT_RULES[key])
    units = _read_units(top, defaults, shaft)
    n = len(units)

    effects = {eid: _read_effect(sections[eid], eid, n) for eid in EFFECT_IDS}
    ecc = effects["cylinder_eccentricity"]
    r_min = min(units[k - 1].cylinder_radius for k in ecc.units) if ecc.units else math.inf
    if ecc.params.runout >= r_min:
        raise sections["cylinder_eccentricity"].fail(
            "runout", ecc.params.runout,
            f"a runout smaller than the cylinder radius {r_min:g} m of the units it acts at")

    sensor = _read_params(SensorParams, top.section("sensor"))
    sim = _read_params(SimulationParams, top.section("simulation"))
    registration = _read_params(RegistrationParams, top.section("registration", required=False))
    cooling = _read_cooling(top, units)
    drive, servo = _read_drive(top.section("drive", required=False), effects, sections)
    return Plant(name=name, description=description, source=source, line=line, web=web,
                 motor=motor, pull_rolls=pull, units=units, effects=effects,
                 sensor=sensor, simulation=sim, registration=registration,
                 text_hash=text_hash, cooling=cooling, drive=drive, servo=servo)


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
        The file is missing, unreadable, not TOML, or a field is wrong.

    Examples
    --------
    >>> plant = load_plant("press2")
    >>> plant.n_units
    2
    """
    if path is None:
        path = DEFAULT_PLANT
    p = Path(path)
    if not p.exists() and p.suffix == "" and str(path) in embedded_plants():
        text = resources.files("regctl.data").joinpath(f"{path}.toml").read_text("utf-8")
        source = f"<embedded {path}>"
    else:
        if not p.is_file():
            raise PlantFileError(
                f"{path}: no such plant file (embedded presses: "
                f"{', '.join(embedded_plants())})"
            )
        source = str(p)
        try:
            text = p.read_text(encoding="utf-8-sig")  # a leading BOM is not TOML
        except UnicodeDecodeError as err:
            raise PlantFileError(f"{source}: not UTF-8 text ({err}); a plant file is TOML"
                                 ) from err
        except OSError as err:
            raise PlantFileError(f"{source}: cannot read the plant file: {err}") from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise PlantFileError(f"{source}: not valid TOML: {err}") from err
    digest = hashlib.sha256(text.encode()).hexdigest()
    return parse_plant(data, source, digest)


def embedded_plants() -> list[str]:
    """Names of the presses shipped inside the package.

    Returns
    -------
    list of str
        E.g. ``["press2", "press8"]``.
    """
    files = resources.files("regctl.data")
    return sorted(f.name[:-5] for f in files.iterdir() if f.name.endswith(".toml"))
