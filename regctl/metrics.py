"""Closed-loop performance figures of a simulation, per colour.

All figures in SI (m, s, m/s).  The registration error used is the
continuous true error ``etrue_k`` (what lands on the product); the sampled
marks are what the controller saw.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: Settling band: |e| within max(10 % of the peak, 20 µm) [m].
SETTLING_FLOOR = 20e-6


@dataclass(frozen=True)
class UnitMetrics:
    """Figures of one colour in one run."""

    unit: int
    peak_error: float  #: m, max |e|
    rms_error: float  #: m
    settling_time: float  #: s after the disturbance onset until |e| stays in band
    travel: float  #: m, total compensator travel (sum of |d dl|)
    max_rate: float  #: m/s, max |d dl / dt|
    violations: int  #: samples beyond the stroke or rate limit
    variance: float  #: m^2, variance of e after the onset

    def to_dict(self) -> dict:
        return asdict(self)


def unit_metrics(result, k: int, *, onset: float = 0.0, rate_tol: float = 1.02,
                 stroke_tol: float = 1.0001) -> UnitMetrics:
    """Metrics of colour ``k`` of a :class:`~regctl.simulate.SimulationResult`.

    Parameters
    ----------
    onset : float
        Time of the disturbance [s]; settling time counts from here.
    rate_tol, stroke_tol : float
        Tolerance factors on the limits when counting violations (the servo's
        rate clamp is exact; the factor only absorbs output interpolation).
    """
    t = result.t
    e = result.signals[f"etrue_{k}"]
    dl = result.signals[f"dl_{k}"]
    u = result.plant.unit(k - 1)
    after = t >= onset
    ea = e[after]
    peak = float(np.max(np.abs(ea))) if ea.size else 0.0
    band = max(0.1 * peak, SETTLING_FLOOR)
    outside = np.flatnonzero(np.abs(ea) > band)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == ea.size - 1:
        settling = float("inf")
    else:
        settling = float(t[after][outside[-1] + 1] - onset)
    dt = np.diff(t)
    rate = np.abs(np.diff(dl)) / dt if dt.size else np.zeros(0)
    violations = int(np.sum(np.abs(dl) > u.compensator_stroke * stroke_tol)
                     + np.sum(rate > u.compensator_rate * rate_tol))
    return UnitMetrics(
        unit=k, peak_error=peak, rms_error=float(np.sqrt(np.mean(ea**2))) if ea.size else 0.0,
        settling_time=settling, travel=float(np.sum(np.abs(np.diff(dl)))),
        max_rate=float(rate.max()) if rate.size else 0.0, violations=violations,
        variance=float(np.var(ea)) if ea.size else 0.0,
    )


def span_tension_metrics(result, k: int) -> dict[str, float]:
    """Actuator stroke and print-span tension figures of colour ``k``'s span.

    Colour ``k`` is corrected in print span ``k - 1`` (cylinder k-1 to k).

    Returns
    -------
    dict
        ``stroke_peak`` [m]: max |dl_k|, the actuator's peak excursion (the
        compensator roll's span change, or with the ELS phase actuator the
        phase correction as surface length r dphi); ``tension_std`` [N]: the
        standard deviation of the span's tension ``T_{k-1}`` over the run
        (with a cooling roller, its load-cell sub-span's); ``tension_std_behind``
        [N]: that of the sub-span behind the roller ``Td_{k-1}`` (NaN without
        a roller in the span).
    """
    dl = result.signals[f"dl_{k}"]
    behind = result.signals.get(f"Td_{k - 1}")
    return {"stroke_peak": float(np.max(np.abs(dl))) if dl.size else 0.0,
            "tension_std": float(np.std(result.signals[f"T_{k - 1}"])),
            "tension_std_behind": float(np.std(behind)) if behind is not None else float("nan")}


def scenario_onset(scenario) -> float:
    """When the scenario's disturbance starts [s]: for a ramp the drive
    announces ahead, the announcement (what a controller does from then on
    is scored)."""
    if scenario.ramp_to is not None:
        return scenario.ramp_start - scenario.ramp_notice
    if scenario.tension_step_size:
        return scenario.tension_step_time
    if scenario.splice_time is not None:
        return scenario.splice_time
    return 0.0
