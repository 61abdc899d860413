"""``spidp-train``: fit a skill's residual model (spidp.residual) to recordings.

    spidp-train SKILL --data DIR --out MODEL [--epochs N] [--val-frac F] [--seed S]
    spidp-train --generate PROGRAM --scene SCENE --data DIR [--seeds N] [--vary NAME=LO:HI ...]
                [--start Q] [--executor kinematic|mujoco]

Training prints a tqdm progress bar with the per-epoch train/validation losses, then a table of
the held-out prediction errors of the prior alone and of prior + residual, and a final JSON line.
The same data and seed give the same model. See docs/learned-skills.md.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from spidp.lang.diagnostics import ConfigError, SpidpError
from spidp.app.recordings import load_samples
from spidp.params.defaults import HOME_Q
from spidp.shadow.residual import (SIDECAR_FORMAT, ResidualModel, errors, make_batch, numeric_slots, save_model)
from spidp.app.cli import Parser
from spidp.app.job import tool_offset_vector
from spidp.executor.core import ExecutorConfig, default_robot, kinematic_world, run_program, task_of
from spidp.executor.mujoco import MujocoWorld
from spidp.executor.rtde import write_rtde_csv
from spidp.lang.numfmt import format_like
from spidp.lang.splice import Edit, splice
from spidp.params.find import scan_parameters
from spidp.planner.lie import pose_to_vec, vec_to_pose
from spidp.planner.scene import load_scene
from spidp.plugins import manager as plugins


# ---------------------------------------------------------------- data generation
def _parse_program(path: Path, text: str):
    return plugins.frontend_for(path).parse(text, str(path))


EXECUTORS = ("kinematic", "mujoco")


def _backend(executor: str, robot, start_q, scene, task: dict, seed: int, dt: float, config):
    """The world a recording runs in: the kinematic executor's or MuJoCo's (the ``sim`` extra)."""

    if executor == "kinematic":
        return kinematic_world(robot, start_q, scene, task, seed, dt, config)
    if executor == "mujoco":
        return MujocoWorld(robot, start_q, scene, task, seed, dt)
    raise ConfigError(f"unknown executor {executor!r}", notes=[f"executors: {', '.join(EXECUTORS)}"])


def _program_robot(program):
    """The default arm with the program's own TCP offset (its first literal ``set_tcp``) from the
    start: a world that holds an object at the TCP from the first cycle (MuJoCo's peg) holds it there."""

    tcp = tool_offset_vector(program, None)
    robot = default_robot()
    return robot if tcp is None else robot.with_tcp(vec_to_pose(torch.tensor(tcp, dtype=torch.float64)))


def _numeric_args(args) -> dict[str, Any]:
    """The numbers among a statement's evaluated arguments (a slot computed at run time is left out)."""
    out: dict[str, Any] = {}
    for k in args:
        try:
            v = args[k]
        except Exception:       # spidp.executor.interpreter.Unevaluable: computed at run time
            continue
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[k] = float(v)
        elif isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
            out[k] = [float(x) for x in v]
    return out


def record_dataset(program: str | Path, scene=None, task: dict | None = None, seeds: Sequence[int] = range(8),
                   out_dir: str | Path = "recordings", vary: Mapping[str, tuple[float, float]] | None = None,
                   start_q=None, robot=None, executor: str = "kinematic", dt: float = 0.008) -> list[Path]:
    """Run ``program`` once per seed on an executor and write ``out_dir/run_SEED.csv`` + ``.json``.

    ``executor`` is ``"kinematic"`` (spidp.executor's world) or ``"mujoco"`` (the MuJoCo judge);
    both run the shared statement semantics (``spidp.executor.core.run_program``). ``vary`` maps
    a parameter (a variable bound to a literal, as ``--list-params`` names it) to a range
    ``(lo, hi)``: each run draws every element uniformly from it with
    ``numpy.random.default_rng(seed)``. The sidecar lists every executed statement with its
    evaluated arguments (numbers only) and success, the TCP offset the program set and the executor."""

    if executor not in EXECUTORS:
        raise ConfigError(f"unknown executor {executor!r}", notes=[f"executors: {', '.join(EXECUTORS)}"])
    path = Path(program)
    text = path.read_text()
    base = _parse_program(path, text)
    params = {p.name: p for p in scan_parameters(base)}
    for name in vary or {}:
        if name not in params or not params[name].literals:
            raise ConfigError(f"--vary {name}: not a literal parameter of {path}",
                              notes=[f"parameters: {', '.join(sorted(params))}"])
    task = task_of(scene, task)
    robot = robot or _program_robot(base)
    start_q = tuple(float(x) for x in (start_q if start_q is not None else HOME_Q))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = ExecutorConfig()
    written = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        edits, drawn = [], {}
        for name, (lo, hi) in (vary or {}).items():
            vals = [float(rng.uniform(lo, hi)) for _ in params[name].literals]
            drawn[name] = vals if len(vals) > 1 else vals[0]
            edits += [Edit(lit.span, format_like(lit.text, v, is_int=False))
                      for lit, v in zip(params[name].literals, vals)]
        prog = _parse_program(path, splice(text, edits)) if edits else base
        backend = _backend(executor, robot, start_q, scene, task, int(seed), dt, config)
        ex, interp = run_program(prog, backend, robot, start_q, task, scene, config, None, int(seed))
        calls = list(prog.calls())
        stmts = [{"record": ri, "index": rec.index, "name": rec.name, "line": rec.line, "success": bool(rec.success),
                  "args": _numeric_args(interp.bind_args(calls[rec.index])) if 0 <= rec.index < len(calls) else {}}
                 for ri, rec in enumerate(ex.statements)]
        csv_path = out / f"run_{int(seed):04d}.csv"
        write_rtde_csv(csv_path, ex)
        tcp = pose_to_vec(torch.as_tensor(interp.robot.tcp_offset, dtype=torch.float64)).tolist()
        side = {"format": SIDECAR_FORMAT, "program": str(path), "executor": executor, "seed": int(seed),
                "start_q": list(start_q), "dt": dt, "task": task, "vary": drawn,
                "tcp": tcp if any(abs(v) > 1e-12 for v in tcp) else None, "statements": stmts}
        csv_path.with_suffix(".json").write_text(json.dumps(side, indent=1, default=float))
        written.append(csv_path)
    return written


# ---------------------------------------------------------------- training
def _split(n_files: list[str], val_frac: float, seed: int) -> set[str]:
    names = sorted(set(n_files))
    order = np.random.default_rng(seed).permutation(len(names))
    n_val = max(1, int(round(val_frac * len(names)))) if len(names) > 1 else 0
    return {names[i] for i in order[:n_val]}


def _stats(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    flat = x.reshape(-1, x.shape[-1])
    return flat.mean(0), flat.std(0).clamp_min(1e-6) if flat.shape[0] > 1 else torch.ones(flat.shape[-1])


def train(skill, skill_name: str, data_dir: str | Path, epochs: int = 200, val_frac: float = 0.25, seed: int = 0,
          lr: float = 0.01, hidden: int = 16, samples: int = 16, weight_decay: float = 1e-2,
          progress: bool = True) -> tuple[ResidualModel, dict]:
    """Train a residual for ``skill`` on the recordings of ``data_dir``; returns the model and a
    report with the held-out errors of the prior (``prior``) and of prior + residual (``residual``)."""


    torch.manual_seed(seed)
    data = load_samples(data_dir, skill, skill_name, samples=samples)
    if not data:
        raise ConfigError(f"{data_dir}: the recordings contain no {skill_name} statement")
    val_files = _split([s.file for s in data], val_frac, seed)
    tr = [s for s in data if s.file not in val_files] or data
    va = [s for s in data if s.file in val_files]
    layout = []
    for name in numeric_slots(skill, skill_name):
        size = max(len(s.args[name]) if isinstance(s.args[name], list) else 1 for s in data)
        layout.append([name, size])
    horizon = 1.5 * max(max(s.duration for s in data), max(float(s.prior.duration) for s in data))
    res_pos = np.concatenate([(s.pos - s.start) - (s.prior.tcp[0, :, :3, 3].numpy() - s.start) for s in tr])
    res_w = np.concatenate([s.wrench - s.prior.wrench[0].numpy() for s in tr])
    config = {"skill": skill_name, "args": layout, "hidden": int(hidden), "samples": int(samples),
              "horizon": float(horizon), "pos_scale": float(max(res_pos.std(), 1e-5)),
              "wrench_scale": float(max(res_w.std(), 1e-3)), "seed": int(seed)}
    model = ResidualModel(config)
    btr = make_batch(model, tr)
    mean, std = _stats(btr.feats)
    model.feat_mean.copy_(mean)
    model.feat_std.copy_(std)
    bva = make_batch(model, va) if va else None
    ps, ws = config["pos_scale"] * 1000.0, config["wrench_scale"]

    def loss_of(b):
        e = errors(b, horizon, model)
        return e["pos_mse_mm2"] / ps ** 2 + e["wrench_mse_N2"] / ws ** 2 + e["eos_bce"] + e["success_bce"]

    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    history = []
    bar = tqdm(range(epochs), desc=f"train {skill_name}", disable=not progress, file=sys.stderr)
    for epoch in bar:
        model.train()
        opt.zero_grad()
        loss = loss_of(btr)
        loss.backward()
        opt.step()
        with torch.no_grad():
            vloss = float(loss_of(bva)) if bva is not None else float("nan")
        history.append((loss.item(), vloss))
        bar.set_postfix(train=f"{loss.item():.4f}", val=f"{vloss:.4f}")
    model.eval()
    held = bva if bva is not None else btr
    with torch.no_grad():
        prior = {k: float(v) for k, v in errors(held, horizon).items()}
        resid = {k: float(v) for k, v in errors(held, horizon, model).items()}
    report = {"skill": skill_name, "train_statements": len(tr), "heldout_statements": len(va),
              "heldout_files": sorted(val_files), "epochs": epochs, "seed": seed,
              "final_train_loss": history[-1][0] if history else None,
              "final_val_loss": history[-1][1] if history else None, "prior": prior, "residual": resid}
    return model, report


def format_table(report: dict) -> str:
    keys = ["traj_mse", "pos_mse_mm2", "wrench_mse_N2", "eos_bce", "success_bce"]
    lines = [f"held-out prediction error, {report['skill']} ({report['heldout_statements']} statements)",
             f"{'':16}" + "".join(f"{k:>15}" for k in keys)]
    for label, key in (("prior", "prior"), ("prior+residual", "residual")):
        lines.append(f"{label:16}" + "".join(f"{report[key][k]:15.4f}" for k in keys))
    return "\n".join(lines)


# ---------------------------------------------------------------- command line
def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="spidp-train", description="Train a shadow skill's residual model on "
                                "recordings, or generate recordings with the executor (--generate).")
    p.add_argument("skill", nargs="?", metavar="SKILL", help="skill (statement name), e.g. SpiralSearch")
    p.add_argument("--data", required=True, metavar="DIR", help="folder of RTDE CSV recordings + JSON sidecars")
    p.add_argument("--out", metavar="MODEL", help="model file to write")
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--val-frac", type=float, default=0.25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--hidden", type=int, default=16)
    p.add_argument("--weight-decay", type=float, default=1e-2)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--generate", metavar="PROGRAM", help="write recordings of PROGRAM to --data instead")
    p.add_argument("--scene", help="scene file for --generate (its [task] table is the task)")
    p.add_argument("--seeds", type=int, default=16, help="runs for --generate (seeds 0..N-1)")
    p.add_argument("--vary", action="append", default=[], metavar="NAME=LO:HI",
                   help="for --generate: draw parameter NAME uniformly from [LO, HI] per run")
    p.add_argument("--start", metavar="Q", help="for --generate: start joints, comma-separated (default UR5 home)")
    p.add_argument("--executor", choices=EXECUTORS, default="kinematic",
                   help="for --generate: the executor that records (mujoco needs the sim extra)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.generate:
            return _generate(args)
        if not args.skill or not args.out:
            parser.error("SKILL and --out are required (or --generate PROGRAM)")
        if not 0.0 <= args.val_frac < 1.0:
            parser.error("--val-frac must lie in [0, 1)")
        if args.epochs < 1:
            parser.error("--epochs must be at least 1")
        skills = {name: reg.skill for name, reg in plugins.skills().items()}
        if args.skill not in skills:
            raise ConfigError(f"unknown skill {args.skill!r}", notes=[f"skills: {', '.join(sorted(skills))}"])
        model, report = train(skills[args.skill], args.skill, args.data, epochs=args.epochs,
                              val_frac=args.val_frac, seed=args.seed, lr=args.lr, hidden=args.hidden, weight_decay=args.weight_decay,
                              progress=not args.no_progress)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        save_model(model, args.out)
        report["model"] = str(args.out)
        print(format_table(report))
        print(json.dumps(report, sort_keys=True))
        return 0
    except SpidpError as err:
        print(err.render(), file=sys.stderr)
        return err.exit_code


def _generate(args) -> int:
    scene = None
    if args.scene:
        scene = load_scene(args.scene)
    vary = {}
    for item in args.vary:
        try:
            name, rng = item.split("=", 1)
            lo, hi = (float(x) for x in rng.split(":"))
        except ValueError:
            raise ConfigError(f"--vary {item!r}: expected NAME=LO:HI") from None
        vary[name] = (lo, hi)
    start = [float(x) for x in args.start.split(",")] if args.start else None
    files = record_dataset(args.generate, scene, None, range(args.seeds), args.data, vary, start_q=start,
                           executor=args.executor)
    print(json.dumps({"recordings": len(files), "data": str(args.data), "executor": args.executor}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
