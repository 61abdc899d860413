"""Autograd's modes for the planner's helpers."""
from __future__ import annotations

import functools
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext

import torch

__all__ = ["without_grad", "no_grad_here"]


def without_grad(f: Callable) -> Callable:
    """``torch.no_grad()`` around ``f``, entered only where grad mode is on: the planner's
    iterations run in inference mode, where the context manager cost ~8 us per call and did
    nothing."""
    @functools.wraps(f)
    def run(*args, **kwargs):
        if torch.is_grad_enabled():
            with torch.no_grad():
                return f(*args, **kwargs)
        return f(*args, **kwargs)
    return run


def no_grad_here() -> AbstractContextManager:
    """``torch.no_grad()`` where grad mode is on, else a context that does nothing (as cheap as
    ``without_grad``'s test, for a block inside the iterations)."""
    return torch.no_grad() if torch.is_grad_enabled() else nullcontext()
