"""Hypothesis strategies: random STL formulas (as AST) and random traces.

* `formulas(depth=4)`: every operator of the language (G F H O U S, bounded and unbounded
  intervals, ! & | -> <->, constants); predicates mostly `x < c` / `x > c` over the
  signals x, y, z, sometimes with arithmetic (`2*x - y < 1`, `abs(x) > 0.5`, `-y >= 1`).
* `traces(names, max_len=30)`: dict name -> float64 array, length 1..max_len, values from
  a few integers (so ties are frequent), sometimes halves, occasionally +-inf, never NaN.
* `formula_and_trace()`: (formula, trace) with the trace holding exactly the formula's
  signals (formulas without any signal are filtered out).
* `examples(n)`: n scaled by the environment variable STLROB_TEST_SCALE (default 1).
* `any_formulas()`: wider formulas for the parser's round trip (odd signal names, big and
  tiny numbers, nested arithmetic, large interval bounds).

The formula strategies never build `Neg(Num(c))`: the parser folds `-1` and `-(1)` to
`Num(-1)`, so that tree cannot come back from its own text (its value is the same).
"""

from __future__ import annotations

import functools
import math
import os

import numpy as np
from hypothesis import strategies as st
from stlrob import ast as A

SIGNALS = ("x", "y", "z")

# STLROB_TEST_SCALE=10 runs every property test with ten times its examples.
SCALE = float(os.environ.get("STLROB_TEST_SCALE", "1"))


def examples(n: int) -> int:
    """`n` examples, scaled by STLROB_TEST_SCALE."""
    return max(1, int(n * SCALE))


RESERVED = frozenset(
    "true false not and or implies iff G F U H O S always eventually until historically "
    "once since abs inf".split()
)

# ----------------------------------------------------------------------------- intervals


@functools.lru_cache(maxsize=None)
def intervals(max_lo: int = 3, max_width: int = 3, unbounded: bool = True):
    """Bounded [a,b] with a <= 3, b <= a+3, and (if unbounded) [a,inf] and [0,inf]."""
    bounded = st.integers(0, max_lo).flatmap(
        lambda a: st.integers(a, a + max_width).map(lambda b: A.Interval(a, b))
    )
    if not unbounded:
        return bounded
    return st.one_of(
        bounded,
        bounded,
        st.just(A.UNBOUNDED),
        st.integers(0, 3).map(lambda a: A.Interval(a, None)),
    )


# ----------------------------------------------------------------------------- predicates

_CONSTANTS = st.sampled_from([-2.0, -1.0, 0.0, 0.0, 0.5, 1.0, 2.0, 3.0])
_OPS = st.sampled_from(["<", "<=", ">", ">="])


def _var(names):
    return st.sampled_from(names).map(A.Var)


def _arith(names):
    """A few arithmetic shapes (IEEE-exact on the small values of `traces`)."""
    v = _var(names)
    num = st.sampled_from([2.0, 0.5, 3.0, 1.0]).map(A.Num)
    return st.one_of(
        st.builds(lambda c, a, b: A.BinOp("-", A.BinOp("*", c, a), b), num, v, v),  # 2*x - y
        st.builds(A.Abs, v),  # abs(x)
        st.builds(A.Neg, v),  # -x
        st.builds(lambda a, b: A.BinOp("+", a, b), v, v),  # x + y
        st.builds(lambda a, b: A.BinOp("-", a, b), v, v),  # x - y
        st.builds(lambda a, c: A.BinOp("/", a, c), v, st.sampled_from([2.0, 4.0, -2.0]).map(A.Num)),
        st.builds(lambda a, c: A.BinOp("*", a, c), v, num),
    )


@functools.lru_cache(maxsize=None)
def predicates(names=SIGNALS):
    simple = st.builds(lambda n, op, c: A.Compare(op, A.Var(n), A.Num(c)), st.sampled_from(names), _OPS, _CONSTANTS)
    flipped = st.builds(lambda n, op, c: A.Compare(op, A.Num(c), A.Var(n)), st.sampled_from(names), _OPS, _CONSTANTS)
    two = st.builds(lambda a, op, b: A.Compare(op, A.Var(a), A.Var(b)), st.sampled_from(names), _OPS,
                    st.sampled_from(names))
    arith = st.builds(lambda e, op, c: A.Compare(op, e, A.Num(c)), _arith(names), _OPS, _CONSTANTS)
    # Mostly simple: repeat the simple ones in the one_of.
    return st.one_of(simple, simple, simple, flipped, two, arith)


# ----------------------------------------------------------------------------- formulas

_UNARY_TEMPORAL = (A.Always, A.Eventually, A.Historically, A.Once)
_BOOLEAN = (A.And, A.Or, A.Implies, A.Iff)


@functools.lru_cache(maxsize=None)
def atoms(names=SIGNALS):
    return st.one_of(predicates(names), predicates(names), predicates(names), st.builds(A.Const, st.booleans()))


_KINDS = ["atom", "not", "unary", "unary", "unary", "bool", "bool", "until", "until"]


@functools.lru_cache(maxsize=None)
def formulas(depth: int = 4, names=SIGNALS, intervals_=None, past: bool = True):
    """Random formulas of at most `depth` operator levels above the atoms.

    past=False leaves out H, O and S (future-only formulas).  (Cached: hypothesis
    strategies are immutable, and building them anew for every draw is slow.)"""
    return _formulas(depth, tuple(names), intervals() if intervals_ is None else intervals_, past)


@st.composite
def _formulas(draw, depth, names, ivals, past):
    kind = draw(st.sampled_from(_KINDS)) if depth > 0 else "atom"
    if kind == "atom":
        return draw(atoms(names))
    sub = formulas(depth - 1, names, ivals, past)
    if kind == "not":
        return A.Not(draw(sub))
    if kind == "unary":
        ops = _UNARY_TEMPORAL if past else (A.Always, A.Eventually)
        return draw(st.sampled_from(ops))(draw(sub), draw(ivals))
    if kind == "bool":
        return draw(st.sampled_from(_BOOLEAN))(draw(sub), draw(sub))
    ops = (A.Until, A.Since) if past else (A.Until,)
    return draw(st.sampled_from(ops))(draw(sub), draw(sub), draw(ivals))


def future_formulas(depth: int = 4, names=SIGNALS):
    """Formulas without past operators (H, O, S)."""
    return formulas(depth, names, past=False)


# ----------------------------------------------------------------------------- traces

_BASE = [-2.0, -1.0, 0.0, 1.0, 2.0, 3.0]
_VALUES = st.sampled_from(_BASE)
_VALUES_HALVES = st.sampled_from(_BASE + [0.5, -0.5, 1.5, 2.5, -1.5])
_VALUES_INF = st.sampled_from(_BASE + [0.5, math.inf, -math.inf])


@st.composite
def traces(draw, names=SIGNALS, min_len: int = 1, max_len: int = 30):
    """dict name -> float64 array of one common length; ties frequent, never NaN."""
    n = draw(st.integers(min_len, max_len))
    kind = draw(st.integers(0, 9))
    values = _VALUES_INF if kind == 0 else _VALUES_HALVES if kind <= 3 else _VALUES
    return {name: np.array(draw(st.lists(values, min_size=n, max_size=n)), dtype=np.float64) for name in names}


@functools.lru_cache(maxsize=None)
def _with_signals(strategy):
    return strategy.filter(lambda g: len(g.signals()) > 0)


@st.composite
def formula_and_trace(draw, depth: int = 4, max_len: int = 30, formula_strategy=None):
    """(formula, trace) where the trace has exactly the formula's signals."""
    strategy = formulas(depth) if formula_strategy is None else formula_strategy
    f = draw(_with_signals(strategy))
    trace = draw(traces(f.signals(), max_len=max_len))
    return f, trace


def as_rows(trace, names):
    """(T, len(names)) float64 array, columns in the order of `names`."""
    return np.column_stack([np.asarray(trace[n], dtype=np.float64) for n in names]) if names else None


def as_structured(trace, names):
    arr = np.zeros(len(trace[names[0]]), dtype=[(n, "f8") for n in names])
    for n in names:
        arr[n] = trace[n]
    return arr


# ----------------------------------------------------------------------------- parser fuzzing

_ODD_NAMES = ["x", "y", "v", "speed", "Gx", "F_1", "_t", "always_on", "U2", "S_", "trueish", "abs1", "inf0", "iff_",
              "H9"]


@functools.lru_cache(maxsize=None)
def signal_names():
    generated = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,6}", fullmatch=True).filter(lambda s: s not in RESERVED)
    return st.one_of(st.sampled_from(_ODD_NAMES), generated)


@functools.lru_cache(maxsize=None)
def numbers():
    """Finite non-negative and negative floats whose repr round-trips through the parser."""
    return st.one_of(
        st.integers(-1000, 1000).map(float),
        st.sampled_from([0.5, 0.1, 1e-7, 1e20, 123.456, 2.5e-300, 1e16, 12345678901234567.0, -0.25]),
        st.floats(allow_nan=False, allow_infinity=False, width=64),
    )


_EXPR_KINDS = ["leaf", "neg", "abs", "bin", "bin"]


@functools.lru_cache(maxsize=None)
def expressions(depth: int = 3):
    """Nested arithmetic over odd signal names and any finite numbers."""
    return _expressions(depth)


@st.composite
def _expressions(draw, depth):
    kind = draw(st.sampled_from(_EXPR_KINDS)) if depth > 0 else "leaf"
    if kind == "leaf":
        return draw(st.one_of(signal_names().map(A.Var), numbers().map(A.Num)))
    sub = expressions(depth - 1)
    if kind == "neg":
        # Neg of a number is folded by the parser (see the module docstring).
        arg = draw(sub)
        return arg if isinstance(arg, A.Num) else A.Neg(arg)
    if kind == "abs":
        return A.Abs(draw(sub))
    return A.BinOp(draw(st.sampled_from("+-*/")), draw(sub), draw(sub))


@functools.lru_cache(maxsize=None)
def any_intervals():
    big = st.integers(0, 10**6).flatmap(
        lambda a: st.one_of(st.none(), st.integers(a, a + 10**6)).map(lambda b: A.Interval(a, b)))
    return st.one_of(intervals(), big)


@functools.lru_cache(maxsize=None)
def any_formulas(depth: int = 4):
    """Wider formulas for the parser: odd names, any finite numbers, big bounds."""
    return _any_formulas(depth)


@st.composite
def _any_formulas(draw, depth):
    kind = draw(st.sampled_from(_KINDS)) if depth > 0 else "atom"
    if kind == "atom":
        if draw(st.integers(0, 4)) == 0:
            return A.Const(draw(st.booleans()))
        return A.Compare(draw(_OPS), draw(expressions(2)), draw(expressions(2)))
    sub = any_formulas(depth - 1)
    ivals = any_intervals()
    if kind == "not":
        return A.Not(draw(sub))
    if kind == "unary":
        return draw(st.sampled_from(_UNARY_TEMPORAL))(draw(sub), draw(ivals))
    if kind == "bool":
        return draw(st.sampled_from(_BOOLEAN))(draw(sub), draw(sub))
    return draw(st.sampled_from((A.Until, A.Since)))(draw(sub), draw(sub), draw(ivals))


# ----------------------------------------------------------------------------- gradients


@st.composite
def continuous_traces(draw, names=SIGNALS, min_len: int = 1, max_len: int = 12):
    """dict name -> float64 array of standard normal samples (seeded by hypothesis):
    distinct values with probability 1, so the min/max semantics has no ties and is
    differentiable at the drawn point (for gradient tests)."""
    n = draw(st.integers(min_len, max_len))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return {name: rng.standard_normal(n) for name in names}
