"""The STL abstract syntax tree: a handful of frozen dataclasses.

Two layers: arithmetic expressions over named signals (`Num`, `Var`, `Neg`, `Abs`,
`BinOp`) and formulas (`Const`, `Compare`, the Boolean connectives and the temporal
operators).  Nodes are immutable and hashable, compare by value, and `str(node)`
prints canonical text that `stlrob.parse` reads back to an equal tree.

Equality, hashing, `str` and `repr` walk the tree with an explicit stack, never by
recursion, so a chain of thousands of `->` or `&` (as deep as the parser accepts) is an
ordinary formula.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterator, List, Optional, Tuple

# ----------------------------------------------------------------------------- nodes


class _Node:
    """Value semantics for the frozen dataclasses below, without recursion."""

    def __eq__(self, other):
        if other.__class__ is not self.__class__:
            return NotImplemented
        return _equal(self, other)

    def __hash__(self) -> int:
        return _hash(self)

    def __repr__(self) -> str:
        return _render(self, _repr_pieces)

    def __str__(self) -> str:
        return _render(self, _text_pieces)


_FIELDS: dict = {}


def _field_names(node) -> Tuple[str, ...]:
    names = _FIELDS.get(node.__class__)
    if names is None:
        names = _FIELDS[node.__class__] = tuple(f.name for f in dataclasses.fields(node))
    return names


def _fields(node) -> tuple:
    return tuple(getattr(node, name) for name in _field_names(node))


def _equal(a: _Node, b: _Node) -> bool:
    stack = [(a, b)]
    while stack:
        x, y = stack.pop()
        if x is y:
            continue
        if x.__class__ is not y.__class__:
            return False
        for u, v in zip(_fields(x), _fields(y)):
            if isinstance(u, _Node):
                stack.append((u, v))
            elif u != v:
                return False
    return True


def subnodes(node: _Node) -> Tuple[_Node, ...]:
    """The node's direct sub-nodes (formulas and expressions), left to right."""
    return tuple(c for c in _fields(node) if isinstance(c, _Node))


def postorder(root: _Node, skip=lambda node: False, first=None) -> List[_Node]:
    """The distinct nodes under root (by identity), children first; `skip`ped nodes and
    what is below them are left out.  Siblings go left to right, or by decreasing
    `first(child)` when given."""
    order: List[_Node] = []
    done: set = set()
    stack = [(root, False)]
    while stack:
        node, expanded = stack.pop()
        if id(node) in done:
            continue
        if expanded:
            done.add(id(node))
            order.append(node)
        elif not skip(node):
            stack.append((node, True))
            kids = subnodes(node)
            if first is not None:
                kids = sorted(kids, key=first, reverse=True)
            stack.extend((c, False) for c in reversed(kids))
    return order


def fold(root: _Node, combine, heavy_first: bool = False):
    """combine(node, values of its sub-nodes) for every distinct node, children first,
    without recursion; returns the root's value.  A value is dropped once its last
    parent has used it, and with heavy_first the sibling that needs more live values
    goes first (Sethi and Ullman, 1970), so a fold over arrays holds O(log n) of them
    whatever the shape of the tree."""
    nodes = postorder(root)
    uses: dict = {}
    for node in nodes:
        for c in subnodes(node):
            uses[id(c)] = uses.get(id(c), 0) + 1
    if heavy_first:
        need: dict = {}
        for node in nodes:
            kids = sorted((need[id(c)] for c in subnodes(node)), reverse=True)
            need[id(node)] = max([1] + [n + i for i, n in enumerate(kids)])
        nodes = postorder(root, first=lambda c: need[id(c)])
    value: dict = {}
    for node in nodes:
        kids = subnodes(node)
        value[id(node)] = combine(node, [value[id(c)] for c in kids])
        for c in kids:
            uses[id(c)] -= 1
            if uses[id(c)] == 0:
                del value[id(c)]
    return value[id(root)]


def _hash(root: _Node) -> int:
    cached = root.__dict__.get("_hash")
    if cached is not None:
        return cached
    for node in postorder(root, skip=lambda n: "_hash" in n.__dict__):
        parts = (f.__dict__["_hash"] if isinstance(f, _Node) else f for f in _fields(node))
        object.__setattr__(node, "_hash", hash((node.__class__.__name__, *parts)))
    return root.__dict__["_hash"]


def _render(root: _Node, pieces) -> str:
    """Text from `pieces(node)`: a list of strings and child nodes, expanded in order."""
    out: List[str] = []
    stack: list = [root]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            out.append(item)
        else:
            stack.extend(reversed(pieces(item)))
    return "".join(out)


def _repr_pieces(node: _Node) -> list:
    parts: list = [f"{node.__class__.__name__}("]
    for i, (name, value) in enumerate(zip(_field_names(node), _fields(node))):
        parts.append(f"{', ' if i else ''}{name}=")
        parts.append(value if isinstance(value, _Node) else repr(value))
    parts.append(")")
    return parts


def _text_pieces(node: _Node) -> list:
    return _expr_pieces(node) if isinstance(node, Expr) else _formula_pieces(node)


# ----------------------------------------------------------------------------- expressions


class Expr(_Node):
    """An arithmetic expression over named signals."""

    prec = 4  # binding strength when printed: 1 (+ -), 2 (* /), 3 (unary -), 4 (atoms)

    def children(self) -> Tuple["Expr", ...]:
        return ()


@dataclass(frozen=True, eq=False, repr=False)
class Num(Expr):
    value: float

    def __post_init__(self):
        if not math.isfinite(self.value):
            msg = f"numbers in formulas must be finite, got {self.value}"
            raise ValueError(msg)


@dataclass(frozen=True, eq=False, repr=False)
class Var(Expr):
    name: str


@dataclass(frozen=True, eq=False, repr=False)
class Neg(Expr):
    arg: Expr
    prec = 3

    def children(self):
        return (self.arg,)


@dataclass(frozen=True, eq=False, repr=False)
class Abs(Expr):
    arg: Expr

    def children(self):
        return (self.arg,)


@dataclass(frozen=True, eq=False, repr=False)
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


def _expr_pieces(e: Expr) -> list:
    if isinstance(e, Num):
        return [_num_text(e.value)]
    if isinstance(e, Var):
        return [e.name]
    if isinstance(e, Abs):
        return ["abs(", e.arg, ")"]
    if isinstance(e, Neg):
        return ["-", *_wrap_expr(e.arg, 3)]
    if isinstance(e, BinOp):
        # Left-associative: the right operand needs strictly tighter binding.
        return [*_wrap_expr(e.left, e.prec), f" {e.op} ", *_wrap_expr(e.right, e.prec + 1)]
    msg = f"not an expression: {e!r}"
    raise TypeError(msg)


def _wrap_expr(e: Expr, need: int) -> list:
    # A negative literal printed after an operator stays unambiguous ("x - -1"), but a
    # negative literal as the operand of unary minus must not merge into "--1".
    starts_with_minus = isinstance(e, Neg) or (isinstance(e, Num) and _num_text(e.value).startswith("-"))
    if e.prec < need or (need == 3 and starts_with_minus):
        return ["(", e, ")"]
    return [e]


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


class Formula(_Node):
    """An STL formula.  Combine with `&`, `|`, `~` and `>>` (implies)."""

    prec = 7  # 1 <->, 2 ->, 3 |, 4 &, 5 U S, 6 unary, 7 atoms

    def children(self) -> Tuple["Formula", ...]:
        return ()

    def walk(self) -> Iterator["Formula"]:
        """All sub-formulas, parents before children, left to right."""
        stack = [self]
        while stack:
            f = stack.pop()
            yield f
            stack.extend(reversed(f.children()))

    def signals(self) -> Tuple[str, ...]:
        """Signal names in order of first appearance (left to right)."""
        seen: dict = {}
        for f in self.walk():
            if isinstance(f, Compare):
                for e in (f.left, f.right):
                    for name in _expr_vars(e):
                        seen.setdefault(name, None)
        return tuple(seen)

    def __and__(self, other: "Formula") -> "Formula":
        return And(self, other)

    def __or__(self, other: "Formula") -> "Formula":
        return Or(self, other)

    def __invert__(self) -> "Formula":
        return Not(self)

    def __rshift__(self, other: "Formula") -> "Formula":
        return Implies(self, other)


def _expr_vars(e: Expr) -> Iterator[str]:
    stack = [e]
    while stack:
        e = stack.pop()
        if isinstance(e, Var):
            yield e.name
        stack.extend(reversed(e.children()))


@dataclass(frozen=True, eq=False, repr=False)
class Const(Formula):
    value: bool


@dataclass(frozen=True, eq=False, repr=False)
class Compare(Formula):
    """`left op right`; robustness right - left for < and <=, left - right for > and >=."""

    op: str
    left: Expr
    right: Expr

    def __post_init__(self):
        if self.op not in ("<", "<=", ">", ">="):
            msg = f"unknown comparison {self.op!r}; use <, <=, > or >="
            raise ValueError(msg)


@dataclass(frozen=True, eq=False, repr=False)
class Not(Formula):
    arg: Formula
    prec = 6

    def children(self):
        return (self.arg,)


@dataclass(frozen=True, eq=False, repr=False)
class _Binary(Formula):
    left: Formula
    right: Formula

    def children(self):
        return (self.left, self.right)


@dataclass(frozen=True, eq=False, repr=False)
class And(_Binary):
    prec = 4


@dataclass(frozen=True, eq=False, repr=False)
class Or(_Binary):
    prec = 3


@dataclass(frozen=True, eq=False, repr=False)
class Implies(_Binary):
    prec = 2


@dataclass(frozen=True, eq=False, repr=False)
class Iff(_Binary):
    prec = 1


@dataclass(frozen=True, eq=False, repr=False)
class _UnaryTemporal(Formula):
    arg: Formula
    interval: Interval = UNBOUNDED
    prec = 6

    def children(self):
        return (self.arg,)


@dataclass(frozen=True, eq=False, repr=False)
class Always(_UnaryTemporal):
    """G[a,b] phi: min of phi over [t+a, t+b]."""


@dataclass(frozen=True, eq=False, repr=False)
class Eventually(_UnaryTemporal):
    """F[a,b] phi: max of phi over [t+a, t+b]."""


@dataclass(frozen=True, eq=False, repr=False)
class Historically(_UnaryTemporal):
    """H[a,b] phi: min of phi over [t-b, t-a]."""


@dataclass(frozen=True, eq=False, repr=False)
class Once(_UnaryTemporal):
    """O[a,b] phi: max of phi over [t-b, t-a]."""


@dataclass(frozen=True, eq=False, repr=False)
class Until(_Binary):
    """left U[a,b] right."""

    interval: Interval = UNBOUNDED
    prec = 5


@dataclass(frozen=True, eq=False, repr=False)
class Since(_Binary):
    """left S[a,b] right (past mirror of until)."""

    interval: Interval = UNBOUNDED
    prec = 5


_SYMBOL = {And: "&", Or: "|", Implies: "->", Iff: "<->", Until: "U", Since: "S"}
_LETTER = {Always: "G", Eventually: "F", Historically: "H", Once: "O"}
_RIGHT_ASSOC = (Implies, Until, Since)


def _formula_pieces(f: Formula) -> list:
    if isinstance(f, Const):
        return ["true" if f.value else "false"]
    if isinstance(f, Compare):
        return [f.left, f" {f.op} ", f.right]
    if isinstance(f, Not):
        return _unary_pieces("!", f.arg)
    if isinstance(f, _UnaryTemporal):
        return _unary_pieces(_LETTER[type(f)] + str(f.interval), f.arg)
    if isinstance(f, _Binary):
        right_assoc = isinstance(f, _RIGHT_ASSOC)
        op = _SYMBOL[type(f)] + (str(f.interval) if isinstance(f, (Until, Since)) else "")
        return [*_wrap(f.left, f.prec + (1 if right_assoc else 0)), f" {op} ",
                *_wrap(f.right, f.prec + (0 if right_assoc else 1))]
    msg = f"not a formula: {f!r}"
    raise TypeError(msg)


def _unary_pieces(prefix: str, arg: Formula) -> list:
    """A unary operator and its operand, parenthesized unless it is unary or constant."""
    if isinstance(arg, (Const, Not, _UnaryTemporal)):
        # Keep letters apart: "G F(x)" must not print as the signal name "GF".
        return [prefix if isinstance(arg, Not) else prefix + " ", arg]
    return [prefix + "(", arg, ")"]


def _wrap(f: Formula, need: int) -> list:
    return ["(", f, ")"] if f.prec < need else [f]
