"""Rate-constrained MPC of the compensators: a condensed QP solved by OSQP.

Prediction model
----------------
The coupled LQG's design model (:mod:`regctl.design.lqg`), one step per
print repeat, augmented state z = [x, u_prev, q, xd] (plant, command held
from the previous repeat, register-error integrators, disturbance states:
AR(1) infeed tension and doctor-blade harmonics).  The LQG writes it with
the command *increment* as input, z+ = Aa z + Ba du; with the command itself
as input (du = u - S z, S picking u_prev out of z)::

    z_{k+1} = Ab z_k + Ba u_k,    Ab = Aa - Ba S,    e_k = Ce z_k

The disturbance states of z_0 (the Kalman estimate) are propagated by their
own dynamics inside Ab: that is the measured-disturbance feed-forward from
the load cells (infeed tension) and of the estimated blade torque.

Cost
----
The LQG's own stage cost and, as terminal cost, its infinite-horizon cost to
go P (the DARE of the design)::

    J = sum_{k=1}^{H-1} z_k' Q z_k + z_H' P z_H
        + sum_{k=0}^{H-1} du_k' R du_k + rho sum_c s_c^2

with Q = q_error e'e + q_integral q'q + r_input u_prev'u_prev and
R = r_rate, errors and commands in micrometres (:func:`lqr_cost`).  Where
no constraint is active the first move is therefore exactly the LQG's,
u_0 = u_{-1} - K z_0, at any horizon (tested); the horizon only has to be
long enough for the constraints to be anticipated.  (Without the terminal
cost a horizon of 10 repeats let colour 8 of press8 drift into a growing
oscillation.)

Condensed QP
------------
The states are eliminated: Z = [z_1..z_H] = Phi z_0 + Gamma U, so the
variables are only the commands U = [u_0..u_{H-1}] (N-1 per step) and one
slack per colour, in micrometres::

    min  U' Hu U + 2 (F z_0)' U + rho s's
    s.t. -stroke <= u_k <= stroke                     (hard)
         -rate Ts <= u_k - u_{k-1} <= rate Ts          (hard; u_{-1} in the bounds)
         |e_{c,k}| <= e_max + s_c, s_c >= 0, k = k_c..H  (soft output constraint)

with Hu = Gamma' Qbar Gamma + D' R D (Qbar = diag(Q, .., Q, P), D the first
difference), F = Gamma' Qbar Phi - D' R E_0 S (the rate cost of the first
move against u_{-1}) and the predicted errors e = Ee z_0 + Eu U.  Hu, F, Ee
and Eu are constant for a grid speed and built once, when the controller is
constructed; each repeat costs two matrix-vector products,
``update(q=..., l=..., u=...)`` (no refactorisation) and a warm-started
solve.  The stroke and rate rows are a sparse constant matrix, the soft rows
dense but only N-1 per step.  In micrometres Hu is well conditioned
(condition number 15 on press8 at the 10-repeat horizon).  The QP is always
feasible (the previous command lies inside the stroke, the soft rows have
their slacks), so a failed solve is a numerical event.

One slack per colour over the whole horizon (as MATLAB's MPC toolbox uses
one ECR slack, but per colour): the slack is the colour's worst predicted
excursion beyond the tolerance, a colour whose tolerance cannot be held
does not relax the others', and the QP carries N-1 slacks instead of
(N-1) H.  The soft penalty is quadratic: the tolerance can be exceeded by a
little when it binds, by about the error cost's gradient over 2 rho.  Colour
c's soft rows start at mark k_c (:func:`soft_window`): before it, its own
compensator moves the register only the wrong way, and a soft row there
made the loop oscillate (press8: k_c = 4, the fourth mark, at every grid
speed).

Solver settings: ``adaptive_rho_interval`` is fixed so that results do not
depend on timing (OSQP adapts rho on a timer otherwise): the same inputs
give the same commands.  Polishing is off.  Tolerances 1e-3 in micrometres
(:data:`OSQP_SETTINGS`): on press8's ``tension-step`` the first moves are
within 0.02 µm of a 1e-8 solve in 10 iterations (1e-2: 0.3 µm in 5);
checking termination every 5 iterations was faster than every one.

Fallback: if OSQP does not return ``solved`` (or the solution is not
finite), the command is the previous command moved toward the second move
of the last good plan within the rate limit, or held if there is none
(:func:`fallback_command`).  It is never NaN, never outside the stroke or
rate limits, and the controller counts the event
(:attr:`regctl.design.mpc_runtime.MPCController.fallbacks`, with the OSQP
status).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp

from .lqg import U_SCALE, LQGDesign, stage_cost

#: OSQP settings (tolerances in micrometres: 1e-3 um on commands of tens of um)
OSQP_SETTINGS = {"eps_abs": 1e-3, "eps_rel": 1e-3, "max_iter": 4000, "polishing": False,
                 "adaptive_rho": True, "adaptive_rho_interval": 25, "check_termination": 5,
                 "warm_starting": True, "verbose": False}


@dataclass(frozen=True)
class MPCWeights:
    """Weights of the MPC (the LQG's, plus the soft constraint).

    Errors and commands are weighted in micrometres; all weights relative.
    """

    q_error: float  #: on e^2
    q_integral: float  #: on the error integral q^2
    r_input: float  #: on u^2
    r_rate: float  #: on du^2
    soft_penalty: float  #: on slack^2, relative to q_error
    e_max: float  #: m, soft register tolerance

    def __post_init__(self) -> None:
        for name in ("q_error", "q_integral", "r_input", "soft_penalty", "e_max"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"MPCWeights.{name} = {getattr(self, name)!r}: expected >= 0")
        if not self.r_rate > 0:
            raise ValueError(f"MPCWeights.r_rate = {self.r_rate!r}: expected > 0 (the LQG's "
                             "Riccati equation needs a positive rate weight)")


@dataclass(frozen=True)
class MPCSolution:
    """One solve: the first command [m] (None if the solve failed), the OSQP
    status, the whole plan [m] (horizon, N-1) and the iterations taken."""

    command: np.ndarray | None
    status: str
    plan: np.ndarray | None
    iterations: int


def lqr_cost(design: LQGDesign, w: MPCWeights) -> tuple[np.ndarray, np.ndarray]:
    """Stage cost (Q on z, R on du) of the coupled LQG, SI state, µm weights.

    :func:`regctl.design.lqg.stage_cost`, the one the LQG is designed with,
    so that the DARE of (Aa, Ba, Q, R) gives the LQG's gain K
    (``tests/test_design.py`` checks it).

    Parameters
    ----------
    design : LQGDesign
        Dimensions and the mark rows of ``Cm``.
    w : MPCWeights

    Returns
    -------
    Q : array (na, na)
        On the augmented state z = [x, u_prev, q, xd] [cost per SI unit^2].
    R : array (N-1, N-1)
        On the command increment du [cost per m^2].
    """
    return stage_cost(design.Cm[:design.n_e, :design.n_plant], design.A.shape[0],
                      design.n_u, w)


def terminal_cost(design: LQGDesign, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Infinite-horizon cost to go z' P z of the LQG (DARE of the design model)."""
    return sla.solve_discrete_are(design.A, design.B, Q, R)


class MPCProblem:
    """The condensed QP of one grid speed, set up (and factorised) once.

    Parameters
    ----------
    design : LQGDesign
        The coupled design at this speed: model, dimensions (see the module
        docstring for the coordinates).
    horizon : int
        Prediction horizon H [repeats], >= 1.
    stroke : array (N-1,)
        Compensator stroke [m] (hard bound on every command).
    weights : MPCWeights
    terminal : array (na, na), optional
        Terminal cost P; default the DARE of the design (:func:`terminal_cost`).
    settings : dict, optional
        OSQP settings overriding :data:`OSQP_SETTINGS`.
    """

    def __init__(self, design: LQGDesign, *, horizon: int, stroke, weights: MPCWeights,
                 terminal: np.ndarray | None = None, settings: dict | None = None):
        H = int(horizon)
        if H < 1:
            raise ValueError(f"MPC horizon = {horizon!r}: expected at least 1 repeat")
        d = design
        n, m, ne = d.n_plant, d.n_u, d.n_e
        na = d.A.shape[0]
        self.design, self.weights, self.H, self.m, self.ne, self.na = d, weights, H, m, ne, na
        self.iu = slice(n, n + m)
        self.u_scale = U_SCALE  # QP variables in µm
        self.stroke = np.broadcast_to(np.asarray(stroke, float), (m,)) * U_SCALE
        Q, R = lqr_cost(d, weights)
        P = terminal_cost(d, Q, R) if terminal is None else np.asarray(terminal, float)
        self.Q, self.R, self.P = Q, R, P
        # absolute command as input: z+ = Ab z + Bs u (u in µm)
        Sel = np.zeros((m, na))
        Sel[:, self.iu] = np.eye(m)
        Ab = d.A - d.B @ Sel
        Bs = d.B / U_SCALE
        Ce = d.Cm[:ne] * U_SCALE  # µm of error per SI state
        # Phi_k = Ab^k, Gamma_k = [Ab^{k-1} Bs, ..., Bs, 0...] for k = 1..H
        Phi = np.empty((H, na, na))
        Gam = np.zeros((H, na, H * m))
        Ak = np.eye(na)
        for k in range(H):
            if k:
                Gam[k, :, :k * m] = Ab @ Gam[k - 1, :, :k * m]
            Gam[k, :, k * m:(k + 1) * m] = Bs
            Ak = Ab @ Ak
            Phi[k] = Ak
        # cost: Z' Qbar Z with Qbar = diag(Q, ..., Q, P), plus the rate term
        # ||D U - E0 u_{-1}||_R^2 (D the first difference, E0 picks block 0)
        Rs = R / U_SCALE**2
        D = sp.eye(H) - sp.eye(H, k=-1)
        DR = sp.kron(D, sp.eye(m)).toarray()
        Hu = DR.T @ np.kron(np.eye(H), Rs) @ DR
        F = np.zeros((H * m, na))
        for k in range(H):
            W = P if k == H - 1 else Q
            GW = Gam[k].T @ W
            Hu += GW @ Gam[k]
            F += GW @ Phi[k]
        # linear term of the rate cost: -D' R E0 u_{-1}, u_{-1} = S z0 (in µm)
        F[:m] -= Rs @ Sel * U_SCALE
        self.Hu = 0.5 * (Hu + Hu.T)
        self.F = F
        # predicted errors e_k (k = 1..H, colour-major within a step), µm
        self.Ee = np.einsum("ij,kjl->kil", Ce, Phi).reshape(H * ne, na)
        self.Eu = np.einsum("ij,kjl->kil", Ce, Gam).reshape(H * ne, H * m)
        self.e_max = weights.e_max * U_SCALE
        self.soft_from = soft_window(self.Eu, H, m, ne)
        # tolerance per predicted error: unbounded before a colour's window
        self._e_tol = np.full((H, ne), self.e_max)
        for c, k0 in enumerate(self.soft_from):
            self._e_tol[:k0, c] = np.inf
        self._e_tol = self._e_tol.ravel()
        nU = H * m
        self.nU, self.nz = nU, nU + ne
        rho = weights.soft_penalty * weights.q_error
        Pq = sp.block_diag([sp.csc_matrix(2 * self.Hu), 2 * rho * sp.eye(ne)], format="csc")
        one = sp.kron(np.ones((H, 1)), sp.eye(ne))
        Eu_s = sp.csc_matrix(self.Eu)
        Z = sp.csc_matrix((nU, ne))
        self.Acon = sp.vstack([
            sp.hstack([sp.eye(nU), Z]),                        # stroke
            sp.hstack([sp.kron(D, sp.eye(m)), Z]),             # rate u_k - u_{k-1}
            sp.hstack([Eu_s, -one]),                           # e - s <= e_max
            sp.hstack([Eu_s, one]),                            # e + s >= -e_max
            sp.hstack([sp.csc_matrix((ne, nU)), sp.eye(ne)]),  # s >= 0
        ], format="csc")
        self._q = np.zeros(self.nz)
        lo, hi = self._bounds(np.zeros(na), np.ones(m))
        opts = dict(OSQP_SETTINGS, **(settings or {}))
        self.solver = osqp.OSQP()
        self.solver.setup(P=sp.triu(Pq, format="csc"), q=self._q, A=self.Acon, l=lo, u=hi,
                          **opts)

    @property
    def n_variables(self) -> int:
        """QP variables: commands over the horizon plus one slack per colour."""
        return self.nz

    def _bounds(self, z0: np.ndarray, rate_step_um: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        H, m, ne = self.H, self.m, self.ne
        u_prev = z0[self.iu] * U_SCALE
        ub = np.tile(self.stroke, H)
        rate = np.tile(rate_step_um, H)
        dlo, dhi = -rate, rate.copy()
        dlo[:m] += u_prev
        dhi[:m] += u_prev
        e_free = self.Ee @ z0
        inf = np.full(H * ne, np.inf)
        lo = np.concatenate([-ub, dlo, -inf, -self._e_tol - e_free, np.zeros(ne)])
        hi = np.concatenate([ub, dhi, self._e_tol - e_free, inf, np.full(ne, np.inf)])
        return lo, hi

    def solve(self, z0, rate_step) -> MPCSolution:
        """Solve the QP of one repeat, warm-started from the previous solve.

        Parameters
        ----------
        z0 : array (na,)
            Estimated augmented state [x, u_prev, q, xd] (SI); it holds the
            previous command u_{-1} of the rate rows.
        rate_step : float or array (N-1,)
            Largest command change over this repeat [m] (rate limit x period).

        Returns
        -------
        MPCSolution
            ``command`` None when OSQP did not return ``solved``.
        """
        z0 = np.asarray(z0, float)
        rate_um = np.broadcast_to(np.asarray(rate_step, float), (self.m,)) * U_SCALE
        lo, hi = self._bounds(z0, rate_um)
        q = self._q
        q[:self.nU] = 2 * (self.F @ z0)
        self.solver.update(q=q, l=lo, u=hi)
        res = self.solver.solve(raise_error=False)
        status = str(res.info.status)
        iters = int(res.info.iter)
        if status != "solved" or res.x is None or not np.all(np.isfinite(res.x)):
            return MPCSolution(None, status, None, iters)
        plan = res.x[:self.nU].reshape(self.H, self.m) / U_SCALE
        return MPCSolution(plan[0].copy(), status, plan, iters)


def soft_window(Eu: np.ndarray, H: int, m: int, ne: int) -> np.ndarray:
    """First predicted mark (0 = the next) of each colour's soft rows.

    Under eq 1 as printed (``[registration] compensator = "eq1"``) a
    compensator's move first shifts its own colour's register the wrong way
    (it changes the span's strain at once, eq 3, and eq 1 integrates that
    strain; press8: +0.10, +0.23, -0.09, -0.55 per unit step over the next
    four marks at every grid speed) and makes its lasting, opposite effect
    only once the web has crossed the span.  A soft row on those first marks
    can be met only through the wrong-way part, and an MPC that chases it
    drives the loop into a growing oscillation (measured, press8
    ``tension-step`` at 0.6 m/s, e_max = 30 um, linear plant: mean peak 61 um
    against 15 um unconstrained; nonlinear ``steady``: 229 um).  So colour
    c's rows start at the first mark at which a step of its own compensator
    has made half of its effect at the horizon, with that effect's sign.
    With the kinematic compensator the move acts in its own direction from
    the first mark and reaches half its effect after ~l/V ln 2 (the third
    or fourth mark on press8): the rows then skip only marks it cannot yet
    move far.
    """
    out = np.zeros(ne, dtype=int)
    for c in range(min(ne, m)):
        U = np.zeros((H, m))
        U[:, c] = 1.0
        r = (Eu @ U.ravel()).reshape(H, ne)[:, c]
        fin = r[-1]
        ok = (np.sign(r) == np.sign(fin)) & (np.abs(r) >= 0.5 * abs(fin))
        out[c] = int(np.argmax(ok)) if ok.any() and fin != 0 else 0
    return out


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
