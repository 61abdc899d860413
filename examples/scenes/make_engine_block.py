"""Generate meshes/engine_block.stl: a block with three vertical through-holes.

No boolean engine is needed: the top face is a 2-D Delaunay triangulation of the outline and
the hole circles with the triangles inside the holes removed, extruded by trimesh. Run from
anywhere: ``python examples/scenes/make_engine_block.py``; it prints the hole table for the
scene file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import Delaunay

SIZE = (0.30, 0.18, 0.12)  # m, x y z
# (name, diameter, centre x, centre y) in the block frame; the 16 mm hole sits in the open
# right half of the top face, with much more surrounding surface than the two small ones
HOLES = (("hole_10mm", 0.010, -0.10, 0.05), ("hole_12mm", 0.012, -0.10, -0.05),
         ("hole_16mm", 0.016, 0.06, 0.0))
SEGMENTS = 32


def block_with_holes() -> trimesh.Trimesh:
    """The block centred at the origin, holes along z."""
    sx, sy, sz = SIZE
    edge = np.linspace(-0.5, 0.5, 7)
    outline = np.array([(x * sx, y * sy) for x in edge for y in (-0.5, 0.5)]
                       + [(x * sx, y * sy) for y in edge[1:-1] for x in (-0.5, 0.5)])
    angles = np.linspace(0, 2 * np.pi, SEGMENTS, endpoint=False)
    circles = [np.stack([cx + 0.5 * d * np.cos(angles), cy + 0.5 * d * np.sin(angles)], 1)
               for _, d, cx, cy in HOLES]
    points = np.concatenate([outline] + circles)
    triangles = Delaunay(points).simplices
    centroids = points[triangles].mean(axis=1)
    keep = np.ones(len(triangles), dtype=bool)
    for _, d, cx, cy in HOLES:
        keep &= np.hypot(centroids[:, 0] - cx, centroids[:, 1] - cy) > 0.5 * d * np.cos(np.pi / SEGMENTS) * 0.999
    mesh = trimesh.creation.extrude_triangulation(points, triangles[keep], sz)
    mesh.apply_translation([0, 0, -0.5 * sz])
    mesh.merge_vertices()
    mesh.fix_normals()
    if not mesh.is_watertight:
        raise RuntimeError("engine block mesh is not watertight")
    return mesh


def main() -> None:
    mesh = block_with_holes()
    out = Path(__file__).parent / "meshes" / "engine_block.stl"
    out.parent.mkdir(exist_ok=True)
    mesh.export(out)
    print(f"{out}: {len(mesh.faces)} faces, {out.stat().st_size} bytes, volume {mesh.volume:.6f} m^3")
    for name, d, cx, cy in HOLES:
        print(f"{name}: diameter {d} at block ({cx}, {cy}, top z {0.5 * SIZE[2]})")


if __name__ == "__main__":
    main()
