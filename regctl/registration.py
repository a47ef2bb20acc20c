"""Registration error from the recorded history (eq 1, 18, 19, 20).

The registration error is an *output* of the strain, speed and compensator
histories; in open loop it does not feed back into the dynamics.  The
simulator integrates the running integrals the formulas need as ODE states
(:mod:`regctl.model`) and this module forms the error from the recorded
history, in material coordinates.  Colour k is registered against colour
k-1 (upstream cylinder j = k - 1); the compensator dl_k sits in span j.
One sign convention for every model, eq 1's: a mark that arrives late is
negative, and a lasting compensator move dl shifts the register by -dl.

Three registration models, chosen per colour by the plant
(:func:`regctl.model.registration_model`; docs/registration-model.md
derives them and says why the default is what it is):

``material`` (``[effects.differential_strain]`` off)
    Exact material tracking under the paper's assumptions (no slip between
    web and impression roll, uniform strain in a span).  Web passes nip j
    at V_j / (1 + eps_{j-1}) of unstrained material (eq 3's inflow), counted
    by the state ``Mt_k``.  The web now at nip k passed nip j at t_a with

        Mt_k(t) - Mt_k(t_a) = m_j(t) = L_j(t) / (1 + eps_j(t))

    (the material now in span j), and the register is the arc-length
    difference of the two cylinders at those two instants,

        e_k = l - [A_k(t) - A_j(t_a)],   A = r theta_m / n + arc,

    A the cylinder's surface arc: the rigid synchronous motion plus its
    deviation ``arc`` (wind-up, runout).  To first order in strain this is
    eq 20, de/dt = V/(1 + eps_j(t)) - V/(1 + eps_{j-1}(t - tau1)), with
    eq 1's sign.
``eq1`` (differential strain on, ``[registration] compensator = "eq1"``)
    Eq 1 / 18 as the paper prints it, with the span-change term's sign that
    gives a lasting -dl (README of the model: docs/registration-model.md):

        e_k = l - [I(t) - I(t - tau1)] - [arc_k(t) - arc_j(t - tau1)/(1 + eb(t))]
              - [dl(t - tau2) - dl(t - tau1)] - g [dl(t) - dl(t - tau2)],

    I the running integral ``Ic_k`` of V_j / (1 + eb), eb = eps_j - eps_{j-1};
    tau1 solves S_j(t) - S_j(t - tau1) = L_j(t - tau1) (the span as long as
    when the web entered it), tau2 the same with the path from the
    compensator to cylinder k; g = 1/2 for a roll lengthening both legs of
    the span, 0 for the paper's geometry.
``hybrid`` (differential strain on, ``compensator = "kinematic"``: default)
    Eq 1's strain-difference term for the strain the web carries in, and
    the compensator by material tracking.  The compensator's own strain in
    span j, ``epsC_k`` (eq 3 driven by dl' alone), is taken out of eq 1's
    strain difference, and its effect on the register is material
    tracking's to first order, -(dl - L_j epsC): a move dl starts at once,
    in its own direction, and reaches -dl as the web crosses the span:

        e_k = l - [I(t) - I(t - tau1)] - [arc_k(t) - arc_j(t - tau1)/(1 + eb')]
              - [dl(t) - L_j(t) epsC(t)],

    I the integral of V_j / (1 + eb'), eb' = eps_j - epsC - eps_{j-1},
    tau1 solving S_j(t) - S_j(t - tau1) = l.

``[effects.compensator_span_change]`` off makes the span's length l
wherever a formula uses it (tau1 and the span-change window of ``eq1``,
the material count of ``material``, the -dl of ``hybrid``); the
compensator's strain dynamics stay (the paper's Figs 11-14 neglect "only
span length changes ... and not the strain dynamics").

Before t = 0 the press is taken to have run at its initial steady state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Sign of the static gain of the channel compensator command u_k -> register
#: error e_k, the same in every registration model: a lasting compensator move
#: dl shifts the register by -dl (the convention above; the servo makes a
#: held command u a lasting dl = u).  The designs' gains carry it (u = -C(z) e,
#: C of this sign: :func:`regctl.design.pid.tune_pid`), and a gains file whose
#: proportional or integral gain has the other sign is positive feedback.
COMPENSATOR_CHANNEL_SIGN = -1.0


@dataclass
class History:
    """Recorded outputs on a time grid (one row per name).

    ``origin`` holds values at t = 0 when the history is a later window
    (cylinder position deviations are measured from their t = 0 value).
    ``reference`` is the register reference of each colour [m]: the
    constant an operator's register trim removes (a registered start,
    :func:`regctl.simulate.registered_reference`); it is subtracted from
    every error.
    """

    t: np.ndarray
    data: dict[str, np.ndarray]
    origin: dict[str, float] = field(default_factory=dict)
    reference: dict[int, float] = field(default_factory=dict)

    def at_origin(self, name: str) -> float:
        return self.origin.get(name, float(self.data[name][0]))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]


def _span(model, j: int) -> str:
    """History holding span j's strain along its path (a cooled span's epsE)."""
    return getattr(model, "span_strain_name", lambda i: f"eps{i}")(j)


def _inflow(model, j: int) -> str:
    """History holding the strain span j carries onto cylinder j+1 (a cooled
    span's sub-span downstream of its roller, epsd)."""
    return getattr(model, "inflow_strain_name", lambda i: f"eps{i}")(j)


def _extend_back(t: np.ndarray, y: np.ndarray, slope: float, t_pad: float,
                 n_pad: int) -> tuple[np.ndarray, np.ndarray]:
    tp = np.linspace(-t_pad, 0.0, n_pad + 1)[:-1]
    return np.concatenate([t[0] + tp, t]), np.concatenate([y[0] + slope * tp, y])


def _inverse(hist: History, name: str, slope0: float, t_pad: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """A monotone counter (web travel, material count) on the history grid,
    extended back at its initial rate, for inverse interpolation."""
    tx, yx = _extend_back(hist.t, hist[name], slope0, t_pad, 400)
    return tx, np.maximum.accumulate(yx)  # a count never runs back


def _pad(hist: History, k: int) -> float:
    """How far back an entry time may reach beyond the history [s]."""
    v0 = max(float(hist[f"V{k - 1}"][0]), 1e-3)
    return 3.0 * float(np.max(hist[f"L{k}"])) / v0 + 1.0


def entry_times(hist: History, model, k: int, te: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """When the web reaching cylinder k at ``te`` entered span j = k - 1
    (``t - tau_1``; for the ``material`` model the exact t_a) and when it
    passed the compensator (``t - tau_2``; used by the ``eq1`` model only).

    tau_1 of ``eq1`` solves S_j(t) - S_j(t - tau_1) = L_j(t - tau_1) by
    fixed-point iteration (a contraction: the compensator moves far slower
    than the web); with the span change off, or in the ``hybrid`` model,
    the fixed span l replaces L.
    """
    te = np.asarray(te, dtype=float)
    j = k - 1
    mode = model.registration[k - 1]
    span = model.span_change[k - 1]
    t_pad = _pad(hist, k)
    t = hist.t
    if mode == "material":
        rate0 = float(hist[f"V{j}"][0]) / (1 + float(hist[_inflow(model, j - 1)][0]))
        tM, Mx = _inverse(hist, f"Mt{k}", rate0, t_pad)
        length = np.interp(te, t, hist[f"L{k}"]) if span else model.plant.unit(j).span_length
        # material in span j now (a cooled span: both sub-spans, epsE)
        m = length / (1 + np.interp(te, t, hist[_span(model, j)]))
        ta = np.interp(np.interp(te, t, hist[f"Mt{k}"]) - m, Mx, tM)
        return ta, ta
    tS, Sx = _inverse(hist, f"S{j}", float(hist[f"V{j}"][0]), t_pad)
    Sj = np.interp(te, t, hist[f"S{j}"])
    l_nom = model.plant.unit(j).span_length
    if mode == "eq1" and span:
        L = hist[f"L{k}"]
        t1 = np.interp(Sj - np.interp(te, t, L), Sx, tS)
        for _ in range(4):
            t1 = np.interp(Sj - np.interp(t1, t, L, left=L[0]), Sx, tS)
    else:
        t1 = np.interp(Sj - l_nom, Sx, tS)
    t2 = np.interp(Sj - np.interp(te, t, hist[f"Ldown{k}"]), Sx, tS)
    return t1, t2


def registration_error(hist: History, model, times: np.ndarray | None = None,
                       units=None) -> dict[int, np.ndarray]:
    """True registration error e_k(t) [m] at nip k, for k = 2..N.

    The formula of each colour's model is in the module docstring.

    Parameters
    ----------
    hist : History
        Recorded outputs (``S``, ``L``, ``Ldown``, ``Ic``, ``epsC``, ``Mt``,
        ``Anom``, ``arc``, ``dl``, ``eps``, ``V``) from t = 0.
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
    geometry = 0.5 if pl.registration.compensator_geometry == "both_legs" else 0.0
    out: dict[int, np.ndarray] = {}
    for k in (range(2, pl.n_units + 1) if units is None else units):
        j = k - 1
        mode = model.registration[k - 1]
        span = model.span_change[k - 1]
        t1, t2 = entry_times(hist, model, k, te)
        l_nom = pl.unit(j).span_length
        arc_k = np.interp(te, t, hist[f"arc{k}"] - hist.at_origin(f"arc{k}"))
        arc_j = hist[f"arc{j}"] - hist.at_origin(f"arc{j}")
        arc_j_d = np.interp(t1, t, arc_j, left=0.0)  # steady before t = 0
        if mode == "material":
            vn0 = float(hist[f"Vnom{j}"][0])
            tA, Ajx = _extend_back(t, hist[f"Anom{j}"], vn0, _pad(hist, k), 400)
            travel = np.interp(te, t, hist[f"Anom{k}"]) - np.interp(t1, tA, Ajx)
            e = l_nom - travel - (arc_k - arc_j_d)
        else:
            eps_bar = hist[_span(model, j)] - hist[_inflow(model, j - 1)]
            if mode == "hybrid":
                eps_bar = eps_bar - hist[f"epsC{k}"]
            rate0 = float(hist[f"V{j}"][0]) / (1 + float(eps_bar[0]))  # eq 1's integrand at 0
            tI, Icx = _extend_back(t, hist[f"Ic{k}"], rate0, _pad(hist, k), 400)
            first = np.interp(te, t, hist[f"Ic{k}"]) - np.interp(t1, tI, Icx)  # eq 1's integral
            cyl = arc_k - arc_j_d / (1 + np.interp(te, t, eps_bar))  # bracket of eq 1
            e = l_nom - first - cyl
            dl = hist[f"dl{k}"]
            if mode == "hybrid":
                # material tracking's response to the compensator (first order)
                length = np.interp(te, t, hist[f"L{k}"]) if span else l_nom
                e = e - ((np.interp(te, t, dl) if span else 0.0)
                         - length * np.interp(te, t, hist[f"epsC{k}"]))
            elif span:
                d2, d1 = (np.interp(s, t, dl, left=dl[0]) for s in (t2, t1))
                e = e - (d2 - d1) - geometry * (np.interp(te, t, dl) - d2)
        out[k] = e - hist.reference.get(k, 0.0)
    return out


def transport_delays(hist: History, model, times: np.ndarray | None = None
                     ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """tau_1 and tau_2 [s] of every colour k = 2..N at ``times``."""
    te = hist.t if times is None else np.asarray(times, dtype=float)
    out = {}
    for k in range(2, model.N + 1):
        t1, t2 = entry_times(hist, model, k, te)
        out[k] = (te - t1, te - t2)
    return out


def sensor_read_times(hist: History, k: int, printed: np.ndarray, offset: float
                      ) -> np.ndarray:
    """When marks printed at nip k at ``printed`` [s] reach the register
    sensor ``offset`` metres of web path downstream (the web leaves nip k
    with the impression roll: S_k).  NaN for marks not there by the end of
    the history."""
    printed = np.asarray(printed, dtype=float)
    if offset == 0.0:
        return printed.copy()
    S = np.maximum.accumulate(hist[f"S{k}"])
    target = np.interp(printed, hist.t, S) + offset
    read = np.interp(target, S, hist.t)
    read[target > S[-1]] = np.nan
    return read


# --------------------------------------------------------------------------
# Reduced models the paper compares (constant speed, no compensator motion,
# no cylinder speed variation), driven by measured tension traces.
# --------------------------------------------------------------------------
def reduced_registration(t: np.ndarray, eps_up: np.ndarray, eps_down: np.ndarray,
                         speed: float, tau1: float, model: str = "eq19") -> np.ndarray:
    """Registration error of the paper's reduced models from strain traces.

    Both use eq 1's sign (a mark arriving late is negative), which is also
    the sign of both printed equations: eq 19 has -de/dt on its left and the
    strain difference on its right, eq 20 +de/dt and absolute strains, and
    on a rise of the upstream tension both give a negative error, as exact
    material tracking does.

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
        V/(1 + eps_2(t)) - V/(1 + eps_1(t - tau1)) (its reference [4]), less
        its rate at the initial strains (zero when they are equal); both take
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
    eps_up, eps_down = np.asarray(eps_up, dtype=float), np.asarray(eps_down, dtype=float)

    def delayed(y: np.ndarray) -> np.ndarray:
        return np.interp(t - tau1, t, y, left=y[0])

    if model == "eq19":
        eb = eps_down - eps_up
        rate = -(speed / (1 + eb) - speed / (1 + delayed(eb)))  # eq 19
    elif model == "eq20":
        rate = speed / (1 + eps_down) - speed / (1 + delayed(eps_up))  # eq 20
        rate = rate - (speed / (1 + eps_down[0]) - speed / (1 + eps_up[0]))
    else:
        raise ValueError(f"reduced_registration: model must be 'eq19' or 'eq20', got {model!r}")
    return np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])
