"""``regctl ramp-bound``: the speed ramp's lower bound, as a reproducible benchmark."""

from __future__ import annotations

import argparse
import time

from .checks import writable_output


def _cmd_ramp_bound(args: argparse.Namespace) -> int:
    from ..fileio import check_outputs
    from ..plant import load_plant
    from ..rampbound import ramp_bound
    from ..scenarios import get_scenario, load_scenarios

    writable_output("--out", args.out)
    plant = load_plant(args.plant)
    user = load_scenarios(args.scenario_file) if args.scenario_file else {}
    sc = get_scenario(args.scenario, user)
    sc.check(plant)
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers = {args.workers}: expected an integer >= 1")
    if not args.trust > 0:
        raise ValueError(f"--trust = {args.trust}: expected a command size > 0 mm")
    check_outputs([args.out], [args.plant, args.scenario_file])
    t0 = time.perf_counter()
    b = ramp_bound(plant, sc, blades=args.blades, hold=args.hold, trust=args.trust * 1e-3,
                   split=args.split, rounds=args.rounds, workers=args.workers or 1,
                   cache=not args.no_cache, log=lambda line: print(line, flush=True))
    b.write(args.out)
    um = 1e6
    print(f"\n{plant.name}: {b.conditions}")
    print("colour            " + " ".join(f"{k:6d}" for k in range(2, b.compensators + 2))
          + "    mean")
    for name, v in (("open loop", b.open_loop), ("bound (LP)", b.bound),
                    ("its commands", b.upper), ("replayed", b.replayed)):
        print(f"{name:17s} " + " ".join(f"{x * um:6.1f}" for x in v)
              + f" {sum(v) / len(v) * um:7.1f}")
    print("peaks in µm; the bound is the LP's (a lower bound); 'its commands' are its optimum "
          "on the linearisation, 'replayed' the same commands on the nonlinear press")
    print(f"largest optimal command {b.largest_command * 1e3:.3f} mm; {b.rounds} LP round(s); "
          f"responses {'from the cache' if b.cached else f'{b.responses_time:.0f} s'}; "
          f"runtime {time.perf_counter() - t0:.0f} s")
    print(f"wrote {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "ramp-bound", help="lower bound on a speed ramp's register peaks",
        description="The least mean peak register error any compensator can reach on a speed "
                    "ramp, for controllers that learn of the ramp when the drive announces "
                    "it (doctor blades off or their drag only, no sensor noise), computed on "
                    "the nonlinear simulator's own linearisation along the ramp.  The "
                    "responses are cached; `compare --ramp-bound` scores the designs "
                    "against the result.")
    p.add_argument("plant", nargs="?", default=None, help="plant (default press8)")
    p.add_argument("--scenario", default="speed-ramp",
                   help="ramp scenario (default speed-ramp; speed-ramp-announced: the drive "
                        "announces it 5 s ahead)")
    p.add_argument("--scenario-file", help="TOML file with [scenario.<name>] tables")
    p.add_argument("--blades", choices=("off", "drag"), default="off",
                   help="doctor blades off (default), or running without their wave")
    p.add_argument("--hold", choices=("step", "ramp"), default="ramp",
                   help="commands held over a slot, or ramped from knot to knot (default, as "
                        "the coupled designs)")
    p.add_argument("--split", type=int, default=1, help="command slots per repeat (default 1)")
    p.add_argument("--trust", type=float, default=1.0,
                   help="mm: largest command, where the finite differences hold (default 1; "
                        "the replay on the nonlinear press checks it)")
    p.add_argument("--rounds", type=int, default=20,
                   help="most constraint-generation rounds (default 20; they stop when the "
                        "bound and its commands' peaks agree within 0.1 µm, or when the "
                        "bound has not risen for 5 rounds: the gap is then printed)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes for the responses (default 1)")
    p.add_argument("--no-cache", action="store_true",
                   help="recompute the responses instead of reusing the cached ones")
    p.add_argument("--out", default="ramp_bound.json", help="output JSON (default "
                                                            "ramp_bound.json)")
    p.set_defaults(func=_cmd_ramp_bound)
