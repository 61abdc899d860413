"""Exact distances to the scene's obstacles and certified bounds for rigid bodies (numpy only).

Closed form for primitives; point-triangle distance plus a winding-number sign for meshes. A
rigid body given by a surface cover with a proven radius per sample (``SampleTree``,
``ExactBody``) gets a certified lower bound of its distance to an obstacle, within the largest
cover radius of the exact one (``body_clearance``). ``checker`` measures configurations with
these and ``bodies`` (FCL); see docs/scenes.md, "Exact checker".
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .scene import Obstacle
from .spheres import mesh_surface_cover
from .trianglemesh import TriangleMesh

_PAIR_CHUNK = 65_536  # point x triangle pairs per numpy chunk (small: stays in cache)


# ------------------------------------------------------------------------ exact distances
def _norm3(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.sqrt(x * x + y * y + z * z)


def box_distance(p: np.ndarray, size: tuple[float, ...]) -> np.ndarray:
    """Signed distance to a centred box of full extents ``size`` (per-component ops: fast)."""
    return box_distance_xyz(p[..., 0], p[..., 1], p[..., 2], size)


def box_distance_xyz(x, y, z, size: tuple[float, ...]) -> np.ndarray:
    """``box_distance`` from coordinate components that broadcast against each other (the SDF
    build passes one 1-D axis per component, so an axis-aligned box costs no point array)."""
    qx, qy, qz = (np.abs(c) - 0.5 * size[k] for k, c in enumerate((x, y, z)))
    outside = _norm3(np.maximum(qx, 0.0), np.maximum(qy, 0.0), np.maximum(qz, 0.0))
    return outside + np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)


def sphere_distance(p: np.ndarray, radius: float) -> np.ndarray:
    return _norm3(p[..., 0], p[..., 1], p[..., 2]) - radius


def cylinder_distance(p: np.ndarray, radius: float, height: float) -> np.ndarray:
    """Signed distance to a centred cylinder with its axis along z."""
    return cylinder_distance_xyz(p[..., 0], p[..., 1], p[..., 2], radius, height)


def cylinder_distance_xyz(x, y, z, radius: float, height: float) -> np.ndarray:
    dr = np.sqrt(x * x + y * y) - radius
    dz = np.abs(z) - 0.5 * height
    outside = np.sqrt(np.maximum(dr, 0.0) ** 2 + np.maximum(dz, 0.0) ** 2)
    return np.minimum(np.maximum(dr, dz), 0.0) + outside


def primitive_distance_xyz(obstacle: Obstacle, x, y, z) -> np.ndarray:
    """Exact signed distance of a primitive from local coordinate components (broadcasting)."""
    kind, size = obstacle.kind, obstacle.size
    if kind == "box":
        return box_distance_xyz(x, y, z, size)
    if kind == "sphere":
        return _norm3(x, y, z) - size[0]
    if kind == "cylinder":
        return cylinder_distance_xyz(x, y, z, size[0], size[1])
    if kind == "plane":
        return np.broadcast_to(z, np.broadcast_shapes(np.shape(x), np.shape(y), np.shape(z))).copy()
    raise ValueError(f"not a primitive: {kind}")


def _chunks(n_points: int, n_faces: int):
    step = max(1, _PAIR_CHUNK // max(1, n_faces))
    return ((s, min(n_points, s + step)) for s in range(0, n_points, step))


def triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Unsigned distance from points (N, 3) to their nearest triangle of ``tri`` (F, 3, 3).

    Every point-triangle term is written with dot products against per-triangle vectors, so the
    work per chunk is a few (n, 3) @ (3, F) products (no (n, F, 3) temporaries).
    """
    p = np.asarray(p, dtype=np.float64)
    out = np.empty(len(p))
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    area2 = (n * n).sum(-1)
    ok = area2 > 1e-30
    n_unit = n / np.sqrt(np.where(ok, area2, 1.0))[:, None]
    edges = [(u, v - u) for u, v in ((a, b), (b, c), (c, a))]
    inward = [np.cross(n, e) for _, e in edges]                  # points into the triangle
    for s, e_ in _chunks(len(p), len(tri)):
        x = p[s:e_]
        xx = (x * x).sum(-1)[:, None]
        best = np.full((len(x), len(tri)), np.inf)
        inside = np.broadcast_to(ok, best.shape).copy()
        for (u, e), m in zip(edges, inward):
            we = x @ e.T - (u * e).sum(-1)                        # (x - u) . e
            ee = np.maximum((e * e).sum(-1), 1e-300)
            t = np.clip(we / ee, 0.0, 1.0)
            ww = xx - 2 * x @ u.T + (u * u).sum(-1)               # |x - u|^2
            best = np.minimum(best, ww - 2 * t * we + t * t * ee)
            inside &= x @ m.T - (u * m).sum(-1) >= 0
        height = x @ n_unit.T - (a * n_unit).sum(-1)
        best = np.where(inside, np.minimum(best, height * height), best)
        out[s:e_] = np.sqrt(np.maximum(best.min(axis=1), 0.0))
    return out


def winding_number(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Generalised winding number of a triangle soup around points (N, 3): 1 inside, 0 outside.

    Sum of signed solid angles (Van Oosterom-Strackee) over 4 pi, with the triple product and
    the dot products expanded so that they are matrix products with the query points.
    """
    p = np.asarray(p, dtype=np.float64)
    out = np.empty(len(p))
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    triple = np.einsum("fk,fk->f", a, np.cross(b, c))
    normal_sum = np.cross(a, b) + np.cross(b, c) + np.cross(c, a)
    dot = lambda u, v: (u * v).sum(-1)  # noqa: E731
    for s, e in _chunks(len(p), len(tri)):
        x = p[s:e]
        xx = (x * x).sum(-1)[:, None]
        xa, xb, xc = x @ a.T, x @ b.T, x @ c.T
        la = np.sqrt(np.maximum(xx - 2 * xa + dot(a, a), 0.0))
        lb = np.sqrt(np.maximum(xx - 2 * xb + dot(b, b), 0.0))
        lc = np.sqrt(np.maximum(xx - 2 * xc + dot(c, c), 0.0))
        ab = dot(a, b) - xa - xb + xx
        ac = dot(a, c) - xa - xc + xx
        bc = dot(b, c) - xb - xc + xx
        det = triple - x @ normal_sum.T
        den = la * lb * lc + ab * lc + ac * lb + bc * la
        out[s:e] = np.arctan2(det, den).sum(axis=1) / (2 * math.pi)
    return out


def mesh_distance(p: np.ndarray, mesh: TriangleMesh, signed: bool = True) -> np.ndarray:
    """Distance to a mesh surface, negative inside when ``signed`` (watertight meshes only)."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    d = triangle_distance(p, tri)
    if signed:  # a closed mesh lies inside its bounding box: only points in the box can be inside
        lo, hi = (np.asarray(b, dtype=np.float64) for b in mesh.bounds)
        inb = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=-1))
        if len(inb):
            d[inb] = np.where(winding_number(p[inb], tri) > 0.5, -d[inb], d[inb])
    return d


def mesh_box_bound(obstacle: Obstacle, p_local: np.ndarray) -> np.ndarray:
    """A lower bound of a mesh's (signed or unsigned) distance: the signed distance to its
    axis-aligned bounding box in its own frame (the mesh lies inside the box)."""
    lo, hi = (np.asarray(b, dtype=np.float64) for b in obstacle.mesh.bounds)
    c, size = 0.5 * (lo + hi), tuple((hi - lo).tolist())
    return box_distance_xyz(p_local[..., 0] - c[0], p_local[..., 1] - c[1], p_local[..., 2] - c[2], size)


def local_distance(obstacle: Obstacle, p_local: np.ndarray) -> np.ndarray:
    """Exact signed distance of points given in the obstacle's own frame."""
    kind, size = obstacle.kind, obstacle.size
    if kind == "box":
        return box_distance(p_local, size)
    if kind == "sphere":
        return sphere_distance(p_local, size[0])
    if kind == "cylinder":
        return cylinder_distance(p_local, size[0], size[1])
    if kind == "plane":
        return p_local[..., 2].copy()
    flat = p_local.reshape(-1, 3)
    return mesh_distance(flat, obstacle.mesh, signed=not obstacle.surface_only).reshape(p_local.shape[:-1])


def to_local(pose: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Base-frame points into the frame of ``pose`` (4x4): R^T (p - t)."""
    return (p - pose[:3, 3]) @ pose[:3, :3]


def obstacle_distance(obstacle: Obstacle, p: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
    """Exact signed distance (m) of base-frame points (..., 3) to one obstacle."""
    pose = obstacle.pose_np if pose is None else pose
    return local_distance(obstacle, to_local(pose, np.asarray(p, dtype=np.float64)))


# ------------------------------------------------------------------------ exact rigid bodies
@dataclass(frozen=True)
class SampleTree:
    """Surface samples of a rigid body with a proven cover radius each (every surface point lies
    within ``cover[i]`` of some ``points[i]``; see ``spheres.box_surface_cover`` etc.), ordered
    along a balanced binary tree: level l has 2^l nodes, node k of level l holds the samples of
    nodes 2k and 2k+1 of level l+1. Each node has a representative sample ``rep[l][k]`` (the one
    nearest its box centre) and a ball about it (radius ``reach[l][k]``) that holds the cover
    balls of all its samples. The last level's nodes are the leaves (``bounds``)."""

    points: np.ndarray          # (M, 3) in tree order
    cover: np.ndarray           # (M,)
    rep: list[np.ndarray]       # per level (2^l,) sample index
    reach: list[np.ndarray]     # per level (2^l,)
    bounds: np.ndarray          # (2^L + 1,) leaf k = samples bounds[k]:bounds[k+1]

    @staticmethod
    def build(points: np.ndarray, cover: np.ndarray, leaf: int = 4) -> "SampleTree":
        """Split every node at the median of its longest box side, level by level (vectorised)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cov = np.broadcast_to(np.asarray(cover, dtype=np.float64), (len(pts),)).copy()
        depth = max(0, math.ceil(math.log2(len(pts) / leaf))) if len(pts) > leaf else 0
        bounds = np.array([0, len(pts)])
        levels = []
        for level in range(depth + 1):
            owner = np.repeat(np.arange(len(bounds) - 1), np.diff(bounds))
            lo = np.minimum.reduceat(pts, bounds[:-1], axis=0)
            hi = np.maximum.reduceat(pts, bounds[:-1], axis=0)
            levels.append((bounds, owner, 0.5 * (lo + hi)))
            if level == depth:
                break
            axis = np.argmax(hi - lo, axis=1)
            width = np.maximum((hi - lo)[np.arange(len(axis)), axis], 1e-300)
            along = (pts[np.arange(len(pts)), axis[owner]] - lo[owner, axis[owner]]) / width[owner]
            order = np.argsort(owner + 0.5 * along)      # by node, then along its longest side
            pts, cov = pts[order], cov[order]
            mids = (bounds[:-1] + bounds[1:]) // 2
            bounds = np.insert(bounds, np.arange(1, len(bounds)), mids)
        # the splits reorder the samples only within nodes: every level's ranges hold in the
        # final order, so representatives and reaches are computed once everything is sorted
        rep, reach = [], []
        for bounds_l, owner, center in levels:
            off = ((pts - center[owner]) ** 2).sum(1)
            first = np.argsort(owner + 0.5 * off / (off.max() + 1e-300))[bounds_l[:-1]]
            rep.append(first)
            reach.append(np.maximum.reduceat(np.linalg.norm(pts - pts[first][owner], axis=1) + cov, bounds_l[:-1]))
        return SampleTree(pts, cov, rep, reach, bounds)

    def lower_bound(self, distance, rot: np.ndarray, trans: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Per pose n (tree frame -> obstacle frame: x -> rot[n] x + trans[n]), the minimum over
        samples of ``distance(x_i) - cover_i``, a lower bound of the body's distance to the
        obstacle (``distance`` is 1-Lipschitz). Branch and bound over the tree: a node's
        representative gives an upper bound (its own value) and a lower bound (its distance
        minus the node's reach) of the node's minimum; nodes whose lower bound exceeds ``tau``
        or another node's upper bound are dropped, so entries that would not come below
        ``tau[n]`` may be returned as inf."""
        m = len(rot)
        out = np.full(m, np.inf)
        tau = np.array(tau, dtype=np.float64, copy=True)
        cfg, node = np.arange(m), np.zeros(m, dtype=np.int64)
        last = len(self.rep) - 1
        for level, (rep, reach) in enumerate(zip(self.rep, self.reach)):
            if len(cfg) == 0:
                return out
            i = rep[node]
            d = distance(np.einsum("kij,kj->ki", rot[cfg], self.points[i]) + trans[cfg])
            _group_min(d - self.cover[i], cfg, out)
            keep = d - reach[node] < np.minimum(tau, out)[cfg]
            cfg, node = cfg[keep], node[keep]
            if level < last:
                cfg, node = np.repeat(cfg, 2), (2 * node[:, None] + np.arange(2)).ravel()
        counts = self.bounds[node + 1] - self.bounds[node]
        cfg = np.repeat(cfg, counts)
        idx = np.repeat(self.bounds[node] - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        for s in range(0, len(idx), _PAIR_CHUNK):
            c, i = cfg[s:s + _PAIR_CHUNK], idx[s:s + _PAIR_CHUNK]
            v = distance(np.einsum("kij,kj->ki", rot[c], self.points[i]) + trans[c]) - self.cover[i]
            _group_min(v, c, out)
        return out

    @property
    def ball(self) -> tuple[np.ndarray, float]:
        """A ball holding every sample's cover ball (hence the surface and the solid it bounds)."""
        return self.points[self.rep[0][0]], float(self.reach[0][0])


def _group_min(values: np.ndarray, groups: np.ndarray, out: np.ndarray) -> None:
    """out[g] = min(out[g], values of group g) for sorted ``groups``."""
    if len(values) == 0:
        return
    starts = np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]])
    g = groups[starts]
    out[g] = np.minimum(out[g], np.minimum.reduceat(values, starts))


@dataclass(frozen=True)
class ExactBody:
    """The exact geometry of a rigid body (a tool) in its own frame, for the checker.

    ``tree`` covers its surface (measured against primitive obstacles, whose distance is closed
    form); ``sdf`` is its signed distance (measured on the surface cover of a mesh obstacle,
    ``mesh_cover``; unsigned for a mesh part whose inside is unknown); ``references`` are points
    in the body, one or more in each connected part (to find a body wholly inside a mesh
    obstacle). ``accuracy`` is the largest cover radius of a body sample, which bounds how far
    the checker's distance of the body can lie below the exact one (``MESH_COVER`` for mesh
    obstacles)."""

    tree: SampleTree
    sdf: Callable[[np.ndarray], np.ndarray]
    references: np.ndarray
    accuracy: float


MESH_COVER = 0.001   # m: cover radius of the surface samples of a mesh obstacle (see ExactBody)
_mesh_covers: dict[int, tuple[weakref.ref, SampleTree]] = {}


def mesh_cover(obstacle: Obstacle) -> SampleTree:
    """The surface cover of a mesh obstacle (its own frame), built once per mesh."""
    key = id(obstacle.mesh)
    hit = _mesh_covers.get(key)
    if hit is not None and hit[0]() is obstacle.mesh:
        return hit[1]
    tree = SampleTree.build(*mesh_surface_cover(obstacle.mesh.triangles, MESH_COVER))
    _mesh_covers[key] = (weakref.ref(obstacle.mesh), tree)
    return tree


def reference_points(obstacle: Obstacle, pose: np.ndarray) -> np.ndarray:
    """Base-frame points in a primitive obstacle (its centre; none for a plane): a bounded
    obstacle that meets a body but not the body's surface lies inside the body, centre too."""
    if obstacle.kind == "plane":
        return np.zeros((0, 3))
    return pose[None, :3, 3].copy()


def body_clearance(body: ExactBody, frames: np.ndarray, obstacle: Obstacle, pose: np.ndarray | None = None,
                   tau: np.ndarray | None = None) -> np.ndarray:
    """Certified lower bound of the signed distance from ``body`` placed at ``frames`` (n, 4, 4)
    to ``obstacle``: within ``body.accuracy`` (``MESH_COVER`` for a mesh obstacle) below the
    exact distance when they are apart, <= 0 when they meet. Values that would not come below
    ``tau`` (n,) may be returned as inf."""
    pose = obstacle.pose_np if pose is None else pose
    frames = np.asarray(frames, dtype=np.float64)
    out = surface_clearance(body, frames, obstacle, pose, tau)
    return np.minimum(out, containment(body, frames, obstacle, pose))


def surface_clearance(body: ExactBody, frames: np.ndarray, obstacle: Obstacle, pose: np.ndarray,
                      tau: np.ndarray | None = None) -> np.ndarray:
    """The surface part of ``body_clearance``. Against a primitive: the obstacle's closed-form
    distance on the body's surface cover. Against a mesh (whose distance costs a pass over its
    triangles per point) the other way round: the body's distance on the mesh's surface cover.
    When the two are apart both equal the distance between them, less at most the cover
    radius; when they meet, some surface point of one lies in the other, so both are <= 0
    unless one lies wholly inside the other (``containment``)."""
    tau = np.full(len(frames), np.inf) if tau is None else np.asarray(tau, dtype=np.float64)
    rf, tf = frames[:, :3, :3], frames[:, :3, 3]
    if obstacle.kind == "mesh":
        rot = np.einsum("nji,jk->nik", rf, pose[:3, :3])                      # R_f^T R_o
        trans = np.einsum("nji,nj->ni", rf, pose[:3, 3] - tf)                  # R_f^T (t_o - t_f)
        return mesh_cover(obstacle).lower_bound(body.sdf, rot, trans, tau)
    rot = np.einsum("ji,njk->nik", pose[:3, :3], rf)                            # R_o^T R_f
    trans = (tf - pose[:3, 3]) @ pose[:3, :3]                                  # R_o^T (t_f - t_o)
    return body.tree.lower_bound(lambda x: local_distance(obstacle, x), rot, trans, tau)


def containment(body: ExactBody, frames: np.ndarray, obstacle: Obstacle, pose: np.ndarray) -> np.ndarray:
    """Where one lies wholly inside the other, which no surface sample sees: a primitive
    obstacle's centre inside the body (the body's signed distance there), or a reference point
    of the body inside a closed mesh obstacle (the mesh's signed distance there); else inf."""
    out = np.full(len(frames), np.inf)
    if obstacle.kind == "mesh":
        if obstacle.surface_only:
            return out
        refs = np.einsum("nij,kj->nki", frames[:, :3, :3], body.references) + frames[:, None, :3, 3]
        local = to_local(pose, refs)
        rows, cols = np.nonzero(mesh_box_bound(obstacle, local) < 0)     # only there can it be inside
        if len(rows):
            depth = mesh_distance(local[rows, cols], obstacle.mesh, signed=True)
            inside = depth < 0
            np.minimum.at(out, rows[inside], depth[inside])
        return out
    refs = reference_points(obstacle, pose)
    if not len(refs):
        return out
    # obstacle points in the body frame; only those in the ball that holds the body can be inside
    local = np.einsum("nji,nkj->nki", frames[:, :3, :3], refs[None] - frames[:, None, :3, 3])
    center, radius = body.tree.ball
    rows, cols = np.nonzero(((local - center) ** 2).sum(-1) <= radius * radius)
    if len(rows):
        depth = body.sdf(local[rows, cols])
        inside = depth < 0
        np.minimum.at(out, rows[inside], depth[inside])
    return out
