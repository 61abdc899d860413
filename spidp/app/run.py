"""Running a job: SPI-DP, the checks, the via-point blocks and every output, in memory.

``run_job`` optimizes the free parameters through the shadow program, certifies every planned
motion of the best result (``spidp.planner.certify``, independent of the SDF the planner used),
writes each planned motion's via-points as a generated block (the executed blended path within
its tolerance of the plan, ``spidp.emit.viapoints``), renders the output text, and then checks
every motion of that output as the controller will run it (``spidp.executor.motions``: joint
moves, TCP lines through IK, blended via-point blocks, with the tool and the held object). A
motion that is not collision-free, or that the controller cannot run, raises ``InfeasibleError``
(exit 3) at its statement unless the user accepted it (``--accept-collision``). Then the report,
the plots and the 3D view are rendered. Nothing is written to disk here: ``JobResult.write()``
(``spidp.app.result``) commits all outputs together, and only a run that succeeded has a result.
"""
from __future__ import annotations

from dataclasses import replace

import torch

from spidp.app import report as rep
from spidp.app.job import Job
from spidp.app.plots import plot_files
from spidp.app.result import DECIMALS, JobResult, rounded
from spidp.app.viz import viz_html
from spidp.app.world import World
from spidp.emit.blocks import Block
from spidp.emit.viapoints import body_for, marker, via_points
from spidp.emit.writer import render
from spidp.executor import ExecutorConfig, execute
from spidp.executor.callmap import CallMap
from spidp.executor.motions import check_motions, nominal_task
from spidp.executor.paths import CheckSettings
from spidp.lang.diagnostics import InfeasibleError
from spidp.optimize.optimizer import OptimizerConfig, optimize
from spidp.params.defaults import movej_defaults
from spidp.params.find import call_labels
from spidp.planner.certify import certify_path
from spidp.plugins.manager import frontend_for
from spidp.shadow.blends import DT


def run_job(job: Job, world: World) -> JobResult:
    """SPI-DP on ``job`` in ``world``, the checks, the via-point blocks and every output (see the
    module docstring); a job with nothing to optimize is ``spidp.app.result.unchanged``."""
    progress = job.progress
    settings = dict(job.optimizer)
    if not job.free:
        settings["iterations"] = 0     # nothing to optimize: one evaluation plans and checks the motions

    def step(done: int, total: int, figures: dict[str, float]) -> None:
        progress.step(done, total, f"objective {figures['objective']:.4g}")

    phase = (f"optimize ({settings['iterations']} iterations)" if settings["iterations"]
             else "plan and evaluate the program" if job.planned else "evaluate the program")
    with progress.phase(phase):
        result = optimize(world.shadow, job.free, world.start_q, job.weights, world.objectives,
                          OptimizerConfig(**settings, on_iteration=step))
    result.values = {p.name: rounded(result.values[p.name], p.bounds) for p in job.free}
    values = {name: torch.as_tensor(v, dtype=torch.float64, device=world.start_q.device)[None]
              for name, v in result.values.items()}
    with progress.phase("certify the planned motions"):
        with torch.no_grad():
            traj = world.shadow.forward(values, world.start_q[None])
        checks = check_planned(job, world, traj)
    bad = [c for c in checks if not c["collision_free"] and c["label"] not in job.accept]
    if bad:
        c = bad[0]
        raise InfeasibleError(f"{c['label']} is not collision-free: {c['contact']}",
                              source=job.source, span=c["span"],
                              notes=[f"planned with {c['planner_iterations']} planner iterations "
                                     f"({c['planner_stop']}); more waypoints, a demonstration or a looser "
                                     f"bound may let the planner find a way",
                                     f"--accept-collision {c['label']} accepts it (the report says so)",
                                     "no output was written"])
    with progress.phase("via-points of the planned motions"):
        blocks = planned_blocks(job, world, traj, values, checks)
    text = render(job.program, job.params, result.values, blocks)
    with progress.phase("check every motion of the output"):
        # --iterations 0 changes nothing: the program's collisions are reported, not refused
        motions = check_output(replace(job, accept=frozenset(job.labels.values())) if job.check_only else job, world,
                               text)
    with progress.phase("report"):
        predicted = predicted_statements(job, traj, checks)
        timing = {"predicted_cycle_time_s": sum(p["duration_s"] for p in predicted), "statements": predicted,
                  "controller": controller_timing(job, world, text, predicted)}
        out = JobResult(job, text, result.values, blocks, result, checks, motions=motions, timing=timing)
        out.report = rep.report(job, world, result, checks, motions, timing)
        out.summary = rep.summary(job, world, result, checks, motions, timing)
    if job.outputs.plot is not None:
        with progress.phase("plots"):
            out.extra_files.update({job.outputs.plot / name: data
                                    for name, data in plot_files(job, world, result).items()})
    if job.outputs.viz is not None:
        with progress.phase("3D page"):
            out.extra_files[job.outputs.viz] = viz_html(job, world, text, motions)
    return out


def check_planned(job: Job, world: World, traj) -> list[dict]:
    """The certified verdict on every planned motion of the best result, as planned (its
    waypoints joined by straight joint moves)."""
    if world.scene is None:
        return []

    calls = list(job.program.calls())
    out = []
    for b, seg in zip(traj.statements, traj.segments):
        if seg.plan is None:
            continue
        cert = certify_path(world.robot, world.scene, seg.q[0].cpu(), attachment=seg.end.attachment)
        label = job.labels.get(b.stmt.index, b.stmt.name)
        out.append({"label": label, "statement": b.stmt.name, "line": b.stmt.line, "index": b.stmt.index,
                    "span": calls[b.stmt.index].span, "planned": True,
                    "collision_free": bool(cert.collision_free), "min_distance_m": float(cert.min_clearance),
                    "accepted": label in job.accept and not cert.collision_free,
                    "planner_iterations": seg.plan[0].iterations, "planner_stop": seg.plan[0].stop_reason,
                    "contact": None if cert.collision_free else cert.describe()})
    return out


def check_settings(job: Job):
    """The output check's ``[check]`` keys (``spidp.executor.paths.CheckSettings``)."""

    section = job.config.section("check") if job.config is not None else {}
    keys = {k: section[k] for k in ("restart", "max_paths", "max_iterations") if k in section}
    return CheckSettings(**keys)


def check_output(job: Job, world: World, text: str) -> list:
    """Every motion of the output program from every start the controller can reach it in,
    certified (``spidp.executor.motions.check_motions``); raises ``InfeasibleError`` at the first
    one that collides or cannot run, unless it is accepted, and with ``--require-certified`` at
    the first one that is not certified."""
    if world.scene is None:
        return []

    program = frontend_for(job.path, job.options.frontend).parse(text, str(job.path))
    mapping = CallMap.from_skills({n: s for n, s in job.skills.items() if n in job.mapped})
    motions = check_motions(program, world.robot, world.scene, world.task, start_q=world.start_q, mapping=mapping,
                            settings=check_settings(job))
    refs = {label: i for i, label in job.labels.items()}
    calls = list(job.program.calls())
    section = job.config.section("check") if job.config is not None else {}
    require = job.options.require_certified or bool(section.get("require_certified", False))
    for m in motions:
        span = calls[refs[m.label]].span if m.label in refs else None
        where = dict(source=job.source if span else None, span=span, path=str(job.path))
        if m.not_certified is not None:
            if require and m.label not in job.accept:
                raise InfeasibleError(f"{m.label} is not certified: {m.not_certified}", **where,
                                      notes=["--require-certified (or [check] require_certified) makes a motion "
                                             "the check cannot certify an error",
                                             "no output was written"])
            continue
        if m.ok or (not m.checked and m.feasible) or m.label in job.accept:
            continue
        why = m.contact if m.contact else m.describe()
        notes = [f"plan it: [plan] \"{m.label}\" = {{}} in the config, or # spidp: plan "
                 f"{m.label} in the program" if not m.planned else
                 "the via-point block of this planned motion collides: more planner "
                 "waypoints or a smaller [check] tolerance may help",
                 f"--accept-collision {m.label} accepts it (the report says so)",
                 "no output was written"]
        if m.starts:
            notes.insert(0, f"certified {m.starts[0]}")
        if m.alternative is not None:
            notes.insert(0, m.alternative_note())
        raise InfeasibleError(f"{m.label} is not collision-free: {why}" if m.feasible else
                              f"{m.label} cannot run: {why}", **where, notes=notes)
    return motions


def _scalar(value, default: float) -> float:
    if value is None:
        return default
    if hasattr(value, "numel"):
        return float(value.flatten()[0]) if value.numel() else default
    try:
        return float(value)
    except (TypeError, ValueError):
        return default


def planned_blocks(job: Job, world: World, traj, values, checks: list[dict]) -> list[Block]:
    """One generated via-point block per planned statement of the best result (its first
    execution where a statement runs more than once): the via-chain the shadow program chose and
    timed (``SkillOutput.via``), certified and, where it touches, repaired
    (``spidp.emit.viapoints``). Adds the via-point figures to ``checks``: among them
    ``predicted_s``, the time of the written chain as the controller runs it, and its stops."""
    if world.scene is None:
        return []  # no scene: nothing to check the via-points against, the program stays as it is

    default_a, default_v = movej_defaults()
    calls = list(job.program.calls())
    blocks, seen = [], set()
    by_index = {c["index"]: c for c in checks}
    for b, seg in zip(traj.statements, traj.segments):
        if seg.plan is None or b.stmt.index in seen or b.stmt.index not in job.labels:
            continue
        seen.add(b.stmt.index)
        # a tool-space statement (movel, Transfer) would run its last stretch as an unchecked straight
        # line: its goal becomes the last via-point, so the statement itself covers no distance; its
        # via-points are joint moves, at movej's defaults (its own v and a are m/s)
        joint_space = getattr(b.skill, "joint_space", True)
        args = world.shadow.arguments(b, values)
        a, v = (round(_scalar(args.get("a"), default_a), DECIMALS), round(_scalar(args.get("v"), default_v), DECIMALS)) \
            if joint_space else (default_a, default_v)
        chain = seg.via[0] if seg.via else None
        final_r = float(chain.radii[-1]) if chain is not None else 0.0
        tolerance = chain.tolerance if chain is not None else float(b.stmt.options.get("tolerance", job.tolerance))
        vp = via_points(world.robot, world.scene, seg.q[0].cpu(), attachment=seg.end.attachment,
                        include_goal=not joint_space, tolerance=tolerance, v=v, a=a, chain=chain, final_r=final_r)
        label = job.labels[b.stmt.index]
        blocks.append(Block(marker(label), body_for(job.program.language, vp, a, v), calls[b.stmt.index].span.start))
        check = by_index.get(b.stmt.index)
        if check is not None:
            check["via_points"] = {"block": marker(label), "count": int(len(vp.q)),
                                   "planned_waypoints": vp.n_planned, "kept": vp.kept,
                                   "blend_radii_m": [round(float(r), DECIMALS) for r in vp.radii],
                                   "blended_min_distance_m": vp.min_distance,
                                   "blended_collision_free": vp.collision_free,
                                   "max_deviation_m": vp.max_deviation, "tolerance_m": vp.tolerance,
                                   "halvings": vp.halvings, "notes": list(vp.notes),
                                   "a": a, "v": v, "predicted_s": vp.duration + (0.0 if joint_space else DT),
                                   "stops": vp.stops}
    return blocks


def predicted_statements(job: Job, traj, checks: list[dict]) -> list[dict]:
    """Every executed statement of the best result with its predicted duration: the shadow
    program's, a planned statement's that of its written via-point block and itself
    (``planned_blocks``' ``predicted_s``)."""
    written = {c["index"]: c["via_points"]["predicted_s"] for c in checks if "via_points" in c}
    out, t, seen = [], 0.0, set()
    for j, b in enumerate(traj.statements):
        d = float(traj.durations[0, j])
        planned = b.stmt.index in written and b.stmt.index not in seen
        if planned:
            d = float(written[b.stmt.index])
            seen.add(b.stmt.index)
        out.append({"label": job.labels.get(b.stmt.index, b.stmt.name), "statement": b.stmt.name,
                    "line": b.stmt.line, "start_s": t, "duration_s": d, "planned": planned})
        t += d
    return out


def controller_timing(job: Job, world: World, text: str, predicted: list[dict]) -> dict:
    """The output program's time on the controller model (``spidp.executor``'s kinematic world,
    nominal task, no collision stop): its cycle time, and per predicted statement the executed
    duration (the moves of a via-point block count to their planned statement) beside it."""
    program = frontend_for(job.path, job.options.frontend).parse(text, str(job.path))
    mapping = CallMap.from_skills({n: s for n, s in job.skills.items() if n in job.mapped})
    ex = execute(program, world.scene, nominal_task(world.task), robot=world.robot.to(device="cpu"),
                 start_q=tuple(float(x) for x in world.start_q.detach().cpu()),
                 config=ExecutorConfig(check_collisions=False, stop_on_failure=False), mapping=mapping)
    labels = call_labels(program)
    runs = [(label, seconds) for label, _, seconds, _ in ex.statement_times(labels)]
    k = 0
    for p in predicted:
        j = next((i for i in range(k, len(runs)) if runs[i][0] == p["label"]), None)
        p["controller_s"] = None if j is None else runs[j][1]
        k = k if j is None else j + 1
    return {"cycle_time_s": float(ex.cycle_time), "completed": all(s.success for s in ex.statements)}
