"""Via-points of planned motions: the shadow's via-chain (thinning within a TCP tolerance of the
plan, the largest blends that keep the executed path within it), certified and repaired, run by
the executor exactly as the shadow predicted; the generated block (inserted once, replaced on a
re-run, CRLF kept) and the parts of spidp that must not see the block's calls (parameter
finder, statement refs, executed calls)."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from spidp.plugins import manager as plugins
from spidp.emit import viapoints
from spidp.shadow import viachain
from spidp.emit.blocks import Block, apply_blocks
from spidp.lang.generated import begin_marker, end_marker, generated_spans
from spidp.frontends import urscript
from spidp.params.find import scan_parameters
from spidp.app.job import statement_refs
from spidp.executor import execute
from spidp.planner.certify import certify_path
from spidp.planner.checker import check_trajectory, densify
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, make_pose
from spidp.shadow.program import executed_calls

QA = np.array([2.4208, -1.231, 2.0539, -2.3937, -1.5708, 0.85])
QB = np.array([3.435, -1.231, 2.0539, -2.3937, -1.5708, 1.8642])


@pytest.fixture(scope="module")
def robot():
    return Robot.ur5(elbow_limit=math.pi)


@pytest.fixture(scope="module")
def scene():
    """A wall-like block on a table, between QA and QB (the engine block's box made 2 cm taller: the
    straight move's real links, UR's meshes, pass 0.5 mm above the 12 cm box)."""
    return Scene("wall", [Obstacle("block", "box", make_pose((0.45, 0.0, 0.07)), (0.30, 0.18, 0.14)),
                          Obstacle("table", "box", make_pose((0.675, 0.0, -0.025)), (0.85, 1.2, 0.05))])


def detour(n: int = 32, lift: float = 0.3) -> np.ndarray:
    """A planned-like path from QA to QB that lifts the arm over the block."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    q = QA + s * (QB - QA)
    bump = np.sin(np.pi * s[:, 0])
    q[:, 1] -= lift * bump
    q[:, 2] -= 0.5 * lift * bump
    return q


def parse_vias(body: str) -> tuple[np.ndarray, np.ndarray]:
    rows, radii = [], []
    for line in body.splitlines():
        m = re.fullmatch(r"movej\(\[([^\]]*)\], a=([-\d.]+), v=([-\d.]+), r=([-\d.]+)\)", line)
        assert m, line
        rows.append([float(x) for x in m.group(1).split(",")])
        assert all(len(x.strip().split(".")[1]) == 6 for x in m.group(1).split(","))
        radii.append(float(m.group(4)))
    return np.array(rows), np.array(radii)


def test_the_straight_move_collides_and_the_detour_does_not(robot, scene) -> None:
    assert not check_trajectory(robot, scene, torch.tensor(np.stack([QA, QB]))).collision_free
    assert check_trajectory(robot, scene, torch.tensor(detour())).collision_free


def test_thinning_keeps_ends_and_the_emitted_block_is_collision_free(robot, scene) -> None:
    q = detour()
    vp = viapoints.via_points(robot, scene, q)
    assert vp.kept[0] == 0 and vp.kept[-1] == len(q) - 1
    assert 1 <= len(vp.q) < len(q) - 2          # a detour needs a via-point, far fewer than planned
    assert vp.collision_free and vp.min_distance > viapoints.MARGIN
    body = viapoints.urscript_body(vp, a=1.2, v=0.8)
    vias, radii = parse_vias(body)
    assert np.allclose(vias, vp.q, atol=5e-7) and np.allclose(radii, np.round(vp.radii, 6))
    # the path the block commands (blended, as the controller runs it) is certified clear by the margin
    cert = certify_path(robot, scene, torch.tensor(vp.executed), margin=viapoints.MARGIN)
    assert cert.collision_free and cert.min_clearance == pytest.approx(vp.min_distance)


def test_blend_radii_are_the_largest_that_do_not_overlap_and_the_robot_never_stops(robot, scene) -> None:
    vp = viapoints.via_points(robot, scene, detour())
    points = np.concatenate([QA[None], vp.q, QB[None]])
    tcp = viapoints.tcp_positions(robot)(torch.tensor(points)).numpy()
    chords = np.linalg.norm(tcp[1:] - tcp[:-1], axis=-1)
    assert np.all(vp.radii > 0) and not vp.stops
    assert np.all(vp.radii <= 0.5 * np.minimum(chords[:-1], chords[1:]) + 1e-12)   # blends cannot overlap
    # it passes the via-points without stopping: it never reaches a blended via-point's TCP exactly
    on = viapoints.tcp_positions(robot)(torch.tensor(vp.executed)).numpy()
    for k, r in enumerate(vp.radii):
        assert np.linalg.norm(on - tcp[k + 1], axis=-1).min() > 1e-6


def test_a_contact_of_the_blended_path_is_repaired(robot) -> None:
    # a ball beside the plan where the executed path strays farthest from it, on that side: the
    # executed path passes closer to it than the plan (4 cm off the plan: the exact wrist 3 is nearest there)
    q = detour()
    positions = viapoints.tcp_positions(robot)
    free_space = viapoints.via_points(robot, Scene("empty", []), q, margin=0.0)
    ex = positions(torch.tensor(free_space.executed))
    plan_tcp = viachain.PlanPath(positions, torch.tensor(q)).tcp
    off, seg = viachain.polyline_distance(ex, plan_tcp)
    j = int(off.argmax())
    a, b = plan_tcp[seg[j]], plan_tcp[seg[j] + 1]
    t = float(((ex[j] - a) @ (b - a)) / ((b - a) @ (b - a)).clamp_min(1e-12))
    foot = (a + min(max(t, 0.0), 1.0) * (b - a)).numpy()
    away = (ex[j].numpy() - foot) / float(off[j])
    ball = Scene("ball", [Obstacle("ball", "sphere", make_pose(tuple(foot + 0.04 * away)), (0.01,))])
    plan = certify_path(robot, ball, torch.tensor(q))
    cut = viapoints.via_points(robot, ball, q, margin=0.0)
    assert cut.min_distance < plan.min_clearance - 1e-3
    margin = plan.min_clearance - 2e-4          # the plan keeps it (proven), the rounded corner does not
    vp = viapoints.via_points(robot, ball, q, margin=margin)
    assert vp.halvings > 0 and vp.collision_free and vp.min_distance > margin
    assert vp.max_deviation <= vp.tolerance
    assert vp.duration > cut.duration              # smaller blends there: slower, and predicted so


def run_block(robot, scene, vp, v=1.05, a=1.4):
    """The emitted block and the planned movej after it, run by spidp.executor from QA."""
    body = viapoints.urscript_body(vp, a=a, v=v)
    goal = ", ".join(f"{x:.6f}" for x in QB)
    text = (f"def prog():\n  # >>> spidp:plan:movej[1] (generated; do not edit)\n"
            + "".join(f"  {line}\n" for line in body.splitlines())
            + f"  # <<< spidp:plan:movej[1]\n  movej([{goal}], a={a}, v={v})\nend\n")
    return execute(urscript.parse(text, "block.script"), scene, {}, robot=robot, start_q=tuple(QA))


def test_the_executor_runs_the_block_as_predicted_within_the_tolerance(robot, scene) -> None:
    q = detour()
    vp = viapoints.via_points(robot, scene, q, tolerance=0.003)
    ex = run_block(robot, scene, vp)
    assert ex.success and ex.collision_free
    # the executor's path and time are the ones via_points predicted (the shadow's model of the
    # blends, written independently of the executor's; vias written with 6 decimals)
    assert ex.q.shape == vp.executed[1:].shape and np.abs(ex.q - vp.executed[1:]).max() < 1e-4
    assert ex.cycle_time == pytest.approx(vp.duration, abs=1e-9)
    plan = viapoints.tcp_positions(robot)(torch.tensor(densify(q, 0.005)[0])).numpy()
    assert hausdorff(ex.tcp[:, :3], plan) <= 0.003 + 1e-4
    assert vp.max_deviation <= 0.003


def hausdorff(p: np.ndarray, r: np.ndarray) -> float:
    d = lambda a, b: float(viachain.polyline_distance(torch.tensor(a), torch.tensor(b))[0].max())  # noqa: E731
    return max(d(p, r), d(r, p))


def test_a_larger_tolerance_needs_fewer_via_points_and_is_faster(robot, scene) -> None:
    q = detour()
    vps = [viapoints.via_points(robot, scene, q, tolerance=t) for t in (0.001, 0.003, 0.03)]
    counts = [len(vp.q) for vp in vps]
    assert counts[0] > counts[1] > counts[2] >= 1
    assert vps[0].duration > vps[1].duration > vps[2].duration


def test_a_detour_in_free_space_is_executed_as_planned(robot) -> None:
    # a demonstration-shaped plan where the straight move is clear: the via-points keep its shape
    empty = Scene("empty", [])
    q = detour(lift=0.3)
    vp = viapoints.via_points(robot, empty, q, tolerance=0.003)
    assert len(vp.q) >= 2 and vp.max_deviation <= 0.003
    positions = viapoints.tcp_positions(robot)
    straight = positions(torch.tensor(densify(q[[0, -1]], 0.005)[0])).numpy()
    plan = positions(torch.tensor(densify(q, 0.005)[0])).numpy()
    assert hausdorff(straight, plan) > 0.05          # the straight move would be far off the plan


def test_blend_radii_are_sized_at_the_tcp(robot, scene) -> None:
    flange = viapoints.via_points(robot, scene, detour())
    offset = torch.eye(4, dtype=torch.float64)
    offset[2, 3] = 0.15
    at_tcp = viapoints.via_points(robot, scene, detour(), tcp=offset)
    tcp_robot = robot.with_tcp(offset)
    points = np.concatenate([QA[None], at_tcp.q, QB[None]])
    chords = np.linalg.norm(np.diff(viapoints.tcp_positions(tcp_robot)(torch.tensor(points)).numpy(), axis=0), axis=-1)
    assert np.all(at_tcp.radii <= 0.5 * np.minimum(chords[:-1], chords[1:]) + 1e-12)
    assert not np.array_equal(flange.kept, at_tcp.kept) or not np.allclose(flange.radii, at_tcp.radii)


def test_goal_is_a_via_point_for_a_linear_statement(robot, scene) -> None:
    vp = viapoints.via_points(robot, scene, detour(), include_goal=True)
    assert np.allclose(vp.q[-1], QB) and vp.radii[-1] == 0.0


def test_a_sharp_corner_is_a_stop_with_its_cost_and_the_tolerance_that_avoids_it(robot) -> None:
    # two straight joint moves at a right angle (in joint space): no blend stays within 0.5 mm
    corner = QA + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
    legs = [QA + s * (corner - QA) for s in np.linspace(0, 1, 8)] + \
           [corner + s * (np.array([0.0, -0.5, 0.4, 0.0, 0.0, 0.0])) for s in np.linspace(0, 1, 8)[1:]]
    vp = viapoints.via_points(robot, Scene("empty", []), np.array(legs), tolerance=0.0005)
    assert len(vp.stops) >= 1
    stop = vp.stops[0]
    assert vp.radii[stop["index"]] == 0.0 and stop["cost_s"] > 0.05
    assert stop["needs_tolerance_m"] > 0.0005 and stop["blend_m"] > 0.0


PROGRAM = ("def prog():\n"
           "  movej([3.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)\n"
           "  movej([2.4208, -1.231, 2.0539, -2.3937, -1.5708, 0.85], a=1.2, v=0.8)\n"
           "  movej([3.435, -1.231, 2.0539, -2.3937, -1.5708, 1.8642], a=1.2, v=0.8)\n"
           "end\n")


def _block(robot, scene, v: float = 0.8) -> str:
    return viapoints.urscript_body(viapoints.via_points(robot, scene, detour()), 1.2, v)


def test_block_inserted_once_and_replaced_on_a_rerun(robot, scene) -> None:
    at = PROGRAM.index("movej([3.435")
    body = _block(robot, scene)
    once = apply_blocks(PROGRAM, [Block(viapoints.marker("movej[3]"), body, at)])
    assert once.count(begin_marker("plan:movej[3]")) == 1 and once.count(end_marker("plan:movej[3]")) == 1
    lines = once.splitlines()
    i = lines.index("  " + begin_marker("plan:movej[3]"))
    assert lines[i + 1].startswith("  movej([") and lines[-2].startswith("  movej([3.435")
    assert once.index(begin_marker("plan:movej[3]")) < once.index("movej([3.435")
    # a re-run: the statement moved down by the block; the block is replaced, not added
    at2 = once.index("movej([3.435")
    assert apply_blocks(once, [Block(viapoints.marker("movej[3]"), body, at2)]) == once
    other = viapoints.urscript_body(viapoints.via_points(robot, scene, detour(lift=0.4)), 1.2, 0.9)
    assert other != body
    third = apply_blocks(once, [Block(viapoints.marker("movej[3]"), other, at2)])
    assert third.count(begin_marker("plan:movej[3]")) == 1
    assert third == apply_blocks(PROGRAM, [Block(viapoints.marker("movej[3]"), other, at)])


def test_hand_edited_block_is_still_replaced_and_ignored(robot, scene) -> None:
    at = PROGRAM.index("movej([3.435")
    body = _block(robot, scene)
    once = apply_blocks(PROGRAM, [Block(viapoints.marker("movej[3]"), body, at)])
    edited = once.replace(body.splitlines()[0], "movej([1, 2, 3, 4, 5, 6], a=9, v=9, r=0.5)\n  movej([0, 0, 0, 0, 0, 0])")
    program = urscript.parse(edited, "edited.script")
    assert [p.name for p in scan_parameters(program)] == [p.name for p in scan_parameters(urscript.parse(PROGRAM, "p"))]
    again = apply_blocks(edited, [Block(viapoints.marker("movej[3]"), body, edited.index("movej([3.435"))])
    assert again == once


def test_crlf_files_keep_crlf(robot, scene) -> None:
    crlf = PROGRAM.replace("\n", "\r\n")
    body = _block(robot, scene)
    out = apply_blocks(crlf, [Block(viapoints.marker("movej[3]"), body, crlf.index("movej([3.435"))])
    assert out.count("\n") == out.count("\r\n") == crlf.count("\r\n") + len(body.splitlines()) + 2
    again = apply_blocks(out, [Block(viapoints.marker("movej[3]"), body, out.index("movej([3.435"))])
    assert again == out


def test_parameters_refs_and_executed_calls_ignore_the_block(robot, scene) -> None:
    plain = urscript.parse(PROGRAM, "p.script")
    at = PROGRAM.index("movej([3.435")
    text = apply_blocks(PROGRAM, [Block(viapoints.marker("movej[3]"), _block(robot, scene), at)])
    out = urscript.parse(text, "o.script")
    assert len(generated_spans(text)) == 1
    assert len(list(out.calls())) > len(list(plain.calls()))
    names = lambda prog: [(p.name, p.value) for p in scan_parameters(prog)]  # noqa: E731
    assert names(out) == names(plain)
    assert sorted(statement_refs(out)) == sorted(statement_refs(plain)) == ["movej[1]", "movej[2]", "movej[3]"]
    calls = list(out.calls())
    assert statement_refs(out)["movej[3]"] == [i for i, c in enumerate(calls)
                                               if out.source.snippet(c.span).startswith("movej([3.435")][0]
    executed = [out.source.snippet(c.span)[:12] for _, c in executed_calls(out, plugins.skills())]
    assert executed == [plain.source.snippet(c.span)[:12] for _, c in executed_calls(plain, plugins.skills())]
    assert len(executed) == 3


def test_skillcode_block_holds_via_comments(robot, scene) -> None:
    vp = viapoints.via_points(robot, scene, detour())
    body = viapoints.skillcode_body(vp)
    assert all(re.fullmatch(r"# via joints\((-?\d+\.\d{6}, ){5}-?\d+\.\d{6}\) r=\d+\.\d{6}", line)
               for line in body.splitlines())
    src = "MoveArm(joints(0.1, 0.2, 0.3, 0.4, 0.5, 0.6))\n"
    out = apply_blocks(src, [Block("plan:MoveArm[1]", body, 0)])
    program = plugins.frontend_for("x.spi").parse(out, "x.spi")
    assert [p.name for p in scan_parameters(program)] == \
        [p.name for p in scan_parameters(plugins.frontend_for("x.spi").parse(src, "x.spi"))]


def test_assignment_of_a_skill_call_runs_and_mapped_functions_are_not_inlined() -> None:
    text = ("def prog():\n"
            "  def spiral_search(r, p, s, d):\n"
            "    movel(p[0, 0, 0.1, 0, 0, 0], a=0.5, v=0.1)\n"
            "    return True\n"
            "  end\n"
            "  movej([0, -1.57, 1.57, -1.57, -1.57, 0], a=1.4, v=1.05)\n"
            "  found = spiral_search(0.004, 0.0008, 0.15, 0.003)\n"
            "  x = movej([0, -1.5, 1.5, -1.5, -1.5, 0])\n"
            "  y = sqrt(2)\n"
            "end\n")
    program = urscript.parse(text, "m.script")
    names = [c.name for _, c in executed_calls(program, plugins.skills())]
    assert names == ["movej", "movej"]   # the assigned movej runs; an unmapped user function is not a skill
    mapped = [c.name for _, c in executed_calls(program, plugins.skills(), mapped=frozenset({"spiral_search"}))]
    assert mapped == ["movej", "spiral_search", "movej"]
    inline = ("def prog():\n  def helper():\n    movel(p[0, 0, 0.1, 0, 0, 0])\n  end\n"
              "  helper()\nend\n")
    p2 = urscript.parse(inline, "i.script")
    assert [c.name for _, c in executed_calls(p2, plugins.skills())] == ["movel"]
    assert [c.name for _, c in executed_calls(p2, plugins.skills(), mapped=frozenset({"helper"}))] == ["helper"]
