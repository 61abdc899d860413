"""The step schedule and the stopping rules of the planner's Gauss-Newton iterations, per problem.

Rules (``PlannerConfig``; docs/planner.md, "Step schedule and stopping"): the step rate r starts
at ``r0``, is held while a sphere is closer than ``schedule_margin`` and else decays by ``decay``
(down to ``r_min``); a problem stops when its full step is below ``step_tol`` (stationary), when
its scaled step is out of contact, when its collision error has not improved for ``patience``
iterations, or when its total error fell less than ``rel_tol`` over ``rel_window`` iterations (or
over ``free_window`` while collision-free). Stop reasons: 0 j_max, 1 step below tolerance, 2
collision error stalled, 3 total error decrease below rel_tol, 4 converged (stationary).

Two forms of the same rules. ``HostStopping`` keeps each problem's state in Python numbers: on the
CPU in float64 every iteration is checked (a host read costs nothing there) and a few list
operations replace ~45 tensor calls. ``TensorStopping`` keeps it on the device, for accelerators
(where a host read stalls the queue, so stopping is checked every ``check_every`` iterations and
stopped problems get rate 0 until then) and other dtypes. tests/test_dgpmp2.py checks that both
give the same plans.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from .problem import PlannerConfig

__all__ = ["HostStopping", "TensorStopping", "stopping"]


def stopping(cfg: PlannerConfig, theta: Tensor, phase: int) -> "HostStopping | TensorStopping":
    """The stopping state for the problems of ``theta`` (B, T, n) in a phase (``dgpmp2._solve``)."""
    check_every = cfg.check_every or (1 if theta.device.type == "cpu" else 5)
    if check_every == 1 and theta.device.type == "cpu" and theta.dtype == torch.float64:
        return HostStopping(cfg, theta, phase)
    return TensorStopping(cfg, theta, phase, check_every)


class HostStopping:
    """The rules in Python floats (exactly float64), every iteration checked."""

    check_every = 1

    def __init__(self, cfg: PlannerConfig, theta: Tensor, phase: int) -> None:
        b = theta.shape[0]
        self.cfg, self.phase, self.like = cfg, phase, theta
        self.window = cfg.rel_window or cfg.patience
        depth = max(self.window, cfg.free_window or 0) + 1
        self.r = [float(cfg.r0)] * b
        self.iters, self.reason, self.since = [0] * b, [0] * b, [0] * b
        self.best, self.last_step, self.last_cost = [math.inf] * b, [0.0] * b, [0.0] * b
        self.hist = [[math.inf] * depth for _ in range(b)]     # oldest first, as TensorStopping's rows
        self.active = [True] * b

    def rate(self) -> Tensor:
        return torch.from_numpy(np.array(self.r))   # float64 on the CPU (``stopping``); torch.tensor of a list: 3x

    def scaled(self, x: Tensor) -> Tensor:
        """x (B, ...) times each problem's step rate; one problem's as a number (two calls fewer)."""
        return self.r[0] * x if len(self.r) == 1 else self.rate().reshape((-1,) + (1,) * (x.dim() - 1)) * x

    def update(self, j: int, cost: Tensor, coll: Tensor, clear: Tensor, full: Tensor) -> None:
        cfg = self.cfg
        rows = torch.stack((cost, coll, clear, full)).tolist()
        for k, (c, col, cl, f) in enumerate(zip(*rows)):
            touching = cl < cfg.schedule_margin
            self.last_step[k], self.last_cost[k] = f, c
            self.iters[k] += 1
            improved = col < self.best[k] - 1e-12
            if col != col or col < self.best[k]:      # torch.minimum: NaN wins
                self.best[k] = col
            self.since[k] = 0 if improved else self.since[k] + 1
            hist = self.hist[k]
            hist.pop(0)
            hist.append(c)
            if self.phase == 1 and j == 1 and cfg.free_window:   # the cost after the first step stands for the past
                hist[-cfg.free_window:] = [c] * cfg.free_window
            old = hist[-1 - self.window]
            stationary = f < cfg.step_tol
            converged = stationary or (not touching and self.r[k] * f < cfg.step_tol)
            stall = col > 0 and self.since[k] >= cfg.patience
            slow = (old - c) < cfg.rel_tol * old                 # false while the history is short (inf)
            if cfg.free_window:
                old_f = hist[-1 - cfg.free_window]
                slow = slow or (cl > 0 and (old_f - c) < cfg.rel_tol * old_f)
            if converged or stall or slow:
                self.reason[k] = 4 if stationary else 1 if converged else 2 if stall else 3
                self.active[k] = False
            if not touching:
                self.r[k] = max(self.r[k] * cfg.decay, cfg.r_min)

    def live(self) -> list[int] | None:
        """Positions of the problems still running; None when all are."""
        return None if all(self.active) else [k for k, a in enumerate(self.active) if a]

    def keep(self, rows: list[int]) -> None:
        for name in ("r", "iters", "reason", "since", "best", "last_step", "last_cost", "hist", "active"):
            values = getattr(self, name)
            setattr(self, name, [values[k] for k in rows])

    def outputs(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Iterations, stop reasons (long), last full steps and last total costs, (B,) each."""
        dev, dtype = self.like.device, self.like.dtype
        return (torch.tensor(self.iters, device=dev), torch.tensor(self.reason, device=dev),
                torch.tensor(self.last_step, dtype=dtype, device=dev), torch.tensor(self.last_cost, dtype=dtype, device=dev))


class TensorStopping:
    """The rules in (B,) tensors on the problems' device; checked every ``check_every`` iterations."""

    def __init__(self, cfg: PlannerConfig, theta: Tensor, phase: int, check_every: int) -> None:
        b, dev = theta.shape[0], theta.device
        self.cfg, self.phase, self.check_every = cfg, phase, check_every
        self.window = cfg.rel_window or cfg.patience
        self.r = theta.new_full((b,), cfg.r0)
        self.active = torch.ones(b, dtype=torch.bool, device=dev)
        self.iters = torch.zeros(b, dtype=torch.long, device=dev)
        self.reason = torch.zeros(b, dtype=torch.long, device=dev)
        self.best = theta.new_full((b,), math.inf)
        self.since = torch.zeros(b, dtype=torch.long, device=dev)
        self.hist = theta.new_full((max(self.window, cfg.free_window or 0) + 1, b), math.inf)
        self.last_step, self.last_cost = theta.new_zeros(b), theta.new_zeros(b)

    def rate(self) -> Tensor:
        return torch.where(self.active, self.r, torch.zeros_like(self.r))

    def scaled(self, x: Tensor) -> Tensor:
        """x (B, ...) times each problem's step rate (0 once it stopped)."""
        return self.rate().reshape((-1,) + (1,) * (x.dim() - 1)) * x

    def update(self, j: int, cost: Tensor, coll: Tensor, clear: Tensor, full: Tensor) -> None:
        cfg, active = self.cfg, self.active
        rate = self.rate()
        touching = clear < cfg.schedule_margin  # spheres closer than this: hold r
        self.last_step = torch.where(active, full, self.last_step)
        self.last_cost = torch.where(active, cost, self.last_cost)
        self.iters = self.iters + active.long()
        improved = coll < self.best - 1e-12
        self.best = torch.minimum(self.best, coll)
        self.since = torch.where(improved, 0, self.since + 1)
        self.hist = torch.cat((self.hist[1:], cost[None]))
        if self.phase == 1 and j == 1 and cfg.free_window:   # the cost after the first step stands for the past
            self.hist[-cfg.free_window:] = cost
        old = self.hist[-1 - self.window]
        stationary = full < cfg.step_tol
        converged = stationary | (~touching & (rate * full < cfg.step_tol))
        stall = (coll > 0) & (self.since >= cfg.patience)
        slow = (old - cost) < cfg.rel_tol * old             # false while the history is short (inf)
        if cfg.free_window:
            old_f = self.hist[-1 - cfg.free_window]
            slow = slow | ((clear > 0) & ((old_f - cost) < cfg.rel_tol * old_f))
        stop = active & (converged | stall | slow)
        self.reason = torch.where(stop, torch.where(stationary, 4, torch.where(converged, 1, torch.where(stall, 2, 3))),
                                  self.reason)
        self.active = active & ~stop
        self.r = torch.where(touching, self.r, (self.r * cfg.decay).clamp_min(cfg.r_min))

    def live(self) -> list[int] | None:
        if bool(self.active.all()):
            return None
        return self.active.nonzero().flatten().tolist()

    def keep(self, rows: list[int]) -> None:
        k = torch.tensor(rows, device=self.r.device)
        for name in ("r", "active", "iters", "reason", "best", "since", "last_step", "last_cost"):
            setattr(self, name, getattr(self, name)[k])
        self.hist = self.hist[:, k]

    def outputs(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return self.iters, self.reason, self.last_step, self.last_cost
