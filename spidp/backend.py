"""Write results back into the original program text, changing only what has to change.

Every change is an ``Edit``: a span of the original text and its replacement. ``splice``
applies edits and copies every other byte as it was, so a program whose values did not change
comes out byte for byte identical. ``emit`` turns new parameter values into one edit per
changed numeric literal; ``replace_block`` maintains a block of generated code between
marker comments, so that running the transpiler on its own output replaces the block.
"""
from __future__ import annotations

import bisect
import math
import re
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

from . import ir
from .diagnostics import ConfigError, SpidpError
from .numfmt import format_like
from .source import SourceText, Span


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


# ---------------------------------------------------------------- parameter values
def value_edits(params: Sequence[Any], new_values: Mapping[str, Any]) -> list[Edit]:
    """One edit per numeric literal whose value differs from the new value of its parameter.

    ``params`` are ``spidp.params.Parameter`` objects; a new value is a number for a
    parameter with one literal, or a (nested) list with one number per literal.
    """
    by_name = {p.name: p for p in params}
    edits: list[Edit] = []
    for name, new_value in new_values.items():
        param = by_name.get(name)
        if param is None:
            raise ConfigError(f"unknown parameter {name!r}",
                              notes=[_known_names(by_name)])
        if not param.free:
            raise ConfigError(f"parameter {name!r} is fixed ({param.reason}); it cannot be changed")
        literals: list[ir.Number] = list(param.literals)
        values = _flatten(new_value)
        if len(values) != len(literals):
            raise ConfigError(f"parameter {name!r} has {len(literals)} number(s), "
                              f"got {len(values)} new value(s)")
        for literal, value in zip(literals, values):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ConfigError(f"parameter {name!r}: new value {value!r} is not a number")
            if not math.isfinite(value):
                raise ConfigError(f"parameter {name!r}: new value {value!r} is not finite")
            if value == literal.value:
                continue  # unchanged: keep the original bytes
            text = format_like(literal.text, value, is_int=_is_int_slot(param, literal))
            if text != literal.text:
                edits.append(Edit(literal.span, text))
    return edits


def emit(program: ir.Program, new_values: Mapping[str, Any], params: Sequence[Any]) -> str:
    """The program's text with the new parameter values spliced in; all other bytes unchanged."""
    return splice(program.source.text, value_edits(params, new_values))


def _is_int_slot(param: Any, literal: ir.Number) -> bool:
    """An integer slot is one whose parameter kind says so (a pin number, a servo gain)."""
    return str(getattr(param, "kind", "")).lower() in {"int", "integer", "count", "index"}


def _flatten(value: Any) -> list[Any]:
    if isinstance(value, (list, tuple)):
        return [item for sub in value for item in _flatten(sub)]
    return [value]


def _known_names(by_name: Mapping[str, Any]) -> str:
    names = sorted(by_name)
    shown = ", ".join(names[:20]) + (", ..." if len(names) > 20 else "")
    return f"known parameters: {shown}" if names else "the program has no parameters"


# ---------------------------------------------------------------- generated blocks
MARKER_CHARS = r"[A-Za-z0-9_.:\[\]-]+"   # plan:movej[2]


def begin_marker(marker: str, comment: str = "#") -> str:
    return f"{comment} >>> spidp:{marker} (generated; do not edit)"


def end_marker(marker: str, comment: str = "#") -> str:
    return f"{comment} <<< spidp:{marker}"


def replace_block(text: str, marker: str, body: str, *, before: int | None = None,
                  comment: str = "#") -> str:
    """``text`` with the generated block ``marker`` holding ``body``.

    An existing block is replaced in place (its indentation is kept); otherwise a new block is
    inserted before the line containing offset ``before`` (indented like that line), or
    appended at the end. The file's newline style (LF or CRLF) is used for every new line.
    """
    if not re.fullmatch(MARKER_CHARS, marker):
        raise ValueError(f"bad block marker {marker!r}: use letters, digits and _.:-[]")
    newline = _newline_style(text)
    begins = _marker_lines(text, begin_marker(marker, comment))
    ends = _marker_lines(text, end_marker(marker, comment))
    if len(begins) > 1:
        raise _block_error(text, f"generated block {marker!r} appears more than once", begins[1][0])
    if begins:
        start, begin_end, indent = begins[0]
        closing = [e for e in ends if e[0] >= begin_end]
        if not closing:
            raise _block_error(text, f"generated block {marker!r} is not closed by "
                                     f"{end_marker(marker, comment)!r}", start)
        end_start, end_end, _ = closing[0]
        block = _render_block(marker, body, indent, newline, comment)
        return text[:start] + block + text[end_end:]
    if ends:
        raise _block_error(text, f"end marker of generated block {marker!r} without its begin "
                                 f"marker", ends[0][0])
    if before is None:
        tail = "" if text == "" or text.endswith(("\n", "\r")) else newline
        return text + tail + _render_block(marker, body, "", newline, comment) + newline
    line_start = text.rfind("\n", 0, before) + 1
    indent = re.match(r"[ \t]*", text[line_start:]).group(0)
    block = _render_block(marker, body, indent, newline, comment) + newline
    return text[:line_start] + block + text[line_start:]


def _newline_style(text: str) -> str:
    crlf = text.count("\r\n")
    return "\r\n" if crlf and crlf >= text.count("\n") - crlf else "\n"


def _marker_lines(text: str, marker_text: str) -> list[tuple[int, int, str]]:
    """(start of the marker line, end of the marker text, indentation) for each occurrence."""
    pattern = re.compile(r"^([ \t]*)" + re.escape(marker_text) + r"[ \t]*(?=\r?$)", re.M)
    return [(m.start(), m.end(), m.group(1)) for m in pattern.finditer(text)]


def _render_block(marker: str, body: str, indent: str, newline: str, comment: str) -> str:
    lines = [indent + begin_marker(marker, comment)]
    lines += [indent + line if line.strip() else "" for line in body.splitlines()]
    lines.append(indent + end_marker(marker, comment))
    return newline.join(lines)


def _block_error(text: str, message: str, offset: int) -> SpidpError:
    source = SourceText(text)
    return SpidpError(message, source=source, span=Span(offset, offset))


def generated_spans(text: str, comment: str = "#") -> list[tuple[int, int]]:
    """(start, end) offsets of every closed generated block in ``text``, marker lines included.

    A block runs from its begin marker line (any marker name, any text after the name, so a
    block edited by hand still counts) to the first end marker with the same name; an unclosed
    begin marker spans nothing (``replace_block`` reports it). Everything inside is spidp's own
    output: the parameter finder and the shadow program ignore it, so a re-run sees the
    program as it was before the block was added."""
    c = re.escape(comment)
    begin = re.compile(r"^[ \t]*" + c + r" >>> spidp:(" + MARKER_CHARS + r")", re.M)
    spans = []
    pos = 0
    while True:
        m = begin.search(text, pos)
        if m is None:
            return spans
        end = re.compile(r"^[ \t]*" + c + r" <<< spidp:" + re.escape(m.group(1)) + r"[ \t]*(?=\r?$)", re.M)
        e = end.search(text, m.end())
        if e is None:
            pos = m.end()
            continue
        spans.append((m.start(), e.end()))
        pos = e.end()


class GeneratedRegions:
    """Membership test for offsets inside generated blocks (``generated_spans``)."""

    def __init__(self, text: str, comment: str = "#") -> None:
        self.spans = generated_spans(text, comment)
        self._starts = [s for s, _ in self.spans]

    def __bool__(self) -> bool:
        return bool(self.spans)

    def contains(self, offset: int) -> bool:
        i = bisect.bisect_right(self._starts, offset) - 1
        return i >= 0 and offset < self.spans[i][1]


def generated_regions(program: ir.Program) -> GeneratedRegions:
    """The generated blocks of a parsed program (cached on the program object)."""
    cached = getattr(program, "_spidp_generated", None)
    if cached is None or cached[0] is not program.source.text:
        cached = (program.source.text, GeneratedRegions(program.source.text))
        try:
            object.__setattr__(program, "_spidp_generated", cached)
        except (AttributeError, TypeError):
            return cached[1]
    return cached[1]
