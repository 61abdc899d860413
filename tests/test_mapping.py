"""User functions mapped to shadow skills by the config's [skills.map] table (spidp/mapping.py)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from spidp.plugins import manager as plugins
from spidp.params.config import load_config, parse_config
from spidp.lang.diagnostics import ConfigError
from spidp.frontends import urscript
from spidp.shadow.mapping import MappedSkill, mapped_skills
from spidp.params.find import find_parameters
from spidp.planner.robot import Robot
from spidp.shadow.program import ShadowProgram
from spidp.params.signatures import REQUIRED
from spidp.shadow.skill import RobotState, SkillContext, Statement
from spidp.skills.contact import SpiralSearch
from spidp.skills.gripper import Grasp, Release
from spidp.skills.opaque import Opaque

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "peg_in_hole.script"
EXAMPLE_CONFIG = ROOT / "examples" / "peg_in_hole.script.toml"
HOME = [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
ROBOT = Robot.ur5()
D = torch.float64

SPIRAL_MAP = """
[skills.map.spiral_search]
skill = "SpiralSearch"
args = { max_radius = "spiral_extents", pitch = "pitch", step = "", depth_gain = "" }
fixed = { contact_force = 15.0, speed = 0.01 }
"""

IO_MAP = """
[[skills.map.set_standard_digital_out]]
skill = "Grasp"
when = { n = 0, b = true }
fixed = { width = 0.02 }

[[skills.map.set_standard_digital_out]]
skill = "Release"
when = { n = 0, b = false }
"""


pytestmark = pytest.mark.usefixtures("no_third_party_plugins")


def skills() -> dict:
    return {name: reg.skill for name, reg in plugins.skills().items()}


def example():
    return urscript.parse(EXAMPLE.read_text(), str(EXAMPLE))


def table_with(signatures):
    table = plugins.signature_table()
    for sig in signatures:
        table.register(sig, replace=True)
    return table


def ctx() -> SkillContext:
    return SkillContext(robot=ROBOT, samples=8, generator=torch.Generator().manual_seed(0))


def start(k: int = 2) -> torch.Tensor:
    return torch.tensor([HOME] * k, dtype=D)


# ---------------------------------------------------------------- the spiral_search def
def test_spiral_search_signature_follows_the_def_and_the_skill_slots():
    sigs, wrappers = mapped_skills(example(), parse_config(SPIRAL_MAP), skills())
    (sig,) = sigs
    assert sig.name == "spiral_search" and set(wrappers) == {"spiral_search"}
    assert [s.name for s in sig.slots] == ["max_radius", "pitch", "step", "depth_gain"]   # the def's order
    radius, pitch, step, gain = sig.slots
    assert (radius.kind, radius.unit, radius.optimizable) == ("vector", "m", True)      # SpiralSearch.spiral_extents
    assert (pitch.kind, pitch.unit, pitch.optimizable) == ("scalar", "m", True)
    assert (step.kind, step.optimizable, gain.kind, gain.optimizable) == ("scalar", False, "scalar", False)
    assert all(s.default is REQUIRED for s in sig.slots)
    w = wrappers["spiral_search"]
    assert isinstance(w, MappedSkill) and w.names == ("spiral_search",) and w.signatures == (sig,)
    assert w.bounds == {"max_radius": SpiralSearch().default_bounds("spiral_extents"),
                        "pitch": SpiralSearch().default_bounds("pitch")}


def test_literal_arguments_of_the_mapped_def_become_parameters_of_the_right_kinds():
    program = example()
    config = load_config(EXAMPLE_CONFIG)
    sigs, _ = mapped_skills(program, config, skills())
    params = {p.name: p for p in find_parameters(program, config, table_with(sigs))}
    radius, pitch = params["spiral_search[1].max_radius"], params["spiral_search[1].pitch"]
    assert (radius.kind, radius.value, radius.unit, radius.free) == ("scalar", 0.004, "m", True)
    assert radius.bounds == ([0.002], [0.012])
    assert (pitch.kind, pitch.value, pitch.unit, pitch.free) == ("scalar", 0.0008, "m", True)
    step = params["spiral_search[1].step"]
    assert not step.optimizable and "not used by the SpiralSearch skill" in step.reason
    assert not params["spiral_search[1].depth_gain"].optimizable
    assert params["Above_hole_p"].free and params["movel[2].v"].free
    # without the mapping the def's arguments are no parameters at all
    plain = {p.name for p in find_parameters(program, None, plugins.signature_table())}
    assert not any(n.startswith("spiral_search") for n in plain)


def test_the_wrapper_runs_spiral_search_with_renamed_and_fixed_arguments():
    _, wrappers = mapped_skills(example(), parse_config(SPIRAL_MAP), skills())
    w = wrappers["spiral_search"]
    radius = torch.tensor([0.004, 0.008], dtype=D, requires_grad=True)
    pitch = torch.tensor([0.0008, 0.0012], dtype=D, requires_grad=True)
    args = {"max_radius": radius, "pitch": pitch, "step": 0.15, "depth_gain": 0.003}
    assert w.skill_args(w.cases[0], args, ctx()).keys() == {"spiral_extents", "pitch", "contact_force", "speed"}
    got = w(Statement(3, "spiral_search", 17), args, RobotState(start()), ctx())
    want = SpiralSearch()(Statement(3, "SpiralSearch", 17),
                          {"spiral_extents": radius, "pitch": pitch, "contact_force": 15.0, "speed": 0.01},
                          RobotState(start()), ctx())
    assert torch.allclose(got.duration, want.duration) and torch.allclose(got.success, want.success)
    assert torch.allclose(got.tcp, want.tcp)
    assert got.wrench[..., 2].tolist() == [[15.0] * 8] * 2             # the fixed contact force
    # a scalar radius per start is a circular spiral of that radius, so the larger one finds more
    assert float(got.success[1].detach()) > float(got.success[0].detach())
    g_r, g_p = torch.autograd.grad(got.duration.sum() + got.success.sum(), (radius, pitch))
    assert float(g_r.abs().min()) > 0 and float(g_p.abs().min()) > 0


EXTERNAL = """\
def prog():
  movej([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)
  rq_spiral_search_new(0.005, 0.0009, 12.0)
  sleep(0.2)
end
"""

EXTERNAL_MAP = """
[skills.map.rq_spiral_search_new]
skill = "SpiralSearch"
params = ["radius", "pitch", "force"]
args = { radius = "spiral_extents", force = "contact_force" }
[params."rq_spiral_search_new[1].radius"]
lower = 0.002
upper = 0.01
"""


def test_an_external_function_runs_as_one_spiral_search_statement_in_the_shadow_program():
    program = urscript.parse(EXTERNAL, "ext.script")
    config = parse_config(EXTERNAL_MAP)
    sigs, wrappers = mapped_skills(program, config, skills())
    assert [s.name for s in sigs[0].slots] == ["radius", "pitch", "force"]
    assert sigs[0].slot("pitch").optimizable                      # not in args: fills the slot of its name
    table = table_with(sigs)
    params = find_parameters(program, config, table)
    by_name = {p.name: p for p in params}
    assert by_name["rq_spiral_search_new[1].radius"].free
    assert by_name["rq_spiral_search_new[1].force"].unit == "N"
    c = ctx()
    shadow = ShadowProgram.build(program, params, {**skills(), **wrappers}, table, c, Opaque())
    assert [b.stmt.name for b in shadow.statements] == ["movej", "rq_spiral_search_new", "sleep"]
    bound = shadow.statements[1]
    assert bound.skill is wrappers["rq_spiral_search_new"] and not bound.opaque
    traj = shadow.forward({"rq_spiral_search_new[1].radius": torch.tensor([[0.005], [0.009]], dtype=D)}, start())
    seg = traj.segments[1]
    want = SpiralSearch()(Statement(bound.stmt.index, "SpiralSearch", 3),
                          {"spiral_extents": torch.tensor([0.005, 0.009], dtype=D), "pitch": 0.0009,
                           "contact_force": 12.0}, RobotState(traj.segments[0].end.q), ctx())
    assert torch.allclose(seg.duration, want.duration) and torch.allclose(seg.success, want.success)
    assert seg.wrench[..., 2].tolist() == [[12.0] * 8] * 2


# ---------------------------------------------------------------- IO -> Grasp / Release
def test_gripper_io_dispatches_on_the_literal_arguments():
    program = example()
    sigs, wrappers = mapped_skills(program, parse_config(IO_MAP), skills())
    (sig,) = sigs
    assert [(s.name, s.kind, s.optimizable) for s in sig.slots] == [("n", "int", False), ("b", "bool", False)]
    w = wrappers["set_standard_digital_out"]
    assert [c.skill_name for c in w.cases] == ["Grasp", "Release"]
    c = ctx()
    c.task = {"gripper_time": 0.3}
    close = w(Statement(4, "set_standard_digital_out", 30), {"n": torch.tensor([0.0, 0.0], dtype=D), "b": True},
              RobotState(start()), c)
    assert close.end.holding == "cup" and close.duration.tolist() == [0.3, 0.3]
    assert w.skill_args(w.cases[0], {"n": 0, "b": True}, c) == {"width": 0.02}
    opened = w(Statement(9, "set_standard_digital_out", 52), {"n": 0, "b": False}, close.end, c)
    assert opened.end.holding is None and opened.end.attachment is None
    other = w(Statement(5, "set_standard_digital_out", 31), {"n": 1, "b": True}, close.end, c)
    assert other.duration.tolist() == [0.0, 0.0] and other.end.holding == "cup"   # no case: opaque
    assert isinstance(w.case_for({"n": 0, "b": True}).skill.impl, Grasp)
    assert isinstance(w.case_for({"n": 0, "b": False}).skill.impl, Release)
    # through the parameter finder the pins stay fixed
    params = {p.name: p for p in find_parameters(program, None, table_with(sigs))}
    assert not params["set_standard_digital_out[1].n"].optimizable


def test_io_mapping_in_the_shadow_program_grasps_then_releases():
    text = ("def prog():\n  movej([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])\n"
            "  set_standard_digital_out(0, True)\n  set_standard_digital_out(0, False)\nend\n")
    program = urscript.parse(text, "io.script")
    sigs, wrappers = mapped_skills(program, parse_config(IO_MAP), skills())
    table = table_with(sigs)
    shadow = ShadowProgram.build(program, find_parameters(program, None, table), {**skills(), **wrappers},
                                 table, ctx(), Opaque())
    traj = shadow.forward({}, start())
    assert [s.end.holding for s in traj.segments] == [None, "cup", None]
    assert traj.durations[:, 1:].tolist() == [[0.5, 0.5]] * 2


# ---------------------------------------------------------------- errors
def error(text: str, program=None) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        mapped_skills(program or example(), parse_config(text, "map.toml"), skills())
    return info.value


def test_unknown_target_skill_lists_the_skills():
    e = error(SPIRAL_MAP.replace('"SpiralSearch"', '"SpiralSerch"'))
    assert "unknown skill 'SpiralSerch'" in e.message and "[skills.map.spiral_search]" in e.message
    assert any("SpiralSearch" in n and "Insert" in n for n in e.notes)


def test_unknown_function_parameter():
    e = error(SPIRAL_MAP.replace("depth_gain = \"\"", "depth = \"\""))
    assert "unknown function parameter 'depth'" in e.message
    assert any("max_radius, pitch, step, depth_gain" in n for n in e.notes)
    e = error(IO_MAP.replace("when = { n = 0, b = true }", "when = { pin = 0 }"))
    assert "unknown function parameter 'pin' in 'when'" in e.message


def test_unknown_skill_slot_in_args_and_in_fixed():
    e = error(SPIRAL_MAP.replace('pitch = "pitch"', 'pitch = "pich"'))
    assert "unknown skill slot 'pich'" in e.message and any("spiral_extents" in n for n in e.notes)
    e = error(SPIRAL_MAP.replace("contact_force = 15.0", "force = 15.0"))
    assert "unknown skill slot 'force'" in e.message and "'fixed'" in e.message


def test_def_not_found_and_no_params():
    e = error(SPIRAL_MAP.replace("spiral_search]", "rq_spiral_search_new]"))
    assert "defines no function 'rq_spiral_search_new'" in e.message and "params = [...]" in e.message


def test_required_slot_missing_slot_fixed_twice_and_malformed_tables():
    e = error(SPIRAL_MAP.replace("contact_force = 15.0, ", ""))
    assert "required slot of SpiralSearch neither mapped nor fixed: contact_force" in e.message
    e = error(SPIRAL_MAP.replace("contact_force = 15.0", "pitch = 0.001, contact_force = 15.0"))
    assert "both mapped from a parameter and fixed" in e.message
    assert "unknown key 'skil'" in error("[skills.map.spiral_search]\nskil = \"SpiralSearch\"\n").message
    assert "needs skill" in error("[skills.map.spiral_search]\nargs = {}\n").message
    e = error(SPIRAL_MAP + 'params = ["a", "b"]\n')
    assert "disagrees with the def" in e.message


def test_no_config_or_no_table_maps_nothing():
    assert mapped_skills(example(), None, skills()) == ([], {})
    assert mapped_skills(example(), parse_config("[optimizer]\niterations = 1\n"), skills()) == ([], {})


def test_errors_point_at_the_table_header_in_the_config_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[optimizer]\niterations = 1\n" + SPIRAL_MAP.replace('"SpiralSearch"', '"Nope"'))
    with pytest.raises(ConfigError) as info:
        mapped_skills(example(), load_config(path), skills())
    assert info.value.span is not None
    assert info.value.source.line_col(info.value.span.start)[0] == 4
