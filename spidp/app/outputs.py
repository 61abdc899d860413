"""Committing a job's outputs together: all or nothing, never a half-written file.

Every output (program, report, plots, 3D view) is produced in memory first. ``commit`` writes
each one to a temporary file beside its target, and only when all of them are written renames
them into place; any failure before the renames removes the temporaries and leaves the file
system as it was.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Mapping

from spidp.lang.diagnostics import SpidpError


def commit(files: Mapping[Path, bytes]) -> list[Path]:
    """Write every ``path -> bytes`` atomically and together; returns the paths written."""
    staged: list[tuple[str, Path]] = []
    made: list[Path] = []
    try:
        for target, data in files.items():
            folder = target.parent if str(target.parent) else Path(".")
            if not folder.exists():
                folder.mkdir(parents=True)
                made.append(folder)
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
            staged.append((tmp, target))
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            _set_mode(tmp, target)
    except BaseException as exc:
        for tmp, _ in staged:
            _remove(tmp)
        for folder in reversed(made):
            try:
                folder.rmdir()
            except OSError:
                pass
        if isinstance(exc, OSError):
            raise SpidpError(f"cannot write {staged[-1][1] if staged else '?'}: {exc.strerror or exc}") from exc
        raise
    for tmp, target in staged:
        os.replace(tmp, target)
    return [target for _, target in staged]


def _set_mode(tmp: str, target: Path) -> None:
    if target.exists():
        os.chmod(tmp, target.stat().st_mode & 0o7777)
    else:  # mkstemp makes 0600 files; a new output gets the usual mode under the umask
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
