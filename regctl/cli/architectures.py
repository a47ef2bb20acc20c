"""``regctl architectures``: drive architectures compared in one command (issue 26).

Thin: parses and checks the input, calls
:func:`regctl.architectures.run_architectures`, writes DIR/architectures.json,
.csv, .png and index.html together atomically and prints the answers.
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

from .checks import writable_output

#: The design file the comparison designs on every press by default.
DEFAULT_DESIGN = "pid"


def default_design():
    """designs/pid.toml, as shipped (package data, else the checkout's)."""
    from importlib import resources

    from ..design.spec import load_design

    packaged = Path(str(resources.files("regctl.data").joinpath("designs"))) / "pid.toml"
    if packaged.is_file():
        return load_design(packaged, source=f"<embedded designs/{DEFAULT_DESIGN}.toml>")
    return load_design(Path(__file__).resolve().parents[2] / "designs" / "pid.toml")


def _cmd_architectures(args: argparse.Namespace) -> int:
    from ..architectures import (
        DEFAULT_PLANTS,
        ArchitectureError,
        run_architectures,
        write_outputs,
    )
    from ..closedloop import STANDARD_SCENARIOS
    from ..design.spec import load_design
    from ..errors import OutputExistsError
    from ..fileio import check_outputs
    from ..plant import load_plant
    from ..scenarios import get_scenario
    from .common import positive_seconds
    from .compare import _seed_text, parse_seeds

    out = Path(args.out)
    writable_output("--out", out, folder=True)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"--out {out}: exists and is not a folder; expected the folder "
                                "for architectures.json, .csv, .png and index.html")
    seeds = parse_seeds(args.seeds)
    positive_seconds("--duration", args.duration)
    plant_names = args.plants or list(DEFAULT_PLANTS)
    plants = [load_plant(p) for p in plant_names]
    files: list[str] = []
    for pattern in args.designs or ():
        hits = sorted(glob.glob(pattern))
        if not hits:
            raise ValueError(f"--designs {pattern}: no such design file")
        files += hits
    specs = [load_design(f) for f in files] if args.designs else [default_design()]
    if len({s.name for s in specs}) != len(specs):
        raise ArchitectureError("--designs: two design files have the same name; expected "
                                "distinct [design] names")
    scenarios = tuple(args.scenarios.split(",")) if args.scenarios else STANDARD_SCENARIOS
    speeds = tuple(float(v) for v in args.speeds.split(",")) if args.speeds else None
    for p in plants:
        for s in scenarios:
            get_scenario(s).check(p)  # unknown names: an error with a suggestion
        for v in speeds or ():
            p.check_speed(v, "--speeds")
    outputs = [out / n for n in ("architectures.json", "architectures.csv",
                                 "architectures.png", "index.html")]
    check_outputs(outputs, [*plant_names, *files], manifest=out / "architectures.json")
    print(f"architectures: {len(plants)} presses x {1 + len(specs)} strategies (open loop, "
          + ", ".join(s.name for s in specs) + f") x {len(scenarios)} scenarios, seeds "
          f"{_seed_text(seeds)}", flush=True)
    result = run_architectures(plants, specs, scenarios=scenarios, speeds=speeds, seeds=seeds,
                               duration=args.duration, progress=args.progress,
                               log=lambda s: print(s, flush=True))
    write_outputs(result, out)
    for p, ds in result["designs"].items():
        for d, v in ds.items():
            if not v["spec_met"]:
                print(f"design {d} on {p} misses {len(v['unmet'])} target(s): {v['unmet'][0]}")
    for e in result["errors"]:
        print(f"runs failed: {e['strategy']} on {e['plant']}: {e['error']}")
    print(f"baseline: {result['baseline']}")
    for line in result["answers"]["sentences"]:
        print(f"- {line}")
    print(f"wrote {out / 'architectures.json'}, architectures.csv, architectures.png and "
          f"index.html ({len(result['rows'])} rows, {result['seconds']:.0f} s)")
    return 0


def register(sub) -> None:
    """Add the ``architectures`` subcommand."""
    p = sub.add_parser(
        "architectures",
        help="drive architectures compared: mechanical shaft, ELS, compensators, cooling-roller "
             "tension control",
        description="Design every design file on every press (by default press8's web path "
                    "under six drive architectures: mechanical shaft + compensators, ELS with "
                    "phase correction, ELS + compensators, each with and without "
                    "cooling-roller tension control), run each and the open loop through the "
                    "scenarios on the nonlinear press, and write register error per colour, "
                    "span tension variation and actuator use with 95 %% intervals over seeds, "
                    "and the answers computed from them (architectures.json, .csv, .png, "
                    "index.html).")
    p.add_argument("--plants", nargs="+", metavar="PLANT",
                   help="plant TOML files or embedded press names (default: press8 press8_els "
                        "press8_els_comp press8_cooled press8_els_cooled "
                        "press8_els_comp_cooled)")
    p.add_argument("--designs", nargs="+", metavar="DESIGN",
                   help="design files or globs, each designed on every press (default: "
                        "designs/pid.toml)")
    p.add_argument("--scenarios", help="comma-separated scenario names (default: the six "
                                       "standard ones)")
    p.add_argument("--speeds", help="comma-separated speeds [m/s] (default: each press's low, "
                                    "nominal and maximum)")
    p.add_argument("--seeds", default="0-2",
                   help="seeds, comma-separated or ranges (default 0-2)")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds of every run (default: each scenario's own)")
    p.add_argument("--progress", action="store_true", help="progress bars of the runs")
    p.add_argument("--out", default="architectures",
                   help="output folder (default ./architectures)")
    p.set_defaults(func=_cmd_architectures)
