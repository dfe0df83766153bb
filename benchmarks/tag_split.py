#!/usr/bin/env python
"""Where a picture + code design loses its SSIM against target.png: the picture's part and
the code's part of the extent, each scored alone.

    python benchmarks/tag_split.py DESIGN_DIR [DESIGN_DIR ...] [--seed 9004]

DESIGN_DIR is a design with a picture beside a code (``benchmarks/tags.py``'s work folder of
a ``hemisphere-picture-*`` case, or ``edible-caustics design PICTURE --tag TEXT``). Its
``jelly.stl`` is rendered over the extent as tags.py scores it (64 rays a pixel of the
design's picture, Mitsuba, its own seed). For the picture's part (the extent's -x side, up
to the code's square) and the code's part it prints the render's SSIM against target.png,
the SSIM of a perfect caustic with as many rays landing in the extent as this render's
(target.png as Poisson counts), and the part's share of the extent's light against the
target's share. A part far under its perfect score, with more than its share of the light,
holds light that the target has dark.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

RAYS_PER_PX = 64  # tags.py's render of the extent against target.png
FRESNEL = 0.95  # about the weight a ray keeps through the top (to count rays from flux)


def split(out: Path, seed: int) -> dict:
    import trimesh

    from worker.engine import images
    from worker.engine.checks.metrics import ssim
    from worker.engine.params import DesignParams
    from worker.engine.render.mitsuba_render import MeshScene, _cone_cos
    from worker.engine.tag import choose_code

    result = json.loads((out / "result.json").read_text())
    ext = tuple(float(v) for v in result["extent_mm"])
    params = DesignParams(**result["params"])
    if not params.tag:
        raise SystemExit(f"{out}: not a design with a tag")
    target = images.load_target(out / "target.png")
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    scene = MeshScene(np.asarray(jelly.vertices, np.float64),
                      np.asarray(jelly.faces, np.int64), params.ior)
    hw = target.shape
    ren = scene.render(params.light_height_mm, ext, hw, RAYS_PER_PX, seed=seed)
    omega = 2.0 * math.pi * (1.0 - _cone_cos(scene.lo, scene.hi, params.light_height_mm))
    landed = ren.flux_in_extent / (omega / ren.rays) / FRESNEL  # rays in the extent
    t = np.asarray(target, np.float64)
    img = ren.image / ren.image.mean() * t.mean()
    perfect = np.random.default_rng(seed).poisson(landed * t / t.sum()).astype(np.float64)
    x0 = choose_code(params.tag, params, ext).box_mm[0]
    col = round((x0 + ext[0] / 2) / ext[0] * hw[1])  # the code's square's first column
    row = {"design": out.name, "image_hw": list(hw),
           "rays_landed_per_px": round(landed / t.size, 1), "parts": {}}
    for name, part in (("picture", np.s_[:, :col]), ("code", np.s_[:, col:])):
        row["parts"][name] = {
            "ssim": round(ssim(img[part], t[part]), 4),
            "perfect_ssim": round(ssim(perfect[part], t[part]), 4),
            "light_share": round(float(img[part].sum() / img.sum()), 4),
            "target_share": round(float(t[part].sum() / t.sum()), 4)}
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+", type=Path)
    ap.add_argument("--seed", type=int, default=9004)
    a = ap.parse_args(argv)
    for out in a.outs:
        r = split(out, a.seed)
        print(json.dumps(r))
        for name, f in r["parts"].items():
            print(f"  {name}: SSIM {f['ssim']:.3f} (perfect with these rays "
                  f"{f['perfect_ssim']:.3f}); light {f['light_share']:.3f} of the extent's "
                  f"(target {f['target_share']:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
