"""The cycle the 3D view animates: a program as the controller runs it, with its checked motions.

``cycle`` runs one cycle of a program with the executors' statement semantics in the world the
output check uses (``spidp.executor.motions.check_motions``: the nominal, noise-free task, the
8 ms control rate, the job's start, robot, tool, ``set_tcp`` and ``[skills.map]``) and keeps what
the page needs: every control sample of the whole cycle (sleeps, gripper and contact phases
included, so the slider covers all of it), the statement running at each time, what the gripper
holds when, and the TCP offset of each motion. The output check's verdicts (``MotionCheck``)
give each motion's least clearance; ``checked_motions`` is the one place that reads them, and
``Mark`` turns the least-clearance configuration into two points to draw (on the robot, on the
obstacle).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from spidp.app.job import Job
from spidp.app.world import World
from spidp.executor.callmap import CallMap
from spidp.executor.core import ExecutorConfig, run_program, task_of
from spidp.executor.kinematic_world import KinematicWorld
from spidp.executor.motions import check_motions, nominal_task
from spidp.lang import ir
from spidp.params.find import call_labels
from spidp.params.task import held_at_start, object_name
from spidp.planner.checker import obstacle_distance
from spidp.planner.attachments import Attachment
from spidp.planner.robot import TOOL_LINK
from spidp.planner.scene import Scene
from spidp.skills.gripper import OBJECTS

DT = 0.008                 # s, the control rate (the output check's)
GRADIENT_STEP = 1e-4       # m, central differences of an obstacle's distance field


@dataclass
class Mark:
    """Where one motion comes closest to the scene: at ``time_s`` the ``link`` is ``clearance``
    (m, negative: inside) from ``obstacle``; the two points are the nearest ones, base frame."""

    time_s: float
    clearance: float
    link: str
    obstacle: str
    robot_point: list[float]
    obstacle_point: list[float]


@dataclass
class Motion:
    """One executed motion and its verdict (``min_clearance`` None: not checked, e.g. a contact
    phase; ``inf``: no obstacles)."""

    label: str
    statement: str
    line: int
    kind: str                   # "joint", "linear", "via", "contact" (the interpreter's)
    start: float
    end: float
    min_clearance: float | None
    mark: Mark | None


@dataclass
class Statement:
    """A statement that takes time (a motion, a sleep, a gripper event), as the slider shows it."""

    label: str
    line: int
    start: float
    end: float


@dataclass
class Cycle:
    """One cycle: samples ``times`` (n,) s and ``q`` (n, dof) every control step from the start
    state (t = 0), the statements, the held object's intervals (start, end, object), the TCP
    offset from each time on (time, 4x4), the executed motions."""

    times: np.ndarray
    q: np.ndarray
    statements: list[Statement]
    holding: list[tuple[float, float, str]]
    tcp: list[tuple[float, np.ndarray]]
    motions: list[Motion]

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def objects(self) -> set[str]:
        return {name for _, _, name in self.holding}


def job_mapping(job: Job) -> CallMap:
    """The config's ``[skills.map]``, as the output check gets it (spidp.app.run.check_output)."""
    return CallMap.from_skills({n: s for n, s in job.skills.items() if n in job.mapped})


def checked_motions(job: Job, world: World, program: ir.Program, motions: list | None = None) -> list[dict]:
    """The output check's verdict on each executed motion of ``program`` (``check_motions``;
    ``motions``: the check already made): label, statement, line, time span, least clearance
    and its configuration (``certificate.at``). A program that collides is checked all the same."""
    if motions is None:
        motions = check_motions(program, world.robot, world.scene, world.task, start_q=world.start_q,
                                mapping=job_mapping(job))
    motions = [m for m in motions if m.first_run]     # the rows of the one run the page plays (not other paths)
    return [{"label": m.label, "statement": m.statement, "line": m.line, "start": float(m.start),
             "end": float(m.end), "min_clearance": m.min_clearance,
             "at": getattr(m.certificate, "at", None)} for m in motions]


def cycle(job: Job, world: World, program: ir.Program, motions: list | None = None) -> Cycle:
    """``program`` run for one cycle as the output check runs it (see the module docstring)."""
    robot = world.robot.to(device="cpu", dtype=torch.float64)
    start_q = tuple(float(x) for x in world.start_q.detach().cpu().reshape(-1))
    task = nominal_task(task_of(world.scene, world.task))
    config = ExecutorConfig(check_collisions=False, stop_on_failure=False)
    backend = KinematicWorld(robot, start_q, world.scene, task, 0, DT, check_collisions=False,
                             ik_chunk=config.ik_chunk, ik_jump=config.ik_jump)
    execution, interp = run_program(program, backend, robot, start_q, task, world.scene, config, job_mapping(job))
    times = np.concatenate(([0.0], np.asarray(execution.t, dtype=np.float64)))
    q = np.concatenate((np.asarray(start_q)[None], np.asarray(execution.q, dtype=np.float64)))
    labels = call_labels(program)
    statements = [Statement(labels.get(r.index, r.name), r.line, float(r.start), float(r.end))
                  for r in interp.records if r.end > r.start]
    holding, tcp = _holding(interp, task), _tcp(interp, robot)
    commanded = [m for m in interp.motions if m.kind != "gripper"]
    out = []
    for row in checked_motions(job, world, program, motions):
        cm = min(commanded, key=lambda m: abs(m.start - row["start"])) if commanded else None
        attachment = held_object(cm.holding) if cm is not None else None
        at = row["at"]
        mark = None if at is None or world.scene is None else \
            mark_of(cm.robot if cm is not None else robot, world.scene, attachment, at)
        out.append(Motion(row["label"], row["statement"], row["line"], cm.kind if cm is not None else "joint",
                          row["start"], row["end"], row["min_clearance"], mark))
    return Cycle(times, q, statements, holding, tcp, out)


def _holding(interp, task: dict) -> list[tuple[float, float, str]]:
    """(start, end, object) for each time the gripper holds the task object; a grasp or release
    takes effect when its gripper motion ends."""
    held = object_name(task) if held_at_start(task) else None
    since = 0.0
    out = []
    for m in interp.motions:
        if m.holding == held:
            continue
        at = m.end if m.kind == "gripper" else m.start
        if held is not None:
            out.append((since, at, held))
        held, since = m.holding, at
    if held is not None:
        out.append((since, float(interp.backend.time), held))
    return out


def _tcp(interp, robot) -> list[tuple[float, np.ndarray]]:
    """The controller's TCP offset from each time on (it changes at ``set_tcp``); the first
    from t = 0."""
    out: list[tuple[float, np.ndarray]] = []
    for m in interp.motions:
        offset = m.robot.tcp_offset.detach().cpu().double().numpy()
        if not out or not np.allclose(offset, out[-1][1]):
            out.append((float(m.start) if out else 0.0, offset))
    return out or [(0.0, robot.tcp_offset.detach().cpu().double().numpy())]


@lru_cache(maxsize=None)
def held_object(name: str | None) -> Attachment | None:
    """The held object's geometry as the output check models it (its covering spheres, fitted
    once per process)."""
    if name is None:
        return None
    return OBJECTS[name]() if name in OBJECTS else None


def _gradient(obstacle, p: np.ndarray) -> np.ndarray:
    """Unit gradient of the obstacle's distance at ``p`` (it points away from the obstacle)."""
    steps = np.eye(3) * GRADIENT_STEP
    g = (obstacle_distance(obstacle, p + steps) - obstacle_distance(obstacle, p - steps)) / (2 * GRADIENT_STEP)
    n = float(np.linalg.norm(g))
    return g / n if n > 0 else np.array([0.0, 0.0, 1.0])


def mark_of(robot, scene: Scene, attachment: Attachment | None, at) -> Mark:
    """The two nearest points of the least-clearance configuration ``at`` (a ``PathPoint``):
    the part of ``at.link`` nearest ``at.obstacle`` (a covering sphere, or the tool's exact
    surface) and the obstacle's surface point facing it."""
    obstacle = scene.obstacle(at.obstacle)
    q = torch.as_tensor(at.q, dtype=torch.float64)[None]
    with torch.no_grad():
        frames = robot.fk(q)[0].numpy()
        centers, radii = robot.spheres(q, attachment)
    centers, radii = centers[0].numpy(), radii.numpy()
    tool = getattr(robot, "tool", None)
    if at.link == TOOL_LINK and tool is not None:
        flange = frames[-1] @ np.linalg.inv(robot.tcp_offset.detach().cpu().double().numpy())
        points = np.asarray(tool.mesh().vertices) @ flange[:3, :3].T + flange[:3, 3]
        p = points[int(np.argmin(obstacle_distance(obstacle, points)))]
        n = _gradient(obstacle, p)
        d = float(obstacle_distance(obstacle, p[None])[0])
        return Mark(float(at.time_s or 0.0), float(at.distance), at.link, at.obstacle, p.tolist(), (p - d * n).tolist())
    names = list(robot.sphere_link_names) + [attachment.name if attachment is not None else ""] * \
        (len(radii) - len(robot.sphere_link_names))
    sel = np.flatnonzero(np.array(names) == at.link)
    if not len(sel):
        sel = np.arange(len(radii))
    gaps = obstacle_distance(obstacle, centers[sel]) - radii[sel]
    k = int(sel[int(np.argmin(gaps))])
    c, r = centers[k], float(radii[k])
    n = _gradient(obstacle, c)
    d = float(obstacle_distance(obstacle, c[None])[0])
    return Mark(float(at.time_s or 0.0), float(at.distance), at.link, at.obstacle, (c - r * n).tolist(),
                (c - d * n).tolist())
