"""Patterns that name a class of parameters: ``movel[*].v``, ``*.r``, ``Waypoint_*``.

A parameter answers to its own name (a variable such as ``Waypoint_1_p``, or an inline literal
such as ``movel[2].v``) and to each of its uses (``movel[2].pose`` for the variable a movel moves
to, ``movej[3].v`` for a speed variable). In a pattern ``*`` stands for any run of characters and
everything else for itself (``[`` and ``]`` too, unlike a shell glob), so ``movel[*].v`` is the
speed of every movel, ``*.r`` every blend radius and ``movej[*].q`` every movej target. One
pattern in the config (``[params."movel[*].v"]``) or on the command line (``--free "*.v"``)
frees a whole class without a table per statement.
"""
from __future__ import annotations

import re
from functools import lru_cache
from typing import Iterable, Mapping, Protocol, Sequence

WILDCARD = "*"


class Parameter(Protocol):
    """What a pattern reads of a parameter (``spidp.params.find.Parameter``)."""

    name: str
    uses: Sequence[tuple[int, str]]


def is_pattern(name: str) -> bool:
    """Whether ``name`` is a pattern rather than one parameter's name."""
    return WILDCARD in name


@lru_cache(maxsize=256)
def _regex(pattern: str) -> re.Pattern:
    return re.compile(".*".join(re.escape(part) for part in pattern.split(WILDCARD)) + r"\Z")


def names_of(param: Parameter, labels: Mapping[int, str]) -> list[str]:
    """The names a parameter answers to: its own, then ``call[k].slot`` for each use."""
    out = [param.name]
    for index, slot in param.uses:
        if index in labels:
            name = f"{labels[index]}.{slot}"
            if name not in out:
                out.append(name)
    return out


def matches(pattern: str, param: Parameter, labels: Mapping[int, str]) -> bool:
    """Whether ``pattern`` names ``param`` (by its name or one of its uses)."""
    regex = _regex(pattern)
    return any(regex.match(name) for name in names_of(param, labels))


def examples(params: Iterable[Parameter], labels: Mapping[int, str], limit: int = 6) -> str:
    """A few names patterns can match, for a note when one matched nothing."""
    seen: list[str] = []
    for p in params:
        for name in names_of(p, labels)[-1:]:
            if name not in seen:
                seen.append(name)
    if not seen:
        return "the program has no parameters"
    return "names and uses are like: " + ", ".join(seen[:limit]) + (", ..." if len(seen) > limit else "")
