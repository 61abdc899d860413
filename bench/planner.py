"""DGPMP2-ND benchmark: a fixed, seeded set of UR5 problems in the example scenes.

Every problem has collision-free start and goal configurations (exact checker) and at least half
of them have a colliding straight-line initialization (exact checker); problems are drawn, seeded,
until that holds. Success = the plan is collision-free by the exact checker and the TCP ends within
1 mm / 0.01 rad of the goal. Prints a per-scene table and a final JSON line.

    .venv/bin/python bench/planner.py [--quick] [--per-scene N] [--unrolled-per-scene N]
                                      [--sdf-method {trilinear,gradmean26}] [--robot NAME]
                                      [--device cpu|cuda] [--batch 16[,256...]] [--profile]
                                      [--scenes table_cupboard,engine_block,cluttered_cell]

``--robot`` picks the arm (``Robot.ur(NAME)``, default the UR5; the JSON line then names it).
``--device`` plans there (problems are drawn and plans checked on the CPU); ``--batch`` gives the
batch sizes of the batched fwd+bwd timing (the first scene's problems, cycled). ``--profile``
prints where the forward plans spend their time (cProfile of one more pass). Drawn problems are
cached in bench/data/planner_problems.pt (per robot, scene and size; seeded per scene), so only the
first run pays for drawing with the exact checker. Each scene's distance field is released once
its plans are done (the batches load the first scene's again: one field in memory at a time).
"""
from __future__ import annotations

import argparse
import cProfile
import gc
import io
import json
import math
import pstats
import resource
import statistics
import sys
import time
from pathlib import Path


import torch

from spidp.lang.diagnostics import ConfigError
from spidp.planner.checker import check_trajectory, fixed_spheres
from spidp.planner.dgpmp2 import plan
from spidp.planner.problem import PlannerConfig, PlanProblem
from spidp.planner.threads import cpu_threads
from spidp.planner.lie import so3_log
from spidp.planner.robot import Robot
from spidp.planner.scene import load_scene
from spidp.planner.sdf import DEFAULT_METHOD, METHODS, SDF

ROOT = Path(__file__).resolve().parents[1]
SCENES = ["table_cupboard", "engine_block", "cluttered_cell"]
# Sampling box for configurations: base yaw anywhere, shoulder lifting the arm over the table,
# elbow either way, wrist joints moderate.
Q_LO = torch.tensor([-math.pi, -2.6, -2.6, -math.pi, -math.pi, -math.pi])
Q_HI = torch.tensor([math.pi, -0.5, 2.6, math.pi, math.pi, math.pi])


def draw_problems(robot, scene, sdf, n: int, gen: torch.Generator, max_draws: int = 4000):
    """n problems (start, goal) with free endpoints, at least half with a colliding straight line."""
    colliding, free = [], []
    need_coll = (n + 1) // 2
    for _ in range(max_draws):
        if len(colliding) >= need_coll and len(colliding) + len(free) >= n:
            break
        a, b = (Q_LO + torch.rand(6, generator=gen, dtype=torch.float64) * (Q_HI - Q_LO) for _ in range(2))
        if not endpoints_free(robot, scene, sdf, a, b):
            continue
        line_free = check_trajectory(robot, scene, torch.stack((a, b)), max_joint_step=0.02).collision_free
        if not line_free and len(colliding) < n - min(len(free), n - need_coll):
            colliding.append((a, b))
        elif line_free and len(free) < n - need_coll:
            free.append((a, b))
    probs = colliding + free
    if len(probs) < n or len(colliding) < need_coll:
        raise RuntimeError(f"could only draw {len(probs)} problems ({len(colliding)} colliding)")
    return probs[:n], len(colliding)


def endpoints_free(robot, scene, sdf, a, b) -> bool:
    """Start and goal free by the exact checker and by the planner's own SDF start/goal check
    (which raises InfeasibleError on a configuration it calls touching)."""
    if not all(check_trajectory(robot, scene, q[None]).collision_free for q in (a, b)):
        return False
    return float(sdf_clearance(robot, sdf, torch.stack((a, b)))) > 0


def sdf_clearance(robot, sdf, q):
    c, r = robot.spheres(q)
    d, _ = sdf.query(c)
    keep = torch.ones(r.shape[0], dtype=torch.bool)
    keep[torch.as_tensor(fixed_spheres(robot), dtype=torch.long)] = False
    return (d - r)[..., keep].min()


def goal_ok(robot, q_end, goal_q) -> bool:
    a, b = robot.tcp_pose(q_end), robot.tcp_pose(goal_q)
    pos = (a[:3, 3] - b[:3, 3]).norm().item()
    rot = so3_log(b[:3, :3].mT @ a[:3, :3]).norm().item()
    return pos < 1e-3 and rot < 0.01


def rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process in MB (Linux /proc; (0, peak) elsewhere)."""
    cur = 0.0
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    cur = int(line.split()[1]) / 1024
    except OSError:
        pass
    return cur, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, repeat: int = 3, device: torch.device = torch.device("cpu")) -> tuple[float, object]:
    """Median wall time (ms) of ``repeat`` calls, and the last result."""
    times, out = [], None
    for _ in range(repeat):
        out = None   # not kept while the next call runs (an unrolled plan's result holds its graph)
        sync(device)
        t = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3, out


def fwd_bwd(robot, problems, cfg):
    goals = [p.goal_q.clone().requires_grad_(True) for p in problems]
    ps = [PlanProblem(p.start, goal_q=g, sdf=p.sdf, n_waypoints=p.n_waypoints) for p, g in zip(problems, goals)]
    res = plan(robot, ps, cfg)
    loss = sum(r.q.sum() + 0.1 * r.qd.sum() for r in res)
    with cpu_threads(cfg.cpu_threads):  # the backward runs outside plan(): same thread setting
        loss.backward()
    return res


def load_or_draw(robot, name, scene, sdf, per_scene, gen, cache: Path | None):
    """The scene's problem pairs, from the cache file when it holds this robot, scene and size
    (the UR5's keys carry no robot name)."""
    data = torch.load(cache) if cache is not None and cache.exists() else {}
    key = f"{name}/{per_scene}" if robot.name == "ur5" else f"{robot.name}/{name}/{per_scene}"
    if key in data:
        pairs, n_coll = data[key]
        # a cache drawn for other spheres or scenes can hold endpoints that collide now: redraw
        if all(endpoints_free(robot, scene, sdf, a, b) for a, b in pairs):
            return [(a.clone(), b.clone()) for a, b in pairs], n_coll
        print(f"{key}: cached problems have colliding endpoints with this model; redrawing", file=sys.stderr)
    pairs, n_coll = draw_problems(robot, scene, sdf, per_scene, gen)
    if cache is not None:
        data[key] = (pairs, n_coll)
        cache.parent.mkdir(parents=True, exist_ok=True)
        torch.save(data, cache)
    return pairs, n_coll


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 problems per scene, for a smoke run")
    ap.add_argument("--per-scene", type=int, default=20)
    ap.add_argument("--unrolled-per-scene", type=int, default=None,
                    help="time the unrolled fwd+bwd on only the first N problems of each scene (default: all)")
    ap.add_argument("--cache", type=Path, default=ROOT / "bench" / "data" / "planner_problems.pt",
                    help="drawn problems are kept here (seeded; delete the file to redraw)")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--robot", default=None, help="UR model to plan for (default ur5)")
    ap.add_argument("--sdf-method", choices=METHODS, default=DEFAULT_METHOD,
                    help=f"SDF lookup for the planner's collision factor (default {DEFAULT_METHOD}); "
                         "problems are drawn with the default lookup either way")
    ap.add_argument("--device", default="cpu", help="torch device to plan on (cpu or cuda)")
    ap.add_argument("--batch", default="16", help="comma-separated batch sizes of the batched fwd+bwd (default 16)")
    ap.add_argument("--profile", action="store_true", help="print a cProfile of the forward plans")
    ap.add_argument("--scenes", default=",".join(SCENES), help=f"comma-separated scenes (default {','.join(SCENES)})")
    args = ap.parse_args()
    per_scene = 3 if args.quick else args.per_scene
    cache = None if args.no_cache else args.cache
    batches = [int(b) for b in args.batch.split(",") if b.strip()]
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device")
    torch.set_default_dtype(torch.float64)
    stages = {"imports": rss_mb()}
    try:
        robot = Robot.ur(args.robot or "ur5")
    except ConfigError as exc:
        raise SystemExit(str(exc)) from None
    planner_robot = robot.to(device=device)
    stages["robot"] = rss_mb()
    cfg = PlannerConfig(sdf_method=args.sdf_method)
    prof = cProfile.Profile() if args.profile else None
    t_start = time.perf_counter()
    rows, all_fwd, all_fb = [], [], {"implicit": [], "unrolled": []}
    iters_all, success_all, first_scene = [], [], None
    chosen = [n for n in args.scenes.split(",") if n]
    if not chosen or not set(chosen) <= set(SCENES):
        raise SystemExit(f"--scenes: known scenes are {', '.join(SCENES)}")
    for k_scene, name in enumerate(chosen):
        gen = torch.Generator().manual_seed(1234 + SCENES.index(name))
        scene = load_scene(ROOT / "examples" / "scenes" / f"{name}.toml")
        sdf = SDF.build(scene)
        try:
            pairs, n_coll = load_or_draw(robot, name, scene, sdf, per_scene, gen, cache)
        except RuntimeError as exc:
            raise SystemExit(f"{name}: {exc}") from None
        stages[f"sdf+problems {name}"] = rss_mb()
        field = sdf.to(device=device)
        probs = [PlanProblem(a.to(device), goal_q=b.to(device), sdf=field, n_waypoints=32) for a, b in pairs]
        if k_scene == 0:
            first_scene = (scene, pairs)
        succ, iters, fwd = [], [], []
        for p in probs:
            with torch.no_grad():
                ms, res = timed(lambda: plan(planner_robot, [p], cfg)[0], device=device)
            q = res.q.detach().cpu()
            exact = check_trajectory(robot, scene, q)
            succ.append(exact.collision_free and goal_ok(robot, q[-1], p.goal_q.cpu()))
            iters.append(res.iterations)
            fwd.append(ms)
        if prof is not None:
            with torch.no_grad():
                prof.enable()
                for p in probs:
                    plan(planner_robot, [p], cfg)
                prof.disable()
        for mode in ("implicit", "unrolled"):
            mcfg = PlannerConfig(grad_mode=mode, sdf_method=args.sdf_method)
            subset = probs if mode == "implicit" else probs[:args.unrolled_per_scene]  # None: all
            for p in subset:
                all_fb[mode].append(timed(lambda: fwd_bwd(planner_robot, [p], mcfg), device=device)[0])
        stages[f"single plans {name}"] = rss_mb()
        rows.append((name, len(probs), n_coll, sum(succ), statistics.median(iters), statistics.median(fwd)))
        all_fwd += fwd
        iters_all += iters
        success_all += succ
        sdf = field = probs = p = res = scene = None   # the scene's field is released
        gc.collect()
    timed_batches = {}
    # the batches cycle the first scene's problems, with its field mapped again (from the SDF cache)
    scene, pairs = first_scene
    field = SDF.build(scene).to(device=device)
    first_scene = [PlanProblem(a.to(device), goal_q=b.to(device), sdf=field, n_waypoints=32) for a, b in pairs]
    for size in batches:
        batch = [first_scene[k % len(first_scene)] for k in range(size)]
        timed_batches[size] = {}
        for m in ("implicit", "unrolled"):
            mcfg = PlannerConfig(grad_mode=m, sdf_method=args.sdf_method)
            timed_batches[size][m] = timed(lambda: fwd_bwd(planner_robot, batch, mcfg), device=device)[0]
            stages[f"batch{size} {m}"] = rss_mb()
    print(f"SDF lookup: {args.sdf_method}; device {device}")
    print(f"{'scene':16s} {'n':>3s} {'line-coll':>9s} {'success':>8s} {'med iters':>9s} {'med fwd ms':>10s}")
    for name, n, nc, s, it, ms in rows:
        print(f"{name:16s} {n:3d} {nc:9d} {s:5d}/{n:<2d} {it:9.0f} {ms:10.1f}")
    for size, t in timed_batches.items():
        print(f"batch of {size} fwd+bwd (median of 3): implicit {t['implicit']:.0f} ms, unrolled {t['unrolled']:.0f} ms")
    print("RSS by stage (MB, current / peak so far):")
    for k, (cur, hwm) in stages.items():
        print(f"  {k:28s} {cur:6.0f} / {hwm:6.0f}")
    if prof is not None:
        out = io.StringIO()
        stats = pstats.Stats(prof, stream=out)
        stats.sort_stats("cumulative").print_stats(30)
        stats.sort_stats("tottime").print_stats(20)
        print(out.getvalue())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({
        **({"robot": robot.name} if args.robot is not None else {}),
        "sdf_method": args.sdf_method,
        "device": str(device),
        "n_problems": len(success_all),
        "success_rate": round(sum(success_all) / len(success_all), 4),
        "median_forward_ms": round(statistics.median(all_fwd), 2),
        "median_fwd_bwd_ms": {m: round(statistics.median(v), 2) for m, v in all_fb.items()},
        "n_fwd_bwd_timed": {m: len(v) for m, v in all_fb.items()},
        **({"batch16_fwd_bwd_ms": {m: round(v, 1) for m, v in timed_batches[16].items()}, "batch_size": 16}
           if 16 in timed_batches else {}),
        "batch_fwd_bwd_ms": {str(b): {m: round(v, 1) for m, v in t.items()} for b, t in timed_batches.items()},
        "median_iterations": statistics.median(iters_all),
        "peak_rss_mb": round(peak, 1),
        "peak_rss_mb_by_stage": {k: round(v[1], 1) for k, v in stages.items()},
        "torch_threads_while_planning": cfg.cpu_threads,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }))


if __name__ == "__main__":
    main()
