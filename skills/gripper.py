"""Gripper skills: Grasp attaches the task's object to the flange for all later planning,
Release detaches it. Both take a fixed time (``[task] gripper_time``, default 0.5 s)."""
from __future__ import annotations

from spidp.diagnostics import ConfigError
from spidp.robot import Attachment
from spidp.signatures import default_table
from spidp.skill import RobotState, ShadowSkill, SkillContext, SkillOutput, Statement, hold, object_name

_TABLE = default_table()
def _peg() -> Attachment:
    """A held peg: 8 mm diameter, 4 cm long, its tip at the TCP and its body running back
    toward the flange (as spidp.executor models it)."""
    return Attachment.cylinder("peg", radius=0.004, height=0.04, offset=(0.0, 0.0, -0.02), n_spheres=4)


#: the standard task objects: covering spheres for the planner and their real shape (``body``: a
#: cylinder; the wine glass's stem cylinder and bowl ball) for the checks
OBJECTS = {"cup": Attachment.cup, "wine_glass": Attachment.wine_glass, "peg": _peg}


def task_object(ctx: SkillContext) -> tuple[str, Attachment]:
    """The object a grasp picks up: ``[task] object`` names a standard one (cup, wine_glass, peg)."""
    name = object_name(ctx.task)
    if name not in OBJECTS:
        raise ConfigError(f"unknown task object {name!r}", notes=[f"known objects: {', '.join(sorted(OBJECTS))}"])
    key = ("object", name)
    if key not in ctx.cache:  # fitting the object's spheres is costly; do it once per run
        ctx.cache[key] = OBJECTS[name]().to(device=ctx.device, dtype=ctx.dtype)
    return name, ctx.cache[key]


class Grasp(ShadowSkill):
    signatures = (_TABLE.lookup("Grasp"),)
    doc = "close the gripper and attach the task object"

    def pure(self, stmt: Statement, args) -> bool:
        return True

    def forward(self, stmt: Statement, args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        name, obj = task_object(ctx)
        end = RobotState(state.q, obj, name)
        return hold(state, ctx, float(ctx.task.get("gripper_time", 0.5)), end=end)


class Release(ShadowSkill):
    signatures = (_TABLE.lookup("Release"),)
    doc = "open the gripper and detach the held object"

    def pure(self, stmt: Statement, args) -> bool:
        return True

    def forward(self, stmt: Statement, args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        return hold(state, ctx, float(ctx.task.get("gripper_time", 0.5)), end=RobotState(state.q, None, None))
