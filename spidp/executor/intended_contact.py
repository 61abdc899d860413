"""What a motion may touch on purpose: the one home of the intended-contact rules.

A robot touches on purpose only where a program grasps, releases or works on a part:

- **into contact**: a motion that a grasp, a release or a contact phase (a spiral search, an
  insertion, the descent of Place) follows may touch, over its last ``CONTACT_TRAVEL`` of TCP
  travel, what the tool tip and the held object touch where it ends: the object about to be
  grasped, the support a placed object comes to rest on, the part about to be worked on;
- **out of contact**: a motion that follows a grasp, a release or a contact phase may touch,
  over its first ``CONTACT_TRAVEL``, what they touch where it starts: the support a grasped
  object is lifted off, the part a peg is drawn out of, what the fingers leave.

Only the held object and the tool tip (the tool within ``TOOL_TIP_DISTANCE`` of the TCP), each
only against the obstacles it is within ``CONTACT_GAP`` of at that configuration (measured with
``touching``), and at most ``CONTACT_DEPTH`` deep: in overlap the exact bodies measure a depth to
their surface cover (up to ``COVER`` more than it is), so the allowance is ``CONTACT_DEPTH +
COVER`` as measured, and a part that really is ``CONTACT_DEPTH`` deep is never refused. The arm
and the rest of the tool are always checked, and so is everything else on the way. The output
check does not check the contact phases themselves against the part (they press on it by design).

The rules take a motion's joint rows and what comes before and after it on the program's
paths; they know nothing of how the check runs, so every judge can apply them. The output check
(``spidp.executor.motions``) takes the neighbours from every path of the program; the two judges
(``spidp.executor.kinematic_world``, ``spidp.executor.mujoco``) from the run, through ``RunRules``:

- a motion after a grasp, a release or a contact phase has its "out of" exemptions for sure;
  its "into" exemptions are provisional until the next statement shows whether a grasp, a
  release or a contact phase follows (a Place's own approach knows it does);
- in a contact phase, a grasp, a release and while the robot stands still (``sleep``), the tool
  tip and the held object may touch anything (``phase_exemptions``: they press on the part,
  the object rests on its support, the fingers close around it), the arm and the rest of the
  tool nothing (the output check does not check contact phases, whose path only the run knows);
- the held object is the check's (``held_body``: the real shape of ``spidp.skills.gripper``'s
  object, where the gripper holds it), and what is near is measured on the exact bodies with
  the part where the run put it (``obstacle_poses``).

A judge that sees contacts one at a time (MuJoCo) asks ``MotionRules.verdict``; one that checks
a whole motion (the kinematic judge) gives the exemptions' allowances to ``certify_path``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property, lru_cache
from typing import Iterable

import numpy as np
import torch

from ..planner.bodies import TOOL_TIP as TIP
from ..planner.bodies import DEFAULT_RESOLUTION, Body
from ..planner.certify import TOOL_TIP_DISTANCE, Allowance, touching
from ..planner.attachments import Attachment
from ..planner.robot import TOOL_LINK
from spidp.skills.gripper import OBJECTS

CONTACT_TRAVEL = 0.03     # m of TCP travel next to the grasp, release or contact phase
CONTACT_DEPTH = 0.001     # m the tool tip or the held object may press into what it handles
CONTACT_GAP = 0.002       # m: what the tip or the held object is this close to at the contact is what it handles
COVER = DEFAULT_RESOLUTION   # m: a tool's or held object's depth in overlap is measured up to this much deeper
CONTACTS = ("grasp", "release", "contact")
PHASE_DEPTH = 1.0         # m: in a contact phase the tip and the held object go as deep as the physics takes them

__all__ = ["CONTACT_DEPTH", "CONTACT_GAP", "CONTACT_TRAVEL", "COVER", "PHASE_DEPTH", "TOOL_TIP_DISTANCE", "Exemption",
           "MotionRules", "Neighbour", "RunRules", "exemptions", "held_body", "phase_exemptions", "tool_part"]


@dataclass(frozen=True)
class Neighbour:
    """What comes right before or after a motion on one path."""

    kind: str                  # "grasp", "release", "contact" or "motion"
    label: str                 # "Grasp[1]", "set_standard_digital_out[1]", "spiral_search[1]", "movel[3]"


@dataclass(frozen=True)
class Exemption:
    """One allowance of a motion and why it has it."""

    allowance: Allowance
    why: str                   # "into the grasp of set_standard_digital_out[1]", "out of spiral_search[1]"
    from_m: float              # the stretch, in m of TCP travel from the motion's start
    to_m: float

    def describe(self) -> str:
        a = self.allowance
        return (f"{' and '.join(a.parts)} may touch {a.obstacle} over {self.from_m * 1000:.0f}-"
                f"{self.to_m * 1000:.0f} mm of TCP travel, {(a.depth - COVER) * 1000:.1f} mm deep ({self.why})")

    def record(self) -> dict:
        a = self.allowance
        return {"obstacle": a.obstacle, "parts": list(a.parts), "from_m": self.from_m, "to_m": self.to_m,
                "depth_m": a.depth - COVER, "why": self.why}


def exemptions(robot, scene, q: np.ndarray, attachment, before: Iterable[Neighbour],
               after: Iterable[Neighbour], obstacle_poses: dict | None = None) -> list[Exemption]:
    """What the motion through the joint rows ``q`` (n, dof) may touch, given what comes before
    and after it on the paths it is on (see the module docstring). ``attachment`` is the object
    held during it (None: none); ``obstacle_poses`` moves obstacles by name (a judge's part)."""
    q = np.asarray(q, dtype=float)
    if scene is None or not scene.obstacles or len(q) < 2:
        return []
    parts = {TIP} | ({attachment.name} if attachment is not None else set())
    with torch.no_grad():
        tcp = robot.tcp_pose(torch.as_tensor(q, dtype=torch.float64))[:, :3, 3].numpy()
    travel = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(tcp, axis=0), axis=1))))
    total, n = float(travel[-1]), len(q) - 1
    out: list[Exemption] = []
    ends = [(True, f"out of {_word(b)}") for b in before if b.kind in CONTACTS] + \
           [(False, f"into {_word(a)}") for a in after if a.kind in CONTACTS]
    seen = set()
    for start, why in ends:
        at = q[0] if start else q[-1]
        if start:
            last = int(np.searchsorted(travel, min(CONTACT_TRAVEL, total), side="left"))
            u_from, u_to, m_from, m_to = 0.0, min(last, n) / n, 0.0, float(travel[min(last, n)])
        else:
            first = max(int(np.searchsorted(travel, total - CONTACT_TRAVEL, side="right")) - 1, 0)
            u_from, u_to, m_from, m_to = first / n, 1.0, float(travel[first]), total
        near: dict[str, list[str]] = {}
        for part, obstacle, _ in touching(robot, scene, at, attachment, CONTACT_GAP, obstacle_poses):
            if part in parts:
                near.setdefault(obstacle, []).append(part)
        for obstacle, touched in near.items():
            key = (obstacle, start)
            if key in seen:
                continue
            seen.add(key)
            allowed = tuple(sorted(set(touched), key=lambda p: p != TIP))
            out.append(Exemption(Allowance(obstacle, allowed, u_from, u_to, CONTACT_DEPTH + COVER), why, m_from, m_to))
    return out


def _word(n: Neighbour) -> str:
    return {"grasp": f"the grasp of {n.label}", "release": f"the release of {n.label}",
            "contact": f"the contact phase {n.label}"}[n.kind]


# ---------------------------------------------------------------- the judges' side
def phase_exemptions(scene, attachment, why: str) -> list[Exemption]:
    """A contact phase, a grasp, a release or standing still: the tool tip and the held object
    may touch every obstacle (``PHASE_DEPTH``), over the whole of it; the arm and the rest of the
    tool nothing."""
    if scene is None:
        return []
    parts = (TIP,) + ((attachment.name,) if attachment is not None else ())
    return [Exemption(Allowance(o.name, parts, 0.0, 1.0, PHASE_DEPTH), why, 0.0, 0.0) for o in scene.obstacles]


def tool_part(distance_to_tcp: float) -> str:
    """The part of the tool a point this far (m) from the TCP belongs to: its tip or the rest."""
    return TIP if distance_to_tcp <= TOOL_TIP_DISTANCE else TOOL_LINK


@dataclass(frozen=True)
class MotionRules:
    """What one stretch of a run may touch: ``exempt`` for sure, ``provisional`` only if a grasp,
    a release or a contact phase follows (``RunRules``)."""

    exempt: tuple[Exemption, ...] = ()
    provisional: tuple[Exemption, ...] = ()

    def verdict(self, part: str, obstacle: str, u: float, depth: float) -> str:
        """``part`` (an arm link, "tool", "tool_tip" or the held object's name) ``depth`` m into
        ``obstacle`` (0: touching) at ``u`` (0 = the stretch's first row, 1 = its last):
        "allowed", "provisional" (allowed if a contact follows) or "collision"."""
        for a, sure in self._pairs.get((part, obstacle), ()):
            if sure and a.u_from - 1e-9 <= u <= a.u_to + 1e-9 and depth <= a.depth:
                return "allowed"
        for a, sure in self._pairs.get((part, obstacle), ()):
            if not sure and a.u_from - 1e-9 <= u <= a.u_to + 1e-9 and depth <= a.depth:
                return "provisional"
        return "collision"

    def bounded(self, part: str, obstacle: str) -> bool:
        """Whether an exemption of this pair has a depth worth measuring (not a contact phase's)."""
        return any(a.depth < PHASE_DEPTH for a, _ in self._pairs.get((part, obstacle), ()))

    @cached_property
    def _pairs(self) -> dict[tuple[str, str], list[tuple[Allowance, bool]]]:
        """(part, obstacle) -> its allowances and whether each is for sure (a judge asks per contact)."""
        out: dict[tuple[str, str], list[tuple[Allowance, bool]]] = {}
        for group, sure in ((self.exempt, True), (self.provisional, False)):
            for e in group:
                for part in e.allowance.parts:
                    out.setdefault((part, e.allowance.obstacle), []).append((e.allowance, sure))
        return out


class RunRules:
    """The rules along one run, as a judge meets its statements: call ``phase`` at every grasp,
    release and contact phase, ``motion`` for every free-space motion and ``still`` for standing
    still; each gives the ``MotionRules`` of what follows. A motion's "into" exemptions are
    provisional until ``phase`` (they hold) or the next ``motion`` (they do not) says what
    follows it."""

    def __init__(self, scene, obstacle_poses: dict | None = None) -> None:
        self.scene, self.obstacle_poses = scene, obstacle_poses
        self.last: Neighbour | None = None        # the grasp, release or contact phase just before, if any

    def phase(self, kind: str, label: str, attachment) -> MotionRules:
        """A grasp, a release or a contact phase starts (``kind`` in ``CONTACTS``)."""
        self.last = Neighbour(kind, label)
        return MotionRules(tuple(phase_exemptions(self.scene, attachment, f"in {_word(self.last)}")))

    def still(self, attachment) -> MotionRules:
        """The robot stands still where the last motion or phase left it."""
        return MotionRules(tuple(phase_exemptions(self.scene, attachment, "standing still")))

    def motion(self, robot, q: np.ndarray, attachment, into: Neighbour | None = None) -> MotionRules:
        """A free-space motion through the joint rows ``q`` (its start first): out of the phase
        before it, if one; into ``into`` (a phase known to follow it) or, provisionally, into
        whatever contact may follow."""
        before = [self.last] if self.last is not None else []
        self.last = None
        if self.scene is None:
            return MotionRules()
        out = tuple(exemptions(robot, self.scene, q, attachment, before, [], self.obstacle_poses))
        near = tuple(exemptions(robot, self.scene, q, attachment, [], [into or Neighbour("contact", "what follows")],
                                self.obstacle_poses))
        return MotionRules(out + near) if into is not None else MotionRules(out, near)


@lru_cache(maxsize=None)
def _standard(name: str) -> Attachment:
    """The check's object (fitting its spheres is costly: once per process)."""
    return OBJECTS[name]()


def held_body(name: str | None, grip: np.ndarray | None = None, own: Attachment | None = None) -> Attachment | None:
    """The held task object as the output check has it (``spidp.skills.gripper.OBJECTS``: its
    covering spheres and real shape, hanging from the TCP), or as a judge models it (``own``, in
    the same frame: MuJoCo's solids), placed at ``grip`` (4x4: its frame in the TCP frame, where
    the gripper closed on it; None: as the check holds it). None for no object (``"none"``,
    ``"object"``) or one the check does not know."""
    if name is None or name in ("none", "object"):
        return None
    try:
        held = own if own is not None else _standard(name)
    except KeyError:
        return None
    if grip is None or np.allclose(grip, np.eye(4), atol=1e-12):
        return held
    g = torch.as_tensor(grip, dtype=held.centers.dtype)
    centers = held.centers @ g[:3, :3].T + g[:3, 3]
    body = held.body
    if body is not None:
        mesh = None if body.mesh_geometry is None else body.mesh_geometry.copy().apply_transform(grip)
        body = Body([replace(s, pose=np.asarray(grip) @ s.pose) for s in body.shapes], mesh, body.resolution)
    return Attachment(held.name, centers, held.radii.clone(), body).fitted()
