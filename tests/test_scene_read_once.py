"""The scene TOML is read once per job (issue 17): the job record takes the arm and the tool from
it, and the world, the output check and the report use that one parsed document. Counted at the
lowest seam, every open of the scene file, over a real ``spidp-transpile`` job whose scene names
the arm and holds the tool (each was a read of its own before)."""
from __future__ import annotations

import builtins
import io
import json
from pathlib import Path

from spidp.testing import run_cli

A = [0.0, -1.2, 1.2, -1.5708, -1.5708, 0.0]
B = [0.8, -1.2, 1.2, -1.5708, -1.5708, 0.0]

SCENE = """\
name = "cell"
[robot]
model = "ur5"
[robot.tool]
preset = "parallel_gripper"

[[obstacle]]
name = "wall"
type = "box"
size = [0.05, 1.0, 1.0]
position = [-0.8, 0.0, 0.5]
"""


def opens_of(path: Path, monkeypatch) -> list[str]:
    """Every mode the file at ``path`` is opened in from now on (``open`` and ``io.open``, which
    ``Path.read_bytes`` and ``Path.read_text`` call)."""
    seen: list[str] = []
    real = io.open
    target = path.resolve()

    def counting(file, mode="r", *args, **kwargs):
        if isinstance(file, (str, Path)) and Path(file).resolve() == target:
            seen.append(mode)
        return real(file, mode, *args, **kwargs)

    monkeypatch.setattr(io, "open", counting)
    monkeypatch.setattr(builtins, "open", counting)
    return seen


def test_one_job_reads_its_scene_once(tmp_path, monkeypatch):
    scene = tmp_path / "cell.toml"
    scene.write_text(SCENE)
    (tmp_path / "prog.script.toml").write_text(f'[scene]\nfile = "cell.toml"\n[robot]\ntcp = [0, 0, 0.15, 0, 0, 0]\n'
                                               f'start = {A}\n[check]\nrestart = false\n')
    prog = tmp_path / "prog.script"
    prog.write_text(f"def prog():\n  movej({A})\n  movej({B}, a=1.2, v=0.5)\n  movej({A})\nend\n")
    opens = opens_of(scene, monkeypatch)
    result = run_cli([str(prog), "--free", "movej[2].v", "--iterations", "1", "--no-progress",
                      "-o", str(tmp_path / "out.script"), "--report", str(tmp_path / "report.json")])
    assert result.exit_code == 0, result.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["scene"] == "cell" and report["motions"], report   # the scene was used by the check
    assert opens == ["rb"], opens
