"""The exact bodies against FCL (python-fcl), the library made for collision and distance queries.

The reference (``spidp.planner.fcl_reference``) is built directly from UR's collision meshes, the
tool's primitives and mesh and the held object's body, with none of the checker's machinery.
``Clearance`` must never exceed its distance (beyond float noise: a lower bound) and never lie
more than 1 mm below it, on random configurations of several UR arms with mesh and primitive
tools and the standard objects; a collision wherever FCL finds one; the surface-cover bounds
(overlap depths, the tool's tip) within their accuracy; and a path that a dense FCL sweep finds
colliding is never certified free."""
from __future__ import annotations

import functools
import math
import re
from pathlib import Path

import fcl
import numpy as np
import pytest
import torch
import trimesh

from spidp.planner.bodies import robot_bodies
from spidp.planner.certify import certify_path
from spidp.planner.checker import MESH_COVER, Clearance, body_clearance
from spidp.planner.fcl_reference import FclRobot, geometry, obstacle_object, sweep, transform
from spidp.planner.meshes import MESH_LINKS, link_meshes
from spidp.planner.attachments import Attachment
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, load_mesh, make_pose, rotvec_to_matrix
from spidp.planner.spheres import inside_mesh
from spidp.planner.tool import Tool, ToolShape, pose_matrix
from spidp.skills.gripper import OBJECTS

pytestmark = pytest.mark.slow     # random configurations of every arm, tool and object against FCL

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
EXACT_GAP = 1e-3    # m: the exact clearance may lie this far below FCL's distance, no farther
NOISE = 1e-9        # m: and above it by float noise only (a lower bound)


def _bracket() -> trimesh.Trimesh:
    """A held L-shaped bracket given as a mesh (two closed boxes), hanging below the TCP."""
    a = trimesh.creation.box([0.06, 0.02, 0.01])
    a.apply_translation([0.02, 0.0, 0.005])
    b = trimesh.creation.box([0.01, 0.02, 0.05])
    b.apply_translation([0.045, 0.0, 0.03])
    return trimesh.util.concatenate([a, b])


def _case(model: str, tool: str, held: str | None) -> tuple[Robot, Attachment | None]:
    tcp = torch.eye(4, dtype=torch.float64)
    tcp[2, 3] = {"mesh": 0.17, "gripper": 0.15, "capsule": 0.10}[tool]
    body = {"mesh": test_tool, "gripper": lambda: Tool.preset("parallel_gripper"),
            "capsule": lambda: Tool.assumed_capsule(tcp)}[tool]()
    robot = Robot.ur(model, tcp_offset=tcp).with_tool(body)
    obj = None if held is None else Attachment.from_mesh("bracket", _bracket()) if held == "bracket" else OBJECTS[held]()
    return robot, obj


def _cell(robot: Robot) -> list[Obstacle]:
    """Obstacles around the arm's workspace (placed by its reach), one of every kind."""
    dh = robot.analytic_dh
    x = 0.5 * (abs(dh[1]) + abs(dh[2]))
    engine = load_mesh(MESH, "engine")
    tilt = rotvec_to_matrix([-math.pi / 2, 0, 0])        # a plane whose solid side is y < -0.55 x
    return [Obstacle("block", "box", make_pose((x, 0.1, 0.05), rotvec_to_matrix([0, 0, 0.3])), (0.3, 0.2, 0.1)),
            Obstacle("post", "cylinder", make_pose((x, -0.15, 0.15), rotvec_to_matrix([0.3, 0.2, 0])), (0.04, 0.3)),
            Obstacle("ball", "sphere", make_pose((0.8 * x, 0.25, 0.2)), (0.05,)),
            Obstacle("engine", "mesh", make_pose((1.2 * x, -0.05, 0.06), rotvec_to_matrix([0, 0, -0.4])), mesh=engine),
            Obstacle("wall", "plane", make_pose((0.0, -0.55 * x - 0.2, 0.0), tilt))]


@pytest.mark.parametrize("case", [("ur5", "mesh", "peg"), ("ur5e", "gripper", "cup"),
                                  ("ur10e", "capsule", "wine_glass"), ("ur3e", "mesh", "bracket"),
                                  ("ur20", "gripper", None), ("ur16e", "gripper", "bracket")], ids=str)
def test_clearance_is_exact_on_random_configurations(case):
    """Per (part, obstacle) and configuration: ours in [FCL - 1 mm, FCL + noise] while apart (FCL's
    GJK on cylinders is the only source of the gap: 1e-4 of the distance), <= 0 where FCL finds a
    collision, a body wholly inside the closed mesh obstacle (which FCL's surfaces miss) < 0."""
    robot, held = _case(*case)
    obstacles = _cell(robot)
    rng = np.random.default_rng(sum(map(ord, "".join(map(str, case)))))
    q = np.concatenate([_near(robot, o, 6, rng) for o in obstacles[:4]]
                       + [rng.uniform(-math.pi, math.pi, (6, 6)) * [1, 0.5, 0.8, 1, 1, 1] + [0, -1.2, 0, 0, 0, 0]])
    clearance = Clearance(robot, Scene("cell", obstacles), held)
    n_parts, n_obs = len(clearance.parts), len(obstacles)
    groups = np.arange(n_parts * n_obs).reshape(n_parts, n_obs)
    if "tool_tip" in clearance.parts:        # the whole tool, not its tip apart: FCL's part
        groups[clearance.parts.index("tool_tip")] = groups[clearance.parts.index("tool")]
    ev = clearance.evaluate(q, groups, n_parts * n_obs)
    assert ev.exact.all()
    reference = FclRobot(robot, held).pair_distances(q, obstacles)
    worst, nearest = 0.0, {"arm": 0, "tool": 0, "held": 0}
    for n, row in enumerate(reference):
        for (part, obstacle), fcl_d in row.items():
            ours = float(ev.values[n, groups[clearance.parts.index(part), [o.name for o in obstacles].index(obstacle)]])
            if fcl_d == -math.inf:
                assert ours <= 0, (part, obstacle, ours)
                continue
            if ours < fcl_d - EXACT_GAP:
                assert obstacle == "engine" and ours < 0 and _inside(robot, held, q[n], part, obstacles[3]), \
                    (part, obstacle, ours, fcl_d)
                continue
            assert fcl_d - EXACT_GAP <= ours <= fcl_d + NOISE, (part, obstacle, ours, fcl_d)
            worst = max(worst, fcl_d - ours)
        best, part, _ = clearance(q[n:n + 1])
        name = clearance.link(int(part[0]))
        nearest["tool" if name == "tool" else "held" if held is not None and name == held.name else "arm"] += 1
        assert best[0] <= min(v for v in row.values()) + NOISE or min(row.values()) == -math.inf
    assert worst <= EXACT_GAP
    assert nearest["arm"] >= 2 and nearest["tool"] + nearest["held"] >= 2, nearest


def _inside(robot: Robot, held, q: np.ndarray, part: str, obstacle: Obstacle) -> bool:
    """Some reference point of ``part`` lies inside the closed mesh obstacle."""
    bodies = robot_bodies(robot, held)
    p = bodies.parts[bodies.names.index(part)]
    world = bodies.place(p, bodies.frames(q[None]))[0]
    refs = p.body.references @ world[:3, :3].T + world[:3, 3]
    local = (refs - obstacle.pose_np[:3, 3]) @ obstacle.pose_np[:3, :3]
    return bool(inside_mesh(obstacle.mesh, local).any())


def test_penetration_depth_is_meaningful_for_meshes():
    """In overlap FCL's BVH distance is 0: the depth comes from the part's surface cover (its
    deepest point in the obstacle, within the 2 mm cover of the arm meshes)."""
    robot = Robot.ur5()
    q = np.array([0.3, -1.3, 1.6, -1.9, -1.57, 0.2])
    frames = robot.fk(torch.as_tensor(q)[None]).numpy()[0]
    meshes = link_meshes("ur5")
    placed = {link: np.asarray(meshes[link].vertices) @ frames[k, :3, :3].T + frames[k, :3, 3]
              for k, link in enumerate(MESH_LINKS[1:])}
    lowest = min(placed, key=lambda link: placed[link][:, 2].min())
    low = placed[lowest][np.argmin(placed[lowest][:, 2])]
    for depth in (0.003, 0.007, 0.02):      # a wide slab whose top lies ``depth`` above the arm's lowest point
        top = low[2] + depth
        box = Obstacle("slab", "box", make_pose((low[0], low[1], top - 0.05)), (0.6, 0.6, 0.1))
        clearance = Clearance(robot, Scene("slab", [box]))
        value, part, _ = clearance(q[None])
        assert clearance.link(int(part[0])) == lowest
        assert -depth - 0.002 - 1e-9 <= value[0] <= -depth + 1e-9, (depth, value[0])
        cert = certify_path(robot, Scene("slab", [box]), np.stack([q, q]))
        assert re.fullmatch(rf"{lowest} touches slab \((\d+\.\d) mm inside\) at 0 % of the path", cert.describe())
        assert abs(float(re.search(r"(\d+\.\d) mm", cert.describe()).group(1)) - 1000 * depth) <= 2.05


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
                _, least = sweep(model, path, [_wall(z - drop)], step=0.002)
                z += least - drop - goal
        obstacles = [_wall(z), post]
        cert = certify_path(robot, Scene("wall", obstacles), path, attachment=peg, times=np.array([0.0, 2.0]))
        collide, least = sweep(model, path, obstacles)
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
