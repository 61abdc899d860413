"""The nine shipped UR arms: FK equals UR's DH product, closed-form IK round trips, published
limits, collision spheres covering UR's meshes (when the development data is present), model
selection by name, and joint speed limits in the shadow motion skills."""
from __future__ import annotations

import importlib.util
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from spidp.lang.diagnostics import ConfigError
from spidp.planner.robot import UR_DH, UR_MODELS, Robot, ur_analytic_ik
from spidp.shadow.blends import DT

D = torch.float64
ROOT = Path(__file__).parents[1]

# Maximum joint speeds (deg/s, base to wrist 3) from the user manuals (UR's joint_limits.yaml).
PUBLISHED_SPEED = {
    "ur3": (180, 180, 180, 360, 360, 360), "ur5": (180,) * 6, "ur10": (120, 120, 180, 180, 180, 180),
    "ur3e": (180, 180, 180, 360, 360, 360), "ur5e": (180,) * 6, "ur10e": (120, 120, 180, 180, 180, 180),
    "ur16e": (120, 120, 180, 180, 180, 180), "ur20": (120, 120, 150, 210, 210, 210),
    "ur30": (120, 120, 150, 210, 210, 210),
}
CONTINUOUS_WRIST_3 = {"ur3", "ur3e"}   # infinite wrist 3: no position limit published


def dh_product(dh: tuple[float, ...], q: torch.Tensor) -> torch.Tensor:
    """Standard DH: T_i = Rz(q) Tz(d) Tx(a) Rx(alpha), written out independently of the model."""
    d1, a2, a3, d4, d5, d6 = dh
    d, a = (d1, 0, 0, d4, d5, d6), (0, a2, a3, 0, 0, 0)
    alpha = (math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0)
    t = torch.eye(4, dtype=D).expand(*q.shape[:-1], 4, 4)
    for i in range(6):
        ct, st = torch.cos(q[..., i]), torch.sin(q[..., i])
        ca, sa = math.cos(alpha[i]), math.sin(alpha[i])
        z, o = torch.zeros_like(ct), torch.ones_like(ct)
        t = t @ torch.stack([torch.stack([ct, -st * ca, st * sa, a[i] * ct], -1),
                             torch.stack([st, ct * ca, -ct * sa, a[i] * st], -1),
                             torch.stack([z, z + sa, z + ca, z + d[i]], -1),
                             torch.stack([z, z, z, o], -1)], -2)
    return t


@pytest.fixture(scope="module", params=UR_MODELS)
def model(request) -> tuple[str, Robot]:
    return request.param, Robot.ur(request.param)


def rand_q(n: int, seed: int, scale: float = 2 * math.pi) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 6, generator=g, dtype=D) * 2 - 1) * scale


def test_models_cover_cb3_and_eseries():
    assert UR_MODELS == tuple(PUBLISHED_SPEED) and set(UR_DH) == set(UR_MODELS)


def test_fk_equals_the_dh_product(model):
    name, robot = model
    assert robot.name == name and robot.analytic_dh == UR_DH[name]
    q = rand_q(200, seed=1)   # the URDF's chain against the DH table (the table against UR's data: below)
    assert (robot.tcp_pose(q) - dh_product(UR_DH[name], q)).abs().max().item() < 1e-9
    d1, a2, a3, d4, d5, d6 = UR_DH[name]      # at q = 0 the arm is stretched along -x
    home = robot.tcp_pose(torch.zeros(6, dtype=D))[:3, 3].tolist()
    assert home == pytest.approx([a2 + a3, -(d4 + d6), d1 - d5], abs=1e-12)


def test_ik_round_trips_on_reachable_poses(model):
    name, robot = model
    g = torch.Generator().manual_seed(2)
    q_true = rand_q(40, seed=3, scale=math.pi)
    target = robot.tcp_pose(q_true)
    sols = ur_analytic_ik(target, UR_DH[name])                          # (8, 40, 6)
    valid = ~torch.isnan(sols).any(-1)
    reached = robot.tcp_pose(torch.where(valid[..., None], sols, 0.0))
    assert (reached - target).abs().amax((-1, -2))[valid].max().item() < 1e-9
    wrapped = torch.remainder(sols - q_true + math.pi, 2 * math.pi) - math.pi
    assert bool((wrapped.abs().amax(-1) < 1e-7).any(0).all())            # the true one is among them
    near = q_true + 0.05 * torch.randn(40, 6, generator=g, dtype=D)
    q, ok = robot.inverse_kinematics(target, near)
    assert bool(ok.all())
    l1 = lambda x: (x - near).abs().sum(-1)  # noqa: E731  (IK returns the solution nearest the seed)
    assert bool((l1(q) <= l1(q_true) + 1e-9).all())
    # near a singularity another solution lies close to the true one and may be nearer the seed:
    # expect the true one where every other closed-form solution is more than 0.1 rad away
    other = wrapped.abs().amax(-1).nan_to_num(math.inf)                  # (8, 40) rad to q_true
    clear = torch.where(other < 1e-7, math.inf, other).amin(0) > 0.1
    assert (q - q_true)[clear].abs().max().item() < 1e-7 and int(clear.sum()) >= 30
    q, ok = robot.inverse_kinematics(target, rand_q(40, seed=4))          # far seeds
    assert bool(ok.all())
    assert (robot.tcp_pose(q)[:, :3, 3] - target[:, :3, 3]).norm(dim=-1).max().item() < 1e-9
    assert bool(((q >= robot.lower) & (q <= robot.upper)).all())
    tool = torch.eye(4, dtype=D)
    tool[:3, 3] = torch.tensor([0.0, 0.03, 0.2], dtype=D)
    tcp = robot.with_tcp(tool)
    q, ok = tcp.inverse_kinematics(tcp.tcp_pose(q_true), near)
    assert bool(ok.all()) and (q - q_true)[clear].abs().max().item() < 1e-7


def test_limits_as_published(model):
    name, robot = model
    assert robot.max_velocity.tolist() == pytest.approx([math.radians(v) for v in PUBLISHED_SPEED[name]], abs=1e-12)
    limit = torch.full((6,), 2 * math.pi, dtype=D)   # +-360 deg on every joint (the manuals)
    if name in CONTINUOUS_WRIST_3:
        assert robot.upper[5].item() >= 4 * math.pi   # unlimited joint: a finite stand-in of >= 2 turns
        limit[5] = robot.upper[5]
    assert torch.equal(robot.upper, limit) and torch.equal(robot.lower, -limit)
    elbow = Robot.ur(name, elbow_limit=math.pi)
    assert elbow.upper[2].item() == pytest.approx(math.pi) and elbow.lower[2].item() == pytest.approx(-math.pi)
    assert torch.equal(elbow.upper[[0, 1, 3, 4, 5]], limit[[0, 1, 3, 4, 5]])
    moving = set(robot.sphere_link_names)
    assert moving == {"shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
                      "wrist_3_link"} and robot.n_spheres == len(robot.sphere_link_names)


def test_model_by_name():
    assert Robot.ur("UR5e").name == "ur5e" and Robot.ur(" ur10 ").name == "ur10"
    with pytest.raises(ConfigError, match="unknown robot model 'ur7e'") as err:
        Robot.ur("ur7e")
    assert "ur3, ur5, ur10, ur3e, ur5e, ur10e, ur16e, ur20, ur30" in str(err.value)
    tool = torch.eye(4, dtype=D)
    tool[2, 3] = 0.1
    a, b = Robot.ur5(tcp_offset=tool, elbow_limit=math.pi), Robot.ur("ur5", tcp_offset=tool, elbow_limit=math.pi)
    assert a.name == b.name == "ur5" and torch.equal(a.upper, b.upper) and torch.equal(a.tcp_offset, b.tcp_offset)
    assert a.analytic_dh == b.analytic_dh and torch.equal(a._sphere_radii, b._sphere_radii)


# ----------------------------------------------------------------------------- development data
def _data_dir() -> Path:
    env = os.environ.get("SPIDP_UR_DESCRIPTION")
    return Path(env) if env else ROOT.parent / "shared" / "data" / "ur_description"


def _coverage_module():
    """bench/sphere_coverage.py (UR's meshes placed in spidp's link frames), loaded by path."""
    pytest.importorskip("yaml", reason="reading UR's description data needs PyYAML")
    if "sphere_coverage" not in sys.modules:
        spec = importlib.util.spec_from_file_location("sphere_coverage", ROOT / "bench" / "sphere_coverage.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["sphere_coverage"] = module   # its dataclasses look their module up there
        spec.loader.exec_module(module)
    return sys.modules["sphere_coverage"]


needs_data = pytest.mark.skipif(not (_data_dir() / "config").is_dir(),
                                reason=f"UR description data not found at {_data_dir()} (development data, not "
                                       "shipped; set SPIDP_UR_DESCRIPTION)")


@needs_data
@pytest.mark.parametrize("name", UR_MODELS)
def test_spheres_cover_the_link_meshes(name):
    """Every link's spheres hold its mesh (UR's; for the UR20/UR30 the stand-in, scaled from the
    UR10e), at every placement shift; UR's ROS link frames equal spidp's; the description's
    kinematics and limits are the published ones."""
    import trimesh

    cov = _coverage_module()
    desc = cov.read_description(_data_dir(), name)
    robot = Robot.ur(name)
    assert desc.dh == pytest.approx(UR_DH[name], abs=1e-12)           # UR's kinematics yaml implies spidp's table
    assert np.degrees(desc.velocity) == pytest.approx(PUBLISHED_SPEED[name], abs=1e-9)
    assert cov.frame_error(desc, robot, n=50) < 1e-8
    spheres = cov.model_robot(name)[1]
    for link, mesh in cov.link_meshes(_data_dir(), name).items():
        pts, _ = trimesh.sample.sample_surface(mesh, 4000, seed=5)
        pts = cov.shifted(np.concatenate([pts, mesh.vertices]), mesh, link)
        sel = [i for i, n in enumerate(spheres.link_names) if n == link]
        outside = cov.outside_distance(pts, spheres.centers[sel].numpy(), spheres.radii[sel].numpy())
        assert outside.max() == 0.0, (link, outside.max())


# ----------------------------------------------------------------------------- motion time laws
def test_movej_never_assumes_a_joint_faster_than_the_model_allows():
    from spidp.shadow.trapezoid import synchronized_speed, trapezoid_duration
    from spidp.shadow.skill import RobotState, SkillContext, Statement
    from spidp.skills.motion import MoveJ

    q0 = torch.zeros(1, 6, dtype=D)
    q1 = torch.tensor([[2.0, 0.5, 0.0, 0.0, 0.0, 0.0]], dtype=D)     # the base leads
    v, a = torch.tensor([3.0], dtype=D), torch.tensor([1.4], dtype=D)
    for name, lead_speed in (("ur5", 3.0), ("ur10e", math.radians(120)), ("ur20", math.radians(120))):
        robot = Robot.ur(name)
        out = MoveJ()(Statement(0, "movej", 1), {"q": q1, "v": v, "a": a}, RobotState(q0), SkillContext(robot=robot))
        expected = trapezoid_duration(torch.tensor([2.0], dtype=D), torch.tensor([lead_speed], dtype=D), a)
        cycles = math.ceil(expected.item() / DT - 1e-9)                   # the controller runs whole control cycles
        assert out.duration.item() == pytest.approx(cycles * DT, rel=1e-12)
        speed = (out.q[0, 1:] - out.q[0, :-1]).abs() / (out.duration.item() / (out.q.shape[1] - 1))
        assert bool((speed <= robot.max_velocity * (1 + 1e-9)).all())   # sampled speeds within the limits
    # a joint with less distance but a lower limit caps the move: UR20 elbow (150 deg/s, 2 rad)
    # against the leading wrist 1 (210 deg/s, 2.5 rad); the elbow then runs at its limit
    vmax = Robot.ur("ur20").max_velocity
    dist = torch.tensor([[0.0, 0.0, 2.0, 2.5, 0.0, 0.0]], dtype=D)
    lead, s = synchronized_speed(dist, torch.tensor([10.0], dtype=D), vmax)
    assert lead.item() == 2.5 and (s * 2.0 / 2.5).item() == pytest.approx(vmax[2].item(), rel=1e-12)
    # with v within every joint's limit the law is the leading joint's trapezoid with v, as before
    lead, s = synchronized_speed(dist, torch.tensor([1.05], dtype=D), vmax)
    assert (lead.item(), s.item()) == (2.5, 1.05)
