"""Annotations in comments: ``# spidp: <verb> <target> key=value ...``.

They let a hand-written program say which of its parameters the optimizer may change, next to
the code. Only comments whose text starts with ``spidp:`` are read; every other comment is left
alone. ``free`` and ``fixed`` are implemented here; later features read their own verbs through
``parse_annotations`` with an extended verb table.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Union

from spidp.lang import ir
from spidp.params.config import ParamSetting
from spidp.lang.diagnostics import ConfigError
from spidp.lang.source import SourceText, Span

#: verb -> the option keys it accepts
KNOWN_VERBS: dict[str, frozenset[str]] = {
    "free": frozenset({"bounds"}),
    "fixed": frozenset(),
    "plan": frozenset({"demo", "waypoints"}),
}

BOUNDS_FORMS = "±DELTA, ±[DELTA, ...], [LO, HI] or [[LO, ...], [HI, ...]]"


@dataclass(frozen=True)
class Delta:
    """``±x`` or ``+-[x, ...]``: a symmetric range around the initial value."""

    value: Union[float, list]


OptionValue = Union[float, str, list, Delta]


@dataclass
class Annotation:
    verb: str
    target: str
    options: dict[str, OptionValue]
    span: Span                  # the whole comment
    target_span: Span
    option_spans: dict[str, Span] = field(default_factory=dict)
    source: SourceText | None = None

    @property
    def line(self) -> int:
        return self.source.line_col(self.span.start)[0] if self.source else 0

    def error(self, message: str, span: Span | None = None, notes: list[str] | None = None) -> ConfigError:
        return ConfigError(message, source=self.source, span=span or self.span, notes=notes or [])


_PREFIX = re.compile(r"#[ \t]*spidp[ \t]*:")
_TOKEN = re.compile(r"""
    (?P<ws>[ \t\r\n]+)
  | (?P<pm>±|\+/-|\+-)
  | (?P<number>[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)
  | (?P<word>[A-Za-z_][A-Za-z0-9_]*(?:\[\d+\])?(?:\.[A-Za-z_][A-Za-z0-9_]*)?)
  | (?P<string>"[^"]*")
  | (?P<punct>[=\[\],])
  | (?P<comment>\#.*)
""", re.VERBOSE | re.DOTALL)


@dataclass
class _Token:
    kind: str
    text: str
    span: Span


def parse_annotations(program: ir.Program, verbs: dict[str, frozenset[str]] | None = None) -> list[Annotation]:
    """Every ``# spidp:`` annotation of the program, checked against ``verbs``."""
    verbs = KNOWN_VERBS if verbs is None else verbs
    found = []
    for comment in program.comments:
        match = _PREFIX.match(comment.text)
        if match:
            found.append(_Parser(comment, match.end(), program.source, verbs).parse())
    return found


def annotation_settings(program: ir.Program) -> list[ParamSetting]:
    """The ``free``/``fixed`` annotations as settings for ``spidp.params.find.apply_settings``."""
    return [_setting(a) for a in parse_annotations(program) if a.verb in ("free", "fixed")]


def _setting(note: Annotation) -> ParamSetting:
    setting = ParamSetting(note.target, note.verb == "free", f"annotation at line {note.line}", "annotation",
                           source=note.source, span=note.target_span)
    bounds = note.options.get("bounds")
    if bounds is None:
        return setting
    span = note.option_spans["bounds"]
    if isinstance(bounds, Delta):
        setting.delta = _flat_numbers(bounds.value, note, span)
    elif isinstance(bounds, list) and len(bounds) == 2 and all(isinstance(b, float) for b in bounds):
        setting.lower, setting.upper = [bounds[0]], [bounds[1]]
    elif isinstance(bounds, list) and len(bounds) == 2 and all(isinstance(b, list) for b in bounds):
        setting.lower = _flat_numbers(bounds[0], note, span)
        setting.upper = _flat_numbers(bounds[1], note, span)
    else:
        raise note.error("malformed bounds", span, [f"expected {BOUNDS_FORMS}"])
    return setting


def _flat_numbers(value: OptionValue, note: Annotation, span: Span) -> list[float]:
    items = value if isinstance(value, list) else [value]
    if not items or not all(isinstance(v, float) for v in items):
        raise note.error("malformed bounds: expected numbers", span, [f"expected {BOUNDS_FORMS}"])
    return list(items)


class _Parser:
    """Recursive-descent parser for the text after ``spidp:`` of one comment."""

    def __init__(self, comment: ir.Comment, start: int, source: SourceText,
                 verbs: dict[str, frozenset[str]]) -> None:
        self.comment = comment
        self.source = source
        self.verbs = verbs
        self.tokens = self._tokenize(comment.text, start)
        self.pos = 0

    def _error(self, message: str, span: Span | None, expected: str) -> ConfigError:
        return ConfigError(message, source=self.source, span=span or self.comment.span,
                           notes=[f"expected {expected}"])

    def _tokenize(self, text: str, start: int) -> list[_Token]:
        base = self.comment.span.start
        tokens = []
        pos = start
        while pos < len(text):
            match = _TOKEN.match(text, pos)
            if match is None:
                span = Span(base + pos, base + pos + 1)
                raise self._error(f"unexpected character {text[pos]!r} in spidp annotation", span,
                                  "`# spidp: <verb> <target> key=value ...`")
            kind = match.lastgroup
            if kind == "comment":
                break
            if kind != "ws":
                tokens.append(_Token(kind, match.group(), Span(base + match.start(), base + match.end())))
            pos = match.end()
        return tokens

    def _peek(self) -> _Token | None:
        return self.tokens[self.pos] if self.pos < len(self.tokens) else None

    def _take(self, kind: str, expected: str, text: str | None = None) -> _Token:
        token = self._peek()
        if token is None or token.kind != kind or (text is not None and token.text != text):
            got = repr(token.text) if token else "end of comment"
            span = token.span if token else Span(self.comment.span.end, self.comment.span.end)
            raise self._error(f"malformed spidp annotation: got {got}", span, expected)
        self.pos += 1
        return token

    def parse(self) -> Annotation:
        known = ", ".join(sorted(self.verbs))
        verb = self._take("word", f"a verb ({known})")
        if verb.text not in self.verbs:
            raise self._error(f"unknown spidp annotation verb {verb.text!r}", verb.span, f"one of: {known}")
        target = self._take("word", f"a parameter name after '{verb.text}'")
        note = Annotation(verb.text, target.text, {}, self.comment.span, target.span, source=self.source)
        allowed = self.verbs[verb.text]
        while self._peek() is not None:
            key = self._take("word", "key=value")
            if key.text not in allowed:
                options = ", ".join(sorted(allowed)) or "no options"
                raise self._error(f"'{verb.text}' has no option {key.text!r}", key.span, options)
            if key.text in note.options:
                raise self._error(f"option {key.text!r} given twice", key.span, "each option once")
            self._take("punct", f"'=' after {key.text}", "=")
            start = self._peek()
            value = self._value()
            end = self.tokens[self.pos - 1].span.end
            note.options[key.text] = value
            note.option_spans[key.text] = Span(start.span.start, end)
        return note

    def _value(self) -> OptionValue:
        token = self._peek()
        expected = "a value: a number, a [list], ±delta or a word"
        if token is None:
            self._take("number", expected)
        if token.kind == "pm":
            self.pos += 1
            inner = self._value()
            if isinstance(inner, (str, Delta)):
                raise self._error("malformed spidp annotation: ± must be followed by numbers", token.span,
                                  "±NUMBER or ±[NUMBER, ...]")
            return Delta(inner)
        if token.kind == "number":
            self.pos += 1
            return float(token.text)
        if token.kind in ("word", "string"):
            self.pos += 1
            return token.text.strip('"')
        self._take("punct", expected, "[")
        items: list[OptionValue] = []
        while True:
            token = self._peek()
            if token is not None and token.text == "]":
                self.pos += 1
                return items
            items.append(self._value())
            token = self._peek()
            if token is not None and token.text == ",":
                self.pos += 1
            elif token is None or token.text != "]":
                self._take("punct", "',' or ']'", "]")
