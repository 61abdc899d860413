"""Batched block-tridiagonal Cholesky for the planner's normal equations.

The GP prior couples only neighbouring waypoints and every other factor is per waypoint, so the
Gauss-Newton system is block-tridiagonal: diagonal blocks ``D`` (B, T, n, n) and sub-diagonal
blocks ``L`` (B, T-1, n, n) with ``L[:, t] = A[t+1, t]``. Factoring costs O(T n^3) instead of the
dense O((T n)^3), and one factorization serves many right-hand sides, including the adjoint solve
of the backward pass (the matrix is symmetric, so the adjoint of a solve is the same solve).

Two ways to factor, the same matrix and the same guard:

- ``"band"`` (the default on CPU): the matrix is a band matrix of half-bandwidth ``2n - 1``;
  LAPACK's banded Cholesky (``pbtrf``/``pbtrs`` through scipy) factors and solves one problem
  per call. A planner system (T = 32, n = 12) takes ~0.1 ms per problem; the block recursion
  below spends ~2 ms of library-call overhead on it at B = 1 (docs/planner.md, "Where the time
  went"). ``factor_band`` takes the band itself: the planner's iterations without autograd make
  it straight from their terms, never forming the blocks, with each waypoint's variables
  ``interleaved`` (q_1, qd_1, q_2, ...) and only the diagonals that can be nonzero: 14 of 24
  without factors on interpolated states, where the GP prior couples neighbours joint by joint
  (``pbtrf`` at a batch of 16: 2.2 -> 0.9 ms).
- ``"blocks"`` (any device, the default off CPU): the block recursion in batched torch ops;
  Python loops run over T only, everything inside is batched over problems. The factor
  precomputes ``C_t^-1`` and the coupling products so each solve step is a single ``baddbmm``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np
import torch
from scipy.linalg import lapack
from torch import Tensor

from spidp.lang.diagnostics import InfeasibleError

__all__ = ["BlockTriFactor", "factor", "factor_band", "interleaved", "lower_band", "band_default", "solve",
           "blocktri_solve", "dense_from_blocks", "damp", "METHODS"]

METHODS = ("band", "blocks")
_LAPACK_DTYPES = {torch.float64: np.float64, torch.float32: np.float32}


@dataclass
class BlockTriFactor:
    """A factorization ``A = C C^T`` of a batch, reusable for many solves.

    Block recursion (``cinv`` set): block-bidiagonal ``C`` with ``m_fwd[:, t] = C_{t}^-1 G_{t-1}``
    (t >= 1) and ``m_bwd[:, t] = C_t^-T G_t^T`` (t < T-1), where ``G_t = L_t C_t^-T`` is the
    sub-diagonal block of ``C``. Band (``band`` set): LAPACK's lower band factor of the problems
    as one block-diagonal band matrix.
    ``damping`` is the per-problem LM damping that was finally needed for a positive definite
    factorization.
    """

    shape: tuple[int, int, int]   # (B, T, n)
    damping: Tensor               # (B,)
    cinv: Tensor | None = None    # (B, T, n, n)  lower-triangular inverses of the diagonal Cholesky blocks
    m_fwd: Tensor | None = None   # (B, T-1, n, n)
    m_bwd: Tensor | None = None   # (B, T-1, n, n)
    band: np.ndarray | None = None   # (kd + 1, B T n), Fortran order: LAPACK's factor, problems side by side
    order: np.ndarray | None = None  # (n,) the band's order of each waypoint's variables (None: as given)


def damp(d: Tensor, lam: Tensor, mode: str = "identity") -> Tensor:
    """Levenberg-Marquardt damping of the diagonal blocks: ``+ lam I`` or ``+ lam diag(D)``."""
    lam = lam.reshape(-1, 1, 1)
    if mode == "identity":
        return d + lam[..., None] * torch.eye(d.shape[-1], dtype=d.dtype, device=d.device)
    if mode == "diag":
        return d + lam[..., None] * torch.diag_embed(torch.diagonal(d, dim1=-2, dim2=-1))
    raise ValueError(f"unknown damping mode {mode!r} (expected 'identity' or 'diag')")


def _factor_once(d: Tensor, l: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One pass of the block recursion; returns (C blocks, G^T blocks, info per problem)."""
    d_blocks = d.unbind(1)
    l_blocks = l.unbind(1)
    chol: list[Tensor] = []
    gts: list[Tensor] = []
    infos: list[Tensor] = []
    s = d_blocks[0]
    for t in range(len(d_blocks)):
        c, info = torch.linalg.cholesky_ex(s)
        infos.append(info)
        chol.append(c)
        if t + 1 < len(d_blocks):
            gt = torch.linalg.solve_triangular(c, l_blocks[t].mT, upper=False)  # C_t^-1 L_t^T = G_t^T
            gts.append(gt)
            s = torch.baddbmm(d_blocks[t + 1], gt.mT, gt, alpha=-1.0)
    info_total = torch.stack(infos, 1).ne(0).sum(1)
    c_all = torch.stack(chol, 1)
    g_all = torch.stack(gts, 1) if gts else d.new_zeros(d.shape[0], 0, d.shape[2], d.shape[3])
    return c_all, g_all, info_total


def lower_band(d: Tensor, l: Tensor) -> Tensor:
    """The lower band of the matrix, (B, T n, 2n): row j holds ``A[j + k, j]`` for k < 2n (zero
    past the matrix), i.e. per problem the transpose of LAPACK's lower band storage.

    Block column t stacked as [D_t; L_t; 0] (3n, n) puts ``A[j + k, j]`` (j = t n + c) at row
    c + k, column c of it: an affine offset in (t, c, k), so one strided view and one copy."""
    b, t, n, _ = d.shape
    zero = d.new_zeros(b, 1, n, n)
    col = torch.cat((d, torch.cat((l, zero), 1), zero.expand(b, t, n, n)), 2)    # (B, T, 3n, n)
    return col.as_strided((b, t, n, 2 * n), (t * 3 * n * n, 3 * n * n, n + 1, n)).reshape(b, t * n, 2 * n)


def _lapack(name: str, dtype: torch.dtype):
    """scipy's wrapper of LAPACK routine ``name`` for a torch dtype, looked up once."""
    key = (name, dtype)
    if key not in _LAPACK:
        _LAPACK[key] = lapack.get_lapack_funcs(name, dtype=_LAPACK_DTYPES[dtype])
    return _LAPACK[key]


_LAPACK: dict = {}


def _damped_pbtrf(first: np.ndarray, lam: list[float], mode: str, pbtrf) -> np.ndarray | None:
    """One ``pbtrf`` of the problems' bands ``first`` (B', N, kd + 1) side by side, damped by
    ``lam`` (B'); None where it fails or gives a non-finite factor."""
    b, size = first.shape[:2]
    ab = first.reshape(b * size, -1).T   # (kd + 1, B N), Fortran order
    if any(lam):
        # one damping for all (the planner's case): the same sums as with one entry per problem
        per = lam[0] if lam.count(lam[0]) == b else np.repeat(np.asarray(lam, dtype=ab.dtype), size)
        ab[0] += per if mode == "identity" else per * ab[0]
    c, info = pbtrf(ab, lower=1, overwrite_ab=1)
    return c if info == 0 and np.isfinite(c.sum()) else None


def _grouped_pbtrf(first: np.ndarray, widths: list[int], lam: list[float], mode: str, pbtrf) -> np.ndarray | None:
    """``_damped_pbtrf`` of the problems in groups of one band width each (``widths``: diagonals
    that can be nonzero per problem), the narrow factors padded with zero diagonals to one
    (kd + 1, B N) factor: LAPACK's work grows with kd^2, and a problem's factor has its band's
    width. None where a group fails."""
    b, size, full = first.shape
    out = np.zeros((b, size, full), dtype=first.dtype)   # its transpose is the (kd + 1, B N) factor
    for w in sorted(set(widths)):
        rows = [k for k in range(b) if widths[k] == w]
        c = _damped_pbtrf(np.ascontiguousarray(first[rows, :, :w]), [lam[k] for k in rows], mode, pbtrf)
        if c is None:
            return None
        out[rows, :, :w] = c.T.reshape(len(rows), size, w)
    return out.reshape(b * size, full).T


def _band_factor(band: Callable[[], np.ndarray], b: int, dtype: torch.dtype, lam: list[float], mode: str,
                 max_retries: int, growth: float, min_damping: float,
                 widths: list[int] | None = None) -> tuple[np.ndarray, Tensor]:
    """LAPACK's banded Cholesky of every problem, raising a problem's damping until it is PD.

    ``band()`` makes the problems' lower bands (B, N, kd + 1) (``lower_band``, or fewer of its
    diagonals where the rest are zero; a new array each call: LAPACK overwrites it). Side by side
    they are the band of one block-diagonal matrix (each problem's entries past its end are
    zero), so one ``pbtrf`` call factors them all; with ``widths`` (the diagonals that can be
    nonzero, per problem) one call per width (``_grouped_pbtrf``: the implicit gradient of a batch
    of 16 with interpolated states in 3 of them, ~3.6 -> 2.6 ms). Where a problem needs more damping
    (or gives a non-finite factor), the problems are factored one by one."""
    pbtrf = _lapack("pbtrf", dtype)
    first = band()
    grouped = widths is not None and len(set(widths)) > 1
    c = _grouped_pbtrf(first, widths, lam, mode, pbtrf) if grouped else _damped_pbtrf(first, lam, mode, pbtrf)
    if c is not None:
        return c, torch.from_numpy(np.array(lam, dtype=_LAPACK_DTYPES[dtype]))   # (torch.tensor of a list: 3x)
    full = band()                              # (B, N, kd + 1)
    finite = bool(np.isfinite(full).all())     # then a factor without error is finite too
    out: list[np.ndarray] = []
    bad: list[int] = []
    for k in range(b):
        for _ in range(max_retries + 1):
            ab = full[k].T.copy(order="F")          # (kd + 1, N)
            if lam[k]:
                ab[0] += lam[k] if mode == "identity" else lam[k] * ab[0]
            c, info = pbtrf(ab, lower=1, overwrite_ab=1)
            if info == 0 and (finite or np.isfinite(c).all()):
                break
            # the first retry damping is relative to the problem's largest diagonal entry
            top = np.abs(full[k][:, 0]).max()
            lam[k] = max(lam[k] * growth, min_damping * (1.0 if np.isnan(top) else float(top)))
        else:
            bad.append(k)
        out.append(c)
    lams = torch.tensor(lam, dtype=dtype)
    if bad:
        _not_pd(bad, lams)
    return np.asfortranarray(np.concatenate(out, 1)), lams


def _not_pd(bad: list[int], lam: Tensor):
    raise InfeasibleError(
        f"planner normal equations are not positive definite for problem(s) {bad} "
        f"even with damping {lam.max().item():.3g}",
        notes=["check the factor weights (sigmas) for zeros or non-finite values"])


def band_default(like: Tensor) -> bool:
    """Whether ``factor`` picks the band method for systems like ``like`` (CPU, float32/64)."""
    return like.device.type == "cpu" and like.dtype in _LAPACK_DTYPES


@cache
def interleaved(n: int) -> np.ndarray:
    """A waypoint's n = 2 dof variables [q, qd] in the order q_1, qd_1, q_2, qd_2, ...: entry i
    is the variable at position i. The GP prior couples neighbouring waypoints joint by joint, so
    in this order the planner's half-bandwidth is n + 1 where it is 2n - 1 in the given one (a
    joint's q and qd 1 apart instead of dof), until factors on interpolated states couple all of
    both waypoints. Made once per n and read-only (two uses per iteration took ~30 us)."""
    d = n // 2
    order = np.stack((np.arange(d), d + np.arange(d)), 1).reshape(-1)
    order.setflags(write=False)
    return order


def factor_band(band: Callable[[], np.ndarray], shape: tuple[int, int, int], dtype: torch.dtype,
                damping: Tensor | float = 0.0, mode: str = "identity", max_retries: int = 10, growth: float = 10.0,
                min_damping: float = 1e-8, order: np.ndarray | None = None,
                widths: list[int] | None = None) -> BlockTriFactor:
    """``factor``'s band method for a system given by its lower band: ``band()`` makes it (B, T n,
    kd + 1) as ``lower_band`` lays it out (kd + 1 = 2n) or its first kd + 1 diagonals where the
    others are zero (LAPACK's work grows with kd^2), a new array each call (LAPACK overwrites it;
    a problem that needs more damping has it made again), with each waypoint's variables in
    ``order`` (``interleaved``; None: as they are), ``widths`` the diagonals each problem's band
    can have nonzero where they differ (None: all). ``shape`` is (B, T, n). Without autograd:
    the planner's iterations nobody differentiates build the band straight from their terms
    (``NormalEquations.lower_band``) instead of forming the blocks first."""
    if mode not in ("identity", "diag"):
        raise ValueError(f"unknown damping mode {mode!r} (expected 'identity' or 'diag')")
    b = shape[0]
    lams = damping.expand(b).tolist() if isinstance(damping, Tensor) else [float(damping)] * b
    fac, lam = _band_factor(band, b, dtype, lams, mode, max_retries, growth, min_damping, widths)
    return BlockTriFactor(shape, lam, band=fac, order=order)


def factor(d: Tensor, l: Tensor, damping: Tensor | float = 0.0, mode: str = "identity",
           max_retries: int = 10, growth: float = 10.0, min_damping: float = 1e-8,
           method: str | None = None) -> BlockTriFactor:
    """Factor the block-tridiagonal SPD matrix; raise the damping per problem until it is PD.

    A problem whose blocks are not positive definite is refactored with ``damping * growth`` (at
    least ``min_damping`` times its largest diagonal entry); others keep their damping. If a
    problem is still not PD after ``max_retries`` tries, an ``InfeasibleError`` is raised instead
    of returning NaNs. ``method``: ``"band"`` or ``"blocks"`` (module docstring); None: band for
    float32/float64 on CPU, blocks otherwise.
    """
    if d.ndim != 4 or l.ndim != 4 or d.shape[-1] != d.shape[-2]:
        raise ValueError(f"expected D (B,T,n,n) and L (B,T-1,n,n), got {tuple(d.shape)}, {tuple(l.shape)}")
    if mode not in ("identity", "diag"):
        raise ValueError(f"unknown damping mode {mode!r} (expected 'identity' or 'diag')")
    if method is None:
        method = "band" if band_default(d) else "blocks"
    if method not in METHODS:
        raise ValueError(f"unknown factor method {method!r} (expected one of {', '.join(METHODS)})")
    b, t, n = d.shape[:3]
    if method == "band":
        return factor_band(lambda: lower_band(d, l).numpy(), (b, t, n), d.dtype, damping, mode, max_retries, growth,
                           min_damping)
    lam = torch.as_tensor(damping, dtype=d.dtype, device=d.device).expand(b).clone()
    # The first retry damping is relative to the problem's largest diagonal entry.
    floor = min_damping * torch.diagonal(d, dim1=-2, dim2=-1).abs().flatten(1).amax(1).nan_to_num(1.0)
    for _ in range(max_retries + 1):
        dd = damp(d, lam, mode)
        c_all, gt_all, info = _factor_once(dd, l)
        bad = (info != 0) | ~torch.isfinite(c_all).flatten(1).all(1)
        if not bool(bad.any()):
            break
        lam = torch.where(bad, torch.maximum(lam * growth, floor), lam)
    else:
        _not_pd(bad.nonzero().flatten().tolist(), lam)
    eye = torch.eye(d.shape[-1], dtype=d.dtype, device=d.device)
    cinv = torch.linalg.solve_triangular(c_all, eye.expand_as(c_all), upper=False)
    # G_t = L_t C_t^-T, so C_{t+1}^-1 G_t and C_t^-T G_t^T are batched products over all t.
    m_fwd = cinv[:, 1:] @ gt_all.mT
    m_bwd = cinv[:, :-1].mT @ gt_all
    return BlockTriFactor((b, t, n), lam, cinv=cinv, m_fwd=m_fwd, m_bwd=m_bwd)


def _band_solve(f: BlockTriFactor, r: Tensor) -> Tensor:
    """One pbtrs call on r (B, T, n, k), every problem at once (in the factor's ``order``)."""
    pbtrs = _lapack("pbtrs", r.dtype)
    rhs = r.detach().numpy()
    if f.order is not None:
        rhs = rhs[:, :, f.order]
    x, _ = pbtrs(f.band, rhs.reshape(-1, r.shape[-1]), lower=1)
    x = x.reshape(r.shape)
    if f.order is not None:
        out = np.empty_like(x)
        out[:, :, f.order] = x
        x = out
    return torch.from_numpy(x)


def solve(f: BlockTriFactor, rhs: Tensor) -> Tensor:
    """Solve ``A x = rhs`` with a factorization; rhs (B, T, n) or (B, T, n, k) for k RHS at once."""
    vec = rhs.ndim == 3
    r = rhs[..., None] if vec else rhs
    if f.band is not None:
        x = _RhsSolve.apply(r, f) if torch.is_grad_enabled() and r.requires_grad else _band_solve(f, r)
        return x[..., 0] if vec else x
    b, t, n = f.shape
    p = f.cinv @ r                      # C_t^-1 b_t for all t at once
    p_blocks = p.unbind(1)
    mf = f.m_fwd.unbind(1)
    ys = [p_blocks[0]]
    for i in range(1, t):
        ys.append(torch.baddbmm(p_blocks[i], mf[i - 1], ys[-1], alpha=-1.0))
    y = torch.stack(ys, 1)
    qv = (f.cinv.mT @ y).unbind(1)       # C_t^-T y_t for all t at once
    mb = f.m_bwd.unbind(1)
    xs = [qv[t - 1]]
    for i in range(t - 2, -1, -1):
        xs.append(torch.baddbmm(qv[i], mb[i], xs[-1], alpha=-1.0))
    x = torch.stack(xs[::-1], 1)
    return x[..., 0] if vec else x


_FACTOR_TENSORS = ("damping", "cinv", "m_fwd", "m_bwd")   # BlockTriFactor's tensor fields, in order


def _save_factor(ctx, fac: BlockTriFactor, *tensors: Tensor) -> None:
    """Save ``fac`` (after ``tensors``) as tensors, the band as a view of LAPACK's array: autograd
    then frees it after the backward with the other saved tensors, where on ctx it would live as
    long as the result (11 MB for an unrolled batch of 16); a retained graph keeps it."""
    parts = [getattr(fac, k) for k in _FACTOR_TENSORS]
    parts.append(torch.from_numpy(fac.band) if fac.band is not None else None)
    ctx.shape, ctx.order, ctx.present = fac.shape, fac.order, [p is not None for p in parts]
    ctx.save_for_backward(*tensors, *(p for p in parts if p is not None))


def _saved_factor(ctx) -> tuple[BlockTriFactor, list[Tensor]]:
    """The factor ``_save_factor`` saved, and the tensors saved before it."""
    saved = ctx.saved_tensors
    head = len(saved) - sum(ctx.present)
    rest = iter(saved[head:])
    *parts, band = (next(rest) if here else None for here in ctx.present)
    return (BlockTriFactor(ctx.shape, *parts, band=band.numpy() if band is not None else None, order=ctx.order),
            list(saved[:head]))


class _RhsSolve(torch.autograd.Function):
    """x = A^-1 b for a band factor, differentiable in b (LAPACK is outside autograd)."""

    @staticmethod
    def forward(ctx, rhs: Tensor, fac: BlockTriFactor) -> Tensor:  # type: ignore[override]
        _save_factor(ctx, fac)
        return _band_solve(fac, rhs)

    @staticmethod
    def backward(ctx, gx: Tensor):  # type: ignore[override]
        return _band_solve(_saved_factor(ctx)[0], gx), None


class _BlockTriSolve(torch.autograd.Function):
    """x = A^-1 b with A given by its blocks; backward reuses the factorization (A is symmetric)."""

    @staticmethod
    def forward(ctx, d: Tensor, l: Tensor, rhs: Tensor, fac: BlockTriFactor) -> Tensor:  # type: ignore[override]
        x = solve(fac, rhs)
        _save_factor(ctx, fac, x)
        return x

    @staticmethod
    def backward(ctx, gx: Tensor):  # type: ignore[override]
        fac, (x,) = _saved_factor(ctx)
        w = solve(fac, gx)
        gd = gl = None
        if ctx.needs_input_grad[0]:
            wx = w[..., :, None] * x[..., None, :]
            gd = -0.5 * (wx + wx.mT)
        if ctx.needs_input_grad[1]:
            gl = -(w[:, 1:, :, None] * x[:, :-1, None, :] + x[:, 1:, :, None] * w[:, :-1, None, :])
        return gd, gl, w, None


def blocktri_solve(d: Tensor, l: Tensor, rhs: Tensor, damping: Tensor | float = 0.0,
                   mode: str = "identity", method: str | None = None) -> tuple[Tensor, BlockTriFactor]:
    """Differentiable solve of the damped system for one RHS (B, T, n); returns (x, factor).

    Gradients flow to ``d``, ``l`` and ``rhs`` through one adjoint solve with the same factor. The
    damping is treated as a constant (it is part of the matrix that was actually solved).
    """
    with torch.no_grad():
        fac = factor(d.detach(), l.detach(), damping, mode, method=method)
    dd = damp(d, fac.damping, mode)
    return _BlockTriSolve.apply(dd, l, rhs, fac), fac


def dense_from_blocks(d: Tensor, l: Tensor) -> Tensor:
    """The dense (B, T n, T n) matrix of the blocks; a reference for tests only."""
    b, t, n, _ = d.shape
    a = d.new_zeros(b, t * n, t * n)
    for i in range(t):
        a[:, i * n:(i + 1) * n, i * n:(i + 1) * n] = d[:, i]
        if i + 1 < t:
            a[:, (i + 1) * n:(i + 2) * n, i * n:(i + 1) * n] = l[:, i]
            a[:, i * n:(i + 1) * n, (i + 1) * n:(i + 2) * n] = l[:, i].mT
    return a
