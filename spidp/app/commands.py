"""What ``spidp-transpile`` does once its command line is parsed (``spidp.app.cli``): list the
plugins or the parameters, run one program or many (``spidp.app.batch``, ``spidp.app.scale``) and
print each outcome, its progress on stderr (``StderrProgress``) and the tables.

Kept apart from the parser so that ``--version`` and ``--help`` answer without loading the job
machinery (the config, the plugins, the parsers)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from spidp.app import batch
from spidp.app.job import JobOptions, param_record, pattern_matches, read_job
from spidp.app.report import finite
from spidp.app.scale import run_on_ray
from spidp.lang.diagnostics import SpidpError
from spidp.plugins.manager import plugin_listing


def _weights(items: list[str]) -> dict[str, float]:
    weights = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            weights[name.strip()] = float(value) if sep else 1.0
        except ValueError:
            raise SpidpError(f"--objective {item!r}: the weight must be a number (NAME=WEIGHT)") from None
    return weights


def run(args: argparse.Namespace, prog: str) -> int:
    """The command line's work once it is parsed (``prog``: the command's name in messages)."""
    if args.list_plugins:
        rows = plugin_listing()
        print(json.dumps(rows, indent=2) if args.json else _plugins_table(rows))
        return 0
    paths = batch.expand(args.programs)
    several = len(paths) > 1 or len(args.programs) > 1 or any(Path(p).is_dir() for p in args.programs)
    if several and (args.output or args.in_place or args.list_params):
        raise SpidpError("-o, --in-place and --list-params take one program",
                         notes=[f"{len(paths)} programs were given; each output goes next to its program"])
    if args.jobs > 1 and not several:
        raise SpidpError("--jobs N runs several programs; give more than one")
    only_print = args.list_params or (args.diff and args.output is None and not args.in_place)
    progress = ((args.progress or sys.stderr.isatty()) and not args.no_progress and not several
                and not args.list_params)
    base = JobOptions(
        config=args.config, settings=args.settings, frontend=args.frontend, scene=args.scene, robot=args.robot,
        iterations=0 if args.list_params else args.iterations, starts=args.starts, seed=args.seed, lr=args.lr,
        objective=_weights(args.objective), device=args.device, strict=args.strict,
        accept=tuple(args.accept_collision), require_certified=args.require_certified, output=args.output,
        in_place=args.in_place,
        write_program=not only_print, report=args.report, plot=args.plot, viz=args.viz,
        free=tuple(args.free), progress=StderrProgress(prog) if progress else None)

    def options(path: Path) -> JobOptions:
        return batch.options_for(path, base, several, use_found_config=not args.no_config)

    if args.list_params:
        job = read_job(paths[0], options(paths[0]))
        print(_params_json(job) if args.json else _params_table(job))
        return 0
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


# ---------------------------------------------------------------- output formats
def _params_json(job) -> str:
    records = [finite(param_record(job, p)) for p in job.params]
    return json.dumps(records, indent=2, ensure_ascii=False)


def _params_table(job) -> str:
    header = ("NAME", "KIND", "VALUE", "AT", "STATUS", "BOUNDS", "REASON")
    rows = [header]
    for p in job.params:
        r = param_record(job, p)
        rows.append((r["name"], str(r["kind"]), _short_value(r["value"], r["unit"]),
                     f"{r['line']}:{r['col']}", "free" if r["free"] else "fixed",
                     _bounds_text(p.initial() if p.literals else None, r["bounds"], r["free"]),
                     str(r["reason"] or "")))
    if len(rows) == 1:
        return "no parameters found"
    widths = [max(len(row[i]) for row in rows) for i in range(len(header) - 1)]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)) + "  " + row[-1] for row in rows]
    for m in pattern_matches(job):
        freed = ", ".join(m["free"]) or "none"
        lines.append(f"pattern {m['pattern']} ({m['origin']}): {len(m['matched'])} matched, "
                     f"{len(m['free'])} free: {freed}")
    return "\n".join(line.rstrip() for line in lines)


def _bounds_text(value: list[float] | None, bounds: list | None, free: bool) -> str:
    """``[0.05, 3]``, ``±[0.02, 0.02, 0.05, 0, 0, 0]`` (around the value), ``unbounded`` or ``-``."""
    if bounds is None:
        return "unbounded" if free else "-"
    lo, hi = bounds
    fmt = lambda x: f"{x:.4g}"  # noqa: E731
    if value is not None and len(value) > 1 and all(abs((v - a) - (b - v)) < 1e-9 for v, a, b in zip(value, lo, hi)):
        return "±[" + ", ".join(fmt(b - v) for v, b in zip(value, hi)) + "]"
    if len(lo) == 1:
        return f"[{fmt(lo[0])}, {fmt(hi[0])}]"
    return "[" + ", ".join(f"{fmt(a)}..{fmt(b)}" for a, b in zip(lo, hi)) + "]"


def _short_value(value, unit) -> str:
    if isinstance(value, (list, tuple)):
        text = "[" + ", ".join(_short_value(v, None) for v in value) + "]"
    elif isinstance(value, float):
        text = f"{value:.6g}"
    else:
        text = str(value)
    return f"{text} {unit}" if unit else text


def _plugins_table(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        lines.append(f"{r['plugin']} ({r['distribution']} {r['version']})")
        for kind in ("frontends", "skills", "objectives"):
            if r[kind]:
                lines.append(f"  {kind}: {', '.join(r[kind])}")
    return "\n".join(lines)
