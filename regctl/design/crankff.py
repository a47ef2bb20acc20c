"""Crank-synchronous feed-forward of the doctor blades' lines, adapted online.

The doctor blades' cranks are geared to the line shaft, so a drive knows
their angle from the shaft encoder, and the blade torque is periodic in it.
Its register error is therefore a sum of lines locked to the crank angle:
for colour k and harmonic h, ``e_k = Re{E_kh exp(i h psi)}`` with psi the
crank angle less its plant-file phase (:attr:`regctl.controller.Observation.
crank_angles`).  Any strategy (``crank_ff = true`` in its design section)
gets an additive command per loop

    u_ff,k(t) = Re{ sum_h W_kh exp(i h psi(t)) }

on top of its feedback's.

**Design (at every grid speed).**  The linear plant (the same linearisation
every design uses, exact-delay responses) gives the open-loop register
phasor of every colour, D_h = sum_j G_{e, tau_j}(j h w) (a_jh - i b_jh)
(the blades' linearised torque; as :func:`regctl.design.resonant.
blade_line_phasors`), and the compensators' responses G_u(j h w).  The
starting weights cancel the lines, ``G_u W_h = -D_h``: the feedback then
sees no line, whatever it is.  G_u is lower triangular (compensator k moves
colours k and later), so W_kh also cancels what the upstream loops' feed-
forward does to colour k; each loop still runs on its own two numbers per
harmonic.

**Adaptation (normalised LMS, per loop).**  The model's phasors are only as
good as the linearised blade; each mark of colour k corrects its loop's
weights from its own error:

    W_kh <- W_kh - mu 2 e_k(t_m) exp(-i h psi(t_m)) / g_kh

with g_kh = S_k G_u,kk(j h w) the loop's own path with its feedback closed
(S_k = 1 / (1 + L_k), the loop-at-a-time sensitivity of the delivered
feedback at the line, from :func:`~regctl.design.loops.strategy_loops`;
scheduled over the measured line speed) and mu (``crank_ff_step``) the
fraction of the line removed per mark. **Stability** (averaging, mu small
against one): the error phasor of the line obeys E <- (1 - mu g_true / g_kh)
E per mark, because the other harmonics, the noise and the other lines
average out of the demodulated error; it converges iff Re(g_true / g_kh) >
0, that is while the path's phase error is below 90 deg, and the step mu
must stay below 2 Re(g/g^) / |g/g^|^2 (the exact condition of that map).
With feedback in the loop the true path is S_k g_k, which is why the design
includes S_k: a press2 PI has S = 0.4 at +109 deg at the fundamental, where
the open-loop path alone would be more than 90 deg off and the weights would
drift. The weights are confined to |W_kh| <= ``crank_ff_max`` (projection),
so a wrong path can never drive the compensator beyond it. The tests check
the condition both ways on a hand-written delay loop
(tests/test_crankff.py).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ..controller import Observation
from ..model import crank_frequency
from ..plant import Plant
from .runtime import interpolate_schedule

#: Marks of history kept to find the crank angle at a mark's sample time
_HISTORY = 400


def _lines(plant: Plant, harmonics: int) -> list[tuple[int, int]]:
    """(reference unit, harmonic) of every crank line: one reference unit per
    distinct crank frequency (cranks of equal gearing share their lines)."""
    refs: list[int] = []
    per_mps: list[float] = []
    for k in range(1, plant.n_units + 1):
        if not plant.effect("doctor_blade").at(k):
            continue
        f = crank_frequency(plant, k, 1.0)
        if not any(abs(f - g) <= 1e-9 * g for g in per_mps):
            refs.append(k)
            per_mps.append(f)
    return [(k, h) for k in refs for h in range(1, harmonics + 1)]


def _cplx(z: np.ndarray) -> list:
    return [[float(x.real), float(x.imag)] for x in np.ravel(z)]


def design_crank_ff(lps: dict, plant: Plant, *, harmonics: int, step: float,
                    amplitude_max: float, loops=None) -> dict:
    """The gains file's ``crank_ff`` entry for the linear plants ``lps``
    (speed -> per-repeat :class:`~regctl.linearize.LinearPlant`).

    ``loops(speed, lp, w) -> {k: L_k(w)}`` (or None) gives the feedback's
    loop-at-a-time transfers; the adaptation's path is then S_k g_kk with
    S_k = 1 / (1 + L_k) at the line, the error the loop leaves of what the
    feed-forward does (without it, g_kk: right for a loop whose S is near one
    at the line, wrong by up to 110 deg for a press2 PI whose S is 0.4 at
    -110 deg there)."""
    lines = _lines(plant, harmonics)
    N = plant.n_units
    schedule = []
    for v, lp in lps.items():
        ko = [lp.outputs.index(f"e_{k}") for k in range(2, N + 1)]
        ku = [lp.inputs.index(f"u_{k}") for k in range(2, N + 1)]
        bd = lp.blade
        ws, paths, dists, sens = [], [], [], []
        for ref, h in lines:
            f = crank_frequency(plant, ref, v)
            w = 2 * math.pi * h * f
            G = lp.frequency_response(np.array([w]), exact=True)[:, :, 0]
            D = np.zeros(N - 1, complex)
            if bd is not None and bd.cos.shape[1] >= h:
                for j in range(N):
                    same = abs(crank_frequency(plant, j + 1, v) - f) <= 1e-9 * f
                    if same and f"tau_blade_{j + 1}" in lp.inputs:
                        col = lp.inputs.index(f"tau_blade_{j + 1}")
                        D += G[ko, col] * (bd.cos[j, h - 1] - 1j * bd.sin[j, h - 1])
            Gu = G[np.ix_(ko, ku)]
            W = -np.linalg.solve(Gu, D)
            over = np.abs(W) > amplitude_max
            W[over] *= amplitude_max / np.abs(W[over])
            L = loops(v, lp, np.array([w])) if loops is not None else None
            S = (np.array([1.0 / (1.0 + complex(np.ravel(L[k])[0])) for k in range(2, N + 1)])
                 if L else np.ones(N - 1, complex))
            ws.append(_cplx(W))
            paths.append(_cplx(S * np.diag(Gu)))
            dists.append([float(abs(x)) for x in D])
            sens.append(_cplx(S))
        schedule.append({"speed": float(v), "weights": ws, "paths": paths,
                         "sensitivity": sens, "open_loop_line_m": dists})
    return {
        "lines": [{"unit": k, "harmonic": h,
                   "cycles_per_m": h * crank_frequency(plant, k, 1.0)} for k, h in lines],
        "step": float(step),
        "amplitude_max_m": float(amplitude_max),
        "schedule": schedule,
        "note": "u_ff,k = Re{sum_h W_kh exp(i h psi)}, psi the crank angle less its plant-file "
                "phase of the line's unit; weights W [m] and paths g = S_k G_u,kk(j h w) [m/m] "
                "(S_k the feedback's loop-at-a-time sensitivity at the line, 'sensitivity') as "
                "[re, im] per line and loop (colours 2..N), scheduled over the measured line "
                "speed; each mark of colour k adapts W_kh by -step 2 e_k exp(-i h psi) / g_kh "
                "(regctl.design.crankff)",
    }


class CrankFeedforward:
    """Any controller plus crank-synchronous feed-forward (module docstring).

    Parameters
    ----------
    base : Controller
        The feedback controller (its commands are added to).
    doc : dict
        The gains file's ``crank_ff`` entry (:func:`design_crank_ff`).
    plant : Plant
        The press.
    adapt : bool
        Adapt the weights online (False: the model's weights only).
    """

    def __init__(self, base, doc: dict, plant: Plant, *, adapt: bool = True):
        self.base = base
        self.sample_time = base.sample_time
        self.lines = [(int(ln["unit"]), int(ln["harmonic"])) for ln in doc["lines"]]
        sch = doc["schedule"]
        self.speeds = np.array([float(e["speed"]) for e in sch])

        def cplx(a) -> np.ndarray:
            a = np.asarray(a, float)
            return a[..., 0] + 1j * a[..., 1]

        self.W0 = np.array([cplx(e["weights"]) for e in sch])  # (speeds, lines, loops)
        self.paths = np.array([cplx(e["paths"]) for e in sch])
        self.step_size = float(doc["step"]) if adapt else 0.0
        self.amax = float(doc["amplitude_max_m"])
        self.harm = np.array([h for _, h in self.lines], float)
        self.ref = np.array([k - 1 for k, _ in self.lines], int)
        self.dW = np.zeros(self.W0.shape[1:], complex)
        self._hist: deque = deque(maxlen=_HISTORY)
        #: marks used to adapt, and calls without a crank angle (no feed-
        #: forward), since the last reset
        self.adapted_marks = 0
        self.idle_calls = 0

    # what the report and the closed loop read of the wrapped controller
    @property
    def fallbacks(self) -> int:
        return int(getattr(self.base, "fallbacks", 0))

    @property
    def statuses(self):
        return getattr(self.base, "statuses", None)

    @property
    def solve_times(self):
        return getattr(self.base, "solve_times", None)

    def reset(self, n_units: int, speed: float) -> None:
        self.base.reset(n_units, speed)
        self.dW[:] = 0
        self._hist.clear()
        self.adapted_marks = 0
        self.idle_calls = 0

    def _angle_at(self, t: float) -> np.ndarray:
        """Crank angles of the lines' units at time ``t``: linear in the
        history of the calls, extrapolated beyond it at its end slopes."""
        ts = np.array([h[0] for h in self._hist])
        ang = np.array([h[1] for h in self._hist])
        if len(ts) == 1:
            return ang[0]
        i = int(np.clip(np.searchsorted(ts, t) - 1, 0, len(ts) - 2))
        a = (t - ts[i]) / max(ts[i + 1] - ts[i], 1e-12)
        return ang[i] + a * (ang[i + 1] - ang[i])

    def step(self, obs: Observation) -> np.ndarray:
        u = np.asarray(self.base.step(obs), dtype=float)
        ca = np.asarray(obs.crank_angles, dtype=float)
        if ca.size == 0:
            # no crank angle: the blades are lifted (the simulators give the
            # angle only for engaged blades) or the drive gives none; no line
            # to cancel, so no feed-forward, counted
            self.idle_calls += 1
            return u
        psi_now = ca[self.ref]
        self._hist.append((float(obs.t), psi_now))
        W = interpolate_schedule(self.speeds, self.W0, obs.line_speed)
        if self.step_size > 0 and len(obs.mark_unit):
            g = interpolate_schedule(self.speeds, self.paths, obs.line_speed)
            for k, tm, e in zip(obs.mark_unit, obs.mark_time, obs.mark_error, strict=True):
                if not math.isfinite(e):
                    continue
                psi = self._angle_at(float(tm))
                i = int(k) - 2
                grad = 2.0 * e * np.exp(-1j * self.harm * psi) / g[:, i]
                self.dW[:, i] -= self.step_size * grad
                self.adapted_marks += 1
            tot = W + self.dW
            big = np.abs(tot) > self.amax
            if big.any():  # projection onto |W| <= amplitude_max
                tot[big] *= self.amax / np.abs(tot[big])
                self.dW[big] = tot[big] - W[big]
        tot = W + self.dW
        u_ff = np.real(tot * np.exp(1j * self.harm * psi_now)[:, None]).sum(axis=0)
        out = u + u_ff
        if not np.all(np.isfinite(out)):
            return u
        return out
