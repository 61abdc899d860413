"""Inverse kinematics whose result is differentiable in the target pose.

The pose is solved without gradient (damped least squares in ``Robot.inverse_kinematics``);
the gradient is then attached by one Gauss-Newton step taken at the solution,
``q = q* + J(q*)^+ e(q*, pose)``. At a solution ``e = 0``, so the value is unchanged, and
``dq/dpose = J^+ de/dpose`` is the implicit-function derivative of the IK solution.

Solutions are cached per call site (``cache``/``key``): the next outer iteration seeds from
the last solution, which keeps the robot on the same IK branch and converges in a few steps.
Random restarts are tried only when the seeded solve fails.
"""
from __future__ import annotations

import math
from typing import Any, Callable, MutableMapping

import torch
from torch import Tensor

from spidp.lang.diagnostics import InfeasibleError
from spidp.planner.lie import rotation_error


def _solve(robot, pose: Tensor, seed: Tensor, random_seeds: int, tol: float) -> tuple[Tensor, Tensor]:
    return robot.inverse_kinematics(pose, seed, n_random_seeds=random_seeds, tol=tol, max_iters=100,
                                    generator=torch.Generator().manual_seed(0))


RESTARTS = 24


def _restarts(robot, pose: Tensor, seed: Tensor, tol: float, valid: Callable[[Tensor], Tensor] | None):
    """Solve from ``RESTARTS`` seeds (the given one turned about joint 1 in steps, plus uniform
    random ones) and keep, per problem, the converged (and ``valid``) solution nearest ``seed``."""
    gen = torch.Generator().manual_seed(0)
    n = RESTARTS
    seeds = seed.expand(n, *seed.shape).clone()
    turns = torch.linspace(-math.pi, math.pi, n // 2 + 1, dtype=seed.dtype)[:-1].to(seed.device)
    seeds[: n // 2, ..., 0] = seeds[: n // 2, ..., 0] + turns.view(-1, *([1] * (seed.dim() - 1)))
    lo, hi = robot.lower.to(seed), robot.upper.to(seed)
    u = torch.rand(n - n // 2, *seed.shape, generator=gen, dtype=torch.float64).to(seed)
    seeds[n // 2:] = lo + u * (hi - lo)
    q, ok = robot.inverse_kinematics(pose.expand(n, *pose.shape), seeds, tol=tol, max_iters=100)
    if valid is not None:
        ok = ok & valid(q)
    dist = (q - seed).abs().sum(-1) + torch.where(ok, 0.0, math.inf)
    best = dist.argmin(0)
    pick = torch.gather(q, 0, best[None, ..., None].expand(1, *q.shape[1:])).squeeze(0)
    return pick, torch.gather(ok, 0, best[None]).squeeze(0)


def solve_ik(robot, pose: Tensor, seed: Tensor, what: str = "target pose", tol: float = 1e-12,
             cache: MutableMapping[Any, Tensor] | None = None, key: Any = None,
             valid: Callable[[Tensor], Tensor] | None = None, strict: bool = True) -> Tensor:
    """Joint configuration (K, dof) reaching ``pose`` (K, 4, 4), nearest to ``seed`` (K, dof).

    ``valid(q) -> bool (...)`` (e.g. collision-free) rejects solutions; then other IK branches
    are searched, and when none is valid the nearest solution is used unless ``strict``. Raises ``InfeasibleError`` when no (valid) solution is found, naming ``what``
    and the residual position error."""
    with torch.no_grad():
        p, s = pose.detach(), seed.detach()
        if cache is not None and key in cache and cache[key].shape == s.shape:
            s = cache[key]
        q_star, ok = _solve(robot, p, s, 0, tol)
        if valid is not None:
            ok = ok & valid(q_star)
        if not bool(ok.all()):
            q_retry, ok_retry = _restarts(robot, p, seed.detach(), tol, valid)
            q_star = torch.where(ok[..., None], q_star, q_retry)
            ok = ok | ok_retry
        if not bool(ok.all()) and valid is not None:
            q_any, ok_any = _restarts(robot, p, seed.detach(), tol, None)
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


def collision_free(ctx, attachment=None, margin: float = 0.0) -> Callable[[Tensor], Tensor] | None:
    """A ``valid`` test for :func:`solve_ik`: every robot sphere clear of the scene's SDF by
    ``margin``; None when the context has no scene."""
    if getattr(ctx, "sdf", None) is None:
        return None

    def valid(q: Tensor) -> Tensor:
        centers, radii = ctx.robot.spheres(q, attachment)
        return ((ctx.sdf.query(centers)[0] - radii) > margin).all(-1)

    return valid
