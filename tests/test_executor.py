"""The stochastic executor (spidp.executor) and its RTDE-style recordings (spidp.rtde)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spidp.executor import ExecutorConfig, execute
from spidp.executor.core import default_robot
from spidp.frontends import skillcode, urscript
from spidp.planner.checker import check_trajectory
from spidp.planner.scene import Obstacle, Scene, make_pose
from spidp.executor.rtde import COLUMNS, RTDE_COLUMNS, read_rtde_csv, write_rtde_csv

DT = 0.008
HOME = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
Q1 = (0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0)          # tool pointing down, TCP at about (-0.51, -0.40, 0.25)


@pytest.fixture(scope="module")
def robot():
    tool = torch.eye(4, dtype=torch.float64)
    tool[2, 3] = 0.15                                  # a 15 cm tool: the wrist stays clear of the part
    return default_robot().with_tcp(tool)


def tcp_of(robot, q) -> np.ndarray:
    return robot.tcp_pose(torch.as_tensor(q, dtype=torch.float64)).numpy()


def pose_text(m: np.ndarray, fn: str = "pose") -> str:
    from spidp.planner.lie import pose_to_vec
    v = pose_to_vec(torch.as_tensor(m)).numpy()
    inner = ", ".join(f"{x:.9f}" for x in v)
    return f"{fn}({inner})" if fn == "pose" else f"p[{inner}]"


def trapezoid(d: float, v: float, a: float) -> float:
    """Hand formula of UR's trapezoid: T = d/v + v/a, or 2 sqrt(d/a) when v is not reached."""
    return d / v + v / a if d >= v * v / a else 2.0 * math.sqrt(d / a)


def cycles(t: float) -> float:
    return math.ceil(t / DT - 1e-9) * DT


def hole_task(center, **extra) -> dict:
    task = {"hole": [{"name": "h", "diameter": 0.010, "position": list(map(float, center)), "depth": 0.05}],
            "hole_sigma": 0.0, "friction_sigma": 0.0, "jam_force_sigma": 0.0}
    task.update(extra)
    return task


# ------------------------------------------------------------------------------------------ motions
def test_movej_movel_follow_ur_timing(robot):
    start = tcp_of(robot, Q1)
    goal = start.copy()
    goal[0, 3] += 0.1                                   # 10 cm straight along x
    prog = urscript.parse(f"""def p():
  movej([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)
  movej([0.5, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)
  movej([0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0], a=1.4, v=0.3)
  movel({pose_text(goal, 'p')}, a=1.2, v=0.25)
  movej([0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0], a=1.4, v=1.05, t=2.0)
  sleep(0.5)
end
""")
    ex = execute(prog, None, {}, seed=0, robot=robot, start_q=HOME)
    assert ex.success
    d = [s.duration for s in ex.statements]
    assert d[1] == pytest.approx(cycles(trapezoid(0.5, 1.05, 1.4)), abs=1e-9)       # triangle: 1.195 s
    assert d[2] == pytest.approx(cycles(trapezoid(0.3708, 0.3, 1.4)), abs=1e-9)     # trapezoid
    assert d[3] == pytest.approx(cycles(trapezoid(0.1, 0.25, 1.2)), abs=1e-9)       # 0.608 s
    assert d[4] == pytest.approx(2.0, abs=1e-9)                                     # t overrides v, a
    assert d[5] == pytest.approx(cycles(0.5), abs=1e-9)
    assert ex.cycle_time == pytest.approx(sum(d))
    # the movel keeps the TCP on the straight line and ends on the target
    seg = ex.statement == 3
    p = ex.tcp[seg, :3]
    off = p - start[:3, 3]
    assert np.abs(off[:, 1:]).max() < 1e-6 and np.all(np.diff(off[:, 0]) >= -1e-9)
    assert np.allclose(p[-1], goal[:3, 3], atol=1e-6)
    # joint speeds never exceed the commanded v (movej v=1.05 rad/s on the leading axis)
    qd = np.abs(np.diff(ex.q[ex.statement == 1], axis=0)).max() / DT
    assert qd <= 1.05 + 1e-6


def test_blend_shortens_and_rounds_the_corner(robot):
    mid = "[0.5, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]"
    end = "[0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0]"
    text = "def p():\n  movej({mid}, a=1.4, v=1.05{r})\n  movej({end}, a=1.4, v=1.05)\nend\n"
    stop = execute(urscript.parse(text.format(mid=mid, end=end, r="")), None, {}, robot=robot, start_q=HOME)
    blend = execute(urscript.parse(text.format(mid=mid, end=end, r=", r=0.05")), None, {}, robot=robot, start_q=HOME)
    assert stop.success and blend.success
    assert blend.cycle_time < stop.cycle_time - 0.1
    corner = tcp_of(robot, [0.5, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])[:3, 3]
    dist = np.linalg.norm(blend.tcp[:, :3] - corner, axis=1)
    assert 0.0 < dist.min() < 0.05                       # passes near, not through, the via-point
    assert np.allclose(blend.q[-1], [0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0], atol=1e-9)
    assert any("blend" in e for s in blend.statements for e in s.events)


def test_generated_via_point_block_is_executed_as_blended_path(robot):
    via = [0.25, -1.4, 1.4, -1.5708, -1.5708, 0.0]
    prog = urscript.parse(f"""def p():
  # >>> spidp:plan:movej[1] (generated; do not edit)
  movej([{', '.join(map(str, via))}], a=1.4, v=1.05, r=0.02)
  # <<< spidp:plan:movej[1]
  movej([0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)
end
""")
    ex = execute(prog, None, {}, robot=robot, start_q=HOME)
    assert [s.line for s in ex.statements] == [3, 5] and ex.success
    corner = tcp_of(robot, via)[:3, 3]
    dist = np.linalg.norm(ex.tcp[:, :3] - corner, axis=1)
    assert dist.min() < 0.02


def test_skillcode_via_comments_and_approach_offset(robot):
    via = [0.25, -1.4, 1.4, -1.5708, -1.5708, 0.0]
    goal = tcp_of(robot, Q1)
    prog = skillcode.parse(f"""# >>> spidp:plan:MoveArm[0] (generated; do not edit)
# via joints({', '.join(map(str, via))}) r=0.02
# <<< spidp:plan:MoveArm[0]
MoveArm(joints(0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0), planned=true)
Approach({pose_text(goal)}, offset=0.05, v=0.1)
""")
    ex = execute(prog, None, {}, robot=robot, start_q=HOME)
    assert ex.success and [s.name for s in ex.statements] == ["via", "MoveArm", "Approach"]
    assert np.linalg.norm(ex.tcp[:, :3] - tcp_of(robot, via)[:3, 3], axis=1).min() < 0.02
    # offset: 5 cm back along the target's tool z (up, for a tool pointing down)
    assert np.allclose(ex.tcp[-1, :3], goal[:3, 3] - 0.05 * goal[:3, 2], atol=1e-6)
    assert ex.statements[2].duration == pytest.approx(cycles(trapezoid(0.05, 0.1, 1.2)), abs=1e-9)


def test_blocked_path_is_a_collision_with_its_time(robot):
    q_mid = [0.5, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
    c = tcp_of(default_robot(), q_mid)[:3, 3]               # the flange: the tool has no spheres
    box = Obstacle("wall", "box", make_pose(tuple(c)), size=(0.05, 0.05, 0.05))
    scene = Scene("test", [box])
    prog = urscript.parse("def p():\n  movej([1.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)\n"
                          "  sleep(1.0)\nend\n")
    ex = execute(prog, scene, {}, robot=robot, start_q=HOME)
    assert not ex.collision_free and not ex.success
    assert ex.first_contact.obstacle == "wall"
    mv = ex.statements[0]
    # the contact comes before the TCP reaches the box centre (half way through the move)
    full = cycles(trapezoid(1.0, 1.05, 1.4))
    assert mv.start < ex.first_contact_time < mv.start + 0.5 * full
    assert len(ex.statements) == 1                         # protective stop: the sleep never runs ...
    assert ex.cycle_time == pytest.approx(ex.first_contact_time, abs=DT) == mv.end   # ... at the contact
    k = int(np.searchsorted(ex.t, ex.first_contact_time))
    before = check_trajectory(robot, scene, ex.q[:max(k - 1, 1)], max_joint_step=0.02)
    after = check_trajectory(robot, scene, ex.q[k:k + 2], max_joint_step=0.02)
    assert before.min_distance > 0.0 >= after.min_distance
    free = execute(prog, Scene("empty", []), {}, robot=robot, start_q=HOME)
    assert free.collision_free and free.success


# ------------------------------------------------------------------------------------------ contact
def search_prog(ext=0.003, force=15.0, pitch=0.0008, speed=0.02, extra=""):
    return skillcode.parse(f"SpiralSearch([{ext}, {ext}], {force}, pitch={pitch}, speed={speed})\n{extra}")


def test_spiral_search_finds_a_hole_inside_its_pattern_and_misses_one_outside(robot):
    c = tcp_of(robot, Q1)[:3, 3]
    inside = execute(search_prog(), None, hole_task(c + [0.0015, 0.001, 0.0]), robot=robot, start_q=Q1)
    assert inside.success
    assert any("dropped" in e for e in inside.statements[0].events)
    assert np.linalg.norm(inside.tcp[-1, :2] - (c[:2] + [0.0015, 0.001])) < 1e-6   # in the hole ...
    assert inside.tcp[-1, 2] == pytest.approx(c[2] - 0.005, abs=1e-6)               # ... sunk capture_depth
    assert inside.force[-2, 2] > 0                                                   # pressed on the part
    outside = execute(search_prog(), None, hole_task(c + [0.006, 0.0, 0.0]), robot=robot, start_q=Q1)
    assert not outside.success and not outside.statements[0].success
    assert any("pattern finished" in e for e in outside.statements[0].events)
    assert outside.cycle_time > inside.cycle_time
    # the whole pattern was swept: the TCP went out to the spiral's radius
    r = np.linalg.norm(outside.tcp[:, :2] - c[:2], axis=1)
    assert 0.0025 < r.max() < 0.0035


def test_spiral_search_is_slower_with_a_smaller_pitch(robot):
    c = tcp_of(robot, Q1)[:3, 3]
    far = hole_task(c + [0.01, 0.0, 0.0])                # not found: the whole pattern is swept
    coarse = execute(search_prog(pitch=0.001), None, far, robot=robot, start_q=Q1)
    fine = execute(search_prog(pitch=0.0005), None, far, robot=robot, start_q=Q1)
    # swept area rate = pitch * speed: half the pitch, about twice the time (pi R^2 / (pitch v))
    assert fine.cycle_time == pytest.approx(2.0 * coarse.cycle_time, rel=0.1)
    assert coarse.cycle_time == pytest.approx(math.pi * 0.003 ** 2 / (0.001 * 0.02), rel=0.1)
    near = hole_task(c + [0.0, 0.0025, 0.0])
    found = [execute(search_prog(pitch=p), None, near, robot=robot, start_q=Q1) for p in (0.001, 0.0005)]
    assert all(f.success for f in found) and found[1].cycle_time > found[0].cycle_time


def test_spiral_search_without_force_never_drops(robot):
    c = tcp_of(robot, Q1)[:3, 3]
    ex = execute(search_prog(force=0.0, ext=0.0015), None, hole_task(c + [0.0005, 0.0, 0.0]), robot=robot, start_q=Q1)
    assert not ex.success


def test_insertion_succeeds_in_band_and_jams_at_too_high_force(robot):
    c = tcp_of(robot, Q1)[:3, 3]
    task = hole_task(c, insert_timeout=2.0)
    ok = execute(search_prog(extra="Insert(0.01, 20, speed=0.01)\n"), None, task, robot=robot, start_q=Q1)
    assert ok.success
    ins = ok.statements[1]
    mu = ok.world.friction                                 # friction_sigma = 0: the mean, 0.3
    v = min(0.01, (20 - mu * 10.0) / 2000.0)               # (F - mu N) / damping, capped at the speed
    assert ins.duration == pytest.approx(0.01 / v, abs=0.1)
    assert ok.tcp[-1, 2] == pytest.approx(c[2] - 0.005 - 0.01, abs=1e-6)
    jam = execute(search_prog(extra="Insert(0.01, 80, speed=0.01)\n"), None, task, robot=robot, start_q=Q1)
    assert not jam.success and any("jammed" in e for e in jam.statements[1].events)
    assert jam.tcp[-1, 2] > c[2] - 0.005 - 0.005                        # stuck near the top of the hole
    weak = execute(search_prog(extra="Insert(0.01, 2.5, speed=0.01)\n"), None, task, robot=robot, start_q=Q1)
    assert not weak.success and any("timeout" in e for e in weak.statements[1].events)
    # without a hole under the peg the insertion pushes on the surface
    miss = execute(skillcode.parse("Insert(0.01, 20, speed=0.01)\n"), None, hole_task(c + [0.02, 0, 0]),
                   robot=robot, start_q=Q1)
    assert not miss.success


def test_placing_stops_at_the_support(robot):
    c = tcp_of(robot, Q1)
    top = c[2, 3] - 0.03
    table = Obstacle("table", "box", make_pose((c[0, 3], c[1, 3], top - 0.05)), size=(0.3, 0.3, 0.1))
    scene = Scene("t", [table])
    above = c.copy()
    above[2, 3] = top + 0.02
    prog = skillcode.parse(f"Place({pose_text(above)}, force=8.0, speed=0.02)\n")
    ex = execute(prog, scene, {}, robot=robot, start_q=Q1)
    assert ex.success and ex.collision_free
    assert top - 8.0 / 20000 - 0.02 * DT - 1e-9 <= ex.tcp[-1, 2] <= top
    assert any("contact after 20" in e for e in ex.statements[0].events)
    assert ex.force[-1, 2] >= 8.0
    fast = execute(skillcode.parse(f"Place({pose_text(above)}, force=24.0, speed=0.1)\n"), scene, {},
                   robot=robot, start_q=Q1)
    assert not fast.success and any("outside the placing band" in e for e in fast.statements[0].events)


def test_urscript_force_mode_and_mapped_spiral_def(robot):
    c = tcp_of(robot, Q1)[:3, 3]
    prog = urscript.parse("""def p():
  def spiral_search(max_radius, pitch, step, depth_gain):
    return False
  end
  force_mode(tool_pose(), [0, 0, 1, 0, 0, 0], [0.0, 0.0, 15.0, 0.0, 0.0, 0.0], 2, [0.1, 0.1, 0.02, 0.3, 0.3, 0.3])
  found = spiral_search(0.003, 0.0008, 0.15, 0.003)
  end_force_mode()
end
""")
    task = hole_task(c + [0.001, 0.0, 0.0], spiral_search="spiral_search")
    ex = execute(prog, None, task, robot=robot, start_q=Q1)
    assert [s.name for s in ex.statements] == ["force_mode", "spiral_search", "end_force_mode"]
    assert ex.success and ex.statements[1].duration > 0
    no_force = urscript.parse(prog.source.text.replace("  force_mode(", "  textmsg(\"x\")\n  #("))
    assert not execute(no_force, None, task, robot=robot, start_q=Q1).success


# ------------------------------------------------------------------------------------------ noise, csv
def test_reproducible_per_seed_and_varies_across_seeds(robot):
    c = tcp_of(robot, Q1)[:3, 3]
    task = hole_task(c, position_uncertainty=0.002, uncertainty_axis=[1.0, 0.0, 0.0], hole_sigma=0.0003,
                     friction_sigma=0.05)
    prog = search_prog(ext=0.0025)
    a = execute(prog, None, task, seed=3, robot=robot, start_q=Q1)
    b = execute(prog, None, task, seed=3, robot=robot, start_q=Q1)
    assert np.array_equal(a.t, b.t) and np.array_equal(a.q, b.q) and np.array_equal(a.force, b.force)
    times = {execute(prog, None, task, seed=s, robot=robot, start_q=Q1).cycle_time for s in range(4)}
    assert len(times) >= 3
    worlds = [execute(skillcode.parse("Release()\n"), None, task, seed=s, robot=robot, start_q=Q1).world for s in range(4)]
    shifts = [w.part_shift[0] for w in worlds]
    assert len(set(shifts)) == 4 and all(abs(x) <= 0.002 for x in shifts)
    assert len({w.friction for w in worlds}) == 4


def test_rtde_csv_has_the_columns_and_round_trips(robot, tmp_path):
    c = tcp_of(robot, Q1)[:3, 3]
    prog = search_prog(extra="Insert(0.005, 20, speed=0.01)\nsleep(0.1)\n")
    ex = execute(prog, None, hole_task(c), robot=robot, start_q=Q1)
    path = tmp_path / "run.csv"
    write_rtde_csv(path, ex)
    header = path.read_text().splitlines()[0].split(",")
    assert header == COLUMNS
    assert header[:19] == RTDE_COLUMNS and "actual_TCP_force_5" in header and "actual_q_0" in header
    rec = read_rtde_csv(path)
    assert np.array_equal(rec.timestamp, ex.t) and np.array_equal(rec.q, ex.q)
    assert np.array_equal(rec.tcp, ex.tcp) and np.array_equal(rec.force, ex.force)
    assert np.array_equal(rec.statement, ex.statement) and np.array_equal(rec.eos, ex.eos)
    assert rec.eos.sum() == len(ex.statements) == 3 and rec.success.all()
    assert list(rec.line[rec.eos]) == [1, 2, 3]
    # a plain ur_rtde recording (no spidp columns) reads too
    plain = tmp_path / "plain.csv"
    lines = path.read_text().splitlines()
    plain.write_text("\n".join(",".join(l.split(",")[:19]) for l in lines) + "\n")
    rec2 = read_rtde_csv(plain)
    assert np.array_equal(rec2.q, ex.q) and (rec2.statement == -1).all()


def test_config_can_turn_off_the_collision_check(robot):
    q_mid = [0.5, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
    box = Obstacle("wall", "box", make_pose(tuple(tcp_of(default_robot(), q_mid)[:3, 3])), size=(0.05, 0.05, 0.05))
    prog = urscript.parse("def p():\n  movej([1.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])\nend\n")
    ex = execute(prog, Scene("t", [box]), {}, robot=robot, start_q=HOME, config=ExecutorConfig(check_collisions=False))
    assert ex.collision_free and ex.success and ex.cycle_time == pytest.approx(cycles(trapezoid(1.0, 1.05, 1.4)))


# ------------------------------------------------------------------------------------------ model limits
def test_time_laws_keep_every_joint_under_the_models_speed_limit(robot):
    slow = robot._copy(max_velocity=torch.full((6,), 0.5, dtype=torch.float64))
    start = tcp_of(robot, Q1)
    goal = start.copy()
    goal[1, 3] += 0.3
    prog = urscript.parse(f"""def p():
  movej([0.5, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)
  movej([0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0], a=1.4, v=1.05, t=0.2)
  movel({pose_text(goal, 'p')}, a=1.2, v=1.0, r=0.05)
  movej([0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)
end
""")
    fast, limited = (execute(prog, None, {}, robot=r, start_q=HOME) for r in (robot, slow))
    assert fast.success and limited.success
    speed = lambda ex: np.abs(np.diff(np.concatenate((np.array(HOME)[None], ex.q)), axis=0)).max(0) / DT  # noqa: E731
    assert speed(fast).max() > 0.9                       # the commanded speeds are above the slow model's limit ...
    assert np.all(speed(limited) <= 0.5 + 1e-9)          # ... which the time laws respect
    assert limited.cycle_time > fast.cycle_time
    assert limited.statements[1].duration >= 0.3708 / 0.5   # t=0.2 s cannot be kept at 0.5 rad/s
    events = [e for s in limited.statements for e in s.events]
    assert any("speed limit" in e for e in events)
    # the paths are the same, only slower: both end where the program says
    assert np.allclose(limited.q[-1], fast.q[-1], atol=1e-9)


def test_the_interpreter_only_talks_to_the_backend_protocol(robot):
    """A world that follows the commands exactly and stands still for everything else gives
    the same joint samples as the kinematic world without a scene."""
    from spidp.executor import ExecutorConfig, WorldBackend, run_program
    from spidp.executor.backend import Collision, Outcome, Samples
    from spidp.executor.kinematic_world import KinematicWorld

    class Follower:
        dt, world = DT, None

        def __init__(self):
            self.qs, self.st, self._q = [], [], np.array(HOME)

        q = property(lambda self: self._q.copy())
        time = property(lambda self: len(self.qs) * DT)
        collision: Collision | None = None

        def set_robot(self, robot):
            pass

        def follow(self, q, statement):
            self.qs += list(q)
            self.st += [statement] * len(q)
            self._q = np.asarray(q[-1]) if len(q) else self._q
            return Outcome(True)

        def hold(self, seconds, statement):
            return self.follow(np.tile(self._q, (math.ceil(seconds / DT - 1e-9), 1)), statement)

        def gripper(self, closed, statement):
            return self.hold(0.5, statement)

        def force_mode(self, mode, statement):
            pass

        spiral_search = insert = place = lambda self, command, statement: Outcome(False, ["not modelled"])

        def samples(self):
            q = np.asarray(self.qs)
            return Samples(DT * np.arange(1, len(q) + 1), q, np.zeros((len(q), 6)), np.zeros((len(q), 6)),
                           np.asarray(self.st))

    prog = urscript.parse(f"""def p():
  movej([0.5, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05, r=0.05)
  movel({pose_text(tcp_of(robot, Q1), 'p')}, a=1.2, v=0.25)
  set_standard_digital_out(0, True)
  sleep(0.2)
end
""")
    follower = Follower()
    assert isinstance(follower, WorldBackend)
    ex, interp = run_program(prog, follower, robot, HOME, {}, config=ExecutorConfig())
    ref = execute(prog, None, {}, robot=robot, start_q=HOME)
    kinematic = KinematicWorld(robot, HOME, None, {})
    assert isinstance(kinematic, WorldBackend)
    assert ex.success and np.array_equal(ex.q, ref.q) and np.array_equal(ex.statement, ref.statement)
    assert [m.kind for m in interp.motions] == ["joint", "linear", "gripper"]
