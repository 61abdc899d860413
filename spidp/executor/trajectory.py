"""Commanded motion at the control rate: the joint move, the TCP line and UR's blend, as the
interpreter runs them (and as ``spidp.emit.viapoints`` predicts the executed via-point blocks).

- ``joint_path``: movej/MoveArm, the trapezoid of ``timelaws.Trapezoid`` on the leading joint,
  the other joints scaled to arrive together, its speed capped so that no joint exceeds the
  robot model's limit.
- ``line_poses``: movel/movep/Approach/Transfer/Depart, the TCP poses of the straight line
  (position linear, rotation along the geodesic) with the trapezoid on the TCP distance (a pure
  reorientation on the angle); the interpreter solves them by IK per control step.
- ``arc_poses``: movec, the circle through the start, the via point and the target, the
  trapezoid on its arc length, the orientation per the script manual's ``mode`` (0: interpolated
  from the start to the target, 1: fixed relative to the arc's tangent).
- ``speed_profile``: speedj/speedl, ramp to a speed, hold it, come to rest.
- ``Blender``: a blend of radius r starts on the first control step where the TCP is within r
  of the motion's target; the rest of that motion (minus its target) is superposed in joint
  space on the start of the next one, so both ramp at once and the corner is a parabolic blend.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch

from ..planner.lie import so3_exp, so3_log
from .timelaws import Trapezoid, control_times, leading_speed_cap, retime

Fk = Callable[[np.ndarray], np.ndarray]     # joints (..., dof) -> TCP poses (..., 4, 4)


def joint_path(q0: np.ndarray, q1: np.ndarray, v: float, a: float, t: float, dt: float,
               max_velocity: np.ndarray | None = None) -> tuple[np.ndarray, str | None]:
    """Control-step samples (n, dof) of a joint move from q0 to q1 (q0 excluded, q1 last), and a
    note when the joint speed limits slowed it (a fixed duration ``t`` is then not kept)."""
    q0 = np.asarray(q0, dtype=float)
    dq = np.asarray(q1, dtype=float) - q0
    lead = float(np.abs(dq).max())
    prof = Trapezoid.plan(lead, v, a, t)
    note = None
    if max_velocity is not None:
        cap = leading_speed_cap(dq, max_velocity)
        if prof.v > cap * (1.0 + 1e-12):
            prof = Trapezoid.plan(lead, cap, a)
            note = f"slowed to {cap:.3f} rad/s on the leading joint: a joint would exceed its speed limit"
    times = control_times(prof.duration, dt)
    if lead <= 0:
        return np.tile(q1, (len(times), 1)), note
    s = np.array([prof.position(x) / lead for x in times])
    return q0 + s[:, None] * dq, note


def line_poses(p0: np.ndarray, pose1: np.ndarray, v: float, a: float, t: float, dt: float) -> np.ndarray:
    """TCP poses (n, 4, 4) of the straight line from pose p0 to pose1, one per control step."""
    dp = pose1[:3, 3] - p0[:3, 3]
    rot_delta = so3_log(torch.as_tensor(pose1[:3, :3] @ p0[:3, :3].T)).numpy()
    dist = float(np.linalg.norm(dp))
    dist_key = float(np.linalg.norm(rot_delta)) if dist < 1e-6 else dist   # pure reorientation: the angle
    prof = Trapezoid.plan(dist_key, v, a, t)
    times = control_times(prof.duration, dt)
    s = np.array([prof.position(x) / dist_key if dist_key > 0 else 1.0 for x in times])
    poses = np.tile(p0, (len(s), 1, 1))
    poses[:, :3, 3] = p0[:3, 3] + s[:, None] * dp
    poses[:, :3, :3] = so3_exp(torch.as_tensor(s[:, None] * rot_delta[None])).numpy() @ p0[:3, :3]
    return poses


def arc_poses(p0: np.ndarray, via: np.ndarray, pose1: np.ndarray, v: float, a: float, dt: float,
              mode: int = 0) -> tuple[np.ndarray, str | None]:
    """TCP poses (n, 4, 4) of movec's arc from ``p0`` through ``via``'s position to ``pose1``,
    one per control step, or a problem when the three positions do not make a circle."""
    pa, pb, pc = p0[:3, 3], via[:3, 3], pose1[:3, 3]
    u_, w_ = pa - pc, pb - pc
    cross = np.cross(u_, w_)
    scale = max(float(np.linalg.norm(u_)), float(np.linalg.norm(w_)), 1e-9)
    if float(np.linalg.norm(cross)) < 1e-6 * scale * scale:
        return np.zeros((0, 4, 4)), "movec: the start, via and target positions are on one line (no arc)"
    centre = pc + np.cross(np.dot(u_, u_) * w_ - np.dot(w_, w_) * u_, cross) / (2.0 * np.dot(cross, cross))
    normal = np.cross(pb - pa, pc - pb)
    normal /= np.linalg.norm(normal)
    radius = float(np.linalg.norm(pa - centre))
    e1 = (pa - centre) / radius
    e2 = np.cross(normal, e1)
    rel = pc - centre
    sweep = math.atan2(float(rel @ e2), float(rel @ e1)) % (2.0 * math.pi)
    prof = Trapezoid.plan(radius * sweep, v, a)
    times = control_times(prof.duration, dt)
    s = np.array([prof.position(x) / prof.distance if prof.distance > 0 else 1.0 for x in times])
    phi = s * sweep
    poses = np.tile(np.eye(4), (len(s), 1, 1))
    poses[:, :3, 3] = centre + radius * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    if mode == 1:      # fixed relative to the tangent: the start orientation turned with the arc
        turn = so3_exp(torch.as_tensor(phi[:, None] * normal[None])).numpy()
    else:              # unconstrained: from the start orientation to the target's
        delta = so3_log(torch.as_tensor(pose1[:3, :3] @ p0[:3, :3].T)).numpy()
        turn = so3_exp(torch.as_tensor(s[:, None] * delta[None])).numpy()
    poses[:, :3, :3] = turn @ p0[:3, :3]
    return poses, None


def speed_profile(speed: float, a: float, t: float, dt: float) -> np.ndarray:
    """Fractions (n,) of a unit speed vector's displacement at each control step of a speed
    move: ramp to ``speed`` at ``a``, hold until ``t`` (s), then decelerate at ``a`` to rest;
    position = fraction x the commanded speed vector (its largest element or norm is ``speed``)."""
    speed, a = max(float(speed), 1e-12), max(float(a), 1e-9)
    ramp = speed / a
    hold = max(float(t), ramp)
    total = hold + ramp
    taus = np.asarray(control_times(total, dt))

    def disp(tau: np.ndarray) -> np.ndarray:        # displacement / speed
        up = np.minimum(tau, ramp)
        cruise = np.clip(tau - ramp, 0.0, hold - ramp)
        down = np.clip(tau - hold, 0.0, ramp)
        return 0.5 * up * up / ramp + cruise + down - 0.5 * down * down / ramp

    return disp(np.minimum(taus, total))


class Blender:
    """UR's blend between consecutive motions, in joint space (see the module docstring)."""

    def __init__(self) -> None:
        self.remainder: np.ndarray | None = None   # rest of the blended motion minus its target

    def merge(self, path: np.ndarray) -> np.ndarray:
        """``path`` with the rest of a blended previous motion superposed on its first steps."""
        path = np.asarray(path, dtype=float)
        if self.remainder is None:
            return path
        rem, self.remainder = self.remainder, None
        if len(rem) > len(path):
            path = np.concatenate((path, np.tile(path[-1], (len(rem) - len(path), 1))))
        path = path.copy()
        path[:len(rem)] += rem
        return path

    def cut(self, path: np.ndarray, r: float, fk: Fk) -> tuple[np.ndarray, np.ndarray | None]:
        """With r > 0: the steps of ``path`` before the TCP comes within r of its target, and the
        target (the next motion starts from it); the rest is kept for ``merge``. Else the whole
        path and None."""
        if r > 0.0 and len(path) > 1:
            target = path[-1]
            d = np.linalg.norm(fk(path)[:, :3, 3] - fk(target[None])[0, :3, 3], axis=1)
            inside = np.flatnonzero(d < r)
            k = max(1, int(inside[0]) if len(inside) else len(path))
            if k < len(path):
                self.remainder = path[k:] - target
                return path[:k], target.copy()
        return path, None

    def flush(self, q_target: np.ndarray) -> np.ndarray | None:
        """The rest of a blended motion when no motion follows (it stops at its target)."""
        if self.remainder is None:
            return None
        rem, self.remainder = self.remainder, None
        return rem + q_target


def blended_joint_moves(fk: Fk, q0: np.ndarray, targets: np.ndarray, radii, v, a, dt: float,
                        max_velocity: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The commanded samples of consecutive joint moves from ``q0`` through ``targets`` (m, dof)
    with blend radius ``radii[i]`` at target i (the last move stops at its target), speeds
    ``v`` and accelerations ``a`` (scalars or one per move), exactly as the interpreter runs a
    generated via-point block and the planned statement after it. Returns the samples (N, dof)
    and, per sample, the index of the move it belongs to."""
    m = len(targets)
    vs, accs = np.broadcast_to(np.asarray(v, dtype=float), (m,)), np.broadcast_to(np.asarray(a, dtype=float), (m,))
    blender = Blender()
    q, sent = np.asarray(q0, dtype=float), np.asarray(q0, dtype=float)
    out, owner = [], []
    for i in range(m):
        path, _ = joint_path(q, targets[i], float(vs[i]), float(accs[i]), 0.0, dt, max_velocity)
        path = blender.merge(path)
        if max_velocity is not None:
            path = retime(sent, path, dt, max_velocity)
        r = float(radii[i]) if i < m - 1 else 0.0
        head, target = blender.cut(path, r, fk)
        out.append(head)
        owner.append(np.full(len(head), i))
        sent = head[-1]
        q = target if target is not None else head[-1]
    return np.concatenate(out), np.concatenate(owner)
