"""Interaction between units (regctl.interaction, ``regctl interaction``).

Oracles that share no code with the module: the RGA of a textbook 2x2 matrix
from its closed form, the row and column sums of any RGA, the identity for
decoupled and triangular plants, and the steady-state kinematics of a
compensator: a held command u lengthens the web path of span k-1 by u, so
the marks of colour k arrive u late, e_k = -u, and no other colour keeps
any error (the spans' strains return to what the cylinder speeds set).
The causality of the web path: with a rigid line shaft and a line drive that
holds its speed, a compensator step cannot move the colours upstream of it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import numpy as np
import pytest

from regctl import cli
from regctl.interaction import (
    InteractionError,
    analyse,
    interaction_at,
    relative_gain_array,
    rga_number,
    step_propagation,
)
from regctl.linearize import Linearizer
from regctl.plant import load_plant


@pytest.fixture(scope="module")
def press8():
    return load_plant("press8")


@pytest.fixture(scope="module")
def lp8(press8):
    return Linearizer(press8).linearize(press8.line.nominal_speed, per_repeat=True)


@pytest.fixture(scope="module")
def lp2():
    p = load_plant("press2")
    return Linearizer(p).linearize(p.line.nominal_speed, per_repeat=True)


# ---------------------------------------------------------------- the RGA
def test_rga_of_the_textbook_distillation_column():
    # Skogestad & Postlethwaite's LV distillation model at steady state: lambda_11 = 35.1
    g11, g12, g21, g22 = 0.878, -0.864, 1.082, -1.096
    lam = 1.0 / (1.0 - g12 * g21 / (g11 * g22))
    L = relative_gain_array(np.array([[g11, g12], [g21, g22]]))
    assert lam == pytest.approx(35.1, abs=0.05)
    np.testing.assert_allclose(L, [[lam, 1 - lam], [1 - lam, lam]], rtol=1e-12)


def test_rga_of_a_complex_2x2_by_the_closed_form():
    G = np.array([[1 + 2j, 0.5 - 1j], [-0.3j, 2 - 0.5j]])
    lam = 1.0 / (1.0 - G[0, 1] * G[1, 0] / (G[0, 0] * G[1, 1]))
    np.testing.assert_allclose(relative_gain_array(G), [[lam, 1 - lam], [1 - lam, lam]],
                               rtol=1e-12)


def test_rga_rows_and_columns_sum_to_one_at_every_frequency_on_press8(lp8):
    u = [f"u_{k}" for k in range(2, 9)]
    e = [f"e_{k}" for k in range(2, 9)]
    w = np.logspace(-3, math.log10(math.pi / lp8.dt), 120)
    H = lp8.frd(w, inputs=u, outputs=e).frdata  # (outputs, inputs, F)
    L = relative_gain_array(np.moveaxis(H, 2, 0))
    np.testing.assert_allclose(L.sum(axis=1), 1.0, atol=1e-8)
    np.testing.assert_allclose(L.sum(axis=2), 1.0, atol=1e-8)
    assert np.max(rga_number(L)) > 1.0  # the press does interact somewhere


def test_decoupled_and_triangular_plants_give_the_identity():
    rng = np.random.default_rng(26)
    D = np.zeros((50, 5, 5), complex)
    idx = np.arange(5)
    D[:, idx, idx] = rng.normal(size=(50, 5)) + 1j * rng.normal(size=(50, 5))
    np.testing.assert_allclose(relative_gain_array(D), np.broadcast_to(np.eye(5), D.shape),
                               atol=1e-12)
    T = D + np.tril(rng.normal(size=(50, 5, 5)), -1)  # one-way coupling only
    np.testing.assert_allclose(relative_gain_array(T), np.broadcast_to(np.eye(5), T.shape),
                               atol=1e-9)
    assert np.all(np.isnan(relative_gain_array(np.zeros((2, 2)))))
    with pytest.raises(InteractionError, match="square"):
        relative_gain_array(np.zeros((2, 3)))


def test_one_compensator_has_an_rga_of_one(lp2):
    r = interaction_at(lp2).rga
    assert r.units == (2,)
    np.testing.assert_allclose(r.diagonal, 1.0, rtol=1e-12)
    assert np.max(r.number) == pytest.approx(0.0, abs=1e-12)


# ------------------------------------------------------ step propagation
@pytest.mark.parametrize("which", ["lp2", "lp8"])
def test_compensator_step_final_values_are_the_kinematic_shift(which, request):
    lp = request.getfixturevalue(which)
    s = step_propagation(lp, "compensator")
    cols = list(s.colours)
    for i, k in enumerate(s.units):
        for m, c in enumerate(cols):
            expected = -1.0 if c == k else 0.0  # e_k = -u; the others keep nothing
            assert s.final[i, m] == pytest.approx(expected, abs=1e-9), (k, c)
            # the simulated trace has arrived there by the end of the horizon
            assert s.traces[i, m, -1] == pytest.approx(expected, abs=2e-3), (k, c)
            assert math.isfinite(s.settle[i, m])


def test_web_path_is_causal_with_a_rigid_shaft_and_stiff_drive(press8):
    rigid = press8.with_effect("shaft_compliance", enabled=False)
    rigid = dataclasses.replace(rigid, motor=dataclasses.replace(rigid.motor, inertia=1e5))
    lp = Linearizer(rigid).linearize(1.0, per_repeat=True)
    s = step_propagation(lp, "compensator")
    cols = list(s.colours)
    for i, k in enumerate(s.units):
        own = np.max(np.abs(s.traces[i, cols.index(k)]))
        up = [np.max(np.abs(s.traces[i, m])) for m, c in enumerate(cols) if c < k]
        down = [np.max(np.abs(s.traces[i, m])) for m, c in enumerate(cols) if c > k]
        assert max(up, default=0.0) < 1e-4 * own, k
        if down:
            assert max(down) > 0.1 * own, k  # the web does carry it downstream


def test_press8_upstream_leak_is_the_mechanical_line(lp8):
    d = interaction_at(lp8).downstream()
    # on the full press the shaft carries a little upstream, far less than the web downstream
    assert 0.0 < d["upstream"]["ratio"] < 0.15
    assert d["by_distance"]["1"]["ratio"] > 2 * d["upstream"]["ratio"]
    # the ratios are the traces' peaks (recomputed here from the traces)
    s = interaction_at(lp8).steps["compensator"]
    peaks = np.abs(s.traces).max(axis=2)
    own = np.array([peaks[i, list(s.colours).index(k)] for i, k in enumerate(s.units)])
    np.testing.assert_allclose(np.array(d["ratio"]), peaks / own[:, None], rtol=1e-12)


def test_disturbance_inputs_are_the_physical_ones(lp8):
    s = interaction_at(lp8)
    assert s.steps["torque"].inputs == tuple(f"tau_blade_{k}" for k in range(1, 9))
    assert s.steps["strain"].inputs == tuple(f"compliance_{k - 1}" for k in range(1, 9))
    # a torque on cylinder k acts at nip k: colours k and k+1 feel it, and most
    tq = s.steps["torque"]
    peaks = np.abs(tq.peak)
    for i, k in enumerate(tq.units):
        near = [m for m, c in enumerate(tq.colours) if c in (k, k + 1)]
        assert peaks[i].argmax() in near, k


def test_analysis_grid_and_reading(press8):
    r = analyse(press8)
    assert [s.speed for s in r.speeds] == [0.3, 1.0, 1.5]
    text = " ".join(r.reading)
    best = max((e for s in r.speeds for e in s.downstream()["by_distance"].values()),
               key=lambda e: e["ratio"])
    assert f"unit {best['unit']} on colour {best['colour']}" in text
    assert f"{100 * best['ratio']:.0f} %" in text
    doc = r.to_dict()
    json.dumps(doc, allow_nan=True)
    assert doc["speeds"][1]["rga"]["rga_number_max"] == pytest.approx(
        float(np.max(r.speeds[1].rga.number)))
    assert r.seconds < 30


def test_speeds_are_checked(press8):
    from regctl.cli.interaction import speeds_of

    assert speeds_of("min,nominal,1.2", press8, InteractionError) == [0.3, 1.0, 1.2]
    with pytest.raises(InteractionError, match="neither a speed"):
        speeds_of("fast", press8, InteractionError)
    with pytest.raises(InteractionError, match="listed twice"):
        speeds_of("nominal,1.0", press8, InteractionError)
    with pytest.raises(InteractionError, match="only once"):
        analyse(press8, [1.0, 1.0])
    with pytest.raises(ValueError, match="2.5"):
        analyse(press8, [2.5])


# --------------------------------------------------------------------- CLI
def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_cli_writes_json_and_png_and_replaces_its_own(tmp_path, capsys):
    out = tmp_path / "ia"
    assert cli.main(["interaction", "press2", "--speeds", "nominal", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "one compensator only" in printed and "wrote" in printed
    doc = json.loads((out / "interaction.json").read_text())
    assert doc["format"] == "regctl.interaction" and doc["plant"] == "press2"
    assert [s["speed"] for s in doc["speeds"]] == [1.0]
    assert "interaction.png" in doc["files"]
    w, h = _png_size(out / "interaction.png")
    assert w > 300 and h > 300
    assert cli.main(["interaction", "press2", "--speeds", "nominal", "--out", str(out)]) == 0
    (out / "interaction.png").write_bytes(b"a user's picture")
    assert cli.main(["interaction", "press2", "--speeds", "nominal", "--out", str(out)]) == 1
    assert "changed since regctl wrote it" in capsys.readouterr().err


def test_cli_bad_speed_is_one_line(tmp_path, capsys):
    code = cli.main(["interaction", "press2", "--speeds", "warp", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "--speeds" in err
