"""A reduced run of bench/experiments/cupboard.py (experiments 1 and 2 of the paper, issue 5):
a few seeded trials through the transpiler and the executor, asserting the direction of each
effect, not the paper's numbers."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "experiments" / "cupboard.py"
ITERATIONS = 6      # as the full run
WAYPOINTS = 24


@pytest.fixture(scope="module")
def cb():
    spec = importlib.util.spec_from_file_location("cupboard_experiment", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_demonstrations_are_shipped_reproducible_and_one_collides(cb):
    index = json.loads((cb.DATA / "index.json").read_text())
    assert len(index) == len(cb.OBJECTS) * len(cb.TARGETS) * cb.N_DEMOS
    for obj in cb.OBJECTS:
        for t in range(len(cb.TARGETS)):
            # the deliberately colliding demonstration does collide (exact checker on its IK)
            assert not index[cb.demo_path(obj, t, cb.COLLIDING_DEMO).name]["collision_free"]
    # most demonstrations are collision-free
    assert sum(v["collision_free"] for v in index.values()) >= 0.8 * len(index)
    # the CSV is what the seeded generator writes (to the 5 decimals of the file)
    ps = cb.poses_for("cup", 2)
    rng = np.random.default_rng(10_000 + 100 * 2 + 3)
    demo = cb.synth_demo(ps["pre_grasp"], ps["pre_place"], rng, False)
    shipped = np.loadtxt(cb.demo_path("cup", 2, 3), delimiter=",", skiprows=1)
    assert np.allclose(demo, shipped, atol=1e-5)
    # human-like: starts near the lift pose, ends near the pre-place pose, no jumps, noisy (not a line)
    assert np.linalg.norm(shipped[0, :3] - np.asarray(ps["pre_grasp"][:3])) < 0.02
    assert np.linalg.norm(shipped[-1, :3] - np.asarray(ps["pre_place"][:3])) < 0.02
    steps = np.linalg.norm(np.diff(shipped[:, :3], axis=0), axis=1)
    assert steps.max() < 0.12
    line = np.linspace(shipped[0, :3], shipped[-1, :3], 200)
    assert cb.polyline_distance(shipped[:, :3], line).max() > 0.02


def test_top_down_tool_cannot_reach_into_a_compartment(cb):
    """The reason for the L-shaped tool: with the TCP at the flange, pointing down, the wrist
    collides with the shelf above at a target of experiment 1 (exact checker)."""
    import torch
    from spidp.planner.checker import check_trajectory
    from spidp.planner.lie import vec_to_pose
    from spidp.planner.robot import Attachment, Robot
    from spidp.planner.scene import load_scene

    scene = load_scene(str(cb.SCENE))
    x, y, top = cb.TARGETS[0]
    pose = vec_to_pose(torch.tensor([x, y, top + 0.105, 0.0, math.pi, 0.0], dtype=torch.float64))
    home = torch.tensor(cb.HOME, dtype=torch.float64)
    cup = Attachment.from_spheres("cup", [[0, 0, z] for z in (0.04, 0.05, 0.06)], [0.04] * 3)  # executor's cup
    for robot, free in ((Robot.ur5(elbow_limit=math.pi), False),
                        (Robot.ur5(elbow_limit=math.pi).with_tcp(vec_to_pose(torch.tensor(cb.TCP, dtype=torch.float64))),
                         True)):
        q, ok = robot.inverse_kinematics(pose[None], home[None])
        assert bool(ok[0])
        res = check_trajectory(robot, scene, q, attachment=cup)
        assert res.collision_free == free


def test_experiment1_reduced(cb):
    rows = cb.experiment1(1, 0, ITERATIONS, WAYPOINTS, log=lambda *_: None)
    # plus the deliberately colliding demonstration of target 1
    rows.append(cb.run_trial_tmp("cup", 1, cb.COLLIDING_DEMO, 7, False, ITERATIONS, WAYPOINTS))
    for r in rows:
        assert r["rc"] == 0, r.get("error")
        assert r["collision_free"] and r["success"]
        assert r["target_error_mm"] < 3.0          # the object rests where the program puts it
    # the planner leaves a demonstration that runs through the cupboard wall (and still plans a
    # collision-free carry, checked above), but stays near collision-free ones
    assert rows[-1]["planned_rms_mm"] > 2 * max(r["planned_rms_mm"] for r in rows[:-1])
    assert max(r["planned_rms_mm"] for r in rows[:-1]) < 100.0


def test_experiment2_reduced(cb):
    pairs = cb.experiment2(2, 0, ITERATIONS, WAYPOINTS, log=lambda *_: None)
    for p in pairs:
        for r in p.values():
            assert r["rc"] == 0, r.get("error")
            assert r["collision_free"] and r["success"]
            assert r["target_error_mm"] < 3.0
        # the freed pre-place pose moves toward the target: the placing motion gets shorter
        assert p["after"]["placing_length_m"] < p["before"]["placing_length_m"] - 0.01
    s = cb.summarize([], pairs)["exp2"]
    assert s["placing_shortening_cm"] > 1.0
    assert s["cycle_time_after_s"] <= s["cycle_time_before_s"]
