"""How sensitive the shipped programs are to SPI-DP's own settings, and whether spidp-tune helps.

1. Held-out variants (``variants``): the engine-block program with initial values drawn
   uniformly inside its declared (absolute) bounds, ``numpy.random.default_rng(seed)`` for
   VARIANT_SEEDS (as bench/experiments/engine_block.py draws its trials, on other seeds), and
   the examples with their targets moved (``SHIFTS``: the literal changed, the relative bounds
   move with it; ``MOVED_TEXT``: a fixed literal moved along). They are written to bench/data/tuning/ with a copy of each config whose
   relative paths (scene, demonstration) point back to the originals.
2. One-at-a-time sweeps (``SWEEPS``) around the defaults on the shipped programs (every
   examples/*.spi and examples/*.script, and the engine-block program): objective reached,
   collision-free or not (exact checker), wall time of each job.
3. ``spidp.app.tune.tune`` on the same programs, then the defaults against the tuned settings on
   the held-out variants (which the search never saw).

Every job is ``spidp.app.batch.transpile_one`` through ``spidp.app.tune.evaluate`` (Ray tasks
with ``--jobs N``). Writes docs/tuning.md (unless --no-doc, --quick or --smoke) and ends with one
JSON line. ``--smoke`` is the test suite's run (seconds, no Ray): examples/peg_in_hole.script, the
defaults and one lr, one trial, one iteration, its shifted variant held out.

    .venv/bin/python bench/tuning.py [--quick] [--smoke] [--jobs N] [--iterations N] [--trials K] [--seed S]
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
ENGINE = ROOT / "bench" / "experiments" / "data" / "engine_block.spi"
VARIANTS = ROOT / "bench" / "data" / "tuning"
DOC = ROOT / "docs" / "tuning.md"
VARIANT_SEEDS = (901, 902, 903)
#: example -> (variant name, parameter -> offset added to its literal, what it means)
SHIFTS = {
    "peg_in_hole.spi": ("peg_in_hole_shifted.spi", {"approach_pose": [0.006, -0.005, 0.01, 0, 0, 0]},
                        "approach pose moved by (+6, -5, +10) mm"),
    "pick_and_place.spi": ("pick_and_place_shifted.spi", {"pre_place": [0.03, -0.04, 0.0, 0, 0, 0],
                                                          "place_pose": [0.03, -0.04, 0.0, 0, 0, 0]},
                           "place target moved by (+30, -40, 0) mm"),
    "peg_in_hole.script": ("peg_in_hole_shifted.script", {"Above_hole_p": [0.005, 0.004, 0.01, 0, 0, 0]},
                           "pose above the hole moved by (+5, +4, +10) mm"),
    "ur5e_pick_place.script": ("ur5e_pick_place_shifted.script",
                               {"Pre_place_p": [0.03, -0.04, 0.0, 0, 0, 0]}, "put-down moved by (+30, -40, 0) mm"),
}
#: fixed literals moved with the free ones (text replaced: a fixed parameter cannot be rendered)
MOVED_TEXT = {"ur5e_pick_place.script": ("global Place_p=p[.320000000000, .450000000000,",
                                         "global Place_p=p[.350000000000, .410000000000,")}
#: the one-at-a-time values; the defaults (each program's own config) are the reference row
SWEEPS = {
    ("optimizer", "lr"): (0.02, 0.1, 0.2),
    ("optimizer", "starts"): (2, 4),
    ("planner", "qc"): (0.3, 3.0),
    ("planner", "sigma_obs"): (0.005, 0.02),
    ("planner", "epsilon"): (0.015, 0.05),
    ("planner", "waypoints"): (16, 48),
}
DEFAULTS = {"lr": "0.05 (engine block: 0.1)", "starts": "1", "qc": "1.0", "sigma_obs": "0.01",
            "epsilon": "0.03", "waypoints": "32"}


def shipped_programs() -> list[Path]:
    """The examples (every .spi and .script in examples/) and the engine-block program."""
    return sorted(list(EXAMPLES.glob("*.spi")) + list(EXAMPLES.glob("*.script"))) + [ENGINE]


def _config_copy(program: Path, target: Path, text: str | None = None) -> None:
    """``program``'s config next to ``target``, its [scene] file made relative to the new folder."""
    import tomllib

    from spidp.app.programs import config_for

    config = config_for(program)
    if config is None:
        return
    text = config.read_text(encoding="utf-8") if text is None else text
    scene = tomllib.loads(text).get("scene", {}).get("file")
    if scene:
        moved = os.path.relpath((config.parent / scene).resolve(), target.parent)
        old = f'file = "{scene}"'
        assert old in text, f"{config}: expected {old!r}"
        text = text.replace(old, f'file = "{moved}"')
    name = target.name + ".toml" if config.name == program.name + ".toml" else target.stem + ".toml"
    _write_if_changed(target.parent / name, text)


def _write_if_changed(path: Path, text: str) -> None:
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")


def variants(folder: Path = VARIANTS) -> list[tuple[Path, str]]:
    """Write the held-out variants into ``folder`` (idempotent) and return them with how each was made."""
    from spidp.app.programs import config_for
    from spidp.app.api import load_job
    from spidp.app.job import JobOptions
    from spidp.app.result import rounded
    from spidp.emit.writer import render

    folder.mkdir(parents=True, exist_ok=True)
    out: list[tuple[Path, str]] = []
    import numpy as np
    job = load_job(ENGINE, JobOptions(config=config_for(ENGINE), iterations=0, write_program=False))
    for seed in VARIANT_SEEDS:
        rng = np.random.default_rng(seed)
        values = {}
        for p in job.free:
            lo, hi = p.bounds
            values[p.name] = rounded([a + (b - a) * rng.random() if b > a else a for a, b in zip(lo, hi)], p.bounds)
        target = folder / f"engine_block_s{seed}.spi"
        _write_if_changed(target, render(job.program, job.params, values))
        _config_copy(ENGINE, target)
        out.append((target, f"engine block, initial values uniform in the bounds, default_rng({seed})"))
    for name, (variant, shift, what) in SHIFTS.items():
        program = EXAMPLES / name
        if not program.exists():
            continue
        job = load_job(program, JobOptions(config=config_for(program), iterations=0, write_program=False))
        by_name = {p.name: p for p in job.params}
        values = {k: [round(v + d, 6) if d else v for v, d in zip(by_name[k].initial(), delta)]
                  for k, delta in shift.items()}
        text = render(job.program, job.params, values)
        if name in MOVED_TEXT:
            assert MOVED_TEXT[name][0] in text, f"{name}: expected {MOVED_TEXT[name][0]!r}"
            text = text.replace(*MOVED_TEXT[name])
        demo = "pick_and_place_demo.csv"
        if f'"{demo}"' in text:   # the demonstration is found next to the program: point back to it
            text = text.replace(f'"{demo}"', f'"{os.path.relpath(EXAMPLES / demo, folder)}"')
        target = folder / variant
        _write_if_changed(target, text)
        _config_copy(program, target)
        out.append((target, f"{name}, {what}"))
    return out


# ---------------------------------------------------------------- measurements
def sweep_settings():
    from spidp.app.tune import Setting

    out = [Setting("defaults")]
    for (table, key), values in SWEEPS.items():
        for v in values:
            out.append(Setting(f"{key}={v}", {table: {key: v}}))
    return out


def rows_json(settings, programs, outcomes, scores) -> list[dict]:
    from spidp.app.tune import outcome_record

    return [{"setting": s.label, "tables": s.tables,
             "programs": [{"program": str(p.relative_to(ROOT)), "score": sc, **outcome_record(o)}
                          for p, o, sc in zip(programs, row, srow)]}
            for s, row, srow in zip(settings, outcomes, scores)]


def fmt_cell(r: dict) -> str:
    if r["exit_code"] != 0:
        return f"failed (exit {r['exit_code']})"
    cf = {True: "", False: " **not collision-free**", None: ""}[r["collision_free"]]
    return f"{r['objective_after']:.4g} ({100 * r['score']:+.1f} %){cf}, {r['seconds']:.0f} s"


def sweep_table(rows: list[dict]) -> str:
    names = [Path(p["program"]).name for p in rows[0]["programs"]]
    lines = ["| setting | " + " | ".join(names) + " | mean |", "|---" * (len(names) + 2) + "|"]
    for r in rows:
        scores = [p["score"] for p in r["programs"]]
        lines.append(f"| {r['setting']} | " + " | ".join(fmt_cell(p) for p in r["programs"])
                     + f" | {100 * sum(scores) / len(scores):+.1f} % |")
    return "\n".join(lines)


def sensitivity_lines(rows: list[dict]) -> list[str]:
    """Per setting: the largest change of any program's objective, and the runs it made fail that
    succeeded with the defaults; first, the programs that failed with the defaults."""
    def bad(p: dict) -> bool:
        return p["exit_code"] != 0 or p["collision_free"] is False

    defaults = {p["program"]: p for p in rows[0]["programs"]}
    out = [f"- `{Path(name).name}` fails with the defaults: "
           + (p["error"].replace(f"{ROOT}/", "") or "not collision-free") for name, p in defaults.items() if bad(p)]
    for (table, key), _ in SWEEPS.items():
        mine = [r for r in rows if r["setting"].startswith(key + "=")]
        if not mine:
            continue
        changes = [(abs(p["score"]), p["score"], r["setting"], Path(p["program"]).name)
                   for r in mine for p in r["programs"] if not bad(p) and not bad(defaults[p["program"]])]
        failed = [(r["setting"], Path(p["program"]).name) for r in mine for p in r["programs"]
                  if bad(p) and not bad(defaults[p["program"]])]
        if changes and max(changes)[0] == 0.0:
            text = f"`{key}`: no effect on any program (every objective equal to the defaults')"
        elif changes:
            _, score, setting, prog = max(changes)
            text = f"`{key}`: largest change {100 * score:+.2f} % ({prog}, {setting})"
        else:
            text = f"`{key}`: no run to compare"
        if failed:
            text += "; failed or not collision-free where the defaults succeeded: " + \
                ", ".join(f"{p} with {s}" for s, p in failed)
        out.append(f"- {text}.")
    return out


def holdout_table(result, made: dict[Path, str]) -> str:
    from spidp.app.tune import outcome_record

    h = result.holdout
    lines = ["| held-out program | how it was made | defaults | tuned |", "|---|---|---|---|"]
    best = result.best_index
    for j, program in enumerate(result.holdout_programs):
        d = outcome_record(h.outcomes[h.settings.index(0)][j]) | {"score": 0.0}
        t = outcome_record(h.outcomes[h.settings.index(best)][j]) | {"score": h.row(best)[j]}
        lines.append(f"| {program.name} | {made.get(program, '')} | {fmt_cell(d)} | {fmt_cell(t)} |")
    return "\n".join(lines)


def write_doc(command: str, args, programs, made, sweep_rows, result, wall: float, loads, revision: str) -> None:
    from spidp.app.tune import ETA, PENALTY, SPACE

    space = "\n".join(f"| `[{d.table}] {d.key}` | " + (f"one of {', '.join(map(str, d.choices))}" if d.kind == "choice"
                      else f"{'log-uniform' if d.kind == 'log' else 'uniform'} in [{d.lo:g}, {d.hi:g}]")
                      + f" | {DEFAULTS[d.key]} |" for d in SPACE)
    rung_text = ", then ".join(f"{len(r.settings) - 1} settings at {r.iterations} iterations" for r in result.rungs)
    best = result.best
    verdict = ("no trial beat the programs' own settings, so the file written changes nothing"
               if best.is_defaults else
               f"{best.label} ({best.describe()}) scored {100 * result.best_score:+.1f} % on the tuning programs and "
               f"{100 * result.holdout_score:+.1f} % on the held-out variants "
               f"({'better than' if result.holdout_score < 0 else 'not better than'} the defaults there)")
    text = f"""# Tuning SPI-DP's own settings: sensitivity and `spidp-tune`

Generated by `bench/tuning.py`; do not edit by hand. Command (from the repository root):

    {command}

Code measured: {revision}. {wall / 60:.0f} min wall time on the shared 2-core development machine, load average {loads[0]:.1f} at the start
and {loads[1]:.1f} at the end (other sessions were running): the wall times below are measured under that
load and are noisy. Every job is one `spidp-transpile`-style job (`spidp.app.batch.transpile_one`, nothing
written) with {args.iterations} SPI-DP iterations unless a rung says otherwise, run as Ray tasks on
{args.jobs} worker(s).

## The tuner

    spidp-tune PROG... --trials K [--iterations N] [--method halving|random] [--seed S]
               [--jobs N] [--ray-address A] [--holdout PROG...] [--out tuned.toml]
    spidp-transpile PROG --settings tuned.toml

It searches these settings (`spidp.app.tune.SPACE`):

| setting | searched | default |
|---|---|---|
{space}

**Method.** Random search (J. Bergstra and Y. Bengio, "Random search for hyper-parameter optimization",
JMLR 13, 2012), pruned with successive halving (K. Jamieson and A. Talwalkar, "Non-stochastic best arm
identification and hyperparameter optimization", AISTATS 2016; the bracket of Hyperband, Li et al., JMLR
2018) with SPI-DP iterations as the budget: all K sampled settings run every program with N/{ETA}^s
iterations, the best 1/{ETA} run again with {ETA} times as many, until the survivors run N. The
programs' own settings (the defaults) run at every rung as the reference. `--method random` gives every
trial the full N. Samples come from `random.Random(seed)` (trial i is the same for any K) and every job
keeps its own optimizer seed, so a seed gives the same file on one worker or many (tested).

**Score.** Per program, the objective reached relative to the defaults' at the same budget,
`(f - f_defaults) / |f_defaults|` (0: as good; -0.10: 10 % lower objective). A job that fails (an
infeasible start, no plan) or whose planned motions the exact checker does not pass collision-free scores
{PENALTY:g}, worse than any feasible result (where the defaults fail, the best result of the program is the
reference; a program that fails with every setting scores 0 for all). A setting's score is the mean over the
programs; ties go to the defaults, so only a strictly better setting is written. The file holds `[optimizer]` and `[planner]` only,
with the search in its comments; `spidp-transpile --settings` lays it over each program's config.

## Programs

Tuning and sweeps: {', '.join(f'`{p.relative_to(ROOT)}`' for p in programs)}, each with the config next to it.

Held out (never seen by the search), generated by this script into `bench/data/tuning/` with a copy of
each config whose scene and demonstration paths point back to the originals:

{chr(10).join(f'- `{p.relative_to(ROOT)}`: {how}' for p, how in made.items())}

## Sensitivity: one setting at a time

Each row changes one setting from the defaults (a settings file with that key only). Cells: objective reached
(change against the defaults' row), wall time of the job under load; "failed" is a job that stopped with an
error (the exit code), "not collision-free" a result the exact checker rejects.

{sweep_table(sweep_rows)}

{chr(10).join(sensitivity_lines(sweep_rows))}

## Tuned settings against the defaults on held-out programs

`spidp-tune` with {args.trials} trials, seed {args.seed}: {rung_text}. Result: {verdict}.

```
{result.table()}
```

{holdout_table(result, made)}

## Notes

- The score uses the shadow objective and the exact checker only; the executor (docs/executor.md) is not run
  here, so a lower objective is a better prediction, not a measured cycle on the executor.
- `[planner] waypoints` reaches the planner only where the job passes it on as the planned motions' default
  waypoint count (a statement's own `waypoints` option wins); where the waypoints rows above equal the defaults
  exactly, the build measured did not pass it on yet.
- `starts` K runs K initializations as one batch: it costs more time per iteration (see the wall times).
- The held-out variants differ from the tuning programs in their initial values and targets, not in their
  scenes: whether settings carry over to other cells is not measured here.
"""
    DOC.write_text(text, encoding="utf-8")


def code_revision() -> str:
    """The checkout's HEAD, marked when the tree differs from it (what the figures were measured on)."""
    import subprocess

    def git(*args: str) -> str:
        run = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
        return run.stdout.strip() if run.returncode == 0 else ""
    head = git("rev-parse", "--short", "HEAD")
    if not head:
        return "not a git checkout"
    return head + (" with uncommitted changes" if git("status", "--porcelain", "--untracked-files=no") else "")


def shown(path: Path) -> str:
    """``path`` relative to the repository root, or as it is outside it (the smoke run's variants)."""
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="2 programs, the lr sweep only, 2 trials, 3 iterations, 1 held-out variant; no doc")
    ap.add_argument("--smoke", action="store_true",
                    help="1 program, the defaults and one lr, 1 trial, 1 iteration, 1 held-out variant, no Ray; no doc")
    ap.add_argument("--jobs", type=int, default=None, help="Ray workers (default 2, --smoke 1; 1: in this process)")
    ap.add_argument("--iterations", type=int, default=None, help="SPI-DP iterations (default 30, --quick 3, --smoke 1)")
    ap.add_argument("--trials", type=int, default=None, help="spidp-tune trials (default 8, --quick 2, --smoke 1)")
    ap.add_argument("--seed", type=int, default=0, help="spidp-tune seed (default 0)")
    ap.add_argument("--no-doc", action="store_true", help="do not write docs/tuning.md")
    ap.add_argument("--code-rev", default=None,
                    help="the code revision measured, for the doc (default: the checkout's git HEAD)")
    args = ap.parse_args(argv)
    args.iterations = args.iterations or (1 if args.smoke else 3 if args.quick else 30)
    args.trials = args.trials or (1 if args.smoke else 2 if args.quick else 8)
    args.jobs = args.jobs or (1 if args.smoke else 2)
    if not args.smoke:
        return run(args, argv, VARIANTS)
    with tempfile.TemporaryDirectory(prefix="spidp-tuning-") as tmp:   # the tree's variants stay as they are
        return run(args, argv, Path(tmp))


def run(args: argparse.Namespace, argv, folder: Path) -> dict:
    """The sweeps, the tuner and the held-out comparison, with the variants written into ``folder``."""
    from spidp.app.tune import evaluate, program_scores, tune

    t0, load0 = time.perf_counter(), os.getloadavg()[0]
    code = args.code_rev or code_revision()    # before the variants are written: they are this run's output
    made = dict(variants(folder))
    programs = shipped_programs()
    settings = sweep_settings()
    holdout = list(made)
    if args.quick:
        programs, holdout = programs[:2], holdout[:1]
    if args.smoke:
        programs = [EXAMPLES / "peg_in_hole.script"]
        holdout = [folder / SHIFTS["peg_in_hole.script"][0]]
    if args.quick or args.smoke:
        settings = [s for s in settings if s.label == "defaults" or s.label.startswith("lr=")][:2]
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    say(f"sweeps: {len(settings)} settings x {len(programs)} programs, {args.iterations} iterations")
    outcomes = evaluate(programs, settings, args.iterations, jobs=args.jobs,
                        done=lambda o: say(f"  {o.path}: exit {o.exit_code}, {o.seconds:.1f} s"))
    sweep_rows = rows_json(settings, programs, outcomes, program_scores(outcomes))
    print(sweep_table(sweep_rows))
    print("\n".join(sensitivity_lines(sweep_rows)))
    result = tune(programs, args.trials, iterations=args.iterations, seed=args.seed, jobs=args.jobs,
                  holdout=holdout, done=say)
    print(result.table())
    print(holdout_table(result, made))
    wall = time.perf_counter() - t0
    loads = (load0, os.getloadavg()[0])
    if not args.quick and not args.smoke and not args.no_doc:
        command = shlex.join([".venv/bin/python", "bench/tuning.py", *(argv if argv is not None else sys.argv[1:])])
        write_doc(command, args, programs, made, sweep_rows, result, wall, loads, code)
    summary = {"bench": "tuning", "code": code, "iterations": args.iterations,
               "jobs": args.jobs, "trials": args.trials,
               "seed": args.seed, "wall_s": wall, "load_start": loads[0], "load_end": loads[1],
               "sweeps": sweep_rows, "tune": result.to_json()}
    for r in summary["tune"]["rungs"] + ([summary["tune"]["holdout"]] if "holdout" in summary["tune"] else []):
        for s in r["settings"]:
            for p in s["programs"]:
                p["program"] = shown(Path(p["program"]))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
