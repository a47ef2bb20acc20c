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


def test_tau1_follows_the_material_during_a_ramp(press2):
    plant = quiet(press2)
    res = Simulator(plant).run(get_scenario("speed-ramp"))
    h = res.history
    times = np.array([3.0, 20.0, 33.0, 50.0])
    tau1, _ = transport_delays(h, Simulator(plant).model, times)[2]
    for t, d in zip(times[1:], tau1[1:], strict=True):
        # web length through nip 1 during [t - tau1, t] equals the span length
        mask = (h.t >= t - d) & (h.t <= t)
        travelled = np.trapezoid(h["V1"][mask], h.t[mask])
        assert travelled == pytest.approx(plant.span_length(1), rel=2e-3)
    assert tau1[0] == pytest.approx(plant.span_length(1) / 0.6, rel=1e-3)
    assert tau1[-1] == pytest.approx(plant.span_length(1) / 1.5, rel=1e-3)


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


def test_shorter_stroke_gives_smaller_cylinder_speed_variation(press2):
    def speed_variation(radius):
        plant = press2.with_effect("doctor_blade", crank_radius=radius)
        res = Simulator(plant).run(get_scenario("steady"), duration=200.0)
        w = res.signals["w_1"][res.t > 20]
        return np.std(w)

    long_, short = speed_variation(0.015), speed_variation(0.0075)
    assert short < 0.7 * long_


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
    return Simulator(plant).run(sc, commands=lambda t: np.where(t > 1.0, 3e-3, 0.0)[None, :])


def test_adequate_nip_force_does_not_slip(press2):
    res = _compensator_kick(press2)
    assert res.info["slip_fraction"] == 0.0


def test_low_nip_force_and_fast_compensator_move_slips(press2):
    plant = press2.with_units(nip_force=1500.0)
    res = _compensator_kick(plant)
    assert res.info["slip_fraction"] > 0.0
    # and it sticks again once the tension transient has passed
    assert np.min(res.history["stuck2"][-50:]) == 1.0 or np.min(res.history["stuck1"][-50:]) == 1.0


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


def test_splice_travels_through_the_spans_in_order(press8):
    res = Simulator(quiet(press8)).run(get_scenario("splice"))
    t = res.t
    # modulus drops 10 %: the tension loop raises the strain; each span's strain
    # rise begins when the splice reaches it
    onsets = []
    for j in (1, 3, 5, 7):
        e = res.signals[f"eps_{j}"]
        onsets.append(t[np.argmax(np.abs(e - e[0]) > 2e-6)])
    assert np.all(np.diff(onsets) > 0), onsets


def test_compensator_step_kinematics(press2):
    """A compensator step dl at t0: web already past the compensator is not
    affected, web upstream of it travels the longer path.  The span-change
    term of eq 1 is therefore -dl for t0 + tau_2 < t < t0 + tau_1 and zero
    outside, and a lasting step shifts the register by -dl."""
    plant = quiet(press2).with_effect("shaft_compliance", enabled=False)
    dl, t0 = 50e-6, 5.0

    def run(p):
        return Simulator(p).run(Scenario("c", "", 40.0), output_dt=0.01,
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
    assert np.max(np.abs(term[t > t0 + tau1 + 1.0])) < 0.01 * dl
    assert with_term.signals["etrue_2"][-1] == pytest.approx(-dl, rel=0.05)
