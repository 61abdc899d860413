"""Task objectives over a predicted program trajectory; each returns one loss per start (K,).

The paper's three: cycle time and success are binary cross-entropies of the per-sample
end-of-sequence and success flags toward 1, path length is the summed TCP displacement. The
EOS flag of a sample at time t in a program that ends at T is sigmoid((t - T) / tau), so the
cross-entropy shrinks as the program gets shorter. Constraint penalties (contact force over a
limit, clearance under a margin, distance to a demonstration) are squared hinges. Plugins add
objectives through the ``spidp_register_objectives`` hook.
"""
from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from spidp.plugins.hookspecs import hookimpl
from spidp.shadow.program import ProgramTrajectory
from spidp.shadow.skill import SkillContext

Objective = Callable[[ProgramTrajectory, SkillContext], Tensor]

EOS_TAU = 0.1  # s: width of the end-of-sequence flag's rise


def cycle_time(traj: ProgramTrajectory, ctx: SkillContext) -> Tensor:
    """BCE of every sample's EOS flag toward 1; about (T - mean sample time) / tau."""
    total = traj.cycle_time[:, None]
    times = torch.cat(traj.times(), -1)
    return F.softplus(-(times - total) / EOS_TAU).mean(-1)


def success(traj: ProgramTrajectory, ctx: SkillContext) -> Tensor:
    """BCE of every sample's success flag toward 1 (a sample carries its statement's success)."""
    flags = torch.cat([s.success[:, None].expand(-1, s.q.shape[1]) for s in traj.segments], -1)
    return -torch.log(flags.clamp_min(1e-12)).mean(-1)


def path_length(traj: ProgramTrajectory, ctx: SkillContext) -> Tensor:
    """Summed TCP displacement (m)."""
    pos = torch.cat([s.tcp[..., :3, 3] for s in traj.segments], 1)
    return (pos[:, 1:] - pos[:, :-1]).norm(dim=-1).sum(-1)


def force_limit(traj: ProgramTrajectory, ctx: SkillContext) -> Tensor:
    """Squared excess (N^2) of any predicted contact force over ``[task] force_limit``."""
    limit = float(ctx.task.get("force_limit", 30.0))
    out = traj.durations.new_zeros(traj.durations.shape[0])
    for s in traj.segments:
        f = s.wrench[..., :3].norm(dim=-1)
        out = out + torch.relu(f - limit).pow(2).sum(-1)
    return out


def clearance(traj: ProgramTrajectory, ctx: SkillContext) -> Tensor:
    """Squared shortfall (m^2) of the planned motions' clearance under ``[task] clearance_margin``."""
    margin = float(ctx.task.get("clearance_margin", 0.01))
    out = traj.durations.new_zeros(traj.durations.shape[0])
    for s in traj.segments:
        if "clearance" in s.terms:
            out = out + torch.relu(margin - s.terms["clearance"]).pow(2)
    return out


def demonstration(traj: ProgramTrajectory, ctx: SkillContext) -> Tensor:
    """Mean squared TCP distance (m^2) of each planned motion from its demonstration."""
    out = traj.durations.new_zeros(traj.durations.shape[0])
    for s in traj.segments:
        if "demonstration" in s.terms:
            out = out + s.terms["demonstration"]
    return out


BUILTIN_OBJECTIVES: dict[str, Objective] = {
    "cycle_time": cycle_time,
    "success": success,
    "path_length": path_length,
    "force_limit": force_limit,
    "clearance": clearance,
    "demonstration": demonstration,
}

DEFAULT_WEIGHTS = {"cycle_time": 1.0, "success": 1.0, "force_limit": 0.01, "clearance": 1e4}


def evaluate(traj: ProgramTrajectory, ctx: SkillContext, weights: dict[str, float],
             objectives: dict[str, Objective]) -> tuple[Tensor, dict[str, Tensor]]:
    """Weighted total (K,) and every weighted term (K,) by name."""
    terms = {name: w * objectives[name](traj, ctx) for name, w in weights.items() if w}
    total = sum(terms.values()) if terms else traj.durations.new_zeros(traj.durations.shape[0])
    return total, terms


DESCRIPTIONS = {
    "cycle_time": "BCE of the end-of-sequence flags toward 1 (shorter program)",
    "success": "BCE of the success flags toward 1 (more likely to succeed)",
    "path_length": "summed TCP displacement (m)",
    "force_limit": "squared excess of contact forces over [task] force_limit",
    "clearance": "squared shortfall of planned clearance under [task] clearance_margin",
    "demonstration": "squared TCP distance of planned motions from their demonstration",
}


@hookimpl
def spidp_register_objectives(register) -> None:
    """Register the built-in objectives (this module is a default plugin)."""
    for name, fn in BUILTIN_OBJECTIVES.items():
        register(name, fn, DESCRIPTIONS[name])
