"""Self-tests of the brute-force reference (tests/reference.py); no engine involved.

* hand-computed values (worked out on paper from docs/semantics.md, see the comments);
* the two independent evaluators (vectorized and position-by-position) agree;
* pad results do not change when the pad margin is doubled;
* pad == clip on a trace physically padded far beyond the horizon (bounded formulas);
* suffix == signal for future-only formulas; prefix[-1] == suffix[0] == signal[0];
* identities: F == true U, O == true S, G == !F!, H == !O!, strict == nonstrict when
  there is no until/since.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import reference as R
import strategies as S
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from stlrob import ast as A
from stlrob.parser import parse

inf = math.inf
MODES = [(b, u) for b in R.BOUNDARIES for u in R.UNTILS]


def arr(*values):
    return np.array(values, dtype=np.float64)


def eq(a, b):
    np.testing.assert_array_equal(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))


# ----------------------------------------------------------------------------- hand-computed

PHI_RUN = "G(x<1 & (!(v<2) -> F[1,5] v<2))"
# v<2 is 2-v = [2,-1,-2,-1.5,-1,-0.5,0.5,2]; F[1,5] of it (clip) = [-.5,.5,2,2,2,2,2,-inf];
# !(v<2) -> F.. = max(2-v, F..) = [2,.5,2,2,2,2,2,2]; x<1 is 1-x = [1,1,1,.75,1,1,1,1];
# the conjunction is [1,.5,1,.75,1,1,1,1] and G of it is the running minimum from the right.
PHI_RUN_TRACE = {"x": arr(0, 0, 0, 0.25, 0, 0, 0, 0), "v": arr(0, 3, 4, 3.5, 3, 2.5, 1.5, 0)}
PHI_RUN_SIGNAL = arr(0.5, 0.5, 0.75, 0.75, 1, 1, 1, 1)
# prefix[t]: truncated after t the F[1,5] windows of the last positions are cut (clip) or
# see the repeated last sample (pad); both give, worked out position by position:
PHI_RUN_PREFIX = arr(1, -1, -2, -1.5, -1, -0.5, 0.5, 0.5)


@pytest.mark.parametrize("boundary", R.BOUNDARIES)
def test_phi_run(boundary):
    f = parse(PHI_RUN)
    eq(R.signal(f, PHI_RUN_TRACE, boundary), PHI_RUN_SIGNAL)
    eq(R.suffix(f, PHI_RUN_TRACE, boundary), PHI_RUN_SIGNAL)  # future-only
    eq(R.prefix(f, PHI_RUN_TRACE, boundary), PHI_RUN_PREFIX)
    assert R.robustness(f, PHI_RUN_TRACE, boundary) == 0.5


def test_eventually_argus_case():
    # F[0,2](x>0) on x=[0,0,0,0,5,0]: window [0,2] at t=0 holds only zeros (argus gives 5).
    x = {"x": arr(0, 0, 0, 0, 5, 0)}
    for boundary in R.BOUNDARIES:
        eq(R.signal("F[0,2](x>0)", x, boundary), [0, 0, 5, 5, 5, 0])
        assert R.robustness("F[0,2](x>0)", x, boundary) == 0


def test_clip_vs_pad_at_the_end():
    x = {"x": arr(1, 2, 3)}
    eq(R.signal("F[1,5](x>0)", x, "clip"), [3, 3, -inf])
    eq(R.signal("F[1,5](x>0)", x, "pad"), [3, 3, 3])
    eq(R.signal("G[1,5](x>0)", x, "clip"), [2, 3, inf])
    eq(R.signal("G[1,5](x>0)", x, "pad"), [2, 3, 3])
    eq(R.signal("F[1,5](x>0)", x, "clip", rho_max=5), [3, 3, -5])
    eq(R.signal("G[1,5](x>0)", x, "clip", rho_max=5), [2, 3, 5])
    # past windows at the start
    eq(R.signal("O[1,2](x>0)", x, "clip"), [-inf, 1, 2])
    eq(R.signal("O[1,2](x>0)", x, "pad"), [1, 1, 2])
    eq(R.signal("H[1,2](x>0)", x, "clip", rho_max=5), [5, 1, 1])
    eq(R.signal("H[0,2](x>0)", x, "pad"), [1, 1, 1])


def test_strict_vs_nonstrict_until():
    tr = {"x": arr(-1, -1), "y": arr(1, -1)}
    # nonstrict: t'=0 term min(q0, p0) = -1; strict: min(q0, +rho_max) = 1.
    for boundary in R.BOUNDARIES:
        eq(R.signal("x>0 U y>0", tr, boundary, "nonstrict"), [-1, -1])
        eq(R.signal("x>0 U y>0", tr, boundary, "strict"), [1, -1])
        eq(R.signal("x>0 U y>0", tr, boundary, "strict", rho_max=0.5), [0.5, -1])
    # since, mirrored: at t=1 the t'=1 term is min(q1, p1) or min(q1, +rho_max).
    tr = {"x": arr(-1, -1), "y": arr(-1, 1)}
    eq(R.signal("x>0 S y>0", tr, "clip", "nonstrict"), [-1, -1])
    eq(R.signal("x>0 S y>0", tr, "clip", "strict"), [-1, 1])


def test_until_hand():
    # p = x+1 = [1,1,1,1,6,1], q = x-3 = [-3,-3,-3,-3,2,-3]
    tr = {"x": arr(0, 0, 0, 0, 5, 0)}
    f = "(x>-1) U[1,inf] (x>3)"
    for until in R.UNTILS:
        eq(R.signal(f, tr, "clip", until), [1, 1, 1, 1, -3, -inf])
        eq(R.signal(f, tr, "pad", until), [1, 1, 1, 1, -3, -3])
    g = "(x>-1) S (x>3)"
    eq(R.signal(g, tr, "clip"), [-3, -3, -3, -3, 2, 1])
    eq(R.suffix(g, tr, "clip"), [-3, -3, -3, -3, 2, -3])
    eq(R.prefix(g, tr, "clip"), [-3, -3, -3, -3, -3, -3])
    # bounded until: t' in [t+1, t+2]
    f = "(x<6) U[1,2] (x>3)"  # p = 6-x = [6,6,6,6,1,6]
    eq(R.signal(f, tr, "clip"), [-3, -3, 1, 1, -3, -inf])


def test_empty_window_rho_max():
    tr = {"x": arr(1, 2)}
    for f, value in [("F[1,5] x>0", -5), ("G[1,5] x>0", 5), ("x>0 U[1,2] x>0", -5), ("F[3,4] x>0", -5)]:
        assert R.signal(f, tr, "clip", rho_max=5)[-1] == value
    for f, value in [("O[1,5] x>0", -5), ("H[1,5] x>0", 5), ("x>0 S[1,2] x>0", -5)]:
        assert R.signal(f, tr, "clip", rho_max=5)[0] == value
    assert R.robustness("true", tr, rho_max=5) == 5
    assert R.robustness("false", tr, rho_max=5) == -5
    assert R.robustness("!true", tr) == -inf


def test_past_suffix_differs_from_signal():
    tr = {"x": arr(1, -1, -1)}
    eq(R.signal("O(x>0)", tr), [1, 1, 1])
    eq(R.suffix("O(x>0)", tr), [1, -1, -1])
    eq(R.prefix("O(x>0)", tr), [1, 1, 1])
    eq(R.suffix("F[0,1] O(x>0)", tr), [1, -1, -1])
    eq(R.signal("F[0,1] O(x>0)", tr), [1, 1, 1])


def test_predicate_arithmetic_as_written():
    tr = {"x": arr(0.1, 1e16, -3), "y": arr(0.2, 1, 2)}
    f = parse("2*x - y < 0.3")  # robustness 0.3 - (2*x - y)
    expected = 0.3 - (2 * tr["x"] - tr["y"])
    eq(R.signal(f, tr), expected)
    eq(R.signal("abs(x) > 0.5", tr), np.abs(tr["x"]) - 0.5)
    eq(R.signal("x / y >= -x", tr), tr["x"] / tr["y"] - (-tr["x"]))
    eq(R.signal("x + y <= x", tr), tr["x"] - (tr["x"] + tr["y"]))


def test_boolean_connectives():
    tr = {"a": arr(1, -2, 3), "b": arr(-1, 2, 4)}
    eq(R.signal("a>0 & b>0", tr), [-1, -2, 3])
    eq(R.signal("a>0 | b>0", tr), [1, 2, 4])
    eq(R.signal("a>0 -> b>0", tr), [-1, 2, 4])
    eq(R.signal("a>0 <-> b>0", tr), [-1, -2, 3])
    eq(R.signal("!(a>0)", tr), [-1, 2, -3])


def test_infinite_values():
    tr = {"x": arr(inf, -inf, 0)}
    eq(R.signal("x > 0", tr), [inf, -inf, 0])
    eq(R.signal("F(x > 0)", tr), [inf, 0, 0])
    eq(R.signal("G(x > 0)", tr), [-inf, -inf, 0])


def test_nan_raises():
    with pytest.raises(R.ReferenceNaN):
        R.signal("x > 0", {"x": arr(0, math.nan)})
    with pytest.raises(R.ReferenceNaN):
        R.signal("x / y > 0", {"x": arr(1, 0), "y": arr(1, 0)})  # 0/0
    with pytest.raises(R.ReferenceNaN):
        R.signal("x - y > 0", {"x": arr(inf), "y": arr(inf)})  # inf - inf
    assert isinstance(R.ReferenceNaN("m"), ValueError)
    # an unused signal may hold anything
    eq(R.signal("x > 0", {"x": arr(1, 2), "w": arr(math.nan, 0)}), [1, 2])


# ----------------------------------------------------------------------------- properties

small = S.formula_and_trace(depth=3, max_len=10)


@settings(max_examples=S.examples(100))
@given(small, st.sampled_from(MODES), st.sampled_from([inf, 5.0]))
def test_fast_equals_literal(pair, mode, rho_max):
    f, tr = pair
    boundary, until = mode
    try:
        fast = R.signal(f, tr, boundary, until, rho_max)
    except R.ReferenceNaN:
        assume(False)
    eq(fast, R.signal_literal(f, tr, boundary, until, rho_max))
    eq(R.suffix(f, tr, boundary, until, rho_max), R.suffix_literal(f, tr, boundary, until, rho_max))
    eq(R.prefix(f, tr, boundary, until, rho_max), R.prefix_literal(f, tr, boundary, until, rho_max))


@settings(max_examples=S.examples(80))
@given(S.formula_and_trace(depth=4, max_len=15), st.sampled_from(R.UNTILS))
def test_pad_margin_invariance(pair, until):
    f, tr = pair
    m = R.pad_margin(f)
    try:
        base = R.signal(f, tr, "pad", until, margin=m)
    except R.ReferenceNaN:
        assume(False)
    eq(R.signal(f, tr, "pad", until, margin=2 * m), base)
    eq(R.suffix(f, tr, "pad", until, margin=2 * m), R.suffix(f, tr, "pad", until, margin=m))
    eq(R.prefix(f, tr, "pad", until, margin=2 * m), R.prefix(f, tr, "pad", until, margin=m))


@settings(max_examples=S.examples(40))
@given(S.formula_and_trace(depth=3, max_len=8), st.sampled_from(R.UNTILS))
def test_pad_margin_invariance_literal(pair, until):
    f, tr = pair
    m = R.pad_margin(f)
    try:
        base = R.signal_literal(f, tr, "pad", until, margin=m)
    except R.ReferenceNaN:
        assume(False)
    eq(R.signal_literal(f, tr, "pad", until, margin=2 * m), base)


def _bounded_only(f):
    return all(n.interval.bounded for n in f.walk() if hasattr(n, "interval"))


@settings(max_examples=S.examples(100))
@given(
    S.formula_and_trace(depth=4, max_len=15, formula_strategy=S.formulas(4, intervals_=S.intervals(unbounded=False))),
    st.sampled_from(R.UNTILS),
)
def test_pad_equals_clip_on_padded_trace(pair, until):
    # With bounded windows only, rho(f, t) depends on positions within sum(b) of t; on a
    # trace physically padded by more than that, clip mode in the middle equals pad mode.
    f, tr = pair
    assert _bounded_only(f)
    width = sum(n.interval.hi for n in f.walk() if hasattr(n, "interval")) + 1
    n = len(next(iter(tr.values())))
    padded = {k: np.pad(v, width, mode="edge") for k, v in tr.items()}
    try:
        expected = R.signal(f, tr, "pad", until)
    except R.ReferenceNaN:
        assume(False)
    eq(R.signal(f, padded, "clip", until)[width : width + n], expected)


@settings(max_examples=S.examples(60))
@given(S.formula_and_trace(formula_strategy=S.future_formulas(4), max_len=15), st.sampled_from(MODES),
       st.sampled_from([inf, 5.0]))
def test_suffix_equals_signal_without_past(pair, mode, rho_max):
    f, tr = pair
    try:
        sig = R.signal(f, tr, *mode, rho_max)
    except R.ReferenceNaN:
        assume(False)
    eq(R.suffix(f, tr, *mode, rho_max), sig)


@settings(max_examples=S.examples(100))
@given(S.formula_and_trace(depth=4, max_len=20), st.sampled_from(MODES), st.sampled_from([inf, 5.0]))
def test_ends_agree(pair, mode, rho_max):
    f, tr = pair
    try:
        sig = R.signal(f, tr, *mode, rho_max)
    except R.ReferenceNaN:
        assume(False)
    suf = R.suffix(f, tr, *mode, rho_max)
    pre = R.prefix(f, tr, *mode, rho_max)
    n = len(next(iter(tr.values())))
    assert sig.shape == suf.shape == pre.shape == (n,)
    assert sig.dtype == np.float64
    eq([pre[-1], suf[0]], [sig[0], sig[0]])
    assert R.robustness(f, tr, *mode, rho_max) == sig[0]


@settings(max_examples=S.examples(100))
@given(S.formula_and_trace(depth=3, max_len=15), S.intervals(), st.sampled_from(MODES))
def test_identities(pair, interval, mode):
    f, tr = pair
    try:
        R.signal(f, tr, *mode)
    except R.ReferenceNaN:
        assume(False)
    t = A.Const(True)

    def sig(g):
        return R.signal(g, tr, *mode)

    eq(sig(A.Eventually(f, interval)), sig(A.Until(t, f, interval)))
    eq(sig(A.Once(f, interval)), sig(A.Since(t, f, interval)))
    eq(sig(A.Always(f, interval)), sig(A.Not(A.Eventually(A.Not(f), interval))))
    eq(sig(A.Historically(f, interval)), sig(A.Not(A.Once(A.Not(f), interval))))
    if not any(isinstance(n, (A.Until, A.Since)) for n in f.walk()):
        other = "strict" if mode[1] == "nonstrict" else "nonstrict"
        eq(sig(f), R.signal(f, tr, mode[0], other))


def _bound_all(f, big):
    """f with every [a,inf] interval replaced by [a, a+big]."""
    if isinstance(f, (A.Const, A.Compare)):
        return f
    if isinstance(f, A.Not):
        return A.Not(_bound_all(f.arg, big))
    if isinstance(f, (A.Until, A.Since)):
        i = f.interval
        i = i if i.bounded else A.Interval(i.lo, i.lo + big)
        return type(f)(_bound_all(f.left, big), _bound_all(f.right, big), i)
    if isinstance(f, (A.Always, A.Eventually, A.Historically, A.Once)):
        i = f.interval
        i = i if i.bounded else A.Interval(i.lo, i.lo + big)
        return type(f)(_bound_all(f.arg, big), i)
    return type(f)(_bound_all(f.left, big), _bound_all(f.right, big))


@settings(max_examples=S.examples(80))
@given(S.formula_and_trace(depth=4, max_len=15), st.sampled_from(R.UNTILS), st.sampled_from([inf, 5.0]))
def test_unbounded_equals_long_bounded_clip(pair, until, rho_max):
    # With clip, every window is cut to [0, N-1], so [a,inf] and [a,a+N] are the same
    # window at every position.  (Not so with pad: a nested bounded window evaluated far
    # outside the trace no longer reaches the other end, e.g. H(x<-1 & F(x<-2)) on
    # x=[-1,-2] is 0 but H[0,k](x<-1 & F[0,k](x<-2)) is -1 at t=0.)
    f, tr = pair
    try:
        expected = R.signal(f, tr, "clip", until, rho_max)
    except R.ReferenceNaN:
        assume(False)
    n = len(next(iter(tr.values())))
    eq(R.signal(_bound_all(f, n), tr, "clip", until, rho_max), expected)
    eq(R.suffix(_bound_all(f, n), tr, "clip", until, rho_max), R.suffix(f, tr, "clip", until, rho_max))
