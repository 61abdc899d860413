"""The MuJoCo world of one run: a ``WorldBackend`` (spidp.executor.backend) for the shared
statement semantics of spidp.executor.interpreter.

The interpreter hands it joint commands at 125 Hz (``follow``), holds, gripper actions, TCP
changes, force_mode and the contact statements (spidp.executor.mujoco.skills); it steps the
physics with the controllers of spidp.executor.mujoco.control, records every control cycle
(actual joints, actual TCP, the contact wrench on the tool, the statement) and checks every
physics step for collisions. Every contact MuJoCo reports between the robot (its links, its
tool, the object it holds) and anything else is classified by the one rule of intended contact
(``spidp.executor.intended_contact``, as the kinematic judge and the output check apply it): the
tool tip and the held object may touch what they handle next to a grasp, a release or a contact
phase (lifting a cup off the table, placing it, drawing the peg out of its hole), and anything
in a contact phase, a grasp, a release or while standing still; the arm and the rest of the tool
nothing. A contact the rule does not allow is a protective stop: the recording ends on that
control cycle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ...planner.lie import pose_to_vec
from ...planner.checker import Clearance
from ...planner.robot import TOOL_LINK
from ..backend import Collision, ForceMode, InsertCommand, Outcome, PlaceCommand, Samples, SearchCommand
from ..contact import World, value as contact_value
from ..intended_contact import MotionRules, Neighbour, RunRules, held_body, tool_part
from .config import MujocoConfig, require_mujoco
from .control import Admittance, JointServo
from . import skills
from .model import OBJECT_BITS, Model, build
from .objects import Inertia, object_attachment

PARK = np.array([0.0, 0.0, -5.0])     # where an object waits that appears in the gripper at its grasp


@dataclass
class Contact:
    """MuJoCo's record of a collision (``Collision.detail``)."""

    geoms: tuple[str, str]             # the two geoms: the robot's (or the held object's) first
    position: np.ndarray               # (3,) contact point, base frame
    force: float                       # N, normal force at the step it was found


@dataclass
class Realisation:
    """What was drawn for the run and where the task object went (``Execution.world``)."""

    sampled: World                     # part offset, true hole positions, friction (spidp.executor's draws)
    object_start: np.ndarray | None    # 4x4 standing pose of the object (None: it appears in the gripper)
    released: list[np.ndarray] = field(default_factory=list)   # object pose at the end of each release
    object_final: np.ndarray | None = None   # object pose at the end of the run
    parts: list[str] = field(default_factory=list)             # obstacles moved with the part offset
    notes: list[str] = field(default_factory=list)             # what the model assumes (tool geometry)

    @property
    def friction(self) -> float:
        return self.sampled.friction

    @property
    def part_shift(self) -> np.ndarray:
        return self.sampled.part_shift


class MujocoWorld:
    """``WorldBackend`` on MuJoCo (spidp.executor.backend; see the module docstring).

    Built for one run: the robot model (with its TCP and tool), start joints, scene, task and
    seed. The seed draws the task's noise exactly as spidp.executor does (part offset, hole
    positions, friction: ``contact.World.sample``), then the object's standing position."""

    def __init__(self, robot, start_q, scene, task: dict, seed: int = 0, dt: float = 0.008,
                 config: MujocoConfig | None = None) -> None:
        self.mujoco = require_mujoco()
        self.cfg = config or MujocoConfig(control_dt=dt)
        if abs(self.cfg.control_dt - dt) > 1e-12:
            raise ValueError(f"dt {dt} differs from the config's control_dt {self.cfg.control_dt}")
        self.dt = float(dt)
        self.task = dict(task or {})
        rng = np.random.default_rng(seed)
        sampled = World.sample(self.task, rng)
        self.model: Model = build(robot, scene, self.task, sampled, rng, self.cfg)
        self.world = Realisation(sampled, self.model.object_start, parts=list(self.model.parts),
                                 notes=list(self.model.notes))
        self.m = self.model.mj
        self.d = self.mujoco.MjData(self.m)
        self.n_sub = self.cfg.substeps()
        md = self.model
        self.robot = robot
        self.run_rules = RunRules(scene, sampled.part_poses(scene))   # the part where this run put it
        self.rules = MotionRules()           # what the stretch being run may touch ...
        self.stretch = (0, 1)                # ... and where in it the robot is: (control cycle, cycles)
        self.pending: tuple[Collision, int] | None = None   # a contact allowed only if a phase follows
        self.attachment = None               # the held object as the rule measures it (held_body)
        self.target = np.asarray(start_q, dtype=float).copy()   # this control cycle's commanded joints
        self._overlap: dict | None = None    # their overlaps with obstacles (_commanded_overlap)
        self._clearance = None               # (robot, attachment) -> checker.Clearance of the rule's bodies
        self.start_q = np.asarray(start_q, dtype=float).copy()
        self.d.qpos[md.qpos] = self.start_q
        self.held: np.ndarray | None = None   # while held: the object's frame in the tool body's frame
        self.present = md.object is not None
        self.held_mask = np.zeros(self.m.ngeom, dtype=bool)
        self.held_mask[md.held_geoms] = True
        self.free_mask = np.zeros(self.m.ngeom, dtype=bool)    # the free body of the task object
        self.free_mask[md.object_geoms] = True
        self._tool_alone = None
        self.mode: ForceMode | None = None
        self.mode_frame: np.ndarray | None = None
        self._collision: Collision | None = None
        self.statement = -1
        self.clock = 0.0
        self.wrench = np.zeros(6)                # measured at the end of the last control cycle
        self.rec: dict[str, list] = {k: [] for k in ("t", "q", "tcp", "force", "statement")}
        self.mujoco.mj_kinematics(self.m, self.d)
        if md.object is not None:
            self._collides(md.held_geoms, (0, 0))
            if md.object_start is not None:
                self._free_body(md.object_start)
            elif md.held_at_start:
                self._attach(np.linalg.solve(self._tool(), self.tcp_pose()))
            else:
                self._free_body(None)
                self.present = False
        self.held_from_start = self.held is not None   # a peg in the gripper before the program runs
        self.servo = JointServo(md, self.d, self.cfg.per_joint(self.cfg.kp, md.dof))
        self.q_cmd = self.start_q.copy()
        self.qd_cmd = np.zeros(md.dof)
        self.d.ctrl[:md.dof] = self.q_cmd
        if md.object_start is not None:
            self._settle(0.3)

    # ------------------------------------------------------------------ state (WorldBackend)
    @property
    def q(self) -> np.ndarray:
        return self.d.qpos[self.model.qpos].copy()

    @property
    def time(self) -> float:
        return self.clock

    @property
    def collision(self) -> Collision | None:
        return self._collision

    def set_robot(self, robot) -> None:
        """URScript set_tcp: the TCP site moves to the new robot model's ``flange @ tcp_offset``."""
        self.robot = robot
        offset = robot.tcp_offset.detach().cpu().numpy().astype(float)
        site = self.model.tcp_site
        quat = np.zeros(4)
        self.mujoco.mju_mat2Quat(quat, np.ascontiguousarray(offset[:3, :3]).reshape(9))
        self.m.site_pos[site] = offset[:3, 3]
        self.m.site_quat[site] = quat
        self.m.site_sameframe[site] = 0          # compiled as the body frame: use the new offset
        self.mujoco.mj_kinematics(self.m, self.d)
        if self.held_from_start:   # a peg held from the start has its tip at the TCP the program sets
            self._attach(np.linalg.solve(self._tool(), self.tcp_pose()))
        elif self.held is not None:
            self.attachment = self._held_body()

    def samples(self) -> Samples:
        self._resolve(False)                 # the program ended: nothing followed the last motion
        n = len(self.rec["t"])
        self.world.object_final = self.object_pose()
        if not n:
            self.mujoco.mj_kinematics(self.m, self.d)
            tcp = pose_to_vec(torch.as_tensor(self.tcp_pose()[None])).numpy()
            return Samples(np.zeros(1), self.q[None], tcp, np.zeros((1, 6)), np.full(1, -1))
        tcp = pose_to_vec(torch.as_tensor(np.asarray(self.rec["tcp"]))).numpy()
        return Samples(np.asarray(self.rec["t"]), np.asarray(self.rec["q"]), tcp, np.asarray(self.rec["force"]),
                       np.asarray(self.rec["statement"], dtype=int))

    def tcp_pose(self) -> np.ndarray:
        """The actual TCP pose (4x4, base frame)."""
        t = np.eye(4)
        t[:3, :3] = self.d.site_xmat[self.model.tcp_site].reshape(3, 3)
        t[:3, 3] = self.d.site_xpos[self.model.tcp_site]
        return t

    def object_pose(self) -> np.ndarray | None:
        """The task object's grasp frame (4x4), None without one or while it waits out of the cell."""
        md = self.model
        if md.object is None or not self.present:
            return None
        if self.held is not None:
            return self._tool() @ self.held
        t = np.eye(4)
        t[:3, :3] = self.d.xmat[md.object_body].reshape(3, 3)
        t[:3, 3] = self.d.xpos[md.object_body]
        return t

    def _tool(self) -> np.ndarray:
        t = np.eye(4)
        t[:3, :3] = self.d.xmat[self.model.tool_body].reshape(3, 3)
        t[:3, 3] = self.d.xpos[self.model.tool_body]
        return t

    # ------------------------------------------------------------------ the task object
    def _quat(self, rot: np.ndarray) -> np.ndarray:
        quat = np.zeros(4)
        self.mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot).reshape(9))
        return quat

    def _collides(self, geoms: np.ndarray, bits: tuple[int, int]) -> None:
        """Set the collision bits of ``geoms`` and the per-body union MuJoCo's broadphase reads."""
        m = self.m
        m.geom_contype[geoms], m.geom_conaffinity[geoms] = bits
        for b in set(m.geom_bodyid[geoms].tolist()):
            own = m.geom_bodyid == b
            m.body_contype[b] = np.bitwise_or.reduce(m.geom_contype[own])
            m.body_conaffinity[b] = np.bitwise_or.reduce(m.geom_conaffinity[own])

    def _free_body(self, pose: np.ndarray | None) -> None:
        """The free body of the object at ``pose`` (at rest, colliding, under gravity), or parked
        out of the cell (None: no contacts, no gravity) while the object is held or not there yet."""
        md, m = self.model, self.m
        self._collides(md.object_geoms, OBJECT_BITS if pose is not None else (0, 0))
        m.body_gravcomp[md.object_body] = 0.0 if pose is not None else 1.0
        if pose is None:
            pose = np.eye(4)
            pose[:3, 3] = PARK
        a = md.object_qpos
        self.d.qpos[a:a + 3] = pose[:3, 3]
        self.d.qpos[a + 3:a + 7] = self._quat(pose[:3, :3])
        dof = m.jnt_dofadr[m.body_jntadr[md.object_body]]
        self.d.qvel[dof:dof + 6] = 0.0
        self.mujoco.mj_kinematics(m, self.d)

    def _attach(self, rel: np.ndarray) -> None:
        """Hold the object at ``rel`` (its frame in the tool body's frame): its copy on the tool
        body takes over, with its mass (the tool body's inertia is combined with it)."""
        md, m = self.model, self.m
        for g, free in zip(md.held_geoms, md.object_geoms):
            local = np.eye(4)
            local[:3, 3] = m.geom_pos[free]
            m.geom_pos[g] = (rel @ local)[:3, 3]
            m.geom_quat[g] = self._quat(rel[:3, :3])
            m.geom_sameframe[g] = 0
        self._collides(md.held_geoms, OBJECT_BITS)
        self._tool_inertia(rel)
        self._free_body(None)
        self.held = rel
        self.present = True
        self.attachment = self._held_body()
        self.mujoco.mj_forward(m, self.d)                # the copy's contacts (its support) are known now

    def _held_body(self):
        """The held object as the rule measures it: MuJoCo's solids of it, where the gripper holds it."""
        tool_tcp = np.linalg.solve(self._tool(), self.tcp_pose())
        obj = self.model.object
        return held_body(obj.name, np.linalg.solve(tool_tcp, self.held), object_attachment(obj))

    def _detach(self) -> None:
        """Release: the free body takes over where the copy is, at rest."""
        md = self.model
        pose = self.object_pose()
        self._collides(md.held_geoms, (0, 0))
        self._tool_inertia(None)
        self.held = None
        self.attachment = None
        self.held_from_start = False
        self._free_body(pose)

    def _rotation(self, quat: np.ndarray) -> np.ndarray:
        rot = np.zeros(9)
        self.mujoco.mju_quat2Mat(rot, quat)
        return rot.reshape(3, 3)

    def _tool_inertia(self, rel: np.ndarray | None) -> None:
        """The tool body's mass properties alone (None) or with the object held at ``rel``."""
        md, m = self.model, self.m
        b, o = md.tool_body, md.object_body
        if self._tool_alone is None:
            self._tool_alone = (float(m.body_mass[b]), m.body_ipos[b].copy(), m.body_iquat[b].copy(),
                                m.body_inertia[b].copy())
        mass, ipos, iquat, inertia = self._tool_alone
        if rel is not None:
            tool = Inertia(mass, ipos, self._rotation(iquat), inertia)
            held = Inertia(float(m.body_mass[o]), (rel @ np.append(m.body_ipos[o], 1.0))[:3],
                           rel[:3, :3] @ self._rotation(m.body_iquat[o]), m.body_inertia[o].copy())
            both = tool.plus(held)
            mass, ipos, iquat, inertia = both.mass, both.com, self._quat(both.axes), both.principal
        m.body_mass[b], m.body_ipos[b], m.body_iquat[b], m.body_inertia[b] = mass, ipos, iquat, inertia
        self.mujoco.mj_setConst(m, self.mujoco.MjData(m))    # derived constants; it overwrites the data it gets
        self.mujoco.mj_forward(m, self.d)

    def gripper(self, closed: bool, statement: int) -> Outcome:
        """Close: after ``gripper_time`` the object is held where it is relative to the tool (one
        without a standing position appears at the TCP); a standing object farther than half its
        radius from the TCP is not grasped. Open: the object is free from the start of the
        opening. Both are a grasp or release phase of the rule of intended contact."""
        self._resolve(True)
        if self._collision is not None:
            return Outcome(False, stopped=True)
        self.statement = statement
        md = self.model
        gripper_time = float(contact_value(self.task, "gripper_time"))
        if not closed:
            if self.held is not None:
                self._detach()
            self.rules = self.run_rules.phase("release", "", None)
            out = self._still(gripper_time, statement)
            if md.object is not None and self.present:
                self.world.released.append(self.object_pose())
            return out
        self.rules = self.run_rules.phase("grasp", "", self.attachment)
        out = self._still(gripper_time, statement)
        if out.stopped or md.object is None:
            return Outcome(out.ok, ["no task object: the gripper closes on nothing"] if md.object is None else [],
                           out.stopped)
        if self.held is not None:
            return Outcome(True, [f"the {md.object.name} is already held"])
        tool_tcp = np.linalg.solve(self._tool(), self.tcp_pose())
        if not self.present:
            self._attach(tool_tcp)
            return Outcome(True, [f"the {md.object.name} appears in the gripper (no object_position in [task])"])
        rel = np.linalg.solve(self._tool(), self.object_pose())
        off = np.linalg.solve(tool_tcp, rel)[:3, 3]
        reach = 0.5 * max(p.radius for p in md.object.pieces)
        if np.linalg.norm(off) > reach:
            return Outcome(False, [f"nothing to grasp: the {md.object.name} is {np.linalg.norm(off) * 1000:.1f} mm "
                                   "from the TCP"])
        self._attach(rel)
        return Outcome(True, [f"grasped the {md.object.name} {np.linalg.norm(off[:2]) * 1000:.2f} mm off centre, "
                              f"{off[2] * 1000:+.2f} mm along the tool axis"])

    # ------------------------------------------------------------------ contacts
    def _check_contacts(self, u: float) -> bool:
        """After a physics step at ``u`` of the stretch being run: record the first collision
        (False) or go on (True). Each contact of the robot (a link, the tool, the held object)
        with anything else is judged by ``rules`` (``MotionRules.verdict``): the tool's tip is
        the tool within ``TOOL_TIP_DISTANCE`` of the TCP, the depth MuJoCo's penetration. The
        task object (standing, or where a release left it) is what the robot handles, not an
        obstacle of the scene (as for the kinematic judge and the output check): touching it is
        physics (the cup is pushed; a knocked-over one is not grasped), not a verdict. The robot
        against the object it holds is not modelled (no self-collision)."""
        d, md = self.d, self.model
        if d.ncon == 0:
            return True
        mine = md.robot_geoms | self.held_mask
        label = md.geom_label
        tcp = d.site_xpos[md.tcp_site]
        for i, (g1, g2) in enumerate(zip(d.contact.geom1[:d.ncon].tolist(), d.contact.geom2[:d.ncon].tolist())):
            if mine[g1] == mine[g2] or self.free_mask[g1] or self.free_mask[g2]:
                continue
            g, other = (g1, g2) if mine[g1] else (g2, g1)
            c = d.contact[i]
            part = tool_part(float(np.linalg.norm(c.pos - tcp))) if label[g] == TOOL_LINK else label[g]
            depth = max(0.0, -float(c.dist))
            verdict = self.rules.verdict(part, label[other], u, depth)
            if verdict != "collision" and self.rules.bounded(part, label[other]):
                # how deep the controller drives it in: MuJoCo's soft contact gives way to the stiff
                # servo, so its penetration alone would let a wedged peg be pushed with any force
                depth = max(depth, self._commanded_overlap().get((part, label[other]), 0.0))
                verdict = self.rules.verdict(part, label[other], u, depth)
            if verdict == "collision":
                return self._collide(i, g, other, part)
            if verdict == "provisional" and self.pending is None:
                self.pending = (self._collision_of(i, g, other, part), len(self.rec["t"]))
        return True

    def _normal_force(self, i: int) -> float:
        f6 = np.zeros(6)
        self.mujoco.mj_contactForce(self.m, self.d, i, f6)
        return float(f6[0])

    def _commanded_overlap(self) -> dict[tuple[str, str], float]:
        """(part, obstacle) -> m the part overlaps the obstacle at this cycle's commanded joints
        (the rule's bodies: the arm's meshes, the tool, the check's held object; the part where
        this run put it), measured once per cycle."""
        if self._overlap is None:
            key = (id(self.robot), id(self.attachment))
            if self._clearance is None or self._clearance[0] != key:
                self._clearance = (key, Clearance(self.robot, self.run_rules.scene, self.attachment,
                                                  self.run_rules.obstacle_poses))
            self._overlap = {(p, o): -v for p, o, v in self._clearance[1].touching(self.target, 0.0) if v < 0.0}
        return self._overlap

    def _collision_of(self, i: int, mine: int, other: int, part: str) -> Collision:
        c = self.d.contact[i]
        detail = Contact((self.m.geom(mine).name, self.m.geom(other).name), c.pos.copy(), self._normal_force(i))
        return Collision(self.clock + self.dt, part, self.model.geom_label[other], float(c.dist), detail)

    def _collide(self, i: int, mine: int, other: int, part: str) -> bool:
        self._collision = self._collision_of(i, mine, other, part)
        return False

    def _resolve(self, contact_follows: bool) -> None:
        """The statement after a motion is known: a contact it was allowed only if a grasp, a
        release or a contact phase followed is a collision when none does (the recording ends on
        its control cycle)."""
        if self.pending is not None and not contact_follows and self._collision is None:
            self._collision, k = self.pending
            for buf in self.rec.values():
                del buf[k + 1:]
            self.clock = self.rec["t"][-1] if self.rec["t"] else 0.0
        self.pending = None

    def contact_wrench(self) -> np.ndarray:
        """Wrench of the environment on the tool (and the held object on it), at the TCP, base
        frame: what a perfect wrist force/torque sensor reads."""
        d, md = self.d, self.model
        out = np.zeros(6)
        if d.ncon == 0:
            return out
        body = self.m.geom_bodyid
        mine1 = body[d.contact.geom1[:d.ncon]] == md.tool_body
        mine2 = body[d.contact.geom2[:d.ncon]] == md.tool_body
        f6 = np.zeros(6)
        p_tcp = d.site_xpos[md.tcp_site]
        for i in np.flatnonzero(mine1 != mine2):
            self.mujoco.mj_contactForce(self.m, d, int(i), f6)
            f = d.contact.frame[i].reshape(3, 3).T @ f6[:3]   # on geom2 (the normal points from geom1 to geom2)
            if mine1[i]:
                f = -f
            r = d.contact.pos[i] - p_tcp
            out[:3] += f
            out[3:] += (r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0])
        return out

    # ------------------------------------------------------------------ stepping and recording
    def _cycle(self, apply) -> bool:
        """One control cycle of physics steps (``apply(k)`` sets the controls of step k), then one
        sample; False when a collision stopped the robot (the cycle is still recorded)."""
        ok = True
        cycle, cycles = self.stretch
        for k in range(self.n_sub):
            apply(k)
            self.mujoco.mj_step(self.m, self.d)
            if not self._check_contacts(min(1.0, (cycle + (k + 1) / self.n_sub) / max(cycles, 1))):
                ok = False
                break
        self.stretch = (cycle + 1, cycles)
        self.clock += self.dt
        self.mujoco.mj_kinematics(self.m, self.d)     # mj_step leaves the poses of the step's start
        r = self.rec
        r["t"].append(self.clock)
        r["q"].append(self.q)
        r["tcp"].append(self.tcp_pose())
        self.wrench = self.contact_wrench()
        r["force"].append(self.wrench)
        r["statement"].append(self.statement)
        return ok

    def _settle(self, seconds: float) -> None:
        """Let a standing object come to rest before the program starts (not recorded)."""
        md = self.model
        self.d.qfrc_applied[md.dofs] = self.servo.feedforward(self.q_cmd, np.zeros(md.dof), np.zeros(md.dof))
        for _ in range(int(round(seconds / self.cfg.timestep))):
            self.mujoco.mj_step(self.m, self.d)
        self.d.qpos[md.qpos] = self.q_cmd
        self.d.qvel[md.dofs] = 0.0
        self.mujoco.mj_forward(self.m, self.d)

    # ------------------------------------------------------------------ free motion
    def _servo_cycle(self, target: np.ndarray, feedforward: bool = True) -> bool:
        """One control cycle of the joint servo towards ``target`` (joint commands interpolated
        linearly over the physics steps) with inverse-dynamics feed-forward of the commanded
        motion, or (the force loop's corrections) of gravity alone; False on a collision."""
        md, d = self.model, self.d
        q0 = self.q_cmd
        qd = (target - q0) / self.dt
        if feedforward:
            ff = self.servo.feedforward(q0, qd, (qd - self.qd_cmd) / self.dt)
        else:
            ff = self.servo.feedforward(q0, 0.0 * qd, 0.0 * qd)

        def apply(k):
            d.ctrl[:md.dof] = q0 + (k / self.n_sub) * (target - q0)
            d.qfrc_applied[md.dofs] = ff
        self.target, self._overlap = np.asarray(target, dtype=float), None
        ok = self._cycle(apply)
        self.q_cmd, self.qd_cmd = np.array(target, dtype=float), qd
        return ok

    def follow(self, q: np.ndarray, statement: int) -> Outcome:
        """Track joint commands, one per control cycle; with an active force_mode compliant along
        its selected axes (the commanded TCP is the nominal pose of the others: a contact phase)."""
        return self._move(q, statement)

    def _move(self, q: np.ndarray, statement: int, into: Neighbour | None = None) -> Outcome:
        """A free-space motion through ``q`` under the rule of intended contact (``into``: the
        contact phase known to follow it)."""
        self._resolve(self.mode is not None)   # a motion follows the last one (under force_mode: a contact phase)
        if self._collision is not None:
            return Outcome(False, stopped=True)
        self.statement = statement
        q = np.asarray(q, dtype=float)
        if self.mode is not None:
            return self._follow_compliant(q)
        if len(q):
            self.rules = self.run_rules.motion(self.robot, np.vstack((self.q_cmd[None], q)), self.attachment, into)
        return self._track(q)

    def _track(self, q: np.ndarray) -> Outcome:
        """Servo cycles to the joint commands ``q``, under the current ``rules``."""
        self.stretch = (0, len(q))
        for target in q:
            if not self._servo_cycle(target):
                return Outcome(False, stopped=True)
        return Outcome(True)

    def hold(self, seconds: float, statement: int) -> Outcome:
        """Stand still (sleep): the tool tip and the held object stay where they are."""
        if self._collision is not None:
            return Outcome(False, stopped=True)
        self.rules = self.run_rules.still(self.attachment)
        return self._still(seconds, statement)

    def _still(self, seconds: float, statement: int) -> Outcome:
        if self._collision is not None:
            return Outcome(False, stopped=True)
        self.statement = statement
        n = max(0, math.ceil(seconds / self.dt - 1e-9))
        return self._track(np.tile(self.q_cmd, (n, 1)))

    # ------------------------------------------------------------------ force mode
    def force_mode(self, mode: ForceMode | None, statement: int) -> None:
        """force_mode: later motions are compliant along the selected axes of the task frame (the
        TCP frame at this call where the frame is computed at run time); end_force_mode: not."""
        self.mode = mode
        self.mode_frame = None if mode is None else (mode.frame[:3, :3] if mode.frame is not None
                                                     else self.tcp_pose()[:3, :3].copy())

    def _pose_at(self, q: np.ndarray) -> np.ndarray:
        s = self.servo.scratch
        s.qpos[self.model.qpos] = q
        self.mujoco.mj_kinematics(self.m, s)
        t = np.eye(4)
        t[:3, :3] = s.site_xmat[self.model.tcp_site].reshape(3, 3)
        t[:3, 3] = s.site_xpos[self.model.tcp_site]
        return t

    def _follow_compliant(self, q: np.ndarray) -> Outcome:
        mode = self.mode
        adm = self.begin_phase(self.mode_frame)
        adm.selected = np.asarray(mode.selection, dtype=float) > 0.5
        adm.force = np.asarray(mode.wrench, dtype=float).copy()
        if mode.limits is not None and mode.type == 2:
            adm.limit = np.where(adm.selected, np.maximum(np.asarray(mode.limits, dtype=float), 1e-6), np.inf)
        try:
            for target in q:
                if not self.compliant_cycle(adm, self._pose_at(target)):
                    return Outcome(False, stopped=True)
            return Outcome(True, ["compliant motion (force_mode)"])
        finally:
            self.end_phase()

    # ------------------------------------------------------------------ contact phases
    def begin_phase(self, frame: np.ndarray) -> Admittance:
        """A contact phase (a contact statement, a force_mode motion): the tool tip and the held
        object may touch anything, the arm and the rest of the tool nothing."""
        self.rules = self.run_rules.phase("contact", "", self.attachment)
        self.stretch = (0, 1)
        return Admittance(self.servo, self.q_cmd, frame, self.dt)

    def end_phase(self) -> None:
        """Back to plain position control where the robot is (it stops pressing), at rest."""
        self.q_cmd, self.qd_cmd = self.q, np.zeros(self.model.dof)

    def compliant_cycle(self, adm: Admittance, nominal: np.ndarray) -> bool:
        """One control cycle towards ``nominal`` (TCP pose) moved along the compliant axes."""
        target = adm.target(nominal, self.wrench)
        return self._servo_cycle(adm.joints(self.q_cmd, target), feedforward=False)

    def pressing(self, axis: np.ndarray) -> float:
        """Contact force against a push along ``axis`` (N, positive when the environment pushes back)."""
        return float(-self.wrench[:3] @ axis)

    def start_contact(self, statement: int) -> np.ndarray | None:
        """The commanded TCP pose a contact statement starts from (None after a protective stop)."""
        self._resolve(True)
        if self._collision is not None:
            return None
        self.statement = statement
        return self._pose_at(self.q_cmd)

    def spiral_search(self, command: SearchCommand, statement: int) -> Outcome:
        return skills.spiral_search(self, command, statement)

    def insert(self, command: InsertCommand, statement: int) -> Outcome:
        return skills.insert(self, command, statement)

    def place(self, command: PlaceCommand, statement: int) -> Outcome:
        moved = self._move(command.approach, statement, into=Neighbour("contact", "the descent of Place"))
        return moved if moved.stopped else skills.place(self, command, statement)
