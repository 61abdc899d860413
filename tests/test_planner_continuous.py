"""The collision factor between waypoints: GP interpolation, the bounds that size it, the spacing
guarantee, the thin wall a held object used to tunnel through, and gradients through it (float64)."""
import math

import pytest
import torch

from spidp.planner.batch import lever_bounds, prepare, subset
from spidp.planner.checker import check_trajectory, fixed_spheres
from spidp.planner.collision import DENSE_ROWS, Support, interp_check, lowered, regroup, states_for
from spidp.planner.dgpmp2 import plan
from spidp.planner.factors import gp_interpolation, gp_matrices, gp_speed_bound
from spidp.planner.linearize import linearize
from spidp.planner.problem import PlannerConfig, PlanProblem
from spidp.planner.attachments import Attachment
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, make_pose
from spidp.planner.sdf import SDF

pytestmark = pytest.mark.usefixtures("float64")
WALL_CENTRE = (0.55, 0.0, 0.15)          # 4 cm thick (y), 0.30 m high, 0.6 m long (x), on the floor
WALL_SIZE = (0.6, 0.04, 0.30)


@pytest.fixture(scope="module")
def robot():
    return Robot.ur5()


@pytest.fixture(scope="module")
def held():
    """A held bar 2 x 2 x 14 cm hanging from the TCP (the tool points down)."""
    return Attachment.box("held_bar", (0.02, 0.02, 0.14), offset=(0.0, 0.0, 0.07))


def _tool_down(robot, angle: float, radius: float = 0.55, height: float = 0.36) -> torch.Tensor:
    """A configuration with the TCP at (radius, angle) around the base, ``height`` up, tool down."""
    c, s = math.cos(angle), math.sin(angle)
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    pose[:3, 3] = torch.tensor([radius * c, radius * s, height])
    seed = torch.tensor([angle, -1.2, 1.8, -2.2, -1.5708, 0.0])
    q, ok = robot.inverse_kinematics(pose, seed)
    assert bool(ok)
    return q


@pytest.fixture(scope="module")
def thin_wall(tmp_path_factory):
    scene = Scene("thin_wall", [Obstacle("wall", "box", make_pose(WALL_CENTRE), size=WALL_SIZE)],
                  bounds=((-1.0, -1.0, -0.1), (1.0, 1.0, 1.0)), resolution=0.02)
    return scene, SDF.build(scene, cache_dir=tmp_path_factory.mktemp("sdf_thin_wall"))


def test_gp_interpolation_is_the_gp_posterior_mean():
    """The closed-form rows equal Lambda = Phi(tau) - Psi Phi(dt), Psi = Q(tau) Phi(dt - tau)^T Q(dt)^-1
    for one joint (Qc cancels), and meet the support states at both ends."""
    qc = torch.tensor([0.7])
    for dt in (0.05, 0.3, 2.0):
        s = torch.tensor([0.0, 0.13, 0.5, 0.77, 1.0])
        phi_tau, _ = gp_matrices(s * dt, qc)
        phi_rest, _ = gp_matrices((1 - s) * dt, qc)
        phi_dt, qinv_dt = gp_matrices(torch.tensor(dt), qc)
        tau = (s * dt)[:, None, None]
        q_tau = qc * torch.cat((torch.cat((tau**3 / 3, tau**2 / 2), -1), torch.cat((tau**2 / 2, tau), -1)), -2)
        psi = q_tau @ phi_rest.mT @ qinv_dt
        lam = phi_tau - psi @ phi_dt
        rows = torch.cat((lam[:, 0], psi[:, 0]), -1)               # position rows: [q_i, qd_i, q_j, qd_j]
        assert torch.allclose(gp_interpolation(s, torch.tensor(dt)), rows, atol=1e-12), dt
    ends = gp_interpolation(torch.tensor([0.0, 1.0]), torch.tensor(0.2))
    assert torch.allclose(ends, torch.tensor([[1.0, 0, 0, 0], [0, 0, 1.0, 0]]))


def test_speed_bound_covers_the_interpolated_velocity():
    gen = torch.Generator().manual_seed(0)
    theta = torch.randn(3, 9, 12, generator=gen)
    dt = torch.tensor([0.05, 0.2, 1.0])
    bound = gp_speed_bound(theta, dt)                              # (3, 8, 6)
    s = torch.linspace(0, 1, 401)
    h = 1e-6   # velocity of the interpolated position, by central differences in s
    up, down = (gp_interpolation(s[None].clamp(h, 1 - h) + e, dt[:, None]) for e in (h, -h))
    x = torch.cat((theta[:, :-1], theta[:, 1:]), -1).reshape(3, 8, 4, 6)
    pos = lambda c: torch.einsum("bsk,bikd->bisd", c, x)  # noqa: E731
    vel = (pos(up) - pos(down)) / (2 * h * dt[:, None, None, None])
    true_peak = vel.abs().amax(2)
    assert (bound >= true_peak - 1e-5).all()
    uniform = torch.zeros(1, 3, 12)                                # constant velocity: the bound is exact
    uniform[0, :, 6:] = 0.5
    uniform[0, :, :6] = 0.5 * 0.1 * torch.arange(3.0)[:, None]
    assert torch.allclose(gp_speed_bound(uniform, torch.tensor([0.1])), torch.full((1, 2, 6), 0.5))


def test_lever_bounds_hold_in_every_configuration(robot, held):
    """R_sj bounds |z_j x (c_s - o_j)| (how fast joint j moves sphere s) in random configurations,
    attachment spheres included, and is 0 for joints that do not move the sphere."""
    q0 = torch.zeros(6)
    layout = robot._all_spheres(held, q0)
    bound = lever_bounds(robot, held, layout, q0)                 # (S, dof)
    gen = torch.Generator().manual_seed(1)
    q = (torch.rand(500, 6, generator=gen) * 2 - 1) * math.pi
    centers, _, jac = robot.sphere_jacobian(q, held)               # (500, S, 3, dof)
    speed = jac.norm(dim=-2)                                       # |z_j x (c - o_j)|, masked
    assert (speed <= bound + 1e-9).all()
    assert ((speed.amax(0) > 0.5 * bound) | (bound == 0)).float().mean() > 0.9   # and not loose
    idx = layout[0]
    assert (bound[torch.arange(6)[None, :] > idx[:, None]] == 0).all()


class ExactBox:
    """An exact signed distance to one box (1-Lipschitz, unlike a sampled grid), as a planner SDF."""

    def __init__(self, centre, size):
        self.c, self.h = torch.tensor(centre), torch.tensor(size) / 2

    def query(self, points, **_):
        p = points - self.c.to(points)
        q = p.abs() - self.h.to(points)
        out = q.clamp_min(0.0)
        n_out = out.norm(dim=-1)
        inside = q.amax(-1).clamp_max(0.0)
        g_out = out / n_out.clamp_min(1e-12)[..., None]
        g_in = torch.nn.functional.one_hot(q.argmax(-1), 3).to(points)
        grad = torch.where((n_out > 0)[..., None], g_out, g_in) * torch.where(p < 0, -1.0, 1.0)
        return n_out + inside, grad


def test_spacing_guarantee_on_the_interpolated_path(robot, held):
    """With an exact distance, no sphere on the continuous GP mean (sampled 100x per interval) comes
    closer than min(epsilon, checked minimum) - check_spacing / 2, and the spacing is at most
    epsilon; with interpolation off the spacing reported is the whole interval's bound."""
    box = ExactBox(WALL_CENTRE, WALL_SIZE)
    start, goal = _tool_down(robot, -1.15), _tool_down(robot, 1.15)
    cfg = PlannerConfig()
    res = plan(robot, [PlanProblem(start, goal_q=goal, sdf=box, attachment=held)], cfg)[0]
    assert 0 < res.check_spacing <= cfg.epsilon + 1e-12
    assert res.errors.get("collision_interp", 0.0) >= 0 and res.collision_free
    theta = torch.cat((res.q, res.qd), -1)
    dt = torch.tensor(2.0 / 31)
    coef = gp_interpolation(torch.linspace(0, 1, 101), dt)          # (101, 4)
    x = torch.cat((theta[:-1], theta[1:]), -1).reshape(31, 4, 6)
    q = torch.einsum("sk,ikd->isd", coef, x).reshape(-1, 6)
    centers, radii = robot.spheres(q, held)
    dist, _ = box.query(centers)
    moving = torch.ones_like(radii, dtype=torch.bool)
    moving[torch.as_tensor(fixed_spheres(robot, held), dtype=torch.long)] = False
    lowest = (dist - radii)[:, moving].min().item()
    assert lowest >= min(cfg.epsilon, res.min_clearance) - res.check_spacing / 2 - 1e-9, (lowest, res.min_clearance)
    off = plan(robot, [PlanProblem(start, goal_q=goal, sdf=box, attachment=held)], PlannerConfig(interpolate=False))[0]
    assert off.check_spacing > cfg.epsilon


def test_skipped_lookups_change_nothing(robot, held, thin_wall):
    """From the previous iterate's clearances, lowered by what the step can have moved each sphere,
    most waypoint spheres are proven out of the hinge band and not looked up: the normal equations
    are those with every sphere looked up (and the interpolated states are the same)."""
    _, sdf = thin_wall
    cfg = PlannerConfig()
    batch = prepare(robot, [PlanProblem(_tool_down(robot, -1.15), goal_q=_tool_down(robot, 1.15), sdf=sdf,
                                         attachment=held)], [0], cfg)
    before = linearize(robot, batch, batch.init, cfg)
    theta = batch.init + 0.02 * torch.randn(batch.init.shape, generator=torch.Generator().manual_seed(2))
    skipped = linearize(robot, batch, theta, cfg, prior=before.support)
    full = linearize(robot, batch, theta, cfg, prior=before.support, prune=False)
    for a, b in zip(skipped.ne.assemble(), full.ne.assemble()):
        assert torch.equal(a, b)
    assert skipped.ne.costs["collision_interp"] > 0 and torch.equal(skipped.coll, full.coll)
    lower = lowered(batch, theta, before.support)[0]
    looked_up = (lower < cfg.epsilon).float().mean().item()
    assert 0 < looked_up < 0.2, looked_up


def _four_problems(robot, held, sdf, cfg):
    """Four problems past the thin wall with the held bar, a trajectory near their initial one and
    a linearization at the initial one (its ``support`` the prior of a choice at the trajectory)."""
    goal = _tool_down(robot, 1.15)
    problems = [PlanProblem(_tool_down(robot, -1.15 + 0.1 * k), goal_q=goal, sdf=sdf, attachment=held)
                for k in range(4)]
    batch = prepare(robot, problems, list(range(4)), cfg)
    before = linearize(robot, batch, batch.init, cfg)
    theta = batch.init + 0.02 * torch.randn(batch.init.shape, generator=torch.Generator().manual_seed(4))
    return batch, theta, before


def test_a_large_batch_chooses_the_states_each_problem_gets_alone(robot, held, thin_wall):
    """Above DENSE_ROWS (interval, sphere) pairs, a centre's travel over an interval is made only
    where its bound (every lever at its largest) leaves the sphere able to act: the states, their
    pairs and the spacing are bitwise those each problem gets alone, where every travel is made."""
    cfg = PlannerConfig()
    batch, theta, before = _four_problems(robot, held, thin_wall[1], cfg)
    lower = lowered(batch, theta, before.support)
    b, t, s = lower.shape
    assert b * (t - 1) * s > DENSE_ROWS and (b - 1) * (t - 1) * s <= 4 * DENSE_ROWS
    turn = gp_speed_bound(theta, batch.dt) * batch.dt[:, None, None]
    may_act = (lower[:, :-1] + lower[:, 1:] - turn @ batch.lever.mT < 2 * cfg.epsilon) & batch.watched
    assert 0 < may_act.sum() < 0.5 * batch.watched.expand_as(may_act).sum()   # most travels are left out
    together, spacing = states_for(batch, theta, lower, before.support, cfg)
    for k in range(b):
        alone, own = states_for(subset(batch, [k]), theta[k:k + 1], lower[k:k + 1],
                                Support(*(x[k:k + 1] for x in before.support)), cfg)
        assert torch.equal(own[0], spacing[k])
        rows = (together.prob == k).nonzero().flatten()
        assert rows.numel() > 0 and torch.equal(rows, torch.arange(rows[0], rows[-1] + 1))
        assert torch.equal(together.interval[rows] - k * (t - 1), alone.interval)
        assert torch.equal(together.coef[rows], alone.coef) and torch.equal(together.share[rows], alone.share)
        pairs = (together.state >= rows[0]) & (together.state <= rows[-1])
        assert torch.equal(together.state[pairs] - rows[0], alone.state)
        assert torch.equal(together.sphere[pairs], alone.sphere)


def test_evaluated_waypoints_as_prior_change_nothing(robot, held, thin_wall):
    """Phase 1 and the implicit gradient linearize where a phase-end evaluation left a plan, with
    that evaluation's waypoints as prior (a zero step): the normal equations, hinge sum, clearance
    and spacing are those of a linearization that looks every sphere up itself. They take the
    interpolated states the evaluation chose (``interp_check``) too, all of them or only the pairs
    whose hinge acts: the normal equations and the hinge sum are again the same (autograd is on,
    so the choice made again keeps only the active pairs), and so is the clearance with all."""
    _, sdf = thin_wall
    cfg = PlannerConfig()
    batch = prepare(robot, [PlanProblem(_tool_down(robot, -1.15), goal_q=_tool_down(robot, 1.15), sdf=sdf,
                                         attachment=held)], [0], cfg)
    theta = batch.init + 0.02 * torch.randn(batch.init.shape, generator=torch.Generator().manual_seed(3))
    none = torch.zeros(1, dtype=torch.bool)
    evaluated = linearize(robot, batch, theta, cfg, interp_on=none, normal=False).support
    own = linearize(robot, batch, theta, cfg)
    reused = linearize(robot, batch, theta, cfg, prior=evaluated)
    for a, b in zip(reused.ne.assemble(), own.ne.assemble()):
        assert torch.equal(a, b)
    for a, b in ((reused.coll, own.coll), (reused.clearance, own.clearance), (reused.spacing, own.spacing)):
        assert torch.equal(a, b)
    assert own.ne.costs["collision_interp"] > 0
    assert (evaluated.gap < cfg.epsilon).float().mean().item() < 0.2     # most spheres are not looked up
    check = interp_check(robot, batch, theta, evaluated, cfg)
    assert 0 < check.active.state.numel() < check.interp.state.numel()
    taken = [linearize(robot, batch, theta, cfg, prior=evaluated, chosen=c) for c in (check.interp, check.active)]
    for lin in taken:
        for a, b in zip(lin.ne.assemble(), own.ne.assemble()):
            assert torch.equal(a, b)
        assert torch.equal(lin.coll, own.coll)
    assert torch.equal(taken[0].clearance, own.clearance)


def test_regroup_lays_the_states_out_as_one_choice(robot, held, thin_wall):
    """Each problem's states chosen alone and regrouped, in any order of the parts, are the
    states chosen for all four together, field by field; a part's problems can be renumbered
    and some left out (a phase's choice handed to the next phase, or to the implicit gradient),
    as ``states_for`` does for some problems of a batch."""
    cfg = PlannerConfig()
    batch, theta, before = _four_problems(robot, held, thin_wall[1], cfg)
    lower = lowered(batch, theta, before.support)
    t = batch.t

    def chosen(rows):
        return states_for(subset(batch, rows), theta[rows], lower[rows],
                          Support(*(x[rows] for x in before.support)), cfg)[0]

    together = chosen([0, 1, 2, 3])
    assert together.prob.unique().numel() == 4
    parts = [(chosen([k]), torch.tensor([k])) for k in (2, 0, 3, 1)]
    for a, b in zip(regroup(parts, t), together):
        assert torch.equal(a, b)
    odd = regroup([(together, torch.tensor([-1, 0, -1, 1]))], t)
    for a, b in zip(odd, chosen([1, 3])):
        assert torch.equal(a, b)
    # states_for for some problems only: theirs, numbered as in the batch, spacing 0 for the others
    some, spacing = states_for(batch, theta, lower, before.support, cfg, torch.tensor([False, True, False, True]))
    for a, b in zip(some, regroup([(together, torch.tensor([-1, 1, -1, 3]))], t)):
        assert torch.equal(a, b)
    assert some.prob.unique().tolist() == [1, 3] and spacing[[0, 2]].tolist() == [0.0, 0.0] and bool(spacing[1] > 0)
    assert regroup([(together, torch.full((4,), -1))], t) is None and regroup([(None, torch.arange(4))], t) is None


def _straddles(robot, held, q):
    """Intervals where the held bar is below the wall top and on opposite sides at the two ends."""
    centers, _ = robot.spheres(q, held)
    bar = centers[:, -held.radii.shape[0]:]
    side = torch.sign(bar[..., 1].mean(-1))
    low = bar[..., 2].amin(-1) < WALL_SIZE[2]
    return [i for i in range(len(q) - 1) if side[i] != side[i + 1] and bool(low[i] | low[i + 1])]


@pytest.mark.parametrize("from_start", [False, True])
def test_thin_wall_is_not_tunnelled_through(robot, held, thin_wall, from_start):
    """Issue 8's case: a 4 cm x 0.30 m wall between start and goal, a held object, 32 waypoints.
    Without the interpolated factor two consecutive waypoints sit on either side of the wall and
    the bar passes through it (the exact checker finds the contact); with it the plan goes
    around, collision-free by the exact checker at 0.002 rad steps: by default the waypoints-only
    phase tunnels and the phase with the interpolated states goes on from there; with
    ``interp_from_start`` they act from the first iteration."""
    scene, sdf = thin_wall
    start, goal = _tool_down(robot, -1.15), _tool_down(robot, 1.15)
    assert not check_trajectory(robot, scene, torch.stack((start, goal)), held, max_joint_step=0.002).collision_free
    problem = PlanProblem(start, goal_q=goal, sdf=sdf, attachment=held)
    old = plan(robot, [problem], PlannerConfig(interpolate=False))[0]
    exact_old = check_trajectory(robot, scene, old.q, held, max_joint_step=0.002)
    assert old.collision_free and not exact_old.collision_free     # free at the waypoints, not between
    assert exact_old.first_contact.link == "held_bar" and _straddles(robot, held, old.q)
    new = plan(robot, [problem], PlannerConfig(interp_from_start=from_start))[0]
    exact = check_trajectory(robot, scene, new.q, held, max_joint_step=0.002)
    assert exact.collision_free and exact.min_distance > 0.01, exact.min_distance
    assert new.collision_free and new.goal_error["joint"] < 1e-3 and not _straddles(robot, held, new.q)


def test_waypoint_plan_is_kept_where_the_interpolated_states_add_nothing(robot, held, thin_wall):
    """A motion on one side of the wall: the waypoints-only phase ends with no hinge active
    between waypoints, so the plan is the one without interpolation (bit for bit), and it carries
    the check of its interpolated states (spacing within epsilon, no interpolated cost)."""
    _, sdf = thin_wall
    problem = PlanProblem(_tool_down(robot, -1.15), goal_q=_tool_down(robot, -0.6), sdf=sdf, attachment=held)
    off = plan(robot, [problem], PlannerConfig(interpolate=False))[0]
    on = plan(robot, [problem])[0]
    assert torch.equal(on.q, off.q) and torch.equal(on.qd, off.qd) and on.iterations == off.iterations
    assert 0 < on.check_spacing <= PlannerConfig().epsilon
    assert on.errors["collision_interp"] == 0 and on.collision_free


def test_batch_with_masks_equals_one_by_one(robot, held, thin_wall):
    """A batch mixing the wall problem, its reverse and a problem without a scene gives each problem
    what it gets alone (interpolated states are per problem; none without an SDF)."""
    _, sdf = thin_wall
    a, b = _tool_down(robot, -1.15), _tool_down(robot, 1.15)
    problems = [PlanProblem(a, goal_q=b, sdf=sdf, attachment=held), PlanProblem(b, goal_q=a, sdf=sdf, attachment=held),
                PlanProblem(a, goal_q=b, attachment=held)]
    batched = plan(robot, problems)
    assert batched[0].errors["collision_interp"] > 0 and batched[2].errors.get("collision_interp", 0.0) == 0
    assert batched[2].check_spacing == 0.0
    for p, rb in zip(problems, batched):
        r1 = plan(robot, [p])[0]
        assert r1.iterations == rb.iterations and torch.allclose(r1.q, rb.q, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("mode,tol", [("unrolled", 0.02), ("implicit", 0.2)])
def test_gradients_through_active_interpolated_factors(robot, held, mode, tol):
    """d(loss)/d(goal) and d(loss)/d(wall position, movable) against central differences, with
    only interpolated hinges active at the solution (12 waypoints, so the intervals are long).
    Unrolled is the exact derivative of the iterations: measured 1e-6 of the largest entry,
    tested at 2 %. Implicit uses the Gauss-Newton matrix, which drops the hinges' curvature: the
    matrices differ by 1e-8 of their largest entry, but along the wall's height the solve
    amplifies it, measured 0.5 % (goal) and 12 % (wall) off; with the exact Hessian (autograd)
    the implicit formula matches the differences. Tested at 20 %."""
    scene = Scene("thin_wall_movable", [Obstacle("wall", "box", make_pose(WALL_CENTRE), size=WALL_SIZE, movable=True)],
                  bounds=((-1.0, -1.0, -0.1), (1.0, 1.0, 1.0)), resolution=0.02)
    sdf = SDF.build(scene, use_cache=False)
    cfg = PlannerConfig(r0=0.5, decay=1.0, step_tol=1e-10, rel_tol=0.0, j_max=150, patience=300, free_window=None,
                        grad_mode=mode)
    start, goal0 = _tool_down(robot, -0.5), _tool_down(robot, 0.5)
    w = torch.randn(12, 6, generator=torch.Generator().manual_seed(5))
    centre = torch.tensor(WALL_CENTRE)

    def run(goal, xyz):
        pose = torch.cat((torch.cat((torch.eye(3), xyz[:, None]), 1), torch.tensor([[0.0, 0, 0, 1]])))
        return plan(robot, [PlanProblem(start, goal_q=goal, sdf=sdf, attachment=held, n_waypoints=12,
                                        obstacle_poses={"wall": pose})], cfg)[0]

    g, c = goal0.clone().requires_grad_(True), centre.clone().requires_grad_(True)
    res = run(g, c)
    assert res.final_step < 1e-8, (res.stop_reason, res.final_step)
    assert res.errors["collision_interp"] > 0          # interpolated hinges are active at the optimum
    grads = torch.autograd.grad((w * res.q).sum(), (g, c))
    def central(f, x, eps=1e-5):
        return torch.stack([(f(x + e) - f(x - e)) / (2 * eps) for e in torch.eye(x.numel()) * eps])

    with torch.no_grad():
        fds = (central(lambda x: (w * run(x, centre).q).sum(), goal0),
               central(lambda x: (w * run(goal0, x).q).sum(), centre))
    for grad, fd in zip(grads, fds):
        assert fd.abs().max() > 1e-2, fd
        assert ((grad - fd).abs() <= tol * fd.abs().max()).all(), (grad, fd)
