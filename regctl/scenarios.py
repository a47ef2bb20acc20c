"""Operating scenarios: speed profile, disturbances and sensor conditions.

Built-in scenarios (selectable by name)
---------------------------------------
``steady``
    Nominal line speed, doctor blades running, nothing else (120 s).
``speed-ramp``
    40 % to 100 % of the plant's maximum line speed in 30 s, from t = 5 s
    (60 s).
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
    duration = 40.0
    speed = 0.2            # fraction of max_speed at t = 0 (or "nominal")
    ramp = { start = 5.0, duration = 10.0, to = 0.9 }
    tension_step = { time = 10.0, size = 0.05 }
    tension_noise = { rms = 0.01, corner = 0.2 }
    splice = { time = 5.0, depth = 0.1 }
    mark_dropout = 0.1

Every key but ``duration`` is optional.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

from .errors import ScenarioError
from .plant import Plant


@dataclass(frozen=True)
class Scenario:
    """One operating scenario.  Speeds are fractions of ``max_speed`` unless
    ``speed_nominal`` is set; times in s; sizes relative."""

    name: str
    description: str
    duration: float
    speed: float | None = None  #: initial speed fraction of max_speed; None = nominal
    ramp_start: float = 0.0
    ramp_duration: float = 0.0
    ramp_to: float | None = None  #: final fraction of max_speed; None = no ramp
    tension_step_time: float = 0.0
    tension_step_size: float = 0.0
    tension_noise_rms: float = 0.0
    tension_noise_corner: float = 0.2  #: Hz
    splice_time: float | None = None
    splice_depth: float = 0.0
    mark_dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.duration <= 0:
            raise ScenarioError(f"scenario {self.name}: duration {self.duration} must be > 0 s")
        if not 0 <= self.mark_dropout < 1:
            raise ScenarioError(
                f"scenario {self.name}: mark_dropout {self.mark_dropout} must be in [0, 1)")
        if self.ramp_to is not None and self.ramp_duration <= 0:
            raise ScenarioError(f"scenario {self.name}: ramp duration must be > 0 s")
        if not 0 <= self.splice_depth < 1:
            raise ScenarioError(f"scenario {self.name}: splice depth must be in [0, 1)")

    # ------------------------------------------------------------------
    def initial_speed(self, plant: Plant) -> float:
        """Line speed at t = 0 [m/s]."""
        if self.speed is None:
            return plant.line.nominal_speed
        return self.speed * plant.line.max_speed

    def speed_profile(self, plant: Plant, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Line-speed reference [m/s] and its rate [m/s^2] at times ``t``."""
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

    def infeed_tension(self, plant: Plant, t: np.ndarray, rng: np.random.Generator
                       ) -> np.ndarray:
        """Infeed tension set-point of pull roll 3 [N] at the uniform times ``t``."""
        T0 = plant.line.infeed_tension
        rel = np.where(t >= self.tension_step_time, self.tension_step_size, 0.0)
        if self.tension_noise_rms > 0:
            rel = rel + coloured_noise(t, self.tension_noise_rms, self.tension_noise_corner, rng)
        return T0 * (1.0 + rel)

    def check(self, plant: Plant) -> None:
        """Raise if the scenario does not fit the plant's operating range."""
        plant.check_speed(self.initial_speed(plant), f"scenario {self.name} initial speed")
        if self.ramp_to is not None:
            plant.check_speed(self.ramp_to * plant.line.max_speed,
                              f"scenario {self.name} final speed")


def coloured_noise(t: np.ndarray, rms: float, corner: float, rng: np.random.Generator
                   ) -> np.ndarray:
    """First-order (AR(1)) low-pass noise of stationary RMS ``rms``.

    ``x[n+1] = a x[n] + sqrt(1 - a^2) rms xi[n]``, ``a = exp(-2 pi corner dt)``,
    started from its stationary distribution.
    """
    n = len(t)
    if n == 0:
        return np.zeros(0)
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    a = float(np.exp(-2 * np.pi * corner * dt))
    xi = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = rms * xi[0]
    b = np.sqrt(1 - a * a) * rms
    x[1:] = lfilter([b], [1, -a], xi[1:], zi=[a * x[0]])[0]
    return x


BUILTIN: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("steady", "nominal speed, doctor blades active", 120.0),
        Scenario("speed-ramp", "40 % to 100 % of max speed in 30 s from t = 5 s", 60.0,
                 speed=0.4, ramp_start=5.0, ramp_duration=30.0, ramp_to=1.0),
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

_KEYS = {"description", "duration", "speed", "ramp", "tension_step", "tension_noise",
         "splice", "mark_dropout"}


def load_scenarios(path: str | Path) -> dict[str, Scenario]:
    """Scenarios from a user TOML file (see the module docstring)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError as err:
        raise ScenarioError(f"{p}: no such scenario file") from err
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{p}: not valid TOML: {err}") from err
    tables = data.get("scenario")
    if not isinstance(tables, dict) or set(data) != {"scenario"}:
        raise ScenarioError(f"{p}: expected only [scenario.<name>] tables, found keys "
                            f"{sorted(data)}")
    out = {}
    for name, tab in tables.items():
        out[name] = _scenario_from_table(name, tab, p)
    return out


def _num(tab: dict, key: str, file: Path, name: str, default=None) -> float:
    v = tab.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(f"{file}: scenario.{name}.{key} = {v!r}: expected a number")
    return float(v)


def _scenario_from_table(name: str, tab: dict, file: Path) -> Scenario:
    unknown = set(tab) - _KEYS
    if unknown:
        raise ScenarioError(f"{file}: unknown key scenario.{name}.{sorted(unknown)[0]} "
                            f"(known: {', '.join(sorted(_KEYS))})")
    kw: dict = {"description": str(tab.get("description", ""))}
    kw["duration"] = _num(tab, "duration", file, name)
    sp = tab.get("speed", "nominal")
    kw["speed"] = None if sp == "nominal" else _num(tab, "speed", file, name)
    if "ramp" in tab:
        r = tab["ramp"]
        kw.update(ramp_start=_num(r, "start", file, name, 0.0),
                  ramp_duration=_num(r, "duration", file, name),
                  ramp_to=_num(r, "to", file, name))
    if "tension_step" in tab:
        r = tab["tension_step"]
        kw.update(tension_step_time=_num(r, "time", file, name),
                  tension_step_size=_num(r, "size", file, name))
    if "tension_noise" in tab:
        r = tab["tension_noise"]
        kw.update(tension_noise_rms=_num(r, "rms", file, name),
                  tension_noise_corner=_num(r, "corner", file, name, 0.2))
    if "splice" in tab:
        r = tab["splice"]
        kw.update(splice_time=_num(r, "time", file, name),
                  splice_depth=_num(r, "depth", file, name))
    if "mark_dropout" in tab:
        kw["mark_dropout"] = _num(tab, "mark_dropout", file, name)
    return Scenario(name=name, **kw)


def get_scenario(name: str, extra: dict[str, Scenario] | None = None) -> Scenario:
    """A scenario by name (user scenarios first, then the built-in ones)."""
    table = {**BUILTIN, **(extra or {})}
    if name not in table:
        raise ScenarioError(f"unknown scenario {name!r}; choose one of {', '.join(table)}")
    return table[name]
