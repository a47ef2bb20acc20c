"""Atomic file output: what a user wrote is never half-replaced."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import signal
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from .errors import Interrupted, OutputExistsError

try:
    import fcntl
except ImportError:  # not a POSIX system: no advisory locks, the renames stay atomic
    fcntl = None  # type: ignore[assignment]

#: The signals a terminal or a process manager sends to stop a process; while
#: files are renamed into place they wait (:func:`_deferred_signals`), and
#: :func:`install_signal_handlers` turns the last two into :class:`Interrupted`.
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, n))


def atomic_write_many(writers: dict[Path, Callable], *, manifest: Path | None = None,
                      meta: dict | None = None, indent: int = 1) -> None:
    """Write several files so that either all are replaced or none is.

    Each file is written to a temporary file beside it first (with the
    permissions the user's umask gives new files); only when every one is
    complete are they renamed into place.  With ``manifest``, the JSON
    document ``meta`` is written there too, its ``files`` entry recording the
    sha256 of each file written (by its path relative to the manifest's
    folder): what :func:`regctl_ownership` recognises as regctl's own output.

    Two processes writing the same files at once: the renames happen while
    this process holds an exclusive lock on each target (:func:`output_locks`),
    so the files end up all from one writer or all from the other, never a
    CSV of one run beside the sidecar of the other.  A stop signal (Ctrl-C,
    SIGTERM, SIGHUP; see :func:`install_signal_handlers`) while the files are
    written removes every temporary file; one that arrives during the renames
    waits until they are done, so the set is never half-replaced.
    """
    check_interrupted()  # a stop signal swallowed on the way writes nothing
    umask = os.umask(0)
    os.umask(umask)
    tmps: dict[Path, str] = {}

    def stage(path: Path, writer: Callable) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with _deferred_signals():  # the temporary is recorded as soon as it exists
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            tmps[path] = tmp
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "w", newline="") as f:
            writer(f)

    try:
        for path, writer in writers.items():
            stage(Path(path), writer)
        if manifest is not None:
            manifest = Path(manifest)
            files = {_relative(p, manifest.parent): _sha256(Path(t)) for p, t in tmps.items()}
            doc = {**(meta or {}), "files": files}
            stage(manifest, lambda f: f.write(json.dumps(doc, indent=indent) + "\n"))
        check_interrupted()
        # signals wait from before the locks are taken until they are released:
        # a lock file is never left behind, and the set is replaced whole
        with _deferred_signals(), output_locks(list(tmps)):
            for path, tmp in list(tmps.items()):
                os.replace(tmp, path)
                del tmps[path]
    except BaseException:
        with _deferred_signals():
            for tmp in tmps.values():
                Path(tmp).unlink(missing_ok=True)
        raise


def lock_path(path: str | Path) -> Path:
    """The lock file that guards replacing ``path``: ``.<name>.lock`` beside it."""
    path = Path(path)
    return path.parent / f".{path.name}.lock"


@contextlib.contextmanager
def output_locks(paths: Iterable[str | Path]) -> Iterator[None]:
    """Hold an exclusive advisory lock (``flock``) on each of ``paths`` while
    the block runs.

    Each lock is the file :func:`lock_path` beside its target, taken in sorted
    order (two writers of overlapping sets cannot deadlock) and removed on
    release, so none is left behind.  A lock file removed by its holder while
    this process waited for it is opened afresh.  Without ``fcntl`` (not a
    POSIX system) the block runs unlocked.
    """
    held: list[tuple[Path, int]] = []
    try:
        if fcntl is not None:
            for target in sorted({Path(p).resolve() for p in paths}):
                held.append((lock_path(target), _lock(lock_path(target))))
        yield
    finally:
        with _deferred_signals():
            for lock, fd in reversed(held):
                lock.unlink(missing_ok=True)  # still holding it: nobody else has it open
                os.close(fd)


def _lock(lock: Path) -> int:
    """Open and ``flock`` ``lock``; its descriptor once the lock is held on the
    file that is at that path (not one its last holder removed)."""
    while True:
        with _deferred_signals():  # the descriptor is not lost to a signal
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            st = os.fstat(fd)
            try:
                now = os.stat(lock)
            except FileNotFoundError:
                now = None
            if now is not None and (now.st_ino, now.st_dev) == (st.st_ino, st.st_dev):
                return fd
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)


@contextlib.contextmanager
def _deferred_signals() -> Iterator[None]:
    """Hold back the stop signals while the block runs (they are delivered
    when it ends).  A no-op off the main thread's reach or without
    ``pthread_sigmask``."""
    mask = getattr(signal, "pthread_sigmask", None)
    if mask is None:
        yield
        return
    old = mask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        mask(signal.SIG_SETMASK, old)


#: Stop signals the command line received (:func:`install_signal_handlers`).
_STOPPED: list[int] = []


def install_signal_handlers() -> None:
    """Turn SIGTERM and SIGHUP into :class:`Interrupted` and Ctrl-C into
    :class:`KeyboardInterrupt`, so that a process manager stopping regctl
    runs the same clean-up as Ctrl-C: temporary files and folders removed, the
    earlier outputs left as they were.  A second signal during that clean-up
    is ignored.  Each signal is also recorded for :func:`check_interrupted`:
    an exception raised while CasADi is calling back into Python (building
    the model, the trim) is dropped by CasADi, and the command would go on.
    A signal the process was started ignoring (``nohup``: SIGHUP) stays
    ignored.  Call from the main thread (the command line does)."""

    def handler(signum: int, frame) -> None:  # noqa: ARG001 - signal's signature
        if _STOPPED:
            return
        _STOPPED.append(signum)
        raise KeyboardInterrupt if signum == signal.SIGINT else Interrupted(signum)

    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        # a signal the caller ignores stays ignored: `nohup` ignores SIGHUP, a
        # shell's background job SIGINT
        if sig is not None and signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, handler)


def check_interrupted() -> None:
    """Raise again a stop signal received earlier whose exception was
    swallowed on the way (see :func:`install_signal_handlers`): called before
    outputs are written and between a long command's steps."""
    if _STOPPED:
        sig = _STOPPED[0]
        raise KeyboardInterrupt if sig == signal.SIGINT else Interrupted(sig)


def _relative(path: Path, folder: Path) -> str:
    try:
        return Path(os.path.relpath(Path(path).resolve(), Path(folder).resolve())).as_posix()
    except ValueError:  # another drive
        return Path(path).name


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------
# What regctl may replace (issue 22): only its own outputs, never an input.
# --------------------------------------------------------------------------
#: How many leading characters of a text file are searched for regctl's header.
_HEADER_CHARS = 400


def _regctl_document(path: Path) -> dict | None:
    """The JSON object at ``path`` if it carries regctl's marker (a ``format``
    starting with ``regctl`` or a ``regctl_version`` key), else None."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict):
        return None
    fmt = doc.get("format")
    if (isinstance(fmt, str) and fmt.startswith("regctl")) or "regctl_version" in doc:
        return doc
    return None


def regctl_ownership(path: str | Path, manifest: str | Path | None = None) -> str | None:
    """``None`` if the existing file ``path`` is one regctl wrote, else why not.

    The rule (docs/reliability.md):

    1. a JSON file (``.json``) is regctl's if it is an object carrying
       regctl's marker: a ``format`` starting with ``regctl`` or a
       ``regctl_version`` key;
    2. any other file is regctl's if the regctl JSON ``manifest`` written with
       it (a CSV's sidecar, an export's manifest) records it in ``files`` with
       the sha256 it still has (changed since: a user's edit, not replaced);
       a sidecar of an older regctl, without ``files``, vouches for its data
       file by being there;
    3. failing that, a text file whose first lines carry the header regctl
       writes into generated code (``regctl <version>:``) is regctl's.
    """
    p = Path(path)
    if p.suffix.lower() == ".json":
        if _regctl_document(p) is not None:
            return None
        return ("it is not a JSON document regctl wrote (no 'regctl_version' key or regctl "
                "'format')")
    if manifest is not None and Path(manifest).is_file():
        doc = _regctl_document(Path(manifest))
        if doc is not None:
            files = doc.get("files")
            if not isinstance(files, dict):
                return None  # an older regctl's sidecar: it was written with the file
            rel = _relative(p, Path(manifest).parent)
            if rel in files:
                if files[rel] == _sha256(p):
                    return None
                return (f"it changed since regctl wrote it (its sha256 differs from the one "
                        f"{manifest} records)")
    try:
        with open(p, encoding="utf-8", errors="replace") as f:
            head = f.read(_HEADER_CHARS)
    except OSError as err:
        return f"it cannot be read ({err.strerror})"
    if re.search(r"^\W{0,4}regctl \d+\.\d+\S*: ", head, re.MULTILINE):
        return None
    why = "regctl did not write it"
    if manifest is not None:
        why += f" (no regctl file {Path(manifest).name} beside it records it)"
    return why


def check_outputs(outputs: Iterable[str | Path], inputs: Iterable[str | Path | None], *,
                  option: str = "--out", manifest: str | Path | None = None) -> None:
    """Refuse to write ``outputs`` over an input of the command or over an
    existing file regctl did not write (:func:`regctl_ownership`).

    Raises
    ------
    OutputExistsError
        Naming the output, what it would have replaced and why that is refused.
    """
    ins = [Path(i) for i in inputs if i]
    for out in map(Path, outputs):
        for src in ins:
            if src.exists() and (out.resolve() == src.resolve() or _same(out, src)):
                raise OutputExistsError(
                    f"{option} {out}: would overwrite the input file {src} of this command; "
                    "choose another output name")
        if out.is_symlink() or out.exists():
            if out.is_dir():
                raise OutputExistsError(f"{option} {out}: is a folder; expected a file name")
            why = regctl_ownership(out, manifest)
            if why is not None:
                raise OutputExistsError(
                    f"{option} {out}: exists and {why}; regctl replaces only files it wrote: "
                    "choose another output name, or move that file away")


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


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
