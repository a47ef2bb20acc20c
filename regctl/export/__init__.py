"""Export of designed controllers to IEC 61131-3 Structured Text and C99.

A gains file's run-time controller is lowered once into a language-neutral
:class:`~regctl.export.ir.Program` (:mod:`~regctl.export.lower_siso`,
:mod:`~regctl.export.lower_coupled`), from which :mod:`~regctl.export.st`
and :mod:`~regctl.export.c` write the code; the MPC's QPs are OSQP's own
generated C (:mod:`~regctl.export.osqp_c`).  :func:`export` is what
``regctl export`` calls.

Supported strategy/format pairs: :data:`SUPPORTED`.  Not exported:

* the MPC in Structured Text: its QP is solved by OSQP, whose C a PLC
  runtime can link (the C export) but which has no Structured Text
  implementation;
* designs with a ramp plan (``ramp_plan = true``): on each ramp the drive
  announces, the runtime linearises the nonlinear plant along the ramp and
  solves a linear programme (HiGHS) on it; neither exists on a drive.
"""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .. import __version__
from ..errors import RegctlError
from ..fileio import atomic_write_many, check_outputs
from ..plant import Plant
from .common import CALL_PERIOD
from .ir import Program

FORMATS = ("st", "c")
#: (strategy, format) pairs that can be exported
SUPPORTED = (("pid", "st"), ("pid", "c"), ("smith", "st"), ("smith", "c"),
             ("pid_resonant", "st"), ("pid_resonant", "c"),
             ("lqr", "st"), ("lqr", "c"), ("mpc", "c"))


class ExportError(RegctlError, ValueError):
    """The gains cannot be exported in the format asked for."""


def supported_pairs() -> str:
    return ", ".join(f"{s}/{f}" for s, f in SUPPORTED)


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export` wrote: the program and the files (``sources`` are
    the C files to compile, ``include`` the include directories)."""

    program: Program
    files: tuple[Path, ...]
    sources: tuple[Path, ...] = ()
    vendor_sources: tuple[Path, ...] = ()
    include: tuple[Path, ...] = ()
    other_plant: str = ""  #: what differs from the plant the gains were designed on


def program_name(doc: dict) -> str:
    base = re.sub(r"[^0-9A-Za-z]+", "_", str(doc.get("design") or doc.get("strategy"))).strip("_")
    return f"regctl_{base.lower() or 'controller'}"


def _header(doc: dict, plant: Plant, fmt: str, source: str, digest: str,
            other_plant: str = "") -> list[str]:
    sch = doc["schedule"]
    speeds = ", ".join(f"{float(e['speed']):g}" for e in sch)
    repeats = ", ".join(f"{float(e['sample_time_s']):.4g}" for e in sch)
    N = plant.n_units
    lines = [
        f"regctl {__version__}: {doc['strategy']} controller '{doc.get('design', '')}' "
        f"({doc.get('description', '')})",
        f"exported from {Path(source).name} for press {doc.get('plant', plant.name)}, "
        f"{N} units: commands u_2..u_{N}",
        f"gains file: {source}",
        f"gains sha256: {digest}",
        f"grid speeds [m/s]: {speeds}; print repeat at them [s]: {repeats}",
        f"call every {CALL_PERIOD:g} s (the runtime's sample_time); the first call with "
        "reset = TRUE",
        "units: SI throughout: m (register errors, commands), s, N (tensions), m/s (speeds)",
        "does what the Python runtime of regctl.design does: the same arithmetic in the "
        "same order; see docs/export.md",
    ]
    if doc["strategy"] in ("pid", "smith"):
        lines.append("one update per register mark of each colour; gains interpolated "
                     "linearly between grid speeds (clamped at the ends)")
    else:
        lines.append("one update per print repeat (when the marks of a repeat are in); the "
                     "grid design nearest the measured line speed")
    if fmt == "c":
        lines.append("C99, no allocation: the caller owns the state, input and output structs")
    if other_plant:
        lines.append(f"WARNING: exported with --allow-other-plant: {other_plant}")
    # nothing a user wrote (a path, a description) may end the comment
    return [ln.replace("*/", "* /").replace("\n", " ") for ln in lines]


def lower(doc: dict, plant: Plant, *, name: str | None = None, fmt: str = "c",
          source: str = "gains", digest: str = "", osqp_settings: dict | None = None,
          other_plant: str = "") -> Program:
    """The :class:`Program` of a (validated) gains document.

    Raises
    ------
    ExportError
        The strategy/format pair is not supported, or the document has a
        ramp plan.
    """
    from .lower_coupled import lower_lqr, lower_mpc
    from .lower_resonant import lower_pid_resonant
    from .lower_siso import UnsupportedGains, lower_pid, lower_smith

    strategy = doc.get("strategy")
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if (strategy, fmt) not in SUPPORTED:
        why = ""
        if strategy == "mpc" and fmt == "st":
            why = (" (the MPC's QP is solved by OSQP, which has no Structured Text "
                   "implementation: export --format c and link the C into the PLC runtime)")
        raise ExportError(f"{source}: strategy {strategy!r} cannot be exported as {fmt!r}"
                          f"{why}; the pairs that exist are {supported_pairs()}")
    if doc.get("ramp_plan") is not None:
        raise ExportError(
            f"{source}: design {doc.get('design')!r} has a ramp plan (ramp_plan): on each "
            "ramp the runtime linearises the nonlinear press along it and solves a linear "
            "programme (HiGHS), which a drive cannot run; export the same design without "
            f"ramp_plan. The pairs that exist are {supported_pairs()}, without a ramp plan")
    if doc.get("decoupling") is not None:
        raise ExportError(
            f"{source}: design {doc.get('design')!r} has decoupling filters (decoupling), "
            "which the exporters do not write yet (regctl.design.decouple: an FIR filter of "
            "the upstream compensator's command per loop); export the same design without "
            f"decouple. The pairs that exist are {supported_pairs()}")
    if doc.get("crank_ff") is not None:
        raise ExportError(
            f"{source}: design {doc.get('design')!r} has crank-synchronous feed-forward "
            "(crank_ff), which the exporters do not write yet (regctl.design.crankff: two "
            "weights per harmonic and loop, adapted by normalised LMS on the marks); export "
            f"the same design without crank_ff. The pairs that exist are {supported_pairs()}")
    name = name or program_name(doc)
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,40}", name):
        raise ExportError(f"--name {name!r}: expected a letter, then letters, digits or _ "
                          "(at most 41 characters)")
    header = _header(doc, plant, fmt, source, digest, other_plant)
    fn = {"pid": lower_pid, "smith": lower_smith, "lqr": lower_lqr,
          "pid_resonant": lower_pid_resonant}.get(strategy)
    try:
        if strategy == "mpc":
            return lower_mpc(doc, plant, name, header, settings=osqp_settings)
        return fn(doc, plant, name, header)
    except UnsupportedGains as err:
        raise ExportError(f"{source}: {err}") from err


def validated_gains(path: str | Path, plant: Plant, *, allow_other_plant: bool = False):
    """Read a gains file, check it in full and build its Python runtime on
    ``plant``, exactly as ``regctl simulate --controller`` does (a file it
    refuses is refused here); returns the
    :class:`~regctl.design.gainsfile.GainsFile`."""
    from ..design import strategies  # noqa: F401 - registers the strategies
    from ..design.engine import build_controller
    from ..design.gainsfile import read_gains

    gf = read_gains(path, plant, allow_other_plant=allow_other_plant)
    build_controller(gf.doc, plant, str(path))  # refuses what simulate --controller refuses
    return gf


def export(path: str | Path, plant: Plant, fmt: str, out: str | Path, *,
           name: str | None = None, osqp_settings: dict | None = None,
           allow_other_plant: bool = False) -> ExportResult:
    """``regctl export GAINS.json --format st|c --out DIR``.

    Writes ``<name>.st`` (Structured Text) or ``<name>.h`` and ``<name>.c``
    (C99; for the MPC also ``osqp/``, OSQP's generated solver) into ``out``,
    all or none (atomically).  The files' header names the gains file and its
    sha256, and says so when it was designed on another plant
    (``allow_other_plant``).
    """
    from .c import emit_c
    from .st import emit_st

    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    gf = validated_gains(path, plant, allow_other_plant=allow_other_plant)
    doc, digest = gf.doc, gf.sha256
    prog = lower(doc, plant, name=name, fmt=fmt, source=str(path), digest=digest,
                 osqp_settings=osqp_settings, other_plant=gf.other_plant)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out}: exists and is not a directory")
    texts: dict[Path, str] = {}
    vendor: list[Path] = []
    include: list[Path] = []
    if fmt == "st":
        texts[out / f"{prog.name}.st"] = emit_st(prog)
    else:
        externs = {}
        if prog.externs():
            from .osqp_c import OSQP_DIR, OSQPExtern

            ext = OSQPExtern(prog)
            externs["osqp_solve"] = ext
            with tempfile.TemporaryDirectory() as tmp:
                ext.generate(Path(tmp))
                for f in sorted((Path(tmp) / OSQP_DIR).rglob("*")):
                    if f.is_file():
                        texts[out / f.relative_to(tmp)] = f.read_text()
            vendor = sorted(p for p in texts if p.suffix == ".c")
            include = ext.include_dirs(out)
        h, c = emit_c(prog, externs)
        texts[out / f"{prog.name}.h"] = h
        texts[out / f"{prog.name}.c"] = c
    # a manifest beside the files records them (sha256) and the gains file they
    # came from: an existing file is replaced only if a manifest of regctl's
    # records it unchanged (or it carries regctl's header)
    manifest = out / f".{prog.name}.regctl-export.json"
    check_outputs([*texts, manifest], [path, plant.source], manifest=manifest)
    meta = {"format": "regctl-export-1", "regctl_version": __version__, "program": prog.name,
            "language": fmt, "gains_file": gf.record(plant)}
    atomic_write_many({p: (lambda f, t=t: f.write(t)) for p, t in texts.items()},
                      manifest=manifest, meta=meta)
    sources = (out / f"{prog.name}.c",) if fmt == "c" else ()
    return ExportResult(prog, tuple(texts), sources, tuple(vendor), tuple(include),
                        gf.other_plant)
