"""Planned motions written into the output program: via-points with blend radii that make the
executed motion follow the plan.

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

How the via-points are chosen (``via_points``). The *executed* path is what the executors run:
the block's moves and the planned statement as blended joint moves at the statement's ``v`` and
``a``, with UR's blend (``spidp.executor.trajectory.blended_joint_moves``, the executor's own
code). Its TCP deviation from the plan is the symmetric Hausdorff distance between the executed
TCP path and the planned one (the planned waypoints joined by joint-linear moves, sampled every
``JOINT_STEP`` rad): no executed point farther than that from the plan, no planned point farther
from the executed path.

1. **Thinning.** From the planned waypoints (start and goal always kept), greedily keep the
   farthest waypoint that the current one reaches by a straight joint move that (a) deviates
   from the planned path between them by at most ``tolerance`` (TCP, default 3 mm; the
   waypoints are tried in order and the first one beyond the tolerance ends the search) and
   (b) is certified collision-free with ``margin`` (``spidp.planner.certify.certify_path``;
   tried from the farthest one in tolerance back). Consecutive planned waypoints are always
   accepted. So the via-points are as few as the
   tolerance allows: a demonstration-shaped plan keeps its shape where a straight move would
   be clear.
2. **Blend radii**, sized at the TCP (the robot's TCP offset: a program's ``set_tcp``, or the
   ``tcp`` argument): UR starts blending when the TCP comes within ``r`` of a via-point. Per
   via-point ``r = min(half the incoming TCP chord, half the outgoing one, exact clearance at
   the via-point - margin, R_MAX)``; below ``R_MIN`` it is 0 (stop at the point).
3. **Verification** on the executed path: where it deviates from the plan by more than the
   tolerance, the radius of the blend nearest the worst point is halved; then the executed
   path is certified and the blend nearest a contact halved, until it is free. With every
   radius 0 the executed path is the thinned polyline, which step 1 accepted.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

MARGIN = 0.005      # m kept to obstacles by thinned segments and blends
TOLERANCE = 0.003   # m: default largest TCP deviation of the executed path from the planned one
R_MIN = 0.001       # m: smaller blends are not worth it; stop at the point instead
R_MAX = 0.05        # m: largest blend radius written
JOINT_STEP = 0.01   # rad between samples of the planned path (deviation) and exact-checker samples
DT = 0.008          # s, control cycle of the executed path
DECIMALS = 6


@dataclass
class ViaPoints:
    """The via-points of one planned motion, ready to emit."""

    q: np.ndarray                     # (m, dof) via-points, start and goal excluded (goal included: include_goal)
    radii: np.ndarray                 # (m,) blend radius per via-point (m)
    clearance: np.ndarray             # (m,) exact clearance at each via-point (m)
    kept: list[int]                   # indices of the kept planned waypoints (first and last included)
    min_distance: float               # certified clearance of the executed path (m)
    collision_free: bool              # executed path clear by more than the margin
    halvings: int = 0                 # blend radii halved during verification
    n_planned: int = 0                # waypoints of the plan
    notes: list[str] = field(default_factory=list)
    max_deviation: float = 0.0        # m, TCP deviation of the executed path from the planned one
    tolerance: float = TOLERANCE      # m, the deviation allowed
    executed: np.ndarray | None = None  # (N, dof) the executed path from the start, one row per control cycle


def _check(robot, scene, q: np.ndarray, attachment, margin: float):
    from spidp.planner.checker import check_trajectory

    return check_trajectory(robot, scene, torch.as_tensor(q, dtype=torch.float64), attachment=attachment,
                            max_joint_step=JOINT_STEP, margin=margin)


def _certify(robot, scene, q: np.ndarray, attachment, margin: float):
    from spidp.planner.certify import certify_path

    return certify_path(robot, scene, torch.as_tensor(q, dtype=torch.float64), attachment=attachment, margin=margin)


def _tcp_positions(robot, q: np.ndarray) -> np.ndarray:
    dtype = robot.lower.dtype if isinstance(getattr(robot, "lower", None), torch.Tensor) else torch.float64
    device = robot.lower.device if isinstance(getattr(robot, "lower", None), torch.Tensor) else None
    with torch.no_grad():
        t = robot.tcp_pose(torch.as_tensor(q, dtype=dtype, device=device))
    return t[..., :3, 3].detach().cpu().double().numpy()


def _fk(robot):
    """Joints -> TCP poses as numpy (the executor's convention)."""
    def fk(q: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return robot.tcp_pose(torch.as_tensor(q, dtype=torch.float64)).detach().cpu().double().numpy()
    return fk


def _dense(q: np.ndarray, step: float = JOINT_STEP) -> tuple[np.ndarray, np.ndarray]:
    from spidp.planner.checker import densify

    return densify(q, step)


def _point_polyline(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of every point (N, 3) to the polyline through ``line`` (M, 3)."""
    if len(line) == 1:
        return np.linalg.norm(p - line[0], axis=-1)
    a, b = line[:-1], line[1:]
    ab = b - a
    den = np.maximum((ab * ab).sum(-1), 1e-300)
    t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(-1) / den[None], 0.0, 1.0)
    d = np.linalg.norm(p[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=-1)
    return d.min(axis=1)


def hausdorff(p: np.ndarray, r: np.ndarray) -> float:
    """Symmetric Hausdorff distance (m) between two polylines given by their points."""
    return float(max(_point_polyline(p, r).max(), _point_polyline(r, p).max()))


class PlannedPath:
    """The planned TCP path: the waypoints joined by joint-linear moves, sampled densely."""

    def __init__(self, robot, q: np.ndarray) -> None:
        dense, where = _dense(q)
        self.tcp = _tcp_positions(robot, dense)
        self.where = where                            # continuous waypoint index of each sample

    def between(self, i: int, j: int) -> np.ndarray:
        """TCP samples of the planned path from waypoint i to waypoint j."""
        return self.tcp[(self.where >= i - 1e-9) & (self.where <= j + 1e-9)]

    def deviation(self, tcp: np.ndarray, i: int = 0, j: int | None = None) -> float:
        return hausdorff(tcp, self.between(i, int(self.where[-1]) if j is None else j))


def thin(robot, scene, q: np.ndarray, attachment=None, margin: float = MARGIN, tolerance: float = TOLERANCE,
         plan: PlannedPath | None = None) -> list[int]:
    """Indices of the waypoints kept (0 and n-1 included): from each kept waypoint the farthest
    one reached by a straight joint move within ``tolerance`` of the plan and certified clear by
    ``margin`` (see the module docstring)."""
    plan = plan or PlannedPath(robot, q)
    n = len(q)
    kept = [0]
    i = 0
    while i < n - 1:
        reach = i + 1                 # farthest waypoint whose straight move stays within the tolerance
        for cand in range(i + 2, n):
            if plan.deviation(_tcp_positions(robot, _dense(q[[i, cand]])[0]), i, cand) > tolerance:
                break
            reach = cand
        j = next((c for c in range(reach, i + 1, -1)
                  if _certify(robot, scene, q[[i, c]], attachment, margin).collision_free), i + 1)
        kept.append(j)
        i = j
    return kept


def executed_path(robot, points: np.ndarray, radii: np.ndarray, v: float, a: float, dt: float = DT) -> np.ndarray:
    """The executed path (start row included, one row per control cycle) of blended joint moves
    through ``points`` (m+2, dof) with ``radii`` (m,) at the interior points, as the executors
    run them (``spidp.executor.trajectory.blended_joint_moves``)."""
    from spidp.executor.trajectory import blended_joint_moves

    vmax = torch.as_tensor(robot.max_velocity, dtype=torch.float64).cpu().numpy()
    samples, _ = blended_joint_moves(_fk(robot), points[0], points[1:], np.append(radii, 0.0), v, a, dt, vmax)
    return np.concatenate((points[:1], samples))


def _nearest_blend(robot, p: np.ndarray, points: np.ndarray, radii) -> int:
    """The via-point (index into radii) with a blend whose corner's TCP is nearest ``p`` (3,)."""
    live = np.flatnonzero(radii > 0)
    corners = _tcp_positions(robot, points[1:-1][live])
    return int(live[np.linalg.norm(corners - p, axis=-1).argmin()])


def choose_blends(robot, scene, points: np.ndarray, attachment=None, margin: float = MARGIN,
                  tolerance: float = TOLERANCE, plan: PlannedPath | None = None, v: float = 1.05,
                  a: float = 1.4, dt: float = DT, max_rounds: int = 48) -> dict:
    """Blend radii for the interior ``points`` (start and goal at the ends), verified on the
    executed path: within ``tolerance`` of ``plan`` (default: the polyline of ``points``) and
    certified clear by ``margin``. Returns a dict with ``radii``, ``clearance`` (at each
    via-point), ``min_distance`` and ``collision_free`` (of the executed path), ``deviation``,
    ``halvings`` and ``path`` (the executed path)."""
    m = len(points) - 2
    plan = plan or PlannedPath(robot, points)
    radii = np.zeros(max(m, 0))
    clearance = np.zeros(0)
    if m > 0:
        tcp = _tcp_positions(robot, points)
        chords = np.linalg.norm(tcp[1:] - tcp[:-1], axis=-1)
        clearance = np.asarray(_check(robot, scene, points, attachment, margin).per_waypoint[1:-1], dtype=np.float64)
        radii = np.minimum.reduce([0.5 * chords[:-1], 0.5 * chords[1:], clearance - margin, np.full(m, R_MAX)])
        radii = np.where(radii < R_MIN, 0.0, radii)
    halvings = 0
    for _ in range(max_rounds):
        path = executed_path(robot, points, radii, v, a, dt)
        tcp_path = _tcp_positions(robot, path)
        off_plan = _point_polyline(tcp_path, plan.tcp)       # executed points away from the plan
        missed = _point_polyline(plan.tcp, tcp_path)         # planned points the executed path misses
        deviation = max(float(off_plan.max()), float(missed.max()))
        if deviation > tolerance and radii.any():
            worst = tcp_path[off_plan.argmax()] if off_plan.max() >= missed.max() else plan.tcp[missed.argmax()]
            j = _nearest_blend(robot, worst, points, radii)
            radii[j] = 0.0 if radii[j] / 2 < R_MIN else radii[j] / 2
            halvings += 1
            continue
        cert = _certify(robot, scene, path, attachment, margin)
        if cert.collision_free or not radii.any():
            return dict(radii=radii, clearance=clearance, min_distance=float(cert.min_clearance),
                        collision_free=bool(cert.collision_free), deviation=deviation, halvings=halvings, path=path)
        k = int(round(cert.contact.time_fraction * (len(path) - 1)))
        j = _nearest_blend(robot, tcp_path[k], points, radii)
        radii[j] = 0.0 if radii[j] / 2 < R_MIN else radii[j] / 2
        halvings += 1
    radii = np.zeros(max(m, 0))
    path = executed_path(robot, points, radii, v, a, dt)
    cert = _certify(robot, scene, path, attachment, margin)
    tcp_path = _tcp_positions(robot, path)
    return dict(radii=radii, clearance=clearance, min_distance=float(cert.min_clearance),
                collision_free=bool(cert.collision_free), deviation=plan.deviation(tcp_path), halvings=halvings,
                path=path)


def via_points(robot, scene, q, attachment=None, margin: float = MARGIN, include_goal: bool = False,
               tolerance: float = TOLERANCE, v: float = 1.05, a: float = 1.4, tcp=None, dt: float = DT) -> ViaPoints:
    """Thin the planned waypoints ``q`` (n, dof) and choose verified blend radii so that the
    executed path (the block's moves and the planned statement at ``v`` rad/s, ``a`` rad/s^2, as
    the executors run them) stays within ``tolerance`` (m, TCP) of the plan and certified clear.

    ``tcp`` (4x4 flange-to-TCP offset) overrides the robot's TCP offset for the TCP lengths
    (blend radii, deviation). With ``include_goal`` the goal is a via-point too (radius 0): for a
    planned statement that does not move in joint space (``movel``), the statement then starts at
    its goal."""
    if tolerance <= 0:
        raise ValueError("tolerance must be positive")
    robot = robot.to(device="cpu", dtype=torch.float64)   # the executor's blend runs on CPU float64
    if tcp is not None:
        robot = robot.with_tcp(torch.as_tensor(tcp, dtype=torch.float64))
    q = torch.as_tensor(q).detach().cpu().double().numpy()
    plan = PlannedPath(robot, q)
    kept = thin(robot, scene, q, attachment, margin, tolerance, plan)
    points = q[kept]
    res = choose_blends(robot, scene, points, attachment, margin, tolerance, plan, v, a, dt)
    vias, rs, cl = points[1:-1], res["radii"], res["clearance"]
    if include_goal:
        vias = np.concatenate([vias, points[-1:]])
        rs = np.concatenate([rs, [0.0]])
        goal = _check(robot, scene, points[-1:], attachment, 0.0).min_distance
        cl = np.concatenate([cl, [goal]])
    notes = [] if res["deviation"] <= tolerance else \
        [f"the executed path deviates {res['deviation'] * 1000:.1f} mm from the plan (tolerance "
         f"{tolerance * 1000:.1f} mm): the plan is not joint-linear between its own waypoints at that scale"]
    return ViaPoints(vias, rs, cl, kept, res["min_distance"], res["collision_free"], res["halvings"], len(q),
                     notes, res["deviation"], tolerance, res["path"])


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
