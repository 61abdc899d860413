"""The collision hinge of the planner: at the waypoints and at GP-interpolated states between
them, with the choice of those states from bounds on how far every sphere can move (its
guarantee is in docs/planner.md, "Continuous time")."""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .batch import Batch, sdf_query, subset
from .factors import NormalEquations, collision_normal, constant, gp_interpolation, gp_speed_bound, per_problem, \
    summed_at
from .modes import without_grad
from .problem import PlannerConfig
from .robot import place

__all__ = ["Support", "Interp", "geometry", "support_collision", "lowered", "states_for", "active_only",
           "interp_collision", "interp_check", "Checked", "regroup", "LIPSCHITZ", "DENSE_ROWS"]


class Support(NamedTuple):
    """What choosing interpolated states needs from a linearization's waypoints (detached): the
    configurations (B, T, dof), clearances (B, T, S; +inf for a sphere nothing can touch, a lower
    bound where it was not looked up), the sphere centres (B, T, S, 3; None from a linearization
    without interpolated states, ``geometry``) and the joint axes and origins (B, T, dof, 3), from
    which ``_axis_distances`` gives the centres' distances from the axes when states are chosen."""

    q: Tensor
    gap: Tensor
    centers: Tensor
    z: Tensor
    o: Tensor


class Interp(NamedTuple):
    """Interpolated states of one linearization and the (state, sphere) pairs evaluated on them."""

    interval: Tensor   # (P,) flat interval index b (T-1) + i of each state
    prob: Tensor       # (P,) its problem
    coef: Tensor       # (P, 4) gp_interpolation: q(tau) from [q_i, qd_i, q_{i+1}, qd_{i+1}]
    share: Tensor      # (P,) 1 / (K + 1), the state's share of its interval (factor weight)
    state: Tensor      # (N,) the state of each pair
    sphere: Tensor     # (N,) its sphere

    def q(self, theta: Tensor) -> Tensor:
        d = theta.shape[-1] // 2
        pairs = torch.cat((theta[:, :-1], theta[:, 1:]), -1).flatten(0, 1)[self.interval]   # (P, 2n)
        return (self.coef[:, None, :] @ pairs.reshape(-1, 4, d))[:, 0]

    def only(self, keep: Tensor) -> "Interp":
        """The pairs ``keep`` (indices) and just the states they use."""
        rows, state = torch.unique(self.state[keep], return_inverse=True)
        return Interp(self.interval[rows], self.prob[rows], self.coef[rows], self.share[rows], state,
                       self.sphere[keep])


def regroup(parts: list[tuple[Interp | None, Tensor]], t: int) -> Interp | None:
    """The states and pairs of ``parts`` in one ``Interp``, laid out as one choice for all their
    problems lays them out (by interval; a state's pairs by sphere). Part ``(interp, new)`` gives
    its problem p the number ``new[p]`` (increasing over the problems it keeps; -1 leaves p's
    states out). A phase's choice then serves the next phase and the implicit gradient (``dgpmp2``)."""
    kept = []
    for interp, new in parts:
        if interp is None:
            continue
        prob = new[interp.prob]
        on = prob >= 0
        pairs = on[interp.state].nonzero().flatten()
        if pairs.numel() == 0:
            continue
        at = on.cumsum(0) - 1                                     # a kept state's place in its part
        prob = prob[on]
        kept.append(Interp(prob * (t - 1) + interp.interval[on] % (t - 1), prob, interp.coef[on], interp.share[on],
                           at[interp.state[pairs]], interp.sphere[pairs]))
    if len(kept) < 2:
        return kept[0] if kept else None
    states = [torch.cat([getattr(k, f) for k in kept]) for f in ("interval", "prob", "coef", "share")]
    offset, pair_state = 0, []
    for k in kept:   # the pairs' states numbered in the concatenation
        pair_state.append(k.state + offset)
        offset += k.interval.shape[0]
    order = torch.sort(states[0], stable=True)[1]
    rank = torch.empty_like(order).index_put_((order,), torch.arange(order.shape[0], device=order.device))
    state = rank[torch.cat(pair_state)]
    by_state = torch.sort(state, stable=True)[1]             # a state's pairs come from one part, by sphere
    return Interp(*(x[order] for x in states), state[by_state], torch.cat([k.sphere for k in kept])[by_state])


def geometry(robot, batch: Batch, q: Tensor | None, theta: Tensor, interp: Interp | None, cfg: PlannerConfig,
             near: Tensor | None = None, centers: bool = True, gradient: bool = True):
    """One FK and one SDF lookup per SDF group for the waypoints ``q`` (B, T, dof; all spheres,
    or only where ``near`` (B, T, S) is set: elsewhere distance 1e3, no gradient) and the
    (state, sphere) pairs of ``interp``; either may be None.

    Returns the waypoint frames, the waypoints' [axes, origins, centres, distances, SDF
    gradients, looked-up pairs] (B, T, ...) and for the interpolated states [axes, origins]
    (P, dof, 3) and the pairs' [centre, distance, SDF gradient] (N, ...), None for a part not
    asked for. With ``near`` the looked-up pairs are (flat indices into B T S, ascending; their
    centres), else None; with ``near`` and not ``centers`` only those spheres are placed, the
    centres and SDF gradients of all are None (a linearization no interpolated states are chosen
    from) and the looked-up pairs carry their gradients as a third part. Without ``gradient``
    the SDF gradients are None (an evaluation).
    """
    b, t = theta.shape[:2]
    dev = theta.device
    idx = batch.sphere_layout[0]
    parts = ([q.flatten(0, 1)] if q is not None else []) + ([interp.q(theta)] if interp is not None else [])
    every, z_all, o_all = robot.fk_axes(torch.cat(parts) if len(parts) > 1 else parts[0])
    n_sup = b * t if q is not None else 0
    frames = sup = pair = picked = None
    points, owners = [], []
    if q is not None:
        s = idx.shape[0]
        # the waypoints' rows (all of them without interpolated states)
        f_w, z_w, o_w = (every, z_all, o_all) if interp is None else (every[:n_sup], z_all[:n_sup], o_all[:n_sup])
        frames = f_w.reshape(b, t, *every.shape[1:])
        dense = place(frames, batch.place) if centers or near is None else None   # (B, T, S, 3)
        sup = [z_w.reshape(b, t, -1, 3), o_w.reshape(b, t, -1, 3), dense]
        owner = lambda: torch.arange(b, device=dev).repeat_interleave(t * s)  # noqa: E731
        if near is None:
            flat = dense.reshape(-1, 3)
        else:
            at = near.flatten().nonzero().flatten()
            if dense is not None:
                flat = dense.reshape(-1, 3).index_select(0, at)
            else:   # the picked pairs only
                flat = _pair_centres(batch, every[:n_sup], at // s, at % s)
            picked = (at, flat)
            owner = lambda: at // (t * s)                                    # noqa: E731
        points.append(flat)
        owners.append(owner)
    if interp is not None:
        # each pair's sphere placed by its own frame (a pair's sphere always moves: frame >= 0)
        centre = _pair_centres(batch, every[n_sup:], interp.state, interp.sphere)
        pair = [z_all[n_sup:], o_all[n_sup:], centre]
        points.append(centre)
        owners.append(lambda: interp.prob[interp.state])
    pts = torch.cat(points) if len(points) > 1 else points[0]
    groups = batch.sdf_groups
    if len(groups) == 1 and len(groups[0][2]) == b:   # one scene for every problem
        dist, grad = sdf_query(groups[0][0], pts, groups[0][1], cfg, gradient)
    else:
        dist = pts.new_full(pts.shape[:-1], 1e3)
        grad = torch.zeros_like(pts) if gradient else None
        who = torch.cat([f() for f in owners])
        for sdf, poses, members in groups:
            m = torch.isin(who, torch.tensor(members, device=dev)).nonzero().flatten()
            dd, gg = sdf_query(sdf, pts[m], poses, cfg, gradient)
            dist = dist.index_put((m,), dd)
            grad = grad.index_put((m,), gg) if gradient else None
    n0 = points[0].shape[0]
    dist_s, grad_s = (dist, grad) if len(points) == 1 else (dist[:n0], grad[:n0] if gradient else None)
    if sup is not None:
        shape = (b, t, idx.shape[0])
        if picked is not None:
            # index_put: autograd keeps only the indices (index_copy keeps the source too)
            dist_s = dist_s.new_full((b * t * shape[2],), 1e3).index_put((picked[0],), dist_s)
            if dense is None:   # only the looked-up pairs' gradients are read (_active_normal): kept as they are
                picked, grad_s = (*picked, grad_s), None
            elif gradient:
                grad_s = grad_s.new_zeros(b * t * shape[2], 3).index_put((picked[0],), grad_s)
        sup += [dist_s.reshape(shape), grad_s.reshape(shape + (3,)) if grad_s is not None else None, picked]
    if pair is not None:
        n = centre.shape[0]
        pair += [dist[-n:], grad[-n:] if gradient else None]
    return frames, sup, pair


def _pair_centres(batch: Batch, frames: Tensor, state: Tensor, sphere: Tensor) -> Tensor:
    """Centres (K, 3) of the spheres ``sphere`` (K,) at the configurations ``state`` (K,) of
    ``frames`` (N, F, 4, 4): each pair's frame by one ``index_select`` of the flattened frames
    (at a batch of 16's ~5000 pairs 0.6x the time of a two-index gather), then ``Robot._place``'s
    product pair by pair (``robot.place``'s centres up to rounding: it sums the same four
    products in one matrix product)."""
    frame = batch.sphere_layout[0].index_select(0, sphere)
    own = frames.reshape(-1, 4, 4).index_select(0, state * frames.shape[1] + frame)
    return (own[:, :3, :] @ batch.hom.index_select(0, sphere)).squeeze(-1)


def support_collision(batch: Batch, q: Tensor, sup: list, ne: NormalEquations, cfg: PlannerConfig,
                       near: Tensor | None = None, lower: Tensor | None = None) -> tuple[Tensor, Tensor, Support]:
    """The collision hinge at the waypoints, added to ``ne``; hinge sum (B,), clearance (B,) and
    the ``Support`` for choosing interpolated states. Spheres not ``near`` were not looked up:
    their clearance is the bound ``lower`` (at least epsilon, so their hinge is zero)."""
    z, o, centers, dist, grad, picked = sup
    radii = batch.sphere_layout[2]
    hc = (cfg.epsilon + radii - dist).clamp_min(0.0) * batch.moving   # collision_error's hinge
    # The collision rows -grad^T dc/dq with dc/dq_j = z_j x (c - o_j) go straight into
    # J^T W J and J^T W h (factors.collision_normal): two small matmuls per waypoint
    # (g.(z_j x (c - o_j)) = z_j.(c x g) - g.(z_j x o_j)) instead of the (S, 3, dof) sphere
    # Jacobian, and a custom backward that keeps only grad, centres, axes and origins per
    # unrolled iteration (J itself is recomputed there). The hinge is zero wherever the weight
    # is (spheres that do not move; problems without an SDF, whose distances stay at 1e3), so
    # the weight is one number where the hinge acts.
    w = 1.0 / cfg.sigma_obs**2
    sw = math.sqrt(w)
    if not ne.normal:
        jtj = jth = None
    elif centers is not None and hc.numel() <= DENSE_ROWS and not (torch.is_grad_enabled() and grad.requires_grad):
        jtj, jth = _dense_normal(batch, z, o, centers, grad, hc, sw)
    else:   # the rows of active hinges only (a few percent of the waypoint spheres)
        jtj, jth = _active_normal(batch, z, o, centers, picked, grad, hc, sw)
    ne.add_q_normal("collision", hc, w, jtj, jth)
    coll = per_problem(hc)
    gap = torch.where(batch.watched, constant(dist) - radii, math.inf)   # +inf for problems without an SDF
    if near is not None:
        gap = torch.where(near, gap, lower)
    clearance = per_problem(gap, "amin")
    return coll, clearance, Support(constant(q), gap, constant(centers) if centers is not None else None, constant(z),
                                    constant(o))


# Up to this many waypoint spheres (B T S), the collision rows are formed for all of them (fewer
# library calls); above, and always under autograd (what an unrolled iteration keeps), for the
# active hinges only (less arithmetic: at B = 16, 4 ms -> 0.3 ms).
DENSE_ROWS = 4096


def _dense_normal(batch: Batch, z: Tensor, o: Tensor, centers: Tensor, grad: Tensor, hc: Tensor,
                  sw: float) -> tuple[Tensor | None, Tensor | None]:
    """``collision_normal`` of every sphere of the waypoints with an active hinge (a fifth of
    them in a median linearization of the planner bench); the others' rows are zero, and None,
    None where no hinge is active."""
    b, t, _ = hc.shape
    on = hc > 0
    rows = on.any(-1).flatten().nonzero().flatten()
    if rows.numel() == 0:
        return None, None
    if rows.numel() == b * t:
        return collision_normal(grad, centers, z, o, batch.joint_mask, sw * on.to(hc.dtype), sw * hc)
    h = hc.flatten(0, 1).index_select(0, rows)
    jtj, jth = collision_normal(*(x.flatten(0, 1).index_select(0, rows) for x in (grad, centers, z, o)),
                                batch.joint_mask, sw * (h > 0).to(h.dtype), sw * h)
    d = z.shape[-2]
    return (jtj.new_zeros(b * t, d, d).index_copy(0, rows, jtj).reshape(b, t, d, d),
            jth.new_zeros(b * t, d).index_copy(0, rows, jth).reshape(b, t, d))


def _active_normal(batch: Batch, z: Tensor, o: Tensor, centers: Tensor | None, picked: tuple | None,
                   grad: Tensor, hc: Tensor, sw: float) -> tuple[Tensor | None, Tensor | None]:
    """``collision_normal``'s (B, T, dof, dof) and (B, T, dof) from the pairs with an active
    hinge; None, None where none is active. Centres and SDF gradients from ``centers`` and
    ``grad`` (B, T, S, 3) or, without them, from ``picked`` (the looked-up pairs' flat indices,
    ascending, their centres and gradients)."""
    b, t, s = hc.shape
    act = constant(hc).flatten().nonzero().flatten()
    if act.numel() == 0:
        return None, None
    if centers is not None:
        c, g = (x.reshape(-1, 3).index_select(0, act) for x in (centers, grad))
    else:                               # an active hinge was looked up: act is within picked
        pos = torch.searchsorted(picked[0], act)
        c, g = picked[1].index_select(0, pos), picked[2].index_select(0, pos)
    d = z.shape[-2]
    h = hc.flatten().index_select(0, act)
    owners, jtj, jth = _pair_normal(g, c, torch.full_like(h, sw), h,
                                    batch.joint_mask.index_select(0, act % s), act // s, z.reshape(-1, d, 3),
                                    o.reshape(-1, d, 3))
    # index_put: autograd keeps only the indices (index_copy keeps the source too)
    full = jtj.new_zeros(b * t, d, d).index_put((owners,), jtj).reshape(b, t, d, d)
    return full, jth.new_zeros(b * t, d).index_put((owners,), jth).reshape(b, t, d)


def _axis_distances(c: Tensor, z: Tensor, o: Tensor) -> Tensor:
    """The distances (..., S, dof) of sphere centres ``c`` (..., S, 3) from the joint axes ``z``
    through the origins ``o`` (..., dof, 3) of their waypoints."""
    # |z_j x (c - o_j)|^2 = |c - o_j|^2 - (z_j.(c - o_j))^2, as small matmuls
    # (sums over the 3 axes as products with ones: torch's sum over a last dim of 3 is slow)
    ones = c.new_ones(3, 1)
    along = c @ z.mT - ((z * o) @ ones).mT
    sq = (c * c) @ ones - 2 * (c @ o.mT) + ((o * o) @ ones).mT - along * along
    return sq.clamp_min(0.0).sqrt()


# A bound on how fast the planner's distance field changes along a path (m per m): the trilinear
# interpolant of distances sampled on a grid has each gradient component a convex combination of
# grid differences along that axis, each at most 1 in size, so its gradient is at most sqrt(3);
# the lookup outside the grid, the minimum over grids and rigid obstacle poses keep that bound.
# Clearances bounded with it are bounds for the field the hinge sees, not only for exact distances.
LIPSCHITZ = math.sqrt(3.0)


def _after(x: Tensor) -> Tensor:
    """``sum_{m > j} x_m`` over the last (joint) dim, as one product with a 0/1 matrix."""
    n = x.shape[-1]
    later = torch.ones(n, n, dtype=x.dtype, device=x.device).tril(-1)    # [m, j] = 1 where m > j
    return x @ later


@without_grad
def lowered(batch: Batch, theta: Tensor, ref: Support) -> Tensor:
    """The waypoint clearances (B, T, S) of ``ref`` lowered by how far the step from ``ref.q`` to
    ``theta`` can have moved each sphere (``_choose_states``)."""
    step = (theta[..., :theta.shape[-1] // 2] - ref.q).abs()
    return ref.gap - LIPSCHITZ * (step @ batch.lever.mT)   # at theta = ref.q it subtracts zeros: the same numbers


@without_grad
def states_for(batch: Batch, theta: Tensor, gap: Tensor, ref: Support, cfg: PlannerConfig,
                on: Tensor | None = None) -> tuple[Interp | None, Tensor]:
    """``_choose_states`` for the problems ``on`` (B,) only (None: all; the others get no states
    and spacing 0), with ``ref``'s axis distances raised by the step from ``ref.q`` to ``theta``
    and ``gap`` the clearances that hold at ``theta`` (``lowered``)."""
    b, t = theta.shape[:2]
    rows = None if on is None or bool(on.all()) else on.nonzero().flatten()
    if rows is not None and rows.numel() == 0:
        return None, theta.new_zeros(b)
    if rows is not None:   # the choice costs per problem: leave the others out
        batch, theta, gap, ref = subset(batch, rows.tolist()), theta[rows], gap[rows], Support(*(x[rows] for x in ref))
    interp, spacing = _choose_states(batch, theta, gap, ref, cfg)
    if rows is None:
        return interp, spacing
    return regroup([(interp, rows)], t), spacing.new_zeros(b).index_copy(0, rows, spacing)


# The margin (m) by which ``_choose_states`` widens its interval test where it decides which
# travels to make: the bound and the travel are sums in different orders, so a tie could fall
# either way by an ulp.
_TIE = 1e-9


@without_grad
def _choose_states(batch: Batch, theta: Tensor, gap: Tensor, ref: Support,
                   cfg: PlannerConfig) -> tuple[Interp | None, Tensor]:
    """The interpolated states and (state, sphere) pairs for ``theta`` and the spacing (B,), from
    waypoint clearances ``gap`` (B, T, S) that hold at ``theta`` and the centres, axes and
    origins of ``ref``'s waypoints (``states_for``).

    Over interval i the GP mean moves sphere s's centre at a speed of at most sum_j V_ij L_sj:
    V bounds the joint speeds (``gp_speed_bound``) and L_sj the centre's distance from axis j on
    the interval, the smaller of R_sj (``lever_bounds``) and its distance at either end plus what
    the joints after j can add, ``dt sum_{m>j} R_sm V_im``. The centre thus travels at most
    ``D_is = dt sum_j V_ij L_sj`` over the interval, and at most f D_is over a fraction f of it.
    For a 1-Lipschitz distance its clearance at s = tau / dt is then at least
    ``max(gap_i - s D_is, gap_{i+1} - (1 - s) D_is)``, nowhere below
    ``(gap_i + gap_{i+1} - D_is) / 2``: where that is at least epsilon the hinge cannot act on it
    there. Interval i gets ``K = ceil(max D_is / step) - 1`` evenly timed states (max over the
    spheres that can act; step = ``interp_step``, default epsilon; at most ``interp_max``), so
    every such centre moves at most ``step`` between consecutive checked states; a state
    evaluates only the spheres the first bound does not already keep out of the band, and states
    with none are dropped. The spacing reached is ``max D_is / (K + 1)`` over the spheres that can
    act (0 where none can; K = 0 with interpolation off, so it is then the bound without states).

    When the clearances and distances are a previous iterate's (``Support``), the step to theta
    can have moved sphere s by at most ``sum_j R_sj |dq_j|`` and changed its distance from axis j
    by at most ``sum_{m>j} R_sm |dq_m|``: ``lowered`` lowers the clearances by ``LIPSCHITZ``
    times the first (a bound for the planner's own field, so the waypoint lookups ``linearize``
    skips with them change nothing) and the distances are raised by the second.

    In a large batch ``D_is`` is made only where its bound ``dt sum_j V_ij R_sj`` leaves the
    sphere able to act (about a fifth of the pairs on the bench): elsewhere the bound stands for
    it, and both tests above fail with it as with ``D_is`` itself, so the choice is the same.
    """
    b, t = theta.shape[:2]
    turn = gp_speed_bound(theta, batch.dt) * batch.dt[:, None, None]                     # (B, T-1, dof)
    if b * (t - 1) * gap.shape[-1] <= DENSE_ROWS:   # few pairs: all at once (fewer calls)
        travel = _travel(batch, theta, ref, turn)                                       # D (B, T-1, S)
    else:
        travel = turn @ batch.lever.mT                                                  # D's bound
        pick = ((gap[:, :-1] + gap[:, 1:] - travel) < 2 * cfg.epsilon + _TIE).nonzero().unbind(1)
        if pick[0].numel():
            travel = travel.index_put(pick, _travel(batch, theta, ref, turn, pick))     # D there
    can_act = (gap[:, :-1] + gap[:, 1:] - travel) < 2 * cfg.epsilon
    worst = torch.where(can_act, travel, 0.0).amax(-1)                                    # (B, T-1)
    count = (worst / (cfg.interp_step or cfg.epsilon)).ceil().sub(1).clamp(0, cfg.interp_max if cfg.interpolate else 0)
    spacing = (worst / (count + 1)).amax(-1)
    flat = count.long().flatten()
    total = int(flat.sum())
    if total == 0:
        return None, spacing
    dev = theta.device
    interval = torch.repeat_interleave(torch.arange(flat.shape[0], device=dev), flat, output_size=total)
    k = torch.arange(1, total + 1, device=dev) - torch.repeat_interleave(flat.cumsum(0) - flat, flat, output_size=total)
    share = (1.0 / (flat[interval] + 1)).to(theta.dtype)
    s = (k * share)[:, None]
    reach = travel.flatten(0, 1)[interval]                                                # (P, S)
    act = torch.maximum(gap[:, :-1].flatten(0, 1)[interval] - s * reach,
                        gap[:, 1:].flatten(0, 1)[interval] - (1 - s) * reach) < cfg.epsilon
    rows = act.any(1).nonzero().flatten()
    if rows.numel() == 0:
        return None, spacing
    interval = interval[rows]
    prob = torch.div(interval, t - 1, rounding_mode="floor")
    state, sphere = act[rows].nonzero().unbind(1)
    return Interp(interval, prob, gp_interpolation(s[rows, 0], batch.dt[prob]), share[rows], state, sphere), spacing


def _travel(batch: Batch, theta: Tensor, ref: Support, turn: Tensor,
            pick: tuple[Tensor, Tensor, Tensor] | None = None) -> Tensor:
    """``D_is`` of ``_choose_states`` (B, T-1, S) from the joint turns ``turn`` (B, T-1, dof) over
    the intervals, or with ``pick`` (problems, intervals, spheres (K,)) for those only (K,)."""
    d = theta.shape[-1] // 2
    step = (theta[..., :d] - ref.q).abs()
    if pick is None:
        c, z, o, mask, r, st = ref.centers, ref.z, ref.o, batch.joint_mask, batch.lever, step[..., None, :]
    else:   # both ends of each picked interval: (2K, 1, ...), a sphere dim of one
        pb, pi, ps = pick
        t, s = theta.shape[1], ref.gap.shape[-1]
        pbb, pss = pb.repeat(2), ps.repeat(2)
        at = pbb * t + torch.cat((pi, pi + 1))         # flat (problem, waypoint) indices: index_select
        c = ref.centers.reshape(-1, 3).index_select(0, at * s + pss)[:, None]
        z, o = (x.reshape(-1, d, 3).index_select(0, at) for x in (ref.z, ref.o))
        mask, r = (x.index_select(0, pss)[:, None] for x in (batch.joint_mask, batch.lever))
        st = step.reshape(-1, d).index_select(0, at)[:, None]
    lever = _axis_distances(c, z, o) * mask
    if bool(step.any()):
        lever = lever + _after(r * st)
    if pick is None:
        lo, hi, r, v = lever[:, :-1], lever[:, 1:], batch.lever, turn[..., None, :]
    else:
        k = pb.shape[0]
        lo, hi = lever[:k], lever[k:]
        r, v = batch.lever.index_select(0, ps)[:, None], turn.reshape(-1, d).index_select(0, pb * (t - 1) + pi)[:, None]
    lever = torch.minimum(torch.minimum(lo, hi) + _after(r * v), r)
    travel = (lever @ v.mT)[..., 0]
    return travel if pick is None else travel[:, 0]


def active_only(robot, batch: Batch, theta: Tensor, interp: Interp | None,
                 cfg: PlannerConfig) -> tuple[Interp | None, tuple[Tensor, Tensor] | None]:
    """With autograd on, evaluate the chosen pairs once without it and keep only those whose hinge
    is active (the others add nothing to the normal equations), so autograd's graph holds just
    those; returns them and the hinge sum and clearance (B,) over all chosen pairs. Without
    autograd (or without pairs) ``interp`` is returned as it is, with None."""
    if interp is None or not torch.is_grad_enabled():
        return interp, None
    with torch.no_grad():
        pair = geometry(robot, batch, None, theta, interp, cfg, gradient=False)[2]
        found = interp_collision(batch, interp, pair, None, cfg)
        keep = (pair[3] < cfg.epsilon + batch.sphere_layout[2][interp.sphere]).nonzero().flatten()
    return (interp.only(keep) if keep.numel() else None), found


def interp_collision(batch: Batch, interp: Interp, pair: list, ne: NormalEquations | None,
                      cfg: PlannerConfig) -> tuple[Tensor, Tensor]:
    """The collision hinge on the interpolated (state, sphere) pairs, added to ``ne`` (if given):
    state k of K on interval i is the GP mean at ``tau = k dt / (K + 1)``, so its factor couples
    only x_i and x_{i+1} (``NormalEquations.add_interval_normal``). Its weight is the state's
    share of the interval, 1 / (K + 1), over sigma_obs^2: the K states of an interval together
    weigh about as much as one waypoint, however finely it is checked. Only pairs with an active
    hinge have a nonzero row; those are laid out per state (zero padded) and summed into
    ``J^T W J`` and ``J^T W h`` by ``collision_normal``, as the waypoints' are. Returns the hinge
    sum (B,) and the smallest clearance (B,) over the pairs."""
    z, o, centers, dist, grad = pair
    b = batch.has_sdf.shape[0]
    radii = batch.sphere_layout[2][interp.sphere]
    hc = (cfg.epsilon + radii - dist).clamp_min(0.0)                           # (N,)
    prob = interp.prob[interp.state]
    coll = hc.new_zeros(b).index_add(0, prob, constant(hc))
    clear = hc.new_full((b,), math.inf).scatter_reduce(0, prob, constant(dist) - radii, reduce="amin")
    on = (constant(hc) > 0).nonzero().flatten() if ne is not None else None
    if on is None or on.numel() == 0:
        return coll, clear
    sw = (interp.share[interp.state[on]] / cfg.sigma_obs**2).sqrt()
    h = hc[on]
    states, jtj, jth = _pair_normal(grad[on], centers[on], sw, h, batch.joint_mask[interp.sphere[on]],
                                    interp.state[on], z, o)
    ne.add_interval_normal("collision_interp", h, sw * sw, prob[on], jtj, jth, interp.interval[states],
                           interp.coef[states])
    return coll, clear


def _pair_normal(g: Tensor, c: Tensor, sw: Tensor, h: Tensor, mask: Tensor, owner: Tensor, z: Tensor,
                 o: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``J^T W J`` (U, dof, dof) and ``J^T W h`` (U, dof) of active (owner, sphere) pairs summed
    per owner (a state or waypoint with axes and origins ``z[u]``, ``o[u]`` (dof, 3)): SDF
    gradients, centres (N, 3), sqrt weights, hinges (N,), joint masks (N, dof), owners (N,,
    ascending). The pairs are laid out per owner side by side, zero padded, so one
    ``collision_normal`` call sums them; returns the owners too."""
    owners, row, counts = torch.unique_consecutive(owner, return_inverse=True, return_counts=True)
    slot = torch.arange(owner.shape[0], device=owner.device) - (counts.cumsum(0) - counts)[row]
    d = mask.shape[-1]
    # the pairs' operands in one (owners, width, 8 + dof) layout: g, c, sqrt(w), sqrt(w) h, mask
    rows = torch.cat((g, c, sw[:, None], (sw * h)[:, None], mask), -1)
    lay = rows.new_zeros(owners.shape[0], int(counts.max()), 8 + d).index_put((row, slot), rows)
    jtj, jth = collision_normal(lay[..., :3], lay[..., 3:6], z.index_select(0, owners), o.index_select(0, owners),
                                lay[..., 8:], lay[..., 6], lay[..., 7])
    return owners, jtj, jth


class Checked(NamedTuple):
    """``interp_check``'s result: the interpolated factors' cost (B,), the smallest clearance over
    their pairs (B,; +inf where none), the spacing (B,), and the states chosen with all their pairs
    (``interp``) and with just the pairs whose hinge acts (``active``), None where there are none."""

    cost: Tensor
    clearance: Tensor
    spacing: Tensor
    interp: Interp | None
    active: Interp | None


@without_grad
def interp_check(robot, batch: Batch, theta: Tensor, ref: Support, cfg: PlannerConfig,
                  which: Tensor | None = None) -> Checked:
    """The interpolated collision factors at ``theta`` for the problems ``which`` (None: all),
    evaluated only, the states chosen from ``ref`` as ``linearize`` does (``Checked``)."""
    b = theta.shape[0]
    interp, spacing = states_for(batch, theta, lowered(batch, theta, ref), ref, cfg, which)
    if interp is None:
        return Checked(theta.new_zeros(b), theta.new_full((b,), math.inf), spacing, None, None)
    pair = geometry(robot, batch, None, theta, interp, cfg, gradient=False)[2]
    h = (cfg.epsilon + batch.sphere_layout[2][interp.sphere] - pair[3]).clamp_min(0.0)
    w = interp.share[interp.state] / cfg.sigma_obs**2
    cost = summed_at(theta.new_zeros(b), interp.prob[interp.state], 0.5 * w * h * h)
    on = (h > 0).nonzero().flatten()   # as ``active_only`` keeps them: distance below epsilon + radius
    return Checked(cost, interp_collision(batch, interp, pair, None, cfg)[1], spacing, interp,
                   interp.only(on) if on.numel() else None)
