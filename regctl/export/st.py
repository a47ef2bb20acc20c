"""IEC 61131-3 Structured Text emitter: one FUNCTION_BLOCK per controller.

The block's ``VAR_INPUT`` and ``VAR_OUTPUT`` are the program's inputs and
outputs, its ``VAR`` the state kept between calls, ``VAR CONSTANT`` the gains
and matrices, ``VAR_TEMP`` the scratch of one call.  Reals are ``LREAL``
(IEEE double, as the C), integers ``DINT``, flags ``BOOL``; arrays are
declared from 0 so that indices read as in the C.  A finiteness test
(``<NAME>_ISFINITE``, a ``FUNCTION`` in the same file) stands in for C's
``isfinite``: ``x = x`` is false only for a NaN and the bounds exclude the
infinities, as on any IEEE 754 target.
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

STTYPE = {"real": "LREAL", "int": "DINT", "bool": "BOOL"}
_DBL_MAX = "1.7976931348623157E308"


class UnsupportedST(ValueError):
    """The program needs code Structured Text has no implementation of."""


def real_literal(v: float) -> str:
    """An IEC real literal (a digit on both sides of the point) that reads
    back as the same double."""
    v = float(v)
    if not np.isfinite(v):
        raise ValueError(f"a non-finite constant ({v}) cannot be exported")
    s = repr(v).upper()
    mant, _, exp = s.partition("E")
    if "." not in mant:
        mant += ".0"
    return mant + ("E" + exp if exp else "")


def _comment(text: str) -> str:
    return "(* " + text.replace("(*", "( *").replace("*)", "* )") + " *)"


#: Structured Text images of regctl.export.ir.HELPERS: (inputs, body with
#: R for the function's result)
ST_HELPERS = {
    "max": (("a", "b"), ["IF b > a THEN", "    R := b;", "ELSE", "    R := a;", "END_IF;"]),
    "min": (("a", "b"), ["IF b < a THEN", "    R := b;", "ELSE", "    R := a;", "END_IF;"]),
    "clip": (("x", "lo", "hi"), [
        "IF (lo <> lo) OR (hi <> hi) THEN", "    R := lo + hi;  (* a NaN bound: NaN *)",
        "ELSIF x < lo THEN", "    R := lo;", "ELSIF x > hi THEN", "    R := hi;",
        "ELSE", "    R := x;  (* NaN stays NaN *)", "END_IF;"]),
}


class STEmitter:
    def __init__(self, prog: Program):
        self.p = prog
        self.pre = prog.name.upper()
        self.isfinite = f"{self.pre}_ISFINITE"

    def expr(self, e) -> str:
        if isinstance(e, Num):
            if e.type == BOOL:
                return "TRUE" if e.value else "FALSE"
            if e.type == INT:
                return str(int(e.value)) if e.value >= 0 else f"({int(e.value)})"
            s = real_literal(e.value)
            return f"({s})" if s.startswith("-") else s
        if isinstance(e, Ref):
            return e.name + (f"[{', '.join(self.expr(i) for i in e.index)}]" if e.index else "")
        if isinstance(e, Bin):
            return f"({self.expr(e.a)} {e.op} {self.expr(e.b)})"
        if isinstance(e, Neg):
            return f"(-{self.expr(e.a)})"
        if isinstance(e, Cmp):
            return f"({self.expr(e.a)} {e.op} {self.expr(e.b)})"
        if isinstance(e, Logic):
            if e.op == "not":
                return f"(NOT {self.expr(e.args[0])})"
            op = " AND " if e.op == "and" else " OR "
            return "(" + op.join(self.expr(a) for a in e.args) + ")"
        if isinstance(e, Call):
            a = ", ".join(self.expr(x) for x in e.args)
            if e.fn in ST_HELPERS:
                return f"{self.pre}_{e.fn.upper()}({a})"
            return {"sqrt": f"SQRT({a})", "cos": f"COS({a})", "sin": f"SIN({a})",
                    "abs": f"ABS({a})", "isfinite": f"{self.isfinite}({a})",
                    "to_real": f"DINT_TO_LREAL({a})"}[e.fn]
        if isinstance(e, Select):  # SEL(G, IN0, IN1): IN1 when G
            return f"SEL({self.expr(e.cond)}, {self.expr(e.b)}, {self.expr(e.a)})"
        raise TypeError(f"cannot emit {e!r}")

    def stmts(self, body, ind: int) -> list[str]:
        pad = "    " * ind
        out: list[str] = []
        for s in body:
            if isinstance(s, Assign):
                out.append(f"{pad}{self.expr(s.target)} := {self.expr(s.value)};")
            elif isinstance(s, If):
                out.append(f"{pad}IF {self.expr(s.cond)} THEN")
                out += self.stmts(s.then, ind + 1) or [f"{pad}    ;"]
                if s.orelse:
                    out.append(f"{pad}ELSE")
                    out += self.stmts(s.orelse, ind + 1)
                out.append(f"{pad}END_IF;")
            elif isinstance(s, For):
                out.append(f"{pad}FOR {s.var} := {self.expr(s.lo)} TO {self.expr(s.hi)} DO")
                out += self.stmts(s.body, ind + 1) or [f"{pad}    ;"]
                out.append(f"{pad}END_FOR;")
            elif isinstance(s, Comment):
                out.append(pad + _comment(s.text))
            elif isinstance(s, Extern):
                raise UnsupportedST(f"{self.p.name}: {s.name} has no Structured Text "
                                    "implementation")
            else:
                raise TypeError(f"cannot emit {s!r}")
        return out

    @staticmethod
    def _type(type_: str, shape) -> str:
        if not shape:
            return STTYPE[type_]
        dims = ", ".join(f"0..{d - 1}" for d in shape)
        return f"ARRAY[{dims}] OF {STTYPE[type_]}"

    def _decl(self, v) -> str:
        doc = f"  {_comment(v.doc)}" if v.doc else ""
        return f"    {v.name} : {self._type(v.type, v.shape)};{doc}"

    def _const(self, c) -> list[str]:
        vals = np.asarray(c.value)
        fmt = real_literal if c.type == "real" else (lambda x: str(int(x)))
        flat = [fmt(x) for x in vals.ravel()]  # row-major: the last index fastest
        lines = [f"    {_comment(c.doc)}"] if c.doc else []
        if not vals.shape:
            return lines + [f"    {c.name} : {STTYPE[c.type]} := {flat[0]};"]
        lines.append(f"    {c.name} : {self._type(c.type, vals.shape)} := [")
        body = [", ".join(flat[k:k + 6]) for k in range(0, len(flat), 6)]
        lines += [f"        {b}," for b in body[:-1]] + [f"        {body[-1]}"]
        lines.append("    ];")
        return lines

    def source(self) -> str:
        p = self.p
        used = p.used()
        lines = [_comment(h) for h in p.header]
        lines += ["", f"FUNCTION {self.isfinite} : BOOL",
                  "VAR_INPUT", "    x : LREAL;", "END_VAR",
                  f"{self.isfinite} := (x = x) AND (x <= {_DBL_MAX}) AND (x >= -{_DBL_MAX});",
                  "END_FUNCTION", ""]
        calls = p.calls()
        for fn, (args, body) in ST_HELPERS.items():
            if fn in calls:
                name = f"{self.pre}_{fn.upper()}"
                lines += [f"FUNCTION {name} : LREAL", "VAR_INPUT",
                          *(f"    {a} : LREAL;" for a in args), "END_VAR",
                          *(ln.replace("R :=", f"{name} :=") for ln in body),
                          "END_FUNCTION", ""]
        lines.append(f"FUNCTION_BLOCK {p.name.upper()}")
        for kind, section in (("input", "VAR_INPUT"), ("output", "VAR_OUTPUT"),
                              ("state", "VAR")):
            lines.append(section)
            lines += [self._decl(v) for v in p.of_kind(kind)]
            lines.append("END_VAR")
        lines.append("VAR CONSTANT")
        for c in p.consts:
            if c.name in used:
                lines += self._const(c)
        lines.append("END_VAR")
        temps = p.temps()
        if temps:
            lines.append("VAR_TEMP")
            lines += [self._decl(v) for v in temps]
            lines.append("END_VAR")
        lines += self.stmts(p.body, 1)
        lines += ["END_FUNCTION_BLOCK", ""]
        return "\n".join(lines)


def emit_st(prog: Program) -> str:
    """The Structured Text of ``prog`` (one FUNCTION_BLOCK and its finiteness test)."""
    prog.check()
    if prog.externs():
        raise UnsupportedST(f"{prog.name}: needs {sorted(prog.externs())}, which has no "
                            "Structured Text implementation")
    return STEmitter(prog).source()
