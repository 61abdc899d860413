"""Generated blocks as edits: a new block is an insertion, an existing one a replacement.

Both are ``spidp.lang.splice.Edit`` objects on the original text, so value changes and blocks
go through the one ``splice`` together and every offset refers to the text as it was read. A
new block goes before the line holding a given offset, with that line's indentation; an existing
block of the same marker keeps its place and indentation. The file's newline style (LF or CRLF)
is used for every new line.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from spidp.lang.generated import GeneratedRegions, begin_marker, check_marker, end_marker, scan_blocks
from spidp.lang.source import SourceText, Span
from spidp.lang.splice import Edit, splice


@dataclass(frozen=True)
class Block:
    """A generated block to write: its marker, its body (lines without indentation) and the
    offset of the statement it belongs to (a new block goes before that statement's line)."""

    marker: str
    body: str
    before: int | None = None


def block_edits(text: str, blocks: list[Block], regions: GeneratedRegions | None = None,
                comment: str = "#") -> list[Edit]:
    """One edit per block (blocks inserted at the same line share one edit, in order)."""
    regions = scan_blocks(SourceText(text), comment) if regions is None else regions
    newline = newline_style(text)
    inserts: dict[int, list[str]] = {}
    edits = []
    for block in blocks:
        check_marker(block.marker)
        existing = regions.find(block.marker)
        if existing is not None:
            edits.append(Edit(existing.span, _render(block.marker, block.body, existing.indent, newline, comment)))
        elif block.before is None:
            tail = "" if text == "" or text.endswith(("\n", "\r")) else newline
            inserts.setdefault(len(text), []).append(
                tail + _render(block.marker, block.body, "", newline, comment) + newline)
        else:
            line_start = text.rfind("\n", 0, block.before) + 1
            indent = re.match(r"[ \t]*", text[line_start:]).group(0)
            inserts.setdefault(line_start, []).append(
                _render(block.marker, block.body, indent, newline, comment) + newline)
    edits += [Edit(Span(at, at), "".join(parts)) for at, parts in inserts.items()]
    return edits


def apply_blocks(text: str, blocks: list[Block], comment: str = "#") -> str:
    """``text`` with every block inserted or replaced (``block_edits``, then ``splice``)."""
    return splice(text, block_edits(text, blocks, comment=comment))


def replace_block(text: str, marker: str, body: str, *, before: int | None = None,
                  comment: str = "#") -> str:
    """``text`` with the generated block ``marker`` holding ``body``."""
    return apply_blocks(text, [Block(marker, body, before)], comment)


def newline_style(text: str) -> str:
    crlf = text.count("\r\n")
    return "\r\n" if crlf and crlf >= text.count("\n") - crlf else "\n"


def _render(marker: str, body: str, indent: str, newline: str, comment: str) -> str:
    lines = [indent + begin_marker(marker, comment)]
    lines += [indent + line if line.strip() else "" for line in body.splitlines()]
    lines.append(indent + end_marker(marker, comment))
    return newline.join(lines)
