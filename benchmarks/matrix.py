#!/usr/bin/env python
"""Fidelity matrix: every starting shape x the shipped targets (or any pictures).

    python benchmarks/matrix.py [--preset standard] [--shapes cube,half_cylinder]
                                [--targets heart,text] [--pictures a.png,b.png]
                                [--verify-rays 256] [--set dark_weight=3]
                                [--work benchmarks/out/matrix]

Each cell runs ``design()`` (in this process, one after the other), then the judge: a
separate Mitsuba render of the exported ``jelly.stl`` at ``--verify-rays`` rays per pixel
(another seed than the engine's own verification), blurred by 1 px (a real lamp is not a
point), scored against the target by SSIM and correlation (both at unit mean; matrix.json
also has the figures unblurred, under "unblurred", and under "ceiling" what the target
itself scores blurred so: a perfect caustic's figure) and, for line art, by its stray light
(``metrics.stray_light``: the share of the picture's light more than 3 px from every lit
pixel of the target, unblurred). It prints one row per cell and a table, and writes
``matrix.md``, ``matrix.json`` and a picture per cell (``SHAPE-TARGET.png``: the target, the
exported jelly's caustic and the printed and finished one, each also at 5x gain, which
shows the haze) to ``--work``, and the judge's images as arrays to the cell's design folder
(``SHAPE-TARGET/judge.npz``: target, exported, finished).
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

SHAPES = ("hemisphere", "cube", "half_cylinder", "rectangular_prism")
TARGETS = {
    "heart": "examples/heart.png",
    "text": "examples/text.png",
    "gradient": "examples/gradient.png",
    "photo": "examples/photo.png",
}


def run_cell(shape: str, name: str, path: Path, a: argparse.Namespace) -> dict:
    import numpy as np
    import trimesh

    from worker.engine import images
    from worker.engine.checks.metrics import fidelity, stray_light
    from worker.engine.design import design, plan
    from worker.engine.params import DesignParams
    from worker.engine.pipeline.auto import line_art_share
    from worker.engine.render.mitsuba_render import render_mesh_caustic

    params = DesignParams.from_preset(a.preset, shape=shape, **a.overrides)
    target = images.load_target(path)
    p = plan(target, params)
    out = Path(a.work) / f"{shape}-{name}"
    shutil.rmtree(out, ignore_errors=True)  # a fresh design, not a resumed checkpoint
    t0 = time.perf_counter()
    result = design(target, params, out)
    wall = time.perf_counter() - t0
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    r = render_mesh_caustic(np.asarray(jelly.vertices, np.float64),
                            np.asarray(jelly.faces, np.int64), params.light_height_mm,
                            params.ior, p.extent_mm, p.image_hw, a.verify_rays,
                            seed=params.seed + 1000)
    image = np.asarray(r.image, np.float64)
    judge = fidelity(image, p.target, blur_px=1.0)
    ceiling = fidelity(p.target, p.target, blur_px=1.0)  # a perfect caustic under the blur
    sharp = fidelity(image, p.target)
    line_art = line_art_share(p.target) >= 0.5
    stray = round(stray_light(image, p.target), 4) if line_art else None
    balance = round(left_right(image, p.target), 3) if line_art else None
    shown = [image]
    printed = {}
    if a.printed:  # the same judge on the top as printed in the profile's layers and finished
        from worker.engine.checks.verify import verify_printed

        pv = verify_printed(np.asarray(jelly.vertices, np.float64),
                            np.asarray(jelly.faces, np.int64), p, a.verify_rays,
                            seed=params.seed + 1001)
        for stage, img in (("raw", pv.raw), ("finished", pv.finished)):
            f = fidelity(img, p.target, blur_px=1.0)
            u = fidelity(img, p.target)
            printed[stage] = {**{k: round(v, 4) for k, v in f.items()},
                              "unblurred": {k: round(v, 4) for k, v in u.items()},
                              "stray_light": round(stray_light(img, p.target), 4)
                              if line_art else None}
        shown.append(pv.finished)
    sheet(p.target, shown, Path(a.work) / f"{shape}-{name}.png")
    np.savez_compressed(out / "judge.npz", target=p.target, exported=image,
                        **({"finished": pv.finished} if a.printed else {}))
    return {"shape": shape, "target": name, "ssim": round(judge["ssim"], 4),
            "correlation": round(judge["correlation"], 4),
            "unblurred": {k: round(v, 4) for k, v in sharp.items()}, "stray_light": stray,
            "ceiling": {k: round(v, 4) for k, v in ceiling.items()},
            "left_right": balance,
            "printed": printed,
            "printer": params.printer, "wall_s": round(wall, 1),
            "seconds": result["seconds"], "extent_mm": result["extent_mm"],
            "lambda": result["lambda"], "engine_fidelity": result["fidelity"]}


def left_right(image, target) -> float:
    """The mean brightness of the target's lit pixels in the picture's left half over that
    in its right half (1 when a text is as bright on both sides)."""
    import numpy as np

    lit = target > 0.5 * float(target.max())
    half = np.arange(target.shape[1])[None, :] < target.shape[1] // 2
    return float(image[lit & half].mean() / max(float(image[lit & ~half].mean()), 1e-30))


def sheet(target, renders, path: Path) -> None:
    """One row of pictures: the target, then each render as it is and at 5x gain (each
    scaled so its 99.5th percentile is white)."""
    import numpy as np
    from PIL import Image

    from worker.engine.images import resize_to

    tiles = [np.clip(target / max(float(target.max()), 1e-12), 0, 1)]
    for img in renders:
        img = resize_to(np.asarray(img, np.float64), target.shape)
        v = img / max(float(np.percentile(img, 99.5)), 1e-12)
        tiles += [np.clip(v, 0, 1), np.clip(5 * v, 0, 1)]
    gap = np.ones((target.shape[0], 4))
    row = np.concatenate([t for tile in tiles for t in (tile, gap)][:-1], axis=1)
    Image.fromarray((row * 255).astype(np.uint8)).save(path)


def table(rows: list[dict], shapes: list[str], names: list[str]) -> str:
    """SSIM / correlation of jelly.stl (and of the top printed and finished), the stray
    light of line art (exported / printed and finished), and wall."""
    cell = {(r["shape"], r["target"]): r for r in rows}
    head = "| shape | " + " | ".join(
        f"{n}: jelly.stl SSIM / corr, printed + finished SSIM / corr, stray light, wall"
        for n in names) + " |"
    lines = [head, "|" + " --- |" * (len(names) + 1)]
    for s in shapes:
        vals = []
        for n in names:
            r = cell.get((s, n))
            if r is None:
                vals.append("-")
                continue
            fin = r["printed"].get("finished")
            pf = f"{fin['ssim']:.2f} / {fin['correlation']:.2f}" if fin else "-"
            st = ""
            if r.get("stray_light") is not None:
                fs = fin.get("stray_light") if fin else None
                st = f", stray {100 * r['stray_light']:.0f} %" + (
                    f" / {100 * fs:.0f} %" if fs is not None else "")
            vals.append(f"{r['ssim']:.2f} / {r['correlation']:.2f}, {pf}{st}, "
                        f"{r['wall_s']:.0f} s")
        lines.append(f"| {s} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--shapes", default=",".join(SHAPES))
    ap.add_argument("--targets", default=",".join(TARGETS),
                    help="names of shipped targets (empty for none)")
    ap.add_argument("--pictures", default="", help="more pictures, comma-separated paths")
    ap.add_argument("--cells", default="",
                    help="only these shape:picture pairs, comma-separated (picture names as "
                    "the targets' and the pictures' file stems)")
    ap.add_argument("--verify-rays", type=int, default=256)
    ap.add_argument("--no-printed", dest="printed", action="store_false",
                    help="skip the judge of the top as printed and finished")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON",
                    help="override a DesignParams field, e.g. --set dark_weight=3")
    ap.add_argument("--work", default=str(ROOT / "benchmarks" / "out" / "matrix"))
    a = ap.parse_args(argv)
    a.overrides = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in a.set)}
    shapes = [s for s in a.shapes.split(",") if s]
    for s in shapes:
        if s not in SHAPES:
            ap.error(f"unknown shape {s!r}; choose from {', '.join(SHAPES)}")
    pics = {n: ROOT / TARGETS[n] for n in a.targets.split(",") if n}
    pics.update({Path(q).stem: Path(q) for q in a.pictures.split(",") if q})
    Path(a.work).mkdir(parents=True, exist_ok=True)
    cells = [(s, n) for s in shapes for n in pics]
    if a.cells:
        cells = [tuple(c.split(":", 1)) for c in a.cells.split(",") if c]
        for s, n in cells:
            if s not in SHAPES or n not in pics:
                ap.error(f"bad cell {s}:{n}; shapes {', '.join(SHAPES)}, pictures "
                         f"{', '.join(pics)}")
        shapes = [s for s in SHAPES if any(c[0] == s for c in cells)]
    rows = []
    for s, n in cells:
        row = run_cell(s, n, pics[n], a)
        rows.append(row)
        fin = row["printed"].get("finished", {})
        stray = row["stray_light"]
        print(f"{s:18s} {n:10s} SSIM {row['ssim']:.3f}  corr {row['correlation']:.3f}  "
              f"printed+finished SSIM {fin.get('ssim', float('nan')):.3f}  corr "
              f"{fin.get('correlation', float('nan')):.3f}  stray light "
              f"{'-' if stray is None else f'{100 * stray:.1f} %'}  wall {row['wall_s']:.1f} s  "
              f"(ceiling SSIM {row['ceiling']['ssim']:.3f})",
              flush=True)
    md = table(rows, shapes, [n for n in pics if any(c[1] == n for c in cells)])
    print(md)
    (Path(a.work) / "matrix.md").write_text(
        f"preset {a.preset}; judge: Mitsuba render of jelly.stl, {a.verify_rays} rays/px, "
        "blurred 1 px, and the same of its top measured on a 0.1 mm grid, laid in the "
        "printer profile's layers and levelled by its finish\n\n" + md + "\n")
    (Path(a.work) / "matrix.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
