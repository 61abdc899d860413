"""UR-style trapezoidal velocity profiles, differentiable in distance, speed and acceleration.

A move over distance ``d`` with speed limit ``v`` and acceleration ``a`` takes
``d/v + v/a`` when it reaches cruise speed (``d >= v^2/a``) and ``2*sqrt(d/a)`` when it does
not. Both branches meet with equal value and slope at ``d = v^2/a``, so the duration is C1 in
all three quantities and safe for gradient descent. A joint move's leading speed is capped so that
no joint exceeds the robot's limit (``synchronized_speed``).
"""
from __future__ import annotations

import torch
from torch import Tensor

_EPS = 1e-12


def trapezoid_duration(distance: Tensor, v: Tensor, a: Tensor) -> Tensor:
    """Duration of a rest-to-rest trapezoidal move (seconds)."""
    d = distance.clamp_min(0.0)
    v = v.clamp_min(1e-6)
    a = a.clamp_min(1e-6)
    cruise = d / v + v / a
    short = 2.0 * torch.sqrt(d / a + _EPS)
    return torch.where(d >= v * v / a, cruise, short)


def trapezoid_fraction(s: Tensor, v: Tensor, a: Tensor, distance: Tensor) -> Tensor:
    """Fraction of the distance covered at normalized time ``s`` in [0, 1] (shape (..., N)),
    for the profile above; used to place the samples of a predicted trajectory."""
    d = distance.clamp_min(_EPS).unsqueeze(-1)
    v = v.clamp_min(1e-6).unsqueeze(-1)
    a = a.clamp_min(1e-6).unsqueeze(-1)
    total = trapezoid_duration(d, v, a)
    t = s * total
    v_peak = torch.minimum(v, torch.sqrt(a * d))
    t_acc = v_peak / a
    t_dec0 = total - t_acc
    acc = 0.5 * a * t * t
    cruise = 0.5 * a * t_acc * t_acc + v_peak * (t - t_acc)
    rem = (total - t).clamp_min(0.0)
    dec = d - 0.5 * a * rem * rem
    x = torch.where(t < t_acc, acc, torch.where(t < t_dec0, cruise, dec))
    return (x / d).clamp(0.0, 1.0)


def synchronized_speed(distance: Tensor, v: Tensor, vmax: Tensor) -> tuple[Tensor, Tensor]:
    """A joint move as UR's controller runs it (movej): every joint follows the leading joint's
    profile scaled to its own distance, joint j at ``s * d_j / d_lead`` while the leading joint
    moves at ``s``. Returns the leading distance ``d_lead = max_j d_j`` and the leading speed,
    ``v`` capped so that no joint exceeds its limit: ``min(v, d_lead / max_j (d_j / vmax_j))``
    (the same cap as the executor's ``leading_speed_cap``). With ``v`` within every joint's limit
    it is ``v``. ``distance`` (..., dof), ``v`` (...), ``vmax`` (dof,)."""
    lead = distance.amax(-1)
    slowest = (distance / vmax.to(distance)).amax(-1)      # time at full speed of the slowest joint
    return lead, torch.minimum(v, lead / slowest.clamp_min(1e-300))


def trapezoid_position(tau: Tensor, distance: Tensor, v: Tensor, a: Tensor) -> Tensor:
    """Distance covered at times ``tau`` (s, shape (..., N), clamped to the move) by the profile
    above over ``distance`` (...); differentiable in all of them."""
    d = distance.clamp_min(0.0).unsqueeze(-1)
    v = v.clamp_min(1e-6).unsqueeze(-1)
    a = a.clamp_min(1e-6).unsqueeze(-1)
    v_peak = torch.minimum(v, torch.sqrt(a * d + _EPS))
    t_acc = v_peak / a
    total = d / v_peak + t_acc
    t = torch.minimum(tau.clamp_min(0.0), total)
    rest = (total - t).clamp_min(0.0)
    x = torch.where(t < t_acc, 0.5 * a * t * t,
                    torch.where(t < total - t_acc, 0.5 * a * t_acc * t_acc + v_peak * (t - t_acc),
                                d - 0.5 * a * rest * rest))
    return torch.minimum(x, d)


def trapezoid_time_at(x: Tensor, distance: Tensor, v: Tensor, a: Tensor) -> Tensor:
    """The time (s) at which the profile over ``distance`` has covered ``x`` (clamped to
    [0, distance]): the inverse of ``trapezoid_position``."""
    d = distance.clamp_min(0.0)
    v = v.clamp_min(1e-6)
    a = a.clamp_min(1e-6)
    x = torch.minimum(x.clamp_min(0.0), d)
    v_peak = torch.minimum(v, torch.sqrt(a * d + _EPS))
    t_acc = v_peak / a
    ramp = 0.5 * a * t_acc * t_acc
    total = d / v_peak + t_acc
    return torch.where(x < ramp, torch.sqrt(2.0 * x / a + _EPS),
                       torch.where(x < d - ramp, t_acc + (x - ramp) / v_peak,
                                   total - torch.sqrt(2.0 * (d - x).clamp_min(0.0) / a + _EPS)))
