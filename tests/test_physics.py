"""Physics of the nonlinear press model and simulator (issue 2).

Each test checks an analytic answer the paper's equations imply; each would
fail if the corresponding equation in regctl.model were wrong.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.signal import periodogram

from regctl.controller import HoldController
from regctl.model import PressModel, crank_frequency
from regctl.plant import load_plant
from regctl.registration import reduced_registration, transport_delays
from regctl.scenarios import Scenario, get_scenario
from regctl.simulate import SensorDraws, Simulator
from regctl.trim import trim


def quiet(plant):
    """No periodic effects: the press has an exact equilibrium."""
    return plant.with_effect("doctor_blade", enabled=False).with_effect(
        "cylinder_eccentricity", enabled=False)


@pytest.fixture(scope="module")
def press2():
    return load_plant("press2")


@pytest.fixture(scope="module")
def press8():
    return load_plant("press8")


# ---------------------------------------------------------------- steady state
def test_steady_state_is_exact_with_identical_cylinders(press8):
    plant = quiet(press8)
    res = Simulator(plant).run(get_scenario("steady"), duration=60.0)
    eps_in = plant.line.infeed_tension / plant.web.stiffness
    for k in range(2, 9):
        assert np.max(np.abs(res.signals[f"etrue_{k}"])) < 1e-9
    for j in range(9):
        assert np.allclose(res.signals[f"eps_{j}"], eps_in, rtol=0, atol=1e-12)


def test_mass_conservation_at_equilibrium(press2):
    # Cylinder 2 slightly larger: the strains must differ so that
    # V_{k+1} (1 + eps_{k-1}) = V_k (1 + eps_k) (eq 3 at rest).
    base = quiet(press2)
    u2 = base.unit(2)
    from dataclasses import replace

    plant = replace(base, units=(base.unit(1), replace(u2, cylinder_radius=0.15 * (1 + 2e-4))))
    model = PressModel(plant)
    op = trim(model, 1.0)
    y = model.outputs_at(op.x, op.w)
    V1, V2 = y["V1"], y["V2"]
    assert V2 / V1 == pytest.approx(1 + 2e-4, rel=1e-9)
    eps0, eps1 = y["eps0"], y["eps1"]
    assert V2 * (1 + eps0) == pytest.approx(V1 * (1 + eps1), rel=1e-12)
    assert eps1 - eps0 == pytest.approx(2e-4 * (1 + eps0), rel=1e-6)


# ----------------------------------------------------------------- transport
@pytest.mark.parametrize("speed", [0.5, 1.0])
def test_strain_transport_mean_delay_is_sum_of_span_time_constants(press8, speed):
    """A cascade of first-order spans (eq 3 with equal cylinder speeds): the
    area between the infeed strain and the strain of span k equals
    delta_eps * sum_j (l_j / V) (the mean delay of k lags)."""
    plant = quiet(press8).with_effect("shaft_compliance", enabled=False)
    sc = Scenario("step", "infeed +0.1 %", 120.0, speed=speed / plant.line.max_speed,
                  tension_step_time=1.0, tension_step_size=1e-3)
    res = Simulator(plant).run(sc, output_dt=0.01)
    t = res.t
    e0 = res.signals["eps_0"] - res.signals["eps_0"][0]
    d_eps = e0[-1]
    for k in (1, 3, 6):
        ek = res.signals[f"eps_{k}"] - res.signals[f"eps_{k}"][0]
        area = np.trapezoid(e0 - ek, t) / d_eps
        expected = sum(plant.span_length(j) for j in range(1, k + 1)) / speed
        assert area == pytest.approx(expected, rel=0.01)


def test_span_time_constant_is_length_over_speed(press2):
    plant = quiet(press2).with_effect("shaft_compliance", enabled=False)
    speed = 0.8
    sc = Scenario("step", "infeed +0.1 %", 40.0, speed=speed / plant.line.max_speed,
                  tension_step_time=1.0, tension_step_size=1e-3)
    res = Simulator(plant).run(sc)
    s = res.signals
    # eq 3 linearised with equal speeds: d eps1/dt = (V / L) (eps0 - eps1)
    de1 = np.gradient(s["eps_1"], res.t)
    mask = res.t > 2.0
    tau = np.sum((s["eps_0"] - s["eps_1"])[mask] ** 2) / np.sum(
        (de1 * (s["eps_0"] - s["eps_1"]))[mask])
    assert tau == pytest.approx(plant.span_length(1) / speed, rel=0.01)


def test_tau1_has_its_closed_form_during_a_constant_acceleration_ramp(press2):
    """The web crossing span 1 during the ramp v(t) = v0 + a (t - ts) travels
    l: with entry before the ramp, v0 tau + a (t - ts)^2 / 2 = l; inside it,
    v(t) tau - a tau^2 / 2 = l, tau = (v - sqrt(v^2 - 2 a l)) / a."""
    plant = quiet(press2).with_effect("shaft_compliance", enabled=False)
    sc = get_scenario("speed-ramp")
    res = Simulator(plant).run(sc, start="trim")
    l = plant.span_length(1)
    v0 = sc.initial_speed(plant)
    a = (sc.ramp_to * plant.line.max_speed - v0) / sc.ramp_duration
    ts = sc.ramp_start
    times = np.array([3.0, ts + 2.0, ts + 20.0, 50.0])
    tau1, _ = transport_delays(res.history, Simulator(plant).model, times)[2]
    v = v0 + a * (times[2] - ts)
    expected = [l / v0, (l - a * 2.0**2 / 2) / v0, (v - np.sqrt(v**2 - 2 * a * l)) / a,
                l / (v0 + a * sc.ramp_duration)]
    assert expected[1] > 2.0 and times[2] - expected[2] > ts  # the regimes assumed
    assert tau1 == pytest.approx(expected, rel=2e-4)


def test_static_compensator_offset_gives_minus_offset(press2):
    plant = quiet(press2)
    dl = 200e-6
    res = Simulator(plant).run(get_scenario("steady"), duration=80.0,
                               commands=lambda t: np.full((1, len(t)), dl))
    assert res.signals["dl_2"][-1] == pytest.approx(dl, rel=1e-6)
    assert res.signals["etrue_2"][-1] == pytest.approx(-dl, rel=0.01)


# ------------------------------------------------------------ eq 19 vs eq 20
def test_eq19_ignores_common_strain_change_eq20_does_not():
    t = np.linspace(0, 30, 3001)
    V, tau1, l = 1.0, 4.712, 4.712
    step = np.where(t > 5, 4e-5, 0.0)
    e19 = reduced_registration(t, 4e-4 + step, 4e-4 + step, V, tau1, "eq19")
    e20 = reduced_registration(t, 4e-4 + step, 4e-4 + step, V, tau1, "eq20")
    assert np.max(np.abs(e19)) < 1e-12
    assert abs(e20[-1]) == pytest.approx(l * 4e-5, rel=0.02)
    # a change of the strain difference moves both
    e19d = reduced_registration(t, np.full_like(t, 4e-4), 4e-4 + step, V, tau1, "eq19")
    assert abs(e19d[np.searchsorted(t, 8)]) > 1e-5


@pytest.mark.parametrize("differential", [True, False])
def test_full_model_reduces_to_eq19_or_eq20_on_a_rigid_line(press2, differential):
    """With a rigid shaft, constant speed and the compensator still, the full
    registration (eq 1, or its absolute-strain form) must equal the paper's
    reduced model (eq 19, or eq 20) driven by the same simulated strains."""
    plant = quiet(press2).with_effect("shaft_compliance", enabled=False)
    plant = plant.with_effect("differential_strain", enabled=differential)
    sc = Scenario("step", "", 40.0, tension_step_time=2.0, tension_step_size=0.05)
    res = Simulator(plant).run(sc)
    s = res.signals
    tau1 = plant.span_length(1) / 1.0
    e_red = reduced_registration(res.t, s["eps_0"], s["eps_1"], 1.0, tau1,
                                 "eq19" if differential else "eq20")
    e = s["etrue_2"]
    assert np.max(np.abs(e)) > 1e-5  # the step does move the register
    assert np.max(np.abs(e - e_red)) < 0.01 * np.max(np.abs(e))


# ---------------------------------------------------------------- doctor blade
def test_doctor_blade_line_and_harmonics_in_tension_differential(press2):
    res = Simulator(press2).run(get_scenario("steady"), duration=640.0, output_dt=0.1)
    diff = res.signals["T_1"] - res.signals["T_0"]
    f, P = periodogram(diff - diff.mean(), fs=10.0, window="hann")
    f0 = crank_frequency(press2, 1, 1.0)
    assert f0 == pytest.approx(0.0315, rel=1e-4)
    band = (f > 0.005) & (f < 0.5)
    background = np.median(P[band])
    for harmonic in (1, 2):
        near = np.abs(f - harmonic * f0) < 2.5 / 640
        assert P[near].max() > 100 * background, harmonic
    peak = f[band][np.argmax(P[band])]
    assert peak == pytest.approx(f0, abs=2 / 640)


def test_blade_line_amplitude_scales_with_the_crank_radius(press2):
    """Eqs 7, 12-13: the slider's position r cos th + sqrt(l^2 - r^2 sin^2 th)
    has a first harmonic of exactly r (the root holds even harmonics only),
    so the blade load's crank-frequency part, and the register line it
    drives, scale with the crank radius r (the crank inertia's r^2 part is
    negligible here): halving r halves the line."""
    f0 = crank_frequency(press2, 1, 1.0)
    period = 1.0 / f0

    def line(radius):
        plant = press2.with_effect("doctor_blade", crank_radius=radius).with_effect(
            "shaft_compliance", enabled=False).with_effect("web_slip", enabled=False)
        res = Simulator(plant).run(get_scenario("steady"), duration=30.0 + 3 * period)
        keep = res.t >= res.t[-1] - 3 * period
        t, e = res.t[keep], res.signals["etrue_2"][keep]
        z = np.trapezoid(e * np.exp(-2j * np.pi * f0 * t), t) * 2 / (t[-1] - t[0])
        return z

    full, half = line(0.015), line(0.0075)
    assert abs(full) > 5e-6
    assert abs(full) / abs(half) == pytest.approx(2.0, rel=0.02)
    assert np.angle(full / half) == pytest.approx(0.0, abs=0.02)


def test_blade_torque_matches_the_slider_crank_worked_by_hand(press2):
    """The crank's generalised force and the cylinder's friction torque
    (eqs 7, 12-15) against a computation from the slider's position alone:
    x(th) = r cos th + sqrt(l^2 - r^2 sin^2 th), its derivatives by complex
    step, the blade forces from eq 14-15, and the crank's generalised force
    from virtual work, Q = F_x dx/dth - M x' x'' w^2 (F_x the friction and
    damping on the slider), at several crank angles and speeds."""
    model = PressModel(press2)
    db = press2.effect("doctor_blade").params
    op = trim(model, 1.0)
    idx = model.layout.index
    r, lr, M = db.crank_radius, db.rod_length, db.mass

    def x_of(th):
        return r * np.cos(th) + np.sqrt(lr**2 - r**2 * np.sin(th) ** 2)

    def dx(th, h=1e-20):
        return np.imag(x_of(th + 1j * h)) / h

    for th in (0.3, 1.2, 2.0, 3.5, 5.1):
        for w_d in (0.2, 0.6):
            x = op.x.copy()
            x[idx["th_d1"]], x[idx["om_d1"]] = th, w_d
            y = model.outputs_at(x, op.w)
            w_p = x[idx["om_p1"]]
            xp = dx(th)
            xpp = (dx(th + 1e-6) - dx(th - 1e-6)) / 2e-6
            xdot = xp * w_d
            v_s = press2.unit(1).cylinder_radius * w_p
            v_r = np.hypot(v_s, xdot)
            F_D = db.blade_load * (1 + db.load_gradient * (x_of(th) - lr))
            F = db.blade_friction * np.cos(db.contact_angle) * F_D + db.blade_viscous * v_r
            F_pr, F_dr = F * v_s / v_r, F * xdot / v_r
            Q = (-F_dr - db.slide_damping * xdot) * xp - M * xp * xpp * w_d**2
            assert y["Fpr1"] == pytest.approx(F_pr, rel=1e-5)
            assert y["Qd1"] == pytest.approx(Q, rel=1e-5, abs=1e-9)
            assert y["Jd1"] == pytest.approx(M * xp**2 + db.crank_inertia, rel=1e-9)


# ---------------------------------------------------------------------- shaft
def test_windup_equals_torque_over_stiffness(press8):
    plant = quiet(press8)
    model = PressModel(plant)
    op = trim(model, 1.0)
    y = model.outputs_at(op.x, op.w)
    idx = model.layout.index
    x = op.x
    om = 1.0 * plant.unit(1).gear_ratio / plant.unit(1).cylinder_radius
    loads = {}
    for k in range(1, 9):
        u = plant.unit(k)
        rho = u.cylinder_radius / u.impression_radius
        w_p = om / u.gear_ratio
        # steady cylinder+roll load (eq 17a with eq 16a stuck): bearings and the
        # web's tension differential; no doctor blade here
        tq = (u.cylinder_damping + u.impression_damping * rho**2) * w_p \
            - u.cylinder_radius * (y[f"T{k}"] - y[f"T{k - 1}"])
        windup = x[idx[f"th_q{k}"]] / u.gear_ratio - x[idx[f"th_p{k}"]]
        assert windup == pytest.approx(tq / u.gearbox_stiffness, rel=1e-6)
        loads[k] = tq / u.gear_ratio + u.station_damping * om
    # shaft segment k carries the loads of its whole subtree
    children = {k: [c for c in range(1, 9) if plant.unit(c).parent == k] for k in range(0, 9)}

    def subtree(k):
        return loads[k] + sum(subtree(c) for c in children[k])

    for k in range(1, 9):
        parent = plant.unit(k).parent
        th_parent = x[idx["th_m"]] if parent == 0 else x[idx[f"th_q{parent}"]]
        twist = th_parent - x[idx[f"th_q{k}"]]
        assert twist == pytest.approx(subtree(k) / plant.unit(k).shaft_stiffness, rel=1e-6)


def test_units_farther_from_the_motor_lag_more_during_a_ramp(press8):
    plant = quiet(press8)
    res = Simulator(plant).run(get_scenario("speed-ramp"), duration=30.0)
    h = res.history
    mask = (h.t > 8) & (h.t < 30)
    lag = {k: np.mean(h[f"arc{k}"][mask] - h[f"arc{k}"][0]) for k in range(1, 9)}
    # left branch: l1 = unit 4 next to the motor ... l4 = unit 1 at the end
    assert lag[1] < lag[2] < lag[3] < lag[4] < 0
    assert lag[8] < lag[7] < lag[6] < lag[5] < 0


# ----------------------------------------------------------------------- slip
def _compensator_kick(plant):
    sc = Scenario("kick", "", 8.0)
    return Simulator(plant).run(sc, start="trim",
                                commands=lambda t: np.where(t > 1.0, 3e-3, 0.0)[None, :])


def test_web_breaks_loose_at_the_nip_force_the_friction_law_gives(press2):
    """A fast 3 mm compensator move swings the tension differential at the
    nips.  A stuck roll needs the friction F_req = (J_Im a_Im + b_Im w_Im) /
    r_Im - (T_down - T_up) (eq 16a), which static friction holds up to
    mu_sw F_N with F_N = F_ni - T_up sin b1 - T_down sin b2 (eq 16c): from the
    stuck run's recorded tensions and speeds the nip force at which the web
    breaks loose is max_t [F_req / mu_sw + T_up sin b1 + T_down sin b2]; 3 %
    above it no nip slips, 3 % below it one does."""
    plant = press2.with_effect("doctor_blade", enabled=False).with_effect(
        "shaft_compliance", enabled=False)
    res = _compensator_kick(plant)
    assert res.info["slip_fraction"] == 0.0
    h, mu = res.history, plant.effect("web_slip").params.static_friction
    critical = 0.0
    for k in (1, 2):
        u = plant.unit(k)
        om_i = u.cylinder_radius / u.impression_radius * h[f"om_p{k}"]
        a_i = np.gradient(om_i, h.t)
        T_up, T_dn = h[f"T{k - 1}"], h[f"T{k}"]
        F_req = np.abs((u.impression_inertia * a_i + u.impression_damping * om_i)
                       / u.impression_radius - (T_dn - T_up))
        critical = max(critical, float(np.max(F_req / mu + T_up * np.sin(u.wrap_in)
                                              + T_dn * np.sin(u.wrap_out))))
    assert critical < plant.unit(1).nip_force  # the press file's nip force holds
    above = _compensator_kick(plant.with_units(nip_force=1.03 * critical))
    below = _compensator_kick(plant.with_units(nip_force=0.97 * critical))
    assert above.info["slip_fraction"] == 0.0
    assert below.info["slip_fraction"] > 0.0
    # and every nip sticks again once the tension transient has passed
    assert all(np.min(below.history[f"stuck{k}"][-50:]) == 1.0 for k in (1, 2))


# ------------------------------------------------------------------ integrator
def test_rk4_converges_with_fourth_order(press2):
    plant = press2  # doctor blade on: smooth periodic forcing
    sc = Scenario("ramp", "", 6.0, speed=0.5, ramp_start=1.0, ramp_duration=20.0, ramp_to=0.8)
    sim = Simulator(plant)
    ref = sim.run(sc, substeps=320)
    errs = []
    for m in (20, 40, 80):
        r = sim.run(sc, substeps=m)
        errs.append(np.max(np.abs(r.history["arc2"] - ref.history["arc2"])))
    order = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    # fourth order once h is in the asymptotic range (|lambda h| < 0.4)
    assert np.all((order > 3.6) & (order < 4.6)), order


def test_no_drift_of_invariants_over_ten_minutes(press2):
    plant = quiet(press2)
    res = Simulator(plant).run(get_scenario("steady"), duration=600.0, output_dt=1.0)
    assert np.max(np.abs(res.signals["etrue_2"])) < 1e-9
    eps_in = plant.line.infeed_tension / plant.web.stiffness
    assert np.max(np.abs(res.signals["eps_1"] - eps_in)) < 1e-12


# ---------------------------------------------------------------------- sensor
def test_one_mark_per_repeat_and_dropout(press2):
    plant = press2
    res = Simulator(plant).run(get_scenario("steady"), duration=60.0)
    tk, _ = res.marks[2]
    period = plant.unit(2).circumference / 1.0
    assert np.median(np.diff(tk)) == pytest.approx(period, rel=1e-3)
    drop = Simulator(plant).run(get_scenario("mark-dropout"), duration=600.0)
    frac = 1 - len(drop.marks[2][0]) / (600.0 / period)
    assert 0.07 < frac < 0.13


def test_same_seed_same_output(press2):
    a = Simulator(press2).run(get_scenario("tension-noise"), duration=20.0, seed=3)
    b = Simulator(press2).run(get_scenario("tension-noise"), duration=20.0, seed=3)
    c = Simulator(press2).run(get_scenario("tension-noise"), duration=20.0, seed=4)
    assert np.array_equal(a.signals["T_0"], b.signals["T_0"])
    assert np.array_equal(a.marks[2][1], b.marks[2][1])
    assert not np.array_equal(a.signals["T_0"], c.signals["T_0"])


def test_sensor_noise_is_keyed_by_colour_and_mark_not_by_draw_order():
    a = SensorDraws(3)
    z, u = a.marks(2, np.arange(-5, 1500))
    b = SensorDraws(3)
    zb, ub = b.marks(2, np.arange(1499, -6, -1))  # other order, other blocks first
    assert np.array_equal(z, zb[::-1]) and np.array_equal(u, ub[::-1])
    assert np.array_equal(b.marks(2, [700])[0], z[[705]])
    assert abs(np.corrcoef(z, a.marks(3, np.arange(-5, 1500))[0])[0, 1]) < 0.1
    assert abs(np.corrcoef(z, SensorDraws(4).marks(2, np.arange(-5, 1500))[0])[0, 1]) < 0.1
    assert abs(z.std() - 1) < 0.06 and abs(u.mean() - 0.5) < 0.03


class _Recorder(HoldController):
    """Compensators still; keeps the marks it is shown."""

    def reset(self, n_units, speed):
        super().reset(n_units, speed)
        self.seen = []

    def step(self, obs):
        self.seen += list(zip(obs.mark_unit, obs.mark_time, obs.mark_error, strict=True))
        return super().step(obs)


def test_a_closed_loop_result_reports_the_marks_its_controller_saw(press2):
    ctrl = _Recorder()
    res = Simulator(press2).run(get_scenario("mark-dropout"), duration=20.0, seed=5,
                                controller=ctrl)
    tk, ek = res.marks[2]
    seen = [(t, e) for k, t, e in ctrl.seen if k == 2]
    assert len(seen) > 10 and len(tk) - len(seen) <= 1  # the last may come after the last call
    t_seen, e_seen = np.array(seen).T
    assert np.allclose(t_seen, tk[:len(seen)], rtol=0, atol=1e-9)
    assert np.max(np.abs(e_seen - ek[:len(seen)])) <= press2.sensor.mark_resolution + 1e-12


def test_runs_differing_in_an_effect_read_the_same_noise_on_each_mark(press2):
    """Common random numbers: mark n's noise is the seed's, whatever the plant
    and whether a controller reads the marks during the run."""
    def noise(plant, controller=None):
        fine = dataclasses.replace(plant, sensor=dataclasses.replace(
            plant.sensor, mark_resolution=0.0))
        clean = dataclasses.replace(fine, sensor=dataclasses.replace(
            fine.sensor, mark_noise=0.0))
        runs = [Simulator(p).run(get_scenario("steady"), duration=20.0, seed=2,
                                 controller=controller) for p in (fine, clean)]
        return runs[0].marks[2][1] - runs[1].marks[2][1]

    a = noise(press2)
    b = noise(press2.with_effect("doctor_blade", enabled=False), HoldController())
    n = min(len(a), len(b))
    assert n > 10 and np.std(a) > 0.5 * press2.sensor.mark_noise
    assert np.allclose(a[:n], b[:n], rtol=0, atol=1e-12)


def test_splice_reaches_each_span_at_its_travel_time_and_strains_it_by_1_over_0_9(press2):
    """The splice arrives at nip 1 at t_s; span j (from nip j) starts to fill
    t_s + (l_1 + ... + l_{j-1}) / V (span 0 l_0 / V before), and its
    modulus E (1 - 0.1 chi) is read off the recorded tension over strain.
    With the tensions held by the pull-roll loops the strain of every span
    ends 1/0.9 - 1 = 11.1 % higher."""
    plant = quiet(press2)
    sc = get_scenario("splice")
    res = Simulator(plant).run(sc, start="trim", duration=80.0)
    h, V = res.history, 1.0
    starts = [-plant.span_length(0)]
    for j in range(plant.n_units):
        starts.append(starts[-1] + plant.span_length(j))
    EA = plant.web.stiffness
    for j in range(plant.n_units + 1):
        modulus = h[f"T{j}"] / (EA * h[f"eps{j}"])  # 1 - depth chi_j
        onset = sc.splice_time + starts[j] / V
        full = onset + plant.span_length(j) / V
        before, after = h.t < onset - 0.05, h.t > full + 0.05
        assert np.allclose(modulus[before], 1.0, rtol=0, atol=1e-9)
        assert np.allclose(modulus[after], 1 - sc.splice_depth, rtol=0, atol=1e-6)
        mid = np.searchsorted(h.t, 0.5 * (onset + full))
        assert modulus[mid] == pytest.approx(1 - 0.5 * sc.splice_depth, abs=2e-3)
        eps = h[f"eps{j}"]
        assert eps[-1] / eps[0] - 1 == pytest.approx(1 / (1 - sc.splice_depth) - 1, rel=0.01)


def test_compensator_step_kinematics(press2):
    """Eq 1 as printed (``[registration] compensator = "eq1"``): after a
    compensator step dl at t0, web already past the compensator is not
    affected, web upstream of it travels the longer path.  The span change
    (eq 1's last integral, and tau_1 with the span as long as when the web
    entered it) therefore moves the register by -dl from t0 + tau_2 on and
    not before; without it a lasting step leaves no shift."""
    plant = quiet(press2).with_effect("shaft_compliance", enabled=False)
    plant = dataclasses.replace(plant, registration=dataclasses.replace(
        plant.registration, compensator="eq1"))
    dl, t0 = 50e-6, 5.0

    def run(p):
        return Simulator(p).run(Scenario("c", "", 40.0), output_dt=0.01, start="trim",
                                commands=lambda t: np.where(t > t0, dl, 0.0)[None, :])

    with_term = run(plant)
    without = run(plant.with_effect("compensator_span_change", enabled=False))
    t = with_term.t
    f = plant.unit(1).compensator_fraction
    l = plant.span_length(1)
    tau1, tau2 = l / 1.0, (1 - f) * l / 1.0
    term = with_term.signals["etrue_2"] - without.signals["etrue_2"]
    assert np.max(np.abs(term[t < t0 + tau2])) < 1e-9
    mid = np.searchsorted(t, t0 + 0.5 * (tau1 + tau2) + 0.25)
    assert term[mid] == pytest.approx(-dl, rel=0.01)
    assert np.allclose(term[t > t0 + tau2 + 0.6], -dl, rtol=0.01)
    assert with_term.signals["etrue_2"][-1] == pytest.approx(-dl, rel=0.02)
    assert abs(without.signals["etrue_2"][-1]) < 0.01 * dl
