"""SDF lookup benchmark: accuracy and speed of the two lookup methods, plus exact-checker speed.

Run: .venv/bin/python bench/sdf.py [--resolution 0.01] [--repeats 50] [--device cpu] [--smoke]
Prints a table and, last, one JSON line with every figure. ``--smoke`` (the test suite's run,
seconds): a 5 cm primitive grid, 2000 accuracy points, one query shape, 2 repeats, one build of
one example scene, the checker on 8 configurations and 4 lines once.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import sys


import torch

from spidp.planner.checker import check_trajectory, obstacle_distance
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, load_scene, make_pose, rotvec_to_matrix
from spidp.planner.sdf import METHODS, SDF

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = ((-1.0, -1.0, -0.1), (1.0, 1.0, 1.2))


def primitive_scene(resolution: float) -> Scene:
    return Scene("bench_primitives", [
        Obstacle("table", "box", make_pose((0.3, 0.0, -0.025)), (1.6, 1.2, 0.05)),
        Obstacle("crate", "box", make_pose((0.5, 0.2, 0.2), rotvec_to_matrix([0, 0, 0.5])), (0.2, 0.3, 0.4)),
        Obstacle("ball", "sphere", make_pose((-0.3, 0.4, 0.6)), (0.12,)),
        Obstacle("post", "cylinder", make_pose((0.1, -0.5, 0.4), rotvec_to_matrix([0.3, 0, 0])), (0.06, 0.6)),
    ], BOUNDS, resolution)


def exact_sdf_and_grad(scene: Scene, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.min([obstacle_distance(o, p) for o in scene.obstacles], axis=0)
    eps = 1e-6
    g = np.stack([(np.min([obstacle_distance(o, p + e) for o in scene.obstacles], axis=0)
                   - np.min([obstacle_distance(o, p - e) for o in scene.obstacles], axis=0)) / (2 * eps)
                  for e in np.eye(3) * eps], -1)
    return d, g


def accuracy(scene: Scene, sdf: SDF, n: int = 20000) -> dict:
    rng = np.random.default_rng(0)
    p = rng.uniform(np.array(BOUNDS[0]) + 0.02, np.array(BOUNDS[1]) - 0.02, size=(40 * n, 3))
    d_true = np.min([obstacle_distance(o, p) for o in scene.obstacles], axis=0)
    p = p[np.abs(d_true) < 0.10][:n]
    d_true, g_true = exact_sdf_and_grad(scene, p)
    out = {}
    for m in METHODS:
        d, g = sdf.query(torch.from_numpy(p), m)
        err = np.abs(d.numpy() - d_true)
        gn = g.numpy()
        cos = (gn * g_true).sum(-1) / np.maximum(np.linalg.norm(gn, axis=-1) * np.linalg.norm(g_true, axis=-1), 1e-12)
        angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        out[m] = {"dist_err_mean_mm": 1e3 * err.mean(), "dist_err_p99_mm": 1e3 * np.quantile(err, 0.99),
                  "dist_err_max_mm": 1e3 * err.max(), "grad_angle_mean_deg": angle.mean(),
                  "grad_angle_p99_deg": np.quantile(angle, 0.99), "n_points": len(p)}
    return out


def timed(fn, repeats: int, device: torch.device) -> float:
    for _ in range(3):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / repeats * 1e3


def speed(sdf: SDF, repeats: int, device: torch.device, shapes=((32, 60), (16, 32, 60))) -> dict:
    out = {}
    gen = torch.Generator().manual_seed(0)
    for shape in shapes:
        base = (torch.rand(shape + (3,), generator=gen, dtype=torch.float64) * torch.tensor([1.6, 1.6, 1.0], dtype=torch.float64)
                + torch.tensor([-0.8, -0.8, 0.0], dtype=torch.float64)).to(device)
        for dtype in (torch.float64, torch.float32):
            p = base.to(dtype)
            for m in METHODS:
                sdf.query(p, m)  # builds the per-dtype tensors (and the 26-neighbour field) once

                def forward():
                    with torch.no_grad():
                        sdf.query(p, m)

                def backward():
                    q = p.clone().requires_grad_(True)
                    d, g = sdf.query(q, m)
                    (d.sum() + g.sum()).backward()

                key = f"{m}_{'x'.join(map(str, shape))}_{str(dtype).split('.')[-1]}"
                out[key] = {"forward_ms": timed(forward, repeats, device),
                            "forward_backward_ms": timed(backward, repeats, device)}
    return out


def checker_speed(repeats: int = 3, configs: int = 40, lines: int = 20) -> dict:
    scene = load_scene(ROOT / "examples" / "scenes" / "engine_block.toml")
    block = scene.obstacle("engine_block")
    p = np.random.default_rng(1).normal(block.pose_np[:3, 3], 0.2, size=(4000, 3))
    t = time.perf_counter()
    obstacle_distance(block, p)
    mesh_ms = (time.perf_counter() - t) * 1e3
    # the problem-drawing workload of bench/planner.py: single configurations and straight lines
    robot = Robot.ur5()
    lo = torch.tensor([-math.pi, -2.6, -2.6, -math.pi, -math.pi, -math.pi], dtype=torch.float64)
    hi = torch.tensor([math.pi, -0.5, 2.6, math.pi, math.pi, math.pi], dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    qs = [lo + torch.rand(6, generator=g, dtype=torch.float64) * (hi - lo) for _ in range(configs + 2 * lines)]
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        for q in qs[:configs]:
            check_trajectory(robot, scene, q[None])
        for a, b in zip(qs[configs:configs + lines], qs[configs + lines:]):
            check_trajectory(robot, scene, torch.stack((a, b)), max_joint_step=0.02)
        runs.append(time.perf_counter() - t)
    return {"mesh_points": len(p), "mesh_faces": len(block.mesh.faces), "mesh_exact_ms": mesh_ms,
            "mesh_us_per_point": mesh_ms * 1e3 / len(p),
            f"check_{configs}_configs_{lines}_lines_s_median": statistics.median(runs), "check_repeats": repeats}


def build_figures(scene: Scene) -> dict:
    """Build time, traced peak of numpy/Python allocations during the build, cache-hit load."""
    with tempfile.TemporaryDirectory() as cache:
        tracemalloc.start()
        t = time.perf_counter()
        sdf = SDF.build(scene, cache_dir=cache)
        build_s = time.perf_counter() - t
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        del sdf
        tracemalloc.start()
        t = time.perf_counter()
        hit = SDF.build(scene, cache_dir=cache)
        d, _ = hit.query(torch.zeros(1000, 3, dtype=torch.float64))
        hit_ms = (time.perf_counter() - t) * 1e3
        hit_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert hit.from_cache
    return {"build_s": build_s, "build_traced_peak_mb": peak / 2**20, "grid_mb": hit.static.values.nbytes / 2**20,
            "cache_hit_ms": hit_ms, "cache_hit_traced_peak_mb": hit_peak / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--resolution", type=float, default=None, help="primitive grid (default 0.01 m, smoke 0.05)")
    ap.add_argument("--repeats", type=int, default=None, help="timed queries (default 50, smoke 2)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--build-repeats", type=int, default=None, help="builds per example scene (medians; default 3, smoke 1)")
    ap.add_argument("--smoke", action="store_true", help="small grid, few points and repeats, one example scene (seconds)")
    args = ap.parse_args()
    args.resolution = args.resolution or (0.05 if args.smoke else 0.01)
    args.repeats = args.repeats or (2 if args.smoke else 50)
    args.build_repeats = args.build_repeats or (1 if args.smoke else 3)
    scenes = ("table_cupboard",) if args.smoke else ("table_cupboard", "engine_block", "cluttered_cell")
    points, shapes, checks = (2000, ((32, 60),), (1, 8, 4)) if args.smoke else (20000, ((32, 60), (16, 32, 60)), (3, 40, 20))
    device = torch.device(args.device)
    scene = primitive_scene(args.resolution)
    t = time.perf_counter()
    sdf = SDF.build(scene, use_cache=False)
    build_s = time.perf_counter() - t
    build = {"primitive_grid_shape": list(sdf.static.shape), "primitive_build_s": build_s}
    for name in scenes:
        s = load_scene(ROOT / "examples" / "scenes" / f"{name}.toml")
        runs = [build_figures(s) for _ in range(args.build_repeats)]
        build[name] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    acc = accuracy(scene, sdf, points)
    spd = speed(sdf, args.repeats, device, shapes)
    chk = checker_speed(*checks)
    print(f"grid {sdf.static.shape} at {args.resolution} m, built in {build_s:.2f} s; device {device}")
    for m, a in acc.items():
        print(f"{m:11s} accuracy on {a['n_points']} points within 10 cm: |d err| mean {a['dist_err_mean_mm']:.3f} mm"
              f" p99 {a['dist_err_p99_mm']:.3f} max {a['dist_err_max_mm']:.3f} mm;"
              f" gradient angle mean {a['grad_angle_mean_deg']:.2f} p99 {a['grad_angle_p99_deg']:.2f} deg")
    for k, v in spd.items():
        print(f"{k:32s} forward {v['forward_ms']:7.3f} ms   forward+backward {v['forward_backward_ms']:7.3f} ms")
    print(f"exact mesh distance: {chk['mesh_points']} points x {chk['mesh_faces']} faces in {chk['mesh_exact_ms']:.1f} ms")
    print(f"check_trajectory, engine_block, {checks[1]} configurations + {checks[2]} straight lines: "
          f"{chk[f'check_{checks[1]}_configs_{checks[2]}_lines_s_median']:.2f} s (median of {chk['check_repeats']})")
    for k, v in build.items():
        if isinstance(v, dict):
            print(f"build {k} (median of {args.build_repeats}): {v['build_s']:.2f} s, traced peak "
                  f"{v['build_traced_peak_mb']:.1f} MB (grid {v['grid_mb']:.1f} MB); cache hit {v['cache_hit_ms']:.1f} ms, "
                  f"traced peak {v['cache_hit_traced_peak_mb']:.2f} MB")
        else:
            print(f"build {k}: {v}")
    print(f"peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print(json.dumps({"bench": "sdf", "resolution": args.resolution, "device": str(device),
                      "accuracy": acc, "speed": spd, "checker": chk, "build": build}, default=float))


if __name__ == "__main__":
    main()
