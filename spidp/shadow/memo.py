"""Per-call-site memory of pure computations across outer iterations.

Most of a program does not move when the optimizer changes its free values: a statement whose
target, seed and speeds are constants solves the same inverse kinematics, tracks the same line
and samples the same clearance in every outer iteration. ``remembered`` keeps, per call site (a
key in the job's ``SkillContext.cache``), the inputs and the result of the last call, and gives
that result back when the inputs are the same bits and need no gradient; anything else
computes afresh. The result is bitwise the one computing would give (the computation is a
function of the inputs named), so the memory changes the time, never a figure. One entry per
call site: the memory does not grow with the iterations.
"""
from __future__ import annotations

from typing import Any, Callable, MutableMapping, Sequence, TypeVar

import torch
from torch import Tensor

T = TypeVar("T")


def same(a: Any, b: Any) -> bool:
    """Whether two inputs are the same bits: tensors of one shape, dtype and device with equal
    elements (NaN never equals), tuples, lists and dicts element by element, other values by
    ``is``, else ``==`` (False where that is not a plain truth value)."""
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        return isinstance(a, Tensor) and isinstance(b, Tensor) and a.shape == b.shape and a.dtype == b.dtype \
            and a.device == b.device and bool(torch.equal(a, b))
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if a is b:
        return True
    try:
        return bool(a == b)
    except (TypeError, RuntimeError, ValueError):    # values without a plain equality (arrays, tensors inside)
        return False


def _frozen(value: Any) -> Any:
    """A copy of ``value`` no later in-place change of the caller's tensors reaches."""
    if isinstance(value, Tensor):
        return value.detach().clone()
    if isinstance(value, tuple):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, list):
        return [_frozen(v) for v in value]
    if isinstance(value, dict):
        return {k: _frozen(v) for k, v in value.items()}
    return value           # any other object is kept by reference (compared by identity, or its ==)


def _needs_grad(value: Any) -> bool:
    if isinstance(value, Tensor):
        return value.requires_grad
    if isinstance(value, (tuple, list)):
        return any(_needs_grad(v) for v in value)
    if isinstance(value, dict):
        return any(_needs_grad(v) for v in value.values())
    return False


def remembered(cache: MutableMapping[Any, Any] | None, key: Any, inputs: Sequence[Any],
               compute: Callable[[], T]) -> T:
    """``compute()``, or the result of the last call at ``key`` when ``inputs`` are the same bits
    (``same``) as that call's and none needs a gradient. ``compute`` must be a function of
    ``inputs`` alone. Without a cache, or with inputs that need a gradient, it always computes
    (and remembers nothing). The result is handed out as a copy, so a caller that changes it in
    place cannot change what is remembered."""
    if cache is None or _needs_grad(inputs):
        return compute()
    slot = ("memo", key)
    entry = cache.get(slot)
    if entry is not None and same(entry[0], tuple(inputs)):
        return _frozen(entry[1])
    result = compute()
    if _needs_grad(result):
        return result          # a result with a graph is not a constant: never reused
    cache[slot] = (_frozen(tuple(inputs)), _frozen(result))
    return result
