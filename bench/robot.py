"""Time a UR arm's kinematics (fused FK vs pytorch-kinematics, Jacobians) and IK convergence.

Usage: python bench/robot.py [--robot NAME] [--smoke]  (default ur5; float64, CPU unless --device cuda).
Prints figures, then a JSON line (naming the robot when --robot is given). ``--smoke``: batch 32
only, 5 calls per timing (20 for the closed form), 20 IK targets, 2 single targets (the test
suite's run, seconds).
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import torch

from spidp.planner.attachments import Attachment
from spidp.planner.robot import IKRetry, Robot, ur_analytic_ik


def solve(robot: Robot, target: torch.Tensor, seed: torch.Tensor, extra: int) -> torch.Tensor:
    """IK from ``seed``, the failures retried from ``extra`` random seeds (spidp's one retry policy,
    as the planner retries a pose goal); whether each target converged."""
    q, ok = robot.inverse_kinematics(target, seed)
    bad = (~ok.reshape(-1)).nonzero().flatten()
    if extra and len(bad):
        _, ok2 = robot.retry_ik(target.reshape(-1, 4, 4)[bad], seed.reshape(-1, 6)[bad],
                                IKRetry(turns=0, random_seeds=extra))
        ok = ok.reshape(-1).index_copy(0, bad, ok2).reshape(ok.shape)
    return ok


def per_call_ms(fn, reps: int = 50) -> float:
    fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return 1000 * (time.perf_counter() - t0) / reps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (small ops stall on more)")
    ap.add_argument("--robot", default=None, help="UR model (default ur5)")
    ap.add_argument("--smoke", action="store_true", help="batch 32, 5 calls per timing, 20 IK targets (seconds)")
    args = ap.parse_args()
    batches, reps, n, n_single = ((32,), 5, 20, 2) if args.smoke else ((32, 512), 50, 200, 8)
    torch.set_num_threads(args.threads)
    robot = Robot.ur(args.robot or "ur5").to(device=args.device)
    chain = robot.chain.to(dtype=torch.float64, device=args.device)
    cup = Attachment.cup().to(device=args.device)
    g = torch.Generator().manual_seed(0)
    out: dict[str, float] = {}
    for batch in batches:
        q = ((torch.rand(batch, 6, generator=g, dtype=torch.float64) * 2 - 1) * math.pi).to(args.device)
        out[f"fk_ms_b{batch}"] = per_call_ms(lambda: robot.fk(q), reps)
        out[f"pk_fk_ms_b{batch}"] = per_call_ms(lambda: chain.forward_kinematics(q, end_only=False), reps)
        out[f"tcp_jacobian_ms_b{batch}"] = per_call_ms(lambda: robot.tcp_jacobian(q), reps)
        out[f"sphere_jacobian_ms_b{batch}"] = per_call_ms(lambda: robot.sphere_jacobian(q, cup), reps)
        print(f"batch {batch:4d}: fk {out[f'fk_ms_b{batch}']:.3f} ms (pytorch-kinematics all frames "
              f"{out[f'pk_fk_ms_b{batch}']:.3f} ms), tcp_jacobian {out[f'tcp_jacobian_ms_b{batch}']:.3f} ms, "
              f"sphere_jacobian ({robot.n_spheres}+{cup.radii.numel()} spheres) "
              f"{out[f'sphere_jacobian_ms_b{batch}']:.3f} ms")
    if robot.analytic_dh is not None:   # the closed form alone (all 8 branches), as the controller model calls it
        for batch in (1, 512):
            q = ((torch.rand(batch, 6, generator=g, dtype=torch.float64) * 2 - 1) * math.pi).to(args.device)
            flange = robot.tcp_pose(q) @ torch.linalg.inv(robot.tcp_offset.to(q))
            out[f"closed_form_ik_ms_b{batch}"] = per_call_ms(lambda: ur_analytic_ik(flange, robot.analytic_dh), 4 * reps)
        print(f"closed-form IK, 8 branches: {out['closed_form_ik_ms_b1']:.3f} ms for 1 pose, "
              f"{out['closed_form_ik_ms_b512']:.3f} ms for 512")
    q_true = ((torch.rand(n, 6, generator=g, dtype=torch.float64) * 2 - 1) * math.pi).to(args.device)
    target = robot.tcp_pose(q_true)
    seeds = ((torch.rand(n, 6, generator=g, dtype=torch.float64) * 2 - 1) * math.pi).to(args.device)
    robot.inverse_kinematics(target[:2], seeds[:2])   # warm-up: the first linalg call initialises LAPACK
    t0 = time.perf_counter()
    _, ok1 = robot.inverse_kinematics(target, seeds)
    t1 = time.perf_counter()
    ok5 = solve(robot, target, seeds, 4)
    t2 = time.perf_counter()
    out["ik_rate_random_seed"] = ok1.double().mean().item()
    out["ik_rate_random_seed_plus4"] = ok5.double().mean().item()
    out[f"ik_ms_{n}_targets"] = 1000 * (t1 - t0)
    out[f"ik_ms_{n}_targets_5_seeds"] = 1000 * (t2 - t1)
    singles = {"one_seed": [], "16_random_seeds": []}
    for _ in range(n_single):   # one target at a time, as the planner and the skills call it
        tgt = robot.tcp_pose(((torch.rand(6, generator=g, dtype=torch.float64) * 2 - 1) * math.pi).to(args.device))
        seed = ((torch.rand(6, generator=g, dtype=torch.float64) * 2 - 1) * math.pi).to(args.device)
        for key, extra in (("one_seed", 0), ("16_random_seeds", 16)):
            t0 = time.perf_counter()
            solve(robot, tgt, seed, extra)
            singles[key].append(1000 * (time.perf_counter() - t0))
    for key, v in singles.items():
        out[f"ik_ms_single_target_{key}_median"] = statistics.median(v)
    print(f"IK, one target at a time (median of {n_single}): one seed {out['ik_ms_single_target_one_seed_median']:.1f} ms, "
          f"16 random seeds {out['ik_ms_single_target_16_random_seeds_median']:.1f} ms "
          f"(closed-form UR seeds: {getattr(robot, 'analytic_dh', None) is not None})")
    print(f"IK, {n} random targets from one random seed each: {100 * out['ik_rate_random_seed']:.1f} % converged "
          f"({out[f'ik_ms_{n}_targets']:.0f} ms); with 4 extra random seeds: "
          f"{100 * out['ik_rate_random_seed_plus4']:.1f} % ({out[f'ik_ms_{n}_targets_5_seeds']:.0f} ms)")
    named = {"robot": robot.name} if args.robot is not None else {}
    print(json.dumps({"bench": "robot", **named, "device": args.device, "threads": args.threads, **out}))


if __name__ == "__main__":
    main()
