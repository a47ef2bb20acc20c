"""Operating scenarios: speed profile, disturbances and sensor conditions.

Built-in scenarios (selectable by name)
---------------------------------------
``steady``
    Nominal line speed, doctor blades running, nothing else (120 s).
``speed-ramp``
    40 % to 100 % of the plant's maximum line speed in 30 s, from t = 5 s
    (60 s).
``speed-ramp-announced``
    The same ramp, announced by the drive 5 s before it starts (its target,
    rate and start time: a PLC that holds the operator's new set-point); it
    is scored from the announcement (60 s).
``tension-step``
    +5 % infeed tension set-point at t = 10 s (60 s).
``tension-noise``
    Coloured (first-order, 0.2 Hz corner) infeed-tension fluctuation of 1 %
    RMS, seeded (120 s).
``splice``
    A new roll whose web modulus is 10 % lower reaches print cylinder 1 at
    t = 5 s and is carried through the press (60 s).
``mark-dropout``
    Nominal speed with 10 % of the register marks missing (60 s).

Users add their own in a TOML file, one table per scenario::

    [scenario.fast-ramp]
    description = "20 % to 90 % of max speed in 10 s"
    duration = 40.0        # s
    speed = 0.2            # fraction of max_speed at t = 0 (or "nominal")
    ramp = { start = 5.0, duration = 10.0, to = 0.9, notice = 3.0 }  # s, s, fraction, s
    tension_step = { time = 10.0, size = 0.05 }          # s, relative in (-1, 1]
    tension_noise = { rms = 0.01, corner = 0.2 }         # relative RMS, Hz
    splice = { time = 5.0, depth = 0.1 }                 # s, relative in [0, 1)
    mark_dropout = 0.1     # fraction of marks lost, in [0, 1)
    start = "registered"   # or "trim" (register zeroed at the t = 0 trim)

Every key but ``duration`` is optional (``ramp.start`` defaults to 0 s,
``ramp.notice`` to 0 s, ``tension_noise.corner`` to 0.2 Hz).  ``ramp.notice``
is how long before its start the drive announces the ramp (its target, rate
and start time, :class:`~regctl.controller.Observation`): a PLC that holds
the operator's new set-point that long before releasing the ramp.  0 (the
built-in ``speed-ramp``): a controller learns of the ramp when it starts.
Unknown keys, wrong types and values out of range raise
:class:`~regctl.errors.ScenarioError` naming the file, the key, the value and
what was expected.
"""

from __future__ import annotations

import difflib
import math
import numbers
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.signal import lfilter

from .errors import PlantFileError, ScenarioError
from .plant import MAX_STRAIN, Plant


class _Limit(NamedTuple):
    """Admissible range of a scenario number."""

    lo: float | None
    lo_open: bool
    hi: float | None
    hi_open: bool
    unit: str

    def ok(self, x: float) -> bool:
        if not math.isfinite(x):
            return False
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def expected(self) -> str:
        if self.lo is not None and self.hi is not None:
            rng = (f"in {'(' if self.lo_open else '['}{self.lo:g}, "
                   f"{self.hi:g}{')' if self.hi_open else ']'}")
        elif self.lo is not None:
            rng = f"{'>' if self.lo_open else '>='} {self.lo:g}"
        else:
            return f"a finite number [{self.unit}]"
        return f"a number {rng} [{self.unit}]"


#: Range of every numeric :class:`Scenario` field (one source for the file
#: reader and ``__post_init__``).
_LIMITS: dict[str, _Limit] = {
    "duration": _Limit(0.0, True, None, False, "s"),
    "speed": _Limit(0.0, True, None, False, "fraction of max_speed"),
    "ramp_start": _Limit(0.0, False, None, False, "s"),
    "ramp_duration": _Limit(0.0, True, None, False, "s"),
    "ramp_notice": _Limit(0.0, False, None, False, "s"),
    "ramp_to": _Limit(0.0, True, None, False, "fraction of max_speed"),
    "tension_step_time": _Limit(0.0, False, None, False, "s"),
    # above +100 % the number is more likely newtons or percent than a fraction
    "tension_step_size": _Limit(-1.0, True, 1.0, False,
                                "relative change of the set-point, 0.05 is +5 %"),
    # 5 sigma of a larger RMS would drive the tension set-point through zero
    "tension_noise_rms": _Limit(0.0, False, 0.2, True, "relative RMS of the set-point"),
    "tension_noise_corner": _Limit(0.0, True, None, False, "Hz"),
    "splice_time": _Limit(0.0, False, None, False, "s"),
    "splice_depth": _Limit(0.0, False, 1.0, True, "relative modulus drop"),
    "mark_dropout": _Limit(0.0, False, 1.0, True, "fraction of marks"),
}


#: How a run starts (the ``start`` key of a scenario; :meth:`Scenario.start`).
START_MODES = ("registered", "trim")


class DriveCommand(NamedTuple):
    """The drive's ramp generator as a controller sees it (SI)."""

    reference: float  #: its output, the line-speed reference now [m/s]
    target: float  #: the speed it is heading for [m/s] (the present one: no ramp asked)
    rate: float  #: magnitude of its rate [m/s^2]
    #: when the ramp towards ``target`` starts or started [s]; NaN: none announced
    ramp_start: float


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


@dataclass(frozen=True)
class Scenario:
    """One operating scenario.

    Speeds are fractions of the plant's ``max_speed`` (``speed = None``: the
    nominal speed), times in s, tension and modulus changes relative.
    Every value is checked on construction (:class:`ScenarioError`).
    """

    name: str
    description: str
    duration: float  #: s
    speed: float | None = None  #: initial speed fraction of max_speed; None = nominal
    ramp_start: float = 0.0  #: s
    ramp_duration: float = 0.0  #: s
    ramp_to: float | None = None  #: final fraction of max_speed; None = no ramp
    #: s: the drive announces the ramp this long before ``ramp_start``
    ramp_notice: float = 0.0
    tension_step_time: float = 0.0  #: s
    tension_step_size: float = 0.0  #: relative change of the infeed set-point
    tension_noise_rms: float = 0.0  #: relative RMS of the infeed set-point
    tension_noise_corner: float = 0.2  #: Hz
    splice_time: float | None = None  #: s, arrival of the splice at nip 1
    splice_depth: float = 0.0  #: relative drop of the web modulus
    mark_dropout: float = 0.0  #: fraction of register marks missing
    #: how the press starts: "registered" (the register trimmed to zero mean
    #: over a doctor-blade cycle, as an operator leaves it) or "trim" (zeroed
    #: at the t = 0 trim; the start before registered starts existed)
    start: str = "registered"
    #: the file the scenario was read from ("" for a built-in one): named in
    #: the messages of :meth:`check`, not a parameter of the run
    source: str = field(default="", compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.start not in START_MODES:
            raise ScenarioError(f"scenario {self.name}: start = {self.start!r}: expected one "
                                f"of {', '.join(repr(s) for s in START_MODES)}")
        for key, limit in _LIMITS.items():
            value = getattr(self, key)
            if value is None and key in ("speed", "ramp_to", "splice_time"):
                continue
            if key in ("ramp_start", "ramp_duration", "ramp_notice") and self.ramp_to is None:
                continue
            if not _is_number(value) or not limit.ok(float(value)):
                raise ScenarioError(
                    f"scenario {self.name}: {key} = {value!r}: expected {limit.expected()}")
        if self.ramp_to is not None and self.ramp_notice > self.ramp_start:
            raise ScenarioError(
                f"scenario {self.name}: ramp_notice = {self.ramp_notice!r} s: expected at most "
                f"ramp_start = {self.ramp_start!r} s (the drive announces the ramp within the run)")

    # ------------------------------------------------------------------
    def parameters(self) -> dict[str, float | None]:
        """Every field but the name and description, as the dataclass holds
        them (speeds as fractions of ``max_speed``, times in s; the units of
        each are in ``_LIMITS``): the provenance a result records."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name not in ("name", "description", "source")}

    def delayed(self, by: float) -> Scenario:
        """The same scenario with every event ``by`` seconds later and the
        duration ``by`` seconds longer (a warm-up at the initial conditions)."""
        by = float(by)
        return replace(
            self, duration=self.duration + by,
            ramp_start=self.ramp_start + by if self.ramp_to is not None else self.ramp_start,
            tension_step_time=self.tension_step_time + by,
            splice_time=None if self.splice_time is None else self.splice_time + by)

    def initial_speed(self, plant: Plant) -> float:
        """Line speed at t = 0 [m/s]."""
        if self.speed is None:
            return plant.line.nominal_speed
        return self.speed * plant.line.max_speed

    def speed_profile(self, plant: Plant, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Line-speed reference [m/s] and its rate [m/s^2] at times ``t`` [s]."""
        v0 = self.initial_speed(plant)
        v = np.full_like(t, v0, dtype=float)
        a = np.zeros_like(v)
        if self.ramp_to is not None:
            v1 = self.ramp_to * plant.line.max_speed
            s = np.clip((t - self.ramp_start) / self.ramp_duration, 0.0, 1.0)
            v = v0 + (v1 - v0) * s
            inside = (t > self.ramp_start) & (t < self.ramp_start + self.ramp_duration)
            a[inside] = (v1 - v0) / self.ramp_duration
        return v, a

    def speed_command(self, plant: Plant, t: float) -> DriveCommand:
        """The drive's ramp generator at time ``t`` [s], as a controller on
        the line sees it (:class:`DriveCommand`).

        The ramp is announced ``ramp_notice`` seconds before ``ramp_start``
        (0: when it starts; a controller learns of it when the operator
        asks); the target and the start time then stay.
        """
        v0 = self.initial_speed(plant)
        v_ref = float(self.speed_profile(plant, np.array([float(t)]))[0][0])
        if self.ramp_to is None or t < self.ramp_start - self.ramp_notice:
            return DriveCommand(v_ref, v0, 0.0, math.nan)
        v1 = self.ramp_to * plant.line.max_speed
        return DriveCommand(v_ref, v1, abs(v1 - v0) / self.ramp_duration, self.ramp_start)

    def infeed_tension(self, plant: Plant, t: np.ndarray, rng: np.random.Generator
                       ) -> np.ndarray:
        """Infeed tension set-point of pull roll 3 [N] at the uniform times ``t``."""
        T0 = plant.line.infeed_tension
        rel = np.where(t >= self.tension_step_time, self.tension_step_size, 0.0)
        noise = self.tension_noise()
        if noise is not None:
            rel = rel + noise.sample(t, rng)
        return T0 * (1.0 + rel)

    def tension_noise(self) -> FirstOrderNoise | None:
        """The infeed set-point noise as a process, relative to the set-point
        (times ``infeed_tension`` for newtons), or None when the scenario has
        none.  :meth:`infeed_tension` samples it; the minimum-variance
        benchmark (:func:`regctl.harris.minimum_variance_bound`) lifts it."""
        if not self.tension_noise_rms > 0:
            return None
        return FirstOrderNoise(self.tension_noise_rms, self.tension_noise_corner)

    def check(self, plant: Plant) -> None:
        """Raise if the scenario does not fit the plant.

        Raises
        ------
        PlantFileError
            A speed outside the plant's operating range.
        ScenarioError
            The stepped infeed tension would leave the elastic web range.
        """
        # a user's scenario is named by its file: which of the two files to fix is
        # the user's call, so the message names both
        where = f"{self.source}: " if self.source else ""
        try:
            plant.check_speed(self.initial_speed(plant), f"scenario {self.name} initial speed")
            if self.ramp_to is not None:
                plant.check_speed(self.ramp_to * plant.line.max_speed,
                                  f"scenario {self.name} final speed")
        except PlantFileError as err:
            if not where:
                raise
            raise PlantFileError(f"{where}{err}") from err
        tension = plant.line.infeed_tension * (1.0 + self.tension_step_size)
        strain = tension / plant.web.stiffness
        if not strain < MAX_STRAIN:
            raise ScenarioError(
                f"{where}scenario {self.name}: tension_step_size = {self.tension_step_size:g} "
                f"gives an infeed tension of {tension:.4g} N, strain {strain:.3g} on {plant.name}; "
                f"expected a strain below {MAX_STRAIN:g} (elastic web)")


@dataclass(frozen=True)
class FirstOrderNoise:
    """Stationary first-order Gauss-Markov (Ornstein-Uhlenbeck) noise.

    The one definition of the ``tension_noise`` process: the simulator draws
    its samples from :meth:`sample` (through :func:`coloured_noise`) and the
    minimum-variance benchmark (:mod:`regctl.harris`) lifts
    :meth:`continuous` exactly to the repeat rate, so the two cannot differ.

    In continuous time ``dx = -lambda x dt + sqrt(2 lambda) rms dW`` with
    ``lambda = 2 pi corner`` (W a standard Wiener process): spectrum
    ``2 lambda rms^2 / (w^2 + lambda^2)`` (first order, corner ``corner``
    Hz), autocorrelation ``exp(-lambda |tau|)``, stationary RMS ``rms``.
    Sampled every ``dt`` it is exactly the AR(1) process of :meth:`ar1`.

    Attributes
    ----------
    rms : float
        Stationary RMS (>= 0), in the unit of the samples.
    corner : float
        Corner frequency [Hz] (> 0).
    """

    rms: float
    corner: float

    def __post_init__(self) -> None:
        if not self.rms >= 0 or not self.corner > 0:
            raise ValueError(f"first-order noise: expected rms >= 0 and corner > 0 Hz, "
                             f"got rms = {self.rms!r}, corner = {self.corner!r}")

    @property
    def rate(self) -> float:
        """Pole ``lambda = 2 pi corner`` [1/s] (inverse correlation time)."""
        return 2 * np.pi * self.corner

    def continuous(self) -> tuple[float, float]:
        """``(-lambda, g)`` of ``dx = -lambda x dt + g dW``: ``g^2 = 2 lambda rms^2``
        (the intensity that makes the stationary variance ``rms^2``)."""
        lam = self.rate
        return -lam, float(np.sqrt(2 * lam)) * self.rms

    def ar1(self, dt: float) -> tuple[float, float]:
        """Exact sampling at period ``dt`` [s]: ``(a, b)`` of
        ``x[n+1] = a x[n] + b xi[n]``, xi standard normal, ``a = exp(-lambda
        dt)``, ``b = sqrt(1 - a^2) rms``."""
        a = float(np.exp(-self.rate * dt))
        return a, float(np.sqrt(1 - a * a)) * self.rms

    def scaled(self, gain: float) -> FirstOrderNoise:
        """The same process times ``gain`` (> 0), e.g. relative to newtons."""
        return FirstOrderNoise(self.rms * float(gain), self.corner)

    def sample(self, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Samples at the uniform times ``t`` [s], started from the
        stationary distribution (RMS ``rms`` from the first sample on)."""
        n = len(t)
        if n == 0:
            return np.zeros(0)
        dt = float(t[1] - t[0]) if n > 1 else 1.0
        a, b = self.ar1(dt)
        xi = rng.standard_normal(n)
        x = np.empty(n)
        x[0] = self.rms * xi[0]
        x[1:] = lfilter([b], [1, -a], xi[1:], zi=[a * x[0]])[0]
        return x


def coloured_noise(t: np.ndarray, rms: float, corner: float, rng: np.random.Generator
                   ) -> np.ndarray:
    """First-order (AR(1)) low-pass noise of stationary RMS ``rms``.

    ``x[n+1] = a x[n] + sqrt(1 - a^2) rms xi[n]``, ``a = exp(-2 pi corner dt)``,
    started from its stationary distribution, so its RMS is ``rms`` from the
    first sample on and its autocorrelation is ``exp(-2 pi corner tau)``:
    the samples of :class:`FirstOrderNoise` ``(rms, corner)``.

    Parameters
    ----------
    t : numpy.ndarray
        Uniform time grid [s].
    rms : float
        Stationary RMS (>= 0), in the unit of the result.
    corner : float
        Corner frequency of the first-order spectrum [Hz] (> 0).
    rng : numpy.random.Generator
        Source of the white noise xi (seed it for a reproducible record).

    Returns
    -------
    numpy.ndarray
        One sample per time in ``t``.

    Raises
    ------
    ValueError
        ``rms < 0`` or ``corner <= 0``.
    """
    return FirstOrderNoise(rms, corner).sample(t, rng)


BUILTIN: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("steady", "nominal speed, doctor blades active", 120.0),
        Scenario("speed-ramp", "40 % to 100 % of max speed in 30 s from t = 5 s", 60.0,
                 speed=0.4, ramp_start=5.0, ramp_duration=30.0, ramp_to=1.0),
        Scenario("speed-ramp-announced", "speed-ramp, announced by the drive 5 s ahead", 60.0,
                 speed=0.4, ramp_start=5.0, ramp_duration=30.0, ramp_to=1.0, ramp_notice=5.0),
        Scenario("tension-step", "+5 % infeed tension at t = 10 s", 60.0,
                 tension_step_time=10.0, tension_step_size=0.05),
        Scenario("tension-noise", "coloured infeed tension fluctuation, 1 % RMS", 120.0,
                 tension_noise_rms=0.01, tension_noise_corner=0.2),
        Scenario("splice", "web modulus -10 % entering at unit 1 at t = 5 s", 60.0,
                 splice_time=5.0, splice_depth=0.1),
        Scenario("mark-dropout", "nominal speed, 10 % of register marks missing", 60.0,
                 mark_dropout=0.1),
    )
}

# --------------------------------------------------------------------------
# User scenario files
# --------------------------------------------------------------------------
_REQUIRED = object()

#: Keys of a [scenario.<name>] table that are numbers: key -> Scenario field.
_NUMBERS = {"duration": "duration", "mark_dropout": "mark_dropout"}
#: Inline tables: key -> {sub-key: (Scenario field, default)}.
_TABLES: dict[str, dict[str, tuple[str, Any]]] = {
    "ramp": {"start": ("ramp_start", 0.0), "duration": ("ramp_duration", _REQUIRED),
             "to": ("ramp_to", _REQUIRED), "notice": ("ramp_notice", 0.0)},
    "tension_step": {"time": ("tension_step_time", _REQUIRED),
                     "size": ("tension_step_size", _REQUIRED)},
    "tension_noise": {"rms": ("tension_noise_rms", _REQUIRED),
                      "corner": ("tension_noise_corner", 0.2)},
    "splice": {"time": ("splice_time", _REQUIRED), "depth": ("splice_depth", _REQUIRED)},
}
_KEYS = ["description", "duration", "speed", *_TABLES, "mark_dropout", "start"]


class _Reader:
    """Errors of one [scenario.<name>] table, naming file, key and value."""

    def __init__(self, file: Path, name: str):
        self.file, self.name = file, name

    def fail(self, key: str, value: Any, expected: str) -> ScenarioError:
        return ScenarioError(
            f"{self.file}: key 'scenario.{self.name}.{key}' = {value!r}: expected {expected}")

    def keys(self, tab: dict[str, Any], allowed: list[str], where: str) -> None:
        for key in tab:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
                hint = f"did you mean '{close[0]}'? " if close else ""
                raise ScenarioError(
                    f"{self.file}: unknown key 'scenario.{self.name}.{where}{key}' = "
                    f"{tab[key]!r}: {hint}expected one of {', '.join(allowed)}")

    def number(self, tab: dict[str, Any], key: str, path: str, field: str,
               default: Any = _REQUIRED) -> float:
        limit = _LIMITS[field]
        if key not in tab:
            if default is _REQUIRED:
                raise ScenarioError(f"{self.file}: missing key 'scenario.{self.name}.{path}': "
                                    f"expected {limit.expected()}")
            return default
        value = tab[key]
        if not _is_number(value) or not limit.ok(float(value)):
            raise self.fail(path, value, limit.expected())
        return float(value)


def _scenario_from_table(name: str, tab: Any, file: Path) -> Scenario:
    read = _Reader(file, name)
    if not isinstance(tab, dict):
        raise ScenarioError(f"{file}: key 'scenario.{name}' = {tab!r}: expected a table "
                            f"[scenario.{name}]")
    read.keys(tab, _KEYS, "")
    description = tab.get("description", "")
    if not isinstance(description, str):
        raise read.fail("description", description, "a string")
    kw: dict[str, Any] = {"description": description}
    for key, fld in _NUMBERS.items():
        if key in tab or key == "duration":
            kw[fld] = read.number(tab, key, key, fld)
    if "start" in tab:
        if tab["start"] not in START_MODES:
            raise read.fail("start", tab["start"],
                            "one of " + ", ".join(f'"{s}"' for s in START_MODES)
                            + " (how the press starts)")
        kw["start"] = tab["start"]
    speed = tab.get("speed", "nominal")
    if speed != "nominal":
        if isinstance(speed, str):
            raise read.fail("speed", speed, '"nominal" or a number > 0 [fraction of max_speed]')
        kw["speed"] = read.number(tab, "speed", "speed", "speed")
    for key, subkeys in _TABLES.items():
        if key not in tab:
            continue
        sub = tab[key]
        if not isinstance(sub, dict):
            raise read.fail(key, sub, f"a table {{ {', '.join(f'{k} = ...' for k in subkeys)} }}")
        read.keys(sub, list(subkeys), f"{key}.")
        for subkey, (fld, default) in subkeys.items():
            kw[fld] = read.number(sub, subkey, f"{key}.{subkey}", fld, default)
    try:
        return Scenario(name=name, **kw, source=str(file))
    except ScenarioError as err:  # what the reader cannot check alone (ramp.notice)
        raise ScenarioError(f"{file}: {err}") from err


def load_scenarios(path: str | Path) -> dict[str, Scenario]:
    """Scenarios from a user TOML file (see the module docstring).

    Parameters
    ----------
    path : str or Path
        TOML file with one ``[scenario.<name>]`` table per scenario.

    Returns
    -------
    dict[str, Scenario]
        By name, in file order.

    Raises
    ------
    ScenarioError
        The file is missing, unreadable or not TOML, or a key is unknown,
        missing, of the wrong type or out of range.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8-sig"))
    except FileNotFoundError as err:
        raise ScenarioError(f"{p}: no such scenario file") from err
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{p}: not UTF-8 text; a scenario file is TOML") from err
    except OSError as err:
        raise ScenarioError(f"{p}: cannot read the scenario file: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{p}: not valid TOML: {err}") from err
    for key in data:
        if key != "scenario":
            raise ScenarioError(f"{p}: unknown key '{key}' = {data[key]!r} at top level: "
                                "expected only [scenario.<name>] tables")
    tables = data.get("scenario")
    if not isinstance(tables, dict) or not tables:
        raise ScenarioError(f"{p}: key 'scenario' = {tables!r}: expected at least one "
                            "[scenario.<name>] table")
    return {name: _scenario_from_table(name, tab, p) for name, tab in tables.items()}


def get_scenario(name: str, extra: dict[str, Scenario] | None = None) -> Scenario:
    """A scenario by name (user scenarios first, then the built-in ones).

    Parameters
    ----------
    name : str
        Scenario name.
    extra : dict[str, Scenario], optional
        User scenarios (from :func:`load_scenarios`); they shadow built-ins.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        No scenario of that name.
    """
    table = {**BUILTIN, **(extra or {})}
    if name not in table:
        close = difflib.get_close_matches(name, list(table), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ScenarioError(f"unknown scenario {name!r}; {hint}choose one of {', '.join(table)}")
    return table[name]
