"""The optimizing part of ``spidp-transpile``: build the job, run SPI-DP, check, report.

After optimization every planned motion of the best result is re-checked with the exact
collision checker (independent of the SDF the planner used); a motion that is not
collision-free makes the run fail with exit code 3, and the report (if asked for) is written
with ``"status": "infeasible"`` so nothing is mistaken for a result. A collision-free planned
motion gets a generated via-point block in the output (``planned_blocks``, ``spidp.viapoints``).
"""
from __future__ import annotations

import argparse
from pathlib import Path
import json
import sys
from typing import Any

import torch

from spidp.emit.blocks import Block
from spidp.lang.diagnostics import ConfigError, InfeasibleError
from spidp.optimize.optimizer import OptimizationResult, optimize
from spidp.app.job import Job, prepare
from spidp.lang.source import encode_text, write_atomic


DECIMALS = 6  # optimized values are written with at most 6 decimals (1 um, 1 urad, 1 uN)


def rounded(values: list[float], bounds) -> list[float]:
    """Values rounded to ``DECIMALS`` and kept inside their bounds: the optimizer's digits past
    a micrometre are noise, and a shorter literal is easier to review."""
    lo, hi = bounds
    return [min(max(round(v, DECIMALS), a), b) for v, a, b in zip(values, lo, hi)]


def parse_weights(items: list[str]) -> dict[str, float]:
    weights = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            weights[name.strip()] = float(value) if sep else 1.0
        except ValueError:
            raise ConfigError(f"--objective {item!r}: the weight must be a number (NAME=WEIGHT)") from None
    return weights


def optimize_program(program, config, args: argparse.Namespace, params
                     ) -> tuple[dict[str, list[float]], list[Block]]:
    """Run SPI-DP; return the new value of every free parameter and the generated via-point
    blocks of the planned motions (``(marker, body, offset of the statement)``, see
    ``spidp.viapoints``)."""
    overrides: dict[str, Any] = {}
    for key in ("iterations", "starts", "seed", "lr"):
        if getattr(args, key, None) is not None:
            overrides[key] = getattr(args, key)
    overrides["progress"] = not getattr(args, "no_progress", False) and sys.stderr.isatty()
    job = prepare(program, config, getattr(args, "scene", None), parse_weights(args.objective),
                  getattr(args, "device", "cpu"), overrides)
    result = optimize(job.shadow, job.free, job.start_q, job.weights, job.objectives, job.optimizer)
    result.values = {name: rounded(v, p.bounds) for p in job.free for name, v in [(p.name, result.values[p.name])]}
    traj = _best_trajectory(job, result)
    checks = check_planned(job, result, traj)
    bad = [c for c in checks if not c["collision_free"]]
    blocks = [] if bad else planned_blocks(job, result, traj, checks)
    if getattr(args, "report", None):
        write_report(args.report, job, result, checks, "infeasible" if bad else "ok")
    print(summary(job, result, checks), file=sys.stderr)
    if getattr(args, "plot", None):
        from spidp.app.plots import write_plots
        out_dir = Path(args.plot)
        out_dir.mkdir(parents=True, exist_ok=True)
        write_plots(out_dir, job, result)
    if getattr(args, "viz", None):
        from spidp.app.viz import write_viz
        write_viz(Path(args.viz), job, result)
    if bad:
        c = bad[0]
        raise InfeasibleError(f"the planned motion {c['statement']} (line {c['line']}) is not collision-free "
                              f"by the exact checker: {c['contact']}",
                              notes=["no output was written" + (f"; partial report in {args.report}"
                                                                if getattr(args, "report", None) else "")])
    return result.values, blocks


def _best_trajectory(job: Job, result: OptimizationResult):
    values = {name: torch.as_tensor(v, dtype=torch.float64, device=job.start_q.device)[None]
              for name, v in result.values.items()}
    with torch.no_grad():
        return job.shadow.forward(values, job.start_q[None])


def check_planned(job: Job, result: OptimizationResult, traj=None) -> list[dict]:
    """Exact-checker verdict of every planned motion of the best result."""
    if job.scene is None:
        return []
    from spidp.planner.checker import check_trajectory

    traj = _best_trajectory(job, result) if traj is None else traj
    out = []
    for b, seg in zip(traj.statements, traj.segments):
        if seg.plan is None:
            continue
        res = check_trajectory(job.shadow.ctx.robot, job.scene, seg.q[0].cpu(), attachment=seg.end.attachment)
        contact = res.first_contact
        out.append({"statement": b.stmt.name, "line": b.stmt.line, "index": b.stmt.index,
                    "collision_free": bool(res.collision_free), "min_distance_m": float(res.min_distance),
                    "planner_iterations": seg.plan[0].iterations, "planner_stop": seg.plan[0].stop_reason,
                    "contact": None if contact is None else f"{contact.link} touches {contact.obstacle}"})
    return out


UR_DEFAULT_A, UR_DEFAULT_V = 1.4, 1.05  # movej defaults of URScript (rad/s^2, rad/s)


def _scalar(value, default: float) -> float:
    if value is None:
        return default
    if isinstance(value, torch.Tensor):
        return float(value.flatten()[0]) if value.numel() else default
    try:
        return float(value)
    except (TypeError, ValueError):
        return default


def planned_blocks(job: Job, result: OptimizationResult, traj, checks: list[dict]
                   ) -> list[Block]:
    """One generated via-point block per planned statement of the best result (its first
    execution where a statement runs more than once); adds the via-point figures to ``checks``."""
    if job.scene is None:
        return []  # no scene: nothing to check the via-points against, the program stays as it is
    from spidp.params.find import call_labels
    from spidp.emit.viapoints import body_for, marker, via_points

    labels = call_labels(job.program)
    calls = list(job.program.calls())
    values = {name: torch.as_tensor(v, dtype=torch.float64, device=job.start_q.device)[None]
              for name, v in result.values.items()}
    blocks, seen = [], set()
    by_index = {c["index"]: c for c in checks}
    for b, seg in zip(traj.statements, traj.segments):
        if seg.plan is None or b.stmt.index in seen or b.stmt.index not in labels:
            continue
        seen.add(b.stmt.index)
        # a tool-space statement (movel, Transfer) would run its last stretch as an unchecked straight
        # line: its goal becomes the last via-point, so the statement itself covers no distance
        include_goal = not getattr(b.skill, "joint_space", True)
        vp = via_points(job.shadow.ctx.robot, job.scene, seg.q[0].cpu(), attachment=seg.end.attachment,
                        include_goal=include_goal)
        args = job.shadow.arguments(b, values)
        a = round(_scalar(args.get("a"), UR_DEFAULT_A), DECIMALS)
        v = round(_scalar(args.get("v"), UR_DEFAULT_V), DECIMALS)
        label = labels[b.stmt.index]
        blocks.append(Block(marker(label), body_for(job.program.language, vp, a, v), calls[b.stmt.index].span.start))
        check = by_index.get(b.stmt.index)
        if check is not None:
            check["via_points"] = {"block": marker(label), "count": int(len(vp.q)),
                                   "planned_waypoints": vp.n_planned, "kept": vp.kept,
                                   "blend_radii_m": [round(float(r), DECIMALS) for r in vp.radii],
                                   "blended_min_distance_m": vp.min_distance,
                                   "blended_collision_free": vp.collision_free,
                                   "halvings": vp.halvings}
    return blocks


def write_report(path: str, job: Job, result: OptimizationResult, checks: list[dict], status: str) -> None:
    params = []
    for p in job.params:
        after = result.values.get(p.name)
        params.append({"name": p.name, "kind": p.kind, "unit": p.unit, "free": p.free,
                       "before": p.initial() if p.literals else p.value, "after": after if after is not None
                       else (p.initial() if p.literals else p.value), "bounds": p.bounds})
    report = {
        "status": status,
        "program": job.program.source.name,
        "objective": {"weights": job.weights, "before": result.objective_before, "after": result.objective_after,
                      "terms_before": result.terms_before, "terms_after": result.terms_after},
        "predicted_cycle_time_s": {"before": result.cycle_time_before, "after": result.cycle_time_after},
        "predicted_success": {"before": result.success_before, "after": result.success_after},
        "planned_motions": checks,
        "min_clearance_m": min((c["min_distance_m"] for c in checks), default=None),
        "iterations": result.iterations, "best_start": result.best_start,
        "stop_reason": result.stop_reason, "wall_s": result.wall_s,
        "history": result.history, "parameters": params,
    }
    write_atomic(path, encode_text(json.dumps(report, indent=2) + "\n"))


def summary(job: Job, result: OptimizationResult, checks: list[dict]) -> str:
    rows = [("", "before", "after"),
            ("objective", f"{result.objective_before:.4g}", f"{result.objective_after:.4g}"),
            ("cycle time (s)", f"{result.cycle_time_before:.3f}", f"{result.cycle_time_after:.3f}"),
            ("success", f"{result.success_before:.3f}", f"{result.success_after:.3f}")]
    for name in result.terms_before:
        rows.append((f"  {name}", f"{result.terms_before[name]:.4g}", f"{result.terms_after[name]:.4g}"))
    for name, after in result.values.items():
        before = result.initial[name]
        fmt = lambda v: ", ".join(f"{x:.5g}" for x in v)  # noqa: E731
        rows.append((name, fmt(before), fmt(after)))
    for c in checks:
        rows.append((f"clearance {c['statement']}@{c['line']} (m)", "", f"{c['min_distance_m']:.4f}"))
        vp = c.get("via_points")
        if vp is not None:
            rows.append((f"  via-points ({vp['planned_waypoints']} planned)", "", f"{vp['count']}, "
                         f"blended clearance {vp['blended_min_distance_m']:.4f}"))
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ["  ".join(cell.ljust(w[i]) for i, cell in enumerate(r)).rstrip() for r in rows]
    lines.append(f"{result.iterations} iterations, stop: {result.stop_reason}, {result.wall_s:.1f} s, "
                 f"best start {result.best_start}")
    return "\n".join(lines)
