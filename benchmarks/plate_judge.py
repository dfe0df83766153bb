#!/usr/bin/env python
"""The whole-plate judge: an independent Mitsuba render of a design's exported ``jelly.stl``
over the jelly's footprint plus 10 %, at the picture's own pixel pitch, as a diner sees the
plate (issue "the whole plate"):

    python benchmarks/plate_judge.py OUT_DIR [OUT_DIR ...] [--rays 4e6] [--seed 7]
        [--printed] [--lamp-mm D] [--png plate.png]

For each design folder (written by ``edible-caustics design``) it prints and returns:

* ``in_picture``: the share of the light through the jelly (every landing on the plate)
  that lands inside the picture: its extent, or for a round picture (``picture_outline``
  round) the ellipse inside the extent; ``in_extent``: inside the extent, either way;
* ``around_peak``: the 99th percentile of the light per pixel outside the picture (the render
  blurred 1 px), as a multiple of the picture's mean lit level (the mean over the extent's
  pixels where the target is brighter than half its white);
* ``ssim`` and ``correlation`` of the extent's crop against ``target.png``, blurred 1 px
  (``metrics.fidelity``), and the ceiling: the target itself blurred 1 px;
* ``landings``: how many of its rays came through the jelly onto the plate;
* ``picture_width``: the extent's width over the footprint's.

``--printed`` renders the top as printed and finished (``verify.measured_top``: the
``print`` block's layers on the 0.1 mm grid, levelled by the finish) instead of jelly.stl;
``--lamp-mm`` a disk lamp of that diameter. Its rays and seed are its own, not the
product's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

MARGIN = 0.10  # the window: the footprint plus 10 %


def window(extent_mm: tuple[float, float], image_hw: tuple[int, int],
           footprint_mm: tuple[float, float], margin: float = MARGIN
           ) -> tuple[tuple[float, float], tuple[int, int], tuple[int, int]]:
    """The plate window at the picture's pixel pitch: ((width, height) mm, (rows, columns),
    (row, column) of the extent's top-left pixel in it). The extent is centred and lies on
    whole pixels."""
    ex, ey = extent_mm
    H, W = image_hw
    px, py = ex / W, ey / H
    pc = max(0, math.ceil((footprint_mm[0] * (1 + margin) - ex) / 2 / px))
    pr = max(0, math.ceil((footprint_mm[1] * (1 + margin) - ey) / 2 / py))
    return (ex + 2 * pc * px, ey + 2 * pr * py), (H + 2 * pr, W + 2 * pc), (pr, pc)


def load(out: Path) -> tuple[dict, tuple[float, float], np.ndarray, np.ndarray, np.ndarray,
                             tuple]:
    """A design folder as the judge reads it: (params, extent mm, target.png in [0, 1],
    jelly.stl's vertices and faces, its plate ``window``)."""
    from PIL import Image

    from worker.engine.geometry.mesh import read_stl

    res = json.loads((out / "result.json").read_text())
    extent = (float(res["extent_mm"][0]), float(res["extent_mm"][1]))
    raw = np.asarray(Image.open(out / "target.png"))
    target = raw.astype(np.float64) / (65535.0 if raw.dtype == np.uint16 else 255.0)
    v, f = read_stl(out / "jelly.stl")
    foot = (float(v[:, 0].max() - v[:, 0].min()), float(v[:, 1].max() - v[:, 1].min()))
    return res["params"], extent, target, v, f, window(extent, target.shape, foot)


def judge(out: Path, rays: float = 4e6, seed: int = 7, printed: bool = False,
          lamp_mm: float | None = None, png: Path | None = None) -> dict:
    from scipy import ndimage

    from worker.engine.checks.metrics import fidelity
    from worker.engine.render.mitsuba_render import MeshScene

    prm, extent, target, v, f, (win_mm, win_hw, (r0, c0)) = load(out)
    H, W = target.shape
    lamp = float(prm.get("lamp_diameter_mm", 0.0) if lamp_mm is None else lamp_mm)
    if printed:
        from worker.engine.checks.verify import measured_top
        from worker.engine.design import plan
        from worker.engine.params import DesignParams
        from worker.engine.render.printed import top_surface

        p = plan(target, DesignParams(**prm))
        top = measured_top(v, f, p)
        scene = MeshScene(*top_surface(top, top.finished), float(prm["ior"]), outward=True)
    else:
        scene = MeshScene(v, f, float(prm["ior"]))
    spp = max(1, round(rays / (win_hw[0] * win_hw[1])))
    r = scene.render(float(prm["light_height_mm"]), win_mm, win_hw, spp, seed=seed,
                     lamp_diameter_mm=lamp)
    img = np.asarray(r.image, np.float64)
    blurred = ndimage.gaussian_filter(img, 1.0)
    crop = img[r0:r0 + H, c0:c0 + W]
    inside = np.zeros(win_hw, bool)
    inside[r0:r0 + H, c0:c0 + W] = True
    in_extent = float(img[inside].sum() / max(r.flux_on_plate, 1e-30))
    if prm.get("picture_outline") == "round":  # the picture is the ellipse inside the extent
        yy, xx = np.mgrid[0:H, 0:W]
        inside[r0:r0 + H, c0:c0 + W] = (((xx + 0.5) / W - 0.5) ** 2
                                        + ((yy + 0.5) / H - 0.5) ** 2) <= 0.25
    lit = target > 0.5 * float(target.max())
    lit_level = float(blurred[r0:r0 + H, c0:c0 + W][lit].mean())
    fid = fidelity(crop, target, blur_px=1.0)
    ceiling = fidelity(target, target, blur_px=1.0)
    figures = {
        "design": out.name,
        "shape": prm["shape"],
        "in_picture": round(float(img[inside].sum() / max(r.flux_on_plate, 1e-30)), 4),
        "in_extent": round(in_extent, 4),
        "in_window": round(float(img.sum() / max(r.flux_on_plate, 1e-30)), 4),
        "around_peak": round(float(np.percentile(blurred[~inside], 99)) / lit_level, 3),
        "ssim": round(fid["ssim"], 4), "correlation": round(fid["correlation"], 4),
        "ceiling_ssim": round(ceiling["ssim"], 4),
        "landings": round(r.flux_on_plate / r.ray_flux),
        "picture_width": round(extent[0] / float(v[:, 0].max() - v[:, 0].min()), 3),
        "rays": r.rays, "printed": printed, "lamp_mm": lamp,
    }
    if png is not None:
        save_plate(blurred, (r0, c0, H, W), png)
    return figures


def save_plate(img: np.ndarray, box: tuple[int, int, int, int], path: Path) -> None:
    """The plate as a diner sees it (the picture's lit level at 0.8 of white, brighter light
    clipped), the extent's outline dotted in grey."""
    from PIL import Image

    r0, c0, H, W = box
    level = float(np.percentile(img[r0:r0 + H, c0:c0 + W], 99)) or 1.0
    g = np.clip(img / level * 0.9, 0, 1) ** (1 / 2.2)
    out = (g * 255).astype(np.uint8)
    for rr in (r0 - 1, r0 + H):
        if 0 <= rr < out.shape[0]:
            out[rr, c0:c0 + W:4] = 110
    for cc in (c0 - 1, c0 + W):
        if 0 <= cc < out.shape[1]:
            out[r0:r0 + H:4, cc] = 110
    Image.fromarray(out).save(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+", type=Path)
    ap.add_argument("--rays", type=float, default=4e6)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--printed", action="store_true")
    ap.add_argument("--lamp-mm", type=float, default=None)
    ap.add_argument("--png", action="store_true", help="write plate.png in each folder")
    a = ap.parse_args(argv)
    for out in a.outs:
        name = "plate_printed.png" if a.printed else "plate.png"
        fig = judge(out, a.rays, a.seed, a.printed, a.lamp_mm, out / name if a.png else None)
        print(json.dumps(fig))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
