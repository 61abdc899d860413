"""A planner worker for ``compare_commits.py --paired``: it plans the planner bench's problems with
the ``spidp`` its PYTHONPATH holds, one request at a time, so that two trees' workers can take
turns problem by problem and the machine's drift falls on both alike.

    python bench/paired_worker.py PROBLEMS_FILE PER_SCENE SCENE[,SCENE...]

It prints ``ready N`` (N problems) once loaded, then answers each line on stdin with one line, the
wall time in ms: ``fwd K`` (problem K planned without gradients), ``implicit K`` (planned with the
implicit gradient and its backward, as ``bench/planner.py``'s fwd+bwd) or ``batch SIZE`` (the
first scene's problems cycled to SIZE, implicit fwd+bwd). Only the API that the issue's base
(2ad86fe) has too is used.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from spidp.planner.dgpmp2 import cpu_threads, plan
from spidp.planner.robot import Robot
from spidp.planner.scene import load_scene
from spidp.planner.sdf import SDF

try:
    from spidp.planner.problem import PlannerConfig, PlanProblem
except ImportError:   # before issue 17's split (2ad86fe) they lived in dgpmp2
    from spidp.planner.dgpmp2 import PlannerConfig, PlanProblem

ROOT = Path(__file__).resolve().parents[1]


def fwd_bwd(robot: Robot, problems: list, cfg: PlannerConfig) -> None:
    goals = [p.goal_q.clone().requires_grad_(True) for p in problems]
    res = plan(robot, [PlanProblem(p.start, goal_q=g, sdf=p.sdf, n_waypoints=p.n_waypoints)
                       for p, g in zip(problems, goals)], cfg)
    loss = sum(r.q.sum() + 0.1 * r.qd.sum() for r in res)
    with cpu_threads(cfg.cpu_threads):
        loss.backward()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problems", type=Path, help="bench/planner.py's problem cache (bench/data/planner_problems.pt)")
    ap.add_argument("per_scene", type=int, help="problems per scene (a size the cache holds: 3 or 20)")
    ap.add_argument("scenes", help="comma-separated scenes of examples/scenes")
    args = ap.parse_args()
    cache, per_scene, scenes = args.problems, args.per_scene, args.scenes.split(",")
    torch.set_default_dtype(torch.float64)
    robot = Robot.ur("ur5")
    data = torch.load(cache)
    problems, first = [], []
    for name in scenes:
        sdf = SDF.build(load_scene(ROOT / "examples" / "scenes" / f"{name}.toml"))
        pairs, _ = data[f"{name}/{per_scene}"]
        these = [PlanProblem(a, goal_q=b, sdf=sdf, n_waypoints=32) for a, b in pairs]
        problems += these
        first = first or these
    forward, implicit = PlannerConfig(), PlannerConfig(grad_mode="implicit")
    with torch.no_grad():
        plan(robot, problems[:1], forward)   # warm: caches, lazy imports
    print(f"ready {len(problems)}", flush=True)
    for line in sys.stdin:
        what, arg = line.split()
        k = int(arg)
        t = time.perf_counter()
        if what == "fwd":
            with torch.no_grad():
                plan(robot, [problems[k]], forward)
        elif what == "implicit":
            fwd_bwd(robot, [problems[k]], implicit)
        elif what == "batch":
            fwd_bwd(robot, [first[i % len(first)] for i in range(k)], implicit)
        else:
            raise SystemExit(f"unknown request {what!r}")
        print(f"{(time.perf_counter() - t) * 1e3:.4f}", flush=True)


if __name__ == "__main__":
    main()
