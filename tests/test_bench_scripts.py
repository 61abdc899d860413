"""Every benchmark script runs the way its docstring says, as a script from the repository root
(``python bench/NAME.py``): here with ``--help``, which must print its usage and exit 0. A bench
script named like a package (``bench/spidp.py``) once shadowed ``spidp`` for all of them. The
SPI-DP iteration bench, bench/gpu.sh (with the planner bench inside), the fidelity and the
refusals benchmarks also run their smoke settings, and the figures they print hold (a bench that
is never run rots)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.relative_to(ROOT) for p in (ROOT / "bench").rglob("*.py") if p.name != "__init__.py"
                 and "data" not in p.parts)


def test_the_bench_folder_has_scripts():
    assert {"bench/parse.py", "bench/planner.py", "bench/cli.py"} <= {str(p) for p in SCRIPTS}


@pytest.mark.parametrize("script", SCRIPTS, ids=str)
def test_bench_script_help(script: Path) -> None:
    run = subprocess.run([sys.executable, str(script), "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("usage: "), run.stdout[:200]
    assert "is a script" not in run.stderr


def test_safety_programs_quick() -> None:
    """bench/safety_programs.py --quick runs one program through spidp's check and the reference
    judge and prints its JSON line (the full run is the bench's job)."""
    run = subprocess.run([sys.executable, "bench/safety_programs.py", "--quick"], cwd=ROOT, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    case = out["cases"]["cnc_ik_nearest_collide"]
    assert out["programs"] == 1 and case["reference"] == "collides"
    assert case["spidp"] in ("certified", "refused", "not_certified") and out["crashes"] == 0


def test_spidp_iteration_smoke() -> None:
    """One outer iteration and one shipped example with its own config at one optimizer iteration."""
    run = subprocess.run([sys.executable, "bench/spidp_iteration.py", "--smoke"], cwd=ROOT, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["outer_iteration_s"] > 0 and out["planned_motions"] > 0
    assert list(out["examples"]) == ["peg_in_hole"] and out["examples"]["peg_in_hole"]["objective_after"] > 0


def test_gpu_script_on_cpu(tmp_path) -> None:
    """bench/gpu.sh end to end on the CPU with this interpreter (no virtual environment, no
    installs) and its smallest settings: one JSON file with the planner's and the SPI-DP
    iteration's figures per batch size."""
    out = tmp_path / "gpu.json"
    env = dict(os.environ, DEVICE="cpu", QUICK="1", SPIDP_GPU_PYTHON=sys.executable)
    run = subprocess.run(["bash", "bench/gpu.sh", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600,
                         env=env)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(out.read_text())
    assert list(report["results"]) == ["cpu"] and report["gpu"] is None
    planner = report["results"]["cpu"]["planner"]
    assert planner["device"] == "cpu" and planner["success_rate"] == 1.0 and set(planner["batch_fwd_bwd_ms"]) == {"1", "2"}
    iteration = report["results"]["cpu"]["spidp_iteration"]
    assert set(iteration) == {"1", "2"} and iteration["2"]["batch"] == 2 and iteration["2"]["outer_iteration_s"] > 0


# ---------------------------------------------------------------- smoke modes (seconds each)
def smoke(script: str) -> dict:
    """``python SCRIPT --smoke`` from the repository root: its final JSON line."""
    done = subprocess.run([sys.executable, script, "--smoke"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_fidelity_smoke_predicts_what_both_judges_execute() -> None:
    out = smoke("bench/fidelity.py")
    assert out["programs"] == 1 and out["judges"] == ["kinematic", "mujoco"]
    for judge in ("kinematic", "mujoco"):
        worst = out["worst"][judge]
        assert worst["programs_within_target"] == 1 and worst["motions_within_10pct"] == worst["motions"] == 3
        assert abs(worst["program_error"]) < 1e-6          # to the control cycle
        assert out["per_program"]["smoke"][judge]["success"] == 1


def test_refusals_smoke_refuses_nothing() -> None:
    out = smoke("bench/refusals.py")
    assert out["programs"] == 1 and out["clear_as_given"] == 1 and out["runs"] == 1
    assert out["refusals"] == 0 and out["other_errors"] == []
