"""The layers of docs/architecture.md hold: the import contracts of pyproject.toml
(``lint-imports``), no import cycle between modules, at most 8 floors, and spidp's own modules
imported at the top of modules (a function-local import only keeps torch off a start-up path).

The checks read the installed layout (``frontends/`` and ``skills/`` are ``spidp.frontends`` and
``spidp.skills``), copied into a temporary folder, because grimp finds a package's modules by its
folder; they run in a subprocess, where that copy is the ``spidp`` that is found.
"""
from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"spidp": ROOT / "spidp", "spidp.frontends": ROOT / "frontends", "spidp.skills": ROOT / "skills"}
MAX_FLOORS = 8
# issue 17's limit; four are used: the gates that keep the job machinery off --version/--help and
# the batch, the writer and Ray off --list-params/--list-plugins (two in app/cli.py), and torch off
# listing parameters (app/batch.py) and off the job's [skills.map] reading (shadow/mapping.py)
MAX_LOCAL_OWN_IMPORTS = 5

# cycles and floors of the import graph, by grimp (annotation-only imports left out, as the contracts do)
GRAPH = """
import json, grimp
g = grimp.build_graph("spidp", cache_dir=None, exclude_type_checking_imports=True)
print(json.dumps({m: sorted(g.find_modules_directly_imported_by(m)) for m in g.modules}))
"""
PUBLIC = {"spidp", "spidp.diagnostics", "spidp.ir", "spidp.motion", "spidp.objective", "spidp.robot", "spidp.signatures",
          "spidp.skill", "spidp.testing", "spidp.version"}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """spidp's Python files in the installed layout, in a fresh folder."""
    stage = tmp_path_factory.mktemp("layout")
    for package, folder in SOURCES.items():
        for src in folder.rglob("*.py"):
            dst = stage.joinpath(*package.split("."), src.relative_to(folder))
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
    return stage


def _run(installed: Path, args: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(installed)}
    return subprocess.run(args, cwd=installed, env=env, capture_output=True, text=True, timeout=300)


def test_the_import_contracts_hold(installed: Path) -> None:
    lint = Path(sys.executable).with_name("lint-imports")
    run = _run(installed, [str(lint), str(ROOT / "pyproject.toml"), "--no-cache"])
    assert run.returncode == 0, run.stdout + run.stderr
    assert "0 broken" in run.stdout


def _floor(module: str) -> str:
    """The node of the layer graph: the package under spidp (the plugin registry and its hook
    specs apart, as the contract has them)."""
    parts = module.split(".")
    return ".".join(parts[:3] if parts[:2] == ["spidp", "plugins"] and len(parts) > 2 else parts[:2])


def _cycles(edges: dict[str, list[str]]) -> list[list[str]]:
    """Strongly connected groups of more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(edges[root]))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(edges.get(w, ()))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                group = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    group.append(w)
                    if w == v:
                        break
                if len(group) > 1:
                    out.append(sorted(group))
    return out


def _depth(edges: dict[str, set[str]]) -> int:
    """The longest chain of imports (nodes on it) of an acyclic graph."""
    memo: dict[str, int] = {}

    def depth(v: str) -> int:
        if v not in memo:
            memo[v] = 1 + max((depth(w) for w in edges.get(v, ())), default=0)
        return memo[v]
    return max(depth(v) for v in edges)


@pytest.fixture(scope="module")
def graph(installed: Path) -> dict[str, list[str]]:
    run = _run(installed, [sys.executable, "-c", GRAPH])
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def test_no_module_imports_itself_through_others(graph: dict[str, list[str]]) -> None:
    assert _cycles(graph) == []


def test_the_packages_stand_on_at_most_eight_floors(graph: dict[str, list[str]]) -> None:
    floors: dict[str, set[str]] = {}
    for module, imported in graph.items():
        if module in PUBLIC:        # the public modules re-export what lies below them
            continue
        node = floors.setdefault(_floor(module), set())
        node.update(_floor(m) for m in imported if m not in PUBLIC and _floor(m) != _floor(module))
    assert _cycles({k: sorted(v) for k, v in floors.items()}) == []
    assert _depth(floors) <= MAX_FLOORS, floors


def local_own_imports() -> list[str]:
    """Every import statement of one of spidp's own modules inside a function, as ``file:line``."""
    found = []
    for folder in SOURCES.values():
        for path in sorted(folder.rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for func in ast.walk(tree):
                if not isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                for node in ast.walk(func):
                    if isinstance(node, ast.Import):
                        names = [a.name for a in node.names]
                    elif isinstance(node, ast.ImportFrom):
                        names = ["." if node.level else (node.module or "")]
                    else:
                        continue
                    if any(n == "." or n == "spidp" or n.startswith("spidp.") for n in names):
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return sorted(set(found))


def test_spidp_s_own_modules_are_imported_at_the_top() -> None:
    found = local_own_imports()
    assert len(found) <= MAX_LOCAL_OWN_IMPORTS, "function-local imports of spidp's modules:\n" + "\n".join(found)
