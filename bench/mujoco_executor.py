"""Speed and contact figures of the MuJoCo judge (spidp.executor.mujoco; issue 11, parts 1, 5).

1. The engine-block program bench/experiments/data/engine_block.spi (peg tip 10 cm below the
   flange, as its config) on examples/scenes/engine_block.toml with the MuJoCo world and, for
   comparison, the kinematic world (spidp.executor.execute), for ``--seeds`` seeds (the block
   offset by up to +-4 mm per seed): wall time, simulated time, holes found, search durations;
   the free-motion tracking error; the peg pressing 15 N on the flat top; the raw physics cost
   (mj_step per simulated second, the arm holding still above the block); the model build.
2. Pick and place into the cupboard (the programs of bench/experiments/cupboard.py with a
   straight, unplanned carry; the object standing on the table at its PICK position): cup and
   wine glass to the 4 targets, seed = target index: success, placing error (where the object's
   rim centre ends up against where it should rest) and the placing force's peak.

Prints the figures and ends with one JSON line. ``--smoke`` (the test suite's run, seconds): one
seed, 500 raw steps, one model build, the cup to target 0 only.

    .venv-test/bin/python bench/mujoco_executor.py [--seeds N] [--smoke]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from spidp.executor import ExecutorConfig, execute, run_program
from spidp.executor.backend import SearchCommand
from spidp.executor.mujoco import MujocoWorld, execute_mujoco
from spidp.planner.robot import ELBOW_LIMIT, Robot
from spidp.planner.scene import load_scene
from spidp.plugins.manager import frontend_for

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench" / "experiments"))
import cupboard  # noqa: E402  (the experiment's poses, program and tool)
PROGRAM = ROOT / "bench" / "experiments" / "data" / "engine_block.spi"
SCENE = ROOT / "examples" / "scenes" / "engine_block.toml"


def place_into_cupboard(objects: tuple[str, ...], targets: int) -> list[dict]:
    from spidp.planner.lie import vec_to_pose
    robot = Robot.ur5(elbow_limit=ELBOW_LIMIT).with_tcp(vec_to_pose(torch.tensor(cupboard.TCP, dtype=torch.float64)))
    scene = load_scene(cupboard.SCENE)
    out = []
    for obj in objects:
        for t in range(targets):
            ps = cupboard.poses_for(obj, t)
            text = cupboard.PROGRAM.format(
                object=obj, target=t, tcp=cupboard.fmt(cupboard.TCP), pre_grasp=cupboard.fmt(ps["pre_grasp"]),
                grasp=cupboard.fmt(ps["grasp"]), pre_place=cupboard.fmt(ps["pre_place"]), pre_place_note="",
                place=cupboard.fmt(ps["place"]), retreat=cupboard.fmt(ps["retreat"]), demo="demo.csv", waypoints=16,
                force=cupboard.PLACE_FORCE, speed=cupboard.PLACE_SPEED)
            text = text.replace(', demonstration="demo.csv", waypoints=16', ", planned=false")
            prog = frontend_for("cupboard.spi").parse(text, "cupboard.spi")
            task = dict(scene.meta.get("task", {}), object=obj, object_position=[*cupboard.PICK, 0.0])
            q0 = tuple(cupboard.start_joints(ps["pre_grasp"]))
            t0 = time.perf_counter()
            ex = execute_mujoco(prog, scene, task, seed=t, robot=robot, start_q=q0)
            wall = time.perf_counter() - t0
            place = [i for i, s in enumerate(ex.statements) if s.name == "Place"][0]
            final = ex.world.object_final
            row = {"object": obj, "target": t, "success": ex.success, "wall_s": round(wall, 3),
                   "placing_error_mm": round(float(np.linalg.norm(final[:3, 3] - np.asarray(ps["rest"]))) * 1000, 3),
                   "peak_force_n": round(float(ex.force[ex.statement == place, 2].max()), 2)}
            out.append(row)
            print(f"{obj} -> target {t}: success {row['success']}, placing error {row['placing_error_mm']:.2f} mm, "
                  f"peak placing force {row['peak_force_n']:.1f} N ({cupboard.PLACE_FORCE:g} N commanded at {cupboard.PLACE_SPEED:g} m/s), {wall:.2f} s wall")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=None, help="engine-block runs (default 5, smoke 1)")
    ap.add_argument("--smoke", action="store_true", help="one seed, 500 raw steps, one build, one placing (seconds)")
    args = ap.parse_args()
    seeds = args.seeds or (1 if args.smoke else 5)
    steps, builds = (500, 1) if args.smoke else (5000, 3)
    objects, targets = (("cup",), 1) if args.smoke else (("cup", "wine_glass"), len(cupboard.TARGETS))
    prog = frontend_for(str(PROGRAM)).parse(PROGRAM.read_text(), str(PROGRAM))
    tcp = torch.eye(4, dtype=torch.float64)
    tcp[2, 3] = 0.10
    robot = Robot.ur5(elbow_limit=ELBOW_LIMIT).with_tcp(tcp)
    scene = load_scene(SCENE)
    cfg = ExecutorConfig(stop_on_failure=False)
    execute_mujoco(prog, scene, None, seed=0, robot=robot, config=cfg)      # warm up (imports, mesh check)
    rows = []
    for seed in range(seeds):
        t0 = time.perf_counter()
        mx = execute_mujoco(prog, scene, None, seed=seed, robot=robot, config=cfg)
        t1 = time.perf_counter()
        kx = execute(prog, scene, None, seed=seed, robot=robot, config=cfg)
        t2 = time.perf_counter()
        searches = [s for s in mx.statements if s.name == "SpiralSearch"]
        rows.append({"seed": seed, "mujoco_s": t1 - t0, "kinematic_s": t2 - t1, "simulated_s": mx.cycle_time,
                     "success": mx.success, "found": sum(s.success for s in searches),
                     "search_s": [round(s.duration, 3) for s in searches]})
        r = rows[-1]
        print(f"seed {seed}: MuJoCo {r['mujoco_s']:.2f} s wall for {r['simulated_s']:.2f} s simulated "
              f"({r['mujoco_s'] / r['simulated_s']:.3f} s/s), kinematic {r['kinematic_s']:.2f} s; "
              f"holes found {r['found']}/3, searches {r['search_s']} s, success {r['success']}")
    q_above = (2.9696, -1.8938, 2.1777, -1.8547, -1.5708, 1.3988)   # peg over hole_10mm, 78 mm up
    # free-motion tracking: actual TCP against the TCP of the commanded joints, per control cycle
    backend = MujocoWorld(robot, (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0), scene, dict(scene.meta["task"]), 0)
    ex, interp = run_program(prog, backend, robot, (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0),
                             dict(scene.meta["task"]), scene, cfg)
    err = 0.0
    with torch.no_grad():
        for mo in interp.motions:
            if mo.kind in ("joint", "linear", "via") and len(mo.q):
                k = np.searchsorted(ex.t, mo.start + 0.5 * backend.dt) + np.arange(len(mo.q))
                cmd = robot.tcp_pose(torch.as_tensor(mo.q)).numpy()[:, :3, 3]
                err = max(err, float(np.linalg.norm(ex.tcp[k, :3] - cmd, axis=1).max()))
    print(f"free-motion tracking: actual TCP within {err * 1000:.2f} mm of the commanded one (seed 0)")
    # contact: the peg pressing 15 N on the block's flat top (a search whose 0.5 mm pattern misses)
    task = dict(scene.meta["task"], position_uncertainty=0.0, hole_sigma=0.0, friction_sigma=0.0)
    pose = robot.tcp_pose(torch.tensor(q_above, dtype=torch.float64)).numpy()
    pose[:3, 3] = [0.40, 0.0, 0.122]
    q_flat, _ = robot.inverse_kinematics(torch.as_tensor(pose), torch.tensor(q_above, dtype=torch.float64))
    press = MujocoWorld(robot, q_flat.numpy(), scene, task, seed=0)
    press.spiral_search(SearchCommand((0.0005, 0.0005), pitch=0.0005, force=15.0, speed=0.01), 0)
    d = press.d
    depth = max([-float(d.contact.dist[i]) for i in range(d.ncon)] or [0.0])
    pressed = press.samples().force[:, 2]
    print(f"peg pressing 15 N on the flat top: {pressed[-1]:.2f} N measured at the end, impact peak {pressed.max():.1f} N "
          f"(descent at 10 mm/s), penetration {depth * 1000:.3f} mm")
    # raw physics: the model stepped with the arm holding still (no Python controller)
    q0 = q_above
    w = MujocoWorld(robot, q0, scene, dict(scene.meta["task"]), seed=0)
    import mujoco
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(w.m, w.d)
    raw = (time.perf_counter() - t0) / (steps * w.m.opt.timestep)
    t0 = time.perf_counter()
    for _ in range(builds):
        MujocoWorld(robot, q0, scene, dict(scene.meta["task"]), seed=1)
    build = (time.perf_counter() - t0) / builds
    placing = place_into_cupboard(objects, targets)
    med = {k: statistics.median(r[k] for r in rows) for k in ("mujoco_s", "kinematic_s", "simulated_s")}
    per_sim = statistics.median(r["mujoco_s"] / r["simulated_s"] for r in rows)
    holes = [h["name"] for h in scene.meta["task"]["hole"]]
    per_hole = {h: round(statistics.mean(r["search_s"][i] for r in rows), 3) for i, h in enumerate(holes)}
    print("mean search s per hole: " + ", ".join(f"{h} {v:.2f}" for h, v in per_hole.items()))
    print(f"median over {len(rows)} seeds: MuJoCo {med['mujoco_s']:.2f} s wall per run "
          f"({per_sim:.3f} s per simulated s, {med['simulated_s']:.2f} s simulated), kinematic "
          f"{med['kinematic_s']:.2f} s; model build {build:.3f} s; raw mj_step {raw * 1000:.1f} ms per simulated s "
          f"({w.m.ngeom} geoms)")
    print(json.dumps({"bench": "mujoco_executor", "seeds": len(rows), "mujoco_wall_s_median": round(med["mujoco_s"], 3),
                      "kinematic_wall_s_median": round(med["kinematic_s"], 3),
                      "simulated_s_median": round(med["simulated_s"], 3), "wall_per_simulated_s": round(per_sim, 4),
                      "model_build_s": round(build, 4), "tracking_mm": round(err * 1000, 3),
                      "press_force_n": round(float(pressed[-1]), 3), "press_peak_n": round(float(pressed.max()), 2),
                      "press_penetration_mm": round(depth * 1000, 4), "raw_step_ms_per_simulated_s": round(raw * 1000, 2),
                      "mean_search_s": per_hole, "placing": placing, "found": [r["found"] for r in rows], "success": [r["success"] for r in rows]}))


if __name__ == "__main__":
    main()
