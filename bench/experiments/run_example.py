"""Run a shipped example on a judge: the program as written, and as spidp-transpile wrote it.

The default example (examples/peg_in_hole.spi, config examples/peg_in_hole.toml) carries a peg
from home around a fixture post to the engine block's 10 mm hole, searches for it and inserts it;
``--program``/``--config`` pick another (every shipped example runs in tests/test_example_judges.py).
Three programs run on the MuJoCo executor (``spidp.executor.mujoco.execute_mujoco``; ``--executor
kinematic`` for the kinematic one), each with the seeds 0 .. N-1 (the block's offset of up to
+-4 mm, hole positions and friction drawn from the seed, the same draws for all three), from the
state the output check starts from (``spidp.executor.judges.judge``: the job's robot, start
configuration, task and ``[skills.map]``):

- as written: the input program itself, its planned transfer a straight joint move;
- planned only: the input transpiled with its values fixed (the transfer planned and written as
  a via-point block, no number changed), which separates the planning from the optimization;
- optimized: the output of the README's first command (``--optimized``, default
  examples/peg_in_hole.optimized.spi); when that file does not exist the program is optimized
  here with the config's settings (``spidp.load_job(...).optimize()``, nothing written;
  ``--iterations`` overrides the config's count, for both programs that are planned here).

Per program: the runs that succeeded (every statement, no collision), the median cycle time,
the holes found and what stopped the failed runs. Ends with one JSON line.

    .venv/bin/python bench/experiments/run_example.py [--seeds N] [--executor mujoco|kinematic]
        [--program FILE] [--config FILE] [--optimized FILE] [--iterations N]
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import time
from pathlib import Path

import spidp
from spidp.executor.judges import JUDGES, job_mapping, judge
from spidp.lang.diagnostics import SpidpError

ROOT = Path(__file__).resolve().parents[2]
PROGRAM = ROOT / "examples" / "peg_in_hole.spi"
_FREE = re.compile(r"#\s*spidp:\s*free\b[^\n]*")


def programs(program: Path, config: Path, optimized: Path | None,
             iterations: int | None = None) -> tuple[dict[str, str], str]:
    """The three program texts and where the optimized one came from (``iterations``: the
    optimizer's, default the config's)."""
    options = spidp.JobOptions(config=config, write_program=False, iterations=iterations)
    text = program.read_text(encoding="utf-8")
    planned = spidp.load_job(program, options, text=_FREE.sub("#", text)).optimize().text
    if optimized is not None and optimized.is_file():
        after, source = optimized.read_text(encoding="utf-8"), str(optimized)
    else:
        after, source = spidp.load_job(program, options).optimize().text, "optimized here, in memory"
    return {"as written": text, "planned only": planned, "optimized": after}, source


def run(name: str, text: str, job, executor: str, seeds: int) -> dict:
    """``text`` run on ``executor`` with the seeds 0 .. seeds-1, from the job's start state."""
    this = spidp.load_job(job.path, spidp.JobOptions(config=job.options.config, iterations=0), text=text)
    search = {"SpiralSearch"} | {n for n, f in job_mapping(this).items()
                                 if any(c.skill == "SpiralSearch" for c in f.cases)}
    runs, walls = [], []
    for seed in range(seeds):
        t0 = time.perf_counter()
        ex = judge(this, executor=executor, seed=seed)
        walls.append(time.perf_counter() - t0)
        searches = [s for s in ex.statements if s.name in search]
        why = None
        if ex.first_contact is not None:
            why = f"collision: {ex.first_contact.link} touches {ex.first_contact.obstacle}"
        elif not ex.success:
            failed = next((s for s in ex.statements if not s.success), None)
            why = f"{failed.name} at line {failed.line} failed" if failed else "did not finish"
        runs.append({"seed": seed, "success": bool(ex.success), "cycle_time": float(ex.cycle_time),
                     "found": sum(bool(s.success) for s in searches), "searches": len(searches),
                     "search_s": [round(float(s.duration), 3) for s in searches], "why": why})
    return {"program": name, "success": sum(r["success"] for r in runs), "runs": seeds,
            "median_cycle_time_s": statistics.median(r["cycle_time"] for r in runs),
            "holes_found": sum(r["found"] for r in runs), "searches_run": sum(r["searches"] for r in runs),
            "failures": sorted({r["why"] for r in runs if r["why"]}),
            "median_wall_s": statistics.median(walls), "per_run": runs}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--program", type=Path, default=PROGRAM)
    ap.add_argument("--config", type=Path, default=None, help="default: the program's .toml next to it")
    ap.add_argument("--optimized", type=Path, default=None,
                    help="spidp-transpile's output (default: PROGRAM with .optimized before its suffix)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--executor", choices=JUDGES, default="mujoco")
    ap.add_argument("--iterations", type=int, default=None, help="optimizer iterations (default: the config's)")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be 1 or more")
    config = args.config or args.program.with_suffix(".toml")
    optimized = args.optimized or args.program.with_name(f"{args.program.stem}.optimized{args.program.suffix}")
    try:
        job = spidp.load_job(args.program, spidp.JobOptions(config=config, iterations=0))
        texts, source = programs(args.program, config, optimized, args.iterations)
        rows = [run(name, text, job, args.executor, args.seeds) for name, text in texts.items()]
    except SpidpError as err:
        print(err.render(), file=sys.stderr)
        raise SystemExit(err.exit_code) from None
    print(f"{args.program} on the {args.executor} executor, seeds 0-{args.seeds - 1}; optimized: {source}")
    print(f"{'program':<14} {'success':>9} {'median cycle s':>15} {'holes found / searches':>23} "
          f"{'wall s per run':>15}  failures")
    for r in rows:
        print(f"{r['program']:<14} {r['success']:>4}/{r['runs']:<4} {r['median_cycle_time_s']:>15.2f} "
              f"{r['holes_found']:>11}/{r['searches_run']:<11} {r['median_wall_s']:>15.2f}  "
              f"{'; '.join(r['failures']) or '-'}")
    summary = {"program": str(args.program), "executor": args.executor, "seeds": args.seeds, "optimized": source,
               "results": [{k: v for k, v in r.items() if k != "per_run"} for r in rows]}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
