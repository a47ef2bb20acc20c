"""Minimum-variance benchmark and Harris index of the register loops.

The question a performance index answers: how close does a controller come
to the smallest registration-error variance any controller could reach
against the ``tension-noise`` disturbance?  Harris (1989) answers it for a
single loop whose only obstacle is a dead time d: the first d terms of the
disturbance's impulse response at the output cannot be touched, so
``var_min = sigma^2 sum_{i<d} psi_i^2``.

The compensator loop has more obstacles than a dead time (docs/controllers.md,
"Why the compensator loop is hard"): moving the compensator changes the span strain at once
(eq 3), which moves the register the wrong way at once (eq 1); the lasting
effect comes after tau_2.  The plant is non-minimum-phase, and the Harris
bound with the first response delay (1 sample) is zero, with d = ceil(tau_2
/ Ts) it is a heuristic.  The colours are coupled (compensator k also moves
colour k+1) and the register marks are noisy (the sensor's noise and
resolution).  The benchmark used here is therefore the generalisation of
the minimum-variance benchmark to such plants: the H2-optimal (LQG,
cheap-control) controller of the delay-augmented MIMO plant driven by the
scenario's disturbance model, which minimises the sum of the colours'
error variances over all causal, stabilising, linear controllers that see
what regctl's controllers see (marks with their noise, load cells with
theirs), with their commands held over each repeat or ramped from knot to
knot (``command_hold``; the benchmark is the class with the smaller sum).
Its per-colour variances are the bound; for a minimum-phase single loop
with a dead time and an exact output measurement it equals Harris's
(``tests/test_design.py``).  The classical Harris figure with d =
ceil(tau_2/Ts) is reported beside it.

Harris index = measured variance / bound.  1 is the limit of linear
control; per colour it can dip below 1, since the benchmark minimises the
sum over colours, not each one.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

from .plant import Plant

#: Control weight of the cheap-control benchmark, relative to the error
#: weight in micrometres (the variances converge to < 0.1 % below 1e-4).
CHEAP_CONTROL = 1e-6


def h2_variances(A, Bu, Gw, Ce, Cm, Qw, Rn, *, r: float = CHEAP_CONTROL,
                 scale: float = 1e6) -> np.ndarray:
    """Stationary variances of ``e = Ce x`` under the H2-optimal controller.

    Plant ``x+ = A x + Bu u + Gw w``, measurements ``y = Cm x + v``
    (w, v white with covariances ``Qw``, ``Rn``); the controller is the
    current-estimate Kalman filter with the LQR of cost
    ``sum |scale e|^2 + r |scale u|^2``.

    Returns
    -------
    numpy.ndarray
        Variance of each row of ``Ce`` at the sample instants (units of e^2).
    """
    A, Bu, Gw, Ce, Cm = (np.atleast_2d(np.asarray(M, float)) for M in (A, Bu, Gw, Ce, Cm))
    Qw, Rn = np.atleast_2d(np.asarray(Qw, float)), np.atleast_2d(np.asarray(Rn, float))
    n, m = Bu.shape
    # States in SI units differ by many orders (strains ~1e-4, positions
    # ~1e-6 m, tensions ~N): normalise each by its RMS response to the
    # disturbance and to 1/scale-sized commands, so that both Riccati
    # equations are well conditioned (the variances of e do not depend on
    # the coordinates).
    Xr = sla.solve_discrete_lyapunov(A, Gw @ Qw @ Gw.T + Bu @ Bu.T / scale**2)
    sd = np.sqrt(np.maximum(np.abs(np.diag(Xr)), 1e-30))
    sd = np.maximum(sd, 1e-9 * sd.max())
    S, Si = np.diag(sd), np.diag(1.0 / sd)
    A, Bu, Gw, Ce, Cm = Si @ A @ S, Si @ Bu, Si @ Gw, Ce @ S, Cm @ S
    Q = scale**2 * Ce.T @ Ce
    R = r * scale**2 * np.eye(m)
    Qn = Gw @ Qw @ Gw.T
    for reg in (1e-9, 1e-7, 1e-5):  # a part in 1e9 of each normalised state
        try:
            P = sla.solve_discrete_are(A, Bu, Q + reg * float(np.trace(Q)) / n * np.eye(n), R)
            Pk = sla.solve_discrete_are(A.T, Cm.T, Qn + reg * np.eye(n), Rn)
            break
        except (np.linalg.LinAlgError, ValueError):
            continue
    else:
        raise ArithmeticError("H2 benchmark: the Riccati equations have no stabilising "
                              "solution (the plant is not stabilisable or detectable)")
    K = np.linalg.solve(R + Bu.T @ P @ Bu, Bu.T @ P @ A)
    L = Pk @ Cm.T @ np.linalg.inv(Cm @ Pk @ Cm.T + Rn)  # current estimate
    # joint state [x, x_prior]: x_hat = M x_prior + L (Cm x + v), u = -K x_hat
    M = np.eye(n) - L @ Cm
    F = A - Bu @ K
    Acl = np.block([[A - Bu @ K @ L @ Cm, -Bu @ K @ M], [F @ L @ Cm, F @ M]])
    Bcl = np.block([[Gw, -Bu @ K @ L], [np.zeros((n, Gw.shape[1])), F @ L]])
    rho = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    if not rho < 1.0:
        raise ArithmeticError(f"H2 benchmark loop not stable (spectral radius {rho:.6f})")
    W = sla.block_diag(Qw, Rn)
    X = sla.solve_discrete_lyapunov(Acl, Bcl @ W @ Bcl.T)
    C2 = np.c_[Ce, np.zeros_like(Ce)]
    return np.diag(C2 @ X @ C2.T).copy()


def _ar1(Ts: float, corner_hz: float) -> float:
    return float(np.exp(-2 * np.pi * corner_hz * Ts))


def noise_model(plant: Plant, lp, *, rms_rel: float = 0.01, corner_hz: float = 0.2,
                ramp: bool = False):
    """The Harris run as a linear stochastic system: (Aa, Ba, Ga, Ca, Qw, Rn,
    n_e) with the AR(1) infeed set-point noise appended to the plant from
    [u, T_infeed] to [e, T] and the sensor noise covariance of [e, T].

    ``ramp``: the commands ramp from knot to knot over each repeat, u being
    the knots (:meth:`regctl.linearize.LinearPlant.knot_subsystem`); else
    they are held."""
    N = plant.n_units
    a = _ar1(lp.dt, corner_hz)
    sigma = rms_rel * plant.line.infeed_tension
    e = [f"e_{k}" for k in range(2, N + 1)]
    T = [f"T_{j}" for j in range(N + 1)]
    u = [f"u_{k}" for k in range(2, N + 1)]
    m = len(u)
    if ramp:
        A, B, C, _ = lp.knot_subsystem(e + T, ["T_infeed"])
    else:
        ss = lp.subsystem(u + ["T_infeed"], e + T)
        A, B, C = (np.asarray(M) for M in (ss.A, ss.B, ss.C))
    n = A.shape[0]
    # d+ = a d + w, var w = (1 - a^2) sigma^2: stationary RMS sigma
    Aa = np.block([[A, B[:, m:]], [np.zeros((1, n)), np.array([[a]])]])
    Ba = np.r_[B[:, :m], np.zeros((1, m))]
    Ga = np.r_[np.zeros((n, 1)), [[1.0]]]
    Ca = np.c_[C, np.zeros((C.shape[0], 1))]
    s = plant.sensor
    mark_var = s.mark_noise**2 + s.mark_resolution**2 / 12.0
    Rn = np.diag([max(mark_var, 1e-18)] * len(e) + [max(s.tension_noise, 1e-3) ** 2] * len(T))
    return Aa, Ba, Ga, Ca, np.array([[(1 - a * a) * sigma**2]]), Rn, len(e)


def design_variances(d, plant: Plant, lp, **kw) -> np.ndarray:
    """Variances of the colours' errors [m^2] that a coupled (LQG) design
    ``d`` reaches on the Harris run of the linear plant ``lp`` (its observer
    controller, :func:`regctl.design.mimo_margins.observer_controller`, in
    closed loop with the plant, the tension noise and the sensor noise)."""
    from .design.mimo_margins import observer_controller

    Aa, Ba, Ga, Ca, Qw, Rn, ne = noise_model(plant, lp, ramp=d.ramp, **kw)
    Ak, Bk, Ck, Dk = observer_controller(d)
    ny = ne + d.n_T
    Cy, Ry = Ca[:ny], Rn[:ny, :ny]
    nk = Ak.shape[0]
    Acl = np.block([[Aa + Ba @ Dk @ Cy, Ba @ Ck], [Bk @ Cy, Ak]])
    Bcl = np.block([[Ga, Ba @ Dk], [np.zeros((nk, Ga.shape[1])), Bk]])
    rho = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    if not rho < 1.0:
        return np.full(ne, np.inf)
    X = sla.solve_discrete_lyapunov(Acl, Bcl @ sla.block_diag(Qw, Ry) @ Bcl.T)
    C2 = np.c_[Ca[:ne], np.zeros((ne, nk))]
    return np.diag(C2 @ X @ C2.T).copy()


def minimum_variance_bound(plant: Plant, speed: float, *, rms_rel: float = 0.01,
                           corner_hz: float = 0.2, lp=None) -> dict[int, dict]:
    """Minimum-variance benchmark of every colour under ``tension-noise``.

    The infeed-tension set-point noise of the scenario (AR(1), corner
    ``corner_hz``, stationary RMS ``rms_rel`` of the set-point) drives the
    per-repeat delay-augmented plant at ``speed`` (doctor blade off: the
    Harris run's press).  See the module docstring.

    Returns
    -------
    dict
        Per colour k: ``mv_variance`` (the H2 benchmark) [m^2],
        ``classical_variance`` (Harris with d = ``delay_samples``),
        ``delay_samples`` (ceil(tau_2/Ts)), ``first_response_samples`` (of
        u_k -> e_k), ``open_loop_variance`` [m^2], ``sample_time_s``.
    """
    from .linearize import linearize

    if lp is None:
        lp = linearize(plant.with_effect("doctor_blade", enabled=False), speed,
                       per_repeat=True)
    N = plant.n_units
    Ts = lp.dt
    a = _ar1(Ts, corner_hz)
    sigma = rms_rel * plant.line.infeed_tension
    # the benchmark of the better of the two command holds regctl's
    # controllers use (held over a repeat, or ramped from knot to knot)
    bounds = [h2_variances(Aa, Ba, Ga, Ca[:ne], Ca, Qw, Rn) for Aa, Ba, Ga, Ca, Qw, Rn, ne in
              (noise_model(plant, lp, rms_rel=rms_rel, corner_hz=corner_hz, ramp=r)
               for r in (False, True))]
    bound = min(bounds, key=np.sum)
    hold = "step" if bound is bounds[0] else "ramp"
    out = {}
    for i, k in enumerate(range(2, N + 1)):
        # classical Harris figure: the disturbance's impulse response at e_k
        g = lp.subsystem(["T_infeed"], [f"e_{k}"])
        ug = lp.subsystem([f"u_{k}"], [f"e_{k}"])
        Au, Bu_, Cu = (np.asarray(M) for M in (ug.A, ug.B, ug.C))
        mk, x = [], Bu_[:, 0].copy()
        for _ in range(50):
            mk.append(float(Cu[0] @ x))
            x = Au @ x
        mk = np.abs(np.array(mk))
        d_first = int(np.argmax(mk > 1e-6 * mk.max())) + 1
        d = max(d_first, int(math.ceil(lp.delay(k).tau2_samples - 1e-9)))
        Ag, Bg, Cg = (np.asarray(M) for M in (g.A, g.B, g.C))
        xg = np.zeros(Ag.shape[0])
        dist, psi = 0.0, []
        b = math.sqrt(1 - a * a) * sigma
        for j in range(400):
            dist = a * dist + (b if j == 0 else 0.0)
            psi.append(float(Cg[0] @ xg))
            xg = Ag @ xg + Bg[:, 0] * dist
        psi = np.array(psi)
        out[k] = {"mv_variance": float(bound[i]), "mv_command_hold": hold,
                  "classical_variance": float(np.sum(psi[:d] ** 2)),
                  "delay_samples": d, "first_response_samples": d_first,
                  "open_loop_variance": float(np.sum(psi**2)), "sample_time_s": Ts}
    return out


def harris_table(rows: list[dict], plant: Plant, speed: float, mv: dict[int, dict],
                 suffix: str = " (blade off)") -> list[dict]:
    """Harris index per strategy and colour at ``speed``: the variance of the
    register error at the mark instants on ``tension-noise`` with the doctor
    blade off over the benchmark ``mv`` (:func:`minimum_variance_bound`).
    One extra row per strategy with ``unit = 0`` holds the index of the sum
    over colours (the quantity the benchmark minimises).  Runs at several
    seeds: the variance is their mean."""
    out = []
    runs: dict[tuple, list[float]] = {}
    for r in rows:
        runs.setdefault((r["strategy"], r["scenario"], r["unit"]), []).append(r["variance"])
    by = {key: {"variance": float(np.mean(v))} for key, v in runs.items()}
    strategies = sorted({r["strategy"] for r in rows})
    for s in strategies:
        tot_var = tot_bound = 0.0
        have = []
        for k in range(2, plant.n_units + 1):
            tn = by.get((s, "tension-noise" + suffix, k))
            if tn is None:
                continue
            var = tn["variance"]
            bound = mv[k]["mv_variance"]
            tot_var += var
            tot_bound += bound
            have.append(k)
            out.append({"strategy": s, "unit": k, "speed": speed, "variance": var,
                        "mv_bound": bound, "classical_bound": mv[k]["classical_variance"],
                        "linear_open_loop_variance": mv[k]["open_loop_variance"],
                        "harris_index": var / bound if bound > 0 else float("inf"),
                        "delay_samples": mv[k]["delay_samples"]})
        if have:
            out.append({"strategy": s, "unit": 0, "speed": speed, "variance": tot_var,
                        "mv_bound": tot_bound, "harris_index": tot_var / tot_bound})
    return out


#: The Harris target: the best strategy within this factor of the benchmark.
HARRIS_TARGET = 1.3


def harris_target(table: list[dict]) -> dict:
    """The best strategy by the all-colour Harris index (the ``unit = 0``
    rows of :func:`harris_table`), its index, whether it is within
    :data:`HARRIS_TARGET`, and its worst colour."""
    totals = {r["strategy"]: r["harris_index"] for r in table
              if r["unit"] == 0 and r["strategy"] != "open-loop"}
    if not totals:
        return {}
    best = min(totals, key=totals.get)
    worst = max((r for r in table if r["strategy"] == best and r["unit"] != 0),
                key=lambda r: r["harris_index"])
    return {"best_strategy": best, "harris_index": totals[best], "target": HARRIS_TARGET,
            "meets_target": bool(totals[best] <= HARRIS_TARGET),
            "worst_colour": worst["unit"], "worst_colour_index": worst["harris_index"]}
