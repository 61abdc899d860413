"""A demo third-party spidp plugin.

It registers one shadow skill, ``Dispense(volume, speed=0.5)``: the robot holds still while a
dispenser pushes out ``volume`` (ml) at ``speed`` (ml/s), so the step takes volume / speed
seconds. Both arguments are slots of the skill's own ``Signature``, so literal arguments of
``Dispense`` calls become program parameters that annotations can make free. It also registers
one objective, ``dispense_time``: the summed duration (s) of all Dispense steps.

Only the public plugin API is used: ``spidp.hookimpl``, ``spidp.skill`` and ``spidp.signatures``.
"""
from __future__ import annotations

from spidp import hookimpl
from spidp.signatures import REQUIRED, Signature, Slot
from spidp.skill import ShadowSkill, hold

DISPENSE_SIGNATURE = Signature(
    "Dispense",
    (Slot("volume", "scalar", "ml", REQUIRED, True, "volume to dispense"),
     Slot("speed", "scalar", "ml/s", 0.5, True, "dispensing rate")),
    doc="dispense glue while holding the tool in place",
)


class Dispense(ShadowSkill):
    names = ("Dispense",)
    signatures = (DISPENSE_SIGNATURE,)
    bounds = {"volume": ("rel", 0.5), "speed": (0.05, 2.0)}
    doc = "hold in place for volume / speed seconds"

    def forward(self, stmt, args, state, ctx):
        volume = ctx.tensor(args["volume"]).reshape(-1)
        speed = args.get("speed")
        speed = ctx.tensor(0.5 if speed is None else speed).reshape(-1)
        duration = volume / speed.clamp_min(1e-6)
        out = hold(state, ctx, duration)
        out.terms["dispense_time"] = out.duration
        return out


def dispense_time(traj, ctx):
    """Summed duration (s) of the Dispense steps, one value per start (K,)."""
    total = traj.durations.new_zeros(traj.durations.shape[0])
    for seg in traj.segments:
        if "dispense_time" in seg.terms:
            total = total + seg.terms["dispense_time"]
    return total


@hookimpl
def spidp_register_skills(register):
    register(Dispense())


@hookimpl
def spidp_register_objectives(register):
    register("dispense_time", dispense_time, "summed duration of the Dispense steps (s)")
