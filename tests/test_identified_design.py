"""Issue 25: gains designed on the identified plant, run on the truth.

The hidden truth is :func:`test_commission.hidden_truth` (press2, the default
identified parameters moved by up to +-30 %, the D-optimal plan played on
the nonlinear truth with coloured infeed fluctuation and load-cell noise).
The identification starts from the unmoved press2 and its result is read back
from ``plant_identified.toml``.  ``designs/pid_variance.toml`` is designed at
the nominal speed on the identified plant, on the truth and (the control) on
the prior; all three run on the truth with :func:`regctl.closedloop.compare`
(``steady`` and ``tension-noise`` at the nominal speed, seeds 0-2, the
registered open loop as the baseline).  The criterion: the mean RMS register
error of the identified plant's gains within 10 % of the truth's, the whole
95 % paired interval over seeds.

Draw 1 is the CI case: there designing on the prior costs about 10 % (so the
criterion is not met by any gains at all), the identified plant's gains are
within 1 %.  Draws 0-2 are behind ``-m slow``.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_commission import hidden_truth  # tests/ is on sys.path (conftest.py)

import regctl.design.strategies  # noqa: F401  (registers the designers)
from regctl.closedloop import colour_mean, compare
from regctl.confidence import Estimate, t_interval
from regctl.design.engine import design
from regctl.design.spec import load_design
from regctl.identify import identify, write_outputs
from regctl.identparams import DEFAULT_PARAMETERS, PARAMETERS
from regctl.plant import load_plant

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = ("steady", "tension-noise")
SEEDS = (0, 1, 2)
CRITERION = 0.10  # |RMS_identified / RMS_truth - 1|, the 10 %


def _rms(rows: list[dict], strategy: str, seed: int) -> float:
    """Mean RMS register error [m] over the scenarios and colours at one seed."""
    return float(np.mean([colour_mean(rows, strategy, sc, "rms_error", seed)
                          for sc in SCENARIOS]))


def identified_against_truth(tmp: Path, draw: int) -> dict:
    """Identify press2's hidden truth ``draw`` (60 s record), design on the
    identified plant, the truth and the prior, and run all on the truth.

    Returns the per-seed ratios RMS_x / RMS_truth - 1 (``x`` identified or
    prior) with their paired 95 % intervals, the reductions against the open
    loop and the plants."""
    prior, truth, data, _, _ = hidden_truth(tmp, draw, DEFAULT_PARAMETERS, duration=60.0)
    result = identify([data], prior, DEFAULT_PARAMETERS)
    ident = load_plant(write_outputs(result, tmp / f"id{draw}") / "plant_identified.toml")
    v = truth.line.nominal_speed
    spec = replace(load_design(REPO / "designs" / "pid_variance.toml"), speeds=(v,))
    docs = {"identified": design(spec, ident), "truth": design(spec, truth),
            "prior": design(spec, prior)}
    rows = compare(truth, docs, scenarios=SCENARIOS, speeds=(v,), seed=SEEDS, harris=False)
    rms = {s: [_rms(rows, s, sd) for sd in SEEDS] for s in ("open-loop", *docs)}
    ratio = {s: t_interval([a / b - 1.0 for a, b in zip(rms[s], rms["truth"], strict=True)])
             for s in ("identified", "prior")}
    reduction = {s: t_interval([1.0 - a / b
                                for a, b in zip(rms[s], rms["open-loop"], strict=True)])
                 for s in docs}
    return {"prior": prior, "truth": truth, "identified": ident, "docs": docs, "rms": rms,
            "ratio": ratio, "reduction": reduction, "estimates": result.estimates}


def _within(est: Estimate, bound: float) -> bool:
    """The whole interval inside +-bound."""
    return max(abs(est.low), abs(est.high)) <= bound


def _summary(draw: int, out: dict) -> str:
    r, red = out["ratio"], out["reduction"]
    ests = ", ".join(f"{e.name} {e.value / PARAMETERS[e.name].get(out['truth']) - 1:+.2%}"
                     for e in out["estimates"])
    return (f"draw {draw}: RMS truth-designed {np.mean(out['rms']['truth']) * 1e6:.2f} um, "
            f"open loop {np.mean(out['rms']['open-loop']) * 1e6:.2f} um; "
            f"identified/truth - 1 = {r['identified'].mean:+.4f} +- "
            f"{r['identified'].half_width:.4f}, prior/truth - 1 = {r['prior'].mean:+.4f} +- "
            f"{r['prior'].half_width:.4f}; reduction vs open loop: truth "
            f"{red['truth'].mean:.3f}, identified {red['identified'].mean:.3f}, prior "
            f"{red['prior'].mean:.3f}; estimate errors: {ests}")


def test_identified_gains_within_ten_percent(tmp_path):
    out = identified_against_truth(tmp_path, 1)
    msg = _summary(1, out)
    for d in out["docs"].values():
        assert d["spec_met"], d.get("unmet")
    # the loop does something on the truth: not a 10 % of nothing
    assert out["reduction"]["truth"].low > 0.3, msg
    # the truth is far enough from the prior that designing on the prior costs
    # more than the criterion's half: the identification has work to do
    assert out["ratio"]["prior"].low > 0.05, msg
    # the criterion, on the whole paired interval over the seeds
    assert _within(out["ratio"]["identified"], CRITERION), msg
    # and the identified gains beat the prior's on every seed
    assert all(a < b for a, b in zip(out["rms"]["identified"], out["rms"]["prior"],
                                     strict=True)), msg


@pytest.mark.slow
def test_identified_gains_three_draws(tmp_path):
    """Draws 0-2 (``REGCTL_IDENT_DESIGN_REPORT``: where to write the figures)."""
    lines, ok = [], []
    for draw in (0, 1, 2):
        out = identified_against_truth(tmp_path, draw)
        lines.append(_summary(draw, out))
        ok.append(_within(out["ratio"]["identified"], CRITERION))
    report = os.environ.get("REGCTL_IDENT_DESIGN_REPORT")
    if report:
        Path(report).write_text("\n".join(lines) + "\n")
    assert all(ok), "\n".join(lines)
