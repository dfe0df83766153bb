"""docs/architecture.md is kept true: every module and name it gives in backticks imports,
and every file its pictures name exists."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"
NAMED = re.compile(r"`((?:app|core|worker)(?:\.[a-z_]+)*)(?::([A-Za-z_]+))?`")
FILE = re.compile(r"(?<![\w/.])((?:[a-z_]+/)*[a-z_]+\.py)\b")


def unimportable(text: str) -> tuple[int, list[str]]:
    """How many ``module`` / ``module:name`` the text gives in backticks, and those that do
    not import."""
    named = sorted(set(NAMED.findall(text)))
    bad = []
    for module, attr in named:
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            bad.append(f"{module}: {exc}")
            continue
        if attr and not hasattr(mod, attr):
            bad.append(f"{module}:{attr}")
    return len(named), bad


def missing_files(text: str) -> tuple[int, list[str]]:
    """How many ``path.py`` the text names, and those that are no file of the project (a
    path may be given from any folder down, e.g. ``pipeline/ot.py``)."""
    files = {p.relative_to(ROOT).as_posix() for top in ("app", "core", "worker", "tests")
             for p in (ROOT / top).rglob("*.py")}
    named = sorted(set(FILE.findall(text)))
    return len(named), [n for n in named
                        if not any(f == n or f.endswith("/" + n) for f in files)]


def test_every_named_module_and_name_imports():
    count, bad = unimportable(DOC.read_text())
    assert count >= 25 and not bad, (count, bad)  # the contracts table, the rooms' prose


def test_every_file_in_the_pictures_exists():
    count, bad = missing_files(DOC.read_text())
    assert count >= 15 and not bad, (count, bad)


def test_the_checks_see_what_has_moved():
    assert unimportable("`worker.engine.metrics` and `core.contract:NOWHERE` and "
                        "`core.contract:STATUS_FILE`") == (3, [
                            "core.contract:NOWHERE",
                            "worker.engine.metrics: No module named 'worker.engine.metrics'"])
    assert missing_files("  pipeline/ot.py the start, engine/ot.py, app/core/config.py") == (
        3, ["app/core/config.py", "engine/ot.py"])
