"""Registration error from the recorded history (eq 1, 18, 19, 20).

The registration error is an *output* of the strain, speed and compensator
histories; in open loop it does not feed back into the dynamics.  The
simulator therefore integrates the running integrals eq 1 needs as ODE states
(``Ic_k`` for eq 1/18, ``Ia_k``/``Ib_k`` for the absolute-strain form of
eq 20) and evaluates the delayed terms here from the history, in material
coordinates:

* the web length that has passed nip j is ``S_j(t) = r_Im theta_Im_j(t)``
  (eq 18: the web moves with the impression roll);
* tau_1 solves ``S_j(t) - S_j(t - tau_1) = l + dl(t - tau_1)``: the time
  the web now arriving at cylinder k took to travel the span (as long as it
  was when that web entered it), so it follows a changing line speed exactly;
* tau_2 solves the same with the fixed path from the compensator to
  cylinder k, ``(1 - f) l``.

Colour k is registered against colour k-1 (upstream cylinder j = k - 1); the
compensator dl_k sits in span j.  Before t = 0 the press is taken to have run
at its initial steady state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class History:
    """Recorded outputs on a time grid (one row per name).

    ``origin`` holds values at t = 0 when the history is a later window
    (cylinder position deviations are measured from their t = 0 value).
    """

    t: np.ndarray
    data: dict[str, np.ndarray]
    origin: dict[str, float] = field(default_factory=dict)

    def at_origin(self, name: str) -> float:
        return self.origin.get(name, float(self.data[name][0]))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]


def _extend_back(t: np.ndarray, y: np.ndarray, slope: float, t_pad: float,
                 n_pad: int) -> tuple[np.ndarray, np.ndarray]:
    tp = np.linspace(-t_pad, 0.0, n_pad + 1)[:-1]
    return np.concatenate([tp, t]), np.concatenate([y[0] + slope * tp, y])


def _material_times(hist: History, model, k: int, te: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Times t - tau_1 and t - tau_2 for the web reaching cylinder k at ``te``.

    tau_1: the web now at cylinder k entered the span at nip j = k - 1 when
    the span was l + dl(t - tau_1) long: S_j(t) - S_j(t - tau_1) = l +
    dl(t - tau_1), solved by fixed-point iteration (a contraction: the
    compensator moves far slower than the web).  tau_2: it passed the
    compensator, whose downstream leg (1 - f) l the paper takes as fixed
    ("the distance traveled by the web once it is past the compensator will
    always be the same").
    """
    t = hist.t
    j = k - 1
    S = hist[f"S{j}"]
    v0 = max(float(hist[f"V{j}"][0]), 1e-3)
    t_pad = 3.0 * float(np.max(hist[f"L{k}"])) / v0 + 1.0
    tS, Sx = _extend_back(t, S, float(hist[f"V{j}"][0]), t_pad, 400)
    Sx = np.maximum.accumulate(Sx)  # material coordinate never runs back
    Sj = np.interp(te, t, S)
    L = hist[f"L{k}"]
    t1 = np.interp(Sj - np.interp(te, t, L), Sx, tS)
    for _ in range(4):
        t1 = np.interp(Sj - np.interp(t1, t, L, left=L[0]), Sx, tS)
    t2 = np.interp(Sj - np.interp(te, t, hist[f"Ldown{k}"]), Sx, tS)
    return t1, t2


def registration_error(hist: History, model, times: np.ndarray | None = None,
                       units=None) -> dict[int, np.ndarray]:
    """True registration error e_k(t) [m] for k = 2..N (eq 1 / 18 / 20).

    e_k = l - [I(t) - I(t - tau_1)] - [a_k(t) - a_j(t - tau_1)/(1 + eb(t))]
          - [dl(t - tau_2) - dl(t - tau_1)]

    with I the running integral of the web speed at nip j over 1 + eb (eq 1's
    first integral; eq 18: the web speed is the impression roll's), a the
    cylinder surface-arc deviations and eb = eps_j - eps_{j-1}.  The last
    term is eq 1's span-change integral with the sign that makes the
    kinematics right: a mark that was upstream of the compensator when it
    moved travels the changed path, one already past it does not, and a
    lasting change dl shifts the register by -dl (README, "Modelling
    decisions").

    Parameters
    ----------
    hist : History
        Recorded outputs (``S``, ``L``, ``Ldown``, ``Ic``/``Ia``/``Ib``,
        ``arc``, ``dl``, ``eps``, ``V``) from t = 0.
    model : PressModel
        The model that produced them (which effects act where).
    times : array, optional
        Where to evaluate (default: the history grid).
    units : iterable of int, optional
        Colours to evaluate (default: 2..N).
    """
    t = hist.t
    te = t if times is None else np.asarray(times, dtype=float)
    pl = model.plant
    out: dict[int, np.ndarray] = {}
    for k in (range(2, pl.n_units + 1) if units is None else units):
        j = k - 1
        t1, t2 = _material_times(hist, model, k, te)
        t_pad = float(te[-1] - min(t1.min(), 0.0)) + 1.0 if len(te) else 1.0
        l_nom = pl.unit(j).span_length
        eps_bar = np.interp(te, t, hist[f"eps{j}"] - hist[f"eps{j - 1}"])
        arc_k = np.interp(te, t, hist[f"arc{k}"] - hist.at_origin(f"arc{k}"))
        arc_j = hist[f"arc{j}"] - hist.at_origin(f"arc{j}")
        arc_j_d = np.interp(t1, t, arc_j, left=0.0)
        V0 = float(hist[f"V{j}"][0])
        if model.differential[k - 1]:
            Ic = hist[f"Ic{k}"]
            rate0 = V0 / (1 + float(hist[f"eps{j}"][0] - hist[f"eps{j - 1}"][0]))
            tI, Icx = _extend_back(t, Ic, rate0, t_pad, 400)
            first = np.interp(te, t, Ic) - np.interp(t1, tI, Icx)  # first integral of eq 1
            cyl = arc_k - arc_j_d / (1 + eps_bar)  # bracket of eq 1
        else:
            Ia, Ib = hist[f"Ia{k}"], hist[f"Ib{k}"]
            # before t = 0 both integrands equal the steady web speed
            eps_star = model.P.value("line.reference_strain")
            rate0 = V0 * (1 + eps_star) / (1 + float(hist[f"eps{j}"][0]))
            tB, Ibx = _extend_back(t, Ib, rate0, t_pad, 400)
            first = np.interp(te, t, Ia) - np.interp(t1, tB, Ibx)
            cyl = arc_k - arc_j_d
        e = l_nom - first - cyl
        if model.span_change[k - 1]:
            dl = hist[f"dl{k}"]
            e = e - (np.interp(t2, t, dl, left=dl[0]) - np.interp(t1, t, dl, left=dl[0]))
        out[k] = e
    return out


def transport_delays(hist: History, model, times: np.ndarray | None = None
                     ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """tau_1 and tau_2 [s] of every colour k = 2..N at ``times``."""
    te = hist.t if times is None else np.asarray(times, dtype=float)
    out = {}
    for k in range(2, model.N + 1):
        t1, t2 = _material_times(hist, model, k, te)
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
