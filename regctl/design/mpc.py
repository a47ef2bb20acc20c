"""Rate-constrained MPC of the compensators, solved by OSQP.

Prediction model (discrete, one step per print repeat)::

    x_{i+1} = A x_i + B u_i + G d,     e_i = C x_i

with d the measured disturbances (load-cell infeed tension deviation, line
speed deviation) held over the horizon: that is the measured-disturbance
feed-forward.  Sparse formulation over z = [x_1..x_H, u_0..u_{H-1}, s_1..s_H]::

    min  sum_i e_i' Q e_i + u_i' R u_i + du_i' S du_i + rho |s_i|^2 (+ l1)
    s.t. x_{i+1} = A x_i + B u_i + G d            (equalities)
         -stroke <= u_i <= stroke                 (hard)
         -rate Ts <= u_i - u_{i-1} <= rate Ts     (hard; u_{-1} enters the bounds)
         |e_i| <= e_max + s_i, s_i >= 0           (soft output constraints)

Only the bounds ``l``, ``u`` and the linear cost ``q`` change from step to
step, so each solve is ``update(q=..., l=..., u=...)`` on one factorisation,
warm-started from the previous solution.  ``adaptive_rho_interval`` is fixed
so that results do not depend on timing (OSQP adapts rho on a timer
otherwise): the same inputs give the same commands.

Fallback: if OSQP does not return ``solved`` (or the solution is not
finite), the command is the previous command moved toward the *shifted
previous plan* within the rate limit, or held if there is none.  It is never
NaN, never outside the stroke or rate limits, and the controller counts the
event (:attr:`MPCController.fallbacks`, with the OSQP status).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp


@dataclass(frozen=True)
class MPCWeights:
    q_error: float = 1.0  #: on e^2 (relative)
    r_input: float = 1e-3  #: on u^2
    r_rate: float = 0.3  #: on du^2
    soft_penalty: float = 1e3  #: on slack^2 (relative to q_error)
    e_max: float = 100e-6  #: m, soft register tolerance


class MPCProblem:
    """The sparse QP of one prediction model, factorised once."""

    def __init__(self, A, B, G, C, *, horizon: int, stroke, rate_step, w: MPCWeights,
                 max_iter: int = 4000, eps: float = 1e-4, Cextra=None, q_extra: float = 0.0):
        A, B, G, C = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B, G, C))
        # Internally commands and errors are in micrometres (u_s = 1e6 u,
        # e_s = 1e6 e) so that the QP is well conditioned; the state keeps its
        # SI units.
        self.u_scale = 1e6
        B = B / self.u_scale
        # State scaling x = Tx xs with Tx_ii the RMS response of state i to
        # unit (1 µm) white inputs over a few horizons (finite Gramian), so
        # that every QP variable is O(1).
        Wc = np.zeros((A.shape[0], A.shape[0]))
        Ak = B.copy()
        for _ in range(4 * int(horizon)):
            Wc += Ak @ Ak.T
            Ak = A @ Ak
        tx = np.sqrt(np.maximum(np.diag(Wc), 0.0))
        tx = np.where(tx > 1e-9 * max(tx.max(), 1e-300), tx, 1.0)
        self.tx = tx
        A = A * (1.0 / tx)[:, None] * tx[None, :]
        B = B / tx[:, None]
        G = G / tx[:, None]
        C = C * tx[None, :]
        self.A, self.B, self.G, self.C = A, B, G, C
        n, m = B.shape
        ne = C.shape[0]
        H = int(horizon)
        self.n, self.m, self.ne, self.H = n, m, ne, H
        self.stroke = np.broadcast_to(np.asarray(stroke, dtype=float), (m,)) * self.u_scale
        self.rate_step = np.broadcast_to(np.asarray(rate_step, dtype=float), (m,)) * self.u_scale
        nx, nu, ns = H * n, H * m, H * ne
        self.nz = nx + nu + ns
        self.ix = slice(0, nx)
        self.iu = slice(nx, nx + nu)
        self.isl = slice(nx + nu, nx + nu + ns)
        # scale the register error to micrometres internally for conditioning
        self.e_scale = 1e6
        Qe = w.q_error * self.e_scale**2 * (C.T @ C)
        self.weights, self.q_extra, self.Cextra = w, q_extra, None
        if Cextra is not None and q_extra > 0:
            # extra cost outputs (the register-error integrator), same scaling
            Cx_ = np.atleast_2d(np.asarray(Cextra, dtype=float)) * tx[None, :]
            self.Cextra = Cx_
            Qe = Qe + q_extra * self.e_scale**2 * (Cx_.T @ Cx_)
        Px = sp.kron(sp.eye(H), sp.csc_matrix(Qe + 1e-9 * np.eye(n)))
        # du = u_i - u_{i-1}: D u with D the first-difference operator
        Dm = sp.eye(H) - sp.eye(H, k=-1)
        Rr = w.r_rate * (self.e_scale / self.u_scale) ** 2
        Ri = w.r_input * (self.e_scale / self.u_scale) ** 2
        Pu = sp.kron(Dm.T @ Dm, Rr * sp.eye(m)) + sp.kron(sp.eye(H), Ri * sp.eye(m))
        Ps = sp.eye(ns) * w.soft_penalty * w.q_error  # slack is in µm already
        P = sp.block_diag([Px, Pu, Ps], format="csc")
        self._Rr = Rr
        # equality: x_{i+1} - A x_i - B u_i = G d (x_0 given)
        Aeq_x = sp.eye(nx) - sp.kron(sp.eye(H, k=-1), sp.csc_matrix(A))
        Aeq_u = -sp.kron(sp.eye(H), sp.csc_matrix(B))
        Aeq = sp.hstack([Aeq_x, Aeq_u, sp.csc_matrix((nx, ns))])
        # bounds on u
        Au = sp.hstack([sp.csc_matrix((nu, nx)), sp.eye(nu), sp.csc_matrix((nu, ns))])
        # rate rows: u_i - u_{i-1} (u_{-1} in the bounds)
        Ad = sp.hstack([sp.csc_matrix((nu, nx)), sp.kron(Dm, sp.eye(m)), sp.csc_matrix((nu, ns))])
        # soft outputs: -inf <= C x_i - s_i <= e_max and -e_max <= C x_i + s_i
        Cx = sp.kron(sp.eye(H), sp.csc_matrix(C * self.e_scale))
        Aso1 = sp.hstack([Cx, sp.csc_matrix((ns, nu)), -sp.eye(ns)])
        Aso2 = sp.hstack([Cx, sp.csc_matrix((ns, nu)), sp.eye(ns)])
        As = sp.hstack([sp.csc_matrix((ns, nx + nu)), sp.eye(ns)])
        self.Acon = sp.vstack([Aeq, Au, Ad, Aso1, Aso2, As], format="csc")
        self.rows = np.cumsum([0, nx, nu, nu, ns, ns, ns])
        self.e_max = w.e_max * self.e_scale
        self.q = np.zeros(self.nz)
        lo, hi = self._bounds(np.zeros(n), np.zeros(m), np.zeros(G.shape[1]))
        self.solver = osqp.OSQP()
        self.solver.setup(P=P, q=self.q, A=self.Acon, l=lo, u=hi, verbose=False,
                          warm_starting=True, adaptive_rho=True, adaptive_rho_interval=25,
                          max_iter=max_iter, eps_abs=eps, eps_rel=eps, polishing=False,
                          check_termination=10)
        self.last_plan: np.ndarray | None = None

    def _bounds(self, x0, u_prev, d):
        n, m, H = self.n, self.m, self.H
        inf = np.inf
        gd = self.G @ d
        beq = np.tile(gd, H)
        beq[:n] += self.A @ x0
        ub = np.tile(self.stroke, H)
        rate = np.tile(self.rate_step, H)
        dlo, dhi = -rate.copy(), rate.copy()
        dlo[:m] += u_prev
        dhi[:m] += u_prev
        ns = H * self.ne
        lo = np.concatenate([beq, -ub, dlo, np.full(ns, -inf), np.full(ns, -self.e_max),
                             np.zeros(ns)])
        hi = np.concatenate([beq, ub, dhi, np.full(ns, self.e_max), np.full(ns, inf),
                             np.full(ns, inf)])
        return lo, hi

    def solve(self, x0, u_prev, d) -> tuple[np.ndarray | None, str, np.ndarray | None]:
        """First command of the optimal plan (None on failure), status, plan."""
        u_prev = np.asarray(u_prev, float) * self.u_scale
        lo, hi = self._bounds(np.asarray(x0, float) / self.tx, u_prev, np.asarray(d, float))
        # the rate penalty on the first move involves u_{-1}: linear cost term
        q = self.q.copy()
        q[self.iu.start:self.iu.start + self.m] = -self._Rr * u_prev
        self.solver.update(q=q, l=lo, u=hi)
        res = self.solver.solve(raise_error=False)
        status = res.info.status
        if status != "solved" or res.x is None or not np.all(np.isfinite(res.x)):
            return None, status, None
        plan = res.x[self.iu].reshape(self.H, self.m) / self.u_scale
        self.last_plan = plan
        return plan[0].copy(), status, plan


def fallback_command(u_prev: np.ndarray, plan: np.ndarray | None, stroke, rate_step
                     ) -> np.ndarray:
    """The documented safe command after a failed solve.

    The second move of the last good plan if there is one (what that plan
    intended for now), else the previous command held; always clipped to the
    rate and stroke limits around the previous command.
    """
    target = u_prev if plan is None or len(plan) < 2 else plan[1]
    target = np.where(np.isfinite(target), target, u_prev)
    step = np.clip(target - u_prev, -rate_step, rate_step)
    return np.clip(u_prev + step, -stroke, stroke)
