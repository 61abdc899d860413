"""Inverse kinematics whose result is differentiable in the target pose.

The pose is solved without gradient (damped least squares in ``Robot.inverse_kinematics``);
the gradient is then attached by one Gauss-Newton step taken at the solution,
``q = q* + J(q*)^+ e(q*, pose)``. At a solution ``e = 0``, so the value is unchanged, and
``dq/dpose = J^+ de/dpose`` is the implicit-function derivative of the IK solution.

Which solution: the controller's (``controller_ik``). A pose target becomes the solution nearest
the seed (``qnear``, else the current joints) by the sum of squared joint differences, over the
eight closed-form branches of the UR arm and every 2 pi turn of each joint within UR's own joint
limits (the URDF's +-2 pi, not the job's planning elbow limit of +-pi). ``ik_solutions`` lists
them all, nearest first: the output check certifies every solution within ``IK_MARGIN`` of the
nearest as one the robot may take as well (UR staff on the forum: the rule "is a bit more
complicated" than the plain sum). Only where a ``valid`` test is given (the goal of a planned
motion, which its via-points lead to) is another solution searched for; then solutions are
cached per call site (``cache``/``key``) and the solve is retried where the seeded one fails,
with spidp's one retry policy (``spidp.planner.robot.IK_RETRY``).
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Any, Callable, MutableMapping

import torch
from torch import Tensor

from spidp.lang.diagnostics import InfeasibleError
from spidp.planner.lie import rotation_error
from spidp.planner.robot import IK_RETRY, UR_DH, Attachment, Robot, ur_analytic_ik
from spidp.shadow.memo import remembered
from spidp.shadow.skill import SkillContext

IK_MARGIN = 0.1   # rad of joint distance: a solution this close to the nearest one's distance may be the controller's choice too


@lru_cache(maxsize=None)
def _urdf_limits(model: str) -> tuple[Tensor, Tensor]:
    arm = Robot.ur(model)
    return arm.lower.clone(), arm.upper.clone()


def controller_limits(robot) -> tuple[Tensor, Tensor]:
    """The joint limits the controller turns joints within: UR's own (the shipped URDF's, +-2 pi;
    +-4 turns for a UR3's wrist 3), whatever planning limit the job's robot carries."""
    if robot.analytic_dh is not None and robot.name in UR_DH:
        return _urdf_limits(robot.name)
    return robot.lower.detach().cpu(), robot.upper.detach().cpu()


def _branches(robot, pose: Tensor, tol: float) -> tuple[Tensor, Tensor, Tensor]:
    """The 8 closed-form branches of ``pose`` (B, 4, 4), polished where approximate: the joints
    (8, B, dof; zeros where a branch does not reach), which reach and which solve the pose to
    ``tol``. A function of the pose alone (``ik_solutions`` remembers it per call site)."""
    b = pose.shape[0]
    flange = pose @ torch.linalg.inv(robot.tcp_offset.to(pose))
    branches = ur_analytic_ik(flange, robot.analytic_dh)                     # (8, B, dof)
    reach = ~torch.isnan(branches).any(-1)
    q = torch.where(reach[..., None], branches, 0.0)   # FK is row by row: what stands for a miss changes no hit
    target = pose.expand(8, b, 4, 4)
    tcp = robot.tcp_pose(q)
    e = torch.cat((target[..., :3, 3] - tcp[..., :3, 3], rotation_error(tcp[..., :3, :3], target[..., :3, :3])), -1)
    ok = reach & ((e * e).sum(-1) < tol)
    rough = reach & ~ok                # near a singular wrist the closed form is approximate: polish it
    if bool(rough.any()):
        fixed, conv = robot.inverse_kinematics(target[rough], q[rough], tol=tol)
        q[rough] = fixed
        ok[rough] = conv & ((fixed - branches[rough]).abs().amax(-1) < 1e-3)
    return q, reach, ok


def ik_solutions(robot, pose: Tensor, qnear: Tensor, tol: float = 1e-10,
                 cache: MutableMapping[Any, Any] | None = None, key: Any = None) -> tuple[Tensor, Tensor]:
    """Every solution of ``pose`` (B, 4, 4) the controller can choose, sorted by joint distance
    (root of the sum of squares) to ``qnear`` (B, dof): the 8 closed-form branches, each joint
    on its two turns nearest ``qnear`` within ``controller_limits``. Returns the solutions
    (B, M, dof) and their distances (B, M), inf where a branch does not reach the pose. A robot
    without a closed form gives the one solution ``Robot.inverse_kinematics`` finds from ``qnear``.
    With a ``cache``, the branches of the last pose at call site ``key`` are remembered: an
    optimizer step that moves only the seed (the joints the motion starts from) solves no pose."""
    with torch.no_grad():
        pose, qnear = pose.detach(), qnear.detach()
        b = pose.shape[0]
        if robot.analytic_dh is None or robot.dof != 6:
            q, ok = robot.inverse_kinematics(pose, qnear, tol=tol)
            dist = torch.where(ok, (q - qnear).norm(dim=-1), math.inf)
            return q[:, None], dist[:, None]
        q, reach, ok = remembered(cache, ("ik branches", key), (robot, pose, tol), lambda: _branches(robot, pose, tol))
        q = torch.where(reach[..., None], q, qnear[None])
        lo, hi = (x.to(q) for x in controller_limits(robot))
        two_pi = 2 * math.pi
        k0 = torch.round((qnear[None] - q) / two_pi)
        turns = torch.stack([q + two_pi * (k0 + d) for d in (-1.0, 0.0, 1.0)], -1)   # (8, B, dof, 3)
        inside = (turns >= lo[..., None] - 1e-9) & (turns <= hi[..., None] + 1e-9)
        gap = torch.where(inside, (turns - qnear[None, ..., None]).abs(), math.inf)
        order = gap.argsort(-1)[..., :2]                                          # the two nearest turns
        pick = torch.gather(turns, -1, order)                                      # (8, B, dof, 2)
        pick_gap = torch.gather(gap, -1, order)
        combos = torch.cartesian_prod(*[torch.arange(2)] * robot.dof).to(q.device)   # (64, dof)
        idx = combos.T[None, None].expand(8, b, robot.dof, len(combos))
        cand = torch.gather(pick, -1, idx).permute(0, 3, 1, 2)                    # (8, 64, B, dof)
        cgap = torch.gather(pick_gap, -1, idx).permute(0, 3, 1, 2)
        dist = torch.where(torch.isfinite(cgap).all(-1), (cgap * cgap).sum(-1).sqrt(), math.inf)
        dist = torch.where(ok[:, None], dist, math.inf)
        cand = cand.reshape(-1, b, robot.dof).transpose(0, 1)                     # (B, 512, dof)
        dist = dist.reshape(-1, b).T
        dist, order = dist.sort(-1)
        return torch.gather(cand, 1, order[..., None].expand(-1, -1, robot.dof)), dist


def controller_ik(robot, pose: Tensor, qnear: Tensor, tol: float = 1e-10,
                  cache: MutableMapping[Any, Any] | None = None, key: Any = None) -> tuple[Tensor, Tensor]:
    """The controller's solution of ``pose`` (B, 4, 4): nearest ``qnear`` (B, dof) by the sum of
    squared joint differences (``ik_solutions``, with its ``cache`` and ``key``); ``ok`` (B,)
    False where there is none."""
    q, dist = ik_solutions(robot, pose, qnear, tol, cache, key)
    return q[:, 0], torch.isfinite(dist[:, 0])


def solve_ik(robot: Robot, pose: Tensor, seed: Tensor, what: str = "target pose", tol: float = 1e-12,
             cache: MutableMapping[Any, Tensor] | None = None, key: Any = None,
             valid: Callable[[Tensor], Tensor] | None = None, strict: bool = True) -> Tensor:
    """Joint configuration (K, dof) reaching ``pose`` (K, 4, 4): the controller's choice from
    ``seed`` (K, dof; ``controller_ik``).

    ``valid(q) -> bool (...)`` (e.g. collision-free, for the goal of a planned motion) rejects
    solutions; then other IK branches are searched (from the call site's cached solution), and
    when none is valid the nearest solution is used unless ``strict``. Raises
    ``InfeasibleError`` when no (valid) solution is found, naming ``what`` and the residual
    position error."""
    with torch.no_grad():
        p, s = pose.detach(), seed.detach()
        batch = p.shape[:-2]
        flat_p, flat_s = p.reshape(-1, 4, 4), s.expand(*batch, s.shape[-1]).reshape(-1, s.shape[-1])
        # the same pose from the same seed as the last outer iteration (nothing free moved it): the same solution
        q_star, ok = remembered(cache, ("controller_ik", key), (robot, flat_p, flat_s, tol),
                                lambda: controller_ik(robot, flat_p, flat_s, tol, cache, key))
        q_star, ok = q_star.reshape(*batch, -1), ok.reshape(batch)
        if valid is not None:          # a planned goal: another solution where the controller's is not valid
            ok = ok & valid(q_star)
            if not bool(ok.all()) and cache is not None and key in cache and cache[key].shape == s.shape:
                q_c, ok_c = robot.inverse_kinematics(p, cache[key], tol=tol, max_iters=IK_RETRY.max_iters)
                ok_c = ok_c & valid(q_c) & ~ok
                q_star, ok = torch.where(ok_c[..., None], q_c, q_star), ok | ok_c
        if not bool(ok.all()) and (valid is not None or robot.analytic_dh is None):
            q_retry, ok_retry = robot.retry_ik(p, seed.detach(), IK_RETRY, valid, tol)
            q_star = torch.where(ok[..., None], q_star, q_retry)
            ok = ok | ok_retry
        if not bool(ok.all()) and valid is not None:
            q_any, ok_any = robot.retry_ik(p, seed.detach(), IK_RETRY, None, tol)
            if bool(ok_any.all()) and strict:
                raise InfeasibleError(f"{what}: every inverse-kinematics solution found is in collision")
            q_star = torch.where(ok[..., None], q_star, q_any)  # not strict: the nearest one, valid or not
            ok = ok | ok_any
        if not bool(ok.all()):
            raise _unreachable(robot, p[~ok][0], q_star[~ok][0], what)
        if cache is not None:
            cache[key] = q_star
    if not pose.requires_grad:
        return q_star
    tcp, jac = robot.tcp_jacobian(q_star)
    e = torch.cat((pose[..., :3, 3] - tcp[..., :3, 3], rotation_error(tcp[..., :3, :3], pose[..., :3, :3])), -1)
    step = torch.linalg.lstsq(jac, e.unsqueeze(-1)).solution.squeeze(-1)
    return q_star + step


def reach(robot) -> tuple[Tensor, float]:
    """The centre of the arm's workspace (the shoulder joint's origin) and the largest distance
    of the TCP from it over the joint ranges (sampled densely; cached on the robot)."""
    cached = robot.__dict__.get("_reach")
    if cached is None:
        gen = torch.Generator().manual_seed(0)
        lo, hi = robot.lower.double().cpu(), robot.upper.double().cpu()
        q = lo + torch.rand(20000, robot.dof, generator=gen, dtype=torch.float64) * (hi - lo)
        frames = robot.to(device="cpu", dtype=torch.float64).fk(q)
        centre = frames[0, 1, :3, 3]       # joint 2 (shoulder lift) turns about this point
        cached = (centre, float((frames[:, -1, :3, 3] - centre).norm(dim=-1).max()))
        robot.__dict__["_reach"] = cached
    return cached


def _unreachable(robot, pose: Tensor, q: Tensor, what: str) -> InfeasibleError:
    """Why a pose has no IK solution: out of reach (by how far), or reachable in position but
    not in that orientation (with the residual error)."""
    centre, radius = reach(robot)
    target = pose[:3, 3].detach().double().cpu()
    beyond = float((target - centre).norm()) - radius
    if beyond > 0:
        return InfeasibleError(f"{what} is out of reach of {robot.name}: {beyond * 1000:.0f} mm beyond its "
                               f"workspace ({radius:.3f} m from the shoulder)",
                               notes=[f"target position {[round(float(v), 4) for v in target]} (base frame, m)"])
    err = float((robot.tcp_pose(q)[:3, 3] - pose[:3, 3]).norm())
    return InfeasibleError(f"{what} is not reachable by {robot.name} in that orientation: inverse kinematics "
                           f"left {err * 1000:.1f} mm of position error",
                           notes=["the position is inside the workspace; try another tool orientation"])


def collision_free(ctx: SkillContext, attachment: Attachment | None = None, margin: float = 0.0) -> Callable[[Tensor], Tensor] | None:
    """A ``valid`` test for :func:`solve_ik`: every robot sphere clear of the scene's SDF by
    ``margin``; None when the context has no scene."""
    if ctx.sdf is None:
        return None

    def valid(q: Tensor) -> Tensor:
        centers, radii = ctx.robot.spheres(q, attachment)
        return ((ctx.sdf.query(centers)[0] - radii) > margin).all(-1)

    return valid
