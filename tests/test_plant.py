"""Press definition files: validation of every bad input class, topologies,
the default press against the issue's requirements, package data."""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, drop_section, edit, embedded_text, with_units

from regctl.errors import PlantFileError
from regctl.model import crank_frequency
from regctl.plant import (
    EFFECT_IDS,
    DoctorBladeParams,
    Plant,
    embedded_plants,
    load_plant,
)


def load_error(path: Path) -> str:
    """Load ``path``, expecting a PlantFileError; returns its message."""
    with pytest.raises(PlantFileError) as info:
        load_plant(path)
    message = str(info.value)
    assert str(path) in message, "the message must name the file"
    assert "\n" not in message, "one line"
    return message


# ----------------------------------------------------------- unknown keys
@pytest.mark.parametrize(("old", "new", "key", "suggestion"), [
    ('name = "press2"', 'name = "press2"\ncolours = 2', "'colours' = 2", None),
    ("nominal_speed = 1.0", "nominal_sped = 1.0", "'line.nominal_sped' = 1.0", "nominal_speed"),
    ("modulus = 1.5e9", "modulas = 1.5e9", "'web.modulas' = 1500000000.0", "modulus"),
    ("nip_force = 8000.0", "nip_forse = 8000.0", "'unit_defaults.nip_forse' = 8000.0",
     "nip_force"),
    ("crank_phase = 0.4", "crank_phse = 0.4", "'units[0].crank_phse' = 0.4", "crank_phase"),
    ("stick_velocity = 1.0e-4", "stick_speed = 1.0e-4",
     "'effects.web_slip.stick_speed' = 0.0001", None),
    ("shaft_stiffness = 4.2e4", "shaft_stifness = 4.2e4",
     "'effects.shaft_compliance.shaft_stifness' = 42000.0", "shaft_stiffness"),
    ("[effects.differential_strain]\nenabled = true",
     "[effects.differential_strain]\nenabled = true\ngain = 2.0",
     "'effects.differential_strain.gain' = 2.0", None),
    ("[effects.differential_strain]", "[effects.diferential_strain]",
     "'effects.diferential_strain' = {'enabled': True", "differential_strain"),
    ("tension_noise = 2.0", "tension_nois = 2.0", "'sensor.tension_nois' = 2.0",
     "tension_noise"),
])
def test_unknown_key_is_named_with_its_value_and_a_suggestion(write_plant, old, new, key,
                                                               suggestion):
    msg = load_error(write_plant((old, new)))
    assert "unknown key" in msg and key in msg
    if suggestion:
        assert f"did you mean '{suggestion}'" in msg


def test_unit_defaults_typo_is_reported_in_unit_defaults_not_in_a_unit(write_plant):
    msg = load_error(write_plant(("cylinder_radius = 0.15", "cylinder_radiu = 0.15")))
    assert "'unit_defaults.cylinder_radiu' = 0.15" in msg
    assert "units[" not in msg


# ----------------------------------------------------------- missing keys
@pytest.mark.parametrize(("old", "key"), [
    ("max_speed = 1.5           # m/s (90 m/min): upper end of the drive rating\n",
     "'line.max_speed'"),
    ("thickness = 0.5e-3        # m (0.3-0.6 mm flooring webs)\n", "'web.thickness'"),
    ("cylinder_radius = 0.15    # m: circumference 0.9425 m (gravure 280-800 mm range is\n",
     "'units[0].cylinder_radius'"),
    ('[[units]]\nnumber = 1\n', "'units[0].number'"),
    ("[effects.compensator_span_change]\nenabled = true\n",
     "'effects.compensator_span_change.enabled'"),
    ("rod_length = 0.20             # m: connecting rod\n", "'effects.doctor_blade.rod_length'"),
    ('name = "press2"\n', "'name'"),
])
def test_missing_key_is_named_with_what_is_expected(write_plant, old, key):
    new = old.splitlines(keepends=True)[0] if old.startswith("[") else ""  # keep the header
    msg = load_error(write_plant((old, new)))
    assert "missing key" in msg and key in msg and "expected" in msg


@pytest.mark.parametrize("header", ["[line]", "[web]", "[motor]", "[pull_rolls]", "[sensor]",
                                    "[simulation]", "[effects.web_slip]",
                                    "[effects.cylinder_eccentricity]"])
def test_missing_section_is_named(write_plant, plant_text, header):
    msg = load_error(write_plant(text=drop_section(plant_text, header)))
    assert f"missing section {header}" in msg


def test_unit_defaults_section_is_optional_when_units_give_everything(write_plant, plant_text):
    lines = drop_section(plant_text, "[unit_defaults]")
    defaults = plant_text[plant_text.index("[unit_defaults]\n") + 16:
                          plant_text.index("\n[[units]]\n") + 1]
    defaults = "\n".join(ln for ln in defaults.splitlines()
                         if not ln.lstrip().startswith("#") and not ln.startswith("crank_phase"))
    text = lines.replace('label = "a"\n', f'label = "a"\n{defaults}\n').replace(
        'label = "b"\n', f'label = "b"\n{defaults}\n')
    plant = load_plant(write_plant(text=text))
    assert plant.units == load_plant("press2").units


# ----------------------------------------------------------- wrong types
@pytest.mark.parametrize(("old", "new", "key", "value", "found"), [
    ("modulus = 1.5e9", 'modulus = "1.5e9"', "'web.modulus'", "'1.5e9'", "found a string"),
    ("span_repeats = 5 ", "span_repeats = 5.0 ", "'unit_defaults.span_repeats'", "5.0",
     "found a float"),
    ("number = 2", "number = 2.0", "'units[1].number'", "2.0", "found a float"),
    ("nip_force = 8000.0", "nip_force = true", "'unit_defaults.nip_force'", "True",
     "found a boolean"),
    ("nip_force = 8000.0", "nip_force = [8000.0]", "'unit_defaults.nip_force'", "[8000.0]",
     "found an array"),
    ("nip_force = 8000.0", "nip_force = { value = 8000.0 }", "'unit_defaults.nip_force'",
     "{'value': 8000.0}", "found a table"),
    ("[sensor]", "[[sensor]]", "'sensor'", "[{'mark_noise'", "found an array"),
    ("[effects.web_slip]\nenabled = true", '[effects.web_slip]\nenabled = "yes"',
     "'effects.web_slip.enabled'", "'yes'", "found a string"),
    ('label = "a"', "label = 1", "'units[0].label'", "1", "found an integer"),
    ('name = "press2"', 'name = ["press2"]', "'name'", "['press2']", "found an array"),
    ("units = [2]", "units = { only = 2 }", "'effects.cylinder_eccentricity.units'",
     "{'only': 2}", "array of unit numbers"),
    ("units = [2]", 'units = "some"', "'effects.cylinder_eccentricity.units'", "'some'",
     "array of unit numbers"),
])
def test_wrong_type_names_key_value_and_type(write_plant, old, new, key, value, found):
    msg = load_error(write_plant((old, new)))
    assert key in msg and value in msg and found in msg


def test_single_units_table_instead_of_array(write_plant, plant_text):
    text = edit(plant_text,
                ('[[units]]\nnumber = 2\nlabel = "b"\nparent = 1\ncrank_phase = 1.9\n', ""),
                ("\n[[units]]\n", "\n[units]\n"))
    msg = load_error(write_plant(text=text))
    assert "'units'" in msg and "found a table" in msg and "[[units]]" in msg


# ----------------------------------------------------------- non-physical values
@pytest.mark.parametrize(("old", "new", "key", "value", "expected"), [
    # inertias
    ("inertia = 1.5             # kg m^2: rotor", "inertia = 0.0 # kg m^2: rotor",
     "'motor.inertia'", "0.0", "> 0 [kg m^2]"),
    ("station_inertia = 0.3", "station_inertia = -0.3", "'unit_defaults.station_inertia'",
     "-0.3", "> 0 [kg m^2]"),
    ("cylinder_inertia = 8.0", "cylinder_inertia = 0", "'unit_defaults.cylinder_inertia'",
     "0", "> 0 [kg m^2]"),
    ("crank_inertia = 0.02", "crank_inertia = -0.02", "'effects.doctor_blade.crank_inertia'",
     "-0.02", "> 0 [kg m^2]"),
    # stiffnesses
    ("shaft_stiffness = 4.2e4", "shaft_stiffness = -4.2e4",
     "'effects.shaft_compliance.shaft_stiffness'", "-42000.0", "> 0 [N m/rad]"),
    ("gearbox_stiffness = 2.0e5", "gearbox_stiffness = 0.0",
     "'effects.shaft_compliance.gearbox_stiffness'", "0.0", "> 0 [N m/rad]"),
    ('label = "b"', 'label = "b"\nshaft_stiffness = 0.0', "'units[1].shaft_stiffness' (unit 2)",
     "0.0", "> 0 [N m/rad]"),
    # span lengths and radii
    ("span_repeats = 5 ", "span_repeats = 0 ", "'unit_defaults.span_repeats'", "0", ">= 1"),
    ("infeed_span_length = 3.0", "infeed_span_length = -3.0",
     "'pull_rolls.infeed_span_length'", "-3.0", "> 0 [m]"),
    ("exit_span_length = 3.0", "exit_span_length = 0.0", "'pull_rolls.exit_span_length'",
     "0.0", "> 0 [m]"),
    ("cylinder_radius = 0.15", "cylinder_radius = 0.0", "'unit_defaults.cylinder_radius'",
     "0.0", "> 0 [m]"),
    ("impression_radius = 0.10", "impression_radius = -0.1",
     "'unit_defaults.impression_radius'", "-0.1", "> 0 [m]"),
    # web
    ("modulus = 1.5e9", "modulus = 0.0", "'web.modulus'", "0.0", "> 0 [Pa]"),
    ("modulus = 1.5e9", "modulus = -1.5e9", "'web.modulus'", "-1500000000.0", "> 0 [Pa]"),
    ("modulus = 1.5e9", "modulus = nan", "'web.modulus'", "nan", "non-finite"),
    ("width = 2.0               # m", "width = inf # m", "'web.width'", "inf", "non-finite"),
    # strain T/EA: <= -1 (compression) and >= 0.2 (beyond the elastic web)
    ("infeed_tension = 600.0", "infeed_tension = -2.0e6", "'line.infeed_tension'",
     "-2000000.0", "no compression"),
    # (4e5 N is beyond any web's tension before it is beyond this web's strain)
    ("infeed_tension = 600.0", "infeed_tension = 4.0e5", "'line.infeed_tension'", "400000.0",
     "a web tension of 5 to 50000 N"),
    ("modulus = 1.5e9", "modulus = 1.0e6", "'line.infeed_tension'", "600.0",
     "web.modulus"),
    # slider-crank, friction, wrap, compensator
    ("crank_radius = 0.015", "crank_radius = 0.20", "'effects.doctor_blade.crank_radius'",
     "0.2", "smaller than rod_length"),
    ("crank_radius = 0.015", "crank_radius = 0.3", "'effects.doctor_blade.crank_radius'",
     "0.3", "smaller than rod_length"),
    ("load_gradient = 10.0", "load_gradient = 100.0", "'effects.doctor_blade.load_gradient'",
     "100.0", "1 / crank_radius"),
    ("dynamic_friction = 0.3", "dynamic_friction = 0.5",
     "'effects.web_slip.dynamic_friction'", "0.5", "static_friction"),
    ("blade_friction = 0.2", "blade_friction = -0.2", "'effects.doctor_blade.blade_friction'",
     "-0.2", ">= 0"),
    ("wrap_in = 0.35", "wrap_in = 2.0", "'unit_defaults.wrap_in'", "2.0", "[0, pi/2]"),
    ("compensator_fraction = 0.5", "compensator_fraction = 1.0",
     "'unit_defaults.compensator_fraction'", "1.0", "(0, 1)"),
    ("compensator_stroke = 0.05", "compensator_stroke = 5.0",
     "'unit_defaults.compensator_stroke' (default used by unit 1)", "5.0", "span length"),
    ("compensator_rate = 0.02", "compensator_rate = 0.0", "'unit_defaults.compensator_rate'",
     "0.0", "> 0 [m/s]"),
    ("nip_force = 8000.0", "nip_force = -1.0", "'unit_defaults.nip_force'", "-1.0", ">= 0 [N]"),
    ("runout = 20.0e-6", "runout = 0.2", "'effects.cylinder_eccentricity.runout'", "0.2",
     "cylinder radius"),
    # operating range, damping, sensor and step
    ("nominal_speed = 1.0", "nominal_speed = 2.0", "'line.nominal_speed'", "2.0",
     "<= max_speed (1.5)"),
    ("damping = 0.5             # N m s/rad: bearing", "damping = -0.5 # N m s/rad: bearing",
     "'motor.damping'", "-0.5", ">= 0"),
    ("mark_noise = 5.0e-6", "mark_noise = 5.0", "'sensor.mark_noise'", "5.0", "metres"),
    ("max_step = 0.002", "max_step = 0.5", "'simulation.max_step'", "0.5", "(0, 0.05] [s]"),
    ('name = "press2"', 'name = " "', "'name'", "' '", "non-empty"),
])
def test_non_physical_value_is_rejected(write_plant, old, new, key, value, expected):
    msg = load_error(write_plant((old, new)))
    assert key in msg and f"= {value}" in msg and expected in msg


def test_value_from_unit_defaults_names_unit_defaults(write_plant):
    msg = load_error(write_plant(("station_inertia = 0.3", "station_inertia = 0.0")))
    assert "'unit_defaults.station_inertia' = 0.0" in msg
    assert "units[" not in msg


def test_value_in_a_unit_names_that_unit(write_plant):
    msg = load_error(write_plant(('label = "b"', 'label = "b"\nstation_inertia = 0.0')))
    assert "'units[1].station_inertia' (unit 2) = 0.0" in msg


# ----------------------------------------------------------- numbering and topology
@pytest.mark.parametrize(("parents", "key", "value", "expected"), [
    ({1: 0}, "'units'", "1 [[units]] entry", "at least 2"),
    ({1: 2, 2: 1}, "'units[0].parent' (unit 1)", "= 2", "cycle 1 -> 2 -> 1"),
    ({1: 0, 2: 3, 3: 4, 4: 2}, "'units[1].parent' (unit 2)", "= 3", "cycle 2 -> 3 -> 4 -> 2"),
    ({1: 0, 2: 2}, "'units[1].parent' (unit 2)", "= 2", "cannot hang from itself"),
    ({1: 0, 2: 7}, "'units[1].parent' (unit 2)", "= 7", "no such unit"),
    # unit 1's chain runs into unit 2, whose parent does not exist
    ({1: 2, 2: 9, 3: 0}, "'units[1].parent' (unit 2)", "= 9", "no such unit"),
])
def test_shaft_topology_must_be_a_tree(write_plant, plant_text, parents, key, value, expected):
    msg = load_error(write_plant(text=with_units(plant_text, parents)))
    assert key in msg and value in msg and expected in msg


@pytest.mark.parametrize(("old", "new", "key", "expected"), [
    ("number = 2", "number = 1", "'units[1].number' = 1", "duplicate unit number"),
    ("number = 2", "number = 3", "'units[1].number' = 3", "1..2"),
    ("number = 2", "number = 0", "'units[1].number' = 0", ">= 1"),
    ('label = "b"', 'label = "a"', "'units[1].label' (unit 2) = 'a'", "duplicate label"),
    ("units = [2]", "units = [3]", "'effects.cylinder_eccentricity.units' = [3]", "1..2"),
    ("[effects.shaft_compliance]\nenabled = true\nunits = \"all\"",
     "[effects.shaft_compliance]\nenabled = true\nunits = [1]",
     "'effects.shaft_compliance.units' = [1]", "enabled = false"),
])
def test_unit_numbers_and_effect_units(write_plant, old, new, key, expected):
    msg = load_error(write_plant((old, new)))
    assert key in msg and expected in msg


# ----------------------------------------------------------- files
def test_missing_file_not_toml_not_utf8(tmp_path):
    with pytest.raises(PlantFileError, match=r"nope\.toml: no such plant file.*press8"):
        load_plant(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    assert "not valid TOML" in load_error(bad)
    bad.write_bytes(b'name = "\xff"\n')
    assert "not UTF-8" in load_error(bad)
    with pytest.raises(PlantFileError, match="no such plant file"):
        load_plant(tmp_path)  # a directory


def test_every_error_class_is_a_value_error(write_plant):
    with pytest.raises(ValueError, match="web.modulus"):
        load_plant(write_plant(("modulus = 1.5e9", "modulus = 0.0")))


# ----------------------------------------------------------- topologies that must load
@pytest.mark.parametrize("parents", [
    {1: 2, 2: 0, 3: 2},  # the motor drives station 2, which carries 1 and 3
    {1: 2, 2: 0, 3: 0, 4: 3, 5: 3},  # two branches at the motor, each forking again
])
def test_branched_tree_topology_loads(write_plant, plant_text, parents):
    plant = load_plant(write_plant(text=with_units(plant_text, parents)))
    assert plant.n_units == len(parents)
    assert {u.number: u.parent for u in plant.units} == parents
    assert [u.number for u in plant.units] == list(range(1, len(parents) + 1))
    assert plant.effect("doctor_blade").units == tuple(range(1, len(parents) + 1))


def test_units_may_be_listed_in_any_order(write_plant, plant_text):
    parents = {1: 2, 2: 0, 3: 2}
    block = with_units(plant_text, parents)
    start = block.index("\n[[units]]\n") + 1
    entries = block[start:block.index("\n[effects.") + 1].split("[[units]]\n")[1:]
    shuffled = block[:start] + "".join("[[units]]\n" + e for e in reversed(entries)) + \
        block[block.index("\n[effects.") + 1:]
    a = load_plant(write_plant(text=block, name="a.toml"))
    b = load_plant(write_plant(text=shuffled, name="b.toml"))
    assert a.units == b.units


def test_branched_five_unit_press_simulates(write_plant, plant_text):
    from regctl.scenarios import get_scenario
    from regctl.simulate import Simulator

    plant = load_plant(write_plant(text=with_units(plant_text,
                                                   {1: 2, 2: 0, 3: 0, 4: 3, 5: 3})))
    res = Simulator(plant).run(get_scenario("steady"), duration=1.0)
    assert {f"etrue_{k}" for k in range(2, 6)} <= set(res.signals)
    v = plant.line.nominal_speed
    for k in range(1, 6):  # every cylinder turns at the surface speed of the line
        w = res.signals[f"w_{k}"]
        assert np.all(np.isfinite(w))
        assert np.mean(w) * plant.unit(k).cylinder_radius == pytest.approx(v, rel=1e-3)


# ----------------------------------------------------------- the default press
@pytest.fixture(scope="module")
def press8() -> Plant:
    return load_plant()


def test_default_is_the_embedded_press8(press8):
    assert press8.name == "press8" and press8.n_units == 8
    assert press8.source == "<embedded press8>"
    assert {"press2", "press8"} <= set(embedded_plants())
    assert load_plant(REPO / "plants" / "press8.toml").units == press8.units


def test_press8_crank_frequency_at_nominal_speed_is_the_papers(press8):
    for k in range(1, 9):
        f = crank_frequency(press8, k, press8.line.nominal_speed)
        assert f == pytest.approx(0.0315, rel=1e-5)


def test_press8_span_is_an_integer_number_of_circumferences(press8):
    for k in range(1, 8):  # print-unit spans 1..N-1
        u = press8.unit(k)
        repeats = press8.span_length(k) / u.circumference
        assert repeats >= 1
        assert abs(repeats - round(repeats)) < 1e-12


def test_press8_topology_is_the_papers(press8):
    label = {u.number: u.label for u in press8.units}
    number = {u.label: u.number for u in press8.units}
    # the web passes units 1..8: the left branch from its far end, then the right
    assert [label[k] for k in range(1, 9)] == ["l4", "l3", "l2", "l1", "r1", "r2", "r3", "r4"]
    parent = {u.label: u.parent for u in press8.units}
    assert parent["l1"] == 0 and parent["r1"] == 0  # motor between the branches
    for side in "lr":
        for i in range(2, 5):
            assert parent[f"{side}{i}"] == number[f"{side}{i - 1}"]


#: Keys that are identities or selectors, not physical parameters with a unit.
_NO_UNIT_KEYS = {"number", "parent", "label", "units"}


def test_press8_every_numeric_parameter_line_has_a_comment():
    bare = []
    for i, line in enumerate(embedded_text("press8").splitlines(), 1):
        m = re.match(r"\s*([A-Za-z_]+)\s*=\s*([-+]?[0-9.][^#]*)(#.*)?$", line)
        if m and m.group(1) not in _NO_UNIT_KEYS and not (m.group(3) or "").strip("# "):
            bare.append(f"{i}: {line.strip()}")
    assert not bare, "numeric lines without a unit/source comment:\n" + "\n".join(bare)


# ----------------------------------------------------------- determinism, effects
def test_loading_is_deterministic(write_plant):
    path = write_plant()
    a, b = load_plant(path), load_plant(path)
    assert a == b
    assert a.fingerprint() == b.fingerprint()
    assert a.text_hash == b.text_hash != ""
    assert dataclasses.astuple(a) == dataclasses.astuple(b)


def test_with_effect_toggles_exactly_one_effect(press8):
    for eid in EFFECT_IDS:
        before = press8.effect(eid)
        toggled = press8.with_effect(eid, enabled=not before.enabled)
        assert toggled.effect(eid).enabled is not before.enabled
        assert toggled.effect(eid).units == before.units
        assert toggled.effect(eid).params == before.params
        for other in EFFECT_IDS:
            if other != eid:
                assert toggled.effect(other) == press8.effect(other)
        assert dataclasses.replace(toggled, effects=press8.effects) == press8
    assert press8.effect("doctor_blade").enabled  # the original is unchanged


def test_with_effect_parameters_are_validated(press8):
    shorter = press8.with_effect("doctor_blade", crank_radius=0.01)
    assert shorter.effect("doctor_blade").params.crank_radius == 0.01
    assert shorter.effect("doctor_blade").params.rod_length == 0.20
    with pytest.raises(PlantFileError, match=r"DoctorBladeParams\.crank_radius = 0\.5"):
        press8.with_effect("doctor_blade", crank_radius=0.5)
    with pytest.raises(TypeError, match="crank_radiu"):
        press8.with_effect("doctor_blade", crank_radiu=0.01)
    with pytest.raises(KeyError, match="doctor_blades"):
        press8.with_effect("doctor_blades", enabled=False)
    with pytest.raises(ValueError, match="outside 1..8"):
        press8.with_effect("cylinder_eccentricity", units=(9,))


def test_programmatic_changes_are_validated(press8):
    with pytest.raises(PlantFileError, match=r"UnitParams\.station_inertia = 0"):
        press8.with_units(station_inertia=0)
    with pytest.raises(PlantFileError, match=r"UnitParams\.cylinder_radius = '0\.15'"):
        dataclasses.replace(press8.unit(1), cylinder_radius="0.15")
    with pytest.raises(PlantFileError, match="smaller than rod_length"):
        dataclasses.replace(press8.effect("doctor_blade").params, rod_length=0.01)
    unit = press8.with_units(nip_force=np.float64(1500)).unit(3)  # numpy numbers are fine
    assert type(unit.nip_force) is float and unit.nip_force == 1500.0
    assert DoctorBladeParams(**dataclasses.asdict(press8.effect("doctor_blade").params)) == \
        press8.effect("doctor_blade").params


def test_check_speed_names_the_range(press8):
    press8.check_speed(press8.line.max_speed)
    with pytest.raises(PlantFileError, match=r"2 m/s is outside the operating range \[0.3, 1.5\]"):
        press8.check_speed(2.0)
    assert math.isclose(press8.span_length(0), press8.pull_rolls.infeed_span_length)


# ----------------------------------------------------------- package data
def _copy_source(tmp_path: Path) -> Path:
    """The files ``pip install .`` needs, copied out of the work tree."""
    src = tmp_path / "src"
    shutil.copytree(REPO / "regctl", src / "regctl",
                    ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.c"))
    for name in ("pyproject.toml", "README.md"):
        if (REPO / name).exists():
            shutil.copy(REPO / name, src / name)
    return src


_PROBE = ("import regctl, regctl.plant as p; pl = p.load_plant(); "
          "print(pl.name, pl.n_units, pl.source, p.embedded_plants(), regctl.__file__)")


def _check_probe(run: subprocess.CompletedProcess, where: Path) -> None:
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("press8 8 <embedded press8> ['press2', 'press8']")
    assert str(where) in run.stdout and str(REPO) not in run.stdout


@pytest.mark.slow
def test_default_press_loads_after_a_plain_pip_install(tmp_path):
    """``pip install .`` (not editable) ships the presses as package data."""
    src = _copy_source(tmp_path)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True,
                   capture_output=True)
    python = venv / "bin" / "python"
    can_build = ("from importlib.util import find_spec as f; import setuptools; "
                 "assert f('wheel') or f('setuptools.command.bdist_wheel')")
    if subprocess.run([python, "-c", can_build], capture_output=True).returncode:
        pytest.skip("the fresh venv cannot build a wheel offline (--no-build-isolation needs "
                    "setuptools >= 70.1, or setuptools and wheel); "
                    "test_package_build_ships_the_presses checks the package data instead")
    install = subprocess.run(
        [python, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
         "--quiet", str(src)], capture_output=True, text=True)
    assert install.returncode == 0, install.stderr
    shutil.rmtree(src)  # nothing left to import from but the installed package
    run = subprocess.run([python, "-c", _PROBE], capture_output=True, text=True, cwd=tmp_path)
    _check_probe(run, venv)


@pytest.mark.slow
def test_package_build_ships_the_presses(tmp_path):
    """setuptools' build of the package (what goes into the wheel) holds the
    press files: load_plant() works from it with the source tree gone."""
    pytest.importorskip("setuptools")
    src = _copy_source(tmp_path)
    lib = tmp_path / "lib"
    build = subprocess.run(
        [sys.executable, "-c", "import setuptools; setuptools.setup()", "--quiet", "build_py",
         "--build-lib", str(lib)], cwd=src, capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    shutil.rmtree(src)
    # -S: no site-packages, so neither the editable install nor the work tree is found
    run = subprocess.run([sys.executable, "-S", "-c", _PROBE], capture_output=True, text=True,
                         cwd=tmp_path, env={"PYTHONPATH": str(lib), "PATH": "/usr/bin:/bin"})
    _check_probe(run, lib)
