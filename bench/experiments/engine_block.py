"""Experiment 3 of the SPI-DP paper in simulation: engine block poka-yoke, with baselines.

The program (bench/experiments/data/engine_block.spi, config engine_block.toml next to it) inserts
a peg into each of the three holes of the engine block (examples/scenes/engine_block.toml: 10, 12
and 16 mm; the block sits on a linear axis and is offset uniformly by up to +-4 mm along y in
every run): a planned, collision-free MoveArm to a fixed pose above the hole, a linear Approach
to the search pose, SpiralSearch, Insert, Depart. Free (absolute bounds in the program): the
search pose's x and y per hole, the spiral extents, contact force, search speed and pitch per
hole, and the pushing force.

Part 1 (the paper's Table I). Per trial i: the initial values are drawn uniformly inside the
declared bounds with ``numpy.random.default_rng(INIT_SEED + i)``; that program is written out
(spidp.backend.emit) and parsed again, prepared (spidp.pipeline.prepare) and optimized with SPI-DP
(spidp.optimizer.optimize). Both the initial and the optimized program (each with the via-point
blocks of its planned transfers, as spidp-transpile writes them) run on the stochastic executor
(spidp.executor, independent of the shadow skills) with the trial's evaluation seed
EVAL_SEED + i. Per hole: found (SpiralSearch succeeded) and the search duration.

Part 2 (baselines). On the shadow objective of the first trials' initial programs: SPI-DP, CMA-ES
(the ``cma`` package, in the same normalized [0, 1] coordinates, the initial values as its mean)
and random search (uniform in the bounds, the initial values first), each with the same
wall-clock budget (SPI-DP's own wall time for ``--iterations``) and the same seed. Traces of the
best objective over time go to bench/experiments/data/engine_block_baselines.csv and .png; the
final result of each is run on the executor with ``--baseline-evals`` evaluation seeds.

Seeds: evaluation uses init seeds INIT_SEED + i and executor seeds EVAL_SEED + i. The settings
(iterations, lr, objective weights, the program's ranges) were developed with ``--tune``, which
uses the separate streams TUNE_INIT_SEED + i and TUNE_EVAL_SEED + i.

    .venv/bin/python bench/experiments/engine_block.py [--trials N] [--quick] [--iterations N]
        [--baseline-trials N] [--tune] [--no-doc]

Prints the tables, writes docs/results-engine-block.md (unless --no-doc or --tune) and ends
with one JSON line.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace


import numpy as np
import torch

from spidp.emit.values import emit
from spidp.emit.writer import render
from spidp.params.config import load_config
from spidp.executor import ExecutorConfig, execute
from spidp.shadow.objectives import evaluate
from spidp.optimize.optimizer import _bounds, optimize
from spidp.app.job import prepare
from spidp.planner.dgpmp2 import cpu_threads
from spidp.plugins.manager import frontend_for
from spidp.app.run import check_planned, planned_blocks, rounded

_HERE = Path(__file__).resolve().parent
ROOT = _HERE.parents[1]
DATA = _HERE / "data"
PROGRAM = DATA / "engine_block.spi"
CONFIG = DATA / "engine_block.toml"
DOC = ROOT / "docs" / "results-engine-block.md"
HOLES = ("hole_10mm", "hole_12mm", "hole_16mm")
INIT_SEED, EVAL_SEED = 0, 10_000            # evaluation streams
TUNE_INIT_SEED, TUNE_EVAL_SEED = 500, 20_000  # used while developing the settings (--tune)
PAPER = {"found_before": [6, 6, 7], "found_after": [11, 10, 20],
         "duration_before": [2.29, 1.95, 1.97], "duration_after": [1.39, 0.77, 0.48]}


def parse(text: str):
    return frontend_for(str(PROGRAM)).parse(text, str(PROGRAM))


class Experiment:
    """The base program, its config and scene; helpers shared by both parts."""

    def __init__(self, iterations: int, lr: float | None = None) -> None:
        self.config = load_config(str(CONFIG))
        self.base = parse(PROGRAM.read_text())
        self.overrides = {"iterations": iterations, "progress": False}
        if lr is not None:
            self.overrides["lr"] = lr
        job = self.job(self.base)
        self.scene = job.scene
        self.task = dict(job.shadow.ctx.task)
        self.free_bounds = {p.name: p.bounds for p in job.free}
        self.params = job.params
        self.robot = job.shadow.ctx.robot   # UR5 with the config's TCP (the peg tip): the executor uses it too

    def job(self, program, **overrides):
        return prepare(program, self.config, optimizer_overrides={**self.overrides, **overrides})

    def draw(self, seed: int) -> dict[str, list[float]]:
        """Initial values uniform inside the declared bounds (rounded as spidp writes them)."""
        rng = np.random.default_rng(seed)
        out = {}
        for name, (lo, hi) in self.free_bounds.items():
            vals = [float(a + (b - a) * rng.random()) if b > a else float(a) for a, b in zip(lo, hi)]
            out[name] = rounded(vals, (lo, hi))
        return out

    def program_with(self, values: dict[str, list[float]]):
        """The base program with ``values`` written in, parsed again."""
        return parse(emit(self.base, {k: v for k, v in values.items()}, self.params))

    def output_text(self, job, values: dict[str, list[float]]) -> str:
        """What spidp-transpile would write for ``values``: the numbers plus the via-point blocks
        of the planned transfers (so the executor runs the planned, collision-free paths)."""
        values = {p.name: rounded(values[p.name], p.bounds) for p in job.free}
        res = SimpleNamespace(values=values)
        t = {n: torch.as_tensor(v, dtype=torch.float64)[None] for n, v in values.items()}
        with torch.no_grad(), cpu_threads(1):
            traj = job.shadow.forward(t, job.start_q[None])
            checks = check_planned(job, res, traj)
            blocks = planned_blocks(job, res, traj, checks) if all(c["collision_free"] for c in checks) else []
        return render(job.program, job.params, values, blocks)

    def execute(self, text: str, seed: int) -> dict:
        # one torch thread: the executor's small IK batches ran 6-20x faster so on the loaded 2-core machine
        with cpu_threads(1):
            ex = execute(parse(text), self.scene, self.task, seed=seed, robot=self.robot,
                         config=ExecutorConfig(stop_on_failure=False))
        searches = [s for s in ex.statements if s.name == "SpiralSearch"]
        found = [bool(s.success) for s in searches] + [False] * (len(HOLES) - len(searches))
        dur = [float(s.duration) for s in searches] + [math.nan] * (len(HOLES) - len(searches))
        return {"found": found, "duration": dur, "success": bool(ex.success), "cycle_time": float(ex.cycle_time),
                "collision_free": bool(ex.collision_free)}


# ---------------------------------------------------------------- part 1: Table I
def run_trial(exp: Experiment, init_seed: int, eval_seed: int) -> dict:
    init = exp.draw(init_seed)
    job = exp.job(exp.program_with(init), seed=init_seed)
    res = optimize(job.shadow, job.free, job.start_q, job.weights, job.objectives, job.optimizer)
    before = exp.execute(exp.output_text(job, init), eval_seed)
    after = exp.execute(exp.output_text(job, res.values), eval_seed)
    return {"init_seed": init_seed, "eval_seed": eval_seed, "before": before, "after": after,
            "objective": [res.objective_before, res.objective_after],
            "predicted_success": [res.success_before, res.success_after],
            "predicted_cycle_time": [res.cycle_time_before, res.cycle_time_after],
            "iterations": res.iterations, "wall_s": res.wall_s}


def table_one(trials: list[dict]) -> dict:
    n = len(trials)
    out = {"trials": n}
    for when in ("before", "after"):
        out[f"found_{when}"] = [sum(t[when]["found"][h] for t in trials) for h in range(len(HOLES))]
        out[f"duration_{when}"] = [statistics.fmean(t[when]["duration"][h] for t in trials) for h in range(len(HOLES))]
        out[f"duration_found_{when}"] = [
            statistics.fmean(d) if (d := [t[when]["duration"][h] for t in trials if t[when]["found"][h]]) else None
            for h in range(len(HOLES))]
        out[f"program_success_{when}"] = sum(t[when]["success"] for t in trials)
        out[f"cycle_time_{when}"] = statistics.median(t[when]["cycle_time"] for t in trials)
    return out


# ---------------------------------------------------------------- part 2: baselines
class ShadowObjective:
    """The SPI-DP objective of a job as a function of normalized parameters u in [0, 1]^d
    (batched: one row per candidate), evaluated without gradients."""

    def __init__(self, job) -> None:
        self.job = job
        lo, hi, x0 = _bounds(job.free, job.shadow.ctx)
        self.lo, self.width = lo, hi - lo
        self.active = (self.width > 0).nonzero().flatten()
        self.u0 = torch.where(self.width > 0, (x0 - lo) / torch.where(self.width > 0, self.width, 1.0), 0.0)
        self.sizes = [p.size for p in job.free]

    @property
    def dim(self) -> int:
        return int(self.active.numel())

    def full(self, z: np.ndarray) -> torch.Tensor:
        """Active coordinates (k, dim) -> all coordinates (k, n)."""
        u = self.u0.expand(len(z), -1).clone()
        u[:, self.active] = torch.as_tensor(np.clip(z, 0.0, 1.0), dtype=u.dtype)
        return u

    def values(self, z: np.ndarray) -> dict[str, list[float]]:
        x = self.lo + self.full(z[None])[0] * self.width
        return {p.name: c.tolist() for p, c in zip(self.job.free, torch.split(x, self.sizes))}

    def __call__(self, z: np.ndarray) -> np.ndarray:
        x = self.lo + self.full(z) * self.width
        vals = {p.name: c for p, c in zip(self.job.free, torch.split(x, self.sizes, dim=-1))}
        with torch.no_grad():
            traj = self.job.shadow.forward(vals, self.job.start_q.expand(len(z), -1))
            total, _ = evaluate(traj, self.job.shadow.ctx, self.job.weights, self.job.objectives)
        f = total.cpu().numpy().astype(float)
        return np.where(np.isfinite(f), f, np.inf)


def run_cma(obj: ShadowObjective, budget_s: float, seed: int):
    import cma

    z0 = obj.u0[obj.active].cpu().numpy()
    es = cma.CMAEvolutionStrategy(z0, 0.25, {"bounds": [0.0, 1.0], "seed": seed + 1, "verbose": -9})
    t0 = time.perf_counter()
    f0 = obj(z0[None])   # the initial values first, as for random search
    best, best_z, trace, count = float(f0[0]), z0, [(time.perf_counter() - t0, float(f0[0]))], 1
    while time.perf_counter() - t0 < budget_s:
        zs = es.ask()
        f = obj(np.asarray(zs))
        es.tell(zs, [float(v) if np.isfinite(v) else 1e12 for v in f])
        count += len(zs)
        j = int(np.argmin(f))
        if f[j] < best:
            best, best_z = float(f[j]), np.asarray(zs[j])
        trace.append((time.perf_counter() - t0, best))
    return trace, best_z, count


def run_random(obj: ShadowObjective, budget_s: float, seed: int, batch: int = 8):
    rng = np.random.default_rng(seed)
    z0 = obj.u0[obj.active].cpu().numpy()
    t0 = time.perf_counter()
    f0 = obj(z0[None])
    best, best_z, trace, count = float(f0[0]), z0, [(time.perf_counter() - t0, float(f0[0]))], 1
    while time.perf_counter() - t0 < budget_s:
        zs = rng.random((batch, obj.dim))
        f = obj(zs)
        count += batch
        j = int(np.argmin(f))
        if f[j] < best:
            best, best_z = float(f[j]), zs[j]
        trace.append((time.perf_counter() - t0, best))
    return trace, best_z, count


def run_baselines(exp: Experiment, trial: int, evals: int, budget_s: float | None) -> dict:
    init_seed = INIT_SEED + trial
    init = exp.draw(init_seed)
    program = exp.program_with(init)
    out = {"trial": trial, "init_seed": init_seed, "methods": {}}
    # SPI-DP, traced per iteration (its history is the best objective after each iteration)
    job = exp.job(program, seed=init_seed)
    t0 = time.perf_counter()
    res = optimize(job.shadow, job.free, job.start_q, job.weights, job.objectives, job.optimizer)
    spidp_s = time.perf_counter() - t0
    budget = spidp_s if budget_s is None else budget_s
    per_it = spidp_s / max(1, len(res.history))
    # SPI-DP: one forward + backward pass per iteration, plus the final forward pass
    finals = {"SPI-DP": ([(per_it * (i + 1), h) for i, h in enumerate(res.history)], res.values, job,
                         len(res.history))}
    with cpu_threads(1):   # as optimize() runs: one torch thread
        for name, fn in (("CMA-ES", run_cma), ("random search", run_random)):
            job_b = exp.job(program, seed=init_seed)
            obj = ShadowObjective(job_b)
            trace, z, count = fn(obj, budget, init_seed)
            finals[name] = (trace, obj.values(z), job_b, count)
    for name, (trace, values, job_m, count) in finals.items():
        text = exp.output_text(job_m, values)
        runs = [exp.execute(text, EVAL_SEED + trial * 100 + e) for e in range(evals)]
        out["methods"][name] = {
            "trace": trace, "objective": trace[-1][1], "evaluations": count,
            "executor_success": sum(r["success"] for r in runs) / len(runs),
            "holes_found": statistics.fmean(sum(r["found"]) for r in runs),
            "search_duration_s": statistics.fmean(statistics.fmean(r["duration"]) for r in runs),
            "cycle_time_s": statistics.median(r["cycle_time"] for r in runs)}
    out["budget_s"] = budget
    return out


def write_traces(baselines: list[dict], stem: Path) -> None:
    with open(stem.with_suffix(".csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["trial", "method", "time_s", "best_objective"])
        for b in baselines:
            for name, m in b["methods"].items():
                for t, f in m["trace"]:
                    w.writerow([b["trial"], name, f"{t:.4f}", f"{f:.6g}"])
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, len(baselines), figsize=(4.5 * len(baselines), 3.6), squeeze=False)
    for ax, b in zip(axes[0], baselines):
        for name, m in b["methods"].items():
            t, f = zip(*m["trace"])
            ax.step(t, f, where="post", label=name)
        ax.set_yscale("log")
        ax.set_xlabel("wall time (s)")
        ax.set_ylabel("best shadow objective")
        ax.set_title(f"trial {b['trial']} (init seed {b['init_seed']})")
        ax.legend()
    fig.tight_layout()
    fig.savefig(stem.with_suffix(".png"), dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------- output
def fmt(v, spec=".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def table_text(t: dict) -> str:
    n = t["trials"]
    rows = ["| hole | found before | found after | mean search s before | mean search s after "
            "| (found only) before | (found only) after | paper found | paper duration s |",
            "|---|---|---|---|---|---|---|---|---|"]
    for h, name in enumerate(HOLES):
        rows.append(f"| {name} | {t['found_before'][h]}/{n} | {t['found_after'][h]}/{n} "
                    f"| {fmt(t['duration_before'][h])} | {fmt(t['duration_after'][h])} "
                    f"| {fmt(t['duration_found_before'][h])} | {fmt(t['duration_found_after'][h])} "
                    f"| {PAPER['found_before'][h]}/20 -> {PAPER['found_after'][h]}/20 "
                    f"| {PAPER['duration_before'][h]} -> {PAPER['duration_after'][h]} |")
    rows.append(f"\nWhole program successful (all three inserted, no collision): {t['program_success_before']}/{n} "
                f"before, {t['program_success_after']}/{n} after; median executed cycle time "
                f"{t['cycle_time_before']:.2f} s before, {t['cycle_time_after']:.2f} s after.")
    return "\n".join(rows)


def baseline_text(baselines: list[dict], evals: int) -> str:
    rows = ["| trial | method | budget s | candidates evaluated | final shadow objective "
            f"| executor success ({evals} seeds) | holes found (of 3) | mean search s | median cycle s |",
            "|---|---|---|---|---|---|---|---|---|"]
    for b in baselines:
        for name, m in b["methods"].items():
            rows.append(f"| {b['trial']} | {name} | {b['budget_s']:.1f} | {m['evaluations']} | {m['objective']:.4g} "
                        f"| {m['executor_success']:.2f} | {m['holes_found']:.2f} | {m['search_duration_s']:.2f} "
                        f"| {m['cycle_time_s']:.2f} |")
    return "\n".join(rows)


def write_doc(command: str, args, table: dict, trials: list[dict], baselines: list[dict], wall: float) -> None:
    reduced = args.trials < 20
    text = f"""# Results: engine block poka-yoke (experiment 3 of the SPI-DP paper), in simulation

Generated by `bench/experiments/engine_block.py`; do not edit by hand. Command (from the repository root):

    {command}

{wall:.0f} s wall time on the shared 2-core development machine. {"**Reduced size: " + str(args.trials) + " trials instead of 20.**" if reduced else ""}

Program: `bench/experiments/data/engine_block.spi` (config `engine_block.toml`): per hole a planned MoveArm
to a fixed pose above the hole, a linear Approach to the search pose, SpiralSearch, Insert, Depart. Free: the
search pose's x, y per hole (+-4 mm), spiral extents [1, 12] mm, contact force [2, 40] N, search speed
[2, 30] mm/s and pitch [0.5, 3] mm per hole, the pushing force [5, 60] N. Scene:
`examples/scenes/engine_block.toml` (block offset uniformly by up to +-4 mm along y per run).

Per trial i: initial values uniform in the bounds (`numpy.random.default_rng({INIT_SEED} + i)`), SPI-DP
({args.iterations} iterations, lr {args.lr if args.lr is not None else load_config(str(CONFIG)).section('optimizer').get('lr')}, objective weights of the
config: cycle_time 1, success 200, plus the defaults), then both programs (each with the via-point blocks of its
planned transfers) on the stochastic executor with seed {EVAL_SEED} + i (`ExecutorConfig(stop_on_failure=False)`,
so every hole is tried even after a failed one). The settings were developed on the separate streams
init seed {TUNE_INIT_SEED} + i, executor seed {TUNE_EVAL_SEED} + i (`--tune`); the evaluation seeds were not used for it.

## Table I: holes found and mean search duration ({table['trials']} trials)

"Mean search s" is the mean over all trials of the executor's SpiralSearch duration (a failed search runs
until its pattern ends); "(found only)" averages the trials where the hole was found.

{table_text(table)}

## Baselines on the shadow objective (equal wall-clock budgets, same seeds)

On the initial programs of trials {', '.join(str(b['trial']) for b in baselines)}: SPI-DP for {args.iterations}
iterations; its wall time is the budget of CMA-ES (`cma`, sigma0 0.25 in normalized [0, 1] coordinates, mean =
the initial values, seed = init seed + 1) and of random search (uniform in the bounds, batches of 8, the
initial values first, seed = init seed). All three use one torch thread. Each final result, with its via-point
blocks, ran on the executor with {args.baseline_evals} seeds ({EVAL_SEED} + 100 * trial + e). Traces:
`bench/experiments/data/engine_block_baselines.csv` and `.png` (best objective over wall time; SPI-DP's points
are its per-iteration best at an equal share of its wall time). "Candidates evaluated": SPI-DP's forward and
backward passes (one candidate each, iterations + 1, fewer when patience stopped it); for CMA-ES and random search
the candidates of their batched forward passes (no gradients). The budgets are single wall-clock measurements on a
machine shared with other jobs, so they vary from trial to trial; the same budget is given to all three methods
of a trial.

{baseline_text(baselines, args.baseline_evals) if baselines else "(not run)"}

![objective over time](../bench/experiments/data/engine_block_baselines.png)

## Notes

- Differences from the paper's set-up: the evaluation is the simulated executor, not a real UR5; its peg is a
  disc whose radius is the hole radius minus 0.25 mm for every hole (docs/executor.md), so the capture radius,
  and with it the difficulty, is the same for the three holes here, and the 16 mm hole's larger free surface
  plays no role. The random initial values are drawn in the program's declared ranges (above), so the "before"
  column depends on those ranges.
- The search duration includes the force-controlled descent from the search pose (2 mm above the surface at
  10 mm/s, about 0.24 s), which the shadow SpiralSearch does not model.
- The shadow and the executor are separate models (hole noise 1 mm vs 0.3 mm, capture clearance 1 mm vs
  0.75 mm, ...): an optimized program can still miss a hole on the executor (see the per-trial lines printed by
  the script).
"""
    DOC.write_text(text)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="3 trials, 6 iterations, 1 baseline trial")
    ap.add_argument("--iterations", type=int, default=None, help="SPI-DP iterations (default 30, --quick 6)")
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--baseline-trials", type=int, default=None, help="trials with baselines (default 3, --quick 1)")
    ap.add_argument("--baseline-evals", type=int, default=None, help="executor seeds per baseline result (default 10)")
    ap.add_argument("--tune", action="store_true", help="use the tuning seed streams (writes no doc)")
    ap.add_argument("--no-doc", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.trials = min(args.trials, 3)
    args.iterations = args.iterations if args.iterations is not None else (6 if args.quick else 30)
    args.baseline_trials = args.baseline_trials if args.baseline_trials is not None else (1 if args.quick else 3)
    args.baseline_evals = args.baseline_evals if args.baseline_evals is not None else (3 if args.quick else 10)
    init0, eval0 = (TUNE_INIT_SEED, TUNE_EVAL_SEED) if args.tune else (INIT_SEED, EVAL_SEED)
    t0 = time.perf_counter()
    exp = Experiment(args.iterations, args.lr)
    trials = []
    for i in range(args.trials):
        tr = run_trial(exp, init0 + i, eval0 + i)
        trials.append(tr)
        print(f"trial {i}: found {tr['before']['found']} -> {tr['after']['found']}, search s "
              f"{[round(d, 2) for d in tr['before']['duration']]} -> {[round(d, 2) for d in tr['after']['duration']]}, "
              f"objective {tr['objective'][0]:.4g} -> {tr['objective'][1]:.4g} ({tr['wall_s']:.1f} s)", file=sys.stderr)
    table = table_one(trials)
    print(table_text(table))
    baselines = []
    if not args.tune:
        for b in range(args.baseline_trials):
            baselines.append(run_baselines(exp, b, args.baseline_evals, None))
        if baselines:
            print(baseline_text(baselines, args.baseline_evals))
            write_traces(baselines, DATA / "engine_block_baselines")
    wall = time.perf_counter() - t0
    if not args.no_doc and not args.tune:
        command = ".venv/bin/python bench/experiments/engine_block.py " + " ".join(argv if argv is not None else sys.argv[1:])
        write_doc(command.strip(), args, table, trials, baselines, wall)
    summary = {"experiment": "engine_block", "trials": args.trials, "iterations": args.iterations, **table,
               "baselines": [{"trial": b["trial"], "budget_s": b["budget_s"],
                              **{name: {k: v for k, v in m.items() if k != "trace"} for name, m in b["methods"].items()}}
                             for b in baselines],
               "wall_s": wall}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
