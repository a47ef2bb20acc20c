"""Run exported C inside regctl: compile it with the system C compiler and
drive it through ctypes as a :class:`regctl.controller.Controller`.

This is how the exported code is checked against the Python runtime (the
tests drive the nonlinear simulator with it), and how a user can simulate
the very code a drive will run (``CompiledController`` in
``Simulator.run(controller=...)``).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..controller import Observation
from ..errors import RegctlError
from .ir import Program

#: Flags the exported controller's C is compiled with (and must compile cleanly under)
CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC")
#: Flags for OSQP's generated C: -Wall -Werror less the two warnings OSQP
#: 1.1's own sources raise (unused static helpers in csc_utils.c and kkt.c,
#: an unparenthesised && within || in auxil.c's settings check); its
#: workspaces also leave struct fields to their zero default, which -Wextra
#: reports
VENDOR_CFLAGS = ("-std=c99", "-Wall", "-Werror", "-Wno-parentheses", "-Wno-unused-function",
                 "-O2", "-fPIC")

_CT = {"real": ctypes.c_double, "int": ctypes.c_int, "bool": ctypes.c_int}


class CompileError(RegctlError):
    """The C compiler rejected the exported code (or there is none)."""


def compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc:
        raise CompileError("no C compiler found (gcc or cc on PATH, or $CC)")
    return cc


def compile_shared(sources: Sequence[Path], out: Path, *, include: Sequence[Path] = (),
                   vendor: Sequence[Path] = (), workdir: Path | None = None) -> Path:
    """Compile ``sources`` (flags :data:`CFLAGS`) and ``vendor`` sources
    (:data:`VENDOR_CFLAGS`) into the shared library ``out``; raises
    :class:`CompileError` with the compiler's messages."""
    cc = compiler()
    inc = [f"-I{p}" for p in include]
    work = Path(workdir or Path(out).parent / f".{Path(out).name}.obj")
    work.mkdir(parents=True, exist_ok=True)
    objs = []
    for k, (src, flags) in enumerate([*((s, CFLAGS) for s in sources),
                                      *((s, VENDOR_CFLAGS) for s in vendor)]):
        obj = work / f"{k:03d}_{Path(src).stem}.o"
        _run([cc, *flags, *inc, "-c", str(src), "-o", str(obj)])
        objs.append(str(obj))
    _run([cc, "-shared", "-o", str(out), *objs, "-lm"])
    return Path(out)


def _run(cmd: list[str]) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise CompileError(f"{' '.join(cmd)} failed:\n{res.stderr[-4000:]}")


def _ctype(v):
    t = _CT[v.type]
    for d in reversed(v.shape):
        t = t * d
    return t


def struct_for(prog: Program, kind: str) -> type[ctypes.Structure]:
    """The ctypes image of ``<name>_in`` / ``_out`` / ``_state``."""
    fields = [(v.name, _ctype(v)) for v in prog.of_kind(kind)]
    return type(f"{prog.name}_{kind}", (ctypes.Structure,), {"_fields_": fields})


class CompiledController:
    """A compiled exported controller as a :class:`~regctl.controller.Controller`.

    Parameters
    ----------
    library : str or Path
        The shared library built from the exported C (:func:`compile_shared`).
    program : Program
        The description it was emitted from (the struct layouts).

    Attributes
    ----------
    out : ctypes.Structure
        The outputs of the last call (``u`` and, for the MPC, the solver status).
    """

    def __init__(self, library: str | Path, program: Program):
        self.p = program
        self.lib = ctypes.CDLL(str(Path(library).resolve()))
        self._In, self._Out, self._State = (struct_for(program, k)
                                            for k in ("input", "output", "state"))
        self._fn = getattr(self.lib, f"{program.name}_step")
        self._fn.restype = None
        self._fn.argtypes = [ctypes.POINTER(self._State), ctypes.POINTER(self._In),
                             ctypes.POINTER(self._Out)]
        self.sample_time = program.sample_time
        self.m = program.n_commands
        self.state = self._State()
        self.inp = self._In()
        self.out = self._Out()

    def reset(self, n_units: int, speed: float) -> None:
        if n_units != self.m + 1:
            raise ValueError(f"controller exported for {self.m + 1} units, press has {n_units}")
        self.inp.reset = 1
        self.inp.reset_speed = float(speed)

    def step(self, obs: Observation) -> np.ndarray:
        i = self.inp
        i.t_now = float(obs.t)
        valid = [0] * self.m
        for unit, tm, e in zip(obs.mark_unit, obs.mark_time, obs.mark_error, strict=True):
            c = int(unit) - 2
            if valid[c]:
                raise ValueError(f"two marks of colour {unit} within one call at t = {obs.t}: "
                                 "the exported interface holds one per colour and call")
            valid[c] = 1
            i.mark_time[c], i.mark_error[c] = float(tm), float(e)
        for c in range(self.m):
            i.mark_valid[c] = valid[c]
        for k, T in enumerate(np.asarray(obs.tensions, float)):
            i.tension[k] = T
        i.line_speed = float(obs.line_speed)
        ref = float(obs.speed_reference)
        i.speed_reference_valid = int(np.isfinite(ref))
        i.speed_reference = ref if np.isfinite(ref) else 0.0
        tgt, rate = float(obs.speed_target), float(obs.speed_rate)
        i.speed_ramp_valid = int(np.isfinite(tgt) and np.isfinite(rate))
        i.speed_target = tgt if np.isfinite(tgt) else 0.0
        i.speed_rate = rate if np.isfinite(rate) else 0.0
        self._fn(ctypes.byref(self.state), ctypes.byref(i), ctypes.byref(self.out))
        i.reset = 0
        return np.array(self.out.u[:], dtype=float)
