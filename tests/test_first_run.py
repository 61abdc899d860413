"""A first run on one's own program (issue 18, items 2, 5, 6): the summary counts what could be
freed and prints the command that frees it; patterns free whole classes (config and --free),
each within its slot's default bounds and the arm's limits; --list-params shows the bounds and
what each pattern matched; progress on stderr, phase by phase, without library warnings; a run
that writes no program says so."""
from __future__ import annotations

import json
import re
import shlex
import warnings
from pathlib import Path

import pytest

from spidp.app.commands import StderrProgress
from spidp.app.api import load_job
from spidp.app.job import JobOptions, arm_limits
from spidp.lang.diagnostics import ConfigError
from spidp.testing import run_cli

pytestmark = pytest.mark.usefixtures("no_third_party_plugins")

PROGRAM = """def prog():
  global Waypoint_1_p=p[.3, -.3, .3, 0, 3.1416, 0]
  global Slow=0.4
  movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
  movel(Waypoint_1_p, a=1.2, v=0.25, r=0.01)
  movel(p[.3, -.2, .3, 0, 3.1416, 0], a=1.2, v=Slow)
  movej([0.1, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
  sleep(0.5)
end
"""


@pytest.fixture
def prog(tmp_path: Path) -> Path:
    path = tmp_path / "prog.script"
    path.write_text(PROGRAM)
    return path


def _free(prog: Path, config: str | None = None, free=()) -> dict:
    options = JobOptions(free=tuple(free), iterations=0)
    if config is not None:
        (prog.parent / "c.toml").write_text(config)
        options.config = prog.parent / "c.toml"
    return {p.name: p for p in load_job(prog, options).params if p.free}


def test_nothing_free_counts_what_could_be_and_the_printed_command_frees_it(prog):
    r = run_cli([str(prog)])
    assert r.exit_code == 0
    lines = r.stderr.splitlines()
    assert lines[0] == "nothing to optimize: no parameter is free and no motion is planned"
    rows = {line.split()[0]: line for line in lines if line.startswith("  ")}
    assert re.match(r"  speeds +4 +\(movej 2, movel 2\) +--free '\*\.v'", rows["speeds"]), rows
    assert "(movej 2, movel 2)" in rows["accelerations"] and "(movel 1)" in rows["blend"]
    assert "(movej 2, movel 2)" in rows["waypoints"] and "[params.\"movel[*].pose\"] delta = [...]" in rows["waypoints"]
    command = next(line for line in lines if line.startswith("shortest way to free them"))
    args = shlex.split(command.split(": ", 1)[1])
    assert args == ["spidp-transpile", str(prog), "--free", "*.v", "--free", "*.a", "--free", "*.r"]
    assert set(_free(prog, free=args[3::2])) == {"movej[1].v", "movej[2].v", "movel[1].v", "Slow",
                                                 "movej[1].a", "movej[2].a", "movel[1].a", "movel[2].a",
                                                 "movel[1].r"}
    assert lines[-1] == "no collision check was made: no scene was given"


def test_patterns_in_the_config_take_the_slots_default_bounds_and_a_name_wins(prog):
    free = _free(prog, '[params."movel[*].v"]\n\n[params."*.r"]\n\n[params."Slow"]\nfree = false\n')
    assert set(free) == {"movel[1].v", "movel[1].r"}
    assert free["movel[1].v"].bounds == ([0.005], [1.0])           # movel's tool speed slot
    assert free["movel[1].r"].bounds == ([0.0], [0.05])
    assert "pattern movel[*].v" in free["movel[1].v"].reason
    free = _free(prog, '[params."movej[*].v"]\n')
    assert free["movej[1].v"].bounds == ([0.01], [3.14])           # within the UR5's fastest joint (pi rad/s)


def test_a_pattern_with_bounds_gives_them_to_every_match_and_joint_targets_stay_in_range(prog):
    free = _free(prog, '[params."movel[*].pose"]\ndelta = [0.02, 0.02, 0.01, 0, 0, 0]\n')
    assert set(free) == {"Waypoint_1_p", "movel[2].pose"}
    assert free["Waypoint_1_p"].bounds[1][:3] == pytest.approx([0.32, -0.28, 0.31])
    free = _free(prog, '[params."movej[*].q"]\ndelta = [10.0]\n')
    assert free["movej[1].q"].bounds[0][0] == pytest.approx(-2 * 3.141592653589793)   # clipped to the joint range
    assert arm_limits("ur10").velocity[:2] == pytest.approx((2.0944, 2.0944), abs=1e-4)


@pytest.mark.parametrize("config, free, message", [
    ('[params."servoj[*].v"]\n', (), "the pattern 'servoj[*].v' matches no parameter"),
    (None, ("movej[*].q",), "the pattern 'movej[*].q' frees nothing"),
    ('[params."*.n"]\n', (), None),
])
def test_patterns_that_free_nothing_are_errors(prog, config, free, message):
    if message is None:          # sleep's t matches nothing here: no such slot anywhere
        with pytest.raises(ConfigError, match="matches no parameter"):
            _free(prog, config, free)
        return
    with pytest.raises(ConfigError, match=re.escape(message)):
        _free(prog, config, free)


def test_list_params_shows_bounds_and_what_a_pattern_matched(prog):
    r = run_cli([str(prog), "--list-params", "--free", "movel[*].v"])
    assert r.exit_code == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["NAME", "KIND", "VALUE", "AT", "STATUS", "BOUNDS", "REASON"]
    row = next(line for line in lines if line.startswith("Slow "))
    assert " free " in row and "[0.005, 1]" in row and "--free movel[*].v (pattern movel[*].v)" in row
    assert re.search(r" fixed +- +not marked free$", next(line for line in lines if line.startswith("movej[1].v ")))
    assert lines[-1] == "pattern movel[*].v (--free): 2 matched, 2 free: Slow, movel[1].v"
    records = json.loads(run_cli([str(prog), "--list-params", "--json", "--free", "movel[*].v"]).stdout)
    assert next(r for r in records if r["name"] == "Slow")["bounds"] == [[0.005], [1.0]]


def test_progress_prints_each_phase_with_its_time_and_no_library_warning(prog, monkeypatch):
    monkeypatch.setattr(StderrProgress, "SHOWN", 0.0)      # every phase, however quick
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # a library warning on the way fails the test
        r = run_cli([str(prog), "--free", "*.v", "--iterations", "2", "--progress", "-o", str(prog.parent / "o.script")])
    assert r.exit_code == 0, r.stderr
    phases = [line for line in r.stderr.splitlines() if line.startswith("spidp-transpile: ")]
    names = [re.fullmatch(r"spidp-transpile: (.+): \d+\.\d s", line).group(1) for line in phases]
    assert names == ["parse", "build the scene, SDF, robot and shadow program", "optimize (2 iterations)",
                     "certify the planned motions", "via-points of the planned motions",
                     "check every motion of the output", "report", "write 1 file"]
    assert "Warning" not in r.stderr
    quiet = run_cli([str(prog), "--free", "*.v", "--iterations", "1", "--no-progress", "-o", str(prog.parent / "o.script")])
    assert quiet.exit_code == 0 and "spidp-transpile: " not in quiet.stderr


def test_the_bar_on_a_terminal(monkeypatch, capsys):
    monkeypatch.setattr("sys.stderr.isatty", lambda: True, raising=False)
    progress = StderrProgress("spidp-transpile")
    progress.SHOWN = 0.0
    with progress.phase("optimize (4 iterations)"):
        progress.step(2, 4, "objective 1.5")
    err = capsys.readouterr().err
    assert "\r\033[Kspidp-transpile: optimize (4 iterations) [############............] 2/4 0 s objective 1.5" in err
    assert err.endswith("\r\033[Kspidp-transpile: optimize (4 iterations): 0.0 s\n")


def test_diff_without_an_output_says_that_no_program_was_written(prog):
    r = run_cli([str(prog), "--diff", "--free", "*.v", "--iterations", "1", "--no-progress"])
    assert r.exit_code == 0, r.stderr
    assert r.stdout.startswith(f"--- {prog}")
    assert r.stderr.splitlines()[-1] == ("spidp-transpile: no program was written: --diff without -o or --in-place "
                                         "only prints the diff")
    assert sorted(p.name for p in prog.parent.iterdir()) == ["prog.script"]
