"""Rotation log/exp maps and pose <-> 6-vector conversions (URScript ``p[x,y,z,rx,ry,rz]``).

Both maps are batched over leading dims, keep dtype and device, and stay finite (values and
autograd gradients) at the identity and at half turns, where the textbook formulas divide by
zero. The pose goal factor of the planner and the robot's IK use ``so3_log`` for rotation errors.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["hat", "vee", "so3_exp", "so3_log", "pose_to_vec", "vec_to_pose", "rotation_error"]

_SMALL_ANGLE_SQ = 1e-8  # below this squared angle the Taylor series is exact to machine precision


def hat(w: Tensor) -> Tensor:
    """Skew-symmetric matrix ``[w]x`` with ``hat(w) @ v == cross(w, v)``; (..., 3) -> (..., 3, 3)."""
    zero = torch.zeros_like(w[..., 0])
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    rows = (
        torch.stack((zero, -z, y), dim=-1),
        torch.stack((z, zero, -x), dim=-1),
        torch.stack((-y, x, zero), dim=-1),
    )
    return torch.stack(rows, dim=-2)


def vee(m: Tensor) -> Tensor:
    """Inverse of ``hat`` for a skew matrix (uses the antisymmetric part); (..., 3, 3) -> (..., 3)."""
    return 0.5 * torch.stack(
        (m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]), dim=-1
    )


def so3_exp(w: Tensor) -> Tensor:
    """Rotation matrix of rotation vector ``w`` (Rodrigues); (..., 3) -> (..., 3, 3)."""
    theta_sq = (w * w).sum(-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = safe_sq.sqrt()
    a = torch.where(small, 1.0 - theta_sq / 6.0 + theta_sq * theta_sq / 120.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0 + theta_sq * theta_sq / 720.0,
                    (1.0 - torch.cos(theta)) / safe_sq)
    k = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(r: Tensor) -> Tensor:
    """Rotation vector (angle in [0, pi]) of rotation matrix ``r``; (..., 3, 3) -> (..., 3).

    Near the identity the antisymmetric part gives the axis (with a series for angle/sin);
    beyond 90 degrees the symmetric part ``(R + R^T)/2 - cos(t) I = (1 - cos t) a a^T`` does, which
    stays well conditioned up to and including a half turn.
    """
    v = vee(r)  # sin(t) * axis
    cos_t = (0.5 * (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1.0)).clamp(-1.0, 1.0)

    # Branch 1 (cos t > 0): w = v * t / sin t.
    s_sq = (v * v).sum(-1)
    tiny = s_sq < _SMALL_ANGLE_SQ
    s = torch.where(tiny, torch.ones_like(s_sq), s_sq).sqrt()
    scale = torch.where(tiny, 1.0 + s_sq / 6.0 + 3.0 * s_sq * s_sq / 40.0, torch.atan2(s, cos_t) / s)
    w_near = v * scale[..., None]

    # Branch 2 (cos t <= 0): axis from the largest diagonal entry of the symmetric part.
    sym = 0.5 * (r + r.transpose(-1, -2))
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    b = sym - cos_t[..., None, None] * eye
    diag = torch.diagonal(b, dim1=-2, dim2=-1)
    k = diag.argmax(-1, keepdim=True)
    col = torch.gather(b, -1, k[..., None, :].expand(*b.shape[:-1], 1)).squeeze(-1)
    pivot = torch.gather(diag, -1, k).squeeze(-1)
    axis = col / (pivot * (1.0 - cos_t)).clamp_min(1e-6).sqrt()[..., None]  # b = (1-c) a a^T
    sin_t = (axis * v).sum(-1)
    flip = torch.where(sin_t < 0, -torch.ones_like(sin_t), torch.ones_like(sin_t))
    theta_far = torch.atan2(sin_t * flip, cos_t)
    w_far = axis * (flip * theta_far)[..., None]

    return torch.where((cos_t > 0)[..., None], w_near, w_far)


def rotation_error(r_current: Tensor, r_target: Tensor) -> Tensor:
    """Rotation vector (base frame) that turns ``r_current`` into ``r_target``: log(Rt Rc^T)."""
    return so3_log(r_target @ r_current.transpose(-1, -2))


def pose_to_vec(t: Tensor) -> Tensor:
    """4x4 pose -> ``[x, y, z, rx, ry, rz]`` (translation + rotation vector); (..., 4, 4) -> (..., 6)."""
    return torch.cat((t[..., :3, 3], so3_log(t[..., :3, :3])), dim=-1)


def vec_to_pose(p: Tensor) -> Tensor:
    """``[x, y, z, rx, ry, rz]`` -> 4x4 pose; (..., 6) -> (..., 4, 4)."""
    rot = so3_exp(p[..., 3:6])
    top = torch.cat((rot, p[..., :3, None]), dim=-1)
    bottom = torch.zeros(*p.shape[:-1], 1, 4, dtype=p.dtype, device=p.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat((top, bottom), dim=-2)
