"""Scene TOML loading: the shipped scenes parse, and every kind of mistake is a located ConfigError."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from spidp.lang.diagnostics import ConfigError
from spidp.planner.scene import load_scene, quaternion_to_matrix, rotvec_to_matrix

SCENES = Path(__file__).resolve().parents[1] / "examples" / "scenes"

GOOD = """\
name = "demo"
[grid]
resolution = 0.02
bounds = [[-1.0, -1.0, -0.1], [1.0, 1.0, 1.2]]

[[obstacle]]
name = "table"
type = "box"
size = [1.2, 0.8, 0.05]
position = [0.5, 0.0, -0.025]
rotation = [0, 0, 0]

[[obstacle]]
name = "ball"
type = "sphere"
radius = 0.1
position = [0.3, 0.2, 0.5]
movable = true

[[obstacle]]
name = "post"
type = "cylinder"
radius = 0.05
height = 0.4
position = [-0.3, 0.0, 0.2]
quaternion = [0.7071067811865476, 0.7071067811865476, 0.0, 0.0]

[[obstacle]]
name = "floor"
type = "plane"
point = [0, 0, -0.5]
normal = [0, 0, 2]

[task]
holes = [[0.1, 0.2, 0.3]]
"""


def write(tmp_path: Path, text: str, name: str = "scene.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_good_scene_parses_all_primitive_kinds(tmp_path):
    scene = load_scene(write(tmp_path, GOOD))
    assert scene.name == "demo" and scene.resolution == 0.02
    assert scene.bounds == ((-1.0, -1.0, -0.1), (1.0, 1.0, 1.2))
    assert [o.kind for o in scene.obstacles] == ["box", "sphere", "cylinder", "plane"]
    table, ball, post, floor = scene.obstacles
    assert table.size == (1.2, 0.8, 0.05) and table.pose[:3, 3].tolist() == [0.5, 0.0, -0.025]
    assert ball.movable and [o.name for o in scene.movable] == ["ball"]
    # quaternion of 90 deg about x: local z axis becomes -y
    assert np.allclose(post.pose[:3, 2].numpy(), [0, -1, 0])
    assert np.allclose(floor.pose[:3, 2].numpy(), [0, 0, 1]) and floor.pose[2, 3] == -0.5
    assert scene.meta == {"task": {"holes": [[0.1, 0.2, 0.3]]}}


def test_rotation_helpers_agree():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    angle = 0.8
    quat = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
    assert np.allclose(rotvec_to_matrix(angle * axis), quaternion_to_matrix(quat))
    assert np.allclose(rotvec_to_matrix(np.zeros(3)), np.eye(3))


@pytest.mark.parametrize("name", ["table_cupboard", "engine_block", "cluttered_cell"])
def test_shipped_scenes_load(name):
    scene = load_scene(SCENES / f"{name}.toml")
    assert scene.name == name and scene.obstacles
    tables = [o for o in scene.obstacles if o.name.startswith("table")]
    assert tables and all(float(o.pose[2, 3]) + o.size[2] / 2 <= 1e-9 for o in tables)
    # the table keeps clear of the robot's base axis (see docs/robot-model.md)
    assert all(max(abs(float(o.pose[0, 3])) - o.size[0] / 2, abs(float(o.pose[1, 3])) - o.size[1] / 2) >= 0.25 - 1e-9
               for o in tables)


def test_engine_block_scene_has_task_and_watertight_mesh():
    scene = load_scene(SCENES / "engine_block.toml")
    block = scene.obstacle("engine_block")
    assert block.kind == "mesh" and block.mesh.is_watertight and not block.surface_only
    assert (SCENES / "meshes" / "engine_block.stl").stat().st_size < 200_000
    holes = scene.meta["task"]["hole"]
    assert sorted(h["diameter"] for h in holes) == [0.010, 0.012, 0.016]
    assert scene.meta["task"]["position_uncertainty"] == 0.004
    clutter = [o for o in load_scene(SCENES / "cluttered_cell.toml").obstacles if not o.name.startswith("table")]
    assert 6 <= len(clutter) <= 10


@pytest.mark.parametrize("edit, message, line", [
    (("[[obstacle]]\nname = \"x\"\ntype = \"cone\"\n"), "unknown type 'cone'", 3),
    (("[[obstacle]]\nname = \"x\"\ntype = \"box\"\nsize = [1, 2]\n"), "size (full extents) must be a list of 3", 4),
    (("[[obstacle]]\nname = \"x\"\ntype = \"box\"\nsize = [1, 2, 3]\ncolour = 1\n"), "unknown key 'colour'", 5),
    (("[[obstacle]]\nname = \"x\"\ntype = \"sphere\"\n"), "missing key 'radius'", 1),
    (("[[obstacle]]\nname = \"x\"\ntype = \"sphere\"\nradius = -1\n"), "radius must be a positive", 4),
    (("[[obstacle]]\ntype = \"sphere\"\nradius = 1\n"), "has no 'name'", 1),
    (("[grid]\nresolution = 0.01\nbounds = [[0, 0, 0], [1, -1, 1]]\n"), "must exceed low corner", 3),
    (("[grid]\nbounds = [[0, 0, 0], [1, 1]]\n"), "high corner must be a list of 3", 2),
    (("name = \"a\"\n[grid\n"), "TOML syntax", 2),
])
def test_errors_name_file_line_and_cause(tmp_path, edit, message, line):
    path = write(tmp_path, edit)
    with pytest.raises(ConfigError) as info:
        load_scene(path)
    text = info.value.render()
    assert message in text
    assert text.startswith(f"{path}:{line}:")


def test_error_lists_expected_keys(tmp_path):
    path = write(tmp_path, '[[obstacle]]\nname = "x"\ntype = "cylinder"\nradius = 1\nheight = 1\nsize = 3\n')
    with pytest.raises(ConfigError) as info:
        load_scene(path)
    assert "note: keys for a cylinder: name, type, radius, height" in info.value.render()


def test_duplicate_names_and_movable_plane_are_refused(tmp_path):
    dup = '[[obstacle]]\nname = "a"\ntype = "sphere"\nradius = 1\n' * 2
    with pytest.raises(ConfigError, match="duplicate obstacle name 'a'"):
        load_scene(write(tmp_path, dup))
    plane = '[[obstacle]]\nname = "p"\ntype = "plane"\npoint = [0,0,0]\nnormal = [0,0,1]\nmovable = true\n'
    with pytest.raises(ConfigError, match="cannot be movable"):
        load_scene(write(tmp_path, plane))


def test_missing_and_unreadable_meshes(tmp_path):
    text = '[[obstacle]]\nname = "m"\ntype = "mesh"\nfile = "meshes/nothing.stl"\n'
    with pytest.raises(ConfigError) as info:
        load_scene(write(tmp_path, text))
    assert str((tmp_path / "meshes" / "nothing.stl").resolve()) in info.value.render()
    (tmp_path / "junk.stl").write_bytes(b"\x00\x01 definitely not a mesh")
    with pytest.raises(ConfigError, match="mesh"):
        load_scene(write(tmp_path, '[[obstacle]]\nname = "m"\ntype = "mesh"\nfile = "junk.stl"\n'))


def test_non_watertight_mesh_warns_and_falls_back_to_surface(tmp_path):
    box = trimesh.creation.box([0.2, 0.2, 0.2])
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2])
    open_box.export(tmp_path / "open.stl")
    text = '[[obstacle]]\nname = "m"\ntype = "mesh"\nfile = "open.stl"\nscale = 2.0\n'
    with pytest.warns(UserWarning, match="not watertight"):
        scene = load_scene(write(tmp_path, text))
    mesh = scene.obstacle("m")
    assert mesh.surface_only and np.allclose(mesh.mesh.extents, [0.4, 0.4, 0.4])


def test_unknown_obstacle_lookup_is_a_config_error(tmp_path):
    scene = load_scene(write(tmp_path, GOOD))
    with pytest.raises(ConfigError, match="no obstacle 'nope'"):
        scene.obstacle("nope")
