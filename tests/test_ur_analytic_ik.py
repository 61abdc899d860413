"""The closed-form UR IK, computed with its 8 branches as tensor dimensions, against the plain
per-branch loop of the same formulas: the same 8 solutions on random, wrist-singular,
elbow-straight and unreachable poses of every shipped UR arm, and the same controller choice."""
from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

import spidp.shadow.ikgrad as ikgrad
from spidp.planner.robot import UR_DH, UR_MODELS, Robot, dh_transform, ur_analytic_ik
from spidp.shadow.ikgrad import controller_ik

D = torch.float64


def reference_ik(flange: Tensor, dh: tuple[float, ...]) -> Tensor:
    """Hawkins' closed form one branch at a time (shoulder, wrist, elbow = bits of the index)."""
    d1, a2, a3, d4, d5, d6 = dh
    r, p = flange[:, :3, :3], flange[:, :3, 3]
    p05 = p - d6 * r[:, :, 2]
    rho = torch.sqrt(p05[:, 0] ** 2 + p05[:, 1] ** 2)
    psi = torch.atan2(p05[:, 1], p05[:, 0])
    phi = torch.where(rho < abs(d4), torch.nan, torch.acos((d4 / rho).clamp(-1.0, 1.0)))
    out = []
    for s1 in (1.0, -1.0):
        q1 = psi + s1 * phi + math.pi / 2
        c1, n1 = torch.cos(q1), torch.sin(q1)
        arg5 = (p[:, 0] * n1 - p[:, 1] * c1 - d4) / d6
        for s5 in (1.0, -1.0):
            q5 = s5 * torch.acos(arg5.clamp(-1.0, 1.0))
            sn5 = torch.sin(q5)
            small = sn5.abs() < 1e-9
            safe = torch.where(small, torch.ones_like(sn5), sn5)
            q6 = torch.atan2((-r[:, 0, 1] * n1 + r[:, 1, 1] * c1) / safe, (r[:, 0, 0] * n1 - r[:, 1, 0] * c1) / safe)
            q6 = torch.where(small, torch.zeros_like(q6), q6)
            t14 = torch.linalg.solve(dh_transform(q1, d1, 0.0, math.pi / 2), flange) @ torch.linalg.inv(
                dh_transform(q5, d5, 0.0, -math.pi / 2) @ dh_transform(q6, d6, 0.0, 0.0))
            x, y = t14[:, 0, 3], t14[:, 1, 3]
            arg3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3)
            for s3 in (1.0, -1.0):
                q3 = s3 * torch.acos(arg3.clamp(-1.0, 1.0))
                q2 = torch.atan2(y, x) - torch.atan2(a3 * torch.sin(q3), a2 + a3 * torch.cos(q3))
                t34 = torch.linalg.solve(dh_transform(q2, 0.0, a2, 0.0) @ dh_transform(q3, 0.0, a3, 0.0), t14)
                q4 = torch.atan2(t34[:, 1, 0], t34[:, 0, 0])
                q = torch.stack((q1, q2, q3, q4, q5, q6), -1)
                bad = (arg5.abs() > 1.0 + 1e-9) | (arg3.abs() > 1.0 + 1e-9)
                out.append(torch.where(bad[:, None], torch.nan, q))
    return torch.stack(out)


def poses(robot: Robot, n: int, seed: int) -> tuple[Tensor, Tensor]:
    """Flange poses (5n, 4, 4) and their configurations: random; wrist singular (q5 = 0, pi,
    1e-10); elbow straight (q3 = 0); random; and n unreachable ones (moved 5 m from the base)."""
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(5 * n, 6, generator=g, dtype=D) * 2 - 1) * math.pi
    q[n:2 * n, 4] = torch.tensor([0.0, math.pi, 1e-10], dtype=D).repeat(n)[:n]
    q[2 * n:3 * n, 2] = 0.0
    flange = robot.tcp_pose(q) @ torch.linalg.inv(robot.tcp_offset)
    far = flange[4 * n:, :3, 3]
    flange[4 * n:, :3, 3] = 5.0 * far / far.norm(dim=-1, keepdim=True)
    return flange, q


@pytest.mark.parametrize("name", UR_MODELS)
def test_the_branches_are_the_loops_solutions(name):
    robot = Robot.ur(name)
    flange, _ = poses(robot, 60, seed=UR_MODELS.index(name))
    new, ref = ur_analytic_ik(flange, UR_DH[name]), reference_ik(flange, UR_DH[name])
    assert new.shape == ref.shape == (8, flange.shape[0], 6)
    assert torch.equal(torch.isnan(new), torch.isnan(ref))
    valid = ~torch.isnan(ref).any(-1)
    reached = valid.any(0)
    assert reached[:60].all() and reached[120:240].all() and not reached[240:].any()
    # at a singular wrist q6 (and so q4) come from a ratio of two vanishing numbers: there the
    # branches must reach the same pose; elsewhere they are the loop's numbers
    singular = valid & (torch.sin(ref[..., 4]).abs() < 1e-6)
    regular = valid & ~singular
    assert int(singular.sum()) >= 60 and int(regular.sum()) >= 500
    assert (new - ref)[regular].abs().max().item() < 1e-12
    at = lambda q: robot.tcp_pose(q) @ torch.linalg.inv(robot.tcp_offset)  # noqa: E731
    a, b = at(new[singular]), at(ref[singular])
    assert (a - b).abs().max().item() < 1e-6
    assert (new - ref)[singular][:, [0, 4]].abs().max().item() < 1e-12   # shoulder and wrist 2 as the loop's


@pytest.mark.parametrize("name", ["ur5", "ur10e"])
def test_the_controller_picks_the_same_solution(name, monkeypatch):
    robot = Robot.ur(name)
    flange, q = poses(robot, 40, seed=7)
    pose = flange @ robot.tcp_offset
    g = torch.Generator().manual_seed(8)
    qnear = q + 0.3 * torch.randn(q.shape, generator=g, dtype=D)
    q_new, ok_new = controller_ik(robot, pose, qnear)
    monkeypatch.setattr(ikgrad, "ur_analytic_ik", reference_ik)
    q_ref, ok_ref = controller_ik(robot, pose, qnear)
    assert torch.equal(ok_new, ok_ref) and bool(ok_new[:40].all() and ok_new[80:160].all()) and not ok_new[160:].any()
    assert (q_new - q_ref)[ok_new].abs().max().item() < 1e-9
