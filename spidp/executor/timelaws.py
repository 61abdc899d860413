"""Time laws of the executor's motions, written from UR's controller semantics (not shared with
the shadow skills): a trapezoidal speed profile (accelerate at ``a``, cruise at ``v``, decelerate
at ``a``; triangular when the distance is too short to reach ``v``), and a fixed duration ``t``
that keeps ``a`` and lowers the cruise speed (or raises the acceleration when even a triangle
at ``a`` would be too slow). No joint moves faster than the robot model's limit
(``Robot.max_velocity``): ``leading_speed_cap`` bounds a joint move's speed, ``retime`` slows
any commanded samples (a TCP line near a singularity, superposed blends) where they would be
faster."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Trapezoid:
    """Position along a straight path as a function of time: s(0) = 0, s(T) = distance."""

    distance: float
    v: float          # cruise speed actually reached
    a: float          # acceleration used
    t_acc: float      # length of the acceleration (and deceleration) phase
    duration: float

    @classmethod
    def plan(cls, distance: float, v: float, a: float, t: float = 0.0) -> "Trapezoid":
        d = abs(float(distance))
        v, a = max(float(v), 1e-9), max(float(a), 1e-9)
        if d <= 0.0:
            return cls(0.0, 0.0, a, 0.0, max(float(t), 0.0))
        if t and t > 0.0:
            t = float(t)
            disc = (a * t) ** 2 - 4.0 * a * d
            if disc >= 0.0:                     # keep a, lower the cruise speed to end at t
                vc = 0.5 * (a * t - math.sqrt(disc))
                return cls(d, vc, a, vc / a, t)
            a2 = 4.0 * d / (t * t)              # a triangle at a would be too slow: raise a
            return cls(d, a2 * t / 2.0, a2, t / 2.0, t)
        if d >= v * v / a:                      # reaches the cruise speed
            return cls(d, v, a, v / a, d / v + v / a)
        vp = math.sqrt(d * a)                   # triangle
        return cls(d, vp, a, vp / a, 2.0 * vp / a)

    def position(self, tau: float) -> float:
        """Distance travelled at time tau (clamped to [0, duration])."""
        if self.distance <= 0.0:
            return 0.0
        tau = min(max(tau, 0.0), self.duration)
        ta, T, v, a = self.t_acc, self.duration, self.v, self.a
        if tau <= ta:
            return 0.5 * a * tau * tau
        if tau <= T - ta:
            return 0.5 * a * ta * ta + v * (tau - ta)
        rest = T - tau
        return self.distance - 0.5 * a * rest * rest

    def speed(self, tau: float) -> float:
        if self.distance <= 0.0 or tau <= 0.0 or tau >= self.duration:
            return 0.0
        ta, T = self.t_acc, self.duration
        if tau <= ta:
            return self.a * tau
        if tau <= T - ta:
            return self.v
        return self.a * (T - tau)


def control_times(duration: float, dt: float) -> list[float]:
    """The controller cycles of a motion: dt, 2 dt, ... up to the first cycle at or after
    ``duration`` (a motion ends on a cycle boundary)."""
    n = max(1, math.ceil(duration / dt - 1e-9))
    return [k * dt for k in range(1, n + 1)]


def leading_speed_cap(dq: np.ndarray, max_velocity: np.ndarray) -> float:
    """The largest leading-axis speed of a joint move by ``dq`` at which no joint exceeds its
    limit: the joints are scaled to arrive together, so joint j moves at v |dq_j| / max |dq|."""
    mag = np.abs(np.asarray(dq, dtype=float))
    lead = float(mag.max()) if mag.size else 0.0
    moving = mag > 0.0
    if lead <= 0.0:
        return math.inf
    return float(np.min(np.asarray(max_velocity, dtype=float)[moving] * lead / mag[moving]))


def retime(q_prev: np.ndarray, path: np.ndarray, dt: float, max_velocity: np.ndarray) -> np.ndarray:
    """The commanded samples ``path`` (n, dof) after ``q_prev``, slowed where a joint would
    exceed its limit: step k takes max(1, max_j |dq_kj| / (vmax_j dt)) control cycles and the
    path is resampled at the control rate, linear in joint space between the given samples.
    The path is the same; unchanged (the same array) when no step is too fast."""
    path = np.asarray(path, dtype=float)
    if not len(path):
        return path
    pts = np.concatenate((np.asarray(q_prev, dtype=float)[None], path))
    ratio = (np.abs(np.diff(pts, axis=0)) / (np.asarray(max_velocity, dtype=float) * dt)).max(axis=1)
    if ratio.max() <= 1.0 + 1e-9:
        return path
    tau = np.concatenate(([0.0], np.cumsum(np.maximum(1.0, ratio))))    # in control cycles
    n = max(1, math.ceil(tau[-1] - 1e-9))
    grid = np.arange(1, n + 1, dtype=float)
    grid[-1] = tau[-1]                                                   # end exactly on the last sample
    return np.stack([np.interp(grid, tau, pts[:, j]) for j in range(pts.shape[1])], -1)
