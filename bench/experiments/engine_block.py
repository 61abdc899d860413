"""Experiment 3 of the SPI-DP paper in simulation: engine block poka-yoke, on both executors, with baselines.

The program (bench/experiments/data/engine_block.spi, config engine_block.toml next to it) inserts
a peg into each of the three holes of the engine block (examples/scenes/engine_block.toml: 10, 12
and 16 mm, one 8 mm peg for all; the block sits on a linear axis and is offset uniformly by up to
+-4 mm along y in every run): a planned, collision-free MoveArm to a fixed pose above the hole, a
linear Approach to the search pose 2 mm above the part, SpiralSearch, Insert, Depart. Free
(absolute bounds in the program): the search pose's x and y per hole, the spiral extents, contact
force, search speed and pitch per hole, and the pushing force.

Part 1 (the paper's Table I). Per trial i: initial values drawn uniformly inside the declared
bounds with ``numpy.random.default_rng(INIT_SEED + i)`` and written into the program. "Before" is
that program transpiled with its values fixed (its annotations removed: spidp plans the transfers
and writes their via-point blocks, nothing else changes); "after" is the program optimized by
SPI-DP (``spidp.load_job(..., text=...)``, ``job.optimize()``). Both outputs run on both judges
with the trial's evaluation seed EVAL_SEED + i: the kinematic executor (``spidp.executor.execute``)
and the MuJoCo executor (``spidp.executor.mujoco.execute_mujoco``), each independent of the shadow
skills. Per hole: found (SpiralSearch succeeded) and the search duration.

Part 2 (baselines). On the shadow objective of the first trials' initial programs: SPI-DP, CMA-ES
(the ``cma`` package, in the bounds-normalized [0, 1] coordinates, the initial values as its mean)
and random search (uniform in the bounds, the initial values first), each with SPI-DP's own wall
time as its budget (or ``--baseline-candidates N`` candidates each, which makes the baselines
reproducible). Traces of the best objective over time go to
bench/experiments/data/engine_block_baselines.csv and .png; the final result of each is
transpiled (via-point blocks) and run on the judges with ``--baseline-evals`` evaluation seeds.

``--jobs N`` runs the trials and the baselines as Ray tasks (``spidp.app.scale.RaySession``: a
private local Ray with N workers, or the cluster at ``--ray-address``); every result depends only
on its seeds, so the tables are those of a serial run (the wall-clock baseline budgets aside).

Seeds: evaluation uses init seeds INIT_SEED + i and executor seeds EVAL_SEED + i. The settings
(iterations, lr, objective weights, the program's ranges) were developed with ``--tune``, which
uses the separate streams TUNE_INIT_SEED + i and TUNE_EVAL_SEED + i.

    .venv/bin/python bench/experiments/engine_block.py [--trials N] [--quick] [--iterations N]
        [--baseline-trials N] [--baseline-evals N] [--baseline-candidates N]
        [--executors kinematic,mujoco] [--jobs N] [--ray-address ADDR] [--tune] [--no-doc]

Prints the tables and the executors' wall time per run, writes docs/results-engine-block.md
(unless --no-doc or --tune) and ends with one JSON line.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import spidp
from spidp.lang.diagnostics import SpidpError

_HERE = Path(__file__).resolve().parent
ROOT = _HERE.parents[1]
DATA = _HERE / "data"
PROGRAM = DATA / "engine_block.spi"
CONFIG = DATA / "engine_block.toml"
DOC = ROOT / "docs" / "results-engine-block.md"
HOLES = ("hole_10mm", "hole_12mm", "hole_16mm")
EXECUTORS = ("kinematic", "mujoco")
INIT_SEED, EVAL_SEED = 0, 10_000            # evaluation streams
TUNE_INIT_SEED, TUNE_EVAL_SEED = 500, 20_000  # used while developing the settings (--tune)
PAPER = {"found_before": [6, 6, 7], "found_after": [11, 10, 20],
         "duration_before": [2.29, 1.95, 1.97], "duration_after": [1.39, 0.77, 0.48]}
DECIMALS = 6
#: how the settings came about (the runs on the tuning streams, with their commands)
TUNING = ("The learning rate 0.1 was chosen earlier on 6 tuning trials (30 iterations, the kinematic judge with "
          "its former peg model: 0.1 gave shorter searches than 0.05). After the change to one 8 mm peg, the MuJoCo "
          "judge, the peg holder and the shadow's per-hole capture, `engine_block.py --tune --trials 6 --jobs 2` "
          "found every hole after optimization in all 6 tuning trials on both judges (mean search -85 % kinematic, "
          "-71 % MuJoCo), so nothing else was changed: iterations 30, lr 0.1, weights and ranges as before.")
_NUMBER = re.compile(r"-?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_FREE = re.compile(r"#\s*spidp:\s*free\b[^\n]*")


def number_text(v: float) -> str:
    """``v`` with at most 6 decimals and no trailing zeros (0.35, 15.0, 0.0005)."""
    text = f"{round(v, DECIMALS) + 0.0:.{DECIMALS}f}".rstrip("0")
    return text + "0" if text.endswith(".") else text


class Experiment:
    """The base program, its config and world; draws, transpiles and executes programs through
    the public API (``spidp.load_job``, ``LoadedJob.optimize``, the executors)."""

    def __init__(self, iterations: int, lr: float | None = None) -> None:
        self.options = spidp.JobOptions(config=CONFIG, iterations=iterations, lr=lr, write_program=False)
        self.text = PROGRAM.read_text()
        self.base = spidp.load_job(PROGRAM, self.options)   # builds the world: scene, SDF (cached on disk), robot
        self.free = [(p.name, p.bounds, p.span) for p in self.base.free]
        world = self.base.world()
        # the judges get the job's robot (UR5, the config's TCP and peg holder), start and task
        self.scene, self.task, self.robot = world.scene, dict(world.task), world.robot
        self.start_q = world.start_q.cpu().numpy()

    @property
    def free_bounds(self) -> dict[str, tuple[list[float], list[float]]]:
        return {name: bounds for name, bounds, _ in self.free}

    def draw(self, seed: int) -> dict[str, list[float]]:
        """Initial values uniform inside the declared bounds (6 decimals, as spidp writes them)."""
        rng = np.random.default_rng(seed)
        out = {}
        for name, (lo, hi), _ in self.free:
            vals = [float(a + (b - a) * rng.random()) if b > a else float(a) for a, b in zip(lo, hi)]
            out[name] = [min(max(round(v, DECIMALS), a), b) for v, a, b in zip(vals, lo, hi)]
        return out

    def program_text(self, values: dict[str, list[float]]) -> str:
        """The base program with ``values`` written into the literals of the free parameters."""
        text, edits = self.text, []
        for name, _, span in self.free:
            literal = text[span.start:span.end]
            numbers = list(_NUMBER.finditer(literal))
            if len(numbers) != len(values[name]):
                raise ValueError(f"{name}: {len(numbers)} numbers in {literal!r}, {len(values[name])} values")
            new, pos = [], 0
            for m, v in zip(numbers, values[name]):
                new += [literal[pos:m.start()], number_text(v)]
                pos = m.end()
            edits.append((span.start, span.end, "".join(new) + literal[pos:]))
        for start, end, literal in sorted(edits, reverse=True):
            text = text[:start] + literal + text[end:]
        return text

    def job(self, text: str, seed: int | None = None):
        return spidp.load_job(PROGRAM, replace(self.options, seed=seed), text=text)

    def transpile_fixed(self, text: str) -> str:
        """What spidp-transpile writes for the program with its values fixed: the planned
        transfers planned and written as via-point blocks, no value changed."""
        return self.job(_FREE.sub("#", text)).optimize().text

    def parse(self, text: str):
        return spidp.load_job(PROGRAM, replace(self.options, iterations=0), text=text).program

    def execute(self, text: str, seed: int, executor: str) -> dict:
        from spidp.executor import ExecutorConfig, execute
        program = self.parse(text)
        config = ExecutorConfig(stop_on_failure=False)   # every hole is tried, even after a failed one
        t0 = time.perf_counter()
        if executor == "kinematic":
            ex = execute(program, self.scene, self.task, seed=seed, robot=self.robot, start_q=self.start_q,
                         config=config)
        else:
            from spidp.executor.mujoco import execute_mujoco
            ex = execute_mujoco(program, self.scene, self.task, seed=seed, robot=self.robot, start_q=self.start_q,
                                config=config)
        wall = time.perf_counter() - t0
        searches = [s for s in ex.statements if s.name == "SpiralSearch"]
        found = [bool(s.success) for s in searches] + [False] * (len(HOLES) - len(searches))
        dur = [float(s.duration) for s in searches] + [math.nan] * (len(HOLES) - len(searches))
        return {"found": found, "duration": dur, "success": bool(ex.success), "cycle_time": float(ex.cycle_time),
                "collision_free": bool(ex.collision_free),
                "contact": None if ex.first_contact is None else str(ex.first_contact), "wall_s": wall}


# ---------------------------------------------------------------- part 1: Table I
def run_trial(exp: Experiment, init_seed: int, eval_seed: int, executors=EXECUTORS) -> dict:
    text = exp.program_text(exp.draw(init_seed))
    before_text = exp.transpile_fixed(text)
    result = exp.job(text, seed=init_seed).optimize()
    opt = result.optimization
    out = {"init_seed": init_seed, "eval_seed": eval_seed,
           "objective": [opt.objective_before, opt.objective_after],
           "predicted_success": [opt.success_before, opt.success_after],
           "predicted_cycle_time": [opt.cycle_time_before, opt.cycle_time_after],
           "iterations": opt.iterations, "wall_s": opt.wall_s, "values": result.values,
           "via_point_blocks": result.text.count("# >>> spidp:plan:")}
    for name in executors:
        out[name] = {"before": exp.execute(before_text, eval_seed, name),
                     "after": exp.execute(result.text, eval_seed, name)}
    return out


def table_one(trials: list[dict], executor: str) -> dict:
    n = len(trials)
    out = {"trials": n}
    for when in ("before", "after"):
        runs = [t[executor][when] for t in trials]
        out[f"found_{when}"] = [sum(r["found"][h] for r in runs) for h in range(len(HOLES))]
        out[f"duration_{when}"] = [statistics.fmean(r["duration"][h] for r in runs) for h in range(len(HOLES))]
        out[f"duration_found_{when}"] = [
            statistics.fmean(d) if (d := [r["duration"][h] for r in runs if r["found"][h]]) else None
            for h in range(len(HOLES))]
        out[f"mean_duration_{when}"] = statistics.fmean(out[f"duration_{when}"])
        out[f"program_success_{when}"] = sum(r["success"] for r in runs)
        out[f"collision_free_{when}"] = sum(r["collision_free"] for r in runs)
        out[f"cycle_time_{when}"] = statistics.median(r["cycle_time"] for r in runs)
        out[f"mean_cycle_time_{when}"] = statistics.fmean(r["cycle_time"] for r in runs)
    out["duration_change"] = out["mean_duration_after"] / out["mean_duration_before"] - 1.0
    return out


# ---------------------------------------------------------------- part 2: baselines
class ShadowObjective:
    """The SPI-DP objective of a job as a function of bounds-normalized parameters z in [0, 1]
    (one row per candidate, the elements with a non-empty range), evaluated without gradients."""

    def __init__(self, job) -> None:
        self.job = job
        lo = np.concatenate([p.bounds[0] for p in job.free])
        hi = np.concatenate([p.bounds[1] for p in job.free])
        x0 = np.concatenate([p.initial() for p in job.free])
        self.lo, self.width = lo, hi - lo
        self.active = np.flatnonzero(self.width > 0)
        self.z0 = ((x0 - lo) / np.where(self.width > 0, self.width, 1.0))[self.active]
        self.x0 = x0
        self.sizes = [p.size for p in job.free]

    @property
    def dim(self) -> int:
        return len(self.active)

    def x(self, z: np.ndarray) -> np.ndarray:
        x = np.tile(self.x0, (len(z), 1))
        x[:, self.active] = self.lo[self.active] + np.clip(z, 0.0, 1.0) * self.width[self.active]
        return x

    def values(self, z: np.ndarray) -> dict[str, list[float]]:
        x = self.x(np.asarray(z)[None])[0]
        parts = np.split(x, np.cumsum(self.sizes)[:-1])
        return {p.name: [float(v) for v in c] for p, c in zip(self.job.free, parts)}

    def __call__(self, z: np.ndarray) -> np.ndarray:
        x = self.x(np.asarray(z))
        parts = np.split(x, np.cumsum(self.sizes)[:-1], axis=1)
        total, _ = self.job.objective({p.name: c for p, c in zip(self.job.free, parts)})
        f = total.cpu().numpy().astype(float)
        return np.where(np.isfinite(f), f, np.inf)


def _budget_left(t0: float, budget_s: float | None, count: int, candidates: int | None) -> bool:
    return count < candidates if candidates is not None else time.perf_counter() - t0 < budget_s


def run_cma(obj: ShadowObjective, budget_s: float | None, seed: int, candidates: int | None = None):
    import cma

    es = cma.CMAEvolutionStrategy(obj.z0, 0.25, {"bounds": [0.0, 1.0], "seed": seed + 1, "verbose": -9})
    t0 = time.perf_counter()
    f0 = obj(obj.z0[None])   # the initial values first, as for random search
    best, best_z, trace, count = float(f0[0]), obj.z0, [(time.perf_counter() - t0, float(f0[0]))], 1
    while _budget_left(t0, budget_s, count, candidates):
        zs = es.ask()
        f = obj(np.asarray(zs))
        es.tell(zs, [float(v) if np.isfinite(v) else 1e12 for v in f])
        count += len(zs)
        j = int(np.argmin(f))
        if f[j] < best:
            best, best_z = float(f[j]), np.asarray(zs[j])
        trace.append((time.perf_counter() - t0, best))
    return trace, best_z, count


def run_random(obj: ShadowObjective, budget_s: float | None, seed: int, candidates: int | None = None,
               batch: int = 8):
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    f0 = obj(obj.z0[None])
    best, best_z, trace, count = float(f0[0]), obj.z0, [(time.perf_counter() - t0, float(f0[0]))], 1
    while _budget_left(t0, budget_s, count, candidates):
        zs = rng.random((batch, obj.dim))
        f = obj(zs)
        count += batch
        j = int(np.argmin(f))
        if f[j] < best:
            best, best_z = float(f[j]), zs[j]
        trace.append((time.perf_counter() - t0, best))
    return trace, best_z, count


def run_baselines(exp: Experiment, trial: int, evals: int, candidates: int | None = None,
                  executors=EXECUTORS) -> dict:
    """SPI-DP, CMA-ES and random search on trial ``trial``'s initial program; each final result
    transpiled and run on the judges with ``evals`` seeds."""
    init_seed = INIT_SEED + trial
    text = exp.program_text(exp.draw(init_seed))
    result = exp.job(text, seed=init_seed).optimize()
    opt = result.optimization
    budget = opt.wall_s
    per_it = opt.wall_s / max(1, len(opt.history))
    finals = {"SPI-DP": ([(per_it * (i + 1), h) for i, h in enumerate(opt.history)], result.text, len(opt.history))}
    for name, fn in (("CMA-ES", run_cma), ("random search", run_random)):   # candidates by LoadedJob.objective
        obj = ShadowObjective(exp.job(text, seed=init_seed))
        trace, z, count = fn(obj, None if candidates else budget, init_seed, candidates)
        finals[name] = (trace, exp.transpile_fixed(exp.program_text(obj.values(z))), count)
    out = {"trial": trial, "init_seed": init_seed, "budget_s": budget, "candidates": candidates, "methods": {}}
    for name, (trace, final_text, count) in finals.items():
        m = {"trace": trace, "objective": trace[-1][1], "evaluations": count}
        for executor in executors:
            runs = [exp.execute(final_text, EVAL_SEED + trial * 100 + e, executor) for e in range(evals)]
            m[executor] = {"success": sum(r["success"] for r in runs) / len(runs),
                           "holes_found": statistics.fmean(sum(r["found"]) for r in runs),
                           "search_duration_s": statistics.fmean(statistics.fmean(r["duration"]) for r in runs),
                           "cycle_time_s": statistics.median(r["cycle_time"] for r in runs),
                           "wall_s": [r["wall_s"] for r in runs]}
        out["methods"][name] = m
    return out


# ---------------------------------------------------------------- running: in this process or as Ray tasks
def run_work(exp: Experiment, kind: str, args: tuple) -> dict:
    """One unit of work: a trial (``run_trial``) or a trial's baselines (``run_baselines``)."""
    return run_trial(exp, *args) if kind == "trial" else run_baselines(exp, *args)


class Worker:
    """The body of a Ray actor: one ``Experiment`` per worker process (torch on one thread),
    reused by every unit of work it is given."""

    def __init__(self, iterations: int, lr: float | None) -> None:
        import torch
        torch.set_num_threads(1)
        self.exp = Experiment(iterations, lr)

    def run(self, index: int, kind: str, args: tuple) -> tuple[int, dict]:
        return index, run_work(self.exp, kind, args)


def run_all(work: list[tuple[str, tuple]], iterations: int, lr: float | None, jobs: int = 1,
            address: str | None = None, done=None) -> list[dict]:
    """Run every ``(kind, args)`` of ``work``: in this process, or with ``jobs`` > 1 or an
    ``address`` on ``jobs`` Ray actors (a private local Ray, or the cluster at ``address``).
    Every result depends on its seeds only. Results come back in the order of ``work``."""
    done = done or (lambda i, r: None)
    if jobs <= 1 and not address:
        exp = Experiment(iterations, lr)
        out = []
        for i, (kind, args) in enumerate(work):
            out.append(run_work(exp, kind, args))
            done(i, out[-1])
        return out
    from spidp.app.scale import RaySession

    Experiment(iterations, lr)   # builds the scene's SDF here once, into the on-disk cache the workers read
    results: dict[int, dict] = {}
    with RaySession(jobs, address) as session:
        session.require(1, 0)
        from ray.util import ActorPool
        actor = session.ray.remote(num_cpus=1, max_restarts=2, max_task_retries=2)(Worker)
        pool = ActorPool([actor.remote(iterations, lr) for _ in range(min(jobs, len(work)))])
        for i, result in pool.map_unordered(lambda a, item: a.run.remote(*item),
                                            [(i, kind, args) for i, (kind, args) in enumerate(work)]):
            results[i] = result
            done(i, result)
    return [results[i] for i in range(len(work))]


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


def table_text(tables: dict[str, dict]) -> str:
    names = list(tables)
    n = tables[names[0]]["trials"]
    head = "| hole | " + " | ".join(f"{e}: found | {e}: mean search s | {e}: search s, found only" for e in names) \
        + " | paper: found | paper: search s |"
    rows = [head, "|---" * (1 + 3 * len(names) + 2) + "|"]
    for h, hole in enumerate(HOLES):
        cells = []
        for e in names:
            t = tables[e]
            cells += [f"{t['found_before'][h]}/{n} -> {t['found_after'][h]}/{n}",
                      f"{fmt(t['duration_before'][h])} -> {fmt(t['duration_after'][h])}",
                      f"{fmt(t['duration_found_before'][h])} -> {fmt(t['duration_found_after'][h])}"]
        rows.append(f"| {hole} | " + " | ".join(cells) + f" | {PAPER['found_before'][h]}/20 -> "
                    f"{PAPER['found_after'][h]}/20 | {PAPER['duration_before'][h]} -> {PAPER['duration_after'][h]} |")
    rows.append("")
    for e in names:
        t = tables[e]
        rows.append(f"- {e}: mean search duration over the three holes {t['mean_duration_before']:.2f} s -> "
                    f"{t['mean_duration_after']:.2f} s ({100 * t['duration_change']:+.0f} %; paper -62 %); "
                    f"whole program successful {t['program_success_before']}/{n} -> {t['program_success_after']}/{n}; "
                    f"collision-free {t['collision_free_before']}/{n} -> {t['collision_free_after']}/{n}; "
                    f"median cycle time {t['cycle_time_before']:.2f} s -> {t['cycle_time_after']:.2f} s.")
    return "\n".join(rows)


def prediction_text(trials: list[dict], tables: dict[str, dict]) -> str:
    """What the shadow program predicted for each output beside what each judge executed: the mean
    cycle time (error in % of the executed) and the mean predicted success probability beside the
    share of whole programs that succeeded."""
    n = len(trials)
    head = "| output | shadow: mean cycle s | " + " | ".join(
        f"{e}: mean cycle s (shadow error) | {e}: programs successful" for e in tables) + " | shadow: mean success |"
    rows = [head, "|---" * (3 + 2 * len(tables)) + "|"]
    for i, when in enumerate(("before", "after")):
        predicted = statistics.fmean(t["predicted_cycle_time"][i] for t in trials)
        cells = []
        for t in tables.values():
            executed = t[f"mean_cycle_time_{when}"]
            cells += [f"{executed:.2f} ({100 * (predicted / executed - 1):+.1f} %)",
                      f"{t[f'program_success_{when}']}/{n}"]
        rows.append(f"| {when} | {predicted:.2f} | " + " | ".join(cells)
                    + f" | {statistics.fmean(t['predicted_success'][i] for t in trials):.2f} |")
    return "\n".join(rows)


def goals_text(tables: dict[str, dict]) -> str:
    """The goals of the issue (every hole >= 19/20 found after optimization on 20 trials, mean search
    duration -62 % or better), met or not on each judge."""
    rows = []
    for e, t in tables.items():
        n = t["trials"]
        need = math.ceil(0.95 * n)
        holes = ", ".join(f"{h} {f}/{n}" for h, f in zip(HOLES, t["found_after"]))
        found = "met" if all(f >= need for f in t["found_after"]) else "not met"
        faster = "met" if t["duration_change"] <= -0.62 else "not met"
        rows.append(f"- {e}: every hole found in >= {need}/{n} trials after optimization: {found} ({holes}); "
                    f"mean search duration -62 % or better: {faster} ({100 * t['duration_change']:+.0f} %).")
    return "\n".join(rows)


def baseline_text(baselines: list[dict], evals: int, executors) -> str:
    head = "| trial | method | budget | candidates evaluated | final shadow objective | " + " | ".join(
        f"{e}: success | {e}: holes found | {e}: mean search s | {e}: median cycle s" for e in executors) + " |"
    rows = [head, "|---" * (5 + 4 * len(executors)) + "|"]
    for b in baselines:
        budget = f"{b['candidates']} candidates" if b["candidates"] else f"{b['budget_s']:.1f} s"
        for name, m in b["methods"].items():
            cells = []
            for e in executors:
                r = m[e]
                cells += [f"{r['success']:.2f}", f"{r['holes_found']:.2f}", f"{r['search_duration_s']:.2f}",
                          f"{r['cycle_time_s']:.2f}"]
            rows.append(f"| {b['trial']} | {name} | {budget} | {m['evaluations']} | {m['objective']:.4g} | "
                        + " | ".join(cells) + " |")
    return "\n".join(rows)


def speed_check(exp: Experiment, executors, seeds: int = 3) -> dict:
    """Wall time of one run of the engine-block program with its own values (6 mm extents, 15 N,
    1 mm pitch, 10 mm/s; its transfers planned) on each judge, seeds 0 .. seeds-1, one at a time."""
    text = exp.transpile_fixed(exp.text)
    out = {}
    for e in executors:
        runs = [exp.execute(text, seed, e) for seed in range(seeds)]
        out[e] = {"runs": seeds, "median_s": statistics.median(r["wall_s"] for r in runs),
                  "max_s": max(r["wall_s"] for r in runs),
                  "simulated_s": statistics.median(r["cycle_time"] for r in runs),
                  "holes_found": sum(sum(r["found"]) for r in runs)}
    return out


def speed_text(speed: dict) -> str:
    return "\n".join(f"- {e}: the engine-block program with its own values took {w['median_s']:.2f} s median wall "
                     f"time per run (max {w['max_s']:.2f} s; {w['runs']} runs, seeds 0-{w['runs'] - 1}, one at a time "
                     f"after the experiment) for {w['simulated_s']:.2f} s of program time; holes found "
                     f"{w['holes_found']}/{3 * w['runs']}" for e, w in speed.items())


def wall_figures(trials: list[dict], baselines: list[dict], executors) -> dict:
    """Median, min and max wall time of one executor run of the engine-block program."""
    out = {}
    for e in executors:
        runs = [t[e][w] for t in trials for w in ("before", "after")]
        walls = [r["wall_s"] for r in runs] + [s for b in baselines for m in b["methods"].values() for s in m[e]["wall_s"]]
        if walls:
            out[e] = {"runs": len(walls), "median_s": statistics.median(walls), "min_s": min(walls), "max_s": max(walls),
                      "median_s_per_simulated_s": statistics.median(r["wall_s"] / r["cycle_time"] for r in runs)
                      if runs else None}
    return out


def wall_text(walls: dict) -> str:
    speed = speed_text(walls["speed_check"]) + "\n" if "speed_check" in walls else ""
    return speed + "\n".join(f"- {e}: one run of the engine-block program took {w['median_s']:.2f} s median wall time "
                     f"over all runs of the experiment ({w['min_s']:.2f} to {w['max_s']:.2f} s, {w['runs']} runs, long searches "
                     f"of random programs included; "
                     f"{fmt(w['median_s_per_simulated_s'], '.3f')} s per simulated second, median of Table I's runs)"
                     for e, w in walls.items() if e != "speed_check")


def write_doc(command: str, args, trials: list[dict], tables: dict, baselines: list[dict], walls: dict,
              wall: float, load: tuple[float, float]) -> None:
    reduced = args.trials < 20
    lr = args.lr if args.lr is not None else spidp.load_job(PROGRAM, spidp.JobOptions(config=CONFIG, iterations=0)).optimizer["lr"]
    budget = (f"{args.baseline_candidates} candidates each" if args.baseline_candidates else
              "SPI-DP's own wall time (its optimization, without the planning of the output) as every method's budget")
    text = f"""# Results: engine block poka-yoke (experiment 3 of the SPI-DP paper), in simulation

Generated by `bench/experiments/engine_block.py`; do not edit by hand. Command (from the repository root):

    {command}

{wall:.0f} s wall time on the shared 2-core development machine (load average {load[0]:.1f} at the start,
{load[1]:.1f} at the end), {args.jobs} worker(s). {"**Reduced size: " + str(args.trials) + " trials instead of 20.**" if reduced else ""}

Program: `bench/experiments/data/engine_block.spi` (config `engine_block.toml`: TCP at the peg's tip 10 cm
below the flange, a peg holder as the tool): per hole a planned MoveArm to a fixed pose above the hole, a
linear Approach to the search pose 2 mm above the part, SpiralSearch, Insert, Depart. Free: the search pose's
x, y per hole (+-4 mm), spiral extents [1, 12] mm, contact force [2, 40] N, search speed [2, 30] mm/s and pitch
[0.5, 3] mm per hole, the pushing force [5, 60] N. Scene: `examples/scenes/engine_block.toml` (holes of 10, 12
and 16 mm, one 8 mm peg for all of them, so the radial clearance is 1, 2 and 4 mm; the block offset uniformly
by up to +-4 mm along y per run).

Per trial i: initial values uniform in the bounds (`numpy.random.default_rng({INIT_SEED} + i)`). Before: that
program transpiled with its values fixed (the transfers planned, their via-point blocks written). After:
SPI-DP ({args.iterations} iterations, lr {lr}, the config's objective weights: cycle_time 1, success 200, plus
the defaults), as `spidp.load_job(...).optimize()` writes it. Both outputs run on both judges with seed
{EVAL_SEED} + i (`ExecutorConfig(stop_on_failure=False)`, so every hole is tried even after a failed one): the
kinematic executor (docs/executor.md) and the MuJoCo executor (docs/executor-mujoco.md). Both draw the same
block offset, hole positions and friction from the seed.

What was tuned, on which seeds: only the tuning streams, init seed {TUNE_INIT_SEED} + i and executor seed
{TUNE_EVAL_SEED} + i (`--tune`); the evaluation seeds above were not used for it. {TUNING}

## Table I: holes found and mean search duration ({tables[next(iter(tables))]['trials']} trials), before -> after

"Mean search s" is the mean over all trials of the judge's SpiralSearch duration (a failed search runs until its
pattern ends, at most 120 s); "found only" averages the trials where the hole was found.

{table_text(tables)}

## Predicted and executed

The shadow program's prediction for each output (mean over the trials of the optimizer's predicted cycle time
and success probability, before = the program as drawn with its transfers planned) beside what each judge
executed (mean cycle time, in parentheses the shadow's error relative to it; whole programs successful).

{prediction_text(trials, tables)}

Before optimization the shadow expects more failed searches than the judges run, and a failed search costs
its whole pattern: its priors assume more hole noise and a smaller capture than either judge (see the notes
below). After optimization nearly every search succeeds in the shadow and on both judges.

## Goals

{goals_text(tables)}

## Executor speed

{wall_text(walls)}

## Baselines on the shadow objective (equal budgets, same seeds)

On the initial programs of trials {', '.join(str(b['trial']) for b in baselines) or '-'}: SPI-DP for
{args.iterations} iterations, CMA-ES (`cma`, sigma0 0.25 in normalized [0, 1] coordinates, mean = the initial
values, seed = init seed + 1) and random search (uniform in the bounds, batches of 8, the initial values first,
seed = init seed), with {budget}. All three use one torch thread. Each final result, transpiled with its
via-point blocks, ran on the judges with {args.baseline_evals} seeds ({EVAL_SEED} + 100 * trial + e). Traces:
`bench/experiments/data/engine_block_baselines.csv` and `.png` (best objective over wall time; SPI-DP's points are
its per-iteration best at an equal share of its wall time). "Candidates evaluated": SPI-DP's forward and
backward passes (one candidate each, iterations + 1, fewer when patience stopped it); for CMA-ES and random
search the candidates of their batched forward passes (no gradients). A wall-clock budget is a single
measurement on a machine shared with other jobs, so it varies from trial to trial; the same budget is given to
all three methods of a trial.

{baseline_text(baselines, args.baseline_evals, args.executors) if baselines else "(not run)"}

{"![objective over time](../bench/experiments/data/engine_block_baselines.png)" if baselines else ""}

## Notes: why the figures differ from the paper's

- The evaluation is two simulated judges, not a real UR5. Both use one 8 mm peg for every hole, so the capture
  (radial clearance plus the 0.5 mm chamfer: 1.5, 2.5 and 4.5 mm) grows with the hole, and the block offset of up
  to 4 mm (plus 0.3 mm of hole noise) is almost always inside the 16 mm hole's capture: wherever the search pose
  is near that hole, the peg drops in during the descent, and the hole's search duration is the descent itself
  (about 0.25 s kinematic, 0.45 s MuJoCo, before and after). The paper's 16 mm hole gained most from the optimization
  (7/20 -> 20/20); here it is the easiest before already.
- The "before" programs find more holes than the paper's (6-7/20): their random values are drawn in the
  program's declared ranges (above), which often cover the offset with a pitch inside the capture; the paper does
  not give its ranges. A failed search runs to the end of its pattern (up to 120 s), so the "before" means weigh
  the failures heavily.
- After optimization the small holes are found more often than in the paper (11/20 and 10/20 there): the shadow
  SpiralSearch assumes more hole noise (1 mm) than either judge draws (0.3 mm) and a capture without the chamfer
  (its capture clearance is the radial clearance of the declared peg and hole diameters), so its optimum covers
  the offset with margin; it does not know the MuJoCo contact dynamics or the kinematic drop model.
- The search duration includes the force-controlled descent from the search pose (2 mm above the surface at
  10 mm/s), which the shadow SpiralSearch does not model; the MuJoCo search also waits for the peg to sink 2 mm
  (`found_depth`), the kinematic one only for the drop dwell.
- The peg itself is the task object: the MuJoCo judge holds it from the start and checks its contacts outside the
  contact phases; the planner, the output check and the kinematic judge check the arm and the peg holder only.
"""
    DOC.write_text(text)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="3 trials, 6 iterations, 1 baseline trial with 3 seeds")
    ap.add_argument("--iterations", type=int, default=None, help="SPI-DP iterations (default 30, --quick 6)")
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--baseline-trials", type=int, default=None, help="trials with baselines (default 3, --quick 1)")
    ap.add_argument("--baseline-evals", type=int, default=None, help="judge seeds per baseline result (default 5)")
    ap.add_argument("--baseline-candidates", type=int, default=None,
                    help="budget of CMA-ES and random search in candidates instead of SPI-DP's wall time (reproducible)")
    ap.add_argument("--executors", default=",".join(EXECUTORS), help="judges, comma-separated (kinematic, mujoco)")
    ap.add_argument("--jobs", type=int, default=1, help="Ray workers (default 1: in this process, without Ray)")
    ap.add_argument("--ray-address", default=os.environ.get("RAY_ADDRESS"), help="an existing Ray cluster")
    ap.add_argument("--tune", action="store_true", help="use the tuning seed streams (writes no doc, no baselines)")
    ap.add_argument("--no-doc", action="store_true")
    args = ap.parse_args(argv)
    args.executors = [e.strip() for e in args.executors.split(",") if e.strip()]
    unknown = [e for e in args.executors if e not in EXECUTORS]
    if unknown or not args.executors:
        ap.error(f"--executors: unknown {', '.join(unknown) or '(none given)'}; known: {', '.join(EXECUTORS)}")
    if args.jobs < 1:
        ap.error("--jobs must be 1 or more")
    if args.quick:
        args.trials = min(args.trials, 3)
    args.iterations = args.iterations if args.iterations is not None else (6 if args.quick else 30)
    args.baseline_trials = args.baseline_trials if args.baseline_trials is not None else (1 if args.quick else 3)
    args.baseline_evals = args.baseline_evals if args.baseline_evals is not None else (3 if args.quick else 5)
    init0, eval0 = (TUNE_INIT_SEED, TUNE_EVAL_SEED) if args.tune else (INIT_SEED, EVAL_SEED)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    executors = tuple(args.executors)
    work = [("trial", (init0 + i, eval0 + i, executors)) for i in range(args.trials)]
    if not args.tune:
        work += [("baselines", (b, args.baseline_evals, args.baseline_candidates, executors))
                 for b in range(args.baseline_trials)]

    def done(i: int, r: dict) -> None:
        if work[i][0] != "trial":
            print(f"baselines of trial {r['trial']} done", file=sys.stderr)
            return
        parts = [f"{e}: found {r[e]['before']['found']} -> {r[e]['after']['found']}, search s "
                 f"{[round(d, 2) for d in r[e]['before']['duration']]} -> {[round(d, 2) for d in r[e]['after']['duration']]}"
                 for e in executors]
        print(f"trial {i} (init seed {r['init_seed']}): " + "; ".join(parts)
              + f"; objective {r['objective'][0]:.4g} -> {r['objective'][1]:.4g} ({r['wall_s']:.1f} s)", file=sys.stderr)

    try:
        results = run_all(work, args.iterations, args.lr, args.jobs, args.ray_address, done)
    except SpidpError as err:
        print(err.render(), file=sys.stderr)
        raise SystemExit(err.exit_code) from None
    trials = [r for (kind, _), r in zip(work, results) if kind == "trial"]
    baselines = [r for (kind, _), r in zip(work, results) if kind == "baselines"]
    tables = {e: table_one(trials, e) for e in executors}
    print(table_text(tables))
    print(prediction_text(trials, tables))
    walls = wall_figures(trials, baselines, executors)
    walls["speed_check"] = speed_check(Experiment(args.iterations, args.lr), executors)
    print(wall_text(walls))
    if baselines:
        print(baseline_text(baselines, args.baseline_evals, executors))
        write_traces(baselines, DATA / "engine_block_baselines")
    wall = time.perf_counter() - t0
    if not args.no_doc and not args.tune:
        command = ".venv-test/bin/python bench/experiments/engine_block.py " + " ".join(argv if argv is not None else sys.argv[1:])
        write_doc(command.strip(), args, trials, tables, baselines, walls, wall, (load0, os.getloadavg()[0]))
    summary = {"experiment": "engine_block", "trials": args.trials, "iterations": args.iterations,
               "tables": tables, "executor_wall_s": walls,
               "baselines": [{"trial": b["trial"], "budget_s": b["budget_s"], "candidates": b["candidates"],
                              **{name: {k: v for k, v in m.items() if k != "trace"} for name, m in b["methods"].items()}}
                             for b in baselines],
               "per_trial": [{k: t[k] for k in ("init_seed", "eval_seed", "objective", "predicted_cycle_time",
                                                 "predicted_success", *executors)} for t in trials],
               "wall_s": wall}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
