"""The opaque step: any statement without a shadow skill of its own (``sleep``, ``textmsg``,
IO, sockets, user functions without a mapping). It never changes and never blocks
optimization; it only contributes its known duration: ``sleep(t)`` takes t, anything else 0."""
from __future__ import annotations

from spidp.signatures import default_table
from spidp.skill import RobotState, ShadowSkill, SkillContext, SkillOutput, Statement, hold

_TABLE = default_table()


class Opaque(ShadowSkill):
    names = ()
    doc = "statement without a shadow model: known duration, no motion"

    def pure(self, stmt: Statement, args) -> bool:
        return True

    def forward(self, stmt: Statement, args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        return hold(state, ctx, 0.0)


class Sleep(ShadowSkill):
    signatures = (_TABLE.lookup("sleep"),)
    doc = "wait t seconds"

    def pure(self, stmt: Statement, args) -> bool:
        return True

    def forward(self, stmt: Statement, args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        t = args.get("t")
        return hold(state, ctx, ctx.tensor(0.0) if t is None else ctx.tensor(t).reshape(-1))
