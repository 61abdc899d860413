"""--plot DIR (spidp.app.plots.plot_files) and --viz FILE.html (spidp.app.viz.viz_html), written
through spidp.app.outputs.commit as a job writes them."""
from __future__ import annotations

import base64
import dataclasses
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from spidp.app.outputs import commit
from spidp.optimize.optimizer import OptimizerConfig, optimize
from spidp.app.api import load_job
from spidp.app.job import JobOptions
from spidp.planner.scene import Obstacle, Scene, make_pose, rotvec_to_matrix
from spidp.app.plots import DPI, PLANNED_HIGHLIGHT, before_after, plot_files, skill_colours
from spidp.app.viz import Z_UP_TO_Y_UP, obstacle_mesh, viz_html

pytestmark = pytest.mark.slow     # optimizations drawn as plots and 3D pages

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "peg_in_hole.spi"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

@pytest.fixture(scope="module")
def run():
    # the example as shipped: a planned MoveArm around the fixture to a joint target above the
    # hole, then the Approach to approach_pose (a free parameter), the search and the insertion
    job = load_job(EXAMPLE, JobOptions(config=ROOT / "examples" / "peg_in_hole.toml", iterations=2,
                                       write_program=False))
    result = optimize(job.world().shadow, job.free, job.world().start_q, job.weights, job.world().objectives,
                      OptimizerConfig(**job.optimizer))
    return job, result


def _read_png(path: Path) -> np.ndarray:
    import matplotlib.image
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    return matplotlib.image.imread(io.BytesIO(data), format="png")


def _has_colour(img: np.ndarray, hex_colour: str, tol: float = 0.06) -> int:
    rgb = np.array([int(hex_colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    return int((np.abs(img[..., :3] - rgb).max(-1) < tol).sum())


def test_write_plots_writes_two_valid_pngs(run, tmp_path):
    job, result = run
    out = tmp_path / "plots" / "nested"           # created on demand
    paths = commit({out / name: data for name, data in plot_files(job.job, job.world(), result).items()})
    assert [p.name for p in paths] == ["convergence.png", "tcp_path.png"]
    assert all(p.parent == out for p in paths)
    conv, tcp = (_read_png(p) for p in paths)
    assert conv.shape == (round(4.2 * DPI), round(11.0 * DPI), 4)
    assert tcp.shape == (round(5.6 * DPI), round(12.0 * DPI), 4)
    # the curves are drawn: the after bars/steps in their green, the MoveArm path in its skill colour,
    # the planned motions under their highlight
    assert _has_colour(conv, "#2a9d2a") > 500
    assert _has_colour(conv, "#9a9a9a") > 500
    names = [b.stmt.name for b in job.world().shadow.statements]
    assert _has_colour(tcp, skill_colours(names)["MoveArm"]) > 200
    alpha, rgb = PLANNED_HIGHLIGHT["alpha"], [int(PLANNED_HIGHLIGHT["color"][i:i + 2], 16) / 255 for i in (1, 3, 5)]
    blended = "#" + "".join(f"{round(255 * (1 - alpha * (1 - c))):02x}" for c in rgb)   # over white
    assert _has_colour(tcp, blended) > 200
    # atomic writes leave no temporary files, and a second run replaces the figures
    assert sorted(p.name for p in out.iterdir()) == ["convergence.png", "tcp_path.png"]
    assert commit({out / name: data for name, data in plot_files(job.job, job.world(), result).items()}) == paths
    assert sorted(p.name for p in out.iterdir()) == ["convergence.png", "tcp_path.png"]


def test_before_and_after_paths_follow_the_parameters(run):
    job, result = run
    (before, _), (after, traj) = before_after(job.world(), result)
    assert [s.name for s in before] == [b.stmt.name for b in job.world().shadow.statements]
    assert [s.planned for s in after] == [seg.plan is not None for seg in traj.segments]
    assert any(s.planned for s in after)
    start = job.world().shadow.ctx.robot.tcp_pose(job.world().start_q[None])[0, :3, 3].numpy()
    np.testing.assert_allclose(before[0].xyz[0], start, atol=1e-9)
    np.testing.assert_allclose(after[0].xyz[0], start, atol=1e-9)
    # the move to approach_pose ends on the pose given: the initial one before, the optimized one after
    i = next(k for k, b in enumerate(job.world().shadow.statements)
             if any(p.name == "approach_pose" for p in b.params.values()))
    # (a planned motion ends within a fraction of a millimetre of its goal)
    x0, x1 = (np.array(r["approach_pose"][:3]) for r in (result.initial, result.values))
    assert np.linalg.norm(x1 - x0) > 1e-3
    np.testing.assert_allclose(before[i].xyz[-1], x0, atol=5e-4)
    np.testing.assert_allclose(after[i].xyz[-1], x1, atol=5e-4)


def _page(path: Path):
    text = path.read_text(encoding="utf-8")
    data = json.loads(re.search(r'<script type="application/json" id="spidp-data">(.*?)</script>', text, re.S).group(1))
    glb = base64.b64decode(re.search(r'id="spidp-gltf">([A-Za-z0-9+/=]+)</script>', text).group(1))
    return text, data, glb


def _nodes(glb: bytes) -> dict[str, dict]:
    """glTF node name -> node, with its mesh's POSITION accessor (bounds) as "positions"."""
    doc = json.loads(glb[20:20 + int.from_bytes(glb[12:16], "little")])
    out = {}
    for n in doc["nodes"]:
        if "mesh" in n:
            n = {**n, "positions": doc["accessors"][doc["meshes"][n["mesh"]]["primitives"][0]["attributes"]["POSITION"]]}
        out[n["name"]] = n
    return out


def test_write_viz_of_the_peg_example_shows_the_scene_and_plays_the_contact_phases(run, tmp_path):
    job, _ = run
    path = tmp_path / "view.html"
    assert commit({path: viz_html(job.job, job.world(), job.source.text)}) == [path]
    text, data, glb = _page(path)
    nodes = _nodes(glb)
    for o in job.world().scene.obstacles:
        assert f'<span class="spidp-obstacle">{o.name}</span>' in text and o.name in nodes
    assert [o["name"] for o in data["obstacles"]] == [o.name for o in job.world().scene.obstacles]
    assert {"upper_arm_link", "forearm_link", "wrist_1_link", "tool", "peg"} <= set(nodes)
    # the geometry is in the base frame under a root that turns it y-up: the engine block's bounds
    block = obstacle_mesh(job.world().scene.obstacle("engine_block"))
    np.testing.assert_allclose(nodes["engine_block"]["positions"]["min"], block.bounds[0], atol=1e-5)
    np.testing.assert_allclose(nodes["engine_block"]["positions"]["max"], block.bounds[1], atol=1e-5)
    assert np.allclose(np.array(nodes["spidp_base"]["matrix"]).reshape(4, 4).T, Z_UP_TO_Y_UP)
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")           # any glTF reader opens it
    assert "engine_block" in scene.graph.nodes and "upper_arm_link" in scene.graph.nodes
    # the spiral search is a contact phase: not checked, but played (the arm moves during it)
    program = data["programs"][0]
    search = next(m for m in program["motions"] if m["statement"] == "SpiralSearch")
    assert search["min_clearance"] is None and search["mark"] is None
    assert "contact phase, not checked" in text
    t = np.frombuffer(base64.b64decode(program["t"]), dtype="<f4")
    q = np.frombuffer(base64.b64decode(program["q"]), dtype="<f4").reshape(len(t), -1)
    inside = (t > search["start"]) & (t < search["end"])
    assert inside.sum() > 100 and np.ptp(q[inside], axis=0).max() > 1e-3
    assert data["programs"][0]["holding"][0][:1] == [0.0]             # the peg is held from the start


def test_every_obstacle_kind_becomes_a_mesh_in_the_view(run, tmp_path):
    job, result = run
    block = job.world().scene.obstacle("engine_block")
    rot = rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    obstacles = [
        Obstacle("crate", "box", make_pose((0.5, 0.0, 0.1), rot), (0.2, 0.4, 0.2)),
        Obstacle("ball", "sphere", make_pose((0.0, 0.5, 0.3)), (0.05,), movable=True),
        Obstacle("post", "cylinder", make_pose((-0.4, 0.4, 0.25)), (0.03, 0.5)),
        Obstacle("floor", "plane", make_pose((0.0, 0.0, -0.06))),
        dataclasses.replace(block, name="block_copy"),
    ]
    meshes = {o.name: obstacle_mesh(o) for o in obstacles}
    np.testing.assert_allclose(meshes["crate"].bounds, [[0.3, -0.1, 0.0], [0.7, 0.1, 0.2]], atol=1e-9)
    np.testing.assert_allclose(meshes["ball"].bounds, [[-0.05, 0.45, 0.25], [0.05, 0.55, 0.35]], atol=1e-3)
    np.testing.assert_allclose(meshes["post"].bounds, [[-0.43, 0.37, 0.0], [-0.37, 0.43, 0.5]], atol=1e-9)
    assert meshes["floor"].bounds[1][2] == pytest.approx(-0.06)  # the top face is the plane
    assert meshes["block_copy"].volume == pytest.approx(block.mesh.to_trimesh().volume)
    world2 = dataclasses.replace(job.world(), scene=Scene("all_kinds", obstacles))
    path = tmp_path / "sub" / "kinds.html"
    commit({path: viz_html(job.job, world2, job.source.text)})
    text, data, glb = _page(path)
    nodes = _nodes(glb)
    for o in obstacles:
        assert f'<span class="spidp-obstacle">{o.name}</span> ({o.kind})' in text
        np.testing.assert_allclose(nodes[o.name]["positions"]["min"], meshes[o.name].bounds[0], atol=1e-5)
    assert {o["name"]: o["movable"] for o in data["obstacles"]}["ball"] is True


def test_skill_colours_are_stable_and_distinct():
    a = skill_colours(["movej", "movel", "movej", "Grasp"])
    assert list(a) == ["movej", "movel", "Grasp"]
    assert len(set(a.values())) == 3
    assert skill_colours(["movej", "movel", "Grasp"]) == a
    assert all(re.fullmatch(r"#[0-9a-f]{6}", c) for c in a.values())


def test_the_view_shows_the_tool(tmp_path):
    prog = tmp_path / "t.script"
    prog.write_text("def t():\n  set_tcp(p[0, 0, 0.15, 0, 0, 0])\n"
                    "  movej([0, -1.2, 0.6, -1.0, -1.5708, 0], a=1.4, v=1.05)\n"
                    "  movej([0.3, -1.1, 0.7, -1.1, -1.5708, 0.2], a=1.4, v=1.05)\nend\n")
    (tmp_path / "t.script.toml").write_text(f'[scene]\nfile = "{ROOT / "examples" / "scenes" / "table_cupboard.toml"}"\n'
                                            '[robot]\nstart = [0, -1.2, 0.6, -1.0, -1.5708, 0]\n'
                                            '[robot.tool]\npreset = "parallel_gripper"\n')
    job = load_job(prog, JobOptions(config=tmp_path / "t.script.toml", iterations=0, write_program=False))
    path = tmp_path / "v.html"
    commit({path: viz_html(job.job, job.world(), job.source.text)})
    text, data, glb = _page(path)
    tool = _nodes(glb)["tool"]
    assert data["tool"] == job.world().tool.describe() and job.world().tool.describe() in text
    # the tool's mesh is in the flange frame, its node on the flange at the start: the fingertips
    # are 0.15-0.20 m out
    flange = job.world().robot.tcp_pose(job.world().start_q) @ torch.linalg.inv(job.world().robot.tcp_offset)
    np.testing.assert_allclose(np.array(tool["matrix"]).reshape(4, 4).T, flange.numpy(), atol=1e-6)
    assert 0.15 < tool["positions"]["max"][2] < 0.20
