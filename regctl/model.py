"""First-principles equations of the rotogravure print section.

This module is the single source of truth of the physics.  It builds CasADi
expressions of the right-hand side ``dx/dt = f(x, w, p)`` of the whole press;
the nonlinear simulator compiles them, the linearisation differentiates them
and the discrepancy workflow fits their parameters.  Nothing else in regctl
writes a model equation.

* ``x`` is the state (drive train, impression rolls, web strains, compensator
  positions, pull-roll drives, running integrals used by eq 1);
* ``w`` the exogenous input held over one record interval (line-speed
  reference, tension set-points, compensator commands, splice);
* ``p`` every numerical parameter, so that compiled code depends only on the
  *structure* (number of units, shaft tree, which effects act where) and can be
  reused when parameter values change.

Equation numbers {n} are those of Seshadri, Pagilla & Lynch, "Modeling and
analysis of rotogravure printing presses" (../shared/seed/).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from .plant import Plant, UnitParams

#: Regularisation of the sign of the doctor-blade relative speed (eq 14a)
#: near standstill only [m/s]; irrelevant at running speeds (>0.1 m/s).
BLADE_SIGN_SPEED = 1e-3


# --------------------------------------------------------------------------
# Parameter vector
# --------------------------------------------------------------------------
class Params:
    """Named scalar parameters as SX symbols with their numeric values."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.values: list[float] = []
        self.syms: list[ca.SX] = []
        self._index: dict[str, int] = {}

    def __call__(self, name: str, value: float) -> ca.SX:
        if name in self._index:
            return self.syms[self._index[name]]
        sym = ca.SX.sym(name)
        self._index[name] = len(self.names)
        self.names.append(name)
        self.values.append(float(value))
        self.syms.append(sym)
        return sym

    def index(self, name: str) -> int:
        return self._index[name]

    def value(self, name: str) -> float:
        return self.values[self._index[name]]

    @property
    def vector(self) -> ca.SX:
        return ca.vertcat(*self.syms)

    @property
    def numeric(self) -> np.ndarray:
        return np.array(self.values, dtype=float)


def _ca_clip(x, lo, hi):
    return ca.fmin(ca.fmax(x, lo), hi)


def splice_fill(position, starts, lengths, *, clip=np.clip) -> list:
    """Fraction of each span filled with a splice's new web, the splice
    being at ``position`` on the web path from nip 1 [m] (``starts`` and
    ``lengths`` from :meth:`PressModel.span_path`).  The simulator's model
    evaluates it on CasADi symbols (``clip`` = fmin/fmax), the linear
    prediction of a splice on arrays."""
    return [clip((position - a) / length, 0.0, 1.0) for a, length in zip(starts, lengths,
                                                                           strict=True)]


# --------------------------------------------------------------------------
# State layout
# --------------------------------------------------------------------------
@dataclass
class Layout:
    """Names and positions of state and input components."""

    states: list[str] = field(default_factory=list)
    inputs: list[str] = field(default_factory=list)

    def add(self, name: str) -> int:
        self.states.append(name)
        return len(self.states) - 1

    def add_input(self, name: str) -> int:
        self.inputs.append(name)
        return len(self.inputs) - 1

    @cached_property
    def index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.states)}

    @cached_property
    def input_index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.inputs)}


def structure_key(plant: Plant) -> tuple:
    """What the compiled code depends on (everything else is a parameter)."""
    eff = plant.effects
    key = (
        plant.n_units,
        tuple(u.parent for u in plant.units),
        tuple((e.id, e.enabled, e.units) for e in eff.values()),
        (plant.registration.compensator, plant.registration.compensator_geometry),
    )
    if plant.cooling is not None:  # appended only when present: old keys (and caches) stand
        key = key + (("cooling", plant.cooling.spans,
                      tuple(plant.cooling.compensator_upstream(plant.unit(j))
                            for j in plant.cooling.spans)),)
    if plant.electronic:  # appended only on an ELS press, likewise
        key = key + (("drive", plant.drive.kind, plant.drive.actuator),)
    return key


class PressModel:
    """The symbolic press model built from a :class:`~regctl.plant.Plant`.

    Attributes
    ----------
    layout : Layout
        State and input names.
    x, w, p : casadi.SX
        Symbolic state, input and parameter vectors.
    rhs : casadi.SX
        ``dx/dt`` (eq 1, 3, 5-17 assembled).
    """

    def __init__(self, plant: Plant):
        self.plant = plant
        self.N = plant.n_units
        self.P = Params()
        self.layout = Layout()
        self.compliant = plant.effect("shaft_compliance").enabled
        # Electronic line shaft (not in the paper): a servo per print cylinder
        # following a virtual master; no line shaft, so never "compliant".
        self.electronic = plant.electronic
        self.phase_actuator = self.electronic and plant.drive.actuator == "phase"
        if self.electronic:
            if plant.servo is None:
                raise ValueError(f"{plant.source}: an electronic line shaft needs its servo "
                                 "parameters (Plant.servo)")
            self.compliant = False
        self.doctor = [plant.effect("doctor_blade").at(k) for k in range(1, self.N + 1)]
        self.slip = [plant.effect("web_slip").at(k) for k in range(1, self.N + 1)]
        self.ecc = [plant.effect("cylinder_eccentricity").at(k) for k in range(1, self.N + 1)]
        self.span_change = [plant.effect("compensator_span_change").at(k)
                            for k in range(1, self.N + 1)]
        if self.phase_actuator:  # the compensator rolls are held still
            self.span_change = [False] * self.N
        self.differential = [plant.effect("differential_strain").at(k)
                             for k in range(1, self.N + 1)]
        #: registration model of colour k at index k - 1 (index 0 unused):
        #: "hybrid" (eq 1's strain difference for the strain carried in, the
        #: compensator by material tracking), "eq1" (eq 1 as printed) or
        #: "material" (exact material tracking; eq 20 to first order)
        self.registration = [registration_model(plant, k) for k in range(1, self.N + 1)]
        #: print spans with a driven cooling roller (issue 26; empty: none)
        self.cooled: tuple[int, ...] = plant.cooling.spans if plant.cooling else ()
        self._build_layout()
        self.x = ca.SX.sym("x", len(self.layout.states))
        self.w = ca.SX.sym("w", len(self.layout.inputs))
        self._build_params()
        self._build_equations()

    # ------------------------------------------------------------------
    def _build_layout(self) -> None:
        L, N = self.layout, self.N
        # ELS: th_m, om_m are the virtual master (no speed-loop integrator)
        for name in ("th_m", "om_m") + (() if self.electronic else ("z_m",)):
            L.add(name)
        for k in range(1, N + 1):
            if self.compliant:
                L.add(f"th_q{k}")
                L.add(f"om_q{k}")
                L.add(f"th_p{k}")
                L.add(f"om_p{k}")
                if self.doctor[k - 1]:
                    L.add(f"th_d{k}")
                    L.add(f"om_d{k}")
            if self.electronic:  # cylinder on its own servo, crank on the cylinder
                L.add(f"th_p{k}")
                L.add(f"om_p{k}")
                L.add(f"z_p{k}")
                if self.doctor[k - 1]:
                    L.add(f"th_d{k}")
                    L.add(f"om_d{k}")
            L.add(f"th_i{k}")
            if self.slip[k - 1]:
                L.add(f"om_i{k}")
                L.add(f"stuck{k}")
        for j in range(N + 1):
            L.add(f"eps{j}")
        for k in range(2, N + 1):
            L.add(f"dl{k}")
        for name in ("vp3", "z3", "vp4", "z4"):
            L.add(name)
        for k in range(2, N + 1):
            mode = self.registration[k - 1]
            if mode in ("hybrid", "eq1"):
                L.add(f"Ic{k}")
            if mode == "hybrid":
                L.add(f"epsC{k}")
            if mode == "material":
                L.add(f"Mt{k}")
        for name in ("v_ref", "a_ref", "T0_ref", "TN_ref", "splice_at", "splice_depth"):
            L.add_input(name)
        for k in range(2, N + 1):
            L.add_input(f"u{k}")
        # relative change of each span's web compliance 1/E (0: the plant's
        # web); the linear plants' input for a splice, whose fill of each span
        # the linear prediction gives (splice_fill)
        for j in range(N + 1):
            L.add_input(f"dC{j}")
        if self.electronic:
            # ELS noise (simulator only; zero in the linear plants): the virtual
            # master's angle jitter at the cylinders [rad] and each cylinder
            # encoder's quantisation error [rad]
            L.add_input("jit")
            for k in range(1, N + 1):
                L.add_input(f"enc{k}")
        self._cooling_layout()

    def _cooling_layout(self) -> None:
        """States and inputs of the driven cooling rollers (after all others,
        so that a press without them keeps its layout)."""
        L = self.layout
        for j in self.cooled:
            L.add(f"epsd{j}")  # strain of the sub-span roller -> cylinder j+1
            L.add(f"omc{j}")  # roller speed [rad/s], positive in the web direction
            L.add(f"zwc{j}")  # speed-loop integrator of the roller drive
            L.add(f"ztc{j}")  # tension-loop integrator (load cell on the sub-span eps{j})
        for j in self.cooled:
            L.add_input(f"Tc_trim{j}")  # tension set-point trim [N]
            L.add_input(f"tauc_trim{j}")  # torque trim [N m] added to the speed loop's

    def xs(self, name: str) -> ca.SX:
        return self.x[self.layout.index[name]]

    def ws(self, name: str) -> ca.SX:
        return self.w[self.layout.input_index[name]]

    # ------------------------------------------------------------------
    def _build_params(self) -> None:
        pl, P = self.plant, self.P
        self.EA = P("web.EA", pl.web.stiffness)
        self.m = {
            "J": P("motor.inertia", pl.motor.inertia),
            "b": P("motor.damping", pl.motor.damping),
            "tau_max": P("motor.torque_limit", pl.motor.torque_limit),
        }
        kp, ki, jff = self.motor_gains()
        self.m["kp"] = P("motor.kp", kp)
        self.m["ki"] = P("motor.ki", ki)
        self.m["Jff"] = P("motor.Jff", jff)
        pr = pl.pull_rolls
        vnom = pl.line.nominal_speed
        self.pull = {
            "l0": P("pull.infeed_span_length", pr.infeed_span_length),
            "lN": P("pull.exit_span_length", pr.exit_span_length),
            "tau": P("pull.drive_time_constant", pr.drive_time_constant),
            # Tension PI: proportional gain sets crossover at the tension
            # bandwidth, integral zero cancels the span pole V/l (documented in
            # docs of the plant file).
            "kp3": P("pull.kp3", pr.tension_bandwidth * pr.infeed_span_length / pl.web.stiffness),
            "ki3": P("pull.ki3", pr.tension_bandwidth * vnom / pl.web.stiffness),
            "kp4": P("pull.kp4", pr.tension_bandwidth * pr.exit_span_length / pl.web.stiffness),
            "ki4": P("pull.ki4", pr.tension_bandwidth * vnom / pl.web.stiffness),
            "Tu": P("line.upstream_tension", pl.line.upstream_tension),
        }
        self.u = []
        for unit in pl.units:
            self.u.append(self._unit_params(unit))
        db = pl.effect("doctor_blade").params
        self.db = {
            "r": P("doctor.crank_radius", db.crank_radius),
            "l": P("doctor.rod_length", db.rod_length),
            "M": P("doctor.mass", db.mass),
            "J": P("doctor.crank_inertia", db.crank_inertia),
            "K": P("doctor.crank_gearbox_stiffness", db.crank_gearbox_stiffness),
            "b": P("doctor.slide_damping", db.slide_damping),
            "FD": P("doctor.blade_load", db.blade_load),
            "gamma": P("doctor.contact_angle", db.contact_angle),
            "mu": P("doctor.blade_friction", db.blade_friction),
            "Fv": P("doctor.blade_viscous", db.blade_viscous),
            "kappa": P("doctor.load_gradient", db.load_gradient),
        }
        ws = pl.effect("web_slip").params
        self.ws_p = {
            "mus": P("slip.static_friction", ws.static_friction),
            "mud": P("slip.dynamic_friction", ws.dynamic_friction),
            "Fvw": P("slip.viscous_friction", ws.viscous_friction),
            "vstick": P("slip.stick_velocity", ws.stick_velocity),
        }
        ec = pl.effect("cylinder_eccentricity").params
        self.ec = {"a": P("ecc.runout", ec.runout), "phi": P("ecc.phase", ec.phase)}
        self.cool = {j: self._cooling_params(j) for j in self.cooled}
        if self.electronic:
            self.servo = [self._servo_params(k) for k in range(1, self.N + 1)]
            self.w_master = P("motor.speed_bandwidth", pl.motor.speed_bandwidth)
        self.p = self.P.vector

    def _servo_params(self, k: int) -> dict[str, ca.SX]:
        """Position-loop gains and torque limit of cylinder k's servo (ELS)."""
        P = self.P
        kv, kx, ki, j = self.servo_gains(k)
        return {"J": P(f"servo{k}.inertia", j), "kv": P(f"servo{k}.kv", kv),
                "kx": P(f"servo{k}.kx", kx), "ki": P(f"servo{k}.ki", ki),
                "tau_max": P("servo.torque_limit", self.plant.servo.torque_limit)}

    def servo_gains(self, k: int) -> tuple[float, float, float, float]:
        """Position-loop gains of cylinder k's servo on an electronic line shaft.

        Not in the paper.  The servo drives the cylinder directly; with the
        impression roll stuck its inertia is J = J_pr + J_Im (r_pr / r_Im)^2
        (eq 16a reflected, as :meth:`motor_gains` does for the line shaft).
        The loop is a PID on the angle error e = th_ref - th with
        acceleration feed-forward,
        tau = J [a_ref + kv e' + kx e + ki integral(e)], tuned for a triple
        real closed-loop pole at -wb (wb = ``position_bandwidth``):
        kv = 3 wb, kx = 3 wb^2, ki = wb^3.

        Returns
        -------
        tuple of float
            ``(kv [1/s], kx [1/s^2], ki [1/s^3], J [kg m^2])``.
        """
        u = self.plant.unit(k)
        rho = u.cylinder_radius / u.impression_radius
        j = u.cylinder_inertia + u.impression_inertia * rho**2
        wb = self.plant.servo.position_bandwidth
        return 3.0 * wb, 3.0 * wb**2, wb**3, j

    def _unit_params(self, u: UnitParams) -> dict[str, ca.SX]:
        P, k = self.P, u.number
        return {
            "Jq": P(f"u{k}.station_inertia", u.station_inertia),
            "bq": P(f"u{k}.station_damping", u.station_damping),
            "K": P(f"u{k}.shaft_stiffness", u.shaft_stiffness),
            "n": P(f"u{k}.gear_ratio", u.gear_ratio),
            "Kgr": P(f"u{k}.gearbox_stiffness", u.gearbox_stiffness),
            "r": P(f"u{k}.cylinder_radius", u.cylinder_radius),
            "Jp": P(f"u{k}.cylinder_inertia", u.cylinder_inertia),
            "bp": P(f"u{k}.cylinder_damping", u.cylinder_damping),
            "ri": P(f"u{k}.impression_radius", u.impression_radius),
            "Ji": P(f"u{k}.impression_inertia", u.impression_inertia),
            "bi": P(f"u{k}.impression_damping", u.impression_damping),
            "Fni": P(f"u{k}.nip_force", u.nip_force),
            "b1": P(f"u{k}.wrap_in", u.wrap_in),
            "b2": P(f"u{k}.wrap_out", u.wrap_out),
            "l": P(f"u{k}.span_length", u.span_length),
            "frac": P(f"u{k}.compensator_fraction", u.compensator_fraction),
            "stroke": P(f"u{k}.compensator_stroke", u.compensator_stroke),
            "rate": P(f"u{k}.compensator_rate", u.compensator_rate),
            "wc": P(f"u{k}.compensator_bandwidth", u.compensator_bandwidth),
            "ndr": P(f"u{k}.crank_gear_ratio", u.crank_gear_ratio),
            "phd": P(f"u{k}.crank_phase", u.crank_phase),
        }

    def _cooling_params(self, j: int) -> dict[str, ca.SX]:
        """Parameters of the cooling roller in print span ``j`` and its loops.

        Speed loop: PI on the roller speed tuned like the motor's
        (:meth:`motor_gains`) on the roller's inertia, kp = J wb,
        ki = J wb^2 / 4, with viscous and acceleration feed-forward.
        Tension loop: PI trimming the roller's surface-speed reference,
        tuned like the pull-roll loops: kp = w_T l_a / EA puts the crossover
        at the tension bandwidth w_T, ki = w_T V / EA cancels the sub-span's
        pole V / l_a (l_a = position x l_j, the load-cell sub-span).
        """
        pl, P = self.plant, self.P
        c = pl.cooling.params
        ea, vnom = pl.web.stiffness, pl.line.nominal_speed
        l_a = c.position * pl.unit(j).span_length
        wb, wt = c.speed_bandwidth, c.tension_bandwidth
        return {
            "pos": P("cool.position", c.position),
            "r": P("cool.radius", c.radius),
            "J": P("cool.inertia", c.inertia),
            "b": P("cool.damping", c.damping),
            "tau_max": P("cool.torque_limit", c.torque_limit),
            "kpw": P("cool.kpw", c.inertia * wb),
            "kiw": P("cool.kiw", c.inertia * wb * wb / 4.0),
            "kpT": P(f"cool{j}.kpT", wt * l_a / ea),
            "kiT": P(f"cool{j}.kiT", wt * vnom / ea),
            # set-point: the nominal print-span tension (the infeed's, which
            # every print span carries at steady state)
            "Tset": P("cool.tension", pl.line.infeed_tension),
        }

    def span_strain_name(self, j: int) -> str:
        """Output holding the strain of span ``j`` as the registration sees it
        along the path from cylinder j to j+1: ``eps{j}``, or for a cooled
        span ``epsE{j}``, the uniform strain that puts the same unstrained web
        into the span as its two sub-spans, L / (1 + epsE) = l_a / (1 + eps_a)
        + l_b / (1 + eps_b)."""
        return f"epsE{j}" if j in self.cooled else f"eps{j}"

    def inflow_strain_name(self, j: int) -> str:
        """Output holding the strain the web carries out of span ``j`` onto
        cylinder j+1 (eq 3's inflow of the next span): ``eps{j}``, or
        ``epsd{j}`` (the sub-span downstream of the roller) for a cooled span."""
        return f"epsd{j}" if j in self.cooled else f"eps{j}"

    def motor_gains(self) -> tuple[float, float, float]:
        """Speed-loop PI gains from the total inertia seen by the motor.

        The loop is tuned on the rigid line: kp = J_tot wb, ki = kp wb / 4
        (a double real pole near wb/2), with J_tot the motor-side inertia of
        everything the shaft drives (eq 5 reflected through n_pr).
        """
        pl = self.plant
        jt = pl.motor.inertia
        for u in pl.units:
            rho = u.cylinder_radius / u.impression_radius
            j_cyl = u.cylinder_inertia + u.impression_inertia * rho**2
            jt += u.station_inertia + j_cyl / u.gear_ratio**2
        wb = pl.motor.speed_bandwidth
        return jt * wb, jt * wb * wb / 4.0, jt

    # ------------------------------------------------------------------
    def span_path(self, numeric: bool = False) -> tuple[list, list]:
        """Entry of each span 0..N on the web path, measured from nip 1 [m]
        (span 0, the infeed, enters at -l_0), and its length: symbols of
        the model's parameters, or their values with ``numeric``."""
        names = (["pull.infeed_span_length"] + [f"u{j}.span_length" for j in range(1, self.N)]
                 + ["pull.exit_span_length"])
        P = self.P
        lengths = [P.value(n) if numeric else P.syms[P.index(n)] for n in names]
        starts = [-lengths[0]]
        for length in lengths[:-1]:
            starts.append(starts[-1] + length)
        return starts, lengths

    def _build_equations(self) -> None:  # noqa: C901 - one equation set
        N, u, db = self.N, self.u, self.db
        xs, ws = self.xs, self.ws
        dx: dict[str, ca.SX] = {}
        alg: dict[str, ca.SX] = {}

        v_ref, a_ref = ws("v_ref"), ws("a_ref")
        # Reference shaft speed: surface speed v_ref at cylinder 1.
        om_ref = v_ref * u[0]["n"] / u[0]["r"]
        dom_ref = a_ref * u[0]["n"] / u[0]["r"]

        # ---- web strain and tension (eq 3, 4: T = E A eps) --------------
        eps = [xs(f"eps{j}") for j in range(N + 1)]
        # Splice: new web of modulus E (1 - depth) enters span 0 and is carried
        # downstream with the web travel through nip 1 (S_1).  chi_j is the
        # fraction of span j already filled with the new web.
        S1 = u[0]["ri"] * xs("th_i1")
        chi = splice_fill(S1 - ws("splice_at"), *self.span_path(), clip=_ca_clip)
        T = [self.EA * (1 - ws("splice_depth") * chi[j]) * eps[j] / (1 + ws(f"dC{j}"))
             for j in range(N + 1)]
        alg.update({f"T{j}": T[j] for j in range(N + 1)})
        # tension and strain the web carries onto each cylinder (a cooled
        # span's sub-span downstream of its roller; else the span's own)
        T_in, eps_in = list(T), list(eps)
        for j in self.cooled:
            T_in[j], eps_in[j] = self._cooled_tension(j, chi[j], alg)

        # ---- compensator position servo with stroke and rate limits -------
        ddl = {}
        for k in range(2, N + 1):
            p = u[k - 2]  # the compensator of colour k sits in span k-1
            cmd = ca.fmin(ca.fmax(ws(f"u{k}"), -p["stroke"]), p["stroke"])
            rate = p["wc"] * (cmd - xs(f"dl{k}"))
            ddl[k] = ca.fmin(ca.fmax(rate, -p["rate"]), p["rate"])
            dx[f"dl{k}"] = ddl[k]
        # With the phase actuator (ELS) dl_k is the phase correction in metres
        # of cylinder k's surface (its servo reference, _els_drive); the
        # compensator roll of span k-1 is held still, so the spans (eq 3) and
        # the registration's span terms see no length change.
        dl_span = {k: (0 if self.phase_actuator else xs(f"dl{k}")) for k in range(2, N + 1)}
        ddl_span = {k: (0 if self.phase_actuator else ddl[k]) for k in range(2, N + 1)}

        # ---- drive train: bodies, springs, forces (eq 5, 6, 9-17) --------
        # Each body b has inertia J_b(q) and "external" torque Q_b (everything
        # but the compliant shaft/gearbox springs).  Compliant: J q'' = Q +
        # spring torques.  Rigid (shaft_compliance off): every body is slaved
        # to the motor angle, q_b = th_m / n_b + c_b, and Lagrange's equation
        # for the single coordinate is sum(J_b/n_b^2) th_m'' = sum(Q_b/n_b).
        th_m, om_m = xs("th_m"), xs("om_m")
        V = []  # web speed at each print cylinder (impression-roll surface)
        bodies = []  # (name_of_velocity_state, J, Q, ratio_to_motor)
        if not self.electronic:
            # Speed loop of the print-section motor (eq 10 input tau_m).
            err = om_ref - om_m
            tau_raw = self.m["Jff"] * dom_ref + self.m["kp"] * err + self.m["ki"] * xs("z_m")
            tau_m = ca.fmin(ca.fmax(tau_raw, -self.m["tau_max"]), self.m["tau_max"])
            saturated = ca.fabs(tau_raw) > self.m["tau_max"]
            dx["z_m"] = ca.if_else(saturated, 0, err)  # conditional integration
            alg["tau_m"] = tau_m
            Q_m = tau_m - self.m["b"] * om_m
            bodies.append(("om_m", self.m["J"], Q_m, 1.0))
        self.alg_F_req = {}
        for k in range(1, N + 1):
            p = u[k - 1]
            if self.compliant:
                om_q = xs(f"om_q{k}")
                th_p, om_p = xs(f"th_p{k}"), xs(f"om_p{k}")
            else:
                om_q = om_m
                th_p, om_p = th_m / p["n"], om_m / p["n"]
            if self.electronic:  # ELS: the cylinder's own angle and speed
                th_p, om_p = xs(f"th_p{k}"), xs(f"om_p{k}")
            # Cylinder surface radius; eccentricity: R = r + a cos(th + phi).
            if self.ecc[k - 1]:
                R = p["r"] + self.ec["a"] * ca.cos(th_p + self.ec["phi"])
                dR = -self.ec["a"] * ca.sin(th_p + self.ec["phi"])
            else:
                R, dR = p["r"], 0
            rho, drho = R / p["ri"], dR / p["ri"]
            T_up, T_dn = T_in[k - 1], T[k]
            # eq 16b-c: tension differential and net normal force on the nip.
            F_t = T_dn - T_up
            F_N = ca.fmax(p["Fni"] - (T_up * ca.sin(p["b1"]) + T_dn * ca.sin(p["b2"])), 0)
            alg[f"FN{k}"] = F_N

            # ---- doctor blade (eq 7, 12-15) ----------------------------
            Q_p = -p["bp"] * om_p
            if self.doctor[k - 1]:
                if self.compliant:
                    th_d, om_d = xs(f"th_d{k}"), xs(f"om_d{k}")
                else:
                    th_d, om_d = th_m / p["ndr"] + p["phd"], om_m / p["ndr"]
                if self.electronic:  # ELS: the crank on its own gearbox spring
                    th_d, om_d = xs(f"th_d{k}"), xs(f"om_d{k}")
                r, lr = db["r"], db["l"]
                s, c = ca.sin(th_d), ca.cos(th_d)
                D = ca.sqrt(lr**2 - r**2 * s**2)
                g = r * s + r**2 * s * c / D  # eq 13
                dg = r * c + r**2 * ((c**2 - s**2) / D + r**2 * s**2 * c**2 / D**3)
                f, df = g**2, 2 * g * dg  # eq 13: f = g^2
                x_blade = r * c + D  # slider position; eq 7 is its derivative
                xdot = -g * om_d  # eq 7 / 14b
                v_s = R * om_p  # eq 14b
                v_r = ca.sqrt(v_s**2 + xdot**2)  # eq 14a
                # Blade load; load_gradient models a blade whose contact load
                # changes along its traverse (an "improper configuration").
                F_D = db["FD"] * (1 + db["kappa"] * (x_blade - lr))
                F_c = db["mu"] * ca.cos(db["gamma"]) * F_D  # after eq 17a
                F = F_c * v_r / ca.sqrt(v_r**2 + BLADE_SIGN_SPEED**2) + db["Fv"] * v_r  # eq 14a
                v_r_safe = ca.fmax(v_r, 1e-12)
                F_pr = F * v_s / v_r_safe  # eq 15a
                F_dr = F * xdot / v_r_safe  # eq 15a
                Q_p = Q_p - p["r"] * F_pr  # eq 11a / 17a
                J_eq = db["M"] * f + db["J"]  # eq 12
                W = 0.5 * db["M"] * df * om_d**2  # eq 12
                # Generalised forces of blade friction and slide damping on
                # the crank, from virtual work with dx = -g dth (eq 7).  (The
                # paper's eq 12 prints these with signs that would feed energy
                # in; the dissipative signs are used here.)
                Q_d = -W + F_dr * g - db["b"] * g**2 * om_d
                alg[f"Fpr{k}"] = F_pr
                alg[f"xb{k}"] = x_blade
                alg[f"Qd{k}"] = Q_d  # generalised force on the crank, springs excluded
                alg[f"Jd{k}"] = J_eq
            # ---- impression roll and web slip (eq 16-17) -----------------
            if self.slip[k - 1]:
                om_i, stuck = xs(f"om_i{k}"), xs(f"stuck{k}")
            else:
                om_i, stuck = rho * om_p, 1
            dv = R * om_p - p["ri"] * om_i  # eq 16c
            # Stuck: roll and cylinder move together (r_Im om_Im = R om_pr);
            # the friction is whatever keeps them so.  Slipping: Coulomb plus
            # viscous (friction law after eq 17a).
            J_pe = p["Jp"] + stuck * p["Ji"] * rho**2
            Q_pe = Q_p + stuck * (-rho * (p["Ji"] * drho * om_p**2 + p["bi"] * om_i) + R * F_t)
            if self.slip[k - 1]:
                F_slip = self.ws_p["mud"] * F_N * ca.sign(dv) + self.ws_p["Fvw"] * dv
                Q_pe = Q_pe - (1 - stuck) * R * F_slip
            alg[f"dv{k}"] = dv
            V.append(p["ri"] * om_i)  # eq 18: web speed is the roll's surface
            bodies.append((f"om_p{k}", J_pe, Q_pe, p["n"]))
            if self.doctor[k - 1]:
                bodies.append((f"om_d{k}", J_eq, Q_d, p["ndr"]))
            if self.compliant:
                bodies.append((f"om_q{k}", p["Jq"], -p["bq"] * om_q, 1.0))
            # stash what the slip logic needs
            self.alg_F_req[k] = (rho, drho, om_p, om_i, F_t, F_N, R)

        # ---- accelerations ----------------------------------------------
        acc: dict[str, ca.SX] = {}
        if self.electronic:
            self._els_drive(bodies, acc, dx, alg, om_ref, dom_ref, ddl)
        elif self.compliant:
            spring = {b[0]: 0 for b in bodies}
            th = {"om_m": th_m}
            for k in range(1, N + 1):
                th[f"om_q{k}"] = xs(f"th_q{k}")
            for k in range(1, N + 1):
                p = u[k - 1]
                up = self.plant.unit(k).parent
                parent = "om_m" if up == 0 else f"om_q{up}"
                # shaft segment (eq 6, first lines)
                tq = p["K"] * (th[parent] - th[f"om_q{k}"])
                spring[f"om_q{k}"] += tq
                spring[parent] -= tq
                # gearbox to the print cylinder (eq 6, K_gr terms)
                tg = p["Kgr"] * (xs(f"th_q{k}") / p["n"] - xs(f"th_p{k}"))
                spring[f"om_p{k}"] += tg
                spring[f"om_q{k}"] -= tg / p["n"]
                if self.doctor[k - 1]:
                    td = db["K"] * (xs(f"th_q{k}") / p["ndr"] + p["phd"] - xs(f"th_d{k}"))
                    spring[f"om_d{k}"] += td
                    spring[f"om_q{k}"] -= td / p["ndr"]
                    alg[f"tau_d{k}"] = td
                alg[f"tau_gr{k}"] = tg
                alg[f"tau_sh{k}"] = tq
            for name, J, Q, _ in bodies:
                acc[name] = (Q + spring[name]) / J  # eq 9 for each coordinate
            dx["th_m"], dx["om_m"] = om_m, acc["om_m"]
            for k in range(1, N + 1):
                dx[f"th_q{k}"], dx[f"om_q{k}"] = xs(f"om_q{k}"), acc[f"om_q{k}"]
                dx[f"th_p{k}"], dx[f"om_p{k}"] = xs(f"om_p{k}"), acc[f"om_p{k}"]
                if self.doctor[k - 1]:
                    dx[f"th_d{k}"], dx[f"om_d{k}"] = xs(f"om_d{k}"), acc[f"om_d{k}"]
        else:
            Jtot = sum(J / n**2 for _, J, _, n in bodies)
            Qtot = sum(Q / n for _, _, Q, n in bodies)
            a_m = Qtot / Jtot
            dx["th_m"], dx["om_m"] = om_m, a_m
            for k in range(1, N + 1):
                acc[f"om_p{k}"] = a_m / u[k - 1]["n"]

        # ---- impression rolls ------------------------------------------
        for k in range(1, N + 1):
            p = u[k - 1]
            rho, drho, om_p, om_i, F_t, F_N, R = self.alg_F_req[k]
            a_p = acc[f"om_p{k}"]
            a_i_stuck = rho * a_p + drho * om_p**2
            # friction needed to keep the roll stuck (from eq 16a)
            F_req = (p["Ji"] * a_i_stuck + p["bi"] * om_i) / p["ri"] - F_t
            alg[f"Freq{k}"] = F_req
            dx[f"th_i{k}"] = om_i
            if self.slip[k - 1]:
                stuck = xs(f"stuck{k}")
                dv = alg[f"dv{k}"]
                F_slip = self.ws_p["mud"] * F_N * ca.sign(dv) + self.ws_p["Fvw"] * dv
                a_i_slip = (p["ri"] * (F_t + F_slip) - p["bi"] * om_i) / p["Ji"]  # eq 16a
                dx[f"om_i{k}"] = stuck * a_i_stuck + (1 - stuck) * a_i_slip
                dx[f"stuck{k}"] = 0
                alg[f"Fcap{k}"] = self.ws_p["mus"] * F_N

        # ---- web spans (eq 3, large-strain form) ----------------------
        vp3, vp4 = xs("vp3"), xs("vp4")
        eps_u = self.pull["Tu"] / self.EA
        l0, lN = self.pull["l0"], self.pull["lN"]
        dx["eps0"] = (1 + eps[0]) / l0 * (V[0] - vp3 * (1 + eps[0]) / (1 + eps_u))
        span_len = {}
        for j in range(1, N):
            L = u[j - 1]["l"] + dl_span[j + 1]
            span_len[j] = L
            if j in self.cooled:  # two sub-spans and the roller (_cooled_span)
                self._cooled_span(j, V, ddl_span[j + 1], eps_in[j - 1], T, dx, alg)
                continue
            dx[f"eps{j}"] = (1 + eps[j]) / L * (
                V[j] + ddl_span[j + 1] - V[j - 1] * (1 + eps[j]) / (1 + eps_in[j - 1])
            )  # eq 3
        dx[f"eps{N}"] = (1 + eps[N]) / lN * (vp4 - V[N - 1] * (1 + eps[N]) / (1 + eps_in[N - 1]))

        # ---- pull rolls 3 and 4: speed drives trimmed by tension PI -----
        e3 = T[0] - ws("T0_ref")
        e4 = T[N] - ws("TN_ref")
        dx["z3"], dx["z4"] = e3, e4
        # The speed reference carries acceleration feed-forward (tau a_ref) so
        # that a drive with lag tau tracks a line-speed ramp without error.
        v_ff = v_ref + self.pull["tau"] * a_ref
        vp3_cmd = v_ff + self.pull["kp3"] * e3 + self.pull["ki3"] * xs("z3")
        vp4_cmd = v_ff - self.pull["kp4"] * e4 - self.pull["ki4"] * xs("z4")
        dx["vp3"] = (vp3_cmd - vp3) / self.pull["tau"]
        dx["vp4"] = (vp4_cmd - vp4) / self.pull["tau"]

        # ---- running integrals for the registration error (eq 1, 20) ----
        # (regctl.registration forms e_k from them; docs/registration-model.md)
        for k in range(2, N + 1):
            j = k - 1  # upstream cylinder; the compensator of colour k sits in span j
            mode = self.registration[k - 1]
            if mode == "hybrid":
                # The compensator's own strain in span j: eq 3 driven by its
                # rate alone, relaxing as the nips exchange web (rate V/L):
                #   eps_C' = [(1 + eps_j) dl' - V_k eps_C] / (l + dl).
                # Its register effect is material tracking's, -(dl - L eps_C)
                # (registration.py); eq 1's strain difference sees the rest.
                if j in self.cooled:  # the sub-span holding the compensator
                    dx[f"epsC{k}"] = self._cooled_epsC(j, k, ddl_span[k], V, alg)
                    eps_bar = alg[f"epsE{j}"] - xs(f"epsC{k}") - eps_in[j - 1]
                else:
                    dx[f"epsC{k}"] = ((1 + eps[j]) * ddl_span[k] - V[j] * xs(f"epsC{k}")
                                      ) / span_len[j]
                    eps_bar = eps[j] - xs(f"epsC{k}") - eps_in[j - 1]
                dx[f"Ic{k}"] = V[j - 1] / (1 + eps_bar)  # integrand of eq 1
            elif mode == "eq1":
                # strain difference around cylinder j (a cooled span: its
                # strain along the path, epsE)
                eps_bar = (alg[f"epsE{j}"] if j in self.cooled else eps[j]) - eps_in[j - 1]
                dx[f"Ic{k}"] = V[j - 1] / (1 + eps_bar)  # integrand of eq 1
            else:
                # material through nip j, counted unstrained: the web on roll j
                # carries the strain of the span upstream of it (eq 3's inflow)
                dx[f"Mt{k}"] = V[j - 1] / (1 + eps_in[j - 1])

        # ---- algebraic outputs used by the registration and the CSV ----
        for k in range(1, N + 1):
            p = u[k - 1]
            if self.compliant or self.electronic:
                th_p = xs(f"th_p{k}")
                alg[f"om_p{k}"] = xs(f"om_p{k}")
            else:
                th_p = th_m / p["n"]
                alg[f"om_p{k}"] = om_m / p["n"]
            # Surface arc of cylinder k minus that of the nominal synchronous
            # motion, i.e. of a rigid line shaft turning with the motor: the
            # theta of eq 1 is a position *deviation* (wind-up, runout), so a
            # rigid line has none and common-mode speed changes of the whole
            # line are carried by the material-coordinate tau_1 instead.
            arc = p["r"] * (th_p - th_m / p["n"])
            if self.ecc[k - 1]:
                arc = arc + self.ec["a"] * ca.sin(th_p + self.ec["phi"])
            alg[f"arc{k}"] = arc
            # surface arc and speed of the rigid synchronous motion (eq 1's
            # nominal web travel; material tracking's cylinder positions)
            alg[f"Anom{k}"] = p["r"] * th_m / p["n"]
            alg[f"Vnom{k}"] = p["r"] * om_m / p["n"]
            alg[f"th_p{k}"] = th_p
            alg[f"V{k}"] = V[k - 1]
            alg[f"S{k}"] = p["ri"] * xs(f"th_i{k}")
        both_legs = self.plant.registration.compensator_geometry == "both_legs"
        for k in range(2, N + 1):
            alg[f"L{k}"] = u[k - 2]["l"] + dl_span[k]
            # path from the compensator to cylinder k: fixed, as the paper
            # takes it (the roll lengthens the leg upstream of it by dl), or
            # (1 - f) l + dl/2 for a dancer-type roll lengthening both legs
            alg[f"Ldown{k}"] = ((1 - u[k - 2]["frac"]) * u[k - 2]["l"]
                                + (0.5 if both_legs else 0.0) * dl_span[k])
            alg[f"ddl{k}"] = ddl[k]
        alg["vp3"], alg["vp4"] = vp3, vp4
        for name in self.layout.states:  # states the registration/CSV read directly
            if name.rstrip("0123456789") in ("eps", "dl", "Ic", "epsC", "Mt", "stuck", "epsd"):
                alg[name] = xs(name)

        missing = [s for s in self.layout.states if s not in dx]
        if missing:  # pragma: no cover - a bug in the layout
            raise RuntimeError(f"no equation for states {missing}")
        self.rhs = ca.vertcat(*[dx[s] for s in self.layout.states])
        self.alg = alg
        self.output_names = sorted(alg)

    def _els_drive(self, bodies: list, acc: dict, dx: dict, alg: dict, om_ref: ca.SX,
                   dom_ref: ca.SX, ddl: dict) -> None:
        """Drive train of an electronic line shaft (ELS; not in the paper).

        New equations (the paper's press has one mechanical line shaft):

        * virtual master: an ideal axis, th_m' = om_m,
          om_m' = om_ref' + w_m (om_ref - om_m), following the line-speed
          reference (w_m = ``[motor] speed_bandwidth``; the master has no
          inertia and no load);
        * servo of cylinder k, reference th_ref = th_m / n_k + jit (+ dl_k / r_k
          with the phase actuator), measured angle th_p + enc_k:
          tau_k = sat(J_k [th_ref'' + kv e' + kx e + ki z_k]), z_k' = e (held
          while saturated), e = th_ref - th_meas (:meth:`servo_gains`);
        * each body: J_b th_b'' = Q_b + spring and servo torques (eq 9 as in
          the compliant line shaft, with the cylinder's servo in place of its
          gearbox spring);
        * doctor-blade crank driven from its own cylinder through the crank
          gearbox: tau_d = K_dr (th_p n_pr / n_dr + phi_d - th_d), reacting
          -tau_d n_pr / n_dr on the cylinder (the crank turns n_pr / n_dr per
          cylinder turn, as on the line shaft: same crank frequency).

        Every other equation (eq 3, 7, 12-17, 1/20) is the mechanical press's.
        """
        N, u, db, xs, ws = self.N, self.u, self.db, self.xs, self.ws
        th_m, om_m = xs("th_m"), xs("om_m")
        w_m = self.w_master
        dom_m = dom_ref + w_m * (om_ref - om_m)
        dx["th_m"], dx["om_m"] = om_m, dom_m
        spring = {b[0]: 0 for b in bodies}
        tau_master = 0
        for k in range(1, N + 1):
            p, s = u[k - 1], self.servo[k - 1]
            th_r = th_m / p["n"] + ws("jit")
            om_r, a_r = om_m / p["n"], dom_m / p["n"]
            if self.phase_actuator and k >= 2:
                # phase offset dl_k / r_k: a lasting dl shifts the register by
                # -dl, as the compensator does (registration.py's sign)
                th_r = th_r + xs(f"dl{k}") / p["r"]
                om_r = om_r + ddl[k] / p["r"]
            e = th_r - (xs(f"th_p{k}") + ws(f"enc{k}"))
            tau_raw = s["J"] * (a_r + s["kv"] * (om_r - xs(f"om_p{k}")) + s["kx"] * e
                                + s["ki"] * xs(f"z_p{k}"))
            tau = ca.fmin(ca.fmax(tau_raw, -s["tau_max"]), s["tau_max"])
            dx[f"z_p{k}"] = ca.if_else(ca.fabs(tau_raw) > s["tau_max"], 0, e)
            alg[f"tau_s{k}"] = tau
            spring[f"om_p{k}"] += tau
            tau_master += tau / p["n"]  # power-equivalent torque on the master
            if self.doctor[k - 1]:
                td = db["K"] * (xs(f"th_p{k}") * p["n"] / p["ndr"] + p["phd"] - xs(f"th_d{k}"))
                spring[f"om_d{k}"] += td
                spring[f"om_p{k}"] -= td * p["n"] / p["ndr"]
                alg[f"tau_d{k}"] = td
        # tau_m: the servos' total torque referred to the master axis (their
        # power over the master speed), what one line-shaft motor would give
        alg["tau_m"] = tau_master
        for name, J, Q, _ in bodies:
            acc[name] = (Q + spring[name]) / J
        for k in range(1, N + 1):
            dx[f"th_p{k}"], dx[f"om_p{k}"] = xs(f"om_p{k}"), acc[f"om_p{k}"]
            if self.doctor[k - 1]:
                dx[f"th_d{k}"], dx[f"om_d{k}"] = xs(f"om_d{k}"), acc[f"om_d{k}"]

    # ------------------------------------------------------------------
    # Driven cooling rollers (issue 26).  The roller in print span j splits
    # it into sub-span a (cylinder j -> roller; state eps{j}, tension T{j},
    # the load cell) and sub-span b (roller -> cylinder j+1; epsd{j}, Td{j}).
    # The compensator of colour j+1 lengthens the sub-span it sits in.
    # ------------------------------------------------------------------
    def _cooled_lengths(self, j: int) -> tuple[ca.SX, ca.SX, bool]:
        """Lengths of sub-spans a and b of span ``j`` and whether the
        compensator (whose dl lengthens its sub-span) is in a."""
        c, p = self.cool[j], self.u[j - 1]
        upstream = self.plant.cooling.compensator_upstream(self.plant.unit(j))
        # with the ELS phase actuator dl is a phase offset, not a path length
        dl = 0 if self.phase_actuator else self.xs(f"dl{j + 1}")
        l_a = c["pos"] * p["l"] + (dl if upstream else 0)
        l_b = (1 - c["pos"]) * p["l"] + (0 if upstream else dl)
        return l_a, l_b, upstream

    def _cooled_tension(self, j: int, chi_j: ca.SX, alg: dict) -> tuple[ca.SX, ca.SX]:
        """Tension and strain of sub-span b (eq 4), with the splice fill of
        each sub-span from the fill ``chi_j`` of the whole span."""
        pos = self.cool[j]["pos"]
        w = self.ws
        eps_b = self.xs(f"epsd{j}")
        chi_b = _ca_clip((chi_j - pos) / (1 - pos), 0.0, 1.0)
        T_b = self.EA * (1 - w("splice_depth") * chi_b) * eps_b / (1 + w(f"dC{j}"))
        alg[f"Td{j}"] = T_b
        return T_b, eps_b

    def _cooled_span(self, j: int, V: list, ddl: ca.SX, eps_up: ca.SX, T: list,
                     dx: dict, alg: dict) -> None:
        """Eq 3 for both sub-spans of span ``j``, the roller and its loops.

        Sign convention: the roller speed om_c is positive in the direction
        of web travel; the web wraps it without slip (surface speed
        V_c = r om_c), the downstream tension pulls it forward, so
        J om_c' = r (T_b - T_a) + tau - b om_c.
        """
        c, xs, ws = self.cool[j], self.xs, self.ws
        l_a, l_b, upstream = self._cooled_lengths(j)
        eps_a, eps_b = xs(f"eps{j}"), xs(f"epsd{j}")
        om_c = xs(f"omc{j}")
        v_c = c["r"] * om_c
        # eq 3 (large-strain form) for each sub-span; the compensator's
        # rate acts on the sub-span it lengthens
        dx[f"eps{j}"] = (1 + eps_a) / l_a * (
            v_c + (ddl if upstream else 0) - V[j - 1] * (1 + eps_a) / (1 + eps_up))
        dx[f"epsd{j}"] = (1 + eps_b) / l_b * (
            V[j] + (0 if upstream else ddl) - v_c * (1 + eps_b) / (1 + eps_a))
        # tension loop on the load cell (sub-span a) trims the speed reference
        e_T = c["Tset"] + ws(f"Tc_trim{j}") - T[j]
        v_cmd = ws("v_ref") + c["kpT"] * e_T + c["kiT"] * xs(f"ztc{j}")
        om_cmd = v_cmd / c["r"]
        e_w = om_cmd - om_c
        tau_raw = (c["J"] * ws("a_ref") / c["r"] + c["b"] * om_cmd + c["kpw"] * e_w
                   + c["kiw"] * xs(f"zwc{j}") + ws(f"tauc_trim{j}"))
        tau = _ca_clip(tau_raw, -c["tau_max"], c["tau_max"])
        saturated = ca.fabs(tau_raw) > c["tau_max"]
        dx[f"zwc{j}"] = ca.if_else(saturated, 0, e_w)  # conditional integration
        dx[f"ztc{j}"] = ca.if_else(saturated, 0, e_T)
        T_b = alg[f"Td{j}"]
        dx[f"omc{j}"] = (c["r"] * (T_b - T[j]) + tau - c["b"] * om_c) / c["J"]
        alg[f"Vc{j}"] = v_c
        alg[f"tauc{j}"] = tau
        alg[f"La{j}"], alg[f"Lb{j}"] = l_a, l_b
        # strain along the path from cylinder j to j+1 (span_strain_name)
        alg[f"epsE{j}"] = (l_a + l_b) / (l_a / (1 + eps_a) + l_b / (1 + eps_b)) - 1

    def _cooled_epsC(self, j: int, k: int, ddl: ca.SX, V: list, alg: dict) -> ca.SX:
        """Rate of the hybrid model's compensator strain in a cooled span.

        The compensator's own strain lives in its sub-span s (eq 3 driven by
        dl' alone, relaxing at the sub-span's outflow speed V_out / l_s); the
        state epsC{k} holds its share of the span's path strain epsE,
        (l_s / L) eps_Cs, so that eq 1's strain difference and the register
        term -(dl - L epsC) keep their form (L epsC = l_s eps_Cs):
            epsC' = [(1 + eps_s) dl' - V_out (L / l_s) epsC] / L.
        """
        l_a, l_b, upstream = self._cooled_lengths(j)
        xs = self.xs
        if upstream:
            l_s, eps_s, v_out = l_a, xs(f"eps{j}"), alg[f"Vc{j}"]
        else:
            l_s, eps_s, v_out = l_b, xs(f"epsd{j}"), V[j]
        length = l_a + l_b
        return ((1 + eps_s) * ddl - v_out * (length / l_s) * xs(f"epsC{k}")) / length

    # ------------------------------------------------------------------
    @cached_property
    def rhs_function(self) -> ca.Function:
        """``f(x, w, p) -> dx/dt``."""
        return ca.Function("press_rhs", [self.x, self.w, self.p], [self.rhs],
                           ["x", "w", "p"], ["dx"])

    @cached_property
    def output_function(self) -> ca.Function:
        """``h(x, w, p) -> y`` with the algebraic outputs in ``output_names``."""
        y = ca.vertcat(*[self.alg[n] for n in self.output_names])
        return ca.Function("press_out", [self.x, self.w, self.p], [y], ["x", "w", "p"], ["y"])

    def outputs_at(self, x: np.ndarray, w: np.ndarray) -> dict[str, float]:
        """Algebraic outputs (tensions, web speeds, ...) at a numeric (x, w)."""
        y = np.asarray(self.output_function(x, w, self.P.numeric)).ravel()
        return dict(zip(self.output_names, y.tolist(), strict=True))

    def mode_update(self, x_new: ca.SX, x_old: ca.SX) -> ca.SX:
        """Stick-slip transitions at the end of a step (event detection per step).

        A stuck nip breaks loose when the friction needed to keep it stuck
        exceeds the static limit mu_sw F_N.  A slipping nip sticks when its
        slip speed changes sign during the step or drops below
        ``stick_velocity``; both bodies then take their common speed
        conserving angular momentum (a plastic micro-impact).  If the static
        friction cannot hold it there, the break-loose test of the next step
        releases it again, so a sticking decision is never more than one step
        wrong.  Transitions are thus located to within one step (first-order
        accurate in time at the switching instants; fourth order between them).
        """
        if not any(self.slip):
            return x_new
        units = self._slip_units()
        f_alg = ca.Function("press_slip_alg", [self.x, self.w, self.p],
                            [ca.vertcat(*[self.alg[f"Freq{k}"] for k in units]),
                             ca.vertcat(*[self.alg[f"Fcap{k}"] for k in units]),
                             ca.vertcat(*[self.alg[f"dv{k}"] for k in units])])
        f_dv = ca.Function("press_slip_dv", [self.x, self.w, self.p],
                           [ca.vertcat(*[self.alg[f"dv{k}"] for k in units])])
        idx = self.layout.index
        out = ca.SX(x_new)
        F_req, F_cap, dv_new = f_alg(x_new, self.w, self.p)
        dv_old = f_dv(x_old, self.w, self.p)
        for i, k in enumerate(units):
            p = self.u[k - 1]
            stuck = x_new[idx[f"stuck{k}"]]
            breaks_loose = ca.fabs(F_req[i]) > F_cap[i]
            crossed = ca.logic_or(dv_new[i] * dv_old[i] <= 0,
                                  ca.fabs(dv_new[i]) < self.ws_p["vstick"])
            new_stuck = ca.if_else(stuck > 0.5, ca.logic_not(breaks_loose), crossed)
            out[idx[f"stuck{k}"]] = new_stuck
            # momentum-conserving projection when a slipping nip sticks
            om_i = x_new[idx[f"om_i{k}"]]
            if self.compliant or self.electronic:
                om_p = x_new[idx[f"om_p{k}"]]
                th_p = x_new[idx[f"th_p{k}"]]
            else:
                om_p = x_new[idx["om_m"]] / p["n"]
                th_p = x_new[idx["th_m"]] / p["n"]
            R = p["r"] + (self.ec["a"] * ca.cos(th_p + self.ec["phi"]) if self.ecc[k - 1] else 0)
            rho = R / p["ri"]
            sticks_now = ca.logic_and(stuck < 0.5, new_stuck)
            if self.compliant or self.electronic:
                om_c = (p["Jp"] * om_p + p["Ji"] * rho * om_i) / (p["Jp"] + p["Ji"] * rho**2)
                out[idx[f"om_p{k}"]] = ca.if_else(sticks_now, om_c, om_p)
                out[idx[f"om_i{k}"]] = ca.if_else(sticks_now, rho * om_c, om_i)
            else:
                # the rigid line is far heavier than the roll: the roll takes
                # the cylinder's surface speed
                out[idx[f"om_i{k}"]] = ca.if_else(sticks_now, rho * om_p, om_i)
        return out

    def _slip_units(self) -> list[int]:
        return [k for k in range(1, self.N + 1) if self.slip[k - 1]]

    # ------------------------------------------------------------------
    def input_vector(self, **values: float) -> np.ndarray:
        """A numeric ``w`` with the named inputs set (others zero)."""
        w = np.zeros(len(self.layout.inputs))
        for name, val in values.items():
            w[self.layout.input_index[name]] = val
        return w

    @cached_property
    def jacobian_function(self) -> ca.Function:
        """``(x, w, p) -> df/dx`` by automatic differentiation."""
        return ca.Function("press_jacobian", [self.x, self.w, self.p],
                           [ca.jacobian(self.rhs, self.x)])

    def stiffest_rate(self, x: np.ndarray, w: np.ndarray) -> float:
        """Largest |eigenvalue| of df/dx near (x, w) [1/s] (sets the stable step).

        The crank's equivalent inertia (eq 12) is smallest at dead centre
        (g = 0), where its torsional mode is fastest, so the cranks are also
        evaluated there and the larger spectral radius is returned.
        """
        xs = [np.asarray(x, dtype=float)]
        crank = [i for n, i in self.layout.index.items() if n.startswith("th_d")]
        if crank:
            x_dead = xs[0].copy()
            x_dead[crank] = 2 * np.pi * np.round(x_dead[crank] / (2 * np.pi))
            xs.append(x_dead)
        p = self.P.numeric
        return max(float(np.max(np.abs(np.linalg.eigvals(
            np.array(self.jacobian_function(xi, w, p)))))) for xi in xs)


def registration_model(plant: Plant, k: int) -> str:
    """Registration model of colour ``k`` (see :attr:`PressModel.registration`)."""
    if not plant.effect("differential_strain").at(k):
        return "material"
    return "hybrid" if plant.registration.compensator == "kinematic" else "eq1"


def crank_frequency(plant: Plant, unit: int, speed: float) -> float:
    """Doctor-blade crank frequency [Hz] at line speed ``speed`` [m/s]."""
    u = plant.unit(unit)
    shaft_hz = speed * u.gear_ratio / (2 * math.pi * u.cylinder_radius)
    return shaft_hz / u.crank_gear_ratio
