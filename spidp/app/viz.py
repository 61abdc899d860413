"""``--viz FILE.html``: the robot's motion in 3D, one self-contained page for any browser, offline.

The page plays the output program as the controller runs it (``spidp.app.viz_cycle``: every
8 ms control sample of one cycle, the output check's least clearance per motion) on the arm's
links (UR's collision meshes, ``spidp.planner.meshes``), the tool, the held object and the
scene, with the program before optimization as a translucent ghost. It carries:

- the geometry as a glTF binary (``spidp.app.viz_gltf``, base64 in ``#spidp-gltf``): one mesh per
  link, tool, object and obstacle, nodes named after them (``upper_arm_link``, ``tool``, ``cup``,
  ``cupboard_left``; the ghost's nodes ``input:upper_arm_link``, sharing the meshes) under a
  root node that turns the base frame (z up) into glTF's y up;
- the animation as numbers (``#spidp-data``, JSON): per program the sample times and joint values
  (float32, base64), the statements, what is held when, the TCP offsets and each motion's
  verdict and least-clearance mark; the kinematic chain to place the links from the joints;
- its own WebGL renderer and controls (``viz_page.js``): play/pause, a time slider with the
  current statement, the clearance list (a click jumps there), a legend that folds away, a grid
  and axes, the camera framed on the cell (drag: turn, right-drag: pan, wheel: zoom).

``page.html#t=2.5`` opens at 2.5 s, paused; ``&before=0`` hides the ghost, ``&legend=0`` folds the
panels, ``&play=1`` plays. After each frame the page writes its camera (``#spidp-view``: view
size and the row-major view-projection matrix) for tools and the browser test.
"""
from __future__ import annotations

import base64
import html
import json
import math
import re
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from spidp.app.job import Job
from spidp.app.viz_cycle import Cycle, Motion, cycle, held_object
from spidp.app.viz_gltf import Mesh, Node, glb
from spidp.app.world import World
from spidp.lang.source import encode_text
from spidp.planner.meshes import MESH_LINKS, link_meshes
from spidp.plugins.manager import frontend_for
from spidp.skills.gripper import OBJECTS

if TYPE_CHECKING:   # the type only: trimesh is imported where the view's meshes are made (off --viz-less runs)
    import trimesh

PLANE_HALF_EXTENT = 1.0      # m, an (unbounded) plane is drawn as a 2 x 2 m slab
PLANE_THICKNESS = 0.01       # m, below the plane (its solid side)
GHOST_PREFIX = "input:"      # node names of the program before optimization
FRAME_MARGIN = 0.1           # m around each link origin the camera must show (the link's body)
FLOOR = 0.5                  # m: the camera shows at least this square of the base plane about the base
FRAME_SAMPLES = 200          # configurations per cycle the framing looks at

COLOURS = {  # RGBA 0..255
    "arm": (72, 110, 196, 255),
    "ghost": (240, 130, 30, 100),
    "tool": (70, 72, 82, 255),
    "object": (40, 165, 90, 255),
    "obstacle": (190, 178, 155, 235),
    "movable": (150, 120, 190, 235),
    "tcp_after": (30, 150, 60, 255),
    "tcp_before": (235, 130, 30, 255),
    "mark_after": (220, 30, 30, 255),
    "mark_before": (190, 80, 0, 255),
    "background": (244, 246, 250, 255),
}

# z-up (robot base) -> y-up (glTF): (x, y, z) -> (x, z, -y)
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])


def obstacle_mesh(obstacle) -> trimesh.Trimesh:
    """A triangle mesh of one obstacle in the base frame (``spidp.planner.scene.Obstacle``).
    A plane, which is unbounded, becomes a 2 x 2 m slab whose top face is the plane."""
    import trimesh   # its primitive meshes: only a view needs them (run.py imports this module always)
    pose = obstacle.pose_np
    if obstacle.kind == "box":
        mesh = trimesh.creation.box(extents=obstacle.size)
    elif obstacle.kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=obstacle.size[0])
    elif obstacle.kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=obstacle.size[0], height=obstacle.size[1], sections=48)
    elif obstacle.kind == "plane":
        mesh = trimesh.creation.box(extents=(2 * PLANE_HALF_EXTENT, 2 * PLANE_HALF_EXTENT, PLANE_THICKNESS))
        mesh.apply_translation((0.0, 0.0, -PLANE_THICKNESS / 2))
    elif obstacle.kind == "mesh":
        if obstacle.mesh is None:
            raise ValueError(f"obstacle {obstacle.name!r} has no mesh loaded")
        mesh = obstacle.mesh.to_trimesh()
    else:  # pragma: no cover - Obstacle validates its kind
        raise ValueError(f"obstacle {obstacle.name!r}: unknown kind {obstacle.kind!r}")
    mesh.apply_transform(pose)
    return mesh


def object_mesh(name: str) -> trimesh.Trimesh:
    """The held object ``name`` in the TCP frame, as the output check models it: the union of
    its covering spheres (``spidp.skills.gripper.OBJECTS``)."""
    import trimesh   # its primitive meshes: only a view needs them (run.py imports this module always)
    attachment = held_object(name)
    unit = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    parts = [trimesh.Trimesh(unit.vertices * float(r) + c, unit.faces, process=False)
             for c, r in zip(attachment.centers.numpy(), attachment.radii.numpy())]
    return trimesh.util.concatenate(parts)


def chain(robot) -> dict:
    """The kinematic chain as the page computes it, from ``robot.fk`` alone: link k's frame is
    ``F[k-1] @ pre[k] @ Rot(axis[k], q[k])`` (F[-1] = base), the flange ``F[dof-1] @ flange``
    (all row-major 4x4)."""
    dof = robot.dof
    zero = torch.zeros(dof, dtype=torch.float64)
    with torch.no_grad():
        frames = robot.fk(zero).numpy()
        pre, axes, prev = [], [], np.eye(4)
        for j in range(dof):
            pre.append(np.linalg.inv(prev) @ frames[j])
            turned = zero.clone()
            turned[j] = 1.0
            rot = (np.linalg.inv(frames[j]) @ robot.fk(turned)[j].numpy())[:3, :3]
            axes.append(np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]]) / (2 * math.sin(1.0)))
            prev = frames[j]
    flange = np.linalg.inv(frames[dof - 1]) @ frames[dof] @ np.linalg.inv(robot.tcp_offset.detach().cpu().double().numpy())
    return {"links": list(MESH_LINKS), "pre": [_rows(m) for m in pre], "axes": [_rounded(a) for a in axes],
            "flange": _rows(flange)}


def _rows(m: np.ndarray) -> list[float]:
    return _rounded(np.asarray(m).reshape(-1))


def _rounded(v, digits: int = 9) -> list[float]:
    return [round(float(x), digits) for x in np.asarray(v).reshape(-1)]


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f4").tobytes()).decode("ascii")


def _rgba(key: str) -> tuple[float, ...]:
    return tuple(c / 255.0 for c in COLOURS[key])


def _css(key: str) -> str:
    r, g, b, a = COLOURS[key]
    return f"rgba({r},{g},{b},{max(a, 140) / 255:.2f})"


# ------------------------------------------------------------------------------------ data
def _mark(m: Motion) -> dict | None:
    if m.mark is None:
        return None
    k = m.mark
    return {"t": round(k.time_s, 4), "clearance": round(k.clearance, 6), "link": k.link, "obstacle": k.obstacle,
            "robot": _rounded(k.robot_point, 6), "obstacle_point": _rounded(k.obstacle_point, 6)}


def _clearance(value: float | None) -> float | str | None:
    if value is None:
        return None
    return "inf" if math.isinf(value) else round(float(value), 6)


def program_data(key: str, title: str, c: Cycle, nodes: dict[str, str]) -> dict:
    """One program's animation for the page (``key`` "output" or "input")."""
    return {"key": key, "title": title, "duration": round(c.duration, 6), "dof": int(c.q.shape[1]),
            "t": _b64(c.times), "q": _b64(c.q), "nodes": nodes,
            "statements": [[round(s.start, 4), round(s.end, 4), s.label, s.line] for s in c.statements],
            "holding": [[round(a, 4), round(b, 4), name] for a, b, name in c.holding],
            "tcp": [[round(t, 4), _rows(m)] for t, m in c.tcp],
            "motions": [{"label": m.label, "statement": m.statement, "line": m.line, "kind": m.kind,
                         "start": round(m.start, 4), "end": round(m.end, 4),
                         "min_clearance": _clearance(m.min_clearance), "mark": _mark(m)} for m in c.motions]}


def _frame(world: World, cycles: list[Cycle], robot) -> dict:
    """Where the camera looks: the points it must show (the corners of the bounded obstacles,
    the link origins and TCP along the cycles with a margin for the links' bodies, a square of
    the base plane), their bounds, and a side to look from (away from the obstacles, turned a
    little, so the arm is in front of them)."""
    import trimesh   # box corners and the convex hull: only a view needs them
    scene = world.scene
    obstacles = [o for o in scene.obstacles if o.kind != "plane"] if scene is not None else []
    corners = [trimesh.bounds.corners(obstacle_mesh(o).bounds) for o in obstacles]
    with torch.no_grad():
        arm = [robot.fk(torch.as_tensor(c.q[:: max(1, len(c.q) // FRAME_SAMPLES)], dtype=torch.float64))
               [:, :, :3, 3].numpy().reshape(-1, 3) for c in cycles]
    arm_points = np.concatenate(arm)
    arm_points = np.concatenate([arm_points + d for d in np.concatenate([np.eye(3), -np.eye(3)]) * FRAME_MARGIN])
    floor = np.array([[x, y, 0.0] for x in (-FLOOR, FLOOR) for y in (-FLOOR, FLOOR)])
    points = np.concatenate(corners + [arm_points, floor])
    lo, hi = points.min(0), points.max(0)
    centres = np.array([o.pose_np[:3, 3] for o in obstacles]) if obstacles else np.zeros((0, 3))
    away = -centres[:, :2].mean(0) if len(centres) else np.array([1.0, -1.0])
    azimuth = math.atan2(away[1], away[0]) if np.linalg.norm(away) > 1e-6 else -math.pi / 4
    hull = trimesh.PointCloud(points).convex_hull.vertices if len(points) >= 4 else points
    return {"centre": _rounded((lo + hi) / 2, 4), "lo": _rounded(lo, 4), "hi": _rounded(hi, 4),
            "points": _rounded(np.asarray(hull), 4), "azimuth": round(azimuth + math.radians(35), 4),
            "elevation": round(math.radians(38), 4)}


def _open_time(job: Job, c: Cycle) -> float:
    """Where the page opens: at t = 0 for a start the config gives; without one the cycle starts
    at spidp's default configuration, so the page opens where the program's first motion puts
    the arm (the program's own start)."""
    if job.start is not None or not c.motions:
        return 0.0
    return c.motions[0].end


# ------------------------------------------------------------------------------------ geometry
def geometry(world: World, cycles: dict[str, Cycle], robot) -> tuple[bytes, dict[str, dict[str, str]], list[dict]]:
    """The glTF binary, each program's node names (link/tool/object -> node) and the obstacles."""
    meshes: list[Mesh] = []
    nodes: list[Node] = [Node("spidp_base", matrix=Z_UP_TO_Y_UP)]

    def add_mesh(name: str, mesh: trimesh.Trimesh, colour: str) -> int:
        meshes.append(Mesh(name, np.asarray(mesh.vertices), np.asarray(mesh.faces), _rgba(colour)))
        return len(meshes) - 1

    def add_node(name: str, parent: int, mesh: int | None = None, matrix=None) -> int:
        nodes.append(Node(name, mesh, matrix))
        nodes[parent].children.append(len(nodes) - 1)
        return len(nodes) - 1

    obstacles = []
    scene = world.scene
    for o in scene.obstacles if scene is not None else []:
        add_node(o.name, 0, add_mesh(o.name, obstacle_mesh(o), "movable" if o.movable else "obstacle"))
        obstacles.append({"name": o.name, "kind": o.kind, "movable": bool(o.movable)})
    parts = {link: add_mesh(link, mesh, "arm") for link, mesh in link_meshes(robot.name).items()}
    tool = world.tool
    if tool is not None:
        parts["tool"] = add_mesh("tool", tool.mesh(), "tool")
    for name in sorted(set().union(*(c.objects() for c in cycles.values()))):
        parts[name] = add_mesh(name, object_mesh(name), "object")
    with torch.no_grad():
        rest = robot.fk(world.start_q.detach().cpu().double()).numpy()
    flange = rest[-1] @ np.linalg.inv(robot.tcp_offset.detach().cpu().double().numpy())
    rest_pose = {"base_link": np.eye(4), "tool": flange,
                 **{link: rest[k] for k, link in enumerate(MESH_LINKS[1:])}}
    names: dict[str, dict[str, str]] = {}
    for key in cycles:
        group = add_node("output_program" if key == "output" else "input_program", 0)
        prefix = "" if key == "output" else GHOST_PREFIX
        names[key] = {}
        for part, mesh in parts.items():
            if part in OBJECTS and part not in cycles[key].objects():
                continue
            add_node(prefix + part, group, mesh, rest_pose.get(part, rest[-1]))
            names[key][part] = prefix + part
    return glb(meshes, nodes, [0]), names, obstacles


# ------------------------------------------------------------------------------------ page
def _legend(meta: dict, obstacles: list[dict], ghost: bool) -> str:
    e = html.escape

    def swatch(key: str) -> str:
        return f'<span class="spidp-swatch" style="background:{_css(key)}"></span>'

    rows = [f"robot: {e(meta['robot'])}" + (f", tool: {e(meta['tool'])}" if meta["tool"] else "")]
    if meta["scene"]:
        rows.append(f"scene: {e(str(meta['scene']))}")
    rows.append(f"cycle (controller): {meta['cycle_s']['output']:.3f} s" +
                (f", before optimization {meta['cycle_s']['input']:.3f} s" if ghost else ", program unchanged"))
    rows.append(e(meta["start_note"]))
    rows.append(f"{swatch('arm')}arm (UR's collision meshes), {swatch('tool')}tool, {swatch('object')}held object")
    if ghost:
        rows.append(f"{swatch('ghost')}before optimization (ghost)")
    rows.append(f"{swatch('tcp_after')}TCP path" + (f", {swatch('tcp_before')}before" if ghost else ""))
    rows.append(f"{swatch('mark_after')}least clearance of each motion" +
                (f", {swatch('mark_before')}before" if ghost else ""))
    if obstacles:
        items = "".join(f'<li>{swatch("movable" if o["movable"] else "obstacle")}<span class="spidp-obstacle">'
                        f'{e(o["name"])}</span> ({e(o["kind"])})</li>' for o in obstacles)
        rows.append(f"<details><summary>{len(obstacles)} obstacle{'s' if len(obstacles) != 1 else ''}</summary>"
                    f"<ul>{items}</ul></details>")
    rows.append('<span class="spidp-help">drag: turn, right-drag: pan, wheel: zoom, double-click: frame; '
                'space: play/pause</span>')
    body = "".join(f"<div>{r}</div>" for r in rows)
    return (f'<details id="spidp-legend" class="spidp-panel" open><summary><b>spidp</b> '
            f'{e(Path(meta["program"]).name)}</summary>{body}</details>')


def _clearance_text(m: dict) -> tuple[str, str]:
    """(text, css class) of a motion's least clearance."""
    c = m["min_clearance"]
    if c is None:
        return ("contact phase, not checked" if m["kind"] == "contact" else "not checked"), "spidp-unchecked"
    if c == "inf":
        return "no obstacles", ""
    return (f"{c * 1000:.1f} mm" if c > 0 else f"collides ({-c * 1000:.1f} mm inside)"), \
        ("spidp-collides" if c <= 0 else "spidp-close" if c < 0.01 else "")


def _clearance_rows(program: dict) -> str:
    e = html.escape
    rows = []
    for i, m in enumerate(program["motions"]):
        text, cls = _clearance_text(m)
        where = f'{e(m["mark"]["link"])} &ndash; {e(m["mark"]["obstacle"])} at {m["mark"]["t"]:.2f} s' \
            if m["mark"] else ""
        seek = m["mark"]["t"] if m["mark"] else m["start"]
        rows.append(f'<tr class="spidp-motion" data-program="{program["key"]}" data-index="{i}" data-t="{seek}">'
                    f'<td>{e(m["label"])}</td><td>{m["line"]}</td><td class="{cls}">{e(text)}</td>'
                    f'<td>{where}</td></tr>')
    return "".join(rows)


def _clearances(programs: list[dict]) -> str:
    head = "<tr><th>motion</th><th>line</th><th>least clearance</th><th>where</th></tr>"
    body = f'<table><tbody>{head}{_clearance_rows(programs[0])}</tbody></table>'
    if len(programs) > 1:
        body += (f'<details><summary>before optimization</summary><table><tbody>{head}'
                 f'{_clearance_rows(programs[1])}</tbody></table></details>')
    return (f'<details id="spidp-clearances" class="spidp-panel" open><summary>least clearance per motion'
            f'</summary>{body}</details>')


def _template(name: str) -> str:
    return (resources.files("spidp.app") / name).read_text(encoding="utf-8")


def _fill(template: str, values: dict[str, str]) -> str:
    """Every ``@NAME@`` of the template replaced in one pass (a value's own text is not scanned)."""
    return re.sub(r"@([A-Z]+)@", lambda m: values[m.group(1)] if m.group(1) in values else m.group(0), template)


def page(meta: dict, gltf: bytes, legend: str, clearances: str) -> str:
    """The HTML page: the template, its style and script, the panels, the data and the glTF."""
    data = json.dumps(meta, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    return _fill(_template("viz_page.html"), {
        "TITLE": html.escape(f"spidp: {Path(meta['program']).name}"), "LEGEND": legend,
        "CLEARANCES": clearances, "DATA": data, "GLTF": base64.b64encode(gltf).decode("ascii"),
        "SCRIPT": _template("viz_page.js").replace("</", "<\\/"), "DURATION": f"{meta['duration']:.3f}",
        "OPEN": f"{meta['open_t']:.3f}"})


def viz_html(job: Job, world: World, text: str, motions: list | None = None) -> bytes:
    """The 3D view (UTF-8 HTML) of ``job``'s output program ``text`` and its input. ``motions``:
    the output check's ``MotionCheck`` list of ``text`` (computed here when None)."""
    robot = world.robot.to(device="cpu", dtype=torch.float64)
    changed = text != job.source.text
    output_program = frontend_for(job.path, job.options.frontend).parse(text, str(job.path)) if changed \
        else job.program
    cycles = {"output": cycle(job, world, output_program, motions if world.scene is not None else None)}
    if changed:
        cycles["input"] = cycle(job, world, job.program)
    gltf, nodes, obstacles = geometry(world, cycles, robot)
    titles = {"output": "output" if changed else "program (unchanged)", "input": "before optimization"}
    programs = [program_data(key, titles[key], c, nodes[key]) for key, c in cycles.items()]
    out = cycles["output"]
    start_note = ("start: [robot] start of the config" if job.start is not None else
                  "start: spidp's default configuration (no [robot] start); the page opens where the "
                  "program's first motion puts the arm")
    meta = {"program": str(job.source.name), "robot": robot.name,
            "scene": getattr(world.scene, "name", None),
            "tool": world.tool.describe() if world.tool is not None else None,
            "start_q": _rounded(world.start_q.detach().cpu(), 6), "start_given": job.start is not None,
            "start_note": start_note, "open_t": round(_open_time(job, out), 4),
            "duration": round(max(c.duration for c in cycles.values()), 6),
            "cycle_s": {k: round(c.duration, 6) for k, c in cycles.items()},
            "chain": chain(robot), "frame": _frame(world, list(cycles.values()), robot),
            "grid": {"step": 0.1, "major": 0.5},
            "colours": {k: list(v) for k, v in COLOURS.items()},
            "obstacles": obstacles, "programs": programs}
    legend = _legend(meta, obstacles, changed)
    return encode_text(page(meta, gltf, legend, _clearances(programs)))
