"""User-facing errors: every one names where it happened and maps to an exit code.

A ``SpidpError`` with a location renders as ``file:line:col: error: message``, then the source
line and a caret under the column, then optional notes (for example what was expected).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from spidp.lang.source import SourceText, Span

EXIT_INPUT = 2      # usage and input errors: syntax, unknown frontend, bad annotation/config
EXIT_INFEASIBLE = 3  # the problem cannot be solved as posed: start in collision, bounds, planner
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT), as shells report it


@dataclass
class SpidpError(Exception):
    """An error the user can act on. ``span`` (with ``source``) points at the culprit."""

    message: str
    source: SourceText | None = None
    span: Span | None = None
    notes: list[str] = field(default_factory=list)
    exit_code: int = EXIT_INPUT
    path: str | None = None

    def __post_init__(self) -> None:
        super().__init__(self.message)

    def __str__(self) -> str:
        return self.render()

    def render(self) -> str:
        lines: list[str] = []
        if self.source is not None and self.span is not None:
            line, col = self.source.line_col(self.span.start)
            lines.append(f"{self.source.name}:{line}:{col}: error: {self.message}")
            text = self.source.line_text(line)
            lines.append(text.replace("\t", " "))
            width = max(1, min(self.span.end, self.span.start + len(text) - col + 1) - self.span.start)
            lines.append(" " * (col - 1) + "^" + "~" * (width - 1))
        elif self.path or (self.source is not None):
            lines.append(f"{self.path or self.source.name}: error: {self.message}")
        else:
            lines.append(f"error: {self.message}")
        lines.extend(f"note: {n}" for n in self.notes)
        return "\n".join(lines)


class ParseError(SpidpError):
    """The source text does not parse in its language."""


class ConfigError(SpidpError):
    """A config file, annotation or command-line option is wrong."""


class InfeasibleError(SpidpError):
    """The optimization problem cannot be set up or solved as given."""

    def __init__(self, message: str, **kw) -> None:
        kw.setdefault("exit_code", EXIT_INFEASIBLE)
        super().__init__(message, **kw)
