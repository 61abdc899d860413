"""Every factor of the planner at one trajectory, summed into its normal equations."""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .batch import Batch
from .collision import DENSE_ROWS, Interp, Support, active_only, geometry, interp_collision, lowered, states_for, \
    support_collision
from .factors import NormalEquations, constant, limit_violation, pose_error
from .problem import PlannerConfig

__all__ = ["Linearization", "linearize"]


class Linearization(NamedTuple):
    ne: NormalEquations
    coll: Tensor        # (B,) hinge sum over waypoints and interpolated states
    clearance: Tensor   # (B,) smallest SDF clearance over the evaluated (state, sphere) pairs
    spacing: Tensor     # (B,) check spacing (``_choose_states``)
    support: Support | None


def linearize(robot, batch: Batch, theta: Tensor, cfg: PlannerConfig, keep_residuals: bool = False,
              prior: Support | None = None, prune: bool = True, interp_on: Tensor | None = None,
              normal: bool = True, chosen: Interp | None = None) -> Linearization:
    """All factors at ``theta``; interpolated collision states only for the problems ``interp_on``
    (B,) (None: all, and the spacing is computed; otherwise it is 0 where a problem has none).

    The interpolated collision states are chosen from the waypoints' clearances. Without
    ``prior`` those are this linearization's own (one FK and SDF pass for the waypoints, then one
    for the interpolated states). With ``prior`` (the previous iterate's ``support``) they are the
    prior's, lowered by how far the step from ``prior.q`` can have moved every sphere, so both go
    through one FK and one SDF pass; the choice is as safe either way (``_choose_states``). With
    ``prune`` the same lowered clearances also skip the SDF lookup of waypoint spheres whose hinge
    they prove inactive (their rows are zero either way; their clearance is then the bound).
    Without ``normal`` only the costs, clearances and support are made (an evaluation).
    ``chosen`` (with ``prior``): the states already chosen for ``theta`` from it for the problems
    ``interp_on``, where the last phase's evaluation chose them (``dgpmp2``); they are then not
    chosen again (spacing 0). None: chosen here.
    """
    b, t, n = theta.shape
    d = n // 2
    q = theta[..., :d]
    ne = NormalEquations(b, t, d, theta, keep_residuals=keep_residuals, normal=normal, cost_graph=False)
    ne.add_priors(theta, batch.priors)
    if batch.any_pose:
        pose, jac = robot.tcp_jacobian(q[:, -1])
        e, je = pose_error(pose, jac, batch.goal_pose)
        w = (batch.has_pose / cfg.sigma_goal_pose**2)[:, None, None].expand(b, 1, 6)
        ne.add_q_factor("goal_pose", e[:, None], je[:, None], w, at=-1)
    lo, hi = batch.limits
    h = limit_violation(theta, lo, hi)
    if bool(h.any()):
        ne.add_limit_factor("limits", h, 1.0 / cfg.sigma_limit**2)
    else:   # within every limit (a quarter of the bench's linearizations): the factor adds zeros, none are made
        ne.add_inactive("limits")
    spacing = theta.new_zeros(b)
    frames = support = None
    if not batch.sdf_groups:
        coll, clearance = theta.new_zeros(b), theta.new_full((b,), math.inf)
    else:
        interp = found = lower = near = None
        choose = interp_on is None or bool(interp_on.any())
        if prior is not None:
            lower = lowered(batch, constant(theta), prior)
            if choose:
                if chosen is None:
                    interp, spacing = states_for(batch, constant(theta), lower, prior, cfg, interp_on)
                else:
                    interp = chosen
                interp, found = active_only(robot, batch, theta, interp, cfg)
            near = lower < cfg.epsilon if prune else None
        # in a phase without interpolated states the support's centres are never used: a large
        # batch then places only the spheres it looks up (a small one all: fewer calls)
        dense = choose or near is None or b * t * batch.moving.shape[0] <= DENSE_ROWS
        frames, sup, pair = geometry(robot, batch, q, theta, interp, cfg, near, centers=dense, gradient=normal)
        coll, clearance, support = support_collision(batch, q, sup, ne, cfg, near, lower)
        if prior is None and choose:
            interp, spacing = states_for(batch, constant(theta), support.gap, support, cfg, interp_on)
            interp, found = active_only(robot, batch, theta, interp, cfg)
            pair = geometry(robot, batch, None, theta, interp, cfg, gradient=normal)[2] if interp is not None else None
        if interp is not None:
            found_here = interp_collision(batch, interp, pair, ne, cfg)
            found = found or found_here
        if found is not None:
            coll, clearance = coll + found[0], torch.minimum(clearance, found[1])
    if batch.any_demo:
        if frames is None:
            pose, jac = robot.tcp_jacobian(q)
        else:  # reuse the frames of the collision factor
            pose, jac = robot.tcp_jacobian(q, frames=frames)
        e, je = pose_error(pose, jac, batch.demo)
        w = (batch.has_demo / cfg.sigma_demo**2)[:, None, None].expand(b, t, 6)
        ne.add_q_factor("demo", e, je, w)
    return Linearization(ne, coll, clearance, spacing, support)
