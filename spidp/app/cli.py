"""``spidp-transpile``: turn the command line into jobs, run them, print what happened.

Everything else (reading, checking, optimizing, writing) is the job's (``spidp.app.job``): the
command line only maps options onto ``JobOptions`` and prints. Errors are rendered as
``PROG:LINE:COL: error: ...`` on stderr; when a program fails, nothing of it is written. Ctrl-C
while loading or during the first iteration exits 130 with one line; after an iteration the
best result so far is kept, checked and written. Several programs (files, folders, globs) are
independent jobs (``spidp.app.batch``), run in turn or as Ray tasks with ``--jobs N``; a summary
lists each with its exit status, and the exit code is 0 only when all succeeded.

While a job works, each phase (parse, world, optimize, certify, via-points, check, report,
plots, 3D page, write) is printed on stderr with its time once it is done, and the iterations as
a bar on a terminal (``StderrProgress``, handed to the job as ``JobOptions.progress``); it is on
when stderr is a terminal, ``--progress`` turns it on anyway, ``--no-progress`` off. Options are
never taken by a prefix (``--iter`` is not ``--iterations``), and a misspelt one is answered
with the nearest option.
"""
from __future__ import annotations

import argparse
import difflib
import os
import sys
import warnings
from typing import Callable, NoReturn, Sequence

from spidp.lang.diagnostics import EXIT_INTERRUPTED, SpidpError
from spidp.version import __version__

PROG = "spidp-transpile"


class Parser(argparse.ArgumentParser):
    """argparse without prefix matching, whose "unrecognized arguments" names the nearest option."""

    def __init__(self, **kwargs) -> None:
        super().__init__(allow_abbrev=False, **kwargs)

    def error(self, message: str) -> NoReturn:
        hints = []
        if message.startswith("unrecognized arguments:"):
            for arg in message.split(":", 1)[1].split():
                if arg.startswith("-"):
                    hint = self.nearest_option(arg.split("=", 1)[0])
                    if hint:
                        hints.append(f"{self.prog}: note: {arg}: did you mean {hint}?")
        self.print_usage(sys.stderr)
        self.exit(2, "\n".join([f"{self.prog}: error: {message}", *hints]) + "\n")

    def nearest_option(self, given: str) -> str | None:
        """The option the user most likely meant: one it is a prefix of, else the closest."""
        options = [o for o in self._option_string_actions if o.startswith("--")]
        longer = [o for o in options if o.startswith(given) and len(given) > 2]
        if len(longer) == 1:
            return longer[0]
        close = difflib.get_close_matches(given, options, n=1, cutoff=0.6)
        return close[0] if close else None


def build_parser() -> argparse.ArgumentParser:
    """The whole command line in one place, so later options are added here."""
    parser = Parser(
        prog=PROG,
        description="Optimize the numeric parameters of a robot program and write the program "
                    "back, changing only those numbers.")
    parser.add_argument("programs", metavar="PROG", nargs="*",
                        help="the program(s) to optimize: files, folders (their programs) or globs")
    parser.add_argument("-o", "--output", metavar="OUT",
                        help="where to write the result (default: PROG with an '.optimized' "
                             "infix, e.g. prog.optimized.script); one program only")
    parser.add_argument("--jobs", type=int_at_least(1), default=1, metavar="N",
                        help="run the programs as Ray tasks on N workers (default 1: in this process)")
    parser.add_argument("--ray-address", metavar="ADDRESS", default=os.environ.get("RAY_ADDRESS"),
                        help="run on an existing Ray cluster (default: $RAY_ADDRESS; else a local "
                             "Ray that spidp starts and stops)")
    parser.add_argument("--iterations", type=int_at_least(0), default=None, metavar="N",
                        help="SPI-DP iterations (default: [optimizer] iterations of the config, else 50; "
                             "0 writes the program unchanged)")
    parser.add_argument("--objective", action="append", default=[], metavar="NAME=WEIGHT",
                        help="weight of an objective, e.g. --objective cycle_time=1 --objective success=2 "
                             "(repeatable; see --list-plugins for the names)")
    parser.add_argument("--scene", metavar="FILE", help="scene file (TOML); default: [scene] file of the config")
    parser.add_argument("--robot", metavar="MODEL",
                        help="the arm: ur3, ur5, ur10, ur3e, ur5e, ur10e, ur16e, ur20, ur30 "
                             "(default: [robot] model of the config or the scene, else ur5)")
    parser.add_argument("--starts", type=int_at_least(1), default=None, metavar="K",
                        help="multi-start: optimize K initializations as one batch, keep the best")
    parser.add_argument("--seed", type=int, default=None, help="random seed (multi-start, task samples)")
    parser.add_argument("--lr", type=_positive_float, default=None, help="Adam learning rate in normalized units")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"),
                        help="torch device for the shadow program")
    parser.add_argument("--report", metavar="FILE.json", help="write a JSON report of the optimization")
    parser.add_argument("--plot", metavar="DIR", help="write PNG plots (convergence, TCP path) into DIR")
    parser.add_argument("--viz", metavar="FILE.html",
                        help="write a 3D view (scene, robot, TCP paths before and after) that opens in a browser")
    parser.add_argument("--accept-collision", action="append", default=[], metavar="STATEMENT",
                        help="write the result even though STATEMENT (e.g. movej[4]) is not collision-free; "
                             "the report and the summary say so (repeatable)")
    parser.add_argument("--require-certified", action="store_true",
                        help="a motion the output check cannot certify (its start or target only known at run "
                             "time, a thread's motion, a path past the cap) is an error (exit 3), not a summary line")
    parser.add_argument("--strict", action="store_true",
                        help="calls of unknown functions are errors instead of notes")
    parser.add_argument("--list-plugins", action="store_true",
                        help="list the loaded plugins with their frontends, skills and objectives")
    parser.add_argument("--free", action="append", default=[], metavar="PATTERN",
                        help="free the parameters a name or pattern matches, within their slots' default "
                             "bounds: '*.v' every speed, 'movel[*].a' every movel's acceleration, '*.r' "
                             "every blend radius (repeatable; see --list-params)")
    parser.add_argument("--progress", action="store_true",
                        help="print each phase and its time on stderr even when it is not a terminal")
    parser.add_argument("--no-progress", action="store_true",
                        help="print no progress (by default it is printed when stderr is a terminal)")
    parser.add_argument("--config", metavar="FILE",
                        help="a spidp config file (TOML) for every program (default: PROG.toml or "
                             "the program's stem + .toml next to it, when it exists)")
    parser.add_argument("--no-config", action="store_true", help="use no config file, even one next to PROG")
    parser.add_argument("--settings", metavar="FILE",
                        help="[optimizer] and [planner] settings over each config's (spidp-tune writes this file)")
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


def int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be {lo} or more, got {value}")
        return value
    return parse


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (argparse usage errors exit with 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.json and not (args.list_params or args.list_plugins):
        parser.error("--json needs --list-params or --list-plugins")
    if not args.programs and not args.list_plugins:
        parser.error("the following arguments are required: PROG")
    if args.no_config and args.config:
        parser.error("--config and --no-config exclude each other")
    if args.progress and args.no_progress:
        parser.error("--progress and --no-progress exclude each other")
    if args.list_plugins or args.list_params:
        from spidp.app import listing   # the job record and the plugins only: listing loads no writer, batch or Ray (start-up)
        return run_command(PROG, lambda: listing.run(args, PROG))
    from spidp.app import commands   # the job machinery (lark, the plugins, the config): --version and --help answer without it
    return run_command(PROG, lambda: commands.run(args, PROG))


def run_command(prog: str, body: Callable[[], int]) -> int:
    """A console command's body and how it ends: a ``SpidpError`` is its rendered message and exit
    code, Ctrl-C exit 130 with nothing written, a reader that left (``... | head``) a quiet stop.
    A warning (spidp's own: a mesh that is not watertight, an obstacle outside the grid) is one
    line ``PROG: warning: ...``, not Python's two lines with a source file."""
    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"{prog}: warning: {message}", file=sys.stderr)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = show
            return body()
    except SpidpError as err:
        print(err.render(prog), file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
