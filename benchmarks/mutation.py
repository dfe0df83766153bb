"""Mutation testing of the engine's figures and alignment and of the job contract
(``make mutate``).

Runs mutmut (its settings: ``[tool.mutmut]`` in pyproject.toml, the one place that names
the modules mutated and the tests run against them: worker/engine/checks/metrics.py and
align.py, core/contract.py, whose tests need the Redis of tests/conftest.py) from a clean
``mutants/`` folder, prints the score, and writes it with the surviving mutants to
benchmarks/results-mutation/README.md.

    .venv/bin/python benchmarks/mutation.py [--max-children 2] [--timeout 1800]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results-mutation" / "README.md"
MUTMUT = [sys.executable, "-m", "mutmut"]


def _survivors() -> list[tuple[str, str]]:
    """(mutant name, its changed line) of every surviving mutant."""
    listed = subprocess.run([*MUTMUT, "results"], cwd=ROOT, capture_output=True, text=True,
                            timeout=300).stdout
    names = [m.group(1) for m in re.finditer(r"^\s*(\S+__mutmut_\d+):\s*survived", listed, re.M)]
    out = []
    for name in names:
        diff = subprocess.run([*MUTMUT, "show", name], cwd=ROOT, capture_output=True, text=True,
                              timeout=120).stdout
        plus = [ln[1:].strip() for ln in diff.splitlines()
                if ln.startswith("+") and not ln.startswith("+++")]
        out.append((name, plus[0] if plus else "?"))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-children", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds for the whole run")
    args = ap.parse_args()
    shutil.rmtree(ROOT / "mutants", ignore_errors=True)  # no cached verdicts
    t0 = time.perf_counter()
    run = subprocess.run([*MUTMUT, "run", "--max-children", str(args.max_children)], cwd=ROOT,
                         capture_output=True, text=True, timeout=args.timeout,
                         env={**os.environ, "PYTHONHASHSEED": "0"})
    seconds = time.perf_counter() - t0
    if run.returncode != 0:
        print(run.stdout[-3000:], run.stderr[-3000:], sep="\n", file=sys.stderr)
        return run.returncode
    subprocess.run([*MUTMUT, "export-cicd-stats"], cwd=ROOT, capture_output=True, check=True,
                   timeout=300)
    stats = json.loads((ROOT / "mutants" / "mutmut-cicd-stats.json").read_text())
    killed, total = stats["killed"], stats["total"]
    score = killed / total if total else 0.0
    survivors = _survivors()
    by_function: dict[str, int] = {}
    for name, _ in survivors:
        fn = name.split("__mutmut_")[0].replace(".x_", ".")
        by_function[fn] = by_function.get(fn, 0) + 1
    version = subprocess.run([*MUTMUT, "--version"], cwd=ROOT, capture_output=True, text=True,
                             timeout=60).stdout.strip()
    try:
        import tomllib  # Python 3.11+
    except ModuleNotFoundError:  # 3.10: the settings' own words
        conf = {"only_mutate": ["the modules [tool.mutmut] names"],
                "pytest_add_cli_args_test_selection": ["its tests"]}
    else:
        conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mutmut"]
    lines = [
        "# Mutation testing: the engine's figures and alignment, and the job contract",
        "",
        "`make mutate` (benchmarks/mutation.py): mutmut's mutants of "
        f"{', '.join(conf['only_mutate'])}, each run against "
        f"{', '.join(conf['pytest_add_cli_args_test_selection'])} "
        "(`[tool.mutmut]` in pyproject.toml).",
        "",
        f"**Score: {killed} of {total} mutants killed, {100 * score:.1f} %** "
        f"({stats['survived']} survived, {stats['timeout']} timed out, "
        f"{stats['no_tests']} without tests, {stats['suspicious']} suspicious).",
        "",
        f"{version}; {args.max_children} children; {seconds:.0f} s wall on a shared 2-core "
        "machine (a figure of the load, not of the code).",
        "",
        "Read by hand (2026-12-20): most survivors in `align.align` change only the search's "
        "settings (the initial simplex, Nelder-Mead's tolerances, the FFT's padded size, "
        "the half-resolution step), which move the alignment found by less than the tests' "
        "tolerance; the `np.asarray(..., None)` ones in metrics.py are equivalent for the "
        "float64 and boolean arrays they meet there. Each survivor is listed below to judge.",
        "",
        "## Survivors by function",
        "",
        "| function | survived |",
        "| --- | --- |",
        *(f"| `{fn}` | {n} |" for fn, n in sorted(by_function.items(), key=lambda kv: -kv[1])),
        "",
        "## Each survivor (the mutated line)",
        "",
        *(f"- `{name}`: `{line}`" for name, line in survivors),
        "",
    ]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text("\n".join(lines))
    print(f"mutation score {killed}/{total} = {100 * score:.1f} % "
          f"({stats['survived']} survived) in {seconds:.0f} s; written to "
          f"{OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
