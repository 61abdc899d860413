"""Experiments 1 and 2 of the paper in simulation: cup and wine-glass pick-and-place into the
two shelves of examples/scenes/table_cupboard.toml (issue 5).

Per trial the script writes a skill-pseudocode program (approach, grasp, depart, transfer,
place, release, depart) with the trial's target and demonstration, runs the transpiler on it
(``spidp.cli.main``: SPI-DP, the carry motion planned with DGPMP2-ND, the via-point block emitted),
parses the emitted program and runs it on the stochastic executor (``spidp.executor.execute``,
independent of the shadow skills). Everything measured comes from the executed recording.

Experiment 1 (cup): the carry (MoveArm, see below) planned with the demonstration objective +
  clearance; free: the carry speed. Measured: collision-free (the executor's exact checker), target accuracy
  (executed TCP at the end of Place vs the resting pose on the shelf), demonstration adherence
  (mean distance of the executed TCP path from the end of the lift to the end of the carry
  to the demonstration polyline); the planned path's RMS distance (the shadow's demonstration
  term from the transpiler's report) is reported next to it.
Experiment 2 (wine glass): the same program and demonstrations shape; "before" = as in
  experiment 1 (target pose fixed), "after" = the carry's target pose (pre_place) also free,
  weighted for cycle time. Measured: collision-free, placing-motion length (executed TCP path
  of the Place statement: the move from the carry's end to the pose above the target plus
  the descent), cycle time.

Geometry choice (see docs/results-cupboard.md): a top-down tool cannot place inside the
compartments (0.24 m high): wrist_2 hits the shelf above by 22-27 mm for the cup (exact
checker, IK at x 0.48..0.58). The tool is therefore an L-shaped gripper: ``set_tcp`` puts the
TCP 0.15 m in front of the flange with its z axis pointing down, so the flange points
horizontally into the cupboard and the object still hangs along TCP z, as the shipped
attachments (cup, wine_glass) model it. The gripper body itself has no spheres (invisible to the
checker).

The carry is ``MoveArm`` (joint space, planned by default), not ``Transfer``: for a tool-space
planned statement in skill pseudocode ``spidp/run.py`` (``planned_blocks``) thins the via-points
with ``include_goal=False``, so the executed program runs the last stretch (from the last
via-point, or from the start when all via-points are thinned away) as a straight TCP line that
nobody checked; on these targets that line crosses a singularity (executor: "IK failed"), and
the ``# via`` moves run at movej's default speed instead of the statement's ``v``.

    .venv/bin/python bench/experiments/cupboard.py [--trials N] [--quick] [--iterations N]
        [--seed-offset S] [--make-data] [--out docs/results-cupboard.md] [--json FILE]

Seeds: trial k (0-based) of an experiment uses optimizer and executor seed ``seed_offset + k``;
evaluation runs use ``--seed-offset 0``. Nothing was tuned (see the generated doc).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path


import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
_HERE = Path(__file__).resolve().parent
DATA = _HERE / "data" / "cupboard"
SCENE = ROOT / "examples" / "scenes" / "table_cupboard.toml"
DOC = ROOT / "docs" / "results-cupboard.md"

HOME = (1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
TOOL_LENGTH = 0.15                                            # m, flange -> TCP
TCP = (0.0, 0.0, TOOL_LENGTH, 2.221441, 0.0, -2.221441)       # TCP z = -flange x: points down when the flange points +x
DOWN = (0.0, math.pi, 0.0)                                    # TCP orientation (rotation vector), z down
OBJECTS = {"cup": 0.10, "wine_glass": 0.16}                   # object height below the TCP (executor model)
SHELF_TOPS = (0.28, 0.54)
TARGETS = [(0.55, -0.12, SHELF_TOPS[0]), (0.55, 0.12, SHELF_TOPS[0]),
           (0.55, -0.12, SHELF_TOPS[1]), (0.55, 0.12, SHELF_TOPS[1])]     # object centre x, y; shelf top z
PICK = (0.32, -0.45)                                          # the object stands on the table here
LIFT = 0.12                                                   # m above the grasp
FRONT_X = 0.36                                                # pre_place: in front of the cupboard (x 0.45)
ABOVE = 0.04                                                  # Place target above the resting pose
N_DEMOS = 10
COLLIDING_DEMO = 9                                            # demonstration index bowed through the cupboard wall

PROGRAM = """# Pick-and-place into a cupboard shelf (bench/experiments/cupboard.py), {object}, target {target}.
set_tcp(pose({tcp}))
pre_grasp = pose({pre_grasp})
grasp_pose = pose({grasp})
pre_place = pose({pre_place}){pre_place_note}
place_pose = pose({place})
retreat = pose({retreat})
carry_speed = 1.05                                          # spidp: free carry_speed bounds=[0.2, 3.14]

Approach(grasp_pose, v=0.05, a=0.5)
Grasp(0.08, force=30)
Depart(pre_grasp, v=0.1)
MoveArm(pre_place, v=carry_speed, demonstration="demo.csv", waypoints={waypoints})
Place(place_pose, force=8.0, speed=0.05)
Release()
Depart(retreat, v=0.1)
"""


def fmt(values) -> str:
    return ", ".join(f"{float(v):.4f}" for v in values)


def poses_for(obj: str, target_index: int) -> dict[str, tuple]:
    x, y, top = TARGETS[target_index]
    h = OBJECTS[obj]
    rest = (x, y, top + h)
    return {"pre_grasp": (PICK[0], PICK[1], h + LIFT) + DOWN, "grasp": (PICK[0], PICK[1], h) + DOWN,
            "pre_place": (FRONT_X, y, rest[2] + ABOVE) + DOWN, "place": (x, y, rest[2] + ABOVE) + DOWN,
            "retreat": (FRONT_X, y, rest[2] + ABOVE) + DOWN, "rest": rest}


# ------------------------------------------------------------------ demonstrations
def min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5


def synth_demo(p0, p1, rng: np.random.Generator, colliding: bool, n: int = 24) -> np.ndarray:
    """A human-like 6D TCP path: min-jerk timing, an upward and sideways bow, smoothed noise
    (a few mm, a few hundredths of a rad). ``colliding`` bows it into the cupboard's side wall."""
    p0, p1 = np.asarray(p0[:3]), np.asarray(p1[:3])
    s = min_jerk(np.linspace(0.0, 1.0, n))
    path = p0 + s[:, None] * (p1 - p0)
    bump = np.sin(np.pi * s)
    path[:, 2] += rng.uniform(0.04, 0.10) * bump
    path[:, 0] += (0.22 if colliding else rng.uniform(-0.05, 0.02)) * bump
    kernel = np.ones(5) / 5
    noise = rng.normal(0.0, 0.004, (n + 4, 3))
    smooth = np.stack([np.convolve(noise[:, k], kernel, mode="valid") for k in range(3)], -1)
    path += smooth * np.sin(np.pi * np.linspace(0, 1, n))[:, None] * 2
    rot = np.tile(np.asarray(DOWN), (n, 1))
    rot[:, :2] += np.stack([np.convolve(rng.normal(0, 0.02, n + 4), kernel, "valid") for _ in range(2)], -1)
    return np.concatenate([path, rot], -1)


def demo_path(obj: str, t: int, d: int) -> Path:
    return DATA / f"{obj}_t{t}_d{d}.csv"


def make_data() -> dict:
    """Write every demonstration CSV and an index with the exact checker's verdict on each
    (IK of the demo poses seeded along the path, the object's executor spheres)."""
    from spidp.planner.checker import check_trajectory
    from spidp.planner.lie import vec_to_pose
    from spidp.planner.robot import Attachment, Robot

    DATA.mkdir(parents=True, exist_ok=True)
    robot = Robot.ur5(elbow_limit=math.pi).with_tcp(vec_to_pose(torch.tensor(TCP, dtype=torch.float64)))
    from spidp.planner.scene import load_scene
    scene = load_scene(str(SCENE))
    index = {}
    for obj, h in OBJECTS.items():
        r = 0.04 if obj == "cup" else 0.035
        att = Attachment.from_spheres(obj, [[0, 0, z] for z in np.linspace(r, h - r, 3)], [r] * 3)
        for t in range(len(TARGETS)):
            ps = poses_for(obj, t)
            for d in range(N_DEMOS):
                rng = np.random.default_rng(10_000 + 100 * t + d + (0 if obj == "cup" else 50_000))
                demo = synth_demo(ps["pre_grasp"], ps["pre_place"], rng, d == COLLIDING_DEMO)
                path = demo_path(obj, t, d)
                lines = ["x,y,z,rx,ry,rz"] + [",".join(f"{v:.5f}" for v in row) for row in demo]
                path.write_text("\n".join(lines) + "\n")
                q = start_joints(robot, ps["pre_grasp"])
                qs = []
                for row in demo:
                    q, ok = robot.inverse_kinematics(vec_to_pose(torch.tensor(row, dtype=torch.float64))[None], q[None])
                    q = q[0]
                    qs.append(q)
                res = check_trajectory(robot, scene, torch.stack(qs), attachment=att)
                index[path.name] = {"object": obj, "target": t, "demo": d,
                                    "collision_free": bool(res.collision_free),
                                    "min_distance_m": round(float(res.min_distance), 4)}
    (DATA / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    return index


def start_joints(robot, pose) -> torch.Tensor:
    from spidp.planner.lie import vec_to_pose
    q, ok = robot.inverse_kinematics(vec_to_pose(torch.tensor(pose, dtype=torch.float64))[None],
                                     torch.tensor(HOME, dtype=torch.float64)[None])
    assert bool(ok[0]), "pre_grasp not reachable"
    return q[0]


# ------------------------------------------------------------------ one trial
_SCENE = None


def _scene():
    global _SCENE
    if _SCENE is None:
        from spidp.planner.scene import load_scene
        _SCENE = load_scene(str(SCENE))
    return _SCENE


def run_trial_tmp(*args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        return run_trial(*args, Path(tmp))


def polyline_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(-1)


def path_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=-1).sum()) if len(p) > 1 else 0.0


def run_trial(obj: str, t: int, d: int, seed: int, free_target: bool, iterations: int, waypoints: int,
              workdir: Path) -> dict:
    from spidp.app import cli
    from spidp.executor import execute
    from spidp.frontends import skillcode  # noqa: F401  (registered frontend)
    from spidp.planner.lie import vec_to_pose
    from spidp.planner.robot import Robot
    from spidp.plugins.manager import frontend_for
    from spidp.lang.source import SourceText

    ps = poses_for(obj, t)
    demo = np.loadtxt(demo_path(obj, t, d), delimiter=",", skiprows=1)
    note = "    # spidp: free pre_place bounds=±[0.12, 0.03, 0.03, 0, 0, 0]" if free_target else ""
    # the +x bound reaches 0.48: the pre-place pose may move into the compartment, toward the target
    text = PROGRAM.format(object=obj, target=t, tcp=fmt(TCP), pre_grasp=fmt(ps["pre_grasp"]), grasp=fmt(ps["grasp"]),
                          pre_place=fmt(ps["pre_place"]), pre_place_note=note, place=fmt(ps["place"]),
                          retreat=fmt(ps["retreat"]), waypoints=waypoints)
    prog = workdir / "trial.spi"
    prog.write_text(text)
    (workdir / "demo.csv").write_text(demo_path(obj, t, d).read_text())
    robot = Robot.ur5(elbow_limit=math.pi).with_tcp(vec_to_pose(torch.tensor(TCP, dtype=torch.float64)))
    q0 = start_joints(robot, ps["pre_grasp"])
    weights = {"cycle_time": 1.0 if free_target else 0.1, "success": 200.0, "demonstration": 0.0 if free_target else 10.0}
    cfg = workdir / "trial.toml"
    cfg.write_text(f'[scene]\nfile = "{SCENE}"\n\n[task]\nobject = "{obj}"\n\n[robot]\nstart = [{fmt(q0.tolist())}]\n\n'
                   "[objective]\n" + "".join(f"{k} = {v}\n" for k, v in weights.items()) +
                   f"\n[optimizer]\niterations = {iterations}\nseed = {seed}\n")
    out = workdir / "trial.optimized.spi"
    report = workdir / "report.json"
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stderr(err):
        rc = cli.main([str(prog), "--config", str(cfg), "-o", str(out), "--no-progress",
                       "--report", str(report)])
    wall = time.perf_counter() - t0
    row = {"object": obj, "target": t, "demo": d, "seed": seed, "free_target": free_target, "rc": rc,
           "optimize_s": wall}
    if rc != 0:
        row.update(collision_free=False, success=False, error=[l for l in err.getvalue().splitlines() if "error:" in l][:1])
        return row
    emitted = out.read_text()
    program = frontend_for(out, None).parse(SourceText.read(out).text, str(out))
    scene = _scene()
    task = dict(scene.meta.get("task", {}))
    task["object"] = obj
    if report.exists():
        rep = json.loads(report.read_text())
        term = rep["objective"]["terms_after"].get("demonstration")
        if term is not None and not free_target:
            row["planned_rms_mm"] = math.sqrt(max(float(term), 0.0)) * 1000
    ex = execute(program, scene, task, seed=seed, start_q=tuple(q0.tolist()))
    names = [s.name for s in ex.statements]
    idx = {n: i for i, n in reversed(list(enumerate(names)))}    # first occurrence
    stmt = ex.statement
    pos = ex.tcp[:, :3]
    row.update(collision_free=bool(ex.collision_free), success=bool(ex.success), cycle_time_s=ex.cycle_time,
               via_points=emitted.count("# via joints"))
    if "Place" in idx:
        place = pos[stmt == idx["Place"]]
        row["target_error_mm"] = float(np.linalg.norm(place[-1] - np.asarray(ps["rest"]))) * 1000
        row["placing_length_m"] = path_length(np.concatenate([pos[stmt == idx["Place"] - 1][-1:], place]))
    if "MoveArm" in idx and "Depart" in idx:
        lo = idx["Depart"]
        carry = pos[(stmt > lo) & (stmt <= idx["MoveArm"])]
        row["adherence_mm"] = float(polyline_distance(carry, demo[:, :3]).mean()) * 1000
        straight = np.linspace(pos[stmt == lo][-1], carry[-1], 50)
        row["straight_adherence_mm"] = float(polyline_distance(straight, demo[:, :3]).mean()) * 1000
    if "Depart" in idx and "Place" in idx:
        row["transfer_place_s"] = ex.statements[idx["Place"]].end - ex.statements[idx["Depart"]].end
    for name in ("pre_place", "carry_speed"):
        line = [l for l in emitted.splitlines() if l.startswith(name)]
        row[name] = line[0].split("#")[0].split("=", 1)[1].strip() if line else ""
    row["durations"] = {f"{s.name}@{s.line}": round(s.duration, 3) for s in ex.statements}
    return row


# ------------------------------------------------------------------ experiments
def trials(n: int, seed_offset: int):
    """Trial k: target k // N_DEMOS (0..3), demonstration k % N_DEMOS, seed seed_offset + k. With
    fewer than 40 trials, the targets are interleaved so every target is used."""
    order = [(k % len(TARGETS), (k // len(TARGETS)) % N_DEMOS) for k in range(len(TARGETS) * N_DEMOS)]
    return [(t, d, seed_offset + k) for k, (t, d) in enumerate(order[:n])]


def experiment1(n: int, seed_offset: int, iterations: int, waypoints: int, log=print) -> list[dict]:
    rows = []
    for t, d, seed in trials(n, seed_offset):
        with tempfile.TemporaryDirectory() as tmp:
            row = run_trial("cup", t, d, seed, False, iterations, waypoints, Path(tmp))
        rows.append(row)
        log(f"exp1 t{t} d{d} seed {seed}: " + short(row))
    return rows


def experiment2(n: int, seed_offset: int, iterations: int, waypoints: int, log=print) -> list[dict]:
    rows = []
    for t, d, seed in trials(n, seed_offset):
        pair = {}
        for free in (False, True):
            with tempfile.TemporaryDirectory() as tmp:
                pair["after" if free else "before"] = run_trial("wine_glass", t, d, seed, free, iterations, waypoints,
                                                                Path(tmp))
        rows.append(pair)
        log(f"exp2 t{t} d{d} seed {seed}: before " + short(pair["before"]) + " | after " + short(pair["after"]))
    return rows


def short(row: dict) -> str:
    keys = ("rc", "collision_free", "target_error_mm", "adherence_mm", "placing_length_m", "cycle_time_s", "optimize_s")
    return " ".join(f"{k}={row[k]:.4g}" if isinstance(row.get(k), float) else f"{k}={row.get(k)}" for k in keys)


def mean(xs):
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else float("nan")


def summarize(exp1: list[dict], exp2: list[dict]) -> dict:
    s = {}
    if exp1:
        ok = [r for r in exp1 if r["rc"] == 0]
        s["exp1"] = {"trials": len(exp1), "emitted": len(ok), "collision_free": sum(r["collision_free"] for r in exp1),
                     "success": sum(r["success"] for r in exp1),
                     "target_error_mm": mean([r.get("target_error_mm") for r in ok]),
                     "target_error_max_mm": max((r.get("target_error_mm", 0.0) for r in ok), default=float("nan")),
                     "adherence_mm": mean([r.get("adherence_mm") for r in ok]),
                     "planned_rms_mm": mean([r.get("planned_rms_mm") for r in ok]),
                     "via_points_mean": mean([float(r.get("via_points", 0)) for r in ok]),
                     "straight_adherence_mm": mean([r.get("straight_adherence_mm") for r in ok]),
                     "optimize_s_median": statistics.median([r["optimize_s"] for r in exp1])}
    if exp2:
        both = [p for p in exp2 if p["before"]["rc"] == 0 and p["after"]["rc"] == 0]
        short_cm = [100 * (p["before"]["placing_length_m"] - p["after"]["placing_length_m"]) for p in both]
        ct = [(p["before"]["cycle_time_s"] - p["after"]["cycle_time_s"]) / p["before"]["cycle_time_s"] for p in both]
        s["exp2"] = {"trials": len(exp2), "both_emitted": len(both),
                     "collision_free_before": sum(p["before"]["collision_free"] for p in exp2),
                     "collision_free_after": sum(p["after"]["collision_free"] for p in exp2),
                     "success_after": sum(p["after"]["success"] for p in exp2),
                     "placing_length_before_m": mean([p["before"]["placing_length_m"] for p in both]),
                     "placing_length_after_m": mean([p["after"]["placing_length_m"] for p in both]),
                     "placing_shortening_cm": mean(short_cm),
                     "cycle_time_before_s": mean([p["before"]["cycle_time_s"] for p in both]),
                     "cycle_time_after_s": mean([p["after"]["cycle_time_s"] for p in both]),
                     "cycle_time_reduction_pct": 100 * mean(ct),
                     "faster": sum(c > 0 for c in ct), "slower": sum(c < 0 for c in ct),
                     "target_error_after_mm": mean([p["after"].get("target_error_mm") for p in both]),
                     "optimize_s_median": statistics.median([p[k]["optimize_s"] for p in exp2 for k in p])}
    return s


def write_doc(path: Path, command: str, s: dict, exp1, exp2, args, wall: float, index: dict) -> None:
    colliding = sorted(k for k, v in index.items() if not v["collision_free"])
    L = ["# Results: cupboard pick-and-place (experiments 1 and 2, simulation)", "",
         "Generated by `bench/experiments/cupboard.py`; do not edit by hand. Command:", "",
         f"    {command}", "",
         f"{args.iterations} SPI-DP iterations per optimization, {args.waypoints} planner waypoints, seeds "
         f"{args.seed_offset}..{args.seed_offset + max(len(exp1), len(exp2)) - 1}. Nothing was tuned: the weights are "
         f"those of examples/pick_and_place.toml (demonstration 10, success 200) with cycle_time 0.1 for experiment 1 "
         f"and 1 for the freed target, 6 iterations to fit the time budget. While the script was written, seeds 0..3 "
         f"(part of this evaluation) were run to find measurement bugs and the Transfer issue below; no setting "
         f"was changed to improve a number. Wall time {wall:.0f} s on the shared, loaded 2-core machine.", "",
         "## Setup", "",
         "- Scene `examples/scenes/table_cupboard.toml`; the object stands on the table at "
         f"({PICK[0]}, {PICK[1]}); targets (object centre x, y; shelf top z): "
         + "; ".join(f"T{i} ({x}, {y}, {z})" for i, (x, y, z) in enumerate(TARGETS)) + ".",
         "- Program per trial: Approach(grasp), Grasp, Depart(lift), MoveArm(pre_place, demonstration) (the carry, "
         "planned), "
         "Place (movel to 4 cm above the resting pose, descend to contact), Release, Depart(out of the cupboard).",
         "- The transpiler (`spidp.cli.main`) optimizes and emits the via-point block; the emitted program is run on "
         "`spidp.executor.execute` (exact collision checks every control step of free-space motions).",
         "- Tool: an L-shaped gripper (`set_tcp` 0.15 m in front of the flange, TCP z down, flange horizontal). "
         "A top-down tool cannot reach into the 0.24 m compartments: the exact checker puts wrist_2 22-27 mm into "
         "the shelf above for the cup at every tried x in 0.48..0.58 (IK, home-seeded). The object hangs along "
         "TCP z as the shipped attachments model it; the gripper body has no collision spheres (limit).",
         f"- Demonstrations: {N_DEMOS} per target and object, synthesized (min-jerk timing, upward/sideways bow, "
         f"smoothed noise of a few mm and ~0.02 rad), in `bench/experiments/data/cupboard/`. Demonstration "
         f"{COLLIDING_DEMO} of each target bows into the cupboard wall; exact checker on the IK of the demos: "
         f"{len(colliding)} of {len(index)} demonstrations collide.",
         "- Via-points: `spidp.viapoints` drops every planned waypoint the straight joint move can skip "
         "collision-free, so where the straight joint move is clear the executed carry is that move and no "
         "longer follows the demonstration (the planned path does: see the planned RMS). Executed adherence "
         "therefore measures the emitted program, not the plan.",
         "- The carry is `MoveArm`, not `Transfer`: see the module docstring of the script (a `spidp/run.py` "
         "via-point issue for tool-space planned statements in skill pseudocode).",
         "- Trial k: target k mod 4, demonstration k div 4 (mod 10), seed = seed offset + k.", ""]
    if "exp1" in s:
        e = s["exp1"]
        L += ["## Experiment 1: cup, human demonstration", "",
              "Free: the carry speed (MoveArm `v`, rad/s); weights demonstration 10, success 200, cycle_time 0.1, clearance 1e4 (default).", "",
              "| measure | value | paper |", "|---|---|---|",
              f"| trials | {e['trials']} | 40 |",
              f"| emitted (transpiler exit 0) | {e['emitted']}/{e['trials']} | |",
              f"| collision-free executed (exact checker) | {e['collision_free']}/{e['trials']} | 40/40 |",
              f"| executed without failure | {e['success']}/{e['trials']} | |",
              f"| mean target error (TCP at end of Place vs resting pose) | {e['target_error_mm']:.2f} mm "
              f"(max {e['target_error_max_mm']:.2f}) | 0.6 mm |",
              f"| (the error is the contact penetration at 8 N, 8 N / 20 kN/m = 0.4 mm: Place moves linearly to the "
              f"commanded x, y and the executor's placing model has no lateral noise) | | |",
              f"| demonstration adherence, executed (mean TCP distance to demo, lift end to carry end) | "
              f"{e['adherence_mm']:.1f} mm | |",
              f"| demonstration adherence, planned (RMS, shadow term of the report) | {e['planned_rms_mm']:.1f} mm | |",
              f"| same measure for the straight line between the same end points | {e['straight_adherence_mm']:.1f} mm | |",
              f"| via-points emitted per carry (mean) | {e['via_points_mean']:.1f} | |",
              f"| median optimize wall time per trial | {e['optimize_s_median']:.1f} s | |", "",
              "Planned RMS above 0.3 m: the colliding demonstrations (demo 9); the plan leaves them. With no "
              "via-points emitted the executed carry is the straight joint move, whatever the demonstration.", ""]
    if "exp2" in s:
        e = s["exp2"]
        L += ["## Experiment 2: wine glass, the carry's target pose optimized", "",
              "Before: as experiment 1 (target fixed). After: `pre_place` also free "
              "(bounds ±[0.12, 0.03, 0.03] m, rotation fixed), weights cycle_time 1, success 200, demonstration 0.", "",
              "| measure | before | after | paper |", "|---|---|---|---|",
              f"| trials | {e['trials']} | {e['trials']} | 40 |",
              f"| both emitted | {e['both_emitted']} | | |",
              f"| collision-free executed | {e['collision_free_before']}/{e['trials']} | "
              f"{e['collision_free_after']}/{e['trials']} | 40/40 |",
              f"| mean placing-motion length (executed) | {100 * e['placing_length_before_m']:.1f} cm | "
              f"{100 * e['placing_length_after_m']:.1f} cm | |",
              f"| mean shortening | | {e['placing_shortening_cm']:.1f} cm | 2.8 cm |",
              f"| mean executed cycle time | {e['cycle_time_before_s']:.2f} s | {e['cycle_time_after_s']:.2f} s | |",
              f"| mean cycle-time reduction | | {e['cycle_time_reduction_pct']:.1f} % | 40 % |",
              f"| mean target error after | | {e['target_error_after_mm']:.2f} mm | |",
              f"| trials faster after / slower after | | {e['faster']} / {e['slower']} | |", "",
              "Trials not emitted: the transpiler exits 3 when the exact checker finds the planned carry colliding, "
              "and writes nothing (so nothing unsafe runs); they count as not collision-free above. "
              + "; ".join(f"T{p['before']['target']} demo {p['before']['demo']}: before rc {p['before']['rc']}, "
                          f"after rc {p['after']['rc']} ({(p['after'].get('error') or p['before'].get('error') or [''])[0]})"
                          for p in exp2 if p['before']['rc'] or p['after']['rc']), ""]
    L += ["## Per trial", "", "| exp | target | demo | seed | rc | collision-free | target err mm | adherence mm | "
          "placing cm | cycle s |", "|---|---|---|---|---|---|---|---|---|---|"]

    def cell(r, k, f="{:.2f}", scale=1.0):
        v = r.get(k)
        return f.format(v * scale) if isinstance(v, float) else "-"
    for r in exp1:
        L.append(f"| 1 | T{r['target']} | {r['demo']} | {r['seed']} | {r['rc']} | {r['collision_free']} | "
                 f"{cell(r, 'target_error_mm')} | {cell(r, 'adherence_mm', '{:.1f}')} | "
                 f"{cell(r, 'placing_length_m', '{:.1f}', 100)} | {cell(r, 'cycle_time_s')} |")
    for p in exp2:
        for k in ("before", "after"):
            r = p[k]
            L.append(f"| 2 {k} | T{r['target']} | {r['demo']} | {r['seed']} | {r['rc']} | {r['collision_free']} | "
                     f"{cell(r, 'target_error_mm')} | {cell(r, 'adherence_mm', '{:.1f}')} | "
                     f"{cell(r, 'placing_length_m', '{:.1f}', 100)} | {cell(r, 'cycle_time_s')} |")
    path.write_text("\n".join(L) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40, help="trials per experiment (default 40)")
    ap.add_argument("--quick", action="store_true", help="4 trials per experiment")
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--waypoints", type=int, default=24)
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument("--experiment", choices=("1", "2", "both"), default="both")
    ap.add_argument("--make-data", action="store_true", help="(re)write the demonstration CSVs first")
    ap.add_argument("--out", default=str(DOC), help="markdown output ('' for none)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    n = 4 if args.quick else args.trials
    if args.make_data or not (DATA / "index.json").exists():
        make_data()
    index = json.loads((DATA / "index.json").read_text())
    t0 = time.perf_counter()
    exp1 = experiment1(n, args.seed_offset, args.iterations, args.waypoints) if args.experiment in ("1", "both") else []
    exp2 = experiment2(n, args.seed_offset, args.iterations, args.waypoints) if args.experiment in ("2", "both") else []
    wall = time.perf_counter() - t0
    s = summarize(exp1, exp2)
    print(json.dumps(s, indent=1))
    command = ".venv/bin/python bench/experiments/cupboard.py " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.out:
        write_doc(Path(args.out), command.strip(), s, exp1, exp2, args, wall, index)
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": s, "exp1": exp1, "exp2": exp2}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
