"""Plausible ranges of the quantities a user types: the one table.

A value can be a valid number and still be nonsense for its unit: a line
speed of 60 (m/min typed where m/s is asked), a web thickness of 0.5 (mm
typed as m), a span of 3000 (mm), a cylinder radius of 150 (mm), a phase
margin of 0.79 (radians where degrees are asked).  Such a value passes every
physical rule (it is positive and finite) and gives a simulation of another
machine, silently.

:data:`PLAUSIBLE` states, for each such quantity, the range a rotogravure
press can have, where that range comes from, and the unit mistakes that
would land a value outside it.  The plant reader (:mod:`regctl.plant`,
through :attr:`regctl.validated.Rule.plausible`) and the design-file reader
(:mod:`regctl.design.spec`) both check against this table; nothing else
states a plausibility range.

The ranges are deliberately wide (an order of magnitude beyond the
presses the sources describe): they catch unit mistakes (factors of 60,
1000, 57), not unusual machines.  The sources are those of the shipped
plant files (``regctl/data/press8.toml`` and its REFERENCES) and common
trade figures for gravure lines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Plausible:
    """The plausible range of one quantity.

    Attributes
    ----------
    quantity : str
        What it is, for messages ("a line speed").
    unit : str
        The unit the files use (SI, or degrees for margins).
    lo, hi : float
        The plausible range [lo, hi] in ``unit``.
    source : str
        Why the range is what it is.
    mistakes : tuple of (str, float)
        Likely wrong units and the factor that converts a value in them to
        ``unit`` (m/min -> m/s: 1/60).
    zero_ok : bool
        0 is also accepted (it means "no bound", e.g. a phase-margin target).
    """

    quantity: str
    unit: str
    lo: float
    hi: float
    source: str
    mistakes: tuple[tuple[str, float], ...] = ()
    zero_ok: bool = False

    def expected(self) -> str:
        """The range in words."""
        zero = "0 or " if self.zero_ok else ""
        return (f"{self.quantity} of {zero}{self.lo:g} to {self.hi:g} {self.unit} "
                f"({self.source})")

    def problem(self, value: float) -> str | None:
        """``None`` if ``value`` is plausible, else what is wrong, with the likely
        mistake when a unit conversion would bring it into the range."""
        x = float(value)
        if not math.isfinite(x) or (self.zero_ok and x == 0) or self.lo <= x <= self.hi:
            return None
        found = f"found {x:g} {self.unit}, outside that range"
        for wrong, factor in self.mistakes:
            if self.lo <= x * factor <= self.hi:
                return (f"{found}: it looks like {wrong} ({x:g} {wrong} = "
                        f"{x * factor:.4g} {self.unit}); write the value in {self.unit}")
        return found


_MM, _CM, _UM = ("mm", 1e-3), ("cm", 1e-2), ("um", 1e-6)

#: quantity id -> its plausible range; the one place these ranges are stated
PLAUSIBLE: dict[str, Plausible] = {
    "line_speed": Plausible(
        "a line speed", "m/s", 0.01, 20.0,
        "gravure lines run from flooring webs at 20-90 m/min to publication presses at "
        "up to 15 m/s; below 0.01 m/s is a crawl",
        (("m/min", 1 / 60), ("mm/s", 1e-3), ("km/h", 1 / 3.6))),
    "web_tension": Plausible(
        "a web tension", "N", 5.0, 5e4,
        "20-2000 N per metre of width over webs 0.3-3 m wide (press8: 600 N over 2 m)",
        (("kN", 1e3), ("N/mm of width over 1 m", 1e3))),
    "web_modulus": Plausible(
        "a web modulus", "Pa", 1e6, 3e11,
        "soft elastomer films ~1 MPa to aluminium foil 70 GPa; PVC flooring composites "
        "0.5-3 GPa, PET film 4 GPa",
        (("MPa", 1e6), ("GPa", 1e9), ("N/mm^2", 1e6))),
    "web_width": Plausible(
        "a web width", "m", 0.05, 6.0,
        "narrow labels 0.1 m to wide flooring and wallpaper lines 5 m",
        (_MM, _CM)),
    "web_thickness": Plausible(
        "a web thickness", "m", 3e-6, 5e-3,
        "foils and films from 6 um to flooring webs of 0.3-0.6 mm and board of 1-3 mm",
        (_MM, _UM, _CM)),
    "span_length": Plausible(
        "a span length", "m", 0.1, 100.0,
        "web path between two nips: 1-30 m on gravure presses with dryers between the "
        "units (press8: 3-4.7 m)",
        (_MM, _CM)),
    "cylinder_radius": Plausible(
        "a print-cylinder radius", "m", 0.03, 1.0,
        "gravure repeats of 280-1500 mm (radius 0.045-0.24 m), flooring cylinders larger",
        (_MM, _CM)),
    "roll_radius": Plausible(
        "a roll radius", "m", 0.02, 1.0,
        "impression rolls of 0.05-0.3 m radius",
        (_MM, _CM)),
    "phase_margin": Plausible(
        "a phase-margin target", "deg", 5.0, 90.0,
        "design targets are 30-60 deg; below 5 deg is no margin, above 90 deg cannot be "
        "met by a useful loop",
        (("rad", 180.0 / math.pi),), zero_ok=True),
}


def plausibility_problem(quantity: str, value: float) -> str | None:
    """What is implausible about ``value`` as ``quantity`` (a key of
    :data:`PLAUSIBLE`), or ``None``."""
    return PLAUSIBLE[quantity].problem(value)
