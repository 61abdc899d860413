"""spidp's version: its one home (``pyproject.toml`` reads it here at build time, as
``[tool.setuptools.dynamic]``; ``spidp.__version__``, the CLI's ``--version`` and
``--list-plugins`` read it here). A literal, not ``importlib.metadata``, so that ``--version``
and ``--help`` start without importing the metadata machinery (~45 ms, issue 17)."""

__version__ = "0.1.0"
