"""The MuJoCo judge (spidp.executor.mujoco): the model built from the robot, scene and task, the
peg against a hole it is over and one it misses, a carried object driven into a shelf, and the
recordings. Small cases only (a few simulated seconds each); the engine block runs in bench."""
from __future__ import annotations

import builtins
import math

import numpy as np
import pytest
import torch

import mujoco

from spidp.executor import execute
from spidp.executor.backend import WorldBackend
from spidp.executor.contact import World
from spidp.executor.mujoco import MujocoWorld, execute_mujoco
from spidp.executor.mujoco import parts
from spidp.executor.mujoco.config import require_mujoco
from spidp.executor.mujoco.model import arm_chain
from spidp.executor.rtde import read_rtde_csv, write_rtde_csv
from spidp.frontends import skillcode, urscript
from spidp.lang.diagnostics import ConfigError
from spidp.planner.lie import pose_to_vec, vec_to_pose
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, load_scene, make_pose
from spidp.planner.tool import Tool

DOWN = (0.0, math.pi, 0.0)                     # TCP z pointing down (rotation vector)
HOLE = (0.45, 0.0, 0.10)                       # opening of the test hole: the block's top face
ABOVE = (2.9696, -1.8938, 2.1777, -1.8547, -1.5708, 1.3988)   # near the pose above the hole


@pytest.fixture(scope="module")
def peg_robot() -> Robot:
    """UR5 whose TCP is the tip of a peg held 10 cm below the flange."""
    tcp = torch.eye(4, dtype=torch.float64)
    tcp[2, 3] = 0.10
    return Robot.ur5(elbow_limit=math.pi).with_tcp(tcp)


def block_scene() -> tuple[Scene, dict]:
    """A 20 x 20 x 10 cm block on the floor with one 10 mm hole, 5 cm deep; the task holds the
    part still and draws no friction noise, so the geometry alone decides."""
    block = Obstacle("block", "box", make_pose((HOLE[0], HOLE[1], 0.05)), size=(0.2, 0.2, 0.1))
    task = {"hole": [{"name": "h10", "diameter": 0.010, "position": list(HOLE), "depth": 0.05}],
            "hole_sigma": 0.0, "friction_sigma": 0.0}
    return Scene("block", [block]), task


def joints_at(robot: Robot, xyz, seed=ABOVE) -> tuple[float, ...]:
    pose = vec_to_pose(torch.tensor(list(xyz) + list(DOWN), dtype=torch.float64))
    q, ok = robot.inverse_kinematics(pose, torch.tensor(seed, dtype=torch.float64))
    assert bool(ok)
    return tuple(q.tolist())


# ------------------------------------------------------------------------------------ the model
def test_arm_is_the_robot_model(peg_robot):
    """MuJoCo's TCP and collision spheres are where the robot model puts them, at any joints."""
    scene, task = block_scene()
    w = MujocoWorld(peg_robot, ABOVE, scene, task)
    m, d, md = w.m, mujoco.MjData(w.m), w.model
    spheres = np.flatnonzero(md.robot_geoms)
    assert len(spheres) == peg_robot.n_spheres
    rng = np.random.default_rng(1)
    for q in rng.uniform(-math.pi, math.pi, (20, 6)):
        d.qpos[md.qpos] = q
        mujoco.mj_kinematics(m, d)
        qt = torch.as_tensor(q)
        tcp = peg_robot.tcp_pose(qt).numpy()
        assert np.allclose(d.site_xpos[md.tcp_site], tcp[:3, 3], atol=1e-12)
        assert np.allclose(d.site_xmat[md.tcp_site].reshape(3, 3), tcp[:3, :3], atol=1e-12)
        centres, radii = peg_robot.spheres(qt)
        assert np.allclose(d.geom_xpos[spheres], centres.numpy(), atol=1e-12)
        assert np.allclose(m.geom_size[spheres, 0], radii.numpy())
    pre, axes, flange = arm_chain(peg_robot)
    assert len(pre) == 6 and np.allclose(np.linalg.norm(axes, axis=1), 1.0)


def test_tool_is_built_from_its_exact_shapes(peg_robot):
    """A tool on the flange (the shipped 2F-85-sized gripper) becomes its four exact shapes on the
    tool body instead of its covering spheres, at the tool density; an assumed capsule is noted."""
    gripper = Tool.preset("parallel_gripper")
    scene, task = block_scene()
    w = MujocoWorld(peg_robot.with_tool(gripper), ABOVE, scene, dict(task, object="none"))
    tool_geoms = [i for i in range(w.m.ngeom) if w.model.geom_label[i] == "tool"]
    assert len(tool_geoms) == len(gripper.shapes) == 4 and all(w.model.robot_geoms[tool_geoms])
    assert w.m.body_mass[w.model.tool_body] == pytest.approx(0.925, rel=0.01)
    assumed = peg_robot.with_tool(Tool.assumed_capsule(peg_robot.tcp_offset))
    notes = MujocoWorld(assumed, ABOVE, scene, dict(task, object="none")).world.notes
    assert any("assumed capsule" in n for n in notes)


def test_engine_block_is_cut_into_convex_pieces_that_agree_with_its_mesh():
    scene = load_scene("examples/scenes/engine_block.toml")
    block = scene.obstacle("engine_block")
    lo, hi = (np.asarray(b) for b in block.mesh.bounds)
    centre = block.pose_np[:3, 3]
    cuts = [parts.HoleCut(h["name"], h["position"][0] - centre[0], h["position"][1] - centre[1],
                          0.5 * h["diameter"], h["depth"]) for h in scene.meta["task"]["hole"]]
    pieces = parts.holed_box(lo, hi, cuts, 0.0005, 32, "engine_block")
    assert parts.check(block.mesh, pieces, "engine_block") < 0.005
    assert sum(p.volume for p in pieces) == pytest.approx(block.mesh.to_trimesh().volume, rel=2e-3)
    for c in cuts:                                    # the hole's axis is free, its wall is solid
        axis = np.array([[c.x, c.y, z] for z in np.linspace(lo[2], hi[2], 7)])
        wall = axis + np.array([c.radius + 0.001, 0.0, 0.0])
        assert not any(p.contains(axis).any() for p in pieces)
        assert all(any(p.contains(x[None])[0] for p in pieces) for x in wall[1:-1])
    with pytest.raises(ConfigError, match="disagree"):
        parts.check(block.mesh, pieces[:-3], "engine_block")


def test_world_is_a_backend_with_the_executors_draws(peg_robot):
    scene, task = block_scene()
    task.update(position_uncertainty=0.004, uncertainty_axis=[0, 1, 0], friction_sigma=0.05)
    w = MujocoWorld(peg_robot, ABOVE, scene, task, seed=7)
    assert isinstance(w, WorldBackend)
    same = World.sample(task, np.random.default_rng(7))
    assert np.array_equal(w.world.part_shift, same.part_shift) and w.world.friction == same.friction
    block = w.m.body("block").id
    assert np.allclose(w.m.body_pos[block], [HOLE[0], HOLE[1] + same.part_shift[1], 0.05])
    assert np.allclose(w.m.geom_friction[:, 0], same.friction)


def test_without_mujoco_the_entry_point_says_how_to_install(monkeypatch):
    real = builtins.__import__

    def no_mujoco(name, *args, **kwargs):
        if name == "mujoco":
            raise ImportError("No module named 'mujoco'")
        return real(name, *args, **kwargs)
    monkeypatch.setattr(builtins, "__import__", no_mujoco)
    with pytest.raises(ConfigError) as err:
        require_mujoco()
    assert "pip install spidp[sim]" in str(err.value.notes)


# ------------------------------------------------------------------------------------ contact
SEARCH = "SpiralSearch([0.0005, 0.0005], 15.0, pitch=0.0005, speed=0.01)\n"


def test_peg_drops_into_the_hole_it_is_centred_over(peg_robot):
    """An 8 mm peg 2 mm above the centre of a 10 mm hole: it goes in and the insertion reaches
    its depth; the recorded force is the insertion's (no wall contact, so nearly none)."""
    scene, task = block_scene()
    start = joints_at(peg_robot, (HOLE[0], HOLE[1], HOLE[2] + 0.002))
    prog = skillcode.parse(SEARCH + "Insert(0.01, 20.0, speed=0.02)\n")
    ex = execute_mujoco(prog, scene, task, robot=peg_robot, start_q=start)
    assert ex.success and ex.collision_free, ex.events()
    assert ex.statements[0].success and ex.statements[1].success
    tip = ex.tcp[-1, :3]
    assert tip[2] < HOLE[2] - 0.010 + 2e-4                       # 10 mm below the opening (and more)
    assert np.linalg.norm(tip[:2] - HOLE[:2]) < 0.0011            # inside the 1 mm radial clearance


def test_peg_rests_on_the_part_beside_a_hole_it_misses(peg_robot):
    """3 mm off the centre (capture: 1 mm clearance + 0.5 mm chamfer) the peg lands on the top
    face and presses with the commanded force; the small spiral never reaches the hole."""
    scene, task = block_scene()
    start = joints_at(peg_robot, (HOLE[0] + 0.003, HOLE[1], HOLE[2] + 0.002))
    ex = execute_mujoco(skillcode.parse(SEARCH), scene, task, robot=peg_robot, start_q=start)
    assert not ex.success and ex.collision_free
    assert any("pattern finished" in e for e in ex.statements[0].events)
    searching = ex.force[:, 2] > 1.0
    assert abs(ex.tcp[searching, 2].mean() - HOLE[2]) < 2e-4     # on the surface, not in the hole
    assert ex.force[-1, 2] == pytest.approx(15.0, abs=0.5)        # reaction of the 15 N push, upward


def test_arm_driven_into_a_box_makes_a_protective_stop():
    """A joint move whose wrist sweeps through a box: the contact names the link and the box,
    the recording ends on its control cycle and the statement after it never runs; the
    kinematic executor sees the same collision."""
    robot = Robot.ur5(elbow_limit=math.pi)
    home = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
    q_mid = torch.tensor([0.5, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], dtype=torch.float64)
    wall = Obstacle("wall", "box", make_pose(tuple(robot.tcp_pose(q_mid)[:3, 3].tolist())), size=(0.05, 0.05, 0.05))
    scene = Scene("wall", [wall])
    prog = skillcode.parse("MoveArm(joints(1.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0), planned=false)\n"
                           "sleep(1.0)\n")
    ex = execute_mujoco(prog, scene, {"object": "none"}, robot=robot, start_q=home)
    assert not ex.collision_free and not ex.success and len(ex.statements) == 1
    c = ex.first_contact
    assert c.obstacle == "wall" and c.link.startswith("wrist") and -0.005 < c.distance < 0.0
    assert ex.t[-1] == pytest.approx(c.time) == pytest.approx(ex.statements[0].end)
    kin = execute(prog, scene, {"object": "none"}, robot=robot, start_q=home)
    assert kin.first_contact.obstacle == "wall"
    assert abs(kin.first_contact_time - c.time) < 0.05


def test_force_mode_makes_a_motion_into_the_part_press_instead_of_crash(peg_robot):
    """A movel 5 mm into the block's top face: under force_mode (15 N along the tool z) the peg
    stops on the surface and presses with the commanded force; without it, the held peg is
    driven into the part and that is a collision."""
    scene, task = block_scene()
    x, y = HOLE[0] + 0.03, HOLE[1]                       # flat top, away from the hole
    start = joints_at(peg_robot, (x, y, HOLE[2] + 0.002))
    move = f"  movel(p[{x}, {y}, {HOLE[2] - 0.005}, 0.0, 3.14159265, 0.0], a=0.5, v=0.01)\n"
    pressed = urscript.parse("def p():\n  force_mode(tool_pose(), [0, 0, 1, 0, 0, 0], [0.0, 0.0, 15.0, 0.0, 0.0, 0.0], "
                             "2, [0.1, 0.1, 0.02, 0.35, 0.35, 0.35])\n" + move + "  end_force_mode()\nend\n")
    ex = execute_mujoco(pressed, scene, task, robot=peg_robot, start_q=start)
    assert ex.success and ex.collision_free, ex.events()
    assert ex.force[-1, 2] == pytest.approx(15.0, abs=1.0)
    assert ex.tcp[-1, 2] == pytest.approx(HOLE[2], abs=3e-4)
    crash = execute_mujoco(urscript.parse("def p():\n" + move + "end\n"), scene, task, robot=peg_robot, start_q=start)
    assert not crash.collision_free and (crash.first_contact.link, crash.first_contact.obstacle) == ("peg", "block")


# ------------------------------------------------------------------------------------ carrying
TCP = (0.0, 0.0, 0.15, 2.221441, 0.0, -2.221441)     # the L-shaped gripper of bench/experiments/cupboard.py


def cup_program(goal) -> str:
    return (f"set_tcp(pose({', '.join(map(str, TCP))}))\n"
            "Grasp(0.08, force=30)\n"
            f"Transfer(pose({goal[0]}, {goal[1]}, {goal[2]}, 0.0, 3.1416, 0.0), v=0.1)\n")


@pytest.mark.slow
def test_carried_cup_collides_with_the_shelf_it_is_driven_into():
    """From in front of the cupboard, a straight carry that ends with the cup's bottom 3 cm below
    the lower shelf's top: the cup comes down on the shelf just behind its front edge (x 0.47,
    top z 0.28); both judges call it a collision."""
    scene = load_scene("examples/scenes/table_cupboard.toml")
    task = {"object": "cup"}
    robot = Robot.ur5(elbow_limit=math.pi).with_tcp(vec_to_pose(torch.tensor(TCP, dtype=torch.float64)))
    start = joints_at(robot, (0.36, -0.12, 0.42), seed=(1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0))
    prog = skillcode.parse(cup_program((0.55, -0.12, 0.35)))
    ex = execute_mujoco(prog, scene, task, robot=robot, start_q=start)
    assert not ex.collision_free and not ex.success
    c = ex.first_contact
    assert (c.link, c.obstacle) == ("cup", "shelf_lower")
    assert 0.47 < c.detail.position[0] < 0.52 and c.detail.position[2] == pytest.approx(0.28, abs=0.002)
    assert ex.t[-1] == pytest.approx(ex.first_contact_time)         # protective stop: the recording ends
    kin = execute(prog, scene, task, robot=robot, start_q=start)
    assert not kin.collision_free and kin.first_contact.obstacle == "shelf_lower"
    # the same carry 5 cm higher clears the shelf
    high = execute_mujoco(skillcode.parse(cup_program((0.55, -0.12, 0.40))), scene, task, robot=robot,
                          start_q=start)
    assert high.collision_free and high.success, high.events()


def test_cup_is_grasped_carried_and_placed_on_the_shelf(tmp_path):
    """The cup stands on the table; the program picks it up, places it on the lower shelf under
    force control and lets go. It ends up standing where it was put (within 2 mm), and the
    recording round-trips through the RTDE-style CSV."""
    scene = load_scene("examples/scenes/table_cupboard.toml")
    task = {"object": "cup", "object_position": [0.32, -0.45, 0.0]}
    robot = Robot.ur5(elbow_limit=math.pi).with_tcp(vec_to_pose(torch.tensor(TCP, dtype=torch.float64)))
    home = (1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
    start = joints_at(robot, (0.32, -0.45, 0.22), seed=home)
    prog = skillcode.parse(f"set_tcp(pose({', '.join(map(str, TCP))}))\n"
                           "Approach(pose(0.32, -0.45, 0.10, 0.0, 3.1416, 0.0), v=0.1)\n"
                           "Grasp(0.08, force=30)\n"
                           "Depart(pose(0.32, -0.45, 0.25, 0.0, 3.1416, 0.0), v=0.2)\n"
                           "MoveArm(pose(0.36, -0.12, 0.42, 0.0, 3.1416, 0.0), planned=false)\n"
                           "Place(pose(0.55, -0.12, 0.42, 0.0, 3.1416, 0.0), force=8.0, speed=0.05)\n"
                           "Release()\n"
                           "Depart(pose(0.36, -0.12, 0.42, 0.0, 3.1416, 0.0), v=0.1)\n")
    ex = execute_mujoco(prog, scene, task, seed=3, robot=robot, start_q=start)
    assert ex.success, ex.events()
    assert any("grasped the cup" in e for e in ex.statements[2].events)
    placed = ex.world.object_final
    assert np.linalg.norm(placed[:3, 3] - [0.55, -0.12, 0.38]) < 0.002    # rim centre of a cup on the shelf
    assert placed[2, 2] == pytest.approx(-1.0, abs=1e-3)                  # upright (its z points down)
    place = ex.statement == 5
    assert 7.0 < ex.force[place, 2].max() < 25.0                          # the shelf pushed back, in the band
    path = tmp_path / "mujoco.csv"
    write_rtde_csv(path, ex)
    rec = read_rtde_csv(path)
    assert np.array_equal(rec.q, ex.q) and np.array_equal(rec.force, ex.force)
    assert np.array_equal(rec.statement, ex.statement) and rec.eos.sum() == len(set(ex.statement))  # set_tcp: no time
    assert np.allclose(np.diff(rec.timestamp), 0.008)
    tcp = vec_to_pose(torch.as_tensor(rec.tcp))
    assert np.allclose(pose_to_vec(tcp).numpy(), rec.tcp, atol=1e-9)


def test_same_seed_same_run(peg_robot):
    scene, task = block_scene()
    task.update(position_uncertainty=0.002, uncertainty_axis=[1, 0, 0])
    start = joints_at(peg_robot, (HOLE[0], HOLE[1], HOLE[2] + 0.002))
    prog = skillcode.parse(SEARCH)
    a, b = (execute_mujoco(prog, scene, task, seed=5, robot=peg_robot, start_q=start) for _ in range(2))
    assert np.array_equal(a.q, b.q) and np.array_equal(a.force, b.force)
