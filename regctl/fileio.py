"""Atomic file output: what a user wrote is never half-replaced."""

from __future__ import annotations

import json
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


def read_json_document(path: str | Path, *, kind: str, fmt: str, writer: str,
                       error: type[Exception]) -> dict:
    """Read a JSON file that regctl wrote and check its ``format`` tag.

    Parameters
    ----------
    path : str or Path
    kind : str
        What the file is, for the messages (``"gains file"``).
    fmt : str
        The expected value of the document's ``format`` key.
    writer : str
        The command that writes such files (``"regctl design"``).
    error : exception class
        Raised, with the path, on a missing file, bad JSON or another format.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError as err:
        raise error(f"{p}: no such {kind}") from err
    except json.JSONDecodeError as err:
        raise error(f"{p}: not valid JSON ({err}); expected a file from '{writer}'") from err
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        found = doc.get("format") if isinstance(doc, dict) else None
        raise error(f"{p}: not a regctl {kind} (format {found!r}, expected {fmt!r})")
    return doc
