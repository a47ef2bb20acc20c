"""``regctl experiment`` and ``regctl identify``: commissioning from the user's
own press (thin: parse, call :mod:`regctl.experiment` / :mod:`regctl.identify`,
write files).

Registered by :mod:`regctl.cli` (``COMMAND_MODULES``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ..errors import OutputExistsError
from .checks import writable_output
from .common import check_output, positive_seconds


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``experiment`` and ``identify`` commands to ``regctl``."""
    e = subparsers.add_parser(
        "experiment", help="design a compensator excitation for identification",
        description="Design a compensator excitation (multisine or PRBS, seeded) within the "
                    "stroke and rate limits, scaled so that the predicted register excursion "
                    "stays within --tolerance, D-optimal for the parameters to identify. "
                    "Writes PLAN.csv (t, u_2..u_N in s and m, for a PLC to play back) and "
                    "PLAN.json (what it identifies, predicted excursion, limits).")
    e.add_argument("plant_pos", metavar="PLANT", nargs="?", default=None,
                   help="plant TOML file or embedded press name (default: press8)")
    e.add_argument("--out", required=True, help="CSV file to write (PLAN.csv)")
    e.add_argument("--duration", type=float, default=300.0, help="plan length [s] (300)")
    e.add_argument("--tolerance", type=float, default=50.0,
                   help="register excursion allowed [um] (display unit; default 50)")
    e.add_argument("--seed", type=int, default=0, help="seed of the phases / sequence")
    e.add_argument("--signal", choices=("multisine", "prbs"), default="multisine")
    e.add_argument("--parameters", default=None,
                   help="comma-separated parameters to design for (default: identify's "
                        "default set)")
    e.add_argument("--speed", type=float, default=None,
                   help="operating speed [m/s] (default: the plant's nominal speed)")
    e.add_argument("--max-frequency", type=float, default=None,
                   help="highest excitation frequency [Hz] (default: up to 2 Hz)")
    e.set_defaults(func=_cmd_experiment)

    i = subparsers.add_parser(
        "identify", help="estimate plant parameters from measured records",
        description="Fit plant parameters to records in the 'regctl simulate' schema with "
                    "the simulator's own model, with 95 % intervals, an identifiability "
                    "analysis and a held-out validation.  Writes OUT/plant_identified.toml, "
                    "OUT/identification.json and OUT/index.html.")
    i.add_argument("data", metavar="DATA.csv", nargs="+", help="measured record(s)")
    i.add_argument("--plant", default=None,
                   help="prior plant TOML file or embedded press name (default: press8)")
    i.add_argument("--parameters", default=None,
                   help="comma-separated parameter names (default: "
                        "web_EA,compensator_bandwidth,tension_bandwidth)")
    i.add_argument("--out", required=True, help="output folder (must not exist, or be empty)")
    i.add_argument("--no-report", action="store_true", help="skip index.html")
    i.set_defaults(func=_cmd_identify)


def _cmd_experiment(args: argparse.Namespace) -> int:
    from ..experiment import design_experiment
    from ..identparams import parse_parameters
    from ..plant import load_plant

    positive_seconds("--duration", args.duration)
    if not (args.tolerance > 0 and math.isfinite(args.tolerance)):
        raise ValueError(f"--tolerance {args.tolerance}: expected a register tolerance > 0 um")
    if args.seed < 0:
        raise ValueError(f"--seed {args.seed}: expected an integer >= 0")
    names = parse_parameters(args.parameters)
    out = Path(args.out)
    check_output(out, [args.plant_pos])
    writable_output("--out", out)
    for f in (out, out.with_suffix(".json")):
        if f.exists():
            raise OutputExistsError(f"--out {f}: exists; refusing to overwrite it")
    plant = load_plant(args.plant_pos)
    plan = design_experiment(plant, duration=args.duration, tolerance=args.tolerance * 1e-6,
                             seed=args.seed, signal=args.signal, parameters=names,
                             speed=args.speed, max_frequency=args.max_frequency)
    plan.write(out)
    info = plan.info
    print(f"{args.signal} plan of {args.duration:g} s for {plant.name} at "
          f"{info['operating_speed_m_s']:g} m/s, designed for {', '.join(names)}")
    print(f"chosen: {info['design']['chosen']} (limited by {info['limited_by']})")
    for k, v in info["predicted_register_excursion_m"].items():
        print(f"predicted register excursion {k}: {1e6 * v:.1f} um (tolerance "
              f"{args.tolerance:g} um)")
    for k, v in info["limits"].items():
        print(f"{k}: peak command {1e3 * v['command_peak_m']:.3f} mm of "
              f"{1e3 * v['stroke_m']:.3g} mm, servo rate <= {1e3 * v['servo_rate_bound_m_s']:.3f}"
              f" mm/s of {1e3 * v['rate_m_s']:.3g} mm/s")
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from ..diagnose import read_measured
    from ..identify import file_digest, identify, write_outputs
    from ..identparams import parse_parameters
    from ..plant import load_plant

    names = parse_parameters(args.parameters)  # cheap checks first
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutputExistsError(f"--out {out}: exists and is not an empty folder; refusing "
                                "to overwrite it")
    writable_output("--out", out, folder=True)
    plant = load_plant(args.plant)
    records = []
    for d in args.data:
        data = read_measured(d, plant)
        for note in data.notes:
            print(f"note: {note}")
        records.append(data)
    res = identify(records, plant, names, log=lambda m: print(m, file=sys.stderr, flush=True))
    write_outputs(res, out, digests={d: file_digest(d) for d in args.data},
                  report=not args.no_report)
    for e in res.estimates:
        flag = "" if e.identified else "  NOT IDENTIFIED"
        print(f"{e.name:24s} {e.value:12.6g} {e.unit:10s} 95 % [{e.low:.4g}, {e.high:.4g}]"
              f"{flag}")
    for u in res.identifiability["unidentified"]:
        print(f"cannot separate: {u['combination']}; separated by: "
              + "; ".join(u["separated_by"]))
    print(f"{res.model_evaluations} model evaluations in {res.wall_time_s:.1f} s")
    print(f"wrote {out / 'plant_identified.toml'}, {out / 'identification.json'}"
          + ("" if args.no_report else f" and {out / 'index.html'}"))
    return 0

