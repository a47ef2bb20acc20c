"""Per-unit loops on the coupled press: the multivariable check and detuning.

Each per-unit loop (PID, Smith predictor with no delay to predict) is tuned
on its own channel u_k -> e_k.  On the press the channels are coupled:
compensator k changes the strain that span k carries into span k+1, so loop
k's corrections disturb register k+1, whose loop corrects them and passes
them on.  Loops that each meet their margins can then amplify a disturbance
down the line: on press8 at 1 m/s, with every loop at Ms = 1.6, the
multivariable sensitivity S = (I + G C)^-1 peaked at sigma_max = 34 at
0.057 Hz and a disturbance at register 2 reached register 8 amplified 18x
(nonlinear steady run: colour 2 15 um, colour 8 109 um peak; open loop 16).

:func:`coupled_check` computes, from the coupled linear plant G (every
compensator to every register, the same plant the loops were tuned on) and
the loops' controllers C (diagonal), the peak over frequency of
sigma_max(S) (the multivariable Ms) and the exact stability of the coupled
closed loop (its eigenvalues).  :func:`detune_for_coupling` scales every
loop's gains at a speed by one factor alpha in (0, 1], the largest for which
the coupled loop is stable with sigma_max(S) <= the spec's Ms: a lower gain
moves the compensators less where the coupling is strong, and as alpha -> 0
S -> I.  The per-loop margins are then recomputed for the delivered gains.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .pid import PIDGains
from .pidsmith import closed_loop_matrix, discrete_grid, z_response


@dataclass(frozen=True)
class CoupledCheck:
    """The coupled closed loop of diagonal PID loops at one speed.

    Attributes
    ----------
    ms : float
        Peak over frequency of the largest singular value of S = (I + G C)^-1.
    frequency_hz : float
        Where it peaks.
    stable : bool
        Spectral radius of the coupled closed loop below 1.
    spectral_radius : float
    """

    ms: float
    frequency_hz: float
    stable: bool
    spectral_radius: float


def _mimo(lp):
    sys = lp.mimo()
    A, B, C, D = (np.atleast_2d(np.asarray(M, float)) for M in (sys.A, sys.B, sys.C, sys.D))
    return A, B, C, D


def _response(lp, w: np.ndarray):
    """(A, B, C, G(e^{jw dt})) of the coupled plant (compensators to registers)."""
    A, B, C, D = _mimo(lp)
    if np.any(np.abs(D) > 0):
        raise ValueError("coupled_check: the sampled plant is expected strictly proper")
    return A, B, C, z_response(A, B, C, D, np.exp(1j * w * lp.dt))


def coupled_check(lp, gains: list[PIDGains], w: np.ndarray | None = None,
                  _plant: tuple | None = None) -> CoupledCheck:
    """:class:`CoupledCheck` of ``gains`` (loops 2..N in order) on ``lp``
    (``_plant``: the plant's matrices and response on ``w``, computed once by
    :func:`detune_for_coupling`)."""
    w = discrete_grid(lp.dt, 1500) if w is None else w
    A, B, C, G = _response(lp, w) if _plant is None else _plant
    ts = lp.dt
    Cw = np.stack([g.response(w) for g in gains], axis=1)  # (nw, m)
    m = len(gains)
    S = np.linalg.inv(np.eye(m)[None] + G * Cw[:, None, :])
    sig = np.linalg.svd(S, compute_uv=False)[:, 0]
    i = int(np.argmax(sig))
    rho = float(np.max(np.abs(np.linalg.eigvals(closed_loop_matrix(A, B, C, gains, ts)))))
    return CoupledCheck(float(sig[i]), float(w[i] / (2 * np.pi)), rho < 1 - 1e-9, rho)


def detune_for_coupling(lp, gains: list[PIDGains], ms_max: float, *, steps: int = 20,
                        _plant: tuple | None = None
                        ) -> tuple[float, list[PIDGains], CoupledCheck, CoupledCheck]:
    """The largest common factor alpha in (0, 1] on every loop's gains for
    which the coupled loop is stable with multivariable Ms <= ``ms_max``.

    Returns (alpha, scaled gains, check of the tuned gains, check of the
    delivered ones).  alpha = 1 when the tuned gains already meet it; when no
    factor down to 2**-steps does, the smallest tried is returned and its
    check says it misses.  ``_plant``: the plant's matrices and response on
    the 1500-point grid, when the caller has them.
    """
    w = discrete_grid(lp.dt, 1500)
    # the plant's response does not change with alpha
    plant = _response(lp, w) if _plant is None else _plant
    first = coupled_check(lp, gains, w, plant)

    def scaled(alpha: float) -> list[PIDGains]:
        return [replace(g, kp=alpha * g.kp, ki=alpha * g.ki, kd=alpha * g.kd) for g in gains]

    def ok(ch: CoupledCheck) -> bool:
        return ch.stable and ch.ms <= ms_max

    if ok(first):
        return 1.0, list(gains), first, first
    # geometric search down, then bisection between the last miss and the first hit
    hi, lo, lo_check = 1.0, None, None
    alpha = 1.0
    for _ in range(steps):
        alpha *= 0.5
        ch = coupled_check(lp, scaled(alpha), w, plant)
        if ok(ch):
            lo, lo_check = alpha, ch
            break
        hi = alpha
    if lo is None:
        return alpha, scaled(alpha), first, coupled_check(lp, scaled(alpha), w, plant)
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        ch = coupled_check(lp, scaled(mid), w, plant)
        if ok(ch):
            lo, lo_check = mid, ch
        else:
            hi = mid
    return lo, scaled(lo), first, lo_check
