"""Source text that round-trips byte for byte, with line/column lookup.

Files are decoded as UTF-8 with ``surrogateescape`` and without newline translation, so
``SourceText.read(p).encode() == p.read_bytes()`` for every file, valid UTF-8 or not.
"""
from __future__ import annotations

import bisect
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

_NEWLINE = re.compile("\n")
ENCODING = "utf-8"
ERRORS = "surrogateescape"


@dataclass(frozen=True)
class Span:
    """Half-open character range ``[start, end)`` into a source text."""

    start: int
    end: int

    def __post_init__(self) -> None:
        if not 0 <= self.start <= self.end:
            raise ValueError(f"bad span {self.start}..{self.end}")

    def overlaps(self, other: "Span") -> bool:
        return self.start < other.end and other.start < self.end

    def contains(self, other: "Span") -> bool:
        return self.start <= other.start and other.end <= self.end


@dataclass
class SourceText:
    """The text of one program file, plus the name it is reported under."""

    text: str
    name: str = "<string>"
    _line_starts: list[int] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self._line_starts = [0] + [m.end() for m in _NEWLINE.finditer(self.text)]

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> "SourceText":
        data = Path(path).read_bytes()
        return cls(data.decode(ENCODING, ERRORS), str(path))

    def encode(self) -> bytes:
        return self.text.encode(ENCODING, ERRORS)

    def line_col(self, offset: int) -> tuple[int, int]:
        """1-based line and column of a character offset."""
        line = bisect.bisect_right(self._line_starts, offset) - 1
        return line + 1, offset - self._line_starts[line] + 1

    def line_text(self, line: int) -> str:
        """The text of a 1-based line, without its line ending."""
        start = self._line_starts[line - 1]
        end = self._line_starts[line] if line < len(self._line_starts) else len(self.text)
        return self.text[start:end].rstrip("\r\n")

    def snippet(self, span: Span) -> str:
        return self.text[span.start:span.end]


def encode_text(text: str) -> bytes:
    return text.encode(ENCODING, ERRORS)
