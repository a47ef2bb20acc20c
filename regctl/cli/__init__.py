"""Command line: ``regctl <command> ...`` (thin: parse, call, write).

One module per command in this package, each with ``register(sub)``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from .. import __version__
from ..errors import Interrupted, RegctlError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="regctl",
        description="Print-registration compensator design for rotogravure presses.",
    )
    ap.add_argument("--version", action="version", version=f"regctl {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMAND_MODULES:
        importlib.import_module(f"regctl.cli.{module}").register(sub)
    return ap


#: The command modules of this package, in the order ``--help`` lists them.
COMMAND_MODULES = ("simulate", "linearize", "design", "compare", "rampbound", "report",
                   "interaction", "architectures", "diagnose", "commission", "export", "sweep")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``regctl`` console script."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if argv is None:  # the console script: SIGTERM and SIGHUP clean up like Ctrl-C
        from ..fileio import install_signal_handlers

        install_signal_handlers()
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
    except KeyboardInterrupt as err:
        # one line, whatever stopped it (Ctrl-C, SIGTERM, SIGHUP); temporary files
        # and folders were removed on the way out
        name = f" ({signal_name})" if (signal_name := _signal(err)) else ""
        print(f"regctl {args.command}: interrupted{name}; nothing half-written was left",
              file=sys.stderr)
        return 128 + (err.signum if isinstance(err, Interrupted) else 2)


def _signal(err: KeyboardInterrupt) -> str:
    """The name of the signal behind ``err`` (SIGINT for a plain Ctrl-C)."""
    return err.args[0] if isinstance(err, Interrupted) else "SIGINT"
