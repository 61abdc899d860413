"""spidp: optimize robot programs as a transpiler (SPI-DP).

A program is parsed into an IR whose literals know their source spans, its parameters are
optimized through a differentiable shadow program, and the optimized numbers are spliced back
into the original text.
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("spidp")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+local"

from spidp.plugins.hookspecs import hookimpl  # noqa: E402  (the one import plugin authors need)

__all__ = ["__version__", "hookimpl"]
