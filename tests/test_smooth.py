"""The smooth semantics (docs/semantics.md#smooth-semantics): values, gradients, limits.

* Values against `SmoothRef` below, a brute force written from the docs only: every
  window's log-sum-exp over its terms directly, the until recursion run anew on each
  window (O(T*w)), on the trace extended by the padding the monitor reports.
* Gradients against torch autograd on the same brute force run with torch scalars, and
  against central finite differences of the engine's forward pass.
* The limit beta -> inf: |smooth - classical| within the bound of the docs (log k / beta
  per window of k terms, added along the formula), and the bound attained.
* Large beta and large values: no inf/NaN; batches; bad input (the stlrob.torch gradcheck
  of smooth monitors is in tests/test_grad.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import stlrob
import strategies as S
from hypothesis import given, settings
from hypothesis import strategies as st
from stlrob import ast as A

if not hasattr(stlrob, "compile"):  # see conftest.py: stlrob._core is not built
    pytest.skip(f"the engine is not built: {getattr(stlrob, 'ENGINE_IMPORT_ERROR', '')}", allow_module_level=True)

inf = math.inf
WHICH = ("signal", "suffix", "prefix", "robustness")
BETAS = st.sampled_from([0.5, 2.0, 10.0])


# ----------------------------------------------------------------------------- brute force


class _Numpy:
    """Scalar operations on floats."""

    @staticmethod
    def smax(values, beta):
        m = max(values)
        if math.isinf(m):
            return m
        return m + math.log(sum(math.exp(beta * (v - m)) for v in values)) / beta

    @staticmethod
    def const(c):
        return float(c)


class _Torch:
    """Scalar operations on 0-d float64 tensors (autograd)."""

    def __init__(self, torch):
        self.torch = torch

    def smax(self, values, beta):
        t = self.torch
        return t.logsumexp(t.stack([t.as_tensor(v, dtype=t.float64) * beta for v in values]), 0) / beta

    def const(self, c):
        return self.torch.tensor(float(c), dtype=self.torch.float64)


def _expr(e, row):
    if isinstance(e, A.Num):
        return e.value
    if isinstance(e, A.Var):
        return row[e.name]
    if isinstance(e, A.Neg):
        return -_expr(e.arg, row)
    if isinstance(e, A.Abs):
        return abs(_expr(e.arg, row))
    a, b = _expr(e.left, row), _expr(e.right, row)
    return {"+": a + b, "-": a - b, "*": a * b, "/": a / b}[e.op]


class _Core:
    """The until/since core of the lowering: the recursion on [t, t+w] (w None: unbounded)."""

    def __init__(self, p, q, w, past):
        self.p, self.q, self.w, self.past = p, q, w, past


class SmoothRef:
    """rho(f, t) for t on the extended range [-front, N-1+back] (docs: every window is cut
    to that range; with pad an empty window reads its operand at the range's edge)."""

    def __init__(self, ops, rows, names, boundary, rho_max, beta, front, back):
        self.ops, self.rows, self.names = ops, rows, names
        self.n = len(rows)
        self.pad, self.rho_max, self.beta = boundary == "pad", rho_max, beta
        self.lo, self.hi = -front, self.n - 1 + back
        self.memo = {}

    def smax(self, values):
        return self.ops.smax(values, self.beta)

    def smin(self, values):
        return -self.smax([-v for v in values])

    def __call__(self, f, t):
        key = (id(f), t)
        if key not in self.memo:
            self.memo[key] = (f, self._eval(f, t))  # f kept alive: ids stay unique
        return self.memo[key][1]

    def _eval(self, f, t):
        rm = self.rho_max
        if isinstance(f, A.Const):
            return self.ops.const(rm if f.value else -rm)
        if isinstance(f, A.Compare):
            r = min(max(t, 0), self.n - 1)
            row = {name: self.rows[r][i] for i, name in enumerate(self.names)}
            left, right = _expr(f.left, row), _expr(f.right, row)
            return right - left if f.op in ("<", "<=") else left - right
        if isinstance(f, A.Not):
            return -self(f.arg, t)
        if isinstance(f, (A.And, A.Or, A.Implies, A.Iff)):
            a, b = self(f.left, t), self(f.right, t)
            if isinstance(f, A.And):
                return self.smin([a, b])
            if isinstance(f, A.Or):
                return self.smax([a, b])
            if isinstance(f, A.Implies):
                return self.smax([-a, b])
            return self.smin([self.smax([-a, b]), self.smax([a, -b])])
        if isinstance(f, (A.Always, A.Eventually, A.Historically, A.Once)):
            a, b = f.interval.lo, f.interval.hi
            future = isinstance(f, (A.Always, A.Eventually))
            if future:
                positions = range(t + a, min(self.hi if b is None else t + b, self.hi) + 1)
            else:
                positions = range(max(self.lo if b is None else t - b, self.lo), t - a + 1)
            is_min = isinstance(f, (A.Always, A.Historically))
            if len(positions) == 0:
                if self.pad:
                    return self(f.arg, self.hi if future else self.lo)
                return self.ops.const(rm if is_min else -rm)
            values = [self(f.arg, s) for s in positions]
            return self.smin(values) if is_min else self.smax(values)
        if isinstance(f, _Core):
            if f.past:
                far = self.lo if f.w is None else max(t - f.w, self.lo)
                steps = range(far, t + 1)
            else:
                far = self.hi if f.w is None else min(t + f.w, self.hi)
                steps = range(far, t - 1, -1)
            u = self.ops.const(-inf)
            for j in steps:
                u = self.smin([self(f.p, j), self.smax([self(f.q, j), u])])
            return u
        # p U[a,b] q = F[a,a](H[1,a] p & core[0, b-a]), since mirrored (the lowering)
        a, b = f.interval.lo, f.interval.hi
        past = isinstance(f, A.Since)
        core = _Core(f.left, f.right, None if b is None else b - a, past)
        if a == 0:
            return self(core, t)
        # p must hold on the a steps before the window: H[1,a] p (until), G[1,a] p (since)
        guard = (A.Always if past else A.Historically)(f.left, A.Interval(1, a))
        return self._shift(f, core, guard, a, past, t)

    def _shift(self, f, core, guard, a, past, t):
        # F[a,a](guard & core) (until) or O[a,a](guard & core) (since); memoized per f.
        def inner(s):
            key = (id(f), "inner", s)
            if key not in self.memo:
                self.memo[key] = (f, self.smin([self(guard, s), self(core, s)]))
            return self.memo[key][1]

        s = t - a if past else t + a
        if self.lo <= s <= self.hi:
            return inner(s)
        if self.pad:
            return inner(self.lo if past else self.hi)
        return self.ops.const(-self.rho_max)


def margins(m, boundary):
    an = m._core.analysis()
    return (an["pad_front"], an["pad_back"]) if boundary == "pad" else (0, 0)


def reference(ops, f, rows, names, which, boundary, rho_max, beta, front, back):
    n = len(rows)

    def rho0(lo, hi):
        return SmoothRef(ops, rows[lo:hi], names, boundary, rho_max, beta, front, back)

    if which in ("signal", "robustness"):
        ref = rho0(0, n)
        out = [ref(f, t) for t in range(n)]
        return out[:1] if which == "robustness" else out
    if which == "suffix":
        return [rho0(t, n)(f, 0) for t in range(n)]
    return [rho0(0, t + 1)(f, 0) for t in range(n)]


def _case(data, boundary, rho_max, beta, max_len=8):
    f = data.draw(S._with_signals(S.formulas(3)))
    names = f.signals()
    rows = S.as_rows(data.draw(S.continuous_traces(names, max_len=max_len)), names)
    m = stlrob.compile(f, signals=names, boundary=boundary, rho_max=rho_max, semantics="smooth", temperature=beta)
    return f, names, rows, m


# ----------------------------------------------------------------------------- values


@settings(max_examples=S.examples(300), deadline=None)
@given(st.data(), st.sampled_from(["clip", "pad"]), st.sampled_from([inf, 5.0]), BETAS, st.sampled_from(WHICH))
def test_values_match_brute_force(data, boundary, rho_max, beta, which):
    f, names, rows, m = _case(data, boundary, rho_max, beta)
    front, back = margins(m, boundary)
    expected = reference(_Numpy, f, rows.tolist(), names, which, boundary, rho_max, beta, front, back)
    got = np.atleast_1d(getattr(m, which)(rows))
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------- gradients


def _grad_output(which, n, seed):
    rng = np.random.default_rng(seed)
    return float(rng.standard_normal()) if which == "robustness" else rng.standard_normal(n)


@settings(max_examples=S.examples(200), deadline=None)
@given(st.data(), st.sampled_from(["clip", "pad"]), BETAS, st.sampled_from(WHICH), st.integers(0, 2**31))
def test_vjp_matches_torch_autograd_on_brute_force(data, boundary, beta, which, seed):
    torch = pytest.importorskip("torch")
    rho_max = 5.0  # finite: every output is finite, so autograd has no inf - inf
    f, names, rows, m = _case(data, boundary, rho_max, beta, max_len=7)
    front, back = margins(m, boundary)
    x = torch.tensor(rows, requires_grad=True)
    out = reference(_Torch(torch), f, list(x), names, which, boundary, rho_max, beta, front, back)
    out = torch.stack([torch.as_tensor(o, dtype=torch.float64) for o in out])
    np.testing.assert_allclose(out.detach().numpy(), np.atleast_1d(getattr(m, which)(rows)), rtol=1e-9, atol=1e-9)
    g = _grad_output(which, len(rows), seed)
    loss = (out * torch.as_tensor(np.atleast_1d(g), dtype=torch.float64)).sum()
    if loss.requires_grad:
        (expected,) = torch.autograd.grad(loss, x, allow_unused=True, materialize_grads=True)
        expected = expected.numpy()
    else:  # constant outputs (true/false, empty windows)
        expected = np.zeros_like(rows)
    np.testing.assert_allclose(m.vjp(rows, g, which), expected, rtol=1e-9, atol=1e-9)


@settings(max_examples=S.examples(150), deadline=None)
@given(st.data(), st.sampled_from(["clip", "pad"]), st.sampled_from(WHICH), st.integers(0, 2**31))
def test_vjp_matches_finite_differences(data, boundary, which, seed):
    f, names, rows, m = _case(data, boundary, 5.0, 1.5, max_len=7)
    g = np.atleast_1d(_grad_output(which, len(rows), seed))
    fn = lambda r: np.atleast_1d(getattr(m, which)(r)) @ g  # noqa: E731
    h = 1e-6
    expected = np.zeros_like(rows)
    kink = np.zeros(rows.shape, dtype=bool)  # abs(.) at 0 inside the step
    for i, c in np.ndindex(*rows.shape):
        up, down = rows.copy(), rows.copy()
        up[i, c] += h
        down[i, c] -= h
        base, fu, fd = fn(rows), fn(up), fn(down)
        kink[i, c] = not math.isclose((fu - base) / h, (base - fd) / h, rel_tol=1e-4, abs_tol=1e-4)
        expected[i, c] = (fu - fd) / (2 * h)
    np.testing.assert_allclose(m.vjp(rows, g if which != "robustness" else g[0], which)[~kink], expected[~kink],
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("boundary", ["clip", "pad"])
@pytest.mark.parametrize("w", [0, 1, 6, 29, 300])
def test_bounded_until_on_long_traces_and_wide_windows(boundary, w):
    # The engine slides products of the recursion's steps in blocks of the window's width
    # (docs/semantics.md, *Cost and numerics*): over many blocks, windows cut at the ends and
    # infinite operands (true, false, +-inf samples), values are the brute force's, and
    # gradients (finite operands) torch autograd's on it.
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(w)
    names = ("x", "v")
    rows = rng.standard_normal((70, 2)) * 3
    wild = rows.copy()
    wild[rng.random(70) < 0.08, 0] = inf
    wild[rng.random(70) < 0.08, 0] = -inf
    wild[rng.random(70) < 0.08, 1] = inf
    wild[rng.random(70) < 0.08, 1] = -inf
    texts = [f"x > 0 U[0,{w}] v > 0", f"x > 0 S[0,{w}] v > 0", f"(x > 0 | true) U[2,{w + 2}] v > 0",
             f"x > 0 S[1,{w + 1}] (v > 0 & false)", f"x > 0 U[0,{w}] (v > 0 | true)"]
    for text in texts:
        f = stlrob.parse(text)
        beta = 2.0
        m = stlrob.compile(f, signals=names, boundary=boundary, semantics="smooth", temperature=beta)
        front, back = margins(m, boundary)
        for r in (rows, wild):
            expected = reference(_Numpy, f, r.tolist(), names, "signal", boundary, inf, beta, front, back)
            np.testing.assert_allclose(m.signal(r), expected, rtol=1e-12, atol=1e-12, err_msg=text)
        x = torch.tensor(rows[:40], requires_grad=True)
        out = torch.stack(reference(_Torch(torch), f, list(x), names, "signal", boundary, 5.0, beta, front, back))
        g = rng.standard_normal(40)
        m5 = stlrob.compile(f, signals=names, boundary=boundary, rho_max=5.0, semantics="smooth", temperature=beta)
        (want,) = torch.autograd.grad((out * torch.as_tensor(g)).sum(), x)
        np.testing.assert_allclose(m5.vjp(rows[:40], g), want.numpy(), rtol=1e-10, atol=1e-12, err_msg=text)


# ----------------------------------------------------------------------------- beta -> infinity


def error_bound(f, beta, n_ext):
    """The bound of docs/semantics.md on |smooth - classical| (any position): log(k)/beta
    for each soft min/max of k terms, added along the formula (each is monotone and
    moves by at most its own bound on top of its operands')."""
    L = lambda k: math.log(max(1, k)) / beta  # noqa: E731
    if isinstance(f, (A.Compare, A.Const)):
        return 0.0
    if isinstance(f, A.Not):
        return error_bound(f.arg, beta, n_ext)
    if isinstance(f, (A.And, A.Or, A.Implies, A.Iff)):
        e = max(error_bound(f.left, beta, n_ext), error_bound(f.right, beta, n_ext))
        return e + (2 if isinstance(f, A.Iff) else 1) * L(2)
    a, b = f.interval.lo, f.interval.hi
    if isinstance(f, (A.Always, A.Eventually, A.Historically, A.Once)):
        k = n_ext if b is None else min(b - a + 1, n_ext)
        return L(k) + error_bound(f.arg, beta, n_ext)
    ep, eq = error_bound(f.left, beta, n_ext), error_bound(f.right, beta, n_ext)
    k = n_ext if b is None else min(b - a + 1, n_ext)
    core = L(k + 1) + max(ep, eq)  # the recursion: -log(k+1)/beta <= smooth - classical <= log(k)/beta
    if a == 0:
        return core
    return L(2) + max(L(min(a, n_ext)) + ep, core)  # soft min of the guard H[1,a] p and the core


@settings(max_examples=S.examples(150), deadline=None)
@given(st.data(), st.sampled_from(["clip", "pad"]), st.sampled_from([inf, 5.0]), st.sampled_from(WHICH))
def test_converges_to_classical_within_the_bound(data, boundary, rho_max, which):
    f = data.draw(S._with_signals(S.formulas(3)))
    names = f.signals()
    rows = S.as_rows(data.draw(S.continuous_traces(names, max_len=10)), names)
    c = stlrob.compile(f, signals=names, boundary=boundary, rho_max=rho_max)
    classical = np.atleast_1d(getattr(c, which)(rows))
    for beta in (1.0, 10.0, 1e3, 1e5):
        m = stlrob.compile(f, signals=names, boundary=boundary, rho_max=rho_max, semantics="smooth", temperature=beta)
        front, back = margins(m, boundary)
        smooth = np.atleast_1d(getattr(m, which)(rows))
        same = smooth == classical  # also equal infinities
        assert np.isfinite(smooth[~same]).all() and np.isfinite(classical[~same]).all()
        diff = np.abs(np.where(same, 0.0, smooth - np.where(same, 0.0, classical)))
        bound = error_bound(f, beta, len(rows) + front + back)
        assert (diff <= bound * (1 + 1e-9) + 1e-12 * (1 + np.abs(np.where(same, 0, classical)))).all(), \
            (beta, diff.max(), bound)


@pytest.mark.parametrize("beta", [0.5, 3.0, 100.0])
def test_the_bound_is_attained(beta):
    # k equal terms: smax = value + log(k)/beta exactly, smin = value - log(k)/beta.
    x = np.full((20, 1), 0.25)
    for text, k, sign in [("F[0,6](x > 0)", 7, 1), ("G[2,5](x > 0)", 4, -1), ("F(x > 0)", 20, 1),
                          ("O[0,3](x > 0)", 4, 1)]:
        m = stlrob.compile(text, semantics="smooth", temperature=beta)
        t = 19 if text.startswith("O") else 0
        assert m.signal(x)[t] == pytest.approx(0.25 + sign * math.log(k) / beta, rel=1e-12, abs=1e-12)
    # until with p far above q: the recursion adds up q's k times, log(k)/beta above q.
    xy = np.column_stack([np.full(20, 50.0), np.full(20, 0.25)])
    m = stlrob.compile("x > 0 U[0,9] y > 0", semantics="smooth", temperature=beta)
    assert m.robustness(xy) == pytest.approx(0.25 + math.log(10) / beta, rel=1e-9)
    assert stlrob.compile("x > 0 U[0,9] y > 0").robustness(xy) == 0.25


def test_large_beta_and_large_values_stay_finite():
    rng = np.random.default_rng(3)
    formulas = ["G(x < 1 & (!(v < 2) -> F[1,5] v < 2))", "F[0,50](x > 0)", "G[0,50](x > 0)",
                "x > 0 U[0,20] v > 1", "x > 0 U v > 1", "H[0,30](x > v) | O(v > 0)", "x > 0 S[2,9] v > 0"]
    for scale in (1.0, 1e6, 1e150):
        rows = rng.standard_normal((400, 2)) * scale
        for beta in (1e6, 1e12):
            for text in formulas:
                for boundary in ("clip", "pad"):
                    m = stlrob.compile(text, signals=("x", "v"), boundary=boundary, semantics="smooth",
                                       temperature=beta)
                    c = stlrob.compile(text, signals=("x", "v"), boundary=boundary)
                    value, classical = m.signal(rows), c.signal(rows)
                    empty = np.isinf(classical)  # empty windows: -+rho_max = -+inf, exactly
                    np.testing.assert_array_equal(value[empty], classical[empty])
                    value, classical = value[~empty], classical[~empty]
                    assert np.isfinite(value).all(), (text, scale, beta)
                    k = 7 * len(rows)  # far more than every bound needs here
                    assert (np.abs(value - classical) <= 10 * math.log(k) / beta + 1e-12 * np.abs(classical)).all()
                    grad = m.vjp(rows, np.ones(len(rows)))
                    assert np.isfinite(grad).all(), (text, scale, beta)


def test_gradient_weights_sum_to_one():
    # Soft min/max weights are a probability vector: through windows, and/or and the
    # until recursion over predicates `x > c`, d robustness / d x sums to 1.
    rng = np.random.default_rng(4)
    rows = rng.standard_normal((60, 2))
    for text in ["F[0,9](x > 0)", "G(x > 1) & F[3,7](v > 0)", "x > 0 U[2,8] v > 1", "H[0,5](x > 0) | v > 2",
                 "x > 0 S v > 0"]:
        for boundary in ("clip", "pad"):
            for beta in (0.3, 4.0):
                m = stlrob.compile(text, signals=("x", "v"), boundary=boundary, semantics="smooth", temperature=beta)
                grad = m.vjp(rows, 1.0, "robustness")
                assert (grad >= 0).all() and grad.sum() == pytest.approx(1.0, rel=1e-12), (text, boundary)


# ----------------------------------------------------------------------------- batches, NaN, errors


@settings(max_examples=S.examples(60), deadline=None)
@given(st.data(), st.sampled_from(["clip", "pad"]), st.sampled_from(WHICH))
def test_batches_are_bit_identical(data, boundary, which):
    f = data.draw(S._with_signals(S.formulas(3)))
    names = f.signals()
    m = stlrob.compile(f, signals=names, boundary=boundary, semantics="smooth", temperature=2.0)
    count = data.draw(st.integers(1, 4))
    trajs = [S.as_rows(data.draw(S.continuous_traces(names, max_len=9)), names) for _ in range(count)]
    lengths = [len(t) for t in trajs]
    if which == "robustness":
        np.testing.assert_array_equal(m.robustness_batch(trajs, threads=2), [m.robustness(t) for t in trajs])
    else:
        single = [getattr(m, which)(t) for t in trajs]
        np.testing.assert_array_equal(getattr(m, f"{which}_batch")(np.concatenate(trajs), lengths=lengths, threads=3),
                                      np.concatenate(single))
    grads = [_grad_output(which, len(t), e) for e, t in enumerate(trajs)]
    single = [m.vjp(t, g, which) for t, g in zip(trajs, grads)]
    for got, want in zip(m.vjp_batch(trajs, grads, which, threads=2), single):
        np.testing.assert_array_equal(got, want)


def test_nan_propagate_masks_what_reads_a_nan():
    x = np.array([1.0, 2.0, np.nan, 0.5, 3.0, 1.0, 2.0])
    m = stlrob.compile("F[0,2](x > 0)", semantics="smooth", temperature=2.0, nan="propagate")
    out = m.signal({"x": x})
    np.testing.assert_array_equal(np.isnan(out), [True, True, True, False, False, False, False])
    for fill in (0.0, 9.0):
        np.testing.assert_array_equal(out[3:], m.signal({"x": np.where(np.isnan(x), fill, x)})[3:])
    with pytest.raises(ValueError, match="NaN in signal 'x' at index 2"):
        stlrob.compile("F[0,2](x > 0)", semantics="smooth", temperature=2.0).signal({"x": x})


def test_bad_options_are_clear_errors():
    f = "F[0,2](x > 0)"
    with pytest.raises(ValueError, match="semantics must be one of"):
        stlrob.compile(f, semantics="fuzzy")
    for bad in (0, -1.0, inf, -inf, math.nan):
        with pytest.raises(ValueError, match="temperature must be a finite number > 0"):
            stlrob.compile(f, semantics="smooth", temperature=bad)
    for bad in ("10", True, None):
        with pytest.raises(ValueError, match="temperature"):
            stlrob.compile(f, semantics="smooth", temperature=bad)
    with pytest.raises(ValueError, match="temperature applies to semantics='smooth' only"):
        stlrob.compile(f, temperature=10.0)
    with pytest.raises(ValueError, match="until='nonstrict' only"):
        stlrob.compile(f, semantics="smooth", temperature=1.0, until="strict")
    m = stlrob.compile(f, semantics="smooth", temperature=1.0)
    with pytest.raises(ValueError, match="classical semantics only"):
        m.online()
    with pytest.raises(ValueError, match="must be finite"):
        m.vjp(np.zeros((3, 1)), np.array([0.0, inf, 0.0]))
    assert "semantics='smooth', temperature=1.0" in repr(m)


def test_smooth_is_a_different_function():
    # Not the classical engine under another name: soft values lie strictly between.
    x = np.array([[0.0], [1.0], [0.5]])
    s = stlrob.compile("F[0,2](x > 0)", semantics="smooth", temperature=1.0).robustness(x)
    assert s == pytest.approx(math.log(1 + math.e + math.exp(0.5)), rel=1e-14)
