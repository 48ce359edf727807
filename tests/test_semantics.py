"""The engine against the brute-force reference (tests/reference.py) and its public API.

Property tests run every output (signal, suffix, prefix, robustness, online, batches) for
both boundary modes, both until forms and rho_max in {inf, 5}.  Values are compared
exactly: the engine only takes min/max/negations of predicate values, and a predicate is
the same IEEE double expression in both (`e2 - e1` for `<`, `e1 - e2` for `>`, with the
arithmetic evaluated as written).  The strategies' numbers are small integers and halves
(and the arithmetic shapes `2*x - y`, `x/2`, `abs(x)`, ...), on which every operation is
exact anyway, so exact equality is also robust against a compiler contracting a*b - c
into an FMA.
"""

from __future__ import annotations

import math
import re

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

inf = math.inf
MODES = [(b, u, r) for b in ("clip", "pad") for u in ("nonstrict", "strict") for r in (inf, 5.0)]
FORMS = ("rows", "dict", "structured")


def eq(actual, expected):
    """Exact equality of float arrays (NaN == NaN, -0.0 == 0.0)."""
    actual = np.asarray(actual)
    assert actual.dtype == np.float64, actual.dtype
    np.testing.assert_array_equal(actual, np.asarray(expected, dtype=np.float64))


def same_bits(a, b):
    """Bit-identical float64 arrays (batch vs one-by-one)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype == np.float64, (a.dtype, b.dtype)
    assert a.shape == b.shape, (a.shape, b.shape)
    assert np.array_equal(a, b, equal_nan=True)
    assert np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


def traj_in(form, trace, names):
    if form == "rows":
        return S.as_rows(trace, names)
    if form == "dict":
        return {n: trace[n] for n in names}
    return S.as_structured(trace, names)


def compile_(f, boundary="clip", until="nonstrict", rho_max=inf):
    return stlrob.compile(f, boundary=boundary, until=until, rho_max=rho_max)


def reference_or_none(f, trace, boundary, until, rho_max):
    try:
        return R.signal(f, trace, boundary, until, rho_max)
    except R.ReferenceNaN:
        return None


# ----------------------------------------------------------------------------- properties


@pytest.mark.parametrize(("boundary", "until", "rho_max"), MODES)
@settings(max_examples=S.examples(150), suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(pair=S.formula_and_trace(), form=st.sampled_from(FORMS))
def test_outputs_match_reference(pair, form, boundary, until, rho_max):
    f, trace = pair
    m = compile_(f, boundary, until, rho_max)
    assert m.signals == f.signals()
    traj = traj_in(form, trace, m.signals)
    expected = reference_or_none(f, trace, boundary, until, rho_max)
    assume(expected is not None)  # arithmetic NaN: see test_arithmetic_nan_is_an_error
    n = len(expected)
    signal = m.signal(traj)
    assert isinstance(signal, np.ndarray) and signal.shape == (n,)
    eq(signal, expected)
    eq(m.suffix(traj), R.suffix(f, trace, boundary, until, rho_max))
    eq(m.prefix(traj), R.prefix(f, trace, boundary, until, rho_max))
    rob = m.robustness(traj)
    assert isinstance(rob, float)
    assert rob == expected[0] or (math.isnan(rob) and math.isnan(expected[0]))


@st.composite
def nan_formula_and_trace(draw):
    """A formula with a predicate that is NaN somewhere on the trace (inf - inf, 0 * inf)."""
    f, trace = draw(S.formula_and_trace())
    name = draw(st.sampled_from(f.signals()))
    v = A.Var(name)
    bad = draw(st.sampled_from([A.BinOp("-", v, v), A.BinOp("*", A.Num(0.0), v), A.BinOp("+", v, A.Neg(v))]))
    pred = A.Compare(draw(st.sampled_from(["<", ">="])), bad, A.Num(0.0))
    wrap = draw(st.sampled_from(["and", "or", "until_left", "until_right", "since_left", "once"]))
    if wrap == "and":
        g = A.And(f, pred)
    elif wrap == "or":
        g = A.Or(pred, f)
    elif wrap == "until_left":
        g = A.Until(pred, f, draw(S.intervals()))
    elif wrap == "until_right":
        g = A.Until(f, pred, draw(S.intervals()))
    elif wrap == "since_left":
        g = A.Since(pred, f, draw(S.intervals()))
    else:
        g = A.Eventually(A.Once(pred, draw(S.intervals())), draw(S.intervals()))
    values = trace[name].copy()
    values[draw(st.integers(0, len(values) - 1))] = draw(st.sampled_from([inf, -inf]))
    trace = dict(trace, **{name: values})
    return g, {n: trace[n] for n in g.signals()}


@settings(max_examples=S.examples(100))
@given(pair=nan_formula_and_trace(), mode=st.sampled_from(MODES),
       method=st.sampled_from(["signal", "suffix", "prefix"]))
def test_arithmetic_nan_is_an_error(pair, mode, method):
    # When a predicate's arithmetic makes a NaN on the trace (inf - inf, 0 * inf, 0/0),
    # the reference refuses the trace; docs/semantics.md: "A division that yields NaN
    # (0/0) is a NaN in the sense above", i.e. an error -- even where the NaN could not
    # change the output (e.g. as the left operand of a strict U[0,0]).
    f, trace = pair
    assert reference_or_none(f, trace, *mode) is None
    m = compile_(f, *mode)
    with pytest.raises(ValueError):
        getattr(m, method)(S.as_rows(trace, m.signals))


@settings(max_examples=S.examples(60))
@given(pair=S.formula_and_trace(), mode=st.sampled_from(MODES))
def test_trajectory_forms_agree(pair, mode):
    f, trace = pair
    assume(reference_or_none(f, trace, *mode) is not None)
    m = compile_(f, *mode)
    rows = m.signal(traj_in("rows", trace, m.signals))
    same_bits(m.signal(traj_in("dict", trace, m.signals)), rows)
    same_bits(m.signal(traj_in("structured", trace, m.signals)), rows)
    # a structured array's fields are found by name, whatever their order
    same_bits(m.signal(S.as_structured(trace, m.signals[::-1])), rows)
    # a dict may be given in any key order
    same_bits(m.signal({n: trace[n] for n in reversed(m.signals)}), rows)
    # array layouts that are not the core's (C-contiguous native float64) are converted,
    # and the one that is passes through unchanged: the same bits either way
    a = S.as_rows(trace, m.signals)
    assert m.rows(a) is a
    if a.shape[1]:
        for variant in (np.asfortranarray(a), a.astype(">f8"), np.repeat(a, 2, axis=1)[:, ::2]):
            same_bits(m.signal(variant), rows)
            same_bits(m.suffix(variant), m.suffix(a))
    # compiling the text gives the same monitor as compiling the tree
    text_monitor = compile_(str(f), *mode)
    assert text_monitor.signals == m.signals
    same_bits(text_monitor.signal(traj_in("rows", trace, m.signals)), rows)


@settings(max_examples=S.examples(200))
@given(pair=S.formula_and_trace(), mode=st.sampled_from(MODES))
def test_online_equals_prefix(pair, mode):
    f, trace = pair
    assume(reference_or_none(f, trace, *mode) is not None)
    m = compile_(f, *mode)
    rows = S.as_rows(trace, m.signals)
    prefix = m.prefix(rows)
    mon = m.online()
    first = np.array([mon.push(sample) for sample in rows], dtype=np.float64)
    eq(first, prefix)
    mon.reset()
    second = np.array([mon.push(sample) for sample in rows], dtype=np.float64)
    eq(second, prefix)
    # and a fresh monitor from the same compiled formula
    third = m.online()
    eq(np.array([third.push(sample) for sample in rows], dtype=np.float64), prefix)


@st.composite
def formula_and_traces(draw):
    f = draw(S._with_signals(S.formulas(4)))
    k = draw(st.integers(1, 5))
    traces = [draw(S.traces(f.signals(), max_len=20)) for _ in range(k)]
    return f, traces


@settings(max_examples=S.examples(150))
@given(pair=formula_and_traces(), mode=st.sampled_from(MODES), threads=st.sampled_from([1, 2]))
def test_batches_are_bit_identical(pair, mode, threads):
    f, traces = pair
    assume(all(reference_or_none(f, tr, *mode) is not None for tr in traces))
    m = compile_(f, *mode)
    trajs = [S.as_rows(tr, m.signals) for tr in traces]
    lengths = [len(t) for t in trajs]
    rows = np.concatenate(trajs, axis=0)
    for batch, single in ((m.suffix_batch, m.suffix), (m.prefix_batch, m.prefix)):
        expected = [single(t) for t in trajs]
        got = batch(trajs, threads=threads)
        assert isinstance(got, list) and len(got) == len(trajs)
        for g, e in zip(got, expected):
            same_bits(g, e)
        same_bits(batch(rows, lengths=lengths, threads=threads), np.concatenate(expected))
    expected = np.array([m.robustness(t) for t in trajs], dtype=np.float64)
    same_bits(m.robustness_batch(trajs, threads=threads), expected)
    same_bits(m.robustness_batch(rows, lengths=lengths, threads=threads), expected)
    # dict trajectories in a list
    dicts = [{n: tr[n] for n in m.signals} for tr in traces]
    same_bits(m.robustness_batch(dicts, threads=threads), expected)


@pytest.mark.parametrize("boundary", ["clip", "pad"])
def test_large_batch_threads(boundary):
    # Enough trajectories that two threads really split the work.
    rng = np.random.default_rng(1)
    text = "G(x < 2 -> F[1,4] y > 0) | (x > 0 S[0,3] y < -1)"
    m = compile_(text, boundary, "strict", 5.0)
    lengths = [int(v) for v in rng.integers(1, 60, 200)]
    rows = rng.integers(-3, 4, (sum(lengths), 2)).astype(np.float64)
    trajs = np.split(rows, np.cumsum(lengths)[:-1])
    one = [m.suffix(t) for t in trajs]
    for threads in (1, 2):
        same_bits(m.suffix_batch(rows, lengths=lengths, threads=threads), np.concatenate(one))
        same_bits(m.prefix_batch(rows, lengths=lengths, threads=threads), np.concatenate([m.prefix(t) for t in trajs]))
        same_bits(m.robustness_batch(list(trajs), threads=threads), np.array([m.robustness(t) for t in trajs]))
    for t in trajs[:20]:  # and against the reference
        tr = {"x": t[:, 0], "y": t[:, 1]}
        eq(m.suffix(t), R.suffix(text, tr, boundary, "strict", 5.0))


# ----------------------------------------------------------------------------- hand-computed


def arr(*values):
    return np.array(values, dtype=np.float64)


def test_phi_run():
    # Worked out in tests/test_reference.py::test_phi_run (and the comments there).
    from test_reference import PHI_RUN, PHI_RUN_PREFIX, PHI_RUN_SIGNAL, PHI_RUN_TRACE

    for boundary in ("clip", "pad"):
        m = compile_(PHI_RUN, boundary)
        assert m.signals == ("x", "v")
        eq(m.signal(PHI_RUN_TRACE), PHI_RUN_SIGNAL)
        eq(m.suffix(PHI_RUN_TRACE), PHI_RUN_SIGNAL)
        eq(m.prefix(PHI_RUN_TRACE), PHI_RUN_PREFIX)
        assert m.robustness(PHI_RUN_TRACE) == 0.5


def test_eventually_window_is_not_the_argus_bug():
    # argus reports 5 here: the 5 at t=4 lies outside [0,2].
    m = compile_("F[0,2](x>0)")
    assert m.robustness({"x": arr(0, 0, 0, 0, 5, 0)}) == 0.0
    eq(m.signal(arr(0, 0, 0, 0, 5, 0)[:, None]), [0, 0, 5, 5, 5, 0])


def test_clip_vs_pad_at_the_end():
    x = arr(1, 2, 3)[:, None]
    eq(compile_("F[1,5](x>0)", "clip").signal(x), [3, 3, -inf])
    eq(compile_("F[1,5](x>0)", "pad").signal(x), [3, 3, 3])
    eq(compile_("G[1,5](x>0)", "clip").signal(x), [2, 3, inf])
    eq(compile_("G[1,5](x>0)", "pad").signal(x), [2, 3, 3])
    eq(compile_("O[1,2](x>0)", "clip").signal(x), [-inf, 1, 2])
    eq(compile_("O[1,2](x>0)", "pad").signal(x), [1, 1, 2])
    # prefix: each truncated trace ends at t; F[1,5] at its own end is empty (clip) or
    # the last sample repeated (pad).
    eq(compile_("F[0,5](x>2)", "clip").prefix(x), [-1, 0, 1])
    eq(compile_("G[1,5](x>0)", "clip").prefix(x), [inf, 2, 2])
    eq(compile_("G[1,5](x>0)", "pad").prefix(x), [1, 2, 2])


def test_strict_vs_nonstrict_until():
    tr = {"x": arr(-1, -1), "y": arr(1, -1)}
    eq(compile_("x>0 U y>0", until="nonstrict").signal(tr), [-1, -1])
    eq(compile_("x>0 U y>0", until="strict").signal(tr), [1, -1])
    eq(compile_("x>0 U y>0", until="strict", rho_max=0.5).signal(tr), [0.5, -1])
    tr = {"x": arr(-1, -1), "y": arr(-1, 1)}
    eq(compile_("x>0 S y>0", until="nonstrict").signal(tr), [-1, -1])
    eq(compile_("x>0 S y>0", until="strict").signal(tr), [-1, 1])


def test_empty_window_with_rho_max():
    tr = {"x": arr(1, 2)}
    for f, value in [("F[1,5] x>0", -5.0), ("G[1,5] x>0", 5.0), ("x>0 U[1,2] x>0", -5.0)]:
        assert compile_(f, rho_max=5.0).signal(tr)[-1] == value, f
    for f, value in [("O[1,5] x>0", -5.0), ("H[1,5] x>0", 5.0), ("x>0 S[1,2] x>0", -5.0)]:
        assert compile_(f, rho_max=5.0).signal(tr)[0] == value, f
    assert compile_("x > 0 & true", rho_max=5.0).robustness(tr) == 1.0
    assert compile_("x > 0 & false", rho_max=5.0).robustness(tr) == -5.0
    assert compile_("x > 9 | true", rho_max=5.0).robustness(tr) == 5.0


def test_past_operator_suffix_differs_from_signal():
    tr = {"x": arr(1, -1, -1)}
    m = compile_("O(x>0)")
    eq(m.signal(tr), [1, 1, 1])
    eq(m.suffix(tr), [1, -1, -1])
    eq(m.prefix(tr), [1, 1, 1])
    m = compile_("F[0,1] O(x>0)")
    eq(m.signal(tr), [1, 1, 1])
    eq(m.suffix(tr), [1, -1, -1])


def test_long_trace_unbounded():
    # A longer trace than the property tests use, against the reference.
    rng = np.random.default_rng(0)
    tr = {"x": rng.integers(-3, 4, 400).astype(float), "y": rng.integers(-3, 4, 400).astype(float)}
    for text in ["G(x < 3 -> F[2,9] y > 1)", "x > -3 U[3,inf] y > 2", "H[0,7](x > -3) S O[2,5] y >= 3"]:
        for boundary in ("clip", "pad"):
            for until in ("nonstrict", "strict"):
                m = compile_(text, boundary, until)
                eq(m.signal(tr), R.signal(text, tr, boundary, until))


def test_signals_order_of_first_appearance():
    m = stlrob.compile("G(z < 1) & F(x + y > 2) | z > x")
    assert m.signals == ("z", "x", "y")
    assert isinstance(m.signals, tuple)


# ----------------------------------------------------------------------------- bad input

M2 = "speed < 10 & F[0,2] alt > 2"


def good():
    return {"speed": arr(1, 2, 3, 4), "alt": arr(3, 3, 1, 0)}


def test_extra_signals_in_dict_are_ignored():
    # A mapping may carry more signals than the formula uses (datasets usually do).
    tr = good()
    expected = stlrob.compile(M2).signal(tr)
    tr["bogus"] = arr(0, 0, 0, 0)
    np.testing.assert_array_equal(stlrob.compile(M2).signal(tr), expected)


def test_missing_signal_in_dict():
    tr = good()
    del tr["alt"]
    with pytest.raises(KeyError) as info:
        stlrob.compile(M2).signal(tr)
    assert "alt" in str(info.value)


def test_missing_field_in_structured_array():
    arr2 = np.zeros(4, dtype=[("speed", "f8"), ("height", "f8")])
    with pytest.raises(KeyError) as info:
        stlrob.compile(M2).signal(arr2)
    assert "alt" in str(info.value)


def test_wrong_number_of_columns():
    with pytest.raises(ValueError) as info:
        stlrob.compile(M2).signal(np.zeros((4, 3)))
    msg = str(info.value)
    assert "3" in msg and ("2" in msg or "speed" in msg), msg


@pytest.mark.parametrize("shape", [(2, 3, 4), (), (1, 1, 1, 1)])
def test_wrong_ndim(shape):
    with pytest.raises(ValueError) as info:
        stlrob.compile(M2).signal(np.zeros(shape))
    assert re.search(r"dim|shape|2-?D|array", str(info.value), re.I), str(info.value)


@pytest.mark.parametrize("traj", [np.zeros((0, 2)), {"speed": arr(), "alt": arr()}])
def test_empty_trajectory(traj):
    m = stlrob.compile(M2)
    for fn in (m.signal, m.suffix, m.prefix, m.robustness):
        with pytest.raises(ValueError) as info:
            fn(traj)
        assert re.search(r"empty|at least|no sample|zero|\b0\b", str(info.value), re.I), str(info.value)


def test_unequal_lengths_in_dict():
    with pytest.raises(ValueError) as info:
        stlrob.compile(M2).signal({"speed": arr(1, 2, 3), "alt": arr(1, 2)})
    assert "speed" in str(info.value) or "alt" in str(info.value) or "length" in str(info.value)


@pytest.mark.parametrize(
    "traj",
    [
        np.array([["a", "b"], ["c", "d"]]),
        {"speed": np.array(["1", "2"]), "alt": arr(1, 2)},
        np.array([[None, 1.0], [2.0, 3.0]], dtype=object),
        {"speed": [object(), object()], "alt": [1.0, 2.0]},
    ],
)
def test_non_numeric(traj):
    with pytest.raises(TypeError):
        stlrob.compile(M2).signal(traj)


def _nan_rows(m):
    rows = S.as_rows(good(), m.signals)
    rows[3, 1] = math.nan  # alt at index 3
    return rows


@pytest.mark.parametrize("method", ["signal", "suffix", "prefix", "robustness"])
def test_nan_names_signal_and_first_index(method):
    m = stlrob.compile(M2)
    tr = good()
    tr["speed"] = arr(1, 2, math.nan, math.nan)
    with pytest.raises(ValueError) as info:
        getattr(m, method)(tr)
    msg = str(info.value)
    assert "speed" in msg and re.search(r"\b2\b", msg), msg
    with pytest.raises(ValueError) as info:
        getattr(m, method)(_nan_rows(m))
    msg = str(info.value)
    assert "alt" in msg and re.search(r"\b3\b", msg), msg


@pytest.mark.parametrize("method", ["suffix_batch", "prefix_batch", "robustness_batch"])
@pytest.mark.parametrize("threads", [1, 2])
def test_nan_in_batches(method, threads):
    m = stlrob.compile(M2)
    ok, bad = S.as_rows(good(), m.signals), _nan_rows(m)
    with pytest.raises(ValueError) as info:
        getattr(m, method)([ok, bad], threads=threads)
    assert "alt" in str(info.value)
    with pytest.raises(ValueError) as info:
        getattr(m, method)(np.concatenate([ok, bad]), lengths=[4, 4], threads=threads)
    assert "alt" in str(info.value)


def test_nan_online():
    m = stlrob.compile(M2)
    mon = m.online()
    mon.push(arr(1.0, 3.0))
    with pytest.raises(ValueError) as info:
        mon.push(arr(1.0, math.nan))
    assert "alt" in str(info.value)


def test_nan_from_arithmetic():
    # docs/semantics.md: "A division that yields NaN (0/0) is a NaN in the sense above".
    m = stlrob.compile("speed / alt > 0")
    with pytest.raises(ValueError):
        m.signal({"speed": arr(1, 0, 1), "alt": arr(1, 0, 1)})
    # inf - inf is NaN as well (the doc only names 0/0; NaN is never a value).
    m = stlrob.compile("speed - alt > 0")
    with pytest.raises(ValueError):
        m.signal({"speed": arr(inf), "alt": arr(inf)})
    # but an infinite sample alone is a value
    eq(m.signal({"speed": arr(inf, 0), "alt": arr(0, inf)}), [inf, -inf])


def test_batch_lengths_must_sum_to_rows():
    m = stlrob.compile(M2)
    rows = np.zeros((10, 2))
    for batch in (m.suffix_batch, m.prefix_batch, m.robustness_batch):
        with pytest.raises(ValueError) as info:
            batch(rows, lengths=[3, 4])
        assert re.search(r"length|sum|10|7", str(info.value), re.I), str(info.value)
        with pytest.raises(ValueError) as info:
            batch(rows, lengths=[3, 4, 5])
        with pytest.raises(ValueError) as info:
            batch(rows, lengths=[12, -2])
        assert re.search(r"negative|-2", str(info.value), re.I), str(info.value)


def test_batch_empty_trajectory_in_lengths():
    m = stlrob.compile(M2)
    with pytest.raises(ValueError):
        m.robustness_batch(np.zeros((10, 2)), lengths=[0, 10])


def test_online_bad_sample():
    m = stlrob.compile(M2)
    mon = m.online()
    with pytest.raises(ValueError):
        mon.push(arr(1.0, 2.0, 3.0))
    with pytest.raises(TypeError):
        mon.push(np.array(["a", "b"]))


def test_bad_options():
    with pytest.raises(ValueError):
        stlrob.compile("x < 1", boundary="wrap")
    with pytest.raises(ValueError):
        stlrob.compile("x < 1", until="weak")
    with pytest.raises(stlrob.STLSyntaxError):
        stlrob.compile("G(x < 1")
    with pytest.raises(TypeError):
        stlrob.compile(42)


def test_a_predicate_made_after_the_root_keeps_its_operands():
    # Found by hypothesis: with strict until, p U[0,0] q is min(q, rho_max), which does not
    # read p; the outer until's result is a node shared with the inner one (made before
    # p's predicate), so the pruning walked from too early a node and dropped p's operands.
    f = "((x<-1) U[0,0] G[0,0]((x<-2) U[0,0] (x>z))) U[0,0] (x>z)"
    m = stlrob.compile(f, until="strict", rho_max=5.0)
    x, z = np.array([0.0, 1.0, -3.0, 7.0]), np.zeros(4)
    np.testing.assert_array_equal(m.suffix({"x": x, "z": z}), np.minimum(x - z, 5.0))
    lone = stlrob.compile("(y < -1) U[0,0] (x > z)", until="strict", rho_max=5.0)
    with pytest.raises(ValueError, match="NaN in signal 'y' at index 1"):  # an unread predicate still checks NaN
        lone.signal({"x": x, "z": z, "y": np.array([0.0, np.nan, 0.0, 0.0])})
