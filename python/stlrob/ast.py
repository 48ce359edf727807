"""The STL abstract syntax tree: a handful of frozen dataclasses.

Two layers: arithmetic expressions over named signals (`Num`, `Var`, `Neg`, `Abs`,
`BinOp`) and formulas (`Const`, `Compare`, the Boolean connectives and the temporal
operators).  Nodes are immutable and hashable, compare by value, and `str(node)`
prints canonical text that `stlrob.parse` reads back to an equal tree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Optional, Tuple

# ----------------------------------------------------------------------------- expressions


class Expr:
    """An arithmetic expression over named signals."""

    prec = 4  # binding strength when printed: 1 (+ -), 2 (* /), 3 (unary -), 4 (atoms)

    def children(self) -> Tuple["Expr", ...]:
        return ()

    def __str__(self) -> str:
        return _expr_text(self)


@dataclass(frozen=True)
class Num(Expr):
    value: float

    def __post_init__(self):
        if not math.isfinite(self.value):
            msg = f"numbers in formulas must be finite, got {self.value}"
            raise ValueError(msg)


@dataclass(frozen=True)
class Var(Expr):
    name: str


@dataclass(frozen=True)
class Neg(Expr):
    arg: Expr
    prec = 3

    def children(self):
        return (self.arg,)


@dataclass(frozen=True)
class Abs(Expr):
    arg: Expr

    def children(self):
        return (self.arg,)


@dataclass(frozen=True)
class BinOp(Expr):
    op: str  # one of + - * /
    left: Expr
    right: Expr

    def __post_init__(self):
        if self.op not in "+-*/" or len(self.op) != 1:
            msg = f"unknown arithmetic operator {self.op!r}"
            raise ValueError(msg)

    @property
    def prec(self):
        return 1 if self.op in "+-" else 2

    def children(self):
        return (self.left, self.right)


def _num_text(v: float) -> str:
    return str(int(v)) if v.is_integer() and abs(v) < 1e16 else repr(v)


def _expr_text(e: Expr) -> str:
    if isinstance(e, Num):
        return _num_text(e.value)
    if isinstance(e, Var):
        return e.name
    if isinstance(e, Abs):
        return f"abs({_expr_text(e.arg)})"
    if isinstance(e, Neg):
        return "-" + _wrap_expr(e.arg, 3)
    if isinstance(e, BinOp):
        # Left-associative: the right operand needs strictly tighter binding.
        return f"{_wrap_expr(e.left, e.prec)} {e.op} {_wrap_expr(e.right, e.prec + 1)}"
    msg = f"not an expression: {e!r}"
    raise TypeError(msg)


def _wrap_expr(e: Expr, need: int) -> str:
    text = _expr_text(e)
    # A negative literal printed after an operator stays unambiguous ("x - -1"), but a
    # negative literal as the operand of unary minus must not merge into "--1".
    if e.prec < need or (need == 3 and text.startswith("-")):
        return f"({text})"
    return text


# ----------------------------------------------------------------------------- formulas


@dataclass(frozen=True)
class Interval:
    """Closed interval [lo, hi] of integer time steps; hi=None means infinity."""

    lo: int = 0
    hi: Optional[int] = None

    def __post_init__(self):
        if isinstance(self.lo, bool) or not isinstance(self.lo, int) or self.lo < 0:
            msg = f"interval lower bound must be a non-negative integer, got {self.lo!r}"
            raise ValueError(msg)
        if self.hi is not None:
            if isinstance(self.hi, bool) or not isinstance(self.hi, int):
                msg = f"interval upper bound must be an integer or None (inf), got {self.hi!r}"
                raise ValueError(msg)
            if self.hi < self.lo:
                msg = f"interval [{self.lo},{self.hi}] is empty: lower bound exceeds upper bound"
                raise ValueError(msg)

    @property
    def bounded(self) -> bool:
        return self.hi is not None

    def __str__(self) -> str:
        if self.lo == 0 and self.hi is None:
            return ""
        return f"[{self.lo},{'inf' if self.hi is None else self.hi}]"


UNBOUNDED = Interval()


class Formula:
    """An STL formula.  Combine with `&`, `|`, `~` and `>>` (implies)."""

    prec = 7  # 1 <->, 2 ->, 3 |, 4 &, 5 U S, 6 unary, 7 atoms

    def children(self) -> Tuple["Formula", ...]:
        return ()

    def walk(self) -> Iterator["Formula"]:
        """All sub-formulas, parents before children, left to right."""
        yield self
        for c in self.children():
            yield from c.walk()

    def signals(self) -> Tuple[str, ...]:
        """Signal names in order of first appearance (left to right)."""
        seen: dict = {}
        for f in self.walk():
            if isinstance(f, Compare):
                for e in (f.left, f.right):
                    for name in _expr_vars(e):
                        seen.setdefault(name, None)
        return tuple(seen)

    def __str__(self) -> str:
        return _formula_text(self)

    def __and__(self, other: "Formula") -> "Formula":
        return And(self, other)

    def __or__(self, other: "Formula") -> "Formula":
        return Or(self, other)

    def __invert__(self) -> "Formula":
        return Not(self)

    def __rshift__(self, other: "Formula") -> "Formula":
        return Implies(self, other)


def _expr_vars(e: Expr) -> Iterator[str]:
    if isinstance(e, Var):
        yield e.name
    for c in e.children():
        yield from _expr_vars(c)


@dataclass(frozen=True)
class Const(Formula):
    value: bool


@dataclass(frozen=True)
class Compare(Formula):
    """`left op right`; robustness right - left for < and <=, left - right for > and >=."""

    op: str
    left: Expr
    right: Expr

    def __post_init__(self):
        if self.op not in ("<", "<=", ">", ">="):
            msg = f"unknown comparison {self.op!r}; use <, <=, > or >="
            raise ValueError(msg)


@dataclass(frozen=True)
class Not(Formula):
    arg: Formula
    prec = 6

    def children(self):
        return (self.arg,)


@dataclass(frozen=True)
class _Binary(Formula):
    left: Formula
    right: Formula

    def children(self):
        return (self.left, self.right)


@dataclass(frozen=True)
class And(_Binary):
    prec = 4


@dataclass(frozen=True)
class Or(_Binary):
    prec = 3


@dataclass(frozen=True)
class Implies(_Binary):
    prec = 2


@dataclass(frozen=True)
class Iff(_Binary):
    prec = 1


@dataclass(frozen=True)
class _UnaryTemporal(Formula):
    arg: Formula
    interval: Interval = UNBOUNDED
    prec = 6

    def children(self):
        return (self.arg,)


@dataclass(frozen=True)
class Always(_UnaryTemporal):
    """G[a,b] phi: min of phi over [t+a, t+b]."""


@dataclass(frozen=True)
class Eventually(_UnaryTemporal):
    """F[a,b] phi: max of phi over [t+a, t+b]."""


@dataclass(frozen=True)
class Historically(_UnaryTemporal):
    """H[a,b] phi: min of phi over [t-b, t-a]."""


@dataclass(frozen=True)
class Once(_UnaryTemporal):
    """O[a,b] phi: max of phi over [t-b, t-a]."""


@dataclass(frozen=True)
class Until(_Binary):
    """left U[a,b] right."""

    interval: Interval = UNBOUNDED
    prec = 5


@dataclass(frozen=True)
class Since(_Binary):
    """left S[a,b] right (past mirror of until)."""

    interval: Interval = UNBOUNDED
    prec = 5


_SYMBOL = {And: "&", Or: "|", Implies: "->", Iff: "<->", Until: "U", Since: "S"}
_LETTER = {Always: "G", Eventually: "F", Historically: "H", Once: "O"}
_RIGHT_ASSOC = (Implies, Until, Since)


def _formula_text(f: Formula) -> str:
    if isinstance(f, Const):
        return "true" if f.value else "false"
    if isinstance(f, Compare):
        return f"{_expr_text(f.left)} {f.op} {_expr_text(f.right)}"
    if isinstance(f, Not):
        return _unary_text("!", f.arg)
    if isinstance(f, _UnaryTemporal):
        return _unary_text(_LETTER[type(f)] + str(f.interval), f.arg)
    if isinstance(f, _Binary):
        right_assoc = isinstance(f, _RIGHT_ASSOC)
        left = _wrap(f.left, f.prec + (1 if right_assoc else 0))
        right = _wrap(f.right, f.prec + (0 if right_assoc else 1))
        op = _SYMBOL[type(f)] + (str(f.interval) if isinstance(f, (Until, Since)) else "")
        return f"{left} {op} {right}"
    msg = f"not a formula: {f!r}"
    raise TypeError(msg)


def _unary_text(prefix: str, arg: Formula) -> str:
    """A unary operator and its operand, parenthesized unless it is unary or constant."""
    if isinstance(arg, (Const, Not, _UnaryTemporal)):
        inner = _formula_text(arg)
        # Keep letters apart: "G F(x)" must not print as the signal name "GF".
        return f"{prefix} {inner}" if inner[0].isalnum() else prefix + inner
    return f"{prefix}({_formula_text(arg)})"


def _wrap(f: Formula, need: int) -> str:
    text = _formula_text(f)
    return f"({text})" if f.prec < need else text
