"""NaN propagation (`nan="propagate"`): which outputs depend on a NaN (docs/semantics.md).

A predicate is NaN at a position when a signal it reads is NaN there or its arithmetic
makes one (0/0, inf - inf, 0 * inf).  An output is NaN exactly when it depends on such a
(predicate, position) through the windows of the semantics.  That dependence is itself
an STL formula, the *taint formula*, over one 0/1 signal per predicate (1 where that
predicate is NaN), evaluated by the same engine with the same boundary:

    predicate i            __nan_i > 0        (robustness 1 where tainted, 0 elsewhere)
    true, false            false              (reads nothing)
    !a                     T(a)
    a & b, a | b, ...      T(a) | T(b)
    G/F[a,b] p             F[a,b] T(p)        (the same window, cut or padded alike)
    H/O[a,b] p             O[a,b] T(p)
    p U[a,b] q             F[a,b] T(q) | (P & F[a,b] true)   F[a,b] true: the window is
                                                             not empty (clip, a > 0 only)
        nonstrict          P = F[0,b] T(p)                   p over [t, t+b]
        strict             P = F[0,b-1](T(p) & F[1,1] true)  p over [t, t+b), not the last
                                                             sample (no P when b = 0)
    p S[a,b] q             the mirror image (O for F)

A node is tainted at t iff its taint value is > 0 (empty windows give -inf).  The values
themselves come from the engine run with its NaN checks off (NaNs read as 0); replacing
the tainted outputs by NaN gives the result.
"""

from __future__ import annotations

import math
import operator
from typing import Callable, Dict, List, Sequence, Tuple

import numpy as np

from . import ast as A

PREFIX = "__nan_"
_TRUE = A.Const(True)
_FALSE = A.Const(False)


def _key(e) -> str:
    """A structural key that tells 0.0 from -0.0 (the dataclasses compare them equal):
    the repr, which spells every float exactly (and is built without recursion)."""
    return repr(e)


def _or(a: A.Formula, b: A.Formula) -> A.Formula:
    if a == _FALSE:
        return b
    if b == _FALSE or a == b:
        return a
    return A.Or(a, b)


class _Taint:
    def __init__(self, boundary: str, until: str):
        self.pad = boundary == "pad"
        self.strict = until == "strict"
        self.predicates: List[A.Compare] = []
        self._index: Dict[tuple, int] = {}

    def predicate(self, f: A.Compare) -> A.Formula:
        key = _key(f)
        if key not in self._index:
            self._index[key] = len(self.predicates)
            self.predicates.append(f)
        return A.Compare(">", A.Var(f"{PREFIX}{self._index[key]}"), A.Num(0.0))

    def __call__(self, f: A.Formula) -> A.Formula:
        return A.fold(f, self.node)

    def node(self, f, values) -> A.Formula:
        """The taint formula of `f` from those of its sub-formulas (`values`, in order)."""
        if isinstance(f, A.Expr):
            return None  # inside a predicate: read by predicate() as a whole
        if isinstance(f, A.Const):
            return _FALSE
        if isinstance(f, A.Compare):
            return self.predicate(f)
        if isinstance(f, A.Not):
            return values[0]
        if isinstance(f, (A.And, A.Or, A.Implies, A.Iff)):
            return _or(values[0], values[1])
        if isinstance(f, (A.Always, A.Eventually)):
            return self.window(A.Eventually, values[0], f.interval)
        if isinstance(f, (A.Historically, A.Once)):
            return self.window(A.Once, values[0], f.interval)
        if isinstance(f, (A.Until, A.Since)):
            return self.until(f, values[0], values[1])
        msg = f"not a formula: {f!r}"
        raise TypeError(msg)

    @staticmethod
    def window(op, arg: A.Formula, interval: A.Interval) -> A.Formula:
        return _FALSE if arg == _FALSE else op(arg, interval)

    def until(self, f, tp: A.Formula, tq: A.Formula) -> A.Formula:
        window = A.Eventually if isinstance(f, A.Until) else A.Once
        a, b = f.interval.lo, f.interval.hi
        # q is read over the window; p over the union of the terms' inner ranges.
        taint = self.window(window, tq, f.interval)
        if not self.strict:
            left = self.window(window, tp, A.Interval(0, b))
        elif b == 0:
            left = _FALSE  # the only term is min(q(t), +rho_max)
        else:
            # [t, t') over t' in the window is [t, t+b-1], but (clip) never the last
            # sample: a term t' exists only up to N-1, and it stops p at t'-1.
            ends = tp if self.pad or tp == _FALSE else A.And(tp, window(_TRUE, A.Interval(1, 1)))
            left = self.window(window, ends, A.Interval(0, None if b is None else b - 1))
        if left != _FALSE and a > 0 and not self.pad:
            left = A.And(left, window(_TRUE, f.interval))  # no terms at all: nothing is read
        return _or(taint, left)


def taint_formula(f: A.Formula, boundary: str, until: str) -> Tuple[A.Formula, Tuple[A.Compare, ...]]:
    """The taint formula of `f` and its predicates: signal `__nan_i` is predicate i."""
    t = _Taint(boundary, until)
    g = t(f)
    return g, tuple(t.predicates)


def signal_names(n: int) -> Tuple[str, ...]:
    return tuple(f"{PREFIX}{i}" for i in range(n))


def nan_masks(predicates: Sequence[A.Compare], columns: Sequence[str]) -> Callable[[np.ndarray], np.ndarray]:
    """A function rows (T, len(columns)) -> (T, len(predicates)) float64: 1.0 where the
    predicate is NaN, else 0.0.  The arithmetic is the engine's (IEEE, as written)."""
    index = {name: i for i, name in enumerate(columns)}

    def expr(e, rows):
        def node(e, args):
            if isinstance(e, A.Num):
                return np.float64(e.value)
            if isinstance(e, A.Var):
                return rows[:, index[e.name]]
            if isinstance(e, A.Neg):
                return -args[0]
            if isinstance(e, A.Abs):
                return np.abs(args[0])
            if isinstance(e, A.BinOp):
                return _ARRAY_OPS[e.op](args[0], args[1])
            msg = f"not an expression: {e!r}"
            raise TypeError(msg)

        return A.fold(e, node, heavy_first=True)  # a few arrays alive, whatever the depth

    def masks(rows: np.ndarray) -> np.ndarray:
        out = np.zeros((rows.shape[0], len(predicates)))
        with np.errstate(all="ignore"):
            for i, p in enumerate(predicates):
                x, y = expr(p.left, rows), expr(p.right, rows)
                out[:, i] = np.isnan(y - x if p.op in ("<", "<=") else x - y)
        return out

    return masks


_ARRAY_OPS = {"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide}


def _div(x: float, y: float) -> float:
    """IEEE division of Python floats (which raise ZeroDivisionError on y == 0)."""
    if y == 0.0:
        if x != x or x == 0.0:
            return math.nan
        return math.copysign(math.inf, x) * math.copysign(1.0, y)
    return x / y


def nan_mask_row(predicates: Sequence[A.Compare], columns: Sequence[str]) -> Callable[[Sequence[float]], List[float]]:
    """The same for one sample (a sequence of floats in `columns` order), in plain Python
    float arithmetic (IEEE double, like the engine): for the online monitor."""
    index = {name: i for i, name in enumerate(columns)}
    ops = {"+": operator.add, "-": operator.sub, "*": operator.mul, "/": _div}

    def compile_predicate(p: A.Compare) -> Callable:
        # Straight-line code over registers (no nested closures: any depth runs in a loop):
        # (function, register a, register b) per node, children first.
        code: List[Tuple[Callable, int, int]] = []

        def node(e, args):
            if isinstance(e, A.Num):
                v = float(e.value)
                code.append((lambda s, _a, _b, v=v: v, -1, -1))
            elif isinstance(e, A.Var):
                i = index[e.name]
                code.append((lambda s, _a, _b, i=i: s[i], -1, -1))
            elif isinstance(e, A.Neg):
                code.append((lambda s, a, _b: -a, args[0], -1))
            elif isinstance(e, A.Abs):
                code.append((lambda s, a, _b: abs(a), args[0], -1))
            elif isinstance(e, A.BinOp):
                op = ops[e.op]
                code.append((lambda s, a, b, op=op: op(a, b), args[0], args[1]))
            else:
                msg = f"not an expression: {e!r}"
                raise TypeError(msg)
            return len(code) - 1

        left, right = A.fold(p.left, node), A.fold(p.right, node)
        if p.op in ("<", "<="):
            left, right = right, left

        def check(s) -> float:
            reg = [0.0] * len(code)
            for k, (f, a, b) in enumerate(code):
                reg[k] = f(s, reg[a] if a >= 0 else 0.0, reg[b] if b >= 0 else 0.0)
            v = reg[left] - reg[right]
            return 1.0 if v != v else 0.0

        return check

    checks = [compile_predicate(p) for p in predicates]
    return lambda s: [check(s) for check in checks]
