#!/usr/bin/env python
"""The admission estimate against what a design really costs.

    python benchmarks/admission.py [--forms NAME ...] [--picture PNG] [--out FILE.json]

For each form (a preset, or a preset with a few fields changed) it prints the estimate that
``POST /api/jobs`` admits a job by (``worker.engine.pipeline.cost.estimate``: seconds on an idle
2-core machine, peak memory, stored bytes) beside the measured figures of a whole design run
as ``python -m worker.cli design`` in a fresh process: wall time, peak RSS (``wait4``) and the
bytes of the files it leaves, and their ratios. The estimate should hold within +-30 %.

The forms here are the presets and extreme-but-allowed forms made small enough for a shared
2-core machine: the issue's hours-long form (heightmap_res 2048, no upsampling, 100000
iterations) at 40 iterations shows the per-iteration cost of a 2048^2 heightmap; the
large-mesh form at mesh_res 1024 the per-vertex memory and storage. Timings taken on a loaded
machine run slow: say so with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

QUICK = {"verify_printed": "false", "dessert_px": "0"}
FORMS: dict[str, dict[str, str]] = {
    "draft": {"preset": "draft"},
    "standard": {"preset": "standard"},
    "fine": {"preset": "fine"},
    # the hours-long form, with fewer iterations: what one iteration of it costs
    "big-heightmap": {"preset": "draft", "heightmap_res": "2048", "upsampling_steps": "0",
                      "iterations": "40", "render_res": "64", "spp": "1", "mesh_res": "96",
                      **QUICK},
    "big-heightmap-ckpt": {"preset": "draft", "heightmap_res": "1024", "upsampling_steps": "0",
                           "iterations": "40", "checkpoint_every": "1", "render_res": "64",
                           "spp": "1", "mesh_res": "96", **QUICK},
    # the 8 GB form at half the mesh side: memory and stored bytes per vertex
    "big-mesh": {"preset": "draft", "mesh_res": "1024", **QUICK},
    "many-rays": {"preset": "draft", "render_res": "512", "spp": "16", "iterations": "40",
                  **QUICK},
}
CLI_FLAGS = {"preset": "--preset"}


def estimate(form: dict[str, str], picture: Path) -> dict[str, float]:
    from core.form import build_params
    from worker.engine.images import load_target
    from worker.engine.pipeline.cost import estimate as cost
    from worker.engine.pipeline.plan import plan

    p = plan(load_target(picture.read_bytes()), build_params(dict(form)))
    c = cost(p)
    return {"seconds": c.seconds, "memory_gb": c.memory_bytes / 1e9,
            "stored_mb": c.stored_bytes / 1e6}


def measure(form: dict[str, str], picture: Path, work: Path) -> dict[str, float]:
    out = work / f"run-{time.monotonic_ns()}"
    cmd = [sys.executable, "-m", "worker.cli", "design", str(picture), "--out", str(out),
           "--quiet"]
    for k, v in form.items():
        flag = f"--{k.replace('_', '-')}"
        if v in ("true", "false"):  # a boolean: --flag / --no-flag
            cmd.append(flag if v == "true" else f"--no-{flag[2:]}")
        else:
            cmd += [flag, v]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if os.waitstatus_to_exitcode(status) not in (0, 3):  # 3: a check failed, files written
        raise SystemExit(f"design failed: {' '.join(cmd)}\n{err[-2000:]}")
    stored = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    result = json.loads((out / "result.json").read_text()) if (out / "result.json").is_file() \
        else {}
    shutil.rmtree(out, ignore_errors=True)
    return {"seconds": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
            "memory_gb": usage.ru_maxrss * 1024 / 1e9,
            "stored_mb": stored / 1e6, "stages": result.get("seconds", {})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--forms", nargs="*", default=list(FORMS), choices=list(FORMS))
    ap.add_argument("--picture", default=str(ROOT / "examples" / "heart.png"))
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    ap.add_argument("--measured", default=None, help="take the measured figures from this "
                    "earlier --out file (estimates only: after a change of the model)")
    a = ap.parse_args()
    picture = Path(a.picture).resolve()
    earlier = ({r["form"]: r["measured"] for r in json.loads(Path(a.measured).read_text())}
               if a.measured else {})
    rows = []
    with tempfile.TemporaryDirectory(prefix="admission-") as tmp:
        for name in a.forms:
            est = estimate(FORMS[name], picture)
            got = earlier.get(name) or measure(FORMS[name], picture, Path(tmp))
            row = {"form": name, "fields": FORMS[name], "estimate": est, "measured": got,
                   "ratio": {k: round(got[k] / est[k], 3) if est[k] else None
                             for k in ("seconds", "memory_gb", "stored_mb")}}
            rows.append(row)
            if a.out:  # as it goes: a long run keeps what it measured
                Path(a.out).write_text(json.dumps(rows, indent=1))
            cpu = f", cpu {got['cpu_s']:.1f} s" if "cpu_s" in got else ""
            print(f"{name:20s} time {est['seconds']:8.1f} s est / {got['seconds']:8.1f} s "
                  f"({row['ratio']['seconds']}{cpu})  memory {est['memory_gb']:5.2f} / "
                  f"{got['memory_gb']:5.2f} GB ({row['ratio']['memory_gb']})  stored "
                  f"{est['stored_mb']:7.1f} / {got['stored_mb']:7.1f} MB "
                  f"({row['ratio']['stored_mb']})", flush=True)
    ref = next((r for r in rows if r["form"] == "standard"), None)
    if ref is not None and ref["ratio"]["seconds"]:
        # a loaded machine runs every stage slower alike: time ratios over standard's
        k = ref["ratio"]["seconds"]
        print(f"time ratios over standard's ({k}), i.e. on this machine's speed now:")
        for r in rows:
            r["ratio"]["seconds_over_standard"] = round(r["ratio"]["seconds"] / k, 3)
            print(f"  {r['form']:20s} {r['ratio']['seconds_over_standard']}")
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
