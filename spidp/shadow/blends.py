"""Blended motion chains as UR's controller runs them, differentiable: the shadow program's time
and path of a via-point block, and of any motion that blends into the next.

The model is written from UR's documented behaviour (URScript manual, ``movej``/``movel``: "If
a blend radius is set, the robot arm trajectory will be modified to avoid the robot stopping at
the point"; PolyScope manual, Blend parameters: "When the robot is within the blend radius of
the waypoint it can start blending ... the robot does not need to decelerate and
re-accelerate", "Blends cannot overlap"; /work/shared/docs/controller-semantics.md), with the
same reading of it as the executors (their code is not used here):

- every move of a chain is planned on its own, with its own ``a`` and ``v``: a joint move as
  the trapezoid on its leading joint, the other joints in sync, the speed capped so that no
  joint exceeds its limit (``profile.synchronized_speed``);
- a move with ``r > 0`` that a motion follows blends: the next move starts on the first control
  cycle on which the TCP is within ``r`` of the move's target, and what is left of the move is
  superposed on the start of the next one in joint space, so both ramp at once and the corner is
  rounded instead of stopped at;
- ``r = 0`` (or nothing to blend into) is a stop: the move decelerates to its target;
- time runs in control cycles of ``DT``: a move ends on a cycle, a blend starts on one.

Values are exact to the control cycle (the number of cycles is counted); gradients are those of
the continuous times (the crossing time of the blend radius interpolated between cycles, the
profile's duration), passed through the counted value, so the optimizer sees smooth times.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import torch
from torch import Tensor

from spidp.shadow.trapezoid import synchronized_speed, trapezoid_duration, trapezoid_position, trapezoid_time_at

if TYPE_CHECKING:
    from spidp.planner.robot import Robot

DT = 0.008          # s: the control cycle (UR CB3: 125 Hz; the judges run at it too)

Positions = Callable[[Tensor], Tensor]      # joints (..., dof) -> TCP positions (..., 3)


def tcp_positions(robot: Robot) -> Positions:
    """Joints (..., dof) -> TCP positions (..., 3) of ``robot`` (its TCP offset included)."""
    return lambda q: robot.tcp_pose(q)[..., :3, 3]


def cycles(duration: Tensor, dt: float = DT) -> Tensor:
    """A duration as the controller runs it: a whole number of cycles (at least one), the
    gradient of the continuous duration."""
    counted = torch.clamp(torch.ceil(duration.detach() / dt - 1e-9), min=1.0) * dt
    return counted + (duration - duration.detach())


def blend_start(crossing: Tensor, dt: float = DT) -> Tensor:
    """When the next motion starts, for a TCP that comes within the blend radius at time
    ``crossing``: on the last cycle before the first sample inside (at least one cycle in)."""
    counted = torch.clamp(torch.floor(crossing.detach() / dt + 1e-9), min=1.0) * dt
    return counted + (crossing - crossing.detach())


def line_blend_time(length: Tensor, key: Tensor, r: Tensor, v: Tensor, a: Tensor, dt: float = DT) -> Tensor:
    """Time until a TCP line blends into the next motion: the line covers ``key`` (its TCP
    distance, or the angle of a pure reorientation) with the trapezoid, its TCP position is
    ``length`` (m) from the target at the start and comes within ``r`` when the profile has
    covered ``key * (1 - r / length)``; with ``r = 0`` the whole move."""
    full = cycles(trapezoid_duration(key, v, a), dt)
    frac = (1.0 - r / length.clamp_min(1e-12)).clamp_min(0.0)
    crossing = trapezoid_time_at(key * frac, key, v, a)
    return torch.where(r > 0, torch.minimum(blend_start(crossing, dt), full), full)


@dataclass
class Chain:
    """A simulated chain of joint moves (one program start; everything differentiable)."""

    durations: Tensor          # (m,) s from each move's start to the next one's (the last: to its stop)
    path: Tensor               # (N, dof) commanded joints per control cycle (the start excluded)
    owner: Tensor              # (N,) long: the move each sample is commanded by
    blended: Tensor            # (N, m) bool: samples that the rest of blend b is superposed on
    stops: list[int]           # moves that end in a stop before another move (r = 0)

    @property
    def duration(self) -> Tensor:
        return self.durations.sum()


def _move(start: Tensor, target: Tensor, v: Tensor, a: Tensor, vmax: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Control-cycle samples (n, dof) of one joint move (start excluded, target last) and its
    continuous duration."""
    dq = target - start
    lead, speed = synchronized_speed(dq.abs(), v, vmax)
    total = trapezoid_duration(lead, speed, a)
    n = max(1, math.ceil(float(total.detach()) / dt - 1e-9))
    if float(lead.detach()) <= 0.0:
        return target.expand(n, -1), total
    tau = torch.arange(1, n + 1, dtype=start.dtype, device=start.device) * dt
    frac = trapezoid_position(tau, lead, speed, a) / lead
    frac = torch.cat((frac[:-1], torch.ones_like(frac[-1:])))       # the move ends on its target
    return start + frac[:, None] * dq, total


def joint_chain(positions: Positions, q0: Tensor, targets: Tensor, radii: Tensor, v: Tensor, a: Tensor,
                vmax: Tensor, dt: float = DT) -> Chain:
    """Consecutive joint moves from ``q0`` (dof,) through ``targets`` (m, dof), move i with blend
    radius ``radii[i]`` at its target (the last move blends when its radius is > 0: into a motion
    that follows), speed ``v[i]`` and acceleration ``a[i]`` (scalars broadcast)."""
    m = targets.shape[0]
    v = torch.as_tensor(v, dtype=q0.dtype, device=q0.device).expand(m)
    a = torch.as_tensor(a, dtype=q0.dtype, device=q0.device).expand(m)
    radii = torch.as_tensor(radii, dtype=q0.dtype, device=q0.device).expand(m)
    vmax = vmax.to(q0)
    rest: Tensor | None = None            # what is left of a blended move, minus its target
    rest_tags: Tensor | None = None       # (len(rest), m) which blends that rest carries
    start, sent = q0, q0
    durations, heads, owners, tags, stops = [], [], [], [], []
    for i in range(m):
        own, total = _move(start, targets[i], v[i], a[i], vmax, dt)
        timed = len(own)                  # cycles of the move's own profile
        if rest is not None and len(rest) > len(own):   # the rest outlasts this move: it holds its target
            own = torch.cat((own, targets[i].expand(len(rest) - len(own), -1)))
        tag = torch.zeros(len(own), m, dtype=torch.bool, device=q0.device)
        if rest is not None:
            own = torch.cat((own[:len(rest)] + rest, own[len(rest):]))
            tag[:len(rest)] = rest_tags
        slow = _slowdown(sent, own, vmax, dt)
        r = float(radii[i].detach())
        cut = None
        if r > 0.0 and len(own) > 1:
            target_p = positions(targets[i][None])[0]
            dist = (positions(own) - target_p).norm(dim=-1)
            inside = torch.nonzero(dist.detach() < r).flatten()
            k = int(inside[0]) if len(inside) else len(own)
            k = max(1, k)
            if k < len(own):
                cut = k
                prev = dist[k - 1]
                frac = ((prev - radii[i]) / (prev - dist[k]).clamp_min(1e-12)).clamp(0.0, 1.0)
                crossing = (k + frac) * dt           # sample j is commanded at (j + 1) dt
                shift = crossing - crossing.detach()  # zero; the gradient of a later or earlier blend
                durations.append(k * dt + slow[:k].sum() + shift)
                # the rest starts where the move is at the blend: later, farther along its path
                speed = torch.diff(own.detach(), dim=0, append=own[-1:].detach()) / dt
                rest = own[k:] - targets[i] + speed[k:] * shift
                rest_tags = tag[k:].clone()
                rest_tags[:, i] = True
                head = own[:k]
                tag = tag[:k]
        if cut is None:
            extra = total - total.detach() if len(own) == timed else 0.0
            durations.append(len(own) * dt + slow.sum() + extra)
            head = own
            rest, rest_tags = None, None
            if i < m - 1:
                stops.append(i)
        heads.append(head)
        owners.append(torch.full((len(head),), i, dtype=torch.long, device=q0.device))
        tags.append(tag)
        sent = head[-1]
        start = targets[i]
    return Chain(torch.stack([torch.as_tensor(d, dtype=q0.dtype, device=q0.device) for d in durations]),
                 torch.cat(heads), torch.cat(owners), torch.cat(tags), stops)


def _slowdown(sent: Tensor, path: Tensor, vmax: Tensor, dt: float) -> Tensor:
    """Extra time (s) per sample where a joint would exceed its limit (two superposed moves, or
    a speed near the cap): the controller slows that step to the limit (no gradient)."""
    with torch.no_grad():
        steps = torch.diff(torch.cat((sent[None], path)), dim=0).abs()
        ratio = (steps / (vmax * dt)).amax(-1)
        return (ratio - 1.0).clamp_min(0.0) * dt
