"""Exact collision checking of a joint trajectory, independent of the SDF grid and the planner.

The planner optimises against an interpolated grid; this module is the second opinion that the
report trusts. It samples the trajectory densely in joint space and measures the distance from
every robot sphere to the exact obstacle geometry: closed-form for primitives, point-triangle
distance plus a winding-number inside test for meshes (numpy only; no spatial-index package).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from .scene import Obstacle, Scene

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


def mesh_distance(p: np.ndarray, mesh: trimesh.Trimesh, signed: bool = True) -> np.ndarray:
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


# ------------------------------------------------------------------------ trajectory check
@dataclass
class Contact:
    """Where a trajectory first comes within the margin of an obstacle."""

    time_fraction: float   # 0 at the first waypoint, 1 at the last
    segment: int           # index of the segment (waypoint i to i+1) holding the sample
    sphere: int            # index into the robot's spheres (attachment spheres come last)
    link: str              # robot link (or attachment name) carrying that sphere
    obstacle: str
    distance: float        # sphere surface to obstacle, m (negative: overlapping)
    penetration: float     # max(0, -distance)


@dataclass
class CheckResult:
    min_distance: float             # over all samples, spheres and obstacles (sphere surface), m
    collision_free: bool            # min_distance > margin
    first_contact: Contact | None
    per_waypoint: np.ndarray        # (T,) min distance at each waypoint
    per_segment: np.ndarray         # (T-1,) min distance over the dense samples of each segment
    n_samples: int
    ignored_spheres: list[int]      # spheres fixed to the base (no joint moves them): not checked


def densify(q: np.ndarray, max_joint_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear joint-space samples with no joint moving more than ``max_joint_step`` between two;
    returns the samples (N, dof) and their continuous waypoint index (N,) (i + s on segment i)."""
    samples, where = [q[:1]], [np.zeros(1)]
    for i in range(len(q) - 1):
        k = max(1, math.ceil(float(np.abs(q[i + 1] - q[i]).max()) / max_joint_step - 1e-9))
        s = np.arange(1, k + 1) / k
        samples.append(q[i] + s[:, None] * (q[i + 1] - q[i]))
        where.append(i + s)
    return np.concatenate(samples), np.concatenate(where)


def _sphere_names(robot, attachment, n_total: int) -> list[str]:
    names = list(getattr(robot, "sphere_link_names", []))
    extra = n_total - len(names)
    label = attachment.name if attachment is not None else "attachment"
    return names + [label] * extra


def fixed_spheres(robot, attachment=None) -> np.ndarray:
    """Indices of spheres that no joint moves (the base link): they touch the surface the robot
    stands on in every plan, and no plan can change that, so checking them only adds noise."""
    lower, upper = getattr(robot, "lower", None), getattr(robot, "upper", None)
    if not isinstance(lower, torch.Tensor) or not isinstance(upper, torch.Tensor):
        return np.zeros(0, dtype=np.int64)
    lo, hi = torch.clamp(lower, min=-math.pi), torch.clamp(upper, max=math.pi)
    q = torch.stack([0.25 * lo + 0.75 * hi, 0.75 * lo + 0.25 * hi])
    with torch.no_grad():
        centers, _ = robot.spheres(q, attachment)
    moved = (centers[0] - centers[1]).norm(dim=-1).cpu().numpy()
    return np.flatnonzero(moved < 1e-9)


def check_trajectory(robot, scene: Scene, q, attachment=None, max_joint_step: float = 0.01,
                     margin: float = 0.0, obstacle_poses: dict | None = None,
                     ignore_base: bool = True, batch: int = 512) -> CheckResult:
    """Check waypoints ``q`` (T, dof) against the exact scene geometry.

    ``robot`` needs ``spheres(q, attachment) -> (centers (N, S, 3), radii (S,))``,
    ``sphere_link_names`` and ``lower``/``upper``. ``obstacle_poses`` overrides the pose of
    movable obstacles by name. With ``ignore_base``, spheres that no joint moves are skipped.
    """
    if max_joint_step <= 0:
        raise ValueError("max_joint_step must be positive")
    q_np = torch.as_tensor(q).detach().cpu().to(torch.float64).numpy()
    if q_np.ndim != 2 or len(q_np) == 0:
        raise ValueError(f"q must be (T, dof) waypoints, got shape {tuple(q_np.shape)}")
    dense, where = densify(q_np, max_joint_step)
    poses = {o.name: o.pose_np for o in scene.obstacles}
    for name, pose in (obstacle_poses or {}).items():
        poses[scene.obstacle(name).name] = torch.as_tensor(pose).detach().cpu().double().numpy()

    best = np.full(len(dense), np.inf)
    best_sphere = np.zeros(len(dense), dtype=np.int64)
    best_obstacle = np.zeros(len(dense), dtype=np.int64)
    n_spheres = 0
    ignored = fixed_spheres(robot, attachment) if ignore_base else np.zeros(0, dtype=np.int64)
    lower = getattr(robot, "lower", None)
    device = lower.device if isinstance(lower, torch.Tensor) else None
    dtype = lower.dtype if isinstance(lower, torch.Tensor) else torch.float64
    with torch.no_grad():
        for s in range(0, len(dense), batch):
            qb = torch.from_numpy(dense[s:s + batch]).to(device=device, dtype=dtype)
            centers, radii = robot.spheres(qb, attachment)
            c = centers.detach().cpu().double().numpy()
            r = radii.detach().cpu().double().numpy()
            n_spheres = c.shape[1]
            # primitives first (closed form, cheap): their minimum bounds what a mesh can change
            dists: list[np.ndarray | None] = [None] * len(scene.obstacles)
            upper = np.full(len(c), np.inf)
            for k, o in enumerate(scene.obstacles):
                if o.kind != "mesh":
                    d = obstacle_distance(o, c, poses[o.name]) - r        # (n, S)
                    d[:, ignored] = np.inf
                    dists[k] = d
                    upper = np.minimum(upper, d.min(axis=1))
            for k, o in enumerate(scene.obstacles):
                if o.kind == "mesh":  # exact distances only where the bounding box could beat ``upper``
                    local = to_local(poses[o.name], c)
                    d = mesh_box_bound(o, local) - r
                    d[:, ignored] = np.inf
                    near = d <= upper[:, None]
                    if near.any():
                        d[near] = local_distance(o, local[near]) - np.broadcast_to(r, d.shape)[near]
                    dists[k] = d
                    upper = np.minimum(upper, d.min(axis=1))
            for k, d in enumerate(dists):   # in scene order, as one pass over all obstacles would
                j = d.argmin(axis=1)
                dmin = d[np.arange(len(d)), j]
                better = dmin < best[s:s + batch]
                best[s:s + batch] = np.where(better, dmin, best[s:s + batch])
                best_sphere[s:s + batch] = np.where(better, j, best_sphere[s:s + batch])
                best_obstacle[s:s + batch] = np.where(better, k, best_obstacle[s:s + batch])

    T = len(q_np)
    at_waypoint = np.isclose(where, np.round(where))
    per_waypoint = np.full(T, np.inf)
    np.minimum.at(per_waypoint, np.round(where[at_waypoint]).astype(int), best[at_waypoint])
    segment = np.minimum(np.ceil(where - 1e-9).astype(int) - 1, T - 2).clip(0)
    per_segment = np.full(max(T - 1, 0), np.inf)
    if T > 1:
        np.minimum.at(per_segment, segment[1:], best[1:])
        np.minimum.at(per_segment, np.arange(T - 1), per_waypoint[:-1])
    min_distance = float(best.min()) if scene.obstacles else math.inf
    contact = None
    hits = np.flatnonzero(best <= margin)
    if len(hits):
        i = int(hits[0])
        names = _sphere_names(robot, attachment, n_spheres)
        contact = Contact(time_fraction=float(where[i] / max(T - 1, 1)), segment=int(segment[i]),
                          sphere=int(best_sphere[i]), link=names[best_sphere[i]],
                          obstacle=scene.obstacles[best_obstacle[i]].name,
                          distance=float(best[i]), penetration=float(max(0.0, -best[i])))
    return CheckResult(min_distance, min_distance > margin, contact, per_waypoint, per_segment,
                       len(dense), ignored.tolist())
