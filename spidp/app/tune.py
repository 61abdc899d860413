"""``spidp-tune``: choose optimizer and planner settings that suit a set of programs.

SPI-DP's results depend on its own settings (the paper names the learning rate and the GP and
collision covariances as its limitation). ``spidp-tune PROG... --trials K`` searches them over
the programs and writes the best as a settings file (``[optimizer]`` and ``[planner]`` tables)
that ``spidp-transpile --settings FILE`` lays over each program's config.

Search: random search (Bergstra and Bengio, JMLR 13, 2012) over ``SPACE``, pruned by successive
halving (Jamieson and Talwalkar, AISTATS 2016) with SPI-DP iterations as the budget: every
sampled setting runs every program for a few iterations, the best third runs again with three
times the iterations, until the survivors run the full ``--iterations``. ``--method random``
runs every setting for the full budget instead. The samples come from ``random.Random(seed)``
and every job keeps its own optimizer seed, so a seed gives the same file on one worker or many.

Score: each program's objective relative to what the programs' own settings (the "defaults",
run alongside at every budget) reach, ``(f - f_defaults) / |f_defaults|`` (0: as good, -0.1:
10 % lower); a program that fails or whose planned motions the exact checker does not pass
collision-free scores ``PENALTY``. A setting's score is the mean over the programs; ties go to the
earlier setting, the defaults first, so a setting must be strictly better to be written. A
program that fails with every setting counts 0 for all (it cannot tell them apart).

Each (setting, program) pair is one job (``spidp.app.batch.transpile_one``), in this process or
as a Ray task (``spidp.app.scale.run_on_ray``). Settings travel by value, so a cluster needs only
the programs, their configs and scenes at the same paths on every node.
"""
from __future__ import annotations

import argparse
import math
import os
import random
import signal
import statistics
import sys
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

from spidp.app.batch import Outcome, transpile_one
from spidp.app.cli import Parser, int_at_least, run_command
from spidp.app.job import JobOptions, read_job
from spidp.app.outputs import commit
from spidp.app.programs import config_for, expand
from spidp.app.scale import run_on_ray
from spidp.lang.diagnostics import EXIT_INTERRUPTED, ConfigError, InfeasibleError

PROG = "spidp-tune"
PENALTY = 10.0          # score of a failed or not collision-free program (the defaults score 0)
ETA = 3                 # successive halving keeps 1/ETA of the settings per rung, with ETA x iterations
MIN_ITERATIONS = 2      # the first rung's iterations are never fewer


@dataclass(frozen=True)
class Dim:
    """One searched setting: a key of the ``[optimizer]`` or ``[planner]`` table."""

    table: str
    key: str
    kind: str                              # "log" (log-uniform), "uniform" or "choice"
    lo: float = 0.0
    hi: float = 0.0
    choices: tuple[int, ...] = ()

    def sample(self, rng: random.Random) -> float | int:
        if self.kind == "choice":
            return rng.choice(self.choices)
        if self.kind == "log":
            value = math.exp(rng.uniform(math.log(self.lo), math.log(self.hi)))
        else:
            value = rng.uniform(self.lo, self.hi)
        return float(f"{value:.3g}")       # 3 significant digits: a readable file, no false precision


#: What is searched, around the defaults (lr 0.05, starts 1, qc 1, sigma_obs 0.01, epsilon 0.03, 32 waypoints).
SPACE: tuple[Dim, ...] = (
    Dim("optimizer", "lr", "log", 0.01, 0.3),
    Dim("optimizer", "starts", "choice", choices=(1, 2, 4)),
    Dim("planner", "qc", "log", 0.1, 10.0),
    Dim("planner", "sigma_obs", "log", 0.003, 0.03),
    Dim("planner", "epsilon", "uniform", 0.01, 0.05),
    Dim("planner", "waypoints", "choice", choices=(16, 24, 32, 48)),
)


@dataclass
class Setting:
    """Values for some ``[optimizer]``/``[planner]`` keys; none: the programs' own settings."""

    label: str
    tables: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def is_defaults(self) -> bool:
        return not any(self.tables.values())

    def toml(self, comments: Sequence[str] = ()) -> str:
        """The settings file (``spidp-transpile --settings``): both tables, always present."""
        lines = [f"# {c}" if c else "#" for c in comments]
        for table in ("optimizer", "planner"):
            lines += ([""] if lines else []) + [f"[{table}]"]
            lines += [f"{k} = {v!r}" for k, v in sorted(self.tables.get(table, {}).items())]
        return "\n".join(lines) + "\n"

    def describe(self) -> str:
        items = [f"{k}={v}" for t in ("optimizer", "planner") for k, v in sorted(self.tables.get(t, {}).items())]
        return ", ".join(items) if items else "the programs' own settings"


def sample_settings(trials: int, seed: int, space: Sequence[Dim] = SPACE) -> list[Setting]:
    """The defaults, then ``trials`` random settings (trial i is the same for any ``trials``)."""
    rng = random.Random(seed)
    out = [Setting("defaults")]
    for i in range(1, trials + 1):
        tables: dict[str, dict[str, Any]] = {}
        for dim in space:
            tables.setdefault(dim.table, {})[dim.key] = dim.sample(rng)
        out.append(Setting(f"trial {i}", tables))
    return out


def schedule(trials: int, iterations: int, method: str = "halving") -> list[tuple[int, int]]:
    """The rungs as (sampled settings run, iterations): successive halving keeps the best
    1/ETA with ETA times the iterations; the last rung runs ``iterations``."""
    rungs = 0
    while (method == "halving" and ETA ** (rungs + 1) <= trials
           and iterations / ETA ** (rungs + 1) >= MIN_ITERATIONS):
        rungs += 1
    return [(max(1, trials // ETA ** i), max(1, round(iterations / ETA ** (rungs - i)))) for i in range(rungs + 1)]


# ---------------------------------------------------------------- running the jobs
@dataclass
class PairRunner:
    """Runs one (setting, program) pair: a Ray task body or a plain call. ``pairs`` maps each
    task key to its program and settings text; the settings file is written where the job runs."""

    pairs: dict[Path, tuple[Path, str]]

    def __call__(self, key: Path, options: JobOptions, want_diff: bool = False) -> Outcome:
        program, text = self.pairs[key]
        if not text:
            return replace(transpile_one(program, options, want_diff), path=key)
        with tempfile.TemporaryDirectory(prefix="spidp-tune-") as folder:
            settings = Path(folder) / "settings.toml"
            settings.write_text(text, encoding="utf-8")
            return replace(transpile_one(program, replace(options, settings=settings), want_diff), path=key)


def evaluate(programs: Sequence[Path], settings: Sequence[Setting], iterations: int, *, jobs: int = 1,
             address: str | None = None, done: Callable[[Outcome], None] | None = None) -> list[list[Outcome]]:
    """Every setting on every program with ``iterations`` SPI-DP iterations: outcomes by
    setting, then program. No program output is written. Ctrl-C raises KeyboardInterrupt."""
    pairs: dict[Path, tuple[Path, str]] = {}
    base: dict[Path, JobOptions] = {}
    for s in settings:
        for program in programs:
            key = Path(f"{program}@{s.label.replace(' ', '')}")
            pairs[key] = (program, "" if s.is_defaults else s.toml())
            base[key] = JobOptions(config=config_for(program), iterations=iterations, write_program=False)
    runner, keys = PairRunner(pairs), list(pairs)
    report = done or (lambda o: None)
    if jobs > 1 or address:
        outcomes = run_on_ray(keys, base.__getitem__, False, report, jobs=jobs, address=address, runner=runner)
        if any(o.exit_code == EXIT_INTERRUPTED for o in outcomes):
            raise KeyboardInterrupt
    else:
        outcomes = []
        for key in keys:
            outcomes.append(runner(key, base[key]))
            report(outcomes[-1])
    n = len(programs)
    return [outcomes[i * n:(i + 1) * n] for i in range(len(settings))]


# ---------------------------------------------------------------- scoring
def objective_of(outcome: Outcome) -> float | None:
    """The objective a job reached, or None when it failed or is not collision-free."""
    if not outcome.ok or outcome.metrics.get("collision_free") is False:
        return None
    value = outcome.metrics.get("objective_after")
    if value is None:
        return 0.0                                   # nothing was optimized: every setting is equal
    return float(value) if math.isfinite(value) else None


def program_scores(rows: Sequence[Sequence[Outcome]], reference: int = 0) -> list[list[float]]:
    """Per setting and program: the objective relative to row ``reference`` (the defaults), or
    ``PENALTY``. Where the reference failed, the best objective of that program is the reference;
    a program that failed with every setting tells them apart in nothing and scores 0 for all."""
    out = [[0.0] * len(rows[0]) for _ in rows]
    for j in range(len(rows[0])):
        values = [objective_of(row[j]) for row in rows]
        ref = values[reference]
        if ref is None:
            ref = min((v for v in values if v is not None), default=None)
        if ref is None:
            continue
        for i, v in enumerate(values):
            out[i][j] = PENALTY if v is None else min((v - ref) / max(abs(ref), 1e-9), PENALTY)
    return out


@dataclass
class Rung:
    """One budget of the search: which settings ran, what every job gave, their scores."""

    iterations: int
    settings: list[int]                    # indices into TuneResult.settings; 0 (the defaults) first
    outcomes: list[list[Outcome]]
    scores: list[list[float]]

    def row(self, index: int) -> list[float]:
        """Per-program scores of setting ``index``."""
        return self.scores[self.settings.index(index)]

    def score(self, index: int) -> float:
        return statistics.fmean(self.row(index))

    def ranked(self) -> list[int]:
        """Settings, best first (ties: the earlier setting, the defaults first)."""
        return sorted(self.settings, key=lambda i: (self.score(i), i))

    def to_json(self, settings: Sequence[Setting], programs: Sequence[Path]) -> dict:
        return {"iterations": self.iterations,
                "settings": [{"label": settings[i].label, "score": self.score(i),
                              "programs": [{"program": str(p), "score": s, **outcome_record(o)}
                                           for p, s, o in zip(programs, self.scores[k], self.outcomes[k])]}
                             for k, i in enumerate(self.settings)]}


@dataclass
class TuneResult:
    programs: list[Path]
    settings: list[Setting]
    rungs: list[Rung]
    seed: int
    holdout_programs: list[Path] = field(default_factory=list)
    holdout: Rung | None = None            # the defaults and the best on the held-out programs

    @property
    def best(self) -> Setting:
        return self.settings[self.best_index]

    @property
    def best_index(self) -> int:
        return self.rungs[-1].ranked()[0]

    @property
    def best_score(self) -> float:
        return self.rungs[-1].score(self.best_index)

    @property
    def holdout_score(self) -> float | None:
        """The best setting's mean score on the held-out programs (0.0 when the defaults won)."""
        return None if self.holdout is None else self.holdout.score(self.best_index)

    def file_text(self) -> str:
        top = self.rungs[-1]
        lines = [f"written by {PROG}: {self.describe_method()}, seed {self.seed}, "
                 f"{len(self.settings) - 1} trials, {top.iterations} iterations, over:"]
        lines += [f"  {p}" for p in self.programs]
        if self.best.is_defaults:
            lines.append("no trial beat the programs' own settings: these tables change nothing")
        else:
            lines.append(f"{self.best.label}: mean objective {100 * self.best_score:+.1f} % against the "
                         f"programs' own settings (per program: "
                         + ", ".join(f"{s:+.3f}" for s in top.row(self.best_index)) + ")")
        if self.holdout is not None and not self.best.is_defaults:
            lines.append(f"held out ({len(self.holdout_programs)} programs): mean objective "
                         f"{100 * self.holdout_score:+.1f} % against their own settings")
        lines.append("use: spidp-transpile PROG --settings THIS_FILE")
        return self.best.toml(lines)

    def describe_method(self) -> str:
        if len(self.rungs) == 1:
            return "random search"
        its = ", ".join(str(r.iterations) for r in self.rungs)
        return f"random search with successive halving (eta {ETA}, iterations {its})"

    def table(self) -> str:
        """The final rung (and the held-out check) as text."""
        top = self.rungs[-1]
        names = [p.name for p in self.programs]
        lines = [f"{self.describe_method()}: {top.iterations} iterations, score = mean relative objective "
                 f"change against the programs' own settings (lower is better; {PENALTY:g}: failed or not "
                 f"collision-free)", "SETTING     SCORE  " + "  ".join(names) + "  VALUES"]
        for i in top.ranked():
            row = top.row(i)
            lines.append(f"{self.settings[i].label:<10} {top.score(i):+7.3f}  "
                         + "  ".join(f"{s:+.3f}".ljust(len(n)) for s, n in zip(row, names))
                         + f"  {self.settings[i].describe()}")
        if self.holdout is not None:
            lines.append(f"held out: {self.best.label} scores {self.holdout_score:+.3f} on "
                         + ", ".join(f"{p.name} {s:+.3f}" for p, s in
                                     zip(self.holdout_programs, self.holdout.row(self.best_index))))
        return "\n".join(lines)

    def to_json(self) -> dict:
        out = {"method": self.describe_method(), "seed": self.seed, "programs": [str(p) for p in self.programs],
               "best": {"label": self.best.label, "tables": self.best.tables, "score": self.best_score},
               "rungs": [r.to_json(self.settings, self.programs) for r in self.rungs]}
        if self.holdout is not None:
            out["holdout"] = self.holdout.to_json(self.settings, self.holdout_programs)
            out["holdout_score"] = self.holdout_score
        return out


def outcome_record(o: Outcome) -> dict:
    m = o.metrics
    return {"exit_code": o.exit_code, "objective_before": m.get("objective_before"),
            "objective_after": m.get("objective_after"), "collision_free": m.get("collision_free"),
            "seconds": o.seconds, "error": o.error.splitlines()[0] if o.error else ""}


def tune(programs: Sequence[Path], trials: int, *, iterations: int = 30, seed: int = 0, jobs: int = 1,
         address: str | None = None, holdout: Sequence[Path] = (), method: str = "halving",
         done: Callable[[str], None] | None = None) -> TuneResult:
    """Search the settings over ``programs`` (see the module docstring); with ``holdout``, run
    the defaults and the best setting on those programs too."""
    say = done or (lambda line: None)
    settings = sample_settings(trials, seed)
    programs = list(programs)
    rungs: list[Rung] = []
    alive = list(range(1, trials + 1))
    plan = schedule(trials, iterations, method)
    for k, (count, its) in enumerate(plan):
        alive = alive[:count] if not rungs else [i for i in rungs[-1].ranked() if i != 0][:count]
        indices = [0] + sorted(alive)
        say(f"rung {k + 1}/{len(plan)}: {len(indices) - 1} settings and the defaults, {its} iterations, "
            f"{len(programs)} programs")
        rows = evaluate(programs, [settings[i] for i in indices], its, jobs=jobs, address=address,
                        done=lambda o: say("  " + _progress(o)))
        rungs.append(Rung(its, indices, rows, program_scores(rows)))
    result = TuneResult(programs, settings, rungs, seed, list(holdout))
    if all(objective_of(o) is None for row in rungs[-1].outcomes for o in row):
        first = next(o.error for row in rungs[-1].outcomes for o in row if o.error)
        raise InfeasibleError("no setting gave a result on any program; nothing was written", notes=[first])
    if holdout:
        say(f"held out: the defaults and {result.best.label} on {len(holdout)} programs, {iterations} iterations")
        chosen = sorted({0, result.best_index})
        rows = evaluate(list(holdout), [settings[i] for i in chosen], iterations, jobs=jobs, address=address,
                        done=lambda o: say("  " + _progress(o)))
        result.holdout = Rung(iterations, chosen, rows, program_scores(rows))
    return result


def _progress(o: Outcome) -> str:
    if not o.ok:
        return f"{o.path}: failed ({o.error.splitlines()[0] if o.error else o.result_line})"
    m = o.metrics
    cf = {True: "collision-free", False: "NOT collision-free", None: "nothing to check"}[m.get("collision_free")]
    if m.get("objective_after") is None:
        return f"{o.path}: nothing optimized, {cf} ({o.seconds:.1f} s)"
    return f"{o.path}: objective {m['objective_before']:.4g} -> {m['objective_after']:.4g}, {cf} ({o.seconds:.1f} s)"


# ---------------------------------------------------------------- command line
def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog=PROG, description="Search the optimizer and planner settings over a set of programs and write "
                               "the best as a settings file for spidp-transpile --settings.")
    parser.add_argument("programs", metavar="PROG", nargs="+",
                        help="the programs to tune on: files, folders or globs (each with its config next to it)")
    parser.add_argument("--trials", type=int_at_least(1), required=True, metavar="K",
                        help="random settings to try (besides the programs' own settings)")
    parser.add_argument("--iterations", type=int_at_least(1), default=30, metavar="N",
                        help="SPI-DP iterations of the full budget (default 30)")
    parser.add_argument("--method", choices=("halving", "random"), default="halving",
                        help="halving: successive halving over iterations (default); random: every trial "
                             "with the full budget")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampled settings (default 0)")
    parser.add_argument("--jobs", type=int_at_least(1), default=1, metavar="N",
                        help="run the jobs as Ray tasks on N workers (default 1: in this process)")
    parser.add_argument("--ray-address", metavar="ADDRESS", default=os.environ.get("RAY_ADDRESS"),
                        help="run on an existing Ray cluster (default: $RAY_ADDRESS)")
    parser.add_argument("--holdout", nargs="+", default=[], metavar="PROG",
                        help="programs not tuned on: the defaults and the best setting are compared on them")
    parser.add_argument("--out", default="tuned.toml", metavar="FILE",
                        help="the settings file to write (default tuned.toml)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (argparse usage errors exit with 2)."""
    args = build_parser().parse_args(argv)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # even when started with SIGINT ignored
    try:
        return run_command(PROG, lambda: _tune_and_write(args))
    finally:
        signal.signal(signal.SIGINT, previous)


def _tune_and_write(args: argparse.Namespace) -> int:
    programs, holdout, out = _checked(args)
    result = tune(programs, args.trials, iterations=args.iterations, seed=args.seed, jobs=args.jobs,
                  address=args.ray_address, holdout=holdout, method=args.method,
                  done=lambda line: print(line, file=sys.stderr))
    commit({out: result.file_text().encode("utf-8")})
    print(result.table())
    print(f"wrote {out} ({result.best.label}: {result.best.describe()})")
    return 0


def _checked(args: argparse.Namespace) -> tuple[list[Path], list[Path], Path]:
    """The programs, the held-out programs and the output, all checked before any work: every
    program loads (syntax, config, parameters), the sets are disjoint, the output is writable."""

    programs, holdout = expand(args.programs), expand(args.holdout) if args.holdout else []
    both = {p.resolve() for p in programs} & {p.resolve() for p in holdout}
    if both:
        raise ConfigError(f"--holdout {sorted(both)[0]} is also a program to tune on",
                          notes=["a held-out program must not be part of the search"])
    for path in programs + holdout:
        read_job(path, JobOptions(config=config_for(path), iterations=0, write_program=False))
    out = Path(args.out)
    folder = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder, not a file")
    if out.suffix != ".toml":
        raise ConfigError(f"--out {out}: a settings file is TOML and its name ends in .toml")
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out}: the folder {folder} does not exist or is not writable")
    configs = [c.resolve() for c in map(config_for, programs + holdout) if c is not None]
    if out.resolve() in configs:
        raise ConfigError(f"--out {out} is the config of a program; refusing to overwrite it",
                          notes=["the settings file is laid over the configs: give it its own name"])
    return programs, holdout, out


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
