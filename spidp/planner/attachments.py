"""What the robot holds or wears at its TCP (a gripper, a held object): the catalogue of
attachments, each with the planner's covering spheres and its real shape for exact verdicts."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError
from .bodies import Body, Shape, shape_at
from .meshfile import LOADED, cached_mesh, loaded_arrays
from .spheres import fit_spheres
from .trianglemesh import as_triangle_mesh


@dataclass(eq=False)
class Attachment:
    """Geometry fixed to the TCP (gripper, held object) in the TCP frame: ``centers``/``radii``
    are covering spheres, the planner's model of it; ``body`` is its real shape
    (``bodies.Body``: a cylinder, a mesh, ...), which verdicts measure (None: the spheres are
    all that is known, and they are measured as they are).

    The TCP z axis points out of the flange; standard objects hang along +z from ``offset``.
    """

    name: str
    centers: Tensor  # (A, 3), TCP frame
    radii: Tensor    # (A,)
    body: Body | None = None

    @classmethod
    def from_spheres(cls, name: str, centers, radii) -> "Attachment":
        """Balls that are the object (their union is its shape)."""
        as64 = lambda x: torch.as_tensor(x if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64),  # noqa: E731
                                         dtype=torch.float64)   # (a list of arrays: one copy, no warning)
        c, r = as64(centers).reshape(-1, 3), as64(radii).reshape(-1)
        if c.shape[0] != r.shape[0] or bool((r <= 0).any()):
            raise ConfigError(f"attachment '{name}': need one positive radius per centre")
        return cls(name, c, r, Body([shape_at("sphere", (float(ri),), ci.tolist()) for ci, ri in zip(c, r)]))

    @classmethod
    def from_mesh(cls, name: str, mesh, n_spheres: int = 8) -> "Attachment":
        """An object whose shape is a mesh given in the TCP frame (a ``TriangleMesh``, a
        trimesh, or a file path: read by trimesh, its arrays cached, ``meshfile``); the planner's
        spheres are fitted to it, the mesh itself is its ``body``."""
        if isinstance(mesh, (str, os.PathLike)):
            path = Path(mesh)
            if not path.is_file():
                raise ConfigError(f"attachment '{name}': mesh file not found: {path}", path=str(path))
            mesh = cached_mesh(path, LOADED, loaded_arrays)
        mesh = as_triangle_mesh(mesh)
        if len(mesh.faces) == 0 or not np.isfinite(mesh.vertices).all():
            raise ConfigError(f"attachment '{name}': the mesh holds no usable triangles")
        c, r = fit_spheres(mesh, max_spheres=n_spheres)
        return cls(name, c, r, Body(mesh=mesh)).fitted()

    @classmethod
    def _shaped(cls, name: str, shapes: list[Shape], n_spheres: int) -> "Attachment":
        """Primitive shapes: the planner's spheres fitted to their mesh, the shapes the body."""
        body = Body(shapes)
        c, r = fit_spheres(body.mesh(), max_spheres=n_spheres)
        return cls(name, c, r, body).fitted()

    @classmethod
    def box(cls, name: str, size, offset=(0.0, 0.0, 0.0), n_spheres: int = 8) -> "Attachment":
        """A box of ``size`` (x, y, z) centred at ``offset`` in the TCP frame."""
        return cls._shaped(name, [shape_at("box", size, offset)], n_spheres)

    @classmethod
    def cylinder(cls, name: str, radius: float, height: float, offset=(0.0, 0.0, 0.0),
                 n_spheres: int = 6) -> "Attachment":
        """A cylinder along the TCP z axis, centred at ``offset``."""
        return cls._shaped(name, [shape_at("cylinder", (radius, height), offset)], n_spheres)

    @classmethod
    def cup(cls, radius: float = 0.04, height: float = 0.10) -> "Attachment":
        """A held cup: cylinder r=4 cm, h=10 cm, its axis on TCP z, its near end at the TCP."""
        return cls.cylinder("cup", radius, height, offset=(0.0, 0.0, height / 2))

    @classmethod
    def wine_glass(cls) -> "Attachment":
        """A held wine glass: its stem (cylinder r=0.5 cm, 8 cm long from the TCP) and its bowl
        (a ball r=4 cm about z=11.5 cm); the planner's spheres: r=1.2 cm balls along the stem, one
        r=4.5 cm ball about the bowl."""
        stem_z = torch.linspace(0.0, 0.08, 5, dtype=torch.float64)
        stem = torch.stack((torch.zeros(5, dtype=torch.float64), torch.zeros(5, dtype=torch.float64), stem_z), -1)
        bowl = torch.tensor([[0.0, 0.0, 0.115]], dtype=torch.float64)
        body = Body([shape_at("cylinder", (0.005, 0.08), (0.0, 0.0, 0.04), "stem"),
                     shape_at("sphere", (0.04,), (0.0, 0.0, 0.115), "bowl")])
        return cls("wine_glass", torch.cat((stem, bowl)),
                   torch.cat((torch.full((5,), 0.012, dtype=torch.float64), torch.tensor([0.045], dtype=torch.float64))),
                   body).fitted()

    @classmethod
    def parallel_gripper(cls, body_length: float = 0.09, finger_length: float = 0.05,
                         opening: float = 0.085) -> "Attachment":
        """A parallel gripper (Robotiq 2F-85 sized): body r=4.5 cm x 9 cm, two 5 cm fingers."""
        body_z = torch.linspace(0.025, body_length - 0.02, 3, dtype=torch.float64)
        body = torch.stack((torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), body_z), -1)
        fz = torch.linspace(body_length + 0.01, body_length + finger_length - 0.01, 3, dtype=torch.float64)
        half = opening / 2
        fingers = torch.cat([torch.stack((torch.full((3,), s * half, dtype=torch.float64),
                                          torch.zeros(3, dtype=torch.float64), fz), -1) for s in (-1.0, 1.0)])
        radii = torch.cat((torch.full((3,), 0.05, dtype=torch.float64), torch.full((6,), 0.015, dtype=torch.float64)))
        return cls.from_spheres("parallel_gripper", torch.cat((body, fingers)), radii)

    def fitted(self) -> "Attachment":
        """Itself, with its body's broad-phase spheres fitted now (with the planner's, at
        construction; they cost ~0.1 s, which a check should not pay)."""
        if self.body is not None and not self.body.only_spheres:
            _ = self.body.broad_spheres
        return self

    def to(self, device=None, dtype=None) -> "Attachment":
        return Attachment(self.name, self.centers.to(device=device, dtype=dtype),
                          self.radii.to(device=device, dtype=dtype), self.body)
