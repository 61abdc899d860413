"""Many programs in one command: each an independent job, in this process or as Ray tasks.

Which files the command line names and each program's options are ``spidp.app.programs``'
(``expand``, ``config_for``, ``options_for``). ``transpile_one`` runs one job
to an ``Outcome``: its rendered error and exit code, or its summary and the bytes of every output
file. Outputs are committed by the caller (``commit_outcome``), so a task that dies leaves
nothing behind, and a failed program does not stop the others.
"""
from __future__ import annotations

import os
import resource
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from spidp.app.job import SILENT, Job, JobOptions, Progress, read_job
from spidp.app.outputs import commit
from spidp.app.result import JobResult, unchanged
from spidp.lang.diagnostics import SpidpError

__all__ = ["EXIT_OK", "Outcome", "commit_outcome", "heavy", "optimized", "run_serial", "summary_table", "transpile_one"]

EXIT_OK = 0


@dataclass
class Outcome:
    """What one program's job produced."""

    path: Path
    exit_code: int
    error: str = ""                                  # the rendered SpidpError ("prog:3:5: error: ...")
    summary: str = ""
    diff: str = ""
    files: dict[Path, bytes] = field(default_factory=dict)
    seconds: float = 0.0
    result_line: str = ""                            # one line for the batch summary table
    worker: str = ""                                 # where it ran ("in-process", or a Ray node/pid)
    metrics: dict = field(default_factory=dict)      # objective, cycle time, success, checks (see _metrics)
    peak_rss_mb: float = 0.0                         # peak resident memory of the process that ran it

    @property
    def ok(self) -> bool:
        return self.exit_code == EXIT_OK


def transpile_one(path: Path, options: JobOptions, want_diff: bool = False) -> Outcome:
    """One program's job, start to end, in this process (Ctrl-C propagates)."""
    t0 = time.perf_counter()
    try:
        job = read_job(path, options)
        result = optimized(job) if job.will_optimize else unchanged(job)
        files = result.files()
        return Outcome(path, EXIT_OK, summary=result.summary, diff=result.diff() if want_diff else "",
                       files=files, seconds=time.perf_counter() - t0, result_line=_result_line(result),
                       worker=f"pid {os.getpid()}", metrics=_metrics(result), peak_rss_mb=_peak_rss_mb())
    except SpidpError as err:
        return Outcome(path, err.exit_code, error=err.render(), seconds=time.perf_counter() - t0,
                       result_line=err.message, worker=f"pid {os.getpid()}", peak_rss_mb=_peak_rss_mb())


def heavy():
    """``spidp.app.api``, the half of the app that needs torch and the planner, loaded on first
    use: ``--version``, ``--help``, ``--list-params`` and a job with nothing to optimize never
    import it (the one such gate of the app)."""
    from spidp.app import api   # torch and the planner: only work that needs them loads them
    return api


def optimized(job: Job) -> JobResult:
    """The result of a job that optimizes: its world built and SPI-DP run (``spidp.app.api``)."""
    loaded = heavy().LoadedJob(job)
    loaded.world()                        # a bad scene or start is an error before the first iteration
    return loaded.optimize()


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # kB on Linux


def _metrics(result) -> dict:
    """Figures a sweep compares runs by: objective and predictions before/after, and whether
    every checked motion was collision-free (None: nothing was checked)."""
    opt = result.optimization
    out: dict = {"changed": result.changed,
                 "collision_free": all(c["collision_free"] for c in result.checks) if result.checks else None,
                 "min_clearance_m": min((c["min_distance_m"] for c in result.checks), default=None)}
    if opt is not None:
        out.update(objective_before=opt.objective_before, objective_after=opt.objective_after,
                   cycle_time_before=opt.cycle_time_before, cycle_time_after=opt.cycle_time_after,
                   success_before=opt.success_before, success_after=opt.success_after,
                   iterations=opt.iterations, wall_s=opt.wall_s)
    return out


def _result_line(result) -> str:
    opt = result.optimization
    if opt is None:
        return "written back unchanged" if not result.changed else "written"
    return (f"cycle {opt.cycle_time_before:.2f} -> {opt.cycle_time_after:.2f} s, "
            f"success {opt.success_before:.2f} -> {opt.success_after:.2f}")


def commit_outcome(outcome: Outcome, progress: Progress | None = None) -> Outcome:
    """Write a successful outcome's files (together); a write failure becomes its error."""
    if not outcome.ok or not outcome.files:
        return outcome
    try:
        with (progress or SILENT).phase(f"write {len(outcome.files)} file{'s' if len(outcome.files) > 1 else ''}"):
            commit(outcome.files)
    except SpidpError as err:
        return replace(outcome, exit_code=err.exit_code, error=err.render(), result_line=err.message)
    return outcome


def run_serial(paths: list[Path], options: Callable[[Path], JobOptions], want_diff: bool,
               done: Callable[[Outcome], None]) -> list[Outcome]:
    """Every program in turn in this process; ``done`` sees each outcome as it is committed."""
    out = []
    for path in paths:
        outcome = commit_outcome(transpile_one(path, options(path), want_diff))
        done(outcome)
        out.append(outcome)
    return out


def summary_table(outcomes: list[Outcome]) -> str:
    rows = [("PROGRAM", "EXIT", "TIME", "RESULT")]
    for o in outcomes:
        rows.append((str(o.path), str(o.exit_code), f"{o.seconds:.1f} s", o.result_line))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3] for r in rows]
    failed = sum(not o.ok for o in outcomes)
    lines.append(f"{len(outcomes) - failed} of {len(outcomes)} programs succeeded")
    return "\n".join(lines)
