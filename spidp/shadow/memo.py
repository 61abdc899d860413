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

import math
from typing import Any, Callable, MutableMapping, Sequence, TypeVar

import torch
from torch import Tensor

from spidp.planner.nested import any_tensor, map_tensors
from spidp.shadow.skill import RobotState, SkillOutput

T = TypeVar("T")


def same(a: Any, b: Any) -> bool:
    """Whether two inputs are the same bits: tensors of one shape, dtype and device with equal
    elements and signs of zero (NaN never equals), floats the same, tuples, lists and dicts
    element by element, other values by ``is``, else ``==`` (False where that is not a plain
    truth value)."""
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        if not (isinstance(a, Tensor) and isinstance(b, Tensor) and a.shape == b.shape and a.dtype == b.dtype
                and a.device == b.device and bool(torch.equal(a, b))):
            return False
        # equal values may still differ in the sign of a zero (atan2 tells them apart)
        return not a.is_floating_point() or bool(torch.equal(torch.signbit(a), torch.signbit(b)))
    if isinstance(a, float) and isinstance(b, float):
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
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
    """A copy of ``value`` no later in-place change of the caller's tensors reaches (any other
    object is kept by reference: compared by identity, or its ==)."""
    return map_tensors(lambda t: t.detach().clone(), value)


def _needs_grad(value: Any) -> bool:
    """Whether a tensor in ``value`` (tuples, lists and dicts looked into) needs a gradient."""
    return any_tensor(lambda t: t.requires_grad, value)


def recall(cache: MutableMapping[Any, Any] | None, key: Any, inputs: Sequence[Any]) -> Any | None:
    """A copy of what ``keep`` left at ``key`` for the same ``inputs`` (``same``), None where
    there is nothing, the inputs differ or one needs a gradient."""
    if cache is None or _needs_grad(inputs):
        return None
    entry = cache.get(("memo", key))
    if entry is not None and same(entry[0], tuple(inputs)):
        return _frozen(entry[1])
    return None


def keep(cache: MutableMapping[Any, Any] | None, key: Any, inputs: Sequence[Any], result: Any) -> None:
    """Leave ``result`` at ``key`` for ``recall`` with the same ``inputs`` (copies of both); None,
    or a result or inputs with a gradient (not constants), clear the key instead."""
    if cache is None:
        return
    if result is None or _needs_grad(inputs) or _needs_grad(result):
        cache.pop(("memo", key), None)
        return
    cache[("memo", key)] = (_frozen(tuple(inputs)), _frozen(result))


def remembered(cache: MutableMapping[Any, Any] | None, key: Any, inputs: Sequence[Any],
               compute: Callable[[], T]) -> T:
    """``compute()``, or the result of the last call at ``key`` when ``inputs`` are the same bits
    (``same``) as that call's and none needs a gradient. ``compute`` must be a function of
    ``inputs`` alone. Without a cache, or with inputs that need a gradient, it always computes
    (and remembers nothing). The result is handed out as a copy, so a caller that changes it in
    place cannot change what is remembered."""
    if cache is None or _needs_grad(inputs):
        return compute()
    hit = recall(cache, key, inputs)
    if hit is not None:
        return hit
    result = compute()
    keep(cache, key, inputs, result)
    return result


def segment_parts(out: SkillOutput) -> tuple:
    """A segment as what ``keep`` copies (its tensors) and what it keeps by reference (the held
    object, which caches downstream know by identity, and a planned motion's results)."""
    return (out.q, out.tcp, out.wrench, out.duration, out.success, out.end.q, out.terms,
            (out.end.attachment, out.end.holding, out.plan, out.via))


def segment(parts: tuple) -> SkillOutput:
    """The segment of ``segment_parts``."""
    q, tcp, wrench, duration, success, end_q, terms, (attachment, holding, plan, via) = parts
    return SkillOutput(q=q, tcp=tcp, wrench=wrench, duration=duration, success=success,
                       end=RobotState(end_q, attachment, holding), terms=terms, plan=plan, via=via)
