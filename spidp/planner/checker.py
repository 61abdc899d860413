"""Exact collision checking of configurations and sampled trajectories.

The planner optimises against an interpolated grid and the covering spheres; verdicts use the
exact bodies (``bodies``): the arm as UR's collision meshes, the tool as given, the held object
as its real shape, against the exact obstacles, through python-fcl (closed form against planes).
The covering spheres are the broad phase: a sphere's distance is a lower bound of the distance of
the part it holds, so FCL runs only for (part, obstacle) pairs that could be the minimum.
``Clearance`` measures configurations; ``check_trajectory`` samples a path densely (the certified
check of a continuous path is ``certify.certify_path``). The closed-form distances and the
surface-cover bounds live in ``distance`` (re-exported here).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .bodies import TOOL, TOOL_TIP, ObstacleModel, apart_clearance, overlap_clearance, robot_bodies, split_clearance
from .distance import (MESH_COVER, ExactBody, SampleTree, body_clearance, box_distance,  # noqa: F401 (re-exported)
                       box_distance_xyz, containment, cylinder_distance, cylinder_distance_xyz, local_distance,
                       mesh_box_bound, mesh_cover, mesh_distance, obstacle_distance, primitive_distance_xyz,
                       reference_points, sphere_distance, surface_clearance, to_local, triangle_distance,
                       winding_number)
from .scene import Scene


# ------------------------------------------------------------------------ trajectory check
@dataclass
class Contact:
    """Where a trajectory first comes within the margin of an obstacle."""

    time_fraction: float   # 0 at the first waypoint, 1 at the last
    segment: int           # index of the segment (waypoint i to i+1) holding the sample
    part: int              # index into ``Clearance.parts``
    link: str              # the part's name: an arm link, "tool", or the held object's name
    obstacle: str
    distance: float        # part to obstacle, m (negative: overlapping)
    penetration: float     # max(0, -distance)


@dataclass
class CheckResult:
    min_distance: float             # over all samples, parts and obstacles, m
    collision_free: bool            # min_distance > margin
    first_contact: Contact | None
    per_waypoint: np.ndarray        # (T,) min distance at each waypoint
    per_segment: np.ndarray         # (T-1,) min distance over the dense samples of each segment
    n_samples: int
    ignored_spheres: list[int]      # spheres fixed to the base (no joint moves them): not checked


@dataclass
class Evaluation:
    """``Clearance.evaluate``'s answer per configuration and pair group (n, G)."""

    values: np.ndarray      # least clearance over the group's pairs, m; a lower bound always
    part: np.ndarray        # its part (index into Clearance.parts)
    obstacle: np.ndarray    # its obstacle (index into the scene's obstacles)
    exact: np.ndarray       # True: the exact value (to the bodies' accuracy); False: only known >= tau
    per_part: np.ndarray    # (n, G, parts): each part's least clearance over the group's obstacles (a lower bound)


_BROAD_CHUNK = 32_768    # sphere x obstacle distances per numpy pass of the broad phase: 256 kB arrays (200k
                         # was no faster and its temporaries raised a 300-sample check's peak RSS by 10 MB)


class Clearance:
    """The exact clearance of single configurations: every part of the robot (``parts``: the arm's
    links as UR's collision meshes, or their spheres for an arm without meshes; "tool"; the held
    object by its name; "tool_tip" when asked for apart) against the exact geometry of every
    obstacle. ``check_trajectory``, ``certify.certify_path`` and ``certify.touching`` call it.

    Broad phase: the covering spheres of each part (proven to hold it) give a lower bound of its
    distance to each obstacle (closed form, all obstacles of a kind in one array pass; a mesh
    obstacle's bounding box); FCL runs for a pair only while that bound is below the least exact
    value found at that configuration (and below ``tau``, when given). Where FCL finds a part in
    contact, its depth (the surface-cover bound) is computed afterwards for all such
    configurations at once. Ties go to the first obstacle in scene order, then the first part."""

    def __init__(self, robot, scene: Scene, attachment=None, obstacle_poses: dict | None = None,
                 ignore_base: bool = True) -> None:
        self.robot, self.scene, self.attachment = robot, scene, attachment
        self.poses = {o.name: o.pose_np for o in scene.obstacles}
        for name, pose in (obstacle_poses or {}).items():
            self.poses[scene.obstacle(name).name] = torch.as_tensor(pose).detach().cpu().double().numpy()
        self.bodies = robot_bodies(robot, attachment)
        self.parts: list[str] = list(self.bodies.names)
        self.obstacles = [ObstacleModel(o, self.poses[o.name]) for o in scene.obstacles]
        self.ignored = self.bodies.fixed if ignore_base else np.zeros(0, dtype=np.int64)
        lower = getattr(robot, "lower", None)
        self.device = lower.device if isinstance(lower, torch.Tensor) else None
        self.dtype = lower.dtype if isinstance(lower, torch.Tensor) else torch.float64
        self._columns = []
        for part in self.bodies.parts:
            self._columns.append(np.setdiff1d(part.spheres, self.ignored))
        # the broad phase's layout: each part's sphere columns one after the other, and the
        # obstacles by kind (a mesh as its bounding box: a box at the box's centre)
        self._filled = [p for p, cols in enumerate(self._columns) if len(cols)]
        self._order = np.concatenate([self._columns[p] for p in self._filled]) if self._filled else np.zeros(0, int)
        self._starts = np.cumsum([0] + [len(self._columns[p]) for p in self._filled[:-1]])
        self._kinds = _ObstacleArrays(self.obstacles)
        self._sphere_only = np.array([self.bodies.parts[p].body is None for p in range(len(self.parts))], dtype=bool)
        self._primitive = np.array([om.obstacle.kind != "mesh" for om in self.obstacles], dtype=bool)

    def link(self, part: int) -> str:
        """The name of a part index."""
        return self.parts[part]

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Configurations (n, dof) -> least exact clearance (n,), its part and its obstacle index (n,)."""
        ev = self.evaluate(q)
        return ev.values[:, 0], ev.part[:, 0], ev.obstacle[:, 0]

    def evaluate(self, q: np.ndarray, groups: np.ndarray | None = None, n_groups: int | None = None,
                 tau: np.ndarray | None = None, depths: bool = True) -> Evaluation:
        """Per configuration of q (n, dof) and per pair group (``groups``: (parts, obstacles) ints,
        default all 0), the least clearance over the group's pairs, and each part's. Where ``tau``
        (n, G) is given and the value is not below it, it may be a lower bound only (``exact``
        False). The tool's tip is told apart from the rest of the tool only against obstacles
        where ``groups`` puts them in different groups (elsewhere the whole tool is the part
        "tool"). Without ``depths``, a pair in contact counts 0 (an upper bound of its value, for
        a caller that only asks whether there is a contact) instead of minus its depth."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, getattr(self.robot, "dof", np.shape(q)[-1]))
        n, n_parts, n_obs = len(q), len(self.parts), len(self.obstacles)
        groups = np.zeros((n_parts, n_obs), dtype=np.int64) if groups is None else np.asarray(groups)
        G = int(n_groups if n_groups is not None else (groups.max() + 1 if groups.size else 1))
        tau = np.full((n, G), np.inf) if tau is None else np.broadcast_to(np.asarray(tau, dtype=np.float64), (n, G))
        if n == 0 or n_obs == 0:
            return Evaluation(np.full((n, G), np.inf), np.zeros((n, G), dtype=np.int64), np.zeros((n, G), dtype=np.int64),
                              np.ones((n, G), dtype=bool), np.full((n, G, n_parts), np.inf))
        tool, tip = self.bodies.tool, self.bodies.tip
        split = np.zeros(n_obs, dtype=bool)
        active = np.ones((n_parts, n_obs), dtype=bool)
        if tip >= 0:
            split = groups[tool] != groups[tip]
            active[tip] = split
        centers, radii = self._spheres(q)
        lb, known = self._bounds(centers, radii, active)
        values, _, _ = _least_known(known, groups, G)
        threshold = np.minimum(values, tau)[:, groups]               # (n, parts, obstacles)
        need = np.isnan(known) & (lb < threshold)
        rows = np.flatnonzero(need.any(axis=(1, 2)))
        if len(rows):
            frames = self.bodies.frames(q[rows])
            later = _Later()
            for r, i in enumerate(rows):
                for bound, k, p in sorted((lb[i, p, k], k, p) for p, k in zip(*np.nonzero(need[i]))):
                    g = groups[p, k]
                    if bound >= min(values[i, g], tau[i, g]):
                        continue
                    if np.isnan(known[i, p, k]):
                        self._exact(i, r, p, k, frames, centers, radii, split, known, lb, values[i, g], later)
                    v = known[i, p, k]
                    if v < values[i, g]:      # (NaN: only known to be >= the best so far: not the minimum)
                        values[i, g] = v
            if not depths:
                later.contacts.clear()
            self._resolve(frames, known, later)
        values, part, which = _least_known(known, groups, G)
        # a group's value is exact where no pair still unknown could come below it
        bound = np.where(np.isnan(known), lb, known)                 # every pair's value or lower bound
        exact = np.ones((n, G), dtype=bool)
        unknown_lb = np.where(np.isnan(known), lb, np.inf)
        per_part = np.full((n, G, n_parts), np.inf)
        for g in range(G):
            mine = groups == g
            ps, ks = np.nonzero(mine)
            if not len(ps):
                continue
            per_part[:, g] = np.where(mine[None], bound, np.inf).min(axis=2)
            low = unknown_lb[:, ps, ks]
            arg = np.argmin(low, axis=1)
            low_min = low[np.arange(n), arg]
            bound_only = low_min < values[:, g]
            values[:, g] = np.where(bound_only, low_min, values[:, g])
            part[:, g] = np.where(bound_only, ps[arg], part[:, g])
            which[:, g] = np.where(bound_only, ks[arg], which[:, g])
            exact[:, g] = ~bound_only
        return Evaluation(values, part, which, exact, per_part)

    def _spheres(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            return self.bodies.spheres(torch.as_tensor(q).to(device=self.device, dtype=self.dtype))

    def _bounds(self, centers: np.ndarray, radii: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Broad phase: per configuration, part and obstacle, the least distance of the part's
        covering spheres (a lower bound; a mesh obstacle's bounding box for its spheres), and the
        exact value where it is one (a part that is its spheres, against a primitive); NaN else."""
        n, n_parts, n_obs = len(centers), len(self.parts), len(self.obstacles)
        lb = np.full((n, n_parts, n_obs), np.inf)
        if self._filled:
            c, r = centers[:, self._order], radii[self._order]
            step = max(1, _BROAD_CHUNK // max(1, len(self._order) * n_obs))
            for s in range(0, n, step):
                d = self._kinds.distance(c[s:s + step]) - r[None, :, None]         # (m, spheres, obstacles)
                lb[s:s + step, self._filled] = np.minimum.reduceat(d, self._starts, axis=1)
        lb = np.where(active[None], lb, np.inf)
        exact = self._sphere_only[:, None] & self._primitive[None, :]
        known = np.where(exact[None] | ~active[None], lb, np.nan)
        known[:, [p for p in range(n_parts) if not len(self._columns[p])]] = np.inf   # nothing of it to measure
        return lb, known

    def _exact(self, i: int, r: int, p: int, k: int, frames, centers, radii, split, known, lb, upper: float,
               later: "_Later") -> None:
        """Fill known[i, p, k] with the exact clearance of part p and obstacle k at configuration
        i (row r of ``frames``), or leave it NaN and raise its bound ``lb`` to ``upper`` where only
        ``>= upper`` is known. Where FCL finds them in contact, or the tool's tip is told apart
        (both of the tool's pairs with obstacle k are filled then), the value is left to
        ``_resolve``: until then it holds an upper bound of it (0 in contact, inf for the tip)."""
        part, om = self.bodies.parts[p], self.obstacles[k]
        if part.body is None:       # spheres against a mesh obstacle: point-triangle distances
            cols = self._columns[p]
            known[i, p, k] = float((local_distance(om.obstacle, to_local(om.pose, centers[i, cols])) - radii[cols]).min())
            return
        world = self.bodies.place(part, frames[r:r + 1])[0]
        if part.name in (TOOL, TOOL_TIP) and split[k]:
            whole = apart_clearance(part, world, om)
            tool, tip = self.bodies.tool, self.bodies.tip
            known[i, tip, k] = known[i, tool, k] = math.inf
            later.splits.setdefault(k, []).append((i, r, whole))
            return
        v = apart_clearance(part, world, om, upper)
        if v is None:
            known[i, p, k] = 0.0
            later.contacts.setdefault((p, k), []).append((i, r))
        elif v < math.inf:
            known[i, p, k] = v
        else:
            lb[i, p, k] = max(lb[i, p, k], upper)

    def _resolve(self, frames: np.ndarray, known: np.ndarray, later: "_Later") -> None:
        """The values ``_exact`` left for later, pose batch by pose batch: the depths of the pairs
        in contact, then the tool's tip and the rest of it."""
        for (p, k), where in later.contacts.items():
            i, r = np.array(where).T
            part = self.bodies.parts[p]
            known[i, p, k] = overlap_clearance(part.body, self.bodies.place(part, frames[r]), self.obstacles[k])
        tool, tip = self.bodies.tool, self.bodies.tip
        for k, where in later.splits.items():
            i = np.array([w[0] for w in where])
            r = np.array([w[1] for w in where])
            whole = np.array([math.nan if w[2] is None else w[2] for w in where])
            part = self.bodies.parts[tool]
            worlds = self.bodies.place(part, frames[r])
            touch = np.isnan(whole)
            if touch.any():
                whole[touch] = overlap_clearance(part.body, worlds[touch], self.obstacles[k])
            known[i, tip, k], known[i, tool, k] = split_clearance(self.bodies, worlds, self.obstacles[k], whole)

    def touching(self, q: np.ndarray, gap: float) -> list[tuple[str, str, float]]:
        """Every (part, obstacle, exact clearance) within ``gap`` at one configuration q (dof,),
        nearest first; the tool's tip ("tool_tip") told apart from the rest of it ("tool")."""
        q = np.asarray(q, dtype=np.float64).reshape(1, -1)
        tool, tip = self.bodies.tool, self.bodies.tip
        active = np.ones((len(self.parts), len(self.obstacles)), dtype=bool)
        if tip >= 0:
            active[tip] = False
        centers, radii = self._spheres(q)
        lb, known = self._bounds(centers, radii, active)
        frames = self.bodies.frames(q)
        split = np.full(len(self.obstacles), tip >= 0)
        near = list(zip(*np.nonzero(active & (lb[0] <= gap))))
        later = _Later()
        for p, k in near:
            if np.isnan(known[0, p, k]):
                self._exact(0, 0, p, k, frames, centers, radii, split, known, lb, math.inf, later)
        self._resolve(frames, known, later)
        out = []
        for p, k in near:
            for part in ((tool, tip) if p == tool and tip >= 0 else (p,)):
                if known[0, part, k] <= gap:
                    out.append((self.parts[part], self.obstacles[k].obstacle.name, float(known[0, part, k])))
        return sorted(out, key=lambda t: (t[2], t[0], t[1]))


@dataclass
class _Later:
    """What ``Clearance._exact`` leaves to ``_resolve``: pairs in contact ((part, obstacle) ->
    [(configuration, frame row)]) and the tool's split per obstacle ([(configuration, frame row,
    the whole tool's clearance or None in contact)])."""

    contacts: dict = field(default_factory=dict)
    splits: dict = field(default_factory=dict)


def _least_known(known: np.ndarray, groups: np.ndarray, G: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per configuration and group, the least known value (NaN: not known) over the group's pairs,
    its part and its obstacle; ties to the first obstacle in scene order, then the first part
    (inf, part 0, obstacle 0 where none is known)."""
    n, n_parts, n_obs = known.shape
    flat = np.where(np.isnan(known), np.inf, known).transpose(0, 2, 1).reshape(n, n_obs * n_parts)
    owner = groups.T.reshape(-1)
    values = np.full((n, G), np.inf)
    part = np.zeros((n, G), dtype=np.int64)
    which = np.zeros((n, G), dtype=np.int64)
    for g in range(G):
        cols = np.flatnonzero(owner == g)
        if not len(cols):
            continue
        arg = np.argmin(flat[:, cols], axis=1)
        best = flat[np.arange(n), cols[arg]]
        found = best < np.inf
        values[:, g] = best
        part[:, g] = np.where(found, cols[arg] % n_parts, 0)
        which[:, g] = np.where(found, cols[arg] // n_parts, 0)
    return values, part, which


class _ObstacleArrays:
    """The obstacles of a scene by kind, as arrays, for the broad phase: the signed distance of
    many points to every obstacle in one pass per kind (a mesh: its bounding box in its frame)."""

    def __init__(self, obstacles: list[ObstacleModel]) -> None:
        self.n = len(obstacles)
        self.boxes, self.cylinders, self.spheres, self.planes = [], [], [], []
        for k, om in enumerate(obstacles):
            o, pose = om.obstacle, om.pose
            if o.kind in ("box", "mesh"):
                size, centre = np.asarray(o.size, dtype=np.float64), np.zeros(3)
                if o.kind == "mesh":
                    lo, hi = (np.asarray(b, dtype=np.float64) for b in o.mesh.bounds)
                    size, centre = hi - lo, 0.5 * (lo + hi)
                self.boxes.append((k, pose[:3, :3], pose[:3, 3] + pose[:3, :3] @ centre, size))
            elif o.kind == "cylinder":
                self.cylinders.append((k, pose[:3, :3], pose[:3, 3], np.array(o.size[:2], dtype=np.float64)))
            elif o.kind == "sphere":
                self.spheres.append((k, None, pose[:3, 3], np.array([o.size[0]], dtype=np.float64)))
            else:
                self.planes.append((k, pose[:3, :3], pose[:3, 3], None))
        self.arrays = [self._stack(entries) for entries in (self.boxes, self.cylinders, self.spheres, self.planes)]

    @staticmethod
    def _stack(entries):
        if not entries:
            return None
        idx = np.array([e[0] for e in entries])
        rot = np.stack([np.eye(3) if e[1] is None else e[1] for e in entries])
        trans = np.stack([e[2] for e in entries])
        size = None if entries[0][3] is None else np.stack([e[3] for e in entries])
        return idx, rot, trans, size

    def distance(self, p: np.ndarray) -> np.ndarray:
        """Signed distances (..., n_obstacles) of points (..., 3)."""
        out = np.empty(p.shape[:-1] + (self.n,))
        boxes, cylinders, spheres, planes = self.arrays
        if boxes is not None:
            idx, rot, trans, size = boxes
            x, y, z = _local_xyz(p, rot, trans)
            out[..., idx] = box_distance_xyz(x, y, z, size.T)
        if cylinders is not None:
            idx, rot, trans, size = cylinders
            x, y, z = _local_xyz(p, rot, trans)
            out[..., idx] = cylinder_distance_xyz(x, y, z, size[:, 0], size[:, 1])
        if spheres is not None:
            idx, _, trans, size = spheres
            d = p[..., None, :] - trans
            out[..., idx] = np.sqrt((d * d).sum(-1)) - size[:, 0]
        if planes is not None:
            idx, rot, trans, _ = planes
            out[..., idx] = p @ rot[:, :, 2].T - (trans * rot[:, :, 2]).sum(-1)
        return out


def _local_xyz(p: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coordinates (..., K) of points (..., 3) in K frames (rotations (K, 3, 3), origins (K, 3)):
    R_k^T (p - t_k), component by component."""
    shift = np.einsum("kj,kji->ki", trans, rot)                      # R_k^T t_k
    return tuple(p @ rot[:, :, c].T - shift[:, c] for c in range(3))


def densify(q: np.ndarray, max_joint_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear joint-space samples with no joint moving more than ``max_joint_step`` between two;
    returns the samples (N, dof) and their continuous waypoint index (N,) (i + s on segment i)."""
    samples, where = [q[:1]], [np.zeros(1)]
    for i in range(len(q) - 1):
        k = max(1, math.ceil(float(np.abs(q[i + 1] - q[i]).max()) / max_joint_step - 1e-9))
        s = np.arange(1, k + 1) / k
        samples.append(q[i] + s[:, None] * (q[i + 1] - q[i]))
        where.append(i + s)
    return np.concatenate(samples), np.concatenate(where)


def fixed_spheres(robot, attachment=None) -> np.ndarray:
    """Indices of spheres that no joint moves (the base link): they touch the surface the robot
    stands on in every plan, and no plan can change that, so checking them only adds noise."""
    lower, upper = getattr(robot, "lower", None), getattr(robot, "upper", None)
    if not isinstance(lower, torch.Tensor) or not isinstance(upper, torch.Tensor):
        return np.zeros(0, dtype=np.int64)
    lo, hi = torch.clamp(lower, min=-math.pi), torch.clamp(upper, max=math.pi)
    q = torch.stack([0.25 * lo + 0.75 * hi, 0.75 * lo + 0.25 * hi])
    with torch.no_grad():
        centers, _ = robot.spheres(q, attachment)
    moved = (centers[0] - centers[1]).norm(dim=-1).cpu().numpy()
    return np.flatnonzero(moved < 1e-9)


def check_trajectory(robot, scene: Scene, q, attachment=None, max_joint_step: float = 0.01,
                     margin: float = 0.0, obstacle_poses: dict | None = None,
                     ignore_base: bool = True, batch: int = 512) -> CheckResult:
    """Check waypoints ``q`` (T, dof) against the exact scene geometry.

    Every sample is measured by ``Clearance`` (exact bodies). ``robot`` needs ``spheres(q,
    attachment) -> (centers (N, S, 3), radii (S,))``, ``sphere_link_names``, ``fk`` and
    ``lower``/``upper``. ``obstacle_poses`` overrides the pose of movable obstacles by name. With
    ``ignore_base``, spheres that no joint moves are skipped.
    """
    if max_joint_step <= 0:
        raise ValueError("max_joint_step must be positive")
    q_np = torch.as_tensor(q).detach().cpu().to(torch.float64).numpy()
    if q_np.ndim != 2 or len(q_np) == 0:
        raise ValueError(f"q must be (T, dof) waypoints, got shape {tuple(q_np.shape)}")
    dense, where = densify(q_np, max_joint_step)
    clearance = Clearance(robot, scene, attachment, obstacle_poses, ignore_base)
    best = np.full(len(dense), np.inf)
    best_part = np.zeros(len(dense), dtype=np.int64)
    best_obstacle = np.zeros(len(dense), dtype=np.int64)
    for s in range(0, len(dense), batch):
        best[s:s + batch], best_part[s:s + batch], best_obstacle[s:s + batch] = clearance(dense[s:s + batch])

    T = len(q_np)
    at_waypoint = np.isclose(where, np.round(where))
    per_waypoint = np.full(T, np.inf)
    np.minimum.at(per_waypoint, np.round(where[at_waypoint]).astype(int), best[at_waypoint])
    segment = np.minimum(np.ceil(where - 1e-9).astype(int) - 1, T - 2).clip(0)
    per_segment = np.full(max(T - 1, 0), np.inf)
    if T > 1:
        np.minimum.at(per_segment, segment[1:], best[1:])
        np.minimum.at(per_segment, np.arange(T - 1), per_waypoint[:-1])
    min_distance = float(best.min()) if scene.obstacles else math.inf
    contact = None
    hits = np.flatnonzero(best <= margin)
    if len(hits):
        i = int(hits[0])
        contact = Contact(time_fraction=float(where[i] / max(T - 1, 1)), segment=int(segment[i]),
                          part=int(best_part[i]), link=clearance.link(int(best_part[i])),
                          obstacle=scene.obstacles[best_obstacle[i]].name,
                          distance=float(best[i]), penetration=float(max(0.0, -best[i])))
    return CheckResult(min_distance, min_distance > margin, contact, per_waypoint, per_segment,
                       len(dense), clearance.ignored.tolist())
