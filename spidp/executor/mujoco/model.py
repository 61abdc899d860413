"""Build the MuJoCo model of one run: the arm from the robot model (its fused kinematics and its
collision spheres, the tool's spheres on a flange body), the scene's obstacles as convex pieces
(spidp.executor.mujoco.parts), the part moved by the run's sampled offset, and the task object
as a free body, switched over to a rigid copy on the tool body while it is grasped.

Everything is read from the public robot model (``Robot.fk``, ``tcp_jacobian``, ``spheres``), so
any serial robot spidp can load gets the same treatment (UR5 today; all UR models through
``Robot.ur(name)``)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from spidp.lang.diagnostics import ConfigError
from spidp.params.task import held_at_start
from ...planner.robot import TOOL_LINK
from ..contact import obstacle_bounds, value as contact_value
from . import parts
from .config import OBJECT_MASS, MujocoConfig, require_mujoco, task_value
from .objects import TaskObject, task_object

WORLD_BITS = (1, 6)     # contype, conaffinity: static world geometry meets robot and objects
ROBOT_BITS = (2, 4)     # arm and tool: meet the world and objects, not themselves
OBJECT_BITS = (4, 7)    # task objects: meet everything (the tool-object pair is excluded)
DOWN = np.diag([1.0, -1.0, -1.0])   # an upright object's frame: z points down


@dataclass
class Model:
    """The compiled model and what the world needs to find in it."""

    mj: object                              # mujoco.MjModel
    dof: int
    qpos: np.ndarray                        # (dof,) qpos address per arm joint
    dofs: np.ndarray                        # (dof,) qvel address per arm joint
    tcp_site: int
    tool_body: int
    geom_label: list[str]                   # per geom: robot link, obstacle or object name
    robot_geoms: np.ndarray                 # bool per geom: arm or tool (not the held object's copy)
    object: TaskObject | None
    object_body: int = -1
    object_qpos: int = -1                   # address of the object's free joint in qpos
    object_geoms: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))   # of the free body
    held_geoms: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))     # copies on the tool
    object_start: np.ndarray | None = None  # 4x4 standing pose, None: it appears in the gripper
    held_at_start: bool = False
    parts: list[str] = field(default_factory=list)              # obstacles moved with the part offset
    notes: list[str] = field(default_factory=list)              # what the model assumes, in words


def _quat(rot: np.ndarray) -> list[float]:
    mujoco = require_mujoco()
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=float).reshape(9))
    return q.tolist()


def _place(el, pose: np.ndarray) -> None:
    el.pos = np.asarray(pose[:3, 3], dtype=float).tolist()
    el.quat = _quat(pose[:3, :3])


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy().astype(float) if isinstance(t, torch.Tensor) else np.asarray(t, dtype=float)


# ----------------------------------------------------------------------------------- the arm
def arm_chain(robot) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Per joint the static transform from the previous joint frame (the base for the first) and
    the rotation axis in its own frame, and the flange in the last joint's frame, from the
    robot's forward kinematics and Jacobian at q = 0 (frames there differ by the static parts)."""
    q0 = torch.zeros(robot.dof, dtype=torch.float64)
    with torch.no_grad():
        frames = _np(robot.fk(q0))
        _, jac = robot.tcp_jacobian(q0)
    jac = _np(jac)
    pre, axes = [], []
    for j in range(robot.dof):
        prev = frames[j - 1] if j else np.eye(4)
        pre.append(np.linalg.solve(prev, frames[j]))
        axes.append(frames[j][:3, :3].T @ jac[3:, j])
    flange = frames[-1] @ np.linalg.inv(_np(robot.tcp_offset))
    return pre, axes, np.linalg.solve(frames[robot.dof - 1], flange)


def sphere_frames(robot) -> list[tuple[int, np.ndarray, float, str]]:
    """(joint frame, centre in that frame, radius, link) per collision sphere: the last joint frame
    in which the sphere stays put over random configurations (a sphere on a joint's axis is
    equally well carried by either side of it)."""
    gen = torch.Generator().manual_seed(0)
    qs = (torch.rand(3, robot.dof, generator=gen, dtype=torch.float64) - 0.5) * 2 * math.pi
    with torch.no_grad():
        centres, radii = robot.spheres(qs)
        frames = robot.fk(qs)
    centres, radii, frames = _np(centres), _np(radii), _np(frames)
    out = []
    for s, link in enumerate(robot.sphere_link_names):
        for k in range(robot.dof - 1, -1, -1):
            local = [np.linalg.solve(frames[i, k], np.append(centres[i, s], 1.0))[:3] for i in range(len(qs))]
            if max(np.linalg.norm(x - local[0]) for x in local) < 1e-9:
                out.append((k, local[0], float(radii[s]), link))
                break
        else:
            raise ConfigError(f"collision sphere {s} of link {link!r} does not ride on any joint frame")
    return out


def add_arm(spec, robot, cfg: MujocoConfig, labels: dict) -> tuple[list, object]:
    mujoco = require_mujoco()
    pre, axes, flange = arm_chain(robot)
    spheres = sphere_frames(robot)
    lower, upper = _np(robot.lower), _np(robot.upper)
    parent, bodies = spec.worldbody, []
    for j in range(robot.dof):
        body = parent.add_body()
        body.name = f"link{j}"
        _place(body, pre[j])
        joint = body.add_joint()
        joint.name, joint.type = robot.joint_names[j], mujoco.mjtJoint.mjJNT_HINGE
        joint.axis = (axes[j] / np.linalg.norm(axes[j])).tolist()
        joint.range = [float(lower[j]), float(upper[j])]
        joint.armature = float(cfg.per_joint(cfg.armature, robot.dof)[j])
        bodies.append(body)
        parent = body
    tool = bodies[-1].add_body()
    tool.name = "tool"
    _place(tool, flange)
    inv_flange = np.linalg.inv(flange)
    n_geoms = {b.name: 0 for b in bodies + [tool]}
    if robot.tool is not None:
        n_geoms[tool.name] = add_tool(spec, tool, robot.tool, cfg, labels)
    for k, centre, radius, link in spheres:
        body, c = bodies[k], centre
        if link == TOOL_LINK:
            if robot.tool is not None:          # its exact shapes stand in for its covering spheres
                continue
            body, c = tool, (inv_flange @ np.append(centre, 1.0))[:3]
        g = body.add_geom()
        g.name = f"{link}#{n_geoms[body.name]}"
        n_geoms[body.name] += 1
        g.type, g.size, g.pos = mujoco.mjtGeom.mjGEOM_SPHERE, [radius, 0, 0], c.tolist()
        g.density = cfg.link_density
        g.contype, g.conaffinity = ROBOT_BITS
        labels[g.name] = link
    for b in bodies + [tool]:
        if n_geoms[b.name] == 0:                # no geometry: a small mass keeps the dynamics defined
            b.mass, b.inertia, b.explicitinertial = 0.05, [1e-5] * 3, True
    site = tool.add_site()
    site.name = "tcp"
    _place(site, _np(robot.tcp_offset))
    for j in range(robot.dof):
        act = spec.add_actuator()
        act.name, act.target, act.trntype = f"servo{j}", robot.joint_names[j], mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=float(cfg.per_joint(cfg.kp, robot.dof)[j]), kv=0.0)   # kv: JointServo
    return bodies, tool


def _tool_size(shape) -> list[float]:
    """MuJoCo's size of a tool shape: half extents, or radius and half length."""
    d = shape.dims
    if shape.kind == "box":
        return [0.5 * d[0], 0.5 * d[1], 0.5 * d[2]]
    if shape.kind == "sphere":
        return [d[0], 0.0, 0.0]
    return [d[0], 0.5 * d[1], 0.0]                 # cylinder, capsule: radius, half length along z


def add_tool(spec, body, tool, cfg: MujocoConfig, labels: dict) -> int:
    """The tool's exact shapes (spidp.planner.tool.Tool, flange frame) as geoms of the tool body;
    its mesh as convex pieces. Returns the number of geoms."""
    mujoco = require_mujoco()
    kinds = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
             "sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE}
    geoms = []
    for i, shape in enumerate(tool.shapes):
        geoms.append(_primitive(body, f"tool:{shape.name or i}", kinds[shape.kind], _tool_size(shape), shape.pose))
    if tool.mesh_geometry is not None:
        for i, piece in enumerate(parts.mesh_pieces(tool.mesh_geometry, min(cfg.voxel_pitch, 0.005),
                                                    f"tool {tool.name!r}")):
            geoms.append(add_piece(spec, body, f"tool:mesh#{i}", piece))
    for g in geoms:
        g.density = cfg.tool_density
        g.contype, g.conaffinity = ROBOT_BITS
        labels[g.name] = TOOL_LINK
    return len(geoms)


# ----------------------------------------------------------------------------------- the scene
def _hole_cuts(obstacle, pose: np.ndarray, holes, lo: np.ndarray, hi: np.ndarray) -> list[parts.HoleCut] | None:
    """The holes (name, position in the base frame, axis, diameter, depth) that open into this
    obstacle's top face, in its local frame; None when none do."""
    inv = np.linalg.inv(pose)
    cuts = []
    for name, position, axis, diameter, depth in holes:
        p = (inv @ np.append(position, 1.0))[:3]
        a = inv[:3, :3] @ axis
        on_top = abs(p[2] - hi[2]) < 1e-3 and np.all(p[:2] > lo[:2]) and np.all(p[:2] < hi[:2])
        if not on_top:
            continue
        if a[2] > -math.cos(math.radians(1.0)):
            raise ConfigError(f"hole {name!r} opens into the top face of {obstacle.name!r} but its axis is not "
                              "the face's inward normal; MuJoCo cuts only holes straight into a face")
        cuts.append(parts.HoleCut(name, float(p[0]), float(p[1]), 0.5 * diameter, float(depth)))
    return cuts or None


_CHECKED: dict[tuple, float] = {}   # (mesh, nominal holes, cut settings) -> disagreement found


def obstacle_pieces(obstacle, cuts: list[parts.HoleCut] | None, task: dict, cfg: MujocoConfig,
                    nominal_cuts: list[parts.HoleCut] | None = None) -> list:
    """Convex pieces of one obstacle in its own frame (``cuts``: the holes opening into it). A mesh
    is checked against its cut at the nominal hole positions (once per mesh and holes)."""
    chamfer = float(contact_value(task, "chamfer"))
    bounds = obstacle_bounds(obstacle)
    if cuts:
        if obstacle.kind == "mesh":
            if obstacle.surface_only:
                raise ConfigError(f"obstacle {obstacle.name!r}: its mesh is not watertight, so its holes cannot "
                                  "be checked for MuJoCo")
            key = (id(obstacle.mesh), tuple(nominal_cuts or cuts), chamfer, cfg.hole_sectors)
            if key not in _CHECKED:
                _CHECKED[key] = parts.check(obstacle.mesh, parts.holed_box(*bounds, list(key[1]), chamfer,
                                                                           cfg.hole_sectors, obstacle.name),
                                            obstacle.name)
        return parts.holed_box(*bounds, cuts, chamfer, cfg.hole_sectors, obstacle.name)
    if obstacle.kind == "box":
        return [parts.Box(np.zeros(3), bounds[1])]
    if obstacle.kind != "mesh":
        return [obstacle.kind]                   # sphere, cylinder, plane: native MuJoCo geoms
    return parts.mesh_pieces(obstacle.mesh, cfg.voxel_pitch, f"obstacle {obstacle.name!r}")


def _primitive(body, name: str, kind, size: list[float], pose: np.ndarray | None = None):
    g = body.add_geom()
    g.name, g.type, g.size = name, kind, size
    if pose is not None:
        _place(g, pose)
    return g


def add_piece(spec, body, name: str, piece) -> object:
    """A geom for a convex piece (parts.Box or parts.Convex) in ``body``'s frame."""
    mujoco = require_mujoco()
    g = body.add_geom()
    g.name = name
    if isinstance(piece, parts.Box):
        g.type, g.size, g.pos = mujoco.mjtGeom.mjGEOM_BOX, piece.half.tolist(), piece.center.tolist()
    else:
        mesh = spec.add_mesh()
        mesh.name = f"{name}:mesh"
        mesh.uservert = np.asarray(piece.vertices, dtype=float).reshape(-1).tolist()
        g.type, g.meshname = mujoco.mjtGeom.mjGEOM_MESH, mesh.name
    return g


def add_scene(spec, scene, world, task: dict, cfg: MujocoConfig, labels: dict) -> list[str]:
    """Static bodies for the obstacles. An obstacle that the task's holes open into is the part:
    it moves by the run's part offset, and its holes are cut at their sampled true positions."""
    mujoco = require_mujoco()
    axes = [np.asarray(h.get("axis", [0.0, 0.0, -1.0]), dtype=float) for h in task.get("hole", []) or []
            if "position" in h]
    nominal = [(h.name, h.nominal, a, h.diameter, h.depth) for h, a in zip(world.holes, axes)]
    true = [(h.name, h.true, a, h.diameter, h.depth) for h, a in zip(world.holes, axes)]
    moved = world.part_poses(scene)           # where the kinematic judge has the part too
    for o in (scene.obstacles if scene is not None else []):
        pose = moved.get(o.name, o.pose_np).copy()
        bounds = obstacle_bounds(o)
        cuts = plain = _hole_cuts(o, o.pose_np, nominal, *bounds) if o.name in moved else None
        if plain:
            cuts = _hole_cuts(o, pose, true, *bounds)
        pieces = obstacle_pieces(o, cuts, task, cfg, plain)
        body = spec.worldbody.add_body()
        body.name = o.name
        _place(body, pose)
        for i, piece in enumerate(pieces):
            name = o.name if len(pieces) == 1 else f"{o.name}#{i}"
            if piece == "sphere":               # native MuJoCo primitives
                g = _primitive(body, name, mujoco.mjtGeom.mjGEOM_SPHERE, [o.size[0], 0, 0])
            elif piece == "cylinder":
                g = _primitive(body, name, mujoco.mjtGeom.mjGEOM_CYLINDER, [o.size[0], 0.5 * o.size[1], 0])
            elif piece == "plane":
                g = _primitive(body, name, mujoco.mjtGeom.mjGEOM_PLANE, [0, 0, 1])
            else:
                g = add_piece(spec, body, name, piece)
            labels[name] = o.name
            g.contype, g.conaffinity = WORLD_BITS
    return list(moved)


# ----------------------------------------------------------------------------------- the object
def _object_geom(body, spec_name: str, piece, bits: tuple[int, int]):
    mujoco = require_mujoco()
    g = body.add_geom()
    g.name = spec_name
    g.type, g.size = mujoco.mjtGeom.mjGEOM_CYLINDER, [piece.radius, 0.5 * abs(piece.z1 - piece.z0), 0]
    g.pos = [0.0, 0.0, 0.5 * (piece.z0 + piece.z1)]
    g.contype, g.conaffinity = bits
    g.condim = 4
    return g


def add_object(spec, obj: TaskObject, tool, labels: dict):
    """The object twice: a free body (standing, released) and massless copies of its pieces on the
    tool body, switched on while it is held (compiled colliding: MuJoCo 4 bounds only the geoms
    compiled to collide, and refuses to switch on any other). A held object is then rigidly part of the tool, and
    its contacts act on the arm (MuJoCo's soft contacts and welds would let a light body sink
    into the part under the search force)."""
    body = spec.worldbody.add_body()
    body.name = f"object:{obj.name}"
    body.add_freejoint()
    volume = sum(p.volume for p in obj.pieces)
    for i, p in enumerate(obj.pieces):
        g = _object_geom(body, f"{obj.name}#{i}", p, OBJECT_BITS)
        g.density = obj.mass / volume
        labels[g.name] = obj.name
        h = _object_geom(tool, f"{obj.name}@tool#{i}", p, OBJECT_BITS)    # switched off after compiling
        h.density = 0.0
        labels[h.name] = obj.name
    ex = spec.add_exclude()
    ex.bodyname1, ex.bodyname2 = tool.name, body.name
    return body


# ----------------------------------------------------------------------------------- all of it
def build(robot, scene, task: dict, world, rng: np.random.Generator, cfg: MujocoConfig) -> Model:
    """Compile the model of one run (``world``: the sampled contact.World; ``rng`` draws the
    object's standing position after it)."""
    mujoco = require_mujoco()
    spec = mujoco.MjSpec()
    spec.modelname = "spidp"
    spec.compiler.degree = False                # MjSpec's default is degrees
    spec.option.timestep = cfg.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    friction = [float(world.friction), cfg.friction_torsion, cfg.friction_rolling]
    labels: dict[str, str] = {}
    bodies, tool = add_arm(spec, robot, cfg, labels)
    moved = add_scene(spec, scene, world, task, cfg, labels)
    obj = task_object(task, cfg.object_mass or OBJECT_MASS)
    obj_body = add_object(spec, obj, tool, labels) if obj is not None else None
    start = None
    if obj is not None and task_value(task, "object_position") is not None:
        p = np.asarray(task_value(task, "object_position"), dtype=float).reshape(3).copy()
        p[:2] += rng.normal(0.0, float(task_value(task, "object_position_sigma")), 2)
        start = np.eye(4)
        start[:3, :3] = DOWN
        start[:3, 3] = p + np.array([0.0, 0.0, obj.bottom])
    m = spec.compile()
    m.geom_friction[:] = friction               # one sampled coefficient for every pair (MuJoCo takes the max)
    names = [m.geom(i).name for i in range(m.ngeom)]
    arm_ids = {m.body(b.name).id for b in bodies}
    tool_id = m.body("tool").id
    held = np.array([n.startswith(f"{obj.name}@tool#") for n in names]) if obj is not None else np.zeros(m.ngeom, bool)
    robot_geoms = np.array([int(m.geom_bodyid[i]) in arm_ids | {tool_id} for i in range(m.ngeom)]) & ~held
    model = Model(m, robot.dof, np.array([m.joint(n).qposadr[0] for n in robot.joint_names]),
                  np.array([m.joint(n).dofadr[0] for n in robot.joint_names]), m.site("tcp").id, tool_id,
                  [labels.get(n, n) for n in names], robot_geoms, obj, parts=moved)
    if robot.tool is not None and getattr(robot.tool, "assumed", False):
        model.notes.append(f"the tool is the {robot.tool.describe()}: MuJoCo collides it as a solid")
    if robot.tool is None and float(np.linalg.norm(_np(robot.tcp_offset)[:3, 3])) > 1e-6:
        model.notes.append("the TCP is offset from the flange but no tool geometry is given: nothing is "
                           "between them in MuJoCo")
    if obj_body is not None:
        model.object_body = m.body(obj_body.name).id
        model.object_qpos = int(m.jnt_qposadr[m.body_jntadr[model.object_body]])
        model.object_geoms = np.flatnonzero(m.geom_bodyid == model.object_body)
        model.held_geoms = np.flatnonzero(held)
        model.object_start = start
        model.held_at_start = start is None and held_at_start(task)
    return model
