"""Every TOML file spidp reads (config, scene, tool, sphere file) locates its mistakes through
the one helper, ``spidp.lang.tomlpos``: a syntax error, a text that is not UTF-8 and a bad value
are each ``file:line:col: error: ...`` with the source line and a caret."""
from __future__ import annotations

from pathlib import Path

import pytest

from spidp.lang.diagnostics import ConfigError
from spidp.params.config import load_config
from spidp.planner.scene import load_scene
from spidp.planner.spheres import load_sphere_toml
from spidp.planner.tool import Tool, tool_key_path

LINKS = ["base_link", "shoulder_link"]


def rendered(load, path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load(path)
    return info.value.render()


@pytest.mark.parametrize("load", [load_config, load_scene, Tool.load, lambda p: load_sphere_toml(p, LINKS)],
                         ids=["config", "scene", "tool", "spheres"])
def test_a_toml_syntax_error_is_located_in_every_kind_of_file(tmp_path, load):
    path = tmp_path / "f.toml"
    path.write_text('name = "x"\nvalue = @\nother = 1\n')
    text = rendered(load, path)
    assert text.startswith(f"{path}:2:9: error: TOML syntax error: ") and ": error: TOML syntax error: " in text.splitlines()[0]
    assert "^" in text


@pytest.mark.parametrize("load", [load_config, load_scene, Tool.load, lambda p: load_sphere_toml(p, LINKS)],
                         ids=["config", "scene", "tool", "spheres"])
def test_a_file_that_is_not_utf8_is_an_error_naming_the_byte(tmp_path, load):
    path = tmp_path / "f.toml"
    path.write_bytes(b'name = "caf\xe9"\n')
    assert "is not UTF-8 text (byte 11 is 0xe9)" in rendered(load, path)


@pytest.mark.parametrize("text, where, words", [
    ('[[base_link]]\ncenter = [0, 0]\nradius = 0.1\n', "2:1", "base_link[0].center must be a list of 3 numbers"),
    ('[[base_link]]\ncenter = [0, 0, 0]\nradius = 0.1\n\n[[base_link]]\ncenter = [0, 0, 0]\nradius = -1\n',
     "7:1", "base_link[1].radius must be a positive number"),
    ('[[base_link]]\ncenter = [0, 0, 0]\nradius = 0.1\n[[elbow]]\ncenter = [0, 0, 0]\nradius = 0.1\n',
     "4:1", "sphere file names link 'elbow', which is not on the chain"),
    ('base_link = 3\n', "1:1", "'base_link' must be an array of tables [[base_link]]"),
    ('base_link = [1, 2]\n', "1:14", "base_link[0] must be a table with center and radius ([[base_link]]), got 1"),
    ('base_link = [{ center = [0, 0, 0], radius = 0.1 }, "ball"]\n', "1:52",
     "base_link[1] must be a table with center and radius ([[base_link]]), got 'ball'"),
])
def test_sphere_file_mistakes_are_located(tmp_path, text, where, words):
    path = tmp_path / "arm_spheres.toml"
    path.write_text(text)
    assert rendered(lambda p: load_sphere_toml(p, LINKS), path).startswith(f"{path}:{where}: error: {words}")


def test_tool_file_mistakes_are_located_by_key_path(tmp_path):
    path = tmp_path / "gripper.toml"
    path.write_text('name = "g"\n[[shape]]\ntype = "sphere"\nradius = 0.05\n[[shape]]\ntype = "box"\n'
                    'name = "jaw"\nsize = [0.1, 0.1, 0]\n')
    assert rendered(Tool.load, path).startswith(f"{path}:8:1: error: tool shape #2 (box): size must be 3 positive")
    path.write_text('name = "g"\ncolour = "red"\n')
    assert rendered(Tool.load, path).startswith(f"{path}:2:1: error: unknown tool key 'colour'")
    assert tool_key_path("shape[1].size") == ("shape", 1, "size")
    assert tool_key_path("shape[0]") == ("shape", 0) and tool_key_path("mesh") == ("mesh",) and tool_key_path(None) == ()
