"""A reduced run of bench/experiments/cupboard.py (experiments 1 and 2 of the paper): a few
seeded trials through the public API and both executors, asserting the direction of each
effect, not the paper's numbers; and the same trials as Ray tasks give the same rows."""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow     # reduced runs of the cupboard experiments, in process and on Ray

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "experiments" / "cupboard.py"
ITERATIONS = 6      # as the full run
WAYPOINTS = 24


@pytest.fixture(scope="module")
def cb():
    spec = importlib.util.spec_from_file_location("cupboard_experiment", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod            # as an import would: Ray pickles its functions by value from here
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def exp1_specs(cb):
    # the first trial of experiment 1, plus the deliberately colliding demonstration of target 1
    return [cb.spec("cup", 0, 0, 0, False, ITERATIONS, WAYPOINTS),
            cb.spec("cup", 1, cb.COLLIDING_DEMO, 7, False, ITERATIONS, WAYPOINTS)]


@pytest.fixture(scope="module")
def exp1_rows(cb, exp1_specs):
    return cb.run_all(exp1_specs, log=lambda *_: None)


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
    from spidp.planner.attachments import Attachment
    from spidp.planner.robot import Robot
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


def test_experiment1_reduced(cb, exp1_rows):
    for r in exp1_rows:
        assert r["rc"] == 0, r.get("error")
        assert r["via_points"] >= 1                  # the executed carry follows the plan through via-points
        for x in cb.EXECUTORS:
            m = r[x]
            assert m["collision_free"] and m["success"], (x, m.get("contact"))
            # the cup stands where the program put it, off by where it stood when grasped (0.5 mm std.)
            assert 0.0 < m["lateral_error_mm"] < 3.0 and m["target_error_mm"] < 3.0
    # both judges drew the same standing position: the kinematic error is exactly that offset
    first = exp1_rows[0]
    assert first["kinematic"]["lateral_error_mm"] == pytest.approx(first["kinematic"]["target_error_mm"], abs=0.01)
    # the planner leaves a demonstration that runs through the cupboard wall (and still plans a
    # collision-free carry, checked above), but stays near a collision-free one, and so does the
    # executed carry
    assert exp1_rows[1]["planned_rms_mm"] > 2 * exp1_rows[0]["planned_rms_mm"]
    assert exp1_rows[0]["planned_rms_mm"] < 100.0
    assert exp1_rows[0]["kinematic"]["adherence_mm"] < 20.0


def _leaves(row: dict, prefix: str = ""):
    for k, v in row.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def test_trials_as_ray_tasks_give_the_serial_rows(cb, exp1_specs, exp1_rows):
    """The same rows, every number exactly (a trial depends on its spec and nothing else: see
    tests/test_determinism.py for what once made two serial runs differ)."""
    pytest.importorskip("ray")
    parallel = cb.run_all(exp1_specs, jobs=2, log=lambda *_: None)
    assert len(parallel) == len(exp1_rows)
    for got, want in zip(parallel, exp1_rows):
        a, b = dict(_leaves(got)), dict(_leaves(want))
        a.pop("optimize_s"), b.pop("optimize_s")                  # wall time
        assert a == b


def test_experiment2_reduced(cb):
    specs = cb.specs_for("2", 1, 0, ITERATIONS, WAYPOINTS)
    pairs = cb.pairs_of(cb.run_all(specs, log=lambda *_: None))
    for p in pairs:
        for r in p.values():
            assert r["rc"] == 0, r.get("error")
            for x in cb.EXECUTORS:
                assert r[x]["collision_free"] and r[x]["success"], (x, r[x].get("contact"))
                assert r[x]["target_error_mm"] < 3.0
        # the freed pre-place pose moves toward the target: the placing motion gets shorter
        for x in cb.EXECUTORS:
            assert p["after"][x]["placing_length_m"] < p["before"][x]["placing_length_m"] - 0.01
        # the kinematic judge places at the Place speed over the whole placing motion, so its
        # time follows its length (0.05 m/s: 20 s per metre, plus ramps and the settling)
        k = p["before"]["kinematic"]
        assert k["placing_s"] == pytest.approx(k["placing_length_m"] / cb.PLACE_SPEED, abs=0.3)
    s = cb.summarize([], pairs)["exp2"]
    assert s["kinematic"]["placing_shortening_cm"] > 1.0
    # Slow placing makes the cycle time follow the placing length: shorter placing, faster cycle.
    # (The shadow's duration of the planned carry leaves out what its via-point blends cost, so
    # the carry alone is slower after; the placing time saved outweighs that. Not asserted for
    # MuJoCo: its approach to the placing pose still runs at the interpreter's 0.25 m/s, so the
    # placing time saved is smaller than the carry's extra time there.)
    assert s["kinematic"]["cycle_time_after_s"] < s["kinematic"]["cycle_time_before_s"]
