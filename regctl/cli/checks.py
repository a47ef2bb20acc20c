"""Cheap checks the commands run before computing anything.

A command that fails only when it writes has wasted the whole computation
(and reported the failure as a raw errno on a temporary file name): the
output's folder is checked first, by creating and removing a probe file in
it, so the answer is the file system's (permissions, read-only mounts,
quotas), not a guess from mode bits.
"""

from __future__ import annotations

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
