"""Registration models against exact material tracking (eq 1, 19, 20).

The oracle is written here from the simulator's recorded histories and
shares no code with :mod:`regctl.registration`: it counts the unstrained
web through nip j from the integrator's own web travel ``S_j`` (the exact
integral of the web speed; rebuilding it from the 10 ms speed samples
drifts by ~0.1 mm on a ramp) and the recorded strain, finds when the web
now at nip k passed nip j from the material now in the span, and takes the
arc-length difference of the two cylinders at those instants (eq 1's sign:
a mark that arrives late is negative).  Under the paper's assumptions (no
slip, uniform strain in a span) this is the exact kinematics.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from regctl.model import PressModel
from regctl.plant import load_plant
from regctl.registration import History, reduced_registration, registration_error
from regctl.scenarios import Scenario, get_scenario
from regctl.simulate import Simulator

MODES = {  # label: (differential_strain, [registration] compensator)
    "hybrid": (True, "kinematic"),
    "eq1": (True, "eq1"),
    "material": (False, "kinematic"),
}
DL = 50e-6  # compensator step [m]
T_STEP = 2.0  # s


def web_only(plant, mode: str, **registration):
    """Rigid line, no blades, no slip: only the web and the compensators act."""
    diff, comp = MODES[mode]
    plant = (plant.with_effect("shaft_compliance", enabled=False)
             .with_effect("doctor_blade", enabled=False)
             .with_effect("web_slip", enabled=False)
             .with_effect("differential_strain", enabled=diff))
    return replace(plant, registration=replace(plant.registration, compensator=comp,
                                               **registration))


def material_tracking(res, k: int) -> np.ndarray:
    """Exact register of colour k on the record grid (see the module docstring)."""
    h, pl, j = res.history, res.plant, k - 1
    t = h.t
    eps_up = h[f"eps{j - 1}"]  # the web on roll j carries the upstream span's strain
    S = h[f"S{j}"]
    M = np.concatenate([[0.0], np.cumsum(np.diff(S) / (1 + 0.5 * (eps_up[1:] + eps_up[:-1])))])
    in_span = h[f"L{k}"] / (1 + h[f"eps{j}"])  # material now between nips j and k
    v0 = (S[1] - S[0]) / (t[1] - t[0])
    tp = np.linspace(-100.0, 0.0, 10001)[:-1]  # steady before t = 0
    tx = np.concatenate([tp, t])
    Mx = np.concatenate([v0 / (1 + eps_up[0]) * tp, M])
    t_entry = np.interp(M - in_span, Mx, tx)
    th_j = h[f"th_p{j}"]
    w0 = (th_j[1] - th_j[0]) / (t[1] - t[0])
    th_jx = np.concatenate([th_j[0] + w0 * tp, th_j])
    arc = (pl.unit(k).cylinder_radius * h[f"th_p{k}"]
           - pl.unit(j).cylinder_radius * np.interp(t_entry, tx, th_jx))
    return -(arc - arc[0])


@pytest.fixture(scope="module")
def press2():
    return load_plant("press2")


@pytest.fixture(scope="module")
def runs(press2):
    """Each model through a tension step, a speed ramp and a compensator step."""
    out = {}
    step = Scenario("comp-step", "", 30.0)

    def command(tm):
        return np.where(tm > T_STEP, DL, 0.0)[None, :]

    for mode in MODES:
        sim = Simulator(web_only(press2, mode))
        out[mode, "tension-step"] = sim.run(get_scenario("tension-step"), duration=40.0,
                                            start="trim")
        out[mode, "speed-ramp"] = sim.run(get_scenario("speed-ramp"), duration=45.0,
                                          start="trim")
        out[mode, "comp-step"] = sim.run(step, commands=command, start="trim")
    return out


def _on_grid(res, k=2):
    return res.history.t, registration_error(res.history, Simulator(res.plant).model)[k]


@pytest.mark.parametrize("scenario", ["tension-step", "speed-ramp", "comp-step"])
def test_material_model_is_exact_material_tracking(runs, scenario):
    res = runs["material", scenario]
    _, e = _on_grid(res)
    exact = material_tracking(res, 2)
    assert np.max(np.abs(exact)) > 3e-6  # the scenario moves the register
    assert np.max(np.abs(e - exact)) < 0.002 * np.max(np.abs(exact))


@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("scenario", ["tension-step", "speed-ramp"])
def test_every_model_has_the_sign_and_shape_of_material_tracking(runs, mode, scenario):
    """Eq 1 / eq 19 and the absolute-strain model differ in size on a
    tension change (the paper's point), but not in sign: a rise in the
    upstream tension makes the mark late (negative) in both, as exact
    kinematics does (before the sign fix the eq 20 mode gave +29.6 um where
    material tracking gives -29.6 um on press8's tension step)."""
    res = runs[mode, scenario]
    _, e = _on_grid(res)
    exact = material_tracking(res, 2)
    i = np.argmax(np.abs(exact))
    assert np.sign(e[i]) == np.sign(exact[i])
    assert np.corrcoef(e, exact)[0, 1] > 0.9


@pytest.mark.parametrize("mode", ["hybrid", "material"])
def test_kinematic_compensator_follows_material_tracking(runs, mode):
    """A compensator step moves the register at once in its lasting direction
    and reaches -dl as the web crosses the span (time constant l/V), as
    exact material tracking says, to within 2 % of dl all along."""
    res = runs[mode, "comp-step"]
    t, e = _on_grid(res)
    exact = material_tracking(res, 2)
    assert np.max(np.abs(e - exact)) < 0.02 * DL
    after = t > T_STEP + 0.05
    assert np.all(e[after] < 0)  # no wrong-way start
    tau = res.plant.span_length(1) / 1.0
    i = np.searchsorted(t, T_STEP + tau)
    assert e[i] == pytest.approx(-DL * (1 - np.exp(-1)), rel=0.05)


@pytest.mark.parametrize("mode", list(MODES))
def test_a_lasting_compensator_move_shifts_the_register_by_minus_dl(runs, mode):
    res = runs[mode, "comp-step"]
    _, e = _on_grid(res)
    exact = material_tracking(res, 2)
    assert exact[-1] == pytest.approx(-DL, rel=0.02)  # the oracle itself
    assert e[-1] == pytest.approx(-DL, rel=0.02)


def test_eq1_as_printed_starts_the_wrong_way(runs):
    """The paper's eq 1 puts the compensator's strain into its strain-difference
    integral: the register first moves against the lasting shift, growing
    until the span-change window arrives (tau2 after the step), where
    material tracking moves with it from the start."""
    res = runs["eq1", "comp-step"]
    t, e = _on_grid(res)
    exact = material_tracking(res, 2)
    tau2 = (1 - res.plant.unit(1).compensator_fraction) * res.plant.span_length(1) / 1.0
    i = np.searchsorted(t, T_STEP + 0.9 * tau2)
    assert e[i] > 0.1 * DL and exact[i] < -0.1 * DL


# ------------------------------------------------------------- span change off
@pytest.mark.parametrize("mode", list(MODES))
def test_span_change_off_neglects_the_length_change_everywhere(press2, mode):
    """With compensator_span_change off the span's length is l in every
    formula: a parked compensator leaves no lasting register shift (the
    paper's Figs 11-14 neglect span length changes, not the strain)."""
    plant = web_only(press2, mode).with_effect("compensator_span_change", enabled=False)
    res = Simulator(plant).run(Scenario("parked", "", 30.0), start="trim",
                               commands=lambda tm: np.where(tm > T_STEP, DL, 0.0)[None, :])
    e = res.signals["etrue_2"]
    assert abs(e[-1]) < 0.01 * DL
    assert np.max(np.abs(e)) > 0.05 * DL  # the strain transient stays


# ------------------------------------------------------------------ geometry
def test_eq1_span_term_for_a_roll_lengthening_one_or_both_legs(press2):
    """Eq 1's span-change term for a step dl: with the paper's geometry the web
    already past the roll is not affected (term -dl only between tau2 and
    tau1 after the step); a dancer-type roll lengthening both legs by dl/2
    delays the web already past it by dl/2 from the step on."""
    f = press2.unit(1).compensator_fraction
    tau1 = press2.span_length(1) / 1.0
    tau2 = (1 - f) * tau1
    t0 = T_STEP

    def term(geometry):
        plant = web_only(press2, "eq1", compensator_geometry=geometry)
        runs = [Simulator(p).run(Scenario("c", "", 25.0), start="trim",
                                 commands=lambda tm: np.where(tm > t0, DL, 0.0)[None, :])
                for p in (plant, plant.with_effect("compensator_span_change", enabled=False))]
        return runs[0].t, runs[0].signals["etrue_2"] - runs[1].signals["etrue_2"]

    t, one = term("upstream_leg")
    _, both = term("both_legs")
    early = (t > t0 + 0.6) & (t < t0 + tau2 - 0.3)  # the servo settled (10 rad/s)
    middle = (t > t0 + tau2 + 0.6) & (t < t0 + tau1 - 0.3)
    assert np.max(np.abs(one[early])) < 1e-9
    assert np.allclose(both[early], -DL / 2, rtol=0.01)
    assert np.allclose(one[middle], -DL, rtol=0.01)
    assert np.allclose(both[middle], -DL, rtol=0.01)


def test_material_tracking_does_not_depend_on_where_the_roll_is(press2):
    """With uniform strain the register follows the span's total length only."""
    e = []
    for geometry, frac in (("upstream_leg", 0.5), ("both_legs", 0.2)):
        plant = web_only(press2, "hybrid", compensator_geometry=geometry)
        plant = plant.with_units(compensator_fraction=frac)
        res = Simulator(plant).run(Scenario("c", "", 20.0), start="trim",
                                   commands=lambda tm: np.where(tm > T_STEP, DL, 0.0)[None, :])
        e.append(res.signals["etrue_2"])
    assert np.max(np.abs(e[0] - e[1])) < 1e-12


# ---------------------------------------------------------- before t = 0
@pytest.mark.parametrize("mode", list(MODES))
def test_history_before_t0_uses_the_integrands_own_strains(press2, mode):
    """A press running steadily with unequal span strains (eps_0 != eps_1):
    the register is constant from t = 0 on.  The integrals reach back before
    t = 0, where the press ran as at t = 0; extending them with another
    span's strain (the eq 20 form used eps_j for an integrand of eps_{j-1})
    makes the error move for the first tau_1 seconds."""
    plant = web_only(press2, mode)
    model = PressModel(plant)
    t = np.arange(0.0, 20.0, 0.01)
    V, e0, e1 = 1.0, 4e-4, 7e-4
    r = plant.unit(1).cylinder_radius
    n = np.ones_like(t)
    data = {"V1": V * n, "V2": V * n, "Vnom1": V * n, "Vnom2": V * n,
            "S1": V * t, "S2": V * t, "Anom1": V * t, "Anom2": V * t,
            "th_p1": V * t / r, "th_p2": V * t / r,
            "arc1": 0 * t, "arc2": 0 * t, "dl2": 0 * t, "epsC2": 0 * t,
            "L2": plant.span_length(1) * n,
            "Ldown2": (1 - plant.unit(1).compensator_fraction) * plant.span_length(1) * n,
            "eps0": e0 * n, "eps1": e1 * n, "eps2": e1 * n,
            "Ic2": V / (1 + e1 - e0) * t, "Mt2": V / (1 + e0) * t}
    e = registration_error(History(t, data), model)[2]
    assert np.ptp(e) < 1e-12


# ------------------------------------------------------------- reduced forms
def test_printed_eq19_and_eq20_agree_in_sign_on_an_upstream_tension_rise():
    """Both printed equations with their own left-hand signs: a rise of the
    upstream strain makes the mark late (negative)."""
    t = np.linspace(0, 30, 3001)
    V, tau1 = 1.0, 4.712
    up = 4e-4 + np.where(t > 5, 4e-5 * (1 - np.exp(-(t - 5) / 0.5)), 0.0)
    down = 4e-4 + np.where(t > 5, 4e-5 * (1 - np.exp(-(t - 5) / tau1)), 0.0)
    for model in ("eq19", "eq20"):
        e = reduced_registration(t, up, down, V, tau1, model)
        assert e[np.argmax(np.abs(e))] < 0, model


# ------------------------------------------------------------- registered start
def _cycle_mean(t, e, period, settle):
    """Mean of e over the whole crank cycles after ``settle``."""
    n = int((t[-1] - settle) // period)
    keep = (t >= t[-1] - n * period)
    return float(np.trapezoid(e[keep], t[keep]) / (t[keep][-1] - t[keep][0]))


def test_the_press_starts_registered_as_an_operator_leaves_it(press2):
    """By default the open-loop register has zero mean over the blade cycle
    at the starting speed; the old start (zeroed at the t = 0 trim, crank
    angle 0) keeps the blades' running mean as an offset, which the run
    records as the reference it removed."""
    from regctl.model import crank_frequency

    period = 1.0 / crank_frequency(press2, 1, 1.0)
    sim = Simulator(press2)
    reg = sim.run(get_scenario("steady"), duration=30.0 + 3 * period)
    old = sim.run(get_scenario("steady"), duration=30.0 + 3 * period, start="trim")
    ref = reg.info["register_reference_m"]["2"]
    assert abs(ref) > 3e-6  # press2's blades leave ~8 um at crank angle 0
    e_reg = _cycle_mean(reg.t, reg.signals["etrue_2"], period, 30.0)
    e_old = _cycle_mean(old.t, old.signals["etrue_2"], period, 30.0)
    assert abs(e_reg) < 0.02 * abs(ref)
    assert e_old == pytest.approx(ref, rel=0.02)
    assert np.allclose(old.signals["etrue_2"] - ref, reg.signals["etrue_2"], rtol=0, atol=1e-12)
    scen = Scenario("old", "", 10.0, start="trim")
    assert Simulator(press2).run(scen).info["start"] == "trim"


def test_linear_open_loop_prediction_agrees_with_the_registered_press(press2):
    """The linear plant's open-loop prediction of `steady` (blade torque
    Fourier model, zero-mean about the crank-averaged trim) and the
    registered nonlinear press agree in mean and in size (the unregistered
    start put the blades' 8 um running mean between them)."""
    from regctl.linear_sim import run_linear
    from regctl.linearize import per_repeat_plant
    from regctl.model import crank_frequency

    period = 1.0 / crank_frequency(press2, 1, 1.0)
    sc = replace(get_scenario("steady"), duration=30.0 + 4 * period)
    quiet = replace(press2, sensor=replace(press2.sensor, mark_noise=0.0, mark_resolution=0.0))
    lin = run_linear(per_repeat_plant(quiet, 1.0), quiet, sc)
    res = Simulator(quiet).run(sc)
    e_lin = lin["e"][0]
    e_nl = np.interp(lin["t"], res.t, res.signals["etrue_2"])
    m_lin = _cycle_mean(lin["t"], e_lin, period, 30.0)
    m_nl = _cycle_mean(lin["t"], e_nl, period, 30.0)
    assert abs(m_nl) < 0.5e-6 and abs(m_lin - m_nl) < 0.5e-6
    late = lin["t"] > 30.0
    assert np.std(e_lin[late]) == pytest.approx(np.std(e_nl[late]), rel=0.05)
