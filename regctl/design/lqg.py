"""Coupled-unit LQG: LQR with integral action and input-rate penalty, plus a
Kalman filter on register marks and load-cell tensions.

Plant (discrete, one sample per print repeat, delays as states)::

    x+ = A x + B u + G d,     e = Ce x,     T = Ct x

with u the N-1 compensator commands, d the disturbances (infeed tension, ...)
and e the N-1 registration errors.  The design model appends

* the command itself as a state, u+ = u + du, so that the LQR penalises the
  command *rate* du (the compensator's rate limit) as well as its size;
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

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla


@dataclass(frozen=True)
class LQGWeights:
    """Weights and noise levels (SI)."""

    q_error: float = 1.0  #: on e^2 [1/m^2], relative
    q_integral: float = 0.05  #: on the error integral
    r_input: float = 1e-3  #: on u^2
    r_rate: float = 1.0  #: on du^2
    mark_noise: float = 5e-6  #: m RMS
    tension_noise: float = 2.0  #: N RMS
    disturbance_rms: float = 6.0  #: N RMS of the infeed-tension disturbance
    disturbance_pole: float = 0.3  #: AR(1) pole per sample
    process_noise: float = 1e-7  #: m RMS of an unstructured error drift


@dataclass
class LQGDesign:
    """Matrices of the augmented design model, LQR gain and Kalman gain."""

    A: np.ndarray
    B: np.ndarray
    Cm: np.ndarray  #: measured outputs: marks then tensions
    K: np.ndarray  #: du = -K xa
    n_plant: int
    n_u: int
    n_e: int
    n_T: int
    Qn: np.ndarray
    Rn: np.ndarray
    P_kf: np.ndarray  #: steady a-priori error covariance

    @property
    def closed_loop_poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A - self.B @ self.K)


def design_lqg(A, Bu, Gd, Ce, Ct, w: LQGWeights, *, d_index: int = 0) -> LQGDesign:
    """Design the coupled LQG (see the module docstring).

    Parameters
    ----------
    A, Bu, Gd, Ce, Ct : arrays
        Discrete plant; ``Gd[:, d_index]`` is the infeed-tension input [per N].
    """
    A, Bu, Gd, Ce, Ct = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, Bu, Gd, Ce, Ct))
    n, m = Bu.shape
    ne, nT = Ce.shape[0], Ct.shape[0]
    g = Gd[:, [d_index]]
    a = w.disturbance_pole
    # augmented state xa = [x, u, q, d]
    na = n + m + ne + 1
    Aa = np.zeros((na, na))
    Aa[:n, :n] = A
    Aa[:n, n:n + m] = Bu
    Aa[:n, -1:] = g
    Aa[n:n + m, n:n + m] = np.eye(m)
    Aa[n + m:n + m + ne, :n] = Ce
    Aa[n + m:n + m + ne, n + m:n + m + ne] = np.eye(ne)
    Aa[-1, -1] = a
    Ba = np.zeros((na, m))
    Ba[:n] = Bu
    Ba[n:n + m] = np.eye(m)
    # LQR on the controllable part: the disturbance state is not controllable
    # but stable; its effect is handled by the Riccati solution (it enters Q
    # through e).  Weighting:
    Cq = np.zeros((ne, na))
    Cq[:, :n] = Ce
    Q = w.q_error * Cq.T @ Cq
    Q[n + m:n + m + ne, n + m:n + m + ne] += w.q_integral * np.eye(ne)
    Q[n:n + m, n:n + m] += w.r_input * np.eye(m)
    Q += 1e-12 * np.eye(na)
    R = w.r_rate * np.eye(m)
    scale = 1.0 / max(np.max(np.abs(Q)), 1e-30)
    P = sla.solve_discrete_are(Aa, Ba, Q * scale, R * scale)
    K = np.linalg.solve(R * scale + Ba.T @ P @ Ba, Ba.T @ P @ Aa)
    # Kalman filter: measured marks (e) and tensions; the command state u and
    # the integrator q are known exactly (they are the controller's own).
    Cm = np.zeros((ne + nT, na))
    Cm[:ne, :n] = Ce
    Cm[ne:, :n] = Ct
    Qn = np.zeros((na, na))
    Qn[:n, :n] = w.process_noise**2 * np.eye(n)
    Qn[-1, -1] = (1 - a * a) * w.disturbance_rms**2
    Rn = np.diag([w.mark_noise**2] * ne + [w.tension_noise**2] * nT)
    # only the plant and disturbance states are estimated
    est = np.r_[np.arange(n), [na - 1]]
    Ae = Aa[np.ix_(est, est)]
    Ce_ = Cm[:, est]
    Qe = Qn[np.ix_(est, est)] + 1e-18 * np.eye(len(est))
    Pe = sla.solve_discrete_are(Ae.T, Ce_.T, Qe, Rn)
    P_kf = np.zeros((na, na))
    P_kf[np.ix_(est, est)] = Pe
    return LQGDesign(Aa, Ba, Cm, K, n, m, ne, nT, Qn, Rn, P_kf)


class LQGFilter:
    """Run-time Kalman filter and LQR of one :class:`LQGDesign`."""

    def __init__(self, design: LQGDesign):
        self.d = design
        na = design.A.shape[0]
        self.x = np.zeros(na)
        n, m, ne = design.n_plant, design.n_u, design.n_e
        self.est = np.r_[np.arange(n), [na - 1]]
        self.ni = slice(n + m, n + m + ne)
        self.nu = slice(n, n + m)

    def update(self, e: np.ndarray, T: np.ndarray) -> None:
        """Measurement update; NaN entries of ``e`` (missing marks) are skipped."""
        d = self.d
        y = np.r_[e, T]
        ok = np.isfinite(y)
        if not ok.any():
            return
        C = d.Cm[ok][:, self.est]
        P = d.P_kf[np.ix_(self.est, self.est)]
        S = C @ P @ C.T + d.Rn[np.ix_(ok, ok)]
        Kf = np.linalg.solve(S, C @ P).T
        innov = y[ok] - d.Cm[ok] @ self.x
        self.x[self.est] += Kf @ innov

    def control(self) -> np.ndarray:
        """Command increment du from the current estimate."""
        return -self.d.K @ self.x

    def predict(self, du: np.ndarray, e_meas: np.ndarray) -> None:
        """Time update with the applied increment; the integrator uses the
        measured error where available (estimate otherwise)."""
        d = self.d
        x = self.x
        e_est = d.Cm[:d.n_e] @ x
        e_used = np.where(np.isfinite(e_meas), e_meas, e_est)
        q_new = x[self.ni] + e_used
        x_new = d.A @ x + d.B @ du
        x_new[self.ni] = q_new
        self.x = x_new
