"""SDF grid: exact values on the grid, both lookup methods, autograd, movable poses, meshes, cache."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from spidp.lang.diagnostics import ConfigError
from spidp.planner.checker import obstacle_distance
from spidp.planner.scene import Obstacle, Scene, frame_with_z, make_pose, rotvec_to_matrix
from spidp.planner.sdf import FAR, SDF, content_key

BOUNDS = ((-0.6, -0.6, -0.2), (0.6, 0.6, 0.8))
RES = 0.02


def primitives(movable: bool = False) -> list[Obstacle]:
    return [
        Obstacle("box", "box", make_pose((0.3, 0.0, 0.2), rotvec_to_matrix([0, 0, 0.4])), (0.2, 0.3, 0.16)),
        Obstacle("ball", "sphere", make_pose((-0.25, 0.2, 0.4)), (0.1,), movable=movable),
        Obstacle("post", "cylinder", make_pose((0.0, -0.3, 0.3)), (0.06, 0.3)),
        Obstacle("floor", "plane", make_pose((0, 0, -0.1))),
    ]


def exact(obstacles, p: np.ndarray) -> np.ndarray:
    return np.min([obstacle_distance(o, p) for o in obstacles], axis=0)


@pytest.fixture(scope="module")
def field(tmp_path_factory):
    scene = Scene("prims", primitives(), BOUNDS, RES)
    return scene, SDF.build(scene, cache_dir=tmp_path_factory.mktemp("cache"))


def near_points(obstacles, n: int, seed: int = 0) -> torch.Tensor:
    """Random points within 5 cm of some obstacle surface, inside the grid."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(BOUNDS[0]) + 0.05, np.array(BOUNDS[1]) - 0.05
    p = rng.uniform(lo, hi, size=(20 * n, 3))
    d = exact(obstacles, p)
    return torch.from_numpy(p[np.abs(d) < 0.05][:n])


def test_grid_values_are_exact_primitive_distances(field):
    scene, sdf = field
    g = sdf.static
    idx = np.random.default_rng(1).integers(0, g.shape, size=(200, 3))
    pts = g.origin + idx * g.resolution
    truth = exact(scene.obstacles, pts)
    assert g.values.dtype == np.float32                  # stored in float32: rounding only
    assert np.all(np.abs(g.values[tuple(idx.T)] - truth) <= np.spacing(np.abs(truth).astype(np.float32)))
    d, _ = sdf.query(torch.from_numpy(pts))
    assert d.dtype == torch.float64
    assert np.allclose(d.numpy(), truth, rtol=0, atol=1.2e-7)


@pytest.mark.parametrize("method", ["trilinear", "gradmean26"])
def test_lookup_accuracy_near_surfaces(field, method):
    scene, sdf = field
    p = near_points(scene.obstacles, 400)
    d, g = sdf.query(p, method)
    err = np.abs(d.numpy() - exact(scene.obstacles, p.numpy()))
    assert np.median(err) < 0.1 * RES and err.max() < 0.5 * RES
    norm = g.norm(dim=-1)
    assert torch.median(norm) > 0.9 and norm.max() < 1.5


@pytest.mark.parametrize("method", ["trilinear", "gradmean26"])
def test_autograd_matches_returned_gradient(field, method):
    _, sdf = field
    p = near_points(field[0].obstacles, 100).requires_grad_(True)
    d, g = sdf.query(p, method)
    (dp,) = torch.autograd.grad(d.sum(), p)
    assert torch.allclose(dp, g, atol=1e-12)


def test_trilinear_gradient_is_derivative_of_value(field):
    _, sdf = field
    p = near_points(field[0].obstacles, 50, seed=3)
    _, g = sdf.query(p)
    eps = 1e-6
    for k in range(3):
        e = torch.zeros(3, dtype=p.dtype)
        e[k] = eps
        fd = (sdf.query(p + e)[0] - sdf.query(p - e)[0]) / (2 * eps)
        assert torch.allclose(fd, g[:, k], atol=1e-5)


def test_gradmean26_is_exact_for_a_linear_field():
    normal = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    scene = Scene("plane", [Obstacle("p", "plane", make_pose((0, 0, 0.1), frame_with_z(normal)))], BOUNDS, 0.05)
    sdf = SDF.build(scene, use_cache=False)
    p = torch.from_numpy(np.random.default_rng(0).uniform(BOUNDS[0], BOUNDS[1], size=(200, 3)))
    _, g = sdf.query(p, "gradmean26")
    # exact up to the float32 rounding of the stored values (~6e-8 m over 5 cm steps)
    assert torch.allclose(g, torch.from_numpy(normal).expand_as(g), rtol=0, atol=1e-5)


OUTSIDE = [[2.0, 0.0, 0.2], [0.0, -3.0, 0.5], [1.0, 1.0, 2.0], [0.3, 0.0, 0.9], [0.61, 0.0, 0.2]]


@pytest.mark.parametrize("closed", [True, False])
def test_outside_bounds_is_finite_and_conservative(closed):
    obstacles = primitives()[:3] if closed else primitives()     # the plane crosses the box
    sdf = SDF.build(Scene("o", obstacles, BOUNDS, RES), use_cache=False)
    assert sdf.static.closed == closed
    p = torch.tensor(OUTSIDE, dtype=torch.float64, requires_grad=True)
    d, g = sdf.query(p)
    truth = exact(obstacles, p.detach().numpy())
    assert torch.isfinite(d).all() and torch.isfinite(g).all()
    assert np.all(d.detach().numpy() <= truth + 1e-9)
    (dp,) = torch.autograd.grad(d.sum(), p)
    assert torch.isfinite(dp).all() and torch.allclose(dp, g, atol=1e-12)
    if closed:   # the bound approaches the truth far away
        assert d[1].item() > 0.9 * truth[1]


def test_float32_and_batched_shapes(field):
    _, sdf = field
    p64 = near_points(field[0].obstacles, 60).reshape(3, 4, 5, 3)
    d64, g64 = sdf.query(p64)
    d32, g32 = sdf.query(p64.float())
    assert d32.dtype == torch.float32 and d32.shape == (3, 4, 5) and g32.shape == (3, 4, 5, 3)
    assert torch.allclose(d32.double(), d64, atol=1e-5)
    assert sdf.to(dtype=torch.float32).query(p64.float(), "gradmean26")[0].dtype == torch.float32


def test_movable_obstacle_pose_is_a_differentiable_input(tmp_path):
    obstacles = primitives(movable=True)
    scene = Scene("mov", obstacles, BOUNDS, RES)
    sdf = SDF.build(scene, cache_dir=tmp_path)
    assert sdf.static is not None and list(sdf.movable) == ["ball"]
    pose = make_pose((0.1, 0.1, 0.5)).requires_grad_(True)
    p = torch.tensor([[0.1031, 0.0913, 0.6477], [0.2527, 0.1069, 0.5043], [0.0037, -0.0071, 0.4969]],
                     dtype=torch.float64)
    d, g = sdf.query(p, obstacle_poses={"ball": pose})
    moved = [obstacles[0], obstacles[2], obstacles[3],
             Obstacle("ball", "sphere", pose.detach(), (0.1,))]
    assert np.allclose(d.detach().numpy(), exact(moved, p.numpy()), atol=0.2 * RES)
    (dpose,) = torch.autograd.grad(d.sum(), pose)
    eps = 1e-6
    for k in range(3):
        e = torch.zeros(4, 4, dtype=torch.float64)
        e[k, 3] = eps
        fd = (sdf.query(p, obstacle_poses={"ball": pose.detach() + e})[0].sum()
              - sdf.query(p, obstacle_poses={"ball": pose.detach() - e})[0].sum()) / (2 * eps)
        assert abs(fd.item() - dpose[k, 3].item()) < 1e-5
    # a batch of poses broadcasts over the leading dimension of the points
    poses = torch.stack([make_pose((0.1, 0.1, 0.5)), make_pose((0.1, 0.1, 0.1))])
    db, _ = sdf.query(p.expand(2, 3, 3), obstacle_poses={"ball": poses})
    assert torch.allclose(db[0], d.detach()) and not torch.allclose(db[1], d.detach())
    with pytest.raises(ConfigError, match="not movable"):
        sdf.query(p, obstacle_poses={"box": pose})


@pytest.mark.parametrize("closed", [True, False])
@pytest.mark.parametrize("method", ["trilinear", "gradmean26"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_numpy_lookup_equals_the_torch_lookup(tmp_path, closed, method, dtype):
    """Lookups without autograd on the CPU run in numpy (SDF._query_np); they give the torch
    path's numbers: inside and outside the grid, static and movable grids, both methods."""
    obstacles = primitives(movable=True)[:3] if closed else primitives(movable=True)
    sdf = SDF.build(Scene("np", obstacles, BOUNDS, RES), cache_dir=tmp_path)
    p = torch.cat((near_points(obstacles, 50, seed=3), torch.tensor(OUTSIDE, dtype=torch.float64))).to(dtype)
    poses = {"ball": make_pose((0.1, 0.1, 0.5)).to(dtype)}
    d_np, g_np = sdf.query(p.reshape(5, -1, 3), method, obstacle_poses=poses)
    d_t, g_t = sdf.query(p.reshape(5, -1, 3).requires_grad_(True), method, obstacle_poses=poses)
    assert not d_np.requires_grad and d_t.requires_grad and d_np.dtype == dtype and g_np.shape == g_t.shape
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert torch.allclose(d_np, d_t.detach(), rtol=0, atol=tol) and torch.allclose(g_np, g_t.detach(), rtol=0, atol=tol)
    d_only, none = sdf.query(p.reshape(5, -1, 3), method, obstacle_poses=poses, gradient=False)
    assert none is None and torch.equal(d_only, d_np)          # distances only: the same numbers


@pytest.mark.parametrize("method", ["trilinear", "gradmean26"])
def test_a_large_lookup_in_slices_gives_the_numbers_of_one(tmp_path, monkeypatch, method):
    """Numpy lookups of more than ``sdf.SLICE`` points run in even slices: the same numbers, bit
    for bit, with and without gradients, static and movable grids."""
    import spidp.planner.sdf as sdf_module
    obstacles = primitives(movable=True)
    sdf = SDF.build(Scene("slices", obstacles, BOUNDS, RES), cache_dir=tmp_path)
    p = torch.cat((near_points(obstacles, 50, seed=5), torch.tensor(OUTSIDE, dtype=torch.float64))).reshape(5, -1, 3)
    poses = {"ball": make_pose((0.1, 0.1, 0.5))}
    whole = sdf.query(p, method, obstacle_poses=poses), sdf.query(p, method, obstacle_poses=poses, gradient=False)
    monkeypatch.setattr(sdf_module, "SLICE", 7)       # slices of a few points, the last one shorter
    sliced = sdf.query(p, method, obstacle_poses=poses), sdf.query(p, method, obstacle_poses=poses, gradient=False)
    assert p.shape[0] * p.shape[1] > 7
    assert torch.equal(whole[0][0], sliced[0][0]) and torch.equal(whole[0][1], sliced[0][1])
    assert torch.equal(whole[1][0], sliced[1][0]) and sliced[1][1] is None
    assert sliced[0][1].is_contiguous() and sliced[0][0].shape == p.shape[:-1]


def test_mesh_field_matches_analytic_box(tmp_path):
    mesh = trimesh.creation.box([0.3, 0.2, 0.16])
    rot = rotvec_to_matrix([0.2, -0.1, 0.5])
    pose = make_pose((0.1, 0.05, 0.3), rot)
    scene = Scene("mesh", [Obstacle("m", "mesh", pose, mesh=mesh)], BOUNDS, RES)
    sdf = SDF.build(scene, use_cache=False)
    box = Obstacle("b", "box", pose, (0.3, 0.2, 0.16))
    rng = np.random.default_rng(2)
    p = rng.uniform(BOUNDS[0], BOUNDS[1], size=(3000, 3))
    truth = obstacle_distance(box, p)
    d, _ = sdf.query(torch.from_numpy(p))
    err = np.abs(d.numpy() - truth)
    near = np.abs(truth) < 0.04
    assert err[near].max() < 0.5 * RES          # exact band + trilinear
    assert err.max() < 1.5 * RES                # distance transform far away
    assert (d.numpy() < 0).sum() == pytest.approx((truth < 0).sum(), rel=0.1)


def test_empty_scene_is_far_everywhere():
    sdf = SDF.build(Scene("empty", [], BOUNDS, RES), use_cache=False)
    d, g = sdf.query(torch.zeros(5, 3))
    assert torch.all(d == FAR) and torch.all(g == 0)


def test_cache_hit_and_invalidation(tmp_path):
    scene = Scene("c", primitives(), BOUNDS, 0.05)
    first = SDF.build(scene, cache_dir=tmp_path)
    again = SDF.build(scene, cache_dir=tmp_path)
    assert not first.from_cache and again.from_cache and again.key == first.key
    assert np.array_equal(again.static.values, first.static.values)
    # both are memory-mapped from the cache file (only touched pages become resident)
    assert isinstance(first.static.values, np.memmap) and isinstance(again.static.values, np.memmap)
    p = torch.tensor([[0.1, 0.0, 0.3]], dtype=torch.float64)
    assert torch.equal(first.query(p)[0], again.query(p)[0])
    assert content_key(scene, 0.04, scene.bounds) != first.key
    assert content_key(scene, 0.05, ((-1, -1, -1), (1, 1, 1))) != first.key
    changed = Scene("c", primitives()[:3] + [Obstacle("floor", "plane", make_pose((0, 0, -0.11)))], BOUNDS, 0.05)
    rebuilt = SDF.build(changed, cache_dir=tmp_path)
    assert not rebuilt.from_cache and rebuilt.key != first.key
    (tmp_path / f"{first.key}.sdf").write_bytes(b"corrupt")
    assert not SDF.build(scene, cache_dir=tmp_path).from_cache
    data = (tmp_path / f"{first.key}.sdf").read_bytes()
    (tmp_path / f"{first.key}.sdf").write_bytes(data[:-100])          # truncated: rebuilt
    assert not SDF.build(scene, cache_dir=tmp_path).from_cache


def test_slab_build_matches_the_exact_distances_everywhere(tmp_path, monkeypatch):
    """The slab-wise, broadcasting build equals the exact per-point distances at every grid point
    (float32 rounding), for any slab size, with rotated, movable and mesh obstacles."""
    import spidp.planner.sdf as sdf_mod

    obstacles = primitives(movable=True)
    ref = SDF.build(Scene("slabs", obstacles, BOUNDS, 0.04), use_cache=False)
    g = ref.static
    pts = np.stack(np.meshgrid(*[g.axis(k) for k in range(3)], indexing="ij"), -1)
    truth = exact([o for o in obstacles if not o.movable], pts)
    assert np.all(np.abs(g.values - truth) <= np.spacing(np.abs(truth).astype(np.float32)))
    ball, _ = ref.movable["ball"]
    local = np.stack(np.meshgrid(*[ball.axis(k) for k in range(3)], indexing="ij"), -1)
    assert np.all(np.abs(ball.values - (np.linalg.norm(local, axis=-1) - 0.1)) <= 1.2e-7)
    mesh = trimesh.creation.box([0.2, 0.1, 0.12])
    scene = Scene("slabs", obstacles + [Obstacle("m", "mesh", make_pose((0.0, 0.35, 0.1)), mesh=mesh)], BOUNDS, 0.04)
    ref = SDF.build(scene, use_cache=False)
    monkeypatch.setattr(sdf_mod, "_SLAB_POINTS", 97)                  # many ragged slabs
    again = SDF.build(scene, use_cache=False)
    assert np.array_equal(again.static.values, ref.static.values)
    assert np.array_equal(again.static.gradmean26(), ref.static.gradmean26())


def test_mesh_bytes_are_part_of_the_key(tmp_path):
    path = tmp_path / "m.stl"
    trimesh.creation.box([0.1, 0.1, 0.1]).export(path)
    mesh = trimesh.load(path, force="mesh")
    scene = Scene("m", [Obstacle("m", "mesh", make_pose(), mesh_path=path, mesh=mesh)], BOUNDS, 0.05)
    key = content_key(scene, 0.05, BOUNDS)
    trimesh.creation.box([0.1, 0.1, 0.12]).export(path)
    assert content_key(scene, 0.05, BOUNDS) != key


def test_bad_method_and_grid_are_config_errors(field):
    _, sdf = field
    with pytest.raises(ConfigError, match="unknown SDF lookup method"):
        sdf.query(torch.zeros(1, 3), method="nearest")
    with pytest.raises(ConfigError, match="bad SDF grid"):
        SDF.build(Scene("x", [], BOUNDS, RES), resolution=-1.0, use_cache=False)


def _autograd_interpolate(t: dict, p: torch.Tensor, method: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The lookup as plain autograd sees it (torch differentiating every step of the trilinear
    interpolation): the reference for ``_CellLookup``'s own backward."""
    c = torch.clamp(p, min=t["lo"], max=t["hi"])
    h = t["h"]
    f = (c - t["lo"]) / h
    i0 = torch.minimum(f.detach().floor(), t["cells"])
    w = f - i0
    base = ((i0 if t["index64"] else i0.double()) @ t["strides"]).long()
    corner = t["values"][base.unsqueeze(-1) + t["offsets"]].to(p.dtype)
    wx, wy, wz = w.unbind(-1)
    lo_z, hi_z = corner[:, 0::2], corner[:, 1::2]
    dz = hi_z - lo_z
    cz = lo_z + wz.unsqueeze(-1) * dz
    dy = cz[:, 1::2] - cz[:, 0::2]
    if method == "trilinear":
        dzy = dz[:, 0::2] + wy.unsqueeze(-1) * (dz[:, 1::2] - dz[:, 0::2])
        rows = torch.stack((cz[:, 0::2] + wy.unsqueeze(-1) * dy, dy, dzy), 1)
        dx = rows[..., 1] - rows[..., 0]
        along = rows[..., 0] + wx.unsqueeze(-1) * dx
        value, grad = along[:, 0], torch.cat((dx[:, :1], along[:, 1:]), 1) / h
    else:
        cy = cz[:, 0::2] + wy.unsqueeze(-1) * dy
        value = cy[:, 0] + wx * (cy[:, 1] - cy[:, 0])
        nearest = torch.minimum(torch.round(f.detach()), t["top"])
        grad = t["grad26"][((nearest if t["index64"] else nearest.double()) @ t["strides"]).long()].to(p.dtype)
        value = value.detach() + ((c - c.detach()) * grad).sum(-1)
    out = p - c
    out2 = (out * out) @ out.new_ones(3)
    grad = grad * (out == 0)
    if not t["closed"]:
        return value, grad
    beyond = (out2 > 0) & (value >= 0)
    far = torch.sqrt((out2 + value * value).clamp_min(torch.finfo(p.dtype).tiny))
    far_grad = (out + value.unsqueeze(-1) * grad) / far.unsqueeze(-1)
    return torch.where(beyond, far, value), torch.where(beyond.unsqueeze(-1), far_grad, grad)


@pytest.mark.parametrize("closed", [True, False])
@pytest.mark.parametrize("method", ["trilinear", "gradmean26"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("where", ["inside", "outside"])
def test_lookup_backward_that_saves_little_equals_autograd(tmp_path, monkeypatch, closed, method, dtype, where):
    """The torch lookup under autograd (``_CellLookup``: it saves the gradient, the Hessian's mixed
    entries and the clamp's mask) gives plain autograd's distances and gradients bit for bit and
    its derivatives of both (in the points and a movable obstacle's pose) to rounding: inside the
    grid, on its faces and outside it, both methods and dtypes."""
    import spidp.planner.sdf as sdf_module
    obstacles = primitives(movable=True)[:3] if closed else primitives(movable=True)
    sdf = SDF.build(Scene("bw", obstacles, BOUNDS, RES), cache_dir=tmp_path)
    p = near_points(obstacles, 120, seed=4)
    if where == "outside":
        p = torch.cat((p, torch.tensor(OUTSIDE, dtype=torch.float64), torch.tensor(BOUNDS, dtype=torch.float64)))
    p = p.to(dtype)
    gen = torch.Generator().manual_seed(2)
    w_d = torch.randn(p.shape[:-1], generator=gen, dtype=torch.float64).to(dtype)
    w_g = torch.randn(p.shape, generator=gen, dtype=torch.float64).to(dtype)

    def run():
        pts = p.clone().requires_grad_(True)
        pose = make_pose((0.1, 0.1, 0.45), rotvec_to_matrix([0.3, -0.2, 0.1])).to(dtype).requires_grad_(True)
        d, g = sdf.query(pts, method, obstacle_poses={"ball": pose})
        return d, g, torch.autograd.grad((d * w_d).sum() + (g * w_g).sum(), (pts, pose))

    d, g, grads = run()
    monkeypatch.setattr(sdf_module, "_interpolate", _autograd_interpolate)
    d_ref, g_ref, grads_ref = run()
    assert torch.equal(d, d_ref) and torch.equal(g, g_ref)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for mine, ref in zip(grads, grads_ref):
        assert (mine - ref).abs().max() <= tol * ref.abs().max()
