"""Frontend for skill pseudocode (``.spi``): parameter declarations, skill calls, sub-programs.

The text is parsed with the Lark grammar ``spidp/grammars/skillcode.lark`` and turned into the
program IR. Every literal keeps its exact span, so the backend can splice new values into the
original text. The language is described in ``docs/skill-language.md``.
"""
from __future__ import annotations

import contextvars
import functools
from importlib import resources
from typing import Iterator

from lark import Lark, Token, Tree
from lark.exceptions import UnexpectedCharacters, UnexpectedInput, UnexpectedToken

from spidp import ir
from spidp.diagnostics import Note, ParseError
from spidp.ir import SourceText, Span

from ._larkutil import parser_cache, terminal_names, unclosed_bracket

LANGUAGE = "skillcode"
EXTENSIONS = (".spi",)
MAX_NESTING = 32  # brackets deeper than this are refused instead of exhausting the stack

_OPENERS = {"LPAR", "LSQB"}
_CLOSERS = {"RPAR", "RSQB"}
_TOKEN_WORDS = {"NAME": "a name", "NUMBER": "a number", "STRING": "a string",
                "_NL": "a newline", "$END": "end of file"}
_ESCAPES = {"\\": "\\", '"': '"', "'": "'", "n": "\n", "t": "\t", "r": "\r", "0": "\0"}

_comments: contextvars.ContextVar[list[Token]] = contextvars.ContextVar("skillcode_comments")


class _TooDeep(Exception):
    """Raised by the postlexer at the bracket that opens one level too many."""

    def __init__(self, token: Token) -> None:
        super().__init__(token)
        self.token = token


class _BracketNewlines:
    """Drops newline tokens inside ( ) and [ ], so calls and vectors may span lines."""

    always_accept = ("_NL",)

    def process(self, stream: Iterator[Token]) -> Iterator[Token]:
        depth = 0
        for token in stream:
            if token.type in _OPENERS:
                depth += 1
                if depth > MAX_NESTING:
                    raise _TooDeep(token)
            elif token.type in _CLOSERS:
                depth = max(0, depth - 1)
            elif token.type == "_NL" and depth:
                continue
            yield token


def _collect_comment(token: Token) -> Token:
    _comments.get().append(token)
    return token


@functools.lru_cache(maxsize=1)
def _parser() -> Lark:
    grammar = resources.files("spidp.grammars").joinpath("skillcode.lark").read_text("utf-8")
    return Lark(grammar, parser="lalr", lexer="basic", propagate_positions=True, cache=parser_cache("skillcode.lark"),
                maybe_placeholders=False, postlex=_BracketNewlines(),
                lexer_callbacks={"COMMENT": _collect_comment})


def parse(text: str, name: str = "<string>") -> ir.Program:
    """Parse skill pseudocode into a ``Program`` (language ``"skillcode"``).

    Raises ``ParseError`` for text that is not in the language and for duplicate declarations.
    """
    source = SourceText(text, name)
    # A byte-order mark is blanked for the lexer only; the length, and so every span, is kept.
    lexed = " " + text[1:] if text.startswith("\ufeff") else text
    comments: list[Token] = []
    reset = _comments.set(comments)
    try:
        tree = _parser().parse(lexed)
    except UnexpectedInput as exc:
        raise _syntax_error(exc, source) from None
    except _TooDeep as exc:
        raise ParseError(f"brackets nested deeper than {MAX_NESTING} levels", source,
                         _token_span(exc.token)) from None
    finally:
        _comments.reset(reset)
    builder = _Builder(source)
    body = builder.statements(tree.children, top_level=True)
    program = ir.Program(source=source, language=LANGUAGE, body=body,
                         comments=[ir.Comment(_token_span(c), str(c)) for c in comments])
    _check_sub_calls(builder, program)
    return program


# ------------------------------------------------------------------ syntax errors
def _syntax_error(exc: UnexpectedInput, source: SourceText) -> ParseError:
    end = len(source.text)
    if isinstance(exc, UnexpectedCharacters):
        pos = exc.pos_in_stream
        char = source.text[pos]
        if char in "\"'":
            message = "unterminated string (a string ends on the line it starts)"
        elif char == "\r":
            message = "carriage return without a line feed (lines end with \\n or \\r\\n)"
        elif char in "+-":
            message = f"'{char}' must be written directly before a number"
        else:
            message = f"unexpected character {_show_char(char)}"
        span = Span(pos, pos + 1)
        expected = _accepted(exc.state)
    elif (bracket := unclosed_bracket(exc, source, _terminal_names(), _describe_token)) is not None:
        return bracket
    elif isinstance(exc, UnexpectedToken) and exc.token.type != "$END":
        token = exc.token
        message = f"unexpected {_describe_token(token)}"
        span = _token_span(token)
        expected = set(exc.accepts or exc.expected)
    else:  # UnexpectedEOF, or UnexpectedToken at $END
        message = "unexpected end of file"
        span = Span(end, end)
        expected = set(getattr(exc, "accepts", None) or exc.expected)
    notes = [f"expected one of: {_describe_expected(expected)}"] if expected else []
    return ParseError(message, source, span, notes)


@functools.lru_cache(maxsize=1)
def _terminal_names() -> dict[str, str]:
    return terminal_names(_parser(), _TOKEN_WORDS)


def _accepted(state) -> set[str]:
    """Terminals the parser would accept next in ``state`` (a lark ParserState, or None),
    found by trying each on a copy, as lark does for ``UnexpectedToken.accepts``."""
    if state is None:
        return set()
    accepted = set()
    for name in state.parse_conf.parse_table.states[state.position]:
        if not name.isupper():
            continue  # a rule, not a terminal
        trial = state.copy()
        try:
            trial.feed_token(Token(name, ""), name == "$END")
        except UnexpectedInput:
            continue
        accepted.add(name)
    return accepted


def _describe_expected(names: set[str]) -> str:
    patterns = {t.name: t.pattern for t in _parser().terminals}
    words = set()
    for name in names:
        pattern = patterns.get(name)
        if name in _TOKEN_WORDS:
            words.add(_TOKEN_WORDS[name])
        elif pattern is not None and pattern.type == "str":
            words.add(f"'{pattern.value}'")
        else:
            words.add(name)
    return ", ".join(sorted(words, key=lambda w: (w.startswith("'"), w)))


def _describe_token(token: Token) -> str:
    if token.type == "_NL":
        return "end of line"
    if token.type == "NAME":
        return f"name '{token}'"
    if token.type == "NUMBER":
        return f"number {token}"
    if token.type == "STRING":
        return f"string {token}"
    return f"'{token}'"


def _show_char(char: str) -> str:
    return f"'{char}'" if char.isprintable() else f"U+{ord(char):04X}"


def _token_span(token: Token) -> Span:
    return Span(token.start_pos, token.end_pos)


def _tree_span(tree: Tree) -> Span:
    return Span(tree.meta.start_pos, tree.meta.end_pos)


# ------------------------------------------------------------------ tree to IR
class _Builder:
    """Turns the Lark tree into IR nodes, refusing what the grammar lets through on purpose:
    a name declared twice (parameter or sub-program), misplaced or repeated arguments,
    poses without 6 numbers, unknown string escapes."""

    def __init__(self, source: SourceText) -> None:
        self.source = source
        self.declared: dict[str, Span] = {}  # top-level name -> span of its first declaration

    def declare(self, what: str, name: Token) -> None:
        span = _token_span(name)
        if str(name) in self.declared:
            raise self.error(f"{what} '{name}' is already declared", span,
                             [self.first_at(str(name), self.declared[str(name)])])
        self.declared[str(name)] = span

    def error(self, message: str, span: Span, notes: list[str] | None = None) -> ParseError:
        return ParseError(message, self.source, span, notes or [])

    def statements(self, trees: list[Tree], top_level: bool) -> list[ir.Stmt]:
        body: list[ir.Stmt] = []
        for tree in trees:
            if tree.data == "declaration":
                if not top_level:
                    raise self.error("parameters are declared at the top level, not inside a "
                                     "sub-program", _tree_span(tree))
                body.append(self.declaration(tree))
            elif tree.data == "call_statement":
                body.append(ir.ExprStmt(_tree_span(tree), self.call(tree.children[0])))
            else:
                body.append(self.sub_program(tree))
        return body

    def declaration(self, tree: Tree) -> ir.Assign:
        name, value = tree.children
        self.declare("parameter", name)
        return ir.Assign(_tree_span(tree), ir.Name(_token_span(name), str(name)),
                         self.literal(value), scope=None)

    def sub_program(self, tree: Tree) -> ir.FuncDef:
        name = tree.children[1]
        self.declare("sub-program", name)
        body = self.statements(tree.children[2:-1], top_level=False)
        return ir.FuncDef(_tree_span(tree), kind="sub", name=str(name), params=[], body=body)

    def call(self, tree: Tree) -> ir.Call:
        func = tree.children[0]
        args = [self.argument(a) for a in tree.children[1].children] if len(tree.children) > 1 else []
        seen: dict[str, ir.Argument] = {}
        for arg in args:
            if arg.keyword is None and seen:
                raise self.error("positional argument after a keyword argument", arg.span)
            if arg.keyword is not None:
                if arg.keyword in seen:
                    raise self.error(f"keyword argument '{arg.keyword}' given twice",
                                     arg.keyword_span, [self.first_at(arg.keyword, seen[arg.keyword].span, "given")])
                seen[arg.keyword] = arg
        return ir.Call(_tree_span(tree), ir.Name(_token_span(func), str(func)), args)

    def argument(self, tree: Tree) -> ir.Argument:
        if tree.data == "keyword_argument":
            keyword, value = tree.children
            return ir.Argument(_tree_span(tree), str(keyword), self.value(value), _token_span(keyword))
        return ir.Argument(_tree_span(tree), None, self.value(tree.children[0]))

    def value(self, tree: Tree) -> ir.Expr:
        if tree.data == "name":
            token = tree.children[0]
            return ir.Name(_token_span(token), str(token))
        return self.literal(tree)

    def literal(self, tree: Tree) -> ir.Expr:
        span = _tree_span(tree)
        kind = tree.data
        if kind == "number":
            return _number(tree.children[0])
        if kind == "string":
            return self.string(tree.children[0])
        if kind == "boolean":
            return ir.Bool(span, str(tree.children[0]).lower() == "true")
        if kind == "vector":
            return ir.ListExpr(span, [self.literal(item) for item in tree.children])
        numbers = [_number(n.children[0]) for n in tree.children[1:]]
        if kind == "pose":
            if len(numbers) != 6:
                raise self.error(f"a pose has 6 numbers (x, y, z, rx, ry, rz), this one has "
                                 f"{len(numbers)}", span)
            return ir.Pose(span, numbers)
        return ir.ListExpr(span, numbers)  # joints(...)

    def string(self, token: Token) -> ir.String:
        raw = str(token)
        chars: list[str] = []
        i = 1
        while i < len(raw) - 1:
            if raw[i] == "\\":
                escaped = raw[i + 1]
                if escaped not in _ESCAPES:
                    at = token.start_pos + i
                    raise self.error(f"unknown escape '\\{escaped}' in a string", Span(at, at + 2),
                                     ["known escapes: \\\\ \\\" \\' \\n \\t \\r \\0"])
                chars.append(_ESCAPES[escaped])
                i += 2
            else:
                chars.append(raw[i])
                i += 1
        return ir.String(_token_span(token), "".join(chars), raw[0])

    def first_at(self, name: str, span: Span, verb: str = "declared") -> Note:
        """A note at the first declaration (or keyword) of ``name``, with its own line and caret."""
        return Note(f"'{name}' was first {verb} here", self.source, span)


def _number(token: Token) -> ir.Number:
    text = str(token)
    is_int = not any(c in text for c in ".eE")
    return ir.Number(_token_span(token), int(text) if is_int else float(text), text, is_int)


# ------------------------------------------------------------------ program checks
def _check_sub_calls(builder: _Builder, program: ir.Program) -> None:
    """Refuse arguments passed to a sub-program and sub-programs that (indirectly) call
    themselves: neither can mean anything when the program runs."""
    subs = {s.name: s for s in program.body if isinstance(s, ir.FuncDef)}
    for call in program.calls():
        if call.name in subs and call.args:
            raise builder.error(f"sub-program '{call.name}' takes no arguments",
                                Span(call.args[0].span.start, call.args[-1].span.end))
    done: set[str] = set()
    for name in subs:
        _check_no_cycle(builder, subs, [name], done)


def _check_no_cycle(builder: _Builder, subs: dict[str, ir.FuncDef], chain: list[str],
                    done: set[str]) -> None:
    """Depth-first search; ``done`` holds sub-programs already known to be cycle-free."""
    for stmt in subs[chain[-1]].body:
        callee = stmt.expr.name if isinstance(stmt, ir.ExprStmt) else ""
        if callee not in subs or callee in done:
            continue
        if callee in chain:
            path = " -> ".join(chain[chain.index(callee):] + [callee])
            raise builder.error(f"sub-program '{callee}' calls itself ({path})", stmt.span)
        _check_no_cycle(builder, subs, chain + [callee], done)
    done.add(chain[-1])
