"""Planned motions inside the shadow program: DGPMP2-ND in the forward pass.

One call plans the K multi-start variants of a statement as one batch. The previous outer
iteration's plan (cached per statement and start index) warm-starts the next one, as in the
paper. The duration of a planned motion is that of what is written for it, as the controller
runs it: its via-points and blend radii (``spidp.shadow.viachain``: the fastest chain within
the TCP tolerance of the plan) run as consecutive blended joint moves
(``spidp.shadow.blends``), at the statement's ``v``/``a`` for a joint-space statement (movej,
MoveArm; rad/s) and at movej's defaults for a tool-space one planned on request (movel,
Approach, Transfer, Depart: their ``v`` is m/s, and the via-points are joint moves), whose goal
is then the last via-point. The duration is differentiable in the plan (and through it in the
target) and in ``v`` and ``a``; the choice of via-points is not (it is a choice). The
clearance term is sampled on that executed chain.

The demonstration and the number of waypoints come from the statement's options (annotations,
the ``[plan]`` table), else from the skill's own arguments (``demonstration=``, ``waypoints=``):
a demonstration is a CSV file of TCP poses (``spidp.planner.demonstrations.load_demo_csv``; a relative
path is taken from the working directory) or joint configurations (M, dof), turned into TCP
poses by forward kinematics.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError
from spidp.params.defaults import movej_defaults
from spidp.planner.dgpmp2 import plan
from spidp.planner.problem import PlannerConfig, PlanProblem
from spidp.planner.demonstrations import as_poses, load_demo_csv, resample_poses
from spidp.shadow.blends import DT, Chain, joint_chain, tcp_positions
from spidp.shadow.clearance import path_clearance
from spidp.shadow.memo import keep, recall, segment, segment_parts
from spidp.shadow.trapezoid import synchronized_speed, trapezoid_duration
from spidp.shadow.skill import RobotState, SkillContext, SkillOutput, Statement
from spidp.shadow.viachain import STRIDE, TIE, TOLERANCE, PlanPath, ViaChain, choose, deviation

DEFAULT_WAYPOINTS = 32
RECHOOSE = 1.25     # while optimizing, a via-chain is chosen afresh once the plan moves it this far past the tolerance
SETTLED = 1e-9      # rad (and rad/s): a warm start whose last step is smaller has settled (see plan_motion)


def _demo(stmt: Statement, ctx: SkillContext, arg: Any = None) -> Tensor | None:
    path = stmt.options.get("demo") or (arg if isinstance(arg, str) else None)
    if path:
        path = Path(stmt.options.get("base_dir", ".")) / path  # relative to the program's folder
        key = ("demo", str(path))
        if key not in ctx.cache:
            ctx.cache[key] = load_demo_csv(path, dtype=ctx.dtype)[0].to(ctx.device)
        return ctx.cache[key]
    if arg is None or isinstance(arg, (str, bool)):
        return None
    q = ctx.tensor(arg)
    if q.numel() == 0 or q.numel() % ctx.robot.dof:
        raise ConfigError(f"{stmt.name} at line {stmt.line}: a demonstration must be a CSV file or a list of "
                          f"{ctx.robot.dof}-joint configurations, got {q.numel()} numbers")
    return ctx.robot.tcp_pose(q.reshape(-1, ctx.robot.dof))


def _waypoints(stmt: Statement, arg: Any, ctx: SkillContext) -> int:
    """The statement's option, else the skill's argument, else ``[planner] waypoints``, else 32."""
    n = stmt.options.get("waypoints")
    if n is None and arg is not None:
        n = arg.flatten()[0].item() if isinstance(arg, Tensor) else arg
    if n is None:
        n = ctx.waypoints
    return int(n) if n is not None else DEFAULT_WAYPOINTS


def plan_motion(stmt: Statement, state: RobotState, q_goal: Tensor, pose: Tensor | None,
                v: Tensor, a: Tensor, ctx: SkillContext, demo: Any = None, waypoints: Any = None,
                tool_space: bool = False, r: Tensor | None = None) -> SkillOutput:
    """Plan from ``state.q`` to the target (a pose, else ``q_goal``) for each of the K variants.

    ``demo`` and ``waypoints`` are the skill's own arguments (the statement's options win);
    ``tool_space``: the statement moves the tool (its ``v``/``a`` in m/s, m/s^2), so its
    via-points run at movej's defaults and its goal is the last via-point; ``r`` is the
    statement's own blend radius (into the motion after it).

    While the optimizer iterates, a motion whose problem no free value reaches (the same start,
    goal, speeds and held object as in the last iteration, none with a gradient) and whose last
    warm start settled (every plan converged with a last step under ``SETTLED``) keeps that
    segment: planning it again from there moves the plan by round-off only."""
    # a tool-space statement's v, a only set the planner's time estimate (without gradient): their values count
    speeds = (v.detach(), a.detach()) if tool_space else (v, a)
    inputs = (stmt, state.q, state.attachment, q_goal, pose, *speeds, demo, waypoints, tool_space, r)
    key = ("settled plan", stmt.index)
    if torch.is_grad_enabled():
        kept = recall(ctx.cache, key, inputs)
        if kept is not None:
            return segment(kept)
    out, warm = _plan_motion(stmt, state, q_goal, pose, v, a, ctx, demo, waypoints, tool_space, r)
    settled = warm and all(p.converged and p.final_step < SETTLED for p in out.plan)
    keep(ctx.cache, key, inputs, segment_parts(out) if settled and torch.is_grad_enabled() else None)
    return out


def _plan_motion(stmt: Statement, state: RobotState, q_goal: Tensor, pose: Tensor | None,
                 v: Tensor, a: Tensor, ctx: SkillContext, demo: Any, waypoints: Any,
                 tool_space: bool, r: Tensor | None) -> tuple[SkillOutput, bool]:
    """``plan_motion``'s segment, and whether every plan was warm-started."""
    robot = ctx.robot
    k = state.q.shape[0]
    n = _waypoints(stmt, waypoints, ctx)
    config = ctx.planner_config or PlannerConfig()
    demo = _demo(stmt, ctx, demo)
    with torch.no_grad():
        if tool_space:
            straight = (robot.tcp_pose(q_goal)[:, :3, 3] - robot.tcp_pose(state.q)[:, :3, 3]).norm(dim=-1)
            v_est = v
        else:
            straight, v_est = synchronized_speed((q_goal - state.q).abs(), v, robot.max_velocity)
        est = trapezoid_duration(straight, v_est, a).clamp_min(0.2)
    def straight(i: int) -> Tensor:
        s = torch.linspace(0.0, 1.0, n, dtype=ctx.dtype, device=ctx.device)[:, None]
        q0, q1 = state.q[i].detach(), q_goal[i].detach()
        qd = ((q1 - q0) / float(est[i])).expand(n, -1)
        return torch.cat((q0 + s * (q1 - q0), qd), -1)

    def problem(i: int, init: Tensor) -> PlanProblem:
        # The goal is the skill's IK solution (differentiable in the target pose through
        # spidp.ikgrad, and checked collision-free there), so the planner cannot pick another
        # IK branch than the one the rest of the program chains from.
        return PlanProblem(start=state.q[i], goal_q=q_goal[i], duration=float(est[i]), n_waypoints=n, sdf=ctx.sdf,
                           attachment=state.attachment, demo=demo, init=init)

    warm = [ctx.cache.get(("plan", stmt.index, i)) for i in range(k)]
    results = plan(robot, [problem(i, straight(i) if w is None else w) for i, w in enumerate(warm)], config)
    # The motion as it is written (a via-point block, then the statement) and run by the controller.
    if tool_space:   # its via-points are joint moves: at movej's defaults (its own v, a are m/s)
        default_a, default_v = movej_defaults()
        v, a = ctx.tensor(default_v).expand(k), ctx.tensor(default_a).expand(k)
    tolerance = float(stmt.options.get("tolerance", ctx.tolerance if ctx.tolerance is not None else TOLERANCE))
    final_r = 0.0 if r is None or tool_space else float(r.flatten()[0])
    positions = tcp_positions(robot)
    vmax = robot.max_velocity.to(state.q)
    chosen: list[ViaChain | None] = [None] * k
    if not torch.is_grad_enabled() and any(w is not None for w in warm):
        # The result that is written: the plan warm-started from the last iteration, or planned
        # afresh as the first iteration was, whichever is written faster (a plan collision-free
        # by the planner's model first), so the written program is never worse than the
        # objective the optimizer kept for the same values.
        fresh = plan(robot, [problem(i, straight(i)) for i in range(k)], config)
        for i in range(k):
            kept = (results[i], choose(positions, results[i].q, v[i], a[i], vmax, tolerance, final_r))
            other = (fresh[i], choose(positions, fresh[i].q, v[i], a[i], vmax, tolerance, final_r))
            results[i], chosen[i] = other if _written_faster(other, kept) else kept
    for i, res in enumerate(results):
        ctx.cache[("plan", stmt.index, i)] = torch.cat((res.q, res.qd), -1).detach()
    q = torch.stack([r.q for r in results])                               # (K, n, dof)
    chains, durations, paths = [], [], []
    for i in range(k):
        chain, run = _written(stmt, i, q[i], v[i], a[i], tolerance, final_r, positions, vmax, ctx, chosen[i])
        # a tool-space statement runs from its goal (the last via-point) to its goal: one control cycle
        durations.append(run.duration + (DT if tool_space else 0.0))
        paths.append(torch.cat((q[i, :1], run.path[::STRIDE], run.path[-1:])))
        chains.append(chain)
    duration = torch.stack(durations)
    terms = {}
    if ctx.sdf is not None:
        terms["clearance"] = torch.cat([path_clearance(p[None], state.attachment, ctx) for p in paths])
    tcp = robot.tcp_pose(q)
    if demo is not None:  # mean squared TCP distance (m^2) from the demonstration, resampled to the path
        ref = resample_poses(as_poses(demo), n)[..., :3, 3]
        terms["demonstration"] = (tcp[..., :3, 3] - ref[None]).pow(2).sum(-1).mean(-1)
    return SkillOutput(q=q, tcp=tcp, wrench=q.new_zeros(k, n, 6), duration=duration,
                       success=q.new_ones(k), end=RobotState(q[:, -1], state.attachment, state.holding),
                       terms=terms, plan=results, via=chains), all(w is not None for w in warm)


def _written(stmt: Statement, i: int, q: Tensor, v: Tensor, a: Tensor, tolerance: float, final_r: float,
             positions, vmax: Tensor, ctx: SkillContext, chain: ViaChain | None = None) -> tuple[ViaChain, Chain]:
    """How start ``i`` of the planned motion is written (``spidp.shadow.viachain``) and that chain
    run as the controller runs it (differentiable). While the optimizer iterates (gradients on),
    last iteration's via-points and radii are kept as long as they stay within ``RECHOOSE`` times
    the tolerance of the new plan: the time they give differs from a fresh choice's by little,
    and choosing costs more than the rest of the motion. A forward pass without gradients (the
    result that is written) always chooses afresh (or takes ``chain``, chosen on ``q`` already)."""
    key = ("via", stmt.index, i)
    last = ctx.cache.get(key)
    if chain is None and torch.is_grad_enabled() and last is not None and last.tolerance == tolerance \
            and last.kept[-1] == len(q) - 1 and float(last.radii[-1]) == final_r:
        run = joint_chain(positions, q[0], last.points(q)[1:], last.radii, v, a, vmax)
        with torch.no_grad():
            dev = deviation(positions, q[0].detach(), _detached(run), PlanPath(positions, q))[0]
        if dev <= RECHOOSE * tolerance:
            return last, run
    chain = chain or choose(positions, q.detach(), v.detach(), a.detach(), vmax, tolerance, final_r)
    ctx.cache[key] = chain
    return chain, joint_chain(positions, q[0], chain.points(q)[1:], chain.radii, v, a, vmax)


def _written_faster(a: tuple[Any, ViaChain], b: tuple[Any, ViaChain]) -> bool:
    """Whether plan ``a`` (with its via-chain) is written better than ``b``: collision-free by the
    planner's model where ``b`` is not, else faster by more than ``TIE`` (times that differ by float
    noise are a tie, and a tie keeps ``b``: the choice must not follow the last bits)."""
    if bool(a[0].collision_free) != bool(b[0].collision_free):
        return bool(a[0].collision_free)
    return a[1].duration < b[1].duration - TIE


def _detached(run: Chain) -> Chain:
    return Chain(run.durations.detach(), run.path.detach(), run.owner, run.blended, run.stops)
