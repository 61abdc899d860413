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

This module does not import torch until a skill runs, so that listing a program's parameters
(which needs every skill's signature and default bounds, not its maths) stays fast.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Callable, Mapping

from spidp.params.signatures import Signature

if TYPE_CHECKING:   # the types only: importing them would import torch, which finding parameters must not
    import torch
    from torch import Tensor

    from spidp.planner.problem import PlannerConfig, PlanResult
    from spidp.planner.robot import Attachment, Robot
    from spidp.planner.scene import Scene
    from spidp.planner.sdf import SDF
    from spidp.shadow.viachain import ViaChain


@dataclass
class RobotState:
    """The robot at a statement boundary, batched over K parameter sets."""

    q: Tensor                      # (K, dof) joint configuration
    attachment: Attachment | None = None   # the object held at the flange (``spidp.robot.Attachment``)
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
    plan: list[PlanResult] | None = None   # planner results of a planned motion, per start
    via: list[ViaChain] | None = None      # how a planned motion is written, per start

    def with_(self, **changes) -> "SkillOutput":
        return replace(self, **changes)


@dataclass
class SkillContext:
    """Everything a skill may need besides its arguments; built once per optimization."""

    robot: Robot                                 # the arm, its TCP and tool (``spidp.robot.Robot``)
    scene: Scene | None = None                   # the obstacles, None without a scene
    sdf: SDF | None = None                       # the scene's signed distance field (``sdf.query(points)``)
    planner_config: PlannerConfig | None = None  # DGPMP2-ND settings of a planned motion ([planner])
    waypoints: int | None = None                 # planner waypoints of a planned motion ([planner] waypoints)
    tolerance: float | None = None               # m, TCP deviation a planned motion's via-points may have ([check] tolerance)
    task: Mapping[str, Any] = field(default_factory=dict)  # task/scene meta (hole uncertainty, ...)
    samples: int = 16                            # trajectory samples per statement
    dtype: torch.dtype | None = None             # default torch.float64
    device: torch.device | str = "cpu"
    cache: dict[Any, Any] = field(default_factory=dict)   # per-statement caches (warm starts)
    generator: torch.Generator | None = None     # seeded randomness (Monte-Carlo task samples)

    def __post_init__(self) -> None:
        import torch
        self.dtype = torch.float64 if self.dtype is None else self.dtype
        self.device = torch.device(self.device)

    def tensor(self, value: Any) -> Tensor:
        import torch
        return torch.as_tensor(value, dtype=self.dtype, device=self.device)


@dataclass
class Statement:
    """One call of the program as the shadow program executes it."""

    index: int                     # position in ``Program.calls()`` order
    name: str                      # callee name
    line: int
    options: dict[str, Any] = field(default_factory=dict)  # e.g. {"planned": True, "demo": path}
    blends: bool = True            # a motion runs next, so a blend radius applies (False: it stops at its target)


Args = dict[str, Any]  # slot name -> Tensor (K, ...) for numeric slots, Python value otherwise


class ShadowSkill:
    """Base class of shadow skills. Subclasses set ``signatures`` (one per statement name the skill
    handles) and implement ``forward``. ``bounds`` gives default bounds per slot as ``(lo, hi)``
    absolute values or as ``("rel", delta)`` around the initial value; a slot not named there
    takes the bounds of its signature's ``Slot.bounds``. ``names`` may be left out: the statement
    names are the signatures' names, and the plugin registry refuses a skill whose ``names``
    disagree with them."""

    names: tuple[str, ...] = ()
    signatures: tuple[Signature, ...] = ()
    bounds: Mapping[str, tuple] = {}
    task_keys: Mapping[str, str] = {}   # ``[task]`` keys the skill reads (key -> meaning), for the config check
    doc: str = ""
    residual: Callable[[SkillOutput, Args, RobotState], SkillOutput] | None = None

    def statement_names(self) -> tuple[str, ...]:
        """The statement names the skill handles (those of its signatures)."""
        return tuple(sig.name for sig in self.signatures)

    def default_bounds(self, slot: str) -> tuple | None:
        """The skill's default bounds for ``slot``: its ``bounds`` entry, else the slot's own."""
        spec = self.bounds.get(slot)
        if spec is None:
            for sig in self.signatures:
                found = sig.slot(slot)
                if found is not None and found.bounds is not None:
                    return found.bounds
        return spec

    def forward(self, stmt: Statement, args: Args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        raise NotImplementedError

    def pure(self, stmt: Statement, args: Args) -> bool:
        """Whether ``forward`` of this statement is a function of its arguments and start state
        alone (it warms no cache that changes what it gives, draws no randomness per call): then
        an outer iteration that gives it the same bits without gradient reuses the last output
        (``ShadowProgram.forward``). False unless a skill says so."""
        return False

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


class LazySkill(ShadowSkill):
    """A skill known by its signatures whose implementation (``"module:Class"``) is imported on
    first use: the built-in skills are registered this way, so that finding parameters never
    imports torch. Attributes the implementation defines (``joint_space``, ...) pass through."""

    def __init__(self, target: str, signatures: tuple[Signature, ...]) -> None:
        self.target = target
        self.signatures = tuple(signatures)
        self.names = self.statement_names()
        self._impl: ShadowSkill | None = None

    @property
    def impl(self) -> ShadowSkill:
        if self._impl is None:
            module, _, name = self.target.partition(":")
            skill = getattr(importlib.import_module(module), name)()
            if skill.statement_names() != self.names:
                raise TypeError(f"{self.target} handles {skill.statement_names()}, registered as {self.names}")
            self._impl = skill
        return self._impl

    @property
    def doc(self) -> str:  # type: ignore[override]
        return self.impl.doc

    def default_bounds(self, slot: str) -> tuple | None:
        return super().default_bounds(slot) if self._impl is None else self._impl.default_bounds(slot)

    def forward(self, stmt: Statement, args: Args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        return self.impl.forward(stmt, args, state, ctx)

    def pure(self, stmt: Statement, args: Args) -> bool:
        return self.impl.pure(stmt, args)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.impl, name)


def hold(state: RobotState, ctx: SkillContext, duration: Tensor | float, success: Tensor | float = 1.0,
         wrench: Tensor | None = None, end: RobotState | None = None) -> SkillOutput:
    """A segment in which the robot stays where it is (waits, IO, gripper actions)."""
    import torch
    k, dof = state.q.shape
    n = 2
    q = state.q.unsqueeze(1).expand(k, n, dof)
    tcp = ctx.robot.tcp_pose(q)
    dur = torch.as_tensor(duration, dtype=state.q.dtype, device=state.q.device).expand(k)
    succ = torch.as_tensor(success, dtype=state.q.dtype, device=state.q.device).expand(k)
    w = wrench if wrench is not None else state.q.new_zeros(k, n, 6)
    return SkillOutput(q=q, tcp=tcp, wrench=w, duration=dur, success=succ, end=end or state)
