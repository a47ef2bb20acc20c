"""Cheap checks the commands run before computing anything.

A command that fails only when it writes has wasted the whole computation
(and reported the failure as a raw errno on a temporary file name): the
output's folder is checked first, by creating and removing a probe file in
it, so the answer is the file system's (permissions, read-only mounts,
quotas), not a guess from mode bits.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path


def writable_output(option: str, path: str | Path, *, folder: bool = False) -> None:
    """Refuse an output whose folder cannot be written, naming the folder.

    Parameters
    ----------
    option : str
        The command-line option, for the message (``"--out"``).
    path : str or Path
        The output file, or with ``folder`` the output folder itself.
    folder : bool
        ``path`` is a folder the command creates or fills.

    Raises
    ------
    OSError
        The folder (or the nearest existing folder above it, where a
        missing one would be created) is not a folder or cannot be written.
    """
    p = Path(path)
    target = p if folder else (p.parent if str(p.parent) else Path("."))
    probe = target
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise NotADirectoryError(
            f"{option} {p}: {probe} is a file, not a folder; expected "
            + ("an output folder" if folder else "a file name in a folder"))
    try:
        with tempfile.TemporaryFile(dir=probe, prefix=".regctl-probe-"):
            pass
    except OSError as err:
        where = f"the folder {probe}" + (
            f", in which the output folder {target} would be created" if probe != target else "")
        reason = os.strerror(err.errno) if err.errno else str(err)
        raise PermissionError(f"{option} {p}: cannot write into {where} ({reason}); nothing "
                              "was computed: choose a folder you can write to") from err


def parse_speeds(text: str, *, error: type[Exception] = ValueError,
                 names: dict[str, float] | None = None) -> list[float]:
    """``--speeds``: ``"0.5,1,1.5"`` -> ``[0.5, 1.0, 1.5]`` [m/s]; with
    ``names`` (e.g. ``{"min": 0.3, ...}``) those names stand for their speeds.

    Raises
    ------
    error
        An empty list or item, a value that is neither a number nor a name, a
        non-finite speed, or a repeated speed.
    """
    example = "min,1.0,max" if names else "0.5,1.0,1.5"
    items = [s.strip() for s in text.split(",")]
    if not text.strip() or any(not s for s in items):
        raise error(f"--speeds {text!r}: expected comma-separated line speeds in m/s, "
                    f"e.g. --speeds {example}")
    speeds = []
    for s in items:
        if names and s in names:
            speeds.append(float(names[s]))
            continue
        try:
            v = float(s)
        except ValueError:
            what = (f"neither a speed in m/s nor one of {', '.join(names)}" if names
                    else "not a number; expected line speeds in m/s")
            raise error(f"--speeds: {s!r} is {what} (e.g. --speeds {example})") from None
        if not math.isfinite(v):
            raise error(f"--speeds: {s!r} is not a finite speed in m/s")
        speeds.append(v)
    if len(set(speeds)) != len(speeds):
        raise error(f"--speeds {text!r}: a speed is listed twice")
    return speeds
