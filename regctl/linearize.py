"""Linearise the press around an operating speed into delay-augmented plants.

A speed grid and its JSON file: :mod:`regctl.linearization_set`.

One source of truth: every matrix here is an exact CasADi Jacobian of the
right-hand side ``dx/dt = f(x, w, p)`` and of the algebraic outputs that
:mod:`regctl.model` builds for the simulator; nothing is re-derived by hand
except the first-order expansion of the registration-error *formula* of
:mod:`regctl.registration` (eq 1), written out below next to its code.

What the linear plant is
------------------------
* **Operating point**: :func:`regctl.trim.trim` at the line speed, the
  compensators parked (optionally at an offset).
* **Periodic effects are averaged.**  The doctor-blade crank (eq 7, 12-15)
  has no equilibrium.  The crank is trimmed quasi-statically at
  ``crank_phases`` equally spaced crank angles (all cranks shifted together)
  and the Jacobians are averaged over them: the LTI plant is the crank-angle
  mean of the periodic linearisation (its zeroth harmonic).  At the default
  press the Jacobian varies with crank angle only in the crank's own 50-70 Hz
  mode, so the mean loses nothing the registration loop sees.  The periodic
  part is kept as a *disturbance*: input ``tau_blade_k`` is a torque on print
  cylinder k, and :class:`BladeDisturbance` holds the Fourier series of the
  zero-mean blade torque (eq 11a/17a: ``-r_pr F_pr``, plus the crank's
  quasi-static reaction through its gearbox referred to the cylinder) from the
  same trims.  Cylinder eccentricity is removed the same way (its mean is no
  runout); its once-per-revolution register disturbance is listed in the
  operating point.
* **Frame.**  Angles grow without bound.  Everything the dynamics see depends
  on angle *differences* (shaft and gearbox springs, eq 6), so the state is
  taken relative to the rigid synchronous motion: ``psi_b = theta_b -
  theta_m / n_b`` for every shaft station, cylinder and crank, and the motor
  angle itself is dropped (a pure integrator no output sees).  The web length
  through each nip ``S_k`` (``theta_Im``) and the running integrals ``Ic_k``
  (``Ia_k``, ``Ib_k``) are dropped too: eq 1 only needs their differences over
  ``[t - tau_1, t]``, i.e. windows of their integrands, which become delay
  channels.  A stuck impression roll is slaved to its cylinder
  (``omega_Im = (r_pr / r_Im) omega_pr``), so its velocity is not a state.
  These reductions are checked numerically on every call.
* **Delays are explicit** (:mod:`regctl.delays`): the registration error is
  a linear function of current, point-delayed (tau_1, tau_2) and
  window-delayed outputs of that rational core.  From it come
  (1) the exact discrete-time plant (shift registers, FIR, modified
  z-transform) at a fixed sample period or once per print repeat,
  (2) continuous time with Padé delays, (3) the exact frequency response.

Inputs of every plant: ``u_k`` compensator commands [m] (k = 2..N),
``T_infeed`` / ``T_exit`` tension set-points of pull rolls 3 / 4 [N],
``v_line`` line-speed reference [m/s], ``a_line`` its feed-forward rate
[m/s^2], ``compliance_j`` relative change of span j's web compliance 1/E
[-] (j = 0..N; a splice filling the spans), ``tau_blade_k`` torque
disturbance on print cylinder k [N m],
``udot_k`` the rate of u_k over a sample of a sampled plant [m/s] (no effect
in continuous time; :func:`with_command_rates`).
Outputs: ``e_k`` registration error [m], ``T_j`` span tensions [N] (j = 0..N),
``dl_k`` compensator span-length changes [m].  All are deviations from the
operating point.

Inputs are held over a sample of a discrete plant, except ``v_line`` and
``u_k``: they ramp at ``a_line`` and ``udot_k`` over the sample, ``v_line[n]``
and ``u_k[n]`` being their mid-sample values
(:class:`~regctl.delays.DelaySystem` ``ramps``; :meth:`LinearPlant.speed_inputs`
makes the samples from a reference).  The press's reference is a ramp whose
rate also feeds the motor and pull-roll drives forward; a staircase of
``v_line`` held with a constant ``a_line`` would be a train of speed steps
without feed-forward, each upsetting the motor and tension loops, which are
much faster than a repeat (what per-repeat plants did before file version 2:
register errors of the wrong sign and a 7 N infeed-tension error for a
0.3 % / s ramp at 1 m/s on press8).

Equation numbers {n} refer to Seshadri, Pagilla & Lynch (../shared/seed/).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from numbers import Real
from typing import NamedTuple

import casadi as ca
import numpy as np

from .delays import (
    DelayChannel,
    DelaySystem,
    Realization,
    discretize,
    knot_system,
    pade,
    prune,
    realization_frequency_response,
)
from .errors import RegctlError
from .model import PressModel
from .plant import Plant
from .trim import TrimError, trim

#: Units of the plant signals (prefix before ``_``).
SIGNAL_UNITS = {"u": "m", "T": "N", "v": "m/s", "a": "m/s^2", "tau": "N m", "e": "m",
                "dl": "m"}


#: Relative size of a coupling that must vanish for the frame reduction to be exact.
_EXACT_TOL = 1e-9


class LinearizeError(RegctlError, ValueError):
    """Bad input to the linearisation (sample period, options, file)."""


# --------------------------------------------------------------------------
# Result objects
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class UnitDelays:
    """Transport delays of colour k at the operating point.

    Attributes
    ----------
    unit : int
        Colour k (2..N); its compensator sits in span k-1.
    tau1, tau2 : float
        Web travel time cylinder k-1 -> cylinder k and compensator ->
        cylinder k [s] (eq 1).
    tau1_samples, tau2_samples : float or None
        The same in samples of the discrete plant (None for continuous).
    onset : float
        How long after a compensator move its register starts to feel its
        span change [s]: tau2 (plus the sensor's travel) for eq 1 as printed,
        whose span-change window opens when the web that was upstream of
        the roll reaches the nip; the sensor's travel alone for the
        kinematic models, where the move acts at once
        (:mod:`regctl.registration`).
    """

    unit: int
    tau1: float
    tau2: float
    tau1_samples: float | None = None
    tau2_samples: float | None = None
    onset: float = 0.0


@dataclass(frozen=True)
class LinearOperatingPoint:
    """Where the plant was linearised.

    Attributes
    ----------
    speed : float
        Line speed [m/s].
    states, inputs : dict[str, float]
        Full model state and input of the trim at the t = 0 crank angle (the
        simulator's initial state; the averaged plant's Jacobians come from
        all ``crank_phases`` trims).
    outputs : dict[str, float]
        Tensions ``T_j`` [N], strains ``eps_j``, web speeds ``V_k`` [m/s], span
        lengths ``L_k`` [m], steady registration errors ``e_k`` [m].
    crank_phases : int
        Crank angles averaged (1: frozen at t = 0).
    trim_residual : float
        Largest trim residual over the averaged trims.
    periodic_coupling : float
        Relative size of the dependence on absolute angles that the averaged
        LTI plant drops (0 when no periodic effect is on).
    eccentricity : dict[str, float]
        Runout [m] per unit where cylinder eccentricity is on (a
        once-per-revolution register disturbance, not in the LTI plant).
    """

    speed: float
    states: dict[str, float]
    inputs: dict[str, float]
    outputs: dict[str, float]
    crank_phases: int
    trim_residual: float
    periodic_coupling: float
    eccentricity: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class BladeDisturbance:
    """Periodic doctor-blade torque on each print cylinder (disturbance model).

    ``tau_blade_k(t) = sum_h a[k, h] cos(h w_k t) + b[k, h] sin(h w_k t)``
    with ``w_k = 2 pi frequency[k]``, t = 0 when every crank is at its plant-file
    phase (the simulator's start).  Feed it to input ``tau_blade_k``.

    Attributes
    ----------
    frequency : numpy.ndarray
        Crank frequency of each unit [Hz], shape (N,).
    cos, sin : numpy.ndarray
        Harmonic amplitudes [N m], shape (N, H) for harmonics 1..H.
    mean : numpy.ndarray
        Mean blade torque [N m] (part of the operating point), shape (N,).
    """

    frequency: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    mean: np.ndarray

    def torque(self, t: np.ndarray) -> np.ndarray:
        """Zero-mean blade torque of every unit at times ``t`` [s], shape (N, len(t))."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros((len(self.frequency), len(t)))
        for h in range(self.cos.shape[1]):
            ph = 2 * np.pi * (h + 1) * self.frequency[:, None] * t[None, :]
            out += self.cos[:, h:h + 1] * np.cos(ph) + self.sin[:, h:h + 1] * np.sin(ph)
        return out

    def to_dict(self) -> dict:
        return {"frequency_hz": self.frequency.tolist(), "cos": self.cos.tolist(),
                "sin": self.sin.tolist(), "mean": self.mean.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> BladeDisturbance:
        n = len(d["frequency_hz"])
        return cls(np.asarray(d["frequency_hz"], float),
                   np.asarray(d["cos"], float).reshape(n, -1),
                   np.asarray(d["sin"], float).reshape(n, -1), np.asarray(d["mean"], float))


@dataclass(frozen=True, eq=False)
class LinearPlant:
    """A delay-free realisation of the linearised press at one speed.

    Attributes
    ----------
    plant_name : str
    speed : float
        Line speed [m/s].
    method : {"discrete", "pade"}
        Exact zero-order-hold discretisation with delay registers, or
        continuous time with Padé delays.
    dt : float
        Sample period [s] (0 for continuous).
    per_repeat : bool
        Sampled once per print repeat (dt = circumference / speed).
    pade_order : int or None
    realization : Realization
        Sparse A, B, C, D and state names.
    inputs, outputs : tuple[str, ...]
    delays : tuple[UnitDelays, ...]
    operating_point : LinearOperatingPoint
    exact : DelaySystem
        Rational core plus exact delays (for exact frequency responses).
    blade : BladeDisturbance
    """

    plant_name: str
    speed: float
    method: str
    dt: float
    per_repeat: bool
    pade_order: int | None
    realization: Realization
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    delays: tuple[UnitDelays, ...]
    operating_point: LinearOperatingPoint
    exact: DelaySystem
    blade: BladeDisturbance

    # -- matrices -------------------------------------------------------
    @property
    def A(self) -> np.ndarray:
        """Dense state matrix."""
        return self.realization.A.toarray()

    @property
    def B(self) -> np.ndarray:
        return self.realization.B.toarray()

    @property
    def C(self) -> np.ndarray:
        return self.realization.C.toarray()

    @property
    def D(self) -> np.ndarray:
        return self.realization.D.toarray()

    @property
    def states(self) -> tuple[str, ...]:
        return self.realization.states

    @property
    def n_states(self) -> int:
        return len(self.realization.states)

    def speed_inputs(self, v_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Samples of ``v_line`` and ``a_line`` for a line-speed reference.

        A discrete plant ramps v_line at a_line over each sample, v_line being
        the mid-sample value (see :class:`regctl.delays.DelaySystem`, ``ramps``).
        Given the reference at the sample instants, ``v_ref[i] = v(i dt)``
        [m/s] (n + 1 values), this returns the n samples of the piecewise
        linear reference through them as deviations from the operating
        speed: ``v_line[i] = (v_ref[i] + v_ref[i+1]) / 2 - speed``,
        ``a_line[i] = (v_ref[i+1] - v_ref[i]) / dt``.  Exact for a ramp whose
        corners fall on sample instants; a corner inside a sample is spread
        over it.
        """
        if self.method != "discrete":
            raise LinearizeError("speed_inputs is for discrete plants; a continuous plant "
                                 "takes v_line and a_line = dv/dt directly")
        v = np.asarray(v_ref, dtype=float).ravel()
        if len(v) < 2:
            raise LinearizeError("speed_inputs needs the reference at two sample instants "
                                 "or more")
        return 0.5 * (v[1:] + v[:-1]) - self.speed, np.diff(v) / self.dt

    def delay(self, unit: int) -> UnitDelays:
        """Delays of colour ``unit``."""
        for d in self.delays:
            if d.unit == unit:
                return d
        raise LinearizeError(f"no colour {unit}: the plant has colours "
                             f"{[d.unit for d in self.delays]}")

    # -- python-control --------------------------------------------------
    @cached_property
    def ss(self):
        """The whole plant as a python-control ``StateSpace`` with named signals."""
        return self.subsystem(self.inputs, self.outputs, reduce=False)

    def subsystem(self, inputs: Sequence[str], outputs: Sequence[str], *,
                  reduce: bool = True):
        """``StateSpace`` from ``inputs`` to ``outputs`` (names).

        With ``reduce`` the states that are structurally unreachable from
        those inputs or unobservable from those outputs (e.g. other units'
        delay registers) are removed; the transfer function is unchanged.
        """
        # kept per plant: the designs ask for the same channels many times (each
        # ~0.6 s on press8); the plant is immutable, so the system is too
        key = (tuple(inputs), tuple(outputs), bool(reduce))
        memo = self.__dict__.setdefault("_subsystems", {})
        if key not in memo:
            memo[key] = self._subsystem(inputs, outputs, reduce)
        return memo[key]

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_subsystems", None)  # a cache: not sent to worker processes
        return state

    def _subsystem(self, inputs: Sequence[str], outputs: Sequence[str], reduce: bool):
        import control

        ii = [self._index(self.inputs, n, "input") for n in inputs]
        oo = [self._index(self.outputs, n, "output") for n in outputs]
        R = self.realization
        B, C = R.B[:, ii], R.C[oo, :]
        keep = prune(R.A, B, C) if reduce else np.ones(R.A.shape[0], dtype=bool)
        k = np.flatnonzero(keep)
        A = R.A[k][:, k].toarray()
        return control.StateSpace(
            A, B[k].toarray(), C[:, k].toarray(), R.D[oo][:, ii].toarray(), self.dt,
            inputs=list(inputs), outputs=list(outputs),
            states=[R.states[i] for i in k],
            name=self.system_name)

    @property
    def system_name(self) -> str:
        """python-control system name (no dots allowed there): ``press8_1p2mps``."""
        return f"{self.plant_name}_{self.speed:g}mps".replace(".", "p")

    def knot_subsystem(self, outputs: Sequence[str], others: Sequence[str] = ()):
        """(A, B, C, D) from the command knots to ``outputs`` (names): every
        ``u_k`` ramps from knot to knot over a sample
        (:func:`regctl.delays.knot_system`; the previous knots are states),
        followed by the inputs ``others``, held.  Discrete plants only."""
        u = [n for n in self.inputs if n.startswith("u_")]
        m = len(u)
        ss = self.subsystem(u + ["udot_" + n[2:] for n in u] + list(others), outputs)
        A, B, C, D = (np.asarray(M) for M in (ss.A, ss.B, ss.C, ss.D))
        Ak, Bk, Ck, Dk = knot_system(A, B, C, D, range(m), range(m, 2 * m), self.dt)
        Bo = np.r_[B[:, 2 * m:], np.zeros((m, len(others)))]
        return Ak, np.hstack([Bk, Bo]), Ck, np.hstack([Dk, D[:, 2 * m:]])

    def siso(self, unit: int):
        """SISO channel of colour ``unit``: ``u_k -> e_k``."""
        return self.subsystem([f"u_{unit}"], [f"e_{unit}"])

    def mimo(self):
        """All compensators to all registration errors (the coupled plant)."""
        u = [n for n in self.inputs if n.startswith("u_")]
        e = [n for n in self.outputs if n.startswith("e_")]
        return self.subsystem(u, e)

    @staticmethod
    def _index(names: tuple[str, ...], name: str, what: str) -> int:
        try:
            return names.index(name)
        except ValueError:
            raise LinearizeError(f"unknown {what} {name!r}; the plant has "
                                 f"{', '.join(names)}") from None

    # -- frequency response ---------------------------------------------
    def frequency_response(self, omega: np.ndarray, *, exact: bool = False) -> np.ndarray:
        """Complex response, shape (n_outputs, n_inputs, len(omega)).

        ``exact=False``: of this realisation (at ``z = e^{j w dt}`` when
        discrete).  ``exact=True``: of the continuous plant with exact
        ``e^{-j w tau}`` delays.
        """
        if exact:
            return self.exact.frequency_response(omega)
        return realization_frequency_response(self.realization, omega)

    def frd(self, omega: np.ndarray, *, inputs: Sequence[str] | None = None,
            outputs: Sequence[str] | None = None):
        """Exact-delay frequency response as a python-control
        ``FrequencyResponseData`` (e.g. for ``stability_margins``)."""
        import control

        inputs = list(self.inputs if inputs is None else inputs)
        outputs = list(self.outputs if outputs is None else outputs)
        ii = [self._index(self.inputs, n, "input") for n in inputs]
        oo = [self._index(self.outputs, n, "output") for n in outputs]
        H = self.exact.frequency_response(omega)[np.ix_(oo, ii)]
        return control.FrequencyResponseData(H, np.asarray(omega, float), inputs=inputs,
                                             outputs=outputs,
                                             name=self.system_name)


class ExactPlant(NamedTuple):
    """The linearisation before realisation: rational core plus exact delays."""

    system: DelaySystem
    operating_point: LinearOperatingPoint
    delays: tuple[UnitDelays, ...]
    blade: BladeDisturbance


# --------------------------------------------------------------------------
# Frame: which states are kept, and how
# --------------------------------------------------------------------------
@dataclass
class _Frame:
    """Reduced coordinates z = P dx, dx = M z (P M = I), see the module docstring."""

    names: list[str]
    P: np.ndarray
    M: np.ndarray
    rigid: np.ndarray  # direction of a common rotation of the whole line
    slaved: list[tuple[int, int, float]]  # (row of om_Im, row it follows, ratio)
    dropped: list[int]  # integrator states whose integrands are delay channels
    modes: list[int]  # discrete modes (stuck) frozen at the trim


def _build_frame(model: PressModel) -> _Frame:
    idx = model.layout.index
    states = model.layout.states
    val = model.P.value
    kept: list[tuple[str, dict[int, float], dict[int, float]]] = []  # name, P row, M column
    rigid = np.zeros(len(states))
    slaved, dropped, modes = [], [], []
    im = idx["th_m"]
    rigid[im] = 1.0
    for name in states:
        i = idx[name]
        stem = name.rstrip("0123456789")
        k = int(name[len(stem):]) if name[len(stem):] else 0
        if stem in ("th_q", "th_p", "th_d"):
            c = {"th_q": 1.0, "th_p": 1 / val(f"u{k}.gear_ratio"),
                 "th_d": 1 / val(f"u{k}.crank_gear_ratio")}[stem]
            rigid[i] = c
            kept.append(("psi" + name[2:], {i: 1.0, im: -c}, {i: 1.0}))
        elif stem == "th_m":
            continue
        elif stem == "th_i":
            rigid[i] = val(f"u{k}.cylinder_radius") / val(f"u{k}.impression_radius") / val(
                f"u{k}.gear_ratio")
            dropped.append(i)
        elif stem in ("Ic", "Mt"):
            dropped.append(i)
        elif stem == "stuck":
            modes.append(i)
        elif stem == "om_i":
            rho = val(f"u{k}.cylinder_radius") / val(f"u{k}.impression_radius")
            if f"om_p{k}" in idx:
                slaved.append((i, idx[f"om_p{k}"], rho))
            else:  # rigid line: the cylinder turns with the motor
                slaved.append((i, idx["om_m"], rho / val(f"u{k}.gear_ratio")))
        else:
            kept.append((name, {i: 1.0}, {i: 1.0}))
    n_z, n_x = len(kept), len(states)
    P = np.zeros((n_z, n_x))
    M = np.zeros((n_x, n_z))
    col = {}
    for r, (_, prow, mcol) in enumerate(kept):
        for j, v in prow.items():
            P[r, j] = v
        for j, v in mcol.items():
            M[j, r] = v
            col[j] = r
    for i, j, ratio in slaved:
        M[i, col[j]] = ratio
    return _Frame([k[0] for k in kept], P, M, rigid, slaved, dropped, modes)


# --------------------------------------------------------------------------
# The linearizer
# --------------------------------------------------------------------------
_INPUT_MAP = (("T_infeed", "T0_ref"), ("T_exit", "TN_ref"), ("v_line", "v_ref"),
              ("a_line", "a_ref"))


class Linearizer:
    """Linear plants of one press at any speed (caches the compiled Jacobians).

    Parameters
    ----------
    plant : Plant
    crank_phases : int
        Crank angles the doctor-blade linearisation is averaged over
        (>= 1; 1 freezes the crank at its t = 0 angle, as the trim does).
        Ignored when no unit has the doctor blade on.

    Examples
    --------
    >>> from regctl.plant import load_plant
    >>> lin = Linearizer(load_plant("press2"))
    >>> lp = lin.linearize(1.0, per_repeat=True)
    >>> round(lp.delay(2).tau1_samples, 9)
    5.0
    """

    def __init__(self, plant: Plant, *, crank_phases: int = 8):
        if isinstance(crank_phases, bool) or not isinstance(crank_phases, int) or \
                crank_phases < 1:
            raise LinearizeError(f"crank_phases = {crank_phases!r}: expected an integer >= 1 "
                                 "(crank angles averaged; 8 resolves 3 harmonics)")
        self.source_plant = plant
        ecc = plant.effect("cylinder_eccentricity")
        self.eccentricity = {f"u{k}": ecc.params.runout for k in ecc.units} if ecc.enabled \
            else {}
        if ecc.enabled:  # the averaged model has no runout (see module docstring)
            plant = plant.with_effect("cylinder_eccentricity", enabled=False)
        self.plant = plant
        self.model = PressModel(plant)
        self.N = plant.n_units
        doctor = any(self.model.doctor)
        self.crank_phases = crank_phases if doctor else 1
        self.frame = _build_frame(self.model)
        self._build_function()

    # ------------------------------------------------------------------
    def _build_function(self) -> None:
        m, N = self.model, self.N
        alg = m.alg
        names = [f"T{j}" for j in range(N + 1)]
        names += [f"{s}{k}" for s in ("arc", "V", "om_p") for k in range(1, N + 1)]
        names += [f"{s}{k}" for s in ("L", "Ldown", "dl") for k in range(2, N + 1)]
        names += [f"Fpr{k}" for k in range(1, N + 1) if f"Fpr{k}" in alg]
        names += [f"tau_d{k}" for k in range(1, N + 1) if f"tau_d{k}" in alg]
        names += [f"eps{j}" for j in range(N + 1)]
        names += [f"Vnom{k}" for k in range(1, N + 1)]
        names += [f"epsC{k}" for k in range(2, N + 1) if f"epsC{k}" in alg]
        names += [f"{s}{k}" for k in range(1, N + 1) for s in ("Freq", "Fcap")
                  if f"Freq{k}" in alg and f"Fcap{k}" in alg]
        names += ["tau_m"]
        # cooling rollers: strains the registration reads (span_strain_name,
        # inflow_strain_name) and the tension downstream of each roller
        names += [f"{s}{j}" for j in m.cooled for s in ("epsE", "epsd", "Td")]
        self.out_names = names
        self.out_index = {n: i for i, n in enumerate(names)}
        y = ca.vertcat(*[alg[n] for n in names])
        # The torque disturbance on cylinder k: b_pr,k enters the model only as
        # Q_p = -b_pr om_pr (eq 11a), so d f / d Q_p = -(d f / d b_pr) / om_pr.
        bp = ca.vertcat(*[m.P.syms[m.P.index(f"u{k}.cylinder_damping")] for k in range(1, N + 1)])
        self._fun = ca.Function(
            "linearize_press", [m.x, m.w, m.p],
            [m.rhs, ca.jacobian(m.rhs, m.x), ca.jacobian(m.rhs, m.w), ca.jacobian(m.rhs, bp),
             y, ca.jacobian(y, m.x), ca.jacobian(y, m.w), ca.jacobian(y, bp)])
        self.input_names = tuple([f"u_{k}" for k in range(2, N + 1)]
                                 + [a for a, _ in _INPUT_MAP]
                                 + [f"compliance_{j}" for j in range(N + 1)]
                                 + [f"tau_blade_{k}" for k in range(1, N + 1)])
        self.output_names = tuple([f"e_{k}" for k in range(2, N + 1)]
                                  + [f"T_{j}" for j in range(N + 1)]
                                  + [f"dl_{k}" for k in range(2, N + 1)])
        ii = m.layout.input_index
        self._w_cols = ([ii[f"u{k}"] for k in range(2, N + 1)] + [ii[b] for _, b in _INPUT_MAP]
                        + [ii[f"dC{j}"] for j in range(N + 1)])

    # ------------------------------------------------------------------
    @cached_property
    def _phase_models(self) -> list[PressModel]:
        """The model with every crank advanced by 2 pi i / crank_phases.

        Built from shifted plant copies (not just a shifted parameter vector)
        so that the trim starts from the right crank angle.  Same structure,
        so the compiled Jacobian serves all of them with their parameters.
        """
        models = [self.model]
        for i in range(1, self.crank_phases):
            phi = 2 * np.pi * i / self.crank_phases
            units = tuple(dataclasses.replace(u, crank_phase=u.crank_phase + phi)
                          for u in self.plant.units)
            mi = PressModel(dataclasses.replace(self.plant, units=units))
            if mi.P.names != self.model.P.names or mi.layout.states != self.model.layout.states:
                raise RuntimeError("linearize: a crank-phase copy changed the model structure")
            models.append(mi)
        return models

    def _trims(self, speed: float, compensator_positions: np.ndarray | None):
        """Trim at every crank phase; returns list of (x, w, p), max residual."""
        M = self.crank_phases
        out, resid = [], 0.0
        for i, mi in enumerate(self._phase_models):
            phi = 2 * np.pi * i / M
            p = mi.P.numeric
            try:
                op = trim(mi, speed)
            except TrimError as err:
                self._diagnose_trim(mi, speed, err)
                if i == 0:
                    raise
                raise TrimError(f"{err} (while averaging over crank angles: crank phase "
                                f"shifted by {phi:.3g} rad; try crank_phases=1)") from err
            x, w = op.x.copy(), op.w.copy()
            if compensator_positions is not None:
                self._park(x, w, p, compensator_positions)
            out.append((x, w, p))
            resid = max(resid, op.residual)
        return out, resid

    def _diagnose_trim(self, model: PressModel, speed: float, err: TrimError) -> None:
        """Name the limit when the trim fails because a drive saturates.

        The drives with a torque limit in the model are tried one kind at a
        time (the limit lifted, the trim repeated): the print-section motor
        of a mechanical line shaft (``[motor] torque_limit``), the cylinder
        servos of an electronic line shaft (``[drive] torque_limit``; the
        ``[motor]`` section only sets the virtual master's speed loop there,
        its torque limit is not in the equations) and the cooling rollers'
        drives (``[cooling] torque_limit``).  The first one whose lifting
        gives an operating point is named with the torque it needs.
        """
        pl = model.plant
        limits: list[tuple[str, list[str], str, str]] = []
        if model.electronic:
            limits.append(("servo.torque_limit", [f"tau_s{k}" for k in range(1, self.N + 1)],
                           "[drive] torque_limit", "the servo of print cylinder {i}"))
        else:
            limits.append(("motor.torque_limit", ["tau_m"], "[motor] torque_limit",
                           "the print-section motor"))
        if model.cooled:
            limits.append(("cool.torque_limit", [f"tauc{j}" for j in model.cooled],
                           "[cooling] torque_limit", "the cooling roller of print span {i}"))
        for pname, torques, field_name, who in limits:
            p = model.P.numeric.copy()
            i_lim = model.P.index(pname)
            limit = float(p[i_lim])
            p[i_lim] = 1e12
            try:
                op = trim(model, speed, p=p)
            except TrimError:
                continue  # not this limit
            fun = ca.Function("trim_torques", [model.x, model.w, model.p],
                              [ca.vertcat(*[model.alg[n] for n in torques])])
            tau = np.abs(np.asarray(fun(op.x, op.w, p)).ravel())
            i = int(np.argmax(tau))
            if pname.startswith("servo"):
                number = i + 1  # the print cylinder
            elif pname.startswith("cool"):
                number = model.cooled[i]  # the print span
            else:
                number = 0  # (the motor: no number)
            raise TrimError(
                f"{pl.source}: no operating point at {speed:g} m/s: "
                f"{who.format(i=number)} needs {tau[i]:.4g} N m there but {field_name} = "
                f"{limit:g} N m; raise the torque limit in the plant file or linearise at a "
                "lower speed") from err
        # none of the limits: the trim's own message stands

    def _check_nips(self, y: np.ndarray, speed: float) -> None:
        """A stuck-nip linearisation needs the nips to hold (eq 16-17)."""
        for k in range(1, self.N + 1):
            if f"Freq{k}" not in self.out_index:
                continue
            need = abs(float(y[self.out_index[f"Freq{k}"]]))
            cap = float(y[self.out_index[f"Fcap{k}"]])
            if need > cap:
                raise LinearizeError(
                    f"at {speed:g} m/s the web slips at print cylinder {k}: holding it needs "
                    f"{need:.4g} N of friction but the nip gives only {cap:.4g} N "
                    "(static_friction x net nip force, eq 16c); there is no stuck operating "
                    "point to linearise: raise nip_force or lower the tensions")

    def _park(self, x: np.ndarray, w: np.ndarray, p: np.ndarray, dl: np.ndarray) -> None:
        """Compensators held at ``dl`` (u = dl, a servo equilibrium; eq 3's
        bracket stays zero, so strains and speeds are unchanged)."""
        m = self.model
        for k in range(2, self.N + 1):
            stroke = self.plant.unit(k - 1).compensator_stroke
            v = float(dl[k - 2])
            if not abs(v) < stroke:
                raise LinearizeError(
                    f"compensator position of colour {k} = {v:g} m is outside the stroke "
                    f"+-{stroke:g} m ([unit_defaults] compensator_stroke); choose a smaller "
                    "offset")
            x[m.layout.index[f"dl{k}"]] = v
            w[m.layout.input_index[f"u{k}"]] = v
            if m.phase_actuator:  # ELS phase actuator: cylinder k turned by dl / r
                x[m.layout.index[f"th_p{k}"]] += v / self.plant.unit(k).cylinder_radius
                if m.doctor[k - 1]:  # its crank turns with it
                    uk = self.plant.unit(k)
                    x[m.layout.index[f"th_d{k}"]] += (v / uk.cylinder_radius * uk.gear_ratio
                                                      / uk.crank_gear_ratio)
        f = np.asarray(self._fun(x, w, p)[0]).ravel()
        free = set(self.frame.dropped) | {m.layout.index["th_m"]} | {
            m.layout.index[n] for n in m.layout.states if n.startswith("th_")}
        rows = [i for i in range(len(f)) if i not in free]
        if np.max(np.abs(f[rows])) > 1e-9:
            raise LinearizeError("parking the compensators did not give an equilibrium "
                                 f"(residual {np.max(np.abs(f[rows])):.3g}); the model's "
                                 "compensator equations changed")

    # ------------------------------------------------------------------
    def exact_plant(self, speed: float, *, compensator_positions: Sequence[float] | None = None
                    ) -> ExactPlant:
        """The rational core with exact delays at ``speed`` [m/s].

        Parameters
        ----------
        speed : float
            Line speed [m/s], inside the plant's operating range.
        compensator_positions : sequence of float, optional
            Parked compensator span-length changes dl_2..dl_N [m] (default 0).

        Returns
        -------
        ExactPlant
            ``(system, operating_point, delays, blade)``.

        Raises
        ------
        PlantFileError
            ``speed`` is outside the plant's range.
        TrimError
            The operating point was not found.
        """
        self.plant.check_speed(speed, "linearisation speed")
        model, fr, N = self.model, self.frame, self.N
        dl = None
        if compensator_positions is not None:
            dl = np.asarray(compensator_positions, dtype=float).ravel()
            if dl.shape != (N - 1,):
                raise LinearizeError(f"compensator_positions: expected {N - 1} values "
                                     f"(dl_2..dl_{N}), got {dl.size}")
        trims, resid = self._trims(speed, dl)
        evals = [self._fun(x, w, p) for x, w, p in trims]
        for e in evals:
            self._check_nips(np.asarray(e[4]).ravel(), speed)
        mean = [np.mean([np.asarray(e[i]) for e in evals], axis=0) for i in range(8)]
        f0, Jx, Jw, Jb, y0, Yx, Yw, Yb = mean
        f0, y0 = f0.ravel(), y0.ravel()
        x_op, w_op = trims[0][0], trims[0][1]  # the trim at the t = 0 crank angle

        # -- frame checks ------------------------------------------------
        P, M = fr.P, fr.M
        A_full = P @ Jx @ M
        scale = max(np.max(np.abs(A_full)), 1e-300)
        for i, j, ratio in fr.slaved:  # a stuck roll stays stuck (zeta' = 0)
            drift = np.max(np.abs((Jx[i] - ratio * Jx[j]) @ M))
            if drift > _EXACT_TOL * np.max(np.abs(Jx[i] @ M)) + 1e-300:
                raise RuntimeError(f"linearize: {model.layout.states[i]} is not slaved to "
                                   f"{model.layout.states[j]} (drift {drift:.3g}); the "
                                   "stick-slip equations changed, update _build_frame")
        for j in fr.dropped:
            if np.max(np.abs(P @ Jx[:, j])) > _EXACT_TOL * scale or np.any(Yx[:, j] != 0):
                raise RuntimeError(f"linearize: state {model.layout.states[j]} feeds the "
                                   "dynamics; it cannot be replaced by a delay channel")
        coupling = float(np.max(np.abs(P @ Jx @ fr.rigid)) / scale)
        periodic = any(model.doctor)
        if not periodic and coupling > _EXACT_TOL:
            raise RuntimeError(f"linearize: the model depends on absolute angles "
                               f"(relative coupling {coupling:.3g}) without a periodic effect")

        # -- rational core in the reduced frame -----------------------------
        om_p = np.array([y0[self.out_index[f"om_p{k}"]] for k in range(1, N + 1)])
        blade_col = -Jb / om_p[None, :]  # d f / d (torque on cylinder k)
        A = A_full
        B = np.hstack([P @ Jw[:, self._w_cols], P @ blade_col])
        Cy = Yx @ M
        Dy = np.hstack([Yw[:, self._w_cols], -Yb / om_p[None, :]])
        Wsel = np.hstack([Jw[:, self._w_cols], blade_col])  # rows of the full rhs
        oi = self.out_index
        idx = model.layout.index

        def row(name: str) -> tuple[np.ndarray, np.ndarray]:
            return Cy[oi[name]], Dy[oi[name]]

        def rate(state: str) -> tuple[np.ndarray, np.ndarray, float]:
            i = idx[state]
            return Jx[i] @ M, Wsel[i], float(f0[i])

        n_w = B.shape[1]
        names = list(fr.names)
        outputs = list(self.output_names)
        n_out = len(outputs)
        C0 = np.zeros((n_out, A.shape[0]))
        D0 = np.zeros((n_out, n_w))
        chans: list[tuple[str, str, float, int, np.ndarray, np.ndarray]] = []
        delays: list[UnitDelays] = []
        outputs_op: dict[str, float] = {}
        for j in range(N + 1):
            r = outputs.index(f"T_{j}")
            C0[r], D0[r] = row(f"T{j}")
            outputs_op[f"T_{j}"] = float(y0[oi[f"T{j}"]])
            outputs_op[f"eps_{j}"] = float(y0[oi[f"eps{j}"]])
        for k in range(1, N + 1):
            outputs_op[f"V_{k}"] = float(y0[oi[f"V{k}"]])
        offset = self.plant.sensor.sensor_offset
        g = 0.5 if self.plant.registration.compensator_geometry == "both_legs" else 0.0
        for k in range(2, N + 1):
            j = k - 1  # upstream cylinder; the compensator of colour k sits in span j
            r = outputs.index(f"e_{k}")
            C0_dl, D0_dl = row(f"dl{k}")
            rd = outputs.index(f"dl_{k}")
            C0[rd], D0[rd] = C0_dl, D0_dl
            V0 = float(y0[oi[f"V{j}"]])
            L0 = float(y0[oi[f"L{k}"]])
            Ld0 = float(y0[oi[f"Ldown{k}"]])
            l_nom = self.plant.unit(j).span_length
            mode = model.registration[k - 1]
            span = 1.0 if model.span_change[k - 1] else 0.0
            L_s = L0 if span else l_nom  # the span's length as the formula uses it
            tau2 = Ld0 / V0
            C_L, D_L = row(f"L{k}")
            C_arc_k, D_arc_k = row(f"arc{k}")
            C_arc_j, D_arc_j = row(f"arc{j}")
            C_V, D_V = row(f"V{j}")
            # the terms of de_k: immediate (c, d) and delay channels
            # (name, kind, tau, c, d); see each model's formula in
            # regctl.registration, expanded to first order about the trim
            imm_c, imm_d = -C_arc_k, -D_arc_k
            terms: list[tuple[str, str, float, np.ndarray, np.ndarray]] = []
            if mode == "material":
                # e = l - [A_k(t) - A_j(t - ta)] - arc_k(t) + arc_j(t - ta),
                # M(t) - M(t - ta) = m(t) = L/(1 + eps_j), M' = V_j/(1 + eps_{j-1}):
                #   d ta = (dm(t) - integral_{t-ta}^t dM') / M0',
                #   de = -integral dVnom_j - (Vnom0/M0')[dm - integral dM']
                #        - d arc_k(t) + d arc_j(t - ta)
                cM, dM, rM = rate(f"Mt{k}")
                eps_j0 = float(y0[oi[model.span_strain_name(j)]])
                m0 = L_s / (1 + eps_j0)
                tau1 = m0 / rM
                vn0 = float(y0[oi[f"Vnom{j}"]])
                C_e, D_e = row(model.span_strain_name(j))
                dm_c = span * C_L / (1 + eps_j0) - L_s * C_e / (1 + eps_j0) ** 2
                dm_d = span * D_L / (1 + eps_j0) - L_s * D_e / (1 + eps_j0) ** 2
                imm_c, imm_d = imm_c - (vn0 / rM) * dm_c, imm_d - (vn0 / rM) * dm_d
                C_vn, D_vn = row(f"Vnom{j}")
                terms.append(("tau1", "point", tau1, C_arc_j, D_arc_j))
                terms.append(("tau1", "window", tau1, (vn0 / rM) * cM - C_vn,
                              (vn0 / rM) * dM - D_vn))
                outputs_op[f"e_{k}"] = l_nom - vn0 * tau1
            else:
                # e = l - [I(t) - I(t - tau1)] - [arc_k(t) - arc_j(t - tau1)/(1 + eb)] - ...,
                # I' = V_j/(1 + eb); tau1 solves S_j(t) - S_j(t - tau1) = L (eq1 with
                # the span change) or l, S' = V_j:
                #   d tau1 = (dL(t - tau1) - integral_{t-tau1}^t dV_j) / V,
                #   d[I(t) - I(t - tau1)] = integral dI' + r' d tau1.
                # Arc deviations are zero at the trim, so d tau1 and d eb do not
                # multiply them; dl is constant there, so d tau2 drops out.
                cI, dI, rI = rate(f"Ic{k}")
                eps_bar = float(y0[oi[model.span_strain_name(j)]]
                                - y0[oi[model.inflow_strain_name(j - 1)]])
                cdiv = 1.0 / (1.0 + eps_bar)
                uses_L = mode == "eq1" and span
                tau1 = (L0 if uses_L else l_nom) / V0
                point_c = cdiv * C_arc_j - (rI / V0) * C_L * uses_L
                point_d = cdiv * D_arc_j - (rI / V0) * D_L * uses_L
                if mode == "eq1":
                    # eq 1's span change: - s [dl(t - tau2) - dl(t - tau1)]
                    #                     - s g [dl(t) - dl(t - tau2)]
                    point_c, point_d = point_c + span * C0_dl, point_d + span * D0_dl
                    imm_c, imm_d = imm_c - span * g * C0_dl, imm_d - span * g * D0_dl
                    if span:
                        terms.append(("tau2", "point", tau2, -span * (1 - g) * C0_dl,
                                      -span * (1 - g) * D0_dl))
                else:
                    # material tracking's compensator: - (s dl - L_s epsC)
                    C_c, D_c = row(f"epsC{k}")
                    imm_c = imm_c - span * C0_dl + L_s * C_c
                    imm_d = imm_d - span * D0_dl + L_s * D_c
                terms.append(("tau1", "point", tau1, point_c, point_d))
                terms.append(("tau1", "window", tau1, (rI / V0) * C_V - cI,
                              (rI / V0) * D_V - dI))
                dl0 = float(y0[oi[f"dl{k}"]]) if mode == "hybrid" else 0.0
                outputs_op[f"e_{k}"] = l_nom - rI * tau1 - span * dl0
            outputs_op[f"L_{k}"] = L0
            # the sensor reads the mark a web travel `offset` after the nip:
            # every term is delayed by delta (a window over [t - tau - delta,
            # t - delta] is the window of tau + delta less that of delta)
            delta = offset / float(y0[oi[f"V{k}"]]) if offset > 0 else 0.0
            if delta > 0:
                chans.append(("sensor", "point", delta, r, imm_c, imm_d))
                for name, kind, tau, c, d in terms:
                    chans.append((f"{name}+sensor", kind, tau + delta, r, c, d))
                    if kind == "window":
                        chans.append(("sensor", "window", delta, r, -c, -d))
            else:
                C0[r], D0[r] = imm_c, imm_d
                chans += [(name, kind, tau, r, c, d) for name, kind, tau, c, d in terms]
            # tau1: the web's transit of the span as it is (the hybrid's eq 1
            # part integrates over the nominal span's l/V, its compensator
            # term holding the span change)
            delays.append(UnitDelays(k, tau1 if mode == "material" else L0 / V0, tau2,
                                     onset=(tau2 if mode == "eq1" else 0.0) + delta))
        channels = tuple(DelayChannel(name, kind, tau, out, c, d)
                         for name, kind, tau, out, c, d in chans)
        # a_line is the rate of v_line: a sampled plant ramps v_line over a
        # sample at a_line (DelaySystem.ramps), as the press's reference does
        ramps = ((self.input_names.index("v_line"), self.input_names.index("a_line")),)
        system = with_command_rates(DelaySystem(A, B, C0, D0, channels, tuple(names),
                                                self.input_names, tuple(outputs), ramps))
        blade = self._blade(trims, evals, y0)
        op = LinearOperatingPoint(
            speed=float(speed),
            states={n: float(v) for n, v in zip(model.layout.states, x_op, strict=True)},
            inputs={n: float(v) for n, v in zip(model.layout.inputs, w_op, strict=True)},
            outputs=outputs_op, crank_phases=self.crank_phases, trim_residual=float(resid),
            periodic_coupling=coupling if periodic else 0.0,
            eccentricity=dict(self.eccentricity))
        return ExactPlant(system, op, tuple(delays), blade)

    def _blade(self, trims, evals, y0) -> BladeDisturbance:
        """Fourier series of the quasi-static blade torque over the crank phases."""
        N, M, oi = self.N, len(trims), self.out_index
        val = self.model.P.value
        om_m = float(np.mean([t[0][self.model.layout.index["om_m"]] for t in trims]))
        freq = np.array([om_m / (2 * np.pi * val(f"u{k}.crank_gear_ratio"))
                         for k in range(1, N + 1)])
        H = (M - 1) // 2
        tau = np.zeros((N, M))
        for i, e in enumerate(evals):
            y = np.asarray(e[4]).ravel()
            for k in range(1, N + 1):
                if f"Fpr{k}" in oi:
                    tau[k - 1, i] = -val(f"u{k}.cylinder_radius") * y[oi[f"Fpr{k}"]]
                if f"tau_d{k}" in oi:
                    # quasi-static crank: spring torque = -(crank load), eq 12;
                    # the station feels -tau_d / n_dr, i.e. -tau_d n_pr / n_dr at
                    # the cylinder (exact below the gearbox modes).
                    tau[k - 1, i] -= (val(f"u{k}.gear_ratio") / val(f"u{k}.crank_gear_ratio")
                                      * y[oi[f"tau_d{k}"]])
        phi = 2 * np.pi * np.arange(M) / M
        h = np.arange(1, H + 1)
        cos = 2 / M * tau @ np.cos(np.outer(phi, h)) if H else np.zeros((N, 0))
        sin = 2 / M * tau @ np.sin(np.outer(phi, h)) if H else np.zeros((N, 0))
        return BladeDisturbance(freq, cos, sin, tau.mean(axis=1))

    # ------------------------------------------------------------------
    def sample_period(self, op: LinearOperatingPoint, *, ts: float | None = None,
                      per_repeat: bool = False) -> float:
        """Validated sample period [s] for ``ts`` or one sample per repeat."""
        V = [op.outputs[f"V_{k}"] for k in range(1, self.N + 1)]
        # span time constants (l + dl)/V of eq 3: infeed, print-unit spans, exit
        spans = [self.plant.span_length(0) / V[0]]
        spans += [op.outputs[f"L_{j + 1}"] / V[j - 1] for j in range(1, self.N)]
        spans += [self.plant.span_length(self.N) / V[-1]]
        tc = min(spans)
        if per_repeat:
            if ts is not None:
                raise LinearizeError("give either a sample period ts or per_repeat=True, "
                                     "not both")
            rep = [self.plant.unit(k).circumference / V[k - 1] for k in range(1, self.N + 1)]
            if max(rep) - min(rep) > 1e-9 * max(rep):
                raise LinearizeError(
                    f"per-repeat sampling needs one repeat length, but the cylinder "
                    f"circumferences give repeat periods {min(rep):.4g}-{max(rep):.4g} s at "
                    f"{op.speed:g} m/s; use a fixed sample period (--ts) instead")
            ts = rep[0]
        if ts is None:
            raise LinearizeError("no sample period: give ts (seconds) or per_repeat=True")
        if isinstance(ts, bool) or not isinstance(ts, Real) or not math.isfinite(ts) or ts <= 0:
            raise LinearizeError(f"sample period ts = {ts!r} s: expected a positive number "
                                 "of seconds (e.g. 0.1), or per-repeat sampling")
        if ts > tc:
            raise LinearizeError(
                f"sample period ts = {ts:g} s is longer than the shortest span time constant "
                f"(l + dl)/V = {tc:.4g} s at {op.speed:g} m/s, so the plant could not be "
                f"controlled at that rate; choose ts <= {tc:.4g} s or per-repeat sampling "
                f"({self.plant.unit(1).circumference / V[0]:.4g} s)")
        return float(ts)

    def linearize(self, speed: float, *, ts: float | None = None, per_repeat: bool = False,
                  pade: int | None = None,
                  compensator_positions: Sequence[float] | None = None) -> LinearPlant:
        """Delay-augmented linear plant at ``speed`` [m/s].

        Give exactly one of ``ts`` (discrete, fixed period [s]),
        ``per_repeat=True`` (discrete, one sample per print repeat) or ``pade``
        (continuous, Padé order).  See :func:`linearize`.
        """
        chosen = (ts is not None) + bool(per_repeat) + (pade is not None)
        if chosen != 1:
            raise LinearizeError("give exactly one of ts=SECONDS, per_repeat=True or "
                                 f"pade=ORDER (got ts={ts!r}, per_repeat={per_repeat!r}, "
                                 f"pade={pade!r})")
        ex = self.exact_plant(speed, compensator_positions=compensator_positions)
        if pade is not None:
            return self.realize(ex, pade=pade)
        return self.realize(ex, ts=ts, per_repeat=per_repeat)

    def realize(self, exact: ExactPlant, *, ts: float | None = None, per_repeat: bool = False,
                pade: int | None = None) -> LinearPlant:
        """Realise an :meth:`exact_plant` result: discrete (``ts`` or
        ``per_repeat``) or continuous with Padé delays (``pade``)."""
        system, op, delays, blade = exact
        if pade is not None:
            if isinstance(pade, bool) or not isinstance(pade, (int, np.integer)):
                raise LinearizeError(f"Padé order {pade!r}: expected an integer")
            try:
                real = _pade(system, int(pade))
            except ValueError as err:
                raise LinearizeError(str(err)) from err
            return LinearPlant(self.plant.name, op.speed, "pade", 0.0, False, int(pade), real,
                               system.inputs, system.outputs, delays, op, system, blade)
        T = self.sample_period(op, ts=ts, per_repeat=per_repeat)
        try:
            real = discretize(system, T)
        except ValueError as err:
            raise LinearizeError(f"at {op.speed:g} m/s: {err}") from err
        ds = tuple(dataclasses.replace(d, tau1_samples=d.tau1 / T, tau2_samples=d.tau2 / T)
                   for d in delays)
        return LinearPlant(self.plant.name, op.speed, "discrete", T, bool(per_repeat), None,
                           real, system.inputs, system.outputs, ds, op, system, blade)


_pade = pade  # the keyword ``pade`` shadows the function inside methods


def with_command_rates(system: DelaySystem) -> DelaySystem:
    """``system`` with a rate partner ``udot_k`` [m/s] for every command
    ``u_k``: a sampled plant then ramps u_k at udot_k over a sample, u_k being
    its mid-sample value (:class:`~regctl.delays.DelaySystem` ``ramps``).
    udot_k = 0 is the held (zero-order-hold) command.  A command ramped from
    knot to knot over each repeat (``command_hold = "ramp"`` of the coupled
    designs) is ``u_k = (U[n] + U[n+1]) / 2``, ``udot_k = (U[n+1] - U[n]) / T``.
    The rate has no effect of its own (its core column is zero): it only
    shapes the command within a sample, so a continuous (Padé) plant or a
    frequency response does not respond to it."""
    u = [i for i, n in enumerate(system.inputs) if n.startswith("u_")]
    if not u or any(n.startswith("udot_") for n in system.inputs):
        return system
    m = len(system.inputs)
    k = len(u)
    names = system.inputs + tuple(f"udot_{system.inputs[i][2:]}" for i in u)
    pad = np.zeros((system.B.shape[0], k))
    chans = tuple(dataclasses.replace(ch, d=np.r_[ch.d, np.zeros(k)])
                  for ch in system.channels)
    return DelaySystem(system.A, np.hstack([system.B, pad]), system.C,
                       np.hstack([system.D, np.zeros((system.D.shape[0], k))]), chans,
                       system.states, names, system.outputs,
                       system.ramps + tuple((i, m + j) for j, i in enumerate(u)))


def linearize(plant: Plant, speed: float, *, ts: float | None = None, per_repeat: bool = False,
              pade: int | None = None, crank_phases: int = 8,
              compensator_positions: Sequence[float] | None = None) -> LinearPlant:
    """Linearise ``plant`` at line speed ``speed`` into a delay-free plant.

    Parameters
    ----------
    plant : Plant
    speed : float
        Line speed [m/s].
    ts : float, optional
        Discrete time, fixed sample period [s]; the fractional part of the
        delays by the modified z-transform (exact for held inputs).
    per_repeat : bool
        Discrete time, one sample per print repeat (``circumference / speed``):
        the delays are a fixed number of samples at every speed.
    pade : int, optional
        Continuous time with Padé delays of this order.
    crank_phases : int
        Crank angles the doctor-blade linearisation is averaged over.
    compensator_positions : sequence of float, optional
        Parked compensator offsets dl_2..dl_N [m].

    Returns
    -------
    LinearPlant

    Raises
    ------
    PlantFileError
        The speed is outside the plant's range.
    LinearizeError
        Bad sample period (not positive, longer than the span time constant)
        or option.
    TrimError
        No operating point.

    Examples
    --------
    >>> from regctl.plant import load_plant
    >>> lp = linearize(load_plant("press2"), 1.0, per_repeat=True)
    >>> lp.ss.input_labels[:2]
    ['u_2', 'T_infeed']
    """
    return Linearizer(plant, crank_phases=crank_phases).linearize(
        speed, ts=ts, per_repeat=per_repeat, pade=pade,
        compensator_positions=compensator_positions)


# --------------------------------------------------------------------------
# Speed grids and files
# --------------------------------------------------------------------------


_PER_REPEAT: dict = {}
_LINEARIZERS: dict = {}


def per_repeat_plant(plant: Plant, speed: float, samples: int = 1) -> LinearPlant:
    """:func:`linearize` ``(plant, speed, per_repeat=True)``, kept per process
    (keyed by the plant's fingerprint and the speed): the closed-loop
    comparison, the Smith mismatch check and the scheduled prediction of a
    speed ramp (:mod:`regctl.linear_sim`, ~20 speeds) ask for the same plants
    again.  One :class:`Linearizer` per plant serves every speed (its set-up
    is most of a single linearisation's cost).

    ``samples`` > 1: ``samples`` samples per print repeat (``ts`` =
    circumference / (samples speed)), whose delays are as many times more
    samples at every speed (fractional ones exact, modified z-transform), so
    that such plants too share their state at every speed (the ramp plan's
    register between its knots, :mod:`regctl.design.ramp_plan`)."""
    fp = plant.fingerprint()
    key = (fp, float(speed)) if samples == 1 else (fp, float(speed), int(samples))
    if key not in _PER_REPEAT:
        if fp not in _LINEARIZERS:
            _LINEARIZERS[fp] = Linearizer(plant)
        lin = _LINEARIZERS[fp]
        _PER_REPEAT[key] = lin.linearize(float(speed), per_repeat=True) if samples == 1 else \
            lin.linearize(float(speed), ts=plant.unit(1).circumference / (samples * speed))
    return _PER_REPEAT[key]
