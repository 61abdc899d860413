"""The contact statements on the MuJoCo world, as the controller runs them: a force-controlled
descent, the spiral search, the insertion and the placing descent. Each is an admittance phase
of the world (``MujocoWorld.begin_phase``): the tool z is force-controlled with a speed limit,
the other axes follow the nominal pose (the spiral) or are compliant too (insertion)."""
from __future__ import annotations

import math

import numpy as np

from ..backend import InsertCommand, Outcome, PlaceCommand, SearchCommand
from ..contact import value as contact_value
from .config import task_value
from .control import Admittance


def descend(world, adm: Admittance, force: float, start: np.ndarray,
            events: list[str]) -> tuple[float | None, bool]:
    """Descend along the tool z under force control (at most ``approach_speed``) until the
    contact force reaches min(2 N, F / 2). Returns (the contact's depth along the axis, found):
    found when the TCP sinks ``found_depth`` below the opening of the nearest declared hole
    without touching anything (it was over the hole); (None, False) without contact within
    ``max_contact_gap`` or after a collision."""
    axis, origin = start[:3, 2], start[:3, 3]
    adm.selected[2], adm.force[2], adm.limit[2] = True, force, float(contact_value(world.task, "approach_speed"))
    gap = float(contact_value(world.task, "max_contact_gap"))
    hole = world.world.sampled.nearest_hole(origin)
    opening = None if hole is None else float((hole.nominal - origin) @ axis)
    drop = float(task_value(world.task, "found_depth"))
    threshold = min(2.0, 0.5 * force)
    while True:
        if not world.compliant_cycle(adm, start):
            return None, False
        travel = float((world.tcp_pose()[:3, 3] - origin) @ axis)
        if world.pressing(axis) >= threshold:
            adm.limit[2] = float(task_value(world.task, "force_speed_limit"))
            return travel, False
        if opening is not None and travel >= opening + drop:
            events.append(f"the peg went into {hole.name} without touching the part")
            return travel, True
        if travel > gap:
            events.append(f"no contact within {gap * 1000:.0f} mm below the start")
            return None, False


def spiral_search(world, command: SearchCommand, statement: int) -> Outcome:
    """Archimedean spiral r = pitch theta / 2 pi in the tool xy plane around the start, the
    tool z under force control: a descent to contact, then the spiral (tangential ``speed``,
    or ``angle_step`` rad per servo cycle) pressing with ``force``. Found: the TCP has sunk
    ``found_depth`` below the first contact. The pattern ends at the extents or after 120 s."""
    start = world.start_contact(statement)
    if start is None:
        return Outcome(False, stopped=True)
    if command.force <= 0.0:
        return Outcome(False, ["no contact force: the search does not press on the part"])
    rot, origin = start[:3, :3], start[:3, 3]
    events: list[str] = []
    adm = world.begin_phase(rot)
    try:
        contact, found = descend(world, adm, command.force, start, events)
        if contact is None or found:
            return Outcome(found, events, world.collision is not None)
        events.append(f"contact after {contact * 1000:.2f} mm of descent")
        found_at = contact + float(task_value(world.task, "found_depth"))
        ex, ey = command.extents
        size = max(ex, ey)
        b = command.pitch / (2.0 * math.pi)
        servo_dt = float(contact_value(world.task, "search_servo_dt"))
        theta, t0 = 0.0, world.time
        nominal = start.copy()
        while True:
            r = b * theta
            if r >= size or world.time - t0 > 120.0:
                events.append(f"pattern finished without finding a hole (r = {r * 1000:.2f} mm)")
                return Outcome(False, events)
            if command.angle_step is not None:
                theta += command.angle_step * world.dt / servo_dt
            else:
                theta += float(command.speed) * world.dt / math.sqrt(r * r + b * b)
            r = b * theta
            nominal[:3, 3] = origin + r * math.cos(theta) * ex / size * rot[:, 0] \
                + r * math.sin(theta) * ey / size * rot[:, 1]
            if not world.compliant_cycle(adm, nominal):
                return Outcome(False, events, True)
            off = world.tcp_pose()[:3, 3] - origin
            if float(off @ rot[:, 2]) >= found_at:
                lateral = np.linalg.norm(off - (off @ rot[:, 2]) * rot[:, 2])
                events.append(f"peg dropped in after {world.time - t0:.3f} s of spiral, {lateral * 1000:.2f} mm "
                              "from the start")
                return Outcome(True, events)
    finally:
        world.end_phase()


def insert(world, command: InsertCommand, statement: int) -> Outcome:
    """Push ``depth`` along the tool z with ``force`` at up to ``speed``; the tool x and y are
    compliant with zero force (the hole's walls guide the peg), the rotation held. Fails
    without 0.1 mm of progress in ``stall_time``, or after ``insert_timeout``."""
    start = world.start_contact(statement)
    if start is None:
        return Outcome(False, stopped=True)
    origin = start[:3, 3]
    events: list[str] = []
    sign = 1.0 if command.depth >= 0 else -1.0
    axis = sign * start[:3, 2]
    adm = world.begin_phase(start[:3, :3])
    adm.selected[:3] = True
    adm.force[2], adm.limit[2] = sign * abs(command.force), max(command.speed, 1e-6)
    adm.limit[:2] = float(task_value(world.task, "force_speed_limit"))
    stall, timeout = float(task_value(world.task, "stall_time")), float(contact_value(world.task, "insert_timeout"))
    t0, best, best_t = world.time, 0.0, world.time
    try:
        while True:
            if not world.compliant_cycle(adm, start):
                return Outcome(False, events, True)
            x = float((world.tcp_pose()[:3, 3] - origin) @ axis)
            if x >= abs(command.depth):
                return Outcome(True, events + [f"inserted {abs(command.depth) * 1000:.1f} mm"])
            if x > best + 1e-4:
                best, best_t = x, world.time
            if world.time - best_t > stall:
                return Outcome(False, events + [f"stuck at {x * 1000:.2f} mm: no progress for {stall:.1f} s "
                                                f"(pressing {world.pressing(axis):.1f} N)"])
            if world.time - t0 > timeout:
                return Outcome(False, events + [f"timeout after {timeout:.1f} s at {x * 1000:.2f} mm"])
    finally:
        world.end_phase()


def place(world, command: PlaceCommand, statement: int) -> Outcome:
    """After the approach to the placing pose: the descent along the tool z under force control
    (``force``, at most ``speed``) until the held object (or the tool) presses on a support with
    95 % of ``force``; ``ok`` when the peak contact force stays in [place_force_min,
    place_force_max]."""
    start = world.start_contact(statement)
    origin, axis = start[:3, 3], start[:3, 2]
    events: list[str] = []
    adm = world.begin_phase(start[:3, :3])
    adm.selected[2], adm.force[2], adm.limit[2] = True, abs(command.force), max(command.speed, 1e-6)
    travel = float(contact_value(world.task, "place_max_travel"))
    lo, hi = float(contact_value(world.task, "place_force_min")), float(contact_value(world.task, "place_force_max"))
    peak, contact_at = 0.0, None
    try:
        while True:
            if not world.compliant_cycle(adm, start):
                return Outcome(False, events, True)
            x = float((world.tcp_pose()[:3, 3] - origin) @ axis)
            f = world.pressing(axis)
            peak = max(peak, f)
            if contact_at is None and f > 0.5:
                contact_at = x
            if f >= 0.95 * abs(command.force):
                break
            if x > travel:
                return Outcome(False, events + [f"no contact with a support within {travel * 1000:.0f} mm"])
        events.append(f"contact after {contact_at * 1000:.1f} mm of descent; peak force {peak:.1f} N")
        if not lo <= peak <= hi:
            return Outcome(False, events + [f"peak force {peak:.1f} N outside the placing band [{lo}, {hi}] N"])
        return Outcome(True, events)
    finally:
        world.end_phase()
