"""Benchmark: linearise the default 8-unit press at 20 speeds (issue 3).

Target: < 5 s on one core with discrete delay augmentation.  Prints wall
times (one BLAS thread) for

* per-repeat sampling (the registration controller's natural rate),
* a fixed 0.1 s sample period (fractional delays, up to ~2800 states at 0.3 m/s),
* continuous time with order-6 Padé delays,

plus the cost of the python-control ``StateSpace`` objects and of the JSON
file.  Run: ``python benchmarks/bench_linearize.py``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, before numpy is imported

import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import control  # noqa: E402, F401  (imported before timing: its import is ~0.5 s)
import numpy as np  # noqa: E402

from regctl.linearization_set import linearize_speeds, load_linearization  # noqa: E402
from regctl.plant import load_plant  # noqa: E402

TARGET_S = 5.0
SPEEDS = np.linspace(0.3, 1.5, 20)


def _timed(label: str, fn):
    t0 = time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t0
    print(f"  {label:<44s} {wall:7.3f} s")
    return out, wall


def main() -> int:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    plant = load_plant("press8")
    print(f"plant {plant.name}: {plant.n_units} units, speeds {SPEEDS[0]:g}..{SPEEDS[-1]:g} m/s "
          f"({len(SPEEDS)}), doctor blades averaged over 8 crank angles, one core")
    rep, t_rep = _timed("20 speeds, discrete, one sample per repeat",
                        lambda: linearize_speeds(plant, SPEEDS, per_repeat=True))
    fix, t_fix = _timed("20 speeds, discrete, ts = 0.1 s",
                        lambda: linearize_speeds(plant, SPEEDS, ts=0.1))
    pad, t_pad = _timed("20 speeds, continuous, Pade order 6",
                        lambda: linearize_speeds(plant, SPEEDS, pade=6))
    _timed("python-control StateSpace, per repeat (x20)",
           lambda: [p.ss for p in rep.discrete])
    _timed("python-control MIMO u -> e, per repeat (x20)",
           lambda: [p.mimo() for p in rep.discrete])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "press8.json"
        _timed("write JSON (per repeat)", lambda: rep.to_json(path))
        size = path.stat().st_size
        _timed("load JSON (per repeat)", lambda: load_linearization(path))
    print(f"  states: per repeat {rep.discrete[0].n_states} at every speed; ts = 0.1 s "
          f"{fix.discrete[-1].n_states}..{fix.discrete[0].n_states}; Pade 6 "
          f"{pad.pade[0].n_states}; JSON {size / 1e6:.2f} MB")
    d = rep.discrete[0].delay(2)
    print(f"  delays of colour 2: tau1 = {d.tau1_samples:g}, tau2 = {d.tau2_samples:g} samples "
          "per repeat at every speed")
    ok = t_rep < TARGET_S and t_fix < TARGET_S
    print(f"per speed {1e3 * t_rep / len(SPEEDS):.0f} ms (per repeat); target < {TARGET_S:g} s "
          f"for 20 speeds: {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
