"""What the job takes from the program and the config: the TCP offset, residual models, planner settings."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from spidp.params.config import parse_config
from spidp.lang.diagnostics import ConfigError
from spidp.frontends import urscript
from spidp.app.api import load_job
from spidp.app.job import JobOptions, tool_offset_vector

PROGRAM = """def prog():
  set_tcp(p[0.0, 0.0, .150000, 0.0, 0.0, 0.0])
  movel(p[0.3, -0.3, 0.3, 0, 3.1416, 0], a=1.2, v=0.25)
end
"""


def test_set_tcp_in_the_preamble_sets_the_robot_tcp() -> None:
    program = urscript.parse(PROGRAM, "prog.script")
    offset = tool_offset_vector(program, None)
    assert offset is not None and offset[2] == pytest.approx(0.15)
    job = load_job("prog.script", JobOptions(write_program=False), text=PROGRAM)
    flange = job.world().shadow.ctx.robot.with_tcp(torch.eye(4, dtype=torch.float64))
    q = job.world().start_q
    gap = job.world().shadow.ctx.robot.tcp_pose(q)[:3, 3] - flange.tcp_pose(q)[:3, 3]
    assert float(gap.norm()) == pytest.approx(0.15, abs=1e-9)


def test_config_tcp_overrides_the_program_and_is_checked() -> None:
    program = urscript.parse(PROGRAM, "prog.script")
    config = parse_config("[robot]\ntcp = [0, 0, 0.2, 0, 0, 0]\n", "c.toml")
    assert tool_offset_vector(program, config)[2] == pytest.approx(0.2)
    with pytest.raises(ConfigError, match=r"\[robot\] tcp must hold 6 numbers, got 3"):
        parse_config("[robot]\ntcp = [0, 0, 0.2]\n", "c.toml")


def test_config_residual_models_attach_to_this_jobs_skills_only(tmp_path) -> None:
    from spidp.plugins import manager as plugins
    from spidp.shadow.residual import ResidualModel, save_model

    save_model(ResidualModel({"skill": "Insert", "args": [["depth", 1], ["pushing_force", 1], ["speed", 1]]}),
               tmp_path / "insert.pt")
    (tmp_path / "c.toml").write_text('[skills.residual]\nInsert = "insert.pt"\n')
    (tmp_path / "prog.script").write_text(PROGRAM)
    job = load_job(tmp_path / "prog.script", JobOptions(config=tmp_path / "c.toml", write_program=False))
    assert isinstance(job.world().skills["Insert"].residual, ResidualModel)
    assert job.skills["Insert"].residual is None and plugins.skills()["Insert"].skill.residual is None


def test_planner_table_sets_the_waypoints_of_planned_motions(tmp_path) -> None:
    scene = Path(__file__).resolve().parents[1] / "examples" / "scenes" / "cluttered_cell.toml"
    (tmp_path / "p.script").write_text(
        "def p():\n  movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)\n"
        "  movej([0.2, -1.4, 1.5, -1.7, -1.5708, 0.2], a=1.4, v=1.05)\nend\n")
    (tmp_path / "c.toml").write_text(f'[scene]\nfile = "{scene}"\n[plan]\n"movej[2]" = {{}}\n'
                                     '[planner]\nwaypoints = 12\nqc = 0.5\n')
    job = load_job(tmp_path / "p.script", JobOptions(config=tmp_path / "c.toml", write_program=False))
    assert job.world().shadow.ctx.planner_config.qc == 0.5 and job.world().shadow.ctx.waypoints == 12
    result = job.optimize()
    assert [c["via_points"]["planned_waypoints"] for c in result.checks] == [12]
