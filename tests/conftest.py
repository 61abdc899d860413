"""Shared test options: ``--update-golden`` rewrites golden files instead of comparing them.

The tests run torch on one intra-op thread: with two, the BLAS behind it adapts its thread count
to the machine's load (MKL's dynamic threads), which reorders reductions, and a busy machine then
moved a golden via-point in the sixth decimal (measured: one run in three beside three CPU hogs)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import pytest
import torch

from spidp.executor.core import default_robot
from spidp.planner.bodies import Shape
from spidp.planner.scene import Obstacle, make_pose
from spidp.planner.tool import Tool
from spidp.testing import assert_golden, expected_name

_UPDATED_KEY = pytest.StashKey[list[str]]()


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--update-golden", action="store_true", default=False,
                     help="rewrite the expected files of golden tests and list the ones that changed")


def pytest_configure(config: pytest.Config) -> None:
    config.stash[_UPDATED_KEY] = []
    torch.set_num_threads(1)


@pytest.fixture
def golden(request: pytest.FixtureRequest) -> Callable[..., None]:
    """``golden(case_dir, actual_bytes, name=None)``: compare, or update with --update-golden."""
    update = request.config.getoption("--update-golden")
    updated = request.config.stash[_UPDATED_KEY]

    def check(case_dir: str | os.PathLike[str], actual: bytes, name: str | None = None) -> None:
        if assert_golden(case_dir, actual, update, name):
            updated.append(os.path.relpath(Path(case_dir) / (name or expected_name(case_dir))))

    return check


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    if not config.getoption("--update-golden"):
        return
    updated = config.stash[_UPDATED_KEY]
    terminalreporter.section("golden files")
    if updated:
        for path in updated:
            terminalreporter.write_line(f"updated {path}")
    else:
        terminalreporter.write_line("no golden file changed")


@pytest.fixture
def no_third_party_plugins(monkeypatch: pytest.MonkeyPatch):
    """Only the built-in plugins, whatever else is installed (``usefixtures`` it per module)."""
    from spidp.plugins import manager as plugins

    monkeypatch.setenv(plugins.AUTOLOAD_ENV, "1")
    plugins.get_plugin_manager.cache_clear()
    yield
    plugins.get_plugin_manager.cache_clear()


@pytest.fixture(scope="module")
def float64():
    """float64 as torch's default dtype for one module (``usefixtures`` it per module), restored
    after: set at import, it would leak into every later module and make in-process results
    differ from those of Ray workers, which start with float32."""

    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


_TINY_SCRIPT = """def prog():
  movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
  movel(p[{x}, -.3, .3, 0, 3.1416, 0], a=0.5, v=0.1)   # spidp: free movel[1].v bounds=[0.05, 0.8]
  sleep(0.2)
end
"""


@pytest.fixture
def tiny_script() -> Callable[[str], str]:
    """A tiny URScript program with one free speed, its movel's x filled in (``tiny_script(".30")``):
    a batch of quick, distinct programs for the batch, Ray and tuning tests."""
    return lambda x: _TINY_SCRIPT.format(x=x)


class BallTool(NamedTuple):
    """The UR5 with a 15 cm tool of three 2 cm balls from the flange to the TCP (the lower two
    reach into its tip, the 5 cm about the TCP), its grasp with the tool pointing down at ``q``,
    and a table whose top is 19.5 mm below the TCP there: the lowest ball rests 0.5 mm deep on it."""

    q: tuple[float, ...]
    robot: object
    grasp: np.ndarray          # the TCP pose (4x4) at q
    table: Obstacle


@pytest.fixture(scope="module")
def ball_tool() -> BallTool:
    """The intended-contact cell (``BallTool``) that the judges' and the intended-contact tests share."""
    q = (0.5, -1.2, 1.2, -1.5708, -1.5708, 0.0)
    tcp = torch.eye(4, dtype=torch.float64)
    tcp[2, 3] = 0.15
    tool = Tool([Shape("sphere", (0.02,), make_pose((0.0, 0.0, z)).numpy()) for z in (0.05, 0.10, 0.15)])
    robot = default_robot().with_tcp(tcp).with_tool(tool)
    grasp = robot.tcp_pose(torch.as_tensor(q, dtype=torch.float64)).numpy()
    top = grasp[2, 3] - 0.0195
    table = Obstacle("table", "box", make_pose((grasp[0, 3], grasp[1, 3], top - 0.05)), size=(0.5, 0.5, 0.1))
    return BallTool(q, robot, grasp, table)
