"""``regctl design``: gains at every grid speed of a design file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .checks import writable_output


def _cmd_design(args: argparse.Namespace) -> int:
    from ..design import strategies  # noqa: F401 - registers the strategies
    from ..design.engine import design, write_gains
    from ..design.spec import load_design
    from ..fileio import check_outputs
    from ..plant import load_plant

    writable_output("--out", args.out)
    spec = load_design(args.design)
    plant = load_plant(args.plant)
    out = Path(args.out)
    # never over an input, nor over a file regctl did not write (a plant file,
    # a user's JSON), and before a minute of design work
    check_outputs([out], [args.design, args.plant])
    doc = design(spec, plant, progress=True, command=" ".join(["regctl", *sys.argv[1:]]))
    write_gains(doc, out)
    print(f"{spec.name} ({spec.strategy}) on {plant.name}: "
          f"{'every robustness target met' if doc['spec_met'] else 'TARGETS NOT MET'}")
    for line in doc["unmet"]:
        print("  not met:", line)
    from ..design.strategies import coupling_warning

    warn = coupling_warning(doc)
    if warn:
        print("  warning:", warn)
    for e in (doc.get("decoupling") or {}).get("schedule", []):
        if e["cross_energy_ratio"] > 1.0:
            print(f"  note: at {e['speed']:g} m/s the decoupling filters pass "
                  f"{e['cross_energy_ratio']:.2f}x the independent loops' coupling down the web "
                  "(each cancels only its upstream neighbour; docs/controllers.md)")
    print(f"wrote {out}")
    return 0 if doc["spec_met"] else 3


def register(sub) -> None:
    p = sub.add_parser("design", help="design a controller over its speed grid",
                       description="Design the strategy of DESIGN.toml at every grid speed "
                                   "and write the gains file (exit 3 if a target is not met).")
    p.add_argument("design", help="design specification (designs/*.toml)")
    p.add_argument("--plant", default=None, help="plant TOML or embedded name (default press8)")
    p.add_argument("--out", default="gains.json", help="gains JSON to write")
    p.set_defaults(func=_cmd_design)
