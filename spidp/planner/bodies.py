"""The exact bodies that verdicts measure: the arm as UR's collision meshes, the tool as given, the
held object as its real shape; their FCL objects and the exact clearance of one (part, obstacle).

A ``Body`` is primitive ``Shape``s and/or a triangle mesh in its own frame. It has
- FCL pieces (one per shape, a BVH model for the mesh): exact distances while apart;
- a surface cover with a proven radius per sample (``distance.ExactBody``): a certified bound in
  overlap (the penetration depth of messages and allowances) and for the tool's tip;
- closed-form lowest points, for planes (a half-space: the deepest point of the solid, exact).
``RobotBodies`` places the parts of a robot, its tool and the held object on the frames of
``Robot.fk``, each with covering spheres that hold it (the broad phase: a sphere's distance is a
lower bound of its part's). ``apart_clearance`` measures one part against one obstacle (FCL), and
``overlap_clearance`` the depth where they meet (the surface cover, many poses at once). Covering
spheres remain the planner's model; here they only select the pairs that could be the minimum.
See docs/scenes.md, "Exact bodies".
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from functools import cached_property, lru_cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import fcl
import numpy as np
import torch

from spidp.lang.diagnostics import ConfigError
from .distance import (ExactBody, SampleTree, body_clearance, box_distance, cylinder_distance, mesh_box_bound,
                       mesh_distance, to_local)
from .meshes import MESH_LINKS, has_meshes, link_meshes
from .scene import Obstacle
from .spheres import box_surface_cover, cylinder_surface_cover, fit_cover, mesh_surface_cover, segment_cover
from .trianglemesh import TriangleMesh, as_triangle_mesh

if TYPE_CHECKING:   # the type only: trimesh is imported where the view's meshes are made
    import trimesh

__all__ = ["Shape", "Body", "TOOL", "TOOL_TIP", "TOOL_TIP_DISTANCE", "RobotBodies", "Part", "robot_bodies",
           "arm_bodies", "apart_clearance", "overlap_clearance", "split_clearance", "ObstacleModel"]

TOOL = "tool"           # the part name of the flange-mounted tool (the rest of it, when its tip is told apart)
TOOL_TIP = "tool_tip"   # the part of the tool within TOOL_TIP_DISTANCE of the TCP point
#: m: the tool's tip is its part within this distance of the TCP point (fingertips, a peg's end):
#: what a grasp, a release or a contact skill may touch (``certify.Allowance``). The open fingers
#: of a 2F-85-sized gripper (the shipped preset) are 42.5 mm off its TCP: 5 cm reaches their last
#: 2-3 cm and nothing of its body (98 mm and more from the TCP)
TOOL_TIP_DISTANCE = 0.05
DEFAULT_RESOLUTION = 0.001  # m: largest cover radius of a tool's or held object's surface sample
ARM_COVER = 0.002           # m: cover radius of the arm meshes' samples (only for depths in overlap)
BROAD_COVER = 0.004         # m: cover radius behind a held object's broad-phase spheres
#: FCL's GJK (libccd) on curved primitives (cylinder, capsule) may overshoot the exact distance
#: by a small fraction of it; that fraction is taken off those pairs' distances
GJK_RELATIVE = 1e-4
_TOUCH = 1e-9           # m: FCL distances up to this are contact (in overlap FCL returns 0 or a denormal)
_MAX_COVER_SAMPLES = 4_000_000   # a body needing more 1 mm samples is not a tool (a mesh in mm?)


# ------------------------------------------------------------------------------ shapes and bodies
@dataclass(frozen=True)
class Shape:
    """One primitive in its body's frame. ``dims``: box (x, y, z) full extents; cylinder
    (radius, length) along its local z, centred; sphere (radius,); capsule (radius, length of
    its segment along local z, centred)."""

    kind: str
    dims: tuple[float, ...]
    pose: np.ndarray            # 4x4: shape frame -> body frame
    name: str = ""

    def cover(self, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples (body frame), cover radius and slack per sample: every point of the shape's
        surface (of the whole solid, for a sphere or capsule: their core is sampled and the cover
        adds the radius) lies within the cover radius of a sample; slack is the part of it that
        is sampling error (what a distance from these samples can be below the exact one)."""
        if self.kind == "box":
            p, c = box_surface_cover(self.dims, h)
            slack = c
        elif self.kind == "cylinder":
            p, c = cylinder_surface_cover(self.dims[0], self.dims[1], h)
            slack = c
        elif self.kind == "sphere":
            p, slack = np.zeros((1, 3)), np.zeros(1)
            c = slack + self.dims[0]
        else:   # a fine 1-D cover is cheap, and lets the fit place more spheres along the segment
            p, slack = segment_cover(self.dims[1], h / 4)
            c = slack + self.dims[0]
        return p @ self.pose[:3, :3].T + self.pose[:3, 3], c, slack

    def sdf(self, x: np.ndarray) -> np.ndarray:
        """Exact signed distance of body-frame points (k, 3) to the shape."""
        p = (x - self.pose[:3, 3]) @ self.pose[:3, :3]
        if self.kind == "box":
            return box_distance(p, self.dims)
        if self.kind == "cylinder":
            return cylinder_distance(p, self.dims[0], self.dims[1])
        if self.kind == "capsule":   # distance to the segment's nearest point
            p = p.copy()
            p[:, 2] -= np.clip(p[:, 2], -0.5 * self.dims[1], 0.5 * self.dims[1])
        return np.sqrt((p * p).sum(-1)) - self.dims[0]

    def lowest(self, n: np.ndarray) -> np.ndarray:
        """min over the solid of n . x for unit directions n (k, 3) in the body frame (closed form)."""
        m = n @ self.pose[:3, :3]                       # the directions in the shape's frame
        base = n @ self.pose[:3, 3]
        if self.kind == "box":
            return base - 0.5 * (np.abs(m) @ np.asarray(self.dims, dtype=np.float64))
        r = self.dims[0]
        if self.kind == "sphere":
            return base - r
        half = 0.5 * self.dims[1]
        if self.kind == "cylinder":
            return base - half * np.abs(m[:, 2]) - r * np.sqrt(np.maximum(m[:, 0] ** 2 + m[:, 1] ** 2, 0.0))
        return base - half * np.abs(m[:, 2]) - r   # capsule

    def fcl_geometry(self):
        if self.kind == "box":
            return fcl.Box(*self.dims)
        if self.kind == "cylinder":
            return fcl.Cylinder(self.dims[0], self.dims[1])
        if self.kind == "sphere":
            return fcl.Sphere(self.dims[0])
        return fcl.Capsule(self.dims[0], self.dims[1])

    @property
    def extent(self) -> float:
        """Radius of a ball about the shape's centre that holds it."""
        if self.kind == "box":
            return 0.5 * math.sqrt(sum(d * d for d in self.dims))
        if self.kind == "cylinder":
            return math.hypot(self.dims[0], 0.5 * self.dims[1])
        if self.kind == "sphere":
            return self.dims[0]
        return self.dims[0] + 0.5 * self.dims[1]

    def trimesh(self) -> trimesh.Trimesh:
        """A triangle mesh of the shape in the body frame (for the 3D view)."""
        import trimesh   # its primitive meshes: for the view and sphere fitting, off the planner's start-up
        if self.kind == "box":
            m = trimesh.creation.box(extents=list(self.dims))
        elif self.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=self.dims[0], height=self.dims[1], sections=48)
        elif self.kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=3, radius=self.dims[0])
        else:
            m = trimesh.creation.capsule(height=self.dims[1], radius=self.dims[0], count=[24, 24])
        m.apply_transform(self.pose)
        return m


def shape_at(kind: str, dims, position=(0.0, 0.0, 0.0), name: str = "") -> Shape:
    """A shape with no rotation at ``position``."""
    pose = np.eye(4)
    pose[:3, 3] = [float(v) for v in position]
    return Shape(kind, tuple(float(d) for d in dims), pose, name)


@dataclass(frozen=True)
class Piece:
    """One FCL object of a body (a shape, or the mesh), reused: its transform is set per query."""

    obj: object                 # fcl.CollisionObject
    pose: np.ndarray            # piece frame -> body frame
    center: np.ndarray          # a ball in the body frame that holds the piece ...
    radius: float               # ... (to skip pieces that cannot be the nearest)
    curved: bool                # a cylinder or capsule: FCL's GJK tolerance applies
    lowest: object              # n (k, 3) body-frame directions -> min over the piece of n . x


class Body:
    """A rigid body's exact geometry in its own frame: primitive shapes and/or a triangle mesh.

    ``accuracy`` is the largest cover radius of its surface samples: the certified bounds taken
    from the cover (in overlap, and the tool's tip) lie at most that far below the exact value.
    """

    def __init__(self, shapes: list[Shape] | tuple[Shape, ...] = (), mesh: TriangleMesh | None = None,
                 resolution: float = DEFAULT_RESOLUTION) -> None:
        if not shapes and mesh is None:
            raise ConfigError("a body needs a mesh or at least one shape")
        self.shapes, self.resolution = tuple(shapes), float(resolution)
        self.mesh_geometry = None if mesh is None else as_triangle_mesh(mesh)   # a trimesh: its arrays

    @cached_property
    def surface_cover(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Surface samples (M, 3), their cover radii (M,) (every surface point, of the solid for
        balls and capsules, lies within its sample's radius) and the largest sampling error."""
        parts = [s.cover(self.resolution) for s in self.shapes]
        if self.mesh_geometry is not None:
            area = float(self.mesh_geometry.area)
            if area / (2.0 * self.resolution ** 2) > _MAX_COVER_SAMPLES:
                raise ConfigError(f"a mesh of {area:.3g} m^2 is too large for a {1000 * self.resolution:g} mm "
                                  "surface cover (is it in millimetres?)")
            p, c = mesh_surface_cover(self.mesh_geometry.triangles, self.resolution)
            parts.append((p, c, c))
        points = np.concatenate([p for p, _, _ in parts])
        cover = np.concatenate([c for _, c, _ in parts])
        return points, cover, float(max(s.max() for _, _, s in parts))

    @property
    def accuracy(self) -> float:
        return self.surface_cover[2]

    def covering_spheres(self, max_spheres: int) -> tuple[np.ndarray, np.ndarray]:
        """At most ``max_spheres`` balls that provably hold the body's surface (``fit_cover``)."""
        points, cover, _ = self.surface_cover
        return fit_cover(points, cover, max_spheres)

    @cached_property
    def broad_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """Eight balls that provably hold the body, for the broad phase only: fitted to a coarse
        cover (``BROAD_COVER``; cheap to build, a few mm looser than the fine one's)."""
        h = max(self.resolution, BROAD_COVER)
        parts = [s.cover(h)[:2] for s in self.shapes]
        if self.mesh_geometry is not None:
            parts.append(mesh_surface_cover(self.mesh_geometry.triangles, h))
        return fit_cover(np.concatenate([p for p, _ in parts]), np.concatenate([c for _, c in parts]), 8)

    def sdf(self, x: np.ndarray) -> np.ndarray:
        """Signed distance of body-frame points (k, 3) to the body (exact outside it; the mesh
        part counts as a surface only, unsigned, when it is not watertight)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        d = np.full(len(x), np.inf)
        for shape in self.shapes:
            d = np.minimum(d, shape.sdf(x))
        if self.mesh_geometry is not None:
            d = np.minimum(d, mesh_distance(x, self.mesh_geometry, signed=self.mesh_geometry.is_watertight))
        return d

    @cached_property
    def references(self) -> np.ndarray:
        """Points in the body, one or more in each connected part (a body wholly inside a mesh
        obstacle meets no surface: a reference point inside it shows that)."""
        refs = [s.pose[:3, 3] for s in self.shapes]
        if self.mesh_geometry is not None:   # a vertex of each connected part of the mesh
            parts = list(self.mesh_geometry.component_references())
            refs += parts or [self.mesh_geometry.vertices[0]]
        return np.array(refs, dtype=np.float64)

    @cached_property
    def ball(self) -> tuple[np.ndarray, float]:
        """A ball in the body frame that holds the whole body."""
        pts = [s.pose[:3, 3] for s in self.shapes]
        if self.mesh_geometry is not None:
            pts += list(np.asarray(self.mesh_geometry.vertices, dtype=np.float64))
        pts = np.asarray(pts, dtype=np.float64)
        lo, hi = pts.min(0), pts.max(0)
        center = 0.5 * (lo + hi)
        reach = [float(np.linalg.norm(s.pose[:3, 3] - center)) + s.extent for s in self.shapes]
        if self.mesh_geometry is not None:
            reach.append(float(np.linalg.norm(np.asarray(self.mesh_geometry.vertices) - center, axis=1).max()))
        return center, max(reach)

    @cached_property
    def exact(self) -> ExactBody:
        """The surface cover for certified bounds (the sample tree is built on first use)."""
        points, cover, accuracy = self.surface_cover
        return ExactBody(SampleTree.build(points, cover), self.sdf, self.references, accuracy)

    @cached_property
    def pieces(self) -> tuple[Piece, ...]:
        out = []
        for s in self.shapes:
            out.append(Piece(fcl.CollisionObject(s.fcl_geometry(), fcl.Transform()), s.pose, s.pose[:3, 3].copy(),
                             s.extent, s.kind in ("cylinder", "capsule"), s.lowest))
        if self.mesh_geometry is not None:
            v = np.asarray(self.mesh_geometry.vertices, dtype=np.float64)
            center = 0.5 * (v.min(0) + v.max(0))
            out.append(Piece(fcl.CollisionObject(bvh_geometry(self.mesh_geometry), fcl.Transform()), np.eye(4), center,
                             float(np.linalg.norm(v - center, axis=1).max()), False,
                             lambda n, v=v: (n @ v.T).min(axis=1)))
        return tuple(out)

    def lowest(self, n: np.ndarray) -> np.ndarray:
        """min over the body of n . x for unit directions n (k, 3) in the body frame."""
        return np.min([p.lowest(n) for p in self.pieces], axis=0)

    def mesh(self) -> trimesh.Trimesh:
        """All of the body as one trimesh in its frame (for the 3D view and sphere fitting)."""
        import trimesh   # concatenation: for the view and sphere fitting, off the planner's start-up
        parts = [s.trimesh() for s in self.shapes]
        if self.mesh_geometry is not None:
            parts.append(self.mesh_geometry.to_trimesh())
        return trimesh.util.concatenate(parts)

    def __getstate__(self) -> dict:
        """FCL objects do not pickle: they are rebuilt on first use."""
        state = dict(self.__dict__)
        state.pop("pieces", None)
        return state

    @property
    def only_spheres(self) -> bool:
        """Balls only: then the body is measured in closed form like the planner's spheres."""
        return self.mesh_geometry is None and all(s.kind == "sphere" for s in self.shapes)


_bvh_cache: dict[int, tuple[weakref.ref, object]] = {}


def bvh_geometry(mesh: TriangleMesh):
    """An FCL BVH model of a mesh, built once per mesh object."""
    hit = _bvh_cache.get(id(mesh))
    if hit is not None and hit[0]() is mesh:
        return hit[1]
    model = fcl.BVHModel()
    model.beginModel(len(mesh.vertices), len(mesh.faces))
    model.addSubModel(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32))
    model.endModel()
    _bvh_cache[id(mesh)] = (weakref.ref(mesh), model)
    return model


@lru_cache(maxsize=None)
def arm_bodies(model: str) -> tuple[Body, ...]:
    """The moving links of a shipped arm as bodies: UR's collision meshes (MESH_LINKS[1:])."""
    meshes = link_meshes(model)
    return tuple(Body(mesh=meshes[link], resolution=ARM_COVER) for link in MESH_LINKS[1:])


# ------------------------------------------------------------------------------ a robot's parts
@dataclass(frozen=True)
class Part:
    """One part of the robot: where it rides and what it is."""

    name: str
    frame: int                  # index into Robot.fk's frames (0..dof-1 joints, dof the TCP); -2: spheres
    local: np.ndarray           # 4x4: body frame -> that frame
    body: Body | None           # None: the part is its spheres (exact as they are)
    spheres: np.ndarray         # columns of RobotBodies.spheres that hold it (broad phase)


class RobotBodies:
    """The exact parts of a robot with its tool and held object, and the covering spheres of
    each. Arm: a shipped UR arm's collision meshes (``meshes.has_meshes``), else its spheres
    (which then are its model). Tool: its ``Body`` (``tool.Tool``), the rest of it and its tip
    (``TOOL_TIP_DISTANCE`` about the TCP point) told apart on request; a tool given only as
    spheres is those spheres. Held object: its ``body`` (``Attachment.body``), else its spheres.
    Spheres no joint moves (the base) have no part. Cached per robot and attachment
    (``robot_bodies``)."""

    def __init__(self, robot, attachment=None) -> None:
        self.robot, self.attachment = robot, attachment
        names = list(getattr(robot, "sphere_link_names", []))
        dof = robot.dof
        self.broad = attachment                     # what ``spheres`` passes as the attachment
        att_body = getattr(attachment, "body", None)
        if attachment is not None and att_body is not None and not att_body.only_spheres:
            centers, radii = att_body.broad_spheres
            self.broad = _Spheres(attachment.name, torch.from_numpy(centers), torch.from_numpy(radii))
        n_att = 0 if self.broad is None else int(self.broad.radii.shape[0])
        self.sphere_names = names + ([attachment.name] * n_att if attachment is not None else [])
        columns = np.array(self.sphere_names, dtype=object)
        meshed = _meshed(robot)
        parts: list[Part] = []
        seen = []
        for link in names:
            if link not in seen and link != TOOL:
                seen.append(link)
        for link in seen:
            cols = np.flatnonzero(columns[:len(names)] == link)
            if meshed and link in MESH_LINKS[1:]:
                k = MESH_LINKS.index(link) - 1
                parts.append(Part(link, k, np.eye(4), arm_bodies(robot.name)[k], cols))
            else:
                parts.append(Part(link, -2, np.eye(4), None, cols))
        tool = getattr(robot, "tool", None)
        tool_cols = np.flatnonzero(columns[:len(names)] == TOOL)
        self.tool_body: Body | None = tool if isinstance(tool, Body) else None
        if len(tool_cols):
            post = robot._fused.post.detach().cpu().double().numpy() if self.tool_body is not None else np.eye(4)
            parts.append(Part(TOOL, dof - 1, post, self.tool_body, tool_cols))
            if self.tool_body is not None:
                parts.append(Part(TOOL_TIP, dof - 1, post, self.tool_body, tool_cols))
        if attachment is not None and n_att:
            cols = np.arange(len(names), len(names) + n_att)
            body = att_body if att_body is not None and not att_body.only_spheres else None
            parts.append(Part(attachment.name, dof, np.eye(4), body, cols))
        self.parts = parts
        self.names = [p.name for p in parts]
        self.tool = self.names.index(TOOL) if TOOL in self.names else -1
        self.tip = self.names.index(TOOL_TIP) if TOOL_TIP in self.names else -1
        tcp = robot.tcp_offset.detach().cpu().double().numpy() if self.tool_body is not None else np.eye(4)
        self._tcp_in_flange = tcp[:3, 3].copy()

    @cached_property
    def fixed(self) -> np.ndarray:
        """Columns of ``spheres`` that no joint moves (the base link): they touch the surface the
        robot stands on in every plan, and no plan can change that, so they are not checked."""
        lower, upper = getattr(self.robot, "lower", None), getattr(self.robot, "upper", None)
        if not isinstance(lower, torch.Tensor) or not isinstance(upper, torch.Tensor):
            return np.zeros(0, dtype=np.int64)
        lo, hi = torch.clamp(lower, min=-math.pi), torch.clamp(upper, max=math.pi)
        centers, _ = self.spheres(torch.stack([0.25 * lo + 0.75 * hi, 0.75 * lo + 0.25 * hi]))
        return np.flatnonzero(np.linalg.norm(centers[0] - centers[1], axis=-1) < 1e-9)

    @cached_property
    def tip_split(self) -> tuple[ExactBody | None, ExactBody | None]:
        """The tool's tip and the rest of it as certified bounds: the surface samples whose cover
        ball reaches within TOOL_TIP_DISTANCE of the TCP point (tip), or beyond it (rest); signed
        distances as the tool's, cut by the ball (max of the two: a lower bound of the part's)."""
        body, c, r = self.tool_body, self._tcp_in_flange, TOOL_TIP_DISTANCE
        points, cover, accuracy = body.surface_cover
        far = np.linalg.norm(points - c, axis=1)
        refs = body.references
        ref_far = np.linalg.norm(refs - c, axis=1)

        def part(keep: np.ndarray, ref_keep: np.ndarray, sign: float) -> ExactBody | None:
            if not keep.any():      # no surface there (the tip of a tool that ends short of its TCP)
                return None

            def sdf(x: np.ndarray) -> np.ndarray:
                return np.maximum(body.sdf(x), sign * (np.linalg.norm(x - c, axis=1) - r))
            return ExactBody(SampleTree.build(points[keep], cover[keep]), sdf, refs[ref_keep], accuracy)

        tip = part(far - cover <= r, ref_far <= r, 1.0)
        rest = part(far + cover >= r, ref_far > r, -1.0)
        return tip, rest

    def frames(self, q: np.ndarray) -> np.ndarray:
        """Robot.fk frames (n, dof+1, 4, 4) as numpy."""
        with torch.no_grad():
            qt = torch.as_tensor(q).to(dtype=torch.float64)
            return self.robot.fk(qt).detach().cpu().double().numpy()

    def spheres(self, q: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            centers, radii = self.robot.spheres(q, self.broad)
        return centers.detach().cpu().double().numpy(), radii.detach().cpu().double().numpy()

    def place(self, part: Part, frames: np.ndarray) -> np.ndarray:
        """World poses (n, 4, 4) of a body part from Robot.fk frames (n, dof+1, 4, 4)."""
        return frames[:, part.frame] @ part.local


@dataclass
class _Spheres:
    """The broad-phase stand-in of a held object: its body's covering spheres."""

    name: str
    centers: torch.Tensor
    radii: torch.Tensor


def _meshed(robot) -> bool:
    """A shipped UR arm with its collision meshes: its own URDF (the file ``Robot.ur`` loads), six
    joints."""
    name = getattr(robot, "name", None)
    urdf = getattr(robot, "_urdf", None)
    if not isinstance(name, str) or urdf is None or getattr(robot, "dof", 0) != 6 or not has_meshes(name):
        return False
    shipped = Path(str(resources.files("spidp.data") / "robots" / name / f"{name}.urdf"))
    try:
        return Path(urdf[0]).resolve() == shipped.resolve()
    except OSError:
        return False


_models: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def robot_bodies(robot, attachment=None) -> RobotBodies:
    """``RobotBodies`` of (robot, attachment), built once per pair."""
    try:
        per_robot = _models.setdefault(robot, {})
    except TypeError:    # not weakly referenceable: build each time
        return RobotBodies(robot, attachment)
    hit = per_robot.get(id(attachment))
    if hit is None or hit[0]() is not attachment:
        hit = ((lambda: None) if attachment is None else weakref.ref(attachment), RobotBodies(robot, attachment))
        per_robot[id(attachment)] = hit
    return hit[1]


# ------------------------------------------------------------------------------ obstacles
class ObstacleModel:
    """An obstacle at its pose, as FCL sees it (primitives as FCL shapes, a mesh as a BVH model,
    a plane in closed form)."""

    def __init__(self, obstacle: Obstacle, pose: np.ndarray) -> None:
        self.obstacle, self.pose = obstacle, pose
        self.plane = obstacle.kind == "plane"
        self.curved = obstacle.kind == "cylinder"
        geometry = None
        if obstacle.kind == "box":
            geometry = fcl.Box(*obstacle.size)
        elif obstacle.kind == "sphere":
            geometry = fcl.Sphere(obstacle.size[0])
        elif obstacle.kind == "cylinder":
            geometry = fcl.Cylinder(obstacle.size[0], obstacle.size[1])
        elif obstacle.kind == "mesh":
            geometry = bvh_geometry(obstacle.mesh)
        self.obj = None if geometry is None else fcl.CollisionObject(geometry, fcl.Transform(pose[:3, :3], pose[:3, 3]))
        self.closed_mesh = obstacle.kind == "mesh" and not obstacle.surface_only


_REQUEST = fcl.DistanceRequest()


def apart_clearance(part: Part, world: np.ndarray, o: ObstacleModel, upper: float = math.inf) -> float | None:
    """The exact clearance of a body part at pose ``world`` (4x4) to an obstacle where they are
    apart: FCL's distance (less ``GJK_RELATIVE`` of it for curved primitives), a body wholly
    inside the other caught by reference points; against a plane the part's lowest point (closed
    form, signed). None where FCL finds them in contact: their certified value is then
    ``overlap_clearance``'s (computed for many poses at once: the surface-cover bound is a pass
    over a sample tree, which batches well). Pieces whose ball lies farther than ``upper`` are
    skipped (the result is then only known to be >= upper: inf)."""
    body = part.body
    if o.plane:
        normal = o.pose[:3, 2]
        n_body = (world[:3, :3].T @ normal)[None]
        return float(body.lowest(n_body)[0] + normal @ (world[:3, 3] - o.pose[:3, 3]))
    best = math.inf
    for piece in body.pieces:
        pose = world @ piece.pose
        if upper < math.inf:
            c = world[:3, :3] @ piece.center + world[:3, 3]
            if _ball_bound(o, c, piece.radius) >= min(best, upper):
                continue
        piece.obj.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
        d = fcl.distance(piece.obj, o.obj, _REQUEST)
        if d > 0 and (piece.curved or o.curved):
            d *= 1.0 - GJK_RELATIVE
        best = min(best, d)
    if best <= _TOUCH:      # FCL's BVH distances are 0 (or denormal) in overlap: the depth from the cover
        return None
    if best < math.inf:
        best = min(best, _contained(body, world, o))
    return float(best)


def overlap_clearance(body: Body, worlds: np.ndarray, o: ObstacleModel) -> np.ndarray:
    """The certified clearance (<= 0) of a body at poses ``worlds`` (m, 4, 4) where FCL finds it in
    contact with an obstacle: minus the depth, within the body's cover radius, of its deepest
    point in the obstacle (or of the mesh obstacle's deepest point in it)."""
    return np.minimum(0.0, body_clearance(body.exact, worlds, o.obstacle, o.pose))


def split_clearance(bodies: RobotBodies, worlds: np.ndarray, o: ObstacleModel,
                    whole: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tip, rest) of the tool at flange poses ``worlds`` (m, 4, 4): certified cover bounds of
    each (within the tool's accuracy), never below the whole tool's clearance ``whole`` (m,)
    (each part's clearance is at least the whole's)."""
    whole = np.asarray(whole, dtype=np.float64)
    return tuple(np.full(len(whole), math.inf) if part is None else
                 np.maximum(whole, body_clearance(part, worlds, o.obstacle, o.pose)) for part in bodies.tip_split)


def _ball_bound(o: ObstacleModel, center: np.ndarray, radius: float) -> float:
    """A lower bound of the distance from a ball to an obstacle (its bounding box for a mesh)."""
    local = to_local(o.pose, center[None])
    if o.obstacle.kind == "mesh":
        return float(mesh_box_bound(o.obstacle, local)[0]) - radius
    if o.obstacle.kind == "box":
        return float(box_distance(local, o.obstacle.size)[0]) - radius
    if o.obstacle.kind == "cylinder":
        return float(cylinder_distance(local, o.obstacle.size[0], o.obstacle.size[1])[0]) - radius
    return float(np.linalg.norm(local[0])) - o.obstacle.size[0] - radius


def _contained(body: Body, world: np.ndarray, o: ObstacleModel) -> float:
    """Where FCL sees two surfaces apart though one solid holds the other: a reference point of
    the body inside a closed mesh obstacle (the mesh's signed distance there), or a primitive
    obstacle's centre inside a mesh part of the body (the body's signed distance there); else inf."""
    if o.closed_mesh:
        refs = body.references @ world[:3, :3].T + world[:3, 3]
        local = to_local(o.pose, refs)
        near = mesh_box_bound(o.obstacle, local) < 0
        if near.any():
            d = mesh_distance(local[near], o.obstacle.mesh, signed=True)
            if (d < 0).any():
                return float(d.min())
        return math.inf
    if o.obstacle.kind == "mesh" or body.mesh_geometry is None:
        return math.inf   # FCL's primitives are solids: a primitive inside one is a collision already
    center, radius = body.ball
    local = (o.pose[:3, 3] - world[:3, 3]) @ world[:3, :3]
    if np.linalg.norm(local - center) > radius:
        return math.inf
    d = float(body.sdf(local[None])[0])
    return d if d < 0 else math.inf
