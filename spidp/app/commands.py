"""What ``spidp-transpile`` does with programs once its command line is parsed
(``spidp.app.cli``): run one program or many (``spidp.app.batch``, ``spidp.app.scale``) and print
each outcome, its progress on stderr (``StderrProgress``) and the tables. ``--list-plugins`` and
``--list-params`` are ``spidp.app.listing``'s.

Kept apart from the parser so that ``--version`` and ``--help`` answer without loading the job
machinery (the config, the plugins, the parsers)."""
from __future__ import annotations

import argparse
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from spidp.app import batch
from spidp.app.job import JobOptions
from spidp.app.listing import job_options, prints_only, programs
from spidp.app.programs import options_for
from spidp.app.scale import run_on_ray


def run(args: argparse.Namespace, prog: str) -> int:
    """The command line's work once it is parsed (``prog``: the command's name in messages)."""
    paths, several = programs(args)
    only_print = prints_only(args)
    progress = (args.progress or sys.stderr.isatty()) and not args.no_progress and not several
    base = job_options(args, several, StderrProgress(prog) if progress else None)

    def options(path: Path) -> JobOptions:
        return options_for(path, base, several, use_found_config=not args.no_config)

    if not several:
        outcome = batch.commit_outcome(batch.transpile_one(paths[0], options(paths[0]), args.diff), base.progress)
        _print_outcome(outcome, args.diff, header=False)
        if outcome.ok and only_print:
            print(f"{prog}: no program was written: --diff without -o or --in-place only prints the diff",
                  file=sys.stderr)
        return outcome.exit_code
    done = lambda o: _print_outcome(o, args.diff, header=True)  # noqa: E731
    if args.jobs > 1 or args.ray_address:
        outcomes = run_on_ray(paths, options, args.diff, done, jobs=args.jobs, address=args.ray_address,
                              device=args.device)
    else:
        outcomes = batch.run_serial(paths, options, args.diff, done)
    print(batch.summary_table(outcomes), file=sys.stderr)
    if args.diff:
        print(f"{prog}: no program was written: --diff without -o or --in-place only prints the diffs",
              file=sys.stderr)
    return max((o.exit_code for o in outcomes), default=0)


def _print_outcome(outcome, diff: bool, header: bool) -> None:
    if header:
        print(f"== {outcome.path}", file=sys.stderr)
    if outcome.error:
        print(outcome.error, file=sys.stderr)
    elif outcome.summary:
        print(outcome.summary, file=sys.stderr)
    if diff and outcome.diff:
        sys.stdout.write(outcome.diff)


# ---------------------------------------------------------------- progress
class StderrProgress:
    """A job's progress on stderr (``spidp.app.job.Progress``): one line per phase with its time
    when it is done; on a terminal also the running phase and a bar of its steps, redrawn in
    place. A phase that fails prints nothing (the error follows), nor one that took no time."""

    BAR = 24
    SHOWN = 0.05      # s: a phase that took less (nothing to do, no scene to check against) prints no line

    def __init__(self, prog: str) -> None:
        self.prog = prog
        self._name = ""
        self._started = 0.0

    @property
    def _tty(self) -> bool:
        return sys.stderr.isatty()

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        outer, outer_started = self._name, self._started
        self._name, self._started = name, time.perf_counter()
        self._draw(f"{name} ...")
        try:
            yield
        except BaseException:
            self._draw("")
            raise
        finally:
            seconds = time.perf_counter() - self._started
            self._name, self._started = outer, outer_started
        self._draw("")
        if seconds >= self.SHOWN:
            print(f"{self.prog}: {name}: {seconds:.1f} s", file=sys.stderr, flush=True)

    def step(self, done: int, total: int, note: str = "") -> None:
        if total <= 0:
            return
        filled = round(self.BAR * done / total)
        elapsed = time.perf_counter() - self._started
        self._draw(f"{self._name} [{'#' * filled}{'.' * (self.BAR - filled)}] {done}/{total} "
                   f"{elapsed:.0f} s {note}".rstrip())

    def _draw(self, text: str) -> None:
        """Redraw the running line on a terminal (nothing elsewhere)."""
        if self._tty:
            sys.stderr.write("\r\033[K" + (f"{self.prog}: {text}" if text else ""))
            sys.stderr.flush()
