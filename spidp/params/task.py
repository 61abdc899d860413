"""The ``[task]`` table: the keys the skills, objectives and executors read, and a check of them.

A task key is read in many places (the shadow contact skills, the objectives, the executors'
contact models), so a misspelt one would silently fall back to a default. Every known key is
listed here (the shadow skills' defaults included) or in the executor modules named in
``EXECUTOR_KEY_TABLES`` (read only when a key is not found here, so the check stays cheap);
plugin skills add theirs through ``ShadowSkill.task_keys``.
"""
from __future__ import annotations

import importlib
from typing import Any, Iterable, Mapping

#: defaults of the shadow contact skills (spidp.skills.contact); docs/skills.md lists them
SKILL_TASK_DEFAULTS: dict[str, Any] = {
    "hole_sigma": 0.001,          # m, isotropic in-plane std. dev. of the hole position
    "position_uncertainty": 0.0,  # m, the part is offset uniformly by up to +- this along
    "uncertainty_axis": [1.0, 0.0, 0.0],  # ... this axis (a linear axis)
    "capture_clearance": 0.001,   # m, the peg drops in when it passes this close to the hole
    "search_force_min": 5.0,      # N, below this the peg slides over the hole
    "search_force_per_speed": 400.0,  # N per m/s: a faster search needs more force to drop in
    "search_force_max": 40.0,     # N, above this stick-slip stalls the search
    "insert_force_min": 8.0,      # N
    "insert_force_max": 45.0,     # N, jamming above
    "insert_speed_max": 0.03,     # m/s
    "place_force_min": 2.0,       # N
    "place_force_max": 25.0,      # N, damage above (a wine glass wants less)
    "place_settle": 0.2,          # s
    "monte_carlo_samples": 64,
}

#: other keys read by the skills, the objectives or the scene's task description
OTHER_TASK_KEYS: dict[str, str] = {
    "hole": "array of hole tables: name, diameter, position, axis, depth",
    "compartments": "centres of the cupboard's bays (m)",
    "object": "the object a grasp picks up: cup, wine_glass, peg or none",
    "gripper_time": "close/open time of the gripper (s)",
    "gripper_output": "digital output of the gripper",
    "gripper_close_value": "output value that closes the gripper",
    "support_z": "height of the placing support when the scene has none (m)",
    "force_limit": "contact force limit of the force_limit objective (N)",
    "clearance_margin": "clearance margin of the clearance objective (m)",
    "spiral_search": "the user function that performs a spiral search (executors)",
    "object_radius": "radius of the held object (m)",
    "object_height": "height of the held object (m)",
    "held_at_start": "the task object is in the gripper before the program runs (default: a peg with no "
                     "object_position)",
}

#: modules whose module-level dict (``module:NAME``) lists more task keys (executors' models)
EXECUTOR_KEY_TABLES: tuple[str, ...] = ("spidp.executor.contact:DEFAULTS",)


def known_task_keys(extra: Iterable[str] = ()) -> set[str]:
    """Every known task key: the ones above, the executors' and ``extra`` (plugin skills)."""
    keys = set(SKILL_TASK_DEFAULTS) | set(OTHER_TASK_KEYS) | set(extra)
    for ref in EXECUTOR_KEY_TABLES:
        module, _, name = ref.partition(":")
        try:
            keys |= set(getattr(importlib.import_module(module), name))
        except ImportError:  # an optional executor (an extra) that is not installed
            continue
    return keys


def unknown_task_keys(task: Mapping[str, Any], extra: Iterable[str] = ()) -> list[str]:
    """The keys of ``task`` nobody reads (the executor tables are only loaded when needed)."""
    light = set(SKILL_TASK_DEFAULTS) | set(OTHER_TASK_KEYS) | set(extra)
    rest = [k for k in task if k not in light]
    if not rest:
        return []
    known = known_task_keys(extra)
    return [k for k in rest if k not in known]


def object_name(task: Mapping[str, Any]) -> str:
    """The object a grasp picks up: ``[task] object``, else a peg when the task declares holes
    (a peg-in-hole task), else a cup. One default for the shadow skills and every executor."""
    return str(task.get("object") or ("peg" if task.get("hole") else "cup"))


def held_at_start(task: Mapping[str, Any]) -> bool:
    """Whether the task object is in the gripper before the program runs: ``[task]
    held_at_start``, else true for a peg that has nowhere to stand (no ``object_position``), as a
    peg-in-hole cell feeds it. The shadow program, the output check and every executor start
    from this one rule, so a held peg is in every collision model from the first motion."""
    if "held_at_start" in task:
        return bool(task["held_at_start"])
    return object_name(task) == "peg" and task.get("object_position") is None
