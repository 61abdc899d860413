"""Which files a command line names and the options each program's job gets: ``expand`` turns
programs, folders and globs into program files (a folder gives the programs directly in it that a
frontend reads, never spidp's own ``*.optimized.*`` outputs); each program gets its config the
usual way (``config_for``: ``prog.script.toml``, else ``prog.toml`` next to it) unless one
``--config`` is given for all (``options_for``).

Apart from ``spidp.app.batch`` (which runs the jobs and needs the writer) so that
``--list-params`` finds its program without loading what writes one."""
from __future__ import annotations

import glob
from dataclasses import replace
from pathlib import Path
from typing import Iterable

from spidp.app.job import JobOptions
from spidp.lang.diagnostics import SpidpError
from spidp.plugins.manager import frontends


def _frontend_extensions() -> set[str]:
    return {ext for fe in frontends().values() for ext in fe.extensions}


def expand(specs: Iterable[str]) -> list[Path]:
    """Program files named by ``specs`` (files, folders, globs), each once, in the given order."""
    extensions = _frontend_extensions()
    out: list[Path] = []

    def add(path: Path) -> None:
        if path not in out:
            out.append(path)

    for spec in specs:
        path = Path(spec)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix in extensions
                           and ".optimized" not in p.suffixes)
            if not found:
                raise SpidpError(f"no programs in the folder (extensions: {', '.join(sorted(extensions))})",
                                 path=str(path))
            for p in found:
                add(p)
        elif path.exists() or not glob.has_magic(spec):
            add(path)                    # a missing file is reported by its own job
        else:
            matches = sorted(Path(m) for m in glob.glob(spec, recursive=True) if Path(m).is_file())
            if not matches:
                raise SpidpError(f"no file matches {spec!r}")
            for p in matches:
                add(p)
    return out


def config_for(program: Path) -> Path | None:
    """The config a program uses when none is given: ``prog.script.toml``, else ``prog.toml``
    next to it; None when neither exists."""
    for candidate in (program.with_name(program.name + ".toml"), program.with_suffix(".toml")):
        if candidate.is_file():
            return candidate
    return None


def options_for(program: Path, base: JobOptions, several: bool, use_found_config: bool = True) -> JobOptions:
    """``base`` for one program: its own config (when none was given for all), and with several
    programs the report, plots and 3D view named after it inside the folders given."""
    config = base.config if base.config is not None or not use_found_config else config_for(program)
    if not several:
        return replace(base, config=config)
    stem = program.name
    return replace(base, config=config,
                   report=Path(base.report) / f"{stem}.report.json" if base.report else None,
                   plot=Path(base.plot) / stem if base.plot else None,
                   viz=Path(base.viz) / f"{stem}.html" if base.viz else None)
