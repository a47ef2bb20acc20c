"""Scenarios: user files, validation, the seeded coloured noise, built-in profiles."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from regctl.errors import PlantFileError, ScenarioError
from regctl.plant import load_plant
from regctl.scenarios import BUILTIN, Scenario, coloured_noise, get_scenario, load_scenarios


@pytest.fixture(scope="module")
def press2():
    return load_plant("press2")


GOOD = """
[scenario.fast-ramp]
description = "20 % to 90 % of max speed in 10 s"
duration = 40.0
speed = 0.2
ramp = { start = 5.0, duration = 10.0, to = 0.9 }
tension_step = { time = 10.0, size = 0.05 }
tension_noise = { rms = 0.01 }
splice = { time = 5.0, depth = 0.1 }
mark_dropout = 0.1

[scenario.plain]
duration = 3
speed = "nominal"
"""


def test_user_scenario_file_loads(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(GOOD)
    scenarios = load_scenarios(path)
    assert list(scenarios) == ["fast-ramp", "plain"]
    s = scenarios["fast-ramp"]
    assert s == Scenario("fast-ramp", "20 % to 90 % of max speed in 10 s", 40.0, speed=0.2,
                         ramp_start=5.0, ramp_duration=10.0, ramp_to=0.9,
                         tension_step_time=10.0, tension_step_size=0.05,
                         tension_noise_rms=0.01, tension_noise_corner=0.2,  # default corner
                         splice_time=5.0, splice_depth=0.1, mark_dropout=0.1)
    plain = scenarios["plain"]
    assert plain.duration == 3.0 and isinstance(plain.duration, float)
    assert plain.speed is None and plain.ramp_to is None and plain.description == ""
    assert get_scenario("plain", scenarios) is plain
    assert get_scenario("steady", scenarios) is BUILTIN["steady"]


def test_user_scenario_shadows_a_builtin_of_the_same_name(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("[scenario.steady]\nduration = 7.0\n")
    assert get_scenario("steady", load_scenarios(path)).duration == 7.0


@pytest.mark.parametrize(("body", "key", "expected"), [
    # unknown keys, with a suggestion where one is close
    ("duraton = 5.0", "unknown key 'scenario.x.duraton' = 5.0", "did you mean 'duration'"),
    ("duration = 5.0\nramp = { strat = 1.0, duration = 2.0, to = 0.5 }",
     "unknown key 'scenario.x.ramp.strat' = 1.0", "did you mean 'start'"),
    ("duration = 5.0\nnoise = 0.01", "unknown key 'scenario.x.noise' = 0.01", "expected one of"),
    # wrong types
    ('duration = "5"', "key 'scenario.x.duration' = '5'", "a number > 0 [s]"),
    ("duration = true", "key 'scenario.x.duration' = True", "a number > 0 [s]"),
    ("duration = 5.0\nspeed = true", "key 'scenario.x.speed' = True", "a number > 0"),
    ('duration = 5.0\nspeed = "fast"', "key 'scenario.x.speed' = 'fast'", '"nominal" or'),
    ("duration = 5.0\nramp = 3", "key 'scenario.x.ramp' = 3", "a table { start = ..."),
    ("duration = 5.0\ndescription = 3", "key 'scenario.x.description' = 3", "a string"),
    ("duration = 5.0\nmark_dropout = [0.1]", "key 'scenario.x.mark_dropout' = [0.1]",
     "in [0, 1)"),
    # missing keys
    ('description = "no duration"', "missing key 'scenario.x.duration'", "a number > 0 [s]"),
    ("duration = 5.0\nramp = { duration = 2.0 }", "missing key 'scenario.x.ramp.to'",
     "a number > 0 [fraction of max_speed]"),
    # values out of range
    ("duration = -5.0", "key 'scenario.x.duration' = -5.0", "a number > 0 [s]"),
    ("duration = 0", "key 'scenario.x.duration' = 0", "a number > 0 [s]"),
    ("duration = nan", "key 'scenario.x.duration' = nan", "a number > 0 [s]"),
    ("duration = 5.0\nspeed = -0.2", "key 'scenario.x.speed' = -0.2", "> 0"),
    ("duration = 5.0\nramp = { duration = 0.0, to = 0.5 }",
     "key 'scenario.x.ramp.duration' = 0.0", "> 0 [s]"),
    ("duration = 5.0\nramp = { start = -1.0, duration = 2.0, to = 0.5 }",
     "key 'scenario.x.ramp.start' = -1.0", ">= 0 [s]"),
    ("duration = 5.0\ntension_step = { time = 1.0, size = -1.0 }",
     "key 'scenario.x.tension_step.size' = -1.0", "in (-1, 1]"),
    ("duration = 5.0\ntension_step = { time = 1.0, size = 5.0 }",
     "key 'scenario.x.tension_step.size' = 5.0", "0.05 is +5 %"),
    ("duration = 5.0\ntension_noise = { rms = 0.01, corner = 0.0 }",
     "key 'scenario.x.tension_noise.corner' = 0.0", "> 0 [Hz]"),
    ("duration = 5.0\ntension_noise = { rms = 0.5 }",
     "key 'scenario.x.tension_noise.rms' = 0.5", "in [0, 0.2)"),
    ("duration = 5.0\nsplice = { time = 1.0, depth = 1.0 }",
     "key 'scenario.x.splice.depth' = 1.0", "in [0, 1)"),
    ("duration = 5.0\nsplice = { time = -1.0, depth = 0.1 }",
     "key 'scenario.x.splice.time' = -1.0", ">= 0 [s]"),
    ("duration = 5.0\nmark_dropout = 1.0", "key 'scenario.x.mark_dropout' = 1.0", "in [0, 1)"),
])
def test_bad_user_scenario_is_named(tmp_path, body, key, expected):
    path = tmp_path / "scen.toml"
    path.write_text(f"[scenario.x]\n{body}\n")
    with pytest.raises(ScenarioError) as info:
        load_scenarios(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    assert key in msg and expected in msg


@pytest.mark.parametrize(("text", "expected"), [
    ("foo = 1\n[scenario.x]\nduration = 1.0\n", "unknown key 'foo' = 1 at top level"),
    ("scenario = 3\n", "key 'scenario' = 3: expected at least one [scenario.<name>]"),
    ("[scenario]\n", "expected at least one [scenario.<name>] table"),
    ("[scenario]\nx = 3\n", "key 'scenario.x' = 3: expected a table [scenario.x]"),
    ("[scenario.x\n", "not valid TOML"),
])
def test_bad_scenario_file_structure(tmp_path, text, expected):
    path = tmp_path / "scen.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=f"^{path}: ") as info:
        load_scenarios(path)
    assert expected in str(info.value)


def test_missing_or_unreadable_scenario_file(tmp_path):
    with pytest.raises(ScenarioError, match="none.toml: no such scenario file"):
        load_scenarios(tmp_path / "none.toml")
    with pytest.raises(ScenarioError, match="cannot read the scenario file"):
        load_scenarios(tmp_path)
    (tmp_path / "latin1.toml").write_bytes(b"[scenario.x]\ndescription = '\xe9'\n")
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenarios(tmp_path / "latin1.toml")


def test_programmatic_scenario_is_validated():
    with pytest.raises(ScenarioError, match=r"scenario x: duration = -1\.0: expected a number > 0"):
        Scenario("x", "", -1.0)
    with pytest.raises(ScenarioError, match="ramp_duration = 0.0"):
        Scenario("x", "", 10.0, ramp_to=0.8)
    with pytest.raises(ScenarioError, match="mark_dropout = 1.5"):
        dataclasses.replace(BUILTIN["mark-dropout"], mark_dropout=1.5)


def test_unknown_scenario_name_suggests_and_lists():
    with pytest.raises(ScenarioError, match="did you mean 'speed-ramp'.*tension-noise"):
        get_scenario("speed_ramp")


def test_scenario_must_fit_the_plant(press2):
    for name in BUILTIN:
        BUILTIN[name].check(press2)
    with pytest.raises(PlantFileError, match="final speed 1.8 m/s is outside"):
        Scenario("over", "", 10.0, ramp_duration=5.0, ramp_to=1.2).check(press2)
    thin = dataclasses.replace(press2, web=dataclasses.replace(press2.web, thickness=1.5e-6))
    with pytest.raises(ScenarioError, match=r"tension_step_size = 0.8 .* strain 0.24 "):
        Scenario("pull", "", 10.0, tension_step_size=0.8).check(thin)


# ----------------------------------------------------------- coloured noise
T_LONG = np.arange(0.0, 2000.0, 0.01)  # 200 000 samples, 2500 corner periods


def test_coloured_noise_is_seeded():
    a = coloured_noise(T_LONG[:5000], 0.01, 0.2, np.random.default_rng(7))
    b = coloured_noise(T_LONG[:5000], 0.01, 0.2, np.random.default_rng(7))
    c = coloured_noise(T_LONG[:5000], 0.01, 0.2, np.random.default_rng(8))
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.corrcoef(a, c)[0, 1] < 0.2  # another seed is another record


@pytest.mark.parametrize(("rms", "corner", "seed"), [(0.01, 0.2, 0), (0.05, 1.0, 1),
                                                     (2.0, 0.05, 2)])
def test_coloured_noise_rms_over_a_long_record(rms, corner, seed):
    x = coloured_noise(T_LONG, rms, corner, np.random.default_rng(seed))
    assert np.sqrt(np.mean(x**2)) == pytest.approx(rms, rel=0.10)
    assert abs(np.mean(x)) < 0.1 * rms


def test_coloured_noise_is_first_order_coloured():
    # AR(1) autocorrelation exp(-2 pi f_c tau): e^-1 at tau = 1/(2 pi f_c)
    x = coloured_noise(T_LONG, 1.0, 0.2, np.random.default_rng(3))
    lag = round(1.0 / (2 * np.pi * 0.2) / 0.01)
    rho = np.mean(x[:-lag] * x[lag:]) / np.mean(x * x)
    assert rho == pytest.approx(np.exp(-2 * np.pi * 0.2 * lag * 0.01), abs=0.06)
    rho_white = np.mean(x[:-1000] * x[1000:]) / np.mean(x * x)  # 10 s: forgotten
    assert abs(rho_white) < 0.08


def test_coloured_noise_starts_stationary():
    rng = np.random.default_rng(4)
    first = np.array([coloured_noise(T_LONG[:3], 0.01, 0.2, rng)[0] for _ in range(4000)])
    assert np.sqrt(np.mean(first**2)) == pytest.approx(0.01, rel=0.05)


def test_coloured_noise_rejects_bad_arguments():
    with pytest.raises(ValueError, match="corner"):
        coloured_noise(T_LONG[:10], 0.01, 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rms"):
        coloured_noise(T_LONG[:10], -0.01, 0.2, np.random.default_rng(0))


def test_tension_noise_scenario_is_one_percent_rms(press2):
    T = get_scenario("tension-noise").infeed_tension(press2, T_LONG, np.random.default_rng(0))
    rel = T / press2.line.infeed_tension - 1.0
    assert np.sqrt(np.mean(rel**2)) == pytest.approx(0.01, rel=0.10)


# ----------------------------------------------------------- built-in profiles
def test_speed_ramp_goes_from_40_to_100_percent_of_max_speed_in_30_s(press2):
    scen = get_scenario("speed-ramp")
    vmax = press2.line.max_speed
    t = np.arange(0.0, scen.duration + 1e-9, 0.01)
    v, a = scen.speed_profile(press2, t)
    assert v[0] == pytest.approx(0.4 * vmax) and v[-1] == pytest.approx(vmax)
    assert scen.initial_speed(press2) == pytest.approx(0.4 * vmax)
    moving = t[(v > 0.4 * vmax * (1 + 1e-9)) & (v < vmax * (1 - 1e-9))]
    assert moving[-1] - moving[0] == pytest.approx(30.0, abs=0.02)
    mid = (t > moving[0] + 0.1) & (t < moving[-1] - 0.1)
    assert np.allclose(a[mid], 0.6 * vmax / 30.0)
    assert np.allclose(np.gradient(v[mid], t[mid]), 0.6 * vmax / 30.0)
    assert np.all(a[t < moving[0] - 0.01] == 0) and np.all(a[t > moving[-1] + 0.01] == 0)
    assert np.all(np.diff(v) >= 0)


def test_builtin_scenarios_are_the_issues(press2):
    assert set(BUILTIN) == {"steady", "speed-ramp", "speed-ramp-announced", "tension-step",
                            "tension-noise", "splice", "mark-dropout"}
    ramp, announced = get_scenario("speed-ramp"), get_scenario("speed-ramp-announced")
    # the same ramp, announced 5 s before it starts (at t = 0)
    assert (ramp.ramp_notice, announced.ramp_notice) == (0.0, 5.0)
    assert announced.parameters() == {**ramp.parameters(), "ramp_notice": 5.0}
    steady = get_scenario("steady")
    t = np.array([0.0, 50.0])
    v, a = steady.speed_profile(press2, t)
    assert np.allclose(v, press2.line.nominal_speed) and np.all(a == 0)
    rng = np.random.default_rng(0)
    T = get_scenario("tension-step").infeed_tension(press2, np.array([9.99, 10.0, 30.0]), rng)
    assert np.allclose(T / press2.line.infeed_tension, [1.0, 1.05, 1.05])
    splice = get_scenario("splice")
    assert (splice.splice_time, splice.splice_depth) == (5.0, 0.1)
    assert get_scenario("mark-dropout").mark_dropout == 0.1


def test_delayed_scenario_moves_every_event():
    sc = get_scenario("speed-ramp").delayed(7.0)
    ramp = get_scenario("speed-ramp")
    assert sc.duration == ramp.duration + 7.0 and sc.ramp_start == ramp.ramp_start + 7.0
    step = get_scenario("tension-step").delayed(3.0)
    assert step.tension_step_time == get_scenario("tension-step").tension_step_time + 3.0
    splice = get_scenario("splice").delayed(2.0)
    assert splice.splice_time == get_scenario("splice").splice_time + 2.0


def test_warmup_is_cut_off_and_leaves_the_response_unchanged(press2):
    # open loop, no doctor blade: the press is time-invariant at its trim, so
    # a warm-up before the step must leave the response to it as it was, on
    # the scenario's own clock
    from regctl.simulate import Simulator

    plant = press2.with_effect("doctor_blade", enabled=False)
    sc = dataclasses.replace(get_scenario("tension-step"), duration=25.0)
    sim = Simulator(plant)
    a = sim.run(sc, seed=3)
    b = sim.run(sc, seed=3, warmup=6.0)
    assert b.t[0] == 0.0 and b.t[-1] == pytest.approx(a.t[-1])
    assert b.info["warmup_s"] == 6.0 and b.scenario == sc
    for k in range(2, plant.n_units + 1):
        ea, eb = a.signals[f"etrue_{k}"], b.signals[f"etrue_{k}"]
        assert np.max(np.abs(ea)) > 1e-6  # the step moved the register
        assert np.max(np.abs(eb - ea)) < 1e-3 * np.max(np.abs(ea))
        assert b.marks[k][0].min() >= 0.0
    with pytest.raises(ValueError, match="warmup"):
        sim.run(sc, warmup=-1.0)


def test_the_drive_learns_of_a_ramp_when_it_is_asked_for(press2):
    """speed_command: (reference, target, rate, ramp start) of the drive's
    ramp generator; before the ramp is asked for the target is the present
    speed and the start NaN (a controller cannot know of a ramp not yet
    asked for)."""
    sc = get_scenario("speed-ramp")  # 0.6 -> 1.5 m/s over 5..35 s
    before = sc.speed_command(press2, 4.9)
    assert before[:3] == pytest.approx((0.6, 0.6, 0.0)) and math.isnan(before.ramp_start)
    ref, target, rate, start = sc.speed_command(press2, 20.0)
    assert ref == pytest.approx(0.6 + 0.9 * 15 / 30) and target == 1.5
    assert rate == pytest.approx(0.03) and start == 5.0
    assert sc.speed_command(press2, 50.0) == pytest.approx((1.5, 1.5, 0.03, 5.0))
    down = dataclasses.replace(sc, speed=0.8, ramp_to=0.4)
    assert down.speed_command(press2, 10.0)[1:3] == pytest.approx((0.6, 0.02))  # 1.2 -> 0.6
    steady = get_scenario("steady")
    v = press2.line.nominal_speed
    assert steady.speed_command(press2, 30.0)[:3] == pytest.approx((v, v, 0.0))
    assert math.isnan(steady.speed_command(press2, 30.0).ramp_start)


def test_a_ramp_announced_ahead(press2, tmp_path):
    """ramp.notice: the drive announces the ramp (target, rate, start) that
    long before it starts; the speed itself is unchanged, and the run is
    scored from the announcement."""
    from regctl.metrics import scenario_onset

    f = tmp_path / "s.toml"
    f.write_text('[scenario.n]\nduration = 40.0\nspeed = 0.4\n'
                 'ramp = { start = 8.0, duration = 30.0, to = 1.0, notice = 3.0 }\n')
    sc = load_scenarios(f)["n"]
    assert sc.ramp_notice == 3.0 and scenario_onset(sc) == 5.0
    quiet = sc.speed_command(press2, 4.99)
    assert quiet[:3] == pytest.approx((0.6, 0.6, 0.0)) and math.isnan(quiet.ramp_start)
    # announced: the reference still at the initial speed, the start ahead
    assert sc.speed_command(press2, 5.0) == pytest.approx((0.6, 1.5, 0.03, 8.0))
    assert sc.speed_command(press2, 7.9) == pytest.approx((0.6, 1.5, 0.03, 8.0))
    t = np.linspace(0, 40, 401)
    plain = dataclasses.replace(sc, ramp_notice=0.0)
    assert np.array_equal(sc.speed_profile(press2, t)[0], plain.speed_profile(press2, t)[0])
    assert scenario_onset(plain) == 8.0
    assert get_scenario("speed-ramp").ramp_notice == 0.0  # the built-in ramp is not announced
    # delayed (a warm-up): the announcement moves with the ramp
    d = sc.delayed(10.0)
    assert d.ramp_start == 18.0 and d.ramp_notice == 3.0


@pytest.mark.parametrize("ramp, expected", [
    ("{ start = 2.0, duration = 10.0, to = 1.0, notice = 3.0 }",
     "ramp_notice = 3.0 s: expected at most"),
    ("{ start = 5.0, duration = 10.0, to = 1.0, notice = -1.0 }",
     "ramp.notice' = -1.0: expected a number >= 0"),
    ("{ start = 5.0, duration = 10.0, to = 1.0, notise = 1.0 }", "did you mean 'notice'"),
])
def test_bad_ramp_notice_is_named(tmp_path, ramp, expected):
    f = tmp_path / "s.toml"
    f.write_text(f"[scenario.n]\nduration = 40.0\nspeed = 0.4\nramp = {ramp}\n")
    with pytest.raises(ScenarioError, match=re.escape(expected)) as err:
        load_scenarios(f)
    assert str(f) in str(err.value)
