"""The program IR shared by every frontend, the parameter finder and the backend.

Frontends build it; nothing else creates nodes. Every node keeps the exact ``Span`` of the
source text it came from, so the backend can splice new values into the original text and
copy every other byte unchanged. A numeric literal with a unary sign (``-.4817``) is one
``Number`` whose span covers the sign, so changing its value is one span replacement.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field, fields
from typing import Iterator, Union

from spidp.lang.generated import GeneratedRegions, scan_blocks
from spidp.lang.source import SourceText, Span

__all__ = [
    "Node", "Number", "String", "Bool", "NoneLit", "Name", "ListExpr", "Pose", "UnaryOp", "BinOp",
    "Argument", "Call", "Subscript", "Member", "Run", "Opaque", "Expr", "ExprStmt", "Assign",
    "FuncParam", "FuncDef", "IfBranch", "If", "While", "Keyword", "Return", "HandleOp", "Label",
    "OpaqueStmt", "Stmt", "Comment", "Program", "walk", "dotted_name", "literal_value",
]


@dataclass
class Node:
    span: Span


# ---------------------------------------------------------------- expressions
@dataclass
class Number(Node):
    """A numeric literal, including a unary ``-``/``+`` directly applied to it."""

    value: int | float
    text: str
    is_int: bool


@dataclass
class String(Node):
    value: str
    quote: str  # '"' or "'"


@dataclass
class Bool(Node):
    value: bool


@dataclass
class NoneLit(Node):
    pass


@dataclass
class Name(Node):
    id: str


@dataclass
class ListExpr(Node):
    items: list["Expr"]


@dataclass
class Pose(Node):
    """``p[x, y, z, rx, ry, rz]`` (URScript) or a pose literal of another language."""

    items: list["Expr"]


@dataclass
class UnaryOp(Node):
    op: str  # "-", "+", "not"
    operand: "Expr"


@dataclass
class BinOp(Node):
    op: str
    left: "Expr"
    right: "Expr"


@dataclass
class Argument(Node):
    keyword: str | None
    value: "Expr"
    keyword_span: Span | None = None


@dataclass
class Call(Node):
    func: "Expr"  # Name or Member
    args: list[Argument]

    @property
    def name(self) -> str:
        """Dotted name of the callee (``movel``, ``h.add_configuration``), or ``""``."""
        return dotted_name(self.func)


@dataclass
class Subscript(Node):
    value: "Expr"
    indices: list["Expr"]  # m[i, j] has two


@dataclass
class Member(Node):
    value: "Expr"
    attr: str


@dataclass
class Run(Node):
    """``run f()``: starts a thread and yields its handle."""

    call: Call


@dataclass
class Opaque(Node):
    """Text that is not part of the language (a template slot such as ``{{IP}}``), kept as is."""

    text: str


Expr = Union[Number, String, Bool, NoneLit, Name, ListExpr, Pose, UnaryOp, BinOp, Call,
             Subscript, Member, Run, Opaque]


# ---------------------------------------------------------------- statements
@dataclass
class ExprStmt(Node):
    expr: Expr


@dataclass
class Assign(Node):
    target: Expr  # Name, Subscript or Member
    value: Expr
    scope: str | None = None  # "global", "local" or None


@dataclass
class FuncParam(Node):
    name: str
    default: Expr | None = None


@dataclass
class FuncDef(Node):
    kind: str  # "def", "thread", "sec" (URScript) or "sub" (skill pseudocode)
    name: str
    params: list[FuncParam]
    body: list["Stmt"]


@dataclass
class IfBranch(Node):
    cond: Expr | None  # None for the else branch
    body: list["Stmt"]


@dataclass
class If(Node):
    branches: list[IfBranch]


@dataclass
class While(Node):
    cond: Expr
    body: list["Stmt"]


@dataclass
class Keyword(Node):
    """A bare keyword statement: break, continue, halt, pause, enter_critical, exit_critical."""

    keyword: str


@dataclass
class Return(Node):
    value: Expr | None


@dataclass
class HandleOp(Node):
    """``join h`` or ``kill h``."""

    keyword: str
    value: Expr


@dataclass
class Label(Node):
    """A PolyScope program label ``$ 12 "MoveJ" ["flag"]``; its text is opaque."""

    number: int
    text: str
    flag: str | None = None


@dataclass
class OpaqueStmt(Node):
    """A whole line that is not in the language (template directive), re-emitted unchanged."""

    text: str


Stmt = Union[ExprStmt, Assign, FuncDef, If, While, Keyword, Return, HandleOp, Label, OpaqueStmt]


@dataclass
class Comment(Node):
    text: str  # including the leading "#"


@dataclass
class Program:
    """A parsed program: its source, its language and its top-level statements."""

    source: SourceText
    language: str
    body: list[Stmt]
    comments: list[Comment] = field(default_factory=list)
    line_comment: str = "#"   # how the language starts a comment (generated-block markers use it)

    @functools.cached_property
    def generated(self) -> GeneratedRegions:
        """spidp's own generated blocks in the text (``spidp.lang.generated``); raises a
        ``ParseError`` at the line of a damaged block."""
        return scan_blocks(self.source, self.line_comment)

    def walk(self) -> Iterator[Node]:
        """Every node, parents before children, in source order."""
        for stmt in self.body:
            yield from walk(stmt)

    def calls(self) -> Iterator[Call]:
        """Every call, in source order (outer calls before the calls in their arguments)."""
        return (n for n in self.walk() if isinstance(n, Call))


_FIELDS: dict[type, tuple[str, ...]] = {}


def walk(node: Node) -> Iterator[Node]:
    """Depth-first, pre-order traversal of a node and everything below it."""
    yield node
    names = _FIELDS.get(type(node))
    if names is None:
        names = _FIELDS[type(node)] = tuple(f.name for f in fields(node) if f.name != "span")
    for name in names:
        value = getattr(node, name)
        if isinstance(value, Node):
            yield from walk(value)
        elif isinstance(value, list):
            for item in value:
                if isinstance(item, Node):
                    yield from walk(item)


def dotted_name(expr: Node) -> str:
    """The callee name of a name or member chain (``socket_open``, ``rtde.get``); "" for others."""
    if isinstance(expr, Name):
        return expr.id
    if isinstance(expr, Member):
        base = dotted_name(expr.value)
        return f"{base}.{expr.attr}" if base else ""
    return ""


def literal_value(expr: Node):
    """The Python value of a literal expression (numbers, strings, booleans, lists, poses),
    or raise ``ValueError`` naming what makes it computed rather than literal."""
    if isinstance(expr, (Number, String, Bool)):
        return expr.value
    if isinstance(expr, NoneLit):
        return None
    if isinstance(expr, (ListExpr, Pose)):
        return [literal_value(item) for item in expr.items]
    raise ValueError(f"computed by an expression ({type(expr).__name__.lower()})")
