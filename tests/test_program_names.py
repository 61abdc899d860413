"""A program's names are its own: a function the program defines shadows a skill of that name
(``def Place():`` in a PolyScope export, ``sub Place:`` in skill pseudocode), and the skill
pseudocode's names do not leak into URScript (only ``[skills.map]`` makes a URScript function a
skill). Through the CLI (optimize, output check, report) and the library paths that bind calls
(``spidp.testing.emit_with_values``, the parameter scan of ``spidp-train``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from spidp.executor import interpreter
from spidp.executor.core import default_robot, execute
from spidp.frontends import urscript
from spidp.params.find import scan_parameters
from spidp.params.signatures import SKILL_NAMES, foreign_skills
from spidp.testing import emit_with_values, run_cli

A = (0.0, -1.2, 1.2, -1.5708, -1.5708, 0.0)
B = (0.8, -1.2, 1.2, -1.5708, -1.5708, 0.0)


def tcp(q) -> np.ndarray:
    """The flange position at ``q`` (the programs below have no TCP offset)."""
    return default_robot().tcp_pose(torch.as_tensor(q, dtype=torch.float64)).numpy()[:3, 3]


def cell(tmp_path: Path, program_name: str) -> None:
    """A scene with one post well away from the arm, and the program's config (start A)."""
    (tmp_path / "cell.toml").write_text('[[obstacle]]\nname = "post"\ntype = "sphere"\nradius = 0.03\n'
                                        'position = [-0.6, 0.6, 0.2]\n')
    (tmp_path / f"{program_name}.toml").write_text(f'[scene]\nfile = "cell.toml"\n[robot]\nmodel = "ur5"\n'
                                                   f'start = {list(A)}\n[check]\nrestart = false\n')


def polyscope_program() -> bytes:
    """A PolyScope-style export (CRLF, tabs, ``$`` labels) whose own ``Place`` and ``Grasp`` take
    no arguments, unlike the skills of those names."""
    pb = tcp(B)
    lines = ["def Program():",
             "\tdef Grasp():",
             "\t\t$ 6 \"Set DO[0]=On\"",
             "\t\tset_standard_digital_out(0, True)",
             "\tend",
             "\tdef Place():",
             "\t\t$ 3 \"MoveL\"",
             f"\t\tmovel(p[{pb[0]:.6f}, {pb[1]:.6f}, {pb[2] - 0.2:.6f}, 0.0, 3.14159, 0.0], a=1.2, v=0.25)",
             "\t\t$ 4 \"Set DO[0]=Off\"",
             "\t\tset_standard_digital_out(0, False)",
             "\tend",
             "\t$ 1 \"Robot Program\"",
             "\t$ 2 \"MoveJ\"",
             f"\tmovej({list(B)}, a=1.4, v=1.05)",
             "\t$ 5 \"Call Grasp\"",
             "\tGrasp()",
             "\t$ 7 \"Call Place\"",
             "\tPlace()",
             "end",
             ""]
    return "\r\n".join(lines).encode()


def test_a_polyscope_program_s_own_place_is_its_function_through_the_cli_and_the_check(tmp_path):
    path = tmp_path / "prog.script"
    path.write_bytes(polyscope_program())
    cell(tmp_path, "prog.script")
    out, report = tmp_path / "out.script", tmp_path / "report.json"
    result = run_cli([str(path), "--free", "*.v", "--iterations", "2", "--no-progress", "-o", str(out),
                      "--report", str(report)])
    assert result.exit_code == 0, result.stderr
    assert "missing argument" not in result.stderr and "not a known function" not in result.stderr
    # the output check ran both motions, Place's movel inside its call
    rows = json.loads(report.read_text())["motions"]
    assert [(r["label"], r["context"]) for r in rows] == [("movej[1]", None), ("movel[1]", "Place() (call at line 18)")]
    assert all(r["not_certified"] is None for r in rows)
    # byte for byte the same program but for the optimized speeds: CRLF, tabs and labels kept
    old, new = path.read_bytes().split(b"\r\n"), out.read_bytes().split(b"\r\n")
    assert len(old) == len(new) and b"\n" not in out.read_bytes().replace(b"\r\n", b"")
    changed = [i for i, (a, b) in enumerate(zip(old, new)) if a != b]
    assert changed and all(b"v=" in old[i] for i in changed)
    assert [line for line in new if line.lstrip(b"\t").startswith(b"$")] == \
        [line for line in old if line.lstrip(b"\t").startswith(b"$")]


def test_the_list_of_parameters_knows_only_the_program_s_motions(tmp_path):
    path = tmp_path / "prog.script"
    path.write_bytes(polyscope_program())
    result = run_cli([str(path), "--list-params", "--no-config"])
    assert result.exit_code == 0, result.stderr
    assert "movel[1].v" in result.stdout and "movej[1].v" in result.stdout
    assert "Place" not in result.stdout and "Grasp" not in result.stdout


def test_a_skill_name_without_a_def_is_no_urscript_function(tmp_path):
    """``Place(p[...])`` in URScript without a ``def`` or a mapping is unknown: an opaque step
    with a note, and its arguments are no parameters."""
    path = tmp_path / "prog.script"
    path.write_bytes(b"def prog():\r\n\tmovej([0.8, -1.2, 1.2, -1.5708, -1.5708, 0.0])\r\n"
                     b"\tPlace(p[0.4, 0.1, 0.3, 0, 3.14159, 0], force=8.0)\r\nend\r\n")
    result = run_cli([str(path), "--list-params", "--no-config"])
    assert result.exit_code == 0, result.stderr
    assert "Place" not in result.stdout
    strict = run_cli([str(path), "--no-config", "--strict", "-o", str(tmp_path / "out.script")])
    assert strict.exit_code == 2
    assert "prog.script:3:2: error: Place is not a known function: it runs as an opaque step" in strict.stderr


def test_library_paths_bind_a_program_s_own_place_as_its_function(tmp_path):
    path = tmp_path / "prog.script"
    path.write_bytes(polyscope_program())
    program = urscript.parse(path.read_text(), str(path))
    names = sorted(p.name for p in scan_parameters(program))
    assert names and not any(n.startswith(("Place", "Grasp")) for n in names)
    (tmp_path / "free.toml").write_text('[params."movel[1].v"]\nfree = true\n')
    text = emit_with_values(path, {"movel[1].v": 0.3}, tmp_path / "free.toml")
    assert text.replace("v=0.3)", "v=0.25)", 1) == path.read_bytes().decode()


def test_a_skill_pseudocode_sub_named_like_a_skill_runs_through_the_cli_and_the_check(tmp_path):
    """``sub Place:`` shadows the Place skill: its MoveArm is the motion, optimized and checked."""
    path = tmp_path / "own.spi"
    path.write_bytes(b"home = joints(0.0, -1.2, 1.2, -1.5708, -1.5708, 0.0)\r\n"
                     b"target = joints(0.8, -1.2, 1.2, -1.5708, -1.5708, 0.0)\r\n"
                     b"sub Place:\r\n\tMoveArm(target, v=1.05, planned=false)\r\nend\r\n"
                     b"MoveArm(home, planned=false)\r\nPlace()\r\n")
    cell(tmp_path, "own.spi")
    out, report = tmp_path / "out.spi", tmp_path / "report.json"
    result = run_cli([str(path), "--free", "*.v", "--iterations", "2", "--no-progress", "-o", str(out),
                      "--report", str(report)])
    assert result.exit_code == 0, result.stderr
    rows = json.loads(report.read_text())["motions"]
    assert [(r["label"], r["context"]) for r in rows] == [("MoveArm[2]", None), ("MoveArm[1]", "Place() (call at line 7)")]
    assert all(r["not_certified"] is None for r in rows)
    assert out.read_bytes().count(b"\r\n") == path.read_bytes().count(b"\r\n")


def test_the_executor_asks_the_one_rule_of_skill_names(monkeypatch):
    """The executor has no rule of its own for which skills a language knows: it asks
    ``foreign_skills``. An unmapped ``Grasp(0.04)`` in URScript is no motion and no gripper
    action; told that URScript knows Grasp, the same program closes the gripper."""
    program = urscript.parse(f"def prog():\n  movej({list(A)})\n  Grasp(0.04)\nend\n", "prog.script")
    assert foreign_skills(program) == SKILL_NAMES
    grasp = execute(program, start_q=A).statements[-1]
    assert grasp.name == "Grasp" and grasp.events == [
        "Grasp is not a URScript function (the skill pseudocode's): no motion; [skills.map] maps a function to a skill"]
    monkeypatch.setattr(interpreter, "foreign_skills", lambda program: frozenset())
    assert execute(program, start_q=A).statements[-1].events != grasp.events
