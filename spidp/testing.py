"""Helpers for golden-file tests of spidp and of spidp plugins.

A golden test runs spidp on an input program and compares the result byte for byte with an
expected file kept next to it. When a change to the output is intended, run the tests with
``--update-golden`` (see ``tests/conftest.py``), which rewrites the expected files instead and
lists the ones that changed; review that diff like any other change.

Typical use (a program through the CLI; for one shadow skill see ``assert_skill_golden``)::

    from spidp.testing import assert_golden, run_cli

    def test_my_case(tmp_path):
        out = tmp_path / "out.script"
        result = run_cli(["tests/golden/my_case/input.script", "-o", str(out)])
        assert result.exit_code == 0, result.stderr
        assert_golden("tests/golden/my_case", out.read_bytes(), update=False)
"""
from __future__ import annotations

import contextlib
import difflib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from spidp.app.cli import main
from spidp.emit.values import emit
from spidp.lang.source import SourceText
from spidp.params.config import load_config
from spidp.params.defaults import HOME_Q
from spidp.params.find import find_parameters
from spidp.planner.lie import vec_to_pose
from spidp.planner.robot import Robot
from spidp.plugins.manager import frontend_for
from spidp.shadow.skill import RobotState, SkillContext, Statement


@dataclass(frozen=True)
class CliResult:
    """What one in-process run of ``spidp-transpile`` produced."""

    exit_code: int
    stdout: str
    stderr: str


def run_cli(args: Sequence[str]) -> CliResult:
    """Run ``spidp-transpile`` in this process and capture its exit code, stdout and stderr.

    Usage errors (argparse) and ``--version`` end in ``SystemExit``; their code is returned
    like any other.
    """
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    return CliResult(code, out.getvalue(), err.getvalue())


def expected_name(case_dir: str | os.PathLike[str]) -> str:
    """``expected.<ext>`` for the case's ``input.<ext>``."""
    inputs = sorted(Path(case_dir).glob("input.*"))
    if len(inputs) != 1:
        raise FileNotFoundError(f"{case_dir}: expected exactly one input.<ext>, found {len(inputs)}")
    return "expected" + inputs[0].suffix


def assert_golden(case_dir: str | os.PathLike[str], actual: bytes, update: bool,
                  name: str | None = None) -> bool:
    """Compare ``actual`` with the case's expected file (``name``, default ``expected.<ext>``).

    With ``update`` the file is rewritten instead when it differs (or is missing), and the
    return value says whether it changed. Without ``update`` a difference fails with a diff of
    the first differing lines.
    """
    path = Path(case_dir) / (name or expected_name(case_dir))
    old = path.read_bytes() if path.exists() else None
    if update:
        if old != actual:
            path.write_bytes(actual)
            return True
        return False
    if old is None:
        raise AssertionError(f"{path} does not exist; run pytest --update-golden to create it")
    if old != actual:
        raise AssertionError(f"{path} differs from the actual output "
                             f"(run pytest --update-golden if the change is intended):\n"
                             + _byte_diff(old, actual, str(path)))
    return False


def _byte_diff(expected: bytes, actual: bytes, name: str, limit: int = 40) -> str:
    old = expected.decode("utf-8", "replace").splitlines(keepends=True)
    new = actual.decode("utf-8", "replace").splitlines(keepends=True)
    lines = [repr(line)[1:-1] if line.endswith("\r\n") else line.rstrip("\n")
             for line in difflib.unified_diff(old, new, name, "actual")]
    return "\n".join(lines[:limit] + (["..."] if len(lines) > limit else []))


def emit_with_values(program_path: str | os.PathLike[str], values: Mapping[str, Any],
                     config_path: str | os.PathLike[str] | None = None,
                     frontend: str | None = None) -> str:
    """The program at ``program_path`` with the given parameter values written in, through
    the same parse -> find_parameters -> emit path as the CLI (for golden tests of edits)."""
    source = SourceText.read(program_path)
    program = frontend_for(program_path, frontend).parse(source.text, str(program_path))
    params = find_parameters(program, load_config(config_path) if config_path else None)
    return emit(program, values, params)


# ---------------------------------------------------------------- golden tests of a shadow skill


def pose(x: float, y: float, z: float, rx: float, ry: float, rz: float):
    """A URScript-style pose ``p[x, y, z, rx, ry, rz]`` as the (1, 4, 4) tensor skills take."""
    return vec_to_pose(torch.tensor([[x, y, z, rx, ry, rz]], dtype=torch.float64))


def skill_record(skill, args: Mapping[str, Any], start_q: Sequence[float] = HOME_Q,
                 task: Mapping[str, Any] | None = None, samples: int = 8, decimals: int = 6) -> bytes:
    """Run ``skill`` once on the shipped UR5 and return a stable JSON record of its prediction:
    duration, success, end configuration and the TCP positions of ``samples`` steps, rounded to
    ``decimals``. Numbers in ``args`` become float64 tensors; pass poses with :func:`pose`."""
    ctx = SkillContext(robot=Robot.ur5(), task=dict(task or {}), samples=samples,
                       generator=torch.Generator().manual_seed(0))
    tensors = {k: (v if isinstance(v, torch.Tensor) or isinstance(v, (str, bool))
                   else torch.as_tensor(v, dtype=torch.float64)) for k, v in args.items()}
    state = RobotState(torch.as_tensor([list(start_q)], dtype=torch.float64))
    name = (skill.statement_names() or ("statement",))[0]
    with torch.no_grad():
        out = skill(Statement(0, name, 1), tensors, state, ctx)
    r = lambda t: [round(float(v), decimals) + 0.0 for v in t.reshape(-1)]  # noqa: E731  (+0.0: no -0.0)
    record = {"skill": name, "duration_s": r(out.duration)[0], "success": r(out.success)[0],
              "end_q": r(out.end.q[0]), "tcp_xyz": [r(p) for p in out.tcp[0, :, :3, 3]],
              "attached": getattr(out.end.attachment, "name", None)}
    return (json.dumps(record, indent=1) + "\n").encode()


def assert_skill_golden(path: str | os.PathLike[str], skill, args: Mapping[str, Any], update: bool,
                        **kwargs: Any) -> bool:
    """Compare :func:`skill_record` with the JSON file ``path`` (rewritten with ``update``)."""
    p = Path(path)
    return assert_golden(p.parent, skill_record(skill, args, **kwargs), update, name=p.name)
