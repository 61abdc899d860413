"""Fuzzing the job's inputs: mutated skill programs and generated configs give a job or a clean
``SpidpError`` (which renders as ``file:...: error:``), never a traceback (issue 9)."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from spidp.app.api import load_job

from spidp.app.job import JobOptions
from spidp.lang.diagnostics import SpidpError

pytestmark = [pytest.mark.usefixtures("no_third_party_plugins"), pytest.mark.slow]   # hundreds of generated and mutated configs

FIXTURES = sorted((Path(__file__).parent / "fixtures" / "skillcode").glob("*.spi"))
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
LISTING = JobOptions(iterations=0, write_program=False)

TOKENS = ["(", ")", "[", "]", ",", "=", "\n", "    ", "sub ", "end", "pose(", "joints(", "1e999", "-", ".5",
          "# spidp: free ", "# spidp: plan MoveArm[1]", " bounds=[0, 1]", "±", "'", '"', "MoveArm(", "x", "\t"]


@st.composite
def mutations(draw):
    return draw(st.lists(st.tuples(st.sampled_from(["insert", "delete", "replace"]), st.floats(0, 1),
                                   st.integers(1, 12), st.sampled_from(TOKENS)), min_size=1, max_size=4))


def mutate(text: str, ops) -> str:
    for op, where, length, token in ops:
        i = int(where * len(text))
        if op == "insert":
            text = text[:i] + token + text[i:]
        elif op == "delete":
            text = text[:i] + text[i + length:]
        else:
            text = text[:i] + token + text[i + length:]
    return text


def _loads_or_fails_cleanly(path: str, text: str, options: JobOptions = LISTING) -> None:
    try:
        job = load_job(path, options, text=text)
    except SpidpError as err:
        rendered = err.render()
        assert "error: " in rendered.splitlines()[0]
        return
    # a job that loads writes its program back byte for byte, and lists only finite bounds
    assert job.optimize().text == text
    for p in job.params:
        if p.bounds is not None:
            assert not any(math.isnan(x) for x in p.bounds[0] + p.bounds[1])


@SETTINGS
@given(st.sampled_from(FIXTURES), mutations())
def test_mutated_skill_programs_give_a_job_or_a_clean_error(fixture: Path, ops) -> None:
    _loads_or_fails_cleanly(str(fixture), mutate(fixture.read_text(encoding="utf-8"), ops))


# ---------------------------------------------------------------- configs
KEYS = {
    "robot": ["model", "start", "tcp", "strat", "tool"],
    "optimizer": ["iterations", "lr", "patience", "starts", "seed", "iteration", "cpu_threads"],
    "objective": ["cycle_time", "success", "sucess", "clearance"],
    "planner": ["qc", "sigma_obs", "epsilon", "waypoints", "sigma"],
    "plan": ['"MoveArm[1]"', '"MoveArm[9]"', '"Grasp[1]"'],
    "task": ["object", "force_limit", "hole_sigma", "holes"],
    "check": ["accept", "tolerance"],
    "params": ['"approach_pose"', '"spiral_extents"', '"nothing"'],
    "scene": ["file"],
    "skills": ["map", "residual"],
    "robots": ["model"],
}
VALUES = ["1", "0", "-1", "2.5", "nan", "inf", "-inf", "true", '"ur5e"', '"ur99"', '"x.csv"', "[]", "[1, 2]",
          "[0, -1.5708, 1.5708, -1.5708, -1.5708, 0]", "[0, 0, 0.1, 0, 0, 0]", "{}", "{ demo = \"d.csv\" }",
          "{ waypoints = 1 }", "{ tolerance = -1 }", "{ lower = 0.1 }", '["MoveArm[1]"]', '"cup"', '{ x = 1 }']


@st.composite
def configs(draw) -> str:
    lines = []
    for table in draw(st.lists(st.sampled_from(sorted(KEYS)), min_size=1, max_size=4, unique=True)):
        if table == "params":
            name = draw(st.sampled_from(KEYS["params"]))
            lines.append(f"[params.{name}]")
            for key in draw(st.lists(st.sampled_from(["free", "lower", "upper", "delta", "bound"]), max_size=3,
                                     unique=True)):
                lines.append(f"{key} = {draw(st.sampled_from(VALUES))}")
            continue
        lines.append(f"[{table}]")
        for key in draw(st.lists(st.sampled_from(KEYS[table]), max_size=3, unique=True)):
            lines.append(f"{key} = {draw(st.sampled_from(VALUES))}")
    return "\n".join(lines) + "\n"


@SETTINGS
@given(configs())
def test_generated_configs_give_a_job_or_a_clean_error(tmp_path, config: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(config)
    program = (Path(__file__).parent / "fixtures" / "skillcode" / "peg_in_hole.spi")
    _loads_or_fails_cleanly(str(program), program.read_text(), JobOptions(config=path, iterations=0,
                                                                          write_program=False))


@SETTINGS
@given(mutations())
def test_mutated_example_configs_give_a_job_or_a_clean_error(tmp_path, ops) -> None:
    root = Path(__file__).resolve().parents[1] / "examples"
    path = tmp_path / "c.toml"
    path.write_text(mutate((root / "peg_in_hole.script.toml").read_text(), ops))
    program = root / "peg_in_hole.script"
    _loads_or_fails_cleanly(str(program), program.read_text(), JobOptions(config=path, iterations=0,
                                                                          write_program=False))
