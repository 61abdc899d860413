"""DGPMP2-ND: batched Gauss-Newton trajectory optimization on a factor graph, differentiable.

Each iteration linearizes all factors at the current trajectory, solves the block-tridiagonal
system ``(K^-1 + H^T W H) dtheta = -(K^-1 (theta - mu) + H^T W h)`` (here the GP prior, start and
goal priors form ``K^-1``) and steps ``theta += r * dtheta`` per problem. Problems are batched:
they are grouped by (waypoint count, attachment) and each group is one batched solve; inside a
group every problem keeps its own step rate, stopping state and scene (SDF queries are grouped by
SDF object). Two gradient modes: ``unrolled`` (autograd through every iteration) and ``implicit``
(no-grad iterations, then one adjoint solve at the solution through the optimality residual).
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError, InfeasibleError
from .blocktri import _BlockTriSolve, damp, factor, solve
from .factors import NormalEquations, collision_error, gp_matrices, gp_prior_error, limit_error, pose_error, \
    collision_normal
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
    sdf_groups: list[tuple[object, dict | None, list[int]]]
    has_sdf: Tensor        # (B,)
    attachment: object | None
    moving: Tensor         # (S,) 1 for spheres some joint moves; base-fixed ones are left out
    init: Tensor           # (B, T, n)
    sphere_layout: tuple[Tensor, Tensor, Tensor] = ()  # (frame index, local centre, radius) per sphere
    joint_mask: Tensor | None = None  # (S, dof) 1 where joint j moves sphere s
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
                   has_pose, demo, has_demo, phi[:, None], qinv[:, None], list(sdf_groups.values()), has_sdf,
                   probs[0].attachment, _moving_spheres(robot, probs[0].attachment, start), init, inputs=inputs)
    idx_s, local_s, radii_s = robot._all_spheres(batch.attachment, start)
    batch.sphere_layout = (idx_s, local_s, radii_s)
    batch.joint_mask = (torch.arange(robot.dof, device=dev)[None, :] <= idx_s[:, None]).to(dtype)
    _check_endpoints(robot, batch, cfg)
    return batch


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


def _sphere_centers(robot, batch: "_Batch", frames: Tensor) -> tuple[Tensor, Tensor]:
    idx, local, radii = batch.sphere_layout
    return robot._place(frames, idx, local), radii


def _linearize(robot, batch: _Batch, theta: Tensor, cfg: PlannerConfig,
               keep_residuals: bool = False) -> tuple[NormalEquations, Tensor, Tensor]:
    """All factors at ``theta``; returns the normal equations, collision error (B,) and clearance (B,)."""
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
    frames = None
    if batch.sdf_groups:
        frames = robot.fk(q)                                              # (B, T, dof+1, 4, 4)
        z, o = _axes_origins(robot, frames)                               # (B, T, dof, 3)
        centers, radii = _sphere_centers(robot, batch, frames)            # (B, T, S, 3), (S,)
        dist = torch.full(centers.shape[:-1], 1e3, dtype=theta.dtype, device=theta.device)
        grad = torch.zeros_like(centers)
        for sdf, poses, members in batch.sdf_groups:
            if len(members) == b:
                dist, grad = _query(sdf, centers, poses, cfg)
                continue
            m = torch.tensor(members, device=theta.device)
            dd, gg = _query(sdf, centers[m], poses, cfg)
            dist = dist.index_copy(0, m, dd)
            grad = grad.index_copy(0, m, gg)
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
        gap = torch.where(batch.moving > 0, dist - radii, math.inf)
        clearance = torch.where(batch.has_sdf > 0, gap.flatten(1).amin(1), clearance)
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
    return ne, coll, clearance


# ------------------------------------------------------------------------------------- solver
def _solve(robot, batch: _Batch, cfg: PlannerConfig) -> list[PlanResult]:
    robot = _robot_like(robot, batch.start.device, batch.start.dtype)
    theta = batch.init
    if cfg.grad_mode == "implicit":
        theta = theta.detach()
    b = theta.shape[0]
    r = theta.new_full((b,), cfg.r0)
    active = torch.ones(b, dtype=torch.bool, device=theta.device)
    iters = torch.zeros(b, dtype=torch.long, device=theta.device)
    reason = torch.zeros(b, dtype=torch.long, device=theta.device)  # 0 j_max, 1 conv, 2 coll stall, 3 rel
    best_coll = theta.new_full((b,), math.inf)
    since_coll = torch.zeros(b, dtype=torch.long, device=theta.device)
    window = cfg.rel_window or cfg.patience
    hist = theta.new_full((max(window, cfg.free_window or 0) + 1, b), math.inf)
    last_step = theta.new_zeros(b)
    check_every = cfg.check_every or (1 if theta.device.type == "cpu" else 5)
    grad_iters = cfg.grad_mode == "unrolled" and torch.is_grad_enabled()
    # Stopped problems leave the batch at the next check (their state is written to the outputs,
    # differentiably: a stopped problem's theta no longer changes), so a batch runs at the cost of
    # its live problems.
    out = [theta, iters, reason, last_step]
    live = torch.arange(b, device=theta.device)
    sub = batch
    with torch.set_grad_enabled(grad_iters):
        for j in range(cfg.j_max):
            ne, coll, clear = _linearize(robot, sub, theta, cfg)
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
                iters = iters + active.long()
                improved = coll < best_coll - 1e-12
                best_coll = torch.minimum(best_coll, coll)
                since_coll = torch.where(improved, 0, since_coll + 1)
                hist = torch.cat((hist[1:], cost[None]))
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
                    out = _scatter(out, live, (theta, iters, reason, last_step))
                    keep = active.nonzero().flatten()
                    theta, r, active, iters, reason, best_coll, since_coll, last_step = (
                        x[keep] for x in (theta, r, active, iters, reason, best_coll, since_coll, last_step))
                    hist = hist[:, keep]
                    live = live[keep]
                    sub = _subset(sub, keep.tolist())
    theta, iters, reason, last_step = _scatter(out, live, (theta, iters, reason, last_step))
    if cfg.grad_mode == "implicit" and batch.inputs and torch.is_grad_enabled():
        theta = _attach_implicit(robot, batch, theta.detach(), cfg)
    return _results(robot, batch, theta, cfg, iters, reason, last_step)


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
                  batch.qinv[k], [g for g in groups if g[2]], batch.has_sdf[k], batch.attachment, batch.moving,
                  batch.init[k], sphere_layout=batch.sphere_layout, joint_mask=batch.joint_mask,
                  inputs=batch.inputs)


def _attach_implicit(robot, batch: _Batch, theta: Tensor, cfg: PlannerConfig) -> Tensor:
    """theta* with the implicit-function gradient ``d theta*/dx = -A^-1 dg/dx`` attached.

    ``g(theta*, x) = K^-1(theta* - mu) + H^T W h`` is the optimality residual; its Jacobian in theta
    is approximated by the Gauss-Newton matrix ``A`` already used by the solver, so the backward
    pass is one solve with the same block factorization. The value returned is exactly theta*.
    """
    ne, _, _ = _linearize(robot, batch, theta, cfg)
    dd, ll, g = ne.assemble()
    fac = factor(dd.detach(), ll.detach(), cfg.damping, cfg.damping_mode)
    s = -_BlockTriSolve.apply(damp(dd.detach(), fac.damping, cfg.damping_mode), ll.detach(), g, fac)
    return theta + (s - s.detach())


def _results(robot, batch: _Batch, theta: Tensor, cfg: PlannerConfig, iters: Tensor, reason: Tensor,
             last_step: Tensor) -> list[PlanResult]:
    names = {0: "j_max", 1: "step below tolerance", 2: "collision error stalled",
             3: "total error decrease below rel_tol", 4: "converged"}
    d = theta.shape[-1] // 2
    with torch.no_grad():
        ne, coll, clearance = _linearize(robot, batch, theta.detach(), cfg)
        q_end = theta[:, -1, :d].detach()
        pose = robot.tcp_pose(q_end)
        pos_err = (pose[:, :3, 3] - batch.goal_pose[:, :3, 3]).norm(dim=-1)
        rot_err = so3_log(batch.goal_pose[:, :3, :3].mT @ pose[:, :3, :3]).norm(dim=-1)
        joint_err = (q_end - batch.goal_q).abs().amax(-1)
        costs = {k: v.tolist() for k, v in ne.costs.items()}
    out = []
    for k in range(theta.shape[0]):
        goal_err = ({"position": pos_err[k].item(), "rotation": rot_err[k].item()} if batch.has_pose[k] > 0
                    else {"joint": joint_err[k].item()})
        rk = int(reason[k])
        out.append(PlanResult(
            q=theta[k, :, :d], qd=theta[k, :, d:], errors={n: c[k] for n, c in costs.items()},
            min_clearance=clearance[k].item(), collision_free=bool(clearance[k] > 0), goal_error=goal_err,
            iterations=int(iters[k]), stop_reason=names[rk], converged=last_step[k].item() < cfg.step_tol,
            final_step=last_step[k].item()))
    return out
