"""Certified collision checking of a joint-space path (conservative advancement) on the exact bodies.

Sampling a path, however densely, can step over a thin obstacle. Here every straight joint move
between two checked configurations gets a proof instead: no point of the robot, its tool or the
held object moves farther than D = sum_j |dq_j| r_j along it (``motion_bound``), and clearance
is 1-Lipschitz in the motion of the geometry, so a segment whose end clearances c0, c1 satisfy
min(c0, c1, (c0 + c1 - D) / 2) > margin is free throughout. Segments that cannot be proven are
split until they are, or until a checked configuration is within the margin (a contact).
Clearances come from ``checker.Clearance``: the arm as UR's collision meshes, the tool as given,
the held object as its real shape, exact to FCL's precision while apart. Where a configuration's
covering spheres already prove what a segment needs, its exact value is not computed.

Intended contact (``Allowance``): over a stretch of the path, named parts (the held object, the
tool's tip) may go up to a depth into a named obstacle; the arm and the rest of the tool are
checked everywhere. ``touching`` lists what touches what at one configuration. See docs/scenes.md.
"""
from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .bodies import TOOL, TOOL_TIP, TOOL_TIP_DISTANCE, robot_bodies
from .checker import Clearance
from .robot import TOOL_LINK
from .scene import Scene

__all__ = ["Allowance", "Certificate", "Exemption", "PathPoint", "TOOL_TIP_DISTANCE", "certify_path", "proves_clear",
           "touching", "motion_bound", "part_bound", "joint_reach", "part_reach"]

_MAX_SPLIT = 16          # pieces a segment is cut into per round, at most
_FIRST_STEP = 0.02       # m of motion bound between the configurations checked first
_FLOOR = 1e-6            # m: a segment whose motion bound is below this is not split further
_BATCH = 512             # configurations per clearance call
#: m: a checked configuration's clearance is exact (FCL) where it comes within this of the level
#: its pairs must clear; above it, the covering spheres' lower bound may stand for it
_EXACT_WITHIN = 0.02


# ------------------------------------------------------------------------------ motion bound
_bounds: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def motion_bound(robot, attachment=None) -> Tensor:
    """``joint_reach`` of the robot with this attachment, computed once per (robot, attachment)."""
    return _cached(robot, attachment)[0].clone()


def part_bound(robot, attachment=None) -> np.ndarray:
    """``part_reach`` of the robot with this attachment, computed once per (robot, attachment)."""
    return _cached(robot, attachment)[1].copy()


def _cached(robot, attachment) -> tuple[Tensor, np.ndarray]:
    per_robot = _bounds.setdefault(robot, {})
    hit = per_robot.get(id(attachment))
    if hit is None or hit[0]() is not attachment:
        geometry = _geometry(robot, attachment)
        r = _reach(robot, geometry + [[g for part in geometry for g in part]])   # the parts and all of them
        hit = ((lambda: None) if attachment is None else weakref.ref(attachment), (torch.from_numpy(r[-1]), r[:-1]))
        per_robot[id(attachment)] = hit
    return hit[1]


def joint_reach(robot, attachment=None) -> Tensor:
    """r_j (dof,): no point of the geometry that joint j moves (the robot's spheres beyond it,
    which hold its link meshes; the tool's surface cover; the covering spheres of the held
    object's body) is ever farther than r_j from joint j's axis, in any
    configuration. Bounded link by link from the tip: the geometry beyond joint j+1 lies, for
    every configuration, in a cylinder about axis j+1 (joint j+1 turns it about that axis); in
    joint j's frame that cylinder is fixed, and its farthest point from axis j and its extent
    along it are found on its two rims (a convex function's maximum over a convex set lies at
    an extreme point), with |P m| + rho bounding the distance of a rim (centre m, radius rho;
    P projects off axis j)."""
    geometry = _geometry(robot, attachment)
    return torch.from_numpy(_reach(robot, [[g for part in geometry for g in part]])[0])


def part_reach(robot, attachment=None) -> np.ndarray:
    """r (parts, dof), per part of ``bodies.robot_bodies`` (``Clearance.parts``): ``joint_reach``
    of that part's geometry alone (0 for the joints beyond it, which do not move it). Along a
    joint move dq no point of part p travels farther than sum_j |dq_j| r[p, j]: a link near the
    base that turns about joint 1's axis moves far less than the tool does."""
    return _reach(robot, _geometry(robot, attachment))


def _geometry(robot, attachment) -> list[list[tuple[int, np.ndarray, np.ndarray]]]:
    """Per part of ``robot_bodies``: (joint frame, points in it (k, 3), radii (k,)) that hold it."""
    fused = robot._fused
    post = fused.post.detach().cpu().double().numpy()
    frame = robot._sphere_frame.cpu().numpy()
    local = robot._sphere_local.detach().cpu().double().numpy()
    radius = robot._sphere_radii.detach().cpu().double().numpy()
    bodies = robot_bodies(robot, attachment)
    last = robot.dof - 1
    n_robot = len(frame)
    out, tool = [], None
    for part in bodies.parts:
        if part.name in (TOOL, TOOL_TIP) and bodies.tool_body is not None:
            # the tool is measured by its exact shapes, its covering spheres only filter: its
            # samples and cover radii, flange frame -> last joint frame (one array for both parts)
            if tool is None:
                points, cover, _ = bodies.tool_body.surface_cover
                tool = (last, points @ post[:3, :3].T + post[:3, 3], cover)
            out.append([tool])
        elif attachment is not None and part.name == attachment.name and part.frame == robot.dof:
            # the held object's covering spheres (they hold its body), TCP frame -> last joint frame
            to_last = post @ robot.tcp_offset.detach().cpu().double().numpy()
            c = bodies.broad.centers.detach().cpu().double().numpy()
            out.append([(last, c @ to_last[:3, :3].T + to_last[:3, 3], bodies.broad.radii.detach().cpu().double().numpy())])
        else:
            cols = part.spheres[part.spheres < n_robot]
            out.append([(int(k), local[cols][frame[cols] == k], radius[cols][frame[cols] == k])
                        for k in np.unique(frame[cols])])
    return out


def _reach(robot, geometries: list[list[tuple[int, np.ndarray, np.ndarray]]]) -> np.ndarray:
    """``joint_reach`` (parts, dof) of each given geometry ((joint frame, points, radii) each),
    all of them level by level at once (the rims of one level share their axis and normal)."""
    fused = robot._fused
    pre = fused.pre.detach().cpu().double().numpy()
    axes = fused.axes.detach().cpu().double().numpy()
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    dof, n_parts = robot.dof, len(geometries)
    # per joint frame, each distinct (points, radii) array once, with the geometries it is part of
    own: list[dict[int, tuple[list[int], np.ndarray, np.ndarray]]] = [{} for _ in range(dof)]
    for p, geometry in enumerate(geometries):
        for k, c, rr in geometry:
            if len(rr):
                own[k].setdefault(id(c), ([], c, rr))[0].append(p)
    r = np.zeros((n_parts, dof))
    child = None     # (rho, lo, hi) per part of the geometry beyond joint k+1
    for k in range(dof - 1, -1, -1):
        a = axes[k]
        rho, lo, hi = np.zeros(n_parts), np.full(n_parts, math.inf), np.full(n_parts, -math.inf)
        for owners, c, rr in own[k].values():
            along = c @ a
            off = c - along[:, None] * a
            ps = np.array(owners)
            rho[ps] = np.maximum(rho[ps], float((np.sqrt((off * off).sum(1)) + rr).max()))
            lo[ps] = np.minimum(lo[ps], float((along - rr).min()))
            hi[ps] = np.maximum(hi[ps], float((along + rr).max()))
        if child is not None:
            c_rho, c_lo, c_hi = child
            has = np.flatnonzero(c_lo <= c_hi)
            if len(has):
                n = pre[k + 1, :3, :3] @ axes[k + 1]
                spread = c_rho[has] * math.sqrt(max(0.0, 1.0 - float(n @ a) ** 2))
                for ends in (c_lo[has], c_hi[has]):
                    m = pre[k + 1, :3, 3] + ends[:, None] * n
                    rho[has] = np.maximum(rho[has], _rim_reach(m, n, c_rho[has], a))
                    lo[has], hi[has] = np.minimum(lo[has], m @ a - spread), np.maximum(hi[has], m @ a + spread)
        r[:, k] = rho
        child = (rho, lo, hi)
    return r


def _rim_reach(m: np.ndarray, n: np.ndarray, rho: np.ndarray, a: np.ndarray, samples: int = 4096) -> np.ndarray:
    """Upper bounds of the distances from the axis (origin, direction a) of the circles with
    centres m (k, 3), unit normal n and radii rho (k,): each one's maximum over ``samples``
    equally spaced points plus rho * pi / samples (the distance changes by at most rho per
    radian along the circle)."""
    u = _cross(n, np.array([1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0]))
    u /= math.sqrt(float(u @ u))
    w = _cross(n, u)
    cos, sin = _circle(samples)
    # x = m + rho (cos u + sin w): |x|^2 - (x . a)^2, expanded (u, w orthonormal)
    rho_ = rho[:, None]
    square = (m * m).sum(1)[:, None] + rho_ * rho_ + 2.0 * rho_ * (cos * (m @ u)[:, None] + sin * (m @ w)[:, None])
    along = (m @ a)[:, None] + rho_ * (cos * float(u @ a) + sin * float(w @ a))
    return np.sqrt(np.maximum(square - along * along, 0.0)).max(axis=1) + rho * math.pi / samples


@functools.lru_cache(maxsize=4)
def _circle(samples: int) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin (1, samples) of ``samples`` equally spaced angles."""
    theta = np.arange(samples) * (2.0 * math.pi / samples)
    return np.cos(theta)[None], np.sin(theta)[None]


def _cross(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The cross product of two 3-vectors (np.cross's cost is its generality)."""
    return np.array([x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0]])


# ------------------------------------------------------------------------------ intended contact
@dataclass(frozen=True)
class Allowance:
    """Intended contact over a stretch of a path: ``parts`` (the held object's name and/or
    ``"tool_tip"``, the tool within ``TOOL_TIP_DISTANCE`` of the TCP point) may go up to ``depth``
    m into ``obstacle`` while the path parameter is in [``u_from``, ``u_to``] (fractions: 0 = the
    first row of q, 1 = the last). There those pairs are checked against ``-depth`` instead of
    the margin; everywhere else, and for every other part (the arm's links, the rest of the tool)
    everywhere, as usual."""

    obstacle: str
    parts: tuple[str, ...]
    u_from: float
    u_to: float
    depth: float

    def __post_init__(self) -> None:
        if isinstance(self.parts, str) or not self.parts or not all(isinstance(p, str) and p for p in self.parts):
            raise ValueError(f"allowance parts must be a tuple of part names, got {self.parts!r}")
        if TOOL in self.parts or TOOL_LINK in self.parts:
            raise ValueError(f"the tool's body is always checked: an allowance names {TOOL_TIP!r} (its part within "
                             f"{TOOL_TIP_DISTANCE} m of the TCP) or the held object")
        if not (0.0 <= self.u_from <= self.u_to <= 1.0):
            raise ValueError(f"allowance stretch must satisfy 0 <= u_from <= u_to <= 1, got [{self.u_from}, {self.u_to}]")
        if not (math.isfinite(self.depth) and self.depth >= 0.0):
            raise ValueError(f"allowance depth must be a finite number >= 0, got {self.depth}")


# ------------------------------------------------------------------------------ certificate
@dataclass(frozen=True)
class PathPoint:
    """A checked configuration of the path: where, what, and its clearance."""

    time_fraction: float        # 0 at the first row of q, 1 at the last
    time_s: float | None        # from ``times`` when given
    segment: int                # the move from row i to row i + 1 holding it
    link: str                   # the part: an arm link, "tool", "tool_tip" or the held object's name
    obstacle: str
    distance: float             # clearance there, m (negative: overlapping)
    q: tuple[float, ...]
    allowed: float | None = None    # m of penetration an allowance permits this pair here (None: none)

    @property
    def penetration(self) -> float:
        return max(0.0, -self.distance)


@dataclass(frozen=True)
class Exemption:
    """What one allowance exempted in a certification."""

    allowance: Allowance
    parts: tuple[str, ...]      # of its parts, those the checked robot has
    needed: bool                # they came within the margin of its obstacle in its stretch
    deepest: float              # m: certified bound of their deepest penetration there (0: none)
    at: PathPoint | None        # the checked configuration of their least clearance in the stretch

    def describe(self) -> str:
        a = self.allowance
        head = f"{' and '.join(a.parts)} vs {a.obstacle} from {100 * a.u_from:.0f} to {100 * a.u_to:.0f} % of the path"
        if not self.parts:
            return f"{head}: not needed (not held)"
        if not self.needed:
            return f"{head}: not needed"
        touch = f"{1000 * self.deepest:.1f} mm inside" if self.deepest > 0 else "touching"
        return f"{head}: {self.at.link if self.at else a.parts[0]} {touch} ({1000 * a.depth:.1f} mm allowed)"


@dataclass(frozen=True)
class Certificate:
    """The verdict on a whole continuous path.

    ``min_clearance`` is a certified lower bound of the clearance over the whole path (every
    configuration between the rows, not just the checked ones) of every pair not exempted there
    by an allowance, at most ``tolerance`` below the least checked clearance (``at``) when no
    allowance applies. ``contact`` is the first checked configuration within the margin (of
    ``-depth``, for an exempted pair: then ``contact.allowed`` says so): everything before it is
    proven clear, to within 1 micrometre of motion; None for a free path. ``deepest`` is the
    checked configuration where that part is deepest in that obstacle; ``exemptions`` what each
    allowance exempted."""

    collision_free: bool
    min_clearance: float
    at: PathPoint | None
    contact: PathPoint | None
    n_checked: int
    margin: float = 0.0
    deepest: PathPoint | None = None
    exemptions: tuple[Exemption, ...] = ()

    def describe(self) -> str:
        """One line, e.g. ``tool touches wall (7.0 mm inside) at t=0.84 s``."""
        if self.at is None and self.contact is None:
            return "no obstacles"
        if self.contact is None:
            return f"free: clearance >= {1000 * self.min_clearance:.1f} mm ({self.at.link} to {self.at.obstacle}" \
                   f" at {_when(self.at)})"
        c = self.contact
        if c.allowed is not None:
            deepest = self.deepest or c
            return f"{c.link} goes {1000 * deepest.penetration:.1f} mm into {c.obstacle} at {_when(deepest)} " \
                   f"({1000 * c.allowed:.1f} mm allowed there)"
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
def touching(robot, scene: Scene, q, attachment=None, gap: float = 0.0,
             obstacle_poses: dict | None = None) -> list[tuple[str, str, float]]:
    """(part, obstacle, exact clearance) for every pair within ``gap`` m at one configuration q
    (dof,), nearest first, on the exact bodies: part names as in certificates (arm links,
    ``"tool"`` for the rest of the tool, ``"tool_tip"``, the held object's name)."""
    q_np = np.asarray(torch.as_tensor(q).detach().cpu(), dtype=np.float64).reshape(-1)
    return Clearance(robot, scene, attachment, obstacle_poses).touching(q_np, gap)


def certify_path(robot, scene: Scene, q, attachment=None, times=None, margin: float = 0.0,
                 tolerance: float = 0.001, obstacle_poses: dict | None = None,
                 ignore_base: bool = True, allowances=()) -> Certificate:
    """Certify the piecewise joint-linear path through the rows of ``q`` (T, dof).

    Adaptive: starting from configurations about 2 cm of motion bound apart, each segment not
    yet proven is cut into up to 16 pieces per round (as many as its end clearances suggest),
    until every segment is proven clear (> margin) and its bound is within ``tolerance`` of the
    least checked clearance, or lies after the first contact. ``times`` (T,) only label the
    result. ``allowances`` (``Allowance``) exempt named parts from the margin against named
    obstacles over stretches of the path, down to their depth. A negative ``margin`` (allowed
    penetration everywhere) is not certified: give allowances instead."""
    if tolerance <= 0:
        raise ValueError("tolerance must be positive")
    setup = _setup(robot, scene, q, attachment, times, margin, obstacle_poses, ignore_base, allowances)
    if isinstance(setup, Certificate):
        return setup
    samples, levels, keys, t_np = setup
    ends_a, ends_b, raw, exempt = _prove(samples, levels, tolerance)
    return _certificate(samples, levels, tuple(allowances), keys, ends_a, ends_b, raw, exempt, t_np)


def proves_clear(robot, scene: Scene, q, attachment=None, margin: float = 0.0, obstacle_poses: dict | None = None,
                 ignore_base: bool = True) -> bool:
    """Whether the path through the rows of ``q`` is proven clear (> margin) between every two
    checked configurations, as ``certify_path`` proves it, but without bounding its clearance to
    a tolerance, and stopping at the first checked configuration within the margin: the cheap
    question "is this alternative clear?", where ``certify_path`` would go on to measure how deep
    and how long a colliding path collides."""
    setup = _setup(robot, scene, q, attachment, None, margin, obstacle_poses, ignore_base, ())
    if isinstance(setup, Certificate):
        return setup.collision_free
    samples, levels, _, _ = setup
    samples.depths = False         # a contact ends it: its depth is not needed
    proven = _prove(samples, levels, None)
    return proven is not None and bool((proven[2] - levels.at(0.5 * (proven[0] + proven[1]))).min() > 0)


def _setup(robot, scene: Scene, q, attachment, times, margin: float, obstacle_poses, ignore_base: bool,
           allowances) -> "Certificate | tuple[_Samples, _Levels, list, np.ndarray | None]":
    """The checked configurations' bookkeeping of a path, or the certificate of a scene with no obstacles."""
    q_np = torch.as_tensor(q).detach().cpu().to(torch.float64).numpy()
    if q_np.ndim != 2 or len(q_np) == 0:
        raise ValueError(f"q must be (T, dof) configurations, got shape {tuple(q_np.shape)}")
    t_np = None if times is None else np.asarray(torch.as_tensor(times).detach().cpu(), dtype=np.float64)
    if t_np is not None and t_np.shape != (len(q_np),):
        raise ValueError(f"times must be ({len(q_np)},), got shape {t_np.shape}")
    allowances = tuple(allowances)
    clearance = Clearance(robot, scene, attachment, obstacle_poses, ignore_base)
    groups, keys = _groups(clearance, allowances)
    if not scene.obstacles:
        return Certificate(True, math.inf, None, None, 0, margin,
                           exemptions=tuple(Exemption(a, (), False, 0.0, None) for a in allowances))
    levels = _Levels(keys, allowances, margin, len(q_np) - 1)
    path = _Path(q_np, motion_bound(robot, attachment).numpy(), part_bound(robot, attachment))
    return _Samples(clearance, path, groups, len(keys), levels), levels, keys, t_np


def _prove(samples: "_Samples", levels: "_Levels", tolerance: float | None):
    """Check configurations until every segment between two is proven: clear and (with a
    ``tolerance``) within it of the least checked clearance, or after the first contact.
    Returns the proven pieces (their ends, lower bounds per group and exemptions), the checked
    configurations among them as zero-length pieces; without a tolerance, None at the first
    contact."""
    path = samples.path
    last = len(path.q) - 1
    u = path.at_bound(np.linspace(0.0, path.total, max(2, math.ceil(path.total / _FIRST_STEP) + 1)))
    samples.add(np.concatenate((u, [0.0, float(last)], levels.boundaries)))
    seg_a, seg_b = samples.u[:-1], samples.u[1:]          # the open segments
    done_a, done_b, done_raw, done_exempt = [], [], [], []
    while len(seg_a):
        while True:
            first = samples.first_contact()
            if tolerance is None and math.isfinite(first):
                return None
            target = float(samples.slack().min()) - tolerance if tolerance is not None else 0.0
            lv = levels.at(0.5 * (seg_a + seg_b))
            ia, ib = samples.index_of(seg_a), samples.index_of(seg_b)
            # per part: no point of part p moves farther than its own motion bound along a segment
            ca, cb = samples.vp[ia] - lv[:, :, None], samples.vp[ib] - lv[:, :, None]      # (segments, G, parts)
            d = path.bound(seg_b) - path.bound(seg_a)
            dp = (path.part_bound(seg_b) - path.part_bound(seg_a))[:, None, :]
            lbg = np.minimum(np.minimum(ca, cb), 0.5 * (ca + cb - dp)).min(axis=2)
            lb = lbg.min(axis=1)
            # proven: within the tolerance of the least checked slack, and clear (slack > 0) unless
            # it lies after the first contact; or too short to split further
            done = ((lb >= target) & ((lb > 0) | (seg_a >= first))) | (d <= _FLOOR)
            # a segment not proven clear whose ends are bounds from the spheres: their exact values
            stale = ~done & (lb <= 0) & ~(samples.exact[ia] & samples.exact[ib])
            if not stale.any():
                break
            samples.refine(np.unique(np.concatenate((ia[stale], ib[stale]))))
        done_a.append(seg_a[done])
        done_b.append(seg_b[done])
        done_raw.append(lbg[done] + lv[done])
        done_exempt.append(levels.active(0.5 * (seg_a[done] + seg_b[done])))
        seg_a, seg_b, ca, cb, dp = seg_a[~done], seg_b[~done], ca[~done], cb[~done], dp[~done]
        if not len(seg_a):
            break
        # pieces short enough that the nearer end's slack would carry each part over the level
        level = np.where(seg_a < first, max(0.0, target), target)
        gap = np.maximum(np.minimum(ca.min(axis=1), cb.min(axis=1)) - level[:, None], tolerance or _FLOOR)
        pieces = np.clip(np.ceil((dp[:, 0] / (2.0 * gap)).max(axis=1)), 2, _MAX_SPLIT).astype(np.int64)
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
    if tolerance is None and math.isfinite(samples.first_contact()):
        return None
    # the checked configurations count as (zero-length) proven pieces too
    done_a.append(samples.u)
    done_b.append(samples.u)
    done_raw.append(samples.v)
    done_exempt.append(levels.active(samples.u))
    return np.concatenate(done_a), np.concatenate(done_b), np.concatenate(done_raw), np.concatenate(done_exempt)


def _certificate(samples: "_Samples", levels: "_Levels", allowances, keys, ends_a, ends_b, raw, exempt,
                 times) -> Certificate:
    """The verdict from the proven segments (their lower bounds per group, ``raw``) and the samples."""
    margin = levels.margin
    normal_raw = np.where(exempt, np.inf, raw).min(axis=1)
    worst = int(np.argmin(normal_raw))
    min_lb = float(normal_raw[worst])
    slack = samples.slack()
    active = levels.active(samples.u)
    normal = np.where(active, np.inf, samples.v)
    i_at = int(np.argmin(normal.min(axis=1)))
    at = samples.point(i_at, int(np.argmin(normal[i_at])), times)
    first = samples.first_contact()
    contact = deepest = None
    if math.isfinite(first):
        i = samples.index_of(np.array([first]))[0]
        g = int(np.argmin(samples.v[i] - levels.at(samples.u[i:i + 1])[0]))
        contact = samples.point(i, g, times)
        same = np.flatnonzero((samples.part[:, g] == samples.part[i, g]) & (samples.obstacle[:, g] == samples.obstacle[i, g]))
        deepest = samples.point(int(same[np.argmin(samples.v[same, g])]), g, times)
    elif float((raw - levels.at(0.5 * (ends_a + ends_b))).min()) <= 0:
        # a segment left at the 1 micrometre floor, not proven clear (a tangency within 1 um of
        # the level): not free; report its end nearer to the obstacle, with the bound
        lbs = (raw - levels.at(0.5 * (ends_a + ends_b))).min(axis=1)
        w = int(np.argmin(lbs))
        ia, ib = samples.index_of(ends_a[w:w + 1])[0], samples.index_of(ends_b[w:w + 1])[0]
        i = min((ia, ib), key=lambda j: slack[j])
        g = int(np.argmin(raw[w] - levels.at(0.5 * (ends_a[w:w + 1] + ends_b[w:w + 1]))[0]))
        near = samples.point(i, g, times)
        contact = PathPoint(near.time_fraction, near.time_s, near.segment, near.link, near.obstacle,
                            float(raw[w, g]), near.q, near.allowed)
    exemptions = []
    for n, a in enumerate(allowances):
        mine = np.array([n in key for key in keys])
        present = tuple(p for p in a.parts if p in samples.clearance.parts)
        in_stretch = levels.stretch(n, samples.u)
        seg_in = levels.stretch(n, 0.5 * (ends_a + ends_b))
        if not present or not mine.any() or not in_stretch.any():
            exemptions.append(Exemption(a, present, False, 0.0, None))
            continue
        v = np.where(in_stretch[:, None] & mine[None], samples.v, np.inf)
        i = int(np.argmin(v.min(axis=1)))
        g = int(np.argmin(v[i]))
        least_sampled = float(v[i, g])
        certified = float(np.where(seg_in[:, None] & mine[None], raw, np.inf).min()) if seg_in.any() else least_sampled
        exemptions.append(Exemption(a, present, least_sampled <= margin, max(0.0, -min(certified, least_sampled)),
                                    samples.point(i, g, times) if math.isfinite(least_sampled) else None))
    return Certificate(contact is None, min_lb, at, contact, samples.n, margin, deepest, tuple(exemptions))


def _groups(clearance: Clearance, allowances) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """Pair groups (parts, obstacles) by the allowances that cover each pair; group 0 is the
    pairs no allowance covers (the arm's links and the tool's body always among them)."""
    names = [o.name for o in clearance.scene.obstacles]
    held = clearance.attachment.name if clearance.attachment is not None else None
    for a in allowances:
        if a.obstacle not in names:
            raise ValueError(f"allowance for {a.obstacle!r}: no such obstacle in the scene")
        for p in a.parts:
            if p in clearance.parts and p not in (TOOL_TIP, held):
                raise ValueError(f"allowance for {p!r}: only the held object and {TOOL_TIP!r} may touch; "
                                 "the arm and the tool's body are always checked")
    keys: list[tuple[int, ...]] = [()]
    groups = np.zeros((len(clearance.parts), len(names)), dtype=np.int64)
    for p, part in enumerate(clearance.parts):
        for k, name in enumerate(names):
            key = tuple(n for n, a in enumerate(allowances) if a.obstacle == name and part in a.parts)
            if key not in keys:
                keys.append(key)
            groups[p, k] = keys.index(key)
    return groups, keys


class _Levels:
    """What each pair group must clear along the path: the margin, or minus the depth of the
    deepest allowance of the group whose stretch holds the path parameter."""

    def __init__(self, keys, allowances, margin: float, last: int) -> None:
        self.keys, self.margin = keys, margin
        self.spans = np.array([(a.u_from * last, a.u_to * last) for a in allowances]).reshape(-1, 2)
        self.depths = np.array([a.depth for a in allowances], dtype=np.float64)
        self.boundaries = self.spans.ravel()

    def stretch(self, n: int, u: np.ndarray) -> np.ndarray:
        lo, hi = self.spans[n]
        return (u >= lo - 1e-12) & (u <= hi + 1e-12)

    def active(self, u: np.ndarray) -> np.ndarray:
        """(len(u), G): some allowance of the group applies at u."""
        out = np.zeros((len(u), len(self.keys)), dtype=bool)
        for g, key in enumerate(self.keys):
            for n in key:
                out[:, g] |= self.stretch(n, u)
        return out

    def at(self, u: np.ndarray) -> np.ndarray:
        """(len(u), G) levels."""
        u = np.asarray(u, dtype=np.float64)
        out = np.full((len(u), len(self.keys)), self.margin)
        for g, key in enumerate(self.keys):
            for n in key:
                out[:, g] = np.where(self.stretch(n, u), np.minimum(out[:, g], -self.depths[n]), out[:, g])
        return out


class _Path:
    """The path parameter u in [0, T-1] (row i + fraction along the move to row i + 1) and the
    cumulative motion bound B(u) = sum over the moves so far of sum_j |dq_j| r_j, of the whole
    robot (r: ``joint_reach``) and of each part (``part_reach``)."""

    def __init__(self, q: np.ndarray, r: np.ndarray, r_parts: np.ndarray) -> None:
        self.q = q
        dq = np.abs(np.diff(q, axis=0)) if len(q) > 1 else np.zeros((0, q.shape[1]))
        self.cum = np.concatenate(([0.0], np.cumsum(dq @ r)))
        self.cum_parts = np.concatenate((np.zeros((1, len(r_parts))), np.cumsum(dq @ r_parts.T, axis=0)))
        self.total = float(self.cum[-1])

    def config(self, u: np.ndarray) -> np.ndarray:
        i = np.clip(np.floor(u).astype(np.int64), 0, max(len(self.q) - 2, 0))
        s = (u - i)[:, None]
        j = np.minimum(i + 1, len(self.q) - 1)
        return self.q[i] + s * (self.q[j] - self.q[i])

    def bound(self, u: np.ndarray) -> np.ndarray:
        return np.interp(u, np.arange(len(self.cum), dtype=np.float64), self.cum)

    def part_bound(self, u: np.ndarray) -> np.ndarray:
        """(len(u), parts): each part's cumulative motion bound at u (linear along each move)."""
        i = np.clip(np.floor(u).astype(np.int64), 0, max(len(self.q) - 2, 0))
        j = np.minimum(i + 1, len(self.q) - 1)
        s = (u - i)[:, None]
        return self.cum_parts[i] + s * (self.cum_parts[j] - self.cum_parts[i])

    def at_bound(self, b: np.ndarray) -> np.ndarray:
        """Parameters u with B(u) = b (the first such u where the path rests)."""
        if self.total <= 0:
            return np.zeros_like(b)
        i = np.clip(np.searchsorted(self.cum, b, side="right") - 1, 0, len(self.cum) - 2)
        width = self.cum[i + 1] - self.cum[i]
        return i + np.where(width > 0, (b - self.cum[i]) / np.where(width > 0, width, 1.0), 0.0)


class _Samples:
    """Checked configurations by path parameter: per pair group their clearance (a lower bound;
    exact where ``exact``), its part and its obstacle, and each part's clearance (``vp``)."""

    def __init__(self, clearance: Clearance, path: _Path, groups: np.ndarray, n_groups: int, levels: _Levels) -> None:
        self.clearance, self.path, self.groups, self.levels = clearance, path, groups, levels
        self.u = np.zeros(0)
        self.v = np.zeros((0, n_groups))
        self.vp = np.zeros((0, n_groups, len(clearance.parts)))
        self.part = np.zeros((0, n_groups), dtype=np.int64)
        self.obstacle = np.zeros((0, n_groups), dtype=np.int64)
        self.known = np.zeros((0, n_groups), dtype=bool)
        self.depths = True          # contacts measured to their depth (else they count 0: ``Clearance.evaluate``)

    @property
    def n(self) -> int:
        return len(self.u)

    @property
    def exact(self) -> np.ndarray:
        return self.known.all(axis=1)

    def _evaluate(self, u: np.ndarray, tau: np.ndarray | None):
        q = self.path.config(u)
        out = [self.clearance.evaluate(q[s:s + _BATCH], self.groups, self.v.shape[1],
                                       None if tau is None else tau[s:s + _BATCH], self.depths)
               for s in range(0, len(q), _BATCH)]
        return (np.concatenate([getattr(e, f) for e in out]) for f in ("values", "part", "obstacle", "exact", "per_part"))

    def add(self, u: np.ndarray) -> None:
        """Check new parameters: exactly where a pair group comes within ``_EXACT_WITHIN`` of its
        level, elsewhere the covering spheres' bound may stand."""
        u = np.setdiff1d(np.unique(u), self.u)
        if not len(u):
            return
        v, part, obstacle, known, vp = self._evaluate(u, self.levels.at(u) + _EXACT_WITHIN)
        order = np.argsort(np.concatenate((self.u, u)), kind="stable")
        self.u = np.concatenate((self.u, u))[order]
        self.v = np.concatenate((self.v, v))[order]
        self.vp = np.concatenate((self.vp, vp))[order]
        self.part = np.concatenate((self.part, part))[order]
        self.obstacle = np.concatenate((self.obstacle, obstacle))[order]
        self.known = np.concatenate((self.known, known))[order]

    def refine(self, idx: np.ndarray) -> None:
        """Exact values at the samples ``idx``."""
        idx = idx[~self.exact[idx]]
        if len(idx):
            self.v[idx], self.part[idx], self.obstacle[idx], self.known[idx], self.vp[idx] = \
                self._evaluate(self.u[idx], None)

    def slack(self) -> np.ndarray:
        """Per sample, the least margin over the groups' levels there (<= 0: a contact)."""
        return (self.v - self.levels.at(self.u)).min(axis=1)

    def first_contact(self) -> float:
        hits = np.flatnonzero(self.slack() <= 0)
        return float(self.u[hits[0]]) if len(hits) else math.inf

    def index_of(self, u: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.u, u)

    def point(self, i: int, g: int, times: np.ndarray | None) -> PathPoint:
        u = float(self.u[i])
        last = len(self.path.q) - 1
        seg = min(int(math.floor(u)), max(last - 1, 0))
        t = None
        if times is not None:
            t = float(np.interp(u, np.arange(len(times), dtype=np.float64), times))
        allowed = None
        if self.levels.active(self.u[i:i + 1])[0, g]:
            allowed = float(-self.levels.at(self.u[i:i + 1])[0, g])
        return PathPoint(u / last if last else 0.0, t, seg, self.clearance.link(int(self.part[i, g])),
                         self.clearance.scene.obstacles[int(self.obstacle[i, g])].name, float(self.v[i, g]),
                         tuple(float(x) for x in self.path.config(np.array([u]))[0]), allowed)
