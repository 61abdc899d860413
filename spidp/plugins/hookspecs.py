"""The hooks a spidp plugin can implement (pluggy project name ``"spidp"``).

A plugin is a module or object with functions marked ``@spidp.hookimpl`` whose names match
the hooks below. Built-in frontends are plugins registered the same way as third-party ones.
Registration is callback style: spidp passes a ``register`` function and the plugin calls it
once per thing it provides.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Protocol, Sequence

import pluggy

from spidp.lang import ir

if TYPE_CHECKING:
    from spidp.shadow.objectives import Objective
    from spidp.shadow.skill import ShadowSkill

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


class RegisterSkill(Protocol):
    def __call__(self, skill: "ShadowSkill") -> None: ...


class RegisterObjective(Protocol):
    def __call__(self, name: str, objective: "Objective", description: str) -> None: ...


@hookspec
def spidp_register_skills(register: RegisterSkill) -> None:
    """Register shadow skills.

    Call ``register(skill)`` once per ``spidp.skill.ShadowSkill`` instance. The skill handles
    the statement names in ``skill.names``; its typed parameters are the slots of
    ``skill.signatures`` (``spidp.signatures.Signature``), which are added to the signature
    table so that the parameter finder knows which arguments of those calls may be optimized.
    ``skill.bounds`` gives default bounds per slot. A statement name may be handled by one
    skill only; registering a second one is an error naming both plugins.
    """


@hookspec
def spidp_register_objectives(register: RegisterObjective) -> None:
    """Register task objectives.

    Call ``register(name, objective, description)`` once per objective. ``objective(traj, ctx)``
    takes the predicted ``spidp.shadow.ProgramTrajectory`` and the ``spidp.skill.SkillContext``
    and returns a differentiable loss per start, shape (K,). Users weight objectives by name:
    ``--objective NAME=WEIGHT``.
    """
