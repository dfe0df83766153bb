#!/usr/bin/env python
"""Issue 25's judge of edible tags: does a phone read the code in the caustic?

    python benchmarks/tags.py [--preset standard] [--cases NAME,...] [--rays 4000000]
                              [--work benchmarks/out/tags] [--results benchmarks/results-tags]

Each case is designed afresh (``design()``, in this process, one at a time) and judged
independently of the design's own checks: the exported ``jelly.stl`` rendered by Mitsuba
(``render_mesh_caustic``, its own seed) over the whole plate, the footprint plus 10 % each
way, with ``--rays`` light paths, at about JUDGE_PX_PER_MODULE pixels a module; the same
top as printed in the ``print`` block's layers on the 0.1 mm grid and levelled by its finish
(``verify.verify_printed``, another seed); and the exported mesh under a 5 mm disk lamp.
Two readers, zxing-cpp and OpenCV's QRCodeDetector, read each render as it is (tone-mapped
to 8 bits, nothing else) and from a simulated phone capture of it (``phone``: 15 degrees of
tilt by a perspective warp, a defocus disk, shot and read noise, JPEG at quality 70). A read
counts only when it is exactly the text.

The texts are ones the project has never seen: a URL of 30 characters and a short code.
Cases: the code alone on the hemisphere, the cube and the rectangular prism; a picture with
the code beside it on the hemisphere (also scored: SSIM of the render over the extent
against the product's own composed target.png, with what a perfect caustic scores beside it:
``vs_target``); and, for the time, the same picture alone
(a picture design of today's product in the same process). Wall time is each design's,
Mitsuba already started (the first case also starts it).

Results: results.md, results.json and a plate sheet per case (the renders and the phone
captures, what each reader read written under each) under --results.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _path in (ROOT, ROOT / "benchmarks"):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

URL = "https://pati.example.eu/t/9fQ2"  # 30 characters, not seen by the project
SHORT = "GF-2611"
PICTURE = ROOT / "examples" / "heart.png"
# name -> (shape, text or None, with the picture)
CASES = {
    "hemisphere-url": ("hemisphere", URL, False),
    "hemisphere-short": ("hemisphere", SHORT, False),
    "cube-url": ("cube", URL, False),
    "cube-short": ("cube", SHORT, False),
    "prism-url": ("rectangular_prism", URL, False),
    "prism-short": ("rectangular_prism", SHORT, False),
    "hemisphere-picture-url": ("hemisphere", URL, True),
    "hemisphere-picture-short": ("hemisphere", SHORT, True),
    "hemisphere-picture-alone": ("hemisphere", None, True),
}
PLATE_MARGIN = 0.10  # the whole plate: the footprint and 10 % more each way
JUDGE_PX_PER_MODULE = 6.0
JUDGE_MAX_PX = 720
JUDGE_LAMP_MM = 5.0
TILT_DEG = 15.0
JPEG_QUALITY = 70
PHONE_SCALE = 2  # the phone's pixels across the plate, per render pixel
VS_TARGET_SPP = 64  # the render scored against target.png: rays a pixel of the extent


def tone(img, metered, white_percentile: float = 99.5):
    """A linear render as an 8-bit picture, gamma 2.2, white at the percentile of the
    ``metered`` part (a boolean mask): a phone pointed at the code meters on it, not on the
    bright rim of light around the jelly."""
    import numpy as np

    a = np.asarray(img, np.float64)
    top = float(np.percentile(a[metered], white_percentile)) or float(a.max()) or 1.0
    return (np.clip(a / top, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)


def denoised(img, px_per_module: float):
    """Diagnostic only (not a judge's read): the render with its Monte Carlo noise blurred
    away and its slow fall-off flattened as the product's reader does (tag.reader_views)."""
    import numpy as np
    from scipy import ndimage

    a = np.asarray(img, np.float64)
    soft = ndimage.gaussian_filter(a, 0.2 * px_per_module)
    return soft / np.maximum(ndimage.gaussian_filter(a, 2.0 * px_per_module), 1e-12 * a.max())


def phone(u8, px_per_module: float, seed: int):
    """A simulated phone capture of an 8-bit picture of the plate: seen 15 degrees off the
    normal (a pinhole camera at 1.5 picture widths, tilted about the x axis) by a sensor of
    PHONE_SCALE times the render's pixels across, defocused by a disk a third of a module
    across, with shot noise (a full well of 200 electrons at white) and read noise (2 of
    255), saved as JPEG at quality 70 and decoded."""
    import cv2
    import numpy as np

    u8 = cv2.resize(u8, None, fx=PHONE_SCALE, fy=PHONE_SCALE, interpolation=cv2.INTER_LINEAR)
    px_per_module *= PHONE_SCALE
    h, w = u8.shape
    f = 1.5 * max(h, w)
    t = math.radians(TILT_DEG)
    corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    proj = []
    for x, y in corners:  # the plate's corner rotated about x, seen from distance f
        y2, z2 = y * math.cos(t), f + y * math.sin(t)
        proj.append([w / 2 + f * x / z2, h / 2 + f * y2 / z2])
    m = cv2.getPerspectiveTransform(np.float32(corners + [w / 2, h / 2]), np.float32(proj))
    warped = cv2.warpPerspective(u8, m, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
    r = max(1, round(px_per_module / 6))
    disk = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    cv2.circle(disk, (r, r), r, 1.0, -1)
    blurred = cv2.filter2D(warped.astype(np.float32), -1, disk / disk.sum())
    rng = np.random.default_rng(seed)
    lin = (blurred / 255.0) ** 2.2 * 200.0  # electrons
    noisy = rng.poisson(lin) / 200.0
    out = np.clip(noisy ** (1 / 2.2) * 255 + rng.normal(0, 2.0, noisy.shape), 0, 255)
    ok, jpg = cv2.imencode(".jpg", out.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return cv2.imdecode(jpg, cv2.IMREAD_GRAYSCALE)


def read_zxing(u8) -> str | None:
    import numpy as np
    import zxingcpp

    found = zxingcpp.read_barcodes(np.ascontiguousarray(u8),
                                   formats=zxingcpp.BarcodeFormat.QRCode)
    return found[0].text if found else None


def read_opencv(u8) -> str | None:
    import cv2
    import numpy as np

    text = cv2.QRCodeDetector().detectAndDecode(np.ascontiguousarray(u8))[0]
    return text or None


def plate_of(shape) -> tuple[float, float]:
    return (shape.width_mm * (1 + 2 * PLATE_MARGIN), shape.depth_mm * (1 + 2 * PLATE_MARGIN))


def run_case(name: str, a: argparse.Namespace) -> dict:
    import dataclasses

    import numpy as np
    import trimesh

    from worker.engine import images
    from worker.engine.checks.verify import verify_printed
    from worker.engine.design import design, plan
    from worker.engine.params import DesignParams
    from worker.engine.render.mitsuba_render import MeshScene
    from worker.engine.tag import choose_code, design_target

    shape, text, with_picture = CASES[name]
    params = DesignParams.from_preset(a.preset, shape=shape, tag=text, **a.overrides)
    picture = images.load_target(PICTURE) if with_picture else None
    target = design_target(picture, params)
    p = plan(target, params)
    out = Path(a.work) / name
    if a.reuse and (out / "result.json").is_file():  # judge again, the design as it was
        result = json.loads((out / "result.json").read_text())
        wall = result["seconds"]["total"]
    else:
        shutil.rmtree(out, ignore_errors=True)  # a fresh design, not a resumed checkpoint
        t0 = time.perf_counter()
        result = design(target, params, out)
        wall = time.perf_counter() - t0
    row = {"case": name, "shape": shape, "text": text, "picture": with_picture,
           "wall_s": round(wall, 1), "seconds": result["seconds"],
           "extent_mm": list(p.extent_mm), "engine_tag": result.get("tag")}
    if text is None:
        return row
    code = choose_code(text, params, p.extent_mm)
    row.update(version=code.version, error_correction=code.error,
               module_mm=round(code.module_mm, 3))
    plate = plate_of(p.shape)
    px_mm = min(code.module_mm / JUDGE_PX_PER_MODULE, max(plate) / 256)
    px_mm = max(px_mm, max(plate) / JUDGE_MAX_PX)
    hw = (round(plate[1] / px_mm), round(plate[0] / px_mm))
    ppm = code.module_mm / px_mm
    spp = max(1, math.ceil(a.rays / (hw[0] * hw[1])))
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    v, f = np.asarray(jelly.vertices, np.float64), np.asarray(jelly.faces, np.int64)
    scene = MeshScene(v, f, params.ior)
    renders = {"exported": scene.render(params.light_height_mm, plate, hw, spp,
                                        seed=9001).image}
    renders[f"lamp {JUDGE_LAMP_MM:g} mm"] = scene.render(
        params.light_height_mm, plate, hw, spp, seed=9002, lamp_diameter_mm=JUDGE_LAMP_MM).image
    whole = dataclasses.replace(p, extent_mm=plate, image_hw=hw,
                                target=images.resize_to(p.target, hw))  # (its figures unused)
    pv = verify_printed(v, f, whole, spp, seed=9003)
    renders["printed + finished"] = pv.finished
    np.savez_compressed(out / "judge.npz", **{k.replace(" ", "_"): np.asarray(im, np.float32)
                                              for k, im in renders.items()})
    yy, xx = np.mgrid[0:hw[0], 0:hw[1]]
    x_mm = (xx + 0.5) * plate[0] / hw[1] - plate[0] / 2
    y_mm = plate[1] / 2 - (yy + 0.5) * plate[1] / hw[0]
    bx0, by0, bx1, by1 = code.box_mm
    metered = (x_mm >= bx0) & (x_mm <= bx1) & (y_mm >= by0) & (y_mm <= by1)
    reads, tiles, diagnostic = {}, [], {}
    for k, img in renders.items():
        img = np.asarray(img, np.float64)
        as_is = tone(img, metered)
        cap = phone(as_is, ppm, seed=len(reads) + 17)
        got = {"zxing as is": read_zxing(as_is), "opencv as is": read_opencv(as_is),
               "zxing phone": read_zxing(cap), "opencv phone": read_opencv(cap)}
        reads[k] = {r: {"read": t, "exact": t == text} for r, t in got.items()}
        den = tone(denoised(img, ppm), metered)
        diagnostic[k] = {"zxing": read_zxing(den) == text, "opencv": read_opencv(den) == text}
        tiles += [(f"{k}", as_is, got, ("zxing as is", "opencv as is")),
                  (f"{k}, phone", cap, got, ("zxing phone", "opencv phone"))]
    row.update(judge={"plate_mm": [round(v, 1) for v in plate], "image_hw": list(hw),
                      "rays_per_pixel": spp, "rays": spp * hw[0] * hw[1],
                      "px_per_module": round(ppm, 2)},
               reads=reads, all_exact=all(r["exact"] for k in reads.values()
                                          for r in k.values()),
               denoised_reads=diagnostic)
    if with_picture:  # the render over the extent against the product's composed target.png
        row["vs_target"] = vs_target(scene, params, p, code,
                                     images.load_target(out / "target.png"))
    _sheet(tiles, text, Path(a.results) / f"{name}.png")
    return row


def vs_target(scene, params, p, code, composed) -> dict:
    """The render over the extent (VS_TARGET_SPP rays a pixel) against the composed target:
    SSIM as is and blurred 1 px (the product's figures' convention), correlation, and each
    figure's limit. ``ceiling``: the target itself blurred 1 px (``metrics.ceiling``, a
    perfect caustic without noise). ``noisy_perfect``: the target with this render's own ray
    noise added (two seeds' difference over the square root of two, scaled pixel by pixel as
    shot noise is, by the square root of the target's level over the render's), scored as
    is and blurred 1 px: what a perfect caustic scores under this judge. ``parts``: the
    blurred SSIM over the picture's part and over the code's square alone."""
    import numpy as np
    from judge_noise import with_judge_noise
    from scipy import ndimage

    from worker.engine import images
    from worker.engine.checks.metrics import ceiling, fidelity, ssim

    def render(seed: int) -> np.ndarray:
        return np.asarray(scene.render(params.light_height_mm, p.extent_mm, p.image_hw,
                                       VS_TARGET_SPP, seed=seed).image, np.float64)

    t = images.resize_to(composed, p.image_hw)
    a, b = render(9004), render(9005)
    fid, fid1 = fidelity(a, t), fidelity(a, t, blur_px=1.0)
    noisy = with_judge_noise(t / t.mean(), a, b)
    h, w = t.shape
    x_mm = (np.arange(w) + 0.5) * p.extent_mm[0] / w - p.extent_mm[0] / 2
    in_code = (x_mm >= code.box_mm[0]) & (x_mm <= code.box_mm[2])
    blurred = ndimage.gaussian_filter(a, 1.0)
    parts = {name: round(ssim(blurred[:, cols], t[:, cols]), 4)
             for name, cols in (("picture", ~in_code), ("code", in_code)) if cols.any()}
    return {"ssim": round(fid["ssim"], 4), "ssim_blur1px": round(fid1["ssim"], 4),
            "correlation": round(fid["correlation"], 4),
            "ceiling_blur1px": round(ceiling(t)["ssim"], 4),
            "noisy_perfect": {"ssim": round(ssim(noisy, t), 4),
                              "ssim_blur1px": round(fidelity(noisy, t, 1.0)["ssim"], 4)},
            "parts_blur1px": parts, "rays_per_pixel": VS_TARGET_SPP}


def _sheet(tiles, text: str, path: Path) -> None:
    """The renders and the phone captures in a row, what each reader read under each."""
    from PIL import Image, ImageDraw

    size = 320
    img = Image.new("RGB", (size * len(tiles), size + 64), "white")
    d = ImageDraw.Draw(img)
    for i, (title, u8, got, keys) in enumerate(tiles):
        tile = Image.fromarray(u8).resize((size, round(size * u8.shape[0] / u8.shape[1])))
        img.paste(tile.convert("RGB"), (i * size, 0))
        d.text((i * size + 4, size + 2), title, fill="black")
        for j, k in enumerate(keys):
            t = got[k]
            ok = t == text
            d.text((i * size + 4, size + 18 + 14 * j),
                   f"{k.split()[0]}: {'OK' if ok else ('nothing' if t is None else repr(t))}",
                   fill=(0, 120, 0) if ok else (180, 0, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--rays", type=float, default=4e6)
    ap.add_argument("--reuse", action="store_true",
                    help="judge a case's design already in --work again (its wall time is "
                    "the one its result.json recorded)")
    ap.add_argument("--work", default=str(ROOT / "benchmarks" / "out" / "tags"))
    ap.add_argument("--results", default=str(ROOT / "benchmarks" / "results-tags"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a design parameter for every case (DesignParams field, as the API's "
                    "form parses it), e.g. --set smoothing=3e7")
    a = ap.parse_args(argv)
    from core.form import SPECS, parse_value

    a.overrides = {}
    for item in a.set:
        k, _, v = item.partition("=")
        if k not in SPECS:
            ap.error(f"--set {item}: {k!r} is not a design parameter")
        a.overrides[k] = parse_value(SPECS[k], v)
    names = [c.strip() for c in a.cases.split(",") if c.strip()]
    unknown = [n for n in names if n not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {', '.join(unknown)}; choose from {', '.join(CASES)}")
    out = Path(a.results)
    out.mkdir(parents=True, exist_ok=True)
    done = out / "results.json"
    rows = {r["case"]: r for r in json.loads(done.read_text())} if done.exists() else {}
    for n in names:
        r = run_case(n, a)
        rows[n] = r
        done.write_text(json.dumps([rows[k] for k in CASES if k in rows], indent=2))
        if "reads" in r:
            cells = "; ".join(f"{k}: " + ", ".join(f"{rk} {'OK' if v['exact'] else repr(v['read'])}"
                                                  for rk, v in rr.items())
                              for k, rr in r["reads"].items())
            print(f"{n}: v{r['version']}-{r['error_correction']} {r['module_mm']} mm, "
                  f"wall {r['wall_s']} s; {cells}", flush=True)
        else:
            print(f"{n}: wall {r['wall_s']} s", flush=True)
    md = _markdown([rows[k] for k in CASES if k in rows], a)
    print(md)
    (out / "results.md").write_text(md + "\n")
    return 0


def _cell(reads: dict) -> str:
    return "".join("+" if v["exact"] else "-" for v in reads.values())


def _markdown(rows: list[dict], a: argparse.Namespace) -> str:
    lines = [f"preset {a.preset}; judge: jelly.stl rendered by Mitsuba over the footprint + "
             f"{PLATE_MARGIN:.0%} each way, about {a.rays / 1e6:g} M rays, its own seeds; "
             "readers zxing-cpp (Z) and OpenCV (O), as is / phone capture "
             f"({TILT_DEG:g} deg tilt, defocus, noise, JPEG q{JPEG_QUALITY}); "
             "a cell is Z as is, O as is, Z phone, O phone (+ exact, - not read or wrong)", "",
             "| case | code | exported | printed + finished | lamp 5 mm | denoised, ZO: exported, "
             "lamp, printed (diagnostic) | design's own reads | SSIM vs target.png | wall |",
             "|" + " --- |" * 9]
    for r in rows:
        if "reads" not in r:
            lines.append(f"| {r['case']} | - | - | - | - | - | - | {r['wall_s']:.1f} s |")
            continue

        own = r["engine_tag"] or {}
        own_reads = ", ".join(f"{k} {'+' if v['exact'] else '-'}"
                              for k, v in (own.get("reads") or {}).items())
        vs = r.get("vs_target")
        ssim = (f"{vs['ssim']:.3f} (perfect {vs['noisy_perfect']['ssim']:.3f}); blur 1 px "
                f"{vs['ssim_blur1px']:.3f} (perfect {vs['noisy_perfect']['ssim_blur1px']:.3f}, "
                f"noiseless {vs['ceiling_blur1px']:.3f}; picture part "
                f"{vs['parts_blur1px'].get('picture', float('nan')):.3f}, code "
                f"{vs['parts_blur1px'].get('code', float('nan')):.3f})") if vs else "-"
        rd = r["reads"]
        den = " ".join(_cell({n: {"exact": v} for n, v in d.items()})
                       for d in r.get("denoised_reads", {}).values())
        lines.append(
            f"| {r['case']} | v{r['version']}-{r['error_correction']}, {r['module_mm']:.2f} mm "
            f"| {_cell(rd['exported'])} | {_cell(rd['printed + finished'])} | "
            f"{_cell(rd['lamp 5 mm'])} | {den} | {own_reads} | {ssim} | {r['wall_s']:.1f} s |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
