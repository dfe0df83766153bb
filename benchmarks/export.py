#!/usr/bin/env python
"""Stage times of the export: the jelly mesh, its STL, the mold and its STL, the print files.

    python benchmarks/export.py [--shape hemisphere] [--mesh-res 512] [--repeat 3]
                                [--printer fdm-0.1] [--no-route]

The jelly is a standard-size one: a (256, 256) heightmap of N(0, 1) mm clipped to +-3 mm on
the default shape at ``--mesh-res`` (512: about 500 k triangles on the hemisphere). Each
stage is timed ``--repeat`` times and the best is printed (the machine is shared).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # this checkout's engine, not an installed one
    sys.path.insert(0, str(ROOT))

from worker.engine.fabrication.mold import build_mold  # noqa: E402
from worker.engine.geometry.mesh import build_jelly_mesh, write_stl  # noqa: E402
from worker.engine.geometry.shapes import Shape  # noqa: E402


def best_of(fn, repeat: int) -> tuple[tuple[float, float], object]:
    """(best wall seconds, best CPU seconds of this process) over ``repeat`` runs, and the
    output. The CPU time is the steadier figure on a shared machine."""
    best, cpu, out = float("inf"), float("inf"), None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return (best, cpu), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shape", default="hemisphere")
    ap.add_argument("--mesh-res", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--printer", default="fdm-0.1")
    ap.add_argument("--no-route", action="store_true", help="skip the print files")
    a = ap.parse_args()

    shape = Shape.make(a.shape)
    h = np.random.default_rng(0).normal(0.0, 1.0, (256, 256)).clip(-3.0, 3.0)
    rows: list[tuple[str, tuple[float, float]]] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        t, jelly = best_of(lambda: build_jelly_mesh(shape, h, a.mesh_res), a.repeat)
        rows.append(("build_jelly_mesh", t))
        t, _ = best_of(lambda: write_stl(jelly, out / "jelly.stl"), a.repeat)
        rows.append(("write_stl(jelly)", t))
        t, mold = best_of(lambda: build_mold(jelly), a.repeat)
        rows.append(("build_mold", t))
        t, _ = best_of(lambda: write_stl(mold, out / "mold.stl"), a.repeat)
        rows.append(("write_stl(mold)", t))
        if not a.no_route:
            from worker.engine.fabrication.printers import get_printer
            from worker.engine.fabrication.route import write_print_files

            prof = get_printer(a.printer)
            t, _ = best_of(lambda: write_print_files(jelly, shape, prof, out), a.repeat)
            rows.append((f"write_print_files({a.printer})", t))
    print(f"{a.shape}, mesh_res {a.mesh_res}: jelly {len(jelly.faces)} triangles, "
          f"mold {len(mold.faces)} triangles; best of {a.repeat}")
    print(f"  {'stage':<32s} {'wall s':>7s} {'cpu s':>7s}")
    for name, (t, c) in rows:
        print(f"  {name:<32s} {t:7.3f} {c:7.3f}")
    core = [r for name, r in rows if not name.startswith("write_print_files")]
    print(f"  {'export (mesh + mold + 2 STL)':<32s} {sum(r[0] for r in core):7.3f} "
          f"{sum(r[1] for r in core):7.3f}")


if __name__ == "__main__":
    main()
