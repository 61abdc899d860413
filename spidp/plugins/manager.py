"""The plugin manager and the registries filled through its hooks.

Built-in plugins are registered first, then third-party plugins from the entry-point group
``spidp`` (unless ``SPIDP_DISABLE_PLUGIN_AUTOLOAD`` is set to a non-empty value, which keeps
test runs and bug reports independent of what else is installed).
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import pluggy

from spidp.lang.diagnostics import ConfigError, SpidpError
from spidp.params.signatures import default_table
from spidp.plugins import builtin_frontends, builtin_objectives, hookspecs
from spidp.plugins.hookspecs import ParseFunction
from spidp.shadow.skill import ShadowSkill
from spidp.skills import builtin as builtin_skills
from spidp.version import __version__

AUTOLOAD_ENV = "SPIDP_DISABLE_PLUGIN_AUTOLOAD"


def _default_plugins() -> tuple:
    return (builtin_frontends, builtin_skills, builtin_objectives)


class PluginError(SpidpError):
    """A plugin could not be loaded or registered something invalid."""


@dataclass(frozen=True)
class Frontend:
    """A source language: how to parse it and which file extensions it claims."""

    name: str
    parse: ParseFunction
    extensions: tuple[str, ...]
    description: str
    plugin: str


@functools.cache
def get_plugin_manager() -> pluggy.PluginManager:
    """The process-wide plugin manager (built once; ``get_plugin_manager.cache_clear()``
    rebuilds it, e.g. after changing the environment in a test)."""
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    for plugin in _default_plugins():
        name = plugin.__name__
        pm.register(plugin, name=name if name.startswith("spidp.") else f"spidp.{name}")
    if not os.environ.get(AUTOLOAD_ENV):
        try:
            pm.load_setuptools_entrypoints(hookspecs.PROJECT)
        except Exception as exc:  # a broken third-party plugin must not crash with a traceback
            raise PluginError(f"cannot load a plugin from entry-point group "
                              f"{hookspecs.PROJECT!r}: {type(exc).__name__}: {exc}",
                              notes=[f"set {AUTOLOAD_ENV}=1 to start without third-party plugins"]
                              ) from exc
    return pm


def frontends(pm: pluggy.PluginManager | None = None) -> dict[str, Frontend]:
    """Every registered frontend by name, in registration order (built-ins first)."""
    pm = pm or get_plugin_manager()
    found: dict[str, Frontend] = {}
    # Each implementation is called on its own so that errors can name the plugin.
    for impl in pm.hook.spidp_register_frontends.get_hookimpls():
        if impl.hookwrapper or impl.wrapper:
            continue
        plugin_name = impl.plugin_name

        def register(name: str, parse: ParseFunction, extensions: Sequence[str],
                     description: str, _plugin: str = plugin_name) -> None:
            frontend = _checked_frontend(name, parse, extensions, description, _plugin)
            if name in found:
                raise PluginError(f"frontend {name!r} registered twice "
                                  f"(by {found[name].plugin} and by {_plugin})")
            found[name] = frontend

        impl.function(register=register)
    return found


def _checked_frontend(name: str, parse: ParseFunction, extensions: Sequence[str],
                      description: str, plugin: str) -> Frontend:
    if not isinstance(name, str) or not name or not name.replace("-", "_").isidentifier():
        raise PluginError(f"plugin {plugin} registered a frontend with a bad name {name!r}")
    if not callable(parse):
        raise PluginError(f"plugin {plugin}: frontend {name!r} has no callable parse function")
    if isinstance(extensions, str):
        extensions = (extensions,)
    exts = tuple(extensions)
    bad = [e for e in exts if not (isinstance(e, str) and e.startswith(".") and len(e) > 1)]
    if bad:
        raise PluginError(f"plugin {plugin}: frontend {name!r} has bad extensions {bad!r} "
                          f"(write them with the dot, e.g. '.script')")
    return Frontend(name, parse, tuple(e.lower() for e in exts), str(description), plugin)


def frontend_for(path: str | os.PathLike[str], name: str | None = None) -> Frontend:
    """The frontend named ``name`` (``--frontend``), or the one claiming the file's extension."""
    available = frontends()
    listing = ", ".join(sorted(available)) or "none"
    if name is not None:
        if name not in available:
            raise ConfigError(f"unknown frontend {name!r}", notes=[f"available frontends: {listing}"])
        return available[name]
    filename = Path(path).name.lower()
    suffix = Path(path).suffix.lower()
    claiming = [f for f in available.values() if any(filename.endswith(e) for e in f.extensions)]
    if len(claiming) == 1:
        return claiming[0]
    if not claiming:
        what = f"extension {suffix!r}" if suffix else "no extension"
        raise ConfigError(f"{path}: no frontend for files with {what}",
                          notes=[f"pass --frontend NAME (available frontends: {listing})"])
    names = ", ".join(f.name for f in claiming)
    raise ConfigError(f"{path}: extension {suffix!r} is claimed by several frontends ({names})",
                      notes=["pass --frontend NAME to choose one"])


def _each_impl(hook):
    """(plugin name, implementation function) of every plain implementation of a hook."""
    for impl in hook.get_hookimpls():
        if not (impl.hookwrapper or impl.wrapper):
            yield impl.plugin_name, impl.function


@dataclass(frozen=True)
class RegisteredSkill:
    skill: object       # spidp.skill.ShadowSkill
    plugin: str


def skills(pm: pluggy.PluginManager | None = None) -> dict[str, RegisteredSkill]:
    """Every registered shadow skill by the statement name it handles."""
    pm = pm or get_plugin_manager()
    found: dict[str, RegisteredSkill] = {}
    for plugin_name, function in _each_impl(pm.hook.spidp_register_skills):
        def register(skill, _plugin: str = plugin_name) -> None:
            names = _checked_skill_names(skill, _plugin)
            for name in names:
                if name in found:
                    raise PluginError(f"skill {name!r} registered twice "
                                      f"(by {found[name].plugin} and by {_plugin})")
                found[name] = RegisteredSkill(skill, _plugin)
        function(register=register)
    return found


def _checked_skill_names(skill, plugin: str) -> tuple[str, ...]:
    """The statement names of a registered skill: those of its signatures. A skill without
    signatures, or whose ``names`` disagree with its signatures, is refused: its calls would
    silently run as opaque steps."""
    if not isinstance(skill, ShadowSkill):
        raise PluginError(f"plugin {plugin} registered {skill!r}, which is not a ShadowSkill instance")
    names = skill.statement_names()
    label = f"{type(skill).__name__} of plugin {plugin}"
    if not names:
        raise PluginError(f"skill {label} has no signatures: give one spidp.signatures.Signature per "
                          f"statement it handles")
    if len(set(names)) != len(names):
        raise PluginError(f"skill {label} has two signatures of the same name: {', '.join(names)}")
    declared = tuple(skill.names)
    if declared and set(declared) != set(names):
        raise PluginError(f"skill {label}: names {declared} disagree with its signatures {names}",
                          notes=["leave names out (they are the signatures' names) or make them equal"])
    return names


@dataclass(frozen=True)
class RegisteredObjective:
    function: object    # (ProgramTrajectory, SkillContext) -> Tensor (K,)
    description: str
    plugin: str


def objectives(pm: pluggy.PluginManager | None = None) -> dict[str, RegisteredObjective]:
    """Every registered objective by name."""
    pm = pm or get_plugin_manager()
    found: dict[str, RegisteredObjective] = {}
    for plugin_name, function in _each_impl(pm.hook.spidp_register_objectives):
        def register(name: str, objective, description: str = "", _plugin: str = plugin_name) -> None:
            if not callable(objective) or not isinstance(name, str) or not name.isidentifier():
                raise PluginError(f"plugin {_plugin} registered a bad objective {name!r}")
            if name in found:
                raise PluginError(f"objective {name!r} registered twice (by {found[name].plugin} and by {_plugin})")
            found[name] = RegisteredObjective(objective, str(description), _plugin)
        function(register=register)
    return found


def signature_table(pm: pluggy.PluginManager | None = None):
    """The built-in signature table extended by the signatures of plugin skills."""
    table = default_table()
    for reg in skills(pm).values():
        for sig in reg.skill.signatures:
            if table.lookup(sig.name) is None:
                table.register(sig)
    return table


def plugin_listing(pm: pluggy.PluginManager | None = None) -> list[dict]:
    """Loaded plugins with their versions and what each provides (for ``--list-plugins``)."""
    pm = pm or get_plugin_manager()
    versions = {pm.get_name(plugin): (dist.project_name, dist.version)
                for plugin, dist in pm.list_plugin_distinfo()}
    rows: dict[str, dict] = {}
    for name, _plugin in pm.list_name_plugin():
        dist, version = versions.get(name, ("spidp", __version__))
        rows[name] = {"plugin": name, "distribution": dist, "version": version,
                      "frontends": [], "skills": [], "objectives": []}
    for fe in frontends(pm).values():
        rows[fe.plugin]["frontends"].append(fe.name)
    for name, reg in skills(pm).items():
        rows[reg.plugin]["skills"].append(name)
    for name, reg in objectives(pm).items():
        rows[reg.plugin]["objectives"].append(name)
    return list(rows.values())
