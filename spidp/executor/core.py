"""The stochastic executor: runs a parsed program step by step on a simulated robot and records
what happened (see docs/executor.md).

It shares no code with the shadow skills. The statement semantics (``spidp.executor.interpreter``:
argument evaluation from the IR, executed calls, via-point blocks, blends, UR's time laws) turn
the program into joint commands at the control rate; a world backend (``spidp.executor.backend``)
decides what physically happens. ``execute`` runs today's kinematic world
(``spidp.executor.kinematic_world``: every free-space motion certified with a protective stop at a
contact that intended contact does not allow, the time-stepped contact model, seeded task noise).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from spidp.lang import ir
from spidp.params.defaults import HOME_Q
from ..planner.certify import PathPoint
from ..planner.robot import ELBOW_LIMIT, Robot
from ..planner.threads import cpu_threads
from .backend import Collision, WorldBackend
from .callmap import CallMap
from .interpreter import Interpreter, StatementRecord
from .kinematic_world import KinematicWorld
from .paths import run_one_path


@dataclass
class ExecutorConfig:
    check_collisions: bool = True
    margin: float = 0.0              # m; a part closer than this to an obstacle is a collision (kinematic world)
    tolerance: float = 0.001         # m, of the kinematic world's certified check (``certify_path``)
    ik_chunk: int = 48               # control steps solved per IK batch (seeded from the step before)
    ik_jump: float = 0.5             # rad; a larger joint change in one control step is an IK failure
    stop_on_failure: bool = True     # a failed statement or a collision stops the program (protective stop)
    max_time: float = 600.0          # s of program time


@dataclass
class Execution:
    statements: list[StatementRecord]
    success: bool
    cycle_time: float
    collision_free: bool
    first_contact: PathPoint | Collision | None   # kinematic world: the certificate's point; MuJoCo: the Collision
    first_contact_time: float | None
    t: np.ndarray                    # (N,) s
    q: np.ndarray                    # (N, 6) rad
    tcp: np.ndarray                  # (N, 6) [x, y, z, rx, ry, rz]
    force: np.ndarray                # (N, 6) N, Nm: reaction wrench at the TCP, base frame
    statement: np.ndarray            # (N,) index into ``statements``
    eos: np.ndarray                  # (N,) bool: last sample of its statement
    seed: int = 0
    world: Any = None                # the sampled task (contact.World for the kinematic world)

    def events(self) -> list[str]:
        return [f"line {s.line} {s.name}: {e}" for s in self.statements for e in s.events]

    def statement_times(self, labels: dict[int, str]) -> list[tuple[str, str, float, bool]]:
        """(label, statement, seconds, success) of every labelled statement that ran, in order:
        from the previous one's end to its own, so unlabelled statements and the moves of a
        generated via-point block count to the labelled statement after them. A record starts
        when the interpreter reaches it, which lags behind the robot while the motion before it
        waits for its blend; ends do not."""
        out, last = [], 0.0
        for rec in self.statements:
            label = labels.get(rec.index) if rec.index >= 0 else None
            if label is not None:
                out.append((label, rec.name, rec.end - last, bool(rec.success)))
                last = rec.end
        return out


_DEFAULT_ROBOT = None


def default_robot():
    global _DEFAULT_ROBOT
    if _DEFAULT_ROBOT is None:
        _DEFAULT_ROBOT = Robot.ur5(elbow_limit=ELBOW_LIMIT)
    return _DEFAULT_ROBOT


def task_of(scene, task: dict | None) -> dict:
    """``task``, else the scene's ``[task]`` table, else nothing."""
    if task is not None:
        return dict(task)
    return dict(scene.meta.get("task", {})) if scene is not None and getattr(scene, "meta", None) else {}


def kinematic_world(robot, start_q, scene, task: dict, seed: int, dt: float, config: ExecutorConfig
                    ) -> KinematicWorld:
    return KinematicWorld(robot, start_q, scene, task, seed, dt, check_collisions=config.check_collisions,
                          margin=config.margin, tolerance=config.tolerance,
                          ik_chunk=config.ik_chunk, ik_jump=config.ik_jump)


def run_program(program: ir.Program, backend: WorldBackend, robot, start_q, task: dict, scene=None,
                config: ExecutorConfig | None = None, mapping=None, seed: int = 0) -> tuple[Execution, Interpreter]:
    """Run one cycle of ``program`` on any ``WorldBackend`` with the shared statement semantics;
    return the execution and the interpreter (its ``motions`` are the commanded motions).
    ``mapping``: a ``CallMap`` or the config's ``MappedSkill`` wrappers (spidp.executor.callmap),
    on top of the task's own mappings."""
    config = config or ExecutorConfig()
    interp = Interpreter(program, backend, robot, start_q, task, config, scene=scene,
                         mapping=CallMap.build(task, mapping))
    with cpu_threads(1):  # many small IK batches: one thread ran 6-20x faster on the 2-core machine
        run_one_path(interp)   # the judges' one path (spidp.executor.paths)
    rec = backend.samples()
    interp.note_collision()          # a contact found only when the program ended (nothing followed it)
    eos = np.zeros(len(rec.statement), dtype=bool)
    if len(rec.statement):
        eos[:-1] = rec.statement[1:] != rec.statement[:-1]
        eos[-1] = True
    c = backend.collision
    success = bool(interp.completed and all(s.success for s in interp.records) and c is None)
    contact = None if c is None else (c.detail if isinstance(c.detail, PathPoint) else c)
    ex = Execution(interp.records, success, float(backend.time), c is None, contact,
                   None if c is None else c.time, rec.t, rec.q, rec.tcp, rec.force, rec.statement, eos,
                   seed, backend.world)
    return ex, interp


def execute(program: ir.Program, scene=None, task: dict | None = None, seed: int = 0, robot=None,
            start_q=HOME_Q, dt: float = 0.008, config: ExecutorConfig | None = None,
            mapping=None) -> Execution:
    """Run one cycle of ``program`` on the simulated robot (the kinematic world) with the task's
    noise drawn from ``seed``; return what happened, sampled every ``dt`` seconds (UR: 125 Hz).
    ``mapping`` adds the config's ``[skills.map]`` (``CallMap`` or ``MappedSkill`` wrappers)."""
    config = config or ExecutorConfig()
    task = task_of(scene, task)
    robot = robot or default_robot()
    backend = kinematic_world(robot, start_q, scene, task, seed, dt, config)
    return run_program(program, backend, robot, start_q, task, scene, config, mapping, seed)[0]
