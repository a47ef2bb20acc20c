"""Controller design specifications (``designs/*.toml``).

A design file states the strategy, the speed grid it is scheduled over, the
robustness targets every grid speed must meet, and the strategy's own
weights.  Loading validates every key: unknown keys, wrong types and
non-physical values raise :class:`DesignFileError` naming the file, the key,
the value and what was expected.

Example (``designs/pid.toml``)::

    [design]
    name = "pid"
    strategy = "pid"
    speeds = [0.6, 0.9, 1.2, 1.5]     # m/s
    [robustness]
    ms_max = 1.6
    pm_min = 45.0                     # deg
    gm_min = 2.0
    dm_min = 0.5                      # s
    [pid]
    derivative = false
"""

from __future__ import annotations

import difflib
import hashlib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import RegctlError
from ..plausible import PLAUSIBLE, plausibility_problem

STRATEGIES = ("pid", "smith", "lqr", "mpc", "pid_resonant")


class DesignFileError(RegctlError, ValueError):
    """A design specification file is malformed or asks for the impossible."""


@dataclass(frozen=True)
class Robustness:
    """Targets every design must meet at every grid speed (loop-at-a-time)."""

    ms_max: float = 1.7  #: maximum sensitivity
    pm_min: float = 40.0  #: deg
    gm_min: float = 2.0  #: factor
    dm_min: float = 0.0  #: s, delay margin with the exact delays


@dataclass(frozen=True)
class DesignSpec:
    """A validated design specification."""

    name: str
    strategy: str
    description: str
    speeds: tuple[float, ...]  #: m/s
    robustness: Robustness
    options: dict[str, Any] = field(default_factory=dict)  #: strategy section
    #: the file as the user named it (``<embedded NAME>`` for a design shipped with regctl)
    source: str = "<memory>"
    #: SHA-256 of the file's bytes as loaded ("" for a specification built in memory)
    sha256: str = ""


#: Most register samples per repeat a ramp plan may bound (``ramp_plan_points``;
#: regctl.design.ramp_plan): the plants' state and the programme's rows grow
#: with it (press8: 4 points gave what 2 give, in twice the time)
MAX_PLAN_POINTS = 4
#: Kalman filter of the coupled designs (regctl.design.coupled), LQR and MPC alike
_ESTIMATOR_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "use_tensions": (bool, True, "Kalman filter uses the load cells"),
    "blade_model": (bool, True, "Kalman filter models the doctor-blade harmonics"),
    "blade_damping": (float, 0.9995, "per-repeat pole radius of the blade oscillators, < 1"),
}
#: Line-speed preview of the coupled designs (regctl.design.coupled)
_LINE_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "line_preview": (bool, False, "line speed and the drive's coming accelerations as known "
                     "inputs (preview)"),
    "preview_repeats": (int, 2, "repeats of the drive's acceleration previewed, >= 1"),
}
#: Keys that regctl had and replaced: key -> what to write instead
_REPLACED = {
    "line_feedforward": "line_preview = true (the line speed as a known input, with the "
                        "drive's ramp previewed; see designs/mpc_preview.toml)",
    "line_rate_pole": "line_preview = true and preview_repeats (the drive's accelerations "
                      "are known, not modelled)",
}

#: Feed-forward plan over the drive's ramps (regctl.design.ramp_plan)
_PLAN_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "ramp_plan": (bool, False, "plan the commands over each ramp the drive announces "
                  "(two degrees of freedom)"),
    "ramp_plan_travel": (float, 0.03, "weight of the plan's command travel against its "
                         "peak register error"),
    "ramp_plan_latency": (float, 0.0, "s from the drive's request (or announcement) until the "
                          "plan's commands start (0: the drive starts its ramp once the "
                          "plan is in)"),
    "ramp_plan_points": (int, 1, "register samples per repeat the plan bounds: 1 (the knots), "
                         "2 (also half-way between them), up to 4"),
}

#: The per-unit designs' bound on their sensitivity at the doctor blades' lines
_BLADE_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "blade_sensitivity_max": (float, 0.0, "largest |S| at the doctor blades' fundamental and "
                              "second harmonic (0: no bound)"),
}

#: What the per-unit loops are tuned for (regctl.design.variance)
_OBJECTIVE_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "objective": (str, "migo", "'migo' (largest integral gain: step loads), 'variance' or "
                  "'peak' (least predicted register error under the press's disturbance "
                  "model, on the coupled plant)"),
    "tension_noise_rms": (float, 0.01, "relative RMS of the infeed tension noise in the "
                          "disturbance model of objective 'variance' / 'peak'"),
}

#: Crank-synchronous feed-forward of the blades' lines, any strategy
#: (regctl.design.crankff)
_FF_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "crank_ff": (bool, False, "add crank-synchronous feed-forward of the doctor blades' lines, "
                 "adapted online (normalised LMS on each colour's marks)"),
    "crank_ff_harmonics": (int, 2, "harmonics of the crank fed forward, 1 to 4"),
    "crank_ff_step": (float, 0.02, "LMS step: fraction of a line removed per mark, in (0, 0.5]; "
                      "0 keeps the model's weights"),
    "crank_ff_max": (float, 0.5e-3, "m, largest amplitude of one harmonic's feed-forward"),
}

#: Decoupling of each per-unit loop from the compensator upstream of it
#: (regctl.design.decouple)
_DECOUPLE_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "decouple": (bool, False, "feed compensator k's command forward into loop k+1 (an FIR "
                 "filter per loop that cancels the channel u_k -> e_{k+1})"),
    "decouple_taps": (int, 8, "taps of each decoupling filter, 1 to 10 (repeats)"),
}

#: How the coupled designs' commands move between repeats (regctl.design.coupled)
_HOLD_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "command_hold": (str, "ramp", "'ramp' (knot to knot over a repeat) or 'step' (held)"),
}
#: Allowed values of the string options
_CHOICES = {"command_hold": ("step", "ramp"), "objective": ("migo", "variance", "peak")}

_OPTIONS: dict[str, dict[str, tuple[type, Any, str]]] = {
    # key: (type, default, doc/unit)
    "pid": {"derivative": (bool, False, "search derivative action too"),
            **_BLADE_OPTIONS, **_OBJECTIVE_OPTIONS, **_FF_OPTIONS, **_DECOUPLE_OPTIONS},
    "smith": {
        "delay_mismatch": (float, 0.1, "relative line-speed estimate error to report"),
        **_BLADE_OPTIONS, **_OBJECTIVE_OPTIONS, **_FF_OPTIONS, **_DECOUPLE_OPTIONS,
    },
    "pid_resonant": {
        **_BLADE_OPTIONS,
        "frequency_error": (float, 0.1, "relative error of the resonators' frequency (line-speed "
                            "estimate) the design averages its predicted error over, < 0.5"),
        "harmonic_fraction": (float, 0.1, "a harmonic of the crank gets a resonator when its "
                              "open-loop amplitude is at least this fraction of the "
                              "fundamental's"),
        **_FF_OPTIONS,
        **_DECOUPLE_OPTIONS,
    },
    "lqr": {
        "q_error": (float, 1.0, "weight on e^2"),
        "q_integral": (float, 0.02, "weight on the integral of e"),
        "r_input": (float, 1e-4, "weight on u^2"),
        "r_rate": (float, 0.3, "weight on du^2"),
        **_ESTIMATOR_OPTIONS,
        **_LINE_OPTIONS,
        **_PLAN_OPTIONS,
        **_HOLD_OPTIONS,
        **_FF_OPTIONS,
    },
    "mpc": {
        "horizon": (int, 0, "samples; 0 = twice the largest delay"),
        "q_error": (float, 1.0, "weight on e^2"),
        "q_integral": (float, 0.02, "weight on the integral of e"),
        "r_input": (float, 1e-4, "weight on u^2"),
        "r_rate": (float, 0.3, "weight on du^2"),
        "soft_penalty": (float, 1e3, "weight on the soft-constraint slack"),
        "e_max": (float, 100e-6, "m, soft register tolerance"),
        **_ESTIMATOR_OPTIONS,
        **_LINE_OPTIONS,
        **_PLAN_OPTIONS,
        **_HOLD_OPTIONS,
        **_FF_OPTIONS,
    },
}


def _fail(file: str, key: str, value: Any, expected: str) -> DesignFileError:
    return DesignFileError(f"{file}: key '{key}' = {value!r}: expected {expected}")


def _check_keys(file: str, section: str, data: dict, allowed) -> None:
    for key in data:
        name = f"{section}.{key}" if section else key
        if key not in allowed and key in _REPLACED and "line_preview" in allowed:
            raise DesignFileError(f"{file}: key '{name}' is no longer read; write "
                                  f"{_REPLACED[key]}")
        if key not in allowed:
            near = difflib.get_close_matches(key, list(allowed), n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            where = f"in [{section}]" if section else "at the top level (tables)"
            raise DesignFileError(
                f"{file}: unknown key '{name}' {where}{hint}; known keys: "
                f"{', '.join(sorted(allowed))}")


def _plausible(file: str, key: str, value: float, quantity: str) -> float:
    """``value`` if plausible for ``quantity`` (:data:`regctl.plausible.PLAUSIBLE`)."""
    found = plausibility_problem(quantity, value)
    if found is not None:
        raise DesignFileError(f"{file}: key '{key}' = {value!r}: expected "
                              f"{PLAUSIBLE[quantity].expected()}, {found}")
    return value


def _number(file: str, key: str, v: Any, *, positive: bool = False, lo: float | None = None
            ) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _fail(file, key, v, "a number")
    v = float(v)
    if positive and v <= 0:
        raise _fail(file, key, v, "a positive number")
    if lo is not None and v < lo:
        raise _fail(file, key, v, f"a number >= {lo}")
    return v


def parse_design(data: dict, source: str, sha256: str = "") -> DesignSpec:
    """Validate a parsed design TOML document.

    Parameters
    ----------
    data : dict
        The parsed TOML document.
    source : str
        Name of the file in messages and provenance.
    sha256 : str, optional
        SHA-256 of the file's bytes, recorded in the specification.

    Returns
    -------
    DesignSpec
        The validated specification.
    """
    design_keys = {"name", "strategy", "description", "speeds"}
    if "design" not in data:
        loose = sorted(k for k in data if k in design_keys)
        raise DesignFileError(
            f"{source}: missing table [design]: expected a [design] table with strategy, "
            "name and speeds" + (f"; found {', '.join(loose)} at the top level: put them "
                                 "under a [design] header" if loose else ""))
    _check_keys(source, "", data, {"design", "robustness", *STRATEGIES})
    if not isinstance(data["design"], dict):
        raise _fail(source, "design", data["design"],
                    "a table [design] (strategy, name, speeds)")
    d = data["design"]
    _check_keys(source, "design", d, {"name", "strategy", "description", "speeds"})
    strategy = d.get("strategy")
    if strategy not in STRATEGIES:
        raise _fail(source, "design.strategy", strategy, f"one of {', '.join(STRATEGIES)}")
    name = d.get("name", strategy)
    if not isinstance(name, str) or not name:
        raise _fail(source, "design.name", name, "a non-empty string")
    speeds = d.get("speeds")
    if not isinstance(speeds, list) or not speeds:
        raise _fail(source, "design.speeds", speeds, "a non-empty list of line speeds [m/s]")
    sp = tuple(_plausible(source, "design.speeds",
                          _number(source, "design.speeds", v, positive=True), "line_speed")
               for v in speeds)
    if list(sp) != sorted(set(sp)):
        raise _fail(source, "design.speeds", speeds, "strictly increasing speeds [m/s]")
    rob = data.get("robustness", {})
    if not isinstance(rob, dict):
        raise _fail(source, "robustness", rob, "a table")
    _check_keys(source, "robustness", rob, {"ms_max", "pm_min", "gm_min", "dm_min"})
    r = Robustness(
        ms_max=_number(source, "robustness.ms_max", rob.get("ms_max", 1.7), lo=1.0),
        pm_min=_plausible(source, "robustness.pm_min",
                          _number(source, "robustness.pm_min", rob.get("pm_min", 40.0), lo=0.0),
                          "phase_margin"),
        gm_min=_number(source, "robustness.gm_min", rob.get("gm_min", 2.0), lo=1.0),
        dm_min=_number(source, "robustness.dm_min", rob.get("dm_min", 0.0), lo=0.0),
    )
    for other in STRATEGIES:
        if other != strategy and other in data:
            raise DesignFileError(f"{source}: section [{other}] does not belong to a "
                                  f"'{strategy}' design; remove it or change design.strategy")
    opts_in = data.get(strategy, {})
    if not isinstance(opts_in, dict):
        raise _fail(source, strategy, opts_in, "a table")
    known = _OPTIONS[strategy]
    _check_keys(source, strategy, opts_in, known)
    options: dict[str, Any] = {}
    for key, (kind, default, _doc) in known.items():
        v = opts_in.get(key, default)
        if kind is bool:
            if not isinstance(v, bool):
                raise _fail(source, f"{strategy}.{key}", v, "true or false")
        elif kind is str:
            if v not in _CHOICES[key]:
                raise _fail(source, f"{strategy}.{key}", v,
                            "one of " + ", ".join(repr(c) for c in _CHOICES[key]))
        elif kind is int:
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise _fail(source, f"{strategy}.{key}", v, "an integer >= 0")
        else:
            v = _number(source, f"{strategy}.{key}", v, lo=0.0)
        options[key] = v
    if not options.get("frequency_error", 0.0) < 0.5:
        raise _fail(source, f"{strategy}.frequency_error", options["frequency_error"],
                    "a relative error in [0, 0.5)")
    if options.get("harmonic_fraction", 0.0) == 0.0 and "harmonic_fraction" in options:
        raise _fail(source, f"{strategy}.harmonic_fraction", options["harmonic_fraction"],
                    "a fraction > 0 (a resonator on every harmonic, however small, "
                    "costs margin for nothing)")
    for key in ("blade_damping",):
        if key in options and not options[key] < 1.0:
            raise _fail(source, f"{strategy}.{key}", options[key], "a pole radius in [0, 1)")
    if options.get("ramp_plan") and options.get("line_preview"):
        raise DesignFileError(
            f"{source}: '{strategy}.ramp_plan' and '{strategy}.line_preview' both act on the "
            "drive's ramp (the plan in feed-forward, the preview in the feedback loop): set "
            "one of them to false")
    if not 1 <= options.get("ramp_plan_points", 1) <= MAX_PLAN_POINTS:
        raise _fail(source, f"{strategy}.ramp_plan_points", options["ramp_plan_points"],
                    f"an integer from 1 to {MAX_PLAN_POINTS}")
    if not 1 <= options.get("crank_ff_harmonics", 1) <= 4:
        raise _fail(source, f"{strategy}.crank_ff_harmonics", options["crank_ff_harmonics"],
                    "an integer from 1 to 4")
    if options.get("crank_ff") and options.get("blade_model"):
        raise DesignFileError(
            f"{source}: '{strategy}.crank_ff' and '{strategy}.blade_model' both act on the "
            "doctor blades' lines, and the Kalman filter's model does not know the feed-forward's "
            "commands, so the two fight (press8 at 1 m/s: LQG 2.3 um RMS alone, 6.9 um with "
            "both); set blade_model = false to use crank_ff")
    if not 1 <= options.get("decouple_taps", 1) <= 10:
        raise _fail(source, f"{strategy}.decouple_taps", options["decouple_taps"],
                    "an integer from 1 to 10 (a PLC holds at most 10 numbers per loop)")
    if not options.get("crank_ff_step", 0.0) <= 0.5:
        raise _fail(source, f"{strategy}.crank_ff_step", options["crank_ff_step"],
                    "a step in [0, 0.5] (fraction of a line removed per mark)")
    if "crank_ff_max" in options and not 0 < options["crank_ff_max"] <= 0.01:
        raise _fail(source, f"{strategy}.crank_ff_max", options["crank_ff_max"],
                    "an amplitude in (0, 0.01] m")
    if options.get("preview_repeats", 1) < 1:
        raise _fail(source, f"{strategy}.preview_repeats", options["preview_repeats"],
                    "an integer >= 1")
    return DesignSpec(name=name, strategy=strategy, description=str(d.get("description", "")),
                      speeds=sp, robustness=r, options=options, source=source,
                      sha256=sha256)


def load_design(path: str | Path, *, source: str | None = None) -> DesignSpec:
    """Load and validate a design file.

    Parameters
    ----------
    path : str or Path
        The design file.
    source : str, optional
        Its name in messages and provenance (default: ``path`` as given, not
        resolved, so that a gains file records the file as the user named it).

    Returns
    -------
    DesignSpec
        The validated specification, with the SHA-256 of the bytes read.

    Raises
    ------
    DesignFileError
        The file is missing, not UTF-8, not TOML, or not a valid design.
    """
    p = Path(path)
    name = source if source is not None else str(path)
    if not p.is_file():
        raise DesignFileError(f"{name}: no such design file")
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise DesignFileError(f"{name}: cannot read the design file: {err}") from err
    try:
        text = raw.decode("utf-8-sig")  # a BOM is not TOML
    except UnicodeDecodeError as err:
        raise DesignFileError(f"{name}: not UTF-8 text ({err}); a design file is TOML") from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise DesignFileError(f"{name}: not valid TOML: {err}") from err
    return parse_design(data, name, hashlib.sha256(raw).hexdigest())
