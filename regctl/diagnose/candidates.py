"""Candidates: each effect of the model as a hypothesis (base class, structural
switches, shaft compliance, web slip; line effects are in
:mod:`regctl.diagnose.lines`, the library in :mod:`regctl.diagnose.library`).

A candidate is an effect switched on at its physical place (a unit, or the
whole press) with its own few parameters.  Its *signature* is what the model
itself produces with the effect on, minus the current model, in every
residual channel at once (tensions and register marks), so effects at the
same frequency are told apart by their relative amplitude and phase across
channels (../shared/DISCREPANCY.md).

Signatures come from the model, with as few simulations as the physics
allows:

* ``doctor_blade`` and ``cylinder_eccentricity`` (:mod:`.lines`) are, at the
  amplitudes of interest, linear in their amplitude (blade-load gradient,
  runout) and periodic in a kinematic angle (crank angle th_pr n_pr / n_dr, cylinder
  angle th_pr).  One simulation at a reference amplitude gives, per channel,
  the harmonic coefficients of the response in that angle; any amplitude,
  phase and (for the crank) drive ratio then follows without simulating
  (the *surrogate*).  The frequency is fixed by the kinematics for the
  detection (no scan, so Davies' problem does not arise) and refined only when
  the parameters of the chosen effect are estimated.
* ``compensator_span_change`` and ``differential_strain`` are structural
  switches without parameters: one simulation each, no free coefficient.
* ``shaft_compliance`` (press-wide): wind-up is torque / stiffness, so the
  signature is affine in the compliance scale c = K_file / K (two runs).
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
from ..plant import Plant
from ..trim import TrimError
from .channels import ModelRun, slip_resolved

if TYPE_CHECKING:  # pragma: no cover
    from .workflow import FitContext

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


def inert_reason(plant: Plant, effect: str) -> str | None:
    """Why ``effect`` is not in this press's equations whatever the plant file
    says (None: it is).

    On an electronic line shaft there is no line shaft and no cylinder
    gearbox, so ``shaft_compliance`` has nothing to act on; with the phase
    actuator the compensator rolls are held still, so
    ``compensator_span_change`` has no span change to make
    (:class:`regctl.model.PressModel`).  Switching such an effect on changes
    nothing: it can be neither hidden in data nor diagnosed.
    """
    if effect == "shaft_compliance" and plant.electronic:
        return ("an electronic line shaft has no line shaft or cylinder gearbox to wind up "
                "([drive] kind = \"electronic\")")
    if effect == "compensator_span_change" and plant.electronic \
            and plant.drive.actuator == "phase":
        return ("the compensator rolls are held still with the phase actuator "
                "([drive] actuator = \"phase\")")
    return None


def on_units(plant: Plant, effect: str) -> set[int]:
    """Units where ``effect`` is on."""
    return {k for k in range(1, plant.n_units + 1) if plant.effect(effect).at(k)}


def switch_on(plant: Plant, effect: str, units: set[int], **params: Any) -> Plant:
    """``plant`` with ``effect`` also on at ``units`` (and new parameter values)."""
    return plant.with_effect(effect, enabled=True,
                             units=tuple(sorted(on_units(plant, effect) | units)), **params)


def with_unit(plant: Plant, k: int, **changes: Any) -> Plant:
    """``plant`` with parameters of unit ``k`` changed (validated)."""
    units = list(plant.units)
    units[k - 1] = replace(units[k - 1], **changes)
    return replace(plant, units=tuple(units))


def covariance(J: np.ndarray, r: np.ndarray, n_params: int) -> np.ndarray:
    """sigma^2 (J^T J)^-1 with sigma^2 = RSS / (N - p) (whitened units)."""
    dof = max(len(r) - n_params, 1)
    s2 = float(r @ r) / dof
    try:
        return s2 * np.linalg.pinv(J.T @ J)
    except np.linalg.LinAlgError:  # pragma: no cover
        return np.full((J.shape[1], J.shape[1]), np.inf)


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
        return switch_on(plant, self.effect, self.colours)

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
        units = sorted(on_units(plant, self.effect))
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
        cov = covariance(A[:, None], r, 1)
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
def nip_tension_names(plant: Plant, unit: int) -> tuple[str, str]:
    """History names of the web tensions either side of nip ``unit``:
    (entering, leaving) = (T_up, T_dn) of eq 16.

    The web leaving cylinder k is span k's (its first sub-span ``T{k}`` on a
    cooled span: the roller's load cell); the web entering it comes out of
    span k-1, which on a span with a driven cooling roller is the sub-span
    downstream of the roller, ``Td{k-1}``, not the load cell's ``T{k-1}``
    (docs/cooling.md; the model's nip equations use the same).
    """
    k = unit
    cooled = plant.cooling.spans if plant.cooling is not None else ()
    up = f"Td{k - 1}" if (k - 1) in cooled else f"T{k - 1}"
    return up, f"T{k}"


def slip_onset(plant: Plant, history, unit: int, t_lo: float, t_hi: float) -> float:
    """Net nip normal force F_N* [N] below which nip ``unit`` slips somewhere in
    [t_lo, t_hi) of a run without slip (its recorded ``history``).

    The friction needed to keep the impression roll stuck to its cylinder is,
    from eq 16a with r_Im w_Im = r_pr w_pr,
    F_req = (J_Im a_Im + b_Im w_Im) / r_Im - (T_dn - T_up) (:func:`nip_tension_names`);
    the nip holds
    while |F_req| <= mu_s F_N.
    """
    h = history
    u = plant.unit(unit)
    k = unit
    mu_s = plant.effect("web_slip").params.static_friction
    rho = u.cylinder_radius / u.impression_radius
    om_p = h[f"om_p{k}"]
    acc = np.gradient(om_p, h.t)
    up, dn = nip_tension_names(plant, k)
    f_req = (u.impression_inertia * rho * acc + u.impression_damping * rho * om_p) \
        / u.impression_radius - (h[dn] - h[up])
    keep = (h.t >= t_lo) & (h.t < t_hi)
    return float(np.max(np.abs(f_req[keep]))) / mu_s


class WebSlipCandidate(Candidate):
    """Stick-slip of the web at nip k when the nip force is too low for the
    friction the tension transients demand (eq 16-17 and the friction law).

    The friction needed to keep the impression roll stuck is read from the
    current model run, F_req = (J_Im a_Im + b_Im w_Im) / r_Im - (T_dn - T_up)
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
        up, dn = nip_tension_names(ctx.plant, self.unit)
        return h[up] * math.sin(u.wrap_in) + h[dn] * math.sin(u.wrap_out)

    def onset(self, ctx: FitContext) -> float:
        """Net normal force F_N* [N] at which the nip first slips in the record."""
        return slip_onset(ctx.plant, ctx.base.history, self.unit, ctx.t_burn, ctx.t_split)

    def plant_at(self, ctx: FitContext, f_n: float) -> Plant:
        load = float(np.mean(self._load(ctx)))
        return with_unit(switch_on(ctx.plant, "web_slip", {self.unit}), self.unit,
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
                 ("effects.web_slip", "units", sorted(on_units(plant, "web_slip"))),
                 (f"unit {self.unit}", "nip_force", nip)]
        # the step the slip was fitted with travels with the plant, so that
        # every command simulating plant_updated.toml resolves it the same way
        fine = slip_resolved(plant)
        if fine.simulation.max_step != plant.simulation.max_step:
            plant = fine
            edits.append(("simulation", "max_step", fine.simulation.max_step))
        return Estimate(plant, params, edits, amplitude=f_n,
                        notes=[f"fitted on the nonlinear model ({len(cost) + nfev} "
                               "simulations: scan, golden section, least_squares)"])
