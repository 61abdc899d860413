"""spidp-transpile end to end (in process), and the frontend registry it picks frontends from."""
from __future__ import annotations

import importlib.metadata
import json
from pathlib import Path

import pluggy
import pytest

import spidp
from spidp import hookimpl
from spidp.plugins import hookspecs, manager as plugins
from spidp.app.job import default_output_path
from spidp.lang.diagnostics import ConfigError
from spidp.testing import run_cli

PROGRAM = (
    "def main():\n"
    "  global Waypoint_1_p=p[.2085, -.4817, .3312, .000000, 3.141592653590, .000000]\n"
    "  movej(Waypoint_1_p, a=1.3962634015954636, v=1.0471975511965976)\n"
    "  movel(p[.3, -.4, .2, 0, 3.1416, 0], a=1.2, v=0.25)\n"
    "  sleep(.5)\n"
    "end\n"
)


pytestmark = pytest.mark.usefixtures("no_third_party_plugins")


@pytest.fixture
def prog(tmp_path: Path) -> Path:
    path = tmp_path / "prog.script"
    path.write_bytes(PROGRAM.encode())
    return path


def files(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir()}


# ---------------------------------------------------------------- normal runs
def test_version() -> None:
    result = run_cli(["--version"])
    assert (result.exit_code, result.stdout.strip()) == (0, f"spidp-transpile {spidp.__version__}")


def test_the_version_is_the_installed_distribution_s() -> None:
    """spidp.version is the version's one home (pyproject reads it at build time); an install
    made before a change of it shows here (reinstall: pip install -e .)."""
    assert spidp.__version__ == importlib.metadata.version("spidp")


def test_default_output_is_next_to_the_input_and_byte_identical(prog: Path) -> None:
    result = run_cli([str(prog)])
    assert result.exit_code == 0
    lines = result.stderr.splitlines()
    assert lines[0] == "nothing to optimize: no parameter is free and no motion is planned"
    assert lines[-1] == "no collision check was made: no scene was given"
    out = prog.with_name("prog.optimized.script")
    assert out.read_bytes() == prog.read_bytes() == PROGRAM.encode()


def test_iterations_zero_and_explicit_output(prog: Path, tmp_path: Path) -> None:
    out = tmp_path / "sub.script"
    assert run_cli([str(prog), "-o", str(out), "--iterations", "0"]).exit_code == 0
    assert out.read_bytes() == PROGRAM.encode()


def test_default_output_path_naming() -> None:
    assert default_output_path(Path("a/prog.script")) == Path("a/prog.optimized.script")
    assert default_output_path(Path("prog")) == Path("prog.optimized")


def test_in_place_rewrites_the_input(prog: Path, tmp_path: Path) -> None:
    assert run_cli([str(prog), "--in-place"]).exit_code == 0
    assert prog.read_bytes() == PROGRAM.encode()
    assert files(tmp_path) == {"prog.script"}


def test_list_params_table(prog: Path, tmp_path: Path) -> None:
    result = run_cli([str(prog), "--list-params"])
    assert result.exit_code == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].split() == ["NAME", "KIND", "VALUE", "AT", "STATUS", "BOUNDS", "REASON"]
    waypoint = next(line for line in lines if line.startswith("Waypoint_1_p "))
    assert " pose " in waypoint and " 2:23 " in waypoint and " fixed " in waypoint
    assert any(line.startswith("movel[1].v ") and " 4:48 " in line for line in lines)
    assert files(tmp_path) == {"prog.script"}  # listing writes nothing


def test_list_params_json(prog: Path) -> None:
    result = run_cli([str(prog), "--list-params", "--json"])
    assert result.exit_code == 0, result.stderr
    records = {r["name"]: r for r in json.loads(result.stdout)}
    assert records["Waypoint_1_p"]["value"] == [0.2085, -0.4817, 0.3312, 0.0, 3.14159265359, 0.0]
    assert (records["Waypoint_1_p"]["line"], records["Waypoint_1_p"]["col"]) == (2, 23)
    assert records["movel[1].v"]["value"] == 0.25 and records["movel[1].v"]["free"] is False
    assert set(records["sleep[1].t"]) == {"name", "kind", "value", "unit", "line", "col", "free",
                                          "reason", "bounds"}


def test_config_makes_a_parameter_free(prog: Path, tmp_path: Path) -> None:
    config = tmp_path / "prog.toml"
    config.write_text('[params."movel[1].v"]\nfree = true\ndelta = 0.1\n')
    result = run_cli([str(prog), "--list-params", "--json", "--config", str(config)])
    records = {r["name"]: r for r in json.loads(result.stdout)}
    assert records["movel[1].v"]["free"] is True
    assert records["movel[1].v"]["bounds"] == [[pytest.approx(0.15)], [pytest.approx(0.35)]]


def test_diff_of_an_unchanged_program_is_empty_and_writes_nothing(prog: Path, tmp_path: Path) -> None:
    result = run_cli([str(prog), "--diff"])
    assert (result.exit_code, result.stdout) == (0, "")
    assert "no collision check was made" in result.stderr
    assert files(tmp_path) == {"prog.script"}


def test_frontend_option_overrides_the_extension(tmp_path: Path) -> None:
    path = tmp_path / "prog.txt"
    path.write_text(PROGRAM)
    out = tmp_path / "out.txt"
    assert run_cli([str(path), "--frontend", "urscript", "-o", str(out)]).exit_code == 0
    assert out.read_text() == PROGRAM


# ---------------------------------------------------------------- errors
def assert_error(result, header: str, code: int = 2) -> list[str]:
    assert result.exit_code == code, (result.stdout, result.stderr)
    lines = result.stderr.splitlines()
    assert lines[0] == header, result.stderr
    return lines


def test_syntax_error_shows_location_source_line_and_caret(tmp_path: Path) -> None:
    path = tmp_path / "bad.script"
    path.write_text("def main():\n  movel(p[.1, .2, .3, 0, 3.14, 0], a=1.2 v=0.25)\nend\n")
    result = run_cli([str(path)])
    lines = assert_error(result, f"{path}:2:42: error: unexpected name 'v'")
    assert lines[1] == "  movel(p[.1, .2, .3, 0, 3.14, 0], a=1.2 v=0.25)"
    assert lines[2] == " " * 41 + "^"
    assert files(tmp_path) == {"bad.script"}


def test_unknown_frontend_lists_the_available_ones(prog: Path) -> None:
    lines = assert_error(run_cli([str(prog), "--frontend", "cobol"]), "error: unknown frontend 'cobol'")
    assert lines[1] == "note: available frontends: skillcode, urscript"


def test_unknown_extension_says_to_pass_frontend(tmp_path: Path) -> None:
    path = tmp_path / "prog.xyz"
    path.write_text(PROGRAM)
    lines = assert_error(run_cli([str(path)]), f"error: {path}: no frontend for files with extension '.xyz'")
    assert lines[1].startswith("note: pass --frontend NAME")


def test_bad_annotation(tmp_path: Path) -> None:
    path = tmp_path / "ann.script"
    path.write_text("# spidp: frobnicate movel[1].v\nmovel(p[.1, .2, .3, 0, 3.14, 0], a=1.2, v=0.25)\n")
    result = run_cli([str(path)])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"{path}:1:")
    assert "frobnicate" in result.stderr.splitlines()[0]
    assert files(tmp_path) == {"ann.script"}


def test_bad_config(prog: Path, tmp_path: Path) -> None:
    config = tmp_path / "bad.toml"
    config.write_text('[params."movel[1].v"]\nfree = "yes"\n')
    result = run_cli([str(prog), "--config", str(config)])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"{config}:2:")
    assert files(tmp_path) == {"prog.script", "bad.toml"}


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.script"
    assert_error(run_cli([str(missing)]), f"{missing}: error: no such file")


def test_output_equal_to_input_is_refused(prog: Path) -> None:
    lines = assert_error(run_cli([str(prog), "-o", str(prog)]),
                         f"error: -o {prog} is the input file; refusing to overwrite it")
    assert lines[1] == "note: pass --in-place to overwrite the input"
    assert prog.read_bytes() == PROGRAM.encode()


def test_iterations_without_free_parameters_change_nothing(prog: Path, tmp_path: Path) -> None:
    result = run_cli([str(prog), "--iterations", "5"])
    assert result.exit_code == 0, result.stderr
    assert (tmp_path / "prog.optimized.script").read_bytes() == prog.read_bytes()


def test_list_plugins_names_builtin_frontends_skills_and_objectives() -> None:
    result = run_cli(["--list-plugins", "--json"])
    assert result.exit_code == 0, result.stderr
    rows = {r["plugin"]: r for r in json.loads(result.stdout)}
    provided = {k: sum((r[k] for r in rows.values()), []) for k in ("frontends", "skills", "objectives")}
    assert {"urscript", "skillcode"} <= set(provided["frontends"])
    assert {"movej", "movel", "SpiralSearch", "Insert", "Place", "Grasp"} <= set(provided["skills"])
    assert {"cycle_time", "success", "path_length"} <= set(provided["objectives"])
    assert all(r["version"] for r in rows.values())
    text = run_cli(["--list-plugins"])
    assert text.exit_code == 0 and "spidp.skills.builtin" in text.stdout


def test_unknown_objective_lists_the_available_ones(tmp_path: Path) -> None:
    prog = tmp_path / "p.script"
    prog.write_text("movel(p[0.3, -0.4, 0.3, 0, 3.1416, 0], a=1.2, v=0.25)  # spidp: free movel[1].v bounds=[0.1, 0.5]\n")
    result = run_cli([str(prog), "--iterations", "2", "--objective", "speediness=1"])
    assert result.exit_code == 2 and "unknown objective 'speediness'" in result.stderr
    assert "cycle_time" in result.stderr and not (tmp_path / "p.optimized.script").exists()


@pytest.mark.parametrize("args", [["--iterations", "-1"], ["--json"], ["--bogus"], []])
def test_usage_errors_exit_2(prog: Path, args: list[str]) -> None:
    result = run_cli(([str(prog)] if args else []) + args)
    assert result.exit_code == 2 and "usage: spidp-transpile" in result.stderr


# ---------------------------------------------------------------- frontend registry
def test_builtin_frontends_are_registered_as_plugins() -> None:
    found = plugins.frontends()
    assert list(found) == ["urscript", "skillcode"]
    assert ".script" in found["urscript"].extensions and found["skillcode"].extensions == (".spi",)
    assert found["urscript"].plugin == "spidp.plugins.builtin_frontends"
    assert plugins.frontend_for("x/y.SCRIPT").name == "urscript"
    assert plugins.frontend_for("y.urp.script").name == "urscript"
    assert plugins.frontend_for("y.spi").name == "skillcode"
    assert plugins.frontend_for("y.spi", "urscript").name == "urscript"


class _ToyPlugin:
    """A third-party frontend, registered the way an entry point would register it."""

    @hookimpl
    def spidp_register_frontends(self, register) -> None:
        register("toy", lambda text, name: None, [".toy", ".spi"], "a toy language")


def test_third_party_frontend_and_extension_clash() -> None:
    pm = plugins.get_plugin_manager()
    pm.register(_ToyPlugin(), name="toy-plugin")
    assert plugins.frontends()["toy"].plugin == "toy-plugin"
    assert plugins.frontend_for("a.toy").name == "toy"
    with pytest.raises(ConfigError, match=r"claimed by several frontends \(skillcode, toy\)"):
        plugins.frontend_for("a.spi")


@pytest.mark.parametrize("name, parse, exts, message", [
    ("urscript", len, [".u"], "registered twice"),
    ("bad name", len, [".u"], "bad name"),
    ("ok", None, [".u"], "no callable parse"),
    ("ok", len, ["u"], "bad extensions"),
])
def test_bad_registrations_name_the_plugin(name, parse, exts, message) -> None:
    class Bad:
        @hookimpl
        def spidp_register_frontends(self, register) -> None:
            register(name, parse, exts, "")

    plugins.get_plugin_manager().register(Bad(), name="bad-plugin")
    with pytest.raises(plugins.PluginError, match=message) as err:
        plugins.frontends()
    assert "bad-plugin" in err.value.message


def test_autoload_follows_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    loaded: list[str] = []
    monkeypatch.setattr(pluggy.PluginManager, "load_setuptools_entrypoints",
                        lambda self, group, name=None: loaded.append(group) or 0)
    plugins.get_plugin_manager()
    assert loaded == []
    monkeypatch.setenv(plugins.AUTOLOAD_ENV, "")
    plugins.get_plugin_manager.cache_clear()
    plugins.get_plugin_manager()
    assert loaded == ["spidp"]


def test_a_broken_entry_point_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(self, group, name=None):
        raise ImportError("No module named 'spidp_foo'")

    monkeypatch.delenv(plugins.AUTOLOAD_ENV)
    monkeypatch.setattr(pluggy.PluginManager, "load_setuptools_entrypoints", boom)
    with pytest.raises(plugins.PluginError, match="cannot load a plugin .*spidp_foo"):
        plugins.get_plugin_manager()


def test_every_hook_is_documented() -> None:
    hooks = [getattr(hookspecs, n) for n in dir(hookspecs) if n.startswith("spidp_")]
    assert hooks
    for hook in hooks:
        assert hook.__doc__ and len(hook.__doc__.split()) > 10, hook.__name__
