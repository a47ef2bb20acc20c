"""The candidate library: each effect of the model as a hypothesis.

A candidate is an effect switched on at its physical place (a unit, or the
whole press) with its own few parameters.  Its *signature* is what the model
itself produces with the effect on, minus the current model, in every
residual channel at once (tensions and register marks), so effects at the
same frequency are told apart by their relative amplitude and phase across
channels (../shared/DISCREPANCY.md).

Signatures come from the model, with as few simulations as the physics
allows:

* ``doctor_blade`` and ``cylinder_eccentricity`` are, at the amplitudes of
  interest, linear in their amplitude (blade-load gradient, runout) and
  periodic in a kinematic angle (crank angle th_pr n_pr / n_dr, cylinder
  angle th_pr).  One simulation at a reference amplitude gives, per channel,
  the harmonic coefficients of the response in that angle; any amplitude,
  phase and (for the crank) drive ratio then follows without simulating
  (the *surrogate*).  The frequency is fixed by the kinematics for the
  detection (no scan, so Davies' problem does not arise) and refined only when
  the parameters of the chosen effect are estimated.
* ``compensator_span_change`` and ``differential_strain`` are structural
  switches without parameters: one simulation each, no free coefficient.
* ``shaft_compliance`` (press-wide): wind-up is torque / stiffness, so the
  signature is linear in the compliance scale c = K_file / K.
* ``web_slip`` switches: there is no signature until the nip force is too
  low for the friction the tension transients demand.  The demand is read
  from the current model run, and the signature is simulated on a short grid
  of nip forces below the slip onset (the maximum over the grid is what the
  bootstrap calibrates).

Each candidate is scored by delta-BIC on prewhitened residuals
(:mod:`regctl.diagnose.workflow`); the chosen one's parameters are fitted
with :func:`scipy.optimize.least_squares`, first on the surrogate and then
polished on the nonlinear model, with covariance sigma^2 (J^T J)^-1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.optimize import least_squares

from ..errors import SimulationDiverged
from ..model import crank_frequency
from ..plant import Plant
from ..trim import TrimError
from .channels import ModelRun

if TYPE_CHECKING:  # pragma: no cover
    from .workflow import FitContext

#: Harmonics of the kinematic angle kept in a line candidate's surrogate.
N_HARMONICS = 3

#: Phases of the grid used when a line candidate's amplitude is not free.
PHASE_GRID = 24


@dataclass(frozen=True)
class Parameter:
    """A fitted value with its standard uncertainty."""

    value: float
    std: float | None
    unit: str
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        """JSON form (None for an undefined uncertainty)."""
        std = self.std if self.std is not None and math.isfinite(self.std) else None
        out: dict[str, Any] = {"value": float(self.value), "std": std, "unit": self.unit}
        if self.note:
            out["note"] = self.note
        return out


@dataclass
class Estimate:
    """Parameters of a chosen candidate and the plant that carries them.

    Attributes
    ----------
    plant : Plant
        The current plant with the effect added.
    parameters : dict[str, Parameter]
    edits : list of (section, key, value)
        What changes in the plant file: ``("effects.<id>", key, value)`` or
        ``("unit <k>", key, value)``.
    frequency : float or None
        Fitted line frequency [Hz] (line effects).
    amplitude : float or None
        The effect's amplitude in the units of :mod:`regctl.synthetic`'s truth.
    notes : list of str
    """

    plant: Plant
    parameters: dict[str, Parameter]
    edits: list[tuple[str, str, Any]]
    frequency: float | None = None
    amplitude: float | None = None
    notes: list[str] = field(default_factory=list)


class Candidate:
    """Base class: an effect at a place, its signature columns and its fit.

    Attributes
    ----------
    effect : str
    unit : int or None
    kind : {"linear", "linear_pos", "affine_pos", "fixed", "grid"}
        How its columns enter the score: free coefficients, one non-negative
        coefficient, a fixed part plus a non-negative multiple of a second
        column, one fixed signature (coefficient 1), or the best of a set of
        fixed signatures.
    n_params : int
        Parameters counted by BIC.
    columns : list of numpy.ndarray
        Per channel, an array (n_samples, n_columns) of the signature in raw
        units (NaN where not simulated).
    frequencies : tuple of float
        Kinematic line frequencies [Hz] the effect produces (may be empty).
    """

    effect: str = ""
    kind: str = "fixed"
    n_params: int = 0

    def __init__(self, unit: int | None):
        self.unit = unit
        self.columns: list[np.ndarray] = []
        self.frequencies: tuple[float, ...] = ()
        self.notes: list[str] = []

    @property
    def label(self) -> str:
        """``effect@unit`` or ``effect`` for a press-wide candidate."""
        return self.effect if self.unit is None else f"{self.effect}@{self.unit}"

    def prepare(self, ctx: FitContext) -> None:
        """Simulate what is needed and set :attr:`columns`."""
        raise NotImplementedError

    def estimate(self, ctx: FitContext) -> Estimate:
        """Fit the parameters to the current residual and build the plant."""
        raise NotImplementedError

    # helpers ------------------------------------------------------------
    @staticmethod
    def _difference(run: ModelRun, base: ModelRun) -> list[np.ndarray]:
        return [a - b for a, b in zip(run.values, base.values, strict=True)]

    def _real_objective(self, ctx: FitContext, make_plant):
        """Whitened estimation-part residual of the nonlinear model at x."""
        def fun(x: np.ndarray) -> np.ndarray:
            run = ctx.driver.run(make_plant(x), t_end=ctx.t_split)
            pred = self._difference(run, ctx.base)
            return ctx.whitener.vector([r - p for r, p in zip(ctx.residual, pred,
                                                              strict=True)])
        return fun


def _on_units(plant: Plant, effect: str) -> set[int]:
    return {k for k in range(1, plant.n_units + 1) if plant.effect(effect).at(k)}


def _switch_on(plant: Plant, effect: str, units: set[int], **params: Any) -> Plant:
    return plant.with_effect(effect, enabled=True,
                             units=tuple(sorted(_on_units(plant, effect) | units)), **params)


def _with_unit(plant: Plant, k: int, **changes: Any) -> Plant:
    units = list(plant.units)
    units[k - 1] = replace(units[k - 1], **changes)
    return replace(plant, units=tuple(units))


def _covariance(J: np.ndarray, r: np.ndarray, n_params: int) -> np.ndarray:
    """sigma^2 (J^T J)^-1 with sigma^2 = RSS / (N - p) (whitened units)."""
    dof = max(len(r) - n_params, 1)
    s2 = float(r @ r) / dof
    try:
        return s2 * np.linalg.pinv(J.T @ J)
    except np.linalg.LinAlgError:  # pragma: no cover
        return np.full((J.shape[1], J.shape[1]), np.inf)


# --------------------------------------------------------------------------
# Line candidates: doctor blade (crank angle), eccentricity (cylinder angle)
# --------------------------------------------------------------------------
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
        cov = _covariance(J, r_real, len(x))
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
        out = _with_unit(plant, self.unit, crank_phase=float(phase),
                         crank_gear_ratio=float(u.crank_gear_ratio / fscale))
        params = {"load_gradient": float(amplitude)} if self.amplitude_free else {}
        return _switch_on(out, "doctor_blade", {self.unit}, **params)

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
                 ("effects.doctor_blade", "units", sorted(_on_units(plant, "doctor_blade")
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
        return _switch_on(plant, "cylinder_eccentricity", {self.unit}, **params)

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
                  sorted(_on_units(plant, "cylinder_eccentricity") | {k}))]
        if self.amplitude_free:
            edits += [("effects.cylinder_eccentricity", "runout", a),
                      ("effects.cylinder_eccentricity", "phase", ph)]
        new = self.make_plant(plant, a, ph, 1.0)
        return Estimate(new, params, edits, frequency=f_line, amplitude=a, notes=notes)


# --------------------------------------------------------------------------
# Structural switches without parameters
# --------------------------------------------------------------------------
class SwitchCandidate(Candidate):
    """A structural switch (``compensator_span_change`` at colour k,
    ``differential_strain`` at colour k or at every colour): no parameter,
    its signature enters with coefficient 1.  The least-squares gain of the
    signature is reported as a check (1 if the model's effect is the data's)."""

    kind = "fixed"
    n_params = 0

    def __init__(self, effect: str, unit: int | None, colours: set[int]):
        super().__init__(unit)
        self.effect = effect
        self.colours = colours

    def make_plant(self, plant: Plant) -> Plant:
        return _switch_on(plant, self.effect, self.colours)

    def prepare(self, ctx: FitContext) -> None:
        run = ctx.driver.run(self.make_plant(ctx.plant), t_end=ctx.t_split)
        self.columns = [s[:, None] for s in self._difference(run, ctx.base)]

    def estimate(self, ctx: FitContext) -> Estimate:
        W = ctx.whitener
        z = W.vector(ctx.residual)
        s = W.matrix(self.columns)[:, 0]
        ss = float(s @ s)
        gain = float(s @ z) / ss if ss > 0 else 0.0
        r = z - gain * s
        se = math.sqrt(float(r @ r) / max(len(z) - 1, 1) / ss) if ss > 0 else None
        plant = self.make_plant(ctx.plant)
        units = sorted(_on_units(plant, self.effect))
        edits = [(f"effects.{self.effect}", "enabled", True),
                 (f"effects.{self.effect}", "units", units)]
        params = {"signature_gain": Parameter(
            gain, se, "-", "least-squares scale of the model's signature (1 = as modelled; "
            "not a plant parameter)")}
        return Estimate(plant, params, edits, amplitude=gain)


# --------------------------------------------------------------------------
# Shaft compliance (press-wide)
# --------------------------------------------------------------------------
class ShaftComplianceCandidate(Candidate):
    """A compliant line shaft instead of a rigid one.

    Every shaft and gearbox stiffness of the file is divided by the
    compliance scale c (c = K_file / K).  Wind-up is torque / stiffness, so
    the signature is affine in c: s(c) = B + c A, where B is what stays when
    the shaft is stiff (the crank drives' own compliance, which the rigid
    model also lacks) -- two simulations (c = 1, 2) give A and B.
    """

    effect = "shaft_compliance"
    kind = "affine_pos"
    n_params = 1

    def __init__(self) -> None:
        super().__init__(None)

    @staticmethod
    def make_plant(plant: Plant, c: float) -> Plant:
        s = 1.0 / max(c, 1e-6)
        units = tuple(replace(u, shaft_stiffness=u.shaft_stiffness * s,
                              gearbox_stiffness=u.gearbox_stiffness * s) for u in plant.units)
        return replace(plant, units=units).with_effect("shaft_compliance", enabled=True)

    def prepare(self, ctx: FitContext) -> None:
        s1 = self._difference(ctx.driver.run(self.make_plant(ctx.plant, 1.0), t_end=ctx.t_split),
                              ctx.base)
        s2 = self._difference(ctx.driver.run(self.make_plant(ctx.plant, 2.0), t_end=ctx.t_split),
                              ctx.base)
        slope = [b - a for a, b in zip(s1, s2, strict=True)]
        self.columns = [np.column_stack([a - d, d]) for a, d in zip(s1, slope, strict=True)]

    def estimate(self, ctx: FitContext) -> Estimate:
        W = ctx.whitener
        z = W.vector(ctx.residual)
        X = W.matrix(self.columns)
        z1, A = z - X[:, 0], X[:, 1]
        c0 = min(max(float(A @ z1) / max(float(A @ A), 1e-300), 0.05), 20.0)
        real = self._real_objective(ctx, lambda x: self.make_plant(ctx.plant, float(x[0])))
        r = real(np.array([c0]))
        r_lin = z1 - c0 * A
        c = c0
        notes = []
        if float(r @ r) > 1.01 * float(r_lin @ r_lin) + 2.0:
            sol = least_squares(real, [c0], jac=lambda x: -A[:, None], bounds=([0.05], [20.0]),
                                max_nfev=4)
            if sol.cost < 0.5 * float(r @ r):
                c, r = float(sol.x[0]), sol.fun
            notes.append(f"compliance polished on the nonlinear model ({sol.nfev} simulations)")
        cov = _covariance(A[:, None], r, 1)
        sc = math.sqrt(cov[0, 0]) if math.isfinite(cov[0, 0]) else None
        plant = self.make_plant(ctx.plant, c)
        u1 = plant.unit(1)
        params = {
            "compliance_scale": Parameter(c, sc, "-", "K_file / K"),
            "stiffness_scale": Parameter(1 / c, None if sc is None else sc / c**2, "-",
                                         "K / K_file (shaft and gearbox stiffnesses)"),
            "shaft_stiffness_unit_1": Parameter(u1.shaft_stiffness,
                                                None if sc is None else
                                                u1.shaft_stiffness * sc / c, "N m/rad"),
        }
        edits = [("effects.shaft_compliance", "enabled", True),
                 ("stiffness scale", "*", 1.0 / c)]
        return Estimate(plant, params, edits, amplitude=c, notes=notes)


# --------------------------------------------------------------------------
# Web slip at a nip
# --------------------------------------------------------------------------
def slip_onset(plant: Plant, history, unit: int, t_lo: float, t_hi: float) -> float:
    """Net nip normal force F_N* [N] below which nip ``unit`` slips somewhere in
    [t_lo, t_hi) of a run without slip (its recorded ``history``).

    The friction needed to keep the impression roll stuck to its cylinder is,
    from eq 16a with r_Im w_Im = r_pr w_pr,
    F_req = (J_Im a_Im + b_Im w_Im) / r_Im - (T_k - T_{k-1}); the nip holds
    while |F_req| <= mu_s F_N.
    """
    h = history
    u = plant.unit(unit)
    k = unit
    mu_s = plant.effect("web_slip").params.static_friction
    rho = u.cylinder_radius / u.impression_radius
    om_p = h[f"om_p{k}"]
    acc = np.gradient(om_p, h.t)
    f_req = (u.impression_inertia * rho * acc + u.impression_damping * rho * om_p) \
        / u.impression_radius - (h[f"T{k}"] - h[f"T{k - 1}"])
    keep = (h.t >= t_lo) & (h.t < t_hi)
    return float(np.max(np.abs(f_req[keep]))) / mu_s


class WebSlipCandidate(Candidate):
    """Stick-slip of the web at nip k when the nip force is too low for the
    friction the tension transients demand (eq 16-17 and the friction law).

    The friction needed to keep the impression roll stuck is read from the
    current model run, F_req = (J_Im a_Im + b_Im w_Im) / r_Im - (T_k - T_{k-1})
    (eq 16a with the roll stuck), giving the net normal force F_N* below which
    the nip slips somewhere in the record.  Signatures are simulated at
    F_N = F_N* x (0.9, 0.7, 0.45); the fit is on the nonlinear model
    (:meth:`estimate`).
    """

    effect = "web_slip"
    kind = "grid"
    n_params = 1
    GRID = (0.9, 0.7, 0.45)

    def __init__(self, unit: int):
        super().__init__(unit)

    def _load(self, ctx: FitContext) -> np.ndarray:
        """Wrap load T_up sin b1 + T_dn sin b2 on the record grid of the base run [N]."""
        h = ctx.base.history
        u = ctx.plant.unit(self.unit)
        k = self.unit
        return h[f"T{k - 1}"] * math.sin(u.wrap_in) + h[f"T{k}"] * math.sin(u.wrap_out)

    def onset(self, ctx: FitContext) -> float:
        """Net normal force F_N* [N] at which the nip first slips in the record."""
        return slip_onset(ctx.plant, ctx.base.history, self.unit, ctx.t_burn, ctx.t_split)

    def plant_at(self, ctx: FitContext, f_n: float) -> Plant:
        load = float(np.mean(self._load(ctx)))
        return _with_unit(_switch_on(ctx.plant, "web_slip", {self.unit}), self.unit,
                          nip_force=float(load + f_n))

    def static_limit(self, ctx: FitContext) -> float:
        """Net normal force [N] below which the nip cannot even hold the web at
        the record's start (the trim refuses such a plant), with a 20 % margin."""
        h = ctx.base.history
        t0 = float(h.t[0])
        return 1.2 * slip_onset(ctx.plant, h, self.unit, t0, t0 + 0.05)

    def prepare(self, ctx: FitContext) -> None:
        self.f_onset = max(self.onset(ctx), 1.0)
        self.f_static = min(self.static_limit(ctx), 0.4 * self.f_onset)
        self.grid = [max(g * self.f_onset, self.f_static) for g in self.GRID]
        cols = []
        for f_n in self.grid:
            run = ctx.driver.run(self.plant_at(ctx, f_n), t_end=ctx.t_split)
            cols.append(self._difference(run, ctx.base))
        self.columns = [np.column_stack([c[i] for c in cols]) for i in range(len(cols[0]))]
        self.notes.append(f"slip onset at a net nip force of {self.f_onset:.3g} N "
                          "(from the friction the record demands)")

    def estimate(self, ctx: FitContext) -> Estimate:
        """Fit F_N on the nonlinear model.

        The cost is piecewise smooth in F_N (slip events appear and vanish),
        so a gradient method alone stalls in local minima: the cost is
        scanned on a log grid from 0.2 to 1 times the onset, the best point is
        refined by a golden-section search within its neighbours, and its
        uncertainty is the half-width of the parabola through the three best
        points at a cost increase of 1 (whitened units: delta chi^2 = 1).  The
        final step is a :func:`scipy.optimize.least_squares` polish from there.
        """
        W = ctx.whitener
        z = W.vector(ctx.residual)
        X = W.matrix(self.columns)
        cost: dict[float, float] = {}
        for f_n, i in zip(self.grid, range(X.shape[1]), strict=True):
            cost[math.log(f_n)] = float(np.sum((z - X[:, i]) ** 2))
        real = self._real_objective(ctx, lambda x: self.plant_at(ctx, float(math.exp(x[0]))))

        def c_at(x: float) -> float:
            if x not in cost:
                try:
                    cost[x] = float(np.sum(real(np.array([x])) ** 2))
                except (TrimError, SimulationDiverged):
                    cost[x] = math.inf  # a nip that cannot run at all is no fit
            return cost[x]

        lo = math.log(max(0.2 * self.f_onset, self.f_static))
        hi = math.log(self.f_onset)
        for x in np.linspace(lo, hi, 13):  # steps of ~13 % in F_N
            c_at(float(x))
        xs = sorted(cost)
        j = int(np.argmin([cost[x] for x in xs]))
        a, b = xs[max(j - 1, 0)], xs[min(j + 1, len(xs) - 1)]
        g = (math.sqrt(5) - 1) / 2
        x1, x2 = b - g * (b - a), a + g * (b - a)
        for _ in range(6):
            if c_at(x1) < c_at(x2):
                b, x2 = x2, x1
                x1 = b - g * (b - a)
            else:
                a, x1 = x1, x2
                x2 = a + g * (b - a)
        x_best = min(cost, key=cost.get)
        try:
            sol = least_squares(real, [x_best], diff_step=0.01, max_nfev=3,
                                bounds=([lo], [hi]))
            nfev = sol.nfev
            if float(sol.fun @ sol.fun) < cost[x_best]:
                x_best = float(sol.x[0])
                cost[x_best] = float(sol.fun @ sol.fun)
        except (TrimError, SimulationDiverged):
            nfev = 0
        f_n = float(math.exp(x_best))
        # profile-likelihood width: parabola through the three best points
        best3 = [x for x in sorted(cost, key=cost.get) if math.isfinite(cost[x])][:3]
        s = None
        if len(best3) == 3 and len({round(x, 12) for x in best3}) == 3:
            A = np.column_stack([np.array(best3) ** 2, best3, np.ones(3)])
            qa = float(np.linalg.solve(A, [cost[x] for x in best3])[0])
            if qa > 0:
                s = f_n * math.sqrt(1.0 / qa)
        plant = self.plant_at(ctx, f_n)
        nip = plant.unit(self.unit).nip_force
        params = {"net_normal_force": Parameter(f_n, s, "N",
                                                "F_ni - (T_up sin b1 + T_dn sin b2), mean"),
                  f"nip_force_unit_{self.unit}": Parameter(nip, s, "N")}
        edits = [("effects.web_slip", "enabled", True),
                 ("effects.web_slip", "units", sorted(_on_units(plant, "web_slip"))),
                 (f"unit {self.unit}", "nip_force", nip)]
        return Estimate(plant, params, edits, amplitude=f_n,
                        notes=[f"fitted on the nonlinear model ({len(cost) + nfev} "
                               "simulations: scan, golden section, least_squares)"])


# --------------------------------------------------------------------------
# The library
# --------------------------------------------------------------------------
def build_library(plant: Plant, *, est_duration: float, speed: float, channel_fs: float,
                  min_periods: float = 8.0, exclude: set[str] | None = None
                  ) -> tuple[list[Candidate], list[str]]:
    """Every effect that is off somewhere in ``plant``, at each place it could act.

    Parameters
    ----------
    plant : Plant
        The current model.
    est_duration : float
        Length of the estimation part [s].
    speed : float
        Median line speed of the record [m/s].
    channel_fs : float
        Sample rate of the tension channels [Hz].
    min_periods : float
        A line candidate is tested only if the estimation part holds this
        many periods of its fundamental (harmonic regression at a known
        frequency; DISCREPANCY.md: about 10).
    exclude : set of str
        Labels not to offer (already added).

    Returns
    -------
    (candidates, limitations)
        ``limitations`` says which candidates could not be tested and why.
    """
    exclude = exclude or set()
    n = plant.n_units
    cands: list[Candidate] = []
    lim: list[str] = []
    db_on = _on_units(plant, "doctor_blade")
    for k in range(1, n + 1):
        if k in db_on:
            continue
        f = crank_frequency(plant, k, speed)
        if est_duration * f < min_periods:
            lim.append(f"doctor_blade@{k} not tested: the estimation part ({est_duration:.0f} s)"
                       f" holds {est_duration * f:.1f} crank periods at {f:.4g} Hz; at least "
                       f"{min_periods:g} are needed to resolve the line (record at least "
                       f"{min_periods / f / 0.6 + 30:.0f} s)")
            continue
        c = DoctorBladeCandidate(k, plant, amplitude_free=not db_on)
        if db_on:
            c.notes.append("blade parameters are shared by all units in the model: only the "
                           "crank phase of this unit is fitted")
        cands.append(c)
    ec_on = _on_units(plant, "cylinder_eccentricity")
    for k in range(1, n + 1):
        if k in ec_on:
            continue
        f = speed / plant.unit(k).circumference
        if f >= 0.5 * channel_fs:
            lim.append(f"cylinder_eccentricity@{k} not tested: its line at {f:.3g} Hz is above "
                       f"the Nyquist frequency of the tension log ({0.5 * channel_fs:.3g} Hz)")
            continue
        if est_duration * f < min_periods:
            lim.append(f"cylinder_eccentricity@{k} not tested: {est_duration * f:.1f} "
                       "revolutions in the estimation part")
            continue
        cands.append(EccentricityCandidate(k, plant, amplitude_free=not ec_on))
    for k in sorted(set(range(1, n + 1)) - _on_units(plant, "web_slip")):
        cands.append(WebSlipCandidate(k))
    if not plant.effect("shaft_compliance").enabled:
        cands.append(ShaftComplianceCandidate())
    for eid in ("compensator_span_change", "differential_strain"):
        off = sorted(set(range(2, n + 1)) - _on_units(plant, eid))
        for k in off:
            cands.append(SwitchCandidate(eid, k, {k}))
        if eid == "differential_strain" and len(off) >= 2:
            cands.append(SwitchCandidate(eid, None, set(off)))
    out = [c for c in cands if c.label not in exclude]
    return out, lim
