"""Independent oracles for the control tests (issue 20, section 5).

Nothing here calls regctl's margin, loop, frequency-response or
closed-loop code.  The inputs are

* the linear plant's dense state-space matrices (``lp.A``, ``lp.B``,
  ``lp.C``, ``lp.D``, with the inputs and outputs picked by name), sampled
  once per print repeat: the web's transport delays are whole samples there,
  held in the realisation's delay registers, so the plant evaluated at
  z = e^{jwTs} is the exact-delay loop of the sampled controller, and
* the numbers of a gains document (the dict :func:`regctl.design.engine.design`
  returns or :func:`~regctl.design.engine.load_gains` reads),

and the controllers are written out here again from the run-time
controllers' equations (velocity-form PID, Smith predictor acting on
e + (1 - z^-d) P0 u, current-estimate Kalman filter with du = -K xhat).
Margins come from python-control (``control.frd`` and
``control.stability_margins``), closed-loop poles from python-control
interconnections (``control.ss``, ``control.tf``, ``control.feedback``).
"""

from __future__ import annotations

import math

import control
import numpy as np


# ------------------------------------------------------------------ plant
def plant_matrices(lp, inputs: list[str], outputs: list[str]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dense (A, B, C, D) of the linear plant from ``inputs`` to ``outputs``
    (no state removed)."""
    ii = [lp.inputs.index(n) for n in inputs]
    oo = [lp.outputs.index(n) for n in outputs]
    return lp.A, lp.B[:, ii], lp.C[oo], lp.D[np.ix_(oo, ii)]


def grid(ts: float, n: int = 3000) -> np.ndarray:
    """Frequencies from 1e-5 of Nyquist to just below it [rad/s]."""
    wn = math.pi / ts
    return np.geomspace(wn * 1e-5, wn * (1 - 1e-7), n)


def resolved_grid(ts: float, *state_matrices, n: int = 3000) -> np.ndarray:
    """:func:`grid` plus 201 points across each lightly damped mode (pole
    radius within 0.98..1) of the given state matrices: the coupled
    controller's blade oscillators (pole radius 0.9995) make features in the
    loop a few 1e-4 rad/s wide, narrower than a log grid's spacing there."""
    w = [grid(ts, n)]
    for A in state_matrices:
        for lam in np.linalg.eigvals(np.asarray(A, float)):
            r = abs(lam)
            if 0.98 < r < 1 and abs(np.angle(lam)) > 1e-6:
                w0, bw = abs(np.angle(lam)) / ts, -math.log(r) / ts
                w.append(w0 + bw * np.linspace(-40.0, 40.0, 201))
    out = np.unique(np.concatenate(w))
    return out[(out > 0) & (out < math.pi / ts)]


def dense_response(A, B, C, D, z: np.ndarray) -> np.ndarray:
    """``C (zI - A)^-1 B + D`` by one dense solve per z, shape (len(z), p, m)."""
    A, B, C, D = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B, C, D))
    eye = np.eye(A.shape[0])
    return np.array([C @ np.linalg.solve(zi * eye - A, B) + D for zi in z])


def siso_plant(lp, k: int, w: np.ndarray) -> np.ndarray:
    """P_k(e^{jwTs}) of ``u_k -> e_k``."""
    z = np.exp(1j * w * lp.dt)
    return dense_response(*plant_matrices(lp, [f"u_{k}"], [f"e_{k}"]), z)[:, 0, 0]


# ------------------------------------------------------------ controllers
def pid_response(kp: float, ki: float, kd: float, ts: float, w: np.ndarray) -> np.ndarray:
    """C(z) of the velocity-form PID u_n = u_{n-1} - [kp (e_n - e_{n-1})
    + ki Ts e_n + kd (e_n - 2 e_{n-1} + e_{n-2}) / Ts], as u = -C e."""
    zi = np.exp(-1j * w * ts)  # z^-1
    return kp + ki * ts / (1 - zi) + kd * (1 - zi) / ts


def pid_tf(kp: float, ki: float, kd: float, ts: float):
    """The same C(z) as a python-control transfer function."""
    # C = [kp (1 - z^-1) + ki Ts + kd (1 - z^-1)^2 / Ts] / (1 - z^-1), times z^2 / z^2
    num = [kp + ki * ts + kd / ts, -kp - 2 * kd / ts, kd / ts]
    return control.tf(num, [1.0, -1.0, 0.0], ts)


def smith_response(loop: dict, ts: float, w: np.ndarray) -> np.ndarray:
    """K(z) of a Smith predictor's loop entry (u = -K e): the PI acts on
    c = e + (1 - z^-d) P0 u with P0 = (A, B, C0) of the gains file's internal
    model, so K = Cpi / (1 + Cpi (1 - z^-d) P0)."""
    m = loop["internal_model"]
    z = np.exp(1j * w * ts)
    P0 = dense_response(m["A"], m["B"], m["C0"], [[0.0]], z)[:, 0, 0]
    d = int(loop["delay_samples"])
    G = (1 - z ** (-d)) * P0
    Cpi = pid_response(loop["kp"], loop["ki"], 0.0, ts, w)
    return Cpi / (1 + Cpi * G)


def smith_system(loop: dict, ts: float):
    """The Smith predictor's K(z) as a python-control system (e -> -u)."""
    m = loop["internal_model"]
    A, B, C0 = (np.asarray(m[n], float) for n in ("A", "B", "C0"))
    p0 = control.ss(A, B, C0, np.zeros((1, 1)), ts)
    d = int(loop["delay_samples"])
    shift = control.tf([1.0], [1.0] + [0.0] * d, ts) if d else 1.0
    G = control.ss(p0 - p0 * shift)
    return control.feedback(control.ss(pid_tf(loop["kp"], loop["ki"], 0.0, ts)), G, sign=-1)


def observer_matrices(entry: dict) -> tuple[np.ndarray, ...]:
    """(Ak, Bk, Ck, Dk) of the coupled LQG of a schedule entry, u = K(z) y
    with y = [marks e, load-cell tension deviations T].

    Written from the run-time filter: xhat = xp + F (y - Cm xp) with F the
    steady Kalman gain on the estimated states; du = -K xhat;
    u = xhat_u + du; xp+ = A xhat + B du, except the integrators, which add
    the measured error: q+ = q + e.
    """
    A, B, Cm, K, P, Rn = (np.asarray(entry[n], float) for n in ("A", "B", "Cm", "K", "P_kf",
                                                                 "Rn"))
    est = np.asarray(entry["est"], int)
    assert len(entry.get("known", [])) == 0, "a preview design's loop is not modelled here"
    dims = entry["dims"]
    n, m, ne = dims["plant"], dims["u"], dims["e"]
    na, ny = A.shape[0], Cm.shape[0]
    C = Cm[:, est]
    F = np.zeros((na, ny))
    F[est] = P @ C.T @ np.linalg.inv(C @ P @ C.T + Rn)
    M = np.eye(na) - F @ Cm  # xhat = M xp + F y
    Eu = np.eye(na)[n:n + m]
    iq = np.arange(n + m, n + m + ne)
    Ck, Dk = (Eu - K) @ M, (Eu - K) @ F
    Ak, Bk = (A - B @ K) @ M, (A - B @ K) @ F
    Ak[iq] = np.eye(na)[iq]
    Bk[iq] = 0.0
    Bk[iq, np.arange(ne)] = 1.0
    return Ak, Bk, Ck, Dk


def coupled_plant(lp, entry: dict, n_units: int) -> tuple[control.StateSpace, list[str]]:
    """The plant the coupled controller drives, u (or the knots of ramped
    commands) -> y = [e, T], as a python-control system; and the names of y.

    A ramped command joins knot v[n-1] to v[n] over repeat n: the
    per-repeat plant's mid-repeat level input is (1 + z^-1)/2 v and its rate
    input (1 - z^-1)/Ts v."""
    ts = lp.dt
    u = [f"u_{k}" for k in range(2, n_units + 1)]
    y = [f"e_{k}" for k in range(2, n_units + 1)] + \
        [f"T_{j}" for j in range(n_units + 1)][:entry["dims"]["T"]]
    if entry.get("command_hold", "step") != "ramp":
        return control.ss(*plant_matrices(lp, u, y), ts), y
    udot = [f"udot_{k}" for k in range(2, n_units + 1)]
    p = control.ss(*plant_matrices(lp, u + udot, y), ts)
    m = len(u)
    level = control.tf([0.5, 0.5], [1.0, 0.0], ts)
    rate = control.tf([1 / ts, -1 / ts], [1.0, 0.0], ts)
    knots = control.ss(np.zeros((m, m)), np.eye(m), np.r_[0.5 * np.eye(m), -np.eye(m) / ts],
                       np.r_[0.5 * np.eye(m), np.eye(m) / ts], ts)
    # knots is [level; rate] of v: state s = v[n-1]
    assert np.allclose(knots[0, 0](1j), level(1j))
    assert np.allclose(knots[m, 0](1j), rate(1j))
    return control.series(knots, p), y


def coupled_loop(lp, entry: dict, n_units: int, w: np.ndarray) -> np.ndarray:
    """The coupled loop broken at the plant input, L = -K P, (len(w), m, m)."""
    p, _ = coupled_plant(lp, entry, n_units)
    z = np.exp(1j * w * lp.dt)
    Pz = dense_response(p.A, p.B, p.C, p.D, z)
    Kz = dense_response(*observer_matrices(entry), z)
    return -np.einsum("wij,wjk->wik", Kz, Pz)


def entry_loops(doc: dict, index: int, lp, w: np.ndarray) -> dict[int, np.ndarray]:
    """Colour k -> the loop-at-a-time transfer L_k of schedule entry ``index``
    on the frequencies w (negative-feedback convention, the others closed)."""
    entry = doc["schedule"][index]
    strategy, ts = doc["strategy"], entry["sample_time_s"]
    assert math.isclose(ts, lp.dt, rel_tol=1e-12)
    out = {}
    if strategy in ("pid", "smith"):
        for key, g in entry["loops"].items():
            k = int(key)
            K = (pid_response(g["kp"], g["ki"], g["kd"], ts, w) if strategy == "pid"
                 else smith_response(g, ts, w))
            out[k] = K * siso_plant(lp, k, w)
        return out
    L = coupled_loop(lp, entry, doc["n_units"], w)
    m = L.shape[1]
    S = np.linalg.inv(np.eye(m)[None] + L)
    # loop i broken with the others closed: 1 + L_i = 1 / S_ii
    return {k: 1.0 / S[:, i, i] - 1.0 for i, k in enumerate(range(2, doc["n_units"] + 1))}


# ---------------------------------------------------------------- margins
def margins(L: np.ndarray, w: np.ndarray) -> dict[str, float]:
    """Gain, phase and delay margins and Ms of a SISO loop by python-control
    (``stability_margins`` on ``control.frd(L, w)``).

    ``gain_margin``: the smallest factor > 1 by which the gain may grow;
    ``phase_margin`` [deg]: the smallest over the gain crossovers;
    ``delay_margin`` [s]: min over the crossovers of the phase lag that puts
    L on -1 divided by the crossover frequency; ``ms`` = 1 / min |1 + L|.
    """
    gm, pm, sm, _wpc, wgc, _wms = control.stability_margins(control.frd(L, w),
                                                             returnall=True)
    gm, pm, wgc = (np.atleast_1d(np.asarray(x, float)) for x in (gm, pm, wgc))
    up = gm[gm > 1]
    lag = np.radians(np.mod(pm, 360.0))  # pm = arg L + 180 deg: the lag to -1
    return {"gain_margin": float(up.min()) if up.size else math.inf,
            "phase_margin": float(np.min(np.abs(pm))) if pm.size else math.inf,
            "delay_margin": float(np.min(lag / wgc)) if pm.size else math.inf,
            "ms": 1.0 / float(np.min(sm)),
            "crossover": float(wgc[np.argmin(np.abs(pm))]) if pm.size else math.nan}


def sensitivity_at(L_of, w_lines: np.ndarray) -> np.ndarray:
    """|S| = 1 / |1 + L| at the frequencies ``w_lines`` (``L_of(w) -> L``)."""
    return 1.0 / np.abs(1.0 + L_of(np.asarray(w_lines, float)))


def blade_line_frequencies(plant, speed: float, ts: float) -> np.ndarray:
    """The doctor blades' crank fundamentals and second harmonics below the
    loop's Nyquist frequency [rad/s], from the plant file's gearing:
    f = V n_pr / (2 pi r n_dr)."""
    eff = plant.effect("doctor_blade")
    f = {speed * plant.unit(k).gear_ratio / (2 * math.pi * plant.unit(k).cylinder_radius
                                             * plant.unit(k).crank_gear_ratio)
         for k in eff.units}
    w = 2 * math.pi * np.array(sorted(h * x for x in f for h in (1, 2)))
    return w[w < math.pi / ts]


# ------------------------------------------------------------ closed loop
def closed_loop_poles(doc: dict, index: int, lp, *, gain: float = 1.0,
                      delay: int = 0) -> np.ndarray:
    """Poles of the closed loop of schedule entry ``index`` built with
    python-control: the plant's full realisation and the controller from the
    gains numbers (for the coupled designs the Kalman filter included), in
    feedback; the plant's input scaled by ``gain`` and delayed by ``delay``
    more samples (1, 0: the designed loop)."""
    entry = doc["schedule"][index]
    ts = entry["sample_time_s"]
    strategy = doc["strategy"]
    extra = control.ss(control.tf([gain], [1.0] + [0.0] * delay, ts))
    if strategy in ("pid", "smith"):
        assert doc["n_units"] == 2, "the per-unit oracle closes one loop"
        g = entry["loops"]["2"]
        p = control.series(extra, control.ss(*plant_matrices(lp, ["u_2"], ["e_2"]), ts))
        k = (control.ss(pid_tf(g["kp"], g["ki"], g["kd"], ts)) if strategy == "pid"
             else smith_system(g, ts))
        cl = control.feedback(p, k, sign=-1)  # u = -K e
    else:
        p, _ = coupled_plant(lp, entry, doc["n_units"])
        assert p.ninputs == 1, "the gain and delay act on the single loop of press2"
        p = control.series(extra, p)
        k = control.ss(*observer_matrices(entry), ts)
        cl = control.feedback(p, k, sign=1)  # u = K y
    return np.linalg.eigvals(cl.A)


def numbers(a, b, path: str = "") -> list[str]:
    """Every leaf where two gains documents differ (exact comparison; NaN
    equals NaN; tuples, lists and arrays compare as sequences)."""
    if isinstance(a, dict) or isinstance(b, dict):
        if not (isinstance(a, dict) and isinstance(b, dict)):
            return [f"{path}: {type(a).__name__} against {type(b).__name__}"]
        out = [f"{path}/{k}: missing" for k in set(map(str, a)) ^ set(map(str, b))]
        bs = {str(k): v for k, v in b.items()}
        for k, v in a.items():
            if str(k) in bs:
                out += numbers(v, bs[str(k)], f"{path}/{k}")
        return out
    if isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        la, lb = list(np.asarray(a, dtype=object).tolist()) if isinstance(a, np.ndarray) \
            else list(a), list(np.asarray(b, dtype=object).tolist()) \
            if isinstance(b, np.ndarray) else list(b)
        if len(la) != len(lb):
            return [f"{path}: length {len(la)} against {len(lb)}"]
        return [d for i, (x, y) in enumerate(zip(la, lb, strict=True))
                for d in numbers(x, y, f"{path}/{i}")]
    if isinstance(a, (bool, np.bool_)) or isinstance(b, (bool, np.bool_)):
        return [] if type(bool(a)) is type(b) and bool(a) == b else [f"{path}: {a!r} != {b!r}"]
    if isinstance(a, (int, float, np.integer, np.floating)):
        if not isinstance(b, (int, float)):
            return [f"{path}: {a!r} against {b!r}"]
        fa, fb = float(a), float(b)
        same = fa == fb or (math.isnan(fa) and math.isnan(fb))
        return [] if same else [f"{path}: {a!r} != {b!r}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def spec_misses(m: dict[str, float], *, ms_max: float, pm_min: float, gm_min: float,
                dm_min: float = 0.0, rel: float = 1e-6) -> list[str]:
    """The targets the margins ``m`` (:func:`margins`) miss, beyond ``rel``."""
    out = []
    if m["ms"] > ms_max * (1 + rel):
        out.append(f"Ms {m['ms']:.7g} > {ms_max:g}")
    if m["phase_margin"] < pm_min * (1 - rel):
        out.append(f"phase margin {m['phase_margin']:.7g} < {pm_min:g} deg")
    if m["gain_margin"] < gm_min * (1 - rel):
        out.append(f"gain margin {m['gain_margin']:.7g} < {gm_min:g}")
    if m["delay_margin"] < dm_min * (1 - rel):
        out.append(f"delay margin {m['delay_margin']:.7g} < {dm_min:g} s")
    return out
