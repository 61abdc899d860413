"""UR5 model: FK vs the DH formula and pytorch-kinematics, Jacobians, spheres, IK, URDF loading
(every shipped UR arm: tests/test_ur_models.py)."""
import math

import numpy as np
import pytest
import torch
import trimesh

from spidp.lang.diagnostics import ConfigError
from spidp.planner.attachments import Attachment
from spidp.planner.robot import UR_DH, IKRetry, Robot, _FusedChain, place, placement, ur_urdf_path
from spidp.planner.spheres import fit_spheres

D = torch.float64
DH_D = [0.089159, 0, 0, 0.10915, 0.09465, 0.0823]
DH_A = [0, -0.425, -0.39225, 0, 0, 0]
DH_ALPHA = [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]


def dh_fk(q: torch.Tensor) -> torch.Tensor:
    """Standard DH: T_i = Rz(q) Tz(d) Tx(a) Rx(alpha), written out independently of the model."""
    t = torch.eye(4, dtype=D).expand(*q.shape[:-1], 4, 4)
    for i in range(6):
        ct, st = torch.cos(q[..., i]), torch.sin(q[..., i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        z, o = torch.zeros_like(ct), torch.ones_like(ct)
        m = torch.stack([
            torch.stack([ct, -st * ca, st * sa, DH_A[i] * ct], -1),
            torch.stack([st, ct * ca, -ct * sa, DH_A[i] * st], -1),
            torch.stack([z, z + sa, z + ca, z + DH_D[i]], -1),
            torch.stack([z, z, z, o], -1)], -2)
        t = t @ m
    return t


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.ur5()


def rand_q(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 6, generator=g, dtype=D) * 2 - 1) * math.pi * 2


def test_model_facts(robot):
    assert robot.dof == 6 and len(robot.joint_names) == 6
    assert torch.allclose(robot.upper, torch.full((6,), 2 * math.pi, dtype=D))
    assert torch.allclose(robot.max_velocity, torch.full((6,), math.pi, dtype=D))
    assert 40 <= robot.n_spheres <= 60 and len(robot.sphere_link_names) == robot.n_spheres
    elbow = Robot.ur5(elbow_limit=math.pi)
    assert elbow.upper[2].item() == pytest.approx(math.pi) and elbow.upper[1].item() == pytest.approx(2 * math.pi)


def test_fk_matches_dh_formula(robot):
    q = rand_q(100)
    assert (robot.tcp_pose(q) - dh_fk(q)).abs().max().item() < 1e-9
    home = robot.tcp_pose(torch.zeros(6, dtype=D))  # arm stretched along -x of the controller base
    assert home[:3, 3].tolist() == pytest.approx([-0.81725, -0.19145, -0.005491], abs=1e-6)


def test_fast_fk_matches_pytorch_kinematics(robot):
    q = rand_q(100, seed=1)
    ref = robot.chain.forward_kinematics(q, end_only=False)  # its URDF numbers are float32-rounded
    frames = robot.fk(q)
    for j, link in enumerate(["shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
                              "wrist_2_link", "wrist_3_link"]):
        assert (frames[:, j] - ref[link].get_matrix()).abs().max().item() < 1e-7
    assert (frames[:, -1] - ref["tool0"].get_matrix()).abs().max().item() < 1e-7


def test_tcp_jacobian_matches_autograd_and_finite_differences(robot):
    q = rand_q(5, seed=2)
    pose, jac = robot.tcp_jacobian(q)
    for b in range(5):
        jpos = torch.autograd.functional.jacobian(lambda x: robot.tcp_pose(x)[:3, 3], q[b])
        assert torch.allclose(jac[b, :3], jpos, atol=1e-12)
        # angular part: d R / dq_j = [w_j]x R
        jrot = torch.autograd.functional.jacobian(lambda x: robot.tcp_pose(x)[:3, :3], q[b])
        r = pose[b, :3, :3]
        for j in range(6):
            w = jac[b, 3:, j]
            expected = torch.linalg.cross(w.expand(3, 3), r.T).T
            assert torch.allclose(jrot[..., j], expected, atol=1e-12)
        h = 1e-6
        for j in range(6):
            dq = torch.zeros(6, dtype=D)
            dq[j] = h
            fd = (robot.tcp_pose(q[b] + dq)[:3, 3] - robot.tcp_pose(q[b] - dq)[:3, 3]) / (2 * h)
            assert torch.allclose(fd, jac[b, :3, j], atol=1e-8)


def test_sphere_jacobian_matches_autograd(robot):
    q = rand_q(3, seed=3)
    cup = Attachment.cup()
    centers, radii, jac = robot.sphere_jacobian(q, cup)
    s = robot.n_spheres + cup.centers.shape[0]
    assert centers.shape == (3, s, 3) and radii.shape == (s,) and jac.shape == (3, s, 3, 6)
    c2, _ = robot.spheres(q, cup)
    assert torch.allclose(centers, c2)
    for b in range(3):
        auto = torch.autograd.functional.jacobian(lambda x: robot.spheres(x, cup)[0], q[b])  # (S, 3, 6)
        assert torch.allclose(jac[b], auto, atol=1e-12)
    # attachment spheres ride on the TCP frame
    tcp = robot.tcp_pose(q)
    placed = (tcp[:, None, :3, :3] @ cup.centers[None, :, :, None]).squeeze(-1) + tcp[:, None, :3, 3]
    assert torch.allclose(centers[:, robot.n_spheres:], placed)


def test_batch_dims_dtype_and_tcp_offset(robot):
    q = rand_q(6).reshape(2, 3, 6).float()
    r32 = robot.to(dtype=torch.float32)
    assert r32.fk(q).shape == (2, 3, 7, 4, 4) and r32.fk(q).dtype == torch.float32
    offset = torch.eye(4, dtype=D)
    offset[2, 3] = 0.15
    tool = robot.with_tcp(offset)
    qd = rand_q(4)
    assert torch.allclose(tool.tcp_pose(qd), robot.tcp_pose(qd) @ offset)
    q_req = qd.clone().requires_grad_(True)
    c, _ = robot.spheres(q_req)
    c.sum().backward()
    assert torch.isfinite(q_req.grad).all()


@pytest.mark.parametrize("shape", ["box", "cylinder", "mesh"])
def test_fit_spheres_encloses(shape):
    if shape == "box":
        mesh = trimesh.creation.box(extents=[0.3, 0.1, 0.05])
    elif shape == "cylinder":
        mesh = trimesh.creation.cylinder(radius=0.04, height=0.25, sections=48)
    else:
        mesh = trimesh.creation.annulus(r_min=0.03, r_max=0.06, height=0.04)
    centers, radii = fit_spheres(mesh, max_spheres=8)
    assert centers.shape[0] <= 8
    pts, _ = trimesh.sample.sample_surface(mesh, 5000, seed=7)
    d = (np.linalg.norm(pts[:, None] - centers.numpy()[None], axis=-1) - radii.numpy()).min(1)
    assert d.max() <= 0.0
    assert radii.max().item() < 0.6 * float(np.linalg.norm(mesh.extents))  # not one huge ball


def test_ik_converges_and_is_accurate(robot):
    g = torch.Generator().manual_seed(5)
    q_true = (torch.rand(40, 6, generator=g, dtype=D) * 2 - 1) * math.pi
    target = robot.tcp_pose(q_true)
    seeds = q_true + (torch.rand(40, 6, generator=g, dtype=D) * 2 - 1) * 1.0   # poor seeds, ~1 rad off
    q, ok = robot.inverse_kinematics(target, seeds)
    bad = (~ok).nonzero().flatten()
    if len(bad):                       # the failures retried from 4 random seeds (spidp's one retry policy)
        q2, ok2 = robot.retry_ik(target[bad], seeds[bad], IKRetry(turns=0, random_seeds=4))
        q, ok = q.index_copy(0, bad, q2), ok.index_copy(0, bad, ok2)
    rate = ok.double().mean().item()
    print(f"IK convergence from poor seeds (+-1 rad, 4 extra random seeds): {100 * rate:.0f} %")
    assert rate >= 0.9
    reached = robot.tcp_pose(q[ok])
    assert (reached[:, :3, 3] - target[ok][:, :3, 3]).norm(dim=-1).max().item() < 1e-6
    from spidp.planner.lie import rotation_error
    assert rotation_error(reached[:, :3, :3], target[ok][:, :3, :3]).norm(dim=-1).max().item() < 1e-6
    assert ((q >= robot.lower) & (q <= robot.upper)).all()


def test_analytic_ur5_ik_gives_the_eight_exact_solutions(robot):
    from spidp.planner.robot import ur_analytic_ik
    q_true = rand_q(100, seed=8) / 2                         # within +-pi
    target = robot.tcp_pose(q_true)
    sols = ur_analytic_ik(target, UR_DH["ur5"])                   # (8, 100, 6)
    valid = ~torch.isnan(sols).any(-1)
    assert valid.double().mean().item() > 0.8
    reached = robot.tcp_pose(torch.where(valid[..., None], sols, 0.0))
    assert (reached - target).abs().amax((-1, -2))[valid].max().item() < 1e-9
    wrapped = torch.remainder(sols - q_true + math.pi, 2 * math.pi) - math.pi
    assert bool((wrapped.abs().amax(-1) < 1e-7).any(0).all())   # the true configuration is one of them


def test_ik_returns_the_solution_nearest_the_seed(robot):
    from spidp.planner.robot import ur_analytic_ik
    g = torch.Generator().manual_seed(9)
    q_true = (torch.rand(30, 6, generator=g, dtype=D) * 2 - 1) * math.pi
    target = robot.tcp_pose(q_true)
    near = q_true + 0.05 * torch.randn(30, 6, generator=g, dtype=D)
    q, ok = robot.inverse_kinematics(target, near)
    assert bool(ok.all()) and (q - q_true).abs().max().item() < 1e-7
    # from far seeds: every converged result is the analytic solution (moved by 2 pi k per joint
    # within the limits) nearest the seed
    far = (torch.rand(30, 6, generator=g, dtype=D) * 2 - 1) * 2 * math.pi
    q, ok = robot.inverse_kinematics(target, far)
    assert bool(ok.all())
    reached = robot.tcp_pose(q)
    assert (reached[:, :3, 3] - target[:, :3, 3]).norm(dim=-1).max().item() < 1e-9
    sols = ur_analytic_ik(target, UR_DH["ur5"])
    k = torch.round((far - sols) / (2 * math.pi))
    cand = sols + 2 * math.pi * k
    cand = torch.where(cand > robot.upper, cand - 2 * math.pi, cand)
    cand = torch.where(cand < robot.lower, cand + 2 * math.pi, cand)
    best = torch.nan_to_num((cand - far).abs().sum(-1), nan=math.inf).min(0).values
    assert torch.allclose((q - far).abs().sum(-1), best, atol=1e-6)
    # and with a TCP offset, through the same closed form
    tool = torch.eye(4, dtype=D)
    tool[:3, 3] = torch.tensor([0.0, 0.02, 0.15], dtype=D)
    tcp = robot.with_tcp(tool)
    q, ok = tcp.inverse_kinematics(tcp.tcp_pose(q_true), near)
    assert bool(ok.all()) and (q - q_true).abs().max().item() < 1e-7


def test_generic_lm_ik_without_the_closed_form():
    generic = Robot.from_urdf(ur_urdf_path("ur5"), "tool0")          # same arm, no analytic_dh
    assert generic.analytic_dh is None
    g = torch.Generator().manual_seed(11)
    q_true = (torch.rand(20, 6, generator=g, dtype=D) * 2 - 1) * math.pi
    q, ok = generic.inverse_kinematics(generic.tcp_pose(q_true), q_true + 0.2 * torch.randn(20, 6, generator=g, dtype=D))
    assert ok.double().mean().item() >= 0.9
    assert (generic.tcp_pose(q[ok])[:, :3, 3] - generic.tcp_pose(q_true[ok])[:, :3, 3]).norm(dim=-1).max() < 1e-6


def test_ik_reports_unreachable(robot):
    far = torch.eye(4, dtype=D)
    far[0, 3] = 2.0
    _, ok = robot.inverse_kinematics(far, torch.zeros(6, dtype=D))
    assert not bool(ok)


URDF_TWO_LINK = """<?xml version="1.0"?>
<robot name="two">
  <link name="base"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" velocity="2" effort="1"/></joint>
  <link name="l1"><collision><origin xyz="0.15 0 0" rpy="0 1.5707963 0"/>
    <geometry><cylinder radius="0.03" length="0.3"/></geometry></collision></link>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" velocity="2" effort="1"/></joint>
  <link name="l2"><collision><geometry><sphere radius="0.05"/></geometry></collision></link>
</robot>
"""


@pytest.mark.slow
def test_from_urdf_fits_spheres_and_reports_errors(tmp_path):
    path = tmp_path / "two.urdf"
    path.write_text(URDF_TWO_LINK)
    robot = Robot.from_urdf(path, "l2")
    assert robot.dof == 2 and robot.n_spheres > 0
    assert set(robot.sphere_link_names) == {"l1", "l2"}  # base spheres never move: not in the model
    _, _, jac = robot.sphere_jacobian(torch.zeros(2, dtype=D))
    auto = torch.autograd.functional.jacobian(lambda x: robot.spheres(x)[0], torch.zeros(2, dtype=D))
    assert torch.allclose(jac, auto, atol=1e-12)

    with pytest.raises(ConfigError, match="not found"):
        Robot.from_urdf(tmp_path / "missing.urdf", "l2")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link")
    with pytest.raises(ConfigError, match="not valid XML"):
        Robot.from_urdf(bad, "l2")
    with pytest.raises(ConfigError, match="'hand' is not in the URDF") as err:
        Robot.from_urdf(path, "hand")
    assert "base, l1, l2" in str(err.value)
    side = tmp_path / "two_spheres.toml"
    side.write_text("[[elbow]]\ncenter = [0, 0, 0]\nradius = 0.1\n")
    with pytest.raises(ConfigError, match="'elbow', which is not on the chain"):
        Robot.from_urdf(path, "l2", spheres=side)
    mesh_urdf = tmp_path / "mesh.urdf"
    mesh_urdf.write_text(URDF_TWO_LINK.replace('<sphere radius="0.05"/>', '<mesh filename="package://x/nope.stl"/>'))
    with pytest.raises(ConfigError, match="collision mesh not found"):
        Robot.from_urdf(mesh_urdf, "l2")


@pytest.mark.parametrize("which", ["ur5", "two"])
def test_plain_chains_are_read_without_pytorch_kinematics(tmp_path, which):
    """A plain revolute/fixed URDF chain is fused from the XML directly (pytorch-kinematics, which
    imports matplotlib, is loaded only for ``robot.chain``); it equals the pytorch-kinematics path."""
    from spidp.planner.robot import _FusedChain, _load_chain, _xml_joints
    if which == "ur5":
        path, end = ur_urdf_path("ur5"), "tool0"
    else:
        path, end = tmp_path / "two.urdf", "l2"
        path.write_text(URDF_TWO_LINK)
    robot = Robot.from_urdf(path, end, fit_spheres=False)
    assert robot._chain is None                                   # not built yet
    chain, root = _load_chain(path, end, None)
    chain = chain.to(dtype=D)
    ref = _FusedChain.from_chain(chain, _xml_joints(root), D)
    f = robot._fused
    assert torch.equal(f.pre, ref.pre) and torch.equal(f.axes, ref.axes) and torch.equal(f.post, ref.post)
    assert f.link_parent == ref.link_parent and f.link_offset.keys() == ref.link_offset.keys()
    assert all(torch.equal(f.link_offset[k], ref.link_offset[k]) for k in f.link_offset)
    assert robot.joint_names == chain.get_joint_parameter_names()
    lo, hi = (torch.as_tensor(x, dtype=D) for x in chain.get_joint_limits())
    assert torch.allclose(robot.lower, lo) and torch.allclose(robot.upper, hi)
    assert torch.allclose(robot.max_velocity, torch.as_tensor(chain.get_joint_velocity_limits()[1], dtype=D).abs())
    assert robot.chain is not None and robot.chain.get_joint_parameter_names() == robot.joint_names


def test_standard_attachments():
    for att in (Attachment.cup(), Attachment.wine_glass(), Attachment.parallel_gripper()):
        assert att.centers.shape[0] == att.radii.shape[0] > 0 and bool((att.radii > 0).all())
    cup = Attachment.cup()
    pts, _ = trimesh.sample.sample_surface(trimesh.creation.cylinder(radius=0.04, height=0.1), 2000, seed=0)
    pts = pts + np.array([0, 0, 0.05])
    d = (np.linalg.norm(pts[:, None] - cup.centers.numpy()[None], axis=-1) - cup.radii.numpy()).min(1)
    assert d.max() <= 0.0
    with pytest.raises(ConfigError):
        Attachment.from_spheres("bad", [[0, 0, 0]], [-1.0])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fk_without_autograd_equals_fk_with_it(dtype):
    """Configurations that need no gradient take Robot._fk_numpy (the same products in numpy);
    it gives the torch path's frames, for any leading shape, and a TCP offset."""
    robot = Robot.ur5(tcp_offset=torch.tensor([[1.0, 0, 0, 0.01], [0, 1, 0, 0], [0, 0, 1, 0.15], [0, 0, 0, 1]],
                                              dtype=torch.float64)).to(dtype=dtype)
    q = torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(5), dtype=torch.float64).to(dtype)
    with torch.no_grad():
        plain = robot.fk(q)
    traced = robot.fk(q.clone().requires_grad_(True))
    assert traced.requires_grad and not plain.requires_grad and plain.dtype == dtype and plain.shape == (3, 4, 7, 4, 4)
    tol = 1e-14 if dtype == torch.float64 else 1e-5
    assert torch.allclose(plain, traced.detach(), rtol=0, atol=tol)
    assert torch.allclose(robot.fk(q[0, 0]), plain[0, 0], rtol=0, atol=tol)


@pytest.mark.parametrize("n", [1, 7, 64, 65, 1024])
def test_fk_without_autograd_any_batch_size(n):
    """Robot._fk_numpy's transposed layout (rows padded to an odd number of cache lines) gives
    the torch path's frames, contiguous, for batches on either side of the padding's steps."""
    robot = Robot.ur5()
    q = 3.0 * torch.randn(n, 6, generator=torch.Generator().manual_seed(n), dtype=torch.float64)
    with torch.no_grad():
        plain = robot.fk(q)
    traced = robot.fk(q.clone().requires_grad_(True)).detach()
    assert plain.is_contiguous() and plain.shape == (n, 7, 4, 4)
    assert torch.allclose(plain, traced, rtol=0, atol=1e-14)
    assert torch.equal(plain[:, :, 3], traced[:, :, 3])        # the exact last rows [0, 0, 0, 1]


def test_axes_without_autograd_are_the_traced_numbers():
    """Without autograd the joint axes are a column of each frame (every UR joint turns about its
    own z): the traced path's numbers to the last bit, for any leading batch dims; axes, origins
    and sphere centres are contiguous either way (strided operands slow the products with them)."""
    robot = Robot.ur5()
    q = 3.0 * torch.randn(3, 5, 6, generator=torch.Generator().manual_seed(7), dtype=D)
    with torch.no_grad():
        frames = robot.fk(q)
        z, o = robot._axes_origins(frames)
        idx, local, _ = robot._all_spheres(None, q)
        centres = robot._place(frames, idx, local)
    traced = frames.clone().requires_grad_(True)
    z_t, o_t = robot._axes_origins(traced)
    axes = robot._kinematics(q)[2]
    assert torch.equal(z, (frames[..., :-1, :3, :3] @ axes[..., None]).squeeze(-1)) and torch.equal(o, o_t)
    assert torch.equal(z, z_t.detach())
    centres_t = robot._place(traced, idx, local)
    assert centres_t.requires_grad and centres.shape == (3, 5, robot.n_spheres, 3)
    assert torch.equal(centres, centres_t.detach())
    assert all(x.is_contiguous() for x in (z, o, z_t, o_t, centres))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_place_with_a_placement_matrix_is_robot_place(dtype):
    """``place`` (the planner's: one product with the sphere model's ``placement`` matrix) gives
    ``Robot._place``'s centres up to rounding, an attachment's spheres on the TCP frame included,
    contiguous, any leading shape, and autograd's gradient in the frames."""
    robot = Robot.ur5().to(dtype=dtype)
    q = (3.0 * torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(9), dtype=D)).to(dtype)
    held = Attachment.from_spheres("box", [[0.0, 0.0, 0.05], [0.02, 0.0, 0.1]], [0.03, 0.02])
    idx, local, _ = robot._all_spheres(held, q)
    frames = robot.fk(q).requires_grad_(True)
    mine, ref = place(frames, placement(idx, local, robot.dof + 1)), robot._place(frames, idx, local)
    assert mine.shape == (3, 4, robot.n_spheres + 2, 3) and mine.is_contiguous()
    tol = 4 * torch.finfo(dtype).eps
    assert torch.allclose(mine, ref, rtol=0, atol=tol) and not torch.equal(mine, torch.zeros_like(mine))
    w = torch.randn(mine.shape, generator=torch.Generator().manual_seed(1), dtype=D).to(dtype)
    (g,), (g_ref,) = torch.autograd.grad((mine * w).sum(), frames), torch.autograd.grad((ref * w).sum(), frames)
    assert torch.allclose(g, g_ref, rtol=0, atol=tol * 100)


@pytest.mark.parametrize("grad", [False, True])
def test_fk_axes_are_fk_and_its_axes(grad):
    """``Robot.fk_axes`` (the numpy path copies the axes and origins out of its own rows) gives
    ``fk`` and ``_axes_origins`` of its frames to the last bit, contiguous, any leading shape,
    with autograd too."""
    robot = Robot.ur5()
    q = 3.0 * torch.randn(2, 5, 6, generator=torch.Generator().manual_seed(3), dtype=D).requires_grad_(grad)
    frames, z, o = robot.fk_axes(q)
    ref = robot.fk(q)
    z_ref, o_ref = robot._axes_origins(ref)
    assert frames.requires_grad == grad and z.requires_grad == grad
    assert torch.equal(frames, ref) and torch.equal(z, z_ref) and torch.equal(o, o_ref)
    assert z.shape == o.shape == (2, 5, 6, 3) and z.is_contiguous() and o.is_contiguous()


def test_axis_column_only_where_every_joint_turns_about_one_unit_vector():
    eye = torch.eye(4, dtype=D).expand(2, 4, 4)
    chain = lambda *axes: _FusedChain(eye, torch.tensor(axes, dtype=D), torch.eye(4, dtype=D), {}, {})  # noqa: E731
    assert chain((0, 0, 1), (0, 0, 1)).axis_column == 2
    assert chain((0, 1, 0), (0, 1, 0)).axis_column == 1
    assert chain((0, 0, 1), (0, 1, 0)).axis_column is None     # URDF_TWO_LINK's joints: the product
    assert chain((0, 0, -1), (0, 0, -1)).axis_column is None


def _autograd_frames(robot: Robot, q: torch.Tensor) -> torch.Tensor:
    """FK as plain autograd sees it (the chain's products, torch differentiating each): the
    reference for ``_ChainFrames``'s own backward."""
    basis, end, _ = robot._kinematics(q)
    flat = q.reshape(-1, robot.dof)
    coef = torch.stack((torch.ones_like(flat), torch.sin(flat), 1.0 - torch.cos(flat)), -1).transpose(0, 1)
    joints = (coef @ basis).unbind(0)
    frames = [joints[0].view(-1, 4, 4)]
    for m in joints[1:]:
        frames.append(frames[-1] @ m.view(-1, 4, 4))
    frames.append(frames[-1] @ end)
    return torch.stack(frames, -3).reshape(*q.shape[:-1], robot.dof + 1, 4, 4)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fk_backward_that_saves_only_q_equals_autograd(dtype):
    """Under autograd, FK, sphere centres and joint axes save little for the backward
    (``_ChainFrames``: q only; ``_ConstMatmul``: the constant factor); their numbers are the plain
    products' bit for bit and their gradients autograd's, with a TCP offset, any leading shape."""
    robot = Robot.ur5(tcp_offset=torch.tensor([[0.0, -1, 0, 0.02], [1, 0, 0, 0], [0, 0, 1, 0.15], [0, 0, 0, 1]],
                                              dtype=torch.float64)).to(dtype=dtype)
    gen = torch.Generator().manual_seed(7)
    q = (6 * torch.rand(3, 5, 6, generator=gen, dtype=torch.float64) - 3).to(dtype)
    mine, ref = q.clone().requires_grad_(True), q.clone().requires_grad_(True)
    frames, plain = robot.fk(mine), _autograd_frames(robot, ref)
    assert torch.equal(frames, plain) and frames.grad_fn is not None
    idx, local, _ = robot._all_spheres(None, q)
    hom = torch.cat((local, local.new_ones(local.shape[0], 1)), 1)[:, :, None]
    centers, plain_c = robot._place(frames, idx, local), (plain.index_select(-3, idx)[..., :3, :] @ hom).squeeze(-1)
    axes = robot._kinematics(q)[2]
    z, plain_z = robot._axes_origins(frames)[0], (plain[..., :-1, :3, :3] @ axes[..., None]).squeeze(-1)
    assert torch.equal(centers, plain_c) and torch.equal(z, plain_z)
    w = [torch.randn(x.shape, generator=gen, dtype=torch.float64).to(dtype) for x in (frames, centers, z)]
    (g,) = torch.autograd.grad((frames * w[0]).sum() + (centers * w[1]).sum() + (z * w[2]).sum(), mine)
    (g_ref,) = torch.autograd.grad((plain * w[0]).sum() + (plain_c * w[1]).sum() + (plain_z * w[2]).sum(), ref)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert (g - g_ref).abs().max() <= tol * g_ref.abs().max()
    if dtype == torch.float64:
        small = q[0, :2].clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda x: robot._place(robot.fk(x), idx, local), (small,))
