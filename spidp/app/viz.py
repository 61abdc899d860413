"""``--viz FILE.html``: a self-contained 3D view of an optimization, for any browser, offline.

The page shows the scene's obstacles, the robot's collision spheres at the start configuration
and at the end of the optimized cycle, and the TCP path before (grey) and after (green)
optimization. The geometry is a glTF binary (trimesh's exporter) embedded as base64 in
trimesh's three.js viewer page (``trimesh.viewer.scene_to_html``), which inlines three.js
itself: the file loads nothing from the network. A legend lists the obstacles and the colours,
and a ``<script type="application/json" id="spidp-data">`` block carries the obstacle names and
the TCP paths as numbers, for tools. See docs/report.md.

The base frame is z-up; glTF and the viewer are y-up, so everything is rotated by -90 degrees
about x when it is exported (base x stays x, base z becomes the viewer's up).
"""
from __future__ import annotations

import html
import json
import math
import re
from pathlib import Path

import numpy as np
import trimesh

from spidp.optimize.optimizer import OptimizationResult
from spidp.app.job import Job
from spidp.lang.source import encode_text

PATH_RADIUS = 0.003          # m, the tubes drawn for TCP paths
PLANE_HALF_EXTENT = 1.0      # m, an (unbounded) plane is drawn as a 2 x 2 m slab
PLANE_THICKNESS = 0.01       # m, below the plane (its solid side)

COLOURS = {  # RGBA 0..255
    "obstacle": (176, 164, 140, 200),
    "movable": (120, 150, 200, 210),
    "robot_start": (70, 110, 220, 150),
    "robot_end": (240, 140, 40, 190),
    "tcp_before": (140, 140, 140, 255),
    "tcp_after": (30, 170, 60, 255),
    "planned_after": (10, 120, 30, 255),
    "tool": (90, 90, 100, 230),
}

# z-up (robot base) -> y-up (glTF): (x, y, z) -> (x, z, -y)
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])


def _material(name: str, rgba) -> trimesh.visual.TextureVisuals:
    from trimesh.visual.material import PBRMaterial
    r, g, b, a = (c / 255.0 for c in rgba)
    mat = PBRMaterial(name=name, baseColorFactor=[r, g, b, a], metallicFactor=0.0, roughnessFactor=0.8,
                      alphaMode="BLEND" if a < 1.0 else "OPAQUE", doubleSided=True)
    return trimesh.visual.TextureVisuals(material=mat)


def _coloured(mesh: trimesh.Trimesh, name: str, rgba) -> trimesh.Trimesh:
    mesh.visual = _material(name, rgba)
    return mesh


def obstacle_mesh(obstacle) -> trimesh.Trimesh:
    """A triangle mesh of one obstacle in the base frame (``spidp.planner.scene.Obstacle``).
    A plane, which is unbounded, becomes a 2 x 2 m slab whose top face is the plane."""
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
        mesh = obstacle.mesh.copy()
    else:  # pragma: no cover - Obstacle validates its kind
        raise ValueError(f"obstacle {obstacle.name!r}: unknown kind {obstacle.kind!r}")
    mesh.apply_transform(pose)
    return mesh


def spheres_mesh(centers: np.ndarray, radii: np.ndarray) -> trimesh.Trimesh:
    """All collision spheres (S, 3), (S,) as one mesh."""
    unit = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    parts = []
    for c, r in zip(np.asarray(centers, dtype=np.float64), np.asarray(radii, dtype=np.float64).reshape(-1)):
        parts.append(trimesh.Trimesh(unit.vertices * float(r) + c, unit.faces, process=False))
    return trimesh.util.concatenate(parts)


def tube_mesh(points: np.ndarray, radius: float = PATH_RADIUS, sections: int = 8) -> trimesh.Trimesh | None:
    """A polyline (N, 3) as a chain of thin cylinders; None when it has no length."""
    pts = np.asarray(points, dtype=np.float64)
    parts = []
    for a, b in zip(pts[:-1], pts[1:]):
        if np.linalg.norm(b - a) < 1e-6:
            continue
        parts.append(trimesh.creation.cylinder(radius=radius, segment=np.stack([a, b]), sections=sections))
    for p in pts[[0, -1]] if len(pts) else []:
        parts.append(trimesh.creation.icosphere(subdivisions=1, radius=radius * 1.6).apply_translation(p))
    return trimesh.util.concatenate(parts) if parts else None


def _robot_spheres(job: Job, q: np.ndarray, attachment=None) -> tuple[np.ndarray, np.ndarray]:
    import torch
    robot = job.world().shadow.ctx.robot
    qt = torch.as_tensor(q, dtype=torch.float64, device=job.world().start_q.device)
    with torch.no_grad():
        centers, radii = robot.spheres(qt, attachment)
    return centers.detach().cpu().numpy(), radii.detach().cpu().numpy()


def _flange_pose(job: Job, q: np.ndarray) -> np.ndarray:
    import torch
    robot = job.world().robot
    with torch.no_grad():
        tcp = robot.tcp_pose(torch.as_tensor(q, dtype=torch.float64, device=job.world().start_q.device))
        return (tcp @ torch.linalg.inv(robot.tcp_offset.to(tcp))).detach().cpu().numpy()


def build_scene(job: Job, result: OptimizationResult) -> tuple[trimesh.Scene, dict]:
    """The trimesh scene (base frame, z-up) and the metadata shown in the legend."""
    from spidp.app.plots import before_after

    (seg_b, _), (seg_a, traj_a) = before_after(job, result)
    scene = trimesh.Scene()
    obstacles = []
    if job.world().scene is not None:
        for o in job.world().scene.obstacles:
            colour = COLOURS["movable"] if o.movable else COLOURS["obstacle"]
            scene.add_geometry(_coloured(obstacle_mesh(o), o.name, colour), geom_name=o.name, node_name=o.name)
            obstacles.append({"name": o.name, "kind": o.kind, "movable": bool(o.movable)})
    q_start = job.world().start_q.detach().cpu().numpy()
    scene.add_geometry(_coloured(spheres_mesh(*_robot_spheres(job, q_start)), "robot_start", COLOURS["robot_start"]),
                       geom_name="robot_start", node_name="robot_start")
    if traj_a.segments:
        end = traj_a.segments[-1].end
        q_end = end.q[0].detach().cpu().numpy()
        attachment = end.attachment
    else:
        q_end, attachment = q_start, None
    scene.add_geometry(_coloured(spheres_mesh(*_robot_spheres(job, q_end, attachment)), "robot_end",
                                 COLOURS["robot_end"]), geom_name="robot_end", node_name="robot_end")
    tool = job.world().tool
    if tool is not None:   # the tool's own shapes at both ends (its covering spheres are in the robot's)
        for key, q in (("tool_start", q_start), ("tool_end", q_end)):
            mesh = tool.mesh().copy()
            mesh.apply_transform(_flange_pose(job, q))
            scene.add_geometry(_coloured(mesh, key, COLOURS["tool"]), geom_name=key, node_name=key)
    paths = {}
    for key, segs in (("tcp_before", seg_b), ("tcp_after", seg_a)):
        pts = np.concatenate([s.xyz for s in segs]) if segs else np.zeros((0, 3))
        tube = tube_mesh(pts)
        if tube is not None:
            scene.add_geometry(_coloured(tube, key, COLOURS[key]), geom_name=key, node_name=key)
        paths[key] = {"points": np.round(pts, 6).tolist(),
                      "segments": [{"statement": s.name, "line": s.line, "planned": s.planned,
                                    "samples": len(s.xyz)} for s in segs]}
    for s in seg_a:  # planned motions of the result, a little thicker and darker
        if s.planned:
            tube = tube_mesh(s.xyz, radius=PATH_RADIUS * 1.6)
            if tube is not None:
                name = f"planned_{s.name}@{s.line}"
                scene.add_geometry(_coloured(tube, name, COLOURS["planned_after"]), geom_name=name, node_name=name)
    meta = {"program": job.program.source.name, "scene": getattr(job.world().scene, "name", None),
            "robot": job.world().robot.name, "tool": tool.describe() if tool is not None else None,
            "obstacles": obstacles, "paths": paths,
            "start_q": np.round(q_start, 6).tolist(), "end_q": np.round(q_end, 6).tolist(),
            "objective": {"before": result.objective_before, "after": result.objective_after},
            "cycle_time_s": {"before": result.cycle_time_before, "after": result.cycle_time_after}}
    return scene, meta


def _swatch(rgba) -> str:
    r, g, b, a = rgba
    return f'<span style="display:inline-block;width:12px;height:12px;margin-right:5px;' \
           f'background:rgba({r},{g},{b},{a / 255:.2f});border:1px solid #555"></span>'


def _legend(meta: dict) -> str:
    e = html.escape
    rows = [f"<b>spidp</b> {e(Path(meta['program']).name)}"]
    if meta["scene"]:
        rows.append(f"scene: {e(str(meta['scene']))}")
    rows.append(f"robot: {e(str(meta['robot']))}" + (f", tool: {e(meta['tool'])}" if meta["tool"] else ""))
    rows.append(f"cycle time: {meta['cycle_time_s']['before']:.3f} s &rarr; {meta['cycle_time_s']['after']:.3f} s")
    rows.append(f"{_swatch(COLOURS['tcp_before'])}TCP path before")
    rows.append(f"{_swatch(COLOURS['tcp_after'])}TCP path after")
    if any(s["planned"] for s in meta["paths"]["tcp_after"]["segments"]):
        rows.append(f"{_swatch(COLOURS['planned_after'])}planned motions (after)")
    rows.append(f"{_swatch(COLOURS['robot_start'])}robot at start (collision spheres)")
    rows.append(f"{_swatch(COLOURS['robot_end'])}robot at end")
    if meta["tool"]:
        rows.append(f"{_swatch(COLOURS['tool'])}tool (its exact shapes) at start and end")
    for o in meta["obstacles"]:
        colour = COLOURS["movable"] if o["movable"] else COLOURS["obstacle"]
        rows.append(f'{_swatch(colour)}<span class="spidp-obstacle">{e(o["name"])}</span> ({e(o["kind"])})')
    rows.append('<span style="color:#666">drag: rotate, right-drag: pan, wheel: zoom</span>')
    body = "<br>".join(rows)
    return ('<div id="spidp-legend" style="position:fixed;top:8px;left:8px;z-index:10;background:rgba(255,255,255,0.88);'
            'font:12px sans-serif;padding:8px 10px;border:1px solid #bbb;border-radius:4px;max-height:90vh;'
            f'overflow:auto">{body}</div>')


def _json_script(meta: dict) -> str:
    text = json.dumps(meta, separators=(",", ":")).replace("</", "<\\/")
    return f'<script type="application/json" id="spidp-data">{text}</script>'


def scene_html(scene: trimesh.Scene, meta: dict) -> str:
    """The viewer page: trimesh's three.js template with the scene, the legend and the data."""
    from trimesh.viewer.notebook import scene_to_html

    export = trimesh.Scene()
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name].copy()
        geom.apply_transform(Z_UP_TO_Y_UP @ transform)     # baked: the glTF holds viewer-frame vertices
        export.add_geometry(geom, geom_name=geom_name, node_name=node)
    # Look at the scene from the front-right, somewhat from above (viewer frame is y-up).
    export.set_camera(angles=(-math.radians(25), math.radians(35), 0.0))
    page = scene_to_html(export)
    title = html.escape(f"spidp: {Path(meta['program']).name}")
    page = re.sub(r"<title>.*?</title>", lambda _m: f"<title>{title}</title>", page, count=1, flags=re.S)
    insert = _legend(meta) + _json_script(meta)
    marker = '<div id="container"></div>'
    if marker in page:
        page = page.replace(marker, marker + insert, 1)
    else:  # another trimesh template: put it right after <body>
        page = re.sub(r"<body[^>]*>", lambda m: m.group(0) + insert, page, count=1)
    return page


def viz_html(job: Job, result: OptimizationResult) -> bytes:
    """The HTML view of ``job``/``result`` (UTF-8), written by the job's result with its other outputs."""
    scene, meta = build_scene(job, result)
    return encode_text(scene_html(scene, meta))
