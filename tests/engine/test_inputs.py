"""Bad input gets a clear error: images, parameters, shapes, and the command line."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from worker.engine.design import plan
from worker.engine.geometry.shapes import Shape, resolve_size
from worker.engine.images import TargetImageError, load_target
from worker.engine.params import DesignParams

ROOT = Path(__file__).resolve().parents[2]


def png_bytes(arr: np.ndarray, mode: str | None = None) -> bytes:
    buf = io.BytesIO()
    img = Image.fromarray(arr)
    if mode:
        img = img.convert(mode)
    img.save(buf, format="PNG")
    return buf.getvalue()


def test_colour_image_becomes_luminance():
    rgb = np.zeros((40, 50, 3), np.uint8)
    rgb[..., 1] = 200  # pure green: luminance 0.587 * 200
    g = load_target(png_bytes(rgb))
    assert g.shape == (40, 50)
    assert abs(float(g.mean()) - 0.587 * 200 / 255) < 0.01


def test_transparent_pixels_are_dark():
    rgba = np.full((40, 40, 4), 255, np.uint8)
    rgba[:20, :, 3] = 0
    g = load_target(png_bytes(rgba))
    assert g[:20].max() == 0.0 and g[20:].min() == 1.0


@pytest.mark.parametrize("data, words", [
    (b"", "empty"),
    (b"this is not an image at all", "not an image"),
    (png_bytes(np.full((64, 64), 128, np.uint8))[:80], "truncated"),
    (png_bytes(np.full((10, 64), 128, np.uint8)), "at least"),
    (png_bytes(np.zeros((64, 64), np.uint8)), "black"),
])
def test_bad_images(data, words):
    with pytest.raises(TargetImageError, match=words):
        load_target(data)


def test_decompression_bomb_is_refused_before_decoding():
    # A 20000 x 20000 PNG of zeros compresses to ~400 kB; it must be refused from its header.
    big = Image.new("L", (20000, 20000), 0)
    buf = io.BytesIO()
    big.save(buf, format="PNG", optimize=False, compress_level=9)
    with pytest.raises(TargetImageError, match="pixels"):
        load_target(buf.getvalue())


def test_unknown_shape_and_out_of_range_parameters():
    with pytest.raises(ValidationError):
        DesignParams(shape="pyramid")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        DesignParams(ior=0.5)
    with pytest.raises(ValidationError):
        DesignParams(iterations=-1)
    with pytest.raises(ValueError, match="unknown preset"):
        DesignParams.from_preset("turbo")
    with pytest.raises(ValueError, match="out of range"):
        resolve_size("cube", (500,))
    with pytest.raises(ValueError, match="does not fit a hemisphere"):
        resolve_size("hemisphere", (100, 100, 20))


def test_shape_defaults_hold_about_300_ml():
    for kind in ("hemisphere", "cube", "half_cylinder", "rectangular_prism"):
        v = Shape.make(kind).volume_mm3() / 1000
        assert 280 <= v <= 310, (kind, v)


def test_plan_refuses_extent_outside_footprint_and_oversized_molds():
    t = np.ones((64, 64))
    with pytest.raises(ValueError, match="footprint"):
        plan(t, DesignParams.from_preset("draft", shape="cube", extent_mm=(80, 80)))
    with pytest.raises(ValueError, match="printer bed"):
        plan(t, DesignParams.from_preset("draft", shape="rectangular_prism",
                                         size_mm=(215, 100, 50)))


def test_default_extent_is_largest_inscribed_rectangle():
    hemi = Shape.make("hemisphere")
    ex, ey = hemi.default_extent(2.0)
    assert abs(ex / ey - 2.0) < 1e-9
    # corners on the rim less the fade band, where no design can steer light
    reach = hemi.radius_mm - hemi.fade_margin_mm
    assert abs((ex / 2) ** 2 + (ey / 2) ** 2 - reach ** 2) < 1e-6
    cube = Shape.make("cube")
    assert cube.default_extent(1.0, fill=1.0) == (cube.width_mm, cube.width_mm)
    # by default a margin to the walls, where a dark background's light can go
    assert cube.default_extent(1.0)[0] < cube.width_mm


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "worker.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120,
                          env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)})


@pytest.mark.parametrize("make_input, extra, words", [
    (lambda p: p.write_bytes(b"GIF89a-nope"), [], "not an image"),
    (lambda p: p.write_bytes(b""), [], "empty"),
    (lambda p: p.write_bytes(png_bytes(np.full((64, 64), 200, np.uint8))),
     ["--shape", "pyramid"], "invalid choice"),
    (lambda p: p.write_bytes(png_bytes(np.full((64, 64), 200, np.uint8))),
     ["--ior", "9"], "ior"),
    (lambda p: p.write_bytes(png_bytes(np.full((64, 64), 200, np.uint8))),
     ["--size", "abc"], "not a size"),
    (lambda p: p.write_bytes(png_bytes(np.full((64, 64), 200, np.uint8))),
     ["--shape", "rectangular_prism", "--size", "215x100x50"], "printer bed"),
    (lambda p: p.write_bytes(png_bytes(np.full((64, 64), 200, np.uint8))),
     ["--shape", "cube", "--size", "300"], "out of range"),
])
def test_cli_bad_input_exits_2_without_traceback(tmp_path, make_input, extra, words):
    target = tmp_path / "t.png"
    make_input(target)
    out = tmp_path / "out"
    r = run_cli("design", str(target), "--out", str(out), "--preset", "draft", *extra,
                cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)  # a usage error, as argparse's own
    assert words in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists(), "a refused request must not leave an output folder"
