"""Today's world of the stochastic executor, as a ``WorldBackend``: the robot follows the
commanded joints exactly; every free-space motion is certified with the output check's
certifier (``certify_path``) against the part where the run put it, and a contact that the one
rule of intended contact (``spidp.executor.intended_contact``) does not allow is a protective
stop; searches, insertions and placing run the analytic time-stepped contact model of
``spidp.executor.contact``; the task's noise is drawn from the seed once."""
from __future__ import annotations

import math

import numpy as np
import torch

from ..planner.certify import certify_path
from ..planner.checker import obstacle_distance
from ..planner.lie import pose_to_vec
from ..planner.attachments import Attachment
from spidp.params.task import held_at_start, object_name
from . import contact as cm
from .backend import Collision, ForceMode, InsertCommand, Outcome, PlaceCommand, Samples, SearchCommand
from .intended_contact import MotionRules, Neighbour, RunRules, held_body
from .ik_tracking import Kinematics


class KinematicWorld:
    """``WorldBackend`` of the analytic model (see the module docstring and docs/executor.md).

    ``check_collisions=False`` records without checking (the output check certifies the
    commanded motions itself); ``margin`` and ``tolerance`` go to ``certify_path``."""

    def __init__(self, robot, start_q, scene, task: dict, seed: int = 0, dt: float = 0.008,
                 check_collisions: bool = True, margin: float = 0.0, tolerance: float = 0.001,
                 ik_chunk: int = 48, ik_jump: float = 0.5) -> None:
        self.scene, self.task, self.dt = scene, dict(task or {}), float(dt)
        self.kin = Kinematics(robot, ik_chunk, ik_jump)
        self.check_collisions, self.margin, self.tolerance = check_collisions, margin, tolerance
        rng = np.random.default_rng(seed)
        self.world = cm.World.sample(self.task, rng)
        self.world.object_start = cm.standing_pose(self.task, object_name(self.task), rng)
        self.standing = self.world.object_start     # grasp frame of the free task object (None: held, or not placed yet)
        self.grip = np.eye(4)                       # grasp frame of the held object in the TCP frame
        self.poses = self.world.part_poses(scene)   # the part where this run put it (as in MuJoCo)
        self.rules = RunRules(scene, self.poses)
        self.pending: tuple[Collision, int] | None = None   # a contact allowed only if a phase follows
        self.start_q = np.asarray(start_q, dtype=float).copy()
        self._q = self.start_q.copy()
        self.T: list[float] = []
        self.Q: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.S: list[int] = []
        self.clock = 0.0
        self.attachment: Attachment | None = None
        self.holding: str | None = None
        if held_at_start(self.task):      # a peg in the gripper before the program runs
            self._hold(object_name(self.task), np.eye(4))
        self.in_hole = False
        self._collision: Collision | None = None

    # ------------------------------------------------------------------ state
    @property
    def q(self) -> np.ndarray:
        return self._q.copy()

    @property
    def time(self) -> float:
        return self.clock

    @property
    def collision(self) -> Collision | None:
        return self._collision

    def set_robot(self, robot) -> None:
        self.kin.robot = robot

    def samples(self) -> Samples:
        self._resolve(False)                # the program ended: nothing followed the last motion
        n = len(self.Q)
        q = np.asarray(self.Q) if n else self.start_q[None]
        tcp = pose_to_vec(torch.as_tensor(self.kin.fk(q))).numpy()
        return Samples(np.asarray(self.T) if n else np.zeros(1), q, tcp,
                       np.asarray(self.F) if n else np.zeros((1, 6)),
                       np.asarray(self.S, dtype=int) if n else np.full(1, -1))

    # ------------------------------------------------------------------ recording
    def _record(self, qs: np.ndarray, statement: int, forces=None) -> None:
        for k, qk in enumerate(qs):
            self.clock += self.dt
            self.T.append(self.clock)
            self.Q.append(np.asarray(qk, dtype=float))
            self.F.append(np.zeros(6) if forces is None else np.asarray(forces[k], dtype=float))
            self.S.append(statement)
        if len(qs):
            self._q = np.asarray(qs[-1], dtype=float).copy()

    def _checked(self, qs: np.ndarray, statement: int, rules: MotionRules, forces=None) -> Outcome:
        """Record samples ``qs``, certified from where the robot is: a contact ``rules`` do not
        allow is a protective stop on its control step (the recording ends there); one they allow
        only if a contact follows waits for the next statement (``pending``)."""
        if self._collision is not None:
            return Outcome(False, stopped=True)
        start, q0, t0 = len(self.Q), self._q.copy(), self.clock
        self._record(qs, statement, forces)
        if not self.check_collisions or self.scene is None or not self.scene.obstacles or not len(qs):
            return Outcome(True)
        rows = np.vstack((q0[None], np.asarray(qs, dtype=float)))
        c = self._first_contact(rows, rules.exempt)
        if c is None:
            return Outcome(True)
        hit = self._at(c, start, t0)
        if rules.provisional and self._first_contact(rows, rules.exempt + rules.provisional) is None:
            self.pending = hit
            return Outcome(True)
        self._stop(*hit)
        return Outcome(False, stopped=True)

    def _first_contact(self, rows: np.ndarray, exempt):
        """The first contact along the joint rows that the exemptions do not allow (certified)."""
        cert = certify_path(self.kin.robot, self.scene, rows, attachment=self.attachment, margin=self.margin,
                            tolerance=self.tolerance, obstacle_poses=self.poses,
                            allowances=tuple(e.allowance for e in exempt))
        return cert.contact

    def _at(self, c, start: int, t0: float) -> tuple[Collision, int]:
        """The collision of contact ``c`` on rows that start at the sample before ``start`` (time
        ``t0``), and the index of its control step."""
        t = np.concatenate(([t0], np.asarray(self.T[start:])))
        w = c.time_fraction * (len(t) - 1)
        lo = int(math.floor(w))
        hi = min(lo + 1, len(t) - 1)
        when = float(t[lo] + (w - lo) * (t[hi] - t[lo]))
        k = start - 1 + int(np.searchsorted(t, when - 1e-12))    # protective stop on the contact's control step
        return Collision(when, c.link, c.obstacle, c.distance, c), max(k, 0)

    def _stop(self, collision: Collision, k: int) -> None:
        """A protective stop: the recording ends on control step ``k``."""
        self._collision = collision
        for buf in (self.T, self.Q, self.F, self.S):
            del buf[k + 1:]
        self.clock = self.T[-1] if self.T else 0.0
        self._q = self.Q[-1].copy() if self.Q else self.start_q.copy()

    def _resolve(self, contact_follows: bool) -> None:
        """The statement after a motion is known: a contact it was allowed only if a grasp, a
        release or a contact phase followed is a collision when none does."""
        if self.pending is not None and not contact_follows and self._collision is None:
            self._stop(*self.pending)
        self.pending = None

    def _contact(self, positions, rot: np.ndarray, forces, statement: int, kind: str = "contact") -> bool:
        """Record a contact phase (TCP positions with a fixed rotation, by IK): the tool tip and
        the held object press on the part by design; the arm and the rest of the tool are checked."""
        self._resolve(True)
        poses = np.tile(np.eye(4), (len(positions), 1, 1))
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = np.asarray(positions)
        qs, ok = self.kin.ik_batch(poses, self._q)
        self._checked(qs, statement, self.rules.phase(kind, "", self.attachment), np.asarray(forces))
        return ok

    def _tcp(self) -> np.ndarray:
        return self.kin.fk(self._q[None])[0]

    # ------------------------------------------------------------------ commands
    def _motion(self, q: np.ndarray, statement: int, into: Neighbour | None = None) -> Outcome:
        """A free-space motion through ``q`` under the rules of intended contact."""
        self._resolve(False)                # a motion follows the last one: no contact did
        if self._collision is not None:
            return Outcome(False, stopped=True)
        q = np.asarray(q, dtype=float)
        rules = self.rules.motion(self.kin.robot, np.vstack((self._q[None], q)), self.attachment, into) \
            if len(q) else MotionRules()
        return self._checked(q, statement, rules)

    def follow(self, q: np.ndarray, statement: int) -> Outcome:
        out = self._motion(q, statement)
        self.in_hole = False                # a free-space motion takes the peg out of the hole's capture
        return out

    def hold(self, seconds: float, statement: int) -> Outcome:
        n = max(0, math.ceil(seconds / self.dt - 1e-9))
        return self._checked(np.tile(self._q, (n, 1)), statement, self.rules.still(self.attachment))

    def gripper(self, closed: bool, statement: int) -> Outcome:
        """The object is held (grasp) or left (release) from the start of the gripper's motion:
        the closing time is checked with it, the opening time without it (a grasp or release
        phase: the tool tip and the held object may touch what they touch)."""
        self._resolve(True)
        if self._collision is not None:
            return Outcome(False, stopped=True)
        name = object_name(self.task)
        events: list[str] = []
        if closed and name == "none":
            self.holding, self.attachment = "object", None
        elif closed and self.holding is None:
            grip, events = self._grasp(name)
            if grip is not None:
                self._hold(name, grip)
        elif not closed:
            if self.holding not in (None, "object"):
                events = self._release()
            self.holding, self.attachment = None, None
        n = max(0, math.ceil(float(cm.value(self.task, "gripper_time")) / self.dt - 1e-9))
        rules = self.rules.phase("grasp" if closed else "release", "", self.attachment)
        out = self._checked(np.tile(self._q, (n, 1)), statement, rules)
        ok = not out.stopped and not (closed and name != "none" and self.holding is None)
        return Outcome(ok, events, stopped=out.stopped)

    def _hold(self, name: str, grip: np.ndarray) -> None:
        """The object ``name`` held at ``grip`` (its frame in the TCP frame): the output check's
        shape of it (``intended_contact.held_body``), where the gripper holds it."""
        self.holding, self.grip = name, grip
        self.attachment = held_body(name, grip)

    def _grasp(self, name: str) -> tuple[np.ndarray | None, list[str]]:
        """The held object's grasp frame in the TCP frame: the gripper closes on the object where
        it stands, so its offset across the tool axis carries into the placing error (along the
        axis it hangs from the TCP, as without a standing position); one that stands farther than
        half its radius from the TCP is not grasped. Without a standing position
        (``object_position``) the object appears at the TCP."""
        if self.standing is None:
            return np.eye(4), []
        off = np.linalg.solve(self._tcp(), self.standing)[:3, 3]
        reach = 0.5 * cm.object_size(self.task, name, self.world)[0]
        if np.linalg.norm(off) > reach:
            return None, [f"nothing to grasp: the {name} is {np.linalg.norm(off) * 1000:.1f} mm from the TCP"]
        self.standing = None
        grip = np.eye(4)
        grip[:2, 3] = off[:2]
        return grip, [f"grasped the {name} {np.linalg.norm(off[:2]) * 1000:.2f} mm off centre"]

    def _held_points(self) -> np.ndarray:
        """The held object's lowest points (``contact.object_points``) in the TCP frame, at its grasp."""
        pts = cm.object_points(self.task, self.holding if self.attachment is not None else None, self.world)
        return pts @ self.grip[:3, :3].T + self.grip[:3, 3]

    def _release(self) -> list[str]:
        """Leave the object where the gripper holds it; pressed into its support (the contact's
        compliance), it comes to rest on the surface. Recorded in ``world.released``."""
        tcp = self._tcp()
        pose = tcp @ self.grip
        gap = self._support_gap(tcp, self._held_points())
        if gap < 0.0:
            pose[2, 3] -= gap
        self.world.released.append(pose)
        self.standing, self.grip = pose, np.eye(4)
        return [] if gap <= 0.001 else [f"released {gap * 1000:.1f} mm above the support (not simulated: it stays there)"]

    def force_mode(self, mode: ForceMode | None, statement: int) -> None:
        """The analytic model takes the force from the search command itself."""

    def spiral_search(self, command: SearchCommand, statement: int) -> Outcome:
        if self._collision is not None:
            return Outcome(False, stopped=True)
        pose = self._tcp()
        res = cm.spiral_search(self.world, pose[:3, 3], pose[:3, :3], command.extents, command.pitch,
                               command.force, self.dt, speed=command.speed, angle_step=command.angle_step)
        events = list(res.events)
        if not self._contact(res.positions, pose[:3, :3], res.forces, statement):
            return Outcome(False, events + ["IK failed along the search"], stopped=self._collision is not None)
        self.in_hole = res.found
        return Outcome(res.found and self._collision is None, events, stopped=self._collision is not None)

    def insert(self, command: InsertCommand, statement: int) -> Outcome:
        if self._collision is not None:
            return Outcome(False, stopped=True)
        pose = self._tcp()
        in_hole = self.in_hole
        if not in_hole:                     # placed over the hole some other way (a motion)?
            hole = self.world.nearest_hole(pose[:3, 3])
            if hole is not None and np.linalg.norm((pose[:3, 3] - hole.true)[:2]) <= self.world.capture_radius(hole) \
                    and abs(pose[2, 3] - hole.true[2]) < float(cm.value(self.task, "max_contact_gap")):
                in_hole = True
        res = cm.insertion(self.world, in_hole, command.depth, command.force, command.speed, self.dt)
        axis = pose[:3, 2] * (1.0 if command.depth >= 0 else -1.0)
        positions = [pose[:3, 3] + x * axis for x in res.progress]
        forces = [np.concatenate((-f * axis, np.zeros(3))) for f in res.forces]
        if not self._contact(positions, pose[:3, :3], forces, statement):
            return Outcome(False, list(res.events) + ["IK failed along the insertion"],
                           stopped=self._collision is not None)
        return Outcome(res.success and self._collision is None, list(res.events), stopped=self._collision is not None)

    def _support_gap(self, pose: np.ndarray, pts: np.ndarray) -> float:
        """The least distance of the held object's lowest points to any obstacle (the part moved
        where this run put it), or to the plane ``support_z`` without a scene."""
        world_pts = pts @ pose[:3, :3].T + pose[:3, 3]
        if self.scene is None or not self.scene.obstacles:
            return float(world_pts[:, 2].min() - float(self.task.get("support_z", 0.0)))
        shift = {name: p[:3, 3] - self.scene.obstacle(name).pose_np[:3, 3] for name, p in self.poses.items()}
        return float(min(obstacle_distance(o, world_pts - shift.get(o.name, 0.0)).min() for o in self.scene.obstacles))

    def place(self, command: PlaceCommand, statement: int) -> Outcome:
        """The whole placing motion at the placing speed (``speed``, force-controlled placing is
        slow): the commanded approach's TCP line to the placing pose, at that speed with ramps of
        ``place_acceleration`` and collision-checked as free space, then the descent along the
        tool z until the contact force reaches the commanded one."""
        moved = self._motion(command.approach, statement, into=Neighbour("contact", "the descent of Place"))
        if moved.stopped:
            return moved
        pose, force, speed = command.target, command.force, command.speed
        events = []
        pts = self._held_points()
        k_c = float(cm.value(self.task, "contact_stiffness"))
        travel = float(cm.value(self.task, "place_max_travel"))
        axis = pose[:3, 2]                  # descend along the tool z axis
        gap0 = self._support_gap(pose, pts)
        if gap0 < 0:
            events.append(f"the placing pose is {-gap0 * 1000:.1f} mm inside the support")
        if gap0 > travel:
            events.append(f"no support within {travel * 1000:.0f} mm below the placing pose")
        x, positions, forces, f = 0.0, [], [], 0.0
        contact_at = None
        while x < travel + 0.01:
            x += speed * self.dt
            p = pose.copy()
            p[:3, 3] = pose[:3, 3] + x * axis
            gap = self._support_gap(p, pts)
            f = k_c * max(0.0, -gap)
            positions.append(p[:3, 3]), forces.append(np.concatenate((-f * axis, np.zeros(3))))
            if gap <= 0.0 and contact_at is None:
                contact_at = x
            if f >= force:
                break
        if not self._contact(positions, pose[:3, :3], forces, statement):
            return Outcome(False, events + ["IK failed during the descent"], stopped=self._collision is not None)
        if self._collision is not None:
            return Outcome(False, events, stopped=True)
        if contact_at is None:
            return Outcome(False, events + ["no contact with a support"])
        lo, hi = float(cm.value(self.task, "place_force_min")), float(cm.value(self.task, "place_force_max"))
        events.append(f"contact after {contact_at * 1000:.1f} mm of descent; peak force {f:.1f} N")
        if not lo <= f <= hi:
            return Outcome(False, events + [f"peak force {f:.1f} N outside the placing band [{lo}, {hi}] N"])
        return Outcome(True, events)
