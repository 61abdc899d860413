"""so3_exp/so3_log round trips, edge angles (0 and pi) and gradients."""
import math

import torch

from spidp.planner.lie import hat, pose_to_vec, rotation_error, so3_exp, so3_log, vec_to_pose, vee


def _random_rotvecs(n: int, gen: torch.Generator, max_angle: float = math.pi) -> torch.Tensor:
    axis = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=gen, dtype=torch.float64) * max_angle
    return axis * angle


def test_hat_vee_cross():
    gen = torch.Generator().manual_seed(0)
    w, v = torch.randn(2, 10, 3, generator=gen, dtype=torch.float64)
    assert torch.allclose(hat(w) @ v[..., None], torch.linalg.cross(w, v)[..., None])
    assert torch.allclose(vee(hat(w)), w)


def test_exp_is_rotation_and_log_inverts_it():
    gen = torch.Generator().manual_seed(1)
    w = _random_rotvecs(500, gen, max_angle=math.pi - 1e-9)
    r = so3_exp(w)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(r @ r.transpose(-1, -2), eye.expand_as(r), atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(500, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(so3_log(r), w, atol=1e-9)


def test_log_at_identity_small_and_near_pi():
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.equal(so3_log(eye), torch.zeros(3, dtype=torch.float64))
    for angle in (1e-12, 1e-7, 1e-3, math.pi / 2, math.pi - 1e-3, math.pi - 1e-7, math.pi):
        axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
        w = axis / axis.norm() * angle
        back = so3_log(so3_exp(w))
        assert torch.isfinite(back).all()
        if angle < math.pi:
            assert torch.allclose(back, w, atol=1e-9, rtol=1e-7), (angle, back, w)
        else:  # at exactly pi both signs are the same rotation
            assert torch.allclose(so3_exp(back), so3_exp(w), atol=1e-12)
            assert abs(back.norm().item() - math.pi) < 1e-12


def test_half_turns_about_coordinate_axes():
    for i in range(3):
        w = torch.zeros(3, dtype=torch.float64)
        w[i] = math.pi
        back = so3_log(so3_exp(w))
        assert torch.allclose(back.abs(), w, atol=1e-12)


def test_gradients_finite_and_match_finite_differences():
    for angle in (0.0, 1e-9, 0.5, 2.0, math.pi - 1e-4):
        axis = torch.tensor([0.6, 0.0, -0.8], dtype=torch.float64)
        w = (axis * angle).requires_grad_(True)
        assert torch.autograd.gradcheck(lambda x: so3_log(so3_exp(x)), (w,), eps=1e-7, atol=1e-5)
        g, = torch.autograd.grad(so3_exp(w).sum(), w)
        assert torch.isfinite(g).all()
    r = torch.eye(3, dtype=torch.float64, requires_grad=True)
    g, = torch.autograd.grad(so3_log(r).sum(), r)
    assert torch.isfinite(g).all()


def test_rotation_error_and_pose_vec_round_trip():
    gen = torch.Generator().manual_seed(2)
    p = torch.cat((torch.randn(50, 3, generator=gen, dtype=torch.float64), _random_rotvecs(50, gen, 3.0)), -1)
    t = vec_to_pose(p)
    assert t.shape == (50, 4, 4)
    assert torch.allclose(t[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(50, 4))
    assert torch.allclose(pose_to_vec(t), p, atol=1e-10)
    ra, rb = t[:25, :3, :3], t[25:, :3, :3]
    e = rotation_error(ra, rb)
    assert torch.allclose(so3_exp(e) @ ra, rb, atol=1e-10)


def test_float32_and_batch_shape_kept():
    w = torch.zeros(2, 4, 3, dtype=torch.float32)
    w[..., 2] = 1.0
    r = so3_exp(w)
    assert r.dtype == torch.float32 and r.shape == (2, 4, 3, 3)
    assert so3_log(r).dtype == torch.float32
    assert torch.allclose(so3_log(r), w, atol=1e-6)
