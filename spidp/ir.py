"""The plugin API for frontends (stable path): the program IR a ``parse`` function returns, and
the ``SourceText`` / ``Span`` every node's place is given in. The implementation lives in
``spidp.lang.ir`` and ``spidp.lang.source``."""
from spidp.lang.ir import *  # noqa: F401,F403
from spidp.lang.ir import __all__ as _IR_NAMES
from spidp.lang.source import SourceText, Span  # noqa: F401

__all__ = [*_IR_NAMES, "SourceText", "Span"]
