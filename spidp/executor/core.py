"""The stochastic executor: runs a parsed program step by step on a simulated robot and records
what happened (see docs/executor.md).

It shares no code with the shadow skills: arguments are evaluated from the IR here, motions
follow UR's time laws (spidp.executor.profiles), contacts are time-stepped against the part
(spidp.executor.contact), and collisions are checked with the exact checker
(spidp.planner.checker) on every control step of every free-space motion.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from spidp.lang import ir
from ..planner.checker import Contact, check_trajectory, obstacle_distance
from ..planner.dgpmp2 import cpu_threads
from ..planner.lie import pose_to_vec, so3_exp, so3_log, vec_to_pose
from ..planner.robot import Attachment
from spidp.shadow.program import executed_calls
from spidp.params.signatures import REQUIRED, default_table
from . import contact as cm
from .profiles import Trapezoid, control_times

UR5_HOME = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
JOINT_MOVES = {"movej", "MoveArm"}
LINEAR_MOVES = {"movel", "movep", "Approach", "Transfer", "Depart"}
MOTIONS = JOINT_MOVES | LINEAR_MOVES
IO_CALLS = {"set_standard_digital_out", "set_digital_out", "set_tool_digital_out", "set_configurable_digital_out"}
CONTACT = {"SpiralSearch", "Insert", "Place"}
DEFAULT_SPIRAL_ARGS = {"radius": 0, "pitch": 1, "step": 2}   # spiral_search(max_radius, pitch, step, depth_gain)


@dataclass
class ExecutorConfig:
    check_collisions: bool = True
    margin: float = 0.0              # m; a sphere closer than this to an obstacle is a collision
    max_joint_step: float = 0.02     # rad between checked samples (control steps are finer at UR speeds)
    ik_chunk: int = 48               # control steps solved per IK batch (seeded from the step before)
    ik_jump: float = 0.5             # rad; a larger joint change in one control step is an IK failure
    stop_on_failure: bool = True     # a failed statement or a collision stops the program (protective stop)
    max_time: float = 600.0          # s of program time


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
class Execution:
    statements: list[StatementRecord]
    success: bool
    cycle_time: float
    collision_free: bool
    first_contact: Contact | None
    first_contact_time: float | None
    t: np.ndarray                    # (N,) s
    q: np.ndarray                    # (N, 6) rad
    tcp: np.ndarray                  # (N, 6) [x, y, z, rx, ry, rz]
    force: np.ndarray                # (N, 6) N, Nm: reaction wrench at the TCP, base frame
    statement: np.ndarray            # (N,) index into ``statements``
    eos: np.ndarray                  # (N,) bool: last sample of its statement
    seed: int = 0
    world: Any = None                # the sampled task (contact.World)

    def events(self) -> list[str]:
        return [f"line {s.line} {s.name}: {e}" for s in self.statements for e in s.events]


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


class _Runner:
    def __init__(self, program, scene, task, seed, robot, start_q, dt, config):
        self.program, self.scene, self.task, self.dt = program, scene, dict(task or {}), float(dt)
        self.cfg = config or ExecutorConfig()
        self.robot = robot
        self.rng = np.random.default_rng(seed)
        self.world = cm.World.sample(self.task, self.rng)
        self.q = np.asarray(start_q, dtype=float).copy()
        self.table = default_table()
        self.assigns: dict[str, list[ir.Expr]] = {}
        for node in program.walk():
            if isinstance(node, ir.Assign) and isinstance(node.target, ir.Name):
                self.assigns.setdefault(node.target.id, []).append(node.value)
        self.records: list[StatementRecord] = []
        self.T: list[float] = []
        self.Q: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.S: list[int] = []
        self.contact_flag: list[bool] = []
        self.clock = 0.0
        self.remainder: np.ndarray | None = None   # blend: rest of the previous motion minus its target
        self.holding: str | None = None
        self.attachment = None
        self.wrench_mode: np.ndarray | None = None
        self.in_hole = False
        self.hole_progress = 0.0
        self.collision_free, self.first_contact, self.first_contact_time = True, None, None
        self.checked_upto = 0
        self.completed = False
        spiral = self.task.get("spiral_search")
        if isinstance(spiral, str):
            spiral = {"function": spiral}
        self.spiral = dict(spiral) if isinstance(spiral, dict) else None
        self.mapped = frozenset({self.spiral.get("function", "spiral_search")}) if self.spiral else frozenset()
        self.vias = self._via_blocks()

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
            return PoseValue.from_matrix(self._pose(args[0]) @ self._pose(args[1]))
        if name == "pose_add" and len(args) == 2:
            a, b = self._pose(args[0]), self._pose(args[1])
            m = np.eye(4)
            m[:3, :3] = b[:3, :3] @ a[:3, :3]
            m[:3, 3] = a[:3, 3] + b[:3, 3]
            return PoseValue.from_matrix(m)
        if name == "get_inverse_kin" and args:
            seed = kw.get("qnear", args[1] if len(args) > 1 else self.q)
            return list(self.ik(self._pose(args[0]), np.asarray(seed, dtype=float)))
        if name == "get_actual_tcp_pose" and not args:
            return PoseValue.from_matrix(self.fk(self.q[None])[0])
        if name == "get_actual_joint_positions" and not args:
            return list(self.q)
        if name in ("joints",):
            return [float(a) for a in args]
        if name in ("pose", "p") and len(args) == 6:
            return PoseValue([float(a) for a in args])
        raise Unevaluable(f"{name}() is computed at run time")

    def _pose(self, v) -> np.ndarray:
        if _is_pose(v):
            return v.matrix
        if isinstance(v, list) and len(v) == 6:
            return PoseValue(v).matrix
        raise Unevaluable("not a pose")

    def bind_args(self, call: ir.Call) -> dict[str, Any]:
        sig = self.table.lookup(call.name)
        out = Args()
        if sig is None:
            return out
        from spidp.params.signatures import bind
        for slot, arg in bind(sig, call, self.program.source).items():
            try:
                out[slot] = self.eval(arg.value)
            except Unevaluable as exc:
                out[slot] = _Computed(str(exc))
        for s in sig.slots:
            if s.name not in out and s.default is not REQUIRED:
                out[s.name] = s.default
        return out

    # ------------------------------------------------------------------ kinematics
    def fk(self, q: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.robot.tcp_pose(torch.as_tensor(q, dtype=torch.float64)).numpy()

    def ik(self, pose: np.ndarray, seed: np.ndarray) -> np.ndarray:
        q, ok = self.ik_batch(pose[None], seed, jump=False)
        if not ok:
            raise RuntimeError("target out of reach (no IK solution)")
        return q[0]

    def joint_goal(self, pose: np.ndarray) -> np.ndarray:
        """The configuration a joint move to a pose ends in: the IK solution nearest the current
        joints whose arm is clear of the scene (the rule of spidp's skill language; URScript's
        get_inverse_kin(x, qnear=q) is evaluated separately and picks the solution nearest q)."""
        first = self.ik(pose, self.q)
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

    def ik_batch(self, poses: np.ndarray, seed: np.ndarray, jump: bool = True) -> tuple[np.ndarray, bool]:
        """Per control step, IK seeded from the solution of the step (chunk) before."""
        out, ok_all, s = [], True, np.asarray(seed, dtype=float)
        c = self.cfg.ik_chunk
        with torch.no_grad():
            for i in range(0, len(poses), c):
                p = torch.as_tensor(poses[i:i + c], dtype=torch.float64)
                q, ok = self.robot.inverse_kinematics(p, torch.as_tensor(s).expand(len(p), -1))
                q = q.numpy()
                ok_all &= bool(ok.all())
                prev = np.concatenate((s[None], q[:-1]))
                if jump:
                    ok_all &= bool(np.abs(q - prev).max() <= self.cfg.ik_jump)
                out.append(q)
                s = q[-1]
        return np.concatenate(out), ok_all

    # ------------------------------------------------------------------ recording
    def emit(self, qs: np.ndarray, rec_i: int, forces: np.ndarray | None = None, contact: bool = False) -> None:
        for k, qk in enumerate(qs):
            self.clock += self.dt
            self.T.append(self.clock)
            self.Q.append(np.asarray(qk, dtype=float))
            self.F.append(np.zeros(6) if forces is None else np.asarray(forces[k], dtype=float))
            self.S.append(rec_i)
            self.contact_flag.append(contact)
        if len(qs):
            self.q = np.asarray(qs[-1], dtype=float).copy()

    def hold(self, seconds: float, rec_i: int, force=None) -> None:
        n = max(0, math.ceil(seconds / self.dt - 1e-9))
        f = None if force is None else np.tile(force, (n, 1))
        self.emit(np.tile(self.q, (n, 1)), rec_i, f, contact=force is not None)

    def check_new(self) -> None:
        """Exact collision check of the control steps recorded since the last check (free-space
        motion only; contact phases touch the part by design)."""
        if not self.cfg.check_collisions or self.scene is None or not self.collision_free:
            self.checked_upto = len(self.Q)
            return
        i = self.checked_upto
        n = len(self.Q)
        while i < n:
            if self.contact_flag[i]:
                i += 1
                continue
            j = i
            while j < n and not self.contact_flag[j]:
                j += 1
            start = i - 1 if i > 0 else i
            q = np.asarray(self.Q[start:j])
            res = check_trajectory(self.robot, self.scene, q, attachment=self.attachment,
                                   max_joint_step=self.cfg.max_joint_step, margin=self.cfg.margin)
            if res.first_contact is not None:
                c = res.first_contact
                w = c.time_fraction * (len(q) - 1)
                lo = int(math.floor(w))
                hi = min(lo + 1, len(q) - 1)
                t = np.asarray(self.T[start:j])
                self.first_contact = c
                self.first_contact_time = float(t[lo] + (w - lo) * (t[hi] - t[lo]))
                self.collision_free = False
                # protective stop: the robot halts on the control step of the contact
                k = start + int(np.searchsorted(t, self.first_contact_time - 1e-12))
                for buf in (self.T, self.Q, self.F, self.S, self.contact_flag):
                    del buf[k + 1:]
                self.clock = self.T[-1]
                self.q = self.Q[-1].copy()
                self.remainder = None
                if self.records:
                    self.records[-1].end = self.clock
                break
            i = j
        self.checked_upto = len(self.Q)

    # ------------------------------------------------------------------ via-point blocks
    def _via_blocks(self) -> dict[int, list[dict]]:
        """Generated blocks of planned motions: their moves, keyed by the offset where the
        statement after the block starts (URScript movej calls; skill pseudocode comments
        ``# via joints(...) r=...``)."""
        text = self.program.source.text
        out: dict[int, list[dict]] = {}
        for s, e in self.program.generated.spans:
            block = text[s:e]
            rest = text[e:]
            after = e + (len(rest) - len(rest.lstrip()))
            moves = []
            for call in self.program.calls():
                if s <= call.span.start < e and call.name == "movej":
                    moves.append({"call": call})
            for m in re.finditer(r"#\s*via\s+joints\(([^)]*)\)\s*r=([-+0-9.eE]+)", block):
                moves.append({"q": [float(x) for x in m.group(1).split(",")], "r": float(m.group(2)),
                              "line": self.program.source.line_col(s + m.start())[0]})
            out[after] = moves
        return out

    # ------------------------------------------------------------------ the program
    def run(self) -> None:
        calls = executed_calls(self.program, self.mapped, known=set(self.table_names()))
        steps: list[tuple[int, ir.Call | None, dict | None]] = []
        for index, call in calls:
            for via in self.vias.get(call.span.start, []):
                steps.append((index, None, via))
            steps.append((index, call, None))
        for k, (index, call, via) in enumerate(steps):
            nxt = steps[k + 1] if k + 1 < len(steps) else None
            next_is_motion = nxt is not None and (nxt[2] is not None or nxt[1].name in MOTIONS)
            if via is not None:
                ok = self.via_move(index, via, steps[k + 1][1] if nxt else None, next_is_motion)
            else:
                ok = self.statement(index, call, next_is_motion)
            self.check_new()
            if self.records:
                self.records[-1].end = self.clock
            if self.remainder is not None and not next_is_motion:
                self.flush_remainder()
            if (self.cfg.stop_on_failure and not ok) or not self.collision_free:
                if not self.collision_free and self.records:
                    c = self.first_contact
                    self.records[-1].events.append(
                        f"collision at t = {self.first_contact_time:.3f} s: {c.link} touches {c.obstacle} "
                        f"({c.distance * 1000:.1f} mm): protective stop")
                    self.records[-1].success = False
                break
            if self.clock > self.cfg.max_time:
                break
        else:
            self.completed = True

    def table_names(self):
        return ["SpiralSearch", "Insert", "Place", "Grasp", "Release", "MoveArm", "Approach", "Transfer", "Depart"]

    def flush_remainder(self) -> None:
        rec = len(self.records) - 1
        rem, self.remainder = self.remainder, None
        self.emit(rem + self.q, rec)
        self.records[rec].end = self.clock
        self.check_new()

    def new_record(self, index, name, line) -> int:
        self.records.append(StatementRecord(index, name, line, self.clock, self.clock, True))
        return len(self.records) - 1

    def statement(self, index: int, call: ir.Call, next_is_motion: bool) -> bool:
        line = self.program.source.line_col(call.span.start)[0]
        name = call.name
        ri = self.new_record(index, name, line)
        rec = self.records[ri]
        try:
            ok = self.dispatch(name, call, ri, next_is_motion)
        except (Unevaluable, RuntimeError) as exc:
            rec.events.append(f"cannot execute: {exc}")
            ok = False
        rec.end = self.clock
        rec.success = bool(ok)
        return rec.success

    def dispatch(self, name, call, ri, next_is_motion) -> bool:
        rec = self.records[ri]
        if name in self.mapped:
            return self.mapped_search(call, ri)
        args = self.bind_args(call)
        if name in MOTIONS:
            return self.motion(name, args, ri, next_is_motion)
        if name == "sleep":
            self.hold(float(args["t"]), ri)
            return True
        if name in IO_CALLS:
            pin, b = int(args["n"]), bool(args["b"])
            if pin == int(self.task.get("gripper_output", 0)):
                closed = b == bool(self.task.get("gripper_close_value", True))
                self.gripper(closed, ri)
                rec.events.append("gripper " + ("closed" if closed else "opened"))
            else:
                rec.events.append(f"digital out {pin} = {b}")
            return True
        if name == "Grasp":
            self.gripper(True, ri)
            return True
        if name == "Release":
            self.gripper(False, ri)
            return True
        if name == "set_tcp":
            self.robot = self.robot.with_tcp(torch.as_tensor(self._pose(args["pose"])))
            rec.events.append("tool centre point set")
            return True
        if name == "force_mode":
            self.wrench_mode = np.asarray(args["wrench"], dtype=float)
            rec.events.append(f"force mode, wrench {[float(x) for x in self.wrench_mode]}")
            return True
        if name == "end_force_mode":
            self.wrench_mode = None
            return True
        if name == "SpiralSearch":
            ext = args["spiral_extents"]
            ext = [float(ext)] * 2 if not isinstance(ext, list) else [float(x) for x in ext] * (2 if len(ext) == 1 else 1)
            return self.search(ri, (ext[0], ext[1]), float(args["pitch"]), float(args["contact_force"]),
                               speed=float(args["speed"]))
        if name == "Insert":
            return self.insert(ri, float(args["depth"]), float(args["pushing_force"]), float(args["speed"]))
        if name == "Place":
            return self.place(ri, args)
        rec.events.append("no motion (not simulated)")
        return True

    # ------------------------------------------------------------------ motions
    def gripper(self, closed: bool, ri: int) -> None:
        self.hold(float(cm.value(self.task, "gripper_time")), ri)
        name = str(self.task.get("object", "cup"))
        if closed and name == "none":
            self.holding, self.attachment = "object", None
        elif closed:
            self.holding = name
            radius, height = cm.object_size(self.task, name, self.world)
            zs = np.linspace(radius, max(radius, height - radius), 3)
            if name == "peg":               # the peg's tip is the TCP; its body runs back towards the flange
                zs = -zs
            self.attachment = Attachment.from_spheres(self.holding, [[0.0, 0.0, z] for z in zs], [radius] * 3)
        else:
            self.holding, self.attachment = None, None

    def motion(self, name, args, ri, next_is_motion) -> bool:
        rec = self.records[ri]
        target = args.get("target", args.get("q", args.get("pose")))
        offset = float(args.get("offset") or 0.0)
        if target is None:
            if name == "Depart" and offset:
                target = PoseValue.from_matrix(self.fk(self.q[None])[0])
            else:
                rec.events.append("no target: no motion")
                return True
        joint = name in JOINT_MOVES
        pose = None
        if _is_pose(target):
            pose = target.matrix
        elif offset:
            pose = self.fk(np.asarray(target, dtype=float)[None])[0]
        if pose is not None and offset:
            pose = pose.copy()
            pose[:3, 3] -= offset * pose[:3, 2]
        v, a = float(args["v"]), float(args["a"])
        t = float(args.get("t") or 0.0)
        r = float(args.get("r", args.get("blend")) or 0.0)
        if joint:
            q1 = self.joint_goal(pose) if pose is not None else np.asarray(target, dtype=float)
            path = self.joint_path(self.q, q1, v, a, t)
        else:
            if pose is None:
                pose = self.fk(np.asarray(target, dtype=float)[None])[0]
            path, ok = self.line_path(pose, v, a, t)
            if not ok:
                rec.events.append("linear path left the workspace or crossed a singularity (IK failed)")
                return False
        self.run_path(path, r if next_is_motion else 0.0, ri)
        self.in_hole = False                # a free-space motion takes the peg out of the hole's capture
        return True

    def via_move(self, index, via, following, next_is_motion) -> bool:
        if "call" in via:
            return self.statement(self.program_index(via["call"]), via["call"], next_is_motion)
        ri = self.new_record(-1, "via", via["line"])
        v, a = 1.05, 1.4
        if following is not None:
            args = self.bind_args(following)
            if following.name in JOINT_MOVES:
                v, a = float(args["v"]), float(args["a"])
        path = self.joint_path(self.q, np.asarray(via["q"]), v, a, 0.0)
        self.run_path(path, via["r"] if next_is_motion else 0.0, ri)
        self.records[ri].end = self.clock
        return True

    def program_index(self, call) -> int:
        for i, c in enumerate(self.program.calls()):
            if c is call:
                return i
        return -1

    def joint_path(self, q0, q1, v, a, t) -> np.ndarray:
        dq = np.asarray(q1, dtype=float) - q0
        lead = float(np.abs(dq).max())
        prof = Trapezoid.plan(lead, v, a, t)
        times = control_times(prof.duration, self.dt)
        if lead <= 0:
            return np.tile(q1, (len(times), 1))
        s = np.array([prof.position(x) / lead for x in times])
        return q0 + s[:, None] * dq

    def line_path(self, pose1, v, a, t) -> tuple[np.ndarray, bool]:
        p0 = self.fk(self.q[None])[0]
        dp = pose1[:3, 3] - p0[:3, 3]
        rot_delta = so3_log(torch.as_tensor(pose1[:3, :3] @ p0[:3, :3].T)).numpy()
        dist = float(np.linalg.norm(dp))
        if dist < 1e-6:                     # pure reorientation: v, a in rad/s, rad/s^2 of the angle
            dist_key = float(np.linalg.norm(rot_delta))
        else:
            dist_key = dist
        prof = Trapezoid.plan(dist_key, v, a, t)
        times = control_times(prof.duration, self.dt)
        s = np.array([prof.position(x) / dist_key if dist_key > 0 else 1.0 for x in times])
        poses = np.tile(p0, (len(s), 1, 1))
        poses[:, :3, 3] = p0[:3, 3] + s[:, None] * dp
        rots = so3_exp(torch.as_tensor(s[:, None] * rot_delta[None])).numpy() @ p0[:3, :3]
        poses[:, :3, :3] = rots
        return self.ik_batch(poses, self.q)

    def run_path(self, path: np.ndarray, r: float, ri: int) -> None:
        """Emit a motion; superpose the rest of a blended previous motion on its first steps and,
        with r > 0, hand this motion's rest after the blend start on to the next one."""
        path = np.asarray(path, dtype=float)
        if self.remainder is not None:
            rem, self.remainder = self.remainder, None
            if len(rem) > len(path):
                path = np.concatenate((path, np.tile(path[-1], (len(rem) - len(path), 1))))
            path = path.copy()
            path[:len(rem)] += rem
        if r > 0.0 and len(path) > 1:
            target = path[-1]
            tcp = self.fk(path)[:, :3, 3]
            d = np.linalg.norm(tcp - self.fk(target[None])[0, :3, 3], axis=1)
            inside = np.flatnonzero(d < r)
            k = int(inside[0]) if len(inside) else len(path)
            k = max(1, k)
            if k < len(path):
                self.remainder = path[k:] - target
                self.records[ri].events.append(f"blend r = {r * 1000:.1f} mm starts {(len(path) - k) * self.dt:.3f} s "
                                               "before the target")
                path = path[:k]
                self.emit(path, ri)
                self.q = target.copy()      # the next motion is planned from the target
                return
        self.emit(path, ri)

    # ------------------------------------------------------------------ contact phases
    def tcp(self) -> np.ndarray:
        return self.fk(self.q[None])[0]

    def contact_samples(self, positions: list[np.ndarray], rot: np.ndarray, forces, ri: int) -> bool:
        poses = np.tile(np.eye(4), (len(positions), 1, 1))
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = np.asarray(positions)
        qs, ok = self.ik_batch(poses, self.q)
        self.emit(qs, ri, np.asarray(forces), contact=True)
        return ok

    def search(self, ri, extents, pitch, force, speed=None, angle_step=None) -> bool:
        rec = self.records[ri]
        pose = self.tcp()
        res = cm.spiral_search(self.world, pose[:3, 3], pose[:3, :3], extents, pitch, force, self.dt,
                               speed=speed, angle_step=angle_step)
        rec.events.extend(res.events)
        if not self.contact_samples(res.positions, pose[:3, :3], res.forces, ri):
            rec.events.append("IK failed along the search")
            return False
        self.in_hole = res.found
        self.hole_progress = float(cm.value(self.task, "capture_depth")) if res.found else 0.0
        return res.found

    def mapped_search(self, call, ri) -> bool:
        rec = self.records[ri]
        args = [self.eval(a.value) for a in call.args if a.keyword is None]
        spec = dict(DEFAULT_SPIRAL_ARGS)
        spec.update({k: v for k, v in self.spiral.items() if k in DEFAULT_SPIRAL_ARGS})
        radius, pitch = float(args[int(spec["radius"])]), float(args[int(spec["pitch"])])
        step = float(args[int(spec["step"])])
        force = abs(float(self.wrench_mode[2])) if self.wrench_mode is not None else 0.0
        if self.wrench_mode is None:
            rec.events.append("no force_mode active: the search does not press on the part")
        return self.search(ri, (radius, radius), pitch, force, angle_step=step)

    def insert(self, ri, depth, force, speed) -> bool:
        rec = self.records[ri]
        pose = self.tcp()
        in_hole = self.in_hole
        if not in_hole:                     # placed over the hole some other way (a motion)?
            hole = self.world.nearest_hole(pose[:3, 3])
            if hole is not None and np.linalg.norm((pose[:3, 3] - hole.true)[:2]) <= self.world.capture_radius(hole) \
                    and abs(pose[2, 3] - hole.true[2]) < float(cm.value(self.task, "max_contact_gap")):
                in_hole = True
        res = cm.insertion(self.world, in_hole, depth, force, speed, self.dt)
        rec.events.extend(res.events)
        axis = pose[:3, 2] * (1.0 if depth >= 0 else -1.0)
        positions = [pose[:3, 3] + x * axis for x in res.progress]
        forces = [np.concatenate((-f * axis, np.zeros(3))) for f in res.forces]
        if not self.contact_samples(positions, pose[:3, :3], forces, ri):
            rec.events.append("IK failed along the insertion")
            return False
        return res.success

    def support_gap(self, pose: np.ndarray, pts: np.ndarray) -> float:
        world_pts = pts @ pose[:3, :3].T + pose[:3, 3]
        if self.scene is None or not self.scene.obstacles:
            return float(world_pts[:, 2].min() - float(self.task.get("support_z", 0.0)))
        return float(min(obstacle_distance(o, world_pts).min() for o in self.scene.obstacles))

    def place(self, ri, args) -> bool:
        rec = self.records[ri]
        target = args["target"]
        pose = target.matrix if _is_pose(target) else self.fk(np.asarray(target, dtype=float)[None])[0]
        path, ok = self.line_path(pose, 0.25, 1.2, 0.0)
        if not ok:
            rec.events.append("IK failed on the way to the placing pose")
            return False
        self.emit(path, ri)
        self.check_new()
        if not self.collision_free:
            return False
        force, speed = float(args["force"]), float(args["speed"])
        pts = cm.object_points(self.task, self.holding if self.attachment is not None else None, self.world)
        k_c = float(cm.value(self.task, "contact_stiffness"))
        travel = float(cm.value(self.task, "place_max_travel"))
        axis = pose[:3, 2]                  # descend along the tool z axis
        gap0 = self.support_gap(pose, pts)
        if gap0 < 0:
            rec.events.append(f"the placing pose is {-gap0 * 1000:.1f} mm inside the support")
        if gap0 > travel:
            rec.events.append(f"no support within {travel * 1000:.0f} mm below the placing pose")
        x, positions, forces, f = 0.0, [], [], 0.0
        contact_at = None
        while x < travel + 0.01:
            x += speed * self.dt
            p = pose.copy()
            p[:3, 3] = pose[:3, 3] + x * axis
            gap = self.support_gap(p, pts)
            f = k_c * max(0.0, -gap)
            positions.append(p[:3, 3]), forces.append(np.concatenate((-f * axis, np.zeros(3))))
            if gap <= 0.0 and contact_at is None:
                contact_at = x
            if f >= force:
                break
        if not self.contact_samples(positions, pose[:3, :3], forces, ri):
            rec.events.append("IK failed during the descent")
            return False
        if contact_at is None:
            rec.events.append("no contact with a support")
            return False
        lo, hi = float(cm.value(self.task, "place_force_min")), float(cm.value(self.task, "place_force_max"))
        rec.events.append(f"contact after {contact_at * 1000:.1f} mm of descent; peak force {f:.1f} N")
        if not lo <= f <= hi:
            rec.events.append(f"peak force {f:.1f} N outside the placing band [{lo}, {hi}] N")
            return False
        return True


_DEFAULT_ROBOT = None


def default_robot():
    global _DEFAULT_ROBOT
    if _DEFAULT_ROBOT is None:
        from ..planner.robot import Robot
        _DEFAULT_ROBOT = Robot.ur5(elbow_limit=math.pi)
    return _DEFAULT_ROBOT


def execute(program: ir.Program, scene=None, task: dict | None = None, seed: int = 0, robot=None,
            start_q=UR5_HOME, dt: float = 0.008, config: ExecutorConfig | None = None) -> Execution:
    """Run one cycle of ``program`` on the simulated robot with the task's noise drawn from
    ``seed``; return what happened, sampled every ``dt`` seconds (UR: 125 Hz)."""
    if task is None:
        task = dict(scene.meta.get("task", {})) if scene is not None and getattr(scene, "meta", None) else {}
    r = _Runner(program, scene, task, seed, robot or default_robot(), start_q, dt, config)
    start = np.asarray(start_q, dtype=float)
    with cpu_threads(1):  # many small IK batches: one thread ran 6-20x faster on the 2-core machine
        r.run()
    n = len(r.Q)
    q = np.asarray(r.Q) if n else start[None]
    t = np.asarray(r.T) if n else np.zeros(1)
    tcp = pose_to_vec(torch.as_tensor(r.fk(q))).numpy()
    force = np.asarray(r.F) if n else np.zeros((1, 6))
    stmt = np.asarray(r.S, dtype=int) if n else np.full(1, -1)
    eos = np.zeros(len(stmt), dtype=bool)
    if len(stmt):
        eos[:-1] = stmt[1:] != stmt[:-1]
        eos[-1] = True
    success = bool(r.completed and all(s.success for s in r.records) and r.collision_free)
    return Execution(r.records, success, float(r.clock), r.collision_free, r.first_contact, r.first_contact_time,
                     t, q, tcp, force, stmt, eos, seed, r.world)
