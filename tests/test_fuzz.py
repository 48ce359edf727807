"""Parser fuzzing (issue 16): 10,000 corpus mutations plus grammar-drawn text, each keeping
the rule of tests/fuzz.py (a formula that round-trips, or STLSyntaxError with a position,
in under a second).  benchmarks/fuzz_parser.py runs the same with 100k and more."""

from __future__ import annotations

import resource

import fuzz
import strategies as S
from hypothesis import given, settings
from hypothesis import strategies as st
from test_parser import _JUNK, grammar_texts

MUTANTS = S.examples(10_000)


def test_mutation_fuzz_keeps_the_rule():
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    findings = []
    for text in fuzz.mutants(seed=16, count=MUTANTS):
        problem = fuzz.check(text)
        if problem is not None:
            findings.append((problem, text[:300]))
    assert not findings, findings[:5]
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak) / 1024
    assert grown_mb < 200, grown_mb  # bounded memory


@settings(max_examples=S.examples(300))
@given(text=grammar_texts(), edits=st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from(_JUNK + ["\u0663"])),
                                            max_size=3))
def test_grammar_fuzz_keeps_the_rule(text, edits):
    # Text drawn from the grammar itself (hypothesis.extra.lark), as is and with a few
    # insertions or deletions.
    assert fuzz.check(text) is None, text
    for pos, junk in edits:
        i = pos % (len(text) + 1)
        text = text[:i] + junk + text[i:] if pos % 2 else text[:i] + text[i + 1:]
        assert fuzz.check(text) is None, text
