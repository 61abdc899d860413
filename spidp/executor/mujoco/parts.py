"""Convex pieces for MuJoCo, which collides the convex hull of a mesh: a non-convex part is cut
into convex pieces here, and the cut is checked against the part.

- A box or mesh that the task's ``[[task.hole]]`` entries open into becomes its bounding box with
  the holes cut out: per hole a square cell of convex wall sectors (a regular polygon whose flat
  faces touch the hole's circle, with a 45 degree chamfer), the rest of the box as boxes around
  the cells. For a mesh the cut must agree with the mesh: the volume and sampled points are
  compared (``check``), else it is an error.
- Any other non-convex mesh: boxes of its filled voxels (``voxel_pitch``), merged along rows.
- A convex mesh stays one mesh.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from spidp.lang.diagnostics import ConfigError
from ...planner.checker import mesh_distance
from ...planner.trianglemesh import TriangleMesh


@dataclass(frozen=True)
class Box:
    center: np.ndarray    # (3,) in the part's frame
    half: np.ndarray      # (3,) half extents

    def contains(self, p: np.ndarray) -> np.ndarray:
        return np.all(np.abs(p - self.center) <= self.half, axis=-1)

    @property
    def volume(self) -> float:
        return float(8.0 * np.prod(self.half))


@dataclass(frozen=True)
class Convex:
    vertices: np.ndarray  # (V, 3) in the part's frame; the piece is their convex hull

    def contains(self, p: np.ndarray) -> np.ndarray:
        from scipy.spatial import ConvexHull   # ~10 MB of scipy: only a MuJoCo run builds pieces
        eq = ConvexHull(self.vertices).equations          # rows [n, b]: n . x + b <= 0 inside
        return np.all(p @ eq[:, :3].T + eq[:, 3] <= 1e-12, axis=-1)

    @property
    def volume(self) -> float:
        from scipy.spatial import ConvexHull   # ~10 MB of scipy: only a MuJoCo run builds pieces
        return float(ConvexHull(self.vertices).volume)


@dataclass(frozen=True)
class HoleCut:
    """A hole in the part's frame: centre of its opening (x, y), radius, depth from the face."""

    name: str
    x: float
    y: float
    radius: float
    depth: float


def _square_point(t: float, w: float) -> tuple[float, float]:
    c, s = math.cos(t), math.sin(t)
    k = w / max(abs(c), abs(s))
    return k * c, k * s


def hole_cell(hole: HoleCut, w: float, top: float, bottom: float, chamfer: float, sectors: int) -> list:
    """The square cell [x +- w] x [y +- w] around one hole: ``sectors`` convex wall pieces from the
    face down to the hole's depth, and a box below it when the hole is blind."""
    r, n = hole.radius, int(sectors)
    zb = max(bottom, top - hole.depth)
    c = min(chamfer, 0.5 * (top - zb))
    corners = [math.pi / 4 + k * math.pi / 2 for k in range(4)]
    out: list = []
    for k in range(n):
        t0, t1 = 2 * math.pi * (k - 0.5) / n, 2 * math.pi * (k + 0.5) / n
        pts = []
        for t in (t0, t1):
            rv = r / math.cos(math.pi / n)                 # polygon vertex: flat faces at r
            rc = (r + c) / math.cos(math.pi / n)
            pts += [(rv * math.cos(t), rv * math.sin(t), zb), (rv * math.cos(t), rv * math.sin(t), top - c),
                    (rc * math.cos(t), rc * math.sin(t), top)]
            sx, sy = _square_point(t, w)
            pts += [(sx, sy, zb), (sx, sy, top)]
        for a in corners:                                  # square corners inside the sector's wedge
            for shift in (-2 * math.pi, 0.0, 2 * math.pi):
                if t0 < a + shift < t1:
                    sx, sy = _square_point(a, w)
                    pts += [(sx, sy, zb), (sx, sy, top)]
        out.append(Convex(np.asarray(pts) + np.array([hole.x, hole.y, 0.0])))
    if zb > bottom + 1e-9:
        out.append(Box(np.array([hole.x, hole.y, 0.5 * (bottom + zb)]), np.array([w, w, 0.5 * (zb - bottom)])))
    return out


def holed_box(lo: np.ndarray, hi: np.ndarray, holes: list[HoleCut], chamfer: float, sectors: int,
              part: str) -> list:
    """The box [lo, hi] (part frame) with vertical holes opening in its top face (z = hi[2])."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    cells = []
    for h in holes:
        room = [h.x - lo[0], hi[0] - h.x, h.y - lo[1], hi[1] - h.y]
        room += [0.5 * max(abs(h.x - o.x), abs(h.y - o.y)) for o in holes if o is not h]
        w = min(min(room), h.radius + chamfer + max(0.003, 0.5 * h.radius))
        if w <= h.radius + chamfer + 1e-4:
            raise ConfigError(f"hole {h.name!r} of {part!r} is too close to the part's edge or to another hole "
                              "to be cut out for MuJoCo")
        cells.append((h, w))
    pieces: list = []
    for h, w in cells:
        pieces += hole_cell(h, w, hi[2], lo[2], chamfer, sectors)
    xs = sorted({lo[0], hi[0], *(h.x + s * w for h, w in cells for s in (-1, 1))})
    ys = sorted({lo[1], hi[1], *(h.y + s * w for h, w in cells for s in (-1, 1))})
    solid = np.ones((len(xs) - 1, len(ys) - 1), dtype=bool)
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            cx, cy = 0.5 * (xs[i] + xs[i + 1]), 0.5 * (ys[j] + ys[j + 1])
            solid[i, j] = not any(abs(cx - h.x) < w and abs(cy - h.y) < w for h, w in cells)
    pieces += _merge_grid(solid, np.asarray(xs), np.asarray(ys), lo[2], hi[2])
    return pieces


def _merge_grid(solid: np.ndarray, xs: np.ndarray, ys: np.ndarray, z0: float, z1: float) -> list[Box]:
    """Boxes covering the solid cells of a 2-D grid: runs along x per row, equal runs of
    consecutive rows merged."""
    runs: dict[tuple[int, int], list[int]] = {}
    for j in range(solid.shape[1]):
        i = 0
        while i < solid.shape[0]:
            if not solid[i, j]:
                i += 1
                continue
            k = i
            while k < solid.shape[0] and solid[k, j]:
                k += 1
            runs.setdefault((i, k), []).append(j)
            i = k
    boxes = []
    for (i, k), rows in runs.items():
        start = prev = rows[0]
        for j in rows[1:] + [None]:
            if j is not None and j == prev + 1:
                prev = j
                continue
            lo = np.array([xs[i], ys[start], z0])
            hi = np.array([xs[k], ys[prev + 1], z1])
            boxes.append(Box(0.5 * (lo + hi), 0.5 * (hi - lo)))
            if j is not None:
                start = prev = j
    return boxes


def voxel_boxes(mesh: TriangleMesh, pitch: float) -> list[Box]:
    """Boxes of the mesh's filled voxels (centres inside the mesh), merged along x runs."""
    lo, hi = mesh.bounds
    n = np.maximum(1, np.ceil((hi - lo) / pitch).astype(int))
    axes = [lo[k] + (np.arange(n[k]) + 0.5) * (hi[k] - lo[k]) / n[k] for k in range(3)]
    step = (hi - lo) / n
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = (mesh_distance(grid, mesh, signed=True) < 0).reshape(*n)
    boxes = []
    for j in range(n[1]):
        for k in range(n[2]):
            i = 0
            while i < n[0]:
                if not inside[i, j, k]:
                    i += 1
                    continue
                e = i
                while e < n[0] and inside[e, j, k]:
                    e += 1
                c = np.array([lo[0] + 0.5 * (i + e) * step[0], axes[1][j], axes[2][k]])
                boxes.append(Box(c, 0.5 * np.array([(e - i) * step[0], step[1], step[2]])))
                i = e
    return boxes


def mesh_pieces(mesh: TriangleMesh, pitch: float, what: str) -> list:
    """A convex mesh as itself, a non-convex watertight one as voxel boxes."""
    if mesh.to_trimesh().is_convex:
        return [Convex(np.asarray(mesh.vertices, dtype=float))]
    if not mesh.is_watertight:
        raise ConfigError(f"{what}: a non-convex mesh that is not watertight cannot be cut into convex pieces "
                          "for MuJoCo")
    return voxel_boxes(mesh, pitch)


def check(mesh: TriangleMesh, pieces: list, part: str, samples: int = 4000, tolerance: float = 0.01,
          seed: int = 0) -> float:
    """Fraction of points, sampled in the mesh's bounding box, on which the pieces and the mesh
    disagree (inside one, outside the other); above ``tolerance`` the cut is not this mesh."""
    lo, hi = mesh.bounds
    p = np.random.default_rng(seed).uniform(lo, hi, (samples, 3))
    inside_mesh = mesh_distance(p, mesh, signed=True) < 0
    inside_pieces = np.zeros(samples, dtype=bool)
    for piece in pieces:
        inside_pieces |= piece.contains(p)
    wrong = float(np.mean(inside_mesh != inside_pieces))
    if wrong > tolerance:
        raise ConfigError(f"obstacle {part!r}: its convex pieces for MuJoCo (the bounding box minus the task's "
                          f"holes) disagree with the mesh on {wrong:.1%} of sampled points",
                          notes=["declare every hole of the part in [[task.hole]], or give a convex mesh"])
    return wrong
