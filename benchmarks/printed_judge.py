#!/usr/bin/env python
"""The printed result as issue 8 judges it: what the user's jelly shows, cast from the master
printed in the profile's layers and levelled by its finish.

    python benchmarks/printed_judge.py [--preset standard] [--printer fdm-0.1]
                                       [--verify-rays 1024] [--cases ring:hemisphere,...]
                                       [--work benchmarks/out/printed-judge]

Each case designs a jelly (``design()``, in this process), then the judge: the exported
``jelly.stl`` measured on a fixed 0.1 mm grid, laid in the layers its ``print`` block gives,
levelled by the profile's finish (``verify.verify_printed``) and rendered by Mitsuba at
``--verify-rays`` rays per pixel with another seed than the design's own verification. It
prints SSIM and correlation against the target, unblurred and blurred by 1 px, for the top
as exported and as printed and finished, with issue 8's targets beside them.

The cases: the ring on the hemisphere (target r >= 0.95), the star outline on the cube
(>= 0.92), and photographs on the hemisphere (>= 0.85): scikit-image's camera and astronaut,
which the project was not tuned on, and the shipped photo. Pictures come from
``benchmarks/unseen_pictures.py`` (made when missing).

Results: benchmarks/results-printed-judge/{results.md,results.json} (or under --work).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

UNSEEN = ROOT / "benchmarks" / "out" / "unseen"
PICTURES = {"ring": UNSEEN / "ring.png", "star": UNSEEN / "star.png",
            "camera": UNSEEN / "camera.png", "astronaut": UNSEEN / "astronaut.png",
            "photo": ROOT / "examples" / "photo.png"}
CASES = (("ring", "hemisphere", 0.95), ("star", "cube", 0.92), ("camera", "hemisphere", 0.85),
         ("astronaut", "hemisphere", 0.85), ("photo", "hemisphere", 0.85))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--printer", default="fdm-0.1")
    ap.add_argument("--verify-rays", type=int, default=1024)
    ap.add_argument("--cases", default=",".join(f"{t}:{s}" for t, s, _ in CASES),
                    help="target:shape pairs, comma-separated")
    ap.add_argument("--work", default=str(ROOT / "benchmarks" / "out" / "printed-judge"))
    ap.add_argument("--results", default=str(ROOT / "benchmarks" / "results-printed-judge"))
    a = ap.parse_args(argv)
    wanted = {t: goal for t, _, goal in CASES}
    from benchmarks.unseen_pictures import cases_from

    cases = cases_from(ap, a.cases, PICTURES)
    from benchmarks.matrix import run_cell

    ns = argparse.Namespace(preset=a.preset, verify_rays=a.verify_rays, printed=True,
                            work=a.work, overrides={"printer": a.printer})
    rows = []
    for name, shape in cases:
        r = run_cell(shape, name, PICTURES[name], ns)
        fin = r["printed"]["finished"]
        row = {"target": name, "shape": shape, "goal_r": wanted.get(name),
               "exported": {**r["unblurred"], "blur1px": {"ssim": r["ssim"],
                                                          "correlation": r["correlation"]}},
               "finished": {**fin["unblurred"], "blur1px": {"ssim": fin["ssim"],
                                                            "correlation": fin["correlation"]}},
               "raw": r["printed"]["raw"]["unblurred"], "wall_s": r["wall_s"],
               "seconds": r["seconds"]}
        rows.append(row)
        f = row["finished"]
        print(f"{name:10s} {shape:11s} printed+finished r {f['correlation']:.3f} "
              f"(blur 1 px {f['blur1px']['correlation']:.3f}, goal {row['goal_r']}), "
              f"SSIM {f['ssim']:.3f}; as exported r {row['exported']['correlation']:.3f}; "
              f"wall {row['wall_s']:.1f} s", flush=True)
    lines = [f"preset {a.preset}, printer {a.printer}; judge: Mitsuba, {a.verify_rays} rays/px, "
             "of jelly.stl's top on a 0.1 mm grid, laid in the print block's layers and "
             "levelled by the finish", "",
             "| target | shape | goal r | printed + finished r (blur 1 px) | SSIM (blur 1 px) "
             "| raw r | as exported r (blur 1 px) | wall |", "|" + " --- |" * 8]
    for r in rows:
        f, e = r["finished"], r["exported"]
        lines.append(f"| {r['target']} | {r['shape']} | {r['goal_r'] or '-'} | "
                     f"{f['correlation']:.3f} ({f['blur1px']['correlation']:.3f}) | "
                     f"{f['ssim']:.3f} ({f['blur1px']['ssim']:.3f}) | "
                     f"{r['raw']['correlation']:.3f} | {e['correlation']:.3f} "
                     f"({e['blur1px']['correlation']:.3f}) | {r['wall_s']:.0f} s |")
    md = "\n".join(lines)
    print(md)
    out = Path(a.results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
