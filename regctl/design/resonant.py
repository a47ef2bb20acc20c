"""Per-unit PI with resonant (internal-model) terms at the doctor-blade lines.

The open-loop register error of a press running steadily is a trim offset
plus a sinusoid at the doctor blades' crank frequency (press2 at 1 m/s:
30.9 um at 0.0315 Hz, harmonics <= 0.5 um).  A PI cannot reject that line
without losing its robustness (its crossover sits below the line, where
|S| > 1).  An internal model of the line can: a resonator, a pair of poles
on the unit circle at the line's frequency, makes S = 0 there whatever the
PI does, and its gain and phase lead set how wide the notch is and what it
costs in margins elsewhere.

The resonator (per harmonic h of the crank frequency) has a complex state X
[m s] updated at each register mark of its colour,

    X <- e^{j theta} X + T e,    theta = 2 pi f_h(v) T,

T [s] the time since that colour's previous mark (longer when a mark is
missing, so the state still turns by the crank's angle), f_h(v) [Hz] the
line's frequency computed at every call from the measured line speed and
the blade gearing (``f_h = h n_pr v / (2 pi r n_dr)``), so it tracks ramps.
Its output is Re(g X), g = k_r e^{j phi} [1/s].  At a fixed period T = Ts
this is

    R(z) = Ts (Re g - z^-1 Re(g e^{-j theta})) / (1 - 2 cos(theta) z^-1 + z^-2),

the impulse-invariant resonator with phase compensation (Yepes et al.,
IEEE Trans. Power Electron. 25(7), 2010).  With the PI C_PI(z) = k_p +
k_i Ts z / (z - 1) the command is u = -(C_PI + sum_h R_h) e, run in velocity
form (:class:`ScheduledResonantPI`).

Design, at each grid speed and colour (:func:`design_resonant_unit`): the
candidates are the PI the ``pid`` strategy would load (same tuner, same
targets) with no resonator, and a grid of PIs (k_p, k_i scaled down from the
PID's) each with resonators over a grid of gains k_r and phases phi around
phi_0 = -arg(P S_PI) at the line (the phase that moves the resonator's poles
straight into the unit circle).  Every candidate's margins are computed on
the exact per-repeat loop (the delays are whole samples) with
:func:`regctl.robustness.loop_margins`, and its closed-loop eigenvalues
checked; among those that meet the targets the design takes the one with the
least predicted register error variance

    J = sum_lines |D|^2 / 2 * mean_delta |S_delta(w_line)|^2
        + sigma_n^2 (1/pi) int_0^pi |T(e^{j w Ts})|^2 d(w Ts),

D the line's open-loop phasor of register error (the linearised blade torque
through the plant, :class:`regctl.linearize.BladeDisturbance`), S_delta the
sensitivity with the resonator's frequency off by a factor 1 + delta, delta
over +-``frequency_error`` (a line-speed estimate that far off: a notch too
narrow to survive it scores badly), sigma_n the marks' noise.  The PID's own
PI with no resonator is a candidate, so the design is never predicted worse
than the plain PI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..controller import Observation
from ..robustness import loop_margins
from .pid import PIDGains
from .pidsmith import discrete_grid, siso_response
from .runtime import Limiter, interpolate_schedule
from .spec import DesignSpec

#: Grid of the resonator's notch half-width a / 2 = k_r |P S_PI| / 2 at the
#: line, as fractions of the line's frequency (k_r = a / |P S_PI|)
NOTCH_WIDTHS = np.geomspace(0.004, 1.5, 26)
#: Phase offsets from phi_0 searched [deg]
PHASE_OFFSETS = np.arange(-60.0, 60.1, 15.0)
#: Scalings of the PID's k_p and k_i searched for the PI under the resonator
KP_SCALES = (1.0, 0.75, 0.5)
KI_SCALES = (1.0, 0.6, 0.35, 0.2)
#: Relative frequency errors averaged over in the objective (times
#: ``frequency_error``)
DELTA_STEPS = np.linspace(-1.0, 1.0, 5)
#: Most numbers of state and gains per loop a PLC is asked to hold
PLC_NUMBERS_MAX = 10


@dataclass(frozen=True)
class Line:
    """A periodic disturbance line of one colour's register error.

    Attributes
    ----------
    harmonic : int
        Harmonic of the crank frequency (1: the fundamental).
    hz_per_mps : float
        Its frequency per unit line speed [Hz per m/s].
    w : float
        Its frequency at the design speed [rad/s].
    amplitude : float
        Open-loop amplitude of the register error it causes [m] (peak).
    resonate : bool
        Whether the design puts a resonator on it.
    """

    harmonic: int
    hz_per_mps: float
    w: float
    amplitude: float
    resonate: bool


@dataclass(frozen=True)
class ResonantTerm:
    """One resonator: frequency (per m/s of line speed), gain and phase."""

    harmonic: int
    hz_per_mps: float  #: Hz per m/s
    gain: float  #: k_r = |g| [1/s]
    phase: float  #: phi [rad]

    def response(self, w: np.ndarray, ts: float, speed: float) -> np.ndarray:
        """R at z = e^{j w ts} with the resonator at ``speed`` [m/s]."""
        theta = 2 * math.pi * self.hz_per_mps * speed * ts
        return resonator_response(self.gain * np.exp(1j * self.phase), theta, ts, w)


def resonator_parts(g: complex | np.ndarray, theta: float, ts: float, w: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Numerator ts (Re g - z^-1 Re(g e^{-j theta})) and denominator
    1 - 2 cos theta z^-1 + z^-2 of the resonator at z = e^{j w ts}; ``g`` may
    be an array (broadcast against ``w``).  The denominator is zero at the
    resonator's own frequency."""
    zi = np.exp(-1j * np.asarray(w, dtype=float) * ts)
    g = np.asarray(g, dtype=complex)[..., None] if np.ndim(g) else complex(g)
    num = ts * (np.real(g) - zi * np.real(g * np.exp(-1j * theta)))
    return num, 1.0 - 2.0 * math.cos(theta) * zi + zi * zi


def resonator_response(g: complex | np.ndarray, theta: float, ts: float, w: np.ndarray
                       ) -> np.ndarray:
    """R(z) = ts (Re g - z^-1 Re(g e^{-j theta})) / (1 - 2 cos theta z^-1 + z^-2)
    at z = e^{j w ts} (:func:`resonator_parts`); not at the resonance itself."""
    num, den = resonator_parts(g, theta, ts, w)
    return num / den


def sensitivity(c0: np.ndarray, p: np.ndarray, parts: list[tuple[np.ndarray, np.ndarray]]
                ) -> np.ndarray:
    """S = 1 / (1 + (C0 + sum_i n_i / d_i) P), written without dividing by the
    resonators' denominators d_i, so that it is 0 (not NaN) where one of them
    resonates."""
    prod = np.ones(np.broadcast_shapes(np.shape(c0), *(np.shape(d) for _, d in parts)), complex)
    for _, d in parts:
        prod = prod * d
    acc = prod * (1.0 + c0 * p)
    for i, (n, _) in enumerate(parts):
        others = np.ones_like(prod)
        for j, (_, d) in enumerate(parts):
            if j != i:
                others = others * d
        acc = acc + n * others * p
    return prod / acc


def controller_ss(pi: PIDGains, terms: list[ResonantTerm], ts: float, speed: float):
    """State space (Ac, Bc, Cc, Dc) of C_PI + sum R at period ``ts``:
    c = Cc xc + Dc e, xc+ = Ac xc + Bc e (the command is u = -c)."""
    n = 1 + 2 * len(terms)
    Ac, Bc, Cc = np.zeros((n, n)), np.zeros(n), np.zeros(n)
    Ac[0, 0], Bc[0], Cc[0] = 1.0, 1.0, pi.ki * ts
    Dc = pi.kp + pi.ki * ts
    for i, t in enumerate(terms):
        theta = 2 * math.pi * t.hz_per_mps * speed * ts
        g = t.gain * np.exp(1j * t.phase)
        c, s = math.cos(theta), math.sin(theta)
        j = 1 + 2 * i
        Ac[j:j + 2, j:j + 2] = [[c, -s], [s, c]]
        Bc[j] = ts
        ge = g * np.exp(1j * theta)
        Cc[j], Cc[j + 1] = ge.real, -ge.imag
        Dc += g.real * ts
    return Ac, Bc, Cc, Dc


def closed_loop_radius(ss, pi: PIDGains, terms: list[ResonantTerm], speed: float) -> float:
    """Spectral radius of the sampled closed loop (plant ``ss``, u = -C e)."""
    A, B, C = (np.asarray(M) for M in (ss.A, ss.B, ss.C))
    Ac, Bc, Cc, Dc = controller_ss(pi, terms, ss.dt, speed)
    n, m = A.shape[0], Ac.shape[0]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A - Dc * np.outer(B[:, 0], C[0])
    M[:n, n:] = -np.outer(B[:, 0], Cc)
    M[n:, :n] = np.outer(Bc, C[0])
    M[n:, n:] = Ac
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def coupled_radius(lp, loops: list[tuple[PIDGains, list[ResonantTerm]]], speed: float
                   ) -> float:
    """Spectral radius of the sampled closed loop of every colour's PI +
    resonators (``loops``: colours 2..N in order) on the coupled plant
    ``lp.mimo()`` (every command to every register), u_k = -C_k e_k.

    The loops are designed one at a time (:func:`closed_loop_radius`); on a
    plant whose colours are strongly coupled (an electronic line shaft with
    the phase actuator: u_k moves e_{k+1} by the opposite amount for good)
    they can be stable alone and unstable together.
    """
    sys = lp.mimo()
    A, B, C = (np.atleast_2d(np.asarray(M, float)) for M in (sys.A, sys.B, sys.C))
    parts = [controller_ss(pi, terms, lp.dt, speed) for pi, terms in loops]
    m = len(parts)
    nc = sum(p[0].shape[0] for p in parts)
    Acb, Bcb, Ccb = np.zeros((nc, nc)), np.zeros((nc, m)), np.zeros((m, nc))
    Dcb = np.zeros((m, m))
    i = 0
    for k, (Ac, Bc, Cc, Dc) in enumerate(parts):
        j = i + Ac.shape[0]
        Acb[i:j, i:j], Bcb[i:j, k], Ccb[k, i:j], Dcb[k, k] = Ac, Bc, Cc, Dc
        i = j
    n = A.shape[0]
    M = np.zeros((n + nc, n + nc))
    M[:n, :n] = A - B @ Dcb @ C
    M[:n, n:] = -B @ Ccb
    M[n:, :n] = Bcb @ C
    M[n:, n:] = Acb
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def coupled_sensitivity(lp, loops: list[tuple[PIDGains, list[ResonantTerm]]], speed: float
                        ) -> tuple[float, float]:
    """Peak over frequency of the largest singular value of S = (I + G C)^-1
    of ``loops`` (as :func:`coupled_radius`) on the coupled plant, and where
    it peaks [Hz]: the multivariable Ms of the loops together."""
    from .decentral import _response

    w = discrete_grid(lp.dt, 1500)
    _, _, _, G = _response(lp, w)
    z = np.exp(1j * w * lp.dt)
    cols = []
    for pi, terms in loops:
        Ac, Bc, Cc, Dc = controller_ss(pi, terms, lp.dt, speed)
        eye = np.eye(Ac.shape[0])
        cols.append(np.array([Cc @ np.linalg.solve(zz * eye - Ac, Bc) + Dc for zz in z]))
    Cw = np.stack(cols, axis=1)
    m = len(loops)
    S = np.linalg.inv(np.eye(m)[None] + G * Cw[:, None, :])
    sig = np.linalg.svd(S, compute_uv=False)[:, 0]
    i = int(np.argmax(sig))
    return float(sig[i]), float(w[i] / (2 * np.pi))


def blade_line_phasors(lp, plant, unit: int, harmonics: int = 2) -> list[tuple[int, float, float]]:
    """Open-loop register-error lines of colour ``unit`` from the linearised
    blade torque: (harmonic, frequency [Hz], amplitude [m]) for each distinct
    crank frequency and harmonic 1..``harmonics``, the contributions of every
    blade at that frequency summed as phasors (exact-delay response)."""
    bd = lp.blade
    if bd is None or not plant.effect("doctor_blade").enabled or bd.cos.shape[1] == 0:
        return []
    ko = lp.outputs.index(f"e_{unit}")
    out = []
    for f in sorted({round(float(x), 12) for x in bd.frequency}):
        js = [j for j in range(len(bd.frequency)) if abs(bd.frequency[j] - f) <= 1e-9 * f
              and f"tau_blade_{j + 1}" in lp.inputs]
        for h in range(1, min(harmonics, bd.cos.shape[1]) + 1):
            G = lp.frequency_response(np.array([2 * np.pi * h * f]), exact=True)[ko, :, 0]
            D = sum(G[lp.inputs.index(f"tau_blade_{j + 1}")]
                    * (bd.cos[j, h - 1] - 1j * bd.sin[j, h - 1]) for j in js)
            out.append((h, h * f, float(abs(D))))
    return out


def unit_lines(lp, plant, unit: int, harmonic_fraction: float) -> list[Line]:
    """The lines of colour ``unit`` at the linear plant's speed; a resonator
    goes on the largest fundamental and on every harmonic of its crank whose
    amplitude is at least ``harmonic_fraction`` of that fundamental's."""
    v = lp.speed
    ph = blade_line_phasors(lp, plant, unit)
    lines = [Line(h, f / v, 2 * np.pi * f, a, False) for h, f, a in ph]
    fund = [ln for ln in lines if ln.harmonic == 1]
    if not fund:
        return lines
    main = max(fund, key=lambda ln: ln.amplitude)
    crank = main.hz_per_mps
    out = []
    for ln in lines:
        same = abs(ln.hz_per_mps / ln.harmonic - crank) <= 1e-9 * crank
        res = ln is main or (same and ln.harmonic > 1
                             and ln.amplitude >= harmonic_fraction * main.amplitude)
        out.append(Line(ln.harmonic, ln.hz_per_mps, ln.w, ln.amplitude, res))
    return out


def noise_variance(plant) -> float:
    """Variance of a register mark's measurement error [m^2]: repeatability
    plus the resolution's quantisation (res^2 / 12)."""
    s = plant.sensor
    return s.mark_noise ** 2 + s.mark_resolution ** 2 / 12.0


@dataclass(frozen=True)
class UnitDesign:
    """Result of :func:`design_resonant_unit`."""

    pi: PIDGains
    terms: tuple[ResonantTerm, ...]
    margins: dict
    checks: dict
    #: rms register error [m]: design (nominal and averaged over the frequency
    #: error), plain PI, open loop; |S| at the lines
    predicted: dict
    mistuned: dict  #: label -> |S| at the lines and margins, frequency off by +-delta
    radius: float  #: closed-loop spectral radius


def _grids(ts: float, w_lines: list[float], spread: float):
    """(margin grid, uniform grid for the noise integral) [rad/s]."""
    wn = math.pi / ts
    w = list(discrete_grid(ts))
    for wl in w_lines:
        for fac in (1.0 + spread * DELTA_STEPS):
            off = np.geomspace(1e-5, 0.3, 50)
            w.extend(wl * fac * (1 + off))
            w.extend(wl * fac * (1 - off))
    w = np.unique(np.clip(np.asarray(w), wn * 1e-4, wn * (1 - 1e-9)))
    wu = np.linspace(0.0, wn, 4001)[1:]
    return w, wu


def predicted_variance(S_lines: np.ndarray, amps: np.ndarray, T_uniform: np.ndarray,
                       noise_var: float) -> np.ndarray:
    """J: lines' variance sum_l |D_l|^2 / 2 mean |S|^2 plus the marks' noise
    through T.  ``S_lines`` (..., n_lines, n_delta), ``T_uniform`` (..., n_w)
    on a uniform grid over (0, pi / Ts]."""
    lines = np.sum(0.5 * amps ** 2 * np.mean(np.abs(S_lines) ** 2, axis=-1), axis=-1)
    return lines + noise_var * np.mean(np.abs(T_uniform) ** 2, axis=-1)


def design_resonant_unit(ss, spec: DesignSpec, lines: list[Line], noise_var: float,
                         base: PIDGains, speed: float) -> UnitDesign:
    """Tune one colour's PI + resonators at one speed (see the module docstring).

    Parameters
    ----------
    ss : control.StateSpace
        The colour's per-repeat channel u_k -> e_k.
    spec : DesignSpec
        Robustness targets and the ``pid_resonant`` options.
    lines : list of Line
        The colour's blade lines at this speed (:func:`unit_lines`).
    noise_var : float
        Variance of the marks' measurement error [m^2].
    base : PIDGains
        The PI the ``pid`` strategy loads here (a candidate with no resonator).
    speed : float
        Line speed [m/s].
    """
    rob = spec.robustness
    ts = ss.dt
    spread = float(spec.options.get("frequency_error", 0.1))
    res_lines = [ln for ln in lines if ln.resonate]
    w, wu = _grids(ts, [ln.w for ln in res_lines], spread)
    P, Pu = siso_response(ss, w), siso_response(ss, wu)
    wl = np.array([ln.w for ln in lines])
    amps = np.array([ln.amplitude for ln in lines])
    Pl = siso_response(ss, wl) if len(wl) else np.zeros(0, complex)
    deltas = spread * DELTA_STEPS

    def targets_met(L: np.ndarray) -> tuple[bool, object]:
        m = loop_margins(L, w)
        ok = (m.ms <= rob.ms_max and m.phase_margin >= rob.pm_min
              and m.gain_margin >= rob.gm_min and m.delay_margin >= rob.dm_min)
        return ok, m

    def theta_of(ln: Line, d: float = 0.0) -> float:
        return 2 * math.pi * ln.hz_per_mps * speed * (1 + d) * ts

    # candidates: (J, pi, terms); the PID's PI alone first
    cands = []
    Cb_l = base.response(wl) if len(wl) else np.zeros(0, complex)
    Sb = 1.0 / (1.0 + Cb_l * Pl)
    Tb = 1.0 - 1.0 / (1.0 + base.response(wu) * Pu)
    J_base = float(predicted_variance(np.repeat(Sb[:, None], len(deltas), 1), amps, Tb,
                                      noise_var))
    cands.append((J_base, base, ()))
    if res_lines:
        # one resonator per resonated line; a joint grid over several lines'
        # (gain, phase) would be the product of grids: each line gets the
        # same relative notch width and phase offset
        kps = [base.kp * s for s in KP_SCALES]
        kis = [base.ki * s for s in KI_SCALES]
        for kp in kps:
            for ki in kis:
                pi = PIDGains(kp, ki, 0.0, ts)
                C0l = pi.response(wl)
                S0l = 1.0 / (1.0 + C0l * Pl)
                C0u = pi.response(wu)
                # phi_0 and |P S0| at each resonated line
                idx = [lines.index(ln) for ln in res_lines]
                ps0 = Pl[idx] * S0l[idx]
                phi0 = -np.angle(ps0)
                grid_a = NOTCH_WIDTHS[:, None]
                grid_p = np.deg2rad(PHASE_OFFSETS)[None, :]
                # g per (width, phase, resonated line)
                G = (2 * grid_a[..., None] * np.array([ln.w for ln in res_lines])
                     / np.abs(ps0)) * np.exp(1j * (phi0 + grid_p[..., None]))
                G = G.reshape(-1, len(res_lines))
                Tu = 1.0 - sensitivity(C0u, Pu, [resonator_parts(G[:, i], theta_of(ln), ts, wu)
                                                 for i, ln in enumerate(res_lines)])
                Sl = np.empty((len(G), len(lines), len(deltas)), complex)
                for di, d in enumerate(deltas):
                    Sl[:, :, di] = sensitivity(C0l, Pl, [
                        resonator_parts(G[:, i], theta_of(ln, d), ts, wl)
                        for i, ln in enumerate(res_lines)])
                J = predicted_variance(Sl, amps, Tu, noise_var)
                for c in range(len(G)):
                    terms = tuple(ResonantTerm(ln.harmonic, ln.hz_per_mps, float(abs(G[c, i])),
                                               float(np.angle(G[c, i])))
                                  for i, ln in enumerate(res_lines))
                    cands.append((float(J[c]), pi, terms))
    cands.sort(key=lambda c: c[0])
    chosen = None
    for J, pi, terms in cands:
        Cw = pi.response(w) + sum(t.response(w, ts, speed) for t in terms)
        ok, m = targets_met(Cw * P)
        if not ok:
            continue
        rad = closed_loop_radius(ss, pi, list(terms), speed)
        if rad < 1 - 1e-9:
            chosen = (J, pi, terms, m, rad)
            break
    if chosen is None:
        # nothing meets the targets (not even the PID's PI): report the PID's
        pi, terms = base, ()
        m = loop_margins(base.response(w) * P, w)
        chosen = (J_base, base, (), m, closed_loop_radius(ss, base, [], speed))
    J, pi, terms, m, rad = chosen
    checks = m.meets(ms_max=rob.ms_max, pm_min=rob.pm_min, gm_min=rob.gm_min,
                     dm_min=rob.dm_min)
    checks["closed_loop_stable"] = (rad < 1 - 1e-9, rad, 1.0)
    n_numbers = plc_numbers(len(terms))
    checks["plc_numbers"] = (n_numbers <= PLC_NUMBERS_MAX, float(n_numbers),
                             float(PLC_NUMBERS_MAX))
    def line_s(tm) -> np.ndarray:
        """S at the lines with resonators ``tm`` (0 where one resonates)."""
        parts = [resonator_parts(t.gain * np.exp(1j * t.phase),
                                 2 * math.pi * t.hz_per_mps * speed * ts, ts, wl) for t in tm]
        return sensitivity(pi.response(wl), Pl, parts)

    mistuned = {}
    for d in (-spread, spread):
        tm = [ResonantTerm(t.harmonic, t.hz_per_mps * (1 + d), t.gain, t.phase) for t in terms]
        Cw = pi.response(w) + sum(t.response(w, ts, speed) for t in tm)
        mm = loop_margins(Cw * P, w)
        mistuned[f"{d:+.0%}"] = {
            "line_sensitivity": [float(x) for x in np.abs(line_s(tm))],
            "ms": mm.ms, "phase_margin": mm.phase_margin, "gain_margin": mm.gain_margin,
            "delay_margin": mm.delay_margin, "disk_margin": mm.disk_margin,
            "spectral_radius": closed_loop_radius(ss, pi, tm, speed)}
    S_nom = np.abs(line_s(terms))
    parts_u = [resonator_parts(t.gain * np.exp(1j * t.phase),
                               2 * math.pi * t.hz_per_mps * speed * ts, ts, wu) for t in terms]
    T_nom = 1.0 - sensitivity(pi.response(wu), Pu, parts_u)
    J_nom = float(predicted_variance(S_nom[:, None], amps, T_nom, noise_var))
    predicted = {"rms_m": math.sqrt(J_nom), "rms_over_frequency_error_m": math.sqrt(J),
                 "plain_pi_rms_m": math.sqrt(J_base),
                 "open_loop_rms_m": math.sqrt(float(np.sum(0.5 * amps ** 2))),
                 "line_sensitivity": [float(x) for x in S_nom],
                 "plain_pi_line_sensitivity": [float(x) for x in np.abs(Sb)]}
    return UnitDesign(pi, tuple(terms), m.to_dict(), checks, predicted, mistuned, rad)


def plc_numbers(n_terms: int) -> int:
    """Numbers of state and gains one loop holds at a grid speed: gains k_p,
    k_i; state e_1 (previous error), the command target (holding the
    integral), the time of the last mark; per resonator its gain, phase,
    frequency per m/s and two states."""
    return 5 + 5 * n_terms


# --------------------------------------------------------------------------
# Run time
# --------------------------------------------------------------------------
class ScheduledResonantPI:
    """Per-unit PI + resonators in velocity form, one update per register mark.

    At a mark of colour k with error e, T the time since its previous mark:

        X_h <- e^{j theta_h} X_h + T e,   theta_h = 2 pi f_h(v) T,
        u   += -[k_p (e - e_1) + k_i T e + sum_h Re(g_h (X_h - X_h,before))],

    f_h(v) = ``hz_per_mps`` * v from the measured line speed at this call, the
    gains (k_p, k_i, g_h = k_r e^{j phi}) interpolated linearly between the
    grid speeds.  As in :class:`~regctl.design.runtime.ScheduledPID` the
    integral lives in the command target, clamped at the stroke
    (anti-windup: when the clamp acts, the resonators only turn, they do not
    integrate), gain changes between speeds change the next increment only
    (bumpless), and a missing mark is simply not there: the next one comes
    with a longer T (the resonators turn by the crank's angle over it).

    Parameters
    ----------
    speeds : array (n_speeds,)
        Grid speeds [m/s].
    kp, ki : array (n_speeds, N - 1)
        PI gains per speed and colour (signs included).
    kr, phase : array (n_speeds, N - 1, H)
        Resonator gains [1/s] and phases [rad].
    hz_per_mps : array (N - 1, H)
        Resonator frequencies per unit line speed [Hz per m/s] (0: unused).
    stroke, rate : array (N - 1,)
        Compensator limits [m], [m/s].
    """

    def __init__(self, speeds, kp, ki, kr, phase, hz_per_mps, stroke, rate,
                 sample_time: float = 0.05):
        self.speeds = np.asarray(speeds, dtype=float)
        self.kp, self.ki = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (kp, ki))
        self.kr = np.asarray(kr, dtype=float).reshape(len(self.speeds), self.kp.shape[1], -1)
        self.phase = np.asarray(phase, dtype=float).reshape(self.kr.shape)
        self.hz = np.asarray(hz_per_mps, dtype=float).reshape(self.kr.shape[1:])
        self.limit = Limiter(stroke, rate)
        self.sample_time = sample_time
        self.n = self.kp.shape[1] + 1

    def reset(self, n_units: int, speed: float) -> None:
        if n_units != self.n:
            raise ValueError(f"controller designed for {self.n} units, press has {n_units}")
        m = n_units - 1
        self.u = np.zeros(m)
        self.target = np.zeros(m)
        self.e1 = np.full(m, np.nan)
        self.t_last = np.full(m, np.nan)
        self.X = np.zeros(self.hz.shape, dtype=complex)
        self.t_call = None

    def step(self, obs: Observation) -> np.ndarray:
        v = float(obs.line_speed) if np.isfinite(obs.line_speed) else float(self.speeds[0])
        kp = interpolate_schedule(self.speeds, self.kp, v)
        ki = interpolate_schedule(self.speeds, self.ki, v)
        kr = interpolate_schedule(self.speeds, self.kr, v)
        # the phase is interpolated as an angle (the shorter way round)
        ph = interpolate_schedule(self.speeds, np.unwrap(self.phase, axis=0), v)
        g = kr * np.exp(1j * ph)
        for unit, tm, e in zip(obs.mark_unit, obs.mark_time, obs.mark_error, strict=True):
            i = int(unit) - 2
            if not np.isfinite(e):
                continue
            if np.isnan(self.e1[i]):
                self.e1[i], self.t_last[i] = e, tm
                continue
            T = max(tm - self.t_last[i], 1e-6)
            turn = np.exp(2j * np.pi * self.hz[i] * v * T)
            x_old = self.X[i].copy()
            x_new = turn * x_old + T * e
            du = -(kp[i] * (e - self.e1[i]) + ki[i] * T * e
                   + float(np.sum(np.real(g[i] * (x_new - x_old)))))
            want = self.target[i] + du
            s = self.limit.stroke[i]
            if abs(want) > s or not np.isfinite(want):
                # anti-windup: at the stroke the resonators turn but do not integrate
                x_new = turn * x_old
                want = float(np.clip(want, -s, s)) if np.isfinite(want) else self.target[i]
            self.X[i] = x_new
            self.target[i] = want
            self.e1[i], self.t_last[i] = e, tm
        dt = self.sample_time if self.t_call is None else max(obs.t - self.t_call, 1e-9)
        self.t_call = obs.t
        self.u = self.limit(self.u, self.target, dt)
        return self.u.copy()


# --------------------------------------------------------------------------
# Strategy: design over the grid, gains file, controller, loops
# --------------------------------------------------------------------------
#: The resonator's law as written in the gains file
RESONANT_FORM = ("X <- exp(j 2 pi f v T) X + T e; r = Re(k_r exp(j phase) X); "
                 "u += -[kp (e - e_1) + ki T e + (r - r_before)]")


def _pid_spec(spec: DesignSpec) -> DesignSpec:
    """The spec the ``pid`` strategy's PI (the no-resonator candidate) is tuned to."""
    import dataclasses

    return dataclasses.replace(spec, options={
        "derivative": False,
        "blade_sensitivity_max": float(spec.options.get("blade_sensitivity_max", 0.0))})


def design_pid_resonant(spec: DesignSpec, plant, lps) -> dict:
    """Gains document body of a ``pid_resonant`` design (see the module docstring)."""
    from .pidsmith import design_pid_unit
    from .strategies import blade_lines

    frac = float(spec.options.get("harmonic_fraction", 0.1))
    nv = noise_variance(plant)
    pid_spec = _pid_spec(spec)
    schedule = []
    for v, lp in lps.items():
        loops, checks = {}, {}
        blade_hz = blade_lines(plant, v)
        designed = []
        for k in range(2, plant.n_units + 1):
            ss = lp.siso(k)
            base, _, _ = design_pid_unit(ss, pid_spec, blade_hz)
            lines = unit_lines(lp, plant, k, frac)
            ud = design_resonant_unit(ss, spec, lines, nv, base, v)
            designed.append((ud.pi, list(ud.terms)))
            loops[str(k)] = {
                "kp": ud.pi.kp, "ki": ud.pi.ki, "kd": 0.0,
                "resonant": [{"harmonic": t.harmonic, "hz_per_mps": t.hz_per_mps,
                              "frequency_hz": t.hz_per_mps * v,
                              "turn_per_repeat_rad": 2 * math.pi * t.hz_per_mps * v * lp.dt,
                              "gain": t.gain, "phase_rad": t.phase,
                              "phase_deg": math.degrees(t.phase)} for t in ud.terms],
                "plc_numbers": plc_numbers(len(ud.terms)),
                "lines": [{"harmonic": ln.harmonic, "frequency_hz": ln.hz_per_mps * v,
                           "open_loop_amplitude_m": ln.amplitude, "resonator": ln.resonate}
                          for ln in lines],
                "predicted": ud.predicted,
                "frequency_error": ud.mistuned,
                "closed_loop_spectral_radius": ud.radius,
                "margins": ud.margins,
                "pid_reference": {"kp": base.kp, "ki": base.ki},
            }
            checks[str(k)] = {n: [bool(a), float(b), float(c)]
                              for n, (a, b, c) in ud.checks.items()}
        entry = {"speed": v, "sample_time_s": lp.dt, "loops": loops, "checks": checks}
        if len(designed) > 1:  # the loops together on the coupled plant (not detuned)
            rho = coupled_radius(lp, designed, v)
            ms, f_ms = coupled_sensitivity(lp, designed, v)
            entry["margins"] = {"coupled_spectral_radius": rho, "coupled_ms": ms,
                                "coupled_ms_frequency_hz": f_ms}
            checks["coupled"] = {"coupled_spectral_radius": [bool(rho < 1 - 1e-9), rho, 1.0]}
        schedule.append(entry)
    return {
        "gain_units": {
            "kp": "m of compensator command per m of registration error",
            "ki": "m per (m s)", "gain": "k_r, m per (m s) (|g| of the resonator)",
            "phase_rad": "rad, phase lead of g", "hz_per_mps": "resonator frequency per m/s "
            "of measured line speed [Hz/(m/s)]", "sign": "u = -C e: the gains carry the sign"},
        "resonant_form": RESONANT_FORM,
        "coupling_note": "loops designed one at a time, then checked together on the "
                         "coupled plant (every command to every register): the coupled loop "
                         "must be stable (margins.coupled_spectral_radius < 1, a target); "
                         "margins.coupled_ms, the peak of the largest singular value of "
                         "S = (I + G C)^-1, is recorded, not a target (the loops are not "
                         "detuned for it; regctl design warns when it exceeds ms_max)",
        "resonant_note": "one update per register mark of each colour, T [s] the time since "
                         "that colour's previous mark (nominally sample_time_s, one print "
                         "repeat); the resonator frequency f = hz_per_mps * v is computed at "
                         "every call from the measured line speed v; kp, ki, gain and phase "
                         "are interpolated linearly between the grid speeds",
        "plc_numbers_note": "per loop at one grid speed: gains kp, ki; state e_1, command "
                            "target (holds the integral), time of the last mark; per "
                            "resonator gain, phase, hz_per_mps and its two states (Re X, "
                            "Im X); the command's rate limiter is the drive's",
        "disturbance_model": {"mark_noise_m": plant.sensor.mark_noise,
                              "mark_resolution_m": plant.sensor.mark_resolution,
                              "frequency_error": float(spec.options.get("frequency_error",
                                                                        0.1)),
                              "lines": "linearised doctor-blade torque through the plant "
                                       "(exact delays), per colour in each loop's 'lines'"},
        "schedule": schedule,
    }


def resonant_controller(doc: dict, plant) -> ScheduledResonantPI:
    """The run-time controller of a ``pid_resonant`` gains document."""
    from .engine import GainsFileError
    from .strategies import _limits

    if doc.get("resonant_form") != RESONANT_FORM:
        raise GainsFileError("gains file: a pid_resonant design without the resonator law "
                             f"this regctl runs ({RESONANT_FORM!r}); re-design it with "
                             "`regctl design`")
    sch = doc["schedule"]
    ks = [str(k) for k in range(2, plant.n_units + 1)]
    H = max(1, max(len(e["loops"][k]["resonant"]) for e in sch for k in ks))
    n_s, m = len(sch), len(ks)
    kr, ph = np.zeros((n_s, m, H)), np.zeros((n_s, m, H))
    hz = np.zeros((m, H))
    for i, k in enumerate(ks):
        for s, e in enumerate(sch):
            for h, t in enumerate(e["loops"][k]["resonant"]):
                if s > 0 and hz[i, h] and abs(hz[i, h] - float(t["hz_per_mps"])) > 1e-9 * hz[i, h]:
                    raise GainsFileError(f"gains file: colour {k}: resonator {h + 1} changes "
                                         "its frequency per m/s between grid speeds")
                hz[i, h] = float(t["hz_per_mps"])
                kr[s, i, h], ph[s, i, h] = float(t["gain"]), float(t["phase_rad"])
    kp = [[e["loops"][k]["kp"] for k in ks] for e in sch]
    ki = [[e["loops"][k]["ki"] for k in ks] for e in sch]
    stroke, rate = _limits(plant)
    return ScheduledResonantPI([e["speed"] for e in sch], kp, ki, kr, ph, hz, stroke, rate)


def _terms_of(g: dict) -> list[ResonantTerm]:
    return [ResonantTerm(int(t["harmonic"]), float(t["hz_per_mps"]), float(t["gain"]),
                         float(t["phase_rad"])) for t in g["resonant"]]


def resonant_loops(doc: dict, index: int, lp, w: np.ndarray) -> dict:
    """Loop-at-a-time transfers L_k = (C_PI + sum R) P_k of schedule entry ``index``."""
    entry = doc["schedule"][index]
    out = {}
    for key, g in entry["loops"].items():
        ss = lp.siso(int(key))
        pi = PIDGains(float(g["kp"]), float(g["ki"]), 0.0, lp.dt)
        C = pi.response(w) + sum(t.response(w, lp.dt, float(entry["speed"]))
                                 for t in _terms_of(g))
        out[int(key)] = C * siso_response(ss, w)
    return out
