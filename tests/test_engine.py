"""Cost and memory of the streaming monitor, measured by counters (not timers).

`work` counts the node positions the monitor computes; `memory` the doubles it holds.
docs/engine.md states what they should be; these tests pin those statements down.
"""

import numpy as np
import pytest
import stlrob

RNG = np.random.default_rng(0)


def stream(formula, steps, signals=("x", "v")):
    m = stlrob.compile(formula, signals=signals)
    mon = m.online()
    rows = RNG.normal(size=(steps, len(signals)))
    checkpoints = {}
    for t, row in enumerate(rows, 1):
        mon.push(row)
        if t in (1000, 2000, 4000, steps):
            checkpoints[t] = (mon.work, mon.memory)
    return checkpoints


def per_step(cp, t0, t1):
    return (cp[t1][0] - cp[t0][0]) / (t1 - t0)


@pytest.mark.parametrize("formula", [
    "G(x<1 & (!(v<2) -> F[1,5] v<2))",   # the paper's phi_run
    "G(!(x > 0) -> F[1,5] x > 0)",      # phi_circle
    "F[0,1000](x > 0)",                # a wide bounded window at the top
    "G[0,10](x < 1) & (x > 0 U[0,20] v > 0)",
    "G(x > 0 -> H[0,3] v > 0)",       # a past operator inside
])
def test_constant_work_and_bounded_memory(formula):
    cp = stream(formula, 8000)
    # Work per step does not grow with the trace length ...
    assert per_step(cp, 4000, 8000) <= per_step(cp, 1000, 2000) * 1.05 + 1
    # ... and memory stays bounded by the formula's horizon, not by the trace.
    assert cp[8000][1] <= max(2 * cp[2000][1], 4096)


def test_work_per_step_scales_with_nested_window_not_trace():
    # Under an unbounded G, a nested F[0,w] is recomputed over its horizon each step.
    small = stream("G(x > 0 -> F[0,10] v > 0)", 4000)
    large = stream("G(x > 0 -> F[0,100] v > 0)", 4000)
    ratio = per_step(large, 2000, 4000) / per_step(small, 2000, 4000)
    assert 3 < ratio < 12


def test_top_level_window_costs_the_same_for_any_width():
    narrow = stream("F[0,10](x > 0)", 4000)
    wide = stream("F[0,1000](x > 0)", 4000)
    assert per_step(wide, 2000, 4000) == pytest.approx(per_step(narrow, 2000, 4000), abs=1)


def test_nested_unbounded_future_grows_linearly():
    # Documented limitation: an unbounded F under an unbounded F recomputes the whole
    # frontier, so work per step grows with t (quadratic total) and memory with t.
    cp = stream("F(x > 0 & F v > 0)", 4000)
    assert per_step(cp, 2000, 4000) > 1.5 * per_step(cp, 1000, 2000)
    assert cp[4000][1] > cp[1000][1]


def test_reset_starts_over():
    m = stlrob.compile("G(x<1 & (!(v<2) -> F[1,5] v<2))")
    rows = RNG.normal(size=(50, 2))
    mon = m.online()
    first = [mon.push(r) for r in rows]
    mon.reset()
    assert mon.steps == 0 and mon.work == 0
    assert [mon.push(r) for r in rows] == first


@pytest.mark.parametrize("boundary", ["clip", "pad"])
@pytest.mark.parametrize("formula", [
    "G(x<1 & (!(v<2) -> F[1,5] v<2))",
    "F[0,1000](x > 0) & G[2,inf](v > -1)",
    "(x>0) U[0,20] (v>0) | !(v > 0 U x > 1)",
    "F(x > 1) <-> (G[3,9](F[0,4](v > 0) -> x < 2) | F[7,inf](x < -2))",
    "G(x > 0 -> F[0,100] (v > 0 & F[2,6] x < 0))",
])
def test_whole_trace_prefix_equals_the_streaming_monitor_over_many_chunks(formula, boundary):
    # The whole-trajectory prefix is computed in cache-sized chunks of passes (docs/engine.md);
    # the streaming monitor is the reference here (itself checked against tests/reference.py).
    m = stlrob.compile(formula, signals=("x", "v"), boundary=boundary)
    rows = np.round(RNG.normal(size=(10_000, 2)), 1)  # ties are frequent
    mon = m.online()
    streamed = np.array([mon.push(r) for r in rows])
    np.testing.assert_array_equal(m.prefix(rows), streamed)


@pytest.mark.parametrize("boundary", ["clip", "pad"])
@pytest.mark.parametrize("formula", [
    "G(x<1 & (!(v<2) -> F[1,5] v<2))",
    "F[0,300](x > 0) & G[2,inf](v > -1)",
    "(x>0) U[0,20] (v>0) | !(v > 0 U x > 1)",
    "G(F(x > 1) -> F[3,inf](v < 0 U[2,9] x > 0))",  # scans nested in scans
    "F[2,5](G[1,inf](x > -1.5)) <-> G[0,40](x - v < 2)",
    "G(F[0,128](x > 0) U v > 0)",    # the largest lookahead of the smallest chunk (1024)
    "F(G[0,2048](x > -2) & v > 0)",  # the largest lookahead chunked at all (chunks of 16384)
])
def test_chunked_signal_equals_the_whole_trace_evaluation(formula, boundary):
    # Long future-only traces are evaluated backwards in cache-sized chunks whose scans
    # restart from carried values (docs/engine.md); the whole-trace evaluation is the
    # reference here (itself checked against tests/reference.py on short traces).
    m = stlrob.compile(formula, signals=("x", "v"), boundary=boundary)
    rows = np.round(RNG.normal(size=(70_000, 2)), 1)  # more than four chunks of 16384
    chunked = m._core.run(stlrob._core.What.SIGNAL, rows)
    whole = m._core.run(stlrob._core.What.SIGNAL, rows, chunked=False)
    np.testing.assert_array_equal(chunked, whole)


@pytest.mark.parametrize("formula", [
    "G(x<1 & (!(v<2) -> F[1,5] v<2))",
    "(x>0) U[0,20] (v>0) | !(v > 0 U x > 1)",
    "F[0,40](x > 0) & G[2,9](v > -1 | F[0,3] x < 0)",
])
def test_prefix_state_kept_between_episodes_does_not_leak(formula):
    # One evaluator runs the episodes of a batch one after another and keeps its prefix
    # buffers: long, short and one-row episodes in turn must each equal a fresh call.
    lengths = [3000, 7, 1, 250, 2, 5000, 40, 1, 1100]
    rows = np.round(RNG.normal(size=(sum(lengths), 2)), 1)
    m = stlrob.compile(formula, signals=("x", "v"))
    batch = m.prefix_batch(rows, lengths=lengths, threads=1)
    start = 0
    for n in lengths:
        fresh = stlrob.compile(formula, signals=("x", "v"))
        np.testing.assert_array_equal(batch[start:start + n], fresh.prefix(rows[start:start + n]))
        start += n


def direct_window(x, a, b, agg, empty):
    """agg of x over [t+a, min(t+b, T-1)] for every t (b None: to the end), directly."""
    T = len(x)
    last = T if b is None else b
    return np.array([agg(x[t + a:t + last + 1]) if t + a < T else empty for t in range(T)])


@pytest.mark.parametrize("T", [127, 128, 1001, 5003])
def test_long_windows_and_scans_equal_direct_min_max(T):
    # The short traces of the reference tests keep to the kernels' simple paths; long ones
    # take the others (scans in 8 segments from 128 samples on, van Herk blocks four at a
    # time and one at a time, chunks), here against a direct min/max on a trace with ties.
    x = np.round(RNG.normal(size=T), 1)
    rows, rev = x[:, None], x[::-1]
    inf = np.inf
    cases = [("G(x > 0)", direct_window(x, 0, None, np.min, inf)),
             ("F(x > 0)", direct_window(x, 0, None, np.max, -inf)),
             ("H(x > 0)", direct_window(rev, 0, None, np.min, inf)[::-1]),
             ("O[2,2500](x > 0)", direct_window(rev, 2, 2500, np.max, -inf)[::-1])]
    cases += [(f"F[{a},{b}](x > 0)", direct_window(x, a, b, np.max, -inf))
              for a, b in [(1, 5), (0, 10), (3, 300), (0, 1000), (0, 2048)]]
    for formula, expected in cases:
        m = stlrob.compile(formula, signals=("x",))
        np.testing.assert_array_equal(m.signal(rows), expected, err_msg=formula)
    # Prefixes: the top window's running aggregate.
    np.testing.assert_array_equal(stlrob.compile("G(x > 0)", signals=("x",)).prefix(rows), np.minimum.accumulate(x))
    wide = stlrob.compile("F[0,1000](x > 0)", signals=("x",)).prefix(rows)
    np.testing.assert_array_equal(wide, np.maximum.accumulate(x)[np.minimum(np.arange(T), 1000)])
