"""What a job produced, in memory until ``write``: the output program, its report, plots and 3D
view (``JobResult``), and the result of a job with nothing to optimize (``unchanged``: the
program written back as it is, no world built, so this module stays light)."""
from __future__ import annotations

import difflib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spidp.app.job import Job
from spidp.app.outputs import commit
from spidp.app.report import unchanged_summary
from spidp.emit.blocks import Block
from spidp.emit.writer import render
from spidp.lang.source import encode_text

DECIMALS = 6  # optimized values are written with at most 6 decimals (1 um, 1 urad, 1 uN)


@dataclass
class JobResult:
    """Everything a successful job produced, in memory until ``write``."""

    job: Job
    text: str                                   # the output program
    values: dict[str, list[float]]              # new value of every free parameter
    blocks: list[Block]
    optimization: Any = None                    # spidp.optimize.optimizer.OptimizationResult or None
    checks: list[dict] = field(default_factory=list)   # the planned motions (as planned)
    motions: list = field(default_factory=list)        # every executed motion of the output (MotionCheck)
    report: dict | None = None
    summary: str = ""
    extra_files: dict[Path, bytes] = field(default_factory=dict)   # plots and the 3D view
    timing: dict | None = None                  # predicted durations of the output, beside the controller model's

    @property
    def changed(self) -> bool:
        return self.text != self.job.source.text

    def files(self) -> dict[Path, bytes]:
        """Every output file and its bytes (program, report, plots, 3D view)."""
        out: dict[Path, bytes] = {}
        if self.job.outputs.program is not None:
            out[self.job.outputs.program] = encode_text(self.text)
        if self.job.outputs.report is not None and self.report is not None:
            out[self.job.outputs.report] = encode_text(json.dumps(self.report, indent=2, allow_nan=False) + "\n")
        out.update(self.extra_files)
        return out

    def write(self) -> list[Path]:
        """Commit every output together (``spidp.app.outputs.commit``)."""
        return commit(self.files())

    def diff(self) -> str:
        """A unified diff of the input against the output program."""
        old, new = self.job.source.text, self.text
        target = self.job.outputs.program or self.job.path
        lines = difflib.unified_diff(old.splitlines(keepends=True), new.splitlines(keepends=True),
                                     fromfile=str(self.job.path), tofile=str(target))
        text = "".join(line if line.endswith("\n") else line + "\n" for line in lines)
        return encode_text(text).decode("utf-8", "replace")  # undecodable bytes shown as U+FFFD


def rounded(values: list[float], bounds) -> list[float]:
    """Values rounded to ``DECIMALS`` and kept inside their bounds: the optimizer's digits past
    a micrometre are noise, and a shorter literal is easier to review."""
    if bounds is None:
        return [round(v, DECIMALS) for v in values]
    lo, hi = bounds
    return [min(max(round(v, DECIMALS), a), b) for v, a, b in zip(values, lo, hi)]


def unchanged(job: Job) -> JobResult:
    """The result of a job that does not optimize (``Job.will_optimize`` is false): the program
    rendered back as it is, with the summary of what could be freed."""
    return JobResult(job, render(job.program, job.params, {}, []), {}, [], summary=unchanged_summary(job))
