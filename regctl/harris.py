"""Minimum-variance benchmark and Harris index of the register loops.

The question a performance index answers: how close does a controller come
to the smallest registration-error variance any controller could reach
against the ``tension-noise`` disturbance?  Harris (1989) answers it for a
single loop whose only obstacle is a dead time d: the first d terms of the
disturbance's impulse response at the output cannot be touched, so
``var_min = sigma^2 sum_{i<d} psi_i^2`` (counted from the first term that
is not zero).

The disturbance is the scenario's own: the simulator draws the infeed
set-point noise every record (10 ms) from the first-order process of
:class:`regctl.scenarios.FirstOrderNoise`, whose continuous-time model
:func:`lift` takes into the plant's core and samples exactly at the repeat
rate (the AR coefficient ``exp(-lambda Ts)``, the process between the
samples and its integrals over the repeat that the register responds to,
by Van Loan's block exponential).  One object defines both, so the
benchmark cannot drift from the noise the runs see (docs/harris.md).

The compensator loop has more obstacles than a dead time (docs/controllers.md,
"Why the compensator loop is hard"): moving the compensator changes the span strain at once
(eq 3); in the default (kinematic) registration model the register follows
within the sample after the command, its lasting effect building up as the
web crosses the span.  The plant is non-minimum-phase, the colours are
coupled (compensator k also moves colour k+1) and the register marks are
noisy (the sensor's noise and resolution), so the classical figure is a
heuristic.  The benchmark used here is the generalisation of the
minimum-variance benchmark to such plants: the H2-optimal (LQG,
cheap-control) controller of the delay-augmented MIMO plant driven by the
lifted disturbance, which minimises the sum of the colours' error variances
over all causal, stabilising, linear controllers that see what regctl's
controllers see (marks with their noise, load cells with theirs), with
their commands held over each repeat or ramped from knot to knot
(``command_hold``; the benchmark is the class with the smaller sum).  Its
per-colour variances are the bound; for a single loop with a dead time and
an exact output measurement it equals the analytic minimum variance of the
sampled process (``tests/test_harris.py``).  The classical Harris figure,
d from the plant's command-to-mark delay (:func:`classical_harris`), is
reported beside it.

Harris index = measured variance / bound.  1 is the limit of linear
control; per colour it can dip below 1, since the benchmark minimises the
sum over colours, not each one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .delays import DelaySystem, delay_samples, discretize, knot_system, prune
from .plant import Plant
from .scenarios import FirstOrderNoise, Scenario, get_scenario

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


# --------------------------------------------------------------------------
# The disturbance lifted exactly to the repeat rate
# --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LiftedPlant:
    """A sampled plant driven by a continuous-time noise, lifted exactly.

    ``x[n+1] = A x[n] + Bu u[n] + G eta[n]``, ``y[n] = C x[n] + Du u[n]``,
    ``eta`` white (independent from sample to sample) with covariance ``Q``:
    the noise's contribution, over sample interval n, to every state the
    deterministic realisation (:func:`regctl.delays.discretize`) updates.

    Attributes
    ----------
    A, Bu, G, Q, C, Du : numpy.ndarray
    states, commands, outputs : tuple[str, ...]
    dt : float
        Sample period [s].
    """

    A: np.ndarray
    Bu: np.ndarray
    G: np.ndarray
    Q: np.ndarray
    C: np.ndarray
    Du: np.ndarray
    states: tuple[str, ...]
    commands: tuple[str, ...]
    outputs: tuple[str, ...]
    dt: float


def _augment(system: DelaySystem, disturbance: str, pole: float) -> DelaySystem:
    """``system`` with its input ``disturbance`` replaced by a new core state
    z (``dz/dt = pole z``; the noise enters z, see :func:`lift`): the input's
    columns of B, D and of every channel's d move into A, C and the
    channel's c.  The input stays, inert, so the others keep their places."""
    if disturbance not in system.inputs:
        raise ValueError(f"lift: the plant has no input {disturbance!r}; it has "
                         f"{', '.join(system.inputs)}")
    j = system.inputs.index(disturbance)
    if any(j in r for r in system.ramps):
        raise ValueError(f"lift: input {disturbance!r} is part of a ramp pair")
    n = system.A.shape[0]
    A = np.zeros((n + 1, n + 1))
    A[:n, :n] = system.A
    A[:n, n] = system.B[:, j]
    A[n, n] = pole
    B = np.r_[system.B, np.zeros((1, system.B.shape[1]))]
    B[:, j] = 0.0
    C = np.c_[system.C, system.D[:, j]]
    D = system.D.copy()
    D[:, j] = 0.0
    chans = []
    for ch in system.channels:
        d = ch.d.copy()
        d[j] = 0.0
        chans.append(dataclasses.replace(ch, c=np.r_[ch.c, ch.d[j]], d=d))
    return DelaySystem(A, B, C, D, tuple(chans), system.states + (disturbance,),
                       system.inputs, system.outputs, system.ramps)


def _noise_blocks(M: np.ndarray, g: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``(expm(M t), P(t))``, ``P(t) = integral_0^t e^{M s} g g^T e^{M^T s} ds``:
    Van Loan's block exponential at ``t / 2^k`` (small enough to be
    accurate however stiff M is), then doubled exactly k times with
    ``P(2h) = P(h) + E(h) P(h) E(h)^T``, ``E(2h) = E(h)^2``."""
    n = M.shape[0]
    norm = float(np.abs(M).sum(axis=1).max()) * t
    k = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    h = t / 2**k
    V = np.zeros((2 * n, 2 * n))
    V[:n, :n] = -M
    V[:n, n:] = np.outer(g, g)
    V[n:, n:] = M.T
    F = sla.expm(V * h)
    E = F[n:, n:].T
    P = E @ F[:n, n:]
    for _ in range(k):
        P = P + E @ P @ E.T
        E = E @ E
    return E, 0.5 * (P + P.T)


def lift(system: DelaySystem, ts: float, noise: FirstOrderNoise, *,
         commands: Sequence[str], outputs: Sequence[str], disturbance: str = "T_infeed",
         ramp: bool = False) -> LiftedPlant:
    r"""Exact sampled model of ``system`` driven at input ``disturbance`` by
    the continuous-time process ``noise``, sampled every ``ts``.

    Derivation.  The process is a state of the core: with
    ``(a, g) = noise.continuous()``, ``dz = a z dt + g dW`` and the plant's
    ``dx/dt = A x + B_d z + B u`` make ``d xi = A' xi dt + B' u dt + g' dW``,
    ``xi = (x, z)`` (:func:`_augment`).  Over a sample ``[nT, (n+1)T)`` the
    deterministic part is :func:`regctl.delays.discretize`'s exact one
    (so ``z[n+1] = e^{a T} z[n] + ...``, the exact AR coefficient).  The
    noise part is a linear functional of the Wiener increments in the
    sample: ``Y(t) = (nu(t), integral_0^t nu)``, ``nu(t) = integral_0^t
    e^{A'(t - r)} g' dW(r)``, obeys ``dY = M Y dt + (g', 0) dW``, ``M =
    [[A', 0], [I, 0]]``, and every state of the realisation gets one of

    * the core: ``nu(T)``;
    * a window's full-sample FIR input ``G(T)[n]``: ``c_w int_0^T nu``;
    * a delay register's input ``s(nT + alpha T)`` with its partial window
      (fractional delays, ``alpha = 1 - f``): ``c_p nu(alpha T) + c_w
      (int_0^T nu - int_0^{alpha T} nu)``;
    * a whole-sample delay register: nothing (it is fed with ``x[n]``).

    ``eta[n]`` collects them; sample intervals are independent, and within
    one the values ``Y(t_1 < ... < t_K = T)`` are
    ``Y(t_i) = sum_{j <= i} e^{M (t_i - t_j)} N_j`` with independent
    increments ``N_j`` of covariance ``P(t_j - t_{j-1})``
    (:func:`_noise_blocks`), so ``eta = sum_j H_j N_j`` with ``H_K = L_K``,
    ``H_j = L_j + H_{j+1} e^{M (t_{j+1} - t_j)}`` and ``Q = sum_j H_j
    P_j H_j^T`` -- no approximation: the register responds to the process
    between the samples, including its integral over the repeat, exactly.

    Parameters
    ----------
    system : DelaySystem
        The plant (:attr:`regctl.linearize.LinearPlant.exact`).
    ts : float
        Sample period [s] (one repeat for the register loops).
    noise : FirstOrderNoise
        The process at ``disturbance``, in that input's unit.
    commands, outputs : sequence of str
        Command inputs (each ``u`` with a rate partner ``udot`` when
        ``ramp``) and outputs to keep.
    ramp : bool
        Commands ramped from knot to knot over each sample
        (:func:`regctl.delays.knot_system`; the previous knots become
        states); else held.

    Returns
    -------
    LiftedPlant
        States structurally unreachable from the commands and the noise or
        unobservable from ``outputs`` are removed.
    """
    a, g = noise.continuous()
    aug = _augment(system, disturbance, a)
    real = discretize(aug, ts)
    n = aug.A.shape[0]  # core with z
    gvec = np.zeros(n)
    gvec[n - 1] = g
    # which realisation state gets which functional of Y: discretize's layout
    rows: list[int] = []
    terms: list[list[tuple[float, np.ndarray]]] = []
    for i in range(n):
        e = np.zeros(2 * n)
        e[i] = 1.0
        rows.append(i)
        terms.append([(1.0, e)])
    total = n
    for name, out, tau, cp, dp, cw, dw in aug.groups():
        d, f = delay_samples(tau, ts)
        label = f"{aug.outputs[out]}.{name}"
        has_w = bool(np.any(cw) or np.any(dw))
        has_p = bool(np.any(cp) or np.any(dp))
        if has_w and d > 0:
            _check_state(real, total, f"{label}.fir[1]")
            rows.append(total)
            terms.append([(1.0, np.r_[np.zeros(n), cw])])
            total += d
        if f == 0.0:
            if has_p and d > 0:
                total += d
        elif has_p or has_w:
            _check_state(real, total, f"{label}.delay[1]")
            rows.append(total)
            terms.append([(1.0 - f, np.r_[cp, -cw]), (1.0, np.r_[np.zeros(n), cw])])
            total += d + 1
    if total != real.A.shape[0]:
        raise ArithmeticError(f"lift: {total} states expected from the delay channels, the "
                              f"realisation has {real.A.shape[0]} (regctl.delays changed?)")
    Q = _interval_covariance(aug.A, gvec, ts, terms)
    ni = [aug.inputs.index(c) for c in commands]
    oo = [aug.outputs.index(o) for o in outputs]
    if ramp:
        ni = ni + [aug.inputs.index("udot_" + c[2:]) for c in commands]
    B = real.B[:, ni]
    C = real.C[oo, :]
    Gs = np.zeros((real.A.shape[0], len(rows)))
    Gs[rows, np.arange(len(rows))] = 1.0
    keep = prune(real.A, sp.csr_array(np.hstack([B.toarray(), Gs])), C)
    k = np.flatnonzero(keep)
    A = real.A[k][:, k].toarray()
    B, C, D = B[k].toarray(), C[:, k].toarray(), real.D[oo][:, ni].toarray()
    used = np.isin(np.asarray(rows), k)
    G, Q = Gs[k][:, used], Q[np.ix_(used, used)]
    states = tuple(real.states[i] for i in k)
    if ramp:
        m = len(commands)
        A, B, C, D = knot_system(A, B, C, D, range(m), range(m, 2 * m), ts)
        G = np.r_[G, np.zeros((m, G.shape[1]))]
        states = states + tuple(f"knot_{c}" for c in commands)
    return LiftedPlant(A, B, G, Q, C, D, states, tuple(commands), tuple(outputs), float(ts))


def _check_state(real, index: int, name: str) -> None:
    if index >= len(real.states) or real.states[index] != name:
        found = real.states[index] if index < len(real.states) else "nothing"
        raise ArithmeticError(f"lift: expected state {name!r} at {index} of the realisation, "
                              f"found {found!r} (regctl.delays changed?)")


def _interval_covariance(A: np.ndarray, g: np.ndarray, ts: float,
                         terms: list[list[tuple[float, np.ndarray]]]) -> np.ndarray:
    """Covariance of ``eta_r = sum_(alpha, l) l . Y(alpha ts)`` over one
    sample (see :func:`lift`): ``terms[r]`` lists the (alpha, l) of eta_r."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = A
    M[n:, :n] = np.eye(n)
    gy = np.r_[g, np.zeros(n)]
    times = sorted({round(al, 14) for tr in terms for al, _ in tr})
    L = {t: np.zeros((len(terms), 2 * n)) for t in times}
    for r, tr in enumerate(terms):
        for al, row in tr:
            L[round(al, 14)][r] += row
    blocks = []
    prev = 0.0
    for t in times:
        blocks.append(_noise_blocks(M, gy, (t - prev) * ts))
        prev = t
    Q = np.zeros((len(terms), len(terms)))
    H = np.zeros((len(terms), 2 * n))
    for i in range(len(times) - 1, -1, -1):
        # H_i = L_i + H_{i+1} e^{M (t_{i+1} - t_i)}; blocks[i + 1][0] is that exponential
        H = L[times[i]] + (H @ blocks[i + 1][0] if i + 1 < len(times) else 0.0)
        Q += H @ blocks[i][1] @ H.T
    return 0.5 * (Q + Q.T)


def tension_noise(plant: Plant, scenario: Scenario | None = None) -> FirstOrderNoise:
    """The infeed-tension set-point noise [N] of ``scenario`` (default: the
    built-in ``tension-noise``, the Harris run's): the very process the
    simulator samples (:meth:`regctl.scenarios.Scenario.tension_noise`),
    scaled from relative to newtons by the plant's infeed tension."""
    sc = get_scenario("tension-noise") if scenario is None else scenario
    rel = sc.tension_noise()
    if rel is None:
        raise ValueError(f"Harris benchmark: scenario {sc.name!r} has no tension noise "
                         "(tension_noise.rms = 0); expected one with tension_noise.rms > 0")
    return rel.scaled(plant.line.infeed_tension)


def noise_model(plant: Plant, lp, *, scenario: Scenario | None = None, ramp: bool = False):
    """The Harris run as a linear stochastic system: (A, Bu, G, C, Q, Rn,
    n_e), the plant ``lp`` from the commands to [e, T] driven by the
    scenario's infeed-tension noise lifted exactly to ``lp``'s sample
    period (:func:`lift`; noise ``G eta``, ``cov eta = Q``) and the sensor
    noise covariance ``Rn`` of [e, T].

    ``ramp``: the commands ramp from knot to knot over each repeat, u being
    the knots (:func:`regctl.delays.knot_system`); else they are held."""
    N = plant.n_units
    e = [f"e_{k}" for k in range(2, N + 1)]
    T = [f"T_{j}" for j in range(N + 1)]
    u = [f"u_{k}" for k in range(2, N + 1)]
    L = lift(lp.exact, lp.dt, tension_noise(plant, scenario), commands=u, outputs=e + T,
             ramp=ramp)
    s = plant.sensor
    mark_var = s.mark_noise**2 + s.mark_resolution**2 / 12.0
    Rn = np.diag([max(mark_var, 1e-18)] * len(e) + [max(s.tension_noise, 1e-3) ** 2] * len(T))
    return L.A, L.Bu, L.G, L.C, L.Q, Rn, len(e)


def design_variances(d, plant: Plant, lp, **kw) -> np.ndarray:
    """Variances of the colours' errors [m^2] that a coupled (LQG) design
    ``d`` reaches on the Harris run of the linear plant ``lp`` (its observer
    controller, :func:`regctl.design.mimo_margins.observer_controller`, in
    closed loop with the plant, the tension noise and the sensor noise;
    ``kw``: ``scenario`` of :func:`noise_model`)."""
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


def classical_harris(L: LiftedPlant, output: str, command: str, *, horizon: int = 400,
                     rel_tol: float = 1e-6) -> dict:
    """Classical Harris figure of ``output`` on a lifted plant.

    The disturbance's impulse response at the output, ``psi_i = c A^{i-1}
    G`` (``i >= 1``; the noise of a sample reaches the outputs at the next
    sample at the earliest, ``psi_0 = 0``), has the variance contributions
    ``psi_i Q psi_i^T``.  With ``r`` the first ``i`` whose contribution is
    not zero and ``d`` the command's input-output delay (the first non-zero
    Markov parameter of ``command -> output``: 0 if ``Du`` is not zero, else
    the first ``i`` with ``c A^{i-1} b != 0``), the figure is ``sum_{i = r}^{r
    + d - 1} psi_i Q psi_i^T``: the variance of the output left by the
    noise of the d samples a command cannot yet act on.  "Not zero": above
    ``rel_tol`` of the largest magnitude over ``horizon`` samples.

    Returns
    -------
    dict
        ``classical_variance``, ``delay_samples`` (d),
        ``disturbance_first_samples`` (r), ``open_loop_variance`` (the
        stationary variance of the output without control).
    """
    o = L.outputs.index(output)
    j = L.commands.index(command)
    c, b = L.C[o], L.Bu[:, j]
    mk = [float(L.Du[o, j])]
    psi2 = [0.0]
    h = c.copy()
    for _ in range(horizon):
        mk.append(float(h @ b))
        hg = h @ L.G
        psi2.append(float(hg @ L.Q @ hg))
        h = h @ L.A
    mk, psi2 = np.abs(np.array(mk)), np.array(psi2)
    if not mk.max() > 0 or not psi2.max() > 0:
        raise ArithmeticError(f"Harris figure of {output}: {command} or the noise does not "
                              f"reach it within {horizon} samples")
    d = int(np.argmax(mk > rel_tol * mk.max()))
    r = int(np.argmax(np.sqrt(psi2) > rel_tol * np.sqrt(psi2.max())))
    X = sla.solve_discrete_lyapunov(L.A, L.G @ L.Q @ L.G.T)
    return {"classical_variance": float(np.sum(psi2[r:r + d])), "delay_samples": d,
            "disturbance_first_samples": r, "open_loop_variance": float(c @ X @ c)}


def minimum_variance_bound(plant: Plant, speed: float, *, scenario: Scenario | None = None,
                           lp=None) -> dict[int, dict]:
    """Minimum-variance benchmark of every colour under ``tension-noise``.

    The infeed-tension set-point noise of ``scenario`` (default: the built-in
    ``tension-noise``; :func:`tension_noise`), the simulator's own process,
    lifted exactly to the repeat rate (:func:`lift`), drives the per-repeat
    delay-augmented plant at ``speed`` (doctor blade off: the Harris run's
    press).  See the module docstring.

    Returns
    -------
    dict
        Per colour k: ``mv_variance`` (the H2 benchmark) [m^2],
        ``mv_command_hold``, ``classical_variance`` (Harris, d samples from
        the disturbance's first non-zero impulse-response term,
        :func:`classical_harris`), ``delay_samples`` (d: u_k -> e_k),
        ``first_response_samples`` (the same d, the name of earlier files),
        ``disturbance_first_samples``, ``onset_samples`` (the plant's
        :attr:`~regctl.linearize.UnitDelays.onset` in samples),
        ``open_loop_variance`` [m^2], ``sample_time_s``.
    """
    from .linearize import linearize

    if lp is None:
        lp = linearize(plant.with_effect("doctor_blade", enabled=False), speed,
                       per_repeat=True)
    N = plant.n_units
    Ts = lp.dt
    # the benchmark of the better of the two command holds regctl's
    # controllers use (held over a repeat, or ramped from knot to knot)
    bounds = [h2_variances(Aa, Ba, Ga, Ca[:ne], Ca, Qw, Rn) for Aa, Ba, Ga, Ca, Qw, Rn, ne in
              (noise_model(plant, lp, scenario=scenario, ramp=r) for r in (False, True))]
    bound = min(bounds, key=np.sum)
    hold = "step" if bound is bounds[0] else "ramp"
    noise = tension_noise(plant, scenario)
    out = {}
    for i, k in enumerate(range(2, N + 1)):
        L = lift(lp.exact, Ts, noise, commands=[f"u_{k}"], outputs=[f"e_{k}"])
        h = classical_harris(L, f"e_{k}", f"u_{k}")
        out[k] = {"mv_variance": float(bound[i]), "mv_command_hold": hold,
                  "classical_variance": h["classical_variance"],
                  "delay_samples": h["delay_samples"],
                  "first_response_samples": h["delay_samples"],
                  "disturbance_first_samples": h["disturbance_first_samples"],
                  "onset_samples": lp.delay(k).onset / Ts,
                  "open_loop_variance": h["open_loop_variance"], "sample_time_s": Ts}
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
