"""New parameter values as edits: one per numeric literal whose value changed.

A changed number keeps the literal's style where that is meaningful (``spidp.lang.numfmt``);
an integer slot never becomes ``300.0``; an unchanged value keeps its original bytes.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

from spidp.lang import ir
from spidp.lang.diagnostics import ConfigError
from spidp.lang.numfmt import format_like
from spidp.lang.splice import Edit, splice


def value_edits(params: Sequence[Any], new_values: Mapping[str, Any]) -> list[Edit]:
    """One edit per numeric literal whose value differs from the new value of its parameter.

    ``params`` are ``spidp.params.Parameter`` objects; a new value is a number for a
    parameter with one literal, or a (nested) list with one number per literal.
    """
    by_name = {p.name: p for p in params}
    edits: list[Edit] = []
    for name, new_value in new_values.items():
        param = by_name.get(name)
        if param is None:
            raise ConfigError(f"unknown parameter {name!r}",
                              notes=[_known_names(by_name)])
        if not param.free:
            raise ConfigError(f"parameter {name!r} is fixed ({param.reason}); it cannot be changed")
        literals: list[ir.Number] = list(param.literals)
        values = _flatten(new_value)
        if len(values) != len(literals):
            raise ConfigError(f"parameter {name!r} has {len(literals)} number(s), "
                              f"got {len(values)} new value(s)")
        for literal, value in zip(literals, values):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ConfigError(f"parameter {name!r}: new value {value!r} is not a number")
            if not math.isfinite(value):
                raise ConfigError(f"parameter {name!r}: new value {value!r} is not finite")
            if value == literal.value:
                continue  # unchanged: keep the original bytes
            text = format_like(literal.text, value, is_int=_is_int_slot(param, literal))
            if text != literal.text:
                edits.append(Edit(literal.span, text))
    return edits


def emit(program: ir.Program, new_values: Mapping[str, Any], params: Sequence[Any]) -> str:
    """The program's text with the new parameter values spliced in; all other bytes unchanged."""
    return splice(program.source.text, value_edits(params, new_values))


def _is_int_slot(param: Any, literal: ir.Number) -> bool:
    """An integer slot is one whose parameter kind says so (a pin number, a servo gain)."""
    return str(getattr(param, "kind", "")).lower() in {"int", "integer", "count", "index"}


def _flatten(value: Any) -> list[Any]:
    if isinstance(value, (list, tuple)):
        return [item for sub in value for item in _flatten(sub)]
    return [value]


def _known_names(by_name: Mapping[str, Any]) -> str:
    names = sorted(by_name)
    shown = ", ".join(names[:20]) + (", ..." if len(names) > 20 else "")
    return f"known parameters: {shown}" if names else "the program has no parameters"


