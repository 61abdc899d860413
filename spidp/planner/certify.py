"""Certified collision checking of a joint-space path (conservative advancement).

Sampling a path, however densely, can step over a thin obstacle. Here every straight joint move
between two checked configurations gets a proof instead: no point of the robot, its tool or the
held object moves farther than D = sum_j |dq_j| r_j along it (``motion_bound``), and clearance
is 1-Lipschitz in the motion of the geometry, so a segment whose end clearances c0, c1 satisfy
min(c0, c1, (c0 + c1 - D) / 2) > margin is free throughout. Segments that cannot be proven are
split until they are, or until a checked configuration is within the margin (a contact).
Clearances come from ``checker.Clearance`` (exact obstacles; the tool's exact shapes to
``tool.accuracy`` below; robot and held object as their spheres). See docs/scenes.md.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .checker import Clearance
from .robot import TOOL_LINK
from .scene import Scene

__all__ = ["Certificate", "PathPoint", "certify_path", "motion_bound", "joint_reach"]

_MAX_SPLIT = 16          # pieces a segment is cut into per round, at most
_FIRST_STEP = 0.02       # m of motion bound between the configurations checked first
_FLOOR = 1e-6            # m: a segment whose motion bound is below this is not split further
_BATCH = 512             # configurations per clearance call


# ------------------------------------------------------------------------------ motion bound
_bounds: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def motion_bound(robot, attachment=None) -> Tensor:
    """``joint_reach`` of the robot with this attachment, computed once per (robot, attachment)."""
    per_robot = _bounds.setdefault(robot, {})
    hit = per_robot.get(id(attachment))
    if hit is None or hit[0]() is not attachment:
        hit = ((lambda: None) if attachment is None else weakref.ref(attachment), joint_reach(robot, attachment))
        per_robot[id(attachment)] = hit
    return hit[1].clone()


def joint_reach(robot, attachment=None) -> Tensor:
    """r_j (dof,): no point of the geometry that joint j moves (the robot's spheres beyond it,
    the tool, the held object) is ever farther than r_j from joint j's axis, in any
    configuration. Bounded link by link from the tip: the geometry beyond joint j+1 lies, for
    every configuration, in a cylinder about axis j+1 (joint j+1 turns it about that axis); in
    joint j's frame that cylinder is fixed, and its farthest point from axis j and its extent
    along it are found on its two rims (a convex function's maximum over a convex set lies at
    an extreme point), with |P m| + rho bounding the distance of a rim (centre m, radius rho;
    P projects off axis j)."""
    fused = robot._fused
    pre = fused.pre.detach().cpu().double().numpy()
    axes = fused.axes.detach().cpu().double().numpy()
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    post = fused.post.detach().cpu().double().numpy()
    frame = robot._sphere_frame.cpu().numpy()
    local = robot._sphere_local.detach().cpu().double().numpy()
    radius = robot._sphere_radii.detach().cpu().double().numpy()
    body = getattr(getattr(robot, "tool", None), "exact", None)
    if body is not None:   # the tool is measured by its exact shapes, its covering spheres only filter
        keep = np.array(robot.sphere_link_names) != TOOL_LINK
        frame, local, radius = frame[keep], local[keep], radius[keep]
    dof = robot.dof
    own: list[list[tuple[np.ndarray, np.ndarray]]] = [[(local[frame == k], radius[frame == k])] for k in range(dof)]
    if attachment is not None:     # attachment spheres are in the TCP frame
        to_last = post @ robot.tcp_offset.detach().cpu().double().numpy()
        c = attachment.centers.detach().cpu().double().numpy()
        own[-1].append((c @ to_last[:3, :3].T + to_last[:3, 3], attachment.radii.detach().cpu().double().numpy()))
    if body is not None:           # the tool's samples and cover radii, flange frame -> last joint frame
        own[-1].append((body.tree.points @ post[:3, :3].T + post[:3, 3], body.tree.cover))
    r = np.zeros(dof)
    child: tuple[float, float, float] | None = None     # (rho, lo, hi) of the geometry beyond joint k+1
    for k in range(dof - 1, -1, -1):
        a = axes[k]
        rho, lo, hi = 0.0, math.inf, -math.inf
        for c, rr in own[k]:
            if len(rr):
                along = c @ a
                rho = max(rho, float((np.linalg.norm(c - along[:, None] * a, axis=1) + rr).max()))
                lo, hi = min(lo, float((along - rr).min())), max(hi, float((along + rr).max()))
        if child is not None and child[1] <= child[2]:
            c_rho, c_lo, c_hi = child
            n = pre[k + 1, :3, :3] @ axes[k + 1]
            spread = c_rho * math.sqrt(max(0.0, 1.0 - float(n @ a) ** 2))
            for m in (pre[k + 1, :3, 3] + c_lo * n, pre[k + 1, :3, 3] + c_hi * n):
                rho = max(rho, _rim_reach(m, n, c_rho, a))
                lo, hi = min(lo, float(m @ a) - spread), max(hi, float(m @ a) + spread)
        r[k] = rho
        child = (rho, lo, hi)
    return torch.from_numpy(r)


def _rim_reach(m: np.ndarray, n: np.ndarray, rho: float, a: np.ndarray, samples: int = 4096) -> float:
    """An upper bound of the distance from the axis (origin, direction a) of the circle with
    centre m, unit normal n and radius rho: its maximum over ``samples`` equally spaced points
    plus rho * pi / samples (the distance changes by at most rho per radian along the circle)."""
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    theta = np.arange(samples) * (2.0 * math.pi / samples)
    x = m + rho * (np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * w)
    x -= (x @ a)[:, None] * a
    return float(np.sqrt((x * x).sum(1)).max()) + rho * math.pi / samples


# ------------------------------------------------------------------------------ certificate
@dataclass(frozen=True)
class PathPoint:
    """A checked configuration of the path: where, what, and its clearance."""

    time_fraction: float        # 0 at the first row of q, 1 at the last
    time_s: float | None        # from ``times`` when given
    segment: int                # the move from row i to row i + 1 holding it
    link: str                   # "tool" for the tool's exact geometry, else the sphere's link
    obstacle: str
    distance: float             # clearance there, m (negative: overlapping)
    q: tuple[float, ...]

    @property
    def penetration(self) -> float:
        return max(0.0, -self.distance)


@dataclass(frozen=True)
class Certificate:
    """The verdict on a whole continuous path.

    ``min_clearance`` is a certified lower bound of the clearance over the whole path (every
    configuration between the rows, not just the checked ones), at most ``tolerance`` below
    the least clearance of a checked configuration (``at``). ``contact`` is the first checked
    configuration with clearance <= margin (everything before it is proven clear by more than
    the margin, to within 1 micrometre of motion), None for a free path; ``deepest`` the checked
    configuration where that link is deepest in that obstacle."""

    collision_free: bool
    min_clearance: float
    at: PathPoint | None
    contact: PathPoint | None
    n_checked: int
    margin: float = 0.0
    deepest: PathPoint | None = None

    def describe(self) -> str:
        """One line, e.g. ``tool touches wall (7.0 mm inside) at t=0.84 s``."""
        if self.at is None:
            return "no obstacles"
        if self.contact is None:
            return f"free: clearance >= {1000 * self.min_clearance:.1f} mm ({self.at.link} to {self.at.obstacle}" \
                   f" at {_when(self.at)})"
        c = self.contact
        if c.distance <= 0:
            deepest = self.deepest or c
            depth = f"{1000 * deepest.penetration:.1f} mm inside"
            if deepest.penetration > c.penetration and _when(deepest) != _when(c):
                depth += f" at {_when(deepest)}"
            return f"{c.link} touches {c.obstacle} ({depth}) at {_when(c)}"
        return f"{c.link} comes within {1000 * c.distance:.1f} mm of {c.obstacle} (margin " \
               f"{1000 * self.margin:.1f} mm) at {_when(c)}"


def _when(p: PathPoint) -> str:
    return f"t={p.time_s:.2f} s" if p.time_s is not None else f"{100 * p.time_fraction:.0f} % of the path"


# ------------------------------------------------------------------------------ certification
def certify_path(robot, scene: Scene, q, attachment=None, times=None, margin: float = 0.0,
                 tolerance: float = 0.001, obstacle_poses: dict | None = None,
                 ignore_base: bool = True) -> Certificate:
    """Certify the piecewise joint-linear path through the rows of ``q`` (T, dof).

    Adaptive: starting from configurations about 2 cm of motion bound apart, each segment not
    yet proven is cut into up to 16 pieces per round (as many as its end clearances suggest),
    until every segment is proven clear (> margin) and its bound is within ``tolerance`` of the
    least checked clearance, or lies after the first contact. ``times`` (T,) only label the
    result. A negative ``margin`` (allowed penetration) is not certified: in overlap the
    clearance of the tool's shapes is an estimate, not a bound."""
    if tolerance <= 0:
        raise ValueError("tolerance must be positive")
    q_np = torch.as_tensor(q).detach().cpu().to(torch.float64).numpy()
    if q_np.ndim != 2 or len(q_np) == 0:
        raise ValueError(f"q must be (T, dof) configurations, got shape {tuple(q_np.shape)}")
    t_np = None if times is None else np.asarray(torch.as_tensor(times).detach().cpu(), dtype=np.float64)
    if t_np is not None and t_np.shape != (len(q_np),):
        raise ValueError(f"times must be ({len(q_np)},), got shape {t_np.shape}")
    clearance = Clearance(robot, scene, attachment, obstacle_poses, ignore_base)
    if not scene.obstacles:
        return Certificate(True, math.inf, None, None, 0, margin)
    r = motion_bound(robot, attachment).numpy()
    path = _Path(q_np, r)

    u = path.at_bound(np.linspace(0.0, path.total, max(2, math.ceil(path.total / _FIRST_STEP) + 1)))
    samples = _Samples(clearance, path)
    samples.add(np.concatenate((u, [0.0, len(q_np) - 1.0])))
    seg_a, seg_b = samples.u[:-1], samples.u[1:]          # the open segments
    done_lb, done_a, done_b = [samples.c.copy()], [samples.u], [samples.u]
    while len(seg_a):
        ca, cb = samples.value(seg_a), samples.value(seg_b)
        d = path.bound(seg_b) - path.bound(seg_a)
        lb = np.minimum(np.minimum(ca, cb), 0.5 * (ca + cb - d))
        target = samples.best() - tolerance
        first = samples.first_contact(margin)
        # proven: within the tolerance of the least checked clearance, and clear by more than the
        # margin unless it lies after the first contact; or too short to split further
        done = ((lb >= target) & ((lb > margin) | (seg_a >= first))) | (d <= _FLOOR)
        done_lb.append(lb[done])
        done_a.append(seg_a[done])
        done_b.append(seg_b[done])
        seg_a, seg_b, ca, cb, d = seg_a[~done], seg_b[~done], ca[~done], cb[~done], d[~done]
        if not len(seg_a):
            break
        # pieces short enough that the nearer end's clearance would carry them over the level
        level = np.where(seg_a < first, max(margin, target), target)
        gap = np.maximum(np.minimum(ca, cb) - level, tolerance)
        pieces = np.clip(np.ceil(d / (2.0 * gap)), 2, _MAX_SPLIT).astype(np.int64)
        owner = np.repeat(np.arange(len(seg_a)), pieces - 1)
        frac = np.concatenate([np.arange(1, k) / k for k in pieces])
        bound_a, bound_b = path.bound(seg_a), path.bound(seg_b)
        new = np.clip(path.at_bound(bound_a[owner] + frac * (bound_b - bound_a)[owner]), seg_a[owner], seg_b[owner])
        samples.add(new)
        cuts = np.unique(np.concatenate((seg_a, seg_b, new)))
        mid = 0.5 * (cuts[:-1] + cuts[1:])
        k = np.clip(np.searchsorted(seg_a, mid, side="right") - 1, 0, None)
        inside = (mid > seg_a[k]) & (mid < seg_b[k])
        seg_a, seg_b = cuts[:-1][inside], cuts[1:][inside]
    lbs, ends_a, ends_b = (np.concatenate(x) for x in (done_lb, done_a, done_b))
    worst = int(np.argmin(lbs))
    min_lb = float(lbs[worst])
    at = samples.point(samples.argbest(), t_np)
    first = samples.first_contact(margin)
    contact = deepest = None
    if math.isfinite(first):
        i = samples.index_of(first)
        contact = samples.point(i, t_np)
        links = np.array([clearance.link(int(k)) for k in samples.part])
        same = np.flatnonzero((links == links[i]) & (samples.obstacle == samples.obstacle[i]))
        deepest = samples.point(int(same[np.argmin(samples.c[same])]), t_np)
    elif min_lb <= margin:
        # a segment left at the 1 micrometre floor, not proven clear (a tangency within 1 um of
        # the margin): not free; report its end nearer to the obstacle, with the bound
        i = min((samples.index_of(ends_a[worst]), samples.index_of(ends_b[worst])), key=lambda j: samples.c[j])
        near = samples.point(i, t_np)
        contact = PathPoint(near.time_fraction, near.time_s, near.segment, near.link, near.obstacle, min_lb, near.q)
    return Certificate(contact is None, min_lb, at, contact, samples.n, margin, deepest)


class _Path:
    """The path parameter u in [0, T-1] (row i + fraction along the move to row i + 1) and the
    cumulative motion bound B(u) = sum over the moves so far of sum_j |dq_j| r_j."""

    def __init__(self, q: np.ndarray, r: np.ndarray) -> None:
        self.q = q
        step = np.abs(np.diff(q, axis=0)) @ r if len(q) > 1 else np.zeros(0)
        self.cum = np.concatenate(([0.0], np.cumsum(step)))
        self.total = float(self.cum[-1])

    def config(self, u: np.ndarray) -> np.ndarray:
        i = np.clip(np.floor(u).astype(np.int64), 0, max(len(self.q) - 2, 0))
        s = (u - i)[:, None]
        j = np.minimum(i + 1, len(self.q) - 1)
        return self.q[i] + s * (self.q[j] - self.q[i])

    def bound(self, u: np.ndarray) -> np.ndarray:
        return np.interp(u, np.arange(len(self.cum), dtype=np.float64), self.cum)

    def at_bound(self, b: np.ndarray) -> np.ndarray:
        """Parameters u with B(u) = b (the first such u where the path rests)."""
        if self.total <= 0:
            return np.zeros_like(b)
        i = np.clip(np.searchsorted(self.cum, b, side="right") - 1, 0, len(self.cum) - 2)
        width = self.cum[i + 1] - self.cum[i]
        return i + np.where(width > 0, (b - self.cum[i]) / np.where(width > 0, width, 1.0), 0.0)


class _Samples:
    """Checked configurations by path parameter, with their clearance, part and obstacle."""

    def __init__(self, clearance: Clearance, path: _Path) -> None:
        self.clearance, self.path = clearance, path
        self.u = np.zeros(0)
        self.c = np.zeros(0)
        self.part = np.zeros(0, dtype=np.int64)
        self.obstacle = np.zeros(0, dtype=np.int64)

    @property
    def n(self) -> int:
        return len(self.u)

    def add(self, u: np.ndarray) -> None:
        u = np.setdiff1d(np.unique(u), self.u)
        if not len(u):
            return
        q = self.path.config(u)
        out = [self.clearance(q[s:s + _BATCH]) for s in range(0, len(q), _BATCH)]
        c, part, obstacle = (np.concatenate(x) for x in zip(*out))
        order = np.argsort(np.concatenate((self.u, u)), kind="stable")
        self.u = np.concatenate((self.u, u))[order]
        self.c = np.concatenate((self.c, c))[order]
        self.part = np.concatenate((self.part, part))[order]
        self.obstacle = np.concatenate((self.obstacle, obstacle))[order]

    def value(self, u: np.ndarray) -> np.ndarray:
        return self.c[np.searchsorted(self.u, u)]

    def best(self) -> float:
        return float(self.c.min())

    def argbest(self) -> int:
        return int(np.argmin(self.c))

    def first_contact(self, margin: float) -> float:
        hits = np.flatnonzero(self.c <= margin)
        return float(self.u[hits[0]]) if len(hits) else math.inf

    def index_of(self, u: float) -> int:
        return int(np.searchsorted(self.u, u))

    def point(self, i: int, times: np.ndarray | None) -> PathPoint:
        u = float(self.u[i])
        last = len(self.path.q) - 1
        seg = min(int(math.floor(u)), max(last - 1, 0))
        t = None
        if times is not None:
            t = float(np.interp(u, np.arange(len(times), dtype=np.float64), times))
        return PathPoint(u / last if last else 0.0, t, seg, self.clearance.link(int(self.part[i])),
                         self.clearance.scene.obstacles[int(self.obstacle[i])].name, float(self.c[i]),
                         tuple(float(x) for x in self.path.config(np.array([u]))[0]))
