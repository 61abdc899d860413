"""The shadow program: the executed statements of a program, each bound to its shadow skill.

``ShadowProgram.build`` walks the program as the controller would run one cycle of it with the
default inputs (one path: the output check, ``spidp.executor.paths``, follows every path): the
entry body in order, calls of user functions inlined with their call site's arguments, ``while``
bodies once, the first branch of an ``if``; ``def``/``thread``/``sec`` bodies run only where
they are called, threads never (they run beside the program and cannot be predicted). Each
executed call gets its skill from the registry (or the opaque step) and the sources of its
arguments: a program parameter, a literal constant, or unknown (computed at run time); inside
a function, a parameter's source is the call site's argument, so a free value inside a function
is optimized through every call site. ``forward`` chains the skills from a start state and
returns the whole predicted trajectory; an error of a skill names its statement.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Collection, Mapping

import torch
from torch import Tensor

from spidp.lang import ir
from spidp.lang.diagnostics import ConfigError, Note, SpidpError
from spidp.params.defaults import IK_FUNCTION
from spidp.params.find import Parameter
from spidp.planner.lie import vec_to_pose
from spidp.params.signatures import SignatureTable, bind
from spidp.shadow.computed import computed_pose, evaluate
from spidp.shadow.memo import remembered, segment, segment_parts
from spidp.shadow.skill import RobotState, ShadowSkill, SkillContext, SkillOutput, Statement

MAX_CALL_DEPTH = 32
TARGET_SLOTS = ("q", "pose", "target", "pose_to", "pose_via")   # the slots that hold where a motion goes


@dataclass
class BoundStatement:
    stmt: Statement
    skill: ShadowSkill
    params: dict[str, Parameter]     # slot -> parameter
    constants: dict[str, Any]        # slot -> literal Python value
    opaque: bool
    computed: dict[str, Any] = field(default_factory=dict)   # slot -> spidp.shadow.computed.ComputedPose


@dataclass
class ProgramTrajectory:
    """The predicted trajectory of one program cycle, batched over K parameter sets."""

    segments: list[SkillOutput]
    statements: list[BoundStatement]
    starts: Tensor       # (K, S) start time of each statement (s)
    durations: Tensor    # (K, S)

    @property
    def cycle_time(self) -> Tensor:
        return self.durations.sum(-1)

    @property
    def success(self) -> Tensor:
        """Probability that every statement succeeds (K,)."""
        return torch.stack([s.success for s in self.segments], -1).prod(-1)

    def times(self) -> list[Tensor]:
        """Per segment, the time stamps (K, N) of its samples."""
        out = []
        for j, seg in enumerate(self.segments):
            n = seg.q.shape[1]
            s = torch.linspace(0.0, 1.0, n, dtype=seg.q.dtype, device=seg.q.device)
            out.append(self.starts[:, j:j + 1] + s[None] * self.durations[:, j:j + 1])
        return out


def executed_calls(program: ir.Program, known: Collection[str],
                   mapped: frozenset[str] = frozenset()) -> list[tuple[int, ir.Call]]:
    """The statement calls of one program cycle, in execution order, with their index in
    ``program.calls()`` (``executed_statements`` without the call-site bindings)."""
    return [(i, c) for i, c, _ in executed_statements(program, known, mapped)]


def executed_statements(program: ir.Program, known: Collection[str],
                        mapped: frozenset[str] = frozenset()) -> list[tuple[int, ir.Call, dict[str, ir.Expr]]]:
    """The statement calls of one program cycle, in execution order, with their index in
    ``program.calls()`` and, inside a user function, what its parameters are bound to (the call
    site's argument expressions, resolved through outer calls).

    ``mapped`` names functions that stand for a skill (config mappings of user functions):
    they are executed as one statement, never inlined, even where the program defines them.
    An assignment whose value is a call of a known skill (``known``: the caller's skills, e.g.
    a job's) or of a mapped function (``found = spiral_search(...)``) is an executed statement
    too. Calls inside spidp's generated blocks (``Program.generated``) are skipped."""
    index = {id(c): i for i, c in enumerate(program.calls())}
    generated = program.generated
    funcs: dict[str, ir.FuncDef] = {}
    for node in program.walk():
        if isinstance(node, ir.FuncDef) and node.kind in ("def", "sub"):
            funcs.setdefault(node.name, node)
    out: list[tuple[int, ir.Call, dict[str, ir.Expr]]] = []

    def statement_call(stmt) -> ir.Call | None:
        if isinstance(stmt, ir.ExprStmt) and isinstance(stmt.expr, ir.Call):
            return stmt.expr
        if isinstance(stmt, ir.Assign) and isinstance(stmt.value, ir.Call) \
                and (stmt.value.name in mapped or stmt.value.name in known):
            return stmt.value
        return None

    def run(body: list, depth: int, binding: dict[str, ir.Expr]) -> None:
        for stmt in body:
            if generated and generated.contains(stmt.span.start):
                continue
            call = statement_call(stmt)
            if call is not None:
                target = None if call.name in mapped else funcs.get(call.name)
                if target is not None and depth < MAX_CALL_DEPTH:
                    run(target.body, depth + 1, call_binding(target, call, binding))
                else:
                    out.append((index[id(call)], call, binding))
            elif isinstance(stmt, ir.While):
                run(stmt.body, depth, binding)
            elif isinstance(stmt, ir.If) and stmt.branches:
                run(stmt.branches[0].body, depth, binding)

    top_runs = any(isinstance(s, (ir.ExprStmt, ir.While, ir.If)) or statement_call(s) is not None
                   for s in program.body if not (generated and generated.contains(s.span.start)))
    if top_runs:
        run(program.body, 0, {})
    else:
        defs = [s for s in program.body if isinstance(s, ir.FuncDef) and s.kind in ("def", "sub")]
        if defs:
            run(defs[-1].body, 1, {})
    return out


def call_binding(fn: ir.FuncDef, call: ir.Call, outer: dict[str, ir.Expr]) -> dict[str, ir.Expr]:
    """What ``fn``'s parameters are bound to at ``call``: its argument expressions (a name bound
    by an outer call resolved to that call's argument), else the parameter's default."""
    out: dict[str, ir.Expr] = {}
    positional = [a for a in call.args if a.keyword is None]
    for param, arg in zip(fn.params, positional):
        out[param.name] = resolve(arg.value, outer)
    for arg in call.args:
        if arg.keyword is not None:
            out[arg.keyword] = resolve(arg.value, outer)
    for param in fn.params:
        if param.name not in out and param.default is not None:
            out[param.name] = param.default
    return out


def resolve(expr: ir.Expr, binding: dict[str, ir.Expr]) -> ir.Expr:
    """``expr``, or what it stands for when it names a parameter of the function it is in."""
    return binding.get(expr.id, expr) if isinstance(expr, ir.Name) else expr


def _ik_seed(expr: ir.Node, calls_index: dict[int, int], by_use: dict) -> "Parameter | list | None":
    """The ``qnear`` of a ``get_inverse_kin(x, qnear=...)`` target: a parameter, a literal list,
    or None when there is none (or it is computed)."""
    if not (isinstance(expr, ir.Call) and expr.name == IK_FUNCTION):
        return None
    use = (calls_index[id(expr)], "qnear")
    if use in by_use:
        return by_use[use]
    arg = next((a for a in expr.args if a.keyword == "qnear"), expr.args[1] if len(expr.args) > 1 and
               expr.args[1].keyword is None else None)
    if arg is None:
        return None
    try:
        return ir.literal_value(arg.value)
    except ValueError:
        return None


def _check_free(program: ir.Program, sig, stmt: Statement, call: ir.Call, slots: dict, ps: dict,
                consts: dict) -> None:
    """A motion whose target is only known at run time cannot tell the optimization what its
    free values change: that is an error at the free value, not a traceback later."""
    free = [p for p in ps.values() if p.free]
    if not free or not sig.motion or not sig.slots or not sig.slots[0].required:
        return
    target = sig.slots[0].name
    if target in ps or target in consts:
        return
    arg = slots.get(target)
    where = program.source.snippet(arg.span) if arg is not None else target
    line = program.source.line_col(call.span.start)[0]
    raise ConfigError(f"{free[0].name} is free, but the {call.name} at line {line} that uses it moves to a "
                      f"target known only at run time ({where}): the optimization cannot see what it changes",
                      source=program.source, span=free[0].span,
                      notes=["give the target a value the program states (a literal, a global, or a function "
                             "argument that is one at every call site), or leave this value fixed"])


def tensor_value(param: Parameter, flat: Tensor) -> Tensor:
    """Turn a parameter's flat values (K, size) into what skills take: a pose (K, 4, 4), a vector
    (K, n) or a scalar (K,)."""
    if param.kind == "pose":
        return vec_to_pose(flat)
    if param.kind in ("scalar", "int") or param.size == 1:
        return flat[:, 0]
    return flat


class ShadowProgram:
    """A program's executed statements bound to shadow skills, ready for ``forward``."""

    def __init__(self, program: ir.Program, params: list[Parameter], statements: list[BoundStatement],
                 ctx: SkillContext) -> None:
        self.program = program
        self.params = params
        self.statements = statements
        self.ctx = ctx
        self.start_attachment = None      # the object held before the program runs (spidp.params.task.held_at_start)
        self.start_holding: str | None = None

    @classmethod
    def build(cls, program: ir.Program, params: list[Parameter], skills: Mapping[str, ShadowSkill],
              table: SignatureTable, ctx: SkillContext, opaque: ShadowSkill,
              options: Mapping[int, dict] | None = None,
              mapped: frozenset[str] = frozenset()) -> "ShadowProgram":
        """Bind every executed call. ``options`` maps call indices to statement options
        (``planned``, ``demo``) from annotations or the config; ``mapped`` names user functions
        that stand for a skill (not inlined, see ``executed_calls``)."""
        by_use = {use: p for p in params for use in p.uses}
        by_name = {p.name: p for p in params}
        assigned: dict[str, list[ir.Expr]] = {}
        for node in program.walk():
            if isinstance(node, ir.Assign) and isinstance(node.target, ir.Name):
                assigned.setdefault(node.target.id, []).append(node.value)
        calls_index = {id(c): i for i, c in enumerate(program.calls())}
        base_dir = str(Path(program.source.name).parent)  # relative file arguments (a demonstration CSV)
        bound = []
        for index, call, binding in executed_statements(program, set(skills), frozenset(mapped)):
            line = program.source.line_col(call.span.start)[0]
            stmt = Statement(index, call.name, line,
                             {"base_dir": base_dir, **(options or {}).get(index, {})})
            skill = skills.get(call.name)
            sig = table.lookup(call.name)
            if skill is None or sig is None:
                bound.append(BoundStatement(stmt, opaque, {}, {}, True))
                continue
            slots = bind(sig, call, program.source)
            ps, consts, computed = {}, {}, {}
            for slot, arg in slots.items():
                value = resolve(arg.value, binding)
                spec = computed_pose(value, calls_index, by_use)   # pose_trans(P, p[...]) of known values
                if spec is not None and (by_use.get((index, slot)) is None or by_use[(index, slot)].value is None):
                    computed[slot] = spec
                elif (index, slot) in by_use:
                    ps[slot] = by_use[(index, slot)]
                elif value is not arg.value and isinstance(value, ir.Name) and value.id in by_name:
                    ps[slot] = by_name[value.id]      # a function's parameter bound to a program parameter
                else:
                    if value is not arg.value and isinstance(value, ir.Name) and len(assigned.get(value.id, ())) == 1:
                        value = assigned[value.id][0]  # ... or to a variable assigned once
                    try:
                        consts[slot] = ir.literal_value(value)
                    except ValueError:
                        pass
                seed = _ik_seed(value, calls_index, by_use)
                if seed is not None:  # movej(get_inverse_kin(X_p, qnear=X_q)): the controller's branch choice
                    (ps if isinstance(seed, Parameter) else consts)["qnear"] = seed
            _check_free(program, sig, stmt, call, slots, ps, consts)
            bound.append(BoundStatement(stmt, skill, ps, consts, False, computed))
        for b, after in zip(bound, bound[1:] + [None]):   # the controller blends only into a motion
            sig = table.lookup(after.stmt.name) if after is not None else None
            b.stmt.blends = bool(sig is not None and sig.motion)
        return cls(program, params, bound, ctx)

    def arguments(self, b: BoundStatement, values: Mapping[str, Tensor],
                  state: RobotState | None = None) -> dict[str, Any]:
        """The statement's arguments for ``values``; ``state``: where the robot stands when it
        evaluates them (a target computed from ``get_actual_tcp_pose()`` needs it)."""
        args: dict[str, Any] = dict(b.constants)
        for slot, p in b.params.items():
            if p.name in values:
                args[slot] = tensor_value(p, values[p.name])
            elif p.value is not None and p.literals:
                args[slot] = self._constant(p)
            elif p.value is not None and not p.literals:
                args[slot] = p.value  # a fixed non-numeric or nested value (string, bool, demonstration)
            else:
                args[slot] = None
        reads_tcp = state is not None and any(spec.reads_tcp for spec in b.computed.values())
        tcp = self.ctx.robot.tcp_pose(state.q) if reads_tcp else None
        for slot, spec in b.computed.items():
            args[slot] = evaluate(spec, lambda p: self._pose_value(p, values), self.ctx.tensor, tcp)
        for slot, value in list(args.items()):
            if isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value):
                pose = len(value) == 6 and self._is_pose_slot(b, slot)
                args[slot] = remembered(self.ctx.cache, ("literal", b.stmt.index, slot), (value, pose),
                                        lambda: _literal(self.ctx.tensor(value).unsqueeze(0), pose))
        return args

    def _pose_value(self, p: Parameter, values: Mapping[str, Tensor]) -> Tensor | None:
        """A pose parameter's value (K, 4, 4) for an expression of it (None: not a known pose)."""
        if p.kind != "pose":
            return None
        if p.name in values:
            return tensor_value(p, values[p.name])
        if p.value is not None and p.literals:
            return self._constant(p)
        return None

    def _constant(self, p: Parameter) -> Tensor:
        """A fixed parameter's value as skills take it, made once (a pose's matrix is a dozen small
        ops that every outer iteration would repeat)."""
        init = p.initial()
        return remembered(self.ctx.cache, ("constant", p.name), (p.kind, p.size, init),
                          lambda: tensor_value(p, self.ctx.tensor(init).unsqueeze(0)))

    @staticmethod
    def _is_pose_slot(b: BoundStatement, slot: str) -> bool:
        return slot in ("pose", "target", "pose_to", "pose_via")

    def _locate(self, err: SpidpError, b: BoundStatement) -> None:
        """Point a skill's error (an unreachable target) at its statement, with a note where the
        statement's target variable was assigned (``global Pre_grasp_p=p[...]``)."""
        call = list(self.program.calls())[b.stmt.index]
        err.source, err.span, err.path = self.program.source, call.span, self.program.source.name
        for slot in TARGET_SLOTS:
            param = b.params.get(slot)
            if param is not None and not param.span.overlaps(call.span):
                err.notes.insert(0, Note(f"{param.name} is assigned here", self.program.source, param.span))
                break

    def forward(self, values: Mapping[str, Tensor], start_q: Tensor) -> ProgramTrajectory:
        """Chain every statement from ``start_q`` (K, dof); ``values`` maps free parameter names
        to their flat values (K, size)."""
        state = RobotState(start_q, self.start_attachment, self.start_holding)
        segments = []
        for b in self.statements:
            try:
                out = self._run(b, self.arguments(b, values, state), state)
            except SpidpError as err:
                if err.span is None:
                    self._locate(err, b)
                raise
            segments.append(out)
            state = out.end
        durations = torch.stack([s.duration.expand(start_q.shape[0]) for s in segments], -1) if segments \
            else start_q.new_zeros(start_q.shape[0], 0)
        starts = torch.cumsum(durations, -1) - durations
        return ProgramTrajectory(segments, self.statements, starts, durations)

    def _run(self, b: BoundStatement, args: dict[str, Any], state: RobotState) -> SkillOutput:
        """The statement's segment. A pure skill (``ShadowSkill.pure``, no learned residual) given
        the same arguments and start state as in the last outer iteration, none with a gradient,
        gives the same segment: it is reused (``spidp.shadow.memo``), as most statements of a
        program are untouched by the free values."""
        skill = b.skill
        if skill.residual is not None or not skill.pure(b.stmt, args):
            return skill(b.stmt, args, state, self.ctx)
        return segment(remembered(self.ctx.cache, ("statement", b.stmt.index),
                                  (b, args, state.q, state.attachment, state.holding),
                                  lambda: segment_parts(skill(b.stmt, args, state, self.ctx))))


def _literal(t: Tensor, pose: bool) -> Tensor:
    return vec_to_pose(t) if pose else t
