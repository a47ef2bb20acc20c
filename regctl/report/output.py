"""Writing a report folder atomically, and never over someone else's folder.

A report is built in a temporary folder beside its target
(``.<name>.partial-XXXX``) and renamed into place once complete.  Every
report carries a marker file, :data:`MARKER`; an existing target is replaced
only when it has one, so a user's folder that happens to have the report's
name is never deleted; the marker lists the report's files, and anything
else a user put in the folder (``notes.txt``) is kept in the new report.
On any error or Ctrl-C the temporary folder is removed and the target is left as it was.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from .. import __version__
from ..errors import RegctlError
from ..fileio import check_interrupted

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


#: What an older report (whose marker lists no files) was made of: anything
#: else in it is the user's.
_LEGACY_REPORT = ("index.html", "summary.json", "report.pdf", "gains", "figures")


def _entries(folder: Path) -> list[str]:
    """Relative paths (POSIX) of every file, link and folder under ``folder``."""
    out = []
    for dirpath, dirnames, filenames in os.walk(folder):
        base = Path(dirpath)
        for name in dirnames + filenames:
            out.append((base / name).relative_to(folder).as_posix())
    return sorted(out)


def user_entries(out: Path) -> list[str]:
    """The entries of the report folder ``out`` that regctl did not write
    (not listed in its marker; for an older report without a list, outside
    what a report is made of), e.g. a user's ``notes.txt``."""
    try:
        marker = json.loads((Path(out) / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        marker = {}
    listed = marker.get("files") if isinstance(marker, dict) else None
    mine: list[str] = []
    for rel in _entries(Path(out)):
        if rel == MARKER:
            continue
        if isinstance(listed, list):
            if rel in listed:
                continue
            # a folder regctl made (it lists the files in it) is not the user's
            if (Path(out) / rel).is_dir() and not (Path(out) / rel).is_symlink() and any(
                    f.startswith(rel + "/") for f in listed):
                continue
        elif rel.split("/")[0] in _LEGACY_REPORT:
            continue
        mine.append(rel)
    return mine


def _carry_over(old: Path, new: Path, rels: list[str]) -> None:
    """Copy the user's entries ``rels`` of the report ``old`` into ``new``;
    one that a file of the new report would replace is refused."""
    clash = [r for r in rels if (new / r).exists() and not (
        (old / r).is_dir() and (new / r).is_dir() and not (old / r).is_symlink())]
    if clash:
        raise ReportFolderError(
            f"{old}: holds {', '.join(clash[:3])}{' ...' if len(clash) > 3 else ''}, which "
            "regctl did not write and the new report would replace; move "
            f"{'it' if len(clash) == 1 else 'them'} out of the folder and run again")
    for rel in rels:
        src, dst = old / rel, new / rel
        if src.is_dir() and not src.is_symlink():
            dst.mkdir(parents=True, exist_ok=True)
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst, follow_symlinks=False)


@contextmanager
def staged_folder(out: Path, plant_name: str,
                  notify: Callable[[str], None] | None = None) -> Iterator[Path]:
    """A temporary folder beside ``out`` that becomes ``out`` on success.

    Parameters
    ----------
    out : Path
        Report folder to create or replace (see :func:`check_target`).
    plant_name : str
        Recorded in the marker.

    notify : callable, optional
        Told, in one line, of the user's files kept from the earlier report.

    Yields
    ------
    Path
        The folder to write the report into.

    Notes
    -----
    The marker lists every file the report has; what else an earlier report
    folder holds (a user's ``notes.txt``) is copied into the new report, or,
    if the new report has a file of that name, the folder is refused.
    """
    out = Path(out)
    check_target(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
        check_interrupted()  # a stop signal swallowed on the way: nothing is published
        marker = {"format": REPORT_FORMAT, "regctl": __version__, "plant": plant_name,
                  "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                  "files": _entries(tmp)}
        (tmp / MARKER).write_text(json.dumps(marker) + "\n", encoding="utf-8")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp made it private
        kept = _publish(tmp, out)
        if kept and notify is not None:
            notify(f"kept {len(kept)} file{'s' if len(kept) > 1 else ''} in {out} that regctl "
                   f"did not write: {', '.join(kept[:5])}{' ...' if len(kept) > 5 else ''}")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _publish(tmp: Path, out: Path) -> list[str]:
    """Rename ``tmp`` to ``out``, moving an earlier report out of the way first
    (the user's files in it copied over); returns those kept."""
    check_target(out)  # again: something may have appeared while we worked
    if not out.exists():
        os.rename(tmp, out)
        return []
    kept = user_entries(out)
    _carry_over(out, tmp, kept)
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    os.rename(out, old)  # onto the empty folder mkdtemp made
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return kept
