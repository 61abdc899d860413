"""UR's collision meshes of the shipped arms, in spidp's link frames.

The covering spheres (``*_spheres.toml``) are the planner's and the optimizer's model of the
arm; they bulge past the real links by 16-38 mm. Verdicts (the output check, contact
exemptions) and the 3D view use the links' real shapes: UR's collision meshes, shipped in
``spidp/data/robots/<model>/collision/<link>.stl`` by ``bench/export_ur_meshes.py``. Each mesh is
in the frame spidp's FK gives its link (``Robot.fk(q)[..., k, :, :]`` for the k-th moving
link; the base link in the base frame). The UR20 and UR30 ship a documented stand-in (the
UR10e's meshes scaled to their kinematics; ``SOURCE`` beside the meshes says so). trimesh reads
each file once; later starts read its arrays from the mesh cache (``meshfile``).
"""
from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

from .meshfile import LOADED, cached_mesh, loaded_arrays
from .trianglemesh import TriangleMesh

__all__ = ["MESH_LINKS", "link_meshes", "mesh_source", "has_meshes"]

MESH_LINKS = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
              "wrist_3_link")   # base first, then the link each joint moves, in chain order


def _folder(model: str) -> Path:
    return Path(str(resources.files("spidp.data") / "robots" / model / "collision"))


def has_meshes(model: str) -> bool:
    """Whether meshes ship for ``model`` (every shipped UR arm has them)."""
    return all((_folder(model) / f"{link}.stl").is_file() for link in MESH_LINKS)


@lru_cache(maxsize=None)
def _load(model: str) -> tuple[TriangleMesh, ...]:
    if not has_meshes(model):
        raise FileNotFoundError(f"no collision meshes ship for {model!r} (spidp/data/robots/{model}/collision)")
    return tuple(cached_mesh(_folder(model) / f"{link}.stl", LOADED, loaded_arrays) for link in MESH_LINKS)


def link_meshes(model: str) -> dict[str, TriangleMesh]:
    """Link name -> its collision mesh (a copy: callers may transform it), base link first."""
    return {link: mesh.copy() for link, mesh in zip(MESH_LINKS, _load(model))}


def mesh_source(model: str) -> str:
    """Where the model's meshes come from (UR's own, or the stand-in and what it is made of)."""
    return (_folder(model) / "SOURCE").read_text().strip()
