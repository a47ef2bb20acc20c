"""The language-neutral description of an exported controller.

A controller to export is lowered (:mod:`regctl.export.lower_siso`,
:mod:`regctl.export.lower_coupled`) into one :class:`Program`: its typed
inputs, outputs, persistent state, constant data and one step body written
in the small imperative language of this module (assignments, ``IF``,
counted ``FOR`` loops, arithmetic on scalars and fixed-size arrays).  The
Structured Text and C emitters (:mod:`regctl.export.st`,
:mod:`regctl.export.c`) translate that body statement by statement, so the
two languages cannot drift apart: the C is compiled and checked against
the Python runtime in the tests, and the Structured Text is the same
statements in another spelling.

Semantics the emitters keep:

* reals are IEEE double (C ``double``, ST ``LREAL``), integers 32-bit
  (``int`` / ``DINT``), flags ``int`` / ``BOOL``;
* arithmetic is emitted fully parenthesised, in the order the runtime
  computes it (no re-association);
* arrays are indexed from 0 in both languages;
* ``FOR v := lo TO hi`` runs ``hi - lo + 1`` times (none if hi < lo);
* :func:`select` evaluates both branches (ST ``SEL``) and has no side
  effects; :func:`py_max`, :func:`py_min` and :func:`clip` are built from
  comparisons so that a NaN propagates as in Python/numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

REAL, INT, BOOL = "real", "int", "bool"


# ------------------------------------------------------------ expressions
class Expr:
    """An expression node (arithmetic operators build new nodes)."""

    type: str = REAL

    def __add__(self, o): return Bin("+", self, lift(o))
    def __radd__(self, o): return Bin("+", lift(o), self)
    def __sub__(self, o): return Bin("-", self, lift(o))
    def __rsub__(self, o): return Bin("-", lift(o), self)
    def __mul__(self, o): return Bin("*", self, lift(o))
    def __rmul__(self, o): return Bin("*", lift(o), self)
    def __truediv__(self, o): return Bin("/", self, lift(o))
    def __rtruediv__(self, o): return Bin("/", lift(o), self)
    def __neg__(self): return Neg(self)

    def __getitem__(self, idx) -> Ref:
        if not isinstance(idx, tuple):
            idx = (idx,)
        return Ref(self.name, tuple(lift(i, INT) for i in idx))  # type: ignore[attr-defined]

    # comparisons (``==`` is left to Python identity; use .eq)
    def lt(self, o): return Cmp("<", self, lift(o))
    def le(self, o): return Cmp("<=", self, lift(o))
    def gt(self, o): return Cmp(">", self, lift(o))
    def ge(self, o): return Cmp(">=", self, lift(o))
    def eq(self, o): return Cmp("=", self, lift(o))
    def ne(self, o): return Cmp("<>", self, lift(o))


@dataclass(frozen=True, eq=False)
class Num(Expr):
    value: float | int | bool
    type: str = REAL


@dataclass(frozen=True, eq=False)
class Ref(Expr):
    """A variable or an element of an array variable."""

    name: str
    index: tuple = ()
    type: str = REAL  # filled in by Program.check


@dataclass(frozen=True, eq=False)
class Bin(Expr):
    op: str
    a: Expr
    b: Expr

    @property
    def type(self) -> str:  # type: ignore[override]
        return self.a.type


@dataclass(frozen=True, eq=False)
class Neg(Expr):
    a: Expr

    @property
    def type(self) -> str:  # type: ignore[override]
        return self.a.type


@dataclass(frozen=True, eq=False)
class Cmp(Expr):
    op: str
    a: Expr
    b: Expr
    type: str = BOOL


@dataclass(frozen=True, eq=False)
class Logic(Expr):
    op: str  # "and", "or", "not"
    args: tuple
    type: str = BOOL


@dataclass(frozen=True, eq=False)
class Call(Expr):
    """``sqrt``, ``cos``, ``sin``, ``abs``, ``isfinite`` (bool), ``to_real`` (int -> real), and the
    helpers ``max``, ``min``, ``clip`` (:func:`py_max`, :func:`py_min`, :func:`clip`;
    each emitter defines them once per file)."""

    fn: str
    args: tuple

    @property
    def type(self) -> str:  # type: ignore[override]
        return BOOL if self.fn == "isfinite" else REAL


@dataclass(frozen=True, eq=False)
class Select(Expr):
    cond: Expr
    a: Expr  # when cond
    b: Expr  # otherwise

    @property
    def type(self) -> str:  # type: ignore[override]
        return self.a.type


def lift(v, type_: str | None = None) -> Expr:
    """An expression from a Python number: bool -> BOOL, float -> REAL, int ->
    INT (REAL if ``type_`` says so)."""
    if isinstance(v, Expr):
        return v
    if isinstance(v, (bool, np.bool_)):
        return Num(bool(v), BOOL)
    if isinstance(v, (int, np.integer)) and type_ != REAL:
        return Num(int(v), INT)
    return Num(float(v), REAL)


class Names:
    """``n.x`` is the reference to variable or constant ``x`` (``n.x[i, j]``
    an element): the lowering's shorthand."""

    def __getattr__(self, name: str) -> Ref:
        if name.startswith("__"):
            raise AttributeError(name)
        return Ref(name)


def R(v: float) -> Num:
    """A real literal."""
    return Num(float(v), REAL)


def I(v: int) -> Num:  # noqa: E743 - the integer literal
    """An integer literal."""
    return Num(int(v), INT)


def AND(*a) -> Logic: return Logic("and", tuple(a))
def OR(*a) -> Logic: return Logic("or", tuple(a))
def NOT(a) -> Logic: return Logic("not", (a,))
def sqrt(a) -> Call: return Call("sqrt", (lift(a),))
def cos(a) -> Call: return Call("cos", (lift(a),))
def sin(a) -> Call: return Call("sin", (lift(a),))
def fabs(a) -> Call: return Call("abs", (lift(a),))
def isfinite(a) -> Call: return Call("isfinite", (lift(a),))
def to_real(a) -> Call: return Call("to_real", (lift(a, INT),))
def select(c, a, b) -> Select: return Select(c, lift(a), lift(b))


def py_max(a, b) -> Call:
    """Python's ``max(a, b)``: ``b`` if ``b > a`` else ``a`` (a NaN ``a`` stays)."""
    return Call("max", (lift(a), lift(b)))


def py_min(a, b) -> Call:
    """Python's ``min(a, b)``: ``b`` if ``b < a`` else ``a``."""
    return Call("min", (lift(a), lift(b)))


def clip(x, lo, hi) -> Call:
    """``numpy.clip`` of reals (``minimum(maximum(x, lo), hi)``): a NaN in
    ``x`` or in a bound gives NaN, else ``x`` bounded to [lo, hi].  The
    emitters define it once per file (C: a static function; ST: a FUNCTION)."""
    return Call("clip", (lift(x), lift(lo), lift(hi)))


# ------------------------------------------------------------- statements
@dataclass(frozen=True)
class Assign:
    target: Ref
    value: Expr

    def __post_init__(self):
        object.__setattr__(self, "value", lift(self.value))


@dataclass(frozen=True)
class If:
    cond: Expr
    then: tuple
    orelse: tuple = ()


@dataclass(frozen=True)
class For:
    var: str
    lo: Expr
    hi: Expr  # inclusive
    body: tuple


@dataclass(frozen=True)
class Comment:
    text: str


@dataclass(frozen=True)
class Extern:
    """A call into code the C emitter provides (the OSQP solve of the MPC).

    ``name`` selects the emitter's implementation; ``args`` are the variable
    names it reads and writes.  A target that has no implementation of it
    cannot export the program (:class:`regctl.export.UnsupportedExport`)."""

    name: str
    args: tuple


def block(*stmts) -> tuple:
    """Flatten nested lists of statements into a tuple."""
    out: list = []
    for s in stmts:
        if isinstance(s, (list, tuple)):
            out.extend(block(*s))
        elif s is not None:
            out.append(s)
    return tuple(out)


def IF(cond, then, orelse=()) -> If:
    return If(cond, block(then), block(orelse))


def FOR(var: str, lo, hi, *body) -> For:
    return For(var, lift(lo, INT), lift(hi, INT), block(*body))


#: Names no variable may take: IEC 61131-3 keywords, types and standard
#: functions, and the C emitter's parameter names (compared lower-case)
RESERVED = frozenset("""
abs acos and any array asin at atan bool by byte case constant cos date dint do dt dword
else elsif end_case end_for end_function end_function_block end_if end_var end_while exit
exp false for function function_block if int lint lreal max min mod mux not of on or real
ref return sel sin sint sqrt st string t tan then time to tod true type udint uint ulint
until usint var var_input var_output var_temp while word xor d limit lt le gt ge eq ne
inp outp st double float char static const void struct while break continue default
""".split())


# --------------------------------------------------------------- programs
@dataclass(frozen=True)
class Var:
    """A variable: ``kind`` input, output, state (kept between calls) or temp."""

    name: str
    type: str
    shape: tuple[int, ...]
    kind: str
    doc: str = ""

    def __post_init__(self):
        if any(int(n) < 1 for n in self.shape):
            raise ValueError(f"{self.name}: array dimensions must be >= 1, got {self.shape}")

    def ref(self) -> Ref:
        return Ref(self.name, (), self.type)


@dataclass(frozen=True)
class Const:
    """Constant data (gains, matrices, schedules), a numpy array of ``type``."""

    name: str
    type: str
    value: np.ndarray
    doc: str = ""

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.value.shape)


@dataclass
class Program:
    """One exported controller (an ST FUNCTION_BLOCK; a C state struct with
    a step function).

    ``body`` runs at every call; it starts with the reset (when the ``reset``
    input is true).  ``header`` are the lines of the files' header comment
    (strategy, design, plant, sample time, units)."""

    name: str
    strategy: str
    header: list[str]
    vars: list[Var]
    consts: list[Const]
    body: tuple
    sample_time: float
    n_commands: int
    extern: dict = field(default_factory=dict)  #: data for Extern implementations

    def var(self, name: str) -> Var:
        for v in self.vars:
            if v.name == name:
                return v
        raise KeyError(name)

    def of_kind(self, kind: str) -> list[Var]:
        return [v for v in self.vars if v.kind == kind]

    def symbols(self) -> dict[str, tuple[str, tuple[int, ...], str]]:
        """name -> (type, shape, kind) of every variable and constant."""
        out = {v.name: (v.type, v.shape, v.kind) for v in self.vars}
        for c in self.consts:
            if c.name in out:
                raise ValueError(f"{self.name}: {c.name} is both a variable and a constant")
            out[c.name] = (c.type, c.shape, "const")
        return out

    def check(self) -> None:
        """Every name used is declared, with as many indices as dimensions,
        and loop variables are integer temps (catches lowering mistakes
        before an emitter writes code)."""
        sym = self.symbols()
        seen: dict[str, str] = {}
        for name in sym:
            low = name.lower()
            if low in seen:
                raise ValueError(f"{self.name}: {name} and {seen[low]} differ only in case "
                                 "(Structured Text names are case-insensitive)")
            if low in RESERVED:
                raise ValueError(f"{self.name}: {name} is reserved in C or Structured Text")
            seen[low] = name

        def expr(e):
            if isinstance(e, Ref):
                if e.name not in sym:
                    raise ValueError(f"{self.name}: {e.name} used but not declared")
                _, shape, _ = sym[e.name]
                if len(e.index) != len(shape):
                    raise ValueError(f"{self.name}: {e.name} has {len(shape)} dimensions, "
                                     f"used with {len(e.index)} indices")
                for i in e.index:
                    expr(i)
            elif isinstance(e, (Bin, Cmp)):
                expr(e.a)
                expr(e.b)
            elif isinstance(e, Neg):
                expr(e.a)
            elif isinstance(e, (Logic, Call)):
                for a in e.args:
                    expr(a)
            elif isinstance(e, Select):
                expr(e.cond)
                expr(e.a)
                expr(e.b)

        def stmts(body):
            for s in body:
                if isinstance(s, Assign):
                    expr(s.target)
                    if sym[s.target.name][2] in ("const", "input"):
                        raise ValueError(f"{self.name}: assignment to {s.target.name}")
                    expr(s.value)
                elif isinstance(s, If):
                    expr(s.cond)
                    stmts(s.then)
                    stmts(s.orelse)
                elif isinstance(s, For):
                    if s.var not in sym or sym[s.var][0] != INT or sym[s.var][2] != "temp":
                        raise ValueError(f"{self.name}: loop variable {s.var} must be an "
                                         "integer temp")
                    expr(s.lo)
                    expr(s.hi)
                    stmts(s.body)
                elif isinstance(s, Extern):
                    for a in s.args:
                        if a not in sym:
                            raise ValueError(f"{self.name}: {a} used but not declared")

        stmts(self.body)

    def used(self) -> set[str]:
        """Names the body reads or writes (emitters declare only the temps used)."""
        found: set[str] = set()
        for node in _nodes(self.body):
            if isinstance(node, Ref):
                found.add(node.name)
            elif isinstance(node, For):
                found.add(node.var)
            elif isinstance(node, Extern):
                found.update(node.args)
        return found

    def temps(self) -> list[Var]:
        """The temps the body uses."""
        used = self.used()
        return [v for v in self.of_kind("temp") if v.name in used]

    def calls(self) -> set[str]:
        """Functions the body calls."""
        return {node.fn for node in _nodes(self.body) if isinstance(node, Call)}

    def externs(self) -> set[str]:
        return {node.name for node in _nodes(self.body) if isinstance(node, Extern)}


def _children(e) -> tuple:
    if isinstance(e, Ref):
        return e.index
    if isinstance(e, (Bin, Cmp)):
        return (e.a, e.b)
    if isinstance(e, Neg):
        return (e.a,)
    if isinstance(e, (Logic, Call)):
        return e.args
    if isinstance(e, Select):
        return (e.cond, e.a, e.b)
    return ()


def _nodes(body):
    """Every statement and expression node of ``body``, depth first."""
    for st in body:
        yield st
        if isinstance(st, Assign):
            yield from _expr_nodes(st.target)
            yield from _expr_nodes(st.value)
        elif isinstance(st, If):
            yield from _expr_nodes(st.cond)
            yield from _nodes(st.then)
            yield from _nodes(st.orelse)
        elif isinstance(st, For):
            yield from _expr_nodes(st.lo)
            yield from _expr_nodes(st.hi)
            yield from _nodes(st.body)


def _expr_nodes(e):
    yield e
    for child in _children(e):
        yield from _expr_nodes(child)
