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

from typing import Any, MutableMapping

import torch
from torch import Tensor

from .diagnostics import InfeasibleError
from .planner.lie import rotation_error


def _solve(robot, pose: Tensor, seed: Tensor, random_seeds: int, tol: float) -> tuple[Tensor, Tensor]:
    return robot.inverse_kinematics(pose, seed, n_random_seeds=random_seeds, tol=tol, max_iters=100,
                                    generator=torch.Generator().manual_seed(0))


def solve_ik(robot, pose: Tensor, seed: Tensor, what: str = "target pose", tol: float = 1e-12,
             cache: MutableMapping[Any, Tensor] | None = None, key: Any = None) -> Tensor:
    """Joint configuration (K, dof) reaching ``pose`` (K, 4, 4), nearest to ``seed`` (K, dof).

    Raises ``InfeasibleError`` when the pose cannot be reached, naming ``what`` and the
    residual position error."""
    with torch.no_grad():
        p, s = pose.detach(), seed.detach()
        if cache is not None and key in cache and cache[key].shape == s.shape:
            s = cache[key]
        q_star, ok = _solve(robot, p, s, 0, tol)
        if not bool(ok.all()):
            q_retry, ok_retry = _solve(robot, p, seed.detach(), 8, tol)
            q_star = torch.where(ok[..., None], q_star, q_retry)
            ok = ok | ok_retry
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
