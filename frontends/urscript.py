"""The URScript frontend: text in, ``spidp.ir.Program`` out, with exact character spans.

Lark's LALR(1) parser reads ``grammars/urscript.lark`` (see ``parse`` for its two lexers) and builds
the IR while it parses (an inline transformer: no parse tree is built). Spans come from the
tokens, so every node covers exactly its source text, parentheses included.

Decisions the grammar leaves to this module:

- ``p[...]`` (no space after ``p``) is decided by element count: 6 elements make an
  ``ir.Pose``; 1 or 2 make a ``Subscript`` of the variable ``p`` (``p[0]``, ``p[i, j]``);
  any other count is a ``ParseError`` (a pose has six elements).
- A unary ``-``/``+`` written directly before a number literal folds into one ``ir.Number``
  whose span and text cover the sign (``-.4817`` is ``Number(-0.4817)``); ``a-1`` stays a
  ``BinOp``. Only an unsigned literal folds, so ``--1`` is ``UnaryOp('-', Number(-1))``.
- An expression statement must be a call, ``run f()`` or a template slot. A bare name or
  member is rejected, which is how dashboard commands (``power on``) fail with a clear error.
- Template text that is not URScript is kept, opaque and unchanged: ``{% ... %}`` directives
  and ``$5.4`` version gates become ``ir.OpaqueStmt``; ``{{X}}`` placeholders, ``{0}`` format
  slots and ``__x__``/``p__x__`` names become ``ir.Opaque`` expressions. Anything else that
  is not URScript (``;``, ``+=``, an empty right-hand side) is a ``ParseError``.
- A label ``$ N "text" ["flag"]`` runs to the last quote on its line; the flag is a second
  quoted word (``"breakAfter"``), otherwise everything between the outer quotes is the text.
"""
from __future__ import annotations

import re
import threading
from typing import Any, Sequence

from lark import Lark, Token
from lark.exceptions import UnexpectedCharacters, UnexpectedInput

from spidp import ir
from spidp.diagnostics import ParseError
from spidp.ir import SourceText, Span

from ._larkutil import load_grammar, parser_cache, terminal_names, to_parse_error

EXTENSIONS = (".script", ".urscript", ".urp.script")
LANGUAGE = "urscript"

_FRIENDLY = {
    "NAME": "a name", "NUMBER": "a number", "STRING": "a string", "LABEL": "a label",
    "POSE_OPEN": "'p['", "OPAQUE": "a template slot", "DIRECTIVE": "a template directive",
    "VERSION_GATE": "a version prefix", "NUMBER_LIST": "'['", "NUMBER_POSE": "'p['",
}
_BLOCKS = {"DEF": "'def' block", "THREAD": "'thread' block", "SEC": "'sec' block",
           "IF": "'if' block", "WHILE": "'while' block"}

# Binding power of each binary operator (section 4 of the syntax reference).
_BINARY = {"or": 1, "xor": 1, "and": 2, "==": 4, "!=": 4, "<": 4, "<=": 4, ">": 4, ">=": 4,
           "+": 5, "-": 5, "*": 6, "/": 6, "%": 6}
_NOT_OPERAND = 4    # `not` applies to a comparison or anything tighter
_SIGN_OPERAND = 7   # unary -/+ apply to a postfix expression
_POSE_SIZE = 6
_LITERAL = re.compile(r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?")
_LABEL_HEAD = re.compile(r"\$[ \t]*(\d+)[ \t]+")
_LABEL_FLAG = re.compile(r"(\"|')(.*)\1[ \t]+(\"|')([A-Za-z]+)\3", re.S)


class _Reject(Exception):
    """Raised inside the transformer for text the grammar accepts but URScript does not."""

    def __init__(self, message: str, start: int, end: int) -> None:
        super().__init__(message)
        self.message, self.start, self.end = message, start, end


class _Paren:
    """A parenthesised expression: the inner node plus the extent of its parentheses,
    so that the enclosing node's span covers them."""

    __slots__ = ("node", "start", "end")

    def __init__(self, node: ir.Node, start: int, end: int) -> None:
        self.node, self.start, self.end = node, start, end


def _start(item: Any) -> int:
    return item.start_pos if isinstance(item, Token) else (
        item.start if isinstance(item, _Paren) else item.span.start)


def _end(item: Any) -> int:
    return item.end_pos if isinstance(item, Token) else (
        item.end if isinstance(item, _Paren) else item.span.end)


def _node(item: Any) -> Any:
    return item.node if isinstance(item, _Paren) else item


def _span(first: Any, last: Any) -> Span:
    return Span(_start(first), _end(last))


def _nodes(children: Sequence[Any]) -> list[Any]:
    """The IR nodes among a rule's children (punctuation and keyword tokens dropped)."""
    return [_node(c) for c in children if not isinstance(c, Token)]


def _literal(text: str, start: int) -> ir.Number:
    """A Number from a literal's text, which may start with a sign (``-.4817``)."""
    is_int = text.lstrip("+-").isdigit()
    try:
        value: int | float = int(text) if is_int else float(text)
    except ValueError:
        raise _Reject(f"number literal too long ({len(text)} digits)", start, start + len(text))
    return ir.Number(Span(start, start + len(text)), value, text, is_int)


def _number_items(tok: Token) -> list[ir.Number]:
    """The Numbers inside a NUMBER_LIST / NUMBER_POSE token, with exact spans."""
    base = tok.start_pos
    return [_literal(m.group(), base + m.start()) for m in _LITERAL.finditer(tok, 1)]


def _signed(op: Token, operand: Any, source: str) -> ir.Node:
    """``-x`` / ``+x``, folding a sign written directly before an unsigned literal."""
    inner = operand if not isinstance(operand, _Paren) else None
    span = Span(op.start_pos, _end(operand))
    if isinstance(inner, ir.Number) and inner.text[0] not in "+-":
        value = -inner.value if op == "-" else inner.value
        return ir.Number(span, value, source[span.start:span.end], inner.is_int)
    return ir.UnaryOp(span, str(op), _node(operand))


class _Builder:
    """Inline transformer: one method per grammar rule or alias, called on each reduction
    with the rule's children (tokens, IR nodes or Python lists)."""

    def __init__(self) -> None:
        self._local = threading.local()

    # ------------------------------------------------------------ per-parse state
    def begin(self, text: str) -> None:
        self._local.text = text
        self._local.comments = []

    @property
    def text(self) -> str:
        return self._local.text

    @property
    def comments(self) -> list[ir.Comment]:
        return self._local.comments

    def on_comment(self, tok: Token) -> Token:
        self._local.comments.append(ir.Comment(Span(tok.start_pos, tok.end_pos), str(tok)))
        return tok

    # ------------------------------------------------------------ statements
    def start(self, c: list) -> list:
        return c

    def funcdef(self, c: list) -> ir.FuncDef:
        params = c[3] or []
        return ir.FuncDef(_span(c[0], c[-1]), str(c[0]), str(c[1]), params, c[6:-1])

    def params(self, c: list) -> list:
        return [x for x in c if not isinstance(x, Token)]

    def param(self, c: list) -> ir.FuncParam:
        default = _node(c[2]) if len(c) > 2 and c[2] is not None else None
        last = c[2] if default is not None else c[0]
        return ir.FuncParam(_span(c[0], last), str(c[0]), default)

    def if_stmt(self, c: list) -> ir.If:
        n_body = 3
        while n_body < len(c) - 1 and isinstance(c[n_body], ir.Node) \
                and not isinstance(c[n_body], ir.IfBranch):
            n_body += 1
        body = c[3:n_body]
        first_end = body[-1] if body else c[2]
        branches = [ir.IfBranch(_span(c[0], first_end), _node(c[1]), body)]
        branches.extend(x for x in c[n_body:-1] if isinstance(x, ir.IfBranch))
        return ir.If(_span(c[0], c[-1]), branches)

    def elif_clause(self, c: list) -> ir.IfBranch:
        return ir.IfBranch(_span(c[0], c[-1]), _node(c[1]), c[3:])

    def else_clause(self, c: list) -> ir.IfBranch:
        return ir.IfBranch(_span(c[0], c[-1]), None, c[2:])

    def while_stmt(self, c: list) -> ir.While:
        return ir.While(_span(c[0], c[-1]), _node(c[1]), c[3:-1])

    def assign(self, c: list) -> ir.Assign:
        scope = str(c[0]) if c[0] is not None else None
        target = _node(c[1])
        if not isinstance(target, (ir.Name, ir.Subscript, ir.Member)):
            raise _Reject(f"cannot assign to {type(target).__name__.lower()}",
                          _start(c[1]), _end(c[1]))
        if scope and not isinstance(target, ir.Name):
            raise _Reject(f"'{scope}' needs a plain variable name", _start(c[1]), _end(c[1]))
        if "#" in self.text[c[2].end_pos:_start(c[3])]:
            raise _Reject("empty right-hand side: a comment follows '=' and the value would be "
                          "taken from the next line", c[2].start_pos, c[2].end_pos)
        return ir.Assign(_span(c[0] if scope else c[1], c[3]), target, _node(c[3]), scope)

    def expr_stmt(self, c: list) -> ir.ExprStmt:
        expr = _node(c[0])
        if not isinstance(expr, (ir.Call, ir.Run, ir.Opaque)):
            what = f"'{expr.id}'" if isinstance(expr, ir.Name) else type(expr).__name__.lower()
            hint = " (dashboard commands such as 'power on' are not URScript)" \
                if isinstance(expr, ir.Name) else ""
            raise _Reject(f"{what} is not a statement: only a call, an assignment or a keyword "
                          f"can stand alone{hint}", _start(c[0]), _end(c[0]))
        return ir.ExprStmt(_span(c[0], c[0]), expr)

    def keyword_stmt(self, c: list) -> ir.Keyword:
        return ir.Keyword(_span(c[0], c[0]), str(c[0]))

    def return_stmt(self, c: list) -> ir.Return:
        value = _node(c[1])
        return ir.Return(_span(c[0], c[1]), None if isinstance(value, ir.NoneLit) else value)

    def handle_stmt(self, c: list) -> ir.HandleOp:
        return ir.HandleOp(_span(c[0], c[1]), str(c[0]), _node(c[1]))

    def label(self, c: list) -> ir.Label:
        tok = c[0]
        text = str(tok)
        head = _LABEL_HEAD.match(text)
        rest = text[head.end():]
        flagged = _LABEL_FLAG.fullmatch(rest)
        if flagged:
            body, flag = flagged.group(2), flagged.group(4)
        else:
            body, flag = rest[1:-1], None
        return ir.Label(Span(tok.start_pos, tok.end_pos), int(head.group(1)), body, flag)

    def opaque_stmt(self, c: list) -> ir.OpaqueStmt:
        return ir.OpaqueStmt(_span(c[0], c[0]), str(c[0]))

    # ------------------------------------------------------------ expressions
    def expr(self, c: list) -> Any:
        """Resolve a flat operator chain by precedence climbing."""
        pos = 0
        text = self.text

        def operand() -> Any:
            nonlocal pos
            item = c[pos]
            pos += 1
            if isinstance(item, Token):  # a prefix operator
                if item == "not":
                    inner = climb(_NOT_OPERAND)
                    return ir.UnaryOp(Span(item.start_pos, _end(inner)), "not", _node(inner))
                return _signed(item, climb(_SIGN_OPERAND), text)
            return item

        def climb(min_power: int) -> Any:
            nonlocal pos
            left = operand()
            while pos < len(c):
                op = c[pos]
                power = _BINARY[str(op)]
                if power < min_power:
                    break
                pos += 1
                right = climb(power + 1)
                left = ir.BinOp(_span(left, right), str(op), _node(left), _node(right))
            return left

        return climb(0)

    def call(self, c: list) -> ir.Call:
        return ir.Call(_span(c[0], c[-1]), _node(c[0]), c[2] or [])

    def subscript(self, c: list) -> ir.Subscript:
        indices = c[2] if len(c) > 2 else _number_items(c[1])
        return ir.Subscript(_span(c[0], c[-1]), _node(c[0]), indices)

    def member(self, c: list) -> ir.Member:
        return ir.Member(_span(c[0], c[2]), _node(c[0]), str(c[2]))

    def number(self, c: list) -> ir.Number:
        return _literal(str(c[0]), c[0].start_pos)

    def string(self, c: list) -> ir.String:
        tok = c[0]
        return ir.String(Span(tok.start_pos, tok.end_pos), str(tok)[1:-1], str(tok)[0])

    def true(self, c: list) -> ir.Bool:
        return ir.Bool(_span(c[0], c[0]), True)

    def false(self, c: list) -> ir.Bool:
        return ir.Bool(_span(c[0], c[0]), False)

    def none(self, c: list) -> ir.NoneLit:
        return ir.NoneLit(_span(c[0], c[0]))

    def name(self, c: list) -> ir.Name:
        return ir.Name(_span(c[0], c[0]), str(c[0]))

    def list_expr(self, c: list) -> ir.ListExpr:
        items = (c[1] or []) if len(c) > 1 else _number_items(c[0])
        return ir.ListExpr(_span(c[0], c[-1]), items)

    def pose(self, c: list) -> ir.Node:
        items = (c[1] or []) if len(c) > 1 else _number_items(c[0])
        opener = c[0]
        span = _span(opener, c[-1])
        if len(items) == _POSE_SIZE:
            return ir.Pose(span, items)
        if len(items) in (1, 2):
            base = ir.Name(Span(opener.start_pos, opener.start_pos + 1), "p")
            return ir.Subscript(span, base, items)
        raise _Reject(f"a pose literal p[...] has {_POSE_SIZE} elements, this one has "
                      f"{len(items)}", span.start, span.end)

    def paren(self, c: list) -> _Paren:
        return _Paren(_node(c[1]), c[0].start_pos, c[2].end_pos)

    def run(self, c: list) -> ir.Run:
        call = _node(c[1])
        if not isinstance(call, ir.Call):
            raise _Reject("'run' needs a thread call such as 'run worker()'",
                          _start(c[1]), _end(c[1]))
        return ir.Run(_span(c[0], c[1]), call)

    def opaque(self, c: list) -> ir.Opaque:
        return ir.Opaque(_span(c[0], c[0]), str(c[0]))

    def exprs(self, c: list) -> list:
        return _nodes(c)

    def args(self, c: list) -> list:
        return [x for x in c if not isinstance(x, Token)]

    def arg(self, c: list) -> ir.Argument:
        return ir.Argument(_span(c[0], c[0]), None, _node(c[0]))

    def kwarg(self, c: list) -> ir.Argument:
        key = c[0]
        return ir.Argument(_span(key, c[2]), str(key), _node(c[2]),
                           Span(key.start_pos, key.end_pos))


_builder = _Builder()
_parsers: dict[str, Lark] = {}
_names: dict[str, str] = {}
_lock = threading.Lock()


def _get_parser(lexer: str) -> Lark:
    """The Lark parser with the ``"basic"`` or the ``"contextual"`` lexer, built on first use
    and kept for the life of the process (the grammar and its LALR tables are the same)."""
    global _names
    parser = _parsers.get(lexer)
    if parser is None:
        with _lock:
            parser = _parsers.get(lexer)
            if parser is None:
                cache = parser_cache("urscript.lark" if lexer == "contextual" else f"urscript.lark.{lexer}")
                parser = Lark(load_grammar("urscript.lark"), parser="lalr", lexer=lexer,
                              keep_all_tokens=True, maybe_placeholders=True, cache=cache, transformer=_builder,
                              lexer_callbacks={"COMMENT": _builder.on_comment})
                _names = terminal_names(parser, _FRIENDLY)
                _parsers[lexer] = parser
    return parser


def parse(text: str, name: str = "<string>") -> ir.Program:
    """Parse URScript ``text`` (reported as ``name``) into a ``Program``.

    The basic lexer reads it first: one scanner of every terminal, where the contextual lexer
    compiles one per parser state (~25 ms of a short run's start, issue 17). Where the basic
    lexer's tokens parse, they are the contextual lexer's: each token it takes is the first
    terminal in Lark's one order that matches there, and the parser accepting it means the
    contextual lexer of that state, which tries the state's terminals in the same order, takes
    it too (the grammar has no keyword that a regex terminal also matches, which would make
    Lark's lexers differ; tests/test_urscript_parse.py checks both). Anything the basic lexer's
    parse refuses is parsed again with the contextual lexer, whose result (a program, or an
    error that says what the place expects) is the one returned.

    Raises ``ParseError`` with the span of the offending text on bad input."""
    try:
        return _parse_with(_get_parser("basic"), text, name)
    except ParseError:
        return _parse_with(_get_parser("contextual"), text, name)


def _parse_with(parser: Lark, text: str, name: str) -> ir.Program:
    _builder.begin(text)
    try:
        body = parser.parse(text)
    except UnexpectedInput as exc:
        error = to_parse_error(exc, SourceText(text, name), _names, _BLOCKS)
        if isinstance(exc, UnexpectedCharacters) and text[exc.pos_in_stream] in "\"'":
            error = ParseError("unterminated string (a string ends on the line it starts)",
                               source=error.source, span=error.span)
        raise error from None
    except _Reject as exc:
        raise ParseError(exc.message, source=SourceText(text, name),
                         span=Span(exc.start, exc.end)) from None
    except RecursionError:
        raise ParseError("expression nested too deeply", source=SourceText(text, name),
                         span=Span(0, 0)) from None
    return ir.Program(SourceText(text, name), LANGUAGE, body, list(_builder.comments))
