"""Today's world of the stochastic executor, as a ``WorldBackend``: the robot follows the
commanded joints exactly; every free-space motion is checked with the exact checker and a
contact is a protective stop; searches, insertions and placing run the analytic time-stepped
contact model of ``spidp.executor.contact``; the task's noise is drawn from the seed once."""
from __future__ import annotations

import math

import numpy as np
import torch

from ..planner.checker import check_trajectory, obstacle_distance
from ..planner.lie import pose_to_vec
from ..planner.robot import Attachment
from ..planner.scene import Scene
from spidp.params.task import held_at_start, object_name
from . import contact as cm
from .backend import Collision, ForceMode, InsertCommand, Outcome, PlaceCommand, Samples, SearchCommand
from .kinematics import Kinematics


LEAVE_GAP = 0.002   # m: a held object this close to an obstacle at the grasp stood on it (the output check's TOUCH_GAP)


class KinematicWorld:
    """``WorldBackend`` of the analytic model (see the module docstring and docs/executor.md).

    ``check_collisions=False`` records without checking (the output check certifies the
    commanded motions itself); ``margin`` and ``max_joint_step`` go to ``check_trajectory``."""

    def __init__(self, robot, start_q, scene, task: dict, seed: int = 0, dt: float = 0.008,
                 check_collisions: bool = True, margin: float = 0.0, max_joint_step: float = 0.02,
                 ik_chunk: int = 48, ik_jump: float = 0.5) -> None:
        self.scene, self.task, self.dt = scene, dict(task or {}), float(dt)
        self.kin = Kinematics(robot, ik_chunk, ik_jump)
        self.check_collisions, self.margin, self.max_joint_step = check_collisions, margin, max_joint_step
        rng = np.random.default_rng(seed)
        self.world = cm.World.sample(self.task, rng)
        self.world.object_start = cm.standing_pose(self.task, object_name(self.task), rng)
        self.standing = self.world.object_start     # grasp frame of the free task object (None: held, or not placed yet)
        self.grip = np.eye(4)                       # grasp frame of the held object in the TCP frame
        self.leaving: set[str] = set()              # obstacles the held object stood on (see _first_contact)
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

    def _free(self, qs: np.ndarray, statement: int) -> Outcome:
        """Record free-space samples, checked from the sample before them; a contact is a
        protective stop on its control step (the recording ends there)."""
        if self._collision is not None:
            return Outcome(False, stopped=True)
        start = len(self.Q)
        self._record(qs, statement)
        if not self.check_collisions or self.scene is None or not len(qs):
            return Outcome(True)
        first = start - 1 if start > 0 else start
        q = np.asarray(self.Q[first:])
        c = self._first_contact(q)
        if c is None:
            return Outcome(True)
        t = np.asarray(self.T[first:])
        w = c.time_fraction * (len(q) - 1)
        lo = int(math.floor(w))
        hi = min(lo + 1, len(q) - 1)
        when = float(t[lo] + (w - lo) * (t[hi] - t[lo]))
        self._collision = Collision(when, c.link, c.obstacle, c.distance, c)
        k = first + int(np.searchsorted(t, when - 1e-12))    # protective stop on the contact's control step
        for buf in (self.T, self.Q, self.F, self.S):
            del buf[k + 1:]
        self.clock = self.T[-1]
        self._q = self.Q[-1].copy()
        return Outcome(False, stopped=True)

    def _first_contact(self, q: np.ndarray):
        """The first contact along free-space samples ``q``. The held object may touch the
        support it was grasped from, or the part a contact phase left it in (``leaving``: a peg in
        its hole), during the motions that take it away, until one ends clear of it (as in the
        MuJoCo judge and the output check); the arm and the tool may not."""
        kw = dict(max_joint_step=self.max_joint_step, margin=self.margin)
        if not self.leaving or self.attachment is None:
            return check_trajectory(self.kin.robot, self.scene, q, attachment=self.attachment, **kw).first_contact
        rest = Scene(self.scene.name, [o for o in self.scene.obstacles if o.name not in self.leaving])
        found = [check_trajectory(self.kin.robot, rest, q, attachment=self.attachment, **kw).first_contact,
                 check_trajectory(self.kin.robot, self.scene, q, **kw).first_contact]
        first = min((c for c in found if c is not None), key=lambda c: c.time_fraction, default=None)
        if first is None:
            self.leaving = self._object_touches(self.kin.fk(q[-1:])[0]) & self.leaving
        return first

    def _object_touches(self, tcp: np.ndarray) -> set[str]:
        """Obstacles within ``LEAVE_GAP`` of the held object's spheres at TCP pose ``tcp``."""
        if self.attachment is None or self.scene is None:
            return set()
        c = self.attachment.centers.numpy() @ tcp[:3, :3].T + tcp[:3, 3]
        r = self.attachment.radii.numpy()
        return {o.name for o in self.scene.obstacles if float((obstacle_distance(o, c) - r).min()) <= LEAVE_GAP}

    def _contact(self, positions, rot: np.ndarray, forces, statement: int) -> bool:
        """Record a contact phase (TCP positions with a fixed rotation, by IK; not checked)."""
        poses = np.tile(np.eye(4), (len(positions), 1, 1))
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = np.asarray(positions)
        qs, ok = self.kin.ik_batch(poses, self._q)
        self._record(qs, statement, np.asarray(forces))
        if len(qs):   # what the held object touches now, it leaves in the next free motion
            self.leaving |= self._object_touches(self.kin.fk(np.asarray(qs)[-1:])[0])
        return ok

    def _tcp(self) -> np.ndarray:
        return self.kin.fk(self._q[None])[0]

    # ------------------------------------------------------------------ commands
    def follow(self, q: np.ndarray, statement: int) -> Outcome:
        out = self._free(np.asarray(q, dtype=float), statement)
        self.in_hole = False                # a free-space motion takes the peg out of the hole's capture
        return out

    def hold(self, seconds: float, statement: int) -> Outcome:
        n = max(0, math.ceil(seconds / self.dt - 1e-9))
        return self._free(np.tile(self._q, (n, 1)), statement)

    def gripper(self, closed: bool, statement: int) -> Outcome:
        """The object is held (grasp) or left (release) from the start of the gripper's motion:
        the closing time is checked with it, the opening time without it."""
        name = object_name(self.task)
        events: list[str] = []
        if closed and name == "none":
            self.holding, self.attachment = "object", None
        elif closed and self.holding is None:
            grip, events = self._grasp(name)
            if grip is None:
                out = self.hold(float(cm.value(self.task, "gripper_time")), statement)
                return Outcome(False, events, stopped=out.stopped)
            self._hold(name, grip)
            self.leaving = self._object_touches(self._tcp())
        elif not closed:
            if self.holding not in (None, "object"):
                events = self._release()
            self.holding, self.attachment, self.leaving = None, None, set()
        out = self.hold(float(cm.value(self.task, "gripper_time")), statement)
        return Outcome(not out.stopped, events, stopped=out.stopped)

    def _hold(self, name: str, grip: np.ndarray) -> None:
        """The object ``name`` held at ``grip`` (its frame in the TCP frame), as spheres."""
        self.holding, self.grip = name, grip
        radius, height = cm.object_size(self.task, name, self.world)
        zs = np.linspace(radius, max(radius, height - radius), 3)
        if name == "peg":               # the peg's tip is the TCP; its body runs back towards the flange
            zs = -zs
        centres = [grip[:3, :3] @ np.array([0.0, 0.0, z]) + grip[:3, 3] for z in zs]
        self.attachment = Attachment.from_spheres(name, centres, [radius] * 3)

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
            return Outcome(False, events + ["IK failed along the search"])
        self.in_hole = res.found
        return Outcome(res.found, events)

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
            return Outcome(False, list(res.events) + ["IK failed along the insertion"])
        return Outcome(res.success, list(res.events))

    def _support_gap(self, pose: np.ndarray, pts: np.ndarray) -> float:
        world_pts = pts @ pose[:3, :3].T + pose[:3, 3]
        if self.scene is None or not self.scene.obstacles:
            return float(world_pts[:, 2].min() - float(self.task.get("support_z", 0.0)))
        return float(min(obstacle_distance(o, world_pts).min() for o in self.scene.obstacles))

    def place(self, command: PlaceCommand, statement: int) -> Outcome:
        """The whole placing motion at the placing speed (``speed``, force-controlled placing is
        slow): the commanded approach's TCP line to the placing pose, at that speed with ramps of
        ``place_acceleration`` and collision-checked as free space, then the descent along the
        tool z until the contact force reaches the commanded one."""
        moved = self._free(command.approach, statement)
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
            return Outcome(False, events + ["IK failed during the descent"])
        if contact_at is None:
            return Outcome(False, events + ["no contact with a support"])
        lo, hi = float(cm.value(self.task, "place_force_min")), float(cm.value(self.task, "place_force_max"))
        events.append(f"contact after {contact_at * 1000:.1f} mm of descent; peak force {f:.1f} N")
        if not lo <= f <= hi:
            return Outcome(False, events + [f"peak force {f:.1f} N outside the placing band [{lo}, {hi}] N"])
        return Outcome(True, events)
