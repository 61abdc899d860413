"""Experiments 1 and 2 of the paper in simulation: cup and wine-glass pick-and-place into the
two shelves of examples/scenes/table_cupboard.toml, judged by both executors side by side.

Per trial the script writes a skill-pseudocode program (approach, grasp, depart, carry, place,
release, depart) with the trial's target and demonstration, optimizes it through the public API
(``spidp.load_job`` / ``LoadedJob.optimize``: SPI-DP, the carry planned with DGPMP2-ND, its via-point
block emitted so that the executed carry follows the plan), and runs the emitted program on the
kinematic executor (``spidp.executor.execute``) and on the MuJoCo executor
(``spidp.executor.mujoco.execute_mujoco``), the same seed for both. Everything measured comes
from the executed recordings and from where the object ended up.

Experiment 1 (cup): the carry (MoveArm) planned with the demonstration objective + clearance;
  free: the carry speed. Measured: collision-free, target accuracy (where the released cup
  stands against its resting pose: the gripper holds it where it stood on the table, so the
  standing position's noise is the placing error), demonstration adherence of the executed carry
  (mean distance of the executed TCP path from the end of the lift to the end of the carry to
  the demonstration polyline), next to the planned path's RMS distance (the shadow's term).
Experiment 2 (wine glass): the same program shape; "before" = as experiment 1 (target fixed),
  "after" = the carry's target pose (pre_place) also free, weighted for cycle time. Placing is
  force-controlled and slow over the whole placing motion (the line from the carry's end to the
  pose above the target and the descent, both at the Place speed). Measured: collision-free,
  placing-motion length and time (the executed Place statement), cycle time.

The tool is an L-shaped gripper (``[robot.tool]`` of the trial config: coupling, a horizontal arm
from the flange to the TCP, two jaws beside the object): ``set_tcp`` puts the TCP 0.15 m in front
of the flange with its z axis pointing down, so the flange points horizontally into the cupboard
(a top-down tool cannot reach into the 0.24 m compartments: see tests/test_experiment_cupboard.py).
The planner, the output check and both executors see its geometry.

    .venv-test/bin/python bench/experiments/cupboard.py [--trials N] [--quick] [--iterations N]
        [--seed-offset S] [--experiment 1|2|both] [--executors kinematic,mujoco]
        [--jobs N [--ray-address ADDR]] [--make-data] [--out docs/results-cupboard.md] [--json FILE]

Seeds: trial k (0-based) of an experiment uses optimizer and executor seed ``seed_offset + k``.
``--jobs N`` runs the trials as Ray tasks (``spidp.app.scale.RaySession``: a private local Ray
with N workers, or the cluster at ``--ray-address``); the tables are those of a serial run.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
_HERE = Path(__file__).resolve().parent
DATA = _HERE / "data" / "cupboard"
SCENE = ROOT / "examples" / "scenes" / "table_cupboard.toml"
DOC = ROOT / "docs" / "results-cupboard.md"

HOME = (1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
TOOL_LENGTH = 0.15                                            # m, flange -> TCP
TCP = (0.0, 0.0, TOOL_LENGTH, 2.221441, 0.0, -2.221441)       # TCP z = -flange x: points down when the flange points +x
DOWN = (0.0, math.pi, 0.0)                                    # TCP orientation (rotation vector), z down
OBJECTS = {"cup": (0.04, 0.10), "wine_glass": (0.035, 0.16)}  # radius, height (the executors' objects)
SHELF_TOPS = (0.28, 0.54)
TARGETS = [(0.55, -0.12, SHELF_TOPS[0]), (0.55, 0.12, SHELF_TOPS[0]),
           (0.55, -0.12, SHELF_TOPS[1]), (0.55, 0.12, SHELF_TOPS[1])]     # object centre x, y; shelf top z
PICK = (0.32, -0.45)                                          # the object stands on the table (top z = 0) here
LIFT = 0.12                                                   # m above the grasp
FRONT_X = 0.36                                                # pre_place: in front of the cupboard (x 0.45)
ABOVE = 0.04                                                  # Place target above the resting pose
PLACE_FORCE, PLACE_SPEED = 8.0, 0.05                          # N, m/s: the Place statement of every trial
N_DEMOS = 10
COLLIDING_DEMO = 9                                            # demonstration index bowed through the cupboard wall
EXECUTORS = ("kinematic", "mujoco")
FREE_BOUNDS = "±[0.12, 0.03, 0.03, 0, 0, 0]"                  # pre_place of experiment 2 "after" (+x reaches 0.48)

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
MoveArm(pre_place, v=carry_speed, demonstration="{demo}", waypoints={waypoints})
Place(place_pose, force={force}, speed={speed})
Release()
Depart(retreat, v=0.1)
"""


def fmt(values) -> str:
    return ", ".join(f"{float(v):.4f}" for v in values)


def poses_for(obj: str, target_index: int) -> dict[str, tuple]:
    x, y, top = TARGETS[target_index]
    h = OBJECTS[obj][1]
    rest = (x, y, top + h)
    return {"pre_grasp": (PICK[0], PICK[1], h + LIFT) + DOWN, "grasp": (PICK[0], PICK[1], h) + DOWN,
            "pre_place": (FRONT_X, y, rest[2] + ABOVE) + DOWN, "place": (x, y, rest[2] + ABOVE) + DOWN,
            "retreat": (FRONT_X, y, rest[2] + ABOVE) + DOWN, "rest": rest}


def tool_table(obj: str) -> str:
    """The L-shaped gripper in the flange frame (z out of the flange, +x = up when placing): an
    ISO 9409 coupling, a 30 x 50 mm arm from it to just past the TCP, and two 12 mm jaws beside
    the object reaching 45 mm below the TCP (envelopes, not a product)."""
    r = OBJECTS[obj][0]
    jaw = r + 0.006
    return ("[robot.tool]\nname = \"l_gripper\"\n"
            "[[robot.tool.shape]]\nname = \"coupling\"\ntype = \"cylinder\"\nradius = 0.0375\nlength = 0.013\n"
            "pose = [0, 0, 0.0065, 0, 0, 0]\n"
            "[[robot.tool.shape]]\nname = \"arm\"\ntype = \"box\"\nsize = [0.03, 0.05, 0.147]\n"
            "pose = [0, 0, 0.0865, 0, 0, 0]\n"
            + "".join(f"[[robot.tool.shape]]\nname = \"jaw_{side}\"\ntype = \"box\"\nsize = [0.03, 0.012, 0.03]\n"
                      f"pose = [-0.03, {sign * jaw:.4f}, {TOOL_LENGTH}, 0, 0, 0]\n"
                      for side, sign in (("left", 1), ("right", -1))))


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
    (IK of the demo poses seeded along the path; the arm with the L-shaped gripper, as the job
    builds it, holding the object's spheres)."""
    import torch
    from spidp.planner.checker import check_trajectory
    from spidp.planner.lie import vec_to_pose
    from spidp.planner.attachments import Attachment

    DATA.mkdir(parents=True, exist_ok=True)
    index = {}
    for obj, (r, h) in OBJECTS.items():
        att = Attachment.from_spheres(obj, [[0, 0, z] for z in np.linspace(r, h - r, 3)], [r] * 3)
        for t in range(len(TARGETS)):
            ps = poses_for(obj, t)
            world = None
            for d in range(N_DEMOS):
                rng = np.random.default_rng(10_000 + 100 * t + d + (0 if obj == "cup" else 50_000))
                demo = synth_demo(ps["pre_grasp"], ps["pre_place"], rng, d == COLLIDING_DEMO)
                path = demo_path(obj, t, d)
                lines = ["x,y,z,rx,ry,rz"] + [",".join(f"{v:.5f}" for v in row) for row in demo]
                path.write_text("\n".join(lines) + "\n")
                if world is None:
                    with tempfile.TemporaryDirectory() as tmp:
                        world = trial_job(dict(spec(obj, t, d, 0), iterations=0), Path(tmp)).world()
                q = world.start_q
                qs = []
                for row in demo:
                    q, _ = world.robot.inverse_kinematics(vec_to_pose(torch.tensor(row, dtype=torch.float64))[None],
                                                          q[None])
                    q = q[0]
                    qs.append(q)
                res = check_trajectory(world.robot, world.scene, torch.stack(qs), attachment=att)
                index[path.name] = {"object": obj, "target": t, "demo": d,
                                    "collision_free": bool(res.collision_free),
                                    "min_distance_m": round(float(res.min_distance), 4)}
    (DATA / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    return index


def start_joints(pose) -> list[float]:
    """The start configuration: IK of the lift pose from the home configuration."""
    import torch
    from spidp.planner.lie import vec_to_pose
    from spidp.planner.robot import ELBOW_LIMIT, Robot

    robot = Robot.ur5(elbow_limit=ELBOW_LIMIT).with_tcp(vec_to_pose(torch.tensor(TCP, dtype=torch.float64)))
    q, ok = robot.inverse_kinematics(vec_to_pose(torch.tensor(pose, dtype=torch.float64))[None],
                                     torch.tensor(HOME, dtype=torch.float64)[None])
    assert bool(ok[0]), "pre_grasp not reachable"
    return q[0].tolist()


# ------------------------------------------------------------------ one trial
def spec(obj: str, t: int, d: int, seed: int, free_target: bool = False, iterations: int = 6, waypoints: int = 24,
         executors: tuple[str, ...] = EXECUTORS, place_speed: float = PLACE_SPEED) -> dict:
    """Everything one trial depends on (a Ray task gets this and nothing else)."""
    return {"object": obj, "target": t, "demo": d, "seed": seed, "free_target": free_target,
            "iterations": iterations, "waypoints": waypoints, "executors": list(executors),
            "place_speed": place_speed}


def trial_job(s: dict, workdir: Path):
    """The trial's job (``spidp.load_job``): its program text and its config in ``workdir``."""
    import spidp

    obj, t = s["object"], s["target"]
    ps = poses_for(obj, t)
    note = f"    # spidp: free pre_place bounds={FREE_BOUNDS}" if s["free_target"] else ""
    text = PROGRAM.format(object=obj, target=t, tcp=fmt(TCP), pre_grasp=fmt(ps["pre_grasp"]), grasp=fmt(ps["grasp"]),
                          pre_place=fmt(ps["pre_place"]), pre_place_note=note, place=fmt(ps["place"]),
                          retreat=fmt(ps["retreat"]), demo=demo_path(obj, t, s["demo"]), waypoints=s["waypoints"],
                          force=PLACE_FORCE, speed=s["place_speed"])
    weights = {"cycle_time": 1.0 if s["free_target"] else 0.1, "success": 200.0,
               "demonstration": 0.0 if s["free_target"] else 10.0}
    cfg = workdir / "trial.toml"
    cfg.write_text(f'[scene]\nfile = "{SCENE}"\n\n'
                   f'[task]\nobject = "{obj}"\nobject_position = [{PICK[0]}, {PICK[1]}, 0.0]\n\n'
                   f"[robot]\nstart = [{fmt(start_joints(ps['pre_grasp']))}]\n\n{tool_table(obj)}\n"
                   "[objective]\n" + "".join(f"{k} = {v}\n" for k, v in weights.items()) +
                   f"\n[optimizer]\niterations = {s['iterations']}\nseed = {s['seed']}\n")
    return spidp.load_job(workdir / "trial.spi", spidp.JobOptions(config=cfg), text=text)


def run_trial(s: dict) -> dict:
    """Optimize the trial's program, then run the output on every executor of ``s``."""
    import torch
    import spidp
    from spidp.lang.diagnostics import SpidpError

    torch.set_num_threads(1)
    row = {k: s[k] for k in ("object", "target", "demo", "seed", "free_target")}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        try:
            job = trial_job(s, Path(tmp))
            result = job.optimize()
        except SpidpError as err:
            row.update(rc=err.exit_code, error=err.message.splitlines()[0], optimize_s=time.perf_counter() - t0)
            return row
        row.update(rc=0, optimize_s=time.perf_counter() - t0)
        emitted = result.text
        program = spidp.load_job(job.path, spidp.JobOptions(config=job.options.config, iterations=0),
                                 text=emitted).program
        world = job.world()
    values = {n: torch.as_tensor(v, dtype=torch.float64)[None] for n, v in result.values.items()}
    with torch.no_grad():       # the shadow's prediction of the output, statement by statement
        traj = world.shadow.forward(values, world.start_q[None])
    row["predicted_s"] = {b.stmt.name: float(traj.durations[0, j]) for j, b in reversed(list(enumerate(traj.statements)))}
    opt = result.optimization
    term = opt.terms_after.get("demonstration")
    if term is not None and not s["free_target"]:
        row["planned_rms_mm"] = math.sqrt(max(float(term), 0.0)) * 1000
    row["predicted_cycle_s"] = float(opt.cycle_time_after)
    row["via_points"] = emitted.count("# via joints")
    for name in ("pre_place", "carry_speed"):
        line = [ln for ln in emitted.splitlines() if ln.startswith(name)]
        row[name] = line[0].split("#")[0].split("=", 1)[1].strip() if line else ""
    demo = np.loadtxt(demo_path(s["object"], s["target"], s["demo"]), delimiter=",", skiprows=1)
    for executor in s["executors"]:
        ex = execute_on(executor, program, world, s["seed"])
        row[executor] = measure(ex, poses_for(s["object"], s["target"]), demo)
    return row


def execute_on(executor: str, program, world, seed: int):
    start = tuple(float(x) for x in world.start_q.tolist())
    if executor == "mujoco":
        from spidp.executor.mujoco import execute_mujoco
        return execute_mujoco(program, world.scene, world.task, seed=seed, robot=world.robot, start_q=start)
    from spidp.executor import execute
    return execute(program, world.scene, world.task, seed=seed, robot=world.robot, start_q=start)


def polyline_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(-1)


def path_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=-1).sum()) if len(p) > 1 else 0.0


def measure(ex, ps: dict, demo: np.ndarray) -> dict:
    """What one executed run shows: collisions, where the object ended up, the executed carry
    and placing motion, the cycle time and each statement's duration."""
    names = [s.name for s in ex.statements]
    idx = {n: i for i, n in reversed(list(enumerate(names)))}    # first occurrence
    stmt, pos = ex.statement, ex.tcp[:, :3]
    m = {"collision_free": bool(ex.collision_free), "success": bool(ex.success), "cycle_time_s": float(ex.cycle_time)}
    if ex.first_contact is not None:
        m["contact"] = ex.first_contact.describe() if hasattr(ex.first_contact, "describe") else str(ex.first_contact)
    final = ex.world.object_final
    if final is not None and "Release" in idx:
        d = final[:3, 3] - np.asarray(ps["rest"])
        m["target_error_mm"] = float(np.linalg.norm(d)) * 1000
        m["lateral_error_mm"] = float(np.linalg.norm(d[:2])) * 1000
    if "Place" in idx and (stmt == idx["Place"]).any():
        place = pos[stmt == idx["Place"]]
        m["placing_length_m"] = path_length(np.concatenate([pos[stmt == idx["Place"] - 1][-1:], place]))
        m["placing_s"] = ex.statements[idx["Place"]].duration
    if "MoveArm" in idx and "Depart" in idx and (stmt == idx["MoveArm"]).any():
        lo = idx["Depart"]
        carry = pos[(stmt > lo) & (stmt <= idx["MoveArm"])]
        m["adherence_mm"] = float(polyline_distance(carry, demo[:, :3]).mean()) * 1000
        m["carry_s"] = ex.statements[idx["MoveArm"]].end - ex.statements[lo].end
    m["durations"] = {f"{s.name}@{s.line}": round(s.duration, 3) for s in ex.statements}
    return m


# ------------------------------------------------------------------ running many trials
def trials(n: int, seed_offset: int):
    """Trial k: target k mod 4, demonstration (k div 4) mod 10, seed seed_offset + k, so that
    fewer than 40 trials still use every target."""
    order = [(k % len(TARGETS), (k // len(TARGETS)) % N_DEMOS) for k in range(len(TARGETS) * N_DEMOS)]
    return [(t, d, seed_offset + k) for k, (t, d) in enumerate(order[:n])]


def specs_for(experiment: str, n: int, seed_offset: int, iterations: int, waypoints: int,
              executors=EXECUTORS, place_speed: float = PLACE_SPEED) -> list[dict]:
    """Experiment 1: one cup trial per (target, demo, seed); experiment 2: a wine-glass pair
    (before: target fixed, after: pre_place free) per (target, demo, seed)."""
    if experiment == "1":
        return [spec("cup", t, d, seed, False, iterations, waypoints, executors, place_speed)
                for t, d, seed in trials(n, seed_offset)]
    return [spec("wine_glass", t, d, seed, free, iterations, waypoints, executors, place_speed)
            for t, d, seed in trials(n, seed_offset) for free in (False, True)]


def run_all(specs: list[dict], jobs: int = 1, address: str | None = None, log=print) -> list[dict]:
    """Every trial, in the order of ``specs``: in this process (``jobs`` 1, no address) or as Ray
    tasks (one CPU each) on a private local Ray with ``jobs`` workers or on the cluster at
    ``address``. Each trial depends only on its spec (seeds included), so the rows are the same."""
    if jobs <= 1 and not address:
        rows = []
        for s in specs:
            rows.append(run_trial(s))
            log(short(rows[-1]))
        return rows
    from spidp.app.scale import RaySession

    with RaySession(max(jobs, 1), address) as session:
        ray = session.ray
        module = sys.modules.get(run_trial.__module__)
        if module is not None and module.__name__ != "__main__":   # not importable by name on the workers
            ray.cloudpickle.register_pickle_by_value(module)
        remote = ray.remote(run_trial).options(num_cpus=1, max_retries=2)
        refs = {remote.remote(s): i for i, s in enumerate(specs)}
        rows: dict[int, dict] = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                rows[refs[ref]] = ray.get(ref)
                log(short(rows[refs[ref]]))
    return [rows[i] for i in range(len(specs))]


def short(row: dict) -> str:
    head = (f"{row['object']} T{row['target']} d{row['demo']} seed {row['seed']}"
            f"{' free' if row['free_target'] else ''}: rc={row['rc']} opt={row['optimize_s']:.1f}s")
    for ex in EXECUTORS:
        if ex in row:
            r = row[ex]
            head += (f" | {ex}: free={r['collision_free']} ok={r['success']} "
                     + " ".join(f"{k}={r[k]:.3g}" for k in ("target_error_mm", "adherence_mm", "placing_length_m",
                                                            "cycle_time_s") if k in r))
    return head + (f" ({row['error']})" if row.get("error") else "")


def pairs_of(rows: list[dict]) -> list[dict]:
    """Experiment 2's rows as before/after pairs (``specs_for`` orders them so)."""
    return [{"before": rows[i], "after": rows[i + 1]} for i in range(0, len(rows), 2)]


# ------------------------------------------------------------------ summaries
def pose_values(text: str) -> list[float]:
    """The numbers of an emitted ``pose(...)`` literal."""
    return [float(v) for v in text.strip().removeprefix("pose(").removesuffix(")").split(",")]


def mean(xs):
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else float("nan")


def sub(rows: list[dict], executor: str, key: str) -> list:
    return [r[executor].get(key) for r in rows if r["rc"] == 0 and executor in r]


def summarize(exp1: list[dict], exp2: list[dict], executors=EXECUTORS) -> dict:
    """Per experiment and executor; wall times are kept apart (``timing``): they are the only
    figures that differ between a serial and a parallel run."""
    s: dict = {}
    if exp1:
        ok = [r for r in exp1 if r["rc"] == 0]
        e = {"trials": len(exp1), "emitted": len(ok),
             "planned_rms_mm": mean([r.get("planned_rms_mm") for r in ok]),
             "via_points_mean": mean([float(r["via_points"]) for r in ok])}
        for x in executors:
            err = [v for v in sub(exp1, x, "target_error_mm") if v is not None]
            e[x] = {"collision_free": sum(bool(v) for v in sub(exp1, x, "collision_free")),
                    "success": sum(bool(v) for v in sub(exp1, x, "success")),
                    "target_error_mm": mean(err), "target_error_max_mm": max(err, default=float("nan")),
                    "within_0_5_mm": sum(v <= 0.5 for v in err),
                    "lateral_error_mm": mean(sub(exp1, x, "lateral_error_mm")),
                    "adherence_mm": mean(sub(exp1, x, "adherence_mm")),
                    "cycle_time_s": mean(sub(exp1, x, "cycle_time_s")),
                    "predicted_minus_executed_s": mean([r["predicted_cycle_s"] - r[x]["cycle_time_s"]
                                                        for r in ok if x in r]),
                    "carry_s": mean(sub(exp1, x, "carry_s"))}
        e["predicted_carry_s"] = mean([r["predicted_s"].get("MoveArm") for r in ok])
        s["exp1"] = e
    if exp2:
        both = [p for p in exp2 if p["before"]["rc"] == 0 and p["after"]["rc"] == 0]
        e = {"trials": len(exp2), "both_emitted": len(both),
             "predicted_cycle_before_s": mean([p["before"]["predicted_cycle_s"] for p in both]),
             "predicted_cycle_after_s": mean([p["after"]["predicted_cycle_s"] for p in both]),
             "predicted_carry_before_s": mean([p["before"]["predicted_s"].get("MoveArm") for p in both]),
             "predicted_carry_after_s": mean([p["after"]["predicted_s"].get("MoveArm") for p in both]),
             "predicted_placing_before_s": mean([p["before"]["predicted_s"].get("Place") for p in both]),
             "predicted_placing_after_s": mean([p["after"]["predicted_s"].get("Place") for p in both]),
             "pre_place_moved_m": [mean([pose_values(p["after"]["pre_place"])[i] - pose_values(p["before"]["pre_place"])[i]
                                         for p in both]) for i in range(3)]}
        for x in executors:
            pb = [p for p in both if x in p["before"] and x in p["after"]]
            ct = [(p["before"][x]["cycle_time_s"] - p["after"][x]["cycle_time_s"]) / p["before"][x]["cycle_time_s"]
                  for p in pb]
            e[x] = {"collision_free_before": sum(bool(p["before"].get(x, {}).get("collision_free")) for p in exp2),
                    "collision_free_after": sum(bool(p["after"].get(x, {}).get("collision_free")) for p in exp2),
                    "success_after": sum(bool(p["after"].get(x, {}).get("success")) for p in exp2),
                    "placing_length_before_m": mean([p["before"][x].get("placing_length_m") for p in pb]),
                    "placing_length_after_m": mean([p["after"][x].get("placing_length_m") for p in pb]),
                    "placing_shortening_cm": mean([100 * (p["before"][x]["placing_length_m"]
                                                          - p["after"][x]["placing_length_m"]) for p in pb]),
                    "placing_s_before": mean([p["before"][x].get("placing_s") for p in pb]),
                    "placing_s_after": mean([p["after"][x].get("placing_s") for p in pb]),
                    "carry_s_before": mean([p["before"][x].get("carry_s") for p in pb]),
                    "carry_s_after": mean([p["after"][x].get("carry_s") for p in pb]),
                    "cycle_time_before_s": mean([p["before"][x]["cycle_time_s"] for p in pb]),
                    "cycle_time_after_s": mean([p["after"][x]["cycle_time_s"] for p in pb]),
                    "cycle_time_reduction_pct": 100 * mean(ct),
                    "faster": sum(c > 0 for c in ct), "slower": sum(c < 0 for c in ct),
                    "target_error_after_mm": mean([p["after"][x].get("target_error_mm") for p in pb]),
                    "placing_speed_mps": mean([p[k][x]["placing_length_m"] / p[k][x]["placing_s"]
                                               for p in pb for k in ("before", "after")])}
        s["exp2"] = e
    s["timing"] = {"optimize_s_median": statistics.median([r["optimize_s"] for r in exp1 + [q for p in exp2
                                                                                             for q in p.values()]])
                   if exp1 or exp2 else float("nan")}
    return s


# ------------------------------------------------------------------ the document
LABEL = {"kinematic": "kinematic", "mujoco": "MuJoCo"}


def exp2_section(e: dict, exp2: list[dict], executors, speed: float, title: str) -> list[str]:
    L = [f"## Experiment 2: wine glass, the carry's target pose optimized{title}", "",
         f"Before: as experiment 1 (target fixed). After: `pre_place` also free (bounds {FREE_BOUNDS} m, "
         f"rotation fixed), weights cycle_time 1, success 200, demonstration 0. Place at {speed:g} m/s.", "",
         "| measure | " + " | ".join(f"{LABEL[x]} before | {LABEL[x]} after" for x in executors) + " | paper |",
         "|---" * (2 * len(executors) + 2) + "|"]

    def pair(label, fb, fa, paper=""):
        return f"| {label} | " + " | ".join(f"{fb(x)} | {fa(x)}" for x in executors) + f" | {paper} |"
    L += [pair("trials", lambda x: e["trials"], lambda x: e["trials"], "40"),
          pair("both emitted", lambda x: e["both_emitted"], lambda x: ""),
          pair("collision-free executed", lambda x: f"{e[x]['collision_free_before']}/{e['trials']}",
               lambda x: f"{e[x]['collision_free_after']}/{e['trials']}", "40/40"),
          pair("mean placing-motion length", lambda x: f"{100 * e[x]['placing_length_before_m']:.1f} cm",
               lambda x: f"{100 * e[x]['placing_length_after_m']:.1f} cm"),
          pair("mean shortening", lambda x: "", lambda x: f"{e[x]['placing_shortening_cm']:.1f} cm", "2.8 cm"),
          pair("mean placing time", lambda x: f"{e[x]['placing_s_before']:.2f} s",
               lambda x: f"{e[x]['placing_s_after']:.2f} s"),
          pair("mean carry time (via-points + MoveArm)", lambda x: f"{e[x]['carry_s_before']:.2f} s",
               lambda x: f"{e[x]['carry_s_after']:.2f} s"),
          pair("shadow's predicted carry / placing time",
               lambda x: f"{e['predicted_carry_before_s']:.2f} / {e['predicted_placing_before_s']:.2f} s",
               lambda x: f"{e['predicted_carry_after_s']:.2f} / {e['predicted_placing_after_s']:.2f} s"),
          pair("mean executed cycle time", lambda x: f"{e[x]['cycle_time_before_s']:.2f} s",
               lambda x: f"{e[x]['cycle_time_after_s']:.2f} s"),
          pair("mean cycle-time reduction", lambda x: "", lambda x: f"{e[x]['cycle_time_reduction_pct']:.1f} %",
               "40 %"),
          pair("trials faster / slower after", lambda x: "", lambda x: f"{e[x]['faster']} / {e[x]['slower']}"),
          pair("mean target error after", lambda x: "", lambda x: f"{e[x]['target_error_after_mm']:.2f} mm"),
          pair("shadow's predicted cycle time", lambda x: f"{e['predicted_cycle_before_s']:.2f} s",
               lambda x: f"{e['predicted_cycle_after_s']:.2f} s"),
          pair("mean placing speed (length / time)", lambda x: f"{1000 * e[x]['placing_speed_mps']:.0f} mm/s",
               lambda x: ""), ""]
    failed = [p for p in exp2 if p["before"]["rc"] or p["after"]["rc"]]
    if failed:
        L += ["Trials not emitted (the job stops with exit 3 when a planned or executed motion of the output "
              "collides, and nothing unsafe runs; they count as not collision-free): "
              + "; ".join(f"T{p['before']['target']} demo {p['before']['demo']}: before rc {p['before']['rc']}, "
                          f"after rc {p['after']['rc']} ({p['after'].get('error') or p['before'].get('error')})"
                          for p in failed), ""]
    return L


def goals(s: dict, executors, speed: float, iterations: int) -> list[str]:
    """The goals of the issue against what was measured, and why they differ (from the figures)."""
    L = ["## Goals and why the figures differ", ""]
    if "exp1" in s:
        e = s["exp1"]
        sigma = 0.5
        L += ["- **Cup, 40/40 collision-free at <= 0.5 mm.** Collision-free: "
              + ", ".join(f"{LABEL[x]} {e[x]['collision_free']}/{e['trials']}" for x in executors)
              + "; within 0.5 mm: " + ", ".join(f"{LABEL[x]} {e[x]['within_0_5_mm']}/{e['trials']} (mean "
                                                 f"{e[x]['target_error_mm']:.2f} mm)" for x in executors)
              + f". The error is where the cup stood when it was grasped: N(0, {sigma} mm) per axis puts it "
              f"{sigma * math.sqrt(math.pi / 2):.2f} mm off on average (sigma sqrt(pi/2)) and only "
              f"{100 * (1 - math.exp(-0.25 / (2 * sigma ** 2))):.0f} % of the draws within 0.5 mm; 40/40 within "
              f"0.5 mm would need the standing position known to about 0.18 mm (sigma), or a gripper that centres "
              f"the cup. The kinematic arm places the held cup exactly (its error is the offset alone); in MuJoCo "
              f"the servo's tracking error and the cup settling on the shelf add to it.", ""]
    conditions = ([(speed, s["exp2"])] if "exp2" in s else []) + sorted(s.get("exp2_extra", {}).items())
    for place_speed, e in conditions:
        for x in executors:
            q = e[x]
            rest_b = q["cycle_time_before_s"] - q["placing_s_before"]
            saved = (q["placing_s_before"] - q["placing_s_after"]) / q["cycle_time_before_s"]
            L += [f"- **Wine glass, cycle time -40 %, Place at {1000 * place_speed:g} mm/s, {LABEL[x]}: "
                  f"{-q['cycle_time_reduction_pct']:+.1f} %.** Placing took "
                  f"{q['placing_s_before']:.2f} s of a {q['cycle_time_before_s']:.2f} s cycle before "
                  f"({100 * q['placing_s_before'] / q['cycle_time_before_s']:.0f} %) and "
                  f"{q['placing_s_after']:.2f} s after ({100 * q['placing_length_before_m']:.1f} -> "
                  f"{100 * q['placing_length_after_m']:.1f} cm at {1000 * q['placing_speed_mps']:.0f} mm/s on "
                  f"average): the placing time saved is {100 * saved:.1f} % of the cycle. The rest of the cycle "
                  f"({rest_b:.2f} s before: approach, grasp, lift, carry, release, retreat) does not shrink (the "
                  f"carry to the deeper pre-place pose takes {q['carry_s_after'] - q['carry_s_before']:+.2f} s). "
                  f"-40 % needs the placing time saved to be 40 % of the cycle: the paper's 2.8 cm shorter placing "
                  f"gave it 40 %, so its placing phase dominated its cycle even more than here."]
            if q["placing_speed_mps"] > 1.5 * place_speed:
                L += [f"  {LABEL[x]} placed at {1000 * q['placing_speed_mps']:.0f} mm/s, faster than the Place speed "
                      f"({1000 * place_speed:g} mm/s): its approach to the pose above the target follows the approach "
                      f"the shared interpreter commands (0.25 m/s, `spidp/executor/interpreter.py` `PLACE_V`); only "
                      f"its descent runs at the Place speed."]
    if "exp2" in s:
        e = s["exp2"]
        dx, dy, dz = e["pre_place_moved_m"]
        L += [f"- **The freed pre-place pose** moved by ({100 * dx:.1f}, {100 * dy:.1f}, {100 * dz:.1f}) cm on "
              f"average (x into the compartment; its bound allows 12 cm). Adam's step is at most the learning rate "
              f"(0.05) of the bound's 24 cm width, 1.2 cm per iteration: {iterations} iterations can move it "
              f"{1.2 * iterations:.1f} cm, so the iteration count, not the bound, ended the shortening, and the "
              f"placing motion kept {100 * e[executors[0]]['placing_length_after_m']:.1f} cm where 11 cm (7 cm to "
              f"the pose above the target, 4 cm down) was allowed."]
        for x in executors:
            L += [f"- **The shadow's carry time, {LABEL[x]}**, before/after: {e['predicted_carry_before_s']:.2f} / "
                  f"{e['predicted_carry_after_s']:.2f} s predicted, {e[x]['carry_s_before']:.2f} / "
                  f"{e[x]['carry_s_after']:.2f} s executed "
                  f"({100 * (e['predicted_carry_after_s'] / e[x]['carry_s_after'] - 1):+.1f} % after). The shadow "
                  f"times the via-point block that is written for the carry, with the blends, speeds and "
                  f"accelerations the controller applies (`spidp/shadow/viachain.py`, `spidp/shadow/blends.py`), "
                  f"so the optimizer sees what the carry costs on the robot."]
        L += [""]
    return L


def write_doc(path: Path, command: str, s: dict, exp1, exp2, args, wall: float, index: dict, executors,
              extra: dict[float, list[dict]]) -> None:
    colliding = sorted(k for k, v in index.items() if not v["collision_free"])
    fast = [x for x in executors if "exp2" in s and s["exp2"][x]["placing_speed_mps"] > 1.5 * args.place_speed]
    cols = " | ".join(LABEL[x] for x in executors)
    sep = "|---" * (len(executors) + 2) + "|"

    def row(label: str, values, paper: str = "") -> str:
        return f"| {label} | " + " | ".join(values) + f" | {paper} |"

    L = ["# Results: cupboard pick-and-place (experiments 1 and 2, simulation)", "",
         "Generated by `bench/experiments/cupboard.py`; do not edit by hand. Command:", "",
         f"    {command}", "",
         f"{args.iterations} SPI-DP iterations per optimization, {args.waypoints} planner waypoints, seeds "
         f"{args.seed_offset}..{args.seed_offset + max(len(exp1), len(exp2)) - 1} (trial k: seed offset + k, for the "
         f"optimizer and both executors). Nothing was tuned on these seeds: the objective weights are those of "
         f"examples/pick_and_place.toml (demonstration 10, success 200) with cycle_time 0.1 for experiment 1 and 1 "
         f"for the freed target, 6 iterations to fit the time budget, the Place statement's force and speed "
         f"({PLACE_FORCE:g} N, {args.place_speed:g} m/s) are the program's and the skill's default speed. While the "
         f"script was written, seeds 0..3 (part of this evaluation) were run to find measurement and setup bugs "
         f"(the tool geometry below); no setting was changed to improve a number. Wall time {wall:.0f} s with "
         f"`--jobs {args.jobs}` on the shared, loaded 2-core machine.", "",
         "## Setup", "",
         "- Scene `examples/scenes/table_cupboard.toml`; the object stands on the table at "
         f"({PICK[0]}, {PICK[1]}) (`[task] object_position`); targets (object centre x, y; shelf top z): "
         + "; ".join(f"T{i} ({x}, {y}, {z})" for i, (x, y, z) in enumerate(TARGETS)) + ".",
         "- Program per trial: Approach(grasp), Grasp, Depart(lift), MoveArm(pre_place, demonstration) (the carry, "
         f"planned), Place(4 cm above the resting pose, {PLACE_FORCE:g} N, {args.place_speed:g} m/s), Release, "
         "Depart(out of the cupboard).",
         "- Optimized through the public API (`spidp.load_job`, `LoadedJob.optimize`); the output (with the carry's "
         "via-point block, which keeps the executed blended path within 3 mm of the planned one) is run on both "
         "executors with the trial's seed: the kinematic world (exact collision checks of every control step, the "
         "analytic placing model) and MuJoCo (contact physics, a position servo at 125 Hz, force-controlled placing).",
         "- Placing is force-controlled and slow over the whole placing motion, in the shadow `Place` and in the "
         f"{' and '.join(LABEL[x] for x in executors if x not in fast)} executor: the line from the carry's end to "
         f"the pose above the target and the descent run at the Place speed ({args.place_speed:g} m/s, ramps "
         f"1.2 m/s^2), so its length drives its time."
         + (f" Not yet in the {' and '.join(LABEL[x] for x in fast)} executor: its approach to the pose above the "
            f"target follows the line the shared interpreter commands at 0.25 m/s (`spidp/executor/interpreter.py` "
            f"`PLACE_V`), only its descent runs at the Place speed (measured placing speeds below)." if fast else ""),
         "- Placing error: the object stands at `object_position` moved by N(0, 0.5 mm) per axis per run "
         "(`object_position_sigma`, the same draw in both executors); the gripper holds it where it stands, so that "
         "offset is where it lands. Target error = distance of the released object's grasp point (top centre) "
         "from its resting pose, after it came to rest (MuJoCo: simulated; kinematic: lifted out of the 0.4 mm "
         "contact compression); lateral = its x-y part.",
         "- Tool: an L-shaped gripper (`[robot.tool]`: coupling, a 30 x 50 mm arm from the flange to the TCP "
         "0.15 m out, two 12 mm jaws beside the object to 45 mm below the TCP; `set_tcp` points the TCP z down "
         "with the flange horizontal). A top-down tool cannot reach into the 0.24 m compartments: the exact "
         "checker puts wrist_2 22-27 mm into the shelf above for the cup (x 0.48..0.58, IK home-seeded). The "
         "planner, the output check and both executors collide this geometry.",
         f"- Demonstrations: {N_DEMOS} per target and object, synthesized (min-jerk timing, upward/sideways bow, "
         f"smoothed noise of a few mm and ~0.02 rad), in `bench/experiments/data/cupboard/`. Demonstration "
         f"{COLLIDING_DEMO} of each target bows into the cupboard wall; exact checker on the IK of the demos (arm "
         f"with the gripper, the object's spheres): {len(colliding)} of {len(index)} demonstrations collide.",
         "- Trial k: target k mod 4, demonstration k div 4 (mod 10), seed = seed offset + k.", ""]
    if "exp1" in s:
        e = s["exp1"]
        L += ["## Experiment 1: cup, human demonstration", "",
              "Free: the carry speed (MoveArm `v`, rad/s); weights demonstration 10, success 200, cycle_time 0.1, "
              "clearance 1e4 (default).", "",
              f"| measure | {cols} | paper |", sep,
              row("trials", [str(e["trials"])] * len(executors), "40"),
              row("emitted (optimization succeeded, output checked)", [f"{e['emitted']}/{e['trials']}"] * len(executors)),
              row("collision-free executed", [f"{e[x]['collision_free']}/{e['trials']}" for x in executors], "40/40"),
              row("executed without failure", [f"{e[x]['success']}/{e['trials']}" for x in executors]),
              row("mean target error (max)", [f"{e[x]['target_error_mm']:.2f} mm ({e[x]['target_error_max_mm']:.2f})"
                                             for x in executors], "0.6 mm"),
              row("trials within 0.5 mm", [f"{e[x]['within_0_5_mm']}/{e['trials']}" for x in executors], "goal 40/40"),
              row("mean lateral error", [f"{e[x]['lateral_error_mm']:.2f} mm" for x in executors]),
              row("demonstration adherence, executed carry (mean TCP distance to the demo)",
                  [f"{e[x]['adherence_mm']:.1f} mm" for x in executors]),
              row("demonstration adherence, planned (RMS, the shadow's term)",
                  [f"{e['planned_rms_mm']:.1f} mm"] * len(executors)),
              row("via-points per carry (mean)", [f"{e['via_points_mean']:.1f}"] * len(executors)),
              row("mean executed cycle time", [f"{e[x]['cycle_time_s']:.2f} s" for x in executors]),
              row("mean carry time, executed (via-points + MoveArm) / shadow's prediction",
                  [f"{e[x]['carry_s']:.2f} / {e['predicted_carry_s']:.2f} s" for x in executors]),
              row("shadow's predicted cycle time minus executed (mean)",
                  [f"{e[x]['predicted_minus_executed_s']:+.2f} s" for x in executors]), ""]
    if "exp2" in s:
        L += exp2_section(s["exp2"], exp2, executors, args.place_speed, "")
    for speed, pairs in extra.items():
        L += exp2_section(s["exp2_extra"][speed], pairs, executors, speed,
                          f" (placing at {speed:g} m/s instead of {args.place_speed:g})")
    L += goals(s, executors, args.place_speed, args.iterations)
    L += ["## Per trial", "",
          "| exp | target | demo | seed | rc | " + " | ".join(
              f"{LABEL[x]}: collision-free | target err mm | adherence mm | placing cm | cycle s" for x in executors) + " |",
          "|---" * (5 + 5 * len(executors)) + "|"]

    def cell(r, k, f="{:.2f}", scale=1.0):
        v = r.get(k)
        return f.format(v * scale) if isinstance(v, float) else "-"

    def per(label, r):
        out = f"| {label} | T{r['target']} | {r['demo']} | {r['seed']} | {r['rc']} | "
        for x in executors:
            m = r.get(x, {})
            out += (f"{m.get('collision_free', False)} | {cell(m, 'target_error_mm')} | "
                    f"{cell(m, 'adherence_mm', '{:.1f}')} | {cell(m, 'placing_length_m', '{:.1f}', 100)} | "
                    f"{cell(m, 'cycle_time_s')} | ")
        return out.rstrip()
    L += [per("1", r) for r in exp1]
    L += [per(f"2 {k}", p[k]) for p in exp2 for k in ("before", "after")]
    L += [per(f"2 {k} @ {speed:g} m/s", p[k]) for speed, pairs in extra.items() for p in pairs for k in ("before", "after")]
    L += ["", f"Median optimization wall time per trial: {s['timing']['optimize_s_median']:.1f} s."]
    path.write_text("\n".join(L) + "\n")


def command_of(args) -> str:
    """The command that reproduces the figures (where the outputs go left out)."""
    n = 4 if args.quick else args.trials
    extra = "".join(f" --also-place-speed {v:g}" for v in args.also_place_speed)
    where = f" --ray-address {args.ray_address}" if args.ray_address else ""
    return (f".venv-test/bin/python bench/experiments/cupboard.py --trials {n} --iterations {args.iterations} "
            f"--waypoints {args.waypoints} --seed-offset {args.seed_offset} --experiment {args.experiment} "
            f"--executors {args.executors} --place-speed {args.place_speed:g}{extra} --jobs {args.jobs}{where}")


def render(saved: Path, out: Path) -> int:
    """Write the document again from a run's JSON (its command, settings and rows)."""
    data = json.loads(saved.read_text())
    meta = data["meta"]
    executors = tuple(meta["executors"])
    extra = {float(k): v for k, v in data.get("exp2_extra", {}).items()}
    s = summarize(data["exp1"], data["exp2"], executors)
    if extra:
        s["exp2_extra"] = {speed: summarize([], pairs, executors)["exp2"] for speed, pairs in extra.items()}
    index = json.loads((DATA / "index.json").read_text())
    args = argparse.Namespace(**meta["args"])
    write_doc(out, command_of(args), s, data["exp1"], data["exp2"], args, meta["wall"], index, executors, extra)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40, help="trials per experiment (default 40)")
    ap.add_argument("--quick", action="store_true", help="4 trials per experiment")
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--waypoints", type=int, default=24)
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument("--experiment", choices=("1", "2", "both"), default="both")
    ap.add_argument("--executors", default=",".join(EXECUTORS), help="comma-separated: kinematic, mujoco")
    ap.add_argument("--place-speed", type=float, default=PLACE_SPEED, help="m/s of every Place (default 0.05)")
    ap.add_argument("--also-place-speed", type=float, action="append", default=[], metavar="S",
                    help="run experiment 2 again with every Place at S m/s (repeatable)")
    ap.add_argument("--jobs", type=int, default=1, help="run the trials as Ray tasks on N local workers")
    ap.add_argument("--ray-address", default=None, help="run them on this Ray cluster instead")
    ap.add_argument("--make-data", action="store_true", help="(re)write the demonstration CSVs first")
    ap.add_argument("--out", default=str(DOC), help="markdown output ('' for none)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--render", metavar="JSON", help="only write --out again from the --json file of a run")
    args = ap.parse_args(argv)
    if args.render:
        return render(Path(args.render), Path(args.out))
    executors = tuple(x.strip() for x in args.executors.split(",") if x.strip())
    if not executors or any(x not in EXECUTORS for x in executors):
        ap.error(f"--executors: choose from {', '.join(EXECUTORS)}")
    if args.jobs < 1:
        ap.error("--jobs must be at least 1")
    n = 4 if args.quick else args.trials
    if args.make_data or not (DATA / "index.json").exists():
        make_data()
    index = json.loads((DATA / "index.json").read_text())
    t0 = time.perf_counter()
    exps = ("1", "2") if args.experiment == "both" else (args.experiment,)
    runs = [("1", args.place_speed)] if "1" in exps else []
    runs += [("2", speed) for speed in [args.place_speed] + args.also_place_speed] if "2" in exps else []
    specs = [specs_for(e, n, args.seed_offset, args.iterations, args.waypoints, executors, speed) for e, speed in runs]
    rows = run_all([x for group in specs for x in group], args.jobs, args.ray_address)   # one batch of tasks
    results, k = [], 0
    for group in specs:
        results.append(rows[k:k + len(group)])
        k += len(group)
    exp1 = results.pop(0) if "1" in exps else []
    exp2 = pairs_of(results.pop(0)) if "2" in exps else []
    extra = {speed: pairs_of(r) for speed, r in zip(args.also_place_speed, results)}
    wall = time.perf_counter() - t0
    s = summarize(exp1, exp2, executors)
    if extra:
        s["exp2_extra"] = {speed: summarize([], pairs, executors)["exp2"] for speed, pairs in extra.items()}
    command = command_of(args)
    if args.out:
        write_doc(Path(args.out), command, s, exp1, exp2, args, wall, index, executors, extra)
    if args.json:
        meta = {"command": command, "args": vars(args), "wall": wall, "executors": executors}
        Path(args.json).write_text(json.dumps({"meta": meta, "summary": s, "exp1": exp1, "exp2": exp2,
                                               "exp2_extra": {str(k): v for k, v in extra.items()}},
                                              indent=1, default=str))
    print(json.dumps({"wall_s": round(wall, 1), **s}, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
