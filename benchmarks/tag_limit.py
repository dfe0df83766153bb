#!/usr/bin/env python
"""What a perfect caustic scores under issue 25's picture + code judge (tags.py).

    python benchmarks/tag_limit.py [--preset standard] [--out FILE.json]

tags.py scores a picture with a code by rendering ``jelly.stl`` over the picture's extent at
its own pixel grid with 64 rays a pixel and taking SSIM and correlation of that render (raw,
and blurred 1 px) against the product's composed ``target.png``. A perfect top would put
every ray on the target's own light: its render is the target as Poisson counts at 64 rays a
pixel on average (more rays than any real top lands in the extent). This script scores that
perfect render, noise-free and with the judge's shot noise, for each picture + code case,
over several noise seeds. No Mitsuba: the composed target (``tag.design_target``) and the
product's own figures (``checks.metrics.fidelity``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

JUDGE_RAYS_PER_PX = 64  # tags.py's render of the extent against target.png
SEEDS = 8


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from benchmarks.tags import CASES, PICTURE
    from worker.engine import images
    from worker.engine.checks.metrics import fidelity
    from worker.engine.design import plan
    from worker.engine.params import DesignParams
    from worker.engine.tag import design_target

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    rows = []
    for name, (shape, text, with_picture) in CASES.items():
        if not (with_picture and text):
            continue
        params = DesignParams.from_preset(a.preset, shape=shape, tag=text)
        target = design_target(images.load_target(PICTURE), params)
        p = plan(target, params)
        t = images.resize_to(target, p.image_hw)  # what tags.py scores against
        light = t / t.mean()
        row = {"case": name, "image_hw": list(p.image_hw), "rays_per_px": JUDGE_RAYS_PER_PX,
               "noise_free": {k: round(v, 4) for k, v in fidelity(light, t).items()},
               "noise_free_blur1px": {k: round(v, 4)
                                      for k, v in fidelity(light, t, blur_px=1.0).items()}}
        for blur in (0.0, 1.0):
            figs = []
            for seed in range(SEEDS):
                counts = np.random.default_rng(seed).poisson(light * JUDGE_RAYS_PER_PX)
                figs.append(fidelity(counts.astype(np.float64), t, blur_px=blur))
            key = "shot_noise" + ("_blur1px" if blur else "")
            row[key] = {k: round(float(np.mean([f[k] for f in figs])), 4)
                        for k in ("ssim", "correlation")}
        rows.append(row)
        print(f"{name}: {p.image_hw[1]}x{p.image_hw[0]} px; perfect caustic, noise-free "
              f"SSIM {row['noise_free']['ssim']:.3f}; at {JUDGE_RAYS_PER_PX} rays a pixel "
              f"SSIM {row['shot_noise']['ssim']:.3f} / r {row['shot_noise']['correlation']:.3f}, "
              f"blurred 1 px {row['shot_noise_blur1px']['ssim']:.3f} / "
              f"{row['shot_noise_blur1px']['correlation']:.3f}")
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
