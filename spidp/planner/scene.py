"""Scenes: the obstacles around the robot, loaded from a TOML file.

A scene is the single description of the world that both the SDF grid (what the planner sees)
and the exact checker (what the report trusts) are built from. Positions are in the robot's
controller base frame (URScript ``p[...]`` frame), metres and radians. See docs/scenes.md.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spidp.lang.diagnostics import ConfigError
from spidp.lang.source import Span
from spidp.lang.tomlpos import TomlFile
from spidp.params.schema import nearest
from .meshfile import LOADED, cached_mesh, loaded_arrays
from .trianglemesh import TriangleMesh, as_triangle_mesh

KINDS = ("box", "sphere", "cylinder", "plane", "mesh")
DEFAULT_RESOLUTION = 0.01
DEFAULT_BOUNDS = ((-1.0, -1.0, -0.1), (1.0, 1.0, 1.2))

_COMMON_REQUIRED = ("name", "type")
_POSE_KEYS = ("position", "rotation", "quaternion")
_KEYS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # kind: (required keys, optional keys) besides name/type/movable
    "box": (("size",), _POSE_KEYS),
    "sphere": (("radius",), ("position",)),
    "cylinder": (("radius", "height"), _POSE_KEYS),
    "plane": (("point", "normal"), ()),
    "mesh": (("file",), _POSE_KEYS + ("scale",)),
}


@dataclass
class Obstacle:
    """One solid. ``pose`` maps the obstacle's local frame into the base frame.

    Local geometry: a box of full extents ``size`` centred at the origin; a sphere of radius
    ``size[0]``; a cylinder of radius ``size[0]`` and height ``size[1]`` along local z, centred;
    a plane whose local z axis is the outward normal (the half-space z < 0 is solid); a mesh in
    its own (scaled) coordinates.
    """

    name: str
    kind: str
    pose: torch.Tensor
    size: tuple[float, ...] = ()
    mesh_path: Path | None = None
    scale: float = 1.0
    movable: bool = False
    mesh: TriangleMesh | None = None   # a trimesh.Trimesh given here is taken as its arrays
    surface_only: bool = False  # a non-watertight mesh: only its surface is known, not its inside

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"obstacle {self.name!r}: unknown type {self.kind!r}",
                              notes=[f"expected one of: {', '.join(KINDS)}"])
        self.pose = torch.as_tensor(self.pose, dtype=torch.float64).reshape(4, 4)
        if self.mesh is not None:
            self.mesh = as_triangle_mesh(self.mesh)

    @property
    def pose_np(self) -> np.ndarray:
        return self.pose.detach().cpu().numpy()


@dataclass
class Scene:
    """Obstacles plus the SDF grid settings; ``meta`` keeps the TOML's other tables (e.g. [task])."""

    name: str
    obstacles: list[Obstacle]
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] = DEFAULT_BOUNDS
    resolution: float = DEFAULT_RESOLUTION
    path: Path | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def obstacle(self, name: str) -> Obstacle:
        for o in self.obstacles:
            if o.name == name:
                return o
        raise ConfigError(f"scene {self.name!r} has no obstacle {name!r}",
                          notes=[f"obstacles: {', '.join(o.name for o in self.obstacles)}"])

    @property
    def movable(self) -> list[Obstacle]:
        return [o for o in self.obstacles if o.movable]

    @property
    def static(self) -> list[Obstacle]:
        return [o for o in self.obstacles if not o.movable]


# ------------------------------------------------------------------------------- rotations
def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues' formula; exact identity at zero angle."""
    rv = np.asarray(rv, dtype=np.float64)
    theta = float(np.linalg.norm(rv))
    if theta < 1e-12:
        return np.eye(3)
    k = rv / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` to a rotation matrix (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def frame_with_z(normal: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is ``normal`` (unit), for planes."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, n)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(n, x), n], axis=1)


def make_pose(position=(0.0, 0.0, 0.0), rotation: np.ndarray | None = None) -> torch.Tensor:
    """4x4 float64 pose from a position and a 3x3 rotation (identity if None)."""
    t = np.eye(4)
    t[:3, 3] = position
    if rotation is not None:
        t[:3, :3] = rotation
    return torch.from_numpy(t)


# ------------------------------------------------------------------------------- loading
class _Loader:
    def __init__(self, path: Path, doc: TomlFile) -> None:
        self.path = path
        self.doc = doc
        self.source = doc.source

    def at(self, *key: Any) -> Span | None:
        """Where the key path ``key`` is written in the scene file (``spidp.lang.tomlpos``)."""
        return self.doc.span(key)

    def error(self, message: str, span: Span | None, notes: list[str] | None = None) -> ConfigError:
        if span is None:
            return ConfigError(message, path=str(self.path), notes=notes or [])
        return ConfigError(message, source=self.source, span=span, notes=notes or [])

    def vector(self, value: Any, n: int, what: str, span: Span | None) -> np.ndarray:
        if (not isinstance(value, list) or len(value) != n
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise self.error(f"{what} must be a list of {n} numbers, got {value!r}", span)
        return np.asarray(value, dtype=np.float64)

    def positive(self, value: Any, what: str, span: Span | None) -> float:
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
            raise self.error(f"{what} must be a positive number, got {value!r}", span)
        return float(value)

    def grid(self, table: Any) -> tuple[tuple, float]:
        if table is None:
            return DEFAULT_BOUNDS, DEFAULT_RESOLUTION
        if not isinstance(table, dict):
            raise self.error("[grid] must be a table", None)
        extra = set(table) - {"resolution", "bounds"}
        if extra:
            raise self.error(f"unknown key(s) in [grid]: {', '.join(sorted(extra))}",
                             self.at("grid", sorted(extra)[0]),
                             ["expected keys: resolution, bounds"])
        res = self.positive(table.get("resolution", DEFAULT_RESOLUTION), "grid.resolution",
                            self.at("grid", "resolution"))
        bounds = table.get("bounds", [list(DEFAULT_BOUNDS[0]), list(DEFAULT_BOUNDS[1])])
        span = self.at("grid", "bounds")
        if not isinstance(bounds, list) or len(bounds) != 2:
            raise self.error("grid.bounds must be [[x, y, z], [x, y, z]] (low corner, high corner)", span)
        lo = self.vector(bounds[0], 3, "grid.bounds low corner", span)
        hi = self.vector(bounds[1], 3, "grid.bounds high corner", span)
        if not np.all(hi > lo):
            raise self.error(f"grid.bounds: high corner {hi.tolist()} must exceed low corner "
                             f"{lo.tolist()} on every axis", span)
        return (tuple(lo.tolist()), tuple(hi.tolist())), res

    def obstacle(self, index: int, table: Any) -> Obstacle:
        at = lambda key=None: self.at("obstacle", index, *((key,) if key else ()))  # noqa: E731
        if not isinstance(table, dict):
            raise self.error("each [[obstacle]] must be a table", at())
        for key in _COMMON_REQUIRED:
            if key not in table:
                raise self.error(f"obstacle #{index + 1} has no {key!r}", at(),
                                 [f"every obstacle needs: {', '.join(_COMMON_REQUIRED)}"])
        name, kind = table["name"], table["type"]
        if not isinstance(name, str) or not name:
            raise self.error(f"obstacle name must be a non-empty string, got {name!r}", at("name"))
        if kind not in _KEYS:
            raise self.error(f"obstacle {name!r}: unknown type {kind!r}", at("type"),
                             [f"expected one of: {', '.join(KINDS)}"])
        required, optional = _KEYS[kind]
        allowed = set(_COMMON_REQUIRED) | {"movable"} | set(required) | set(optional)
        expected = f"keys for a {kind}: name, type, {', '.join(required + optional)}, movable"
        for key in table:
            if key not in allowed:
                raise self.error(f"obstacle {name!r}: unknown key {key!r}", at(key), [expected])
        for key in required:
            if key not in table:
                raise self.error(f"obstacle {name!r}: missing key {key!r}", at(), [expected])
        if "rotation" in table and "quaternion" in table:
            raise self.error(f"obstacle {name!r}: give either rotation or quaternion, not both",
                             at("quaternion"))
        movable = table.get("movable", False)
        if not isinstance(movable, bool):
            raise self.error(f"obstacle {name!r}: movable must be true or false", at("movable"))
        if movable and kind == "plane":
            raise self.error(f"obstacle {name!r}: a plane is unbounded and cannot be movable",
                             at("movable"))

        if kind == "plane":
            point = self.vector(table["point"], 3, f"obstacle {name!r}: point", at("point"))
            normal = self.vector(table["normal"], 3, f"obstacle {name!r}: normal", at("normal"))
            if np.linalg.norm(normal) < 1e-12:
                raise self.error(f"obstacle {name!r}: normal must not be zero", at("normal"))
            return Obstacle(name, kind, make_pose(point, frame_with_z(normal)))

        position = self.vector(table.get("position", [0, 0, 0]), 3,
                               f"obstacle {name!r}: position", at("position"))
        rotation = None
        if "rotation" in table:
            rotation = rotvec_to_matrix(self.vector(table["rotation"], 3,
                                                    f"obstacle {name!r}: rotation (rotation vector)",
                                                    at("rotation")))
        elif "quaternion" in table:
            quat = self.vector(table["quaternion"], 4, f"obstacle {name!r}: quaternion [w, x, y, z]",
                               at("quaternion"))
            if np.linalg.norm(quat) < 1e-12:
                raise self.error(f"obstacle {name!r}: quaternion must not be zero", at("quaternion"))
            rotation = quaternion_to_matrix(quat)
        pose = make_pose(position, rotation)

        if kind == "box":
            size = self.vector(table["size"], 3, f"obstacle {name!r}: size (full extents)", at("size"))
            if not np.all(size > 0):
                raise self.error(f"obstacle {name!r}: size must be positive, got {size.tolist()}",
                                 at("size"))
            return Obstacle(name, kind, pose, tuple(size.tolist()), movable=movable)
        if kind == "sphere":
            r = self.positive(table["radius"], f"obstacle {name!r}: radius", at("radius"))
            return Obstacle(name, kind, pose, (r,), movable=movable)
        if kind == "cylinder":
            r = self.positive(table["radius"], f"obstacle {name!r}: radius", at("radius"))
            h = self.positive(table["height"], f"obstacle {name!r}: height", at("height"))
            return Obstacle(name, kind, pose, (r, h), movable=movable)
        return self.mesh_obstacle(name, table, pose, movable, at)

    def mesh_obstacle(self, name: str, table: dict, pose: torch.Tensor, movable: bool, at) -> Obstacle:
        file = table["file"]
        if not isinstance(file, str) or not file:
            raise self.error(f"obstacle {name!r}: file must be a path string", at("file"))
        scale = self.positive(table.get("scale", 1.0), f"obstacle {name!r}: scale", at("scale"))
        resolved = (self.path.parent / file).resolve()
        if not resolved.is_file():
            raise self.error(f"obstacle {name!r}: mesh file not found: {resolved}", at("file"))
        mesh = load_mesh(resolved, name, scale, error=lambda msg: self.error(msg, at("file")))
        return Obstacle(name, "mesh", pose, (), mesh_path=resolved, scale=scale, movable=movable,
                        mesh=mesh, surface_only=not mesh.is_watertight)


def load_mesh(path: Path, name: str, scale: float = 1.0, error=None) -> TriangleMesh:
    """Read a mesh with trimesh (any format it knows; its arrays cached, ``meshfile``), scaled;
    warn when it is not watertight."""
    make_error = error or (lambda msg: ConfigError(msg, path=str(path)))
    try:
        mesh = cached_mesh(Path(path), LOADED, loaded_arrays)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise make_error(f"obstacle {name!r}: cannot read mesh {path}: {exc}") from None
    if len(mesh.faces) == 0:
        raise make_error(f"obstacle {name!r}: mesh {path} has no triangles")
    if scale != 1.0:
        mesh.apply_scale(scale)
    if not mesh.is_watertight:
        warnings.warn(f"obstacle {name!r}: mesh {path} is not watertight; its inside is unknown, "
                      "so only a distance band around its surface is used", stacklevel=2)
    return mesh


#: tables a scene may hold besides name, grid and obstacles (kept in ``Scene.meta``)
SCENE_TABLES = ("task", "robot")


def load_scene(path: str | Path, doc: TomlFile | None = None) -> Scene:
    """Parse and validate a scene TOML (``doc``: the file already read, as a job reads it once);
    every mistake is a ConfigError naming file and line."""
    path = Path(path)
    doc = doc if doc is not None else TomlFile.read(path, "scene file")
    loader = _Loader(path, doc)
    data = dict(doc.data)
    name = data.pop("name", path.stem)
    if not isinstance(name, str):
        raise loader.error(f"scene name must be a string, got {name!r}", None)
    bounds, resolution = loader.grid(data.pop("grid", None))
    tables = data.pop("obstacle", [])
    if not isinstance(tables, list):
        raise loader.error("obstacles must be written as [[obstacle]] tables", None)
    obstacles = [loader.obstacle(i, t) for i, t in enumerate(tables)]
    for key, value in data.items():   # what remains is the scene's description of the cell
        if key not in SCENE_TABLES:
            raise loader.error(f"unknown table [{key}] in the scene", loader.at(key),
                               [nearest(key, ["name", "grid", "obstacle", *SCENE_TABLES])])
        if not isinstance(value, dict):
            raise loader.error(f"[{key}] must be a table", None)
    for key in data.get("robot", {}):
        if key not in ("model", "tool"):
            raise loader.error(f"[robot] of a scene has no key {key!r}", loader.at("robot", key),
                               [nearest(key, ["model", "tool"])])
    seen: set[str] = set()
    for i, o in enumerate(obstacles):
        if o.name in seen:
            raise loader.error(f"duplicate obstacle name {o.name!r}", loader.at("obstacle", i, "name"))
        seen.add(o.name)
    return Scene(name, obstacles, bounds, resolution, path, data)
