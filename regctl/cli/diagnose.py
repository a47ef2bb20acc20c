"""``regctl diagnose`` and ``regctl synth``: the discrepancy workflow on the
command line (thin: parse, call :mod:`regctl.diagnose` / :mod:`regctl.synthetic`,
write files).

Registered by :mod:`regctl.cli` (``COMMAND_MODULES``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ..errors import OutputExistsError
from ..plant import EFFECT_IDS
from .checks import writable_output
from .common import positive_seconds

#: Fewest no-effect replicates the calibration accepts (DiagnosisConfig.bootstrap)
MIN_BOOTSTRAP = 20


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``diagnose`` and ``synth`` commands to ``regctl``."""
    p = subparsers.add_parser(
        "diagnose", help="find the effect the model lacks in measured data, add it",
        description="Drive the model with the measured inputs, compare it with the measured "
                    "tensions and register marks, name the missing effect (or 'none' / "
                    "'ambiguous') with thresholds calibrated on simulated no-effect data, add "
                    "it to the plant and report the gap before and after.  Writes "
                    "OUT/diagnosis.json, OUT/plant_updated.toml and OUT/index.html.")
    p.add_argument("measured", metavar="MEASURED.csv",
                   help="measured record in the 'regctl simulate' schema (SI units)")
    p.add_argument("--plant", default=None,
                   help="plant TOML file or embedded press name (default: press8)")
    p.add_argument("--out", required=True, help="output folder (must not exist, or be empty)")
    p.add_argument("--bootstrap", type=int, default=200,
                   help="replicates of the no-effect calibration (default: 200)")
    p.add_argument("--max-effects", type=int, default=3, help="effects added at most (1-3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    p.add_argument("--no-report", action="store_true", help="skip index.html")
    p.set_defaults(func=_cmd_diagnose)

    s = subparsers.add_parser(
        "synth", help="write hidden-effect data (a press with one effect its model lacks)",
        description="Simulate the plant with one effect switched on (random physical "
                    "parameters, random unit where it is off), add coloured sensor noise, "
                    "sample the register marks as the sensor does and write only the measured "
                    "columns; what was hidden goes to OUT.truth.json.")
    s.add_argument("--plant", default=None,
                   help="the model (TOML file or embedded press; the effect must be off there)")
    s.add_argument("--effect", required=True, choices=(*EFFECT_IDS, "none"),
                   help="effect to hide")
    s.add_argument("--unit", type=int, help="unit to hide it at (default: random)")
    s.add_argument("--duration", type=float, default=480.0, help="record length [s]")
    s.add_argument("--speed", type=float, help="line speed [m/s] (default: nominal)")
    s.add_argument("--seed", type=int, default=0, help="seed of everything random")
    s.add_argument("--mismatch", type=float, default=0.02,
                   help="parameter mismatch for --effect none (default 0.02)")
    s.add_argument("--out", required=True, help="CSV file to write (must not exist)")
    s.set_defaults(func=_cmd_synth)


def _cmd_diagnose(args: argparse.Namespace) -> int:
    from ..diagnose import DiagnosisConfig, diagnose, read_measured, write_outputs
    from ..plant import load_plant

    # cheap checks first: a typo must not cost a calibration
    if args.bootstrap < MIN_BOOTSTRAP:
        raise ValueError(f"--bootstrap {args.bootstrap}: expected an integer >= "
                         f"{MIN_BOOTSTRAP} (replicates of the no-effect calibration that "
                         "sets the thresholds; 200 recommended)")
    if not 1 <= args.max_effects <= 3:
        raise ValueError(f"--max-effects {args.max_effects}: expected 1, 2 or 3 (effects "
                         "added at most)")
    if args.seed < 0:
        raise ValueError(f"--seed {args.seed}: expected an integer >= 0")
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutputExistsError(f"--out {out}: exists and is not an empty folder; refusing "
                                "to overwrite it")
    writable_output("--out", out, folder=True)
    plant = load_plant(args.plant)
    data = read_measured(args.measured, plant)
    for note in data.notes:
        print(f"note: {note}")
    cfg = DiagnosisConfig(bootstrap=args.bootstrap, max_effects=args.max_effects,
                          seed=args.seed)
    result = diagnose(data, plant, config=cfg,
                      log=lambda msg: print(msg, file=sys.stderr, flush=True))
    write_outputs(result, out, report=not args.no_report)
    print(summary(result))
    print(f"wrote {out / 'diagnosis.json'}, {out / 'plant_updated.toml'}"
          + ("" if args.no_report else f" and {out / 'index.html'}"))
    return 0


def summary(result) -> str:
    """A few lines for the terminal (um for display only)."""
    lines = []
    if result.effect == "none":
        if result.rejected:
            s = result.rejected[0]
            lines.append(f"diagnosis: none ({s.effect}"
                         + (f" at unit {s.unit}" if s.unit is not None else "")
                         + " was detected but is not named: " + "; ".join(s.rejected_because)
                         + ")")
        else:
            lines.append("diagnosis: none (no candidate clears its calibrated threshold)")
    elif result.effect == "ambiguous":
        lines.append("diagnosis: ambiguous between " + ", ".join(result.tied))
    else:
        where = f" at unit {result.unit}" if result.unit is not None else " (press-wide)"
        lines.append(f"diagnosis: {result.effect}{where}")
        for k, p in result.parameters.items():
            std = f" +- {p.std:.2g}" if p.std is not None else ""
            lines.append(f"  {k} = {p.value:.6g}{std} {p.unit}")
    for s in result.added[1:]:
        lines.append(f"then: {s.effect}" + (f" at unit {s.unit}" if s.unit else ""))
    gb, ga = result.gap_before["residual_rms"], result.gap_after["residual_rms"]
    lines.append("channel   residual RMS before -> after (validation part)")
    for ch in gb:
        scale, unit = (1e6, "um") if result.gap_before["units"][ch] == "m" else (1.0, "N")
        b, a = gb[ch], ga[ch]
        if b is None or a is None:
            continue
        lines.append(f"{ch:8s}  {scale * b:10.3f} -> {scale * a:10.3f} {unit}")
    if result.unexplained:
        from ..diagnose.workflow import _finding_text

        lines.append("none of the known effects explains this" if result.effect == "none"
                     else "left in the residual, explained by no known effect:")
        for f in result.unexplained:
            lines.append(f"  unexplained: {_finding_text(f)}")
    for lim in result.limitations:
        lines.append(f"limitation: {lim}")
    return "\n".join(lines)


def _cmd_synth(args: argparse.Namespace) -> int:
    from ..plant import load_plant
    from ..synthetic import Operation, make_hidden_effect_data

    positive_seconds("--duration", args.duration)
    if not 0 <= args.mismatch < 1:
        raise ValueError(f"--mismatch {args.mismatch:g}: expected a relative parameter "
                         "mismatch in [0, 1) (0.02 = up to 2 %; every parameter is scaled by "
                         "1 + U(-m, m), which must stay positive)")
    if args.seed < 0:
        raise ValueError(f"--seed {args.seed}: expected an integer >= 0")
    if args.speed is not None and not math.isfinite(args.speed):
        raise ValueError(f"--speed {args.speed}: expected a line speed in m/s")
    out = Path(args.out)
    for f in (out, out.with_suffix(".truth.json")):
        if f.exists():
            raise OutputExistsError(f"--out {f}: exists; refusing to overwrite it")
    writable_output("--out", out)
    plant = load_plant(args.plant)
    op = Operation(duration=args.duration, speed=args.speed)
    if args.speed is not None:
        plant.check_speed(args.speed, "--speed")
    data = make_hidden_effect_data(plant, args.effect, seed=args.seed, unit=args.unit,
                                   operation=op, mismatch=args.mismatch)
    data.to_csv(out)
    t = data.truth
    where = f" at unit {t['unit']}" if t["unit"] is not None else ""
    print(f"hid {t['effect']}{where} in {plant.name} ({args.duration:g} s, seed {args.seed})")
    if t.get("snr") is not None:
        print(f"signal-to-noise in the most affected channel: {t['snr']:.2f}")
    print(f"wrote {out} and {out.with_suffix('.truth.json')} (truth: "
          f"{json.dumps({**t['effect_params'], **t['unit_params']})})")
    return 0
