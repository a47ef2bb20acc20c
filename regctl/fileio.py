"""Atomic file output: what a user wrote is never half-replaced."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_write_many(writers: dict[Path, Callable]) -> None:
    """Write several files so that either all are replaced or none is.

    Each file is written to a temporary file beside it first (with the
    permissions the user's umask gives new files); only when every one is
    complete are they renamed into place.
    """
    umask = os.umask(0)
    os.umask(umask)
    tmps: dict[Path, str] = {}
    try:
        for path, writer in writers.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            tmps[path] = tmp
            os.fchmod(fd, 0o666 & ~umask)
            with os.fdopen(fd, "w", newline="") as f:
                writer(f)
        for path, tmp in tmps.items():
            os.replace(tmp, path)
    except BaseException:
        for tmp in tmps.values():
            Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Replace ``path`` by ``text`` atomically."""
    path = Path(path)
    atomic_write_many({path: lambda f: f.write(text)})
    return path
