"""Tensors nested in tuples (NamedTuples keep their type), lists and dicts: mapped or searched.
The planner hands its inference-mode results out through it, the shadow's memory its copies."""
from __future__ import annotations

from typing import Any, Callable

from torch import Tensor

__all__ = ["map_tensors", "any_tensor"]


def map_tensors(fn: Callable[[Tensor], Tensor], value: Any) -> Any:
    """``value`` with ``fn`` applied to every tensor in it; other objects are kept as they are."""
    if isinstance(value, Tensor):
        return fn(value)
    if isinstance(value, dict):
        return {k: map_tensors(fn, v) for k, v in value.items()}
    if isinstance(value, list):
        return [map_tensors(fn, v) for v in value]
    if isinstance(value, tuple):
        items = [map_tensors(fn, v) for v in value]
        return type(value)(*items) if hasattr(value, "_fields") else tuple(items)
    return value


def any_tensor(test: Callable[[Tensor], bool], value: Any) -> bool:
    """Whether ``test`` holds for some tensor in ``value``."""
    if isinstance(value, Tensor):
        return test(value)
    if isinstance(value, dict):
        return any(any_tensor(test, v) for v in value.values())
    if isinstance(value, (tuple, list)):
        return any(any_tensor(test, v) for v in value)
    return False
