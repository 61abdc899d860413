"""Planned motions written into the output program: thinned via-points with blend radii.

A motion planned by DGPMP2-ND only runs as planned on the robot if the program follows the
planned path. After optimization every planned statement of the best result gets a generated
block, just before the statement's line and with its indentation::

    # >>> spidp:plan:movej[2] (generated; do not edit)
    movej([q1, ..., q6], a=1.400000, v=1.050000, r=0.012000)
    # <<< spidp:plan:movej[2]

The planned statement itself stays and moves from the last via-point to the goal. Skill
pseudocode has no via-point statement, so the block holds comment lines
``# via joints(...) r=...`` there: a skill runtime (and spidp.executor) runs them as blended joint
moves before the statement; a controller that ignores comments would not.

How the via-points are chosen (``via_points``):

1. **Thinning.** From the planned waypoints (start and goal always kept), greedily keep the
   farthest waypoint that the current one reaches by a straight joint-space move that the
   exact checker (``spidp.planner.checker.check_trajectory``, dense samples) finds
   collision-free with ``margin``; consecutive planned waypoints are always accepted (the
   planned path itself was checked before).
2. **Blend radii.** UR's controller starts blending when the TCP comes within ``r`` of a
   via-point and leaves the blend at distance ``r`` on the next segment, so the TCP stays
   within ``r`` of the corner. Per via-point ``r = min(half the incoming TCP chord, half the
   outgoing TCP chord, exact clearance at the via-point - margin, R_MAX)``; an ``r`` under
   ``R_MIN`` becomes 0 (stop at the point). Halving the chords keeps neighbouring blends apart.
3. **Verification.** The blended path is approximated in joint space: each blend is the
   quadratic Bezier curve from the point at fraction ``r / L_in`` of the incoming segment
   (measured back from the corner; ``L`` is the TCP chord of the segment) through the
   corner as control point to the point at fraction ``r / L_out`` of the outgoing one; the
   straight parts stay joint-linear. That path, sampled densely, is re-checked with the exact
   checker; where a blend touches (within ``margin``), its radius is halved (and dropped
   below ``R_MIN``) and the check repeated. With every radius 0 the path is the thinned one,
   checked in step 1. This is a model of the controller's blend, not its exact curve: the
   controller blends in joint space too for ``movej``, but its blend profile depends on
   speeds; the margin is there for the difference. TCP lengths use the model's TCP (the
   robot's flange plus its tool as in the URDF), not a ``set_tcp`` of the program.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch


MARGIN = 0.005      # m kept to obstacles by thinned segments and blends
R_MIN = 0.001       # m: smaller blends are not worth it; stop at the point instead
R_MAX = 0.05        # m: largest blend radius written
JOINT_STEP = 0.01   # rad between exact-checker samples
DECIMALS = 6


@dataclass
class ViaPoints:
    """The via-points of one planned motion, ready to emit."""

    q: np.ndarray                     # (m, dof) via-points, start and goal excluded
    radii: np.ndarray                 # (m,) blend radius per via-point (m)
    clearance: np.ndarray             # (m,) exact clearance at each via-point (m)
    kept: list[int]                   # indices of the kept planned waypoints (first and last included)
    min_distance: float               # exact clearance of the blended path (m)
    collision_free: bool              # blended path clear by more than the margin
    halvings: int = 0                 # blend radii halved during verification
    n_planned: int = 0                # waypoints of the plan
    notes: list[str] = field(default_factory=list)


def _check(robot, scene, q: np.ndarray, attachment, margin: float):
    from spidp.planner.checker import check_trajectory

    return check_trajectory(robot, scene, torch.as_tensor(q, dtype=torch.float64), attachment=attachment,
                            max_joint_step=JOINT_STEP, margin=margin)


def _tcp_positions(robot, q: np.ndarray) -> np.ndarray:
    dtype = robot.lower.dtype if isinstance(getattr(robot, "lower", None), torch.Tensor) else torch.float64
    device = robot.lower.device if isinstance(getattr(robot, "lower", None), torch.Tensor) else None
    with torch.no_grad():
        t = robot.tcp_pose(torch.as_tensor(q, dtype=dtype, device=device))
    return t[..., :3, 3].detach().cpu().double().numpy()


def thin(robot, scene, q: np.ndarray, attachment=None, margin: float = MARGIN) -> list[int]:
    """Indices of the waypoints kept (0 and n-1 included): greedy farthest collision-free
    straight joint move from each kept waypoint (see the module docstring)."""
    n = len(q)
    kept = [0]
    i = 0
    while i < n - 1:
        for j in range(n - 1, i, -1):
            if j == i + 1 or _check(robot, scene, q[[i, j]], attachment, margin).min_distance > margin:
                kept.append(j)
                i = j
                break
    return kept


def blended_path(points: np.ndarray, radii: np.ndarray, chords: np.ndarray,
                 step: float = JOINT_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Joint-space approximation of the blended path through ``points`` (m+2, dof) with a blend
    radius per interior point (``radii`` (m,)) and the TCP chord of each segment (m+1,).

    Returns the polyline (N, dof) and, per polyline vertex, the via-point whose blend it lies
    on (-1 on straight parts)."""
    out = [points[:1]]
    owner = [-1]
    for k in range(1, len(points) - 1):
        r = float(radii[k - 1])
        prev, corner, nxt = points[k - 1], points[k], points[k + 1]
        if r <= 0:
            out.append(corner[None])
            owner.append(-1)
            continue
        s_in = min(0.5, r / max(float(chords[k - 1]), 1e-12))
        s_out = min(0.5, r / max(float(chords[k]), 1e-12))
        a = corner + s_in * (prev - corner)
        b = corner + s_out * (nxt - corner)
        span = max(float(np.abs(corner - a).max()), float(np.abs(b - corner).max()), step)
        m = max(4, min(400, math.ceil(2 * span / step)))
        t = np.linspace(0.0, 1.0, m + 1)[:, None]
        curve = (1 - t) ** 2 * a + 2 * t * (1 - t) * corner + t * t * b
        out.append(curve)
        owner.extend([k - 1] * len(curve))
    out.append(points[-1:])
    owner.append(-1)
    return np.concatenate(out), np.asarray(owner)


def choose_blends(robot, scene, points: np.ndarray, attachment=None, margin: float = MARGIN,
                  max_rounds: int = 24) -> tuple[np.ndarray, np.ndarray, float, bool, int]:
    """Blend radii for the interior ``points`` (start and goal at the ends), verified on the
    blended path. Returns ``(radii, clearance at each via-point, min distance of the blended
    path, collision-free, halvings)``."""
    m = len(points) - 2
    if m <= 0:
        res = _check(robot, scene, points, attachment, margin)
        return np.zeros(0), np.zeros(0), float(res.min_distance), bool(res.collision_free), 0
    tcp = _tcp_positions(robot, points)
    chords = np.linalg.norm(tcp[1:] - tcp[:-1], axis=-1)
    corner = _check(robot, scene, points, attachment, margin)
    clearance = np.asarray(corner.per_waypoint[1:-1], dtype=np.float64)
    radii = np.minimum.reduce([0.5 * chords[:-1], 0.5 * chords[1:], clearance - margin,
                               np.full(m, R_MAX)])
    radii = np.where(radii < R_MIN, 0.0, radii)
    halvings = 0
    for _ in range(max_rounds):
        path, owner = blended_path(points, radii, chords)
        res = _check(robot, scene, path, attachment, margin)
        if res.collision_free or not radii.any():
            return radii, clearance, float(res.min_distance), bool(res.collision_free), halvings
        # the polyline vertex nearest the first contact, and the blend it belongs to
        hit = int(round(res.first_contact.time_fraction * (len(path) - 1)))
        lo, hi = max(0, hit - 1), min(len(owner), hit + 2)
        blends = [int(o) for o in owner[lo:hi] if o >= 0]
        if blends:
            k = blends[0]
        else:  # a straight part: shrink the nearest blend
            where = np.flatnonzero(owner >= 0)
            k = int(owner[where[np.abs(where - hit).argmin()]])
        radii[k] = 0.0 if radii[k] / 2 < R_MIN else radii[k] / 2
        halvings += 1
    radii = np.zeros(m)
    path, _ = blended_path(points, radii, chords)
    res = _check(robot, scene, path, attachment, margin)
    return radii, clearance, float(res.min_distance), bool(res.collision_free), halvings


def via_points(robot, scene, q, attachment=None, margin: float = MARGIN,
               include_goal: bool = False) -> ViaPoints:
    """Thin the planned waypoints ``q`` (n, dof) and choose verified blend radii.

    With ``include_goal`` the goal is a via-point too (radius 0): for a planned statement
    that does not move in joint space (``movel``), the statement then starts at its goal."""
    q = torch.as_tensor(q).detach().cpu().double().numpy()
    kept = thin(robot, scene, q, attachment, margin)
    points = q[kept]
    radii, clearance, dmin, ok, halvings = choose_blends(robot, scene, points, attachment, margin)
    vias, rs, cl = points[1:-1], radii, clearance
    if include_goal:
        vias = np.concatenate([vias, points[-1:]])
        rs = np.concatenate([rs, [0.0]])
        goal = _check(robot, scene, points[-1:], attachment, 0.0).min_distance
        cl = np.concatenate([cl, [goal]])
    return ViaPoints(vias, rs, cl, kept, dmin, ok, halvings, len(q))


# ---------------------------------------------------------------- text of the blocks
def _num(x: float) -> str:
    text = f"{x:.{DECIMALS}f}"
    return "0.000000" if text == "-0.000000" else text


def marker(label: str) -> str:
    """The block marker of the planned statement ``label`` (``movej[2]`` -> ``plan:movej[2]``)."""
    return f"plan:{label}"


def urscript_body(vp: ViaPoints, a: float, v: float) -> str:
    lines = [f"movej([{', '.join(_num(x) for x in q)}], a={_num(a)}, v={_num(v)}, r={_num(r)})"
             for q, r in zip(vp.q, vp.radii)]
    if not lines:
        lines = ["# no via-points: the straight joint move is collision-free"]
    return "\n".join(lines)


def skillcode_body(vp: ViaPoints) -> str:
    lines = [f"# via joints({', '.join(_num(x) for x in q)}) r={_num(r)}" for q, r in zip(vp.q, vp.radii)]
    if not lines:
        lines = ["# no via-points: the straight joint move is collision-free"]
    return "\n".join(lines)


def body_for(language: str, vp: ViaPoints, a: float, v: float) -> str:
    return urscript_body(vp, a, v) if language == "urscript" else skillcode_body(vp)
