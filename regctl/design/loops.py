"""Loop transfer functions of a designed strategy (the report's plots, the crank
feed-forward's adaptation path).

The report never re-derives a strategy's loop.  It asks, in this order:

1. the strategy's own hook, ``REGISTRY[strategy].loop`` when the registered
   :class:`~regctl.design.engine.Strategy` has one, with the contract::

       loop(doc, index, lp, w) -> {colour k: L_k(e^{j w Ts})}

   ``doc`` the gains document, ``index`` the schedule entry, ``lp`` the
   linear plant at that entry's speed, ``w`` the frequencies [rad/s] up to
   Nyquist; ``L_k`` the loop-at-a-time transfer of colour k (the others
   closed) in the negative-feedback convention of
   :func:`regctl.robustness.loop_margins`;
2. an adapter below for strategies whose design modules expose their loop
   as a public function: PID (``L = C P``, the loop
   :func:`regctl.design.pidsmith.loop_response` defines) and the Smith
   predictor (:func:`regctl.design.pidsmith.smith_loop`);
3. otherwise ``None``: the report then shows the design's own margins
   table without frequency-response plots, and says why.

The plant channels P_k(e^{jwTs}) of u_k -> e_k are computed once per speed
by the caller (:func:`plant_channels`: one sparse solve per frequency for all
channels) and passed in, so that the strategies at one speed share them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..linearize import LinearPlant
from .engine import REGISTRY
from .pid import PIDGains
from .pidsmith import discrete_grid, smith_free_response, smith_loop, ss_response

#: ``(entry, lp, w, P) -> {k: L_k}``; ``P`` from :func:`plant_channels`.
Adapter = Callable[[dict, LinearPlant, np.ndarray, dict[int, np.ndarray]],
                   dict[int, np.ndarray]]


def loop_grid(lp: LinearPlant) -> np.ndarray:
    """The frequencies the designs evaluate their margins on [rad/s]."""
    return discrete_grid(lp.dt)


def plant_channels(lp: LinearPlant, w: np.ndarray) -> dict[int, np.ndarray]:
    """P_k(e^{jwTs}) of every compensator channel ``u_k -> e_k`` at ``w``.

    Parameters
    ----------
    lp : LinearPlant
        Discrete linear plant.
    w : numpy.ndarray
        Frequencies [rad/s].

    Returns
    -------
    dict[int, numpy.ndarray]
        Colour k -> complex response.
    """
    H = lp.frequency_response(w)
    return {int(name[2:]): H[lp.outputs.index(f"e_{name[2:]}"), i]
            for i, name in enumerate(lp.inputs) if name.startswith("u_")}


def _pid(entry: dict, lp: LinearPlant, w: np.ndarray, P: dict[int, np.ndarray]
         ) -> dict[int, np.ndarray]:
    out = {}
    for key, g in entry["loops"].items():
        k = int(key)
        gains = PIDGains(float(g["kp"]), float(g["ki"]), float(g.get("kd", 0.0)), lp.dt)
        out[k] = gains.response(w) * P[k]
    return out


def _smith(entry: dict, lp: LinearPlant, w: np.ndarray, P: dict[int, np.ndarray]
           ) -> dict[int, np.ndarray]:
    out = {}
    for key, g in entry["loops"].items():
        k = int(key)
        gains = PIDGains(float(g["kp"]), float(g["ki"]), float(g.get("kd", 0.0)), lp.dt)
        m = g["internal_model"]
        A, B = np.asarray(m["A"], float), np.asarray(m["B"], float)
        P_model = ss_response(A, B, np.asarray(m["C"], float), w, lp.dt)
        P0 = ss_response(A, B, np.asarray(m["C0"], float), w, lp.dt)
        P_free = smith_free_response(P_model, P0, w, int(g["delay_samples"]), lp.dt)
        out[k] = smith_loop(gains.response(w), P[k], P_model, P_free)
    return out


#: Strategies whose loop the design modules expose as public functions.
ADAPTERS: dict[str, Adapter] = {"pid": _pid, "smith": _smith}


def exposes_loop(strategy: str) -> bool:
    """Whether :func:`strategy_loops` can give the loop of ``strategy``."""
    hook = getattr(REGISTRY.get(strategy), "loop", None)
    return hook is not None or strategy in ADAPTERS


def strategy_loops(doc: dict, index: int, lp: LinearPlant, w: np.ndarray,
                   P: dict[int, np.ndarray]) -> dict[int, np.ndarray] | None:
    """Loop-at-a-time transfers of schedule entry ``index`` of a gains document.

    Parameters
    ----------
    doc : dict
        Gains document (:func:`regctl.design.engine.design`).
    index : int
        Schedule entry; ``lp`` must be the linear plant at its speed.
    lp : LinearPlant
        Per-repeat linear plant.
    w : numpy.ndarray
        Frequencies [rad/s], up to the Nyquist frequency pi / Ts.
    P : dict[int, numpy.ndarray]
        The plant channels on ``w`` (:func:`plant_channels`).

    Returns
    -------
    dict[int, numpy.ndarray] or None
        Colour k -> L_k at ``w``; ``None`` when the strategy exposes no loop.
    """
    strategy = doc["strategy"]
    hook = getattr(REGISTRY.get(strategy), "loop", None)
    if hook is not None:
        return {int(k): np.asarray(v, dtype=complex) for k, v in hook(doc, index, lp, w).items()}
    adapter = ADAPTERS.get(strategy)
    if adapter is None:
        return None
    return adapter(doc["schedule"][index], lp, w, P)
