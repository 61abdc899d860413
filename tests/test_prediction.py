"""What the summary and the report predict is what the controller model runs: every statement's
predicted duration (a planned one: its written via-point block and itself) beside the kinematic
judge's, the predicted cycle time beside the controller model's, and the stops of a block."""
from __future__ import annotations

from pathlib import Path

import pytest

import spidp

ROOT = Path(__file__).resolve().parents[1]
PROGRAM = ("def p():\n  movej([1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)\n"
           "  movej([2.6, -1.4, 1.6, -1.8, -1.5708, 1.0], a=1.4, v=1.05)\n"
           "  movel(p[0.30, 0.30, 0.30, 0.0, 3.1416, 0.0], a=1.2, v=0.25, r=0.01)\n"
           "  movel(p[0.30, 0.25, 0.40, 0.0, 3.1416, 0.0], a=1.2, v=0.25)\nend\n")


def job(tmp_path: Path, extra: str = ""):
    prog, cfg = tmp_path / "p.script", tmp_path / "p.toml"
    prog.write_text(PROGRAM)
    cfg.write_text(f'[scene]\nfile = "{ROOT / "examples" / "scenes" / "table_cupboard.toml"}"\n\n'
                   '[optimizer]\niterations = 1\nseed = 0\n\n[planner]\nwaypoints = 16\n\n[plan]\n"movej[2]" = {}\n'
                   '\n[params."movel[1].v"]\nlower = 0.1\nupper = 0.5\n' + extra)
    return spidp.load_job(prog, spidp.JobOptions(config=cfg, write_program=False)).optimize()


def test_every_statement_is_predicted_as_the_controller_model_runs_it(tmp_path) -> None:
    result = job(tmp_path)
    rep = result.report
    rows = {r["label"]: r for r in rep["predicted_statements"]}
    assert list(rows) == ["movej[1]", "movej[2]", "movel[1]", "movel[2]"]
    assert rows["movej[2]"]["planned"] and not rows["movel[1]"]["planned"]
    for r in rows.values():            # the planned one with its via-point block, the blended movel too
        assert r["duration_s"] == pytest.approx(r["controller_s"], abs=1e-9), r
    written = rep["predicted_cycle_time_s"]["written"]
    assert written == pytest.approx(sum(r["duration_s"] for r in rows.values()))
    assert rep["controller_cycle_time_s"] == pytest.approx(written, abs=1e-9)
    plan = rep["planned_motions"][0]["via_points"]
    assert plan["predicted_s"] == pytest.approx(rows["movej[2]"]["duration_s"])
    line = next(ln for ln in result.summary.splitlines() if ln.startswith("  on the controller model"))
    assert f"{written:.3f}" in result.summary and line.split()[-1] == f"{written:.3f}"


def test_a_via_point_where_the_robot_stops_is_reported_with_its_cost(tmp_path) -> None:
    result = job(tmp_path, "\n[check]\ntolerance = 0.0001\n")
    stops = result.report["stops"]
    assert stops and all(s["label"] == "movej[2]" and s["cost_s"] > 0 for s in stops)
    assert all(s["needs_tolerance_m"] > 0.0001 for s in stops)
    note = next(ln for ln in result.summary.splitlines() if "the robot stops at" in ln)
    assert "movej[2]" in note and "tolerance" in note
    rows = {r["label"]: r for r in result.report["predicted_statements"]}
    assert rows["movej[2]"]["duration_s"] == pytest.approx(rows["movej[2]"]["controller_s"], abs=1e-9)
