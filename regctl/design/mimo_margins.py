"""Margins of the coupled (MIMO) designs at the plant input.

The observer-based controller is written as a discrete system K(z) from the
measurements y = [e, T] to the command u; with the plant P(z) from u to y the
loop broken at the plant input is L(z) = -K(z) P(z) (m x m).  Reported:
loop-at-a-time margins of every channel (the others closed) and the
multi-loop disk margin, all on the exact per-repeat plant (whose delays are
whole samples), plus the closed-loop eigenvalues.
"""

from __future__ import annotations

import numpy as np

from ..robustness import loop_at_a_time, loop_margins, mimo_disk_margin
from .pidsmith import discrete_grid, z_response


def observer_controller(d):
    """(Ak, Bk, Ck, Dk) of u = K(z) y for the LQG of design ``d``.

    Current-estimate filter: xhat = xp + L (y - Cm xp); u = u_prev + du with
    du = -K xhat; the prediction xp+ = A xhat + B du.  The integrator state
    uses the measured error (q+ = q + e), the command state is exact.
    """
    n_est = d.est
    na = d.A.shape[0]
    P = d.P_kf
    C = d.Cm[:, n_est]
    Lf = np.zeros((na, d.Cm.shape[0]))
    Lf[n_est] = P @ C.T @ np.linalg.inv(C @ P @ C.T + d.Rn)
    I = np.eye(na)
    # xhat = (I - Lf Cm) xp + Lf y ; du = -K xhat ; xp+ = A xhat + B du
    M = I - Lf @ d.Cm
    Acl = (d.A - d.B @ d.K) @ M
    Bcl = (d.A - d.B @ d.K) @ Lf
    # the integrator row uses the measured e directly (current e): q+ = q + e
    iq = slice(d.n_plant + d.n_u, d.n_plant + d.n_u + d.n_e)
    Acl[iq] = 0.0
    Acl[iq, iq] = np.eye(d.n_e)
    Bcl[iq] = 0.0
    Bcl[iq, :d.n_e] = np.eye(d.n_e)
    # output: the command applied over the next repeat, u = u_prev + du
    iu = slice(d.n_plant, d.n_plant + d.n_u)
    Ck = (np.eye(na)[iu] - d.K) @ M
    Dk = -d.K @ Lf
    # the command state of the next step equals the output
    Acl[iu] = Ck
    Bcl[iu] = Dk
    # the controller's feedback part reads marks and load cells only (the
    # line-speed preview's known states are written from outside the loop)
    ny = d.n_e + d.n_T
    return Acl, Bcl[:, :ny], Ck, Dk[:, :ny]


def plant_and_controller(d, lp, n_units: int):
    """(Ap, Bp, Cp, Dp), (Ak, Bk, Ck, Dk): the full plant from u to the measured
    [e, T] and the observer-based controller of design ``d`` (for a design
    whose commands ramp, the plant from the knots,
    :meth:`regctl.linearize.LinearPlant.knot_subsystem`)."""
    N = n_units
    e = [f"e_{k}" for k in range(2, N + 1)]
    T = [f"T_{j}" for j in range(N + 1)][: d.n_T]
    if d.ramp:
        return lp.knot_subsystem(e + T), observer_controller(d)
    ss = lp.subsystem([f"u_{k}" for k in range(2, N + 1)], e + T)
    return tuple(np.asarray(M) for M in (ss.A, ss.B, ss.C, ss.D)), observer_controller(d)


def loop_matrix(d, lp, n_units: int, w: np.ndarray) -> np.ndarray:
    """The loop broken at the plant input, L = -K P, shape (n_w, m, m)."""
    (Ap, Bp, Cp, Dp), (Ak, Bk, Ck, Dk) = plant_and_controller(d, lp, n_units)
    z = np.exp(1j * np.asarray(w) * lp.dt)
    Pz = z_response(Ap, Bp, Cp, Dp, z)
    Kz = z_response(Ak, Bk, Ck, Dk, z)
    # positive-feedback controller u = K y; the negative-feedback loop is -K P
    return -np.einsum("wij,wjk->wik", Kz, Pz)


def coupled_loops(doc: dict, index: int, lp, w: np.ndarray) -> dict[int, np.ndarray]:
    """Loop-at-a-time transfers of a coupled design (the engine's loop hook)."""
    from .coupled import design_from_entry

    d = design_from_entry(doc["schedule"][index])
    L = loop_matrix(d, lp, doc["n_units"], w)
    return {k: Lk for k, Lk in zip(range(2, doc["n_units"] + 1), loop_at_a_time(L),
                                   strict=True)}


def lqg_margins(d, lp, plant, spec) -> tuple[dict, dict]:
    """Loop-at-a-time and multi-loop disk margins plus closed-loop eigenvalues."""
    N = plant.n_units
    (Ap, Bp, Cp, Dp), (Ak, Bk, Ck, Dk) = plant_and_controller(d, lp, N)
    w = discrete_grid(lp.dt)  # the grid every design's margins use
    L = loop_matrix(d, lp, N, w)
    loops = loop_at_a_time(L)
    per = {}
    checks = {}
    rob = spec.robustness
    for k, Lk in zip(range(2, N + 1), loops, strict=True):
        m = loop_margins(Lk, w)
        per[str(k)] = m.to_dict()
        c = m.meets(ms_max=rob.ms_max, pm_min=rob.pm_min, gm_min=rob.gm_min,
                    dm_min=rob.dm_min)
        checks[str(k)] = {n: [bool(a), float(b), float(cc)] for n, (a, b, cc) in c.items()}
    alpha, alpha_sv = mimo_disk_margin(L)
    # closed loop: plant + controller
    nP, nK = Ap.shape[0], Ak.shape[0]
    Acl = np.zeros((nP + nK, nP + nK))
    Acl[:nP, :nP] = Ap + Bp @ Dk @ Cp
    Acl[:nP, nP:] = Bp @ Ck
    Acl[nP:, :nP] = Bk @ Cp
    Acl[nP:, nP:] = Ak
    rho = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    checks["closed_loop"] = {"stable": [rho < 1.0, rho, 1.0]}
    return {"loop_at_a_time": per, "multiloop_disk_margin": alpha,
            "multiloop_disk_margin_sv_bound": alpha_sv,
            "closed_loop_spectral_radius": rho}, checks
