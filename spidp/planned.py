"""Planned motions inside the shadow program: DGPMP2-ND in the forward pass.

One call plans the K multi-start variants of a statement as one batch. The previous outer
iteration's plan (cached per statement and start index) warm-starts the next one, as in the
paper. The duration of a planned motion follows the trapezoidal profile on the leading joint's
path length, so a shorter planned path is a faster motion.
"""
from __future__ import annotations

import torch
from torch import Tensor

from .planner.dgpmp2 import PlannerConfig, PlanProblem, plan
from .planner.demo import load_demo_csv
from .profile import trapezoid_duration
from .skill import RobotState, SkillContext, SkillOutput, Statement

DEFAULT_WAYPOINTS = 32


def _demo(stmt: Statement, ctx: SkillContext) -> Tensor | None:
    path = stmt.options.get("demo")
    if not path:
        return None
    key = ("demo", str(path))
    if key not in ctx.cache:
        ctx.cache[key] = load_demo_csv(path, dtype=ctx.dtype)[0].to(ctx.device)
    return ctx.cache[key]


def plan_motion(stmt: Statement, state: RobotState, q_goal: Tensor, pose: Tensor | None,
                v: Tensor, a: Tensor, ctx: SkillContext) -> SkillOutput:
    """Plan from ``state.q`` to the target (a pose, else ``q_goal``) for each of the K variants."""
    robot = ctx.robot
    k = state.q.shape[0]
    n = int(stmt.options.get("waypoints", DEFAULT_WAYPOINTS))
    config = ctx.planner_config or PlannerConfig()
    demo = _demo(stmt, ctx)
    with torch.no_grad():
        straight = (q_goal - state.q).abs().amax(-1)
        est = trapezoid_duration(straight, v, a).clamp_min(0.2)
    problems = []
    for i in range(k):
        init = ctx.cache.get(("plan", stmt.index, i))
        if init is None:
            s = torch.linspace(0.0, 1.0, n, dtype=ctx.dtype, device=ctx.device)[:, None]
            q0, q1 = state.q[i].detach(), q_goal[i].detach()
            qd = ((q1 - q0) / float(est[i])).expand(n, -1)
            init = torch.cat((q0 + s * (q1 - q0), qd), -1)
        problems.append(PlanProblem(start=state.q[i], goal_q=None if pose is not None else q_goal[i],
                                    goal_pose=pose[i] if pose is not None else None, duration=float(est[i]),
                                    n_waypoints=n, sdf=ctx.sdf, attachment=state.attachment, demo=demo,
                                    init=init))
    results = plan(robot, problems, config)
    for i, res in enumerate(results):
        ctx.cache[("plan", stmt.index, i)] = torch.cat((res.q, res.qd), -1).detach()
    q = torch.stack([r.q for r in results])                               # (K, n, dof)
    path_len = (q[:, 1:] - q[:, :-1]).abs().sum(1).amax(-1)
    duration = trapezoid_duration(path_len, v, a)
    terms = {}
    if ctx.sdf is not None:
        centers, radii = robot.spheres(q, state.attachment)
        dist, _ = ctx.sdf.query(centers)
        clearance = dist - radii
        terms["clearance"] = -0.005 * torch.logsumexp(-clearance.flatten(1) / 0.005, dim=-1)
    return SkillOutput(q=q, tcp=robot.tcp_pose(q), wrench=q.new_zeros(k, n, 6), duration=duration,
                       success=q.new_ones(k), end=RobotState(q[:, -1], state.attachment, state.holding),
                       terms=terms, plan=results)
