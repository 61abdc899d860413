"""DGPMP2-ND: batched Gauss-Newton trajectory optimization on a factor graph, differentiable.

Each iteration linearizes all factors at the current trajectory (``linearize``), solves the
block-tridiagonal system ``(K^-1 + H^T W H) dtheta = -(K^-1 (theta - mu) + H^T W h)`` (here the
GP prior, start and goal priors form ``K^-1``; ``blocktri``) and steps ``theta += r * dtheta``
per problem. Problems are batched: they are grouped by (waypoint count, attachment) and each
group is one batched solve (``batch``); inside a group every problem keeps its own step rate,
stopping state and scene (SDF queries are grouped by SDF object). Two gradient modes:
``unrolled`` (autograd through every iteration) and ``implicit`` (no-grad iterations, then one
adjoint solve at the solution through the optimality residual). The collision hinge acts on the
waypoints and on GP-interpolated states between them (``collision``), in phases: this module.
Problems, settings and results are in ``problem``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError
from .batch import Batch, prepare, robot_like, subset, validate
from .blocktri import BlockTriFactor, _BlockTriSolve, band_default, damp, factor, factor_band, solve
from .collision import Interp, Support, interp_check, regroup
from .lie import so3_log
from .linearize import linearize
from .modes import no_grad_here, without_grad
from .nested import map_tensors
from .problem import PlannerConfig, PlanResult
from .stopping import stopping
from .threads import cpu_threads

__all__ = ["plan"]


def plan(robot, problems: list, config: PlannerConfig | None = None) -> list[PlanResult]:
    """Plan every problem in one batched solve per (waypoint count, attachment) group."""
    config = config or PlannerConfig()
    if config.grad_mode not in ("implicit", "unrolled"):
        raise ConfigError(f"unknown planner grad_mode {config.grad_mode!r} (expected 'implicit' or 'unrolled')")
    if not problems:
        return []
    groups: dict[tuple[int, int], list[int]] = {}
    for i, p in enumerate(problems):
        validate(robot, p, i)
        groups.setdefault((p.n_waypoints, id(p.attachment)), []).append(i)
    results: list[PlanResult | None] = [None] * len(problems)
    ref = problems[0].start
    robot = robot_like(robot, ref.device, ref.dtype if ref.dtype.is_floating_point else torch.float64)
    with cpu_threads(config.cpu_threads if problems[0].start.device.type == "cpu" else None):
        for idx in groups.values():
            batch = prepare(robot, [problems[i] for i in idx], idx, config)
            for i, res in zip(idx, _solve(robot, batch, config)):
                results[i] = res
    return results  # type: ignore[return-value]


def _solve(robot, batch: Batch, cfg: PlannerConfig) -> list[PlanResult]:
    """Gauss-Newton iterations in phases (unless ``interp_from_start``; docs/planner.md):
    0, the waypoints only, until a stopping rule fires for every problem; then the interpolated
    states of each are checked, and a problem where they touch, or where their hinges cost more
    than rel_tol of the total (going on could lower it by more than the stopping rules accept),
    goes on with them from where it is (1); one that phase 1 leaves in contact starts over from
    its initialization with them (2). A warm start (``problem.init``), likely near an optimum
    with interpolated states, has them from its first iteration (2), as every problem has with
    ``interp_from_start``. Every phase has its own stopping state and ``j_max`` iterations."""
    robot = robot_like(robot, batch.start.device, batch.start.dtype)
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
    # (problems, phase, phase 1's: the interpolated states chosen where it starts, to ``regroup``)
    runs = [(~batch.warm, 0, None), (batch.warm, 2, None)] if two_phase else \
        [(everyone, 2 if cfg.interpolate else 0, None)]
    # each problem's waypoints where its last phase ended (``_evaluate``, exact): phase 1 and the
    # implicit gradient linearize there again, and with it as their prior they look up only the
    # spheres it does not prove out of the hinge's band (the same rows and clearances); they take
    # the interpolated states that evaluation chose too (the implicit gradient its active pairs)
    ends: Support | None = None
    active: Interp | None = None
    attach = cfg.grad_mode == "implicit" and bool(batch.inputs) and torch.is_grad_enabled()
    # Iterations nobody differentiates run in inference mode: torch then skips its autograd
    # bookkeeping on every call (~13 % of a CPU forward plan, which is mostly per-call overhead). Their
    # tensors leave through ``_normal``; the caches they may fill are made outside it (``prepare``).
    unrolled = cfg.grad_mode == "unrolled" and torch.is_grad_enabled()
    with torch.enable_grad() if unrolled else torch.inference_mode():
        while runs:
            which, phase, part = runs.pop(0)
            rows = which.nonzero().flatten()
            if rows.numel() == 0:
                continue
            chosen = regroup([part], batch.t) if part is not None else None
            whole = rows.numel() == b   # (a single plan's phases): the phase's results as they are
            sub = batch if whole else subset(batch, rows.tolist())
            start = (ends if whole else Support(*(x[rows] for x in ends))) if phase == 1 and ends is not None else None
            th, it, why, step, cost = _iterate(robot, sub, theta if whole else theta[rows], cfg, phase, start, chosen)
            theta = th if whole else theta.index_put((rows,), th)
            iters = iters + it if whole else iters.index_add(0, rows, it)
            reason, last_step = _put(reason, rows, why, whole), _put(last_step, rows, step, whole)
            th = th.detach()   # theta holds the graph; a restart below can then drop it
            interp_on = torch.full_like(interp_on, phase > 0) if whole else interp_on.index_fill(0, rows, phase > 0)
            end = _evaluate(robot, sub, th, cfg)   # the waypoints and the interpolated states
            for name, c in end.costs.items():
                costs[name] = _put(costs.get(name, c.new_zeros(b)), rows, c, whole)
            clearance, spacing = _put(clearance, rows, end.clearance, whole), _put(spacing, rows, end.spacing, whole)
            ends = end.support if whole else _merge(ends, rows, end.support, b)
            if attach:
                active = end.active if whole else regroup(
                    [(active, torch.arange(b, device=dev).index_fill(0, rows, -1)), (end.active, rows)], batch.t)
            if not two_phase or phase == 2 or not sub.sdf_groups:
                continue
            if phase == 0:
                go = (end.between <= 0) | (end.costs["collision_interp"] > cfg.rel_tol * cost)
            else:   # left in contact (at the waypoints or between): phase 2 from the initialization
                go = end.clearance <= 0
                restart = rows[go]
                if restart.numel() == b:   # every problem starts over: drop the graph of phases 0 and 1
                    theta = batch.init.clone()   # (its gradient would be zeros; unrolled, it held their iterations)
                else:
                    theta = theta.index_copy(0, restart, batch.init[restart])
            part = (end.interp, torch.where(go, go.cumsum(0) - 1, -1)) if phase == 0 else None
            runs.append((torch.zeros_like(which).index_fill(0, rows[go], True), phase + 1, part))
    if not unrolled:
        theta, iters, reason, last_step, clearance, spacing, interp_on, costs, ends, active = _normal(
            (theta, iters, reason, last_step, clearance, spacing, interp_on, costs, ends, active))
    if attach:
        theta = _attach_implicit(robot, batch, theta.detach(), cfg, interp_on, ends, active)
    return _results(robot, batch, theta, cfg, iters, reason, last_step, costs, clearance, spacing)


def _normal(x):
    """Tensors made in inference mode, nested in tuples, dicts and NamedTuples, as normal tensors
    (copies): autograd may save them (the implicit gradient) and callers may change them in place."""
    return map_tensors(lambda t: t.clone() if t.is_inference() else t, x)


class _End(NamedTuple):
    """Where a phase ends: every factor's cost (B,), the interpolated states' as
    ``collision_interp``; the smallest clearance over the waypoints (all spheres looked up) and
    the interpolated pairs, over the pairs alone (+inf: none), the spacing (B,), the
    waypoints' ``Support`` (None without an SDF) and the interpolated states chosen from it, with
    all their pairs and with the active ones (``collision.Checked``)."""

    costs: dict[str, Tensor]
    clearance: Tensor
    between: Tensor
    spacing: Tensor
    support: Support | None
    interp: Interp | None = None
    active: Interp | None = None


def _put(acc: Tensor, rows: Tensor, x: Tensor, whole: bool) -> Tensor:
    """``acc`` (B, ...) with its rows ``rows`` replaced by ``x``; ``x`` itself where they are all
    of them (``whole``: a single plan's phase, ~25 copies fewer)."""
    return x if whole else acc.index_copy(0, rows, x)


def _merge(acc: Support | None, rows: Tensor, sup: Support | None, b: int) -> Support | None:
    """``acc`` (B problems) with its rows ``rows`` replaced by ``sup``'s."""
    if sup is None:
        return acc
    if acc is None:
        acc = Support(*(x.new_zeros((b,) + x.shape[1:]) for x in sup))
    return Support(*(a.index_copy(0, rows, x) for a, x in zip(acc, sup)))


@without_grad
def _evaluate(robot, batch: Batch, theta: Tensor, cfg: PlannerConfig) -> _End:
    """All factors at ``theta`` with the waypoints looked up exactly, then the interpolated
    states (every problem's, chosen from those waypoints) checked without their normal equations."""
    none = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
    ne, _, clearance, spacing, support = linearize(robot, batch, theta, cfg, interp_on=none, normal=False)
    costs, between = dict(ne.costs), torch.full_like(clearance, math.inf)
    if support is None:
        return _End(costs, clearance, between, spacing, None)
    check = interp_check(robot, batch, theta, support, cfg)
    costs["collision_interp"] = check.cost
    return _End(costs, torch.minimum(clearance, check.clearance), check.clearance, check.spacing, support,
                check.interp, check.active)


def _iterate(robot, batch: Batch, theta: Tensor, cfg: PlannerConfig, phase: int,
             prior: Support | None = None,
             chosen: Interp | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One phase (``_solve``) of Gauss-Newton iterations from ``theta`` for every problem of
    ``batch``: the interpolated collision states off in phase 0, on otherwise; in phase 1 (going
    on from a stopped plan) the cost after the first step stands for the ``free_window`` past
    (``stopping``). Returns theta, the iterations, stop reasons, last full steps and the last
    linearization's total costs. ``prior``: the waypoints' ``Support`` at ``theta``, where known;
    ``chosen``: the interpolated states chosen from it, where known (``linearize``)."""
    b = theta.shape[0]
    dev = theta.device
    stop = stopping(cfg, theta, phase)
    # Stopped problems leave the batch at the next check (their state is written to the outputs,
    # differentiably: a stopped problem's theta no longer changes), so a batch runs at the cost of
    # its live problems.
    out = None     # [theta, iters, reason, last_step, last_cost] of the full batch, once some problem stopped
    live = torch.arange(b, device=dev)
    sub = batch
    # ``prior``, then the previous linearization's waypoints: interpolated states in the same FK pass
    off = None if phase > 0 else torch.zeros(b, dtype=torch.bool, device=dev)
    for j in range(cfg.j_max):
        ne, coll, clear, _, prior = linearize(robot, sub, theta, cfg, prior=prior, interp_on=off,
                                              chosen=chosen if j == 0 else None)
        x = _newton(ne, theta, cfg)
        theta = theta - stop.scaled(x)       # the step is -x
        with no_grad_here():
            stop.update(j, ne.total_cost(), coll, clear, torch.linalg.vector_norm(x, math.inf, dim=(1, 2)))
        if (j + 1) % stop.check_every:
            continue
        keep = stop.live()
        if keep is None:
            continue
        now = (theta, *stop.outputs())
        out = _scatter(out, live, now) if out is not None else list(now)
        if not keep:
            return tuple(out)
        rows = torch.tensor(keep, device=dev)
        theta, live = theta.index_select(0, rows), live.index_select(0, rows)
        stop.keep(keep)
        prior = Support(*(x.index_select(0, rows) if x is not None else None for x in prior)) \
            if prior is not None else None
        sub = subset(sub, keep)
        off = None if phase > 0 else off[rows]
    now = (theta, *stop.outputs())
    return tuple(_scatter(out, live, now)) if out is not None else now


def _factor(ne, like: Tensor, cfg: PlannerConfig) -> BlockTriFactor:
    """The factor of ``ne``'s damped system, a constant to autograd. On the CPU the band goes to
    LAPACK as the terms make it (``NormalEquations.lower_band``), without the blocks, and with
    each waypoint's variables interleaved, joint by joint: half-bandwidth n + 1 where no factor
    couples all of two waypoints, against 2n - 1 (``pbtrf`` 1.4x faster for one plan, 2.4x for a
    batch of 16)."""
    if band_default(like):
        return factor_band(ne.lower_band, (ne.b, ne.t, like.shape[-1]), like.dtype, cfg.damping, cfg.damping_mode,
                           order=ne.band_order, widths=ne.band_widths())
    dd, ll = ne.blocks()
    return factor(dd.detach(), ll.detach(), cfg.damping, cfg.damping_mode)


def _newton(ne, theta: Tensor, cfg: PlannerConfig) -> Tensor:
    """x of the Gauss-Newton step -x: the damped system of ``ne`` solved, differentiably in its
    blocks where autograd records (unrolled)."""
    if not torch.is_grad_enabled():
        return solve(_factor(ne, theta, cfg), ne.gradient())
    dd, ll, g = ne.assemble()
    with torch.no_grad():
        fac = factor(dd, ll, cfg.damping, cfg.damping_mode)
    if theta.requires_grad or dd.requires_grad or g.requires_grad:
        return _BlockTriSolve.apply(damp(dd, fac.damping, cfg.damping_mode), ll, g, fac)
    return solve(fac, g)


def _scatter(out: list, live: Tensor, vals: tuple) -> list:
    """Write the live problems' rows of each state tensor into the full-batch outputs."""
    if live.numel() == out[0].shape[0]:
        return list(vals)
    return [o.index_put((live,), v) for o, v in zip(out, vals)]


def _attach_implicit(robot, batch: Batch, theta: Tensor, cfg: PlannerConfig, interp_on: Tensor,
                     at: Support | None, active: Interp | None) -> Tensor:
    """theta* with the implicit-function gradient ``d theta*/dx = -A^-1 dg/dx`` attached.

    ``g(theta*, x) = K^-1(theta* - mu) + H^T W h`` is the optimality residual; its Jacobian in theta
    is approximated by the Gauss-Newton matrix ``A`` already used by the solver, so the backward
    pass is one solve with the same block factorization. The value returned is exactly theta*.
    The residual is that of the objective each problem was last optimized on: with the
    interpolated factors where they were on (``interp_on``), without where it stopped before.
    ``at``: the waypoints' ``Support`` at theta* (``_evaluate``), the linearization's prior;
    ``active``: the interpolated states and active pairs ``_evaluate`` found there (the
    residual's, where ``interp_on``).
    """
    b = theta.shape[0]
    chosen = regroup([(active, torch.arange(b, device=theta.device).masked_fill(~interp_on, -1))], batch.t)
    ne = linearize(robot, batch, theta, cfg, prior=at, interp_on=interp_on, chosen=chosen).ne
    s = -solve(_factor(ne, theta, cfg), ne.gradient())     # differentiable in the residual only
    return theta + (s - s.detach())


def _results(robot, batch: Batch, theta: Tensor, cfg: PlannerConfig, iters: Tensor, reason: Tensor,
             last_step: Tensor, costs: dict[str, Tensor], clearance: Tensor, spacing: Tensor) -> list[PlanResult]:
    """The plans, with the costs, clearances and spacings ``_evaluate`` gave where they ended."""
    d = theta.shape[-1] // 2
    with no_grad_here():
        q_end = theta[:, -1, :d].detach()
        if batch.any_pose:
            pose = robot.tcp_pose(q_end)
            pos_err = (pose[:, :3, 3] - batch.goal_pose[:, :3, 3]).norm(dim=-1)
            rot_err = so3_log(batch.goal_pose[:, :3, :3].mT @ pose[:, :3, :3]).norm(dim=-1)
        else:   # joint goals only: their errors are the joints' (~60 small calls saved per plan)
            pos_err = rot_err = q_end.new_zeros(q_end.shape[0])
        joint_err = (q_end - batch.goal_q).abs().amax(-1)
        # every number of every result in one host read
        names = list(costs)
        table = torch.stack([pos_err, rot_err, joint_err, batch.has_pose, clearance, last_step, spacing,
                             iters.to(pos_err), reason.to(pos_err)] + [costs[n] for n in names]).tolist()
    pos, rot, joint, has_pose, clear, step, space, its, why = table[:9]
    out = []
    for k in range(theta.shape[0]):
        goal_err = {"position": pos[k], "rotation": rot[k]} if has_pose[k] > 0 else {"joint": joint[k]}
        out.append(PlanResult(
            q=theta[k, :, :d], qd=theta[k, :, d:], errors={n: table[9 + i][k] for i, n in enumerate(names)},
            min_clearance=clear[k], collision_free=clear[k] > 0, goal_error=goal_err,
            iterations=int(its[k]), stop_reason=_REASONS[int(why[k])], converged=step[k] < cfg.step_tol,
            final_step=step[k], check_spacing=space[k]))
    return out


_REASONS = {0: "j_max", 1: "step below tolerance", 2: "collision error stalled",
            3: "total error decrease below rel_tol", 4: "converged"}
