"""Hostile input (issue 16): every class of bad input ends in a clear Python exception or
one CLI line with exit status 2, never a crash, a wrong value, a traceback or a runaway
allocation.

Classes: the online monitor after an error, batch lengths, worker threads, resource
bounds (windows longer than the trace, padding, CSV size), deep formulas, output files,
corrupted trajectory files, and the silent oddities (Unicode digits, masked arrays,
duplicate names, non-regular files).
"""

from __future__ import annotations

import gc
import math
import os
import resource
import stat
import subprocess
import sys
import textwrap
import threading
import time
import zipfile
from pathlib import Path

import fuzz
import numpy as np
import pytest
import reference as R
import stlrob
import strategies as S
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from stlrob import _core, cli

SANITIZED = os.environ.get("STLROB_SANITIZED") == "1"
SLOW = 20.0 if SANITIZED else 5.0  # CPU seconds per hostile call (superlinear work takes minutes)
INF = math.inf
_HERE = Path(sys.executable).with_name("stlrob")
EXE = [str(_HERE)] if _HERE.is_file() else [sys.executable, "-m", "stlrob.cli"]


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ----------------------------------------------------------------------------- online monitor after an error

ONLINE_FORMULAS = [
    "H(x > 0)", "O[0,2](x > 0)", "H[0,3](x - v > -1)", "x > 0", "F[0,3](x > 0)", "G(x > 0)",
    "G[1,2](x > 0) | F(v > 1)", "x > 0 U[1,3] v > 0", "x > 0 S v > 0", "x > 0 S[2,4] v > 0",
    "G(x < 1 & (!(v < 2) -> F[1,5] v < 2))", "F(x > 1) U (v / x > 0)", "G(abs(x) * v < 3)",
]


def _pushes(formula, samples, boundary="clip"):
    """Push every sample; a NaN sample must raise ValueError.  Returns the outputs of the
    good ones and the good samples."""
    m = stlrob.compile(formula, signals=("x", "v"), boundary=boundary)
    used = [i for i, name in enumerate(m.signals) if name in m.formula.signals()]  # unused ones are never read
    on = m.online()
    out, good = [], []
    for s in samples:
        if any(math.isnan(s[i]) for i in used) or ("v / x" in formula and s[0] == 0 == s[1]):
            with pytest.raises(ValueError, match="NaN"):
                on.push(s)
        else:
            out.append(on.push(s))
            good.append(s)
    return m, np.array(out), np.array(good)


@pytest.mark.parametrize("formula", ONLINE_FORMULAS)
@pytest.mark.parametrize("boundary", ["clip", "pad"])
def test_failed_push_leaves_the_monitor_as_it_was(formula, boundary):
    nan = math.nan
    samples = [[nan, 1.0], [-1.0, 2.0], [nan, nan], [1.0, -1.0], [0.5, nan], [-1.0, 0.0], [2.0, 3.0],
               [nan, 0.0], [-2.0, 1.0], [0.0, 0.0], [1.5, 0.5]]
    m, out, good = _pushes(formula, samples, boundary)
    trace = {"x": good[:, 0], "v": good[:, 1]}
    np.testing.assert_array_equal(out, m.prefix(trace))
    want = R.prefix(stlrob.parse(formula), trace, boundary=boundary)
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-12)


def test_the_issue_examples():
    on = stlrob.compile("H(x > 0)").online()
    with pytest.raises(ValueError):
        on.push([math.nan])
    assert on.push([1.0]) == 1.0  # was a segfault
    on = stlrob.compile("x > 0").online()
    with pytest.raises(ValueError):
        on.push([math.nan])
    assert on.push([1.0]) == 1.0  # was 1.6e-322
    on = stlrob.compile("F[0,3](x > 0)").online()
    on.push([-1.0])
    with pytest.raises(ValueError):
        on.push([math.nan])
    assert on.push([-1.0]) == -1.0  # was 0.0
    assert on.steps == 2


@settings(max_examples=S.examples(150))
@given(pair=S.formula_and_trace(depth=3, max_len=12), data=st.data())
def test_failed_pushes_change_nothing_random(pair, data):
    f, trace = pair
    names = f.signals()
    rows = S.as_rows(trace, names)
    assume(np.isfinite(rows).all())  # inf - inf would be a NaN error of its own
    m = stlrob.compile(f, signals=names)
    on = m.online()
    bad = data.draw(st.lists(st.integers(0, len(rows)), max_size=4))
    out = []
    for t in range(len(rows) + 1):
        for _ in range(bad.count(t)):
            sample = rows[min(t, len(rows) - 1)].copy()
            sample[data.draw(st.integers(0, len(names) - 1))] = math.nan
            with pytest.raises(ValueError):
                on.push(sample)
        if t < len(rows):
            out.append(on.push(rows[t]))
    np.testing.assert_array_equal(np.array(out), m.prefix(rows))


def _broken_online():
    """A program whose NaN comes from arithmetic above a window (not from a predicate on
    the sample), so it surfaces in the middle of a step: F[0,1](x) - F[0,1](x)."""
    nodes = [(0, -1, -1, 0, 0.0, 0, 0, -1), (10, 0, -1, -1, INF, 0, 0, 1), (3, 1, 1, -1, 0.0, 0, 0, -1)]
    return _core.Online(_core.Monitor(nodes, 1, 0, False, INF, True))


def test_a_failure_mid_step_makes_the_monitor_unusable_until_reset():
    on = _broken_online()
    with pytest.raises(ValueError):
        on.push(np.array([INF]))  # inf - inf, found while the step runs
    for _ in range(3):
        with pytest.raises(RuntimeError, match="reset"):
            on.push(np.array([1.0]))
    on.reset()
    assert on.push(np.array([1.0])) == 0.0
    assert on.push(np.array([2.0])) == 0.0


def test_propagate_online_after_errors_of_shape():
    on = stlrob.compile("G(x > 0)", nan="propagate").online()
    assert on.push([1.0]) == 1.0
    with pytest.raises(ValueError):
        on.push([1.0, 2.0])  # wrong length: nothing pushed
    assert math.isnan(on.push([math.nan]))
    assert on.steps == 2


# ----------------------------------------------------------------------------- batch lengths

WRAPPING = [
    [40, 10_000_000, 2**63 - 1, 9223372036844775819],  # the issue's: the int64 sum wraps to 50
    [40, 2**62, 2**62, 2**62, 2**62 + 10],
    [2**64 - 10, 60],
    np.array([2**64 - 10, 60], dtype=np.uint64),
    [10**30, 50],
    [51],
    [49],
    [25, 26],
]
BAD_TYPES = [[25.0, 25.0], [True, 49], np.array([[25, 25]]), ["25", "25"], [25, None]]
BAD_VALUES = [[-1, 51], [0, 50], [], [50, -(2**63)], np.ma.array([25, 25], mask=[0, 1])]


@pytest.mark.parametrize("method", ["signal_batch", "suffix_batch", "prefix_batch", "robustness_batch"])
@pytest.mark.parametrize("lengths", WRAPPING + BAD_VALUES, ids=repr)
def test_bad_lengths_are_value_errors(method, lengths):
    m = stlrob.compile("H(x > 0) & F[0,2](x < 1)")
    with pytest.raises(ValueError):
        getattr(m, method)(np.ones(50), lengths=lengths)


@pytest.mark.parametrize("lengths", BAD_TYPES, ids=repr)
def test_bad_length_types_are_type_errors(lengths):
    with pytest.raises(TypeError):
        stlrob.compile("x > 0").suffix_batch(np.ones(50), lengths=lengths)


@pytest.mark.parametrize("what", list(_core.What.__members__.values()))
@pytest.mark.parametrize("lengths", [[40, 2**62, 2**62, 2**62, 2**62 + 10], [40, 2**63 - 1, 2**63 - 1, 12],
                                     [51], [-5, 55], [2**63 - 1]])
def test_the_engine_checks_lengths_itself(what, lengths):
    # Past the facade: the C++ core sums with overflow checks.
    m = stlrob.compile("H(x > 0)")
    with pytest.raises(ValueError, match="lengths"):
        m._core.batch(what, np.ones((50, 1)), lengths, 4)


def test_good_lengths_of_any_integer_dtype():
    m = stlrob.compile("H(x > 0) & F[0,2](x < 1)")
    x = np.linspace(-1, 2, 50)
    want = np.concatenate([m.suffix(x[:20]), m.suffix(x[20:])])
    for lengths in ([20, 30], np.array([20, 30], dtype=np.uint8), np.array([20, 30], dtype=np.int16),
                    np.array([20, 30], dtype=object), (20, 30)):
        np.testing.assert_array_equal(m.suffix_batch(x, lengths=lengths), want)


def test_what_is_an_enum():
    m = stlrob.compile("x > 0")
    with pytest.raises(TypeError):
        m._core.run(0, np.ones((3, 1)))
    with pytest.raises(ValueError, match="per episode"):
        m._core.run(_core.What.ROBUSTNESS, np.ones((3, 1)))
    assert m._core.batch(_core.What.ROBUSTNESS, np.ones((3, 1)), [1, 2], 2).tolist() == [1.0, 1.0]


# ----------------------------------------------------------------------------- threads


def test_more_threads_than_episodes_or_than_an_int():
    m = stlrob.compile("G[0,2](x > 0)")
    x = np.linspace(-1, 1, 40)
    want = m.suffix_batch(x, lengths=[10, 30], threads=1)
    np.testing.assert_array_equal(m.suffix_batch(x, lengths=[10, 30], threads=10**12), want)
    np.testing.assert_array_equal(m.suffix_batch(x, lengths=[10, 30], threads=2**40), want)


@pytest.mark.skipif(SANITIZED, reason="AddressSanitizer reserves more address space than the limit")
@pytest.mark.parametrize("spare_mb", [0, 64, 400])
def test_a_thread_that_cannot_start_is_an_exception(spare_mb):
    # Under an address-space limit, starting 300 threads (8 MB of stack each) fails part
    # way; the threads already running are joined and the caller gets an exception.
    code = textwrap.dedent(f"""
        import resource, numpy as np, stlrob
        m = stlrob.compile("H(x > 0) & F[0,2](x < 1)")
        x = np.linspace(-1, 2, 3000)
        want = m.suffix_batch(x, lengths=[10] * 300, threads=1)
        vm = int([l.split()[1] for l in open("/proc/self/status") if l.startswith("VmSize")][0]) * 1024
        limit = vm + {spare_mb} * 2**20
        resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
        try:
            m.suffix_batch(x, lengths=[10] * 300, threads=300)
            print("no error")
        except (RuntimeError, MemoryError) as err:
            print(type(err).__name__, err)
        assert (m.suffix_batch(x, lengths=[10] * 300, threads=1) == want).all()
        print("still works")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "terminate called" not in out.stderr
    assert out.stdout.strip().endswith("still works")
    first = out.stdout.splitlines()[0]
    assert first == "no error" or "thread" in first or first.startswith("MemoryError"), first


# ----------------------------------------------------------------------------- resource bounds

BIG = [10**8, 2**40 - 1]


def _big_formulas(b):
    return [
        f"x > 0 U[{b},{b + 1}] x < 2", f"x > 0 S[{b},{b + 1}] x < 2", f"G[{b},{b + 1}] x > 0",
        f"H[{b},{b + 1}] x > 0", f"F[0,{b}] x > 0", f"O[0,{b}] x > 0", f"x > 0 U[0,{b}] x < 2",
        f"x > 0 S[0,{b}] x < 2", f"G[{b},inf] x > 0", f"F[0,{b}] G[0,{b}] x > 0", f"G(F[{b},{b}] x > 0)",
        f"H[0,{b}] F[0,{b}] x > 0", f"G(F[0,{b}](x > 0) U[3,{b}] O[1,{b}] x < 1)",
    ]


@pytest.mark.parametrize("b", BIG)
@pytest.mark.parametrize("until", ["nonstrict", "strict"])
def test_windows_longer_than_the_trace_cost_nothing(b, until):
    x = np.array([0.5, -1.0, 2.0, 1.0, -0.5, 3.0, 0.0, 1.5, -2.0, 0.25])
    before = peak_mb()
    # With clip, a bound past the trace's end reads what a bound at its length does: the
    # brute-force reference (which does spend memory on the bounds) checks the latter.
    for text, short in zip(_big_formulas(b), _big_formulas(len(x))):
        f = stlrob.parse(short)
        m = stlrob.compile(text, until=until)
        t0 = time.perf_counter()
        got = {"signal": m.signal(x), "suffix": m.suffix(x), "prefix": m.prefix(x)}
        on = m.online()
        got["online"] = np.array([on.push([v]) for v in x])
        assert time.perf_counter() - t0 < SLOW, text
        assert on.memory < 10_000, (text, on.memory)
        trace = {"x": x}
        np.testing.assert_array_equal(got["signal"], R.signal(f, trace, until=until), err_msg=text)
        np.testing.assert_array_equal(got["suffix"], R.suffix(f, trace, until=until), err_msg=text)
        np.testing.assert_array_equal(got["prefix"], R.prefix(f, trace, until=until), err_msg=text)
        np.testing.assert_array_equal(got["online"], got["prefix"], err_msg=text)
    assert peak_mb() - before < 200


@pytest.mark.parametrize("text", _big_formulas(10**8)[:2] + ["F[0,3000000] H[0,3000000] x > 0"])
def test_padding_beyond_the_limit_is_refused_at_compile_time(text):
    with pytest.raises(ValueError, match="samples of padding"):
        stlrob.compile(text, boundary="pad")
    assert stlrob.compile(text, boundary="clip").robustness(np.ones(5)) is not None


def test_padding_within_the_limit_is_exact():
    f = stlrob.parse("F[0,50] H[0,70] x > 0 & x > 0 U[30,90] x < 2")
    x = np.linspace(-1, 2, 30)
    m = stlrob.compile(f, boundary="pad")
    np.testing.assert_array_equal(m.signal(x), R.signal(f, {"x": x}, boundary="pad"))
    np.testing.assert_array_equal(m.prefix(x), R.prefix(f, {"x": x}, boundary="pad"))


@pytest.mark.parametrize("h", [200, 300, 3000])
def test_prefix_of_wide_windows_under_g_is_bounded(h):
    # The prefix passes hold horizon x chunk values; past 256 the online monitor runs.
    m = stlrob.compile(f"G(F[0,{h}] x > 0) & F(H[0,3] x < 1)")
    x = np.round(np.random.default_rng(h).normal(size=6000), 1)
    before = peak_mb()
    got = m.prefix(x)
    assert peak_mb() - before < 100
    on = m.online()
    np.testing.assert_array_equal(got, [on.push([v]) for v in x])


def test_bounds_past_the_engine_limit_are_refused():
    with pytest.raises(stlrob.STLSyntaxError, match="too large"):
        stlrob.parse(f"F[0,{2**40 + 1}] x > 0")
    with pytest.raises(ValueError, match="interval"):
        _core.Monitor([(0, -1, -1, 0, 0.0, 0, 0, -1), (10, 0, -1, -1, 0.0, 0, 0, 2**62)], 1, 0, False, INF, True)


# ----------------------------------------------------------------------------- deep formulas


def _chain(op, n, atom="x > 0"):
    return f" {op} ".join([atom] * (n + 1))


DEEP = [
    ("->", lambda n: _chain("->", n), "abs"), ("U", lambda n: _chain("U", n), "x"),
    ("S", lambda n: _chain("S", n), "x"),
    ("U[0,2]", lambda n: _chain("U[0,2]", n), None), ("&", lambda n: _chain("&", n), "x"),
    ("|", lambda n: _chain("|", n), "x"), ("<->", lambda n: _chain("<->", n), None),
    ("!", lambda n: "!" * (2 * n) + "x > 0", "x"), ("G", lambda n: "G " * n + "x > 0", None),
    ("F[0,1]", lambda n: "F[0,1] " * n + "x > 0", None), ("()", lambda n: "(" * n + "x > 0" + ")" * n, "x"),
    ("+", lambda n: "x" + " + 0" * n + " > 0", "x"), ("*", lambda n: "x" + " * 1" * n + " > 0", "x"),
    ("--", lambda n: "-" * (2 * n) + "x > 0", "x"), ("(+)", lambda n: "(0 + " * n + "x" + ")" * n + " > 0", "x"),
    ("flat &", lambda n: " & ".join(f"x > {i}" for i in range(n)), "flat"),
]


@pytest.mark.parametrize("n", [500, 1500])
@pytest.mark.parametrize(("name", "make", "value"), DEEP, ids=[d[0] for d in DEEP])
def test_deep_formulas_are_ordinary(name, make, value, n):
    text = make(n)
    f = stlrob.parse(text)
    printed = str(f)
    g = stlrob.parse(printed)
    assert g == f and hash(g) == hash(f) and str(g) == printed
    assert name == "()" or repr(f).count("(") >= n
    assert f.signals() == ("x",)
    x = np.array([0.5, -1.0, 2.0, -3.0, 4.0])
    for nan in ("error", "propagate"):
        m = stlrob.compile(f, nan=nan)
        sig = m.signal(x)
        want = {"abs": np.abs(x), "x": x, "flat": x - (n - 1)}.get(value)
        if want is not None:
            np.testing.assert_array_equal(sig, want)
        on = m.online()
        np.testing.assert_array_equal([on.push([v]) for v in x], m.prefix(x))
        np.testing.assert_array_equal(m.suffix_batch(np.tile(x, 2), lengths=[5, 5]), np.tile(m.suffix(x), 2))


@pytest.mark.parametrize("n", [50_001, 150_000, 10**7])
def test_text_past_the_length_limit_is_a_positioned_error(n):
    text = ("x > 0 &\n" * n)[: n - 5] + "x > 0"
    t0 = time.process_time()
    with pytest.raises(stlrob.STLSyntaxError, match="limit is 50000") as info:
        stlrob.parse(text)
    assert time.process_time() - t0 < 0.1
    err = info.value
    assert (err.line - 1) * 8 + err.column == 50_001  # the first character past the limit


@pytest.mark.parametrize("shape", fuzz.LIMIT_SHAPES)
def test_texts_at_the_length_limit_round_trip_or_are_refused(shape):
    text, limit = fuzz.at_limit(shape), stlrob.parser.MAX_FORMULA_CHARS
    assert limit - 20 < len(text) <= limit
    def parse():
        try:
            return stlrob.parse(text)
        except stlrob.STLSyntaxError as err:
            return err

    # The bound catches superlinear parsing (a quadratic one takes minutes here), not noise:
    # the faster of two parses, each after a collection, so that a GC pass over the
    # earlier tests' garbage is not counted (one CI run took 1.15 s, the usual is 0.3 s).
    spent = []
    for _ in range(2):
        gc.collect()
        t0 = time.process_time()
        f = parse()
        spent.append(time.process_time() - t0)
    assert min(spent) < SLOW, (shape, spent)
    if isinstance(f, stlrob.STLSyntaxError):
        # Compact text can print longer than the limit (spaces, parentheses, numbers
        # written out); such a formula is refused, so that every accepted one parses back.
        assert "prints to" in str(f) and (f.line, f.column) == (1, 1)
        assert len(str(stlrob.parser._lark().parse(text))) > limit
        return
    printed = str(f)
    g = stlrob.parse(printed)
    assert len(printed) <= limit and g == f and str(g) == printed


def test_deep_formula_nan_errors_name_the_signal():
    m = stlrob.compile(_chain("&", 3000, "x + 0 * x > 0"))
    with pytest.raises(ValueError, match="NaN in signal 'x' at index 1"):
        m.signal(np.array([1.0, math.nan]))


# ----------------------------------------------------------------------------- silent oddities


@pytest.mark.parametrize("text", ["F[0,\u0663] x > 3", "F[0,3] x > \uff13", "x > \u0661\u0662", "x > 1\u0665",
                                  "F[\u0660,3] x > 0", "x\u00b2 > 0", "x > 1e\u0663"])
def test_only_ascii_digits_are_numbers(text):
    with pytest.raises(stlrob.STLSyntaxError) as info:
        stlrob.parse(text)
    assert info.value.line == 1 and 1 <= info.value.column <= len(text)


def test_masked_samples_are_missing_values():
    x = np.ma.array([1.0, 5.0, 0.0, -1.0], mask=[0, 1, 0, 0])
    with pytest.raises(ValueError, match="NaN in signal 'x' at index 1"):
        stlrob.compile("G(x < 2)").signal(x)
    with pytest.raises(ValueError, match="index 1"):
        stlrob.compile("G(x < 2)").signal({"x": x})
    got = stlrob.compile("x < 2", nan="propagate").signal(x)
    np.testing.assert_array_equal(np.isnan(got), [False, True, False, False])
    rows = np.ma.array(np.ones((3, 2)), mask=[[0, 0], [0, 1], [0, 0]])
    with pytest.raises(ValueError, match="NaN in signal 'v' at index 1"):
        stlrob.compile("G(x + v < 3)").signal(rows)
    on = stlrob.compile("G(x < 2)").online()
    with pytest.raises(ValueError):
        on.push({"x": np.ma.masked})
    with pytest.raises(ValueError):
        on.push(np.ma.array([1.0], mask=[1]))
    assert on.push({"x": 1.0}) == 1.0
    assert stlrob.compile("G(x < 2)").signal(np.ma.array([1.0, 0.0])).tolist() == [1.0, 2.0]  # nothing masked


# ----------------------------------------------------------------------------- the CLI


def run(*args, stdin=None, umask=None):
    def pre():
        if umask is not None:
            os.umask(umask)

    return subprocess.run([*EXE, *map(str, args)], input=stdin, capture_output=True, text=True, timeout=120,
                          preexec_fn=pre if umask is not None else None)


def one_line_error(out, message):
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
    assert out.stderr.startswith("stlrob: error: "), out.stderr
    assert out.stderr.count("\n") == 1, out.stderr
    assert message in out.stderr, out.stderr
    assert out.stdout == ""


@pytest.fixture
def csv(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("x,v\n" + "\n".join(f"{math.sin(i)},{math.cos(i)}" for i in range(20)) + "\n")
    return path


def _npy_with_shape(path, shape):
    header = {"descr": "<f8", "fortran_order": False, "shape": shape}
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, header)
        f.write(np.zeros(4).tobytes())


def _bad_files(tmp):
    good = tmp / "good.npz"
    np.savez(good, x=np.arange(100.0), v=np.arange(100.0))
    data = good.read_bytes()
    (tmp / "truncated.npz").write_bytes(data[: len(data) // 2])
    (tmp / "random.npz").write_bytes(os.urandom(300))
    (tmp / "empty.npz").write_bytes(b"")
    (tmp / "empty.npy").write_bytes(b"")
    (tmp / "random.npy").write_bytes(b"\x93NUMPY" + os.urandom(100))
    _npy_with_shape(tmp / "huge.npy", (2**40,))
    _npy_with_shape(tmp / "huge2.npy", (2**31, 2**31))
    with zipfile.ZipFile(tmp / "huge.npz", "w") as z:
        _npy_with_shape(tmp / "member.npy", (2**40,))
        z.write(tmp / "member.npy", "x.npy")
    np.savez(tmp / "object.npz", x=np.array([{"a": 1}], dtype=object))
    full = np.arange(10.0)
    np.save(tmp / "short.npy", full)
    (tmp / "short.npy").write_bytes((tmp / "short.npy").read_bytes()[:-20])
    (tmp / "latin.csv").write_bytes("x\n1\n\xe9\n".encode("latin-1"))
    (tmp / "dup.csv").write_text("x,x\n1,2\n")
    (tmp / "ragged.csv").write_text("x,v\n1,2\n3\n")
    (tmp / "dir.csv").mkdir()
    (tmp / "dir.npy").mkdir()
    os.mkfifo(tmp / "fifo.npy")
    (tmp / "big.stl").write_text("x > 0 & " * 130_000 + "x > 0")
    (tmp / "latin.stl").write_bytes(b"x > \xe9")
    (tmp / "chain.stl").write_text(_chain("->", 5000))


CLI_ERRORS = [
    (("eval", "x > 0", "{t}/truncated.npz"), "cannot read"),
    (("eval", "x > 0", "{t}/random.npz"), "cannot read"),
    (("eval", "x > 0", "{t}/empty.npz"), "cannot read"),
    (("eval", "x > 0", "{t}/empty.npy", "--signals", "x"), "cannot read"),
    (("eval", "x > 0", "{t}/random.npy", "--signals", "x"), "cannot read"),
    (("eval", "x > 0", "{t}/huge.npy", "--signals", "x"), "bytes after its header"),
    (("eval", "x > 0", "{t}/huge2.npy", "--signals", "x"), "bytes after its header"),
    (("eval", "x > 0", "{t}/huge.npz"), "bytes after its header"),
    (("eval", "x > 0", "{t}/object.npz"), "cannot read"),
    (("eval", "x > 0", "{t}/short.npy", "--signals", "x"), "bytes after its header"),
    (("eval", "x > 0", "{t}/latin.csv"), "not UTF-8"),
    (("eval", "x > 0", "{t}/dup.csv"), "names 'x' twice"),
    (("eval", "x > 0", "{t}/ragged.csv"), "not a numeric CSV"),
    (("eval", "x > 0", "{t}/dir.csv"), "is a directory"),
    (("eval", "x > 0", "{t}/dir.npy"), "is a directory"),
    (("eval", "x > 0", "{t}/fifo.npy", "--signals", "x"), "is a FIFO"),
    (("eval", "x > 0", "{t}"), "is a directory"),
    (("eval", "x > 0", "{t}/good.npz", "--signals", "x,x"), "--signals names 'x' twice"),
    (("eval", "x > 0", "{t}/good.npz", "--signals", "x,"), "empty name"),
    (("eval", "@{t}/big.stl", "{t}/good.npz"), "larger than"),
    (("eval", "@{t}/latin.stl", "{t}/good.npz"), "not UTF-8"),
    (("eval", "@{t}/dir.csv", "{t}/good.npz"), "is a directory"),
    (("eval", "x > 0", "{t}/good.npz", "--signal", "--output", "{t}/nowhere/o.npy"), "no directory"),
    (("eval", "x > 0", "{t}/good.npz", "--signal", "--output", "{t}/dir.csv"), "is a directory"),
    (("eval", "x > 0", "{t}/good.npz", "--signal", "--output", "/proc/stlrob-test.npy"), "cannot write"),
    (("eval", "x > 0", "{t}/good.npz", "--signal", "--output", "/dev/full"), "cannot write"),
    (("eval", "F[0,\u0663] x > 0", "{t}/good.npz"), "line 1, column 5"),
    (("eval", "x > 0 U[1,100000000] x < 2", "{t}/good.npz", "--boundary", "pad"), "samples of padding"),
    (("eval", "G(x < 1)", "{t}/latin.csv.npz"), "no such file"),
]


@pytest.mark.parametrize(("args", "message"), CLI_ERRORS, ids=lambda a: a[2] if isinstance(a, tuple) else "")
def test_cli_user_errors_are_one_line(tmp_path, args, message):
    _bad_files(tmp_path)
    out = run(*[a.format(t=tmp_path) for a in args])
    if message.startswith("line 1"):  # a syntax error: the one message with caret lines
        assert out.returncode == 2 and "Traceback" not in out.stderr and message in out.stderr
        return
    one_line_error(out, message)
    assert not list(tmp_path.glob(".*.tmp")), "a temporary file was left behind"


def test_cli_parse_and_eval_a_long_chain(tmp_path):
    _bad_files(tmp_path)
    out = run("parse", f"@{tmp_path}/chain.stl")
    assert out.returncode == 0, out.stderr
    assert stlrob.parse(out.stdout.splitlines()[0]) == stlrob.parse((tmp_path / "chain.stl").read_text())
    out = run("eval", f"@{tmp_path}/chain.stl", tmp_path / "good.npz", "--format", "json")
    assert out.returncode == 0, out.stderr


def test_csv_on_stdin_is_bounded(monkeypatch, capsys):
    import io

    monkeypatch.setattr(cli, "MAX_CSV_BYTES", 1000)
    for text in ["x\n" + "1\n" * 600, "x\n" + "1" * 5000, "#" * 2000 + "\nx\n1\n"]:
        monkeypatch.setattr(sys, "stdin", io.StringIO(text))
        assert cli.main(["eval", "x > 0", "-"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("stlrob: error: stdin: CSV larger than 1000 bytes") and err.count("\n") == 1
    monkeypatch.setattr(sys, "stdin", io.StringIO("x\n" + "1\n" * 400))
    assert cli.main(["eval", "x > 0", "-"]) == 0


def test_a_large_csv_is_streamed(tmp_path):
    path = tmp_path / "big.csv"
    rows = 2_000_000  # 24 MB of text, 32 MB of float64
    with open(path, "w") as f:
        f.write("x,v\n")
        block = "0.5,1.25\n1.5,-0.75\n" * 5000
        for _ in range(rows // 10_000):
            f.write(block)
    code = ("import resource, sys; from stlrob import cli; rc = cli.main(['eval', 'G(x < 2)', sys.argv[1]]); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024, rc)")
    base = subprocess.run([sys.executable, "-c", code.replace("sys.argv[1]", "'/dev/null/x.npy'")],
                          capture_output=True, text=True, timeout=120)
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    peak, rc = map(int, out.stdout.split()[-2:])
    baseline = int(base.stdout.split()[-2])
    assert rc == 0 and "robustness: 0.5" in out.stdout
    assert peak - baseline < 200, (peak, baseline)  # the old reader took ~25x the file


def test_a_fifo_csv_is_streamed(tmp_path):
    fifo = tmp_path / "in.csv"
    os.mkfifo(fifo)

    def feed():
        with open(fifo, "w") as f:
            f.write("x\n1\n0.5\n")

    writer = threading.Thread(target=feed)
    writer.start()
    out = run("eval", "G(x > 0)", fifo)
    writer.join()
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("robustness: 0.5")


def test_output_into_devices_and_fifos(tmp_path, csv):
    out = run("eval", "x > 0", csv, "--signal", "--output", "/dev/null")
    assert out.returncode == 0, out.stderr
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    fifo = tmp_path / "out.npy"
    os.mkfifo(fifo)
    got = {}

    def drain():
        with open(fifo, "rb") as f:
            got["bytes"] = f.read()

    reader = threading.Thread(target=drain)
    reader.start()
    out = run("eval", "x > 0", csv, "--signal", "--output", fifo)
    reader.join()
    assert out.returncode == 0, out.stderr
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)  # written into, not replaced
    (tmp_path / "copy.npy").write_bytes(got["bytes"])
    want = stlrob.compile("x > 0").signal(cli.load_trajectory(str(csv), None))
    np.testing.assert_array_equal(np.load(tmp_path / "copy.npy", allow_pickle=False), want)


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_output_files_respect_the_umask(tmp_path, csv, umask):
    target = tmp_path / "s.npy"
    assert run("eval", "x > 0", csv, "--signal", "--output", target, umask=umask).returncode == 0
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask
    target.chmod(0o640)  # replacing a file keeps its permissions
    assert run("eval", "x > 0", csv, "--suffix", "--output", target, umask=umask).returncode == 0
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    link = tmp_path / "link.npy"
    link.symlink_to(target)
    assert run("eval", "x > 0", csv, "--prefix", "--output", link).returncode == 0
    assert link.is_symlink() and np.load(target).shape == (20,)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.npy", "s.npy", "t.csv"]
