"""Signed distance field of a scene: built once, cached on disk, queried in batches by the planner.

Static obstacles share one grid in the base frame (union by min). Each movable obstacle keeps its
own grid in its local frame, so a query transforms the points by that obstacle's pose, which can
then be a differentiable input. Primitives are sampled with their exact formulas; meshes are
filled on the grid (winding number) and turned into a signed field by Euclidean distance
transforms, with exact point-triangle distances in a two-voxel band around the surface.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from spidp.lang.diagnostics import ConfigError
from . import checker
from .checker import primitive_distance_xyz, triangle_distance, winding_number
from .meshfile import mesh_cache_dir
from .scene import Obstacle, Scene

METHODS = ("trilinear", "gradmean26")
DEFAULT_METHOD = "trilinear"  # its gradient is the true derivative of its value (finite-difference-consistent); see docs/scenes.md
FAR = 1.0e3                  # distance (m) reported by a scene without obstacles
_FORMAT = "spidp-sdf-3"
_MAGIC = b"SPIDPSDF"
_MOVABLE_MARGIN = 0.1        # m of free space kept around a movable obstacle in its own grid
_MESH_REGION = 0.25          # m around a mesh where its field comes from distance transforms
_SLAB_POINTS = 65_536        # grid points evaluated per chunk while building (float64 temporaries)
STORAGE = np.float32         # grid values are stored (on disk, in memory, as tensors) in float32:
                             # rounding <= 6e-8 m for |d| < 1 m, far below the trilinear error


def _code_version() -> str:
    """The code a field is built with: this module and the distance functions it samples (a
    cache shared by two checkouts whose checker.py differs must not hand one the other's field)."""
    h = hashlib.sha256()
    for source in (Path(__file__), Path(checker.__file__)):
        h.update(source.read_bytes())
    return h.hexdigest()[:16]


# ------------------------------------------------------------------------------ grids
@dataclass
class Grid:
    """Signed distances (m) at the points ``origin + index * resolution`` of one frame."""

    values: np.ndarray      # (nx, ny, nz) float32 (STORAGE)
    origin: np.ndarray      # (3,)
    resolution: float
    closed: bool = True     # every obstacle of the grid lies inside its box (see SDF.query)
    _torch: dict = field(default_factory=dict, repr=False)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.values.shape)

    @property
    def upper(self) -> np.ndarray:
        return self.origin + (np.asarray(self.shape) - 1) * self.resolution

    def axis(self, k: int, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Coordinates (float64) of grid indices [start, stop) along axis k."""
        stop = self.shape[k] if stop is None else stop
        return self.origin[k] + np.arange(start, stop) * self.resolution

    def slabs(self):
        """Chunks ``(start, stop)`` of x indices that bound the temporary memory while building."""
        per = max(1, _SLAB_POINTS // (self.shape[1] * self.shape[2]))
        for s in range(0, self.shape[0], per):
            yield s, min(self.shape[0], s + per)

    def local_axes(self, start: int, stop: int, pose: np.ndarray) -> list[np.ndarray]:
        """The slab's grid points in the frame of ``pose`` as three broadcasting components.

        Without rotation each component is a 1-D axis shaped for broadcasting (no point array);
        with one, each is a (slab, ny, nz) float64 array."""
        d = [self.axis(0, start, stop) - pose[0, 3], self.axis(1) - pose[1, 3], self.axis(2) - pose[2, 3]]
        d = [v.reshape([-1 if j == k else 1 for j in range(3)]) for k, v in enumerate(d)]
        rot = pose[:3, :3]
        if np.array_equal(rot, np.eye(3)):
            return d
        return [rot[0, k] * d[0] + rot[1, k] * d[1] + rot[2, k] * d[2] for k in range(3)]

    def gradmean26(self) -> np.ndarray:
        """The 26-neighbour gradient at every grid point, (nx*ny*nz, 3) float32; see ``SDF.query``.

        Computed slab by slab in float64 (temporaries of one slab only)."""
        h = self.resolution
        n = self.shape
        v = np.pad(self.values, 1, mode="reflect", reflect_type="odd")
        out = np.empty(n + (3,), dtype=STORAGE)
        terms, total = [], 0.0
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    norm2 = dx * dx + dy * dy + dz * dz
                    if norm2:
                        terms.append((dx, dy, dz, 1.0 / norm2, math.sqrt(norm2)))
                        total += 1.0 / norm2
        per = max(1, _SLAB_POINTS // (n[1] * n[2]))
        for s in range(0, n[0], per):
            e = min(n[0], s + per)
            core = v[1 + s:1 + e, 1:-1, 1:-1].astype(np.float64)
            g = np.zeros((e - s,) + n[1:] + (3,))
            for dx, dy, dz, w, norm in terms:
                diff = v[1 + s + dx:1 + e + dx, 1 + dy:1 + dy + n[1], 1 + dz:1 + dz + n[2]] - core
                scale = 3.0 * w / (total * norm * norm * h)
                for k, kk in enumerate((dx, dy, dz)):
                    if kk:
                        g[..., k] += (scale * kk) * diff
            out[s:e] = g
        return out.reshape(-1, 3)

    def tensors(self, dtype: torch.dtype, device: torch.device, need_grad26: bool) -> dict:
        """The grid as contiguous tensors for queries of one dtype/device, made once and kept.

        The big arrays (values, 26-neighbour gradients) stay in their float32 storage, one copy
        per device (on the CPU a view of the numpy array, no copy); a lookup casts only the
        gathered corners to the query dtype."""
        key = (dtype, str(device))
        t = self._torch.get(key)
        if t is None:
            sx, sy, sz = self.shape[1] * self.shape[2], self.shape[2], 1
            offsets = [bx * sx + by * sy + bz * sz for bx in (0, 1) for by in (0, 1) for bz in (0, 1)]
            t = {
                "values": self._big("values", device, lambda: self.values.reshape(-1)),
                "h": self.resolution,
                "closed": self.closed,
                "lo": torch.as_tensor(self.origin, dtype=dtype, device=device),
                "hi": torch.as_tensor(self.upper, dtype=dtype, device=device),
                "cells": torch.tensor([n - 2 for n in self.shape], dtype=dtype, device=device),
                "top": torch.tensor([n - 1 for n in self.shape], dtype=dtype, device=device),
                # flat index = cell index . strides, as a float64 product (exact below 2^53 points)
                "strides": torch.tensor([sx, sy, sz], dtype=torch.float64, device=device),
                "index64": dtype == torch.float64,
                "offsets": torch.tensor(offsets, dtype=torch.long, device=device),
            }
            if t["values"].device.type == "cpu":   # the same tables for numpy lookups (views, no copies)
                t["np"] = {k: t[k].numpy() for k in ("values", "lo", "hi", "cells", "top", "strides", "offsets")}
            self._torch[key] = t
        if need_grad26 and "grad26" not in t:
            t["grad26"] = self._big("grad26", device, self.gradmean26)
            if "np" in t:
                t["np"]["grad26"] = t["grad26"].numpy()
        return t

    def _big(self, name: str, device: torch.device, make) -> torch.Tensor:
        key = (name, str(device))
        if key not in self._torch:
            array = np.ascontiguousarray(make(), dtype=STORAGE)
            if not array.flags.writeable:
                array = array.copy()
            self._torch[key] = torch.from_numpy(array).to(device)
        return self._torch[key]


def _aligned(n: int, to: int = 64) -> int:
    return -(-n // to) * to


def _grid_for(lo: np.ndarray, hi: np.ndarray, resolution: float) -> Grid:
    n = np.ceil((hi - lo) / resolution - 1e-9).astype(int) + 1
    n = np.maximum(n, 2)
    return Grid(np.full(tuple(n.tolist()), np.inf, dtype=STORAGE), np.asarray(lo, dtype=np.float64),
                float(resolution))


# ------------------------------------------------------------------------------ building
def _local_bounds(o: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    if o.kind == "box":
        half = 0.5 * np.asarray(o.size)
    elif o.kind == "sphere":
        half = np.full(3, o.size[0])
    elif o.kind == "cylinder":
        half = np.array([o.size[0], o.size[0], 0.5 * o.size[1]])
    else:
        return np.asarray(o.mesh.bounds[0], dtype=np.float64), np.asarray(o.mesh.bounds[1], dtype=np.float64)
    return -half, half


def _inside(o: Obstacle, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether the obstacle's base-frame bounding box lies within [lo, hi] (never for planes)."""
    if o.kind == "plane":
        return False
    a, b = _local_bounds(o)
    corners = np.array([[x, y, z] for x in (a[0], b[0]) for y in (a[1], b[1]) for z in (a[2], b[2])])
    world = corners @ o.pose_np[:3, :3].T + o.pose_np[:3, 3]
    return bool(np.all(world >= lo) and np.all(world <= hi))


def _add_primitive(grid: Grid, o: Obstacle, pose: np.ndarray) -> None:
    """Union (min) the exact distances of ``o`` into the grid, one x slab at a time (float64
    arithmetic on broadcasting coordinate axes, the minimum written into the float32 grid)."""
    for s, e in grid.slabs():
        d = primitive_distance_xyz(o, *grid.local_axes(s, e, pose))
        np.minimum(grid.values[s:e], d, out=grid.values[s:e], casting="same_kind")


def _index_box(grid: Grid, lo: np.ndarray, hi: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Grid index range [a, b) covering the world box [lo, hi] plus ``pad`` voxels, clipped."""
    h = grid.resolution
    a = np.floor((lo - grid.origin) / h).astype(int) - pad
    b = np.ceil((hi - grid.origin) / h).astype(int) + pad + 1
    top = np.asarray(grid.shape)
    return np.clip(a, 0, top), np.clip(b, 0, top)


def _add_mesh(grid: Grid, o: Obstacle, pose: np.ndarray) -> None:
    """Fill the mesh on the grid points, distance-transform inside and outside within a region
    of ``_MESH_REGION`` m around it, make the two-voxel band at the surface exact, and extend the
    field beyond the region by the same conservative bound the lookup uses outside a grid."""
    h = grid.resolution
    tri = np.asarray(o.mesh.triangles, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]
    lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
    a, b = _index_box(grid, lo, hi, 2)
    if np.any(b <= a):
        warnings.warn(f"obstacle {o.name!r} lies outside the SDF grid bounds and is ignored by the "
                      "planner (the exact checker still sees it)", stacklevel=3)
        return
    ra, rb = _index_box(grid, lo, hi, int(math.ceil(max(_MESH_REGION, 10 * h) / h)))
    axes = [grid.origin[k] + np.arange(a[k], b[k]) * h for k in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    unsigned = triangle_distance(pts, tri)
    shell = unsigned <= 0.5 * math.sqrt(3) * h
    solid = shell if o.surface_only else winding_number(pts, tri) > 0.5
    if not solid.any():
        solid = shell
    near = tuple(slice(a[k] - ra[k], b[k] - ra[k]) for k in range(3))
    occupied = np.zeros(tuple((rb - ra).tolist()), dtype=bool)
    occupied[near] = solid.reshape(occupied[near].shape)
    from scipy import ndimage     # only a field build needs it (a cache miss): kept off the planner's imports
    outside = ndimage.distance_transform_edt(~occupied, sampling=h)
    inside = ndimage.distance_transform_edt(occupied, sampling=h)
    region = np.where(occupied, -(inside - 0.5 * h), outside - 0.5 * h)
    exact = unsigned if o.surface_only else np.where(solid, -unsigned, unsigned)
    local = region[near].reshape(-1)
    region[near] = np.where(np.abs(local) < 2 * h, exact, local).reshape(region[near].shape)
    # beyond the region: sqrt(d_box^2 + V(nearest region point)^2), a lower bound of the distance,
    # and never below the distance to the mesh's own bounding box (also a lower bound); slab by
    # slab, so the temporaries never cover the whole grid
    lo_m, hi_m = (np.asarray(v, dtype=np.float64) for v in o.mesh.bounds)
    hull = Obstacle("hull", "box", pose @ _translation(0.5 * (lo_m + hi_m)), tuple(hi_m - lo_m))
    idx = [np.clip(np.arange(grid.shape[k]), ra[k], rb[k] - 1) for k in range(3)]
    gap = [(np.arange(grid.shape[k]) - idx[k]) * h for k in range(3)]
    gap_yz = gap[1][:, None] ** 2 + gap[2][None, :] ** 2
    for s, e in grid.slabs():
        boundary = region[np.ix_(idx[0][s:e] - ra[0], idx[1] - ra[1], idx[2] - ra[2])]
        gap2 = gap[0][s:e, None, None] ** 2 + gap_yz
        outer = gap2 > 0
        if outer.any():
            far = np.sqrt(gap2 + np.maximum(boundary, 0.0) ** 2)
            far = np.maximum(far, primitive_distance_xyz(hull, *grid.local_axes(s, e, hull.pose_np)))
            boundary = np.where(outer, far, boundary)
        np.minimum(grid.values[s:e], boundary, out=grid.values[s:e], casting="same_kind")


def _translation(t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def _add(grid: Grid, o: Obstacle, pose: np.ndarray) -> None:
    (_add_mesh if o.kind == "mesh" else _add_primitive)(grid, o, pose)


def _obstacle_digest(o: Obstacle) -> dict:
    item = {"name": o.name, "kind": o.kind, "pose": o.pose_np.round(12).tolist(),
            "size": list(o.size), "scale": o.scale, "movable": o.movable, "surface_only": o.surface_only}
    if o.kind == "mesh":
        h = hashlib.sha256()
        if o.mesh_path is not None and Path(o.mesh_path).is_file():
            h.update(Path(o.mesh_path).read_bytes())
        else:
            h.update(np.ascontiguousarray(o.mesh.vertices, dtype=np.float64).tobytes())
            h.update(np.ascontiguousarray(o.mesh.faces, dtype=np.int64).tobytes())
        item["mesh"] = h.hexdigest()
    return item


def content_key(scene: Scene, resolution: float, bounds) -> str:
    """Hash of everything the field depends on: obstacles (and mesh bytes), grid, code version."""
    payload = {"format": _FORMAT, "code": _code_version(), "resolution": float(resolution),
               "bounds": [list(map(float, b)) for b in bounds],
               "obstacles": [_obstacle_digest(o) for o in scene.obstacles]}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:32]


# ------------------------------------------------------------------------------ lookup
def _cell_lookup(t: dict, p: torch.Tensor, method: str,
                 hessian: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``_interpolate``'s lookup at the box point ``c`` nearest each of the points (N, 3): distance
    (N,), gradient (N, 3), c, and for ``hessian`` (trilinear only) the interpolant's mixed second
    derivatives (N, 3) [xy, xz, yz] (its Hessian's diagonal is zero).

    Written for few library calls (the planner looks up ~1.2 batches per iteration): the
    reductions over the 3 axes are small matrix products (torch's sum over a last dim of 3
    measured ~10x slower here)."""
    c = torch.clamp(p, min=t["lo"], max=t["hi"])
    h = t["h"]
    f = (c - t["lo"]) / h
    i0 = torch.minimum(f.floor(), t["cells"])                           # f >= 0: c is clamped
    w = f - i0
    base = ((i0 if t["index64"] else i0.double()) @ t["strides"]).long()
    corner = t["values"][base.unsqueeze(-1) + t["offsets"]].to(p.dtype)  # (N, 8), bits (x, y, z)
    wx, wy, wz = w.unbind(-1)
    lo_z, hi_z = corner[:, 0::2], corner[:, 1::2]                       # (N, 4) over (x, y)
    dz = hi_z - lo_z
    cz = lo_z + wz.unsqueeze(-1) * dz
    dy = cz[:, 1::2] - cz[:, 0::2]                                      # (N, 2) over x
    mixed = None
    if method == "trilinear":
        dzz = dz[:, 1::2] - dz[:, 0::2]                                 # (N, 2) over x: d2/dydz
        dzy = dz[:, 0::2] + wy.unsqueeze(-1) * dzz
        # rows (value, d/dy, d/dz) over x, then all three interpolated along x at once
        rows = torch.stack((cz[:, 0::2] + wy.unsqueeze(-1) * dy, dy, dzy), 1)      # (N, 3, 2)
        x0 = rows[..., 0]
        dx = rows[..., 1] - x0                                          # (N, 3): d/dx, d2/dxdy, d2/dxdz
        along = x0 + wx.unsqueeze(-1) * dx
        value = along[:, 0]
        grad = torch.cat((dx[:, :1], along[:, 1:]), 1) / h
        if hessian:
            yz = dzz[:, 0] + wx * (dzz[:, 1] - dzz[:, 0])
            mixed = torch.cat((dx[:, 1:], yz[:, None]), 1) / (h * h)
    else:
        cy = cz[:, 0::2] + wy.unsqueeze(-1) * dy
        value = cy[:, 0] + wx * (cy[:, 1] - cy[:, 0])
        nearest = torch.minimum(torch.round(f), t["top"])
        grad = t["grad26"][((nearest if t["index64"] else nearest.double()) @ t["strides"]).long()].to(p.dtype)
    return value, grad, c, mixed


class _CellLookup(torch.autograd.Function):
    """``_cell_lookup`` differentiable in the points, with a backward that keeps little: the
    gradient, the Hessian's three mixed entries (trilinear) and which axes the clamp passed, 51
    bytes per float64 point where autograd through the interpolation kept ~140 (its every
    intermediate (N, 4) and (N, 2) array). d value / d c is the gradient; d gradient / d c is
    the trilinear interpolant's Hessian (piecewise bilinear: zero diagonal); ``gradmean26``'s
    gradient is a table lookup, constant in c, as before. c = clamp(p) passes the gradient where
    lo <= p <= hi (as torch.clamp does). First order only."""

    @staticmethod
    def forward(ctx, p: torch.Tensor, t: dict, method: str):
        value, grad, c, mixed = _cell_lookup(t, p, method, ctx.needs_input_grad[0] and method == "trilinear")
        if ctx.needs_input_grad[0]:
            passed = (p >= t["lo"]) & (p <= t["hi"])
            ctx.save_for_backward(grad, passed, *(() if mixed is None else (mixed,)))
        ctx.mark_non_differentiable(c)
        if method != "trilinear":
            ctx.mark_non_differentiable(grad)
        return value, grad, c

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_value: torch.Tensor, d_grad: torch.Tensor, _):
        grad, passed, *mixed = ctx.saved_tensors
        dc = d_value.unsqueeze(-1) * grad
        if mixed:
            (m,) = mixed                                                # [xy, xz, yz]
            gx, gy, gz = d_grad.unbind(-1)
            dc = dc + torch.stack((m[:, 0] * gy + m[:, 1] * gz, m[:, 0] * gx + m[:, 2] * gz,
                                   m[:, 1] * gx + m[:, 2] * gy), -1)
        return torch.where(passed, dc, 0.0), None, None


def _interpolate(t: dict, p: torch.Tensor, method: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance and gradient at points (N, 3) of one grid's frame, extrapolated outside it.

    The lookup inside the box is ``_CellLookup``; the extrapolation (plain autograd) is skipped
    on CPU when every point lies in the box (one host check; it changes nothing there)."""
    value, grad, c = _CellLookup.apply(p, t, method)
    if p.device.type == "cpu" and not bool((p != c).any()):
        return value, grad
    if p.requires_grad and torch.is_grad_enabled():
        c = torch.clamp(p, min=t["lo"], max=t["hi"])                    # out's derivative: where clamped
    out = p - c
    out2 = (out * out) @ out.new_ones(3)
    grad = grad * (out == 0)                                            # clamped axes: no slope
    if not t["closed"]:           # geometry may continue past the box: extend it unchanged
        return value, grad
    beyond = (out2 > 0) & (value >= 0)
    far = torch.sqrt((out2 + value * value).clamp_min(torch.finfo(p.dtype).tiny))
    far_grad = (out + value.unsqueeze(-1) * grad) / far.unsqueeze(-1)
    value = torch.where(beyond, far, value)
    grad = torch.where(beyond.unsqueeze(-1), far_grad, grad)
    return value, grad


def _interpolate_np(t: dict, p: np.ndarray, method: str, gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """``_interpolate`` in numpy, for lookups without autograd on the CPU: a numpy call costs a
    fraction of a torch call, and a lookup is ~40 small calls. The same operations in the same
    order (tests/test_sdf.py compares the two), on the points transposed (3, N) and the corners
    gathered as (8, N): every operation then runs along contiguous rows of N points (a third
    faster than along the columns of (N, 8) and (N, 3) arrays). Without ``gradient`` the
    distances only."""
    n = t["np"]
    pt = p.T
    # in row order: a ufunc keeps its input's order, and the transposed points' would make every
    # array after it strided along its rows (3x slower operations)
    c = np.minimum(np.maximum(pt, n["lo"][:, None], order="C"), n["hi"][:, None])
    h = t["h"]
    f = (c - n["lo"][:, None]) / h
    i0 = np.minimum(np.floor(f), n["cells"][:, None])
    w = f - i0
    base = (n["strides"] @ (i0 if t["index64"] else i0.astype(np.float64))).astype(np.int64)
    # (8, N), bits (x, y, z), as stored: their first use casts them (exactly), no pass of its own
    corner = np.take(n["values"], n["offsets"][:, None] + base)
    wx, wy, wz = w
    lo_z = corner[0::2]
    dz = np.subtract(corner[1::2], lo_z, dtype=p.dtype)
    cz = lo_z + wz * dz
    dy = cz[1::2] - cz[0::2]
    inside = not (pt != c).any()
    if not gradient:
        cy = cz[0::2] + wy * dy
        value = cy[0] + wx * (cy[1] - cy[0])
        if inside or not t["closed"]:
            return value, None
        out = p - c.T
        out2 = (out * out) @ np.ones(3, dtype=p.dtype)
        far = np.sqrt(np.maximum(out2 + value * value, np.finfo(p.dtype).tiny))
        return np.where((out2 > 0) & (value >= 0), far, value), None
    if method == "trilinear":
        rows = np.empty((3, 2, p.shape[0]), dtype=p.dtype)     # value, d/dy, d/dz over x (np.stack's
        np.add(cz[0::2], wy * dy, out=rows[0])                 # Python costs more than a small lookup's
        rows[1] = dy                                           # arithmetic)
        np.add(dz[0::2], wy * (dz[1::2] - dz[0::2]), out=rows[2])
        x0 = rows[:, 0]
        dx = rows[:, 1] - x0
        along = x0 + wx * dx
        value = along[0]
        grad = (np.concatenate((dx[:1], along[1:])) / h).T
    else:
        cy = cz[0::2] + wy * dy
        value = cy[0] + wx * (cy[1] - cy[0])
        nearest = np.minimum(np.round(f), n["top"][:, None])
        index = (n["strides"] @ (nearest if t["index64"] else nearest.astype(np.float64))).astype(np.int64)
        grad = n["grad26"][index].astype(p.dtype)
    if inside:
        return value, grad
    out = p - c.T
    out2 = (out * out) @ np.ones(3, dtype=p.dtype)
    grad = grad * (out == 0)
    if not t["closed"]:
        return value, grad
    beyond = (out2 > 0) & (value >= 0)
    far = np.sqrt(np.maximum(out2 + value * value, np.finfo(p.dtype).tiny))
    far_grad = (out + value[:, None] * grad) / far[:, None]
    return np.where(beyond, far, value), np.where(beyond[:, None], far_grad, grad)


# A numpy lookup of more points than this runs in even slices of at most this many: each of its
# ~40 passes then works on arrays that stay in the cache (and that malloc need not map fresh, page
# faults on every first touch). The batch of 16's 27136 points with gradients, alone: 6.3 -> 2.1
# ms; its whole fwd+bwd in one process, 40 alternations: 136.1 -> 134.0 ms. The numbers are the
# same: every point is looked up on its own.
SLICE = 6144


def _interpolate_sliced(t: dict, p: np.ndarray, method: str,
                        gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """``_interpolate_np`` of the points ``p`` (N, 3) in even slices of at most ``SLICE``."""
    n = p.shape[0]
    if n <= SLICE:
        return _interpolate_np(t, p, method, gradient)
    step = -(-n // -(-n // SLICE))
    value = np.empty(n, dtype=p.dtype)
    grad = np.empty((n, 3), dtype=p.dtype) if gradient else None
    for lo in range(0, n, step):
        hi = min(lo + step, n)
        v, g = _interpolate_np(t, p[lo:hi], method, gradient)
        value[lo:hi] = v
        if gradient:
            grad[lo:hi] = g
    return value, grad


class SDF:
    """Batched, differentiable signed-distance queries for one scene."""

    def __init__(self, static: Grid | None, movable: dict[str, tuple[Grid, torch.Tensor]],
                 key: str = "", from_cache: bool = False,
                 device: torch.device | None = None, dtype: torch.dtype = torch.float64) -> None:
        self.static = static
        self.movable = movable
        self.key = key
        self.from_cache = from_cache
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype

    # -------------------------------------------------------------- construction
    @classmethod
    def build(cls, scene: Scene, resolution: float | None = None, bounds=None,
              cache_dir: str | os.PathLike | None = None, use_cache: bool = True) -> "SDF":
        """Build (or load from the content-hash cache) the fields of ``scene``."""
        res = float(resolution if resolution is not None else scene.resolution)
        bounds = bounds if bounds is not None else scene.bounds
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
        if not res > 0 or lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ConfigError(f"bad SDF grid: resolution {res} must be > 0 and bounds {bounds} must be "
                              "[[x, y, z], [x, y, z]] with the high corner above the low one")
        key = content_key(scene, res, (lo, hi))
        cache = Path(cache_dir) if cache_dir is not None else mesh_cache_dir()
        file = cache / f"{key}.sdf"
        if use_cache and file.is_file():
            loaded = cls._load(file, scene, key)
            if loaded is not None:
                return loaded
        static = None
        if scene.static:
            static = _grid_for(lo, hi, res)
            static.closed = all(_inside(o, lo, hi) for o in scene.static)
            for o in scene.static:
                _add(static, o, o.pose_np)
        movable = {}
        for o in scene.movable:
            a, b = _local_bounds(o)
            margin = max(_MOVABLE_MARGIN, 5 * res)
            grid = _grid_for(a - margin, b + margin, res)
            _add(grid, o, np.eye(4))
            movable[o.name] = (grid, o.pose.clone())
        sdf = cls(static, movable, key)
        if use_cache and sdf._save(file):
            mapped = cls._load(file, scene, key)   # the grids now live in the page cache, mapped
            if mapped is not None:
                mapped.from_cache = False
                return mapped
        return sdf

    def _save(self, file: Path) -> bool:
        """Write the grids as one file: magic, header length, JSON header, 64-byte aligned raw
        float32 arrays (so a load can memory-map them). Returns whether the file was written."""
        grids = ([("static", self.static)] if self.static is not None else []) + \
                [(name, grid) for name, (grid, _) in self.movable.items()]
        entries, offset = [], 0
        for name, grid in grids:
            entries.append({"name": name, "static": grid is self.static, "origin": grid.origin.tolist(),
                            "resolution": grid.resolution, "closed": grid.closed,
                            "shape": list(grid.shape), "offset": offset})
            offset += _aligned(grid.values.size * np.dtype(STORAGE).itemsize)
        header = json.dumps({"format": _FORMAT, "dtype": np.dtype(STORAGE).str, "grids": entries}).encode()
        start = _aligned(len(_MAGIC) + 8 + len(header))
        tmp = None
        try:  # straight into a temporary file, then renamed: no in-memory copy of the grids
            file.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{file.name}.", suffix=".tmp", dir=file.parent)
            with os.fdopen(fd, "wb") as fh:
                fh.write(_MAGIC + len(header).to_bytes(8, "little") + header)
                for (_, grid), entry in zip(grids, entries):
                    fh.seek(start + entry["offset"])
                    fh.write(np.ascontiguousarray(grid.values, dtype=STORAGE).data)
                fh.truncate(start + offset)
            os.replace(tmp, file)
            return True
        except OSError as exc:
            if tmp is not None and os.path.exists(tmp):
                os.unlink(tmp)
            warnings.warn(f"SDF cache not written ({file}): {exc}", stacklevel=3)
            return False

    @classmethod
    def _load(cls, file: Path, scene: Scene, key: str) -> "SDF | None":
        """Memory-map a cache file (copy-on-write): only the grid pages a query touches are read
        into memory, and they are shared with the page cache."""
        try:
            with open(file, "rb") as fh:
                head = fh.read(len(_MAGIC) + 8)
                if head[:len(_MAGIC)] != _MAGIC:
                    return None
                header = json.loads(fh.read(int.from_bytes(head[len(_MAGIC):], "little")))
            if header["format"] != _FORMAT or np.dtype(header["dtype"]) != np.dtype(STORAGE):
                return None
            start = _aligned(len(_MAGIC) + 8 + len(json.dumps(header).encode()))
            size = file.stat().st_size
            static, movable = None, {}
            for e in header["grids"]:
                shape = tuple(e["shape"])
                if start + e["offset"] + int(np.prod(shape)) * np.dtype(STORAGE).itemsize > size:
                    return None
                values = np.memmap(file, dtype=STORAGE, mode="c", offset=start + e["offset"], shape=shape)
                grid = Grid(values, np.asarray(e["origin"], dtype=np.float64), float(e["resolution"]),
                            bool(e["closed"]))
                if e["static"]:
                    static = grid
                else:
                    movable[e["name"]] = (grid, scene.obstacle(e["name"]).pose.clone())
        except Exception:  # a truncated or foreign file: rebuild instead
            return None
        return cls(static, movable, key, from_cache=True)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "SDF":
        """The same fields, preferring ``device``/``dtype`` (tensors are made there now)."""
        sdf = SDF(self.static, self.movable, self.key, self.from_cache,
                  device if device is not None else self.device, dtype or self.dtype)
        for grid in self._grids():
            grid.tensors(sdf.dtype, sdf.device, need_grad26=False)
        return sdf

    def _grids(self) -> list[Grid]:
        return ([self.static] if self.static is not None else []) + [g for g, _ in self.movable.values()]

    # -------------------------------------------------------------- queries
    def query(self, points: torch.Tensor, method: str = DEFAULT_METHOD,
              obstacle_poses: dict[str, torch.Tensor] | None = None,
              gradient: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Signed distance (..., ) and its spatial gradient (..., 3) at base-frame points (..., 3).

        Methods, on grid values V at points x_i = origin + i h:

        - ``"trilinear"``: V interpolated trilinearly from the 8 corners of the cell holding the
          point; the gradient is the exact derivative of that interpolant (piecewise bilinear).
        - ``"gradmean26"`` (the paper's): the same trilinear value; the gradient is taken at the
          nearest grid point n as the weighted mean of the differences toward its 26 neighbours
          k in {-1,0,1}^3 \\ {0}:  g = 3 / sum_k w_k * sum_k w_k (V[n+k] - V[n]) / (|k| h) * k/|k|,
          with w_k = 1/|k|^2 (exact for linear fields; grid borders are extended by odd
          reflection). Autograd of the distance uses this same g.

        Outside a grid's box the value is extrapolated from the nearest box point c, never above
        the distance to the geometry inside the box: when all the grid's obstacles lie inside it
        (always for a movable obstacle's own grid), sqrt(|p - c|^2 + V(c)^2) if V(c) >= 0 (the
        tightest such bound) and V(c) otherwise; when some obstacle crosses the box (a plane, a
        large table), V(c), which is also exact for geometry extruded across the boundary.
        Everything is differentiable by autograd
        w.r.t. ``points`` and the 4x4 poses in ``obstacle_poses`` (by name, movable obstacles;
        a pose may carry leading batch dims that broadcast against those of ``points``).
        ``gradient=False`` returns None for the gradient (fewer operations where only distances
        are needed, e.g. a check).
        """
        if method not in METHODS:
            raise ConfigError(f"unknown SDF lookup method {method!r}", notes=[f"expected one of: {', '.join(METHODS)}"])
        if points.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
        lead = points.shape[:-1]
        need26 = method == "gradmean26"
        poses = obstacle_poses or {}
        unknown = set(poses) - set(self.movable)
        if unknown:
            raise ConfigError(f"obstacle_poses names obstacles that are not movable: {', '.join(sorted(unknown))}",
                              notes=[f"movable obstacles: {', '.join(self.movable) or 'none'}"])
        if points.device.type == "cpu" and points.dtype in (torch.float32, torch.float64) and not (
                torch.is_grad_enabled() and (points.requires_grad or any(torch.as_tensor(v).requires_grad
                                                                          for v in poses.values()))):
            return self._query_np(points, method, poses, gradient)
        if not gradient:
            return self.query(points, method, obstacle_poses)[0], None
        results: list[tuple[torch.Tensor, torch.Tensor]] = []
        if self.static is not None:
            t = self.static.tensors(points.dtype, points.device, need26)
            d, g = _interpolate(t, points.reshape(-1, 3), method)
            results.append((d.reshape(lead), g.reshape(lead + (3,))))
        for name, (grid, default) in self.movable.items():
            pose = torch.as_tensor(poses.get(name, default)).to(device=points.device, dtype=points.dtype)
            extra = points.dim() - 1 - (pose.dim() - 2)
            pose = pose.reshape(pose.shape[:-2] + (1,) * max(extra, 0) + (4, 4))
            rot, trans = pose[..., :3, :3], pose[..., :3, 3]
            local = ((points - trans).unsqueeze(-2) @ rot).squeeze(-2)
            t = grid.tensors(points.dtype, points.device, need26)
            shape = local.shape[:-1]
            d, g = _interpolate(t, local.reshape(-1, 3), method)
            g = (rot @ g.reshape(shape + (3,)).unsqueeze(-1)).squeeze(-1)
            results.append((d.reshape(shape), g))
        if not results:
            return (torch.full(lead, FAR, dtype=points.dtype, device=points.device),
                    torch.zeros(lead + (3,), dtype=points.dtype, device=points.device))
        if len(results) == 1:
            return results[0]
        shape = torch.broadcast_shapes(*(d.shape for d, _ in results))
        dist = torch.stack([d.expand(shape) for d, _ in results])
        grad = torch.stack([g.expand(shape + (3,)) for _, g in results])
        best, which = dist.min(dim=0)
        return best, grad.gather(0, which[None, ..., None].expand((1,) + shape + (3,)))[0]

    def _query_np(self, points: torch.Tensor, method: str, poses: dict,
                  gradient: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``query`` without autograd on the CPU, through ``_interpolate_np`` (``_interpolate_sliced``)."""
        lead, dtype = points.shape[:-1], points.dtype
        pts = (points.detach() if points.requires_grad else points).numpy().reshape(-1, 3)
        need26 = method == "gradmean26"
        dists, grads = [], []
        if self.static is not None:
            d, g = _interpolate_sliced(self.static.tensors(dtype, points.device, need26), pts, method, gradient)
            dists.append(d.reshape(lead))
            grads.append(g.reshape(lead + (3,)) if gradient else None)
        for name, (grid, default) in self.movable.items():
            pose = torch.as_tensor(poses.get(name, default)).detach().to(dtype=dtype).numpy()
            extra = len(lead) - (pose.ndim - 2)
            pose = pose.reshape(pose.shape[:-2] + (1,) * max(extra, 0) + (4, 4))
            rot, trans = pose[..., :3, :3], pose[..., :3, 3]
            local = ((points.detach().numpy() - trans)[..., None, :] @ rot)[..., 0, :]
            d, g = _interpolate_sliced(grid.tensors(dtype, points.device, need26), local.reshape(-1, 3), method,
                                      gradient)
            dists.append(d.reshape(local.shape[:-1]))
            grads.append((rot @ g.reshape(local.shape)[..., None])[..., 0] if gradient else None)
        if not dists:
            return (torch.full(lead, FAR, dtype=dtype), torch.zeros(lead + (3,), dtype=dtype) if gradient else None)
        if not gradient:
            if len(dists) == 1:
                return torch.from_numpy(np.ascontiguousarray(dists[0])), None
            shape = np.broadcast_shapes(*(d.shape for d in dists))
            return torch.from_numpy(np.ascontiguousarray(np.min([np.broadcast_to(d, shape) for d in dists], 0))), None
        if len(dists) > 1:
            shape = np.broadcast_shapes(*(d.shape for d in dists))
            dist = np.stack([np.broadcast_to(d, shape) for d in dists])
            which = dist.argmin(0)
            grad = np.take_along_axis(np.stack([np.broadcast_to(g, shape + (3,)) for g in grads]),
                                      which[None, ..., None], 0)[0]
            dists, grads = [np.take_along_axis(dist, which[None], 0)[0]], [grad]
        return torch.from_numpy(np.ascontiguousarray(dists[0])), torch.from_numpy(np.ascontiguousarray(grads[0]))
