"""Helpers shared by the command modules (argument types and output checks)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..fileio import check_outputs


def plant_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("plant", nargs="?", default=None,
                   help="plant TOML file or embedded press name (default: press8)")


def positive_seconds(option: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ValueError(f"{option} = {value:g}: expected a positive number of seconds")


def check_output(out: Path, inputs: list[str | None]) -> None:
    """Refuse an output that would overwrite an input (a plant file, the
    scenario file, controller gains) or is not a file name; the sidecar JSON
    ``<stem>.json`` counts as output too."""
    if out.is_dir():
        raise ValueError(f"--out {out}: is a directory; expected a .csv or .parquet file name")
    sidecar = out.with_suffix(".json")
    if sidecar == out:
        raise ValueError(f"--out {out}: expected a .csv or .parquet file name (the sidecar "
                         f"JSON {sidecar.name} would overwrite the data file)")
    for given in inputs:
        if given and Path(given).is_file():
            src = Path(given).resolve()
            for target in (out, sidecar):
                if target.resolve() == src:
                    raise ValueError(f"--out {out}: writing {target} would overwrite the input "
                                     f"file {given}; choose another output name")



def check_replaceable(out: Path) -> None:
    """Refuse to replace an existing CSV or sidecar that regctl did not write
    (the sidecar records the CSV's sha256; :func:`regctl.fileio.regctl_ownership`).
    Called once the inputs are read, so that a bad input is named first."""
    check_outputs([out, out.with_suffix(".json")], [], manifest=out.with_suffix(".json"))
