"""``regctl simulate``: the nonlinear press, open loop or with a designed controller."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .checks import writable_output
from .common import check_output, check_replaceable, plant_arg, positive_seconds


def _cmd_simulate(args: argparse.Namespace) -> int:
    from ..plant import load_plant
    from ..scenarios import get_scenario, load_scenarios
    from ..simulate import Simulator

    # Cheap checks first: a typo must not cost a model build or a simulation.
    positive_seconds("--duration", args.duration)
    positive_seconds("--output-dt", args.output_dt)
    if args.seed < 0:
        raise ValueError(f"--seed = {args.seed}: expected an integer >= 0")
    if not args.warmup >= 0:
        raise ValueError(f"--warmup = {args.warmup}: expected a time >= 0 s")
    out = Path(args.out)
    parquet = out.suffix.lower() == ".parquet"
    if parquet:
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise ValueError(f"--out {out}: writing Parquet needs pyarrow; install it with "
                             "pip install 'regctl[sweep]', or write a .csv") from None
    check_output(out, [args.plant, args.scenario_file, args.controller, args.commands])
    if args.commands and args.controller:
        raise ValueError("--commands: given with --controller; open-loop commands and a "
                         "register controller both drive the compensators (give one)")
    if args.commands and args.warmup:
        raise ValueError("--commands: given with --warmup (a plan starts at t = 0)")
    writable_output("--out", out)
    extra = load_scenarios(args.scenario_file) if args.scenario_file else None
    scenario = get_scenario(args.scenario, extra)
    plant = load_plant(args.plant)
    scenario.check(plant)
    controller = None
    sidecar = {}
    if args.allow_other_plant and not args.controller:
        raise ValueError("--allow-other-plant: given without --controller (it lets a gains "
                         "file designed on another plant run)")
    if args.controller:
        try:
            from ..closedloop import load_checked_controller  # provided by the design layer
        except ModuleNotFoundError as err:
            if err.name != "regctl.closedloop":
                raise  # a bug inside the design layer, not its absence
            raise ValueError(f"--controller {args.controller}: this regctl has no design "
                             "layer (regctl.closedloop) to load controller gains yet") from err
        controller, gains = load_checked_controller(args.controller, plant,
                                                    allow_other_plant=args.allow_other_plant)
        if gains.other_plant:
            print(f"regctl simulate: warning: {gains.other_plant}; running it anyway "
                  "(--allow-other-plant), recorded in the sidecar JSON", file=sys.stderr)
        sidecar["gains_file"] = gains.record(plant)
    commands = None
    duration = args.duration
    if args.commands:
        from ..experiment import read_plan

        plan = read_plan(args.commands, plant)
        commands = plan.commands()
        sidecar["commands_file"] = str(args.commands)
        if duration is None:
            duration = float(plan.t[-1])
    check_replaceable(out)  # before the run: a user's CSV is never replaced
    sim = Simulator(plant)
    result = sim.run(scenario, duration=duration, seed=args.seed,
                     output_dt=args.output_dt, progress=True, controller=controller,
                     warmup=args.warmup, commands=commands)
    # atomic: an existing file is replaced only once complete
    (result.to_parquet if parquet else result.to_csv)(out, sidecar)
    print(result.summary())
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0



def register(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a scenario on the nonlinear press",
                       description="Simulate a scenario on the nonlinear press and write "
                                   "the signals as CSV (SI units) with a sidecar JSON.")
    plant_arg(p)
    p.add_argument("--scenario", default="steady",
                   help="steady, speed-ramp, tension-step, tension-noise, splice, "
                        "mark-dropout, or one from --scenario-file (default: steady)")
    p.add_argument("--scenario-file", help="TOML file with [scenario.<name>] tables")
    p.add_argument("--duration", type=float, help="simulated time [s] (default: scenario's)")
    p.add_argument("--seed", type=int, default=0, help="seed of all random signals")
    p.add_argument("--output-dt", type=float, default=0.01, help="output period [s]")
    p.add_argument("--controller", help="gains JSON written by 'regctl design' (checked in "
                                        "full against the plant before it runs)")
    p.add_argument("--allow-other-plant", action="store_true",
                   help="run a gains file designed on another plant (name or fingerprint "
                        "differ; same number of units); said on stderr and recorded in the "
                        "sidecar JSON")
    p.add_argument("--warmup", type=float, default=0.0,
                   help="seconds run at the initial conditions before the scenario's t = 0, "
                        "not written (lets a controller settle; default 0)")
    p.add_argument("--commands", metavar="PLAN.csv",
                   help="open-loop compensator commands to play back (t, u_2..u_N in s and "
                        "m, e.g. from 'regctl experiment'; zero after the plan ends; the "
                        "duration defaults to the plan's)")
    p.add_argument("--out", default="simulation.csv",
                   help="file to write: .csv, or .parquet (needs pyarrow: the same columns "
                        "at full precision, NaN for the CSV's empty cells)")
    p.set_defaults(func=_cmd_simulate)
