#!/usr/bin/env python
"""How much of the light any top could send into the picture, or onto its strokes: an upper
bound from the jelly's thickness (issue "the whole plate", "the physics").

    python benchmarks/plate_limit.py [--pictures ring,text_jelly,cat] [--turn-deg 40]

Inside the jelly (n = 1.35) a refracted ray is turned at most about ``turn`` degrees from
the vertical, so light entering the top at (x, y), where the jelly is z(x, y) thick, lands
within z tan(turn) of (x, y). Each sample of the footprint carries the flux the lamp
delivers there (``ot.source_flux``: the undisplaced top's irradiance and area element)
times the Fresnel transmittance at its incidence; it *can* reach a region if that disk
meets it. The shares printed are of the transmitted flux: into the picture's extent (its
default, or ``--extent``), and onto the picture's lit pixels (brighter than half its white).
Both are bounds: a real top must also send the rest of the picture its light.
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
sys.path.insert(0, str(ROOT / "benchmarks"))


def reachable(shape_kind: str, picture: np.ndarray, turn_deg: float = 40.0,
              extent: tuple[float, float] | None = None, n: int = 400,
              ior: float = 1.35, light_mm: float = 300.0) -> dict[str, float]:
    from scipy import ndimage

    from worker.engine.geometry.shapes import Shape
    from worker.engine.pipeline.ot import source_flux

    shape = Shape.make(shape_kind, None)
    H, W = picture.shape
    ex, ey = extent or shape.default_extent(W / H)
    hx, hy = shape.half_extents
    xs = np.linspace(-hx, hx, n)
    ys = np.linspace(hy, -hy, max(2, round(n * hy / hx)))
    X, Y = np.meshgrid(xs, ys)
    flux = source_flux(shape, light_mm, X, Y)
    z0, nrm = shape.top(X, Y)
    # Fresnel transmittance at the incidence of the lamp's ray on the undisplaced top
    D = np.stack([X, Y, z0 - light_mm], -1)
    D /= np.linalg.norm(D, axis=-1, keepdims=True)
    ci = np.clip(-np.einsum("...k,...k", D, nrm), 0, 1)
    ct = np.sqrt(np.clip(1 - (1 - ci**2) / ior**2, 0, 1))
    rs = (ci - ior * ct) / (ci + ior * ct)
    rp = (ior * ci - ct) / (ior * ci + ct)
    flux = flux * (1 - 0.5 * (rs**2 + rp**2))
    reach = np.maximum(z0, 0.0) * math.tan(math.radians(turn_deg))
    # distance from each footprint point to the extent rectangle, and to the lit pixels
    d_ext = np.hypot(np.maximum(np.abs(X) - ex / 2, 0), np.maximum(np.abs(Y) - ey / 2, 0))
    lit = picture > 0.5 * picture.max()
    d_px = ndimage.distance_transform_edt(~lit, sampling=(ey / H, ex / W))
    col = np.clip(((X + ex / 2) / ex * W).astype(int), 0, W - 1)
    row = np.clip(((ey / 2 - Y) / ey * H).astype(int), 0, H - 1)
    d_lit = np.where(d_ext > 0, d_ext + d_px[row, col], d_px[row, col])
    total = flux.sum()
    return {"shape": shape_kind, "extent_mm": [round(ex, 1), round(ey, 1)],
            "picture_width": round(ex / shape.width_mm, 3),
            "can_reach_picture": round(float(flux[d_ext <= reach].sum() / total), 3),
            "can_reach_strokes": round(float(flux[d_lit <= reach].sum() / total), 3)}


def main(argv: list[str] | None = None) -> int:
    from PIL import Image
    from plate import make_pictures

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pictures", default="ring,text_jelly,cat")
    ap.add_argument("--shapes", default="hemisphere,cube,rectangular_prism")
    ap.add_argument("--turn-deg", type=float, default=40.0)
    ap.add_argument("--extent", default=None, help="WxH mm instead of the default")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out" / "plate")
    a = ap.parse_args(argv)
    pics = make_pictures(a.out / "pictures")
    extent = tuple(float(v) for v in a.extent.split("x")) if a.extent else None
    for name in a.pictures.split(","):
        pic = np.asarray(Image.open(pics[name]).convert("L"), np.float64) / 255
        for kind in a.shapes.split(","):
            print(json.dumps({"picture": name, **reachable(kind, pic, a.turn_deg, extent)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
