"""A learned residual sits on top of a skill's analytic prior and stays differentiable."""
from __future__ import annotations

import torch

from spidp.planner.robot import Robot
from spidp.shadow.skill import RobotState, SkillContext, Statement
from spidp.skills.contact import Insert


class ScaleDuration(torch.nn.Module):
    """A stand-in for a trained model: a learnable factor on the predicted duration."""

    def __init__(self) -> None:
        super().__init__()
        self.log_scale = torch.nn.Parameter(torch.tensor(0.0, dtype=torch.float64))

    def forward(self, out, args, state):
        return out.with_(duration=out.duration * torch.exp(self.log_scale) + 0.25)


def test_residual_corrects_the_prior_and_passes_gradients() -> None:
    ctx = SkillContext(robot=Robot.ur5())
    state = RobotState(torch.tensor([[0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]], dtype=torch.float64))
    force = torch.tensor(20.0, dtype=torch.float64, requires_grad=True)
    args = {"depth": torch.tensor(0.02, dtype=torch.float64), "pushing_force": force,
            "speed": torch.tensor(0.01, dtype=torch.float64)}
    prior = Insert()(Statement(0, "Insert", 1), args, state, ctx)
    skill = Insert()
    skill.residual = ScaleDuration()
    with_residual = skill(Statement(0, "Insert", 1), args, state, ctx)
    assert torch.allclose(with_residual.duration, prior.duration + 0.25)
    (with_residual.duration.sum() + with_residual.success.sum()).backward()
    assert skill.residual.log_scale.grad is not None and float(skill.residual.log_scale.grad) > 0
    assert force.grad is not None and torch.isfinite(force.grad)
