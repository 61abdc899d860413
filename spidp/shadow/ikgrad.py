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
            err = (robot.tcp_pose(q_star)[..., :3, 3] - p[..., :3, 3]).norm(dim=-1).max()
            raise InfeasibleError(f"{what} is out of reach of {robot.name}: inverse kinematics left "
                                  f"{float(err) * 1000:.1f} mm of position error")
        if cache is not None:
            cache[key] = q_star
    if not pose.requires_grad:
        return q_star
    tcp, jac = robot.tcp_jacobian(q_star)
    e = torch.cat((pose[..., :3, 3] - tcp[..., :3, 3], rotation_error(tcp[..., :3, :3], pose[..., :3, :3])), -1)
    step = torch.linalg.lstsq(jac, e.unsqueeze(-1)).solution.squeeze(-1)
    return q_star + step


def collision_free(ctx, attachment=None, margin: float = 0.0) -> Callable[[Tensor], Tensor] | None:
    """A ``valid`` test for :func:`solve_ik`: every robot sphere clear of the scene's SDF by
    ``margin``; None when the context has no scene."""
    if getattr(ctx, "sdf", None) is None:
        return None

    def valid(q: Tensor) -> Tensor:
        centers, radii = ctx.robot.spheres(q, attachment)
        return ((ctx.sdf.query(centers)[0] - radii) > margin).all(-1)

    return valid
