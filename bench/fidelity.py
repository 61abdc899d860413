"""Fidelity benchmark: what the shadow program predicts against what the judges execute.

Every program (the shipped examples, the experiments' programs, the safety bench's problems
written as programs) is transpiled with its own config (``spidp.load_job(...).optimize()``, in
memory); the output text is then run on both judges (kinematic: ``spidp.executor.execute``;
MuJoCo: ``spidp.executor.mujoco.execute_mujoco``) with seeds 0 .. N-1. Per program and per
motion it prints the predicted duration (the shadow program's, for the written values and the
emitted via-point blocks), the executed one (the mean over the seeds whose run succeeded: the
shadow predicts the expected time; a planned motion is its via-point block and its statement
together) and the error; contact statements (searches, insertions, placing) are listed beside
the motions, since their time depends on where the seed puts the hole.

Targets (issue 16): the whole program within 3 % on the kinematic judge and 5 % on MuJoCo, each
motion within 10 %. Ends with one JSON line: per program the errors, and the worst ones.

    .venv-test/bin/python bench/fidelity.py [--smoke] [--groups examples,experiments,safety]
        [--judges kinematic,mujoco] [--seeds N] [--iterations N] [--only NAME]

``--smoke``: one small program (a planned joint move in the cupboard scene, 2 iterations) on
both judges with one seed, in seconds; tests/test_bench_scripts.py runs it.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
EXPERIMENTS = ROOT / "bench" / "experiments"
CONTACT = {"SpiralSearch", "Insert", "Place", "spiral_search"}
MOTIONS = {"movej", "movel", "movep", "MoveArm", "Approach", "Transfer", "Depart"}
TARGETS = {"kinematic": 0.03, "mujoco": 0.05, "motion": 0.10}


@dataclass
class Case:
    """One program to judge: its text and config (written into ``workdir`` when generated)."""

    name: str
    group: str
    program: Path
    config: Path | None
    text: str | None = None


def _bench_module(path: Path, name: str):
    """A bench script as a module (bench/ is not a package)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def example_cases() -> list[Case]:
    return [Case("peg_in_hole.spi", "examples", EXAMPLES / "peg_in_hole.spi", EXAMPLES / "peg_in_hole.toml"),
            Case("peg_in_hole.script", "examples", EXAMPLES / "peg_in_hole.script",
                 EXAMPLES / "peg_in_hole.script.toml"),
            Case("pick_and_place.spi", "examples", EXAMPLES / "pick_and_place.spi", EXAMPLES / "pick_and_place.toml"),
            Case("ur5e_pick_place.script", "examples", EXAMPLES / "ur5e_pick_place.script",
                 EXAMPLES / "ur5e_pick_place.script.toml")]


def experiment_cases(workdir: Path) -> list[Case]:
    """Experiment 3's program, a trial program of experiments 1 and 2 each (cupboard), and the
    learned-skills loop's program (its prior)."""
    cases = [Case("engine_block.spi", "experiments", EXPERIMENTS / "data" / "engine_block.spi",
                  EXPERIMENTS / "data" / "engine_block.toml")]
    cupboard = _bench_module(EXPERIMENTS / "cupboard.py", "spidp_bench_cupboard")
    for name, s in (("cupboard cup t0", cupboard.spec("cup", 0, 0, 0)),
                    ("cupboard wine_glass t2 free", cupboard.spec("wine_glass", 2, 1, 0, free_target=True))):
        folder = workdir / name.replace(" ", "_")
        folder.mkdir(parents=True, exist_ok=True)
        job = cupboard.trial_job(s, folder)
        cases.append(Case(name, "experiments", job.path, Path(job.options.config), job.source.text))
    loop = _bench_module(EXPERIMENTS / "learned_loop.py", "spidp_bench_learned_loop")
    folder = workdir / "learned_loop"
    folder.mkdir(parents=True, exist_ok=True)
    prog, cfg = loop.write_job_files(folder, 10, None)
    cases.append(Case("learned_loop prior", "experiments", prog, cfg))
    return cases


def _scene_toml(scene) -> str:
    """A scene of axis-aligned boxes as scene TOML (docs/scenes.md)."""
    lines = [f'name = "{scene.name.replace(" ", "_")}"', "", "[grid]", "resolution = 0.01",
             "bounds = [[-1.0, -1.0, -0.1], [1.0, 1.0, 1.2]]", ""]
    for o in scene.obstacles:
        p = o.pose_np[:3, 3]
        lines += ["[[obstacle]]", f'name = "{o.name}"', 'type = "box"',
                  f"size = [{', '.join(repr(float(s)) for s in o.size)}]",
                  f"position = [{', '.join(repr(float(x)) for x in p)}]", ""]
    return "\n".join(lines)


def safety_cases(workdir: Path, per_kind: int = 1, seed: int = 0) -> list[Case]:
    """bench/safety.py's problems as programs: a joint move to the start and a planned one to the
    goal, with the problem's tool, held object (a peg or a cup, held from the start; the box has
    no executor model and is left out) and scene. They are one-shot transfers: the output check's
    restart (the program run again from its end, a straight move back through the obstacle the
    plan went around) is off."""
    safety = _bench_module(ROOT / "bench" / "safety.py", "spidp_bench_safety")
    cases = []
    for i, p in enumerate(safety.problems(per_kind, seed)):
        folder = workdir / f"safety_{i}"
        folder.mkdir(parents=True, exist_ok=True)
        if p.kind in safety.SHIPPED:
            scene = EXAMPLES / "scenes" / f"{p.kind}.toml"
        else:
            scene = folder / "scene.toml"
            scene.write_text(_scene_toml(p.scene))
        tcp = float(p.robot.tcp_offset[2, 3])
        held = p.attachment.name if p.attachment is not None and p.attachment.name in ("peg", "cup") else None
        tool = '[robot.tool]\npreset = "parallel_gripper"\n' if tcp > 0.12 else ""
        task = f'[task]\nobject = "{held}"\nheld_at_start = true\n' if held else '[task]\nobject = "none"\n'
        fmt = lambda q: ", ".join(f"{float(x):.6f}" for x in q)  # noqa: E731
        text = (f"def safety_{i}():\n  set_tcp(p[0.0, 0.0, {tcp:.3f}, 0.0, 0.0, 0.0])\n"
                f"  movej([{fmt(p.start)}], a=1.4, v=1.05)\n  movej([{fmt(p.goal)}], a=1.4, v=1.05)\nend\n")
        prog, cfg = folder / "program.script", folder / "program.toml"
        prog.write_text(text)
        cfg.write_text(f'[scene]\nfile = "{scene}"\n\n[robot]\nmodel = "ur5"\nstart = [{fmt(p.start)}]\n\n'
                       f'{tool}\n{task}\n[optimizer]\niterations = 3\nseed = 0\n\n[plan]\n"movej[2]" = {{}}\n\n'
                       '[check]\nrestart = false\n')   # one transfer, not a cell's cycle: its way back is no motion of it
        cases.append(Case(f"safety {i} {p.kind}", "safety", prog, cfg))
    return cases


def smoke_case(workdir: Path) -> Case:
    """A planned joint move past the cupboard and a linear move, their speeds free, small enough
    for seconds."""
    prog, cfg = workdir / "smoke.script", workdir / "smoke.toml"
    prog.write_text("def smoke():\n  movej([1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)\n"
                    "  movej([2.6, -1.4, 1.6, -1.8, -1.5708, 1.0], a=1.4, v=1.05)\n"
                    "  movel(p[0.30, 0.30, 0.30, 0.0, 3.1416, 0.0], a=1.2, v=0.25)\nend\n")
    cfg.write_text(f'[scene]\nfile = "{EXAMPLES / "scenes" / "table_cupboard.toml"}"\n\n[robot]\nmodel = "ur5"\n\n'
                   '[optimizer]\niterations = 2\nseed = 0\n\n[planner]\nwaypoints = 16\n\n[plan]\n"movej[2]" = {}\n\n'
                   '[params."movel[1].v"]\nlower = 0.1\nupper = 0.5\n\n[params."movej[2].v"]\nlower = 0.5\nupper = 2.0\n')
    return Case("smoke", "smoke", prog, cfg)


# ------------------------------------------------------------------ predicted and executed
def predicted(job, result) -> list[tuple[str, str, float]]:
    """(label, statement, predicted duration s) of every executed statement, for the values the
    output holds: the report's per-motion prediction where the job gives one, else the shadow
    program run once more on those values."""
    import torch

    report = result.report or {}
    rows = report.get("predicted_statements")
    if rows:
        return [(r["label"], r["statement"], float(r["duration_s"])) for r in rows]
    world = job.world()
    values = {n: torch.as_tensor(v, dtype=torch.float64, device=world.start_q.device)[None]
              for n, v in result.values.items()}
    with torch.no_grad():
        traj = world.shadow.forward(values, world.start_q[None])
    return [(job.labels.get(b.stmt.index, b.stmt.name), b.stmt.name, float(traj.durations[0, j]))
            for j, b in enumerate(traj.statements)]


def executed(program, ex) -> list[tuple[str, str, float, bool]]:
    """(label, statement, executed duration s, success) of every executed statement; the moves of
    a via-point block count to the planned statement after them."""
    from spidp.params.find import call_labels

    return ex.statement_times(call_labels(program))


def align(pred: list, runs: list) -> list[float | None]:
    """Per predicted statement, the executed duration of the same statement (matched by label, in
    order; None where it did not run to its end or failed)."""
    out, k = [], 0
    for label, _, _ in pred:
        j = next((i for i in range(k, len(runs)) if runs[i][0] == label), None)
        if j is None:
            out.append(None)
            continue
        out.append(runs[j][2] if runs[j][3] else None)
        k = j + 1
    return out


def run_judge(judge: str, program, job, seed: int):
    """One run of ``program`` on a judge, with the job's robot, start, task and the config's
    function mappings (``[skills.map]``), as the output check runs it."""
    from spidp.executor import ExecutorConfig, execute
    from spidp.executor.callmap import CallMap

    world = job.world()
    kwargs = dict(seed=seed, robot=world.robot, start_q=world.start_q.cpu().numpy(),
                  config=ExecutorConfig(stop_on_failure=False),
                  mapping=CallMap.from_skills({n: s for n, s in job.skills.items() if n in job.mapped}))
    if judge == "mujoco":
        from spidp.executor.mujoco import execute_mujoco
        return execute_mujoco(program, world.scene, dict(world.task), **kwargs)
    return execute(program, world.scene, dict(world.task), **kwargs)


def error(pred: float, exe: float) -> float | None:
    """Relative error of the prediction, (predicted - executed) / executed; None for a zero time."""
    return (pred - exe) / exe if exe > 1e-9 else (0.0 if abs(pred) < 1e-9 else None)


def judge_case(case: Case, judges: list[str], seeds: int, iterations: int | None) -> dict:
    import spidp
    from spidp.lang.diagnostics import SpidpError

    t0 = time.time()
    options = spidp.JobOptions(config=case.config, iterations=iterations, write_program=False)
    try:
        job = spidp.load_job(case.program, options, text=case.text)
        result = job.optimize()
    except SpidpError as err:
        return {"program": case.name, "group": case.group, "rc": err.exit_code,
                "error": err.message.splitlines()[0]}
    world = job.world()
    pred = predicted(job, result)
    out_program = spidp.load_job(case.program, spidp.JobOptions(config=case.config, iterations=0),
                                 text=result.text).program
    row = {"program": case.name, "group": case.group, "rc": 0, "optimize_s": round(time.time() - t0, 1),
           "predicted_cycle_s": sum(p[2] for p in pred), "judges": {}}
    controller = (result.report or {}).get("controller_cycle_time_s")
    if controller is not None:
        row["controller_model_cycle_s"] = controller
    for judge in judges:
        runs = [run_judge(judge, out_program, job, seed) for seed in range(seeds)]
        per = [executed(out_program, ex) for ex in runs]
        ok = [bool(ex.success) for ex in runs]
        cycle = statistics.fmean(float(ex.cycle_time) for ex, good in zip(runs, ok) if good) if any(ok) \
            else statistics.fmean(float(ex.cycle_time) for ex in runs)
        aligned = [align(pred, r) for r in per]
        motions = []
        for j, (label, name, p) in enumerate(pred):
            times = [a[j] for a in aligned if a[j] is not None]
            if not times:
                motions.append({"label": label, "statement": name, "predicted_s": p, "executed_s": None,
                                "error": None, "kind": "missing"})
                continue
            e = statistics.fmean(times)
            kind = "contact" if name in CONTACT else "motion" if name in MOTIONS else "other"
            motions.append({"label": label, "statement": name, "predicted_s": p, "executed_s": e,
                            "error": error(p, e), "kind": kind})
        row["judges"][judge] = {"success": sum(ok), "runs": seeds, "executed_cycle_s": cycle,
                                "error": error(row["predicted_cycle_s"], cycle), "motions": motions,
                                "failures": sorted({_why(ex) for ex in runs if not ex.success})}
    return row


def _why(ex) -> str:
    if ex.first_contact is not None:
        return f"collision: {ex.first_contact.link} touches {ex.first_contact.obstacle}"
    failed = next((s for s in ex.statements if not s.success), None)
    return f"{failed.name} at line {failed.line} failed" if failed else "did not finish"


# ------------------------------------------------------------------ printing
def _pct(x: float | None) -> str:
    return "   -  " if x is None else f"{100 * x:+6.1f}%"


def print_row(row: dict) -> None:
    if row["rc"]:
        print(f"\n{row['program']}: exit {row['rc']}: {row['error']}")
        return
    head = f"\n{row['program']} ({row['group']}): predicted cycle {row['predicted_cycle_s']:.3f} s"
    if "controller_model_cycle_s" in row:
        head += f", controller model {row['controller_model_cycle_s']:.3f} s"
    print(head)
    judges = list(row["judges"])
    for judge in judges:
        j = row["judges"][judge]
        print(f"  {judge:<9} {j['success']}/{j['runs']} ok, executed {j['executed_cycle_s']:.3f} s (mean), "
              f"error {_pct(j['error'])}" + (f"  ({'; '.join(j['failures'])})" if j["failures"] else ""))
    print(f"  {'motion':<26} {'predicted':>9} " + " ".join(f"{j:>10} {'error':>7}" for j in judges))
    for k, m in enumerate(row["judges"][judges[0]]["motions"]):
        if m["kind"] == "other" and m["predicted_s"] < 1e-9:
            continue
        cells = []
        for judge in judges:
            mm = row["judges"][judge]["motions"][k]
            cells.append(f"{mm['executed_s']:10.3f} {_pct(mm['error'])}" if mm["executed_s"] is not None
                         else f"{'-':>10} {'':>7}")
        tag = " (contact)" if m["kind"] == "contact" else ""
        print(f"  {(m['label'] + tag):<26} {m['predicted_s']:9.3f} " + " ".join(cells))


def summary(rows: list[dict], judges: list[str]) -> dict:
    worst: dict = {}
    for judge in judges:
        progs = [(r["program"], r["judges"][judge]["error"]) for r in rows if not r["rc"] and judge in r["judges"]
                 and r["judges"][judge]["error"] is not None]
        mots = [(f"{r['program']}:{m['label']}", m["error"]) for r in rows if not r["rc"] and judge in r["judges"]
                for m in r["judges"][judge]["motions"] if m["kind"] == "motion" and m["error"] is not None
                and m["executed_s"] > 0.05]
        p = max(progs, key=lambda x: abs(x[1]), default=(None, None))
        m = max(mots, key=lambda x: abs(x[1]), default=(None, None))
        worst[judge] = {"program": p[0], "program_error": p[1], "motion": m[0], "motion_error": m[1],
                        "programs_within_target": sum(abs(e) <= TARGETS[judge] for _, e in progs),
                        "programs": len(progs),
                        "motions_within_10pct": sum(abs(e) <= TARGETS["motion"] for _, e in mots),
                        "motions": len(mots)}
    return worst


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="one small program, both judges, one seed (seconds)")
    ap.add_argument("--groups", default="examples,experiments,safety")
    ap.add_argument("--judges", default="kinematic,mujoco")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=None, help="SPI-DP iterations (default: each config's)")
    ap.add_argument("--only", default=None, help="run only the programs whose name contains this")
    ap.add_argument("--json", type=Path, default=None, help="also write every row as JSON here")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be 1 or more")
    judges = [j.strip() for j in args.judges.split(",") if j.strip()]
    if not set(judges) <= {"kinematic", "mujoco"}:
        ap.error("--judges: kinematic and/or mujoco")
    import torch
    torch.set_num_threads(1)
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="spidp-fidelity-") as tmp:
        work = Path(tmp)
        if args.smoke:
            cases, seeds = [smoke_case(work)], 1
        else:
            groups = {g.strip() for g in args.groups.split(",")}
            cases = ((example_cases() if "examples" in groups else [])
                     + (experiment_cases(work) if "experiments" in groups else [])
                     + (safety_cases(work) if "safety" in groups else []))
            seeds = args.seeds
        if args.only:
            cases = [c for c in cases if args.only in c.name]
        rows = []
        for case in cases:
            row = judge_case(case, judges, seeds, args.iterations)
            print_row(row)
            sys.stdout.flush()
            rows.append(row)
    out = {"programs": len(rows), "seeds": seeds, "judges": judges, "targets": TARGETS,
           "wall_s": round(time.time() - t0, 1), "worst": summary(rows, judges),
           "per_program": {r["program"]: ({j: {"error": r["judges"][j]["error"], "success": r["judges"][j]["success"]}
                                           for j in r["judges"]} if not r["rc"] else {"rc": r["rc"]}) for r in rows}}
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float) + "\n")
    print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    main()
