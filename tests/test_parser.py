"""The STL parser: round trips, precedence, keywords, error messages, the spec corpus."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import pytest
import stlrob
import strategies as S
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.lark import LarkStrategy, from_lark
from lark import Lark
from lark.grammar import NonTerminal, Terminal
from stlrob import ast as A

ROOT = Path(__file__).resolve().parents[1]
SPECS = Path(__file__).resolve().parent / "specs"
GOOD = sorted((SPECS / "good").glob("*.stl"))
BAD = sorted((SPECS / "bad").glob("*.stl"))

parse = stlrob.parse
STLSyntaxError = getattr(stlrob, "STLSyntaxError", None) or stlrob.parser.STLSyntaxError


def P(text):  # noqa: N802 - a short name for the many expected trees below
    return parse(text)


def cmp(name, op="<", c=1.0):
    return A.Compare(op, A.Var(name), A.Num(c))


a, b, c, d = (cmp(n, ">", 0.0) for n in "abcd")


# ----------------------------------------------------------------------------- round trips


def _spaced(words):
    """Words with surrounding whitespace, so that concatenated tokens stay apart."""
    spaces = st.sampled_from([" ", "  ", "\n", "\t"])
    return st.tuples(st.sampled_from(["", " ", "\n"]), st.sampled_from(words), spaces).map(
        "".join
    )


def _space_before(strategy):
    return st.tuples(st.sampled_from([" ", "\n ", "\t"]), strategy, st.sampled_from([" ", "  "])).map("".join)


_EXPLICIT = {
    # Word-like terminals get whitespace around them ("G" + "x" would lex as the name Gx).
    "TRUE": _spaced(["true"]),
    "FALSE": _spaced(["false"]),
    "NOT": st.one_of(st.just("!"), _spaced(["not"])),
    "AND": st.one_of(st.just("&"), _spaced(["and"])),
    "OR": st.one_of(st.just("|"), _spaced(["or"])),
    "IMPLIES": st.one_of(st.just("->"), _spaced(["implies"])),
    "IFF": st.one_of(st.just("<->"), _spaced(["iff"])),
    "ALWAYS": _spaced(["G", "always"]),
    "EVENTUALLY": _spaced(["F", "eventually"]),
    "UNTIL": _spaced(["U", "until"]),
    "HISTORICALLY": _spaced(["H", "historically"]),
    "ONCE": _spaced(["O", "once"]),
    "SINCE": _spaced(["S", "since"]),
    "ABS": _spaced(["abs"]),
    "INF": _spaced(["inf"]),
    "NAME": _space_before(S.signal_names()),
    # Mostly integers (interval bounds must be integers), some decimal spellings; never
    # large enough to overflow a double.
    "NUMBER": _space_before(
        st.one_of(
            st.integers(0, 12).map(str),
            st.integers(0, 12).map(str),
            st.sampled_from(["007", "1.5", ".5", "3.", "1e3", "2E-2", "0.0", "12.25", "1e+2"]),
        )
    ),
    "COMMENT": st.sampled_from(["# a comment\n", "#\n", "# (unbalanced ( [in a comment\n"]),
    "WS": st.sampled_from([" ", "  ", "\n", "\t", " \n  "]),
}

_VALID_INTERVAL = st.integers(0, 20).flatmap(
    lambda lo: st.tuples(
        st.just(lo),
        st.one_of(st.integers(lo, lo + 20).map(str), st.just("inf")),
        st.sampled_from([",", ":", " , ", ",\n"]),
    )
).map(lambda t: f"[{t[0]}{t[2]}{t[1]}] ")

# Problems the parser reports after parsing (validation of the tree, not the grammar).
_VALIDATION = ("empty interval", "is not an integer", "lower bound of an interval cannot be inf", "too large",
               "overflows")


def _lark_grammar():
    return Lark(stlrob.parser.grammar_text(), parser="lalr", lexer="basic")


class _BoundedLark(LarkStrategy):
    """`from_lark`'s strategy with a depth limit.

    Plain `from_lark` picks among a rule's alternatives uniformly; for this grammar that
    is a supercritical branching process (a parenthesized formula holds ~80 primaries on
    average), so most draws overrun and generation takes seconds per example.  Past
    `max_depth` nested rule applications, or once `max_tokens` tokens are out, only the
    alternatives of least height are drawn, which ends every derivation quickly.  Everything else (terminals, ignored
    whitespace and comments between symbols, explicit strategies) is from_lark's.
    """

    def __init__(self, grammar, explicit, max_depth=40, max_tokens=40):
        super().__init__(grammar, None, explicit, st.characters(codec="utf-8"))
        _terminals, rules, _ignored = grammar.grammar.compile(grammar.options.start, ())
        expansions = {}
        for rule in rules:
            expansions.setdefault(rule.origin.name, []).append(tuple(rule.expansion))
        height = {name: float("inf") for name in expansions}

        def h(expansion):
            return 1 + max((height[s.name] for s in expansion if isinstance(s, NonTerminal)), default=0)

        changed = True
        while changed:
            changed = False
            for name, exps in expansions.items():
                best = min(h(e) for e in exps)
                if best < height[name]:
                    height[name], changed = best, True
        self._shallow = {
            name: st.sampled_from([e for e in exps if h(e) == height[name]]) for name, exps in expansions.items()
        }
        self._max_depth, self._max_tokens = max_depth, max_tokens
        self._depth = 0

    def draw_symbol(self, data, symbol, draw_state):
        if isinstance(symbol, Terminal):
            return super().draw_symbol(data, symbol, draw_state)
        if symbol.name == "interval" and data.draw(st.integers(0, 19)) > 0:
            # Mostly a valid interval: with every bound drawn freely nearly all texts
            # hold some [b,a], [1.5,2] or [inf,..] and fail validation (assumed away).
            draw_state.append(data.draw(_VALID_INTERVAL))
            return None
        self._depth += 1
        try:
            deep = self._depth > self._max_depth or len(draw_state) > self._max_tokens
            choices = self._shallow if deep else self.nonterminal_strategies
            data.start_span(self.rule_label(symbol.name))
            try:
                for e in data.draw(choices[symbol.name]):
                    self.draw_symbol(data, e, draw_state)
                    self.gen_ignore(data, draw_state)
            finally:
                data.stop_span()
        finally:
            self._depth -= 1


@functools.lru_cache(maxsize=None)
def grammar_texts(max_depth=40, max_tokens=40):
    return _BoundedLark(_lark_grammar(), _EXPLICIT, max_depth, max_tokens)


def test_bounded_strategy_is_from_lark():
    # The depth-limited strategy is a drop-in for from_lark on this grammar.
    assert isinstance(from_lark(_lark_grammar(), explicit=_EXPLICIT).wrapped_strategy, LarkStrategy)


@settings(max_examples=S.examples(300))
@given(text=grammar_texts())
def test_round_trip_grammar_fuzz(text):
    try:
        f = parse(text)
    except STLSyntaxError as err:
        # Text from the grammar itself only fails the extra validation (a > b, 1.5, ...).
        assert any(v in err.problem for v in _VALIDATION), f"{text!r}: {err}"
        assume(False)
    printed = str(f)
    assert parse(printed) == f, (text, printed)
    assert str(parse(printed)) == printed


@settings(max_examples=S.examples(300))
@given(S.any_formulas())
def test_round_trip_ast_wide(f):
    text = str(f)
    assert parse(text) == f, text
    assert str(parse(text)) == text


@settings(max_examples=S.examples(200))
@given(S.formulas(5))
def test_round_trip_ast_semantics_strategy(f):
    assert parse(str(f)) == f, str(f)


_JUNK = list("()[],:<>=!&|-+*/^~$@#.\n \t\f") + ["G", "inf", "->", "<->", "1.5", "x", "until", "  ", "\r\n"]


def _caret_line(src, column):
    """The caret under `column` (1-based), keeping the tabs of the source line."""
    return "  " + "".join("\t" if ch == "\t" else " " for ch in src[: column - 1]).ljust(column - 1) + "^"


@settings(max_examples=S.examples(300))
@given(S.any_formulas(3), st.data())
def test_mutated_text_errors_are_positioned(f, data):
    """Broken text raises STLSyntaxError whose line/column/caret point into the text."""
    text = str(f)
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(text)))
        if data.draw(st.booleans()) and i < len(text):
            text = text[:i] + text[i + 1 :]
        else:
            text = text[:i] + data.draw(st.sampled_from(_JUNK)) + text[i:]
    try:
        parse(text)
    except STLSyntaxError as err:
        lines = text.split("\n")
        assert 1 <= err.line <= len(lines), (text, err.line)
        assert 1 <= err.column <= len(lines[err.line - 1]) + 1, (text, err.line, err.column)
        shown = str(err).split("\n")
        assert shown[0].startswith(f"line {err.line}, column {err.column}: ")
        src = lines[err.line - 1].rstrip("\r")
        assert str(err).split("\n")[1:3] == ["  " + src, _caret_line(src, err.column)]


# ----------------------------------------------------------------------------- precedence


def test_phi_run_shape():
    f = P("G(x<1 & (!(v<2) -> F[1,5] v<2))")
    v2 = cmp("v", "<", 2.0)
    assert f == A.Always(A.And(cmp("x"), A.Implies(A.Not(v2), A.Eventually(v2, A.Interval(1, 5)))))
    assert f.interval == A.UNBOUNDED
    assert f.signals() == ("x", "v")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("F[1,5] v<2", A.Eventually(cmp("v", "<", 2.0), A.Interval(1, 5))),
        ("a>0 -> b>0 -> c>0", A.Implies(a, A.Implies(b, c))),
        ("a>0 & b>0 | c>0", A.Or(A.And(a, b), c)),
        ("a>0 | b>0 & c>0", A.Or(a, A.And(b, c))),
        ("a>0 U b>0 U c>0", A.Until(a, A.Until(b, c))),
        ("a>0 S b>0 S c>0", A.Since(a, A.Since(b, c))),
        ("a>0 U[1,2] b>0 S c>0", A.Until(a, A.Since(b, c), A.Interval(1, 2))),
        ("!a>0 & b>0", A.And(A.Not(a), b)),
        ("!(a>0 & b>0)", A.Not(A.And(a, b))),
        ("a>0 <-> b>0 <-> c>0", A.Iff(A.Iff(a, b), c)),
        ("a>0 <-> b>0 -> c>0", A.Iff(a, A.Implies(b, c))),
        ("a>0 -> b>0 | c>0", A.Implies(a, A.Or(b, c))),
        ("a>0 & b>0 U c>0", A.And(a, A.Until(b, c))),
        ("a>0 U b>0 & c>0", A.And(A.Until(a, b), c)),
        ("G a>0 U b>0", A.Until(A.Always(a), b)),
        ("!a>0 U b>0", A.Until(A.Not(a), b)),
        ("G F a>0", A.Always(A.Eventually(a))),
        ("G[0,inf] a>0", A.Always(a)),
        ("G[2,inf] a>0", A.Always(a, A.Interval(2, None))),
        ("F[0:5] a>0", A.Eventually(a, A.Interval(0, 5))),
        ("F [ 1 , 5 ] a>0", A.Eventually(a, A.Interval(1, 5))),
        ("H[1,3] O a>0", A.Historically(A.Once(a), A.Interval(1, 3))),
        ("((a>0))", a),
        ("true & !false", A.And(A.Const(True), A.Not(A.Const(False)))),
    ],
)
def test_precedence(text, expected):
    assert P(text) == expected


def test_word_spellings():
    assert P("always (a>0 implies eventually[1,5] b>0)") == P("G(a>0 -> F[1,5] b>0)")
    assert P("not a>0 and b>0 or c>0") == P("!a>0 & b>0 | c>0")
    assert P("a>0 until b>0") == P("a>0 U b>0")
    assert P("a>0 since[1,2] b>0") == P("a>0 S[1,2] b>0")
    assert P("historically a>0 iff once b>0") == P("H a>0 <-> O b>0")


def test_arithmetic():
    x, y, z = A.Var("x"), A.Var("y"), A.Var("z")
    assert P("x + y * z < 1").left == A.BinOp("+", x, A.BinOp("*", y, z))
    assert P("x - y - z < 1").left == A.BinOp("-", A.BinOp("-", x, y), z)
    assert P("x / y / z < 1").left == A.BinOp("/", A.BinOp("/", x, y), z)
    assert P("x - (y - z) < 1").left == A.BinOp("-", x, A.BinOp("-", y, z))
    assert P("-x * y < 1").left == A.BinOp("*", A.Neg(x), y)
    assert P("2*x - y < 1") == A.Compare("<", A.BinOp("-", A.BinOp("*", A.Num(2.0), x), y), A.Num(1.0))
    assert P("abs(x) > 0.5") == A.Compare(">", A.Abs(x), A.Num(0.5))
    assert P("x < -1").right == A.Num(-1.0)  # a negated literal is a number
    assert P("x < - -1").right == A.Num(1.0)
    assert P("- -x < 1").left == A.Neg(A.Neg(x))
    assert P("+x < 1").left == x
    assert P("x <= 1e3").right == A.Num(1000.0)
    assert P("x >= .5").right == A.Num(0.5)
    assert P("(x) < 1") == A.Compare("<", x, A.Num(1.0))
    assert P("G(x) < 1") == A.Always(A.Compare("<", x, A.Num(1.0)))


def test_keywords_versus_names():
    assert P("Gx < 1") == cmp("Gx")
    assert P("G x<1") == A.Always(cmp("x"))
    assert P("G(x<1)") == A.Always(cmp("x"))
    assert P("Fx > 0 & F_1 > 0") == A.And(cmp("Fx", ">", 0.0), cmp("F_1", ">", 0.0))
    assert P("always_on > 0") == cmp("always_on", ">", 0.0)
    assert P("trueish > 0 | notx > 0") == A.Or(cmp("trueish", ">", 0.0), cmp("notx", ">", 0.0))
    assert P("inf2 < abs_ ") == A.Compare("<", A.Var("inf2"), A.Var("abs_"))
    assert P("U1 > 0 U S1 < 1") == A.Until(cmp("U1", ">", 0.0), cmp("S1"))
    assert P("G F x<1") == A.Always(A.Eventually(cmp("x")))
    with pytest.raises(STLSyntaxError):
        P("GF x < 1")  # GF is a name, and a name alone is not a formula


def test_str_keeps_letters_apart():
    f = A.Always(A.Eventually(cmp("x")))
    assert str(f) == "G F(x < 1)"
    assert parse(str(f)) == f


@pytest.mark.parametrize("name", sorted(S.RESERVED))
def test_reserved_words_are_not_signal_names(name):
    for text in (f"{name} < 1", f"x < {name}", f"x < 1 & {name} > 2", f"x + {name} * 2 > 1"):
        with pytest.raises(STLSyntaxError):
            parse(text)


def test_reserved_word_hint():
    for text in ("G < 1", "always > 1", "x < until", "true > 1"):
        with pytest.raises(STLSyntaxError) as info:
            parse(text)
        assert "reserved word" in str(info.value), (text, str(info.value))


def test_error_attributes():
    with pytest.raises(STLSyntaxError) as info:
        parse("x < 1 &\n  (y >\n 2 z)")
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.line, err.column) == (3, 4)
    lines = str(err).splitlines()
    assert lines[0].startswith("line 3, column 4:")
    assert lines[1] == "   2 z)"
    assert lines[2] == "     ^"
    assert "missing operator" in err.hint


def test_parse_rejects_non_text():
    with pytest.raises(TypeError):
        parse(42)
    with pytest.raises(ValueError):
        parse("x < 1 & " * 20000 + "x < 1")  # over the length limit
    f = P("x < 1")
    assert parse(f) is f


def test_deep_nesting_is_an_error_not_a_crash():
    text = "(" * 3000 + "x < 1" + ")" * 3000
    try:
        f = parse(text)
    except ValueError:
        return
    assert f == cmp("x")


# ----------------------------------------------------------------------------- corpus


def test_corpus_is_there():
    assert len(GOOD) >= 15
    assert len(BAD) >= 20


@pytest.mark.parametrize("path", GOOD, ids=lambda p: p.name)
def test_good_spec(path):
    text = path.read_text()
    f = parse(text)
    assert isinstance(f, A.Formula)
    assert parse(str(f)) == f
    assert str(parse(str(f))) == str(f)


def _header(text, key):
    m = re.search(rf"^# {key}: (.*)$", text, re.M)
    return m.group(1).strip() if m else None


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.name)
def test_bad_spec(path):
    text = path.read_text()
    assert text.startswith("# error: "), f"{path.name} must start with '# error: <substring>'"
    expected = _header(text, "error")
    with pytest.raises(STLSyntaxError) as info:
        parse(text)
    err = info.value
    message = str(err)
    assert isinstance(err, ValueError)
    assert expected in message, f"{path.name}: {expected!r} not in\n{message}"
    # The message shows the offending line and a caret under the column.
    lines = message.split("\n")
    src = text.split("\n")[err.line - 1]
    assert lines[0].startswith(f"line {err.line}, column {err.column}:"), message
    assert lines[1] == "  " + src, message
    assert lines[2] == _caret_line(src, err.column), message
    at = _header(text, "at")
    if at is not None:
        line, column = (int(v) for v in at.split(":"))
        assert (err.line, err.column) == (line, column), f"{path.name}: {message}"
