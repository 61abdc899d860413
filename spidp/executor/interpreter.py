"""The statement semantics of the executors: which call does what, as the controller runs it.

``Interpreter`` walks one cycle of a program (``spidp.shadow.executed_calls``: entry body in
order, user functions inlined, ``while`` bodies once, the first branch of an ``if``), binds
every call's arguments with the signature table and evaluates them from the IR, runs the
generated via-point blocks before their planned statement, and turns every motion into joint
position commands at the control rate (``spidp.executor.trajectory``: time laws, TCP lines by
IK, blends). What physically happens is the backend's (``spidp.executor.backend``): the
interpreter sends it the commands and reads back where the robot is.

Every motion sent is also kept in ``Interpreter.motions`` (``CommandedMotion``): the output
check (``spidp.executor.motions``) certifies them. Nothing here is shared with the shadow skills.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from spidp.lang import ir
from spidp.params.signatures import REQUIRED, bind, default_table
from spidp.params.task import held_at_start, object_name
from spidp.shadow.program import executed_calls
from ..planner.checker import check_trajectory
from ..planner.lie import pose_to_vec, vec_to_pose
from . import contact as cm
from .backend import ForceMode, InsertCommand, PlaceCommand, SearchCommand, WorldBackend
from .callmap import IO_CALLS, CallMap, MappedFunction
from .kinematics import Kinematics
from .profiles import retime
from .trajectory import Blender, joint_path, line_poses

JOINT_MOVES = {"movej", "MoveArm"}
LINEAR_MOVES = {"movel", "movep", "Approach", "Transfer", "Depart"}
MOTIONS = JOINT_MOVES | LINEAR_MOVES
SKILLS = ["SpiralSearch", "Insert", "Place", "Grasp", "Release", "MoveArm", "Approach", "Transfer", "Depart"]
VIA_DEFAULT_V, VIA_DEFAULT_A = 1.05, 1.4     # movej's defaults: skill-pseudocode vias before a tool-space statement


@dataclass
class StatementRecord:
    index: int                       # position in program.calls() (-1: a skill-pseudocode via-point comment)
    name: str
    line: int
    start: float
    end: float
    success: bool
    events: list[str] = field(default_factory=list)

    @property
    def duration(self) -> float:
        return self.end - self.start


@dataclass
class CommandedMotion:
    """One motion as the controller commands it (the output check certifies these)."""

    record: int                      # index into Interpreter.records
    kind: str                        # "joint", "linear", "via" (a generated block's move), "contact", "gripper"
    q: np.ndarray                    # (n, dof) commanded joints per control cycle (empty: not computed)
    start_q: np.ndarray              # (dof,) where it starts (the sample before the first)
    start: float                     # s
    end: float                       # s
    holding: str | None              # the task object the gripper holds (None: open)
    robot: Any                       # the controller's robot model (TCP offset of set_tcp)
    block: int | None = None         # index of the generated block (program.generated) it belongs to
    problem: str | None = None       # why it could not be computed (IK failed on a TCP line)
    end_q: np.ndarray | None = None  # (dof,) where a contact phase left the robot
    computed: bool = False           # its arguments are computed at run time: the path is not known before


class Unevaluable(Exception):
    pass


class PoseValue:
    """A pose value (as opposed to a joint vector) of the evaluator."""

    def __init__(self, vec) -> None:
        self.vec = np.asarray(vec, dtype=float).reshape(6)

    @property
    def matrix(self) -> np.ndarray:
        return vec_to_pose(torch.as_tensor(self.vec)).numpy()

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> "PoseValue":
        return cls(pose_to_vec(torch.as_tensor(m)).numpy())


def _is_pose(v) -> bool:
    return isinstance(v, PoseValue)


class _Computed:
    def __init__(self, why: str) -> None:
        self.why = why


class Args(dict):
    """Bound arguments; a slot computed at run time raises ``Unevaluable`` only when it is used."""

    def __getitem__(self, key):
        v = super().__getitem__(key)
        if isinstance(v, _Computed):
            raise Unevaluable(f"argument {key}: {v.why}")
        return v

    def get(self, key, default=None):
        return self[key] if key in self else default


class Interpreter:
    """Runs one cycle of ``program`` on ``backend`` (see the module docstring).

    ``config`` is an ``ExecutorConfig`` (ik_chunk, ik_jump, stop_on_failure, max_time);
    ``mapping`` a ``CallMap`` (``CallMap.build(task, ...)``); ``scene`` is used for the choice
    of the IK branch of a joint move to a pose (the branch whose arm is clear of the scene)."""

    def __init__(self, program: ir.Program, backend: WorldBackend, robot, start_q, task: dict,
                 config, scene=None, mapping: CallMap | None = None) -> None:
        self.program, self.backend, self.scene = program, backend, scene
        self.task, self.cfg = dict(task or {}), config
        self.kin = Kinematics(robot, config.ik_chunk, config.ik_jump)
        self.dt = backend.dt
        self.q = np.asarray(start_q, dtype=float).copy()      # the commanded reference the next motion starts from
        self.sent = self.q.copy()                              # the last commanded sample
        self.max_velocity = np.asarray(torch.as_tensor(robot.max_velocity, dtype=torch.float64))
        self.table = default_table()
        self.call_index = {id(c): i for i, c in enumerate(program.calls())}
        self.assigns: dict[str, list[ir.Expr]] = {}
        for node in program.walk():
            if isinstance(node, ir.Assign) and isinstance(node.target, ir.Name):
                self.assigns.setdefault(node.target.id, []).append(node.value)
        self.mapping = mapping if mapping is not None else CallMap.build(self.task)
        self.records: list[StatementRecord] = []
        self.motions: list[CommandedMotion] = []
        self.blender = Blender()
        self.holding: str | None = object_name(self.task) if held_at_start(self.task) else None
        self.wrench_mode: np.ndarray | None = None
        self.completed = False
        self.vias = self._via_blocks()

    @property
    def robot(self):
        return self.kin.robot

    # ------------------------------------------------------------------ evaluation
    def eval(self, e, depth: int = 0):
        if depth > 50:
            raise Unevaluable("recursion")
        if isinstance(e, (ir.Number, ir.String, ir.Bool)):
            return e.value
        if isinstance(e, ir.NoneLit):
            return None
        if isinstance(e, ir.Pose):
            return PoseValue([float(self.eval(i, depth + 1)) for i in e.items])
        if isinstance(e, ir.ListExpr):
            return [self.eval(i, depth + 1) for i in e.items]
        if isinstance(e, ir.Name):
            if e.id in ("True", "False"):
                return e.id == "True"
            for value in self.assigns.get(e.id, []):
                try:
                    return self.eval(value, depth + 1)
                except Unevaluable:
                    continue
            raise Unevaluable(f"{e.id} is not bound to a value")
        if isinstance(e, ir.UnaryOp):
            v = self.eval(e.operand, depth + 1)
            return (not v) if e.op == "not" else (-v if e.op == "-" else v)
        if isinstance(e, ir.BinOp):
            a, b = self.eval(e.left, depth + 1), self.eval(e.right, depth + 1)
            ops = {"+": lambda: a + b, "-": lambda: a - b, "*": lambda: a * b, "/": lambda: a / b}
            if e.op in ops and isinstance(a, (int, float)) and isinstance(b, (int, float)):
                return ops[e.op]()
            raise Unevaluable(f"operator {e.op}")
        if isinstance(e, ir.Subscript) and len(e.indices) == 1:
            base, i = self.eval(e.value, depth + 1), int(self.eval(e.indices[0], depth + 1))
            return (base.vec if _is_pose(base) else base)[i]
        if isinstance(e, ir.Call):
            args = [self.eval(a.value, depth + 1) for a in e.args if a.keyword is None]
            kw = {a.keyword: self.eval(a.value, depth + 1) for a in e.args if a.keyword is not None}
            return self.call_value(e.name, args, kw)
        raise Unevaluable(type(e).__name__)

    def call_value(self, name, args, kw):
        if name == "pose_trans" and len(args) == 2:
            return PoseValue.from_matrix(self.pose_of(args[0]) @ self.pose_of(args[1]))
        if name == "pose_add" and len(args) == 2:
            a, b = self.pose_of(args[0]), self.pose_of(args[1])
            m = np.eye(4)
            m[:3, :3] = b[:3, :3] @ a[:3, :3]
            m[:3, 3] = a[:3, 3] + b[:3, 3]
            return PoseValue.from_matrix(m)
        if name == "get_inverse_kin" and args:
            seed = kw.get("qnear", args[1] if len(args) > 1 else self.q)
            return list(self.kin.ik(self.pose_of(args[0]), np.asarray(seed, dtype=float)))
        if name == "get_actual_tcp_pose" and not args:
            return PoseValue.from_matrix(self.kin.fk(self.backend.q[None])[0])
        if name == "get_actual_joint_positions" and not args:
            return list(self.backend.q)
        if name in ("joints",):
            return [float(a) for a in args]
        if name in ("pose", "p") and len(args) == 6:
            return PoseValue([float(a) for a in args])
        raise Unevaluable(f"{name}() is computed at run time")

    def pose_of(self, v) -> np.ndarray:
        if _is_pose(v):
            return v.matrix
        if isinstance(v, list) and len(v) == 6:
            return PoseValue(v).matrix
        raise Unevaluable("not a pose")

    def bind_args(self, call: ir.Call) -> Args:
        """The call's arguments by slot, evaluated (signature defaults filled in)."""
        sig = self.table.lookup(call.name)
        out = Args()
        if sig is None:
            return out
        for slot, arg in bind(sig, call, self.program.source).items():
            try:
                out[slot] = self.eval(arg.value)
            except Unevaluable as exc:
                out[slot] = _Computed(str(exc))
        for s in sig.slots:
            if s.name not in out and s.default is not REQUIRED:
                out[s.name] = s.default
        return out

    def skill_args(self, skill: str, given: dict[str, Any]) -> Args:
        """Arguments of ``skill`` from mapped values, with its signature's defaults."""
        out = Args(given)
        sig = self.table.lookup(skill)
        for s in sig.slots if sig is not None else ():
            if s.name not in out and s.default is not REQUIRED:
                out[s.name] = s.default
        return out

    # ------------------------------------------------------------------ via-point blocks
    def _via_blocks(self) -> dict[int, list[dict]]:
        """Generated blocks of planned motions: their moves, keyed by the offset where the
        statement after the block starts (URScript movej calls; skill pseudocode comments
        ``# via joints(...) r=...``)."""
        text = self.program.source.text
        out: dict[int, list[dict]] = {}
        for b, (s, e) in enumerate(self.program.generated.spans):
            block = text[s:e]
            rest = text[e:]
            after = e + (len(rest) - len(rest.lstrip()))
            moves = []
            for call in self.program.calls():
                if s <= call.span.start < e and call.name == "movej":
                    moves.append({"call": call, "block": b})
            for m in re.finditer(r"#\s*via\s+joints\(([^)]*)\)\s*r=([-+0-9.eE]+)", block):
                moves.append({"q": [float(x) for x in m.group(1).split(",")], "r": float(m.group(2)),
                              "line": self.program.source.line_col(s + m.start())[0], "block": b})
            out[after] = moves
        return out

    # ------------------------------------------------------------------ the program
    def run(self) -> None:
        calls = executed_calls(self.program, self.mapping.inlined_never, known=set(SKILLS))
        steps: list[tuple[int, ir.Call | None, dict | None]] = []
        for index, call in calls:
            for via in self.vias.get(call.span.start, []):
                steps.append((index, None, via))
            steps.append((index, call, None))
        for k, (index, call, via) in enumerate(steps):
            nxt = steps[k + 1] if k + 1 < len(steps) else None
            next_is_motion = nxt is not None and (nxt[2] is not None or nxt[1].name in MOTIONS)
            if via is not None:
                ok = self.via_move(via, nxt[1] if nxt else None, next_is_motion)
            else:
                ok = self.statement(index, call, next_is_motion)
            if self.records:
                self.records[-1].end = self.backend.time
            if not next_is_motion and not self.stopped:
                self.flush_blend()
            if self.stopped:
                c = self.backend.collision
                self.records[-1].events.append(f"collision at t = {c.time:.3f} s: {c.describe()}: protective stop")
                self.records[-1].success = False
                break
            if self.cfg.stop_on_failure and not ok:
                break
            if self.backend.time > self.cfg.max_time:
                break
        else:
            self.completed = True

    @property
    def stopped(self) -> bool:
        return self.backend.collision is not None

    def flush_blend(self) -> None:
        rest = self.blender.flush(self.q)
        if rest is not None:
            self.send(rest, len(self.records) - 1, self.motions[-1].kind, self.motions[-1].block)
            self.records[-1].end = self.backend.time

    def new_record(self, index, name, line) -> int:
        self.records.append(StatementRecord(index, name, line, self.backend.time, self.backend.time, True))
        return len(self.records) - 1

    def statement(self, index: int, call: ir.Call, next_is_motion: bool, block: int | None = None) -> bool:
        line = self.program.source.line_col(call.span.start)[0]
        ri = self.new_record(index, call.name, line)
        rec = self.records[ri]
        try:
            ok = self.dispatch(call, ri, next_is_motion, block)
        except (Unevaluable, RuntimeError) as exc:
            rec.events.append(f"cannot execute: {exc}")
            if call.name in MOTIONS:
                kind = "linear" if call.name in LINEAR_MOVES else "joint" if block is None else "via"
                self.log_problem(ri, kind, str(exc), block, computed=isinstance(exc, Unevaluable))
            ok = False
        rec.end = self.backend.time
        rec.success = bool(ok) and not self.stopped
        return rec.success

    def dispatch(self, call: ir.Call, ri: int, next_is_motion: bool, block: int | None) -> bool:
        if call.name in self.mapping:
            return self.mapped_call(self.mapping[call.name], call, ri, next_is_motion)
        return self.run_skill(call.name, self.bind_args(call), ri, next_is_motion, block)

    def run_skill(self, name: str, args: Args, ri: int, next_is_motion: bool, block: int | None = None) -> bool:
        rec = self.records[ri]
        if name in MOTIONS:
            return self.motion(name, args, ri, next_is_motion, block)
        if name == "sleep":
            return self.outcome(self.backend.hold(float(args["t"]), ri), ri)
        if name in ("Grasp", "Release"):
            return self.gripper(name == "Grasp", ri)
        if name == "set_tcp":
            self.kin.robot = self.kin.robot.with_tcp(torch.as_tensor(self.pose_of(args["pose"])))
            self.backend.set_robot(self.kin.robot)
            rec.events.append("tool centre point set")
            return True
        if name == "force_mode":
            self.wrench_mode = np.asarray(args["wrench"], dtype=float)
            frame, selection = _known(args, "task_frame"), _known(args, "selection_vector")
            mode_type, limits = _known(args, "type"), _known(args, "limits")
            self.backend.force_mode(ForceMode(
                frame.matrix if _is_pose(frame) else None,
                np.asarray(selection if selection is not None else [0.0] * 6, dtype=float), self.wrench_mode,
                int(mode_type) if mode_type is not None else 2,
                np.asarray(limits, dtype=float) if limits is not None else None), ri)
            rec.events.append(f"force mode, wrench {[float(x) for x in self.wrench_mode]}")
            return True
        if name == "end_force_mode":
            self.wrench_mode = None
            self.backend.force_mode(None, ri)
            return True
        if name == "SpiralSearch":
            ext = args["spiral_extents"]
            ext = [float(ext)] * 2 if not isinstance(ext, list) else [float(x) for x in ext] * (2 if len(ext) == 1 else 1)
            force = args.get("contact_force")
            if force is None:           # a mapped def without a force slot: the force of force_mode
                force = self.force_mode_force(ri)
            return self.contact(ri, lambda: self.backend.spiral_search(
                SearchCommand((ext[0], ext[1]), float(args["pitch"]), float(force), speed=float(args["speed"])), ri))
        if name == "Insert":
            return self.contact(ri, lambda: self.backend.insert(
                InsertCommand(float(args["depth"]), float(args["pushing_force"]), float(args["speed"])), ri))
        if name == "Place":
            return self.place(ri, args)
        rec.events.append("no motion (not simulated)")
        return True

    def mapped_call(self, fn: MappedFunction, call: ir.Call, ri: int, next_is_motion: bool) -> bool:
        rec = self.records[ri]
        if fn.servo_spiral is not None:
            return self.servo_search(fn, call, ri)
        values = self.formal_values(fn, call)
        case = fn.case_for(values)
        io = call.name in IO_CALLS
        if case is None:
            if io:
                rec.events.append(f"digital out {values.get('n')} = {values.get('b')}")
                return True
            rec.events.append(f"no case of the mapping of {call.name} matches: no motion")
            return True
        if case.skill in ("Grasp", "Release"):
            ok = self.gripper(case.skill == "Grasp", ri)
            if io:
                rec.events.append("gripper " + ("closed" if case.skill == "Grasp" else "opened"))
            return ok
        given = {slot: values[p] for p, slot in case.rename.items() if p in values}
        given.update(case.fixed)
        return self.run_skill(case.skill, self.skill_args(case.skill, given), ri, next_is_motion)

    def formal_values(self, fn: MappedFunction, call: ir.Call) -> dict[str, Any]:
        """The call's arguments by the function's parameter names (those that evaluate)."""
        params = fn.params
        if not params:
            sig = self.table.lookup(call.name)
            params = tuple(s.name for s in sig.slots) if sig is not None else ()
        out: dict[str, Any] = {}
        positional = [a for a in call.args if a.keyword is None]
        for name, arg in list(zip(params, positional)) + [(a.keyword, a) for a in call.args if a.keyword]:
            try:
                out[name] = self.eval(arg.value)
            except Unevaluable:
                continue
        return out

    # ------------------------------------------------------------------ motions
    def send(self, q: np.ndarray, ri: int, kind: str, block: int | None = None) -> bool:
        """Send joint commands to the backend and log them; False after a protective stop."""
        start = self.backend.time
        self.motions.append(CommandedMotion(ri, kind, np.asarray(q, dtype=float), self.sent.copy(), start,
                                            start + len(q) * self.dt, self.holding, self.kin.robot, block))
        out = self.backend.follow(q, ri)
        self.records[ri].events.extend(out.events)
        self.motions[-1].end = self.backend.time
        if len(q):
            self.sent = np.asarray(q[-1], dtype=float).copy()
            # under force mode the arm complies: the next motion starts where it actually is
            self.q = self.backend.q.copy() if self.wrench_mode is not None else self.sent.copy()
        return not out.stopped

    def log_problem(self, ri: int, kind: str, problem: str, block: int | None = None, computed: bool = False) -> None:
        """A motion that could not be computed: logged without samples, with the reason."""
        self.motions.append(CommandedMotion(ri, kind, np.zeros((0, len(self.q))), self.sent.copy(), self.backend.time,
                                            self.backend.time, self.holding, self.kin.robot, block, problem,
                                            computed=computed))

    def outcome(self, out, ri: int) -> bool:
        self.records[ri].events.extend(out.events)
        self.q = self.backend.q.copy()
        self.sent = self.q.copy()
        return out.ok and not out.stopped

    def gripper(self, closed: bool, ri: int) -> bool:
        start = self.backend.time
        ok = self.outcome(self.backend.gripper(closed, ri), ri)
        self.holding = object_name(self.task) if closed else None
        self.motions.append(CommandedMotion(ri, "gripper", np.zeros((0, len(self.q))), self.sent.copy(), start,
                                            self.backend.time, self.holding, self.kin.robot, end_q=self.q.copy()))
        return ok

    def force_mode_force(self, ri: int) -> float:
        if self.wrench_mode is None:
            self.records[ri].events.append("no force_mode active: the search does not press on the part")
            return 0.0
        return abs(float(self.wrench_mode[2]))

    def contact(self, ri: int, run, start: float | None = None) -> bool:
        """A contact statement: the backend moves the robot; logged (times only) as a contact phase."""
        q0, t0 = self.sent.copy(), self.backend.time if start is None else start
        ok = self.outcome(run(), ri)
        self.motions.append(CommandedMotion(ri, "contact", np.zeros((0, len(q0))), q0, t0, self.backend.time,
                                            self.holding, self.kin.robot, end_q=self.backend.q))
        return ok

    def joint_goal(self, pose: np.ndarray) -> np.ndarray:
        """The configuration a joint move to a pose ends in: the IK solution nearest the current
        joints whose arm is clear of the scene (the rule of spidp's skill language; URScript's
        get_inverse_kin(x, qnear=q) is evaluated separately and picks the solution nearest q)."""
        first = self.kin.ik(pose, self.q)
        if self.scene is None or check_trajectory(self.robot, self.scene, first[None]).collision_free:
            return first
        seeds = np.repeat(self.q[None], 12, 0)
        seeds[:, 0] += np.linspace(-math.pi, math.pi, 13)[:-1]
        with torch.no_grad():
            q, ok = self.robot.inverse_kinematics(torch.as_tensor(pose).expand(12, 4, 4),
                                                  torch.as_tensor(seeds), max_iters=100)
        cands = sorted((float(np.abs(c - self.q).sum()), i) for i, c in enumerate(q.numpy()) if bool(ok[i]))
        for _, i in cands:
            if check_trajectory(self.robot, self.scene, q[i].numpy()[None]).collision_free:
                return q[i].numpy()
        return first

    def motion(self, name, args, ri, next_is_motion, block: int | None = None) -> bool:
        rec = self.records[ri]
        target = args.get("target", args.get("q", args.get("pose")))
        offset = float(args.get("offset") or 0.0)
        if target is None:
            if name == "Depart" and offset:
                target = PoseValue.from_matrix(self.kin.fk(self.q[None])[0])
            else:
                rec.events.append("no target: no motion")
                return True
        joint = name in JOINT_MOVES
        pose = None
        if _is_pose(target):
            pose = target.matrix
        elif offset:
            pose = self.kin.fk(np.asarray(target, dtype=float)[None])[0]
        if pose is not None and offset:
            pose = pose.copy()
            pose[:3, 3] -= offset * pose[:3, 2]
        v, a = float(args["v"]), float(args["a"])
        t = float(args.get("t") or 0.0)
        r = float(args.get("r", args.get("blend")) or 0.0)
        if joint:
            q1 = self.joint_goal(pose) if pose is not None else np.asarray(target, dtype=float)
            path, note = joint_path(self.q, q1, v, a, t, self.dt, self.max_velocity)
            if note:
                rec.events.append(note)
            return self.run_path(path, r if next_is_motion else 0.0, ri, "joint" if block is None else "via", block)
        if pose is None:
            pose = self.kin.fk(np.asarray(target, dtype=float)[None])[0]
        path, ok = self.line_path(pose, v, a, t)
        if not ok:
            problem = "linear path left the workspace or crossed a singularity (IK failed)"
            rec.events.append(problem)
            self.log_problem(ri, "linear", problem, block)
            return False
        return self.run_path(path, r if next_is_motion else 0.0, ri, "linear", block)

    def line_path(self, pose1: np.ndarray, v: float, a: float, t: float) -> tuple[np.ndarray, bool]:
        poses = line_poses(self.kin.fk(self.q[None])[0], pose1, v, a, t, self.dt)
        return self.kin.ik_batch(poses, self.q)

    def run_path(self, path: np.ndarray, r: float, ri: int, kind: str, block: int | None = None) -> bool:
        """Send a motion: the rest of a blended previous motion superposed on its first steps,
        slowed where a joint would exceed its limit, and with r > 0 cut where the blend into
        the next motion starts."""
        merged = self.blender.merge(path)
        timed = retime(self.sent, merged, self.dt, self.max_velocity)
        if timed is not merged:
            self.records[ri].events.append(f"slowed by {len(timed) - len(merged)} control cycles: "
                                           "a joint would exceed its speed limit")
        head, target = self.blender.cut(timed, r, self.kin.fk)
        if target is not None:
            self.records[ri].events.append(f"blend r = {r * 1000:.1f} mm starts "
                                           f"{(len(timed) - len(head)) * self.dt:.3f} s before the target")
        ok = self.send(head, ri, kind, block)
        if target is not None:
            self.q = target                 # the next motion is planned from the target
        if not ok:
            self.blender.remainder = None
        return ok

    def via_move(self, via: dict, following: ir.Call | None, next_is_motion: bool) -> bool:
        if "call" in via:
            call = via["call"]
            return self.statement(self.call_index[id(call)], call, next_is_motion, block=via["block"])
        ri = self.new_record(-1, "via", via["line"])
        v, a = VIA_DEFAULT_V, VIA_DEFAULT_A
        if following is not None and following.name in JOINT_MOVES:
            args = self.bind_args(following)
            v, a = float(args["v"]), float(args["a"])
        path, note = joint_path(self.q, np.asarray(via["q"]), v, a, 0.0, self.dt, self.max_velocity)
        if note:
            self.records[ri].events.append(note)
        ok = self.run_path(path, via["r"] if next_is_motion else 0.0, ri, "via", via["block"])
        self.records[ri].end = self.backend.time
        return ok

    # ------------------------------------------------------------------ contact statements
    def servo_search(self, fn: MappedFunction, call: ir.Call, ri: int) -> bool:
        """The task's spiral def: its arguments drive the search (angle step per servo cycle),
        the force is that of the active force_mode."""
        args = [self.eval(a.value) for a in call.args if a.keyword is None]
        spec = fn.servo_spiral
        radius, pitch = float(args[int(spec["radius"])]), float(args[int(spec["pitch"])])
        step = float(args[int(spec["step"])])
        force = self.force_mode_force(ri)
        return self.contact(ri, lambda: self.backend.spiral_search(
            SearchCommand((radius, radius), pitch, force, angle_step=step, function=call.name), ri))

    def place(self, ri: int, args: Args) -> bool:
        target = args["target"]
        pose = target.matrix if _is_pose(target) else self.kin.fk(np.asarray(target, dtype=float)[None])[0]
        # force-controlled placing is slow all the way: the approach too runs at the Place speed
        path, ok = self.line_path(pose, float(args["speed"]), float(cm.value(self.task, "place_acceleration")), 0.0)
        if not ok:
            self.records[ri].events.append("IK failed on the way to the placing pose")
            self.log_problem(ri, "linear", "IK failed on the way to the placing pose")
            return False
        path = retime(self.sent, path, self.dt, self.max_velocity)
        start = self.backend.time
        approach_end = start + len(path) * self.dt
        self.motions.append(CommandedMotion(ri, "linear", path, self.sent.copy(), start, approach_end,
                                            self.holding, self.kin.robot))
        self.sent = path[-1].copy()           # the descent starts at the placing pose
        return self.contact(ri, lambda: self.backend.place(
            PlaceCommand(path, pose, float(args["force"]), float(args["speed"])), ri), start=approach_end)


def _known(args: Args, key: str):
    """An argument's value, None where it is missing or computed at run time."""
    try:
        return args.get(key)
    except Unevaluable:
        return None
