"""The block-tridiagonal solver against the dense reference (values, gradients, guard)."""
import gc
import weakref

import pytest
import torch

from spidp.lang.diagnostics import InfeasibleError
from spidp.planner.blocktri import (METHODS, blocktri_solve, dense_from_blocks, factor, factor_band, interleaved,
                                    lower_band, solve)

B, T, N = 3, 7, 4


def random_system(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    jd = torch.randn(B, T, N, N, generator=g, dtype=torch.float64)
    jl = torch.randn(B, T - 1, N, N, generator=g, dtype=torch.float64)
    # A = J^T J + I with J block lower-bidiagonal is SPD and block-tridiagonal.
    dense_j = torch.zeros(B, T * N, T * N, dtype=torch.float64)
    for t in range(T):
        dense_j[:, t * N:(t + 1) * N, t * N:(t + 1) * N] = jd[:, t]
        if t + 1 < T:
            dense_j[:, (t + 1) * N:(t + 2) * N, t * N:(t + 1) * N] = jl[:, t]
    a = dense_j.mT @ dense_j + torch.eye(T * N, dtype=torch.float64)
    d = torch.stack([a[:, t * N:(t + 1) * N, t * N:(t + 1) * N] for t in range(T)], 1)
    l = torch.stack([a[:, (t + 1) * N:(t + 2) * N, t * N:(t + 1) * N] for t in range(T - 1)], 1)
    rhs = torch.randn(B, T, N, generator=g, dtype=torch.float64)
    return d, l, rhs


def test_blocks_roundtrip_dense():
    d, l, _ = random_system()
    a = dense_from_blocks(d, l)
    assert torch.allclose(a, a.mT)
    assert torch.linalg.eigvalsh(a).min() > 0.5


@pytest.mark.parametrize("method", METHODS)
def test_solve_matches_dense(method):
    d, l, rhs = random_system()
    fac = factor(d, l, method=method)
    x = solve(fac, rhs)
    ref = torch.linalg.solve(dense_from_blocks(d, l), rhs.reshape(B, T * N)).reshape(B, T, N)
    assert torch.allclose(x, ref, atol=1e-10, rtol=1e-10)


def gp_like_system(seed: int = 0):
    """A system shaped as the planner's without pair terms: per waypoint [q, qd] (N = 2 dof),
    the q block dense, and neighbours coupled joint by joint (q_j, qd_j with q_j, qd_j)."""
    g = torch.Generator().manual_seed(seed)
    d, l, rhs = random_system(seed)
    dof = N // 2
    same_joint = (torch.arange(N)[:, None] % dof == torch.arange(N)[None, :] % dof).to(d)
    q_block = torch.zeros(N, N, dtype=d.dtype)
    q_block[:dof, :dof] = 1
    l = l * same_joint
    d = d * torch.maximum(same_joint, q_block) + 3 * N * torch.eye(N, dtype=d.dtype)
    return d, l, torch.randn(B, T, N, 2, generator=g, dtype=torch.float64)


def test_band_factor_by_widths_is_the_full_width_factor():
    """``factor_band`` with per-problem ``widths`` (problems whose band ends early factored in
    their own ``pbtrf`` at their width, their factor padded with zero diagonals) solves as the
    full-width factor does and leaves the narrow problems' extra diagonals zero; the damping
    retry still applies."""
    d, l, rhs = gp_like_system(4)
    o = torch.tensor(interleaved(N))
    d[1], l[1] = random_system(5)[0][1], random_system(5)[1][1]     # problem 1 couples all of both waypoints
    band = lower_band(d[..., o, :][..., o], l[..., o, :][..., o])
    assert band[1, :, N + 2:].any() and not band[[0, 2], :, N + 2:].any()
    make = lambda: band.contiguous().numpy().copy()  # noqa: E731
    full = factor_band(make, (B, T, N), d.dtype, 0.0, order=interleaved(N))
    grouped = factor_band(make, (B, T, N), d.dtype, 0.0, order=interleaved(N), widths=[N + 2, 2 * N, N + 2])
    assert grouped.band.shape == full.band.shape
    per = grouped.band.T.reshape(B, T * N, 2 * N)          # problem, column, diagonal
    assert not per[[0, 2], :, N + 2:].any() and per[1, :, N + 2:].any()
    x, ref = solve(grouped, rhs), solve(full, rhs)
    assert torch.allclose(x, ref, rtol=1e-12, atol=1e-12)
    dense = torch.linalg.solve(dense_from_blocks(d, l), rhs.reshape(B, T * N, 2)).reshape(B, T, N, 2)
    assert torch.allclose(x, dense, atol=1e-10, rtol=1e-10)
    bad = band.clone()
    bad[2, :, 0] = -1.0                                   # not PD: the retry path damps problem 2
    damped = factor_band(lambda: bad.contiguous().numpy().copy(), (B, T, N), d.dtype, 0.0, order=interleaved(N),
                         widths=[N + 2, 2 * N, N + 2])
    assert damped.damping[2] > 0 and damped.damping[0] == 0 == damped.damping[1]


@pytest.mark.parametrize("width", ["all", "used"])
def test_band_factor_in_interleaved_order(width):
    """``factor_band`` on the band of the blocks with each waypoint's variables interleaved
    (q_1, qd_1, ...), all 2N diagonals or only the N + 2 that the joint-by-joint coupling fills:
    the dense solution, in the variables' own order."""
    d, l, rhs = gp_like_system(4)
    o = torch.tensor(interleaved(N))
    band = lower_band(d[..., o, :][..., o], l[..., o, :][..., o])
    assert not band[..., N + 2:].any() and band[..., N + 1].any()
    keep = 2 * N if width == "all" else N + 2
    fac = factor_band(lambda: band[..., :keep].contiguous().numpy().copy(), (B, T, N), d.dtype, 0.0,
                      order=interleaved(N))
    assert fac.band.shape[0] == keep
    x = solve(fac, rhs)
    ref = torch.linalg.solve(dense_from_blocks(d, l), rhs.reshape(B, T * N, 2)).reshape(B, T, N, 2)
    assert torch.allclose(x, ref, atol=1e-10, rtol=1e-10)
    assert interleaved(12).tolist() == [0, 6, 1, 7, 2, 8, 3, 9, 4, 10, 5, 11]


@pytest.mark.parametrize("method", METHODS)
def test_many_rhs_reuse_factor(method):
    d, l, _ = random_system(1)
    fac = factor(d, l, method=method)
    rhs = torch.randn(B, T, N, 5, dtype=torch.float64)
    x = solve(fac, rhs)
    a = dense_from_blocks(d, l)
    ref = torch.linalg.solve(a, rhs.reshape(B, T * N, 5)).reshape(B, T, N, 5)
    assert torch.allclose(x, ref, atol=1e-10)


@pytest.mark.parametrize("method", METHODS)
def test_damping_identity_and_diag(method):
    d, l, rhs = random_system(2)
    a = dense_from_blocks(d, l)
    for mode, extra in (("identity", 0.5 * torch.eye(T * N, dtype=torch.float64)),
                        ("diag", 0.5 * torch.diag_embed(torch.diagonal(a, dim1=-2, dim2=-1)))):
        x = solve(factor(d, l, 0.5, mode, method=method), rhs)
        ref = torch.linalg.solve(a + extra, rhs.reshape(B, T * N)).reshape(B, T, N)
        assert torch.allclose(x, ref, atol=1e-10), mode


@pytest.mark.parametrize("method", METHODS)
def test_gradient_matches_dense(method):
    d, l, rhs = random_system(3)
    w = torch.randn(B, T, N, dtype=torch.float64)
    leaves = [t.clone().requires_grad_(True) for t in (d, l, rhs)]
    x, _ = blocktri_solve(*leaves, method=method)
    grads = torch.autograd.grad((w * x).sum(), leaves)
    ref_leaves = [t.clone().requires_grad_(True) for t in (d, l, rhs)]
    a = dense_from_blocks(ref_leaves[0], ref_leaves[1])
    a = 0.5 * (a + a.mT)  # symmetric use of the diagonal blocks, as the block solver reads them
    xr = torch.linalg.solve(a, ref_leaves[2].reshape(B, T * N, 1)).reshape(B, T, N)
    ref = torch.autograd.grad((w * xr).sum(), ref_leaves)
    for g, r in zip(grads, ref):
        assert torch.allclose(g, r, atol=1e-9), (g - r).abs().max()


@pytest.mark.parametrize("method", METHODS)
def test_guard_raises_damping_per_problem(method):
    d, l, rhs = random_system(4)
    d = d.clone()
    d[1, 3] = -torch.eye(N, dtype=torch.float64) * 50.0  # problem 1 is indefinite
    fac = factor(d, l, 0.0, method=method)
    assert fac.damping[0] == 0 and fac.damping[2] == 0 and fac.damping[1] > 0
    x = solve(fac, rhs)
    assert torch.isfinite(x).all()


@pytest.mark.parametrize("method", METHODS)
def test_guard_gives_up_with_clear_error(method):
    d, l, rhs = random_system(5)
    d = d.clone()
    d[0, 0, 0, 0] = float("nan")
    with pytest.raises(InfeasibleError, match="not positive definite"):
        factor(d, l, 0.0, max_retries=2, method=method)


def test_band_and_blocks_agree_in_float32_and_single_waypoint():
    for dtype, tol in ((torch.float32, 1e-4), (torch.float64, 1e-12)):
        d, l, rhs = (x.to(dtype) for x in random_system(6))
        x_band, x_blocks = (solve(factor(d, l, 1e-3, method=m), rhs) for m in METHODS)
        assert x_band.dtype == dtype and torch.allclose(x_band, x_blocks, atol=tol, rtol=tol)
    d, l, rhs = random_system(7)
    one = [solve(factor(d[:, :1], l[:, :0], method=m), rhs[:, :1]) for m in METHODS]   # T = 1: no coupling
    assert torch.allclose(one[0], torch.linalg.solve(d[:, 0], rhs[:, 0, :, None])[..., 0][:, None], atol=1e-12)
    assert torch.allclose(one[0], one[1], atol=1e-12)


def test_band_solve_is_differentiable_in_the_right_hand_side():
    d, l, rhs = random_system(8)
    r = rhs.clone().requires_grad_(True)
    w = torch.randn(B, T, N, dtype=torch.float64)
    x = solve(factor(d, l, method="band"), r)
    (g,) = torch.autograd.grad((w * x).sum(), r)
    assert torch.allclose(g, solve(factor(d, l, method="blocks"), w), atol=1e-10)


@pytest.mark.parametrize("indefinite", [False, True])
def test_band_batch_solves_each_problem_as_alone(indefinite):
    # the band method factors the batch as one block-diagonal band (falling back to one problem
    # at a time when a problem needs more damping): each problem's solution is its own
    d, l, rhs = random_system(6)
    d = d.clone()
    if indefinite:
        d[2, 1] = -torch.eye(N, dtype=torch.float64) * 50.0
    fac = factor(d, l, 1e-3, method="band")
    x = solve(fac, rhs)
    for k in range(B):
        alone = factor(d[k:k + 1], l[k:k + 1], 1e-3, method="band")
        assert alone.damping[0] == fac.damping[k]
        torch.testing.assert_close(x[k:k + 1], solve(alone, rhs[k:k + 1]), rtol=1e-12, atol=1e-14)
    assert (fac.damping[2] > 1e-3) == indefinite


@pytest.mark.parametrize("method,through", [(m, w) for m in METHODS for w in ("blocktri_solve", "solve")])
def test_the_backward_frees_the_factor_unless_the_graph_is_retained(method, through):
    """The solve's result may outlive its backward (a plan's result kept by its caller): autograd
    frees the factor with the other saved tensors then, and keeps it for a retained graph
    (through the system's blocks, or only the right-hand side)."""
    d, l, rhs = random_system(4)
    if through == "solve":
        fac, leaves = factor(d, l, method=method), [rhs.clone().requires_grad_(True)]
        x = solve(fac, leaves[0])
    else:
        leaves = [t.clone().requires_grad_(True) for t in (d, l, rhs)]
        x, fac = blocktri_solve(*leaves, method=method)
    held = weakref.ref(fac.band if fac.band is not None else fac.cinv)
    first = torch.autograd.grad(x.sum(), leaves, retain_graph=True)
    again = torch.autograd.grad(x.sum(), leaves, retain_graph=True)   # the retained graph still has it
    assert all(torch.equal(a, b) for a, b in zip(first, again))
    x.sum().backward()
    del fac
    gc.collect()
    assert held() is None and x.grad_fn is not None    # freed, though the result and its graph live on
