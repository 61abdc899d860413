"""The TOML config file and its free/fixed settings (``spidp.params.find.apply_settings`` applies them).

A config lets a user optimize an exported program without editing it. Its ``[params."NAME"]``
tables are checked strictly (they decide what the optimizer may change); other top-level tables
(``[optimizer]``, ``[scene]``, ...) are kept as raw dicts for the code that reads them. Every
problem of a config is found in one pass (``spidp.lang.diagnostics.Problems``) and reported at
its line (``spidp.lang.tomlpos``). A ``NAME`` may be a pattern (``movel[*].v``, ``*.r``,
``Waypoint_*``; ``spidp.params.patterns``) that frees a whole class of parameters. Settings
from annotations are applied first, settings from the config afterwards, so the config wins for
every parameter it names; within a layer, patterns come before names, so a name wins over a
pattern that also matched it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spidp.lang.diagnostics import ConfigError, Note, Problems
from spidp.lang.source import SourceText, Span
from spidp.lang.tomlpos import TomlFile
from spidp.params.patterns import is_pattern
from spidp.params.schema import check_tables, nearest

PARAM_KEYS = ("free", "delta", "lower", "upper")


@dataclass
class ParamSetting:
    """One request to make a parameter free (with bounds) or fixed, and where it came from.

    ``delta`` gives symmetric bounds around the initial value; ``lower``/``upper`` absolute ones.
    A list of one number applies to every element of the parameter. A ``name`` with ``*`` is a
    pattern (``spidp.params.patterns``) that applies to every parameter that can be free and
    whose name or use (``movel[2].v``) it matches.
    """

    name: str
    free: bool
    origin: str              # "annotation at line 3", "config prog.toml", "--free"
    layer: str               # "annotation", "config" or "command line": later layers override earlier ones
    delta: list[float] | None = None
    lower: list[float] | None = None
    upper: list[float] | None = None
    source: SourceText | None = None
    span: Span | None = None

    @property
    def pattern(self) -> bool:
        return is_pattern(self.name)

    @property
    def has_bounds(self) -> bool:
        return self.delta is not None or self.lower is not None or self.upper is not None

    def error(self, cls: type, message: str, notes: list | None = None) -> Exception:
        return cls(message, source=self.source, span=self.span, notes=notes or [])


@dataclass
class Config:
    """A loaded config file: parameter settings plus every other top-level table, checked
    against ``spidp.params.schema`` and otherwise kept raw for the code that reads it."""

    path: str | None
    params: dict[str, ParamSetting] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    source: SourceText | None = None
    toml: TomlFile | None = field(default=None, repr=False)

    def error(self, message: str, *key: Any, notes: list | None = None, cls: type = ConfigError,
              value: bool = False):
        """An error at the key ``key`` (a path such as ``"objective", "sucess"``; at its value
        with ``value=True``)."""
        if self.toml is None:
            return cls(message, path=self.path, notes=notes or [])
        return self.toml.error(message, key, notes, cls=cls, value=value)

    def note(self, message: str, *key: Any):
        """A note at the key ``key`` (for an error reported elsewhere)."""
        return self.toml.note(message, key) if self.toml is not None else Note(message, path=self.path)

    def folder(self) -> Path:
        """The folder that the config's relative file names start from."""
        return Path(self.path).resolve().parent if self.path else Path.cwd()

    def settings(self) -> list[ParamSetting]:
        return list(self.params.values())

    def section(self, name: str) -> dict[str, Any]:
        """A top-level table such as ``optimizer``; empty when absent."""
        value = self.extra.get(name, {})
        if not isinstance(value, dict):
            raise ConfigError(f"[{name}] must be a table, got {type(value).__name__}", path=self.path)
        return value


def load_config(path: str | Path, problems: Problems | None = None) -> Config:
    """Read and check a config file. Every problem is a ConfigError at its line: raised together
    at the end, or kept in ``problems`` (the config then holds only what was well-formed)."""
    return _config(TomlFile.read(path, "config file"), problems)


def parse_config(text: str, name: str = "<config>", problems: Problems | None = None) -> Config:
    """Parse config text; ``name`` is the file name used in messages and reasons."""
    return _config(TomlFile.parse(text, name), problems)


def _config(doc: TomlFile, problems: Problems | None) -> Config:
    own = Problems() if problems is None else problems
    raw = dict(doc.data)
    check_tables(raw, doc, own)
    params = raw.pop("params", {})
    config = Config(doc.name, extra=raw, source=doc.source, toml=doc)
    for pname, entry in params.items():
        setting = own.attempt(_param_setting, pname, entry, doc)
        if setting is not None:
            config.params[pname] = setting
    if problems is None:
        own.raise_any()
    return config


def _param_setting(name: str, entry: Any, doc: TomlFile) -> ParamSetting:
    path = ("params", name)
    setting = ParamSetting(name, True, f"config {doc.name}", "config", source=doc.source, span=doc.span(path))

    def fail(message: str, key: str | None = None, notes: list[str] | None = None) -> ConfigError:
        return doc.error(f"[params.\"{name}\"]: {message}", path + ((key,) if key else ()), notes)

    if not isinstance(entry, dict):
        raise fail("must be a table with keys " + ", ".join(PARAM_KEYS))
    problems = Problems()
    for key in entry:
        if key not in PARAM_KEYS:
            problems.add(fail(f"unknown key {key!r}", key, [nearest(key, PARAM_KEYS)]))
    free = entry.get("free", True)
    if not isinstance(free, bool):
        problems.add(fail(f"'free' must be true or false, got {free!r}", "free"))
    else:
        setting.free = free
    for key in ("delta", "lower", "upper"):
        if key in entry:
            values = _numbers(entry[key])
            if values is None:
                problems.add(fail(f"'{key}' must be a number or a list of numbers, got {entry[key]!r}", key))
            elif key == "delta" and not all(math.isfinite(v) for v in values):
                problems.add(fail(f"'delta' must be finite, got {entry[key]!r}", key,
                                  ["for a one-sided or unbounded range give 'lower'/'upper' (inf is allowed there)"]))
            else:
                setattr(setting, key, values)
    has_bounds = setting.lower is not None or setting.upper is not None
    if setting.delta is not None and has_bounds:
        problems.add(fail("give either 'delta' or 'lower'/'upper', not both", "delta"))
    if free is False and (has_bounds or setting.delta is not None):
        problems.add(fail("bounds given for a parameter with free = false", "free"))
    problems.raise_any()
    return setting


def _numbers(value: Any) -> list[float] | None:
    items = value if isinstance(value, list) else [value]
    if not items or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
        return None
    if any(math.isnan(v) for v in items):
        return None
    return [float(v) for v in items]
