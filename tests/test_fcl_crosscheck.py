"""The exact and the certified checker against FCL (python-fcl, a test extra), the library made for
collision and distance queries: the robot as its spheres (its collision model), the tool as its
exact primitives and a mesh, the held object as its spheres, against boxes, cylinders, spheres
and meshes. Ours must never exceed FCL's distance (conservative) and lie within the stated
accuracy below it; a path that a dense FCL sweep finds colliding is never certified free."""
from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from spidp.planner.certify import certify_path
from spidp.planner.checker import MESH_COVER, Clearance, body_clearance
from spidp.planner.robot import Attachment, Robot
from spidp.planner.scene import Obstacle, Scene, load_mesh, make_pose, rotvec_to_matrix
from spidp.planner.spheres import inside_mesh
from spidp.planner.tool import Tool, ToolShape, pose_matrix

fcl = pytest.importorskip("fcl", reason="python-fcl is the test extra: pip install -e .[test]")
from spidp.planner.fcl_reference import FclRobot, geometry, obstacle_object, sweep, transform  # noqa: E402

MESH = Path(__file__).resolve().parents[1] / "examples" / "scenes" / "meshes" / "engine_block.stl"
FCL_GJK = 1e-3   # FCL's GJK distances (capsule/cylinder pairs) overshoot by up to ~4e-4 x distance


def check_against_fcl(ours: float, collide: bool, fcl_distance: float, accuracy: float) -> None:
    if collide:
        assert ours <= 1e-9, f"FCL finds a collision, ours says {ours}"
        return
    assert ours <= fcl_distance + 1e-6, f"ours {ours} above FCL {fcl_distance}: not conservative"
    assert ours >= fcl_distance - accuracy - FCL_GJK * fcl_distance - 1e-6, f"ours {ours}, FCL {fcl_distance}"


# ------------------------------------------------------------------------------ scenes, robot
@functools.lru_cache(maxsize=None)
def test_tool() -> Tool:
    cone = trimesh.creation.cone(0.02, 0.05)
    cone.apply_translation([0.0, 0.035, 0.10])
    shapes = [ToolShape("cylinder", (0.0375, 0.013), pose_matrix([0, 0, 0.0065, 0, 0, 0])),
              ToolShape("box", (0.09, 0.05, 0.07), pose_matrix([0, 0, 0.048, 0, 0, 0.3])),
              ToolShape("capsule", (0.012, 0.06), pose_matrix([0.04, 0, 0.12, 0, 0.2, 0])),
              ToolShape("sphere", (0.015,), pose_matrix([-0.04, -0.01, 0.11, 0, 0, 0]))]
    return Tool(shapes, cone, name="crosscheck")


test_tool.__test__ = False   # a fixture maker, not a test


@functools.lru_cache(maxsize=None)
def _obstacles() -> tuple[Obstacle, ...]:
    engine = load_mesh(MESH, "engine")
    return (Obstacle("block", "box", make_pose((0.45, 0.1, 0.05), rotvec_to_matrix([0, 0, 0.3])), (0.3, 0.2, 0.1)),
            Obstacle("post", "cylinder", make_pose((0.45, -0.1, 0.15), rotvec_to_matrix([0.3, 0.2, 0])), (0.04, 0.3)),
            Obstacle("engine", "mesh", make_pose((0.45, 0.0, 0.06), rotvec_to_matrix([0, 0, -0.4])), mesh=engine))


@functools.lru_cache(maxsize=None)
def _robot() -> tuple[Robot, Attachment]:
    tcp = torch.eye(4, dtype=torch.float64)
    tcp[2, 3] = 0.17
    robot = Robot.ur5(tcp_offset=tcp).with_tool(test_tool())
    return robot, Attachment.box("peg", (0.02, 0.02, 0.06), offset=(0.0, 0.0, 0.03), n_spheres=3)


def _near(robot: Robot, obstacle: Obstacle, n: int, rng: np.random.Generator) -> np.ndarray:
    """Configurations with the tool pointing down (tilted up to 0.6 rad) 0-12 cm above points
    around the obstacle's top (so tool, peg and wrist come near it, in and out of contact)."""
    lo, hi = _top_box(obstacle)
    out = []
    seed = torch.tensor([0.0, -1.5, 1.8, -1.9, -1.57, 0.0], dtype=torch.float64)
    while len(out) < n:
        target = np.eye(4)
        tilt = rng.normal(0.0, 0.3, 2).clip(-0.6, 0.6)
        target[:3, :3] = rotvec_to_matrix([math.pi + tilt[0], tilt[1], 0.0]) @ rotvec_to_matrix([0, 0, rng.uniform(-3, 3)])
        target[:3, 3] = [rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), hi[2] + rng.uniform(-0.02, 0.12)]
        q, ok = robot.inverse_kinematics(torch.from_numpy(target), seed)
        if bool(ok):
            out.append(q.numpy())
    return np.array(out)


def _top_box(o: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    if o.kind == "mesh":
        corners = np.asarray(trimesh.bounds.corners(o.mesh.bounds))
    else:
        if o.kind == "box":
            half = 0.5 * np.array(o.size)
        else:   # sphere or cylinder
            half = np.array([o.size[0], o.size[0], o.size[1] / 2 if o.kind == "cylinder" else o.size[0]])
        corners = np.array(np.meshgrid(*[[-h, h] for h in half], indexing="ij")).reshape(3, -1).T
    world = corners @ o.pose_np[:3, :3].T + o.pose_np[:3, 3]
    return world.min(0), world.max(0)


# ------------------------------------------------------------------------------ exact distances
def test_checker_distances_agree_with_fcl():
    robot, peg = _robot()
    rng = np.random.default_rng(11)
    nearest = {"tool": 0, "peg": 0, "arm": 0}
    models = (FclRobot(robot, peg), FclRobot(robot, None))
    for obstacle in _obstacles():
        q = _near(robot, obstacle, 25, rng)
        accuracy = max(robot.tool.accuracy, MESH_COVER) if obstacle.kind == "mesh" else robot.tool.accuracy
        fcl_obstacle = obstacle_object(obstacle)
        for held in (peg, None):        # with the held peg below the tool, and without it
            clearance = Clearance(robot, Scene("one", [obstacle]), held)
            best, part, _ = clearance(q)
            hits, least = models[held is None].distances(q, [fcl_obstacle])
            for qi, ours, p, collide, distance in zip(q, best, part, hits, least):
                if obstacle.kind == "mesh" and not collide and ours < min(0.0, distance - accuracy):
                    # wholly inside the closed mesh: FCL's meshes are surfaces, its distance is to them
                    assert _something_inside(robot, held, qi, obstacle)
                    continue
                check_against_fcl(float(ours), collide, distance, accuracy)
                link = clearance.link(int(p))
                nearest["tool" if link == "tool" else "peg" if link == "peg" else "arm"] += 1
    assert min(nearest.values()) >= 5, nearest   # each kind of geometry was the nearest often enough


def _something_inside(robot: Robot, peg, q: np.ndarray, obstacle: Obstacle) -> bool:
    qt = torch.as_tensor(q, dtype=torch.float64)[None]
    centers, _ = robot.spheres(qt, peg)
    flange = (robot.tcp_pose(qt[0]) @ torch.linalg.inv(robot.tcp_offset)).numpy()
    refs = robot.tool.exact.references @ flange[:3, :3].T + flange[:3, 3]
    points = np.concatenate((centers[0].numpy(), refs))
    local = (points - obstacle.pose_np[:3, 3]) @ obstacle.pose_np[:3, :3]
    return bool(inside_mesh(obstacle.mesh, local).any())


@pytest.mark.parametrize("kind", ["box", "cylinder", "sphere", "capsule", "mesh"])
def test_each_tool_shape_against_fcl(kind):
    """One tool part at random poses around each obstacle type (the inside of a closed mesh
    obstacle excepted, see above), plus obstacles wholly inside the tool."""
    tool = test_tool()
    parts = [s for s in tool.shapes if s.kind == kind]
    single = Tool(parts, None) if parts else Tool([], tool.mesh_geometry)
    fcl_parts = [(geometry(s.kind, s.dims), s.pose) for s in single.shapes]
    if single.mesh_geometry is not None:
        fcl_parts.append((geometry("mesh", (), single.mesh_geometry), np.eye(4)))
    rng = np.random.default_rng(5)
    obstacles = _obstacles() + (Obstacle("ball", "sphere", make_pose((0.45, 0.0, 0.1)), (0.05,)),)
    for obstacle in obstacles:
        lo, hi = _top_box(obstacle)
        frames = np.array([pose_matrix(list(rng.uniform(lo - 0.08, hi + 0.08)) + list(rng.normal(0, 2, 3)))
                           for _ in range(16)])
        ours = body_clearance(single.exact, frames, obstacle)
        target = obstacle_object(obstacle)
        for frame, v in zip(frames, ours):
            objs = [fcl.CollisionObject(g, transform(frame @ pose)) for g, pose in fcl_parts]
            collide = any(fcl.collide(a, target, fcl.CollisionRequest(), fcl.CollisionResult()) for a in objs)
            distance = -math.inf if collide else min(
                fcl.distance(a, target, fcl.DistanceRequest(), fcl.DistanceResult()) for a in objs)
            accuracy = max(single.accuracy, MESH_COVER) if obstacle.kind == "mesh" else single.accuracy
            if obstacle.kind == "mesh" and not collide and v < min(0.0, distance - accuracy):
                refs = single.exact.references @ frame[:3, :3].T + frame[:3, 3]
                assert inside_mesh(obstacle.mesh, (refs - obstacle.pose_np[:3, 3]) @ obstacle.pose_np[:3, :3]).any()
                continue
            check_against_fcl(float(v), collide, distance, accuracy)
    # a small ball obstacle wholly inside the part: no surface sample sees it, the solid does
    if kind in ("box", "cylinder", "sphere", "capsule"):
        shape = single.shapes[0]
        ball = Obstacle("pebble", "sphere", make_pose(shape.pose[:3, 3]), (0.002,))
        assert body_clearance(single.exact, np.eye(4)[None], ball)[0] < 0
        assert fcl.collide(fcl.CollisionObject(geometry(shape.kind, shape.dims), transform(shape.pose)),
                           obstacle_object(ball), fcl.CollisionRequest(), fcl.CollisionResult())


# ------------------------------------------------------------------------------ certified paths
def _wall(z: float) -> Obstacle:
    return Obstacle("wall", "box", make_pose((0.45, 0.0, z)), (0.16, 0.005, 0.2))   # 5 mm thin


def test_certified_paths_against_a_dense_fcl_sweep():
    """Straight joint moves of the tool and held peg over a 5 mm wall, at random heights (some
    through it) and grazing it (the wall raised until FCL's least distance along the path is
    +-0.5 mm): every path that the dense FCL sweep finds colliding is reported in contact, and
    the certified clearance never exceeds the least distance the sweep saw."""
    robot, peg = _robot()
    model = FclRobot(robot, peg)
    rng = np.random.default_rng(2)
    post = Obstacle("post", "cylinder", make_pose((0.3, -0.2, 0.1)), (0.02, 0.2))
    seed = torch.tensor([0.0, -1.5, 1.8, -1.9, -1.57, 0.0], dtype=torch.float64)
    seen = {"collide": 0, "free": 0, "graze": 0}
    for trial in range(6):
        ends = []
        height, yaw = rng.uniform(0.21, 0.30), rng.uniform(-1, 1)
        for side in (-1.0, 1.0):
            target = np.eye(4)
            target[:3, :3] = rotvec_to_matrix([math.pi, 0, 0]) @ rotvec_to_matrix([0, 0, yaw + rng.uniform(-0.2, 0.2)])
            target[:3, 3] = [rng.uniform(0.40, 0.50), side * rng.uniform(0.04, 0.08), height + rng.uniform(-0.01, 0.01)]
            q, ok = robot.inverse_kinematics(torch.from_numpy(target), seed if not ends else torch.from_numpy(ends[0]))
            assert ok
            ends.append(q.numpy())
        path = np.stack(ends)
        z = 0.1
        if trial % 2:    # graze: raise the wall (secant steps) to FCL's least distance +-0.5 mm
            goal = 5e-4 if trial % 4 == 1 else -5e-4
            for drop in (0.5, 0.01):   # lowered by ``drop`` it is clear: raise it by its distance - goal
                _, least = sweep(model, path, [obstacle_object(_wall(z - drop))], step=0.002)
                z += least - drop - goal
        obstacles = [_wall(z), post]
        cert = certify_path(robot, Scene("wall", obstacles), path, attachment=peg, times=np.array([0.0, 2.0]))
        collide, least = sweep(model, path, [obstacle_object(o) for o in obstacles])
        seen["graze"] += int(trial % 2 == 1 and (collide or least < 0.002))
        if collide:
            assert not cert.collision_free and cert.contact is not None
            assert "touches" in cert.describe() or "within" in cert.describe()
            seen["collide"] += 1
        else:
            assert cert.min_clearance <= least + 1e-6
            if cert.collision_free:
                seen["free"] += 1
            else:   # conservative: only within the accuracy and the tolerance of a contact
                assert least <= robot.tool.accuracy + 0.001 + 1e-6
    assert seen["collide"] >= 2 and seen["free"] >= 2 and seen["graze"] >= 2, seen
