"""Span edits on a source text: the one place where new text is written into a program.

Every change is an ``Edit``: a span of the original text and its replacement (an empty span
inserts). ``splice`` applies edits and copies every other byte as it was, so a program without
edits comes out byte for byte identical. Value changes (``spidp.emit.values``) and generated
blocks (``spidp.emit.blocks``) are both edits on the original text, applied by one splice.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

from spidp.lang.diagnostics import SpidpError
from spidp.lang.source import SourceText, Span


@dataclass(frozen=True)
class Edit:
    """Replace ``span`` of the original text by ``text`` (an empty span inserts)."""

    span: Span
    text: str


class EditConflictError(SpidpError):
    """Two edits want the same bytes; applying both would depend on their order."""


def splice(text: str, edits: Iterable[Edit]) -> str:
    """``text`` with every edit applied; the edits may come in any order but must not overlap."""
    ordered = sorted(edits, key=lambda e: (e.span.start, e.span.end))
    if not ordered:
        return text
    for before, after in zip(ordered, ordered[1:]):
        same_insertion_point = before.span == after.span
        if before.span.end > after.span.start or same_insertion_point:
            source = SourceText(text)
            raise EditConflictError(
                f"edits overlap: {_where(source, before.span)} and {_where(source, after.span)}",
                source=source, span=after.span)
    if ordered[-1].span.end > len(text):
        raise EditConflictError(f"edit {ordered[-1].span.start}..{ordered[-1].span.end} lies beyond "
                                f"the end of the text ({len(text)} characters)")
    pieces: list[str] = []
    pos = 0
    for edit in ordered:
        pieces.append(text[pos:edit.span.start])
        pieces.append(edit.text)
        pos = edit.span.end
    pieces.append(text[pos:])
    return "".join(pieces)


def _where(source: SourceText, span: Span) -> str:
    line, col = source.line_col(span.start)
    return f"{line}:{col} ({source.snippet(span)!r})"


