#!/usr/bin/env python
"""What issue 25's readers make of a perfect code under the judge's own rays (tags.py).

    python benchmarks/tag_read_limit.py [--preset standard] [--seeds 4] [--out FILE.json]

For each code case of tags.py, the plate as a perfect top would light it: the code's lit
modules and quiet zone lit evenly, its dark modules at ``dark`` of that level, nothing else
on the plate, on the judge's own pixel grid (tags.py's px_per_module and plate window), as
Poisson counts of all the judge's rays (tags.py: ``--rays`` 4 M over the plate image). Then
tags.py's own tone map, phone capture and readers (zxing-cpp, OpenCV), as is and from the
phone, over ``--seeds`` noise draws. dark 0 is the perfect code; 0.10 and 0.25 are the
contrast the hemisphere URL's design reaches exported and printed + finished
(results-tags/after-url/README.md). No Mitsuba.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DARK_LEVELS = (0.0, 0.10, 0.25)


def plate_image(code, plate_mm, hw, dark: float):
    """(H, W): the code's square lit (dark modules at ``dark``), the rest of the plate 0."""
    import numpy as np

    from worker.engine.tag import code_image

    h, w = hw
    px_mm = plate_mm[0] / w
    x0, y0, x1, y1 = code.box_mm
    c0 = round((x0 + plate_mm[0] / 2) / px_mm)
    r0 = round((plate_mm[1] / 2 - y1) / px_mm)
    side = round((x1 - x0) / px_mm)
    img = np.zeros(hw, np.float64)
    img[r0:r0 + side, c0:c0 + side] = dark + (1.0 - dark) * code_image(code, side)
    metered = np.zeros(hw, bool)
    metered[r0:r0 + side, c0:c0 + side] = True
    return img, metered


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from benchmarks.tags import (
        CASES,
        JUDGE_MAX_PX,
        JUDGE_PX_PER_MODULE,
        phone,
        plate_of,
        read_opencv,
        read_zxing,
        tone,
    )
    from worker.engine.design import plan
    from worker.engine.params import DesignParams
    from worker.engine.tag import choose_code, design_target

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--rays", type=float, default=4e6)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    rows = []
    for name, (shape, text, with_picture) in CASES.items():
        if with_picture or not text:
            continue
        params = DesignParams.from_preset(a.preset, shape=shape, tag=text)
        p = plan(design_target(None, params), params)
        code = choose_code(text, params, p.extent_mm)
        plate = plate_of(p.shape)
        px_mm = min(code.module_mm / JUDGE_PX_PER_MODULE, max(plate) / 256)
        px_mm = max(px_mm, max(plate) / JUDGE_MAX_PX)
        hw = (round(plate[1] / px_mm), round(plate[0] / px_mm))
        ppm = code.module_mm / px_mm
        rays = math.ceil(a.rays / (hw[0] * hw[1])) * hw[0] * hw[1]
        for dark in DARK_LEVELS:
            img, metered = plate_image(code, plate, hw, dark)
            light = img / img.sum() * rays
            reads = {"zxing as is": 0, "opencv as is": 0, "zxing phone": 0, "opencv phone": 0}
            for seed in range(a.seeds):
                counts = np.random.default_rng(seed).poisson(light).astype(np.float64)
                as_is = tone(counts, metered)
                cap = phone(as_is, ppm, seed=seed + 17)
                reads["zxing as is"] += read_zxing(as_is) == text
                reads["opencv as is"] += read_opencv(as_is) == text
                reads["zxing phone"] += read_zxing(cap) == text
                reads["opencv phone"] += read_opencv(cap) == text
            lit = float(light[metered & (img >= 0.999)].mean())
            row = {"case": name, "dark": dark, "version": code.version,
                   "module_mm": round(code.module_mm, 3), "px_per_module": round(ppm, 2),
                   "rays_per_lit_px": round(lit, 1), "seeds": a.seeds, "reads": reads,
                   "exact": sum(reads.values()), "of": 4 * a.seeds}
            rows.append(row)
            print(f"{name:18s} dark {dark:4.2f}: {row['exact']:2d}/{row['of']} exact "
                  f"({', '.join(f'{k} {v}' for k, v in reads.items())}); "
                  f"{lit:.0f} rays a lit pixel, {ppm:.1f} px a module")
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
