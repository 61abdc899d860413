"""The two judges and the output check agree on what a collision is: one rule of intended contact
(spidp.executor.intended_contact), met by the kinematic world in whole motions and by MuJoCo
contact by contact. A grasp lets the fingertips touch the support they rest on, in the lift that
follows; without one the same touch is a collision, found when the next statement shows that no
contact follows and logged on the motion that touched; the arm is always checked. The part is
where the run put it in both judges, and the held object is the check's."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from spidp.executor import ExecutorConfig, execute
from spidp.executor.contact import World
from spidp.executor.intended_contact import (CONTACT_DEPTH, COVER, Neighbour, RunRules, held_body, phase_exemptions,
                                             tool_part)
from spidp.executor.motions import check_motions
from spidp.executor.mujoco import MujocoWorld, execute_mujoco
from spidp.executor.paths import CheckSettings
from spidp.frontends import urscript
from spidp.params.find import call_labels
from spidp.planner.lie import pose_to_vec
from spidp.planner.scene import Obstacle, Scene, make_pose

TASK = {"object": "none"}                          # the gripper holds nothing with a shape of its own
JUDGES = {"kinematic": execute, "mujoco": execute_mujoco}


@pytest.fixture(scope="module")
def robot(ball_tool):
    return ball_tool.robot


@pytest.fixture(scope="module")
def grasp(ball_tool):
    return ball_tool.grasp


@pytest.fixture(scope="module")
def up(ball_tool, robot, grasp) -> tuple[float, ...]:
    """The joints 5 cm above the grasp, where the programs start."""
    pose = grasp.copy()
    pose[2, 3] += 0.05
    q, ok = robot.inverse_kinematics(torch.as_tensor(pose), torch.tensor(ball_tool.q, dtype=torch.float64))
    assert bool(ok)
    return tuple(float(x) for x in q)


@pytest.fixture(scope="module")
def scene(ball_tool):
    return Scene("t", [ball_tool.table])


def p(m: np.ndarray, dx=0.0, dy=0.0, dz=0.0) -> str:
    v = pose_to_vec(torch.as_tensor(m)).numpy()
    v[:3] += (dx, dy, dz)
    return "p[" + ", ".join(f"{x:.9f}" for x in v) + "]"


def program(grasp, up, lift: str, between: str = "  set_standard_digital_out(0, True)\n") -> str:
    return ("def pick():\n"
            f"  movej({list(up)})\n"
            f"  movel({p(grasp, dz=0.05)}, a=1.2, v=0.25)\n"
            f"  movel({p(grasp)}, a=1.2, v=0.05)\n"
            + between + f"  movel({lift}, a=1.2, v=0.25)\n"
            "end\n")


def verdicts(robot, scene, up, text: str) -> dict[str, str | None]:
    """Where the output check and each judge stop the program: the label of the first motion the
    check refuses, and of the statement each judge's protective stop ended it in (None: clear)."""
    prog = urscript.parse(text, "pick.script")
    labels = call_labels(prog)
    checks = check_motions(prog, robot, scene, TASK, start_q=up, settings=CheckSettings(restart=False))
    out = {"check": next((c.label for c in checks if c.checked and not c.ok), None)}
    for name, run in JUDGES.items():
        ex = run(prog, scene, TASK, robot=robot, start_q=up, config=ExecutorConfig(stop_on_failure=False))
        stop = next((s for s in ex.statements if any("protective stop" in e for e in s.events)), None)
        assert (stop is None) == (ex.first_contact is None) == ex.success, ex.events()
        out[name] = None if stop is None else labels[stop.index]
    return out


@pytest.mark.parametrize("case, lift, between, stop", [
    ("lift after the grasp", dict(dz=0.05), "  set_standard_digital_out(0, True)\n", None),
    ("no grasp: the touch is a collision", dict(dz=0.05), "  sleep(0.5)\n", "movel[2]"),
    ("the lift typed too low", dict(dz=-0.04), "  set_standard_digital_out(0, True)\n", "movel[3]"),
    ("dragged along the table", dict(dx=0.10), "  set_standard_digital_out(0, True)\n", "movel[3]"),
], ids=["lift-after-grasp", "no-grasp", "lift-too-low", "dragged"])
def test_the_check_and_both_judges_stop_the_same_motion(robot, grasp, up, scene, case, lift, between, stop):
    assert verdicts(robot, scene, up, program(grasp, up, p(grasp, **lift), between)) == \
        {"check": stop, "kinematic": stop, "mujoco": stop}


def test_a_touch_at_the_end_of_the_program_is_a_collision_of_its_last_motion(robot, grasp, up, scene):
    text = ("def down():\n"
            f"  movej({list(up)})\n"
            f"  movel({p(grasp, dz=0.05)}, a=1.2, v=0.25)\n"
            f"  movel({p(grasp)}, a=1.2, v=0.05)\n"
            "end\n")
    assert verdicts(robot, scene, up, text) == {"check": "movel[2]", "kinematic": "movel[2]", "mujoco": "movel[2]"}


def test_run_rules_out_of_a_phase_for_sure_into_one_provisionally(ball_tool, robot, scene):
    lift = np.stack([np.asarray(ball_tool.q), np.asarray(ball_tool.q)])      # at the grasp, the tip resting on the table
    rules = RunRules(scene)
    into = rules.motion(robot, lift, None)                   # after no phase: only "into" ones, provisional
    assert not into.exempt and [e.allowance.obstacle for e in into.provisional] == ["table"]
    assert into.verdict("tool_tip", "table", 1.0, 0.0005) == "provisional"
    grasp_phase = rules.phase("grasp", "Grasp[1]", None)
    assert grasp_phase.verdict("tool_tip", "table", 0.5, 0.05) == "allowed"       # a phase presses as deep as it does
    assert grasp_phase.verdict("wrist_3_link", "table", 0.5, 0.0) == "collision"  # ... the arm never
    out = rules.motion(robot, lift, None)
    assert out.verdict("tool_tip", "table", 0.0, CONTACT_DEPTH + COVER) == "allowed"
    assert out.verdict("tool_tip", "table", 0.0, CONTACT_DEPTH + COVER + 1e-4) == "collision"
    assert out.verdict("tool", "table", 0.0, 0.0) == "collision"
    known = rules.motion(robot, lift, None, into=Neighbour("contact", "Place[1]"))
    assert known.verdict("tool_tip", "table", 1.0, 0.0) == "allowed"               # Place's approach: it follows
    assert tool_part(0.01) == "tool_tip" and tool_part(0.2) == "tool"
    assert {e.allowance.obstacle for e in phase_exemptions(scene, None, "x")} == {"table"}


def test_the_held_object_is_the_checks_where_the_gripper_holds_it():
    cup = held_body("cup")
    grip = np.eye(4)
    grip[:2, 3] = (0.001, -0.002)
    off = held_body("cup", grip)
    assert off is not cup and held_body("cup", np.eye(4)) is cup and held_body("none") is None
    assert torch.allclose(off.centers, cup.centers + torch.tensor([0.001, -0.002, 0.0], dtype=torch.float64))
    assert np.allclose(off.body.shapes[0].pose[:3, 3], cup.body.shapes[0].pose[:3, 3] + [0.001, -0.002, 0.0])


def test_both_judges_have_the_part_where_the_run_put_it(ball_tool, robot):
    block = Obstacle("block", "box", make_pose((0.45, 0.0, 0.05)), size=(0.2, 0.2, 0.1))
    post = Obstacle("post", "box", make_pose((0.0, 0.6, 0.2)), size=(0.05, 0.05, 0.4))
    scene = Scene("b", [block, post])
    task = {"object": "none", "hole": [{"name": "h", "diameter": 0.01, "position": [0.45, 0.0, 0.10], "depth": 0.05}],
            "part_offset": [0.0, 0.03, 0.0], "hole_sigma": 0.0}
    world = World.sample(task, np.random.default_rng(0))
    poses = world.part_poses(scene)
    assert list(poses) == ["block"] and np.allclose(poses["block"][:3, 3], [0.45, 0.03, 0.05])
    mj = MujocoWorld(robot, ball_tool.q, scene, task)
    assert mj.world.parts == ["block"]
    assert np.allclose(mj.d.xpos[mj.m.body("block").id], [0.45, 0.03, 0.05])
    # the tool tip 1 cm beside the block's declared edge (+y) and 5 mm below its top: inside the moved part
    edge = make_pose((0.45, 0.11, 0.145 + 0.0), (0.0, np.pi, 0.0)).numpy()
    text = ("def beside():\n"
            f"  movel({p(edge, dz=0.10)}, a=1.2, v=0.25)\n"
            f"  movel({p(edge)}, a=1.2, v=0.05)\n"
            "end\n")
    prog = urscript.parse(text, "beside.script")
    start = tuple(robot.inverse_kinematics(torch.as_tensor(make_pose((0.45, 0.11, 0.35), (0.0, np.pi, 0.0))),
                                           torch.tensor(ball_tool.q, dtype=torch.float64))[0].tolist())
    nominal = check_motions(prog, robot, scene, dict(task, part_offset=[0.0, 0.0, 0.0]), start_q=start,
                            settings=CheckSettings(restart=False))
    assert all(c.ok for c in nominal)                          # clear of the block where it is declared
    for run in JUDGES.values():
        ex = run(prog, scene, task, robot=robot, start_q=start, config=ExecutorConfig(stop_on_failure=False))
        assert not ex.success and ex.first_contact.obstacle == "block", ex.events()
