"""The project's imports: the engine's layout by role, and no import cycle.

``import_graph`` reads every ``import`` and ``from ... import`` of every module under the
package roots it is given (function-level imports too: a lazy import is still a dependency),
resolved to the project's own modules; ``cycles`` finds its strongly connected components
larger than one (Tarjan's algorithm). Both take any roots, so the whole project can be held
to it as well as the engine.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ENGINE = ROOT / "worker" / "engine"
ROLES = {"geometry", "render", "pipeline", "fabrication", "checks"}
MAX_TOP_MODULES = 6  # worker/engine/*.py, __init__.py counted


def project_modules(roots: Iterable[str], base: Path = ROOT) -> dict[str, Path]:
    """Every module under the package roots (``worker.engine``, ``app`` ...), by dotted name;
    a package is its ``__init__.py``."""
    found: dict[str, Path] = {}
    for root in roots:
        for path in sorted((base / root.replace(".", "/")).rglob("*.py")):
            parts = path.relative_to(base).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imported(node: ast.Import | ast.ImportFrom, name: str, is_package: bool,
              modules: dict[str, Path]) -> set[str]:
    """The project modules an import node of module ``name`` imports: the most specific one
    each name lives in (``from a import b``: the module ``a.b`` if there is one, else ``a``),
    relative names resolved from ``name``'s package."""
    if isinstance(node, ast.Import):
        wanted = [a.name for a in node.names]
    else:
        if node.level:
            package = name.split(".") if is_package else name.split(".")[:-1]
            package = package[: len(package) - (node.level - 1)]
            module = ".".join(package + ([node.module] if node.module else []))
        else:
            module = node.module or ""
        wanted = [f"{module}.{a.name}" for a in node.names]
    found = set()
    for dotted in wanted:
        while dotted and dotted not in modules:
            dotted = dotted.rpartition(".")[0]
        if dotted:
            found.add(dotted)
    return found


def import_graph(roots: Iterable[str], base: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the project modules it imports, anywhere in its source."""
    modules = project_modules(roots, base)
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import | ast.ImportFrom):
                graph[name] |= _imported(node, name, path.name == "__init__.py", modules)
        graph[name].discard(name)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_engine_has_no_import_cycles():
    graph = import_graph(["worker.engine"])
    assert len(graph) >= 30 and "worker.engine.render.printed" in graph
    # the edges are there: a module-level, a function-level and a relative "from .. import"
    assert "worker.engine.geometry.cache" in graph["worker.engine.render.printed"]
    assert "worker.engine.render.mitsuba_render" in graph["worker.engine.render.printed"]
    assert "worker.engine.images" in graph["worker.engine.pipeline.plan"]
    assert cycles(graph) == []


def test_the_cycle_checker_finds_cycles(tmp_path):
    """Two modules that import each other, one inside a function and by a relative import,
    and a third that only imports them: one cycle of two."""
    pkg = tmp_path / "proj" / "sub"
    pkg.mkdir(parents=True)
    (tmp_path / "proj" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (tmp_path / "proj" / "a.py").write_text("from proj.sub import b\n")
    (pkg / "b.py").write_text("def f():\n    from .. import a\n    return a\n")
    (pkg / "c.py").write_text("import proj.a\nfrom .b import f\nimport numpy\n")
    graph = import_graph(["proj"], base=tmp_path)
    assert graph["proj.sub.b"] == {"proj.a"}
    assert graph["proj.sub.c"] == {"proj.a", "proj.sub.b"}
    assert cycles(graph) == [["proj.a", "proj.sub.b"]]
    assert cycles({"x": {"y"}, "y": {"z"}, "z": set()}) == []


def test_engine_top_holds_the_entry_points_and_roles_the_rest():
    top = sorted(p.name for p in ENGINE.glob("*.py"))
    assert len(top) <= MAX_TOP_MODULES, top
    assert {"__init__.py", "design.py", "params.py"} <= set(top)
    subpackages = {p.name for p in ENGINE.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert subpackages == ROLES
    for role in ROLES:  # a package each (setuptools finds only those), one level deep
        folder = ENGINE / role
        assert (folder / "__init__.py").is_file(), role
        assert not [p for p in folder.iterdir() if p.is_dir() and p.name != "__pycache__"]
        # light: a package's __init__ imports nothing (the API imports some of its modules)
        init = ast.parse((folder / "__init__.py").read_text())
        assert not [n for n in ast.walk(init) if isinstance(n, ast.Import | ast.ImportFrom)]


def test_engine_tests_mirror_the_roles():
    tests = ROOT / "tests" / "engine"
    folders = {p.name for p in tests.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders <= ROLES, folders - ROLES
    names = [p.name for p in tests.rglob("test_*.py")]
    assert len(names) == len(set(names))  # pytest's default import mode needs unique names


def test_no_engine_module_imports_mitsuba_when_imported():
    """Every engine module imports Mitsuba and Dr.Jit inside the calls that render, never at
    import: the API may import any of them and a forking worker stays safe."""
    names = sorted(project_modules(["worker.engine"]))
    code = ("import importlib, sys\n"
            f"for name in {names!r}:\n"
            "    importlib.import_module(name)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('mitsuba', 'drjit')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
