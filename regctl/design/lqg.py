"""Coupled-unit LQG: LQR with integral action and input-rate penalty, plus a
Kalman filter on register marks and load-cell tensions.

Plant (discrete, one sample per print repeat, delays as states)::

    x+ = A x + B u + G d,     e = Ce x,     T = Ct x

with u the N-1 compensator commands, d the disturbances (infeed tension, ...)
and e the N-1 registration errors.  The design model appends

* the command itself as a state, u+ = u + du, so that the LQR penalises the
  command *rate* du (the compensator's rate limit) as well as its size (the
  command over a repeat is the new one held, or a ramp from u to u + du:
  ``Br`` of :func:`design_lqg`);
* integrators q+ = q + e of the registration errors (offset-free register
  under lasting tension changes);
* a first-order (AR(1)) model of the infeed-tension disturbance, which the
  Kalman filter estimates from the load cells: this is how the coupling
  from compensator k and from the infeed to unit k+1 is anticipated before
  it reaches the register marks.

The LQR acts on the estimated augmented state.  Missing marks are handled
by skipping their rows in the measurement update.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla


@dataclass(frozen=True)
class LQGWeights:
    """Weights and noise levels (SI)."""

    q_error: float = 1.0  #: on e^2, relative (errors are scaled to µm inside)
    q_integral: float = 0.02  #: on the error integral
    r_input: float = 1e-4  #: on u^2 (u scaled to µm)
    r_rate: float = 0.3  #: on du^2
    mark_noise: float = 5e-6  #: m RMS
    tension_noise: float = 2.0  #: N RMS
    process_noise: float = 1e-9  #: unstructured noise on the plant states


@dataclass(frozen=True)
class DisturbanceBlock:
    """A disturbance model xd+ = Ad xd + w (cov Qd) entering the plant as
    x+ += Gd xd (Gd = plant input matrix of the disturbance times its output map).

    Its states are estimated from their effect on marks and load cells,
    unless ``known``: the block's states are known exactly at every repeat (a
    previewed input, e.g. the line speed and the accelerations the drive's
    ramp generator will make): the controller writes them, the Kalman filter
    neither estimates nor measures them, and their effect on the plant is
    propagated deterministically."""

    name: str
    Ad: np.ndarray
    Gd: np.ndarray
    Qd: np.ndarray
    known: bool = False


@dataclass
class LQGDesign:
    """Augmented design model xa = [x, u, q, xd], LQR gain and Kalman data."""

    A: np.ndarray
    B: np.ndarray
    Cm: np.ndarray  #: measured outputs: marks then tensions
    K: np.ndarray  #: du = -K xa
    n_plant: int
    n_u: int
    n_e: int
    n_T: int
    Rn: np.ndarray
    P_kf: np.ndarray  #: steady a-priori error covariance of the estimated states
    est: np.ndarray  #: indices of the estimated states (plant and disturbances)
    blocks: tuple[str, ...] = ()
    ramp: bool = False  #: commands ramp from knot to knot over a repeat (else held)
    #: indices of the known (previewed) states, written by the controller
    known: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    @property
    def closed_loop_poles(self) -> np.ndarray:
        """Regulator poles (state feedback on the controllable part)."""
        c = np.r_[np.arange(self.n_plant + self.n_u + self.n_e)]
        return np.linalg.eigvals((self.A - self.B @ self.K)[np.ix_(c, c)])

    @property
    def estimator_poles(self) -> np.ndarray:
        e = self.est
        Ae = self.A[np.ix_(e, e)]
        C = self.Cm[:, e]
        P = self.P_kf
        L = Ae @ P @ C.T @ np.linalg.inv(C @ P @ C.T + self.Rn)
        return np.linalg.eigvals(Ae - L @ C)


U_SCALE = 1e6  #: commands and errors are weighted in micrometres


def stage_cost(Ce: np.ndarray, na: int, m: int, w) -> tuple[np.ndarray, np.ndarray]:
    """Stage cost of the coupled LQR on the augmented state xa = [x, u, q, xd]:
    ``Q`` (na x na) and ``R`` (m x m, on du), errors and commands weighted in
    micrometres (SI state).  ``Ce`` maps the plant part x to e; ``w`` has
    ``q_error``, ``q_integral``, ``r_input``, ``r_rate`` (LQGWeights, or the
    MPC's weights, which share them: the MPC's stage cost is this one)."""
    n = Ce.shape[1]
    ne = Ce.shape[0]
    iu, iq = n, n + m
    S = U_SCALE
    Cq = np.zeros((ne, na))
    Cq[:, :n] = Ce * S
    Q = w.q_error * Cq.T @ Cq
    Q[iq:iq + ne, iq:iq + ne] += w.q_integral * S * S * np.eye(ne)
    Q[iu:iu + m, iu:iu + m] += w.r_input * S * S * np.eye(m)
    R = w.r_rate * S * S * np.eye(m)
    return 0.5 * (Q + Q.T) + 1e-9 * np.eye(na), R


def design_lqg(A, Bu, Ce, Ct, blocks: list[DisturbanceBlock], w: LQGWeights,
               *, use_tensions: bool = True, Br=None) -> LQGDesign:
    """Design the coupled LQG (see the module docstring).

    Parameters
    ----------
    A, Bu, Ce, Ct : arrays
        Discrete plant (one step per print repeat): x+ = A x + Bu u,
        e = Ce x, T = Ct x (deviations, SI).
    blocks : list of DisturbanceBlock
        Disturbance models (infeed tension, doctor-blade harmonics, ...).
    Br : array, optional
        Effect on x+ of a command that ramps by one unit over the repeat (the
        per-repeat plant's ``udot_k`` columns divided by its sample period;
        Bu is then the effect of the command's mid-repeat value).  Given,
        each command ramps from knot to knot, from the command state u to
        u + du: x+ = A x + Bu u + (Bu / 2 + Br) du.  None: the new command
        u + du is held over the repeat, x+ = A x + Bu (u + du).
    """
    A, Bu, Ce, Ct = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, Bu, Ce, Ct))
    n, m = Bu.shape
    ne, nT = Ce.shape[0], Ct.shape[0]
    nd = sum(b.Ad.shape[0] for b in blocks)
    na = n + m + ne + nd
    iu, iq, idd = n, n + m, n + m + ne
    Aa = np.zeros((na, na))
    Aa[:n, :n] = A
    Aa[:n, iu:iu + m] = Bu
    Aa[iu:iu + m, iu:iu + m] = np.eye(m)
    Aa[iq:iq + ne, :n] = Ce
    Aa[iq:iq + ne, iq:iq + ne] = np.eye(ne)
    Qn = np.zeros((na, na))
    Qn[:n, :n] = w.process_noise**2 * np.eye(n)
    known, j = [], idd  # known: indices of the states the controller writes
    for b in blocks:
        k = b.Ad.shape[0]
        Aa[j:j + k, j:j + k] = b.Ad
        Aa[:n, j:j + k] = b.Gd
        Qn[j:j + k, j:j + k] = b.Qd
        if b.known:
            known += range(j, j + k)
        j += k
    Ba = np.zeros((na, m))
    Ba[:n] = Bu if Br is None else 0.5 * Bu + np.asarray(Br, dtype=float)
    Ba[iu:iu + m] = np.eye(m)
    Q, R = stage_cost(Ce, na, m, w)
    P = sla.solve_discrete_are(Aa, Ba, Q, R)
    K = np.linalg.solve(R + Ba.T @ P @ Ba, Ba.T @ P @ Aa)
    # Kalman filter on the plant and disturbance states (u and q are known)
    rows = list(range(ne)) + (list(range(ne, ne + nT)) if use_tensions else [])
    Cm_full = np.zeros((ne + nT, na))
    Cm_full[:ne, :n] = Ce
    Cm_full[ne:, :n] = Ct
    Cm = Cm_full[rows]
    Rn = np.diag([w.mark_noise**2] * ne + [w.tension_noise**2] * nT)[np.ix_(rows, rows)]
    est = np.r_[np.arange(n), np.setdiff1d(np.arange(idd, na), known)].astype(int)
    Ae = Aa[np.ix_(est, est)]
    Ce_ = Cm[:, est]
    Qe = Qn[np.ix_(est, est)] + 1e-20 * np.eye(len(est))
    # Steady-state filter.  (A time-varying filter started from the
    # disturbances' stationary variance locks onto the blade phase sooner on
    # press8 but, while it converges, mistakes an infeed-tension step for
    # blade motion: on press2 it tripled the tension-step peak, 13 -> 37 um.)
    Pe = sla.solve_discrete_are(Ae.T, Ce_.T, Qe, Rn)
    return LQGDesign(Aa, Ba, Cm, K, n, m, ne, nT if use_tensions else 0, Rn, Pe, est,
                     tuple(b.name for b in blocks), Br is not None,
                     np.array(known, int))


class LQGFilter:
    """Run-time Kalman filter (current-estimate form) and LQR of a design."""

    def __init__(self, design: LQGDesign):
        self.d = design
        na = design.A.shape[0]
        self.x = np.zeros(na)
        n, m, ne = design.n_plant, design.n_u, design.n_e
        self.iq = slice(n + m, n + m + ne)
        self.iu = slice(n, n + m)

    def update(self, y: np.ndarray) -> None:
        """Measurement update with y = [e, T]; NaN
        entries (missing marks) skipped."""
        d = self.d
        ok = np.isfinite(y)
        if not ok.any():
            return
        C = d.Cm[ok][:, d.est]
        P = d.P_kf
        S = C @ P @ C.T + d.Rn[np.ix_(ok, ok)]
        Kf = np.linalg.solve(S, C @ P).T
        innov = y[ok] - d.Cm[ok] @ self.x
        self.x[d.est] += Kf @ innov

    def control(self) -> np.ndarray:
        """Command increment du [m] from the current estimate."""
        return -self.d.K @ self.x

    def predict(self, u_applied: np.ndarray, e_meas: np.ndarray) -> None:
        """Time update with the command actually applied; the integrator adds
        the measured error where a mark arrived (the estimate otherwise)."""
        d = self.d
        x = self.x.copy()
        e_est = d.Cm[:d.n_e] @ x
        e_used = np.where(np.isfinite(e_meas), e_meas, e_est)
        du = u_applied - x[self.iu]
        x_new = d.A @ x + d.B @ du
        x_new[self.iq] = x[self.iq] + e_used
        self.x = x_new
