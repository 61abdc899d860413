"""``--list-plugins`` and ``--list-params``: what they print, and what every command of
``spidp-transpile`` reads off its parsed command line (``programs``, ``job_options``,
``prints_only``).

Apart from ``spidp.app.commands`` (which runs jobs: the batch, the writer, Ray) so that listing
loads only the job record, the config and the plugins (issue 17: ``--list-params`` under 0.3 s)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from spidp.app.job import JobOptions, Progress, param_record, pattern_matches, read_job
from spidp.app.programs import expand, options_for
from spidp.app.report import finite
from spidp.lang.diagnostics import SpidpError
from spidp.plugins.manager import plugin_listing


def run(args: argparse.Namespace, prog: str) -> int:
    """``--list-plugins`` (it wins when both are given) or ``--list-params`` of one program."""
    if args.list_plugins:
        rows = plugin_listing()
        print(json.dumps(rows, indent=2) if args.json else _plugins_table(rows))
        return 0
    paths, several = programs(args)
    options = options_for(paths[0], job_options(args, several, None), several, use_found_config=not args.no_config)
    job = read_job(paths[0], options)
    print(_params_json(job) if args.json else _params_table(job))
    return 0


def programs(args: argparse.Namespace) -> tuple[list[Path], bool]:
    """The program files the command line names, and whether they are several (then each is an
    independent job); the options that take one program refused for several."""
    paths = expand(args.programs)
    several = len(paths) > 1 or len(args.programs) > 1 or any(Path(p).is_dir() for p in args.programs)
    if several and (args.output or args.in_place or args.list_params):
        raise SpidpError("-o, --in-place and --list-params take one program",
                         notes=[f"{len(paths)} programs were given; each output goes next to its program"])
    if args.jobs > 1 and not several:
        raise SpidpError("--jobs N runs several programs; give more than one")
    return paths, several


def job_options(args: argparse.Namespace, several: bool, progress: Progress | None) -> JobOptions:
    """The options every program's job starts from (``options_for`` adds its own config)."""
    return JobOptions(
        config=args.config, settings=args.settings, frontend=args.frontend, scene=args.scene, robot=args.robot,
        iterations=0 if args.list_params else args.iterations, starts=args.starts, seed=args.seed, lr=args.lr,
        objective=_weights(args.objective), device=args.device, strict=args.strict,
        accept=tuple(args.accept_collision), require_certified=args.require_certified, output=args.output,
        in_place=args.in_place,
        write_program=not prints_only(args), report=args.report, plot=args.plot, viz=args.viz,
        free=tuple(args.free), progress=progress)


def prints_only(args: argparse.Namespace) -> bool:
    """Whether the command writes no program: listing parameters, or ``--diff`` without ``-o``
    or ``--in-place``."""
    return args.list_params or (args.diff and args.output is None and not args.in_place)


def _weights(items: list[str]) -> dict[str, float]:
    weights = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            weights[name.strip()] = float(value) if sep else 1.0
        except ValueError:
            raise SpidpError(f"--objective {item!r}: the weight must be a number (NAME=WEIGHT)") from None
    return weights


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
