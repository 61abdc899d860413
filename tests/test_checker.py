"""Exact checker: hand-computed distances, mesh vs analytic box, and trajectories through/around a wall."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from spidp.planner.checker import (box_distance, check_trajectory, cylinder_distance, densify,
                                   mesh_distance, obstacle_distance, sphere_distance)
from spidp.planner.scene import Obstacle, Scene, load_scene, make_pose, rotvec_to_matrix

SCENES = Path(__file__).resolve().parents[1] / "examples" / "scenes"


class YawLiftArm:
    """Test robot: joint 0 turns a horizontal arm about z, joint 1 lifts it (prismatic).
    Spheres (r = 0.05) at 0.4 m and 0.6 m along the arm at height 0.3 + q1, plus a base sphere."""

    dof = 2
    lower = torch.tensor([-math.pi, -0.2], dtype=torch.float64)
    upper = torch.tensor([math.pi, 0.6], dtype=torch.float64)
    n_spheres = 3
    sphere_link_names = ["base", "arm", "arm"]

    def spheres(self, q, attachment=None):
        q = torch.as_tensor(q, dtype=torch.float64)
        yaw, lift = q[..., 0], q[..., 1]
        rho = torch.tensor([0.4, 0.6], dtype=torch.float64)
        arm = torch.stack([rho * torch.cos(yaw)[..., None], rho * torch.sin(yaw)[..., None],
                           (0.3 + lift)[..., None].expand(*lift.shape, 2)], -1)
        base = torch.tensor([0.0, 0.0, 0.05], dtype=torch.float64).expand(*q.shape[:-1], 1, 3)
        return torch.cat([base, arm], -2), torch.full((3,), 0.05, dtype=torch.float64)


WALL = Obstacle("wall", "box", make_pose((0.5, 0.0, 0.3)), (0.4, 0.02, 0.4))   # top at z = 0.5
FLOOR = Obstacle("floor", "plane", make_pose((0, 0, 0)))


def test_primitive_distances_by_hand():
    p = np.array([[1.0, 0, 0], [1.0, 1.0, 1.0], [0.1, 0, 0], [0, 0, 0]])
    assert np.allclose(box_distance(p, (1, 1, 1)), [0.5, math.sqrt(3) * 0.5, -0.4, -0.5])
    assert np.allclose(sphere_distance(p, 0.5), [0.5, math.sqrt(3) - 0.5, -0.4, -0.5])
    q = np.array([[0.3, 0, 0], [0, 0, 0.5], [0.3, 0, 0.5], [0.05, 0, 0], [0, 0.4, 0.0]])
    assert np.allclose(cylinder_distance(q, 0.1, 0.6), [0.2, 0.2, math.hypot(0.2, 0.2), -0.05, 0.3])
    tilted = Obstacle("p", "plane", make_pose((0, 0, 1.0), rotvec_to_matrix([math.pi / 2, 0, 0])))
    assert np.allclose(obstacle_distance(tilted, np.array([[0, -2.0, 5.0], [0, 1.0, 0]])), [2.0, -1.0])
    shifted = Obstacle("b", "box", make_pose((1, 2, 3), rotvec_to_matrix([0, 0, math.pi / 2])), (2, 1, 1))
    assert np.allclose(obstacle_distance(shifted, np.array([[1, 4, 3], [2, 2, 3]])), [1.0, 0.5])


def test_mesh_distance_equals_analytic_box():
    rot = rotvec_to_matrix([0.3, -0.7, 0.2])
    mesh = trimesh.creation.box([0.3, 0.2, 0.1])
    pose = make_pose((0.1, -0.2, 0.4), rot)
    as_mesh = Obstacle("m", "mesh", pose, mesh=mesh)
    as_box = Obstacle("b", "box", pose, (0.3, 0.2, 0.1))
    p = np.random.default_rng(0).normal([0.1, -0.2, 0.4], 0.15, size=(2000, 3))
    assert np.allclose(obstacle_distance(as_mesh, p), obstacle_distance(as_box, p), atol=1e-9)
    assert (obstacle_distance(as_mesh, p) < 0).sum() > 50
    unsigned = mesh_distance(p, mesh, signed=False)
    assert np.all(unsigned >= 0)


def test_densify_respects_the_joint_step():
    q = np.array([[0.0, 0.0], [0.1, -0.05], [0.1, -0.05], [0.35, 0.0]])
    dense, where = densify(q, 0.01)
    assert np.abs(np.diff(dense, axis=0)).max() <= 0.01 + 1e-12
    assert np.allclose(dense[0], q[0]) and np.allclose(dense[-1], q[-1]) and where[-1] == 3


def test_trajectory_through_the_wall_is_flagged_at_the_right_time():
    scene = Scene("wall", [WALL, FLOOR])
    q = np.array([[-0.5, 0.0], [0.5, 0.0]])
    result = check_trajectory(YawLiftArm(), scene, q, max_joint_step=0.0005)
    assert not result.collision_free and result.ignored_spheres == [0]
    contact = result.first_contact
    # the inner sphere (rho 0.4) touches the wall face y = -0.01 first: 0.4 sin(yaw) = -0.06
    yaw = math.asin(-0.06 / 0.4)
    assert contact.time_fraction == pytest.approx((yaw + 0.5) / 1.0, abs=0.001)
    assert (contact.link, contact.obstacle, contact.segment) == ("arm", "wall", 0)
    assert contact.penetration == pytest.approx(0.0, abs=0.001)
    # deepest: the outer sphere, centred in the wall at yaw 0 (0.01 + 0.05 inside)
    assert result.min_distance == pytest.approx(-0.06, abs=1e-6)


def test_trajectory_around_the_wall_is_clean():
    scene = Scene("wall", [WALL, FLOOR])
    q = np.array([[-0.5, 0.0], [-0.5, 0.4], [0.5, 0.4], [0.5, 0.0]])
    result = check_trajectory(YawLiftArm(), scene, q)
    side = 0.4 * math.sin(0.5) - 0.01 - 0.05
    assert result.collision_free and result.first_contact is None
    assert result.min_distance == pytest.approx(side, abs=1e-9)
    assert result.per_waypoint[0] == pytest.approx(side, abs=1e-9)
    assert result.per_segment[1] == pytest.approx(0.7 - 0.5 - 0.05, abs=1e-9)   # over the top
    assert not check_trajectory(YawLiftArm(), scene, q, margin=0.2).collision_free


def test_base_spheres_count_when_asked():
    scene = Scene("floor", [FLOOR])
    result = check_trajectory(YawLiftArm(), scene, np.zeros((2, 2)), ignore_base=False)
    assert result.first_contact.link == "base" and result.first_contact.time_fraction == 0.0
    assert result.min_distance == pytest.approx(0.0)


def test_movable_obstacle_pose_override():
    scene = Scene("wall", [Obstacle("wall", "box", WALL.pose, WALL.size, movable=True)])
    q = np.array([[-0.5, 0.0], [0.5, 0.0]])
    lifted = make_pose((0.5, 0.0, 1.0))
    assert check_trajectory(YawLiftArm(), scene, q, obstacle_poses={"wall": lifted}).collision_free


def test_ur5_meshes_lie_between_the_sdf_of_their_spheres_and_its_bloat():
    """The UR5 is measured as its collision meshes: never nearer than its covering spheres (which
    hold them; the planner's SDF of the spheres, to the grid's accuracy) and never more than the
    spheres' bloat (docs/robot-model.md: <= 34.4 mm for the UR5) farther."""
    from spidp.planner.robot import Robot
    from spidp.planner.sdf import SDF

    robot = Robot.ur5()
    scene = load_scene(SCENES / "table_cupboard.toml")
    q = torch.tensor([[0.0, -1.2, 1.0, -1.4, -1.57, 0.0], [0.4, -1.0, 1.3, -1.8, -1.57, 0.3]],
                     dtype=torch.float64)
    result = check_trajectory(robot, scene, q)
    sdf = SDF.build(scene, resolution=0.02, use_cache=False)
    centers, radii = robot.spheres(q)
    d, _ = sdf.query(centers)
    d = d - radii
    d[:, result.ignored_spheres] = math.inf
    spheres = d.min(dim=1).values.numpy()
    assert np.all(result.per_waypoint >= spheres - 0.01)
    assert np.all(result.per_waypoint <= spheres + 0.0344 + 0.01)


def test_broad_phase_culling_keeps_the_checker_exact():
    """The spheres' broad phase (FCL only for pairs that could be the minimum) changes nothing: per
    configuration the least clearance and its (part, obstacle) equal a brute-force pass of FCL
    over every part (UR's meshes, built directly: fcl_reference) and every obstacle."""
    from spidp.planner.checker import Clearance
    from spidp.planner.fcl_reference import FclRobot
    from spidp.planner.robot import Robot

    robot = Robot.ur5()
    scene = load_scene(SCENES / "engine_block.toml")
    g = torch.Generator().manual_seed(3)
    lo = torch.tensor([-math.pi, -2.6, -2.6, -math.pi, -math.pi, -math.pi], dtype=torch.float64)
    hi = torch.tensor([math.pi, -0.5, 2.6, math.pi, math.pi, math.pi], dtype=torch.float64)
    q = lo + torch.rand(40, 6, generator=g, dtype=torch.float64) * (hi - lo)
    above = torch.eye(4, dtype=torch.float64)                           # tool down, 4 cm above the block
    above[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    above[:3, 3] = torch.tensor([0.45, 0.05, 0.16], dtype=torch.float64)
    q_above, ok = robot.inverse_kinematics(above, torch.tensor([3.0, -1.4, 2.2, -2.3, -1.57, -1.7], dtype=torch.float64))
    assert ok
    q[::2] = q_above + 0.05 * torch.randn(20, 6, generator=g, dtype=torch.float64)
    clearance = Clearance(robot, scene)
    best, part, which = clearance(q.numpy())
    rows = FclRobot(robot).pair_distances(q.numpy(), scene.obstacles)
    near_engine = 0
    for b, p, k, row in zip(best, part, which, rows):
        key = min(row, key=row.get)
        if row[key] == -math.inf:          # FCL finds a collision: ours is in overlap too
            assert b <= 0
            continue
        assert b == pytest.approx(row[key], abs=1e-9)
        assert (clearance.link(p), scene.obstacles[k].name) == key
        near_engine += key[1] == "engine_block"
    assert near_engine >= 5


def test_mesh_sign_only_tested_inside_the_bounding_box():
    mesh = trimesh.creation.annulus(r_min=0.03, r_max=0.08, height=0.05)
    rng = np.random.default_rng(4)
    p = rng.uniform(-0.12, 0.12, size=(3000, 3))
    from spidp.planner.checker import triangle_distance, winding_number
    tri = np.asarray(mesh.triangles)
    brute = np.where(winding_number(p, tri) > 0.5, -1.0, 1.0) * triangle_distance(p, tri)
    got = mesh_distance(p, mesh)
    assert np.allclose(got, brute, rtol=0, atol=1e-12) and (got < 0).sum() > 100


def test_sample_tree_bound_equals_brute_force():
    """The branch and bound over the sample tree returns exactly the minimum over all samples of
    distance - cover (when below tau), for a box tool against every obstacle type."""
    from spidp.planner.checker import SampleTree, local_distance
    from spidp.planner.spheres import box_surface_cover

    points, cover = box_surface_cover((0.08, 0.05, 0.1), 0.004)
    tree = SampleTree.build(points, cover)
    assert sorted(map(tuple, tree.points)) == sorted(map(tuple, points))
    rng = np.random.default_rng(1)
    rot = np.stack([rotvec_to_matrix(v) for v in rng.normal(0, 2, (30, 3))])
    trans = rng.uniform(-0.15, 0.15, (30, 3))
    mesh = Obstacle("m", "mesh", make_pose((0, 0, 0)), mesh=trimesh.creation.annulus(0.02, 0.06, 0.04))
    for o in [Obstacle("b", "box", make_pose((0, 0, 0)), (0.1, 0.04, 0.06)),
              Obstacle("c", "cylinder", make_pose((0, 0, 0)), (0.03, 0.1)),
              Obstacle("s", "sphere", make_pose((0, 0, 0)), (0.04,)), FLOOR, mesh]:
        got = tree.lower_bound(lambda x: local_distance(o, x), rot, trans, np.full(30, np.inf))
        world = np.einsum("nij,kj->nki", rot, points) + trans[:, None]
        brute = (local_distance(o, world.reshape(-1, 3)).reshape(30, -1) - cover).min(1)
        assert np.allclose(got, brute, rtol=0, atol=1e-12)
        tau = np.median(brute)        # below tau exact, above it inf or >= tau
        cut = tree.lower_bound(lambda x: local_distance(o, x), rot, trans, np.full(30, tau))
        assert np.allclose(cut[brute < tau], brute[brute < tau], rtol=0, atol=1e-12)
        assert np.all(cut[brute >= tau] >= tau)


class FramedYawLiftArm(YawLiftArm):
    """YawLiftArm with frames (the checker places exact bodies on them; this arm has none)."""

    def fk(self, q):
        return torch.eye(4, dtype=torch.float64).expand(*q.shape[:-1], self.dof + 1, 4, 4)


def test_batched_evaluation_equals_one_configuration_at_a_time():
    """A part that is its spheres against a mesh obstacle (point-triangle distances) and against
    primitives: evaluating many configurations at once gives, row by row, what each one alone
    gives, and that equals the spheres' brute-force distance."""
    from spidp.planner.checker import Clearance
    block = Obstacle("block", "mesh", make_pose((0.5, 0.1, 0.35)), mesh=trimesh.creation.box((0.2, 0.2, 0.1)))
    scene = Scene("mixed", [block, WALL, FLOOR])
    robot = FramedYawLiftArm()
    q = np.random.default_rng(5).uniform([-0.6, -0.2], [0.8, 0.3], size=(40, 2))
    clearance = Clearance(robot, scene)
    best, part, which = clearance(q)
    for i, qi in enumerate(q):
        one = clearance(qi[None])
        assert (best[i], part[i], which[i]) == (one[0][0], one[1][0], one[2][0])
        centers, radii = robot.spheres(torch.as_tensor(qi))
        arm = centers.numpy()[1:]
        brute = min(float((obstacle_distance(o, arm, o.pose_np) - radii.numpy()[1:]).min()) for o in scene.obstacles)
        assert best[i] == pytest.approx(brute, abs=1e-12)
    assert (which == 0).sum() >= 5 and (which == 1).sum() >= 5
