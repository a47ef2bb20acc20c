"""``regctl linearize``: linear plants on a speed grid, written as one JSON file.

Thin: parses, validates cheap things first, calls
:func:`regctl.linearization_set.linearize_speeds`, writes the file atomically and
prints a table.  Bad input raises :class:`~regctl.errors.RegctlError` /
``ValueError``; ``regctl.cli.main`` prints it as one line.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..linearize import LinearizeError
from .checks import parse_speeds, writable_output


def _span(values) -> str:
    """``"4.712"`` or ``"4.712-5.000"`` (fixed width) for a colour range."""
    vals = list(values)
    lo, hi = min(vals), max(vals)
    text = f"{lo:.3f}" if abs(hi - lo) <= 1e-9 * max(1.0, abs(hi)) else f"{lo:.3f}-{hi:.3f}"
    return f"{text:<15s}"


def _cmd_linearize(args: argparse.Namespace) -> int:
    from ..linearization_set import linearize_speeds
    from ..plant import load_plant

    speeds = parse_speeds(args.speeds, error=LinearizeError)
    if args.ts is not None and not (math.isfinite(args.ts) and args.ts > 0):
        raise LinearizeError(f"--ts = {args.ts:g}: expected a positive sample period in "
                             "seconds (e.g. --ts 0.1), or --per-repeat")
    if args.pade is not None and args.pade < 1:
        raise LinearizeError(f"--pade = {args.pade}: expected a Padé order >= 1 (e.g. 6)")
    if args.crank_phases < 1:
        raise LinearizeError(f"--crank-phases = {args.crank_phases}: expected an integer >= 1")
    out = Path(args.out)
    if out.is_dir():
        raise LinearizeError(f"--out {out}: is a directory; expected a .json file name")
    writable_output("--out", out)
    if out.suffix.lower() != ".json":
        raise LinearizeError(f"--out {out}: expected a .json file name")
    if args.plant and Path(args.plant).is_file() and Path(args.plant).resolve() == out.resolve():
        raise LinearizeError(f"--out {out}: would overwrite the plant file; choose another name")
    from ..fileio import check_outputs

    check_outputs([out], [args.plant])  # an existing file only if regctl wrote it
    per_repeat = args.per_repeat or (args.ts is None and args.pade is None)
    plant = load_plant(args.plant)
    for v in speeds:  # before any trim: a typo must not cost a model build
        plant.check_speed(v, "--speeds value")
    result = linearize_speeds(plant, speeds, ts=args.ts, per_repeat=per_repeat,
                              pade=args.pade, crank_phases=args.crank_phases)
    result.to_json(out)
    print(f"plant {plant.name}: {len(speeds)} speed(s), crank-angle average over "
          f"{result.options['crank_phases']} phase(s); delays over colours "
          f"2..{plant.n_units}")
    head = "  speed [m/s]  tau1 [s]         tau2 [s]        "
    if result.discrete:
        head += " tau1 [samples]   tau2 [samples]  "
    print(head + " states")
    for i, v in enumerate(result.speeds):
        plants = [p[i] for p in (result.discrete, result.pade) if p]
        ds = plants[0].delays
        row = f"  {v:11.3f}  {_span(d.tau1 for d in ds)}  {_span(d.tau2 for d in ds)}"
        if result.discrete:
            row += (f"  {_span(d.tau1_samples for d in ds)}"
                    f"  {_span(d.tau2_samples for d in ds)}")
        print(row + "  " + "/".join(str(p.n_states) for p in plants))
    kinds = []
    if result.discrete:
        dt = result.discrete[0].dt
        kinds.append("discrete, one sample per repeat" if per_repeat
                     else f"discrete, ts = {dt:g} s")
    if result.pade:
        kinds.append(f"continuous, Padé order {args.pade}")
    if plant.electronic:
        print("  note: electronic line shaft: the master's angle jitter and the encoders' "
              "quantisation are noise the simulator draws; the linear plants hold them at "
              "zero (no input for them)")
    print(f"wrote {out} ({'; '.join(kinds)})")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``linearize`` subcommand."""
    p = subparsers.add_parser(
        "linearize", help="linearise the press at line speeds into delay-augmented plants",
        description="Trim the press at each line speed, linearise it by automatic "
                    "differentiation of the simulator's model, and write the delay-augmented "
                    "plants (matrices, sample time, signal names, delays in seconds and "
                    "samples, operating point) to one JSON file.  Without --ts, --per-repeat "
                    "or --pade the plants are sampled once per print repeat.")
    p.add_argument("plant", nargs="?", default=None,
                   help="plant TOML file or embedded press name (default: press8)")
    p.add_argument("--speeds", required=True,
                   help="comma-separated line speeds [m/s], e.g. 0.5,1.0,1.5")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--ts", type=float, help="discrete plants at this sample period [s]")
    g.add_argument("--per-repeat", action="store_true",
                   help="discrete plants sampled once per print repeat (delays a fixed "
                        "number of samples at every speed)")
    p.add_argument("--pade", type=int, metavar="N",
                   help="also (or only) continuous plants with Padé delays of order N")
    p.add_argument("--crank-phases", type=int, default=8, metavar="M",
                   help="crank angles the doctor-blade linearisation is averaged over "
                        "(default 8; 1 freezes the crank at t = 0)")
    p.add_argument("--out", required=True, help="JSON file to write (replaced atomically)")
    p.set_defaults(func=_cmd_linearize)
