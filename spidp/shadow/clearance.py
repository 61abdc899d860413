"""The clearance of a motion for the objective: the planner's conservative model (covering
spheres of the arm, the tool and the held object in the scene's SDF), sampled along the joint
path the controller commands.

A motion may start touching what the program put it in contact with (an object standing on its
support after the grasp, a peg in its hole after the insertion): the output check excludes that
obstacle for such a motion (``spidp.executor.motions``). The SDF is one field for the whole
scene, so here the same rule is sphere by sphere: a sphere that starts closer than the margin
counts only where it comes closer still than where it started. Every other sphere must keep the
margin. The end of each motion is the start of the next, so a motion that ends too close is
counted by itself.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

from torch import Tensor

from spidp.shadow.skill import SkillContext

if TYPE_CHECKING:
    from spidp.planner.robot import Attachment

JOINT_STEP = 0.01     # rad of the leading joint between clearance samples (1 cm per metre of lever)
MAX_SAMPLES = 256


def margin(ctx: SkillContext) -> float:
    """``[task] clearance_margin`` (m), the margin the clearance objective asks for."""
    return float(ctx.task.get("clearance_margin", 0.01))


def sample_count(q0: Tensor, q1: Tensor, step: float = JOINT_STEP) -> int:
    """Samples of a joint-linear stretch (over every start) so that no joint moves more than
    ``step`` between two of them."""
    travel = float((q1 - q0).detach().abs().amax()) if q0.numel() else 0.0
    return int(min(MAX_SAMPLES, max(2, math.ceil(travel / step) + 1)))


def path_clearance(q: Tensor, attachment: Attachment | None, ctx: SkillContext) -> Tensor | None:
    """The clearance term (K,) of a motion whose commanded joints are ``q`` (K, N, dof), start
    first: the least of ``d - min(margin, d_start) + margin`` over samples and spheres, ``d``
    a sphere's SDF distance minus its radius (so the objective's ``relu(margin - c)`` is the
    sphere's shortfall under ``min(margin, d_start)``). None without a scene."""
    if ctx.sdf is None:
        return None
    centers, radii = ctx.robot.spheres(q, attachment)
    dist = ctx.sdf.query(centers)[0] - radii                   # (K, N, S)
    m = margin(ctx)
    allowed = dist[:, :1].detach().clamp_max(m)
    return (dist - allowed + m).flatten(1).amin(-1)
