#!/usr/bin/env python
"""Where a design's printed picture is lost: the exported top, the same top met on the
verification's 0.1 mm grid with no layers or finish, printed raw, and printed and finished.

    python benchmarks/printed_split.py OUT_DIR [--rays-per-pixel 64]

OUT_DIR is a design's folder (result.json, jelly.stl, target.png). Each top is rendered by
Mitsuba (``render_mesh_caustic``, seed 3) over the design's extent at 128 px high, blurred
1 px, and correlated with target.png; a wide extent (a picture beside a code) is scored in
its left and right halves apart (the picture, then the code). Printed as one line a top.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main() -> int:
    import numpy as np
    import trimesh
    from PIL import Image
    from scipy.ndimage import gaussian_filter

    from worker.engine.checks.metrics import pearson
    from worker.engine.geometry.shapes import Shape
    from worker.engine.render.mitsuba_render import MeshScene
    from worker.engine.render.printed import printed_top, top_surface

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--rays-per-pixel", type=int, default=64)
    a = ap.parse_args()
    r = json.loads((a.out / "result.json").read_text())
    mesh = trimesh.load(a.out / "jelly.stl", process=False)
    v, f = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    shape = Shape.make(r["shape"]["kind"], r["shape"]["size_mm"])
    top = printed_top(v, f, shape, r["print"])
    ext = tuple(r["extent_mm"])
    h = 128
    w = int(round(h * ext[0] / ext[1]))
    target = np.asarray(Image.open(a.out / "target.png").convert("L").resize((w, h)),
                        float) / 255
    parts = ((slice(0, w // 2), slice(w // 2, w)) if w >= 2 * h - 1 else (slice(0, w),))

    def score(img: np.ndarray) -> list[float]:
        img = gaussian_filter(img, 1.0)
        return [round(float(pearson(img[:, s], target[:, s])), 3) for s in parts]

    def render(vertices: np.ndarray, faces: np.ndarray, outward: bool) -> np.ndarray:
        scene = MeshScene(vertices, faces, r["ior"], outward=outward)
        return np.asarray(scene.render(r["light_position_mm"][2], ext, (h, w),
                                       a.rays_per_pixel, seed=3).image, float)

    print("correlation with target.png" + (" (picture, code)" if len(parts) > 1 else ""))
    print(f"exported      {score(render(v, f, False))}")
    for name, z in (("grid, as is", top.designed), ("printed raw", top.raw),
                    ("finished", top.finished)):
        print(f"{name:13s} {score(render(*top_surface(top, z), True))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
