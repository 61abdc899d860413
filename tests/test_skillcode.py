"""Tests of the skill-pseudocode frontend: IR shape, spans, lossless round trips, errors."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spidp.lang import ir
from spidp.lang.diagnostics import ParseError
from spidp.frontends.skillcode import EXTENSIONS, parse
from spidp.lang.source import SourceText, Span

FIXTURES = Path(__file__).parent / "fixtures" / "skillcode"
FIXTURE_FILES = sorted(FIXTURES.glob("*.spi"))
RESERVED = {"sub", "end", "pose", "joints", "true", "false", "True", "False"}


def numbers(program: ir.Program) -> list[ir.Number]:
    return [n for n in program.walk() if isinstance(n, ir.Number)]


def splice(text: str, edits: list[tuple[Span, str]]) -> str:
    """Replace non-overlapping spans, copying every other character (a test-local helper)."""
    out, pos = [], 0
    for span, new in sorted(edits, key=lambda e: e[0].start):
        out += [text[pos:span.start], new]
        pos = span.end
    return "".join(out) + text[pos:]


def parse_error(text: str, name: str = "bad.spi") -> ParseError:
    with pytest.raises(ParseError) as info:
        parse(text, name)
    return info.value


def test_extension_and_language() -> None:
    assert EXTENSIONS == (".spi",)
    assert parse("Foo()").language == "skillcode"
    assert parse("").body == []


# ------------------------------------------------------------------ expected IR
def test_paper_example() -> None:
    text = (FIXTURES / "paper_example.spi").read_text()
    program = parse(text, "paper_example.spi")
    assert [type(s) for s in program.body] == [ir.ExprStmt] * 3
    calls = [s.expr for s in program.body]
    assert [c.name for c in calls] == ["MoveArm", "SpiralSearch", "Insert"]
    assert [[a.value.id for a in c.args] for c in calls] == [
        ["approach_pose"], ["spiral_extents", "contact_force"], ["depth", "pushing_force"]]
    assert all(a.keyword is None for c in calls for a in c.args)
    assert text[calls[1].span.start:calls[1].span.end] == "SpiralSearch(spiral_extents, contact_force)"


def test_peg_in_hole_example() -> None:
    source = SourceText.read(FIXTURES / "peg_in_hole.spi")
    program = parse(source.text, source.name)
    text = source.text
    decls = {s.target.id: s for s in program.body if isinstance(s, ir.Assign)}
    assert list(decls) == ["approach_pose", "home", "spiral_extents", "contact_force", "depth",
                           "part_name", "use_gripper"]
    assert all(d.scope is None and isinstance(d.target, ir.Name) for d in decls.values())

    pose = decls["approach_pose"].value
    assert isinstance(pose, ir.Pose) and len(pose.items) == 6
    assert all(isinstance(n, ir.Number) for n in pose.items)
    assert [n.value for n in pose.items] == [0.40, -0.20, 0.10, 0.0, 3.1416, 0.0]
    assert pose.items[1].text == "-0.20" and text[pose.items[1].span.start] == "-"
    assert text[pose.span.start:pose.span.end] == "pose(0.40, -0.20, 0.10, 0.0, 3.1416, 0.0)"

    home = decls["home"].value
    assert isinstance(home, ir.ListExpr)
    assert [n.value for n in home.items] == [0, -1.57, 1.57, -1.57, -1.57, 0]
    assert [n.is_int for n in home.items] == [True, False, False, False, False, True]
    assert ir.literal_value(decls["spiral_extents"].value) == [0.006, 0.006]
    assert decls["contact_force"].value.value == 12.5
    assert decls["part_name"].value == ir.String(decls["part_name"].value.span, "peg_a", '"')
    assert decls["use_gripper"].value.value is True

    sub = next(s for s in program.body if isinstance(s, ir.FuncDef))
    assert (sub.kind, sub.name, sub.params) == ("sub", "insert_peg", [])
    search, insert = (s.expr for s in sub.body)
    assert search.name == "SpiralSearch"
    assert [(a.keyword, ir.literal_value(a.value) if a.keyword else a.value.id)
            for a in search.args] == [(None, "spiral_extents"), (None, "contact_force"),
                                      ("pitch", 0.001), ("speed", 0.01)]
    pushing = insert.args[1]
    assert pushing.keyword == "pushing_force" and pushing.value.is_int and pushing.value.value == 20
    assert text[pushing.keyword_span.start:pushing.keyword_span.end] == "pushing_force"
    assert text[sub.span.start:sub.span.end].startswith("sub insert_peg:")
    assert text[sub.span.start:sub.span.end].endswith("end")

    tail = [s.expr for s in program.body[-3:]]
    assert [c.name for c in tail] == ["MoveArm", "MoveArm", "insert_peg"]
    assert tail[1].args[1].keyword == "planned" and tail[1].args[1].value.value is True
    assert tail[2].args == []
    assert [c.text for c in program.comments] == [
        "# Peg-in-hole with a spiral search", "# x y z (m), rotation vector (rad)"]
    for number in numbers(program):
        assert text[number.span.start:number.span.end] == number.text


def test_pick_and_place_example() -> None:
    program = parse((FIXTURES / "pick_and_place.spi").read_text(), "pick_and_place.spi")
    skills = {c.name for c in program.calls()}
    assert {"Approach", "Grasp", "Transfer", "Place", "Depart", "MoveArm", "Release"} <= skills
    transfer = next(c for c in program.calls() if c.name == "Transfer")
    kwargs = {a.keyword: a.value for a in transfer.args if a.keyword}
    assert kwargs["planned"].value is True
    assert kwargs["demonstration"] == ir.Name(kwargs["demonstration"].span, "demonstration")
    assert kwargs["waypoints"].is_int
    demo = next(s.value for s in program.body
                if isinstance(s, ir.Assign) and s.target.id == "demonstration")
    assert [len(q.items) for q in demo.items] == [6, 6, 6]
    assert [s.name for s in program.body if isinstance(s, ir.FuncDef)] == ["pick", "place"]


# ------------------------------------------------------------------ lossless round trips
@pytest.mark.parametrize("path", FIXTURE_FILES, ids=lambda p: p.name)
def test_fixture_splices_back_to_the_same_bytes(path: Path) -> None:
    source = SourceText.read(path)
    program = parse(source.text, source.name)
    found = numbers(program)
    assert found or path.stem == "paper_example"  # the paper's example declares nothing
    for node in found:
        assert source.snippet(node.span) == node.text
    for comment in program.comments:
        assert source.snippet(comment.span) == comment.text
    same = splice(source.text, [(n.span, n.text) for n in found])
    assert SourceText(same).encode() == path.read_bytes()


@pytest.mark.parametrize("path", FIXTURE_FILES, ids=lambda p: p.name)
def test_fixture_replaced_numbers_parse_to_new_values(path: Path) -> None:
    source = SourceText.read(path)
    old = numbers(parse(source.text, source.name))
    new_values = [n.value + 3 if n.is_int else n.value * -1.5 + 0.125 for n in old]
    edited = splice(source.text, [(n.span, repr(v)) for n, v in zip(old, new_values)])
    reparsed = numbers(parse(edited, source.name))
    assert [n.value for n in reparsed] == new_values
    assert [n.is_int for n in reparsed] == [n.is_int for n in old]
    # Everything outside the numbers is untouched.
    strip = lambda text, nums: splice(text, [(n.span, "") for n in nums])  # noqa: E731
    assert strip(edited, reparsed) == strip(source.text, old)


def test_crlf_tabs_trailing_spaces_utf8_and_no_final_newline() -> None:
    raw = (FIXTURES / "crlf_tabs.spi").read_bytes()
    assert b"\r\n" in raw and b"\t" in raw and not raw.endswith(b"\n")
    source = SourceText.read(FIXTURES / "crlf_tabs.spi")
    program = parse(source.text, source.name)
    assert [type(s).__name__ for s in program.body] == ["Assign", "Assign", "Assign", "FuncDef",
                                                        "ExprStmt"]
    assert program.comments[0].text.endswith("über-UTF-8 — and no final newline")
    assert all("\r" not in c.text for c in program.comments)
    z = program.body[0].value
    assert (z.text, z.value, source.line_col(z.span.start)) == ("-.015", -0.015, (2, 12))
    assert program.body[1].value.text == "+8" and program.body[1].value.value == 8
    assert program.body[2].value.value == 100.0 and not program.body[2].value.is_int
    touch = program.body[3]
    assert [c.name for c in (s.expr for s in touch.body)] == ["MoveArm", "Press"]
    assert isinstance(touch.body[0].expr.args[0].value, ir.Pose)


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
@pytest.mark.parametrize("final", ["", "\n", "   ", "\t# last\n", "# last"])
def test_layout_variants_round_trip(newline: str, final: str) -> None:
    lines = ["  # head ü", "a = 1  ", "\tb = [ 2,", "  -3 ]\t", "sub s:", "\tFoo(a, b, c=4)", "end", "s()"]
    text = newline.join(lines) + (newline + final if final else "")
    program = parse(text)
    assert [n.text for n in numbers(program)] == ["1", "2", "-3", "4"]
    assert splice(text, [(n.span, n.text) for n in numbers(program)]) == text


def test_byte_order_mark_keeps_spans() -> None:
    text = "\ufeffdepth = 0.02\n"
    (decl,) = parse(text).body
    assert text[decl.value.span.start:decl.value.span.end] == "0.02"


@pytest.mark.parametrize("literal, value, is_int", [
    ("0", 0, True), ("42", 42, True), ("-7", -7, True), ("+3", 3, True),
    ("1.5", 1.5, False), ("-0.25", -0.25, False), (".5", 0.5, False), ("-.4817", -0.4817, False),
    ("2.", 2.0, False), ("1e-3", 0.001, False), ("-2.5E+4", -25000.0, False), ("6e2", 600.0, False),
])
def test_number_forms(literal: str, value: float, is_int: bool) -> None:
    (decl,) = parse(f"x = {literal}").body
    number = decl.value
    assert (number.value, number.text, number.is_int) == (value, literal, is_int)
    assert type(number.value) is (int if is_int else float)
    assert number.span == Span(4, 4 + len(literal))


def test_strings_booleans_and_escapes() -> None:
    program = parse("s = [\"a \\\"b\\\" \\\\ \\n\", 'it\\'s', \"中\"]\nt = [true, false, True, False]")
    strings, bools = (s.value for s in program.body)
    assert [(s.value, s.quote) for s in strings.items] == [('a "b" \\ \n', '"'), ("it's", "'"), ("中", '"')]
    assert [b.value for b in bools.items] == [True, False, True, False]


def test_undeclared_names_are_left_to_the_skill_layer() -> None:
    program = parse("MoveArm(somewhere, tool=gripper_tcp)")
    assert [a.value.id for a in program.body[0].expr.args] == ["somewhere", "gripper_tcp"]


def test_newlines_inside_brackets_do_not_end_a_statement() -> None:
    program = parse("Foo(\n  1,\n\n  k=[2,\n 3],  # note\n)\nBar()")
    assert [s.expr.name for s in program.body] == ["Foo", "Bar"]
    assert [c.text for c in program.comments] == ["# note"]


# ------------------------------------------------------------------ property tests
LETTERS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ_"
IDENT = st.builds(lambda head, tail: head + tail, st.sampled_from(LETTERS),
                  st.text(LETTERS + "0123456789", max_size=7)).filter(lambda s: s not in RESERVED)
DIGITS = st.integers(0, 9999).map(str)
SPACE = st.sampled_from(["", " ", "  ", "\t", " \t "])
NEWLINE = st.sampled_from(["\n", "\r\n"])
COMMENT = st.text(st.characters(blacklist_characters="\r\n", blacklist_categories=("Cs",)), max_size=12)
NUMBER = st.builds(
    lambda sign, whole, frac, exp: sign + whole + frac + exp,
    st.sampled_from(["", "-", "+"]), DIGITS,
    st.sampled_from(["", ".", ".5", ".0625", ".25"]), st.sampled_from(["", "e3", "E-2", "e+1"]),
) | st.builds(lambda sign, frac: f"{sign}.{frac}", st.sampled_from(["", "-"]),
              st.sampled_from(["0", "5", "25", "125", "0625"]))
STRING_BODY = st.text(st.characters(blacklist_characters="\"'\\\r\n", blacklist_categories=("Cs",)),
                      max_size=8)


def joined(parts: list[str], sep: st.SearchStrategy[str], draw) -> str:
    return "".join(p + (draw(sep) if i < len(parts) - 1 else "") for i, p in enumerate(parts))


@st.composite
def literal(draw, depth: int = 0) -> tuple[str, list[str], list[str]]:
    """A literal's text, the number texts in it and the string values in it, in order."""
    kind = draw(st.sampled_from(["number", "string", "bool", "pose", "joints"]
                                + (["vector"] if depth < 2 else [])))
    comma = st.sampled_from([",", ", ", " ,\t", ",\n  ", ",  # c\n"])
    if kind == "number":
        text = draw(NUMBER)
        return text, [text], []
    if kind == "string":
        body = draw(STRING_BODY)
        quote = draw(st.sampled_from(['"', "'"]))
        return quote + body + quote, [], [body]
    if kind == "bool":
        return draw(st.sampled_from(["true", "false", "True", "False"])), [], []
    if kind in ("pose", "joints"):
        nums = draw(st.lists(NUMBER, min_size=6, max_size=6 if kind == "pose" else 7))
        return f"{kind}({joined(nums, comma, draw)})", nums, []
    items = draw(st.lists(literal(depth + 1), max_size=4))
    text = "[" + joined([i[0] for i in items], comma, draw) + "]"
    return text, [n for i in items for n in i[1]], [s for i in items for s in i[2]]


@st.composite
def call(draw, subs: list[str]) -> tuple[str, list[str], list[str]]:
    if subs and draw(st.booleans()):
        return draw(st.sampled_from(subs)) + "()", [], []
    name = draw(IDENT.filter(lambda n: n not in subs))
    values = draw(st.lists(st.one_of(IDENT.map(lambda n: (n, [], [])), literal()), max_size=3))
    keywords = draw(st.lists(IDENT, max_size=3, unique=True))
    kw_values = draw(st.lists(literal(), min_size=len(keywords), max_size=len(keywords)))
    parts = [v[0] for v in values] + [f"{k}{draw(SPACE)}={draw(SPACE)}{v[0]}"
                                      for k, v in zip(keywords, kw_values)]
    everything = values + kw_values
    sep = st.sampled_from([",", ", ", ",\n    "])
    return (f"{name}({draw(SPACE)}{joined(parts, sep, draw)})",
            [n for v in everything for n in v[1]], [s for v in everything for s in v[2]])


@st.composite
def program_text(draw) -> tuple[str, list[str], list[str], int]:
    """A random program, its number texts, string values and top-level statement count."""
    nl = draw(NEWLINE)
    lines, nums, strs, count, subs = [], [], [], 0, []
    for index in range(draw(st.integers(0, 10))):
        kind = draw(st.sampled_from(["decl", "call", "sub", "blank"]))
        indent, trail = draw(SPACE), draw(SPACE)
        comment = f"#{draw(COMMENT)}" if draw(st.booleans()) else ""
        if kind == "blank":
            lines.append(indent + comment)
            continue
        count += 1
        if kind == "decl":
            text, n, s = draw(literal())
            lines.append(f"{indent}p{index}{draw(SPACE)}={draw(SPACE)}{text}{trail}{comment}")
        elif kind == "call":
            text, n, s = draw(call(subs))
            lines.append(f"{indent}{text}{trail}{comment}")
        else:
            body = draw(st.lists(call([]), max_size=3))
            n, s = [x for b in body for x in b[1]], [x for b in body for x in b[2]]
            lines.append(f"{indent}sub s{index}:{trail}{comment}")
            lines += [f"{draw(SPACE)}{b[0]}{draw(SPACE)}" for b in body]
            lines.append(f"{draw(SPACE)}end{trail}")
            subs.append(f"s{index}")
        nums += n
        strs += s
    final = draw(st.sampled_from(["", nl]))
    return nl.join(lines) + final, nums, strs, count


@pytest.mark.slow
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(program_text())
def test_generated_programs_parse_and_keep_every_literal(case) -> None:
    text, nums, strs, count = case
    program = parse(text)
    assert len(program.body) == count
    found = numbers(program)
    assert [n.text for n in found] == nums
    assert all(text[n.span.start:n.span.end] == n.text for n in found)
    assert [n.value for n in program.walk() if isinstance(n, ir.String)] == strs
    assert splice(text, [(n.span, n.text) for n in found]) == text


MUTATION = st.tuples(st.sampled_from(["delete", "duplicate", "swap", "insert"]),
                     st.floats(0, 1, exclude_max=True), st.integers(1, 4),
                     st.sampled_from(list("()[],=:#\"'-.\n\r\t x1e\x00\udcff\ufeff") + ["end", "sub", "pose("]))


def mutate(text: str, mutations: list[tuple[str, float, int, str]]) -> str:
    for op, where, length, piece in mutations:
        i = int(where * len(text)) if text else 0
        if op == "delete":
            text = text[:i] + text[i + length:]
        elif op == "duplicate":
            text = text[:i + length] + text[i:]
        elif op == "swap" and i + 1 < len(text):
            text = text[:i] + text[i + 1] + text[i] + text[i + 2:]
        else:
            text = text[:i] + piece + text[i:]
    return text


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(FIXTURE_FILES), st.lists(MUTATION, min_size=1, max_size=4))
def test_mutated_fixtures_parse_or_raise_parse_error(path: Path, mutations) -> None:
    text = mutate(SourceText.read(path).text, mutations)
    try:
        program = parse(text, path.name)
    except ParseError as error:
        assert re.match(rf"{re.escape(path.name)}:\d+:\d+: error: ", error.render())
        return
    for number in numbers(program):
        assert text[number.span.start:number.span.end] == number.text


# ------------------------------------------------------------------ error messages
def test_error_header_caret_and_expected_note() -> None:
    error = parse_error("depth = 0.02\nInsert(depth,, 20)\n")
    header, line, caret, note = error.render().splitlines()
    assert header == "bad.spi:2:14: error: unexpected ','"
    assert line == "Insert(depth,, 20)"
    assert caret == " " * 13 + "^"
    assert note.startswith("bad.spi:2:14: note: expected one of: a name, a number, a string")
    assert "'pose'" in note and "')'" in note


def test_unexpected_character_and_end_of_file() -> None:
    error = parse_error("x = @")
    assert error.render().splitlines()[0] == "bad.spi:1:5: error: unexpected character '@'"
    assert "a number" in error.notes[0]
    error = parse_error("MoveArm(home,\n")               # the bracket left open, not the end of the file
    assert error.message == "'(' is not closed: a ')' is missing"
    assert error.span == Span(7, 8)
    assert [(n.message, n.span) for n in error.notes] == [("')' expected before the end of the file", Span(13, 13))]
    error = parse_error("x = 1\nInsert(depth)\n)\n")
    assert (error.message, error.span) == ("unmatched ')': no bracket is open here", Span(20, 21))


@pytest.mark.parametrize("text, message, column", [
    ("x = - 1", "'-' must be written directly before a number", 5),
    ('x = "open', "unterminated string (a string ends on the line it starts)", 5),
    ("x = 1\ry = 2", "carriage return without a line feed (lines end with \\n or \\r\\n)", 6),
    ("x = y", "unexpected name 'y'", 5),
    ("end = 3", "unexpected 'end'", 1),
    ("x = pose(1, 2, 3)", "a pose has 6 numbers (x, y, z, rx, ry, rz), this one has 3", 5),
    ("Foo(a=1, 2)", "positional argument after a keyword argument", 10),
    ('x = "\\q"', "unknown escape '\\q' in a string", 6),
    ("sub s:\n  x = 1\nend", "parameters are declared at the top level, not inside a sub-program", 3),
    ("sub s:\nend\ns(1, k=2)", "sub-program 's' takes no arguments", 3),
    ("sub a:\n  b()\nend\nsub b:\n  a()\nend", "sub-program 'a' calls itself (a -> b -> a)", 3),
    ("x = " + "[" * 40, "brackets nested deeper than 32 levels", 37),
    ("sub s:\nFoo()", "unexpected end of file", 6),
])
def test_specific_error_messages(text: str, message: str, column: int) -> None:
    error = parse_error(text)
    assert error.message == message
    line, col = error.source.line_col(error.span.start)
    assert col == column
    assert error.render().startswith(f"bad.spi:{line}:{col}: error: {message}")


def test_duplicate_parameter_points_at_second_with_note_at_first() -> None:
    error = parse_error("depth = 0.02\nforce = 3\ndepth = 0.03\n")
    assert error.message == "parameter 'depth' is already declared"
    assert error.source.line_col(error.span.start) == (3, 1)
    assert [n.location() + ": " + n.message for n in error.notes] == ["bad.spi:1:1: 'depth' was first declared here"]
    assert error.render().splitlines()[3:] == ["bad.spi:1:1: note: 'depth' was first declared here",
                                               "depth = 0.02", "^~~~~"]


def test_duplicate_sub_program_and_name_clash() -> None:
    error = parse_error("sub grip:\nend\n\nsub  grip:\n  Close()\nend")
    assert error.message == "sub-program 'grip' is already declared"
    assert error.source.line_col(error.span.start) == (4, 6)
    assert [n.location() for n in error.notes] == ["bad.spi:1:5"]
    error = parse_error("grip = 1\nsub grip:\nend")
    assert error.message == "sub-program 'grip' is already declared"
    assert [n.location() for n in error.notes] == ["bad.spi:1:1"]


def test_repeated_keyword_argument() -> None:
    error = parse_error("Insert(depth=1, depth=2)")
    assert error.message == "keyword argument 'depth' given twice"
    assert error.span == Span(16, 21)
    assert [(n.location(), n.message) for n in error.notes] == [("bad.spi:1:8", "'depth' was first given here")]


def test_sub_program_may_be_called_before_its_definition() -> None:
    program = parse("grip()\nsub grip:\n  Close(force=5)\nend")
    assert program.body[0].expr.name == "grip" and program.body[1].name == "grip"


def test_documented_example_is_the_peg_in_hole_fixture() -> None:
    doc = (Path(__file__).parents[1] / "docs" / "skill-language.md").read_text()
    example = doc.split("## A complete example", 1)[1].split("```\n", 2)[1]
    assert example == (FIXTURES / "peg_in_hole.spi").read_text()
    assert parse(example).body
