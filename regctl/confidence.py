"""Confidence intervals of the headline figures (issue 20).

Every mean regctl reports over independent replicates (seeds, or runs) is
an :class:`Estimate`: the mean, the half-width of its two-sided 95 %
Student-t interval and the number of replicates it rests on.  A figure from
a single replicate has no interval (``half_width`` is NaN, said as "n = 1").

Which values are replicates is the caller's statement, and it matters:
colours of one run share that run's disturbance, so a mean over colours is
formed per seed first and the seeds are the replicates; a paired
comparison (strategy A against B on the same seeds, the simulator's common
random numbers) is the interval of the per-seed differences or ratios,
which is far narrower than two separate intervals.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy import stats

#: Two-sided level of every interval regctl reports.
LEVEL = 0.95


@dataclass(frozen=True)
class Estimate:
    """A mean over ``n`` independent replicates with its confidence interval.

    Attributes
    ----------
    mean : float
    half_width : float
        Half-width of the two-sided ``level`` Student-t interval of the mean
        (NaN when ``n < 2``).
    n : int
        Number of replicates.
    level : float
    """

    mean: float
    half_width: float
    n: int
    level: float = LEVEL

    @property
    def low(self) -> float:
        return self.mean - self.half_width

    @property
    def high(self) -> float:
        return self.mean + self.half_width

    @property
    def relative_half_width(self) -> float:
        """Half-width over |mean| (NaN at a zero mean)."""
        return self.half_width / abs(self.mean) if self.mean else math.nan

    def excludes(self, value: float) -> bool:
        """Whether ``value`` lies outside the interval (False without one)."""
        return bool(math.isfinite(self.half_width) and not self.low <= value <= self.high)

    def to_dict(self) -> dict:
        return {"mean": self.mean, "half_width": self.half_width, "low": self.low,
                "high": self.high, "n": self.n, "level": self.level}

    @classmethod
    def from_dict(cls, d: dict) -> Estimate:
        """The inverse of :meth:`to_dict` (low and high are derived)."""
        return cls(float(d["mean"]), float(d["half_width"]), int(d["n"]),
                   float(d.get("level", LEVEL)))

    def scaled(self, factor: float) -> Estimate:
        """The same estimate in other units (e.g. m to µm)."""
        return Estimate(self.mean * factor, self.half_width * abs(factor), self.n, self.level)


def t_interval(values: Iterable[float], level: float = LEVEL) -> Estimate:
    """Mean of independent replicates and its Student-t interval.

    Raises ValueError on an empty or non-finite sample (a NaN figure must not
    turn into a confident-looking interval)."""
    x = np.asarray(list(values), dtype=float)
    if x.size == 0:
        raise ValueError("t_interval: no values")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"t_interval: non-finite values {x[~np.isfinite(x)][:3].tolist()}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"t_interval: level = {level}: expected 0 < level < 1")
    n = int(x.size)
    mean = float(np.mean(x))
    if n < 2:
        return Estimate(mean, math.nan, n, level)
    sem = float(np.std(x, ddof=1)) / math.sqrt(n)
    return Estimate(mean, float(stats.t.ppf(0.5 + level / 2, n - 1)) * sem, n, level)


def seeds_needed(est: Estimate, relative: float) -> int | None:
    """Replicates for a relative half-width of ``relative`` at the spread
    ``est`` measured (the half-width shrinks as 1/sqrt(n); the t quantile's
    own change is included).  None without an interval."""
    if not math.isfinite(est.half_width) or est.n < 2 or not est.mean:
        return None
    sd = est.half_width / float(stats.t.ppf(0.5 + est.level / 2, est.n - 1)) * math.sqrt(est.n)
    target = relative * abs(est.mean)
    z = float(stats.norm.ppf(0.5 + est.level / 2))
    n = max(2, math.ceil((z * sd / target) ** 2))  # the large-n answer, then the t's own
    while float(stats.t.ppf(0.5 + est.level / 2, n - 1)) * sd / math.sqrt(n) > target:
        n += 1
    return n


def format_estimate(est: Estimate, scale: float = 1.0, unit: str = "", digits: int = 1) -> str:
    """``"12.3 ± 1.4 µm (n = 3)"`` (``scale`` converts from SI for display)."""
    e = est.scaled(scale)
    u = f" {unit}" if unit else ""
    if not math.isfinite(e.half_width):
        return f"{e.mean:.{digits}f}{u} (n = {e.n}, no interval)"
    return f"{e.mean:.{digits}f} ± {e.half_width:.{digits}f}{u} (n = {e.n})"
