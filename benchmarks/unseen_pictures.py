#!/usr/bin/env python
"""Pictures the design was not tuned on, made on the spot (nothing is committed):

    python benchmarks/unseen_pictures.py [--out benchmarks/out/unseen]

ring and star (line art), text_jelly and text_love (two lines of bold DejaVu Sans; Debian's
fonts-dejavu-core), camera and astronaut (scikit-image's sample photographs, grey). 256 px.
Then: python benchmarks/matrix.py --targets "" --pictures benchmarks/out/unseen/ring.png,...
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

FONT = "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf"
S = 256


def pictures() -> dict[str, Image.Image]:
    import skimage.color
    import skimage.data

    y, x = np.mgrid[:S, :S]
    r = np.hypot(x - S / 2 + 0.5, y - S / 2 + 0.5)
    out = {"ring": Image.fromarray((((r > 60) & (r < 78)) * 255).astype(np.uint8))}
    star = Image.new("L", (S, S), 0)
    pts = []
    for k in range(10):
        a = np.pi / 2 + k * np.pi / 5
        rr = 100 if k % 2 == 0 else 42
        pts.append((S / 2 + rr * np.cos(a), S / 2 - rr * np.sin(a)))
    ImageDraw.Draw(star).line(pts + [pts[0]], fill=255, width=12, joint="curve")
    out["star"] = star
    font = ImageFont.truetype(FONT, 64)
    for name, words in (("text_jelly", ("JELLY", "CAKE")), ("text_love", ("LOVE", "YOU"))):
        img = Image.new("L", (S, S), 0)
        d = ImageDraw.Draw(img)
        for i, w in enumerate(words):
            bb = d.textbbox((0, 0), w, font=font)
            d.text(((S - (bb[2] - bb[0])) / 2 - bb[0], 40 + i * 96 - bb[1]), w, fill=255,
                   font=font)
        out[name] = img
    out["camera"] = Image.fromarray(skimage.data.camera()).resize((S, S), Image.LANCZOS)
    ast = skimage.color.rgb2gray(skimage.data.astronaut())
    out["astronaut"] = Image.fromarray((ast * 255).astype(np.uint8)).resize((S, S),
                                                                            Image.LANCZOS)
    return out


def cases_from(ap: argparse.ArgumentParser, spec: str, pictures: dict[str, Path]
               ) -> list[tuple[str, str]]:
    """``picture:shape`` pairs, comma-separated, as (name, shape); a name not in ``pictures``
    is the parser's error. Makes the unseen pictures when one of those named is missing."""
    cases = []
    for item in spec.split(","):
        name, _, shape = item.partition(":")
        if name not in pictures or not shape:
            ap.error(f"bad case {item!r}: use target:shape with a target of "
                     f"{', '.join(pictures)}")
        cases.append((name, shape))
    if any(not pictures[n].is_file() for n, _ in cases):
        main([])
    return cases


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "out" / "unseen"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, img in pictures().items():
        img.save(out / f"{name}.png")
        print(out / f"{name}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
