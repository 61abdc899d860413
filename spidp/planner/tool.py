"""The tool on the flange: its shapes and mesh (a ``bodies.Body``) and the planner's covering spheres.

A tool is whatever is fixed to the flange (gripper, coupling, torch), given in the flange frame
(z out of the flange): primitive shapes (box, cylinder, sphere, capsule, each with a pose) and
optionally a closed mesh. ``Robot.with_tool`` adds its covering spheres to the robot's, so the
planner sees it; verdicts measure the shapes and the mesh themselves (``bodies``, through FCL).
The spheres are fitted to a surface cover with a proven radius per sample, so no surface point of
the tool lies outside them (``spheres.fit_cover``). A tool table's mistakes, a mesh's units and
soundness included, are errors at their key. See docs/scenes.md, "Tool geometry".
"""
from __future__ import annotations

import functools
import math
import re
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from spidp.lang.diagnostics import ConfigError, SpidpError
from spidp.lang.tomlpos import TomlFile
from .bodies import DEFAULT_RESOLUTION, Body, Shape
from .meshfile import cached_mesh
from .scene import frame_with_z, rotvec_to_matrix
from .trianglemesh import TriangleMesh

__all__ = ["Tool", "ToolShape", "DEFAULT_TOOL_RADIUS", "DEFAULT_SPHERES", "DEFAULT_RESOLUTION", "tool_key_path"]

#: radius (m) of the capsule assumed from the flange to the TCP when a program offsets the TCP
#: but gives no tool geometry. The UR5 flange is 63 mm across (ISO 9409-1-50-4-M6) and its wrist
#: link about 90 mm: a 40 mm radius encloses a tool body up to 80 mm wide around the flange-TCP
#: line (a flange-sized coupling, a spindle, a suction cup, a closed small gripper). A wider tool
#: (an open 2F-85 is ~150 mm across its fingers) is not covered: give its [robot.tool].
DEFAULT_TOOL_RADIUS = 0.04
DEFAULT_SPHERES = 12        # covering spheres fitted to a tool (the UR5 itself has 51 moving ones)
#: m: a tool mesh's longest side after mesh_scale must lie between these (else its units are wrong)
MIN_TOOL_SIZE, MAX_TOOL_SIZE = 0.005, 1.0
KINDS = ("box", "cylinder", "sphere", "capsule")
_DIMS = {"box": ("size",), "cylinder": ("radius", "length"), "sphere": ("radius",), "capsule": ("radius", "length")}
_TABLE_KEYS = ("name", "mesh", "mesh_scale", "mesh_pose", "shape", "spheres", "preset")

ErrorFactory = Callable[[str, "str | None"], Exception]


def pose_matrix(pose) -> np.ndarray:
    """[x, y, z, rx, ry, rz] (position, rotation vector) -> 4x4."""
    m = np.eye(4)
    m[:3, :3] = rotvec_to_matrix(np.asarray(pose[3:], dtype=np.float64))
    m[:3, 3] = pose[:3]
    return m


ToolShape = Shape   # the tool's primitives are bodies' shapes (the name configs and callers know)


class Tool(Body):
    """What is fixed to the flange, in the flange frame: primitive shapes and/or a mesh (a
    ``bodies.Body``, which verdicts measure).

    ``centers`` (A, 3) and ``radii`` (A,) are covering spheres for the planner (no surface point
    of the tool outside them); ``accuracy`` (<= ``resolution``) is the largest cover radius of its
    surface samples. ``assumed`` marks the stand-in capsule of ``assumed_capsule``.
    """

    def __init__(self, shapes: list[ToolShape] | tuple[ToolShape, ...] = (), mesh: TriangleMesh | None = None,
                 name: str = "tool", max_spheres: int = DEFAULT_SPHERES, resolution: float = DEFAULT_RESOLUTION,
                 assumed: bool = False, mesh_file: Path | None = None) -> None:
        if not shapes and mesh is None:
            raise ConfigError(f"tool {name!r} has no geometry: give a mesh or at least one shape")
        super().__init__(shapes, mesh, resolution)
        self.name, self.mesh_file, self.assumed = name, mesh_file, assumed
        centers, radii = self.covering_spheres(max_spheres)
        self.centers = torch.from_numpy(centers)
        self.radii = torch.from_numpy(radii)

    # ------------------------------------------------------------------------- builders
    @classmethod
    def assumed_capsule(cls, tcp_offset, radius: float = DEFAULT_TOOL_RADIUS) -> "Tool":
        """The conservative stand-in for a TCP offset without tool geometry: a capsule of
        ``radius`` around the flange-TCP line whose tip is the TCP point (see DEFAULT_TOOL_RADIUS).
        The tool ends at its TCP, not ``radius`` beyond it: the TCP is where a tool meets its work
        (between the fingertips, at a peg's tip), so a body reaching past it would collide with
        every grasp and insertion of the program. Toward the wrist the capsule starts at the
        flange (its cap reaches into the wrist, which the wrist's own spheres cover anyway)."""
        t = torch.as_tensor(tcp_offset, dtype=torch.float64).detach().cpu().numpy()[:3, 3]
        distance = float(np.linalg.norm(t))
        axis = t / distance if distance > 1e-12 else np.array([0.0, 0.0, 1.0])
        end = axis * (distance - float(radius))            # the segment ends one radius short of the TCP
        start = np.zeros(3) if distance > radius else end
        length = float(np.linalg.norm(end - start))
        pose = np.eye(4)
        pose[:3, 3] = 0.5 * (start + end)
        pose[:3, :3] = frame_with_z(axis)
        tool = cls([ToolShape("capsule", (float(radius), length), pose, "assumed")], name="assumed capsule",
                   assumed=True)
        # k equal pieces of the segment, a ball of radius + half a piece on each (every capsule
        # point is within the radius of a segment point, within half a piece of a centre): tighter
        # than the generic fit, whose halving splits leave pieces of unequal length
        k = len(tool.radii)
        s = (np.arange(k) + 0.5) / k
        tool.centers = torch.from_numpy(start[None, :] + s[:, None] * (end - start)[None, :])
        tool.radii = torch.full((k,), float(radius) + 0.5 * length / k, dtype=torch.float64)
        return tool

    @classmethod
    def from_table(cls, table: Any, base_dir: Path, error: ErrorFactory) -> "Tool":
        """A tool from a parsed TOML table (``[robot.tool]`` of a config, or a tool file).

        ``error(message, key)`` makes the exception for a mistake; ``key`` is None (the table
        itself), a key of the table (``"mesh"``), ``"shape[i]"`` (the i-th ``[[...shape]]``
        table, 0-based) or ``"shape[i].KEY"`` (a key in it); ``tool_key_path`` makes it the key
        path that ``spidp.lang.tomlpos`` locates."""
        if not isinstance(table, dict):
            raise error(f"the tool must be a table, got {table!r}", None)
        for key in table:
            if key not in _TABLE_KEYS:
                raise error(f"unknown tool key {key!r} (expected: {', '.join(_TABLE_KEYS)})", key)
        name = table.get("name", "tool")
        if not isinstance(name, str) or not name:
            raise error(f"tool name must be a non-empty string, got {name!r}", "name")
        if "preset" in table:
            others = sorted(set(table) - {"preset", "name"})
            if others:
                raise error(f"a tool preset takes no other geometry keys, got {', '.join(others)}", others[0])
            preset = table["preset"]
            if not isinstance(preset, str) or preset not in cls.presets():
                raise error(f"unknown tool preset {preset!r} (known: {', '.join(cls.presets())})", "preset")
            return cls.preset(preset)
        spheres = table.get("spheres", DEFAULT_SPHERES)
        if isinstance(spheres, bool) or not isinstance(spheres, int) or spheres < 1:
            raise error(f"tool spheres must be a positive integer, got {spheres!r}", "spheres")
        mesh, mesh_file = None, None
        if "mesh" in table:
            mesh, mesh_file = _load_tool_mesh(table, Path(base_dir), error)
        elif "mesh_scale" in table or "mesh_pose" in table:
            key = "mesh_scale" if "mesh_scale" in table else "mesh_pose"
            raise error(f"tool {key} given without a mesh", key)
        shapes_table = table.get("shape", [])
        if not isinstance(shapes_table, list):
            raise error("tool shapes must be an array of tables ([[robot.tool.shape]])", "shape")
        shapes = [_shape(i, entry, error) for i, entry in enumerate(shapes_table)]
        if not shapes and mesh is None:
            raise error("the tool has no geometry: give a mesh or at least one shape "
                        "(box | cylinder | sphere | capsule)", None)
        try:
            return cls(shapes, mesh, name=name, max_spheres=spheres, mesh_file=mesh_file)
        except ConfigError as exc:     # the geometry cannot be covered (say, a mesh far too large)
            raise error(exc.message, "mesh" if mesh is not None else None) from None

    @classmethod
    def load(cls, path: str | Path) -> "Tool":
        """A tool from a TOML file holding the tool table's keys at top level (shapes as
        ``[[shape]]``); mistakes are ConfigErrors at their line."""
        path = Path(path)
        doc = TomlFile.read(path, "tool file")

        def error(message: str, key: str | None) -> SpidpError:
            return doc.error(message, tool_key_path(key))

        return cls.from_table(doc.data, path.parent, error)

    @staticmethod
    def presets() -> list[str]:
        """Names of the tools shipped in spidp/data/tools."""
        folder = resources.files("spidp.data") / "tools"
        return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))

    @classmethod
    def preset(cls, name: str) -> "Tool":
        """A shipped tool, e.g. ``Tool.preset("parallel_gripper")`` (loaded once, then shared)."""
        if name not in cls.presets():
            raise ConfigError(f"unknown tool preset {name!r}", notes=[f"known: {', '.join(cls.presets())}"])
        return _preset(cls, name)

    # ------------------------------------------------------------------------- views
    def describe(self) -> str:
        """One line for the summary and the report."""
        if self.assumed:
            return f"assumed capsule r={self.shapes[0].dims[0]:.3f} m, give [robot.tool]"
        parts = []
        if self.shapes:
            parts.append(f"{len(self.shapes)} shape{'s' if len(self.shapes) != 1 else ''}")
        if self.mesh_geometry is not None:
            parts.append(f"mesh {self.mesh_file.name if self.mesh_file else ''}".rstrip())
        return f"{self.name}: {' + '.join(parts)}, {len(self.radii)} covering spheres"

    def __repr__(self) -> str:
        return f"Tool({self.describe()!r})"


@functools.lru_cache(maxsize=None)
def _preset(cls: type[Tool], name: str) -> Tool:
    return cls.load(Path(str(resources.files("spidp.data") / "tools" / f"{name}.toml")))


# ----------------------------------------------------------------------------- table parsing
def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _pose(value: Any, what: str, key: str, error: ErrorFactory) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 6 or not all(_number(v) for v in value):
        raise error(f"{what} must be 6 numbers [x, y, z, rx, ry, rz] (position, rotation vector), "
                    f"got {value!r}", key)
    return pose_matrix([float(v) for v in value])


def _shape(i: int, entry: Any, error: ErrorFactory) -> ToolShape:
    at = f"shape[{i}]"
    if not isinstance(entry, dict):
        raise error(f"tool shape #{i + 1} must be a table, got {entry!r}", at)
    kind = entry.get("type")
    if kind is None:
        raise error(f"tool shape #{i + 1} has no type (one of: {', '.join(KINDS)})", at)
    if kind not in KINDS:
        raise error(f"tool shape #{i + 1}: unknown type {kind!r} (one of: {', '.join(KINDS)})", f"{at}.type")
    dims_keys = _DIMS[kind]
    allowed = ("type", "name", "pose") + dims_keys
    for key in entry:
        if key not in allowed:
            raise error(f"tool shape #{i + 1} ({kind}): unknown key {key!r} (expected: {', '.join(allowed)})",
                        f"{at}.{key}")
    label = f"tool shape #{i + 1} ({kind})"
    name = entry.get("name", f"{kind}{i + 1}")
    if not isinstance(name, str) or not name:
        raise error(f"{label}: name must be a non-empty string, got {name!r}", f"{at}.name")
    dims: list[float] = []
    for key in dims_keys:
        if key not in entry:
            raise error(f"{label}: missing {key!r} (a {kind} needs {', '.join(dims_keys)})", at)
        value = entry[key]
        if key == "size":
            if not isinstance(value, list) or len(value) != 3 or not all(_number(v) and v > 0 for v in value):
                raise error(f"{label}: size must be 3 positive numbers [x, y, z] (full extents, m), got {value!r}",
                            f"{at}.size")
            dims += [float(v) for v in value]
        else:
            if not _number(value) or not value > 0:
                raise error(f"{label}: {key} must be a positive number (m), got {value!r}", f"{at}.{key}")
            dims.append(float(value))
    pose = _pose(entry.get("pose", [0, 0, 0, 0, 0, 0]), f"{label}: pose", f"{at}.pose", error)
    return ToolShape(kind, tuple(dims), pose, name)


#: the processing of a tool mesh file (``_tool_arrays``), named in its cache key
_TOOL_PROCESSING = "trimesh.load(process=False); Trimesh(process=True); update_faces(nondegenerate_faces())"


def _load_tool_mesh(table: dict, base_dir: Path, error: ErrorFactory) -> tuple[TriangleMesh, Path]:
    """The tool's mesh, scaled and posed; every way a mesh can be unusable is a located error: a
    file that is missing, unreadable or holds no triangles, vertices that are not numbers, a
    surface that is not closed, and a size after ``mesh_scale`` that no tool has (units). trimesh
    reads and processes the file once; later loads read the result from the mesh cache."""
    file = table["mesh"]
    if not isinstance(file, str) or not file:
        raise error(f"tool mesh must be a file name, got {file!r}", "mesh")
    scale = table.get("mesh_scale", 1.0)
    if not _number(scale) or not scale > 0:
        raise error(f"tool mesh_scale must be a positive number, got {scale!r}", "mesh_scale")
    pose = _pose(table.get("mesh_pose", [0, 0, 0, 0, 0, 0]), "tool mesh_pose", "mesh_pose", error)
    path = (base_dir / file).resolve()
    if not path.is_file():
        raise error(f"tool mesh not found: {path}", "mesh")
    try:
        mesh = cached_mesh(path, _TOOL_PROCESSING, functools.partial(_tool_arrays, error=error))
    except OSError as exc:
        raise error(f"cannot read tool mesh {path}: {exc}", "mesh") from None
    if len(mesh.faces) == 0 or not mesh.is_watertight:
        raise error(f"tool mesh {path} is not a closed surface (a solid's every edge joins two triangles; "
                    f"this one has {len(mesh.faces)} triangle{'s' if len(mesh.faces) != 1 else ''} and open "
                    "edges): export the tool as a closed solid, or give it as shapes", "mesh")
    size = float(mesh.extents.max()) * float(scale)
    where = "mesh_scale" if "mesh_scale" in table else "mesh"
    if size > MAX_TOOL_SIZE:
        hint = "in millimetres? set mesh_scale = 0.001" if scale == 1.0 else "check its units and mesh_scale"
        raise error(f"tool mesh {path.name} is {size:.4g} m long after mesh_scale = {scale:g}: longer than "
                    f"{MAX_TOOL_SIZE:g} m, not a tool ({hint})", where)
    if size < MIN_TOOL_SIZE:
        hint = "already in metres? remove mesh_scale" if scale < 1.0 and size / scale >= MIN_TOOL_SIZE \
            else "check its units and mesh_scale"
        raise error(f"tool mesh {path.name} is {1000 * size:.3g} mm long after mesh_scale = {scale:g}: shorter "
                    f"than {1000 * MIN_TOOL_SIZE:g} mm, not a tool ({hint})", where)
    if scale != 1.0:
        mesh.apply_scale(float(scale))
    mesh.apply_transform(pose)
    return mesh, path


def _tool_arrays(path: Path, error: ErrorFactory) -> tuple[np.ndarray, np.ndarray]:
    """trimesh's reading of a tool mesh file: the raw triangles checked (some, numbers), then
    processed (STL's duplicate vertices merged, faces without area dropped)."""
    import trimesh   # parsing a file only (a cache miss): trimesh is kept off the planner's start-up
    try:
        raw = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise error(f"cannot read tool mesh {path}: {exc}", "mesh") from None
    if not isinstance(raw, trimesh.Trimesh) or len(raw.faces) == 0:
        raise error(f"cannot read tool mesh {path}: it holds no triangles", "mesh")
    if not np.isfinite(raw.vertices).all():
        raise error(f"tool mesh {path} has vertices that are not numbers (NaN or infinite)", "mesh")
    mesh = trimesh.Trimesh(raw.vertices, raw.faces, process=True)     # merges the duplicate vertices of STL
    mesh.update_faces(mesh.nondegenerate_faces())
    return mesh.vertices, mesh.faces


def tool_key_path(key: str | None) -> tuple:
    """``from_table``'s error key (``"mesh"``, ``"shape[1]"``, ``"shape[1].radius"``, None) as a
    key path in the tool table (``("shape", 1, "radius")``), for ``spidp.lang.tomlpos``."""
    match = re.fullmatch(r"shape\[(\d+)\](?:\.(\w+))?", key or "")
    if match is None:
        return (key,) if key else ()
    return ("shape", int(match.group(1))) + ((match.group(2),) if match.group(2) else ())
