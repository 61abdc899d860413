"""``spidp-transpile``: read a robot program, find its parameters, write the program back.

The output always goes through parse -> find_parameters -> emit -> splice, so a run without
changes proves the round trip: the output is byte for byte the input. Errors are rendered as
``PROG:LINE:COL: error: ...`` on stderr; no output file is written when anything fails.
"""
from __future__ import annotations

import argparse
import difflib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from spidp import __version__
from spidp.emit.blocks import Block
from spidp.emit.writer import render
from spidp.lang.diagnostics import ConfigError, SpidpError
from spidp.plugins.manager import frontend_for
from spidp.lang.source import SourceText, encode_text, write_atomic

PROG = "spidp-transpile"


def build_parser() -> argparse.ArgumentParser:
    """The whole command line in one place, so later options are added here."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Optimize the numeric parameters of a robot program and write the program "
                    "back, changing only those numbers.")
    parser.add_argument("program", metavar="PROG", nargs="?", help="the program to optimize")
    parser.add_argument("-o", "--output", metavar="OUT",
                        help="where to write the result (default: PROG with an '.optimized' "
                             "infix, e.g. prog.optimized.script)")
    parser.add_argument("--iterations", type=_non_negative_int, default=None, metavar="N",
                        help="SPI-DP iterations (default: [optimizer] iterations of the config, else 50; "
                             "0 writes the program unchanged)")
    parser.add_argument("--objective", action="append", default=[], metavar="NAME=WEIGHT",
                        help="weight of an objective, e.g. --objective cycle_time=1 --objective success=2 "
                             "(repeatable; see --list-plugins for the names)")
    parser.add_argument("--scene", metavar="FILE", help="scene file (TOML); default: [scene] file of the config")
    parser.add_argument("--starts", type=_non_negative_int, default=None, metavar="K",
                        help="multi-start: optimize K initializations as one batch, keep the best")
    parser.add_argument("--seed", type=int, default=None, help="random seed (multi-start, task samples)")
    parser.add_argument("--lr", type=float, default=None, help="Adam learning rate in normalized units")
    parser.add_argument("--device", default="cpu", help="torch device for the shadow program (cpu or cuda)")
    parser.add_argument("--report", metavar="FILE.json", help="write a JSON report of the optimization")
    parser.add_argument("--plot", metavar="DIR", help="write PNG plots (convergence, TCP path) into DIR")
    parser.add_argument("--viz", metavar="FILE.html",
                        help="write a 3D view (scene, robot, TCP paths before and after) that opens in a browser")
    parser.add_argument("--list-plugins", action="store_true",
                        help="list the loaded plugins with their frontends, skills and objectives")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--config", metavar="FILE", help="a spidp config file (TOML)")
    parser.add_argument("--frontend", metavar="NAME",
                        help="source language (default: chosen by the file extension)")
    parser.add_argument("--list-params", action="store_true",
                        help="print the program's parameters instead of writing an output")
    parser.add_argument("--json", action="store_true",
                        help="with --list-params: print them as a JSON list")
    parser.add_argument("--diff", action="store_true",
                        help="print a unified diff of PROG against the result; writes a file "
                             "only when -o or --in-place is given")
    parser.add_argument("--in-place", action="store_true", help="overwrite PROG with the result")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    return parser


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (argparse usage errors exit with 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.json and not (args.list_params or args.list_plugins):
        parser.error("--json needs --list-params or --list-plugins")
    if args.program is None and not args.list_plugins:
        parser.error("the following arguments are required: PROG")
    try:
        return _run(args)
    except SpidpError as err:
        print(err.render(), file=sys.stderr)
        return err.exit_code
    except BrokenPipeError:  # `spidp-transpile ... | head`: the reader left; stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


@dataclass
class _Loaded:
    source: SourceText
    program: Any
    params: list[Any]
    config: Any = None


def _run(args: argparse.Namespace) -> int:
    if args.list_plugins:
        from spidp.plugins.manager import plugin_listing
        rows = plugin_listing()
        print(json.dumps(rows, indent=2) if args.json else _plugins_table(rows))
        return 0
    prog = Path(args.program)
    out = _output_path(prog, args)
    loaded = _load(prog, args)
    if args.list_params:
        print(_params_json(loaded) if args.json else _params_table(loaded))
        return 0
    values: dict[str, Any] = {}
    blocks: list[Block] = []
    if args.iterations != 0 and any(p.free for p in loaded.params):
        from spidp.app.run import optimize_program
        values, blocks = optimize_program(loaded.program, loaded.config, args, loaded.params)
    text = render(loaded.program, loaded.params, values, blocks)
    if args.diff:
        sys.stdout.write(_diff(loaded.source.text, text, str(prog), str(out or prog)))
    if out is not None:
        try:
            write_atomic(out, encode_text(text))
        except OSError as exc:
            raise SpidpError(f"cannot write {out}: {exc.strerror or exc}", path=str(out)) from exc
    return 0


def _output_path(prog: Path, args: argparse.Namespace) -> Path | None:
    """Where to write, or None for a run that only prints (--diff without -o)."""
    if args.in_place:
        if args.output is not None and not _same_file(Path(args.output), prog):
            raise ConfigError("--in-place and -o name different files; give only one")
        return prog
    if args.output is not None:
        out = Path(args.output)
        if _same_file(out, prog):
            raise ConfigError(f"-o {args.output} is the input file; refusing to overwrite it",
                              notes=["pass --in-place to overwrite the input"])
        return out
    if args.diff or args.list_params:
        return None
    return default_output_path(prog)


def default_output_path(prog: Path) -> Path:
    """``prog.script`` -> ``prog.optimized.script`` (``prog`` -> ``prog.optimized``)."""
    return prog.with_name(f"{prog.stem}.optimized{prog.suffix}")


def _same_file(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def _load(prog: Path, args: argparse.Namespace) -> _Loaded:
    from spidp.params.config import load_config
    from spidp.params.find import find_parameters

    if not prog.exists():
        raise SpidpError("no such file", path=str(prog))
    if not prog.is_file():
        raise SpidpError("not a file", path=str(prog))
    frontend = frontend_for(prog, args.frontend)
    try:
        source = SourceText.read(prog)
    except OSError as exc:
        raise SpidpError(f"cannot read: {exc.strerror or exc}", path=str(prog)) from exc
    program = frontend.parse(source.text, str(prog))
    config = load_config(args.config) if args.config else None
    from spidp.app.job import skill_tables
    table = skill_tables(program, config)[0]
    return _Loaded(source, program, list(find_parameters(program, config, table)), config)


# ---------------------------------------------------------------- output formats
def _param_record(source: SourceText, param: Any) -> dict[str, Any]:
    line, col = source.line_col(param.span.start)
    return {
        "name": param.name,
        "kind": param.kind,
        "value": param.value,
        "unit": param.unit,
        "line": line,
        "col": col,
        "free": bool(param.free),
        "reason": param.reason,
        "bounds": param.bounds,
    }


def _params_json(loaded: _Loaded) -> str:
    records = [_param_record(loaded.source, p) for p in loaded.params]
    return json.dumps(records, indent=2, ensure_ascii=False, default=_json_default)


def _json_default(value: Any) -> Any:
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def _params_table(loaded: _Loaded) -> str:
    header = ("NAME", "KIND", "VALUE", "AT", "STATUS", "REASON")
    rows = [header]
    for p in loaded.params:
        r = _param_record(loaded.source, p)
        rows.append((r["name"], str(r["kind"]), _short_value(r["value"], r["unit"]),
                     f"{r['line']}:{r['col']}", "free" if r["free"] else "fixed",
                     str(r["reason"] or "")))
    if len(rows) == 1:
        return "no parameters found"
    widths = [max(len(row[i]) for row in rows) for i in range(len(header) - 1)]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)) + "  " + row[-1]
                     for row in rows).rstrip()


def _short_value(value: Any, unit: Any) -> str:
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


def _diff(old: str, new: str, old_name: str, new_name: str) -> str:
    lines = difflib.unified_diff(old.splitlines(keepends=True), new.splitlines(keepends=True),
                                 fromfile=old_name, tofile=new_name)
    text = "".join(line if line.endswith("\n") else line + "\n" for line in lines)
    # Undecodable input bytes are kept as surrogates; show them as U+FFFD on the terminal.
    return encode_text(text).decode("utf-8", "replace")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
