"""Brute-force reference semantics for stlrob, written from docs/semantics.md only.

This module is the test oracle: it never calls the C++ engine.  It evaluates a formula
(the frozen-dataclass AST of `stlrob.ast`) on a trace, a dict name -> 1-D float array
(all of equal length N >= 1), and returns the four outputs of the doc's *What the
monitor reports*:

* `signal(f, trace)[t]`  = rho(f, t) on the whole trace;
* `suffix(f, trace)[t]`  = rho(f, 0) on the sub-trace s_t .. s_{N-1} (re-evaluated);
* `prefix(f, trace)[t]`  = rho(f, 0) on the sub-trace s_0 .. s_t     (re-evaluated);
* `robustness(f, trace)` = signal[0].

Options, as in the doc: `boundary` "clip" | "pad", `until` "nonstrict" | "strict",
`rho_max` (default +inf; the value of `true`, and of an empty window).

Two independent evaluators live here:

* `_Fast`: each node is evaluated to a numpy array over a position range at once
  (window matrices, `np.minimum.accumulate` for the until/since inner minimum).  The
  public functions use it.
* `_Literal`: plain Python recursion rho(node, t) with memoization, one position at a
  time, following the tables of the doc line by line.  Slow; tests/test_reference.py
  checks that the two agree on small random inputs.

Boundary "pad" (the trace extended forever in both directions with its end samples):
every sub-formula of a formula evaluated on such a trace is constant far enough to the
right of N-1 and far enough to the left of 0 (its *horizon*; each temporal operator
adds at most b, or a+1 when b = inf).  So the evaluation is done on the trace padded by
a margin M on both sides, with M = `pad_margin(f)` = 2 * sum over temporal operators of
(a + (b, or a if b = inf) + 1) + 2, far beyond any horizon:

* `_Fast` evaluates every node on the padded range [-M, N-1+M]; a read outside that range
  returns the edge value (exact, because each node is constant beyond the range), and an
  unbounded window is cut at one position past the padded end.  Note that this is not
  the same as clamping the window *positions* to the padded range: with
  `until="strict"`, clamping t' onto t at the edge would turn the term
  min(q(t'), min_{[t,t')} p) into min(q(t), +rho_max) and leak a wrong value into every
  unbounded window that reaches the edge.
* `_Literal` reads signals at clamped indices (the infinite padded trace), evaluates
  sub-formulas at any integer position it needs, and cuts an unbounded window one
  position past N-1+M (future) or before -M (past).

tests/test_reference.py checks that doubling M changes nothing.

Expressions are evaluated with numpy float64 exactly as written (`a - b` is `a - b`, no
reassociation); a predicate `e1 < e2` is `e2 - e1` and `e1 > e2` is `e1 - e2`.  A NaN in a
used signal, or produced by the arithmetic (0/0, inf - inf, 0 * inf), raises
`ReferenceNaN` (a ValueError) through `nan_check`.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Dict, Mapping

import numpy as np

try:  # the tests put python/ on sys.path in conftest.py; be importable on its own too
    from stlrob import ast as A
except ImportError:  # pragma: no cover
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))
    from stlrob import ast as A

__all__ = [
    "ReferenceNaN",
    "nan_check",
    "pad_margin",
    "signal",
    "suffix",
    "prefix",
    "robustness",
    "signal_literal",
    "suffix_literal",
    "prefix_literal",
]

BOUNDARIES = ("clip", "pad")
UNTILS = ("nonstrict", "strict")

_FUTURE = (A.Always, A.Eventually)
_PAST = (A.Historically, A.Once)
_TEMPORAL = (A.Always, A.Eventually, A.Historically, A.Once, A.Until, A.Since)


class ReferenceNaN(ValueError):
    """A NaN in the trace or produced by predicate arithmetic."""


def nan_check(values, what: str = "value") -> None:
    """Raise ReferenceNaN if `values` (array or scalar) contains a NaN."""
    arr = np.asarray(values, dtype=np.float64)
    if np.isnan(arr).any():
        first = int(np.flatnonzero(np.isnan(arr.ravel()))[0])
        msg = f"NaN in {what} at index {first}"
        raise ReferenceNaN(msg)


# ----------------------------------------------------------------------------- helpers


def pad_margin(f: A.Formula) -> int:
    """A generous pad margin: 2 * sum(a + (b or a if inf) + 1) + 2 over temporal nodes."""
    total = 0
    for node in f.walk():
        if isinstance(node, _TEMPORAL):
            a, b = node.interval.lo, node.interval.hi
            total += a + (a if b is None else b) + 1
    return 2 * total + 2


def _check_options(boundary, until, rho_max):
    if boundary not in BOUNDARIES:
        msg = f"boundary must be one of {BOUNDARIES}, got {boundary!r}"
        raise ValueError(msg)
    if until not in UNTILS:
        msg = f"until must be one of {UNTILS}, got {until!r}"
        raise ValueError(msg)
    rho_max = float(rho_max)
    if not rho_max > 0:
        msg = f"rho_max must be positive, got {rho_max}"
        raise ValueError(msg)
    return rho_max


def _as_trace(f: A.Formula, trace: Mapping[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """Validate the trace: equal-length 1-D float64 arrays, N >= 1, no NaN in used signals."""
    out = {}
    n = None
    for name, col in trace.items():
        arr = np.asarray(col, dtype=np.float64)
        if arr.ndim != 1:
            msg = f"signal {name!r} must be 1-D, got shape {arr.shape}"
            raise ValueError(msg)
        if n is None:
            n = arr.shape[0]
        elif arr.shape[0] != n:
            msg = f"signal {name!r} has length {arr.shape[0]}, expected {n}"
            raise ValueError(msg)
        out[name] = arr
    if n is None or n < 1:
        msg = "the trace must have at least one signal and one sample"
        raise ValueError(msg)
    for name in f.signals():
        if name not in out:
            msg = f"signal {name!r} missing from the trace"
            raise KeyError(msg)
        nan_check(out[name], f"signal {name!r}")
    return out


def _trace_len(trace: Dict[str, np.ndarray]) -> int:
    return next(iter(trace.values())).shape[0]


def _slice(trace: Dict[str, np.ndarray], lo: int, hi: int) -> Dict[str, np.ndarray]:
    return {k: v[lo:hi] for k, v in trace.items()}


def _expr(e: A.Expr, trace: Dict[str, np.ndarray]):
    """Evaluate an expression on every sample, IEEE float64, exactly as written."""
    if isinstance(e, A.Num):
        return np.float64(e.value)
    if isinstance(e, A.Var):
        return trace[e.name]
    if isinstance(e, A.Neg):
        return -_expr(e.arg, trace)
    if isinstance(e, A.Abs):
        return np.abs(_expr(e.arg, trace))
    if isinstance(e, A.BinOp):
        left, right = _expr(e.left, trace), _expr(e.right, trace)
        if e.op == "+":
            return left + right
        if e.op == "-":
            return left - right
        if e.op == "*":
            return left * right
        if e.op == "/":
            return left / right
    msg = f"not an expression: {e!r}"
    raise TypeError(msg)


def _predicate(f: A.Compare, trace: Dict[str, np.ndarray]) -> np.ndarray:
    n = _trace_len(trace)
    with np.errstate(all="ignore"):
        left, right = _expr(f.left, trace), _expr(f.right, trace)
        value = right - left if f.op in ("<", "<=") else left - right
    value = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()
    nan_check(value, f"predicate {f}")
    return value


def _predicates(f: A.Formula, trace) -> Dict[A.Formula, np.ndarray]:
    """Every predicate of f on the whole trace (one NaN check before any evaluation)."""
    return {node: _predicate(node, trace) for node in f.walk() if isinstance(node, A.Compare)}


# ----------------------------------------------------------------------------- fast evaluator


class _Fast:
    """Every node evaluated on the positions [lo, hi] at once (numpy arrays)."""

    def __init__(self, preds, n, boundary, until, rho_max, margin):
        self.preds, self.n = preds, n
        self.pad = boundary == "pad"
        self.strict = until == "strict"
        self.rho_max = rho_max
        self.lo = -margin if self.pad else 0
        self.hi = n - 1 + margin if self.pad else n - 1
        self.pos = np.arange(self.lo, self.hi + 1)
        self.size = self.hi - self.lo + 1
        self.memo: Dict[A.Formula, np.ndarray] = {}

    def at(self, values: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """values[positions], a read outside [lo, hi] returning the edge value (pad)."""
        return values[np.clip(positions - self.lo, 0, self.size - 1)]

    def valid(self, positions: np.ndarray) -> np.ndarray:
        return (positions >= self.lo) & (positions <= self.hi)

    def eval(self, f: A.Formula) -> np.ndarray:
        if f not in self.memo:
            self.memo[f] = self._eval(f)
        return self.memo[f]

    def _eval(self, f):
        rm = self.rho_max
        if isinstance(f, A.Const):
            return np.full(self.size, rm if f.value else -rm)
        if isinstance(f, A.Compare):
            # The padded trace: s_t = s_0 for t < 0 and s_{N-1} for t > N-1.
            return self.preds[f][np.clip(self.pos, 0, self.n - 1)]
        if isinstance(f, A.Not):
            return -self.eval(f.arg)
        if isinstance(f, (A.And, A.Or, A.Implies, A.Iff)):
            a, b = self.eval(f.left), self.eval(f.right)
            if isinstance(f, A.And):
                return np.minimum(a, b)
            if isinstance(f, A.Or):
                return np.maximum(a, b)
            if isinstance(f, A.Implies):
                return np.maximum(-a, b)
            return np.minimum(np.maximum(-a, b), np.maximum(a, -b))
        if isinstance(f, (A.Always, A.Eventually, A.Historically, A.Once)):
            return self._window(f)
        if isinstance(f, A.Until):
            return self._until(f, past=False)
        if isinstance(f, A.Since):
            return self._until(f, past=True)
        msg = f"not a formula: {f!r}"
        raise TypeError(msg)

    def _offsets(self, a: int, b):
        """Distances d = |t' - t| covered by [a, b]; an unbounded b is cut past the range."""
        if b is None:
            b = a + self.size + 1  # reaches one position beyond either end of the range
        return np.arange(a, b + 1)

    def _window(self, f):
        a, b = f.interval.lo, f.interval.hi
        child = self.eval(f.arg)
        sign = 1 if isinstance(f, _FUTURE) else -1
        positions = self.pos[:, None] + sign * self._offsets(a, b)[None, :]
        values = self.at(child, positions)
        is_min = isinstance(f, (A.Always, A.Historically))
        empty_value = self.rho_max if is_min else -self.rho_max
        if self.pad:  # windows never empty; reads past the range are the (constant) edge
            return values.min(axis=1) if is_min else values.max(axis=1)
        ok = self.valid(positions)
        fill = np.inf if is_min else -np.inf
        values = np.where(ok, values, fill)
        out = values.min(axis=1) if is_min else values.max(axis=1)
        return np.where(ok.any(axis=1), out, empty_value)

    def _until(self, f, past: bool):
        a, b = f.interval.lo, f.interval.hi
        p, q = self.eval(f.left), self.eval(f.right)
        sign = -1 if past else 1
        dist = np.arange(0, self._offsets(a, b)[-1] + 1)  # 0 .. max distance
        positions = self.pos[:, None] + sign * dist[None, :]  # t, t+-1, t+-2, ...
        pv, qv = self.at(p, positions), self.at(q, positions)
        if not self.pad:
            # Clip: only positions inside [0, N-1] exist.  Reads beyond are never used
            # by a valid term (the inner range lies between t and t'), but keep them
            # out of the running minimum anyway.
            ok = self.valid(positions)
            pv = np.where(ok, pv, np.inf)
        run = np.minimum.accumulate(pv, axis=1)  # run[:, d] = min p over t..t+-d
        if self.strict:
            # inner range [t, t') (until) or (t', t] (since); empty for d = 0 -> +rho_max
            inner = np.concatenate([np.full((self.size, 1), self.rho_max), run[:, :-1]], axis=1)
        else:
            inner = run
        terms = np.minimum(qv, inner)[:, a:]
        if self.pad:
            return terms.max(axis=1)
        ok = ok[:, a:]
        if b is not None:
            ok = ok[:, : b - a + 1]
            terms = terms[:, : b - a + 1]
        out = np.where(ok, terms, -np.inf).max(axis=1)
        return np.where(ok.any(axis=1), out, -self.rho_max)

    def report(self, f) -> np.ndarray:
        """rho(f, t) for t = 0 .. N-1."""
        values = self.eval(f)
        return values[-self.lo : -self.lo + self.n].copy()


# ----------------------------------------------------------------------------- literal evaluator


class _Literal:
    """rho(f, t) one position at a time, straight from the tables of docs/semantics.md."""

    def __init__(self, preds, n, boundary, until, rho_max, margin):
        self.preds, self.n = preds, n
        self.pad = boundary == "pad"
        self.strict = until == "strict"
        self.rho_max = rho_max
        self.margin = margin
        self.memo: Dict[tuple, float] = {}

    def rho(self, f, t: int) -> float:
        key = (f, t)
        if key not in self.memo:
            self.memo[key] = self._rho(f, t)
        return self.memo[key]

    def _future_window(self, t, interval):
        lo = t + interval.lo
        if interval.hi is not None:
            hi = t + interval.hi
        else:  # unbounded: cut one position past the padded end (constant beyond)
            hi = max(lo, self.n - 1 + self.margin) + 1 if self.pad else self.n - 1
        if not self.pad:
            hi = min(hi, self.n - 1)
        return range(lo, hi + 1)  # empty if lo > hi

    def _past_window(self, t, interval):
        hi = t - interval.lo
        if interval.hi is not None:
            lo = t - interval.hi
        else:
            lo = min(hi, -self.margin) - 1 if self.pad else 0
        if not self.pad:
            lo = max(lo, 0)
        return range(lo, hi + 1)

    def _rho(self, f, t):
        rm = self.rho_max
        if isinstance(f, A.Const):
            return rm if f.value else -rm
        if isinstance(f, A.Compare):
            return float(self.preds[f][min(max(t, 0), self.n - 1)])
        if isinstance(f, A.Not):
            return -self.rho(f.arg, t)
        if isinstance(f, A.And):
            return min(self.rho(f.left, t), self.rho(f.right, t))
        if isinstance(f, A.Or):
            return max(self.rho(f.left, t), self.rho(f.right, t))
        if isinstance(f, A.Implies):
            return max(-self.rho(f.left, t), self.rho(f.right, t))
        if isinstance(f, A.Iff):
            a, b = self.rho(f.left, t), self.rho(f.right, t)
            return min(max(-a, b), max(a, -b))
        if isinstance(f, A.Always):
            return min((self.rho(f.arg, s) for s in self._future_window(t, f.interval)), default=rm)
        if isinstance(f, A.Eventually):
            return max((self.rho(f.arg, s) for s in self._future_window(t, f.interval)), default=-rm)
        if isinstance(f, A.Historically):
            return min((self.rho(f.arg, s) for s in self._past_window(t, f.interval)), default=rm)
        if isinstance(f, A.Once):
            return max((self.rho(f.arg, s) for s in self._past_window(t, f.interval)), default=-rm)
        if isinstance(f, A.Until):
            terms = []
            for s in self._future_window(t, f.interval):
                inner = range(t, s) if self.strict else range(t, s + 1)  # [t, t') or [t, t']
                left = min((self.rho(f.left, u) for u in inner), default=rm)
                terms.append(min(self.rho(f.right, s), left))
            return max(terms, default=-rm)
        if isinstance(f, A.Since):
            terms = []
            for s in self._past_window(t, f.interval):
                inner = range(s + 1, t + 1) if self.strict else range(s, t + 1)  # (t', t] or [t', t]
                left = min((self.rho(f.left, u) for u in inner), default=rm)
                terms.append(min(self.rho(f.right, s), left))
            return max(terms, default=-rm)
        msg = f"not a formula: {f!r}"
        raise TypeError(msg)

    def report(self, f) -> np.ndarray:
        return np.array([self.rho(f, t) for t in range(self.n)], dtype=np.float64)


# ----------------------------------------------------------------------------- public API


def _signal(evaluator, f, trace, boundary, until, rho_max, margin):
    preds = _predicates(f, trace)
    n = _trace_len(trace)
    if margin is None:
        margin = pad_margin(f)
    return evaluator(preds, n, boundary, until, rho_max, margin).report(f)


def _prepare(f, trace, boundary, until, rho_max):
    if isinstance(f, str):
        from stlrob.parser import parse

        f = parse(f)
    rho_max = _check_options(boundary, until, rho_max)
    return f, _as_trace(f, trace), rho_max


def signal(f, trace, boundary="clip", until="nonstrict", rho_max=math.inf, *, margin=None, literal=False):
    """rho(f, t) for every t of the trace (array of shape (N,))."""
    f, trace, rho_max = _prepare(f, trace, boundary, until, rho_max)
    return _signal(_Literal if literal else _Fast, f, trace, boundary, until, rho_max, margin)


def suffix(f, trace, boundary="clip", until="nonstrict", rho_max=math.inf, *, margin=None, literal=False):
    """suffix[t] = rho(f, 0) on s_t .. s_{N-1}, re-evaluated on each sub-trace."""
    f, trace, rho_max = _prepare(f, trace, boundary, until, rho_max)
    _predicates(f, trace)  # NaN check on the whole trace first
    ev = _Literal if literal else _Fast
    n = _trace_len(trace)
    return np.array(
        [_signal(ev, f, _slice(trace, t, n), boundary, until, rho_max, margin)[0] for t in range(n)],
        dtype=np.float64,
    )


def prefix(f, trace, boundary="clip", until="nonstrict", rho_max=math.inf, *, margin=None, literal=False):
    """prefix[t] = rho(f, 0) on s_0 .. s_t, re-evaluated on each sub-trace."""
    f, trace, rho_max = _prepare(f, trace, boundary, until, rho_max)
    _predicates(f, trace)
    ev = _Literal if literal else _Fast
    n = _trace_len(trace)
    return np.array(
        [_signal(ev, f, _slice(trace, 0, t + 1), boundary, until, rho_max, margin)[0] for t in range(n)],
        dtype=np.float64,
    )


def robustness(f, trace, boundary="clip", until="nonstrict", rho_max=math.inf, *, margin=None, literal=False) -> float:
    """rho(f, 0) on the whole trace."""
    return float(signal(f, trace, boundary, until, rho_max, margin=margin, literal=literal)[0])


def signal_literal(f, trace, boundary="clip", until="nonstrict", rho_max=math.inf, *, margin=None):
    return signal(f, trace, boundary, until, rho_max, margin=margin, literal=True)


def suffix_literal(f, trace, boundary="clip", until="nonstrict", rho_max=math.inf, *, margin=None):
    return suffix(f, trace, boundary, until, rho_max, margin=margin, literal=True)


def prefix_literal(f, trace, boundary="clip", until="nonstrict", rho_max=math.inf, *, margin=None):
    return prefix(f, trace, boundary, until, rho_max, margin=margin, literal=True)


def has_past(f: A.Formula) -> bool:
    return any(isinstance(node, (A.Historically, A.Once, A.Since)) for node in f.walk())
