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
the judge's lamp diameter, a panel per case, a line per design lamp) under --results;
``--chart-only`` redraws the chart from results.json.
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
    from worker.engine.checks.align import aligned_figures
    from worker.engine.design import design, plan
    from worker.engine.params import DesignParams
    from worker.engine.render.mitsuba_render import MeshScene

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
    """A panel per case and figure (rows: target / shape; columns: correlation, SSIM) against
    the judge's lamp diameter, a line per design lamp (colour), drawn with Pillow."""
    from PIL import Image, ImageDraw

    cases = list(dict.fromkeys((r["target"], r["shape"]) for r in rows))
    lamps = sorted({r["design_lamp_mm"] for r in rows})
    palette = [(40, 40, 40), (40, 90, 200), (220, 120, 20), (200, 40, 40), (30, 150, 90),
               (140, 60, 170)]
    colour = {d: palette[i % len(palette)] for i, d in enumerate(lamps)}
    dmax = max(j["diameter_mm"] for r in rows for j in r["judge"]) or 1.0
    pw, ph, m, top = 380, 220, 50, 40
    W, Hh = 2 * pw + 3 * m, top + len(cases) * (ph + m) + 10
    img = Image.new("RGB", (W, Hh), "white")
    d = ImageDraw.Draw(img)
    x = m
    d.text((m, 8), "designed for:", fill="black")
    x = m + 90
    for lamp in lamps:
        d.line([(x, 14), (x + 20, 14)], fill=colour[lamp], width=3)
        d.text((x + 24, 8), f"{lamp:g} mm" if lamp else "a point", fill=colour[lamp])
        x += 90
    for ci, case in enumerate(cases):
        for k, (key, lo, hi) in enumerate((("correlation", 0.6, 1.0), ("ssim", 0.3, 0.8))):
            x0, y0 = m + k * (pw + m), top + ci * (ph + m) + 10
            x1, y1 = x0 + pw, y0 + ph

            def xy(dm: float, v: float, x0=x0, y1=y1, lo=lo, hi=hi):
                return (x0 + pw * dm / dmax, y1 - ph * (min(max(v, lo), hi) - lo) / (hi - lo))

            d.rectangle([x0, y0, x1, y1], outline=(170, 170, 170))
            for t in range(round((hi - lo) / 0.1) + 1):  # a grid line every 0.1
                v = lo + 0.1 * t
                yv = xy(0, v)[1]
                d.line([(x0, yv), (x1, yv)], fill=(235, 235, 235))
                d.text((x0 - 34, yv - 6), f"{v:.2f}", fill="black")
            d.text((x0 + 6, y0 + 4), f"{case[0]} / {case[1]}: {key}", fill="black")
            for r in rows:
                if (r["target"], r["shape"]) != case:
                    continue
                pts = [xy(j["diameter_mm"], j[key]) for j in r["judge"]]
                c = colour[r["design_lamp_mm"]]
                d.line(pts, fill=c, width=2)
                for px, py in pts:
                    d.ellipse([px - 3, py - 3, px + 3, py + 3], fill=c)
            for j in rows[0]["judge"]:
                d.text((xy(j["diameter_mm"], lo)[0] - 6, y1 + 4), f"{j['diameter_mm']:g}",
                       fill="black")
            d.text((x0 + pw // 2 - 70, y1 + 18), "judge's lamp diameter, mm", fill="black")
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
    ap.add_argument("--chart-only", action="store_true",
                    help="redraw chart.png from --results/results.json and stop")
    a = ap.parse_args(argv)
    if a.chart_only:
        out = Path(a.results)
        chart(json.loads((out / "results.json").read_text()), out / "chart.png")
        return 0
    from benchmarks.unseen_pictures import cases_from

    cases = cases_from(ap, a.cases, PICTURES)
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
