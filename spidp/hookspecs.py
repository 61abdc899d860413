"""The hooks a spidp plugin can implement (pluggy project name ``"spidp"``).

A plugin is a module or object with functions marked ``@spidp.hookimpl`` whose names match
the hooks below. Built-in frontends are plugins registered the same way as third-party ones.
Registration is callback style: spidp passes a ``register`` function and the plugin calls it
once per thing it provides.
"""
from __future__ import annotations

from typing import Callable, Protocol, Sequence

import pluggy

from . import ir

PROJECT = "spidp"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)

ParseFunction = Callable[[str, str], ir.Program]
"""``parse(text, name) -> Program``; raises ``spidp.diagnostics.ParseError`` on bad input."""


class RegisterFrontend(Protocol):
    def __call__(self, name: str, parse: ParseFunction, extensions: Sequence[str],
                 description: str) -> None: ...


@hookspec
def spidp_register_frontends(register: RegisterFrontend) -> None:
    """Register source-language frontends.

    Call ``register(name, parse, extensions, description)`` once per language:

    - ``name``: what users pass to ``--frontend`` (lower case, e.g. ``"urscript"``);
    - ``parse``: ``parse(text, name) -> spidp.ir.Program``; ``text`` is the whole file and
      ``name`` the path used in error messages. Every literal must carry its exact span, and
      bad input must raise ``spidp.diagnostics.ParseError`` pointing at the culprit;
    - ``extensions``: file suffixes with the dot (``(".script", ".urscript")``) used to pick
      the frontend when ``--frontend`` is not given;
    - ``description``: one line shown in listings.

    A name may be registered only once; an extension claimed by two frontends makes files
    with that extension need ``--frontend``.
    """
