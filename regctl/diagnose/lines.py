"""Line candidates: effects periodic in a kinematic angle (doctor-blade crank,
cylinder revolution), linear in their amplitude.

One simulation at a reference amplitude gives, per channel, the harmonic
coefficients of the response in that angle; any amplitude, phase and (for the
crank) drive ratio then follows without simulating (the *surrogate*).  The
frequency is fixed by the kinematics for the detection (no scan, so Davies'
problem does not arise) and refined only when the parameters of the chosen
effect are estimated, and only if the data demand it (BIC).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import least_squares

from ..model import crank_frequency
from ..plant import Plant
from .candidates import (
    Candidate,
    Estimate,
    Parameter,
    covariance,
    on_units,
    switch_on,
    with_unit,
)

if TYPE_CHECKING:  # pragma: no cover
    from .workflow import FitContext

#: Harmonics of the kinematic angle kept in a line candidate's surrogate.
N_HARMONICS = 3

#: Phases of the grid used when a line candidate's amplitude is not free.
PHASE_GRID = 24


class LineCandidate(Candidate):
    """An effect periodic in a kinematic angle, linear in its amplitude."""

    kind = "linear"
    n_params = 2
    amplitude_free = True

    def __init__(self, unit: int, plant: Plant, *, amplitude_free: bool = True):
        super().__init__(unit)
        self.amplitude_free = amplitude_free
        if not amplitude_free:
            self.kind = "grid" if self.phase_free_when_shared else "fixed"
            self.n_params = 1 if self.phase_free_when_shared else 0
        self.coef: list[np.ndarray] = []  # per channel (2 M,) harmonic coefficients
        self.angle: list[np.ndarray] = []  # per channel kinematic angle without phase

    # subclasses ----------------------------------------------------------
    phase_free_when_shared = True

    def reference(self, plant: Plant) -> tuple[float, float]:
        """(reference amplitude, reference phase) the template is simulated at."""
        raise NotImplementedError

    def kinematic_angle(self, ctx: FitContext) -> np.ndarray:
        """Angle without phase on the data grid (rad)."""
        raise NotImplementedError

    def make_plant(self, plant: Plant, amplitude: float, phase: float, fscale: float
                   ) -> Plant:
        raise NotImplementedError

    # ------------------------------------------------------------------
    def _angles(self, ctx: FitContext) -> list[np.ndarray]:
        ang = self.kinematic_angle(ctx)
        t = ctx.driver.data.t
        return [np.interp(tc, t, ang) for tc in ctx.channels.times]

    def _harmonics(self, psi: np.ndarray) -> np.ndarray:
        cols = []
        for m in range(1, N_HARMONICS + 1):
            cols += [np.cos(m * psi), np.sin(m * psi)]
        return np.column_stack(cols)

    def surrogate(self, amplitude_ratio: float, phase: float, fscale: float = 1.0
                  ) -> list[np.ndarray]:
        """Predicted signature per channel at amplitude a_ref * ratio, phase, and
        frequency f_kin * fscale."""
        out = []
        for ang, c in zip(self.angle, self.coef, strict=True):
            out.append(amplitude_ratio * (self._harmonics(fscale * ang + phase) @ c))
        return out

    def prepare(self, ctx: FitContext) -> None:
        a_ref, ph_ref = self.reference(ctx.plant)
        self.a_ref, self.ph_ref = a_ref, ph_ref
        run = ctx.driver.run(self.make_plant(ctx.plant, a_ref, ph_ref, 1.0), t_end=ctx.t_split)
        sig = self._difference(run, ctx.base)
        self.angle = self._angles(ctx)
        self.coef = []
        for c, (s, ang) in enumerate(zip(sig, self.angle, strict=True)):
            idx = ctx.fit_idx[c]
            ok = idx[np.isfinite(s[idx])]
            H = self._harmonics(ang[ok] + ph_ref)
            y = s[ok] - np.mean(s[ok])
            H = H - H.mean(axis=0)
            # a harmonic that does not vary over the samples (the cylinder angle
            # at its own register marks, which are taken once per revolution) is
            # aliased into the offset: leave it out rather than fit noise with it
            keep = np.std(H, axis=0) > 0.1
            coef = np.zeros(H.shape[1])
            if keep.any() and len(ok) > 2 * H.shape[1]:
                coef[keep] = np.linalg.lstsq(H[:, keep], y, rcond=None)[0]
            self.coef.append(coef)
        if self.kind == "linear":
            c0 = self.surrogate(1.0, ph_ref)
            c1 = self.surrogate(1.0, ph_ref + math.pi / 2)
            self.columns = [np.column_stack([a, b]) for a, b in zip(c0, c1, strict=True)]
        elif self.kind == "grid":
            phases = ph_ref + 2 * math.pi * np.arange(PHASE_GRID) / PHASE_GRID
            self.grid_phases = phases
            cols = [self.surrogate(1.0, p) for p in phases]
            self.columns = [np.column_stack([g[c] for g in cols]) for c in range(len(sig))]
        else:
            self.columns = [s[:, None] for s in self.surrogate(1.0, ph_ref)]

    # ------------------------------------------------------------------
    def _surrogate_fit(self, ctx: FitContext, fit_freq: bool
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """least_squares on the surrogate: x = (ratio, phase[, fscale])."""
        W = ctx.whitener
        z = W.vector(ctx.residual)
        X = W.matrix(self.columns)
        if self.kind == "linear":
            beta, *_ = np.linalg.lstsq(X, z, rcond=None)
            x0 = [max(math.hypot(*beta), 1e-6), self.ph_ref + math.atan2(beta[1], beta[0])]
        else:  # phase grid at the shared amplitude
            rss = [float(np.sum((z - X[:, i]) ** 2)) for i in range(X.shape[1])]
            x0 = [1.0, float(self.grid_phases[int(np.argmin(rss))])] if X.shape[1] > 1 \
                else [1.0, self.ph_ref]
        free_amp = self.amplitude_free

        def unpack(x: np.ndarray) -> tuple[float, float, float]:
            i = 0
            ratio = x[i] if free_amp else 1.0
            i += int(free_amp)
            phase = x[i] if (free_amp or self.phase_free_when_shared) else self.ph_ref
            i += int(free_amp or self.phase_free_when_shared)
            fscale = x[i] if fit_freq else 1.0
            return ratio, phase, fscale

        start = ([x0[0]] if free_amp else []) + (
            [x0[1]] if (free_amp or self.phase_free_when_shared) else []) + (
            [1.0] if fit_freq else [])
        lo = ([0.0] if free_amp else []) + (
            [-np.inf] if (free_amp or self.phase_free_when_shared) else []) + (
            [0.97] if fit_freq else [])
        hi = ([np.inf] if free_amp else []) + (
            [np.inf] if (free_amp or self.phase_free_when_shared) else []) + (
            [1.03] if fit_freq else [])

        def fun(x: np.ndarray) -> np.ndarray:
            return z - W.vector(self.surrogate(*unpack(x)))

        if not start:
            return np.zeros(0), fun(np.zeros(0)), np.zeros((len(z), 0))
        best = None
        starts = [np.array(start, float)]
        if fit_freq:  # the crank frequency may be off by a few %: try a few starts
            for fs in (0.99, 1.01):
                s = np.array(start, float)
                s[-1] = fs
                starts.append(s)
        for s in starts:
            sol = least_squares(fun, s, bounds=(lo, hi), x_scale="jac", max_nfev=200)
            if best is None or sol.cost < best.cost:
                best = sol
        self._unpack = unpack
        return best.x, best.fun, best.jac

    def estimate(self, ctx: FitContext) -> Estimate:
        notes: list[str] = []
        x, r, J = self._surrogate_fit(ctx, False)
        fit_freq = False
        if self.fit_frequency:
            # the frequency is the kinematic one unless the data demand another
            # (BIC of the extra parameter): a free frequency fitted on the
            # estimation part alone would drift over the validation part
            x_f, r_f, J_f = self._surrogate_fit(ctx, True)
            n = len(r)
            dbic = n * math.log(max(float(r_f @ r_f), 1e-300) / max(float(r @ r), 1e-300)) \
                + math.log(n)
            if dbic < 0:
                x, r, J, fit_freq = x_f, r_f, J_f, True
                notes.append(f"crank frequency fitted (delta-BIC {dbic:.1f} against the "
                             "kinematic value)")
            else:
                self._surrogate_fit(ctx, False)  # restore the unpacking of the fixed fit
                notes.append(f"crank frequency kept at the kinematic value (a free one "
                             f"gains delta-BIC {dbic:.1f} only)")
        self.fit_freq_used = fit_freq
        ratio, phase, fscale = self._unpack(x)
        real = self._real_objective(
            ctx, lambda xx: self._plant_from(ctx.plant, *self._unpack(xx)))
        r_real = real(x)
        if len(x) and float(r_real @ r_real) > 1.01 * float(r @ r) + 2.0:
            # the surrogate is first order in the amplitude: polish on the model,
            # with the surrogate's Jacobian (one simulation per iteration)
            def jac(xx: np.ndarray) -> np.ndarray:
                return -self._surrogate_jac(ctx, xx)

            sol = least_squares(real, x, jac=jac, x_scale="jac", max_nfev=4,
                                bounds=self._bounds(fit_freq))
            if sol.cost < 0.5 * float(r_real @ r_real):
                x, r_real = sol.x, sol.fun
                ratio, phase, fscale = self._unpack(x)
            notes.append("parameters polished on the nonlinear model "
                         f"({sol.nfev} simulations)")
        J = self._surrogate_jac(ctx, x) if len(x) else J
        cov = covariance(J, r_real, len(x))
        return self._estimate_from(ctx, ratio, phase, fscale, cov, notes)

    fit_frequency = False

    def _bounds(self, fit_freq: bool):
        lo, hi = [], []
        if self.amplitude_free:
            lo.append(0.0)
            hi.append(np.inf)
        if self.amplitude_free or self.phase_free_when_shared:
            lo.append(-np.inf)
            hi.append(np.inf)
        if fit_freq:
            lo.append(0.97)
            hi.append(1.03)
        return lo, hi

    def _surrogate_jac(self, ctx: FitContext, x: np.ndarray) -> np.ndarray:
        W = ctx.whitener
        cols = []
        for i in range(len(x)):
            h = 1e-6 * max(1.0, abs(x[i]))
            xp, xm = x.copy(), x.copy()
            xp[i] += h
            xm[i] -= h
            cols.append((W.vector(self.surrogate(*self._unpack(xp)))
                         - W.vector(self.surrogate(*self._unpack(xm)))) / (2 * h))
        return np.column_stack(cols) if cols else np.zeros((0, 0))

    def _plant_from(self, plant: Plant, ratio: float, phase: float, fscale: float) -> Plant:
        return self.make_plant(plant, self.a_ref * ratio, phase, fscale)

    def _estimate_from(self, ctx, ratio, phase, fscale, cov, notes) -> Estimate:
        raise NotImplementedError


def _std(cov: np.ndarray, i: int | None, scale: float = 1.0) -> float | None:
    if i is None or cov.size == 0:
        return None
    v = float(cov[i, i])
    return math.sqrt(v) * abs(scale) if math.isfinite(v) and v >= 0 else None


class DoctorBladeCandidate(LineCandidate):
    """A doctor-blade crank at unit k whose blade load varies along its
    traverse (``load_gradient``): lines at the crank frequency and harmonics.

    Parameters fitted: load_gradient kappa [1/m] (when the blade is off at
    every unit; otherwise the shared value is kept and only the phase is
    free), the crank phase of unit k [rad] and its drive ratio n_dr (the crank
    frequency, searched within +-3 % of the kinematic value).
    """

    effect = "doctor_blade"
    fit_frequency = True
    #: Reference blade-load gradient of the template when the file has 0 [1/m].
    REFERENCE_GRADIENT = 10.0

    def __init__(self, unit: int, plant: Plant, *, amplitude_free: bool = True):
        super().__init__(unit, plant, amplitude_free=amplitude_free)
        speed = plant.line.nominal_speed
        self.frequencies = tuple(m * crank_frequency(plant, unit, speed)
                                 for m in range(1, N_HARMONICS + 1))

    def reference(self, plant: Plant) -> tuple[float, float]:
        db = plant.effect("doctor_blade").params
        if self.amplitude_free:  # the template is simulated at a visible amplitude
            kappa = min(self.REFERENCE_GRADIENT, 0.5 / db.crank_radius)
        else:
            kappa = db.load_gradient
        return kappa, plant.unit(self.unit).crank_phase

    def kinematic_angle(self, ctx: FitContext) -> np.ndarray:
        u = ctx.plant.unit(self.unit)
        return ctx.base.cylinder_angle[self.unit - 1] * u.gear_ratio / u.crank_gear_ratio

    def make_plant(self, plant: Plant, amplitude: float, phase: float, fscale: float
                   ) -> Plant:
        u = plant.unit(self.unit)
        out = with_unit(plant, self.unit, crank_phase=float(phase),
                         crank_gear_ratio=float(u.crank_gear_ratio / fscale))
        params = {"load_gradient": float(amplitude)} if self.amplitude_free else {}
        return switch_on(out, "doctor_blade", {self.unit}, **params)

    def _estimate_from(self, ctx, ratio, phase, fscale, cov, notes) -> Estimate:
        plant = ctx.plant
        k = self.unit
        u = plant.unit(k)
        db = plant.effect("doctor_blade").params
        kappa = self.a_ref * ratio if self.amplitude_free else db.load_gradient
        i_amp = 0 if self.amplitude_free else None
        i_ph = 1 if self.amplitude_free else 0
        i_f = i_ph + 1 if self.fit_freq_used else None
        f_kin = crank_frequency(plant, k, float(np.median(ctx.driver.data.speed)))
        phase_w = float(phase % (2 * math.pi))
        n_dr = u.crank_gear_ratio / fscale
        params = {
            f"crank_phase_unit_{k}": Parameter(phase_w, _std(cov, i_ph), "rad",
                                               "crank angle at the first sample"),
            "crank_frequency": Parameter(f_kin * fscale, _std(cov, i_f, f_kin), "Hz",
                                         f"kinematic value {f_kin:.6g} Hz" + (
                                             "" if self.fit_freq_used else " (kept)")),
            f"crank_gear_ratio_unit_{k}": Parameter(
                n_dr, _std(cov, i_f, u.crank_gear_ratio / fscale**2), "-"),
        }
        if self.amplitude_free:
            params["load_gradient"] = Parameter(kappa, _std(cov, i_amp, self.a_ref), "1/m")
        amp = db.blade_load * kappa * db.crank_radius
        params["blade_load_variation"] = Parameter(
            amp, None if i_amp is None else _std(cov, i_amp,
                                                 self.a_ref * db.blade_load * db.crank_radius),
            "N", "peak change of the blade load over the traverse, F_D kappa r")
        edits = [("effects.doctor_blade", "enabled", True),
                 ("effects.doctor_blade", "units", sorted(on_units(plant, "doctor_blade")
                                                          | {k})),
                 (f"unit {k}", "crank_phase", phase_w),
                 (f"unit {k}", "crank_gear_ratio", n_dr)]
        if self.amplitude_free:
            edits.append(("effects.doctor_blade", "load_gradient", kappa))
        new = self.make_plant(plant, kappa, phase_w, fscale)
        return Estimate(new, params, edits, frequency=f_kin * fscale, amplitude=amp,
                        notes=notes)


class EccentricityCandidate(LineCandidate):
    """Once-per-revolution runout of cylinder k: a line at V / (2 pi r_k) in
    the tensions (the marks, sampled once per repeat, alias it to a constant).

    Parameters: runout [m] and phase [rad] (shared by every unit where the
    effect is on: free only when it is off everywhere)."""

    effect = "cylinder_eccentricity"
    phase_free_when_shared = False
    REFERENCE_RUNOUT = 20e-6

    def __init__(self, unit: int, plant: Plant, *, amplitude_free: bool = True):
        super().__init__(unit, plant, amplitude_free=amplitude_free)
        self.frequencies = (plant.line.nominal_speed / plant.unit(unit).circumference,)

    def reference(self, plant: Plant) -> tuple[float, float]:
        ec = plant.effect("cylinder_eccentricity").params
        a = self.REFERENCE_RUNOUT if self.amplitude_free else ec.runout
        return a, ec.phase

    def kinematic_angle(self, ctx: FitContext) -> np.ndarray:
        return ctx.base.cylinder_angle[self.unit - 1]

    def make_plant(self, plant: Plant, amplitude: float, phase: float, fscale: float
                   ) -> Plant:
        params = ({"runout": float(amplitude), "phase": float(phase)} if self.amplitude_free
                  else {})
        return switch_on(plant, "cylinder_eccentricity", {self.unit}, **params)

    def _estimate_from(self, ctx, ratio, phase, fscale, cov, notes) -> Estimate:
        plant = ctx.plant
        k = self.unit
        ec = plant.effect("cylinder_eccentricity").params
        a = self.a_ref * ratio if self.amplitude_free else ec.runout
        ph = float(phase % (2 * math.pi)) if self.amplitude_free else ec.phase
        f_kin = float(np.median(ctx.driver.data.speed)) / plant.unit(k).circumference
        f_line, f_se = ctx.line_frequency(f_kin, self)
        params = {"runout": Parameter(a, _std(cov, 0 if self.amplitude_free else None,
                                              self.a_ref), "m"),
                  "phase": Parameter(ph, _std(cov, 1 if self.amplitude_free else None), "rad",
                                     "cylinder angle offset at the first sample"),
                  "line_frequency": Parameter(
                      f_line, f_se, "Hz",
                      f"measured line; cylinder revolution V/(2 pi r) = {f_kin:.6g} Hz")}
        edits = [("effects.cylinder_eccentricity", "enabled", True),
                 ("effects.cylinder_eccentricity", "units",
                  sorted(on_units(plant, "cylinder_eccentricity") | {k}))]
        if self.amplitude_free:
            edits += [("effects.cylinder_eccentricity", "runout", a),
                      ("effects.cylinder_eccentricity", "phase", ph)]
        new = self.make_plant(plant, a, ph, 1.0)
        return Estimate(new, params, edits, frequency=f_line, amplitude=a, notes=notes)


