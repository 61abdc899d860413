"""Every benchmark script runs the way its docstring says, as a script from the repository root
(``python bench/NAME.py``): here with ``--help``, which must print its usage and exit 0. A bench
script named like a package (``bench/spidp.py``) once shadowed ``spidp`` for all of them. Every
bench also runs for real here (a bench that is never run rots), on its smoke settings
(``--smoke``, seconds), and the figures it prints hold: the SPI-DP iteration, fidelity, refusals,
parse, CLI, robot, SDF, safety, MuJoCo executor, scale (Ray), tuning and compare-commits benches;
the three that read UR's description data (export_ur_meshes, fit_ur_spheres, sphere_coverage)
where that data is here (``$SPIDP_UR_DESCRIPTION`` or ../shared/data, skipped elsewhere); the
safety programs' (``--quick``) and bench/gpu.sh with the planner bench inside (on the CPU). The
experiments (bench/experiments/) have their reduced runs in tests/test_experiment_*.py and
tests/test_train.py."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow     # every bench script in a subprocess (help and smoke modes)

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


def test_parse_smoke_re_emits_every_line() -> None:
    out = smoke("bench/parse.py")
    assert out["lines"] == 200 and out["parse_s"] > 0 and out["emit_s"] > 0 and out["lines_per_s"] > 0


def test_cli_smoke_times_every_command_without_heavy_imports() -> None:
    out = smoke("bench/cli.py")
    assert set(out["commands"]) == {"version", "help", "list_plugins", "list_params", "iterations_0"}
    assert all(c["median_s"] > 0 and c["cpu_median_s"] > 0 for c in out["commands"].values()) and out["bytecode"]
    assert out["heavy_imports"] == []          # issue 9: no torch or trimesh for these commands


def test_robot_smoke_times_kinematics_and_converges_ik() -> None:
    out = smoke("bench/robot.py")
    assert all(out[f"{k}_ms_b32"] > 0 for k in ("fk", "pk_fk", "tcp_jacobian", "sphere_jacobian"))
    assert "fk_ms_b512" not in out and out["ik_ms_20_targets"] > 0 and out["closed_form_ik_ms_b512"] > 0
    assert out["ik_rate_random_seed_plus4"] >= out["ik_rate_random_seed"] and out["ik_rate_random_seed_plus4"] >= 0.95


def test_sdf_smoke_is_accurate_to_a_grid_cell() -> None:
    out = smoke("bench/sdf.py")
    assert out["resolution"] == 0.05 and set(out["accuracy"]) == {"trilinear", "gradmean26"}
    for acc in out["accuracy"].values():
        assert acc["n_points"] == 2000 and acc["dist_err_max_mm"] < 1000 * out["resolution"]
    assert len(out["speed"]) == 4 and all(v["forward_ms"] > 0 and v["forward_backward_ms"] > 0
                                          for v in out["speed"].values())
    assert out["checker"]["check_8_configs_4_lines_s_median"] > 0
    assert out["build"]["table_cupboard"]["build_s"] > 0 and out["build"]["table_cupboard"]["cache_hit_ms"] > 0


def test_safety_smoke_certifies_nothing_that_collides() -> None:
    out = smoke("bench/safety.py")
    assert out["problems"] == 5 and all(k["n"] == 1 for k in out["by_kind"].values()) and len(out["by_kind"]) == 5
    assert out["false_free"] == 0 and out["success_rate"] == 1.0
    assert out["median_certify_ms"] > 0 and out["examples_motions"] > 0 and out["examples_median_certify_ms"] > 0
    assert out["pairs"] > 0 and out["above_fcl"] == 0 and out["missed_collisions"] == 0
    assert out["exact_gap_mm_max"] <= 1.0       # issue 15's target


def test_mujoco_executor_smoke_finds_the_holes_and_places_the_cup() -> None:
    out = smoke("bench/mujoco_executor.py")
    assert out["seeds"] == 1 and out["found"] == [3] and out["success"] == [True]
    assert out["wall_per_simulated_s"] > 0 and out["model_build_s"] > 0 and out["raw_step_ms_per_simulated_s"] > 0
    assert out["tracking_mm"] < 1.0 and abs(out["press_force_n"] - 15.0) < 2.0
    (placing,) = out["placing"]
    assert placing["object"] == "cup" and placing["success"] and placing["placing_error_mm"] < 5.0


def test_scale_smoke_gives_the_serial_results_on_ray() -> None:
    out = smoke("bench/scale.py")
    assert out["programs"] == ["bench/data/scale/smoke_30.script", "bench/data/scale/smoke_34.script"]
    assert out["same_results"] and out["iterations"] == 2
    for runs in out["runs"].values():
        assert runs[0]["failed"] == [] and all(o is not None for o in runs[0]["objectives"])
    assert out["runs"]["2"][0]["workers_seen"] == 2
    assert out["serial_wall_s"] > 0 and out["ray_start_stop_s"] > 0 and math.isfinite(out["speedup"])
    assert out["plain_processes_wall_s"] > 0


def test_tuning_smoke_sweeps_tunes_and_holds_out() -> None:
    out = smoke("bench/tuning.py")
    assert out["iterations"] == 1 and out["jobs"] == 1 and out["trials"] == 1
    assert [r["setting"] for r in out["sweeps"]] == ["defaults", "lr=0.02"]
    for row in out["sweeps"]:
        (job,) = row["programs"]
        assert job["program"] == "examples/peg_in_hole.script" and job["exit_code"] == 0 and job["collision_free"]
        assert job["objective_after"] < job["objective_before"]
    assert len(out["tune"]["rungs"]) == 1 and math.isfinite(out["tune"]["best"]["score"])
    held = out["tune"]["holdout"]["settings"]
    assert len(held) == 2 and all(s["programs"][0]["exit_code"] == 0 for s in held)
    assert held[0]["programs"][0]["program"].endswith("peg_in_hole_shifted.script")


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="not a git checkout: no commit to compare against")
def test_compare_commits_smoke_compares_head_with_this_tree() -> None:
    out = smoke("bench/compare_commits.py")
    assert out["smoke"] and out["rounds"] == 1 and out["head"].split("+")[0] == out["base"]
    assert set(out["figures"]) == {"median_forward_ms", "fwd_bwd_implicit_ms", "fwd_bwd_unrolled_ms", "peak_rss_mb",
                                   "success_rate", "median_iterations", "outer_iteration_s", "iteration_forward_s",
                                   "iteration_backward_s"}
    for name, fig in out["figures"].items():
        assert fig["base"] > 0 and fig["head"] > 0 and math.isfinite(fig["ratio"]), name
    assert out["figures"]["success_rate"]["base"] == out["figures"]["success_rate"]["head"] == 1.0
    _assert_paired(out["paired"])


def _assert_paired(paired: dict) -> None:
    """Both workers planned the smoke's problem, forward and implicit fwd+bwd, taking turns."""
    assert set(paired) == {"forward_ms", "fwd_bwd_implicit_ms"}
    for name, fig in paired.items():
        assert fig["pairs"] == 1 and fig["base"] > 0 and fig["head"] > 0, name
        assert 0 < fig["median_ratio"] < 100 and 0 < fig["sum_ratio"] < 100, name



def _in_clone(commit: str) -> bool:
    return subprocess.run(["git", "cat-file", "-e", f"{commit}^{{commit}}"], cwd=ROOT, capture_output=True).returncode == 0


@pytest.mark.skipif(not _in_clone("2ad86fe"), reason="2ad86fe is not in this clone (shallow): nothing to run against")
def test_this_trees_iteration_bench_runs_on_the_issue_base() -> None:
    # compare_commits times this tree's bench/spidp_iteration.py and bench/paired_worker.py against
    # the base's package: they must keep running there (one once imported a module the base lacks)
    done = subprocess.run([sys.executable, "bench/compare_commits.py", "--smoke", "--base", "2ad86fe", "--no-planner",
                           "--paired", "1"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["base"].startswith("2ad86fe") and set(out["figures"]) == {"outer_iteration_s", "iteration_forward_s",
                                                                         "iteration_backward_s"}
    assert all(fig["base"] > 0 and fig["head"] > 0 for fig in out["figures"].values())
    _assert_paired(out["paired"])


# UR's description data: development data, not in the repository (bench/sphere_coverage.py default_data_dir)
UR_DATA = Path(os.environ.get("SPIDP_UR_DESCRIPTION") or ROOT.parent / "shared" / "data" / "ur_description")
needs_ur_data = pytest.mark.skipif(not (UR_DATA / "config").is_dir() or not (UR_DATA / "meshes").is_dir(),
                                   reason=f"UR description data not found at {UR_DATA} (set SPIDP_UR_DESCRIPTION)")
LINKS = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")


@needs_ur_data
def test_export_ur_meshes_smoke_writes_every_link() -> None:
    (row,) = smoke("bench/export_ur_meshes.py")["models"]
    assert row["model"] == "ur5e" and row["stand_in"] is None
    assert set(row["faces"]) == set(LINKS) and all(n > 0 for n in row["faces"].values())


@needs_ur_data
def test_fit_ur_spheres_smoke_fits_spheres_that_provably_cover() -> None:
    out = smoke("bench/fit_ur_spheres.py")
    fit = out["models"]["ur5e"]
    assert out["samples"] == 600 and fit["fk_vs_dh_m"] < 1e-9 and fit["ros_frames_vs_spidp"] < 1e-8
    assert fit["total_spheres"] == 57 and set(fit["links"]) == set(LINKS)
    assert fit["surface_proven_covered"] and fit["max_outside_mm"] == 0.0 and fit["max_bloat_mm"] > 0


@needs_ur_data
def test_sphere_coverage_smoke_the_shipped_spheres_cover() -> None:
    cov = smoke("bench/sphere_coverage.py")["models"]["ur5e"]
    assert set(cov["links"]) == set(LINKS) and cov["frame_error"] < 1e-8
    assert cov["surface_proven_covered"] and cov["max_outside_mm"] == 0.0 and cov["max_bloat_mm"] > 0


def test_reference_controller_judges_one_program_from_the_command_line() -> None:
    """bench/reference_controller.py PROG CONFIG (its judge runs in the safety programs' test too)."""
    data = "bench/data/safety_programs"
    run = subprocess.run([sys.executable, "bench/reference_controller.py", f"{data}/cnc_ik_nearest_collide.script",
                          f"{data}/cnc.toml"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["verdict"] == "collides" and out["clearance_mm"] < 0 and out["motion_starts"] == 4 and out["seconds"] > 0
