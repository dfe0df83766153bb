#!/usr/bin/env python
"""What the whole-plate judge's own ray noise costs a design, and what it leaves a perfect
caustic (issue "the whole plate": a goal read against a ceiling must know the judge's).

    python benchmarks/judge_noise.py OUT_DIR [OUT_DIR ...] [--rays 4e6] [--truth-rays 64e6]

For each design folder (written by ``edible-caustics design``) it renders ``jelly.stl`` as
``plate_judge.py`` does (the footprint plus 10 %, the picture's pixel pitch, ``--rays``
light paths) with the judge's seed 7 and with seed 8, and once with ``--truth-rays``, and
prints:

* ``judge``: SSIM / correlation of the seed-7 render's picture, blurred 1 px, against
  ``target.png`` (the judge's own figures);
* ``truth``: the same of the ``--truth-rays`` render: the same top with a sixteenth of the
  noise, nearer what a diner sees under a real lamp;
* ``noise``: the judge's ray noise, the standard deviation of the two seeds' difference over
  the square root of two (each render blurred 1 px at unit mean over the picture), over the
  picture's flat pixels (the target's local standard deviation in 7 x 7 pixels under 0.02
  of its mean) and over all of it;
* ``ceiling``: the target blurred 1 px (``metrics.ceiling``, a perfect caustic without
  noise) and ``noisy_ceiling``: the same with this judge's noise added, the two seeds'
  difference over the square root of two, scaled pixel by pixel as shot noise is (by the
  square root of the target's level over the render's, blurred 3 px): what a perfect
  caustic scores under this judge if its top scatters the judge's rays as this design's
  does (a designed top's facets, each crossed by a few of the judge's rays, scatter them
  more than a flat top does: benchmarks/results-plate/noise.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

FLAT_SD = 0.02  # a flat pixel: the target's local sd (7 x 7, at unit mean) under this


def with_judge_noise(perfect: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``perfect`` (at unit mean) with the ray noise of two renders ``a`` and ``b`` of one
    top (two seeds) added: their difference at unit mean over the square root of two,
    scaled pixel by pixel as shot noise is, by the square root of ``perfect``'s level over
    the renders' (blurred 3 px)."""
    from scipy import ndimage

    a_u, b_u = a / a.mean(), b / b.mean()
    level = np.sqrt(np.clip(perfect, 1e-6, None)
                    / np.clip(ndimage.gaussian_filter(0.5 * (a_u + b_u), 3.0), 1e-6, None))
    return perfect + (a_u - b_u) / np.sqrt(2.0) * level


def measure(out: Path, rays: float = 4e6, truth_rays: float = 64e6) -> dict:
    from plate_judge import load
    from scipy import ndimage

    from worker.engine.checks.metrics import (
        JUDGE_BLUR_PX,
        ceiling,
        judged,
        pearson,
        ssim,
        unit_mean,
    )
    from worker.engine.render.mitsuba_render import MeshScene

    prm, _, target, v, f, (win_mm, win_hw, (r0, c0)) = load(out)
    H, W = target.shape
    scene = MeshScene(v, f, float(prm["ior"]))

    def picture(n_rays: float, seed: int) -> np.ndarray:
        spp = max(1, round(n_rays / (win_hw[0] * win_hw[1])))
        r = scene.render(float(prm["light_height_mm"]), win_mm, win_hw, spp, seed=seed)
        return judged(np.asarray(r.image, np.float64)[r0:r0 + H, c0:c0 + W])

    a, b, truth = picture(rays, 7), picture(rays, 8), picture(truth_rays, 7)
    t = unit_mean(target)
    noise = (a / a.mean() - b / b.mean()) / np.sqrt(2.0)
    m = ndimage.uniform_filter(t, 7)
    flat = np.sqrt(np.maximum(ndimage.uniform_filter(t * t, 7) - m * m, 0.0)) < FLAT_SD
    noisy = with_judge_noise(ndimage.gaussian_filter(t, JUDGE_BLUR_PX), a, b)
    return {
        "design": out.name,
        "judge": {"ssim": round(ssim(a, target), 4), "correlation": round(pearson(a, target), 4)},
        "truth": {"ssim": round(ssim(truth, target), 4),
                  "correlation": round(pearson(truth, target), 4), "rays": truth_rays},
        "noise": {"flat": round(float(noise[flat].std()), 4) if flat.any() else None,
                  "all": round(float(noise.std()), 4), "flat_share": round(float(flat.mean()), 3)},
        "ceiling": ceiling(target),
        "noisy_ceiling": {"ssim": round(ssim(noisy, target), 4),
                          "correlation": round(pearson(noisy, target), 4)},
        "rays": rays,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+", type=Path)
    ap.add_argument("--rays", type=float, default=4e6)
    ap.add_argument("--truth-rays", type=float, default=64e6)
    a = ap.parse_args(argv)
    for out in a.outs:
        if not (out / "result.json").is_file() or not (out / "jelly.stl").is_file():
            print(f"{out}: not a design folder (no result.json and jelly.stl)", file=sys.stderr)
            return 2
        print(json.dumps(measure(out, a.rays, a.truth_rays)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
