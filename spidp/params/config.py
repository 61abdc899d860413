"""The TOML config file, and how free/fixed settings from any origin are applied to parameters.

A config lets a user optimize an exported program without editing it. Its ``[params."NAME"]``
tables are checked strictly (they decide what the optimizer may change); other top-level tables
(``[optimizer]``, ``[scene]``, ...) are kept as raw dicts for the code that reads them.
Settings from annotations are applied first, settings from the config afterwards, so the config
wins for every parameter it names.
"""
from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from spidp.lang.diagnostics import ConfigError, InfeasibleError
from spidp.lang.source import SourceText, Span

if TYPE_CHECKING:
    from spidp.params.find import Parameter

PARAM_KEYS = ("free", "delta", "lower", "upper")


@dataclass
class ParamSetting:
    """One request to make a parameter free (with bounds) or fixed, and where it came from.

    ``delta`` gives symmetric bounds around the initial value; ``lower``/``upper`` absolute ones.
    A list of one number applies to every element of the parameter.
    """

    name: str
    free: bool
    origin: str              # "annotation at line 3", "config prog.toml"
    layer: str               # "annotation" or "config": later layers override earlier ones
    delta: list[float] | None = None
    lower: list[float] | None = None
    upper: list[float] | None = None
    source: SourceText | None = None
    span: Span | None = None

    def error(self, cls: type, message: str, notes: list[str] | None = None) -> Exception:
        return cls(message, source=self.source, span=self.span, notes=notes or [])


@dataclass
class Config:
    """A loaded config file: parameter settings plus every other top-level table, checked
    against ``spidp.params.schema`` and otherwise kept raw for the code that reads it."""

    path: str | None
    params: dict[str, ParamSetting] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    source: SourceText | None = None

    def error(self, message: str, *key: str, notes: list[str] | None = None) -> ConfigError:
        """A ConfigError at the key ``key`` (a path such as ``"objective", "sucess"``)."""
        from spidp.params.schema import Where
        if self.source is None:
            return ConfigError(message, path=self.path, notes=notes or [])
        return Where(self.source).error(message, tuple(key), notes)

    def settings(self) -> list[ParamSetting]:
        return list(self.params.values())

    def section(self, name: str) -> dict[str, Any]:
        """A top-level table such as ``optimizer``; empty when absent."""
        value = self.extra.get(name, {})
        if not isinstance(value, dict):
            raise ConfigError(f"[{name}] must be a table, got {type(value).__name__}", path=self.path)
        return value


def load_config(path: str | Path) -> Config:
    """Read and check a config file; every problem is a ConfigError naming file and line."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config file: {exc.strerror or exc}", path=str(path)) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file is not UTF-8 (byte {exc.start})", path=str(path)) from None
    return parse_config(text, str(path))


def parse_config(text: str, name: str = "<config>") -> Config:
    """Parse config text; ``name`` is the file name used in messages and reasons."""
    source = SourceText(text, name)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _toml_error(exc, source) from None
    from spidp.params.schema import Where, check_tables
    check_tables(raw, Where(source))
    params = raw.pop("params", {})
    config = Config(name, extra=raw, source=source)
    for pname, entry in params.items():
        config.params[pname] = _param_setting(pname, entry, source)
    return config


def _param_setting(name: str, entry: Any, source: SourceText) -> ParamSetting:
    header = _find_header(source.text, name)
    setting = ParamSetting(name, True, f"config {source.name}", "config", source=source, span=header)

    def fail(message: str, key: str | None = None, notes: list[str] | None = None) -> ConfigError:
        span = _find_key(source.text, key, header.end) if key and header else header
        return ConfigError(f"[params.\"{name}\"]: {message}", source=source, span=span, notes=notes or [])

    if not isinstance(entry, dict):
        raise fail("must be a table with keys " + ", ".join(PARAM_KEYS))
    for key in entry:
        if key not in PARAM_KEYS:
            raise fail(f"unknown key {key!r}", key, [f"expected one of: {', '.join(PARAM_KEYS)}"])
    free = entry.get("free", True)
    if not isinstance(free, bool):
        raise fail(f"'free' must be true or false, got {free!r}", "free")
    setting.free = free
    for key in ("delta", "lower", "upper"):
        if key in entry:
            values = _numbers(entry[key])
            if values is None:
                raise fail(f"'{key}' must be a number or a list of numbers, got {entry[key]!r}", key)
            if key == "delta" and not all(math.isfinite(v) for v in values):
                raise fail(f"'delta' must be finite, got {entry[key]!r}", key,
                           ["for a one-sided or unbounded range give 'lower'/'upper' (inf is allowed there)"])
            setattr(setting, key, values)
    has_bounds = setting.lower is not None or setting.upper is not None
    if setting.delta is not None and has_bounds:
        raise fail("give either 'delta' or 'lower'/'upper', not both", "delta")
    if not free and (has_bounds or setting.delta is not None):
        raise fail("bounds given for a parameter with free = false", "free")
    return setting


def _numbers(value: Any) -> list[float] | None:
    items = value if isinstance(value, list) else [value]
    if not items or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
        return None
    if any(math.isnan(v) for v in items):
        return None
    return [float(v) for v in items]


def _toml_error(exc: tomllib.TOMLDecodeError, source: SourceText) -> ConfigError:
    message = str(exc)
    match = re.search(r"\s*\(at line (\d+), column (\d+)\)$", message)
    if match:
        line, col = int(match.group(1)), int(match.group(2))
        offset = min(_line_offset(source.text, line) + col - 1, len(source.text))
        span = Span(offset, min(offset + 1, len(source.text)))
        message = message[: match.start()]
    else:
        span = Span(len(source.text), len(source.text))
        message = re.sub(r"\s*\(at end of document\)$", " at end of file", message)
    return ConfigError(f"TOML syntax error: {message}", source=source, span=span)


def _line_offset(text: str, line: int) -> int:
    offset = 0
    for _ in range(line - 1):
        nl = text.find("\n", offset)
        if nl < 0:
            return len(text)
        offset = nl + 1
    return offset


def _find_header(text: str, name: str) -> Span | None:
    """The span of ``[params."NAME"]`` (any quoting) in the config text, if written that way."""
    quoted = "|".join(re.escape(q) for q in (f'"{name}"', f"'{name}'", name))
    match = re.search(rf"^[ \t]*\[[ \t]*params[ \t]*\.[ \t]*(?:{quoted})[ \t]*\]", text, re.MULTILINE)
    return Span(match.start(), match.end()) if match else None


def _find_key(text: str, key: str, start: int = 0) -> Span | None:
    """The span of ``key = ...`` at the start of a line after ``start`` (within its table)."""
    next_table = re.compile(r"^[ \t]*\[", re.MULTILINE).search(text, start)
    end = next_table.start() if next_table else len(text)
    match = re.compile(rf"^[ \t]*({re.escape(key)})[ \t]*=", re.MULTILINE).search(text, start, end)
    return Span(match.start(1), match.end(1)) if match else None


# ---------------------------------------------------------------- applying settings
def apply_settings(params: list["Parameter"], settings: list[ParamSetting]) -> None:
    """Mark parameters free or fixed, in order; a later layer (config) overrides an earlier one
    (annotations), but one layer naming a parameter twice is an error."""
    by_name = {p.name: p for p in params}
    seen: dict[tuple[str, str], ParamSetting] = {}
    for setting in settings:
        param = by_name.get(setting.name)
        if param is None:
            raise setting.error(ConfigError, f"no parameter named {setting.name!r}",
                                [_suggestion(setting.name, list(by_name))])
        previous = seen.get((setting.layer, setting.name))
        if previous is not None:
            raise setting.error(ConfigError, f"{setting.name} is set twice (also {previous.origin})")
        seen[(setting.layer, setting.name)] = setting
        _apply(param, setting)


def _apply(param: "Parameter", setting: ParamSetting) -> None:
    if not setting.free:
        param.free, param.bounds, param.reason = False, None, f"fixed by {setting.origin}"
        return
    if not param.optimizable:
        raise setting.error(ConfigError, f"{param.name} cannot be free: {param.reason}")
    initial = param.initial()
    lower, upper = _bounds(param, setting, initial)
    for i, (lo, hi) in enumerate(zip(lower, upper)):
        if lo > hi:
            where = f" (element {i + 1})" if len(initial) > 1 else ""
            raise setting.error(ConfigError, f"the bounds of {param.name} are reversed{where}: "
                                             f"lower {lo:g} > upper {hi:g}", ["swap lower and upper"])
    for i, (lo, v, hi) in enumerate(zip(lower, initial, upper)):
        if not lo <= v <= hi:
            where = f" element {i + 1}" if len(initial) > 1 else ""
            raise setting.error(
                InfeasibleError,
                f"bounds of {param.name} exclude its initial value:{where} {v:g} is outside [{lo:g}, {hi:g}]",
                [f"initial value: {param.value!r}"])
    param.free, param.reason = True, setting.origin
    bounded = any(math.isfinite(x) for x in lower + upper)
    param.bounds = (lower, upper) if bounded else None


def _bounds(param: "Parameter", setting: ParamSetting, initial: list[float]) -> tuple[list[float], list[float]]:
    n = len(initial)

    def expand(values: list[float] | None, what: str, fill: float) -> list[float]:
        if values is None:
            return [fill] * n
        if len(values) == 1:
            return values * n
        if len(values) != n:
            raise setting.error(ConfigError, f"{what} for {param.name} has {len(values)} values; "
                                             f"{param.kind} {param.name} has {n}")
        return list(values)

    if setting.delta is not None:
        delta = expand(setting.delta, "delta", 0.0)
        if any(d < 0 for d in delta):
            raise setting.error(ConfigError, f"delta for {param.name} must not be negative: {setting.delta}")
        return [v - d for v, d in zip(initial, delta)], [v + d for v, d in zip(initial, delta)]
    return expand(setting.lower, "lower", -math.inf), expand(setting.upper, "upper", math.inf)


def _suggestion(name: str, names: list[str]) -> str:
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
    if close:
        return "did you mean: " + ", ".join(close) + "?"
    if not names:
        return "the program has no parameters"
    shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
    return f"parameters are: {shown}"
