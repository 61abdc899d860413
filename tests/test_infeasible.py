"""Infeasible setups end with exit code 3, a specific message, and no output file."""
from __future__ import annotations

from pathlib import Path

from spidp.testing import run_cli

SCENE = """name = "box_cell"
[grid]
resolution = 0.02
bounds = [[-1.0, -1.0, -0.2], [1.0, 1.0, 1.2]]
[[obstacle]]
name = "block"
type = "box"
size = [0.3, 0.3, 0.3]
position = [{x}, {y}, {z}]
"""

PROGRAM = """# spidp: free movej[1].v bounds=[0.2, 3.0]
movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
{extra}
"""


def _run(tmp_path: Path, program: str, block=(0.6, 0.6, 0.9), args=()) -> tuple[int, str, Path]:
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE.format(x=block[0], y=block[1], z=block[2]))
    prog = tmp_path / "prog.script"
    prog.write_text(program)
    result = run_cli([str(prog), "--scene", str(scene), "--iterations", "2", "--no-progress", *args])
    return result.exit_code, result.stderr, tmp_path / "prog.optimized.script"


def test_start_in_collision(tmp_path: Path) -> None:
    # the home pose's wrist sits near (-0.49, -0.11, 0.43); put the block around it
    code, err, out = _run(tmp_path, PROGRAM.format(extra=""), block=(-0.45, -0.15, 0.45))
    assert code == 3 and "start configuration is in collision" in err and not out.exists()


def test_bounds_that_exclude_the_initial_value(tmp_path: Path) -> None:
    text = PROGRAM.replace("bounds=[0.2, 3.0]", "bounds=[2.0, 3.0]").format(extra="")
    code, err, out = _run(tmp_path, text)
    assert code == 3 and "outside" in err and "movej[1].v" in err and not out.exists()


def test_planned_goal_inside_an_obstacle(tmp_path: Path) -> None:
    extra = ("# spidp: plan movel[1]\n"
             "movel(p[0.35, 0.35, 0.45, 0, 3.1416, 0], a=1.2, v=0.25)")
    code, err, out = _run(tmp_path, PROGRAM.format(extra=extra), block=(0.35, 0.35, 0.45))
    assert code == 3 and "collision" in err and not out.exists()


def test_unreachable_target(tmp_path: Path) -> None:
    extra = "movel(p[1.6, 0.0, 0.3, 0, 3.1416, 0], a=1.2, v=0.25)"
    code, err, out = _run(tmp_path, PROGRAM.format(extra=extra))
    assert code == 3 and "out of reach" in err and not out.exists()


def test_no_report_claims_success_for_a_failed_setup(tmp_path: Path) -> None:
    code, err, out = _run(tmp_path, PROGRAM.format(extra=""), block=(-0.45, -0.15, 0.45),
                          args=("--report", str(tmp_path / "r.json")))
    assert code == 3 and not out.exists() and not (tmp_path / "r.json").exists()
