"""The whole plate: the plate window, the loss over it, the round picture, and a design that
sends more of its light into the picture than the picture-only loss does."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine.design import design, plan
from worker.engine.geometry.shapes import Shape
from worker.engine.params import DesignParams
from worker.engine.pipeline import auto, plate


def ring(n: int = 48) -> np.ndarray:
    y, x = np.mgrid[0:n, 0:n] / (n - 1) - 0.5
    return (np.abs(np.hypot(x, y) - 0.3) < 0.06).astype(float)


@pytest.mark.parametrize("kind", ["hemisphere", "rectangular_prism"])
def test_window_holds_the_footprint_with_the_picture_on_whole_pixels(kind):
    shape = Shape.make(kind, None)
    extent = shape.default_extent(1.0)
    w = plate.window(shape, extent, (64, 64))
    (wx, wy), (H, W), (r0, c0, h, wd) = w.extent_mm, w.image_hw, w.box
    assert (h, wd) == (64, 64)
    assert wx >= shape.width_mm * (1 + 2 * plate.MARGIN) and wy >= shape.depth_mm
    # the same pixel pitch as the picture's, the picture centred
    assert wx / W == pytest.approx(extent[0] / 64) and wy / H == pytest.approx(extent[1] / 64)
    assert (r0, c0) == ((H - 64) // 2, (W - 64) // 2) and H - 64 == 2 * r0
    pic = np.random.default_rng(1).random((64, 64))
    big = w.embed(pic)
    assert np.array_equal(w.crop(big), pic)
    assert big[w.outside()].sum() == 0 and w.outside().sum() == H * W - 64 * 64
    d = w.distance_outside_px()
    assert d[r0:r0 + 64, c0:c0 + 64].max() == 0 and d[0, c0 + 10] == r0


def _loss(img, target, **kw):
    from worker.engine.pipeline.optimize import _loss_terms
    from worker.engine.render.backend import init_mitsuba

    mi = init_mitsuba()
    import drjit as dr

    npix = kw.pop("npix", target.size)
    t = mi.TensorXf((target * (npix / target.sum())).astype(np.float32))
    h = mi.TensorXf(np.zeros((4, 4), np.float32))
    li, _ = _loss_terms(dr, h, mi.TensorXf(img.astype(np.float32)), t, None, None, 0.0, 0.0,
                        0.0, float(npix), float(npix))
    return float(li.array[0])


def test_the_window_loss_is_the_picture_loss_when_all_light_is_in_the_picture():
    shape = Shape.make("hemisphere", None)
    w = plate.window(shape, shape.default_extent(1.0), (48, 48))
    t = ring()
    img = t + 0.3 * np.random.default_rng(2).random(t.shape)  # all of its light inside
    inside = _loss(img, t)
    assert _loss(w.embed(img), w.embed(t), npix=t.size) == pytest.approx(inside, rel=1e-5)
    # the same light, a quarter of it moved beside the picture, costs more
    moved = w.embed(0.75 * img)
    moved[1, 1:11] += 0.25 * img.sum() / 10
    assert _loss(moved, w.embed(t), npix=t.size) > inside + 0.05


def test_round_picture_is_dark_beyond_its_ellipse_and_fits_the_hemisphere():
    t = np.ones((40, 60))
    r = plate.round_picture(t)
    assert r[0, 0] == 0 and r[-1, -1] == 0 and r[20, 30] == 1 and 0 < r[20, 0] < 1
    p = plan(np.ones((32, 32)), DesignParams.from_preset("draft", picture_outline="round"))
    d = 2 * auto.ROUND_FILL_LINE_ART * p.shape.radius_mm  # flat white reads as line art
    assert p.extent_mm == pytest.approx((d, d))
    assert p.target[0, 0] == 0 and p.target[16, 16] == 1
    with pytest.raises(ValueError, match="does not fit"):
        plan(np.ones((32, 32)), DesignParams.from_preset(
            "draft", picture_outline="round", extent_mm=(110.0, 110.0)))


def test_round_photograph_takes_a_smaller_disk_than_line_art():
    """A round photograph's default disk stays inside the hemisphere's lit disk, where its
    tones can be made (0.8 of the radius); a ring's takes 0.9, its black near the rim taking
    the light the rim band cannot steer."""
    yy, xx = np.mgrid[:64, :64]
    photo = 0.2 + 0.6 * (xx + yy) / 126.0  # a smooth ramp: every tone, no black or white
    ring = (np.abs(np.hypot(yy - 31.5, xx - 31.5) - 20) < 4).astype(float)
    radius = plan(ring, DesignParams.from_preset("draft")).shape.radius_mm
    extents = {name: plan(t, DesignParams.from_preset("draft", picture_outline="round")
                          ).extent_mm for name, t in (("photo", photo), ("ring", ring))}
    assert extents["photo"] == pytest.approx((2 * 0.8 * radius,) * 2)
    assert extents["ring"] == pytest.approx((2 * 0.9 * radius,) * 2)
    rect = plan(photo, DesignParams.from_preset("draft")).extent_mm  # a rectangle: unchanged
    assert rect == pytest.approx(Shape.make("hemisphere", None).default_extent(1.0))


def test_round_picture_figures_count_the_light_inside_its_outline():
    """A round picture's ``in_picture`` is the light inside its ellipse, not its square: light
    in the square's black corners is light beside the picture, as a diner sees it."""
    p = plan(np.ones((64, 64)), DesignParams.from_preset("draft", picture_outline="round"))
    win = p.plate
    shown = win.shown()
    r0, c0, H, W = win.box
    assert shown[r0 + H // 2, c0 + W // 2] and not shown[r0, c0] and not shown[0, 0]
    assert shown.sum() == pytest.approx(np.pi / 4 * H * W, rel=0.03)
    corners = np.zeros(win.image_hw)
    corners[r0, c0] = corners[r0 + H - 1, c0 + W - 1] = 1.0  # all the light in two corners
    disk = win.embed(p.target)  # all of it on the disk
    assert plate.plate_figures(corners, p.target, win, corners.sum())["in_picture"] == 0.0
    assert plate.plate_figures(disk, p.target, win, disk.sum())["in_picture"] == \
        pytest.approx(1.0, abs=0.01)
    square = plan(np.ones((64, 64)), DesignParams.from_preset("draft"))
    assert square.plate.shown().sum() == square.plate.box[2] * square.plate.box[3]


def test_round_picture_shows_the_middle_of_a_wide_picture_unstretched():
    """A 3:2 photograph asked round on the hemisphere (a disk): the target is the picture's
    middle square inside the disk, so a circle drawn in its middle stays a circle (stretched
    to the square it was an ellipse 1.5 times as tall as wide)."""
    from worker.engine.images import crop_to_aspect

    h, w = 120, 180
    yy, xx = np.mgrid[:h, :w]
    pic = (np.hypot(yy - h / 2 + 0.5, xx - w / 2 + 0.5) < 40).astype(float)
    p = plan(pic, DesignParams.from_preset("draft", picture_outline="round"))
    lit = p.target > 0.5
    rows, cols = np.flatnonzero(lit.any(axis=1)), np.flatnonzero(lit.any(axis=0))
    tall, wide = rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1
    assert tall == pytest.approx(wide, abs=1)
    assert tall == pytest.approx(80 / h * p.target.shape[0], abs=2)
    assert crop_to_aspect(pic, 1.0).shape == (120, 120)
    assert crop_to_aspect(pic.T, 1.0).shape == (120, 120)
    assert crop_to_aspect(pic, 1.5).shape == pic.shape
    rect = plan(pic, DesignParams.from_preset("draft", extent_mm=(60.0, 60.0)))
    lit = rect.target > 0.5  # a rectangle's extent of another aspect still stretches it
    assert lit.any(axis=1).sum() > 1.3 * lit.any(axis=0).sum()


def test_whole_plate_design_sends_more_light_into_the_picture(tmp_path):
    """A draft ring on the cube with the default extent (a margin to the walls): the
    verification's share of the light in the picture, whole plate against picture only."""
    base = dict(shape="cube", render_res=48, heightmap_res=48, upsampling_steps=1,
                iterations=40, spp=8, mesh_res=64, verify_spp=32, dessert_px=0,
                verify_printed=False, printer="ideal", seed=3)
    shares = {}
    for whole in (False, True):
        prm = DesignParams.from_preset("draft", whole_plate=whole, **base)
        res = design(ring(), prm, tmp_path / str(whole))
        shares[whole] = res["fidelity"]["fraction_in_extent"]
        assert res["plate_weight"] == (auto.resolved_plate_weight(None, ring()) if whole
                                       else 0.0)
    assert shares[True] > shares[False] + 0.05, shares
    # the product's whole-plate figure against an independent render of its jelly.stl over
    # the same window (another seed, four times the rays)
    from worker.engine.geometry.mesh import read_stl
    from worker.engine.render.mitsuba_render import render_mesh_caustic

    p = plan(ring(), DesignParams.from_preset("draft", whole_plate=True, **base))
    win = p.plate
    judge = render_mesh_caustic(*read_stl(tmp_path / "True" / "jelly.stl"),
                                p.params.light_height_mm, p.params.ior, win.extent_mm,
                                win.image_hw, 4 * 32 * win.picture_pixels / np.prod(win.image_hw),
                                seed=1234)
    independent = plate.plate_figures(judge.image, p.target, win, judge.flux_on_plate)
    assert res["plate"]["in_picture"] == pytest.approx(independent["in_picture"], abs=0.03)
    assert res["plate"]["around_peak"] == pytest.approx(independent["around_peak"], abs=0.05)


def test_a_photograph_fills_a_box_shape_and_line_art_keeps_its_margin():
    """The default extent (auto.picture_fill): a photograph's picture is the cube's whole
    footprint (its light has nowhere else to land), line art keeps the margin where its
    black background's light can go; the hemisphere's is the lit disk's rectangle for both."""
    photo = np.random.default_rng(4).random((40, 40)) * 0.8 + 0.1
    prm = DesignParams.from_preset("draft", shape="cube")
    cube = Shape.make("cube", None)
    assert plan(photo, prm).extent_mm == pytest.approx((cube.width_mm, cube.depth_mm))
    line = plan(ring(40), prm).extent_mm
    assert line == pytest.approx(cube.default_extent(1.0)) and line[0] < 0.8 * cube.width_mm
    hemi = DesignParams.from_preset("draft")
    assert plan(photo, hemi).extent_mm == pytest.approx(plan(ring(40), hemi).extent_mm)


class _Started(Exception):
    pass


@pytest.mark.parametrize("kind", ["photo", "line art"])
def test_the_designs_start_takes_the_pictures_plate_reach(tmp_path, monkeypatch, kind):
    """design() gives the optimal-transport start auto.plate_reach_mm's reach with the whole
    plate (30 mm for a photograph, 15 for line art) and none without it."""
    from worker.engine.pipeline import ot

    picture = (np.random.default_rng(4).random((40, 40)) * 0.8 + 0.1 if kind == "photo"
               else ring(40))
    seen = []

    def spy(*args, **kw):
        seen.append(kw["reach_mm"])
        raise _Started

    monkeypatch.setattr(ot, "ot_initial_heightmap", spy)
    for whole in (True, False):
        prm = DesignParams.from_preset("draft", whole_plate=whole, dessert_px=0,
                                       verify_printed=False, printer="ideal")
        with pytest.raises(_Started):
            design(picture, prm, tmp_path / str(whole))
    want = auto.PHOTO_PLATE_REACH_MM if kind == "photo" else auto.PLATE_REACH_MM
    assert want == auto.plate_reach_mm(picture)
    assert seen == [want, 0.0]
