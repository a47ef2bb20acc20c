"""The MPC's QP in C: OSQP's own code generation, one workspace per grid speed.

Each grid speed's condensed QP is the runtime's
:class:`regctl.design.mpc.MPCProblem`, set up (scaled, factorised) by the
OSQP Python interface exactly as the runtime sets it up, and written by
``OSQP.codegen`` (embedded mode 2, ``parameters='matrices'``: the mode that
keeps OSQP's adaptive rho, which the runtime's settings use; mode 1 has no
rho update and would iterate differently) into ``osqp/``: OSQP's sources and
a ``<prefix>workspace.c`` per grid speed holding that solver's data, settings
and warm-start state in static storage (no allocation).  A repeat then costs
``osqp_update_data_vec`` and ``osqp_solve``, as the runtime's
``solver.update`` and ``solver.solve`` do.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from .ir import Program, Ref

#: Folder, beside the controller's files, holding OSQP's generated C
OSQP_DIR = "osqp"


def prefix(prog: Program, j: int) -> str:
    return f"{prog.name}_qp{j}_"


class OSQPExtern:
    """C implementation of ``Extern('osqp_solve', (j, q, l, u, x, status, iter, nz))``:
    the QP of grid design ``j`` with linear cost ``q`` and bounds ``l``, ``u``;
    its solution into ``x`` (``nz[j]`` variables), OSQP's status value and
    iterations into ``status`` and ``iter``."""

    def __init__(self, prog: Program):
        self.prog = prog
        self.problems = prog.extern["osqp"]["problems"]

    def fields(self, kind: str) -> list[str]:
        return []

    def includes(self) -> list[str]:
        return ['#include "osqp.h"', *(f'#include "{prefix(self.prog, j)}workspace.h"'
                                       for j in range(len(self.problems)))]

    def definitions(self, em) -> list[str]:
        return []

    def call(self, em, stmt) -> list[str]:
        jd, q, lo, hi, x, status, iters, nzj = (em.ref(Ref(a)) for a in stmt.args)
        lines = ["{", "    OSQPSolver *qp_solver = 0;", "    int qp_k;",
                 f"    switch ({jd}) {{"]
        for j in range(len(self.problems)):
            lines.append(f"    case {j}: qp_solver = &{prefix(self.prog, j)}solver; break;")
        lines += ["    default: break;", "    }",
                  f"    {status} = -1000;  /* no solver: counted as a failure */",
                  f"    {iters} = 0;",
                  "    if (qp_solver) {",
                  "        /* the runtime's solver.update(q=, l=, u=) and solve() */",
                  f"        osqp_update_data_vec(qp_solver, {q}, {lo}, {hi});",
                  "        osqp_solve(qp_solver);",
                  f"        {status} = (int)qp_solver->info->status_val;",
                  f"        {iters} = (int)qp_solver->info->iter;",
                  f"        for (qp_k = 0; qp_k < {nzj}[{jd}]; qp_k++) "
                  f"{x}[qp_k] = qp_solver->solution->x[qp_k];",
                  "    }", "}"]
        return lines

    def generate(self, folder: Path) -> list[Path]:
        """Write OSQP's C for every grid QP into ``folder/osqp``; returns the
        sources to compile besides the controller's."""
        out = Path(folder) / OSQP_DIR
        for j, prob in enumerate(self.problems):
            prob.solver.codegen(str(out), parameters="matrices", prefix=prefix(self.prog, j),
                                extension_name=None, force_rewrite=True)
        for extra in ("emosqp.c", "Makefile"):  # a sample main() and its build
            (out / extra).unlink(missing_ok=True)
        return self.sources(folder)

    def sources(self, folder: Path) -> list[Path]:
        out = Path(folder) / OSQP_DIR
        return [*sorted((out / "src").glob("*.c")),
                *(out / f"{prefix(self.prog, j)}workspace.c" for j in range(len(self.problems)))]

    @staticmethod
    def include_dirs(folder: Path) -> list[Path]:
        out = Path(folder) / OSQP_DIR
        return [out / "inc" / "public", out / "inc" / "private", out]


def copy_tree(src: Path, dst: Path) -> None:
    shutil.copytree(src, dst, dirs_exist_ok=True)
