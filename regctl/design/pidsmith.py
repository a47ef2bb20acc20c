"""Per-unit strategies: PID and Smith predictor, designed speed by speed.

Both work on the SISO channel u_k -> e_k of the delay-augmented plant
sampled once per print repeat (:meth:`regctl.linearize.LinearPlant.siso`),
whose delays are whole samples at every speed, so its frequency response at
z = e^{jwTs} is exact for the sampled loop and the margins computed from it
use the exact delays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg as sla

from ..robustness import loop_margins
from .pid import PIDGains, tune_pid
from .spec import DesignSpec


def discrete_grid(ts: float, n: int = 700) -> np.ndarray:
    """Frequencies from 1e-4 of Nyquist to Nyquist [rad/s] (log-spaced)."""
    wn = math.pi / ts
    return np.geomspace(wn * 1e-4, wn * (1 - 1e-9), n)


def z_response(A, B, C, D, z: np.ndarray) -> np.ndarray:
    """``C (zI - A)^-1 B + D`` at every z, shape (len(z), outputs, inputs).

    Modal form when A is well diagonalisable; otherwise (the delay shift
    registers of a per-repeat plant are Jordan blocks at 0) the complex Schur
    form A = Q T Q^H, computed once, and one back substitution through the
    triangular T vectorised over all frequencies: O(n^2) per frequency
    instead of a dense solve, O(n^3), at each.
    """
    A, B, C, D = (np.atleast_2d(np.asarray(M)) for M in (A, B, C, D))
    z = np.asarray(z)
    lam, V = np.linalg.eig(A)
    if np.linalg.cond(V) < 1e8:
        Bt = np.linalg.solve(V, B)
        Ct = C @ V
        inv = 1.0 / (z[:, None] - lam[None, :])
        return np.einsum("ik,wk,kj->wij", Ct, inv, Bt) + D[None]
    T, Q = sla.schur(A, output="complex")
    Bt = Q.conj().T @ B
    Ct = C @ Q
    n = A.shape[0]
    Y = np.empty((len(z), n, B.shape[1]), dtype=complex)
    for i in range(n - 1, -1, -1):
        acc = Bt[i][None, :] + np.einsum("j,wjm->wm", T[i, i + 1:], Y[:, i + 1:, :])
        Y[:, i, :] = acc / (z - T[i, i])[:, None]
    return np.einsum("pn,wnm->wpm", Ct, Y) + D[None]


def siso_response(ss, w: np.ndarray) -> np.ndarray:
    """Frequency response of a discrete python-control SISO system at w."""
    z = np.exp(1j * np.asarray(w) * ss.dt)
    return z_response(ss.A, ss.B, ss.C, ss.D, z)[:, 0, 0]


def closed_loop_matrix(A, B, C, gains: list[PIDGains], ts: float) -> np.ndarray:
    """State matrix of the plant (A, B, C; D = 0) under diagonal velocity-form
    PIDs u_k = u_k' - a e_k - b e_k' - c e_k'' (' one sample earlier), state
    [x, u', e', e''] (one loop per input and output, in order)."""
    A, B, C = (np.atleast_2d(np.asarray(M, float)) for M in (A, B, C))
    n, m = A.shape[0], B.shape[1]
    a = np.array([g.kp + g.ki * ts + g.kd / ts for g in gains])
    b = np.array([-g.kp - 2 * g.kd / ts for g in gains])
    c = np.array([g.kd / ts for g in gains])
    Da, Db, Dc = np.diag(a), np.diag(b), np.diag(c)
    Z, eye = np.zeros((m, m)), np.eye(m)
    top = np.hstack([A - B @ Da @ C, B, -B @ Db, -B @ Dc])
    u1 = np.hstack([-Da @ C, eye, -Db, -Dc])
    e1 = np.hstack([C, Z, Z, Z])
    e2 = np.hstack([np.zeros((m, n)), Z, eye, Z])
    return np.vstack([top, u1, e1, e2])


def closed_loop_stable(ss, g: PIDGains) -> bool:
    """Exact stability of the sampled PID loop (eigenvalues of the closed loop)."""
    if abs(np.asarray(ss.D)[0, 0]) > 0:
        return False  # not expected: the plant is strictly proper once sampled
    M = closed_loop_matrix(ss.A, ss.B, ss.C, [g], ss.dt)
    return bool(np.max(np.abs(np.linalg.eigvals(M))) < 1 - 1e-9)


def design_pid_unit(ss, spec: DesignSpec, blade_hz: Sequence[float] = ()
                    ) -> tuple[PIDGains, dict, dict]:
    """Tune one unit's PID at one speed; returns gains, margins, checks.

    ``blade_hz``: the doctor blades' fundamentals at this speed [Hz]; with
    the spec's ``blade_sensitivity_max`` > 0, |S| at them and at their
    second harmonics is bounded (checked as ``blade_sensitivity``).
    """
    rob = spec.robustness
    w = discrete_grid(ss.dt)
    lines = _lines(ss, spec, blade_hz)
    # The search uses the Nyquist criterion (the sampled plant is open-loop
    # stable); the result is then confirmed by the closed-loop eigenvalues.
    res = tune_pid(lambda x: siso_response(ss, x), w, dt=ss.dt, ms_max=rob.ms_max,
                   pm_min=rob.pm_min, gm_min=rob.gm_min,
                   derivative=bool(spec.options.get("derivative", False)), lines=lines)
    m = res.margins
    if res.feasible and not closed_loop_stable(ss, res.gains):
        raise RuntimeError("PID tuner: Nyquist test and closed-loop eigenvalues disagree "
                           f"for {res.gains}; this is a bug, please report it")
    checks = m.meets(ms_max=rob.ms_max, pm_min=rob.pm_min, gm_min=rob.gm_min,
                     dm_min=rob.dm_min)
    if lines is not None:
        checks["blade_sensitivity"] = res.checks["line_sensitivity"]
    if not res.feasible:
        checks["feasible"] = (False, 0.0, 1.0)
    return res.gains, m.to_dict(), {k: [bool(a), float(b), float(c)]
                                    for k, (a, b, c) in checks.items()}


def _lines(ss, spec: DesignSpec, blade_hz: Sequence[float]
           ) -> tuple[np.ndarray, float] | None:
    """:func:`tune_pid`'s ``lines``: the blades' fundamentals and second
    harmonics below the sampled loop's Nyquist frequency [rad/s] and the
    spec's bound on |S| there; None without a bound or without blades."""
    s_max = float(spec.options.get("blade_sensitivity_max", 0.0))
    w_lines = 2 * np.pi * np.array([h * f for f in blade_hz for h in (1, 2)])
    w_lines = w_lines[w_lines < np.pi / ss.dt]
    return (w_lines, s_max) if s_max > 0 and len(w_lines) else None


def loop_response(ss, g: PIDGains, w: np.ndarray) -> np.ndarray:
    """L = C P at w (negative feedback convention of the tuner)."""
    return g.response(w) * siso_response(ss, w)


def margins_of(ss, g: PIDGains) -> dict:
    w = discrete_grid(ss.dt)
    return loop_margins(loop_response(ss, g, w), w).to_dict()


# --------------------------------------------------------------------------
# Smith predictor
# --------------------------------------------------------------------------
def smith_split(ss, d: int):
    """Split P = sum_{i<=d} h_i z^-i + z^-d P0 (exact): P0 = (A, B, C A^d, 0).

    P0 is the plant's response advanced by ``d`` samples (its output at a
    sample is the free response d samples ahead, C A^d x): with ``d`` from
    :func:`smith_delay_samples` it starts with the compensator's lasting
    effect on its register, the web's travel removed.  The head h_1..h_d is
    the compensator's immediate, wrong-way effect through the strain, which
    no delay precedes.
    """
    A, B, C = (np.asarray(M) for M in (ss.A, ss.B, ss.C))
    Cd = C @ np.linalg.matrix_power(A, d)
    return A, B, Cd


def smith_delay_samples(lp, unit: int) -> int:
    """Samples of pure delay in colour ``unit``'s lasting response.

    A compensator move starts to reach its register ``onset`` seconds later
    (:class:`regctl.linearize.UnitDelays`: tau2 for eq 1 as printed, whose
    span-change window opens then; only the sensor's travel for the
    kinematic models, where the move acts at once), so the mark that first
    sees it is ceil(onset / Ts) samples after the command, at least one;
    P0 = (A, B, C A^d) is strictly proper (its first Markov parameter is
    that mark's), so the delay it is shifted by is one sample less.  With no
    delay to predict (d = 0) the predictor's correction vanishes and the
    design is the PI on the plant.
    """
    dly = lp.delay(unit)
    return max(0, int(math.ceil(dly.onset / lp.dt - 1e-9)) - 1)


def smith_free_model(ss, d: int):
    """The delay-free model the primary controller sees, as a python-control
    system: P_free = P + (1 - z^-d) P0 = head + P0.

    The predictor adds (P_free - P) u = (1 - z^-d) P0 u to the measured
    error, whose static gain is zero: at steady state the primary's integral
    action drives the measured error itself to zero.  (Taking P_free = P0
    alone, as for a plant that is a pure delay, leaves the head's static gain
    in the corrected error: a lasting register error of -head(1)/P0(1) times
    the disturbance.)
    """
    import control

    A, B, Cd = smith_split(ss, d)
    p = control.ss(np.asarray(ss.A), np.asarray(ss.B), np.asarray(ss.C),
                   np.zeros((1, 1)), ss.dt)
    p0 = control.ss(A, B, Cd, np.zeros((1, 1)), ss.dt)
    delay = control.ss(control.tf([1.0], [1.0] + [0.0] * d, ss.dt)) if d else 1.0
    return control.ss(p + p0 - p0 * delay), p0


def ss_response(A, B, C, w, dt) -> np.ndarray:
    """Response of (A, B, C, 0) at z = e^{jw dt}, SISO."""
    return z_response(A, B, C, np.zeros((1, 1)), np.exp(1j * np.asarray(w) * dt))[:, 0, 0]


def smith_free_response(P: np.ndarray, P0: np.ndarray, w: np.ndarray, d: int,
                        dt: float) -> np.ndarray:
    """P_free = P + (1 - z^-d) P0 at z = e^{jw dt} (:func:`smith_free_model`)."""
    return P + (1.0 - np.exp(-1j * np.asarray(w) * dt * d)) * P0


def smith_loop(C_resp: np.ndarray, P_true: np.ndarray, P_model: np.ndarray,
               P_free: np.ndarray) -> np.ndarray:
    """Loop transfer seen at the plant of a Smith predictor.

    u = -Cp (y + (P_free - P_model) u) (negative feedback), so the feedback
    controller is K = Cp / (1 + Cp (P_free - P_model)) and the loop
    L = K P_true.
    """
    K = C_resp / (1.0 + C_resp * (P_free - P_model))
    return K * P_true


def design_smith_unit(ss, d: int, spec: DesignSpec, blade_hz: Sequence[float] = ()):
    """Tune the primary PI on the delay-free model P_free and report the
    margins of the whole Smith loop (perfect model) at the plant input.

    ``blade_hz`` as for :func:`design_pid_unit`: with the spec's
    ``blade_sensitivity_max`` > 0, |S| of the loop at the plant is bounded at
    the blades' fundamentals and second harmonics.
    """
    import control

    rob = spec.robustness
    p0 = control.ss(*smith_split(ss, d), np.zeros((1, 1)), ss.dt)

    seen: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def responses(wx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, P_free) at wx, once per frequency grid."""
        key = np.asarray(wx, float).tobytes()
        if key not in seen:
            Px = siso_response(ss, wx)
            seen[key] = Px, smith_free_response(Px, siso_response(p0, wx), wx, d, ss.dt)
        return seen[key]

    def free(wx: np.ndarray) -> np.ndarray:
        return responses(wx)[1]

    w = discrete_grid(ss.dt)
    P, Pf = responses(w)
    lines = _lines(ss, spec, blade_hz)

    def loop(wx: np.ndarray):
        Px, Pfx = responses(wx)
        return lambda c: smith_loop(c, Px, Px, Pfx)

    # stability: 1 + C P_free (perfect model); targets: the loop at the plant
    res = tune_pid(free, w, dt=ss.dt, ms_max=rob.ms_max,
                   pm_min=rob.pm_min, gm_min=rob.gm_min, loop=loop, lines=lines)
    L = smith_loop(res.gains.response(w), P, P, Pf)
    m = loop_margins(L, w)
    checks = m.meets(ms_max=rob.ms_max, pm_min=rob.pm_min, gm_min=rob.gm_min,
                     dm_min=rob.dm_min)
    if lines is not None:
        checks["blade_sensitivity"] = res.checks["line_sensitivity"]
    if not res.feasible:
        checks["feasible"] = (False, 0.0, 1.0)
    return res.gains, m.to_dict(), {k: [bool(a), float(b), float(c)]
                                    for k, (a, b, c) in checks.items()}, p0
