"""A reduced run of bench/experiments/engine_block.py (experiment 3, engine block poka-yoke):
a few trials with few iterations; asserts the direction of each effect, not the paper's numbers."""
from __future__ import annotations

import json
import math
import runpy
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "experiments" / "engine_block.py"


@pytest.fixture(scope="module")
def eb():
    return runpy.run_path(str(SCRIPT), run_name="engine_block_lib")


@pytest.fixture(scope="module")
def exp(eb):
    return eb["Experiment"](iterations=8)


@pytest.fixture(scope="module")
def trials(eb, exp):
    # tuning-stream seeds: the test never touches the evaluation seeds of the reported tables
    return [eb["run_trial"](exp, eb["TUNE_INIT_SEED"] + i, eb["TUNE_EVAL_SEED"] + i) for i in range(3)]


def test_drawn_values_are_inside_the_bounds_and_seeded(exp):
    a, b, c = exp.draw(3), exp.draw(3), exp.draw(4)
    assert a == b and a != c
    for name, (lo, hi) in exp.free_bounds.items():
        assert all(x - 1e-9 <= v <= y + 1e-9 for v, x, y in zip(a[name], lo, hi)), name
    # the written program keeps the absolute bounds: parsing it again gives the same ranges
    job = exp.job(exp.program_with(a))
    assert {p.name: p.bounds for p in job.free} == exp.free_bounds
    assert {p.name: p.initial() for p in job.free} == a


def test_executor_runs_the_planned_transfers_collision_free(exp):
    job = exp.job(exp.base)
    text = exp.output_text(job, {p.name: p.initial() for p in job.free})
    assert text.count("# >>> spidp:plan:MoveArm[") == 3
    run = exp.execute(text, seed=12345)
    assert run["collision_free"]
    assert len(run["found"]) == 3 and all(d > 0 for d in run["duration"])
    assert exp.execute(text, seed=12345) == run   # seeded: the same run again


def test_optimized_programs_find_no_fewer_holes_and_search_no_longer(eb, trials):
    table = eb["table_one"](trials)
    assert sum(table["found_after"]) >= sum(table["found_before"])
    assert sum(table["duration_after"]) <= sum(table["duration_before"])
    for t in trials:
        assert t["objective"][1] < t["objective"][0]
        assert t["predicted_success"][1] > t["predicted_success"][0]
        assert t["after"]["collision_free"]
    text = eb["table_text"](table)
    assert "hole_16mm" in text and f"/{len(trials)}" in text


def test_baselines_run_with_equal_budgets_and_finite_objectives(eb, exp):
    out = eb["run_baselines"](exp, 0, evals=1, budget_s=None)
    assert set(out["methods"]) == {"SPI-DP", "CMA-ES", "random search"}
    budget = out["budget_s"]
    for name, m in out["methods"].items():
        assert math.isfinite(m["objective"]), name
        assert 0.0 <= m["executor_success"] <= 1.0 and m["cycle_time_s"] > 0
        times = [t for t, _ in m["trace"]]
        best = [f for _, f in m["trace"]]
        assert all(np.diff(best) <= 1e-12), name          # best-so-far never rises
        assert times[-1] >= 0.5 * budget, name            # each method used (about) the whole budget
    # every method improves on the initial program's objective within the budget
    init = out["methods"]["SPI-DP"]["trace"][0][1]
    for name, m in out["methods"].items():
        assert m["objective"] <= init + 1e-9, name


def test_main_prints_the_table_and_a_json_line(eb, capsys):
    out = eb["main"](["--trials", "1", "--iterations", "2", "--baseline-trials", "0", "--no-doc"])
    printed = capsys.readouterr().out
    assert "| hole_10mm | " in printed
    last = json.loads(printed.strip().splitlines()[-1])
    assert last["trials"] == 1 and len(last["found_before"]) == 3 and last["baselines"] == []
    assert out["found_after"] == last["found_after"]
