"""Electronic line shaft (issue 26): plant option, model, linearisation, simulation.

Oracles share no code with the model: the kinematics of a phase offset
(a cylinder turned by dphi moves its colour's register by r dphi), the
disturbance response of a PID position loop written out by hand, the crank's
natural-frequency range from its inertia and gearbox stiffness, and the
mechanical press's own model for the "unchanged" checks.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, edit, embedded_text

from regctl.errors import PlantFileError
from regctl.linearize import Linearizer
from regctl.model import PressModel, structure_key
from regctl.plant import load_plant
from regctl.scenarios import get_scenario
from regctl.simulate import Simulator, els_noise


def quiet_els(bandwidth: float = 60.0):
    """press8_els with no strain variation from the press itself: no doctor
    blade, no slip, no runout, no master jitter, an ideal encoder."""
    pl = load_plant("press8_els")
    servo = dataclasses.replace(pl.servo, master_jitter=0.0, encoder_resolution=0.0,
                                position_bandwidth=bandwidth)
    pl = dataclasses.replace(pl, servo=servo)
    for eid in ("doctor_blade", "web_slip", "cylinder_eccentricity"):
        pl = pl.with_effect(eid, enabled=False)
    return pl


# ---------------------------------------------------------------- plant file
def test_press8_els_has_press8s_web_path():
    els, mech = load_plant("press8_els"), load_plant("press8")
    assert els.electronic and not mech.electronic
    assert els.drive.actuator == "phase"
    assert els.units == mech.units and els.web == mech.web and els.line == mech.line
    assert els.pull_rolls == mech.pull_rolls
    assert load_plant(REPO / "plants" / "press8_els.toml").fingerprint() == els.fingerprint()
    assert (REPO / "plants" / "press8_els.toml").read_text() == embedded_text("press8_els")
    assert not els.effect("shaft_compliance").enabled
    assert 30.0 <= els.servo.position_bandwidth <= 100.0  # a typical gravure servo


def _els_error(tmp_path: Path, *edits: tuple[str, str]) -> str:
    path = tmp_path / "els.toml"
    path.write_text(edit(embedded_text("press8_els"), *edits))
    with pytest.raises(PlantFileError) as err:
        load_plant(path)
    return str(err.value)


@pytest.mark.parametrize("old, new, words", [
    ("position_bandwidth = 60.0", "position_bandwidth = -60.0",
     ["drive.position_bandwidth", "-60.0", "rad/s"]),
    ('\nkind = "electronic"', '\nkind = "hydraulic"',
     ["drive.kind", "'hydraulic'", "'electronic'"]),
    ("master_jitter = 2.0e-6", "master_jiter = 2.0e-6",
     ["unknown key 'drive.master_jiter'", "did you mean 'master_jitter'"]),
    ("torque_limit = 400.0 ", "", ["missing key 'drive.torque_limit'", "N m"]),
    ('actuator = "phase"', 'actuator = "gearbox"', ["drive.actuator", "'phase'"]),
    ("encoder_resolution = 6.0e-6", "encoder_resolution = 6.0",
     ["drive.encoder_resolution", "rad"]),
])
def test_bad_drive_values_get_clear_errors(tmp_path, old, new, words):
    msg = _els_error(tmp_path, (old, new))
    assert msg.startswith(str(tmp_path / "els.toml"))
    for w in words:
        assert w in msg, msg


def test_an_els_has_no_line_shaft_to_wind_up(tmp_path):
    msg = _els_error(tmp_path, ("enabled = false\nunits = \"all\"\n# Steel shaft",
                                "enabled = true\nunits = \"all\"\n# Steel shaft"))
    assert "effects.shaft_compliance.enabled" in msg and "electronic" in msg


def test_a_mechanical_drive_takes_no_servo_parameters(tmp_path):
    msg = _els_error(tmp_path, ('\nkind = "electronic"', '\nkind = "mechanical"'))
    assert "no servo parameter with kind = 'mechanical'" in msg


def test_phase_actuator_needs_a_servo(tmp_path):
    text = embedded_text("press8") + '\n[drive]\nkind = "mechanical"\nactuator = "phase"\n'
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(PlantFileError, match=r"drive\.actuator.*'compensator' with kind"):
        load_plant(path)


# ------------------------------------------------------- mechanical unchanged
def test_explicit_mechanical_drive_is_todays_press(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(embedded_text("press2") + '\n[drive]\nkind = "mechanical"\n')
    explicit, default = load_plant(path), load_plant("press2")
    assert explicit.fingerprint() == default.fingerprint()
    assert structure_key(explicit) == structure_key(default)
    m1, m2 = PressModel(explicit), PressModel(default)
    assert m1.layout.states == m2.layout.states and m1.layout.inputs == m2.layout.inputs
    # no ELS state or input in a mechanical press; the line-shaft motor loop is there
    assert "z_m" in m2.layout.states and not any(s.startswith("z_p") for s in m2.layout.states)
    assert "jit" not in m2.layout.inputs
    assert str(m1.rhs) == str(m2.rhs)


# ------------------------------------------------------------------ kinematics
def test_phase_step_moves_its_colour_by_r_dphi_and_no_colour_upstream():
    # near-perfect tracking: at 60 rad/s the tension the step raises in span
    # k-1 loads cylinder k-1's servo and moves colour k-1 by ~1.5 um
    pl = quiet_els(bandwidth=2000.0)
    k, d = 4, 100e-6  # colour 4, 100 um of register correction
    r = pl.unit(k).cylinder_radius
    dphi = d / r  # the phase offset of cylinder k on the master [rad]
    sim = Simulator(pl)

    def commands(t):
        u = np.zeros((pl.n_units - 1, len(t)))
        u[k - 2] = np.where(t > 1.0, d, 0.0)
        return u

    res = sim.run(get_scenario("steady"), duration=80.0, seed=0, commands=commands)
    t = res.t
    for j in range(2, k):  # upstream colours: untouched
        assert np.max(np.abs(res.signals[f"etrue_{j}"])) < 1e-3 * d
    # the step's speed transient strains the spans; their strain has relaxed
    # (pull-roll tension loops, spans l / V = 4.7 s) by the end
    late = t > 75.0
    # eq 1's sign: a cylinder turned ahead by dphi prints r dphi early
    assert np.allclose(res.signals[f"etrue_{k}"][late], -r * dphi, rtol=0, atol=1e-3 * d)
    # the next colour is printed against the moved one
    assert np.allclose(res.signals[f"etrue_{k + 1}"][late], r * dphi, rtol=0, atol=1e-3 * d)
    # the servo turned the cylinder itself by dphi (angle against the master)
    th = res.history[f"th_p{k}"] - res.history["Anom" + str(k)] / r
    assert th[-1] - th[0] == pytest.approx(dphi, rel=1e-3)


def test_perfect_tracking_without_strain_variation_has_no_register_error():
    pl = quiet_els(bandwidth=2000.0)
    res = Simulator(pl).run(get_scenario("steady"), duration=10.0, seed=3)
    for j in range(2, pl.n_units + 1):
        assert np.max(np.abs(res.signals[f"etrue_{j}"])) < 1e-9


# ------------------------------------------------------------- linear plants
def _peak_register_per_torque(pl, k: int) -> float:
    ex = Linearizer(pl, crank_phases=1).exact_plant(1.0)
    sys = ex.system
    A, B, C, D = sys.A, sys.B, sys.C, sys.D
    i, o = sys.inputs.index(f"tau_blade_{k}"), sys.outputs.index(f"e_{k}")
    # the immediate term of e_k (arc_k); the delayed terms only repeat it later
    w = np.logspace(-1, 4, 800)
    eye = np.eye(A.shape[0])
    h = [abs(C[o] @ np.linalg.solve(1j * x * eye - A, B[:, i]) + D[o, i]) for x in w]
    return float(max(h))


@pytest.mark.parametrize("wb", [300.0, 1000.0])
def test_servo_rejects_cylinder_torque_as_a_pid_position_loop_does(wb):
    """Hand oracle: PID position loop tau = J (kv e' + kx e + ki int e) with a
    triple pole at -wb; a torque d on the cylinder moves it by
    s / (J (s + wb)^3) d, whose peak magnitude is 1 / (J wb^2 sqrt(2) 1.5^1.5)
    at w = wb / sqrt(2); the register moves by r times that.  It vanishes as
    the tracking becomes perfect (wb -> infinity)."""
    pl = quiet_els(bandwidth=wb)
    k = 3
    u = pl.unit(k)
    J = u.cylinder_inertia + u.impression_inertia * (u.cylinder_radius / u.impression_radius) ** 2
    oracle = u.cylinder_radius / (J * wb**2 * math.sqrt(2) * 1.5**1.5)
    assert _peak_register_per_torque(pl, k) == pytest.approx(oracle, rel=0.1)


def _oscillatory(A: np.ndarray, above: float) -> np.ndarray:
    ev = np.linalg.eigvals(A)
    return np.abs(ev[(np.abs(ev.imag) > above) & (-ev.real < 0.3 * np.abs(ev))])


def test_els_has_no_shaft_resonance_only_the_cranks():
    """Every lightly damped mode above 30 rad/s of the ELS press is a doctor-blade
    crank on its gearbox spring, sqrt(K / J_eq) with J_eq = J_dr + M_dr g^2 and
    |g| <= r_dr (1 + r_dr / l_dr) (eq 12-13); press8's line shaft has modes
    outside that band."""
    els, mech = load_plant("press8_els"), load_plant("press8")
    db = els.effect("doctor_blade").params
    g_max = db.crank_radius * (1 + db.crank_radius / db.rod_length)
    lo = math.sqrt(db.crank_gearbox_stiffness / (db.crank_inertia + db.mass * g_max**2))
    hi = math.sqrt(db.crank_gearbox_stiffness / db.crank_inertia)
    f_els = _oscillatory(Linearizer(els, crank_phases=4).exact_plant(1.0).system.A, 30.0)
    assert len(f_els) == 2 * els.n_units  # one crank mode per unit (+- pairs)
    assert np.all((f_els > 0.97 * lo) & (f_els < 1.03 * hi)), f_els
    f_mech = _oscillatory(Linearizer(mech, crank_phases=4).exact_plant(1.0).system.A, 30.0)
    assert np.any((f_mech < 0.97 * lo) | (f_mech > 1.03 * hi))


def test_phase_actuator_channel_has_the_compensators_sign_and_gain():
    """A held command u_k turns cylinder k by u_k / r_k: the register's static
    gain u_k -> e_k is -1, as a compensator's lasting move (regctl.registration)."""
    ex = Linearizer(quiet_els(), crank_phases=1).exact_plant(1.0)
    sys = ex.system
    i, o = sys.inputs.index("u_3"), sys.outputs.index("e_3")
    g0 = sys.C[o] @ np.linalg.solve(-sys.A, sys.B[:, i]) + sys.D[o, i]
    # delayed channels of the arc of the same cylinder only enter e_4
    assert g0 == pytest.approx(-1.0, rel=1e-6)
    assert not any(s.startswith("psi_q") for s in sys.states)


# ------------------------------------------------------------------- noise
def test_els_noise_is_seeded_and_has_the_files_size():
    pl = load_plant("press8_els")
    a, b, c = els_noise(pl, 20000, 1), els_noise(pl, 20000, 1), els_noise(pl, 20000, 2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.std(a[0]) == pytest.approx(pl.servo.master_jitter, rel=0.03)
    q = pl.servo.encoder_resolution
    assert np.all(np.abs(a[1:]) <= q / 2)
    assert np.std(a[1:]) == pytest.approx(q / math.sqrt(12), rel=0.03)
