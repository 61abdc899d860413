"""Every motion of a program, from every start the controller can reach it in, certified
collision-free or not.

``check_motions`` follows every path of the program (``spidp.executor.paths``: both sides of
each condition known only at run time, loop back edges and counter values, each call site with
its arguments, the restart of a URScript program) with the executors' statement semantics
(``spidp.executor.interpreter``) in a nominal, noise-free kinematic world (the part where the
task declares it, no friction or jam noise), so each motion is the joint path the controller
commands at its control rate: ``movej``/``MoveArm`` and blended via-point blocks in joint space
with the blend model, ``movel``/``movep``/``Approach``/``Transfer``/``Depart`` as TCP lines
and ``movec`` as its arc through IK, pose targets resolved as the controller resolves them
(``spidp.shadow.ikgrad.ik_solutions``), planned statements after their via-point block. Each
free-space motion is certified (``certify_path``: proven clear between the checked
configurations, not sampled) with the robot as it is then (its TCP offset, its tool) and the
held object, once per distinct start; a motion reached with the same commanded path on two
paths is one verdict listing both starts (``MotionCheck.starts``).

What a motion may touch on purpose (near a grasp, a release or a contact phase) is decided by
``spidp.executor.intended_contact``: only the held object or the tool tip, only what they
touch at the contact, only over the first or last few centimetres, only a little deep; the
verdict names each exemption. Contact phases themselves are listed with ``checked=False`` and
the note ``contact phase: not collision-checked against the part``. A motion whose start or
target is only known at run time, a thread's motion and a branch past the cap on paths are
listed with ``not_certified`` saying why.

Mappings: the task's (``[task] spiral_search``, ``gripper_output``) always apply; ``mapping``
adds the transpiler config's ``[skills.map]``: a ``spidp.executor.callmap.CallMap``
(``CallMap.from_config(program, config)``) or the job's ``MappedSkill`` wrappers (function name
-> wrapper, as ``spidp.shadow.mapping.mapped_skills`` returns them). A user def mapped to
``SpiralSearch`` runs as one contact phase (not inlined); IO mapped to ``Grasp``/``Release``
with its ``when`` conditions picks up and puts down the task object.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Sequence

import numpy as np
import torch

from spidp.lang import ir
from spidp.lang.diagnostics import ConfigError
from spidp.params.find import call_labels
from ..planner.threads import cpu_threads
from ..planner.lie import pose_to_vec
from ..planner.scene import Scene
from .callmap import CallMap
from ..planner.certify import certify_path, proves_clear
from spidp.params.defaults import HOME_Q
from .core import ExecutorConfig, default_robot, task_of
from .intended_contact import Exemption, Neighbour, exemptions
from .interpreter import CommandedMotion, Interpreter
from .kinematic_world import KinematicWorld
from .paths import MAX_TRAILS, CheckSettings, Exploration, Skipped, explore
from spidp.skills.gripper import OBJECTS

NOISE_FREE = {"part_offset": [0.0, 0.0, 0.0], "position_uncertainty": 0.0, "hole_sigma": 0.0,
              "friction_sigma": 0.0, "jam_force_sigma": 0.0}
CONTACT_NOTE = "contact phase: not collision-checked against the part"


@dataclass
class MotionCheck:
    """One executed motion of the program and its verdict."""

    label: str                     # "movej[4]" (params.call_labels); a via-point block: its planned statement's
    statement: str                 # statement name ("movej", "Place", "via" for a skill-pseudocode block)
    line: int
    col: int
    span: tuple[int, int]          # of the call (of the block, for a via-point block) in the program text
    kind: str                      # "joint", "linear", "via-block", "contact"
    planned: bool                  # a generated via-point block, or the planned statement right after one
    start: float                   # s
    end: float                     # s
    checked: bool                  # False: a contact phase, a motion computed at run time or not executable
    collision_free: bool           # True for a contact phase (not an error); False where it could not be checked
    min_clearance: float | None    # m, certified
    where: tuple[str, str, float] | None   # (link, obstacle, time s) of the first contact
    contact: str | None            # "tool touches wall (7.0 mm inside) at t=0.84 s"
    note: str | None = None        # contact phase / part excluded / IK failure
    feasible: bool = True          # False: the controller cannot run it (IK failed along a TCP line)
    q: np.ndarray | None = None    # (n, dof) the checked joint path (start included)
    certificate: Any = None        # the spidp.planner.certify.Certificate
    starts: list[str] = field(default_factory=list)   # where it is certified from: "from movel[7] (loop repeat)"
    context: str | None = None     # the function call it runs in: "place_box(Box_2_p) (call at line 57)"
    not_certified: str | None = None   # why it is not certified: its start or target is only known at run time, ...
    ik: dict | None = None         # a pose target's IK: pose, seed, solutions nearest first, the chosen one
    alternative: np.ndarray | None = None   # colliding: another IK solution whose joint move from the same start is clear
    exempt: list[Exemption] = field(default_factory=list)   # what it may touch on purpose (intended_contact)
    first_run: bool = False        # on the program's first run, first side of every fork (the judges' path without loops)

    @property
    def ok(self) -> bool:
        return self.feasible and self.collision_free

    def alternative_note(self) -> str:
        """What the controller does with this colliding pose target, and a clear solution to
        write instead (``alternative``)."""
        fmt = lambda q: "[" + ", ".join(f"{float(x):.6f}" for x in q) + "]"  # noqa: E731
        ik = self.ik
        pose = "p" + fmt(pose_to_vec(torch.as_tensor(ik["pose"])).tolist())
        nearest = "qnear" if ik["qnear"] else "the joints it starts from"
        return (f"the controller takes the IK solution nearest {nearest}, {fmt(ik['solutions'][ik['chosen']])}; "
                f"another solution is clear from the same start: movej({fmt(self.alternative)}) or "
                f"movej(get_inverse_kin({pose}, qnear={fmt(self.alternative)}))")

    def describe(self) -> str:
        head = f"{self.label} ({self.kind}, line {self.line}, t = {self.start:.2f}-{self.end:.2f} s)"
        if self.starts:
            head += " " + self.starts[0] + (f" (+{len(self.starts) - 1} more starts)" if len(self.starts) > 1 else "")
        if not self.feasible:
            return f"{head}: cannot be executed: {self.note}"
        if not self.checked:
            return f"{head}: {self.note}"
        verdict = f"not collision-free: {self.contact}" if not self.collision_free else \
            "clear (no obstacles)" if self.min_clearance == float("inf") else \
            f"clearance {self.min_clearance * 1000:.1f} mm"
        return f"{head}: {verdict}" + (f" ({self.note})" if self.note else "")


def nominal_task(task: dict) -> dict:
    """The task without its noise: the part where it is declared, mean friction and jam force."""
    return {**task, **NOISE_FREE}


@lru_cache(maxsize=None)
def held_object(name: str | None):
    """The held object with the planner's geometry (``spidp.skills.gripper.OBJECTS``; fitted
    once per process)."""
    if name is None or name in ("none", "object"):
        return None
    if name not in OBJECTS:
        raise ConfigError(f"unknown task object {name!r}", notes=[f"known objects: {', '.join(sorted(OBJECTS))}"])
    return OBJECTS[name]()


def check_motions(program: ir.Program, robot=None, scene: Scene | None = None, task: dict | None = None,
                  start_q: Sequence[float] = HOME_Q, mapping: Any = None, margin: float = 0.0,
                  dt: float = 0.008, tolerance: float = 0.001, settings: CheckSettings | None = None
                  ) -> list[MotionCheck]:
    """Every motion of ``program`` from every start the controller can reach it in (every path:
    ``spidp.executor.paths``), certified against ``scene`` (see the module docstring). ``task``
    defaults to the scene's ``[task]``; ``mapping`` adds the config's ``[skills.map]``;
    ``margin`` (m) is the clearance a motion must keep; ``tolerance`` goes to ``certify_path``;
    ``settings`` are the ``[check]`` keys (restart, max_paths, max_iterations). Without a scene
    nothing is checked: every motion is listed with ``checked=False`` and the note ``no scene:
    not checked``."""
    robot = (robot or default_robot()).to(device="cpu", dtype=torch.float64)   # the job's robot may be on a GPU
    start_q = tuple(float(x) for x in torch.as_tensor(start_q).detach().cpu().reshape(-1))
    task = nominal_task(task_of(scene, task))
    config = ExecutorConfig(check_collisions=False, stop_on_failure=False)
    backend = KinematicWorld(robot, start_q, scene, task, 0, dt, check_collisions=False,
                             ik_chunk=config.ik_chunk, ik_jump=config.ik_jump)
    interp = Interpreter(program, backend, robot, start_q, task, config, scene=scene, mapping=CallMap.build(task, mapping))
    with cpu_threads(1):  # many small IK batches: one thread ran 6-20x faster on the 2-core machine
        found = explore(interp, settings)
        return _verdicts(program, found, scene, margin, tolerance, dt)


# ---------------------------------------------------------------- grouping and verdicts
def _groups(motions: list[CommandedMotion]) -> list[list[CommandedMotion]]:
    """One group per executed motion: the moves of one via-point block together, a blended
    motion's tail (sent when no motion follows) with its motion."""
    out: list[list[CommandedMotion]] = []
    for m in motions:
        prev = out[-1][-1] if out else None
        same_block = prev is not None and m.kind == prev.kind == "via" and m.block == prev.block
        tail = prev is not None and m.record == prev.record and m.kind == prev.kind and m.kind != "contact"
        if same_block or tail:
            out[-1].append(m)
        else:
            out.append([m])
    return out


class _Program:
    """Labels, lines and generated blocks of the program text."""

    def __init__(self, program: ir.Program) -> None:
        self.program = program
        self.calls = list(program.calls())
        self.index = {id(c): i for i, c in enumerate(self.calls)}
        self.labels = call_labels(program)
        self.blocks = list(program.generated)
        text = program.source.text
        self.after_block: dict[int, int] = {}       # call index right after a block -> block index
        self.block_label: dict[int, str] = {}
        starts = {c.span.start: i for i, c in enumerate(self.calls)}
        for b, blk in enumerate(self.blocks):
            rest = text[blk.span.end:]
            after = blk.span.end + (len(rest) - len(rest.lstrip()))
            i = starts.get(after)
            if i is not None:
                self.after_block[i] = b
            label = self.labels.get(i) if i is not None else None
            self.block_label[b] = label or blk.marker.split(":", 1)[-1]

    def where(self, index: int) -> tuple[int, int, tuple[int, int]]:
        span = self.calls[index].span
        line, col = self.program.source.line_col(span.start)
        return line, col, (span.start, span.end)

    def block_where(self, b: int) -> tuple[int, int, tuple[int, int]]:
        span = self.blocks[b].span
        line, col = self.program.source.line_col(span.start)
        return line, col, (span.start, span.end)


def _verdicts(program: ir.Program, found: Exploration, scene: Scene | None, margin: float, tolerance: float,
              dt: float) -> list[MotionCheck]:
    """One verdict per motion and start (a motion reached with the same commanded path on two
    paths is one), in the order the paths ran them, then what was not followed. What a motion
    may touch (``intended_contact``) depends on what comes before and after it on every path
    it is on."""
    info = _Program(program)
    nodes: dict[tuple, tuple[Interpreter, list[CommandedMotion]]] = {}
    before: dict[tuple, set[Neighbour]] = {}
    after: dict[tuple, set[Neighbour]] = {}
    for path in found.paths:
        items = [(path, g) for g in _groups(path.motions)]
        rest = []
        if path.merged_into is not None:          # its continuation is the path it joined
            joined, n = path.merged_into
            rest = [(joined, g) for g in _groups(joined.motions[n:])][:1]
        seq = items + rest
        for i, (owner, g) in enumerate(seq):
            if g[0].kind == "gripper":
                continue
            key = tuple(id(m) for m in g)
            if i < len(items):
                nodes.setdefault(key, (owner, g))
            if i > 0:
                before.setdefault(key, set()).add(_neighbour(info, *seq[i - 1]))
            if i + 1 < len(seq) and i < len(items):
                after.setdefault(key, set()).add(_neighbour(info, *seq[i + 1]))
    certs: dict[tuple, Any] = {}
    out: list[MotionCheck] = []
    same: dict[tuple, MotionCheck] = {}
    for k, (path, g) in nodes.items():
        check = _verdict(info, found, path, g, scene, before.get(k, set()), after.get(k, set()), margin, tolerance,
                         dt, certs)
        check.first_run = all(id(m) in found.first_run for m in g)
        if check.not_certified is not None:     # one row per statement and reason (a loop repeats it)
            key = (check.label, check.kind, check.line, check.not_certified)
            if key in same:
                row = same[key]
                row.starts += [x for x in check.starts if x not in row.starts][:max(0, MAX_TRAILS - len(row.starts))]
                continue
            same[key] = check
        out.append(check)
    return out + [_skipped(info, s) for s in found.skipped]


def _neighbour(info: _Program, path: Interpreter, group: list[CommandedMotion]) -> Neighbour:
    m = group[0]
    rec = path.records[m.record]
    label = info.block_label.get(m.block, rec.name) if m.kind == "via" else info.labels.get(rec.index, rec.name)
    kind = ("grasp" if m.holding is not None else "release") if m.kind == "gripper" else \
        "contact" if m.kind == "contact" else "motion"
    return Neighbour(kind, label)


def _verdict(info: _Program, found: Exploration, path: Interpreter, group: list[CommandedMotion],
             scene: Scene | None, before: set[Neighbour], after: set[Neighbour], margin: float, tolerance: float,
             dt: float, certs: dict) -> MotionCheck:
    first, last = group[0], group[-1]
    rec = path.records[first.record]
    attachment = held_object(first.holding)
    kind = "via-block" if first.kind == "via" else first.kind
    if kind == "via-block":
        label = info.block_label.get(first.block, rec.name)
        line, col, span = info.block_where(first.block)
        planned = True
    else:
        label = info.labels.get(rec.index, rec.name)
        line, col, span = info.where(rec.index) if rec.index >= 0 else (rec.line, 1, (0, 0))
        planned = rec.index in info.after_block
    base = dict(label=label, statement=rec.name, line=line, col=col, span=span, kind=kind, planned=planned,
                start=first.start, end=last.end, context=first.context,
                starts=_starts(info, found, first) if first.event is not None else [])
    if kind == "contact":
        return MotionCheck(**base, checked=False, collision_free=True, min_clearance=None, where=None,
                           contact=None, note=CONTACT_NOTE)
    bad = next((m for m in group if m.problem), None)
    if bad is not None:
        if bad.computed:
            return MotionCheck(**base, checked=False, collision_free=False, min_clearance=None, where=None,
                               contact=None, note=f"not certified: {bad.problem}", not_certified=bad.problem)
        return MotionCheck(**base, checked=False, collision_free=False, min_clearance=None, where=None,
                           contact=None, note=bad.problem, feasible=False)
    q = np.concatenate([first.start_q[None]] + [m.q for m in group])
    times = first.start + np.arange(len(q)) * dt
    if scene is None:
        return MotionCheck(**base, checked=False, collision_free=True, min_clearance=None, where=None,
                           contact=None, note="no scene: not checked", q=q)
    exempt = exemptions(first.robot, scene, q, attachment, sorted(before, key=str), sorted(after, key=str))
    allowances = tuple(e.allowance for e in exempt)
    notes = [e.describe() for e in exempt]
    if first.compliant:
        notes.append("under force_mode: certified as commanded (the arm may yield along the compliant axes)")
    key = (q.tobytes(), first.robot.tcp_offset.detach().cpu().numpy().tobytes(), id(attachment), allowances,
           id(first.robot))
    cert = certs.get(key)
    if cert is None:
        cert = certs[key] = certify_path(first.robot, scene, q, attachment=attachment, times=times,
                                         margin=margin, tolerance=tolerance, allowances=allowances)
    c = cert.contact
    alternative = None
    if not cert.collision_free and first.ik is not None and kind == "joint":
        alternative = _clear_alternative(first, scene, q[0], attachment, margin)
    return MotionCheck(**base, checked=True, collision_free=bool(cert.collision_free),
                       min_clearance=float(cert.min_clearance),
                       where=None if c is None else (c.link, c.obstacle, c.time_s),
                       contact=None if cert.collision_free else cert.describe(), note="; ".join(notes) or None,
                       q=q, certificate=cert, ik=first.ik, alternative=alternative, exempt=exempt)


ALTERNATIVES = 8       # IK solutions whose joint move is certified for a clear alternative, nearest first


def _clear_alternative(m: CommandedMotion, scene: Scene, start: np.ndarray, attachment,
                       margin: float) -> np.ndarray | None:
    """The nearest other solution of a colliding joint move's pose target whose straight joint
    move from the same start is proven clear (for the error's note; ``proves_clear`` stops at the
    first contact of one that is not), or None. Solutions whose arm is not clear where they end
    are passed over."""
    tried, clear_at = 0, {}
    for k, q in enumerate(m.ik["solutions"]):
        if k == m.ik["chosen"]:
            continue
        where = tuple(np.round(np.mod(q + np.pi, 2 * np.pi) - np.pi, 6))    # turns of a joint end alike
        if where not in clear_at:
            clear_at[where] = proves_clear(m.robot, scene, np.stack([q, q]), attachment=attachment, margin=margin)
        if not clear_at[where]:
            continue
        if proves_clear(m.robot, scene, np.stack([start, q]), attachment=attachment, margin=margin):
            return np.asarray(q, dtype=float)
        tried += 1
        if tried >= ALTERNATIVES:
            break
    return None


def _starts(info: _Program, found: Exploration, m: CommandedMotion) -> list[str]:
    """Where a motion is certified from, in words: ``from movel[7] (loop repeat)``."""
    out = []
    for ref, edges in found.log.trails(m.event):
        if ref is None:
            prev = "the start"
        elif ref[1] is not None:
            prev = f"the via-points of {info.block_label.get(ref[1], '?')}"
        else:
            prev = info.labels.get(ref[0], "?")
        out.append(f"from {prev}" + (f" ({', '.join(edges)})" if edges else "")
                   + (f" at {m.context}" if m.context else ""))
    return out


def _skipped(info: _Program, s: Skipped) -> MotionCheck:
    """A row for what the check did not follow (a thread's motion, a branch past the cap)."""
    index = info.index.get(id(s.call)) if s.call is not None else None
    label = info.labels.get(index, s.call.name) if index is not None else s.kind
    line, col = info.program.source.line_col(s.node.span.start)
    kind = "thread" if s.kind == "thread" else "paths"
    return MotionCheck(label=label, statement=s.call.name if s.call is not None else s.kind, line=line, col=col,
                       span=(s.node.span.start, s.node.span.end), kind=kind, planned=False, start=0.0, end=0.0,
                       checked=False, collision_free=False, min_clearance=None, where=None, contact=None,
                       note=f"not certified: {s.reason}", not_certified=s.reason)
