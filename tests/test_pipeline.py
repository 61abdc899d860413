"""What the pipeline takes from the program and the config: the TCP offset."""
from __future__ import annotations

import pytest
import torch

from spidp.params.config import parse_config
from spidp.lang.diagnostics import ConfigError
from spidp.frontends import urscript
from spidp.app.job import prepare, tool_offset

PROGRAM = """def prog():
  set_tcp(p[0.0, 0.0, .150000, 0.0, 0.0, 0.0])
  movel(p[0.3, -0.3, 0.3, 0, 3.1416, 0], a=1.2, v=0.25)
end
"""


def test_set_tcp_in_the_preamble_sets_the_robot_tcp() -> None:
    program = urscript.parse(PROGRAM, "prog.script")
    offset = tool_offset(program, None)
    assert offset is not None and float(offset[2, 3]) == pytest.approx(0.15)
    job = prepare(program)
    flange = job.shadow.ctx.robot.with_tcp(torch.eye(4, dtype=torch.float64))
    q = job.start_q
    gap = job.shadow.ctx.robot.tcp_pose(q)[:3, 3] - flange.tcp_pose(q)[:3, 3]
    assert float(gap.norm()) == pytest.approx(0.15, abs=1e-9)


def test_config_tcp_overrides_the_program_and_is_checked() -> None:
    program = urscript.parse(PROGRAM, "prog.script")
    config = parse_config("[robot]\ntcp = [0, 0, 0.2, 0, 0, 0]\n", "c.toml")
    assert float(tool_offset(program, config)[2, 3]) == pytest.approx(0.2)
    with pytest.raises(ConfigError, match="tcp must be a pose"):
        tool_offset(program, parse_config("[robot]\ntcp = [0, 0, 0.2]\n", "c.toml"))


def test_config_residual_models_attach_to_this_jobs_skills_only(tmp_path) -> None:
    from spidp.plugins import manager as plugins
    from spidp.params.config import load_config
    from spidp.app.job import skill_tables
    from spidp.shadow.residual import ResidualModel, save_model

    save_model(ResidualModel({"skill": "Insert", "args": [["depth", 1], ["pushing_force", 1], ["speed", 1]]}),
               tmp_path / "insert.pt")
    (tmp_path / "c.toml").write_text('[skills.residual]\nInsert = "insert.pt"\n')
    program = urscript.parse(PROGRAM, "prog.script")
    _, skills, _ = skill_tables(program, load_config(tmp_path / "c.toml"))
    assert isinstance(skills["Insert"].residual, ResidualModel)
    assert plugins.skills()["Insert"].skill.residual is None
    prepare(program, load_config(tmp_path / "c.toml"))  # the pipeline accepts the table
