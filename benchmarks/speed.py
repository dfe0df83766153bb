#!/usr/bin/env python
"""Where a design's time goes: whole-process runs of the CLI, medians per stage.

    python benchmarks/speed.py [--runs 3] [--picture benchmarks/out/unseen/ring.png]
                               [--shape hemisphere] [--preset standard]
                               [--tree /path/to/another/checkout ...] [--out FILE.json]

Each run is ``python -m worker.cli design PICTURE --shape SHAPE --preset PRESET --out DIR
--quiet`` in a fresh folder, as a user runs it: a new process, Python's and Mitsuba's start
included. With ``--tree`` (a checkout of another commit, e.g. a ``git worktree``) the trees
take turns run by run (this one first), so that a machine whose speed drifts treats them
alike. It prints, per tree, the median over the runs of the whole process's wall time, its
CPU time (user + system, every thread) and peak RSS (``wait4``), and of each stage's wall
time as the design's result.json records it, with the best run's wall time; and the design's
own figures (its verification's SSIM and correlation, the dessert present or not).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("start", "init", "optimize", "export", "verify", "verify_printed", "dessert",
          "tolerance")


def one_run(tree: Path, a: argparse.Namespace, work: Path) -> dict:
    out = work / f"run-{time.monotonic_ns()}"
    python = tree / ".venv" / "bin" / "python"
    if not python.exists():
        python = Path(sys.executable)
    cmd = [str(python), "-m", "worker.cli", "design", str(Path(a.picture).resolve()),
           "--shape", a.shape, "--preset", a.preset, "--out", str(out), "--quiet"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"design failed in {tree}:\n{err[-2000:]}")
    result = json.loads((out / "result.json").read_text())
    row = {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
           "peak_mib": usage.ru_maxrss / 1024.0,
           "stages": {k: result["seconds"].get(k) for k in STAGES},
           "ssim": result["fidelity"]["ssim"], "correlation": result["fidelity"]["correlation"],
           "dessert": (out / "dessert.png").is_file()}
    shutil.rmtree(out, ignore_errors=True)
    return row


def summary(rows: list[dict]) -> dict:
    med = statistics.median
    return {"runs": len(rows), "best_wall_s": round(min(r["wall_s"] for r in rows), 2),
            "wall_s": round(med(r["wall_s"] for r in rows), 2),
            "cpu_s": round(med(r["cpu_s"] for r in rows), 2),
            "peak_mib": round(med(r["peak_mib"] for r in rows)),
            "stages": {k: round(med(r["stages"][k] for r in rows if r["stages"][k] is not None),
                                2) if any(r["stages"][k] is not None for r in rows) else None
                       for k in STAGES},
            "ssim": [r["ssim"] for r in rows], "correlation": [r["correlation"] for r in rows],
            "dessert_every_run": all(r["dessert"] for r in rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--picture", default=str(ROOT / "benchmarks/out/unseen/ring.png"))
    ap.add_argument("--shape", default="hemisphere")
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--tree", action="append", default=[],
                    help="another checkout to time in turn with this one")
    ap.add_argument("--out", default="", help="write the summaries here as JSON")
    a = ap.parse_args(argv)
    if not Path(a.picture).is_file():
        if "unseen" in a.picture:
            subprocess.run([sys.executable, str(ROOT / "benchmarks/unseen_pictures.py")],
                           check=True, stdout=subprocess.DEVNULL)
        if not Path(a.picture).is_file():
            ap.error(f"no picture at {a.picture}")
    trees = [ROOT] + [Path(t).resolve() for t in a.tree]
    rows: dict[Path, list[dict]] = {t: [] for t in trees}
    with tempfile.TemporaryDirectory(prefix="speed-") as tmp:
        for k in range(a.runs):
            for t in trees:
                r = one_run(t, a, Path(tmp))
                rows[t].append(r)
                print(f"run {k + 1} {t}: {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU, "
                      f"{r['peak_mib']:.0f} MiB", flush=True)
    out = {str(t): summary(rs) for t, rs in rows.items()}
    print(f"\n{a.preset}, {Path(a.picture).name} on the {a.shape}, whole process, "
          f"medians of {a.runs} runs")
    print("| tree | best wall s | wall s | CPU s | peak MiB | "
          + " | ".join(STAGES) + " |")
    print("|" + " --- |" * (5 + len(STAGES)))
    for t, s in out.items():
        print(f"| {Path(t).name} | {s['best_wall_s']} | {s['wall_s']} | {s['cpu_s']} | "
              f"{s['peak_mib']} | " + " | ".join("-" if s["stages"][k] is None
                                                 else f"{s['stages'][k]:.2f}" for k in STAGES)
              + " |")
    for t, s in out.items():
        print(f"{Path(t).name}: SSIM {s['ssim']}, correlation {s['correlation']}, "
              f"dessert.png in every run: {s['dessert_every_run']}")
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
