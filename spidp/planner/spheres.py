"""Collision spheres for robot links: the TOML sidecar format and automatic fitting.

Sidecar format (centres in the link frame, metres)::

    [[shoulder_link]]
    center = [0.0, 0.0, 0.0]
    radius = 0.07

Fitting covers a shape with balls by greedy 2-means splitting of points sampled on its surface
and inside it: every sample lies in some ball, and each radius gets a margin of the sample
spacing so the union encloses the solid, not just the samples. ``fit_cover`` makes that a
guarantee: its samples come from a surface cover with a proven covering radius per sample
(``box_surface_cover``, ``cylinder_surface_cover``, ``segment_cover``, ``mesh_surface_cover``),
and each ball grows by the radius of the cells it holds.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError
from spidp.lang.tomlpos import TomlFile
from .trianglemesh import TriangleMesh

if TYPE_CHECKING:   # the type only: trimesh is imported where sampling and URDF meshes need it
    import trimesh

__all__ = ["SphereSet", "fit_spheres", "fit_points", "fit_cover", "inside_mesh", "load_sphere_toml", "dump_sphere_toml",
           "fit_link_spheres", "collision_meshes", "box_surface_cover", "cylinder_surface_cover", "segment_cover",
           "mesh_surface_cover"]


@dataclass(frozen=True)
class SphereSet:
    """Spheres with the link each belongs to; centres in that link's frame."""

    link_names: list[str]
    centers: Tensor  # (S, 3)
    radii: Tensor    # (S,)

    @staticmethod
    def empty() -> "SphereSet":
        return SphereSet([], torch.zeros(0, 3, dtype=torch.float64), torch.zeros(0, dtype=torch.float64))

    def to(self, device, dtype) -> "SphereSet":
        return SphereSet(list(self.link_names), self.centers.to(device, dtype), self.radii.to(device, dtype))


def load_sphere_toml(path: Path, known_links: list[str]) -> SphereSet:
    """Read a sidecar; unknown link names and malformed entries are ConfigErrors."""
    if not path.is_file():
        raise ConfigError(f"sphere file not found: {path}", path=str(path))
    doc = TomlFile.read(path, "sphere file")
    names, centers, radii = [], [], []
    for link, entries in doc.data.items():
        if link not in known_links:
            raise doc.error(f"sphere file names link '{link}', which is not on the chain", (link,),
                            [f"chain links: {', '.join(known_links)}"])
        if not isinstance(entries, list):
            raise doc.error(f"'{link}' must be an array of tables [[{link}]]", (link,))
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict):
                raise doc.error(f"{link}[{i}] must be a table with center and radius ([[{link}]]), got {entry!r}",
                                (link, i), value=True)
            c, r = entry.get("center"), entry.get("radius")
            if not (isinstance(c, list) and len(c) == 3 and all(isinstance(x, (int, float)) for x in c)):
                raise doc.error(f"{link}[{i}].center must be a list of 3 numbers", (link, i, "center"))
            if not isinstance(r, (int, float)) or r <= 0:
                raise doc.error(f"{link}[{i}].radius must be a positive number", (link, i, "radius"))
            names.append(link)
            centers.append([float(x) for x in c])
            radii.append(float(r))
    if not names:
        return SphereSet.empty()
    return SphereSet(names, torch.tensor(centers, dtype=torch.float64), torch.tensor(radii, dtype=torch.float64))


def dump_sphere_toml(spheres: SphereSet, header: str = "") -> str:
    """Render a SphereSet in the sidecar format (links in first-seen order)."""
    lines = [f"# {h}" for h in header.splitlines()]
    for link, c, r in zip(spheres.link_names, spheres.centers.tolist(), spheres.radii.tolist()):
        lines += ["", f"[[{link}]]", f"center = [{c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}]", f"radius = {r:.4f}"]
    return "\n".join(lines) + "\n"


def inside_mesh(mesh: TriangleMesh | trimesh.Trimesh, points: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Inside test by the generalised winding number (solid angles); needs no rtree/embree."""
    tri = np.asarray(mesh.triangles)  # (F, 3, 3)
    out = np.empty(len(points), dtype=bool)
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk]
        a, b, c = (tri[None, :, k, :] - p[:, None, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la \
            + np.einsum("pfi,pfi->pf", c, a) * lb
        winding = np.arctan2(det, den).sum(1) / (2 * np.pi)
        out[s:s + chunk] = np.abs(winding) > 0.5
    return out


def _sample_solid(mesh: TriangleMesh | trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Surface samples plus interior samples (watertight meshes); returns points and spacing."""
    import trimesh   # its surface sampling: fitting only, kept off the planner's start-up
    tm = mesh.to_trimesh() if isinstance(mesh, TriangleMesh) else mesh
    surface, _ = trimesh.sample.sample_surface(tm, n, seed=int(rng.integers(1 << 31)))
    spacing = math.sqrt(mesh.area / n)
    pts = [np.asarray(surface), np.asarray(mesh.vertices)]
    if mesh.is_watertight:
        lo, hi = mesh.bounds
        cand = rng.uniform(lo, hi, size=(n, 3))
        pts.append(cand[inside_mesh(mesh, cand)])
    return np.concatenate(pts), spacing


def _enclosing_ball(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Near-minimal ball around points (box centre refined by Badoiu-Clarkson steps)."""
    c = 0.5 * (points.min(0) + points.max(0))
    for i in range(1, 60):
        far = points[np.argmax(((points - c) ** 2).sum(1))]
        c = c + (far - c) / (i + 1)
    best = 0.5 * (points.min(0) + points.max(0))
    if np.sqrt(((points - best) ** 2).sum(1).max()) < np.sqrt(((points - c) ** 2).sum(1).max()):
        c = best
    return c, float(np.sqrt(((points - c) ** 2).sum(1).max()))


def _split(points: np.ndarray) -> np.ndarray:
    """Two-means split initialised across the principal axis: a boolean mask, True = first half."""
    mean = points.mean(0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    proj = (points - mean) @ vt[0]
    label = proj > 0
    for _ in range(10):
        if label.all() or (~label).all():
            break
        a, b = points[label].mean(0), points[~label].mean(0)
        new = ((points - a) ** 2).sum(1) < ((points - b) ** 2).sum(1)
        if (new == label).all():
            break
        label = new
    if label.all() or (~label).all():
        label = proj > np.median(proj)
    return label


def _clusters(points: np.ndarray, max_spheres: int) -> tuple[list[np.ndarray], list[tuple[np.ndarray, float]]]:
    """Greedy splitting, largest ball first: the index arrays of at most ``max_spheres`` clusters
    and each one's near-minimal enclosing ball."""
    clusters = [np.arange(len(points))]
    balls = [_enclosing_ball(points)]
    while len(clusters) < max_spheres:
        k = int(np.argmax([r for _, r in balls]))
        if len(clusters[k]) < 8:
            break
        idx = clusters.pop(k)
        balls.pop(k)
        first = _split(points[idx])
        for part in (idx[first], idx[~first]):
            clusters.append(part)
            balls.append(_enclosing_ball(points[part]))
    return clusters, balls


def fit_points(points: np.ndarray, max_spheres: int, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Cover every point with at most ``max_spheres`` balls, splitting the largest ball first."""
    _, balls = _clusters(points, max_spheres)
    centers = np.stack([c for c, _ in balls])
    radii = np.array([r + margin for _, r in balls])
    return centers, radii


def fit_cover(points: np.ndarray, cover: np.ndarray, max_spheres: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_spheres`` balls whose union holds every ball (points[i], cover[i]).

    With a surface cover (every surface point within cover[i] of some points[i], see
    ``box_surface_cover`` etc.) the union therefore holds the whole surface: a surface point p
    near sample s of the cluster of ball (c, r) has |p - c| <= |p - s| + |s - c| <= r, since
    r = max over the cluster of |s - c| + cover(s). A proof, not a sampled check."""
    points = np.asarray(points, dtype=np.float64)
    cover = np.broadcast_to(np.asarray(cover, dtype=np.float64), (len(points),))
    clusters, balls = _clusters(points, max_spheres)
    centers = np.stack([c for c, _ in balls])
    radii = np.array([float((np.linalg.norm(points[i] - c, axis=1) + cover[i]).max())
                      for i, (c, _) in zip(clusters, balls)])
    return centers, radii


# ------------------------------------------------------------- surface covers with a proven radius
# Each returns sample points and, per point, a radius such that every surface point lies within
# that radius of some sample (the cell of the sample around it): these feed ``fit_cover`` and the
# exact checker's lower bounds (``checker.SampleTree``).
def _cells(length: float, step: float) -> tuple[np.ndarray, float]:
    """Centres of ceil(length / step) equal cells of [-length/2, length/2], and the cell width."""
    n = max(1, math.ceil(length / step - 1e-9))
    width = length / n
    return -0.5 * length + width * (np.arange(n) + 0.5), width


def box_surface_cover(size, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The six faces of a centred box of full extents ``size`` cut into rectangular cells of
    half-diagonal <= h; each cell's centre covers it with radius = its half-diagonal."""
    size = [float(v) for v in size]
    points, cover = [], []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        ui, wi = _cells(size[i], math.sqrt(2.0) * h)
        uj, wj = _cells(size[j], math.sqrt(2.0) * h)
        gi, gj = (g.ravel() for g in np.meshgrid(ui, uj, indexing="ij"))
        for side in (-0.5, 0.5):
            p = np.empty((len(gi), 3))
            p[:, k], p[:, i], p[:, j] = side * size[k], gi, gj
            points.append(p)
            cover.append(np.full(len(gi), 0.5 * math.hypot(wi, wj)))
    return np.concatenate(points), np.concatenate(cover)


def _disk_cover(radius: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A disk of ``radius`` in the plane z = 0 cut into annular sectors, centres at the sector's
    mid radius and angle. The farthest sector point from its centre is a corner (the squared
    distance is convex in the radius and grows with the angle difference), so the corner
    distance is the sector's exact covering radius."""
    points, cover = [], []
    n_rings = max(1, math.ceil(radius / (math.sqrt(2.0) * h) - 1e-9))
    edges = np.linspace(0.0, radius, n_rings + 1)
    for r0, r1 in zip(edges[:-1], edges[1:]):
        rm = 0.5 * (r0 + r1)
        n = 1
        while True:
            half = math.pi / n
            far = max(math.sqrt(max(rc * rc + rm * rm - 2.0 * rc * rm * math.cos(half), 0.0)) for rc in (r0, r1))
            if far <= h or n > 1 << 20:
                break
            n *= 2
        theta = (np.arange(n) + 0.5) * 2.0 * math.pi / n
        points.append(np.stack((rm * np.cos(theta), rm * np.sin(theta), np.zeros(n)), -1))
        cover.append(np.full(n, far))
    return np.concatenate(points), np.concatenate(cover)


def cylinder_surface_cover(radius: float, length: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A centred cylinder (axis z): side cells of angle dt and height dz, whose points are within
    sqrt((2 r sin(dt/4))^2 + (dz/2)^2) of the cell centre, plus the two end disks."""
    n_theta = max(3, math.ceil(math.pi / (2.0 * math.asin(min(1.0, h / (2.0 * math.sqrt(2.0) * radius))))))
    theta = (np.arange(n_theta) + 0.5) * 2.0 * math.pi / n_theta
    z, dz = _cells(length, math.sqrt(2.0) * h)
    tt, zz = (g.ravel() for g in np.meshgrid(theta, z, indexing="ij"))
    side = np.stack((radius * np.cos(tt), radius * np.sin(tt), zz), -1)
    side_cover = math.hypot(2.0 * radius * math.sin(math.pi / (2.0 * n_theta)), 0.5 * dz)
    disk, disk_cover = _disk_cover(radius, h)
    points = [side] + [disk + [0.0, 0.0, s * 0.5 * length] for s in (-1.0, 1.0)]
    cover = [np.full(len(side), side_cover), disk_cover, disk_cover]
    return np.concatenate(points), np.concatenate(cover)


def segment_cover(length: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A centred segment along z in pieces of length <= 2 h: piece midpoints, radius half a piece."""
    if length <= 0:
        return np.zeros((1, 3)), np.zeros(1)
    z, width = _cells(length, 2.0 * h)
    return np.stack((np.zeros_like(z), np.zeros_like(z), z), -1), np.full(len(z), 0.5 * width)


def mesh_surface_cover(triangles: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Cover radius h for every triangle (F, 3, 3): its plane is cut into squares of half-diagonal
    h (axes along its longest edge), and each square that comes within h of the triangle gets
    the triangle's point nearest the square's centre c as its sample t. Every point x of the
    triangle in that square is within h of t: t is the projection of c onto the (convex)
    triangle, so (x - t).(c - t) <= 0 and |x - t| <= |x - c| <= h. About one sample per 2 h^2
    of area, plus a row along each edge (uniform subdivision would need n^2 per skinny triangle)."""
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    edges = np.stack([tri[:, (k + 1) % 3] - tri[:, k] for k in range(3)], 1)
    k = np.linalg.norm(edges, axis=2).argmax(1)           # start at the longest edge
    idx = np.stack([k, (k + 1) % 3, (k + 2) % 3], 1)
    tri = np.take_along_axis(tri, idx[:, :, None], 1)
    a = tri[:, 0]
    ab, ac = tri[:, 1] - a, tri[:, 2] - a
    length = np.linalg.norm(ab, axis=1)
    point = length < 1e-15                                # all three vertices coincide
    u = ab / np.where(point, 1.0, length)[:, None]
    v = ac - (ac * u).sum(1)[:, None] * u
    height = np.linalg.norm(v, axis=1)
    v = v / np.where(height > 1e-15, height, 1.0)[:, None]
    cx = (ac * u).sum(1)                                  # C = (cx, height) in (u, v) coordinates
    side = math.sqrt(2.0) * h
    nx = np.maximum(1, np.ceil(length / side - 1e-9)).astype(np.int64)
    ny = np.maximum(1, np.ceil(height / side - 1e-9)).astype(np.int64)
    owner = np.repeat(np.arange(len(tri)), nx * ny)
    cell = np.arange(len(owner)) - np.repeat(np.cumsum(nx * ny) - nx * ny, nx * ny)
    px = (cell // ny[owner] + 0.5) * (length / nx)[owner]
    py = (cell % ny[owner] + 0.5) * (height / ny)[owner]
    qx, qy = _nearest_on_triangle(px, py, length[owner], cx[owner], height[owner])
    keep = (px - qx) ** 2 + (py - qy) ** 2 <= h * h
    o = owner[keep]
    points = a[o] + qx[keep, None] * u[o] + qy[keep, None] * v[o]
    points = np.concatenate((points, a[point]))
    return points, np.full(len(points), float(h))


def _nearest_on_triangle(px, py, bx, cx, cy):
    """Nearest point of the planar triangle (0, 0), (bx, 0), (cx, cy), cy >= 0, to points (px, py)."""
    corners = [(0.0 * bx, 0.0 * bx), (bx, 0.0 * bx), (cx, cy)]
    best = (np.full(px.shape, np.inf), px.copy(), py.copy())
    for i in range(3):
        (x0, y0), (x1, y1) = corners[i], corners[(i + 1) % 3]
        ex, ey = x1 - x0, y1 - y0
        t = np.clip(((px - x0) * ex + (py - y0) * ey) / np.maximum(ex * ex + ey * ey, 1e-300), 0.0, 1.0)
        qx, qy = x0 + t * ex, y0 + t * ey
        d = (px - qx) ** 2 + (py - qy) ** 2
        closer = d < best[0]
        best = (np.where(closer, d, best[0]), np.where(closer, qx, best[1]), np.where(closer, qy, best[2]))
    # inside: left of all three edges (the triangle is counter-clockwise since cy >= 0)
    left_bc = (cx - bx) * py - cy * (px - bx) >= 0
    left_ca = -cx * (py - cy) + cy * (px - cx) >= 0
    inside = (py >= 0) & left_bc & left_ca & (cy > 0)
    return np.where(inside, px, best[1]), np.where(inside, py, best[2])


def fit_spheres(mesh: TriangleMesh | trimesh.Trimesh, max_spheres: int = 8, n_samples: int = 4000,
                seed: int = 0) -> tuple[Tensor, Tensor]:
    """Balls (centres (K, 3), radii (K,), float64) whose union encloses ``mesh``."""
    pts, spacing = _sample_solid(mesh, n_samples, np.random.default_rng(seed))
    centers, radii = fit_points(pts, max_spheres, margin=spacing)
    return torch.from_numpy(centers), torch.from_numpy(radii)


def _origin_matrix(el: ET.Element | None) -> np.ndarray:
    if el is None:
        return np.eye(4)
    xyz = [float(v) for v in (el.get("xyz") or "0 0 0").split()]
    r, p, y = [float(v) for v in (el.get("rpy") or "0 0 0").split()]
    import trimesh   # URDF collision geometry only (fitting a robot's spheres), off the planner's start-up
    m = trimesh.transformations.euler_matrix(r, p, y, "sxyz")
    m[:3, 3] = xyz
    return m


def _resolve_mesh(filename: str, base_dir: Path) -> Path:
    rel = filename
    for prefix in ("file://", "package://"):
        if rel.startswith(prefix):
            rel = rel[len(prefix):]
    candidates = [Path(rel)] if Path(rel).is_absolute() else [base_dir / rel]
    if filename.startswith("package://"):  # drop the package name, try the URDF's dir and its parents
        tail = Path(*Path(rel).parts[1:]) if len(Path(rel).parts) > 1 else Path(rel)
        candidates += [d / tail for d in (base_dir, *base_dir.parents)]
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(f"collision mesh not found: {filename}", notes=[f"looked in: {candidates[0]}"])


def collision_meshes(urdf_root: ET.Element, base_dir: Path) -> dict[str, list[trimesh.Trimesh]]:
    """Every link's <collision> geometry as trimesh meshes in the link frame."""
    import trimesh   # URDF collision geometry only (fitting a robot's spheres), off the planner's start-up
    out: dict[str, list[trimesh.Trimesh]] = {}
    for link in urdf_root.findall("link"):
        meshes = []
        for col in link.findall("collision"):
            geo = col.find("geometry")
            shape = None if geo is None else next(iter(geo), None)
            if shape is None:
                continue
            if shape.tag == "box":
                m = trimesh.creation.box(extents=[float(v) for v in shape.get("size", "0 0 0").split()])
            elif shape.tag == "cylinder":
                m = trimesh.creation.cylinder(radius=float(shape.get("radius")), height=float(shape.get("length")),
                                              sections=48)
            elif shape.tag == "sphere":
                m = trimesh.creation.icosphere(subdivisions=3, radius=float(shape.get("radius")))
            elif shape.tag == "mesh":
                path = _resolve_mesh(shape.get("filename", ""), base_dir)
                try:
                    m = trimesh.load(path, force="mesh")
                except Exception as exc:  # trimesh raises many types for unreadable files
                    raise ConfigError(f"cannot read collision mesh {path}: {exc}") from None
                if shape.get("scale"):
                    m.apply_scale([float(v) for v in shape.get("scale").split()])
            else:
                raise ConfigError(f"link '{link.get('name')}': unsupported collision geometry <{shape.tag}>")
            m.apply_transform(_origin_matrix(col.find("origin")))
            meshes.append(m)
        if meshes:
            out[link.get("name")] = meshes
    return out


def fit_link_spheres(urdf_root: ET.Element, base_dir: Path, chain_links: list[str],
                     spheres_per_link: int = 8) -> SphereSet:
    """Fit spheres to the <collision> geometry of each link on the chain."""
    names, centers, radii = [], [], []
    rng = np.random.default_rng(0)
    for link, meshes in collision_meshes(urdf_root, base_dir).items():
        if link not in chain_links:
            continue
        samples = [_sample_solid(m, 3000, rng) for m in meshes]
        pts = np.concatenate([p for p, _ in samples])
        c, r = fit_points(pts, spheres_per_link, margin=max(s for _, s in samples))
        names += [link] * len(r)
        centers.append(c)
        radii.append(r)
    if not names:
        return SphereSet.empty()
    return SphereSet(names, torch.from_numpy(np.concatenate(centers)), torch.from_numpy(np.concatenate(radii)))
