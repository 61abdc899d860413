"""How a planned motion is written into the program: the via-points and blend radii of its
generated block, chosen for the shortest time as the controller runs them
(``spidp.shadow.blends``) within a TCP tolerance of the plan.

The block's moves and the planned statement after it are consecutive joint moves, each with its
own trapezoid, blended at the via-points. What makes such a chain slow is the number of moves
(each one accelerates anew, and a short one never reaches its speed) and small blends (the robot
slows down at each via-point; with ``r = 0`` it stops). So the choice is:

1. **Thinning**: from the planned waypoints (start and goal kept), greedily keep the farthest
   waypoint that the last kept one reaches by a straight joint move within ``fraction *
   tolerance`` of the plan (TCP; waypoints tried in order, the first one beyond ends the
   search). Fewer via-points are faster but leave less of the tolerance to the blends.
2. **Corners on the plan**: a blend rounds its corner inside; each via-point is moved (in
   joint space, by the TCP Jacobian) until the rounded corner passes through the planned
   waypoint it stands for (``refine``, blends at their largest), so the executed path follows
   a curved plan with fewer via-points than straight moves need. The via-points written are
   these, not the planned waypoints themselves.
3. **Blend radii**: each via-point starts with the largest radius the controller accepts, half
   the shorter of its two TCP chords (consecutive blends must not overlap). The chain is
   simulated at the control rate and its TCP path compared with the plan; every blend whose
   rounded corner leaves the tolerance (an executed point farther than ``tolerance`` from the
   plan, or a planned point farther than that from the executed path) is halved, until none
   does (below ``R_MIN`` a blend is dropped: a stop).
4. The fractions ``FRACTIONS`` are tried in turn, fewest via-points first, while no chain
   without a stop has been found; the chain with the shortest simulated time wins.

The deviation is the symmetric Hausdorff distance between the executed TCP path (control
cycles) and the plan (its waypoints joined by joint-linear moves, sampled every ``JOINT_STEP``
rad), measured at the TCP of the robot given. Collisions are not checked here: the shadow's
clearance objective samples the executed chain, and ``spidp.emit.viapoints`` certifies it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from spidp.shadow.blends import DT, Chain, Positions, joint_chain

TOLERANCE = 0.003     # m: default largest TCP deviation of the executed path from the plan
R_MIN = 0.001         # m: a smaller blend is not worth writing; the robot stops there instead
JOINT_STEP = 0.01     # rad between samples of the plan's polyline
CHORD_SAMPLES = 16    # samples of a straight joint move tested by thinning
FRACTIONS = (2.0, 1.0, 0.5)
DAMPING = 1e-12       # m^2 added to J J^T in refine's step: a singular Jacobian gives a finite step
REFINE_ROUNDS = 4     # Gauss-Newton rounds that put the rounded corners on the planned waypoints
MAX_ROUNDS = 14
TIE = 1e-6            # s: chains whose times differ by less are equally fast (float noise, not a control cycle)
STRIDE = 2            # every STRIDE-th control cycle of the executed path is compared with the plan


@dataclass
class ViaChain:
    """The written form of one planned motion: which planned waypoints become via-points, and the
    blend radius of every move of the chain (the block's moves, then the planned statement)."""

    kept: list[int]                   # indices into the plan (its first and last waypoint included)
    radii: Tensor                     # (len(kept) - 1,) m; the last is the statement's own radius
    deviation: float                  # m, TCP deviation of the executed chain from the plan
    tolerance: float
    duration: float                   # s, the chain as the controller runs it
    fraction: float = 1.0             # of the tolerance the thinning used
    stops: list[int] = field(default_factory=list)   # via-points (index into the block) where the robot stops
    offsets: Tensor | None = None     # (len(kept), dof) rad the via-points stand off their planned waypoints

    def points(self, q: Tensor) -> Tensor:
        """The chain's points for the plan ``q`` (n, dof): start, via-points, goal."""
        return q[self.kept] if self.offsets is None else q[self.kept] + self.offsets.to(q)

    @property
    def count(self) -> int:
        return len(self.kept) - 2


class PlanPath:
    """The plan's TCP path: its waypoints joined by joint-linear moves, sampled densely."""

    def __init__(self, positions: Positions, q: Tensor, step: float = JOINT_STEP) -> None:
        q = q.detach()
        dq = q[1:] - q[:-1]
        counts = torch.tensor([max(1, math.ceil(s / step)) for s in dq.abs().amax(-1).tolist()], device=q.device)
        # every segment at once: sample j (1..n) of segment i is q[i] + (j / n) (q[i+1] - q[i])
        seg = torch.repeat_interleave(torch.arange(len(counts), device=q.device), counts)
        j = torch.arange(len(seg), device=q.device) - (torch.cumsum(counts, 0) - counts)[seg] + 1
        s = j.to(q.dtype) / counts[seg].to(q.dtype)
        with torch.no_grad():
            self.tcp = positions(torch.cat((q[:1], q[seg] + s[:, None] * dq[seg])))   # (M, 3)
        self.where = torch.cat((q.new_zeros(1), seg.to(q.dtype) + s))   # waypoint index (continuous) of each sample


def polyline_distance(points: Tensor, line: Tensor, chunk: int = 256) -> tuple[Tensor, Tensor]:
    """Distance of every point (N, 3) to the polyline through ``line`` (M, 3), and the index of
    the nearest segment (its first vertex)."""
    if len(line) == 1:
        return (points - line[0]).norm(dim=-1), torch.zeros(len(points), dtype=torch.long, device=points.device)
    a, ab = line[:-1], line[1:] - line[:-1]
    den = (ab * ab).sum(-1).clamp_min(1e-300)
    (ax, ay, az), (bx, by, bz) = a.unbind(-1), ab.unbind(-1)
    dists, index = [], []
    for p in points.split(chunk):
        # per coordinate: the same products and sums as ((p - a) * ab).sum(-1) on (N, M, 3), faster
        px, py, pz = (c[:, None] for c in p.unbind(-1))
        t = ((((px - ax) * bx + (py - ay) * by) + (pz - az) * bz) / den).clamp(0.0, 1.0)
        d = torch.stack((px - (ax + t * bx), py - (ay + t * by), pz - (az + t * bz)), -1).norm(dim=-1)
        best, which = d.min(dim=1)
        dists.append(best)
        index.append(which)
    return torch.cat(dists), torch.cat(index)


def thin(positions: Positions, q: Tensor, plan: PlanPath, tolerance: float, batch: int = 8) -> list[int]:
    """Indices of the waypoints kept (see the module docstring, step 1)."""
    n = len(q)
    kept, i = [0], 0
    s = torch.linspace(0.0, 1.0, CHORD_SAMPLES, dtype=q.dtype, device=q.device)
    with torch.no_grad():
        while i < n - 1:
            reach, j0 = i + 1, i + 2
            while j0 < n:                       # candidates in batches, in order, up to the first one beyond
                cands = torch.arange(j0, min(n, j0 + batch), device=q.device)
                tcp = positions(q[i] + s[None, :, None] * (q[cands] - q[i])[:, None])     # (J, S, 3)
                bad = torch.nonzero(_chord_deviation(tcp, plan, i, cands) > tolerance).flatten()
                if len(bad):
                    if int(bad[0]) > 0:
                        reach = int(cands[int(bad[0]) - 1])
                    break
                reach = int(cands[-1])
                j0 += batch
            kept.append(reach)
            i = reach
    return kept


def _chord_deviation(chords: Tensor, plan: PlanPath, i: int, ends: Tensor) -> Tensor:
    """Hausdorff distance (J,) between each straight move's TCP samples ``chords`` (J, S, 3), from
    waypoint ``i`` to ``ends[j]``, and the plan between the same waypoints."""
    last = float(ends.max())
    sel = (plan.where >= i - 1e-9) & (plan.where <= last + 1e-9)
    part, where = plan.tcp[sel], plan.where[sel]                         # (M, 3)
    inside = where[None, :] <= ends[:, None].to(where) + 1e-9             # (J, M) plan samples of each chord
    # chord samples to the plan's polyline between i and the chord's end
    a, ab = part[:-1], part[1:] - part[:-1]
    seg_in = inside[:, 1:]                                                # (J, M-1) segments that end inside
    t = (((chords[:, :, None] - a[None, None]) * ab[None, None]).sum(-1)
         / (ab * ab).sum(-1).clamp_min(1e-300)).clamp(0.0, 1.0)
    d = (chords[:, :, None] - (a[None, None] + t[..., None] * ab[None, None])).norm(dim=-1)   # (J, S, M-1)
    d = torch.where(seg_in[:, None], d, torch.full_like(d, math.inf))
    off = d.amin(-1).amax(-1) if len(part) > 1 else (chords - part[0]).norm(dim=-1).amax(-1)
    # plan samples to the chord's polyline
    c, cd = chords[:, :-1], chords[:, 1:] - chords[:, :-1]                # (J, S-1, 3)
    t = (((part[None, :, None] - c[:, None]) * cd[:, None]).sum(-1)
         / (cd * cd).sum(-1)[:, None].clamp_min(1e-300)).clamp(0.0, 1.0)
    e = (part[None, :, None] - (c[:, None] + t[..., None] * cd[:, None])).norm(dim=-1).amin(-1)   # (J, M)
    missed = torch.where(inside, e, torch.zeros_like(e)).amax(-1)
    return torch.maximum(off, missed)


def _largest_radii(positions: Positions, points: Tensor) -> Tensor:
    """Half the shorter TCP chord at every interior point: the largest blend that cannot overlap
    its neighbours."""
    tcp = positions(points)
    chords = (tcp[1:] - tcp[:-1]).norm(dim=-1)
    return 0.5 * torch.minimum(chords[:-1], chords[1:]) * (1.0 - 1e-6)


def simulate(positions: Positions, points: Tensor, radii: Tensor, v, a, vmax: Tensor, dt: float = DT) -> Chain:
    """The chain through ``points`` (start first) as the controller runs it."""
    return joint_chain(positions, points[0], points[1:], radii, v, a, vmax, dt)


def _executed_tcp(positions: Positions, start: Tensor, chain: Chain) -> tuple[Tensor, Tensor]:
    """TCP positions of the executed path (every STRIDE-th cycle, the start and the end included)
    and the blend tags of those samples."""
    idx = torch.arange(0, len(chain.path), STRIDE, device=start.device)
    if int(idx[-1]) != len(chain.path) - 1:
        idx = torch.cat((idx, torch.tensor([len(chain.path) - 1], device=start.device)))
    q = torch.cat((start[None], chain.path[idx]))
    tags = torch.cat((torch.zeros(1, chain.blended.shape[1], dtype=torch.bool, device=start.device),
                      chain.blended[idx]))
    return positions(q), tags


def deviation(positions: Positions, start: Tensor, chain: Chain, plan: PlanPath) -> tuple[float, Tensor, Tensor]:
    """The chain's deviation from the plan (m), and per executed sample / per plan sample how far
    it is off, for blaming: (deviation, off (N,), missed (M,), with the executed samples' tags)."""
    tcp, tags = _executed_tcp(positions, start, chain)
    off, _ = polyline_distance(tcp, plan.tcp)
    missed, nearest = polyline_distance(plan.tcp, tcp)
    return max(float(off.max()), float(missed.max())), (off, tags), (missed, nearest, tcp)


def fit_radii(positions: Positions, points: Tensor, plan: PlanPath, v, a, vmax: Tensor, tolerance: float,
              final_r: float = 0.0, start_radii: Tensor | None = None, dt: float = DT) -> tuple[Tensor, Chain, float]:
    """Blend radii for the chain through ``points`` (step 2 of the module docstring): the largest
    that keep it within ``tolerance`` of the plan. Returns the radii (one per move, the last
    ``final_r``), the simulated chain and its deviation (over the tolerance only where the
    straight moves themselves are)."""
    with torch.no_grad():
        live = _largest_radii(positions, points) if len(points) > 2 else points.new_zeros(0)
        if start_radii is not None and len(start_radii) == len(live) + 1:
            live = torch.minimum(live, start_radii[:-1].to(live))
        live = torch.where(live < R_MIN, torch.zeros_like(live), live)
        radii = torch.cat((live, live.new_tensor([final_r])))
        corners = positions(points[1:-1]) if len(points) > 2 else None
        for _ in range(MAX_ROUNDS):
            chain = simulate(positions, points, radii, v, a, vmax, dt)
            dev, (off, tags), (missed, nearest, tcp) = deviation(positions, points[0], chain, plan)
            if dev <= tolerance or not bool((radii[:-1] > 0).any()):
                return radii, chain, dev
            blame = tags[off > tolerance].any(0)
            far = missed > tolerance
            if bool(far.any()):
                seg = nearest[far]
                blame = blame | tags[seg].any(0) | tags[(seg + 1).clamp_max(len(tags) - 1)].any(0)
                untagged = ~(tags[seg].any(-1) | tags[(seg + 1).clamp_max(len(tags) - 1)].any(-1))
                if bool(untagged.any()) and corners is not None:     # a corner cut where no blend is superposed
                    lost = plan.tcp[far][untagged]
                    near = (lost[:, None] - corners[None]).norm(dim=-1)
                    near = torch.where(radii[None, :-1] > 0, near, torch.full_like(near, math.inf))
                    blame[near.argmin(-1).unique()] = True
            blame[-1] = False                 # the statement's own radius is the program's, never changed
            blame = blame & (radii > 0)
            if not bool(blame.any()):
                return radii, chain, dev
            radii = torch.where(blame, radii / 2, radii)
            radii = torch.where(blame & (radii < R_MIN), torch.zeros_like(radii), radii)
        chain = simulate(positions, points, radii, v, a, vmax, dt)
        return radii, chain, deviation(positions, points[0], chain, plan)[0]


def _jacobian(positions: Positions, q: Tensor, eps: float = 1e-6) -> Tensor:
    """d(TCP position)/dq (..., 3, dof) by forward differences (any robot ``positions`` stands for)."""
    base = positions(q)
    step = torch.eye(q.shape[-1], dtype=q.dtype, device=q.device) * eps
    moved = positions(q[..., None, :] + step)                         # (..., dof, 3)
    return ((moved - base[..., None, :]) / eps).transpose(-1, -2)


def refine(positions: Positions, q: Tensor, kept: list[int], v, a, vmax: Tensor, final_r: float = 0.0,
           dt: float = DT, rounds: int = REFINE_ROUNDS) -> Tensor:
    """Offsets (len(kept), dof) of the via-points from their planned waypoints such that the
    chain, blended at its largest radii, passes through those waypoints' TCP positions (step 2
    of the module docstring): per round, each via-point moves by the TCP Jacobian's least-squares
    step from the executed path's nearest point to its waypoint."""
    with torch.no_grad():
        base = q[kept]
        offsets = torch.zeros_like(base)
        if len(kept) < 3:
            return offsets
        goal = positions(base[1:-1])                                      # (m, 3)
        for _ in range(rounds):
            points = base + offsets
            radii = torch.cat((_largest_radii(positions, points), points.new_tensor([final_r])))
            sim = simulate(positions, points, radii, v, a, vmax, dt)
            tcp = positions(torch.cat((points[:1], sim.path)))
            nearest = tcp[(goal[:, None] - tcp[None]).norm(dim=-1).argmin(-1)]
            err = goal - nearest
            if not bool(err.any()):
                break       # no threshold here: a round skipped must change nothing (a near-converged one can)
            offsets[1:-1] += _least_norm_step(_jacobian(positions, points[1:-1]), err)
        return offsets


def _least_norm_step(jac: Tensor, err: Tensor) -> Tensor:
    """The joint step (m, dof) of least norm that moves the TCP by ``err`` (m, 3) to first order:
    J^T (J J^T + DAMPING I)^-1 err (the damping only matters at a singular J). Not
    ``torch.linalg.lstsq``: its CPU default (MKL's gelsy) gave solutions that differ in the last
    bit for the same input depending on where its buffers lie in memory, and the rounds above
    amplify that into different via-points run to run; this solve gives the same bits."""
    jjt = jac @ jac.mT + DAMPING * torch.eye(jac.shape[-2], dtype=jac.dtype, device=jac.device)
    return (jac.mT @ torch.linalg.solve(jjt, err.unsqueeze(-1))).squeeze(-1)


def choose(positions: Positions, q: Tensor, v, a, vmax: Tensor, tolerance: float = TOLERANCE,
           final_r: float = 0.0, dt: float = DT, fractions=FRACTIONS, plan: PlanPath | None = None) -> ViaChain:
    """The via-chain of the plan ``q`` (n, dof) with the shortest simulated time within
    ``tolerance`` (see the module docstring). When no thinning meets the tolerance with its
    blends, every planned waypoint is kept."""
    if tolerance <= 0:
        raise ValueError("tolerance must be positive")
    q = q.detach()
    plan = plan or PlanPath(positions, q)
    best: ViaChain | None = None
    tried: set[tuple[int, ...]] = set()
    for f in fractions:
        if best is not None and not best.stops:
            break                             # a chain without stops: fewer via-points are faster
        kept = thin(positions, q, plan, f * tolerance)
        if tuple(kept) in tried:
            continue
        tried.add(tuple(kept))
        offsets = refine(positions, q, kept, v, a, vmax, final_r, dt)
        radii, chain, dev = fit_radii(positions, q[kept] + offsets, plan, v, a, vmax, tolerance, final_r, dt=dt)
        if dev > tolerance * (1 + 1e-6):
            continue
        cand = ViaChain(kept, radii, dev, tolerance, float(chain.duration), f, _stops(radii), offsets)
        if best is None or cand.duration < best.duration - TIE:
            best = cand
    if best is None:
        kept = list(range(len(q)))
        radii, chain, dev = fit_radii(positions, q, plan, v, a, vmax, tolerance, final_r, dt=dt)
        best = ViaChain(kept, radii, dev, tolerance, float(chain.duration), 0.0, _stops(radii), torch.zeros_like(q))
    return best


def _stops(radii: Tensor) -> list[int]:
    return [i for i, r in enumerate(radii[:-1].tolist()) if r <= 0.0]
