"""Intended contact is narrow (spidp.executor.intended_contact through check_motions): next to a
grasp, a release or a contact phase only the tool tip and the held object may touch what they
handle, only over the first or last few centimetres of TCP travel and only a little deep; the
arm and the rest of the tool are always checked."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from spidp.executor.intended_contact import CONTACT_TRAVEL, Neighbour, exemptions
from spidp.executor.motions import check_motions
from spidp.executor.paths import CheckSettings
from spidp.frontends import urscript
from spidp.planner.lie import pose_to_vec
from spidp.planner.scene import Obstacle, Scene, make_pose
from spidp.shadow.ikgrad import controller_ik

ONCE = CheckSettings(restart=False)
TASK = {"object": "none"}                          # the gripper holds nothing with a shape of its own


@pytest.fixture(scope="module")
def q1(ball_tool):
    """The joints of the grasp (the tool pointing down), where the programs start."""
    return ball_tool.q


@pytest.fixture(scope="module")
def robot(ball_tool):
    return ball_tool.robot


@pytest.fixture(scope="module")
def grasp(ball_tool):
    return ball_tool.grasp


@pytest.fixture(scope="module")
def table(ball_tool):
    return ball_tool.table


def p(m: np.ndarray, dx=0.0, dy=0.0, dz=0.0) -> str:
    v = pose_to_vec(torch.as_tensor(m)).numpy()
    v[:3] += (dx, dy, dz)
    return "p[" + ", ".join(f"{x:.9f}" for x in v) + "]"


def program(q1, grasp, lift: str, close: bool = True) -> str:
    return ("def pick():\n"
            f"  movej({list(q1)})\n"
            f"  movel({p(grasp, dz=0.05)}, a=1.2, v=0.25)\n"
            f"  movel({p(grasp)}, a=1.2, v=0.05)\n"
            + ("  set_standard_digital_out(0, True)\n" if close else "  sleep(0.5)\n")
            + f"  movel({lift}, a=1.2, v=0.25)\n"
            "end\n")


def check(robot, scene, text, start):
    return check_motions(urscript.parse(text, "pick.script"), robot, scene, TASK, start_q=start, settings=ONCE)


def test_the_approach_and_the_lift_may_touch_the_support_at_the_grasp_only(q1, robot, grasp, table):
    checks = check(robot, Scene("t", [table]), program(q1, grasp, p(grasp, dz=0.05)), q1)
    down, lift = checks[2], checks[3]
    assert down.label == "movel[2]" and down.ok and lift.label == "movel[3]" and lift.ok
    (into,) = down.exempt
    assert into.allowance.obstacle == "table" and into.allowance.parts == ("tool_tip",)
    assert into.why == "into the grasp of set_standard_digital_out[1]" and into.allowance.u_to == 1.0
    assert into.to_m - into.from_m == pytest.approx(CONTACT_TRAVEL, abs=0.003)
    (out,) = lift.exempt
    assert out.why == "out of the grasp of set_standard_digital_out[1]" and out.allowance.u_from == 0.0
    assert "tool_tip may touch table over 0-3" in lift.note


def test_without_a_grasp_touching_the_support_is_a_collision(q1, robot, grasp, table):
    checks = check(robot, Scene("t", [table]), program(q1, grasp, p(grasp, dz=0.05), close=False), q1)
    assert not checks[2].collision_free and checks[2].where[1] == "table" and not checks[2].exempt


def test_a_lift_typed_too_low_drives_the_fingers_into_the_support(q1, robot, grasp, table):
    checks = check(robot, Scene("t", [table]), program(q1, grasp, p(grasp, dz=-0.04)), q1)
    lift = checks[3]
    assert lift.exempt and not lift.collision_free and lift.where[1] == "table"


def test_the_exemption_ends_after_the_first_centimetres(q1, robot, grasp, table):
    checks = check(robot, Scene("t", [table]), program(q1, grasp, p(grasp, dx=0.10)), q1)     # dragged along the table
    lift = checks[3]
    assert lift.exempt and not lift.collision_free and lift.where[1] == "table"
    assert lift.certificate.contact.time_fraction > 0.2                                 # past the first 3 cm


def test_the_arm_is_checked_against_what_the_tip_may_touch(q1, robot, grasp, table):
    flange = grasp[:3, 3] + 0.15 * grasp[:3, 2] * -1.0       # the tool points down: the flange is above the TCP
    beam = Obstacle("table", "box", make_pose(tuple(flange + [0.0, 0.0, 0.10])), size=(0.3, 0.3, 0.02))
    scene = Scene("t", [Obstacle("base", "box", table.pose, size=table.size), beam])
    checks = check(robot, scene, program(q1, grasp, p(grasp, dz=0.05)), q1)
    lift = checks[3]
    assert not lift.collision_free and lift.where[1] == "table" and lift.where[0] != "tool_tip"


def test_the_policy_needs_a_contact_next_to_the_motion(q1, robot, grasp, table):
    q = np.stack([np.asarray(q1), np.asarray(q1)])
    scene = Scene("t", [table])
    assert exemptions(robot, scene, q, None, [Neighbour("motion", "movel[1]")], []) == []
    found = exemptions(robot, scene, q, None, [Neighbour("contact", "spiral_search[1]")], [])
    assert [(e.allowance.obstacle, e.why) for e in found] == [("table", "out of the contact phase spiral_search[1]")]


def test_a_placed_object_may_rest_on_its_support_but_not_be_dragged_through_it(q1, robot, grasp):
    bottom = grasp[2, 3] - 0.10                         # the held cup hangs 10 cm below the TCP
    table = Obstacle("table", "box", make_pose((grasp[0, 3], grasp[1, 3], bottom - 0.0005 - 0.05)),
                     size=(0.6, 0.6, 0.1))              # its top 0.5 mm below the cup's bottom at the placing pose
    task = {"object": "cup", "held_at_start": True}

    up = grasp.copy()
    up[2, 3] += 0.10
    q_up, _ = controller_ik(robot, torch.as_tensor(up)[None], torch.as_tensor(q1, dtype=torch.float64)[None])
    q_up = [float(x) for x in q_up[0]]

    def place(start: str) -> list:
        text = ("def place():\n"
                f"  movej({q_up})\n"
                f"  movel({start}, a=1.2, v=0.25)\n"
                f"  movel({p(grasp)}, a=1.2, v=0.05)\n"
                "  set_standard_digital_out(0, False)\n"
                f"  movel({p(grasp, dz=0.05)}, a=1.2, v=0.25)\n"
                "end\n")
        return check_motions(urscript.parse(text, "place.script"), robot, Scene("t", [table]), task, start_q=q_up,
                             settings=ONCE)

    down = place(p(grasp, dz=0.05))
    assert all(c.ok for c in down), [c.describe() for c in down]
    (rest,) = down[2].exempt
    assert rest.allowance.parts == ("cup",) and rest.why == "into the release of set_standard_digital_out[1]"
    dragged = place(p(grasp, dx=0.10, dz=-0.003))     # the last 10 cm along the table, 3 mm into it
    assert not dragged[2].collision_free and dragged[2].where[1] == "table"


def test_movep_runs_as_a_tcp_line_and_blends_into_the_next(q1, robot, grasp):
    text = ("def process():\n"
            f"  movej({list(q1)})\n"
            f"  movep({p(grasp, dx=0.05)}, a=1.2, v=0.25, r=0.01)\n"
            f"  movep({p(grasp, dx=0.05, dy=0.05)}, a=1.2, v=0.25)\n"
            "end\n")
    checks = check_motions(urscript.parse(text, "p.script"), robot, Scene("t", []), TASK, start_q=q1, settings=ONCE)
    first, second = checks[1], checks[2]
    assert first.kind == second.kind == "linear" and first.label == "movep[1]"
    tcp = robot.tcp_pose(torch.as_tensor(first.q)).numpy()[:, :3, 3]
    assert np.abs(tcp[:, 1] - grasp[1, 3]).max() < 1e-6           # on the line until the blend
    corner = grasp[:3, 3] + [0.05, 0.0, 0.0]
    assert 0.01 <= np.linalg.norm(tcp[-1] - corner) <= 0.01 + 0.25 * 0.008   # cut where the blend starts, r = 1 cm
    assert np.allclose(second.q[0], first.q[-1])
