"""DGPMP2-ND: batched Gauss-Newton trajectory optimization on a factor graph, differentiable.

Each iteration linearizes all factors at the current trajectory, solves the block-tridiagonal
system ``(K^-1 + H^T W H) dtheta = -(K^-1 (theta - mu) + H^T W h)`` (here the GP prior, start and
goal priors form ``K^-1``) and steps ``theta += r * dtheta`` per problem. Problems are batched:
they are grouped by (waypoint count, attachment) and each group is one batched solve; inside a
group every problem keeps its own step rate, stopping state and scene (SDF queries are grouped by
SDF object). Two gradient modes: ``unrolled`` (autograd through every iteration) and ``implicit``
(no-grad iterations, then one adjoint solve at the solution through the optimality residual).
The collision hinge acts on the waypoints and on GP-interpolated states between them, as many per
interval as keep every sphere's motion between checked states within ``interp_step``
(``_choose_states``); those couple only neighbouring waypoints, so the system stays
block-tridiagonal.
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError, InfeasibleError
from .blocktri import _BlockTriSolve, damp, factor, solve
from .factors import NormalEquations, collision_normal, gp_interpolation, gp_matrices, gp_prior_error, \
    gp_speed_bound, limit_error, pose_error
from .lie import so3_log

__all__ = ["PlanProblem", "PlannerConfig", "PlanResult", "plan", "cpu_threads"]


@dataclass
class PlanProblem:
    """One motion to plan. Exactly one of ``goal_q`` / ``goal_pose`` (TCP, base frame) is given."""

    start: Tensor
    goal_q: Tensor | None = None
    goal_pose: Tensor | None = None
    duration: float = 2.0
    n_waypoints: int = 32
    sdf: object | None = None           # spidp.planner.sdf.SDF (anything with .query(points, ...))
    attachment: object | None = None    # spidp.planner.robot.Attachment
    demo: Tensor | None = None          # (M, 4, 4) or (M, 7) TCP poses, resampled to the waypoints
    init: Tensor | None = None          # (n, 2 dof) warm start
    obstacle_poses: dict | None = None  # {movable obstacle name: (4, 4)} passed to sdf.query


@dataclass
class PlannerConfig:
    """Factor weights (as standard deviations), step schedule and stopping rules.

    Defaults follow the paper where it gives values (patience 25, 5 % relative decrease over 25
    iterations) except two, measured on the 60-problem benchmark (docs/planner.md): ``r0 = 1.0``
    (the paper: 0.3) and the extra ``free_window = 5`` stop; ``PlannerConfig.paper()`` gives the
    paper's rules. ``decay`` multiplies r once per collision-free iteration. The paper's "factor 0.1"
    is read as a 10 % decrease (decay = 0.9): multiplying by 0.1 would freeze the trajectory two
    iterations after it first becomes collision-free, before the smoothness terms have acted.
    """

    qc: float = 1.0                 # GP power spectral density (per joint, rad^2/s^3)
    sigma_start: float = 1e-4
    sigma_goal: float = 1e-4        # joint goal (rad) and goal velocity (rad/s)
    sigma_goal_pose: float = 1e-4   # pose goal: position (m) and log-map rotation (rad)
    sigma_obs: float = 0.01         # collision hinge (m)
    sigma_limit: float = 1e-3       # joint position / velocity limits
    sigma_demo: float = 0.05        # demonstration prior (m, rad)
    epsilon: float = 0.03           # safety distance of the collision hinge (m)
    interpolate: bool = True        # collision hinge also on GP-interpolated states between waypoints
    interp_step: float | None = None  # bound on any sphere centre's path between checked states (m);
    # None: epsilon. Intervals get as many interpolated states as that takes (docs/planner.md)
    interp_max: int = 64            # most interpolated states per interval (PlanResult.check_spacing
    # reports the spacing reached, above interp_step only when this cap was hit)
    interp_from_start: bool = False  # False: the waypoints only until the stopping rules stop every
    # problem, then the interpolated states are checked and the problems where they matter go on
    # with them (docs/planner.md, "Phases"); True: interpolated states in every iteration
    velocity_limits: bool = True
    r0: float = 1.0                 # paper: 0.3 (needs ~3x the iterations, same success)
    schedule_margin: float = 0.0    # r is held while some sphere's SDF clearance is below this (m).
    # The paper holds r while the hinge error (clearance < epsilon) is positive; spheres near the
    # mounting surface (e.g. the shoulder over the table) sit in the epsilon band in every
    # configuration, so that rule never lets r decay. Set to cfg.epsilon for the paper's rule.
    decay: float = 0.9
    r_min: float = 0.0
    patience: int = 25
    rel_window: int | None = None   # iterations over which the rel_tol decrease is measured (None: patience)
    free_window: int | None = 5     # also stop when collision-free (SDF clearance > 0) and the total
    # error fell less than rel_tol over this many iterations (None: off, the paper's rules only)
    rel_tol: float = 0.05
    j_max: int = 100
    step_tol: float = 1e-4          # stop: full GN step max |dtheta| < step_tol ("converged"), or
                                    # max |r dtheta| < step_tol without collision error
    check_every: int | None = None  # stopping is checked (one host sync) every k iterations; None:
    # every iteration on CPU (a "sync" there costs nothing, and stopped problems would otherwise
    # run up to k-1 wasted iterations), every 5 on an accelerator
    damping: float = 1e-6
    damping_mode: str = "identity"  # or "diag"
    grad_mode: str = "implicit"     # or "unrolled"
    sdf_method: str | None = None   # passed to SDF.query when set
    ik_random_seeds: int = 16
    cpu_threads: int | None = 1     # intra-op threads while planning on CPU (None: leave as is).
    # The solver's ops are tiny; measured here, thread wake-ups made one 12x12 cholesky_ex
    # take 2-14 ms with 2 threads against 2 us with one.

    @classmethod
    def paper(cls, **changes) -> "PlannerConfig":
        """The paper's step schedule and stopping rules: r0 = 0.3, no ``free_window`` stop."""
        return cls(**{"r0": 0.3, "free_window": None, **changes})


@dataclass
class PlanResult:
    q: Tensor
    qd: Tensor
    errors: dict[str, float]
    min_clearance: float            # SDF distance minus sphere radius, minimum over the trajectory
    collision_free: bool            # by the planner's SDF; use checker.check_trajectory for exact
    goal_error: dict[str, float]    # {"position": m, "rotation": rad} or {"joint": rad}
    iterations: int
    stop_reason: str
    converged: bool
    final_step: float = 0.0         # max |dtheta| (full GN step) at the last iteration: distance
                                    # from stationarity, which bounds how exact implicit gradients are
    check_spacing: float = 0.0      # bound (m) on the path of any sphere centre that can come within
    # epsilon of an obstacle between consecutive checked states (waypoints and interpolated states)
    # of the result's GP mean; <= interp_step (default epsilon) unless interpolation is off or capped


@dataclass
class _Batch:
    """The tensors of one group of problems with the same waypoint count and attachment."""

    idx: list[int]
    t: int
    start: Tensor          # (B, dof)
    goal_q: Tensor         # (B, dof)  joint goal target (or IK solution for pose goals)
    has_goal_q: Tensor     # (B,)
    goal_pose: Tensor      # (B, 4, 4)
    has_pose: Tensor       # (B,)
    demo: Tensor           # (B, T, 4, 4)
    has_demo: Tensor       # (B,)
    phi: Tensor            # (B, 1, n, n)
    qinv: Tensor           # (B, 1, n, n)
    dt: Tensor             # (B,) time between waypoints
    sdf_groups: list[tuple[object, dict | None, list[int]]]
    has_sdf: Tensor        # (B,)
    attachment: object | None
    moving: Tensor         # (S,) 1 for spheres some joint moves; base-fixed ones are left out
    init: Tensor           # (B, T, n)
    sphere_layout: tuple[Tensor, Tensor, Tensor] = ()  # (frame index, local centre, radius) per sphere
    joint_mask: Tensor | None = None  # (S, dof) 1 where joint j moves sphere s
    lever: Tensor | None = None       # (S, dof) bound on sphere s's distance from joint axis j
    warm: Tensor | None = None        # (B,) bool: the problem has an ``init`` (warm start)
    inputs: list[Tensor] = field(default_factory=list)   # tensors that require grad


def plan(robot, problems: list, config: PlannerConfig | None = None) -> list[PlanResult]:
    """Plan every problem in one batched solve per (waypoint count, attachment) group."""
    config = config or PlannerConfig()
    if config.grad_mode not in ("implicit", "unrolled"):
        raise ConfigError(f"unknown planner grad_mode {config.grad_mode!r} (expected 'implicit' or 'unrolled')")
    if not problems:
        return []
    groups: dict[tuple[int, int], list[int]] = {}
    for i, p in enumerate(problems):
        _validate(robot, p, i)
        groups.setdefault((p.n_waypoints, id(p.attachment)), []).append(i)
    results: list[PlanResult | None] = [None] * len(problems)
    ref = problems[0].start
    robot = _robot_like(robot, ref.device, ref.dtype if ref.dtype.is_floating_point else torch.float64)
    with _cpu_threads(config.cpu_threads if problems[0].start.device.type == "cpu" else None):
        for idx in groups.values():
            batch = _prepare(robot, [problems[i] for i in idx], idx, config)
            for i, res in zip(idx, _solve(robot, batch, config)):
                results[i] = res
    return results  # type: ignore[return-value]


@contextmanager
def _cpu_threads(n: int | None):
    """Temporarily set torch's intra-op thread count (restored even on errors).

    ``plan`` runs its iterations inside this; a backward pass through plans runs outside ``plan``,
    so wrap it as well (``with cpu_threads(config.cpu_threads): loss.backward()``): measured on
    the 2-core machine, the batch-16 unrolled fwd+bwd took 3.4-7.3 s with torch's default two
    threads in the backward and 0.37 s with one.
    """
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


cpu_threads = _cpu_threads


# ------------------------------------------------------------------------------------- setup
def _robot_like(robot, device, dtype):
    """``robot`` on device/dtype; the same object when it already is (Robot.to always copies)."""
    ref = robot.tcp_offset
    if ref.device == torch.device(device) and ref.dtype == dtype:
        return robot
    return robot.to(device=device, dtype=dtype)


def _validate(robot, p, i: int) -> None:
    where = f"planning problem {i}"
    if p.start.shape[-1:] != (robot.dof,) or p.start.ndim != 1:
        raise ConfigError(f"{where}: start must have shape ({robot.dof},), got {tuple(p.start.shape)}")
    if (p.goal_q is None) == (p.goal_pose is None):
        raise ConfigError(f"{where}: give exactly one of goal_q and goal_pose")
    if p.goal_q is not None and tuple(p.goal_q.shape) != (robot.dof,):
        raise ConfigError(f"{where}: goal_q must have shape ({robot.dof},), got {tuple(p.goal_q.shape)}")
    if p.goal_pose is not None and tuple(p.goal_pose.shape) != (4, 4):
        raise ConfigError(f"{where}: goal_pose must be a 4x4 matrix, got {tuple(p.goal_pose.shape)}")
    if p.n_waypoints < 2:
        raise ConfigError(f"{where}: n_waypoints must be at least 2, got {p.n_waypoints}")
    if not p.duration > 0:
        raise ConfigError(f"{where}: duration must be positive, got {p.duration}")
    if p.init is not None and tuple(p.init.shape) != (p.n_waypoints, 2 * robot.dof):
        raise ConfigError(f"{where}: init must have shape ({p.n_waypoints}, {2 * robot.dof}), "
                          f"got {tuple(p.init.shape)}")


def _prepare(robot, probs: list, idx: list[int], cfg: PlannerConfig) -> _Batch:
    ref = probs[0].start
    dtype = ref.dtype if ref.dtype.is_floating_point else torch.float64
    dev = ref.device
    robot = _robot_like(robot, dev, dtype)
    b, t, d = len(probs), probs[0].n_waypoints, robot.dof
    start = torch.stack([p.start.to(dtype) for p in probs])
    eye4 = torch.eye(4, dtype=dtype, device=dev)
    goal_pose = torch.stack([p.goal_pose.to(dtype) if p.goal_pose is not None else eye4 for p in probs])
    has_pose = torch.tensor([p.goal_pose is not None for p in probs], dtype=dtype, device=dev)
    goal_q = torch.stack([p.goal_q.to(dtype) if p.goal_q is not None else p.start.to(dtype).detach()
                          for p in probs])
    if bool(has_pose.any()):
        goal_q = torch.where(has_pose[:, None] > 0, _solve_ik(robot, probs, idx, goal_pose, start, cfg), goal_q)
    demo = torch.stack([_demo_poses(p, t, dtype, dev) if p.demo is not None else eye4.expand(t, 4, 4)
                        for p in probs])
    has_demo = torch.tensor([p.demo is not None for p in probs], dtype=dtype, device=dev)
    dt = torch.tensor([p.duration / (t - 1) for p in probs], dtype=dtype, device=dev)
    phi, qinv = gp_matrices(dt, torch.full((d,), cfg.qc, dtype=dtype, device=dev))
    sdf_groups: dict[tuple[int, int], tuple[object, dict | None, list[int]]] = {}
    for k, p in enumerate(probs):
        if p.sdf is not None:
            sdf_groups.setdefault((id(p.sdf), id(p.obstacle_poses)), (p.sdf, p.obstacle_poses, []))[2].append(k)
    has_sdf = torch.tensor([p.sdf is not None for p in probs], dtype=dtype, device=dev)
    # The GP posterior mean between rest states: a straight joint-space line timed by a cubic.
    s = torch.linspace(0.0, 1.0, t, dtype=dtype, device=dev)[None, :, None]
    delta = (goal_q - start)[:, None]
    q_line = start[:, None] + (3 * s**2 - 2 * s**3) * delta
    qd_line = (6 * (s - s**2)) * delta / (dt[:, None, None] * (t - 1))
    line = torch.cat((q_line, qd_line), -1)
    init = torch.stack([p.init.to(line) if p.init is not None else line[k] for k, p in enumerate(probs)])
    inputs = [x for p in probs for x in (p.start, p.goal_q, p.goal_pose, p.demo) if x is not None and x.requires_grad]
    inputs += [v for p in probs if p.obstacle_poses for v in p.obstacle_poses.values() if v.requires_grad]
    batch = _Batch(idx, t, start, goal_q, has_pose.new_tensor([p.goal_q is not None for p in probs]), goal_pose,
                   has_pose, demo, has_demo, phi[:, None], qinv[:, None], dt, list(sdf_groups.values()), has_sdf,
                   probs[0].attachment, _moving_spheres(robot, probs[0].attachment, start), init, inputs=inputs)
    idx_s, local_s, radii_s = robot._all_spheres(batch.attachment, start)
    batch.sphere_layout = (idx_s, local_s, radii_s)
    batch.warm = torch.tensor([p.init is not None for p in probs], device=dev)
    batch.joint_mask = (torch.arange(robot.dof, device=dev)[None, :] <= idx_s[:, None]).to(dtype)
    batch.lever = _lever_bounds(robot, batch.attachment, batch.sphere_layout, start)
    _check_endpoints(robot, batch, cfg)
    return batch


def _lever_bounds(robot, attachment, layout: tuple[Tensor, Tensor, Tensor], like: Tensor) -> Tensor:
    """(S, dof): a bound, over all configurations, on the distance of sphere s's centre from the
    axis of joint j (0 where j does not move s), so a joint step dq_j moves it at most R_sj |dq_j|.

    Between frames the chain is rigid: |o_{m+1} - o_m| and the distance of o_{j+1} from axis j
    are the same in every configuration, so for a sphere on frame k > j the triangle inequality
    gives dist(axis_j, o_{j+1}) + sum_{j<m<k} |o_{m+1} - o_m| + |c - o_k|; on frame k = j the
    distance is exact (one FK at q = 0 gives all these constants). Cached on the robot.
    """
    cache = robot.__dict__.setdefault("_dgpmp2_lever", [])   # [(attachment, device, dtype, bounds)]
    for att, dev, dtype, bounds in cache:
        if att is attachment and dev == like.device and dtype == like.dtype:
            return bounds
    idx, local, _ = layout
    dof = robot.dof
    with torch.no_grad():
        frames = robot.fk(like.new_zeros(dof).detach())               # (dof+1, 4, 4)
        z, o = _axes_origins(robot, frames)                           # (dof, 3)
        origin = frames[:, :3, 3]                                     # o_0 .. o_{dof-1}, TCP
        seg = (origin[1:] - origin[:-1]).norm(dim=-1)                 # (dof,)
        off_axis = _cross(z, origin[1:] - o).norm(dim=-1)             # o_{j+1} from axis j
        c = robot._place(frames, idx, local)                          # (S, 3)
        k = idx.clamp_min(0)
        own = (c - origin[k]).norm(dim=-1)
        cum = torch.cat((seg.new_zeros(1), seg.cumsum(0)))
        j = torch.arange(dof, device=like.device)
        far = off_axis[None, :] + (cum[k][:, None] - cum[j + 1][None, :]) + own[:, None]
        kj = k.clamp_max(dof - 1)
        same = _cross(z[kj], c - o[kj]).norm(dim=-1)
        lever = torch.where(j[None] < k[:, None], far, torch.where(j[None] == k[:, None], same[:, None], 0.0))
        lever = lever * (idx >= 0).to(lever.dtype)[:, None]
    cache[:] = cache[-7:] + [(attachment, like.device, like.dtype, lever)]
    return lever


def _moving_spheres(robot, attachment, like: Tensor) -> Tensor:
    """Mask of spheres that can move: base-fixed spheres touch the mounting surface in every plan
    and no plan can change that (the exact checker ignores the same ones)."""
    from .checker import fixed_spheres
    cache = robot.__dict__.setdefault("_dgpmp2_moving", [])   # [(attachment, device, dtype, mask)]
    for att, dev, dtype, mask in cache:
        if att is attachment and dev == like.device and dtype == like.dtype:
            return mask
    n = robot.spheres(like[:1], attachment)[1].shape[0]
    mask = torch.ones(n, dtype=like.dtype, device=like.device)
    fixed = torch.as_tensor(fixed_spheres(robot, attachment), dtype=torch.long)
    mask[fixed.to(like.device)] = 0.0
    cache[:] = cache[-7:] + [(attachment, like.device, like.dtype, mask)]
    return mask


def _demo_poses(p, t: int, dtype, dev) -> Tensor:
    from .demo import as_poses, resample_poses  # local import keeps the solver importable alone
    return resample_poses(as_poses(p.demo.to(device=dev, dtype=dtype)), t)


def _solve_ik(robot, probs, idx, goal_pose: Tensor, start: Tensor, cfg: PlannerConfig) -> Tensor:
    """Joint goal seeds for pose goals (detached: only the pose factor carries the gradient)."""
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        q, ok = robot.inverse_kinematics(goal_pose.detach(), start.detach(), max_iters=100)
        if not bool(ok.all()) and cfg.ik_random_seeds > 0:  # retry only the failures, from random seeds
            bad = (~ok).nonzero().flatten()
            q2, ok2 = robot.inverse_kinematics(goal_pose.detach()[bad], start.detach()[bad],
                                               n_random_seeds=cfg.ik_random_seeds, generator=gen)
            q, ok = q.index_copy(0, bad, q2), ok.index_copy(0, bad, ok2)
    for k, p in enumerate(probs):
        if p.goal_pose is not None and not bool(ok[k]):
            err = (robot.tcp_pose(q[k])[:3, 3] - goal_pose[k, :3, 3]).norm().item()
            raise InfeasibleError(f"planning problem {idx[k]}: the goal pose is unreachable "
                                  f"(inverse kinematics ends {err * 1000:.1f} mm away)",
                                  notes=[f"goal position {goal_pose[k, :3, 3].tolist()} (base frame, m)"])
    return q


def _sphere_clearance(robot, batch: _Batch, q: Tensor, cfg: PlannerConfig) -> tuple[Tensor, Tensor]:
    """SDF distance minus radius (B, T', S) for q (B, T', dof); +inf where a problem has no SDF."""
    centers, radii = robot.spheres(q, batch.attachment)
    dist = torch.full(centers.shape[:-1], math.inf, dtype=q.dtype, device=q.device)
    for sdf, poses, members in batch.sdf_groups:
        m = torch.tensor(members, device=q.device)
        dd, _ = _query(sdf, centers[m], poses, cfg)
        dist = dist.index_copy(0, m, dd)
    return torch.where(batch.moving > 0, dist - radii, math.inf), radii


def _check_endpoints(robot, batch: _Batch, cfg: PlannerConfig) -> None:
    if not batch.sdf_groups:
        return
    with torch.no_grad():
        both, _ = _sphere_clearance(robot, batch, torch.stack((batch.start, batch.goal_q), 1), cfg)
        for which, (name, q) in enumerate((("start", batch.start), ("goal", batch.goal_q))):
            clear = both[:, which]
            worst = clear.flatten(1).amin(1)
            for k in (worst < 0).nonzero().flatten().tolist():
                s = int(clear[k].flatten().argmin())
                link = (robot.sphere_link_names[s] if s < robot.n_spheres
                        else f"attachment '{getattr(batch.attachment, 'name', '?')}'")
                raise InfeasibleError(
                    f"planning problem {batch.idx[k]}: the {name} configuration is in collision "
                    f"(sphere {s} on {link} is {-worst[k].item() * 1000:.1f} mm inside an obstacle)",
                    notes=[f"{name} q = {[round(v, 4) for v in q[k].tolist()]}"])


def _query(sdf, points: Tensor, poses: dict | None, cfg: PlannerConfig) -> tuple[Tensor, Tensor]:
    kw = {}
    if cfg.sdf_method is not None:
        kw["method"] = cfg.sdf_method
    if poses:
        kw["obstacle_poses"] = poses
    return sdf.query(points, **kw)


# ------------------------------------------------------------------------------------- factors
def _cross(a: Tensor, b: Tensor) -> Tensor:
    return torch.linalg.cross(*torch.broadcast_tensors(a, b), dim=-1)


def _axes_origins(robot, frames: Tensor) -> tuple[Tensor, Tensor]:
    """Joint axes z_j and origins o_j in the base frame (..., dof, 3) from ``robot.fk`` frames."""
    return robot._axes_origins(frames)


class _Support(NamedTuple):
    """What choosing interpolated states needs from a linearization's waypoints (detached): the
    configurations (B, T, dof), clearances (B, T, S; +inf where not checked), the sphere centres
    (B, T, S, 3) and the joint axes and origins (B, T, dof, 3), from which ``_axis_distances``
    gives the centres' distances from the axes when states are chosen."""

    q: Tensor
    gap: Tensor
    centers: Tensor
    z: Tensor
    o: Tensor


class _Interp(NamedTuple):
    """Interpolated states of one linearization and the (state, sphere) pairs evaluated on them."""

    interval: Tensor   # (P,) flat interval index b (T-1) + i of each state
    prob: Tensor       # (P,) its problem
    coef: Tensor       # (P, 4) gp_interpolation: q(tau) from [q_i, qd_i, q_{i+1}, qd_{i+1}]
    share: Tensor      # (P,) 1 / (K + 1), the state's share of its interval (factor weight)
    state: Tensor      # (N,) the state of each pair
    sphere: Tensor     # (N,) its sphere

    def q(self, theta: Tensor) -> Tensor:
        d = theta.shape[-1] // 2
        pairs = torch.cat((theta[:, :-1], theta[:, 1:]), -1).flatten(0, 1)[self.interval]   # (P, 2n)
        return (self.coef[:, :, None] * pairs.reshape(-1, 4, d)).sum(1)

    def only(self, keep: Tensor) -> "_Interp":
        """The pairs ``keep`` (indices) and just the states they use."""
        rows, state = torch.unique(self.state[keep], return_inverse=True)
        return _Interp(self.interval[rows], self.prob[rows], self.coef[rows], self.share[rows], state,
                       self.sphere[keep])


class _Linearization(NamedTuple):
    ne: NormalEquations
    coll: Tensor        # (B,) hinge sum over waypoints and interpolated states
    clearance: Tensor   # (B,) smallest SDF clearance over the evaluated (state, sphere) pairs
    spacing: Tensor     # (B,) check spacing (``_choose_states``)
    support: _Support | None


def _linearize(robot, batch: _Batch, theta: Tensor, cfg: PlannerConfig, keep_residuals: bool = False,
               prior: _Support | None = None, prune: bool = True, interp_on: Tensor | None = None) -> _Linearization:
    """All factors at ``theta``; interpolated collision states only for the problems ``interp_on``
    (B,) (None: all, and the spacing is computed; otherwise it is 0 where a problem has none).

    The interpolated collision states are chosen from the waypoints' clearances. Without
    ``prior`` those are this linearization's own (one FK and SDF pass for the waypoints, then one
    for the interpolated states). With ``prior`` (the previous iterate's ``support``) they are the
    prior's, lowered by how far the step from ``prior.q`` can have moved every sphere, so both go
    through one FK and one SDF pass; the choice is as safe either way (``_choose_states``). With
    ``prune`` the same lowered clearances also skip the SDF lookup of waypoint spheres whose hinge
    they prove inactive (their rows are zero either way; their clearance is then the bound).
    """
    b, t, n = theta.shape
    d = n // 2
    q = theta[..., :d]
    ne = NormalEquations(b, t, d, theta, keep_residuals=keep_residuals)
    ne.add_gp(gp_prior_error(theta, batch.phi), batch.phi, batch.qinv)
    zeros = batch.start.new_zeros(b, d)
    ones = theta.new_ones(b, 1, n)
    w_start = ones / cfg.sigma_start**2
    ne.add_diag_factor("start", theta[:, :1] - torch.cat((batch.start, zeros), -1)[:, None], ones, w_start, at=0)
    w_goal = torch.cat((batch.has_goal_q[:, None].expand(b, d), theta.new_ones(b, d)), -1)[:, None] / cfg.sigma_goal**2
    ne.add_diag_factor("goal", theta[:, -1:] - torch.cat((batch.goal_q, zeros), -1)[:, None], ones, w_goal, at=-1)
    if bool(batch.has_pose.any()):
        pose, jac = robot.tcp_jacobian(q[:, -1])
        e, je = pose_error(pose, jac, batch.goal_pose)
        w = (batch.has_pose / cfg.sigma_goal_pose**2)[:, None, None].expand(b, 1, 6)
        ne.add_q_factor("goal_pose", e[:, None], je[:, None], w, at=-1)
    lo, hi = robot.lower.to(theta), robot.upper.to(theta)
    if cfg.velocity_limits:
        vmax = robot.max_velocity.to(theta)
        lo, hi = torch.cat((lo, -vmax)), torch.cat((hi, vmax))
    else:
        lo, hi = torch.cat((lo, theta.new_full((d,), -math.inf))), torch.cat((hi, theta.new_full((d,), math.inf)))
    h, jd = limit_error(theta, lo, hi)
    ne.add_diag_factor("limits", h, jd, torch.full_like(h, 1.0 / cfg.sigma_limit**2))
    coll = theta.new_zeros(b)
    clearance = theta.new_full((b,), math.inf)
    spacing = theta.new_zeros(b)
    frames = support = None
    if batch.sdf_groups:
        interp = found = lower = near = None
        choose = interp_on is None or bool(interp_on.any())
        if prior is not None:
            lower = _lowered(batch, theta.detach(), prior)
            if choose:
                interp, spacing = _states_for(batch, theta.detach(), lower, prior, cfg, interp_on)
                interp, found = _active_only(robot, batch, theta, interp, cfg)
            near = lower < cfg.epsilon if prune else None
        frames, sup, pair = _geometry(robot, batch, q, theta, interp, cfg, near)
        coll, clearance, support = _support_collision(batch, q, sup, ne, cfg, near, lower)
        if prior is None and choose:
            interp, spacing = _states_for(batch, theta.detach(), support.gap, support, cfg, interp_on)
            interp, found = _active_only(robot, batch, theta, interp, cfg)
            pair = _geometry(robot, batch, None, theta, interp, cfg)[2] if interp is not None else None
        if interp is not None:
            found_here = _interp_collision(batch, interp, pair, ne, cfg)
            found = found or found_here
        if found is not None:
            coll, clearance = coll + found[0], torch.minimum(clearance, found[1])
    if bool(batch.has_demo.any()):
        if frames is None:
            pose, jac = robot.tcp_jacobian(q)
        else:  # reuse the frames of the collision factor
            pose = frames[..., -1, :, :]
            z, o = _axes_origins(robot, frames)
            jac = torch.cat((_cross(z, pose[..., None, :3, 3] - o), z), -1).mT
        e, je = pose_error(pose, jac, batch.demo)
        w = (batch.has_demo / cfg.sigma_demo**2)[:, None, None].expand(b, t, 6)
        ne.add_q_factor("demo", e, je, w)
    return _Linearization(ne, coll, clearance, spacing, support)


def _geometry(robot, batch: _Batch, q: Tensor | None, theta: Tensor, interp: _Interp | None, cfg: PlannerConfig,
              near: Tensor | None = None):
    """One FK and one SDF lookup per SDF group for the waypoints ``q`` (B, T, dof; all spheres,
    or only where ``near`` (B, T, S) is set: elsewhere distance 1e3, no gradient) and the
    (state, sphere) pairs of ``interp``; either may be None.

    Returns the waypoint frames, the waypoints' [axes, origins, centres, distances, SDF gradients]
    (B, T, ...) and for the interpolated states [axes, origins] (P, dof, 3) and the pairs'
    [centre, distance, SDF gradient] (N, ...), None for a part not asked for.
    """
    b, t = theta.shape[:2]
    dev = theta.device
    idx, local, _ = batch.sphere_layout
    parts = ([q.flatten(0, 1)] if q is not None else []) + ([interp.q(theta)] if interp is not None else [])
    every = robot.fk(torch.cat(parts) if len(parts) > 1 else parts[0])
    z_all, o_all = _axes_origins(robot, every)
    n_sup = b * t if q is not None else 0
    frames = sup = pair = picked = None
    points, owners = [], []
    if q is not None:
        frames = every[:n_sup].reshape(b, t, *every.shape[1:])
        centers = robot._place(frames, idx, local)                              # (B, T, S, 3)
        sup = [z_all[:n_sup].reshape(b, t, -1, 3), o_all[:n_sup].reshape(b, t, -1, 3), centers]
        flat = centers.reshape(-1, 3)
        owner = lambda: torch.arange(b, device=dev).repeat_interleave(t * centers.shape[2])  # noqa: E731
        if near is not None:
            picked = near.flatten().nonzero().flatten()
            flat, owner = flat[picked], (lambda: picked // (t * centers.shape[2]))        # noqa: E731
        points.append(flat)
        owners.append(owner)
    if interp is not None:
        # each pair's sphere placed by its own frame (a pair's sphere always moves: frame >= 0)
        frame = every[n_sup:][interp.state, idx[interp.sphere]]                 # (N, 4, 4)
        centre = (frame[:, :3, :3] @ local[interp.sphere][:, :, None]).squeeze(-1) + frame[:, :3, 3]
        pair = [z_all[n_sup:], o_all[n_sup:], centre]
        points.append(centre)
        owners.append(lambda: interp.prob[interp.state])
    pts = torch.cat(points) if len(points) > 1 else points[0]
    dist = pts.new_full(pts.shape[:-1], 1e3)
    grad = torch.zeros_like(pts)
    for sdf, poses, members in batch.sdf_groups:
        if len(members) == b:
            dist, grad = _query(sdf, pts, poses, cfg)
            continue
        who = torch.cat([f() for f in owners])
        m = torch.isin(who, torch.tensor(members, device=dev)).nonzero().flatten()
        dd, gg = _query(sdf, pts[m], poses, cfg)
        dist, grad = dist.index_copy(0, m, dd), grad.index_copy(0, m, gg)
    dist_s, grad_s = dist[:points[0].shape[0]], grad[:points[0].shape[0]]
    if sup is not None:
        if picked is not None:
            dist_s = centers.new_full(centers.shape[:-1], 1e3).flatten().index_copy(0, picked, dist_s)
            grad_s = torch.zeros_like(centers).reshape(-1, 3).index_copy(0, picked, grad_s)
        sup += [dist_s.reshape(centers.shape[:-1]), grad_s.reshape(centers.shape)]
    if pair is not None:
        n = centre.shape[0]
        pair += [dist[-n:], grad[-n:]]
    return frames, sup, pair


def _support_collision(batch: _Batch, q: Tensor, sup: list, ne: NormalEquations, cfg: PlannerConfig,
                       near: Tensor | None = None, lower: Tensor | None = None) -> tuple[Tensor, Tensor, _Support]:
    """The collision hinge at the waypoints, added to ``ne``; hinge sum (B,), clearance (B,) and
    the ``_Support`` for choosing interpolated states. Spheres not ``near`` were not looked up:
    their clearance is the bound ``lower`` (at least epsilon, so their hinge is zero)."""
    z, o, centers, dist, grad = sup
    radii = batch.sphere_layout[2]
    hc = (cfg.epsilon + radii - dist).clamp_min(0.0) * batch.moving   # collision_error's hinge
    # The collision rows -grad^T dc/dq with dc/dq_j = z_j x (c - o_j) go straight into
    # J^T W J and J^T W h (factors.collision_normal): two small matmuls per waypoint
    # (g.(z_j x (c - o_j)) = z_j.(c x g) - g.(z_j x o_j)) instead of the (S, 3, dof) sphere
    # Jacobian, and a custom backward that keeps only grad, centres, axes and origins per
    # unrolled iteration (J itself is recomputed there).
    w = ((batch.has_sdf / cfg.sigma_obs**2)[:, None, None] * batch.moving).expand_as(hc)
    sw = w.sqrt()
    jtj, jth = collision_normal(grad, centers, z, o, batch.joint_mask, sw * (hc > 0).to(hc.dtype), sw * hc)
    ne.add_q_normal("collision", hc, w, jtj, jth)
    coll = (hc * batch.has_sdf[:, None, None]).flatten(1).sum(1)
    gap = torch.where((batch.moving > 0) & (batch.has_sdf[:, None, None] > 0), dist.detach() - radii, math.inf)
    if near is not None:
        gap = torch.where(near, gap, lower)
    clearance = torch.where(batch.has_sdf > 0, gap.flatten(1).amin(1), math.inf)
    return coll, clearance, _Support(q.detach(), gap, centers.detach(), z.detach(), o.detach())


@torch.no_grad()
def _axis_distances(batch: _Batch, ref: _Support) -> Tensor:
    """The distances (B, T, S, dof) of the sphere centres from the joint axes at ``ref``'s
    waypoints (0 where the joint does not move the sphere)."""
    # |z_j x (c - o_j)|^2 = |c - o_j|^2 - (z_j.(c - o_j))^2, as small matmuls
    c, z, o = ref.centers, ref.z, ref.o.contiguous()   # a strided o: bmm loops over T
    along = c @ z.mT - (z * o).sum(-1)[..., None, :]
    sq = (c * c).sum(-1)[..., None] - 2 * (c @ o.mT) + (o * o).sum(-1)[..., None, :] - along * along
    return sq.clamp_min(0.0).sqrt() * batch.joint_mask


# A bound on how fast the planner's distance field changes along a path (m per m): the trilinear
# interpolant of distances sampled on a grid has each gradient component a convex combination of
# grid differences along that axis, each at most 1 in size, so its gradient is at most sqrt(3);
# the lookup outside the grid, the minimum over grids and rigid obstacle poses keep that bound.
# Clearances bounded with it are bounds for the field the hinge sees, not only for exact distances.
_LIPSCHITZ = math.sqrt(3.0)


def _after(x: Tensor) -> Tensor:
    """``sum_{m > j} x_m`` over the last (joint) dim."""
    return x.sum(-1, keepdim=True) - x.cumsum(-1)


@torch.no_grad()
def _lowered(batch: _Batch, theta: Tensor, ref: _Support) -> Tensor:
    """The waypoint clearances (B, T, S) of ``ref`` lowered by how far the step from ``ref.q`` to
    ``theta`` can have moved each sphere (``_choose_states``)."""
    step = (theta[..., :theta.shape[-1] // 2] - ref.q).abs()
    return ref.gap - _LIPSCHITZ * (step @ batch.lever.mT) if bool(step.any()) else ref.gap


@torch.no_grad()
def _states_for(batch: _Batch, theta: Tensor, gap: Tensor, ref: _Support, cfg: PlannerConfig,
                on: Tensor | None = None) -> tuple[_Interp | None, Tensor]:
    """``_choose_states`` for the problems ``on`` (B,) only (None: all; the others get no states
    and spacing 0), with ``ref``'s axis distances raised by the step from ``ref.q`` to ``theta``
    and ``gap`` the clearances that hold at ``theta`` (``_lowered``)."""
    b, t, n = theta.shape
    rows = None if on is None or bool(on.all()) else on.nonzero().flatten()
    if rows is not None and rows.numel() == 0:
        return None, theta.new_zeros(b)
    if rows is not None:   # the choice costs per problem: leave the others out
        batch, theta, gap, ref = _subset(batch, rows.tolist()), theta[rows], gap[rows], _Support(*(x[rows] for x in ref))
    lever = _axis_distances(batch, ref)
    step = (theta[..., :n // 2] - ref.q).abs()
    if bool(step.any()):
        lever = lever + _after(batch.lever * step[..., None, :])
    interp, spacing = _choose_states(batch, theta, gap, lever, cfg)
    if rows is None:
        return interp, spacing
    spacing = spacing.new_zeros(b).index_copy(0, rows, spacing)
    if interp is None:
        return None, spacing
    prob = rows[interp.prob]
    return interp._replace(interval=prob * (t - 1) + interp.interval % (t - 1), prob=prob), spacing


@torch.no_grad()
def _choose_states(batch: _Batch, theta: Tensor, gap: Tensor, lever: Tensor,
                   cfg: PlannerConfig) -> tuple[_Interp | None, Tensor]:
    """The interpolated states and (state, sphere) pairs for ``theta`` and the spacing (B,), from
    waypoint clearances ``gap`` (B, T, S) and axis distances ``lever`` (B, T, S, dof) that hold at
    ``theta`` (``_states_for``).

    Over interval i the GP mean moves sphere s's centre at a speed of at most sum_j V_ij L_sj:
    V bounds the joint speeds (``gp_speed_bound``) and L_sj the centre's distance from axis j on
    the interval, the smaller of R_sj (``_lever_bounds``) and its distance at either end plus what
    the joints after j can add, ``dt sum_{m>j} R_sm V_im``. The centre thus travels at most
    ``D_is = dt sum_j V_ij L_sj`` over the interval, and at most f D_is over a fraction f of it.
    For a 1-Lipschitz distance its clearance at s = tau / dt is then at least
    ``max(gap_i - s D_is, gap_{i+1} - (1 - s) D_is)``, nowhere below
    ``(gap_i + gap_{i+1} - D_is) / 2``: where that is at least epsilon the hinge cannot act on it
    there. Interval i gets ``K = ceil(max D_is / step) - 1`` evenly timed states (max over the
    spheres that can act; step = ``interp_step``, default epsilon; at most ``interp_max``), so
    every such centre moves at most ``step`` between consecutive checked states; a state
    evaluates only the spheres the first bound does not already keep out of the band, and states
    with none are dropped. The spacing reached is ``max D_is / (K + 1)`` over the spheres that can
    act (0 where none can; K = 0 with interpolation off, so it is then the bound without states).

    When the clearances and distances are a previous iterate's (``_Support``), the step to theta
    can have moved sphere s by at most ``sum_j R_sj |dq_j|`` and changed its distance from axis j
    by at most ``sum_{m>j} R_sm |dq_m|``: ``_lowered`` lowers the clearances by ``_LIPSCHITZ``
    times the first (a bound for the planner's own field, so the waypoint lookups ``_linearize``
    skips with them change nothing) and ``_states_for`` raises the distances by the second.
    """
    b, t, n = theta.shape
    turn = (gp_speed_bound(theta, batch.dt) * batch.dt[:, None, None])[..., None, :]      # (B, T-1, 1, dof)
    lever = torch.minimum(torch.minimum(lever[:, :-1], lever[:, 1:]) + _after(batch.lever * turn), batch.lever)
    travel = (lever * turn).sum(-1)                                                       # D (B, T-1, S)
    can_act = (gap[:, :-1] + gap[:, 1:] - travel) < 2 * cfg.epsilon
    worst = torch.where(can_act, travel, 0.0).amax(-1)                                    # (B, T-1)
    count = (worst / (cfg.interp_step or cfg.epsilon)).ceil().sub(1).clamp(0, cfg.interp_max if cfg.interpolate else 0)
    spacing = (worst / (count + 1)).amax(-1)
    flat = count.long().flatten()
    total = int(flat.sum())
    if total == 0:
        return None, spacing
    dev = theta.device
    interval = torch.repeat_interleave(torch.arange(flat.shape[0], device=dev), flat, output_size=total)
    k = torch.arange(1, total + 1, device=dev) - torch.repeat_interleave(flat.cumsum(0) - flat, flat, output_size=total)
    share = (1.0 / (flat[interval] + 1)).to(theta.dtype)
    s = (k * share)[:, None]
    reach = travel.flatten(0, 1)[interval]                                                # (P, S)
    act = torch.maximum(gap[:, :-1].flatten(0, 1)[interval] - s * reach,
                        gap[:, 1:].flatten(0, 1)[interval] - (1 - s) * reach) < cfg.epsilon
    rows = act.any(1).nonzero().flatten()
    if rows.numel() == 0:
        return None, spacing
    interval = interval[rows]
    prob = torch.div(interval, t - 1, rounding_mode="floor")
    state, sphere = act[rows].nonzero().unbind(1)
    return _Interp(interval, prob, gp_interpolation(s[rows, 0], batch.dt[prob]), share[rows], state, sphere), spacing


def _active_only(robot, batch: _Batch, theta: Tensor, interp: _Interp | None,
                 cfg: PlannerConfig) -> tuple[_Interp | None, tuple[Tensor, Tensor] | None]:
    """With autograd on, evaluate the chosen pairs once without it and keep only those whose hinge
    is active (the others add nothing to the normal equations), so autograd's graph holds just
    those; returns them and the hinge sum and clearance (B,) over all chosen pairs. Without
    autograd (or without pairs) ``interp`` is returned as it is, with None."""
    if interp is None or not torch.is_grad_enabled():
        return interp, None
    with torch.no_grad():
        pair = _geometry(robot, batch, None, theta, interp, cfg)[2]
        found = _interp_collision(batch, interp, pair, None, cfg)
        keep = (pair[3] < cfg.epsilon + batch.sphere_layout[2][interp.sphere]).nonzero().flatten()
    return (interp.only(keep) if keep.numel() else None), found


def _interp_collision(batch: _Batch, interp: _Interp, pair: list, ne: NormalEquations | None,
                      cfg: PlannerConfig) -> tuple[Tensor, Tensor]:
    """The collision hinge on the interpolated (state, sphere) pairs, added to ``ne`` (if given):
    state k of K on interval i is the GP mean at ``tau = k dt / (K + 1)``, so its factor couples
    only x_i and x_{i+1} (``NormalEquations.add_interval_normal``). Its weight is the state's
    share of the interval, 1 / (K + 1), over sigma_obs^2: the K states of an interval together
    weigh about as much as one waypoint, however finely it is checked. Only pairs with an active
    hinge have a nonzero row; those are laid out per state (zero padded) and summed into
    ``J^T W J`` and ``J^T W h`` by ``collision_normal``, as the waypoints' are. Returns the hinge
    sum (B,) and the smallest clearance (B,) over the pairs."""
    z, o, centers, dist, grad = pair
    b = batch.has_sdf.shape[0]
    radii = batch.sphere_layout[2][interp.sphere]
    hc = (cfg.epsilon + radii - dist).clamp_min(0.0)                           # (N,)
    prob = interp.prob[interp.state]
    coll = hc.new_zeros(b).index_add(0, prob, hc.detach())
    clear = hc.new_full((b,), math.inf).scatter_reduce(0, prob, dist.detach() - radii, reduce="amin")
    on = (hc.detach() > 0).nonzero().flatten() if ne is not None else None
    if on is None or on.numel() == 0:
        return coll, clear
    states, row, counts = torch.unique_consecutive(interp.state[on], return_inverse=True, return_counts=True)
    slot = torch.arange(on.shape[0], device=on.device) - (counts.cumsum(0) - counts)[row]
    sw = (interp.share[interp.state[on]] / cfg.sigma_obs**2).sqrt()
    h = hc[on]
    d = z.shape[-2]
    # the pairs' operands in one (states, width, 8 + dof) layout, zero padded: g, c, sqrt(w), sqrt(w) h, mask
    rows = torch.cat((grad[on], centers[on], sw[:, None], (sw * h)[:, None], batch.joint_mask[interp.sphere[on]]), -1)
    lay = rows.new_zeros(states.shape[0], int(counts.max()), 8 + d).index_put((row, slot), rows)
    jtj, jth = collision_normal(lay[..., :3], lay[..., 3:6], z[states], o[states], lay[..., 8:], lay[..., 6], lay[..., 7])
    ne.add_interval_normal("collision_interp", h, sw * sw, prob[on], jtj, jth, interp.interval[states],
                           interp.coef[states])
    return coll, clear


# ------------------------------------------------------------------------------------- solver
def _solve(robot, batch: _Batch, cfg: PlannerConfig) -> list[PlanResult]:
    """Gauss-Newton iterations in phases (unless ``interp_from_start``; docs/planner.md):
    0, the waypoints only, until a stopping rule fires for every problem; then the interpolated
    states of each are checked, and a problem where they touch, or where their hinges cost more
    than rel_tol of the total (going on could lower it by more than the stopping rules accept),
    goes on with them from where it is (1); one that phase 1 leaves in contact starts over from
    its initialization with them (2). A warm start (``problem.init``), likely near an optimum
    with interpolated states, has them from its first iteration (2), as every problem has with
    ``interp_from_start``. Every phase has its own stopping state and ``j_max`` iterations."""
    robot = _robot_like(robot, batch.start.device, batch.start.dtype)
    theta = batch.init
    if cfg.grad_mode == "implicit":
        theta = theta.detach()
    b, dev = theta.shape[0], theta.device
    iters = torch.zeros(b, dtype=torch.long, device=dev)
    reason = torch.zeros(b, dtype=torch.long, device=dev)
    last_step = theta.new_zeros(b)
    costs: dict[str, Tensor] = {}     # per problem where its last phase ended: factor costs,
    clearance, spacing = theta.new_full((b,), math.inf), theta.new_zeros(b)   # clearance, spacing
    interp_on = torch.full((b,), cfg.interpolate, dtype=torch.bool, device=dev)   # in each one's last phase
    two_phase = cfg.interpolate and not cfg.interp_from_start and bool(batch.sdf_groups)
    everyone = torch.ones(b, dtype=torch.bool, device=dev)
    runs = [(~batch.warm, 0), (batch.warm, 2)] if two_phase else [(everyone, 2 if cfg.interpolate else 0)]
    with torch.set_grad_enabled(cfg.grad_mode == "unrolled" and torch.is_grad_enabled()):
        while runs:
            which, phase = runs.pop(0)
            rows = which.nonzero().flatten()
            if rows.numel() == 0:
                continue
            sub = batch if rows.numel() == b else _subset(batch, rows.tolist())
            th, it, why, step, cost = _iterate(robot, sub, theta[rows], cfg, phase)
            theta, iters, reason, last_step = (theta.index_copy(0, rows, th), iters.index_add(0, rows, it),
                                               reason.index_copy(0, rows, why), last_step.index_copy(0, rows, step))
            interp_on = interp_on.index_fill(0, rows, phase > 0)
            end = _evaluate(robot, sub, th.detach(), cfg)   # the waypoints and the interpolated states
            for name, c in end.costs.items():
                costs[name] = costs.get(name, c.new_zeros(b)).index_copy(0, rows, c)
            clearance, spacing = clearance.index_copy(0, rows, end.clearance), spacing.index_copy(0, rows, end.spacing)
            if not two_phase or phase == 2 or not sub.sdf_groups:
                continue
            if phase == 0:
                go = (end.between <= 0) | (end.costs["collision_interp"] > cfg.rel_tol * cost)
            else:   # left in contact (at the waypoints or between): phase 2 from the initialization
                go = end.clearance <= 0
                theta = theta.index_copy(0, rows[go], batch.init[rows[go]])
            runs.append((torch.zeros_like(which).index_fill(0, rows[go], True), phase + 1))
    if cfg.grad_mode == "implicit" and batch.inputs and torch.is_grad_enabled():
        theta = _attach_implicit(robot, batch, theta.detach(), cfg, interp_on)
    return _results(robot, batch, theta, cfg, iters, reason, last_step, costs, clearance, spacing)


class _End(NamedTuple):
    """Where a phase ends: every factor's cost (B,), the interpolated states' as
    ``collision_interp``; the smallest clearance over the waypoints (all spheres looked up) and
    the interpolated pairs, over the pairs alone (+inf: none), and the spacing (B,)."""

    costs: dict[str, Tensor]
    clearance: Tensor
    between: Tensor
    spacing: Tensor


@torch.no_grad()
def _evaluate(robot, batch: _Batch, theta: Tensor, cfg: PlannerConfig) -> _End:
    """All factors at ``theta`` with the waypoints looked up exactly, then the interpolated
    states (every problem's, chosen from those waypoints) checked without their normal equations."""
    none = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
    ne, _, clearance, spacing, support = _linearize(robot, batch, theta, cfg, interp_on=none)
    costs, between = dict(ne.costs), torch.full_like(clearance, math.inf)
    if support is not None:
        costs["collision_interp"], between, spacing = _interp_check(robot, batch, theta, support, cfg)
    return _End(costs, torch.minimum(clearance, between), between, spacing)


def _iterate(robot, batch: _Batch, theta: Tensor, cfg: PlannerConfig,
             phase: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One phase (``_solve``) of Gauss-Newton iterations from ``theta`` for every problem of
    ``batch``: the interpolated collision states off in phase 0, on otherwise; in phase 1 (going
    on from a stopped plan) the cost after the first step stands for the ``free_window`` past.
    Returns theta, the iterations, stop reasons, last full steps and the last linearization's
    total costs."""
    b = theta.shape[0]
    dev = theta.device
    r = theta.new_full((b,), cfg.r0)
    active = torch.ones(b, dtype=torch.bool, device=dev)
    iters = torch.zeros(b, dtype=torch.long, device=dev)
    reason = torch.zeros(b, dtype=torch.long, device=dev)  # 0 j_max, 1 conv, 2 coll stall, 3 rel, 4 stationary
    best_coll = theta.new_full((b,), math.inf)
    since_coll = torch.zeros(b, dtype=torch.long, device=dev)
    window = cfg.rel_window or cfg.patience
    hist = theta.new_full((max(window, cfg.free_window or 0) + 1, b), math.inf)
    last_step = theta.new_zeros(b)
    check_every = cfg.check_every or (1 if dev.type == "cpu" else 5)
    last_cost = theta.new_zeros(b)
    # Stopped problems leave the batch at the next check (their state is written to the outputs,
    # differentiably: a stopped problem's theta no longer changes), so a batch runs at the cost of
    # its live problems.
    out = None     # [theta, iters, reason, last_step, last_cost] of the full batch, once some problem stopped
    live = torch.arange(b, device=dev)
    sub = batch
    prior = None   # the previous linearization's waypoints: interpolated states in the same FK pass
    for j in range(cfg.j_max):
        off = None if phase > 0 else torch.zeros(theta.shape[0], dtype=torch.bool, device=dev)
        ne, coll, clear, _, prior = _linearize(robot, sub, theta, cfg, prior=prior, interp_on=off)
        dd, ll, g = ne.assemble()
        with torch.no_grad():
            fac = factor(dd.detach(), ll.detach(), cfg.damping, cfg.damping_mode)
        if theta.requires_grad or dd.requires_grad or g.requires_grad:
            step = -_BlockTriSolve.apply(damp(dd, fac.damping, cfg.damping_mode), ll, g, fac)
        else:
            step = -solve(fac, g)
        rate = torch.where(active, r, torch.zeros_like(r))
        theta = theta + rate[:, None, None] * step
        with torch.no_grad():
            cost = ne.total_cost().detach()
            coll = coll.detach()
            touching = clear.detach() < cfg.schedule_margin  # spheres closer than this: hold r
            full = step.detach().abs().flatten(1).amax(1)
            last_step = torch.where(active, full, last_step)
            last_cost = torch.where(active, cost, last_cost)
            iters = iters + active.long()
            improved = coll < best_coll - 1e-12
            best_coll = torch.minimum(best_coll, coll)
            since_coll = torch.where(improved, 0, since_coll + 1)
            hist = torch.cat((hist[1:], cost[None]))
            if phase == 1 and j == 1 and cfg.free_window:   # the cost after the phase's first step stands for its past
                hist[-cfg.free_window:] = cost
            old = hist[-1 - window]
            stationary = full < cfg.step_tol
            converged = stationary | (~touching & (rate * full < cfg.step_tol))
            stall = (coll > 0) & (since_coll >= cfg.patience)
            slow = torch.isfinite(old) & ((old - cost) < cfg.rel_tol * old)
            if cfg.free_window:
                old_f = hist[-1 - cfg.free_window]
                slow = slow | ((clear.detach() > 0) & torch.isfinite(old_f)
                               & ((old_f - cost) < cfg.rel_tol * old_f))
            stop = active & (converged | stall | slow)
            reason = torch.where(stop, torch.where(stationary, 4, torch.where(converged, 1, torch.where(stall, 2, 3))),
                                 reason)
            active = active & ~stop
            r = torch.where(touching, r, (r * cfg.decay).clamp_min(cfg.r_min))
        if (j + 1) % check_every == 0:
            n_live = int(active.sum())
            if n_live == 0:
                break
            if n_live < active.shape[0]:
                now = (theta, iters, reason, last_step, last_cost)
                out = _scatter(out, live, now) if out is not None else list(now)
                keep = active.nonzero().flatten()
                theta, r, active, iters, reason, best_coll, since_coll, last_step, last_cost = (
                    x[keep] for x in (theta, r, active, iters, reason, best_coll, since_coll, last_step, last_cost))
                hist = hist[:, keep]
                live = live[keep]
                prior = _Support(*(x[keep] for x in prior)) if prior is not None else None
                sub = _subset(sub, keep.tolist())
    now = (theta, iters, reason, last_step, last_cost)
    return tuple(_scatter(out, live, now)) if out is not None else now


@torch.no_grad()
def _interp_check(robot, batch: _Batch, theta: Tensor, ref: _Support, cfg: PlannerConfig,
                  which: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """The interpolated collision factors at ``theta`` for the problems ``which`` (None: all),
    evaluated only: their cost (B,), the smallest clearance over their (state, sphere) pairs (B,;
    +inf where none) and the spacing (B,), the states chosen from ``ref`` as ``_linearize`` does."""
    b = theta.shape[0]
    interp, spacing = _states_for(batch, theta, _lowered(batch, theta, ref), ref, cfg, which)
    if interp is None:
        return theta.new_zeros(b), theta.new_full((b,), math.inf), spacing
    pair = _geometry(robot, batch, None, theta, interp, cfg)[2]
    h = (cfg.epsilon + batch.sphere_layout[2][interp.sphere] - pair[3]).clamp_min(0.0)
    w = interp.share[interp.state] / cfg.sigma_obs**2
    cost = theta.new_zeros(b).index_add(0, interp.prob[interp.state], 0.5 * w * h * h)
    return cost, _interp_collision(batch, interp, pair, None, cfg)[1], spacing


def _scatter(out: list, live: Tensor, vals: tuple) -> list:
    """Write the live problems' rows of each state tensor into the full-batch outputs."""
    if live.numel() == out[0].shape[0]:
        return list(vals)
    return [o.index_copy(0, live, v) for o, v in zip(out, vals)]


def _subset(batch: _Batch, keep: list[int]) -> _Batch:
    """The problems ``keep`` (positions in ``batch``) as a batch of their own."""
    k = torch.tensor(keep, device=batch.start.device)
    pos = {old: new for new, old in enumerate(keep)}
    groups = [(sdf, poses, [pos[m] for m in members if m in pos]) for sdf, poses, members in batch.sdf_groups]
    return _Batch([batch.idx[i] for i in keep], batch.t, batch.start[k], batch.goal_q[k], batch.has_goal_q[k],
                  batch.goal_pose[k], batch.has_pose[k], batch.demo[k], batch.has_demo[k], batch.phi[k],
                  batch.qinv[k], batch.dt[k], [g for g in groups if g[2]], batch.has_sdf[k], batch.attachment,
                  batch.moving, batch.init[k], sphere_layout=batch.sphere_layout, joint_mask=batch.joint_mask,
                  lever=batch.lever, warm=batch.warm[k], inputs=batch.inputs)


def _attach_implicit(robot, batch: _Batch, theta: Tensor, cfg: PlannerConfig, interp_on: Tensor) -> Tensor:
    """theta* with the implicit-function gradient ``d theta*/dx = -A^-1 dg/dx`` attached.

    ``g(theta*, x) = K^-1(theta* - mu) + H^T W h`` is the optimality residual; its Jacobian in theta
    is approximated by the Gauss-Newton matrix ``A`` already used by the solver, so the backward
    pass is one solve with the same block factorization. The value returned is exactly theta*.
    The residual is that of the objective each problem was last optimized on: with the
    interpolated factors where they were on (``interp_on``), without where it stopped before.
    """
    ne = _linearize(robot, batch, theta, cfg, interp_on=interp_on).ne
    dd, ll, g = ne.assemble()
    fac = factor(dd.detach(), ll.detach(), cfg.damping, cfg.damping_mode)
    s = -_BlockTriSolve.apply(damp(dd.detach(), fac.damping, cfg.damping_mode), ll.detach(), g, fac)
    return theta + (s - s.detach())


def _results(robot, batch: _Batch, theta: Tensor, cfg: PlannerConfig, iters: Tensor, reason: Tensor,
             last_step: Tensor, costs: dict[str, Tensor], clearance: Tensor, spacing: Tensor) -> list[PlanResult]:
    """The plans, with the costs, clearances and spacings ``_evaluate`` gave where they ended."""
    names = {0: "j_max", 1: "step below tolerance", 2: "collision error stalled",
             3: "total error decrease below rel_tol", 4: "converged"}
    d = theta.shape[-1] // 2
    with torch.no_grad():
        q_end = theta[:, -1, :d].detach()
        pose = robot.tcp_pose(q_end)
        pos_err = (pose[:, :3, 3] - batch.goal_pose[:, :3, 3]).norm(dim=-1)
        rot_err = so3_log(batch.goal_pose[:, :3, :3].mT @ pose[:, :3, :3]).norm(dim=-1)
        joint_err = (q_end - batch.goal_q).abs().amax(-1)
        costs = {k: v.tolist() for k, v in costs.items()}
    out = []
    for k in range(theta.shape[0]):
        goal_err = ({"position": pos_err[k].item(), "rotation": rot_err[k].item()} if batch.has_pose[k] > 0
                    else {"joint": joint_err[k].item()})
        rk = int(reason[k])
        out.append(PlanResult(
            q=theta[k, :, :d], qd=theta[k, :, d:], errors={n: c[k] for n, c in costs.items()},
            min_clearance=clearance[k].item(), collision_free=bool(clearance[k] > 0), goal_error=goal_err,
            iterations=int(iters[k]), stop_reason=names[rk], converged=last_step[k].item() < cfg.step_tol,
            final_step=last_step[k].item(), check_spacing=spacing[k].item()))
    return out
