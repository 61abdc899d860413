"""DGPMP2-ND factors: errors, Jacobians and weights, and their sum into the normal equations.

The trajectory is ``theta`` (B, T, n) with states ``x_t = [q_t, qd_t]`` (n = 2 dof). Every factor
is a least-squares term ``0.5 h^T W h`` whose Jacobian is block-structured: the GP prior and the
factors on GP-interpolated states between waypoints couple neighbouring states, every other factor
touches one waypoint (and only its ``q`` half, except the start/goal velocity terms).
``NormalEquations`` sums ``H^T W H`` into the diagonal and sub-diagonal blocks and ``H^T W h`` into
the gradient, so the dense system never exists.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .blocktri import interleaved, lower_band
from .lie import hat, so3_log

__all__ = [
    "gp_matrices", "gp_prior_error", "gp_interpolation", "gp_speed_bound", "so3_right_jacobian_inv", "pose_error",
    "collision_error", "limit_violation", "limit_error", "sphere_jacobian", "collision_normal", "NormalEquations",
    "Priors", "priors", "per_problem", "summed_at", "constant",
]


def gp_matrices(dt: float | Tensor, qc: Tensor) -> tuple[Tensor, Tensor]:
    """Transition ``Phi`` and inverse process covariance ``Q^-1`` of the constant-velocity GP.

    ``Phi = [[I, dt I], [0, I]]``, ``Q = [[dt^3/3 Qc, dt^2/2 Qc], [dt^2/2 Qc, dt Qc]]`` for a diagonal
    ``Qc`` (vector of dof entries); ``Q^-1`` in closed form. ``dt`` may be a tensor (...,) of
    per-problem steps, giving (..., n, n).
    """
    dt = torch.as_tensor(dt, dtype=qc.dtype, device=qc.device)[..., None, None]
    eye = torch.diag_embed(torch.ones_like(qc))
    zero = torch.zeros_like(eye)
    inv_qc = torch.diag_embed(1.0 / qc)
    phi = torch.cat((torch.cat((eye + 0 * dt, dt * eye), -1), torch.cat((zero + 0 * dt, eye + 0 * dt), -1)), -2)
    qinv = torch.cat((torch.cat((12.0 / dt**3 * inv_qc, -6.0 / dt**2 * inv_qc), -1),
                      torch.cat((-6.0 / dt**2 * inv_qc, 4.0 / dt * inv_qc), -1)), -2)
    return phi, qinv


def gp_interpolation(s: Tensor, dt: Tensor) -> Tensor:
    """Position rows of ``Lambda(tau)`` and ``Psi(tau)`` of the constant-velocity GP, (..., 4).

    The GP posterior mean between support states ``x_i`` (time 0) and ``x_{i+1}`` (time dt) is
    ``x(tau) = Lambda x_i + Psi x_{i+1}`` with ``Psi = Q(tau) Phi(dt - tau)^T Q(dt)^-1`` and
    ``Lambda = Phi(tau) - Psi Phi(dt)``. Per joint these are 2x2 blocks on [q, qd] in which ``Qc``
    cancels, the same for every joint and every diagonal ``Qc``. Their position rows, written out,
    are the cubic Hermite basis at s = tau / dt: ``q(tau) = e_0 q_i + e_1 qd_i + e_2 q_{i+1} +
    e_3 qd_{i+1}`` with e = [1 - 3s^2 + 2s^3, dt (s - 2s^2 + s^3), 3s^2 - 2s^3, dt (s^3 - s^2)]
    (tests/test_planner_continuous.py checks them against the matrix formula). s and dt broadcast.
    """
    s, dt = torch.broadcast_tensors(s, torch.as_tensor(dt, dtype=s.dtype, device=s.device))
    s2 = s * s
    s3 = s2 * s
    return torch.stack((1 - 3 * s2 + 2 * s3, dt * (s - 2 * s2 + s3), 3 * s2 - 2 * s3, dt * (s3 - s2)), -1)


def gp_speed_bound(theta: Tensor, dt: Tensor) -> Tensor:
    """A bound on the joint speeds ``|qd_j(tau)|`` over each interval of the GP mean (B, T-1, dof).

    Between support states the mean is the cubic Hermite interpolant, whose velocity is a
    quadratic Bezier curve with control points ``qd_i``, ``3 (q_{i+1} - q_i) / dt - qd_i -
    qd_{i+1}`` and ``qd_{i+1}``; it stays in their convex hull, so the largest of their
    magnitudes bounds it (exact for uniform motion, at most 2x the true peak when both end
    velocities vanish). ``theta`` (B, T, 2 dof), ``dt`` (B,).
    """
    d = theta.shape[-1] // 2
    v0, v1 = theta[:, :-1, d:], theta[:, 1:, d:]
    mid = 3 * (theta[:, 1:, :d] - theta[:, :-1, :d]) / dt[:, None, None] - v0 - v1
    return torch.maximum(torch.maximum(v0.abs(), v1.abs()), mid.abs())


def _vecmat(x: Tensor, m: Tensor) -> Tensor:
    """Row vectors times matrices with batch broadcasting: x (..., n), m (..., n, k) -> (..., k).

    The planner's case, x (B, T, n) against one matrix per problem m (B, 1, n, k) or a shared
    (n, k), runs as one (B, T, n) x (B, n, k) product: the generic row-vector form broadcasts m
    to (B, T, n, k), and autograd saved that expanded copy in every unrolled iteration.
    """
    if m.ndim == 2:
        return x @ m
    if m.ndim == x.ndim + 1 and m.shape[-3] == 1 and m.shape[:-3] == x.shape[:-2]:
        return x @ m.squeeze(-3)
    return (x[..., None, :] @ m).squeeze(-2)


def gp_prior_error(theta: Tensor, phi: Tensor) -> Tensor:
    """``h_t = Phi x_t - x_{t+1}``, (B, T, n) -> (B, T-1, n); Jacobians are ``Phi`` and ``-I``.

    ``phi`` is (n, n) or per problem (B, 1, n, n).
    """
    return _vecmat(theta[:, :-1], phi.mT) - theta[:, 1:]


def so3_right_jacobian_inv(phi: Tensor) -> Tensor:
    """Inverse right Jacobian of SO(3): ``log(exp(phi) exp(d)) ~ phi + Jr^-1(phi) d``; (..., 3, 3)."""
    t2 = (phi * phi).sum(-1)
    small = t2 < 1e-6
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    # 1/t^2 - (1 + cos t) / (2 t sin t); its series is 1/12 + t^2/720 near zero. Clamped near pi,
    # where the log map itself is singular.
    sin_t = torch.sin(t).clamp_min(1e-9)
    far = 1.0 / t2s - (1.0 + torch.cos(t)) / (2.0 * t * sin_t)
    c = torch.where(small, 1.0 / 12.0 + t2 / 720.0, far)
    k = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + 0.5 * k + c[..., None, None] * (k @ k)


def pose_error(pose: Tensor, jac: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Pose error ``[p - p_t; log(R_t^T R)]`` (..., 6) and its Jacobian (..., 6, dof).

    ``jac`` is the geometric base-frame Jacobian (rows [v; w]). A base-frame rotation ``w dq`` acts
    on the error as a right perturbation by ``R^T w dq``, hence ``Jr^-1(e_rot) R^T J_w``.
    """
    r = pose[..., :3, :3]
    e_pos = pose[..., :3, 3] - target[..., :3, 3]
    e_rot = so3_log(target[..., :3, :3].mT @ r)
    j_rot = so3_right_jacobian_inv(e_rot) @ r.mT @ jac[..., 3:, :]
    return torch.cat((e_pos, e_rot), -1), torch.cat((jac[..., :3, :], j_rot), -2)


def collision_error(dist: Tensor, grad: Tensor, radii: Tensor, center_jac: Tensor,
                    epsilon: float) -> tuple[Tensor, Tensor]:
    """Hinge ``max(0, eps + r - d(c))`` per sphere (..., S) and its Jacobian (..., S, dof).

    Acting on distance minus (radius + epsilon) keeps the error continuous in the configuration;
    the Jacobian ``-grad_sdf(c)^T dc/dq`` is taken at the sphere centre and is zero where inactive.
    """
    h = (epsilon + radii - dist).clamp_min(0.0)
    active = (h > 0).to(dist.dtype)
    jac = -(grad[..., None, :] @ center_jac).squeeze(-2) * active[..., None]
    return h, jac


def limit_violation(x: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """Signed limit violation ``x - clamp(x, lower, upper)`` (0 within the limits). By
    ``torch.clamp``, whose derivative on a limit is 1 (x - clamp(x) then has ``limit_error``'s
    Jacobian 0 there; a minimum and a maximum would split it, 0.5)."""
    return x - torch.clamp(x, lower, upper)


def limit_error(x: Tensor, lower: Tensor, upper: Tensor) -> tuple[Tensor, Tensor]:
    """``limit_violation`` and the 0/1 diagonal of its Jacobian."""
    h = limit_violation(x, lower, upper)
    return h, (h != 0).to(x.dtype)


class _DenseGrad(torch.autograd.Function):
    """Identity whose backward makes the incoming gradient contiguous.

    The gradients reaching the normal-equation blocks are strided slices (of the padded, stacked
    system); CPU batched matmul backward on such strides measured ~100x slower than on dense ones.
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:  # type: ignore[override]
        return g.contiguous()


def _dense_grad(x: Tensor) -> Tensor:
    return _DenseGrad.apply(x) if x.requires_grad else x


class _Gram(torch.autograd.Function):
    """``X^T X`` over the last two dims, saving only X (backward ``X (G + G^T)``)."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(x)
        return x.mT @ x

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:  # type: ignore[override]
        (x,) = ctx.saved_tensors
        return x @ (g + g.mT)


def _gram(x: Tensor) -> Tensor:
    return _Gram.apply(x) if x.requires_grad else x.mT @ x


def _sphere_jac_parts(g: Tensor, c: Tensor, z: Tensor, o: Tensor) -> tuple[Tensor, Tensor]:
    """``J = P Q^T`` with P = [g, g x c] (..., S, 6) per sphere, Q = [z x o, z] (..., dof, 6)."""
    return torch.cat((g, torch.linalg.cross(g, c)), -1), torch.cat((torch.linalg.cross(z, o), z), -1)


def _sphere_jac_forward(g: Tensor, c: Tensor, z: Tensor, o: Tensor) -> Tensor:
    p, q = _sphere_jac_parts(g, c, z, o)
    return p @ q.mT


def _sphere_jac_backward(g: Tensor, c: Tensor, z: Tensor, o: Tensor, p: Tensor, q: Tensor, gj: Tensor):
    """Input gradients of ``J = P Q^T`` for the upstream gradient gj (..., S, dof), P and Q given."""
    dp = gj @ q                                      # (..., S, 6)
    dq = gj.mT @ p                                   # (..., dof, 6)
    du = dp[..., 3:]                                 # gradient w.r.t. u = g x c
    dg = dp[..., :3] + torch.linalg.cross(c, du)
    dc = torch.linalg.cross(du, g)
    dw = dq[..., :3]                                 # gradient w.r.t. w = z x o
    dz = dq[..., 3:] + torch.linalg.cross(o, dw)
    do = torch.linalg.cross(dw, z)
    return dg, dc, dz, do


class _SphereJacobian(torch.autograd.Function):
    """Collision Jacobian rows ``-g_s . (z_j x (c_s - o_j))`` (..., S, dof) of SDF gradients g and
    sphere centres c (..., S, 3) and joint axes z and origins o (..., dof, 3).

    Forward as one small product ``J = P Q^T`` with P = [g, g x c], Q = [z x o, z]
    (``-g.(z x (c - o)) = z.(g x c) + g.(z x o)``); the backward is written out so autograd keeps
    only the four inputs instead of the crosses and the (S, 6) operands of every iteration:
    dP = G Q, dQ = G^T P, then through the two cross products.
    """

    @staticmethod
    def forward(ctx, g: Tensor, c: Tensor, z: Tensor, o: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(g, c, z, o)
        return _sphere_jac_forward(g, c, z, o)

    @staticmethod
    def backward(ctx, gj: Tensor):  # type: ignore[override]
        g, c, z, o = ctx.saved_tensors
        p, q = _sphere_jac_parts(g, c, z, o)
        return _sphere_jac_backward(g, c, z, o, p, q, gj.contiguous())


def sphere_jacobian(g: Tensor, c: Tensor, z: Tensor, o: Tensor) -> Tensor:
    """``-g^T dc/dq`` per sphere and joint (..., S, dof), every joint assumed to move every sphere
    (mask afterwards); see ``_SphereJacobian``."""
    g, c = torch.broadcast_tensors(g, c)
    z, o = torch.broadcast_tensors(z, o)
    if torch.is_grad_enabled() and any(x.requires_grad for x in (g, c, z, o)):
        return _SphereJacobian.apply(g, c, z, o)
    return _sphere_jac_forward(g, c, z, o)


class _CollisionNormal(torch.autograd.Function):
    """``(X^T X, X^T v)`` per waypoint with ``X = scale * mask * J``, J the sphere Jacobian of
    (g, c, z, o) (see ``_SphereJacobian``), summed over spheres: the collision factor's share of
    ``H^T W H`` and ``H^T W h`` without keeping J or X for the backward (J is recomputed there,
    one small product); only the inputs are saved."""

    @staticmethod
    def forward(ctx, g, c, z, o, mask, scale, v):  # type: ignore[override]
        x = _sphere_jac_forward(g, c, z, o) * mask * scale[..., None]
        ctx.save_for_backward(g, c, z, o, mask, scale, v)
        return x.mT @ x, (x.mT @ v[..., None]).squeeze(-1)

    @staticmethod
    def backward(ctx, g_dq, g_gq):  # type: ignore[override]
        g, c, z, o, mask, scale, v = ctx.saved_tensors
        m = mask * scale[..., None]
        p, q = _sphere_jac_parts(g, c, z, o)
        x = (p @ q.mT) * m
        dx = dv = None
        if g_dq is not None:
            dx = x @ (g_dq + g_dq.mT)
        if g_gq is not None:
            outer = v[..., None] * g_gq[..., None, :]
            dx = outer if dx is None else dx + outer
            dv = (x @ g_gq[..., None]).squeeze(-1)
        if dx is None:
            return None, None, None, None, None, None, dv
        dg, dc, dz, do = _sphere_jac_backward(g, c, z, o, p, q, dx * m)
        return dg, dc, dz, do, None, None, dv


def collision_normal(g: Tensor, c: Tensor, z: Tensor, o: Tensor, mask: Tensor, scale: Tensor,
                     v: Tensor) -> tuple[Tensor, Tensor]:
    """``(X^T X, X^T v)`` (..., dof, dof), (..., dof) with ``X = scale[..., None] * mask * J`` and J
    = ``sphere_jacobian(g, c, z, o)`` (..., S, dof); mask (S, dof) and scale (..., S) are constants
    (no gradient), v (..., S). For the collision factor: scale = sqrt(w) * active, v = sqrt(w) h."""
    if g.shape != c.shape:
        g, c = torch.broadcast_tensors(g, c)
    if z.shape != o.shape:
        z, o = torch.broadcast_tensors(z, o)
    if torch.is_grad_enabled() and any(x.requires_grad for x in (g, c, z, o, v)):
        return _CollisionNormal.apply(g, c, z, o, mask.detach(), scale.detach(), v)
    # X^T (dof, S) per waypoint: the weights then broadcast along rows, not along the last dim
    p, q = _sphere_jac_parts(g, c, z, o)
    xt = (q @ p.mT) * (mask.mT * scale[..., None, :])
    return xt @ xt.mT, (xt @ v[..., None]).squeeze(-1)


def constant(x: Tensor) -> Tensor:
    """``x.detach()``, without the call where nothing records x (no-grad and inference iterations)."""
    return x.detach() if x.requires_grad else x


def _plus(acc: Tensor | float, x: Tensor) -> Tensor:
    """``acc + x`` for an accumulator that starts as the number 0.0: its first term is taken as it
    is (0.0 + x is x, up to the sign of a zero, which no later sum here can see)."""
    return x if isinstance(acc, float) and acc == 0.0 else acc + x


def summed_at(zeros: Tensor, index: Tensor, rows: Tensor) -> Tensor:
    """``zeros`` (M, ...) with ``rows`` (N, ...) added at ``index`` (N,) along its first dim. Where
    autograd records ``rows``, ``index_put`` (its backward keeps only the indices; ``index_add``
    keeps the source too); elsewhere on the CPU ``index_add_`` in place: the same sums in the same
    order in 0.4x the time (20 interval blocks of 24 x 24 into a batch of 16's 496: 62 against
    159 us). On CUDA ``index_put`` stays, as its sums are in a fixed order."""
    if zeros.device.type != "cpu" or (rows.requires_grad and torch.is_grad_enabled()):
        return zeros.index_put((index,), rows, accumulate=True)
    return zeros.index_add_(0, index, rows)


def per_problem(x: Tensor, reduce: str = "sum") -> Tensor:
    """The sum (or ``"amin"``) of each problem's entries of a contiguous x (B, ...) -> (B,): one
    reduction over the trailing dims, the same numbers as flattening them first, one call less."""
    if x.ndim < 2:   # torch reads no dims as all of them
        raise ValueError(f"expected (B, ...) with trailing dims, got shape {tuple(x.shape)}")
    dims = tuple(range(1, x.ndim))
    return x.sum(dims) if reduce == "sum" else x.amin(dims)


def _pad_time(x: Tensor, t: int, at: int | None) -> Tensor:
    """Place a single-waypoint term (B, 1, ...) at waypoint ``at`` (0 or -1) of T; None: as is."""
    if at is None:
        return x
    before = 0 if at == 0 else t - 1
    pad = [0, 0] * (x.ndim - 2) + [before, t - 1 - before]
    return F.pad(x, pad)


@dataclass
class Priors:
    """The GP prior and the start and goal priors of a batch (B problems, T waypoints): their
    blocks of ``H^T W H`` do not depend on the trajectory, so they are made once (``priors``) and
    a linearization adds only their residuals, costs and gradient (``add_priors``). The blocks
    are the same at every waypoint but the first and the last, so three diagonal blocks and one
    sub-diagonal block per problem hold them all."""

    kinds: Tensor    # (B, 3, n, n) the diagonal blocks of waypoint 0, of the waypoints between, of T-1
    coupling: Tensor  # (B, n, n) every sub-diagonal block
    phi_t: Tensor    # (B, n, n) the GP transition, transposed
    qinv: Tensor     # (B, n, n) its inverse process covariance
    target: Tensor   # (B, 2, n) the targets of x_0 and x_{T-1}
    weight: Tensor   # (B, 2, n) their inverse variances
    ends: Tensor     # (T, 2) 0/1: places rows 0 and 1 of a (B, 2, n) term at waypoints 0 and T-1
    bands: Tensor    # (B, 3, n, 2n) the band rows (``blocktri.lower_band``'s, interleaved: ``ordered``) of the
    # three kinds of waypoint, as ``kinds``; ``NormalEquations.lower_band`` spreads them over the waypoints
    width: int       # 1 + the band's last diagonal with a nonzero entry

    @property
    def dd(self) -> Tensor:
        """The diagonal blocks (B, T, n, n)."""
        return _per_waypoint(self.kinds, self.ends.shape[0])

    @property
    def l(self) -> Tensor:  # noqa: E743
        """The sub-diagonal blocks (B, T-1, n, n)."""
        b, n = self.coupling.shape[0], self.coupling.shape[-1]
        return self.coupling[:, None].expand(b, self.ends.shape[0] - 1, n, n).contiguous()

    def subset(self, k: Tensor) -> "Priors":
        return Priors(*(x.index_select(0, k) for x in (self.kinds, self.coupling, self.phi_t, self.qinv, self.target,
                                                        self.weight)),
                      self.ends, self.bands.index_select(0, k), self.width)


def _per_waypoint(kinds: Tensor, t: int) -> Tensor:
    """(B, 3, ...) rows for waypoint 0, the waypoints between and waypoint T-1 as (B, T, ...)."""
    mid = kinds[:, 1:2].expand(kinds.shape[0], t - 2, *kinds.shape[2:])
    return torch.cat((kinds[:, :1], mid, kinds[:, 2:]), 1)


def priors(phi: Tensor, qinv: Tensor, t: int, target: Tensor, weight: Tensor) -> Priors:
    """``Priors`` of GP transitions ``phi`` and ``qinv`` (B, n, n) over T waypoints and diagonal
    start/goal priors (targets and weights (B, 2, n), at waypoints 0 and T-1). Waypoint 0 has the
    prior towards waypoint 1 and the start's weight, T-1 the prior from T-2 and the goal's, the
    waypoints between both priors."""
    b, n = phi.shape[0], phi.shape[-1]
    pqp = phi.mT @ qinv @ phi
    kinds = torch.stack((pqp + torch.diag_embed(weight[:, 0]), pqp + qinv, qinv + torch.diag_embed(weight[:, 1])), 1)
    coupling = -(qinv @ phi)
    ends = weight.new_zeros(t, 2)
    ends[0, 0] = ends[-1, 1] = 1.0
    # the band of the three kinds of waypoint (the last has no coupling), then one per waypoint
    three = lower_band(*ordered(kinds, coupling[:, None].expand(b, 2, n, n))).reshape(b, 3, n, 2 * n)
    used = three.detach().flatten(0, 2).abs().amax(0).nonzero()     # the diagonals with a nonzero entry
    width = int(used.max()) + 1 if used.numel() else 1
    return Priors(kinds, coupling, phi.mT.contiguous(), qinv, target, weight, ends, three, width)


def ordered(dd: Tensor, l: Tensor) -> tuple[Tensor, Tensor]:
    """The blocks with each waypoint's variables in ``blocktri.interleaved`` order, the order of
    ``NormalEquations.lower_band`` (and of ``Priors.bands``)."""
    o = torch.tensor(interleaved(dd.shape[-1]), device=dd.device)
    return dd.index_select(-2, o).index_select(-1, o), l.index_select(-2, o).index_select(-1, o)


@cache
def _band_slots(d: int, w: int) -> tuple[np.ndarray, ...]:
    """Where the terms of ``NormalEquations`` go in a waypoint's band rows (n, w) flattened, row c
    holding ``A[tn + c + k, tn + c]`` at k < w (``blocktri.lower_band``'s first w diagonals)
    with the variables in ``interleaved`` order o (position i holds variable o[i]), and where they
    come from: the lower triangle of a q block (d, d) (w >= 2d - 1); at w = 2n, of a pair
    term (2n, 2n) on [x_i, x_{i+1}], the lower triangle of its [x_i, x_i] block and all of its
    [x_{i+1}, x_i] block (both at waypoint i), then the lower triangle of its [x_{i+1}, x_{i+1}]
    block (at waypoint i + 1)."""
    n = 2 * d
    o = interleaved(n)
    r, c = np.tril_indices(n)                       # positions R >= C in the ordered block
    lower = c * w + (r - c)
    q = (o[r] < d) & (o[c] < d)
    q_at, q_from = lower[q], o[r][q] * d + o[c][q]
    if w < 2 * n:
        return q_at, q_from
    rl, cl = np.divmod(np.arange(n * n), n)          # every position of the [x_{i+1}, x_i] block
    pair_at = np.concatenate((lower, cl * w + n + rl - cl))
    pair_from = np.concatenate((o[r] * 2 * n + o[c], (n + o[rl]) * 2 * n + o[cl]))
    return q_at, q_from, pair_at, pair_from, lower, (n + o[r]) * 2 * n + n + o[c]


@dataclass
class NormalEquations:
    """Accumulates ``sum H^T W H``, ``sum H^T W h`` and the cost of every factor for one iterate.

    Per-waypoint terms are kept as ``q``-block (d x d) and full-state diagonal parts and assembled
    into the block-tridiagonal ``(D, L)`` and gradient ``g`` once, in ``assemble``.
    """

    b: int
    t: int
    dof: int
    like: Tensor
    dq: Tensor | float = 0.0       # (B, T, d, d)
    gq: Tensor | float = 0.0       # (B, T, d)
    diag: Tensor | float = 0.0     # (B, T, n)
    gdiag: Tensor | float = 0.0    # (B, T, n)
    gp: tuple[Tensor, Tensor, Tensor] | None = None
    priors: Priors | None = None   # with ``gprior`` (B, T, n): their gradient at this iterate
    gprior: Tensor | float = 0.0
    pair: Tensor | float = 0.0     # (B, T-1, 2n, 2n): interval terms on the blocks of [x_i, x_{i+1}]
    gpair: Tensor | float = 0.0    # (B, T-1, 2n): interval terms on [g_i, g_{i+1}]
    costs: dict[str, Tensor] = field(default_factory=dict)
    keep_residuals: bool = False   # tests: also keep sqrt(W) h per factor (dense reference)
    residuals: list[Tensor] = field(default_factory=list)
    normal: bool = True            # False: the costs only (no blocks, no gradient: an evaluation)
    cost_graph: bool = True        # False: the costs are plain numbers to autograd (the planner
    # stops on them but never differentiates them; an unrolled iteration then keeps nothing for them)

    def _add_cost(self, name: str, c: Tensor) -> None:
        """Adds a factor's cost (B,) under ``name`` (factors of one name sum)."""
        self.costs[name] = self.costs[name] + c if name in self.costs else c

    def _cost(self, name: str, h: Tensor, w: Tensor | float) -> None:
        if self.keep_residuals:
            sw = w.expand_as(h).sqrt() if isinstance(w, Tensor) else math.sqrt(w)
            self.residuals.append((sw * h).flatten(1))
        if not self.cost_graph and torch.is_grad_enabled():
            h = h.detach()
        c = 0.5 * per_problem(w * h * h)
        self._add_cost(name, c)

    def add_gp(self, h: Tensor, phi: Tensor, qinv: Tensor) -> None:
        """GP prior between neighbours: d(h_t)/dx_t = Phi, d(h_t)/dx_{t+1} = -I, weight Q^-1."""
        qh = _vecmat(h, qinv)  # (B, T-1, n); Q^-1 is symmetric
        self.gp = (h, phi, qinv)
        if self.keep_residuals:  # Q^-1 = U^T U with U upper (Cholesky of the reversed order)
            u = torch.linalg.cholesky(qinv).mT
            self.residuals.append(_vecmat(h, u.mT).flatten(1))
        self.costs["gp"] = 0.5 * (qh * h).flatten(1).sum(1)

    def add_priors(self, theta: Tensor, p: Priors) -> None:
        """The GP, start and goal priors (``Priors``) at ``theta``: costs "gp", "start", "goal"
        and their gradient, in a few batched products (the same terms as ``add_gp`` and two
        ``add_diag_factor`` calls, whose blocks ``p`` holds)."""
        h = theta[:, :-1] @ p.phi_t - theta[:, 1:]                    # gp_prior_error
        qh = h @ p.qinv
        ends = theta[:, ::self.t - 1] - p.target                     # x_0 and x_{T-1} (T >= 2)
        we = p.weight * ends
        self.priors = p
        if self.normal:
            self.gprior = F.pad(qh @ p.phi_t.mT, (0, 0, 0, 1)) - F.pad(qh, (0, 0, 1, 0)) + p.ends @ we
        if self.keep_residuals:
            u = torch.linalg.cholesky(p.qinv[:, None]).mT
            self.residuals.append(_vecmat(h, u.mT).flatten(1))
            self.residuals.append((p.weight.sqrt() * ends).flatten(1))
        if not self.cost_graph and torch.is_grad_enabled():
            qh, h, we, ends = qh.detach(), h.detach(), we.detach(), ends.detach()
        cost = 0.5 * (we * ends).sum(-1)
        self.costs["gp"] = 0.5 * per_problem(qh * h)
        self.costs["start"], self.costs["goal"] = cost.unbind(1)

    def add_q_factor(self, name: str, h: Tensor, jac: Tensor, w: Tensor, at: int | None = None) -> None:
        """A factor on ``q`` of each waypoint (at=None) or of waypoint 0 / -1 only.

        h (B, T', m), jac (B, T', m, dof), w broadcastable to h (inverse variances, 0 masks out).
        """
        # J^T W J = X^T X with X = sqrt(W) J: autograd keeps X once (the Gram product's backward
        # needs only X) instead of both J and W J.
        if self.normal:
            sw = w.sqrt()
            x = sw[..., None] * jac
            self.dq = _plus(self.dq, _pad_time(_dense_grad(_gram(x)), self.t, at))
            self.gq = _plus(self.gq, _pad_time(_dense_grad((x.mT @ (sw * h)[..., None]).squeeze(-1)), self.t, at))
        self._cost(name, h, w)

    def add_q_normal(self, name: str, h: Tensor, w: Tensor | float, jtwj: Tensor | None, jtwh: Tensor | None) -> None:
        """A per-waypoint ``q`` factor given as its products ``J^T W J`` (B, T, d, d) and
        ``J^T W h`` (B, T, d) (e.g. from ``collision_normal``; None: all zero); h, w (B, T, m) for
        the cost (w may be one number)."""
        if jtwj is not None and self.normal:
            self.dq = _plus(self.dq, _dense_grad(jtwj))
            self.gq = _plus(self.gq, _dense_grad(jtwh))
        self._cost(name, h, w)

    def add_interval_normal(self, name: str, h: Tensor, w: Tensor, problem: Tensor, jtwj: Tensor, jtwh: Tensor,
                            interval: Tensor, coef: Tensor) -> None:
        """``q`` factors on interpolated states ``q(tau) = e_0 q_i + e_1 qd_i + e_2 q_{i+1} + e_3 qd_{i+1}``
        (``coef`` e (P, 4), ``gp_interpolation``), given per state as ``J^T W J`` (P, d, d) and
        ``J^T W h`` (P, d) of their q-Jacobian J; ``interval`` (P,) is the flat index b (T-1) + i.
        h, w and ``problem`` (N,) are the factors' errors, weights and problems (for the cost).

        On ``[x_i, x_{i+1}]`` the Jacobian is ``[e_0 J, e_1 J, e_2 J, e_3 J]``, so a state adds
        ``(e e^T) kron J^T W J`` to the blocks (i, i), (i+1, i+1), (i+1, i) and ``e kron J^T W h``
        to g_i, g_{i+1}: the system stays block-tridiagonal.
        """
        b, t, d = self.b, self.t, self.dof
        p = interval.shape[0]
        blocks = (coef[:, :, None] * coef[:, None, :])[:, :, None, :, None] * jtwj[:, None, :, None, :]
        pair = summed_at(self.like.new_zeros(b * (t - 1), 4 * d, 4 * d), interval, blocks.reshape(p, 4 * d, 4 * d))
        gpair = summed_at(self.like.new_zeros(b * (t - 1), 4 * d), interval,
                          (coef[:, :, None] * jtwh[:, None, :]).reshape(p, 4 * d))
        self.pair = _plus(self.pair, pair.reshape(b, t - 1, 4 * d, 4 * d))
        self.gpair = _plus(self.gpair, gpair.reshape(b, t - 1, 4 * d))
        if self.keep_residuals:   # zero rows for the other problems leave J^T J and J^T r unchanged
            self.residuals.append((w.sqrt() * h)[None] * (problem[None, :] == torch.arange(b, device=h.device)[:, None]))
        if not self.cost_graph and torch.is_grad_enabled():
            h = h.detach()
        self._add_cost(name, summed_at(self.like.new_zeros(b), problem, 0.5 * w * h * h))

    def add_inactive(self, name: str) -> None:
        """A factor whose error is zero at this iterate (B,): its cost is 0 and it adds nothing to the
        system (adding its zeros would change no number)."""
        self._add_cost(name, self.like.new_zeros(self.b))

    def add_diag_factor(self, name: str, h: Tensor, jdiag: Tensor, w: Tensor | float, at: int | None = None) -> None:
        """A factor with a diagonal Jacobian on the full state: h, jdiag, w (B, T', n); w may be
        one number."""
        if self.normal:
            wj = w * jdiag
            self.diag = _plus(self.diag, _pad_time(wj * jdiag, self.t, at))
            self.gdiag = _plus(self.gdiag, _pad_time(wj * h, self.t, at))
        self._cost(name, h, w)

    def add_limit_factor(self, name: str, h: Tensor, w: float) -> None:
        """``add_diag_factor`` of a limit violation h (B, T, n) (``limit_violation``), whose
        Jacobian diagonal is h != 0 (``limit_error``): with jd 0 or 1, w jd jd is w jd and w jd h
        is w h, the same numbers in fewer calls."""
        if self.normal:
            self.diag = _plus(self.diag, w * (h != 0).to(h.dtype))
            self.gdiag = _plus(self.gdiag, w * h)
        self._cost(name, h, w)

    def assemble(self) -> tuple[Tensor, Tensor, Tensor]:
        """The block-tridiagonal system: D (B, T, n, n), L (B, T-1, n, n) and gradient g (B, T, n)."""
        return *self.blocks(), self.gradient()

    def blocks(self) -> tuple[Tensor, Tensor]:
        """D (B, T, n, n) and L (B, T-1, n, n) of the system."""
        b, t, d = self.b, self.t, self.dof
        n = 2 * d
        if self.priors is not None:
            dd, l = self.priors.dd, self.priors.l
        else:
            dd = self.like.new_zeros(b, t, n, n)
            l = self.like.new_zeros(b, t - 1, n, n)
        if self.gp is not None:
            h, phi, qinv = self.gp
            pqp = phi.mT @ qinv @ phi
            dd = dd + F.pad(pqp.expand(b, t - 1, n, n), (0, 0, 0, 0, 0, 1)) \
                + F.pad(qinv.expand(b, t - 1, n, n), (0, 0, 0, 0, 1, 0))
            l = l - (qinv @ phi).expand(b, t - 1, n, n)
        if isinstance(self.dq, Tensor):
            dd = dd + F.pad(self.dq, (0, d, 0, d))
        if isinstance(self.diag, Tensor):
            dd = dd + torch.diag_embed(self.diag)
        if isinstance(self.pair, Tensor):   # (B, T-1, 2n, 2n) over [x_i, x_{i+1}]
            pair = _dense_grad(self.pair)
            dd = dd + F.pad(pair[..., :n, :n], (0, 0, 0, 0, 0, 1)) + F.pad(pair[..., n:, n:], (0, 0, 0, 0, 1, 0))
            l = l + pair[..., n:, :n]
        return dd, l

    def gradient(self) -> Tensor:
        """The gradient g (B, T, n) of the system (``assemble``'s third part)."""
        b, t, d = self.b, self.t, self.dof
        n = 2 * d
        g = self.gprior if self.priors is not None else self.like.new_zeros(b, t, n)
        if self.gp is not None:
            h, phi, qinv = self.gp
            qh = _vecmat(h, qinv)
            g = g + F.pad(_vecmat(qh, phi), (0, 0, 0, 1)) - F.pad(qh, (0, 0, 1, 0))
        if isinstance(self.gq, Tensor):
            g = g + F.pad(self.gq, (0, d))
        if isinstance(self.gdiag, Tensor):
            g = g + self.gdiag
        if isinstance(self.gpair, Tensor):
            gpair = _dense_grad(self.gpair)
            g = g + F.pad(gpair[..., :n], (0, 0, 0, 1)) + F.pad(gpair[..., n:], (0, 0, 1, 0))
        return g

    @property
    def band_order(self) -> np.ndarray:
        """The order of each waypoint's variables in ``lower_band`` (``blocktri.interleaved``)."""
        return interleaved(2 * self.dof)

    def band_widths(self) -> list[int] | None:
        """The diagonals of each problem's ``lower_band`` that can be nonzero, where they differ
        (factors on interpolated states in some problems only: those have all 2n, the others the
        priors' and q blocks'); None where they are the same."""
        if not isinstance(self.pair, Tensor) or self.priors is None or self.gp is not None:
            return None
        paired = constant(self.pair).flatten(1).any(1).tolist()
        if all(paired):
            return None
        return [4 * self.dof if k else self._narrow_width() for k in paired]

    def _narrow_width(self) -> int:
        """The diagonals ``lower_band`` can fill without pair terms: the priors' and the q
        blocks' (a q block reaches diagonal 2 (d - 1))."""
        return max(self.priors.width, 2 * self.dof - 1)

    def lower_band(self) -> np.ndarray:
        """D and L of ``assemble`` with each waypoint's variables in ``band_order``, as
        ``blocktri.lower_band`` lays them out, (B, T n, w), a new array, made without the blocks:
        the priors' band (its three kinds of waypoint made once per plan, spread over the
        waypoints here) plus this iterate's terms, each entry summed in
        ``assemble``'s order, so the numbers are those of the ordered blocks to the bit. For
        factors without autograd on the CPU (``blocktri.factor_band``): three numpy additions
        where the blocks and their band took ~20 torch calls (the band copy of a batch of 16
        alone 0.35 ms). Only the w diagonals that can be nonzero: all 2n with factors on
        interpolated states, else those of the priors and q blocks (n + 2 of 2n for the GP
        prior). The numbers only: no gradient flows through it."""
        b, t, d = self.b, self.t, self.dof
        n = 2 * d
        if self.priors is None or self.gp is not None:   # tests' systems: through the blocks
            dd, l = self.blocks()
            return lower_band(*ordered(dd.detach(), l.detach())).numpy()
        paired = isinstance(self.pair, Tensor)
        w = 2 * n if paired else self._narrow_width()
        three = constant(self.priors.bands).numpy()[..., :w]
        ab = np.empty((b, t, n, w), dtype=three.dtype)
        ab[:, 0], ab[:, 1:-1], ab[:, -1] = three[:, 0], three[:, 1:2], three[:, 2]
        ab = ab.reshape(b, t, n * w)
        slots = _band_slots(d, w)
        if isinstance(self.dq, Tensor):
            ab[..., slots[0]] += constant(self.dq).numpy().reshape(b, t, d * d)[..., slots[1]]
        if isinstance(self.diag, Tensor):
            ab.reshape(b, t, n, w)[..., 0] += constant(self.diag).numpy()[..., self.band_order]
        if paired:
            pair_at, pair_from, next_at, next_from = slots[2:]
            pair = constant(self.pair).numpy().reshape(b, t - 1, 4 * n * n)
            ab[:, :-1, pair_at] += pair[..., pair_from]     # [x_i, x_i] and [x_{i+1}, x_i] at waypoint i
            ab[:, 1:, next_at] += pair[..., next_from]      # [x_{i+1}, x_{i+1}] at waypoint i + 1
        return ab.reshape(b, t * n, w)

    def total_cost(self) -> Tensor:
        return sum(self.costs.values())  # type: ignore[return-value]
