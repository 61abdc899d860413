"""The triangle mesh that the planner and the exact checker work with: vertex and face arrays and
the few properties they read, without trimesh.

trimesh stays the loader of mesh files (``meshfile``) and the library of the consumers that need
its features (the 3D view, sphere fitting, the MuJoCo executor: ``TriangleMesh.to_trimesh``), but
importing it and what only it pulls in (networkx, PIL, lxml, scipy's spatial modules) costs every
start ~47 MB and ~0.4 s. Properties that trimesh also has are defined as trimesh defines them,
bit for bit (``tests/test_trianglemesh.py`` compares them), so a mesh's SDF cache key, its
reference points and every distance are the same whichever of the two holds it.

The arrays are read-only: the properties derived from them are cached, and ``apply_scale`` and
``apply_transform`` replace them (as trimesh's do) instead of writing into them.
"""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["TriangleMesh", "as_triangle_mesh"]

_IDENTITY = np.eye(4)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class TriangleMesh:
    """Vertices (V, 3) float64 and faces (F, 3) int64 (vertex indices), in the mesh's own frame."""

    def __init__(self, vertices: Any, faces: Any) -> None:
        self._set(vertices, faces)

    def _set(self, vertices: Any, faces: Any) -> None:
        self._vertices = _frozen(np.array(vertices, dtype=np.float64, order="C").reshape(-1, 3))
        self._faces = _frozen(np.array(faces, dtype=np.int64, order="C").reshape(-1, 3))
        self._derived: dict[str, Any] = {}

    @property
    def vertices(self) -> np.ndarray:
        return self._vertices

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    def _cached(self, name: str, make) -> Any:
        if name not in self._derived:
            value = make()
            self._derived[name] = _frozen(value) if isinstance(value, np.ndarray) else value
        return self._derived[name]

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3): the corner points of each face."""
        return self._cached("triangles", lambda: self._vertices[self._faces])

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3): min and max corner of the vertices that faces use (trimesh's definition)."""
        def make() -> np.ndarray:
            used = np.zeros(len(self._vertices), dtype=bool)
            used[self._faces] = True
            points = self._vertices[used]
            if len(points) == 0:
                raise ValueError("a mesh without faces has no bounds")
            return np.array([points.min(axis=0), points.max(axis=0)])
        return self._cached("bounds", make)

    @property
    def extents(self) -> np.ndarray:
        """(3,): the sides of the axis-aligned bounding box."""
        return self._cached("extents", lambda: np.ptp(self.bounds, axis=0))

    @property
    def area(self) -> float:
        """The summed area of the faces (half the cross products' norms, as trimesh sums them)."""
        def make() -> float:
            tri = self.triangles
            edges = tri[:, 1:, :] - tri[:, :2, :]
            cross = np.cross(edges[:, 0], edges[:, 1])
            return (np.sqrt((cross ** 2).sum(axis=1)) / 2.0).sum()
        return self._cached("area", make)

    @property
    def is_watertight(self) -> bool:
        """Every edge is shared by exactly two faces (trimesh's definition: the sorted edge rows
        grouped, each group of size two); a mesh without faces is not."""
        def make() -> bool:
            if len(self._faces) == 0:
                return False
            _, counts = np.unique(self._edges_sorted(), axis=0, return_counts=True)
            return bool((counts == 2).all())
        return self._cached("is_watertight", make)

    def _edges_sorted(self) -> np.ndarray:
        """(3F, 2): each face's three edges (0-1, 1-2, 2-0), their vertex indices in ascending order."""
        return self._cached("edges_sorted", lambda: np.sort(self._faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1))

    def component_references(self) -> np.ndarray:
        """(P, 3): one vertex of each connected part, the parts in the order of their first face;
        each part's vertex of least index (what trimesh's ``split(only_watertight=False)`` gives
        as each part's ``vertices[0]``). Faces are connected across an edge that exactly two
        faces share."""
        return self._cached("component_references", self._component_references)

    def _component_references(self) -> np.ndarray:
        n = len(self._faces)
        if n == 0:
            return np.zeros((0, 3))
        edges = self._edges_sorted()
        owner = np.repeat(np.arange(n), 3)
        order = np.lexsort((edges[:, 1], edges[:, 0]))
        e = edges[order]
        change = np.flatnonzero(np.any(e[1:] != e[:-1], axis=1)) + 1
        starts = np.concatenate(([0], change))
        sizes = np.diff(np.concatenate((starts, [len(e)])))
        pairs = starts[sizes == 2]
        a, b = owner[order[pairs]], owner[order[pairs + 1]]
        label = np.arange(n)
        while True:     # each face takes the least face index it reaches: its part's first face
            low = np.minimum(label[a], label[b])
            new = label.copy()
            np.minimum.at(new, a, low)
            np.minimum.at(new, b, low)
            new = new[new]
            if np.array_equal(new, label):
                break
            label = new
        first = np.full(n, len(self._vertices), dtype=np.int64)
        np.minimum.at(first, label, self._faces.min(axis=1))
        parts = np.flatnonzero(first < len(self._vertices))
        return self._vertices[first[parts]]

    def copy(self) -> "TriangleMesh":
        """A mesh of the same arrays (they are read-only, so they can be shared)."""
        twin = TriangleMesh.__new__(TriangleMesh)
        twin._vertices, twin._faces, twin._derived = self._vertices, self._faces, dict(self._derived)
        return twin

    def apply_transform(self, matrix: Any) -> "TriangleMesh":
        """Transform by a 4x4 homogeneous matrix, in place (returns the mesh). As trimesh does it:
        the points as one product of the matrix with their homogeneous coordinates, the faces'
        winding reversed when the matrix mirrors, an identity (within 1e-8) left alone."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"a transform must be 4x4, got {m.shape}")
        if float(np.ptp(m - _IDENTITY)) < 1e-8:
            return self
        stack = np.column_stack((self._vertices, np.ones(len(self._vertices))))
        vertices = np.dot(m, stack.T).T[:, :3]
        rotates = float(np.ptp(m[:3, :3] - _IDENTITY[:3, :3])) >= 1e-6
        faces = np.fliplr(self._faces) if rotates and np.linalg.det(m[:3, :3]) < 0.0 else self._faces
        self._set(vertices, faces)
        return self

    def apply_scale(self, scale: float) -> "TriangleMesh":
        """Scale uniformly about the origin, in place (returns the mesh)."""
        m = np.eye(4)
        m[:3, :3] *= float(scale)
        return self.apply_transform(m)

    def to_trimesh(self):
        """The same mesh as a ``trimesh.Trimesh`` (arrays unchanged: not processed), for what needs
        trimesh's features (sampling, convexity, voxels, concatenation for the view)."""
        import trimesh   # trimesh's features only: kept off the planner's start-up (~47 MB)
        return trimesh.Trimesh(vertices=self._vertices.copy(), faces=self._faces.copy(), process=False)

    def __reduce__(self):
        """Pickled as its arrays (a copy in another process is read-only again, its cache empty)."""
        return TriangleMesh, (self._vertices, self._faces)

    def __repr__(self) -> str:
        return f"TriangleMesh({len(self._vertices)} vertices, {len(self._faces)} faces)"


def as_triangle_mesh(mesh: Any) -> TriangleMesh:
    """``mesh`` as a TriangleMesh: itself, or the vertex and face arrays of any mesh object that
    has them (a ``trimesh.Trimesh`` given by a caller), copied as they are."""
    if isinstance(mesh, TriangleMesh):
        return mesh
    return TriangleMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))
