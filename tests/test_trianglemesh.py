"""spidp's own triangle mesh and the mesh file cache: the arrays and properties are trimesh's, bit
for bit, for every shipped mesh file and the tool processing; a changed file misses the cache; a
corrupt cache file is parsed again, never an error; the planner's path (robot, scenes, exact check,
a plan) runs without importing trimesh once the cache is warm."""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from spidp.planner import meshfile
from spidp.planner.bodies import Body
from spidp.planner.meshfile import LOADED, cache_file, cached_mesh, loaded_arrays
from spidp.planner.scene import load_mesh, rotvec_to_matrix
from spidp.planner.tool import Tool, pose_matrix
from spidp.planner.trianglemesh import TriangleMesh, as_triangle_mesh

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p for folder in ("spidp/data", "examples", "bench/data") for p in (ROOT / folder).rglob("*.stl"))
TOOL_MESHES = [(ROOT / "examples" / "cell" / "meshes" / "gripper.stl", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
               (ROOT / "bench" / "data" / "safety_programs" / "cnc_gripper.stl", [0.01, -0.02, 0.03, 0.2, -0.1, 1.0])]


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv("SPIDP_CACHE_DIR", str(folder))
    return folder


def same(a, b) -> bool:
    """Equal bit for bit (dtype, shape and bytes)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_like_trimesh(ours: TriangleMesh, theirs: trimesh.Trimesh) -> None:
    assert same(ours.vertices, theirs.vertices) and same(ours.faces, theirs.faces)
    assert same(ours.triangles, theirs.triangles)
    assert same(ours.bounds, theirs.bounds) and same(ours.extents, theirs.extents)
    assert ours.area == theirs.area and ours.is_watertight == theirs.is_watertight
    parts = theirs.split(only_watertight=False)
    assert same(ours.component_references(), np.array([m.vertices[0] for m in parts]))


def test_the_shipped_mesh_files_are_all_found():
    names = {p.relative_to(ROOT).as_posix() for p in SHIPPED}
    assert len(SHIPPED) == 9 * 7 + 4
    assert {"examples/scenes/meshes/engine_block.stl", "examples/cell/meshes/gripper.stl",
            "bench/data/safety_programs/cnc_gripper.stl", "spidp/data/robots/ur5/collision/wrist_3_link.stl"} <= names


# every shipped file parsed by trimesh (6 s): in the slow part; the cases below cover the cache in the fast one
@pytest.mark.slow
@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_cached_arrays_are_trimesh_s_for_every_shipped_mesh(path, cache):
    theirs = trimesh.load(str(path), force="mesh")
    parsed = cached_mesh(path, LOADED, loaded_arrays)          # a miss: trimesh parses, the arrays are cached
    assert cache_file(path, LOADED).is_file()
    hit = cached_mesh(path, LOADED, lambda p: pytest.fail("a warm cache must not parse"))
    for ours in (parsed, hit):
        assert_like_trimesh(ours, theirs)


@pytest.mark.parametrize("scale", [1.0, 0.001, 2.5])
def test_a_scaled_scene_mesh_is_trimesh_s(scale, cache):
    path = ROOT / "examples" / "cell" / "meshes" / "post.stl"
    theirs = trimesh.load(str(path), force="mesh")
    theirs.apply_scale(scale)
    for _ in range(2):      # a miss, then a hit
        assert_like_trimesh(load_mesh(path, "post", scale), theirs)


@pytest.mark.parametrize("path,pose", TOOL_MESHES, ids=lambda v: v.name if isinstance(v, Path) else "")
def test_a_tool_mesh_is_trimesh_s_processing(path, pose, cache):
    raw = trimesh.load(str(path), force="mesh", process=False)
    theirs = trimesh.Trimesh(raw.vertices, raw.faces, process=True)
    theirs.update_faces(theirs.nondegenerate_faces())
    theirs.apply_scale(0.001)
    theirs.apply_transform(pose_matrix(pose))
    table = {"mesh": path.name, "mesh_scale": 0.001, "mesh_pose": pose}
    for _ in range(2):
        tool = Tool.from_table(table, path.parent, lambda msg, key: AssertionError(msg))
        assert_like_trimesh(tool.mesh_geometry, theirs)


def test_transforms_are_trimesh_s_including_a_mirror():
    box = trimesh.creation.box([0.1, 0.2, 0.3])
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    turn = np.eye(4)
    turn[:3, :3], turn[:3, 3] = rotvec_to_matrix(np.array([0.3, -0.2, 1.1])), [0.5, -0.25, 0.125]
    for m in (mirror, turn, np.eye(4), np.diag([2.0, 2.0, 2.0, 1.0])):
        ours = as_triangle_mesh(box)
        assert ours.apply_transform(m) is ours
        assert_like_trimesh(ours, box.copy().apply_transform(m))
    ours, theirs = as_triangle_mesh(box), box.copy()
    ours.apply_scale(-0.5)
    theirs.apply_scale(-0.5)
    assert_like_trimesh(ours, theirs)


def test_parts_and_watertightness_of_odd_meshes_are_trimesh_s():
    rng = np.random.default_rng(3)
    pieces = [trimesh.creation.box([0.1, 0.1, 0.1]), trimesh.creation.icosphere(1, 0.05),
              trimesh.creation.annulus(0.02, 0.05, 0.04)]
    for k, m in enumerate(pieces):
        m.apply_translation([0.3 * k, 0.0, 0.0])
    whole = trimesh.util.concatenate(pieces)
    shuffled = trimesh.Trimesh(whole.vertices, whole.faces[rng.permutation(len(whole.faces))], process=False)
    opened = trimesh.creation.box([0.1, 0.1, 0.1])
    opened.update_faces(np.arange(1, len(opened.faces)))
    single = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]], [[0, 1, 2], [1, 3, 2]], process=False)
    nonmanifold = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1.0]],
                                  [[0, 1, 2], [1, 0, 3], [0, 1, 4]], process=False)   # three faces on one edge
    for theirs in (shuffled, opened, single, nonmanifold):
        assert_like_trimesh(as_triangle_mesh(theirs), theirs)
    assert as_triangle_mesh(shuffled).is_watertight and not as_triangle_mesh(opened).is_watertight
    assert len(as_triangle_mesh(shuffled).component_references()) == 3
    assert len(as_triangle_mesh(nonmanifold).component_references()) == 3   # its edge joins no two faces


def test_the_arrays_are_read_only_and_copies_share_them():
    mesh = as_triangle_mesh(trimesh.creation.box([0.1, 0.1, 0.1]))
    with pytest.raises(ValueError):
        mesh.vertices[0, 0] = 1.0
    twin = mesh.copy()
    twin.apply_scale(2.0)
    assert np.allclose(twin.extents, 2 * mesh.extents) and np.allclose(mesh.extents, 0.1)
    assert same(mesh.to_trimesh().vertices, mesh.vertices) and same(mesh.to_trimesh().faces, mesh.faces)


def test_a_mesh_pickles_as_its_read_only_arrays():
    mesh = as_triangle_mesh(trimesh.creation.icosphere(1, 0.05))
    _ = mesh.area
    back = pickle.loads(pickle.dumps(mesh))
    assert same(back.vertices, mesh.vertices) and same(back.faces, mesh.faces) and back.area == mesh.area
    assert not back.vertices.flags.writeable and not back.faces.flags.writeable


def test_a_body_takes_a_trimesh_as_its_arrays():
    box = trimesh.creation.box([0.1, 0.2, 0.3])
    body = Body(mesh=box)
    assert isinstance(body.mesh_geometry, TriangleMesh) and same(body.mesh_geometry.vertices, box.vertices)
    assert same(body.references, np.array([v[0] for v in [m.vertices for m in box.split(only_watertight=False)]]))


def test_a_changed_file_misses_the_cache(tmp_path, cache):
    path = tmp_path / "part.stl"
    trimesh.creation.box([0.1, 0.1, 0.1]).export(path)
    first = cached_mesh(path, LOADED, loaded_arrays)
    old = cache_file(path, LOADED)
    trimesh.creation.box([0.2, 0.1, 0.1]).export(path)
    assert cache_file(path, LOADED) != old
    second = cached_mesh(path, LOADED, loaded_arrays)
    assert np.allclose(first.extents, [0.1, 0.1, 0.1]) and np.allclose(second.extents, [0.2, 0.1, 0.1])
    assert cache_file(path, "another processing") != cache_file(path, LOADED)


@pytest.mark.parametrize("damage", ["truncated", "flipped byte", "empty", "foreign", "folder"])
def test_a_corrupt_cache_file_is_parsed_again(damage, tmp_path, cache):
    path = tmp_path / "part.stl"
    trimesh.creation.icosphere(1, 0.05).export(path)
    good = cached_mesh(path, LOADED, loaded_arrays)
    file = cache_file(path, LOADED)
    data = file.read_bytes()
    if damage == "folder":
        file.unlink()
        file.mkdir()
    else:
        file.write_bytes({"truncated": data[:len(data) // 2], "empty": b"", "foreign": b"SPIDPSDF" + data[8:],
                          "flipped byte": data[:100] + bytes([data[100] ^ 1]) + data[101:]}[damage])
    calls = []

    def parse(p):
        calls.append(p)
        return loaded_arrays(p)
    again = cached_mesh(path, LOADED, parse)
    assert calls == [path] and same(again.vertices, good.vertices) and same(again.faces, good.faces)
    if damage != "folder":      # rewritten: the next load reads it
        assert cached_mesh(path, LOADED, lambda p: pytest.fail("rewritten")).faces.shape == good.faces.shape


def test_an_unwritable_cache_only_costs_a_parse(tmp_path, monkeypatch):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    monkeypatch.setenv("SPIDP_CACHE_DIR", str(blocker / "cache"))
    path = tmp_path / "part.stl"
    trimesh.creation.box([0.1, 0.1, 0.1]).export(path)
    assert np.allclose(cached_mesh(path, LOADED, loaded_arrays).extents, 0.1)
    assert meshfile.mesh_cache_dir() == blocker / "cache"


PATH_PROBE = """
import json, sys
import torch
from spidp.planner.checker import check_trajectory
from spidp.planner.dgpmp2 import plan
from spidp.planner.problem import PlanProblem
from spidp.planner.robot import Robot
from spidp.planner.scene import Obstacle, Scene, load_scene, make_pose
from spidp.planner.sdf import SDF

robot = Robot.ur5()
scenes = {name: load_scene(f"examples/scenes/{name}.toml")
          for name in ("table_cupboard", "engine_block", "cluttered_cell")}
scenes["cell"] = load_scene("examples/cell/cell.toml")
q = torch.tensor([[0.0, -1.2, 1.0, -1.4, -1.57, 0.0], [0.6, -1.0, 0.8, -1.4, -1.57, 0.0]], dtype=torch.float64)
exact = check_trajectory(robot, scenes["engine_block"], q, max_joint_step=0.05)
wall = Scene("wall", [Obstacle("wall", "box", make_pose((0.45, 0.0, 0.5)), (0.05, 0.6, 1.0))],
             ((-1.0, -1.0, -0.1), (1.0, 1.0, 1.2)), 0.05)
result = plan(robot, [PlanProblem(q[0], goal_q=q[1], sdf=SDF.build(wall))])[0]
print(json.dumps({"trimesh": "trimesh" in sys.modules, "mesh": scenes["engine_block"].obstacle("engine_block").kind,
                  "checked": exact.collision_free is not None, "planned": result.q.shape[0] > 2}))
"""


def test_the_planner_path_runs_without_trimesh_once_the_cache_is_warm(cache):
    for path in SHIPPED:    # warm: the arm's and the scenes' meshes as their loaders read them
        cached_mesh(path, LOADED, loaded_arrays)
    run = subprocess.run([sys.executable, "-c", PATH_PROBE], cwd=ROOT, env=dict(os.environ), capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout.strip().splitlines()[-1]) == {"trimesh": False, "mesh": "mesh", "checked": True,
                                                                "planned": True}
