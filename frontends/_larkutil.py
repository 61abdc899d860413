"""Shared Lark helpers for the frontends: loading a packaged grammar and turning Lark's
exceptions into spidp ``ParseError``s that point at the offending text.

The API is small on purpose:

- ``load_grammar(filename)``: the text of ``spidp/grammars/<filename>``;
- ``parser_cache(filename)``: where Lark keeps the analysed grammar between runs (building the
  LALR tables is most of the time of a short run);
- ``terminal_names(lark, overrides)``: a map from Lark terminal names (``RPAR``, ``__ANON_3``)
  to what a user reads (``')'``, ``a name``);
- ``to_parse_error(exc, source, names, block_openers)``: the ``ParseError`` for a Lark
  ``UnexpectedInput``, with its span, a message in plain words such as ``unexpected 'end'`` and
  a note ``expected one of: ...``; at end of file it also names the innermost open block;
- ``unclosed_bracket(exc, source, names)``: for a bracket left open (``movej([...], v=1`` and
  the next line), the error at the ``(`` that is not closed with a note where the ``)`` was
  expected, instead of an "unexpected name" on the next line; also a ``)`` that closes nothing.
"""
from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import Iterable, Mapping

from lark import Lark, Token
from lark.exceptions import UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, UnexpectedToken
from lark.lexer import PatternStr

from spidp.diagnostics import Note, ParseError
from spidp.ir import SourceText, Span

_MAX_SHOWN = 30  # characters of an offending token quoted in a message
_MAX_EXPECTED = 10  # alternatives listed in an "expected one of" note
_CLOSER = {"(": ")", "[": "]", "p[": "]"}


def load_grammar(filename: str) -> str:
    """Read a grammar shipped as package data in ``spidp.grammars``."""
    return resources.files("spidp.grammars").joinpath(filename).read_text(encoding="utf-8")


def parser_cache(filename: str) -> str | bool:
    """A cache file for Lark's ``cache=`` option (``$SPIDP_CACHE_DIR/lark`` or
    ``~/.cache/spidp/lark``); Lark checks the grammar's hash in it and rebuilds a stale one.
    ``False`` (no cache) when that folder cannot be made."""
    env = os.environ.get("SPIDP_CACHE_DIR")
    folder = (Path(env) if env else Path.home() / ".cache" / "spidp") / "lark"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return str(folder / f"{filename}.cache")


def terminal_names(lark: Lark, overrides: Mapping[str, str]) -> dict[str, str]:
    """Friendly names for every terminal: ``overrides`` first, then the quoted literal of
    string terminals (``'end'``, ``')'``), else the terminal name in lower case."""
    names: dict[str, str] = {"$END": "end of file"}
    for term in lark.terminals:
        if term.name in overrides:
            names[term.name] = overrides[term.name]
        elif isinstance(term.pattern, PatternStr):
            names[term.name] = f"'{term.pattern.value}'"
        else:
            names[term.name] = term.name.lower()
    return names


def _quote(text: str) -> str:
    text = text if len(text) <= _MAX_SHOWN else text[:_MAX_SHOWN] + "..."
    return "'" + text.replace("\n", "\\n").replace("\r", "\\r") + "'"


def _expected_note(expected: Iterable[str], names: Mapping[str, str]) -> list[str]:
    shown = sorted({names.get(t, t.lower()) for t in expected}, key=lambda w: (w.startswith("'"), w))
    if not shown:
        return []
    if len(shown) == 1:
        return [f"expected {shown[0]}"]
    if len(shown) > _MAX_EXPECTED:
        statement = "'end'" in shown or "'def'" in shown
        head = "a statement" + (" or 'end'" if "'end'" in shown else "") if statement else ""
        if head:
            return [f"expected {head}"]
        shown = shown[:_MAX_EXPECTED] + ["..."]
    return [f"expected one of: {', '.join(shown)}"]


def _open_brackets(exc: UnexpectedInput) -> list[Token]:
    """The brackets the parser has shifted and not yet closed, outermost first."""
    stack = getattr(getattr(exc, "state", None), "value_stack", None) or []
    opened: list[Token] = []
    for item in stack:
        if isinstance(item, Token) and str(item) in _CLOSER:
            opened.append(item)
        elif isinstance(item, Token) and str(item) in (")", "]") and opened:
            opened.pop()
    return opened


def unclosed_bracket(exc: UnexpectedInput, source: SourceText, names: Mapping[str, str],
                     describe) -> ParseError | None:
    """A missing or stray bracket in plain words, or None when the error is not about one.

    A bracket that is still open where the parser needs its closer, at the end of the file or
    on a later line (the next statement), is reported at the bracket itself, with a note where
    the closer was expected; a closer with no bracket open says so. ``describe(token)`` names
    the token where the parser stopped (``name 'movel'``)."""
    if not isinstance(exc, UnexpectedToken):
        return None
    tok = exc.token
    opened = _open_brackets(exc)
    expected = {names.get(t, t) for t in (exc.accepts or exc.expected)}
    if opened:
        bracket = opened[-1]
        closer = _CLOSER[str(bracket)]
        later = tok.type == "$END" or source.line_col(tok.start_pos)[0] > source.line_col(bracket.start_pos)[0]
        if f"'{closer}'" in expected and later:
            line, col = source.line_col(bracket.start_pos)
            last = len(source.text.rstrip())
            at = Span(last, last) if tok.type == "$END" else Span(tok.start_pos, tok.end_pos)
            where = "the end of the file" if tok.type == "$END" else describe(tok)
            return ParseError(f"'{bracket}' is not closed: a '{closer}' is missing",
                              source=source, span=Span(bracket.start_pos, bracket.end_pos),
                              notes=[Note(f"'{closer}' expected before {where}", source, at)])
    if str(tok) in (")", "]") and not opened:
        return ParseError(f"unmatched '{tok}': no bracket is open here", source=source,
                          span=Span(tok.start_pos, tok.end_pos), notes=["delete it, or open the bracket it closes"])
    return None


def describe_token(token: Token, names: Mapping[str, str]) -> str:
    """A token in words: ``name 'movel'``, ``number 3``, ``'end'``."""
    kind = names.get(token.type, "")
    if kind.startswith("'") or not kind:
        return _quote(str(token))
    kind = kind.split(" ", 1)[1] if kind.startswith(("a ", "an ")) else kind
    return f"{kind} {_quote(str(token))}"


def _open_block(exc: UnexpectedToken, source: SourceText,
                block_openers: Mapping[str, str]) -> str | None:
    """Describe the innermost block still open when the parser stopped, if any."""
    state = getattr(exc, "state", None)
    stack = getattr(state, "value_stack", None) or []
    for item in reversed(stack):
        if isinstance(item, Token) and item.type in block_openers:
            line, col = source.line_col(item.start_pos)
            return f"the {block_openers[item.type]} opened at line {line}, column {col} is not closed"
    return None


def to_parse_error(exc: UnexpectedInput, source: SourceText, names: Mapping[str, str],
                   block_openers: Mapping[str, str] | None = None) -> ParseError:
    """The ``ParseError`` for a Lark error. ``block_openers`` maps the terminal types that
    open a block (``DEF``, ``WHILE``) to a description used when the file ends inside it."""
    end = len(source.text)
    if isinstance(exc, UnexpectedCharacters):
        pos = exc.pos_in_stream
        char = source.text[pos] if pos < end else ""
        return ParseError(f"unexpected character {_quote(char)}", source=source,
                          span=Span(pos, min(pos + 1, end)),
                          notes=_expected_note(exc.allowed or (), names))
    bracket = unclosed_bracket(exc, source, names, lambda t: describe_token(t, names))
    if bracket is not None:
        return bracket
    if isinstance(exc, UnexpectedToken):
        tok = exc.token
        expected = exc.accepts or exc.expected
        if tok.type == "$END":
            notes = _expected_note(expected, names)
            where = _open_block(exc, source, block_openers or {})
            if where:
                notes.insert(0, where)
            return ParseError("unexpected end of file", source=source, span=Span(end, end),
                              notes=notes)
        return ParseError(f"unexpected {describe_token(tok, names)}", source=source,
                          span=Span(tok.start_pos, tok.end_pos),
                          notes=_expected_note(expected, names))
    if isinstance(exc, UnexpectedEOF):
        return ParseError("unexpected end of file", source=source, span=Span(end, end),
                          notes=_expected_note(exc.expected, names))
    return ParseError(f"syntax error: {exc}", source=source, span=Span(0, 0))
