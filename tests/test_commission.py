"""Commissioning (issue 25): ``regctl experiment`` and ``regctl identify``.

Hidden truth on press2: parameters moved by up to +-30 % (fixed seeds), data
from the designed experiment played on the nonlinear truth with coloured
infeed-tension fluctuation and coloured load-cell noise; the identification
starts from the unmoved file.  CI runs one seed on a 70 s record; the
10-seed coverage statistics are behind ``-m slow``.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from regctl.cli import main
from regctl.diagnose.data import measured_from_columns
from regctl.errors import DataFileError
from regctl.experiment import design_experiment, read_plan
from regctl.identify import identifiability, identify, write_outputs
from regctl.identparams import DEFAULT_PARAMETERS, PARAMETERS, apply, parse_parameters
from regctl.plant import load_plant
from regctl.scenarios import Scenario, coloured_noise
from regctl.simulate import Simulator

TOL = 50e-6  # register tolerance of the plans [m]


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    arr = np.array([[float(x) if x != "" else np.nan for x in r] for r in rows[1:]])
    return {h: arr[:, i] for i, h in enumerate(head)}


def hidden_truth(tmp: Path, seed: int, names: tuple[str, ...], *, duration: float,
                 moved: tuple[str, ...] | None = None, max_frequency: float | None = None,
                 noise_seed: int | None = None):
    """(prior, truth plant, measured data, plan, simulation) for one seed (the
    noise drawn from ``noise_seed``, default ``seed``)."""
    ns = seed if noise_seed is None else noise_seed
    prior = load_plant("press2")
    rng = np.random.default_rng([25, seed])
    moved = names if moved is None else moved
    truth = apply(prior, {n: PARAMETERS[n].get(prior) * (1 + rng.uniform(-0.3, 0.3))
                          for n in moved})
    plan = design_experiment(prior, duration=duration, tolerance=TOL, seed=seed,
                             parameters=names, max_frequency=max_frequency)
    sc = Scenario("commissioning", "designed experiment", duration,
                  tension_noise_rms=0.005, tension_noise_corner=0.2)
    res = Simulator(truth).run(sc, duration=duration, commands=plan.commands(), seed=ns)
    path = res.to_csv(tmp / f"truth{seed}_{ns}.csv")
    cols = _read_csv(path)
    nrng = np.random.default_rng([25, ns, 1])
    for j in range(prior.n_units + 1):  # coloured load-cell noise, 2 N RMS, 2 Hz corner
        cols[f"T_{j}"] = cols[f"T_{j}"] + coloured_noise(cols["t"], 2.0, 2.0, nrng)
    # the commands as the PLC logs them (the plan's own samples), not simulate's
    # u_k column, which averages the held command over two record steps
    # (cos(pi f dt) = 0.998 at 2 Hz: a 0.1-0.3 % floor in E A, see commissioning.md)
    for i, k in enumerate(range(2, prior.n_units + 1)):
        cols[f"u_{k}"] = np.interp(cols["t"], plan.t, plan.u[i], right=0.0)
    keep = {k: v for k, v in cols.items() if not k.startswith(("eps_", "etrue_", "w_"))}
    data = measured_from_columns(keep, prior, source=f"truth{seed}.csv")
    return prior, truth, data, plan, res


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """One hidden-truth identification: E A and the servo bandwidth moved and
    fitted from the D-optimal plan (60 s)."""
    tmp = tmp_path_factory.mktemp("ident")
    names = ("web_EA", "compensator_bandwidth")
    prior, truth, data, plan, res = hidden_truth(tmp, 3, names, duration=60.0)
    result = identify([data], prior, names)
    return prior, truth, result, tmp


@pytest.fixture(scope="module")
def lowband(tmp_path_factory):
    """E A moved; E A and the two stiffnesses in series fitted from a plan
    excited only below 0.1 Hz, where the shaft's wind-up is the series
    compliance's and far below the noise (with the 0.5-2 Hz D-optimal plan
    both stiffnesses came out at +-18 %: identifiable)."""
    tmp = tmp_path_factory.mktemp("lowband")
    names = ("web_EA", "shaft_stiffness", "gearbox_stiffness")
    prior, truth, data, plan, res = hidden_truth(tmp, 4, names, duration=60.0,
                                                 moved=("web_EA",), max_frequency=0.1)
    result = identify([data], prior, names)
    return prior, truth, result, plan


def test_truth_within_interval(fitted):
    _, truth, result, _ = fitted
    est = {e.name: e for e in result.estimates}
    for n in ("web_EA", "compensator_bandwidth"):
        e = est[n]
        true = PARAMETERS[n].get(truth)
        assert e.identified, n
        assert e.low <= true <= e.high, (n, true, e.low, e.high)
        # informative: the interval is far narrower than the +-30 % the truth was moved by
        assert (e.high - e.low) / e.value < 0.1, (n, e.low, e.high)
        # and the estimate moved from the prior towards the truth
        assert abs(e.value - true) < 0.5 * abs(e.prior - true) + 1e-12, n


def test_unidentifiable_reported(lowband):
    _, truth, result, plan = lowband
    assert max(float(k.split("-")[1].split()[0]) for k in
               plan.info["design"]["chosen"]["band_weights"]) <= 0.1
    est = {e.name: e for e in result.estimates}
    unident = result.identifiability["unidentified"]
    named = {p for u in unident for p in u["parameters"]}
    assert {"shaft_stiffness", "gearbox_stiffness"} <= named
    for n in ("shaft_stiffness", "gearbox_stiffness"):
        e = est[n]
        assert not e.identified
        # not a falsely narrow interval: at least the prior bounds (factor 3)
        assert e.low <= e.bounds[0] * (1 + 1e-9) and e.high >= e.bounds[1] * (1 - 1e-9)
        assert e.low <= PARAMETERS[n].get(truth) <= e.high
    assert all(u["separated_by"] for u in unident)
    assert "web_EA" not in named
    assert est["web_EA"].identified


def test_identified_plant_loads_everywhere(fitted, lowband, tmp_path):
    _, _, low, _ = lowband
    write_outputs(low, tmp_path / "low")
    assert "NOT IDENTIFIED" in (tmp_path / "low" / "plant_identified.toml").read_text()
    prior, _, result, _ = fitted
    out = write_outputs(result, tmp_path / "id", digests={"truth3.csv": "0" * 64})
    assert sorted(os.listdir(out)) == ["identification.json", "index.html",
                                       "plant_identified.toml"]
    back = load_plant(out / "plant_identified.toml")
    for e in result.estimates:
        assert PARAMETERS[e.name].get(back) == pytest.approx(e.value, rel=1e-12)
    text = (out / "plant_identified.toml").read_text()
    assert "95 % CI" in text and "NOT IDENTIFIED" not in text
    doc = json.loads((out / "identification.json").read_text())
    assert set(doc["parameters"]) == {e.name for e in result.estimates}
    assert doc["model_evaluations"] == result.model_evaluations > 0
    for ch in ("T_1", "T_2", "e_2"):
        assert ch in doc["validation"]
    # the identified model fits the held-out part better than the prior
    v = doc["validation"]["T_1"]
    assert v["after"]["rms"] < v["before"]["rms"]
    assert "data:image/png;base64" in (out / "index.html").read_text()
    # linearize works on it (a command that loads the plant)
    assert main(["linearize", str(out / "plant_identified.toml"), "--speeds", "1.0",
                 "--out", str(tmp_path / "lin.json")]) == 0


def test_two_records(tmp_path):
    """Several records fit together: one residual vector, validation per record."""
    names = ("web_EA",)
    prior, _, d1, _, _ = hidden_truth(tmp_path, 5, names, duration=60.0, moved=())
    _, _, d2, _, _ = hidden_truth(tmp_path, 6, names, duration=60.0, moved=())
    one = identify([d1], prior, names)
    both = identify([d1, d2], prior, names)
    assert both.n_residuals > 1.9 * one.n_residuals
    assert {"T_1 (record 1)", "T_1 (record 2)"} <= set(both.validation)
    e1, e2 = one.estimates[0], both.estimates[0]
    true = PARAMETERS["web_EA"].get(prior)
    assert e2.low <= true <= e2.high
    # twice the data: a narrower interval (by about sqrt 2)
    assert e2.log_sd < 0.85 * e1.log_sd


def test_identifiability_svd_oracle():
    """Two columns that enter only as a product (log-parameter sum) are one
    direction: the SVD names the difference as not identified."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal(400)
    b = rng.standard_normal(400)
    J = np.column_stack([a, a * (1 + 1e-9), b])  # columns 1, 2 indistinguishable
    out = identifiability(J, 1.0, ["shaft_stiffness", "gearbox_stiffness", "web_EA"])
    assert len(out["unidentified"]) == 1
    u = out["unidentified"][0]
    assert set(u["parameters"]) == {"shaft_stiffness", "gearbox_stiffness"}
    w = u["weights"]
    assert w["shaft_stiffness"] * w["gearbox_stiffness"] < 0  # their ratio is unknown
    assert any(abs(p["correlation"]) > 0.99 for p in out["correlations"])


@pytest.mark.parametrize("signal", ["multisine", "prbs"])
def test_experiment_limits_on_nonlinear_press(signal):
    plant = load_plant("press2")
    dur = 60.0
    plan = design_experiment(plant, duration=dur, tolerance=TOL, seed=1, signal=signal)
    sc = Scenario("steady", "no excitation", dur)
    base = Simulator(plant).run(sc, duration=dur, seed=0)
    run = Simulator(plant).run(sc, duration=dur, seed=0, commands=plan.commands())
    u = plant.unit(1)
    dl = run.history["dl2"]
    rate = np.abs(np.diff(dl)) / np.diff(run.history.t)
    assert np.max(np.abs(dl)) <= u.compensator_stroke
    assert np.max(rate) <= u.compensator_rate * (1 + 1e-9)
    exc = np.max(np.abs(run.signals["etrue_2"] - base.signals["etrue_2"]))
    assert exc <= TOL, exc
    # scaled to use the tolerance, not a vacuously small plan
    assert exc >= 0.2 * TOL, exc
    info = plan.info
    assert info["predicted_register_excursion_m"]["e_2"] <= TOL
    assert max(c["d_efficiency"] for c in info["design"]["candidates"]) == pytest.approx(1.0)
    assert info["identifies"] == list(DEFAULT_PARAMETERS)


def test_experiment_seeded():
    plant = load_plant("press2")
    kw = {"duration": 40.0, "parameters": ("web_EA",)}
    a = design_experiment(plant, seed=4, **kw)
    b = design_experiment(plant, seed=4, **kw)
    c = design_experiment(plant, seed=5, **kw)
    assert np.array_equal(a.u, b.u)
    assert not np.array_equal(a.u, c.u)


def test_plan_playback_cli(tmp_path):
    plan_csv = tmp_path / "plan.csv"
    assert main(["experiment", "press2", "--out", str(plan_csv), "--duration", "20",
                 "--tolerance", "30"]) == 0
    side = json.loads(plan_csv.with_suffix(".json").read_text())
    assert side["tolerance_m"] == pytest.approx(30e-6)
    assert side["identifies"] and side["limits"]["u_2"]["stroke_m"] > 0
    rec = tmp_path / "rec.csv"
    assert main(["simulate", "press2", "--commands", str(plan_csv), "--out", str(rec)]) == 0
    cols = _read_csv(rec)
    plan = read_plan(plan_csv, load_plant("press2"))
    assert cols["t"][-1] == pytest.approx(plan.t[-1])
    # the record's u_2 is the plan, played back (simulator holds per 10 ms record)
    np.testing.assert_allclose(cols["u_2"][:-1],
                               np.interp(cols["t"], plan.t, plan.u[0])[:-1],
                               atol=0.05 * np.max(np.abs(plan.u)))
    assert np.max(np.abs(cols["u_2"])) > 0


def test_bad_inputs(tmp_path, capsys):
    plant = load_plant("press2")
    with pytest.raises(ValueError, match="unknown parameter 'web_modulus'"):
        parse_parameters("web_EA,web_modulus")
    with pytest.raises(ValueError, match="always estimated"):
        parse_parameters("mark_noise")
    # a record too short for the slowest time constant, named
    # at 0.4 m/s the spans' transport time is 11.8 s: 90 s is under 12 of them
    plan = design_experiment(plant, duration=90.0, seed=0, speed=0.4)
    sc = Scenario("s", "slow", 90.0, speed=0.4 / plant.line.max_speed)
    res = Simulator(plant).run(sc, duration=90.0, commands=plan.commands(), seed=0)
    path = res.to_csv(tmp_path / "short.csv")
    cols = _read_csv(path)
    data = measured_from_columns(cols, plant, source="short.csv")
    with pytest.raises(DataFileError, match=r"short\.csv.*too short.*span 1 transport time"):
        identify([data], plant, ["web_EA"])
    # the CLI: a clear error, exit 1, no traceback, nothing written
    out = tmp_path / "o"
    assert main(["identify", str(path), "--plant", "press2", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "too short" in err and "Traceback" not in err and not out.exists()
    assert main(["identify", str(path), "--plant", "press2", "--parameters", "EA",
                 "--out", str(out)]) == 1
    assert "unknown parameter 'EA'" in capsys.readouterr().err
    # missing column
    bad = tmp_path / "bad.csv"
    with open(path) as f, open(bad, "w") as g:
        for line in f:
            g.write(",".join(c for i, c in enumerate(line.rstrip("\n").split(","))
                             if i != 3) + "\n")
    with open(path) as f:
        head = f.readline().split(",")
    assert main(["identify", str(bad), "--plant", "press2", "--out", str(out)]) == 1
    assert f"missing column '{head[3]}'" in capsys.readouterr().err
    # a plan without its column, or beyond the stroke
    p = tmp_path / "p.csv"
    p.write_text("t,u_3\n0,0\n1,0\n")
    with pytest.raises(DataFileError, match="missing column 'u_2'"):
        read_plan(p, plant)
    p.write_text("t,u_2\n0,0\n1,0.2\n")
    with pytest.raises(DataFileError, match="exceeds the compensator stroke"):
        read_plan(p, plant)
    assert main(["experiment", "press2", "--out", str(tmp_path / "x.csv"),
                 "--tolerance", "-5"]) == 1
    assert "--tolerance" in capsys.readouterr().err


# --------------------------------------------------------------------------
# Slow: coverage over 10 seeds (outside CI: pytest -m slow)
# --------------------------------------------------------------------------
@pytest.mark.slow
def test_coverage_ten_seeds(tmp_path):
    """Default parameter set, all moved by up to +-30 %, 10 seeds, 120 s records:
    the truth within the 95 % interval for >= 90 % of the estimates."""
    seeds = [int(s) for s in os.environ.get("REGCTL_IDENT_SEEDS", "0-9").split("-")]
    seeds = list(range(seeds[0], seeds[-1] + 1))
    hits, total, widths, lines = 0, 0, [], []
    report = os.environ.get("REGCTL_IDENT_REPORT")
    for seed in seeds:
        prior, truth, data, _, _ = hidden_truth(tmp_path, seed, DEFAULT_PARAMETERS,
                                                duration=120.0)
        r = identify([data], prior, DEFAULT_PARAMETERS)
        for e in r.estimates:
            true = PARAMETERS[e.name].get(truth)
            ok = e.low <= true <= e.high
            hits += ok
            total += 1
            widths.append(0.5 * (e.high - e.low) / e.value)
            lines.append(f"seed {seed} {e.name} truth {true:.6g} est {e.value:.6g} "
                         f"[{e.low:.6g}, {e.high:.6g}] {'in' if ok else 'OUT'} "
                         f"({r.model_evaluations} evals, {r.wall_time_s:.1f} s)")
        if report:  # as it goes: a long run leaves what it measured
            Path(report).write_text("\n".join(lines) + "\n")
    if report:
        Path(report).write_text("\n".join(lines) + f"\ncoverage {hits}/{total}, median "
                                f"relative half-width {np.median(widths):.4g}\n")
    assert hits >= math.ceil(0.9 * total), "\n".join(lines)


@pytest.mark.slow
def test_bootstrap_spread(tmp_path):
    """Parametric bootstrap on one case (seed 3's truth and plan, 10 noise
    draws): the spread of the estimates over the draws agrees with the
    Fisher standard deviations the fit reports (within a factor 2)."""
    draws = range(100, 110)
    est: dict[str, list[float]] = {n: [] for n in DEFAULT_PARAMETERS}
    sds: dict[str, list[float]] = {n: [] for n in DEFAULT_PARAMETERS}
    for ns in draws:
        prior, truth, data, _, _ = hidden_truth(tmp_path, 3, DEFAULT_PARAMETERS,
                                                duration=120.0, noise_seed=ns)
        r = identify([data], prior, DEFAULT_PARAMETERS)
        for e in r.estimates:
            est[e.name].append(math.log(e.value))
            sds[e.name].append(e.log_sd)
    lines = []
    for n in DEFAULT_PARAMETERS:
        spread = float(np.std(est[n], ddof=1))
        fisher = float(np.median(sds[n]))
        lines.append(f"{n}: bootstrap sd {spread:.4g}, Fisher sd {fisher:.4g} (log units), "
                     f"ratio {spread / fisher:.3g}")
    report = os.environ.get("REGCTL_IDENT_REPORT")
    if report:
        Path(report).write_text("\n".join(lines) + "\n")
    for n in DEFAULT_PARAMETERS:
        spread = float(np.std(est[n], ddof=1))
        assert 0.5 <= spread / float(np.median(sds[n])) <= 2.0, "\n".join(lines)
