"""``regctl report``: the design report of a press."""

from __future__ import annotations

import argparse
import glob
import sys
from pathlib import Path

from .checks import writable_output


def _scenarios(text: str):
    """``NAME[:SECONDS],...`` -> ScenarioRun tuple (no seconds: the duration
    the report chooses for the press)."""
    from ..report import ScenarioRun

    runs = []
    for item in text.split(","):
        name, _, secs = item.strip().partition(":")
        if not name:
            raise ValueError(f"--scenarios {text!r}: empty scenario name")
        duration = None
        if secs:
            try:
                duration = float(secs)
            except ValueError as err:
                raise ValueError(f"--scenarios {item.strip()}: expected NAME:SECONDS with a "
                                 "number of seconds") from err
        runs.append(ScenarioRun(name, duration))
    return tuple(runs)


def _cmd_report(args: argparse.Namespace) -> int:
    from ..design.spec import load_design
    from ..plant import load_plant
    from ..report import ReportSettings, build_report, default_designs
    from ..report.output import safe_name

    # cheap checks first: a typo must not cost a minute of designs
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers {args.workers}: expected an integer >= 1")
    if args.seed < 0:
        raise ValueError(f"--seed {args.seed}: expected an integer >= 0")
    requested = _scenarios(args.scenarios) if args.scenarios else None
    plant = load_plant(args.plant)
    speeds = None
    if args.speeds:
        try:
            speeds = tuple(float(v) for v in args.speeds.split(","))
        except ValueError as err:
            raise ValueError(f"--speeds {args.speeds!r}: expected comma-separated speeds "
                             "in m/s") from err
        for v in speeds:
            plant.check_speed(v, "--speeds")
    files: list[str] = []  # as the user named them: the provenance records that name
    specs = []
    if args.designs:
        for pattern in args.designs:
            hits = sorted(glob.glob(pattern)) or ([pattern] if Path(pattern).is_file() else [])
            if not hits:
                raise ValueError(f"--designs {pattern}: no such design file")
            files += hits
        specs = [load_design(f) for f in files]
    else:
        specs = default_designs()
    out = Path(args.out) if args.out else Path("reports") / safe_name(plant.name)
    writable_output("--out", out, folder=True)
    from ..rampbound import load_bound

    bounds = tuple(load_bound(f) for f in args.ramp_bound or ())
    for f, b in zip(args.ramp_bound or (), bounds, strict=True):
        if b.plant_fingerprint != plant.fingerprint():
            raise ValueError(f"--ramp-bound {f}: computed on plant {b.plant!r} (fingerprint "
                             f"{b.plant_fingerprint}); expected this report's plant "
                             f"{plant.name!r} ({plant.fingerprint()}): run `regctl ramp-bound` "
                             "on it")
    settings = ReportSettings(scenarios=requested, speeds=speeds, seed=args.seed,
                              workers=args.workers, pdf=args.pdf, ramp_bounds=bounds,
                              cross_model=args.cross_model)
    command = " ".join(["regctl", *sys.argv[1:]])
    summary = build_report(plant, specs, out, settings=settings, command=command,
                           progress=True)
    rec = summary["comparison"]["recommendation"]
    if rec["name"]:
        line = (f"recommended: {rec['name']} (mean RMS registration error "
                f"{1e6 * rec['score']:.2f} µm")
        if rec["runner_up"]:
            line += f"; runner-up {rec['runner_up']} {1e6 * rec['runner_up_score']:.2f} µm"
        print(line + ")")
    else:
        print("no strategy meets every robustness target without limit violations")
    print(f"wrote {out / 'index.html'} ({summary['timing']['total_s']:.1f} s)")
    return 0


def register(sub) -> None:
    """Add ``regctl report`` to the command line."""
    p = sub.add_parser(
        "report", help="design report: every strategy, margins, closed-loop runs, comparison",
        description="Design every strategy on the press, compute its robustness margins, run "
                    "it on the nonlinear press in the standard scenarios, compare the "
                    "strategies and write DIR/index.html with summary.json, gains/ and "
                    "figures/.  An existing DIR is replaced only if it is a regctl report.")
    p.add_argument("plant", nargs="?", default=None,
                   help="plant TOML file or embedded press name (default: press8)")
    p.add_argument("--designs", nargs="+", metavar="FILE",
                   help="design files or globs (default: the five designs shipped with "
                        "regctl: pid, smith, lqr, mpc_plan, lqr_mv)")
    p.add_argument("--out", metavar="DIR", help="report folder (default: reports/<plant>)")
    p.add_argument("--scenarios", metavar="NAME[:S],...",
                   help="scenarios to run, each optionally with its duration in seconds "
                        "(default: all standard scenarios, durations chosen per press)")
    p.add_argument("--speeds", metavar="V,...",
                   help="line speeds of the runs [m/s] (default: nominal; the speed ramp "
                        "always spans its own range)")
    p.add_argument("--seed", type=int, default=0, help="seed of the runs' random signals")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: one per core; 1: in this process)")
    p.add_argument("--pdf", action="store_true", help="also write report.pdf")
    p.add_argument("--ramp-bound", nargs="+", metavar="BOUND.json",
                   help="ramp bounds from `regctl ramp-bound`: every design also runs on each "
                        "bound's ramp, shown as achieved/bound")
    p.add_argument("--cross-model", action="store_true",
                   help="also run tension-step and speed-ramp on the press under the other "
                        "registration model (eq 19 <-> material tracking), shown beside")
    p.set_defaults(func=_cmd_report)
