"""URScript frontend: fixtures round-trip through their spans, structures, precedence, errors."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from spidp.lang import ir
from spidp.lang.diagnostics import ParseError
from spidp.frontends import urscript
from spidp.frontends.urscript import EXTENSIONS, parse
from spidp.lang.source import SourceText, Span

FIXTURES = sorted((Path(__file__).parent / "fixtures" / "urscript").glob("*.script"))


def load(name: str) -> ir.Program:
    src = SourceText.read(Path(__file__).parent / "fixtures" / "urscript" / name)
    return parse(src.text, src.name)


def numbers(prog: ir.Program) -> list[ir.Number]:
    return sorted((n for n in prog.walk() if isinstance(n, ir.Number)), key=lambda n: n.span.start)


def splice(text: str, edits: list[tuple[ir.Node, str]]) -> str:
    out, pos = [], 0
    for node, new in sorted(edits, key=lambda e: e[0].span.start):
        out += [text[pos:node.span.start], new]
        pos = node.span.end
    return "".join(out + [text[pos:]])


def children(node: ir.Node) -> list[ir.Node]:
    out = []
    for value in vars(node).values():
        if isinstance(value, ir.Node):
            out.append(value)
        elif isinstance(value, list):
            out.extend(v for v in value if isinstance(v, ir.Node))
    return out


def test_fixture_set_and_extensions():
    assert len(FIXTURES) >= 8
    assert ".script" in EXTENSIONS and ".urscript" in EXTENSIONS


@pytest.mark.parametrize("path", FIXTURES, ids=lambda p: p.name)
def test_spans_are_exact(path: Path):
    src = SourceText.read(path)
    prog = parse(src.text, src.name)
    text = src.text
    assert prog.language == "urscript"
    for node in prog.walk():
        piece = text[node.span.start:node.span.end]
        assert piece and piece == piece.strip(), (type(node).__name__, piece)
        for child in children(node):
            assert node.span.contains(child.span), (type(node).__name__, piece)
        kids = sorted(children(node), key=lambda n: n.span.start)
        for a, b in zip(kids, kids[1:]):
            assert a.span.end <= b.span.start
        if isinstance(node, ir.Number):
            assert piece == node.text
            assert node.is_int == (not any(c in piece for c in ".eE"))
            assert node.value == pytest.approx(float(piece.replace(" ", "")))
        elif isinstance(node, ir.String):
            assert piece == node.quote + node.value + node.quote
        elif isinstance(node, ir.Name):
            assert piece == node.id
        elif isinstance(node, ir.Call):
            assert node.span.start == node.func.span.start and piece.endswith(")")
        elif isinstance(node, ir.Argument) and node.keyword is not None:
            assert text[node.keyword_span.start:node.keyword_span.end] == node.keyword
            assert node.span.start == node.keyword_span.start
        elif isinstance(node, (ir.Label, ir.Opaque, ir.OpaqueStmt)):
            assert node.text in piece
        elif isinstance(node, ir.FuncDef):
            assert piece.startswith(node.kind) and piece.endswith("end")
    for comment in prog.comments:
        assert text[comment.span.start:comment.span.end] == comment.text
        assert comment.text.startswith("#") and "\n" not in comment.text


@pytest.mark.parametrize("path", FIXTURES, ids=lambda p: p.name)
def test_noop_splice_gives_the_exact_bytes(path: Path):
    src = SourceText.read(path)
    prog = parse(src.text, src.name)
    out = splice(src.text, [(n, n.text) for n in numbers(prog)])
    assert SourceText(out).encode() == path.read_bytes()


@pytest.mark.parametrize("path", FIXTURES, ids=lambda p: p.name)
def test_replacing_every_number_reparses_to_the_new_values(path: Path):
    src = SourceText.read(path)
    nums = numbers(parse(src.text, src.name))
    assert nums
    new = [str(1000 + i) if n.is_int else f"{'-' if i % 3 == 0 else ''}{i}.25"
           for i, n in enumerate(nums)]
    out = splice(src.text, list(zip(nums, new)))
    again = numbers(parse(out, src.name))
    assert [n.text for n in again] == new
    assert [n.value for n in again] == [int(t) if "." not in t else float(t) for t in new]


def test_eseries_structure():
    prog = load("eseries_export.script")
    (main,) = prog.body
    assert isinstance(main, ir.FuncDef) and main.name == "Pick_And_Place" and main.params == []
    nodes = list(prog.walk())
    threads = [n for n in nodes if isinstance(n, ir.FuncDef) and n.kind == "thread"]
    assert [t.name for t in threads] == ["Step_Counter_Thread_5ba2ccf1_76a0_4da6_b1bf_e3c00a7d5b9e"]
    helpers = [n for n in main.body if isinstance(n, ir.FuncDef) and n.name.startswith("rq_")]
    assert len(helpers) == 7
    rq_activate = helpers[0]
    assert [(p.name, p.default.value) for p in rq_activate.params] == [("gripper_socket", "1")]
    labels = [n for n in nodes if isinstance(n, ir.Label)]
    assert (labels[2].number, labels[2].text, labels[2].flag) == (3, "Waypoint_1", "breakAfter")
    assert (labels[6].text, labels[6].flag) == ("Wait: 0.01", "noBreak")
    assert any(lb.text == "var_1≔var_1+1" and lb.flag is None for lb in labels)
    wp = next(n for n in main.body if isinstance(n, ir.Assign) and n.target.id == "Waypoint_1_p")
    assert wp.scope == "global" and isinstance(wp.value, ir.Pose)
    assert ir.literal_value(wp.value)[:2] == [0.208562815508, -0.481770523891]
    assert wp.value.items[1].text == "-.481770523891"
    movej = next(c for c in prog.calls() if c.name == "movej")
    kwargs = {a.keyword: a.value for a in movej.args if a.keyword}
    assert kwargs["a"].value == 1.3962634015954636 and kwargs["v"].text == "1.0471975511965976"
    ik = movej.args[0].value
    assert ik.name == "get_inverse_kin" and ik.args[1].keyword == "qnear"
    force = next(c for c in prog.calls() if c.name == "force_mode")
    assert ir.literal_value(force.args[2].value) == [0.0, 0.0, -11.0, 0.0, 0.0, 0.0]
    assert isinstance(force.args[3].value, ir.Number) and force.args[3].value.is_int
    names = {c.name for c in prog.calls()}
    assert {"movej", "movel", "movep", "force_mode", "set_digital_out", "sleep"} <= names
    runs = [n for n in nodes if isinstance(n, ir.Run)]
    assert runs[0].call.name == threads[0].name
    assert len(prog.comments) == 4 and prog.comments[0].text == "# begin: URCap Installation Node"


def test_cb3_structure():
    prog = load("cb3_export.script")
    calls = list(prog.calls())
    moves = [c for c in calls if c.name in ("movel", "movep")]
    assert len(moves) == 5 and all(isinstance(m.args[0].value, ir.Pose) for m in moves)
    assert [c.name for c in calls[:2]] == ["set_standard_analog_input_domain"] * 2
    payload = next(c for c in calls if c.name == "set_payload")
    assert payload.args[0].value.value == 1.2
    halt = [n for n in prog.walk() if isinstance(n, ir.Keyword)]
    assert [k.keyword for k in halt] == ["halt"]
    assert any(isinstance(n, ir.Label) and n.text == "If counter≥12" for n in prog.walk())


def test_handwritten_structure():
    prog = load("handwritten_threads.script")
    func, call = prog.body
    assert isinstance(call, ir.ExprStmt) and call.expr.name == "cell_controller"
    nodes = list(prog.walk())
    kinds = {(type(n).__name__, getattr(n, "keyword", None)) for n in nodes}
    assert {("Keyword", "enter_critical"), ("Keyword", "exit_critical"), ("Keyword", "halt"),
            ("HandleOp", "join"), ("HandleOp", "kill")} <= kinds
    assert [n.call.name for n in nodes if isinstance(n, ir.Run)] == ["heartbeat", "mover"]
    struct = next(c for c in prog.calls() if c.name == "struct")
    assert [a.keyword for a in struct.args] == ["AutoStart", "Prog1", "speed"]
    assert struct.args[2].value.text == ".5"
    assert isinstance(struct.args[1].value, ir.Subscript)
    assert any(c.name == "rpc.get_goal" for c in prog.calls())
    assigns: dict[str, ir.Assign] = {}  # the first assignment of each name
    for n in nodes:
        if isinstance(n, ir.Assign) and isinstance(n.target, ir.Name):
            assigns.setdefault(n.target.id, n)
    assert assigns["PORT"].scope == "global" and assigns["retries"].scope == "local"
    assert assigns["sep"].value.value == "\\" and assigns["path"].value.value == "\\"
    assert assigns["hash"].value.value == "#not a comment"
    assert isinstance(assigns["offsets"].value, ir.ListExpr) and assigns["offsets"].value.items == []
    sub = next(n for n in nodes if isinstance(n, ir.Assign) and isinstance(n.target, ir.Subscript))
    assert [i.value for i in sub.target.indices] == [1, 2]
    z = assigns["z"].value  # -p[2] + tmp*2.5e-3 -1
    assert z.op == "-" and z.right.text == "1" and z.left.left.op == "-"
    assert isinstance(z.left.left.operand, ir.Subscript) and z.left.left.operand.value.id == "p"
    assert assigns["scale"].value.right.text == "-0.08726646"
    clamp = next(n for n in nodes if isinstance(n, ir.FuncDef) and n.name == "clamp")
    assert [p.default.text for p in clamp.params[1:]] == ["-1.0", "+1.0"]
    assert clamp.params[2].default.value == 1.0
    heartbeat = next(n for n in nodes if isinstance(n, ir.FuncDef) and n.name == "heartbeat")
    assert heartbeat.kind == "thread"
    assert prog.comments[1].text == '#keep the link "up"'


def test_fragment_template_and_loop_fixtures():
    frag = load("fragment_no_def.script")
    assert [type(s).__name__ for s in frag.body] == ["ExprStmt", "Assign", "While", "FuncDef",
                                                      "Assign"]
    tpl = load("template_placeholders.script")
    opaque = [n.text for n in tpl.walk() if isinstance(n, (ir.Opaque, ir.OpaqueStmt))]
    assert opaque == ["{% if ROBOT_SOFTWARE_VERSION >= v5.23.0 %}", "{% endif %}", "$5.4",
                      "{{SERVER_PORT_REPLACE}}", "$3.6", "{{BEGIN_REPLACE}}", "{0}", "{1}",
                      "p__replace__", "{2}", "__speed__"]
    loop = load("nested_in_loop.script")
    sec, main = loop.body
    assert sec.kind == "sec"
    (while_,) = main.body
    assert [type(s).__name__ for s in while_.body][:3] == ["FuncDef", "FuncDef", "Assign"]
    assert [k.keyword for k in loop.walk() if isinstance(k, ir.Keyword)] == \
        ["continue", "break", "pause"]


@pytest.mark.parametrize("text,value,is_int", [
    (".5", 0.5, False), ("1.", 1.0, False), ("1e-6", 1e-6, False), ("1.0E-10", 1e-10, False),
    ("2.2262468560063465E-5", 2.2262468560063465e-5, False), ("0.000000", 0.0, False),
    ("99991", 99991, True), ("123456789012345678901234567890", 123456789012345678901234567890, True),
    ("-.4817", -0.4817, False), ("+3", 3, True), ("- 2", -2, True),
])
def test_number_forms(text: str, value, is_int: bool):
    for src in (f"x = {text}", f"x = [{text}, y]", f"x = [{text}]"):
        (num,) = numbers(parse(src))
        assert (num.text, num.value, num.is_int) == (text, value, is_int)


def test_sign_folds_only_into_literals():
    prog = parse("x = a-1  y = -x[0]  z = -(2)  w = --3")
    x, y, z, w = (s.value for s in prog.body)
    assert isinstance(x, ir.BinOp) and x.right.value == 1
    assert isinstance(y, ir.UnaryOp) and isinstance(y.operand, ir.Subscript)
    assert isinstance(z, ir.UnaryOp) and z.operand.value == 2 and z.span == Span(24, 28)
    assert isinstance(w, ir.UnaryOp) and w.operand.text == "-3"


def test_precedence():
    (stmt,) = parse("r = a or b and not c == d + e * -f").body
    e = stmt.value
    assert e.op == "or" and e.right.op == "and"
    notexpr = e.right.right
    assert notexpr.op == "not" and notexpr.operand.op == "=="
    assert notexpr.operand.right.op == "+" and notexpr.operand.right.right.op == "*"
    (stmt,) = parse("r = (a + b) * c").body
    assert stmt.value.op == "*" and stmt.value.span.start == 4  # covers the parenthesis


def test_pose_or_subscript_by_element_count():
    prog = parse("def f(p):\n  return p[p[0], p[1], p[2], 0, 0, p[5]]\nend")
    ret = prog.body[0].body[0].value
    assert isinstance(ret, ir.Pose) and len(ret.items) == 6
    assert isinstance(ret.items[0], ir.Subscript) and ret.items[0].value.span.end - \
        ret.items[0].value.span.start == 1
    (stmt,) = parse("m = p[1, 2]").body
    assert isinstance(stmt.value, ir.Subscript) and len(stmt.value.indices) == 2


def test_fast_number_lists_match_the_general_rules():
    fast = parse("x = [1, -2.5, .3e2]\ny = p[1,2,3,4,5,-6]")
    slow = parse("x = [1, -2.5, #c\n.3e2]\ny = p[1,2,3,4,5,(-6)]")
    assert [(n.text, n.value) for n in numbers(fast)] == [(n.text, n.value) for n in numbers(slow)]
    assert type(fast.body[1].value) is type(slow.body[1].value) is ir.Pose


def test_statements_on_one_line_and_newlines_in_brackets():
    prog = parse("x = a  y = b\ng = get_actual_tcp_pose () get_actual_joint_positions ()\n"
                 "f(1,\n  [2,\n 3])")
    assert [type(s).__name__ for s in prog.body] == ["Assign", "Assign", "Assign", "ExprStmt",
                                                      "ExprStmt"]


def render(text: str) -> list[str]:
    with pytest.raises(ParseError) as info:
        parse(text, "cell.script")
    return str(info.value).splitlines()


def test_syntax_error_header_line_caret_and_expected():
    lines = render("def main():\n  movel(p, a=1.2,, v=0.25)\nend\n")
    assert lines[0] == "cell.script:2:18: error: unexpected ','"
    assert lines[1] == "  movel(p, a=1.2,, v=0.25)"
    assert lines[2] == " " * 17 + "^"
    assert lines[3].startswith("cell.script:2:18: note: expected one of: ")
    assert "'('" in lines[3] and "a name" in lines[3] and "a number" in lines[3]


def test_error_messages():
    assert render("x = 1\r\n\tx = @")[0] == "cell.script:2:6: error: unexpected character '@'"
    eof = render("def f():\n  while True:\n    x = 1\n")
    assert eof[0] == "cell.script:4:1: error: unexpected end of file"
    assert eof[3] == "cell.script:4:1: note: the 'while' block opened at line 2, column 3 is not closed"
    assert render("x = 1 end")[0] == "cell.script:1:7: error: unexpected 'end'"
    assert "dashboard" in render("power on\nmovej(q)")[0]
    assert "6 elements, this one has 3" in render("x = p[1, 2, 3]")[0]
    assert "unterminated string" in render('textmsg("abc)')[0]
    assert "empty right-hand side" in render("global reg = # offset\nsync()")[0]
    assert render("x = ;")[0].endswith("unexpected character ';'")
    assert "not a statement" in render("h.f")[0]


def test_utf8_crlf_and_final_newline_fixtures():
    prog = load("utf8_labels.script")
    labels = {n.number: n for n in prog.walk() if isinstance(n, ir.Label)}
    assert (labels[4].text, labels[4].flag) == ("移动到取料点", "breakAfter")
    assert labels[5].text == "Script: pose_register.script" and labels[2].text == "mode≔0"
    assert prog.comments[1].text == "#évite un \"bang\" sur l'axe"
    popup = next(c for c in prog.calls() if c.name == "popup")
    blocking = popup.args[2]
    assert blocking.keyword == "blocking" and blocking.value.value is True
    assert prog.source.text[blocking.span.start:blocking.span.end] == "blocking=  True"
    raw = (FIXTURES[0].parent / "crlf_tabs.script").read_bytes()
    assert raw.count(b"\r\n") == raw.count(b"\n") > 20 and b"\t\t" in raw
    crlf = load("crlf_tabs.script")
    assert [p.name for p in crlf.body[0].body if isinstance(p, ir.FuncDef)] == ["spiral_step"]
    assert not (FIXTURES[0].parent / "no_final_newline.script").read_bytes().endswith(b"\n")
    assert load("no_final_newline.script").body[0].span.end == len(
        load("no_final_newline.script").source.text)


# ---------------------------------------------------------------- the two lexers of parse
ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p for folder in ("examples", "tests/fixtures/urscript", "tests/golden", "bench/data")
                 for p in (ROOT / folder).rglob("*.script"))


def contextual(text: str, name: str = "cell.script") -> ir.Program:
    """What the contextual lexer alone reads: what ``parse`` must return."""
    return urscript._parse_with(urscript._get_parser("contextual"), text, name)


def test_no_string_terminal_is_a_regex_terminal_s_whole_match():
    """The basic lexer reads as the contextual one only while no keyword or symbol is matched
    whole by a regex terminal of its priority (Lark would then lex it differently per state)."""
    terminals = urscript._get_parser("basic").terminals
    regexes = [t for t in terminals if t.pattern.type == "re"]
    strings = [t for t in terminals if t.pattern.type == "str"]
    assert len(regexes) >= 10 and len(strings) >= 30
    whole = [(s.name, r.name) for r in regexes for s in strings if s.priority == r.priority
             and (m := re.match(r.pattern.to_regexp(), s.pattern.value)) and m.group(0) == s.pattern.value]
    assert whole == []


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(ROOT)))
def test_both_lexers_read_every_shipped_program_alike(path: Path):
    src = SourceText.read(path)
    fast, reference = parse(src.text, src.name), contextual(src.text, src.name)
    assert (fast.body, fast.comments) == (reference.body, reference.comments)


def test_an_error_says_what_the_contextual_lexer_expects():
    """The basic lexer would say "expected a statement or 'end'" at the '$'."""
    text = "def pick($):\n  sync()\nend\n"
    with pytest.raises(ParseError) as fast:
        parse(text, "cell.script")
    with pytest.raises(ParseError) as reference:
        contextual(text)
    assert str(fast.value) == str(reference.value)
    assert "cell.script:1:10: note: expected one of: a name, ')'" in str(fast.value)
