"""A real third-party plugin: tests/plugin_pkg is pip-installed into this environment, found
through its ``spidp`` entry point, used by spidp-transpile, switched off with
SPIDP_DISABLE_PLUGIN_AUTOLOAD and uninstalled again. Plus: every hook is documented."""
from __future__ import annotations

import ast
import importlib
import inspect
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from spidp.plugins import hookspecs, manager as plugins
from spidp.testing import run_cli

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "tests" / "plugin_pkg"
DIST = "spidp-demo-plugin"
MODULE = "spidp_demo_plugin"
PLUGIN = "demo"  # the entry-point name

PROGRAM = (
    "# Glue dispensing\n"
    "home = joints(0, -1.57, 1.57, -1.57, -1.57, 0)\n"
    "dispense_volume = 2.0   # spidp: free dispense_volume bounds=[1.0, 3.0]\n"
    "\n"
    "MoveArm(home)\n"
    "Dispense(dispense_volume, speed=0.5)\n"
    "sleep(0.5)\n"
)


def _pip(*args: str) -> None:
    cmd = [sys.executable, "-m", "pip", *args, "--disable-pip-version-check", "-q"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"


class Installer:
    def __init__(self, src: Path) -> None:
        self.src = src

    def install(self) -> None:
        _pip("install", "--no-deps", "--no-build-isolation", "--no-index", str(self.src))
        self._refresh()

    def uninstall(self) -> None:
        _pip("uninstall", "-y", DIST)
        sys.modules.pop(MODULE, None)
        self._refresh()

    @staticmethod
    def _refresh() -> None:
        importlib.invalidate_caches()
        plugins.get_plugin_manager.cache_clear()


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory):
    """The demo plugin installed from a copy (so no build files land in the repository)."""
    src = tmp_path_factory.mktemp("plugin_src") / "plugin_pkg"
    shutil.copytree(PKG, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    inst = Installer(src)
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv(plugins.AUTOLOAD_ENV, raising=False)
        inst.install()
        try:
            yield inst
        finally:
            inst.uninstall()


@pytest.fixture
def glue(tmp_path: Path) -> Path:
    path = tmp_path / "glue.spi"
    path.write_bytes(PROGRAM.encode())
    return path


def _listing() -> dict[str, dict]:
    result = run_cli(["--list-plugins", "--json"])
    assert result.exit_code == 0, result.stderr
    return {row["plugin"]: row for row in json.loads(result.stdout)}


# ---------------------------------------------------------------- with the plugin
def test_list_plugins_shows_the_plugin_its_version_skill_and_objective(installed) -> None:
    rows = _listing()
    assert rows[PLUGIN] == {"plugin": PLUGIN, "distribution": DIST, "version": "0.3.1",
                            "frontends": [], "skills": ["Dispense"], "objectives": ["dispense_time"]}
    # the built-ins are still there (row order is not asserted: plugin_listing iterates a set)
    assert {"spidp.plugins.builtin_frontends", "spidp.skills.builtin", "spidp.plugins.builtin_objectives"} < set(rows)
    text = run_cli(["--list-plugins"]).stdout
    assert f"{PLUGIN} ({DIST} 0.3.1)\n  skills: Dispense\n  objectives: dispense_time" in text


def test_dispense_arguments_become_parameters(installed, glue: Path) -> None:
    result = run_cli([str(glue), "--list-params", "--json"])
    assert result.exit_code == 0, result.stderr
    params = {p["name"]: p for p in json.loads(result.stdout)}
    assert params["dispense_volume"]["free"] is True
    assert params["dispense_volume"]["unit"] == "ml"
    assert params["dispense_volume"]["bounds"] == [[1.0], [3.0]]
    assert params["Dispense[1].speed"] == {**params["Dispense[1].speed"], "value": 0.5, "unit": "ml/s",
                                           "free": False}


def test_optimization_changes_only_the_free_literal_and_reduces_dispense_time(
        installed, glue: Path, tmp_path: Path) -> None:
    out, report = tmp_path / "glue.out.spi", tmp_path / "report.json"
    result = run_cli([str(glue), "-o", str(out), "--iterations", "5", "--no-progress",
                      "--objective", "dispense_time=1", "--report", str(report)])
    assert result.exit_code == 0, result.stderr
    rep = json.loads(report.read_text())
    assert rep["status"] == "ok"
    assert rep["objective"]["weights"]["dispense_time"] == 1.0
    # volume 2 ml at 0.5 ml/s takes 4 s
    assert rep["objective"]["terms_before"]["dispense_time"] == pytest.approx(4.0)
    assert rep["objective"]["terms_after"]["dispense_time"] < 4.0 - 0.1
    assert rep["objective"]["after"] < rep["objective"]["before"]
    vol = {p["name"]: p for p in rep["parameters"]}["dispense_volume"]
    assert vol["before"] == [2.0]
    new = vol["after"][0]
    assert 1.0 <= new < 2.0
    assert rep["objective"]["terms_after"]["dispense_time"] == pytest.approx(new / 0.5, rel=1e-6)
    # the output differs from the input in that one literal only
    old_lines, new_lines = PROGRAM.splitlines(), out.read_text().splitlines()
    assert len(new_lines) == len(old_lines)
    changed = [i for i, (a, b) in enumerate(zip(old_lines, new_lines)) if a != b]
    assert changed == [2]
    prefix, suffix = "dispense_volume = ", "   # spidp: free dispense_volume bounds=[1.0, 3.0]"
    assert new_lines[2].startswith(prefix) and new_lines[2].endswith(suffix)
    assert float(new_lines[2][len(prefix):-len(suffix)]) == pytest.approx(new, abs=1e-6)


# ---------------------------------------------------------------- autoload switched off
def test_disabled_autoload_hides_the_plugin_and_refuses_its_parameter(
        installed, glue: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(plugins.AUTOLOAD_ENV, "1")
    plugins.get_plugin_manager.cache_clear()
    try:
        rows = _listing()
        assert PLUGIN not in rows
        assert all("Dispense" not in r["skills"] and "dispense_time" not in r["objectives"]
                   for r in rows.values())
        # Dispense is now an unknown call: an opaque statement whose arguments are no parameters,
        # so the annotation names a parameter that does not exist (a config error, exit code 2).
        out = tmp_path / "o.spi"
        result = run_cli([str(glue), "-o", str(out), "--iterations", "5", "--no-progress",
                          "--objective", "dispense_time=1"])
        assert result.exit_code == 2
        assert "no parameter named 'dispense_volume'" in result.stderr
        assert not out.exists()
        # without the annotation the program is accepted, Dispense contributes no parameter ...
        plain = tmp_path / "plain.spi"
        plain.write_text(PROGRAM.replace("   # spidp: free dispense_volume bounds=[1.0, 3.0]", ""))
        listed = run_cli([str(plain), "--list-params", "--json"])
        assert listed.exit_code == 0, listed.stderr
        assert [p["name"] for p in json.loads(listed.stdout)] == ["home", "sleep[1].t"]
        # ... Dispense is listed as an unknown function, and the plugin's objective is unknown
        # (checked before any work, even with nothing to optimize)
        result = run_cli([str(plain), "-o", str(out), "--iterations", "5", "--objective", "dispense_time=1"])
        assert result.exit_code == 2 and not out.exists()
        assert "--objective: unknown objective 'dispense_time'" in result.stderr
        result = run_cli([str(plain), "-o", str(out), "--iterations", "5"])
        assert result.exit_code == 0, result.stderr
        assert "Dispense is not a known function: it runs as an opaque step" in result.stderr
        assert out.read_bytes() == plain.read_bytes()
    finally:
        monkeypatch.delenv(plugins.AUTOLOAD_ENV)
        plugins.get_plugin_manager.cache_clear()
    assert PLUGIN in _listing()


@pytest.mark.slow
def test_after_uninstall_the_plugin_is_gone(installed, glue: Path) -> None:
    installed.uninstall()
    try:
        assert PLUGIN not in _listing()
        result = run_cli([str(glue), "--list-params"])
        assert result.exit_code == 2
        assert "no parameter named 'dispense_volume'" in result.stderr
    finally:
        installed.install()
    assert PLUGIN in _listing()


# ---------------------------------------------------------------- the package and the docs
def test_demo_plugin_uses_only_the_public_plugin_api() -> None:
    tree = ast.parse((PKG / f"{MODULE}.py").read_text())
    modules = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            modules.add(node.module)
        elif isinstance(node, ast.Import):
            modules.update(a.name for a in node.names)
    assert modules == {"__future__", "spidp", "spidp.skill", "spidp.signatures"}
    pyproject = (PKG / "pyproject.toml").read_text()
    assert f'[project.entry-points.spidp]\n{PLUGIN} = "{MODULE}"' in pyproject


def _hook_names() -> list[str]:
    return [name for name, fn in inspect.getmembers(hookspecs, inspect.isfunction)
            if hasattr(fn, f"{hookspecs.PROJECT}_spec")]


def test_every_hook_is_documented() -> None:
    names = _hook_names()
    assert {"spidp_register_frontends", "spidp_register_skills", "spidp_register_objectives"} <= set(names)
    doc = (ROOT / "docs" / "plugins.md").read_text()
    missing = [n for n in names if f"`{n}`" not in doc and f"def {n}(" not in doc]
    assert missing == [], f"hooks not documented in docs/plugins.md: {missing}"
    for n in names:
        assert f"## `{n}`" in doc or f"### `{n}`" in doc, f"{n} has no section in docs/plugins.md"
