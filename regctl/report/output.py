"""Writing a report folder atomically, and never over someone else's folder.

A report is built in a temporary folder beside its target
(``.<name>.partial-XXXX``) and renamed into place once complete.  Every
report carries a marker file, :data:`MARKER`; an existing target is replaced
only when it has one, so a user's folder that happens to have the report's
name is never deleted.  On any error or Ctrl-C the temporary folder is
removed and the target is left as it was.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .. import __version__
from ..errors import RegctlError

#: File that marks a folder as a regctl report (JSON: format, plant, date).
MARKER = ".regctl-report"
REPORT_FORMAT = "regctl-report-1"


class ReportFolderError(RegctlError, OSError):
    """The report folder cannot be written without destroying something."""


def safe_name(name: str) -> str:
    """A file or folder name made from a user-given name (plant, design):
    letters, digits, ``.``, ``_`` and ``-`` only, so that no name can reach
    outside the report folder."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "unnamed"
    return s[:80]


def is_report(folder: Path) -> bool:
    """Whether ``folder`` is a directory that regctl wrote as a report."""
    marker = Path(folder) / MARKER
    if not marker.is_file():
        return False
    try:
        return json.loads(marker.read_text(encoding="utf-8")).get("format") == REPORT_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def check_target(out: Path) -> None:
    """Raise unless ``out`` is free or an earlier regctl report.

    Raises
    ------
    ReportFolderError
        ``out`` is a file, a symbolic link, or a folder without the marker.
    """
    out = Path(out)
    if out.is_symlink():
        raise ReportFolderError(f"{out}: is a symbolic link; give the folder itself as --out")
    if not out.exists():
        return
    if not out.is_dir():
        raise ReportFolderError(f"{out}: exists and is not a folder; choose another --out")
    if not is_report(out):
        raise ReportFolderError(
            f"{out}: exists and is not a regctl report (it has no {MARKER} marker); regctl "
            "replaces only its own reports: choose another --out, or move that folder away")


@contextmanager
def staged_folder(out: Path, plant_name: str) -> Iterator[Path]:
    """A temporary folder beside ``out`` that becomes ``out`` on success.

    Parameters
    ----------
    out : Path
        Report folder to create or replace (see :func:`check_target`).
    plant_name : str
        Recorded in the marker.

    Yields
    ------
    Path
        The folder to write the report into.
    """
    out = Path(out)
    check_target(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
        marker = {"format": REPORT_FORMAT, "regctl": __version__, "plant": plant_name,
                  "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
        (tmp / MARKER).write_text(json.dumps(marker) + "\n", encoding="utf-8")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp made it private
        _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _publish(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``, moving an earlier report out of the way first."""
    check_target(out)  # again: something may have appeared while we worked
    if not out.exists():
        os.rename(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    os.rename(out, old)  # onto the empty folder mkdtemp made
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)
