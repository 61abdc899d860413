"""Collision spheres for robot links: the TOML sidecar format and automatic fitting.

Sidecar format (centres in the link frame, metres)::

    [[shoulder_link]]
    center = [0.0, 0.0, 0.0]
    radius = 0.07

Fitting covers a shape with balls by greedy 2-means splitting of points sampled on its surface
and inside it: every sample lies in some ball, and each radius gets a margin of the sample
spacing so the union encloses the solid, not just the samples.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from torch import Tensor

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from spidp.lang.diagnostics import ConfigError

__all__ = ["SphereSet", "fit_spheres", "fit_points", "inside_mesh", "load_sphere_toml", "dump_sphere_toml", "fit_link_spheres",
           "collision_meshes"]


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
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"sphere file is not valid TOML: {exc}", path=str(path)) from None
    names, centers, radii = [], [], []
    for link, entries in data.items():
        if link not in known_links:
            raise ConfigError(f"sphere file names link '{link}', which is not on the chain", path=str(path),
                              notes=[f"chain links: {', '.join(known_links)}"])
        if not isinstance(entries, list):
            raise ConfigError(f"'{link}' must be an array of tables [[{link}]]", path=str(path))
        for i, entry in enumerate(entries):
            c, r = entry.get("center"), entry.get("radius")
            if not (isinstance(c, list) and len(c) == 3 and all(isinstance(x, (int, float)) for x in c)):
                raise ConfigError(f"{link}[{i}].center must be a list of 3 numbers", path=str(path))
            if not isinstance(r, (int, float)) or r <= 0:
                raise ConfigError(f"{link}[{i}].radius must be a positive number", path=str(path))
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


def inside_mesh(mesh: trimesh.Trimesh, points: np.ndarray, chunk: int = 4096) -> np.ndarray:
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


def _sample_solid(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Surface samples plus interior samples (watertight meshes); returns points and spacing."""
    surface, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(1 << 31)))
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


def _split(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-means split initialised across the principal axis."""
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
    return points[label], points[~label]


def fit_points(points: np.ndarray, max_spheres: int, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Cover every point with at most ``max_spheres`` balls, splitting the largest ball first."""
    clusters = [points]
    balls = [_enclosing_ball(points)]
    while len(clusters) < max_spheres:
        k = int(np.argmax([r for _, r in balls]))
        if len(clusters[k]) < 8:
            break
        a, b = _split(clusters.pop(k))
        balls.pop(k)
        clusters += [a, b]
        balls += [_enclosing_ball(a), _enclosing_ball(b)]
    centers = np.stack([c for c, _ in balls])
    radii = np.array([r + margin for _, r in balls])
    return centers, radii


def fit_spheres(mesh: trimesh.Trimesh, max_spheres: int = 8, n_samples: int = 4000,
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
