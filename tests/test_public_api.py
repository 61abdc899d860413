"""The public API is what the docs say, and the built-in plugins use only it.

Every dotted ``spidp.`` name that docs/ and README.md write as code (in backticks or a code
block) must import; the built-in skills and frontends import only the public modules that
docs/plugins.md lists (checked here on their source, and by the import-linter contract
``builtin-plugins-public-api`` of pyproject.toml, which tests/test_layers.py runs with the others);
each public module says what it holds.
"""
from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
#: what a plugin may import (docs/plugins.md, "The public API")
PUBLIC = ("spidp", "spidp.skill", "spidp.signatures", "spidp.ir", "spidp.diagnostics", "spidp.robot",
          "spidp.motion", "spidp.objective", "spidp.testing")
#: optional extras (sim, ray): a documented module that needs one is checked where it is installed
OPTIONAL = {"mujoco", "ray"}

_CODE = re.compile(r"```.*?```|`[^`\n]+`", re.S)
_DOTTED = re.compile(r"(?<![\w./-])spidp(?:\.[A-Za-z_]\w*)+")


def documented_names() -> dict[str, list[str]]:
    """Dotted ``spidp.`` name -> the files (``docs/x.md``) that write it as code."""
    names: dict[str, list[str]] = {}
    for path in DOCS:
        for span in _CODE.findall(path.read_text(encoding="utf-8")):
            for name in _DOTTED.findall(span):
                names.setdefault(name, []).append(str(path.relative_to(ROOT)))
    return names


def resolve(name: str) -> object:
    """The object a dotted name stands for: modules imported along the way, attributes after."""
    parts = name.split(".")
    obj: object = importlib.import_module(parts[0])
    for i, part in enumerate(parts[1:], start=2):
        if isinstance(obj, ModuleType):
            try:
                obj = importlib.import_module(".".join(parts[:i]))
                continue
            except ModuleNotFoundError as exc:
                if exc.name != ".".join(parts[:i]):
                    raise
        obj = getattr(obj, part)
    return obj


def test_the_docs_name_spidp_objects_as_code() -> None:
    names = documented_names()
    assert len(names) > 50 and "spidp.skill.ShadowSkill" in names and "spidp.load_job" in names


def test_every_dotted_name_in_the_docs_resolves() -> None:
    broken = []
    for name, where in sorted(documented_names().items()):
        try:
            resolve(name)
        except ModuleNotFoundError as exc:
            if exc.name not in OPTIONAL:
                broken.append(f"{name} ({', '.join(sorted(set(where)))}): {exc}")
        except (ImportError, AttributeError) as exc:
            broken.append(f"{name} ({', '.join(sorted(set(where)))}): {exc}")
    assert not broken, "names in the docs that do not resolve:\n" + "\n".join(broken)


def test_the_resolver_finds_attributes_and_refuses_what_is_not_there() -> None:
    from spidp.skill import ShadowSkill
    assert resolve("spidp.skill.ShadowSkill") is ShadowSkill
    assert callable(resolve("spidp.plugins.manager.get_plugin_manager.cache_clear"))
    for missing in ("spidp.hookspecs", "spidp.skill.NoSuchThing", "spidp.mapping.mapped_skills"):
        with pytest.raises((ImportError, AttributeError)):
            resolve(missing)


def _spidp_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of a spidp module in ``path``, function-local ones included."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "spidp":      # ``from spidp import ir`` imports the module spidp.ir
                found += [(node.lineno, f"spidp.{a.name}" if f"spidp.{a.name}" in PUBLIC else "spidp")
                          for a in node.names]
            elif node.module.startswith("spidp."):
                found.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "spidp"]
    return found


@pytest.mark.parametrize("path", sorted((ROOT / "skills").glob("*.py")) + sorted((ROOT / "frontends").glob("*.py")),
                         ids=lambda p: f"{p.parent.name}/{p.name}")
def test_builtin_plugins_import_only_the_public_api(path: Path) -> None:
    internal = [f"{path.name}:{line}: {module}" for line, module in _spidp_imports(path) if module not in PUBLIC]
    assert not internal, "internal modules imported by a built-in plugin:\n" + "\n".join(internal)


@pytest.mark.parametrize("name", PUBLIC)
def test_each_public_module_says_what_it_holds(name: str) -> None:
    module = importlib.import_module(name)
    assert (module.__doc__ or "").strip(), f"{name} has no docstring"
    for attr in getattr(module, "__all__", ()):
        value = getattr(module, attr)       # every exported name exists
        if callable(value) and not isinstance(value, type) and name != "spidp":
            assert getattr(value, "__doc__", None) or attr[0].isupper(), f"{name}.{attr} has no docstring"


def test_the_public_api_is_listed_in_the_plugin_docs() -> None:
    text = (ROOT / "docs" / "plugins.md").read_text(encoding="utf-8")
    missing = [name for name in PUBLIC if f"`{name}`" not in text]
    assert not missing, f"docs/plugins.md does not list {missing}"


def test_the_skill_api_does_not_import_torch() -> None:
    """A plugin that only registers skills (``spidp.skill``, ``spidp.signatures``) stays fast to load."""
    code = "import sys, spidp, spidp.skill, spidp.signatures, spidp.ir, spidp.diagnostics; print('torch' in sys.modules)"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "False"
