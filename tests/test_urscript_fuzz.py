"""Property tests for the URScript frontend: generated programs keep every number literal
exactly, and mutated real files either parse or fail with a ParseError, never a crash."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, find, given, settings, strategies as st

from spidp.lang import ir
from spidp.lang.diagnostics import ParseError
from spidp.frontends.urscript import _get_parser, _parse_with, parse
from spidp.lang.source import SourceText

pytestmark = pytest.mark.slow     # hundreds of generated and mutated programs

FIXTURES = sorted((Path(__file__).parent / "fixtures" / "urscript").glob("*.script"))
SETTINGS = settings(max_examples=300, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# A generated fragment is (text, numbers): numbers are (literal text, value) in source order.
Frag = tuple[str, list[tuple[str, object]]]

NAMES = st.sampled_from(["a", "b2", "speed", "q_1", "Waypoint_1_p", "tmp",
                         "step_count_7cb15694_f9cd_4faf_a3b4_bc1211f4e819"])
SPACE = st.sampled_from(["", " ", "  ", "\t"])
GAP = st.sampled_from(["", " ", "\n", "\r\n", "\t", " \r\n\t  ", "\n\n"])  # inside brackets
DIGITS = st.text("0123456789", min_size=1, max_size=6)


@st.composite
def numbers(draw) -> Frag:
    whole, frac = draw(DIGITS), draw(DIGITS)
    body = draw(st.sampled_from([whole, f"{whole}.{frac}", f".{frac}", f"{whole}."]))
    if draw(st.booleans()):
        body += draw(st.sampled_from("eE")) + draw(st.sampled_from(["", "-", "+"])) + draw(DIGITS)
    is_int = body.isdigit()
    value = int(body) if is_int else float(body)
    sign = draw(st.sampled_from(["", "", "-", "+", "- "]))
    if sign.startswith("-"):
        value = -value
    return sign + body, [(sign + body, value)]


STRINGS = st.one_of(
    st.text(st.sampled_from("ab #\\'é≔;(=,"), max_size=8).map(lambda s: '"' + s.replace('"', "") + '"'),
    st.text(st.sampled_from('ab #\\"中:'), max_size=8).map(lambda s: "'" + s + "'"),
)
LEAVES = st.one_of(numbers(), NAMES.map(lambda n: (n, [])), STRINGS.map(lambda s: (s, [])),
                   st.sampled_from(["True", "False", "None"]).map(lambda s: (s, [])))


def join(parts: list[Frag], seps: list[str]) -> Frag:
    text = "".join(sep + part[0] for sep, part in zip(seps, parts))
    return text, [n for part in parts for n in part[1]]


def compound(inner: st.SearchStrategy[Frag]) -> st.SearchStrategy[Frag]:
    binop = st.tuples(inner, st.sampled_from(["+", "-", "*", "/", "%", "==", "!=", "<", "<=",
                                              ">", ">=", " and ", " or ", " xor "]),
                      SPACE, SPACE, inner).map(
        lambda t: (t[0][0] + t[2] + t[1] + t[3] + t[4][0], t[0][1] + t[4][1]))
    negated = st.tuples(st.sampled_from(["-", "+", "not ", "not"]), st.one_of(
        NAMES.map(lambda n: (n, [])), inner.map(lambda e: ("(" + e[0] + ")", e[1])))).map(
        lambda t: (t[0] + t[1][0], t[1][1]))
    paren = inner.map(lambda e: ("(" + e[0] + ")", e[1]))
    items = st.lists(st.tuples(GAP, inner, GAP), max_size=4)
    listexpr = items.map(lambda xs: (
        "[" + ",".join(g1 + e[0] + g2 for g1, e, g2 in xs) + "]", [n for _, e, _ in xs for n in e[1]]))
    pose = st.lists(st.tuples(GAP, inner), min_size=6, max_size=6).map(lambda xs: (
        "p[" + ",".join(g + e[0] for g, e in xs) + "]", [n for _, e in xs for n in e[1]]))
    subscript = st.tuples(NAMES, st.lists(inner, min_size=1, max_size=2)).map(lambda t: (
        t[0] + "[" + ", ".join(e[0] for e in t[1]) + "]", [n for e in t[1] for n in e[1]]))
    return st.one_of(binop, negated, paren, listexpr, pose, calls(inner), subscript)


def calls(inner: st.SearchStrategy[Frag]) -> st.SearchStrategy[Frag]:
    arg = st.one_of(inner, st.tuples(NAMES, SPACE, SPACE, inner).map(
        lambda t: (t[0] + t[1] + "=" + t[2] + t[3][0], t[3][1])))
    return st.tuples(NAMES, SPACE, st.lists(st.tuples(GAP, arg), max_size=4)).map(lambda t: (
        t[0] + t[1] + "(" + ",".join(g + a[0] for g, a in t[2]) + ")",
        [n for _, a in t[2] for n in a[1]]))


EXPRS = st.recursive(LEAVES, compound, max_leaves=8)
NL = st.sampled_from(["\n", "\r\n", "  \n", "\t\r\n", " # note \"x\" é\n", "#c\r\n"])
IND = st.sampled_from(["", "  ", "\t", "    ", " \t"])


def statements(inner: st.SearchStrategy[Frag]) -> st.SearchStrategy[Frag]:
    assign = st.tuples(st.sampled_from(["", "global ", "local "]), NAMES, SPACE, SPACE, EXPRS).map(
        lambda t: (t[0] + t[1] + t[2] + "=" + t[3] + t[4][0], t[4][1]))
    label = st.tuples(st.integers(0, 999), st.text(st.sampled_from("ab :≔≟中-"), max_size=10),
                      st.sampled_from(["", ' "breakAfter"', ' "noBreak"'])).map(
        lambda t: (f'$ {t[0]} "{t[1]}"{t[2]}\n', []))
    keyword = st.sampled_from(["break", "continue", "halt", "pause", "enter_critical",
                               "exit_critical", "sync()"]).map(lambda k: (k, []))
    simple = st.one_of(assign, calls(EXPRS), label, keyword, EXPRS.map(lambda e: ("return " + e[0], e[1])))
    block = st.tuples(st.sampled_from(["if ", "if(", "while ", "while(", "elif"]), EXPRS,
                      st.lists(st.tuples(IND, inner, NL), max_size=3)).map(_block)
    funcdef = st.tuples(st.sampled_from(["def", "thread", "sec"]), NAMES,
                        st.lists(st.tuples(IND, inner, NL), max_size=3)).map(
        lambda t: (f"{t[0]} {t[1]}():\n" + "".join(i + s[0] + n for i, s, n in t[2]) + "end",
                   [x for _, s, _ in t[2] for x in s[1]]))
    return st.one_of(simple, block, funcdef)


def _block(t) -> Frag:
    head, cond, body = t
    if head == "elif":  # an if/elif/else chain
        text = "if " + cond[0] + ":\n" + "".join(i + s[0] + n for i, s, n in body) + \
            "elif a:\n  sync()\nelse:\n  halt\nend"
    else:
        close = ")" if head.endswith("(") else ""
        text = head + cond[0] + close + ":\n" + "".join(i + s[0] + n for i, s, n in body) + "end"
    return text, cond[1] + [x for _, s, _ in body for x in s[1]]


STMTS = st.recursive(statements(st.just(("sync()", []))), statements, max_leaves=6)
PROGRAMS = st.lists(st.tuples(IND, STMTS, NL), min_size=1, max_size=5).map(
    lambda xs: ("".join(i + s[0] + n for i, s, n in xs), [x for _, s, _ in xs for x in s[1]]))


@SETTINGS
@given(PROGRAMS, st.booleans())
def test_generated_programs_keep_every_number(program: Frag, strip_final_newline: bool):
    text, expected = program
    if strip_final_newline:
        text = text.rstrip("\r\n")
    prog = parse(text, "gen.script")
    found = sorted((n for n in prog.walk() if isinstance(n, ir.Number)), key=lambda n: n.span.start)
    assert [(n.text, n.value) for n in found] == expected
    assert all(text[n.span.start:n.span.end] == n.text for n in found)


def test_the_generator_covers_numbers_labels_and_blocks():
    """Guards the property above against passing on programs without the hard parts."""
    find(PROGRAMS, lambda p: len(p[1]) >= 4 and "$ " in p[0] and "end" in p[0] and "\r\n" in p[0],
         settings=settings(max_examples=2000, database=None, phases=[Phase.generate]))


TOKEN = re.compile(r"\w+|\s+|.", re.S)
MUTATIONS = st.lists(st.tuples(st.sampled_from(["delete", "duplicate", "swap", "insert",
                                                "drop_token", "dup_token", "swap_tokens"]),
                               st.floats(0, 1), st.floats(0, 1), st.integers(1, 8),
                               st.sampled_from(list("()[]\"',#$:=\n-+.{}%p@;") +
                                               ["end", "def f():", "p[", "if", "\r\n"])),
                     min_size=1, max_size=4)


def mutate(text: str, ops) -> str:
    for kind, f1, f2, size, snippet in ops:
        if not text:
            return snippet
        i, j = int(f1 * (len(text) - 1)), int(f2 * (len(text) - 1))
        if kind == "delete":
            text = text[:i] + text[i + size:]
        elif kind == "duplicate":
            text = text[:i] + text[i:i + size] + text[i:]
        elif kind == "swap":
            i, j = sorted((i, j))
            text = text[:i] + text[j] + text[i + 1:j] + text[i] + text[j + 1:] if i < j else text
        elif kind == "insert":
            text = text[:i] + snippet + text[i:]
        else:
            toks = TOKEN.findall(text)
            a, b = int(f1 * (len(toks) - 1)), int(f2 * (len(toks) - 1))
            if kind == "drop_token":
                del toks[a]
            elif kind == "dup_token":
                toks.insert(a, toks[a])
            else:
                toks[a], toks[b] = toks[b], toks[a]
            text = "".join(toks)
    return text


SOURCES = [SourceText.read(p).text for p in FIXTURES]


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(SOURCES), MUTATIONS)
def test_mutated_fixtures_parse_or_raise_parse_error(source: str, ops):
    text = mutate(source, ops)
    try:
        prog = parse(text, "mutated.script")
    except ParseError as err:
        assert err.span is not None and 0 <= err.span.start <= err.span.end <= len(text)
        assert str(err).startswith("mutated.script:")
    else:
        assert all(0 <= n.span.start <= n.span.end <= len(text) for n in prog.walk())


def _read(reader, text: str) -> tuple:
    try:
        prog = reader(text, "mutated.script")
    except ParseError as err:
        return ("error", str(err))
    return ("program", prog.body, prog.comments)


@settings(max_examples=500, deadline=None)
@given(st.one_of(st.tuples(st.sampled_from(SOURCES), MUTATIONS).map(lambda t: mutate(*t)),
                 PROGRAMS.map(lambda p: p[0])))
def test_parse_reads_as_the_contextual_lexer_alone(text: str):
    """``parse`` lexes with Lark's basic lexer first (faster to start); programs and errors
    must be what the contextual lexer alone gives."""
    contextual = lambda t, name: _parse_with(_get_parser("contextual"), t, name)  # noqa: E731
    assert _read(parse, text) == _read(contextual, text)
