"""Plant parameters that ``regctl identify`` can estimate and ``regctl experiment``
designs for: how each is read from and written into a :class:`~regctl.plant.Plant`
and into its TOML file.

A parameter is one number of the plant file, applied press-wide where the file
has one value per unit (``cylinder_damping`` moves every unit's bearing
damping together).  Estimation works on log(value / prior), so every
parameter is positive and the Jacobian columns are relative sensitivities.

Each entry also says which experiment separates it from the parameters it is
typically confounded with (``separated_by``): the identifiability analysis
quotes it when the data cannot tell them apart.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from .plant import Plant


@dataclass(frozen=True)
class ParamSpec:
    """One identifiable plant parameter.

    Attributes
    ----------
    name : str
        Name on the command line and in ``identification.json``.
    unit : str
        SI unit.
    description : str
    get : callable
        ``Plant -> float``.
    set : callable
        ``(Plant, float) -> Plant``.
    edits : callable
        ``(Plant, float) -> list of (section, key, value)`` for
        :func:`regctl.diagnose.plantfile.apply_edits`.
    separated_by : str
        The experiment that makes it identifiable against its usual partners.
    """

    name: str
    unit: str
    description: str
    get: Callable[[Plant], float]
    set: Callable[[Plant, float], Plant]
    edits: Callable[[Plant, float], list[tuple[str, str, Any]]]
    separated_by: str


def _units_key(key: str) -> tuple[Callable, Callable, Callable]:
    def get(p: Plant) -> float:
        return float(getattr(p.units[0], key))

    def set_(p: Plant, v: float) -> Plant:
        return p.with_units(**{key: float(v)})

    def edits(p: Plant, v: float) -> list[tuple[str, str, Any]]:
        return [("unit_defaults", key, float(v))]

    return get, set_, edits


def _shaft_key(key: str) -> tuple[Callable, Callable, Callable]:
    get, set_, _ = _units_key(key)

    def edits(p: Plant, v: float) -> list[tuple[str, str, Any]]:
        return [("effects.shaft_compliance", key, float(v))]

    return get, set_, edits


def _section_key(section: str, key: str) -> tuple[Callable, Callable, Callable]:
    def get(p: Plant) -> float:
        return float(getattr(getattr(p, section), key))

    def set_(p: Plant, v: float) -> Plant:
        return replace(p, **{section: replace(getattr(p, section), **{key: float(v)})})

    def edits(p: Plant, v: float) -> list[tuple[str, str, Any]]:
        return [(section, key, float(v))]

    return get, set_, edits


def _effect_key(eid: str, key: str) -> tuple[Callable, Callable, Callable]:
    def get(p: Plant) -> float:
        return float(getattr(p.effect(eid).params, key))

    def set_(p: Plant, v: float) -> Plant:
        return p.with_effect(eid, **{key: float(v)})

    def edits(p: Plant, v: float) -> list[tuple[str, str, Any]]:
        return [(f"effects.{eid}", key, float(v))]

    return get, set_, edits


def _ea() -> tuple[Callable, Callable, Callable]:
    def get(p: Plant) -> float:
        return float(p.web.modulus * p.web.width * p.web.thickness)

    def set_(p: Plant, v: float) -> Plant:
        return replace(p, web=replace(p.web, modulus=float(v) / (p.web.width * p.web.thickness)))

    def edits(p: Plant, v: float) -> list[tuple[str, str, Any]]:
        return [("web", "modulus", float(v) / (p.web.width * p.web.thickness))]

    return get, set_, edits


_TENSION_DYNAMICS = ("compensator excitation from 0.05 Hz to the compensator bandwidth: the "
                     "tension response to a span-length change sets E A, its roll-off the "
                     "servo bandwidth")
_SHAFT = ("a torque or line-speed step (or compensator excitation near the shaft's torsional "
          "modes, tens of Hz): below them only the series compliance of shaft and gearbox, "
          "1/K_shaft + 1/K_gearbox, moves the register")

#: Every parameter ``--parameters`` accepts.
PARAMETERS: dict[str, ParamSpec] = {s.name: s for s in (
    ParamSpec("web_EA", "N", "web modulus x cross-section E A (written as [web] modulus)",
              *_ea(), _TENSION_DYNAMICS),
    ParamSpec("compensator_bandwidth", "rad/s", "compensator position-servo bandwidth "
              "(every unit)", *_units_key("compensator_bandwidth"),
              "compensator excitation at and above the servo bandwidth, with the commands "
              "u_k logged"),
    ParamSpec("cylinder_damping", "N m s/rad", "print-cylinder bearing and ink friction "
              "(every unit)", *_units_key("cylinder_damping"),
              "a line-speed step or slow speed ramp (friction torque is what the drive "
              "sees against speed)"),
    ParamSpec("station_damping", "N m s/rad", "shaft-station bearing and gear losses "
              "(every unit)", *_units_key("station_damping"),
              "a line-speed step (the same torque path as cylinder_damping)"),
    ParamSpec("shaft_stiffness", "N m/rad", "line-shaft segment stiffness (every unit)",
              *_shaft_key("shaft_stiffness"), _SHAFT),
    ParamSpec("gearbox_stiffness", "N m/rad", "cylinder-side gearbox stiffness (every unit)",
              *_shaft_key("gearbox_stiffness"), _SHAFT),
    ParamSpec("nip_force", "N", "impression nip force (every unit)", *_units_key("nip_force"),
              "tension transients large enough to approach slip (nip force matters only "
              "through slip)"),
    ParamSpec("exit_span_length", "m", "effective length of the exit span (pull roll 4)",
              *_section_key("pull_rolls", "exit_span_length"),
              "an exit-tension set-point step (the span's transport lag)"),
    ParamSpec("infeed_span_length", "m", "effective length of the infeed span",
              *_section_key("pull_rolls", "infeed_span_length"),
              "an infeed-tension set-point step"),
    ParamSpec("tension_bandwidth", "rad/s", "pull-roll load-cell tension-loop bandwidth",
              *_section_key("pull_rolls", "tension_bandwidth"),
              "a tension set-point step (the loop's closed-loop response)"),
    ParamSpec("blade_load", "N", "doctor-blade contact load", *_effect_key("doctor_blade",
                                                                          "blade_load"),
              "a record of several crank cycles at two line speeds"),
    ParamSpec("blade_friction", "1", "doctor-blade friction coefficient",
              *_effect_key("doctor_blade", "blade_friction"),
              "a record of several crank cycles at two line speeds (blade_load and "
              "blade_friction enter as their product at one speed)"),
    ParamSpec("load_gradient", "1/m", "doctor-blade load gradient along its traverse",
              *_effect_key("doctor_blade", "load_gradient"),
              "a record of several crank cycles"),
)}

#: Estimated from the residuals of the fit, not by least squares.
NOISE_PARAMETERS = ("tension_noise", "mark_noise")

#: Default set: the numbers users rarely know and that compensator excitation
#: with register and tension records identifies with intervals that hold (the
#: shaft stiffnesses need excitation above 0.5 Hz or a drive-side step;
#: ``exit_span_length`` is biased 3-9 % by the imposed, noisy T_0, see
#: :class:`regctl.identify.CommandDriver`).
DEFAULT_PARAMETERS = ("web_EA", "compensator_bandwidth", "tension_bandwidth")


def parse_parameters(names: str | None) -> tuple[str, ...]:
    """Names from ``--parameters`` (comma-separated), checked.

    Raises
    ------
    ValueError
        An unknown or repeated name (the message lists the known ones).
    """
    if names is None:
        return DEFAULT_PARAMETERS
    out = [n.strip() for n in names.split(",") if n.strip()]
    if not out:
        raise ValueError("--parameters: expected a comma-separated list of parameter names, "
                         f"found none; known: {', '.join(PARAMETERS)}")
    for n in out:
        if n in NOISE_PARAMETERS:
            raise ValueError(f"--parameters: '{n}' is always estimated (from the residuals "
                             "of the fit); leave it out of --parameters")
        if n not in PARAMETERS:
            raise ValueError(f"--parameters: unknown parameter '{n}'; known: "
                             f"{', '.join(PARAMETERS)}")
    dup = sorted({n for n in out if out.count(n) > 1})
    if dup:
        raise ValueError(f"--parameters: '{dup[0]}' given twice")
    return tuple(out)


def apply(plant: Plant, values: dict[str, float]) -> Plant:
    """``plant`` with the named parameters set."""
    for name, v in values.items():
        plant = PARAMETERS[name].set(plant, v)
    return plant
