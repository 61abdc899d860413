"""The URScript peg-in-hole example end to end: the exported program collides on the simulated
robot (spidp.executor, independent of the shadow skills); after spidp has planned its transfer
with the held peg in the collision model, the emitted program runs collision-free and succeeds,
and the output check certifies the planned transfer as the controller runs it."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from spidp.app.api import load_job
from spidp.app.job import JobOptions
from spidp.executor import execute
from spidp.executor.callmap import CallMap
from spidp.executor.motions import check_motions
from spidp.params.config import load_config
from spidp.frontends.urscript import parse
from spidp.testing import run_cli

pytestmark = pytest.mark.slow     # the shipped URScript example optimized end to end

EXAMPLES = Path(__file__).parents[1] / "examples"


def _run(path: Path, scene, robot, task) -> object:
    return execute(parse(path.read_text(), str(path)), scene, task, seed=0, robot=robot)


def test_planned_transfer_turns_a_colliding_export_into_a_working_program(tmp_path: Path) -> None:
    for name in ("peg_in_hole.script", "peg_in_hole.script.toml"):
        shutil.copy(EXAMPLES / name, tmp_path / name)
    (tmp_path / "scenes").symlink_to(EXAMPLES / "scenes")
    out = tmp_path / "out.script"
    result = run_cli([str(tmp_path / "peg_in_hole.script"), "--config", str(tmp_path / "peg_in_hole.script.toml"),
                      "--iterations", "5", "--no-progress", "-o", str(out)])
    assert result.exit_code == 0, result.stderr
    text = out.read_text()
    assert text.count("# >>> spidp:plan:movej[2]") == 1 and "movej([" in text
    # the judge runs the robot the job planned for: its TCP and the peg gripper of the config
    world = load_job(tmp_path / "peg_in_hole.script", JobOptions(config=tmp_path / "peg_in_hole.script.toml",
                                                                  iterations=0, write_program=False)).world()
    scene, task = world.scene, world.task
    before = _run(EXAMPLES / "peg_in_hole.script", scene, world.robot, task)
    after = _run(out, scene, world.robot, task)
    assert not before.collision_free
    assert after.collision_free and after.success
    # the output check sees the planned transfer as its via-point block, certified free, and the
    # mapped spiral def as a contact phase
    program = parse(text, str(out))
    mapping = CallMap.from_config(program, load_config(tmp_path / "peg_in_hole.script.toml"))
    checks = {(c.label, c.kind): c for c in check_motions(program, world.robot, scene, task, mapping=mapping)}
    assert checks[("movej[2]", "via-block")].ok and checks[("movej[2]", "via-block")].planned
    assert checks[("movej[2]", "joint")].ok and checks[("movej[2]", "joint")].planned
    assert not checks[("spiral_search[1]", "contact")].checked


def test_pick_and_place_example_plans_its_transfer_near_the_demonstration(tmp_path: Path) -> None:
    import json

    out, report = tmp_path / "out.spi", tmp_path / "report.json"
    result = run_cli([str(EXAMPLES / "pick_and_place.spi"), "--config", str(EXAMPLES / "pick_and_place.toml"),
                      "--iterations", "3", "--no-progress", "-o", str(out), "--report", str(report)])
    assert result.exit_code == 0, result.stderr
    data = json.loads(report.read_text())
    assert data["status"] == "ok" and data["objective"]["after"] < data["objective"]["before"]
    assert all(m["collision_free"] for m in data["planned_motions"]) and len(data["planned_motions"]) == 2
    assert "demonstration" in data["objective"]["terms_before"]
    src, new = (EXAMPLES / "pick_and_place.spi").read_text().splitlines(), out.read_text().splitlines()
    changed = [b for b in new if b not in src]
    assert changed and all(line.startswith(("pre_place", "place_pose", "carry_speed", "# ", "    # "))
                           or "spidp:plan" in line or line.lstrip().startswith("#") for line in changed)
