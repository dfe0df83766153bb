"""Edible tags (worker/engine/tag.py): the code is made, sized, refused and read back with
real readers (zxing-cpp, the product's; OpenCV's QRCodeDetector, an independent one)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT
from worker.engine import tag
from worker.engine.params import DesignParams

URL = "https://tea.example.net/q/7Kp2"  # not a text the project tunes on


def _opencv(u8: np.ndarray) -> list[str]:
    import cv2

    text = cv2.QRCodeDetector().detectAndDecode(np.ascontiguousarray(u8))[0]
    return [text] if text else []


def _u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


@pytest.mark.parametrize("text", [URL, "JELLY-7Q", "Allergens: milk, egg; gluten free"])
def test_code_image_reads_exactly_with_two_readers(text):
    """The drawn code carries exactly the text, dark modules on a lit ground: OpenCV (which
    does not read inverted codes) reads it too."""
    prm = DesignParams.from_preset("standard", tag=text)
    code = tag.plan_tag(prm)
    img = tag.code_image(code, 8 * (code.modules + 2 * code.quiet))
    assert tag.zxing_read(_u8(img)) == [text]
    assert _opencv(_u8(img)) == [text]
    q = 8 * code.quiet
    assert img[:q].min() == 1.0 and img[:, -q:].min() == 1.0  # the lit quiet zone
    assert img[q:q + 8, q:q + 8].max() == 0.0  # the finder's dark corner module


JUDGE_URL = "https://pati.example.eu/t/9fQ2"  # benchmarks/tags.py's: segno's mask 5 defeats OpenCV


def _plate(code, ppm: int, pad: int) -> np.ndarray:
    """The code as a perfect caustic draws it at ``ppm`` px a module, dark plate around."""
    img = tag.code_image(code, ppm * (code.modules + 2 * code.quiet))
    return np.pad(_u8(img), pad, constant_values=0)


def test_mask_is_one_both_readers_read():
    """The code's mask is chosen so that zxing-cpp and OpenCV both read it drawn perfectly.
    For the judge's URL segno's own mask (5) is one that OpenCV's QRCodeDetector misses on
    a dark plate at many scales; the chosen mask reads at each scale and margin tried here,
    none of them the ones readable_mask checks. Other texts keep segno's own mask."""
    import segno

    prm = DesignParams.from_preset("standard", shape="hemisphere", tag=JUDGE_URL)
    code = tag.plan_tag(prm)
    default = segno.make(JUDGE_URL, error=code.error.lower(), version=code.version, micro=False,
                         boost_error=False)
    assert default.mask == 5
    chosen = tag.readable_mask(JUDGE_URL, code.error, code.version, code.quiet)
    assert chosen != default.mask
    assert np.array_equal(code.matrix,
                          tag._matrix(tag._symbol(JUDGE_URL, code.error, code.version, chosen)))
    scales = [(ppm, pad) for ppm in (5, 7, 8, 10, 12) for pad in (10, 50, 100)]
    for ppm, pad in scales:
        u8 = _plate(code, ppm, pad)
        assert tag.zxing_read(u8) == [JUDGE_URL], (ppm, pad)
        assert _opencv(u8) == [JUDGE_URL], (ppm, pad)
    # what segno's mask would have given: OpenCV misses some of the same renders
    old = tag.TagCode(JUDGE_URL, code.version, code.error, tag._matrix(default), code.side_mm,
                      code.box_mm)
    misses = [s for s in scales if _opencv(_plate(old, *s)) != [JUDGE_URL]]
    assert len(misses) >= 3, misses
    other = tag.plan_tag(DesignParams.from_preset("standard", tag=URL))
    assert tag.readable_mask(URL, other.error, other.version, other.quiet) == segno.make(
        URL, error=other.error.lower(), version=other.version, micro=False,
        boost_error=False).mask


def test_inverted_code_is_not_read_by_opencv():
    """Why the code is drawn dark on lit: the inverse is what OpenCV does not read (the
    issue's first finding), so a test of the drawing above can fail."""
    code = tag.plan_tag(DesignParams.from_preset("standard", tag=URL))
    img = 1.0 - tag.code_image(code, 8 * (code.modules + 2 * code.quiet))
    assert _opencv(_u8(img)) == []


def test_size_follows_jelly_lamp_and_printer():
    base = DesignParams.from_preset("standard", tag=URL)
    limits = tag.min_module_mm(base, tag.tag_extent(base, None))
    assert limits["module"] == max(limits["render"], limits["lamp"], limits["printer"],
                                   limits["floor"])
    # the README's blur, D z / ((H - z) n), twice: a 30 mm lamp at 300 mm over this jelly
    lamp = base.model_copy(update={"lamp_diameter_mm": 30.0})
    z = 52.0  # the default hemisphere's height (diameter 104)
    want = 2 * 30.0 * z / ((300.0 - z) * 1.35)
    assert tag.min_module_mm(lamp, tag.tag_extent(lamp, None))["lamp"] == pytest.approx(
        want, rel=1e-3)
    code = tag.plan_tag(base)
    assert (code.version, code.error) == (3, "Q")  # the smallest version, then the strongest
    assert code.module_mm >= limits["module"]
    short = tag.plan_tag(DesignParams.from_preset("standard", tag="JELLY-7Q"))
    assert (short.version, short.error) == (1, "H")
    # a resin master's finish resolves only millimetre lines: no code fits
    with pytest.raises(tag.TagTooLong, match="no QR code fits"):
        tag.plan_tag(DesignParams.from_preset("standard", tag="JELLY-7Q", printer="resin-0.05"))


def test_quiet_zone_by_shape():
    """Two modules of lit quiet zone on the hemisphere and the prism, where the code's square
    lies inside the lit region, and the modules larger for it; ISO's four on the cube, whose
    code fills its top to the edge (benchmarks/results-tags/after-quiet). Both readers read
    each drawn perfectly on a dark plate."""
    for shape, q in (("hemisphere", 2), ("rectangular_prism", 2), ("cube", 4)):
        prm = DesignParams.from_preset("standard", tag=URL, shape=shape)
        code = tag.plan_tag(prm)
        assert code.quiet == tag.quiet_modules(shape) == q
        assert code.module_mm == pytest.approx(code.side_mm / (code.modules + 2 * q))
        img = tag.code_image(code, 6 * (code.modules + 2 * q))
        assert img[:6 * q].min() == 1.0 and img[6 * q:6 * q + 6, 6 * q:6 * q + 6].max() == 0.0
        u8 = np.pad(_u8(img), 20)
        assert tag.zxing_read(u8) == [URL] and _opencv(u8) == [URL], shape
        block = tag.read_block(code, prm, {}, tag.min_module_mm(prm, tag.tag_extent(prm, None)))
        assert block["quiet_zone_modules"] == q
    wide = tag.plan_tag(DesignParams.from_preset("standard", tag=URL, shape="hemisphere"))
    iso = tag.TagCode(wide.text, wide.version, wide.error, wide.matrix, wide.side_mm,
                      wide.box_mm, wide.mask, 4)
    assert wide.module_mm > 1.1 * iso.module_mm


def test_code_alone_takes_the_whole_square_lit_region():
    """On the cube a code alone is all of the top (larger modules than line art's default
    extent, which leaves a margin); with a picture beside it, and on the rectangular prism
    (whose lit region is not a square), the shape's default extent; the design's plan lays
    the code where the tag's own extent says."""
    from worker.engine.design import plan
    from worker.engine.geometry.shapes import Shape

    cube = DesignParams.from_preset("standard", tag=URL, shape="cube")
    full = Shape.make("cube", None).width_mm
    assert tag.tag_extent(cube, None) == pytest.approx((full, full))
    assert plan(tag.design_target(None, cube), cube).extent_mm == pytest.approx((full, full))
    line_art = Shape.make("cube", None).default_extent(1.0)
    assert tag.choose_code(URL, cube, (full, full)).module_mm > 1.4 * tag.choose_code(
        URL, cube, line_art).module_mm
    assert tag.tag_extent(cube, 1.0) == pytest.approx(
        Shape.make("cube", None).default_extent(2.0))
    prism = cube.model_copy(update={"shape": "rectangular_prism"})
    assert tag.tag_extent(prism, None) == pytest.approx(
        Shape.make("rectangular_prism", None).default_extent(1.0))
    short = cube.model_copy(update={"tag": "JELLY-7Q"})
    assert plan(tag.design_target(np.ones((40, 40)), short), short).extent_mm == \
        pytest.approx(tag.tag_extent(short, 1.0))


def test_picture_beside_a_code_sees_its_printed_top_on_the_grid():
    """The last level's printed view of a picture beside a code on the hemisphere (standard,
    fdm-0.1: 0.61 rays a cell of the 0.1 mm grid) is the verification's grid, not the
    staircase model on the facets; a view of the draft preset's rays (64 px, 4 a pixel)
    keeps that model."""
    from worker.engine import design
    from worker.engine.pipeline.plan import plan
    from worker.engine.render.printed import grid_cells

    prm = DesignParams.from_preset("standard", tag=URL)
    p = plan(tag.design_target(np.ones((64, 64)), prm), prm)
    rays = p.params.spp * p.image_hw[0] * p.image_hw[1]
    assert 0.25 <= rays / grid_cells(p.shape) < 1.0
    assert design._grid_model(p, p.image_hw, p.params.spp, p.print_block)
    assert not design._grid_model(p, (32, 64), 4, p.print_block)


def test_hemisphere_tag_starts_where_the_modules_are_resolved():
    """A tag's design on the hemisphere makes one coarse-to-fine step (its first level's
    picture is 128 px, over 3 px a module of this URL's code), each level of a code alone of
    as many iterations as the preset's levels (150 of standard's 600 over four, so 300), a
    picture beside a code the preset's iterations over the two, its last level as many as a
    picture's last level (150) and its first the other 450; the cube, a picture without a
    tag and a request of fewer steps keep theirs."""
    from worker.engine.pipeline.optimize import level_iterations
    from worker.engine.pipeline.plan import plan

    prm = DesignParams.from_preset("standard", tag=URL)
    p = plan(tag.design_target(None, prm), prm)
    assert (p.params.upsampling_steps, p.params.iterations) == (1, 300)
    assert [len(level_iterations(k, p.params)) for k in range(2)] == \
        [len(level_iterations(k, prm)) for k in range(2)] == [150, 150]
    beside = plan(tag.design_target(np.ones((64, 64)), prm), prm).params
    assert (beside.upsampling_steps, beside.iterations) == (1, prm.iterations)
    assert [len(level_iterations(k, beside)) for k in range(2)] == [450, 150]
    assert len(level_iterations(beside.upsampling_steps, beside)) == \
        len(level_iterations(prm.upsampling_steps, prm))
    code = tag.choose_code(URL, p.params, p.extent_mm)
    first_px = p.params.render_res / 2 ** p.params.upsampling_steps
    assert code.module_mm / (max(p.extent_mm) / first_px) >= tag.MIN_PX_PER_MODULE
    # the code the design draws is the one a reader reads, sized as before the change
    assert tag.zxing_read(_u8(tag.code_image(code, 8 * (code.modules + 2 * code.quiet)))) \
        == [URL]
    assert code.module_mm == pytest.approx(1.961, abs=1e-3)
    cube = prm.model_copy(update={"shape": "cube"})
    assert plan(tag.design_target(None, cube), cube).params.upsampling_steps == 3
    picture = DesignParams.from_preset("standard")
    assert plan(np.ones((64, 64)), picture).params.upsampling_steps == 3
    fewer = prm.model_copy(update={"upsampling_steps": 0})
    assert plan(tag.design_target(None, fewer), fewer).params == fewer.model_copy(
        update={"smoothing": tag.SMOOTHING_BY_SHAPE["hemisphere"],
                "haze_weight": tag.HAZE_BY_SHAPE["hemisphere"],
                "dark_weight": tag.LINE_ART_DARK_WEIGHT, "plate_weight": 0.0,
                "judged_loss": False})
    # the hemisphere's tag smooths its top more and pulls light out of its dark modules
    # harder than line art does, unless the request says how much
    from worker.engine.pipeline.auto import LINE_ART_HAZE_WEIGHT_BY_SHAPE, resolved_haze_weight

    assert p.params.smoothing == tag.SMOOTHING_BY_SHAPE["hemisphere"] > 1e8
    # beside a picture, smoother still (its lit ground reads better so)
    assert beside.smoothing == tag.PICTURE_SMOOTHING_BY_SHAPE["hemisphere"] > p.params.smoothing
    own_beside = prm.model_copy(update={"smoothing": 5e7})
    assert plan(tag.design_target(np.ones((64, 64)), own_beside), own_beside
                ).params.smoothing == 5e7
    assert resolved_haze_weight(p.params.haze_weight, p.target, "hemisphere") == \
        tag.HAZE_BY_SHAPE["hemisphere"] > 3 * LINE_ART_HAZE_WEIGHT_BY_SHAPE["hemisphere"]
    own = prm.model_copy(update={"smoothing": 5e7, "haze_weight": 0.5})
    assert plan(tag.design_target(None, own), own).params.smoothing == 5e7
    assert plan(tag.design_target(None, own), own).params.haze_weight == 0.5
    assert plan(tag.design_target(None, cube), cube).params.smoothing is None
    assert plan(tag.design_target(None, cube), cube).params.haze_weight is None
    assert plan(np.ones((64, 64)), picture).params.smoothing is None
    assert plan(np.ones((64, 64)), picture).params.haze_weight is None


def test_a_picture_beside_a_code_on_the_hemisphere_weighs_its_light_balance():
    """Beside a picture on the hemisphere a tag's design takes the low-pass term
    (``PICTURE_LOW_PASS_BY_SHAPE``), which its lit ground needs to stay even; a code alone,
    the cube's picture beside a code and a request's own weight are left as they were."""
    from worker.engine.pipeline.auto import resolved_low_pass_weight
    from worker.engine.pipeline.plan import plan

    prm = DesignParams.from_preset("standard", tag=URL)
    heart = np.zeros((64, 64))
    heart[20:44, 20:44] = 1.0
    beside = plan(tag.design_target(heart, prm), prm)
    assert beside.params.low_pass_weight == tag.PICTURE_LOW_PASS_BY_SHAPE["hemisphere"] > 0
    assert resolved_low_pass_weight(beside.params.low_pass_weight, beside.target,
                                    "hemisphere") == tag.PICTURE_LOW_PASS_BY_SHAPE["hemisphere"]
    alone = plan(tag.design_target(None, prm), prm)
    assert alone.params.low_pass_weight is None
    assert resolved_low_pass_weight(None, alone.target, "hemisphere") == 0.0
    own = prm.model_copy(update={"low_pass_weight": 0.0})
    assert plan(tag.design_target(heart, own), own).params.low_pass_weight == 0.0
    cube = prm.model_copy(update={"shape": "cube", "tag": "AB-12"})
    assert plan(tag.design_target(heart, cube), cube).params.low_pass_weight is None
    # and the plan's fingerprint follows it: a checkpoint of the old weight is not resumed
    assert beside.fingerprint != plan(tag.design_target(heart, own), own).fingerprint


def test_too_long_names_the_longest_text_that_fits():
    text = "https://shop.example.org/menus/" + "abcdefghij" * 30
    prm = DesignParams.from_preset("standard", tag=text, shape="rectangular_prism")
    with pytest.raises(tag.TagTooLong) as err:
        tag.plan_tag(prm)
    msg = str(err.value)
    assert isinstance(err.value, ValueError)
    n = int(msg.split("the longest start of this text that fits is ")[1].split()[0])
    assert repr(text[:n]) in msg
    tag.plan_tag(prm.model_copy(update={"tag": text[:n]}))  # that one fits ...
    with pytest.raises(tag.TagTooLong):  # ... and one character more does not
        tag.plan_tag(prm.model_copy(update={"tag": text[:n + 1]}))


def test_picture_and_code_side_by_side():
    """The picture at the -x side, the code's square at the +x side: on the cube the
    picture's part is the picture's own aspect; on the hemisphere at most
    PICTURE_SLOT_BY_SHAPE of the code's side, the picture fitted into it on the lit ground,
    and the code's modules larger than at the picture's own aspect."""
    from worker.engine.images import resize_to

    rng = np.random.default_rng(3)
    picture = rng.random((90, 120))
    cube = DesignParams.from_preset("standard", tag="JELLY-7Q", shape="cube")
    square = rng.random((90, 90))
    target = tag.design_target(square, cube)
    h, w = target.shape
    assert w / h == pytest.approx(2.0, abs=0.01)
    code, left = target[:, w - h:], target[:, : w - h]
    assert tag.zxing_read(_u8(code)) == ["JELLY-7Q"]
    assert np.corrcoef(left.ravel(), resize_to(square, left.shape).ravel())[0, 1] > 0.95

    hemi = cube.model_copy(update={"shape": "hemisphere"})
    slot = tag.PICTURE_SLOT_BY_SHAPE["hemisphere"]
    assert slot < 1.0
    target = tag.design_target(picture, hemi)
    h, w = target.shape
    assert w / h == pytest.approx(slot + 1, abs=0.01)
    code, left = target[:, w - h:], target[:, : w - h]
    assert tag.zxing_read(_u8(code)) == ["JELLY-7Q"]
    fh = round(left.shape[1] * 90 / 120)  # the picture fitted into the slot, centred
    oy = (h - fh) // 2
    inner = left[oy:oy + fh]
    assert np.corrcoef(inner.ravel(), resize_to(picture, inner.shape).ravel())[0, 1] > 0.95
    g = tag.PICTURE_GROUND_BY_SHAPE["hemisphere"]
    assert np.allclose(left[:oy - 1], g) and np.allclose(left[oy + fh + 1:], g)
    from worker.engine.geometry.shapes import Shape

    own_aspect = tag.choose_code("JELLY-7Q", hemi,
                                 Shape.make("hemisphere", None).default_extent(120 / 90 + 1))
    assert tag.plan_tag(hemi, 120 / 90).module_mm > 1.2 * own_aspect.module_mm


def test_a_picture_beside_a_code_on_the_hemisphere_lies_on_a_lit_ground():
    """On the hemisphere the picture's part of a picture + code is drawn on a lit ground (its
    black at tag.PICTURE_GROUND_BY_SHAPE's share of white, its white kept, its tones in
    order); the code keeps its black modules, and reads. Other shapes keep a black ground.
    The design then weighs its dark errors and the plate as line art's, as a code alone's,
    not as the grey ground makes auto.line_art_share read the composed target."""
    from worker.engine.images import resize_to
    from worker.engine.pipeline.auto import line_art_share, resolved_dark_weight
    from worker.engine.pipeline.plan import plan

    heart = np.zeros((64, 64))
    heart[20:44, 20:44] = 1.0
    g = tag.PICTURE_GROUND_BY_SHAPE["hemisphere"]
    assert 0.1 < g < 0.5
    for shape, ground in (("hemisphere", g), ("cube", 0.0)):
        prm = DesignParams.from_preset("standard", shape=shape, tag="JELLY-7Q")
        target = tag.design_target(heart, prm)
        h, w = target.shape
        code, left = target[:, w - h:], target[:, : w - h]
        assert left.min() == pytest.approx(ground) and left.max() == pytest.approx(1.0)
        oy = (h - left.shape[1]) // 2  # the square picture fitted into its part, centred
        fitted = left[oy:oy + left.shape[1]]
        assert np.corrcoef(fitted.ravel(), resize_to(heart, fitted.shape).ravel())[0, 1] > 0.95
        assert code.min() == 0.0 and tag.zxing_read(_u8(code)) == ["JELLY-7Q"]
        p = plan(target, prm)
        assert (p.params.dark_weight, p.params.plate_weight) == (tag.LINE_ART_DARK_WEIGHT, 0.0)
    # the grey ground reads as a photograph's tones: without the tag's own weights the dark
    # term would be off
    assert line_art_share(target_h := tag.design_target(
        heart, DesignParams.from_preset("standard", tag="JELLY-7Q"))) < 0.5
    assert resolved_dark_weight(None, target_h) < tag.LINE_ART_DARK_WEIGHT / 2
    own = DesignParams.from_preset("standard", tag="JELLY-7Q", dark_weight=2.0, plate_weight=0.1)
    assert (plan(target_h, own).params.dark_weight, plan(target_h, own).params.plate_weight
            ) == (2.0, 0.1)


def test_read_render_says_when_it_does_not_read():
    prm = DesignParams.from_preset("standard", tag="JELLY-7Q")
    code = tag.plan_tag(prm)
    ext = tag.tag_extent(prm, None)
    other = tag.plan_tag(prm.model_copy(update={"tag": "JELLY-8Q"}))
    wrong = tag.read_render(tag.code_image(other, 256), ext, code)
    assert wrong == {**wrong, "text": "JELLY-8Q", "exact": False}
    blank = tag.read_render(np.ones((256, 256)), ext, code)
    assert blank["text"] is None and not blank["exact"]
    block = tag.read_block(code, prm, {"exported": blank}, tag.min_module_mm(prm, ext))
    assert block["ok"] is False and "WARNING" in block["summary"] and "read nothing" in \
        block["summary"]


def test_noisy_render_reads_after_denoising():
    """A render of few rays per pixel (Poisson noise, 6 px a module) is read by the denoised
    view, not as it is: what reader_views is for."""
    prm = DesignParams.from_preset("standard", tag=URL)
    code = tag.plan_tag(prm)
    ext = tag.tag_extent(prm, None)
    clean = tag.code_image(code, 256) * 0.9 + 0.1
    noisy = np.random.default_rng(0).poisson(clean * 3.0) / 3.0
    r = tag.read_render(noisy, ext, code)
    assert r["exact"] and r["view"] != "as is"


def test_cli_refuses_a_too_long_tag(tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "worker.cli", "design", "--tag", "x" * 390,
                        "--shape", "rectangular_prism", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "too long for this jelly" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()
    r = subprocess.run([sys.executable, "-m", "worker.cli", "design", "--tag", "JELLY-7Q",
                        "--picture-outline", "round", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "round picture outline" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


@pytest.mark.slow
def test_small_design_reads_its_own_code(tmp_path):
    """A reduced standard design of a short code alone on the cube: its verification render of
    jelly.stl reads back exactly, and result.json's tag block says so. (OpenCV reads this
    small design's render in some runs only -- Dr.Jit's scattered sums are not bitwise
    repeatable --, so the independent reader is held to the full designs of
    benchmarks/tags.py, not here.)"""
    out = tmp_path / "d"
    r = subprocess.run([
        sys.executable, "-m", "worker.cli", "design", "--tag", "EC-25", "--shape", "cube",
        "--out", str(out),
        "--render-res", "192", "--heightmap-res", "192", "--upsampling-steps", "2",
        "--iterations", "150", "--spp", "8", "--mesh-res", "384", "--verify-spp", "32",
        "--no-verify-printed", "--dessert-px", "0", "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "result.json").read_text())
    t = res["tag"]
    assert (t["text"], t["version"]) == ("EC-25", 1)
    assert t["reads"]["exported"]["text"] == "EC-25" and t["ok"], t["summary"]
    # the same read again from the product's own caustic.npy (what result.json reports is
    # what the reader reads from the file the job offers)
    from worker.engine.pipeline.plan import plan

    prm = DesignParams.model_validate(res["params"])
    p = plan(tag.design_target(None, prm), prm)
    again = tag.read_render(np.load(out / "caustic.npy"), p.extent_mm,
                            tag.choose_code(prm.tag, prm, p.extent_mm))
    assert again == t["reads"]["exported"]
    # the target it was designed for is the code, read by the independent reader
    from PIL import Image

    assert _opencv(np.asarray(Image.open(out / "target.png").convert("L"))) == ["EC-25"]
    assert "Scanning the code" in (out / "recipe.md").read_text()


def test_tag_mask_is_honoured_and_an_unreadable_one_refused():
    """A request may name the mask: the code keeps its text, version and module size, with
    that mask's dark modules; a mask a reader misses drawn perfectly (segno's 5 for the
    judge's URL, which OpenCV misses) is refused with a message naming the field."""
    base = DesignParams.from_preset("standard", shape="hemisphere", tag=JUDGE_URL)
    auto = tag.plan_tag(base)
    three = tag.plan_tag(base.model_copy(update={"tag_mask": 3}))
    assert three.mask == 3 and auto.mask != 3
    assert (three.version, three.error, three.module_mm) == (auto.version, auto.error,
                                                             auto.module_mm)
    assert np.array_equal(three.matrix, tag._matrix(tag._symbol(JUDGE_URL, auto.error,
                                                                auto.version, 3)))
    assert not np.array_equal(three.matrix, auto.matrix)
    img = tag.code_image(three, 8 * (three.modules + 2 * three.quiet))
    assert _opencv(_u8(img)) == [JUDGE_URL]
    with pytest.raises(ValueError, match="tag_mask: .*mask 5"):
        tag.plan_tag(base.model_copy(update={"tag_mask": 5}))
    assert tag.next_readable_mask(JUDGE_URL, auto.error, auto.version, (auto.mask,),
                                  auto.quiet) not in (
        None, auto.mask, 5)


def _over_extent(code, extent_mm, levels: np.ndarray, px: int = 9) -> np.ndarray:
    """A render over ``extent_mm`` whose code square has each module at ``levels`` (n, n)."""
    n = code.modules + 2 * code.quiet
    sq = np.kron(levels, np.ones((px, px)))
    ex, ey = extent_mm
    h, w = round(ey / code.side_mm * n * px), round(ex / code.side_mm * n * px)
    img = np.zeros((h, w))
    r0, c0, side = tag._code_slot((h, w), extent_mm, code)
    img[r0:r0 + side, c0:c0 + side] = sq[:side, :side]
    return img


def test_faint_modules_are_counted_and_warned_of():
    """faint_modules counts the lit modules a render leaves dim and the dark ones it leaves
    bright, on the module grid of the code's own square (beside a picture too); the tag
    block's summary warns of them beyond FAINT_SHARE and, for a code alone, names another
    mask to try (beside a picture every mask leaves them)."""
    for picture_aspect in (None, 1.0):
        prm = DesignParams.from_preset("standard", shape="hemisphere", tag=URL)
        code = tag.plan_tag(prm, picture_aspect)
        extent = tag.tag_extent(prm, picture_aspect)
        grid = tag._lit_grid(code.matrix, code.quiet).astype(np.float64)
        levels = 0.03 + 0.97 * grid
        assert tag.faint_modules(_over_extent(code, extent, levels), extent, code) == 0
        rng = np.random.default_rng(1)
        lit = np.argwhere(grid[code.quiet:-code.quiet, code.quiet:-code.quiet] > 0) + code.quiet
        dark = np.argwhere(grid == 0)
        dim = lit[rng.choice(len(lit), 12, replace=False)]
        bright = dark[rng.choice(len(dark), 5, replace=False)]
        levels[tuple(dim.T)] = 0.4
        levels[tuple(bright.T)] = 0.55
        img = _over_extent(code, extent, levels)
        assert tag.faint_modules(img, extent, code) == 17
        r = tag.read_render(img, extent, code)
        assert r["faint_modules"] == 17
        beside = picture_aspect is not None
        warned = tag.read_block(code, prm, {"exported": r}, tag.min_module_mm(prm, extent),
                                beside_picture=beside)
        assert tag.too_faint(17, code) == (17 > tag.FAINT_SHARE * tag.grid_modules(code))
        if tag.too_faint(17, code):
            assert "17 of its" in warned["summary"] and "with a phone" in warned["summary"]
            assert ("tag_mask" in warned["summary"]) == (not beside)
        assert warned["faint"] == ({"exported": 17} if tag.too_faint(17, code) else {})
        clean = tag.read_render(_over_extent(code, extent, 0.03 + 0.97 * grid), extent, code)
        block = tag.read_block(code, prm, {"exported": clean}, tag.min_module_mm(prm, extent))
        assert "faint" not in block["summary"] and block["mask"] == code.mask
        assert block["faint"] == {}


@pytest.mark.parametrize("picture", [None, np.linspace(0, 1, 100 * 100).reshape(100, 100)])
def test_redraw_code_is_the_target_of_that_mask(picture):
    """redraw_code puts another mask's code in a target's code square and keeps the picture
    beside it: the target design_target would make for that mask, at any size."""
    prm = DesignParams.from_preset("standard", shape="hemisphere", tag=JUDGE_URL)
    first = tag.design_target(picture, prm)
    aspect = None if picture is None else picture.shape[1] / picture.shape[0]
    extent = tag.tag_extent(prm, aspect)
    three = prm.model_copy(update={"tag_mask": 3})
    again = tag.redraw_code(first, three, extent)
    assert np.array_equal(again, tag.design_target(picture, three))
    assert not np.array_equal(again, first)
    from worker.engine.images import resize_to

    small = resize_to(first, (128, round(128 * first.shape[1] / first.shape[0])))
    redrawn = tag.redraw_code(small, three, extent)
    r0, c0, side = tag._code_slot(small.shape, extent, tag.plan_tag(three, aspect))
    assert np.array_equal(redrawn[:, :c0], small[:, :c0])
    assert tag.zxing_read(_u8(redrawn[r0:r0 + side, c0:c0 + side])) == [JUDGE_URL]


def _step(iteration: int, image: np.ndarray):
    from worker.engine.pipeline.optimize import Step

    return Step(iteration, 600, 1, 0.0, 0.0, 0.0, 0.0, lambda: image)


def test_faint_check_redraws_only_a_faint_code_with_its_mask_chosen():
    """The optimiser's check (design._faint_check) raises _FaintCode at FAINT_CHECK of the
    way into the last level when the code is too faint in the optimiser's picture, naming
    the next readable mask; not at other iterations, not for a clean picture, and never for
    a request that names its mask, on a shape it was not measured on, or where the picture
    does not resolve the modules."""
    from worker.engine import design as d
    from worker.engine.pipeline.optimize import level_iterations

    prm = DesignParams.from_preset("standard", shape="hemisphere", tag=JUDGE_URL)
    p = d.plan(tag.design_target(None, prm), prm)
    code = tag.choose_code(JUDGE_URL, p.params, p.extent_mm)
    last = level_iterations(p.params.upsampling_steps, p.params)
    at = last.start + max(1, round(tag.FAINT_CHECK * len(last)))
    grid = tag._lit_grid(code.matrix, code.quiet).astype(np.float64)
    clean = 0.03 + 0.97 * grid
    faint = clean.copy()
    lit = np.argwhere(grid[code.quiet:-code.quiet, code.quiet:-code.quiet] > 0) + code.quiet
    faint[tuple(lit[:40].T)] = 0.3
    clean_img = _over_extent(code, p.extent_mm, clean, px=7)
    faint_img = _over_extent(code, p.extent_mm, faint, px=7)
    check = d._faint_check(p)
    check(_step(at, clean_img))
    check(_step(at - 1, faint_img))
    check(_step(at + 1, faint_img))
    with pytest.raises(d._FaintCode) as err:
        check(_step(at, faint_img))
    e = err.value
    assert (e.mask, e.faint, e.modules, e.iteration) == (code.mask, 40, tag.grid_modules(code),
                                                         at)
    assert e.next_mask == tag.next_readable_mask(JUDGE_URL, code.error, code.version,
                                                 (code.mask,), code.quiet)
    named = d.plan(tag.design_target(None, prm.model_copy(update={"tag_mask": 3})),
                   prm.model_copy(update={"tag_mask": 3}))
    d._faint_check(named)(_step(at, faint_img))  # the request's own mask is kept
    assert not d._may_redraw(named)
    assert d._may_redraw(p)
    cube = prm.model_copy(update={"shape": "cube"})  # not a shape the check was measured on
    assert not d._may_redraw(d.plan(tag.design_target(None, cube), cube))
    beside = tag.design_target(np.ones((100, 100)), prm)  # 3.9 px a module: not resolved
    assert not d._may_redraw(d.plan(beside, prm))
    short = prm.model_copy(update={"tag": "GF-2611"})  # beside a picture, resolved: kept too
    sp = d.plan(tag.design_target(np.ones((100, 100)), short), short)
    sc = tag.choose_code(short.tag, sp.params, sp.extent_mm)
    assert sc.module_mm * sp.image_hw[1] / sp.extent_mm[0] >= tag.FAINT_CHECK_MIN_PX
    assert not d._may_redraw(sp)
    block = tag.read_block(code, prm, {}, tag.min_module_mm(prm, p.extent_mm))
    noted = tag.note_redraw(block, {"mask": 0, "faint_modules": 24, "modules": 841,
                                    "at_iteration": at, "seconds": 9.0})
    assert noted["summary"].startswith(f"Drawn with mask {code.mask}: the first design, with "
                                       "mask 0, left 24 of 841 modules faint")
    assert noted["redrawn"]["mask"] == 0


def test_a_code_alone_starts_sharp_not_grey(tmp_path):
    """The optimal-transport start of a code alone keeps the map's light in cells: the
    start's image refinement (64 px, a module 1.2 px there) scattered this code, the menu
    URL with mask 6 on the hemisphere, into an even grey (the fast renderer's picture of the
    start, blurred 1.5 px, had a contrast std / mean of 0.23 against 0.47 without it), which
    the optimiser never cleared: 350-410 of its 1369 modules faint 60 iterations in."""
    from scipy import ndimage

    from worker.engine import design as d
    from worker.engine.geometry.shapes import resample_heightmap
    from worker.engine.render.backend import init_mitsuba
    from worker.engine.render.fastrender import FastRenderer

    prm = DesignParams.from_preset("standard", shape="hemisphere",
                                   tag="https://menu.example.fr/a/77Kz", tag_mask=6)
    p = d.plan(tag.design_target(None, prm), prm)
    assert not tag.start_refines(p.params, p.extent_mm)
    beside = tag.design_target(np.ones((100, 100)), prm)
    assert tag.start_refines(prm, d.plan(beside, prm).extent_mm)  # a picture beside it
    assert tag.start_refines(prm.model_copy(update={"tag": None}), p.extent_mm)
    run = d._Run(p, tmp_path, None, None)
    start = d._ot_start(run, d._start(run))
    mi = init_mitsuba()
    r = FastRenderer(p.shape, prm.light_height_mm, prm.ior, p.extent_mm, (128, 128), 16)
    h = resample_heightmap(start.detail, 128, 128)
    img = np.asarray(r.render(mi.TensorXf(np.asarray(h, np.float32))).numpy(), np.float64)
    g = ndimage.gaussian_filter(img, 1.5)
    assert g.std() / g.mean() > 0.35


def test_a_picture_beside_a_code_smooths_the_top_under_its_ground():
    """Beside a picture on the hemisphere the smoothing term weighs each cell of the top by
    where its light goes (``tag.smoothing_weights``): 1 where it goes to the code, the
    shape's factor where it goes to the picture's ground, the split where the light's flux
    over the top reaches the target's share on the picture's side; the optimiser's smoothing
    term is multiplied cell by cell by those weights. A code alone, a picture without a code
    and the cube have none."""
    from worker.engine.pipeline.optimize import _loss_terms
    from worker.engine.pipeline.ot import source_flux
    from worker.engine.pipeline.plan import plan
    from worker.engine.render.backend import init_mitsuba

    prm = DesignParams.from_preset("standard", tag=URL)
    heart = np.zeros((64, 64))
    heart[20:44, 20:44] = 1.0
    p = plan(tag.design_target(heart, prm), prm)
    w = tag.smoothing_weights(p)((64, 64))
    factor = tag.GROUND_SMOOTHING_BY_SHAPE["hemisphere"]
    assert w.shape == (64, 64) and w.min() == pytest.approx(1.0)
    assert w.max() == pytest.approx(factor)
    assert (np.diff(w, axis=1) <= 1e-12).all()  # the picture (left) first, the code (right)
    x, y = p.shape.grid_xy(64, 64)
    m = source_flux(p.shape, prm.light_height_mm, x, y)
    ex = p.extent_mm[0]
    x0 = tag.code_box(p.extent_mm)[0]
    cols = (np.arange(p.target.shape[1]) + 0.5) * ex / p.target.shape[1] - ex / 2 < x0
    share = p.target[:, cols].sum() / p.target.sum()
    assert 0.2 < share < 0.6
    split = x[0][np.argmax(w[0] <= 1.0 + 1e-9)]  # the first column of weight 1
    assert m[x < split].sum() / m.sum() == pytest.approx(share, abs=0.03)
    assert m[w > 1.0 + 1e-9].sum() / m.sum() < share  # the ramp lies on the picture's side
    for other in (plan(tag.design_target(None, prm), prm),
                  plan(heart, DesignParams.from_preset("standard")),
                  plan(*(lambda c: (tag.design_target(heart, c), c))(
                      prm.model_copy(update={"shape": "cube", "tag": "AB-12"})))):
        assert tag.smoothing_weights(other) is None

    mi = init_mitsuba()
    import drjit as dr

    rng = np.random.default_rng(3)
    hm = rng.normal(0.0, 0.5, (16, 16)).astype(np.float32)
    img = mi.TensorXf(np.ones((8, 8), np.float32))

    def smooth(smap):
        _, ls = _loss_terms(dr, mi.TensorXf(hm), img, img, None, None, 1e8, 0.0, 0.0,
                            64.0, 64.0, None, None,
                            None if smap is None else mi.TensorXf(smap.astype(np.float32)))
        return float(ls.array[0])

    base = smooth(None)
    assert base > 0
    assert smooth(np.ones((14, 14))) == pytest.approx(base, rel=1e-6)
    half = np.ones((14, 14))
    half[:, :7] = factor
    lap = (hm[2:, 1:-1] + hm[:-2, 1:-1] + hm[1:-1, 2:] + hm[1:-1, :-2] - 4 * hm[1:-1, 1:-1])
    pen = (1e-3 * lap) ** 2
    assert smooth(half) == pytest.approx(base * (pen * half).sum() / pen.sum(), rel=1e-4)
