"""The shadow's model of UR's blended chains (spidp.shadow.blends, viachain, clearance): written
independently of the executor, it must time and trace what the kinematic judge runs, to the
control cycle; its gradients are those of the continuous times."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spidp.executor.trajectory import blended_joint_moves
from spidp.planner.attachments import Attachment
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, make_pose
from spidp.planner.sdf import SDF
from spidp.shadow import viachain
from spidp.shadow.blends import DT, blend_start, cycles, joint_chain, tcp_positions
from spidp.shadow.clearance import path_clearance
from spidp.shadow.skill import SkillContext

D = torch.float64
Q0 = np.array([2.4, -1.23, 2.05, -2.39, -1.57, 0.85])


@pytest.fixture(scope="module")
def robot():
    tcp = torch.eye(4, dtype=D)
    tcp[2, 3] = 0.15
    return Robot.ur5(elbow_limit=math.pi).with_tcp(tcp)


def chain_case(rng, m: int, robot):
    steps = rng.normal(0.0, 0.15, (m, 6))
    steps[:, 0] += 0.2
    targets = Q0 + np.cumsum(steps, 0)
    p = robot.tcp_pose(torch.tensor(np.concatenate([Q0[None], targets])))[:, :3, 3].numpy()
    chords = np.linalg.norm(np.diff(p, axis=0), axis=-1)
    radii = np.zeros(m)
    radii[:-1] = 0.5 * np.minimum(chords[:-1], chords[1:]) * rng.uniform(0.0, 1.0, m - 1)
    radii[rng.random(m) < 0.2] = 0.0                   # some stops
    return targets, radii


def test_a_chain_is_timed_and_traced_as_the_kinematic_judge_runs_it(robot) -> None:
    rng = np.random.default_rng(0)
    fk = lambda q: robot.tcp_pose(torch.as_tensor(q)).numpy()  # noqa: E731
    vmax = robot.max_velocity.double()
    for m in (1, 2, 5, 9):
        targets, radii = chain_case(rng, m, robot)
        v, a = rng.uniform(0.3, 1.5), rng.uniform(0.5, 2.5)
        path, owner = blended_joint_moves(fk, Q0, targets, radii, v, a, DT, vmax.numpy())
        chain = joint_chain(tcp_positions(robot), torch.tensor(Q0), torch.tensor(targets), torch.tensor(radii),
                            v, a, vmax)
        assert chain.path.shape == path.shape and np.abs(chain.path.numpy() - path).max() < 1e-12
        per_move = [np.sum(owner == i) * DT for i in range(m)]
        assert chain.durations.tolist() == pytest.approx(per_move, abs=1e-9)
        assert chain.stops == [i for i in range(m - 1) if radii[i] == 0.0]


def test_counted_times_carry_the_continuous_gradient() -> None:
    t = torch.tensor([0.1234, 1.0, 0.001], dtype=D, requires_grad=True)
    c = cycles(t)
    assert c.tolist() == pytest.approx([16 * DT, 125 * DT, DT])     # whole cycles, at least one
    (g,) = torch.autograd.grad(c.sum(), t)
    assert g.tolist() == [1.0, 1.0, 1.0]
    b = blend_start(t)
    assert b.tolist() == pytest.approx([15 * DT, 125 * DT, DT])     # the cycle before the first inside


@pytest.mark.slow
def test_the_gradient_of_a_chain_time_is_that_of_its_continuous_time(robot) -> None:
    # three moves, the first two blended (the second one starts inside the rest of the first)
    targets = Q0 + np.array([[0.3, 0.1, -0.1, 0.05, 0.0, 0.0], [0.55, 0.3, -0.05, 0.0, 0.1, 0.0],
                             [0.9, 0.2, 0.1, 0.0, 0.1, 0.0]])
    radii = torch.tensor([0.05, 0.04, 0.0], dtype=D)
    vmax = robot.max_velocity.double()
    v = torch.tensor(0.8, dtype=D, requires_grad=True)
    tg = torch.tensor(targets, requires_grad=True)
    chain = joint_chain(tcp_positions(robot), torch.tensor(Q0), tg, radii, v, 1.4, vmax)

    def fine(speed, qs=targets):      # the same chain at a 0.1 ms cycle: its times nearly continuous
        with torch.no_grad():
            return joint_chain(tcp_positions(robot), torch.tensor(Q0), torch.tensor(qs), radii, speed, 1.4, vmax,
                               dt=1e-4).durations.numpy()
    gv = [torch.autograd.grad(chain.durations[m], v, retain_graph=True)[0] for m in range(3)]
    fd = (fine(0.82) - fine(0.78)) / 0.04
    assert [float(g) for g in gv] == pytest.approx(fd.tolist(), rel=0.02, abs=0.005)
    for i, j in ((0, 0), (0, 2), (1, 1), (1, 0), (2, 4)):
        up, down = targets.copy(), targets.copy()
        up[i, j] += 0.01
        down[i, j] -= 0.01
        fd = (fine(0.8, up) - fine(0.8, down)) / 0.02
        gq = [float(torch.autograd.grad(chain.durations[m], tg, retain_graph=True)[0][i, j]) for m in range(3)]
        assert gq == pytest.approx(fd.tolist(), rel=0.02, abs=0.01)


def smooth_plan(n: int = 32, bow: float = 0.3) -> torch.Tensor:
    s = torch.linspace(0.0, 1.0, n, dtype=D)[:, None]
    q = torch.tensor(Q0) + s * torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 0.6], dtype=D)
    q[:, 1] -= bow * torch.sin(math.pi * s[:, 0])
    q[:, 2] -= 0.5 * bow * torch.sin(math.pi * s[:, 0])
    return q


def test_the_chosen_chain_keeps_the_executed_path_within_the_tolerance(robot) -> None:
    q = smooth_plan()
    positions = tcp_positions(robot)
    vmax = robot.max_velocity.double()
    chain = viachain.choose(positions, q, 1.05, 1.4, vmax, 0.003)
    assert chain.kept[0] == 0 and chain.kept[-1] == len(q) - 1 and 1 <= chain.count < 10
    assert not chain.stops and chain.deviation <= 0.003
    # the executor's blended path (its own code) through those via-points, against the plan
    fk = lambda x: robot.tcp_pose(torch.as_tensor(x)).numpy()  # noqa: E731
    pts = chain.points(q).numpy()
    path, _ = blended_joint_moves(fk, pts[0], pts[1:], chain.radii.numpy(), 1.05, 1.4, DT, vmax.numpy())
    tcp = torch.tensor(fk(np.concatenate([pts[:1], path]))[:, :3, 3])
    plan = viachain.PlanPath(positions, q).tcp
    dev = max(float(viachain.polyline_distance(tcp, plan)[0].max()), float(viachain.polyline_distance(plan, tcp)[0].max()))
    assert dev <= 0.003 + 1e-6
    assert len(path) * DT == pytest.approx(chain.duration, abs=1e-9)


@pytest.mark.slow
def test_a_straight_plan_is_one_move_and_fewer_via_points_are_faster(robot) -> None:
    positions = tcp_positions(robot)
    vmax = robot.max_velocity.double()
    straight = viachain.choose(positions, smooth_plan(bow=0.0), 1.05, 1.4, vmax, 0.003)
    assert straight.count == 0 and straight.kept == [0, 31]
    tight = viachain.choose(positions, smooth_plan(), 1.05, 1.4, vmax, 0.001)
    loose = viachain.choose(positions, smooth_plan(), 1.05, 1.4, vmax, 0.01)
    assert tight.count > loose.count and tight.duration > loose.duration


def test_clearance_counts_what_a_motion_approaches_not_the_contact_it_starts_in(tmp_path, robot) -> None:
    """A cup lifted off the table starts touching it (the output check leaves the table out for
    that motion): no shortfall. Carried towards a wall it falls short of the margin."""
    scene = Scene("table_wall", [Obstacle("table", "box", make_pose((0.5, 0.0, -0.025)), (0.8, 1.2, 0.05)),
                                 Obstacle("wall", "box", make_pose((0.5, 0.35, 0.3)), (0.6, 0.02, 0.6))])
    sdf = SDF.build(scene, cache_dir=tmp_path)
    cup = Attachment.cup()
    flange = Robot.ur5(elbow_limit=math.pi)
    ctx = SkillContext(robot=flange, scene=scene, sdf=sdf, task={"clearance_margin": 0.01})
    down = torch.eye(4, dtype=D)
    down[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=D))

    def line(z0, z1, y0=0.0, y1=0.0, n=12):
        poses = down.expand(n, 4, 4).clone()
        s = torch.linspace(0.0, 1.0, n, dtype=D)
        poses[:, 0, 3] = 0.5
        poses[:, 1, 3] = y0 + s * (y1 - y0)
        poses[:, 2, 3] = z0 + s * (z1 - z0)
        q, ok = flange.inverse_kinematics(poses, torch.tensor([0.0, -1.2, 1.6, -1.9, -1.5708, 0.0], dtype=D).expand(n, 6))
        assert bool(ok.all())
        return q[None]
    standing = 0.10 + 0.0005                       # the cup's bottom 0.5 mm above the table
    lift = path_clearance(line(standing, standing + 0.15), cup, ctx)
    assert float(lift[0]) >= 0.01 - 1e-9            # no shortfall: it moves away from the table
    towards = path_clearance(line(0.3, 0.3, 0.0, 0.28), cup, ctx)
    assert float(towards[0]) < 0.01                 # it comes closer than the margin to the wall
