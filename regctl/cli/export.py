"""``regctl export``: a gains file as IEC 61131-3 Structured Text or C99."""

from __future__ import annotations

import argparse
import sys

from .checks import writable_output


def _cmd_export(args: argparse.Namespace) -> int:
    from ..export import export
    from ..plant import load_plant

    writable_output("--out", args.out, folder=True)
    plant = load_plant(args.plant)
    res = export(args.gains, plant, args.format, args.out, name=args.name,
                 allow_other_plant=args.allow_other_plant)
    if res.other_plant:
        print(f"regctl export: warning: {res.other_plant}; exported anyway "
              "(--allow-other-plant), said in the files' header", file=sys.stderr)
    p = res.program
    print(f"{p.strategy} controller {p.name}: {p.n_commands} commands, called every "
          f"{p.sample_time:g} s")
    for f in res.files:
        if f.parent.name != "osqp" and "osqp" not in f.parts[:-1]:
            print(f"wrote {f}")
    if res.vendor_sources:
        print(f"wrote {len(res.files) - 2} files of OSQP's generated solver under "
              f"{args.out}/osqp (compile them with the controller; docs/export.md)")
    return 0


def register(sub) -> None:
    from ..export import supported_pairs

    p = sub.add_parser("export", help="export a gains file as Structured Text or C",
                       description="Write the run-time controller of a gains file as an "
                                   "IEC 61131-3 Structured Text FUNCTION_BLOCK (--format st) "
                                   "or a C99 header and source (--format c). Pairs: "
                                   f"{supported_pairs()}.")
    p.add_argument("gains", help="gains JSON written by 'regctl design'")
    p.add_argument("--format", required=True, choices=("st", "c"),
                   help="st: IEC 61131-3 Structured Text; c: C99")
    p.add_argument("--out", default=".", help="directory to write into (default: .)")
    p.add_argument("--plant", default=None,
                   help="plant TOML or embedded name the gains were designed on "
                        "(default press8)")
    p.add_argument("--allow-other-plant", action="store_true",
                   help="export gains designed on another plant (name or fingerprint differ; "
                        "same number of units); said on stderr and in the files' header")
    p.add_argument("--name", default=None,
                   help="name of the function block / C prefix (default regctl_<design>)")
    p.set_defaults(func=_cmd_export)
