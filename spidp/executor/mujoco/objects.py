"""The task objects as solids (cup, wine glass, peg), in their grasp frame: the origin is where
the TCP holds them and z points the way the tool's z does (for the cup and the glass from the rim
down to the bottom; the peg's tip is the origin and its body runs back along -z). Sizes follow the
stochastic executor (spidp.executor.contact.OBJECTS, ``object_radius`` / ``object_height``),
except the peg, whose diameter is fixed for all holes (``peg_diameter``)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from spidp.lang.diagnostics import ConfigError
from spidp.params.task import object_name
from ...planner.bodies import Body, shape_at
from ...planner.attachments import Attachment
from ...planner.spheres import fit_spheres
from ..contact import object_size
from .config import task_value

KNOWN = ("cup", "wine_glass", "peg")


@dataclass(frozen=True)
class Piece:
    """A cylinder along the object's z axis: radius, z of its two ends."""

    radius: float
    z0: float
    z1: float

    @property
    def volume(self) -> float:
        return math.pi * self.radius ** 2 * abs(self.z1 - self.z0)


@dataclass(frozen=True)
class TaskObject:
    name: str
    pieces: tuple[Piece, ...]
    mass: float

    @property
    def bottom(self) -> float:
        """z of the face the object stands on (upright: z points down)."""
        return max(p.z1 for p in self.pieces)


def task_object(task: dict, masses: dict) -> TaskObject | None:
    """The ``[task] object`` (default: a peg when the task declares holes, else a cup); None for
    ``object = "none"``."""
    name = object_name(task)
    if name == "none":
        return None
    if name not in KNOWN:
        raise ConfigError(f"unknown task object {name!r}", notes=[f"known objects: {', '.join(KNOWN)}, none"])
    if name == "peg":
        r = 0.5 * float(task_value(task, "peg_diameter"))
        pieces = (Piece(r, -float(task_value(task, "peg_length")), 0.0),)
    else:
        radius, height = object_size(task, name)
        if name == "cup":
            pieces = (Piece(radius, 0.0, height),)
        else:                                   # bowl (upper half), stem, 5 mm foot
            foot = min(0.005, 0.1 * height)
            pieces = (Piece(radius, 0.0, 0.5 * height), Piece(min(0.004, 0.2 * radius), 0.5 * height, height - foot),
                      Piece(radius, height - foot, height))
    return TaskObject(name, pieces, float(masses[name]))


@lru_cache(maxsize=None)
def object_attachment(obj: TaskObject) -> Attachment:
    """The object's solids as an ``Attachment`` in its grasp frame (their real shape and covering
    spheres fitted once), for the rule of intended contact to measure what MuJoCo collides."""
    body = Body([shape_at("cylinder", (p.radius, abs(p.z1 - p.z0)), (0.0, 0.0, 0.5 * (p.z0 + p.z1)))
                 for p in obj.pieces])
    centers, radii = fit_spheres(body.mesh(), max_spheres=8)
    return Attachment(obj.name, centers, radii, body).fitted()


@dataclass(frozen=True)
class Inertia:
    """Mass properties in one frame: mass, centre of mass, principal axes (columns) and moments."""

    mass: float
    com: np.ndarray
    axes: np.ndarray
    principal: np.ndarray

    def plus(self, other: "Inertia") -> "Inertia":
        """The rigid union of two bodies (parallel-axis theorem), in principal axes (right-handed)."""
        mass = self.mass + other.mass
        com = (self.mass * self.com + other.mass * other.com) / mass
        tensor = np.zeros((3, 3))
        for part in (self, other):
            d = part.com - com
            own = part.axes @ np.diag(part.principal) @ part.axes.T
            tensor += own + part.mass * (d @ d * np.eye(3) - np.outer(d, d))
        moments, axes = np.linalg.eigh(tensor)
        if np.linalg.det(axes) < 0:
            axes[:, 0] = -axes[:, 0]
        return Inertia(mass, com, axes, moments)
