"""Demonstrations for the demonstration prior: CSV loading and resampling to the waypoints.

A demonstration is a sampled TCP pose trajectory (base frame). The planner needs one reference
pose per waypoint, so the samples are resampled by arc length of the positions (default: the
timing of a human demonstration says little about the robot's timing) or by sample time.
Interpolation is differentiable with respect to the demonstration poses, including the arc-length
parameters (a position moved along the path changes where the waypoints sample it).
"""
from __future__ import annotations

import csv
from pathlib import Path

import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError
from .lie import so3_exp, so3_log, vec_to_pose

__all__ = ["as_poses", "quat_to_matrix", "resample_poses", "load_demo_csv"]

_POSE_COLUMNS = ("x", "y", "z", "rx", "ry", "rz")
_QUAT_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")


def quat_to_matrix(qwxyz: Tensor) -> Tensor:
    """Unit quaternion [w, x, y, z] (normalised here) -> rotation matrix; (..., 4) -> (..., 3, 3)."""
    w, x, y, z = (qwxyz / qwxyz.norm(dim=-1, keepdim=True)).unbind(-1)
    rows = (
        torch.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
        torch.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
        torch.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
    )
    return torch.stack(rows, -2)


def as_poses(demo: Tensor) -> Tensor:
    """(M, 4, 4) poses, (M, 7) [x, y, z, qw, qx, qy, qz] or (M, 6) [x, y, z, rx, ry, rz] -> (M, 4, 4)."""
    if demo.ndim == 3 and demo.shape[-2:] == (4, 4):
        return demo
    if demo.ndim == 2 and demo.shape[-1] == 6:
        return vec_to_pose(demo)
    if demo.ndim == 2 and demo.shape[-1] == 7:
        top = torch.cat((quat_to_matrix(demo[:, 3:]), demo[:, :3, None]), -1)
        bottom = torch.zeros(demo.shape[0], 1, 4, dtype=demo.dtype, device=demo.device)
        bottom[..., 3] = 1.0
        return torch.cat((top, bottom), -2)
    raise ConfigError(f"a demonstration must be (M, 4, 4), (M, 7) or (M, 6), got shape {tuple(demo.shape)}")


def resample_poses(poses: Tensor, n: int, times: Tensor | None = None) -> Tensor:
    """``n`` poses evenly spaced by arc length (or by ``times`` (M,) when given); (M, 4, 4) -> (n, 4, 4).

    Positions interpolate linearly, rotations along the geodesic ``R_i exp(s log(R_i^T R_i+1))``.
    """
    m = poses.shape[0]
    if m == 0:
        raise ConfigError("a demonstration needs at least one pose")
    if m == 1:
        return poses.expand(n, 4, 4)
    # The arc-length parameters u and the fractions are differentiable in the positions (and the
    # times): moving a demo position along the path moves where the waypoints sample it. Only the
    # segment index i is piecewise constant (no gradient); at a sample that lands exactly on a
    # demo pose the derivative is one-sided.
    if times is None:
        diff = poses[1:, :3, 3] - poses[:-1, :3, 3]
        sq = (diff * diff).sum(-1)
        if float(sq.detach().sum()) == 0.0:  # a pure rotation: fall back to sample index
            seg = torch.ones_like(sq)
        else:  # sqrt with a floor: a repeated sample (zero segment) has a zero, not NaN, gradient
            seg = torch.where(sq > 0, sq.clamp_min(torch.finfo(sq.dtype).tiny).sqrt(), torch.zeros_like(sq))
        u = torch.cat((seg.new_zeros(1), seg.cumsum(0)))
    else:
        times = times.to(poses)
        u = times - times[0]
    u = u / u[-1]
    s = torch.linspace(0.0, 1.0, n, dtype=poses.dtype, device=poses.device)
    with torch.no_grad():
        i = (torch.searchsorted(u.detach().contiguous(), s, right=True) - 1).clamp(0, m - 2)
    frac = ((s - u[i]) / (u[i + 1] - u[i]).clamp_min(1e-12)).clamp(0.0, 1.0)
    a, b = poses[i], poses[i + 1]
    pos = a[:, :3, 3] + frac[:, None] * (b[:, :3, 3] - a[:, :3, 3])
    rot = a[:, :3, :3] @ so3_exp(frac[:, None] * so3_log(a[:, :3, :3].mT @ b[:, :3, :3]))
    top = torch.cat((rot, pos[:, :, None]), -1)
    return torch.cat((top, poses[:1, 3:].expand(n, 1, 4)), -2)


def load_demo_csv(path: str | Path, dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor | None]:
    """Read a demonstration CSV with a header: ``[t,] x, y, z`` then ``rx, ry, rz`` or ``qw, qx, qy, qz``.

    Returns (poses (M, 4, 4), times (M,) or None). Malformed files raise ``ConfigError``.
    """
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise ConfigError(f"cannot read demonstration: {exc.strerror}", path=str(path)) from None
    if not rows:
        raise ConfigError("the demonstration file is empty", path=str(path))
    header = [h.strip().lower() for h in rows[0]]
    cols = next((c for c in (_POSE_COLUMNS, _QUAT_COLUMNS) if all(k in header for k in c)), None)
    if cols is None:
        raise ConfigError("the demonstration header needs columns x, y, z and rx, ry, rz or qw, qx, qy, qz",
                          path=str(path), notes=[f"found: {', '.join(header)}"])
    pick = [header.index(k) for k in cols] + ([header.index("t")] if "t" in header else [])
    values = []
    for line_no, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        try:
            values.append([float(row[k]) for k in pick])
        except (ValueError, IndexError):
            raise ConfigError(f"line {line_no}: expected {len(header)} numbers, got {row!r}", path=str(path)) from None
    if not values:
        raise ConfigError("the demonstration has no samples", path=str(path))
    data = torch.tensor(values, dtype=dtype)
    times = data[:, len(cols)] if "t" in header else None
    return as_poses(data[:, :len(cols)]), times
