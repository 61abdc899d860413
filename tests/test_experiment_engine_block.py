"""A reduced run of bench/experiments/engine_block.py (experiment 3, engine block poka-yoke): one
trial on both judges and one trial's baselines, in this process and as Ray tasks; asserts that
both give the same results and the direction of the effects, not the paper's numbers."""
from __future__ import annotations

import math
import runpy
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow     # reduced runs of the engine-block experiment, in process and on Ray

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "experiments" / "engine_block.py"
ITERATIONS = 2


@pytest.fixture(scope="module")
def eb():
    return runpy.run_path(str(SCRIPT), run_name="engine_block_lib")


@pytest.fixture(scope="module")
def exp(eb):
    return eb["Experiment"](ITERATIONS)


@pytest.fixture(scope="module")
def work(eb):
    # a tuning-stream trial (the test never touches the evaluation seeds of Table I) whose initial
    # searches are short, so that the judges run quickly; the baselines of trial 0 on one judge
    return [("trial", (eb["TUNE_INIT_SEED"] + 3, eb["TUNE_EVAL_SEED"] + 3, ("kinematic", "mujoco"))),
            ("baselines", (0, 1, 8, ("kinematic",)))]


@pytest.fixture(scope="module")
def serial(eb, exp, work):
    return [eb["run_work"](exp, kind, args) for kind, args in work]


def _without_wall_clock(value):
    """The results with every measured time removed (they differ from run to run)."""
    if isinstance(value, dict):
        return {k: _without_wall_clock(v) for k, v in value.items() if k not in ("wall_s", "budget_s")}
    if isinstance(value, list):
        return [_without_wall_clock(v) for v in value]
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, float) for v in value):
        return value[1]                       # a trace point (time, best objective): the objective
    return value


def test_drawn_values_are_inside_the_bounds_seeded_and_written_into_the_program(exp):
    a, b, c = exp.draw(3), exp.draw(3), exp.draw(4)
    assert a == b and a != c
    for name, (lo, hi) in exp.free_bounds.items():
        assert all(x - 1e-9 <= v <= y + 1e-9 for v, x, y in zip(a[name], lo, hi)), name
    # the written program keeps the absolute bounds and has exactly the drawn values
    job = exp.job(exp.program_text(a))
    assert {p.name: p.bounds for p in job.free} == exp.free_bounds
    assert {p.name: p.initial() for p in job.free} == a


def test_a_trial_runs_before_and_after_on_both_judges(serial):
    trial = serial[0]
    assert trial["via_point_blocks"] == 3                     # the planned transfers, as spidp-transpile writes them
    assert trial["objective"][1] < trial["objective"][0]
    assert trial["predicted_success"][1] > trial["predicted_success"][0]
    for judge in ("kinematic", "mujoco"):
        for when in ("before", "after"):
            run = trial[judge][when]
            assert run["collision_free"], (judge, when, run["contact"])
            assert len(run["found"]) == 3 and all(d > 0 for d in run["duration"]), (judge, when)
            assert run["success"] == all(run["found"]), (judge, when)


def test_tables_and_baselines_from_the_results(eb, serial):
    trial, base = serial
    tables = {j: eb["table_one"]([trial], j) for j in ("kinematic", "mujoco")}
    text = eb["table_text"](tables)
    assert "hole_16mm" in text and "mujoco: found" in text and "kinematic: found" in text
    assert set(base["methods"]) == {"SPI-DP", "CMA-ES", "random search"}
    for name, m in base["methods"].items():
        assert math.isfinite(m["objective"]), name
        assert all(np.diff([f for _, f in m["trace"]]) <= 1e-12), name     # best-so-far never rises
        assert 0.0 <= m["kinematic"]["success"] <= 1.0 and m["kinematic"]["cycle_time_s"] > 0
    # a budget in candidates: CMA-ES and random search stop at the first batch that reaches it
    assert 8 <= base["methods"]["random search"]["evaluations"] <= 8 + 8
    assert base["methods"]["CMA-ES"]["evaluations"] >= 8
    init = base["methods"]["SPI-DP"]["trace"][0][1]
    assert all(m["objective"] <= init + 1e-9 for m in base["methods"].values())
    assert "candidates" in eb["baseline_text"]([base], 1, ["kinematic"])


def test_ray_tasks_give_the_serial_results(eb, work, serial):
    on_ray = eb["run_all"](work, ITERATIONS, None, jobs=2)
    assert _without_wall_clock(on_ray) == _without_wall_clock(serial)


def test_main_example_searches_on_the_part_and_plans_around_the_fixture():
    """examples/peg_in_hole.spi (the README's main example) through bench/experiments/run_example.py's
    runner: as written, its transfer hits the fixture post; with its values fixed it transpiles (the
    "planned only" row); optimized (2 iterations here), the output has a via-point block and finds
    the hole on both judges."""
    import spidp

    ex = runpy.run_path(str(ROOT / "bench" / "experiments" / "run_example.py"), run_name="run_example_lib")
    program, config = ex["PROGRAM"], ROOT / "examples" / "peg_in_hole.toml"
    job = spidp.load_job(program, spidp.JobOptions(config=config, iterations=2, write_program=False))
    text = job.optimize().text
    assert text.count("# >>> spidp:plan:MoveArm[2]") == 1 and "# via joints(" in text
    # with its values fixed, the input passes the output check too (its transfer planned)
    fixed = spidp.load_job(program, spidp.JobOptions(config=config, write_program=False),
                           text=ex["_FREE"].sub("#", program.read_text())).optimize()
    assert all(m.ok for m in fixed.motions)
    written = ex["run"]("as written", program.read_text(), job, "kinematic", 1)
    assert written["success"] == 0 and any("fixture" in f for f in written["failures"])
    for judge in ("kinematic", "mujoco"):
        row = ex["run"]("optimized", text, job, judge, 1)
        assert row["success"] == 1 and row["holes_found"] == 1, (judge, row["per_run"])
