"""Slow statistical run of the discrepancy workflow (outside CI: ``pytest -m slow``).

50 hidden-effect datasets per effect and 50 no-effect datasets (seeds
100..149, the same design as tests/test_diagnose.py: press2, 480 s, random
physical parameters, unit and phase, coloured noise), each diagnosed with a
model where the effect is off.  Passes when every effect is named with the
right unit in >= 47 of 50 and ``none`` is answered in >= 47 of 50.  The
confusion matrix (rows: truth, columns: answer) and the per-dataset results
are written to ``reports/diagnose_confusion.md`` and ``.json`` (or to
``$REGCTL_CONFUSION_DIR``).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import pytest
from test_diagnose import (  # tests/ is on sys.path (conftest.py)
    EFFECTS,
    _prediction_noise,
    _worst_channel,
    operation,
    user_plant,
)

from regctl.diagnose import DiagnosisConfig, diagnose
from regctl.diagnose.data import measured_from_columns
from regctl.synthetic import make_hidden_effect_data

#: ``REGCTL_CONFUSION_SEEDS=100-119`` runs a shorter matrix (the pass mark
#: scales: 47 of 50 is 94 %)
_lo, _, _hi = os.environ.get("REGCTL_CONFUSION_SEEDS", "100-149").partition("-")
SEEDS = range(int(_lo), int(_hi) + 1)
TRUTHS = (*EFFECTS, "none")


def _run_all() -> list[dict]:
    rows = []
    for effect in TRUTHS:
        for seed in SEEDS:
            user = user_plant(effect, seed)
            t0 = time.perf_counter()
            syn = make_hidden_effect_data(user, effect, seed=seed, operation=operation(effect))
            data = measured_from_columns(syn.columns, user)
            res = diagnose(data, user, config=DiagnosisConfig(diagnostics=False))
            t = syn.truth
            step = res.added[0] if res.added else None
            ratio = pred = None
            if step is not None and step.gap_after is not None:
                ch = _worst_channel(syn, step)
                ratio = step.gap_after["residual_rms"][ch] / t["noise_rms"][ch]
                marks = [c for c, v in step.gap_before["prediction_rms"].items()
                         if v is not None]
                if marks:  # the register channel with the largest prediction gap
                    floor = {c: _prediction_noise(syn, res, c) for c in marks}
                    pc = max(marks, key=lambda c: step.gap_before["prediction_rms"][c]
                             / floor[c])
                    pred = step.gap_after["prediction_rms"][pc] / floor[pc]
            rows.append({
                "truth": effect, "truth_unit": t["unit"], "seed": seed,
                "snr": t.get("snr"), "answer": res.effect, "unit": res.unit,
                "tied": res.tied,
                "correct": (res.effect == "none") if effect == "none" else
                (res.effect == effect and res.unit == t["unit"]),
                "amplitude": None if step is None else step.estimate.amplitude,
                "truth_amplitude": t["amplitude"],
                "frequency": None if step is None else step.estimate.frequency,
                "truth_frequency": t["frequency"],
                "after_over_noise": ratio,
                "prediction_after_over_noise": pred,
                "seconds": time.perf_counter() - t0,
            })
    return rows


def _write(rows: list[dict]) -> Path:
    folder = Path(os.environ.get("REGCTL_CONFUSION_DIR",
                                 Path(__file__).resolve().parents[1] / "reports"))
    folder.mkdir(parents=True, exist_ok=True)
    answers = [*EFFECTS, "none", "ambiguous"]
    lines = ["# Confusion matrix of regctl diagnose (slow run)", "",
             f"press2, 480 s records, seeds {SEEDS.start}..{SEEDS.stop - 1} per row; "
             "cell = datasets answered so (the diagonal also requires the right unit: "
             "'right unit' column).", "",
             "| truth \\ answer | " + " | ".join(answers) + " | right unit | of |",
             "|" + "---|" * (len(answers) + 3)]
    for truth in TRUTHS:
        rs = [r for r in rows if r["truth"] == truth]
        counts = [sum(r["answer"] == a for r in rs) for a in answers]
        lines.append(f"| {truth} | " + " | ".join(str(c) for c in counts)
                     + f" | {sum(r['correct'] for r in rs)} | {len(rs)} |")
    wrong = [r for r in rows if not r["correct"]]
    lines += ["", f"{len(wrong)} datasets not answered correctly:", ""]
    lines += [f"- {r['truth']}@{r['truth_unit']} seed {r['seed']} (snr {r['snr']:.2f}): "
              f"{r['answer']}@{r['unit']} {r['tied']}" for r in wrong]
    lines += ["", "Gap after adding the named effect (datasets named right): worst channel's "
              "validation (simulation) residual RMS over the injected noise; the register "
              "channel's prediction residual (re-anchored every 10 marks) over the same "
              "construction applied to its injected noise; and the amplitude error.", "",
              "| truth | named right | after <= 1.2 x noise | median after / noise | max | "
              "prediction residual after <= 1.2 x its floor | amplitude within 15 % |",
              "|---|---|---|---|---|---|---|"]
    for truth in EFFECTS:
        rs = [r for r in rows if r["truth"] == truth and r["correct"]
              and r["after_over_noise"] is not None]
        if not rs:
            continue
        q = sorted(r["after_over_noise"] for r in rs)
        amp = [abs(r["amplitude"] - r["truth_amplitude"]) / abs(r["truth_amplitude"]) <= 0.15
               for r in rs if r["truth_amplitude"] is not None and r["amplitude"] is not None]
        pq = [r["prediction_after_over_noise"] for r in rs
              if r.get("prediction_after_over_noise") is not None]
        lines.append(f"| {truth} | {len(rs)} | {sum(x <= 1.2 for x in q)} | "
                     f"{q[len(q) // 2]:.2f} | {q[-1]:.2f} | "
                     f"{sum(x <= 1.2 for x in pq)}/{len(pq)} | "
                     + (f"{sum(amp)}/{len(amp)}" if amp else "-") + " |")
    total = sum(r["seconds"] for r in rows)
    lines += ["", f"{len(rows)} datasets in {total:.0f} s ({total / len(rows):.1f} s each)."]
    path = folder / "diagnose_confusion.md"
    path.write_text("\n".join(lines) + "\n")
    (folder / "diagnose_confusion.json").write_text(json.dumps(rows, indent=1) + "\n")
    return path


@pytest.mark.slow
def test_wrong_crank_gearing_fitted_within_1_percent_in_19_of_20():
    # the plant file's crank drive ratio off by up to 1.5 %: the crank
    # frequency is then fitted (it is the kinematic one otherwise)
    from test_diagnose import plant_a

    ok, errs = 0, []
    for seed in range(200, 220):
        user = plant_a()
        syn = make_hidden_effect_data(user, "doctor_blade", seed=seed,
                                      crank_ratio_error=0.015, signal_rms=False)
        res = diagnose(measured_from_columns(syn.columns, user), user,
                       config=DiagnosisConfig(diagnostics=False))
        f_true = syn.truth["frequency"]
        if res.effect == "doctor_blade" and res.unit == syn.truth["unit"]:
            err = abs(res.parameters["crank_frequency"].value - f_true) / f_true
            errs.append(round(100 * err, 3))
            ok += err < 0.01
    assert ok >= 19, errs


@pytest.mark.slow
def test_47_of_50_per_effect_and_a_confusion_matrix():
    rows = _run_all()
    path = _write(rows)
    bad = {}
    for truth in TRUTHS:
        ok = sum(r["correct"] for r in rows if r["truth"] == truth)
        if ok < math.ceil(0.94 * len(SEEDS)):
            bad[truth] = ok
    assert not bad, f"below 94 % of {len(SEEDS)}: {bad}; see {path}"
