"""Each factor's Jacobian against central finite differences or autograd (float64)."""
import pytest
import torch

from spidp.planner.factors import (NormalEquations, collision_error, gp_matrices, gp_prior_error,
                                   limit_error, limit_violation, ordered, pose_error, priors, so3_right_jacobian_inv,
                                   summed_at)
from spidp.planner.blocktri import dense_from_blocks, lower_band
from spidp.planner.lie import so3_exp, so3_log

pytestmark = pytest.mark.usefixtures("float64")
DOF = 3


def toy_pose(q: torch.Tensor) -> torch.Tensor:
    """A smooth 3-joint 'arm' (q (..., 3) -> pose (..., 4, 4)) standing in for robot FK."""
    axes = torch.eye(3)
    r = torch.eye(3).expand(*q.shape[:-1], 3, 3)
    p = torch.zeros(*q.shape[:-1], 3)
    for j in range(3):
        r = r @ so3_exp(q[..., j:j + 1] * (axes[j] + 0.3 * axes[(j + 1) % 3]))
        p = p + r @ torch.tensor([0.3, 0.1 * j, 0.05])
    top = torch.cat((r, p[..., None]), -1)
    bottom = torch.tensor([0.0, 0, 0, 1]).expand(*q.shape[:-1], 1, 4)
    return torch.cat((top, bottom), -2)


def geometric_jacobian(q: torch.Tensor) -> torch.Tensor:
    """Base-frame geometric Jacobian [v; w] of toy_pose by autograd (single q)."""
    dT = torch.autograd.functional.jacobian(toy_pose, q)  # (4, 4, dof)
    r = toy_pose(q)[:3, :3]
    jv = dT[:3, 3, :]
    jw = torch.stack([_vee(dT[:3, :3, k] @ r.T) for k in range(q.shape[0])], -1)
    return torch.cat((jv, jw), 0)


def _vee(m):
    return torch.stack((m[2, 1], m[0, 2], m[1, 0]))


def central_fd(f, x, eps=1e-6):
    cols = []
    for k in range(x.numel()):
        dx = torch.zeros_like(x).flatten()
        dx[k] = eps
        dx = dx.reshape(x.shape)
        cols.append((f(x + dx) - f(x - dx)) / (2 * eps))
    return torch.stack(cols, -1)


def test_gp_qinv_is_inverse_of_q():
    dt, qc = 0.1, torch.tensor([1.0, 2.0, 0.5])
    phi, qinv = gp_matrices(dt, qc)
    qcm = torch.diag(qc)
    q = torch.cat((torch.cat((dt**3 / 3 * qcm, dt**2 / 2 * qcm), 1), torch.cat((dt**2 / 2 * qcm, dt * qcm), 1)), 0)
    assert torch.allclose(qinv @ q, torch.eye(6), atol=1e-9)
    x = torch.randn(6)
    assert torch.allclose(phi @ x, torch.cat((x[:3] + dt * x[3:], x[3:])))


def test_right_jacobian_inverse_matches_fd():
    for phi in (torch.tensor([0.3, -0.2, 0.5]), torch.tensor([1e-5, 2e-5, -1e-5]), torch.tensor([1.2, 1.0, -1.4])):
        f = lambda d: so3_log(so3_exp(phi) @ so3_exp(d))
        fd = central_fd(f, torch.zeros(3))
        assert torch.allclose(so3_right_jacobian_inv(phi), fd, atol=1e-7), phi


def test_pose_error_jacobian_matches_fd():
    torch.manual_seed(0)
    q = torch.tensor([0.4, -0.7, 1.1])
    target = toy_pose(torch.tensor([0.1, -0.2, 0.6]))
    e, j = pose_error(toy_pose(q), geometric_jacobian(q), target)
    fd = central_fd(lambda x: pose_error(toy_pose(x), geometric_jacobian(x), target)[0], q)
    assert torch.allclose(j, fd, atol=1e-6), (j - fd).abs().max()
    assert torch.allclose(e[:3], toy_pose(q)[:3, 3] - target[:3, 3])


def test_collision_error_jacobian_matches_fd():
    obstacle, r_obs = torch.tensor([0.85, 0.55, 0.3]), 0.2
    radii = torch.tensor([0.05, 0.08])

    def centers(q):
        p = toy_pose(q)
        return torch.stack((p[:3, 3], p[:3, :3] @ torch.tensor([0.1, 0.0, 0.0]) + p[:3, 3]))

    def sdf(c):
        v = c - obstacle
        n = v.norm(dim=-1, keepdim=True)
        return n.squeeze(-1) - r_obs, v / n

    def h_of(q):
        dist, grad = sdf(centers(q))
        return collision_error(dist, grad, radii, torch.zeros(2, 3, DOF), 0.05)[0]

    q = torch.tensor([0.2, -0.1, 0.3])
    cj = torch.autograd.functional.jacobian(centers, q)  # (S, 3, dof)
    dist, grad = sdf(centers(q))
    h, j = collision_error(dist, grad, radii, cj, 0.05)
    assert (h > 0).any(), "test configuration should have an active sphere"
    fd = central_fd(h_of, q)
    assert torch.allclose(j, fd, atol=1e-6)


def test_limit_error_jacobian_only_for_violations():
    lower, upper = torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0])
    x = torch.tensor([1.3, 0.2, -1.5])
    h, jd = limit_error(x, lower, upper)
    assert torch.allclose(h, torch.tensor([0.3, 0.0, -0.5]))
    fd = central_fd(lambda y: limit_error(y, lower, upper)[0], x)
    assert torch.allclose(torch.diag(jd), fd, atol=1e-8)


def test_limit_factor_is_the_diagonal_factor_of_the_limit_error():
    """``add_limit_factor`` (the linearization's limits: ``limit_violation``, whose Jacobian
    diagonal is h != 0) adds the numbers ``add_diag_factor`` adds with ``limit_error``'s h and
    Jacobian, bit for bit, and the same gradient in x."""
    gen = torch.Generator().manual_seed(5)
    b, t, n = 2, 5, 2 * DOF
    lo, hi = -torch.rand(n, generator=gen), torch.rand(n, generator=gen)
    x = 1.5 * torch.randn(b, t, n, generator=gen)
    x[0, 1, :2] = hi[:2]                                  # on a limit: no violation there
    mine, ref = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    a, r = NormalEquations(b, t, DOF, x), NormalEquations(b, t, DOF, x)
    h = limit_violation(mine, lo, hi)
    a.add_limit_factor("limits", h, 7.0)
    hr, jd = limit_error(ref, lo, hi)
    r.add_diag_factor("limits", hr, jd, 7.0)
    assert 0 < int((jd > 0).sum()) < jd.numel()
    assert torch.equal(h, hr) and torch.equal(a.diag, r.diag) and torch.equal(a.gdiag, r.gdiag)
    assert torch.equal(a.costs["limits"], r.costs["limits"])
    (g,) = torch.autograd.grad(a.gdiag.sum() + a.costs["limits"].sum(), mine)
    (g_ref,) = torch.autograd.grad(r.gdiag.sum() + r.costs["limits"].sum(), ref)
    assert torch.allclose(g, g_ref, rtol=1e-14, atol=0)


def test_normal_equations_equal_autograd_hessian_for_linear_factors():
    """GP + start + goal + limits are linear (piecewise): GN system == exact Hessian/gradient."""
    torch.manual_seed(1)
    b, t = 2, 5
    theta = torch.randn(b, t, 2 * DOF)
    phi, qinv = gp_matrices(0.25, torch.tensor([1.0, 0.5, 2.0]))
    start, goal = torch.randn(b, 2 * DOF), torch.randn(b, 2 * DOF)
    lower, upper = -torch.ones(2 * DOF) * 0.8, torch.ones(2 * DOF) * 0.8
    wdiag = torch.full((b, 1, 2 * DOF), 30.0)

    def build(th):
        ne = NormalEquations(b, t, DOF, th)
        ne.add_gp(gp_prior_error(th, phi), phi, qinv)
        ne.add_diag_factor("start", th[:, :1] - start[:, None], torch.ones_like(wdiag), wdiag, at=0)
        ne.add_diag_factor("goal", th[:, -1:] - goal[:, None], torch.ones_like(wdiag), wdiag, at=-1)
        h, jd = limit_error(th, lower, upper)
        ne.add_diag_factor("limits", h, jd, torch.full_like(h, 7.0))
        # a q-only factor with a fixed linear Jacobian
        a = torch.arange(2 * DOF * DOF, dtype=th.dtype).reshape(2 * DOF, DOF) / 10
        ne.add_q_factor("lin", th[:, :, :DOF] @ a.T, a.expand(b, t, -1, -1), torch.full((b, t, 2 * DOF), 3.0))
        return ne

    ne = build(theta)
    d, l, g = ne.assemble()
    th = theta.clone().requires_grad_(True)
    cost = build(th).total_cost().sum()
    (grad,) = torch.autograd.grad(cost, th)
    assert torch.allclose(g, grad, atol=1e-8)
    for k in range(b):
        hess = torch.autograd.functional.hessian(lambda x: build(
            torch.cat((theta[:k], x[None], theta[k + 1:]))).total_cost()[k], theta[k])
        n = t * 2 * DOF
        assert torch.allclose(dense_from_blocks(d, l)[k], hess.reshape(n, n), atol=1e-7)


def _sphere_inputs(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    g, c = (torch.randn(2, 3, 5, 3, generator=gen).requires_grad_(True) for _ in range(2))
    z, o = (torch.randn(2, 3, 4, 3, generator=gen).requires_grad_(True) for _ in range(2))
    return g, c, z, o


def test_sphere_jacobian_value_and_custom_backward():
    """-g_s . (z_j x (c_s - o_j)) as the explicit triple product, and the hand-written backward
    against finite differences (gradcheck) and against autograd of the explicit product."""
    from spidp.planner.factors import sphere_jacobian
    g, c, z, o = _sphere_inputs()
    ref = -(g[..., :, None, :] * torch.linalg.cross(z[..., None, :, :].expand(2, 3, 5, 4, 3),
                                                       c[..., :, None, :] - o[..., None, :, :], dim=-1)).sum(-1)
    out = sphere_jacobian(g, c, z, o)
    assert out.shape == (2, 3, 5, 4)
    assert torch.allclose(out, ref, atol=1e-12)
    assert torch.autograd.gradcheck(sphere_jacobian, (g, c, z, o))
    w = torch.randn(2, 3, 5, 4, generator=torch.Generator().manual_seed(1))
    mine = torch.autograd.grad((out * w).sum(), (g, c, z, o))
    auto = torch.autograd.grad((ref * w).sum(), (g, c, z, o))
    for a, b in zip(mine, auto):
        assert torch.allclose(a, b, atol=1e-12)


def test_collision_normal_is_xtx_and_xtv_with_exact_gradients():
    """(X^T X, X^T v) with X = scale * mask * J: values against the plain products, gradients of both
    outputs against finite differences (gradcheck), mask and scale constant."""
    from spidp.planner.factors import collision_normal, sphere_jacobian
    g, c, z, o = _sphere_inputs(2)
    gen = torch.Generator().manual_seed(3)
    mask = (torch.rand(5, 4, generator=gen) > 0.3).to(torch.float64)
    scale = torch.rand(2, 3, 5, generator=gen)
    v = torch.randn(2, 3, 5, generator=gen).requires_grad_(True)
    x = sphere_jacobian(g, c, z, o) * mask * scale[..., None]
    jtj, jtv = collision_normal(g, c, z, o, mask, scale, v)
    assert torch.allclose(jtj, x.mT @ x, atol=1e-12)
    assert torch.allclose(jtv, (x.mT @ v[..., None]).squeeze(-1), atol=1e-12)
    assert not torch.allclose(jtj, torch.zeros_like(jtj))
    for pick in (lambda r: r, lambda r: r[0], lambda r: r[1]):  # both outputs, each alone
        assert torch.autograd.gradcheck(lambda *a: pick(collision_normal(*a[:4], mask, scale, a[4])),
                                        (g, c, z, o, v))


def test_gram_backward_matches_autograd():
    from spidp.planner.factors import _gram
    x = torch.randn(2, 3, 5, 4, generator=torch.Generator().manual_seed(5)).requires_grad_(True)
    assert torch.allclose(_gram(x), x.mT @ x)
    assert torch.autograd.gradcheck(_gram, (x,))


def test_interval_normal_equals_dense_rows_on_both_neighbours():
    """States between waypoints, each q(tau) = e . [q_i, qd_i, q_{i+1}, qd_{i+1}] with q-Jacobian
    rows J: the blocks and gradient equal sum R^T W R and R^T W h of the dense rows R = [e_0 J,
    e_1 J | e_2 J, e_3 J] on the two neighbouring states, in both problems of the batch."""
    gen = torch.Generator().manual_seed(7)
    b, t, p, m = 2, 5, 6, 3
    n = 2 * DOF
    interval = torch.tensor([0, 0, 3, 5, 6, 7])                    # flat b (T-1) + i
    coef = torch.randn(p, 4, generator=gen)
    jac = torch.randn(p, m, DOF, generator=gen)
    w = torch.rand(p, m, generator=gen) + 0.5
    h = torch.randn(p, m, generator=gen)
    ne = NormalEquations(b, t, DOF, torch.zeros(b, t, n))
    jtwj = jac.mT @ (w[..., None] * jac)
    jtwh = (jac.mT @ (w * h)[..., None]).squeeze(-1)
    problem = (interval // (t - 1))[:, None].expand(p, m).flatten()
    ne.add_interval_normal("interp", h.flatten(), w.flatten(), problem, jtwj, jtwh, interval, coef)
    d, l, g = ne.assemble()
    a_ref, g_ref = torch.zeros(b, t * n, t * n), torch.zeros(b, t * n)
    for k in range(p):
        bb, i = divmod(int(interval[k]), t - 1)
        row = torch.zeros(m, t * n)
        for slot in range(4):                                      # [q_i, qd_i, q_{i+1}, qd_{i+1}]
            start = (i + slot // 2) * n + (slot % 2) * DOF
            row[:, start:start + DOF] = coef[k, slot] * jac[k]
        a_ref[bb] += row.T @ (w[k][:, None] * row)
        g_ref[bb] += row.T @ (w[k] * h[k])
    assert torch.allclose(dense_from_blocks(d, l), a_ref, atol=1e-10)
    assert torch.allclose(g.flatten(1), g_ref, atol=1e-10)
    assert torch.allclose(ne.total_cost(), torch.stack([(0.5 * w * h * h)[interval // (t - 1) == k].sum()
                                                        for k in range(b)]))


def test_summed_at_is_index_puts_accumulation_to_the_bit():
    """Repeated indices in any order: the in-place sums (no autograd) are index_put's, bit for bit,
    and rows that autograd records get index_put's gradient (each row's, by its index)."""
    gen = torch.Generator().manual_seed(11)
    index = torch.tensor([3, 0, 3, 3, 7, 0, 1, 3])
    rows = torch.randn(8, 5, 4, generator=gen) * torch.logspace(-8, 8, 8)[:, None, None]
    expect = torch.zeros(9, 5, 4).index_put((index,), rows, accumulate=True)
    assert torch.equal(summed_at(torch.zeros(9, 5, 4), index, rows), expect)
    with torch.inference_mode():
        assert torch.equal(summed_at(torch.zeros(9, 5, 4), index, rows), expect)
    leaf = rows.clone().requires_grad_(True)
    out = summed_at(torch.zeros(9, 5, 4), index, leaf)
    weight = torch.randn(9, 5, 4, generator=gen)
    (out * weight).sum().backward()
    assert torch.equal(out.detach(), expect) and torch.equal(leaf.grad, weight[index])


@pytest.mark.parametrize("terms", [(), ("q",), ("q", "limits"), ("q", "limits", "pair"), ("pair",)])
def test_lower_band_from_the_terms_is_the_blocks_band_to_the_bit(terms):
    """``NormalEquations.lower_band`` (the priors' band plus each term, for the iterations
    without autograd) equals ``blocktri.lower_band`` of ``assemble``'s blocks in its
    interleaved order exactly, for a subset of the priors too, with only the diagonals that can
    be nonzero (the GP prior's n + 2, all 2n with pair terms); the priors' bands are not changed."""
    gen = torch.Generator().manual_seed(3)
    b, t, n = 3, 6, 2 * DOF
    phi, qinv = gp_matrices(0.2, torch.tensor([1.0, 0.5, 2.0]))
    pri = priors(phi.expand(b, n, n), qinv.expand(b, n, n), t, torch.randn(b, 2, n, generator=gen),
                 torch.rand(b, 2, n, generator=gen) * 1e3)
    for p, bb in ((pri, b), (pri.subset(torch.tensor([2, 0])), 2)):
        before = p.bands.clone()
        theta = torch.randn(bb, t, n, generator=gen)
        ne = NormalEquations(bb, t, DOF, theta)
        ne.add_priors(theta, p)
        if "q" in terms:
            # blocks not symmetric: the band must take the lower triangles
            ne.add_q_normal("q", torch.zeros(bb, t, 1), 1.0, torch.randn(bb, t, DOF, DOF, generator=gen),
                            torch.randn(bb, t, DOF, generator=gen))
        if "limits" in terms:
            h, jd = limit_error(theta, -torch.ones(n) * 0.5, torch.ones(n) * 0.5)
            ne.add_diag_factor("limits", h, jd, 7.0)
        if "pair" in terms:
            k = 5
            interval = torch.randint(0, (bb - 1) * (t - 1), (k,), generator=gen)   # none in the last problem
            ne.add_interval_normal("interp", torch.randn(k * 2, generator=gen), torch.ones(k * 2),
                                   (interval // (t - 1)).repeat_interleave(2), torch.randn(k, DOF, DOF, generator=gen),
                                   torch.randn(k, DOF, generator=gen), interval, torch.randn(k, 4, generator=gen))
        d, l, g = ne.assemble()
        band, full = torch.from_numpy(ne.lower_band()), lower_band(*ordered(d, l))
        w = band.shape[-1]            # only the diagonals that can be nonzero: all with pair terms
        assert w == (2 * n if "pair" in terms else n + 2)
        assert torch.equal(band, full[..., :w]) and not full[..., w:].any()
        assert torch.equal(ne.gradient(), g)
        assert torch.equal(p.bands, before)
        if "pair" in terms:   # each problem's diagonals: all 2n where it has pair terms
            has = [bool((interval // (t - 1) == k).any()) for k in range(bb)]
            assert ne.band_widths() == (None if all(has) else [2 * n if h else n + 2 for h in has])
        else:
            assert ne.band_widths() is None
