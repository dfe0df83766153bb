#!/usr/bin/env python
"""The product's own figures against an independent judge, and the mold's walls.

    python benchmarks/figures_check.py NAME=PICTURE:DESIGN_FOLDER [...] [--slice] [--rays]
        [--repair] [--json out.json]

For each design folder (made by ``edible-caustics design``) it prints:

* the product's figures as result.json says them: ``fidelity`` (SSIM / correlation, and
  the ceiling when the folder has one) and the tolerance report's lamp-size rows;
* the judge's: jelly.stl as read back, rendered by the light tracer with another seed and
  4.2 M rays (the issue's judge), blurred 1 px, against the plan's target; each lamp-size
  row under a disk of that diameter, 4.2 M rays, blurred 1 px and aligned (``align``);
* the wall thickness (``walls.wall_thickness``: 20,000 inward rays, 1st percentile, share
  under 2 mm) of mold.stl and of jelly.stl (the master is the jelly turned);
* ``--slice``: mold.stl sliced by Debian's prusa-slicer with the folder's prusaslicer.ini;
* ``--rays``: the figures of renders of 16 to 256 rays a pixel, point and disk lamps, to
  choose how many the reported figures need (within 0.03 of the 4.2 M-ray judge);
* ``--repair``: the folder's heightmap.npy (the optimiser's, before the export's repair)
  exported without and with ``walls.printable_top``, both judged and their molds measured:
  what the repair costs the picture.

The PICTURE is the image the design was made from (the plan's target is rebuilt from it
and the folder's result.json parameters).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

JUDGE_RAYS = 4.2e6
JUDGE_SEED = 4242
LAMPS_MM = (0.0, 3.0, 5.0, 10.0)


def _rpp(p) -> int:
    return int(np.ceil(JUDGE_RAYS / (p.image_hw[0] * p.image_hw[1])))


def check(name: str, picture: str, folder: Path, a: argparse.Namespace) -> dict:
    from worker.engine.checks.align import aligned_figures
    from worker.engine.checks.metrics import ceiling, judged_figures
    from worker.engine.fabrication.mold import build_mold
    from worker.engine.fabrication.walls import printable_top, wall_thickness
    from worker.engine.geometry.mesh import build_jelly_mesh, read_stl
    from worker.engine.images import load_target
    from worker.engine.params import DesignParams
    from worker.engine.pipeline.plan import plan
    from worker.engine.render.mitsuba_render import MeshScene

    r = json.loads((folder / "result.json").read_text())
    p = plan(load_target(picture), DesignParams(**r["params"]))
    prm = p.params
    v, f = read_stl(folder / "jelly.stl")
    scene = MeshScene(v, f, prm.ior)

    def render(lamp: float, rpp: int | None = None, sc=scene, seed: int = JUDGE_SEED):
        return np.asarray(sc.render(prm.light_height_mm, p.extent_mm, p.image_hw,
                                    rpp or _rpp(p), seed=seed, lamp_diameter_mm=lamp).image,
                          np.float64)

    fid = r["fidelity"]
    row = {"name": name, "folder": str(folder), "image_hw": list(p.image_hw),
           "product": {"ssim": fid["ssim"], "correlation": fid["correlation"],
                       "ceiling": fid.get("ceiling"),
                       "lamp_sizes": {str(x["diameter_mm"]): [x["ssim"], x["correlation"]]
                                      for x in r["tolerance"]["lamp_sizes"]},
                       "tolerance_rays_per_pixel": r["tolerance"]["rays_per_pixel"],
                       "seconds": r["seconds"]},
           "ceiling": ceiling(p.target)}
    t = time.perf_counter()
    row["judge"] = judged_figures(render(prm.lamp_diameter_mm), p.target)
    row["judge_lamp_sizes"] = {}
    for d in LAMPS_MM:
        al = aligned_figures(render(d), p.target, p.extent_mm)
        row["judge_lamp_sizes"][str(d)] = [al["ssim"], al["correlation"]]
    row["judge_seconds"] = round(time.perf_counter() - t, 1)
    row["walls"] = {k: wall_thickness(*read_stl(folder / fn), 2.0).block()
                    for k, fn in (("mold", "mold.stl"), ("jelly", "jelly.stl"))}
    if a.slice:
        row["slice"] = _slice(folder)
    if a.rays:
        row["rays"] = {}
        for d in (0.0, 3.0, 10.0):
            for rpp in (16, 32, 64, 256):
                img = render(d, rpp, seed=JUDGE_SEED + rpp)
                fig = judged_figures(img, p.target) if d == 0 else {
                    k: v for k, v in aligned_figures(img, p.target, p.extent_mm).items()
                    if k in ("ssim", "correlation")}
                row["rays"][f"{d:g} mm, {rpp}"] = fig
    if a.repair:
        h = np.load(folder / "heightmap.npy").astype(np.float64)
        row["repair"] = {}
        for label, width in (("unrepaired", 0.0), ("repaired", 2.0)):
            rep = printable_top(p.shape, h, width)
            jelly = build_jelly_mesh(p.shape, rep.heightmap, prm.mesh_res)
            sc = MeshScene(jelly.vertices, jelly.faces, prm.ior)
            mold = build_mold(jelly.copy(), wall_mm=prm.mold_wall_mm, bed_mm=(220., 220., 250.))
            row["repair"][label] = {
                "judge": judged_figures(render(prm.lamp_diameter_mm, sc=sc), p.target),
                "mold": wall_thickness(mold.vertices, mold.faces, 2.0).block(),
                "jelly": wall_thickness(jelly.vertices, jelly.faces, 2.0).block(),
                "changed_mm": round(rep.changed_mm, 3)}
    return row


def _slice(folder: Path) -> dict:
    exe = shutil.which("prusa-slicer")
    if exe is None:
        return {"error": "prusa-slicer is not installed"}
    out = folder / "mold.gcode"
    t = time.perf_counter()
    run = subprocess.run([exe, "--loglevel", "1", "--export-gcode", "--load",
                          str(folder / "prusaslicer.ini"), "--output", str(out),
                          str(folder / "mold.stl")], capture_output=True, text=True,
                         timeout=900)
    secs = time.perf_counter() - t
    if run.returncode != 0:
        return {"returncode": run.returncode, "stderr": run.stderr[-500:]}
    layers = sum(1 for line in out.read_text().splitlines() if line.startswith(";Z:"))
    return {"returncode": 0, "layers": layers, "gcode_mb": round(out.stat().st_size / 1e6, 1),
            "seconds": round(secs, 1)}


def _table(rows: list[dict]) -> None:
    print("| design | product SSIM / r | judge SSIM / r | ceiling SSIM / r | lamp rows, "
          "product r (judge r): 0 / 3 / 5 / 10 mm | mold wall p1, <2 mm | jelly wall p1 |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        pr, j, c = r["product"], r["judge"], r["ceiling"]
        lamps = " / ".join(
            f"{pr['lamp_sizes'].get(str(d), [None, float('nan')])[1]:.2f} "
            f"({r['judge_lamp_sizes'][str(d)][1]:.2f})" for d in LAMPS_MM)
        w, jw = r["walls"]["mold"], r["walls"]["jelly"]
        print(f"| {r['name']} | {pr['ssim']:.3f} / {pr['correlation']:.3f} | "
              f"{j['ssim']:.3f} / {j['correlation']:.3f} | {c['ssim']:.3f} / "
              f"{c['correlation']:.3f} | {lamps} | {w['wall_mm_p1']:.2f} mm, "
              f"{w['thin_samples']} of {w['wall_samples']} | {jw['wall_mm_p1']:.2f} mm |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="+", help="NAME=PICTURE:DESIGN_FOLDER")
    ap.add_argument("--slice", action="store_true")
    ap.add_argument("--rays", action="store_true")
    ap.add_argument("--repair", action="store_true")
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    from worker.engine.render.backend import init_mitsuba

    init_mitsuba()
    rows = []
    for case in a.cases:
        name, _, rest = case.partition("=")
        picture, _, folder = rest.partition(":")
        if not (name and picture and folder):
            ap.error(f"bad case {case!r}: use NAME=PICTURE:DESIGN_FOLDER")
        rows.append(check(name, picture, Path(folder), a))
        print(json.dumps(rows[-1]), flush=True)
    _table(rows)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
