"""Task objectives over a predicted program trajectory; each returns one loss per start (K,).

The paper's three: cycle time is the binary cross-entropy of the per-sample end-of-sequence
flags toward 1 (the EOS flag of a sample at time t in a program that ends at T is
sigmoid((t - T) / tau), so the cross-entropy shrinks as the program gets shorter); success is
the cross-entropy of the program's success toward 1, -log prod_s p_s, so each statement's
success counts once, however many trajectory samples its segment has; path length is the summed
TCP displacement. Constraint penalties (contact force over a limit, clearance under a margin,
distance to a demonstration) are squared hinges. They are registered, with their descriptions
and default weights, by ``spidp.plugins.builtin_objectives``; plugins add objectives through
the ``spidp_register_objectives`` hook.
"""
from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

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
    """BCE of the program's success toward 1: -sum over statements of log p_s (each once)."""
    if not traj.segments:
        return traj.durations.new_zeros(traj.durations.shape[0])
    p = torch.stack([s.success for s in traj.segments], -1)
    return -torch.log(p.clamp_min(1e-12)).sum(-1)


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
    """Squared shortfall (m^2) under ``[task] clearance_margin`` of every clearance a skill reports:
    the planned motions', and the held object's above the support at a Place target."""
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


def evaluate(traj: ProgramTrajectory, ctx: SkillContext, weights: dict[str, float],
             objectives: dict[str, Objective]) -> tuple[Tensor, dict[str, Tensor]]:
    """Weighted total (K,) and every weighted term (K,) by name."""
    terms = {name: w * objectives[name](traj, ctx) for name, w in weights.items() if w}
    total = sum(terms.values()) if terms else traj.durations.new_zeros(traj.durations.shape[0])
    return total, terms
