"""The statement semantics of the executors: which call does what, as the controller runs it.

``Interpreter`` is the controller on one path through a program: the commanded joints the next
motion starts from, the last sample sent, a blended motion waiting for the statement after it,
the TCP (``set_tcp``), what the gripper holds, force mode, the variables (``values.Env``: flow
sensitive, with URScript's scoping) and whether the robot's state is known. It runs one
statement at a time; which statements run, in which order and on how many paths is decided by
the explorer (``spidp.executor.paths``): the judges run one path, the output check every path,
on copies of this state (``fork``). Arguments are bound with the signature table and evaluated
from the IR; generated via-point blocks run before their planned statement; every motion
becomes joint position commands at the control rate (``spidp.executor.trajectory``: time laws,
TCP lines and arcs by IK, blends). What physically happens is the backend's
(``spidp.executor.backend``): the interpreter sends it the commands and reads back where the
robot is.

A blend is decided when the next statement of the path is known: a motion with r > 0 waits
(``pending``); a motion after it cuts it where the blend starts and carries its rest, anything
else sends it whole (the robot stops at its target). Every motion sent is also kept in
``Interpreter.motions`` (``CommandedMotion``): the output check (``spidp.executor.motions``)
certifies them. Nothing here is shared with the shadow skills.
"""
from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from spidp.lang import ir
from spidp.params.defaults import MOVEJ_A, MOVEJ_V
from spidp.params.find import call_labels
from spidp.params.signatures import REQUIRED, SKILL_NAMES, bind, default_table, foreign_skills
from spidp.params.task import held_at_start, object_name
from spidp.shadow.ikgrad import IK_MARGIN, ik_solutions
from ..planner.lie import so3_exp
from . import contact as cm
from .backend import ForceMode, InsertCommand, PlaceCommand, SearchCommand, WorldBackend
from .callmap import IO_CALLS, CallMap, MappedFunction
from .ik_tracking import Kinematics
from .timelaws import retime
from .trajectory import Blender, arc_poses, joint_path, line_poses, speed_profile
from .values import Env, PoseValue, Unevaluable, Unknown, is_pose

JOINT_MOVES = {"movej", "MoveArm"}
LINEAR_MOVES = {"movel", "movep", "servoc", "Approach", "Transfer", "Depart"}
MOTIONS = JOINT_MOVES | LINEAR_MOVES | {"movec"}          # the statements a blend carries into
SPEED_MOVES = {"speedj", "speedl"}
#: motion statements the check does not model: after them the robot's state is not known
UNMODELLED = {"freedrive_mode": "the arm is moved by hand (freedrive)",
              "teach_mode": "the arm is moved by hand (teach mode)",
              "direct_torque": "the joints are driven by torques",
              "track_conveyor_linear": "the TCP follows a conveyor",
              "track_conveyor_circular": "the TCP follows a conveyor",
              "path_offset_enable": "a path offset is added at run time"}
MOVING = MOTIONS | SPEED_MOVES | {"servoj", "SpiralSearch", "Insert", "Place"} | set(UNMODELLED)
SKILLS = SKILL_NAMES   # the skill pseudocode's skills (their home: spidp.params.signatures)
VIA_DEFAULT_V, VIA_DEFAULT_A = MOVEJ_V, MOVEJ_A   # movej's defaults: skill-pseudocode vias before a tool-space statement
CONSTANTS = {"pi": math.pi}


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
    computed: bool = False           # not certified: its start or target is only known at run time (``problem`` says why)
    event: int | None = None         # the explorer's event of its statement (where the path came from)
    context: str | None = None       # the function call it runs in: "place_box(Box_2_p) (call at line 57)"
    compliant: bool = False          # commanded under force_mode (the arm may yield along the compliant axes)
    ik: dict | None = None           # a pose target's IK: pose, seed, solutions nearest first, the chosen one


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


@dataclass
class _Pending:
    """A blended motion waiting for the next statement of its path."""

    path: np.ndarray                 # its commanded samples (retimed, the previous blend merged in)
    r: float                         # blend radius, m
    record: int
    kind: str
    block: int | None
    event: int | None
    ik: dict | None


class Interpreter:
    """The controller's state on one path of ``program`` and the semantics of each statement
    (see the module docstring); ``run`` runs the judges' one path.

    ``config`` is an ``ExecutorConfig`` (ik_chunk, ik_jump, stop_on_failure, max_time);
    ``mapping`` a ``CallMap`` (``CallMap.build(task, ...)``); ``scene`` is used for the choice
    of the IK branch of a joint move to a pose (the branch whose arm is clear of the scene)."""

    def __init__(self, program: ir.Program, backend: WorldBackend, robot, start_q, task: dict,
                 config, scene=None, mapping: CallMap | None = None) -> None:
        self.program, self.backend, self.scene = program, backend, scene
        self.task, self.cfg = dict(task or {}), config
        self.kin = Kinematics(robot, config.ik_chunk, config.ik_jump)
        self.start_robot = robot
        self.dt = backend.dt
        self.q = np.asarray(start_q, dtype=float).copy()      # the commanded reference the next motion starts from
        self.sent = self.q.copy()                              # the last commanded sample
        self.max_velocity = np.asarray(torch.as_tensor(robot.max_velocity, dtype=torch.float64))
        self.table = default_table()
        self.call_index = {id(c): i for i, c in enumerate(program.calls())}
        self.labels = call_labels(program)
        self.assigns: dict[str, list[ir.Expr]] = {}
        for node in program.walk():
            if isinstance(node, ir.Assign) and isinstance(node.target, ir.Name):
                self.assigns.setdefault(node.target.id, []).append(node.value)
        self.mapping = mapping if mapping is not None else CallMap.build(self.task)
        self.foreign_skills = foreign_skills(program)   # URScript knows the skills only through a mapping
        self.records: list[StatementRecord] = []
        self.motions: list[CommandedMotion] = []
        self.blender = Blender()
        self.pending: _Pending | None = None
        self.holding: str | None = object_name(self.task) if held_at_start(self.task) else None
        self.wrench_mode: np.ndarray | None = None
        self.completed = False
        self.vias = self._via_blocks()
        # the path's own state, beside the controller's
        self.env = Env()
        self.fallback = True              # a name with no value on this path: its first evaluable assignment (judges)
        self.exploring = False            # the output check: track what is only known at run time
        self.unknown: str | None = None   # why the robot's state is not known (exploring)
        self.call_results: dict[int, Any] = {}   # id(call) -> value of a user function called in an expression
        self.call_contexts: tuple[str, ...] = ()   # the function calls the path is in, innermost last
        self.returned: Any = None         # the value the function call being left gives back
        self.events = None                # the explorer's EventLog (exploring)
        self.at: int | None = None        # the path's last event
        self.stmt_event: int | None = None
        self.loops: dict[Any, tuple[int, Any]] = {}   # id(While) (or "restart") -> (visits, state at the last visit)
        self.forced_ik: int | None = None   # the explorer's pick among the IK solutions the controller may take
        self.ik_options = 1                 # how many solutions the last pose target had within IK_MARGIN
        self.last_ik: dict | None = None    # the IK of the statement running (for the check's note)
        self.merged_into: tuple[Any, int] | None = None   # the path this one joined (its motions from there on)
        self.moved = False                  # a motion has been commanded (before one, where the robot stands is only an assumption)
        self._stop_logged = False

    @property
    def robot(self):
        return self.kin.robot

    @property
    def context(self) -> str | None:
        """The function call the path is in: ``place_box(Box_2_p) (call at line 57)``."""
        return self.call_contexts[-1] if self.call_contexts else None

    def fork(self) -> "Interpreter":
        """An independent copy of this path's state (the backend included) to follow another branch."""
        new = copy.copy(self)
        new.kin = copy.copy(self.kin)
        new.blender = copy.copy(self.blender)
        new.env = self.env.copy()
        new.records = list(self.records)
        if new.records:       # the last record may still change (a blend resolved, a tail sent)
            last = new.records[-1]
            new.records[-1] = StatementRecord(last.index, last.name, last.line, last.start, last.end, last.success,
                                              list(last.events))
        new.motions = list(self.motions)
        new.call_results = dict(self.call_results)
        new.loops = dict(self.loops)
        new.backend = fork_backend(self.backend, (self.kin.robot, self.start_robot, self.scene))
        return new

    # ------------------------------------------------------------------ evaluation
    def eval(self, e, depth: int = 0):
        if depth > 50:
            raise Unevaluable("recursion")
        if isinstance(e, (ir.Number, ir.String, ir.Bool)):
            return e.value
        if isinstance(e, ir.NoneLit):
            return None
        if isinstance(e, ir.Pose):
            items = [self.eval(i, depth + 1) for i in e.items]
            if len(items) != 6 or not all(_number(x) for x in items):
                raise Unevaluable("a pose whose elements are not six numbers")
            return PoseValue(items)
        if isinstance(e, ir.ListExpr):
            return [self.eval(i, depth + 1) for i in e.items]
        if isinstance(e, ir.Name):
            return self.name_value(e.id, depth)
        if isinstance(e, ir.UnaryOp):
            v = self.eval(e.operand, depth + 1)
            if e.op == "not":
                return not _truth(v)
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise Unevaluable(f"operator {e.op} on {type(v).__name__}")
            return -v if e.op == "-" else v
        if isinstance(e, ir.BinOp):
            return _binary(e.op, self.eval(e.left, depth + 1), self.eval(e.right, depth + 1))
        if isinstance(e, ir.Subscript) and len(e.indices) == 1:
            base, i = self.eval(e.value, depth + 1), self.eval(e.indices[0], depth + 1)
            if isinstance(i, bool) or not isinstance(i, (int, float)) or int(i) != i:
                raise Unevaluable("a subscript that is not an integer")
            try:
                return (base.vec if is_pose(base) else base)[int(i)]
            except (IndexError, TypeError, KeyError):
                raise Unevaluable("a subscript out of range") from None
        if isinstance(e, ir.Call):
            if id(e) in self.call_results:
                value = self.call_results[id(e)]
                if isinstance(value, Unknown):
                    raise Unevaluable(value.why)
                return value
            args = [self.eval(a.value, depth + 1) for a in e.args if a.keyword is None]
            kw = {a.keyword: self.eval(a.value, depth + 1) for a in e.args if a.keyword is not None}
            return self.call_value(e.name, args, kw)
        raise Unevaluable(f"{type(e).__name__.lower()} is computed at run time")

    def name_value(self, name: str, depth: int = 0):
        if name in ("True", "False"):
            return name == "True"
        if self.env.bound(name):
            value = self.env.lookup(name)
            if isinstance(value, Unknown):
                raise Unevaluable(value.why)
            return value
        if name in CONSTANTS:
            return CONSTANTS[name]
        if self.fallback:        # the judges' rule: the first assignment of the name that evaluates
            for value in self.assigns.get(name, []):
                try:
                    return self.eval(value, depth + 1)
                except Unevaluable:
                    continue
        raise Unevaluable(f"{name} is not bound to a value")

    def call_value(self, name, args, kw):
        if name == "pose_trans" and len(args) == 2:
            return PoseValue.from_matrix(self.pose_of(args[0]) @ self.pose_of(args[1]))
        if name == "pose_add" and len(args) == 2:
            a, b = self.pose_of(args[0]), self.pose_of(args[1])
            m = np.eye(4)
            m[:3, :3] = b[:3, :3] @ a[:3, :3]
            m[:3, 3] = a[:3, 3] + b[:3, 3]
            return PoseValue.from_matrix(m)
        if name == "pose_sub" and len(args) == 2:
            a, b = self.pose_of(args[0]), self.pose_of(args[1])
            m = np.eye(4)
            m[:3, :3] = a[:3, :3] @ b[:3, :3].T
            m[:3, 3] = a[:3, 3] - b[:3, 3]
            return PoseValue.from_matrix(m)
        if name == "pose_inv" and len(args) == 1:
            return PoseValue.from_matrix(np.linalg.inv(self.pose_of(args[0])))
        if name == "get_inverse_kin" and args:
            return self.inverse_kin(args, kw)
        if name == "get_forward_kin" and args:
            return PoseValue.from_matrix(self.kin.fk(np.asarray(args[0], dtype=float)[None])[0])
        if name in ("get_actual_tcp_pose", "get_target_tcp_pose") and not args:
            return PoseValue.from_matrix(self.kin.fk(self.robot_now(name)[None])[0])
        if name in ("get_actual_joint_positions", "get_target_joint_positions") and not args:
            return list(self.robot_now(name))
        if name in ("joints",) and all(_number(a) for a in args):
            return [float(a) for a in args]
        if name in ("pose", "p") and len(args) == 6 and all(_number(a) for a in args):
            return PoseValue([float(a) for a in args])
        if name in _MATH and args and all(_number(a) for a in args):
            try:
                return _MATH[name](*args)
            except (ValueError, TypeError, OverflowError):
                raise Unevaluable(f"{name}() of {args}") from None
        raise Unevaluable(f"{name}() is computed at run time")

    def robot_now(self, name: str) -> np.ndarray:
        """Where the robot is for ``get_actual_*``/``get_target_*``: the commanded joints."""
        if self.unknown is not None:
            raise Unevaluable(f"{name}(): the robot's position is not known ({self.unknown})")
        if self.pending is not None:
            raise Unevaluable(f"{name}() while a blended motion is running: known at run time")
        if self.exploring and not self.moved and name.startswith("get_actual"):
            raise Unevaluable(f"{name}() before the program has moved the robot: where it stands then is only "
                              "known at run time")
        return self.backend.q if name.startswith("get_actual") else self.sent

    def inverse_kin(self, args, kw):
        """``get_inverse_kin(x, qnear=...)``: the solution nearest ``qnear``, else nearest the
        current joints (URScript manual)."""
        seed = kw.get("qnear", args[1] if len(args) > 1 else None)
        if seed is None:
            if self.unknown is not None:
                raise Unevaluable(f"get_inverse_kin() without qnear: the robot's position is not known ({self.unknown})")
            seed = self.q
        robot = self.kin.robot
        if is_pose(kw.get("tcp")):            # the solution for another TCP than the active one
            robot = robot.with_tcp(torch.as_tensor(kw["tcp"].matrix))
        return list(self.ik_choice(self.pose_of(args[0]), np.asarray(seed, dtype=float), robot, qnear="qnear" in kw
                                   or len(args) > 1))

    def ik_choice(self, pose: np.ndarray, seed: np.ndarray, robot=None, qnear: bool = False) -> np.ndarray:
        """The controller's solution of a pose target: nearest ``seed`` by the sum of squared
        joint differences, over every branch and joint turn within UR's limits
        (``spidp.shadow.ikgrad.ik_solutions``). Solutions within ``IK_MARGIN`` of that distance
        are ones the robot may take as well: the explorer follows each (``forced_ik``)."""
        robot = robot or self.kin.robot
        qs, d = ik_solutions(robot, torch.as_tensor(pose, dtype=torch.float64)[None],
                             torch.as_tensor(seed, dtype=torch.float64)[None])
        qs, d = qs[0].numpy(), d[0].numpy()
        if not np.isfinite(d[0]):
            raise RuntimeError("target out of reach (no IK solution)")
        keep = np.isfinite(d)
        qs, d = qs[keep], d[keep]
        _, first = np.unique(np.round(qs, 6), axis=0, return_index=True)   # branches that coincide (a singular wrist)
        distinct = np.sort(first)
        qs, d = qs[distinct], d[distinct]
        self.ik_options = int(np.sum(d <= d[0] + IK_MARGIN))
        k = min(self.forced_ik or 0, self.ik_options - 1)
        self.forced_ik = None
        self.last_ik = {"pose": np.asarray(pose, dtype=float), "seed": np.asarray(seed, dtype=float), "qnear": qnear,
                        "solutions": qs, "distances": d, "chosen": k, "options": self.ik_options}
        return qs[k].copy()

    def ik_alternatives(self, call: ir.Call) -> int:
        """How many other solutions the controller may take for this statement's pose target
        (0 for a joint target, a mapped call or a start that is not known)."""
        if call.name not in JOINT_MOVES or call.name in self.mapping or self.unknown is not None \
                or call.name in self.foreign_skills:
            return 0
        self.ik_options, self.forced_ik = 1, None
        try:
            args = self.bind_args(call)
            pose = self._pose_target(args.get("target", args.get("q")), float(args.get("offset") or 0.0))
            if pose is not None:
                self.ik_choice(pose, self.q)
        except (Unevaluable, RuntimeError):
            return 0
        return self.ik_options - 1

    def pose_of(self, v) -> np.ndarray:
        if is_pose(v):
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

    # ------------------------------------------------------------------ the path's course
    @property
    def stopped(self) -> bool:
        return self.backend.collision is not None

    def should_stop(self, ok: bool) -> bool:
        """After a step of the judges' path: a protective stop, a failed statement
        (``stop_on_failure``) or the time limit ends the run."""
        if self.records:
            self.records[-1].end = self.backend.time
        if self.stopped:
            self.note_collision()
            return True
        return (self.cfg.stop_on_failure and not ok) or self.backend.time > self.cfg.max_time

    def note_collision(self) -> None:
        """Log the protective stop on the statement it happened in: the last one, or an earlier
        motion whose contact was allowed only if a contact followed it (the backend knows that
        when the next statement runs); statements after the stop did not run and are dropped."""
        c = self.backend.collision
        if c is None or self._stop_logged or not self.records:
            return
        # a sample is recorded a control cycle after its statement starts: the last record that
        # started before the contact holds it
        at = next((i for i in range(len(self.records) - 1, -1, -1) if self.records[i].start < c.time - 1e-9), 0)
        del self.records[at + 1:]
        rec = self.records[at]
        rec.end = self.backend.time
        rec.events.append(f"collision at t = {c.time:.3f} s: {c.describe()}: protective stop")
        rec.success = False
        self._stop_logged = True

    def settle(self, moving: bool) -> bool:
        """Decide the blend of a waiting motion now that the next statement is known: ``moving``
        (a motion follows) cuts it where the blend starts and keeps its rest for the next
        motion; otherwise it is sent whole and the robot stops at its target (as is the rest
        of a blend whose next motion could not be computed). False after a protective stop."""
        ok = True
        p, self.pending = self.pending, None
        if p is not None:
            head, target = self.blender.cut(p.path, p.r, self.kin.fk) if moving else (p.path, None)
            if target is not None:
                self.records[p.record].events.append(f"blend r = {p.r * 1000:.1f} mm starts "
                                                     f"{(len(p.path) - len(head)) * self.dt:.3f} s before the target")
            ok = self.send(head, p.record, p.kind, p.block, event=p.event, ik=p.ik)
            self.records[p.record].end = self.backend.time
            self.q = target if target is not None else self.sent.copy()
            if not ok:
                self.records[p.record].success = False
                self.blender.remainder = None
        if not moving and self.blender.remainder is not None and not self.stopped:
            rest = self.blender.flush(self.q)
            last = self.motions[-1]
            ok = self.send(rest, len(self.records) - 1, last.kind, last.block, event=last.event) and ok
            self.records[-1].end = self.backend.time
        return ok

    def new_record(self, index, name, line) -> int:
        self.records.append(StatementRecord(index, name, line, self.backend.time, self.backend.time, True))
        return len(self.records) - 1

    def statement(self, index: int, call: ir.Call, block: int | None = None) -> bool:
        if call.name not in MOTIONS:
            self.settle(moving=False)
        if self.stopped:
            return False
        line = self.program.source.line_col(call.span.start)[0]
        ri = self.new_record(index, call.name, line)
        rec = self.records[ri]
        self.last_ik = None
        try:
            ok = self.dispatch(call, ri, block)
        except (Unevaluable, RuntimeError, TypeError, ValueError, IndexError) as exc:
            rec.events.append(f"cannot execute: {exc}")
            computed = isinstance(exc, Unevaluable)
            if call.name in MOVING or call.name in self.mapping:
                self.settle(moving=False)
                kind = "linear" if call.name in LINEAR_MOVES else "joint" if block is None else "via"
                why = f"its arguments are computed at run time ({exc})" if computed else str(exc)
                self.log_problem(ri, kind, why, block, computed=computed)
                self.lose_state(f"after {self.labels.get(index, call.name)} (line {line}), " +
                                ("whose target is only known at run time" if computed else
                                 "which the controller cannot run"))
            elif call.name == "set_tcp" and computed:
                self.lose_state(f"the TCP set at line {line} is only known at run time")
            ok = False
        rec.end = self.backend.time
        rec.success = bool(ok) and not self.stopped
        return rec.success

    def lose_state(self, why: str) -> None:
        """From here on the robot's state is only known at run time (exploring only: the judges
        run what they can evaluate)."""
        if self.exploring and self.unknown is None:
            self.unknown = why

    def dispatch(self, call: ir.Call, ri: int, block: int | None) -> bool:
        if call.name in self.mapping:
            return self.mapped_call(self.mapping[call.name], call, ri)
        if call.name in self.foreign_skills:
            self.records[ri].events.append(f"{call.name} is not a URScript function (the skill pseudocode's): "
                                           "no motion; [skills.map] maps a function to a skill")
            return True
        return self.run_skill(call.name, self.bind_args(call), ri, block)

    def run_skill(self, name: str, args: Args, ri: int, block: int | None = None) -> bool:
        rec = self.records[ri]
        if name in MOTIONS:
            return self.motion(name, args, ri, block)
        if name == "servoj":
            return self.servo_joint(args, ri)
        if name in SPEED_MOVES:
            return self.speed_move(name, args, ri)
        if name in UNMODELLED:
            return self.unmodelled(name, ri)
        if name in ("stopj", "stopl"):
            rec.events.append("no motion: the robot is at rest (the motion before it has ended)")
            return True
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
                frame.matrix if is_pose(frame) else None,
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

    def mapped_call(self, fn: MappedFunction, call: ir.Call, ri: int) -> bool:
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
        return self.run_skill(case.skill, self.skill_args(case.skill, given), ri)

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
    def _motion(self, ri: int, kind: str, q: np.ndarray, start: float, end: float, block: int | None = None,
                problem: str | None = None, end_q: np.ndarray | None = None, computed: bool = False,
                event: int | None = None, start_q: np.ndarray | None = None, ik: dict | None = None) -> CommandedMotion:
        """Log a motion; the explorer's statement event becomes a motion event (where later
        motions of the path come from)."""
        event = self.stmt_event if event is None else event
        if self.events is not None and event is not None and kind != "gripper":
            self.events.mark_motion(event, self.records[ri].index, block)
        self.moved = self.moved or kind != "gripper"
        m = CommandedMotion(ri, kind, q, (self.sent if start_q is None else start_q).copy(), start, end, self.holding,
                            self.kin.robot, block, problem,
                            end_q, computed, event, self.context, self.wrench_mode is not None,
                            self.last_ik if ik is None else ik)
        self.motions.append(m)
        return m

    def send(self, q: np.ndarray, ri: int, kind: str, block: int | None = None, event: int | None = None,
             ik: dict | None = None) -> bool:
        """Send joint commands to the backend and log them; False after a protective stop."""
        start = self.backend.time
        m = self._motion(ri, kind, np.asarray(q, dtype=float), start, start + len(q) * self.dt, block, event=event,
                         ik=ik)
        out = self.backend.follow(q, ri)
        self.records[ri].events.extend(out.events)
        m.end = self.backend.time
        if len(q):
            self.sent = np.asarray(q[-1], dtype=float).copy()
            # under force mode the arm complies: the next motion starts where it actually is
            self.q = self.backend.q.copy() if self.wrench_mode is not None else self.sent.copy()
        return not out.stopped

    def log_problem(self, ri: int, kind: str, problem: str, block: int | None = None, computed: bool = False) -> None:
        """A motion that could not be computed: logged without samples, with the reason."""
        self._motion(ri, kind, np.zeros((0, len(self.q))), self.backend.time, self.backend.time, block, problem,
                     computed=computed)

    def outcome(self, out, ri: int) -> bool:
        self.records[ri].events.extend(out.events)
        self.q = self.backend.q.copy()
        self.sent = self.q.copy()
        return out.ok and not out.stopped

    def gripper(self, closed: bool, ri: int) -> bool:
        start = self.backend.time
        ok = self.outcome(self.backend.gripper(closed, ri), ri)
        self.holding = object_name(self.task) if closed else None
        self._motion(ri, "gripper", np.zeros((0, len(self.q))), start, self.backend.time, end_q=self.q.copy())
        return ok

    def force_mode_force(self, ri: int) -> float:
        if self.wrench_mode is None:
            self.records[ri].events.append("no force_mode active: the search does not press on the part")
            return 0.0
        return abs(float(self.wrench_mode[2]))

    def contact(self, ri: int, run, start: float | None = None) -> bool:
        """A contact statement: the backend moves the robot; logged (times only) as a contact phase."""
        if self.unknown is not None:
            return self.not_known(ri, "contact")
        q0, t0 = self.sent.copy(), self.backend.time if start is None else start
        ok = self.outcome(run(), ri)
        self._motion(ri, "contact", np.zeros((0, len(q0))), t0, self.backend.time, end_q=self.backend.q, start_q=q0)
        return ok

    def not_known(self, ri: int, kind: str, target: np.ndarray | None = None, r: float = 0.0) -> bool:
        """A motion from a state that is only known at run time: not certified. A joint target
        makes the state known again (unless the motion blends into the next one)."""
        self._motion(ri, kind, np.zeros((0, len(self.q))), self.backend.time, self.backend.time,
                     problem=f"its start is not known: {self.unknown}", computed=True)
        if target is not None:
            self.q = np.asarray(target, dtype=float).copy()
            self.sent = self.q.copy()
            self.backend.follow(self.q[None], ri)      # the robot is at the target from here on
            label = self.labels.get(self.records[ri].index, self.records[ri].name)
            self.unknown = None if r <= 0.0 else f"{label} blends into it from a path that is not known"
        return True

    def _pose_target(self, target, offset: float) -> np.ndarray | None:
        """The TCP pose a motion's target stands for (None: a joint target without offset)."""
        pose = None
        if is_pose(target):
            pose = target.matrix
        elif offset and target is not None:
            pose = self.kin.fk(np.asarray(target, dtype=float)[None])[0]
        if pose is not None and offset:
            pose = pose.copy()
            pose[:3, 3] -= offset * pose[:3, 2]
        return pose

    def motion(self, name, args, ri, block: int | None = None) -> bool:
        rec = self.records[ri]
        if name == "movec":
            return self.arc(args, ri, block)
        target = args.get("target", args.get("q", args.get("pose")))
        offset = float(args.get("offset") or 0.0)
        if target is None:
            if name == "Depart" and offset:
                if self.unknown is not None:
                    return self.not_known(ri, "linear")
                target = PoseValue.from_matrix(self.kin.fk(self.q[None])[0])
            else:
                rec.events.append("no target: no motion")
                return True
        joint = name in JOINT_MOVES
        kind = ("joint" if block is None else "via") if joint else "linear"
        r = float(args.get("r", args.get("blend")) or 0.0)
        if self.unknown is not None:
            known = None if (is_pose(target) or offset or not joint) else np.asarray(target, dtype=float)
            return self.not_known(ri, kind, known, r)
        pose = self._pose_target(target, offset)
        v, a = float(args["v"]), float(args["a"])
        t = float(args.get("t") or 0.0)
        if joint:
            q1 = self.ik_choice(pose, self.q) if pose is not None else np.asarray(target, dtype=float)
            path, note = joint_path(self.q, q1, v, a, t, self.dt, self.max_velocity)
            if note:
                rec.events.append(note)
            return self.run_path(path, r, ri, kind, block)
        if pose is None:
            pose = self.kin.fk(np.asarray(target, dtype=float)[None])[0]
        path, ok = self.line_path(pose, v, a, t)
        if not ok:
            return self.ik_failed(ri, "linear path left the workspace or crossed a singularity (IK failed)", block)
        return self.run_path(path, r, ri, "linear", block)

    def ik_failed(self, ri: int, problem: str, block: int | None = None) -> bool:
        self.settle(moving=False)
        rec = self.records[ri]
        rec.events.append(problem)
        self.log_problem(ri, "linear", problem, block)
        self.lose_state(f"after {self.labels.get(rec.index, rec.name)} (line {rec.line}), which the controller "
                        "cannot run")
        return False

    def line_path(self, pose1: np.ndarray, v: float, a: float, t: float) -> tuple[np.ndarray, bool]:
        poses = line_poses(self.kin.fk(self.q[None])[0], pose1, v, a, t, self.dt)
        return self.kin.ik_batch(poses, self.q)

    def arc(self, args: Args, ri: int, block: int | None) -> bool:
        """``movec(pose_via, pose_to, a, v, r, mode)``: the circular arc from where the TCP is
        through the via pose to the target, orientation per ``mode`` (0: interpolated from the
        start to the target; 1: fixed relative to the arc's tangent), IK tracked along it."""
        if self.unknown is not None:
            return self.not_known(ri, "linear")
        via, to = args["pose_via"], args["pose_to"]
        fk = lambda v: v.matrix if is_pose(v) else self.kin.fk(np.asarray(v, dtype=float)[None])[0]  # noqa: E731
        poses, problem = arc_poses(self.kin.fk(self.q[None])[0], fk(via), fk(to), float(args["v"]), float(args["a"]),
                                   self.dt, int(args.get("mode") or 0))
        if problem:
            return self.ik_failed(ri, problem, block)
        path, ok = self.kin.ik_batch(poses, self.q)
        if not ok:
            return self.ik_failed(ri, "circular path left the workspace or crossed a singularity (IK failed)", block)
        return self.run_path(path, float(args.get("r") or 0.0), ri, "linear", block)

    def servo_joint(self, args: Args, ri: int) -> bool:
        """``servoj(q, a, v, t)``: the arm tracks the joint target within ``t`` (a straight joint
        move; many servoj calls in a loop make a path)."""
        q1 = np.asarray(args["q"], dtype=float)
        if self.unknown is not None:
            return self.not_known(ri, "joint", q1)
        self.settle(moving=False)
        n = max(1, math.ceil(float(args.get("t") or 0.002) / self.dt - 1e-9))
        path = self.q + np.linspace(0.0, 1.0, n + 1)[1:, None] * (q1 - self.q)
        return self.run_path(path, 0.0, ri, "joint")

    def speed_move(self, name: str, args: Args, ri: int) -> bool:
        """``speedj(qd, a, t)`` / ``speedl(xd, a, t)``: ramp to the speed at ``a``, hold it until
        ``t``, then come to rest at ``a`` (as the stopj/stopl that follows does). Without ``t``
        the motion lasts until something stops it: its end is not known before run time."""
        t = args.get("t")
        if not t or float(t) <= 0.0:
            raise Unevaluable(f"{name} without a time: it runs until the program stops it")
        if self.unknown is not None:
            return self.not_known(ri, "joint" if name == "speedj" else "linear")
        self.settle(moving=False)
        speed = np.asarray(args["qd" if name == "speedj" else "xd"], dtype=float)
        s = speed_profile(float(np.abs(speed).max() if name == "speedj" else np.linalg.norm(speed[:3]) or
                                np.linalg.norm(speed[3:])), float(args["a"]), float(t), self.dt)
        if name == "speedj":
            path = self.q + s[:, None] * speed
        else:
            p0 = self.kin.fk(self.q[None])[0]
            poses = np.tile(p0, (len(s), 1, 1))
            poses[:, :3, 3] = p0[:3, 3] + s[:, None] * speed[:3]
            poses[:, :3, :3] = so3_exp(torch.as_tensor(s[:, None] * speed[None, 3:])).numpy() @ p0[:3, :3]
            path, ok = self.kin.ik_batch(poses, self.q)
            if not ok:
                return self.ik_failed(ri, "speedl left the workspace or crossed a singularity (IK failed)")
        self.records[ri].events.append(f"{name}: {len(s) * self.dt:.3f} s, then stopped at a")
        return self.run_path(path, 0.0, ri, "joint" if name == "speedj" else "linear")

    def unmodelled(self, name: str, ri: int) -> bool:
        why = UNMODELLED[name]
        self.records[ri].events.append(f"{name}: {why}: not simulated")
        if self.exploring:
            self._motion(ri, "joint", np.zeros((0, len(self.q))), self.backend.time, self.backend.time,
                         problem=f"{name} is not modelled: {why}", computed=True)
            self.lose_state(f"after {self.labels.get(self.records[ri].index, name)} (line {self.records[ri].line}): {why}")
        return True

    def run_path(self, path: np.ndarray, r: float, ri: int, kind: str, block: int | None = None) -> bool:
        """Send a motion: the rest of a blended previous motion superposed on its first steps,
        slowed where a joint would exceed its limit; with r > 0 it waits for the next statement
        (``settle``)."""
        self.settle(moving=True)
        if self.stopped:
            return False
        merged = self.blender.merge(path)
        timed = retime(self.sent, merged, self.dt, self.max_velocity)
        if timed is not merged:
            self.records[ri].events.append(f"slowed by {len(timed) - len(merged)} control cycles: "
                                           "a joint would exceed its speed limit")
        if r > 0.0 and len(timed) > 1:
            self.pending = _Pending(timed, r, ri, kind, block, self.stmt_event, self.last_ik)
            self.q = np.asarray(timed[-1], dtype=float).copy()     # the next motion is planned from the target
            return True
        return self.send(timed, ri, kind, block)

    def via_move(self, via: dict, following: ir.Call | None) -> bool:
        if "call" in via:
            call = via["call"]
            return self.statement(self.call_index[id(call)], call, block=via["block"])
        ri = self.new_record(-1, "via", via["line"])
        v, a = VIA_DEFAULT_V, VIA_DEFAULT_A
        if following is not None and following.name in JOINT_MOVES:
            args = self.bind_args(following)
            v, a = float(args["v"]), float(args["a"])
        path, note = joint_path(self.q, np.asarray(via["q"]), v, a, 0.0, self.dt, self.max_velocity)
        if note:
            self.records[ri].events.append(note)
        ok = self.run_path(path, via["r"], ri, "via", via["block"])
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
        if self.unknown is not None:
            return self.not_known(ri, "linear")
        pose = target.matrix if is_pose(target) else self.kin.fk(np.asarray(target, dtype=float)[None])[0]
        # force-controlled placing is slow all the way: the approach too runs at the Place speed
        path, ok = self.line_path(pose, float(args["speed"]), float(cm.value(self.task, "place_acceleration")), 0.0)
        if not ok:
            self.records[ri].events.append("IK failed on the way to the placing pose")
            self.log_problem(ri, "linear", "IK failed on the way to the placing pose")
            return False
        path = retime(self.sent, path, self.dt, self.max_velocity)
        start = self.backend.time
        approach_end = start + len(path) * self.dt
        self._motion(ri, "linear", path, start, approach_end)
        self.sent = path[-1].copy()           # the descent starts at the placing pose
        return self.contact(ri, lambda: self.backend.place(
            PlaceCommand(path, pose, float(args["force"]), float(args["speed"])), ri), start=approach_end)


def fork_backend(backend, shared=()) -> Any:
    """An independent copy of a world backend (its recording and task state), sharing the
    robot models and the scene, which a path never changes."""
    memo = {id(x): x for x in shared if x is not None}
    return copy.deepcopy(backend, memo)


def _known(args: Args, key: str):
    """An argument's value, None where it is missing or computed at run time."""
    try:
        return args.get(key)
    except Unevaluable:
        return None


def _truth(v) -> bool:
    if isinstance(v, (bool, int, float)):
        return bool(v)
    raise Unevaluable(f"a condition on {type(v).__name__}")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _binary(op: str, a, b):
    """URScript's operators on evaluated values (numbers, booleans, strings, lists element-wise)."""
    if op in ("and", "or", "xor"):
        x, y = _truth(a), _truth(b)
        return (x and y) if op == "and" else (x or y) if op == "or" else (x != y)
    if op in ("==", "!="):
        if is_pose(a) or is_pose(b):
            same = is_pose(a) and is_pose(b) and bool(np.allclose(a.vec, b.vec, atol=0.0))
        else:
            same = a == b
        return same if op == "==" else not same
    if op in ("<", "<=", ">", ">=") and _number(a) and _number(b):
        return {"<": a < b, "<=": a <= b, ">": a > b, ">=": a >= b}[op]
    arith = {"+": lambda x, y: x + y, "-": lambda x, y: x - y, "*": lambda x, y: x * y, "/": lambda x, y: x / y,
             "%": lambda x, y: math.fmod(x, y)}
    if op in arith:
        if _number(a) and _number(b):
            if op in ("/", "%") and b == 0:
                raise Unevaluable("division by zero")
            return arith[op](a, b)
        if isinstance(a, list) or isinstance(b, list):
            xs = a if isinstance(a, list) else [a] * len(b)
            ys = b if isinstance(b, list) else [b] * len(a)
            if len(xs) == len(ys) and all(_number(x) for x in xs + ys) and not (op in ("/", "%") and 0 in ys):
                return [arith[op](x, y) for x, y in zip(xs, ys)]
        if op == "+" and isinstance(a, str) and isinstance(b, str):
            return a + b
    raise Unevaluable(f"operator {op}")


_MATH = {"d2r": math.radians, "r2d": math.degrees, "sqrt": math.sqrt, "sin": math.sin, "cos": math.cos,
         "tan": math.tan, "atan": math.atan, "atan2": math.atan2, "asin": math.asin, "acos": math.acos,
         "fabs": abs, "norm": abs, "floor": math.floor, "ceil": math.ceil, "pow": math.pow}
