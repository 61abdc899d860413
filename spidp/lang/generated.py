"""Generated blocks: the parts of a program text that spidp itself wrote.

A generated block is a run of lines between two marker comments::

    # >>> spidp:plan:movej[2] (generated; do not edit)
    movej([...], a=1.4, v=1.05, r=0.01)
    # <<< spidp:plan:movej[2]

They belong to the source layer: the parameter finder, the shadow program and the executors
skip or read them through ``Program.generated`` (``spidp.lang.ir``), and the emitter replaces
them (``spidp.emit.blocks``), so a re-run on spidp's own output sees the program as it was
before the blocks were added. A damaged block (a marker missing, doubled or nested) is an error
at its line: guessing where it ends could optimize generated lines as if they were the user's.
"""
from __future__ import annotations

import bisect
import re
from dataclasses import dataclass

from spidp.lang.diagnostics import ParseError
from spidp.lang.source import SourceText, Span

MARKER_CHARS = r"[A-Za-z0-9_.:\[\]-]+"   # plan:movej[2]
_END_TAIL = re.compile(r"[ \t]*(?=\r?$)", re.M)


def begin_marker(marker: str, comment: str = "#") -> str:
    return f"{comment} >>> spidp:{marker} (generated; do not edit)"


def end_marker(marker: str, comment: str = "#") -> str:
    return f"{comment} <<< spidp:{marker}"


def check_marker(marker: str) -> None:
    if not re.fullmatch(MARKER_CHARS, marker):
        raise ValueError(f"bad block marker {marker!r}: use letters, digits and _.:-[]")


@dataclass(frozen=True)
class GeneratedBlock:
    """One closed block: ``span`` runs from the start of its begin-marker line to the end of
    its end-marker text (the line break after it is not part of the block)."""

    marker: str
    span: Span
    indent: str


class GeneratedRegions:
    """The generated blocks of one text, with a membership test for offsets."""

    def __init__(self, blocks: list[GeneratedBlock]) -> None:
        self.blocks = blocks
        self._starts = [b.span.start for b in blocks]

    def __bool__(self) -> bool:
        return bool(self.blocks)

    def __iter__(self):
        return iter(self.blocks)

    @property
    def spans(self) -> list[tuple[int, int]]:
        return [(b.span.start, b.span.end) for b in self.blocks]

    def contains(self, offset: int) -> bool:
        i = bisect.bisect_right(self._starts, offset) - 1
        return i >= 0 and offset < self.blocks[i].span.end

    def find(self, marker: str) -> GeneratedBlock | None:
        return next((b for b in self.blocks if b.marker == marker), None)


def scan_blocks(source: SourceText, comment: str = "#") -> GeneratedRegions:
    """Every generated block of ``source``; a damaged one raises ``ParseError`` at its line.

    A begin marker matches with any text after the marker name (a block edited by hand still
    counts); its block ends at the next end marker of the same name. Errors: a begin marker
    without its end, an end marker without its begin, a block inside another block, and the
    same marker twice."""
    c = re.escape(comment)
    pattern = re.compile(r"^([ \t]*)" + c + r" (>>>|<<<) spidp:(" + MARKER_CHARS + r")", re.M)
    text = source.text
    blocks: list[GeneratedBlock] = []
    open_block: tuple[str, int, str] | None = None
    seen: dict[str, int] = {}

    def fail(message: str, at: int) -> ParseError:
        return ParseError(message, source=source, span=Span(at, at),
                          notes=["generated blocks are written by spidp; delete the whole block "
                                 "(both marker lines and everything between) to have it written anew"])

    for m in pattern.finditer(text):
        indent, kind, marker = m.group(1), m.group(2), m.group(3)
        at = m.start() + len(indent)
        if kind == ">>>":
            if open_block is not None:
                raise fail(f"generated block {open_block[0]!r} is not closed by "
                           f"{end_marker(open_block[0], comment)!r} before the next block begins", open_block[1])
            if marker in seen:
                raise fail(f"generated block {marker!r} appears more than once "
                           f"(also at line {source.line_col(seen[marker])[0]})", at)
            open_block = (marker, at, indent)
            seen[marker] = at
            continue
        tail = _END_TAIL.match(text, m.end())
        if tail is None:
            continue  # "<<< spidp:name" followed by more text is not an end marker
        if open_block is None or open_block[0] != marker:
            if open_block is not None:
                raise fail(f"generated block {open_block[0]!r} is not closed by "
                           f"{end_marker(open_block[0], comment)!r}", open_block[1])
            raise fail(f"end marker of generated block {marker!r} without its begin marker", at)
        line_start = open_block[1] - len(open_block[2])
        blocks.append(GeneratedBlock(marker, Span(line_start, tail.end()), open_block[2]))
        open_block = None
    if open_block is not None:
        raise fail(f"generated block {open_block[0]!r} is not closed by "
                   f"{end_marker(open_block[0], comment)!r}", open_block[1])
    return GeneratedRegions(blocks)


def generated_spans(text: str, comment: str = "#") -> list[tuple[int, int]]:
    """(start, end) of every generated block of ``text`` (``scan_blocks``)."""
    return scan_blocks(SourceText(text), comment).spans
