#!/usr/bin/env python
"""The lamp chart: how the picture holds up under lamps of a size, for designs made for a
point lamp and for a disk lamp.

    python benchmarks/lamp.py [--preset standard] [--cases ring:hemisphere,star:cube]
                              [--design-lamps 0,10] [--judge-lamps 0,3,5,10,20]
                              [--verify-rays 256] [--work benchmarks/out/lamp]
                              [--results benchmarks/results-lamp]

Each case is designed afresh (``design()``, in this process) once for each of
``--design-lamps`` (``lamp_diameter_mm``; 0 is a point), then judged: the exported
``jelly.stl`` rendered by Mitsuba under a horizontal disk lamp of each of ``--judge-lamps``
at ``--verify-rays`` rays per pixel (another seed than the design's own), scored against the
target by correlation and SSIM after the best whole-picture shift and scale
(``align.aligned_figures``). Beside the judge it keeps what the design's result.json says
under its own lamp (``fidelity`` and the ``tolerance.lamp_sizes`` row of that size) and the
design's wall time. Pictures come from ``benchmarks/unseen_pictures.py`` (made when missing).

Results: results.md (the tables), results.json and chart.png (correlation and SSIM against
lamp diameter, one line per design) under --results.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

UNSEEN = ROOT / "benchmarks" / "out" / "unseen"
PICTURES = {"ring": UNSEEN / "ring.png", "star": UNSEEN / "star.png",
            "text_jelly": UNSEEN / "text_jelly.png", "camera": UNSEEN / "camera.png"}


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def run_case(name: str, shape: str, design_lamp: float, a: argparse.Namespace) -> dict:
    import numpy as np
    import trimesh

    from worker.engine import images
    from worker.engine.align import aligned_figures
    from worker.engine.design import design, plan
    from worker.engine.mitsuba_render import MeshScene
    from worker.engine.params import DesignParams

    params = DesignParams.from_preset(a.preset, shape=shape, lamp_diameter_mm=design_lamp)
    target = images.load_target(PICTURES[name])
    p = plan(target, params)
    out = Path(a.work) / f"{shape}-{name}-lamp{design_lamp:g}"
    shutil.rmtree(out, ignore_errors=True)  # a fresh design, not a resumed checkpoint
    t0 = time.perf_counter()
    result = design(target, params, out)
    wall = time.perf_counter() - t0
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    scene = MeshScene(np.asarray(jelly.vertices), np.asarray(jelly.faces), params.ior)
    judge = []
    for d in a.judge_lamps:
        img = scene.render(params.light_height_mm, p.extent_mm, p.image_hw, a.verify_rays,
                           seed=params.seed + 1000, lamp_diameter_mm=d).image
        judge.append({"diameter_mm": d, **aligned_figures(np.asarray(img, np.float64),
                                                          p.target, p.extent_mm)})
    tol = result["tolerance"]
    own = next((r for r in tol["lamp_sizes"] if r["diameter_mm"] == design_lamp), None)
    return {"target": name, "shape": shape, "design_lamp_mm": design_lamp, "judge": judge,
            "engine": {"fidelity_correlation": result["fidelity"]["correlation"],
                       "fidelity_ssim": result["fidelity"]["ssim"],
                       "lamp_sizes_row": own, "largest_lamp_mm": tol["largest_lamp_mm"]},
            "wall_s": round(wall, 1), "seconds": result["seconds"],
            "lambda": result["lambda"], "extent_mm": result["extent_mm"]}


def chart(rows: list[dict], path: Path) -> None:
    """Two panels (correlation, SSIM against lamp diameter), a line per design, with Pillow."""
    from PIL import Image, ImageDraw

    W, Hh, m = 900, 380, 50
    img = Image.new("RGB", (W, Hh), "white")
    d = ImageDraw.Draw(img)
    colours = [(200, 60, 40), (40, 90, 200), (230, 140, 20), (30, 150, 90), (140, 60, 170),
               (90, 90, 90)]
    dmax = max(j["diameter_mm"] for r in rows for j in r["judge"]) or 1.0
    panels = (("correlation", 0.4, 1.0), ("ssim", 0.0, 1.0))
    pw = (W - 3 * m) // 2
    for k, (key, lo, hi) in enumerate(panels):
        x0, y0, x1, y1 = m + k * (pw + m), 20, m + k * (pw + m) + pw, Hh - m

        def xy(dm: float, v: float, x0=x0, y0=y0, x1=x1, y1=y1, lo=lo, hi=hi):
            return (x0 + (x1 - x0) * dm / dmax,
                    y1 - (y1 - y0) * (min(max(v, lo), hi) - lo) / (hi - lo))

        d.rectangle([x0, y0, x1, y1], outline=(170, 170, 170))
        for t in range(5):
            v = lo + (hi - lo) * t / 4
            d.text((x0 - 34, xy(0, v)[1] - 6), f"{v:.2f}", fill="black")
        for j in rows[0]["judge"]:
            d.text((xy(j["diameter_mm"], lo)[0] - 6, y1 + 4), f"{j['diameter_mm']:g}",
                   fill="black")
        d.text((x0 + pw // 2 - 60, y1 + 20), f"lamp diameter, mm: {key}", fill="black")
        for i, r in enumerate(rows):
            pts = [xy(j["diameter_mm"], j[key]) for j in r["judge"]]
            c = colours[i % len(colours)]
            d.line(pts, fill=c, width=2)
            for px, py in pts:
                d.ellipse([px - 3, py - 3, px + 3, py + 3], fill=c)
            if k == 0:
                label = (f"{r['target']} / {r['shape']}, designed for "
                         + (f"{r['design_lamp_mm']:g} mm" if r["design_lamp_mm"] else "a point"))
                d.text((x1 - 250, y0 + 8 + 14 * i), label, fill=c)
    img.save(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--cases", default="ring:hemisphere,star:cube",
                    help="target:shape pairs, comma-separated")
    ap.add_argument("--design-lamps", type=_floats, default=[0.0, 10.0])
    ap.add_argument("--judge-lamps", type=_floats, default=[0.0, 3.0, 5.0, 10.0, 20.0])
    ap.add_argument("--verify-rays", type=int, default=256)
    ap.add_argument("--work", default=str(ROOT / "benchmarks" / "out" / "lamp"))
    ap.add_argument("--results", default=str(ROOT / "benchmarks" / "results-lamp"))
    a = ap.parse_args(argv)
    cases = []
    for spec in a.cases.split(","):
        name, _, shape = spec.partition(":")
        if name not in PICTURES or not shape:
            ap.error(f"bad case {spec!r}: use target:shape with a target of "
                     f"{', '.join(PICTURES)}")
        cases.append((name, shape))
    if any(not PICTURES[n].is_file() for n, _ in cases):
        from benchmarks import unseen_pictures

        unseen_pictures.main([])
    rows = []
    for name, shape in cases:
        for lamp in a.design_lamps:
            r = run_case(name, shape, lamp, a)
            rows.append(r)
            print(f"{name:6s} {shape:11s} designed for {lamp:g} mm: " + ", ".join(
                f"{j['diameter_mm']:g} mm r {j['correlation']:.3f} SSIM {j['ssim']:.3f}"
                for j in r["judge"]) + f"; engine r {r['engine']['fidelity_correlation']:.3f}"
                f", wall {r['wall_s']:.1f} s", flush=True)
    lamps = a.judge_lamps
    head = ("| target / shape | designed for | " + " | ".join(f"{d:g} mm r / SSIM" for d in lamps)
            + " | result.json fidelity r | its lamp_sizes row r | largest lamp | wall |")
    lines = [f"preset {a.preset}; judge: Mitsuba, {a.verify_rays} rays/px, of jelly.stl under "
             "a horizontal disk lamp, after the best whole-picture shift and scale", "",
             head, "|" + " --- |" * (len(lamps) + 6)]
    for r in rows:
        e = r["engine"]
        own = e["lamp_sizes_row"]
        lines.append(
            f"| {r['target']} / {r['shape']} | "
            + (f"{r['design_lamp_mm']:g} mm" if r["design_lamp_mm"] else "point") + " | "
            + " | ".join(f"{j['correlation']:.3f} / {j['ssim']:.3f}" for j in r["judge"])
            + f" | {e['fidelity_correlation']:.3f} | "
            + (f"{own['correlation']:.3f}" if own else "-")
            + f" | {e['largest_lamp_mm']} | {r['wall_s']:.0f} s |")
    md = "\n".join(lines)
    print(md)
    out = Path(a.results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    chart(rows, out / "chart.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
