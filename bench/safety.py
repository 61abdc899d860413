"""The safety benchmark: planning and certifying where "collision-free" is easy to get wrong.

Problems (seeded): thin walls (2-5 cm thick, 0.30 m high) between start and goal, narrow passages
(a wall with a gap a little wider than the tool), and random start/goal pairs in the shipped
scenes; every problem carries a tool (the parallel-gripper preset, or the capsule assumed for a
bare TCP offset) and most a held object (peg, cup or box). Each is planned by DGPMP2-ND at the
default waypoint count and its plan certified by ``spidp.planner.certify.certify_path``; every
plan certified free is swept densely with FCL (``spidp.planner.fcl_reference``: UR's meshes, the
tool, the held object's body; every point moving <= 2 mm between samples): ``false_free`` counts plans certified free that FCL finds colliding.
A success is a plan certified free that reaches its goal.

Exact bodies (issue 15): the certification time per motion (median and p90) of those plans and
of the output check of every shipped example program (``spidp.executor.motions.check_motions``,
each program as shipped), and the exact clearance (``checker.Clearance``: UR's meshes, the tool
as given, the held object's real shape) against the FCL reference built from the meshes
(``fcl_reference.FclRobot``) on random configurations of several UR arms with mesh and primitive
tools and the standard objects: the largest amount by which it lies below FCL's distance (target
<= 1 mm) and the count of pairs where it lies above it (target 0).

Targets: false_free = 0, success >= 99 % at the default waypoint count (issue 8); certification
under 50 ms per motion (median), exact gap <= 1 mm, none above FCL (issue 15).

Prints a row per kind, the exact-body figures and a final JSON line. ``--smoke`` (the test
suite's run, seconds): one problem per kind, examples/peg_in_hole.script's output check at one
iteration, the exact bodies of the first arm on two configurations.

    .venv/bin/python bench/safety.py [--quick] [--smoke] [--per-kind N] [--seed S] [--waypoints N]
        [--exact-configs N] [--example-iterations N]
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

import spidp.executor.motions as output_check
from spidp.app.api import load_job
from spidp.app.job import JobOptions
from spidp.planner.certify import certify_path
from spidp.planner.checker import Clearance, obstacle_distance
from spidp.planner.dgpmp2 import plan
from spidp.planner.problem import PlannerConfig, PlanProblem
from spidp.planner.threads import cpu_threads
from spidp.planner.fcl_reference import FclRobot, sweep
from spidp.planner.attachments import Attachment
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, load_scene, make_pose, rotvec_to_matrix
from spidp.planner.sdf import SDF
from spidp.planner.tool import Tool, ToolShape, pose_matrix
from spidp.skills.gripper import OBJECTS

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ["table_cupboard", "engine_block", "cluttered_cell"]
TABLE = [Obstacle("table_front", "box", make_pose((0.675, 0.0, -0.025)), (0.85, 1.2, 0.05)),
         Obstacle("table_back", "box", make_pose((-0.375, 0.0, -0.025)), (0.25, 1.2, 0.05)),
         Obstacle("table_left", "box", make_pose((0.0, 0.425, -0.025)), (0.5, 0.35, 0.05)),
         Obstacle("table_right", "box", make_pose((0.0, -0.425, -0.025)), (0.5, 0.35, 0.05))]
SEED_Q = torch.tensor([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], dtype=torch.float64)
MIN_END_CLEARANCE = 0.01   # m: start and goal are this far from everything (exact checker)


@dataclass
class Problem:
    kind: str
    scene: Scene
    robot: Robot
    attachment: Attachment | None
    start: torch.Tensor
    goal: torch.Tensor


def _tool_robot(rng: np.random.Generator) -> tuple[Robot, str]:
    tcp = torch.eye(4, dtype=torch.float64)
    if rng.random() < 0.5:
        tcp[2, 3] = 0.15
        return Robot.ur5(tcp_offset=tcp).with_tool(Tool.preset("parallel_gripper")), "gripper"
    tcp[2, 3] = 0.10
    return Robot.ur5(tcp_offset=tcp).with_tool(Tool.assumed_capsule(tcp)), "capsule"


def _held(rng: np.random.Generator) -> tuple[Attachment | None, str]:
    pick = rng.integers(4)
    if pick == 0:
        return None, "nothing"
    if pick == 1:
        return Attachment.cylinder("peg", radius=0.004, height=0.04, offset=(0.0, 0.0, -0.02), n_spheres=4), "peg"
    if pick == 2:
        return Attachment.cup(), "cup"
    return Attachment.box("box", (0.06, 0.04, 0.08), offset=(0.0, 0.0, 0.04)), "box"


def _ik_free(robot: Robot, scene: Scene, attachment, xyz, yaw: float,
             seed: torch.Tensor = SEED_Q) -> torch.Tensor | None:
    """A collision-free configuration with the tool pointing down at ``xyz`` (the solution nearest
    ``seed``): exact clearance above MIN_END_CLEARANCE and the planner's spheres clear (the planner
    refuses a start inside an obstacle of its own model); or None."""
    pose = np.eye(4)
    pose[:3, :3] = rotvec_to_matrix([math.pi, 0.0, 0.0]) @ rotvec_to_matrix([0.0, 0.0, yaw])
    pose[:3, 3] = xyz
    q, ok = robot.inverse_kinematics(torch.from_numpy(pose), seed)
    if not bool(ok):
        return None
    clearance = Clearance(robot, scene, attachment)(q[None].numpy())[0]
    centers, radii = robot.spheres(q[None], attachment)
    spheres = min(float((obstacle_distance(o, centers[0].numpy()) - radii.numpy()).min()) for o in scene.obstacles)
    return q if float(clearance[0]) > MIN_END_CLEARANCE and spheres > 0 else None


def _across(kind: str, obstacles: list[Obstacle], rng, tries: int = 200) -> Problem | None:
    """Start and goal on either side of the plane y = 0 (where the wall stands). The goal is the
    IK solution nearest the start: nearest ``SEED_Q`` it can lie on the start's branch with the
    shoulder pan a full turn away (-5 rad instead of +1.3), and then the joint line swings the arm
    round the back, where the upper arm's shoulder-side sphere (0.227-0.236 m from the base axis
    at any shoulder lift, 0.06-0.15 m high) cannot pass the wall's end at x = 0.225 m: no plan."""
    for _ in range(tries):
        robot, _ = _tool_robot(rng)
        attachment, _ = _held(rng)
        scene = Scene(kind, TABLE + obstacles)
        x = rng.uniform(0.35, 0.55)
        z = rng.uniform(0.12, 0.22)
        a = _ik_free(robot, scene, attachment, (x, -rng.uniform(0.18, 0.3), z), rng.uniform(-0.5, 0.5))
        xyz_b, yaw_b = (x + rng.uniform(-0.05, 0.05), rng.uniform(0.18, 0.3), z), rng.uniform(-0.5, 0.5)
        b = None if a is None else _ik_free(robot, scene, attachment, xyz_b, yaw_b, seed=a)
        if a is not None and b is not None:
            return Problem(kind, scene, robot, attachment, a, b)
    return None


def thin_wall(rng) -> Problem | None:
    w = rng.uniform(0.02, 0.05)
    wall = Obstacle("wall", "box", make_pose((0.45, 0.0, 0.15)), (0.45, w, 0.30))
    return _across(f"thin wall {w * 100:.1f} cm", [wall], rng)


def narrow_passage(rng) -> Problem | None:
    """A 3 cm wall across y = 0, from x = 0.25 m (clear of the robot's base) to 0.85 m, with a gap
    around x = 0.45 m a little wider than the tool (the open gripper is 0.15 m across, the
    assumed capsule 0.08 m)."""
    gap, height, x0, x1, mid = rng.uniform(0.20, 0.26), 0.45, 0.25, 0.85, 0.45
    sides = [Obstacle(name, "box", make_pose(((a + b) / 2, 0.0, height / 2)), (b - a, 0.03, height))
             for name, a, b in (("left", x0, mid - gap / 2), ("right", mid + gap / 2, x1))]
    return _across(f"passage {gap * 100:.0f} cm", sides, rng)


def shipped(rng, name: str) -> Problem | None:
    scene = load_scene(ROOT / "examples" / "scenes" / f"{name}.toml")
    for _ in range(300):
        robot, _ = _tool_robot(rng)
        attachment, _ = _held(rng)
        ends = [_ik_free(robot, scene, attachment, (rng.uniform(0.25, 0.6) * rng.choice([-1, 1]),
                                                    rng.uniform(-0.5, 0.5), rng.uniform(0.1, 0.5)),
                         rng.uniform(-math.pi, math.pi)) for _ in range(2)]
        if all(e is not None for e in ends):
            return Problem(name, scene, robot, attachment, ends[0], ends[1])
    return None


def problems(per_kind: int, seed: int) -> list[Problem]:
    rng = np.random.default_rng(seed)
    out: list[Problem] = []
    makers = [thin_wall, narrow_passage] + [lambda r, n=n: shipped(r, n) for n in SHIPPED]
    for make in makers:
        found = 0
        while found < per_kind:
            p = make(rng)
            if p is not None:
                out.append(p)
                found += 1
    return out


def run(problem: Problem, config: PlannerConfig, waypoints: int, cache: Path) -> dict:
    sdf = SDF.build(problem.scene, cache_dir=cache)
    t0 = time.perf_counter()
    res = plan(problem.robot, [PlanProblem(problem.start, goal_q=problem.goal, sdf=sdf,
                                           attachment=problem.attachment, n_waypoints=waypoints, duration=3.0)],
               config)[0]
    forward_ms = 1000 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    cert = certify_path(problem.robot, problem.scene, res.q, attachment=problem.attachment)
    certify_ms = 1000 * (time.perf_counter() - t0)
    reached = res.goal_error.get("joint", 0.0) < 0.01
    false_free = False
    if cert.collision_free:
        model = FclRobot(problem.robot, problem.attachment)
        collide, _ = sweep(model, res.q.numpy(), problem.scene.obstacles, step=0.002, distance=False)
        false_free = bool(collide)
    return {"kind": problem.kind.split(" ")[0] if problem.kind.startswith(("thin", "passage")) else problem.kind,
            "detail": problem.kind, "success": bool(cert.collision_free and reached), "free": cert.collision_free,
            "planner_free": bool(res.collision_free), "false_free": false_free,
            "clearance_mm": 1000 * cert.min_clearance, "forward_ms": forward_ms, "certify_ms": certify_ms,
            "iterations": res.iterations}


# ------------------------------------------------------------------------------ exact bodies
EXAMPLES = [("ur5e_pick_place.script", "ur5e_pick_place.script.toml"), ("peg_in_hole.script", "peg_in_hole.script.toml"),
            ("pick_and_place.spi", "pick_and_place.toml"), ("peg_in_hole.spi", "peg_in_hole.toml")]


def example_checks(iterations: int, examples: list[tuple[str, str]] = EXAMPLES) -> list[float]:
    """ms of each certification in the output check of the shipped examples (each transpiled with
    ``iterations`` optimizer iterations; the check runs each motion of the output through
    ``certify_path``, timed here one call at a time)."""
    times: list[float] = []
    certify = output_check.certify_path

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return certify(*args, **kwargs)
        finally:
            times.append(1000 * (time.perf_counter() - t0))

    output_check.certify_path = timed
    try:
        for program, config in examples:
            job = load_job(ROOT / "examples" / program, JobOptions(config=str(ROOT / "examples" / config),
                                                                  iterations=iterations, write_program=False))
            job.optimize()
    finally:
        output_check.certify_path = certify
    return times


EXACT_CASES = [("ur5", "gripper", "cup"), ("ur5e", "mesh", "peg"), ("ur10e", "capsule", "wine_glass"),
               ("ur3e", "gripper", None), ("ur16e", "mesh", "cup"), ("ur20", "gripper", "peg")]


def _mesh_tool() -> Tool:
    """A flange plate, a box body and a cone given as a mesh."""
    cone = trimesh.creation.cone(0.02, 0.05)
    cone.apply_translation([0.0, 0.035, 0.10])
    shapes = [ToolShape("cylinder", (0.0375, 0.013), pose_matrix([0, 0, 0.0065, 0, 0, 0])),
              ToolShape("box", (0.09, 0.05, 0.07), pose_matrix([0, 0, 0.048, 0, 0, 0.3]))]
    return Tool(shapes, cone, name="mesh tool")


def exact_gap(n_configs: int, seed: int, cases: list[tuple[str, str, str | None]] = EXACT_CASES) -> dict:
    """Clearance against the FCL reference per (part, obstacle) on random configurations (half
    of them with the tool pointing down at the obstacles): the largest FCL - ours where FCL finds
    them apart, and the counts of pairs above FCL (beyond 1e-9 m) and of collisions missed."""
    rng = np.random.default_rng(seed)
    worst, above, missed, pairs = 0.0, 0, 0, 0
    for model, tool_kind, held_kind in cases:
        tcp = torch.eye(4, dtype=torch.float64)
        tcp[2, 3] = 0.15
        tool = {"gripper": lambda: Tool.preset("parallel_gripper"), "mesh": _mesh_tool,
                "capsule": lambda: Tool.assumed_capsule(tcp)}[tool_kind]()
        robot = Robot.ur(model, tcp_offset=tcp).with_tool(tool)
        held = OBJECTS[held_kind]() if held_kind else None
        reach = abs(robot.analytic_dh[1]) + abs(robot.analytic_dh[2])
        x = 0.5 * reach
        obstacles = [Obstacle("block", "box", make_pose((x, 0.1, 0.05)), (0.3, 0.2, 0.1)),
                     Obstacle("post", "cylinder", make_pose((x, -0.2, 0.15)), (0.04, 0.3)),
                     Obstacle("ball", "sphere", make_pose((0.8 * x, 0.3, 0.2)), (0.05,)),
                     Obstacle("engine", "mesh", make_pose((1.25 * x, 0.0, 0.06)),
                              mesh=load_scene(ROOT / "examples" / "scenes" / "engine_block.toml").obstacle("engine_block").mesh),
                     Obstacle("floor", "plane", make_pose((0.0, 0.0, -0.02)))]
        q = []
        while len(q) < n_configs // len(cases):
            if len(q) % 2:
                q.append(rng.uniform(-math.pi, math.pi, 6) * [1, 0.5, 0.8, 1, 1, 1] + [0, -1.2, 0, 0, 0, 0])
                continue
            target = (rng.uniform(0.6, 1.3) * x, rng.uniform(-0.25, 0.3), rng.uniform(0.12, 0.3))
            pose = np.eye(4)
            pose[:3, :3] = rotvec_to_matrix([math.pi, 0.0, 0.0]) @ rotvec_to_matrix([0.0, 0.0, rng.uniform(-3, 3)])
            pose[:3, 3] = target
            sol, ok = robot.inverse_kinematics(torch.from_numpy(pose), SEED_Q)
            if bool(ok):
                q.append(sol.numpy())
        q = np.array(q)
        clearance = Clearance(robot, Scene("cell", obstacles), held)
        n_parts = len(clearance.parts)
        groups = np.arange(n_parts * len(obstacles)).reshape(n_parts, len(obstacles))
        if "tool_tip" in clearance.parts:
            groups[clearance.parts.index("tool_tip")] = groups[clearance.parts.index("tool")]
        values = clearance.evaluate(q, groups, groups.size).values
        names = [o.name for o in obstacles]
        for n, row in enumerate(FclRobot(robot, held).pair_distances(q, obstacles)):
            for (part, obstacle), d in row.items():
                ours = float(values[n, groups[clearance.parts.index(part), names.index(obstacle)]])
                pairs += 1
                if d == -math.inf:
                    missed += ours > 0
                elif ours >= 0:    # (below 0 while FCL's surfaces are apart: wholly inside the closed mesh)
                    worst = max(worst, d - ours)
                    above += ours > d + 1e-9
    return {"pairs": pairs, "exact_gap_mm_max": round(1000 * worst, 4), "above_fcl": above, "missed_collisions": missed}


def _stats(ms: list[float]) -> tuple[float, float]:
    return round(statistics.median(ms), 1), round(float(np.percentile(ms, 90)), 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 problems per kind")
    ap.add_argument("--smoke", action="store_true",
                    help="1 problem per kind, one example at 1 iteration, 1 arm x 2 exact configurations (seconds)")
    ap.add_argument("--per-kind", type=int, default=12, help="problems per kind (5 kinds)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--waypoints", type=int, default=32, help="planner waypoints (the default is 32)")
    ap.add_argument("--exact-configs", type=int, default=240, help="random configurations for the exact-body check")
    ap.add_argument("--example-iterations", type=int, default=2, help="optimizer iterations per shipped example")
    args = ap.parse_args()
    per_kind = 1 if args.smoke else 2 if args.quick else args.per_kind
    examples = [e for e in EXAMPLES if e[0] == "peg_in_hole.script"] if args.smoke else EXAMPLES
    cases = EXACT_CASES[:1] if args.smoke else EXACT_CASES
    exact_configs = 2 if args.smoke else 60 if args.quick else args.exact_configs
    example_iterations = 1 if args.smoke else args.example_iterations
    torch.set_num_threads(1)
    config = PlannerConfig()
    with tempfile.TemporaryDirectory(prefix="spidp-safety-sdf-") as tmp, cpu_threads(1):
        rows = [run(p, config, args.waypoints, Path(tmp)) for p in problems(per_kind, args.seed)]
    kinds = sorted({r["kind"] for r in rows}, key=lambda k: [r["kind"] for r in rows].index(k))
    print(f"{'kind':<16} {'n':>3} {'success':>8} {'false free':>10} {'min clear mm':>12} {'fwd ms':>8} {'cert ms':>8}")
    for k in kinds:
        rs = [r for r in rows if r["kind"] == k]
        print(f"{k:<16} {len(rs):>3} {sum(r['success'] for r in rs):>4}/{len(rs):<3} {sum(r['false_free'] for r in rs):>10} "
              f"{min(r['clearance_mm'] for r in rs):12.1f} {statistics.median(r['forward_ms'] for r in rs):8.1f} "
              f"{statistics.median(r['certify_ms'] for r in rs):8.1f}")
    failures = [r["detail"] for r in rows if not r["success"]]
    if failures:
        print("not certified free or goal missed:", "; ".join(failures))
    plan_ms = _stats([r["certify_ms"] for r in rows])
    examples_ms = example_checks(example_iterations, examples)
    example_stats = _stats(examples_ms)
    exact = exact_gap(exact_configs, args.seed, cases)
    print(f"certification per motion: plans median {plan_ms[0]} ms, p90 {plan_ms[1]} ms ({len(rows)}); "
          f"shipped examples' output checks median {example_stats[0]} ms, p90 {example_stats[1]} ms ({len(examples_ms)})")
    print(f"exact bodies vs FCL ({exact['pairs']} pairs): at most {exact['exact_gap_mm_max']} mm below, "
          f"{exact['above_fcl']} above, {exact['missed_collisions']} collisions missed")
    out = {"problems": len(rows), "waypoints": args.waypoints, "seed": args.seed,
           "success_rate": round(sum(r["success"] for r in rows) / len(rows), 4),
           "false_free": sum(r["false_free"] for r in rows),
           "planner_free_but_not_certified": sum(r["planner_free"] and not r["free"] for r in rows),
           "median_forward_ms": round(statistics.median(r["forward_ms"] for r in rows), 1),
           "median_certify_ms": plan_ms[0], "p90_certify_ms": plan_ms[1],
           "examples_median_certify_ms": example_stats[0], "examples_p90_certify_ms": example_stats[1],
           "examples_motions": len(examples_ms), **exact,
           "min_clearance_mm": round(min(r["clearance_mm"] for r in rows), 2),
           "by_kind": {k: {"n": sum(r["kind"] == k for r in rows),
                           "success": sum(r["success"] for r in rows if r["kind"] == k)} for k in kinds}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
