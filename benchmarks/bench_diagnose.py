"""Cost of diagnosing 10 minutes of 8-unit data (issue 6: target < 2 minutes).

The measured record is hidden-effect data made by :mod:`regctl.synthetic`: the
default 8-unit press with a doctor blade at unit 7 (the paper's print cylinder
7) whose blade load varies along its traverse, 600 s at nominal speed,
coloured load-cell and register-mark noise.  The model is the same press with
every switchable effect off where it could be hidden (doctor blades, web
slip, compensator span change, differential strain; eccentricity is off in
press8), so the whole candidate library is scored: 8 doctor blades, 8
eccentric cylinders, 8 slipping nips (3 simulations each), 7 + 7 + 1 switches.

Prints the wall time of ``regctl.diagnose.diagnose`` (simulations, signatures,
bootstrap, report diagnostics) and of writing the outputs, on one core.  The
simulator's compiled models are cached per structure (~2 s each the first
time, one per candidate): the first run on a machine pays the compilation
once, which is shown separately.

Usage: python benchmarks/bench_diagnose.py [--duration S] [--seed N] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, before numpy loads

from regctl.diagnose import DiagnosisConfig, diagnose, write_outputs  # noqa: E402
from regctl.diagnose.data import measured_from_columns  # noqa: E402
from regctl.plant import load_plant  # noqa: E402
from regctl.synthetic import HiddenEffect, Operation, make_hidden_effect_data  # noqa: E402


def one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def user_plant():
    """press8 with every effect that can be hidden switched off."""
    p = load_plant("press8")
    return (p.with_effect("doctor_blade", enabled=False)
            .with_effect("web_slip", enabled=False)
            .with_effect("compensator_span_change", enabled=False)
            .with_effect("differential_strain", enabled=False))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", help="also write the outputs here (default: a temporary folder)")
    args = ap.parse_args()
    one_core()
    user = user_plant()
    hidden = HiddenEffect("doctor_blade", 7, {"load_gradient": 9.0},
                          {"crank_phase": 2.1})
    t0 = time.perf_counter()
    syn = make_hidden_effect_data(user, "doctor_blade", seed=args.seed, hidden=hidden,
                                  operation=Operation(duration=args.duration),
                                  signal_rms=False)
    t_syn = time.perf_counter() - t0
    data = measured_from_columns(syn.columns, user, source="<bench 8-unit record>")
    t1 = time.perf_counter()
    res = diagnose(data, user, config=DiagnosisConfig())
    t_diag = time.perf_counter() - t1
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="regctl_bench_")) / "d"
    t2 = time.perf_counter()
    write_outputs(res, out)
    t_out = time.perf_counter() - t2
    tm = res.timing
    print(f"regctl diagnose, press8 (8 units), {args.duration:g} s record, "
          f"{len(res.candidates)} candidates, bootstrap B = {res.config.bootstrap}")
    print(f"  answer: {res.effect} at unit {res.unit} (hidden: doctor_blade at unit 7)")
    print(f"  diagnose                  {t_diag:7.1f} s   (target < 120 s)")
    print(f"    simulations             {tm['simulation_wall']:7.1f} s   "
          f"({tm['simulations']:.0f} runs, {tm['signatures']:.1f} s for the signatures)")
    print(f"    bootstrap calibration   {tm['bootstrap']:7.2f} s")
    print(f"    report diagnostics      {tm['diagnostics']:7.1f} s")
    compile_s = max(0.0, tm["signatures"] - tm["simulation_wall"])
    print(f"    other (fits, compile)   {t_diag - tm['simulation_wall'] - tm['bootstrap']:7.1f} s"
          f"   (of which first-use compilation of new structures up to ~{compile_s:.0f} s)")
    print(f"  write outputs + report    {t_out:7.1f} s   -> {out}")
    print(f"  (making the hidden-effect record: {t_syn:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
