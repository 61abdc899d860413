"""The world an executed program acts on: the protocol between the statement semantics and a
physics backend.

``spidp.executor.interpreter`` decides *what the controller commands*: which call does what,
the IR evaluation of the arguments, the executed calls of one cycle, generated via-point
blocks, blends and the time laws. It turns every motion into joint position commands, one
per control cycle (``dt``, UR: 8 ms). A backend decides *what physically happens*: it follows
those commands, runs the contact statements against the part, grasps and releases the task
object, records what happened and reports collisions.

Two backends implement ``WorldBackend``: ``spidp.executor.kinematic_world.KinematicWorld`` (the
robot follows the commands exactly; exact collision checks with a protective stop; the
analytic time-stepped contact model of ``spidp.executor.contact``; the task's noise drawn from
the seed) and the MuJoCo world of ``spidp.executor.mujoco`` (the ``sim`` extra).

Conventions shared by every call:

- ``statement`` is the index of the interpreter's statement record the samples belong to
  (``Execution.statements``); every recorded sample carries it.
- Poses are 4x4 numpy arrays in the robot's base frame; joints are (dof,) or (n, dof) numpy
  arrays in rad; forces in N, the wrench as [fx, fy, fz, tx, ty, tz] at the TCP, base frame.
- Every call advances the backend's clock by whole control cycles and records one sample per
  cycle. After a protective stop (a collision) the backend records nothing more; calls then
  return at once with ``stopped=True``.
- ``Outcome.ok`` is the statement's own result (the hole was found, the peg inserted, the
  object placed with a force in the band). The interpreter decides what follows from it
  (``stop_on_failure``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class SearchCommand:
    """A force-controlled Archimedean spiral search in the tool xy plane around the current TCP.

    ``SpiralSearch(spiral_extents, contact_force, pitch, speed)`` gives ``speed``; a URScript
    user def mapped to a search (``[task] spiral_search``) gives ``angle_step`` (rad per servo
    cycle) and takes its force from the active ``force_mode`` (0 without one)."""

    extents: tuple[float, float]   # m, half-extents of the pattern along tool x and y
    pitch: float                   # m between turns
    force: float                   # N pressed along the tool z axis (0: the tool does not press)
    speed: float | None = None     # m/s tangential speed of the commanded point (SpiralSearch)
    angle_step: float | None = None  # rad per servo cycle (a mapped spiral def)
    function: str = "SpiralSearch"  # the called function (a mapped def's own name)


@dataclass(frozen=True)
class InsertCommand:
    """Push ``depth`` along the tool z axis (negative: against it) with ``force`` at up to ``speed``."""

    depth: float                   # m
    force: float                   # N
    speed: float                   # m/s


@dataclass(frozen=True)
class PlaceCommand:
    """Move to the placing pose, then lower the held object along the tool z axis at ``speed``
    until the contact force reaches ``force``.

    ``approach`` is the commanded move to ``target`` (joint positions per control cycle, from
    the interpreter's time law: a TCP line at 0.25 m/s, 1.2 m/s^2); a backend that models the
    whole placing motion under force control may run its own approach instead."""

    approach: np.ndarray           # (n, dof) joint commands of the approach, one per control cycle
    target: np.ndarray             # (4, 4) placing pose (TCP)
    force: float                   # N
    speed: float                   # m/s of the descent


@dataclass(frozen=True)
class ForceMode:
    """URScript ``force_mode(task_frame, selection_vector, wrench, type, limits)``."""

    frame: np.ndarray | None       # (4, 4) task frame, None where it is computed at run time
    selection: np.ndarray          # (6,) 1 = force controlled along/about that axis
    wrench: np.ndarray             # (6,) N, Nm
    type: int = 2
    limits: np.ndarray | None = None  # (6,) m/s, rad/s (compliant axes) or deviations


@dataclass
class Outcome:
    """What one backend call did."""

    ok: bool                       # the statement's own result
    events: list[str] = field(default_factory=list)   # what happened, in words, for the record
    stopped: bool = False          # a protective stop: the run ends here (``collision`` says why)


@dataclass(frozen=True)
class Collision:
    """The first contact of the robot, its tool or the held object with the scene during a
    free-space motion (contact phases touch the part by design and are not collisions)."""

    time: float                    # s since the start of the run
    link: str                      # robot link, "tool", or the held object's name
    obstacle: str                  # scene obstacle name
    distance: float                # m, negative: overlapping by that much
    detail: Any = None             # the backend's own record (e.g. spidp.planner.checker.Contact)

    def describe(self) -> str:
        return f"{self.link} touches {self.obstacle} ({self.distance * 1000:.1f} mm)"


@dataclass
class Samples:
    """RTDE-style samples of a run, one row per control cycle (spidp.executor.rtde writes them)."""

    t: np.ndarray                  # (N,) s
    q: np.ndarray                  # (N, dof) rad, actual joints
    tcp: np.ndarray                # (N, 6) actual TCP [x, y, z, rx, ry, rz]
    force: np.ndarray              # (N, 6) reaction wrench at the TCP, base frame
    statement: np.ndarray          # (N,) int statement record index


@runtime_checkable
class WorldBackend(Protocol):
    """A world the interpreter runs a program in (see the module docstring).

    Construction is the backend's own business; the interpreter gets a backend built for one
    run (robot, start joints, scene, task, seed, ``dt``). ``robot`` is a
    ``spidp.planner.robot.Robot`` (it may carry a tool, ``Robot.with_tool``)."""

    dt: float                      # s per control cycle
    world: Any                     # the sampled task realisation (Execution.world), backend-specific

    @property
    def q(self) -> np.ndarray:
        """The actual joints now (dof,)."""

    @property
    def time(self) -> float:
        """The time of the last recorded sample (0 before the first)."""

    @property
    def collision(self) -> Collision | None:
        """The first collision of the run, None while there was none."""

    def set_robot(self, robot) -> None:
        """The controller's robot model changed (``set_tcp``: a new TCP offset)."""

    def follow(self, q: np.ndarray, statement: int) -> Outcome:
        """Free-space motion: track the joint position commands ``q`` (n, dof), one per control
        cycle, and record n samples (fewer after a protective stop, which also sets
        ``collision`` and returns ``stopped=True``)."""

    def hold(self, seconds: float, statement: int) -> Outcome:
        """Stand still for ``ceil(seconds / dt)`` control cycles (``sleep``)."""

    def gripper(self, closed: bool, statement: int) -> Outcome:
        """Close (grasp the task object, ``[task] object``, if it is there) or open (release it)
        the gripper; takes ``[task] gripper_time``. A held object moves with the TCP and is part
        of every later collision check."""

    def force_mode(self, mode: ForceMode | None, statement: int) -> None:
        """``force_mode`` (mode) or ``end_force_mode`` (None): no time, no samples."""

    def spiral_search(self, command: SearchCommand, statement: int) -> Outcome:
        """Run the search from where the TCP is; ``ok``: the peg dropped into a hole."""

    def insert(self, command: InsertCommand, statement: int) -> Outcome:
        """Insert from where the TCP is; ``ok``: the depth was reached."""

    def place(self, command: PlaceCommand, statement: int) -> Outcome:
        """Approach (a free-space motion) and place (a contact phase); ``ok``: placed with a
        peak force inside the task's band."""

    def samples(self) -> Samples:
        """Everything recorded so far."""
