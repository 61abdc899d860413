"""An FCL reference of the robot's real geometry, built directly from the meshes, for cross-checks.

Independent of the checker's machinery (no covering spheres, no broad phase, no surface covers):
the arm as UR's collision meshes (``meshes.link_meshes``) on the frames of ``Robot.fk``, the tool's
primitives and mesh, the held object's body (its spheres where it has none), each as its own FCL
object; obstacles as FCL primitives and BVH meshes, planes in closed form (the lowest vertex of
each part, with primitives as fine meshes). ``distances`` gives FCL's least distance per
configuration, ``pair_distances`` per (part, obstacle), ``sweep`` checks a joint path densely.
Tests (tests/test_fcl_crosscheck.py) and the safety benchmark (bench/safety.py) compare the
checkers with it; spidp's verdicts never use this module.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import fcl
import numpy as np
import torch

from spidp.planner.certify import motion_bound
from spidp.planner.meshes import MESH_LINKS, has_meshes, link_meshes
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle
from spidp.planner.trianglemesh import TriangleMesh

if TYPE_CHECKING:   # the type only: trimesh is imported where the fine meshes are made
    import trimesh

__all__ = ["FclRobot", "geometry", "obstacle_object", "sweep", "transform"]


def transform(m: np.ndarray):
    return fcl.Transform(m[:3, :3], m[:3, 3])


def geometry(kind: str, dims, mesh: TriangleMesh | None = None):
    if kind == "box":
        return fcl.Box(*dims)
    if kind == "cylinder":
        return fcl.Cylinder(dims[0], dims[1])
    if kind == "sphere":
        return fcl.Sphere(dims[0])
    if kind == "capsule":
        return fcl.Capsule(dims[0], dims[1])
    model = fcl.BVHModel()
    model.beginModel(len(mesh.vertices), len(mesh.faces))
    model.addSubModel(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32))
    model.endModel()
    return model


def obstacle_object(o: Obstacle):
    """An FCL object of an obstacle (None for a plane: planes are measured in closed form)."""
    if o.kind == "plane":
        return None
    return fcl.CollisionObject(geometry(o.kind, o.size, o.mesh), transform(o.pose_np))


def _fine_mesh(kind: str, dims) -> trimesh.Trimesh:
    """A primitive as a fine trimesh (its vertices for the lowest point against a plane)."""
    import trimesh   # its primitive meshes: this cross-check reference only, not the planner's path
    if kind == "box":
        return trimesh.creation.box(extents=list(dims))
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=dims[0], height=dims[1], sections=720)
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=6, radius=dims[0])
    return trimesh.creation.capsule(height=dims[1], radius=dims[0], count=[180, 180])


class FclRobot:
    """The robot's parts as FCL objects, placed per configuration: (name, Robot.fk frame index,
    local pose, FCL object, vertices for planes)."""

    def __init__(self, robot: Robot, attachment=None) -> None:
        self.robot, self.attachment = robot, attachment
        self.parts: list[tuple[str, int, np.ndarray, object, np.ndarray]] = []
        if not has_meshes(robot.name):
            raise ValueError(f"no collision meshes for {robot.name!r}")
        meshes = link_meshes(robot.name)
        for k, link in enumerate(MESH_LINKS[1:]):
            self._add(link, k, np.eye(4), geometry("mesh", (), meshes[link]), np.asarray(meshes[link].vertices))
        tool = robot.tool
        if tool is not None:
            post = robot._fused.post.detach().cpu().double().numpy()
            for s in tool.shapes:
                self._add("tool", robot.dof - 1, post @ s.pose, geometry(s.kind, s.dims),
                          np.asarray(_fine_mesh(s.kind, s.dims).vertices))
            if tool.mesh_geometry is not None:
                self._add("tool", robot.dof - 1, post, geometry("mesh", (), tool.mesh_geometry),
                          np.asarray(tool.mesh_geometry.vertices))
        if attachment is not None:
            body = getattr(attachment, "body", None)
            if body is None:
                for c, r in zip(attachment.centers.double().numpy(), attachment.radii.double().numpy()):
                    pose = np.eye(4)
                    pose[:3, 3] = c
                    self._add(attachment.name, robot.dof, pose, fcl.Sphere(float(r)),
                              np.asarray(_fine_mesh("sphere", (float(r),)).vertices))
            else:
                for s in body.shapes:
                    self._add(attachment.name, robot.dof, s.pose, geometry(s.kind, s.dims),
                              np.asarray(_fine_mesh(s.kind, s.dims).vertices))
                if body.mesh_geometry is not None:
                    self._add(attachment.name, robot.dof, np.eye(4), geometry("mesh", (), body.mesh_geometry),
                              np.asarray(body.mesh_geometry.vertices))

    def _add(self, name: str, frame: int, local: np.ndarray, geom, vertices: np.ndarray) -> None:
        self.parts.append((name, frame, local, fcl.CollisionObject(geom, fcl.Transform()), vertices))

    def _place(self, q: np.ndarray) -> np.ndarray:
        qt = torch.as_tensor(np.asarray(q), dtype=torch.float64).reshape(-1, self.robot.dof)
        with torch.no_grad():
            return self.robot.fk(qt).numpy()

    def pair_distances(self, q: np.ndarray, obstacles: list[Obstacle]) -> list[dict[tuple[str, str], float]]:
        """Per configuration of q (n, dof): {(part, obstacle): FCL's distance, -inf where FCL finds
        a collision} (a plane: the part's lowest vertex above it, signed)."""
        frames = self._place(q)
        objects = [obstacle_object(o) for o in obstacles]
        request = fcl.DistanceRequest()
        out = []
        for f in frames:
            row: dict[tuple[str, str], float] = {}
            for name, frame, local, obj, vertices in self.parts:
                pose = f[frame] @ local
                obj.setTransform(transform(pose))
                for o, target in zip(obstacles, objects):
                    if target is None:
                        normal, origin = o.pose_np[:3, 2], o.pose_np[:3, 3]
                        d = float(((vertices @ pose[:3, :3].T + pose[:3, 3] - origin) @ normal).min())
                    elif fcl.collide(obj, target, fcl.CollisionRequest(), fcl.CollisionResult()):
                        d = -math.inf
                    else:
                        d = fcl.distance(obj, target, request, fcl.DistanceResult())
                    key = (name, o.name)
                    row[key] = min(row.get(key, math.inf), d)
            out.append(row)
        return out

    def distances(self, q: np.ndarray, obstacles: list[Obstacle], distance: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Per configuration: FCL finds a collision (n,), and the least distance (n,; -inf there;
        not computed, inf, without ``distance``). The parts sit in one FCL broad-phase manager
        (its own AABB tree prunes far pairs)."""
        frames = self._place(q)
        manager = fcl.DynamicAABBTreeCollisionManager()
        manager.registerObjects([obj for _, _, _, obj, _ in self.parts])
        manager.setup()
        solids = [(o, obstacle_object(o)) for o in obstacles]
        hit, least = np.zeros(len(frames), dtype=bool), np.full(len(frames), math.inf)
        for n, f in enumerate(frames):
            poses = [f[frame] @ local for _, frame, local, _, _ in self.parts]
            for (_, _, _, obj, _), pose in zip(self.parts, poses):
                obj.setTransform(transform(pose))
            manager.update()
            for o, target in solids:
                if target is None:       # a plane: the lowest vertex of each part above it
                    normal, origin = o.pose_np[:3, 2], o.pose_np[:3, 3]
                    d = min(float(((v @ p[:3, :3].T + p[:3, 3] - origin) @ normal).min())
                            for (_, _, _, _, v), p in zip(self.parts, poses))
                    if d <= 0:
                        hit[n], least[n] = True, -math.inf
                        break
                    least[n] = min(least[n], d) if distance else least[n]
                    continue
                data = fcl.CollisionData(request=fcl.CollisionRequest())
                manager.collide(target, data, fcl.defaultCollisionCallback)
                if data.result.is_collision:
                    hit[n], least[n] = True, -math.inf
                    break
                if distance:
                    dist = fcl.DistanceData()
                    manager.distance(target, dist, fcl.defaultDistanceCallback)
                    least[n] = min(least[n], dist.result.min_distance)
        return hit, least


def sweep(model: FclRobot, q: np.ndarray, obstacles: list[Obstacle], step: float = 0.001,
          block: int = 16, distance: bool = True) -> tuple[bool, float]:
    """Dense FCL sweep of the straight joint moves through the rows of q: configurations whose
    motion bound (sum |dq_j| r_j, every point moves less) is <= ``step`` apart, so nothing
    thicker than ``step`` is stepped over. Returns (a collision found, least distance seen).
    Every sample is tested for collision; distances are computed at every ``block``-th sample
    and then at every sample of the blocks that could hold a smaller one (a sample is within
    ``step`` of its neighbour's distance), so the least is that of all samples (without
    ``distance``: collisions only, the least distance is inf)."""
    r = motion_bound(model.robot, model.attachment).numpy()
    samples = [q[:1]]
    for a, b in zip(q[:-1], q[1:]):
        n = max(1, math.ceil(float(np.abs(b - a) @ r) / step))
        samples.append(a + (np.arange(1, n + 1) / n)[:, None] * (b - a))
    dense = np.concatenate(samples)
    hit, _ = model.distances(dense, obstacles, distance=False)
    if hit.any() or not distance:
        return bool(hit.any()), -math.inf if hit.any() else math.inf
    coarse = np.unique(np.r_[np.arange(0, len(dense), block), len(dense) - 1])
    _, d = model.distances(dense[coarse], obstacles)
    best = float(d.min())
    for i, (lo, hi) in enumerate(zip(coarse[:-1], coarse[1:])):
        if min(d[i], d[i + 1]) - 0.5 * (hi - lo) * step < best and hi - lo > 1:
            _, inner = model.distances(dense[lo + 1:hi], obstacles)
            best = min(best, float(inner.min()))
    return False, best
