"""Refusals benchmark: is an optimized program ever refused by the output check (exit 3) when the
program as given was clear?

Programs: the shipped examples (each with its own config), the bench program
bench/data/spidp/cupboard_15.spi (bench/spidp_iteration.py's, in the cupboard scene) and the
experiments' programs (those of bench/fidelity.py). Per program:

- **as given**: the job with every parameter fixed (its planned motions planned and written as
  via-point blocks, every motion of the output certified by ``spidp.app.run.check_output``):
  clear, or refused with the reason. A program refused as given does not count;
- **optimized**: SPI-DP at each iteration count of ``--iterations`` (default 5, 30, 100) with
  each seed of ``--seeds`` (default 0, 1, 2): written, or refused (exit 3, with the message),
  or another error.

Target (issue 16): 0 refusals of programs that were clear as given. Prints one row per run and
a final JSON line with the counts.

    .venv-test/bin/python bench/refusals.py [--smoke] [--iterations 5,30,100] [--seeds 0,1,2]
        [--only NAME] [--groups examples,bench,experiments]

``--smoke``: the small program of bench/fidelity.py's smoke mode, 2 iterations, seed 0 (seconds);
tests/test_bench_scripts.py runs it.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "bench" / "data" / "spidp"


def _fidelity():
    """bench/fidelity.py as a module: its program cases (bench/ is not a package)."""
    spec = importlib.util.spec_from_file_location("spidp_bench_fidelity", ROOT / "bench" / "fidelity.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def bench_cases(fid) -> list:
    """The program of bench/spidp_iteration.py that is not a shipped example (its examples run
    with their own configs, in the examples group)."""
    return [fid.Case("cupboard_15.spi", "bench", DATA / "cupboard_15.spi", None)]


SCENES = {"cupboard_15.spi": ROOT / "examples" / "scenes" / "table_cupboard.toml"}


def attempt(case, iterations: int | None, seed: int | None, fixed: bool = False) -> dict:
    """One transpilation: ``{"rc": 0}`` when written, else the exit code and the first line of
    the error. ``fixed``: every parameter fixed (the program as given, its motions planned)."""
    import spidp
    from spidp.lang.diagnostics import SpidpError

    options = spidp.JobOptions(config=case.config, iterations=iterations, seed=seed, write_program=False,
                               scene=SCENES.get(case.name))
    t0 = time.time()
    try:
        job = spidp.load_job(case.program, options, text=case.text)
        if fixed:
            for p in job.params:
                p.free = False
        job.optimize()
    except SpidpError as err:
        return {"rc": err.exit_code, "error": err.message.splitlines()[0], "wall_s": round(time.time() - t0, 1)}
    return {"rc": 0, "wall_s": round(time.time() - t0, 1)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="one small program, 2 iterations, seed 0 (seconds)")
    ap.add_argument("--iterations", default="5,30,100")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--groups", default="examples,bench,experiments")
    ap.add_argument("--only", default=None, help="run only the programs whose name contains this")
    args = ap.parse_args(argv)
    try:
        counts = [int(x) for x in args.iterations.split(",") if x.strip()]
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    except ValueError:
        ap.error("--iterations and --seeds take comma-separated integers")
    if not counts or not seeds or min(counts) < 1:
        ap.error("--iterations needs counts of 1 or more, --seeds at least one seed")
    import torch
    torch.set_num_threads(1)
    fid = _fidelity()
    t0 = time.time()
    rows = []
    with tempfile.TemporaryDirectory(prefix="spidp-refusals-") as tmp:
        work = Path(tmp)
        if args.smoke:
            cases, counts, seeds = [fid.smoke_case(work)], [2], [0]
        else:
            groups = {g.strip() for g in args.groups.split(",")}
            cases = ((fid.example_cases() if "examples" in groups else [])
                     + (bench_cases(fid) if "bench" in groups else [])
                     + (fid.experiment_cases(work) if "experiments" in groups else []))
        if args.only:
            cases = [c for c in cases if args.only in c.name]
        for case in cases:
            given = attempt(case, None, None, fixed=True)
            print(f"{case.name}: as given {'clear' if given['rc'] == 0 else 'exit %d: %s' % (given['rc'], given['error'])}"
                  f" ({given['wall_s']} s)")
            sys.stdout.flush()
            row = {"program": case.name, "group": case.group, "as_given": given, "runs": []}
            for n in counts:
                for seed in seeds:
                    r = attempt(case, n, seed)
                    row["runs"].append({"iterations": n, "seed": seed, **r})
                    verdict = "written" if r["rc"] == 0 else f"exit {r['rc']}: {r['error']}"
                    print(f"  {n:>4} iterations, seed {seed}: {verdict} ({r['wall_s']} s)")
                    sys.stdout.flush()
            rows.append(row)
    clear = [r for r in rows if r["as_given"]["rc"] == 0]
    refusals = [(r["program"], x["iterations"], x["seed"], x["error"]) for r in clear for x in r["runs"] if x["rc"] == 3]
    others = [(r["program"], x["iterations"], x["seed"], x["rc"], x["error"]) for r in rows for x in r["runs"]
              if x["rc"] not in (0, 3)]
    out = {"programs": len(rows), "clear_as_given": len(clear), "runs": sum(len(r["runs"]) for r in clear),
           "refusals": len(refusals), "iterations": counts, "seeds": seeds,
           "refused": [{"program": p, "iterations": n, "seed": s, "error": e} for p, n, s, e in refusals],
           "not_clear_as_given": {r["program"]: r["as_given"]["error"] for r in rows if r["as_given"]["rc"] != 0},
           "other_errors": [{"program": p, "iterations": n, "seed": s, "rc": rc, "error": e} for p, n, s, rc, e in others],
           "wall_s": round(time.time() - t0, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
