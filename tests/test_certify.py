"""Certified path checking: the motion bound bounds every point's motion, a thin wall between two
checked configurations is found, grazing clearances are resolved to the tolerance, and the
certificate reports where (the FCL sweep comparison is in test_fcl_crosscheck.py)."""
from __future__ import annotations

import functools
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from spidp.planner.certify import certify_path, motion_bound, proves_clear
from spidp.planner.checker import check_trajectory
from spidp.planner.attachments import Attachment
from spidp.planner.robot import Robot, ur_urdf_path
from spidp.planner.scene import Obstacle, Scene, make_pose, rotvec_to_matrix
from spidp.planner.tool import Tool

Q0 = [0.0, -1.2, 1.0, -1.4, -1.57, 0.0]


def _points(robot: Robot, q: torch.Tensor, attachment=None) -> torch.Tensor:
    """Every point the clearance is measured from: sphere centres and the tool's samples."""
    centers, _ = robot.spheres(q, attachment)
    flange = robot.tcp_pose(q) @ torch.linalg.inv(robot.tcp_offset)
    samples = torch.from_numpy(robot.tool.exact.tree.points[::50])
    tool = samples @ flange[..., :3, :3].transpose(-1, -2) + flange[..., None, :3, 3]
    return torch.cat((centers, tool), -2)


def test_motion_bound_bounds_every_point():
    tcp = torch.eye(4, dtype=torch.float64)
    tcp[2, 3] = 0.16
    robot = Robot.ur5(tcp_offset=tcp).with_tool(Tool.preset("parallel_gripper"))
    peg = Attachment.box("peg", (0.02, 0.02, 0.08), offset=(0, 0, 0.04))
    r = motion_bound(robot, peg)
    assert r.shape == (6,) and bool((r > 0).all())
    g = torch.Generator().manual_seed(0)
    q = (torch.rand(40, 6, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    dq = (torch.rand(40, 6, generator=g, dtype=torch.float64) - 0.5) * 0.02
    # along the straight move q -> q + dq, in 20 steps: no point travels farther than the bound
    path = torch.stack([_points(robot, q + s * dq, peg) for s in torch.linspace(0, 1, 21, dtype=torch.float64)])
    travelled = (path[1:] - path[:-1]).norm(dim=-1).sum(0).max(-1).values
    assert bool((travelled <= dq.abs() @ r + 1e-12).all())
    # each r_j is at least the largest distance seen from axis j (and not absurdly more)
    frames = robot.fk(q)
    pts = _points(robot, q, peg)
    axes = (frames[:, :-1, :3, :3] @ robot._fused.axes[:, :, None]).squeeze(-1)
    for j in range(6):
        lever = pts - frames[:, j, None, :3, 3]
        off = (lever - (lever * axes[:, j, None]).sum(-1, keepdim=True) * axes[:, j, None]).norm(dim=-1)
        moved = torch.arange(pts.shape[1]) >= 0
        if j > 0:   # points on links before joint j do not move with it
            first = int((robot._sphere_frame >= j).nonzero()[0])
            moved[:first] = False
        seen = float(off[:, moved].max())
        assert seen <= float(r[j]) + 1e-12 and float(r[j]) <= 1.35 * seen + 0.05


@functools.lru_cache(maxsize=None)
def sphere_ur5() -> Robot:
    """The UR5 from a copy of its URDF and spheres: an arm without shipped meshes, which the
    checker measures as its spheres (exactly, so the grazing cases below have closed forms)."""
    folder = Path(tempfile.mkdtemp(prefix="spidp-sphere-ur5-"))
    for name in ("ur5.urdf", "ur5_spheres.toml"):
        shutil.copy(ur_urdf_path("ur5").with_name(name), folder / name)
    return Robot.from_urdf(folder / "ur5.urdf", "tool0", spheres=folder / "ur5_spheres.toml")


sphere_ur5.__test__ = False


def _rotating_base(target: float):
    """Joint 1 turns the arm through 2 rad past a ball obstacle placed (by secants on an exact
    fine-grid minimum) so that the least clearance of the robot's spheres is ``target``.
    Returns robot, scene, path, exact minimum, and the first angle fraction in contact."""
    robot = sphere_ur5()
    q = torch.tensor(Q0, dtype=torch.float64)
    centers, radii = robot.spheres(q)
    c, r = centers.numpy(), radii.numpy()
    theta = np.linspace(-1.0, 1.0, 40_001)

    def clearance(rho: float) -> np.ndarray:   # the arm points along -x at joint 1 = 0
        px = np.cos(theta)[:, None] * c[:, 0] - np.sin(theta)[:, None] * c[:, 1]
        py = np.sin(theta)[:, None] * c[:, 0] + np.cos(theta)[:, None] * c[:, 1]
        d = np.sqrt((px + rho) ** 2 + py ** 2 + (c[:, 2] - c[-1, 2]) ** 2) - r - 0.05
        return d.min(1)

    rho = 0.75
    for _ in range(8):
        rho -= clearance(rho).min() - target
    d = clearance(rho)
    scene = Scene("ball", [Obstacle("ball", "sphere", make_pose((-rho, 0.0, float(c[-1, 2]))), (0.05,))])
    path = np.stack((np.r_[-1.0, Q0[1:]], np.r_[1.0, Q0[1:]]))
    hits = np.flatnonzero(d <= 0)
    first = float((theta[hits[0]] + 1.0) / 2.0) if len(hits) else None
    return robot, scene, path, float(d.min()), first


@pytest.mark.parametrize("target", [3e-4, -3e-4, 0.02])
def test_grazing_clearance_is_resolved(target):
    robot, scene, path, exact, first = _rotating_base(target)
    assert exact == pytest.approx(target, abs=2e-5)
    cert = certify_path(robot, scene, path, times=np.array([0.0, 4.0]), tolerance=1e-4)
    assert cert.min_clearance <= exact + 1e-9                 # certified: a lower bound ...
    assert cert.min_clearance >= exact - 1e-4 - 1e-6          # ... within the tolerance
    assert cert.collision_free == (target > 0)
    if target < 0:
        c = cert.contact
        assert (c.link, c.obstacle) == ("wrist_3_link", "ball") or c.obstacle == "ball"
        assert c.distance <= 0 and c.time_fraction == pytest.approx(first, abs=5e-5)
        assert c.time_s == pytest.approx(4.0 * c.time_fraction)
        assert cert.describe().startswith(f"{c.link} touches ball (")
    else:
        assert cert.contact is None and cert.describe().startswith("free: clearance >= ")
    # a margin above the clearance makes it a contact ("comes within")
    near = certify_path(robot, scene, path, margin=target + 0.005)
    assert not near.collision_free and (target < 0 or "comes within" in near.describe())


@pytest.mark.parametrize("target", [3e-4, -3e-4, 0.02])
def test_proves_clear_answers_as_the_certificate_does(target):
    """``proves_clear`` (the clear-alternative search: stops at the first contact) says what
    ``certify_path`` says, for a grazing pass and against a margin above the clearance."""
    robot, scene, path, _, _ = _rotating_base(target)
    for margin in (0.0, 0.01):
        assert proves_clear(robot, scene, path, margin=margin) == \
            certify_path(robot, scene, path, margin=margin).collision_free == (target > margin)


def test_thin_wall_between_two_configurations():
    """Two configurations on either side of a 4 mm wall: sampling only them calls the move free,
    the certificate finds the wall, and the first configuration it finds inside is inside."""
    robot = Robot.ur5().with_tool(Tool.preset("parallel_gripper"))
    a = torch.tensor([-0.25, -1.4, 1.6, -1.77, -1.57, 0.0], dtype=torch.float64)
    b = torch.tensor([0.25, -1.4, 1.6, -1.77, -1.57, 0.0], dtype=torch.float64)
    flange = robot.tcp_pose(torch.tensor([0.0, -1.4, 1.6, -1.77, -1.57, 0.0], dtype=torch.float64))
    p = flange[:3, 3].numpy()      # the wall stands radially (thin across the flange's arc)
    wall = Obstacle("wall", "box", make_pose((p[0], p[1], p[2] - 0.12), rotvec_to_matrix([0, 0, math.atan2(p[1], p[0])])),
                    (0.3, 0.004, 0.2))
    scene = Scene("wall", [wall])
    coarse = check_trajectory(robot, scene, torch.stack((a, b)), max_joint_step=1.0)
    assert coarse.collision_free                             # the samples step over the wall
    cert = certify_path(robot, scene, torch.stack((a, b)))
    assert not cert.collision_free and cert.contact.obstacle == "wall"
    assert cert.contact.link == "tool" and 0.0 < cert.contact.time_fraction < 1.0
    again = check_trajectory(robot, scene, torch.tensor([cert.contact.q]), max_joint_step=1.0)
    assert again.min_distance <= 0.0
    assert cert.n_checked < 400


def test_rows_and_edge_cases():
    robot = Robot.ur5()
    q = torch.tensor([Q0], dtype=torch.float64)
    empty = certify_path(robot, Scene("empty", []), q)
    assert empty.collision_free and empty.min_clearance == math.inf and empty.describe() == "no obstacles"
    floor = Scene("floor", [Obstacle("floor", "plane", make_pose((0, 0, -0.2)))])
    one = certify_path(robot, floor, q)
    assert one.collision_free and one.n_checked == 1
    exact = check_trajectory(robot, floor, q).min_distance
    # 22 cm clear: the covering spheres' bound (at most their bloat below) stands for the exact value
    assert exact - 0.0344 <= one.min_clearance <= exact + 1e-9
    near = Scene("floor", [Obstacle("floor", "plane", make_pose((0, 0, exact - 0.2 - 0.01)))])
    close = certify_path(robot, near, q)      # within 2 cm: exact
    assert close.min_clearance == pytest.approx(0.01, abs=1e-9)
    assert close.min_clearance == pytest.approx(check_trajectory(robot, near, q).min_distance, abs=1e-12)
    # a path resting in place between rows, and control-rate rows of one move, agree
    rows = torch.tensor([Q0, Q0, [0.3] + Q0[1:], [0.3] + Q0[1:]], dtype=torch.float64)
    dense = torch.tensor(Q0, dtype=torch.float64) + torch.linspace(0, 1, 250, dtype=torch.float64)[:, None] \
        * torch.tensor([0.3, 0, 0, 0, 0, 0], dtype=torch.float64)
    c1, c2 = certify_path(robot, floor, rows), certify_path(robot, floor, dense)
    assert c1.collision_free and c2.collision_free
    assert c1.min_clearance == pytest.approx(c2.min_clearance, abs=1e-3)
    with pytest.raises(ValueError):
        certify_path(robot, floor, rows, times=np.zeros(3))
