"""Registration error from the recorded history (eq 1, 18, 19, 20).

The registration error is an *output* of the strain, speed and compensator
histories; in open loop it does not feed back into the dynamics.  The
simulator therefore integrates the running integrals eq 1 needs as ODE states
(``Ic_k`` for eq 1/18, ``Ia_k``/``Ib_k`` for the absolute-strain form of
eq 20) and evaluates the delayed terms here from the history, in material
coordinates:

* the web length that has passed nip j is ``S_j(t) = r_Im theta_Im_j(t)``
  (eq 18: the web moves with the impression roll);
* tau_1 solves ``S_j(t) - S_j(t - tau_1) = l + dl(t)``: the time the web
  now arriving at cylinder k took to travel the span, so it follows a
  changing line speed exactly;
* tau_2 solves the same with the path length from the compensator to
  cylinder k, ``(1 - f) l + dl / 2``.

Colour k is registered against colour k-1 (upstream cylinder j = k - 1); the
compensator dl_k sits in span j.  Before t = 0 the press is taken to have run
at its initial steady state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class History:
    """Recorded outputs on a time grid (one row per name)."""

    t: np.ndarray
    data: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]


def _extend_back(t: np.ndarray, y: np.ndarray, slope: float, t_pad: float,
                 n_pad: int) -> tuple[np.ndarray, np.ndarray]:
    tp = np.linspace(-t_pad, 0.0, n_pad + 1)[:-1]
    return np.concatenate([tp, t]), np.concatenate([y[0] + slope * tp, y])


def registration_error(hist: History, model, times: np.ndarray | None = None
                       ) -> dict[int, np.ndarray]:
    """True registration error e_k(t) [m] for k = 2..N (eq 1 / 18 / 20).

    Parameters
    ----------
    hist : History
        Recorded outputs (``S``, ``L``, ``Ldown``, ``Ic``/``Ia``/``Ib``,
        ``arc``, ``dl``, ``eps``, ``V``) from t = 0.
    model : PressModel
        The model that produced them (which effects act where).
    times : array, optional
        Where to evaluate (default: the history grid).
    """
    t = hist.t
    te = t if times is None else np.asarray(times, dtype=float)
    pl = model.plant
    out: dict[int, np.ndarray] = {}
    # Pre-history long enough for the slowest span at the initial speed.
    v0 = max(float(hist["V1"][0]), 1e-3)
    t_pad = 3.0 * max(pl.span_length(j) for j in range(1, pl.n_units)) / v0 + 1.0
    n_pad = 400
    for k in range(2, pl.n_units + 1):
        j = k - 1
        S = hist[f"S{j}"]
        tS, Sx = _extend_back(t, S, float(hist[f"V{j}"][0]), t_pad, n_pad)
        Sx = np.maximum.accumulate(Sx)  # material coordinate never runs back
        Sj = np.interp(te, t, S)
        L = np.interp(te, t, hist[f"L{k}"])
        Ld = np.interp(te, t, hist[f"Ldown{k}"])
        t1 = np.interp(Sj - L, Sx, tS)  # t - tau_1
        t2 = np.interp(Sj - Ld, Sx, tS)  # t - tau_2
        l_nom = pl.unit(j).span_length
        eps_bar = np.interp(te, t, hist[f"eps{j}"] - hist[f"eps{j - 1}"])
        arc_k = np.interp(te, t, hist[f"arc{k}"] - hist[f"arc{k}"][0])
        arc_j = hist[f"arc{j}"] - hist[f"arc{j}"][0]
        arc_j_d = np.interp(t1, t, arc_j, left=0.0)
        if model.differential[k - 1]:
            Ic = hist[f"Ic{k}"]
            rate0 = float(hist[f"V{j}"][0] / (1 + hist[f"eps{j}"][0] - hist[f"eps{j - 1}"][0]))
            tI, Icx = _extend_back(t, Ic, rate0, t_pad, n_pad)
            first = np.interp(te, t, Ic) - np.interp(t1, tI, Icx)  # first integral of eq 1
            cyl = arc_k - arc_j_d / (1 + eps_bar)  # bracket of eq 1
        else:
            Ia, Ib = hist[f"Ia{k}"], hist[f"Ib{k}"]
            # before t = 0 both integrands equal the steady web speed
            eps_star = model.P.value("line.reference_strain")
            rate0 = float(hist[f"V{j}"][0] * (1 + eps_star) / (1 + hist[f"eps{j}"][0]))
            tB, Ibx = _extend_back(t, Ib, rate0, t_pad, n_pad)
            first = np.interp(te, t, Ia) - np.interp(t1, tB, Ibx)
            cyl = arc_k - arc_j_d
        e = l_nom - first - cyl
        if model.span_change[k - 1]:
            dl = hist[f"dl{k}"]
            e = e + np.interp(t2, t, dl, left=dl[0]) - np.interp(t1, t, dl, left=dl[0])
        out[k] = e
    return out


def transport_delays(hist: History, model, times: np.ndarray | None = None
                     ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """tau_1 and tau_2 [s] of every colour k = 2..N at ``times``."""
    t = hist.t
    te = t if times is None else np.asarray(times, dtype=float)
    out = {}
    for k in range(2, model.N + 1):
        j = k - 1
        S = hist[f"S{j}"]
        v0 = max(float(hist[f"V{j}"][0]), 1e-3)
        t_pad = 3.0 * float(hist[f"L{k}"][0]) / v0 + 1.0
        tS, Sx = _extend_back(t, S, float(hist[f"V{j}"][0]), t_pad, 400)
        Sx = np.maximum.accumulate(Sx)
        Sj = np.interp(te, t, S)
        t1 = np.interp(Sj - np.interp(te, t, hist[f"L{k}"]), Sx, tS)
        t2 = np.interp(Sj - np.interp(te, t, hist[f"Ldown{k}"]), Sx, tS)
        out[k] = (te - t1, te - t2)
    return out


# --------------------------------------------------------------------------
# Reduced models the paper compares (constant speed, no compensator motion,
# no cylinder speed variation), driven by measured tension traces.
# --------------------------------------------------------------------------
def reduced_registration(t: np.ndarray, eps_up: np.ndarray, eps_down: np.ndarray,
                         speed: float, tau1: float, model: str = "eq19") -> np.ndarray:
    """Registration error of the paper's reduced models from strain traces.

    Parameters
    ----------
    t : array
        Uniform time grid [s].
    eps_up, eps_down : array
        Strain of the spans upstream and downstream of the upstream print
        cylinder (eps_1 and eps_2 of the paper).
    speed : float
        Constant web speed r omega* [m/s].
    tau1 : float
        Transport delay of the span [s].
    model : {"eq19", "eq20"}
        ``eq19``: -de/dt = V/(1 + eb(t)) - V/(1 + eb(t - tau1)),
        eb = eps_2 - eps_1 (the paper's model).  ``eq20``: de/dt =
        V/(1 + eps_2(t)) - V/(1 + eps_1(t - tau1)) (its reference [4]),
        written with eq 19's sign so the two can be compared; both take
        e(0) = 0 and steady strains before t = 0.

    Returns
    -------
    numpy.ndarray
        e(t) [m].
    """
    t = np.asarray(t, dtype=float)
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise ValueError("reduced_registration: time axis must increase strictly")

    def delayed(y: np.ndarray) -> np.ndarray:
        return np.interp(t - tau1, t, y, left=y[0])

    if model == "eq19":
        eb = np.asarray(eps_down) - np.asarray(eps_up)
        rate = -(speed / (1 + eb) - speed / (1 + delayed(eb)))  # eq 19
    elif model == "eq20":
        rate = -(speed / (1 + np.asarray(eps_down)) - speed / (1 + delayed(np.asarray(eps_up))))
        # eq 20 with eq 1's sign; at equal steady strains the rate is zero
        rate = rate - (-(speed / (1 + eps_down[0]) - speed / (1 + eps_up[0])))
    else:
        raise ValueError(f"reduced_registration: model must be 'eq19' or 'eq20', got {model!r}")
    e = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])
    return e
