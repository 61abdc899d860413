"""Bad input is found before any work, with its location, and nothing is written (issue 9).

Each case runs ``spidp-transpile`` the way a user would, in a folder of its own, and checks the
exact message, the exit code, and that the folder holds nothing but the inputs afterwards.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from spidp.testing import run_cli

pytestmark = pytest.mark.usefixtures("no_third_party_plugins")

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "examples" / "scenes" / "cluttered_cell.toml"

PROGRAM = """def prog():
  movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
  movej([0.2, -1.4, 1.5, -1.7, -1.5708, 0.2], a=1.4, v=1.05)
  movel(p[.3, -.3, .3, 0, 3.1416, 0], a=1.2, v=0.25)
  movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
  sleep(0.5)
end
"""


def _folder(tmp_path: Path, program: str = PROGRAM, config: str | None = None, name: str = "prog.script"):
    (tmp_path / name).write_text(program)
    if config is not None:
        (tmp_path / "c.toml").write_text(config)
    return tmp_path / name, sorted(p.name for p in tmp_path.iterdir())


def _run(tmp_path: Path, args: list[str], before: list[str]):
    result = run_cli(args)
    assert sorted(p.name for p in tmp_path.iterdir()) == before, "a failed run wrote files"
    return result


def _outputs(tmp_path: Path) -> list[str]:
    return ["-o", str(tmp_path / "out.script"), "--report", str(tmp_path / "r.json"),
            "--plot", str(tmp_path / "plots"), "--viz", str(tmp_path / "v.html"), "--no-progress"]


# ---------------------------------------------------------------- bounds
@pytest.mark.parametrize("bounds", ["lower = 0.2", "upper = 2.5", "lower = 0.2\nupper = inf"])
def test_one_sided_and_infinite_bounds_work_and_no_nan_reaches_a_file(tmp_path, bounds):
    prog, _ = _folder(tmp_path, config=f'[params."movej[2].v"]\n{bounds}\n[optimizer]\niterations = 3\n')
    result = run_cli([str(prog), "--config", str(tmp_path / "c.toml"), "-o", str(tmp_path / "out.script"),
                      "--report", str(tmp_path / "r.json"), "--no-progress"])
    assert result.exit_code == 0, result.stderr
    text = (tmp_path / "r.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    report = json.loads(text)
    v = next(p for p in report["parameters"] if p["name"] == "movej[2].v")
    assert v["free"] and v["after"][0] > 0
    listed = json.loads(run_cli([str(prog), "--config", str(tmp_path / "c.toml"), "--list-params", "--json"]).stdout)
    bounds_listed = next(p for p in listed if p["name"] == "movej[2].v")["bounds"]
    assert bounds_listed is not None and None not in bounds_listed   # the skill's default closes the open side


def test_reversed_bounds_say_so(tmp_path):
    prog, before = _folder(tmp_path, config='[params."movej[2].v"]\nlower = 3\nupper = 0.3\n')
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml")], before)
    assert r.exit_code == 2
    assert r.stderr.splitlines()[0] == (f"{tmp_path / 'c.toml'}:1:1: error: the bounds of movej[2].v are reversed: "
                                        "lower 3 > upper 0.3")
    assert "note: swap lower and upper" in r.stderr


def test_nan_bound_is_an_error_at_its_key(tmp_path):
    prog, before = _folder(tmp_path, config='[params."movej[2].v"]\nlower = nan\n')
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml")], before)
    assert r.exit_code == 2
    assert r.stderr.splitlines()[0] == (f"{tmp_path / 'c.toml'}:2:1: error: [params.\"movej[2].v\"]: "
                                        "'lower' must be a number or a list of numbers, got nan")


# ---------------------------------------------------------------- options
@pytest.mark.parametrize("args, message", [
    (["--lr", "-1"], "argument --lr: must be a positive number, got -1"),
    (["--starts", "0"], "argument --starts: must be 1 or more, got 0"),
    (["--iterations", "-2"], "argument --iterations: must be 0 or more, got -2"),
])
def test_options_out_of_range_are_usage_errors(tmp_path, args, message):
    prog, before = _folder(tmp_path)
    r = _run(tmp_path, [str(prog), *args], before)
    assert r.exit_code == 2 and r.stderr.splitlines()[-1] == f"spidp-transpile: error: {message}"


def test_an_output_folder_that_does_not_exist_fails_before_any_work(tmp_path):
    prog, before = _folder(tmp_path, config='[params."movej[2].v"]\nlower = 0.2\nupper = 2.5\n')
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml"), "-o", str(tmp_path / "nodir" / "x.script"),
                        "--report", str(tmp_path / "r.json"), "--viz", str(tmp_path / "v.html")], before)
    assert r.exit_code == 2
    assert r.stderr.strip() == (f"error: output {tmp_path / 'nodir' / 'x.script'}: the folder "
                                f"{tmp_path / 'nodir'} does not exist")


# ---------------------------------------------------------------- config keys
@pytest.mark.parametrize("config, first_line, note", [
    ("[robot]\nstrat = [0, -1.5708, 1.5708, -1.5708, -1.5708, 0]\n",
     "c.toml:2:1: error: [robot] has no key 'strat'", "c.toml:2:1: note: did you mean 'start'?"),
    ("[optimizer]\niteration = 5\n",
     "c.toml:2:1: error: [optimizer] has no key 'iteration'", "c.toml:2:1: note: did you mean 'iterations'?"),
    ("[objectives]\nsuccess = 2\n",
     "c.toml:1:1: error: unknown table [objectives]", "c.toml:1:1: note: did you mean 'objective'?"),
    ("[objective]\nsucess = 2\n",
     "c.toml:2:1: error: unknown objective 'sucess'", "c.toml:2:1: note: did you mean 'success'?"),
    ("[task]\nforce_limt = 20\n",
     "c.toml:2:1: error: [task] has no key 'force_limt': no skill or executor reads it",
     "c.toml:2:1: note: did you mean 'force_limit'?"),
])
def test_unknown_config_keys_are_errors_with_the_nearest_name(tmp_path, config, first_line, note):
    prog, before = _folder(tmp_path, config=config)
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml")], before)
    assert r.exit_code == 2
    lines = r.stderr.splitlines()
    assert lines[0] == f"{tmp_path}/{first_line}" and f"{tmp_path}/{note}" in lines


# ---------------------------------------------------------------- program
def test_unknown_functions_are_noted_and_strict_makes_them_errors(tmp_path):
    prog, before = _folder(tmp_path, PROGRAM.replace("  movel(", "  movejj([0.1, -1.5, 1.5, -1.6, -1.5, 0.1])\n  movel("))
    r = run_cli([str(prog), "-o", str(tmp_path / "out.script")])
    assert r.exit_code == 0
    assert f"{prog}:4:3: note: movejj is not a known function: it runs as an opaque step (did you mean 'movej'?)" \
        in r.stderr
    (tmp_path / "out.script").unlink()
    r = _run(tmp_path, [str(prog), "--strict", "-o", str(tmp_path / "out.script")], before)
    assert r.exit_code == 2 and r.stderr.splitlines()[0] == \
        f"{prog}:4:3: error: movejj is not a known function: it runs as an opaque step"


def test_plan_references_must_name_a_motion_that_exists(tmp_path):
    prog, before = _folder(tmp_path, config='[plan]\n"movej[7]" = {}\n')
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml")], before)
    assert r.exit_code == 2 and r.stderr.splitlines()[0] == \
        f"{tmp_path / 'c.toml'}:2:1: error: [plan] no statement 'movej[7]' to plan"
    prog, before = _folder(tmp_path, config='[plan]\n"sleep[1]" = {}\n')
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml")], before)
    assert r.exit_code == 2 and r.stderr.splitlines()[0] == \
        f"{tmp_path / 'c.toml'}:2:1: error: [plan] sleep[1] is not a motion: only motions can be planned"


def test_a_misspelt_skill_in_a_skill_program_names_the_cause(tmp_path):
    text = ("carry_v = 0.2   # spidp: free carry_v bounds=[0.05, 0.5]\n"
            "Transfr(pose(0.4, 0.1, 0.3, 0, 3.1416, 0), v=carry_v)\n")
    prog, before = _folder(tmp_path, text, name="prog.spi")
    r = _run(tmp_path, [str(prog)], before)
    assert r.exit_code == 2
    assert r.stderr.splitlines()[0] == f"{prog}:1:31: error: no parameter named 'carry_v'"
    assert ("note: Transfr is not a known function: unknown calls run as opaque steps and have no parameters"
            in r.stderr)


@pytest.mark.parametrize("old, new, where", [("sleep(0.5)", "sleep(1e999)", "6:9"), ("v=0.25", "v=1e999", "4:48")])
def test_infinite_literals_are_errors_at_their_location(tmp_path, old, new, where):
    prog, before = _folder(tmp_path, PROGRAM.replace(old, new))
    r = _run(tmp_path, [str(prog)], before)
    assert r.exit_code == 2
    assert r.stderr.splitlines()[0] == f"{prog}:{where}: error: the number 1e999 is not finite"


def test_a_generated_block_without_its_end_marker_is_an_error_at_its_line(tmp_path):
    damaged = PROGRAM.replace("  movel(", "  # >>> spidp:plan:movej[2] (generated; do not edit)\n"
                                          "  movej([0.1, -1.5, 1.5, -1.6, -1.5, 0.1], r=0.01)\n  movel(")
    prog, before = _folder(tmp_path, damaged)
    r = _run(tmp_path, [str(prog), "--list-params"], before)
    assert r.exit_code == 2
    assert r.stderr.splitlines()[0] == (f"{prog}:4:3: error: generated block 'plan:movej[2]' is not closed by "
                                        "'# <<< spidp:plan:movej[2]'")


def test_binary_and_empty_files(tmp_path):
    (tmp_path / "bin.script").write_bytes(b"def p():\n  movej(\xa1\xff)\nend\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    r = _run(tmp_path, [str(tmp_path / "bin.script")], before)
    assert r.exit_code == 2
    assert r.stderr.splitlines()[0] == f"{tmp_path / 'bin.script'}: error: not UTF-8 text (byte 17 is 0xa1)"
    prog, before = _folder(tmp_path, "   \n\n", name="empty.script")
    r = _run(tmp_path, [str(prog)], before)
    assert (r.exit_code, r.stderr.strip()) == (2, f"{prog}: error: the program is empty")


# ---------------------------------------------------------------- failures during the run
def test_an_unreachable_target_says_out_of_reach_and_writes_nothing(tmp_path):
    prog, before = _folder(tmp_path, PROGRAM.replace("movel(p[.3, -.3, .3,", "movel(p[1.3, -.3, .3,"),
                           config='[params."movel[1].v"]\nlower = 0.1\nupper = 0.5\n')
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml"), *_outputs(tmp_path)], before)
    assert r.exit_code == 3
    assert "movel target at line 4 is out of reach of ur5: " in r.stderr.splitlines()[0]
    assert "mm beyond its workspace" in r.stderr


def test_a_run_that_exits_3_writes_no_plot_no_view_no_report(tmp_path):
    # the planned motion's goal is inside a box of the cell: infeasible during the run
    goal = "[0.0, -0.62, 1.9, -2.85, -1.5708, 0.0]"
    prog, before = _folder(tmp_path, PROGRAM.replace("movej([0.2, -1.4, 1.5, -1.7, -1.5708, 0.2]", f"movej({goal}"),
                           config=f'[scene]\nfile = "{SCENE}"\n[plan]\n"movej[2]" = {{}}\n'
                                  '[params."movej[2].v"]\nlower = 0.2\nupper = 2.5\n')
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml"), *_outputs(tmp_path)], before)
    assert r.exit_code == 3, r.stderr


def test_ctrl_c_while_loading_or_in_the_first_iteration_exits_130_in_one_line(tmp_path, monkeypatch):
    prog, before = _folder(tmp_path, config='[params."movej[2].v"]\nlower = 0.2\nupper = 2.5\n')
    import spidp.app.api as api
    import spidp.shadow.program as program

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt
    with monkeypatch.context() as m:
        m.setattr(api, "build_world", interrupt)   # where the façade looks it up
        r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml"), *_outputs(tmp_path)], before)
    assert (r.exit_code, r.stderr) == (130, "spidp-transpile: interrupted; nothing was written\n")
    with monkeypatch.context() as m:
        m.setattr(program.ShadowProgram, "forward", interrupt)
        r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml"), *_outputs(tmp_path)], before)
    assert (r.exit_code, r.stderr) == (130, "spidp-transpile: interrupted; nothing was written\n")


# ---------------------------------------------------------------- the tool table (issue 8)
@pytest.mark.parametrize("tool, where, message", [
    ('[robot.tool]\nmesh = "nope.stl"\n', "4:8", "[robot.tool] mesh: the file "),
    ('[robot.tool]\n[[robot.tool.shape]]\ntype = "cylinder"\nradius = 0.04\n', "4:1",
     "[robot.tool] tool shape #1 (cylinder): missing 'length' (a cylinder needs radius, length)"),
    ('[robot.tool]\n[[robot.tool.shape]]\ntype = "box"\nsize = [0.1, 0.1, 0.1]\npose = [0, 0, 0.05]\n', "7:1",
     "[robot.tool] tool shape #1 (box): pose must be 6 numbers [x, y, z, rx, ry, rz]"),
])
def test_bad_tool_tables_are_errors_at_their_key_and_write_nothing(tmp_path, tool, where, message):
    prog, before = _folder(tmp_path, config=f'[scene]\nfile = "{SCENE}"\n{tool}'
                                            '[params."movej[2].v"]\nlower = 0.2\nupper = 2.5\n')
    r = _run(tmp_path, [str(prog), "--config", str(tmp_path / "c.toml"), *_outputs(tmp_path)], before)
    assert r.exit_code == 2
    assert r.stderr.splitlines()[0].startswith(f"{tmp_path / 'c.toml'}:{where}: error: {message}")
