"""Lower a Formula to the flat node program of the C++ engine (cpp/stlrob/program.hpp).

Every node yields one real signal.  Comparisons become subtractions, `!` negation,
`&`/`|` min/max, `->` and `<->` min/max of negations, G/F/H/O sliding-window min/max,
and bounded until/since the exact identity (docs/engine.md)

    p U[a,b] q  ==  F[a,a]( H[1,a] p  &  p U q  &  F[0,b-a] q )

(a variant for the strict form) with its mirror image for since.  Identical sub-programs are shared.

For the smooth semantics (docs/semantics.md#smooth-semantics) the same program is
evaluated with soft min/max, except that a bounded until is not the identity above
(which needs min/max distributivity) but its own node: `UNTIL_INF` with `hi = b - a`,
the until recursion run on each window, under the same guard and shift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

from . import ast

# Op codes of cpp/stlrob/program.hpp.
SIGNAL, CONST, ADD, SUB, MUL, DIV, NEG, ABS, MIN, MAX, FUTURE, PAST, UNTIL_INF, SINCE_INF = range(14)
AGG_MIN, AGG_MAX = 0, 1
INF = -1
_ARITH = {"+": ADD, "-": SUB, "*": MUL, "/": DIV}

NodeTuple = Tuple[int, int, int, int, float, int, int, int]


@dataclass(frozen=True)
class Lowered:
    nodes: List[NodeTuple]  # (op, lhs, rhs, column, value, agg, lo, hi), root last
    labels: List[tuple]  # what each node computes, for error messages: see describe()


class _Builder:
    def __init__(self, columns: Dict[str, int], rho_max: float, strict: bool, smooth: bool = False):
        self.columns, self.rho_max, self.strict, self.smooth = columns, rho_max, strict, smooth
        self.nodes: List[NodeTuple] = []
        self.labels: List[tuple] = []
        self.predicates: List[int] = []
        self._index: Dict[tuple, int] = {}

    def add(self, op, lhs=-1, rhs=-1, column=-1, value=0.0, agg=AGG_MIN, lo=0, hi=INF, label=()) -> int:
        key = (op, lhs, rhs, column, repr(float(value)), agg, lo, hi)
        if key not in self._index:
            self._index[key] = len(self.nodes)
            self.nodes.append((op, lhs, rhs, column, float(value), agg, lo, hi))
            self.labels.append(label)
        return self._index[key]

    def lower(self, root) -> int:
        """The node index of a formula.  Children come first, the heavier sibling first,
        so the engine's buffers (reused once consumed) stay few for any tree shape."""
        return ast.fold(root, self._node, heavy_first=True)

    def _node(self, f, values) -> int:
        """Lower one node; `values` are the indices of its sub-nodes, already lowered."""
        index = dict(zip(map(id, ast.subnodes(f)), values))
        get = lambda child: index[id(child)]  # noqa: E731
        if isinstance(f, ast.Expr):
            return self.expr(f, get)
        return self.formula(f, get)

    def expr(self, e: ast.Expr, get) -> int:
        if isinstance(e, ast.Num):
            return self.add(CONST, value=e.value)
        if isinstance(e, ast.Var):
            return self.add(SIGNAL, column=self.columns[e.name], label=("signal", e.name))
        if isinstance(e, ast.Neg):
            return self.add(NEG, get(e.arg))
        if isinstance(e, ast.Abs):
            return self.add(ABS, get(e.arg))
        if isinstance(e, ast.BinOp):
            return self.add(_ARITH[e.op], get(e.left), get(e.right), label=("expression", e))
        msg = f"not an expression: {e!r}"
        raise TypeError(msg)

    def neg(self, child: int) -> int:
        """Negation; --x is x exactly in IEEE arithmetic, so double negations vanish."""
        op, grandchild = self.nodes[child][0], self.nodes[child][1]
        return grandchild if op == NEG else self.add(NEG, child)

    def window(self, op, agg, child, lo, hi, empty=None) -> int:
        """Sliding min/max; `empty` is the value of an empty window (default -+rho_max)."""
        if empty is None:
            empty = self.rho_max if agg == AGG_MIN else -self.rho_max
        return self.add(op, child, value=empty, agg=agg, lo=lo, hi=INF if hi is None else hi)

    def formula(self, f: ast.Formula, get) -> int:
        if isinstance(f, ast.Const):
            return self.add(CONST, value=self.rho_max if f.value else -self.rho_max)
        if isinstance(f, ast.Compare):
            left, right = get(f.left), get(f.right)
            a, b = (right, left) if f.op in ("<", "<=") else (left, right)
            k = self.add(SUB, a, b, label=("predicate", f))
            self.predicates.append(k)
            return k
        if isinstance(f, ast.Not):
            return self.neg(get(f.arg))
        if isinstance(f, (ast.And, ast.Or, ast.Implies, ast.Iff)):
            left, right = get(f.left), get(f.right)
            if isinstance(f, ast.And):
                return self.add(MIN, left, right)
            if isinstance(f, ast.Or):
                return self.add(MAX, left, right)
            forward = self.add(MAX, self.neg(left), right)
            if isinstance(f, ast.Implies):
                return forward
            return self.add(MIN, forward, self.add(MAX, left, self.neg(right)))
        if isinstance(f, ast._UnaryTemporal):
            op = FUTURE if isinstance(f, (ast.Always, ast.Eventually)) else PAST
            agg = AGG_MIN if isinstance(f, (ast.Always, ast.Historically)) else AGG_MAX
            return self.window(op, agg, get(f.arg), f.interval.lo, f.interval.hi)
        if isinstance(f, (ast.Until, ast.Since)):
            return self.until(f, get(f.left), get(f.right))
        msg = f"not a formula: {f!r}"
        raise TypeError(msg)

    def until(self, f, p: int, q: int) -> int:
        a, b = f.interval.lo, f.interval.hi
        future = isinstance(f, ast.Until)
        same, other = (FUTURE, PAST) if future else (PAST, FUTURE)

        # Smooth: the recursion on the window [t, t + b - a] is the node itself (nonstrict only).
        window = INF if b is None or not self.smooth else b - a
        core = self.add(UNTIL_INF if future else SINCE_INF, p, q, hi=window)
        if not self.smooth:
            core = self._classical_until(core, p, q, a, b, same)
        if a == 0:
            return core
        # p must also hold on the a steps before the window opens, then shift by a.
        guard = self.window(other, AGG_MIN, p, 1, a)
        return self.window(same, AGG_MAX, self.add(MIN, guard, core), a, a)

    def _classical_until(self, core: int, p: int, q: int, a: int, b, same: int) -> int:
        """The window [a, b] of the classical until from its unbounded recursion ``core``.
        Strict form: the C++ recursion takes the term t' = t as q itself (as when a guard
        precedes it); the capped term min(q, rho_max) of a == 0 is added here."""
        if not self.strict:
            if b is not None:  # the window on q, [0, b-a] after the shift by a
                core = self.add(MIN, core, self.window(same, AGG_MAX, q, 0, b - a))
            return core
        if b is None:
            if a == 0:
                later = self.add(MIN, p, self.window(same, AGG_MAX, core, 1, 1, empty=-math.inf))
                core = self.add(MAX, self.add(MIN, q, self.add(CONST, value=self.rho_max)), later)
            return core
        # The later terms have a non-increasing inner min, so the window identity applies to them.
        now = q if a > 0 else self.add(MIN, q, self.add(CONST, value=self.rho_max))
        if b > a:
            later = self.window(same, AGG_MAX, core, 1, 1, empty=-math.inf)
            later = self.add(MIN, p, self.add(MIN, later, self.window(same, AGG_MAX, q, 1, b - a)))
            now = self.add(MAX, now, later)
        return now


def describe(label: tuple, limit: int = 200) -> str:
    """A node's label as text for an error message ("signal 'x'", "predicate 'x < 1'");
    made only when needed, since a deep formula's texts add up to its size squared."""
    if not label:
        return "a predicate"
    kind, what = label
    text = what if isinstance(what, str) else str(what)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{kind} {text!r}"


def lower(formula: ast.Formula, columns: Sequence[str], rho_max: float, strict: bool = False,
          smooth: bool = False) -> Lowered:
    """The node program of `formula`; smooth=True: for the smooth semantics (nonstrict)."""
    if smooth and strict:
        msg = "the smooth semantics has no strict until"
        raise ValueError(msg)
    builder = _Builder({name: i for i, name in enumerate(columns)}, rho_max, strict, smooth)
    root = builder.lower(formula)
    # Keep the nodes the root uses, in order (children before parents, root last), and
    # every predicate: a NaN in any of them is an error even where it cannot matter.
    # Shared sub-programs can make the root an earlier node than a predicate (a U[0,0] b
    # drops a, and the root may be a node made before a's predicate): walk from the last.
    used = {root, *builder.predicates}
    for k in range(max(used), -1, -1):
        if k in used:
            used.update(c for c in builder.nodes[k][1:3] if c >= 0)
    keep = sorted(used)
    keep.remove(root)
    keep.append(root)
    new_index = {old: new for new, old in enumerate(keep)}
    nodes = []
    for k in keep:
        op, lhs, rhs, *rest = builder.nodes[k]
        nodes.append((op, new_index.get(lhs, -1), new_index.get(rhs, -1), *rest))
    return Lowered(nodes, [builder.labels[k] for k in keep])
