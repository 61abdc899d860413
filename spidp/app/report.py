"""What a run tells its user: the JSON report and the before/after summary table.

Every figure of the summary carries its unit; the objective and its terms have none (each term
is its weight times its value: ``cycle_time`` is a loss on the end-of-sequence flags, not seconds,
``UNITS``). The count of checked motions is that of the report's ``motions`` list. A job with
nothing to optimize gets ``unchanged_summary``: what could be freed, by kind and statement, and
the shortest command that frees it.
"""
from __future__ import annotations

import math
import shlex
from typing import TYPE_CHECKING, Any

from spidp.app.job import Job
from spidp.params.find import Parameter

if TYPE_CHECKING:
    from spidp.app.world import World   # the heavy half: only its type here, so the report stays light

#: the value (before its weight) of each built-in objective term, as the summary names it
UNITS = {"cycle_time": "EOS loss, not s", "success": "-log p", "path_length": "m", "force_limit": "N^2",
         "clearance": "m^2", "demonstration": "m^2"}

#: what a freeable parameter is, by the slot it fills: the summary's classes (the first three are
#: freed by ``*.SLOT`` patterns within their slots' default bounds; waypoints need bounds given)
CLASSES = (("speeds", ("v", "speed")), ("accelerations", ("a",)), ("blend radii", ("r", "blend")),
           ("waypoints", ("q", "pose", "target", "pose_to", "pose_via")), ("durations and waits", ("t",)))
PATTERN_CLASSES = ("speeds", "accelerations", "blend radii")


def _checks_for_report(checks: list[dict]) -> list[dict]:
    return [{k: v for k, v in c.items() if k != "span"} for c in checks]


def _where(m) -> dict | None:
    """The place of the motion's first contact, else of its least clearance (from its certificate)."""
    if m.where is not None:
        return {"what": "first contact", "link": m.where[0], "obstacle": m.where[1], "t_s": m.where[2]}
    at = getattr(getattr(m, "certificate", None), "at", None)
    if at is None:
        return None
    return {"what": "least clearance", "link": at.link, "obstacle": at.obstacle, "t_s": at.time_s,
            "distance_m": at.distance}


def motion_record(job: Job, m) -> dict[str, Any]:
    """One executed motion of the output and its certified verdict (``MotionCheck``)."""
    return {"label": m.label, "statement": m.statement, "kind": m.kind, "planned": m.planned, "line": m.line,
            "starts": list(m.starts), "context": m.context, "first_run": m.first_run,
            "start_s": m.start, "end_s": m.end, "checked": m.checked, "collision_free": m.collision_free,
            "feasible": m.feasible, "min_clearance_m": m.min_clearance, "where": _where(m),
            "contact": m.contact, "note": m.note, "not_certified": m.not_certified,
            "exempt": [e.record() for e in m.exempt],
            "alternative": None if m.alternative is None else [float(x) for x in m.alternative],
            "accepted": (not m.ok) and m.label in job.accept}


def report(job: Job, world: World, result, checks: list[dict], motions: list = (),
           timing: dict | None = None) -> dict[str, Any]:
    """The ``--report`` document (docs/report.md); every number finite (None where not)."""
    params = []
    for p in job.params:
        after = result.values.get(p.name)
        before = p.initial() if p.literals else p.value
        params.append({"name": p.name, "kind": p.kind, "unit": p.unit, "free": p.free,
                       "before": before, "after": after if after is not None else before,
                       "bounds": [list(p.bounds[0]), list(p.bounds[1])] if p.bounds else None})
    doc = {
        "status": "collisions" if any(not m.ok and m.label not in job.accept for m in motions)
        else "accepted-collisions" if any(c.get("accepted") for c in checks)
        or any(not m.ok and m.label in job.accept for m in motions) else "ok",
        "program": job.program.source.name,
        "robot": {"model": world.robot.name, "named": job.robot_named,
                  "tool": world.tool.describe() if world.tool is not None else None},
        "scene": world.scene.name if world.scene is not None else None,
        "collision_check": collision_check_line(job, world, motions),
        "objective": {"weights": job.weights, "before": result.objective_before, "after": result.objective_after,
                      "terms_before": result.terms_before, "terms_after": result.terms_after},
        "predicted_cycle_time_s": {"before": result.cycle_time_before, "after": result.cycle_time_after,
                                   **({"written": timing["predicted_cycle_time_s"]} if timing else {})},
        "controller_cycle_time_s": timing["controller"]["cycle_time_s"] if timing else None,
        "predicted_statements": timing["statements"] if timing else [],
        "stops": stop_records(checks),
        "predicted_success": {"before": result.success_before, "after": result.success_after},
        "planned_motions": _checks_for_report(checks),
        "motions": [motion_record(job, m) for m in motions],
        "min_clearance_m": min((m.min_clearance for m in motions if m.checked and m.min_clearance is not None),
                               default=min((c["min_distance_m"] for c in checks), default=None)),
        "iterations": result.iterations, "best_start": result.best_start,
        "stop_reason": result.stop_reason, "wall_s": result.wall_s,
        "history": result.history, "parameters": params,
        "notes": job.notes + world.notes,
    }
    return finite(doc)


def stop_records(checks: list[dict]) -> list[dict]:
    """Every via-point of a written block where the robot stops (``r = 0``), with its cost."""
    return [{"label": c["label"], **stop} for c in checks for stop in c.get("via_points", {}).get("stops", [])]


def stop_lines(checks: list[dict]) -> list[str]:
    """The summary's lines on the stops of the written via-point blocks."""
    lines = []
    for c in checks:
        stops = c.get("via_points", {}).get("stops", [])
        if not stops:
            continue
        cost = sum(s["cost_s"] for s in stops)
        need = max(s["needs_tolerance_m"] for s in stops)
        lines.append(f"note: {c['label']}: the robot stops at {len(stops)} of its {c['via_points']['count']} "
                     f"via-points (r = 0), {cost:.2f} s in all; blending them needs a tolerance of "
                     f"{need * 1000:.1f} mm ([check] tolerance, now {c['via_points']['tolerance_m'] * 1000:.1f} mm)")
    return lines


def collision_check_line(job: Job, world: World, motions: list = ()) -> str:
    """How many of the output's executed motions (the report's ``motions``) were certified."""
    if world.scene is None:
        return "no collision check was made: no scene was given (--scene or [scene] file)"
    checked = [m for m in motions if m.checked]
    clear = [m.min_clearance for m in checked if m.min_clearance is not None]
    blocks = sum(m.kind == "via-block" for m in motions)
    line = (f"{len(checked)} of {len(motions)} executed motions of the output certified against {world.scene.name}"
            + (f" ({blocks} of them via-point block{'s' if blocks > 1 else ''})" if blocks else "")
            + (f", least clearance {min(clear) * 1000:.1f} mm" if clear else ""))
    contact = sum(m.kind == "contact" for m in motions)
    if contact:
        line += f"; {contact} contact phase{'s' if contact > 1 else ''} not checked against the part"
    uncertified = sum(m.not_certified is not None for m in motions)
    other = len(motions) - len(checked) - contact - uncertified
    if other:
        line += f"; {other} not checked (not executable: see the notes)"
    if uncertified:
        line += f"; {uncertified} NOT CERTIFIED (below)"
    accepted = [m.label for m in motions if not m.ok and m.label in job.accept]
    if accepted:
        line += f"; COLLISIONS ACCEPTED: {', '.join(accepted)}"
    colliding = [m.label for m in motions if not m.ok and m.label not in job.accept and m.not_certified is None]
    if colliding:       # only where nothing is changed (--iterations 0): see the notes
        line += f"; COLLISIONS of the program as written: {', '.join(dict.fromkeys(colliding))}"
    return line


def _term_label(name: str, weight: float) -> str:
    return f"  {name} ({weight:g} x {UNITS.get(name, 'its value')})"


def _param_label(p: Parameter | None, name: str) -> str:
    if p is None:
        return name
    unit = "m, rad" if p.kind == "pose" else p.unit
    return f"{name} ({unit})" if unit else name


def summary(job: Job, world: World, result, checks: list[dict], motions: list = (), timing: dict | None = None) -> str:
    by_name = {p.name: p for p in job.params}
    after = timing["predicted_cycle_time_s"] if timing else result.cycle_time_after
    rows = [("", "before", "after"),
            ("objective (weighted sum, no unit)", f"{result.objective_before:.4g}", f"{result.objective_after:.4g}"),
            ("cycle time (s)", f"{result.cycle_time_before:.3f}", f"{after:.3f}"),
            ("success (probability)", f"{result.success_before:.3f}", f"{result.success_after:.3f}")]
    if timing:
        rows.insert(3, ("  on the controller model (s)", "", f"{timing['controller']['cycle_time_s']:.3f}"))
    for name in result.terms_before:
        rows.append((_term_label(name, job.weights.get(name, 1.0)), f"{result.terms_before[name]:.4g}",
                     f"{result.terms_after[name]:.4g}"))
    for name, after in result.values.items():
        before = result.initial[name]
        fmt = lambda v: ", ".join(f"{x:.5g}" for x in v)  # noqa: E731
        rows.append((_param_label(by_name.get(name), name), fmt(before), fmt(after)))
    for c in checks:
        flag = " (ACCEPTED COLLISION)" if c.get("accepted") else ""
        rows.append((f"clearance {c['label']}@{c['line']} (m)", "", f"{c['min_distance_m']:.4f}{flag}"))
        vp = c.get("via_points")
        if vp is not None:
            rows.append((f"  via-points ({vp['planned_waypoints']} planned)", "", f"{vp['count']}, "
                         f"blended clearance {vp['blended_min_distance_m']:.4f} m, "
                         f"within {vp['max_deviation_m'] * 1000:.1f} mm of the plan, "
                         f"{len(vp.get('stops', []))} stops, {vp.get('predicted_s', 0.0):.3f} s"))
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ["  ".join(cell.ljust(w[i]) for i, cell in enumerate(r)).rstrip() for r in rows]
    lines.append("the objective's terms are weight x value and have no unit: cycle_time is a loss on the "
                 "program's end-of-sequence flags, not the cycle time in seconds")
    lines.append(f"{result.iterations} iterations, stop: {result.stop_reason}, {result.wall_s:.1f} s, "
                 f"best start {result.best_start}")
    tool = world.tool.describe() if world.tool is not None else "none"
    lines.append(f"robot: {world.robot.name}{'' if job.robot_named else ' (default)'}, tool: {tool}")
    lines.append(collision_check_line(job, world, motions))
    lines += [f"{job.path}:{m.line}:{m.col}: not certified: {m.label}{_start(m)}: {m.not_certified}"
              for m in motions if m.not_certified is not None]
    lines += [f"{job.path}: {line}" for line in stop_lines(checks)]
    lines += [_motion_note(job, m) for m in motions if m.note and m.kind != "contact" and m.not_certified is None]
    lines += [f"{job.path}:{m.line}:{m.col}: note: {m.label} is not collision-free: {m.contact or m.describe()}"
              for m in motions if not m.ok and m.label not in job.accept and m.not_certified is None]
    lines += job.notes + [f"{job.path}: note: {n}" for n in world.notes]
    return "\n".join(lines)


def _motion_note(job: Job, m) -> str:
    return f"{job.path}:{m.line}:{m.col}: note: {m.label}{_start(m)}: {m.note}"


def _start(m) -> str:
    """`` (from movel[7] (loop repeat, line 9))``: where a row's motion starts, when it is known."""
    return f" ({m.starts[0]})" if m.starts else ""


def unchanged_summary(job: Job) -> str:
    """The summary of a job that writes its program back unchanged (no world is built): why, and
    when nothing is free, what could be and the shortest way to free it."""
    if job.iterations == 0:
        lines = ["--iterations 0: the program is written back unchanged"]
        if job.scene_path:
            lines.append("with --report, --viz or --plot it is also checked against the scene as written")
    else:
        lines = ["nothing to optimize: no parameter is free and no motion is planned"]
        lines += freeable_lines(job)
    lines.append("no collision check was made" + ("" if job.scene_path else ": no scene was given"))
    lines += job.notes
    return "\n".join(lines)


def freeable(job: Job) -> dict[str, dict[str, list[Parameter]]]:
    """The fixed parameters that could be free, by class (``CLASSES``) and slot name."""
    calls = list(job.program.calls())
    out: dict[str, dict[str, list[Parameter]]] = {}
    for p in job.params:
        if p.free or not p.optimizable or not p.uses:
            continue
        index, slot = p.uses[0]
        for name, slots in CLASSES:
            if slot in slots:
                out.setdefault(name, {}).setdefault(slot, []).append(p)
                break
        else:
            out.setdefault("other", {}).setdefault(f"{calls[index].name}.{slot}", []).append(p)
    order = [name for name, _ in CLASSES] + ["other"]
    return dict(sorted(out.items(), key=lambda item: order.index(item[0])))


def freeable_lines(job: Job) -> list[str]:
    """What could be freed, counted by kind and statement, and the commands that free it."""
    found = freeable(job)
    if not found:
        return ["the program has no parameter that could be free (--list-params says why each is fixed)"]
    calls = list(job.program.calls())
    total = sum(len(ps) for by_slot in found.values() for ps in by_slot.values())
    lines = [f"{total} parameters could be free:"]
    patterns: list[str] = []
    rows = []
    for name, by_slot in found.items():
        params = [p for ps in by_slot.values() for p in ps]
        kinds: dict[str, int] = {}
        for p in params:
            kinds[calls[p.uses[0][0]].name] = kinds.get(calls[p.uses[0][0]].name, 0) + 1
        if name == "waypoints":
            how = "with bounds in the config, e.g. [params.\"" + _example_pattern(job, params) + "\"] delta = [...]"
        elif name not in PATTERN_CLASSES:
            how = "by name, with bounds (--list-params lists them)"
        else:
            slot_patterns = [f"*.{slot}" for slot in by_slot]
            patterns += slot_patterns
            how = " ".join(f"--free '{pat}'" for pat in slot_patterns)
        rows.append((f"  {name}", str(len(params)), "(" + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())) + ")",
                     how))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3] for r in rows]
    if patterns:
        command = ["spidp-transpile", str(job.path)] + [a for pat in patterns for a in ("--free", pat)]
        lines.append("shortest way to free them (each within its slot's default bounds): "
                     + " ".join(shlex.quote(a) for a in command))
        lines.append(f"or in {job.config.path if job.config is not None and job.config.path else 'the config'}: "
                     + " and ".join(f'[params."{pat}"]' for pat in patterns) + " (docs/parameters.md)")
    motions = [label for i, label in job.labels.items()
               if (sig := job.table.lookup(calls[i].name)) is not None and sig.motion]
    if motions:
        lines.append(f"to plan a motion collision-free (with a scene): [plan] \"{motions[0]}\" = {{}} in the config "
                     f"(motions: {', '.join(motions[:8])}{', ...' if len(motions) > 8 else ''})")
    return lines


def _example_pattern(job: Job, params: list[Parameter]) -> str:
    index, slot = params[0].uses[0]
    return f"{list(job.program.calls())[index].name}[*].{slot}"


def finite(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no inf or NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value
