"""A group of planning problems as batched tensors: validation, the GP line, IK seeds for pose
goals, the sphere layout with its lever bounds, and the start/goal collision check."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError, InfeasibleError
from .checker import fixed_spheres
from .demonstrations import as_poses, resample_poses
from .factors import Priors, gp_matrices, priors
from .modes import no_grad_here
from .problem import PlannerConfig
from .robot import IK_RETRY, homogeneous, place, placement
from .sdf import SDF

__all__ = ["Batch", "prepare", "validate", "subset", "robot_like", "lever_bounds", "moving_spheres", "sdf_query"]


@dataclass
class Batch:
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
    hom: Tensor | None = None         # (S, 4, 1) the local centres as homogeneous columns (robot.homogeneous)
    place: Tensor | None = None       # (F 4, S) the spheres' placement matrix (robot.placement)
    joint_mask: Tensor | None = None  # (S, dof) 1 where joint j moves sphere s
    lever: Tensor | None = None       # (S, dof) bound on sphere s's distance from joint axis j
    warm: Tensor | None = None        # (B,) bool: the problem has an ``init`` (warm start)
    inputs: list[Tensor] = field(default_factory=list)   # tensors that require grad
    priors: Priors | None = None      # the GP, start and goal priors' blocks (factors.priors)
    watched: Tensor | None = None     # (B, 1, S) bool: moving spheres of problems with an SDF
    limits: tuple[Tensor, Tensor] = ()  # (n,) lower and upper bounds of the state [q, qd]
    any_pose: bool = False            # some problem has a pose goal (``has_pose``; read once, on the host)
    any_demo: bool = False            # some problem has a demonstration (``has_demo``)


def robot_like(robot, device, dtype):
    """``robot`` on device/dtype; the same object when it already is (Robot.to always copies)."""
    ref = robot.tcp_offset
    if ref.device == torch.device(device) and ref.dtype == dtype:
        return robot
    return robot.to(device=device, dtype=dtype)


def validate(robot, p, i: int) -> None:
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


def prepare(robot, probs: list, idx: list[int], cfg: PlannerConfig) -> Batch:
    ref = probs[0].start
    dtype = ref.dtype if ref.dtype.is_floating_point else torch.float64
    dev = ref.device
    robot = robot_like(robot, dev, dtype)
    t, d = probs[0].n_waypoints, robot.dof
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
    layout, hom, m, joint_mask, lever, moving = _sphere_model(robot, probs[0].attachment, start)
    batch = Batch(idx, t, start, goal_q, has_pose.new_tensor([p.goal_q is not None for p in probs]), goal_pose,
                  has_pose, demo, has_demo, phi[:, None], qinv[:, None], dt, list(sdf_groups.values()), has_sdf,
                  probs[0].attachment, moving, init, sphere_layout=layout, hom=hom, place=m, joint_mask=joint_mask,
                  lever=lever, inputs=inputs)
    batch.warm = torch.tensor([p.init is not None for p in probs], device=dev)
    batch.any_pose, batch.any_demo = any(p.goal_pose is not None for p in probs), any(p.demo is not None for p in probs)
    zeros = start.new_zeros(len(probs), d)
    target = torch.stack((torch.cat((start, zeros), -1), torch.cat((goal_q, zeros), -1)), 1)
    weight = torch.stack((torch.full_like(target[:, 0], 1.0 / cfg.sigma_start**2),
                          torch.cat((batch.has_goal_q[:, None].expand(-1, d), torch.ones_like(zeros)), -1)
                          / cfg.sigma_goal**2), 1)
    batch.priors = priors(batch.phi[:, 0], batch.qinv[:, 0], t, target, weight)
    lo, hi = robot.lower.to(start), robot.upper.to(start)
    vmax = robot.max_velocity.to(start) if cfg.velocity_limits else torch.full_like(lo, math.inf)
    batch.limits = (torch.cat((lo, -vmax)), torch.cat((hi, vmax)))
    batch.watched = (batch.moving > 0) & (has_sdf[:, None, None] > 0)
    _check_endpoints(robot, batch, cfg)
    return batch


def _sphere_model(robot, attachment, like: Tensor) -> tuple[tuple[Tensor, Tensor, Tensor], Tensor, Tensor, Tensor,
                                                              Tensor, Tensor]:
    """The spheres of ``robot`` with ``attachment`` as the planner uses them: layout (frame
    index, local centre, radius), the centres as homogeneous columns, their placement matrix
    (``robot.placement``), joint mask (S, dof; 1 where joint j moves sphere s), lever bounds and
    moving mask; made once per robot, attachment, dtype and device (kept on the robot)."""
    cache = robot.__dict__.setdefault("_dgpmp2_spheres", [])   # [(attachment, device, dtype, model)]
    for att, dev, dtype, model in cache:
        if att is attachment and dev == like.device and dtype == like.dtype:
            return model
    layout = robot._all_spheres(attachment, like)
    joint_mask = (torch.arange(robot.dof, device=like.device)[None, :] <= layout[0][:, None]).to(like.dtype)
    model = (layout, homogeneous(layout[1]), placement(layout[0], layout[1], robot.dof + 1), joint_mask,
             lever_bounds(robot, attachment, layout, like),
             moving_spheres(robot, attachment, like))
    cache[:] = cache[-7:] + [(attachment, like.device, like.dtype, model)]
    return model


def lever_bounds(robot, attachment, layout: tuple[Tensor, Tensor, Tensor], like: Tensor) -> Tensor:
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
        z, o = robot._axes_origins(frames)                           # (dof, 3)
        origin = frames[:, :3, 3]                                     # o_0 .. o_{dof-1}, TCP
        seg = (origin[1:] - origin[:-1]).norm(dim=-1)                 # (dof,)
        off_axis = torch.linalg.cross(z, origin[1:] - o).norm(dim=-1)             # o_{j+1} from axis j
        c = robot._place(frames, idx, local)                          # (S, 3)
        k = idx.clamp_min(0)
        own = (c - origin[k]).norm(dim=-1)
        cum = torch.cat((seg.new_zeros(1), seg.cumsum(0)))
        j = torch.arange(dof, device=like.device)
        far = off_axis[None, :] + (cum[k][:, None] - cum[j + 1][None, :]) + own[:, None]
        kj = k.clamp_max(dof - 1)
        same = torch.linalg.cross(z[kj], c - o[kj]).norm(dim=-1)
        lever = torch.where(j[None] < k[:, None], far, torch.where(j[None] == k[:, None], same[:, None], 0.0))
        lever = lever * (idx >= 0).to(lever.dtype)[:, None]
    cache[:] = cache[-7:] + [(attachment, like.device, like.dtype, lever)]
    return lever


def moving_spheres(robot, attachment, like: Tensor) -> Tensor:
    """Mask of spheres that can move: base-fixed spheres touch the mounting surface in every plan
    and no plan can change that (the exact checker ignores the same ones)."""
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
    return resample_poses(as_poses(p.demo.to(device=dev, dtype=dtype)), t)


def _solve_ik(robot, probs, idx, goal_pose: Tensor, start: Tensor, cfg: PlannerConfig) -> Tensor:
    """Joint goal seeds for pose goals (detached: only the pose factor carries the gradient)."""
    with torch.no_grad():
        q, ok = robot.inverse_kinematics(goal_pose.detach(), start.detach(), max_iters=IK_RETRY.max_iters)
        if not bool(ok.all()) and cfg.ik_random_seeds > 0:  # retry only the failures (spidp's one policy)
            bad = (~ok).nonzero().flatten()
            q2, ok2 = robot.retry_ik(goal_pose.detach()[bad], start.detach()[bad],
                                     replace(IK_RETRY, random_seeds=cfg.ik_random_seeds))
            q, ok = q.index_copy(0, bad, q2), ok.index_copy(0, bad, ok2)
    for k, p in enumerate(probs):
        if p.goal_pose is not None and not bool(ok[k]):
            err = (robot.tcp_pose(q[k])[:3, 3] - goal_pose[k, :3, 3]).norm().item()
            raise InfeasibleError(f"planning problem {idx[k]}: the goal pose is unreachable "
                                  f"(inverse kinematics ends {err * 1000:.1f} mm away)",
                                  notes=[f"goal position {goal_pose[k, :3, 3].tolist()} (base frame, m)"])
    return q


def _sphere_clearance(robot, batch: Batch, q: Tensor, cfg: PlannerConfig) -> tuple[Tensor, Tensor]:
    """SDF distance minus radius (B, T', S) for q (B, T', dof); +inf where a problem has no SDF."""
    idx, _, radii = batch.sphere_layout
    centers = place(robot.fk(q), batch.place)     # Robot.spheres with the batch's layout
    groups = batch.sdf_groups
    if len(groups) == 1 and len(groups[0][2]) == q.shape[0]:   # one scene for every problem
        dist = sdf_query(groups[0][0], centers, groups[0][1], cfg, gradient=False)[0]
    else:
        dist = torch.full(centers.shape[:-1], math.inf, dtype=q.dtype, device=q.device)
        for sdf, poses, members in groups:
            m = torch.tensor(members, device=q.device)
            dd, _ = sdf_query(sdf, centers[m], poses, cfg, gradient=False)
            dist = dist.index_copy(0, m, dd)
    return torch.where(batch.moving > 0, dist - radii, math.inf), radii


def _check_endpoints(robot, batch: Batch, cfg: PlannerConfig) -> None:
    if not batch.sdf_groups:
        return
    with no_grad_here():
        both, _ = _sphere_clearance(robot, batch, torch.stack((batch.start, batch.goal_q), 1), cfg)
        worst = both.amin(-1).tolist()                                  # (B, 2) in one host read
    for k, which in ((k, w) for k, row in enumerate(worst) for w in (0, 1) if row[w] < 0):
        name, q = (("start", batch.start), ("goal", batch.goal_q))[which]
        s = int(both[k, which].argmin())
        link = (robot.sphere_link_names[s] if s < robot.n_spheres
                else f"attachment '{getattr(batch.attachment, 'name', '?')}'")
        raise InfeasibleError(
            f"planning problem {batch.idx[k]}: the {name} configuration is in collision "
            f"(sphere {s} on {link} is {-worst[k][which] * 1000:.1f} mm inside an obstacle)",
            notes=[f"{name} q = {[round(v, 4) for v in q[k].tolist()]}"])


def sdf_query(sdf, points: Tensor, poses: dict | None, cfg: PlannerConfig,
              gradient: bool = True) -> tuple[Tensor, Tensor | None]:
    """``sdf.query`` with the config's method; without ``gradient`` an ``SDF`` skips the
    gradients (None; another field's are computed and dropped)."""
    kw = {}
    if cfg.sdf_method is not None:
        kw["method"] = cfg.sdf_method
    if poses:
        kw["obstacle_poses"] = poses
    if not gradient:
        return sdf.query(points, gradient=False, **kw) if isinstance(sdf, SDF) else (sdf.query(points, **kw)[0], None)
    return sdf.query(points, **kw)


def subset(batch: Batch, keep: list[int]) -> Batch:
    """The problems ``keep`` (positions in ``batch``) as a batch of their own (``index_select``:
    about half the time of indexing with a tensor, ~25 times per batch)."""
    k = torch.tensor(keep, device=batch.start.device)
    pos = {old: new for new, old in enumerate(keep)}
    groups = [(sdf, poses, [pos[m] for m in members if m in pos]) for sdf, poses, members in batch.sdf_groups]
    at = lambda x: x.index_select(0, k)  # noqa: E731
    return Batch([batch.idx[i] for i in keep], batch.t, at(batch.start), at(batch.goal_q), at(batch.has_goal_q),
                  at(batch.goal_pose), at(batch.has_pose), at(batch.demo), at(batch.has_demo), at(batch.phi),
                  at(batch.qinv), at(batch.dt), [g for g in groups if g[2]], at(batch.has_sdf), batch.attachment,
                  batch.moving, at(batch.init), sphere_layout=batch.sphere_layout, hom=batch.hom, place=batch.place,
                  joint_mask=batch.joint_mask, lever=batch.lever, warm=at(batch.warm), inputs=batch.inputs,
                  priors=batch.priors.subset(k),
                  limits=batch.limits, watched=at(batch.watched),
                  any_pose=batch.any_pose and bool(batch.has_pose[k].any()),
                  any_demo=batch.any_demo and bool(batch.has_demo[k].any()))
