"""Rational dynamics plus output delays: exact discretisation, Padé, frequency response.

A :class:`DelaySystem` is a finite-dimensional LTI core

    dz/dt = A z + B w,        y(t) = C z(t) + D w(t) + sum_c  y_c(t)

whose outputs receive *delay channels* c, each a scalar signal
``s_c = c_c z + d_c w`` of the core passed through either

* a point delay,         ``y_c(t) = s_c(t - tau_c)``            (transfer ``e^{-s tau}``), or
* a window (distributed delay),  ``y_c(t) = integral_{t - tau_c}^{t} s_c``
  (transfer ``(1 - e^{-s tau}) / s``).

This is the structure of the linearised registration error (eq 1 of the
reference paper, see :mod:`regctl.linearize`): the delays live on the
output side, so the core stays small and the delays stay explicit.  Three
realisations are provided:

1. :func:`discretize` -- exact at the sample instants for inputs held over a
   sample (zero-order hold; or ramped, see ``DelaySystem.ramps``), with shift
   registers for point delays and FIR sums for windows, the fractional part
   of a delay by the *modified z-transform* (no approximation, no extra
   dynamics);
2. :func:`pade` -- continuous time, each delay replaced by a diagonal Padé
   approximant of chosen order;
3. :meth:`DelaySystem.frequency_response` -- exact ``e^{-j w tau}``.

Everything here is plain linear algebra on arrays; nothing knows about presses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.linalg import splu

#: A delay within this many samples of an integer is treated as that integer.
INTEGER_SAMPLE_TOL = 1e-9

#: Largest Padé order accepted (the realisation loses accuracy beyond it).
MAX_PADE_ORDER = 16

#: Frequencies solved in one batch by :meth:`DelaySystem.frequency_response`.
_FREQ_CHUNK = 256

ChannelKind = Literal["point", "window"]


@dataclass(frozen=True, eq=False)
class DelayChannel:
    """One scalar delay channel feeding an output.

    Attributes
    ----------
    name : str
        Channel group: channels with the same ``name`` and ``output`` share
        one delay ``tau`` (and, when realised, one register or one Padé block).
    kind : {"point", "window"}
        ``point``: ``s(t - tau)``; ``window``: ``integral_{t - tau}^t s``.
    tau : float
        Delay [s], >= 0.
    output : int
        Index of the output the channel adds into (with gain 1).
    c : numpy.ndarray
        Row over the core states, shape (n_z,).
    d : numpy.ndarray
        Row over the inputs, shape (n_w,).
    """

    name: str
    kind: ChannelKind
    tau: float
    output: int
    c: np.ndarray
    d: np.ndarray

    def __post_init__(self) -> None:
        if self.kind not in ("point", "window"):
            raise ValueError(f"delay channel {self.name}: kind must be 'point' or 'window', "
                             f"got {self.kind!r}")
        if not (math.isfinite(self.tau) and self.tau >= 0):
            raise ValueError(f"delay channel {self.name}: tau must be a finite delay >= 0 s, "
                             f"got {self.tau!r}")


@dataclass(frozen=True, eq=False)
class Realization:
    """A realised (delay-free) state-space model; matrices are sparse.

    Attributes
    ----------
    A, B, C, D : scipy.sparse.csr_array
    dt : float
        Sample period [s]; 0 for continuous time.
    states : tuple[str, ...]
        State names: the core's, then the delay states.
    """

    A: sp.csr_array
    B: sp.csr_array
    C: sp.csr_array
    D: sp.csr_array
    dt: float
    states: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class DelaySystem:
    """LTI core with delay channels on its outputs (see the module docstring).

    Attributes
    ----------
    A, B, C, D : numpy.ndarray
        Core matrices (n_z x n_z, n_z x n_w, n_y x n_z, n_y x n_w).
    channels : tuple[DelayChannel, ...]
    states, inputs, outputs : tuple[str, ...]
        Signal names.
    ramps : tuple[tuple[int, int], ...]
        Pairs ``(level, rate)`` of input indices where input ``rate`` is the
        time derivative of input ``level`` (a line-speed reference and its
        feed-forward rate).  Only the sampled realisation uses it: over
        sample n the level input moves as the ramp ``w_level[n] + w_rate[n]
        (t - (n + 1/2) T)`` instead of being held, ``w_level[n]`` being its
        mid-sample value (its mean over the sample, where the simulator too
        samples its inputs).  Consistent samples of a ramp and its slope then
        give the ramp's response; with both held, the ramp becomes a
        staircase whose steps excite every loop faster than the sample
        period.  Continuous realisations and frequency responses treat the
        two inputs as independent.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    channels: tuple[DelayChannel, ...]
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    ramps: tuple[tuple[int, int], ...] = ()
    _groups: dict = field(default=None, init=False, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n, m, p = self.A.shape[0], self.B.shape[1], self.C.shape[0]
        shapes = {"A": (n, n), "B": (n, m), "C": (p, n), "D": (p, m)}
        for key, shape in shapes.items():
            if getattr(self, key).shape != shape:
                raise ValueError(f"DelaySystem: {key} has shape {getattr(self, key).shape}, "
                                 f"expected {shape}")
        if (len(self.states), len(self.inputs), len(self.outputs)) != (n, m, p):
            raise ValueError("DelaySystem: names do not match the matrix sizes")
        ramps = tuple((int(a), int(b)) for a, b in self.ramps)
        for level, rate in ramps:
            if not (0 <= level < m and 0 <= rate < m) or level == rate:
                raise ValueError(f"DelaySystem: ramp ({level}, {rate}) must name two "
                                 f"different inputs of 0..{m - 1}")
        if len({lv for lv, _ in ramps}) != len(ramps):
            raise ValueError("DelaySystem: an input can be the level of one ramp only")
        if {lv for lv, _ in ramps} & {rt for _, rt in ramps}:
            raise ValueError("DelaySystem: a ramp's rate input cannot be a level input too")
        object.__setattr__(self, "ramps", ramps)
        groups: dict[tuple[str, int], list[DelayChannel]] = {}
        for ch in self.channels:
            if ch.c.shape != (n,) or ch.d.shape != (m,):
                raise ValueError(f"delay channel {ch.name}: c, d must have shapes ({n},), ({m},)")
            if not 0 <= ch.output < p:
                raise ValueError(f"delay channel {ch.name}: output {ch.output} out of range")
            key = (ch.name, ch.output)
            if key in groups and groups[key][0].tau != ch.tau:
                raise ValueError(f"delay channel {ch.name}: channels of one group must share tau")
            groups.setdefault(key, []).append(ch)
        object.__setattr__(self, "_groups", groups)

    # ------------------------------------------------------------------
    def groups(self) -> list[tuple[str, int, float, np.ndarray, np.ndarray, np.ndarray,
                                   np.ndarray]]:
        """Channels summed per (name, output): ``(name, output, tau, c_point,
        d_point, c_window, d_window)``."""
        n, m = self.A.shape[0], self.B.shape[1]
        out = []
        for (name, output), chans in self._groups.items():
            cp, dp, cw, dw = np.zeros(n), np.zeros(m), np.zeros(n), np.zeros(m)
            for ch in chans:
                if ch.kind == "point":
                    cp, dp = cp + ch.c, dp + ch.d
                else:
                    cw, dw = cw + ch.c, dw + ch.d
            out.append((name, output, chans[0].tau, cp, dp, cw, dw))
        return out

    def frequency_response(self, omega: np.ndarray) -> np.ndarray:
        """Exact frequency response with ``e^{-j w tau}`` delays.

        Parameters
        ----------
        omega : array_like
            Angular frequencies [rad/s], >= 0.

        Returns
        -------
        numpy.ndarray
            Complex array of shape (n_outputs, n_inputs, len(omega)).
        """
        w = np.atleast_1d(np.asarray(omega, dtype=float))
        if len(w) > _FREQ_CHUNK:  # bounded memory for long grids
            return np.concatenate([self.frequency_response(w[i:i + _FREQ_CHUNK])
                                   for i in range(0, len(w), _FREQ_CHUNK)], axis=2)
        n = self.A.shape[0]
        s = 1j * w
        # (s I - A)^{-1} B for a block of frequencies at once
        M = s[:, None, None] * np.eye(n)[None] - self.A[None]
        X = np.linalg.solve(M, np.broadcast_to(self.B, (len(w),) + self.B.shape))
        H = np.einsum("ij,fjk->ikf", self.C, X) + self.D[:, :, None]
        for _, output, tau, cp, dp, cw, dw in self.groups():
            point = np.exp(-s * tau)
            # (1 - e^{-s tau}) / s, with its limit tau at s = 0
            with np.errstate(invalid="ignore", divide="ignore"):
                window = np.where(w * tau > 1e-8, -np.expm1(-s * tau) / np.where(w > 0, s, 1),
                                  tau * (1 - s * tau / 2))
            sig_p = np.einsum("j,fjk->kf", cp, X) + dp[:, None]
            sig_w = np.einsum("j,fjk->kf", cw, X) + dw[:, None]
            H[output] += point * sig_p + window * sig_w
        return H


# --------------------------------------------------------------------------
# Discrete time: zero-order hold, shift registers, modified z-transform
# --------------------------------------------------------------------------
def _ramp_matrix(m: int, ramps: tuple[tuple[int, int], ...]) -> np.ndarray:
    """R with ``w(t) = (I + R t) w[n]`` over a sample: R[level, rate] = 1."""
    R = np.zeros((m, m))
    for level, rate in ramps:
        R[level, rate] = 1.0
    return R


def _zoh_blocks(A: np.ndarray, B: np.ndarray, t: float,
                ramps: tuple[tuple[int, int], ...] = ()
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Phi(t), Gamma(t) and their integrals over [0, t] (block exponential).

    For dz/dt = A z + B w with w held, and Z = integral of z,
    ``expm(t [[A, B, 0], [0, 0, 0], [I, 0, 0]])`` maps (z0, w, 0) to
    ``(Phi z0 + Gamma w, w, Phi1 z0 + Gamma1 w)`` (Van Loan).  With
    ``ramps`` (see :class:`DelaySystem`) a level input moves as ``w_level +
    w_rate s`` over the sample: extra states ``r_i = s w_rate_i`` (``r_i' =
    w_rate_i``) drive ``B[:, level_i]``, and Gamma, Gamma1 include the ramp.
    """
    n, m = B.shape
    nr = len(ramps)
    M = np.zeros((2 * n + m + nr, 2 * n + m + nr))
    M[:n, :n] = A
    M[:n, n:n + m] = B
    for i, (level, rate) in enumerate(ramps):
        M[:n, n + m + i] = B[:, level]
        M[n + m + i, n + rate] = 1.0
    M[n + m + nr:, :n] = np.eye(n)
    E = sla.expm(M * t)
    z1 = n + m + nr
    return E[:n, :n], E[:n, n:n + m], E[z1:, :n], E[z1:, n:n + m]


def delay_samples(tau: float, ts: float) -> tuple[int, float]:
    """Split ``tau / ts`` into whole samples ``d`` and a fraction ``f`` in [0, 1)."""
    q = tau / ts
    r = round(q)
    if abs(q - r) <= INTEGER_SAMPLE_TOL * max(1.0, q):
        return int(r), 0.0
    d = math.floor(q)
    return d, q - d


class _Builder:
    """Sparse assembly of core + registers."""

    def __init__(self, n: int, m: int, p: int, names: tuple[str, ...]):
        self.n, self.m, self.p = n, m, p
        self.names = list(names)
        self.a: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (rows, cols, vals)
        self.b: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.c: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def new_states(self, count: int, label: str) -> int:
        first = len(self.names)
        self.names += [f"{label}[{i + 1}]" for i in range(count)]
        return first

    @staticmethod
    def _dense(block: np.ndarray, r0: int, c0: int):
        rows, cols = np.nonzero(block)
        return rows + r0, cols + c0, block[rows, cols]

    def add_a(self, block: np.ndarray, r0: int, c0: int) -> None:
        self.a.append(self._dense(np.atleast_2d(block), r0, c0))

    def add_b(self, block: np.ndarray, r0: int) -> None:
        self.b.append(self._dense(np.atleast_2d(block), r0, 0))

    def add_c(self, block: np.ndarray, r0: int, c0: int) -> None:
        self.c.append(self._dense(np.atleast_2d(block), r0, c0))

    def shift_register(self, depth: int, label: str, c_in: np.ndarray, d_in: np.ndarray
                       ) -> int:
        """Register r_1..r_depth: r_1[n+1] = c_in z[n] + d_in w[n], r_i[n+1] = r_{i-1}[n]."""
        first = self.new_states(depth, label)
        self.add_a(c_in[None, :], first, 0)
        self.add_b(d_in[None, :], first)
        if depth > 1:
            idx = np.arange(1, depth)
            self.a.append((first + idx, first + idx - 1, np.ones(depth - 1)))
        return first

    @staticmethod
    def _coo(parts, shape) -> sp.csr_array:
        if parts:
            rows = np.concatenate([q[0] for q in parts])
            cols = np.concatenate([q[1] for q in parts])
            vals = np.concatenate([q[2] for q in parts])
        else:
            rows = cols = np.zeros(0, dtype=int)
            vals = np.zeros(0)
        return sp.coo_array((vals, (rows, cols)), shape=shape).tocsr()

    def finish(self, D: np.ndarray, dt: float) -> Realization:
        N = len(self.names)
        A = self._coo(self.a, (N, N))
        B = self._coo(self.b, (N, self.m))
        C = self._coo(self.c, (self.p, N))
        return Realization(A, B, C, sp.csr_array(D), dt, tuple(self.names))


def discretize(sys: DelaySystem, ts: float, *, max_states: int = 20000) -> Realization:
    r"""Exact discrete-time realisation for inputs held over each sample
    (or ramped, for the ``ramps`` pairs of ``sys``).

    Derivation (zero-order hold of ``w`` on ``[n T, (n+1) T)``, ``T = ts``):

    * core: ``z[n+1] = Phi(T) z[n] + Gamma(T) w[n]`` with the block exponential
      of :func:`_zoh_blocks`;
    * a delay ``tau = (d + f) T``, ``d`` whole samples, ``0 <= f < 1``.  Point
      delay, f = 0: ``s(nT - dT) = s[n-d]``, a register of ``d`` stages fed
      with ``c z + d w``.  f > 0 (modified z-transform, alpha = 1 - f):
      ``s(nT - tau) = s((n-d-1) T + alpha T) = c Phi(alpha T) z[n-d-1] +
      (c Gamma(alpha T) + d) w[n-d-1]``, a register of ``d + 1`` stages fed
      with that combination -- exact, no interpolation;
    * window (eq 1's integral over ``[t - tau, t]``):
      ``sum_{i=1..d} G(T)[n-i] + (G(T) - G(alpha T))[n-d-1]`` with the
      per-sample integral ``G(t)[m] = c Phi1(t) z[m] + (c Gamma1(t) + d t) w[m]``
      (``Phi1``, ``Gamma1``: integrals of Phi, Gamma).  The full samples are an
      FIR sum over a register of ``d`` stages; the partial sample is added to
      the input of the point register of the same group (both sit at depth
      ``d + 1``), so a group costs ``2 d + 1`` states;
    * ramps (``sys.ramps``): a level input moves as ``w_level[n] + w_rate[n]
      (t - (n + 1/2) T)`` over the sample.  Written as ``w(nT + t) = (I + R t)
      w0`` with ``w0 = (I - R T/2) w[n]`` (``R[level, rate] = 1``): Gamma,
      Gamma1 come from the block exponential with the ramp (see
      :func:`_zoh_blocks`), the direct terms ``d w`` above become ``d (I + R
      alpha T) w0`` and ``d (t I + R t^2 / 2) w0``, and finally ``B``, ``D``
      of the realisation are multiplied by ``I - R T/2``.

    Parameters
    ----------
    sys : DelaySystem
    ts : float
        Sample period [s].
    max_states : int
        Refuse realisations larger than this (they would not fit a design).

    Returns
    -------
    Realization
    """
    if not (math.isfinite(ts) and ts > 0):
        raise ValueError(f"sample period ts = {ts!r} s: expected a positive number of seconds")
    groups = sys.groups()
    total = sys.A.shape[0]
    for _, _, tau, cp, dp, cw, dw in groups:
        d, f = delay_samples(tau, ts)
        has_w = bool(np.any(cw) or np.any(dw))
        has_p = bool(np.any(cp) or np.any(dp))
        total += d if has_w else 0
        if f > 0:
            total += d + 1 if (has_p or has_w) else 0
        else:
            total += d if has_p else 0
    if total > max_states:
        raise ValueError(
            f"sample period ts = {ts:g} s needs {total} states for delays up to "
            f"{max(g[2] for g in groups):.3g} s (limit {max_states}); choose a longer sample "
            "period (or sample once per print repeat)")
    n, m, p = sys.A.shape[0], sys.B.shape[1], sys.C.shape[0]
    cache: dict[float, tuple[np.ndarray, ...]] = {}

    def blocks(alpha: float) -> tuple[np.ndarray, ...]:
        key = round(alpha, 15)
        if key not in cache:
            cache[key] = _zoh_blocks(sys.A, sys.B, alpha * ts, sys.ramps)
        return cache[key]

    # a direct term d w over a sample: held inputs plus the ramps, in w0
    R = _ramp_matrix(m, sys.ramps)

    def held(t: float) -> np.ndarray:  # w(nT + t) = held(t) w0
        return np.eye(m) + R * t

    def held_integral(t: float) -> np.ndarray:  # integral_0^t w(nT + s) ds = (...) w0
        return np.eye(m) * t + R * (t * t / 2)

    Phi, Gam, Phi1, Gam1 = blocks(1.0)
    bld = _Builder(n, m, p, sys.states)
    bld.add_a(Phi, 0, 0)
    bld.add_b(Gam, 0)
    bld.add_c(sys.C, 0, 0)
    D = sys.D.copy()
    for name, out, tau, cp, dp, cw, dw in groups:
        d, f = delay_samples(tau, ts)
        label = f"{sys.outputs[out]}.{name}"
        has_w = bool(np.any(cw) or np.any(dw))
        has_p = bool(np.any(cp) or np.any(dp))
        # full-sample window integrals G(T)[n-i], i = 1..d (FIR over a register)
        if has_w and d > 0:
            g_c = cw @ Phi1
            g_d = cw @ Gam1 + dw @ held_integral(ts)
            first = bld.shift_register(d, f"{label}.fir", g_c, g_d)
            bld.add_c(np.ones((1, d)), out, first)
        if f == 0.0:
            if has_p:
                if d == 0:
                    bld.add_c(cp[None, :], out, 0)
                    D[out] += dp
                else:
                    first = bld.shift_register(d, f"{label}.delay", cp, dp)
                    bld.add_c(np.ones((1, 1)), out, first + d - 1)
        elif has_p or has_w:
            alpha = 1.0 - f
            Pa, Ga, P1a, G1a = blocks(alpha)
            tail_c = cp @ Pa + cw @ (Phi1 - P1a)
            tail_d = (cp @ Ga + dp @ held(alpha * ts) + cw @ (Gam1 - G1a)
                      + dw @ (held_integral(ts) - held_integral(alpha * ts)))
            first = bld.shift_register(d + 1, f"{label}.delay", tail_c, tail_d)
            bld.add_c(np.ones((1, 1)), out, first + d)
    real = bld.finish(D, ts)
    if sys.ramps:
        # everything above is for w(nT + t) = (I + R t) w0; the level input
        # is the ramp's mid-sample value, w0 = (I - R T/2) w[n] (R R = 0)
        S = sp.csr_array(np.eye(m) - R * (ts / 2))
        real = Realization(sp.csr_array(real.A), sp.csr_array(real.B @ S),
                           sp.csr_array(real.C), sp.csr_array(real.D @ S), ts, real.states)
    return real


def knot_system(A, B, C, D, level: Sequence[int], rate: Sequence[int], ts: float):
    """A sampled system whose ``level`` inputs ramp at their ``rate`` partners
    (:class:`DelaySystem` ``ramps``: mid-sample value and rate), driven
    instead by the *knots* the ramps join.

    Input v[n] is the value a ramp reaches at the end of sample n; it starts
    at the previous knot s = v[n-1], a new state: level = (s + v) / 2, rate =
    (v - s) / ts.  The other inputs are dropped.  Returns (A, B, C, D) with
    the states [x, s]."""
    level, rate = list(level), list(rate)
    n, m = A.shape[0], len(level)
    Bl, Br, Dl, Dr = B[:, level], B[:, rate], D[:, level], D[:, rate]
    Ak = np.zeros((n + m, n + m))
    Ak[:n, :n] = A
    Ak[:n, n:] = 0.5 * Bl - Br / ts
    Bk = np.vstack([0.5 * Bl + Br / ts, np.eye(m)])
    Ck = np.hstack([C, 0.5 * Dl - Dr / ts])
    return Ak, Bk, Ck, 0.5 * Dl + Dr / ts


# --------------------------------------------------------------------------
# Continuous time: Padé
# --------------------------------------------------------------------------
def pade_coefficients(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal Padé approximant of ``e^{-x}``: ``p(x) / q(x)``.

    Returns the coefficients of p and q in *ascending* powers of x:
    ``q_k = (2N - k)! N! / ((2N)! k! (N - k)!)``, ``p_k = (-1)^k q_k``.
    """
    N = int(order)
    q = np.array([math.factorial(2 * N - k) * math.factorial(N)
                  / (math.factorial(2 * N) * math.factorial(k) * math.factorial(N - k))
                  for k in range(N + 1)])
    p = q * (-1.0) ** np.arange(N + 1)
    return p, q


def _observable_form(nums: list[np.ndarray], den: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observable canonical form of ``y = sum_i nums[i](x) u_i / den(x)``.

    Coefficients in ascending powers; ``deg nums[i] <= deg den``.
    """
    N = len(den) - 1
    a = den / den[N]  # monic
    A = np.zeros((N, N))
    A[:, 0] = -a[N - 1::-1]
    A[:-1, 1:] = np.eye(N - 1)
    B = np.zeros((N, len(nums)))
    D = np.zeros((1, len(nums)))
    for i, num in enumerate(nums):
        b = np.zeros(N + 1)
        b[:len(num)] = num / den[N]
        D[0, i] = b[N]
        r = b[:N] - b[N] * a[:N]  # remainder, degree < N
        B[:, i] = r[::-1]
    C = np.zeros((1, N))
    C[0, 0] = 1.0
    # balance for conditioning (diagonal similarity only)
    _, (scale, _) = sla.matrix_balance(A, permute=False, separate=True)
    A = A * (1 / scale)[:, None] * scale[None, :]
    B = B / scale[:, None]
    C = C * scale[None, :]
    return A, B, C, D


def pade(sys: DelaySystem, order: int) -> Realization:
    """Continuous-time realisation with every delay by a Padé approximant.

    A group (point signal ``s_p``, window integrand ``s_w``, delay ``tau``) is
    one block of ``order`` states sharing the denominator: with
    ``x = s tau`` and ``e^{-x} ~ p(x)/q(x)``,

        y = p(x)/q(x) s_p + tau (q(x) - p(x)) / (x q(x)) s_w,

    the second term being ``(1 - e^{-s tau})/s``; ``q - p`` has only odd
    powers, so the division by ``x`` is exact.  The block is realised in
    ``x`` and time-scaled by ``1/tau`` (well conditioned for any delay).

    Parameters
    ----------
    sys : DelaySystem
    order : int
        Padé order, 1..MAX_PADE_ORDER.
    """
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not (
            1 <= order <= MAX_PADE_ORDER):
        raise ValueError(f"Padé order {order!r}: expected an integer 1..{MAX_PADE_ORDER}")
    N = int(order)
    pc, qc = pade_coefficients(N)
    wnum = (qc - pc)[1:]  # (q - p) / x, ascending
    n, m, p = sys.A.shape[0], sys.B.shape[1], sys.C.shape[0]
    bld = _Builder(n, m, p, sys.states)
    bld.add_a(sys.A, 0, 0)
    bld.add_b(sys.B, 0)
    bld.add_c(sys.C, 0, 0)
    D = sys.D.copy()
    for name, out, tau, cp, dp, cw, dw in sys.groups():
        if tau == 0.0:
            bld.add_c(cp[None, :], out, 0)
            D[out] += dp
            continue  # a window of zero length adds nothing
        Ab, Bb, Cb, Db = _observable_form([pc, tau * wnum], qc)
        Ab, Bb = Ab / tau, Bb / tau
        first = bld.new_states(N, f"{sys.outputs[out]}.{name}.pade")
        sig_c = np.vstack([cp, cw])  # block inputs (s_p, s_w) = sig_c z + sig_d w
        sig_d = np.vstack([dp, dw])
        bld.add_a(Ab, first, first)
        bld.add_a(Bb @ sig_c, first, 0)
        bld.add_b(Bb @ sig_d, first)
        bld.add_c(Cb, out, first)
        bld.add_c(Db @ sig_c, out, 0)
        D[out] += (Db @ sig_d).ravel()
    return bld.finish(D, 0.0)


# --------------------------------------------------------------------------
# Helpers on realisations
# --------------------------------------------------------------------------
def realization_frequency_response(real: Realization, omega: np.ndarray) -> np.ndarray:
    """Frequency response of a realisation, shape (n_y, n_u, len(omega)).

    Continuous: ``C (j w I - A)^{-1} B + D``; discrete: at ``z = e^{j w dt}``.
    Uses a sparse LU per frequency, so large delay registers are cheap.
    """
    w = np.atleast_1d(np.asarray(omega, dtype=float))
    N = real.A.shape[0]
    A = sp.csc_array(real.A, dtype=complex)
    Bd = real.B.toarray().astype(complex)
    Cs = real.C.tocsr()
    Dd = real.D.toarray()
    I = sp.identity(N, dtype=complex, format="csc")
    H = np.empty((real.C.shape[0], real.B.shape[1], len(w)), dtype=complex)
    for i, wi in enumerate(w):
        z = np.exp(1j * wi * real.dt) if real.dt > 0 else 1j * wi
        X = splu(sp.csc_array(z * I - A)).solve(Bd) if N else np.zeros((0, Bd.shape[1]))
        H[:, :, i] = Cs @ X + Dd
    return H


def prune(A: sp.csr_array, B: sp.csr_array, C: sp.csr_array) -> np.ndarray:
    """States both structurally reachable from the inputs and structurally
    observable from the outputs (others do not change the transfer function).

    Returns a boolean mask over the states.
    """
    N = A.shape[0]
    G = sp.csr_array(A != 0)  # edge j -> i when A[i, j] != 0

    def closure(seed: np.ndarray, adj: sp.csr_array) -> np.ndarray:
        mask = seed.copy()
        frontier = seed.copy()
        while frontier.any():
            nxt = (adj @ frontier.astype(float)) > 0
            frontier = nxt & ~mask
            mask |= nxt
        return mask

    reach = closure(np.asarray((abs(B).sum(axis=1)) > 0).ravel(), G)
    obs = closure(np.asarray((abs(C).sum(axis=0)) > 0).ravel(), sp.csr_array(G.T))
    return reach & obs if N else np.zeros(0, dtype=bool)
