"""The shadow-skill interface: what a plugin implements to make a statement differentiable.

A shadow skill handles one or more statement names (``movel``, ``SpiralSearch``). Its typed
parameters are the slots of its call signature (``spidp.signatures``), each with a kind, a unit,
a default and whether it may be optimized; the skill adds default bounds. ``forward`` maps the
argument values and the robot state at the start of the statement to a predicted trajectory
segment: per time step the joint configuration, the TCP pose and the wrench, plus the duration
and the success probability of the statement. Everything is batched over K parameter sets
(multi-start) and differentiable in the argument tensors. Skills chain: each one starts from
the ``end`` state of the one before.

An optional learned residual (``ShadowSkill.residual``) corrects the analytic prior; it sees the
prior's output and the arguments and returns a corrected output.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping

import torch
from torch import Tensor

from spidp.params.signatures import Signature


@dataclass
class RobotState:
    """The robot at a statement boundary, batched over K parameter sets."""

    q: Tensor                      # (K, dof) joint configuration
    attachment: Any = None         # spidp.planner.robot.Attachment held at the flange, or None
    holding: str | None = None     # name of the held object, for reports


@dataclass
class SkillOutput:
    """A predicted trajectory segment of one statement (all tensors batched over K)."""

    q: Tensor          # (K, N, dof)
    tcp: Tensor        # (K, N, 4, 4) TCP poses in the base frame
    wrench: Tensor     # (K, N, 6) predicted force/torque at the TCP
    duration: Tensor   # (K,) seconds
    success: Tensor    # (K,) probability that the statement succeeds
    end: RobotState
    terms: dict[str, Tensor] = field(default_factory=dict)  # per-skill extras, e.g. clearance (K,)
    plan: Any = None   # planner results for a planned motion (list of PlanResult), or None

    def with_(self, **changes) -> "SkillOutput":
        return replace(self, **changes)


@dataclass
class SkillContext:
    """Everything a skill may need besides its arguments; built once per optimization."""

    robot: Any                                   # spidp.planner.robot.Robot
    scene: Any = None                            # spidp.planner.scene.Scene or None
    sdf: Any = None                              # spidp.planner.sdf.SDF or None
    planner_config: Any = None                   # spidp.planner.dgpmp2.PlannerConfig or None
    task: Mapping[str, Any] = field(default_factory=dict)  # task/scene meta (hole uncertainty, ...)
    samples: int = 16                            # trajectory samples per statement
    dtype: torch.dtype = torch.float64
    device: torch.device = torch.device("cpu")
    cache: dict[Any, Any] = field(default_factory=dict)   # per-statement caches (warm starts)
    generator: torch.Generator | None = None     # seeded randomness (Monte-Carlo task samples)

    def tensor(self, value: Any) -> Tensor:
        return torch.as_tensor(value, dtype=self.dtype, device=self.device)


@dataclass
class Statement:
    """One call of the program as the shadow program executes it."""

    index: int                     # position in ``Program.calls()`` order
    name: str                      # callee name
    line: int
    options: dict[str, Any] = field(default_factory=dict)  # e.g. {"planned": True, "demo": path}


Args = dict[str, Any]  # slot name -> Tensor (K, ...) for numeric slots, Python value otherwise


class ShadowSkill:
    """Base class of shadow skills. Subclasses set ``names`` and ``signatures`` and implement
    ``forward``; ``bounds`` gives default bounds per slot as ``(lo, hi)`` absolute values or as
    ``("rel", delta)`` around the initial value."""

    names: tuple[str, ...] = ()
    signatures: tuple[Signature, ...] = ()
    bounds: Mapping[str, tuple] = {}
    doc: str = ""
    residual: Callable[[SkillOutput, Args, RobotState], SkillOutput] | None = None

    def forward(self, stmt: Statement, args: Args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        raise NotImplementedError

    def scalar(self, args: Args, name: str, ctx: SkillContext, k: int) -> Tensor:
        """Slot ``name`` as a (K,) tensor: the argument, else the default of the skill's signature."""
        value = args.get(name)
        if value is None:
            value = self.signatures[0].slot(name).default
        return ctx.tensor(value).reshape(-1).expand(k)

    def __call__(self, stmt: Statement, args: Args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        out = self.forward(stmt, args, state, ctx)
        if self.residual is not None:
            out = self.residual(out, args, state)
        return out


def hold(state: RobotState, ctx: SkillContext, duration: Tensor | float, success: Tensor | float = 1.0,
         wrench: Tensor | None = None, end: RobotState | None = None) -> SkillOutput:
    """A segment in which the robot stays where it is (waits, IO, gripper actions)."""
    k, dof = state.q.shape
    n = 2
    q = state.q.unsqueeze(1).expand(k, n, dof)
    tcp = ctx.robot.tcp_pose(q)
    dur = torch.as_tensor(duration, dtype=state.q.dtype, device=state.q.device).expand(k)
    succ = torch.as_tensor(success, dtype=state.q.dtype, device=state.q.device).expand(k)
    w = wrench if wrench is not None else state.q.new_zeros(k, n, 6)
    return SkillOutput(q=q, tcp=tcp, wrench=w, duration=dur, success=succ, end=end or state)
