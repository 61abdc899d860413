"""UR-style trapezoidal velocity profiles, differentiable in distance, speed and acceleration.

A move over distance ``d`` with speed limit ``v`` and acceleration ``a`` takes
``d/v + v/a`` when it reaches cruise speed (``d >= v^2/a``) and ``2*sqrt(d/a)`` when it does
not. Both branches meet with equal value and slope at ``d = v^2/a``, so the duration is C1 in
all three quantities and safe for gradient descent.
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
