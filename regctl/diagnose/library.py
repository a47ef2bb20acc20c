"""The candidate library: every effect that is off somewhere in the plant, at
each place it could act, and what could not be tested (a stated limitation).
"""

from __future__ import annotations

from ..model import crank_frequency
from ..plant import Plant
from .candidates import (
    Candidate,
    ShaftComplianceCandidate,
    SwitchCandidate,
    WebSlipCandidate,
    inert_reason,
    on_units,
)
from .lines import DoctorBladeCandidate, EccentricityCandidate


def build_library(plant: Plant, *, est_duration: float, speed: float, channel_fs: float,
                  min_periods: float = 8.0, exclude: set[str] | None = None
                  ) -> tuple[list[Candidate], list[str]]:
    """Every effect that is off somewhere in ``plant``, at each place it could act.

    Parameters
    ----------
    plant : Plant
        The current model.
    est_duration : float
        Length of the estimation part [s].
    speed : float
        Median line speed of the record [m/s].
    channel_fs : float
        Sample rate of the tension channels [Hz].
    min_periods : float
        A line candidate is tested only if the estimation part holds this
        many periods of its fundamental (harmonic regression at a known
        frequency; DISCREPANCY.md: about 10).
    exclude : set of str
        Labels not to offer (already added).

    Returns
    -------
    (candidates, limitations)
        ``limitations`` says which candidates could not be tested and why.
    """
    exclude = exclude or set()
    n = plant.n_units
    cands: list[Candidate] = []
    lim: list[str] = []
    db_on = on_units(plant, "doctor_blade")
    for k in range(1, n + 1):
        if k in db_on:
            continue
        f = crank_frequency(plant, k, speed)
        if est_duration * f < min_periods:
            lim.append(f"doctor_blade@{k} not tested: the estimation part ({est_duration:.0f} s)"
                       f" holds {est_duration * f:.1f} crank periods at {f:.4g} Hz; at least "
                       f"{min_periods:g} are needed to resolve the line (record at least "
                       f"{min_periods / f / 0.6 + 30:.0f} s)")
            continue
        c = DoctorBladeCandidate(k, plant, amplitude_free=not db_on)
        if db_on:
            c.notes.append("blade parameters are shared by all units in the model: only the "
                           "crank phase of this unit is fitted")
        cands.append(c)
    ec_on = on_units(plant, "cylinder_eccentricity")
    for k in range(1, n + 1):
        if k in ec_on:
            continue
        f = speed / plant.unit(k).circumference
        if f >= 0.5 * channel_fs:
            lim.append(f"cylinder_eccentricity@{k} not tested: its line at {f:.3g} Hz is above "
                       f"the Nyquist frequency of the tension log ({0.5 * channel_fs:.3g} Hz)")
            continue
        if est_duration * f < min_periods:
            lim.append(f"cylinder_eccentricity@{k} not tested: {est_duration * f:.1f} "
                       "revolutions in the estimation part")
            continue
        cands.append(EccentricityCandidate(k, plant, amplitude_free=not ec_on))
    for k in sorted(set(range(1, n + 1)) - on_units(plant, "web_slip")):
        cands.append(WebSlipCandidate(k))
    if not plant.effect("shaft_compliance").enabled:
        why = inert_reason(plant, "shaft_compliance")
        if why is None:
            cands.append(ShaftComplianceCandidate())
        else:
            lim.append(f"shaft_compliance not tested: {why}")
    for eid in ("compensator_span_change", "differential_strain"):
        off = sorted(set(range(2, n + 1)) - on_units(plant, eid))
        why = inert_reason(plant, eid)
        if why is not None:
            if off:
                lim.append(f"{eid} not tested: {why}")
            continue
        for k in off:
            cands.append(SwitchCandidate(eid, k, {k}))
        if eid == "differential_strain" and len(off) >= 2:
            cands.append(SwitchCandidate(eid, None, set(off)))
    out = [c for c in cands if c.label not in exclude]
    return out, lim

