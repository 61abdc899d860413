"""Mesh files read through trimesh once, then from a cache of their arrays.

trimesh parses a mesh file (any format it knows) the first time; the vertex and face arrays that
the caller's processing makes of it are cached as a file keyed by the mesh file's bytes, the
processing's name and trimesh's version, in the SDF cache's folder (``$SPIDP_CACHE_DIR``, else
``~/.cache/spidp/sdf``, as the distance fields). A later load reads the arrays back bit for
bit without importing trimesh (~47 MB and ~0.4 s of a start, with what only it imports). A cache
file that is unreadable, truncated or corrupt is ignored (the mesh is parsed again and the file
rewritten), never an error; one that cannot be written costs only the next start's parse.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import numpy as np

from .trianglemesh import TriangleMesh

__all__ = ["LOADED", "cached_mesh", "loaded_arrays", "mesh_cache_dir", "cache_file"]

_MAGIC = b"SPIDPMSH"
_FORMAT = b"1"
_DIGEST = 32    # bytes of the sha256 of the payload at the file's end

Parse = Callable[[Path], tuple[np.ndarray, np.ndarray]]
#: the processing of ``loaded_arrays``
LOADED = "trimesh.load(force=mesh)"


def mesh_cache_dir() -> Path:
    """The cache folder of mesh arrays and distance fields: ``$SPIDP_CACHE_DIR``, else
    ``~/.cache/spidp/sdf``."""
    env = os.environ.get("SPIDP_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "spidp" / "sdf"


@lru_cache(maxsize=1)
def _trimesh_version() -> str:
    return metadata.version("trimesh")


def cache_file(path: Path, processing: str) -> Path:
    """The cache file of mesh file ``path`` as ``processing`` makes its arrays."""
    h = hashlib.sha256(_MAGIC + _FORMAT)
    for part in (processing, _trimesh_version()):
        h.update(part.encode() + b"\0")
    h.update(Path(path).read_bytes())
    return mesh_cache_dir() / f"{h.hexdigest()[:32]}.mesh"


def cached_mesh(path: Path, processing: str, parse: Parse) -> TriangleMesh:
    """The mesh of file ``path``: its cached arrays, or ``parse(path)``'s (vertices (V, 3),
    faces (F, 3); trimesh's work, which raises the caller's errors for a bad file), then cached.
    ``processing`` names what ``parse`` does (its load options), so a change of it misses."""
    file = cache_file(path, processing)
    hit = _read(file)
    if hit is not None:
        return TriangleMesh(*hit)
    vertices, faces = parse(path)
    mesh = TriangleMesh(vertices, faces)
    if len(mesh.faces):     # an empty mesh is the caller's error, parsed again each time
        _write(file, mesh)
    return mesh


def loaded_arrays(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The arrays of ``trimesh.load(path, force="mesh")`` (processed: STL's duplicate vertices
    merged); none when the file holds no triangle mesh. trimesh's errors for an unreadable file
    pass through (the caller words them)."""
    import trimesh   # parsing a file only (a cache miss): trimesh is kept off the planner's start-up
    mesh = trimesh.load(str(path), force="mesh")
    if not isinstance(mesh, trimesh.Trimesh):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return mesh.vertices, mesh.faces


def _payload(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    return (len(vertices).to_bytes(8, "little") + len(faces).to_bytes(8, "little")
            + np.ascontiguousarray(vertices, dtype="<f8").tobytes() + np.ascontiguousarray(faces, dtype="<i8").tobytes())


def _read(file: Path) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        data = file.read_bytes()
    except OSError:
        return None
    head, body, digest = data[:len(_MAGIC)], data[len(_MAGIC):-_DIGEST], data[-_DIGEST:]
    if head != _MAGIC or len(body) < 16 or hashlib.sha256(body).digest() != digest:
        return None
    nv, nf = int.from_bytes(body[:8], "little"), int.from_bytes(body[8:16], "little")
    if len(body) != 16 + 24 * (nv + nf):
        return None
    vertices = np.frombuffer(body, dtype="<f8", count=3 * nv, offset=16).reshape(nv, 3)
    faces = np.frombuffer(body, dtype="<i8", count=3 * nf, offset=16 + 24 * nv).reshape(nf, 3)
    if nv == 0 or nf == 0 or faces.min() < 0 or faces.max() >= nv:
        return None
    return vertices, faces


def _write(file: Path, mesh: TriangleMesh) -> None:
    """Write atomically (a temporary file renamed), so a reader never sees half a file."""
    body = _payload(mesh.vertices, mesh.faces)
    tmp = None
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{file.name}.", suffix=".tmp", dir=file.parent)
        with os.fdopen(fd, "wb") as fh:
            fh.write(_MAGIC + body + hashlib.sha256(body).digest())
        os.replace(tmp, file)
    except OSError:     # a read-only cache: the next load parses again
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
