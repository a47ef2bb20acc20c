"""Command line: ``regctl <command> ...`` (thin: parse, call, write)."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import os
import sys
from pathlib import Path

from . import __version__
from .errors import RegctlError


def _plant_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("plant", nargs="?", default=None,
                   help="plant TOML file or embedded press name (default: press8)")


def _positive_seconds(option: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ValueError(f"{option} = {value:g}: expected a positive number of seconds")


def _check_output(out: Path, inputs: list[str | None]) -> None:
    """Refuse an output that would overwrite an input (a plant file, the
    scenario file, controller gains) or is not a file name; the sidecar JSON
    ``<stem>.json`` counts as output too."""
    if out.is_dir():
        raise ValueError(f"--out {out}: is a directory; expected a CSV file name")
    sidecar = out.with_suffix(".json")
    if sidecar == out:
        raise ValueError(f"--out {out}: expected a .csv file name (the sidecar JSON "
                         f"{sidecar.name} would overwrite the CSV)")
    for given in inputs:
        if given and Path(given).is_file():
            src = Path(given).resolve()
            for target in (out, sidecar):
                if target.resolve() == src:
                    raise ValueError(f"--out {out}: writing {target} would overwrite the input "
                                     f"file {given}; choose another output name")


def _cmd_simulate(args: argparse.Namespace) -> int:
    from .plant import load_plant
    from .scenarios import get_scenario, load_scenarios
    from .simulate import Simulator

    # Cheap checks first: a typo must not cost a model build or a simulation.
    _positive_seconds("--duration", args.duration)
    _positive_seconds("--output-dt", args.output_dt)
    if args.seed < 0:
        raise ValueError(f"--seed = {args.seed}: expected an integer >= 0")
    if not args.warmup >= 0:
        raise ValueError(f"--warmup = {args.warmup}: expected a time >= 0 s")
    out = Path(args.out)
    _check_output(out, [args.plant, args.scenario_file, args.controller])
    extra = load_scenarios(args.scenario_file) if args.scenario_file else None
    scenario = get_scenario(args.scenario, extra)
    plant = load_plant(args.plant)
    scenario.check(plant)
    controller = None
    if args.controller:
        try:
            from .closedloop import load_controller  # provided by the design layer
        except ModuleNotFoundError as err:
            if err.name != "regctl.closedloop":
                raise  # a bug inside the design layer, not its absence
            raise ValueError(f"--controller {args.controller}: this regctl has no design "
                             "layer (regctl.closedloop) to load controller gains yet") from err
        controller = load_controller(args.controller, plant)
    sim = Simulator(plant)
    result = sim.run(scenario, duration=args.duration, seed=args.seed,
                     output_dt=args.output_dt, progress=True, controller=controller,
                     warmup=args.warmup)
    result.to_csv(out)  # atomic: an existing file is replaced only once complete
    print(result.summary())
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="regctl",
        description="Print-registration compensator design for rotogravure presses.",
    )
    ap.add_argument("--version", action="version", version=f"regctl {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("simulate", help="simulate a scenario on the nonlinear press",
                       description="Simulate a scenario on the nonlinear press and write "
                                   "the signals as CSV (SI units) with a sidecar JSON.")
    _plant_arg(p)
    p.add_argument("--scenario", default="steady",
                   help="steady, speed-ramp, tension-step, tension-noise, splice, "
                        "mark-dropout, or one from --scenario-file (default: steady)")
    p.add_argument("--scenario-file", help="TOML file with [scenario.<name>] tables")
    p.add_argument("--duration", type=float, help="simulated time [s] (default: scenario's)")
    p.add_argument("--seed", type=int, default=0, help="seed of all random signals")
    p.add_argument("--output-dt", type=float, default=0.01, help="output period [s]")
    p.add_argument("--controller", help="gains JSON written by 'regctl design'")
    p.add_argument("--warmup", type=float, default=0.0,
                   help="seconds run at the initial conditions before the scenario's t = 0, "
                        "not written (lets a controller settle; default 0)")
    p.add_argument("--out", default="simulation.csv", help="CSV file to write")
    p.set_defaults(func=_cmd_simulate)

    for _name, module in _EXTRA_COMMANDS:
        # a command whose module is not there is skipped; an import error
        # *inside* an existing module is a bug and propagates
        if importlib.util.find_spec(f"regctl.{module}") is None:
            continue
        importlib.import_module(f"regctl.{module}").register(sub)
    return ap


#: Commands contributed by other modules: (name, module with ``register(sub)``).
_EXTRA_COMMANDS = [("linearize", "cli_linearize"), ("design", "cli_design"),
                   ("report", "cli_report"), ("diagnose", "cli_diagnose")]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``regctl`` console script."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except RegctlError as err:
        print(f"regctl {args.command}: error: {err}", file=sys.stderr)
        return 1
    except (ValueError, OSError) as err:  # bad arguments; unreadable or unwritable files
        if os.environ.get("REGCTL_DEBUG"):
            raise  # developers: see where it came from
        print(f"regctl {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"regctl {args.command}: interrupted; nothing half-written was left",
              file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
