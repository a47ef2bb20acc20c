"""How close to the noise can a web-slip diagnosis get?  The truth's own plant as model.

For the slow run's web-slip records (tests/test_diagnose_slow.py: press2,
480 s, seeds 100..149), the plant that made the data -- the user's plant with
slip at the true unit and the *true* nip force -- is driven like the
diagnosis drives its model (:class:`regctl.diagnose.channels.ModelDriver`),
once with the measured inputs and once with the noise-free infeed tension
T_0 of the truth in place of the low-passed measured one.  Printed per record
and summarised: the worst channel's validation residual RMS over the injected
noise (the slow run's "after / noise", worst channel chosen by the residual
of the slip-free model as there).

The truth's own plant is what a perfect nip-force fit would add, so the first
figure is what a better fit can give (a fit does a little better only by
absorbing the input error: the diagnosis' fitted nip force made 24/50 when
this printed 20/50), and the second what a perfect T_0 estimate can give (the
acceptance criterion is <= 1.2 on >= 47 of 50).

The answer is written in docs/diagnose.md (the web-slip records driven by the
measured and by the noise-free T_0).

Usage: python studies/slip_ceiling.py [--seeds 100 150]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, before numpy loads

import numpy as np  # noqa: E402

from regctl.diagnose.channels import ModelDriver, build_channels  # noqa: E402
from regctl.diagnose.data import measured_from_columns  # noqa: E402
from regctl.diagnose.workflow import DiagnosisConfig, _gap, _indices  # noqa: E402
from regctl.synthetic import Operation, make_hidden_effect_data, simulate_operation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_diagnose import user_plant  # noqa: E402


def ratios(seed: int) -> dict[str, float | str | int]:
    """After / noise of the truth's plant on record ``seed``, measured and noise-free T_0."""
    user = user_plant("web_slip", seed)
    syn = make_hidden_effect_data(user, "web_slip", seed=seed, signal_rms=False)
    data = measured_from_columns(syn.columns, user)
    ch = build_channels(data, user)
    driver = ModelDriver(data, user, ch)
    cfg = DiagnosisConfig()
    T = data.duration
    t_burn = min(cfg.burn_in, 0.2 * T)  # the split of regctl.diagnose.workflow.diagnose
    t_split = t_burn + cfg.est_fraction * (T - t_burn)

    def residual(plant) -> list[np.ndarray]:
        run = driver.run(plant)
        return [m - v for m, v in zip(ch.measured, run.values, strict=True)]

    before = residual(user)
    fit_idx = _indices(ch, before, t_burn, t_split)
    val_idx = _indices(ch, before, t_split, T + 1.0)
    noise = syn.truth["noise_rms"]
    gb = _gap(ch, before, fit_idx, val_idx)["residual_rms"]
    worst = max(gb, key=lambda c: gb[c] / noise[c])
    measured = _gap(ch, residual(syn.truth_plant), fit_idx, val_idx)["residual_rms"]
    truth = simulate_operation(syn.truth_plant, Operation(), seed)
    driver.inputs["T0_ref"] = np.interp(data.t, truth.t, truth.signals["T_0"])
    clean = _gap(ch, residual(syn.truth_plant), fit_idx, val_idx)["residual_rms"]
    return {"seed": seed, "unit": syn.truth["unit"], "channel": worst,
            "measured_T0": measured[worst] / noise[worst],
            "noise_free_T0": clean[worst] / noise[worst]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs=2, default=(100, 150), metavar=("FROM", "TO"))
    args = ap.parse_args(argv)
    rows = []
    for seed in range(*args.seeds):
        r = ratios(seed)
        rows.append(r)
        print(f"seed {seed} (slip at nip {r['unit']}, {r['channel']}): after / noise "
              f"{r['measured_T0']:.2f} with the measured T_0, "
              f"{r['noise_free_T0']:.2f} with the noise-free one", flush=True)
    for key in ("measured_T0", "noise_free_T0"):
        q = sorted(float(r[key]) for r in rows)
        print(f"{key}: <= 1.2 x noise in {sum(x <= 1.2 for x in q)}/{len(q)}, "
              f"median {q[len(q) // 2]:.2f}, largest {q[-1]:.2f}")


if __name__ == "__main__":
    main()
