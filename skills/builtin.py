"""The shadow skills that ship with spidp, registered through the same hook as any plugin.

They are registered as ``LazySkill``s: their signatures (with the default bounds of each slot)
live in the torch-free signature table, and each implementation module is imported when the
skill first runs.
"""
from __future__ import annotations

from spidp import hookimpl
from spidp.signatures import default_table
from spidp.skill import LazySkill, RegisterSkill

#: implementation -> the statements it handles
BUILTIN_SKILLS: dict[str, tuple[str, ...]] = {
    "spidp.skills.motion:MoveJ": ("movej",),
    "spidp.skills.motion:MoveL": ("movel",),
    "spidp.skills.motion:MoveP": ("movep",),
    "spidp.skills.motion:MoveArm": ("MoveArm",),
    "spidp.skills.motion:Approach": ("Approach",),
    "spidp.skills.motion:Transfer": ("Transfer",),
    "spidp.skills.motion:Depart": ("Depart",),
    "spidp.skills.contact:SpiralSearch": ("SpiralSearch",),
    "spidp.skills.contact:Insert": ("Insert",),
    "spidp.skills.contact:Place": ("Place",),
    "spidp.skills.gripper:Grasp": ("Grasp",),
    "spidp.skills.gripper:Release": ("Release",),
    "spidp.skills.opaque:Sleep": ("sleep",),
}


@hookimpl
def spidp_register_skills(register: RegisterSkill) -> None:
    """Register the motion, contact, gripper and wait skills."""
    table = default_table()
    for target, names in BUILTIN_SKILLS.items():
        register(LazySkill(target, tuple(table.lookup(n) for n in names)))
