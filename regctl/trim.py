"""Operating point (trim) of the press model at a line speed.

At a constant line speed every body turns at its synchronous speed (shaft
omega_ref, cylinder omega_ref / n_pr, crank omega_ref / n_dr, impression roll
stuck to its cylinder) and the unknowns are the static quantities: spring
wind-ups (angle offsets), the web strains, and the integrator states of the
motor speed loop and the two pull-roll tension loops.  They solve
``f(x, w, p)[accelerations, strain rates, loop integrators] = 0`` by Newton's
method with the exact CasADi Jacobian of the same right-hand side the
simulator integrates.

Periodic effects (doctor-blade crank, eccentricity) have no equilibrium: the
trim freezes them at the crank/cylinder angle of t = 0 (a quasi-static
equilibrium).  Their torque there is tiny (see the plant file), so the
simulation starts within micrometres of the periodic orbit.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import RegctlError
from .model import PressModel


class TrimError(RegctlError, RuntimeError):
    """The operating point could not be found."""


@dataclass(frozen=True)
class OperatingPoint:
    """A trimmed state.

    Attributes
    ----------
    speed : float
        Line speed [m/s].
    x : numpy.ndarray
        Full state vector (layout of the model).
    w : numpy.ndarray
        Input vector used.
    residual : float
        Max-norm of the residual at the solution.
    iterations : int
    """

    speed: float
    x: np.ndarray
    w: np.ndarray
    residual: float
    iterations: int


def _unknowns(model: PressModel) -> tuple[list[str], list[str]]:
    """Unknown state names and the derivative rows that must vanish."""
    L = model.layout.states
    unknown, rows = [], []
    for name in L:
        stem = name.rstrip("0123456789")
        if stem in ("th_q", "th_p", "th_d"):
            unknown.append(name)
            rows.append("om" + name[2:])
        elif stem == "eps":
            unknown.append(name)
            rows.append(name)
        elif name in ("z_m",):
            unknown.append(name)
            rows.append("om_m")
        elif stem == "z_p":  # ELS servo integrator: holds the cylinder's load
            unknown.append(name)
            rows.append(name)
        elif name in ("vp3", "z3", "vp4", "z4"):
            unknown.append(name)
    # pull rolls: vp3 <- d(vp3)=0, z3 <- d(z3)=0 (tension error), same for 4
    rows += ["vp3", "z3", "vp4", "z4"]
    for j in model.cooled:  # cooling rollers: strain, speed, loop integrators
        unknown += [f"epsd{j}", f"omc{j}", f"zwc{j}", f"ztc{j}"]
        # b's strain rate; tension error (fixes the speed); speed error (fixes
        # the tension integrator); torque balance (fixes the speed integrator)
        rows += [f"epsd{j}", f"ztc{j}", f"zwc{j}", f"omc{j}"]
    return unknown, rows


def trim(model: PressModel, speed: float, *, infeed_tension: float | None = None,
         exit_tension: float | None = None, p: np.ndarray | None = None,
         tol: float = 1e-9, max_iter: int = 40) -> OperatingPoint:
    """Operating point of ``model`` at line speed ``speed`` [m/s].

    Raises
    ------
    TrimError
        Newton's method did not converge (the message says how far it got).
    """
    pl = model.plant
    T0 = pl.line.infeed_tension if infeed_tension is None else infeed_tension
    TN = pl.line.exit_tension if exit_tension is None else exit_tension
    w = model.input_vector(v_ref=speed, T0_ref=T0, TN_ref=TN, splice_at=1e30)
    pnum = model.P.numeric if p is None else p
    idx = model.layout.index
    unknown, rows = _unknowns(model)
    y = ca.SX.sym("y", len(unknown))

    u1 = pl.unit(1)
    om_ref = speed * u1.gear_ratio / u1.cylinder_radius
    # Assemble x(y): synchronous speeds, zero motor angle, unknowns from y.
    x_expr = [ca.SX(0)] * len(model.layout.states)
    x_expr = ca.SX.zeros(len(model.layout.states))
    x_expr[idx["om_m"]] = om_ref
    ysub = {name: y[i] for i, name in enumerate(unknown)}
    for name, i in idx.items():
        if name in ysub:
            x_expr[i] = ysub[name]
    P = model.u  # symbolic unit parameters
    for k in range(1, model.N + 1):
        pk = P[k - 1]
        n = pk["n"]
        om_p = om_ref / n
        if model.compliant:
            x_expr[idx[f"om_q{k}"]] = om_ref
            x_expr[idx[f"om_p{k}"]] = om_p
            if model.doctor[k - 1]:
                x_expr[idx[f"om_d{k}"]] = om_ref / pk["ndr"]
        if model.electronic:  # ELS: cylinder and crank on the master's speed
            x_expr[idx[f"om_p{k}"]] = om_p
            if model.doctor[k - 1]:
                x_expr[idx[f"om_d{k}"]] = om_ref / pk["ndr"]
        if model.slip[k - 1]:
            th_p = x_expr[idx[f"th_p{k}"]] if (model.compliant or model.electronic) else 0
            R = pk["r"]
            if model.ecc[k - 1]:
                R = R + model.ec["a"] * ca.cos(th_p + model.ec["phi"])
            x_expr[idx[f"om_i{k}"]] = R / pk["ri"] * om_p
            x_expr[idx[f"stuck{k}"]] = 1
    f = ca.substitute(model.rhs, model.x, x_expr)
    res = ca.vertcat(*[f[idx[r]] for r in rows])
    # scale rows: angles/accelerations vs strain rates vs tension errors
    F = ca.Function("trim_res", [y, model.w, model.p], [res, ca.jacobian(res, y), x_expr])

    y0 = np.zeros(len(unknown))
    for i, name in enumerate(unknown):
        if name.startswith("eps"):
            y0[i] = T0 / pl.web.stiffness
        elif name in ("vp3", "vp4"):
            y0[i] = speed
        elif name.startswith("omc"):  # cooling roller at the web's speed
            y0[i] = speed / pl.cooling.params.radius
    # cylinder/crank offsets start at the rigid-body positions
    for i, name in enumerate(unknown):
        if name.startswith("th_d"):
            k = int(name[4:])
            y0[i] = pl.unit(k).crank_phase
    yk = y0
    norm = np.inf
    for it in range(1, max_iter + 1):
        r, J, _ = F(yk, w, pnum)
        r = np.asarray(r).ravel()
        J = np.asarray(J)
        norm = float(np.max(np.abs(r)))
        if not np.all(np.isfinite(r)):
            break
        if norm < tol:
            xs = np.asarray(F(yk, w, pnum)[2]).ravel()
            _check_nips(model, xs, w, pnum, speed)
            return OperatingPoint(speed, xs, w, norm, it)
        try:
            dy = np.linalg.solve(J, -r)
        except np.linalg.LinAlgError as err:
            raise TrimError(
                f"{pl.source}: trim at {speed:g} m/s: singular Jacobian at iteration {it}; "
                "the plant may have a free rigid-body mode (check stiffnesses and the shaft tree): "
                + free_mode_suspects(model, unknown, J)
            ) from err
        if not np.all(np.isfinite(dy)):
            raise TrimError(
                f"{pl.source}: trim at {speed:g} m/s: the Newton step is not finite at "
                f"iteration {it} (a near-singular Jacobian): "
                + free_mode_suspects(model, unknown, J))
        yk = yk + dy
        if np.max(np.abs(dy) / (1e-3 + np.abs(yk))) < 1e-13 and norm < 1e3 * tol:
            xs = np.asarray(F(yk, w, pnum)[2]).ravel()
            _check_nips(model, xs, w, pnum, speed)
            return OperatingPoint(speed, xs, w, norm, it)
    raise TrimError(
        f"{pl.source}: trim at {speed:g} m/s did not converge: residual {norm:.3g} after "
        f"{max_iter} Newton iterations; check that the tension set-points and the speed are "
        "reachable (nip force, torque limit) or raise max_iter"
    )


def _state_words(name: str, n: int) -> tuple[str, int | None]:
    """What a trim unknown is, in words, and the unit or span it belongs to."""
    stem, num = name.rstrip("0123456789"), name[len(name.rstrip("0123456789")):]
    k = int(num) if num else None
    words = {"th_q": "shaft-station angle of unit {k}", "th_p": "cylinder angle of unit {k}",
             "th_d": "doctor-blade crank angle of unit {k}", "eps": "web strain of span {k}",
             "z_m": "motor speed-loop integrator", "vp": "pull roll {k} speed",
             "z_p": "servo position-loop integrator of unit {k}",
             "z": "pull roll {k} tension-loop integrator"}
    return words.get(stem, name).format(k=k), k


def _responsible(name: str, n: int) -> list[tuple[str, int | None, str]]:
    """Parameters that fix a trim unknown: (section, unit or None, key)."""
    stem, k = name.rstrip("0123456789"), _state_words(name, n)[1]
    if stem == "th_q":
        return [("units", k, "shaft_stiffness"), ("units", k, "gear_ratio")]
    if stem == "th_p":
        return [("units", k, "gearbox_stiffness"), ("units", k, "gear_ratio"),
                ("units", k, "cylinder_radius")]
    if stem == "th_d":
        return [("units", k, "crank_gear_ratio"),
                ("effects.doctor_blade", None, "crank_gearbox_stiffness"),
                ("effects.doctor_blade", None, "crank_radius")]
    if stem == "eps":
        web = [("web", None, "modulus"), ("web", None, "width"), ("web", None, "thickness")]
        if k == 0:
            return web + [("pull_rolls", None, "infeed_span_length")]
        if k == n:
            return web + [("pull_rolls", None, "exit_span_length")]
        return web + [("units", k, "span_repeats"), ("units", k, "cylinder_radius")]
    if name == "z_m":  # free when the drive's torque is at its limit
        return [("motor", None, "speed_bandwidth"), ("motor", None, "torque_limit")]
    if stem in ("vp", "z"):
        span = "infeed_span_length" if k == 3 else "exit_span_length"
        return [("pull_rolls", None, "tension_bandwidth"),
                ("pull_rolls", None, "drive_time_constant"), ("pull_rolls", None, span)]
    return []


def _value(plant, section: str, unit: int | None, key: str) -> float | None:
    if section == "units":
        obj = plant.unit(min(unit, plant.n_units))
    elif section.startswith("effects."):
        obj = plant.effect(section.split(".", 1)[1]).params
    else:
        obj = getattr(plant, section)
    v = getattr(obj, key, None)
    return float(v) if isinstance(v, (int, float)) else None


def free_mode_suspects(model: PressModel, unknown: list[str], J: np.ndarray) -> str:
    """Name the trim unknowns a singular Jacobian leaves free and the plant
    parameters most likely responsible.

    The free direction is the right singular vector of the column-scaled
    Jacobian with the smallest singular value (an unknown whose column is
    zero is free by itself); the unknowns with a large share of it are the
    mode.  The parameters that hold those unknowns in place (stiffnesses,
    ratios, radii, the web's section) are ranked by how far they are, in
    decades, from the shipped press8's values: a mistyped exponent or unit
    leads the list.
    """
    from .plant import load_plant  # the reference press (lazy: plant loads this module's users)

    plant = model.plant
    n = plant.n_units
    J = np.where(np.isfinite(J), J, 0.0)
    norms = np.linalg.norm(J, axis=0)
    if np.any(norms == 0):
        share = (norms == 0).astype(float)
    else:
        _, _, vt = np.linalg.svd(J / norms)
        share = np.abs(vt[-1]) / np.max(np.abs(vt[-1]))
    free = [unknown[i] for i in np.argsort(-share) if share[i] > 0.3][:6]
    states = ", ".join(f"{nm} ({_state_words(nm, n)[0]})" for nm in free)
    try:
        ref = load_plant("press8")
    except RegctlError:  # pragma: no cover - the shipped press always loads
        ref = None
    found: dict[tuple[str, str, float], list] = {}
    for nm in free:
        for section, unit, key in _responsible(nm, n):
            value = _value(plant, section, unit, key)
            if value is None:
                continue
            rv = _value(ref, section, unit, key) if ref is not None else None
            dist = (abs(np.log10(value / rv)) if rv and value > 0 else 0.0)
            entry = found.setdefault((section, key, value), [dist, rv, []])
            if unit is not None and unit not in entry[2]:
                entry[2].append(unit)
    ranked = sorted(found.items(), key=lambda kv: -kv[1][0])[:3]
    lead = ""
    if ref is not None and not any(d > 1.0 for _, (d, _, _) in ranked):
        # the mode's own parameters look ordinary: what else in the file is far off?
        far = _far_from(plant, ref)
        if far:
            ranked, lead = far, "the mode's own parameters are near press8's; furthest " \
                "from press8's values in the file: "
    names = []
    for (section, key, value), (dist, rv, units) in ranked:
        where = (f"[[units]] {key} of unit{'s' if len(units) > 1 else ''} "
                 f"{', '.join(map(str, sorted(units)))}" if section == "units"
                 else f"[{section}] {key}")
        names.append(f"{where} = {value:g}"
                     + (f" (press8: {rv:g}, {dist:.1f} decades off)" if rv else ""))
    return (f"the mode moves {states or 'no single state'}; "
            + (lead or "the parameters most likely responsible: ")
            + ("; ".join(names) if names else "none identified"))


def _far_from(plant, ref) -> list:
    """Numeric parameters of ``plant`` more than a decade from ``ref``'s, furthest first,
    in the shape :func:`free_mode_suspects` ranks (at most 3)."""
    import dataclasses

    found: dict[tuple[str, str, float], list] = {}
    tables = [(name, None, getattr(plant, name), getattr(ref, name))
              for name in ("line", "web", "motor", "pull_rolls")]
    tables += [("units", u.number, u, ref.unit(min(u.number, ref.n_units)))
               for u in plant.units]
    for section, unit, obj, robj in tables:
        for f in dataclasses.fields(obj):
            v, rv = getattr(obj, f.name), getattr(robj, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 \
                    or not isinstance(rv, (int, float)) or not rv > 0:
                continue
            dist = abs(float(np.log10(v / rv)))
            if dist > 1.0:
                entry = found.setdefault((section, f.name, float(v)), [dist, float(rv), []])
                if unit is not None:
                    entry[2].append(unit)
    return sorted(found.items(), key=lambda kv: -kv[1][0])[:3]


def _check_nips(model: PressModel, x: np.ndarray, w: np.ndarray, p: np.ndarray,
                speed: float) -> None:
    """The trim assumes every nip stuck; refuse an operating point where the
    static friction could not hold it (the web would slip at rest)."""
    units = [k for k in range(1, model.N + 1) if model.slip[k - 1]]
    if not units:
        return
    f = ca.Function("trim_nips", [model.x, model.w, model.p],
                    [ca.vertcat(*[model.alg[f"Freq{k}"] for k in units]),
                     ca.vertcat(*[model.alg[f"Fcap{k}"] for k in units])])
    req, cap = (np.asarray(v).ravel() for v in f(x, w, p))
    for k, r, c in zip(units, req, cap, strict=True):
        if abs(r) > c:
            raise TrimError(
                f"{model.plant.source}: trim at {speed:g} m/s: nip {k} cannot hold the web at "
                f"rest: it needs {abs(r):.4g} N of friction, the static limit mu_sw F_N is "
                f"{c:.4g} N; raise units nip_force (unit {k}) or lower the tension differential")
