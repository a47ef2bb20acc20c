"""SWEEP.toml: what a sweep runs, validated; and the plant samples it draws.

A sweep file (``sweeps/press8_default.toml`` is an example)::

    name = "press8-default"
    plant = "press8"                  # embedded press or a path (relative to this file)
    designs = ["open-loop", "pid", "../designs/lqr.toml"]  # embedded design names or paths
    redesign = false                  # true: each design is redone on every plant sample
    scenarios = ["steady", "tension-step"]
    speeds = ["nominal"]              # m/s, or "nominal" / "min" / "max"
    seeds = [0]                       # noise seeds of every run
    samples = 100                     # plant samples
    sampler = "lhs"                   # "lhs" (Latin hypercube) or "sobol" (scipy.stats.qmc)
    sampler_seed = 0
    tolerance = 50e-6                 # m: register band of the probability figures
    duration = 30.0                   # s scored per run (optional; default the scenario's)
    warmup = 0.0                      # s before t = 0 (optional; default 60 print repeats)

    [uncertainty."web.modulus"]
    distribution = "normal"           # "normal", "uniform" or "lognormal"
    sd = 0.1                          # normal: sd; uniform: half_width; lognormal: sigma
    scale = "relative"                # "relative" (fraction of nominal) or "absolute" (SI)
    min = 1.0e9                       # optional bounds [SI], inside the physical ones

    [uncertainty."units.nip_force"]
    distribution = "uniform"
    half_width = 0.2
    per_unit = true                   # an independent draw per unit (default: one for all)

Parameter names are the plant file's keys: ``<section>.<key>`` for
``line``, ``web``, ``motor``, ``pull_rolls`` and ``sensor``;
``units.<key>`` for a print-unit parameter; ``effects.<id>.<key>`` for a
parameter of an effect.  Every draw is truncated to the parameter's physical
range (the rule declared on its field in :mod:`regctl.plant`) and to
``min``/``max``: the sampler's uniform point is mapped through the inverse
CDF of the truncated distribution, so the sampler's stratification is kept.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import inspect
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import PlantFileError, RegctlError
from ..plant import (
    _EFFECT_PARAMS,
    CoolingParams,
    LineParams,
    MotorParams,
    Plant,
    PullRollParams,
    SensorParams,
    ServoParams,
    UnitParams,
    WebParams,
    embedded_plants,
    load_plant,
)
from ..validated import REQUIRED, Rule, rules_of, show, toml_type

SAMPLERS = ("lhs", "sobol")
DISTRIBUTIONS = ("normal", "uniform", "lognormal")
#: The spread key of each distribution.
SPREAD_KEY = {"normal": "sd", "uniform": "half_width", "lognormal": "sigma"}
SCALES = ("relative", "absolute")
OPEN_LOOP = "open-loop"

_TOP_KEYS = ("name", "description", "plant", "designs", "redesign", "scenarios", "speeds",
             "seeds", "samples", "sampler", "sampler_seed", "tolerance", "duration", "warmup",
             "uncertainty")

#: Plant sections whose real-valued parameters can be uncertain.
_SECTIONS: dict[str, type] = {"line": LineParams, "web": WebParams, "motor": MotorParams,
                              "pull_rolls": PullRollParams, "sensor": SensorParams}


class SweepFileError(RegctlError, ValueError):
    """A sweep file is missing, malformed, or names what does not exist."""


@dataclass(frozen=True)
class Uncertainty:
    """The distribution of one plant parameter."""

    name: str  #: plant parameter, e.g. ``"web.modulus"``
    distribution: str  #: one of :data:`DISTRIBUTIONS`
    spread: float  #: sd (normal), half width (uniform), sigma of the log (lognormal)
    scale: str  #: ``"relative"`` (a fraction of the nominal value) or ``"absolute"`` [SI]
    per_unit: bool  #: an independent draw per print unit (``units.*`` only)
    low: float  #: lower bound [SI]: the physical one, raised by ``min``
    high: float  #: upper bound [SI]: the physical one, lowered by ``max``

    def columns(self, plant: Plant) -> list[str]:
        """Result-table columns of this parameter (one per unit when per unit)."""
        if self.per_unit:
            return [f"{self.name}[{u.number}]" for u in plant.units]
        return [self.name]

    def draw(self, u: np.ndarray, nominal: float) -> np.ndarray:
        """Values [SI] at the sampler's uniform points ``u`` in (0, 1)."""
        from scipy.stats import truncnorm

        s = self.spread * abs(nominal) if self.scale == "relative" else self.spread
        if self.distribution == "uniform":
            lo, hi = max(nominal - s, self.low), min(nominal + s, self.high)
            return lo + u * (hi - lo)
        if self.distribution == "normal":
            mu, lo, hi = nominal, self.low, self.high
        else:  # lognormal: normal in log space, median the nominal value
            mu, s = math.log(nominal), self.spread
            lo = math.log(self.low) if self.low > 0 else -math.inf
            hi = math.log(self.high) if math.isfinite(self.high) else math.inf
        a, b = (lo - mu) / s, (hi - mu) / s
        x = truncnorm.ppf(u, a, b, loc=mu, scale=s)
        x = np.clip(x, lo, hi)  # ppf at the edges of the double range
        return np.exp(x) if self.distribution == "lognormal" else x

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class DesignEntry:
    """One strategy of the sweep: its name and design (None: open loop)."""

    name: str
    spec: Any = None  #: :class:`regctl.design.spec.DesignSpec` or None (open loop)
    file: str | None = None  #: the design file read


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file."""

    source: str
    name: str
    description: str
    plant: Plant
    plant_file: str | None  #: the plant file read (None: an embedded press)
    designs: tuple[DesignEntry, ...]
    redesign: bool
    scenarios: tuple[str, ...]
    speeds: tuple[float, ...]  #: m/s
    seeds: tuple[int, ...]
    samples: int
    sampler: str
    sampler_seed: int
    tolerance: float  #: m
    duration: float | None  #: s
    warmup: float | None  #: s
    uncertainty: tuple[Uncertainty, ...]
    sha256: str = field(default="", compare=False)

    def inputs(self) -> list[str]:
        """The files this sweep read (never to be overwritten)."""
        files = [self.source]
        if self.plant_file:
            files.append(self.plant_file)
        files += [d.file for d in self.designs if d.file]
        return files


# ---------------------------------------------------------------- parameters
#: ``[motor]`` keys an electronic line shaft does not use (its virtual master
#: has only the speed loop; plants/press8_els.toml)
_UNUSED_ON_ELS = ("motor.inertia", "motor.damping", "motor.torque_limit")


#: keys that place parts rather than describe them (the roller's clearance from
#: the compensator is checked when the plant file is read, not per sample)
_GEOMETRY = ("cooling.position",)


def parameter_rules(plant: Plant) -> dict[str, Rule]:
    """Every real-valued plant parameter a sweep may vary, by name.

    On an electronic line shaft that includes the servos' ``drive.*`` keys
    and leaves out the ``[motor]`` keys the virtual master does not use; on a
    press with cooling rollers, the rollers' ``cooling.*`` keys (one draw for
    every roller: the section is shared).
    """
    out: dict[str, Rule] = {}
    sections = dict(_SECTIONS)
    if plant.servo is not None:
        sections["drive"] = ServoParams
    if plant.cooling is not None:
        sections["cooling"] = CoolingParams
    for sec, cls in sections.items():
        for key, rule in rules_of(cls).items():
            if rule.kind is float and f"{sec}.{key}" not in _GEOMETRY and not (
                    plant.electronic and f"{sec}.{key}" in _UNUSED_ON_ELS):
                out[f"{sec}.{key}"] = rule
    for key, rule in rules_of(UnitParams).items():
        if rule.kind is float:
            out[f"units.{key}"] = rule
    for eid, cls in _EFFECT_PARAMS.items():
        if eid in plant.effects:
            for key, rule in rules_of(cls).items():
                if rule.kind is float:
                    out[f"effects.{eid}.{key}"] = rule
    return out


def nominal_values(plant: Plant, name: str) -> list[float]:
    """The plant's value of parameter ``name`` (one per unit for ``units.*``)."""
    parts = name.split(".")
    if parts[0] == "units":
        return [float(getattr(u, parts[1])) for u in plant.units]
    if parts[0] == "effects":
        return [float(getattr(plant.effects[parts[1]].params, parts[2]))]
    return [float(getattr(_record(plant, parts[0]), parts[1]))]


def _record(plant: Plant, section: str) -> Any:
    """The parameter record of a plant-file section (``[drive]``'s servo
    keys live in ``plant.servo``, ``[cooling]``'s in ``plant.cooling.params``)."""
    if section == "drive":
        return plant.servo
    if section == "cooling":
        return plant.cooling.params
    return getattr(plant, section)


def with_values(plant: Plant, values: dict[str, list[float]]) -> Plant:
    """A copy of ``plant`` with the named parameters set (one value per
    unit for ``units.*``); every changed record is validated anew."""
    sections: dict[str, dict[str, float]] = {}
    unit_changes: list[dict[str, float]] = [{} for _ in plant.units]
    effects: dict[str, dict[str, float]] = {}
    for name, vals in values.items():
        parts = name.split(".")
        if parts[0] == "units":
            for i, v in enumerate(vals):
                unit_changes[i][parts[1]] = float(v)
        elif parts[0] == "effects":
            effects.setdefault(parts[1], {})[parts[2]] = float(vals[0])
        else:
            sections.setdefault(parts[0], {})[parts[1]] = float(vals[0])
    changes: dict[str, Any] = {}
    for sec, kv in sections.items():
        if sec == "drive":
            changes["servo"] = replace(plant.servo, **kv)
        elif sec == "cooling":
            changes["cooling"] = replace(plant.cooling,
                                         params=replace(plant.cooling.params, **kv))
        else:
            changes[sec] = replace(getattr(plant, sec), **kv)
    if any(unit_changes):
        changes["units"] = tuple(replace(u, **c) if c else u
                                 for u, c in zip(plant.units, unit_changes, strict=True))
    new = replace(plant, **changes) if changes else plant
    for eid, kv in effects.items():
        new = new.with_effect(eid, **kv)
    return new


# ------------------------------------------------------------------ reading
def _fail(file: str, key: str, value: Any, expected: str, found: str = "") -> SweepFileError:
    return SweepFileError(f"{file}: key '{key}' = {show(value)}: expected {expected}"
                          + (f", {found}" if found else ""))


def _check_keys(file: str, where: str, data: dict, allowed) -> None:
    allowed = list(allowed)
    for key in data:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
            hint = f"did you mean '{close[0]}'? " if close else ""
            path = f"{where}.{key}" if where else key
            raise SweepFileError(f"{file}: unknown key '{path}' = {show(data[key])}: {hint}"
                                 f"expected one of {', '.join(allowed)}")


def _get(file: str, data: dict, key: str, rule: Rule, path: str | None = None) -> Any:
    path = path or key
    if key not in data:
        if rule.default is REQUIRED:
            raise SweepFileError(f"{file}: missing key '{path}': expected {rule.expected()}")
        return rule.default
    value = data[key]
    found = rule.problem(value)
    if found is not None:
        raise _fail(file, path, value, rule.expected(), found)
    return rule.convert(value)


def _list(file: str, data: dict, key: str, what: str, default: Any = None) -> list:
    if key not in data:
        if default is None:
            raise SweepFileError(f"{file}: missing key '{key}': expected an array of {what}")
        return list(default)
    value = data[key]
    if not isinstance(value, list) or not value:
        raise _fail(file, key, value, f"a non-empty array of {what}",
                    f"found {toml_type(value)}" if not isinstance(value, list) else
                    "found an empty array")
    return value


def _resolve(base: Path, given: str) -> Path:
    p = Path(given)
    return p if p.is_absolute() else base / p


def _design_entry(file: str, base: Path, i: int, item: Any) -> DesignEntry:
    from ..design.spec import load_design

    key = f"designs[{i}]"
    if not isinstance(item, str) or not item.strip():
        raise _fail(file, key, item, f"'{OPEN_LOOP}', an embedded design name or a design "
                    "file path", f"found {toml_type(item)}")
    if item == OPEN_LOOP:
        return DesignEntry(OPEN_LOOP)
    path = _resolve(base, item)
    if not path.is_file() and "/" not in item and not item.endswith(".toml"):
        from importlib import resources

        packaged = Path(str(resources.files("regctl.data").joinpath("designs")))
        names = sorted(f.stem for f in packaged.glob("*.toml"))
        if item in names:
            spec = load_design(packaged / f"{item}.toml", source=f"<embedded designs/{item}.toml>")
            return DesignEntry(spec.name, spec)
        close = difflib.get_close_matches(item, [OPEN_LOOP, *names], n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise _fail(file, key, item, f"{hint}'{OPEN_LOOP}', an embedded design "
                    f"({', '.join(names)}) or a design file path (relative to the sweep file)",
                    "found no such design")
    if not path.is_file():
        raise _fail(file, key, item, "a design file path (relative to the sweep file)",
                    f"found no file {path}")
    spec = load_design(path, source=str(path))
    return DesignEntry(spec.name, spec, str(path))


def _speed(file: str, plant: Plant, i: int, item: Any) -> float:
    named = {"nominal": plant.line.nominal_speed, "min": plant.line.min_speed,
             "max": plant.line.max_speed}
    key = f"speeds[{i}]"
    if isinstance(item, str):
        if item not in named:
            raise _fail(file, key, item, "a speed [m/s] or one of 'nominal', 'min', 'max'")
        return float(named[item])
    rule = Rule(float, "m/s", gt=0)
    found = rule.problem(item)
    if found is not None:
        raise _fail(file, key, item, "a speed [m/s] or one of 'nominal', 'min', 'max'", found)
    v = float(item)
    lo, hi = plant.line.min_speed, plant.line.max_speed
    if not lo <= v <= hi * (1 + 1e-12):
        raise _fail(file, key, item, f"a speed in the plant's operating range [{lo:g}, {hi:g}] "
                    "m/s")
    return v


def _uncertainty(file: str, plant: Plant, rules: dict[str, Rule], name: str, tab: Any
                 ) -> Uncertainty:
    path = f"uncertainty.{name}"
    if name not in rules:
        close = difflib.get_close_matches(name, list(rules), n=3, cutoff=0.6)
        hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
        raise SweepFileError(
            f"{file}: key '{path}': no plant parameter named {name!r}; {hint}expected a "
            "real-valued parameter of the plant file: <section>.<key> (line, web, motor, "
            "pull_rolls, sensor; drive on an electronic line shaft, cooling with cooling "
            "rollers), units.<key> or effects.<id>.<key>"
            + ("; [motor] inertia, damping and torque_limit are unused with an electronic "
               "line shaft" if name in _UNUSED_ON_ELS and plant.electronic else "")
            + f"; found {name!r}")
    if not isinstance(tab, dict):
        raise _fail(file, path, tab, "a table with 'distribution' and its spread",
                    f"found {toml_type(tab)}")
    dist = _get(file, tab, "distribution", Rule(str, choices=DISTRIBUTIONS),
                f"{path}.distribution")
    spread_key = SPREAD_KEY[dist]
    _check_keys(file, path, tab, ["distribution", spread_key, "scale", "per_unit", "min", "max"])
    scale = _get(file, tab, "scale", Rule(str, choices=SCALES, default="relative"),
                 f"{path}.scale")
    what = {"sd": "a standard deviation", "half_width": "a half width",
            "sigma": "the standard deviation of the logarithm"}[spread_key]
    unit = "-" if scale == "relative" or dist == "lognormal" else rules[name].unit
    spread = _get(file, tab, spread_key,
                  Rule(float, unit, gt=0, why=what + (" as a fraction of the nominal value"
                                                       if scale == "relative" and
                                                       dist != "lognormal" else "")),
                  f"{path}.{spread_key}")
    if dist == "lognormal" and scale != "relative":
        raise _fail(file, f"{path}.scale", scale, "'relative' for a lognormal (its sigma is "
                    "of the logarithm: a relative spread around the nominal median)")
    per_unit = _get(file, tab, "per_unit", Rule(bool, default=False), f"{path}.per_unit")
    if per_unit and not name.startswith("units."):
        raise _fail(file, f"{path}.per_unit", per_unit,
                    "false: only a units.<key> parameter has a value per unit")
    rule = rules[name]
    lo = -math.inf if rule.gt is None and rule.ge is None else float(
        rule.gt if rule.gt is not None else rule.ge)
    hi = math.inf if rule.lt is None and rule.le is None else float(
        rule.lt if rule.lt is not None else rule.le)
    phys = f"[{lo:g}, {hi:g}]"
    if "min" in tab:
        v = _get(file, tab, "min", Rule(float, rule.unit), f"{path}.min")
        if not lo <= v < hi:
            raise _fail(file, f"{path}.min", v, f"a bound inside the physical range {phys} "
                        f"[{rule.unit}]")
        lo = v
    if "max" in tab:
        v = _get(file, tab, "max", Rule(float, rule.unit), f"{path}.max")
        if not lo < v <= hi:
            raise _fail(file, f"{path}.max", v, f"a bound above min ({lo:g}) and inside the "
                        f"physical range {phys} [{rule.unit}]")
        hi = v
    unc = Uncertainty(name, dist, spread, scale, per_unit, lo, hi)
    for nom in nominal_values(plant, name):
        if scale == "relative" and nom == 0.0:
            raise _fail(file, f"{path}.scale", scale, "'absolute': the nominal value of "
                        f"{name} is 0, of which a relative spread is none")
        if dist == "lognormal" and nom <= 0.0:
            raise _fail(file, f"{path}.distribution", dist, "'normal' or 'uniform': a "
                        f"lognormal needs a positive nominal value, {name} is {nom:g}")
        if not lo <= nom <= hi:
            raise _fail(file, path, {"min": lo, "max": hi},
                        f"bounds around the nominal value {nom:g} of {name}")
        if dist == "uniform":
            s = spread * abs(nom) if scale == "relative" else spread
            if min(nom + s, hi) <= max(nom - s, lo):
                raise _fail(file, path, tab, "a uniform interval with room inside the bounds")
        elif dist == "normal":
            s = spread * abs(nom) if scale == "relative" else spread
            from scipy.stats import norm

            if norm.cdf((hi - nom) / s) - norm.cdf((lo - nom) / s) < 1e-9:
                raise _fail(file, path, tab, "a distribution with mass inside the bounds")
    return unc


def parse_sweep(data: dict, source: str, base: Path, sha256: str = "") -> SweepSpec:
    """Validate a parsed sweep file (see the module docstring).

    Raises
    ------
    SweepFileError
        Naming the file, the key, what was expected and what was found.
    """
    from ..scenarios import BUILTIN

    file = source
    _check_keys(file, "", data, _TOP_KEYS)
    name = _get(file, data, "name", Rule(str, default=Path(source).stem))
    description = _get(file, data, "description", Rule(str, default=""))
    plant_given = _get(file, data, "plant", Rule(str))
    plant_path = _resolve(base, plant_given)
    if plant_path.is_file():
        plant, plant_file = load_plant(plant_path), str(plant_path)
    elif plant_given in embedded_plants():
        plant, plant_file = load_plant(plant_given), None
    else:
        raise _fail(file, "plant", plant_given, "an embedded press ("
                    + ", ".join(embedded_plants()) + ") or a plant file path (relative to the "
                    "sweep file)", f"found no file {plant_path}")
    designs = tuple(_design_entry(file, base, i, d)
                    for i, d in enumerate(_list(file, data, "designs", "design names")))
    names = [d.name for d in designs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _fail(file, "designs", data["designs"], "designs of distinct names",
                    f"found {dup[0]!r} twice")
    redesign = _get(file, data, "redesign", Rule(bool, default=False))
    scenarios = _list(file, data, "scenarios", "scenario names")
    for i, sc in enumerate(scenarios):
        if sc not in BUILTIN:
            close = difflib.get_close_matches(str(sc), list(BUILTIN), n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            raise _fail(file, f"scenarios[{i}]", sc, f"{hint}a built-in scenario ("
                        + ", ".join(BUILTIN) + ")")
        BUILTIN[sc].check(plant)
    speeds = tuple(_speed(file, plant, i, v)
                   for i, v in enumerate(_list(file, data, "speeds", "speeds", ["nominal"])))
    seeds = _list(file, data, "seeds", "seeds", [0])
    for i, sd in enumerate(seeds):
        _get(file, {"s": sd}, "s", Rule(int, ge=0), f"seeds[{i}]")
    samples = _get(file, data, "samples", Rule(int, ge=1, why="plant samples"))
    sampler = _get(file, data, "sampler", Rule(str, default="lhs", choices=SAMPLERS,
                                               why="Latin hypercube or Sobol"))
    sampler_seed = _get(file, data, "sampler_seed", Rule(int, ge=0, default=0))
    tolerance = _get(file, data, "tolerance",
                     Rule(float, "m", gt=0, le=1e-2, why="register band in metres, e.g. "
                          "50e-6 for +-50 um"))
    duration = _get(file, data, "duration", Rule(float, "s", gt=0, default=None)) \
        if "duration" in data else None
    warmup = _get(file, data, "warmup", Rule(float, "s", ge=0, default=None)) \
        if "warmup" in data else None
    table = data.get("uncertainty", {})
    if not isinstance(table, dict):
        raise _fail(file, "uncertainty", table, "a table [uncertainty.\"<parameter>\"]",
                    f"found {toml_type(table)}")
    rules = parameter_rules(plant)
    unc = tuple(_uncertainty(file, plant, rules, k, v) for k, v in table.items())
    return SweepSpec(source=source, name=name, description=description, plant=plant,
                     plant_file=plant_file, designs=designs, redesign=redesign,
                     scenarios=tuple(scenarios), speeds=tuple(dict.fromkeys(speeds)),
                     seeds=tuple(dict.fromkeys(int(s) for s in seeds)), samples=samples,
                     sampler=sampler, sampler_seed=sampler_seed, tolerance=tolerance,
                     duration=duration, warmup=warmup, uncertainty=unc, sha256=sha256)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file (paths in it are relative to its folder).

    Raises
    ------
    SweepFileError
        The file is missing, not TOML, or a key is wrong (unknown key,
        unknown parameter, bad distribution: named with what was expected).
    """
    p = Path(path)
    if not p.is_file():
        raise SweepFileError(f"{path}: no such sweep file")
    try:
        raw = p.read_bytes()
        data = tomllib.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as err:
        raise SweepFileError(f"{path}: not UTF-8 text ({err}); a sweep file is TOML") from err
    except tomllib.TOMLDecodeError as err:
        raise SweepFileError(f"{path}: not valid TOML: {err}") from err
    return parse_sweep(data, str(path), p.parent, hashlib.sha256(raw).hexdigest())


# ----------------------------------------------------------------- sampling
def _engine(cls, d: int, seed: int):
    if "rng" in inspect.signature(cls).parameters:
        return cls(d, rng=seed)
    return cls(d, seed=seed)  # scipy < 1.15


def unit_points(sampler: str, n: int, d: int, seed: int) -> np.ndarray:
    """``n`` points of the unit cube [0, 1)^d from the seeded sampler."""
    from scipy.stats import qmc

    if d == 0:
        return np.zeros((n, 0))
    if sampler == "lhs":
        return _engine(qmc.LatinHypercube, d, seed).random(n)
    m = max(0, math.ceil(math.log2(n)))  # a power of two keeps Sobol's balance; take n
    return _engine(qmc.Sobol, d, seed).random_base2(m)[:n]


@dataclass(frozen=True)
class Sample:
    """One plant sample: its id, the values drawn (by column) and the plant."""

    id: int
    values: dict[str, float]
    plant: Plant


def draw_samples(spec: SweepSpec) -> list[Sample]:
    """The sweep's plant samples, deterministic for its sampler and seed.

    Raises
    ------
    SweepFileError
        A sample breaks a rule between parameters (e.g. dynamic friction above
        static): named with the sample and the rule.
    """
    plant = spec.plant
    dims = sum(plant.n_units if u.per_unit else 1 for u in spec.uncertainty)
    U = unit_points(spec.sampler, spec.samples, dims, spec.sampler_seed)
    per_param: list[tuple[Uncertainty, np.ndarray]] = []  # (unc, values[n, n_nominal])
    j = 0
    for unc in spec.uncertainty:
        noms = nominal_values(plant, unc.name)
        if unc.per_unit:
            vals = np.column_stack([unc.draw(U[:, j + i], nom) for i, nom in enumerate(noms)])
            j += len(noms)
        else:
            vals = np.column_stack([unc.draw(U[:, j], nom) for nom in noms])
            j += 1
        per_param.append((unc, vals))
    out = []
    for s in range(spec.samples):
        values: dict[str, list[float]] = {u.name: [float(x) for x in v[s]] for u, v in per_param}
        cols: dict[str, float] = {}
        for unc, v in per_param:
            if unc.per_unit:
                cols.update({c: float(x) for c, x in zip(unc.columns(plant), v[s], strict=True)})
            else:
                cols[unc.name] = float(v[s][0])  # every unit got this draw (unit 1's value)
        try:
            sampled = with_values(plant, values)
        except (PlantFileError, TypeError, ValueError) as err:
            raise SweepFileError(
                f"{spec.source}: [uncertainty]: sample {s} is not a physical press ({err}); "
                "expected distributions whose draws keep the plant's rules between "
                "parameters: narrow them or bound them with min/max") from err
        out.append(Sample(s, cols, sampled))
    return out
