"""Driven cooling rollers in the print spans (``[cooling]``, issue 26).

The oracles are hand derivations and a hand-written ODE, not the model's code:

* steady mass flow through a span between two cylinders turning at the same
  speed, V / (1 + eps_in) = V_c / (1 + eps_a) = V / (1 + eps_b), gives
  eps_b = eps_in whatever the roller does, and the roller's surface speed
  V_c = V (1 + eps_a) / (1 + eps_in);
* kinematics of the register (docs/registration-model.md, section 1): at
  steady state the cylinders' travel while a mark crosses span j is
  (1 + eps_in) times the unstrained web in the span, so holding sub-span a
  at eps_a while the incoming strain moves by d leaves a lasting register
  shift of -l_a d, and a compensator move dl one of -dl;
* eq 3 of a sub-span and the roller's momentum balance integrated with scipy
  from the recorded boundary speeds and tensions.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib

import numpy as np
import pytest
from conftest import REPO, edit, embedded_text
from scipy.integrate import solve_ivp

from regctl.errors import PlantFileError
from regctl.linearize import Linearizer
from regctl.model import PressModel
from regctl.plant import embedded_plants, load_plant, parse_plant
from regctl.registration import registration_error
from regctl.scenarios import get_scenario
from regctl.simulate import Simulator
from regctl.trim import trim

EA = 1.5e9 * 2.0 * 0.5e-3  # press2/press8's web: E * width * thickness [N]
T_NOM = 600.0  # N, the presses' infeed tension
POSITION = 0.3


def _press2(cooling: dict | None, **effects: bool) -> object:
    """press2 with a rigid line and smooth nips (no crank, no slip: a true
    equilibrium), optionally with a cooling roller in its print span."""
    data = tomllib.loads(embedded_text("press2"))
    for eid in ("doctor_blade", "web_slip", "shaft_compliance"):
        data["effects"][eid]["enabled"] = False
    for eid, on in effects.items():
        data["effects"][eid]["enabled"] = on
    if cooling is not None:
        data["cooling"] = {"enabled": True, "spans": "all", "position": POSITION,
                           "radius": 0.2, "inertia": 12.0, "damping": 0.5,
                           "torque_limit": 200.0, "speed_bandwidth": 60.0,
                           "tension_bandwidth": 5.0, **cooling}
    return parse_plant(data, "<test press2>")


def _span() -> float:
    return 5 * 2 * np.pi * 0.15  # press2's print span [m]


# ----------------------------------------------------------------- plant file
def test_press8_cooled_is_press8_plus_cooling_rollers():
    p8, pc = load_plant("press8"), load_plant("press8_cooled")
    assert "press8_cooled" in embedded_plants()
    assert pc.cooling is not None and pc.cooling.spans == tuple(range(1, 8))
    for f in ("line", "web", "motor", "pull_rolls", "units", "effects", "sensor",
              "simulation", "registration"):
        assert getattr(pc, f) == getattr(p8, f), f
    assert p8.cooling is None
    # a press without rollers keeps its fingerprint (gains files stay valid)
    same = dataclasses.replace(pc, cooling=None, name=p8.name, description=p8.description)
    assert same.fingerprint() == p8.fingerprint()
    assert pc.fingerprint() != dataclasses.replace(pc, cooling=None).fingerprint()
    shipped = (REPO / "regctl" / "data" / "press8_cooled.toml").read_text()
    assert (REPO / "plants" / "press8_cooled.toml").read_text() == shipped


def test_press8_cooled_every_numeric_line_has_a_comment():
    bare = []
    for i, line in enumerate(embedded_text("press8_cooled").splitlines(), 1):
        m = re.match(r"\s*([A-Za-z_]+)\s*=\s*([-+]?[0-9.][^#]*)(#.*)?$", line)
        if m and m.group(1) not in {"number", "parent", "label", "units"} \
                and not (m.group(3) or "").strip("# "):
            bare.append(f"{i}: {line.strip()}")
    assert not bare


def test_disabled_cooling_is_no_cooling():
    text = embedded_text("press8_cooled")
    text = edit(text, ("enabled = true\nspans", "enabled = false\nspans"))
    off = parse_plant(tomllib.loads(text), "x")
    assert off.cooling is None
    assert PressModel(off).layout.states == PressModel(load_plant("press8")).layout.states


BAD = [
    (("position = 0.3 ", "positon = 0.3 "), "unknown key 'cooling.positon'", "did you mean"),
    (('spans = "all"', "spans = [0, 3]"), "'cooling.spans'", "found 0"),
    (('spans = "all"', "spans = [8]"), "'cooling.spans'", "1..7"),
    (('spans = "all"', 'spans = "some"'), "'cooling.spans'", "array of print-span"),
    (("position = 0.3 ", "position = 1.3 "), "'cooling.position' = 1.3", "fraction"),
    (("position = 0.3 ", "position = 0.499 "), "'cooling.position' = 0.499", "compensator"),
    (("inertia = 12.0", "inertia = -12.0"), "'cooling.inertia' = -12.0", "> 0 [kg m^2]"),
    (("radius = 0.2 ", "radius = 200.0 "), "'cooling.radius' = 200.0", "roll radius"),
    (("torque_limit = 200.0", 'torque_limit = "200"'), "'cooling.torque_limit'",
     "found a string"),
    (("tension_bandwidth = 5.0", "tension_bandwidth = 80.0"), "'cooling.tension_bandwidth'",
     "below speed_bandwidth"),
    (("enabled = true\nspans", "spans"), "missing key 'cooling.enabled'", "true or false"),
]


@pytest.mark.parametrize(("change", "key", "expected"), BAD)
def test_bad_cooling_section_is_refused_with_file_key_and_expectation(tmp_path, change, key,
                                                                      expected):
    path = tmp_path / "cooled.toml"
    path.write_text(edit(embedded_text("press8_cooled"), change))
    with pytest.raises(PlantFileError) as err:
        load_plant(path)
    msg = str(err.value)
    assert msg.startswith(str(path)) and key in msg and expected in msg, msg


def test_cooling_is_not_a_table(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("cooling = 3\n" + embedded_text("press2"))
    with pytest.raises(PlantFileError, match=r"'cooling' = 3: expected a table"):
        load_plant(path)


# ------------------------------------------------------------- steady state
@pytest.mark.parametrize("t_in", [T_NOM, 660.0])
def test_trim_obeys_steady_mass_flow(t_in):
    model = PressModel(_press2({}))
    op = trim(model, 1.0, infeed_tension=t_in)
    y = model.outputs_at(op.x, op.w)
    eps_in, eps_a = t_in / EA, T_NOM / EA  # the roller holds its load cell at T_NOM
    assert y["T1"] == pytest.approx(T_NOM, abs=1e-6)
    assert y["epsd1"] == pytest.approx(eps_in, abs=1e-12)  # eps_b = eps_in
    assert y["Td1"] == pytest.approx(t_in, abs=1e-6)
    V = y["V1"]
    assert V == pytest.approx(1.0, abs=1e-12) and y["V2"] == pytest.approx(V, abs=1e-12)
    assert y["Vc1"] == pytest.approx(V * (1 + eps_a) / (1 + eps_in), rel=1e-12)
    la, lb = POSITION * _span(), (1 - POSITION) * _span()
    assert y["epsE1"] == pytest.approx(_span() / (la / (1 + eps_a) + lb / (1 + eps_in)) - 1,
                                       abs=1e-13)
    # the same span without a roller: one strain, the incoming one
    plain = PressModel(_press2(None))
    op_p = trim(plain, 1.0, infeed_tension=t_in)
    yp = plain.outputs_at(op_p.x, op_p.w)
    assert yp["eps1"] == pytest.approx(eps_in, abs=1e-12)


# ------------------------------------------------------------- simulations
def _run(plant, *, t_step=2.0, duration=40.0, T0=None, u2=None, trim_T=None):
    inputs = {}
    if T0 is not None:
        inputs["T0_ref"] = lambda t: np.where(t >= t_step, T0, T_NOM)
    if trim_T is not None:
        inputs["Tc_trim1"] = lambda t: np.where(t >= t_step, trim_T, 0.0)
    if u2 is not None:
        inputs["u2"] = lambda t: np.where(t >= t_step, u2, 0.0)
    res = Simulator(plant).run(get_scenario("steady"), duration=duration, inputs=inputs,
                               start="trim")
    return res.history


#: an almost ideal tension loop (the plant file's is 5 rad/s)
FAST = {"tension_bandwidth": 50.0, "speed_bandwidth": 500.0}


@pytest.fixture(scope="module")
def infeed_step():
    """press2 (material tracking) with an almost ideal tension loop, +5 %
    infeed tension at t = 2 s; and the same press without the roller."""
    cooled = _press2(FAST, differential_strain=False)
    plain = _press2(None, differential_strain=False)
    return ((cooled, _run(cooled, T0=1.05 * T_NOM, duration=80.0)),
            (plain, _run(plain, T0=1.05 * T_NOM, duration=80.0)))


def _register(plant, hist):
    return registration_error(hist, PressModel(plant))[2]


def test_ideal_loop_holds_the_load_cell_span_under_an_infeed_step(infeed_step):
    (cooled, hc), (plain, hp) = infeed_step
    step = 0.05 * T_NOM
    assert np.max(np.abs(hc["T1"] - T_NOM)) < 0.05 * step  # held to within 5 % of the step
    assert hp["T1"][-1] == pytest.approx(T_NOM + step, abs=0.02 * step)  # not held without it
    # sub-span b takes the incoming tension (steady mass flow)
    assert hc["Td1"][-1] == pytest.approx(T_NOM + step, abs=0.02 * step)
    # the roller's surface follows the web: V_c = V (1 + eps_a) / (1 + eps_in)
    eps_in = hc["T0"][-1] / EA
    vc = hc["V1"][-1] * (1 + hc["T1"][-1] / EA) / (1 + eps_in)
    assert hc["Vc1"][-1] == pytest.approx(vc, abs=2e-7)


def test_held_sub_span_leaves_the_kinematic_register_shift(infeed_step):
    """Kinematics: -l_a (eps_in - eps_a); without the roller none lasts."""
    (cooled, hc), (plain, hp) = infeed_step
    d_eps = 0.05 * T_NOM / EA
    ec, ep = _register(cooled, hc), _register(plain, hp)
    t = hc.t
    before = t < 2.0
    shift_c = ec[-1] - np.mean(ec[before])
    shift_p = ep[-1] - np.mean(ep[before])
    assert shift_c == pytest.approx(-POSITION * _span() * d_eps, rel=0.03)
    assert abs(shift_p) < 0.03 * POSITION * _span() * d_eps


def test_set_point_following_the_infeed_removes_the_strain_register_error():
    """With the load-cell set-point trimmed by the same step, the span's
    strain difference to the incoming web is zero at steady state: the
    strain terms of eq 1 (and material tracking's) vanish."""
    for diff in (False, True):
        plant = _press2(FAST, differential_strain=diff)
        h = _run(plant, T0=1.05 * T_NOM, trim_T=0.05 * T_NOM, duration=80.0)
        e = _register(plant, h)
        assert abs(e[-1] - np.mean(e[h.t < 2.0])) < 0.5e-6
        assert h["T1"][-1] == pytest.approx(1.05 * T_NOM, abs=0.5)


@pytest.mark.parametrize("diff", [False, True])
def test_compensator_step_register_is_unchanged_by_the_roller(diff):
    dl = 50e-6
    shifts = []
    for cool in ({}, None):
        plant = _press2(cool, differential_strain=diff)
        h = _run(plant, u2=dl, duration=100.0)  # the roller's loop settles in ~60 s
        e = _register(plant, h)
        shifts.append(e[-1] - np.mean(e[h.t < 2.0]))
    assert shifts[0] == pytest.approx(-dl, rel=0.002)
    assert shifts[0] == pytest.approx(shifts[1], abs=0.05e-6)


def test_sub_span_and_roller_follow_hand_written_odes():
    """The plant file's 5 rad/s loop lets the load-cell span move too."""
    h = _run(_press2({}, differential_strain=False), T0=1.05 * T_NOM, duration=30.0)
    t = h.t
    la, lb = POSITION * _span(), (1 - POSITION) * _span()

    def f(name):
        return lambda s: np.interp(s, t, h[name])

    V1, V2, Vc, e0 = f("V1"), f("V2"), f("Vc1"), f("eps0")

    def rhs(s, y):  # eq 3, large-strain form, for both sub-spans
        ea, eb = y
        return [(1 + ea) / la * (Vc(s) - V1(s) * (1 + ea) / (1 + e0(s))),
                (1 + eb) / lb * (V2(s) - Vc(s) * (1 + eb) / (1 + ea))]

    sol = solve_ivp(rhs, (t[0], t[-1]), [h["eps1"][0], h["epsd1"][0]], t_eval=t,
                    rtol=1e-10, atol=1e-14, max_step=0.01)
    for i, name in enumerate(("eps1", "epsd1")):
        swing = np.ptp(h[name])
        assert swing > 1e-6  # the step moved it
        assert np.max(np.abs(sol.y[i] - h[name])) < 0.02 * swing, name
    # roller: J om' = r (T_b - T_a) + tau - b om, om = V_c / r
    r, J, b = 0.2, 12.0, 0.5
    Tb, Ta, tau = f("Td1"), f("T1"), f("tauc1")
    om = solve_ivp(lambda s, y: [(r * (Tb(s) - Ta(s)) + tau(s) - b * y[0]) / J],
                   (t[0], t[-1]), [h["Vc1"][0] / r], t_eval=t, rtol=1e-10, atol=1e-12,
                   max_step=0.005).y[0]
    swing = np.ptp(h["Vc1"] / r)
    assert swing > 1e-5
    assert np.max(np.abs(om - h["Vc1"] / r)) < 0.05 * swing


# ------------------------------------------------------------ linearisation
def _dc(lp, inp, out):
    ss = lp.subsystem([inp], [out])
    A, B, C, D = (np.asarray(M) for M in (ss.A, ss.B, ss.C, ss.D))
    return float((C @ np.linalg.solve(np.eye(len(A)) - A, B) + D)[0, 0])


@pytest.mark.parametrize("diff", [False, True])
def test_linear_plant_dc_gains_match_the_hand_mass_balance(diff):
    gains = {}
    for cool in ({}, None):
        lp = Linearizer(_press2(cool, differential_strain=diff)).linearize(1.0, per_repeat=True)
        gains[cool is None] = (_dc(lp, "T_infeed", "T_1"), _dc(lp, "T_infeed", "e_2"),
                               _dc(lp, "u_2", "e_2"))
    (t_c, e_c, u_c), (t_p, e_p, u_p) = gains[False], gains[True]
    assert t_p == pytest.approx(1.0, abs=1e-6) and abs(t_c) < 1e-6
    assert abs(e_p) < 1e-3 * POSITION * _span() / EA
    assert e_c == pytest.approx(-POSITION * _span() / EA, rel=1e-3)
    assert u_c == pytest.approx(-1.0, abs=1e-3) and u_p == pytest.approx(-1.0, abs=1e-3)


def test_press8_cooled_linearises_and_is_stable():
    lp = Linearizer(load_plant("press8_cooled"), crank_phases=1).linearize(1.0, per_repeat=True)
    ref = Linearizer(load_plant("press8"), crank_phases=1).linearize(1.0, per_repeat=True)

    def radius(p):
        return np.max(np.abs(np.linalg.eigvals(np.asarray(p.subsystem(["u_2"], ["e_2"]).A))))

    # no mode of the rollers is slower-decaying than press8's slowest one
    # (press8's own slowest is the doctor-blade crank's, at 1.00057 per repeat)
    assert radius(lp) <= radius(ref) + 1e-6
