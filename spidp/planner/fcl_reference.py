"""FCL's view of spidp's collision geometry, for cross-checks (python-fcl is a test extra).

The same geometry the exact checker uses, as FCL objects in one broad-phase manager: the robot's
spheres (its collision model), the held object's spheres, the tool's exact primitives and mesh;
obstacles as FCL primitives and BVH meshes. ``sweep`` checks a joint path densely with it. The
tests (tests/test_fcl_crosscheck.py) and the safety benchmark (bench/safety.py) compare the
exact and the certified checker against it; spidp itself never imports this module.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import trimesh

from spidp.lang.diagnostics import ConfigError
from spidp.planner.checker import Clearance
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene

try:
    import fcl
except ImportError:  # pragma: no cover - the test extra is missing
    raise ConfigError("python-fcl is needed for the FCL cross-checks: pip install 'spidp[test]'") from None


def transform(m: np.ndarray):
    return fcl.Transform(m[:3, :3], m[:3, 3])


def geometry(kind: str, dims, mesh: trimesh.Trimesh | None = None):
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
    return fcl.CollisionObject(geometry(o.kind, o.size, o.mesh), transform(o.pose_np))


class FclRobot:
    """The same geometry as the checker's, as FCL objects in one broad-phase manager: robot and
    held-object spheres, the tool's exact primitives and its mesh."""

    def __init__(self, robot: Robot, attachment=None) -> None:
        self.robot, self.attachment = robot, attachment
        clearance = Clearance(robot, Scene("empty", []), attachment)
        names = np.array(clearance.names)
        keep = np.ones(len(names), dtype=bool)
        keep[clearance.ignored] = False
        if robot.tool is not None:
            keep &= names != "tool"
        self.keep = np.flatnonzero(keep)
        radii = robot.spheres(torch.zeros(1, robot.dof, dtype=torch.float64), attachment)[1]
        parts = [fcl.Sphere(float(radii[i])) for i in self.keep]
        tool = robot.tool
        if tool is not None:
            parts += [geometry(s.kind, s.dims) for s in tool.shapes]
            if tool.mesh_geometry is not None:
                parts.append(geometry("mesh", (), tool.mesh_geometry))
        self.objects = [fcl.CollisionObject(g, fcl.Transform()) for g in parts]
        self.manager = fcl.DynamicAABBTreeCollisionManager()
        self.manager.registerObjects(self.objects)
        self.manager.setup()

    def distances(self, q: np.ndarray, obstacles) -> tuple[np.ndarray, np.ndarray]:
        """Per configuration of q (n, dof): FCL finds a collision with any of ``obstacles`` (n,),
        and its least distance to them where it does not (n,; -inf where it does)."""
        qt = torch.as_tensor(np.asarray(q), dtype=torch.float64).reshape(-1, self.robot.dof)
        with torch.no_grad():
            centers = self.robot.spheres(qt, self.attachment)[0].numpy()
            flange = (self.robot.tcp_pose(qt) @ torch.linalg.inv(self.robot.tcp_offset)).numpy()
        tool = self.robot.tool
        parts = [] if tool is None else [s.pose for s in tool.shapes] + (
            [np.eye(4)] if tool.mesh_geometry is not None else [])
        eye = np.eye(3)
        hit, least = np.zeros(len(qt), dtype=bool), np.full(len(qt), math.inf)
        for n in range(len(qt)):
            for obj, i in zip(self.objects, self.keep):
                obj.setTransform(fcl.Transform(eye, centers[n, i]))
            for obj, pose in zip(self.objects[len(self.keep):], parts):
                obj.setTransform(transform(flange[n] @ pose))
            self.manager.update()
            for obstacle in obstacles:
                data = fcl.CollisionData(request=fcl.CollisionRequest())
                self.manager.collide(obstacle, data, fcl.defaultCollisionCallback)
                if data.result.is_collision:
                    hit[n], least[n] = True, -math.inf
                    break
                dist = fcl.DistanceData()
                self.manager.distance(obstacle, dist, fcl.defaultDistanceCallback)
                least[n] = min(least[n], dist.result.min_distance)
        return hit, least

    def distance(self, q: np.ndarray, obstacle) -> tuple[bool, float]:
        """(FCL finds a collision, its least distance when it does not) at configuration q."""
        hit, least = self.distances(q[None], [obstacle])
        return bool(hit[0]), float(least[0])


def sweep(model: FclRobot, q: np.ndarray, obstacles, step: float = 0.001) -> tuple[bool, float]:
    """Dense FCL sweep of the straight joint moves through the rows of q: configurations whose
    motion bound (sum |dq_j| r_j, every point moves less) is <= ``step`` apart, so nothing
    thicker than ``step`` is stepped over. Returns (a collision found, least distance seen)."""
    from spidp.planner.certify import motion_bound

    r = motion_bound(model.robot, model.attachment).numpy()
    samples = [q[:1]]
    for a, b in zip(q[:-1], q[1:]):
        n = max(1, math.ceil(float(np.abs(b - a) @ r) / step))
        samples.append(a + (np.arange(1, n + 1) / n)[:, None] * (b - a))
    hit, least = model.distances(np.concatenate(samples), obstacles)
    return bool(hit.any()), float(least.min())
