"""nan="propagate": NaN outputs exactly where the output depends on a NaN (docs/semantics.md).

The key property: an output that is not NaN does not depend on the NaN samples, so it
equals the reference (tests/reference.py) on the trace with every NaN replaced by any
value -- checked with two different replacements, and bit for bit against the engine's
own default mode on those traces.  Where the two references differ the output must be
NaN.  The NaN pattern itself is checked against an independent transcription of the
dependence rule (`TaintFast`, cross-checked with the position-by-position `TaintLiteral`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import reference as R
import stlrob
import strategies as S
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from stlrob import ast as A

if not hasattr(stlrob, "compile"):  # see conftest.py: stlrob._core is not built
    pytest.skip(f"the engine is not built: {getattr(stlrob, 'ENGINE_IMPORT_ERROR', '')}", allow_module_level=True)

nan, inf = math.nan, math.inf
MODES = [(b, u) for b in ("clip", "pad") for u in ("nonstrict", "strict")]


def arr(*values):
    return np.array(values, dtype=np.float64)


def same(actual, expected):
    """Equal float arrays, NaN where NaN, and the same bits (so -0.0 != 0.0)."""
    actual, expected = np.asarray(actual, dtype=np.float64), np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected.shape, (actual, expected)
    assert np.array_equal(actual, expected, equal_nan=True), (actual, expected)
    assert np.array_equal(np.isnan(actual), np.isnan(expected))
    ok = ~np.isnan(actual)
    assert actual[ok].tobytes() == expected[ok].tobytes(), (actual, expected)


def propagate(f, boundary="clip", until="nonstrict", rho_max=inf, signals=None):
    return stlrob.compile(f, signals=signals, boundary=boundary, until=until, rho_max=rho_max, nan="propagate")


def online(m, rows):
    mon = m.online()
    return np.array([mon.push(r) for r in rows])


# ----------------------------------------------------------------------------- hand-checked cases


def test_eventually_clip():
    # F[0,2] at t reads [t, t+2]: t = 0 and 1 see the NaN at 1, the others do not.
    m = propagate("F[0,2](x > 0)")
    x = arr(1, nan, 1, 1, 1, 1)
    same(m.signal(x), [nan, nan, 1, 1, 1, 1])
    same(m.suffix(x), [nan, nan, 1, 1, 1, 1])
    same(m.prefix(x), [1, nan, nan, nan, nan, nan])  # position 0 of s_0..s_t reads [0, min(2, t)]
    same(online(m, m.rows(x)), [1, nan, nan, nan, nan, nan])
    assert math.isnan(m.robustness(x))
    assert m.robustness(x[2:]) == 1


def test_last_sample_clip_and_pad():
    x = arr(1, 1, 1, nan)
    # clip: the windows of t = 2, 3 are cut to nothing (-inf) and read nothing.
    same(propagate("F[2,3](x > 0)").signal(x), [nan, nan, -inf, -inf])
    # pad: the NaN of the last sample repeats forever and reaches every window past the end.
    same(propagate("F[2,3](x > 0)", "pad").signal(x), [nan, nan, nan, nan])
    same(propagate("F[0,1](x > 0)", "pad").signal(x), [1, 1, nan, nan])
    same(propagate("F[0,1](x > 0)", "pad").prefix(x), [1, 1, 1, 1])  # position 0 reads s_0, s_1
    # A NaN inside the trace is not repeated by the padding.
    same(propagate("F[1,3](x > 0)", "pad").signal(arr(1, nan, 1, 1)), [nan, 1, 1, 1])


def test_past_operators_mirrored():
    x = arr(nan, 1, 1, 1)
    same(propagate("O[1,2](x > 0)").signal(x), [-inf, nan, nan, 1])
    same(propagate("O[1,2](x > 0)", "pad").signal(x), [nan, nan, nan, 1])  # s_0 repeats before 0
    same(propagate("H(x > 0)").signal(arr(1, 2, nan, 3, 4)), [1, 1, nan, nan, nan])
    same(propagate("H(x > 0)").suffix(arr(1, 2, nan, 3, 4)), [1, 2, nan, 3, 4])  # H sees s_t.. only
    same(propagate("H(x > 0)").prefix(arr(1, 2, nan, 3, 4)), [1, 1, 1, 1, 1])


def test_unbounded_always():
    m = propagate("G(x > 0)")
    x = arr(1, 2, nan, 3, 4)
    same(m.signal(x), [nan, nan, nan, 3, 4])  # everything before the NaN
    same(m.prefix(x), [1, 1, nan, nan, nan])
    same(online(m, m.rows(x)), [1, 1, nan, nan, nan])


def test_other_signals_unaffected():
    m = propagate("G[0,1](y > 0) & x > 0")
    traj = {"x": arr(1, 1, 1, 1), "y": arr(2, 3, nan, 5)}
    same(m.signal(traj), [1, nan, nan, 1])
    m = propagate("G(y > 0) | F[0,1](x > 0)")
    traj = {"x": arr(nan, 1, 1, 1), "y": arr(2, 3, 4, 5)}
    same(m.signal(traj), [nan, 3, 4, 5])  # a NaN is NaN even under | with a larger value
    # A NaN in a column the formula does not use is no NaN at all.
    same(propagate("x > 0").signal({"x": arr(1, 2), "w": arr(nan, nan)}), [1, 2])


def test_arithmetic_nan():
    # inf - inf, 0 * inf, 0/0 are NaN samples of their predicate only.
    m = propagate("x - y >= 0 | G[0,1](x > 5)")
    traj = {"x": arr(1, inf, 2, 9), "y": arr(0, inf, 5, 1)}
    same(m.signal(traj), [1, nan, -3, 8])
    same(propagate("x > 5").signal(traj), [-4, inf, -3, 4])
    same(propagate("0 * x > 0 & y > 0").signal(traj), [0, nan, 0, 0])
    same(propagate("(x - x) / (y - y) > 0").signal({"x": arr(1, 2), "y": arr(1, 3)}), [nan, nan])
    # 1/0 and 1/-0 are inf and -inf: their sum is NaN (0 and -0 are told apart).
    same(propagate("1/0 + 1/-0 + x > 0").signal(arr(1, 2)), [nan, nan])
    same(propagate("1/0 + 1/0 + x > 0 | 1/0 + 1/-0 + x > 0").signal(arr(1, 2)), [nan, nan])


def test_until_windows():
    x, y = arr(1, 1, nan), arr(1, 1, 1)
    traj = {"x": x, "y": y}
    # Nonstrict: t = 0 reads p over [0, 2]; t = 1, 2 have an empty window (clip): -inf.
    same(propagate("x > 0 U[2,3] y > 0").signal(traj), [nan, -inf, -inf])
    # Strict: the only term of t = 0 (t' = 2) reads p over [0, 2) only.
    same(propagate("x > 0 U[2,3] y > 0", until="strict").signal(traj), [1, -inf, -inf])
    # Strict U[0,0] is min(q, rho_max): p is not read at all.
    same(propagate("x > 0 U[0,0] y > 0", until="strict").signal(traj), [1, 1, 1])
    same(propagate("x > 0 U[0,0] y > 0").signal(traj), [1, 1, nan])
    # Strict, clip: p at the last sample is never read (a term t' stops p at t' - 1);
    # with pad the window goes on past the end, where p is the last sample's NaN.
    traj = {"x": arr(1, 1, nan), "y": arr(-1, -1, -1)}
    same(propagate("x > 0 U[0,5] y > 0", until="strict").signal(traj), [-1, -1, -1])
    same(propagate("x > 0 U y > 0", until="strict").signal(traj), [-1, -1, -1])
    same(propagate("x > 0 U[0,5] y > 0").signal(traj), [nan, nan, nan])
    same(propagate("x > 0 U[0,5] y > 0", "pad", "strict").signal(traj), [nan, nan, nan])
    # q over [t+a, t+b], p over [t, t+b].
    traj = {"x": arr(1, 1, 1, 1, 1, 1), "y": arr(-1, -1, -1, nan, -1, -1)}
    same(propagate("x > 0 U[1,2] y > 0").signal(traj), [-1, nan, nan, -1, -1, -inf])
    # Since is the mirror image.
    traj = {"x": arr(nan, 1, 1), "y": arr(-1, -1, -1)}
    same(propagate("x > 0 S[0,5] y > 0", until="strict").signal(traj), [-1, -1, -1])
    same(propagate("x > 0 S[0,5] y > 0").signal(traj), [nan, nan, nan])
    same(propagate("x > 0 S[2,3] y > 0").signal({"x": arr(nan, 1, 1), "y": arr(1, 1, 1)}), [-inf, -inf, nan])


def test_constants_and_no_predicates():
    m = propagate("true U[1,2] x > 0")
    same(m.signal(arr(nan, 1, 1, 1)), [1, 1, 1, -inf])
    m = stlrob.compile("G true", nan="propagate")
    same(m.signal({"x": arr(nan, 1)}), [inf, inf])


def test_batches():
    m = propagate("G[0,1](x > 0) & O y > 1")
    a = {"x": arr(1, nan, 2, 3), "y": arr(2, 2, 0, 5)}
    b = {"x": arr(4, 5, 6), "y": arr(0, nan, 1)}
    for what in ("signal", "suffix", "prefix"):
        one = [getattr(m, what)(t) for t in (a, b)]
        many = getattr(m, what + "_batch")([a, b], threads=2)
        for x, y in zip(one, many):
            same(y, x)
        rows = np.concatenate([m.rows(a), m.rows(b)])
        same(getattr(m, what + "_batch")(rows, lengths=[4, 3], threads=2), np.concatenate(one))
    same(m.robustness_batch([a, b]), [m.robustness(a), m.robustness(b)])
    same(m.signal(a), [nan, nan, 1, 3])


def test_online_details():
    m = propagate("F[0,2](x > 0) & y > 0")
    mon = m.online()
    assert isinstance(mon, stlrob.OnlineMonitor)
    assert mon.push({"x": 1.0, "y": 1.0}) == 1
    assert math.isnan(mon.push([nan, 2.0]))
    assert mon.steps == 2 and mon.memory > 0 and mon.work > 0
    mon.reset()
    assert mon.steps == 0
    assert mon.push(np.array([3.0, 2.0])) == 2
    with pytest.raises(ValueError):
        mon.push([1.0])
    with pytest.raises(KeyError):
        mon.push({"x": 1.0})


def test_error_mode_unchanged():
    m = stlrob.compile("F[0,2](x > 0)")
    assert m.nan == "error" and "nan=" not in repr(m)
    with pytest.raises(ValueError, match=r"NaN in signal 'x' at index 1"):
        m.signal(arr(1, nan, 1))
    with pytest.raises(ValueError, match="nan must be one of"):
        stlrob.compile("x > 0", nan="ignore")
    p = propagate("x > 0")
    assert p.nan == "propagate" and "nan='propagate'" in repr(p)


# ----------------------------------------------------------------------------- oracle of the rule


def raw_predicates(f, trace):
    """Every predicate of f on the whole trace, NaN allowed (as R._predicate computes it)."""
    out = {}
    with np.errstate(all="ignore"):
        for node in f.walk():
            if isinstance(node, A.Compare):
                left, right = R._expr(node.left, trace), R._expr(node.right, trace)
                value = right - left if node.op in ("<", "<=") else left - right
                out[node] = np.broadcast_to(np.asarray(value, dtype=np.float64), (R._trace_len(trace),)).copy()
    return out


class TaintFast(R._Fast):
    """The dependence rule of docs/semantics.md on Boolean arrays (True: reads a NaN)."""

    def __init__(self, masks, n, boundary, until, margin):
        super().__init__(masks, n, boundary, until, 1.0, margin)

    def _eval(self, f):
        if isinstance(f, A.Const):
            return np.zeros(self.size, dtype=bool)
        if isinstance(f, A.Compare):
            return self.preds[f][np.clip(self.pos, 0, self.n - 1)]
        if isinstance(f, A.Not):
            return self.eval(f.arg)
        if isinstance(f, (A.And, A.Or, A.Implies, A.Iff)):
            return self.eval(f.left) | self.eval(f.right)
        if isinstance(f, (A.Always, A.Eventually, A.Historically, A.Once)):
            sign = 1 if isinstance(f, (A.Always, A.Eventually)) else -1
            positions = self.pos[:, None] + sign * self._offsets(f.interval.lo, f.interval.hi)[None, :]
            values = self.at(self.eval(f.arg), positions)
            if not self.pad:
                values &= self.valid(positions)
            return values.any(axis=1)
        # p U[a,b] q: the union over the terms t' in the window of q at t' and p over the
        # term's inner range [t, t'] (strict: [t, t')); since mirrored.
        a, b = f.interval.lo, f.interval.hi
        sign = -1 if isinstance(f, A.Since) else 1
        dist = np.arange(0, self._offsets(a, b)[-1] + 1)
        positions = self.pos[:, None] + sign * dist[None, :]
        pv, qv = self.at(self.eval(f.left), positions), self.at(self.eval(f.right), positions)
        run = np.logical_or.accumulate(pv, axis=1)
        inner = np.concatenate([np.zeros((self.size, 1), dtype=bool), run[:, :-1]], axis=1) if self.strict else run
        terms = (qv | inner)[:, a:]
        ok = np.ones_like(terms) if self.pad else self.valid(positions)[:, a:]
        if b is not None:
            terms, ok = terms[:, : b - a + 1], ok[:, : b - a + 1]
        return (terms & ok).any(axis=1)


class TaintLiteral(R._Literal):
    """The same rule one position at a time (to check TaintFast)."""

    def __init__(self, masks, n, boundary, until, margin):
        super().__init__(masks, n, boundary, until, 1.0, margin)

    def _rho(self, f, t):
        if isinstance(f, A.Const):
            return False
        if isinstance(f, A.Compare):
            return bool(self.preds[f][min(max(t, 0), self.n - 1)])
        if isinstance(f, A.Not):
            return self.rho(f.arg, t)
        if isinstance(f, (A.And, A.Or, A.Implies, A.Iff)):
            return self.rho(f.left, t) | self.rho(f.right, t)
        if isinstance(f, (A.Always, A.Eventually)):
            return any(self.rho(f.arg, s) for s in self._future_window(t, f.interval))
        if isinstance(f, (A.Historically, A.Once)):
            return any(self.rho(f.arg, s) for s in self._past_window(t, f.interval))
        reads = False
        if isinstance(f, A.Until):
            for s in self._future_window(t, f.interval):
                inner = range(t, s) if self.strict else range(t, s + 1)
                reads |= self.rho(f.right, s) or any(self.rho(f.left, u) for u in inner)
        else:
            for s in self._past_window(t, f.interval):
                inner = range(s + 1, t + 1) if self.strict else range(s, t + 1)
                reads |= self.rho(f.right, s) or any(self.rho(f.left, u) for u in inner)
        return reads


def _sub(preds, lo, hi):
    return {k: v[lo:hi] for k, v in preds.items()}


def oracle(f, preds, boundary, until, rho_max=inf, evaluator=R._Fast):
    """signal, suffix and prefix from predicate values (no NaN check)."""
    n = len(next(iter(preds.values())))
    margin = R.pad_margin(f)

    def at0(p, m):
        if evaluator in (TaintFast, TaintLiteral):
            return evaluator(p, m, boundary, until, margin).report(f)
        return evaluator(p, m, boundary, until, rho_max, margin).report(f)

    signal = at0(preds, n)
    suffix = np.array([at0(_sub(preds, t, n), n - t)[0] for t in range(n)])
    prefix = np.array([at0(_sub(preds, 0, t + 1), t + 1)[0] for t in range(n)])
    return {"signal": signal, "suffix": suffix, "prefix": prefix}


# ----------------------------------------------------------------------------- properties


@st.composite
def nan_cases(draw, max_len=30):
    """(formula, trace with NaNs in a few samples, two replacements of those NaNs)."""
    f, trace = draw(S.formula_and_trace(max_len=max_len))
    n = len(next(iter(trace.values())))
    trace = {k: v.copy() for k, v in trace.items()}
    cells = draw(st.lists(st.tuples(st.sampled_from(f.signals()), st.integers(0, n - 1)), min_size=0, max_size=4))
    if draw(st.booleans()) and cells:  # often a NaN in the last or first sample
        cells.append((cells[0][0], draw(st.sampled_from([0, n - 1]))))
    for name, i in cells:
        trace[name][i] = nan
    values = st.sampled_from([-3.0, -1.0, 0.0, 0.5, 1.0, 2.0, 4.0])
    replaced = []
    for _ in range(2):
        r = {k: v.copy() for k, v in trace.items()}
        for name, i in cells:
            r[name][i] = draw(values)
        replaced.append(r)
    return f, trace, replaced


def engine_outputs(m, rows):
    out = {"signal": m.signal(rows), "suffix": m.suffix(rows), "prefix": m.prefix(rows)}
    out["online"] = online(m, rows)
    return out


@pytest.mark.parametrize(("boundary", "until"), MODES)
@settings(max_examples=S.examples(100), suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=nan_cases(), rho_max=st.sampled_from([inf, 5.0]))
def test_untainted_outputs_ignore_the_nans(case, rho_max, boundary, until):
    f, trace, replaced = case
    m = propagate(f, boundary, until, rho_max)
    rows = S.as_rows(trace, m.signals)
    got = engine_outputs(m, rows)
    preds = raw_predicates(f, trace)
    tainted = oracle(f, {k: np.isnan(v) for k, v in preds.items()}, boundary, until, evaluator=TaintFast)
    tainted["online"] = tainted["prefix"]
    for what, values in got.items():
        assert np.array_equal(np.isnan(values), tainted[what]), (what, values, tainted[what])
    # Replace the NaN signal values, twice: untainted outputs are the reference's and the
    # default engine's on both, and bit for bit the default engine's with the NaNs
    # replaced by 0 (the sign of a zero may otherwise differ: see the next test); where
    # the two replacements differ the output is NaN.
    try:
        zeros = engine_outputs(stlrob.compile(f, boundary=boundary, until=until, rho_max=rho_max),
                               np.where(np.isnan(rows), 0.0, rows))
    except ValueError:  # arithmetic NaN (inf - inf) with the zeros: the default engine refuses it
        zeros = {}
    for what, want in zeros.items():
        ok = ~np.isnan(got[what])
        assert got[what][ok].tobytes() == want[ok].tobytes(), (what, got[what], want)
    expected = []
    for r in replaced:
        try:
            ref = {what: getattr(R, what)(f, r, boundary, until, rho_max) for what in ("signal", "suffix", "prefix")}
        except R.ReferenceNaN:  # arithmetic NaN (inf - inf) somewhere: see the next test
            return
        ref["online"] = ref["prefix"]
        plain = stlrob.compile(f, boundary=boundary, until=until, rho_max=rho_max)
        plain = engine_outputs(plain, S.as_rows(r, m.signals))
        for what, values in got.items():
            ok = ~np.isnan(values)
            assert np.array_equal(values[ok], ref[what][ok]), (what, values, ref[what])
            assert np.array_equal(values[ok], plain[what][ok]), (what, values, plain[what])
        expected.append(ref)
    for what, values in got.items():
        differ = expected[0][what] != expected[1][what]
        assert np.isnan(values[differ]).all(), (what, values, expected[0][what], expected[1][what])


@pytest.mark.parametrize(("boundary", "until"), MODES)
@settings(max_examples=S.examples(60), suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=nan_cases(), rho_max=st.sampled_from([inf, 5.0]), data=st.data())
def test_predicate_nans_replaced(case, rho_max, boundary, until, data):
    # Any NaN predicate value (from a NaN signal or from inf - inf, 0 * inf in the
    # arithmetic; the traces hold infinities) replaced by any value, independently.
    f, trace, _ = case
    m = propagate(f, boundary, until, rho_max)
    got = engine_outputs(m, S.as_rows(trace, m.signals))
    preds = raw_predicates(f, trace)
    expected = []
    for _ in range(2):
        r = {k: v.copy() for k, v in preds.items()}
        for v in r.values():
            bad = np.flatnonzero(np.isnan(v))
            v[bad] = data.draw(st.lists(st.sampled_from([-inf, -2.0, 0.0, 1.0, 3.0, inf]), min_size=len(bad),
                                        max_size=len(bad)))
        ref = oracle(f, r, boundary, until, rho_max)
        ref["online"] = ref["prefix"]
        for what, values in got.items():
            ok = ~np.isnan(values)
            assert np.array_equal(values[ok], ref[what][ok]), (what, values, ref[what])
        expected.append(ref)
    for what, values in got.items():
        assert np.isnan(values[expected[0][what] != expected[1][what]]).all()


@pytest.mark.parametrize(("boundary", "until"), MODES)
@settings(max_examples=S.examples(40), suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=nan_cases(max_len=12), threads=st.integers(1, 3))
def test_batches_match_one_by_one(case, threads, boundary, until):
    f, trace, replaced = case
    m = propagate(f, boundary, until)
    trajs = [S.as_rows(t, m.signals) for t in (trace, replaced[0], trace)]
    lengths = [len(t) for t in trajs]
    rows = np.concatenate(trajs)
    for what in ("signal", "suffix", "prefix"):
        one = [getattr(m, what)(t) for t in trajs]
        batch = getattr(m, what + "_batch")
        for x, y in zip(batch(trajs, threads=threads), one):
            same(x, y)
        same(batch(rows, lengths=lengths, threads=threads), np.concatenate(one))
    same(m.robustness_batch(rows, lengths=lengths, threads=threads), [m.robustness(t) for t in trajs])


@pytest.mark.parametrize(("boundary", "until"), MODES)
@settings(max_examples=S.examples(50), suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(pair=S.formula_and_trace(), rho_max=st.sampled_from([inf, 5.0]))
def test_without_nans_propagate_is_the_default(pair, rho_max, boundary, until):
    f, trace = pair
    assume(not any(np.isnan(v).any() for v in raw_predicates(f, trace).values()))
    rows = S.as_rows(trace, f.signals())
    plain = stlrob.compile(f, boundary=boundary, until=until, rho_max=rho_max)
    m = propagate(f, boundary, until, rho_max)
    for what in ("signal", "suffix", "prefix"):
        same(getattr(m, what)(rows), getattr(plain, what)(rows))
    same(online(m, rows), online(plain, rows))


@settings(max_examples=S.examples(60), suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=nan_cases(max_len=7), mode=st.sampled_from(MODES))
def test_taint_oracles_agree(case, mode):
    f, trace, _ = case
    masks = {k: np.isnan(v) for k, v in raw_predicates(f, trace).items()}
    fast = oracle(f, masks, *mode, evaluator=TaintFast)
    literal = oracle(f, masks, *mode, evaluator=TaintLiteral)
    for what in fast:
        assert np.array_equal(fast[what], literal[what]), what


_NASTY = st.sampled_from([0.0, -0.0, 1.0, -2.0, 0.5, inf, -inf, nan, 1e308, -1e308, 5e-324, 1e-300])


@settings(max_examples=S.examples(200), suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(f=S.any_formulas(2), data=st.data())
def test_online_masks_match_offline_masks(f, data):
    # The online monitor finds NaN predicates in Python float arithmetic, the offline
    # path with numpy: the same IEEE results (overflow, 0/0, x/-0, inf - inf, ...).
    from stlrob import taint

    _, predicates = taint.taint_formula(f, "clip", "nonstrict")
    names = f.signals()
    assume(names)
    rows = np.array(data.draw(st.lists(st.lists(_NASTY, min_size=len(names), max_size=len(names)), min_size=1,
                                       max_size=5)), dtype=np.float64).reshape(-1, len(names))
    offline = taint.nan_masks(predicates, names)(rows)
    row = taint.nan_mask_row(predicates, names)
    for r, expected in zip(rows, offline):
        assert row(r.tolist()) == expected.tolist()


def test_division_by_signed_zero():
    m = propagate("1 / x + 1 / y > 0")
    same(m.signal({"x": arr(0, 0, -0.0, 1), "y": arr(0, -0.0, -0.0, 0)}), [inf, nan, -inf, inf])
    m = propagate("F(1 / x + 1 / y > 0)")  # the online prefix reads every sample so far
    same(online(m, m.rows({"x": arr(0, 0, -0.0, 1), "y": arr(0, -0.0, -0.0, 0)})), [inf, nan, nan, nan])


_ZEROS = st.sampled_from([0.0, -0.0, 1.0, -1.0])


def test_a_bounded_until_tie_at_zero():
    # The case that showed the sign of a zero may come from outside the window: at t = 0
    # the until ties +0 with -0; the NaN at t = 2 is outside [0, 1] and does not taint it.
    m, plain = propagate("(true U[0,1] (0 < y)) & (y < 0)"), stlrob.compile("(true U[0,1] (0 < y)) & (y < 0)")
    got = m.signal({"y": arr(0.0, -0.0, nan)})
    assert np.isnan(got[1:]).all() and got[0] == 0.0
    same(got[:1], plain.signal({"y": arr(0.0, -0.0, 0.0)})[:1])  # the bits of NaN -> 0
    for c in (-0.0, 2.0, -2.0):
        assert plain.signal({"y": arr(0.0, -0.0, c)})[0] == 0.0  # the value, whatever the sign


@settings(max_examples=S.examples(150), suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(f=S.formulas(3).filter(lambda g: len(g.signals()) > 0), mode=st.sampled_from(MODES), data=st.data())
def test_untainted_bits_with_signed_zeros(f, mode, data):
    # Ties between 0.0 and -0.0 are where a min/max can pick its bits from a value it does
    # not depend on: the bounded until's lowering min(p U q, F[0,b] q) reads p U q past
    # its window, so `true U[0,1] (0 < y)` on y = (0, -0, c) is +0 or -0 at t = 0 as c
    # varies.  Untainted outputs are the default engine's value whatever the NaNs are
    # replaced by, and its bits when they are replaced by 0 (as the propagating engine does).
    names = f.signals()
    n = data.draw(st.integers(1, 8))
    rows = np.array(data.draw(st.lists(st.lists(_ZEROS, min_size=len(names), max_size=len(names)), min_size=n,
                                       max_size=n)), dtype=np.float64).reshape(n, len(names))
    for i, j in data.draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, len(names) - 1)), min_size=1,
                                   max_size=3)):
        rows[i, j] = nan
    m, plain = propagate(f, *mode), stlrob.compile(f, boundary=mode[0], until=mode[1])
    for what in ("signal", "suffix", "prefix"):
        got = getattr(m, what)(rows)
        ok = ~np.isnan(got)
        for c in (0.0, -0.0, 2.0, -2.0):
            expected = getattr(plain, what)(np.where(np.isnan(rows), c, rows))
            assert np.array_equal(got[ok], expected[ok]), (what, c, got, expected)
            if c == 0.0 and not np.signbit(c):
                assert got[ok].tobytes() == expected[ok].tobytes(), (what, c, got, expected)
