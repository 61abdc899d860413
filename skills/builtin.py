"""The shadow skills that ship with spidp, registered through the same hook as any plugin."""
from __future__ import annotations

from spidp.plugins.hookspecs import RegisterSkill, hookimpl


@hookimpl
def spidp_register_skills(register: RegisterSkill) -> None:
    """Register the motion, contact, gripper and wait skills."""
    from . import contact, gripper, motion, opaque

    for cls in (motion.MoveJ, motion.MoveL, motion.MoveP, motion.MoveArm, motion.Approach,
                motion.Transfer, motion.Depart, contact.SpiralSearch, contact.Insert, contact.Place,
                gripper.Grasp, gripper.Release, opaque.Sleep):
        register(cls())
