"""The built-in shadow skills: gradients against central finite differences, and known answers.

Everything runs in float64 on K=2 batches with few samples, so torch.autograd.gradcheck (central
differences) can compare the analytic gradient of the skill outputs with the numeric one.
"""
from __future__ import annotations

import math

import pytest
import torch

from spidp.planner.lie import vec_to_pose
from spidp.planner.attachments import Attachment
from spidp.planner.robot import Robot
from spidp.planner.scene import load_scene
from spidp.planner.sdf import SDF
from spidp.shadow.blends import DT
from spidp.shadow.trapezoid import synchronized_speed, trapezoid_duration
from spidp.shadow.skill import RobotState, SkillContext, Statement
from spidp.skills.contact import TASK_DEFAULTS, Insert, Place, SpiralSearch
from spidp.skills.gripper import Grasp, Release
from spidp.skills.motion import Approach, Depart, MoveArm, MoveJ, MoveL, Transfer
from spidp.skills.opaque import Opaque, Sleep

D = torch.float64
HOME = [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
ROBOT = Robot.ur5()


def T(x, grad: bool = False) -> torch.Tensor:
    return torch.tensor(x, dtype=D, requires_grad=grad)


def ctx(**task) -> SkillContext:
    return SkillContext(robot=ROBOT, samples=8, task=task)


def start(grad: bool = False, offset=(0.0, 0.0)) -> torch.Tensor:
    q = torch.tensor([HOME, HOME], dtype=D)
    q[:, 0] += torch.tensor(offset, dtype=D)
    return q.requires_grad_(grad)


def scalar(out) -> torch.Tensor:
    """The quantity whose gradient is checked: duration + success + sum of TCP positions."""
    return out.duration.sum() + out.success.sum() + out.tcp[..., :3, 3].sum()


def path(out) -> torch.Tensor:
    """What a motion's finite differences are checked on: success and the TCP path. Its duration
    is counted in control cycles (steps of ``DT``); its gradient is the continuous time's,
    checked against the formula (``same_gradient``)."""
    return out.success.sum() + out.tcp[..., :3, 3].sum()


def counted(t: float) -> float:
    """A duration as the controller runs it: whole control cycles."""
    return max(1, math.ceil(t / DT - 1e-9)) * DT


def same_gradient(duration: torch.Tensor, continuous: torch.Tensor, *inputs) -> None:
    """The counted ``duration`` carries the gradient of the ``continuous`` one."""
    for g, h in zip(grads(duration.sum(), *inputs), grads(continuous.sum(), *inputs)):
        assert torch.allclose(g, h, atol=1e-9), (g, h)


def stmt(name: str) -> Statement:
    return Statement(0, name, 1)


def check(fn, *inputs, atol: float = 1e-5, rtol: float = 1e-3) -> None:
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=atol, rtol=rtol)


def grads(value: torch.Tensor, *inputs) -> list[torch.Tensor]:
    return list(torch.autograd.grad(value, inputs, retain_graph=True))


# ---------------------------------------------------------------- trapezoid profile
def test_trapezoid_known_answers():
    # cruise branch: d >= v^2/a -> d/v + v/a
    assert float(trapezoid_duration(T(1.0), T(0.5), T(1.0))) == pytest.approx(1.0 / 0.5 + 0.5 / 1.0)
    assert float(trapezoid_duration(T(0.3), T(0.25), T(1.2))) == pytest.approx(0.3 / 0.25 + 0.25 / 1.2)
    # short branch: never reaches v -> 2 sqrt(d/a)
    assert float(trapezoid_duration(T(0.1), T(1.0), T(1.0))) == pytest.approx(2 * math.sqrt(0.1), abs=1e-9)
    # the two branches meet with equal value at d = v^2/a
    v, a = 0.6, 1.5
    d = v * v / a
    assert float(trapezoid_duration(T(d), T(v), T(a))) == pytest.approx(2 * math.sqrt(d / a), abs=1e-6)
    assert float(trapezoid_duration(T(d * (1 - 1e-9)), T(v), T(a))) == pytest.approx(d / v + v / a, abs=1e-6)


def test_trapezoid_gradient_matches_finite_differences_on_both_branches():
    check(lambda d, v, a: trapezoid_duration(d, v, a), T([1.0, 0.1], True), T([0.5, 1.0], True), T([1.0, 1.0], True))


# ---------------------------------------------------------------- movej / movel
QT = [[0.3, -1.2, 1.3, -1.6, -1.5, 0.2], [0.2, -1.3, 1.4, -1.5, -1.6, 0.1]]


def test_movej_gradients_match_finite_differences():
    c = ctx()

    def f(q0, qt, v, a, r):
        return path(MoveJ()(stmt("movej"), {"q": qt, "v": v, "a": a, "r": r}, RobotState(q0), c))
    check(f, start(True), T(QT, True), T([0.5, 0.8], True), T([1.0, 1.4], True), T([0.01, 0.02], True))
    q0, qt, v, a = start(True), T(QT, True), T([0.5, 0.8], True), T([1.0, 1.4], True)
    out = MoveJ()(stmt("movej"), {"q": qt, "v": v, "a": a}, RobotState(q0), c)
    lead, speed = synchronized_speed((qt - q0).abs(), v, ROBOT.max_velocity)
    same_gradient(out.duration, trapezoid_duration(lead, speed, a), q0, qt, v, a)


def test_movej_duration_uses_the_leading_joint_and_t_overrides():
    qt = T(QT)
    out = MoveJ()(stmt("movej"), {"q": qt, "v": T([0.5, 0.5]), "a": T([1.4, 1.4])}, RobotState(start()), ctx())
    lead = (qt - start()).abs().amax(-1)            # 0.3708 (joint 2) and 0.2 (joint 1)
    assert lead.tolist() == pytest.approx([0.3708, 0.2708])
    for i in range(2):
        d = float(lead[i])
        expect = d / 0.5 + 0.5 / 1.4 if d >= 0.5 ** 2 / 1.4 else 2 * math.sqrt(d / 1.4)
        assert float(out.duration[i]) == pytest.approx(counted(expect))
    assert torch.allclose(out.end.q, qt)
    assert torch.allclose(out.q[:, 0], start()) and torch.allclose(out.q[:, -1], qt)
    t = T([2.5, 0.0], True)
    out_t = MoveJ()(stmt("movej"), {"q": qt, "v": T([0.5, 0.5]), "a": T([1.4, 1.4]), "t": t},
                    RobotState(start()), ctx())
    assert float(out_t.duration[0].detach()) == pytest.approx(counted(2.5))      # t > 0 wins
    assert float(out_t.duration[1].detach()) == pytest.approx(float(out.duration[1]))  # t = 0: the profile
    (g,) = grads(out_t.duration.sum(), t)
    assert g.tolist() == pytest.approx([1.0, 0.0])


def executed(text: str) -> list[float]:
    """Statement durations of ``text`` (URScript) on the kinematic judge, from HOME."""
    from spidp.executor import execute
    from spidp.frontends import urscript
    ex = execute(urscript.parse(text, "t.script"), None, {}, robot=ROBOT, start_q=tuple(HOME))
    return [s.duration for s in ex.statements]


def test_movej_blend_radius_ends_the_move_where_the_next_one_starts():
    """A blended movej takes until the TCP comes within r of its target, where the next move
    starts: the time the kinematic judge runs it for (its own code), to the control cycle."""
    base = {"q": T(QT), "v": T([0.5, 0.5]), "a": T([1.4, 1.4])}
    plain = MoveJ()(stmt("movej"), base, RobotState(start()), ctx()).duration
    blended = MoveJ()(stmt("movej"), {**base, "r": T([0.02, 0.05])}, RobotState(start()), ctx()).duration
    assert float(blended[0]) < float(plain[0]) and float(blended[1]) < float(plain[1])
    for i, r in enumerate((0.02, 0.05)):
        q = ", ".join(f"{x:.6f}" for x in QT[i])
        times = executed(f"def p():\n  movej([{q}], a=1.4, v=0.5, r={r})\n  movej([{', '.join(map(str, HOME))}])\nend\n")
        assert float(blended[i]) == pytest.approx(times[0], abs=1e-9)
    # a move that nothing follows stops at its target: its radius does not apply
    last = MoveJ()(Statement(0, "movej", 1, blends=False), {**base, "r": T([0.02, 0.05])}, RobotState(start()), ctx())
    assert last.duration.tolist() == plain.tolist()


def test_movel_joint_target_gradients_and_tcp_distance_duration():
    c = ctx()

    def f(q0, qt, v, a):
        return path(MoveL()(stmt("movel"), {"pose": qt, "v": v, "a": a}, RobotState(q0), c))
    check(f, start(True), T(QT, True), T([0.1, 0.3], True), T([1.2, 0.8], True))
    out = MoveL()(stmt("movel"), {"pose": T(QT), "v": T([0.1, 0.3]), "a": T([1.2, 0.8])}, RobotState(start()), c)
    dist = (ROBOT.tcp_pose(T(QT))[:, :3, 3] - ROBOT.tcp_pose(start())[:, :3, 3]).norm(dim=-1)
    expect = trapezoid_duration(dist, T([0.1, 0.3]), T([1.2, 0.8]))
    assert out.duration.tolist() == pytest.approx([counted(float(t)) for t in expect])
    # the TCP samples lie on the straight line between the end points, and so do the joints' (tracked by IK)
    p = out.tcp[..., :3, 3]
    p0, p1 = p[:, :1], p[:, -1:]
    cross = torch.linalg.cross(p - p0, (p1 - p0).expand_as(p), dim=-1)
    assert float(cross.norm(dim=-1).max()) < 1e-9
    assert torch.allclose(ROBOT.tcp_pose(out.q), out.tcp, atol=1e-8)


def test_movel_pose_target_gradients_match_finite_differences():
    c = ctx()
    tcp = ROBOT.tcp_pose(T(QT))
    from spidp.planner.lie import so3_log
    vec = torch.cat((tcp[:, :3, 3], so3_log(tcp[:, :3, :3])), -1).detach().requires_grad_(True)

    def f(q0, pv, v, a):
        return path(MoveL()(stmt("movel"), {"pose": vec_to_pose(pv), "v": v, "a": a}, RobotState(q0), c))
    check(f, start(True), vec, T([0.1, 0.3], True), T([1.2, 0.8], True), atol=1e-4)
    out = MoveL()(stmt("movel"), {"pose": vec_to_pose(vec.detach())}, RobotState(start()), c)
    assert torch.allclose(ROBOT.tcp_pose(out.end.q), tcp, atol=1e-6)     # IK reached the pose


def test_missing_target_stays_in_place():
    out = MoveL()(stmt("movel"), {"pose": None, "v": T([0.1, 0.1])}, RobotState(start()), ctx())
    assert out.duration.tolist() == [0.0, 0.0] and torch.equal(out.end.q, start())


# ---------------------------------------------------------------- MoveArm family: offset, Depart, blend, planning
def tcp_vec(q) -> torch.Tensor:
    from spidp.planner.lie import so3_log
    tcp = ROBOT.tcp_pose(T(q))
    return torch.cat((tcp[:, :3, 3], so3_log(tcp[:, :3, :3])), -1)


def test_approach_offset_stops_back_along_the_target_tool_z_axis():
    c = ctx()
    target = vec_to_pose(tcp_vec(QT))
    d = T([0.05, 0.1])
    out = Approach()(stmt("Approach"), {"target": target, "offset": d}, RobotState(start()), c)
    end = ROBOT.tcp_pose(out.end.q)
    want = target[:, :3, 3] - d[:, None] * target[:, :3, 2]
    assert torch.allclose(end[:, :3, 3], want, atol=1e-6)
    assert torch.allclose(end[:, :3, :3], target[:, :3, :3], atol=1e-6)          # same orientation
    plain = Approach()(stmt("Approach"), {"target": target}, RobotState(start()), c)
    assert torch.allclose(ROBOT.tcp_pose(plain.end.q)[:, :3, 3], target[:, :3, 3], atol=1e-6)
    # a joint target is backed off the same way (MoveArm, not planned)
    arm = MoveArm()(stmt("MoveArm"), {"target": T(QT), "offset": d, "planned": False}, RobotState(start()), c)
    assert torch.allclose(ROBOT.tcp_pose(arm.end.q)[:, :3, 3], want, atol=1e-6)

    def f(q0, vec, off):
        return path(Approach()(stmt("Approach"), {"target": vec_to_pose(vec), "offset": off}, RobotState(q0), c))
    check(f, start(True), tcp_vec(QT).requires_grad_(True), T([0.05, 0.1], True), atol=1e-4)


def test_depart_with_offset_and_no_target_moves_back_along_the_tool_z_axis():
    c = ctx()
    d = T([0.08, 0.03], True)
    out = Depart()(stmt("Depart"), {"offset": d}, RobotState(start()), c)
    tcp0 = ROBOT.tcp_pose(start())
    end = ROBOT.tcp_pose(out.end.q)
    assert torch.allclose(end[:, :3, 3], tcp0[:, :3, 3] - d.detach()[:, None] * tcp0[:, :3, 2], atol=1e-6)
    assert torch.allclose(end[:, :3, :3], tcp0[:, :3, :3], atol=1e-6)
    expect = trapezoid_duration(d.detach(), T([0.25, 0.25]), T([1.2, 1.2]))     # linear, movel defaults
    assert out.duration.detach().tolist() == pytest.approx([counted(float(t)) for t in expect], abs=1e-9)
    (g,) = grads(out.duration.sum(), d)
    assert float(g.min()) > 0                                                    # farther back: longer
    # with a target, Depart goes there (backed off by offset, like Approach); with neither, it stays
    target = vec_to_pose(tcp_vec(QT))
    to = Depart()(stmt("Depart"), {"target": target, "offset": T([0.02, 0.02])}, RobotState(start()), c)
    assert torch.allclose(ROBOT.tcp_pose(to.end.q)[:, :3, 3], target[:, :3, 3] - 0.02 * target[:, :3, 2], atol=1e-6)
    still = Depart()(stmt("Depart"), {}, RobotState(start()), c)
    assert still.duration.tolist() == [0.0, 0.0] and torch.equal(still.end.q, start())


def test_blend_of_the_move_arm_family_saves_time_like_urscript_r():
    c = ctx()
    target = vec_to_pose(tcp_vec(QT))
    base = {"target": target, "v": T([0.25, 0.25]), "a": T([1.2, 1.2])}
    plain = Transfer()(stmt("Transfer"), base, RobotState(start()), c).duration
    blended = Transfer()(stmt("Transfer"), {**base, "blend": T([0.01, 0.03])}, RobotState(start()), c).duration
    as_r = MoveL()(stmt("movel"), {"pose": target, "v": T([0.25, 0.25]), "a": T([1.2, 1.2]), "r": T([0.01, 0.03])},
                   RobotState(start()), c).duration
    assert blended.tolist() == pytest.approx(as_r.tolist())
    assert float(blended[1]) < float(blended[0]) < float(plain[0])
    # the TCP comes within r of the target at the time the kinematic judge cuts the line there
    for i, r in enumerate((0.01, 0.03)):
        p = ", ".join(f"{float(x):.9f}" for x in tcp_vec(QT)[i])
        times = executed(f"def p():\n  movel(p[{p}], a=1.2, v=0.25, r={r})\n  movej([{', '.join(map(str, HOME))}])\nend\n")
        assert float(blended[i]) == pytest.approx(times[0], abs=1e-9)


def test_move_arm_speed_is_a_joint_speed_with_movej_defaults():
    sig = MoveArm.signatures[0]
    assert (sig.slot("v").unit, sig.slot("v").default, sig.slot("a").unit, sig.slot("a").default) == \
        ("rad/s", 1.05, "rad/s^2", 1.4)
    assert Approach.signatures[0].slot("v").unit == "m/s" and Depart.signatures[0].slot("v").default == 0.25
    out = MoveArm()(stmt("MoveArm"), {"target": T(QT), "planned": False}, RobotState(start()), ctx())
    lead = (T(QT) - start()).abs().amax(-1)
    expect = trapezoid_duration(lead, T([1.05] * 2), T([1.4] * 2))
    assert out.duration.tolist() == pytest.approx([counted(float(t)) for t in expect])


def test_demonstration_and_waypoints_arguments_reach_the_planner(tmp_path, monkeypatch):
    import spidp.shadow.planned as planned
    seen = []
    real = planned.plan

    def spy(robot, problems, config):
        seen.append(problems)
        return real(robot, problems, config)
    monkeypatch.setattr(planned, "plan", spy)
    demo = tmp_path / "demo.csv"
    demo.write_text("x,y,z,rx,ry,rz\n0.4,-0.1,0.4,0,3.14,0\n0.45,-0.1,0.35,0,3.14,0\n")
    c = ctx()
    target = vec_to_pose(tcp_vec(QT))
    args = {"target": target, "demonstration": str(demo), "waypoints": T([8.0, 8.0]), "v": T([0.25, 0.25])}
    out = Approach()(stmt("Approach"), args, RobotState(start()), c)       # a demonstration implies planning
    assert out.plan is not None and out.q.shape == (2, 8, 6)
    problem = seen[-1][0]
    assert problem.n_waypoints == 8 and problem.demo.shape == (2, 4, 4)
    assert torch.allclose(problem.demo[:, :3, 3], T([[0.4, -0.1, 0.4], [0.45, -0.1, 0.35]]))
    # a planned motion takes the time of what is written for it: its via-point chain as the
    # controller runs it (a tool-space statement: at movej's defaults, then one cycle for itself)
    assert out.via is not None and len(out.via) == 2
    assert out.duration.tolist() == pytest.approx([w.duration + DT for w in out.via])
    # planned=false wins over the demonstration; annotation/[plan] options win over the arguments
    n_calls = len(seen)
    assert Approach()(stmt("Approach"), {**args, "planned": False}, RobotState(start()), c).plan is None
    assert len(seen) == n_calls
    opts = Statement(1, "Approach", 1, {"planned": True, "waypoints": 6})
    assert Approach()(opts, args, RobotState(start()), c).q.shape == (2, 6, 6)
    # a demonstration given as joint configurations becomes TCP poses by forward kinematics
    MoveArm()(Statement(2, "MoveArm", 1), {"target": T(QT), "demonstration": T([HOME, QT[0]]), "waypoints": 8},
              RobotState(start()), c)
    assert torch.allclose(seen[-1][0].demo, ROBOT.tcp_pose(T([HOME, QT[0]])))


# ---------------------------------------------------------------- SpiralSearch
def spiral(ext, force, pitch=0.001, speed=0.01, q0=None, c=None, skill=None):
    """One SpiralSearch call; pass the same ``skill`` and ``c`` to keep the Monte-Carlo hole samples
    (cached per skill instance and context) fixed across calls."""
    c = c or ctx()
    args = {"spiral_extents": ext, "contact_force": force, "pitch": pitch, "speed": speed}
    return (skill or SpiralSearch())(stmt("SpiralSearch"), args, RobotState(q0 if q0 is not None else start()), c)


def test_spiral_gradients_match_finite_differences():
    c, skill = ctx(hole_sigma=0.002), SpiralSearch()

    def f(q0, ext, force, pitch, speed):
        return scalar(spiral(ext, force, pitch, speed, q0, c, skill))
    check(f, start(True, (0.001, -0.002)), T([[0.004, 0.003], [0.006, 0.006]], True), T([12.0, 15.0], True),
          T([0.0015, 0.001], True), T([0.01, 0.02], True), atol=1e-4)


def test_spiral_every_argument_and_the_approach_pose_change_the_outputs():
    c = ctx(hole_sigma=0.002)
    q0, ext, force = start(True, (0.001, 0.0)), T([[0.004, 0.004]] * 2, True), T([7.0, 7.0], True)
    pitch, speed = T([0.0018, 0.0018], True), T([0.005, 0.005], True)
    out = spiral(ext, force, pitch, speed, q0, c)
    for value in (out.duration.sum(), out.success.sum()):
        for g in grads(value, q0, ext, force, pitch, speed):
            assert float(g.abs().sum()) > 0


def test_spiral_success_rises_with_extents_and_falls_with_a_large_pitch():
    c = ctx(hole_sigma=0.002)
    f = T([12.0, 12.0])
    small, large = spiral(T([[0.001, 0.001], [0.002, 0.002]]), f, c=c), spiral(T([[0.004, 0.004], [0.008, 0.008]]), f, c=c)
    assert float(small.success[0]) < float(small.success[1]) < float(large.success[0]) < float(large.success[1])
    assert float(small.duration[0]) < float(small.duration[1]) < float(large.duration[0]) < float(large.duration[1])
    assert float(large.success[1]) > 0.9
    fine = spiral(T([[0.008, 0.008]] * 2), f, pitch=T([0.001, 0.0015]), c=c).success
    coarse = spiral(T([[0.008, 0.008]] * 2), f, pitch=T([0.0025, 0.004]), c=c).success
    assert float(fine[0]) > float(fine[1]) > float(coarse[0]) > float(coarse[1])
    assert float(coarse[1]) < 0.01                        # pitch > 2 * capture clearance: the hole is passed over


def test_spiral_scalar_extents_per_start_are_circular():
    c, skill = ctx(hole_sigma=0.002), SpiralSearch()
    per_start = spiral(T([0.003, 0.008]), T([12.0, 12.0]), c=c, skill=skill)       # a scalar parameter: (K,)
    as_lists = spiral(T([[0.003, 0.003], [0.008, 0.008]]), T([12.0, 12.0]), c=c, skill=skill)
    assert per_start.success.tolist() == pytest.approx(as_lists.success.tolist())
    assert per_start.duration.tolist() == pytest.approx(as_lists.duration.tolist())
    one = spiral(T([[0.003, 0.008]]), T([12.0, 12.0]), c=c, skill=skill)           # one [ex, ey] for all starts
    assert one.success[0].item() == pytest.approx(one.success[1].item())


def test_spiral_force_window_and_full_pattern_time():
    ext = T([[0.006, 0.006]] * 2)
    low, ok, high = (spiral(ext, T([f, f])).success[0] for f in (2.0, 20.0, 60.0))
    assert float(ok) > 0.9 and float(low) < 0.05 and float(high) < 0.05
    # nothing found: the whole pattern pi R^2 / (pitch speed) is searched
    out = spiral(ext, T([2.0, 2.0]), pitch=T([0.001, 0.001]), speed=T([0.01, 0.02]))
    full = math.pi * 0.006 * 0.006 / (0.001 * 0.01)
    assert out.duration.tolist() == pytest.approx([full, full / 2], rel=1e-2)
    assert torch.equal(out.end.q, start())
    assert out.wrench[..., 2].tolist() == [[2.0] * 8] * 2


# ---------------------------------------------------------------- Insert
def test_insert_gradients_match_finite_differences():
    c = ctx()

    def f(q0, depth, force, speed):
        return scalar(Insert()(stmt("Insert"), {"depth": depth, "pushing_force": force, "speed": speed},
                               RobotState(q0), c))
    check(f, start(True), T([0.02, 0.01], True), T([9.0, 43.0], True), T([0.01, 0.028], True))


def test_insert_success_is_a_band_in_force_and_duration_is_depth_over_speed():
    forces = T([0.0, 8.0, 20.0, 30.0, 45.0, 70.0])
    k = forces.numel()
    q0 = torch.tensor([HOME] * k, dtype=D)
    out = Insert()(stmt("Insert"), {"depth": T([0.02] * k), "pushing_force": forces, "speed": T([0.01] * k)},
                   RobotState(q0), ctx())
    s = out.success.tolist()
    assert s[0] < 0.01 and s[-1] < 0.01 and s[2] > 0.99 and s[3] > 0.99
    assert s[1] == pytest.approx(0.5, abs=0.02) and s[4] == pytest.approx(0.5, abs=0.02)   # band edges
    assert out.duration.tolist() == pytest.approx([0.02 / 0.01 + 0.1] * k)
    # the TCP moves by depth along its own z axis
    tcp0, tcp1 = ROBOT.tcp_pose(q0), ROBOT.tcp_pose(out.end.q)
    assert torch.allclose(tcp1[:, :3, 3] - tcp0[:, :3, 3], 0.02 * tcp0[:, :3, 2], atol=1e-6)
    fast = Insert()(stmt("Insert"), {"depth": T([0.02] * 2), "pushing_force": T([20.0] * 2), "speed": T([0.02, 0.04])},
                    RobotState(start()), ctx()).success
    assert float(fast[0]) > 0.99 and float(fast[1]) < 0.01          # over insert_speed_max


# ---------------------------------------------------------------- Place
def place(zs, force=(10.0, 10.0), speed=(0.05, 0.05), c=None, state=None):
    vec = torch.stack([torch.cat((T([0.45, -0.1, z]), T([0.0, math.pi - 1e-3, 0.0]))) for z in zs])
    return Place()(stmt("Place"), {"target": vec_to_pose(vec), "force": T(list(force)), "speed": T(list(speed))},
                   state or RobotState(start()), c or ctx())


def test_place_without_sdf_gradients_and_height_above_support_z():
    c = ctx(support_z=0.05)

    def f(q0, vec, force, speed):
        return scalar(Place()(stmt("Place"), {"target": vec_to_pose(vec), "force": force, "speed": speed},
                              RobotState(q0), c))
    vec = T([[0.45, -0.1, 0.2, 0.0, math.pi - 1e-3, 0.0], [0.40, -0.15, 0.25, 0.0, math.pi - 1e-3, 0.0]], True)
    check(f, start(True), vec, T([10.0, 3.0], True), T([0.05, 0.02], True), atol=1e-4)
    out = place([0.15, 0.25], c=c)
    assert out.terms["place_gap"].tolist() == pytest.approx([0.10, 0.20], abs=1e-6)
    # duration = move to the target (force-controlled: at the placing speed, 1.2 m/s^2) + gap / speed + settle
    tcp0 = ROBOT.tcp_pose(start())[:, :3, 3]
    travel = (T([[0.45, -0.1, 0.15], [0.45, -0.1, 0.25]]) - tcp0).norm(dim=-1)
    t_move = trapezoid_duration(travel, T([0.05, 0.05]), T([1.2, 1.2]))
    expect = t_move + T([0.10, 0.20]) / 0.05 + TASK_DEFAULTS["place_settle"]
    assert out.duration.tolist() == pytest.approx(expect.tolist(), abs=1e-4)
    assert float(out.duration[1] - out.duration[0]) > 0.10 / 0.05 - float(t_move[0] - t_move[1]) - 1e-6
    # the contact end pose lies on the support
    assert ROBOT.tcp_pose(out.end.q)[:, 2, 3].tolist() == pytest.approx([0.05, 0.05], abs=1e-5)


def test_place_target_inside_the_support_is_a_clearance_shortfall():
    """A target that puts the object into the support is not a zero gap to the clearance
    objective: the motion to it would end in the table, which the output check refuses."""
    from spidp.shadow.objectives import clearance
    from spidp.shadow.program import ProgramTrajectory

    out = place([0.03, 0.20], c=ctx(support_z=0.05))
    assert out.terms["place_gap"].tolist() == pytest.approx([0.0, 0.15], abs=1e-6)
    assert out.terms["clearance"].tolist() == pytest.approx([-0.02, 0.15], abs=1e-6)
    traj = ProgramTrajectory(segments=[out], statements=[], starts=out.duration.new_zeros(2, 1),
                             durations=out.duration[:, None])
    assert clearance(traj, ctx(clearance_margin=0.01)).tolist() == pytest.approx([0.03 ** 2, 0.0], abs=1e-9)


def test_place_force_band():
    out = place([0.2, 0.2], force=(1.0, 10.0))
    assert float(out.success[0]) < 0.5 < 0.99 < float(out.success[1])
    assert float(place([0.2, 0.2], force=(40.0, 24.0)).success[0]) < 0.01


@pytest.fixture(scope="module")
def support_sdf(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    (d / "scene.toml").write_text(
        'name = "support"\n[grid]\nresolution = 0.02\nbounds = [[0.1, -0.5, -0.1], [0.8, 0.3, 0.4]]\n'
        '[[obstacle]]\nname = "table"\ntype = "box"\nsize = [0.5, 0.5, 0.1]\nposition = [0.45, -0.1, 0.0]\n')
    scene = load_scene(d / "scene.toml")
    return scene, SDF.build(scene, cache_dir=d)


@pytest.mark.slow
def test_place_with_sdf_measures_the_gap_to_the_support_box(support_sdf):
    scene, sdf = support_sdf
    c = SkillContext(robot=ROBOT, scene=scene, sdf=sdf, samples=8)
    out = place([0.15, 0.25], c=c)                         # box top at z = 0.05
    assert out.terms["place_gap"].tolist() == pytest.approx([0.10, 0.20], abs=2e-3)
    tcp0 = ROBOT.tcp_pose(start())[:, :3, 3]              # the move's own time differs too (at 0.05 m/s)
    t_move = trapezoid_duration((T([[0.45, -0.1, 0.15], [0.45, -0.1, 0.25]]) - tcp0).norm(dim=-1),
                                T([0.05, 0.05]), T([1.2, 1.2]))
    assert float(out.duration[1] - out.duration[0]) > 0.10 / 0.05 * 0.9 - float(t_move[0] - t_move[1])

    def f(q0, vec, speed):
        return scalar(Place()(stmt("Place"), {"target": vec_to_pose(vec), "force": T([10.0, 10.0]), "speed": speed},
                              RobotState(q0), c))
    vec = T([[0.45, -0.1, 0.21, 0.0, math.pi - 1e-3, 0.0], [0.40, -0.15, 0.25, 0.0, math.pi - 1e-3, 0.0]], True)
    check(f, start(True), vec, T([0.05, 0.02], True), atol=1e-4)
    # a held cup hangs below the TCP: it descends until its real bottom (10 cm below the TCP)
    # stands on the support; the clearance term keeps its (conservative) covering spheres above it
    cup = Attachment.cup()
    held = place([0.25, 0.25], c=c, state=RobotState(start(), cup, "cup"))
    assert float(held.terms["place_gap"][0]) == pytest.approx(0.25 - 0.10 - 0.05, abs=2e-3)
    lowest = float((0.25 - cup.centers[:, 2] - cup.radii).min())     # TCP z points down
    assert float(held.terms["clearance"][0]) == pytest.approx(lowest - 0.05, abs=3e-3)
    assert float(held.terms["clearance"][0]) < float(held.terms["place_gap"][0])
    no_sdf = place([0.25, 0.25], c=ctx(support_z=0.05), state=RobotState(start(), cup, "cup"))
    assert float(no_sdf.terms["place_gap"][0]) == pytest.approx(float(held.terms["place_gap"][0]), abs=3e-3)


# ---------------------------------------------------------------- gripper, sleep, opaque
def test_grasp_attaches_and_release_detaches():
    c = ctx(gripper_time=0.3)
    out = Grasp()(stmt("Grasp"), {"width": T([0.05, 0.05]), "force": T([20.0, 20.0])}, RobotState(start()), c)
    assert isinstance(out.end.attachment, Attachment) and out.end.holding == "cup"
    assert out.duration.tolist() == [0.3, 0.3] and out.success.tolist() == [1.0, 1.0]
    assert torch.equal(out.end.q, start())
    glass = Grasp()(stmt("Grasp"), {"width": T([0.05, 0.05])}, RobotState(start()), ctx(object="wine_glass"))
    assert glass.end.holding == "wine_glass" and glass.duration.tolist() == [0.5, 0.5]
    rel = Release()(stmt("Release"), {}, out.end, c)
    assert rel.end.attachment is None and rel.end.holding is None and rel.duration.tolist() == [0.3, 0.3]
    from spidp.lang.diagnostics import ConfigError
    with pytest.raises(ConfigError):
        Grasp()(stmt("Grasp"), {"width": T([0.05, 0.05])}, RobotState(start()), ctx(object="anvil"))


def test_sleep_duration_and_gradient_and_opaque_step():
    t = T([0.7, 1.5], True)
    out = Sleep()(stmt("sleep"), {"t": t}, RobotState(start()), ctx())
    assert out.duration.tolist() == [0.7, 1.5]
    (g,) = grads(scalar(out), t)
    assert g.tolist() == [1.0, 1.0]
    assert torch.equal(out.end.q, start()) and out.q.shape == (2, 2, 6)
    op = Opaque()(stmt("textmsg"), {}, RobotState(start()), ctx())
    assert op.duration.tolist() == [0.0, 0.0]


def test_task_defaults_are_the_documented_ones():
    assert TASK_DEFAULTS["capture_clearance"] == 0.001 and TASK_DEFAULTS["insert_force_max"] == 45.0
    assert set(TASK_DEFAULTS) >= {"hole_sigma", "place_force_min", "place_force_max", "monte_carlo_samples"}


def test_spiral_time_includes_the_descent_to_the_part_and_stops_at_the_capture_clearance():
    """The judges descend to the part's surface at approach_speed before the spiral, and the peg
    drops once the spiral passes within the capture clearance: a hole 4 mm below the TCP costs
    0.4 s more, and a hole within the clearance of the start is found by the descent alone."""
    tcp = ROBOT.tcp_pose(start())
    p = tcp[0, :3, 3]
    down = tcp[0, :3, 2]                                   # the tool z, into the part

    def search(depth: float, side: float):
        hole = (p + depth * down + torch.tensor([side, 0.0, 0.0], dtype=D)).tolist()
        c = ctx(hole=[{"position": hole, "diameter": 0.010}], peg_diameter=0.008, hole_sigma=1e-6,
                monte_carlo_samples=4)
        return spiral(T([[0.006, 0.006]] * 2), T([15.0, 15.0]), pitch=T([0.001, 0.001]), speed=T([0.01, 0.01]), c=c)
    level, below = search(0.0, 0.003), search(0.004, 0.003)
    assert float(below.duration[0] - level.duration[0]) == pytest.approx(0.004 / 0.01, rel=1e-3)
    near = search(0.004, 0.0005)                            # within the 1 mm radial clearance
    missed = (1 - float(near.success[0])) * (math.pi * 0.006 ** 2 / (0.001 * 0.01) + 0.4)   # the unlikely miss
    assert float(near.duration[0]) == pytest.approx(0.4 + missed, abs=0.005)
    far = (math.pi * (0.003 - 0.001) ** 2) / (0.001 * 0.01)  # the spiral out to 2 mm
    assert float(below.duration[0]) == pytest.approx(0.4 + far, rel=0.05)


def test_a_settled_plan_that_no_free_value_reaches_is_kept(monkeypatch):
    import spidp.shadow.planned as planned
    calls = []
    real = planned.plan
    monkeypatch.setattr(planned, "plan", lambda *a: calls.append(1) or real(*a))
    c, target = ctx(), T(QT)
    outs = [MoveArm()(stmt("MoveArm"), {"target": target}, RobotState(start()), c) for _ in range(4)]
    # fresh, then warm-started twice (the second settles: its last step is round-off), then kept
    assert len(calls) == 3 and all(p.iterations == 1 and p.final_step < planned.SETTLED for p in outs[2].plan)
    assert torch.equal(outs[3].q, outs[2].q) and torch.equal(outs[3].duration, outs[2].duration)
    assert (outs[3].q - outs[1].q).abs().max() < 1e-12       # what planning again moves: round-off
    MoveArm()(stmt("MoveArm"), {"target": target}, RobotState(start(offset=(1e-3, 1e-3))), c)
    MoveArm()(stmt("MoveArm"), {"target": target}, RobotState(start(grad=True)), c)   # a gradient to carry
    MoveArm()(stmt("MoveArm"), {"target": target, "v": T([0.5, 0.5])}, RobotState(start()), c)
    with torch.no_grad():                                     # the written result always plans
        MoveArm()(stmt("MoveArm"), {"target": target}, RobotState(start()), c)
    assert len(calls) == 3 + 3 + 2
