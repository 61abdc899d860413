"""Check (and optionally refit) the UR5 collision spheres against UR's real collision meshes.

Usage: python bench/sphere_coverage.py UR_DESCRIPTION_DIR [--fit OUT.toml] [--per-link N]
UR_DESCRIPTION_DIR is robots/ur_description from the example-robot-data wheel (a development-only
download: it holds urdf/ur5_robot.urdf and meshes/ur5/collision/*.stl). The ROS link frames are
mapped into spidp's DH link frames through both URDFs' FK at q = 0 (the ROS base is rotated by pi
about z). Prints, per link: max distance of mesh surface points outside the spheres, uncovered
fraction of the mesh volume, max sphere bloat outside the mesh; then a JSON line.
"""
from __future__ import annotations

import argparse
import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch
import trimesh

from spidp.planner.robot import Robot, _ur5_urdf_path
from scipy.spatial import cKDTree

from spidp.planner.spheres import SphereSet, collision_meshes, dump_sphere_toml, fit_points, inside_mesh

MESHES = {"base_link": "base", "shoulder_link": "shoulder", "upper_arm_link": "upperarm",
          "forearm_link": "forearm", "wrist_1_link": "wrist1", "wrist_2_link": "wrist2", "wrist_3_link": "wrist3"}


def real_meshes(root: Path) -> dict[str, trimesh.Trimesh]:
    """UR's collision meshes placed in spidp's link frames."""
    d = torch.float64
    ros = pk.build_chain_from_urdf((root / "urdf" / "ur5_robot.urdf").read_bytes()).to(dtype=d)
    ours = pk.build_chain_from_urdf(_ur5_urdf_path().read_bytes()).to(dtype=d)
    q = torch.zeros(1, 6, dtype=d)
    fr, fo = ros.forward_kinematics(q), ours.forward_kinematics(q)
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=d))  # ROS base_link -> DH base
    out = {}
    for link, stem in MESHES.items():
        m = trimesh.load(root / "meshes" / "ur5" / "collision" / f"{stem}.stl", force="mesh")
        t = torch.linalg.inv(fo[link].get_matrix()[0]) @ flip @ fr[link].get_matrix()[0]
        m.apply_transform(t.numpy())
        out[link] = m
    return out


def outside_distance(points: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Distance of each point outside the union of balls (0 inside)."""
    d = np.linalg.norm(points[:, None, :] - centers[None], axis=-1) - radii[None]
    return np.maximum(d.min(1), 0.0)


def measure(mesh: trimesh.Trimesh, centers: np.ndarray, radii: np.ndarray, rng) -> dict[str, float]:
    surf, _ = trimesh.sample.sample_surface(mesh, 20000, seed=1)
    lo, hi = mesh.bounds
    cand = rng.uniform(lo, hi, size=(20000, 3))
    inside = cand[inside_mesh(mesh, cand)]
    uncovered = float((outside_distance(inside, centers, radii) > 0).mean())
    # bloat: sample each sphere's surface, keep points outside the mesh, measure distance to the mesh
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    shell = (centers[:, None] + radii[:, None, None] * dirs[None]).reshape(-1, 3)
    shell = shell[outside_distance(shell, centers, radii * (1 - 1e-9)) <= 0]  # only the union's boundary
    shell = shell[~inside_mesh(mesh, shell)]
    dense, _ = trimesh.sample.sample_surface(mesh, 100000, seed=2)  # distance to mesh ~ to dense samples
    bloat = float(cKDTree(dense).query(shell)[0].max()) if len(shell) else 0.0
    return {"max_outside_mm": 1000 * float(outside_distance(surf, centers, radii).max()),
            "uncovered_volume_pct": 100 * uncovered, "max_bloat_mm": 1000 * bloat}


def fit(meshes: dict[str, trimesh.Trimesh], per_link: dict[str, int]) -> SphereSet:
    """Fit each link to the union of its real mesh and the URDF's primitive collision geometry."""
    prims = collision_meshes(ET.fromstring(_ur5_urdf_path().read_bytes()), _ur5_urdf_path().parent)
    rng = np.random.default_rng(0)
    names, cs, rs = [], [], []
    for link, mesh in meshes.items():
        parts = [mesh] + prims.get(link, [])
        pts, spacing = [], 0.0
        for part in parts:
            surf, _ = trimesh.sample.sample_surface(part, 6000, seed=int(rng.integers(1 << 31)))
            lo, hi = part.bounds
            cand = rng.uniform(lo, hi, size=(6000, 3))
            pts += [surf, cand[inside_mesh(part, cand)], part.vertices]
            spacing = max(spacing, float(np.sqrt(part.area / 6000)))
        c, r = fit_points(np.concatenate(pts), per_link.get(link, 7), margin=0.5 * spacing)
        names += [link] * len(r)
        cs.append(c)
        rs.append(r)
    return SphereSet(names, torch.from_numpy(np.concatenate(cs)), torch.from_numpy(np.concatenate(rs)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ur_description", type=Path)
    ap.add_argument("--fit", type=Path, help="refit the spheres and write them to this TOML")
    ap.add_argument("--per-link", type=int, default=7)
    args = ap.parse_args(argv)
    meshes = real_meshes(args.ur_description)
    if args.fit:
        counts = {k: args.per_link for k in meshes}
        counts.update({"upper_arm_link": args.per_link + 5, "forearm_link": args.per_link + 4,
                       "base_link": max(2, args.per_link - 3)})
        spheres = fit(meshes, counts)
        args.fit.write_text(dump_sphere_toml(
            spheres, "UR5 collision spheres (link frames of spidp's ur5.urdf, metres).\n"
            "Generated by bench/sphere_coverage.py --fit from UR's collision meshes and the URDF primitives."))
        print(f"wrote {len(spheres.link_names)} spheres to {args.fit}")
    robot = Robot.ur5()
    local = robot._sphere_set
    rng = np.random.default_rng(0)
    rows = {}
    for link, mesh in meshes.items():
        sel = [i for i, n in enumerate(local.link_names) if n == link]
        c, r = local.centers[sel].numpy(), local.radii[sel].numpy()
        rows[link] = {"spheres": len(sel), **measure(mesh, c, r, rng)}
        print(f"{link:16s} spheres={len(sel):2d} max_outside={rows[link]['max_outside_mm']:6.2f} mm  "
              f"uncovered={rows[link]['uncovered_volume_pct']:5.2f} %  bloat={rows[link]['max_bloat_mm']:6.1f} mm")
    summary = {"total_spheres": robot.n_spheres,
               "max_outside_mm": max(v["max_outside_mm"] for v in rows.values()),
               "max_uncovered_volume_pct": max(v["uncovered_volume_pct"] for v in rows.values()),
               "max_bloat_mm": max(v["max_bloat_mm"] for v in rows.values()), "links": rows}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
