"""Interaction between the print units, from the linear plants (issue 26).

The reference paper (Seshadri, Pagilla & Lynch) ends by recommending that the
interaction between units be analysed.  This module does it on the linear
plants of :mod:`regctl.linearize` at every speed of a grid (by default the
press's minimum, nominal and maximum speed), in two complementary ways:

1. **Relative gain array over frequency** of the compensator commands
   u_2..u_N to the registers e_2..e_N, on the exact-delay frequency response
   G(jw) (:meth:`regctl.linearize.LinearPlant.frequency_response`):

       Lambda(jw) = G(jw) o (G(jw)^-1)^T        (o: element-wise product),

   summarised by the diagonal's |lambda_kk|, the largest off-diagonal
   |lambda| and the RGA number ||Lambda - I||_sum.  Every row and column of
   Lambda sums to 1; Lambda = I for a decoupled plant, and for a *triangular*
   one too: when corrections act downstream only (the web carries them one
   way), the RGA says nothing about that one-way coupling, which is why
2. **how far a step travels downstream** is measured in the time domain: the
   register response of every colour to a unit step of compensator k (held
   from t = 0 on the per-repeat plant, i.e. at the mark instants), its peak,
   final value and settling time; and the same for two disturbances at
   unit k: a torque step on print cylinder k (input ``tau_blade_k``: a
   change of doctor-blade load or bearing drag, the plant's torque input)
   and a step of the web compliance of span k - 1, the span entering unit k
   (input ``compliance_{k-1}``: a strain disturbance such as a change of web
   material, the cause the paper finds dominant).

From the numbers, :func:`reading` writes the plain-language reading the
report shows.  Units: SI inside (m per m of compensator step, m per N m,
m per unit of relative compliance, s, Hz for frequencies);
:meth:`InteractionResult.to_dict` names every unit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import RegctlError
from .linearize import Linearizer, LinearPlant
from .plant import Plant

#: Points of the log frequency grid.
N_FREQUENCIES = 300

#: The grid starts this factor below the slowest span's transit rate V / l.
BELOW_SPAN = 30.0

#: Settling band: a fraction of the largest peak of the input's response.
SETTLE_FRACTION = 0.02

#: Relative compliance step of the strain disturbance (1 %).
COMPLIANCE_STEP = 0.01

#: Disturbance kinds: key -> (input name of unit k, description, SI unit of the input).
DISTURBANCES = {
    "torque": ("tau_blade_{k}", "torque step on print cylinder k (doctor-blade load or "
               "bearing drag; input tau_blade_k)", "N m"),
    "strain": ("compliance_{j}", "step of the web compliance 1/E of span k-1, the span "
               "entering unit k (input compliance_{k-1}; a change of web material)", "-"),
}


class InteractionError(RegctlError, ValueError):
    """The interaction analysis cannot be made as asked (speeds, plant)."""


# --------------------------------------------------------------------- RGA
def relative_gain_array(G: np.ndarray) -> np.ndarray:
    """Relative gain array ``G o (G^-1)^T`` of a square matrix or a stack.

    Parameters
    ----------
    G : numpy.ndarray
        Shape (n, n) or (..., n, n), real or complex.

    Returns
    -------
    numpy.ndarray
        Same shape; NaN where ``G`` is singular.
    """
    G = np.asarray(G)
    if G.ndim < 2 or G.shape[-1] != G.shape[-2]:
        raise InteractionError(f"relative gain array: expected square matrices, got shape "
                               f"{G.shape}")
    flat = G.reshape((-1,) + G.shape[-2:])
    out = np.full(flat.shape, np.nan, dtype=np.result_type(G.dtype, float))
    for i, M in enumerate(flat):
        try:
            out[i] = M * np.linalg.inv(M).T
        except np.linalg.LinAlgError:
            pass
    return out.reshape(G.shape)


def rga_number(L: np.ndarray) -> np.ndarray:
    """``sum |Lambda - I|`` over the last two axes (0 for a decoupled plant)."""
    L = np.asarray(L)
    return np.sum(np.abs(L - np.eye(L.shape[-1])), axis=(-2, -1))


def frequency_grid(lp: LinearPlant, n: int = N_FREQUENCIES) -> np.ndarray:
    """Log grid [rad/s] from :data:`BELOW_SPAN` below the slowest span's V / l
    to the Nyquist frequency of the print repeat (pi / repeat period)."""
    op = lp.operating_point.outputs
    rates = [op[f"V_{d.unit - 1}"] / op[f"L_{d.unit}"] for d in lp.delays]
    if not rates:
        rates = [lp.speed / 5.0]
    repeat = lp.dt if lp.per_repeat else min(d.tau1 for d in lp.delays) / 5.0 \
        if lp.delays else 1.0
    w_lo, w_hi = min(rates) / BELOW_SPAN, math.pi / repeat
    return np.logspace(math.log10(w_lo), math.log10(w_hi), n)


@dataclass(frozen=True, eq=False)
class RgaResult:
    """The RGA of compensators to registers over frequency at one speed.

    Attributes
    ----------
    units : tuple[int, ...]
        Colours 2..N (command u_k drives register e_k).
    frequency : numpy.ndarray
        Frequencies [Hz], shape (F,).
    diagonal : numpy.ndarray
        |lambda_kk|, shape (K, F).
    offdiagonal_max : numpy.ndarray
        Largest off-diagonal |lambda| at each frequency, shape (F,).
    number : numpy.ndarray
        RGA number sum |Lambda - I| at each frequency, shape (F,).
    steady_state_number : float
        RGA number at zero frequency.
    """

    units: tuple[int, ...]
    frequency: np.ndarray
    diagonal: np.ndarray
    offdiagonal_max: np.ndarray
    number: np.ndarray
    offdiagonal_pair: np.ndarray  # (F, 2): (row colour, column unit) of the largest
    steady_state_number: float

    def peak(self) -> dict:
        """Where the diagonal departs most from 1 and the RGA number peaks."""
        if not len(self.units) or not np.any(np.isfinite(self.number)):
            return {"rga_number_max": 0.0 if len(self.units) <= 1 else math.nan}
        dev = np.abs(self.diagonal - 1.0)
        k, f = np.unravel_index(np.nanargmax(dev), dev.shape)
        j = int(np.nanargmax(self.number))
        o = int(np.nanargmax(self.offdiagonal_max)) if len(self.units) > 1 else j
        band = _band(self.frequency, self.number, j)
        quiet = self.frequency[self.number < 0.1]
        below = quiet[quiet < self.frequency[j]]
        large = self.frequency[self.number >= 1.0]
        return {"diagonal_departure_unit": self.units[k],
                "diagonal_departure_hz": float(self.frequency[f]),
                "diagonal_departure_value": float(self.diagonal[k, f]),
                "diagonal_min": float(np.nanmin(self.diagonal)),
                "diagonal_max": float(np.nanmax(self.diagonal)),
                "offdiagonal_max": float(self.offdiagonal_max[o]),
                "offdiagonal_max_hz": float(self.frequency[o]),
                "offdiagonal_max_pair": [int(x) for x in self.offdiagonal_pair[o]],
                "rga_number_max": float(self.number[j]),
                "rga_number_max_hz": float(self.frequency[j]),
                "band_hz": band,
                "quiet_below_hz": float(below.max()) if len(below) else None,
                "large_from_hz": float(large.min()) if len(large) else None,
                "steady_state_number": self.steady_state_number}

    def to_dict(self) -> dict:
        return {"units": list(self.units), "frequency_hz": self.frequency.tolist(),
                "diagonal_abs": self.diagonal.tolist(),
                "offdiagonal_max_abs": self.offdiagonal_max.tolist(),
                "rga_number": self.number.tolist(), **self.peak()}


def _band(f: np.ndarray, y: np.ndarray, j: int) -> list[float]:
    """The contiguous frequency range around index ``j`` where ``y`` stays at
    half its value there or more [Hz]."""
    half = 0.5 * y[j]
    lo = j
    while lo > 0 and y[lo - 1] >= half:
        lo -= 1
    hi = j
    while hi < len(y) - 1 and y[hi + 1] >= half:
        hi += 1
    return [float(f[lo]), float(f[hi])]


def _commands(lp: LinearPlant) -> tuple[list[int], list[str], list[str]]:
    units = [d.unit for d in lp.delays]
    return units, [f"u_{k}" for k in units], [f"e_{k}" for k in units]


def rga_over_frequency(lp: LinearPlant, omega: np.ndarray | None = None) -> RgaResult:
    """:class:`RgaResult` of ``lp``'s compensators to its registers.

    Parameters
    ----------
    lp : LinearPlant
    omega : numpy.ndarray, optional
        Angular frequencies [rad/s] (default :func:`frequency_grid`).
    """
    w = frequency_grid(lp) if omega is None else np.asarray(omega, float)
    units, u, e = _commands(lp)
    ii = [lp.inputs.index(n) for n in u]
    oo = [lp.outputs.index(n) for n in e]
    H = lp.frequency_response(np.r_[0.0, w], exact=True)[np.ix_(oo, ii)]
    G = np.moveaxis(H, 2, 0)  # (F + 1, K, K)
    L = relative_gain_array(G)
    K = len(units)
    off = np.abs(L) * (1 - np.eye(K))
    flat = off.reshape(len(L), -1).argmax(axis=1)
    pair = np.array([[units[i // K], units[i % K]] for i in flat]) if K else \
        np.zeros((len(L), 2), int)
    num = rga_number(L)
    return RgaResult(tuple(units), w / (2 * np.pi), np.abs(np.diagonal(L[1:], axis1=1,
                                                                         axis2=2)).T,
                     off[1:].max(axis=(1, 2)) if K > 1 else np.zeros(len(w)), num[1:],
                     pair[1:], float(num[0]))


# --------------------------------------------------------------- steps
@dataclass(frozen=True, eq=False)
class StepPropagation:
    """Register responses of every colour to a unit step at each unit.

    ``peak[i, m]`` is the register error of colour ``colours[m]`` where its
    magnitude is largest after a unit step of input ``inputs[i]`` (signed),
    ``final[i, m]`` its final value (the exact zero-frequency gain),
    ``settle[i, m]`` the time after which it stays within the band of its
    final value (:data:`SETTLE_FRACTION` of the largest peak of that step's
    response) [s]; NaN: not settled within the horizon.

    Attributes
    ----------
    kind : str
        ``compensator``, or a key of :data:`DISTURBANCES`.
    description : str
    input_unit : str
        SI unit of the input step (m, N m, -); the responses are in m per it.
    units : tuple[int, ...]
        The unit k of each step.
    inputs : tuple[str, ...]
        Plant input of each step.
    colours : tuple[int, ...]
        Colours 2..N.
    peak, final, settle, peak_time : numpy.ndarray
        Shape (len(units), len(colours)); [m per input unit], [s].
    t : numpy.ndarray
        Sample instants [s] of the traces.
    traces : numpy.ndarray
        Shape (len(units), len(colours), len(t)) [m per input unit].
    """

    kind: str
    description: str
    input_unit: str
    units: tuple[int, ...]
    inputs: tuple[str, ...]
    colours: tuple[int, ...]
    peak: np.ndarray
    final: np.ndarray
    settle: np.ndarray
    peak_time: np.ndarray
    t: np.ndarray
    traces: np.ndarray

    def to_dict(self, traces: bool = False) -> dict:
        d = {"kind": self.kind, "description": self.description,
             "response_unit": f"m per {self.input_unit}" if self.input_unit != "-"
             else "m per unit relative compliance",
             "units": list(self.units), "inputs": list(self.inputs),
             "colours": list(self.colours), "peak": self.peak.tolist(),
             "final": self.final.tolist(), "settle_s": self.settle.tolist(),
             "peak_time_s": self.peak_time.tolist()}
        if traces:
            d["t_s"] = self.t.tolist()
            d["traces"] = self.traces.tolist()
        return d


def _settling(t: np.ndarray, y: np.ndarray, final: float, band: float) -> float:
    out = np.flatnonzero(np.abs(y - final) > band)
    if not len(out):
        return 0.0
    if out[-1] >= len(t) - max(3, len(t) // 10):  # still outside near the end
        return math.nan
    return float(t[out[-1] + 1])


def horizon(lp: LinearPlant) -> float:
    """How long the step responses run [s]: the web's travel through every
    print span plus twenty span transits for the tension loops to settle."""
    taus = [d.tau1 + d.onset for d in lp.delays] or [lp.speed]
    return float(sum(taus) + 20 * max(taus))


def step_propagation(lp: LinearPlant, kind: str = "compensator") -> StepPropagation:
    """Unit steps at every unit on the discrete plant ``lp`` (held from t = 0).

    Parameters
    ----------
    lp : LinearPlant
        A discrete plant (sampled once per repeat: the registers at the mark
        instants).
    kind : str
        ``compensator`` (u_k, k = 2..N), ``torque`` (tau_blade_k, k = 1..N) or
        ``strain`` (compliance_{k-1}, k = 1..N).
    """
    if lp.method != "discrete":
        raise InteractionError(f"step responses need a discrete plant; got a {lp.method!r} "
                               "one (linearise with per_repeat=True)")
    colours, _, e = _commands(lp)
    N = max(colours, default=1)
    if kind == "compensator":
        units = list(colours)
        inputs = [f"u_{k}" for k in units]
        desc, unit = "unit step of compensator k (command u_k held from t = 0)", "m"
    elif kind in DISTURBANCES:
        tmpl, desc, unit = DISTURBANCES[kind]
        units = list(range(1, N + 1))
        inputs = [tmpl.format(k=k, j=k - 1) for k in units]
        keep = [i for i, n in enumerate(inputs) if n in lp.inputs]
        units, inputs = [units[i] for i in keep], [inputs[i] for i in keep]
    else:
        raise InteractionError(f"step kind {kind!r}: expected 'compensator' or one of "
                               f"{', '.join(DISTURBANCES)}")
    n = int(math.ceil(horizon(lp) / lp.dt)) + 1
    t = np.arange(n) * lp.dt
    traces = np.zeros((len(inputs), len(e), n))
    if inputs and e:
        ss = lp.subsystem(inputs, e)
        A, B, C, D = (np.asarray(M) for M in (ss.A, ss.B, ss.C, ss.D))
        X = np.zeros((A.shape[0], len(inputs)))
        for i in range(n):  # all steps at once: column i is step i's state
            traces[:, :, i] = (C @ X + D).T
            X = A @ X + B
    oo = [lp.outputs.index(name) for name in e]
    ii = [lp.inputs.index(name) for name in inputs]
    final = np.real(lp.frequency_response(np.array([0.0]), exact=True)[np.ix_(oo, ii)][:, :,
                                                                                       0]).T
    idx = np.abs(traces).argmax(axis=2)
    peak = np.take_along_axis(traces, idx[:, :, None], axis=2)[:, :, 0]
    settle = np.full(peak.shape, math.nan)
    for i in range(len(inputs)):
        band = SETTLE_FRACTION * float(np.max(np.abs(peak[i]))) if len(e) else 0.0
        for m in range(len(e)):
            settle[i, m] = _settling(t, traces[i, m], final[i, m], band)
    return StepPropagation(kind, desc, unit, tuple(units), tuple(inputs), tuple(colours), peak,
                           final, settle, t[idx] if idx.size else np.zeros(peak.shape), t,
                           traces)


# ------------------------------------------------------------ per speed, all
@dataclass(frozen=True, eq=False)
class SpeedInteraction:
    """Everything at one speed.

    Attributes
    ----------
    speed : float
        Line speed [m/s].
    repeat : float
        Sample period of the step responses (one print repeat) [s].
    rga : RgaResult
    steps : dict[str, StepPropagation]
        ``compensator`` and the :data:`DISTURBANCES`.
    """

    speed: float
    repeat: float
    rga: RgaResult
    steps: dict[str, StepPropagation]

    def downstream(self) -> dict:
        """How far a compensator step travels: peak |e_m| over peak |e_k| for
        the colours d = m - k after its own (d = 0 is 1), worst over k, and
        the largest upstream (m < k) ratio."""
        s = self.steps["compensator"]
        units, cols = list(s.units), list(s.colours)
        own = np.array([abs(s.peak[i, cols.index(k)]) for i, k in enumerate(units)])
        ratio = np.abs(s.peak) / np.where(own > 0, own, np.nan)[:, None]
        by: dict[int, dict] = {}
        upstream = {"ratio": 0.0, "unit": None, "colour": None}
        for i, k in enumerate(units):
            for m, c in enumerate(cols):
                r = float(ratio[i, m])
                if c < k and r > upstream["ratio"]:
                    upstream = {"ratio": r, "unit": k, "colour": c}
                if c > k:
                    d = by.setdefault(c - k, {"ratio": -1.0})
                    if r > d["ratio"]:
                        by[c - k] = {"ratio": r, "unit": k, "colour": c,
                                     "peak_time_s": float(s.peak_time[i, m])}
        return {"ratio": ratio.tolist(), "by_distance": {str(d): v for d, v in
                                                         sorted(by.items())},
                "upstream": upstream}

    def to_dict(self, traces: bool = False) -> dict:
        return {"speed": self.speed, "repeat_s": self.repeat, "rga": self.rga.to_dict(),
                "steps": {k: v.to_dict(traces) for k, v in self.steps.items()},
                "downstream": self.downstream()}


def interaction_at(lp: LinearPlant) -> SpeedInteraction:
    """RGA and step propagation of the per-repeat plant ``lp``."""
    steps = {"compensator": step_propagation(lp, "compensator")}
    for kind in DISTURBANCES:
        steps[kind] = step_propagation(lp, kind)
    return SpeedInteraction(float(lp.speed), float(lp.dt), rga_over_frequency(lp), steps)


@dataclass(frozen=True, eq=False)
class InteractionResult:
    """The interaction analysis of one press over a speed grid.

    Attributes
    ----------
    plant : str
    fingerprint : str
    n_units : int
    speeds : tuple[SpeedInteraction, ...]
    reading : tuple[str, ...]
        Plain-language reading (:func:`reading`).
    seconds : float
        Wall time of the analysis (the linearisations included when made here).
    """

    plant: str
    fingerprint: str
    n_units: int
    speeds: tuple[SpeedInteraction, ...]
    reading: tuple[str, ...] = field(default=())
    seconds: float = math.nan

    def to_dict(self, traces: bool = False) -> dict:
        """Plain JSON types; SI units (frequencies in Hz), named in ``units``."""
        from . import __version__

        return {"format": "regctl.interaction", "regctl_version": __version__,
                "plant": self.plant, "fingerprint": self.fingerprint,
                "n_units": self.n_units,
                "units": {"frequency": "Hz", "time": "s", "speed": "m/s",
                          "compensator response": "m per m of compensator step",
                          "torque response": "m per N m on the cylinder",
                          "strain response": "m per unit relative compliance (1 = +100 %)"},
                "definitions": {
                    "rga": "Lambda(jw) = G(jw) o (G(jw)^-1)^T of the compensator commands "
                           "u_2..u_N to the registers e_2..e_N, exact-delay frequency "
                           "response; rga_number = sum |Lambda - I|",
                    "steps": "unit steps held from t = 0 on the per-repeat linear plant "
                             "(registers at the mark instants); peak: the signed value of "
                             "largest magnitude; final: zero-frequency gain; settle_s: from "
                             f"then on within {100 * SETTLE_FRACTION:g} % of the step's "
                             "largest peak of the final value (NaN: not within the horizon)",
                    "downstream": "peak |e_m| / peak |e_k| after a step of compensator k, "
                                  "worst over k for each distance m - k"},
                "speeds": [s.to_dict(traces) for s in self.speeds],
                "reading": list(self.reading), "seconds": self.seconds}


def analyse(plant: Plant, speeds: Sequence[float] | None = None, *,
            plants: dict[float, LinearPlant] | None = None) -> InteractionResult:
    """The interaction analysis of ``plant`` at ``speeds``.

    Parameters
    ----------
    plant : Plant
    speeds : sequence of float, optional
        Line speeds [m/s]; default the plant's minimum, nominal and maximum.
    plants : dict, optional
        Per-repeat linear plants already made, by speed (the report's); the
        others are linearised here.

    Raises
    ------
    InteractionError
        No speeds, a repeated speed.
    PlantFileError
        A speed outside the plant's range.
    """
    t0 = time.perf_counter()
    line = plant.line
    speeds = [line.min_speed, line.nominal_speed, line.max_speed] if speeds is None \
        else [float(v) for v in speeds]
    if not speeds:
        raise InteractionError("no speeds: give at least one line speed in m/s")
    if len(set(speeds)) != len(speeds):
        raise InteractionError(f"speeds {speeds}: each speed may appear only once")
    for v in speeds:
        plant.check_speed(v, "interaction speed")
    have = dict(plants or {})
    lin = None
    out = []
    for v in sorted(speeds):
        lp = have.get(v)
        if lp is None or not lp.per_repeat:
            lin = lin or Linearizer(plant)
            lp = lin.linearize(v, per_repeat=True)
        out.append(interaction_at(lp))
    res = InteractionResult(plant.name, plant.fingerprint(), plant.n_units, tuple(out))
    return InteractionResult(res.plant, res.fingerprint, res.n_units, res.speeds,
                             tuple(reading(res)), time.perf_counter() - t0)


# ---------------------------------------------------------------- reading
def _pct(x: float) -> str:
    return f"{100 * x:.0f} %" if x >= 0.01 else f"{100 * x:.1g} %"


def _hz(f: float) -> str:
    return f"{f:.2g} Hz"


def _speed(v: float) -> str:
    return f"{60 * v:.0f} m/min"


def reading(result: InteractionResult) -> list[str]:
    """The plain-language reading of ``result``, one sentence group per line.

    Every figure in it is one of ``result``'s; nothing else is asserted.
    """
    lines = []
    K = max(result.n_units - 1, 0)
    for s in result.speeds:
        d = s.downstream()
        by = d["by_distance"]
        comp = s.steps["compensator"]
        head = f"At {_speed(s.speed)}: "
        if K == 0:
            lines.append(head + "the press has no compensator; there is nothing to interact.")
            continue
        if not by:
            text = (head + "one compensator only (colour 2): no other compensator to interact "
                    "with, the RGA is 1 at every frequency.")
        else:
            parts = []
            for dist, e in by.items():
                nth = {"1": "the next colour", "2": "the one after"}.get(dist,
                                                                         f"colour k+{dist}")
                parts.append(f"{nth} by up to {_pct(e['ratio'])} (unit {e['unit']} on colour "
                             f"{e['colour']}, peak {e['peak_time_s']:.0f} s after the step)")
            text = head + "a correction at unit k moves " + "; ".join(parts[:3])
            if len(parts) > 3:
                far = max(by.items(), key=lambda kv: int(kv[0]))[1]
                text += f"; the farthest colour (k+{max(int(x) for x in by)}) by " \
                        f"{_pct(far['ratio'])}"
            text += ", each as a share of the peak it gives its own colour."
            up = d["upstream"]
            text += (f" Upstream colours move by at most {_pct(up['ratio'])} (unit {up['unit']}"
                     f" on colour {up['colour']}): not through the web, which carries a "
                     "correction downstream only, but through the mechanical line (the "
                     "shaft's twist, the line drive's speed loop)." if up["unit"] is not None
                     else " No upstream colour moves.")
        own = [comp.final[i, list(comp.colours).index(k)] for i, k in enumerate(comp.units)]
        others = [abs(comp.final[i, m]) for i, k in enumerate(comp.units)
                  for m, c in enumerate(comp.colours) if c != k]
        text += (f" Lasting effect: {1e3 * float(np.mean(own)):+.0f} µm per mm on its own "
                 f"colour, at most {1e3 * max(others, default=0.0):.2g} µm per mm on any "
                 "other (steady-state RGA number "
                 f"{s.rga.steady_state_number:.2g}).")
        if K > 1:
            p = s.rga.peak()
            lo, hi = p["band_hz"]
            text += (f" The units interact most at {lo:.2g}-{hi:.2g} Hz: RGA number up to "
                     f"{p['rga_number_max']:.3g} at {_hz(p['rga_number_max_hz'])}, the "
                     f"diagonal departing most from 1 at unit {p['diagonal_departure_unit']} "
                     f"(|λ| = {p['diagonal_departure_value']:.2g} at "
                     f"{_hz(p['diagonal_departure_hz'])}), the largest off-diagonal |λ| "
                     f"{p['offdiagonal_max']:.3g} (colour {p['offdiagonal_max_pair'][0]}, "
                     f"unit {p['offdiagonal_max_pair'][1]})")
            q, big = p["quiet_below_hz"], p["large_from_hz"]
            text += (f"; below {_hz(q)} the RGA number stays under 0.1" if q else "")
            text += (f", it first reaches 1 at {_hz(big)}." if big else
                     "; it stays under 1 everywhere.")
        tq = s.steps["torque"]
        if len(tq.units):
            i, m = np.unravel_index(np.argmax(np.abs(tq.peak)), tq.peak.shape)
            last = 1e6 * tq.final[i, m]
            text += (f" A torque step on cylinder {tq.units[i]} moves colour {tq.colours[m]} "
                     f"most, {1e6 * abs(tq.peak[i, m]):.2g} µm per N m"
                     + (f" (lasting {last:+.2g} µm per N m: the line's twist under the "
                        "torque)." if abs(last) >= 0.01 * 1e6 * abs(tq.peak[i, m]) else
                        ", none of it lasting."))
        st = s.steps["strain"]
        if len(st.units):
            i, m = np.unravel_index(np.argmax(np.abs(st.peak)), st.peak.shape)
            reach = [c for c in st.colours
                     if abs(st.peak[i, list(st.colours).index(c)])
                     >= 0.1 * abs(st.peak[i, m])]
            where = (f"colours {reach[0]}-{reach[-1]}" if reach[-1] > reach[0] else
                     f"colour {reach[0]} only")
            text += (f" A 1 % compliance step in span {st.units[i] - 1} moves colour "
                     f"{st.colours[m]} most, {1e6 * COMPLIANCE_STEP * abs(st.peak[i, m]):.2g} µm"
                     f"; {where} by 10 % of that or more.")
        lines.append(text)
    if K > 1 and len(result.speeds) > 1:
        f = [(s.speed, s.rga.peak()["large_from_hz"]) for s in result.speeds]
        if all(hz for _, hz in f):
            per = [hz / v for v, hz in f]
            scaled = max(per) <= 1.25 * min(per)
            lines.append("Where the RGA number first reaches 1: " + ", ".join(
                f"{_hz(hz)} at {_speed(v)}" for v, hz in f) + (
                "; in proportion to the line speed within 25 %, i.e. at a fixed number of "
                "print repeats: the web's transit sets it." if scaled else
                "; not in proportion to the line speed."))
        worst = max(((s, e) for s in result.speeds
                     for e in s.downstream()["by_distance"].values()),
                    key=lambda se: se[1]["ratio"], default=None)
        if worst is not None:
            s, e = worst
            lines.append(f"Strongest interaction: unit {e['unit']} on colour {e['colour']}, "
                         f"{_pct(e['ratio'])} of its own effect at {_speed(s.speed)}.")
    return lines

