"""--viz FILE.html (spidp.app.viz): the page's content (offline, glTF nodes named after the links,
the cycle as the output check runs it, the clearance marks) and, in a real headless Chromium,
what it draws: the arm's pixels are where its links are, and two slider positions differ there."""
from __future__ import annotations

import base64
import dataclasses
import io
import json
import math
import os
import re
import select
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from spidp.app.api import load_job

from spidp.app.job import JobOptions
from spidp.app.outputs import commit
from spidp.app.viz import COLOURS, GHOST_PREFIX, Z_UP_TO_Y_UP, _open_time, viz_html
from spidp.app.viz_cycle import DT
from spidp.planner.checker import obstacle_distance
from spidp.planner.meshes import MESH_LINKS, link_meshes

ROOT = Path(__file__).resolve().parents[1]
PROGRAM = """def t():
  set_tcp(p[0, 0, 0.15, 0, 0, 0])
  movej([0, -1.2, 0.6, -1.0, -1.5708, 0], a=1.4, v=1.05)
  movej([0.5, -1.1, 0.8, -1.2, -1.5708, 0.5], a=1.4, v=0.6)
  set_standard_digital_out(0, True)
  sleep(0.2)
  movej([-0.5, -1.3, 1.0, -1.3, -1.5708, -0.5], a=1.4, v=1.05)
end
"""
CONFIG = f"""[scene]
file = "{ROOT / 'examples' / 'scenes' / 'table_cupboard.toml'}"
[robot]
model = "ur5e"
start = [0, -1.2, 0.6, -1.0, -1.5708, 0]
[robot.tool]
preset = "parallel_gripper"
[task]
object = "cup"
[[skills.map.set_standard_digital_out]]
skill = "Grasp"
when = {{ n = 0, b = true }}
fixed = {{ width = 0.08 }}
[params."movej[2].v"]
lower = 0.3
upper = 3.0
[optimizer]
iterations = 1
"""


@pytest.fixture(scope="module")
def view(tmp_path_factory):
    """A UR5e with a gripper picks up a cup between two joint moves in the table-and-cupboard
    cell; one iteration speeds up movej[2], so the page has an output and a ghost."""
    tmp = tmp_path_factory.mktemp("viz")
    (tmp / "t.script").write_text(PROGRAM)
    (tmp / "t.script.toml").write_text(CONFIG)
    job = load_job(tmp / "t.script", JobOptions(config=tmp / "t.script.toml", write_program=False,
                                                viz=tmp / "view.html"))
    result = job.optimize()
    assert result.changed
    path = tmp / "view.html"
    assert commit({path: result.extra_files[path]}) == [path]
    return job, result, path


def _parts(path: Path) -> tuple[str, dict, bytes]:
    text = path.read_text(encoding="utf-8")
    data = json.loads(re.search(r'<script type="application/json" id="spidp-data">(.*?)</script>', text, re.S).group(1))
    gltf = base64.b64decode(re.search(r'<script type="application/octet-stream" id="spidp-gltf">(.*?)</script>',
                                      text, re.S).group(1))
    return text, data, gltf


def _gltf_json(blob: bytes) -> dict:
    magic, version, total = struct.unpack_from("<III", blob)
    assert (magic, version, total) == (0x46546C67, 2, len(blob))
    length, kind = struct.unpack_from("<II", blob, 12)
    assert kind == 0x4E4F534A
    return json.loads(blob[20:20 + length])


def _samples(program: dict) -> tuple[np.ndarray, np.ndarray]:
    t = np.frombuffer(base64.b64decode(program["t"]), dtype="<f4")
    q = np.frombuffer(base64.b64decode(program["q"]), dtype="<f4").reshape(len(t), program["dof"])
    return t.astype(np.float64), q.astype(np.float64)


def test_the_page_is_one_offline_file_with_controls(view):
    _, _, path = view
    text, data, _ = _parts(path)
    assert text.lstrip().lower().startswith("<!doctype html>")
    assert "http://" not in text and "https://" not in text        # nothing is fetched
    assert not re.search(r"<script[^>]+src=", text) and not re.search(r"<link[^>]+href=", text)
    slider = re.search(r'<input id="spidp-slider" type="range" min="0" max="([0-9.]+)"', text)
    assert slider and float(slider.group(1)) == pytest.approx(data["duration"], abs=1e-3)
    for element in ('id="spidp-play"', 'id="spidp-time"', 'id="spidp-statement"', 'id="spidp-show-before"',
                    '<details id="spidp-legend"', '<details id="spidp-clearances"'):
        assert element in text
    assert path.stat().st_size < 1_000_000      # one mesh per part, joints per frame: no geometry per frame


def test_gltf_nodes_are_the_links_tool_object_and_obstacles_sharing_meshes(view):
    job, _, path = view
    _, data, blob = _parts(path)
    doc = _gltf_json(blob)
    nodes = {n["name"]: n for n in doc["nodes"]}
    for link in MESH_LINKS + ("tool", "cup"):
        assert link in nodes and GHOST_PREFIX + link in nodes
        assert nodes[link]["mesh"] == nodes[GHOST_PREFIX + link]["mesh"]      # the ghost reuses the mesh
    for o in job.world().scene.obstacles:
        assert o.name in nodes
    assert len(doc["meshes"]) == len(MESH_LINKS) + 2 + len(job.world().scene.obstacles)
    root = doc["nodes"][doc["scenes"][0]["nodes"][0]]
    assert np.allclose(np.array(root["matrix"]).reshape(4, 4).T, Z_UP_TO_Y_UP)   # glTF is y-up
    # each link mesh is UR's mesh in its link frame (vertex count and bounds as shipped)
    meshes = link_meshes("ur5e")
    for link in ("upper_arm_link", "forearm_link", "wrist_1_link"):
        acc = doc["accessors"][doc["meshes"][nodes[link]["mesh"]]["primitives"][0]["attributes"]["POSITION"]]
        assert acc["count"] == len(meshes[link].vertices)
        np.testing.assert_allclose(acc["min"], meshes[link].bounds[0], atol=1e-6)
        np.testing.assert_allclose(acc["max"], meshes[link].bounds[1], atol=1e-6)
    assert data["programs"][0]["nodes"]["upper_arm_link"] == "upper_arm_link"


def test_the_chain_places_the_links_as_the_robot_does(view):
    job, _, path = view
    _, data, _ = _parts(path)
    c = data["chain"]
    pre = [np.array(m).reshape(4, 4) for m in c["pre"]]
    flange = np.array(c["flange"]).reshape(4, 4)
    robot = job.world().robot
    q = (torch.rand(4, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 2 - 1) * math.pi
    frames = robot.fk(q).numpy()
    for n in range(len(q)):
        f = np.eye(4)
        for j, (p, axis) in enumerate(zip(pre, c["axes"])):
            k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            rot = np.eye(4)
            rot[:3, :3] = np.eye(3) + math.sin(q[n, j]) * k + (1 - math.cos(q[n, j])) * k @ k
            f = f @ p @ rot
            np.testing.assert_allclose(f, frames[n, j], atol=1e-7)
        tcp = f @ flange @ robot.tcp_offset.numpy()
        np.testing.assert_allclose(tcp, frames[n, -1], atol=1e-7)


def test_the_animation_is_the_checked_output_and_the_input_beside_it(view):
    job, result, path = view
    _, data, _ = _parts(path)
    output, before = data["programs"]
    assert (output["key"], before["key"]) == ("output", "input")
    t, q = _samples(output)
    assert t[0] == 0 and np.allclose(np.diff(t), DT, atol=1e-5)                # the whole cycle, 8 ms
    np.testing.assert_allclose(q[0], job.world().start_q.numpy(), atol=1e-6)
    assert output["duration"] == pytest.approx(t[-1], abs=1e-5)
    played = [m for m in result.motions if m.first_run]           # the check's rows of the run the page plays
    assert [m["label"] for m in output["motions"]] == [m.label for m in played]
    for m in played:                # every checked path is what the page plays, row for row
        i = int(round(m.start / DT))
        np.testing.assert_allclose(q[i:i + len(m.q)], m.q, atol=2e-6)
    # the gripper closes at set_standard_digital_out (mapped to Grasp): the cup is held from then on
    grasp = next(s for s in output["statements"] if s[2].startswith("set_standard_digital_out"))
    assert output["holding"] == [[grasp[1], pytest.approx(output["duration"], abs=1e-3), "cup"]]
    assert [s[2] for s in output["statements"]][-3:] == ["set_standard_digital_out[1]", "sleep[1]", "movej[3]"]
    # the input runs movej[2] at its own speed: a longer cycle
    assert before["duration"] > output["duration"] + 0.05
    assert data["open_t"] == 0.0                                  # [robot] start is given


def test_each_motion_s_least_clearance_is_marked_and_listed(view):
    job, result, path = view
    text, data, _ = _parts(path)
    scene = job.world().scene
    for m, row in zip(result.motions, data["programs"][0]["motions"]):
        assert row["min_clearance"] == pytest.approx(m.min_clearance, abs=1e-6)
        mark = row["mark"]
        at = m.certificate.at
        assert (mark["link"], mark["obstacle"], mark["t"]) == (at.link, at.obstacle, pytest.approx(at.time_s, abs=1e-4))
        robot_point, obstacle_point = np.array(mark["robot"]), np.array(mark["obstacle_point"])
        assert abs(np.linalg.norm(robot_point - obstacle_point) - at.distance) < 2e-3
        assert abs(float(obstacle_distance(scene.obstacle(at.obstacle), obstacle_point[None])[0])) < 1e-3
        assert f"<td>{m.label}</td><td>{m.line}</td><td class=\"\">{m.min_clearance * 1000:.1f} mm</td>" in text


def test_without_a_start_the_page_opens_at_the_program_s_own_start(view):
    job, _, _ = view
    from spidp.app.viz_cycle import cycle

    c = cycle(job.job, job.world(), job.program)
    assert _open_time(job, c) == 0.0
    assert _open_time(dataclasses.replace(job.job, start=None), c) == pytest.approx(c.motions[0].end)


def test_an_unchanged_program_has_no_ghost(view):
    job, _, _ = view
    text = viz_html(job.job, job.world(), job.source.text).decode("utf-8")
    data = json.loads(re.search(r'id="spidp-data">(.*?)</script>', text, re.S).group(1))
    assert [p["key"] for p in data["programs"]] == ["output"]
    assert "input:upper_arm_link" not in text and "program unchanged" in text


# ------------------------------------------------------------------------------ headless browser
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--remote-debugging-pipe")
WIDTH, HEIGHT = 960, 640
# the child puts the pipe ends on fds 3 and 4 (by way of free high numbers), then becomes the browser
TRAMPOLINE = ("import fcntl, os, sys; a, b = (fcntl.fcntl(int(fd), fcntl.F_DUPFD, 10) for fd in sys.argv[1:3]); "
              "os.dup2(a, 3); os.dup2(b, 4); os.execv(sys.argv[3], sys.argv[3:])")


class Chromium:
    """Headless Chromium driven over the DevTools protocol on its pipe (fds 3 and 4: JSON
    messages ended by NUL), one page attached as a flat session."""

    def __init__(self, exe: str, profile: Path) -> None:
        to_child, self._write = os.pipe()
        self._read, from_child = os.pipe()
        self.proc = subprocess.Popen([sys.executable, "-c", TRAMPOLINE, str(to_child), str(from_child), exe, *FLAGS,
                                      f"--user-data-dir={profile}", "about:blank"], pass_fds=(to_child, from_child),
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_child)
        os.close(from_child)
        self._buffer, self._id, self.session, self.errors = b"", 0, None, []

    def _message(self, timeout: float) -> dict:
        end = time.monotonic() + timeout
        while b"\0" not in self._buffer:
            left = end - time.monotonic()
            if left <= 0 or not select.select([self._read], [], [], left)[0]:
                raise TimeoutError("no answer from the browser")
            chunk = os.read(self._read, 1 << 20)
            if not chunk:
                raise ConnectionError("the browser closed its pipe")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(raw)

    def call(self, method: str, timeout: float = 20.0, **params):
        self._id += 1
        message = {"id": self._id, "method": method, "params": params}
        if self.session is not None and not method.startswith("Target."):
            message["sessionId"] = self.session
        os.write(self._write, json.dumps(message).encode() + b"\0")
        while True:
            reply = self._message(timeout)
            if reply.get("method") == "Runtime.exceptionThrown":
                self.errors.append(reply["params"]["exceptionDetails"].get("exception", {}).get("description", ""))
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def open(self, url: str) -> None:
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        self.call("Runtime.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT, deviceScaleFactor=1, mobile=False)
        self.call("Page.navigate", url=url)
        end = time.monotonic() + 30
        while not self.evaluate("document.readyState === 'complete' && 'spidpView' in window"):
            if time.monotonic() > end:
                raise AssertionError(f"the page did not load; page errors: {self.errors}")
            time.sleep(0.05)

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def view_at(self, hash_: str, time_s: float) -> dict:
        """Set the page's hash (its time), wait until it has drawn that time and its view has
        settled (folding a panel frames the cell again), return the view."""
        end, last, sent = time.monotonic() + 20, None, 0.0
        while time.monotonic() < end:
            if time.monotonic() - sent > 2:          # (again, should the page have missed it)
                self.evaluate(f"location.hash = ''; location.hash = {json.dumps(hash_)}")
                sent = time.monotonic()
            raw = self.evaluate("JSON.stringify(window.spidpView || null)")
            view = json.loads(raw) if raw else None
            if view and "error" in view:
                pytest.skip(f"headless Chromium draws no WebGL here: {view['error']}")
            if view and abs(view["time"] - time_s) < 1e-6 and view == last:
                return view
            last = view
            time.sleep(0.1)
        raise AssertionError(f"the page did not draw t = {time_s} s; page errors: {self.errors}")

    def screenshot(self) -> np.ndarray:
        import matplotlib.image
        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=5)
        except (TimeoutError, ConnectionError, RuntimeError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._read)
        os.close(self._write)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    exe = os.environ.get("SPIDP_CHROMIUM") or next(filter(None, map(shutil.which, BROWSERS)), None)
    if exe is None:
        pytest.skip("no headless Chromium here (apt-get install chromium; .ci/run installs it): "
                    "the 3D view is not checked in a browser")
    b = Chromium(exe, tmp_path_factory.mktemp("chromium-profile"))
    try:
        b.call("Browser.getVersion", timeout=30)
    except (TimeoutError, ConnectionError) as exc:
        b.close()
        pytest.skip(f"{exe} does not start headless here ({exc}): the 3D view is not checked in a browser")
    yield b
    b.close()


def _project(view: dict, points: np.ndarray) -> np.ndarray:
    """Pixel (x, y) of base-frame points with the page's own camera."""
    vp = np.array(view["view_projection"]).reshape(4, 4)
    clip = np.c_[points, np.ones(len(points))] @ vp.T
    ndc = clip[:, :3] / clip[:, 3:]
    return np.c_[(ndc[:, 0] + 1) / 2 * view["width"], (1 - ndc[:, 1]) / 2 * view["height"]]


def _arm_pixels(img: np.ndarray) -> np.ndarray:
    """Pixels of the arm's colour under any lighting (its colour scaled by 0.4..1)."""
    rgb = np.array(COLOURS["arm"][:3]) / 255
    peak = img.max(-1, keepdims=True)
    return (np.abs(img / np.maximum(peak, 1e-6) - rgb / rgb.max()).max(-1) < 0.1) & (peak[..., 0] > 0.3 * rgb.max())


def _free(view: dict, xy: np.ndarray) -> np.ndarray:
    """Points inside the canvas and under none of the page's panels."""
    ok = (xy[:, 0] >= 0) & (xy[:, 0] < view["width"]) & (xy[:, 1] >= 0) & (xy[:, 1] < view["height"])
    for left, top, right, bottom in view["panels"]:
        ok &= ~((xy[:, 0] >= left - 2) & (xy[:, 0] <= right + 2) & (xy[:, 1] >= top - 2) & (xy[:, 1] <= bottom + 2))
    return ok


@pytest.mark.slow
def test_in_a_browser_the_arm_is_drawn_where_its_links_are_and_moves_with_the_slider(view, browser):
    job, _, path = view
    _, data, _ = _parts(path)
    t, q = _samples(data["programs"][0])
    robot = job.world().robot
    meshes = link_meshes("ur5e")
    browser.open(path.as_uri())
    shots = {}
    for time_s in (round(float(t[80]), 3), round(float(t[380]), 3)):      # in movej[2] and in movej[3]
        v = browser.view_at(f"#t={time_s}&before=0&legend=0", time_s)
        assert (v["width"], v["height"]) == (WIDTH, HEIGHT)
        left, top, right, bottom = v["panels"][0]
        assert bottom - top < 80 and right - left < 300          # the legend and the list folded
        cell = _project(v, np.array(data["frame"]["points"]).reshape(-1, 3))     # the camera frames the cell
        assert cell.min() >= 0 and (cell.max(0) <= [WIDTH, HEIGHT]).all()
        label = browser.evaluate("document.getElementById('spidp-statement').textContent")
        motion = next(m for m in data["programs"][0]["motions"] if m["start"] <= time_s <= m["end"])
        assert f"{motion['label']} (line {motion['line']}" in label
        img = browser.screenshot()
        assert img.shape[:2] == (HEIGHT, WIDTH)
        grid = np.stack(np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT)), -1).reshape(-1, 2)
        arm = _arm_pixels(img) & _free(v, grid).reshape(HEIGHT, WIDTH)       # the panels are not the view
        i = int(np.argmin(np.abs(t - time_s)))
        with torch.no_grad():
            frames = robot.fk(torch.as_tensor(q[i], dtype=torch.float64)).numpy()
        boxes, on_arm = [], {}
        placed = {"base_link": np.eye(4), **{link: frames[k] for k, link in enumerate(MESH_LINKS[1:])}}
        for link, frame in placed.items():
            v_link = np.asarray(meshes[link].vertices)
            xy = _project(v, v_link @ frame[:3, :3].T + frame[:3, 3])
            xy = xy[_free(v, xy)]
            boxes.append((xy.min(0) - 3, xy.max(0) + 3))
            px = np.clip(np.round(xy).astype(int), 0, [WIDTH - 1, HEIGHT - 1])
            on_arm[link] = float(arm[px[:, 1], px[:, 0]].mean())
        # the links' own vertices fall on the arm's colour (the tool may hide part of the wrist) ...
        for link in ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link"):
            assert on_arm[link] > 0.6, (time_s, on_arm)
        # ... and the arm's colour is nowhere but where the links are
        ys, xs = np.nonzero(arm)
        inside = np.zeros(len(xs), dtype=bool)
        for lo, hi in boxes:
            inside |= (xs >= lo[0]) & (xs <= hi[0]) & (ys >= lo[1]) & (ys <= hi[1])
        assert len(xs) > 500 and inside.mean() > 0.97, (time_s, len(xs), inside.mean())
        shots[time_s] = (img, arm, boxes)
    (a, arm_a, boxes_a), (b, arm_b, boxes_b) = shots.values()
    changed = np.abs(a - b).max(-1) > 0.1
    region = np.zeros_like(changed)
    for lo, hi in boxes_a + boxes_b:
        region[int(max(lo[1], 0)):int(hi[1]) + 1, int(max(lo[0], 0)):int(hi[0]) + 1] = True
    assert (arm_a ^ arm_b).sum() > 300                    # the arm moved ...
    assert changed[region].sum() > 300                    # ... the screenshots differ where it is
