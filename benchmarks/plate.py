#!/usr/bin/env python
"""The whole plate per shape and kind of picture: designs each case with the CLI (a whole
process, as a user runs it) and judges its ``jelly.stl`` with ``plate_judge`` (an
independent 4M-ray render over the footprint plus 10 %): the share of the light in the
picture, the peak around it, SSIM and correlation on the picture, and the same as printed
and finished with ``--printed``.

    python benchmarks/plate.py [--cases ring:hemisphere,cat:hemisphere:round,...]
        [--preset standard] [--printed] [--out benchmarks/out/plate] [--extra "--seed 1"]

Pictures are ``unseen_pictures``' (ring, star, text_jelly, text_love, camera, astronaut)
and scikit-image's cat (chelsea) and coffee, made on the spot. Prints a Markdown table and
writes it with each plate's picture to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

DEFAULT_CASES = ("ring:hemisphere,star:hemisphere,text_jelly:hemisphere,cat:hemisphere,"
                 "camera:hemisphere,coffee:hemisphere,text_jelly:cube,cat:cube,"
                 "text_jelly:rectangular_prism,cat:rectangular_prism,"
                 "ring:hemisphere:round,cat:hemisphere:round")


def make_pictures(folder: Path) -> dict[str, Path]:
    import numpy as np
    import skimage.color
    import skimage.data
    from PIL import Image
    from unseen_pictures import pictures

    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, img in pictures().items():
        out[name] = folder / f"{name}.png"
        img.save(out[name])
    for name, rgb in (("cat", skimage.data.chelsea()), ("coffee", skimage.data.coffee())):
        out[name] = folder / f"{name}.png"
        grey = (skimage.color.rgb2gray(rgb) * 255).astype(np.uint8)
        Image.fromarray(grey).save(out[name])
    return out


def main(argv: list[str] | None = None) -> int:
    from plate_judge import judge

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=DEFAULT_CASES)
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--printed", action="store_true", help="also judge as printed")
    ap.add_argument("--extra", default="", help="more CLI arguments for every design")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out" / "plate")
    a = ap.parse_args(argv)
    pics = make_pictures(a.out / "pictures")
    rows = []
    for case in a.cases.split(","):
        name, _, rest = case.partition(":")
        shape, _, outline = rest.partition(":")
        if name not in pics or not shape or outline not in ("", "round", "rectangle"):
            ap.error(f"bad case {case!r}: use picture:shape[:round] with a picture of "
                     f"{', '.join(pics)}")
        out = a.out / (f"{name}-{shape}" + (f"-{outline}" if outline else ""))
        cmd = [sys.executable, "-m", "worker.cli", "design", str(pics[name]), "--shape", shape,
               "--preset", a.preset, "--out", str(out), "--quiet", "--force",
               *(["--picture-outline", outline] if outline else []), *shlex.split(a.extra)]
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        row = {**judge(out, png=out / "plate.png"), "case": case, "wall_s": round(wall, 1)}
        if a.printed:
            pr = judge(out, printed=True, png=out / "plate_printed.png")
            row.update(printed_ssim=pr["ssim"], printed_correlation=pr["correlation"],
                       printed_in_picture=pr["in_picture"])
        rows.append(row)
        print(json.dumps(row), flush=True)
    head = ("| case | in picture | around, peak | SSIM / r | ceiling SSIM | printed SSIM / r "
            "| picture width | wall |\n|---|---|---|---|---|---|---|---|\n")
    body = "".join(
        f"| {r['case']} | {r['in_picture']:.2f} | {r['around_peak']:.2f} | "
        f"{r['ssim']:.3f} / {r['correlation']:.3f} | {r['ceiling_ssim']:.3f} | "
        + (f"{r['printed_ssim']:.3f} / {r['printed_correlation']:.3f}" if a.printed else "-")
        + f" | {r['picture_width']:.2f} | {r['wall_s']:.0f} s |\n" for r in rows)
    (a.out / "plate.md").write_text(head + body)
    print(head + body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
