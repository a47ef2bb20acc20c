"""Fixed-step integration of the press model, compiled to C.

Scheme
------
Classical fourth-order Runge-Kutta with a fixed step ``h`` and the
stick-slip mode of every nip frozen over a step and updated at its end
(:meth:`regctl.model.PressModel.mode_update`).  ``m`` steps make one *record*
interval with the exogenous input held (zero-order hold); the history of the
outputs the registration error needs is kept at record ends.

Why RK4 and not an implicit scheme: the stiff part of this press is the
shaft/gearbox torsion (about 110 Hz, |lambda| ~ 700 1/s), three orders above
the web dynamics.  RK4 is stable for |lambda h| < 2.78; the step is chosen
from the spectral radius of the exact Jacobian at the operating point
(``h <= 2 / rho(df/dx)``), which keeps it at 2 ms on the default press, and
its fourth-order accuracy is what the registration integrals need.  The
friction model is a stick-slip state machine, not a tanh regularisation, so
it adds no stiffness.  The convergence order and the cost are checked in
``tests/test_integrator.py`` and ``benchmarks/bench_simulate.py``.

Speed
-----
The step is generated as C by CasADi and compiled with the system C compiler
once per model *structure* (parameters are inputs), cached under
``$REGCTL_CACHE`` (default ``~/.cache/regctl``).  Chunks of many records run
in one call (``Function.mapaccum``), so Python is touched once per chunk.
Without a C compiler the same functions run in CasADi's virtual machine,
about 5x slower.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import CompileError
from .model import PressModel, structure_key

#: Chunk lengths (in records) compiled for every model; any run is a sum of them.
CHUNK_SIZES = (200, 20, 5, 1)

#: Outputs recorded at every record end (names of ``PressModel.alg``).
_RECORD_PREFIXES = ("T", "eps", "V", "om_p", "arc", "S", "L", "Ldown", "dl", "ddl",
                    "Ic", "epsC", "Mt", "Anom", "Vnom", "th_p", "stuck", "dv", "tau_m", "FN",
                    "vp3", "vp4",
                    # cooling rollers (issue 26; absent from presses without them)
                    "Td", "epsd", "epsE", "Vc", "tauc")

_CODEGEN_VERSION = "4"

#: -fno-math-errno lets the compiler inline sqrt (it only drops errno
#: updates, results are unchanged); no -ffast-math: IEEE semantics and NaN
#: detection are kept.
CFLAGS = ("-O2", "-fno-math-errno")


def cache_dir() -> Path:
    """Folder of compiled simulator libraries."""
    root = os.environ.get("REGCTL_CACHE") or str(Path.home() / ".cache" / "regctl")
    path = Path(root)
    path.mkdir(parents=True, exist_ok=True)
    return path


@dataclass
class CompiledModel:
    """The compiled step functions of one model structure.

    Attributes
    ----------
    model : PressModel
    substeps : int
        RK4 steps per record.
    record_names : list[str]
        Names of the recorded output rows.
    chunks : dict[int, casadi.Function]
        ``chunk_M(x0, W[nw x M], p, h) -> (x_end, Y[ny x M])``.
    output : casadi.Function
        ``(x, w, p) -> y`` for the recorded outputs at one instant.
    compiled : bool
        True when running generated C, False in CasADi's virtual machine.
    """

    model: PressModel
    substeps: int
    record_names: list[str]
    chunks: dict[int, ca.Function]
    output: ca.Function
    compiled: bool

    def run(self, x0: np.ndarray, WT: np.ndarray, p: np.ndarray, h: float,
            YT: np.ndarray) -> np.ndarray:
        """Advance ``len(WT)`` records from ``x0``.

        Parameters
        ----------
        x0 : array (n_states,)
        WT : array (n_records, n_inputs), C-contiguous
            Input held over each record (row i for record i).
        p : array (n_params,)
        h : float
            RK4 step [s].
        YT : array (n_records, n_outputs), C-contiguous
            Filled with the recorded outputs at each record end.

        Returns
        -------
        numpy.ndarray
            The state at the end.
        """
        n = WT.shape[0]
        if not (WT.flags.c_contiguous and YT.flags.c_contiguous):
            raise ValueError("WT and YT must be C-contiguous")
        x = np.array(x0, dtype=float)
        xe = np.empty_like(x)
        p = np.ascontiguousarray(p, dtype=float)
        hv = np.array([h], dtype=float)
        i = 0
        for size in CHUNK_SIZES:
            buf, ev = self._buffers[size]
            while n - i >= size:
                # zero-copy call: column-major W (n_inputs x size) is the
                # row block WT[i:i+size]; likewise the outputs
                buf.set_arg(0, memoryview(x))
                buf.set_arg(1, memoryview(WT[i:i + size]))
                buf.set_arg(2, memoryview(p))
                buf.set_arg(3, memoryview(hv))
                buf.set_res(0, memoryview(xe))
                buf.set_res(1, memoryview(YT[i:i + size]))
                ev()
                x, xe = xe, x
                i += size
        return x

    def __post_init__(self) -> None:
        self._buffers = {s: self.chunks[s].buffer() for s in CHUNK_SIZES}


def _record_names(model: PressModel) -> list[str]:
    names = []
    for name in model.output_names:
        stem = name.rstrip("0123456789")
        if stem in _RECORD_PREFIXES:
            names.append(name)
    return names


def _build_functions(model: PressModel, substeps: int) -> list[ca.Function]:
    x, w, p = model.x, model.w, model.p
    h = ca.SX.sym("h")
    f = model.rhs_function
    k1 = f(x, w, p)
    k2 = f(x + h / 2 * k1, w, p)
    k3 = f(x + h / 2 * k2, w, p)
    k4 = f(x + h * k3, w, p)
    x_rk = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("regctl_step", [x, w, p, h], [model.mode_update(x_rk, x)])
    names = _record_names(model)
    y = ca.vertcat(*[model.alg[n] for n in names])
    out = ca.Function("regctl_out", [x, w, p], [y])

    xm = ca.MX.sym("x", x.shape[0])
    wm = ca.MX.sym("w", w.shape[0])
    pm = ca.MX.sym("p", p.shape[0])
    hm = ca.MX.sym("h")
    xe = xm
    for _ in range(substeps):
        xe = step(xe, wm, pm, hm)
    record = ca.Function("regctl_record", [xm, wm, pm, hm], [xe, out(xe, wm, pm)])
    funs = []
    for size in CHUNK_SIZES:
        acc = record.mapaccum(f"regctl_acc{size}", size)
        X0 = ca.MX.sym("x0", x.shape[0])
        Wm = ca.MX.sym("W", w.shape[0], size)
        Pm = ca.MX.sym("p", p.shape[0])
        Hm = ca.MX.sym("h")
        Xs, Ys = acc(X0, Wm, ca.repmat(Pm, 1, size), ca.repmat(Hm, 1, size))
        funs.append(ca.Function(f"regctl_chunk{size}", [X0, Wm, Pm, Hm],
                                [Xs[:, size - 1], Ys]))
    funs.append(ca.Function("regctl_output", [x, w, p], [y]))
    return funs


def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def compile_model(model: PressModel, substeps: int, *, use_c: bool = True,
                  verbose: bool = False) -> CompiledModel:
    """Generate, compile (or load from cache) the step functions of ``model``."""
    names = _record_names(model)
    # The generated code depends on the structure, the equations (source of
    # model.py and this file) and CasADi; parameter values are inputs.
    here = Path(__file__).parent
    code = (here / "model.py").read_bytes() + (here / "integrator.py").read_bytes()
    key_src = repr((structure_key(model.plant), substeps, CHUNK_SIZES, _CODEGEN_VERSION, CFLAGS,
                    ca.__version__, names, model.P.names, hashlib.sha256(code).hexdigest()))
    key = hashlib.sha256(key_src.encode()).hexdigest()[:20]
    cc = _compiler() if use_c else None
    if cc is not None:
        lib = cache_dir() / f"press_{key}.so"
        if not lib.exists():
            funs = _build_functions(model, substeps)
            _compile(funs, lib, cc, verbose)
        chunks = {s: ca.external(f"regctl_chunk{s}", str(lib)) for s in CHUNK_SIZES}
        out = ca.external("regctl_output", str(lib))
        return CompiledModel(model, substeps, names, chunks, out, True)
    funs = _build_functions(model, substeps)
    chunks = {s: f for s, f in zip(CHUNK_SIZES, funs[:-1], strict=True)}
    return CompiledModel(model, substeps, names, chunks, funs[-1], False)


def _compile(funs: list[ca.Function], lib: Path, cc: str, verbose: bool) -> None:
    with tempfile.TemporaryDirectory(prefix="regctl_cg_") as tmp:
        cg = ca.CodeGenerator("regctl_press.c", {"with_header": False})
        for fun in funs:
            cg.add(fun)
        cg.generate(tmp + os.sep)
        src = Path(tmp) / "regctl_press.c"
        tmp_lib = Path(tmp) / lib.name
        cmd = [cc, *CFLAGS, "-shared", "-fPIC", "-o", str(tmp_lib), str(src), "-lm"]
        if verbose:
            print("compiling simulator:", " ".join(cmd), file=sys.stderr)
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise CompileError(
                f"compiling the generated simulator with {cc} failed:\n{proc.stderr[-2000:]}\n"
                "install a C compiler (gcc) or set CC; regctl can also run uncompiled "
                "(slower) with REGCTL_NO_CC=1"
            )
        # atomic publish into the cache (another process may race us)
        final_tmp = lib.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(tmp_lib, final_tmp)
        os.replace(final_tmp, lib)
