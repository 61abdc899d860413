"""spidp's version, from the installed distribution (its one home: ``spidp.__version__``, the
CLI's ``--version`` and ``--list-plugins`` read it here)."""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("spidp")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+local"
