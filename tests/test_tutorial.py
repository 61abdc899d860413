"""docs/tutorial.md runs as written: its shell commands on the shipped example files, in a copy of
the repository's examples, with their exit codes and key output; its TOML files are the shipped
ones. To keep the suite fast the optimizer runs 1 iteration (``--iterations`` and the copied
config's ``iterations`` are set to 1) and the judges 1 seed; the figures in the page were
measured with the page's own settings."""
from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from spidp.planner.tool import Tool

pytestmark = pytest.mark.slow     # every command of the tutorial on the shipped examples

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "docs" / "tutorial.md"
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.M | re.S)

#: what the output of each command must hold, in the page's order
EXPECTED = [
    ["nothing to optimize: no parameter is free and no motion is planned", "shortest way to free them"],
    ["Pre_grasp_p", "BOUNDS"],
    ["COLLISIONS of the program as written: movej[3], movej[4]",
     "note: movej[3] is not collision-free", "note: movej[4] is not collision-free"],
    ["11 of 11 executed motions of the output certified against my_cell"],
    ["movej[3] via-block", "movel[3] linear"],
    ['"program": "examples/ur5e_pick_place.script"', '"program": "optimized", "success": 1'],
]


def blocks(kind: str) -> list[str]:
    return [body for lang, body in FENCE.findall(TUTORIAL.read_text(encoding="utf-8")) if lang == kind]


def test_the_toml_files_shown_are_the_shipped_ones_and_the_others_load():
    shown = blocks("toml")
    named = [b for b in shown if re.match(r"# (examples/\S+)", b)]
    assert len(named) == 2
    for body in named:
        path = ROOT / re.match(r"# (examples/\S+):", body).group(1)
        assert body == path.read_text(encoding="utf-8"), f"{path} differs from docs/tutorial.md"
    for body in set(shown) - set(named):        # the tool made of shapes
        Tool.from_table(tomllib.loads(body)["robot"]["tool"], ROOT, lambda m, k: AssertionError(m))


def _fast(command: str) -> str:
    command = re.sub(r"--iterations \d+", "--iterations 1", command) if "--iterations 0" not in command else command
    return re.sub(r"--seeds \d+", "--seeds 1", command)


def test_every_command_runs_on_the_shipped_examples(tmp_path):
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    shutil.copytree(ROOT / "bench", tmp_path / "bench", ignore=shutil.ignore_patterns("data", "__pycache__"))
    config = tmp_path / "examples" / "cell" / "pick_place.toml"
    config.write_text(config.read_text().replace("iterations = 20", "iterations = 1"))
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "SPIDP_DISABLE_PLUGIN_AUTOLOAD": "1"}
    commands = [line for body in blocks("sh") for line in body.strip().splitlines()]
    assert len(commands) == len(EXPECTED)
    for command, keys in zip(commands, EXPECTED):
        command = _fast(command).replace("python3 ", f"{shlex.quote(sys.executable)} ", 1)
        done = subprocess.run(command, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, (command, done.stderr[-3000:])
        for key in keys:
            assert key in done.stdout + done.stderr, (command, key, done.stderr[-3000:])
    assert (tmp_path / "examples" / "ur5e_pick_place.optimized.script").read_bytes() == \
        (ROOT / "examples" / "ur5e_pick_place.script").read_bytes()
    assert (tmp_path / "checked.script").read_bytes() == (ROOT / "examples" / "ur5e_pick_place.script").read_bytes()
    assert (tmp_path / "cell.html").stat().st_size > 0
    assert "# >>> spidp:plan:movej[3]" in (tmp_path / "cell.optimized.script").read_text()
