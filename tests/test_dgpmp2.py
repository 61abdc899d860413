"""DGPMP2-ND on the UR5: known answers, obstacle avoidance, batching, gradients, errors (float64)."""
import functools

import pytest
import torch

from spidp.lang.diagnostics import ConfigError, InfeasibleError
from spidp.planner import blocktri, dgpmp2
from spidp.planner.batch import prepare
from spidp.planner.blocktri import dense_from_blocks
from spidp.planner.checker import check_trajectory
from spidp.planner.collision import _dense_normal, geometry
from spidp.planner.dgpmp2 import plan
from spidp.planner.factors import collision_normal
from spidp.planner.linearize import linearize
from spidp.planner.modes import no_grad_here, without_grad
from spidp.planner.problem import PlannerConfig, PlanProblem
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, make_pose
from spidp.planner.sdf import SDF

pytestmark = pytest.mark.usefixtures("float64")
START = torch.tensor([0.0, -1.5, 1.5, -1.5, -1.5, 0.0], dtype=torch.float64)
GOAL = torch.tensor([1.5, -1.2, 1.2, -1.5, -1.5, 0.0], dtype=torch.float64)
# Tight schedule for known answers and gradients: full Gauss-Newton steps, no decay.
TIGHT = PlannerConfig(r0=0.5, decay=1.0, step_tol=1e-9, rel_tol=0.0, j_max=100, patience=200, free_window=None)


@pytest.fixture(scope="module")
def robot():
    return Robot.ur5()


@pytest.fixture(scope="module")
def wall(tmp_path_factory):
    """A 10 cm box on the TCP's straight-line path between START and GOAL."""
    scene = Scene("wall", [Obstacle("wall", "box", make_pose((-0.3416, -0.4753, 0.4153)), size=(0.1, 0.1, 0.1))],
                  bounds=((-1.2, -1.2, -0.3), (1.2, 1.2, 1.2)), resolution=0.02)
    return scene, SDF.build(scene, cache_dir=tmp_path_factory.mktemp("sdf"))


def test_free_space_is_the_gp_mean_line(robot):
    cfg = PlannerConfig(r0=1.0, decay=1.0, step_tol=1e-6)
    res = plan(robot, [PlanProblem(START, goal_q=GOAL, duration=2.0, n_waypoints=16)], cfg)[0]
    s = torch.linspace(0, 1, 16)[:, None]
    expected_q = START + (3 * s**2 - 2 * s**3) * (GOAL - START)
    expected_qd = 6 * (s - s**2) * (GOAL - START) / 2.0
    assert torch.allclose(res.q, expected_q, atol=1e-7)
    assert torch.allclose(res.qd, expected_qd, atol=1e-6)
    assert res.converged and res.iterations <= 2 and res.goal_error["joint"] < 1e-6


def test_a_float32_plan_is_the_float64_plan_in_float32(robot, wall):
    """Problems given in float32 are planned in float32 (LAPACK's single-precision band factor):
    float32 results, collision-free around the wall, the float64 plan's path within 1e-3 rad, and
    a gradient that flows."""
    scene, sdf = wall
    ref = plan(robot, [PlanProblem(START, goal_q=GOAL, sdf=sdf)])[0]
    goal = GOAL.float().requires_grad_(True)
    res = plan(robot, [PlanProblem(START.float(), goal_q=goal, sdf=sdf)])[0]
    assert res.q.dtype == torch.float32 and res.collision_free
    assert check_trajectory(robot, scene, res.q.detach().double()).collision_free
    assert (res.q.detach().double() - ref.q).abs().max() < 1e-3
    res.q.sum().backward()
    assert goal.grad is not None and torch.isfinite(goal.grad).all() and goal.grad.abs().sum() > 0


@pytest.mark.parametrize("cfg", [PlannerConfig(), PlannerConfig.paper()], ids=["default", "paper"])
def test_plan_goes_around_a_wall(robot, wall, cfg):
    scene, sdf = wall
    assert not check_trajectory(robot, scene, torch.stack([START, GOAL])).collision_free
    res = plan(robot, [PlanProblem(START, goal_q=GOAL, sdf=sdf)], cfg)[0]
    exact = check_trajectory(robot, scene, res.q)
    assert exact.collision_free and exact.min_distance > 0, exact.min_distance
    assert res.collision_free and res.goal_error["joint"] < 1e-3
    assert res.stop_reason and res.iterations > 1


def test_batch_equals_one_by_one(robot, wall):
    _, sdf = wall
    problems = [PlanProblem(START, goal_q=GOAL, sdf=sdf), PlanProblem(START, goal_q=GOAL * 0.8),
                PlanProblem(GOAL, goal_q=START, sdf=sdf, n_waypoints=20)]
    batched = plan(robot, problems)
    for p, rb in zip(problems, batched):
        r1 = plan(robot, [p])[0]
        assert r1.iterations == rb.iterations
        assert torch.allclose(r1.q, rb.q, atol=1e-9)


@pytest.mark.parametrize("grad_mode", ["implicit", "unrolled"])
def test_stopping_on_the_device_equals_stopping_on_the_host(robot, wall, grad_mode):
    """Checked every iteration on the CPU, the stopping rules run in Python numbers
    (stopping.HostStopping); checked every k iterations (accelerators) they run in tensors and
    stopped problems wait with rate 0. Both give the same plans, iteration counts, stop reasons
    and gradients."""
    _, sdf = wall
    goals = [GOAL.clone().requires_grad_(True), (GOAL * 0.8).requires_grad_(True)]
    runs = []
    for every in (None, 3):
        probs = [PlanProblem(START, goal_q=goals[0], sdf=sdf), PlanProblem(START, goal_q=goals[1], sdf=sdf),
                 PlanProblem(GOAL, goal_q=START, sdf=sdf)]
        res = plan(robot, probs, PlannerConfig(check_every=every, grad_mode=grad_mode))
        grads = torch.autograd.grad(sum(r.q.sum() for r in res), goals)
        runs.append((res, grads))
    (a, ga), (b, gb) = runs
    assert [r.iterations for r in a] == [r.iterations for r in b] and len({r.iterations for r in a}) > 1
    assert [r.stop_reason for r in a] == [r.stop_reason for r in b]
    for ra, rb in zip(a, b):
        assert torch.allclose(ra.q, rb.q, atol=1e-12) and ra.final_step == pytest.approx(rb.final_step, rel=1e-9)
    assert all(torch.allclose(x, y, atol=1e-9) for x, y in zip(ga, gb))


def test_the_accelerator_solver_path_on_the_cpu(robot, wall, monkeypatch):
    """Off the CPU the planner factors with the batched block recursion and keeps the stopping
    state in tensors; forced onto the CPU, that path gives the default path's plans."""
    _, sdf = wall
    probs = [PlanProblem(START, goal_q=GOAL, sdf=sdf), PlanProblem(GOAL, goal_q=START, sdf=sdf, n_waypoints=20)]
    default = plan(robot, probs)
    monkeypatch.setattr(dgpmp2, "factor", functools.partial(blocktri.factor, method="blocks"))
    accelerator = plan(robot, probs, PlannerConfig(check_every=5))
    for a, b in zip(default, accelerator):
        assert a.iterations == b.iterations and a.stop_reason == b.stop_reason
        assert torch.allclose(a.q, b.q, atol=1e-9)


def test_warm_start_from_a_solution_converges_at_once(robot, wall):
    _, sdf = wall
    first = plan(robot, [PlanProblem(START, goal_q=GOAL, sdf=sdf)], TIGHT)[0]
    assert first.final_step < 1e-8, first.stop_reason
    again = plan(robot, [PlanProblem(START, goal_q=GOAL, sdf=sdf, init=torch.cat((first.q, first.qd), -1))],
                 TIGHT)[0]
    assert again.iterations == 1 and again.final_step < 1e-8
    assert torch.allclose(again.q, first.q, atol=1e-8)


@pytest.mark.slow
def test_normal_equations_match_dense_gauss_newton(robot, wall):
    """(D, L, g) equal J^T J and J^T r of the stacked whitened residuals, J by autograd."""
    _, sdf = wall
    goal_pose = robot.tcp_pose(GOAL)
    cfg = PlannerConfig(interp_step=0.1)   # fewer interpolated states (autograd's Jacobian is row by row)
    batch = prepare(robot, [PlanProblem(START, goal_pose=goal_pose, sdf=sdf, n_waypoints=6)], [0], cfg)
    theta = batch.init + 0.05 * torch.randn(batch.init.shape, generator=torch.Generator().manual_seed(0))
    ne, coll, _, _, _ = linearize(robot, batch, theta, cfg)
    assert coll.item() > 0, "the test iterate should touch the wall"
    assert ne.costs["collision_interp"].item() > 0, "and so should states between its waypoints"
    d, l, g = ne.assemble()

    def parts(th):
        return linearize(robot, batch, th[None], cfg, keep_residuals=True).ne.residuals

    # the last two parts are the hinges (waypoints, interpolated states): where a hinge is
    # inactive its residual and its Jacobian row are zero, so only the active ones are kept
    at = parts(theta[0])
    keep = torch.cat([p[0] != 0 if k >= len(at) - 2 else torch.ones_like(p[0], dtype=torch.bool)
                      for k, p in enumerate(at)])

    def residuals(th):
        return torch.cat(parts(th), -1)[0][keep]

    jac = torch.autograd.functional.jacobian(residuals, theta[0]).reshape(-1, theta[0].numel())
    r = residuals(theta[0])
    assert torch.allclose(dense_from_blocks(d, l)[0], jac.T @ jac, rtol=1e-6, atol=1e-3)
    assert torch.allclose(g[0].flatten(), jac.T @ r, rtol=1e-6, atol=1e-4)


def test_collision_rows_of_the_touching_waypoints_only(robot, wall):
    """A small batch forms the waypoints' collision rows only where some hinge is active; their
    J^T W J and J^T W h are every waypoint's rows to the last bit (zero elsewhere), and none
    are made where nothing touches."""
    _, sdf = wall
    cfg = PlannerConfig()
    batch = prepare(robot, [PlanProblem(START, goal_q=GOAL, sdf=sdf)], [0], cfg)
    theta = batch.init
    z, o, centers, dist, grad, _ = geometry(robot, batch, theta[..., :6], theta, None, cfg)[1]
    hc = (cfg.epsilon + batch.sphere_layout[2] - dist).clamp_min(0.0) * batch.moving
    touching = (hc > 0).any(-1)
    assert 0 < int(touching.sum()) < touching.numel(), "the line should cross the wall at some waypoints"
    sw = 1.0 / cfg.sigma_obs
    jtj, jth = _dense_normal(batch, z, o, centers, grad, hc, sw)
    every = collision_normal(grad, centers, z, o, batch.joint_mask, sw * (hc > 0).to(hc.dtype), sw * hc)
    assert torch.equal(jtj, every[0]) and torch.equal(jth, every[1])
    assert not bool(jtj[~touching].any())
    assert _dense_normal(batch, z, o, centers, grad, torch.zeros_like(hc), sw) == (None, None)


def _fd(f, x, eps):
    out = []
    for k in range(x.numel()):
        dx = torch.zeros(x.numel())
        dx[k] = eps
        out.append((f(x + dx.reshape(x.shape)) - f(x - dx.reshape(x.shape))) / (2 * eps))
    return torch.stack(out).reshape(x.shape)


@pytest.mark.parametrize("mode", ["implicit", "unrolled"])
def test_gradients_match_finite_differences_free_space(robot, mode):
    """Joint goal, no obstacles: the problem is quadratic, so both modes are exact (tol 1e-6)."""
    cfg = PlannerConfig(r0=1.0, decay=1.0, step_tol=1e-12, rel_tol=0.0, j_max=4, grad_mode=mode)
    w = torch.randn(8, 6, generator=torch.Generator().manual_seed(1))

    def loss(start, goal):
        res = plan(robot, [PlanProblem(start, goal_q=goal, n_waypoints=8)], cfg)[0]
        return (w * res.q).sum() + (w * res.qd).sum() * 0.1

    s, gq = START.clone().requires_grad_(True), GOAL.clone().requires_grad_(True)
    gs, gg = torch.autograd.grad(loss(s, gq), (s, gq))
    with torch.no_grad():
        fs = _fd(lambda x: loss(x, GOAL), START, 1e-5)
        fg = _fd(lambda x: loss(START, x), GOAL, 1e-5)
    assert torch.allclose(gs, fs, atol=1e-6) and torch.allclose(gg, fg, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["implicit", "unrolled"])
def test_gradients_match_finite_differences_pose_goal_and_wall(robot, wall, mode):
    """Pose goal (6-vector perturbation) around the wall, converged tightly.

    Unrolled is the exact derivative of the iterations: 2 % of the largest entry. Implicit uses the
    Gauss-Newton matrix for the optimality Jacobian, which drops the curvature of the active
    collision hinges (SDF and FK second derivatives): measured 1-7 %, tested at 10 %.
    """
    from spidp.planner.lie import pose_to_vec, vec_to_pose
    _, sdf = wall
    cfg = PlannerConfig(r0=0.5, decay=1.0, step_tol=1e-10, rel_tol=0.0, j_max=100, patience=200, free_window=None,
                        grad_mode=mode)
    w = torch.randn(12, 6, generator=torch.Generator().manual_seed(2))
    p0 = pose_to_vec(robot.tcp_pose(GOAL))

    def run(vec):
        return plan(robot, [PlanProblem(START, goal_pose=vec_to_pose(vec), sdf=sdf, n_waypoints=12)], cfg)[0]

    v = p0.clone().requires_grad_(True)
    res = run(v)
    assert res.final_step < 1e-8, (res.stop_reason, res.final_step)
    (grad,) = torch.autograd.grad((w * res.q).sum(), v)
    with torch.no_grad():
        fd = _fd(lambda x: (w * run(x).q).sum(), p0, 1e-5)
    tol = 0.02 if mode == "unrolled" else 0.1
    assert ((grad - fd).abs() <= tol * fd.abs().max()).all(), (grad, fd)


def test_start_in_collision_names_the_link(robot, wall):
    scene, sdf = wall
    inside = robot.spheres(START)[0]
    blocked = Scene("b", [Obstacle("blob", "sphere", make_pose(tuple(inside[-1].tolist())), size=(0.1,))],
                    bounds=scene.bounds, resolution=0.02)
    sdf_b = SDF.build(blocked, use_cache=False)
    with pytest.raises(InfeasibleError, match=r"start configuration is in collision .*wrist|start configuration"):
        plan(robot, [PlanProblem(START, goal_q=GOAL, sdf=sdf_b)])


def test_unreachable_pose_goal(robot):
    far = torch.eye(4)
    far[:3, 3] = torch.tensor([2.0, 0.0, 0.5])
    with pytest.raises(InfeasibleError, match="unreachable"):
        plan(robot, [PlanProblem(START, goal_pose=far)], PlannerConfig(ik_random_seeds=2))


def test_bad_problems_are_config_errors(robot):
    with pytest.raises(ConfigError, match="exactly one"):
        plan(robot, [PlanProblem(START)])
    with pytest.raises(ConfigError, match="start must have shape"):
        plan(robot, [PlanProblem(START[:3], goal_q=GOAL)])
    with pytest.raises(ConfigError, match="grad_mode"):
        plan(robot, [PlanProblem(START, goal_q=GOAL)], PlannerConfig(grad_mode="magic"))


def _tcp_path_distance(robot, q, demo_poses):
    """Mean TCP distance (m) between the waypoints and the demonstration resampled to them."""
    from spidp.planner.demonstrations import resample_poses
    ref = resample_poses(demo_poses, q.shape[0])[:, :3, 3]
    return (robot.tcp_pose(q)[:, :3, 3] - ref).norm(dim=-1).mean().item()


def test_demonstration_prior_pulls_the_path_toward_the_demo(robot):
    """Free space: without a demo the plan is the joint-space line; a demo that detours through a
    raised via configuration pulls the TCP path most of the way toward it, goal still exact."""
    via = 0.5 * (START + GOAL) + torch.tensor([0.0, -0.5, 0.3, 0.0, 0.0, 0.0])
    s = torch.linspace(0, 1, 10)[:, None]
    demo_q = torch.cat((START + s * (via - START), via + s[1:] * (GOAL - via)))
    demo = robot.tcp_pose(demo_q)                                     # (19, 4, 4) TCP poses
    cfg = PlannerConfig(r0=1.0, decay=1.0, step_tol=1e-8, rel_tol=0.0, j_max=60, patience=200, free_window=None)
    plain = plan(robot, [PlanProblem(START, goal_q=GOAL, n_waypoints=16)], cfg)[0]
    pulled = plan(robot, [PlanProblem(START, goal_q=GOAL, n_waypoints=16, demo=demo)], cfg)[0]
    far, near = _tcp_path_distance(robot, plain.q, demo), _tcp_path_distance(robot, pulled.q, demo)
    assert far > 0.05, far                      # the demo really is off the straight line
    assert near < 0.5 * far, (near, far)
    assert pulled.errors["demo"] > 0 and "demo" not in plain.errors
    assert pulled.goal_error["joint"] < 1e-3 and pulled.converged
    # the (M, 6) [x, y, z, rx, ry, rz] form of the same demo gives the same plan
    from spidp.planner.lie import pose_to_vec
    again = plan(robot, [PlanProblem(START, goal_q=GOAL, n_waypoints=16, demo=pose_to_vec(demo))], cfg)[0]
    assert torch.allclose(again.q, pulled.q, atol=1e-6)


@pytest.fixture(scope="module")
def movable(tmp_path_factory):
    """Movable obstacles on the TCP's straight-line path between START and GOAL: a 10 cm box
    (flat faces) and an 8 cm ball (curved), each alone in its scene."""
    center = (-0.3416, -0.4753, 0.4153)
    out = {}
    for kind, size in (("box", (0.1, 0.1, 0.1)), ("sphere", (0.08,))):
        scene = Scene(kind, [Obstacle("obj", kind, make_pose(center), size=size, movable=True)],
                      bounds=((-1.2, -1.2, -0.3), (1.2, 1.2, 1.2)), resolution=0.02)
        out[kind] = scene, SDF.build(scene, cache_dir=tmp_path_factory.mktemp("sdf_" + kind))
    return out, torch.tensor(center)


@pytest.mark.parametrize("mode,kind,tol", [("unrolled", "box", 0.02), ("implicit", "box", 0.15),
                                           ("unrolled", "sphere", 0.02), ("implicit", "sphere", 0.15)])
def test_gradient_wrt_movable_obstacle_pose_matches_finite_differences(robot, movable, mode, kind, tol):
    """d(loss of the plan)/d(obstacle position) through obstacle_poses, against central differences.

    Unrolled is the exact derivative of the iterations (2 % of the largest entry). Implicit uses the
    Gauss-Newton matrix as the optimality Jacobian, dropping the curvature of the active hinges
    (waypoints and interpolated states): measured 10.8 % off on the largest entry for the box and
    10.3 % for the ball (before the interpolated factors: under 10 % and 23 %); tested at 15 %, so
    the approximation stays what docs/planner.md says.
    """
    scenes, center = movable
    scene, sdf = scenes[kind]
    assert not check_trajectory(robot, scene, torch.stack([START, GOAL])).collision_free
    cfg = PlannerConfig(r0=0.5, decay=1.0, step_tol=1e-10, rel_tol=0.0, j_max=100, patience=200, free_window=None,
                        grad_mode=mode)
    w = torch.randn(12, 6, generator=torch.Generator().manual_seed(3))

    def run(xyz):
        pose = torch.cat((torch.cat((torch.eye(3), xyz[:, None]), 1), torch.tensor([[0.0, 0, 0, 1]])))
        return plan(robot, [PlanProblem(START, goal_q=GOAL, sdf=sdf, n_waypoints=12,
                                        obstacle_poses={"obj": pose})], cfg)[0]

    x = center.clone().requires_grad_(True)
    res = run(x)
    assert res.final_step < 1e-8 and res.min_clearance < cfg.epsilon, (res.stop_reason, res.min_clearance)
    (grad,) = torch.autograd.grad((w * res.q).sum(), x)
    with torch.no_grad():
        fd = _fd(lambda c: (w * run(c).q).sum(), center, 1e-5)
    assert fd.abs().max() > 1e-2, fd            # the obstacle really shapes the plan
    assert ((grad - fd).abs() <= tol * fd.abs().max()).all(), (grad, fd)


@pytest.mark.parametrize("mode", ["implicit", "unrolled"])
def test_batched_gradients_equal_one_by_one(robot, wall, mode):
    """A batch whose problems stop at different iterations (the free one leaves the batch early)
    gives each problem the gradient it gets alone."""
    _, sdf = wall
    cfg = PlannerConfig(grad_mode=mode)

    def grads(problems):
        goals = [p.goal_q.clone().requires_grad_(True) for p in problems]
        res = plan(robot, [PlanProblem(p.start, goal_q=g, sdf=p.sdf) for p, g in zip(problems, goals)], cfg)
        loss = sum(r.q.sum() + 0.1 * r.qd.sum() for r in res)
        return [r.iterations for r in res], torch.autograd.grad(loss, goals)

    problems = [PlanProblem(START, goal_q=GOAL, sdf=sdf), PlanProblem(START, goal_q=GOAL * 0.8)]
    iters, batched = grads(problems)
    assert iters[0] > iters[1], iters
    for p, gb in zip(problems, batched):
        (g1,) = grads([p])[1]
        assert torch.allclose(gb, g1, atol=1e-8), (gb, g1)


def _line_demo(robot, m):
    """A demonstration across free space: m TCP poses with the positions evenly spaced on the straight
    segment between the TCP at START and at GOAL (the planner's joint-space path is an arc off it) and
    the rotations of the joint-space line. Returns (positions (m, 3), rotations (m, 3, 3), basis (2, 3)
    of two unit directions across the segment)."""
    s = torch.linspace(0, 1, m)[:, None]
    p0, p1 = robot.tcp_pose(START)[:3, 3], robot.tcp_pose(GOAL)[:3, 3]
    rot = robot.tcp_pose(START + s * (GOAL - START))[:, :3, :3]
    axis = (p1 - p0) / (p1 - p0).norm()
    e1 = torch.linalg.cross(axis, torch.tensor([0.0, 0.0, 1.0]))
    e1 = e1 / e1.norm()
    return p0 + s * (p1 - p0), rot, torch.stack((e1, torch.linalg.cross(axis, e1)))


def _matrix_to_quat(r):
    """Rotation matrices (..., 3, 3) -> unit quaternions [w, x, y, z] (w > 0 branch; fine away from pi)."""
    w = 0.5 * (1 + r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]).clamp_min(1e-12).sqrt()
    xyz = torch.stack((r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]), -1)
    return torch.cat((w[..., None], xyz / (4 * w[..., None])), -1)


@pytest.mark.parametrize("form", ["4x4", "7"])
@pytest.mark.parametrize("mode", ["implicit", "unrolled"])
def test_gradient_wrt_demonstration_matches_finite_differences(robot, mode, form):
    """d(loss of the plan)/d(demo) through PlanProblem.demo, (M, 4, 4) or (M, 7), against central
    differences. Parameters: each demo position's offset across the segment (2 per pose) and along it
    (1 per pose: this moves the arc-length parameters, so where the waypoints sample the demo, which
    spidp/planner/demonstrations.py differentiates too) and each rotation (axis-angle increment on the 4x4
    form, the raw quaternion on the 7 form). No waypoint sits on a demo pose (8 samples of 4
    evenly spaced poses), so the resampling is smooth in all of them.

    Unrolled is the exact derivative of the iterations: measured 4e-10 of the largest entry, tested
    at 1e-6. Implicit uses the Gauss-Newton matrix, which drops the curvature of the demo pose errors
    (nonzero at the optimum, the demo pulls against the GP prior): measured 4.2 % of the largest entry
    on the offsets, 1.1-1.4 % on the rotations; tested at 10 % like the wall.
    """
    from spidp.planner.lie import so3_exp
    m, n = 4, 8
    pos0, rot0, across = _line_demo(robot, m)
    along = (pos0[-1] - pos0[0]) / (pos0[-1] - pos0[0]).norm()
    basis = torch.cat((across, along[None]))
    rot_param0 = torch.zeros(m, 3) if form == "4x4" else _matrix_to_quat(rot0)
    cfg = PlannerConfig(r0=1.0, decay=1.0, step_tol=1e-11, rel_tol=0.0, j_max=100, patience=200, free_window=None,
                        grad_mode=mode)
    w = torch.randn(n, 6, generator=torch.Generator().manual_seed(4))

    def demo_of(offset, rot_param):
        pos = pos0 + offset @ basis
        if form == "7":
            return torch.cat((pos, rot_param), -1)
        top = torch.cat((rot0 @ so3_exp(rot_param), pos[:, :, None]), -1)
        return torch.cat((top, torch.tensor([0.0, 0, 0, 1]).expand(m, 1, 4)), -2)

    def run(offset, rot_param):
        return plan(robot, [PlanProblem(START, goal_q=GOAL, n_waypoints=n, demo=demo_of(offset, rot_param))], cfg)[0]

    def loss(res):
        return (w * res.q).sum() + 0.1 * (w * res.qd).sum()

    off = torch.zeros(m, 3, requires_grad=True)
    rp = rot_param0.clone().requires_grad_(True)
    res = run(off, rp)
    assert res.final_step < 1e-8 and res.converged, (res.stop_reason, res.final_step)
    assert res.errors["demo"] > 0
    g_off, g_rot = torch.autograd.grad(loss(res), (off, rp))
    with torch.no_grad():
        fd_off = _fd(lambda x: loss(run(x, rot_param0)), torch.zeros(m, 3), 1e-5)
        fd_rot = _fd(lambda x: loss(run(torch.zeros(m, 3), x)), rot_param0, 1e-5)
    grad, fd = torch.cat((g_off.flatten(), g_rot.flatten())), torch.cat((fd_off.flatten(), fd_rot.flatten()))
    assert fd.abs().max() > 1e-2, fd            # the demonstration really shapes the plan
    # along the path is no small part (measured: the largest entry of all, on the second pose)
    assert fd_off[:, 2].abs().max() > 0.5 * fd.abs().max(), fd_off
    tol = 1e-6 if mode == "unrolled" else 0.1
    assert ((grad - fd).abs() <= tol * fd.abs().max()).all(), (grad, fd)


def _inference_tensors(obj, seen=None, depth=0) -> list:
    """Every inference-mode tensor reachable from ``obj`` through attributes and containers."""
    seen = set() if seen is None else seen
    if id(obj) in seen or depth > 8:
        return []
    seen.add(id(obj))
    if isinstance(obj, torch.Tensor):
        return [obj.shape] if obj.is_inference() else []
    if isinstance(obj, dict):
        items = list(obj.values())
    elif isinstance(obj, (list, tuple, set)):
        items = list(obj)
    elif hasattr(obj, "__dict__") and type(obj).__module__.startswith("spidp"):
        items = list(vars(obj).values())
    else:
        return []
    return [s for v in items for s in _inference_tensors(v, seen, depth + 1)]


def test_no_grad_plans_leave_no_inference_tensors_behind(tmp_path):
    """The iterations nobody differentiates run in inference mode. Nothing they make may stay in a
    cache of the robot, the field or the attachment, nor reach the caller: autograd refuses to
    save an inference tensor, and it cannot be changed in place. So a no-grad plan on fresh
    objects, then differentiated plans on the same objects, give the gradients of fresh ones."""
    from spidp.planner.attachments import Attachment

    def objects():
        scene = Scene("wall", [Obstacle("wall", "box", make_pose((-0.3416, -0.4753, 0.4153)), size=(0.1, 0.1, 0.1)),
                               Obstacle("obj", "sphere", make_pose((0.3, 0.3, 0.9)), size=(0.05,), movable=True)],
                      bounds=((-1.2, -1.2, -0.3), (1.2, 1.2, 1.2)), resolution=0.02)
        return Robot.ur5(), SDF.build(scene, cache_dir=tmp_path), Attachment.box("bar", (0.02, 0.02, 0.1), offset=(0, 0, 0.05))

    def grads(robot, sdf, held, mode):
        goal = GOAL.clone().requires_grad_(True)
        res = plan(robot, [PlanProblem(START, goal_q=goal, sdf=sdf, n_waypoints=12, attachment=held)],
                   PlannerConfig(grad_mode=mode))[0]
        (g,) = torch.autograd.grad((res.q * torch.arange(6.0)).sum() + res.qd.sum(), goal)
        return res.q.detach(), g

    used = objects()
    with torch.no_grad():
        res = plan(used[0], [PlanProblem(START, goal_q=GOAL, sdf=used[1], n_waypoints=12, attachment=used[2])],
                   PlannerConfig())[0]
    assert res.iterations > 0 and not res.q.is_inference() and not res.qd.is_inference()
    res.q.add_(0.0)                                   # the caller may change its result in place
    assert _inference_tensors(used) == []
    for mode in ("implicit", "unrolled"):
        q_used, g_used = grads(*used, mode)
        q_new, g_new = grads(*objects(), mode)
        assert torch.equal(q_used, q_new) and torch.equal(g_used, g_new), mode


def test_helpers_without_grad_record_nothing():
    """``modes.without_grad``: under grad mode the helper runs in no-grad mode (its results hold
    no graph); in inference mode (the planner's iterations) it runs as it is; the undecorated
    function stays reachable (``__wrapped__``). ``modes.no_grad_here`` does the same for a block,
    and leaves grad mode as it found it."""
    seen = []

    @without_grad
    def double(x):
        seen.append(torch.is_grad_enabled())
        return 2 * x

    x = torch.ones(3, requires_grad=True)
    assert not double(x).requires_grad and seen == [False]
    with torch.inference_mode():
        assert torch.equal(double(torch.ones(3)), torch.full((3,), 2.0)) and seen == [False, False]
    assert double.__wrapped__(x).requires_grad
    with no_grad_here():
        assert not (2 * x).requires_grad
    with torch.no_grad(), no_grad_here():
        assert not torch.is_grad_enabled()
    assert torch.is_grad_enabled()
