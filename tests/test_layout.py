"""The project's layers, read from its import statements (issue 27).

    worker.engine   the pure design library: imports nothing else of the project
    core            what the API and the workers share: settings, storage, the parameter
                    form, API keys, the job contract, the webhook queue
    app             the FastAPI service: stands on core (and the engine's pure parts)
    worker          the RQ worker, the CLI, the launchers: stand on core and the engine;
                    only the launchers (cli, service) reach up to app.main, to serve it

Every ``.py`` file under app/, worker/ and core/ is parsed (``ast``), and every import in it,
function-level ones included, becomes an edge to the project module it names: relative
imports are resolved, and ``from pkg import name`` counts as an import of ``pkg.name`` when
that is a module. Names in strings (``"worker.jobs.run_design"`` queued by name,
``"app.main:app"`` given to uvicorn) are not imports and are not counted.
"""

from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "core", "worker")
ENGINE = "worker.engine"
LAUNCHERS = {"worker.cli", "worker.service"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


@lru_cache
def modules() -> dict[str, Path]:
    """Every module of the project: dotted name -> file."""
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found[_module_name(path)] = path
    return found


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    """The project module ``name`` refers to: itself, else its longest prefix that is one;
    a name of the project's packages that is no module (a stale import) is kept as it is."""
    probe = name
    while probe:
        if probe in known:
            return probe
        probe = probe.rpartition(".")[0]
    return name if name.split(".")[0] in PACKAGES else None


def imports_of(module: str, source: str, is_package: bool,
               known: dict[str, Path]) -> set[str]:
    """The project modules that ``module`` (whose text is ``source``) imports, anywhere in it."""
    out: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                got = _resolve(alias.name, known)
                if got:
                    out.add(got)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base_parts = parts[:len(parts) - (node.level - 1)] if node.level > 1 else parts
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                full = f"{base}.{alias.name}"
                got = full if full in known else _resolve(base, known)
                if got:
                    out.add(got)
    out.discard(module)
    return out


@lru_cache
def graph() -> dict[str, frozenset[str]]:
    """module -> the project modules it imports."""
    known = modules()
    return {m: frozenset(imports_of(m, p.read_text(), _is_package(p), known))
            for m, p in known.items()}


def _under(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def strongly_connected(edges: dict[str, frozenset[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of ``edges`` (targets outside its keys are
    ignored), iterative so that no recursion limit applies."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for start in sorted(edges):
        if start in index:
            continue
        work = [(start, iter(sorted(edges[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, targets = work[-1]
            for nxt in targets:
                if nxt not in edges:
                    continue
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(edges[nxt]))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    found.append(sorted(component))
    return found


def _violations(source_pkg: str, allowed) -> list[str]:
    return sorted(f"{m} imports {t}" for m, ts in graph().items() if _under(m, source_pkg)
                  for t in ts if not allowed(m, t))


# --- the scanner itself ---------------------------------------------------------------------

def test_scanner_resolves_imports():
    known = {m: Path() for m in ("p", "p.a", "p.b", "p.sub", "p.sub.c", "q")}
    src = ("import p.a\nfrom p import b\nfrom . import c\nfrom .. import a as x\n"
           "from ..b import thing\ndef f():\n    from q import y\n    import p.sub.gone\n")
    assert imports_of("p.sub.c", src, False, known) == {"p.a", "p.b", "p.sub", "q"}
    assert imports_of("p.sub", "from . import c\nfrom .c import z\n", True, known) == {"p.sub.c"}


def test_tarjan_finds_cycles():
    edges = {"a": frozenset({"b"}), "b": frozenset({"c"}), "c": frozenset({"a", "d"}),
             "d": frozenset({"e"}), "e": frozenset({"d", "x"}), "f": frozenset({"f"})}
    comps = sorted(c for c in strongly_connected(edges) if len(c) > 1)
    assert comps == [["a", "b", "c"], ["d", "e"]]


def test_graph_sees_the_project():
    g = graph()
    assert {"app.main", "core.config", "worker.jobs", "worker.engine"} <= g.keys()
    assert "core.config" in g["app.main"]  # a top-level import
    assert "core.storage" in g["worker.jobs"]  # one inside run_design


# --- the rules ------------------------------------------------------------------------------

def test_app_imports_no_worker_adapter():
    """app/ may use the engine's pure library, never the worker's adapters (RQ job, CLI,
    webhook sender, uploads, launchers): what both sides need lives in core/."""
    bad = _violations("app", lambda m, t: not _under(t, "worker") or _under(t, ENGINE))
    assert not bad, bad


def test_worker_imports_only_app_main_from_launchers():
    """worker/ stands on core/, not on app/; the launchers alone import app.main (to serve
    it)."""
    bad = _violations("worker", lambda m, t: not _under(t, "app")
                      or (m in LAUNCHERS and t == "app.main"))
    assert not bad, bad


def test_core_imports_neither_app_nor_worker_adapters():
    """core/ is the floor both stand on: it may use the engine's pure parts (the parameter
    model for the form, the file list and atomic writes), nothing of app/ or the worker's
    adapters."""
    bad = _violations("core", lambda m, t: not _under(t, "app")
                      and (not _under(t, "worker") or _under(t, ENGINE)))
    assert not bad, bad


def test_engine_imports_only_itself():
    """The engine is a pure library: it imports nothing of core/, app/ or the adapters. (So
    no import cycle can pass through it and the rest: the cycle test below leaves it out.)"""
    bad = _violations(ENGINE, lambda m, t: _under(t, ENGINE))
    assert not bad, bad


def test_no_import_cycles():
    """No two modules of app/, core/ and worker/'s adapters import each other, directly or
    through others. Cycles inside worker/engine are tests/test_imports.py's to check; the
    engine imports nothing outside itself (test above), so none runs through it and these."""
    g = graph()
    outside = {m: frozenset(t for t in ts if not _under(t, ENGINE))
               for m, ts in g.items() if not _under(m, ENGINE)}
    cycles = [c for c in strongly_connected(outside) if len(c) > 1]
    assert not cycles, cycles
