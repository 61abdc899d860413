"""The plugin API for errors (stable path): what a frontend raises on bad input and what a skill
raises on a bad task or an impossible target. Each renders as ``file:line:col: error: message``
with the source line and a caret, and maps to the CLI's exit code (2 input, 3 infeasible).
The implementation lives in ``spidp.lang.diagnostics``."""
from spidp.lang.diagnostics import (  # noqa: F401
    EXIT_INFEASIBLE, EXIT_INPUT, ConfigError, InfeasibleError, Note, ParseError, SpidpError)

__all__ = ["EXIT_INFEASIBLE", "EXIT_INPUT", "ConfigError", "InfeasibleError", "Note", "ParseError", "SpidpError"]
