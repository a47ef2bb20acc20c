"""Measure press8_cooled against press8 (issue 26): register error RMS per
colour and print-span tension variation, open loop (registered start) and
with the default PID design, at the nominal speed, over seeds 0-2, with the
t-based 95 % confidence interval of regctl.confidence.

Run: PYTHONPATH=. python studies/cooling_measure.py GAINS_press8.json GAINS_press8_cooled.json
(gains from ``regctl design designs/pid.toml --plant <press>``).
"""

from __future__ import annotations

import sys

import numpy as np

from regctl.closedloop import at_speed, load_controller, warmup_time
from regctl.confidence import format_estimate, t_interval
from regctl.plant import load_plant
from regctl.scenarios import get_scenario
from regctl.simulate import Simulator

SEEDS = (0, 1, 2)


def main(gains: dict[str, str]) -> None:
    for scen in ("steady", "tension-noise"):
        for name in ("press8", "press8_cooled"):
            plant = load_plant(name)
            sim = Simulator(plant)
            sc = at_speed(get_scenario(scen), plant, plant.line.nominal_speed)
            for mode in ("open", "pid"):
                rms, tens, tens_d = {k: [] for k in range(2, 9)}, [], []
                for seed in SEEDS:
                    ctrl = None if mode == "open" else load_controller(gains[name], plant)
                    wu = 0.0 if ctrl is None else warmup_time(plant, sc, None)
                    res = sim.run(sc, seed=seed, controller=ctrl, warmup=wu)
                    for k in range(2, 9):
                        e = res.signals[f"etrue_{k}"]
                        rms[k].append(float(np.sqrt(np.mean(e ** 2))))
                    # print spans 1..7: std of the load-cell tension T_j (and,
                    # cooled, of the sub-span behind the roller), mean over spans
                    tens.append(float(np.mean([np.std(res.signals[f"T_{j}"])
                                               for j in range(1, 8)])))
                    if plant.cooling is not None:
                        tens_d.append(float(np.mean([np.std(res.signals[f"Td_{j}"])
                                                     for j in range(1, 8)])))
                line = [f"{scen:14s} {name:14s} {mode:4s}"]
                line += [format_estimate(t_interval(rms[k]), 1e6, "", 2) for k in range(2, 9)]
                out = "  ".join(line) + "  | T std " + format_estimate(t_interval(tens), 1, "N", 3)
                if tens_d:
                    out += "  Td std " + format_estimate(t_interval(tens_d), 1, "N", 3)
                print(out, flush=True)


if __name__ == "__main__":
    main({"press8": sys.argv[1], "press8_cooled": sys.argv[2]})
