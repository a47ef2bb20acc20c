"""C99 emitter: one header and one source per controller, no allocation.

The header declares three structs, ``<name>_in`` (the inputs), ``<name>_out``
(the commands and status) and ``<name>_state`` (everything the controller
keeps between calls, fixed-size arrays), and one function::

    void <name>_step(<name>_state *s, const <name>_in *in, <name>_out *out);

The caller owns all three (static storage on a drive); the constant data
(gains, matrices) are ``static const`` arrays in the source.
"""

from __future__ import annotations

import numpy as np

from .ir import (
    BOOL,
    INT,
    Assign,
    Bin,
    Call,
    Cmp,
    Comment,
    Extern,
    For,
    If,
    Logic,
    Neg,
    Num,
    Program,
    Ref,
    Select,
)

CTYPE = {"real": "double", "int": "int", "bool": "int"}
_CMP = {"<": "<", "<=": "<=", ">": ">", ">=": ">=", "=": "==", "<>": "!="}


def real_literal(v: float) -> str:
    v = float(v)
    if not np.isfinite(v):
        raise ValueError(f"a non-finite constant ({v}) cannot be exported")
    s = repr(v)
    if "e" not in s and "." not in s:
        s += ".0"
    return s


#: C images of regctl.export.ir.HELPERS (Python's max/min, numpy.clip)
C_HELPERS = {
    "max": ["/* Python's max(a, b): b if b > a else a */",
            "static double rc_max(double a, double b) { return b > a ? b : a; }"],
    "min": ["/* Python's min(a, b): b if b < a else a */",
            "static double rc_min(double a, double b) { return b < a ? b : a; }"],
    "clip": ["/* numpy.clip: NaN in x or in a bound gives NaN */",
             "static double rc_clip(double x, double lo, double hi)",
             "{",
             "    if (lo != lo || hi != hi) return lo + hi;",
             "    return x < lo ? lo : (x > hi ? hi : x);",
             "}"],
}


class CEmitter:
    def __init__(self, prog: Program, externs: dict | None = None):
        self.p = prog
        self.sym = prog.symbols()
        self.externs = externs or {}

    # -------------------------------------------------------- expressions
    def ref(self, r: Ref) -> str:
        _, _, kind = self.sym[r.name]
        base = {"input": f"inp->{r.name}", "output": f"outp->{r.name}",
                "state": f"st->{r.name}"}.get(kind, r.name)
        return base + "".join(f"[{self.expr(i)}]" for i in r.index)

    def expr(self, e) -> str:
        if isinstance(e, Num):
            if e.type == BOOL:
                return "1" if e.value else "0"
            if e.type == INT:
                return str(int(e.value))
            s = real_literal(e.value)
            return f"({s})" if s.startswith("-") else s
        if isinstance(e, Ref):
            return self.ref(e)
        if isinstance(e, Bin):
            return f"({self.expr(e.a)} {e.op} {self.expr(e.b)})"
        if isinstance(e, Neg):
            return f"(-{self.expr(e.a)})"
        if isinstance(e, Cmp):
            return f"({self.expr(e.a)} {_CMP[e.op]} {self.expr(e.b)})"
        if isinstance(e, Logic):
            if e.op == "not":
                return f"(!{self.expr(e.args[0])})"
            op = " && " if e.op == "and" else " || "
            return "(" + op.join(self.expr(a) for a in e.args) + ")"
        if isinstance(e, Call):
            a = ", ".join(self.expr(x) for x in e.args)
            return {"sqrt": f"sqrt({a})", "cos": f"cos({a})", "sin": f"sin({a})",
                    "abs": f"fabs({a})", "isfinite": f"isfinite({a})",
                    "to_real": f"((double)({a}))", "max": f"rc_max({a})",
                    "min": f"rc_min({a})", "clip": f"rc_clip({a})"}[e.fn]
        if isinstance(e, Select):
            return f"({self.expr(e.cond)} ? {self.expr(e.a)} : {self.expr(e.b)})"
        raise TypeError(f"cannot emit {e!r}")

    # --------------------------------------------------------- statements
    def stmts(self, body, ind: int) -> list[str]:
        pad = "    " * ind
        out: list[str] = []
        for s in body:
            if isinstance(s, Assign):
                out.append(f"{pad}{self.ref(s.target)} = {self.expr(s.value)};")
            elif isinstance(s, If):
                out.append(f"{pad}if ({self.expr(s.cond)}) {{")
                out += self.stmts(s.then, ind + 1)
                if s.orelse:
                    out.append(f"{pad}}} else {{")
                    out += self.stmts(s.orelse, ind + 1)
                out.append(f"{pad}}}")
            elif isinstance(s, For):
                v = s.var
                out.append(f"{pad}for ({v} = {self.expr(s.lo)}; {v} <= {self.expr(s.hi)}; "
                           f"{v}++) {{")
                out += self.stmts(s.body, ind + 1)
                out.append(f"{pad}}}")
            elif isinstance(s, Comment):
                out.append(f"{pad}/* {s.text.replace('*/', '* /')} */")
            elif isinstance(s, Extern):
                out += [pad + ln for ln in self.externs[s.name].call(self, s)]
            else:
                raise TypeError(f"cannot emit {s!r}")
        return out

    # -------------------------------------------------------------- files
    def _decl(self, v, prefix: str = "") -> str:
        dims = "".join(f"[{d}]" for d in v.shape)
        doc = f"  /* {v.doc} */" if v.doc else ""
        return f"    {CTYPE[v.type]} {prefix}{v.name}{dims};{doc}"

    def header(self) -> str:
        p = self.p
        guard = f"{p.name.upper()}_H"
        lines = ["/*", *[f" * {h}" for h in p.header], " */", f"#ifndef {guard}",
                 f"#define {guard}", "", f"#define {p.name.upper()}_N_COMMANDS {p.n_commands}",
                 f"#define {p.name.upper()}_CALL_PERIOD_S {real_literal(p.sample_time)}", ""]
        for kind, suffix in (("input", "in"), ("output", "out"), ("state", "state")):
            lines.append("typedef struct {")
            lines += [self._decl(v) for v in p.of_kind(kind)]
            for ext in self.externs.values():
                lines += ext.fields(kind)
            lines.append(f"}} {p.name}_{suffix};")
            lines.append("")
        lines += [f"/* one call every {real_literal(p.sample_time)} s; set in->reset at the "
                  "first call */",
                  f"void {p.name}_step({p.name}_state *st, const {p.name}_in *inp, "
                  f"{p.name}_out *outp);", "", f"#endif /* {guard} */", ""]
        return "\n".join(lines)

    def _const(self, c) -> list[str]:
        vals = np.asarray(c.value)
        fmt = real_literal if c.type == "real" else (lambda x: str(int(x)))
        dims = "".join(f"[{d}]" for d in vals.shape) or ""
        lines = [f"/* {c.doc} */"] if c.doc else []
        if not vals.shape:
            return lines + [f"static const {CTYPE[c.type]} {c.name} = {fmt(vals)};"]

        def nest(a, ind):
            pad = "    " * ind
            if a.ndim == 1:
                flat = [fmt(x) for x in a]
                return [pad + ", ".join(flat[k:k + 6]) + "," for k in range(0, len(flat), 6)]
            out = []
            for sub in a:
                out += [pad + "{", *nest(sub, ind + 1), pad + "},"]
            return out

        lines.append(f"static const {CTYPE[c.type]} {c.name}{dims} = {{")
        lines += nest(vals, 1)
        lines.append("};")
        return lines

    def source(self, header_name: str) -> str:
        p = self.p
        lines = ["/*", *[f" * {h}" for h in p.header], " */",
                 f'#include "{header_name}"', "#include <math.h>"]
        for ext in self.externs.values():
            lines += ext.includes()
        lines.append("")
        calls = p.calls()
        for fn, text in C_HELPERS.items():
            if fn in calls:
                lines += text
        lines.append("")
        used = p.used()
        for c in p.consts:
            if c.name in used:
                lines += self._const(c)
        lines.append("")
        for ext in self.externs.values():
            lines += ext.definitions(self)
        lines.append(f"void {p.name}_step({p.name}_state *st, const {p.name}_in *inp, "
                     f"{p.name}_out *outp)")
        lines.append("{")
        for v in p.temps():
            dims = "".join(f"[{d}]" for d in v.shape)
            init = " = {0}" if v.shape else " = 0"
            lines.append(f"    {CTYPE[v.type]} {v.name}{dims}{init};")
        lines += self.stmts(p.body, 1)
        lines.append("}")
        lines.append("")
        return "\n".join(lines)


def emit_c(prog: Program, externs: dict | None = None) -> tuple[str, str]:
    """(header text, source text) of ``prog``; the source includes
    ``<name>.h``."""
    prog.check()
    em = CEmitter(prog, externs)
    missing = prog.externs() - set(em.externs)
    if missing:
        raise ValueError(f"{prog.name}: no C implementation of {sorted(missing)}")
    return em.header(), em.source(f"{prog.name}.h")
