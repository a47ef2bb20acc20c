"""Disturbance-aware tuning of the per-unit PI loops on the coupled press.

The MIGO tuner (:func:`regctl.design.pid.tune_pid`) maximises the integral
gain, which is right for step loads; the register error of a press running
steadily is a narrow-band line at the doctor blades' crank frequency plus
broadband noise, and per-unit loops are coupled (compensator k disturbs
register k+1).  This tuner (``[pid] objective = "variance"`` or ``"peak"``)
instead chooses, at each grid speed, the gains of every loop that minimise
the register error the coupled linear plant predicts under the press's own
disturbance model, subject to every loop's robustness targets and to the
coupled check (:mod:`regctl.design.decentral`).

The disturbance model, at the linear plant's speed (exact-delay responses
of the same linearisation every design uses):

* the blade lines: for each distinct crank frequency f and harmonic h = 1,
  2, the open-loop register phasor of every colour, D_k = sum_j
  G_{e_k, tau_j}(j h w) (a_jh - j b_jh), the blades' linearised torque
  through the plant (as :func:`regctl.design.resonant.blade_line_phasors`);
  closed loop e = S D with S = (I + G C)^-1 at the line, variance |e_k|^2 / 2;
* the infeed tension noise (``tension_noise_rms`` of the infeed tension, a
  first-order process with the built-in ``tension-noise`` scenario's corner):
  its two-sided spectrum g^2 / (w^2 + lambda^2) through the channel
  H = G_{e, T_infeed}(j w) and S, integrated up to the loop's Nyquist
  frequency, and through H alone above it (the loop cannot act there;
  aliasing is neglected: a design objective, not a bound);
* the marks' noise (:func:`regctl.design.resonant.noise_variance`), white
  at the marks, through T = S G C.

Zero gains give S = I and T = 0, the registered open loop's prediction.  The
candidates of loop k scale the MIGO gains of that loop: k_p = a k_p0, k_i =
a b k_i0 with a on :data:`SCALES` (down to 1e-3, so the smallest is within
0.1 % of the open loop) and b on :data:`KI_RATIOS`; a candidate must meet the
loop's targets on its own.  The search starts with every loop at the
smallest scale and sweeps the loops in turn (coordinate descent), taking at
each loop the candidate of least predicted objective whose coupled loop is
stable with multivariable Ms within the target; it only ever accepts an
improvement, so the delivered prediction is never above the start's, which
is the open loop's within 0.1 %.  Objectives: ``"variance"``, the sum over
colours of the predicted variance; ``"peak"``, the mean over colours of the
predicted peak sum_lines |e_k| + 3 sigma_k (the lines in phase, the noise at
3 sigma).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .decentral import _response, coupled_check
from .pid import PIDGains
from .pidsmith import discrete_grid, loop_response

#: Scale factors a of the MIGO gains searched (k_p = a k_p0, k_i = a b k_i0)
SCALES = np.geomspace(1.0, 1e-3, 28)
#: Ratios b of the integral gain searched.  The floor is a choice: the
#: stationary model (lines and noise) has no step loads, and on press8 it
#: would take b = 0.015 at most loops (predicted 6.6-7.1e-10 m^2 against
#: 7.1-7.8e-10 with this grid), nearly proportional-only, leaving a tension
#: step's or a splice's offset for minutes; at 0.1 the integral time is at
#: most 10 times MIGO's.
KI_RATIOS = (1.0, 0.5, 0.25, 0.1)
#: Points of the (log-spaced) grid over (0, pi / Ts] for the noise integrals
#: (trapezoidal weights; the coupled check's grid, every fifth point)
NOISE_POINTS = 300
#: Points of the coupled check's grid
CHECK_POINTS = 1500
OBJECTIVES = ("migo", "variance", "peak")


@dataclass(frozen=True)
class DisturbanceModel:
    """The press's disturbance at one speed, as the tuner sees it.

    Attributes
    ----------
    lines : list of (w, D)
        Line frequency [rad/s] and open-loop register phasors D (m,) [m].
    w_grid : numpy.ndarray
        Grid over (0, pi / Ts] [rad/s] for the noise integrals (trapezoidal
        weights ``weights``).
    tension : numpy.ndarray
        (n_w, m), complex: H_k(j w) x the square root of the tension noise's
        one-sided spectrum on ``w_grid`` [m (s / rad)^0.5] (zeros without
        tension noise); |S H|^2 integrated over w is the variance.
    tension_above : numpy.ndarray
        (m,) the tension noise's register variance above Nyquist [m^2].
    noise_var : float
        Variance of a mark's measurement error [m^2].
    """

    lines: list
    w_grid: np.ndarray
    tension: np.ndarray
    tension_above: np.ndarray
    noise_var: float


def disturbance_model(lp, plant, *, w_grid: np.ndarray | None = None,
                      tension_noise_rms: float = 0.01,
                      tension_corner_hz: float = 0.2) -> DisturbanceModel:
    """Build :class:`DisturbanceModel` from the linear plant ``lp`` (per
    repeat); ``w_grid`` [rad/s] for the noise integrals (default
    :data:`NOISE_POINTS` log-spaced up to Nyquist)."""
    from .resonant import noise_variance

    ts = lp.dt
    m = plant.n_units - 1
    ko = [lp.outputs.index(f"e_{k}") for k in range(2, plant.n_units + 1)]
    lines = []
    bd = lp.blade
    if bd is not None and plant.effect("doctor_blade").enabled and bd.cos.shape[1]:
        for f in sorted({round(float(x), 12) for x in bd.frequency}):
            js = [j for j in range(len(bd.frequency)) if abs(bd.frequency[j] - f) <= 1e-9 * f
                  and f"tau_blade_{j + 1}" in lp.inputs]
            for h in range(1, min(2, bd.cos.shape[1]) + 1):
                w = 2 * np.pi * h * f
                if w >= math.pi / ts:
                    continue  # above the loop's Nyquist frequency: aliased, left out
                G = lp.frequency_response(np.array([w]), exact=True)[:, :, 0]
                D = np.zeros(m, complex)
                for j in js:
                    col = lp.inputs.index(f"tau_blade_{j + 1}")
                    D += G[ko, col] * (bd.cos[j, h - 1] - 1j * bd.sin[j, h - 1])
                lines.append((w, D))
    wn = math.pi / ts
    w_grid = discrete_grid(ts, NOISE_POINTS) if w_grid is None else np.asarray(w_grid, float)
    tension = np.zeros((len(w_grid), m), complex)
    above = np.zeros(m)
    if tension_noise_rms > 0 and "T_infeed" in lp.inputs:
        lam = 2 * np.pi * tension_corner_hz
        sigma = tension_noise_rms * plant.line.infeed_tension  # N
        col = lp.inputs.index("T_infeed")

        def amplitude(w: np.ndarray) -> np.ndarray:
            # H (n_w, m) x the square root of the one-sided spectrum: variance =
            # (1/pi) int_0^inf 2 lam sigma^2 / (w^2 + lam^2) dw = sigma^2
            H = lp.frequency_response(w, exact=True)[ko, col, :].T
            return H * np.sqrt(2 * lam * sigma ** 2 / (w ** 2 + lam ** 2) / np.pi)[:, None]

        tension = amplitude(w_grid)
        hi = np.geomspace(wn, 200 * max(wn, lam), 400)
        above = np.trapezoid(np.abs(amplitude(hi)) ** 2, hi, axis=0)
    return DisturbanceModel(lines, w_grid, tension, above, noise_variance(plant))


def trapezoid_weights(w: np.ndarray) -> np.ndarray:
    """Weights q with sum(q f(w)) the trapezoidal integral of f over [w_0,
    w_-1] plus f(w_0) w_0 for [0, w_0] (where an integrating loop's |T| is 1:
    leaving it out lost 5 % of the marks' noise on a uniform 400-point grid)."""
    d = np.diff(w)
    q = 0.5 * (np.r_[d, 0.0] + np.r_[0.0, d])
    q[0] += w[0]
    return q


class Predictor:
    """Predicted register error of diagonal PI loops on the coupled plant
    under a :class:`DisturbanceModel` (the plant's responses computed once;
    ``G_grid``: the plant's response on the model's grid when the caller has
    it)."""

    def __init__(self, lp, model: DisturbanceModel, G_grid: np.ndarray | None = None):
        self.lp, self.model = lp, model
        w_lines = np.array([w for w, _ in model.lines])
        self.w_lines = w_lines
        if G_grid is None:
            _, _, _, G = _response(lp, np.r_[w_lines, model.w_grid])
            self.G_lines, self.G_grid = G[:len(w_lines)], G[len(w_lines):]
        else:
            self.G_grid = G_grid
            self.G_lines = _response(lp, w_lines)[3] if len(w_lines) else G_grid[:0]
        self.D = np.array([D for _, D in model.lines]) if model.lines else np.zeros((0, 0))
        self.q = trapezoid_weights(model.w_grid)

    def per_colour(self, gains: list[PIDGains]) -> dict[str, np.ndarray]:
        """Variance of each colour's line part and random part [m^2], and
        each colour's line amplitudes summed [m]."""
        m = len(gains)
        eye = np.eye(m)
        out_lines = np.zeros(m)
        amp = np.zeros(m)
        if len(self.w_lines):
            C = np.stack([g.response(self.w_lines) for g in gains], axis=1)
            S = np.linalg.inv(eye[None] + self.G_lines * C[:, None, :])
            e = np.einsum("wij,wj->wi", S, self.D)
            out_lines = np.sum(0.5 * np.abs(e) ** 2, axis=0)
            amp = np.sum(np.abs(e), axis=0)
        C = np.stack([g.response(self.model.w_grid) for g in gains], axis=1)
        S = np.linalg.inv(eye[None] + self.G_grid * C[:, None, :])
        T = eye[None] - S
        q = self.q
        # tension noise: |sum_j S_kj H_j|^2 Phi (one scalar source), integrated over w
        Sg = np.abs(np.einsum("wij,wj->wi", S, self.model.tension)) ** 2
        tension = q @ Sg + self.model.tension_above
        # marks' noise, white at the marks: (1/pi) int_0^pi sum_j |T_kj|^2 dtheta
        marks = self.model.noise_var * (q @ np.sum(np.abs(T) ** 2, axis=2)) * self.lp.dt / np.pi
        return {"lines": out_lines, "random": tension + marks, "line_amplitude": amp}

    def objective(self, gains: list[PIDGains], kind: str) -> float:
        p = self.per_colour(gains)
        if kind == "peak":
            return float(np.mean(p["line_amplitude"] + 3.0 * np.sqrt(p["random"])))
        return float(np.sum(p["lines"] + p["random"]))

    def open_loop(self, kind: str, m: int, ts: float) -> float:
        zero = [PIDGains(0.0, 0.0, 0.0, ts)] * m
        return self.objective(zero, kind)


def _meets(ss, g: PIDGains, spec) -> bool:
    from ..robustness import loop_margins

    w = discrete_grid(ss.dt)
    mm = loop_margins(loop_response(ss, g, w), w)
    rob = spec.robustness
    return all(ok for ok, _, _ in mm.meets(ms_max=rob.ms_max, pm_min=rob.pm_min,
                                           gm_min=rob.gm_min, dm_min=rob.dm_min).values())


def tune_for_disturbance(lp, plant, spec, base: dict[int, PIDGains], kind: str = "variance",
                         *, sweeps: int = 3) -> tuple[dict[int, PIDGains], dict]:
    """Gains of every loop at one speed minimising the predicted ``kind``
    (see the module docstring); ``base``: the MIGO gains per colour.

    Returns the gains and a record: the predicted objective of the design,
    of the open loop and of the MIGO gains (detuned for coupling where they
    miss it), each loop's scale and integral ratio, and the predicted RMS per
    colour of the design and of the open loop [m].
    """
    from .decentral import detune_for_coupling

    if kind not in ("variance", "peak"):
        raise ValueError(f"objective {kind!r}: expected 'variance' or 'peak'")
    ks = sorted(base)
    m = len(ks)
    opts = spec.options
    w_c = discrete_grid(lp.dt, CHECK_POINTS)
    plant_resp = _response(lp, w_c)  # once: the coupled checks and the prediction share it
    every = CHECK_POINTS // NOISE_POINTS
    model = disturbance_model(lp, plant, w_grid=w_c[::every],
                              tension_noise_rms=float(opts.get("tension_noise_rms", 0.01)))
    pred = Predictor(lp, model, plant_resp[3][::every])
    ms_max = spec.robustness.ms_max

    def cand(k: int, a: float, b: float) -> PIDGains:
        g = base[k]
        return replace(g, kp=a * g.kp, ki=a * b * g.ki, kd=0.0)

    grid = [(float(a), b) for a in SCALES for b in KI_RATIOS]
    siso = {k: lp.siso(k) for k in ks}
    meets: dict[tuple, bool] = {}

    def loop_ok(k: int, ab: tuple) -> bool:  # the loop's own targets, checked when needed
        if (k, ab) not in meets:
            meets[(k, ab)] = _meets(siso[k], cand(k, *ab), spec)
        return meets[(k, ab)]

    choice = {}
    for k in ks:  # start: the smallest gains that meet the loop's targets
        start = next((ab for ab in sorted(grid, key=lambda ab: (ab[0], -ab[1]))
                      if loop_ok(k, ab)), None)
        if start is None:
            raise ValueError(f"loop {k}: no candidate meets the robustness targets")
        choice[k] = start

    def gains_of(ch: dict) -> list[PIDGains]:
        return [cand(k, *ch[k]) for k in ks]

    def coupled_ok(gs: list[PIDGains]) -> bool:
        if m == 1:
            return True
        c = coupled_check(lp, gs, w_c, plant_resp)
        return c.stable and c.ms <= ms_max

    best = pred.objective(gains_of(choice), kind)
    for _ in range(sweeps):
        changed = False
        for k in ks:
            scored = []
            for ab in grid:
                trial = {**choice, k: ab}
                scored.append((pred.objective(gains_of(trial), kind), ab))
            scored.sort(key=lambda x: x[0])
            for j, ab in scored:
                if j >= best:
                    break
                trial = {**choice, k: ab}
                if loop_ok(k, ab) and coupled_ok(gains_of(trial)):
                    choice, best, changed = trial, j, True
                    break
        if not changed:
            break
    gains = gains_of(choice)
    migo = [base[k] for k in ks]
    if m > 1:
        migo = detune_for_coupling(lp, migo, ms_max, _plant=plant_resp)[1]
    ol = pred.open_loop(kind, m, lp.dt)
    p_design, p_ol = pred.per_colour(gains), pred.per_colour([replace(g, kp=0.0, ki=0.0)
                                                              for g in gains])
    record = {"objective": kind, "predicted": best, "predicted_open_loop": ol,
              "predicted_migo": pred.objective(migo, kind),
              "scale": {str(k): float(choice[k][0]) for k in ks},
              "ki_ratio": {str(k): float(choice[k][1]) for k in ks},
              "predicted_rms_m": {str(k): float(np.sqrt(p_design["lines"][i]
                                                         + p_design["random"][i]))
                                  for i, k in enumerate(ks)},
              "predicted_rms_open_loop_m": {str(k): float(np.sqrt(p_ol["lines"][i]
                                                                   + p_ol["random"][i]))
                                            for i, k in enumerate(ks)}}
    return dict(zip(ks, gains, strict=True)), record
