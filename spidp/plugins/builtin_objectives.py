"""The objectives that ship with spidp, registered through the same hook as any plugin.

The functions live in ``spidp.shadow.objectives`` (torch); they are registered here as
references resolved on first call, so that loading the plugins does not import torch.
"""
from __future__ import annotations

import importlib
from typing import Any

from spidp.plugins.hookspecs import RegisterObjective, hookimpl

#: name -> description (the function of the same name in spidp.shadow.objectives)
DESCRIPTIONS = {
    "cycle_time": "BCE of the end-of-sequence flags toward 1 (shorter program)",
    "success": "-log of the predicted program success (each statement's success once)",
    "path_length": "summed TCP displacement (m)",
    "force_limit": "squared excess of contact forces over [task] force_limit",
    "clearance": "squared shortfall of planned clearance (and of a held object above its support at a Place target) under [task] clearance_margin",
    "demonstration": "squared TCP distance of planned motions from their demonstration",
}

DEFAULT_WEIGHTS = {"cycle_time": 1.0, "success": 1.0, "force_limit": 0.01, "clearance": 1e4}


class LazyFunction:
    """A function known by its import path ``"module:name"``, imported on first call."""

    def __init__(self, target: str) -> None:
        self.target = target
        self._function = None

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self._function is None:
            module, _, name = self.target.partition(":")
            self._function = getattr(importlib.import_module(module), name)
        return self._function(*args, **kwargs)

    def __repr__(self) -> str:
        return f"LazyFunction({self.target!r})"


@hookimpl
def spidp_register_objectives(register: RegisterObjective) -> None:
    """Register the built-in objectives."""
    for name, description in DESCRIPTIONS.items():
        register(name, LazyFunction(f"spidp.shadow.objectives:{name}"), description)
