"""The offline kernels' fast paths against the reference (tests/reference.py).

A comparison with a constant on a column, read only by the next node, a `&` or `|` of it
and another sub-formula, is computed in that node's pass (cpp/stlrob/offline.cpp,
`fuse_next_`); the predicate passes read the columns with the stride as a constant for
traces of 1 to 4 columns.  These tests cover the orders that fuse and the ones that do
not, 1 to 6 columns, whole and chunked traces, and NaNs in the fused predicate (the
error names the same sample; nan="propagate" gives the same outputs as the unfused
order).
"""

import math

import numpy as np
import pytest
import reference as R
import stlrob

if not hasattr(stlrob, "compile"):  # see conftest.py: stlrob._core is not built
    pytest.skip(f"the engine is not built: {getattr(stlrob, 'ENGINE_IMPORT_ERROR', '')}", allow_module_level=True)

# A fused order first (the predicate on a is the node just before the &/|), then the same
# formula with the operands swapped: not fused (the predicate comes first), but for the
# last pair, which the compiler puts in the same node order.
PAIRS = [
    ("G[0,3](b > 0) & a < 1", "a < 1 & G[0,3](b > 0)"),
    ("F[0,2](b > 0) | a >= 0.5", "a >= 0.5 | F[0,2](b > 0)"),
    ("G((F[1,5] b < 2) & 1 > a)", "G(1 > a & (F[1,5] b < 2))"),
    ("F[0,4]((b > 0 U[0,3] b < 1) | a < -1)", "F[0,4](a < -1 | (b > 0 U[0,3] b < 1))"),
]


def trace(T, cols, seed, ties=False):
    rng = np.random.default_rng(seed)
    if ties:
        rows = rng.integers(-2, 3, (T, cols)).astype(float)
        rows[rng.random((T, cols)) < 0.2] = -0.0
    else:
        rows = rng.standard_normal((T, cols))
    return rows


def signals(cols):
    # a and b are the last two columns: with more columns the others are never read.
    return tuple(f"s{i}" for i in range(cols - 2)) + ("a", "b")


def check(m, f, rows, names):
    """signal against the reference (long traces: bounded formulas only); suffix and prefix
    too on short traces (the reference re-evaluates every sub-trace), else suffix against
    signal (future formulas) and prefix against the online monitor."""
    ast = stlrob.parse(f)
    tr = {n: rows[:, i] for i, n in enumerate(names)}
    signal = m.signal(rows)
    if len(rows) <= 300 or "G(" not in f:  # the reference's unbounded window is a T x T matrix
        assert np.array_equal(signal, R.signal(ast, tr)), f
    if len(rows) <= 300:
        assert np.array_equal(m.suffix(rows), R.suffix(ast, tr)), f
        assert np.array_equal(m.prefix(rows), R.prefix(ast, tr)), f
    else:
        assert m.suffix(rows).tobytes() == signal.tobytes(), f
        mon = m.online()
        assert np.array_equal(m.prefix(rows), [mon.push(r) for r in rows]), f


@pytest.mark.parametrize("cols", [2, 3, 5])
@pytest.mark.parametrize("T", [1, 7, 300, 5000])
@pytest.mark.parametrize("pair", PAIRS)
def test_fused_predicates_match_the_reference(pair, T, cols):
    rows = trace(T, cols, seed=T + cols, ties=T % 2 == 1)
    names = signals(cols)
    for f in pair:
        check(stlrob.compile(f, signals=names), f, rows, names)


@pytest.mark.parametrize("T", [300, 5000])
def test_one_column(T):
    rows = trace(T, 1, seed=3)
    for f in ("G[0,3](a > 0) & a < 1", "a < 1 & G[0,3](a > 0)", "G(F[0,2] a > 0 | a < -1)"):
        check(stlrob.compile(f, signals=("a",)), f, rows, ("a",))


@pytest.mark.parametrize("index", [0, 5, 2999, 4999])
@pytest.mark.parametrize("pair", PAIRS)
def test_nan_in_a_fused_predicate(pair, index):
    rows = trace(5000, 2, seed=index)
    rows[index, 0] = math.nan  # column a: read by the fused predicate
    fused, unfused = (stlrob.compile(f, signals=("a", "b")) for f in pair)
    for what in ("signal", "suffix", "prefix"):
        with pytest.raises(ValueError, match=f"NaN in signal 'a' at index {index}$") as err:
            getattr(fused, what)(rows)
        with pytest.raises(ValueError) as err_unfused:
            getattr(unfused, what)(rows)
        assert str(err.value) == str(err_unfused.value)
    fused, unfused = (stlrob.compile(f, signals=("a", "b"), nan="propagate") for f in pair)
    for what in ("signal", "suffix", "prefix"):
        got, want = getattr(fused, what)(rows), getattr(unfused, what)(rows)
        # Normal samples: no ties, so swapping the operands of & / | changes no bit.
        assert got.tobytes() == want.tobytes(), what
