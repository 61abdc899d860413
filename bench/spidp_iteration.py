"""SPI-DP benchmark: the cost of one outer iteration and of full optimizations.

(1) A 15-skill program with 5 planned motions in the table_cupboard scene
    (bench/data/spidp/cupboard_15.spi): its targets are checked for IK reachability and
    collision-freeness (exact checker), then it is loaded with ``spidp.load_job`` and
    one outer iteration (shadow forward + objectives, then backward) is timed: median of several
    after a warm-up, forward and backward separately. ``--batch K`` runs K copies of the program's
    values at once (K plans per planned motion), ``--device`` puts the job on that device.
    Every iteration runs on slightly other values (the initial ones moved by 1e-4 per iteration),
    as an optimizer's do, so that what the free values reach is computed afresh each time;
    ``--same-values`` repeats the initial values instead, so that everything is reused that the
    shadow program remembers for unchanged inputs (``spidp.shadow.memo``): a flattering figure.
(2) ``LoadedJob.optimize`` on each shipped example program with its own config
    (examples/peg_in_hole.script with examples/peg_in_hole.script.toml, examples/pick_and_place.spi
    with examples/pick_and_place.toml), printing objective before/after and wall time.

Prints a table and ends with one JSON line. ``--iteration-only`` times (1) alone (what
bench/compare_commits.py runs against another commit's spidp); ``--smoke`` is the seconds-long
run of the test suite (one timed iteration, one example at one optimizer iteration).

    .venv/bin/python bench/spidp_iteration.py [--quick] [--smoke] [--iteration-only] [--iterations N]
                                              [--repeats N] [--warmup N] [--batch K] [--device cpu|cuda]
                                              [--profile] [--same-values]
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import pstats
import statistics
import time
from pathlib import Path

import torch

import spidp
from spidp.params.defaults import HOME_Q
from spidp.planner.checker import check_trajectory
from spidp.planner.lie import so3_exp
# Attachment through spidp.planner.robot: bench/compare_commits.py runs this script on 2ad86fe's
# package too, which defines it there (spidp.planner.attachments came later)
from spidp.planner.robot import Attachment, Robot
from spidp.planner.scene import load_scene
from spidp.shadow.objectives import evaluate

ROOT = Path(__file__).resolve().parents[1]
PROGRAM = ROOT / "bench" / "data" / "spidp" / "cupboard_15.spi"
SCENE = ROOT / "examples" / "scenes" / "table_cupboard.toml"
EXAMPLES = {
    "peg_in_hole": (ROOT / "examples" / "peg_in_hole.script", ROOT / "examples" / "peg_in_hole.script.toml"),
    "pick_and_place": (ROOT / "examples" / "pick_and_place.spi", ROOT / "examples" / "pick_and_place.toml"),
}
TARGET_S = 1.0


def pose_matrix(values) -> torch.Tensor:
    t = torch.eye(4, dtype=torch.float64)
    t[:3, :3] = so3_exp(torch.tensor(values[3:], dtype=torch.float64))
    t[:3, 3] = torch.tensor(values[:3], dtype=torch.float64)
    return t


def check_targets(job) -> list[tuple[str, bool, bool, bool]]:
    """Every pose declared in the program, in source order, solved by IK seeded from the previous
    one (starting at the UR5 home pose): (name, reachable, free without object, free holding
    the cup). Grasp/place poses touch the table with the cup, which is expected."""
    robot = Robot.ur5()
    scene = load_scene(str(SCENE))
    rows = []
    q = torch.tensor(HOME_Q, dtype=torch.float64)
    for p in job.params:
        if p.kind != "pose" or p.value is None:
            continue
        sol, ok = robot.inverse_kinematics(pose_matrix(p.value)[None], q[None])
        free = check_trajectory(robot, scene, sol).collision_free
        held = check_trajectory(robot, scene, sol, attachment=Attachment.cup()).collision_free
        rows.append((p.name, bool(ok), free, held))
        if bool(ok):
            q = sol[0]
    return rows


def free_values(job, batch: int, device: torch.device, step: float = 0.0) -> dict[str, torch.Tensor]:
    """The free parameters' initial values, ``batch`` copies of each, as leaves; ``step`` moves
    every element that its bounds let move by that much (an optimizer step's size)."""
    out = {}
    for p in job.free:
        x = torch.as_tensor(p.initial(), dtype=torch.float64)
        if step and p.bounds is not None:
            x = x + step * (torch.as_tensor(p.bounds[1], dtype=torch.float64) > torch.as_tensor(p.bounds[0]))
        out[p.name] = x.to(device)[None].expand(batch, *x.shape).clone().requires_grad_(True)
    return out


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_iteration(job, repeats: int, warmup: int, batch: int, device: torch.device,
                   moving: bool = True) -> tuple[list[float], list[float], float, int]:
    """(forward times, backward times, last objective, planned motions) of outer iterations;
    ``moving``: every iteration on other values (initial + i * 1e-4 in every element its bounds
    let move), so that whatever the free values reach is computed afresh each time, as in an
    optimization (``spidp.shadow.memo`` reuses only what they do not reach); else all on the
    initial values."""
    fwd, bwd = [], []
    total = traj = None
    world = job.world()
    q0 = world.start_q.expand(batch, -1)
    for i in range(warmup + repeats):
        values = free_values(job, batch, device, 1e-4 * i if moving else 0.0)
        sync(device)
        t0 = time.perf_counter()
        traj = world.shadow.forward(values, q0)
        total, _ = evaluate(traj, world.shadow.ctx, job.weights, world.objectives)
        sync(device)
        t1 = time.perf_counter()
        total.sum().backward()
        sync(device)
        t2 = time.perf_counter()
        grads = [v.grad for v in values.values() if v.grad is not None]   # grip_force has no effect
        if not grads or any(not bool(torch.isfinite(g).all()) for g in grads):
            raise RuntimeError("the backward pass gave no or non-finite gradients")
        if i >= warmup:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
    planned = sum(1 for s in traj.segments if getattr(s, "plan", None) is not None)
    return fwd, bwd, float(total.detach()[0]), planned


def profile_iteration(job, device: torch.device, top: int = 30) -> str:
    values = free_values(job, 1, device)
    world = job.world()
    prof = cProfile.Profile()
    prof.enable()
    traj = world.shadow.forward(values, world.start_q.expand(1, -1))
    total, _ = evaluate(traj, world.shadow.ctx, job.weights, world.objectives)
    total.sum().backward()
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(top)
    return out.getvalue()


def run_example(program_path: Path, config_path: Path, iterations: int) -> dict:
    job = spidp.load_job(program_path, spidp.JobOptions(config=config_path, iterations=iterations,
                                                        write_program=False))
    t0 = time.perf_counter()
    result = job.optimize().optimization
    wall = time.perf_counter() - t0
    return {"objective_before": result.objective_before, "objective_after": result.objective_after,
            "wall_s": wall, "iterations": result.iterations, "stop": result.stop_reason,
            "free": len(job.free), "cycle_time_before": result.cycle_time_before,
            "cycle_time_after": result.cycle_time_after}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and iterations")
    ap.add_argument("--smoke", action="store_true",
                    help="seconds: one timed iteration, the first example at one optimizer iteration")
    ap.add_argument("--iteration-only", action="store_true", help="time the outer iteration only (1)")
    ap.add_argument("--repeats", type=int, default=None, help="timed outer iterations (default 7, quick 3)")
    ap.add_argument("--iterations", type=int, default=None, help="optimizer iterations (default 30, quick 10)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed iterations first (default 1, smoke 0)")
    ap.add_argument("--batch", type=int, default=1, help="copies of the program's values per iteration (default 1)")
    ap.add_argument("--device", default="cpu", help="torch device of the job (cpu or cuda)")
    ap.add_argument("--profile", action="store_true", help="print a cProfile of one outer iteration")
    ap.add_argument("--same-values", action="store_true",
                    help="repeat the initial values every iteration instead of moving them a little as an "
                         "optimizer does (what is remembered for unchanged inputs is then reused: flattering)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch.set_num_threads for the timed iterations (default 1, as the optimizer runs)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    repeats = args.repeats or (1 if args.smoke else 3 if args.quick else 7)
    iterations = args.iterations if args.iterations is not None else (1 if args.smoke else 10 if args.quick else 30)
    warmup = args.warmup if args.warmup is not None else 0 if args.smoke else 1

    t0 = time.perf_counter()
    job = spidp.load_job(PROGRAM, spidp.JobOptions(scene=SCENE, write_program=False, device=args.device))
    prep_s = time.perf_counter() - t0
    print(f"program {PROGRAM.relative_to(ROOT)}: free {', '.join(p.name for p in job.free)}; prepare {prep_s:.2f} s; "
          f"device {device}, batch {args.batch}")
    if not args.iteration_only and not args.smoke:
        print(f"{'pose':<10} {'IK':>4} {'free':>5} {'w/ cup':>7}")
        for name, ok, free, held in check_targets(job):
            print(f"{name:<10} {'ok' if ok else 'FAIL':>4} {'yes' if free else 'NO':>5} {'yes' if held else 'no':>7}")

    fwd, bwd, obj, planned = time_iteration(job, repeats, warmup, args.batch, device, not args.same_values)
    f_med, b_med = statistics.median(fwd), statistics.median(bwd)
    outer = statistics.median([f + b for f, b in zip(fwd, bwd)])
    print()
    print(f"outer iteration, {planned} planned motions ({repeats} timed after {warmup} warm-up, "
          f"torch threads {torch.get_num_threads()}{', the same values' if args.same_values else ', moving values'}):")
    print(f"  {'':<10} {'median s':>9} {'min s':>7} {'max s':>7}")
    for label, xs in (("forward", fwd), ("backward", bwd), ("total", [f + b for f, b in zip(fwd, bwd)])):
        print(f"  {label:<10} {statistics.median(xs):9.3f} {min(xs):7.3f} {max(xs):7.3f}")
    print(f"  objective {obj:.4f}; target outer <= {TARGET_S} s: {'met' if outer <= TARGET_S else 'MISSED'}")
    if args.profile:
        print(profile_iteration(job, device))

    examples = {}
    chosen = {} if args.iteration_only else dict(list(EXAMPLES.items())[:1]) if args.smoke else EXAMPLES
    if chosen:
        print()
        print(f"{'example':<16} {'free':>4} {'iters':>5} {'stop':>10} {'obj before':>11} {'obj after':>10} "
              f"{'cycle s':>15} {'wall s':>7}")
    for name, (prog, cfg) in chosen.items():
        r = run_example(prog, cfg, iterations)
        examples[name] = r
        print(f"{name:<16} {r['free']:>4} {r['iterations']:>5} {r['stop']:>10} {r['objective_before']:11.4f} "
              f"{r['objective_after']:10.4f} {r['cycle_time_before']:6.2f} -> {r['cycle_time_after']:5.2f} "
              f"{r['wall_s']:7.2f}")
    out = {"outer_iteration_s": round(outer, 4), "forward_s": round(f_med, 4), "backward_s": round(b_med, 4),
           "moving": not args.same_values, "batch": args.batch, "device": str(device), "planned_motions": planned,
           "examples": {n: {k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v)
                            for k, v in r.items() if k in ("objective_before", "objective_after", "wall_s")}
                        for n, r in examples.items()}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
