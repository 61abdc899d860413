"""The exact bodies decide: the held object as its real shape (a cup placed just above a table is
clear), the arm as UR's meshes; intended contact (``Allowance``) exempts only the named parts,
only over its stretch and only to its depth, and says what it exempted; ``touching`` names the
tool's tip apart from the rest of the tool."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spidp.planner.bodies import TOOL_TIP_DISTANCE, robot_bodies
from spidp.planner.attachments import Attachment
from spidp.planner.certify import Allowance, certify_path, motion_bound, part_bound, touching
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, make_pose, rotvec_to_matrix
from spidp.planner.tool import Tool
from spidp.skills.gripper import OBJECTS

SEED = torch.tensor([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], dtype=torch.float64)
TABLE = Obstacle("table", "box", make_pose((0.55, 0.0, -0.025)), (0.6, 0.8, 0.05))    # top at z = 0


def _robot() -> Robot:
    tcp = torch.eye(4, dtype=torch.float64)
    tcp[2, 3] = 0.15
    return Robot.ur("ur5e", tcp_offset=tcp).with_tool(Tool.preset("parallel_gripper"))


def _down(robot: Robot, xyz, seed=SEED) -> np.ndarray:
    """The joints with the TCP at ``xyz``, its z axis pointing down (the IK solution nearest seed)."""
    pose = np.eye(4)
    pose[:3, :3] = rotvec_to_matrix([math.pi, 0.0, 0.0])
    pose[:3, 3] = xyz
    q, ok = robot.inverse_kinematics(torch.from_numpy(pose), torch.as_tensor(seed, dtype=torch.float64))
    assert bool(ok)
    return q.numpy()


def _placing(robot: Robot, bottom: float, height: float = 0.10, steps: int = 20) -> np.ndarray:
    """A straight-down placing motion (TCP rows) ending with the held object's far end (``height``
    below the TCP) at z = ``bottom``."""
    q = [_down(robot, (0.5, 0.0, bottom + height + 0.06))]
    for z in np.linspace(bottom + height + 0.06, bottom + height, steps)[1:]:
        q.append(_down(robot, (0.5, 0.0, z), seed=q[-1]))
    return np.stack(q)


def test_a_cup_placed_10_mm_above_the_table_is_clear():
    """The cup is a cylinder, not its spheres (which bulge ~2.6 cm past its flat end)."""
    robot, cup = _robot(), OBJECTS["cup"]()
    path = _placing(robot, 0.010)
    cert = certify_path(robot, Scene("t", [TABLE]), path, attachment=cup)
    assert cert.collision_free, cert.describe()
    assert cert.min_clearance == pytest.approx(0.010, abs=1e-3)
    assert (cert.at.link, cert.at.obstacle) == ("cup", "table")
    # the planner's spheres would call it inside the table
    centers, radii = robot.spheres(torch.from_numpy(path[-1:]), cup)
    assert float((centers[0, -len(cup.radii):, 2] - radii[-len(cup.radii):]).min()) < -0.005


def test_standard_objects_are_real_shapes_inside_their_spheres():
    """cup, wine glass (stem + bowl) and peg have exact bodies; the planner's spheres hold them
    (points on their surfaces are inside some sphere), and so do the motion bound's."""
    for name, make in OBJECTS.items():
        obj = make()
        assert obj.body is not None and not obj.body.only_spheres, name
        points, _, _ = obj.body.surface_cover
        c, r = obj.centers.numpy(), obj.radii.numpy()
        outside = (np.linalg.norm(points[:, None] - c[None], axis=-1) - r[None]).min(axis=1)
        assert outside.max() <= 1e-3, (name, outside.max())     # the cover samples (1 mm) lie in the spheres
    kinds = {name: [s.kind for s in make().body.shapes] for name, make in OBJECTS.items()}
    assert kinds == {"cup": ["cylinder"], "wine_glass": ["cylinder", "sphere"], "peg": ["cylinder"]}
    mesh = Attachment.from_mesh("bracket", Attachment.cup().body.mesh())
    assert mesh.body.mesh_geometry is not None and not mesh.body.shapes


def test_the_motion_bound_holds_the_exact_bodies():
    """r_j bounds the distance from axis j of every surface sample of the tool and the held object."""
    robot, cup = _robot(), OBJECTS["cup"]()
    r = motion_bound(robot, cup).numpy()
    bodies = robot_bodies(robot, cup)
    g = torch.Generator().manual_seed(2)
    q = ((torch.rand(30, 6, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi).numpy()
    frames = bodies.frames(q)
    axes = np.einsum("nkij,kj->nki", frames[:, :-1, :3, :3], robot._fused.axes.numpy())
    for part in bodies.parts:
        if part.body is None or part.name.startswith("tool_tip"):
            continue
        points = part.body.surface_cover[0][::7]
        world = np.einsum("nij,kj->nki", bodies.place(part, frames)[:, :3, :3], points) \
            + bodies.place(part, frames)[:, None, :3, 3]
        for j in range(part.frame + 1 if part.frame < 6 else 6):
            lever = world - frames[:, j, None, :3, 3]
            off = np.linalg.norm(lever - (lever * axes[:, j, None]).sum(-1, keepdims=True) * axes[:, j, None], axis=-1)
            assert off.max() <= r[j] + 1e-9, (part.name, j)


def test_each_parts_motion_bound_holds_its_exact_body():
    """part_bound[p, j] bounds the distance from axis j of every surface sample of part p (the
    arm's links by their meshes, the tool, its tip, the held object), is 0 for the joints beyond
    it, and never exceeds the whole robot's r_j."""
    robot, cup = _robot(), OBJECTS["cup"]()
    r, rp = motion_bound(robot, cup).numpy(), part_bound(robot, cup)
    bodies = robot_bodies(robot, cup)
    assert rp.shape == (len(bodies.parts), 6) and bool((rp <= r[None] + 1e-12).all())
    g = torch.Generator().manual_seed(3)
    q = ((torch.rand(30, 6, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi).numpy()
    frames = bodies.frames(q)
    axes = np.einsum("nkij,kj->nki", frames[:, :-1, :3, :3], robot._fused.axes.numpy())
    for p, part in enumerate(bodies.parts):
        assert part.body is not None
        last = min(part.frame, 5)
        assert bool((rp[p, last + 1:] == 0).all()) and rp[p, last] > 0, part.name
        points = part.body.surface_cover[0][::5]
        world = np.einsum("nij,kj->nki", bodies.place(part, frames)[:, :3, :3], points) \
            + bodies.place(part, frames)[:, None, :3, 3]
        for j in range(last + 1):
            lever = world - frames[:, j, None, :3, 3]
            off = np.linalg.norm(lever - (lever * axes[:, j, None]).sum(-1, keepdims=True) * axes[:, j, None], axis=-1)
            assert off.max() <= rp[p, j] + 1e-9, (part.name, j)


def test_an_allowance_lets_the_held_object_rest_on_its_support():
    robot, cup = _robot(), OBJECTS["cup"]()
    path = _placing(robot, -0.0005)           # the cup ends 0.5 mm into the table
    scene = Scene("t", [TABLE])
    plain = certify_path(robot, scene, path, attachment=cup)
    assert not plain.collision_free and plain.contact.link == "cup" and plain.contact.obstacle == "table"
    rest = Allowance("table", ("cup",), 0.8, 1.0, 0.002)
    cert = certify_path(robot, scene, path, attachment=cup, allowances=[rest])
    assert cert.collision_free, cert.describe()
    (ex,) = cert.exemptions
    assert ex.needed and ex.parts == ("cup",) and ex.allowance is rest
    assert 0.0005 - 1e-6 <= ex.deepest <= 0.0005 + 0.0011 + 0.001   # within the cup's 1 mm cover and the tolerance
    assert ex.at.link == "cup" and ex.at.time_fraction >= 0.8
    assert "cup" in ex.describe() and "2.0 mm allowed" in ex.describe()
    assert cert.min_clearance > 0.0                              # of the pairs checked as usual
    # too shallow: the contact names the allowance
    shallow = certify_path(robot, scene, path, attachment=cup, allowances=[Allowance("table", ("cup",), 0.8, 1.0, 0.0001)])
    assert not shallow.collision_free and shallow.contact.allowed == pytest.approx(0.0001)
    assert "into table" in shallow.describe() and "0.1 mm allowed there" in shallow.describe()
    # too late: the cup touches before the stretch begins
    late = certify_path(robot, scene, path, attachment=cup, allowances=[Allowance("table", ("cup",), 0.999, 1.0, 0.002)])
    assert not late.collision_free and late.contact.allowed is None and late.contact.time_fraction < 0.999
    # not needed: the cup stays 1 cm above
    clear = certify_path(robot, scene, _placing(robot, 0.01), attachment=cup, allowances=[rest])
    assert clear.collision_free and not clear.exemptions[0].needed and "not needed" in clear.exemptions[0].describe()


def test_an_allowance_exempts_only_the_tip_and_never_the_arm_or_the_tool_body():
    robot = _robot()
    scene = Scene("t", [TABLE])
    with pytest.raises(ValueError, match="always checked"):
        Allowance("table", ("tool",), 0.0, 1.0, 0.01)
    with pytest.raises(ValueError, match="always checked"):
        certify_path(robot, scene, _placing(robot, 0.0, height=0.0), allowances=[Allowance("table", ("wrist_3_link",), 0, 1, 0.01)])
    with pytest.raises(ValueError, match="no such obstacle"):
        certify_path(robot, scene, _placing(robot, 0.0, height=0.0), allowances=[Allowance("vise", ("tool_tip",), 0, 1, 0.01)])
    # a grasp: the part between the open fingers, 1 mm into each inner face (42.5 mm off the TCP,
    # within TOOL_TIP_DISTANCE of it): the tip may touch the part 2 mm deep ...
    q = _down(robot, (0.5, 0.0, 0.15))
    tcp = robot.tcp_pose(torch.from_numpy(q)).numpy()
    path = np.stack([q, q])

    def part(height: float) -> Scene:
        return Scene("p", [Obstacle("part", "box", make_pose(tuple(tcp[:3, 3]), tcp[:3, :3]), (0.087, 0.02, height))])

    grasp = Allowance("part", ("tool_tip",), 0.0, 1.0, 0.002)
    plain = certify_path(robot, part(0.04), path)
    assert not plain.collision_free and plain.contact.link == "tool_tip" or plain.contact.link == "tool"
    ok = certify_path(robot, part(0.04), path, allowances=[grasp])
    assert ok.collision_free, ok.describe()
    assert ok.exemptions[0].needed and 0.001 - 1e-6 <= ok.exemptions[0].deepest <= 0.001 + 0.0021
    # ... but a part reaching up to the gripper's body (52 mm above the TCP) is in the tool
    bad = certify_path(robot, part(0.16), path, allowances=[grasp])
    assert not bad.collision_free and bad.contact.link == "tool" and bad.contact.allowed is None
    assert bad.describe().startswith("tool touches part")


def test_touching_names_the_tip_and_the_rest_of_the_tool():
    robot = _robot()
    q = _down(robot, (0.5, 0.0, 0.15))
    tcp = robot.tcp_pose(torch.from_numpy(q)).numpy()
    # a part between the open fingers, 0.5 mm from each inner face (42.5 mm off the TCP)
    part = Obstacle("part", "box", make_pose(tuple(tcp[:3, 3]), tcp[:3, :3]), (0.084, 0.02, 0.03))
    found = touching(robot, Scene("p", [part, TABLE]), q, gap=0.002)
    assert [(p, o) for p, o, _ in found] == [("tool_tip", "part")]
    assert 0.0005 - 0.0011 <= found[0][2] <= 0.0005 + 1e-9
    # the fingertips' bottoms (13 mm past the TCP) 0.5 mm above the table: their outer halves are
    # more than TOOL_TIP_DISTANCE from the TCP, so the rest of the tool touches too
    low = _placing(robot, 0.0005, height=0.013)[-1]
    names = {(p, o) for p, o, _ in touching(robot, Scene("t", [TABLE]), low, gap=0.002)}
    assert names == {("tool_tip", "table"), ("tool", "table")}
    assert touching(robot, Scene("t", [TABLE]), low, gap=0.0) == []
    assert TOOL_TIP_DISTANCE == 0.05
