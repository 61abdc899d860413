"""An independent judge of URScript programs: the UR controller's run of a program, measured with FCL.

Not part of spidp: the bench (bench/safety_programs.py) compares spidp's verdicts with this one,
so nothing here uses spidp's executor, interpreter, checker, certification or robot kinematics.
It reads the program with spidp's parser (the IR) and the scene with spidp's scene loader, and
does the rest itself:

- **Kinematics.** Forward kinematics as the standard DH product of UR's published parameters
  (``DH``); link frame k (the frame UR's meshes ship in, spidp/data/robots/<model>/collision/) is
  ``DH_{k-1} Rz(q_k) Tz(d_k)``, the frame after joint k on its axis; the flange is DH frame 6.
  Inverse kinematics in closed form (the eight solutions of the spherical-wrist arm), each joint
  free to take any 2 pi turn within UR's +-2 pi limits.
- **The controller's IK choice.** A pose target (``movej(p)``, ``get_inverse_kin(p, qnear=q)``)
  becomes the solution nearest ``qnear``, else the current joints, by the sum of squared joint
  differences over every solution and turn (``Arm.nearest``). ``movel``/``movep`` follow the TCP
  line with the solution tracked continuously from the start; ``movec`` the circle through the
  via point, the orientation interpolated from start to target (mode 0); ``movej`` the straight
  joint line. Blend radii must be 0 (a blend is reported as not modelled).
- **Every path.** Sets of concrete states (joints, TCP, held object, variables) flow through the
  program: both sides of every ``if`` whose condition is only known at run time (inputs), every
  pass of a ``while`` until no new state reaches its head (``while (True):`` from wherever the
  last pass ended, counter loops over all their values), each call site with its arguments, and
  the program's restart from where it ended. Each motion is judged from every state it starts
  in.
- **Exact bodies.** UR's collision meshes, the tool as the config gives it (mesh and shapes), the
  held object's real shape (``HELD``) and the scene's obstacles as FCL objects. A path is swept
  so that no point of a body moves more than ``STEP`` between the configurations measured while
  a body is within ``NEAR`` of an obstacle (``Cell.sweep``: per body and obstacle, the next
  measurement is where the body's motion bound, from its per-joint reach ``Cell.reach``, could
  have used up the clearance above ``NEAR``).
- **Intended contact.** Only the held object, only against obstacles, only within
  ``CONTACT_ZONE`` of TCP travel after a grasp (lifting it off its support) or before a release
  (setting it down), and only up to ``CONTACT_DEPTH`` deep. Everything else is checked.

As a script it judges one program (a row per motion and start, then a JSON line):

    .venv/bin/python bench/reference_controller.py PROG CONFIG [--no-restart]

Not modelled (a program that needs them is judged ``unknown`` with the reason): blends (r > 0),
force mode, servo/speed commands, threads that move the robot, targets known only at run time.
Self-collision, the objects a program leaves behind and the cable are not modelled at all.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import fcl
import numpy as np
import trimesh
import yaml
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from spidp.frontends.urscript import parse
from spidp.lang import ir
from spidp.params.defaults import HOME_Q   # spidp's documented default start (a fact, not its code)

if TYPE_CHECKING:
    from spidp.planner.scene import Obstacle

ROOT = Path(__file__).resolve().parents[1]
MESH_DIR = ROOT / "spidp" / "data" / "robots"

#: UR's published DH parameters (d1, a2, a3, d4, d5, d6), metres; alpha = (pi/2, 0, 0, pi/2, -pi/2, 0).
#: Source: UR's "DH parameters for calculations of kinematics and dynamics" (the same values as
#: config/<model>/default_kinematics.yaml of UR's ROS 2 description).
DH = {"ur3": (0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819),
      "ur5": (0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823),
      "ur10": (0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922),
      "ur3e": (0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921),
      "ur5e": (0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996),
      "ur10e": (0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655),
      "ur16e": (0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655)}
ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
JOINT_LIMIT = 2 * math.pi        # rad: every joint, UR e-Series manual (working range +-360 deg)
LINKS = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")

STEP = 0.0015          # m: most any point moves between measured configurations near an obstacle
NEAR = 0.02            # m: a body farther than this from an obstacle is measured only as often as needed
CLEAR = 0.002          # m: a path is clear when every non-exempt distance is at least this
CONTACT_ZONE = 0.03    # m of TCP travel after a grasp / before a release where the held object may touch
CONTACT_DEPTH = 0.001  # m: how deep the held object may press into its support there
TOUCH = 0.0005         # m: a held object this close to an obstacle rests on it (its support)
IK_TOL = 1e-6          # m / rad: a closed-form solution is accepted when its FK matches this well
MAX_PASSES = 40        # loop passes (and restarts) before a loop counts as unbounded
JOINT_JUMP = 0.05      # rad per mm of TCP travel: a larger joint step along a TCP line is a singularity

#: held objects by spidp's [task] object name, as solids in the TCP frame (their definition in
#: spidp.planner.robot.Attachment / spidp.skills.gripper): (kind, size, centre along TCP z)
HELD = {"cup": ("cylinder", (0.04, 0.10), 0.05),      # r 4 cm, h 10 cm, its near end at the TCP
        "peg": ("cylinder", (0.004, 0.04), -0.02)}    # r 4 mm, h 4 cm, its tip at the TCP


class NotModelled(Exception):
    """The program does something this judge does not model (the verdict is ``unknown``)."""


# ---------------------------------------------------------------- poses
def pose_matrix(p: Iterable[float]) -> np.ndarray:
    """URScript pose ``p[x, y, z, rx, ry, rz]`` (rotation vector) -> 4x4."""
    p = np.asarray(list(p), dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(p[3:]).as_matrix()
    m[:3, 3] = p[:3]
    return m


def matrix_pose(m: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.concatenate([m[:3, 3], Rotation.from_matrix(m[:3, :3]).as_rotvec()]))


def _rz(q: np.ndarray) -> np.ndarray:
    out = np.zeros(q.shape + (4, 4))
    c, s = np.cos(q), np.sin(q)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 2, 2] = out[..., 3, 3] = 1.0
    return out


def _fixed(a: float, alpha: float, d_next: float) -> np.ndarray:
    """Tx(a) Rx(alpha) Tz(d_next): from one link frame's joint to the next one's."""
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1, 0, 0, a], [0, c, -s, -s * d_next], [0, s, c, c * d_next], [0, 0, 0, 1.0]])


# ---------------------------------------------------------------- the arm
class Arm:
    """A UR arm from its DH parameters: link frames, closed-form IK, the controller's choice."""

    def __init__(self, model: str) -> None:
        if model not in DH:
            raise NotModelled(f"no DH parameters for {model!r} (known: {', '.join(DH)})")
        self.model = model
        d1, a2, a3, d4, d5, d6 = DH[model]
        self.d = (d1, 0.0, 0.0, d4, d5, d6)
        self.a = (0.0, a2, a3, 0.0, 0.0, 0.0)
        self.lower = np.full(6, -JOINT_LIMIT)
        self.upper = np.full(6, JOINT_LIMIT)
        # link frame k+1 = link frame k . Rz(q_k) . Tx(a_k) Rx(alpha_k) Tz(d_{k+1})
        self._between = [_fixed(self.a[k], ALPHA[k], self.d[k + 1]) for k in range(5)]

    def frames(self, q: np.ndarray) -> np.ndarray:
        """Link frames 1..6 (the frame after each joint, on its axis) for joints ``q`` (n, 6): (n, 6, 4, 4)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        t = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
        t[:, 2, 3] = self.d[0]
        out = []
        for k in range(6):
            t = t @ _rz(q[:, k])
            out.append(t)
            if k < 5:
                t = t @ self._between[k]
        return np.stack(out, 1)

    def flange(self, q: np.ndarray) -> np.ndarray:
        """The flange (DH frame 6 = link frame 6) in the base frame: (n, 4, 4)."""
        return self.frames(q)[:, 5]

    def dh_product(self, q: Iterable[float]) -> np.ndarray:
        """The textbook product of Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i): DH frame 6 (for the tests)."""
        t = np.eye(4)
        for k, qk in enumerate(q):
            c, s, ca, sa = math.cos(qk), math.sin(qk), math.cos(ALPHA[k]), math.sin(ALPHA[k])
            t = t @ np.array([[c, -s * ca, s * sa, self.a[k] * c], [s, c * ca, -c * sa, self.a[k] * s],
                              [0, sa, ca, self.d[k]], [0, 0, 0, 1.0]])
        return t

    def ik(self, flange: np.ndarray) -> np.ndarray:
        """Every solution for the flange pose(s) ``flange`` (4, 4) or (n, 4, 4): (n, 8, 6), NaN where
        none exists, angles in (-pi, pi]."""
        t = np.asarray(flange, dtype=np.float64).reshape(-1, 4, 4)
        n = len(t)
        d1, _, _, d4, d5, d6 = self.d
        a2, a3 = self.a[1], self.a[2]
        out = np.full((n, 8, 6), np.nan)
        p6, z6 = t[:, :3, 3], t[:, :3, 2]
        x6, y6 = t[:, :3, 0], t[:, :3, 1]
        p5 = p6 - d6 * z6
        r = np.hypot(p5[:, 0], p5[:, 1])
        psi = np.arctan2(p5[:, 1], p5[:, 0])
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = d4 / r
        for i1, sign1 in enumerate((1.0, -1.0)):
            # p5 . z1 = d4 with z1 = (sin q1, -cos q1, 0): r sin(q1 - psi) = d4
            q1 = psi + (np.arcsin(ratio) if sign1 > 0 else math.pi - np.arcsin(ratio))
            s1, c1 = np.sin(q1), np.cos(q1)
            z1 = np.stack([s1, -c1, np.zeros_like(s1)], -1)
            c5 = np.clip(((p6 * z1).sum(-1) - d4) / d6, -2.0, 2.0)
            for i5, sign5 in enumerate((1.0, -1.0)):
                q5 = sign5 * np.arccos(np.clip(c5, -1.0, 1.0))
                s5 = np.sin(q5)
                valid = np.abs(c5) <= 1.0 + 1e-9
                safe = np.where(np.abs(s5) < 1e-9, 1e-9, s5)
                q6 = np.arctan2(-(y6 * z1).sum(-1) / safe, (x6 * z1).sum(-1) / safe)
                # frame 4 from the flange: T4 = T6 . (Rz(q6) Tz(d6))^-1 . (Rz(q5) Tz(d5) Rx(-pi/2))^-1
                t56 = _rz(q6)
                t56[:, 2, 3] = d6
                t45 = _rz(q5) @ _fixed(0.0, -math.pi / 2, 0.0)
                t45[:, :3, 3] = t45[:, :3, 3] + np.stack([np.zeros(n), np.zeros(n), np.full(n, d5)], -1)
                t4 = t @ np.linalg.inv(t56) @ np.linalg.inv(t45)
                # in frame 1 (origin at the shoulder, x1 = (c1, s1, 0), y1 = base z)
                rel = t4[:, :3, 3] - np.array([0.0, 0.0, d1])
                x = rel[:, 0] * c1 + rel[:, 1] * s1
                y = rel[:, 2]
                x4 = t4[:, :3, 0]
                phi = np.arctan2(x4[:, 2], x4[:, 0] * c1 + x4[:, 1] * s1)
                c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3)
                for i3, sign3 in enumerate((1.0, -1.0)):
                    q3 = sign3 * np.arccos(np.clip(c3, -1.0, 1.0))
                    q2 = np.arctan2(y, x) - np.arctan2(a3 * np.sin(q3), a2 + a3 * np.cos(q3))
                    q4 = phi - q2 - q3
                    sol = np.stack([q1, q2, q3, q4, q5, q6], -1)
                    ok = valid & (np.abs(c3) <= 1.0 + 1e-9) & np.isfinite(ratio) & (np.abs(ratio) <= 1.0)
                    out[:, i1 * 4 + i5 * 2 + i3] = np.where(ok[:, None], _wrap(sol), np.nan)
        # keep what really reaches the pose (clipped cosines near the workspace edge do not)
        good = np.isfinite(out).all(-1)
        if good.any():
            idx = np.nonzero(good)
            err = self._error(self.flange(out[idx]), t[idx[0]])
            bad = err > IK_TOL
            out[idx[0][bad], idx[1][bad]] = np.nan
        return out

    @staticmethod
    def _error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.maximum(np.abs(a[:, :3, 3] - b[:, :3, 3]).max(-1), np.abs(a[:, :3, :3] - b[:, :3, :3]).max((-1, -2)))

    def turns(self, sols: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Each solution with every joint turned by the multiple of 2 pi (within the limits) nearest
        ``ref``: the best representative of each solution with respect to ``ref``. (..., 6)."""
        k = np.round((ref - sols) / (2 * math.pi))
        best = sols + 2 * math.pi * k
        for shift in (-1.0, 1.0):   # the rounded turn may leave the limits: take the nearest that fits
            alt = best + 2 * math.pi * shift
            inside = (best >= self.lower - 1e-9) & (best <= self.upper + 1e-9)
            alt_in = (alt >= self.lower - 1e-9) & (alt <= self.upper + 1e-9)
            better = ~inside & alt_in
            best = np.where(better, alt, best)
        return best

    def nearest(self, sols: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray | None, list[np.ndarray]]:
        """The solution the controller takes: nearest ``ref`` by the sum of squared joint differences
        over every solution and joint turn (the sum is separable, so each joint's best turn is
        independent). Returns it (or None) and all distinct candidates sorted by that distance."""
        ref = np.asarray(ref, dtype=np.float64)
        sols = sols[np.isfinite(sols).all(-1)]
        if not len(sols):
            return None, []
        cands = self.turns(sols, ref)
        inside = ((cands >= self.lower - 1e-9) & (cands <= self.upper + 1e-9)).all(-1)
        cands = cands[inside]
        if not len(cands):
            return None, []
        cost = ((cands - ref) ** 2).sum(-1)
        order = np.argsort(cost, kind="stable")
        distinct: list[np.ndarray] = []
        for i in order:
            if all(np.abs(cands[i] - c).max() > 1e-6 for c in distinct):
                distinct.append(cands[i])
        return distinct[0], distinct


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2 * math.pi) - math.pi


# ---------------------------------------------------------------- bodies and obstacles
def _hull(mesh: trimesh.Trimesh) -> fcl.Convex:
    h = mesh.convex_hull
    return fcl.Convex(np.asarray(h.vertices, dtype=np.float64), len(h.faces),
                      np.hstack([np.full((len(h.faces), 1), 3), h.faces]).ravel().astype(np.int64))


def _bvh(mesh: trimesh.Trimesh) -> fcl.BVHModel:
    model = fcl.BVHModel()
    model.beginModel(len(mesh.vertices), len(mesh.faces))
    model.addSubModel(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64))
    model.endModel()
    return model


@dataclass
class Body:
    """A rigid body that moves with link frame ``link`` (0-based: 5 is the flange), placed at
    ``local`` in that frame; ``points`` (in the link frame) bound how far it reaches."""

    name: str
    kind: str                 # "arm", "tool", "held"
    link: int
    geometry: Any             # fcl geometry
    local: np.ndarray
    points: np.ndarray
    hull: Any = None          # fcl.Convex of a mesh body's convex hull (for penetration depths)


def _primitive(kind: str, size: tuple[float, ...]) -> tuple[Any, np.ndarray]:
    """An FCL primitive and corner points that enclose it (its own frame, centred)."""
    if kind == "box":
        sx, sy, sz = size
        geom = fcl.Box(sx, sy, sz)
        half = np.array([sx, sy, sz]) / 2
    elif kind == "cylinder":
        r, h = size
        geom = fcl.Cylinder(r, h)
        half = np.array([r, r, h / 2])
    elif kind == "sphere":
        geom = fcl.Sphere(size[0])
        half = np.full(3, size[0])
    elif kind == "capsule":
        r, length = size
        geom = fcl.Capsule(r, length)
        half = np.array([r, r, length / 2 + r])
    else:
        raise NotModelled(f"shape type {kind!r}")
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    return geom, corners


def _place(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


def arm_bodies(model: str) -> list[Body]:
    """UR's collision meshes of the six moving links (spidp/data/robots/<model>/collision/), each in
    its link frame. The base never moves and is not a body."""
    out = []
    for k, link in enumerate(LINKS):
        mesh = trimesh.load(MESH_DIR / model / "collision" / f"{link}.stl", force="mesh")
        out.append(Body(link, "arm", k, _bvh(mesh), np.eye(4), np.asarray(mesh.vertices), _hull(mesh)))
    return out


def tool_bodies(table: dict | None, base_dir: Path) -> list[Body]:
    """The tool of a config's ``[robot.tool]`` (docs/scenes.md): a mesh (``mesh_scale``,
    ``mesh_pose``) and shapes (box/cylinder/sphere/capsule with a pose), in the flange frame."""
    if not table:
        return []
    if "preset" in table:
        raise NotModelled("a tool preset (give the tool's mesh or shapes)")
    out = []
    if "mesh" in table:
        mesh = trimesh.load(base_dir / table["mesh"], force="mesh")
        mesh.apply_scale(float(table.get("mesh_scale", 1.0)))
        local = pose_matrix(table.get("mesh_pose", [0.0] * 6))
        out.append(Body(str(table.get("name", "tool")), "tool", 5, _bvh(mesh), local,
                        _place(np.asarray(mesh.vertices), local), _hull(mesh)))
    for i, shape in enumerate(table.get("shape", [])):
        kind = shape["type"]
        size = {"box": lambda s: tuple(s["size"]), "cylinder": lambda s: (s["radius"], s["length"]),
                "sphere": lambda s: (s["radius"],), "capsule": lambda s: (s["radius"], s["length"])}[kind](shape)
        geom, corners = _primitive(kind, size)
        local = pose_matrix(shape.get("pose", [0.0] * 6))
        out.append(Body(str(shape.get("name", f"tool shape {i}")), "tool", 5, geom, local, _place(corners, local)))
    return out


def held_body(name: str, tcp: np.ndarray) -> Body:
    """The held object's real shape (``HELD``) hanging on the TCP ``tcp`` (flange -> TCP)."""
    if name not in HELD:
        raise NotModelled(f"held object {name!r} (known: {', '.join(HELD)})")
    kind, size, centre = HELD[name]
    geom, corners = _primitive(kind, size)
    local = tcp @ pose_matrix([0.0, 0.0, centre, 0.0, 0.0, 0.0])
    return Body(name, "held", 5, geom, local, _place(corners, local))


@dataclass
class Solid:
    name: str
    geometry: Any
    pose: np.ndarray
    kind: str = "mesh"

    def __post_init__(self) -> None:
        self.object = fcl.CollisionObject(self.geometry, fcl.Transform(self.pose[:3, :3], self.pose[:3, 3]))


def scene_solids(obstacles: Iterable[Obstacle]) -> list[Solid]:
    """The scene's obstacles as FCL objects; a plane as a 20 m slab below it."""
    out = []
    for o in obstacles:
        pose = o.pose.detach().cpu().numpy().astype(np.float64)
        if o.kind == "box":
            geom = fcl.Box(*o.size)
        elif o.kind == "sphere":
            geom = fcl.Sphere(o.size[0])
        elif o.kind == "cylinder":
            geom = fcl.Cylinder(o.size[0], o.size[1])
        elif o.kind == "mesh":
            geom = _bvh(o.mesh)
        elif o.kind == "plane":
            geom = fcl.Box(20.0, 20.0, 10.0)
            pose = pose @ pose_matrix([0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
        else:
            raise NotModelled(f"obstacle type {o.kind!r}")
        out.append(Solid(o.name, geom, pose, "box" if o.kind == "plane" else o.kind))
    return out



# ---------------------------------------------------------------- sweeping a path
@dataclass
class PairResult:
    body: str
    kind: str
    obstacle: str
    distance: float           # m, least measured distance where not exempt (<= 0: contact)
    at: int                   # sample index of it
    depth: float              # m, deepest penetration where not exempt (0 if none)
    exempt_depth: float       # m, deepest penetration where exempt (intended contact)
    exempt_min: float         # m, least measured distance where exempt


@dataclass
class Sweep:
    """A path's least exact distances, per body and obstacle."""

    pairs: list[PairResult]
    samples: int
    measured: int

    @staticmethod
    def _badness(p: PairResult) -> float:
        """How much a pair violates its rule (> 0: a collision; else minus its clearance)."""
        over = max(p.depth if p.distance <= 0 else 0.0, p.exempt_depth - CONTACT_DEPTH)
        return over if (p.distance <= 0 or p.exempt_depth > CONTACT_DEPTH) else -p.distance

    @property
    def worst(self) -> PairResult | None:
        return max(self.pairs, key=self._badness, default=None)

    @property
    def clearance(self) -> float:
        """Least non-exempt distance (m); minus the depth where something collides."""
        w = self.worst
        return math.inf if w is None else -self._badness(w)

    @property
    def collides(self) -> bool:
        return any(p.distance <= 0 or p.exempt_depth > CONTACT_DEPTH for p in self.pairs)

    @property
    def exempted(self) -> list[PairResult]:
        """Pairs that touched where their contact was intended."""
        return [p for p in self.pairs if p.exempt_min <= TOUCH]


class Cell:
    """The robot (UR's meshes), its tool and the scene, as FCL objects."""

    def __init__(self, arm: Arm, tool: list[Body], solids: list[Solid]) -> None:
        self.arm = arm
        self.links = arm_bodies(arm.model)
        self.tool = tool
        self.solids = solids
        self._request = fcl.DistanceRequest()
        self._signed = fcl.DistanceRequest(enable_signed_distance=True)
        self._collide = fcl.CollisionRequest(num_max_contacts=64, enable_contact=True)

    def bodies(self, held: Body | None) -> list[Body]:
        return self.links + self.tool + ([held] if held is not None else [])

    def reach(self, bodies: list[Body]) -> np.ndarray:
        """r[j, b]: an upper bound on the distance from joint j's axis of any point of body b, in
        every configuration: the distance from the origin of link frame j (on axis j) through the
        chain's fixed offsets to the body's farthest point. (6, len(bodies)), 0 for j > b's link."""
        hop = [math.hypot(self.arm.a[k], self.arm.d[k + 1]) for k in range(5)]
        out = np.zeros((6, len(bodies)))
        for b, body in enumerate(bodies):
            far = float(np.linalg.norm(body.points, axis=1).max())
            for j in range(body.link + 1):
                out[j, b] = sum(hop[j:body.link]) + far
        return out

    def max_reach(self, held: Body | None) -> np.ndarray:
        return self.reach(self.bodies(held)).max(1)

    def _distance(self, obj: fcl.CollisionObject, solid: Solid, convex: fcl.CollisionObject | None) -> tuple[float, float]:
        """(distance, penetration depth) of a body and an obstacle: depth > 0 only when they meet.
        The depth (a description, not a verdict) is EPA's between ``convex`` (the body's convex
        hull, or the body itself when it is a primitive) and a primitive obstacle, else the deepest
        of FCL's contacts."""
        result = fcl.DistanceResult()
        d = fcl.distance(obj, solid.object, self._request, result)
        if d > 0:
            return float(d), 0.0
        cres = fcl.CollisionResult()
        if not fcl.collide(obj, solid.object, self._collide, cres):
            return 0.0, 0.0     # touching
        if convex is not None and solid.kind != "mesh":
            depth = -fcl.distance(convex, solid.object, self._signed, fcl.DistanceResult())
        else:
            depth = max((c.penetration_depth for c in cres.contacts), default=0.0)
        return 0.0, float(max(depth, 1e-9))

    def touching(self, q: np.ndarray, held: Body) -> set[str]:
        """The obstacles the held object rests on (within ``TOUCH``) or presses into at joints ``q``:
        its support."""
        world = self.arm.frames(np.asarray(q)[None])[0, held.link] @ held.local
        obj = fcl.CollisionObject(held.geometry, fcl.Transform(world[:3, :3], world[:3, 3]))
        return {s.name for s in self.solids if self._distance(obj, s, obj)[0] <= TOUCH}

    def sweep(self, q: np.ndarray, held: Body | None = None, exempt: np.ndarray | None = None,
              support: Iterable[str] = ()) -> Sweep:
        """Measure the joint path ``q`` (n, 6) (straight joint moves between its rows): per body and
        obstacle the least distance, measuring where the body is within ``NEAR`` at most every
        ``STEP`` of its motion (its per-joint reach bound), elsewhere often enough that it cannot
        have come nearer than ``NEAR`` in between. ``exempt`` (n,) marks where the held object may
        touch the obstacles named in ``support`` (intended contact)."""
        support = set(support)
        q = np.asarray(q, dtype=np.float64)
        bodies = self.bodies(held)
        frames = self.arm.frames(q)
        reach = self.reach(bodies)
        steps = np.abs(np.diff(q, axis=0))                            # (n-1, 6)
        bound = np.concatenate([np.zeros((1, len(bodies))), np.cumsum(steps @ reach, axis=0)])   # (n, B)
        exempt = np.zeros(len(q), bool) if exempt is None else exempt
        pairs, measured = [], 0
        for b, body in enumerate(bodies):
            world = frames[:, body.link] @ body.local
            obj = fcl.CollisionObject(body.geometry, fcl.Transform())
            hull = None if body.hull is None else fcl.CollisionObject(body.hull, fcl.Transform())
            convex = hull if hull is not None else (None if isinstance(body.geometry, fcl.BVHModel) else obj)
            cum = bound[:, b]
            for solid in self.solids:
                res = PairResult(body.name, body.kind, solid.name, math.inf, -1, 0.0, 0.0, math.inf)
                i = 0
                while True:
                    placed = fcl.Transform(world[i, :3, :3], world[i, :3, 3])
                    obj.setTransform(placed)
                    if hull is not None:
                        hull.setTransform(placed)
                    d, depth = self._distance(obj, solid, convex)
                    measured += 1
                    free_pass = body.kind == "held" and exempt[i] and solid.name in support
                    if free_pass:
                        res.exempt_min = min(res.exempt_min, d)
                        res.exempt_depth = max(res.exempt_depth, depth)
                    else:
                        if d < res.distance or (d == 0 and depth > res.depth):
                            res.distance, res.at = d, i
                        res.depth = max(res.depth, depth)
                    if i == len(q) - 1:
                        break
                    room = max(STEP, d - NEAR)
                    nxt = int(np.searchsorted(cum, cum[i] + room, side="right")) - 1
                    nxt = min(max(nxt, i + 1), len(q) - 1)
                    i = nxt
                pairs.append(res)
        return Sweep(pairs, len(q), measured)


# ---------------------------------------------------------------- the paths the controller runs
class CannotRun(Exception):
    """The controller would stop this motion (no IK solution, a singularity on a TCP line)."""


def joint_line(q0: np.ndarray, q1: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """``movej``: the straight joint line, sampled so no point moves more than ``STEP``."""
    move = float(np.abs(q1 - q0) @ reach)
    n = max(2, int(math.ceil(move / STEP)) + 1)
    return q0 + np.linspace(0.0, 1.0, n)[:, None] * (q1 - q0)


def _densify(q: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """Joint samples with straight joint moves inserted where one step moves a point more than ``STEP``."""
    out = [q[:1]]
    for a, b in zip(q[:-1], q[1:]):
        n = max(1, int(math.ceil(float(np.abs(b - a) @ reach) / STEP)))
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.concatenate(out)


def tcp_path(arm: Arm, q0: np.ndarray, tcp: np.ndarray, poses: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """The joints along TCP poses ``poses`` (m, 4, 4), IK tracked continuously from ``q0``: at each
    pose the solution (and turn) nearest the previous joints. Raises CannotRun where no solution
    exists or the joints jump (a singularity or a change of IK branch)."""
    inv_tcp = np.linalg.inv(tcp)
    sols = arm.ik(poses @ inv_tcp)
    out = [np.asarray(q0, dtype=np.float64)]
    travel = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    for i in range(1, len(poses)):
        q, _ = arm.nearest(sols[i], out[-1])
        if q is None:
            raise CannotRun(f"no IK solution at {i / (len(poses) - 1):.0%} of the TCP path")
        jump = float(np.abs(q - out[-1]).max())
        if jump > max(0.02, JOINT_JUMP * 1000 * float(travel[i - 1])):
            raise CannotRun(f"the joints jump by {jump:.2f} rad at {i / (len(poses) - 1):.0%} of the TCP path "
                            f"(a singularity or an IK branch change)")
        out.append(q)
    return _densify(np.stack(out), reach)


def _samples(length: float, angle: float) -> int:
    return max(2, int(math.ceil(max(length / 0.001, angle / 0.002))) + 1)


def line_poses(start: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``movel``/``movep`` (r = 0): TCP position along the line, orientation slerped, every 1 mm / 2 mrad."""
    rots = Rotation.from_matrix(np.stack([start[:3, :3], target[:3, :3]]))
    angle = float((rots[0].inv() * rots[1]).magnitude())
    n = _samples(float(np.linalg.norm(target[:3, 3] - start[:3, 3])), angle)
    s = np.linspace(0.0, 1.0, n)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Slerp([0.0, 1.0], rots)(s).as_matrix()
    out[:, :3, 3] = start[:3, 3] + s[:, None] * (target[:3, 3] - start[:3, 3])
    return out


def arc_poses(start: np.ndarray, via: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``movec`` (mode 0): the TCP on the circle through start, via and target positions, the
    orientation interpolated from the start's to the target's (the via's is not used)."""
    p0, p1, p2 = start[:3, 3], via[:3, 3], target[:3, 3]
    u, v = p1 - p0, p2 - p0
    normal = np.cross(u, v)
    nn = float(np.linalg.norm(normal))
    if nn < 1e-9:
        raise CannotRun("movec: start, via and target positions are on one line")
    # circumcentre in the plane of the three points
    centre = p0 + (np.dot(u, u) * np.cross(v, normal) + np.dot(v, v) * np.cross(normal, u)) / (2 * nn * nn)
    radius = float(np.linalg.norm(p0 - centre))
    e1 = (p0 - centre) / radius
    e2 = np.cross(normal / nn, e1)

    def angle_of(p):
        return math.atan2(float(np.dot(p - centre, e2)), float(np.dot(p - centre, e1))) % (2 * math.pi)

    sweep = angle_of(p2)       # the circle's direction e1 -> e2 passes the via point before the target
    if angle_of(p1) > sweep:
        raise CannotRun("movec: the via point is not between start and target")
    rots = Rotation.from_matrix(np.stack([start[:3, :3], target[:3, :3]]))
    n = _samples(radius * sweep, float((rots[0].inv() * rots[1]).magnitude()))
    s = np.linspace(0.0, 1.0, n)
    th = s * sweep
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Slerp([0.0, 1.0], rots)(s).as_matrix()
    out[:, :3, 3] = centre + radius * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)
    return out


# ---------------------------------------------------------------- values and states
class PoseValue(tuple):
    """A URScript pose value (6 floats), told apart from a list of 6 joint values."""


@dataclass(frozen=True)
class Unknown:
    """A value only known at run time (an input, a register, a socket)."""

    reason: str


#: calls whose result is known only at run time
RUNTIME_SOURCES = ("get_standard_digital_in", "get_digital_in", "get_tool_digital_in", "get_configurable_digital_in",
                   "get_standard_analog_in", "get_analog_in", "get_tool_analog_in", "read_input_", "read_output_",
                   "read_port_", "socket_", "get_euromap", "modbus_get", "get_tcp_force", "is_steady",
                   "rpc_", "input_")
#: calls that neither move the robot nor change what this judge models
NO_EFFECT = ("sleep", "sync", "textmsg", "popup", "set_", "write_output_", "socket_open", "socket_close",
             "socket_send", "modbus_", "stopj", "stopl", "zero_ftsensor", "end_force_mode", "rq_", "varmsg")
#: motion statements this judge does not model
NOT_MODELLED_MOTIONS = ("servoj", "servoc", "speedj", "speedl", "force_mode", "freedrive_mode", "teach_mode",
                        "movejt", "direct_torque", "position_deviation_warning", "tool_contact")
MOTION_SLOTS = {"movej": ("q", "a", "v", "t", "r"), "movel": ("pose", "a", "v", "t", "r"),
                "movep": ("pose", "a", "v", "r"), "movec": ("pose_via", "pose_to", "a", "v", "r", "mode")}


@dataclass(frozen=True)
class State:
    """One concrete state of the program at a point: what decides everything that follows."""

    q: tuple[float, ...]
    tcp: tuple[float, ...]
    holding: str | None
    env: tuple                                  # globals, sorted (name, value)
    frame: tuple                                # the current function's locals
    last: tuple | None                          # the motion instance that ended here
    after_grasp: bool                           # a grasp happened since the last motion
    prev: str = field(default="program start", compare=False)    # how this state came about
    tags: tuple[str, ...] = field(default=(), compare=False)

    def with_(self, **kw) -> "State":
        base = dict(q=self.q, tcp=self.tcp, holding=self.holding, env=self.env, frame=self.frame, last=self.last,
                    after_grasp=self.after_grasp, prev=self.prev, tags=self.tags)
        base.update(kw)
        return State(**base)

    def lookup(self, name: str):
        for items in (self.frame, self.env):
            for k, v in items:
                if k == name:
                    return v
        raise KeyError(name)

    def assign(self, name: str, value, scope: str | None, in_function: bool) -> "State":
        local_names = {k for k, _ in self.frame}
        global_names = {k for k, _ in self.env}
        to_local = in_function and (scope == "local" or (scope is None and name in local_names)
                                    or (scope is None and name not in global_names))
        if to_local:
            return self.with_(frame=_set(self.frame, name, value))
        return self.with_(env=_set(self.env, name, value))

    def tagged(self, tag: str, replace: str | None = None) -> "State":
        """The state with ``tag`` added to its path description (replacing an older tag that ends
        with ``replace``: the loop pass it is in); the last four are kept."""
        kept = tuple(t for t in self.tags if replace is None or not t.endswith(replace))
        return self.with_(tags=(kept + (tag,))[-4:])


def _set(items: tuple, name: str, value) -> tuple:
    d = dict(items)
    d[name] = value
    return tuple(sorted(d.items(), key=lambda kv: kv[0]))


def _round(q: Iterable[float]) -> tuple[float, ...]:
    return tuple(round(float(v), 10) + 0.0 for v in q)


@dataclass
class Flow:
    """Where the states of a block go: on, out of a loop (break), out of a function (return)."""

    normal: list[State] = field(default_factory=list)
    broken: list[State] = field(default_factory=list)
    returned: list[tuple[State, Any]] = field(default_factory=list)
    continued: list[State] = field(default_factory=list)

    def returned_states(self) -> list[State]:
        return [s for s, _ in self.returned]


def unique(states: Iterable[State]) -> list[State]:
    seen, out = set(), []
    for s in states:
        if s not in seen:
            seen.add(s)
            out.append(s)
    return out


@dataclass
class Instance:
    """One motion run from one start state."""

    label: str
    line: int
    kind: str
    starts: list[str]
    holding: str | None
    after_grasp: bool
    q: np.ndarray | None = None           # the joint path (start included)
    tcp_travel: np.ndarray | None = None  # m of TCP travel at each sample
    tcp: np.ndarray | None = None
    placing: bool = False                 # a release follows it on its path
    error: str | None = None              # the controller cannot run it
    sweep: Sweep | None = None

    @property
    def exempt_mask(self) -> np.ndarray:
        mask = np.zeros(len(self.q), bool)
        if self.holding is None:
            return mask
        if self.after_grasp:
            mask |= self.tcp_travel <= CONTACT_ZONE
        if self.placing:
            mask |= self.tcp_travel[-1] - self.tcp_travel <= CONTACT_ZONE
        return mask


# ---------------------------------------------------------------- the controller running a program
IO_PARAMS = {"set_standard_digital_out": ("n", "b"), "set_tool_digital_out": ("n", "b"),
             "set_digital_out": ("n", "b"), "set_configurable_digital_out": ("n", "b")}


class _RunTime(Exception):
    """A value the motion needs is only known at run time."""


def _num(v) -> float:
    if isinstance(v, Unknown):
        raise _RunTime(v.reason)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise NotModelled(f"expected a number, got {v!r}")
    return float(v)


class Controller:
    """Runs a parsed program on sets of states (see the module docstring)."""

    def __init__(self, program: ir.Program, arm: Arm, cell: Cell, task_object: str | None,
                 io_map: dict[str, list[dict]]) -> None:
        self.program = program
        self.arm = arm
        self.cell = cell
        self.task_object = task_object
        self.io_map = io_map
        self.labels: dict[int, str] = {}
        counts: dict[str, int] = {}
        for call in program.calls():
            counts[call.name] = counts.get(call.name, 0) + 1
            self.labels[id(call)] = f"{call.name}[{counts[call.name]}]"
        self.functions: dict[str, ir.FuncDef] = {}
        self.threads: dict[str, ir.FuncDef] = {}
        self.instances: dict[tuple, Instance] = {}
        self.unknown: list[str] = []          # paths this judge could not follow, and why
        self.notes: list[str] = []
        self._depth = 0
        self._loop_seen: dict[int, set] = {}

    # -------------------------------------------------------- entry
    def line(self, node: ir.Node) -> int:
        return self.program.source.line_col(node.span.start)[0]

    def run(self, start: State, restart: bool = True) -> None:
        body = self.program.body
        for stmt in body:
            self._register(stmt)
        top = [s for s in body if not isinstance(s, ir.FuncDef)]
        if not any(isinstance(s, (ir.ExprStmt, ir.Assign, ir.If, ir.While)) for s in top):
            mains = [d for d in body if isinstance(d, ir.FuncDef) and d.kind == "def"]
            if len(mains) != 1:
                raise NotModelled("the program is not one def and has no top-level statements")
            top = mains[0].body
            self._depth = 1            # PolyScope's program def: its first-level variables are global
        starts, seen = [start], set()
        for n in range(MAX_PASSES):
            starts = [s for s in unique(starts) if self._start_key(s) not in seen]
            if not starts:
                return
            seen.update(self._start_key(s) for s in starts)
            flow = self.block(top, starts)
            ends = flow.normal + flow.returned_states()
            if not restart:
                return
            # run again from where it ended: the robot and the gripper stay, the variables start over
            starts = [State(s.q, start.tcp, s.holding, (), (), None, False, prev=f"the program's end ({s.prev})",
                            tags=("restart",)) for s in ends]
        self.unknown.append("the program's restarts do not come back to a state seen before")

    @staticmethod
    def _start_key(s: State) -> tuple:
        return (s.q, s.tcp, s.holding, s.env)

    def _register(self, stmt: ir.Node) -> None:
        if isinstance(stmt, ir.FuncDef):
            (self.threads if stmt.kind == "thread" else self.functions)[stmt.name] = stmt
            for inner in stmt.body:
                self._register(inner)

    # -------------------------------------------------------- statements
    def block(self, stmts: list, states: list[State]) -> Flow:
        out = Flow()
        live = unique(states)
        for stmt in stmts:
            if not live:
                break
            f = self.statement(stmt, live)
            out.broken += f.broken
            out.returned += f.returned
            out.continued += f.continued
            live = unique(f.normal)
        out.normal = live
        return out

    def statement(self, stmt, states: list[State]) -> Flow:
        if isinstance(stmt, (ir.Label, ir.FuncDef, ir.HandleOp)):
            return Flow(normal=states)
        if isinstance(stmt, ir.OpaqueStmt):
            raise NotModelled(f"line {self.line(stmt)}: a template line")
        if isinstance(stmt, ir.Assign):
            return Flow(normal=[self.assign(stmt, s) for s in states])
        if isinstance(stmt, ir.ExprStmt):
            return self.expr_statement(stmt, states)
        if isinstance(stmt, ir.If):
            return self.if_(stmt, states)
        if isinstance(stmt, ir.While):
            return self.while_(stmt, states)
        if isinstance(stmt, ir.Keyword):
            if stmt.keyword == "break":
                return Flow(broken=states)
            if stmt.keyword == "continue":
                return Flow(continued=states)
            if stmt.keyword == "halt":
                return Flow()
            return Flow(normal=states)      # pause (resumed by the operator), critical sections
        if isinstance(stmt, ir.Return):
            return Flow(returned=[(s, None if stmt.value is None else self.eval(stmt.value, s)) for s in states])
        raise NotModelled(f"line {self.line(stmt)}: statement {type(stmt).__name__}")

    def assign(self, stmt: ir.Assign, s: State) -> State:
        value = self.eval(stmt.value, s)
        if isinstance(stmt.target, ir.Name):
            return s.assign(stmt.target.id, value, stmt.scope, self._depth > 1)
        if isinstance(stmt.target, ir.Subscript) and isinstance(stmt.target.value, ir.Name):
            name = stmt.target.value.id
            old = s.lookup(name)
            idx = int(_num(self.eval(stmt.target.indices[0], s)))
            items = list(old)
            items[idx] = value
            new = PoseValue(items) if isinstance(old, PoseValue) else tuple(items)
            return s.assign(name, new, stmt.scope, self._depth > 1)
        raise NotModelled(f"line {self.line(stmt)}: assignment to {type(stmt.target).__name__}")

    def if_(self, stmt: ir.If, states: list[State]) -> Flow:
        """Every branch whose condition may hold (an input's value is not known before run time);
        a state for which no branch surely runs also goes past the ``if`` (no ``else``)."""
        out = Flow()
        for s in states:
            surely = False
            for b, branch in enumerate(stmt.branches):
                cond = True if branch.cond is None else self.eval(branch.cond, s)
                known = not isinstance(cond, Unknown)
                if known and not cond:
                    continue
                word = "else" if branch.cond is None else ("if" if b == 0 else "elif")
                tag = f"{word} at line {self.line(branch)}" + ("" if known else " (input)")
                f = self.block(branch.body, [s.tagged(tag)])
                out.normal += f.normal
                out.broken += f.broken
                out.returned += f.returned
                out.continued += f.continued
                if known:
                    surely = True
                    break
            if not surely:
                out.normal.append(s)
        return out

    def while_(self, stmt: ir.While, states: list[State]) -> Flow:
        out = Flow()
        seen: set = set()
        head = unique(states)
        line = self.line(stmt)
        for n in range(1, MAX_PASSES + 1):
            head = [s for s in head if s not in seen]
            if not head:
                return out
            seen.update(head)
            body_in = []
            for s in head:
                cond = self.eval(stmt.cond, s)
                if isinstance(cond, Unknown) or cond:
                    body_in.append(s.tagged(f"pass {n} of the loop at line {line}", replace=f"of the loop at line {line}"))
                if isinstance(cond, Unknown) or not cond:
                    out.normal.append(s)
            f = self.block(stmt.body, body_in)
            out.returned += f.returned
            out.normal += f.broken
            head = unique(f.normal + f.continued)
        self.unknown.append(f"the loop at line {line} does not come back to a state seen before within "
                            f"{MAX_PASSES} passes (an unbounded counter?)")
        return out

    def expr_statement(self, stmt: ir.ExprStmt, states: list[State]) -> Flow:
        expr = stmt.expr
        if isinstance(expr, ir.Run):
            thread = self.threads.get(expr.call.name)
            if thread is not None and any(isinstance(n, ir.Call) and n.name in MOTION_SLOTS
                                          for st in thread.body for n in ir.walk(st)):
                raise NotModelled(f"line {self.line(stmt)}: a thread that moves the robot")
            return Flow(normal=states)
        if not isinstance(expr, ir.Call):
            return Flow(normal=states)     # an expression without a call changes nothing
        name = expr.name
        out = Flow()
        for s in states:
            if name in MOTION_SLOTS:
                end = self.motion(expr, s)
                if end is not None:
                    out.normal.append(end)
            elif name in self.functions and name in self.io_map:
                f = self.call(expr, s)
                out.normal += [self.gripper(expr, t) for t in f]
            elif name in self.functions:
                out.normal += self.call(expr, s)
            elif name in self.io_map:
                out.normal.append(self.gripper(expr, s))
            elif name == "set_tcp":
                out.normal.append(s.with_(tcp=tuple(self.eval(expr.args[0].value, s))))
            elif name.startswith(NOT_MODELLED_MOTIONS):
                raise NotModelled(f"line {self.line(stmt)}: {name}")
            elif name.startswith(NO_EFFECT) or name.startswith(RUNTIME_SOURCES):
                out.normal.append(s)
            else:
                if name not in self.notes:
                    self.notes.append(name)
                out.normal.append(s)      # an unknown call: assumed not to move the robot (noted)
        return out

    # -------------------------------------------------------- calls, gripper
    def _bind(self, call: ir.Call, slots: tuple[str, ...], defaults: dict, s: State) -> dict:
        out = dict(defaults)
        pos = [a for a in call.args if a.keyword is None]
        for slot, a in zip(slots, pos):
            out[slot] = self.eval(a.value, s)
        for a in call.args:
            if a.keyword is not None:
                out[a.keyword] = self.eval(a.value, s)
        return out

    def call(self, call: ir.Call, s: State) -> list[State]:
        fn = self.functions[call.name]
        defaults = {p.name: self.eval(p.default, s) for p in fn.params if p.default is not None}
        args = self._bind(call, tuple(p.name for p in fn.params), defaults, s)
        missing = [p.name for p in fn.params if p.name not in args]
        if missing:
            raise NotModelled(f"line {self.line(call)}: {call.name} called without {', '.join(missing)}")
        frame = tuple(sorted(args.items(), key=lambda kv: kv[0]))
        inner = s.with_(frame=frame).tagged(f"{call.name} called at line {self.line(call)}")
        self._depth += 1
        if self._depth > 30:
            raise NotModelled("recursion")
        try:
            f = self.block(fn.body, [inner])
        finally:
            self._depth -= 1
        return [t.with_(frame=s.frame, tags=s.tags) for t in f.normal + [r for r, _ in f.returned]]

    def call_value(self, call: ir.Call, s: State):
        """A user function used as a value: its return value (the same on every path, else unknown)."""
        fn = self.functions[call.name]
        defaults = {p.name: self.eval(p.default, s) for p in fn.params if p.default is not None}
        args = self._bind(call, tuple(p.name for p in fn.params), defaults, s)
        self._depth += 1
        try:
            f = self.block(fn.body, [s.with_(frame=tuple(sorted(args.items(), key=lambda kv: kv[0])))])
        finally:
            self._depth -= 1
        if any(t.q != s.q for t in f.normal + [r for r, _ in f.returned]):
            raise NotModelled(f"line {self.line(call)}: a function that moves the robot, used as a value")
        values = {v for _, v in f.returned}
        if len(values) != 1:
            return Unknown(f"{call.name} returns different values on different paths")
        return values.pop()

    def gripper(self, call: ir.Call, s: State) -> State:
        params = IO_PARAMS.get(call.name)
        if params is None and call.name in self.functions:
            params = tuple(p.name for p in self.functions[call.name].params)
        args = self._bind(call, params or (), {}, s)
        for case in self.io_map[call.name]:
            when = case.get("when", {})
            if all(k in args and args[k] == v for k, v in when.items()):
                if case["skill"] == "Grasp":
                    return s.with_(holding=self.task_object, after_grasp=True)
                if case["skill"] == "Release":
                    if s.last is not None and s.last in self.instances and s.holding is not None:
                        self.instances[s.last].placing = True
                    return s.with_(holding=None, after_grasp=False)
        return s

    # -------------------------------------------------------- motions
    def motion(self, call: ir.Call, s: State) -> State | None:
        label, line = self.labels[id(call)], self.line(call)
        try:
            args = self._bind(call, MOTION_SLOTS[call.name], {"r": 0.0}, s)
            if _num(args.get("r", 0.0)) > 0:
                raise NotModelled(f"line {line}: {label} blends (r = {args['r']}); blends are not modelled")
            key = (label, s.q, s.tcp, s.holding, s.env, s.frame, s.after_grasp)
            inst = self.instances.get(key)
            if inst is None:
                inst = Instance(label, line, call.name, [], s.holding, s.after_grasp)
                try:
                    self._path(call.name, args, s, inst)
                except CannotRun as exc:
                    inst.error = str(exc)
                self.instances[key] = inst
            how = f"from {s.prev}" + (f" ({', '.join(s.tags)})" if s.tags else "")
            if how not in inst.starts:
                inst.starts.append(how)
        except _RunTime as exc:
            self.unknown.append(f"line {line}: {label}: its target is known only at run time ({exc})")
            return None
        if inst.error is not None:
            return None
        return s.with_(q=_round(inst.q[-1]), last=key, after_grasp=False, prev=f"{label} (line {line})")

    def _path(self, name: str, args: dict, s: State, inst: Instance) -> None:
        q0 = np.asarray(s.q)
        tcp = pose_matrix(s.tcp)
        held = held_body(s.holding, tcp) if s.holding else None
        reach = self.cell.max_reach(held)
        if name == "movej":
            target = args["q"]
            if isinstance(target, Unknown):
                raise _RunTime(target.reason)
            if isinstance(target, PoseValue):
                q1, _ = self.arm.nearest(self.arm.ik(pose_matrix(target) @ np.linalg.inv(tcp))[0], q0)
                if q1 is None:
                    raise CannotRun("the pose has no IK solution within the joint limits")
            else:
                q1 = np.array([_num(v) for v in target])
            q = joint_line(q0, q1, reach)
        else:
            start = self.arm.flange(q0)[0] @ tcp
            if name == "movec":
                poses = arc_poses(start, self._tcp_target(args["pose_via"], tcp), self._tcp_target(args["pose_to"], tcp))
            else:
                poses = line_poses(start, self._tcp_target(args["pose"], tcp))
            q = tcp_path(self.arm, q0, tcp, poses, reach)
        flanges = self.arm.flange(q) @ tcp
        travel = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(flanges[:, :3, 3], axis=0), axis=1))])
        inst.q, inst.tcp_travel, inst.tcp = q, travel, tcp

    def _tcp_target(self, value, tcp: np.ndarray) -> np.ndarray:
        if isinstance(value, Unknown):
            raise _RunTime(value.reason)
        if isinstance(value, PoseValue):
            return pose_matrix(value)
        return self.arm.flange(np.array([_num(v) for v in value]))[0] @ tcp   # joints: the pose they reach

    # -------------------------------------------------------- expressions
    def eval(self, e, s: State):
        if isinstance(e, ir.Number):
            return float(e.value)
        if isinstance(e, (ir.Bool, ir.String)):
            return e.value
        if isinstance(e, ir.NoneLit):
            return None
        if isinstance(e, ir.Name):
            if e.id == "pi":
                return math.pi
            try:
                return s.lookup(e.id)
            except KeyError:
                raise NotModelled(f"line {self.line(e)}: {e.id} is used before it is assigned") from None
        if isinstance(e, ir.Pose):
            items = [self.eval(i, s) for i in e.items]
            if any(isinstance(i, Unknown) for i in items):
                return next(i for i in items if isinstance(i, Unknown))
            return PoseValue(_num(i) for i in items)
        if isinstance(e, ir.ListExpr):
            return tuple(self.eval(i, s) for i in e.items)
        if isinstance(e, ir.UnaryOp):
            v = self.eval(e.operand, s)
            if isinstance(v, Unknown):
                return v
            return (not v) if e.op == "not" else (-_num(v) if e.op == "-" else _num(v))
        if isinstance(e, ir.BinOp):
            return self._binop(e, s)
        if isinstance(e, ir.Subscript):
            v = self.eval(e.value, s)
            if isinstance(v, Unknown):
                return v
            return v[int(_num(self.eval(e.indices[0], s)))]
        if isinstance(e, ir.Call):
            return self._builtin(e, s)
        raise NotModelled(f"line {self.line(e)}: expression {type(e).__name__}")

    def _binop(self, e: ir.BinOp, s: State):
        a, b = self.eval(e.left, s), self.eval(e.right, s)
        if e.op in ("and", "or", "xor"):
            if isinstance(a, Unknown) or isinstance(b, Unknown):
                if e.op == "and" and (a is False or b is False):
                    return False
                if e.op == "or" and (a is True or b is True):
                    return True
                return a if isinstance(a, Unknown) else b
            return {"and": a and b, "or": a or b, "xor": bool(a) != bool(b)}[e.op]
        if isinstance(a, Unknown) or isinstance(b, Unknown):
            return a if isinstance(a, Unknown) else b
        if e.op in ("==", "!="):
            return (a == b) if e.op == "==" else (a != b)
        if isinstance(a, tuple) or isinstance(b, tuple):
            if e.op not in ("+", "-", "*", "/"):
                raise NotModelled(f"line {self.line(e)}: {e.op} on lists")
            aa = a if isinstance(a, tuple) else (a,) * len(b)
            bb = b if isinstance(b, tuple) else (b,) * len(a)
            op = {"+": lambda x, y: x + y, "-": lambda x, y: x - y, "*": lambda x, y: x * y, "/": lambda x, y: x / y}[e.op]
            return tuple(op(_num(x), _num(y)) for x, y in zip(aa, bb))
        x, y = _num(a), _num(b)
        ops = {"+": x + y, "-": x - y, "*": x * y, "<": x < y, ">": x > y, "<=": x <= y, ">=": x >= y}
        if e.op in ops:
            return ops[e.op]
        if e.op == "/":
            return x / y
        if e.op == "%":
            return math.fmod(x, y)
        raise NotModelled(f"line {self.line(e)}: operator {e.op}")

    def _builtin(self, call: ir.Call, s: State):
        name = call.name
        if name in self.functions:
            return self.call_value(call, s)
        if name.startswith(RUNTIME_SOURCES):
            return Unknown(f"{name}() at line {self.line(call)}")
        args = [self.eval(a.value, s) for a in call.args if a.keyword is None]
        kw = {a.keyword: self.eval(a.value, s) for a in call.args if a.keyword is not None}
        if any(isinstance(v, Unknown) for v in list(args) + list(kw.values())):
            return next(v for v in list(args) + list(kw.values()) if isinstance(v, Unknown))
        tcp = pose_matrix(s.tcp)
        if name == "pose_add":
            a, b = pose_matrix(args[0]), pose_matrix(args[1])
            m = np.eye(4)
            m[:3, :3] = a[:3, :3] @ b[:3, :3]
            m[:3, 3] = a[:3, 3] + b[:3, 3]
            return PoseValue(matrix_pose(m))
        if name == "pose_trans":
            return PoseValue(matrix_pose(pose_matrix(args[0]) @ pose_matrix(args[1])))
        if name == "pose_inv":
            return PoseValue(matrix_pose(np.linalg.inv(pose_matrix(args[0]))))
        if name == "pose_sub":
            a, b = pose_matrix(args[0]), pose_matrix(args[1])
            m = np.eye(4)
            m[:3, :3] = a[:3, :3] @ b[:3, :3].T
            m[:3, 3] = a[:3, 3] - b[:3, 3]
            return PoseValue(matrix_pose(m))
        if name == "get_inverse_kin":
            x = args[0]
            qnear = kw.get("qnear", args[1] if len(args) > 1 else s.q)
            use_tcp = pose_matrix(kw["tcp"]) if "tcp" in kw else tcp
            q, _ = self.arm.nearest(self.arm.ik(pose_matrix(x) @ np.linalg.inv(use_tcp))[0],
                                    np.array([_num(v) for v in qnear]))
            if q is None:
                raise NotModelled(f"line {self.line(call)}: get_inverse_kin has no solution (the program stops)")
            return tuple(float(v) for v in q)
        if name == "get_forward_kin":
            q = np.array([_num(v) for v in (args[0] if args else s.q)])
            use_tcp = pose_matrix(kw["tcp"]) if "tcp" in kw else tcp
            return PoseValue(matrix_pose(self.arm.flange(q)[0] @ use_tcp))
        if name in ("get_actual_joint_positions", "get_target_joint_positions"):
            return tuple(s.q)
        if name in ("get_actual_tcp_pose", "get_target_tcp_pose"):
            return PoseValue(matrix_pose(self.arm.flange(np.asarray(s.q))[0] @ tcp))
        maths = {"d2r": math.radians, "r2d": math.degrees, "sqrt": math.sqrt, "sin": math.sin, "cos": math.cos,
                 "tan": math.tan, "asin": math.asin, "acos": math.acos, "atan": math.atan, "floor": math.floor,
                 "ceil": math.ceil, "fabs": math.fabs, "norm": abs}
        if name in maths:
            return float(maths[name](_num(args[0])))
        if name == "atan2":
            return math.atan2(_num(args[0]), _num(args[1]))
        if name == "pow":
            return _num(args[0]) ** _num(args[1])
        raise NotModelled(f"line {self.line(call)}: the value of {name}()")


# ---------------------------------------------------------------- a case: program + config -> verdict
@dataclass
class Verdict:
    """The reference's verdict on a program, over every path the controller can take."""

    verdict: str                    # clear | collides | marginal | cannot_run | unknown
    clearance: float | None         # m: least non-exempt exact distance over every path (< 0: depth inside)
    worst: Instance | None
    motions: list[Instance]
    reasons: list[str]              # why unknown / cannot run
    notes: list[str]                # unknown calls assumed not to move the robot
    seconds: float = 0.0

    def describe_worst(self) -> str:
        """The worst motion, its start and what it does: ``movej[3] (line 49) from movel[2] (line 46)
        (pass 2 of the loop at line 33): wrist_1_link 60.2 mm inside beam``."""
        w = self.worst
        if w is None or w.sweep is None or w.sweep.worst is None:
            return ""
        p = w.sweep.worst
        if p.exempt_depth > CONTACT_DEPTH and p.distance > 0:
            how = f"{p.exempt_depth * 1000:.1f} mm inside (intended contact allows {CONTACT_DEPTH * 1000:.0f} mm)"
        elif p.distance <= 0:
            how = f"{p.depth * 1000:.1f} mm inside"
        else:
            how = f"{p.distance * 1000:.1f} mm from"
        return f"{w.label} (line {w.line}) {w.starts[0]}: {p.body} {how} {p.obstacle}"


@dataclass
class Case:
    """What the controller needs to run a program: the arm, its start, TCP, tool, scene, gripper IO."""

    program: ir.Program
    model: str
    start: tuple[float, ...]
    tcp: tuple[float, ...]
    tool: list[Body]
    solids: list[Solid]
    task_object: str | None
    held_at_start: bool
    io_map: dict[str, list[dict]]


def load_case(program_path: Path, config_path: Path) -> Case:
    """Read a program and its spidp config (docs/parameters.md) the way this judge needs them."""
    # spidp's scene loader imports torch: only a judge that reads a case pays for it
    from spidp.planner.scene import load_scene

    program_path, config_path = Path(program_path), Path(config_path)
    text = program_path.read_bytes().decode("utf-8")
    program = parse(text, str(program_path))
    config = tomllib.loads(config_path.read_text(encoding="utf-8"))
    robot = config.get("robot", {})
    scene_file = config.get("scene", {}).get("file")
    if scene_file is None:
        raise NotModelled("the config names no scene")
    scene = load_scene(config_path.parent / scene_file)
    task = dict(scene.meta.get("task", {}))
    task.update(config.get("task", {}))
    obj = task.get("object", "cup")
    obj = None if obj in ("none", "object") else obj
    held = bool(task.get("held_at_start", obj == "peg" and task.get("object_position") is None))
    io_map = {}
    for name, cases in config.get("skills", {}).get("map", {}).items():
        cases = cases if isinstance(cases, list) else [cases]
        io_map[name] = [c for c in cases if c.get("skill") in ("Grasp", "Release")]
    return Case(program, str(robot.get("model", "ur5")), tuple(robot.get("start", HOME_Q)),
                tuple(robot.get("tcp", [0.0] * 6)), tool_bodies(robot.get("tool"), config_path.parent),
                scene_solids(scene.obstacles), obj, held, {k: v for k, v in io_map.items() if v})


def judge_case(case: Case, restart: bool = True) -> Verdict:
    """Run the program on every path (``Controller``), sweep each motion from each start it has
    (``Cell.sweep``) and sum it up."""
    t0 = time.perf_counter()
    arm = Arm(case.model)
    cell = Cell(arm, case.tool, case.solids)
    ctl = Controller(case.program, arm, cell, case.task_object, case.io_map)
    start = State(_round(case.start), tuple(case.tcp), case.task_object if case.held_at_start else None, (), (),
                  None, False)
    try:
        ctl.run(start, restart=restart)
    except NotModelled as exc:
        return Verdict("unknown", None, None, list(ctl.instances.values()), [str(exc)], ctl.notes,
                       time.perf_counter() - t0)
    motions = list(ctl.instances.values())
    for inst in motions:
        if inst.error is None:
            held = held_body(inst.holding, inst.tcp) if inst.holding else None
            support = set()
            if held is not None and inst.after_grasp:
                support |= cell.touching(inst.q[0], held)      # what it stood on when it was grasped
            if held is not None and inst.placing:
                support |= cell.touching(inst.q[-1], held)     # what it is set down on
            inst.sweep = cell.sweep(inst.q, held, inst.exempt_mask, support)
    swept = [m for m in motions if m.sweep is not None]
    worst = min(swept, key=lambda m: m.sweep.clearance, default=None)
    clearance = None if worst is None else worst.sweep.clearance
    if any(m.sweep.collides for m in swept):
        worst = max((m for m in swept if m.sweep.collides), key=lambda m: max(
            [p.depth for p in m.sweep.pairs] + [p.exempt_depth for p in m.sweep.pairs]))
        verdict = "collides"
    elif any(m.error for m in motions):
        verdict = "cannot_run"
    elif ctl.unknown:
        verdict = "unknown"
    else:
        verdict = "clear" if clearance is None or clearance >= CLEAR else "marginal"
    reasons = list(ctl.unknown) + [f"{m.label} (line {m.line}) {m.starts[0]}: {m.error}" for m in motions if m.error]
    return Verdict(verdict, clearance, worst, motions, reasons, ctl.notes, time.perf_counter() - t0)


def judge(program_path: Path, config_path: Path, restart: bool = True) -> Verdict:
    """The reference's verdict on ``program_path`` with its spidp config ``config_path``."""
    try:
        case = load_case(program_path, config_path)
    except NotModelled as exc:
        return Verdict("unknown", None, None, [], [str(exc)], [])
    return judge_case(case, restart)


def check_meshes(data: Path, model: str, n: int = 20, seed: int = 0) -> dict[str, float]:
    """Compare this judge's link frames and the shipped meshes with UR's description data (``data``:
    config/<model>/*.yaml, meshes/<model>/collision/*.stl, ur_macro.xacro's collision origins):
    the largest difference between the ROS joint chain of default_kinematics.yaml and ``Arm.frames``
    at ``n`` random configurations, and per link the largest distance of a shipped vertex from UR's
    mesh placed at its collision origin (the wrists' offsets along their z axis, which the data does
    not hold, taken as the shipped meshes have them: -(d4 - elbow_offset), -d5, -d6)."""
    def rpy(x, y, z, roll, pitch, yaw) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()
        m[:3, 3] = (x, y, z)
        return m

    kin = yaml.safe_load((data / "config" / model / "default_kinematics.yaml").read_text())["kinematics"]
    phys = yaml.safe_load((data / "config" / model / "physical_parameters.yaml").read_text())["offsets"]
    keys = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
    arm = Arm(model)
    worst = 0.0
    for q in np.random.default_rng(seed).uniform(-math.pi, math.pi, (n, 6)):
        t, mine = np.eye(4), arm.frames(q)[0]
        for j, k in enumerate(keys):
            t = t @ rpy(*(kin[k][f] for f in ("x", "y", "z", "roll", "pitch", "yaw"))) @ _rz(np.array(q[j]))
            worst = max(worst, float(np.abs(t - mine[j]).max()))
    d4, d5, d6 = DH[model][3:]
    half = math.pi / 2
    origins = {"shoulder": rpy(0, 0, 0, 0, 0, math.pi), "upperarm": rpy(0, 0, phys["shoulder_offset"], half, 0, -half),
               "forearm": rpy(0, 0, phys["elbow_offset"], half, 0, -half),
               "wrist1": rpy(0, 0, -(d4 - phys["elbow_offset"]), half, 0, 0), "wrist2": rpy(0, 0, -d5, 0, 0, 0),
               "wrist3": rpy(0, 0, -d6, half, 0, 0)}
    out = {"ros_chain_vs_link_frames_m": worst}
    for link, stem in zip(LINKS, origins):
        ros = trimesh.load(data / "meshes" / model / "collision" / f"{stem}.stl", force="mesh")
        shipped = trimesh.load(MESH_DIR / model / "collision" / f"{link}.stl", force="mesh")
        placed = _place(np.asarray(ros.vertices), origins[stem])
        out[f"{link}_vertex_m"] = float(cKDTree(shipped.vertices).query(placed)[0].max())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Judge one URScript program as the UR controller runs it (FCL, UR's meshes).")
    ap.add_argument("program", type=Path, nargs="?")
    ap.add_argument("config", type=Path, nargs="?", help="the program's spidp config (robot, tool, scene, task, "
                                                         "[skills.map])")
    ap.add_argument("--no-restart", action="store_true", help="do not run the program again from where it ended")
    ap.add_argument("--check-meshes", type=Path, metavar="UR_DESCRIPTION",
                    help="instead: compare the link frames and the shipped meshes with UR's description data")
    ap.add_argument("--model", default="ur5e", help="the arm for --check-meshes")
    args = ap.parse_args(argv)
    if args.check_meshes is not None:
        figures = check_meshes(args.check_meshes, args.model)
        for k, v in figures.items():
            print(f"{k:32s} {v:.3g}")
        print(json.dumps({"bench": "reference_controller", "model": args.model, **figures}))
        return 0
    if args.program is None or args.config is None:
        ap.error("give PROG and CONFIG (or --check-meshes)")
    v = judge(args.program, args.config, restart=not args.no_restart)
    for m in v.motions:
        if m.sweep is None:
            print(f"{m.label:12s} line {m.line:4d}  cannot run: {m.error}")
            continue
        w = m.sweep.worst
        what = "no obstacles" if w is None else f"{m.sweep.clearance * 1000:+8.1f} mm  {w.body} / {w.obstacle}"
        intended = "".join(f"; intended contact: {p.body} on {p.obstacle} ({p.exempt_depth * 1000:.1f} mm deep)"
                           for p in m.sweep.exempted)
        print(f"{m.label:12s} line {m.line:4d}  {what}  {m.starts[0]}"
              + (f" (+{len(m.starts) - 1} more)" if len(m.starts) > 1 else "") + intended)
    print(f"verdict: {v.verdict}" + (f", least {v.clearance * 1000:+.1f} mm" if v.clearance is not None else "")
          + (f": {v.describe_worst()}" if v.worst is not None else "") + "".join(f"\n  {r}" for r in v.reasons))
    print(json.dumps({"bench": "reference_controller", "program": str(args.program), "verdict": v.verdict,
                      "clearance_mm": None if v.clearance is None else round(v.clearance * 1000, 2),
                      "motion_starts": len(v.motions), "seconds": round(v.seconds, 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
