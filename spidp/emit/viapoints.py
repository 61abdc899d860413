"""Planned motions written into the output program: via-points with blend radii, the chain the
shadow program timed, certified collision-free as the controller runs it.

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

Which via-points and radii: the shadow program's choice for the written values
(``spidp.shadow.viachain``: the fewest planned waypoints and the largest blends whose executed
path, as the controller runs it, stays within the TCP tolerance of the plan; the shortest
time), so the written block is the one whose time the optimizer predicted. Here it is
certified (``spidp.planner.certify.certify_path``, exact geometry, ``margin``) on the path
that chain commands at the control rate (``spidp.shadow.blends``); where it is not clear, the
blends that round the corner at the contact are halved, and a straight move that collides gets
the planned waypoint in its middle back, until the path is clear (at worst every planned
waypoint, no blend: the plan itself, which ``spidp.app.run`` certified). A repaired chain is
timed again, and its time is the prediction the summary reports.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from spidp.params.defaults import MOVEJ_A, MOVEJ_V
from spidp.planner.certify import certify_path
from spidp.planner.checker import check_trajectory
from spidp.shadow import viachain
from spidp.shadow.blends import DT, joint_chain, tcp_positions

MARGIN = 0.005      # m kept to obstacles by the executed path of a block
TOLERANCE = viachain.TOLERANCE
R_MIN = viachain.R_MIN
DECIMALS = 6
MAX_REPAIRS = 64


@dataclass
class ViaPoints:
    """The via-points of one planned motion, ready to emit."""

    q: np.ndarray                     # (m, dof) via-points, start and goal excluded (goal included: include_goal)
    radii: np.ndarray                 # (m,) blend radius per via-point (m)
    clearance: np.ndarray             # (m,) exact clearance at each via-point (m)
    kept: list[int]                   # indices of the kept planned waypoints (first and last included)
    min_distance: float               # certified clearance of the executed path (m)
    collision_free: bool              # executed path clear by more than the margin
    halvings: int = 0                 # blend radii halved and waypoints put back for clearance
    n_planned: int = 0                # waypoints of the plan
    notes: list[str] = field(default_factory=list)
    max_deviation: float = 0.0        # m, TCP deviation of the executed path from the planned one
    tolerance: float = TOLERANCE      # m, the deviation allowed
    executed: np.ndarray | None = None  # (N, dof) the executed path from the start, one row per control cycle
    durations: np.ndarray | None = None  # (m + 1,) s each move takes as the controller runs it (the last: the statement)
    stops: list[dict] = field(default_factory=list)   # via-points where the robot stops: index, cost_s, avoid

    @property
    def duration(self) -> float:
        return float(self.durations.sum()) if self.durations is not None else 0.0


def _certify(robot, scene, q: np.ndarray, attachment, margin: float):
    return certify_path(robot, scene, torch.as_tensor(q, dtype=torch.float64), attachment=attachment, margin=margin)


def _waypoint_clearance(robot, scene, q: np.ndarray, attachment) -> np.ndarray:
    if not len(q):
        return np.zeros(0)
    res = check_trajectory(robot, scene, torch.as_tensor(q, dtype=torch.float64), attachment=attachment,
                           max_joint_step=viachain.JOINT_STEP)
    return np.asarray(res.per_waypoint, dtype=np.float64)


def _simulate(robot, points: torch.Tensor, radii: torch.Tensor, v: float, a: float, dt: float):
    vmax = robot.max_velocity.to(points)
    with torch.no_grad():
        return joint_chain(tcp_positions(robot), points[0], points[1:], radii, v, a, vmax, dt)


def via_points(robot, scene, q, attachment=None, margin: float = MARGIN, include_goal: bool = False,
               tolerance: float = TOLERANCE, v: float = MOVEJ_V, a: float = MOVEJ_A, tcp=None, dt: float = DT,
               chain: viachain.ViaChain | None = None, final_r: float = 0.0) -> ViaPoints:
    """The via-points of the plan ``q`` (n, dof): ``chain`` (the shadow program's choice) or,
    without one, ``viachain.choose`` with ``tolerance``; certified and repaired (see the module
    docstring). The moves run at ``v`` rad/s, ``a`` rad/s^2; ``final_r`` is the planned
    statement's own blend radius. ``tcp`` (4x4 flange-to-TCP offset) overrides the robot's TCP
    offset for the TCP lengths (blend radii, deviation). With ``include_goal`` the goal is a
    via-point too (radius 0): for a planned statement that does not move in joint space
    (``movel``), the statement then starts at its goal."""
    if tolerance <= 0:
        raise ValueError("tolerance must be positive")
    robot = robot.to(device="cpu", dtype=torch.float64)
    if tcp is not None:
        robot = robot.with_tcp(torch.as_tensor(tcp, dtype=torch.float64))
    qt = torch.as_tensor(q).detach().cpu().double()
    positions = tcp_positions(robot)
    vmax = robot.max_velocity.to(qt)
    plan = viachain.PlanPath(positions, qt)
    if chain is None:
        chain = viachain.choose(positions, qt, v, a, vmax, tolerance, final_r, dt, plan=plan)
    kept = list(chain.kept)
    radii = chain.radii.detach().cpu().double().clone()
    offsets = (chain.offsets if chain.offsets is not None else torch.zeros(len(kept), qt.shape[1])).detach().cpu().double()
    tolerance = chain.tolerance
    repairs = 0
    while True:
        points = qt[kept] + offsets
        sim = _simulate(robot, points, radii, v, a, dt)
        path = torch.cat((points[:1], sim.path)).numpy()
        cert = _certify(robot, scene, path, attachment, margin)
        if cert.collision_free or repairs >= MAX_REPAIRS:
            break
        k = max(1, min(len(path) - 1, int(round(cert.contact.time_fraction * (len(path) - 1)))))
        tags = sim.blended[max(0, k - 2):k + 1].any(0) & (radii > 0)
        tags[-1] = False                                  # the statement's own radius is the program's
        if bool(tags.any()):                              # the rounded corner touches: smaller blends there
            radii = torch.where(tags, radii / 2, radii)
            radii = torch.where(tags & (radii < R_MIN), torch.zeros_like(radii), radii)
        else:                                             # the straight move touches: its middle waypoint back
            i = int(sim.owner[k - 1])
            if kept[i + 1] - kept[i] < 2:
                break                                     # consecutive planned waypoints: nothing to put back
            kept.insert(i + 1, (kept[i] + kept[i + 1]) // 2)
            offsets = torch.cat((offsets[:i + 1], offsets.new_zeros(1, offsets.shape[1]), offsets[i + 1:]))
            radii = viachain.fit_radii(positions, qt[kept] + offsets, plan, v, a, vmax, tolerance, final_r,
                                       start_radii=torch.cat((radii[:i + 1], radii[i:])), dt=dt)[0]
        repairs += 1
    dev = viachain.deviation(positions, points[0], sim, plan)[0]
    vias, rs = points[1:-1].numpy(), radii[:-1].numpy()
    if include_goal:
        vias, rs = points[1:].numpy(), np.append(rs, 0.0)
    notes = []
    if dev > tolerance * (1 + 1e-6):
        notes.append(f"the executed path deviates {dev * 1000:.1f} mm from the plan (tolerance "
                     f"{tolerance * 1000:.1f} mm): the plan is not joint-linear between its own waypoints at that scale")
    durations = sim.durations.detach().numpy()
    vp = ViaPoints(vias, rs, _waypoint_clearance(robot, scene, vias, attachment), kept, float(cert.min_clearance),
                   bool(cert.collision_free), repairs, len(qt), notes, dev, tolerance, path, durations)
    vp.stops = stop_report(robot, points, radii, v, a, plan, tolerance, dt, sim)
    return vp


def stop_report(robot, points: torch.Tensor, radii: torch.Tensor, v: float, a: float,
                plan: viachain.PlanPath, tolerance: float, dt: float, sim) -> list[dict]:
    """Every via-point of the block where the robot stops (``r = 0``): what the stop costs (s: the
    chain's time minus its time with that via-point blended at half its shorter TCP chord, the
    largest blend that cannot overlap) and the tolerance that blend needs."""
    positions = tcp_positions(robot)
    out = []
    base = float(sim.duration)
    with torch.no_grad():
        chords = (positions(points[1:]) - positions(points[:-1])).norm(dim=-1)
        for i, r in enumerate(radii[:-1].tolist()):
            if r > 0:
                continue
            trial = radii.clone()
            trial[i] = 0.5 * float(torch.minimum(chords[i], chords[i + 1])) * (1.0 - 1e-6)
            other = _simulate(robot, points, trial, v, a, dt)
            need = viachain.deviation(positions, points[0], other, plan)[0]
            out.append({"index": i, "cost_s": round(base - float(other.duration), 4),
                        "blend_m": round(float(trial[i]), DECIMALS),
                        "needs_tolerance_m": round(max(need, tolerance), DECIMALS)})
    return out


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
