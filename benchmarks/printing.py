#!/usr/bin/env python
"""Benchmark of the printed result: what the user gets, per printer profile.

    python benchmarks/printing.py [--printers fdm-0.1,fdm-0.2,resin-0.05,resin-0.025,ideal]
                                  [--targets heart,text,gradient,photo] [--shapes hemisphere,cube]
                                  [--preset standard] [--no-lines] [--quick]
                                  [--work benchmarks/out/printing]

For every printer profile x shipped target x shape it designs the jelly for that profile
(the optimiser's last level sees the profile's layers and finish) and prints the fidelity of
the engine's own full-transport verification renders: the exported jelly.stl as designed,
its top measured on a 0.1 mm grid and printed raw in the profile's layers, and printed and
levelled by the profile's finish (SSIM and correlation against the target).

The line-width chart (``--no-lines`` skips it): a target of bright bars 0.3 to 4 mm wide on
the plate, designed per profile on the hemisphere; a bar counts as resolved in a render when
the mean light on it is at least twice the mean light in the gaps beside it. It prints the
thinnest resolved bar per stage (the poster leaves the minimum caustic line width open).

Results: benchmarks/results-printing/{results.md,results.json} (--quick: under --work).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TARGETS = ("heart", "text", "gradient", "photo")
SHAPES = ("hemisphere", "cube")
BAR_WIDTHS_MM = (0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0)
BAR_EXTENT_MM = (56.0, 28.0)
STAGES = ("designed", "raw", "finished")


def bar_target(px_per_mm: float) -> tuple[np.ndarray, list[tuple[float, int, int]]]:
    """Bright vertical bars of BAR_WIDTHS_MM with gaps of twice their width on black, over
    BAR_EXTENT_MM; returns the image and (width, first column, last column) per bar."""
    ex, ey = BAR_EXTENT_MM
    w, h = round(ex * px_per_mm), round(ey * px_per_mm)
    img = np.zeros((h, w))
    bars, x = [], 2.0
    for bw in BAR_WIDTHS_MM:
        c0, c1 = round(x * px_per_mm), max(round(x * px_per_mm) + 1, round((x + bw) * px_per_mm))
        img[round(0.15 * h):round(0.85 * h), c0:c1] = 1.0
        bars.append((bw, c0, c1))
        x += bw + max(2.0 * bw, 1.0)
    return img, bars


def resolved_mm(image: np.ndarray, bars: list[tuple[float, int, int]]) -> float | None:
    """Thinnest bar whose mean light is at least twice the mean of the gaps beside it."""
    h = image.shape[0]
    rows = slice(round(0.2 * h), round(0.8 * h))
    prof = np.asarray(image, float)[rows].mean(axis=0)
    ok = []
    for bw, c0, c1 in bars:
        gap = max(1, (c1 - c0))
        left = prof[max(0, c0 - 2 * gap):max(1, c0 - gap // 2)]
        right = prof[c1 + gap // 2:c1 + 2 * gap]
        bg = np.concatenate([left, right]).mean() if left.size + right.size else 0.0
        if prof[c0:c1].mean() >= 2.0 * max(bg, 1e-30):
            ok.append(bw)
    return min(ok) if ok else None


def linear_printed(out: Path, target: np.ndarray, r: dict) -> tuple[np.ndarray, np.ndarray]:
    """The printed raw and finished renders in flux (the PNGs are tone-mapped)."""
    import trimesh

    from worker.engine.checks.verify import verify_printed
    from worker.engine.params import DesignParams
    from worker.engine.pipeline.plan import plan

    params = DesignParams(**{k: v for k, v in r["params"].items()})
    mesh = trimesh.load(out / "jelly.stl", force="mesh")
    pv = verify_printed(np.asarray(mesh.vertices), np.asarray(mesh.faces), plan(target, params),
                        params.verify_spp, seed=params.seed + 2)
    return pv.raw, pv.finished


def design_one(target: np.ndarray, shape: str, printer: str, preset: str, out: Path,
               **extra: object) -> dict:
    from worker.engine.design import design
    from worker.engine.params import DesignParams

    params = DesignParams.from_preset(preset, shape=shape, printer=printer,
                                      verify_printed=True, dessert_px=0, **extra)
    t = time.perf_counter()
    r = design(target, params, out)
    r["_wall_s"] = time.perf_counter() - t
    return r


def main(argv: list[str] | None = None) -> int:
    from worker.engine.fabrication.printers import PRINTERS
    from worker.engine.images import load_target

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--printers", default=",".join(PRINTERS))
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--shapes", default=",".join(SHAPES))
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--no-lines", action="store_true")
    ap.add_argument("--quick", action="store_true", help="draft-size smoke run")
    ap.add_argument("--work", default=str(ROOT / "benchmarks" / "out" / "printing"))
    a = ap.parse_args(argv)
    printers = [p for p in a.printers.split(",") if p]
    for p in printers:
        if p not in PRINTERS:
            ap.error(f"unknown printer {p!r}; choose from {', '.join(PRINTERS)}")
    work = Path(a.work)
    res_dir = work / "results" if a.quick else ROOT / "benchmarks" / "results-printing"
    res_dir.mkdir(parents=True, exist_ok=True)
    extra: dict = dict(render_res=64, heightmap_res=64, mesh_res=128, iterations=60,
                       upsampling_steps=2, verify_spp=16) if a.quick else {}
    rows = []
    for shape in a.shapes.split(","):
        for name in a.targets.split(","):
            target = load_target(ROOT / "examples" / f"{name}.png")
            for printer in printers:
                r = design_one(target, shape, printer, a.preset,
                               work / f"{shape}-{name}-{printer}", **extra)
                pr = r["printed"]
                row = {"shape": shape, "target": name, "printer": printer,
                       "wall_s": round(r["_wall_s"], 1), "print": r["print"],
                       "designed": {"ssim": r["fidelity"]["ssim"],
                                    "correlation": r["fidelity"]["correlation"]},
                       "raw": pr["raw"], "finished": pr["finished"],
                       "optimizer_vs_finished": r["optimizer_vs_mesh"]["vs_printed_finished"]}
                rows.append(row)
                print(f"{shape:10s} {name:8s} {printer:11s} "
                      + " ".join(f"{s}: r {row[s]['correlation']:.3f} ssim {row[s]['ssim']:.3f}"
                                 for s in STAGES) + f"  ({row['wall_s']:.0f} s)", flush=True)
    lines = []
    if not a.no_lines:
        px_per_mm = (64 if a.quick else 256) / BAR_EXTENT_MM[0]
        target, bars = bar_target(px_per_mm)
        for printer in printers:
            out = work / f"lines-{printer}"
            r = design_one(target, "hemisphere", printer, a.preset, out,
                           extent_mm=BAR_EXTENT_MM, **extra)
            got = {"designed": np.load(out / "caustic.npy")}
            got["raw"], got["finished"] = linear_printed(out, target, r)
            row = {"printer": printer, **{s: resolved_mm(got[s], bars) for s in STAGES}}
            lines.append(row)
            print(f"lines {printer:11s} thinnest resolved bar (mm): "
                  + " ".join(f"{s} {row[s]}" for s in STAGES), flush=True)
    (res_dir / "results.json").write_text(json.dumps({"rows": rows, "lines": lines}, indent=1))
    md = ["| shape | target | printer | designed r / SSIM | raw r / SSIM | finished r / SSIM |"
          " wall s |", "|---|---|---|---|---|---|---|"]
    md += [f"| {r['shape']} | {r['target']} | {r['printer']} | "
           + " | ".join(f"{r[s]['correlation']:.3f} / {r[s]['ssim']:.3f}" for s in STAGES)
           + f" | {r['wall_s']:.0f} |" for r in rows]
    if lines:
        md += ["", "Thinnest resolved caustic line on the plate (mm), hemisphere:", "",
               "| printer | designed | raw | finished |", "|---|---|---|---|"]
        md += [f"| {r['printer']} | {r['designed']} | {r['raw']} | {r['finished']} |"
               for r in lines]
    (res_dir / "results.md").write_text("\n".join(md) + "\n")
    print(f"wrote {res_dir / 'results.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
